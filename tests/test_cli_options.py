"""The command line's options agree across commands (issue 19, item 5): bare names of built-in
files, no empty output folder after a refusal, the interface hint, --tuning, --seed and
--noise-seed, help and defaults on every option, the plant each simulating command names."""

from __future__ import annotations

import json

import pytest

from remsa_tune import params as P
from remsa_tune.cli import build_parser
from remsa_tune.resources import data_path
from remsa_tune.tuning import Tuning

from conftest import assert_one_line_error, run_cli


@pytest.fixture
def here(tmp_path, monkeypatch):
    """A clean working folder (where remsa-out/ would be made), with a tuning of the nominal model,
    and no python-can configuration from the environment, the home folder or the working folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    Tuning.from_params(P.nominal()).write(tmp_path / "t.json")
    return tmp_path


# ------------------------------------------------------------------ bare names of built-in files

#: every option that reads a parameter, truth, road, EDS or sweep file, with the rest of a command line
BUILT_IN = [
    (("params", "--params"), "truth_hot.toml", "params"),
    (("params", "--override"), "truth_cold.toml", "override"),
    (("simulate", "--params"), "nominal.toml", "params"),
    (("simulate", "--road"), "road_bump_20mm.csv", "road"),
    (("sweep", "--out", "s.csv", "--truth"), "truth_cold.toml", "truth"),
    (("sweep", "--out", "s.csv", "--params"), "nominal.toml", "params"),
    (("identify", "--truth", "truth_hot.toml"), "sweep_hot.csv.gz", "sweeps"),
    (("identify", "sweep_hot.csv.gz", "--validate"), "sweep_cold.csv.gz", "validate"),
    (("identify", "sweep_hot.csv.gz", "--truth"), "truth_hot.toml", "truth"),
    (("optimise", "--truth"), "truth_hot.toml", "truth"),
    (("run", "--tuning", "t.json", "--truth"), "truth_cold.toml", "truth"),
    (("run", "--tuning", "t.json", "--transport", "canopen", "--eds"), "remsa_drive.eds", "eds"),
    (("twin", "--interface", "virtual", "--truth"), "truth_variant.toml", "truth"),
    (("campaign",), "campaign_twin.toml", "file"),
    (("codegen", "t.json", "--params"), "nominal.toml", "params"),
]


@pytest.mark.parametrize("argv, name, dest", BUILT_IN, ids=[f"{a[0]}{a[-1]}" for a, _, _ in BUILT_IN])
def test_a_bare_built_in_name_is_the_built_in_file(here, argv, name, dest):
    """`--truth truth_hot.toml` (and every other input-file option) reads the built-in file when there is
    no such file here, as a campaign file does."""
    args = build_parser().parse_args([*argv, name])
    got = getattr(args, dest)
    assert (got[0] if isinstance(got, list) else got) == str(data_path(name))


def test_a_file_here_comes_before_the_built_in_one(here):
    """A bare name that is a file in the working folder is that file, not the built-in one."""
    (here / "truth_hot.toml").write_text((data_path("truth_cold.toml")).read_text(encoding="utf-8"), encoding="utf-8")
    args = build_parser().parse_args(["params", "--params", "truth_hot.toml"])
    assert args.params == "truth_hot.toml"


def test_bare_built_in_names_run(here, capsys):
    """The built-in truth file read by its bare name gives what its full path gives."""
    code, out, err = run_cli(capsys, "params", "--params", "truth_cold.toml", "--json")
    assert code == 0, err
    full = json.loads(run_cli(capsys, "params", "--params", data_path("truth_cold.toml"), "--json")[1])
    assert json.loads(out) == full and "cold" in full["source"]


def test_an_unknown_bare_name_is_not_found(here, capsys):
    code, _out, err = run_cli(capsys, "params", "--params", "no_such_truth.toml")
    assert_one_line_error(code, err, "no_such_truth.toml", "not found")


# ------------------------------------------------------------------ no empty output folder after a refusal


@pytest.mark.parametrize(
    "argv, needle",
    [
        (("identify", "nope.csv"), "nope.csv"),
        (("identify", "--quiet", "{d}/bad.csv"), "bad.csv"),
        (("run", "--tuning", "t.json", "--interface", "virtual", "--duration", "1", "--build", "{d}/notabuild"), "--build"),
    ],
    ids=["identify-missing", "identify-unreadable", "run-not-a-build"],
)
def test_a_refused_command_leaves_no_empty_output_folder(here, capsys, argv, needle):
    """A command refused after it made its remsa-out/<command>-<time>/ folder removes that folder (and
    remsa-out/ when it made that too): one line, exit 2, nothing left behind."""
    (here / "bad.csv").write_text("time_s,what\n0,1\n", encoding="utf-8")
    (here / "notabuild").mkdir()
    (here / "notabuild" / "mine.txt").write_text("a user's file", encoding="utf-8")
    code, _out, err = run_cli(capsys, *[a.replace("{d}", str(here)) for a in argv])
    assert_one_line_error(code, err, needle)
    assert not (here / "remsa-out").exists(), list((here / "remsa-out").rglob("*"))
    assert (here / "notabuild" / "mine.txt").read_text(encoding="utf-8") == "a user's file"


def test_a_refusal_keeps_a_folder_that_holds_anything(here, capsys):
    """Only empty folders the command made go: an --out folder that existed, or holds a file, stays."""
    (here / "mine").mkdir()
    code, _out, err = run_cli(capsys, "identify", "nope.csv", "--out", here / "mine")
    assert code == 2 and (here / "mine").is_dir(), err
    code, _out, err = run_cli(capsys, "identify", "nope.csv", "--out", here / "new" / "deeper")
    assert code == 2 and not (here / "new").exists(), err


def test_a_command_that_succeeds_keeps_its_folder(here, capsys):
    code, _out, err = run_cli(capsys, "simulate", "--duration", "0.5")
    assert code == 0, err
    (made,) = (here / "remsa-out").iterdir()
    assert made.name.startswith("simulate-") and any(made.iterdir())


# ------------------------------------------------------------------ the interface hint


def test_run_without_an_interface_suggests_the_virtual_one(here, capsys):
    """`run` with no --interface and no python-can configuration: one line that says to pass
    --interface virtual (not "--interface None: python-can knows no such bus")."""
    code, _out, err = run_cli(capsys, "run", "--tuning", "t.json", "--duration", "1")
    line = assert_one_line_error(code, err, "no CAN bus configured", "--interface virtual")
    assert "None" not in line
    assert not (here / "remsa-out").exists()
