"""Wind: relative wind, Blendermann's loads for the paper vessel, the NPD gust spectrum and its realisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate
from shipsync.ship.wind import (
    PAPER_WIND,
    RHO_AIR,
    Wind,
    npd_spectrum,
    npd_variance,
    relative_wind,
    wind_coefficients,
    wind_load,
)

P = PAPER_WIND
SETTINGS = settings(max_examples=40, deadline=None)


def test_relative_wind_conventions() -> None:
    # a ship making 5 m/s in calm air feels a head wind of 5 m/s
    assert relative_wind(0.0, 0.0, 0.3, 5.0, 0.0) == pytest.approx((5.0, 0.0))
    # wind blowing toward the west (from the east) on a ship heading north: from starboard, γ = −π/2
    vr, g = relative_wind(10.0, -math.pi / 2, 0.0, 0.0, 0.0)
    assert vr == pytest.approx(10.0) and g == pytest.approx(-math.pi / 2)
    # from ahead: blowing toward the south on a ship heading north
    assert relative_wind(8.0, math.pi, 0.0, 0.0, 0.0)[1] == pytest.approx(0.0, abs=1e-12)
    # the ship's velocity adds: 10 m/s from port plus 10 m/s ahead → 45° on the port bow
    vr, g = relative_wind(10.0, math.pi / 2, 0.0, 10.0, 0.0)
    assert vr == pytest.approx(10 * math.sqrt(2)) and g == pytest.approx(math.pi / 4)


def test_head_wind_is_pure_drag() -> None:
    q = 0.5 * RHO_AIR * 20.0**2
    fx, fy, fn = wind_load(20.0, 0.0, P)
    assert fx == pytest.approx(-q * 0.55 * P.A_F) and fx < 0
    assert fy == pytest.approx(0.0, abs=1e-9) and fn == pytest.approx(0.0, abs=1e-6)
    fx, fy, fn = wind_load(20.0, math.pi, P)  # from astern: pushes ahead, the stern coefficient
    assert fx == pytest.approx(q * 0.80 * P.A_F)
    assert fy == pytest.approx(0.0, abs=1e-6)


def test_beam_wind_by_hand() -> None:
    """γ = π/2 (from port): Δ = 1, C_X = 0, C_Y = CD_t, C_N = (s_L/L_oa) CD_t: Y = q·0.90·520 to starboard,
    fn = q·0.90·520·12 (bow to starboard: the centroid is forward). Blendermann's C_Y peaks slightly
    off the beam (Δ < 1 there): beam Y is within 3 % of the maximum over γ."""
    q = 0.5 * RHO_AIR * 15.0**2
    fx, fy, fn = wind_load(15.0, math.pi / 2, P)
    assert fx == pytest.approx(0.0, abs=1e-6)
    assert fy == pytest.approx(q * 0.90 * 520.0)
    assert fn == pytest.approx(q * 0.90 * 520.0 * 12.0)
    _, fy2, fn2 = wind_load(15.0, -math.pi / 2, P)
    assert (fy2, fn2) == pytest.approx((-fy, -fn))
    ys = [wind_load(15.0, g, P)[1] for g in np.linspace(0, math.pi, 721)]
    assert fy <= max(ys) < 1.03 * fy


def test_coefficients_at_45_degrees_by_hand() -> None:
    cdl = 0.55 * 230.0 / 520.0
    den = 1 - 0.5 * 0.55 * (1 - cdl / 0.90) * 1.0  # sin² 90° = 1
    g = math.pi / 4
    cx, cy, cn = wind_coefficients(g, P)
    assert cx == pytest.approx(-0.55 * math.cos(g) / den)
    assert cy == pytest.approx(0.90 * math.sin(g) / den)
    assert cn == pytest.approx((12.0 / 80.0 + 0.18 * math.pi / 4) * cy)


@given(g=st.floats(-math.pi, math.pi), V=st.floats(0.1, 40.0), k=st.floats(0.1, 5.0))
@SETTINGS
def test_symmetry_and_v_squared(g: float, V: float, k: float) -> None:
    cx, cy, cn = wind_coefficients(g, P)
    mx, my, mn = wind_coefficients(-g, P)
    assert mx == pytest.approx(cx, abs=1e-12) and my == pytest.approx(-cy, abs=1e-12)
    assert mn == pytest.approx(-cn, abs=1e-12)
    a, b = wind_load(V, g, P), wind_load(k * V, g, P)
    assert b == pytest.approx(tuple(k * k * x for x in a), rel=1e-12, abs=1e-9)


def test_zero_wind_zero_load() -> None:
    assert wind_load(0.0, 1.0, P) == (0.0, 0.0, 0.0)
    assert Wind(0.0, 1.0, seed=1).load(10.0, 0.2, 0.0, 0.0) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(("U0", "z"), [(10.0, 10.0), (20.0, 10.0), (15.0, 30.0)])
def test_npd_variance_closed_form(U0: float, z: float) -> None:
    num = integrate.quad(lambda f: npd_spectrum(f, U0, z), 0.0, np.inf, limit=400)[0]
    assert npd_variance(U0, z) == pytest.approx(num, rel=1e-6)


def test_gust_realisation_variance_and_determinism() -> None:
    """Σ A²/2 against ∫ S df over the band (log bins: within 1 %); the sample variance of a 12 h record at
    1 s against Σ A²/2 within 3 standard errors √(∫S² df / T)/σ² (≈ 3 % here, the gusts reach 10 min)."""
    U0 = 15.0
    w = Wind(U0, 0.5, n=200, seed=4)
    band = integrate.quad(lambda f: npd_spectrum(f, U0), 1 / 600, 0.5, limit=400)[0]
    assert w.gust_variance == pytest.approx(band, rel=0.01)
    T = 12 * 3600.0
    s = w.speed_np(np.arange(0.0, T, 1.0))
    s2 = integrate.quad(lambda f: npd_spectrum(f, U0) ** 2, 1 / 600, 0.5, limit=400)[0]
    rel = math.sqrt(s2 / T) / w.gust_variance
    assert abs(s.var() / w.gust_variance - 1) < 3 * rel, (s.var() / w.gust_variance, rel)
    assert s.mean() == pytest.approx(U0, abs=4 * math.sqrt(w.gust_variance * rel))
    assert [w.speed(t) for t in range(20)] == [Wind(U0, 0.5, n=200, seed=4).speed(t) for t in range(20)]
    assert [w.speed(t) for t in range(20)] != [Wind(U0, 0.5, n=200, seed=5).speed(t) for t in range(20)]
    np.testing.assert_allclose(w.speed_np(np.arange(20.0)), [w.speed(t) for t in range(20)], rtol=1e-12)


def test_gust_kernel_equals_the_loop_and_remembers_one_time() -> None:
    """``speed`` (numpy dot) against ``speed_ref`` (the loop), to 1e-12 of U0 + Σ|A_i| (a reordered sum; see
    tests/test_waves.py), up to an hour; asking twice at one time (both ships' plants) gives the same bits,
    as does a fresh realisation."""
    w = Wind(15.0, 0.5, n=50, seed=4)
    scale = w.U0 + sum(abs(a) for a in w.amp)
    for t in [0.0, 0.1, 13.7, 899.9, 3600.0, *np.linspace(0.0, 600.0, 101)]:
        v = w.speed(t)
        assert abs(v - w.speed_ref(t)) <= 1e-12 * scale
        assert w.speed(t) == v == Wind(15.0, 0.5, n=50, seed=4).speed(t)
