"""The least-squares slope of a line through the samples of a sliding time window.

For samples (tᵢ, dᵢ), i = 1…n, the slope of the least-squares line is

    b = Σ (tᵢ − t̄)(dᵢ − d̄) / Σ (tᵢ − t̄)²

(:func:`window_slope`, the readable reference: two passes over the window). :class:`SlidingSlope` keeps the
window and its five sums n, Σu, Σw, Σu², Σuw of u = t − t₀, w = d − d₀ (t₀, d₀: the anchor, a sample of the
window) up to date as samples come and go, so the slope costs O(1) per sample instead of O(n):

    b = (Σuw − Σu Σw / n) / (Σu² − (Σu)² / n)

which is the same b (a shift of t or d does not change it). Anchoring keeps the sums small, so that the
subtractions do not cancel the digits that matter; the sums are rebuilt from the window, with a new anchor,
each time as many samples have left as it holds, so that the round-off of adding and removing stays that of
a few window lengths. The two agree to a few units in the last place of the sums (tests/test_slope.py:
|Δb| ≤ 1e-9 (1 + |b|) over random windows, and on the shipped scenarios' separations).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence


def window_slope(samples: Sequence[tuple[float, float]]) -> float:
    """Least-squares slope of d over t, mean-centred, in two plain passes (the reference)."""
    st = sd = 0.0
    for t, d in samples:
        st += t
        sd += d
    n = len(samples)
    tm, dm = st / n, sd / n
    stt = std = 0.0
    for t, d in samples:
        dt = t - tm
        stt += dt ** 2
        std += dt * (d - dm)
    return std / stt


class SlidingSlope:
    """A window of (t, d) samples, appended in time order and dropped from the oldest, with its slope."""

    __slots__ = ("_d0", "_left", "_su", "_suu", "_suw", "_sw", "_t0", "samples")

    def __init__(self) -> None:
        self.samples: deque[tuple[float, float]] = deque()
        self._t0 = self._d0 = 0.0
        self._su = self._sw = self._suu = self._suw = 0.0
        self._left = 0  # samples dropped since the sums were last rebuilt

    def __len__(self) -> int:
        return len(self.samples)

    def span(self) -> float:
        """Time from the oldest sample to the newest (0 with fewer than two)."""
        xs = self.samples
        return xs[-1][0] - xs[0][0] if xs else 0.0

    def _rebuild(self) -> None:
        xs = self.samples
        self._t0, self._d0 = xs[0] if xs else (0.0, 0.0)
        t0, d0 = self._t0, self._d0
        su = sw = suu = suw = 0.0
        for t, d in xs:
            u, w = t - t0, d - d0
            su += u
            sw += w
            suu += u * u
            suw += u * w
        self._su, self._sw, self._suu, self._suw = su, sw, suu, suw
        self._left = 0

    def append(self, t: float, d: float) -> None:
        if not self.samples:
            self.samples.append((t, d))
            self._rebuild()
            return
        self.samples.append((t, d))
        u, w = t - self._t0, d - self._d0
        self._su += u
        self._sw += w
        self._suu += u * u
        self._suw += u * w

    def drop_before(self, t_min: float) -> None:
        """Drop the samples older than ``t_min`` (from the oldest: the window is in time order)."""
        xs = self.samples
        t0, d0 = self._t0, self._d0
        while xs and xs[0][0] < t_min:
            t, d = xs.popleft()
            u, w = t - t0, d - d0
            self._su -= u
            self._sw -= w
            self._suu -= u * u
            self._suw -= u * w
            self._left += 1
        if self._left >= len(xs):
            self._rebuild()

    def slope(self) -> float:
        """The least-squares slope of the window (as :func:`window_slope`; needs two distinct times)."""
        n = len(self.samples)
        su = self._su
        return (self._suw - su * self._sw / n) / (self._suu - su * su / n)
