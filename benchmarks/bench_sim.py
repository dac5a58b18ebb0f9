"""In-process speed: ``shipsync sim`` on ``paper`` against a straightforward numpy version of the same loop.

Measures, side by side (runs interleaved so that machine noise hits all alike):

- the headline: N runs each of the ``shipsync sim`` command on ``paper`` with its MCAP (the default), with
  ``--no-mcap``, and on ``sea-state-4`` (MCAP), each its own process; the real-time factor is the loop's, from
  its ``metrics.json``, reported as the median; with ``--baseline CMD`` the same runs of another build
  (e.g. ``"env PYTHONPATH=/path/to/other python -m shipsync"``) are interleaved with them, run for run;
- the loop of :func:`shipsync.services.sim.simulate` in this process with and without MCAP: real-time
  factor, and wall and CPU time per tick (CPU time is less sensitive to other work on the machine);
- :class:`NumpyLoop`: the same tick loop written the obvious way with numpy 3×3 matrices and
  ``np.linalg.solve`` (equations (1), (6), (7)–(11), fixed-step RK4, the main ship's helm), and the
  ratio shipsync / numpy. The reference is checked to follow the same trajectory (final errors agree);
- scaling: cost per simulated second against the run length, and cost against the tick rate.

Prints one JSON object, with the load average before and after.
``python -m benchmarks.bench_sim [--repeats N] [--quick] [--only-cli] [--baseline CMD]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from shipsync.config.scenario import Scenario, load_scenario
from shipsync.nodes.builtin import reference_for
from shipsync.ship.vessel import PRESETS

from benchmarks import ROOT, emit, log, median

PAPER = ROOT / "shared" / "scenarios" / "paper.toml"
TARGET_RTF = 1000.0
# the headline runs: (label, scenario, extra arguments, target real-time factor)
COMMANDS: tuple[tuple[str, str, tuple[str, ...], float], ...] = (
    ("paper", "paper", (), TARGET_RTF),
    ("paper_no_mcap", "paper", ("--no-mcap",), TARGET_RTF),
    ("sea_state_4", "sea-state-4", (), 500.0),
)


# --------------------------------------------------------------------------------------------
# the reference: the same loop, written the straightforward numpy way
# --------------------------------------------------------------------------------------------

S = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
E3 = np.array([0.0, 0.0, 1.0])


def J(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def wrap3(x: np.ndarray) -> np.ndarray:
    y = x.copy()
    y[2] = wrap(y[2])
    return y


class NumpyShip:
    """Matrices of one vessel, SI from bis: M = m T⁻¹M″T⁻¹, D = m√(g/L) T⁻¹D″T⁻¹."""

    def __init__(self, preset: str) -> None:
        p = PRESETS[preset]
        Ti = np.diag([1.0, 1.0, p.L])
        self.M = p.m * Ti @ np.array(p.M_bis) @ Ti
        self.D = p.m * np.sqrt(p.g / p.L) * Ti @ np.array(p.D_bis) @ Ti
        self.A = S @ self.M - self.M @ S  # ∂M_η/∂ψ = J A Jᵀ

    def C(self, nu: np.ndarray) -> np.ndarray:
        M = self.M
        a = M[1, 1] * nu[1] + M[1, 2] * nu[2]
        return np.array([[0.0, 0.0, -a], [0.0, 0.0, M[0, 0] * nu[0]], [a, -M[0, 0] * nu[0], 0.0]])

    def deriv(self, eta: np.ndarray, nu: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(1): η̇ = J ν, M ν̇ = τ − C(ν)ν − Dν."""
        return J(eta[2]) @ nu, np.linalg.solve(self.M, tau - self.C(nu) @ nu - self.D @ nu)

    def M_eta(self, psi: float) -> np.ndarray:
        j = J(psi)
        return j @ self.M @ j.T

    def D_eta(self, psi: float) -> np.ndarray:
        j = J(psi)
        return j @ self.D @ j.T

    def C_eta(self, psi: float, x: np.ndarray) -> np.ndarray:
        """Christoffel form C_η(ψ, x) = ½[M′x₃ + (M′x)e₃ᵀ − e₃(M′x)ᵀ], M′ = J A Jᵀ."""
        j = J(psi)
        Mp = j @ self.A @ j.T
        Mpx = Mp @ x
        return 0.5 * (Mp * x[2] + np.outer(Mpx, E3) - np.outer(E3, Mpx))


def rk4(f: Any, x: np.ndarray, dt: float) -> np.ndarray:
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class NumpyLoop:
    """The tick loop of ``shipsync sim`` for a scenario without noise, environment or moving offsets.

    Same pipeline as the distributed run: at tick k every component reads what the others published at
    tick k−1 (plants, sensors, observer, controller, helm), with the same equations and gains.
    """

    def __init__(self, sc: Scenario) -> None:
        env, sen, off = sc.environment, sc.sensors, sc.offset
        if env.current_speed or any(env.bias_sigma) or any(
                s.sigma_pos or s.sigma_psi or any(s.bias) or s.wave_amp or s.wave_psi_amp for s in sen.values()):
            raise ValueError(f"{sc.path}: the numpy reference covers noise-free scenarios without environment")
        if off.approach_from or sc.breakaway.at_s >= 0 or sc.controller.law != "sync":
            raise ValueError(f"{sc.path}: the numpy reference covers law (6) with a constant offset")
        self.sc = sc
        self.dt = sc.dt
        self.every = sc.sensor_every
        self.main, self.supply = NumpyShip(sc.main.vessel), NumpyShip(sc.supply.vessel)
        self.sat_m, self.sat_s = np.array(sc.main.saturation), np.array(sc.supply.saturation)
        self.r = np.array([off.x, off.y, off.psi])
        self.body_offset = off.frame == "body"
        c = sc.controller
        md = np.diag(self.supply.M)
        self.Kp, self.Kd = np.diag(c.omega_c ** 2 * md), np.diag(2.0 * c.omega_c * md)
        self.L1, self.L2 = 2.0 * c.omega_o * np.eye(3), c.omega_o ** 2 * np.eye(3)
        self.max_age = c.max_meas_age_s
        self.init_from_fix = c.observer_init == "first-fix"
        m = sc.main
        mm = np.diag(self.main.M)
        w = m.helm_omega
        self.hKp, self.hKd = w**2 * mm, 2.0 * w * mm
        self.hKi = m.helm_integral * w * self.hKp
        self.h_imax = self.sat_m / np.maximum(self.hKi, 1e-12)
        ref = reference_for(sc)  # the planned motion is data computed at load, as in shipsync
        self.ref_eta, self.ref_vel, self.ref_acc = (np.array(a) for a in (ref.eta, ref.eta_dot, ref.eta_ddot))
        self.eval_start = sc.evaluation.start_s
        self.eta0 = {s: np.array(sc.ship(s).eta0) for s in ("main", "supply")}
        self.nu0 = {s: np.array(sc.ship(s).nu0) for s in ("main", "supply")}

    def station(self, eta_m: np.ndarray) -> np.ndarray:
        return eta_m + (J(eta_m[2]) @ self.r if self.body_offset else self.r)

    def plant_step(self, ship: NumpyShip, eta: np.ndarray, nu: np.ndarray, tau: np.ndarray,
                   sat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.clip(tau, -sat, sat)

        def f(x: np.ndarray) -> np.ndarray:
            de, dn = ship.deriv(x[:3], x[3:], tau)
            return np.concatenate([de, dn])

        x = rk4(f, np.concatenate([eta, nu]), self.dt)
        return x[:3], x[3:]

    def observer_step(self, x: np.ndarray, eta_s: np.ndarray, e: np.ndarray, correct: bool) -> np.ndarray:
        """(7)–(10) with η_s and e held over the step; x = [ê, ê̇, η̂_s, η̂̇_s]."""
        sh, psi = self.supply, eta_s[2]
        Me, De = sh.M_eta(psi), sh.D_eta(psi)
        L1, L2 = (self.L1, self.L2) if correct else (np.zeros((3, 3)), np.zeros((3, 3)))

        def f(x: np.ndarray) -> np.ndarray:
            eh, edh, ph, pdh = x[0:3], x[3:6], x[6:9], x[9:12]
            et = wrap3(e - eh) if correct else np.zeros(3)
            pt = wrap3(eta_s - ph) if correct else np.zeros(3)
            Q = sh.C_eta(psi, pdh) @ edh + De @ edh + self.Kd @ edh
            d_edh = -np.linalg.solve(Me, Q + self.Kp @ eh) + L2 @ et
            d_pdh = -np.linalg.solve(Me, Q + self.Kp @ e) + L2 @ pt
            return np.concatenate([edh + L1 @ et, d_edh, pdh + L1 @ pt, d_pdh])

        return rk4(f, x, self.dt)

    def control(self, est: dict[str, np.ndarray]) -> np.ndarray:
        """(6): τ_η = M_s η̂̈_m + C_s(η_s, η̂̇_s) η̂̇_m + D_s η̂̇_m − K_d ê̇ − K_p e, τ = Jᵀ τ_η."""
        sh, psi = self.supply, est["eta_s"][2]
        v = est["eta_m_dot_hat"]
        tau_eta = (sh.M_eta(psi) @ est["eta_m_ddot_hat"] + sh.C_eta(psi, est["eta_s_dot_hat"]) @ v
                   + sh.D_eta(psi) @ v - self.Kd @ est["e_dot_hat"] - self.Kp @ est["e"])
        return np.clip(J(psi).T @ tau_eta, -self.sat_s, self.sat_s)

    def helm(self, hs: dict[str, Any], stamp: float, eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
        """The main ship's autopilot (under way) or DP (station-keeping) on its own state."""
        k = min(max(round(stamp / self.dt), 0), len(self.ref_eta) - 1)
        eta_d, v_d, a_d = self.ref_eta[k], self.ref_vel[k], self.ref_acc[k]
        U_d = float(np.hypot(v_d[0], v_d[1]))
        dp = U_d < 0.3
        if dp != hs["dp"]:
            hs["dp"], hs["z"] = dp, np.zeros(3)
        M, D = self.main.M, self.main.D
        if not dp:
            u_dot_d = a_d[0] * np.cos(eta_d[2]) + a_d[1] * np.sin(eta_d[2])
            e_psi = wrap(eta[2] - eta_d[2])
            z = np.zeros(3)
            z[2] = np.clip(hs["z"][2] + self.dt * e_psi, -self.h_imax[2], self.h_imax[2])
            hs["z"] = z
            X = M[0, 0] * u_dot_d + D[0, 0] * U_d - self.hKd[0] * (nu[0] - U_d)
            N = (M[2, 2] * a_d[2] + D[2, 2] * v_d[2] - self.hKp[2] * e_psi - self.hKd[2] * (nu[2] - v_d[2])
                 - self.hKi[2] * z[2])
            return np.clip(np.array([X, 0.0, N]), -self.sat_m, self.sat_m)
        j = J(eta[2])
        eta_dot = j @ nu
        e = wrap3(eta - eta_d)
        hs["z"] = np.clip(hs["z"] + self.dt * e, -self.h_imax, self.h_imax)
        sh = self.main
        tau_eta = (sh.M_eta(eta[2]) @ a_d + sh.C_eta(eta[2], eta_dot) @ v_d + sh.D_eta(eta[2]) @ v_d
                   - self.hKd * (eta_dot - v_d) - self.hKp * e - self.hKi * hs["z"])
        return np.clip(j.T @ tau_eta, -self.sat_m, self.sat_m)

    def run(self) -> dict[str, Any]:
        """Run the scenario; returns the metrics ``shipsync sim`` reports (for the agreement check)."""
        sc, dt = self.sc, self.dt
        inbox: dict[str, Any] = {}
        eta = dict(self.eta0)
        nu = dict(self.nu0)
        obs = np.zeros(12)
        before = np.zeros(3)
        hs: dict[str, Any] = {"dp": True, "z": np.zeros(3)}
        digest = hashlib.sha256()
        max_xy = sq = 0.0
        n_eval = 0
        min_sep = math.inf
        final_e = np.zeros(3)
        est_last: dict[str, np.ndarray] | None = None
        t0 = time.perf_counter()
        for k in range(sc.steps + 1):
            t = k * dt
            new: dict[str, Any] = {}
            for ship, model, sat in (("main", self.main, self.sat_m), ("supply", self.supply, self.sat_s)):
                if k > 0:
                    cmd = inbox.get(f"cmd/{ship}")
                    eta[ship], nu[ship] = self.plant_step(model, eta[ship], nu[ship],
                                                          cmd if cmd is not None else np.zeros(3), sat)
                new[f"state/{ship}"] = (t, eta[ship], nu[ship])
                st = inbox.get(f"state/{ship}")
                if st is not None and k % self.every == 0:
                    new[f"meas/{ship}"] = (st[0], wrap3(st[1]))
            mm, ms = inbox.get("meas/main"), inbox.get("meas/supply")
            if mm is not None and ms is not None:
                correct = t - min(mm[0], ms[0]) <= self.max_age
                e = wrap3(ms[1] - self.station(mm[1]))
                if self.init_from_fix and est_last is None:
                    obs = np.concatenate([e, np.zeros(3), ms[1], np.zeros(3)])
                obs = self.observer_step(obs, ms[1], e, correct)
                after = obs[9:12] - obs[3:6]  # (11): η̂̇_m = η̂̇_s − ê̇
                est_last = new["est"] = {
                    "e": e, "eta_s": ms[1], "e_dot_hat": obs[3:6], "eta_s_dot_hat": obs[9:12],
                    "eta_m_hat": obs[6:9] - obs[0:3], "eta_m_dot_hat": after,
                    "eta_m_ddot_hat": (after - before) / dt if correct else np.zeros(3),
                }
                before = after
            est = inbox.get("est")
            new["cmd/supply"] = self.control(est) if est is not None else np.zeros(3)
            st = inbox.get("state/main")
            new["cmd/main"] = self.helm(hs, st[0], st[1], st[2]) if st is not None else np.zeros(3)
            inbox.update(new)
            # the same per-step metrics as shipsync's accumulator
            em, es = eta["main"], eta["supply"]
            digest.update(np.concatenate([em, nu["main"], es, nu["supply"]]).tobytes())
            final_e = wrap3(es - self.station(em))
            exy = float(np.hypot(final_e[0], final_e[1]))
            if t >= self.eval_start:
                max_xy, sq, n_eval = max(max_xy, exy), sq + exy * exy, n_eval + 1
            min_sep = min(min_sep, float(np.hypot(*(es[:2] - em[:2]))))
        wall = time.perf_counter() - t0
        station = self.station(eta["main"])
        obs_err = (float(np.hypot(*(est_last["eta_m_hat"][:2] - station[:2]))) if est_last is not None
                   else math.nan)
        return {
            "duration_s": sc.steps * dt, "steps": sc.steps + 1, "wall_s": wall,
            "realtime_factor": sc.steps * dt / wall,
            "final_error_xy_m": float(np.hypot(final_e[0], final_e[1])),
            "final_error_psi_deg": math.degrees(abs(final_e[2])),
            "max_error_xy_m": max_xy, "rms_error_xy_m": math.sqrt(sq / n_eval) if n_eval else math.nan,
            "min_separation_m": min_sep, "final_observer_error_m": obs_err,
        }


# --------------------------------------------------------------------------------------------
# measurements
# --------------------------------------------------------------------------------------------

def shipsync_run(sc: Scenario, mcap: bool) -> dict[str, Any]:
    from shipsync.services.sim import simulate

    with tempfile.TemporaryDirectory(prefix="bench-sim-") as d:
        t0, c0 = time.perf_counter(), time.process_time()
        metrics, _ = simulate(sc, Path(d), mcap=mcap)
        metrics["cpu_total_s"] = time.process_time() - c0  # this process: the loop, building, the MCAP's close
        metrics["wall_total_s"] = time.perf_counter() - t0  # incl. building nodes, opening/closing MCAP
        if mcap:
            metrics["mcap_bytes"] = (Path(d) / "run.mcap").stat().st_size
    return metrics


def command_run(prefix: list[str], scenario: str, extra: tuple[str, ...]) -> dict[str, Any]:
    """One ``shipsync sim SCENARIO --quiet --no-report [extra]`` process: its loop's real-time factor (from
    ``metrics.json``), the process's wall time and its CPU time (user + system, the whole process)."""
    with tempfile.TemporaryDirectory(prefix="bench-cmd-") as d:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([*prefix, "sim", scenario, "--out", d, "--quiet", "--no-report", *extra], check=True,
                       stdout=subprocess.DEVNULL, timeout=600, cwd=d)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        m = json.loads((Path(d) / "metrics.json").read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"realtime_factor": m["realtime_factor"], "loop_wall_s": m["wall_s"], "steps": m["steps"],
            "process_wall_s": wall, "process_cpu_s": cpu, "state_digest": m["state_digest"]}


def command_runs(builds: dict[str, list[str]], reps: int) -> dict[str, Any]:
    """``reps`` rounds; in each, every headline command once per build, in turn (interleaved)."""
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {b: {c[0]: [] for c in COMMANDS} for b in builds}
    for _ in range(reps):
        for label, scenario, extra, _target in COMMANDS:
            for b, prefix in builds.items():
                runs[b][label].append(command_run(prefix, scenario, extra))
    out: dict[str, Any] = {}
    for b, by_cmd in runs.items():
        out[b] = {}
        for label, scenario, extra, target in COMMANDS:
            rs = by_cmd[label]
            rtf = [r["realtime_factor"] for r in rs]
            out[b][label] = {
                "command": shlex.join(["shipsync", "sim", scenario, *extra]),
                "rtf": rtf, "rtf_median": median(rtf), "target_rtf": target,
                "meets_target": median(rtf) >= target,
                "loop_us_per_tick_median": 1e6 * median([r["loop_wall_s"] / r["steps"] for r in rs]),
                "process_wall_median_s": median([r["process_wall_s"] for r in rs]),
                "process_cpu_median_s": median([r["process_cpu_s"] for r in rs]),
                "state_digest": sorted({r["state_digest"] for r in rs}),
            }
    return out


def cli_run(scenario: Path) -> dict[str, Any]:
    """The whole ``shipsync sim`` command as a user runs it (without the figure)."""
    exe = Path(sys.executable).with_name("shipsync")
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as d:
        t0 = time.perf_counter()
        subprocess.run([str(exe), "sim", str(scenario), "--out", d, "--quiet", "--no-report"], check=True,
                       stdout=subprocess.DEVNULL, timeout=600)
        wall = time.perf_counter() - t0
        m = json.loads((Path(d) / "metrics.json").read_text())
    return {"process_wall_s": wall, "realtime_factor": m["realtime_factor"], "duration_s": m["duration_s"]}


def lockstep_run(scenario: Path, duration: float) -> dict[str, Any]:
    """``shipsync up --clock lockstep``: every service its own process, ticks as fast as acknowledged."""
    exe = Path(sys.executable).with_name("shipsync")
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as d:
        subprocess.run([str(exe), "up", str(scenario), "--clock", "lockstep", "--duration", f"{duration:g}",
                        "--no-logger", "--viewer", "none", "--out", d], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
        m = json.loads((Path(d) / "metrics.json").read_text())
    return m


def rate_file(hz: float, folder: Path) -> Path:
    """A scenario file: paper at another tick (and sensor) rate."""
    p = folder / f"paper-{hz:g}hz.toml"
    p.write_text(f'base = "{PAPER}"\n\n[rates]\ntick_hz = {hz:g}\nsensor_hz = {hz:g}\n')
    return p


def agreement(a: dict[str, Any], b: dict[str, Any]) -> dict[str, float]:
    """Largest differences between two runs' metrics (the same loop gives round-off differences)."""
    keys = ("final_error_xy_m", "final_error_psi_deg", "min_separation_m", "final_observer_error_m")
    return {k: abs(a[k] - b[k]) for k in keys if a.get(k) is not None and b.get(k) is not None}


def with_rate(sc: Scenario, hz: float) -> Scenario:
    return dataclasses.replace(sc, tick_hz=float(hz), sensor_hz=float(hz))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5, help="runs per figure (medians are reported)")
    p.add_argument("--ref-duration", type=float, default=600.0,
                   help="simulated seconds for the numpy side-by-side pairs (the reference is slow)")
    p.add_argument("--quick", action="store_true", help="one repeat, short runs (a smoke check)")
    p.add_argument("--no-lockstep", action="store_true", help="skip the lockstep scaling runs")
    p.add_argument("--only-cli", action="store_true", help="only the headline `shipsync sim` command runs")
    p.add_argument("--baseline", metavar="CMD", default="",
                   help="another build's shipsync command, e.g. 'env PYTHONPATH=/x python -m shipsync': its "
                        "headline runs are interleaved with this one's")
    a = p.parse_args(argv)
    reps = 1 if a.quick else max(1, a.repeats)
    base = load_scenario(PAPER)
    ref_sc = base.with_overrides(duration_s=30.0 if a.quick else a.ref_duration)
    out: dict[str, Any] = {"benchmark": "sim", "scenario": str(PAPER.relative_to(ROOT)),
                           "duration_s": base.duration_s, "tick_hz": base.tick_hz, "repeats": reps,
                           "numpy": np.__version__,
                           "openblas_env": {k: v for k, v in os.environ.items() if k.startswith("OPENBLAS")}}
    full = base.with_overrides(duration_s=150.0) if a.quick else base
    out["load_before"] = [round(x, 2) for x in os.getloadavg()]

    # 0. the headline: the `shipsync sim` command, this build (and a baseline), interleaved
    builds = {"this": [sys.executable, "-P", "-m", "shipsync"]}  # -P: the current folder cannot shadow it
    if a.baseline:
        builds["baseline"] = shlex.split(a.baseline)
    log(f"bench_sim: shipsync sim commands × {reps} ({', '.join(builds)})")
    out["commands"] = command_runs(builds, reps)
    if a.baseline:
        out["baseline_command"] = a.baseline
    head = out["commands"]["this"]["paper"]
    out["target_rtf"] = TARGET_RTF
    out["meets_target"] = head["meets_target"]
    if a.only_cli:
        out["load_after"] = [round(x, 2) for x in os.getloadavg()]
        emit(out)
        return 0

    # 1. shipsync sim, with and without MCAP, interleaved
    log(f"bench_sim: shipsync sim {full.duration_s:g} s × {reps} (MCAP on/off)")
    shipsync_run(full, mcap=False)  # warm-up: imports, protobuf classes, first-call caches
    on, off = [], []
    for _ in range(reps):
        on.append(shipsync_run(full, mcap=True))
        off.append(shipsync_run(full, mcap=False))
    out["shipsync"] = {
        "rtf_mcap": [m["realtime_factor"] for m in on],
        "rtf_no_mcap": [m["realtime_factor"] for m in off],
        "rtf_mcap_median": median([m["realtime_factor"] for m in on]),
        "rtf_no_mcap_median": median([m["realtime_factor"] for m in off]),
        "wall_mcap_median_s": median([m["wall_s"] for m in on]),
        "wall_no_mcap_median_s": median([m["wall_s"] for m in off]),
        "us_per_tick_mcap": 1e6 * median([m["wall_s"] / m["steps"] for m in on]),
        "us_per_tick_no_mcap": 1e6 * median([m["wall_s"] / m["steps"] for m in off]),
        "cpu_us_per_tick_mcap": 1e6 * median([m["cpu_total_s"] / m["steps"] for m in on]),
        "cpu_us_per_tick_no_mcap": 1e6 * median([m["cpu_total_s"] / m["steps"] for m in off]),
        "mcap_cost_ratio": median([m1["wall_s"] / m0["wall_s"] for m1, m0 in zip(on, off, strict=True)]),
        "mcap_bytes": on[0].get("mcap_bytes"),
        "final_error_xy_m": off[0]["final_error_xy_m"],
    }

    # 2. the whole command
    log(f"bench_sim: shipsync sim command × {reps}")
    cli = [cli_run(PAPER) for _ in range(1 if a.quick else reps)]
    out["cli"] = {"process_wall_median_s": median([c["process_wall_s"] for c in cli]),
                  "rtf_end_to_end_median": median([c["duration_s"] / c["process_wall_s"] for c in cli]),
                  "rtf_loop_median": median([c["realtime_factor"] for c in cli])}

    # 3. numpy reference, side by side on the same (shorter) run
    log(f"bench_sim: numpy reference vs shipsync, {ref_sc.duration_s:g} s × {reps} pairs")
    pairs = []
    for _ in range(reps):
        r = NumpyLoop(ref_sc).run()
        s = shipsync_run(ref_sc, mcap=False)
        pairs.append((s, r))
    out["numpy_reference"] = {
        "duration_s": ref_sc.duration_s,
        "rtf_numpy": [r["realtime_factor"] for _, r in pairs],
        "rtf_shipsync": [s["realtime_factor"] for s, _ in pairs],
        "rtf_numpy_median": median([r["realtime_factor"] for _, r in pairs]),
        "rtf_shipsync_median": median([s["realtime_factor"] for s, _ in pairs]),
        "speedup": [r["wall_s"] / s["wall_s"] for s, r in pairs],
        "speedup_median": median([r["wall_s"] / s["wall_s"] for s, r in pairs]),
        "us_per_tick_numpy": 1e6 * median([r["wall_s"] / r["steps"] for _, r in pairs]),
        "agreement": agreement(pairs[0][0], pairs[0][1]),
        "shipsync_metrics": {k: pairs[0][0][k] for k in ("final_error_xy_m", "min_separation_m",
                                                         "final_observer_error_m")},
        "numpy_metrics": {k: pairs[0][1][k] for k in ("final_error_xy_m", "min_separation_m",
                                                      "final_observer_error_m")},
    }

    # 4. scaling with run length and tick rate (no MCAP: the loop itself)
    lengths = (150.0, 300.0) if a.quick else (150.0, 375.0, 750.0, 1500.0, 3000.0)
    rates = (10.0, 20.0) if a.quick else (5.0, 10.0, 20.0, 50.0, 100.0)
    scale_reps = 1 if a.quick else 3
    log(f"bench_sim: scaling, lengths {lengths}, rates {rates}")
    by_len = []
    for d in lengths:
        ms = [shipsync_run(base.with_overrides(duration_s=d), mcap=False) for _ in range(scale_reps)]
        w = min(m["wall_s"] for m in ms)  # best of N: the least disturbed by other work
        by_len.append({"duration_s": d, "ticks": ms[0]["steps"], "wall_s": w,
                       "us_per_tick": 1e6 * w / ms[0]["steps"], "rtf": d / w})
    rate_dur = 150.0 if a.quick else 300.0
    by_rate = []
    for hz in rates:
        sc = with_rate(base.with_overrides(duration_s=rate_dur), hz)
        ms = [shipsync_run(sc, mcap=False) for _ in range(scale_reps)]
        w = min(m["wall_s"] for m in ms)  # best of N: the least disturbed by other work
        by_rate.append({"tick_hz": hz, "duration_s": rate_dur, "ticks": ms[0]["steps"], "wall_s": w,
                        "us_per_tick": 1e6 * w / ms[0]["steps"], "rtf": rate_dur / w,
                        "final_error_xy_m": ms[0]["final_error_xy_m"]})
    out["scaling"] = {"by_length": by_len, "by_rate": by_rate}

    # 5. lockstep: the same loop, every component its own process, one Zenoh round per tick
    if not a.no_lockstep:
        ls_len = (20.0,) if a.quick else (30.0, 60.0, 120.0)
        ls_rates = (10.0,) if a.quick else (10.0, 20.0, 50.0)
        log(f"bench_sim: lockstep scaling, lengths {ls_len} s at 10 Hz, rates {ls_rates} Hz over {ls_len[0]:g} s")
        rows = []
        with tempfile.TemporaryDirectory(prefix="bench-rates-") as d:
            jobs = [(PAPER, L, 10.0) for L in ls_len] + [(rate_file(hz, Path(d)), ls_len[0], hz)
                                                        for hz in ls_rates if hz != 10.0]
            for path, L, hz in jobs:
                try:
                    ms = [lockstep_run(path, L) for _ in range(scale_reps)]
                except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
                    rows.append({"duration_s": L, "tick_hz": hz, "error": str(exc)[:200]})
                    continue
                w = min(m["wall_s"] for m in ms)  # best of N: the least disturbed by other work
                ticks = ms[0]["steps"]
                rows.append({"duration_s": L, "tick_hz": hz, "ticks": ticks, "wall_s": w,
                             "ms_per_tick": 1e3 * w / ticks, "rtf": L / w})
        out["scaling"]["lockstep"] = rows
    out["load_after"] = [round(x, 2) for x in os.getloadavg()]
    emit(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
