"""Tick-stepped components: the same objects run inside ``shipsync sim`` and inside each service.

A node's ``step(k, inbox)`` reads the latest message per input key published at ticks < k and returns
the messages it publishes at tick k as ``(key suffix, message)`` pairs. Nodes never read the wall clock
for anything that feeds the dynamics (``origin_ns`` is a latency probe only), and every random stream is
seeded from the scenario seed and the service name, so a run is a pure function of (scenario, seed).

| service        | reads                  | publishes                    |
|----------------|------------------------|------------------------------|
| plant-{ship}   | cmd/{ship}             | state/{ship}, pose/{ship}    |
| sensor-{ship}  | state/{ship}           | meas/{ship}                  |
| observer       | meas/main, meas/supply | est                          |
| controller     | est (law ``sync``)     | cmd/supply, mode             |
| helm           | state/main             | cmd/main                     |
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Mapping
from typing import Any, Protocol

from shared.contract import (
    Command,
    Estimate,
    Measurement,
    Mode,
    ModeKind,
    ShipState,
    pose_msg,
)
from shared.control import Gains, full_state_law, sync_law, tracking_law
from shared.helm import Helm, Reference, plan_reference
from shared.observer import OwnShipObserver, SyncObserver
from shared.offset import Offset, offset_from
from shared.plant import GaussMarkovBias, Plant, saturate
from shared.scenario import Scenario
from shared.sensor import Sensor
from shared.vessel import Vec3, Vessel, rot, vessel

ZERO: Vec3 = (0.0, 0.0, 0.0)
STEPPED: tuple[str, ...] = (
    "plant-main", "plant-supply", "sensor-main", "sensor-supply", "observer", "controller", "helm",
)


class Node(Protocol):
    service: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]: ...


def seed_for(seed: int, service: str) -> int:
    """Independent, stable stream per service (crc32 is stable across processes, unlike hash())."""
    return (int(seed) << 32) ^ zlib.crc32(service.encode())


def reference_for(sc: Scenario) -> Reference:
    m = sc.tables["main"]
    u0 = math.hypot(m["nu0"][0], m["nu0"][1])
    return plan_reference(
        sc.plan, m["eta0"], sc.dt, sc.steps, T_U=m["speed_time_constant_s"], a_max=m["max_accel"],
        r_max=math.radians(m["max_turn_rate_deg_s"]), omega_t=m["turn_omega"], U0=u0,
    )


def gains_for(sc: Scenario, v: Vessel) -> Gains:
    c = sc.tables["controller"]
    return Gains.pole_placement(v, c["omega_c"], c["omega_o"])


class PlantNode:
    def __init__(self, sc: Scenario, ship: str, seed: int) -> None:
        t = sc.tables[ship]
        env = sc.tables["environment"]
        beta = math.radians(env["current_dir_deg"])
        current = (env["current_speed"] * math.cos(beta), env["current_speed"] * math.sin(beta), 0.0)
        bias = GaussMarkovBias(tuple(env["bias_sigma"]), env["bias_time_constant_s"])  # type: ignore[arg-type]
        self.ship, self.dt = ship, sc.dt
        self.service = f"plant-{ship}"
        self.inputs = (f"cmd/{ship}",)
        self.outputs = (f"state/{ship}", f"pose/{ship}")
        self.plant = Plant(vessel(t["vessel"]), t["eta0"], t["nu0"], saturation=tuple(t["saturation"]),
                           current=current, bias=bias,
                           want_nu_dot=sc.tables["controller"]["law"] == "full-state")
        self.plant.reset(seed_for(seed, self.service))
        self.seq = 0
        self.publish_pose = True

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        origin = 0
        if k > 0:
            cmd = inbox.get(self.inputs[0])
            tau = cmd.tau if cmd is not None else ZERO
            origin = cmd.origin_ns if cmd is not None else 0
            self.plant.step(tau, self.dt)
        p = self.plant
        self.seq += 1
        st = ShipState(k * self.dt, self.service, self.seq, self.ship, p.eta, p.nu, p.tau, p.tau_env, origin,
                       p.nu_dot)
        out: list[tuple[str, Any]] = [(self.outputs[0], st)]
        if self.publish_pose:
            out.append((self.outputs[1], pose_msg(st)))
        return out


class SensorNode:
    def __init__(self, sc: Scenario, ship: str, seed: int) -> None:
        self.ship = ship
        self.service = f"sensor-{ship}"
        self.inputs = (f"state/{ship}",)
        self.outputs = (f"meas/{ship}",)
        self.every = sc.sensor_every
        self.sensor = Sensor(sc.sensors[ship])
        self.sensor.reset(seed_for(seed, self.service))
        self.seq = 0

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        st = inbox.get(self.inputs[0])
        if st is None or k % self.every:
            return []
        self.seq += 1
        y = self.sensor.measure(st.stamp, st.eta)
        return [(self.outputs[0], Measurement(st.stamp, self.service, self.seq, self.ship, y, time.time_ns()))]


class ObserverNode:
    """(7)–(11) on the measured η_s and e = η_s − station(η_m)."""

    service = "observer"
    inputs = ("meas/main", "meas/supply")
    outputs = ("est",)

    def __init__(self, sc: Scenario, seed: int) -> None:
        v = vessel(sc.tables["supply"]["vessel"])
        self.obs = SyncObserver(v, gains_for(sc, v))
        self.offset = offset_from(sc.tables)
        self.dt = sc.dt
        self.max_age = sc.tables["controller"]["max_meas_age_s"]
        self.init_from_fix = sc.tables["controller"]["observer_init"] == "first-fix"
        self.seq = 0

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        mm, ms = inbox.get("meas/main"), inbox.get("meas/supply")
        if mm is None or ms is None:
            return []
        t = k * self.dt
        age = t - min(mm.stamp, ms.stamp)
        correct = age <= self.max_age
        e = self.offset.error(mm.stamp, ms.eta, mm.eta)
        ob = self.obs
        if self.init_from_fix and self.seq == 0:
            ob.initialize(ms.eta, e)
        x = ob.update(ms.eta, e, self.dt, correct)
        self.seq += 1
        return [("est", Estimate(
            t, self.service, self.seq, e, ms.eta, x.e_hat, x.e_dot_hat, x.eta_s_hat, x.eta_s_dot_hat,
            ob.eta_m_hat, ob.eta_m_dot_hat, ob.eta_m_ddot_hat, correct, age, max(mm.origin_ns, ms.origin_ns),
        ))]


class ControllerNode:
    """Law (6) by default; (2) with everything measured; or the tracking baseline."""

    service = "controller"
    outputs = ("cmd/supply", "mode")

    def __init__(self, sc: Scenario, seed: int) -> None:
        t = sc.tables["supply"]
        self.v = vessel(t["vessel"])
        self.g = gains_for(sc, self.v)
        self.sat: Vec3 = tuple(t["saturation"])  # type: ignore[assignment]
        self.law = sc.tables["controller"]["law"]
        self.offset: Offset = offset_from(sc.tables)
        self.dt = sc.dt
        self.breakaway_at = sc.tables["breakaway"]["at_s"]
        self.mode_every = max(1, round(sc.tick_hz / sc.health_hz))
        self.mode = ModeKind.SYNCHRONIZED
        self.inputs = {
            "sync": ("est",), "full-state": ("state/main", "state/supply"), "tracking": ("meas/supply",),
        }[self.law]
        if self.law == "tracking":
            self.ref = reference_for(sc)
            self.own = OwnShipObserver(self.v, self.g)
        self.last_tau: Vec3 = ZERO
        self.seq = 0
        self.mode_seq = 0

    def _law(self, k: int, inbox: Mapping[str, Any]) -> tuple[Vec3, int] | None:
        if self.law == "sync":
            est = inbox.get("est")
            if est is None:
                return None
            return sync_law(self.v, est.eta_s, est.e, est.e_dot_hat, est.eta_s_dot_hat, est.eta_m_dot_hat,
                            est.eta_m_ddot_hat, self.g), est.origin_ns
        if self.law == "full-state":
            sm, ss = inbox.get("state/main"), inbox.get("state/supply")
            if sm is None or ss is None:
                return None
            c, s = math.cos(sm.eta[2]), math.sin(sm.eta[2])
            # station motion from the main ship's measured motion (η̈ = J(ν̇ + S(r)ν))
            st_dot, st_ddot = self._station_rates(sm, c, s)
            e = self.offset.error(sm.stamp, ss.eta, sm.eta)
            cs, sn = math.cos(ss.eta[2]), math.sin(ss.eta[2])
            return full_state_law(self.v, ss.eta, rot(cs, sn, ss.nu), st_dot, st_ddot, e, self.g), 0
        meas = inbox.get("meas/supply")
        if meas is None:
            return None
        x = self.own.update(meas.eta, self.last_tau, self.dt)
        eta_d, eta_d_dot, eta_d_ddot = self._planned_station(meas.stamp)
        return tracking_law(self.v, meas.eta, x[1], eta_d, eta_d_dot, eta_d_ddot, self.g), meas.origin_ns

    def _station_rates(self, sm: ShipState, c: float, s: float) -> tuple[Vec3, Vec3]:
        u, v, r = sm.nu
        du, dv, dr = sm.nu_dot
        vel = rot(c, s, sm.nu)
        acc = rot(c, s, (du - r * v, dv + r * u, dr))
        if self.offset.frame == "body":
            ox, oy, _ = self.offset.offset_at(sm.stamp)
            # d/dt J r = r J S o ;  d²/dt² = ṙ J S o − r² J o
            jo = rot(c, s, (ox, oy, 0.0))
            jso = (-jo[1], jo[0], 0.0)
            vel = (vel[0] + r * jso[0], vel[1] + r * jso[1], vel[2])
            acc = (acc[0] + dr * jso[0] - r * r * jo[0], acc[1] + dr * jso[1] - r * r * jo[1], acc[2])
        return vel, acc

    def _planned_station(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        eta, vel, acc = self.ref.at(t)
        st = self.offset.station(t, eta)
        if self.offset.frame != "body":
            return st, vel, acc
        c, s = math.cos(eta[2]), math.sin(eta[2])
        ox, oy, _ = self.offset.offset_at(t)
        r, dr = vel[2], acc[2]
        jo = rot(c, s, (ox, oy, 0.0))
        jso = (-jo[1], jo[0], 0.0)
        return (st, (vel[0] + r * jso[0], vel[1] + r * jso[1], vel[2]),
                (acc[0] + dr * jso[0] - r * r * jo[0], acc[1] + dr * jso[1] - r * r * jo[1], acc[2]))

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        t = k * self.dt
        res = self._law(k, inbox)
        tau_cmd, origin = res if res is not None else (ZERO, 0)
        tau = saturate(tau_cmd, self.sat)
        self.last_tau = tau
        self.seq += 1
        out: list[tuple[str, Any]] = [
            ("cmd/supply", Command(t, self.service, self.seq, "supply", tau_cmd, tau, origin)),
        ]
        mode = ModeKind.BREAKAWAY if 0.0 <= self.breakaway_at <= t else ModeKind.SYNCHRONIZED
        if mode != self.mode or k % self.mode_every == 0:
            reason = "scheduled breakaway" if mode == ModeKind.BREAKAWAY else ""
            self.mode = mode
            self.mode_seq += 1
            out.append(("mode", Mode(t, self.service, self.mode_seq, int(mode), reason)))
        return out


class HelmNode:
    service = "helm"
    inputs = ("state/main",)
    outputs = ("cmd/main",)

    def __init__(self, sc: Scenario, seed: int) -> None:
        m = sc.tables["main"]
        self.helm = Helm(vessel(m["vessel"]), reference_for(sc), m["helm_omega"], m["helm_integral"],
                         tuple(m["saturation"]))  # type: ignore[arg-type]
        self.dt = sc.dt
        self.seq = 0

    def step(self, k: int, inbox: Mapping[str, Any]) -> list[tuple[str, Any]]:
        st = inbox.get("state/main")
        if st is None:
            tau_cmd = tau = ZERO
        else:
            tau_cmd, tau = self.helm.step(st.stamp, st.eta, st.nu, self.dt)
        self.seq += 1
        return [("cmd/main", Command(k * self.dt, self.service, self.seq, "main", tau_cmd, tau))]


def build_node(service: str, sc: Scenario, seed: int | None = None) -> Node:
    """The stepped component behind a service name, reset with the scenario's (or the given) seed."""
    s = sc.seed if seed is None else seed
    if service.startswith("plant-"):
        return PlantNode(sc, service.removeprefix("plant-"), s)
    if service.startswith("sensor-"):
        return SensorNode(sc, service.removeprefix("sensor-"), s)
    makers = {"observer": ObserverNode, "controller": ControllerNode, "helm": HelmNode}
    if service not in makers:
        raise KeyError(f"unknown stepped service {service!r} (known: {', '.join(STEPPED)})")
    return makers[service](sc, s)


def build_nodes(sc: Scenario, seed: int | None = None) -> dict[str, Node]:
    return {name: build_node(name, sc, seed) for name in STEPPED}
