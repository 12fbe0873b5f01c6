"""A hostile pass over the command line (issue 20): at least 500 generated cases, each classified.

    PYTHONPATH=. python3 experiments/hostile_pass.py [--out DIR] [--jobs 2] [--only SUBSTRING] [--limit N]

The cases are generated here, not taken from tests/test_bad_input.py: bad and edge values for every
option of every command (read from the parser itself), malformed, truncated, huge, binary, empty,
symlinked, unreadable, FIFO and directory-instead-of-file inputs in each format a command reads
(CSV, CSV.gz, Parquet, BLF, MF4, .mat, TOML parameter and campaign files, JSON tunings, EDS; no
command reads a user DBC, so the rig's DBC is given where the others belong), tampered tunings,
output paths that exist, are read-only (a read-only tmpfs), are symbolic links or are on a full
disk (a 64 kB tmpfs; both need root, else those cases are left out), and signals at random moments
of short commands.

How a case runs. Most cases run ``cli.main(argv)`` in a child forked from one process that imported
the package and its libraries once (what ``remsa-tune`` runs, without paying the imports each time;
an uncaught exception prints its traceback and exits 1, as the interpreter does). The signal cases
and a sample of the others run as real subprocesses (``python -m remsa_tune.cli``). At most --jobs
cases run at once (default 2). Each case has its own folder; every file in it is hashed before and
after.

What counts as expected:
* ``expect="error"`` (a value or file that must be refused): exit 2 (or the documented code the case
  names), stderr exactly one line ``remsa-tune: error: ...``;
* ``expect="any"`` (an edge value that may be accepted): exit 0, or a refusal as above;
* ``expect="signal"``: exit 0 if the command ended before the signal, else the signal's exit code
  (130, 143, 129), or -signal before the package's first line ran;
and for every case: no traceback, no file that existed changed or gone (without --force), no
temporary or partial file left (``.tmp``, ``.partial``, a hidden file), no new file at all after a
refusal, no new file at all from a command that writes nothing (``campaign --dry-run``), and no
hang (a case that must be refused and still runs after its time-out).

Anything else is a finding. It prints a summary (cases, findings by kind) and writes every finding,
with its command line and folder, to ``<out>/findings.json`` (and all results to ``results.json``).
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ["MPLBACKEND"] = "Agg"


@dataclass
class Case:
    cid: str
    argv: list[str]
    expect: str = "error"  # error | any | signal
    codes: tuple = (2,)  # the exit codes of a refusal
    setup: str = ""  # name of a setup step run in the case folder before the command
    subprocess: bool = False
    signal: str = ""  # SIGINT, SIGTERM, SIGHUP
    delay_s: float = 0.0
    timeout_s: float = 120.0
    force: bool = False  # --force given: existing outputs may change
    writes_nothing: bool = False  # accepted, but no file may appear (a dry run)


@dataclass
class Result:
    cid: str
    argv: list[str]
    expect: str
    exit: int | None
    seconds: float
    stderr_tail: str
    kinds: list[str] = field(default_factory=list)
    detail: list[str] = field(default_factory=list)
    folder: str = ""
    finished_before_signal: bool | None = None


# ------------------------------------------------------------------------------------ fixtures
def make_fixtures(fx: Path) -> None:
    """Good inputs of each format, made once (each case copies what it uses)."""
    from remsa_tune import params as P
    from remsa_tune.cli import main
    from remsa_tune.tuning import Tuning

    fx.mkdir(parents=True, exist_ok=True)
    data = REPO / "data"
    for n in ("nominal.toml", "truth_hot.toml", "remsa_drive.eds", "remsa_rig.dbc", "road_bump_20mm.csv", "sweep_hot.csv.gz"):
        shutil.copy(data / n, fx / n)
    (fx / "sweep.csv").write_bytes(gzip.decompress((fx / "sweep_hot.csv.gz").read_bytes()))
    if not (fx / "tuning.json").exists():
        Tuning.from_params(P.nominal(), "mf", scheduled=True).write(fx / "tuning.json")
    (fx / "override.toml").write_text("[bench]\nk_h = 2e13\n", encoding="utf-8")
    (fx / "campaign.toml").write_text(
        '[bench]\ninterface = "offline"\n\n[[sweeps]]\nduration_s = 8.0\nrepeats = 2\n\n[tune]\ncems = [0.0]\nseeds = 1\n'
        "bound = false\n\n[verify]\ncems = [0.0]\nduration_s = 2.0\n",
        encoding="utf-8",
    )
    quiet = io.StringIO()
    old = sys.stdout, sys.stderr
    sys.stdout = sys.stderr = quiet
    run = ["run", "--tuning", str(fx / "tuning.json"), "--interface", "virtual", "--channel", "hostile-fx", "--duration", "0.5"]
    try:
        (fx / "mf4").mkdir(exist_ok=True)
        if not (fx / "run.mf4").exists():
            main([*run, "--log", str(fx / "run.blf")])
            main([*run, "--log", str(fx / "mf4" / "run.mf4")])
            shutil.copy(fx / "mf4" / "run.mf4", fx / "run.mf4")
        if not (fx / "sim.parquet").exists():
            main(["simulate", "--duration", "0.5", "--format", "parquet", "--out", str(fx / "simp")])
            pq = next((fx / "simp").glob("*.parquet"))
            shutil.copy(pq, fx / "sim.parquet")
        if not (fx / "sweep.mat").exists():
            import pandas as pd
            import scipy.io

            df = pd.read_csv(fx / "sweep.csv", comment="#")
            scipy.io.savemat(fx / "sweep.mat", {c: df[c].to_numpy() for c in df.columns})
        if not (fx / "build").exists():
            main(["codegen", str(fx / "tuning.json"), "--out", str(fx / "build")])
    finally:
        sys.stdout, sys.stderr = old


#: file variants of an input: name -> how to make it from a good file (bytes) in the case folder
def _variants(good: bytes, suffix: str) -> dict:
    rng = random.Random(len(good))
    return {
        "empty": b"",
        "truncated": good[: max(1, len(good) // 3)],
        "binary": bytes(rng.randrange(256) for _ in range(4096)),
        "nul_bytes": good[:200] + b"\x00" * 64 + good[200:400],
        "utf16": good[:2000].decode("latin-1").encode("utf-16"),
        "html": b"<html><body>404 Not Found</body></html>\n",
        "one_line": good.split(b"\n", 1)[0] + b"\n",
    }


SPECIALS = ("directory", "dangling_symlink", "fifo", "dev_zero", "huge_sparse", "unreadable")


def _special(path: Path, kind: str) -> None:
    if kind == "directory":
        path.mkdir()
    elif kind == "dangling_symlink":
        path.symlink_to(path.parent / "nowhere" / "x")
    elif kind == "symlink_loop":
        path.symlink_to(path.name)
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "dev_zero":
        path.symlink_to("/dev/zero")
    elif kind == "huge_sparse":
        with open(path, "wb") as f:
            f.truncate(256 * 1024 * 1024)  # 256 MiB of zeros (sparse)
    elif kind == "unreadable":
        path.write_bytes(b"x = 1\n")
        path.chmod(0)
    # "missing": nothing


# ------------------------------------------------------------------------------------ the cases
def option_table() -> dict[str, list[tuple[str, str, object]]]:
    """command -> [(option, kind, choices)] read from the parser (kind: float, int, path, str, flag)."""
    from remsa_tune.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    out: dict = {}
    seen: set = set()
    for name, sp in sub.choices.items():
        if id(sp) in seen:
            continue
        seen.add(id(sp))
        rows = []
        for a in sp._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) or not a.option_strings:
                continue
            t = a.type
            kind = (
                "flag"
                if a.nargs == 0
                else "float"
                if t is float
                else "int"
                if t is int
                else "path"
                if getattr(t, "__name__", "") == "_path"
                else "str"
            )
            rows.append((a.option_strings[-1], kind, a.choices, a.nargs))
        out[name] = rows
    return out


#: a cheap, valid command line for each command (files are names in the case folder)
BASE = {
    "params": ["params"],
    "simulate": ["simulate", "--duration", "0.3", "--out", "out"],
    "analyse": ["analyse", "--cem", "0", "--out", "out"],
    "sweep": ["sweep", "--truth", "truth_hot.toml", "--duration", "1", "--out", "sweep_new.csv"],
    "identify": ["identify", "sweep.csv", "--out", "out", "--quiet"],
    "codegen": ["codegen", "tuning.json", "--out", "build_new"],
    "busload": ["busload"],
    "run": ["run", "--tuning", "tuning.json", "--interface", "virtual", "--duration", "0.3", "--log", "log_new.blf"],
    "twin": ["twin", "--interface", "virtual", "--max-seconds", "0.5"],
    "rtcheck": ["rtcheck", "--seconds", "0.05"],
    "monitor": ["monitor", "run.blf", "--exit-at-end", "--speed", "50"],
    "capability": ["capability", "--classes", "A", "--speeds", "30", "--cem", "0", "--out", "out"],
    "optimise": ["optimise", "--robust", "--out", "tuning_new.json", "--seeds", "1", "--cem", "0"],
    "campaign": ["campaign", "campaign.toml", "--out", "camp", "--dry-run"],
    "demo": ["demo", "--out", "demo"],
    "tuning": ["tuning", "set", "tuning.json", "pid.P=3.2", "--out", "trimmed.json"],
}
#: commands whose valid runs are long (or open a port): only values that must be refused are tried
LONG = {"optimise", "capability", "demo", "monitor", "identify", "codegen", "analyse", "campaign"}
#: files every case folder gets (copies)
FILES = ("nominal.toml", "truth_hot.toml", "tuning.json", "sweep.csv", "override.toml", "campaign.toml", "run.blf", "remsa_drive.eds")

MUST_FAIL_NUM = ["nan", "inf", "1e400", "abc", ""]
EDGE_NUM = ["-1", "1e30"]
MUST_FAIL_INT = ["1.5", "abc"]
EDGE_INT = ["-1", "99999999999999999999999999"]


def value_cases(table) -> list[Case]:
    cases = []
    for cmd, rows in table.items():
        base = BASE.get(cmd)
        if base is None:
            continue
        for opt, kind, choices, nargs in rows:
            if kind == "flag" or opt in ("--json", "--quiet"):
                continue
            n = 2 if nargs == 2 else 1
            if kind in ("float", "int"):
                bad = MUST_FAIL_NUM if kind == "float" else MUST_FAIL_INT
                edge = [] if cmd in LONG else EDGE_NUM if kind == "float" else EDGE_INT
                vals = [(v, "error") for v in bad] + [(v, "any") for v in edge]
            elif kind == "path":
                vals = [("", "error"), ("nosuch/file.x", "any"), ("/", "any")]
            elif choices:
                vals = [("", "error"), ("bogus", "error"), (str(list(choices)[0]).upper(), "error")]
            elif opt == "--set":
                vals = [
                    ("k_h", "error"),
                    ("=1", "error"),
                    ("k_h=", "error"),
                    ("k_h=nan", "error"),
                    ("k_h=1e400", "error"),
                    ("nosuch=1", "error"),
                    ("bench.k_h.x=1", "error"),
                    ("Ts=0", "error"),
                    ("k_h=-1", "error"),
                    ("i_sat=1000", "any"),
                    ("Ts=1e-7", "any"),
                    ("k_h=1e13", "any"),
                ]
                if cmd in LONG:
                    vals = [v for v in vals if v[1] == "error"]
            else:
                vals = [("", "any"), ("bogus", "any"), ("x" * 5000, "any"), ("127.0.0.1:1", "any")] if cmd not in LONG else [("", "any")]
                if opt in ("--interface",):
                    vals = [("", "error"), ("bogus", "error"), ("offline", "any")]
                if opt in ("--classes", "--road-class"):
                    vals = [("", "error"), ("Z", "error"), ("b", "any")]
                if opt in ("--free", "--fix", "--bound", "--map", "--reference"):
                    vals = [("", "error"), ("nosuch", "error"), ("k_h=", "error")]
                if opt == "--scheduler":
                    vals = [("", "error"), ("bogus", "error")]
                if opt in ("--cem-profile", "--road"):
                    vals = [("", "error"), ("nosuch.csv", "error"), ("sweep.csv", "error")]
            for k, (v, expect) in enumerate(vals):
                if expect == "any" and cmd in ("twin",) and opt not in ("--seed", "--max-seconds"):
                    expect = "any"
                argv = [*base, opt, *([v] * n)]
                cases.append(Case(f"opt/{cmd}{opt}/{k}:{v[:20]!r}", argv, expect, timeout_s=90 if expect == "error" else 150))
    return cases


#: each input a command reads: (command line with {f} for the input, suffix of the file, good fixture)
READERS = [
    ("params", ["params", "--params", "{f}"], ".toml", "nominal.toml"),
    ("params-override", ["params", "--override", "{f}"], ".toml", "override.toml"),
    ("simulate-tuning", ["simulate", "--duration", "0.3", "--tuning", "{f}", "--out", "out"], ".json", "tuning.json"),
    ("codegen", ["codegen", "{f}", "--out", "build_new"], ".json", "tuning.json"),
    (
        "run-tuning",
        ["run", "--tuning", "{f}", "--interface", "virtual", "--duration", "0.3", "--log", "log_new.blf"],
        ".json",
        "tuning.json",
    ),
    ("tuning-set", ["tuning", "set", "{f}", "pid.P=3.2", "--out", "trimmed.json"], ".json", "tuning.json"),
    ("identify-csv", ["identify", "{f}", "--out", "out", "--quiet"], ".csv", "sweep.csv"),
    ("identify-csvgz", ["identify", "{f}", "--out", "out", "--quiet"], ".csv.gz", "sweep_hot.csv.gz"),
    ("identify-blf", ["identify", "{f}", "--out", "out", "--quiet"], ".blf", "run.blf"),
    ("identify-mf4", ["identify", "{f}", "--out", "out", "--quiet"], ".mf4", "run.mf4"),
    ("identify-mat", ["identify", "{f}", "--out", "out", "--quiet"], ".mat", "sweep.mat"),
    ("identify-parquet", ["identify", "{f}", "--out", "out", "--quiet"], ".parquet", "sim.parquet"),
    ("sweep-truth", ["sweep", "--truth", "{f}", "--duration", "1", "--out", "sweep_new.csv"], ".toml", "truth_hot.toml"),
    ("campaign", ["campaign", "{f}", "--out", "camp", "--dry-run"], ".toml", "campaign.toml"),
    (
        "run-eds",
        [
            "run",
            "--tuning",
            "tuning.json",
            "--interface",
            "virtual",
            "--duration",
            "0.3",
            "--transport",
            "canopen",
            "--eds",
            "{f}",
            "--log",
            "log_new.blf",
        ],
        ".eds",
        "remsa_drive.eds",
    ),
    ("simulate-road", ["simulate", "--duration", "0.3", "--road", "{f}", "--out", "out"], ".csv", "road_bump_20mm.csv"),
    ("monitor-blf", ["monitor", "{f}", "--exit-at-end", "--speed", "50"], ".blf", "run.blf"),
]


#: variants that are valid input, so accepted (a case named here is still a finding on a traceback,
#: a message that is not one line, or a hang where "error" expected; "any" allows exit 0 or a refusal)
VALID_VARIANTS = {
    ("params-override", "empty"): "any",  # an override file may be empty: all parameters stay the defaults
    ("params-override", "one_line"): "any",  # one table header and no keys: all defaults
    ("campaign", "empty"): "any",  # an empty campaign file is the default campaign (every key has a default)
    ("campaign", "one_line"): "any",  # one table header and no keys: the default campaign
    ("simulate-road", "truncated"): "any",  # a road CSV cut short at a row is a shorter road
    ("monitor-blf", "truncated"): "any",  # a BLF cut short is replayed as far as it goes; then monitor waits for a browser
}


def input_cases(fx: Path) -> list[Case]:
    cases = []
    for name, argv, suffix, good in READERS:
        good_bytes = (fx / good).read_bytes()
        for kind in _variants(good_bytes, suffix):
            cases.append(
                Case(
                    f"file/{name}/{kind}",
                    [a.replace("{f}", f"in{suffix}") for a in argv],
                    VALID_VARIANTS.get((name, kind), "error"),
                    setup=f"variant:{good}:{suffix}:{kind}",
                    timeout_s=120,
                )
            )
        for kind in SPECIALS:
            if kind == "unreadable" and os.geteuid() == 0:
                continue  # root reads a mode-000 file
            cases.append(
                Case(
                    f"file/{name}/{kind}",
                    [a.replace("{f}", f"in{suffix}") for a in argv],
                    "error",
                    setup=f"special:{suffix}:{kind}",
                    timeout_s=120,
                )
            )
        cases.append(
            Case(
                f"file/{name}/symlink_to_good",
                [a.replace("{f}", f"in{suffix}") for a in argv],
                "any",
                setup=f"symlink:{good}:{suffix}",
                timeout_s=300,
            )
        )
        cases.append(
            Case(
                f"file/{name}/dcb_instead",
                [a.replace("{f}", "remsa_rig.dbc") for a in argv],
                "error",
                setup="copy:remsa_rig.dbc",
                timeout_s=120,
            )
        )
    return cases


def _tamper_tuning(d: dict, how: str):
    if how == "gain_x1.5":
        d["pid"]["P"] *= 1.5
    elif how == "digest_removed":
        d.pop("digest", None)
    elif how == "digest_garbage":
        d["digest"] = "0" * 64
    elif how == "digest_int":
        d["digest"] = 12
    elif how == "gp_param_edited":
        k = next(iter(d["gp"]["params"]))
        d["gp"]["params"][k] = d["gp"]["params"][k] * 1.01
    elif how == "nan_gain":
        d["pid"]["P"] = float("nan")
    elif how == "inf_gain":
        d["pid"]["P"] = float("inf")
    elif how == "huge_int":
        return json.dumps(d).replace(f'"P": {json.dumps(d["pid"]["P"])}', '"P": ' + "9" * 5001)
    elif how == "deep":
        return '{"pid": ' + "[" * 3000 + "]" * 3000 + "}"
    elif how == "duplicate_key":
        return json.dumps(d)[:-1] + ', "pid": {"P": 1}}'
    elif how == "pid_list":
        d["pid"] = [1, 2, 3]
    elif how == "top_list":
        return "[1, 2, 3]"
    elif how == "compensation_unknown":
        d["compensation"] = "telepathy"
    elif how == "string_number":
        d["pid"]["P"] = "3.0"
    elif how == "negative_ts":
        for k in ("Ts", "controller_Ts"):
            if k in d:
                d[k] = -1
        d["pid"]["P"] = -abs(d["pid"]["P"]) - 1
    elif how == "bom":
        return "\ufeff" + json.dumps(d)
    return json.dumps(d)


TAMPERS = [
    "gain_x1.5",
    "digest_removed",
    "digest_garbage",
    "digest_int",
    "gp_param_edited",
    "nan_gain",
    "inf_gain",
    "huge_int",
    "deep",
    "duplicate_key",
    "pid_list",
    "top_list",
    "compensation_unknown",
    "string_number",
    "negative_ts",
    "bom",
]


def tuning_cases() -> list[Case]:
    out = []
    for name, argv, suffix, _good in READERS:
        if suffix != ".json":
            continue
        for how in TAMPERS:
            out.append(
                Case(f"tuning/{name}/{how}", [a.replace("{f}", "t.json") for a in argv], "error", setup=f"tamper:{how}", timeout_s=120)
            )
    return out


def output_cases(mounts: dict) -> list[Case]:
    """Output paths that exist, are links, read-only, on a full disk, under a file, too long."""
    writers = [
        ("simulate", ["simulate", "--duration", "0.3", "--out", "{o}"], "dir"),
        ("params-json", ["params", "--json"], None),
        ("sweep", ["sweep", "--truth", "truth_hot.toml", "--duration", "1", "--out", "{o}"], "file"),
        ("run-log", ["run", "--tuning", "tuning.json", "--interface", "virtual", "--duration", "0.3", "--log", "{o}"], "file"),
        ("codegen", ["codegen", "tuning.json", "--out", "{o}"], "dir"),
        ("tuning-set", ["tuning", "set", "tuning.json", "pid.P=3.2", "--out", "{o}"], "file"),
        ("identify", ["identify", "sweep.csv", "--quiet", "--out", "{o}"], "dir"),
        ("campaign", ["campaign", "campaign.toml", "--dry-run", "--out", "{o}"], "dir"),
    ]
    out = []
    for name, argv, kind in writers:
        if kind is None:
            continue
        # campaign --dry-run writes nothing, so it never touches --out: an --out it could not write
        # (under a file, read-only, full) is accepted, and nothing may appear there
        dry = name == "campaign"
        suffix = {"sweep": ".csv", "run-log": ".blf", "tuning-set": ".json"}.get(name, "")
        o = "target" + suffix
        mk = lambda argv=argv, o=o: [a.replace("{o}", o) for a in argv]  # noqa: E731
        if kind == "file":
            out.append(Case(f"out/{name}/exists", mk(), "error", setup=f"outfile:{o}:exists"))
            out.append(Case(f"out/{name}/exists_force", [*mk(), "--force"], "any", setup=f"outfile:{o}:exists", force=True))
            out.append(Case(f"out/{name}/symlink", mk(), "error", setup=f"outfile:{o}:symlink"))
            out.append(Case(f"out/{name}/symlink_force", [*mk(), "--force"], "error", setup=f"outfile:{o}:symlink", force=True))
            out.append(Case(f"out/{name}/is_dir", mk(), "error", setup=f"outfile:{o}:dir"))
            out.append(Case(f"out/{name}/under_a_file", [a.replace("{o}", "sweep.csv/" + o) for a in argv], "error"))
            out.append(Case(f"out/{name}/trailing_slash", [a.replace("{o}", o + "/") for a in argv], "any"))
        else:
            out.append(Case(f"out/{name}/is_file", mk(), "error", setup=f"outfile:{o}:exists"))
            out.append(Case(f"out/{name}/symlink_to_dir", mk(), "any", setup=f"outfile:{o}:symlink_dir"))
            out.append(Case(f"out/{name}/dir_with_user_file", mk(), "any", setup=f"outfile:{o}:dir_user"))
            out.append(Case(f"out/{name}/dir_with_user_file_force", [*mk(), "--force"], "any", setup=f"outfile:{o}:dir_user", force=True))
            out.append(
                Case(
                    f"out/{name}/under_a_file",
                    [a.replace("{o}", "sweep.csv/x") for a in argv],
                    "any" if dry else "error",
                    writes_nothing=dry,
                )
            )
        out.append(Case(f"out/{name}/name_too_long", [a.replace("{o}", "n" * 300 + suffix) for a in argv], "error"))
        out.append(Case(f"out/{name}/empty", [a.replace("{o}", "") for a in argv], "error"))
        for m in ("ro", "full"):
            if m in mounts:
                out.append(
                    Case(
                        f"out/{name}/{m}",
                        [a.replace("{o}", str(Path(mounts[m]) / "{cid}" / o)) for a in argv],
                        "any" if dry else "error",
                        setup=f"mount:{m}",
                        writes_nothing=dry,
                    )
                )
    return out


def signal_cases(n: int, seed: int = 20) -> list[Case]:
    rng = random.Random(seed)
    cmds = [
        ["simulate", "--duration", "2", "--out", "out"],
        ["params"],
        ["sweep", "--truth", "truth_hot.toml", "--duration", "2", "--out", "sweep_new.csv"],
        ["run", "--tuning", "tuning.json", "--interface", "virtual", "--duration", "1", "--log", "log_new.blf"],
        ["tuning", "set", "tuning.json", "pid.P=3.2", "--out", "trimmed.json"],
        ["busload"],
    ]
    out = []
    for j in range(n):
        argv = cmds[j % len(cmds)]
        sig = rng.choice(["SIGINT", "SIGTERM", "SIGHUP"])
        out.append(
            Case(
                f"signal/{argv[0]}/{j}:{sig}",
                list(argv),
                "signal",
                subprocess=True,
                signal=sig,
                delay_s=round(rng.uniform(0.05, 9.0), 2),
                timeout_s=200,
            )
        )
    return out


def subprocess_sample(cases: list[Case], k: int, seed: int = 7) -> None:
    """A sample of the cases also runs as real subprocesses (what reaches a terminal)."""
    rng = random.Random(seed)
    for c in rng.sample([c for c in cases if c.expect == "error" and not c.subprocess], k):
        c.subprocess = True


# ------------------------------------------------------------------------------------ running
def snapshot(d: Path) -> dict[str, str]:
    out = {}
    for root, dirs, files in os.walk(d, followlinks=False):
        for n in files + [x for x in dirs if os.path.islink(os.path.join(root, x))]:
            p = Path(root) / n
            rel = str(p.relative_to(d))
            try:
                if p.is_symlink():
                    out[rel] = "link:" + os.readlink(p)
                elif p.is_file() and p.stat().st_size < 64 * 1024 * 1024:
                    out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
                else:
                    out[rel] = f"special:{p.stat().st_size}"
            except OSError as exc:
                out[rel] = f"unreadable:{exc.errno}"
    return out


def prepare(c: Case, d: Path, fx: Path, mounts: dict) -> None:
    d.mkdir(parents=True)
    for n in FILES:
        shutil.copy(fx / n, d / n)
    s = c.setup
    if not s:
        return
    kind, *rest = s.split(":")
    if kind == "variant":
        good, suffix, v = rest
        (d / f"in{suffix}").write_bytes(_variants((fx / good).read_bytes(), suffix)[v])
    elif kind == "special":
        suffix, v = rest
        _special(d / f"in{suffix}", v)
    elif kind == "symlink":
        good, suffix = rest
        shutil.copy(fx / good, d / f"good{suffix}")
        (d / f"in{suffix}").symlink_to(f"good{suffix}")
    elif kind == "copy":
        shutil.copy(fx / rest[0], d / rest[0])
    elif kind == "tamper":
        text = _tamper_tuning(json.loads((fx / "tuning.json").read_text()), rest[0])
        (d / "t.json").write_text(text, encoding="utf-8")
    elif kind == "outfile":
        o, how = rest
        if how == "exists":
            (d / o).write_text("a user's file\n")
        elif how == "symlink":
            (d / "victim.txt").write_text("the link's target, a user's file\n")
            (d / o).symlink_to("victim.txt")
        elif how == "dir":
            (d / o).mkdir()
        elif how == "symlink_dir":
            (d / "realdir").mkdir()
            (d / o).symlink_to("realdir")
        elif how == "dir_user":
            (d / o).mkdir()
            (d / o / "notes.txt").write_text("a user's notes\n")
            (d / o / "manifest.json").write_text('{"mine": true}\n')
    elif kind == "mount":
        m = Path(mounts[rest[0]]) / c.cid.replace("/", "_")
        if rest[0] == "full":
            m.mkdir(parents=True, exist_ok=True)
    c.argv = [a.replace("{cid}", c.cid.replace("/", "_")) for a in c.argv]


def _run_forked(c: Case, d: Path) -> tuple[int | None, str, float]:
    from remsa_tune.cli import main

    out_f, err_f = d.parent / (d.name + ".stdout"), d.parent / (d.name + ".stderr")
    sys.stdout.flush()
    sys.stderr.flush()
    t0 = time.monotonic()
    pid = os.fork()
    if pid == 0:  # the child: what `remsa-tune ARGS` runs
        code = 1
        try:
            os.setpgid(0, 0)
            os.chdir(d)
            fo, fe = os.open(out_f, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), os.open(err_f, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fo, 1)
            os.dup2(fe, 2)
            sys.stdout = io.TextIOWrapper(os.fdopen(1, "wb", closefd=False), write_through=True)
            sys.stderr = io.TextIOWrapper(os.fdopen(2, "wb", closefd=False), write_through=True)
            sys.argv = ["remsa-tune", *c.argv]
            try:
                code = main(c.argv)
                code = 0 if code is None else int(code)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:
                traceback.print_exc()
                code = 1
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)
    code = _wait(pid, c.timeout_s)
    return code, err_f.read_text(errors="replace") if err_f.exists() else "", time.monotonic() - t0


def _wait(pid: int, timeout_s: float) -> int | None:
    deadline = time.monotonic() + timeout_s
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.monotonic() > deadline:
            try:
                os.killpg(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(pid, 0)
            return None
        time.sleep(0.05)


def _run_subprocess(c: Case, d: Path) -> tuple[int | None, str, float, bool | None]:
    t0 = time.monotonic()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen(
        [sys.executable, "-m", "remsa_tune.cli", *c.argv],
        cwd=d,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
        start_new_session=True,
    )
    first = None
    if c.signal:
        time.sleep(c.delay_s)
        first = p.poll() is not None
        if not first:
            p.send_signal(getattr(signal, c.signal))
    try:
        _, err = p.communicate(timeout=c.timeout_s)
        code = p.returncode
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        _, err = p.communicate()
        code = None
    return code, err.decode(errors="replace"), time.monotonic() - t0, first


PARTIAL = (".tmp", ".partial", "~")


def classify(c: Case, code, err: str, before: dict, after: dict, first) -> tuple[list[str], list[str]]:
    kinds, detail = [], []
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    if "Traceback (most recent call last)" in err:
        kinds.append("traceback")
        detail.append(lines[-1][:300] if lines else "")
    if code is None:
        if c.expect == "error":
            kinds.append("hang")
            detail.append(f"still running after {c.timeout_s:g} s")
        else:
            kinds.append("slow")  # an accepted edge value that runs long: reported apart, not a finding
    elif c.expect == "signal":
        sig = getattr(signal, c.signal)
        want = {0} if first else {128 + sig, -sig}
        if code not in want:
            kinds.append("signal_exit")
            detail.append(f"exit {code}, expected {sorted(want)}")
        if not first and code == 128 + sig and (not lines or not lines[-1].startswith("remsa-tune:")):
            kinds.append("message")
            detail.append("no one-line message after the signal")
    else:
        refused = code in c.codes or code == 2
        if c.expect == "error" and code == 0:
            kinds.append("accepted")
            detail.append("exit 0 for input that must be refused")
        elif code not in (0, *c.codes, 2) and "traceback" not in kinds:
            kinds.append("exit_code")
            detail.append(f"exit {code}")
        if refused:
            err_lines = [ln for ln in lines if ln.startswith("remsa-tune: error:")]
            if len(err_lines) != 1 or lines[-1] != err_lines[0]:
                kinds.append("message")
                detail.append(f"{len(lines)} stderr lines, {len(err_lines)} 'remsa-tune: error:' lines")
    changed = [k for k in before if k in after and after[k] != before[k]]
    gone = [k for k in before if k not in after]
    new = [k for k in after if k not in before]
    if (changed or gone) and not c.force:
        kinds.append("overwritten")
        detail.append(f"changed {changed[:5]} gone {gone[:5]}")
    if c.force and any(k.endswith(("victim.txt", "notes.txt")) or "realdir" in k for k in changed + gone):
        kinds.append("overwritten")
        detail.append(f"--force touched a user's file: {(changed + gone)[:5]}")
    partial = [k for k in new if Path(k).name.startswith(".") or any(Path(k).name.endswith(s) or s + "-" in Path(k).name for s in PARTIAL)]
    if partial and code is None and c.expect != "error":
        detail.append(f"killed at its time-out (SIGKILL), which left {partial[:3]}: not a finding")
    elif partial:
        kinds.append("partial")
        detail.append(f"left {partial[:5]}")
    if c.writes_nothing and new and not partial:
        kinds.append("written")
        detail.append(f"new files from a command that writes nothing: {new[:5]}")
    if code is not None and code != 0 and c.expect == "error" and new and not partial:
        kinds.append("written_on_refusal")
        detail.append(f"new files after a refusal: {new[:5]}")
    return kinds, detail


def run_case(c: Case, root: Path, fx: Path, mounts: dict) -> Result:
    d = root / "cases" / c.cid.replace("/", "_").replace(" ", "_")[:200]
    try:
        prepare(c, d, fx, mounts)
    except Exception as exc:  # a case this machine cannot set up
        return Result(c.cid, c.argv, c.expect, None, 0.0, f"setup failed: {exc}", ["setup"], [], str(d))
    watch = [d] + [Path(mounts[m]) / c.cid.replace("/", "_") for m in ("full",) if m in mounts and f"mount:{m}" == c.setup]
    before = {f"{i}:{k}": v for i, w in enumerate(watch) for k, v in snapshot(w).items()}
    first = None
    if c.subprocess:
        code, err, secs, first = _run_subprocess(c, d)
    else:
        code, err, secs = _run_forked(c, d)
    after = {f"{i}:{k}": v for i, w in enumerate(watch) for k, v in snapshot(w).items()}
    kinds, detail = classify(c, code, err, before, after, first)
    for p in d.rglob("*"):  # (a mode-000 input) so that the folder can be removed later
        if p.exists() and not p.is_symlink():
            p.chmod(0o755 if p.is_dir() else 0o644)
    return Result(c.cid, c.argv, c.expect, code, round(secs, 2), err[-600:], kinds, detail, str(d), first)


def _mount(root: Path) -> dict:
    """A read-only and a 64 kB tmpfs, if this process may mount (root)."""
    mounts = {}
    if os.geteuid() != 0 or not shutil.which("mount"):
        return mounts
    for name, opts in (("ro", "ro,size=64k"), ("full", "size=64k")):
        m = root / f"mnt-{name}"
        m.mkdir(exist_ok=True)
        if subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(m)], capture_output=True).returncode == 0:
            mounts[name] = str(m)
    if "full" in mounts:  # fill it to the last few kB, so that any output runs out of space
        with open(Path(mounts["full"]) / "filler", "wb") as f:
            try:
                f.write(b"\0" * (60 * 1024))
            except OSError:
                pass
    return mounts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="folder of the pass (default: a new temporary folder)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", default="", help="run only the cases whose id contains this (several: comma-separated)")
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="skip the first N cases (to finish a pass whose budget was spent)")
    ap.add_argument("--signals", type=int, default=36, help="how many signal cases")
    ap.add_argument("--values", type=int, default=380, help="how many of the option-value cases (a seeded sample)")
    ap.add_argument("--budget-s", type=float, default=0, help="stop starting cases after this many seconds (0: none)")
    a = ap.parse_args()
    # a shell's background job ignores SIGINT, and its children inherit that: a remsa-tune started so keeps
    # ignoring Ctrl-C, as POSIX programs do. The signal cases need the disposition of a terminal's command.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    root = Path(a.out or tempfile.mkdtemp(prefix="hostile-pass-")).absolute()
    root.mkdir(parents=True, exist_ok=True)
    fx = REPO / ".hostile-fixtures" if False else root / "fixtures"
    t0 = time.monotonic()
    make_fixtures(fx)
    # the libraries the commands import, imported once before the children are forked
    import remsa_tune.campaign  # noqa: F401
    import remsa_tune.identify.workflow  # noqa: F401
    import remsa_tune.rig.workflow  # noqa: F401
    import remsa_tune.sim.simulate  # noqa: F401

    mounts = _mount(root)
    try:
        return _pass(a, root, fx, mounts, t0)
    finally:
        for m in mounts.values():
            subprocess.run(["umount", "-l", m], capture_output=True)


def _pass(a, root: Path, fx: Path, mounts: dict, t0: float) -> int:
    values = value_cases(option_table())
    values = random.Random(3).sample(values, min(a.values, len(values)))
    cases = values + input_cases(fx) + tuning_cases() + output_cases(mounts) + signal_cases(a.signals)
    subprocess_sample(cases, 24)
    if a.only:
        cases = [c for c in cases if any(o in c.cid for o in a.only.split(","))]
    cases = cases[a.start :]
    if a.limit:
        cases = cases[: a.limit]
    print(
        f"{len(cases)} cases ({sum(c.subprocess for c in cases)} as subprocesses), "
        f"fixtures in {time.monotonic() - t0:.0f} s; mounts: {sorted(mounts)}",
        flush=True,
    )
    results: list[Result] = []
    lock = threading.Lock()

    def one(c: Case) -> Result | None:
        if a.budget_s and time.monotonic() - t0 > a.budget_s:
            return None  # not run: the pass's time budget is spent
        r = run_case(c, root, fx, mounts)
        with lock:
            results.append(r)
            bad = [k for k in r.kinds if k != "slow"]
            if bad:
                print(f"  FINDING {r.cid}: {','.join(bad)} (exit {r.exit}) {'; '.join(r.detail)[:200]}", flush=True)
            if len(results) % 50 == 0:
                print(f"  {len(results)}/{len(cases)} cases, {time.monotonic() - t0:.0f} s", flush=True)
        return r

    with ThreadPoolExecutor(max(1, min(a.jobs, 2))) as ex:
        list(ex.map(one, cases))
    findings = [r for r in results if any(k != "slow" for k in r.kinds)]
    by_kind: dict[str, int] = {}
    for r in findings:
        for k in set(r.kinds) - {"slow"}:
            by_kind[k] = by_kind.get(k, 0) + 1
    slow = sum("slow" in r.kinds for r in results)
    clean = len(results) - len(findings)
    (root / "findings.json").write_text(json.dumps([asdict(r) for r in findings], indent=1), encoding="utf-8")
    (root / "results.json").write_text(json.dumps([asdict(r) for r in results], indent=1), encoding="utf-8")
    print(
        f"\n{len(results)} cases in {time.monotonic() - t0:.0f} s: {clean} clean "
        f"({100 * clean / max(1, len(results)):.1f} %), {len(findings)} findings"
    )
    for k, n in sorted(by_kind.items(), key=lambda kv: -kv[1]):
        print(f"  {k:<20} {n}")
    if slow:
        print(f"  (accepted edge values still running at their time-out, not counted as findings: {slow})")
    if len(results) < len(cases):
        print(f"  ({len(cases) - len(results)} cases not run: the --budget-s of {a.budget_s:g} s was spent)")
    print(f"findings: {root / 'findings.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
