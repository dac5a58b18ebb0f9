"""Run metrics from the true states (the same for ``shipsync sim`` and ``shipsync up``).

``state_digest`` is the SHA-256 of both ships' true η and ν as little-endian float64, main then supply,
at every plant step: two runs with the same digest took the very same trajectory, to the bit.

``metrics.json`` is strict JSON (:func:`write_metrics`): a metric that is not a finite number is written
``null``, with ``<key>_reason`` beside it saying why.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from shipsync.config.scenario import Scenario
from shipsync.wire.contract import Estimate, ModeKind, ShipState

_PACK = struct.Struct("<12d").pack
_BREAKAWAY = ModeKind.BREAKAWAY  # compared every tick: a global, not an enum member lookup
MAX_SERIES = 50_000  # points kept for the report: a longer run keeps every 2nd, 4th, … tick (memory stays flat)


class MetricsAccumulator:
    def __init__(self, sc: Scenario, *, keep_series: bool = False) -> None:
        self.sc = sc
        self.offset = sc.station_offset
        self.eval_start = sc.evaluation.start_s
        self.h = hashlib.sha256()
        self.steps = 0
        self.max_xy = 0.0
        self.sq = 0.0
        self.n_eval = 0
        self.min_sep = math.inf
        self.final_e = (math.nan, math.nan, math.nan)
        self.last_est: Estimate | None = None
        self._last: tuple[float, tuple[float, float, float]] | None = None  # the newest (t, η_m)
        self.keep = keep_series
        self.series: dict[str, list[Any]] = {k: [] for k in ("t", "eta_m", "eta_s", "e", "obs_err", "tau")}
        self.stride = 1  # the series keeps the ticks whose count is a multiple of this
        self.watched = False  # add_verdicts was called: the run reports breakaway_ordered_at_s
        self.breakaway_at = math.nan

    def add(self, k: int, main: ShipState, supply: ShipState) -> None:
        em, es = main.eta, supply.eta
        self.h.update(_PACK(*em, *main.nu, *es, *supply.nu))
        self.steps += 1
        t = main.stamp
        e = self.offset.error(t, es, em)
        exy = math.hypot(e[0], e[1])
        if t >= self.eval_start:
            self.max_xy = max(self.max_xy, exy)
            self.sq += exy * exy
            self.n_eval += 1
        self.min_sep = min(self.min_sep, math.hypot(es[0] - em[0], es[1] - em[1]))
        self.final_e = e
        self._last = (t, em)  # the station there, for the observer's error, is taken when it is asked for
        if self.keep and (self.steps - 1) % self.stride == 0:
            s = self.series
            if len(s["t"]) >= MAX_SERIES:  # full: keep every other point and take every other tick from now
                for v in s.values():
                    del v[1::2]
                self.stride *= 2
                if (self.steps - 1) % self.stride:
                    return
            s["t"].append(t)
            s["eta_m"].append(em)
            s["eta_s"].append(es)
            s["e"].append(e)
            s["tau"].append(supply.tau)
            est = self.last_est
            st = self.last_station
            s["obs_err"].append(
                (math.nan,) * 3 if est is None else
                (est.eta_m_hat[0] - st[0], est.eta_m_hat[1] - st[1], est.eta_s_hat[0] - es[0]))

    @property
    def last_station(self) -> tuple[float, float, float]:
        """The station at the newest step (NaN before the first)."""
        if self._last is None:
            return (math.nan, math.nan, math.nan)
        return self.offset.station(*self._last)

    def add_estimate(self, est: Estimate) -> None:
        self.last_est = est

    def add_verdicts(self, mode: Any, safety: Any) -> None:
        """The tick's newest ``mode`` and ``safety`` (either may be None): the first breakaway either of
        them ordered (the controller's mode, or the safety monitor's verdict) is the run's."""
        self.watched = True
        if self.breakaway_at == self.breakaway_at:  # already ordered (not NaN)
            return
        if mode is not None and mode.mode == _BREAKAWAY:
            self.breakaway_at = mode.stamp
        elif safety is not None and safety.verdict == _BREAKAWAY:
            self.breakaway_at = safety.stamp

    def result(self, wall_s: float) -> dict[str, Any]:
        sc = self.sc
        duration = (self.steps - 1) * sc.dt if self.steps else 0.0
        est, st = self.last_est, self.last_station
        obs = (math.hypot(est.eta_m_hat[0] - st[0], est.eta_m_hat[1] - st[1]) if est is not None
               else math.nan)
        return {
            "scenario": sc.name,
            "seed": sc.seed,
            "duration_s": duration,
            "steps": self.steps,
            "wall_s": wall_s,
            "realtime_factor": duration / wall_s if wall_s > 0 else math.inf,
            "final_error_xy_m": math.hypot(self.final_e[0], self.final_e[1]),
            "final_error_psi_deg": math.degrees(abs(self.final_e[2])),
            # over the evaluation window: NaN, like the RMS, when the run ends before the window opens
            "max_error_xy_m": self.max_xy if self.n_eval else math.nan,
            "rms_error_xy_m": math.sqrt(self.sq / self.n_eval) if self.n_eval else math.nan,
            "min_separation_m": self.min_sep,
            "final_observer_error_m": obs,
            "state_digest": self.h.hexdigest(),
            # when a breakaway was first ordered, by the controller or the safety monitor (NaN: never)
            **({"breakaway_ordered_at_s": self.breakaway_at} if self.watched else {}),
        }


# why a metric may have no finite value (the others get a generic reason)
REASONS: dict[str, str] = {
    "realtime_factor": "the wall time was 0 s: too short to measure",
    "max_error_xy_m": "no step inside the evaluation window: the run ended before [evaluation] start_s",
    "rms_error_xy_m": "no step inside the evaluation window: the run ended before [evaluation] start_s",
    "final_observer_error_m": "the observer made no estimate",
    "min_separation_m": "no step was taken",
    "breakaway_ordered_at_s": "no breakaway was ordered",
}


def json_ready(value: Any, reasons: Mapping[str, str] = REASONS) -> Any:
    """``value`` with every non-finite float made None; in a dict, ``<key>_reason`` follows such a key."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out[k] = json_ready(v, reasons)
            if isinstance(v, float) and not math.isfinite(v):
                out[f"{k}_reason"] = reasons.get(k, f"not a finite number ({v})")
        return out
    if isinstance(value, list | tuple):
        return [json_ready(v, reasons) for v in value]
    return value


def metrics_json(metrics: Mapping[str, Any], reasons: Mapping[str, str] = REASONS) -> str:
    """``metrics`` as strict JSON text (no NaN, no Infinity), one key a line."""
    return json.dumps(json_ready(metrics, reasons), indent=2, allow_nan=False) + "\n"


def write_metrics(path: Path, metrics: Mapping[str, Any], reasons: Mapping[str, str] = REASONS) -> None:
    """Write ``metrics.json`` (``shipsync sim`` and ``shipsync up``)."""
    path.write_text(metrics_json(metrics, reasons), encoding="utf-8")
