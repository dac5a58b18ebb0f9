"""Irregular waves: JONSWAP against DNV-RP-C205, the seeded realisation, wave-frequency motion, drift."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, special
from shipsync.ship.hull import PAPER_HULL
from shipsync.ship.waves import (
    DriftCoefficients,
    Phases,
    WaveField,
    WaveLoads,
    bessel_i1,
    bessel_k1,
    jonswap,
    jonswap_np,
    pierson_moskowitz,
    reflection_squared,
    spectral_moment,
    spectral_moments,
    spreading_density,
)

SETTINGS = settings(max_examples=25, deadline=None)


@given(Hs=st.floats(0.5, 15.0), Tp=st.floats(4.0, 20.0), gamma=st.floats(1.0, 7.0))
@SETTINGS
def test_hs_is_four_sqrt_m0_within_one_percent(Hs: float, Tp: float, gamma: float) -> None:
    """A_γ = 1 − 0.287 ln γ is DNV's approximate normaliser: 4√m0 = Hs within 1 % for 1 ≤ γ ≤ 7 (the
    largest error, 0.9 %, is at γ = 7)."""
    assert 4.0 * math.sqrt(spectral_moment(0, Hs, Tp, gamma)) == pytest.approx(Hs, rel=0.01)


def test_moment_quadrature_against_scipy() -> None:
    for k in (0, 1, 2):
        ref = integrate.quad(lambda w, k=k: w ** k * jonswap(w, 3.0, 9.0, 3.3), 0.0, np.inf, limit=400,
                             points=None)[0]
        assert spectral_moment(k, 3.0, 9.0, 3.3) == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("gamma", [1.0, 2.0, 3.3, 5.0])
def test_tp_is_the_peak(gamma: float) -> None:
    Tp = 9.0
    wp = 2 * math.pi / Tp
    w = np.linspace(0.5 * wp, 2.0 * wp, 20001)
    assert w[np.argmax(jonswap_np(w, 4.0, Tp, gamma))] == pytest.approx(wp, abs=w[1] - w[0])


def test_gamma_one_is_pierson_moskowitz() -> None:
    """γ = 1: A_γ = 1 and the peak factor is 1; PM integrates in closed form,
    :math:`\\int_0^\\omega S_{PM} = \\frac{H_s^2}{16}e^{-\\frac54(\\omega_p/\\omega)^4}`, so m0 = Hs²/16."""
    for w in np.linspace(0.1, 3.0, 50):
        assert jonswap(w, 5.0, 11.0, 1.0) == pierson_moskowitz(w, 5.0, 11.0)
    assert spectral_moment(0, 5.0, 11.0, 1.0) == pytest.approx(25.0 / 16.0, rel=1e-8)
    wp = 2 * math.pi / 11.0
    part = integrate.quad(lambda w: pierson_moskowitz(w, 5.0, 11.0), 0.0, 1.3 * wp)[0]
    assert part == pytest.approx(25.0 / 16.0 * math.exp(-1.25 / 1.3 ** 4), rel=1e-8)


@pytest.mark.parametrize("gamma", [1.0, 2.0, 3.3, 5.0, 7.0])
def test_periods_match_dnv_fits(gamma: float) -> None:
    """DNV-RP-C205 §3.5.5: Tz/Tp = 0.6673 + 0.05037γ − 0.006230γ² + 0.0003341γ³ and
    T1/Tp = 0.7303 + 0.04936γ − 0.006556γ² + 0.0003610γ³ (fits; here within 0.3 %)."""
    m0, m1, m2 = spectral_moments(3.0, 10.0, gamma)
    g = gamma
    assert 2 * math.pi * math.sqrt(m0 / m2) / 10.0 == pytest.approx(
        0.6673 + 0.05037 * g - 0.006230 * g**2 + 0.0003341 * g**3, rel=3e-3)
    assert 2 * math.pi * m0 / m1 / 10.0 == pytest.approx(
        0.7303 + 0.04936 * g - 0.006556 * g**2 + 0.0003610 * g**3, rel=3e-3)


def test_numpy_form_matches() -> None:
    w = np.linspace(0.05, 4.0, 300)
    np.testing.assert_allclose(jonswap_np(w, 4.0, 8.0, 2.5), [jonswap(x, 4.0, 8.0, 2.5) for x in w], rtol=1e-12)


@pytest.mark.parametrize("n", [2.0, 4.0, 10.0])
def test_spreading_integrates_to_one(n: float) -> None:
    assert integrate.quad(lambda t: spreading_density(t, n), -math.pi / 2, math.pi / 2)[0] == pytest.approx(1.0)
    assert spreading_density(0.0, 2.0) == pytest.approx(2 / math.pi)  # cos² law


def test_bessel_functions_against_scipy() -> None:
    for x in np.linspace(1e-3, 25.0, 400):
        assert bessel_i1(x) == pytest.approx(special.i1(x), rel=1e-12)
        assert bessel_k1(x) == pytest.approx(special.k1(x), rel=1e-7)
    assert reflection_squared(0.0) == 0.0
    assert reflection_squared(1e-3) < 1e-5 and reflection_squared(5.0) > 0.999
    r = [reflection_squared(x) for x in np.linspace(0.01, 6, 100)]
    assert all(b > a for a, b in itertools.pairwise(r))


def _record_check(f: WaveField, Hs: float, Tp: float, gamma: float, T: float, dt: float) -> None:
    """Sample variance over a record of length T against m0. Tolerance: for a Gaussian sea the relative
    standard error of the sample variance is :math:`\\sqrt{2\\pi\\int S^2 d\\omega / T}/m_0` (Bendat &
    Piersol's variance-estimate error for a record much longer than the correlation time); 3 of them, plus
    the discretisation (Σ A²/2 against m0, checked to 0.5 %)."""
    m0 = spectral_moment(0, Hs, Tp, gamma)
    assert f.m0 == pytest.approx(m0, rel=5e-3)
    t = np.arange(0.0, T, dt)
    z = f.elevation_np(t)
    wp = 2 * math.pi / Tp
    s2 = integrate.quad(lambda w: jonswap(w, Hs, Tp, gamma) ** 2, 0.2 * wp, 10 * wp, limit=200)[0]
    rel = math.sqrt(2 * math.pi * s2 / T) / m0
    assert abs(z.var() / m0 - 1.0) < 3 * rel + 5e-3, (z.var() / m0, rel)
    assert abs(z.mean()) < 4 * math.sqrt(m0) * math.sqrt(rel)


def test_realisation_variance_equal_energy() -> None:
    """3 h record at 0.5 s, 200 equal-energy components: σ_rel ≈ 2.6 %."""
    _record_check(WaveField(4.0, 9.0, 3.3, 0.3, 0.0, 200, seed=5), 4.0, 9.0, 3.3, 3 * 3600.0, 0.5)


def test_realisation_variance_equal_dw() -> None:
    _record_check(WaveField(3.0, 8.0, 2.0, 0.0, 2.0, 300, seed=6, method="equal_dw",
                            omega_range=(0.5, 5.0)), 3.0, 8.0, 2.0, 3 * 3600.0, 0.5)


def test_elevation_np_and_fast_form_agree_and_are_seeded() -> None:
    a, b = WaveField(4.0, 8.0, 3.3, 1.0, 4.0, 80, seed=3), WaveField(4.0, 8.0, 3.3, 1.0, 4.0, 80, seed=3)
    c = WaveField(4.0, 8.0, 3.3, 1.0, 4.0, 80, seed=4)
    ts = np.linspace(0.0, 100.0, 37)
    za = [a.elevation(t, 10.0, -20.0) for t in ts]
    assert za == [b.elevation(t, 10.0, -20.0) for t in ts]
    assert za != [c.elevation(t, 10.0, -20.0) for t in ts]
    np.testing.assert_allclose(a.elevation_np(ts, 10.0, -20.0), za, rtol=1e-10, atol=1e-12)


def test_spread_directions_are_around_the_mean() -> None:
    f = WaveField(4.0, 8.0, 3.3, 0.7, 2.0, 2000, seed=1)
    d = np.array(f.beta) - 0.7
    assert np.abs(d).max() <= math.pi / 2
    # cos² law: E[θ] = 0, E[θ²] = π²/12 − 1/2
    assert d.mean() == pytest.approx(0.0, abs=4 * d.std() / math.sqrt(2000))
    assert (d**2).mean() == pytest.approx(math.pi**2 / 12 - 0.5, rel=0.08)
    assert WaveField(4.0, 8.0, 3.3, 0.7, 0.0, 10, seed=1).beta == (0.7,) * 10


# ------------------------------------------------------------------------------ drift and motion
DC = DriftCoefficients(PAPER_HULL)


def test_newman_form_equals_the_double_sum() -> None:
    loads = WaveLoads(WaveField(4.0, 8.0, 3.3, 2.0, 2.0, 60, seed=9))
    for t in (0.0, 13.0, 400.0):
        np.testing.assert_allclose(loads.drift(t, 5.0, 3.0, 0.4), loads.drift_np(t, 5.0, 3.0, 0.4),
                                   rtol=1e-9, atol=1e-6)


# the tick kernels against their loops: reordering an n-term sum moves it by at most ~n ε Σ|terms| (and
# numpy's cosine may differ from libm's by an ulp), so the bound is relative to the sum of the terms'
# magnitudes: 1e-12 of it (n ≤ 200 here: n ε ≈ 4e-14). The phases themselves are the loops' to the bit.
KERNEL_REL = 1e-12
POINTS = [(0.0, 0.0, 0.0, 0.0), (13.7, 5.0, 3.0, 0.4), (400.0, -120.0, 60.0, 2.9), (899.9, 2250.0, 45.0, -0.05),
          (3600.0, 9000.0, -300.0, -2.0)]


@pytest.mark.parametrize(("n", "spreading"), [(50, 2.0), (1, 0.0), (200, 4.0)])
def test_tick_kernels_equal_the_loops(n: int, spreading: float) -> None:
    """``eta_wf``/``drift`` (numpy) against ``eta_wf_ref``/``drift_ref`` (the per-component loops), to
    ``KERNEL_REL`` of Σ|terms| per DOF, over times up to an hour and positions kilometres away."""
    loads = WaveLoads(WaveField(2.5, 8.0, 3.3, 0.35, spreading, n, seed=7), drift=DC)
    worst = 0.0
    for t, x, y, psi in POINTS:
        e, e_ref = loads.eta_wf(t, x, y, psi), loads.eta_wf_ref(t, x, y, psi)
        f, f_ref = loads.drift(t, x, y, psi), loads.drift_ref(t, x, y, psi)
        r = np.array(loads._rao)
        d = np.array(loads._drift)
        a = np.abs(np.array(loads.field.amp)).sum()
        scale_e = (np.abs(r[:, :2]).sum(), np.abs(r[:, :2]).sum(), np.abs(r[:, 2]).sum())
        scale_f = tuple(a * np.abs(d[:, j]).sum() for j in range(3))
        for j in range(3):
            assert abs(e[j] - e_ref[j]) <= KERNEL_REL * scale_e[j], (t, j, e[j], e_ref[j])
            assert abs(f[j] - f_ref[j]) <= KERNEL_REL * scale_f[j], (t, j, f[j], f_ref[j])
            worst = max(worst, abs(e[j] - e_ref[j]) / scale_e[j], abs(f[j] - f_ref[j]) / scale_f[j])
    assert worst < KERNEL_REL
    print(f"n={n}: worst |kernel − loop| / Σ|terms| = {worst:.1e}")


def test_phases_are_the_loops_and_the_memo_gives_the_same_bits() -> None:
    """θ_i from the array form equal ``WaveField.phases`` to the bit; a shared :class:`Phases` (hit) and a
    fresh one (miss) give the same loads to the bit, and a foreign field is refused."""
    f = WaveField(2.5, 8.0, 3.3, 0.35, 2.0, 50, seed=7)
    ph = Phases(f)
    for t, x, y, _ in POINTS:
        th = ph._w * t - ph._kx * x - ph._ky * y + ph._ph
        assert th.tolist() == f.phases(t, x, y)
    shared_a, shared_b = WaveLoads(f, drift=DC, phases=ph), WaveLoads(f, drift=DC, phases=ph)
    for t, x, y, psi in POINTS:
        e = shared_a.eta_wf(t, x, y, psi)       # a miss, remembered
        d = shared_b.drift(t, x, y, psi)        # a hit
        fresh = WaveLoads(f, drift=DC)
        assert e == fresh.eta_wf(t, x, y, psi) and d == fresh.drift(t, x, y, psi)
    assert len(ph._recent) == ph.keep
    with pytest.raises(ValueError, match="another wave field"):
        WaveLoads(WaveField(2.5, 8.0, 3.3, 0.35, 2.0, 50, seed=8), phases=ph)


@pytest.mark.slow
def test_mean_drift_matches_the_spectral_integral() -> None:
    """Long-crested beam sea: Σ A_i² D_i with 400 equal-energy components against 2∫S D dω (within 3 %),
    and the time average of F(t) over 6 h against Σ A_i² D_i (within 5 %: the slowly varying part has
    periods of minutes)."""
    Hs, Tp, g, beta = 4.0, 8.0, 3.3, math.pi / 2
    ref = DC.mean_drift_spectral(Hs, Tp, g, beta)
    loads = WaveLoads(WaveField(Hs, Tp, g, beta, 0.0, 400, seed=2), drift=DC)
    m = loads.mean_drift(0.0)
    assert m[1] == pytest.approx(ref[1], rel=0.03)
    assert m[2] == pytest.approx(ref[2], rel=0.03)
    small = WaveLoads(WaveField(Hs, Tp, g, beta, 0.0, 100, seed=2), drift=DC)
    ts = np.arange(0.0, 6 * 3600.0, 1.0)
    ys = np.array([small.drift(t, 0.0, 0.0, 0.0)[1] for t in ts])
    assert ys.mean() == pytest.approx(small.mean_drift(0.0)[1], rel=0.05)
    assert ys.std() > 0.3 * ys.mean()  # slowly varying, not constant


def test_drift_is_zero_in_calm_water() -> None:
    loads = WaveLoads(WaveField(0.0, 8.0, 3.3, 0.0, 2.0, 50, seed=1), drift=DC)
    assert loads.drift(12.0, 0.0, 0.0, 0.3) == (0.0, 0.0, 0.0)
    assert loads.eta_wf(12.0, 0.0, 0.0, 0.3) == (0.0, 0.0, 0.0)
    assert DC.mean_drift_spectral(0.0, 8.0, 3.3, 1.0) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("direction", [0.0, 0.8, 1.6, 2.5, math.pi, -2.0, -0.7])
@pytest.mark.parametrize("psi", [0.0, 1.0, -2.2])
def test_mean_drift_pushes_along_the_wave_direction(direction: float, psi: float) -> None:
    loads = WaveLoads(WaveField(4.0, 8.0, 3.3, direction, 2.0, 100, seed=3), drift=DC)
    X, Y, _ = loads.mean_drift(psi)
    north, east = math.cos(psi) * X - math.sin(psi) * Y, math.sin(psi) * X + math.cos(psi) * Y
    assert north * math.cos(direction) + east * math.sin(direction) > 0.0


def test_drift_coefficient_symmetry_and_short_wave_limit() -> None:
    """Port/starboard symmetry of the hull: D_y(−β) = −D_y(β), D_N(−β) = −D_N(β), D_x(−β) = D_x(β); beam
    sea short waves: D_y → ½ρg × (illuminated side length) ≥ ½ρg L_midbody."""
    for b in np.linspace(0.1, 3.0, 12):
        p, m = DC(1.5, b), DC(1.5, -b)
        assert p[0] == pytest.approx(m[0], rel=1e-9, abs=1e-6)
        assert p[1] == pytest.approx(-m[1], rel=1e-9, abs=1e-6)
        assert p[2] == pytest.approx(-m[2], rel=1e-9, abs=1e-3)
    q = 0.5 * 1025 * 9.81
    dy = DC(5.0, math.pi / 2)[1]
    assert q * PAPER_HULL.L * 0.45 < dy < q * PAPER_HULL.L


def test_wave_frequency_motion_long_wave_limit() -> None:
    """Long waves (Tp = 40 s, kL ≈ 0.2): the hull follows the water, surge amplitude → A in a head sea
    and sway in a beam sea; the other DOF stay ≈ 0; and short waves average out."""
    for beta, dof in ((math.pi, 0), (math.pi / 2, 1)):
        f = WaveField(2.0, 40.0, 1.0, beta, 0.0, 1, seed=1, jitter=False)
        loads = WaveLoads(f)
        A = f.amp[0]
        ts = np.linspace(0.0, 2 * math.pi / f.omega[0], 400)
        e = np.array([loads.eta_wf(t, 0.0, 0.0, 0.0) for t in ts])
        assert np.abs(e[:, dof]).max() == pytest.approx(A, rel=0.05)
        assert np.abs(e[:, 1 - dof]).max() < 1e-9 * A
    short = WaveLoads(WaveField(2.0, 4.0, 1.0, math.pi, 0.0, 1, seed=1, jitter=False))
    e = [short.eta_wf(t, 0.0, 0.0, 0.0)[0] for t in np.linspace(0, 4, 50)]
    assert max(abs(x) for x in e) < 0.05 * 2.0


def test_wave_frequency_motion_rotates_with_heading_and_is_seeded() -> None:
    f = WaveField(3.0, 9.0, 3.3, 0.5, 2.0, 60, seed=8)
    a, b = WaveLoads(f), WaveLoads(f)
    assert a.eta_wf(5.0, 1.0, 2.0, 0.3) == b.eta_wf(5.0, 1.0, 2.0, 0.3)
    # the whole sea and ship turned together by π/2 give the same body response, rotated
    g = WaveField(3.0, 9.0, 3.3, 0.5 + math.pi / 2, 2.0, 60, seed=8)
    e0 = a.eta_wf(5.0, 0.0, 0.0, 0.3)
    e1 = WaveLoads(g).eta_wf(5.0, 0.0, 0.0, 0.3 + math.pi / 2)
    assert e1[0] == pytest.approx(-e0[1], abs=1e-9) and e1[1] == pytest.approx(e0[0], abs=1e-9)
    assert e1[2] == pytest.approx(e0[2], abs=1e-12)
