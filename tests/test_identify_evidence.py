"""Identification judged by evidence (issue 15 item 3, issue 20 item 6): c_em from the load
cell, the twin recording matrix, recordings given twice, validation on data the fit used, and a
current channel whose scale contradicts K_in."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cli import main
from remsa_tune.identify import data
from remsa_tune.identify.fit import OUT, FitOptions, estimate_c_em, identify
from remsa_tune.identify.noise import model_response
from remsa_tune.resources import data_path

TS = 2.5e-4


def _coverage_module():
    path = Path(__file__).resolve().parents[1] / "experiments" / "identify_coverage.py"
    spec = importlib.util.spec_from_file_location("identify_coverage", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["identify_coverage"] = mod
    spec.loader.exec_module(mod)
    return mod


COV = _coverage_module()


@pytest.fixture(scope="module")
def truth():
    return P.load_params(data_path("truth_hot.toml"))


@pytest.fixture(scope="module")
def rec500(tmp_path_factory, truth):
    """A 6 s twin sweep at c_em = 500 N*s/m, written without its c_em header."""
    d = tmp_path_factory.mktemp("c500")
    return data.write_sweep(twin.record_sweep(truth, seed=11, duration_s=6.0, c_em=500.0), d / "c500.csv", [])


def _err_line(capsys) -> str:
    err = [e for e in capsys.readouterr().err.strip().splitlines() if not e.startswith("remsa-tune: warning:")]
    assert len(err) == 1 and err[0].startswith("remsa-tune: error:") and "Traceback" not in err[0], err
    return err[0]


def test_c_em_from_the_load_cell(rec500, truth):
    """Unstated c_em: the force (eq 10) gives it, c_p comes out at the truth, not at c_p + c_em;
    and the split is physics: moving d from c_em to c_p leaves the motion unchanged."""
    eff = twin.effective_params(truth)
    sw = data.load_sweep(rec500, Ts=TS, i_sat=70)
    r = identify(P.nominal(), [sw], FitOptions(progress=False, structure="base", noise_replicates=8))
    assert r.c_em_source == ["load cell"] and not r.implausible
    est = r.c_em_estimate[0]
    assert abs(est["value"] - 500) < 3 * 1.96 * est["std"] + 2 and est["std"] < 5
    assert r.c_em[0] == pytest.approx(est["value"])
    assert abs(r.values["c_p"] / eff["c_p"] - 1) < 0.01  # the case gave 1649 for 1150
    lo, hi = r.ci95_model["c_p"]
    assert lo <= eff["c_p"] <= hi
    y0 = model_response(r.params, sw, r.x0[0], r.c_em[0])
    y1 = model_response(r.params.replace("test", c_p=r.params.bench.c_p + 300), sw, r.x0[0], r.c_em[0] - 300)
    assert np.allclose(y0[:, OUT["theta_l_rad"]], y1[:, OUT["theta_l_rad"]], rtol=0, atol=1e-12)
    assert np.max(np.abs(y0[:, OUT["F_p_N"]] - y1[:, OUT["F_p_N"]])) > 1  # the force sees the split
    # at a stated, wrong c_em the estimate still says 500
    again = estimate_c_em(r.params.replace("test", c_p=r.params.bench.c_p + r.c_em[0]), sw, r.x0[0], 0.0)
    assert abs(again.value - est["value"]) < 1


def test_unstated_c_em_is_said_on_the_console_and_in_json(rec500, tmp_path, capsys):
    assert main(["identify", str(rec500), "--out", str(tmp_path / "a"), "--quiet", "--structure", "base", "--json"]) == 0
    cap = capsys.readouterr()
    rep = json.loads(cap.out)
    assert rep["c_em_source"] == "load cell" and abs(rep["c_em_N_s_m"] - 500) < 10
    assert rep["c_em_load_cell"]["std"] > 0 and any("estimated from the load-cell force" in n for n in rep["notes"])
    assert "estimated from the load-cell force" in cap.err
    ident = P.load_params(tmp_path / "a" / "identified.toml")
    assert ident.meta["c_em_source"] == "load cell"
    assert main(["identify", str(rec500), "--out", str(tmp_path / "b"), "--quiet", "--structure", "base"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    said = re.search(r"c_em = ([0-9.]+) N\*s/m \(estimated from the load-cell force\)", first)
    assert said and abs(float(said.group(1)) - 500) < 10, first


# a representative subset of the matrix: short recordings, the extremes of v_c, F_c and c_em,
# with and without the header (the whole matrix: test_twin_recording_matrix, slow)
SUBSET = [
    {"v_c": 0.0005, "F_c": 80.0, "c_em": 1500.0, "header": False, "seed": 0},
    {"v_c": 0.005, "F_c": 0.0, "c_em": 500.0, "header": True, "seed": 2},
    {"v_c": 0.001, "F_c": 40.0, "c_em": 0.0, "header": False, "seed": 4},
]


@pytest.fixture(scope="module")
def subset_rows(tmp_path_factory):
    d = tmp_path_factory.mktemp("matrix")
    return [COV.matrix_case(c, d, 6.0) for c in SUBSET]


def test_twin_recordings_identify_without_force(subset_rows):
    """Every case identifies (no refusal; a v_c ending at 0.25x its start is no evidence against
    it), c_em from the header or the force, and the truth inside the intervals in >= 90 %."""
    for row in subset_rows:
        assert row["refused"] is None, row
        assert row["c_em_source"] == ("header" if row["header"] else "load cell")
        assert abs(row["c_em_load_cell"] - row["c_em"]) < 10, row
    s = COV.matrix_summary(subset_rows)
    assert s["model_covers"] >= 0.9 * s["pairs"], s
    vc = subset_rows[0]["params"].get("v_c")
    if vc is not None:  # the structure chosen frees v_c: it ends 4x below its start and passes
        assert vc["value"] / P.nominal().bench.v_c < 0.5


@pytest.mark.slow
def test_twin_recording_matrix(tmp_path):
    """The whole matrix of experiments/identify_coverage.py: v_c 0.5-5 mm/s, F_c 0-80 N, c_em 0, 500,
    1500, each with and without the header: none refused, the truth covered in >= 90 %."""
    rows = [COV.matrix_case(c, tmp_path, 6.0) for c in COV.matrix_cases()]
    s = COV.matrix_summary(rows)
    assert s["refused"] == 0, [r["refused"] for r in rows if r["refused"]]
    assert s["model_covers"] >= 0.9 * s["pairs"], s


@pytest.fixture(scope="module")
def two(tmp_path_factory, truth):
    d = tmp_path_factory.mktemp("two")
    a = data.write_sweep(twin.record_sweep(truth, seed=12, duration_s=8.0), d / "a.csv", ["c_em_N_s_m = 0"])
    b = data.write_sweep(twin.record_sweep(truth, seed=13, duration_s=6.0), d / "b.csv", ["c_em_N_s_m = 0"])
    return a, b


def test_same_recording_twice_is_refused(two, tmp_path, capsys):
    a, _ = two
    rc = main(["identify", str(a), str(a), "--out", str(tmp_path / "o"), "--quiet"])
    line = _err_line(capsys)
    assert rc == 2 and "is the same recording as" in line and "the same data given twice" in line
    assert not (tmp_path / "o" / "identified.toml").exists()


def test_a_cropped_copy_in_another_format_is_refused(two, tmp_path, capsys):
    """Overlapping data: the last 6 s of a recording, re-timed from 0 and saved as Parquet."""
    a, _ = two
    df = pd.read_csv(a, comment="#").iloc[8000:].reset_index(drop=True)
    df["time_s"] = np.arange(len(df)) * TS
    crop = tmp_path / "crop.parquet"
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata({"c_em_N_s_m": "0"}), crop)
    rc = main(["identify", str(a), str(crop), "--out", str(tmp_path / "o"), "--quiet"])
    line = _err_line(capsys)
    assert rc == 2 and "crop.parquet shares" in line and "samples" in line and "a.csv" in line


def test_validation_on_data_the_fit_uses_is_refused(two, tmp_path, capsys):
    a, _ = two
    rc = main(["identify", str(a), "--validate", str(a), "--out", str(tmp_path / "o"), "--quiet"])
    line = _err_line(capsys)
    assert rc == 2 and "a --validate recording must hold data the fit does not use" in line
    assert not (tmp_path / "o").exists() or not (tmp_path / "o" / "identified.toml").exists()


def test_distinct_recordings_share_nothing(two):
    a, b = (data.load_sweep(p, Ts=TS) for p in two)
    assert data.shared_samples(a, b) is None
    assert data.shared_samples(a, a) == (0, 0, a.n)


@pytest.mark.slow  # two whole identifications of a damaged recording (~35 s); the refusal itself is in the bad-input table
def test_current_x3_is_reported_and_written_only_when_accepted(two, tmp_path, capsys):
    """A current channel scaled x3: the diagnostic fit with the motor constant free reads it x3;
    identified.toml is blocked (exit 1), and --accept-implausible writes it with the reason."""
    a, _ = two
    df = pd.read_csv(a, comment="#")
    x3 = tmp_path / "x3.csv"
    x3.write_text("# c_em_N_s_m = 0\n" + df.assign(i_in_A=3 * df["i_in_A"]).to_csv(index=False))
    argv = ["identify", str(x3), "--quiet", "--structure", "base"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 1
    assert "contradicts K_in" in _err_line(capsys)
    assert not (tmp_path / "o" / "identified.toml").exists()
    assert main([*argv, "--out", str(tmp_path / "o"), "--force"]) == 1  # --force only overwrites
    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path / "o2"), "--accept-implausible", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    cs = rep["current_scale"]
    assert cs["contradicts_K_in"] and abs(cs["current_scale"] - 3) < 0.1 and abs(cs["K_in_per_recorded_A"] - 1) < 0.05
    assert any("contradicts K_in" in w for w in rep["warnings"])
    assert "contradicts K_in" in P.load_params(tmp_path / "o2" / "identified.toml").meta["warnings"]
