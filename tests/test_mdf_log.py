"""Run logs in MDF4 (`run --log run.mf4`, a sweep's `--log sweep.mf4`): the raw CAN frames as asammdf's
bus-logging group (the same frames as the BLF of the same run), the decoded physical signals with their
units; identify reads a sweep's .mf4 back to the BLF's parameters (to 1e-9) and the monitor replays it."""

import contextlib
import io
import json
import math

import asammdf
import can
import numpy as np
import pandas as pd
import pytest

from remsa_tune import params as P
from remsa_tune.cli import main
from remsa_tune.monitor.replay import blf_snapshots
from remsa_tune.rig.mdf_log import mf4_support
from remsa_tune.tuning import Tuning

from conftest import run_cli


def _cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _frames(reader) -> list[tuple[int, bytes]]:
    with reader as r:
        return [(m.arbitration_id, bytes(m.data)) for m in r]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same lockstep run logged once as MDF4 and once as BLF: {suffix: (exit code, JSON, log path)}."""
    d = tmp_path_factory.mktemp("mdf")
    tf = Tuning.from_params(P.nominal(), "mf", scheduled=True).write(d / "tuning.json")
    code, _, err = _cli("codegen", tf, "--out", d / "build")
    assert code == 0, err
    out = {}
    for ext in ("mf4", "blf"):
        log = d / ext / f"run.{ext}"
        argv = ["run", "--tuning", tf, "--interface", "virtual", "--channel", f"remsa-test-mdf-{ext}", "--duration", "0.5"]
        code, stdout, err = _cli(*argv, "--cem", "500", "--log", log, "--build", d / "build", "--json")
        assert code == 0, err
        out[ext] = (code, json.loads(stdout), log)
    return out


def test_run_mf4_holds_the_raw_frames_and_the_decoded_signals_with_units(runs):
    _, rep, log = runs["mf4"]
    assert rep["reason"] == "completed" and rep["write_errors"] == []
    ev = json.loads(log.with_suffix(".events.json").read_text())
    assert ev["log"]["mdf_signals"] == "added"
    # the frames: asammdf's bus-logging group, the same frames (IDs, bytes, order) as the BLF of the same run
    with asammdf.MDF(str(log)) as mdf:
        assert "CAN_DataFrame.DataBytes" in mdf.channels_db and "CAN_DataFrame.ID" in mdf.channels_db
        units = {n: mdf.get(n).unit for n in ("theta_ref_deg", "theta_meas_deg", "force_N", "p_a_bar", "i_in_A", "latency_us")}
        sig = {n: np.asarray(mdf.get(n).samples, dtype=float) for n in ("theta_meas_deg", "i_in_A", "force_N")}
        t = np.asarray(mdf.get("i_in_A").timestamps)
    frames = _frames(mf4_support().MF4Reader(str(log)))
    assert len(frames) > 2000 and frames == _frames(can.BLFReader(str(runs["blf"][2])))
    assert units == {"theta_ref_deg": "deg", "theta_meas_deg": "deg", "force_N": "N", "p_a_bar": "bar", "i_in_A": "A", "latency_us": "us"}
    # the decoded signals are the run's signal table (written beside it as CSV to 9 digits)
    table = pd.read_csv(log.with_suffix(".csv"))
    assert len(t) == len(table) and np.allclose(t, table["time_s"], rtol=1e-8, atol=1e-12)
    for n, v in sig.items():
        assert np.allclose(v, table[n], rtol=1e-8, atol=1e-9), n
    assert np.max(np.abs(sig["i_in_A"])) > 1.0


def test_monitor_replays_the_mf4_as_its_blf(runs):
    a = blf_snapshots(runs["mf4"][2], P.nominal())
    b = blf_snapshots(runs["blf"][2], P.nominal())
    assert len(a) == len(b) > 10

    def same(x, y):
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    assert all(same(x[k], y[k]) for x, y in zip(a, b) for k in x)
    assert a[-1]["watchdog_state"] == "safe: completed (replay)"


def test_identify_reads_a_sweep_logged_as_mf4_to_the_blf_parameters(tmp_path, capsys):
    """The same lockstep sweep (5 s, c_em = 500) logged as .mf4 and as .blf; identify on the .mf4 alone (moved
    away from its signal table: the reference comes from the file itself) and on the .blf give the same
    parameters to 1e-9, and the same c_em from the REMSA_CMD frame."""
    logs = {}
    for ext in ("mf4", "blf"):
        d = tmp_path / ext
        argv = ["sweep", "--interface", "virtual", "--channel", f"remsa-test-mdf-sweep-{ext}", "--duration", "5", "--cem", "500"]
        code, _, err = run_cli(capsys, *argv, "--out", d / "sweep.csv", "--log", d / f"sweep.{ext}")
        assert code == 0, err
        logs[ext] = d / f"sweep.{ext}"
    alone = tmp_path / "alone" / "sweep.mf4"
    alone.parent.mkdir()
    logs["mf4"].rename(alone)
    reps = {}
    for ext, path in (("mf4", alone), ("blf", logs["blf"])):
        code, out, err = run_cli(capsys, "identify", path, "--out", tmp_path / f"id-{ext}", "--quiet", "--structure", "base", "--json")
        assert code == 0, err
        reps[ext] = json.loads(out)
    a, b = reps["mf4"]["parameters"], reps["blf"]["parameters"]
    assert set(a) == set(b) >= {"k_h", "c_h", "c_p", "F_c"}
    for n in a:
        assert a[n]["value"] == pytest.approx(b[n]["value"], rel=1e-9), n
    assert reps["mf4"]["c_em_N_s_m"] == reps["blf"]["c_em_N_s_m"] and np.ravel(reps["mf4"]["c_em_N_s_m"]).tolist() == [500.0]
