"""Settings within what the hardware, the frames and the machine can carry (issue 20, docs/limits.md),
and the one bound check every option, key and header value goes through (inputs.bounded).

The one-line refusals of the command line are in the bad-input table (tests/test_bad_input.py);
here: the rules behind them, the values they must accept, and the cases that need their own files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from remsa_tune import params as P
from remsa_tune import scenario
from remsa_tune.errors import UserError
from remsa_tune.inputs import MAX_NESTING, bounded, parse_json, parse_toml, violation
from remsa_tune.rig.can_io import SCHEDULE, bus_load, check_loop_on_bus, cycle_ticks, database
from remsa_tune.rig.safety import Limits, Watchdog
from remsa_tune.sim import simulate as S

from conftest import assert_one_line_error, run_cli

# ------------------------------------------------------------------ bounded()


@pytest.mark.parametrize(
    "value, kind",
    [
        ("3", "type"),
        (True, "type"),
        (None, "type"),
        (10**400, "overflow"),
        (math.nan, "finite"),
        (-math.inf, "finite"),
        (-0.1, "low"),
        (0.0, "low"),  # the low end is open below
        (10.5, "high"),
        (2.5, "integer"),
        (np.float64(3.0), None),
        (np.int64(7), None),
        (10, None),  # the high end is closed
    ],
)
def test_violation_names_the_first_rule_broken(value, kind):
    assert violation(value, 0.0, 10.0, low_open=True, integer=True) == kind


def test_bounded_returns_the_value_and_refuses_with_one_message_naming_the_field():
    assert bounded("ramp_s", 0.05, 0.0, 1.0, "s") == 0.05
    with pytest.raises(UserError) as exc:
        bounded("ramp_s", 2.0, 0.0, 1.0, "s", low_open=True, why="at most 1 s")
    assert str(exc.value) == "ramp_s 2.0: must be a number in (0, 1] s (at most 1 s)" and exc.value.fields == ("ramp_s",)
    with pytest.raises(UserError) as exc:  # one template per rule, "*" for the rest
        bounded("x", math.nan, 0.0, 1.0, say={"finite": "{label} is {value}", "*": "other"}, fields=())
    assert str(exc.value) == "x is nan" and exc.value.fields == ()


def test_every_former_bound_checker_goes_through_bounded():
    """The separate checkers of the scenario, the CLI, the watchdog, the sweep, the tuning file and
    the parameter file now call inputs.bounded (issue 19): none keeps its own isfinite test."""
    import inspect

    from remsa_tune import cli, tuning, twin
    from remsa_tune.identify.data import Sweep
    from remsa_tune.rig import safety, workflow

    checkers = (scenario._bounded, cli._check, safety._number, twin.check_sweep, tuning._num, P._check_value, workflow.serve_twin)
    for fn in (*checkers, Sweep.c_em_N_s_m.fget):
        src = inspect.getsource(fn)
        assert "bounded(" in src and "isfinite" not in src, fn.__qualname__


# ------------------------------------------------------------------ files: nesting and number size


@pytest.mark.parametrize(
    "text",
    [
        "a = " + "[" * 5000 + "]" * 5000,
        "a = " + "{b = " * 3000 + "1" + "}" * 3000,
        ".".join(["a"] * 5000) + " = 1",  # parses, but 5000 tables deep
        "a = " + "[" * (MAX_NESTING + 1) + "]" * (MAX_NESTING + 1),
    ],
)
def test_toml_nested_too_deeply_is_one_user_error(text):
    with pytest.raises(UserError, match="f.toml: nested deeper than 32 levels"):
        parse_toml(text, "f.toml")


def test_toml_and_json_integers_are_limited_and_named():
    with pytest.raises(UserError, match=r"f.toml: an integer of more than 30 digits"):
        parse_toml("[bench]\nk_h = " + "1" * 5001, "f.toml")  # Python's int() refuses > 4300 digits
    with pytest.raises(UserError, match=r"f.toml: bench.k_h: an integer of more than 30 digits"):
        parse_toml("[bench]\nk_h = " + "1" * 400, "f.toml")
    with pytest.raises(UserError, match=r"f.json: pid.P: an integer of more than 30 digits"):
        parse_json('{"pid": {"P": ' + "9" * 5001 + "}}", "f.json")
    with pytest.raises(UserError, match="f.json: nested deeper than 32 levels"):
        parse_json("[" * 100000 + "]" * 100000, "f.json")
    # what remsa-tune writes reads back unchanged
    assert parse_toml(P.dumps_params(P.nominal()), "n.toml")["drive"] == {"i_rated": 70.0}
    assert parse_json('{"seed": 9223372036854775807, "x": [[1.5]]}', "ok.json") == {"seed": 2**63 - 1, "x": [[1.5]]}


def test_deep_files_on_the_command_line_give_no_traceback(tmp_path):
    """As a real process: params --override, campaign --dry-run and run --tuning with files nested
    5000 deep, and a tuning with a 5001-digit gain: one line, exit 2, no RecursionError."""
    deep_toml = tmp_path / "deep.toml"
    deep_toml.write_text("[verify]\nseeds = " + "[" * 5000 + "]" * 5000 + "\n", encoding="utf-8")
    deep_json = tmp_path / "deep.json"
    deep_json.write_text("{" + '"a": {' * 5000 + "}" * 5001, encoding="utf-8")
    for argv in (
        ["params", "--override", deep_toml],
        ["campaign", deep_toml, "--dry-run", "--out", tmp_path / "c"],
        ["run", "--tuning", deep_json, "--interface", "virtual", "--log", tmp_path / "r" / "run.blf"],
    ):
        r = subprocess.run([sys.executable, "-m", "remsa_tune.cli", *map(str, argv)], capture_output=True, text=True, check=False)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.splitlines() == [r.stderr.strip()] and "nested deeper than 32 levels" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deep.json", "deep.toml"]


# ------------------------------------------------------------------ the drive's rating


def test_the_drive_rating_is_stated_once_and_within_the_dbc():
    """data/nominal.toml states the rating (70 A); it is within what DRIVE_CMD carries, and a file
    that does not state one gets exactly that range, never more."""
    nom = P.nominal()
    sig = database().get_message_by_name("DRIVE_CMD").get_signal_by_name("DRV_Current")
    assert nom.drive.i_rated == 70.0 <= P.drive_cmd_range_A() == min(-sig.minimum, sig.maximum) == 81.88
    assert nom.bench.i_sat <= nom.drive.i_rated
    assert P.DriveParams().i_rated == P.drive_cmd_range_A()


def test_the_watchdog_current_limit_is_bounded_by_the_rating_not_by_i_sat():
    nom = P.nominal()
    assert Limits().checked(nom).current_fault_A == nom.drive.i_rated  # no longer 3 x i_sat
    lowered = nom.replace(i_sat=12.0)  # a lower i_sat keeps the rating's limit
    assert Limits().checked(lowered).current_fault_A == 70.0
    with pytest.raises(UserError, match=r"current_fault_A 100.0: must be a number in \(0, 70\] A \(at most the drive's rating"):
        Limits(current_fault_A=100.0).checked(nom)
    for raised in (nom.replace(i_sat=1000.0), nom.replace(i_sat=1000.0, **{"drive.i_rated": 81.88})):
        with pytest.raises(UserError, match=r"bench.i_sat = 1000 A is above the drive's rating") as exc:
            Limits().checked(raised)  # run, sweep, codegen and the campaign all check their limits so
        assert exc.value.fields == ()  # a parameter: from a file or --set, no one flag
    with pytest.raises(UserError, match=r"drive.i_rated = 100.0 A is above what the DRIVE_CMD frame carries \(±81.88 A"):
        Limits().checked(nom.replace(**{"drive.i_rated": 100}))


def test_simulation_alone_may_still_lift_i_sat():
    """An ideal, unlimited drive remains a simulation setting (linear studies): only the bus refuses it."""
    assert P.nominal().replace(i_sat=1e9).bench.i_sat == 1e9


# ------------------------------------------------------------------ the frames and the bus


def test_the_loop_on_the_bus_is_checked_with_busload_s_own_figures():
    """At 4 kHz the rig loop's schedule is busload's (77.7 % worst case at 1 Mbit/s); at 10 kHz it is
    refused with the figure the same bus_load computes, and at 500 kbit/s too."""
    assert check_loop_on_bus(2.5e-4, 0.0, {})["load_pct"] == pytest.approx(bus_load()["load_pct"]) == pytest.approx(77.7)
    fast = {n: (1 if n in ("SENSOR", "DRIVE_CMD") else cycle_ticks(n, 1e-4)) for n in SCHEDULE}
    figure = bus_load(Ts=1e-4, schedule=fast)["load_pct"]
    assert figure > 190
    with pytest.raises(UserError, match=rf"controller.Ts = 0.0001 s: the loop's bus load would be {figure:.1f} % of classic CAN 1 Mbit/s"):
        check_loop_on_bus(1e-4, 0.0, {})
    with pytest.raises(UserError, match=r"155.4 % of classic CAN 0.5 Mbit/s"):
        check_loop_on_bus(2.5e-4, 0.0, {"bitrate": 500000})
    # on CAN FD the load is fine, and the DBC's cycle time still refuses a loop faster than 250 us
    with pytest.raises(UserError, match=r"send SENSOR frames every 200 us, faster than the DBC's cycle time of 250 us"):
        check_loop_on_bus(2e-4, 0.0, {"bitrate": 1e6, "fd": True, "data_bitrate": 8e6})


def test_c_em_is_checked_against_the_remsa_cmd_range():
    rem = database().get_message_by_name("REMSA_CMD").get_signal_by_name("REM_Damping")
    assert check_loop_on_bus(2.5e-4, rem.maximum, {})  # 6553.5: the frame's top, carried exactly
    for c in (10000.0, -1.0, math.nan):
        with pytest.raises(UserError, match=r"outside the REMSA_CMD frame's range \[0, 6553.5\] N\*s/m") as exc:
            check_loop_on_bus(2.5e-4, c, {})
        assert exc.value.fields == ("c_em_N_s_m",)


def test_a_sweep_over_can_with_a_too_fast_loop_is_refused(tmp_path, capsys):
    f = tmp_path / "fast.toml"
    f.write_text(P.dumps_params(P.nominal().replace(Ts=1e-4)), encoding="utf-8")
    code, out, err = run_cli(capsys, "sweep", "--params", f, "--interface", "virtual", "--out", tmp_path / "s.csv")
    assert_one_line_error(code, err, "controller.Ts = 0.0001 s", "bus load", "above 80 %")
    assert out == "" and not (tmp_path / "s.csv").exists()


# ------------------------------------------------------------------ header values checked like options


def _recording(tmp_path, kind: str, c_em: str):
    from remsa_tune.resources import data_path

    src = data_path("sweep_cold.csv.gz")
    if kind == "csv":
        import gzip

        f = tmp_path / "rec.csv"
        f.write_text(f"# c_em_N_s_m = {c_em}\n" + gzip.open(src, "rt", encoding="utf-8").read(), encoding="utf-8")
        return f
    import pyarrow as pa
    import pyarrow.parquet as pq

    df = pd.read_csv(src, comment="#")
    f = tmp_path / "rec.parquet"
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata({"c_em_N_s_m": c_em}), f)
    return f


@pytest.mark.parametrize("kind", ["csv", "parquet"])
def test_a_header_damping_is_checked_as_the_option_is(tmp_path, capsys, kind):
    """c_em_N_s_m = -5 in a CSV comment or in Parquet metadata is refused, as --cem -1 is."""
    rec = _recording(tmp_path, kind, "-5")
    code, _, err = run_cli(capsys, "identify", rec, "--cem", "-1", "--out", tmp_path / "o1", "--quiet")
    assert_one_line_error(code, err, "--cem -1", ">= 0")
    code, _, err = run_cli(capsys, "identify", rec, "--out", tmp_path / "o2", "--quiet")
    assert_one_line_error(code, err, rec.name, "c_em_N_s_m = -5 in its header", ">= 0")
    for v in ("nan", "1e300"):
        from remsa_tune.identify.data import load_sweep

        sw = load_sweep(_recording(tmp_path, kind, v), Ts=2.5e-4, i_sat=70.0)
        with pytest.raises(UserError, match=f"c_em_N_s_m = {v} in its header"):
            sw.c_em_N_s_m  # noqa: B018 - the property checks
    assert not any(p.is_file() for d in ("o1", "o2") for p in (tmp_path / d).rglob("*"))


# ------------------------------------------------------------------ memory and the plan's estimate


def test_simulate_estimates_memory_before_allocating(tmp_path, capsys):
    """Ts = 1e-7 for 20 s is 2e8 steps: refused with its estimate before any array exists (skipped on
    a machine that really has the ~78 GiB it would take)."""
    need = 2e8 * S.DOUBLES_PER_STEP * 8
    avail = S.available_memory_bytes()
    if avail is None or need <= S.MEMORY_SHARE * avail:
        pytest.skip(f"this machine has {avail} bytes available: the 20 s run would fit")
    code, out, err = run_cli(capsys, "simulate", "--set", "Ts=1e-7", "--duration", "20", "--out", tmp_path / "o")
    line = assert_one_line_error(code, err, "--duration 20 s at Ts = 1e-07 s", "200,000,000 steps", f"{need / 2**30:.3g} GiB")
    assert "MemoryError" not in line and not (tmp_path / "o").exists()
    assert S.check_memory(80_000, S.DOUBLES_PER_STEP, "20 s at 4 kHz") == 80_000 * S.DOUBLES_PER_STEP * 8  # the default fits


def test_the_dry_run_predicts_a_long_run_from_its_first_seconds(tmp_path, capsys):
    """A 3600 s verification run is predicted from PLAN_PREDICT_S of its own scenario: exactly the
    figures of that short simulation, so the plan of 100 such runs takes seconds, not hours."""
    from remsa_tune.campaign import Campaign, load_campaign
    from remsa_tune.tuning import Tuning

    f = tmp_path / "c.toml"
    f.write_text('[bench]\ninterface = "virtual"\n[verify]\ncems = [500.0]\nseeds = [3]\nduration_s = 3600.0\n', encoding="utf-8")
    code, out, _ = run_cli(capsys, "campaign", f, "--out", tmp_path / "c", "--dry-run", "--json")
    assert code == 0
    row = next(r for r in json.loads(out)["plan"] if r["stage"].startswith("verify-"))
    camp = Campaign(load_campaign(f), tmp_path / "c")
    st = next(s for s in camp.stages if s.name.startswith("verify-"))
    sc = camp._verify_scenario(st)
    assert sc.duration_s == 3600.0 and Campaign.PLAN_PREDICT_S < 10
    start = camp.spec.start_params()
    m = S.simulate(
        start, dataclasses.replace(sc, duration_s=Campaign.PLAN_PREDICT_S), Tuning.from_params(start, "mf", scheduled=True)
    ).metrics
    assert row["predicted_rms_current_A"] == m["rms_current_A"] and row["predicted_peak_current_A"] == m["peak_current_A"]


# ------------------------------------------------------------------ inclusive bounds


def test_one_tick_is_inside_the_watchdog_ranges_it_states():
    """--overrun-ms says 0.25..100: one tick (0.25 ms) is accepted, as the watchdog's ramp of one tick."""
    Ts = P.nominal().controller.Ts
    wd = Watchdog(overrun_late_s=0.25 / 1e3, overrun_misses=1, ramp_s=Ts).checked(Ts)
    assert wd.overrun_late_s == Ts == wd.ramp_s
    with pytest.raises(UserError, match=r"watchdog overrun_late_s 0.0002: must be a number in \[0.00025, 0.1\] s"):
        Watchdog(overrun_late_s=0.2e-3).checked(Ts)
    with pytest.raises(UserError, match=r"lockstep_timeout_s 0: must be a number in \(0, 600\] s"):
        Watchdog(lockstep_timeout_s=0).checked(Ts)


def test_run_accepts_overrun_ms_at_one_tick(tmp_path, capsys):
    from remsa_tune.tuning import Tuning

    Tuning.from_params(P.nominal()).write(tmp_path / "t.json")
    argv = ["run", "--tuning", tmp_path / "t.json", "--interface", "virtual", "--duration", "0.05", "--overrun-ms", "0.25"]
    code, out, err = run_cli(capsys, *argv, "--log", tmp_path / "r" / "run.blf", "--build", tmp_path / "b", "--json")
    assert code == 0, err
    ev = json.loads((tmp_path / "r" / "run.events.json").read_text(encoding="utf-8"))
    assert ev["reason"] == "completed", ev.get("reason")
