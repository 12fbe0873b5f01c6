"""ISO 8608 road model (eq 14): PSD levels per class, conventions, seeds, bad input."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy import signal

from remsa_tune.errors import UserError
from remsa_tune.models import road
from remsa_tune.models.hil import vehicle_step
from remsa_tune.sim.simulate import Scenario, simulate

from conftest import rms

SPEED_KMH = 70.0
V = SPEED_KMH / 3.6
N0 = 0.1


@pytest.fixture(scope="module")
def road_step(pv):
    """The project's discretisation of the road state: RK4 over Ts inside vehicle_step (F_p = 0)."""
    xv = ca.SX.sym("xv", 5)
    w, b, om = ca.SX.sym("w"), ca.SX.sym("b"), ca.SX.sym("om")
    nxt = vehicle_step(xv, 0, w, b, om, pv)
    return ca.Function("road_next", [xv, w, b, om], [nxt[4]])


def simulate_road(road_step, road_class, convention, seconds, seed, Ts):
    """z_road sequence of the discretised eq (14), driven by the project's seeded noise."""
    b, om, scale = road.road_coefficients(road_class, SPEED_KMH, convention, N0, 0.01, Ts)
    a = float(road_step([0, 0, 0, 0, 1.0], 0.0, b, om))  # z_{k+1} = a z_k + c w_k (linear, exact)
    c = float(road_step([0, 0, 0, 0, 0.0], 1.0, b, om))
    w = road.white_noise(int(round(seconds / Ts)), seed) * scale
    return signal.lfilter([0.0, c], [1.0, -a], w)


def spatial_psd_band_at_n0(z, Ts):
    """Mean of G(n) (n/n0)^2 over n0/2..2 n0, G(n) = S(f) v at f = n v (one-sided Welch)."""
    f, S = signal.welch(z, fs=1 / Ts, nperseg=2**15)
    n = f / V
    band = (n >= N0 / 2) & (n <= 2 * N0)
    return float(np.mean(S[band] * V * (n[band] / N0) ** 2)), int(band.sum())


@pytest.mark.parametrize("road_class", list("ABCDEFGH"))
def test_spatial_psd_matches_iso8608_at_n0(road_step, Ts, road_class):
    """A simulated iso8608 road of each class has G_d(n0) of ISO 8608 within 10 %."""
    seed = 100 + "ABCDEFGH".index(road_class)
    z = simulate_road(road_step, road_class, "iso8608", 800.0, seed, Ts)
    G, nbins = spatial_psd_band_at_n0(z, Ts)
    assert nbins >= 20
    assert G == pytest.approx(road.ISO8608_GD_N0[road_class], rel=0.10)


def test_psd_level_is_four_times_per_class_and_class_b_is_the_papers():
    """G_d(n0) is 16e-6 m^3 for A and x4 per class; class B gives G_r = 6.4e-7, omega_0 = 1.22 rad/s."""
    expected = dict(zip("ABCDEFGH", [16, 64, 256, 1024, 4096, 16384, 65536, 262144]))
    for c, g in expected.items():
        assert road.ISO8608_GD_N0[c] == pytest.approx(g * 1e-6, rel=1e-15)
        assert road.roughness_coefficient(c, N0) == pytest.approx(g * 1e-6 * N0**2, rel=1e-15)
    assert road.roughness_coefficient("B", N0) == pytest.approx(6.4e-7, rel=1e-15)
    _, om, _ = road.road_coefficients("B", SPEED_KMH, "iso8608", N0, 0.01, 2.5e-4)
    assert om == pytest.approx(1.22, abs=0.005)


def test_iso_reference_psd_has_waviness_2():
    """iso_spatial_psd equals G_d(n0) at n0 and falls as n^-2."""
    assert road.iso_spatial_psd(N0, "c", N0) == pytest.approx(256e-6)
    assert road.iso_spatial_psd(0.4, "C", N0) == pytest.approx(256e-6 / 16)


def test_class_b_at_70_kmh_has_about_10_mm_rms(road_step, Ts):
    """Correctly scaled ISO-B at 70 km/h: RMS road displacement ~10 mm (sqrt(b^2/(4 omega_0)))."""
    b, om, _ = road.road_coefficients("B", SPEED_KMH, "iso8608", N0, 0.01, Ts)
    assert math.sqrt(b**2 / (4 * om)) == pytest.approx(0.010, rel=0.01)
    z = simulate_road(road_step, "B", "iso8608", 2000.0, 5, Ts)
    assert rms(z) == pytest.approx(0.010, rel=0.10)


def test_hil_simulation_road_is_the_discretised_eq_14(nominal, road_step, Ts):
    """simulate()'s z_road_m is exactly the road recursion with the same seed (no hidden scaling)."""
    r = simulate(nominal, Scenario(road_class="C", road_convention="iso8608", duration_s=1.0, seed=9))
    z = simulate_road(road_step, "C", "iso8608", 1.0, 9, Ts)
    # output k is the state at the start of step k: z_road at step k was driven by w_0 .. w_{k-1}
    np.testing.assert_allclose(r.signals["z_road_m"], z, rtol=0, atol=1e-10 * np.max(np.abs(z)))


def test_paper_convention_amplitude_ratio(nominal, Ts):
    """paper/iso8608 amplitude = sqrt(v) sqrt(2 Ts) (~0.0986), by formula and by RMS of two runs."""
    ratio = road.amplitude_ratio_paper_to_iso(SPEED_KMH, Ts)
    assert ratio == pytest.approx(math.sqrt(V) * math.sqrt(2 * Ts), rel=1e-15)
    assert ratio == pytest.approx(0.0986, abs=5e-4)
    runs = {c: simulate(nominal, Scenario(road_convention=c, duration_s=2.0, seed=4)) for c in road.CONVENTIONS}
    measured = rms(runs["paper"].signals["z_road_m"]) / rms(runs["iso8608"].signals["z_road_m"])
    assert measured == pytest.approx(ratio, rel=1e-9)


def test_same_seed_same_road_different_seed_different_road(nominal):
    """Road noise is reproducible by seed and changes with it."""
    runs = [simulate(nominal, Scenario(road_convention="paper", duration_s=1.0, seed=s)).signals["z_road_m"] for s in (1, 1, 2)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.max(np.abs(runs[0] - runs[2])) > 0.1 * np.max(np.abs(runs[0]))
    np.testing.assert_array_equal(road.white_noise(100, 3), road.white_noise(100, 3))


def test_road_class_is_case_insensitive():
    """'b' and ' B ' are class B."""
    ref = road.roughness_coefficient("B", N0)
    assert road.roughness_coefficient("b", N0) == road.roughness_coefficient(" B ", N0) == ref


@pytest.mark.parametrize("cls", ["Z", "", "AB", "I"])
def test_unknown_road_class_is_a_user_error(cls):
    """Classes outside A..H are refused, naming the option (Scenario: the field, which the CLI maps)."""
    with pytest.raises(UserError, match="road_class"):
        road.roughness_coefficient(cls, N0)
    with pytest.raises(UserError, match="road_class") as exc:
        Scenario(road_class=cls).validate()
    assert exc.value.fields == ("road_class",)


def test_unknown_convention_is_a_user_error():
    """A road convention other than iso8608/paper is refused by the road model and by Scenario."""
    with pytest.raises(UserError, match="road_convention.*iso8608, paper"):
        road.road_coefficients("B", SPEED_KMH, "matlab", N0, 0.01, 2.5e-4)
    with pytest.raises(UserError, match="road_convention"):
        Scenario(road_convention="matlab").validate()


@pytest.mark.parametrize("speed", [0.0, -5.0, float("nan"), float("inf")])
def test_non_positive_speed_is_a_user_error(speed):
    """Speeds that are not positive finite km/h are refused."""
    with pytest.raises(UserError, match="speed_kmh"):
        road.speed_m_s(speed)
