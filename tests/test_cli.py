"""The real CLI (`remsa_tune.cli.main`): JSON shapes, written files, --force, bad options."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from remsa_tune import __version__, metrics
from remsa_tune import params as P
from remsa_tune.cli import main

from conftest import assert_one_line_error, run_cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SIM_ARGS = ("simulate", "--road-convention", "paper", "--duration", "2", "--seed", "1")


def _is_png(path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(8) == PNG_MAGIC


# ---------------------------------------------------------------- analyse


@pytest.fixture(scope="module")
def analyse_run(tmp_path_factory):
    """One `analyse --json --cem 0 1500` run into a fresh folder: (exit code, JSON, folder)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("analyse")
    buf_out, buf_err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
        code = main(["analyse", "--json", "--out", str(out), "--cem", "0", "1500"])
    return code, buf_out.getvalue(), buf_err.getvalue(), out


def test_analyse_json_has_the_documented_shape(analyse_run):
    """analyse --json: {"hil": [{compensation, cem, unstable_poles: [{freq_hz, real_per_s}], frf_peak: {freq_hz, db}}]}."""
    code, out, err, _ = analyse_run
    assert code == 0 and err == ""
    res = json.loads(out)
    rows = res["hil"]
    modes = ("none", "inverse", "mf", "preview", "preview_lq")
    assert sorted((r["compensation"], r["cem"]) for r in rows) == sorted((m, c) for m in modes for c in (0.0, 1500.0))
    for r in rows:
        assert set(r["frf_peak"]) >= {"freq_hz", "db"}
        assert isinstance(r["unstable_poles"], list)
        for p in r["unstable_poles"]:
            assert set(p) >= {"freq_hz", "real_per_s"} and p["real_per_s"] > 0
    by = {(r["compensation"], r["cem"]): r for r in rows}
    none0 = by[("none", 0.0)]
    assert len(none0["unstable_poles"]) == 1
    assert none0["unstable_poles"][0]["freq_hz"] == pytest.approx(12.6, abs=0.3)
    assert 3.5 <= none0["frf_peak"]["freq_hz"] <= 5.5
    assert by[("mf", 0.0)]["unstable_poles"] == [] and by[("mf", 1500.0)]["unstable_poles"] == []
    assert by[("preview", 0.0)]["unstable_poles"] == [] and by[("preview", 1500.0)]["unstable_poles"] == []
    assert res["gp"]["z1_rad_s"] == pytest.approx(211.875, rel=1e-6)


def test_analyse_writes_the_figures(analyse_run):
    """analyse writes bode_fig5.png and poles_fig6.png (real PNGs) and lists them in the JSON."""
    _, out, _, folder = analyse_run
    files = json.loads(out)["files"]
    assert set(files) == {"bode_png", "poles_png"}
    for name in ("bode_fig5.png", "poles_fig6.png"):
        assert _is_png(folder / name)
    assert sorted(files.values()) == sorted(str(folder / n) for n in ("bode_fig5.png", "poles_fig6.png"))


def test_analyse_refuses_to_overwrite_without_force(analyse_run, capsys):
    """A second analyse into the same --out fails with exit 2 mentioning --force; the figures are kept."""
    _, _, _, folder = analyse_run
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    code, out, err = run_cli(capsys, "analyse", "--out", folder, "--cem", "0")
    assert_one_line_error(code, err, "--force")
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_analyse_text_report(capsys, tmp_path):
    """Without --json, analyse prints one table row per (mode, c_em) and the files it wrote."""
    code, out, err = run_cli(capsys, "analyse", "--out", tmp_path, "--cem", "500")
    assert code == 0 and err == ""
    rows = [ln for ln in out.splitlines() if ln.split()[:1] in (["none"], ["inverse"], ["mf"])]
    assert len(rows) == 3
    assert "stable" in next(r for r in rows if r.startswith("mf"))
    assert "Hz (Re +" in next(r for r in rows if r.startswith("none"))
    assert f"wrote {tmp_path / 'bode_fig5.png'}" in out


def test_analyse_negative_cem_is_one_line_exit_2(capsys, tmp_path):
    """analyse --cem 0 -1 exits 2 with one line and writes nothing."""
    out = tmp_path / "never"
    code, _, err = run_cli(capsys, "analyse", "--out", out, "--cem", "0", "-1")
    assert_one_line_error(code, err, "--cem")
    assert not out.exists()


# ---------------------------------------------------------------- simulate

SIM_KEYS = {"fit_ratio_pct", "fit_ratio_gd_pct", "rms_current_A", "peak_current_A", "saturated_pct", "stable", "settings"}


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """One `simulate --json` run (MF, paper road, 2 s) into a fresh folder: (code, summary, folder)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("simulate")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main([*SIM_ARGS, "--json", "--plot", "--out", str(out)])
    return code, json.loads(buf.getvalue()), out


def test_simulate_json_has_the_documented_keys(sim_run):
    """simulate --json prints the metrics, stable flag and the scenario settings."""
    code, res, _ = sim_run
    assert code == 0
    assert SIM_KEYS <= set(res)
    assert res["stable"] is True
    sn = P.nominal().sensors  # the parameter file's [sensors], noise and quantisation, by default
    assert res["settings"] == {
        "c_em_N_s_m": 0.0,
        "compensation": "mf",
        "road_class": "B",
        "speed_kmh": 70.0,
        "road_convention": "paper",
        "duration_s": 2.0,
        "seed": 1,
        "noise_seed": 0,  # --noise-seed's default, as in run, sweep and twin: not the road's --seed
        "sensor_noise_deg": pytest.approx(sn.angle_std_deg),
        "sensor_noise_N": pytest.approx(sn.force_std_N),
        "cem_profile": None,
        "road_file": None,
    }
    assert 80.0 < res["fit_ratio_pct"] <= 100.0
    assert 0 < res["rms_current_A"] <= res["peak_current_A"] <= 70.0


def test_simulate_csv_reproduces_the_printed_fit_ratio(sim_run):
    """The CSV has time_s, theta_ref_deg, theta_l_deg, i_in_A; its fit ratio and RMS current match the JSON."""
    _, res, folder = sim_run
    csv = res["files"]["history"]
    assert csv.endswith(".csv") and str(folder) in csv
    df = pd.read_csv(csv)
    assert {"time_s", "theta_ref_deg", "theta_l_deg", "i_in_A"} <= set(df.columns)
    assert len(df) == 8000 and df["time_s"].iloc[1] == pytest.approx(2.5e-4)
    g = metrics.fit_ratio_pct(df["theta_ref_deg"].to_numpy(), df["theta_l_deg"].to_numpy())
    assert g == pytest.approx(res["fit_ratio_pct"], abs=1e-6)
    assert metrics.rms(df["i_in_A"]) == pytest.approx(res["rms_current_A"], rel=1e-6)
    assert _is_png(res["files"]["tracking_png"])


def test_simulate_text_report(capsys, tmp_path):
    """Without --json, simulate prints the fit ratios, current and stability in words; without
    --plot it writes the time history only."""
    code, out, err = run_cli(capsys, *SIM_ARGS, "--out", tmp_path)
    assert code == 0 and err == ""
    assert "fit ratio g vs quarter-car stroke demand" in out
    assert "stable                                   : yes" in out
    assert out.count("wrote ") == 1 and [p.suffix for p in tmp_path.iterdir()] == [".csv"]


def test_simulate_twice_needs_force_and_overwrites_nothing(capsys, tmp_path):
    """Same simulate into the same --out: second run exit 2 naming --force, files kept; --force replaces them."""
    code, out, _ = run_cli(capsys, *SIM_ARGS, "--json", "--plot", "--out", tmp_path)
    assert code == 0
    files = json.loads(out)["files"]
    csv = tmp_path / files["history"].rsplit("/", 1)[-1]
    csv.write_text("sentinel\n", encoding="utf-8")  # a recorded file the user would not want lost
    png_before = (tmp_path / files["tracking_png"].rsplit("/", 1)[-1]).read_bytes()

    code, out, err = run_cli(capsys, *SIM_ARGS, "--json", "--plot", "--out", tmp_path)
    assert_one_line_error(code, err, "--force", str(csv))
    assert out == ""
    assert csv.read_text(encoding="utf-8") == "sentinel\n"
    assert (tmp_path / files["tracking_png"].rsplit("/", 1)[-1]).read_bytes() == png_before

    code, out, err = run_cli(capsys, *SIM_ARGS, "--json", "--plot", "--out", tmp_path, "--force")
    assert code == 0 and err == ""
    assert list(pd.read_csv(csv).columns)[0] == "time_s"


def test_simulate_uncompensated_exits_0_with_stable_false(capsys, tmp_path):
    """A diverging HiL run is a result: simulate --compensation none exits 0 and reports stable: false."""
    code, out, err = run_cli(capsys, "simulate", "--compensation", "none", "--road-convention", "paper", "--json", "--out", tmp_path)
    assert code == 0 and "Traceback" not in err
    res = json.loads(out)
    assert res["stable"] is False
    assert res["unstable_poles"][0]["freq_hz"] == pytest.approx(12.6, abs=0.3)
    assert (tmp_path / res["files"]["history"].rsplit("/", 1)[-1]).exists()


def test_simulate_run_that_stops_early_exits_0_with_stable_false(capsys, tmp_path):
    """A run that blows up numerically is a result: exit 0, valid JSON (null, never NaN), stable false."""
    code, out, _ = run_cli(capsys, *SIM_ARGS, "--set", "N=1e4", "--json", "--out", tmp_path)
    assert code == 0
    assert "NaN" not in out and "Infinity" not in out
    res = json.loads(out)
    assert res["stable"] is False and 0 < res["completed_steps"] < 8000


@pytest.mark.parametrize(
    "option, value",
    [
        ("--road-class", "Z"),
        ("--speed-kmh", "-5"),
        ("--cem", "-1"),
        ("--duration", "0"),
        ("--duration", "nan"),
        ("--duration", "0.0001"),  # shorter than one sample: zero steps
        ("--speed-kmh", "inf"),
    ],
)
def test_simulate_bad_scenario_is_one_line_exit_2(capsys, tmp_path, option, value):
    """Bad scenario options exit 2 with one 'remsa-tune: error:' line naming the option; nothing written."""
    out = tmp_path / "never"
    code, stdout, err = run_cli(capsys, *SIM_ARGS, option, value, "--json", "--out", out)
    assert_one_line_error(code, err, option)
    assert stdout == ""
    assert not out.exists()


def test_simulate_parquet_format(capsys, tmp_path):
    """--format parquet writes Parquet when pyarrow is present, else fails with one line naming pyarrow."""
    code, out, err = run_cli(capsys, *SIM_ARGS, "--format", "parquet", "--json", "--out", tmp_path)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        assert_one_line_error(code, err, "pyarrow", "--format csv")
    else:
        assert code == 0
        df = pd.read_parquet(json.loads(out)["files"]["history"])
        assert "theta_l_deg" in df.columns


def test_version(capsys):
    """--version prints the package version and exits 0."""
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"remsa-tune {__version__}"


@pytest.mark.slow
def test_demo_writes_all_figures(capsys, tmp_path):
    """demo runs end to end on the nominal model and writes its figures and histories."""
    code, out, err = run_cli(capsys, "demo", "--out", tmp_path)
    assert code == 0 and "Traceback" not in err
    names = {p.name for p in tmp_path.iterdir()}
    assert {"bode_fig5.png", "poles_fig6.png", "tracking_fig8_cem0.png", "history_cem0.csv"} <= names
    assert np.all([_is_png(tmp_path / n) for n in names if n.endswith(".png")])
    summary = (tmp_path / "summary.md").read_text(encoding="utf-8")
    tables = _markdown_tables(summary)
    heads = [t[0][0] for t in tables]
    assert heads[:2] == ["compensation", "c_em [N·s/m]"] and "parameter" in heads, heads
    assert len(tables) == 5, heads  # poles, paper-road runs, identification, tuning, verification
    assert all(len(row) == len(t[0]) for t in tables for row in t if not row[0].startswith("<sep>")), tables


def _markdown_tables(md: str) -> list[list[list[str]]]:
    """The pipe tables of a Markdown text: for each, its rows of stripped cells (separator row dropped)."""
    tables: list[list[list[str]]] = []
    prev_pipe = False
    for line in md.splitlines():
        pipe = line.startswith("|")
        if pipe:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not prev_pipe:
                tables.append([])
            if not all(set(c) <= set(":-") and c for c in cells):
                tables[-1].append(cells)
            else:
                tables[-1].append(["<sep>" + "".join("r" if c.endswith(":") else "l" for c in cells)])
        prev_pipe = pipe
    return tables


def test_demo_console_prints_aligned_tables_and_summary_has_them_in_markdown(capsys):
    """The demo's console: a step heading, lines, progress lines and tables; summary.md has each
    step as a heading, progress as a list and every table as a Markdown pipe table."""
    from remsa_tune.demo import _Console

    con = _Console()
    con.step(1, 2, "simulation")
    con("paper Fig 8: g = 95.5 %")
    con.table(["c_em [N·s/m]", "g [%]", "verdict"], [["0", "95.7", "ok"], ["1500", "82.0", "below target"]], align="rrl")
    con.step(2, 2, "campaign")
    con.log("sweep-1 done")
    con.log("identify done")
    con.log("report           running ...")  # a transient line: on the console only
    con.table(["parameter", "error [%]"], [["k_h", "+0.12"]], align="lr")
    out = capsys.readouterr().out.splitlines()
    table = [ln for ln in out if "95.7" in ln or "82.0" in ln]
    assert len(table) == 2 and table[0].index("0") == table[1].index("1500") + 3  # right-aligned numbers
    assert table[0].rstrip().endswith("ok") and "[1/2] simulation" in out

    md = con.markdown()
    assert md.startswith("# remsa-tune demo\n") and "## 1/2. simulation" in md and "## 2/2. campaign" in md
    assert "- sweep-1 done\n- identify done\n\n|" in md  # a list, then a blank line before the table
    assert "running" not in md and "\n\n\n" not in md
    t1, t2 = _markdown_tables(md)
    assert t1 == [["c_em [N·s/m]", "g [%]", "verdict"], ["<sep>rrl"], ["0", "95.7", "ok"], ["1500", "82.0", "below target"]]
    assert t2 == [["parameter", "error [%]"], ["<sep>lr"], ["k_h", "+0.12"]]


def test_a_closed_stdout_ends_quietly_like_a_shell_tool():
    """`remsa-tune params --json | head -0`: the reader is gone before the output; no traceback, no
    error line, exit 141 (128 + SIGPIPE), as shell tools end."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "remsa_tune.cli", "params", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # before the command has written anything (its start-up takes longer)
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141 and err == "", err
