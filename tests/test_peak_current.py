"""Peak current as a first-class figure (issue 15, item 4): every report names the applied peak
``peak_current_A`` (i_in, after the drive's limit) and the commanded peak ``peak_command_A`` (i_cmd,
before it) in JSON: metrics.current_figures, simulate --json, capability --json, run --json."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from remsa_tune import metrics
from remsa_tune import params as P
from remsa_tune.tuning import Tuning

from conftest import run_cli


def test_current_figures_are_the_applied_and_the_commanded_peaks():
    i_cmd = np.array([0.0, 30.0, -95.0, 80.0, 10.0])
    i_in = np.clip(i_cmd, -70, 70)
    m = metrics.current_figures(i_in, i_cmd, 70.0)
    assert m["peak_current_A"] == 70.0  # the applied peak stops at the limit
    assert m["peak_command_A"] == 95.0  # the commanded one does not: it is a negative excursion here
    assert m["saturated_pct"] == pytest.approx(40.0)
    assert m["rms_current_A"] == pytest.approx(np.sqrt(np.mean(i_in**2)))
    empty = metrics.current_figures([], [], 70.0)
    assert all(np.isnan(v) for v in empty.values())


def test_simulate_json_reports_both_peaks(capsys):
    """A drive limit of 5 A below what the road needs: the applied peak is the limit, the commanded
    peak is above it; at the paper's 70 A both are the same run's largest |current|."""
    base = ["simulate", "--duration", "1", "--json"]
    code, out, err = run_cli(capsys, *base, "--set", "bench.i_sat=5")
    assert code == 0, err
    m = json.loads(out)
    assert m["peak_current_A"] == 5.0 < m["peak_command_A"]
    assert m["saturated_pct"] > 0
    code, out, err = run_cli(capsys, *base)
    assert code == 0, err
    m = json.loads(out)
    assert 0 < m["rms_current_A"] < m["peak_current_A"] == m["peak_command_A"] < 70.0  # below the limit: applied = commanded
    assert "commanded peak" in run_cli(capsys, "simulate", "--duration", "1")[1]


def test_capability_json_rows_report_both_peaks(capsys):
    code, out, err = run_cli(capsys, "capability", "--classes", "A", "--speeds", "30", "--cem", "0", "--quiet", "--json")
    assert code == 0, err
    (row,) = json.loads(out)["scenarios"]
    assert 0 < row["rms_current_A"] < row["peak_current_A"] <= row["peak_command_A"]
    assert row["peak_current_A"] <= 70.0


def test_run_json_reports_the_commanded_peak_of_its_recording(tmp_path, capsys):
    """A rig run on the virtual bus with the drive limited to 12 A (--force past the gate): the applied
    peak is 12 A, the commanded one above it, and both are the recorded signals' largest |i_in| and |i_cmd|."""
    tuning = Tuning.from_params(P.nominal(), "mf", scheduled=True).write(tmp_path / "tuning.json")
    argv = ["run", "--tuning", tuning, "--interface", "virtual", "--channel", "remsa-test-peak", "--duration", "0.5"]
    argv += [
        "--set",
        "bench.i_sat=12",
        "--plant-differs",
        "--override-gate",
        "--log",
        tmp_path / "run.blf",
        "--build",
        tmp_path / "build",
        "--json",
    ]
    code, out, err = run_cli(capsys, *argv)
    assert code == 0, err
    rep = json.loads(out)
    sig = pd.read_csv(tmp_path / "run.csv", comment="#")
    assert rep["peak_current_A"] == pytest.approx(12.0, abs=0.05) and rep["peak_command_A"] > 12.0
    assert rep["peak_command_A"] == pytest.approx(sig["i_cmd_A"].abs().max(), rel=1e-6)
    assert rep["peak_current_A"] == pytest.approx(sig["i_in_A"].abs().max(), rel=1e-6)
