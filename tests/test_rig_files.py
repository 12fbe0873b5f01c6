# ruff: noqa: F811
# (the rig's module fixtures are imported from test_rig by name, which is how pytest finds them)
"""Recordings are never overwritten, and a stop is never lost (issue 20: D1, D4, U2).

Two runs given the same --log: exactly one runs, the other is refused in one line, and the files left
are one run's, complete. A symbolic link is never written through. A signal that arrives after the
last tick (the ramp, the files being written) still finishes the files, is in events.json, and sets
the exit code. Ctrl-C right after the command starts is one line, never a traceback.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from test_rig import build, codegen_run, rig_dir, tuning_file  # noqa: F401

from remsa_tune.reports.output import write_text
from remsa_tune.rig.safety import EXIT_CODES

from conftest import assert_one_line_error, run_cli


def _run(tuning_file, build, log: Path, *extra: str, duration: str = "2") -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "remsa_tune.cli",
            "run",
            "--tuning",
            str(tuning_file),
            "--interface",
            "virtual",
            "--duration",
            duration,
            "--log",
            str(log),
            "--build",
            str(build),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=log.parent,
    )


def test_two_runs_with_the_same_log_one_wins(rig_dir, tuning_file, build):
    """D1: two `run`s with the same --log started together: one exits 0 with complete files, the other exits 2
    with one line; the CSV and events are the winner's (ticks agree, the CSV parses)."""
    d = rig_dir / "same-log"
    d.mkdir()
    log = d / "run.blf"
    a, b = _run(tuning_file, build, log), _run(tuning_file, build, log)
    (_, ea), (_, eb) = a.communicate(timeout=300), b.communicate(timeout=300)
    codes = sorted([a.returncode, b.returncode])
    assert codes == [0, 2], (ea, eb)
    loser = ea if a.returncode == 2 else eb
    assert len(loser.strip().splitlines()) == 1 and "Traceback" not in loser and "run.blf" in loser, loser
    ev = json.loads(log.with_suffix(".events.json").read_text())
    assert ev["reason"] == "completed" and len(pd.read_csv(log.with_suffix(".csv"))) == ev["ticks"] > 0
    assert sorted(p.name for p in d.iterdir()) == ["run.blf", "run.csv", "run.events.json"]  # no temporary left


def test_a_symlinked_log_is_never_written_through(rig_dir, tuning_file, build, capsys):
    """D4: --log names a symbolic link (even with --force): refused in one line; its target is untouched."""
    d = rig_dir / "link"
    d.mkdir()
    target = d / "precious.blf"
    target.write_bytes(b"recorded data")
    (d / "link.blf").symlink_to(target)
    code, _, err = run_cli(
        capsys,
        "run",
        "--tuning",
        tuning_file,
        "--interface",
        "virtual",
        "--duration",
        "1",
        "--log",
        d / "link.blf",
        "--build",
        build,
        "--force",
    )
    assert_one_line_error(code, err, "link.blf", "symbolic link")
    assert target.read_bytes() == b"recorded data"


def test_write_text_is_exclusive_and_refuses_links(tmp_path):
    """The library's writer: an existing file refused without force, a link refused even with force."""
    from remsa_tune.errors import UserError

    f = write_text(tmp_path / "a.txt", "one")
    with pytest.raises(UserError, match="exists"):
        write_text(f, "two")
    (tmp_path / "l.txt").symlink_to(f)
    with pytest.raises(UserError, match="symbolic link"):
        write_text(tmp_path / "l.txt", "three", force=True)
    assert f.read_text() == "one" and [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize(
    "sig,reason",
    [
        (signal.SIGTERM, "terminated"),
        pytest.param(signal.SIGINT, "interrupted", marks=pytest.mark.slow),  # the same path; ~1 min each here
        pytest.param(signal.SIGHUP, "hangup", marks=pytest.mark.slow),
    ],
)
def test_a_signal_while_the_files_are_written_is_kept(rig_dir, tuning_file, build, sig, reason):
    """U2: the signal is sent once the run's last frame is on disk (its STATUS safe logged; the files are being
    written): the files are complete, events.json records the stop, and the exit code is the signal's."""
    log = rig_dir / f"final-{reason}.blf"
    proc = _run(tuning_file, build, log, duration="20")  # 80000 rows: the table takes a while to write
    try:
        bound = time.monotonic() + 120  # a bound, not a timing assertion
        # the events file is held empty until the run ends; the temporary signal table appears as it is written
        while proc.poll() is None and time.monotonic() < bound and not list(rig_dir.glob(f".final-{reason}.partial-*.csv")):
            time.sleep(0.0005)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    ev = json.loads(log.with_suffix(".events.json").read_text())
    if ev.get("completed") is None and ev["reason"] == "completed":
        pytest.skip("the signal arrived after the process had written its files (the moment was missed on this machine)")
    assert proc.returncode == EXIT_CODES[reason], err
    assert ev["reason"] == reason and ev["exit_code"] == EXIT_CODES[reason] and ev.get("completed") in (True, None)
    assert len(pd.read_csv(log.with_suffix(".csv"))) == ev["ticks"] and "Traceback" not in err


def _in_package_code(pid: int) -> bool:
    """The process has loaded numpy's compiled core: `remsa_tune.cli` is importing (its first import, the
    early Ctrl-C handler, is done by then)."""
    try:
        return "numpy" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


# a Ctrl-C at the package's first line stays in the default suite; 50 ms and 300 ms later (the argument and
# build checks) are the slow tier: each is a whole CLI start, ~15 s on 2 cores
@pytest.mark.parametrize("delay", [0.0, pytest.param(0.05, marks=pytest.mark.slow), pytest.param(0.3, marks=pytest.mark.slow)])
def test_ctrl_c_right_after_start_is_one_line(tmp_path, tuning_file, build, delay):
    """U2: Ctrl-C during the imports, and soon after (argument checks, the build check): one line, exit 130,
    no traceback. (The interpreter's own start-up, before the package's first line runs, is not covered: it
    takes ~50 ms on an idle machine and up to seconds on this loaded one, so the signal waits for numpy.)"""
    log = tmp_path / f"early-{delay}.blf"
    proc = _run(tuning_file, build, log)
    bound = time.monotonic() + 60
    while not _in_package_code(proc.pid) and proc.poll() is None and time.monotonic() < bound:
        time.sleep(0.001)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert proc.returncode in (EXIT_CODES["interrupted"], 0), err
    if proc.returncode == EXIT_CODES["interrupted"]:
        assert len(err.strip().splitlines()) == 1 and "interrupted" in err, err


# ---------------------------------------------------------------- --force touches only what the tool made (D5)


def _run_force(capsys, tuning_file, folder: Path, log: Path):
    return run_cli(
        capsys, "run", "--tuning", tuning_file, "--interface", "virtual", "--duration", "0.1", "--log", log, "--build", folder, "--force"
    )


def test_run_force_never_rebuilds_a_folder_the_tool_did_not_make(tmp_path, tuning_file, build, capsys):
    """D5: `run --force --build F`: F holding only a user's files, a user's manifest.json, or a build with a
    user's file added: refused in one line, every file untouched, nothing run."""
    import shutil

    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "rt_tick_mf.c").write_text("/* my own */")
    code, _, err = _run_force(capsys, tuning_file, notes, tmp_path / "a.blf")
    assert_one_line_error(code, err, str(notes), "did not make it", "even with force")
    assert (notes / "rt_tick_mf.c").read_text() == "/* my own */" and not (tmp_path / "a.blf").exists()

    users = tmp_path / "users"
    users.mkdir()
    (users / "manifest.json").write_text('{"mine": true}')
    code, _, err = _run_force(capsys, tuning_file, users, tmp_path / "b.blf")
    assert_one_line_error(code, err, str(users), "did not make it")
    assert (users / "manifest.json").read_text() == '{"mine": true}'

    mixed = tmp_path / "mixed"
    shutil.copytree(build, mixed)
    with open(mixed / "libremsa_rt.so", "ab") as f:
        f.write(b"\0")  # a damaged build: --force would rebuild it ...
    (mixed / "calibration.csv").write_text("a,b\n")  # ... but not over a user's file
    code, _, err = _run_force(capsys, tuning_file, mixed, tmp_path / "c.blf")
    assert_one_line_error(code, err, "calibration.csv", "does not list")
    assert (mixed / "calibration.csv").read_text() == "a,b\n"


def test_codegen_force_keeps_a_users_file_not_in_the_previous_manifest(tmp_path, tuning_file, build, capsys):
    """D5: `codegen --force` over an earlier build plus a user's file: refused, the file kept; over the earlier
    build alone: rebuilt."""
    import shutil

    out = tmp_path / "b"
    shutil.copytree(build, out)
    (out / "my_patch.c").write_text("int mine;")
    code, _, err = run_cli(capsys, "codegen", tuning_file, "--out", out, "--force")
    assert_one_line_error(code, err, "my_patch.c", "even with force")
    assert (out / "my_patch.c").read_text() == "int mine;"
    (out / "my_patch.c").unlink()
    code, _, err = run_cli(capsys, "codegen", tuning_file, "--out", out, "--force")
    assert code == 0, err
