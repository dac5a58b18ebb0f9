"""The engine: one loop steps a run's nodes tick by tick; a delivery carries what they put to their readers.

At tick k every node reads what was delivered up to tick k−1 and puts its outputs of tick k, in the order
``shipsync up --clock lockstep`` uses, so the distributed run reproduces this one bit for bit (same
``state_digest``). The loop (:func:`run_loop`) is the same for every run; the delivery differs:

- :class:`DirectDelivery` (no faults): one inbox shared by every node, messages handed over as objects
  and encoded only when they are written to the MCAP. The fast path.
- :class:`WireDelivery` (faults or restarts): what a service does on the bus. Every message is encoded
  and put through the service's :class:`~shipsync.engine.faults.FaultLayer` (held messages released at the
  start of the service's tick, FaultEvents on ``faults/{service}``), then decoded and checked by each
  receiver's own validator into that receiver's inbox; a restarted service starts over with a fresh node,
  an empty inbox and fresh fault streams; a restarted plant resumes from the newest state of its ship that
  reached the bus before its restart tick, as ``shipsync up`` hands it over (:mod:`shipsync.runtime.resume`).
  The MCAP then records what reached the wire, after the faults.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shipsync.config.scenario import Scenario
from shipsync.engine.faults import _EPS, FAULT_KEY, Fault, FaultLayer, scenario_faults, withdraw
from shipsync.engine.metrics import MetricsAccumulator
from shipsync.engine.validate import InputValidator, validator_for
from shipsync.nodes.graph import NODES, STEPPED
from shipsync.nodes.registry import Node, build_node
from shipsync.wire.contract import HEALTH, FaultEvent, Health, ModeKind, encode, encoder_for, kind_for_suffix

SIM_RUN_ID = "sim"


def _ns(t: float) -> int:
    return round(t * 1e9)


class DirectDelivery:
    """No faults: one inbox for everyone, updated after the tick (a node never sees its own tick)."""

    def __init__(self, sc: Scenario, writer: Any = None) -> None:
        self.names = list(STEPPED)
        self.nodes: list[Node] = [build_node(n, sc) for n in self.names]
        self.latest: dict[str, Any] = {}
        self.stepping: list[tuple[Node, Mapping[str, Any]]] = [(n, self.latest) for n in self.nodes]
        self.writer = writer
        self._puts: dict[str, Callable[[Any, int], None]] = {}  # per key: its MCAP writer, made on its first message
        if writer is None:
            for n in self.nodes:  # nobody reads poses (nor thruster or reference status) in one process
                if hasattr(n, "publish_pose"):  # unless they are logged
                    n.publish_pose = False
                if hasattr(n, "publish_status"):
                    n.publish_status = False

    begin = None  # nothing to do at the start of a tick

    def deliver(self, _k: int, _t: float, outs: list[tuple[str, Any]]) -> None:
        """Tick k's outputs: into the shared inbox (read at k+1) and the MCAP."""
        self.latest.update(outs)
        writer = self.writer
        if writer is None:
            return
        puts = self._puts
        now = time.time_ns()  # publish time: the wall clock, read once for the tick's messages
        for suffix, msg in outs:
            put = puts.get(suffix)
            if put is None:
                kind = kind_for_suffix(suffix)
                put = puts[suffix] = writer.message_writer(suffix, kind, encoder_for(kind),
                                                           numbered=hasattr(msg, "seq"))
            put(msg, now)
        writer.tick()


class WireDelivery:
    """Lockstep's bus in one process: encode → fault layer → each receiver's validator → its inbox.

    ``latest`` holds the messages as the nodes put them (the truth the metrics are taken from); ``wire``
    counts per key what reached the bus, FaultEvents included; ``events`` lists the FaultEvents."""

    def __init__(self, sc: Scenario, faults: Sequence[Fault], *, writer: Any = None,
                 restarts: Mapping[str, float] | None = None, health: bool = True) -> None:
        self.sc, self.faults, self.writer, self.health = sc, tuple(faults), writer, health
        self.names = list(STEPPED)
        n = len(self.names)
        self.nodes: list[Node] = [build_node(name, sc) for name in self.names]
        self.inboxes: list[dict[str, Any]] = [{} for _ in range(n)]
        self.stepping: list[tuple[Node, Mapping[str, Any]]] = list(zip(self.nodes, self.inboxes, strict=True))
        self.latest: dict[str, Any] = {}
        self.receivers: dict[str, list[int]] = {}
        self.producer: dict[str, int] = {}  # every key has one producer: the tick's outputs split by service
        for i, node in enumerate(self.nodes):
            for s in node.inputs:
                self.receivers.setdefault(s, []).append(i)
            for s in node.outputs:
                self.producer[s] = i
        self.validators: list[InputValidator] = [validator_for(sc) for _ in range(n)]
        self.layers = [self._layer(name) for name in self.names]
        self.counters: list[dict[str, int]] = [{} for _ in range(n)]  # seq of the messages without one (pose)
        self.health_seq = [0] * n
        self.health_every = max(1, round(sc.tick_hz / sc.health_hz))
        self.events: list[FaultEvent] = []
        self.wire: dict[str, int] = {}
        self.predicted = 0  # estimates made without a correction
        self._tick: list[tuple[str, bytes, int]] = []  # what reached the bus this tick
        self.restart_k = {self.names.index(name): max(1, math.ceil(t / sc.dt - _EPS))
                          for name, t in (restarts or {}).items()}
        # a restarted plant resumes from its ship's newest state on the bus as the launcher saw it: through
        # a validator of its own (the launcher's reader), the newest stamp kept (a delayed one may come late)
        self.resumes = {f"state/{NODES[self.names[i]].ship}" for i in self.restart_k
                        if NODES[self.names[i]].role == "plant"}
        self.seen_states: dict[str, Any] = {}
        self.state_view = validator_for(sc) if self.resumes else None

    def _layer(self, service: str) -> FaultLayer:
        return FaultLayer(self._raw, self.faults, seed=self.sc.seed, service=service, emit=self._emit,
                          dt=self.sc.dt)

    def _raw(self, suffix: str, payload: bytes, seq: int, t: float, k: int) -> None:
        self._tick.append((suffix, payload, seq))
        self.wire[suffix] = self.wire.get(suffix, 0) + 1
        if self.writer is not None:
            self.writer.record(suffix, payload, _ns(t), seq)

    def _emit(self, ev: FaultEvent, t: float, k: int) -> None:
        # straight to the bus, never itself faulted, never read by a node
        key = FAULT_KEY.format(service=ev.source)
        self.events.append(ev)
        self.wire[key] = self.wire.get(key, 0) + 1
        if self.writer is not None:
            self.writer.record(key, encode(ev), _ns(t), ev.seq)

    def begin(self, k: int, _t: float) -> None:
        for i, kk in self.restart_k.items():
            if kk == k:  # a new process: fresh node, nothing received, nothing held, its own streams
                name = self.names[i]
                self.nodes[i] = build_node(name, self.sc)
                self.inboxes[i].clear()
                self.stepping[i] = (self.nodes[i], self.inboxes[i])
                self.validators[i] = validator_for(self.sc)
                self.layers[i] = self._layer(name)
                self.counters[i] = {}
                self.health_seq[i] = 0
                spec = NODES[name]
                st = self.seen_states.get(f"state/{spec.ship}") if spec.role == "plant" else None
                if st is not None and hasattr(self.nodes[i], "resume"):
                    self.nodes[i].resume(st, k)  # type: ignore[attr-defined]

    def deliver(self, k: int, t: float, outs: list[tuple[str, Any]]) -> None:
        """Tick k's outputs (in stepping order), service by service through its put path; then, every
        service having stepped, what reached the bus goes into its readers' inboxes, read at k+1 (lockstep's
        pending inbox)."""
        producer, pos, n = self.producer, 0, len(outs)
        for i in range(len(self.nodes)):  # every service ticks its put path, even with nothing to put
            end = pos
            while end < n and producer[outs[end][0]] == i:
                end += 1
            self._put(i, k, t, outs[pos:end])
            pos = end
        if pos != n:
            raise RuntimeError(f"tick {k}: {outs[pos][0]} put out of its producer's turn")
        pending: dict[int, list[tuple[str, Any, int]]] = {}
        for suffix, payload, _seq in self._tick:
            if self.state_view is not None and suffix in self.resumes:
                # by the launcher's own clock: the tick it read last, k (the clock put it before these states)
                st, _why = self.state_view.check_payload(suffix, payload, k, t)
                if st is not None and (suffix not in self.seen_states or st.stamp > self.seen_states[suffix].stamp):
                    self.seen_states[suffix] = st
            for i in self.receivers.get(suffix, ()):
                if self.restart_k.get(i) == k:  # put before the restarted process could hear it
                    continue
                # judged by the receiver's clock: tick k, the one it has stepped (as a lockstep service does)
                val = self.validators[i]
                msg, _why = val.check_payload(suffix, payload, k, t)
                if msg is not None:
                    pending.setdefault(i, []).append((suffix, msg, k))
                if val.withdrawn:  # a conflict: take back what is not stepped on yet, or restore the one before
                    withdraw(pending.setdefault(i, []), self.inboxes[i], val.take_withdrawn())
        for i, items in pending.items():
            inbox = self.inboxes[i]
            for suffix, msg, _k in items:
                inbox[suffix] = msg
        self._tick.clear()
        if self.writer is not None:
            self.writer.tick()

    def _put(self, i: int, k: int, t: float, outs: list[tuple[str, Any]]) -> None:
        layer, counters, latest = self.layers[i], self.counters[i], self.latest
        layer.tick(t, k)  # the held messages due by now go out first, as a service's begin_tick does
        for suffix, msg in outs:
            latest[suffix] = msg
            seq = getattr(msg, "seq", None)
            if seq is None:
                seq = counters[suffix] = counters.get(suffix, 0) + 1
            if suffix == "est":
                self.predicted += not msg.corrected
            layer(suffix, encode(msg), int(seq), t, k)
        if self.health and (k + 1) % self.health_every == 0:
            name = self.names[i]
            self.health_seq[i] = seq = self.health_seq[i] + 1
            layer(HEALTH.format(service=name), encode(Health(t, name, seq, name)), seq, t, k)


Delivery = DirectDelivery | WireDelivery


def run_loop(sc: Scenario, delivery: Delivery, acc: MetricsAccumulator, *,
             progress: Callable[[int, int], None] | None = None,
             on_tick: Callable[[int, float], None] | None = None) -> float:
    """Step every node from tick 0 to ``sc.steps`` through ``delivery``; returns the loop's wall time.

    ``progress(k, steps)`` is called now and then, ``on_tick(k, t)`` after every tick."""
    stepping, latest = delivery.stepping, delivery.latest
    begin, deliver = delivery.begin, delivery.deliver
    add, add_estimate, add_verdicts = acc.add, acc.add_estimate, acc.add_verdicts
    steps, dt = sc.steps, sc.dt
    every = max(1, steps // 100)
    t0 = time.perf_counter()
    for k in range(steps + 1):
        t = k * dt
        if begin is not None:
            begin(k, t)
        # every node steps on what was delivered up to k−1 (a restart replaces an item of ``stepping``)
        outs: list[tuple[str, Any]] = []
        extend = outs.extend
        for node, inbox in stepping:
            extend(node.step(k, inbox))
        deliver(k, t, outs)
        add(k, latest["state/main"], latest["state/supply"])
        est = latest.get("est")
        if est is not None:
            add_estimate(est)
        add_verdicts(latest.get("mode"), latest.get("safety"))
        if on_tick is not None:
            on_tick(k, t)
        if progress is not None and k % every == 0:
            progress(k, steps)
    return time.perf_counter() - t0


@dataclass
class SimRun:
    metrics: dict[str, Any]
    acc: MetricsAccumulator
    delivery: Delivery


def run_scenario(sc: Scenario, out: Path | None = None, *, faults: Sequence[Fault] = (), mcap: bool = True,
            wire: bool = False, restarts: Mapping[str, float] | None = None, health: bool = True,
            keep_series: bool = False, progress: Callable[[int, int], None] | None = None,
            on_tick: Callable[[Delivery], Callable[[int, float], None]] | None = None,
            foxglove_hz: float | None = None) -> SimRun:
    """Run ``sc``: the scenario's ``[[faults]]`` then ``faults`` (as ``--fault`` does in a service).

    The wire delivery is used when there are faults or ``restarts`` (or ``wire``), the direct one
    otherwise. ``mcap`` and ``out``: write ``out/run.mcap``, with the Foxglove display channels at
    ``foxglove_hz`` (default :data:`shipsync.log.foxglove.TF_HZ`; 0: none). ``on_tick(delivery)`` makes the
    per-tick hook."""
    faults = (*scenario_faults(sc), *faults)
    writer = None
    if mcap and out is not None:
        from shipsync.log.foxglove import TF_HZ, display_of
        from shipsync.log.mcaplog import RunWriter

        display = display_of(sc, TF_HZ if foxglove_hz is None else foxglove_hz)
        writer = RunWriter(out / "run.mcap", run_id=SIM_RUN_ID, scenario_text=sc.text, scenario_name=sc.name,
                           seed=sc.seed, scenario_path=sc.path, writer="shipsync-sim", time_base="sim",
                           display=display)
    try:
        delivery: Delivery
        if faults or restarts or wire:
            delivery = WireDelivery(sc, faults, writer=writer, restarts=restarts, health=health)
        else:
            delivery = DirectDelivery(sc, writer)
        acc = MetricsAccumulator(sc, keep_series=keep_series)
        wall = run_loop(sc, delivery, acc, progress=progress,
                        on_tick=on_tick(delivery) if on_tick is not None else None)
    finally:
        if writer is not None:
            writer.close()
    return SimRun(acc.result(wall), acc, delivery)


def simulate(sc: Scenario, out: Path | None, *, mcap: bool = True, progress: Any = None,
             keep_series: bool = False, faults: Sequence[Fault] = ()) -> tuple[dict[str, Any], MetricsAccumulator]:
    """Run the loop; returns (metrics, accumulator). ``progress(k, steps)`` is called now and then."""
    r = run_scenario(sc, out, faults=faults, mcap=mcap, keep_series=keep_series, progress=progress)
    return r.metrics, r.acc


# --------------------------------------------------------------------------------------------
# the faulted run, with what the faults did
# --------------------------------------------------------------------------------------------

@dataclass
class FaultedRun:
    """What :func:`run_faulted` measured: ``metrics`` (the keys of ``shipsync sim``) plus the faults."""

    metrics: dict[str, Any]
    modes: list[tuple[float, int, str]]          # (t, ModeKind, reason) at every change
    events: list[FaultEvent]
    rejected: dict[str, dict[str, int]]          # service -> reason -> count
    predicted_ticks: int                         # observer estimates made without correction
    alarms: dict[str, int]                       # plant service -> stale-command alarms raised
    max_info_age_s: float                        # oldest the controller's information got
    wire: dict[str, int]                         # key -> messages that reached the bus (after the faults)
    final_separation_m: float = math.nan         # centre to centre at the end
    series: dict[str, list[Any]] | None = None   # keep_series: MetricsAccumulator.series (t, eta_m, eta_s, e…)
    # [references]: per sensor service, each reference's (name, status, time isolated or None, reason) at the end
    votes: dict[str, list[tuple[str, str, float | None, str]]] = field(default_factory=dict)


def run_faulted(sc: Any, faults: Sequence[Fault], *, seed: int | None = None, health: bool = True,
                restarts: Mapping[str, float] | None = None, keep_series: bool = False) -> FaultedRun:
    """Run ``sc`` on the wire delivery (lockstep's semantics, the fault layer on every service's put path,
    validation on every service's inputs), even without faults, and report what the faults did.

    ``faults`` come after the scenario's own ``[[faults]]``, as ``--fault`` does in a service. This is what
    ``shipsync up --clock lockstep`` with the same faults computes, bit for bit (tests check it), in a
    fraction of the time. ``health=False`` skips the health puts (only matters to faults on
    ``health/*`` or ``*``). ``restarts`` maps a service to the sim time at which it crashes and a fresh
    process takes its place (lockstep waits for it, so it steps that very tick, with nothing received)."""
    sc = sc if seed is None else sc.with_overrides(seed=seed)
    modes: list[tuple[float, int, str]] = [(0.0, int(ModeKind.SYNCHRONIZED), "")]
    max_age = [0.0]

    def watch(d: Delivery) -> Callable[[int, float], None]:
        ci = d.names.index("controller")

        def on_tick(_k: int, t: float) -> None:
            ctl: Any = d.nodes[ci]  # a user's controller need not keep a mode or an age: none to watch then
            mode = int(getattr(ctl, "mode", modes[-1][1]))
            if mode != modes[-1][1]:
                modes.append((t, mode, getattr(ctl, "reason", "")))
            max_age[0] = max(max_age[0], getattr(ctl, "age", 0.0))
        return on_tick

    r = run_scenario(sc, None, faults=faults, mcap=False, wire=True, restarts=restarts, health=health,
                keep_series=keep_series, on_tick=watch)
    d = r.delivery
    assert isinstance(d, WireDelivery)
    rejected = {name: {why: n for why, n in v.counts.items() if n} for name, v in zip(d.names, d.validators,
                                                                                     strict=True)}
    alarms = {name: node.alarms for name, node in zip(d.names, d.nodes, strict=True)  # type: ignore[attr-defined]
              if name.startswith("plant-")}
    sm, ss = d.latest["state/main"].eta, d.latest["state/supply"].eta
    votes = {name: [(ref.name, st.status, st.since, st.reason) for ref, st in zip(refs.refs, refs.voter.states,
                                                                                  strict=True)]
             for name, node in zip(d.names, d.nodes, strict=True)
             if (refs := getattr(node, "refs", None)) is not None}
    return FaultedRun(r.metrics, modes, d.events, rejected, d.predicted, alarms, max_age[0], d.wire,
                      math.hypot(ss[0] - sm[0], ss[1] - sm[1]), r.acc.series if keep_series else None, votes)
