"""The rig: codegen of the real-time step, the DBC and its codecs, bus load, the rig loop on the twin
(lockstep equivalence with simulate, logs, watchdog faults, Ctrl-C, arming) and the multi-process twin."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import can
import casadi as ca
import numpy as np
import pandas as pd
import pytest

from remsa_tune import params as P
from remsa_tune.cli import main
from remsa_tune.codegen.binding import RtStep
from remsa_tune.codegen.build import CFLAGS, rt_tick
from remsa_tune.models import road
from remsa_tune.models.hil import hil_model
from remsa_tune.params import Params
from remsa_tune.rig.can_io import FAULTS, STATES, bus_load, classic_frame_bits, codecs, database
from remsa_tune.rig.loop import COLUMNS
from remsa_tune.rig.safety import EXIT_CODES, Limits, Watchdog
from remsa_tune.rig.twin_node import TwinFaults
from remsa_tune.rig.workflow import run_rig
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning, load_tuning

from conftest import assert_one_line_error, run_cli

DBC = str(Path(__file__).resolve().parents[1] / "data" / "remsa_rig.dbc")
SUMMARY = re.compile(r"^steps (\d+) checksum (\S+) ns_per_step (\S+)$")
RAMP_TICKS = round(Watchdog().ramp_s / P.nominal().controller.Ts)  # 200 ticks of the safe-stop ramp


# ---------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("rig")


@pytest.fixture(scope="module")
def tuning_file(rig_dir) -> Path:
    """The paper tuning with G_p scheduled on c_em, written without running the optimiser."""
    return Tuning.from_params(P.nominal(), "mf", scheduled=True).write(rig_dir / "tuning.json")


@pytest.fixture(scope="module")
def tuning(tuning_file) -> Tuning:
    return load_tuning(tuning_file)


@pytest.fixture(scope="module")
def codegen_run(rig_dir, tuning_file):
    """One `codegen tuning.json --out build --json`: (exit code, JSON, stderr, folder)."""
    out = rig_dir / "build"
    buf_out, buf_err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
        code = main(["codegen", str(tuning_file), "--out", str(out), "--json"])
    return code, buf_out.getvalue(), buf_err.getvalue(), out


@pytest.fixture(scope="module")
def build(codegen_run) -> Path:
    code, _, err, out = codegen_run
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def quiet_truth() -> Params:
    """The nominal plant as a twin without sensor noise or quantisation."""
    return dataclasses.replace(P.nominal(), twin=P.TwinParams(), sensors=P.SensorParams().scaled(0.0))


def _scenario(c_em: float = 0.0, duration_s: float = 2.0, seed: int = 0) -> Scenario:
    return Scenario(c_em_N_s_m=c_em, compensation="mf", road_convention="paper", duration_s=duration_s, seed=seed)


def _rig(tuning, build, folder: Path, name: str, sc: Scenario, **kw):
    """run_rig on the virtual bus (own channel) with the module's build; returns (result, log path)."""
    log = folder / f"{name}.blf"
    kw.setdefault("channel", f"remsa-test-{name}")
    return run_rig(tuning, P.nominal(), sc, log_path=log, build_dir=build, **kw), log


def _estop_after(operator, th, frame_id: int, n: int = 2000) -> None:
    """The operator's bus: after n frames of frame_id from the running loop (thread th), an ESTOP frame
    (source 4); th must end by it. The operator's bus is shut down."""
    try:
        seen, bound = 0, time.monotonic() + 60  # a bound, not a timing assertion
        while seen < n and time.monotonic() < bound:
            m = operator.recv(timeout=1.0)
            seen += m is not None and m.arbitration_id == frame_id
        assert seen == n
        estop = codecs()["ESTOP"]
        operator.send(can.Message(arbitration_id=estop.frame_id, data=estop.encode({"ESTOP_Source": 4}), is_extended_id=False))
        th.join(timeout=60)
    finally:
        operator.shutdown()
    assert not th.is_alive()


def _frames(blf: Path) -> list[tuple[str, dict]]:
    """Every frame of a BLF log decoded with cantools against data/remsa_rig.dbc, in log order."""
    import cantools

    db = cantools.database.load_file(DBC)
    with can.BLFReader(str(blf)) as reader:
        msgs = list(reader)
    return [
        (db.get_message_by_frame_id(m.arbitration_id).name, db.decode_message(m.arbitration_id, m.data, decode_choices=False)) for m in msgs
    ]


def _assert_safe_tail(frames, reason: str) -> list[float]:
    """The log ends in a safe state: STATUS stopping, the DRIVE_CMD ramp to exactly 0 A (STATUS stopping
    every 10 ms meanwhile), REmSA off, then STATUS safe (completed) or fault with the reason's code.
    Returns the ramp currents. The rig's SENSOR frames received meanwhile are logged too (skipped here)."""
    frames = [(n, d) for n, d in frames if n != "SENSOR"]
    stop = min(i for i, (n, d) in enumerate(frames) if n == "STATUS" and d["ST_State"] == STATES["stopping"])
    code = FAULTS["none"] if reason == "completed" else FAULTS[reason]
    tail = frames[stop + 1 :]
    for n, d in [frames[stop], *tail[:-1]]:
        if n == "STATUS":
            assert d["ST_State"] == STATES["stopping"] and d["ST_Fault"] == code, d
    ramp = [d["DRV_Current"] for n, d in tail if n == "DRIVE_CMD"]
    assert len(ramp) == RAMP_TICKS + 1
    assert all(abs(b) <= abs(a) + 1e-12 for a, b in zip(ramp, ramp[1:])), ramp
    assert ramp[-1] == 0.0
    last_drive = max(i for i, (n, _) in enumerate(tail) if n == "DRIVE_CMD")
    after = tail[last_drive + 1 :]
    assert [n for n, _ in after] == ["REMSA_CMD", "STATUS"]
    assert after[0][1]["REM_Enable"] == 0 and after[0][1]["REM_Damping"] == 0.0
    final = STATES["safe"] if reason == "completed" else STATES["fault"]
    assert after[1][1]["ST_State"] == final and after[1][1]["ST_Fault"] == code
    return ramp


def _assert_logs_complete(result, blf: Path) -> pd.DataFrame:
    """CSV, BLF and events JSON are there and readable; every recorded tick has its SENSOR frame."""
    assert result.files == {"can_log": str(blf), "table": str(blf.with_suffix(".csv")), "events": str(blf.with_suffix(".events.json"))}
    df = pd.read_csv(blf.with_suffix(".csv"))
    assert list(df.columns) == list(COLUMNS)
    assert len(df) > 10 and np.isfinite(df.to_numpy()).all()
    assert df["tick"].iloc[-1] < result.ticks
    frames = _frames(blf)
    assert sum(n == "SENSOR" for n, _ in frames) >= len(df)
    return df


def _events(blf: Path) -> dict:
    return json.loads(blf.with_suffix(".events.json").read_text())


# ---------------------------------------------------------------- 1. codegen


def test_codegen_writes_sources_library_program_and_manifest(codegen_run, tuning, build):
    """codegen writes the C sources, headers, libremsa_rt.so, the test program and manifest.json."""
    code, out, err, folder = codegen_run
    assert code == 0 and err == ""
    res = json.loads(out)
    fn = res["manifest"]["function"]
    assert fn == "rt_tick_mf"
    names = {p.name for p in folder.iterdir()}
    assert names == {
        f"{fn}.c",
        f"{fn}.h",
        "remsa_rt_data.c",
        "remsa_rt_data.h",
        "remsa_rt_test.c",
        "remsa_rt_test",
        "libremsa_rt.so",
        "manifest.json",
    }
    assert Path(res["library"]) == folder / "libremsa_rt.so" and Path(res["test_program"]) == folder / "remsa_rt_test"
    assert os.access(folder / "remsa_rt_test", os.X_OK)
    header = (folder / f"{fn}.h").read_text()
    assert f"int {fn}(const casadi_real** arg" in header and "int design_mf(" in header


def test_codegen_manifest_records_the_build(build, tuning):
    """manifest.json: tuning digest, the plant parameters, casadi version, compiler, cflags, matching file hashes."""
    man = json.loads((build / "manifest.json").read_text())
    assert man["tuning_digest"] == tuning.digest() and man["compensation"] == "mf" and man["scheduled"] is True
    assert man["parameters"] == dict(zip(Params.names(), tuning.plant(P.nominal()).vector()))
    assert man["casadi_version"] == ca.__version__
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    first = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    assert man["compiler"] == first
    assert man["cflags"] == list(CFLAGS)
    assert man["nx_rt"] == hil_model("mf").nx_rt and man["n_coeffs"] == hil_model("mf").n_coeffs
    on_disk = {p.name for p in build.iterdir() if p.name != "manifest.json"}
    assert set(man["files"]) == on_disk
    for name, digest in man["files"].items():
        assert hashlib.sha256((build / name).read_bytes()).hexdigest() == digest, name


def test_codegen_test_program_checksum_equals_the_casadi_step(build):
    """The generated test program prints `steps N checksum X ns_per_step Y`; X (the sum of the applied
    current over its pseudo-random input sequence) equals the same sequence through the CasADi model
    of the real-time step, with the build's own constants, to 1e-9."""
    from remsa_tune.codegen.build import rt_tick

    n = 3000
    r = subprocess.run([str(build / "remsa_rt_test"), str(n)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    m = SUMMARY.match(r.stdout.strip())
    assert m, r.stdout
    steps, checksum, ns = int(m.group(1)), float(m.group(2)), float(m.group(3))
    assert steps == n and math.isfinite(ns) and ns > 0  # present and parseable; no assertion on its size
    text = (build / "remsa_rt_data.c").read_text()
    const = {
        name: [float(v) for v in body.split(",") if v.strip()]
        for name, body in re.findall(r"const double (\w+)\[\d+\] = \{(.*?)\};", text, re.S)
    }
    header = (build / "remsa_rt_data.h").read_text()
    P0_PA = float(re.search(r"#define REMSA_RT_PRECHARGE_PA (\S+)", header).group(1))
    assert P0_PA == P.TwinParams().precharge_bar * 1e5  # the nominal parameters have no [twin]: its default
    man = json.loads((build / "manifest.json").read_text())
    fn = rt_tick(man["compensation"])
    mask = (1 << 64) - 1
    s, x, y0, total = 88172645463325252, np.zeros(fn.size1_in(0)), 0.0, 0.0
    for k in range(n):  # the test program's input sequence (xorshift64), step by step
        s ^= (s << 13) & mask
        s ^= s >> 7
        s ^= (s << 17) & mask
        wn = (s % 2000001) / 1000000.0 - 1.0
        meas = [0.5 * y0 * (k > 0), 0.0, P0_PA, P0_PA]  # the test program's readings: lines at the pre-charge
        xn, i_in, y, _ = fn(
            x, meas, wn, const["remsa_rt_scenario"], const["remsa_rt_theta"], const["remsa_rt_coeffs"], const["remsa_rt_limits"]
        )
        x, y0 = np.array(xn).ravel(), float(y[0])
        total += float(i_in)
    assert total != 0.0, "the step never moves: the build's road gain is 0"
    assert checksum == pytest.approx(total, rel=1e-9, abs=1e-9)


def test_codegen_refuses_a_non_empty_folder_without_force(build, tuning_file, capsys):
    """codegen into a non-empty --out without --force: exit 2, one line naming --force, files untouched."""
    before = {p.name: p.read_bytes() for p in build.iterdir()}
    code, out, err = run_cli(capsys, "codegen", tuning_file, "--out", build)
    assert_one_line_error(code, err, "--force")
    assert {p.name: p.read_bytes() for p in build.iterdir()} == before


def test_codegen_out_that_is_a_file_is_a_one_line_error(rig_dir, tuning_file, capsys):
    """codegen --out naming an existing file: exit 2 with one error line, not a NotADirectoryError traceback."""
    f = rig_dir / "not_a_folder"
    f.write_text("x")
    code, out, err = run_cli(capsys, "codegen", tuning_file, "--out", f)
    assert_one_line_error(code, err, str(f))


# ---------------------------------------------------------------- 2. compiled step == CasADi VM


def test_compiled_step_equals_the_casadi_function(build, tuning):
    """RtStep over 20,000 random inputs equals rt_tick('mf') in CasADi's VM: i_in, state, y and flags within 1e-9."""
    params = P.nominal()
    c_em = 1000.0
    theta = np.array(tuning.plant(params).vector())
    coeffs = np.array(hil_model("mf").design(tuning.model_params(params).vector())).ravel()
    b, om, scale = road.road_coefficients("B", 70.0, "paper", params.road.n0, params.road.n_min, params.controller.Ts)
    rt = RtStep.from_build(build, theta=theta, coeffs=coeffs)
    rt.set_scenario(c_em, b, om)
    lim = np.array(rt.limits[:])
    rng = np.random.default_rng(7)
    n = 20_000
    big = rng.random(n) < 0.3  # some angles beyond the 8 deg limit, most inside it
    meas = np.column_stack(
        [
            np.where(big, rng.uniform(-0.2, 0.2, n), rng.uniform(-3e-3, 3e-3, n)),
            rng.uniform(-2000, 2000, n),
            rng.uniform(1e5, 65e5, n),
            rng.uniform(1e5, 65e5, n),
        ]
    )
    w = rng.standard_normal(n) * scale
    X, XN, Y, FL, I = (np.empty((n, rt.nx)), np.empty((n, rt.nx)), np.empty((n, 5)), np.empty((n, 4)), np.empty(n))  # noqa: E741
    for k in range(n):
        X[k] = rt.x[:]
        I[k] = rt.step(*meas[k], w[k])
        XN[k], Y[k], FL[k] = rt.x[:], rt.y[:], rt.flags[:]
    assert np.array_equal(XN[:-1], X[1:])  # step() carries its state over
    tile = lambda v: np.tile(np.asarray(v, dtype=float), (n, 1)).T  # noqa: E731
    xn, i_in, y, fl = (
        np.array(a).T for a in rt_tick("mf").map(n)(X.T, meas.T, w[None, :], tile([c_em, b, om]), tile(theta), tile(coeffs), tile(lim))
    )
    assert np.max(np.abs(i_in.ravel() - I)) <= 1e-9
    assert np.max(np.abs(xn - XN)) <= 1e-9
    assert np.max(np.abs(y - Y)) <= 1e-9
    assert np.array_equal(fl, FL)
    assert 0 < FL[:, 0].mean() < 1 and 0 < np.mean(np.abs(I) < params.bench.i_sat) < 1  # both sides exercised


def test_from_build_loads_the_builds_own_constants(build, tuning):
    """RtStep.from_build without theta/coeffs holds the build's compensation coefficients (not zeros)."""
    params = P.nominal()
    expected = np.array(hil_model("mf").design(tuning.model_params(params).vector())).ravel()
    rt = RtStep.from_build(build)
    assert np.allclose(rt.theta[:], tuning.plant(params).vector())
    assert np.allclose(rt.coeffs[:], expected, rtol=1e-12, atol=0), "from_build leaves coeffs at 0"


# ---------------------------------------------------------------- 3. DBC and codecs


def _random_values(msg, rng) -> dict:
    """Random in-range physical values on the signal grid (one multiplexed branch chosen at random)."""
    mux = next((s for s in msg.signals if s.is_multiplexer), None)
    sel = int(rng.integers(0, 2)) if mux is not None else None
    vals = {}
    for s in msg.signals:
        if s.multiplexer_ids and sel not in s.multiplexer_ids:
            continue
        if s.is_multiplexer:
            vals[s.name] = sel
            continue
        lo, hi = round((s.minimum - s.offset) / s.scale), round((s.maximum - s.offset) / s.scale)
        q = int(rng.integers(lo, hi + 1))
        vals[s.name] = q if (s.scale == 1 and s.offset == 0) else q * s.scale + s.offset
    return vals


def _nibble_checksum(data: bytes, frame_id: int, start: int, width: int) -> int:
    """The DBC's checksum rule, written out independently: complement of (nibble sum + ID low byte) mod 2^width."""
    m = (1 << width) - 1
    raw = int.from_bytes(data, "little") & ~(m << start)
    s = (frame_id & 0xFF) + sum((raw >> (4 * k)) & 0xF for k in range(2 * len(data)))
    return m - (s % (m + 1))


@pytest.mark.parametrize("name", ["ESTOP", "DRIVE_CMD", "REMSA_CMD", "STATUS", "SENSOR"])
def test_frame_codec_agrees_with_cantools(name):
    """FrameCodec.encode -> cantools decode and cantools encode -> FrameCodec.decode agree on random in-range values."""
    import cantools

    db = cantools.database.load_file(DBC)
    msg = db.get_message_by_name(name)
    codec = codecs()[name]
    assert codec.frame_id == msg.frame_id and codec.length == msg.length
    ck = next((s for s in msg.signals if s.name.endswith("Checksum")), None)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    seen_sel = set()
    for _ in range(500):
        vals = _random_values(msg, rng)
        if "SNS_PressureSel" in vals:
            seen_sel.add(vals["SNS_PressureSel"])
        data = codec.encode(vals)
        got = db.decode_message(msg.frame_id, data, decode_choices=False)
        expect = dict(vals)
        if ck is not None:
            assert codec.checksum_ok(data)
            expect[ck.name] = (int.from_bytes(data, "little") >> ck.start) & ((1 << ck.length) - 1)
            if ck.length == 4:  # SENSOR: the documented nibble-sum rule, computed independently
                assert expect[ck.name] == _nibble_checksum(data, msg.frame_id, ck.start, ck.length)
        assert got.keys() == expect.keys()
        for k, v in expect.items():
            assert got[k] == pytest.approx(v, abs=1e-9), (k, got, expect)
        data2 = db.encode_message(msg.frame_id, got, strict=True)
        assert data2 == data
        back = codec.decode(data2)
        assert back.keys() == got.keys()
        for k, v in got.items():
            assert back[k] == pytest.approx(v, abs=1e-9), (k, back, got)
    if name == "SENSOR":
        assert seen_sel == {0, 1}  # both multiplexed branches, pressure A and B


def _flip_detection(name: str, frames: int = 50):
    """(bit positions whose single flip went undetected on some frame, double flips missed, double flips tried)."""
    import cantools

    db = cantools.database.load_file(DBC)
    codec = codecs()[name]
    rng = np.random.default_rng(3)
    nbits = 8 * codec.length
    missed = set()
    pairs_missed = pairs = 0
    for j in range(frames):
        data = codec.encode(_random_values(db.get_message_by_name(name), rng))
        raw = int.from_bytes(data, "little")
        assert codec.checksum_ok(data)
        for b in range(nbits):
            if codec.checksum_ok((raw ^ (1 << b)).to_bytes(codec.length, "little")):
                missed.add(b)
        if j < 5:
            for a, b in itertools.combinations(range(nbits), 2):
                pairs += 1
                pairs_missed += codec.checksum_ok((raw ^ (1 << a) ^ (1 << b)).to_bytes(codec.length, "little"))
    return missed, pairs_missed, pairs


def test_sensor_checksum_catches_every_single_bit_flip():
    """Every single-bit flip of a SENSOR payload (data, counter, checksum nibble) fails the 4-bit checksum."""
    missed, pairs_missed, pairs = _flip_detection("SENSOR")
    assert missed == set()
    # a nibble sum is not a CRC: two flips of the same bit position in different nibbles in opposite
    # directions cancel (about 15 % of double flips on random frames pass); most are still caught
    assert pairs_missed / pairs < 0.20


def test_drive_checksum_catches_every_single_bit_flip():
    """Every single-bit flip of a DRIVE_CMD payload fails its 2-bit checksum (incl. the current's sign bit 11)."""
    missed, _, _ = _flip_detection("DRIVE_CMD")
    assert missed == set(), f"undetected single-bit flips at bits {sorted(missed)} (nibble sum mod 4)"


# ---------------------------------------------------------------- 4. bus load


def test_busload_classic_1mbit_is_under_80_percent(capsys):
    """busload at classic 1 Mbit/s (worst-case stuffing): at most 80 %, accepted, exit 0."""
    code, out, err = run_cli(capsys, "busload", "--json")
    assert code == 0 and err == ""
    r = json.loads(out)
    assert r["load_pct"] <= 80.0 and r["accepted"] is True and r["fd"] is False
    assert {f["frame"] for f in r["frames"]} == {"SENSOR", "DRIVE_CMD", "STATUS", "REMSA_CMD"}
    assert r["load_pct"] == pytest.approx(sum(f["load_pct"] for f in r["frames"]))


def test_busload_500kbit_is_refused_unless_accepted(capsys):
    """busload at 500 kbit/s: above 80 % -> exit 2 with one stderr line; with --accept-overload exit 0
    (--force means overwrite only, and busload writes nothing)."""
    code, out, err = run_cli(capsys, "busload", "--bitrate", "500000")
    assert_one_line_error(code, err, "80 %", "--accept-overload")
    code, out, err = run_cli(capsys, "busload", "--bitrate", "500000", "--accept-overload", "--json")
    assert code == 0 and err == ""
    r = json.loads(out)
    assert r["load_pct"] > 80.0 and r["accepted"] is True


def test_busload_can_fd_is_lower_than_classic(capsys):
    """CAN FD at 1/5 Mbit/s loads the bus less than classic CAN at 1 Mbit/s."""
    code, out, _ = run_cli(capsys, "busload", "--fd", "--bitrate", "1e6", "--data-bitrate", "5e6", "--json")
    assert code == 0
    fd = json.loads(out)
    classic = bus_load(1e6)
    assert fd["fd"] is True and fd["load_pct"] < classic["load_pct"]
    for a, b in zip(fd["frames"], classic["frames"]):
        assert a["frame_us"] < b["frame_us"]


def test_two_8_byte_frames_per_tick_overload_1mbit():
    """Two 8-byte frames every 0.25 ms at 1 Mbit/s: 135 bits each worst case, over 80 % (computed from classic_frame_bits)."""
    assert classic_frame_bits(8, True) == 135 and classic_frame_bits(0, True) == 55  # textbook worst cases
    load = 2 * classic_frame_bits(8, True) / 1e6 / 2.5e-4
    assert load > 0.80
    # bus_load's schedule takes DBC message names only, and the DBC has no 8-byte frame
    assert max(m.length for m in database().messages) < 8


# ---------------------------------------------------------------- 5./6. lockstep on the twin


@pytest.fixture(scope="module")
def lockstep_runs(rig_dir, tuning, build, quiet_truth):
    """3 s lockstep runs on the noise-free twin at c_em 0 and 1500, with simulate on the same tuning and plant."""
    out = {}
    for c_em in (0.0, 1500.0):
        sc = _scenario(c_em, duration_s=3.0)
        res, log = _rig(tuning, build, rig_dir, f"lockstep{c_em:g}", sc, twin_truth=quiet_truth)
        out[c_em] = (res, log, simulate(P.nominal(), sc, tuning=tuning))
    return out


@pytest.mark.parametrize("c_em", [0.0, 1500.0])
def test_lockstep_rig_matches_simulate(lockstep_runs, c_em):
    """Lockstep rig loop on the noise-free twin: fit ratio within 0.5 points, RMS current within 5 % of simulate."""
    res, _, sim = lockstep_runs[c_em]
    assert res.reason == "completed" and res.exit_code == 0 and res.ticks == 12000
    assert res.summary["fit_ratio_pct"] == pytest.approx(sim.metrics["fit_ratio_pct"], abs=0.5)
    assert res.summary["rms_current_A"] == pytest.approx(sim.metrics["rms_current_A"], rel=0.05)


def test_blf_log_reproduces_the_csv(lockstep_runs):
    """The BLF decodes with cantools; its SENSOR angles and DRIVE_CMD currents are the CSV's columns; no frame lost."""
    res, log, _ = lockstep_runs[0.0]
    df = _assert_logs_complete(res, log)
    frames = _frames(log)
    assert len(df) == res.ticks
    sensors = [d for n, d in frames if n == "SENSOR"]
    assert len(sensors) >= res.ticks
    sensors = sensors[: res.ticks]
    assert [d["SNS_Counter"] for d in sensors] == [k % 16 for k in range(res.ticks)]  # none lost, none repeated
    assert [d["SNS_PressureSel"] for d in sensors] == [k % 2 for k in range(res.ticks)]  # A/B alternate
    angle = np.array([d["SNS_LeverAngle"] for d in sensors])
    assert np.max(np.abs(angle - df["theta_meas_deg"].to_numpy())) <= 0.0005 / 2 + 1e-9
    assert np.array_equal(df["sensor_counter"].to_numpy(), np.arange(res.ticks) % 16)
    stop = min(i for i, (n, d) in enumerate(frames) if n == "STATUS" and d["ST_State"] == STATES["stopping"])
    drive = [d["DRV_Current"] for n, d in frames[:stop] if n == "DRIVE_CMD"]
    assert len(drive) == res.ticks
    assert np.max(np.abs(np.array(drive) - df["i_in_A"].to_numpy())) <= 0.04 / 2 + 1e-9
    ev = _events(log)
    assert ev["reason"] == "completed" and ev["ticks"] == res.ticks and ev["safe_stop"]["ok"] is True


def test_completed_run_ends_safe_without_a_fault_code(lockstep_runs):
    """A completed run ends with STATUS stopping (fault none), the ramp to 0 A, REmSA off and STATUS safe (fault none)."""
    _, log, _ = lockstep_runs[0.0]
    _assert_safe_tail(_frames(log), "completed")


# ---------------------------------------------------------------- 7. faults and stops

FAULT_CASES = {
    "sensor_timeout": dict(twin_faults=TwinFaults(drop_after_s=0.5), watchdog=Watchdog(lockstep_timeout_s=0.2)),
    "stale_counter": dict(twin_faults=TwinFaults(freeze_counter_after_s=0.5)),
    "checksum": dict(twin_faults=TwinFaults(corrupt_checksum_after_s=0.5)),
    "angle_limit": dict(limits=Limits(angle_max_deg=0.2)),
    "pressure_limit": dict(limits=Limits(pressure_min_bar=17.5)),
    "current_limit": dict(limits=Limits(current_fault_A=5.0)),
    "interrupted": dict(interrupt_after_ticks=500),
}


@pytest.mark.parametrize("reason", list(FAULT_CASES))
def test_fault_ends_in_a_safe_state(rig_dir, tuning, build, reason):
    """A watchdog fault (or a stop request) ends with the ramp to 0 A, REmSA off, STATUS fault, the reason logged."""
    res, log = _rig(tuning, build, rig_dir, f"fault-{reason}", _scenario(duration_s=2.0), **FAULT_CASES[reason])
    assert res.reason == reason, res.summary["detail"]
    assert res.exit_code == EXIT_CODES[reason] == (130 if reason == "interrupted" else 3)
    assert 0 < res.ticks < 8000
    if reason in ("sensor_timeout", "stale_counter", "checksum"):
        assert 2000 <= res.ticks <= 2010  # the twin's fault starts at 0.5 s = tick 2000
    if reason == "interrupted":
        assert res.ticks == 500
    ev = _events(log)
    assert ev["reason"] == reason and ev["detail"] == res.summary["detail"] and ev["safe_stop"]["ok"] is True
    _assert_logs_complete(res, log)
    ramp = _assert_safe_tail(_frames(log), reason)
    assert abs(ramp[0]) <= abs(ev["safe_stop"]["ramp_from_A"]) + 0.02


def test_estop_frame_stops_the_run(rig_dir, tuning, build):
    """An ESTOP frame from a third node on the bus stops the run: reason estop, safe tail, exit code 3."""
    channel = "remsa-test-estop"
    operator = can.Bus(interface="virtual", channel=channel)
    drive_id, done = codecs()["DRIVE_CMD"].frame_id, {}

    def target():
        done["result"] = _rig(tuning, build, rig_dir, "estop", _scenario(duration_s=10.0), channel=channel)

    th = threading.Thread(target=target, daemon=True)
    th.start()
    _estop_after(operator, th, drive_id)
    res, log = done["result"]
    assert res.reason == "estop" and res.exit_code == 3 and 2000 <= res.ticks < 40000
    assert _events(log)["reason"] == "estop"
    _assert_logs_complete(res, log)
    frames = _frames(log)
    assert ("ESTOP", {"ESTOP_Source": 4}) in frames  # the received ESTOP is in the log
    _assert_safe_tail(frames, "estop")


def test_ctrl_c_of_the_cli_run_is_a_safe_stop(rig_dir, tuning_file, build):
    """SIGINT to `python -m remsa_tune.cli run` mid-run: exit 130, events say interrupted, the BLF ends with the ramp."""
    log = rig_dir / "ctrlc.blf"
    cmd = [
        sys.executable,
        "-m",
        "remsa_tune.cli",
        "run",
        "--tuning",
        str(tuning_file),
        "--interface",
        "virtual",
        "--duration",
        "30",
        "--log",
        str(log),
        "--build",
        str(build),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=rig_dir)
    try:
        bound = time.monotonic() + 60
        while not log.exists() and proc.poll() is None and time.monotonic() < bound:
            time.sleep(0.05)  # the loop has opened its log: it is running
        assert log.exists() and proc.poll() is None
        time.sleep(1.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    ev = _events(log)
    assert ev["reason"] == "interrupted" and ev["ticks"] < 120000
    frames = _frames(log)
    _assert_safe_tail(frames, "interrupted")
    # every value numeric (dtype=float refuses any text), also when the stop came before the first tick: a
    # header-only CSV, which pandas alone reads as object columns (np.isfinite: TypeError)
    df = pd.read_csv(log.with_suffix(".csv"), dtype=float)
    assert len(df) == ev["ticks"] and np.isfinite(df.to_numpy()).all()


# ---------------------------------------------------------------- 8. arming and configuration


def test_real_interface_needs_arm(tmp_path, tuning_file, capsys, monkeypatch):
    """run --interface socketcan without --arm: exit 2, one line about --arm, refused before any bus is opened."""
    monkeypatch.chdir(tmp_path)
    log = tmp_path / "x.blf"
    code, out, err = run_cli(
        capsys,
        "run",
        "--tuning",
        tuning_file,
        "--interface",
        "socketcan",
        "--channel",
        "remsa-no-such-can",
        "--duration",
        "1",
        "--log",
        log,
    )
    line = assert_one_line_error(code, err, "--arm")
    assert "cannot open" not in line  # refused by the arming rule, not by a failed open
    assert list(tmp_path.iterdir()) == []  # no log, table or events file claimed


def test_refused_run_leaves_no_output_folder(tmp_path, tuning_file, capsys, monkeypatch):
    """run refused for a missing --arm (no --log) creates nothing: no empty remsa-out/run-<time>/ folder."""
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(
        capsys, "run", "--tuning", tuning_file, "--interface", "socketcan", "--channel", "remsa-no-such-can", "--duration", "1"
    )
    assert_one_line_error(code, err, "--arm")
    assert list(tmp_path.iterdir()) == []


def test_run_with_a_build_of_another_compensation_is_a_one_line_error(rig_dir, build, capsys):
    """run --build with a build of another compensation (mf build, inverse tuning): exit 2, one line, no traceback."""
    inv = Tuning.from_params(P.nominal(), "inverse", scheduled=True).write(rig_dir / "tuning_inverse.json")
    log = rig_dir / "inverse.blf"
    code, out, err = run_cli(
        capsys,
        "run",
        "--tuning",
        inv,
        "--interface",
        "virtual",
        "--channel",
        "remsa-test-inv",
        "--duration",
        "0.25",
        "--log",
        log,
        "--build",
        build,
    )
    assert_one_line_error(code, err, str(build))


def test_configured_virtual_interface_starts_the_twin(rig_dir, tuning_file, build, capsys, monkeypatch):
    """run without --interface, python-can configured for virtual (CAN_INTERFACE): the in-process twin answers."""
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "remsa-test-configured")
    log = rig_dir / "configured.blf"
    code, out, err = run_cli(capsys, "run", "--tuning", tuning_file, "--duration", "0.25", "--log", log, "--build", build, "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["reason"] == "completed" and rep["warnings"] == [] and rep["saturated_pct"] == 0.0


def test_run_that_saturates_the_drive_warns_in_json_and_on_stderr(tmp_path, tuning_file, capsys):
    """A rig run with the drive at its limit more than 1 % of the time (i_sat lowered to 12 A: a plant that differs
    from the tuning's model, --override-gate past the gate): a 'warnings' entry in run --json and a
    'remsa-tune: warning:' line on stderr, as simulate gives."""
    argv = ["run", "--tuning", tuning_file, "--interface", "virtual", "--channel", "remsa-test-saturation", "--duration", "1"]
    argv += [
        "--set",
        "bench.i_sat=12",
        "--plant-differs",
        "--override-gate",
        "--log",
        tmp_path / "sat.blf",
        "--build",
        tmp_path / "build",
        "--json",
    ]
    code, out, err = run_cli(capsys, *argv)
    assert code == 0, err
    rep = json.loads(out)
    assert rep["reason"] == "completed" and rep["saturated_pct"] > 1.0
    assert any("saturates at 12 A" in w for w in rep["warnings"])
    assert "remsa-tune: warning: the drive saturates at 12 A" in err


def test_run_json_reports_the_sensor_noise_the_twin_applied_and_the_one_assumed(tmp_path, tuning_file, build, capsys):
    """run --json: `sensor_noise.twin` is the in-process twin's [sensors] (from --truth), `assumed` the
    parameter file's (what the gate predicted with); events.json records the same."""
    from remsa_tune.resources import data_path

    truth = tmp_path / "noisy_truth.toml"
    truth.write_text(data_path("truth_hot.toml").read_text().replace("angle_noise_deg = 0.002", "angle_noise_deg = 0.004"))
    argv = ["run", "--tuning", tuning_file, "--interface", "virtual", "--channel", "remsa-test-noise", "--duration", "0.5"]
    argv += ["--truth", truth, "--set", "sensors.force_noise_N=1.5", "--log", tmp_path / "n.blf", "--build", build, "--json"]
    code, out, err = run_cli(capsys, *argv)
    assert code == 0, err
    sn = json.loads(out)["sensor_noise"]
    assert sn["applied_by"] == "the in-process twin"
    assert sn["twin"]["angle_noise_deg"] == 0.004 and sn["twin"]["force_noise_N"] == 2.0
    assert sn["assumed"]["angle_noise_deg"] == 0.002 and sn["assumed"]["force_noise_N"] == 1.5
    assert json.loads((tmp_path / "n.events.json").read_text())["sensor_noise"] == sn


# ---------------------------------------------------------------- 9. multi-process over python-can-remote


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc, bound_s: float = 30.0) -> None:
    bound = time.monotonic() + bound_s
    while time.monotonic() < bound and proc.poll() is None:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"python-can-remote did not listen on 127.0.0.1:{port}")


def _stop(proc) -> None:
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def _remote_server(cwd: Path):
    """python-can-remote serving a virtual bus on 127.0.0.1:<free port>; yields the channel string."""
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", f"remsa-mp-{port}", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=cwd,
    )
    try:
        _wait_listening(port, server)
        yield f"127.0.0.1:{port}"
    finally:
        _stop(server)


def _twin_process(channel: str, cwd: Path):
    return subprocess.Popen(
        [sys.executable, "-m", "remsa_tune.cli", "twin", "--interface", "remote", "--channel", channel, "--max-seconds", "60"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=cwd,
    )


def test_twin_and_loop_as_separate_processes(rig_dir, tuning_file, build, capsys):
    """can_remote server, then a `twin` process, then `run --no-twin --arm` over 127.0.0.1: completes with g > 90 %."""
    twin = monitor = None
    with _remote_server(rig_dir) as channel:
        try:
            monitor = can.Bus(interface="remote", channel=channel)  # to see the twin come up
            twin = _twin_process(channel, rig_dir)
            # probe with a 0 A drive command until the twin answers (a twin at rest stays at rest)
            drive, sensor_id = codecs()["DRIVE_CMD"], codecs()["SENSOR"].frame_id
            probe = can.Message(
                arbitration_id=drive.frame_id, data=drive.encode({"DRV_Current": 0.0, "DRV_Counter": 0}), is_extended_id=False
            )
            up, bound = False, time.monotonic() + 60
            while not up and time.monotonic() < bound and twin.poll() is None:
                monitor.send(probe)
                t_probe = time.monotonic() + 0.5
                while not up and time.monotonic() < t_probe:
                    m = monitor.recv(timeout=0.1)
                    up = m is not None and m.arbitration_id == sensor_id
            assert up, "the twin process never answered a drive command"
            monitor.shutdown()
            monitor = None
            log = rig_dir / "multiprocess.blf"
            code, out, err = run_cli(
                capsys,
                "run",
                "--tuning",
                tuning_file,
                "--interface",
                "remote",
                "--channel",
                channel,
                "--no-twin",
                "--arm",
                "--clock",
                "lockstep",
                "--duration",
                "1",
                "--seed",
                "1",
                "--log",
                log,
                "--build",
                build,
                "--json",
            )
            res = json.loads(out)
            assert code == 0 and res["reason"] == "completed", (res["reason"], res["detail"])
            assert res["ticks"] == 4000 and res["fit_ratio_pct"] > 90.0
            sn = res["sensor_noise"]  # the other process's sensors are not known to the loop: it says so
            assert sn["twin"] is None and "not known to the loop" in sn["applied_by"] and sn["assumed"]["force_noise_N"] == 2.0
        finally:
            if monitor is not None:
                monitor.shutdown()
            _stop(twin)


def test_loop_started_before_the_twin_process_completes(rig_dir, tuning, build):
    """Loop first (waiting on the remote bus), then the `twin` process: the run completes over 127.0.0.1 with g > 90 %."""
    twin, done = None, {}
    log = rig_dir / "loop_first.blf"
    with _remote_server(rig_dir) as channel:

        def target():
            done["result"] = run_rig(
                tuning,
                P.nominal(),
                _scenario(duration_s=1.0, seed=1),
                interface="remote",
                channel=channel,
                arm=True,
                with_twin=False,
                log_path=log,
                build_dir=build,
                clock="lockstep",
                watchdog=Watchdog(lockstep_timeout_s=60),
            )

        th = threading.Thread(target=target, daemon=True)
        th.start()
        try:
            bound = time.monotonic() + 60
            while not log.exists() and th.is_alive() and time.monotonic() < bound:
                time.sleep(0.05)  # the loop's bus is open and it waits for tick 0
            assert log.exists()
            twin = _twin_process(channel, rig_dir)
            th.join(timeout=90)
        finally:
            _stop(twin)
    assert not th.is_alive()
    res = done["result"]
    assert res.reason == "completed", res.summary["detail"]
    assert res.ticks == 4000 and res.summary["fit_ratio_pct"] > 90.0
    assert sum(n == "SENSOR" for n, _ in _frames(log)) >= res.ticks


def test_generated_c_compiles_without_warnings_from_our_own_code(build, tmp_path):
    """-Wall -Wextra -Werror on our own C (the constants, the test program, the simulation loop driver);
    CasADi's generated step only with its unused work-array parameters allowed."""
    import shutil

    from remsa_tune.models.hil import hil_model
    from remsa_tune.sim.compiled import generate_sources

    cc = shutil.which("gcc") or shutil.which("cc")
    strict = [cc, "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC", "-c", "-o", os.devnull]
    for name in ("remsa_rt_data.c", "remsa_rt_test.c"):
        r = subprocess.run([*strict, str(build / name)], capture_output=True, text=True, cwd=build)
        assert r.returncode == 0, (name, r.stderr)
    step = next(p for p in build.glob("rt_tick_*.c"))
    r = subprocess.run([*strict, "-Wno-unused-parameter", str(step)], capture_output=True, text=True, cwd=build)
    assert r.returncode == 0, r.stderr
    src = generate_sources(hil_model("mf").hil_step_u, tmp_path)
    driver = next(p for p in src if p.name.endswith("_loop.c"))
    r = subprocess.run([*strict, str(driver)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
