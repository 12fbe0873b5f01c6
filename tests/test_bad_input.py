"""Bad input, table-driven, over every command: one line on stderr naming what and where, exit 2,
no traceback, nothing written.

Each case is (command line, needles): the command runs in-process through ``cli.main`` (fast);
a few run as real subprocesses to prove that no traceback reaches a terminal. Files are built
per test in a temporary folder: ``{d}`` in an argument is that folder, ``{p:NAME}`` a parameter
file with one defect, ``{t:NAME}`` a tuning file with one defect.

Rig-loop faults and sweep-file loader cases live beside their code (tests/test_rig.py,
tests/test_identify.py).
"""

from __future__ import annotations

import copy
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from remsa_tune import params as P
from remsa_tune.tuning import Tuning

from conftest import nominal_tables, run_cli, toml_text

# ------------------------------------------------------------------ defective files


def _set(group, key, value):
    def f(t):
        t[group][key] = value

    return f


def _del(group, key):
    def f(t):
        del t[group][key]

    return f


#: parameter-file defects: name -> (mutation of the nominal tables or raw text, needles in the message)
PARAM_DEFECTS = {
    "unknown_table": (lambda t: t.update(foo={"a": 1.0}), ["unknown key 'foo'"]),
    "unknown_key": (_set("bench", "k_hh", 1.0), ["unknown key 'bench.k_hh'"]),
    "missing_key": (_del("bench", "k_h"), ["missing key 'bench.k_h'"]),
    "string_value": (_set("bench", "k_h", "stiff"), ["bench.k_h", "must be a number"]),
    "bool_value": (_set("controller", "P", True), ["controller.P", "must be a number"]),
    "nan_value": (_set("bench", "c_h", float("nan")), ["bench.c_h", "finite"]),
    "inf_value": (_set("quarter_car", "k_u", float("inf")), ["quarter_car.k_u", "finite"]),
    "negative_mass": (_set("quarter_car", "m_s", -416.5), ["quarter_car.m_s", "> 0"]),
    "zero_Ts": (_set("controller", "Ts", 0.0), ["controller.Ts", "> 0"]),
    "overflow_k_h": (_set("bench", "k_h", 1e300), ["bench.k_h", "implausible"]),
    "huge_k_h": (_set("bench", "k_h", 1e30), ["bench.k_h", "implausible"]),
    "tiny_mass": (_set("bench", "m_p", 1e-12), ["bench.m_p", "implausible"]),
    "huge_Ts": (_set("controller", "Ts", 5.0), ["controller.Ts", "implausible"]),
    "half_switch": (_set("compensation", "dist_observer", 0.5), ["compensation.dist_observer = 0.5", "0 (off) or 1 (on)"]),
    "group_not_table": (lambda t: t.update(bench=5.0), ["'bench' must be a table"]),
    "not_toml": ("[bench\nk_h = = 3\n", ["not valid TOML"]),
    "latin1_byte": (b"[bench]\nk_h = 1.695e13 # \xe9\n", ["cannot read parameter file"]),
    "empty_file": ("", ["missing key"]),
    # limits on what a file may hold (docs/limits.md): nesting depth and integer size
    "deep_nesting": ("[bench]\nk_h = " + "[" * 5000 + "]" * 5000 + "\n", ["nested deeper than 32 levels"]),
    "deep_dotted_key": (".".join(["bench"] * 5000) + " = 1\n", ["nested deeper than 32 levels"]),
    "int_5001_digits": ("[bench]\nk_h = " + "1" * 5001 + "\n", ["integer of more than 30 digits"]),
}

TUNING_DEFECTS = {
    "unknown_top_key": (lambda d: d.update(pidd={}), ["unknown key 'pidd'"]),
    "unknown_pid_key": (lambda d: d["pid"].update(Q=1.0), ["unknown key 'pid.Q'"]),
    "unknown_gp_key": (lambda d: d["gp"].update(shceduled=True), ["unknown key 'gp.shceduled'"]),
    "unknown_model_key": (lambda d: d["gp"]["params"].update(k_hh=1.0), ["unknown key 'gp.params.k_hh'"]),
    "missing_pid_key": (lambda d: d["pid"].pop("P"), ["missing key 'P'"]),
    "string_gain": (lambda d: d["pid"].update(P="3"), ["'P' must be a finite number"]),
    "negative_gain": (lambda d: d["pid"].update(P=-3.0), ["controller.P", ">= 0"]),
    "overflow_model": (lambda d: d["gp"]["params"].update(k_h=1e300), ["bench.k_h", "implausible"]),
    "wrong_format": (lambda d: d.update(format="remsa-tune tuning 0"), ["not a remsa-tune tuning file"]),
    "scheduled_not_bool": (lambda d: d["gp"].update(scheduled="yes"), ["gp.scheduled must be true or false"]),
    "negative_gp_cem": (lambda d: d["gp"].update(c_em_N_s_m=-5.0), ["gp.c_em_N_s_m", ">= 0"]),
    "friction_key": (lambda d: d["gp"].update(friction_damping_N_s_m={"abc": 1.0}), ["friction_damping_N_s_m"]),
    "unknown_compensation": (lambda d: d.update(compensation="pid"), ["compensation 'pid' unknown"]),
    "missing_gd": (lambda d: d.pop("gd"), ["missing table 'gd'"]),
    "not_json": ("{not json", ["not a readable JSON tuning file"]),
    "json_list": ("[1, 2]", ["not a remsa-tune tuning file"]),
    "deep_json": ("[" * 100000 + "]" * 100000, ["nested deeper than 32 levels"]),
    "int_5001_digits": (None, ["pid.P", "integer of more than 30 digits"]),  # text: see _tuning_file
    # valid JSON, wrong shape: the loads and road codegen's deployment gate runs
    "scenario_load_text": (lambda d: d.update(scenarios={"c_em_N_s_m": ["a"]}), ["scenarios.c_em_N_s_m = 'a'", "must be a number"]),
    "scenario_loads_text": (lambda d: d.update(scenarios={"c_em_N_s_m": "abc"}), ["scenarios.c_em_N_s_m must be a list"]),
    "scenario_load_huge": (lambda d: d.update(scenarios={"c_em_N_s_m": [1e308]}), ["scenarios.c_em_N_s_m = 1e+308", "1e+06"]),
    "scenario_speed_text": (lambda d: d.update(scenarios={"speed_kmh": "fast"}), ["scenarios.speed_kmh = 'fast'"]),
    "scenario_road_class": (lambda d: d.update(scenarios={"road_class": "Z"}), ["scenarios.road_class 'Z'"]),
}

#: campaign-file defects: name -> (file text, needles); each is refused when the file is read, before anything moves
CAMPAIGN_DEFECTS = {
    "repeats_float": ("[[sweeps]]\nrepeats = 1.5\n", ["sweeps[0]: 'repeats' = 1.5 is not a valid int"]),
    "repeats_huge": ("[[sweeps]]\nrepeats = 100000000\n", ["1 <= repeats <= 100"]),
    "sweep_duration_huge": ("[[sweeps]]\nduration_s = 1e308\n", ["sweeps[0]", "duration_s <= 3600 s"]),
    "sweep_load_huge": ("[[sweeps]]\nc_em_N_s_m = 1e308\n", ["sweeps[0].c_em_N_s_m = 1e+308"]),
    "tune_load_huge": ("[tune]\ncems = [1e308]\n", ["tune.cems must list loads", "1e+06"]),
    "tune_seeds_float": ("[tune]\nseeds = 2.7\n", ["[tune]: 'seeds' = 2.7 is not a valid int"]),
    "tune_seeds_huge": ("[tune]\nseeds = 1000000000\n", ["[tune] needs 1 <= seeds <= 100"]),
    "tune_delay_negative": ("[tune]\ndelay_margin_ms = -1.0\n", ["0 <= delay_margin_ms"]),
    "tune_rms_zero": ("[tune]\nrms_max_A = 0.0\n", ["0 < rms_max_A"]),
    "verify_seed_float": ("[verify]\nseeds = [1.5]\n", ["[verify]: 'seeds' = [1.5] is not a valid list"]),
    "verify_road_class": ("[verify]\nroad_class = 'Z'\n", ["verify.road_class 'Z'"]),
    "verify_speed_zero": ("[verify]\nspeed_kmh = 0.0\n", ["verify.speed_kmh = 0.0"]),
    "identify_free_unknown": ("[identify]\nfree = ['k_hh']\n", ["identify.free 'k_hh'", "not a bench or REmSA parameter"]),
    "identify_free_empty": ("[identify]\nfree = []\n", ["identify.free must name at least one"]),
    "identify_free_numbers": ("[identify]\nfree = [1, 2]\n", ["'free' = [1, 2] is not a valid list"]),
    "identify_free_vehicle": ("[identify]\nfree = ['m_s']\n", ["identify.free 'm_s'"]),
    "interface_unknown": ("[bench]\ninterface = 'frobcan'\n", ["bench.interface 'frobcan' unknown"]),
    "interface_empty": ("[bench]\ninterface = ''\n", ["bench.interface '' unknown"]),
    "bitrate_negative": ("[bench]\nbitrate = -1\n", ["bench.bitrate = -1"]),
    "deep_nesting": ("[verify]\nseeds = " + "[" * 5000 + "]" * 5000 + "\n", ["nested deeper than 32 levels"]),
    "int_5001_digits": ("[verify]\nseeds = [" + "1" * 5001 + "]\n", ["integer of more than 30 digits"]),
}


def _param_file(d: Path, name: str) -> Path:
    defect, _ = PARAM_DEFECTS[name]
    f = d / f"params_{name}.toml"
    if isinstance(defect, bytes):
        f.write_bytes(defect)
    elif isinstance(defect, str):
        f.write_text(defect, encoding="utf-8")
    else:
        t = nominal_tables()
        t.pop("meta", None)
        defect(t)
        f.write_text(toml_text(t), encoding="utf-8")
    return f


def _tuning_file(d: Path, name: str) -> Path:
    defect, _ = TUNING_DEFECTS[name]
    f = d / f"tuning_{name}.json"
    if isinstance(defect, str):
        f.write_text(defect, encoding="utf-8")
    elif defect is None:  # json cannot write an integer of 5001 digits: splice it into the text
        f.write_text(_good_tuning_text(d).replace('"P": 3.0', '"P": ' + "1" * 5001, 1), encoding="utf-8")
    else:
        good = d / "tuning_good.json"
        if not good.exists():
            Tuning.from_params(P.nominal()).write(good)
        t = copy.deepcopy(json.loads(good.read_text(encoding="utf-8")))
        defect(t)
        f.write_text(json.dumps(t), encoding="utf-8")
    return f


def _good_tuning_text(d: Path) -> str:
    good = d / "tuning_good.json"
    if not good.exists():
        Tuning.from_params(P.nominal()).write(good)
    text = good.read_text(encoding="utf-8")
    assert '"P": 3.0' in text
    return text


def _campaign_file(d: Path, name: str) -> Path:
    f = d / f"campaign_{name}.toml"
    f.write_text(CAMPAIGN_DEFECTS[name][0], encoding="utf-8")
    return f


#: files beside a CAN log that monitor reads: name -> (files written into {d}/mon/, needles)
MONITOR_DEFECTS = {
    "table_latin1": ({"run.csv": b"theta_ref_deg,theta_meas_deg\n1,\xe9\n"}, ["run.csv", "signal table", "not readable"]),
    "table_columns": ({"run.csv": b"a,b\n1,2\n"}, ["run.csv", "no column 'theta_ref_deg'"]),
    "table_binary": ({"run.csv": bytes(range(256)) * 8}, ["run.csv", "signal table"]),
    "events_not_json": ({"run.events.json": b"{"}, ["run.events.json", "not readable JSON"]),
    "events_list": ({"run.events.json": b"[]"}, ["run.events.json", "not a JSON object"]),
    "events_fifo": ({"run.events.json": None}, ["run.events.json", "not a regular file"]),
    "table_fifo": ({"run.csv": None}, ["run.csv", "not a regular file"]),
}


def _monitor_log(d: Path, name: str) -> Path:
    """A CAN log (its content is not reached) with one damaged companion file (None: a FIFO)."""
    m = d / f"mon_{name}"
    m.mkdir()
    (m / "run.blf").write_bytes(b"")
    for f, content in MONITOR_DEFECTS[name][0].items():
        if content is None:
            os.mkfifo(m / f)
        else:
            (m / f).write_bytes(content)
    return m / "run.blf"


def _expand(arg: str, d: Path) -> str:
    if arg.startswith("{p:"):
        return str(_param_file(d, arg[3:-1]))
    if arg.startswith("{t:"):
        return str(_tuning_file(d, arg[3:-1]))
    if arg.startswith("{c:"):
        return str(_campaign_file(d, arg[3:-1]))
    if arg.startswith("{m:"):
        return str(_monitor_log(d, arg[3:-1]))
    return arg.replace("{d}", str(d))


# ------------------------------------------------------------------ the table

SIM = ("simulate", "--duration", "0.5")
CASES: list[tuple[str, tuple, list[str]]] = []


def case(cid: str, argv: tuple, *needles: str) -> None:
    CASES.append((cid, argv, list(needles)))


# parameter files through every command that takes --params (they fail before any work)
for name, (_, needles) in PARAM_DEFECTS.items():
    case(f"params-{name}", ("params", "--params", f"{{p:{name}}}"), f"params_{name}.toml", *needles)
for name in ("overflow_k_h", "missing_key", "not_toml", "latin1_byte", "negative_mass", "unknown_key"):
    needles = PARAM_DEFECTS[name][1]
    for cmd in (
        SIM,
        ("analyse",),
        ("capability", "--classes", "A", "--speeds", "10"),
        ("optimise", "--robust"),
        ("identify", "{d}/none.csv"),
        ("demo",),
        ("run", "--tuning", "{d}/none.json"),
    ):
        out = ("--log", "{d}/out/run.blf") if cmd[0] == "run" else ("--out", "{d}/out")
        case(f"{cmd[0]}-params-{name}", (*cmd, "--params", f"{{p:{name}}}", *out), f"params_{name}.toml", *needles)
    if name != "missing_key":  # an override file may hold any subset
        case(f"params-override-{name}", ("params", "--override", f"{{p:{name}}}"), f"params_{name}.toml", *needles)
    case(f"sweep-truth-{name}", ("sweep", "--truth", f"{{p:{name}}}", "--out", "{d}/s.csv"), f"params_{name}.toml", *needles)
    case(f"twin-truth-{name}", ("twin", "--interface", "virtual", "--truth", f"{{p:{name}}}"), f"params_{name}.toml", *needles)
case("params-missing-file", ("params", "--params", "{d}/nope.toml"), "nope.toml", "not found")
case("params-folder-as-file", ("params", "--params", "{d}"), "is a folder, not a parameter file")
case("override-missing-file", ("params", "--override", "{d}/nope.toml"), "nope.toml", "not found")

# --set, on several commands
SET_DEFECTS = {
    "k_h=stiff": ["--set k_h=stiff", "not a number"],
    "k_h": ["--set k_h", "expected name=value"],
    "kh=1": ["--set", "unknown parameter 'kh'"],
    "k_h=1e300": ["--set", "bench.k_h", "implausible"],
    "k_h=-1": ["--set", "bench.k_h", "> 0"],
    "Ts=0": ["--set", "controller.Ts", "> 0"],
    "k_h=nan": ["--set", "bench.k_h", "finite"],
    "k_h=inf": ["--set", "bench.k_h", "finite"],
    "bench.nope=1": ["--set", "unknown parameter 'bench.nope'"],
    "m_s=1e12": ["--set", "quarter_car.m_s"],
}
for item, needles in SET_DEFECTS.items():
    case(f"params-set-{item}", ("params", "--set", item), *needles)
for item in ("k_h=1e300", "kh=1", "Ts=0"):
    for cmd in (SIM, ("analyse",), ("codegen", "{d}/tuning_good.json"), ("capability",)):
        case(f"{cmd[0]}-set-{item}", (*cmd, "--set", item, "--out", "{d}/out"), *SET_DEFECTS[item])
case("sweep-set-oil-temp", ("sweep", "--set", "twin.oil_temp_C=1e9", "--out", "{d}/s.csv"), "twin.oil_temp_C", "implausible")
case("sweep-set-unknown", ("sweep", "--set", "twin.oil=1", "--out", "{d}/s.csv"), "unknown parameter 'twin.oil'")
case("twin-set-unknown", ("twin", "--interface", "virtual", "--set", "nope=1"), "unknown parameter 'nope'")

# scenario values of simulate (and of run, which shares the Scenario)
SCENARIO_DEFECTS = {
    ("--duration", "1e7"): ["--duration", "3600"],
    ("--duration", "0"): ["--duration", "> 0"],
    ("--duration", "-1"): ["--duration"],
    ("--duration", "nan"): ["--duration"],
    ("--duration", "inf"): ["--duration"],
    ("--duration", "0.0001"): ["--duration", "two samples"],
    ("--seed=-1",): ["--seed -1", "0 to 2**63-1"],
    ("--seed", "18446744073709551616"): ["--seed"],
    ("--cem", "-1"): ["--cem -1", ">= 0"],
    ("--cem", "nan"): ["--cem nan"],
    ("--cem", "inf"): ["--cem inf"],
    ("--cem", "1e9"): ["--cem", "1e+06"],
    ("--speed-kmh", "0"): ["--speed-kmh", ">= 1"],
    ("--speed-kmh", "-5"): ["--speed-kmh"],
    ("--speed-kmh", "nan"): ["--speed-kmh"],
    ("--speed-kmh", "1e4"): ["--speed-kmh", "400"],
    ("--road-class", "Z"): ["--road-class 'Z'", "A-H"],
    ("--road-class", ""): ["--road-class"],
    ("--road-class", "AB"): ["--road-class 'AB'"],
}
for argv, needles in SCENARIO_DEFECTS.items():
    case(f"simulate{''.join(argv)}", (*SIM, *argv, "--out", "{d}/out"), *needles)
for argv in (("--duration", "1e7"), ("--seed=-1",), ("--cem", "-1"), ("--road-class", "Z")):
    case(
        f"run{''.join(argv)}",
        ("run", "--tuning", "{d}/tuning_good.json", "--interface", "virtual", *argv, "--log", "{d}/out/run.blf"),
        *SCENARIO_DEFECTS[argv],
    )
for argv, needles in {
    ("--sensor-noise", "-1", "0"): ["--sensor-noise -1"],
    ("--sensor-noise", "0", "-1"): ["--sensor-noise"],
    ("--sensor-noise", "nan", "0"): ["--sensor-noise nan"],
    ("--sensor-noise", "100", "0"): ["--sensor-noise"],
    ("--noise-seed=-1",): ["--noise-seed -1", ">= 0"],  # as run, sweep and twin say it
    ("--noise-seed", "18446744073709551616"): ["--noise-seed"],
}.items():
    case(f"simulate{''.join(argv)}", (*SIM, *argv, "--out", "{d}/out"), *needles)

# options argparse refuses: one line too, naming the option and the command
for cmd, argv, needles in (
    ("simulate", ("--cem", "abc"), ["simulate: argument --cem", "invalid float value"]),
    ("simulate", ("--compensation", "pid"), ["--compensation", "invalid choice"]),
    ("simulate", ("--road-convention", "matlab"), ["--road-convention", "invalid choice"]),
    ("simulate", ("--format", "xlsx"), ["--format", "invalid choice"]),
    ("simulate", ("--seed", "1.5"), ["--seed", "invalid int value"]),
    ("simulate", ("--sensor-noise", "1"), ["--sensor-noise", "expected 2 arguments"]),
    ("simulate", ("--frobnicate",), ["unrecognized arguments: --frobnicate"]),
    ("analyse", ("--cem",), ["--cem", "expected at least one argument"]),
    ("optimise", ("--objective", "best"), ["--objective", "invalid choice"]),
    ("capability", ("--speeds", "fast"), ["--speeds", "invalid float value"]),
    ("codegen", (), ["codegen", "required: TUNING"]),
    ("run", (), ["run", "--tuning"]),
    ("twin", (), ["twin", "--interface"]),
    ("identify", (), ["identify", "SWEEP"]),
    ("busload", ("--bitrate", "fast"), ["--bitrate", "invalid float value"]),
    ("frobnicate", (), ["invalid choice: 'frobnicate'"]),
):
    case(f"argparse-{cmd}-{'-'.join(argv) or 'none'}", (cmd, *argv), *needles)
case("argparse-no-command", (), "required: COMMAND")

# tuning files through every command that reads one
for name, (_, needles) in TUNING_DEFECTS.items():
    case(f"simulate-tuning-{name}", (*SIM, "--tuning", f"{{t:{name}}}", "--out", "{d}/out"), f"tuning_{name}.json", *needles)
for name in ("unknown_top_key", "overflow_model", "not_json", "unknown_pid_key"):
    needles = TUNING_DEFECTS[name][1]
    for cmd in (("analyse", "--tuning"), ("capability", "--tuning"), ("codegen",), ("run", "--interface", "virtual", "--tuning")):
        case(
            f"{cmd[0]}-tuning-{name}",
            (*cmd, f"{{t:{name}}}", "--out" if cmd[0] != "run" else "--log", "{d}/out/x"),
            f"tuning_{name}.json",
            *needles,
        )
for cmd in (("simulate", "--tuning"), ("analyse", "--tuning"), ("codegen",), ("run", "--interface", "virtual", "--tuning")):
    case(f"{cmd[0]}-tuning-missing", (*cmd, "{d}/none.json"), "none.json", "tuning file not found")

# values each command checks itself
for cmd, argv, needles in (
    ("analyse", ("--cem", "-1"), ["--cem -1", ">= 0"]),
    ("analyse", ("--cem", "nan"), ["--cem nan"]),
    ("capability", ("--classes", "Z"), ["--road-class Z"]),
    ("capability", ("--speeds", "0"), ["--speeds 0", "> 0"]),
    ("capability", ("--speeds", "-10"), ["--speeds -10"]),
    ("capability", ("--cem", "-1"), ["--cem -1"]),
    ("optimise", ("--robust", "--cem", "-5"), ["--cem -5"]),
    ("optimise", ("--robust", "--seeds", "0"), ["--seeds 0"]),
    ("optimise", ("--robust", "--rms-ratio", "0"), ["--rms-ratio 0"]),
    ("optimise", ("--robust", "--truth", "{d}/none.toml"), ["none.toml", "not found"]),
    ("identify", ("{d}/none.csv", "--fix", "k_hh"), ["--fix k_hh", "not a free parameter"]),
    ("identify", ("{d}/none.csv", "--bound", "k_h=1:"), ["--bound k_h=1:", "NAME=LO:HI"]),
    ("identify", ("{d}/none.csv", "--bound", "k_h"), ["--bound k_h", "NAME=LO:HI"]),
    ("identify", ("{d}/none.csv", "--bound", "m_s=1:2"), ["--bound m_s", "not a free parameter"]),
    ("identify", ("{d}/none.csv", "--truth", "{d}/none.toml"), ["none.toml", "not found"]),
    ("busload", ("--bitrate", "0"), ["--bitrate"]),
    ("busload", ("--bitrate", "-1"), ["--bitrate"]),
    ("sweep", ("--truth", "{d}/none.toml", "--out", "{d}/s.csv"), ["none.toml", "not found"]),
    ("sweep", ("--seed=-1", "--out", "{d}/s.csv"), ["--seed -1", ">= 0"]),
    ("sweep", ("--duration", "1e7", "--out", "{d}/s.csv"), ["--duration 1e+07", "3600 s"]),
    ("twin", ("--interface", "virtual", "--seed=-1"), ["--seed -1"]),
    ("analyse", ("--cem", "1e30"), ["--cem 1e+30", "1e+06"]),
    ("capability", ("--speeds", "1e9"), ["--speeds 1e+09", "400 km/h"]),
    ("capability", ("--max-saturated-pct", "nan"), ["--max-saturated-pct nan"]),
    ("capability", ("--max-saturated-pct", "101"), ["--max-saturated-pct 101"]),
    ("optimise", ("--robust", "--min-damping", "nan"), ["--min-damping nan"]),
    ("optimise", ("--robust", "--min-damping", "1.5"), ["--min-damping 1.5"]),
    ("optimise", ("--robust", "--speed-kmh", "0"), ["--speed-kmh 0"]),
    ("optimise", ("--robust", "--rms-ratio", "inf"), ["--rms-ratio inf"]),
    ("twin", ("--interface", "virtual", "--truth", "{d}/none.toml"), ["none.toml", "not found"]),
):
    case(
        f"{cmd}-{'-'.join(a.replace('{d}/', '') for a in argv)}",
        (cmd, *argv, *(("--out", "{d}/out") if cmd in ("analyse", "capability", "identify") else ())),
        *needles,
    )

# extreme values of the bus, real-time, codegen, twin, sweep and monitor options
for argv, needles in {
    ("busload", "--bitrate", "1e308"): ["--bitrate 1e+308", "at most 1e+06 bit/s"],
    ("busload", "--bitrate", "2e6"): ["--bitrate 2e+06"],
    ("busload", "--fd", "--data-bitrate", "inf"): ["--data-bitrate inf"],
    ("busload", "--fd", "--data-bitrate", "1e308"): ["--data-bitrate 1e+308", "2e+07"],
    # the hostile pass (experiments/hostile_pass.py): a data bit rate given without --fd was not read
    ("busload", "--data-bitrate", "nan"): ["--data-bitrate nan"],
    ("busload", "--data-bitrate", "-1"): ["--data-bitrate -1"],
    ("rtcheck", "--seconds", "1e-9"): ["--seconds 1e-09", "0.1 to 60 s"],
    ("rtcheck", "--work-us", "nan"): ["--work-us nan"],
    ("rtcheck", "--work-us", "-1"): ["--work-us -1", "one tick (250 us)"],
    ("rtcheck", "--work-us", "1e9"): ["--work-us 1e+09"],
    ("codegen", "{d}/tuning_good.json", "--cem", "nan"): ["--cem nan"],
    ("codegen", "{d}/tuning_good.json", "--cem", "inf"): ["--cem inf"],
    ("codegen", "{d}/tuning_good.json", "--cem", "1e308"): ["--cem 1e+308", "1e+06"],
    ("twin", "--interface", "virtual", "--max-seconds", "nan"): ["--max-seconds nan", "(0, 604800] s"],
    ("twin", "--interface", "virtual", "--max-seconds", "1e30"): ["--max-seconds 1e+30", "a week at most"],
    ("twin", "--interface", "virtual", "--max-seconds", "-1"): ["--max-seconds -1"],
    ("twin", "--interface", "virtual", "--max-seconds", "0"): ["--max-seconds 0"],
    ("twin", "--interface", "virtual", "--max-seconds", "inf"): ["--max-seconds inf"],
    ("twin", "--interface", "frobcan"): ["--interface 'frobcan'", "python-can knows no such bus"],
    ("sweep", "--cem", "1e308", "--out", "{d}/s.csv"): ["--cem 1e+308", "1e+06"],
    ("sweep", "--amplitude-deg", "0", "--out", "{d}/s.csv"): ["--amplitude-deg 0"],
    ("sweep", "--out", "{d}/s.txt"): ["--out", "s.txt", ".csv or .csv.gz"],
    ("sweep", "--interface", "virtual", "--bitrate", "-1", "--out", "{d}/s.csv"): ["--bitrate -1"],
    ("sweep", "--interface", "frobcan", "--out", "{d}/s.csv"): ["--interface 'frobcan'"],
    ("sweep", "--interface", "virtual", "--log", "{d}/out/r.blf.gz", "--out", "{d}/s.csv"): ["--log", "r.blf.gz", "compress it after"],
    ("sweep", "--interface", "virtual", "--log", "{d}/out/r.parquet", "--out", "{d}/s.csv"): ["--log", "r.parquet", "by its extension"],
    ("sweep", "--interface", "virtual", "--log", "{d}/out/run", "--out", "{d}/s.csv"): ["--log", "run: a CAN log is"],
    ("run", "--tuning", "{d}/tuning_good.json", "--interface", "virtual", "--log", "{d}/out/r.parquet"): ["--log", "r.parquet"],
    ("run", "--tuning", "{d}/tuning_good.json", "--interface", "virtual", "--bitrate", "-1", "--log", "{d}/out/r.blf"): ["--bitrate -1"],
    ("optimise", "--robust", "--seeds", "1000000000"): ["--seeds 1000000000", "1 to 100"],
    ("optimise", "--robust", "--sensor-noise", "nan", "0"): ["--sensor-noise nan"],
    ("optimise", "--robust", "--sensor-noise", "0", "-1"): ["--sensor-noise -1"],
    ("monitor", "{d}/none.blf", "--speed", "1e-300"): ["--speed 1e-300", "0.01 to 10000"],
    ("monitor", "{d}/none.blf", "--speed", "nan"): ["--speed nan"],
    ("monitor", "{d}/tuning_good.json", "--port", "70000", "--exit-at-end"): ["--port 70000", "0..65535"],
}.items():
    case("-".join(a.replace("{d}/", "").replace("/", "_") for a in argv), argv, *needles)

# files that are not regular files: a FIFO blocks its reader forever, /dev/zero never ends
for kind in ("fifo", "zero"):
    what = "not a regular file"
    for cmd in (
        ("params", "--params"),
        ("params", "--override"),
        ("simulate", "--tuning"),
        ("codegen",),
        ("identify",),
        ("campaign",),
        ("monitor",),
        ("twin", "--interface", "virtual", "--truth"),
        ("sweep", "--out", "{d}/s.csv", "--truth"),
    ):
        case(f"{cmd[0]}-{cmd[-1].lstrip('-')}-{kind}", (*cmd, f"{{d}}/{kind}"), kind, what)

# an empty path (an unset shell variable) is refused, never read as the current folder
for cmd in (
    ("simulate", "--out"),
    ("codegen", "{d}/tuning_good.json", "--out"),
    ("params", "--params"),
    ("params", "--override"),
    ("analyse", "--tuning"),
    ("run", "--tuning", "{d}/tuning_good.json", "--interface", "virtual", "--log"),
    ("sweep", "--out"),
    ("identify",),
    ("codegen",),
    ("campaign",),
    ("monitor",),
    ("optimise", "--out"),
):
    case(f"{cmd[0]}-{cmd[-1].lstrip('-') if cmd[-1].startswith('-') else 'file'}-empty-path", (*cmd, ""), "an empty path")

# campaign files, refused when read (before anything moves), and the run logs monitor replays
for name, (_, needles) in CAMPAIGN_DEFECTS.items():
    case(f"campaign-{name}", ("campaign", f"{{c:{name}}}", "--out", "{d}/out"), f"campaign_{name}.toml", *needles)
for name, (_, needles) in MONITOR_DEFECTS.items():
    case(f"monitor-{name}", ("monitor", f"{{m:{name}}}", "--port", "0", "--exit-at-end"), *needles)

# outputs that cannot be written
case("simulate-out-is-a-file", (*SIM, "--out", "{d}/tuning_good.json"), "tuning_good.json", "not a folder")
case("analyse-out-is-a-file", ("analyse", "--out", "{d}/tuning_good.json"), "not a folder")
case("capability-out-is-a-file", ("capability", "--classes", "A", "--speeds", "10", "--out", "{d}/tuning_good.json"), "not a folder")
case("simulate-out-dev-full", (*SIM, "--out", "/dev/full"), "/dev/full", "not a folder")
case("optimise-out-is-a-folder", ("optimise", "--robust", "--out", "{d}"), "is a folder")
# code for a target is generated only from what optimise wrote (as run verifies): an edited gain is refused
case(
    "codegen-edited-tuning", ("codegen", "{d}/tuning_edited.json", "--out", "{d}/out"), "tuning_edited.json", "does not match the contents"
)
case("codegen-tuning-without-digest", ("codegen", "{d}/tuning_nodigest.json", "--out", "{d}/out"), "tuning_nodigest.json", "no digest")
# every command that builds or simulates a tuning's controller verifies its digest, as codegen and run do (issue 20)
for _cmd in (SIM, ("analyse",), ("capability", "--classes", "A", "--speeds", "30")):
    case(
        f"{_cmd[0]}-edited-tuning",
        (*_cmd, "--tuning", "{d}/tuning_edited.json", "--out", "{d}/out"),
        "tuning_edited.json: digest",
        "does not match the contents",
    )
    case(f"{_cmd[0]}-tuning-without-digest", (*_cmd, "--tuning", "{d}/tuning_nodigest.json", "--out", "{d}/out"), "no digest")
# a dry run checks the scheduler it would use, as the run does; an empty --map or --reference is refused, never skipped
for _s in ("", "bogus"):
    case(
        f"campaign-dry-run-scheduler-{_s or 'empty'}",
        ("campaign", "{d}/campaign_good.toml", "--dry-run", "--out", "{d}/out", "--scheduler", _s),
        f"--scheduler '{_s}': not 'local', 'synchronous' or a Dask address tcp://HOST:PORT",
    )
# a bare name too long for the file system is not looked up as a built-in file (os.stat's ENAMETOOLONG): one line
case("simulate-params-name-too-long", (*SIM, "--params", "x" * 5000, "--out", "{d}/out"), "cannot read parameter file (File name too long)")
case("identify-map-empty", ("identify", "{d}/none.csv", "--map", ""), "argument --map: an empty value")
case("identify-reference-empty", ("identify", "{d}/none.csv", "--reference", " "), "argument --reference: an empty value")
for _opt in ("--free", "--fix"):
    case(f"identify{_opt}-empty", ("identify", "{d}/none.csv", _opt, ""), f"argument {_opt}: an empty value")
# a --reference table is checked before any work, whether or not the recordings are CAN logs (which read it)
case("identify-reference-not-found", ("identify", "{d}/none.csv", "--reference", "{d}/nosuch"), "--reference", "table not found")
case("identify-reference-a-folder", ("identify", "{d}/none.csv", "--reference", "{d}"), "--reference", "is a folder")
case("simulate-speed-1e-300", (*SIM, "--speed-kmh", "1e-300", "--out", "{d}/out"), "--speed-kmh", ">= 1")

# settings beyond what the hardware and the frames carry (issue 20; docs/limits.md)
RUN = ("run", "--tuning", "{d}/tuning_good.json", "--interface", "virtual", "--log", "{d}/out/run.blf")
case("run-i_sat-beyond-rating", (*RUN, "--set", "i_sat=1000", "--plant-differs", "--force"), "bench.i_sat = 1000 A", "drive.i_rated = 70 A")
case("run-rating-below-i_sat", (*RUN, "--set", "drive.i_rated=50"), "bench.i_sat = 70 A", "drive.i_rated = 50 A")
case("run-rating-beyond-dbc", (*RUN, "--set", "drive.i_rated=1000", "--force"), "drive.i_rated = 1000.0 A", "DRIVE_CMD")
case(
    "codegen-i_sat-beyond-rating",
    ("codegen", "{d}/tuning_good.json", "--set", "i_sat=1000", "--plant-differs", "--out", "{d}/out"),
    "bench.i_sat",
)
case("run-cem-beyond-remsa-cmd", (*RUN, "--cem", "10000"), "--cem 10000", "REMSA_CMD", "[0, 6553.5] N*s/m")
case("sweep-cem-beyond-remsa-cmd", ("sweep", "--interface", "virtual", "--cem", "7000", "--out", "{d}/s.csv"), "--cem 7000", "REMSA_CMD")
case(
    "run-Ts-1e-4-bus-load",
    (*RUN, "--set", "Ts=1e-4", "--plant-differs"),
    "controller.Ts = 0.0001 s",
    "bus load would be 191.7 %",
    "above 80 %",
)
case("run-bitrate-500k-bus-load", (*RUN, "--bitrate", "500000"), "155.4 % of classic CAN 0.5 Mbit/s")
case("sweep-memory-3600s", ("sweep", "--set", "Ts=1e-7", "--duration", "3600", "--out", "{d}/s.csv"), "--duration 3600", "GiB")
case("simulate-memory-3600s", ("simulate", "--set", "Ts=1e-7", "--duration", "3600", "--out", "{d}/out"), "--duration 3600", "GiB")
case("params-override-deep", ("params", "--override", "{p:deep_nesting}"), "params_deep_nesting.toml", "nested deeper")
case("params-override-5001-digits", ("params", "--override", "{p:int_5001_digits}"), "params_int_5001_digits.toml", "30 digits")
case("campaign-dry-run-deep", ("campaign", "{c:deep_nesting}", "--dry-run"), "campaign_deep_nesting.toml", "nested deeper")
for _name in ("deep_json", "int_5001_digits"):
    case(f"run-tuning-{_name}", (*RUN[:1], "--interface", "virtual", "--tuning", f"{{t:{_name}}}", *RUN[-2:]), f"tuning_{_name}.json")
case("sweep-amplitude-nan", ("sweep", "--amplitude-deg", "nan", "--out", "{d}/s.csv"), "--amplitude-deg nan", "(0, 10] deg")
case("run-overrun-below-one-tick", (*RUN, "--overrun-ms", "0.2"), "--overrun-ms 0.2", "0.25..100 ms")


@pytest.fixture
def folder(tmp_path):
    Tuning.from_params(P.nominal()).write(tmp_path / "tuning_good.json")
    t = json.loads((tmp_path / "tuning_good.json").read_text(encoding="utf-8"))
    (tmp_path / "tuning_edited.json").write_text(json.dumps({**t, "pid": {**t["pid"], "P": 30.0}}), encoding="utf-8")
    (tmp_path / "tuning_nodigest.json").write_text(json.dumps({k: v for k, v in t.items() if k != "digest"}), encoding="utf-8")
    (tmp_path / "campaign_good.toml").write_text("[[sweeps]]\nduration_s = 2\n", encoding="utf-8")
    os.mkfifo(tmp_path / "fifo")  # a reader that opens it blocks until a writer comes
    (tmp_path / "zero").symlink_to("/dev/zero")  # endless
    return tmp_path


def test_there_are_enough_cases():
    """The table covers every command at least once, with well over 100 cases."""
    assert len(CASES) >= 150, len(CASES)
    assert len({c[0] for c in CASES}) == len(CASES), "case ids must be unique"
    commands = {argv[0] for _, argv, _ in CASES if argv}
    assert commands >= {
        "demo",
        "analyse",
        "simulate",
        "sweep",
        "identify",
        "optimise",
        "capability",
        "codegen",
        "busload",
        "run",
        "twin",
        "params",
    }, commands


@pytest.mark.parametrize("cid, argv, needles", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2(capsys, folder, cid, argv, needles):
    """Exit 2, exactly one stderr line 'remsa-tune: error: ...' naming what and where, no traceback, no stdout,
    and no output folder left behind."""
    args = [_expand(a, folder) for a in argv]
    before = {p.name for p in folder.iterdir()}
    code, out, err = run_cli(capsys, *args)
    assert code == 2, (code, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("remsa-tune: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert out == ""
    made = {p.name for p in folder.iterdir()} - before
    assert made <= {"out"}, made
    assert not (folder / "out").exists() or not any((folder / "out").iterdir()), list((folder / "out").iterdir())


# ------------------------------------------------------------------ unwritable and full disks


def _can_mount() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("mount") is not None


@pytest.fixture
def small_disk(tmp_path):
    """A 64 kB tmpfs (root only): a disk that fills up in the middle of a write."""
    if not _can_mount():
        pytest.skip("needs root to mount a small tmpfs")
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True, check=False).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True, check=False)


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder nobody can write to: a read-only tmpfs as root (root ignores mode bits), else mode 0555."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if (
        _can_mount()
        and not subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)], capture_output=True, check=False).returncode
    ):
        yield ro
        subprocess.run(["umount", "-l", str(ro)], capture_output=True, check=False)
        return
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        pytest.skip("root without mount: no read-only folder to test with")
    ro.chmod(0o555)
    yield ro
    ro.chmod(0o755)


def test_full_disk_gives_one_line_and_no_truncated_file(capsys, small_disk):
    """simulate onto a disk that fills up: exit 2, one line naming the file and the full disk, and no
    file (neither the final name nor a temporary one) left behind."""
    code, _out, err = run_cli(capsys, *SIM, "--out", small_disk)
    assert code == 2 and "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and "no space left" in lines[0] and str(small_disk) in lines[0], err
    assert list(small_disk.iterdir()) == []


def test_sweep_onto_a_full_disk_leaves_nothing_behind(capsys, small_disk):
    """sweep (the offline twin) onto a disk that fills up: one line naming the file and the full disk,
    exit 2, and neither the sweep nor its temporary file left on the disk."""
    code, _out, err = run_cli(capsys, "sweep", "--duration", "1", "--out", small_disk / "s.csv")
    assert code == 2 and "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and "no space left" in lines[0] and str(small_disk / "s.csv") in lines[0], err
    assert list(small_disk.iterdir()) == []


def test_codegen_onto_a_full_disk_names_the_build_folder(capsys, folder, small_disk):
    """codegen onto a disk that fills up: one line naming the build folder and the full disk, exit 2,
    and no manifest (the build is marked incomplete)."""
    code, _out, err = run_cli(capsys, "codegen", folder / "tuning_good.json", "--out", small_disk / "build")
    assert code == 2 and "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and f"{small_disk / 'build'}: cannot write the codegen build (no space left" in lines[0], err
    assert not (small_disk / "build" / "manifest.json").exists()
    # the hostile pass: the sources written before the disk filled up were left behind; a new build leaves nothing
    assert list((small_disk / "build").iterdir()) == []


def test_params_write_to_full_disk_keeps_nothing_half_written(nominal, small_disk):
    """write_params onto a full disk raises one UserError; no partial file remains."""
    from remsa_tune.errors import UserError

    big = nominal.replace()
    (small_disk / "filler").write_bytes(b"x" * 60_000)
    with pytest.raises(UserError, match="no space left"):
        P.write_params(big, small_disk / "p.toml", meta={"note": "x" * 10_000})
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


@pytest.mark.parametrize(
    "argv", [SIM, ("analyse", "--cem", "0"), ("capability", "--classes", "A", "--speeds", "10")], ids=["simulate", "analyse", "capability"]
)
@pytest.mark.parametrize("sub", ["x", ""], ids=["new-subfolder", "the-folder"])
def test_read_only_output_folder_is_one_line_exit_2(capsys, read_only_dir, argv, sub):
    """Outputs into a read-only folder (or a new folder inside one): one line naming it, exit 2."""
    code, _out, err = run_cli(capsys, *argv, "--out", read_only_dir / sub if sub else read_only_dir)
    assert code == 2 and "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and str(read_only_dir) in lines[0], err


# ------------------------------------------------------------------ real processes: no traceback on a terminal


@pytest.mark.parametrize(
    "argv, needle",
    [
        (("simulate", "--duration", "1e7"), "--duration"),
        (("simulate", "--set", "k_h=1e300"), "bench.k_h"),
        (("simulate", "--seed=-1"), "--seed"),
        (("params", "--params", "/nonexistent/p.toml"), "not found"),
        (("simulate", "--cem", "abc"), "--cem"),
    ],
)
def test_subprocess_bad_input_has_no_traceback(tmp_path, argv, needle):
    """The installed entry point, as a user runs it: exit 2, one line, no traceback."""
    extra = ("--out", str(tmp_path / "o")) if argv[0] == "simulate" else ()
    r = subprocess.run(
        [sys.executable, "-m", "remsa_tune.cli", *argv, *extra], capture_output=True, text=True, timeout=120, cwd=tmp_path, check=False
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1 and needle in r.stderr, r.stderr
    assert r.stdout == ""


# ------------------------------------------------------------------ Dask schedulers that do not behave


@pytest.fixture
def http_port():
    """A loopback port that answers HTTP (not the Dask protocol)."""
    import http.server
    import threading

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv.server_address[1]
    srv.shutdown()
    srv.server_close()


def test_scheduler_port_that_answers_http_does_not_hang(http_port, monkeypatch):
    """A --scheduler address where an HTTP server listens: one UserError naming the scheduler within the
    connect timeout, instead of waiting forever for a Dask handshake."""
    import time

    from remsa_tune.errors import UserError
    from remsa_tune.optimise import scenarios

    monkeypatch.setattr(scenarios, "CONNECT_TIMEOUT_S", 2.0)
    t0 = time.perf_counter()
    with pytest.raises(UserError, match=f"scheduler tcp://127.0.0.1:{http_port}: no Dask scheduler answered") as exc:
        scenarios.run_cases([], scheduler=f"tcp://127.0.0.1:{http_port}", progress=False)
    assert exc.value.fields == ("scheduler",)
    assert time.perf_counter() - t0 < 30  # bounded (2 s asked); not a timing target, a hang detector


def test_scheduler_without_workers_says_it_waits_and_gives_up(nominal, caplog):
    """A real scheduler with no worker: a warning that it waits for one, then a UserError after the bound."""
    from distributed import LocalCluster

    from remsa_tune.errors import UserError
    from remsa_tune.optimise.scenarios import Case, run_cases
    from remsa_tune.sim.simulate import Scenario

    lg = logging.getLogger("remsa_tune")
    lg.addHandler(caplog.handler)
    with LocalCluster(
        n_workers=0, processes=False, protocol="tcp", host="127.0.0.1", dashboard_address=None, scheduler_kwargs={"dashboard": False}
    ) as cluster:
        try:
            with pytest.raises(UserError, match="no worker joined within 2 s"):
                run_cases(
                    [Case(nominal, None, Scenario(duration_s=0.1))], scheduler=cluster.scheduler_address, progress=False, worker_wait_s=2.0
                )
        finally:
            lg.removeHandler(caplog.handler)
    assert any("has no workers yet: waiting up to 2 s" in r.getMessage() for r in caplog.records)


# ------------------------------------------------------------------ partial and corrupt codegen builds


@pytest.fixture(scope="module")
def good_build(tmp_path_factory):
    """One real codegen build (gcc) of the nominal tuning, and that tuning file."""
    from remsa_tune.codegen.build import generate

    d = tmp_path_factory.mktemp("build")
    tuning = Tuning.from_params(P.nominal())
    tuning.write(d / "tuning.json")
    generate(tuning, P.nominal(), d / "build")
    return d


def _truncate(f: Path) -> None:
    f.write_bytes(f.read_bytes()[:1000])


#: rig/workflow.prepare_step parses manifest.json itself (json.loads, man.get) before RtStep.from_build
#: checks it; it should call codegen.binding.check_build(folder). Until then a malformed manifest is a
#: traceback (strict: this fails loudly once fixed, so the mark can go).


@pytest.mark.parametrize(
    "damage, needles",
    [
        (lambda b: _truncate(b / "libremsa_rt.so"), ["corrupt codegen build", "libremsa_rt.so"]),
        (lambda b: (b / "remsa_rt_data.c").write_text("/* edited */\n"), ["corrupt codegen build", "remsa_rt_data.c"]),
        (lambda b: (b / "libremsa_rt.so").unlink(), ["partial codegen build", "libremsa_rt.so is missing"]),
        (lambda b: (b / "manifest.json").write_text("{", encoding="utf-8"), ["not a remsa-tune codegen build"]),
        (lambda b: (b / "manifest.json").write_text("[]", encoding="utf-8"), ["not a remsa-tune codegen manifest"]),
        (lambda b: (b / "manifest.json").write_text('{"function": "x"}', encoding="utf-8"), ["needs function"]),
    ],
    ids=["truncated-library", "edited-source", "missing-library", "manifest-not-json", "manifest-list", "manifest-incomplete"],
)
def test_run_refuses_a_partial_or_corrupt_build(capsys, tmp_path, good_build, damage, needles):
    """run --build on a damaged build: one line naming the folder and the damage, exit 2, no log written."""
    build = tmp_path / "build"
    shutil.copytree(good_build / "build", build)
    damage(build)
    code, out, err = run_cli(
        capsys,
        "run",
        "--tuning",
        good_build / "tuning.json",
        "--interface",
        "virtual",
        "--build",
        build,
        "--duration",
        "0.1",
        "--log",
        tmp_path / "log" / "run.blf",
    )
    assert code == 2 and out == "" and "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and str(build) in lines[0], err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not (tmp_path / "log").exists()


# ------------------------------------------------------------------ found by the hostile pass (experiments/hostile_pass.py)


@pytest.mark.parametrize(
    "text",
    [
        "<html><body>404 Not Found</body></html>\n",  # no section header: configparser quotes the file on 3 lines
        None,  # the EDS cut in the middle of an entry: configparser lists the bad lines on lines of their own
    ],
    ids=["html", "truncated"],
)
def test_a_broken_eds_is_one_line(capsys, tmp_path, text):
    from remsa_tune.resources import data_path

    eds = tmp_path / "drive.eds"
    good = data_path("remsa_drive.eds").read_text(encoding="utf-8")
    eds.write_text(text if text is not None else good[: len(good) // 3].rsplit("=", 1)[0], encoding="utf-8")
    tuning = Tuning.from_params(P.nominal(), "mf", scheduled=True).write(tmp_path / "tuning.json")
    code, _, err = run_cli(
        capsys, "run", "--tuning", tuning, "--interface", "virtual", "--transport", "canopen", "--eds", eds, "--log", tmp_path / "r.blf"
    )
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"remsa-tune: error: EDS file {eds}: not a readable EDS file"), err
    assert not (tmp_path / "r.blf").exists()


@pytest.mark.parametrize("kind", ["fifo", "dev_zero"])
def test_a_road_file_that_never_ends_is_refused(tmp_path, kind):
    """simulate --road FIFO (nobody writes) or a link to /dev/zero: refused in one line, not read for ever.
    (A subprocess with a time-out: the old code hung here.)"""
    road = tmp_path / "road.csv"
    os.mkfifo(road) if kind == "fifo" else road.symlink_to("/dev/zero")
    r = subprocess.run(
        [sys.executable, "-m", "remsa_tune.cli", "simulate", "--duration", "0.2", "--road", str(road), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = r.stderr.splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "is not a regular file" in lines[0] and str(road) in lines[0], r.stderr
    assert not (tmp_path / "o").exists()
