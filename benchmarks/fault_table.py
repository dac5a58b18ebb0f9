"""The fault-injection table of ``docs/FAULTS.md``: every fault case, its measured effect, its command.

Each case is a set of ``--fault`` strings (and ``--kill`` crashes) on ``shared/scenarios/faults.toml`` (45 s:
both ships under way at 2 m/s, 50 m abeam, a 10° turn at 20 s; faults from 10 s to 40 s), or a scenario of
``benchmarks/faults/`` on that base: a thruster fault on the supply ship's thrusters, or a position
reference fault in front of the observer (three DGNSS and a laser voted, docs/SEA.md), from 15 s; those
rows are measured against their own fault-free twin (``thrusters.toml``, ``references.toml``). Rows are
measured with :func:`shipsync.engine.sim.run_faulted`, the lockstep loop in one process with the fault layer
and the validation in it; ``--real`` also runs the suite's cases as real processes
(``shipsync up --clock lockstep``) and checks that each gives the very same trajectory (state digest).

``python -m benchmarks.fault_table [--real] [--write docs/FAULTS.md]`` prints one JSON object; with
``--write`` it replaces the table between the ``fault-table`` markers of that file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shipsync.config.scenario import Scenario, load_scenario
from shipsync.engine.faults import parse_fault
from shipsync.engine.sim import run_faulted
from shipsync.wire.contract import ModeKind

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "shared" / "scenarios" / "faults.toml"
DURATION_S = 45.0
WINDOW = "start_s=10,end_s=40"
LINKS: dict[str, str] = {"sensor → observer": "meas/*", "observer → controller": "est",
                         "controller → plant": "cmd/supply"}
CASE_SCENARIOS = ROOT / "benchmarks" / "faults"
SAFETY_SEPARATION_M = 35.0   # centre to centre; see docs/FAULTS.md, "Envelopes"
NETWORK_ALLOWANCE_M = 3.0    # sync error allowed above the fault-free run's, network faults
RESTART_ALLOWANCE_M = 1.0    # … a crashed and restarted service (lockstep loses no sim time)
THRUSTER_ALLOWANCE_M = 3.0   # … a thruster lost, stuck or reduced (against the run on thrusters)
REFERENCE_ALLOWANCE_M = 0.5  # … a faulty position reference, isolated by the vote (against the voted run)


@dataclass(frozen=True)
class Case:
    name: str
    faults: tuple[str, ...] = ()
    kills: tuple[str, ...] = ()           # SERVICE@T
    must_breakaway: bool = False
    allowance_m: float = NETWORK_ALLOWANCE_M
    suite: bool = True                    # part of the real-process suite (tests/test_fault_suite.py)
    note: str = ""
    scenario: str = ""                    # a file of benchmarks/faults/ (default: shared/scenarios/faults.toml)
    baseline: str = "no faults"           # the case whose run the error envelope is measured against
    isolates: str = ""                    # SHIP/REFERENCE the vote must isolate (and no other)
    # in the test suite over real processes too (the sea's rows: one of each kind; the rest of them are checked
    # in one process, which lockstep equals bit for bit, to keep the suite within its time)
    processes: bool = True

    def path(self) -> Path:
        return CASE_SCENARIOS / self.scenario if self.scenario else SCENARIO

    def restarts(self) -> dict[str, float]:
        return {k.split("@")[0]: float(k.split("@")[1]) for k in self.kills}

    def command(self, out: str = "runs/faults") -> str:
        slug = "".join(c if c.isalnum() else "-" for c in self.name.lower()).strip("-")
        while "--" in slug:
            slug = slug.replace("--", "-")
        where = f"benchmarks/faults/{self.scenario}" if self.scenario else "faults"
        parts = [f"shipsync up {where} --clock lockstep", f"--duration {DURATION_S:g}"]
        parts += [f"--fault {f}" for f in self.faults]
        parts += [f"--kill {k}" for k in self.kills]
        if self.kills:
            parts.append("--restart on-failure")
        parts.append(f"--out {out}/{slug}")
        return " ".join(parts)

    def argv(self) -> list[str]:
        out = ["--duration", f"{DURATION_S:g}"]
        for f in self.faults:
            out += ["--fault", f]
        for k in self.kills:
            out += ["--kill", k]
        if self.kills:
            out += ["--restart", "on-failure"]
        return out


def on_links(spec: str, keys: tuple[str, ...] = tuple(LINKS.values())) -> tuple[str, ...]:
    kind, _, params = spec.partition(",")
    return tuple(f"{kind},key={k},{params},{WINDOW}".replace(",,", ",") for k in keys)


def _matrix(keys: tuple[str, ...], suite: bool, where: str) -> list[Case]:
    out = []
    for p in (0.1, 0.3, 0.5):
        for d in (0.1, 0.5):
            faults = on_links(f"drop,p={p:g}", keys) + on_links(f"delay,delay_s={d:g},jitter_s={d / 2:g}", keys)
            out.append(Case(f"drop {p:.0%} + delay {d * 1000:.0f}(+{d * 500:.0f}) ms, {where}", faults,
                            suite=suite))
    return out


CASES: list[Case] = [
    Case("no faults", suite=False, note="the reference"),
    *_matrix(tuple(LINKS.values()), True, "all links"),
    Case("bursts (Gilbert–Elliott), all links", on_links("burst,p_enter=0.05,p_exit=0.2"),
         note="mean burst 5 messages, 20 % lost"),
    Case("sensor outage 10 s", ("outage,key=meas/*,start_s=20,end_s=30",)),
    Case("sensor outage 20 s", ("outage,key=meas/*,start_s=15,end_s=35",), must_breakaway=True,
         note="past breakaway_after_s = 15 s"),
    Case("duplicates + reorders, all links", on_links("duplicate,p=0.2") + on_links("reorder,p=0.2")),
    Case("corrupt bytes, all links", on_links("corrupt,p=0.2")),
    Case("observer killed at 25 s, restarted", kills=("observer@25",), allowance_m=RESTART_ALLOWANCE_M),
    Case("controller killed at 25 s, restarted", kills=("controller@25",), allowance_m=RESTART_ALLOWANCE_M),
    # per link, in process only
    *[c for name, key in LINKS.items() for c in _matrix((key,), False, name)],
    Case("supply position frozen 5 s", ("freeze,key=meas/supply,start_s=20,end_s=25",), suite=False,
         note="a stuck sensor that still ticks: the monitor finds the station lost as the fix falls astern"),
    Case("estimate outage 3 s", ("outage,key=est,start_s=20,end_s=23",), suite=False),
    Case("command outage 8 s", ("outage,key=cmd/supply,start_s=20,end_s=28",), suite=False,
         note="the plant holds 1 s, then ramps to zero"),
    # the sea (docs/SEA.md): thrusters and position references, against their own fault-free twin
    Case("on thrusters, no faults", scenario="thrusters.toml", suite=False, note="the thruster rows' reference"),
    Case("bow tunnel thruster lost at 15 s", scenario="thruster-lost.toml", baseline="on thrusters, no faults",
         allowance_m=THRUSTER_ALLOWANCE_M),
    Case("port azimuth stuck at 200 kN from 15 s", scenario="thruster-stuck.toml",
         baseline="on thrusters, no faults", allowance_m=THRUSTER_ALLOWANCE_M, processes=False),
    Case("starboard azimuth reduced to 30 % from 15 s", scenario="thruster-reduced.toml",
         baseline="on thrusters, no faults", allowance_m=THRUSTER_ALLOWANCE_M, processes=False),
    Case("3 DGNSS + laser voted, no faults", scenario="references.toml", suite=False,
         note="the reference rows' reference"),
    *[Case(f"reference {what}", scenario=f"reference-{kind}.toml", baseline="3 DGNSS + laser voted, no faults",
           allowance_m=REFERENCE_ALLOWANCE_M, isolates=f"supply/{ref}", processes=kind == "drift")
      for kind, ref, what in (("jump", "dgnss1", "dgnss1 jumps 8 m for 10 s"),
                              ("drift", "dgnss2", "dgnss2 drifts 0.5 m/s"),
                              ("bias", "laser", "laser steps 5 m towards the main ship"),
                              ("noise", "dgnss3", "dgnss3 noise ×10"),
                              ("freeze", "dgnss1", "dgnss1 freezes"))],
    # the station lost while the estimate stays on it: the monitor's raw station error (docs/FAULTS.md)
    Case("commands stamped 3 s ahead", ("skew,key=cmd/supply,skew_s=3,start_s=10,end_s=40",), suite=False,
         must_breakaway=True, note="the plant refuses them all; the monitor finds the station lost"),
    Case("forged main-ship fixes 8 m off, inside the gate", ("forge,key=meas/main,offset_m=8,start_s=10,end_s=40",),
         suite=False, must_breakaway=True, note="the observer's station moves; the monitor finds it lost"),
]


def scenario(case: Case | None = None) -> Scenario:
    return load_scenario(case.path() if case else SCENARIO).with_overrides(duration_s=DURATION_S)


# --------------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------------

@dataclass
class Row:
    case: Case
    max_error_m: float
    rms_error_m: float
    min_separation_m: float
    final_separation_m: float
    modes: list[tuple[float, int]]
    faults: dict[str, int]
    rejected: int
    digest: str
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def breakaway_s(self) -> float | None:
        return next((t for t, m in self.modes if m == ModeKind.BREAKAWAY), None)

    def mode_text(self) -> str:
        letters = {0: "S", 1: "D", 2: "B"}
        return " → ".join(f"{letters[m]}{'' if t == 0 else f'@{t:.1f}'}" for t, m in self.modes)


def errors(sc: Scenario, t: list[float], eta_m: list[Any], eta_s: list[Any], until: float | None
           ) -> tuple[float, float, float, float]:
    """(max, RMS) sync error over the evaluation window up to ``until`` (a breakaway), min and final
    centre-to-centre separation over the whole run."""
    off = sc.station_offset
    start = sc.evaluation.start_s
    mx, sq, n, sep = 0.0, 0.0, 0, math.inf
    for ti, m, s in zip(t, eta_m, eta_s, strict=True):
        sep = min(sep, math.hypot(s[0] - m[0], s[1] - m[1]))
        if ti < start or (until is not None and ti >= until):
            continue
        e = off.error(ti, s, m)
        exy = math.hypot(e[0], e[1])
        mx, sq, n = max(mx, exy), sq + exy * exy, n + 1
    last = math.hypot(eta_s[-1][0] - eta_m[-1][0], eta_s[-1][1] - eta_m[-1][1])
    return mx, math.sqrt(sq / n) if n else math.nan, sep, last


def measure(case: Case, sc: Scenario | None = None) -> Row:
    """One row, in process (``sc``: the case's scenario, if already loaded)."""
    sc = sc if sc is not None and not case.scenario else scenario(case)
    run = run_faulted(sc, [parse_fault(f) for f in case.faults], restarts=case.restarts(), keep_series=True)
    assert run.series is not None
    modes = [(t, m) for t, m, _ in run.modes]
    brk = next((t for t, m in modes if m == ModeKind.BREAKAWAY), None)
    mx, rms, sep, last = errors(sc, run.series["t"], run.series["eta_m"], run.series["eta_s"], brk)
    kinds: dict[str, int] = {}
    for ev in run.events:
        kinds[ev.kind] = kinds.get(ev.kind, 0) + 1
    return Row(case, mx, rms, sep, last, modes, kinds, sum(sum(v.values()) for v in run.rejected.values()),
               run.metrics["state_digest"],
               {"predicted_ticks": run.predicted_ticks, "plant_alarms": run.alarms["plant-supply"],
                "max_info_age_s": run.max_info_age_s, "wire": run.wire,
                "rejected_by_reason": _merge(run.rejected),
                "isolated": {f"{svc.removeprefix('sensor-')}/{n}": (t, why) for svc, v in run.votes.items()
                             for n, status, t, why in v if status == "isolated"}})


def _merge(per_service: dict[str, dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in per_service.values():
        for r, n in v.items():
            out[r] = out.get(r, 0) + n
    return out


def run_real(case: Case, out: Path, *, timeout_s: float = 240.0) -> tuple[int, str]:
    """``shipsync up --clock lockstep`` with the case's faults: (exit code, its output)."""
    cmd = [sys.executable, "-m", "shipsync", "up", str(case.path()), "--clock", "lockstep", "--viewer", "none",
           "--out", str(out), *case.argv()]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            process_group=0)
    try:
        text, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        text, _ = proc.communicate()
        return -9, text
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, text


def read_run(path: Path, dt: float = 0.1) -> dict[str, Any]:
    """What a run's MCAP holds, read with the mcap library and its protobuf decoder (CRCs checked):
    messages per bus channel, the logger's received count, the states, modes and fault events, and the
    messages per display channel (Foxglove's, outside the bus)."""
    from google.protobuf.message import DecodeError
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    counts: dict[str, int] = {}
    states: dict[str, dict[int, tuple[float, float, float]]] = {"main": {}, "supply": {}}
    modes: list[tuple[float, int, str]] = []
    faults: dict[str, int] = {}
    isolated: dict[str, float] = {}  # SHIP/REFERENCE → when the vote isolated it
    undecodable = 0
    display: dict[str, int] = {}
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    prefix_len: int | None = None
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        received = None
        for m in reader.iter_metadata():
            if m.name == "shipsync.audit":
                received = int(m.metadata["_received"])
        f.seek(0)
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            if not topic.startswith("shipsync/"):  # Foxglove's display channels: not bus traffic
                display[topic] = display.get(topic, 0) + 1
                continue
            if prefix_len is None:
                prefix_len = len("/".join(topic.split("/")[:2])) + 1
            suffix = topic[prefix_len:]
            counts[suffix] = counts.get(suffix, 0) + 1
            dec = decoders.get(channel.id)
            if dec is None:
                dec = decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
            if not (suffix.startswith(("state/", "faults/", "refs/")) or suffix == "mode"):
                continue
            try:
                msg = dec(message.data)
            except DecodeError:  # a corrupted payload is recorded as it was received
                undecodable += 1
                continue
            if suffix.startswith("state/"):
                states[msg.ship][round(msg.stamp / dt)] = (msg.eta.x, msg.eta.y, msg.eta.yaw)
            elif suffix.startswith("refs/"):
                if msg.status == 2:  # RefStatusKind.ISOLATED
                    isolated.setdefault(f"{msg.ship}/{msg.name}", msg.isolated_at_s)
            elif suffix == "mode":
                if not modes or modes[-1][1] != msg.mode:
                    modes.append((msg.stamp, msg.mode, msg.reason))
            else:
                faults[msg.kind] = faults.get(msg.kind, 0) + 1
    return {"counts": counts, "received": received, "states": states, "modes": modes, "faults": faults,
            "undecodable": undecodable, "messages": sum(counts.values()), "isolated": isolated, "display": display}


def row_from_real(case: Case, sc: Scenario, out: Path) -> Row:
    rec = read_run(out / "run.mcap", sc.dt)
    ks = sorted(set(rec["states"]["main"]) & set(rec["states"]["supply"]))
    t = [k * sc.dt for k in ks]
    em = [rec["states"]["main"][k] for k in ks]
    es = [rec["states"]["supply"][k] for k in ks]
    modes = [(ti, m) for ti, m, _ in rec["modes"]]
    if modes and modes[0][0] > 0:
        modes.insert(0, (0.0, int(ModeKind.SYNCHRONIZED)))
    brk = next((ti for ti, m in modes if m == ModeKind.BREAKAWAY), None)
    mx, rms, sep, last = errors(sc, t, em, es, brk)
    metrics = json.loads((out / "metrics.json").read_text())
    rejected = 0
    for p in (out / "stats").glob("*.json"):
        rejected += int(json.loads(p.read_text()).get("rejected", 0))
    return Row(case, mx, rms, sep, last, modes, rec["faults"], rejected, metrics["state_digest"],
               {"mcap": {k: v for k, v in rec.items() if k != "states"}})


# --------------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------------

def render(rows: list[Row], real: dict[str, Row] | None = None) -> str:
    lines = [
        "| case | faults injected | max error m | RMS error m | min separation m | modes | rejected | "
        "command |",
        "|---|---|---:|---:|---:|---|---:|---|",
    ]
    for r in rows:
        injected = ", ".join(f"{n} {k}" for k, n in sorted(r.faults.items())) or "—"
        where = " (real processes: same digest)" if real and r.case.name in real and \
            real[r.case.name].digest == r.digest else ""
        note = f" — {r.case.note}" if r.case.note else ""
        iso = r.extra.get("isolated") or {}
        if iso:
            note += " — isolated: " + ", ".join(f"{k} at {t:.1f} s ({why})" for k, (t, why) in sorted(iso.items()))
        err = f"{r.max_error_m:.2f}" + (" (to breakaway)" if r.breakaway_s is not None else "")
        lines.append(f"| {r.case.name}{note}{where} | {injected} | {err} | {r.rms_error_m:.2f} | "
                     f"{r.min_separation_m:.1f} | {r.mode_text()} | {r.rejected} | `{r.case.command()}` |")
    return "\n".join(lines)


def write(doc: Path, table: str) -> None:
    text = doc.read_text(encoding="utf-8")
    begin, end = "<!-- fault-table:begin -->", "<!-- fault-table:end -->"
    a, b = text.index(begin) + len(begin), text.index(end)
    doc.write_text(text[:a] + "\n" + table + "\n" + text[b:], encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", action="store_true", help="also run the suite's cases as real processes")
    ap.add_argument("--write", type=Path, default=None, metavar="DOC", help="put the table into DOC")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "faults", help="real runs go here")
    args = ap.parse_args(argv)
    sc = scenario()
    t0 = time.perf_counter()
    rows = [measure(c, sc) for c in CASES]  # a case with a scenario of its own loads it
    in_process_s = time.perf_counter() - t0
    real: dict[str, Row] = {}
    real_s: dict[str, float] = {}
    if args.real:
        for c in CASES:
            if not c.suite:
                continue
            out = args.out / c.command().rsplit("/", 1)[1]
            t1 = time.perf_counter()
            code, text = run_real(c, out)
            real_s[c.name] = time.perf_counter() - t1
            if code != 0:
                print(text[-2000:], file=sys.stderr)
                raise SystemExit(f"{c.name}: shipsync up exited {code}")
            real[c.name] = row_from_real(c, scenario(c), out)
            print(f"{c.name}: {real_s[c.name]:.1f} s, digest "
                  f"{'same' if real[c.name].digest == rows[CASES.index(c)].digest else 'DIFFERENT'}",
                  file=sys.stderr)
    table = render(rows, real)
    if args.write:
        write(args.write, table)
    result = {
        "in_process_s": in_process_s,
        "rows": [{"case": r.case.name, "max_error_m": r.max_error_m, "rms_error_m": r.rms_error_m,
                  "min_separation_m": r.min_separation_m, "final_separation_m": r.final_separation_m,
                  "modes": r.mode_text(), "faults": r.faults, "rejected": r.rejected,
                  "command": r.case.command(), **{k: v for k, v in r.extra.items() if k != "wire"}}
                 for r in rows],
        "real": {n: {"digest_matches": r.digest == rows[[c.name for c in CASES].index(n)].digest,
                     "wall_s": real_s[n], "max_error_m": r.max_error_m, "min_separation_m": r.min_separation_m,
                     "modes": r.mode_text()} for n, r in real.items()},
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
