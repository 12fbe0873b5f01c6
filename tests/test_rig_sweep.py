"""Sweeps over CAN: the closed-loop sine sweep of section III-A through the rig loop.

The offline recorder (twin.record_sweep) and a lockstep sweep on the twin over the bus (in-process
on ``virtual``, or the ``twin`` process over python-can-remote on 127.0.0.1) must give the same
recording, bit for bit; the sweep file identifies like the offline one; an interrupted sweep ends
safe with every log and keeps what it recorded under its incomplete name; bad options are one line.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import casadi as ca
import numpy as np
import pandas as pd
import pytest
from test_rig import _remote_server, _stop

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.identify.data import load_sweep
from remsa_tune.identify.fit import FitOptions
from remsa_tune.identify.workflow import run_identify
from remsa_tune.resources import data_path
from remsa_tune.rig.can_io import FAULTS, STATES, codecs, database, frame_value
from remsa_tune.rig.safety import EXIT_CODES, Watchdog
from remsa_tune.rig.sweep import SweepSpec, record_on_twin, run_sweep
from remsa_tune.rig.twin_node import NOISE_BLOCK, TwinFaults, TwinNode, U
from remsa_tune.sim.compiled import compiled_loop

from conftest import assert_one_line_error, run_cli

SEED = 4
SPEC = SweepSpec(duration_s=5.0, c_em_N_s_m=500.0)  # the identify loader needs 5 periods of f0 = 1 Hz
COLUMNS = ("time_s", "theta_ref_deg", "theta_deg", "i_in_A", "force_N", "p_a_bar", "p_b_bar")


@pytest.fixture(scope="module")
def truth() -> P.Params:
    return P.load_params(data_path("truth_hot.toml"))


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sweep")


@pytest.fixture(scope="module")
def offline(truth, folder) -> Path:
    return record_on_twin(truth, SPEC, folder / "offline.csv", seed=SEED)


@pytest.fixture(scope="module")
def over_can(truth, folder):
    return run_sweep(P.nominal(), SPEC, out_path=folder / "can.csv", twin_truth=truth, seed=SEED)


def _data(path) -> pd.DataFrame:
    return pd.read_csv(path, comment="#")


def _frames(blf) -> list[tuple[str, dict]]:
    db = database()
    with can.BLFReader(str(blf)) as r:
        return [
            (db.get_message_by_frame_id(m.arbitration_id).name, db.decode_message(m.arbitration_id, m.data, decode_choices=False))
            for m in r
        ]


def _assert_equal_columns(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns) == list(COLUMNS)
    assert len(a) == len(b)
    for c in COLUMNS:
        diff = np.flatnonzero(a[c].to_numpy() != b[c].to_numpy())
        assert diff.size == 0, f"{c}: {diff.size} samples differ, first at {diff[:3]}"


# --------------------------------------------------------------- the frames' encoding, symbolically


def test_frame_value_is_the_codecs_rounding_bit_for_bit():
    """frame_value (CasADi, compiled) equals the codec's encode-decode on random values, exact ties (round half to
    even) and values beyond the range (saturated), for every signal the sweep passes through a frame."""
    signals = [
        ("SENSOR", "SNS_LeverAngle"),
        ("SENSOR", "SNS_Force"),
        ("SENSOR", "SNS_PressureA"),
        ("DRIVE_CMD", "DRV_Current"),
        ("REMSA_CMD", "REM_Damping"),
    ]
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    fn = ca.Function("frame_values_test", [x, u], [x, ca.vertcat(*[frame_value(u, m, s) for m, s in signals])])
    rng = np.random.default_rng(7)
    for j, (msg, sig) in enumerate(signals):
        c = codecs()[msg]
        s = c.sigs[sig]
        values = np.concatenate(
            [
                rng.normal(0, 300 * s.scale, 3000),  # around zero
                rng.uniform(-1.3, 1.3, 3000) * s.mask * s.scale,  # the range and beyond
                (np.arange(-200, 200) + 0.5) * s.scale,  # exact ties
                np.arange(-200, 200) * 0.5,
            ]
        )
        _, Y, done = compiled_loop(fn).run([0.0], values)
        assert done == len(values)
        ref = np.array([c.decode(c.encode({sig: v}, with_checksum=False))[sig] for v in values])
        bad = np.flatnonzero(Y[:, j] != ref)
        assert bad.size == 0, (sig, values[bad[:3]], Y[bad[:3], j], ref[bad[:3]])


def test_twin_node_noise_continues_the_seeds_stream_past_a_block():
    """The twin node's sensor noise at step k is row k of twin.sweep_noise(seed), also past the first block
    (16.4 s at 4 kHz)."""
    bus = can.Bus(interface="virtual", channel="remsa-noise-test")
    try:
        node = TwinNode(bus, P.nominal(), seed=SEED)
        ref = twin.sweep_noise(SEED, NOISE_BLOCK + 3)
        for k in (0, 1, NOISE_BLOCK - 1, NOISE_BLOCK, NOISE_BLOCK + 2):
            node.k = k
            node._inputs(0.0)
            got = [node.u[U.noise_angle], node.u[U.noise_force], node.u[U.noise_p_a], node.u[U.noise_p_b]]
            assert got == ref[k].tolist(), k
    finally:
        bus.shutdown()


# --------------------------------------------------------------- the sweep over the bus equals the offline one


def test_lockstep_sweep_on_virtual_equals_the_offline_sweep(offline, over_can):
    """Same seed, lockstep, in-process twin: every column of the recording equals the offline sweep exactly, and the
    sweep files hold the same data lines."""
    assert over_can.reason == "completed" and over_can.exit_code == 0, over_can.summary["detail"]
    _assert_equal_columns(
        over_can.frame,
        twin.record_sweep(P.load_params(data_path("truth_hot.toml")), seed=SEED, duration_s=SPEC.duration_s, c_em=SPEC.c_em_N_s_m),
    )

    def body(p):
        return [ln for ln in Path(p).read_text().splitlines() if not ln.startswith("#")]

    assert body(over_can.files["sweep"]) == body(offline)
    assert len(over_can.frame) == round(SPEC.duration_s / 2.5e-4)


def test_sweep_logs_are_the_recording(over_can):
    """A second reading of the bus (the BLF, decoded by cantools): every DRIVE_CMD current is the sweep's i_in_A in
    tick order, the REmSA got c_em, the last STATUS is safe; the events file records the complete sweep."""
    frames = _frames(over_can.files["blf"])
    drive = [d["DRV_Current"] for n, d in frames if n == "DRIVE_CMD"]
    n = len(over_can.frame)
    assert drive[:n] == pytest.approx(over_can.frame["i_in_A"].tolist(), abs=1e-12)
    assert drive[n:] and all(abs(i) <= abs(drive[n - 1]) + 1e-9 for i in drive[n:]) and drive[-1] == 0  # the ramp
    assert sum(name == "SENSOR" for name, _ in frames) >= n
    damping = {d["REM_Damping"] for name, d in frames if name == "REMSA_CMD" and d["REM_Enable"]}
    assert damping == {SPEC.c_em_N_s_m}
    last = [d for name, d in frames if name == "STATUS"][-1]
    assert last["ST_State"] == STATES["safe"] and last["ST_Fault"] == FAULTS["none"]
    ev = json.loads(Path(over_can.files["events"]).read_text())
    assert ev["reason"] == "completed" and ev["safe_stop"]["ok"] is True
    assert ev["sweep"]["complete"] is True and ev["sweep"]["file"] == over_can.files["sweep"]
    assert ev["sweep"]["spec"] == {
        "amplitude_deg": 0.5,
        "f0_hz": 1.0,
        "f1_hz": 30.0,
        "chirp": "log",
        "duration_s": 5.0,
        "c_em_N_s_m": 500.0,
    }


def test_both_sweep_forms_state_their_c_em_in_the_header(offline, over_can):
    """The offline and the CAN sweep file carry ``# c_em_N_s_m = ...``: identify fits at the load recorded."""
    for path in (offline, over_can.files["sweep"]):
        assert "# c_em_N_s_m = 500\n" in Path(path).read_text()
        assert load_sweep(path, Ts=2.5e-4, i_sat=70.0, band_hz=(1.0, 30.0)).c_em_N_s_m == SPEC.c_em_N_s_m


@pytest.mark.slow  # identifies both recordings (~30 s); that they are the same samples is the lockstep test's
def test_sweep_over_can_identifies_like_the_offline_sweep(offline, over_can, folder):
    """run_identify on the sweep recorded over CAN gives the offline sweep's parameters (to 1e-9)."""
    opts = FitOptions(progress=False)
    a = run_identify(P.nominal(), [offline], folder / "id-offline", opts=opts)
    b = run_identify(P.nominal(), [over_can.files["sweep"]], folder / "id-can", opts=opts)
    for name, v in a["parameters"].items():
        assert b["parameters"][name]["value"] == pytest.approx(v["value"], rel=1e-9), name
    assert a["fit_pct"] > 95


def test_twin_process_over_remote_equals_the_offline_sweep(truth, folder):
    """The loop first (waiting on python-can-remote at 127.0.0.1), then the `twin` process with the same seed: the
    lockstep sweep equals the offline one sample for sample."""
    spec = SweepSpec(duration_s=2.0, f0_hz=2.0)
    out = folder / "remote.csv"
    done = {}
    with _remote_server(folder) as channel:
        th = threading.Thread(
            target=lambda: done.update(
                r=run_sweep(
                    P.nominal(),
                    spec,
                    out_path=out,
                    interface="remote",
                    channel=channel,
                    arm=True,
                    with_twin=False,
                    seed=SEED,
                    watchdog=Watchdog(lockstep_timeout_s=60),
                )
            ),
            daemon=True,
        )
        th.start()
        proc = None
        try:
            bound = time.monotonic() + 60
            while not (folder / "remote.blf").exists() and th.is_alive() and time.monotonic() < bound:
                time.sleep(0.05)  # the loop's bus is open; it repeats its start frames until the twin answers
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "remsa_tune.cli",
                    "twin",
                    "--interface",
                    "remote",
                    "--channel",
                    channel,
                    "--seed",
                    str(SEED),
                    "--truth",
                    str(data_path("truth_hot.toml")),
                    "--max-seconds",
                    "90",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            th.join(timeout=120)
        finally:
            _stop(proc)
    res = done["r"]
    assert res.reason == "completed", res.summary["detail"]
    _assert_equal_columns(res.frame, twin.record_sweep(truth, seed=SEED, duration_s=2.0, f0_hz=2.0))


# --------------------------------------------------------------- interrupted sweeps end safe


def test_stopped_sweep_keeps_what_it_recorded_under_its_incomplete_name(truth, tmp_path):
    """A stop at tick 4000 (the caller's stop request): safe stop, exit 130; the recorded ticks are the offline
    sweep's first 4000 rows, written to <name>.incomplete.csv and flagged; no file under the final name."""
    spec = SweepSpec(duration_s=3.0, f0_hz=2.0)
    res = run_sweep(P.nominal(), spec, out_path=tmp_path / "s.csv", twin_truth=truth, seed=SEED, interrupt_after_ticks=4000)
    assert res.reason == "interrupted" and res.exit_code == EXIT_CODES["interrupted"]
    assert not (tmp_path / "s.csv").exists()
    path = Path(res.files["sweep"])
    assert path.name == "s.incomplete.csv"
    assert path.read_text().startswith("# INCOMPLETE sweep: stopped by interrupted after 4000 of 12000 ticks")
    full = twin.record_sweep(truth, seed=SEED, duration_s=3.0, f0_hz=2.0)
    _assert_equal_columns(_data(path), pd.read_csv(io.StringIO(full.iloc[:4000].to_csv(index=False, float_format="%.9g"))))
    ev = json.loads(Path(res.files["events"]).read_text())
    assert ev["sweep"]["complete"] is False and ev["safe_stop"]["ok"] is True and ev["ticks"] == 4000


def test_sweep_ending_on_a_watchdog_fault_is_flagged(truth, tmp_path):
    """The twin stops sending at 0.5 s: sensor_timeout, exit 3, the ramp; the 2000 ticks recorded are the offline
    sweep's first 2000 rows, kept under the incomplete name."""
    spec = SweepSpec(duration_s=2.0, f0_hz=2.5)
    res = run_sweep(
        P.nominal(),
        spec,
        out_path=tmp_path / "f.csv",
        twin_truth=truth,
        seed=SEED,
        twin_faults=TwinFaults(drop_after_s=0.5),
        watchdog=Watchdog(lockstep_timeout_s=0.2),
    )
    assert res.reason == "sensor_timeout" and res.exit_code == EXIT_CODES["sensor_timeout"]
    assert res.files["sweep"].endswith("f.incomplete.csv") and not (tmp_path / "f.csv").exists()
    full = twin.record_sweep(truth, seed=SEED, duration_s=2.0, f0_hz=2.5)
    _assert_equal_columns(res.frame, full.iloc[:2000])
    ev = json.loads(Path(res.files["events"]).read_text())
    assert ev["reason"] == "sensor_timeout" and ev["safe_stop"]["ok"] is True and ev["sweep"]["complete"] is False


def test_operator_stop_before_the_first_tick_writes_no_sweep(truth, tmp_path):
    """The monitor's Stop already pressed: operator_stop at tick 0, exit 10, the safe stop and its logs, and no sweep
    file at all (nothing was recorded)."""
    stop = threading.Event()
    stop.set()
    res = run_sweep(P.nominal(), SweepSpec(duration_s=1.0, f0_hz=5.0), out_path=tmp_path / "o.csv", twin_truth=truth, stop_event=stop)
    assert res.reason == "operator_stop" and res.exit_code == EXIT_CODES["operator_stop"]
    assert res.frame is None and res.files["sweep"] is None
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "o.incomplete.csv").exists()
    ev = json.loads(Path(res.files["events"]).read_text())
    assert ev["reason"] == "operator_stop" and ev["ticks"] == 0 and ev["safe_stop"]["ok"] is True
    assert ev["sweep"]["complete"] is False and ev["sweep"]["file"] is None
    last = [d for name, d in _frames(res.files["blf"]) if name == "STATUS"][-1]
    assert last["ST_State"] == STATES["fault"] and last["ST_Fault"] == FAULTS["operator_stop"]


def test_ctrl_c_of_the_sweep_command_is_a_safe_stop(tmp_path):
    """SIGINT to `remsa-tune sweep --interface virtual` (a subprocess) mid-sweep: exit 130, one stderr line, the ramp
    to 0 A and a STATUS fault on the bus (the BLF), the incomplete sweep file with every recorded tick."""
    out = tmp_path / "cc.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "remsa_tune.cli", "sweep", "--interface", "virtual", "--out", str(out), "--duration", "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        bound = time.monotonic() + 60
        while not (tmp_path / "cc.blf").exists() and proc.poll() is None and time.monotonic() < bound:
            time.sleep(0.02)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        _stop(proc)
    assert proc.returncode == EXIT_CODES["interrupted"], err
    assert len(err.strip().splitlines()) == 1 and "interrupted" in err and "Traceback" not in err, err
    assert not out.exists()
    ev = json.loads((tmp_path / "cc.events.json").read_text())
    assert ev["reason"] == "interrupted" and ev["safe_stop"]["ok"] is True and ev["sweep"]["complete"] is False
    df = _data(tmp_path / "cc.incomplete.csv")
    assert len(df) == ev["ticks"] > 0 and np.isfinite(df.to_numpy()).all()
    frames = _frames(tmp_path / "cc.blf")
    last = [d for name, d in frames if name == "STATUS"][-1]
    assert last["ST_State"] == STATES["fault"] and last["ST_Fault"] == FAULTS["interrupted"]
    assert [d["DRV_Current"] for name, d in frames if name == "DRIVE_CMD"][-1] == 0


# --------------------------------------------------------------- bad options


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--amplitude-deg", "0"], "--amplitude-deg"),
        (["--amplitude-deg", "9", "--interface", "virtual"], "lever-angle limit"),
        (["--f0-hz", "30", "--f1-hz", "10", "--interface", "virtual"], "sweep band"),
        (["--f1-hz", "5000"], "sweep band"),
        (["--duration", "-1", "--interface", "virtual"], "--duration"),
        (["--cem", "-5", "--interface", "virtual"], "--cem"),
        (["--interface", "socketcan", "--channel", "vcan0"], "--arm"),
        (["--interface", "virtual", "--overrun-ms", "500"], "--overrun-ms"),
        (["--interface", "virtual", "--angle-limit-deg", "99"], "--angle-limit-deg"),
        (["--interface", "virtual", "--out", "sweep.txt"], ".csv or .csv.gz"),
        (["--interface", "virtual", "--override", "nowhere.toml"], "nowhere.toml"),  # laid over --truth over CAN too
    ],
)
def test_bad_sweep_options_are_one_line(tmp_path, capsys, monkeypatch, argv, needle):
    """Exit 2, one line naming the option; nothing written."""
    monkeypatch.chdir(tmp_path)
    if "--out" not in argv:
        argv = [*argv, "--out", "s.csv"]
    code, _, err = run_cli(capsys, "sweep", *argv)
    assert_one_line_error(code, err, needle)
    assert list(tmp_path.iterdir()) == []


def test_existing_sweep_is_never_overwritten(tmp_path, capsys, monkeypatch):
    """A sweep file (or a kept incomplete one) already there: refused before the bus is touched, unless --force."""
    monkeypatch.chdir(tmp_path)
    for name in ("s.csv", "s.incomplete.csv"):
        (tmp_path / name).write_text("precious\n")
        code, _, err = run_cli(capsys, "sweep", "--interface", "virtual", "--out", "s.csv", "--duration", "1")
        assert_one_line_error(code, err, name, "--force")
        assert (tmp_path / name).read_text() == "precious\n" and not (tmp_path / "s.blf").exists()
        (tmp_path / name).unlink()


def test_sweep_command_json_and_load(tmp_path, capsys):
    """`sweep --interface virtual --json`: the summary names the complete sweep file, which loads as a sweep."""
    out = tmp_path / "j.csv.gz"
    code, stdout, err = run_cli(capsys, "sweep", "--interface", "virtual", "--out", out, "--duration", "2.5", "--f0-hz", "2", "--json")
    assert code == 0, err
    rep = json.loads(stdout)
    assert rep["reason"] == "completed" and rep["sweep"]["complete"] is True and rep["files"]["sweep"] == str(out)
    sw = load_sweep(out, Ts=2.5e-4, i_sat=70.0, band_hz=(2.0, 30.0))
    assert sw.n == 10000 and set(sw.extra) == {"force_N", "p_a_bar", "p_b_bar"}


def test_compiled_sweep_tick_is_the_pid_of_controller_step(tmp_path):
    """The generated, compiled sweep tick (codegen, gcc, ctypes) equals control.controller_step in mode "none" with
    theta_ref as its input, over a random sequence (states carried); its C test program runs."""
    from remsa_tune.codegen.binding import RtStep
    from remsa_tune.codegen.build import generate_sweep
    from remsa_tune.models import modes
    from remsa_tune.models.hil import design_coeffs
    from remsa_tune.models.symbols import ParamView

    params = P.nominal()
    b = generate_sweep(params, tmp_path / "build")
    rt = RtStep.from_build(tmp_path / "build")
    st = modes.structure("none")
    theta = np.array(params.vector())
    xc, ref, meas = ca.SX.sym("xc", st.nx), ca.SX.sym("ref"), ca.SX.sym("meas")
    xn, out = modes.controller_step(xc, ref, meas, design_coeffs(params, "none"), st, ParamView(ca.DM(theta)))
    pid = ca.Function("pid", [xc, ref, meas], [xn, out["i_in"]])
    rng = np.random.default_rng(3)
    x = np.zeros(st.nx)
    for k in range(300):
        r, m = rng.normal(0, 0.01), rng.normal(0, 0.01)
        x_next, i_ref = (np.array(v).ravel() for v in pid(x, r, m))
        i_c = rt.step(m, 0.0, 18e5, 18e5, r)
        assert i_c == pytest.approx(float(i_ref[0]), rel=1e-12, abs=1e-12), k
        assert rt.state() == pytest.approx(x_next, rel=1e-12, abs=1e-15)
        x = x_next
    assert b.manifest["function"] == "sweep_tick" and b.manifest["inputs"][2] == "w = theta_ref [rad]"
    r = subprocess.run([str(b.test_program), "10000"], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0 and r.stdout.startswith("steps 10000 checksum"), r.stderr
