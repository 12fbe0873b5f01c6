"""The twin's structural variants (docs/twin-variants.md): a plant that is not the model.

Each variant changes the twin's response in the physically expected direction (stiction holds a
piston that Coulomb friction lets creep, latency delays every reading by exactly one tick, leakage
lowers the pressure a held current builds, backlash is a dead zone of its width, the current loop
rings at its natural frequency), a variant switched off is the plain twin bit for bit, the CAN twin
node honours them, and a variant that does not fit the file is one line.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.models import bench
from remsa_tune.models.control import DEG_PER_RAD
from remsa_tune.models.hil import bench_measurements, bench_step
from remsa_tune.models.symbols import ParamView, theta_symbol
from remsa_tune.resources import data_path
from remsa_tune.rig.sweep import SweepSpec, run_sweep

from conftest import assert_one_line_error, run_cli

S = twin.S


@pytest.fixture(scope="module")
def hot() -> P.Params:
    return P.load_params(data_path("truth_hot.toml"))


@pytest.fixture(scope="module")
def quiet(hot) -> P.Params:
    """The hot-oil truth with ideal sensors (no noise, no quantisation)."""
    return dataclasses.replace(hot, sensors=P.SensorParams().scaled(0.0))


def with_twin(truth: P.Params, **twin_keys) -> P.Params:
    """``truth`` with [twin] keys set through the validated override path."""
    return P.apply_overrides(truth, {f"twin.{k}": v for k, v in twin_keys.items()}, "test")


def run_plant(truth: P.Params, i_cmd, c_em: float = 0.0, noise=None):
    """Open-loop run of the twin's plant step for ``truth`` (its variants) with the command
    ``i_cmd`` per tick: (sensors[n, PLANT_SENSORS], states[n, nx] at the start of each tick)."""
    eff = twin.effective_params(truth)
    f = twin.plant_step(twin.variants(eff))
    x, u = ca.SX.sym("x", f.size1_in(0)), ca.SX.sym("u", f.size1_in(1))
    th, tv = ca.SX.sym("th", f.size1_in(3)), ca.SX.sym("tv", f.size1_in(4))
    xn, sens = f(x, u, c_em, th, tv)
    probe = ca.Function("probe", [x, u, th, tv], [xn, ca.vertcat(sens, x)])
    n = len(i_cmd)
    noise = np.zeros((n, 4)) if noise is None else noise
    U = np.column_stack([i_cmd, noise]).T
    const = lambda v: np.repeat(np.asarray(v, dtype=float).reshape(-1, 1), n, axis=1)  # noqa: E731
    _, Y = probe.mapaccum(n)(np.zeros(f.size1_in(0)), U, const(eff.vector()), const(twin.twin_vector(eff)))
    Y = np.array(Y).T
    return Y[:, : len(twin.PLANT_SENSORS)], Y[:, len(twin.PLANT_SENSORS) :]


def piston_current_for_force(eff: P.Params, force_N: float) -> float:
    """The held current whose static pressure pushes the blocked piston with ``force_N``: at rest
    eq (1) gives D_p p_h = K_in i and the piston feels A_p p_h."""
    b = eff.bench
    return force_N / b.A_p * b.D_p / b.K_in


# ------------------------------------------------------------------------------- off = plain twin


def test_plain_twin_is_the_model_bench_step_and_sensors_bit_for_bit(hot):
    """No variant: x_next is the model's bench_step (RK4, 4 substeps) and the readings are the model's
    measurements with the noise and quantisation of [sensors], bit for bit on random states."""
    eff = twin.effective_params(hot)
    assert twin.variants(eff) == ()
    f = twin.plant_step()
    assert f.size1_in(0) == bench.NX
    theta = theta_symbol()
    p = ParamView(theta)
    xb, u, c = ca.SX.sym("x", bench.NX), ca.SX.sym("u", 5), ca.SX.sym("c")
    tv = ca.SX.sym("tv", len(twin.TWIN_VECTOR))
    th_l, F_p = bench_measurements(xb, c, p)

    def q(v, lsb):
        return ca.if_else(lsb > 0, ca.fmax(lsb, 1e-300) * ca.floor(v / ca.fmax(lsb, 1e-300) + 0.5), v)

    ref = ca.Function(
        "ref",
        [xb, u, c, theta, tv],
        [
            bench_step(xb, bench.saturate_current(u[0], p), c, p, n_sub=4),
            ca.vertcat(
                q(th_l + tv[0] * u[1], tv[1]),
                q(F_p + tv[2] * u[2], tv[3]),
                q(tv[6] + xb[2] / 2 + tv[4] * u[3], tv[5]),
                q(tv[6] - xb[2] / 2 + tv[4] * u[4], tv[5]),
                bench.saturate_current(u[0], p),
                th_l,
            ),
        ],
    )
    rng = np.random.default_rng(1)
    th_v, tv_v = eff.vector(), twin.twin_vector(eff)
    for _ in range(50):
        x0 = rng.standard_normal(bench.NX) * [1e-3, 5.0, 1e6, 0.05, 20.0]
        u0 = np.concatenate([[rng.uniform(-90, 90)], rng.standard_normal(4)])
        c0 = rng.uniform(0, 1500)
        a, b = f(x0, u0, c0, th_v, tv_v), ref(x0, u0, c0, th_v, tv_v)
        assert np.array_equal(np.array(a[0]), np.array(b[0])) and np.array_equal(np.array(a[1]), np.array(b[1]))


def test_variant_keys_at_zero_are_the_plain_twin_bit_for_bit(hot):
    """Every variant key written out at its off value (0): no variant, and the sweep recording is the
    plain truth's, sample for sample."""
    off = with_twin(hot, breakaway_force_N=0, sensor_latency_ticks=0, current_loop_hz=0, backlash_deg=0, leakage_L_min_bar=0)
    assert twin.variants(off) == ()
    a = twin.record_sweep(hot, seed=3, duration_s=1.0, c_em=500.0)
    b = twin.record_sweep(off, seed=3, duration_s=1.0, c_em=500.0)
    assert a.equals(b)


@pytest.mark.parametrize("variant", ["latency", "backlash"])
def test_a_sensor_variant_leaves_the_plant_bit_for_bit(hot, variant):
    """Latency and backlash are in the sensor path only: the bench's trajectory under the same command
    is the plain twin's, bit for bit (the switch of one variant touches nothing else)."""
    keys = {"latency": {"sensor_latency_ticks": 1}, "backlash": {"backlash_deg": 0.005}}[variant]
    i = 2.0 * np.sin(2 * np.pi * 5 * np.arange(2000) * 2.5e-4)
    _, x_plain = run_plant(hot, i, c_em=750.0)
    _, x_var = run_plant(with_twin(hot, **keys), i, c_em=750.0)
    assert np.array_equal(x_var[:, : bench.NX], x_plain)


# --------------------------------------------------------------------------------------- each one


def test_stiction_holds_the_piston_that_coulomb_friction_lets_move(quiet):
    """50 N on the piston (a held current, ramped in over 0.5 s): above the Coulomb level (40 N) and
    below the breakaway (60 N). The model's smoothed Coulomb friction lets the piston move; with
    stiction it stays at rest. At 70 N, above the breakaway, it moves."""
    stick = with_twin(quiet, breakaway_force_N=60.0, stribeck_velocity_m_s=0.003)
    assert twin.variants(stick) == ("stribeck",)
    eff = twin.effective_params(quiet)
    n = 4000  # 1 s
    ramp = np.minimum(np.arange(n) / 2000, 1.0)

    def stroke(truth, force_N):
        sens, x = run_plant(truth, piston_current_for_force(eff, force_N) * ramp)
        return np.max(np.abs(x[:, bench.IX["x_p_m"]])), sens

    moved_coulomb, _ = stroke(quiet, 50.0)
    held, sens = stroke(stick, 50.0)
    broke_away, _ = stroke(stick, 70.0)
    assert moved_coulomb > 1e-4  # > 0.1 mm
    assert held < 1e-9  # < 1 nm: at rest
    assert broke_away > 1e-4
    # the blocked piston carries the pressure: p_a - p_b = p_h = 50 N / A_p at the end of the hold
    p_h = sens[-1, S.p_a_Pa] - sens[-1, S.p_b_Pa]
    assert p_h * eff.bench.A_p == pytest.approx(50.0, rel=0.05)


def test_stribeck_friction_falls_from_breakaway_to_coulomb_with_speed(quiet):
    """Sliding, the friction is the breakaway force at the start and falls to the Coulomb level F_c
    well above the Stribeck velocity (evaluated on eq (3)'s own forces of a sliding state)."""
    truth = with_twin(quiet, breakaway_force_N=60.0, stribeck_velocity_m_s=0.003)
    eff = twin.effective_params(truth)
    theta = theta_symbol()
    xm, c = ca.SX.sym("x", bench.NX_MECH), ca.SX.sym("c")
    tv = ca.SX.sym("tv", len(twin.TWIN_VECTOR))
    fric = ca.Function("fr", [xm, c, theta, tv], [twin.stribeck_friction(xm, c, ParamView(theta), tv)])

    def friction_at(v):
        return float(fric([0, 0, 0, v], 0.0, eff.vector(), twin.twin_vector(eff)))

    assert friction_at(0.01) == pytest.approx(40.0 + 20.0 * np.exp(-((0.01 / 0.003) ** 2)), rel=1e-9)
    assert friction_at(0.05) == pytest.approx(40.0, rel=1e-6)
    assert friction_at(-0.05) == pytest.approx(-40.0, rel=1e-6)
    assert friction_at(0.05) < friction_at(0.003) < friction_at(0.001) <= 60.0


def test_latency_delays_every_reading_by_exactly_one_tick(hot):
    """With one tick of latency the readings at tick k are the plain twin's at k-1 (with its noise),
    bit for bit; the first one is the rest reading; the true angle is not delayed."""
    n = 2000
    i = 3.0 * np.sin(2 * np.pi * 7 * np.arange(n) * 2.5e-4)
    noise = np.random.default_rng(5).standard_normal((n, 4))
    plain, _ = run_plant(hot, i, c_em=500.0, noise=noise)
    late, _ = run_plant(with_twin(hot, sensor_latency_ticks=1), i, c_em=500.0, noise=noise)
    for s in (S.theta_m_rad, S.force_N, S.p_a_Pa, S.p_b_Pa):
        assert np.array_equal(late[1:, s], plain[:-1, s])
        assert not np.array_equal(late[:, s], plain[:, s])
    p0 = hot.twin.precharge_bar * 1e5
    assert list(late[0, [S.theta_m_rad, S.force_N, S.p_a_Pa, S.p_b_Pa]]) == [0.0, 0.0, p0, p0]
    assert np.array_equal(late[:, S.theta_l_rad], plain[:, S.theta_l_rad])


def test_backlash_is_a_dead_zone_of_its_width(quiet):
    """The lever swept up and down (0.0001 deg a tick): the angle sensor lags by half the play on
    each branch, the branches are 0.005 deg apart, and at each reversal the reading stays still until
    the lever has moved back 0.005 deg."""
    g_deg = 0.005
    truth = with_twin(quiet, backlash_deg=g_deg)
    eff = twin.effective_params(truth)
    f = twin.plant_step(twin.variants(eff))
    th_v, tv_v = eff.vector(), twin.twin_vector(eff)
    step = 1e-4
    up = np.arange(0, 0.02, step)
    lever_deg = np.concatenate([up, 0.02 - np.arange(0, 0.04, step), -0.02 + np.arange(0, 0.04 + step / 2, step)])
    x = np.zeros(f.size1_in(0))
    meas = []
    for a in lever_deg:
        x[: bench.NX] = [a / DEG_PER_RAD * eff.remsa.l_r, 0, 0, 0, 0]  # the lever where the sweep puts it, at rest
        xn, sens = f(x, [0, 0, 0, 0, 0], 0.0, th_v, tv_v)
        x = np.array(xn).ravel()
        meas.append(float(sens[S.theta_m_rad]) * DEG_PER_RAD)
    meas = np.array(meas)
    err = meas - lever_deg
    rising = slice(len(up) - 20, len(up))  # engaged on the way up
    falling = slice(len(up) + 300, len(up) + 380)
    assert np.allclose(err[rising], -g_deg / 2, atol=1e-9)
    assert np.allclose(err[falling], g_deg / 2, atol=1e-9)
    # the reversal at the top: the reading holds while the lever comes back less than the play
    top = len(up)
    still = np.flatnonzero(np.abs(meas[top : top + 400] - meas[top]) < 1e-12)  # the way down
    assert np.array_equal(still, np.arange(still.size))  # still from the top on, then moving
    moved_back = 0.02 - lever_deg[top + still.size - 1]  # the lever's way back while the reading held
    assert moved_back == pytest.approx(g_deg, abs=step * 1.01)
    # no play: the reading is the lever
    f0 = twin.plant_step()
    s0 = f0([0.01 / DEG_PER_RAD * eff.remsa.l_r, 0, 0, 0, 0], [0] * 5, 0.0, th_v, tv_v)[1]
    assert float(s0[S.theta_m_rad]) * DEG_PER_RAD == pytest.approx(0.01, rel=1e-12)


def test_leakage_lowers_the_static_pressure_of_a_held_current(quiet):
    """A held current of 0.2 A drives the free piston at a steady speed. Eq (1)-(3) in steady state
    with a leakage flow C_l p_h across the pump give

        p_h = K_in i / (D_p (1 + c_h C_l) + c_theta (A_p^2 (1 + c_h C_l) / c_tot + C_l) / D_p),

    c_tot = c_p + c_eq + c_em: the leakage lowers the pressure (C_l = 0: the plain twin). The
    truth's leakage is the model's own term of eq (2): [twin] leakage_L_min_bar in L/(min*bar) is
    added to [bench] C_l, no structural variant."""
    base = P.apply_overrides(quiet, {"F_c": 0.0}, "test")
    leak = with_twin(base, leakage_L_min_bar=0.01)
    assert twin.variants(leak) == ()
    assert twin.effective_params(leak).bench.C_l == pytest.approx(0.01 * twin.L_MIN_BAR, rel=1e-12)
    assert twin.effective_params(leak).twin.leakage_L_min_bar == 0.0  # counted once
    eff = twin.effective_params(base)
    b = eff.bench
    c_tot = b.c_p + eff.remsa.c_eq
    i = 0.2
    n = 16000  # 4 s

    def steady(C_l):
        ch = 1 + b.c_h * C_l
        return b.K_in * i / (b.D_p * ch + b.c_theta * (b.A_p**2 * ch / c_tot + C_l) / b.D_p)

    def p_h(truth):
        sens, _ = run_plant(truth, np.full(n, i))
        return sens[-1, S.p_a_Pa] - sens[-1, S.p_b_Pa]

    C_l = 0.01 * twin.L_MIN_BAR
    assert p_h(base) == pytest.approx(steady(0.0), rel=2e-3)
    assert p_h(leak) == pytest.approx(steady(C_l), rel=2e-3)
    assert p_h(leak) < 0.95 * p_h(base)


def test_the_truths_leakage_is_the_models_term(quiet):
    """One definition: a truth that states its leakage in [twin] (L/(min*bar)) records the same sweep,
    sample for sample, as one that states it in the model's own [bench] C_l (m^3/(s*Pa)); and the
    model with C_l holds a lower pressure than without, at the same held motion (eq 2)."""
    by_twin = with_twin(quiet, leakage_L_min_bar=0.004)
    by_model = P.apply_overrides(quiet, {"C_l": 0.004 * twin.L_MIN_BAR}, "test")
    a = twin.record_sweep(by_twin, seed=5, duration_s=0.5, c_em=1500.0)
    b = twin.record_sweep(by_model, seed=5, duration_s=0.5, c_em=1500.0)
    assert a.equals(b)
    plain = twin.record_sweep(quiet, seed=5, duration_s=0.5, c_em=1500.0)
    assert not np.array_equal(a["theta_deg"].to_numpy(), plain["theta_deg"].to_numpy())


def _fit_second_order(y, Ts):
    """Natural frequency [rad/s] and damping of the sampled homogeneous response y (the error of a
    step response): the exact recurrence y[k+1] = a1 y[k] + a2 y[k-1], poles z = exp(s Ts)."""
    A = np.column_stack([y[1:-1], y[:-2]])
    a1, a2 = np.linalg.lstsq(A, y[2:], rcond=None)[0]
    z = np.roots([1, -a1, -a2])
    s = np.log(z.astype(complex)) / Ts
    return float(np.abs(s[0])), float(-s[0].real / np.abs(s[0]))


@pytest.mark.parametrize(("hz", "zeta"), [(100.0, 0.3), (1114.0, 0.7)])
def test_second_order_current_loop_rings_at_its_natural_frequency(hot, hz, zeta):
    """A 1 A step of the command: the drive's applied current (state i_m) is the step response of a
    second-order loop with the set natural frequency and damping (fitted from the samples), and its
    first peak overshoots by exp(-pi zeta / sqrt(1 - zeta^2))."""
    truth = with_twin(hot, current_loop_hz=hz, current_loop_damping=zeta)
    assert twin.variants(truth) == ("current_loop",)
    n = 400
    _, x = run_plant(truth, np.ones(n))
    i_m = x[:, bench.IX["i_m_A"]]
    wn, z = _fit_second_order(i_m[: min(n, int(40 / hz / 2.5e-4))] - 1.0, 2.5e-4)
    assert wn == pytest.approx(2 * np.pi * hz, rel=1e-3)
    assert z == pytest.approx(zeta, rel=1e-3)
    if hz == 100.0:  # 40 samples a period: the sampled peak is the continuous one to 1e-3
        assert i_m.max() - 1 == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=5e-3)


# -------------------------------------------------------------------------- the shipped variant truth


def test_variant_truth_switches_on_every_variant_and_records(tmp_path):
    """data/truth_variant.toml: hot oil, 40 N friction, realistic sensors, every variant; its
    second-order loop has the 0.2 ms low-frequency lag of its tau_drive (2 zeta / w_n)."""
    truth = P.load_params(data_path("truth_variant.toml"))
    assert twin.variants(truth) == twin.VARIANTS
    tw = truth.twin
    assert tw.oil_temp_C == 60.0 and truth.bench.F_c == 40.0 and tw.backlash_deg == 0.005
    assert 2 * tw.current_loop_damping / (2 * np.pi * tw.current_loop_hz) == pytest.approx(truth.bench.tau_drive, rel=1e-3)
    assert truth.sensors == P.SensorParams()
    df = twin.record_sweep(truth, seed=1, duration_s=1.0)
    assert np.isfinite(df.to_numpy()).all()


def test_can_twin_node_honours_the_variants_bit_for_bit(tmp_path):
    """A lockstep sweep over the virtual bus on the variant truth (the TwinNode) records exactly what
    the offline sweep (twin.sweep_step with the same variants) does."""
    truth = P.load_params(data_path("truth_variant.toml"))
    spec = SweepSpec(duration_s=1.0, c_em_N_s_m=500.0)
    res = run_sweep(P.nominal(), spec, out_path=tmp_path / "can.csv", twin_truth=truth, seed=2)
    assert res.reason == "completed", res.summary["detail"]
    off = twin.record_sweep(truth, seed=2, duration_s=1.0, c_em=500.0)
    plain = twin.record_sweep(P.load_params(data_path("truth_hot.toml")), seed=2, duration_s=1.0, c_em=500.0)
    for c in off.columns:
        assert np.array_equal(res.frame[c].to_numpy(), off[c].to_numpy()), c
    assert not np.array_equal(off["theta_deg"].to_numpy(), plain["theta_deg"].to_numpy())
    header = [ln for ln in Path(res.files["sweep"]).read_text().splitlines() if ln.startswith("#")]
    assert any("structural variants: stribeck, latency, current_loop, backlash)" in ln for ln in header)


# ------------------------------------------------------------------------------------ bad variants

BAD = [
    ("breakaway_force_N = 30.0", "twin.breakaway_force_N = 30 is below bench.F_c = 40"),
    ("sensor_latency_ticks = 0.5", "twin.sensor_latency_ticks = 0.5"),
    ("sensor_latency_ticks = 2.0", "twin.sensor_latency_ticks = 2"),
    ("current_loop_hz = 20000.0", "twin.current_loop_hz = 20000"),
    ("backlash_deg = -0.005", "twin.backlash_deg"),
    ("leakage_L_min_bar = 1e9", "twin.leakage_L_min_bar"),
    ("stribeck_velocity_m_s = 0.0", "twin.stribeck_velocity_m_s"),
]


@pytest.mark.parametrize(("line", "needle"), BAD, ids=[b[0].split()[0] + "=" + b[0].split()[-1] for b in BAD])
def test_a_bad_variant_is_one_line(tmp_path, capsys, line, needle):
    text = data_path("truth_hot.toml").read_text().replace("precharge_bar = 18.0", "precharge_bar = 18.0\n" + line)
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    code, _, err = run_cli(capsys, "sweep", "--truth", str(bad), "--out", str(tmp_path / "s.csv"), "--duration", "1")
    assert_one_line_error(code, err, needle, "bad.toml")
    assert not (tmp_path / "s.csv").exists()
