"""Deployable tuning: margins (python-control), noise current, friction feed-forward, the gate."""

from __future__ import annotations

import json
import math

import control as ct
import numpy as np
import pytest

from remsa_tune import gate, margins
from remsa_tune import params as P
from remsa_tune.cli import main
from remsa_tune.optimise.covariance import noise_current_gain
from remsa_tune.resources import data_path
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning, load_tuning
from remsa_tune.twin import effective_params

TS = 2.5e-4


def _integrator_loop(k: float):
    return ct.tf([k * TS], [1, -1], TS)


@pytest.mark.parametrize("k", [40.0, 400.0])
def test_delay_margin_of_a_discrete_integrator_loop_is_the_analytic_one(k):
    """L = k Ts/(z - 1): |L| = 1 at w_c = (2/Ts) asin(k Ts/2), phase margin pi/2 - w_c Ts/2."""
    wc = 2 / TS * math.asin(k * TS / 2)
    expected = (math.pi / 2 - wc * TS / 2) / wc
    dm, f_c = margins.delay_margin_s(margins.frequency_response(ct.ss(_integrator_loop(k))))
    assert dm == pytest.approx(expected, rel=2e-3)
    assert f_c == pytest.approx(wc / (2 * math.pi), rel=2e-3)


def test_the_delay_margin_is_the_delay_the_loop_tolerates():
    """Insert the delay margin (in whole samples) at the input: stable just below it, unstable above."""
    k = 400.0
    dm, _ = margins.delay_margin_s(margins.frequency_response(ct.ss(_integrator_loop(k))))
    n = int(dm / TS)
    for d, stable in ((n, True), (n + 2, False)):
        L = _integrator_loop(k) * ct.tf([1], [1] + [0] * d, TS)
        poles = ct.poles(ct.feedback(L, 1))
        assert bool(np.all(np.abs(poles) < 1)) is stable, (d, np.max(np.abs(poles)))


def test_paper_tuning_margins_match_the_bench_loop():
    """The nominal bench loop (paper PID + MF) has its ~18 deg phase margin near 4.5 Hz and is stable."""
    m = margins.margins_over_loads(P.nominal(), None, [0.0])[0]
    assert m.closed_loop_stable
    assert 3.5 < m.crossover_hz < 5.5
    assert 10 < m.phase_margin_deg < 25
    assert m.delay_margin_s == pytest.approx(math.radians(m.phase_margin_deg) / (2 * math.pi * m.crossover_hz), rel=0.02)


def test_predicted_noise_current_matches_the_time_domain():
    """Sensor noise adds (gain_deg sigma_deg)^2 + (gain_N sigma_N)^2 to the current's variance."""
    p = P.nominal()
    g_deg, g_N = noise_current_gain(p, p, "mf", 0.0)
    sd, sN = 0.01, 5.0
    quiet = simulate(p, Scenario(road_convention="paper", seed=3, sensor_noise_deg=0, sensor_noise_N=0, duration_s=10))
    noisy = simulate(p, Scenario(road_convention="paper", seed=3, sensor_noise_deg=sd, sensor_noise_N=sN, duration_s=10))
    added = noisy.metrics["rms_current_A"] ** 2 - quiet.metrics["rms_current_A"] ** 2
    assert added == pytest.approx((g_deg * sd) ** 2 + (g_N * sN) ** 2, rel=0.1)
    assert noisy.metrics["sensor_noise"] == {"angle_std_deg": sd, "force_std_N": sN}


def test_simulate_assumes_the_parameter_files_sensors_by_default():
    p = P.nominal()
    r = simulate(p, Scenario(road_convention="paper", duration_s=1))
    assert r.metrics["sensor_noise"]["angle_std_deg"] == pytest.approx(p.sensors.angle_std_deg)
    assert r.metrics["sensor_noise"]["force_std_N"] == pytest.approx(p.sensors.force_std_N)


def test_friction_feed_forward_recovers_tracking_on_the_twin():
    """Twin truth: hot oil, 40 N seal friction, 0.2 ms drive lag, sensor noise. The paper tuning
    whose model knows the friction (feed-forward on) tracks far better than the one that does not."""
    truth = effective_params(P.load_params(data_path("truth_hot.toml"))).replace(tau_drive=2e-4)
    sc = Scenario(road_convention="paper", seed=0, duration_s=10)
    with_ff = simulate(truth, sc, tuning=Tuning.from_params(truth)).metrics
    without = simulate(truth, sc, tuning=Tuning.from_params(truth.replace(F_c=0.0))).metrics
    assert with_ff["fit_ratio_pct"] > without["fit_ratio_pct"] + 5, (with_ff["fit_ratio_pct"], without["fit_ratio_pct"])
    assert with_ff["saturated_pct"] == 0


def _noisy_tuning(tmp_path):
    """The tuning the field run found deployable and was not: D ten times the paper's, N*Ts = 1.9."""
    t = Tuning.from_params(P.nominal(), "mf", scheduled=True)
    return t.with_values(pid={**t.pid, "D": 0.77, "N": 7600.0}).write(tmp_path / "noisy.json")


def test_gate_refuses_the_noisy_tuning(tmp_path, capsys):
    rep = gate.check(load_tuning(_noisy_tuning(tmp_path)), P.nominal(), [0.0])
    names = {c.name for c in rep.failures}
    assert "derivative filter N*Ts" in names
    assert "predicted RMS current with sensor noise [A]" in names or any("unstable" in n for n in names)
    with pytest.raises(gate.GateRefused, match="deployment refused: derivative filter N\\*Ts is 1.9"):
        gate.require(rep)


def test_codegen_refuses_the_noisy_tuning_and_override_gate_records_it(tmp_path, capsys):
    tf = _noisy_tuning(tmp_path)
    assert main(["codegen", str(tf), "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "deployment refused" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "b").exists()
    assert "--override-gate" in err[0]
    assert main(["codegen", str(tf), "--out", str(tmp_path / "b"), "--force"]) == 1  # --force only overwrites
    capsys.readouterr()
    assert main(["codegen", str(tf), "--out", str(tmp_path / "b"), "--override-gate"]) == 0
    man = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert man["deployment_gate"]["overridden"] is True and man["deployment_gate"]["overridden_by"] == "override_gate"
    assert man["deployment_gate"]["ok"] is False


def test_gate_passes_the_paper_tuning():
    rep = gate.check(Tuning.from_params(P.nominal()), P.nominal(), [0.0, 1500.0])
    assert rep.ok, [c.line() for c in rep.failures]
    dm = [c for c in rep.checks if c.name == "delay margin [s]"]
    assert len(dm) == 2 and all(c.value > 1e-3 for c in dm)


def test_run_refuses_the_noisy_tuning_and_override_gate_records_it_in_the_events(tmp_path, capsys):
    tf = _noisy_tuning(tmp_path)
    log = tmp_path / "run" / "run.blf"
    args = ["run", "--tuning", str(tf), "--interface", "virtual", "--duration", "0.1", "--log", str(log)]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "deployment refused" in err[0]
    assert not log.parent.exists()  # refused before anything was armed or written
    assert main([*args, "--force"]) == 1  # --force only overwrites
    capsys.readouterr()
    main([*args, "--override-gate"])
    err = capsys.readouterr().err
    assert "deployment gate overridden by --override-gate" in err
    ev = json.loads(log.with_suffix(".events.json").read_text())
    assert ev["deployment_gate"]["overridden"] is True and ev["deployment_gate"]["ok"] is False
    assert ev["deployment_gate"]["overridden_by"] == "override_gate"


@pytest.mark.parametrize("c_em", [0.0, 1500.0])
def test_the_smallest_margins_are_python_controls_own(nominal, c_em):
    """One search of the response (returnall) reduced to the smallest margins gives exactly what
    ``control.stability_margins(F)`` gives, on the bench's loop at two loads and on an integrator loop."""
    import warnings

    loops = [margins.loop_transfer(nominal, nominal, "mf", c_em), ct.ss(_integrator_loop(400.0))]
    for L in loops:
        F = margins.frequency_response(L)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm, pm, sm, _, _, _ = ct.stability_margins(F)
        assert margins.smallest_margins(margins.all_margins(F)) == (float(gm), float(pm), float(sm))
