"""The command line's options agree across commands (issue 19, item 5): bare names of built-in
files, no empty output folder after a refusal, the interface hint, --tuning, --seed and
--noise-seed, help and defaults on every option, the plant each simulating command names."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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


# ------------------------------------------------------------------ --tuning everywhere a tuning is read


def test_codegen_takes_the_tuning_as_tuning_or_as_its_positional(here, capsys):
    """`codegen --tuning FILE`, as run, simulate, analyse and capability take it; the positional
    TUNING the README shows is the same option."""
    parser = build_parser()
    for argv in (["codegen", "--tuning", "t.json"], ["codegen", "t.json"]):
        args = parser.parse_args(argv)
        assert "t.json" in (args.tuning, args.tuning_file), argv
    code, out, err = run_cli(capsys, "codegen", "--tuning", "t.json", "--out", "b", "--json")
    assert code == 0, err
    assert json.loads(out)["manifest"]["tuning_digest"] == Tuning.from_params(P.nominal()).digest()


@pytest.mark.parametrize(
    "argv, needles",
    [
        (("codegen",), ["codegen", "required: TUNING", "--tuning"]),
        (("codegen", "t.json", "--tuning", "other.json"), ["two tunings", "t.json", "--tuning other.json"]),
    ],
    ids=["none", "two"],
)
def test_codegen_needs_one_tuning(here, capsys, argv, needles):
    code, _out, err = run_cli(capsys, *argv)
    assert_one_line_error(code, err, *needles)
    assert not (here / "build").exists()


def test_every_command_that_reads_a_tuning_takes_tuning():
    """--tuning on every command that reads a tuning file (`tuning set` too, its positional TUNING kept)."""
    parser = build_parser()
    for cmd in ("analyse", "simulate", "capability", "codegen", "run"):
        assert parser.parse_args([cmd, "--tuning", "x.json"]).tuning == "x.json", cmd
    args = parser.parse_args(["tuning", "set", "--tuning", "x.json", "pid.P=3.2", "gd.p4=600", "--out", "t.json"])
    assert args.tuning == "x.json" and args.tuning_file == "pid.P=3.2"  # argparse's first positional: cmd_tuning sorts it


# ------------------------------------------------------------------ --seed is the road's, --noise-seed the sensors'


def test_the_noise_seed_is_noise_seed_everywhere():
    """run and simulate: --seed is the road seed; sweep, twin, run and simulate: --noise-seed the sensor-noise
    seed (sweep and twin, which drive no road, keep --seed as its older spelling)."""
    parser = build_parser()
    assert parser.parse_args(["run", "--tuning", "t.json", "--seed", "4", "--noise-seed", "5"]).seed == 4
    assert parser.parse_args(["run", "--tuning", "t.json", "--noise-seed", "5"]).noise_seed == 5
    assert parser.parse_args(["simulate", "--seed", "4"]).seed == 4
    assert parser.parse_args(["simulate", "--seed", "4", "--noise-seed", "5"]).noise_seed == 5
    for argv in (["sweep", "--out", "s.csv"], ["twin", "--interface", "virtual"]):
        assert parser.parse_args([*argv, "--noise-seed", "7"]).noise_seed == 7
        assert parser.parse_args([*argv, "--seed", "7"]).seed == 7  # the older spelling


def test_simulate_noise_seed_changes_the_noise_and_not_the_road(here, capsys):
    """simulate --noise-seed: another seed is other sensor noise on the same road (z_road
    identical, the command differs); --seed is the road; by default the noise seed is 0 (as
    in run, sweep and twin), and a noise seed equal to the road seed is the library's default stream."""
    import pandas as pd

    from remsa_tune.scenario import Scenario
    from remsa_tune.sim.simulate import simulate

    runs = {}
    for name, argv in (("a", ()), ("b", ("--noise-seed", "5")), ("c", ("--seed", "3")), ("d", ("--seed", "3", "--noise-seed", "3"))):
        code, out, err = run_cli(capsys, "simulate", "--duration", "0.5", "--out", name, "--json", *argv)
        assert code == 0, err
        res = json.loads(out)
        runs[name] = (res["settings"], pd.read_csv(res["files"]["history"]))
    (sa, a), (sb, b), (sc, c), (_, d) = runs.values()
    assert (sa["seed"], sa["noise_seed"]) == (0, 0) and (sb["seed"], sb["noise_seed"]) == (0, 5) and sc["noise_seed"] == 0
    assert a["z_road_m"].equals(b["z_road_m"])  # the road (the quarter car's demand closes over the measured force)
    assert not a["i_cmd_A"].equals(b["i_cmd_A"])  # the sensor noise reaches the controller's command
    assert not a["z_road_m"].equals(c["z_road_m"])  # --seed is the road's
    lib = simulate(P.nominal(), Scenario(duration_s=0.5, seed=3)).columns()  # noise_seed None: the road seed's stream
    assert list(lib["i_cmd_A"]) == pytest.approx(list(d["i_cmd_A"]), abs=1e-9)


def _data_lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text(encoding="utf-8").splitlines() if not ln.startswith("#")]


def test_sweep_noise_seed_and_its_older_spelling_record_the_same_sweep(here, capsys):
    """`sweep --noise-seed 3` records what `sweep --seed 3` did, and another seed other noise."""
    for name, argv in (("a", ("--seed", "3")), ("b", ("--noise-seed", "3")), ("c", ("--noise-seed", "4"))):
        code, _out, err = run_cli(capsys, "sweep", "--duration", "1", "--out", f"{name}.csv", *argv)
        assert code == 0, err
    a, b, c = (_data_lines(here / f"{n}.csv") for n in "abc")
    assert a == b and a != c


@pytest.mark.parametrize(
    "argv, needles",
    [
        (("sweep", "--out", "s.csv", "--noise-seed", "3", "--seed", "4"), ["--noise-seed 3", "--seed 4", "two sensor-noise seeds"]),
        (("sweep", "--out", "s.csv", "--noise-seed=-1"), ["--noise-seed -1", ">= 0"]),
        (("twin", "--interface", "virtual", "--noise-seed=-1"), ["--noise-seed -1", ">= 0"]),
        (("run", "--tuning", "t.json", "--interface", "virtual", "--noise-seed=-1"), ["--noise-seed -1", ">= 0"]),
    ],
    ids=["sweep-two", "sweep-negative", "twin-negative", "run-negative"],
)
def test_a_bad_noise_seed_is_one_line(here, capsys, argv, needles):
    code, _out, err = run_cli(capsys, *argv)
    assert_one_line_error(code, err, *needles)
    assert not (here / "s.csv").exists() and not (here / "remsa-out").exists()


# ------------------------------------------------------------------ the plant each simulating command names


def test_simulate_and_sweep_name_the_plant_they_simulate(here, capsys):
    """One line `plant: FILE (why)`: simulate the parameters (or the model its tuning carries), sweep
    the built-in hot-oil twin unless --truth; the same in their JSON."""
    code, out, err = run_cli(capsys, "simulate", "--duration", "0.5")
    assert code == 0, err
    assert f"plant: {data_path('nominal.toml')} (the built-in nominal parameters)" in out.splitlines()[1]
    code, out, err = run_cli(capsys, "simulate", "--duration", "0.5", "--tuning", "t.json", "--json")
    assert json.loads(out)["plant"] == {"file": str(data_path("nominal.toml")), "why": "the model the tuning carries"}
    code, out, err = run_cli(capsys, "sweep", "--duration", "1", "--out", "s.csv")
    assert code == 0, err
    assert (
        out.splitlines()[0]
        == f"plant: {data_path('truth_hot.toml')} (sweep's default: the built-in hot-oil twin; --truth FILE for another)"
    )
    code, out, err = run_cli(capsys, "sweep", "--duration", "1", "--out", "s2.csv", "--truth", "truth_cold.toml", "--json")
    assert code == 0 and json.loads(out)["plant"] == {"file": str(data_path("truth_cold.toml")), "why": "--truth"}


def test_twin_names_the_plant_it_serves(here, capsys):
    code, out, err = run_cli(capsys, "twin", "--interface", "virtual", "--channel", "plant-line", "--max-seconds", "0.2")
    assert code == 0, err
    assert out.splitlines()[0] == f"plant: {data_path('nominal.toml')} (the built-in nominal parameters)"


def test_run_names_its_plant_and_takes_sensor_noise_and_noise_seed(here, capsys):
    """run on the in-process twin: the plant line, --sensor-noise 0 0 (ideal sensors: the twin's noise
    report says 0) and --noise-seed, in the text and in the JSON."""
    base = ("run", "--tuning", "t.json", "--interface", "virtual", "--duration", "0.5")
    code, out, err = run_cli(capsys, *base, "--sensor-noise", "0", "0", "--noise-seed", "2", "--log", "r/run.blf", "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["plant"] == {"file": f"{data_path('nominal.toml')} with --sensor-noise 0 0", "why": "the model the tuning carries"}
    assert s["sensor_noise"]["twin"]["angle_noise_deg"] == 0 and s["sensor_noise"]["twin"]["force_lsb_N"] == 0
    code, out, err = run_cli(capsys, *base, "--truth", "truth_hot.toml", "--log", "r2/run.blf")
    assert code == 0, err
    assert f"  plant: {data_path('truth_hot.toml')} (--truth)" in out.splitlines()


def test_run_refuses_sensor_noise_without_the_in_process_twin(here, capsys):
    code, _out, err = run_cli(capsys, "run", "--tuning", "t.json", "--interface", "virtual", "--no-twin", "--sensor-noise", "0", "0")
    assert_one_line_error(code, err, "--sensor-noise", "--no-twin", "the bench's own")
    code, _out, err = run_cli(capsys, "run", "--tuning", "t.json", "--interface", "virtual", "--sensor-noise", "-1", "0")
    assert_one_line_error(code, err, "--sensor-noise -1", ">= 0")


# ------------------------------------------------------------------ help and defaults on every option


def _options():
    """(command, action) for every option of every command (aliases once), nested ones included."""

    def walk(p, path):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    if sp.prog.split()[-1] == name:  # not an alias
                        yield from walk(sp, (*path, name))
            elif a.dest not in ("help", "version"):
                yield " ".join(path), a

    return list(walk(build_parser(), ()))


def test_every_option_has_help_and_shows_its_default():
    """Every option and argument says what it is; one with a default value says that value in --help."""
    no_help, no_default = [], []
    for cmd, a in _options():
        name = f"{cmd} {'/'.join(a.option_strings) or a.dest}"
        if not a.help:
            no_help.append(name)
        elif a.default not in (None, False, [], argparse.SUPPRESS) and "default" not in a.help:
            no_default.append(name)
    assert len(_options()) > 200  # the walk found them
    assert no_help == [] and no_default == []


def test_the_parsers_defaults_are_the_librarys():
    """Each option's default is the default of the library field it maps onto."""
    import inspect

    from remsa_tune.can_frames import bus_load
    from remsa_tune.codegen.build import generate
    from remsa_tune.monitor.replay import replay
    from remsa_tune.optimise.robust import RobustOptions
    from remsa_tune.rig.rt import rt_check
    from remsa_tune.rig.safety import Limits, Watchdog
    from remsa_tune.rig.sweep import SweepSpec
    from remsa_tune.rig.workflow import serve_twin

    def default(fn, name):
        return inspect.signature(fn).parameters[name].default

    parser = build_parser()
    sw, spec = parser.parse_args(["sweep", "--out", "s.csv"]), SweepSpec()
    assert (sw.amplitude_deg, sw.f0_hz, sw.f1_hz, sw.chirp, sw.duration, sw.cem) == (
        spec.amplitude_deg,
        spec.f0_hz,
        spec.f1_hz,
        spec.chirp,
        spec.duration_s,
        spec.c_em_N_s_m,
    )
    op, ro = parser.parse_args(["optimise"]), RobustOptions()
    assert (tuple(op.cem), op.objective, op.rms_ratio, op.min_damping, op.delay_margin_ms * 1e-3, op.rms_max) == (
        ro.cems,
        ro.objective,
        ro.rms_ratio,
        ro.min_damping,
        ro.delay_margin_min_s,
        ro.rms_max_A,
    )
    run, lim = parser.parse_args(["run", "--tuning", "t.json"]), Limits()
    assert (run.angle_limit_deg, run.pressure_max_bar, run.pressure_min_bar) == (
        lim.angle_max_deg,
        lim.pressure_max_bar,
        lim.pressure_min_bar,
    )
    assert run.overrun_ms * 1e-3 == Watchdog().overrun_late_s
    assert parser.parse_args(["codegen", "t.json"]).cem == default(generate, "c_em")
    bl = parser.parse_args(["busload"])
    assert (bl.bitrate, bl.data_bitrate) == (default(bus_load, "bitrate"), default(bus_load, "data_bitrate"))
    rc = parser.parse_args(["rtcheck"])
    assert (rc.seconds, rc.work_us) == (default(rt_check, "seconds"), default(rt_check, "work_budget_us"))
    mo = parser.parse_args(["monitor", "run.blf"])
    assert (mo.port, mo.speed) == (default(replay, "port"), default(replay, "speed"))
    assert parser.parse_args(["twin", "--interface", "virtual"]).clock == default(serve_twin, "clock")
