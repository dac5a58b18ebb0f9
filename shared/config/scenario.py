"""Scenario files: TOML in, a frozen, validated :class:`Scenario` out.

Every key is declared in :data:`SCHEMA` with its type, default and range; unknown keys, wrong types and
out-of-range values raise :class:`~shipsync.errors.ScenarioError` naming the file, the key and the reason.

The components read a typed, frozen configuration built from the validated tables, in SI units and radians:
``sc.main`` (:class:`MainShipConfig`, with the helm, the reference model and the ``plan``), ``sc.supply``
(:class:`ShipConfig`), ``sc.offset``, ``sc.controller``, ``sc.environment``, ``sc.evaluation``,
``sc.breakaway``, ``sc.watchdog``, ``sc.sensors[ship]`` (:class:`~shipsync.ship.sensor.SensorSpec`, the
``[sensor]`` defaults under ``[sensor.{ship}]``), the top-level keys and ``[rates]`` as fields of
:class:`Scenario` itself, and :attr:`Scenario.station_offset` built from ``[offset]`` and ``[breakaway]``.
Each key becomes the attribute :func:`attribute_name` names: angles are degrees in the file and radians
inside, so ``*_deg`` (``*_deg_s``) keys lose the suffix (``max_turn_rate_deg_s`` → ``max_turn_rate``,
rad/s), and so does the heading, the last component, of ``eta0``, ``nu0`` and the sensor ``bias``. The
defaults live in :data:`SCHEMA` alone; the typed classes have none.

A scenario may start with ``base = "other.toml"`` (relative to its own folder): its tables are laid over
the base's, key by key.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

from shipsync.config.faults import load_faults
from shipsync.errors import ScenarioError
from shipsync.ship.helm import PlanPoint
from shipsync.ship.offset import Offset
from shipsync.ship.sensor import SensorSpec
from shipsync.ship.vessel import Vec3

NUM = (int, float)

# Upper bounds: a run that would not fit in memory or in any wall-clock budget, or an input built to
# exhaust one, is refused at load in one line rather than found out by a MemoryError an hour in.
MAX_STEPS = 100_000_000          # ticks of one run: 115 days at 10 Hz, 28 h at 1 kHz
MAX_TICK_HZ = 10_000.0           # no service keeps a faster period; sim runs are bounded by MAX_STEPS
MAX_PLAN_POINTS = 10_000
MAX_SCENARIO_BYTES = 1 << 20     # the file (and each base) is read whole and copied into every MCAP
MAX_FAULTS = 1_000               # [[faults]] tables of one scenario
MAX_HS_M = 20.0                  # significant wave height
MAX_COMPONENTS = 500             # harmonic components of a wave or gust realisation (each costs per tick)
MIN_DEPTH_M = 9.0                # 1.5 × the paper vessel's assumed draft: the interaction model's validity
_REQ = object()  # marks a required key


def _pos(x: float) -> bool:
    return x > 0


def _nonneg(x: float) -> bool:
    return x >= 0


def _derived_or_pos(x: float) -> bool:
    return x > 0 or x == -1.0


# [safety] defaults, relative to the station's distance d: the limit 0.7 d (35 m at 50 m), the breakaway
# separation a third of the way back to the station (40 m); the shipped runs come no closer than 44 m
LIMIT_FRACTION = 0.7
BREAKAWAY_MARGIN_FRACTION = 1.0 / 3.0
# keys whose default (-1) is derived at load: the typed configuration holds the value, not the default
DERIVED: frozenset[tuple[str, str]] = frozenset({("safety", "min_separation_m"), ("safety", "breakaway_separation_m")})

# table -> key -> (type, default, check, explanation of check)
SCHEMA: dict[str, dict[str, tuple[Any, Any, Any, str]]] = {
    "": {
        "name": (str, _REQ, None, ""),
        "description": (str, "", None, ""),
        "base": (str, "", None, ""),
        "seed": (int, 0, _nonneg, "must be ≥ 0"),
        "duration_s": (NUM, _REQ, _pos, "must be > 0"),
    },
    "rates": {
        "tick_hz": (NUM, 10.0, lambda x: 0 < x <= MAX_TICK_HZ, f"must be > 0 and ≤ {MAX_TICK_HZ:g}"),
        "sensor_hz": (NUM, 10.0, lambda x: 0 < x <= MAX_TICK_HZ, f"must be > 0 and ≤ {MAX_TICK_HZ:g}"),
        "health_hz": (NUM, 1.0, lambda x: 0 < x <= MAX_TICK_HZ, f"must be > 0 and ≤ {MAX_TICK_HZ:g}"),
    },
    "main": {
        "vessel": (str, "paper", lambda s: s in ("paper", "mss"), "must be 'paper' or 'mss'"),
        "eta0": ("vec3", [0.0, 0.0, 0.0], None, "[x m, y m, psi deg]"),
        "nu0": ("vec3", [0.0, 0.0, 0.0], None, "[u m/s, v m/s, r deg/s]"),
        "saturation": ("vec3", [1.6e6, 0.8e6, 20.8e6], lambda v: all(c > 0 for c in v), "all > 0"),
        "helm_omega": (NUM, 0.05, _pos, "must be > 0"),
        "helm_integral": (NUM, 0.1, _nonneg, "must be ≥ 0"),
        "speed_time_constant_s": (NUM, 60.0, _pos, "must be > 0"),
        "max_accel": (NUM, 0.02, _pos, "must be > 0"),
        "max_turn_rate_deg_s": (NUM, 0.5, _pos, "must be > 0"),
        "turn_omega": (NUM, 0.05, _pos, "must be > 0"),
    },
    "supply": {
        "vessel": (str, "paper", lambda s: s in ("paper", "mss"), "must be 'paper' or 'mss'"),
        "eta0": ("vec3", [0.0, 50.0, 0.0], None, "[x m, y m, psi deg]"),
        "nu0": ("vec3", [0.0, 0.0, 0.0], None, "[u m/s, v m/s, r deg/s]"),
        "saturation": ("vec3", [1.6e6, 0.8e6, 20.8e6], lambda v: all(c > 0 for c in v), "all > 0"),
    },
    "offset": {
        "frame": (str, "body", lambda s: s in ("body", "earth"), "must be 'body' or 'earth'"),
        "x": (NUM, 0.0, None, ""),
        "y": (NUM, 50.0, None, ""),
        "psi_deg": (NUM, 0.0, None, ""),
        "approach_from": ("vec2", [], None, "[x m, y m] where the approach starts"),
        "approach_start_s": (NUM, 0.0, _nonneg, "must be ≥ 0"),
        "approach_duration_s": (NUM, 300.0, _pos, "must be > 0"),
    },
    "controller": {
        "law": (str, "sync", lambda s: s in ("sync", "full-state", "tracking"),
                "must be 'sync', 'full-state' or 'tracking'"),
        "omega_c": (NUM, 0.05, _pos, "must be > 0"),
        "omega_o": (NUM, 0.3, _pos, "must be > 0"),
        "max_meas_age_s": (NUM, 1.0, _pos, "must be > 0"),
        "observer_init": (str, "first-fix", lambda s: s in ("zero", "first-fix", "fit"),
                          "must be 'zero' (no a priori knowledge, as in the paper), 'first-fix' or 'fit' "
                          "(positions and velocities fitted to the first watchdog.reacquire_s of fixes)"),
    },
    "sensor": {
        "sigma_pos_m": (NUM, 0.0, _nonneg, "must be ≥ 0"),
        "sigma_psi_deg": (NUM, 0.0, _nonneg, "must be ≥ 0"),
        "bias": ("vec3", [0.0, 0.0, 0.0], None, "[x m, y m, psi deg]"),
        "wave_amp_m": (NUM, 0.0, _nonneg, "must be ≥ 0"),
        "wave_psi_amp_deg": (NUM, 0.0, _nonneg, "must be ≥ 0"),
        "wave_period_s": (NUM, 8.0, _pos, "must be > 0"),
    },
    "environment": {
        "current_speed": (NUM, 0.0, _nonneg, "must be ≥ 0"),
        "current_dir_deg": (NUM, 0.0, None, ""),
        "bias_sigma": ("vec3", [0.0, 0.0, 0.0], lambda v: all(c >= 0 for c in v),
                       "[N, N, N m], all ≥ 0"),
        "bias_time_constant_s": (NUM, 1000.0, _pos, "must be > 0"),
    },
    "evaluation": {
        "start_s": (NUM, 0.0, _nonneg, "must be ≥ 0"),
    },
    "breakaway": {
        "at_s": (NUM, -1.0, None, ""),
        "to": ("vec2", [150.0, 150.0], lambda v: len(v) == 2, "[x m, y m] final offset in the main ship's frame"),
        "duration_s": (NUM, 120.0, _pos, "must be > 0"),
    },
    # graceful degradation (shared/nodes/builtin.py); the defaults never act in a run without faults
    "watchdog": {
        "degraded_after_s": (NUM, 1.0, _pos, "must be > 0 (age of the newest measurement behind the "
                             "controller's estimate beyond which it is DEGRADED)"),
        "recover_after_s": (NUM, 2.0, _nonneg, "must be ≥ 0 (fresh this long → SYNCHRONIZED again)"),
        "breakaway_after_s": (NUM, 15.0, _pos, "must be > 0 (that age beyond which it breaks away)"),
        "breakaway": (bool, True, None, "true: the watchdog may order a breakaway"),
        "cmd_hold_s": (NUM, 1.0, _nonneg, "must be ≥ 0 (plant: hold a stale command this long)"),
        "cmd_ramp_s": (NUM, 5.0, _pos, "must be > 0 (plant: then ramp it to zero over this long)"),
        "reject_older_than_s": (NUM, 5.0, _pos, "must be > 0 (inputs older than this by the receiver's "
                                "clock are dropped as stale)"),
        "clock_tolerance_s": (NUM, 0.005, _nonneg, "must be ≥ 0 (an input stamped more than one period plus "
                              "this beyond the receiver's clock is rejected as from the future)"),
        "reanchor_s": (NUM, 1.0, _pos, "must be > 0 (receiver time of consistent evidence before a jumped "
                       "position or a publisher's jumped clock becomes the new reference)"),
        "reacquire_s": (NUM, 1.0, _pos, "must be > 0 (a restarted observer fits this long of fixes "
                        "before it estimates again)"),
        "gate_m": (NUM, 10.0, _pos, "must be > 0 (a measured position that jumps further than this plus "
                   "25 m/s × the time since the last one is rejected)"),
    },
    # the independent safety monitor (MonitorNode in shared/nodes/builtin.py), on the raw measurements; its
    # defaults, relative to the station's distance d from the main ship, never act in the shipped scenarios
    "safety": {
        "monitor": (bool, True, None, "true: the safety monitor may order a breakaway"),
        "min_separation_m": (NUM, -1.0, _derived_or_pos, "must be > 0 (the safety limit, centre to centre, m), "
                             f"or -1: {LIMIT_FRACTION:g} × the station's distance from the main ship"),
        "breakaway_separation_m": (NUM, -1.0, _derived_or_pos, "must be > 0 (the separation below which the "
                                   "monitor orders a breakaway, m), or -1: the limit plus "
                                   f"{BREAKAWAY_MARGIN_FRACTION:g} × (station distance − limit)"),
        "time_to_limit_s": (NUM, 20.0, _pos, "must be > 0 (breakaway when the limit is nearer than this at "
                            "the current closing speed)"),
        "closing_window_s": (NUM, 5.0, _pos, "must be > 0 (the closing speed is the slope of a line fitted to "
                             "this long of separations)"),
        # the station-keeping accuracy the controller holds in this sea, with room: the paper's law has no
        # integral action and sits 10–14 m off in a 0.5 m/s current (docs/BASELINE.md), so a tighter default
        # would order breakaways in plain currents; a scenario that holds better says so (faults: 6 m)
        "station_error_m": (NUM, 15.0, _pos, "must be > 0 (the station is lost while most raw station errors "
                            "of the last station_window_s exceed this, m: SYNCHRONIZED no longer)"),
        "station_window_s": (NUM, 5.0, _pos, "must be > 0 (the station error is judged over this long of "
                             "fixes)"),
        "station_breakaway_s": (NUM, 15.0, _pos, "must be > 0 (breakaway when the station stays lost this "
                                "long)"),
    },
}
# the sea (docs/SEA.md, shared/ship/{waves,wind,interaction,thrusters}.py): every effect is off by default,
# so a scenario without these tables runs as before, bit for bit. Directions are where the waves and the wind
# come FROM (NED, from north, clockwise), as at sea; the models take where they go to (+180°).
SEA: dict[str, dict[str, tuple[Any, Any, Any, str]]] = {
    "waves": {
        "hs_m": (NUM, 0.0, lambda x: 0 <= x <= MAX_HS_M, f"must be ≥ 0 and ≤ {MAX_HS_M:g} (significant wave "
                 "height, m; 0: no waves)"),
        "tp_s": (NUM, 8.0, lambda x: 2 <= x <= 30, "must be ≥ 2 and ≤ 30 (JONSWAP peak period, s)"),
        "gamma": (NUM, 3.3, lambda x: 1 <= x <= 10, "must be ≥ 1 and ≤ 10 (JONSWAP peak enhancement; "
                  "1: Pierson–Moskowitz)"),
        "direction_deg": (NUM, 0.0, None, "where the waves come from (NED, from north, clockwise)"),
        "spreading": (NUM, 0.0, lambda x: 0 <= x <= 50, "must be ≥ 0 and ≤ 50 (cosⁿ spreading exponent n; "
                      "0: long-crested)"),
        "components": (int, 50, lambda x: 1 <= x <= MAX_COMPONENTS,
                       f"must be ≥ 1 and ≤ {MAX_COMPONENTS} (harmonic components of the realisation)"),
        "seed_offset": (int, 0, lambda x: 0 <= x < 1 << 31, "must be ≥ 0 and < 2³¹ (added to the scenario "
                        "seed for the waves alone: another sea, the same noise)"),
        "motion": (bool, True, None, "true: the sensors see the first-order wave motion η_wf"),
        "drift": (bool, True, None, "true: the plants feel the second-order wave drift"),
    },
    "wind": {
        "speed_m_s": (NUM, 0.0, lambda x: 0 <= x <= 60, "must be ≥ 0 and ≤ 60 (1-h mean at 10 m, m/s; 0: no wind)"),
        "direction_deg": (NUM, 0.0, None, "where the wind comes from (NED, from north, clockwise)"),
        "gusts": (bool, True, None, "true: NPD (Frøya) gusts along the mean wind"),
        "gust_components": (int, 50, lambda x: 1 <= x <= MAX_COMPONENTS,
                            f"must be ≥ 1 and ≤ {MAX_COMPONENTS} (harmonic components of the gusts)"),
    },
    "interaction": {
        "enabled": (bool, False, None, "true: the ship–ship interaction force (Tuck & Newman) acts on both"),
        "water_depth_m": (NUM, 0.0, lambda x: x == 0 or MIN_DEPTH_M <= x <= 1e4,
                          f"must be 0 (deep water) or ≥ {MIN_DEPTH_M:g} (1.5 × the draft) and ≤ 10000 m"),
    },
    "thrusters": {
        "enabled": (bool, False, None, "true: the supply ship's plant allocates τ to its thrusters and applies "
                    "what they deliver (shared/ship/thrusters.py: paper_thrusters)"),
    },
    # the vote in front of the observer (shared/ship/references.py: Voter); the references themselves are
    # [[references.main]] / [[references.supply]] (REFERENCE_KEYS), their faults [[references.faults]]
    "references": {
        "window": (int, 10, lambda x: 2 <= x <= 1000, "must be ≥ 2 and ≤ 1000 (fixes in the voting window)"),
        "k": (NUM, 6.0, _pos, "must be > 0 (offset test: bias_tol_m + k σ/√window)"),
        "bias_tol_m": (NUM, 1.0, _nonneg, "must be ≥ 0 (offset a reference may keep, m)"),
        "k_var": (NUM, 9.0, _pos, "must be > 0 (noise test: variance ratio)"),
        "freeze_samples": (int, 5, lambda x: 2 <= x <= 1000, "must be ≥ 2 and ≤ 1000 (identical fixes that "
                           "mean frozen)"),
        "confirm": (int, 3, lambda x: 1 <= x <= 1000, "must be ≥ 1 and ≤ 1000 (suspect fixes in a row before "
                    "a reference is isolated)"),
    },
}
SCHEMA.update(SEA)
# [[references.main]], [[references.supply]]: a ship's position references (none: the [sensor] alone)
REFERENCE_KINDS = ("dgnss", "range-bearing")
_REF_NAME = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
REFERENCE_KEYS: dict[str, tuple[Any, Any, Any, str]] = {
    "name": (str, _REQ, lambda s: bool(_REF_NAME.match(s)), "must be 1–40 letters, digits, _ or -"),
    "kind": (str, "dgnss", lambda s: s in REFERENCE_KINDS, "must be 'dgnss' or 'range-bearing' (to the main "
             "ship, on the supply ship only)"),
    "sigma_m": (NUM, 0.3, _nonneg, "must be ≥ 0 (dgnss: noise per axis, m)"),
    "bias": ("vec2", [], None, "[x m, y m] (dgnss: a constant bias)"),
    "sigma_range_m": (NUM, 0.1, _nonneg, "must be ≥ 0 (range-bearing: range noise, m)"),
    "sigma_bearing_deg": (NUM, 0.1, _nonneg, "must be ≥ 0 (range-bearing: bearing noise, deg)"),
}
# [[references.faults]]: a reference's fault from a time on (shared/ship/references.py: RefFault)
REFERENCE_FAULT_KINDS = ("jump", "drift", "bias", "noise", "freeze")
REFERENCE_FAULT_KEYS: dict[str, tuple[Any, Any, Any, str]] = {
    "ship": (str, _REQ, lambda s: s in ("main", "supply"), "must be 'main' or 'supply'"),
    "reference": (str, _REQ, None, ""),
    "kind": (str, _REQ, lambda s: s in REFERENCE_FAULT_KINDS, f"must be one of {', '.join(REFERENCE_FAULT_KINDS)}"),
    "at_s": (NUM, _REQ, _nonneg, "must be ≥ 0"),
    "value": ("vec2", [], None, "jump, bias: [dx m, dy m]; drift: [vx m/s, vy m/s] (NED)"),
    "factor": (NUM, 1.0, _pos, "must be > 0 (noise: σ times this)"),
    "duration_s": (NUM, 0.0, _nonneg, "must be ≥ 0 (jump: how long; 0: for good)"),
}
MAX_REFERENCES = 16              # per ship
MAX_REFERENCE_FAULTS = 100
# [[thrusters.faults]]: a thruster's fault from a time on (shared/ship/thrusters.py: Fault)
THRUSTER_NAMES = ("bow1", "bow2", "az_port", "az_stbd")
THRUSTER_FAULT_KEYS: dict[str, tuple[Any, Any, Any, str]] = {
    "at_s": (NUM, _REQ, _nonneg, "must be ≥ 0"),
    "thruster": (str, _REQ, lambda s: s in THRUSTER_NAMES, f"must be one of {', '.join(THRUSTER_NAMES)}"),
    "kind": (str, _REQ, lambda s: s in ("lost", "stuck", "reduced"), "must be 'lost', 'stuck' or 'reduced'"),
    "value": (NUM, 0.0, None, "stuck: the thrust it delivers, N; reduced: the fraction of its limits left"),
}
MAX_THRUSTER_FAULTS = 100
PLAN_KEYS: dict[str, tuple[Any, Any, Any, str]] = {
    "t": (NUM, _REQ, _nonneg, "must be ≥ 0"),
    "speed": (NUM, _REQ, _nonneg, "must be ≥ 0 (m/s)"),
    "heading_deg": (NUM, _REQ, None, ""),
}
SUBTABLES = {"sensor": ("main", "supply")}  # [sensor] holds defaults, [sensor.main] overrides


# ``use`` of a [nodes] choice: package.module:Class, an installed plug-in's entry-point name, "builtin", or
# fmu:PATH.fmu (optionally ?map=FILE.toml): an FMI 2.0 co-simulation FMU (docs/FMI.md)
_USE = re.compile(r"^(builtin|[A-Za-z_][\w.]*:[A-Za-z_]\w*|[A-Za-z0-9][\w.-]*)$")
_FMU_USE = re.compile(r"^fmu:[^?\x00]+(\?map=[^\x00]+)?$")
MAX_USE_CHARS = 200
MAX_FMU_USE_CHARS = 4096  # a path


@dataclass(frozen=True, slots=True)
class NodeChoice:
    """The implementation chosen for a node (``plant-supply``) or a role (``plant``: both ships):
    ``[nodes] controller = "USE"`` or ``[nodes.controller] use = "USE"`` with parameters beside it, or
    ``--node controller=USE``. USE is ``package.module:Class``, the name of an installed plug-in
    (entry-point group ``shipsync.nodes``), or ``builtin``; the names are checked against the dataflow
    graph where the nodes are built (:mod:`shipsync.nodes.registry`)."""

    use: str
    params: tuple[tuple[str, Any], ...] = ()
    where: str = ""  # where it was chosen, for messages

    @property
    def options(self) -> dict[str, Any]:
        return dict(self.params)


def node_choice(file: str, where: str, raw: Any) -> NodeChoice:
    """One ``[nodes]`` entry (a string, or a table with ``use``) → :class:`NodeChoice`."""
    params: dict[str, Any] = {}
    if isinstance(raw, dict):
        params = {k: v for k, v in raw.items() if k != "use"}
        raw = raw.get("use")
        if raw is None:
            raise ScenarioError(file, f"{where}.use", "required key is missing (package.module:Class or a plug-in)")
    if not isinstance(raw, str):
        raise ScenarioError(file, where, f"expected package.module:Class or a plug-in name, got {raw!r}")
    if raw.startswith("fmu:"):
        if len(raw) > MAX_FMU_USE_CHARS or not _FMU_USE.match(raw):
            raise ScenarioError(file, where, f"{raw[:60]!r}: expected fmu:PATH.fmu or fmu:PATH.fmu?map=FILE.toml")
        return NodeChoice(_fmu_paths(file, raw), tuple(sorted(params.items())), f"{file}: {where}")
    if len(raw) > MAX_USE_CHARS or not _USE.match(raw):
        raise ScenarioError(file, where, f"{raw[:60]!r}: expected package.module:Class, a plug-in name, "
                                         "fmu:PATH.fmu or builtin")
    return NodeChoice(raw, tuple(sorted(params.items())), f"{file}: {where}")


def _fmu_paths(file: str, use: str) -> str:
    """``fmu:`` paths made absolute: a scenario's relative to its file, ``--node``'s to the working folder
    (so that every process of a run finds the same file)."""
    base = Path.cwd() if file == "--node" else Path(file).resolve().parent
    path, sep, query = use.removeprefix("fmu:").partition("?map=")
    out = "fmu:" + str(base / Path(path).expanduser())
    return out + (f"?map={base / Path(query).expanduser()}" if sep else "")


def parse_node_option(text: str) -> tuple[str, NodeChoice]:
    """``--node NAME=USE`` → (NAME, choice)."""
    name, sep, use = text.partition("=")
    if not sep or not name.strip():
        raise ScenarioError("--node", text, "expected NAME=package.module:Class (e.g. controller=mypkg.pd:PD)")
    return name.strip(), node_choice("--node", name.strip(), use.strip())


_ANGLE_LAST = frozenset({"eta0", "nu0", "bias"})  # vectors whose last component (ψ or r) is degrees in the file
_DEG = re.compile(r"_deg(_s)?$")
_UNIT = re.compile(r"_(m|deg|s)$")


def attribute_name(table: str, key: str) -> str:
    """The typed configuration's attribute for the key ``SCHEMA[table][key]`` (``"plan"``: :data:`PLAN_KEYS`):
    angles lose their ``_deg`` (radians, rad/s inside); the sensor's keys are named as in
    :class:`~shipsync.ship.sensor.SensorSpec`, without unit suffixes."""
    return _UNIT.sub("", key) if table == "sensor" else _DEG.sub("", key)


def _si(key: str, value: Any) -> Any:
    """A validated file value in SI units and radians; lists become tuples, an empty one None."""
    if isinstance(value, list):
        if not value:
            return None
        if key in _ANGLE_LAST:
            return (*value[:-1], math.radians(value[-1]))
        return tuple(value)
    if _DEG.search(key):
        return math.radians(value)
    return value


_T = TypeVar("_T")


def _typed(cls: type[_T], table: str, values: dict[str, Any], **extra: Any) -> _T:
    return cls(**{attribute_name(table, k): _si(k, v) for k, v in values.items()}, **extra)


@dataclass(frozen=True, slots=True)
class ShipConfig:
    """``[supply]`` (and the part of ``[main]`` both ships share): model and initial state."""

    vessel: str        # "paper" or "mss"
    eta0: Vec3         # [x m, y m, ψ rad]
    nu0: Vec3          # [u m/s, v m/s, r rad/s]
    saturation: Vec3   # thrust limits [N, N, N m]


@dataclass(frozen=True, slots=True)
class MainShipConfig(ShipConfig):
    """``[main]``: the ship, its helm, the reference model that smooths the plan, and the plan."""

    helm_omega: float              # helm bandwidth ω, rad/s
    helm_integral: float           # K_i = helm_integral · ω · K_p
    speed_time_constant_s: float   # T_U of the speed reference
    max_accel: float               # m/s², limit of the speed reference
    max_turn_rate: float           # rad/s, limit of the heading reference
    turn_omega: float              # ω_t of the heading reference, rad/s
    plan: tuple[PlanPoint, ...]


@dataclass(frozen=True, slots=True)
class OffsetConfig:
    """``[offset]``: the station, where the supply ship should be relative to the main ship."""

    frame: str                                 # "body" or "earth"
    x: float                                   # m
    y: float                                   # m
    psi: float                                 # rad
    approach_from: tuple[float, float] | None  # [x m, y m] where the approach starts; None: no approach
    approach_start_s: float
    approach_duration_s: float


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """``[controller]``: the law, pole-placement bandwidths (rad/s) and the observer's start."""

    law: str             # "sync", "full-state" or "tracking"
    omega_c: float       # rad/s
    omega_o: float       # rad/s
    max_meas_age_s: float
    observer_init: str   # "zero", "first-fix" or "fit"


@dataclass(frozen=True, slots=True)
class EnvironmentConfig:
    """``[environment]``: a constant current and a slowly varying (Gauss–Markov) force bias."""

    current_speed: float        # m/s
    current_dir: float          # rad, direction the current sets towards
    bias_sigma: Vec3            # [N, N, N m]
    bias_time_constant_s: float


@dataclass(frozen=True, slots=True)
class EvaluationConfig:
    """``[evaluation]``: the metrics' window."""

    start_s: float


@dataclass(frozen=True, slots=True)
class BreakawayConfig:
    """``[breakaway]``: a scheduled breakaway."""

    at_s: float                 # < 0: none
    to: tuple[float, float]     # [x m, y m] final offset in the main ship's frame
    duration_s: float


@dataclass(frozen=True, slots=True)
class WatchdogConfig:
    """``[watchdog]``: graceful degradation (see :data:`SCHEMA` for what each one does)."""

    degraded_after_s: float
    recover_after_s: float
    breakaway_after_s: float
    breakaway: bool
    cmd_hold_s: float
    cmd_ramp_s: float
    reject_older_than_s: float
    clock_tolerance_s: float
    reanchor_s: float
    reacquire_s: float
    gate_m: float


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """``[safety]``: the safety monitor's limits, the derived defaults resolved (see :data:`SCHEMA`)."""

    monitor: bool
    min_separation_m: float        # the safety limit, centre to centre
    breakaway_separation_m: float  # the monitor orders a breakaway below it
    time_to_limit_s: float         # … or when the limit is nearer than this at the closing speed
    closing_window_s: float
    station_error_m: float         # the station is lost while most raw station errors of the window exceed it
    station_window_s: float
    station_breakaway_s: float     # … and a breakaway is ordered when it stays lost this long


@dataclass(frozen=True, slots=True)
class WavesConfig:
    """``[waves]``: a JONSWAP sea (``hs_m`` 0: none)."""

    hs_m: float
    tp_s: float
    gamma: float
    direction: float   # rad, where the waves come from (the models take direction + π, where they go)
    spreading: float
    components: int
    seed_offset: int
    motion: bool
    drift: bool


@dataclass(frozen=True, slots=True)
class WindConfig:
    """``[wind]``: a mean wind with NPD gusts (``speed_m_s`` 0: none)."""

    speed_m_s: float
    direction: float   # rad, where the wind comes from
    gusts: bool
    gust_components: int


@dataclass(frozen=True, slots=True)
class InteractionConfig:
    """``[interaction]``: the ship–ship interaction force."""

    enabled: bool
    water_depth_m: float   # 0: deep water


@dataclass(frozen=True, slots=True)
class ThrusterFaultConfig:
    """One ``[[thrusters.faults]]`` entry."""

    at_s: float
    thruster: str
    kind: str
    value: float


@dataclass(frozen=True, slots=True)
class ThrustersConfig:
    """``[thrusters]``: allocation and thruster dynamics on the supply ship, and their faults."""

    enabled: bool
    faults: tuple[ThrusterFaultConfig, ...]


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """One ``[[references.{ship}]]`` entry: a position reference."""

    name: str
    kind: str                          # "dgnss" or "range-bearing"
    sigma_m: float                     # dgnss, per axis
    bias: tuple[float, float] | None   # dgnss
    sigma_range_m: float               # range-bearing
    sigma_bearing: float               # range-bearing, rad


@dataclass(frozen=True, slots=True)
class ReferenceFaultConfig:
    """One ``[[references.faults]]`` entry."""

    ship: str
    reference: str
    kind: str
    at_s: float
    value: tuple[float, float] | None
    factor: float
    duration_s: float   # 0: for good


@dataclass(frozen=True, slots=True)
class ReferencesConfig:
    """``[references]``: the vote's parameters, each ship's references (none: off) and their faults."""

    window: int
    k: float
    bias_tol_m: float
    k_var: float
    freeze_samples: int
    confirm: int
    main: tuple[ReferenceConfig, ...]
    supply: tuple[ReferenceConfig, ...]
    faults: tuple[ReferenceFaultConfig, ...]

    def of(self, ship: str) -> tuple[ReferenceConfig, ...]:
        return self.main if ship == "main" else self.supply


# table -> its typed configuration, an attribute of Scenario under the table's name
TYPED: dict[str, type] = {
    "main": MainShipConfig, "supply": ShipConfig, "offset": OffsetConfig, "controller": ControllerConfig,
    "environment": EnvironmentConfig, "evaluation": EvaluationConfig, "breakaway": BreakawayConfig,
    "watchdog": WatchdogConfig, "safety": SafetyConfig, "waves": WavesConfig, "wind": WindConfig,
    "interaction": InteractionConfig, "thrusters": ThrustersConfig, "references": ReferencesConfig,
}


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario: the top-level keys and ``[rates]`` as fields, the tables as typed configurations
    (SI units, radians), the file itself (``path``, ``text``) for the recordings."""

    name: str
    description: str
    base: str          # the base file as written in the scenario, "" if none
    path: str
    text: str
    seed: int
    duration_s: float
    tick_hz: float
    sensor_hz: float
    health_hz: float
    main: MainShipConfig
    supply: ShipConfig
    offset: OffsetConfig
    controller: ControllerConfig
    sensors: dict[str, SensorSpec]
    environment: EnvironmentConfig
    evaluation: EvaluationConfig
    breakaway: BreakawayConfig
    watchdog: WatchdogConfig
    safety: SafetyConfig
    waves: WavesConfig
    wind: WindConfig
    interaction: InteractionConfig
    thrusters: ThrustersConfig
    references: ReferencesConfig
    faults: tuple[dict[str, Any], ...]
    nodes: Mapping[str, NodeChoice]  # [nodes] and --node: node or role → the implementation chosen

    @property
    def dt(self) -> float:
        return 1.0 / self.tick_hz

    @property
    def sensor_every(self) -> int:
        """Sensor period in ticks."""
        return round(self.tick_hz / self.sensor_hz)

    @property
    def steps(self) -> int:
        return round(self.duration_s * self.tick_hz)

    def ship(self, name: str) -> ShipConfig:
        """``main`` or ``supply``."""
        return {"main": self.main, "supply": self.supply}[name]

    @property
    def station_offset(self) -> Offset:
        """The station: ``[offset]``, with the approach, and the scheduled ``[breakaway]``."""
        o, b = self.offset, self.breakaway
        return Offset(
            frame=o.frame, r=(o.x, o.y, o.psi), approach_from=o.approach_from,
            approach_start=o.approach_start_s, approach_duration=o.approach_duration_s,
            breakaway_at=b.at_s, breakaway_to=b.to, breakaway_duration=b.duration_s,
        )


    def with_overrides(self, *, duration_s: float | None = None, seed: int | None = None,
                       nodes: Iterable[str] = ()) -> Scenario:
        """The same scenario with another duration or seed, or other node implementations
        (``--node NAME=USE`` strings, laid over the scenario's own ``[nodes]``)."""
        if duration_s is not None:
            check_steps("--duration", "", float(duration_s), self.tick_hz)
        chosen = dict(self.nodes)
        chosen.update(parse_node_option(text) for text in nodes)
        return replace(
            self,
            duration_s=self.duration_s if duration_s is None else float(duration_s),
            seed=self.seed if seed is None else int(seed),
            nodes=chosen,
        )


def check_steps(file: str, where: str, duration_s: float, tick_hz: float) -> None:
    """duration × rate within :data:`MAX_STEPS`."""
    steps = duration_s * tick_hz
    if steps > MAX_STEPS:
        raise ScenarioError(file, where, f"{duration_s:g} s at {tick_hz:g} Hz is {steps:.3g} ticks: "
                                         f"a run may have at most {MAX_STEPS:.0e} (shorten it or lower rates.tick_hz)")


def _float(file: str, where: str, value: float) -> float:
    try:  # TOML integers are unbounded in tomllib; float() of a huge one overflows
        return float(value)
    except OverflowError:
        raise ScenarioError(file, where, f"number too large ({str(value)[:12]}…)") from None


def _check(file: str, where: str, value: Any, spec: tuple[Any, Any, Any, str]) -> Any:
    typ, _default, check, why = spec
    if typ == "vec3" or typ == "vec2":
        n = 3 if typ == "vec3" else 2
        if not (isinstance(value, list) and len(value) in ((n,) if typ == "vec3" else (0, n))
                and all(isinstance(c, NUM) and not isinstance(c, bool) for c in value)):
            raise ScenarioError(file, where, f"expected a list of {n} numbers {why}".rstrip())
        value = [_float(file, where, c) for c in value]
        if not all(math.isfinite(c) for c in value):
            raise ScenarioError(file, where, "values must be finite")
    elif typ is NUM:
        if isinstance(value, bool) or not isinstance(value, NUM):
            raise ScenarioError(file, where, f"expected a number, got {type(value).__name__} {value!r}")
        value = _float(file, where, value)
        if not math.isfinite(value):
            raise ScenarioError(file, where, "must be finite")
    elif typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(file, where, f"expected an integer, got {type(value).__name__} {value!r}")
    elif not isinstance(value, typ):
        raise ScenarioError(file, where, f"expected {typ.__name__}, got {type(value).__name__} {value!r}")
    if check is not None and not check(value):
        raise ScenarioError(file, where, f"{why} (got {value!r:.80})")
    return value


def _table(file: str, name: str, raw: Any, spec: dict[str, tuple[Any, Any, Any, str]],
           extra: tuple[str, ...] = ()) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise ScenarioError(file, name, "expected a table")
    out: dict[str, Any] = {}
    for k, v in raw.items():
        where = f"{name}.{k}" if name else k
        if k in extra:
            continue
        if k not in spec:
            raise ScenarioError(file, where, f"unknown key (known: {', '.join(sorted(spec))})")
        out[k] = _check(file, where, v, spec[k])
    for k, s in spec.items():
        if k not in out:
            if s[1] is _REQ:
                raise ScenarioError(file, f"{name}.{k}" if name else k, "required key is missing")
            out[k] = s[1]
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read(path: Path, depth: int = 0) -> dict[str, Any]:
    file = str(path)
    if not path.is_file():
        raise ScenarioError(file, "", "no such scenario file")
    size = path.stat().st_size
    if size > MAX_SCENARIO_BYTES:
        raise ScenarioError(file, "", f"{size} bytes: a scenario file may have at most {MAX_SCENARIO_BYTES}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(file, "", f"not valid TOML: {exc}") from None
    base = raw.get("base")
    if base:
        if not isinstance(base, str):
            raise ScenarioError(file, "base", "expected a file name")
        if depth > 4:
            raise ScenarioError(file, "base", "bases nested too deep")
        bpath = path.parent / base
        if not bpath.is_file() and base in shipped_scenarios():  # base = "paper": the shipped one
            bpath = shipped_scenarios()[base]
        if not bpath.is_file():  # name the file that refers to it, not just the missing one
            raise ScenarioError(file, "base", f"no such scenario file {str(bpath)!r}")
        raw = _merge(_read(bpath, depth + 1), raw)  # its own base, as written, over the base's
    return raw


def merged_table(path: str | Path) -> dict[str, Any]:
    """A scenario file's raw table with its bases merged in (what :func:`load_scenario` validates): a
    self-contained scenario, for an FMU that carries it."""
    raw = _read(scenario_path(path))
    raw.pop("base", None)
    return raw


SHIPPED_PACKAGE = "shipsync.scenarios"
DEFAULT_SCENARIO = "paper"


def shipped_scenarios() -> dict[str, Path]:
    """Name → file of every scenario shipped with the package, sorted by name."""
    from importlib import resources

    root = Path(str(resources.files(SHIPPED_PACKAGE)))
    return {p.stem: p for p in sorted(root.glob("*.toml"))}


def scenario_path(name_or_path: str | Path) -> Path:
    """A shipped scenario's file for a bare name (``paper``); anything with a path separator or a
    ``.toml`` ending, or a name that is not shipped, is taken as a path."""
    s = str(name_or_path)
    if "/" not in s and "\\" not in s and not s.endswith(".toml"):
        found = shipped_scenarios().get(s)
        if found is not None:
            return found
        if not Path(s).exists():
            known = ", ".join(shipped_scenarios())
            raise ScenarioError(s, "", f"no such scenario file, nor a shipped scenario (shipped: {known})")
    return Path(s)


def override_spec(key: str, *, file: str = "--set") -> tuple[Any, Any, Any, str]:
    """The :data:`SCHEMA` entry of a dotted scenario key (``environment.current_speed``, ``seed``,
    ``sensor.main.sigma_pos_m``); an unknown one is a :class:`ScenarioError` naming the known keys."""
    parts = key.split(".")
    if len(parts) == 1 and parts[0] in SCHEMA[""] and parts[0] not in ("name", "base"):
        return SCHEMA[""][parts[0]]
    table = parts[0]
    if len(parts) == 3 and table in SUBTABLES and parts[1] in SUBTABLES[table]:
        parts = [table, parts[2]]
    if len(parts) != 2 or table not in SCHEMA or not table:
        known = ", ".join(k for k in SCHEMA if k)
        raise ScenarioError(file, key, f"unknown scenario key: expected TABLE.KEY with TABLE one of {known}, "
                                       "or seed, duration_s, description")
    if parts[1] not in SCHEMA[table]:
        raise ScenarioError(file, key, f"unknown key of [{table}] (known: {', '.join(sorted(SCHEMA[table]))})")
    return SCHEMA[table][parts[1]]


def check_override(key: str, value: Any, *, file: str = "--set") -> Any:
    """``value`` for the dotted ``key``, validated as the scenario file would be (one-line errors)."""
    return _check(file, key, value, override_spec(key, file=file))


def parse_set_option(text: str) -> tuple[str, Any]:
    """``--set KEY=VALUE`` (VALUE a TOML value: ``0.5``, ``"earth"``, ``[1, 2, 0]``) → (key, validated value)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError("--set", text, "expected KEY=VALUE (e.g. environment.current_speed=0.5)")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()  # a bare word: a string (law=tracking)
    return key, check_override(key, parsed)


def format_override(key: str, value: Any) -> str:
    """The ``--set`` text of one override (the inverse of :func:`parse_set_option`)."""
    if isinstance(value, bool):
        v = "true" if value else "false"
    elif isinstance(value, str):
        v = '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    elif isinstance(value, float):
        v = repr(value)
    elif isinstance(value, list | tuple):
        v = "[" + ", ".join(repr(float(c)) for c in value) + "]"
    else:
        v = str(value)
    return f"{key}={v}"


def _apply_overrides(raw: dict[str, Any], overrides: Mapping[str, Any], file: str) -> dict[str, Any]:
    out = _merge(raw, {})
    for key, value in overrides.items():
        v = check_override(key, value, file=file)
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            sub = node.get(part, {})
            node[part] = dict(sub) if isinstance(sub, dict) else {}  # copied: the base's tables stay as read
            node = node[part]
        node[parts[-1]] = list(v) if isinstance(v, list | tuple) else v
    return out


def _resolve_safety(file: str, s: dict[str, Any], offset: dict[str, Any]) -> None:
    """The derived ``[safety]`` separations (-1) from the station's distance, and their order checked."""
    d = math.hypot(offset["x"], offset["y"])
    if s["min_separation_m"] == -1.0:
        if d <= 0.0:
            raise ScenarioError(file, "safety.min_separation_m", "the station is 0 m from the main ship: "
                                "give the safety limit in metres")
        s["min_separation_m"] = LIMIT_FRACTION * d
    lim = s["min_separation_m"]
    if s["breakaway_separation_m"] == -1.0:
        s["breakaway_separation_m"] = lim + BREAKAWAY_MARGIN_FRACTION * max(0.0, d - lim)
    if s["breakaway_separation_m"] < lim:
        raise ScenarioError(file, "safety.breakaway_separation_m",
                            f"must be ≥ safety.min_separation_m ({lim:g} m): break away before the limit")
    if d > 0.0 and s["breakaway_separation_m"] >= d:
        raise ScenarioError(file, "safety.breakaway_separation_m",
                            f"must be < the station's distance ({d:g} m), or the monitor breaks away on station")


def _thruster_faults(file: str, raw: Any) -> tuple[ThrusterFaultConfig, ...]:
    """``[[thrusters.faults]]``, validated, in time order."""
    if not isinstance(raw, list) or not all(isinstance(f, dict) for f in raw):
        raise ScenarioError(file, "thrusters.faults", "expected an array of tables [[thrusters.faults]]")
    if len(raw) > MAX_THRUSTER_FAULTS:
        raise ScenarioError(file, "thrusters.faults", f"{len(raw)} tables: at most {MAX_THRUSTER_FAULTS}")
    out = []
    for i, f in enumerate(raw):
        t = _table(file, f"thrusters.faults[{i}]", f, THRUSTER_FAULT_KEYS)
        if t["kind"] == "reduced" and not 0 <= t["value"] <= 1:
            raise ScenarioError(file, f"thrusters.faults[{i}].value",
                                f"a reduced thruster keeps a fraction 0…1 of its limits (got {t['value']:g})")
        out.append(ThrusterFaultConfig(**t))
    return tuple(sorted(out, key=lambda f: f.at_s))


def _references(file: str, raw: Any) -> dict[str, Any]:
    """``[[references.main]]``, ``[[references.supply]]`` and ``[[references.faults]]``, validated."""
    if not isinstance(raw, dict):
        raw = {}
    out: dict[str, Any] = {}
    names: dict[str, set[str]] = {}
    for ship in ("main", "supply"):
        items = raw.get(ship, [])
        where = f"references.{ship}"
        if not isinstance(items, list) or not all(isinstance(f, dict) for f in items):
            raise ScenarioError(file, where, f"expected an array of tables [[{where}]]")
        if len(items) > MAX_REFERENCES:
            raise ScenarioError(file, where, f"{len(items)} references: at most {MAX_REFERENCES}")
        refs = []
        for i, item in enumerate(items):
            t = _table(file, f"{where}[{i}]", item, REFERENCE_KEYS)
            if t["name"] in names.setdefault(ship, set()):
                raise ScenarioError(file, f"{where}[{i}].name", f"{t['name']!r} is named twice on the {ship} ship")
            if t["kind"] == "range-bearing" and ship != "supply":
                raise ScenarioError(file, f"{where}[{i}].kind", "a range-bearing reference measures the main "
                                    "ship from the supply ship: under [[references.supply]] only")
            names[ship].add(t["name"])
            refs.append(_typed(ReferenceConfig, "references", t))
        out[ship] = tuple(refs)
    items = raw.get("faults", [])
    if not isinstance(items, list) or not all(isinstance(f, dict) for f in items):
        raise ScenarioError(file, "references.faults", "expected an array of tables [[references.faults]]")
    if len(items) > MAX_REFERENCE_FAULTS:
        raise ScenarioError(file, "references.faults", f"{len(items)} tables: at most {MAX_REFERENCE_FAULTS}")
    faults = []
    for i, item in enumerate(items):
        where = f"references.faults[{i}]"
        t = _table(file, where, item, REFERENCE_FAULT_KEYS)
        if t["reference"] not in names.get(t["ship"], set()):
            known = ", ".join(sorted(names.get(t["ship"], ()))) or "none"
            raise ScenarioError(file, f"{where}.reference", f"{t['reference'][:40]!r} is not a reference of the "
                                f"{t['ship']} ship (its references: {known})")
        if t["kind"] in ("jump", "drift", "bias") and len(t["value"]) != 2:
            raise ScenarioError(file, f"{where}.value", f"a {t['kind']} needs value = [x, y] "
                                f"({'m/s' if t['kind'] == 'drift' else 'm'}, NED)")
        faults.append(_typed(ReferenceFaultConfig, "references", t))
    out["faults"] = tuple(sorted(faults, key=lambda f: f.at_s))
    return out


def load_scenario(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario: a shipped one by name (``paper``) or a file (see :data:`SCHEMA`).

    ``overrides`` maps dotted keys (``environment.current_speed``) to values laid over the file's before
    it is validated, as ``--set`` does; the scenario's ``text`` then ends with them as comments, so a
    recording says what it ran."""
    p = scenario_path(path)
    file = str(p)
    raw = _read(p)
    text = p.read_text(encoding="utf-8")
    if overrides:
        raw = _apply_overrides(raw, overrides, "--set")
        text += "\n# overrides (--set)\n" + "".join(f"# {format_override(k, v)}\n" for k, v in overrides.items())
    top_spec = SCHEMA[""]
    tables_known = set(SCHEMA) - {""} | {"faults", "nodes"}
    top_raw = {k: v for k, v in raw.items() if not isinstance(v, dict | list) or k in top_spec}
    for k, v in raw.items():
        if k in tables_known and k != "faults" and not isinstance(v, dict):
            raise ScenarioError(file, k, f"expected a table [{k}], got {type(v).__name__} {v!r}")
        if isinstance(v, dict | list) and k not in tables_known and k not in top_spec:
            raise ScenarioError(file, k, f"unknown table (known: {', '.join(sorted(tables_known))})")
    top = _table(file, "", top_raw, top_spec)
    checked: dict[str, dict[str, Any]] = {}
    for name, spec in SCHEMA.items():
        if not name:
            continue
        sub = SUBTABLES.get(name, ())
        extra = ("plan",) if name == "main" else ("faults",) if name == "thrusters" else \
            ("main", "supply", "faults") if name == "references" else sub
        checked[name] = _table(file, name, raw.get(name, {}), spec, extra)
    # per-ship sensor overrides
    sensors: dict[str, SensorSpec] = {}
    sraw = raw.get("sensor", {})
    for ship in ("main", "supply"):
        over = sraw.get(ship, {}) if isinstance(sraw, dict) else {}
        if not isinstance(over, dict):
            raise ScenarioError(file, f"sensor.{ship}", f"expected a table [sensor.{ship}], got {over!r}")
        t = _table(file, f"sensor.{ship}", _merge({k: v for k, v in sraw.items() if k not in ("main", "supply")},
                                                   over), SCHEMA["sensor"])
        sensors[ship] = _typed(SensorSpec, "sensor", t)
    # plan
    plan_raw = raw.get("main", {}).get("plan", [{"t": 0.0, "speed": 0.0, "heading_deg": 0.0}])
    if not isinstance(plan_raw, list) or not plan_raw:
        raise ScenarioError(file, "main.plan", "expected a non-empty array of tables [[main.plan]]")
    if len(plan_raw) > MAX_PLAN_POINTS:
        raise ScenarioError(file, "main.plan", f"{len(plan_raw)} points: at most {MAX_PLAN_POINTS}")
    plan: list[PlanPoint] = []
    for i, pt in enumerate(plan_raw):
        t = _table(file, f"main.plan[{i}]", pt, PLAN_KEYS)
        if plan and t["t"] < plan[-1].t:
            raise ScenarioError(file, f"main.plan[{i}].t", "plan times must not decrease")
        plan.append(_typed(PlanPoint, "plan", t))
    nraw = raw.get("nodes", {})
    nodes = {name: node_choice(file, f"nodes.{name}", v) for name, v in nraw.items()}
    faults = raw.get("faults", [])
    if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
        raise ScenarioError(file, "faults", "expected an array of tables [[faults]]")
    if len(faults) > MAX_FAULTS:
        raise ScenarioError(file, "faults", f"{len(faults)} tables: at most {MAX_FAULTS}")
    load_faults(faults, file=file)  # validated here, so a bad [[faults]] table fails at load
    w = checked["watchdog"]
    if w["breakaway_after_s"] <= w["degraded_after_s"]:
        raise ScenarioError(file, "watchdog.breakaway_after_s",
                            f"must be > watchdog.degraded_after_s ({w['degraded_after_s']:g})")
    _resolve_safety(file, checked["safety"], checked["offset"])
    rates = checked["rates"]
    check_steps(file, "duration_s", top["duration_s"], rates["tick_hz"])
    ratio = rates["tick_hz"] / rates["sensor_hz"]
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ScenarioError(file, "rates.sensor_hz", "tick_hz must be a whole multiple of sensor_hz")
    typed: dict[str, Any] = {name: _typed(cls, name, checked[name]) for name, cls in TYPED.items()
                             if name not in ("main", "thrusters", "references")}
    typed["thrusters"] = _typed(ThrustersConfig, "thrusters", checked["thrusters"],
                                faults=_thruster_faults(file, raw.get("thrusters", {}).get("faults", [])))
    typed["references"] = _typed(ReferencesConfig, "references", checked["references"],
                                 **_references(file, raw.get("references", {})))
    return Scenario(
        **{k: top[k] for k in top_spec}, path=file, text=text, **rates,
        main=_typed(MainShipConfig, "main", checked["main"], plan=tuple(plan)), **typed,
        sensors=sensors, faults=tuple(faults), nodes=nodes,
    )
