"""Command-line interface: a thin layer over the library (params, analysis, sim, reports)."""

from __future__ import annotations

from . import _early  # first: a Ctrl-C during the imports is kept, not a traceback  # isort: skip

import argparse
import logging
import os
import re
import sys

from . import __version__
from .errors import InfeasibleError, UserError
from .inputs import bounded
from .params import PAPER_LOADS_N_S_M
from .scenario import CONVENTIONS, Scenario

#: the library's scenario defaults: every road and scenario option below defaults to these
SCENARIO = Scenario()


class _Parser(argparse.ArgumentParser):
    """argparse with a bad option as one line (what, where, and where to look), exit 2."""

    def error(self, message):
        cmd = self.prog.split(" ", 1)[1] + ": " if " " in self.prog else ""
        raise UserError(f"{cmd}{message} (see {self.prog} --help)")


def _path(text: str) -> str:
    """A file or folder option: an empty string (an unset shell variable) is refused, never read as '.'."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path (an unset variable?)")
    return text


def _overrides(g, base: str, example: str) -> None:
    """--override FILE and --set NAME=VALUE, laid over ``base`` (the --params or the --truth file)."""
    g.add_argument(
        "--override", metavar="FILE", type=_path, action="append", default=[], help=f"partial parameter file laid over {base} (repeatable)"
    )
    g.add_argument(
        "--set", metavar="NAME=VALUE", action="append", default=[], dest="sets", help=f"override one parameter, e.g. --set {example}"
    )


#: the compensation modes (models.modes' registry, which tests/test_modes.py holds this to; listed here so
#: that the parser is built without importing the model)
COMPENSATIONS = ("none", "inverse", "mf", "preview")


def _param_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("parameters")
    g.add_argument("--params", metavar="FILE", type=_path, help="complete parameter file (default: built-in nominal, data/nominal.toml)")
    _overrides(g, "--params", "k_h=2e13 (repeatable; SI units)")


def _tuned_param_args(p: argparse.ArgumentParser) -> None:
    """--params and --plant-differs on a command that takes a tuning, which carries its own model."""
    g = p.add_argument_group("parameters")
    g.add_argument(
        "--params",
        metavar="FILE",
        type=_path,
        help="complete parameter file (default: the model the tuning carries; without a tuning, the built-in nominal)",
    )
    _overrides(g, "--params", "k_h=2e13 (repeatable; SI units)")
    g.add_argument(
        "--plant-differs",
        action="store_true",
        help="the plant is not the model the tuning was made on: use --params as the plant (refused otherwise)",
    )


def _cem_profile_arg(g) -> None:
    g.add_argument(
        "--cem-profile",
        metavar="SPEC",
        help="c_em over the run instead of --cem: square:LOW:HIGH:PERIOD_S, skyhook:LOW:HIGH:PERIOD_S, or a CSV of time_s,c_em_N_s_m",
    )


def _road_file_arg(g) -> None:
    g.add_argument(
        "--road",
        metavar="FILE",
        help="a road profile instead of the ISO 8608 generator: CSV, Parquet or .mat with time_s,z_road_m "
        "or distance_m,z_road_m (driven at --speed-kmh)",
    )


def _truth_overrides(p: argparse.ArgumentParser) -> None:
    """--override/--set on a command whose parameters are a truth file (--truth), not --params."""
    _overrides(p.add_argument_group("truth parameters"), "--truth", "twin.oil_temp_C=70 (repeatable)")


def _sensor_noise_arg(p: argparse.ArgumentParser, which: str) -> None:
    p.add_argument(
        "--sensor-noise",
        type=float,
        nargs=2,
        default=None,
        metavar=("DEG", "N"),
        help=f"std of the lever-angle [deg] and force [N] readings {which}; 0 0 for ideal sensors)",
    )


def _target_args(p: argparse.ArgumentParser, rms: str = "12 A", delay: str = "1 ms") -> None:
    """The verdict's targets (remsa_tune.verdict.Targets); None: the command's default."""
    g = p.add_argument_group("verdict targets (pass/fail per load and overall)")
    g.add_argument("--target-g", type=float, metavar="PCT", help="least fit ratio g (default 95 %%)")
    g.add_argument("--target-rms", type=float, metavar="A", help=f"largest RMS current (default {rms})")
    g.add_argument("--target-peak", type=float, metavar="A", help="largest commanded peak current (default 60 %% of i_sat: 42 A)")
    g.add_argument("--target-saturated-pct", type=float, metavar="PCT", help="largest time at the drive limit (default 0.01 %%)")
    g.add_argument("--target-delay-ms", type=float, metavar="MS", help=f"least delay margin at the drive input (default {delay})")


def _targets(args, params, **defaults):
    """The verdict's targets from the --target-* options over ``defaults`` (Targets fields)."""
    from .verdict import Targets

    given = {
        "fit_ratio_min_pct": args.target_g,
        "rms_current_max_A": args.target_rms,
        "peak_command_max_A": args.target_peak,
        "saturated_max_pct": args.target_saturated_pct,
        "delay_margin_min_ms": args.target_delay_ms,
    }
    return Targets(**{**defaults, **{k: v for k, v in given.items() if v is not None}}).resolved(params.bench.i_sat)


def _say_verdict(v: dict, what: str = "load") -> None:
    """The verdict's line on stdout; each missed target on stderr as a warning."""
    from .verdict import failures, summary_line

    _say(summary_line(v, what))
    miss = failures(v)
    if miss:
        _warn([f"{len(miss)} target{'s' if len(miss) > 1 else ''} missed (first: {miss[0]}); the verdict above lists them"])


def _out_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", type=_path, help="output folder (default: a new remsa-out/<command>-<time>/)")
    p.add_argument("--force", action="store_true", help="allow overwriting existing output files")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout")


def _scenario_args(p: argparse.ArgumentParser, cem_default: float = SCENARIO.c_em_N_s_m) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--cem", type=float, default=cem_default, metavar="N*s/m", help="REmSA damping c_em (default %(default)g)")
    g.add_argument("--compensation", default=SCENARIO.compensation, choices=COMPENSATIONS, help="default %(default)s")
    _road_file_arg(g)
    g.add_argument("--road-class", default=SCENARIO.road_class, metavar="A-H", help="ISO 8608 class (default %(default)s)")
    g.add_argument("--speed-kmh", type=float, default=SCENARIO.speed_kmh, help="vehicle speed [km/h] (default %(default)g)")
    g.add_argument(
        "--road-convention",
        default=SCENARIO.road_convention,
        choices=CONVENTIONS,
        help="road amplitude: paper (eq 14 as printed: the paper's operating point) or iso8608 "
        "(a correctly scaled ISO 8608 road, which saturates this bench's drive); default %(default)s",
    )
    g.add_argument("--duration", type=float, default=SCENARIO.duration_s, metavar="S", help="duration [s] (default %(default)g, max 3600)")
    g.add_argument("--seed", type=int, default=SCENARIO.seed, help="road noise seed (default %(default)s; 0 to 2**63-1)")


#: the rig options of run and sweep (a sweep with any of them runs over CAN)
RIG_OPTIONS = (
    "interface",
    "channel",
    "bitrate",
    "clock",
    "arm",
    "no_twin",
    "log",
    "angle_limit_deg",
    "pressure_max_bar",
    "pressure_min_bar",
    "overrun_ms",
    "rt_priority",
    "cpu",
    "require_rt",
)


def _transport_args(p) -> None:
    """How the drive is commanded: the native DRIVE_CMD frame or a CiA 402 drive over CANopen (docs/canopen.md)."""
    p.add_argument(
        "--transport",
        default="native",
        choices=("native", "canopen"),
        help="the drive's protocol: native (DRIVE_CMD, data/remsa_rig.dbc; default) or canopen (CiA 402, SYNC-driven PDOs)",
    )
    p.add_argument("--eds", metavar="FILE", type=_path, help="the drive's EDS file (its PDO mapping), with --transport canopen")


def _rig_args(parser: argparse.ArgumentParser, log_default: str, defaults: bool = True, title: str | None = None):
    """The bus, watchdog-limit and real-time options of the rig loop (run, sweep), in a group
    ``title`` (returned) if given. ``defaults`` False: every option defaults to None (so that a
    command can tell whether one was given)."""
    d = (lambda v: v) if defaults else (lambda v: None)
    p = parser.add_argument_group(title) if title else parser
    p.add_argument(
        "--interface",
        metavar="NAME",
        help="python-can interface (virtual: the twin answers in-process); default: python-can's configuration",
    )
    p.add_argument("--channel", metavar="NAME", help="python-can channel")
    p.add_argument("--bitrate", type=int, help="bit rate for real interfaces")
    p.add_argument(
        "--clock",
        choices=("wall", "lockstep"),
        help="wall: 4 kHz real time (default on a real interface); lockstep: one tick per sensor frame (default on virtual)",
    )
    p.add_argument("--arm", action="store_true", default=d(False), help="required to command current on a non-virtual interface")
    p.add_argument(
        "--no-twin",
        action="store_true",
        default=d(False),
        help="on the virtual interface, do not start the in-process twin (another process serves it)",
    )
    p.add_argument(
        "--log", metavar="PATH", type=_path, help="CAN log (BLF by default; .asc/.csv/.log by extension); default " + log_default
    )
    p.add_argument("--angle-limit-deg", type=float, default=d(8.0), help="watchdog lever-angle limit (default 8 deg)")
    p.add_argument("--pressure-max-bar", type=float, default=d(60.0), help="over-pressure limit (default 60 bar)")
    p.add_argument("--pressure-min-bar", type=float, default=d(2.0), help="cavitation limit (default 2 bar)")
    g = parser.add_argument_group("real time (wall clock)")
    g.add_argument(
        "--overrun-ms",
        type=float,
        default=d(20.0),
        metavar="MS",
        help="stop when a tick starts this late, or this long of commands in a row miss their deadline (default 20 ms, at most 100)",
    )
    g.add_argument("--rt-priority", type=int, metavar="N", help="SCHED_FIFO priority 1-99 for the loop, with locked memory")
    g.add_argument("--cpu", type=int, metavar="K", help="pin the loop to CPU K")
    g.add_argument(
        "--require-rt",
        action="store_true",
        default=d(False),
        help="refuse to run when real-time scheduling is refused (default: one warning line, then run)",
    )
    return p


def _rig_settings(args, params):
    """(Limits, RtOptions, Watchdog) of the rig options, checked (UserError naming the option)."""

    from .rig.rt import RtOptions
    from .rig.safety import Limits, Watchdog

    def given(name, default):
        v = getattr(args, name)
        return default if v is None else v

    d = Limits()
    limits = Limits(
        given("angle_limit_deg", d.angle_max_deg),
        given("pressure_max_bar", d.pressure_max_bar),
        given("pressure_min_bar", d.pressure_min_bar),
    ).checked(params)
    rt_opts = RtOptions(priority=args.rt_priority, cpu=args.cpu, require=bool(args.require_rt)).checked()
    Ts = params.controller.Ts
    overrun_ms = given("overrun_ms", 20.0)
    bounded("overrun_ms", overrun_ms, Ts * 1e3, 100.0, "ms", fields=(), say="--overrun-ms {value:g}: must be in {lo:g}..{hi:g} ms")
    watchdog = Watchdog(overrun_late_s=overrun_ms / 1e3, overrun_misses=max(1, round(overrun_ms / 1e3 / Ts)))
    return limits, rt_opts, watchdog


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="remsa-tune",
        description="Hardware-in-the-loop testing of rotary electromagnetic "
        "shock absorbers on an electro-hydrostatic bench (after Tornabene et al., IEEE Access "
        "2024): model, identify, tune, generate code, run the rig loop over CAN.",
    )
    ap.add_argument("--version", action="version", version=f"remsa-tune {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "demo",
        help="the whole chain on built-in defaults: analysis, simulation, sweep, identify, robust tuning, codegen, rig loop on the twin",
    )
    p.add_argument("--out", metavar="DIR", type=_path, help="output folder (default: a new remsa-demo/<time>/)")
    _param_args(p)

    p = sub.add_parser(
        "campaign", help="a whole test campaign from one file, resumable: sweeps, identify, tune, codegen, verification runs, HTML report"
    )
    p.add_argument("file", metavar="campaign.toml", type=_path, help="the campaign file (see the README)")
    p.add_argument(
        "--out",
        metavar="DIR",
        type=_path,
        help="campaign folder (default remsa-out/campaign-<file stem>/; a second "
        "call with the same folder resumes and repeats no finished stage)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan with the predicted current and feasibility of every run; move nothing"
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler for the tuning's scenario maps")
    p.add_argument("--json", action="store_true", help="print the plan or the stage records as JSON")

    p = sub.add_parser("analyse", aliases=["analyze"], help="bench FRF (Fig 5) and HiL poles (Fig 6)")
    p.add_argument(
        "--cem",
        type=float,
        nargs="+",
        default=list(PAPER_LOADS_N_S_M),
        metavar="N*s/m",
        help="REmSA damping values (default 0 500 1000 1500)",
    )
    p.add_argument("--tuning", metavar="FILE", type=_path, help="tuning.json from optimise (its controller and G_p model)")
    _out_args(p)
    _param_args(p)

    p = sub.add_parser("simulate", help="run the HiL loop on a road: fit ratio, current, tracking plot")
    _scenario_args(p)
    p.add_argument("--tuning", metavar="FILE", type=_path, help="tuning.json from optimise (its controller and G_p model)")
    _sensor_noise_arg(p, "of the real-time side (default: the parameter file's [sensors] table, noise and quantisation")
    _cem_profile_arg(p)
    p.add_argument("--format", default="csv", choices=("csv", "parquet"), help="time-history format (default csv)")
    p.add_argument("--plot", action="store_true", help="also draw the tracking plot (Fig 8; adds about 1 s)")
    _out_args(p)
    _tuned_param_args(p)

    p = sub.add_parser(
        "sweep",
        help="record the closed-loop sine sweep (section III-A): on the digital twin, or over CAN through the rig loop with any rig option",
    )
    p.add_argument(
        "--truth",
        metavar="FILE",
        type=_path,
        help="truth parameter file with an optional [twin] table: the offline "
        "twin, or the in-process twin on the virtual bus (default: built-in data/truth_hot.toml)",
    )
    p.add_argument("--out", metavar="FILE", type=_path, required=True, help="sweep file to write (.csv or .csv.gz)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.add_argument("--duration", type=float, default=30.0, metavar="S", help="record length [s] (default 30)")
    p.add_argument("--chirp", default="log", choices=("lin", "log"), help="frequency law (default log)")
    p.add_argument("--amplitude-deg", type=float, default=0.5, metavar="DEG", help="reference amplitude (default 0.5)")
    p.add_argument("--f0-hz", type=float, default=1.0, metavar="HZ", help="start frequency (default 1)")
    p.add_argument("--f1-hz", type=float, default=30.0, metavar="HZ", help="end frequency (default 30)")
    p.add_argument("--cem", type=float, default=0.0, metavar="N*s/m", help="REmSA damping during the sweep (default 0)")
    p.add_argument("--force", action="store_true", help="allow overwriting existing files")
    g = _rig_args(
        p,
        "<out>.blf beside the sweep; the loop's signals go to <log>.signals.csv, the events to <log>.events.json",
        defaults=False,
        title="over CAN (any of these runs the sweep through the rig loop, as run does)",
    )
    g.add_argument(
        "--params", metavar="FILE", type=_path, help="the rig's parameter file: its PID, Ts and i_sat (default: the built-in nominal)"
    )
    p.add_argument("--json", action="store_true", help="print the result (over CAN: the loop's summary) as JSON")
    _truth_overrides(p)

    p = sub.add_parser("identify", help="fit k_h, c_h, c_p, F_c (or any bench parameter) to sweep recordings")
    p.add_argument(
        "sweeps",
        nargs="+",
        metavar="SWEEP",
        type=_path,
        help="sweep recording(s): CSV (.csv, .csv.gz), Parquet, "
        "MATLAB .mat (v5, v7.3), MDF4 (.mf4) or the rig loop's BLF/ASC log; several are fitted jointly",
    )
    p.add_argument(
        "--validate", metavar="SWEEP", type=_path, action="append", default=[], help="held-out recording(s) for the validation fit"
    )
    p.add_argument(
        "--free", metavar="NAME", action="append", default=[], help="free one more parameter (repeatable; default free: k_h, c_h, c_p, F_c)"
    )
    p.add_argument("--fix", metavar="NAME", action="append", default=[], help="fix a default-free parameter (repeatable)")
    p.add_argument("--bound", metavar="NAME=LO:HI", action="append", default=[], help="bound a free parameter (SI)")
    p.add_argument(
        "--map",
        metavar="STD=NAME[:UNIT]",
        action="append",
        default=[],
        help="signal names and units, e.g. i_in_A=Iq:mA,theta_deg=Angle:rad,p_a_bar=PA:kPa",
    )
    p.add_argument(
        "--reference",
        metavar="SPEC",
        help="CAN logs: the sweep reference, chirp:AMP_DEG:F0_HZ:F1_HZ:lin|log "
        "or a table with a theta_ref_deg column (default: the log's <stem>.signals.csv)",
    )
    p.add_argument(
        "--cem",
        type=float,
        metavar="N*s/m",
        help="REmSA damping during the sweep (default: the recording's header c_em_N_s_m, else 0; a contradicting header is refused)",
    )
    p.add_argument(
        "--structure",
        default="auto",
        choices=("auto", "base", "lag", "vc", "lag+vc"),
        help="model structure: base, + free drive lag tau_drive, + free friction smoothing v_c; "
        "auto (default) picks by BIC and reports why",
    )
    p.add_argument("--resample", action="store_true", help="resample non-uniform records onto the model's Ts grid")
    p.add_argument("--no-current", action="store_true", help="fit the lever angle only (not the drive current)")
    p.add_argument("--truth", metavar="FILE", type=_path, help="truth file of a twin recording: report the errors against it")
    p.add_argument("--quiet", action="store_true", help="no iteration progress on stderr")
    p.add_argument("--out", metavar="DIR", type=_path, help="output folder (default: a new remsa-out/identify-<time>/)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite existing outputs",
    )
    p.add_argument(
        "--accept-implausible",
        action="store_true",
        help="write identified.toml even when the evidence says the fit is plausibly wrong (below 90 %%, a parameter "
        "at its bound, a poor validation fit, parameters the data do not separate, a current scale that contradicts K_in)",
    )
    _param_args(p)

    p = sub.add_parser("optimise", aliases=["optimize"], help="tune PID, G_d and G_p for tracking and current")
    p.add_argument("--robust", action="store_true", help="across the REmSA load range (default: at c_em = 0 only, as the paper does)")
    p.add_argument(
        "--compensation",
        default="mf",
        choices=("mf", "preview"),
        help="mf (default), or preview: the MF tuning, then the preview's lead scanned on it (docs/preview.md)",
    )
    p.add_argument("--out", metavar="FILE", type=_path, default="tuning.json", help="tuning file to write (default tuning.json)")
    p.add_argument("--report", metavar="DIR", type=_path, help="report folder (default: <out>_report/ beside the tuning)")
    p.add_argument(
        "--cem",
        type=float,
        nargs="+",
        default=list(PAPER_LOADS_N_S_M),
        metavar="N*s/m",
        help="loads to tune on with --robust (default 0 500 1000 1500)",
    )
    p.add_argument("--seeds", type=int, default=5, help="road seeds of the time-domain check (default 5)")
    p.add_argument(
        "--no-schedule", action="store_true", help="one fixed G_p (its load optimised) instead of G_p scheduled on the commanded c_em"
    )
    p.add_argument("--objective", default="worst", choices=("worst", "mean"), help="over the loads (default worst)")
    p.add_argument(
        "--rms-ratio",
        type=float,
        default=1.3,
        help="RMS current limit at every load, relative to the paper tuning at c_em = 0 (default 1.3)",
    )
    p.add_argument("--min-damping", type=float, default=0.01, help="least damping ratio of any HiL pole (default 0.01)")
    p.add_argument(
        "--no-variants",
        action="store_true",
        help="do not require robustness to oil-temperature drift (k_h x1.1/c_h x0.7 and k_h x0.9/c_h x1.3)",
    )
    p.add_argument("--truth", metavar="FILE", type=_path, help="also evaluate the tuning on this plant (e.g. a twin's truth)")
    _sensor_noise_arg(p, "the tuning must live with (default: the parameter file's [sensors] table")
    p.add_argument(
        "--delay-margin-ms",
        type=float,
        default=1.0,
        metavar="MS",
        help="delay margin at the drive input every load must keep (default 1 ms)",
    )
    p.add_argument("--rms-max", type=float, default=12.0, metavar="A", help="absolute RMS current budget beside --rms-ratio (default 12 A)")
    p.add_argument(
        "--peak-max-pct", type=float, default=60.0, metavar="PCT", help="largest commanded peak current, %% of i_sat (default 60 %%: 42 A)"
    )
    p.add_argument("--no-bound", action="store_true", help="skip the optimal-control tracking bound in the report (saves ~30 s)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="Dask scheduler for the scenario map (default: a local cluster; 'synchronous' runs in-process)",
    )
    p.add_argument("--road-class", default=SCENARIO.road_class, metavar="A-H")
    p.add_argument("--speed-kmh", type=float, default=SCENARIO.speed_kmh)
    p.add_argument(
        "--road-convention",
        default=SCENARIO.road_convention,
        choices=CONVENTIONS,
        help="road amplitude (default %(default)s: the paper's operating point)",
    )
    p.add_argument("--force", action="store_true", help="allow overwriting the tuning file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _target_args(p, rms="--rms-max", delay="--delay-margin-ms")
    _param_args(p)

    p = sub.add_parser("capability", help="road class x speed: predicted g and current, and where the drive saturates")
    p.add_argument("--tuning", metavar="FILE", type=_path, help="tuning.json (default: the parameter file's own controller)")
    p.add_argument("--classes", nargs="+", default=["A", "B", "C", "D"], metavar="A-H", help="ISO 8608 classes")
    p.add_argument("--speeds", type=float, nargs="+", default=[10.0, 20.0, 30.0, 50.0, 70.0, 90.0, 130.0], metavar="KM/H")
    p.add_argument("--cem", type=float, nargs="+", default=[0.0], metavar="N*s/m", help="REmSA loads (default 0)")
    p.add_argument(
        "--road-convention",
        default=SCENARIO.road_convention,
        choices=CONVENTIONS,
        help="default %(default)s (the paper's operating point); iso8608: correctly scaled roads",
    )
    p.add_argument(
        "--max-saturated-pct", type=float, default=0.1, help="saturation share above which a scenario is infeasible (default 0.1 %%)"
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler (default: a local cluster)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _out_args(p)
    _target_args(p)
    _param_args(p)

    p = sub.add_parser("codegen", help="C code of the real-time step for a tuning: sources, header, library, test program")
    p.add_argument("tuning", metavar="TUNING", type=_path, help="tuning.json from optimise")
    p.add_argument("--out", metavar="DIR", type=_path, default="build", help="build folder (default build/)")
    p.add_argument(
        "--cem",
        type=float,
        default=0.0,
        metavar="N*s/m",
        help="the c_em input's default in the constants (a scheduled MF step takes c_em every tick; default 0)",
    )
    p.add_argument("--force", action="store_true", help="overwrite a non-empty build folder")
    p.add_argument("--override-gate", action="store_true", help="generate code for a tuning the deployment gate refuses (recorded)")
    p.add_argument(
        "--fmu",
        action="store_true",
        help="also an FMI 2.0 co-simulation FMU of the same step (<out>/remsa_rt_tick_<mode>.fmu, sources inside)",
    )
    p.add_argument("--json", action="store_true", help="print the build (folder, library, test program, manifest) as JSON")
    _tuned_param_args(p)

    p = sub.add_parser("tuning", help="hand trimming of a tuning, re-checked by the deployment gate")
    tsub = p.add_subparsers(dest="tuning_command", metavar="ACTION", required=True)
    q = tsub.add_parser("set", help="apply named changes (pid.P=3.2 gd.p4=600), re-run the gate and the robustness checks, write")
    q.add_argument("tuning", metavar="TUNING", type=_path, help="tuning.json (its digest is verified)")
    q.add_argument("changes", nargs="+", metavar="NAME=VALUE", help="pid.*, gd.*, gp.c_em_N_s_m or gp.params.* in SI units")
    q.add_argument("--out", metavar="FILE", type=_path, required=True, help="the trimmed tuning to write")
    q.add_argument("--force", action="store_true", help="allow overwriting --out")
    q.add_argument("--json", action="store_true", help="print the changes, the gate's figures and the before/after figures as JSON")
    _param_args(q)

    p = sub.add_parser("busload", help="CAN bus load of the rig loop at 4 kHz, classic CAN or CAN FD")
    p.add_argument("--bitrate", type=float, default=1e6, help="nominal bit rate [bit/s] (default 1e6)")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switch")
    p.add_argument("--data-bitrate", type=float, default=5e6, help="CAN FD data bit rate [bit/s] (default 5e6)")
    p.add_argument("--typical", action="store_true", help="without worst-case bit stuffing")
    p.add_argument("--accept-overload", action="store_true", help="accept a configuration above 80 %% (exit 0)")
    p.add_argument("--json", action="store_true", help="print the frames, the load and whether it is accepted as JSON")

    p = sub.add_parser("run", help="the rig loop: compiled step over CAN against the rig or its digital twin")
    p.add_argument("--tuning", metavar="FILE", type=_path, required=True, help="tuning.json from optimise (its digest is verified)")
    _rig_args(
        p, "remsa-out/run-<time>/run.blf; decoded signals go beside it (<stem>.csv, or <stem>.signals.csv when the log itself is .csv)"
    )
    p.add_argument("--truth", metavar="FILE", type=_path, help="plant of the in-process twin (default: the parameter file)")
    p.add_argument(
        "--build",
        metavar="DIR",
        type=_path,
        help="use this codegen build of the tuning (default: generate one); a folder that is not one is refused unless --force",
    )
    p.add_argument("--force", action="store_true", help="allow overwriting existing log files and rebuilding --build")
    p.add_argument("--override-gate", action="store_true", help="arm a tuning the deployment gate refuses (recorded in events.json)")
    p.add_argument("--json", action="store_true", help="print the run's summary (figures, timing, safe stop, files, exit code) as JSON")
    p.add_argument(
        "--monitor",
        nargs="?",
        type=int,
        const=5006,
        metavar="PORT",
        help="serve the live monitor page on http://127.0.0.1:PORT/ (default 5006; 0: a free port); its Stop button stops as Ctrl-C does",
    )
    _transport_args(p)
    g = p.add_argument_group("scenario")
    g.add_argument(
        "--cem", type=float, default=SCENARIO.c_em_N_s_m, metavar="N*s/m", help="REmSA damping c_em, sent in REMSA_CMD (default 0)"
    )
    _cem_profile_arg(g)
    _road_file_arg(g)
    g.add_argument("--road-class", default=SCENARIO.road_class, metavar="A-H")
    g.add_argument("--speed-kmh", type=float, default=SCENARIO.speed_kmh)
    g.add_argument("--road-convention", default=SCENARIO.road_convention, choices=CONVENTIONS, help="default %(default)s")
    g.add_argument("--duration", type=float, default=SCENARIO.duration_s, metavar="S")
    g.add_argument("--seed", type=int, default=SCENARIO.seed)
    _target_args(p)
    _tuned_param_args(p)

    p = sub.add_parser("twin", help="serve the digital twin on a CAN bus as its own process")
    p.add_argument("--interface", metavar="NAME", required=True, help="python-can interface, e.g. remote")
    p.add_argument("--channel", metavar="NAME", help="e.g. 127.0.0.1:54701 for python-can-remote")
    p.add_argument("--bitrate", type=int)
    p.add_argument("--truth", metavar="FILE", type=_path, help="truth parameter file (default: the nominal file)")
    p.add_argument("--clock", default="lockstep", choices=("wall", "lockstep"))
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--max-seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help='print {"steps": ...} as JSON on stdout when it stops')
    _transport_args(p)
    _truth_overrides(p)

    p = sub.add_parser(
        "rtcheck",
        help="this machine's scheduling latency at 4 kHz (cyclictest-like), with and "
        "without the real-time options: is 4 kHz realistic here?",
    )
    p.add_argument("--seconds", type=float, default=3.0, help="measuring time per mode (default 3 s)")
    p.add_argument("--rt-priority", type=int, default=50, metavar="N", help="SCHED_FIFO priority (default 50)")
    p.add_argument("--cpu", type=int, metavar="K", help="pin to CPU K")
    p.add_argument("--work-us", type=float, default=100.0, help="time the loop's work needs per tick (default 100 us)")
    p.add_argument("--json", action="store_true", help="print the latencies of every mode and the verdict as JSON")

    p = sub.add_parser("monitor", help="replay a finished run's CAN log (BLF) in the live monitor page")
    p.add_argument("log", metavar="LOG", type=_path, help="the run's CAN log (run.blf); its signal table beside it adds theta_ref")
    p.add_argument("--port", type=int, default=5006, help="serve on http://127.0.0.1:PORT/ (default 5006; 0: free)")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed, x real time (default 1)")
    p.add_argument("--exit-at-end", action="store_true", help="exit when the replay ends (default: serve until Stop or Ctrl-C)")
    _param_args(p)

    p = sub.add_parser("params", help="print the resolved parameters (validates files and --set)")
    p.add_argument("--json", action="store_true", help='print {"source", "parameters": {name: {value, unit, group}}} as JSON')
    _param_args(p)
    return ap


def _warn(warnings) -> None:
    """Each warning of a result (metrics.result_warnings) as one line on stderr."""
    for w in warnings:
        print(f"remsa-tune: warning: {w}", file=sys.stderr)


def _check(option: str, values, lo: float, hi: float, unit: str = "", low_open: bool = False) -> None:
    """Each value of an option is a finite number within [lo, hi] (or (lo, hi]); else one UserError."""
    rel = ">" if low_open else ">="
    for v in values if isinstance(values, (list, tuple)) else [values]:
        say = f"{{label}} {{value:g}}: must be {rel} {{lo:g}} and <= {{hi:g}}{' ' + unit if unit else ''}"
        bounded(option, v, lo, hi, unit, low_open=low_open, fields=(), say=say)


def _limits():
    """The scenario bounds (``scenario.MAX_*``)."""
    from . import scenario

    return scenario


def _tuning(path):
    if not path:
        return None
    from .rig.workflow import known_mode
    from .tuning import load_tuning

    return known_mode(load_tuning(path), path)


def _setup(params, mode, c_em, tuning):
    from .tuning import controller_setup

    return controller_setup(params, mode, c_em, tuning)


def _params(args):
    from .params import resolve

    return resolve(args.params, args.override, args.sets)


def _given_params(args):
    """--params/--override/--set as given (checked before the tuning is read), or None."""
    return _params(args) if (args.params or args.override or args.sets) else None


def _tuned_params(args, tuning, given):
    """The parameters of a command with a tuning: the model it carries, or --params where the user
    states that the plant differs (tuning.Tuning.params_for); without a tuning, _params."""
    if tuning is None:
        return given if given is not None else _params(args)
    return tuning.params_for(given, args.plant_differs)


def _cem_profile(args):
    from .cem_profile import CemProfile

    return CemProfile.parse(args.cem_profile) if getattr(args, "cem_profile", None) else None


def cmd_params(args) -> int:
    from .params import dumps_params, param_info

    p = _params(args)
    if args.json:
        from .reports.output import to_json

        info = param_info()
        print(
            to_json(
                {
                    "source": p.source,
                    "parameters": {k: {"value": v, "unit": info[k]["unit"], "group": info[k]["group"]} for k, v in p.as_dict().items()},
                }
            )
        )
        return 0
    sys.stdout.write(dumps_params(p))
    return 0


def cmd_analyse(args) -> int:
    from . import analysis
    from .reports import plots
    from .reports.output import claim, run_dir, to_json

    params = _params(args)
    _check("--cem", args.cem, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    tuning = _tuning(args.tuning)
    out = run_dir(args.out, "analyse")  # refuse an unusable folder before the work
    res = analysis.analyse(params, cems=args.cem, tuning=tuning)
    from .margins import margins_over_loads

    res["margins"] = [m.as_dict() for m in margins_over_loads(params, tuning, args.cem)]  # MF, drive input
    freqs = analysis.default_freqs(params)
    frfs = {}
    for m in ("none", "inverse", "mf"):
        plant, model = _setup(params, m, args.cem[0], tuning)
        frfs[m] = (freqs, analysis.bench_frf(plant, m, args.cem[0], freqs, model=model))
    poles: dict[str, dict] = {}
    for m in ("none", "mf"):
        poles[m] = {}
        for c in args.cem:
            plant, model = _setup(params, m, c, tuning)
            poles[m][c] = analysis.hil_poles(plant, m, c, model=model)
    plant = plots.plant_label(params) + (f", tuning {args.tuning}" if args.tuning else "")
    files = {
        "bode_png": plots.bode(frfs, claim(out / "bode_fig5.png", args.force), c_em=args.cem[0], plant=plant),
        "poles_png": plots.poles(poles, claim(out / "poles_fig6.png", args.force), plant=plant),
    }
    res["files"] = files
    if args.json:
        print(to_json(res))
        return 0
    print(f"parameters: {params.source}")
    print(f"{'compensation':<13} {'c_em [N·s/m]':>12}  {'FRF peak':>17}  unstable HiL poles")
    for r in res["hil"]:
        up = ", ".join(f"{p['freq_hz']:.2f} Hz (Re {p['real_per_s']:+.2f}/s)" for p in r["unstable_poles"]) or "none (stable)"
        pk = r["frf_peak"]
        print(f"{r['compensation']:<13} {r['cem']:>12g}  {pk['db']:+6.1f} dB @ {pk['freq_hz']:5.2f} Hz  {up}")
    gp = res["gp"]
    print(
        "G_p(s) = k1 (s+z1) / (s (s+p1) (s^2+a1 s+a2)), theta_l[rad]/i_in[A], from the model at c_em = "
        f"{params.compensation.gp_cem:g} N·s/m:"
    )
    print("  " + ", ".join(f"{k} = {v:.4g}" for k, v in gp.items() if k != "integrator_root"))
    print("margins of the MF loop at the drive input (python-control):")
    for m in res["margins"]:
        fmt = lambda v, k=1.0: "inf" if v is None else f"{v * k:.2f}"  # noqa: E731
        print(
            f"  c_em {m['c_em_N_s_m']:>6g} N·s/m: gain {fmt(m['gain_margin_db'])} dB, phase {fmt(m['phase_margin_deg'])} "
            f"deg, delay {fmt(m['delay_margin_s'], 1e3)} ms at {m['crossover_hz']:.2f} Hz; sensor noise costs "
            f"{m['noise_current_A_per_deg']:.1f} A/deg and {m['noise_current_A_per_N']:.3f} A/N (RMS)"
        )
    for v in files.values():
        print(f"wrote {v}")
    return 0


def cmd_simulate(args) -> int:
    from .reports import plots
    from .reports.output import claim, run_dir, to_json, write_table
    from .sim.simulate import Scenario, simulate

    given = _given_params(args)
    tuning = _tuning(args.tuning)
    params = _tuned_params(args, tuning, given)
    sc = Scenario(
        c_em_N_s_m=args.cem,
        cem_profile=_cem_profile(args),
        compensation=args.compensation,
        road_class=args.road_class,
        speed_kmh=args.speed_kmh,
        road_convention=args.road_convention,
        duration_s=args.duration,
        seed=args.seed,
        road_file=args.road,
        sensor_noise_deg=args.sensor_noise[0] if args.sensor_noise else None,
        sensor_noise_N=args.sensor_noise[1] if args.sensor_noise else None,
    ).validate()
    res = simulate(params, sc, tuning=tuning)
    sc = res.scenario
    out = run_dir(args.out, "simulate")
    stem = f"sim_{sc.compensation}_cem{sc.c_em_N_s_m:g}_{sc.road_class.upper()}{sc.speed_kmh:g}_{sc.road_convention}_s{sc.seed}"
    files = {"history": write_table(res.columns(), claim(out / f"{stem}.{args.format}", args.force), args.force)}
    if args.plot:
        files["tracking_png"] = plots.tracking(
            res, claim(out / f"{stem}.png", args.force), plant=plots.plant_label(params), i_sat_A=params.bench.i_sat
        )
    summary = {**res.summary(), "params": params.source, "tuning": args.tuning, "files": files}
    _warn(res.metrics["warnings"])
    if args.json:
        print(to_json(summary))
        return 0
    m = res.metrics
    print(
        f"HiL simulation: {plots.LABELS[sc.compensation]}, c_em = {sc.c_em_N_s_m:g} N·s/m, ISO-{sc.road_class.upper()} "
        f"{sc.speed_kmh:g} km/h ({sc.road_convention} road), {sc.duration_s:g} s, seed {sc.seed}"
    )
    print(f"  fit ratio g vs quarter-car stroke demand : {m['fit_ratio_pct']:.2f} %")
    print(f"  fit ratio g vs G_d-filtered reference    : {m['fit_ratio_gd_pct']:.2f} %")
    print(
        f"  input-motor current RMS / peak           : {m['rms_current_A']:.2f} A / {m['peak_current_A']:.1f} A"
        f"  (commanded peak {m['peak_command_A']:.1f} A, limit {params.bench.i_sat:g} A)"
    )
    print(f"  time saturated                           : {m['saturated_pct']:.2f} %")
    print(f"  RMS road / stroke demand                 : {m['rms_road_mm']:.2f} mm / {m['rms_stroke_demand_mm']:.2f} mm")
    up = ", ".join(f"{p['freq_hz']:.2f} Hz (Re {p['real_per_s']:+.2f}/s)" for p in m["unstable_poles"])
    print(f"  stable                                   : {'yes' if m['stable'] else 'NO'}" + (f" — unstable poles {up}" if up else ""))
    for v in files.values():
        print(f"wrote {v}")
    return 0


def _truth(path, sets=(), overrides=(), default="truth_hot.toml"):
    from .params import resolve
    from .resources import data_path

    return resolve(path or data_path(default), overrides, sets)


def cmd_sweep(args) -> int:
    _check("--seed", args.seed, 0, 2**63 - 1)
    _check("--duration", args.duration, 0.0, _limits().MAX_DURATION_S, "s", low_open=True)
    if any(getattr(args, name) not in (None, False) for name in (*RIG_OPTIONS, "params")):
        from .rig.safety import StopRequest, stop_on_signals

        stop = StopRequest()
        with stop_on_signals(stop):  # a signal is a stop request from here on (as for run)
            return _sweep_over_can(args, stop)
    from .rig.sweep import record_on_twin

    path = record_on_twin(_truth(args.truth, args.sets, args.override), _sweep_spec(args), args.out, seed=args.seed, force=args.force)
    if args.json:
        from .reports.output import to_json

        print(to_json({"files": {"sweep": path}}))
    else:
        print(f"wrote {path}")
    return 0


def _sweep_spec(args):
    from .rig.sweep import SweepSpec

    return SweepSpec(
        amplitude_deg=args.amplitude_deg,
        f0_hz=args.f0_hz,
        f1_hz=args.f1_hz,
        chirp=args.chirp,
        duration_s=args.duration,
        c_em_N_s_m=args.cem,
    )


def _sweep_over_can(args, stop) -> int:
    from .params import resolve
    from .rig.sweep import run_sweep

    params = resolve(args.params, [], [])
    limits, rt_opts, watchdog = _rig_settings(args, params)
    twin_truth = _truth(args.truth, args.sets, args.override)
    res = run_sweep(
        params,
        _sweep_spec(args),
        out_path=args.out,
        interface=args.interface,
        channel=args.channel,
        bitrate=args.bitrate,
        clock=args.clock,
        arm=bool(args.arm),
        twin_truth=twin_truth,
        with_twin=not args.no_twin,
        seed=args.seed,
        force=args.force,
        log_path=args.log,
        watchdog=watchdog,
        limits=limits,
        rt_options=rt_opts,
        stop_request=stop,
    )
    from .rig.loop import bus_config
    from .rig.workflow import sensor_noise_report

    sw = res.summary["sweep"]
    iface = bus_config(args.interface, args.channel, args.bitrate, bool(args.arm))["interface"]
    noise = sensor_noise_report(params, twin_truth, iface, not args.no_twin)
    code = _rig_report(args, res.reason, res.exit_code, res.summary, res.files, {"sweep": sw, "sensor_noise": noise}, what="sweep")
    if not args.json and not sw["complete"] and sw["file"]:
        _say(f"  the sweep did not complete: what it recorded is in {sw['file']} (not under {args.out})")
    return code or res.exit_code


def _parse_bounds(items) -> dict:
    out = {}
    for item in items:
        try:
            name, rng = item.split("=", 1)
            lo, hi = (float(v) for v in rng.split(":", 1))
        except ValueError:
            raise UserError(f"--bound {item}: expected NAME=LO:HI, for example --bound k_h=1e12:1e14") from None
        out[name.strip()] = (lo, hi)
    return out


def _sig(lo: float, hi: float, v: float) -> int:
    """Significant digits that make an interval's ends and its centre differ when printed."""
    import math

    half = abs(hi - lo) / 2
    if not (half > 0 and math.isfinite(half)) or v == 0:
        return 5
    return max(4, min(12, math.ceil(math.log10(abs(v) / half)) + 2))


def _cem_said(rep: dict) -> str:
    """identify's c_em per recording, and where it came from."""
    cs, srcs = rep["c_em_N_s_m"], rep["c_em_source"]
    cs, srcs = (cs, srcs) if isinstance(cs, list) else ([cs], [srcs])
    said = {"header": "stated in the recording", "option": "--cem", "load cell": "estimated from the load-cell force", "default": "default"}
    return ", ".join(f"{c:.5g} N*s/m ({said[s]})" for c, s in zip(cs, srcs))


def cmd_identify(args) -> int:
    import logging

    from .identify.data import parse_map
    from .identify.fit import DEFAULT_FREE, FitOptions
    from .identify.workflow import ImplausibleIdentification, run_identify
    from .reports.output import run_dir, to_json

    params = _params(args)
    free = [n for n in DEFAULT_FREE if n not in args.fix]
    for item in args.free:
        free += [n.strip() for n in item.split(",") if n.strip() and n.strip() not in free]
    unknown_fix = [n for n in args.fix if n not in DEFAULT_FREE and n not in free]
    if unknown_fix:
        raise UserError(f"--fix {unknown_fix[0]}: not a free parameter (free by default: {', '.join(DEFAULT_FREE)})")
    bounds = _parse_bounds(args.bound)
    for n in bounds:
        if n not in free:
            raise UserError(f"--bound {n}: not a free parameter; free it with --free {n}")
    if args.cem is not None:
        bounded("cem", args.cem, 0.0, fields=(), say="--cem {value}: must be a damping >= 0 N*s/m")
    opts = FitOptions(
        free=tuple(free), bounds=bounds, use_current=not args.no_current, progress=not args.quiet, c_em=args.cem, structure=args.structure
    )
    if not args.quiet:
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    truth = _truth(args.truth) if args.truth else None
    out = run_dir(args.out, "identify")
    try:
        rep = run_identify(
            params,
            args.sweeps,
            out,
            validation_paths=args.validate,
            opts=opts,
            truth=truth,
            column_map=parse_map(args.map),
            resample=args.resample,
            force=args.force,
            reference=args.reference,
            accept_implausible=args.accept_implausible,
        )
    except ImplausibleIdentification as exc:
        exc.args = (f"{exc}; --accept-implausible writes it anyway",)
        raise
    for w in rep["warnings"]:
        print(f"remsa-tune: warning: {w}", file=sys.stderr)
    for note in rep["notes"]:
        print(f"remsa-tune: {note}", file=sys.stderr)
    if args.json:
        print(to_json(rep))
        return 0
    info = __import__("remsa_tune.params", fromlist=["param_info"]).param_info()
    print(f"identified from {', '.join(args.sweeps)} in {rep['seconds']:.2f} s ({rep['iterations']} iterations), c_em = {_cem_said(rep)}")
    print(f"  structure {rep['structure']['reason']}")
    rows = []
    for n, v in rep["parameters"].items():
        (lo, hi), (lo_m, hi_m) = v["ci95"], v["ci95_model"]
        d = max(_sig(lo, hi, v["value"]), _sig(lo_m, hi_m, v["value"]))
        row = [
            n,
            f"{v['value']:#.{d}g}",
            f"[{v['ci95'][0]:#.{d}g}, {v['ci95'][1]:#.{d}g}]",
            f"[{v['ci95_model'][0]:#.{d}g}, {v['ci95_model'][1]:#.{d}g}]",
            info[n]["unit"],
        ]
        if truth is not None:
            row += [f"{rep['truth'][n]:#.{d}g}", f"{rep['error_pct'][n]:+.2f} %" if rep["error_pct"][n] is not None else "-"]
        rows.append(row)
    head = ["parameter", "value", "95 % interval (noise)", "95 % interval (model error)", "unit"]
    if truth is not None:
        head += ["truth", "error"]
    widths = [max(len(r[c]) for r in [head, *rows]) for c in range(len(head))]
    unit_col = head.index("unit")
    for r in [head, *rows]:
        print(("  " + "  ".join(c.ljust(w) if k in (0, unit_col) else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths)))).rstrip())
    val = rep["validation_fit_pct"]
    fit = rep["fit_pct"]
    print(
        "  fit (1 - NRMSE) of the lever angle: "
        + (f"{fit:.2f}" if isinstance(fit, float) else ", ".join(f"{f:.2f}" for f in fit))
        + " %"
        + (f", validation {val:.2f} %" if isinstance(val, float) else "")
    )
    from .identify.fit import residual_colour

    w = rep["whiteness"]
    print(
        f"  residual autocorrelation: max {w['max_abs_autocorr']:.3f} over {w['lags']} lags (white-noise bound "
        f"{w['bound_95']:.4f}, the sensor noise through the loop alone {w.get('noise_autocorr_max', float('nan')):.4f}): "
        + residual_colour(w)
        + ("" if rep["intervals_trustworthy"] else ": the noise intervals are NOT trustworthy, use the model-error ones")
    )
    sn = rep["sensors"]
    print(
        "  sensors: "
        + ", ".join(
            f"{k} = {sn[k]:.4g}"
            for k in ("angle_noise_deg", "angle_lsb_deg", "force_noise_N", "force_lsb_N", "pressure_noise_bar", "pressure_lsb_bar")
        )
        + (f" (defaults kept: {', '.join(sn['defaults_kept'])})" if sn["defaults_kept"] else "")
    )
    gp = rep["gp"]
    print(
        "  G_p(s) = k1 (s+z1) / (s (s+p1) (s^2+a1 s+a2)): " + ", ".join(f"{k} = {v:.4g}" for k, v in gp.items() if k != "integrator_root")
    )
    for v in rep["files"].values():
        print(f"wrote {v}")
    return 0


def cmd_optimise(args) -> int:
    from .optimise.robust import RobustOptions
    from .optimise.workflow import run_robust
    from .reports.output import to_json

    params = _params(args)
    cems = tuple(args.cem) if args.robust else (0.0,)
    _check("--cem", cems, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    if not 1 <= args.seeds <= 100:
        raise UserError(f"--seeds {args.seeds}: need 1 to 100 road seeds")
    if args.sensor_noise:  # the bounds of a scenario's sensor noise (Scenario.validate)
        _limits().Scenario(sensor_noise_deg=args.sensor_noise[0], sensor_noise_N=args.sensor_noise[1]).validate()
    _check("--rms-ratio", args.rms_ratio, 0.0, 1e3, low_open=True)
    _check("--min-damping", args.min_damping, 0.0, 0.99)
    _check("--speed-kmh", args.speed_kmh, 0.0, _limits().MAX_SPEED_KMH, "km/h", low_open=True)
    _check("--delay-margin-ms", args.delay_margin_ms, 0.0, 1e3, "ms")
    _check("--rms-max", args.rms_max, 0.0, 1e4, "A", low_open=True)
    _check("--peak-max-pct", args.peak_max_pct, 0.0, 100.0, "%", low_open=True)
    opts = RobustOptions(
        cems=cems,
        scheduled=not args.no_schedule,
        objective=args.objective,
        rms_ratio=args.rms_ratio,
        min_damping=args.min_damping,
        road_class=args.road_class,
        speed_kmh=args.speed_kmh,
        road_convention=args.road_convention,
        progress=not args.quiet,
        variants=((1.0, 1.0),) if args.no_variants else RobustOptions().variants,
        sensor_noise=tuple(args.sensor_noise) if args.sensor_noise else None,
        delay_margin_min_s=args.delay_margin_ms * 1e-3,
        rms_max_A=args.rms_max,
        peak_command_max_fraction=args.peak_max_pct / 100,
    )
    peak_A = args.peak_max_pct / 100 * params.bench.i_sat
    targets = _targets(args, params, rms_current_max_A=args.rms_max, delay_margin_min_ms=args.delay_margin_ms, peak_command_max_A=peak_A)
    truth = _truth(args.truth) if args.truth else None
    if truth is not None:
        from .twin import effective_params

        truth = effective_params(truth)
    rep = run_robust(
        params,
        args.out,
        opts,
        seeds=args.seeds,
        truth=truth,
        scheduler=args.scheduler,
        bound=not args.no_bound,
        report_dir=args.report,
        force=args.force,
        targets=targets,
    )
    if args.compensation == "preview":  # the lead on the MF tuning just written: the preview tuning replaces it
        from .optimise.preview_lead import choose_lead
        from .tuning import load_tuning

        road = {"road_class": args.road_class, "speed_kmh": args.speed_kmh, "road_convention": args.road_convention}
        mf = load_tuning(rep["tuning"])
        pv, scan = choose_lead(mf.params_for(), mf, cems, seeds=tuple(range(min(args.seeds, 3))), rms_max_A=args.rms_max, **road)
        pv.write(rep["tuning"], force=True)
        rep["preview"] = {**scan, "scan": {f"{k * 1e3:g} ms": {f"{c:g}": v for c, v in per.items()} for k, per in scan["scan"].items()}}
    if args.json:
        print(to_json(rep))
        return 0  # the verdict is in the JSON; refusing a tuning is the deployment gate's job
    a = rep["achieved"]
    gp = "scheduled on the commanded c_em" if rep["scheduled"] else f"built at c_em = {rep['gp_cem']:g} N·s/m"
    print(f"tuned in {rep['optimiser']['seconds']:.1f} s ({rep['optimiser']['iterations']} iterations); G_p {gp}")
    print("  PID: " + ", ".join(f"{k} = {v:.4g}" for k, v in rep["pid"].items()))
    print("  G_d: " + ", ".join(f"{k} = {v:.5g}" for k, v in rep["gd"].items()))
    print(f"  {'c_em [kN·s/m]':>13}  {'paper RMS [A]':>13} {'paper g [%]':>11}  {'optimised RMS [A]':>17} {'g [%] mean (worst)':>19}")
    for c, v in rep["tables"]["optimised"].items():
        p = rep["tables"]["paper"].get(c, {})
        print(
            f"  {c / 1000:>13g}  {p.get('rms_current_A_mean', float('nan')):>13.2f} {p.get('fit_ratio_pct_mean', float('nan')):>11.1f}"
            f"  {v['rms_current_A_mean']:>17.2f} {v['fit_ratio_pct_mean']:>10.2f} ({v['fit_ratio_pct_worst']:.2f})"
        )
    print(
        f"  worst g: tuned loads/seeds {a['worst_fit_ratio_pct_tuned']:.2f} %, held-out loads/seeds "
        f"{a['worst_fit_ratio_pct_held_out']:.2f} %; RMS current <= {a['max_rms_ratio_to_baseline_cem0']:.2f} x the paper "
        f"tuning at c_em = 0 ({a['baseline_rms_current_A_cem0']:.2f} A)"
    )
    if "worst_fit_ratio_pct_on_truth" in a:
        print(f"  on the true plant: worst g {a['worst_fit_ratio_pct_on_truth']:.2f} %")
    if "preview" in rep:
        pv = rep["preview"]
        print(f"  preview: lead {pv['lead_s'] * 1e3:g} ms; worst g over seeds (simulate on the model), MF = lead 0:")
        for lead, per in pv["scan"].items():
            print(f"  {lead:>8}  " + "  ".join(f"c_em {c}: {v['fit_ratio_pct_worst']:.2f} %" for c, v in per.items()))
    _say_verdict(rep["verdict"])
    print(f"wrote {rep['tuning']} and {rep['report']['report_md']}")
    return 0


def cmd_capability(args) -> int:
    from .capability import capability_map, plot_map
    from .models.road import roughness_coefficient
    from .reports.output import claim, run_dir, to_json

    params = _params(args)
    tuning = _tuning(args.tuning)
    for c in args.classes:
        roughness_coefficient(c, params.road.n0)
    _check("--speeds", args.speeds, 0.0, _limits().MAX_SPEED_KMH, "km/h", low_open=True)
    _check("--cem", args.cem, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    _check("--max-saturated-pct", args.max_saturated_pct, 0.0, 100.0, "%")
    from .reports.plots import plant_label

    targets = _targets(args, params)
    plot_label = plant_label(params)
    out = run_dir(args.out, "capability")  # refuse an unusable folder before the map
    rows = capability_map(
        params,
        tuning,
        [c.upper() for c in args.classes],
        args.speeds,
        args.cem,
        args.road_convention,
        max_saturated_pct=args.max_saturated_pct,
        scheduler=args.scheduler,
        progress=not args.quiet,
    )
    sn = params.sensors  # what both the linear expectation and the time-domain runs assume
    noise = {"angle_std_deg": sn.angle_std_deg, "force_std_N": sn.force_std_N}
    from .capability import map_verdict
    from .margins import margins_over_loads

    dm = {m.c_em_N_s_m: m.delay_margin_s for m in margins_over_loads(params, tuning, args.cem)}
    verdict = map_verdict(rows, targets, dm)
    files = {}
    for c in args.cem:
        files[f"map_cem{c:g}"] = plot_map(
            rows,
            claim(out / f"capability_cem{c:g}.png", args.force),
            c,
            f"plant {plot_label}, {'tuning ' + args.tuning if args.tuning else 'its own controller'}"
            f", c_em = {c:g} N·s/m, {args.road_convention} road, sensor noise {sn.angle_std_deg:.4f} deg / {sn.force_std_N:.2f} N",
            verdict,
        )
    flagged = [r for r in rows if r["warnings"]]
    if flagged:
        _warn(
            [
                f"{len(flagged)} of {len(rows)} scenarios saturate the drive more than 1 % of the time or exceed the "
                "bench's stroke (each row's 'warnings' says which)"
            ]
        )
    if args.json:
        print(to_json({"scenarios": rows, "sensor_noise": noise, "files": files, "verdict": verdict}))
        return 0
    print(f"{'road':<6} {'km/h':>5} {'c_em':>6}  {'g [%]':>7} {'RMS [A]':>8} {'peak command [A]':>16} {'saturated':>10}  feasible  targets")
    for r, v in zip(rows, verdict["per_load"]):
        g = f"{r['fit_ratio_pct']:.1f}" if r["feasible"] else "—"
        feas = "ok" if r["feasible"] else f"INFEASIBLE: {r['reason']}"
        print(
            f"ISO-{r['road_class']:<2} {r['speed_kmh']:>5g} {r['c_em_N_s_m']:>6g}  {g:>7} {r['rms_current_A']:>8.1f} "
            f"{r['peak_command_A']:>16.0f} {r['saturated_pct']:>9.1f}%  {'PASS' if v['pass'] else 'FAIL'}  {feas}"
        )
    _say_verdict(verdict, "scenario")
    for v in files.values():
        print(f"wrote {v}")
    return 0


def _deployment_gate(tuning, params, loads, road, override: bool) -> dict:
    """The deployment gate (remsa_tune.gate) before code generation or arming; --override-gate (and only
    it: --force only overwrites) overrides it. The record names the option that overrode it."""
    from . import gate

    rep = gate.check(tuning, params, loads, road=road)
    if not rep.ok and not override:
        gate.require(rep)
    if not rep.ok:
        print(f"remsa-tune: warning: deployment gate overridden by --override-gate: {rep.failures[0].line()}", file=sys.stderr)
    return {**rep.as_dict(), "overridden": not rep.ok, "overridden_by": "override_gate" if not rep.ok else None}


def cmd_codegen(args) -> int:
    from .codegen.build import generate
    from .models.road import coefficients as road_coefficients
    from .reports.output import to_json
    from .rig.workflow import load_verified_tuning
    from .sim.simulate import Scenario

    _check("--cem", args.cem, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    given = _given_params(args)
    tuning = load_verified_tuning(args.tuning)  # code for a target: only what optimise wrote
    params = _tuned_params(args, tuning, given)
    sc = tuning.scenarios or {}
    d = Scenario()
    road = (sc.get("road_class", d.road_class), sc.get("speed_kmh", d.speed_kmh), sc.get("road_convention", d.road_convention))
    gain, omega0, _ = road_coefficients(params, *road)
    loads = sorted({float(args.cem), *(float(c) for c in sc.get("c_em_N_s_m", []))})
    deployment = _deployment_gate(tuning, params, loads, road, args.override_gate)
    b = generate(
        tuning, params, args.out, c_em=args.cem, force=args.force, road_gain=gain, omega0=omega0, deployment=deployment, fmu=args.fmu
    )
    if args.json:
        print(to_json({"folder": b.folder, "library": b.library, "test_program": b.test_program, "manifest": b.manifest}))
        return 0
    print(f"generated {b.manifest['function']} ({b.manifest['nx_rt']} states) for tuning {b.manifest['tuning_digest']}")
    carried = "the model the tuning carries" if b.manifest["model"]["carried_by_tuning"] else "a plant that differs from the tuning's model"
    sched = "G_p scheduled on the c_em of each tick" if b.manifest["scheduled"] else f"G_p built at c_em = {tuning.gp_cem:g} N·s/m"
    print(f"  model: {b.manifest['model']['source']} ({carried}); {sched}")
    for f in b.manifest["files"]:
        print(f"  {b.folder / f}")
    print(f"  {b.folder / 'manifest.json'}")
    if b.manifest.get("fmu"):
        print(f"FMI 2.0 co-simulation FMU: {b.folder / b.manifest['fmu']['file']}")
    return 0


def cmd_tuning(args) -> int:
    """`tuning set`: the library's trim (remsa_tune.trim) and a table of the change at every load."""
    from .reports.output import to_json
    from .rig.workflow import load_verified_tuning
    from .trim import parse_changes, trim

    original, params = load_verified_tuning(args.tuning), _params(args)
    rep = trim(original, parse_changes(args.changes), params, args.out, force=args.force)
    if args.json:
        print(to_json(rep))
        return 0
    changed = ", ".join(f"{k} {v['from']:g} -> {v['to']:g}" for k, v in rep["changed"].items())
    print(f"trimmed tuning {rep['from_digest']} -> {rep['digest']}: {changed}; gate passed")
    print("c_em [N*s/m]   g [%] (change)    RMS [A] (change)   peak [A] (change)")
    for c, a in rep["after"].items():
        b = rep["before"][c]
        cols = [(a[k], a[k] - b[k]) for k in ("fit_ratio_pct", "rms_current_A", "peak_current_A")]
        print(f"{c:>12} " + "  ".join(f"{v:8.2f} ({d:+7.2f})" for v, d in cols))
    print(f"wrote {rep['tuning']}")
    return 0


def cmd_busload(args) -> int:
    from .can_frames import bus_load
    from .reports.output import to_json

    r = bus_load(args.bitrate, args.fd, args.data_bitrate, worst_case=not args.typical)
    over = r["load_pct"] > 80.0
    if args.json:
        print(to_json({**r, "accepted": not over or args.accept_overload}))
    else:
        kind = (
            f"CAN FD {args.bitrate / 1e6:g}/{args.data_bitrate / 1e6:g} Mbit/s" if args.fd else f"classic CAN {args.bitrate / 1e6:g} Mbit/s"
        )
        print(f"{kind}, {'typical' if args.typical else 'worst-case'} bit stuffing, 4 kHz loop:")
        for f in r["frames"]:
            print(f"  {f['frame']:<10} {f['dlc']} B at {f['rate_hz']:>6g} Hz: {f['frame_us']:6.1f} us/frame, {f['load_pct']:5.1f} %")
        print(f"  bus load {r['load_pct']:.1f} %")
    if over and not args.accept_overload:
        print(
            f"remsa-tune: error: bus load {r['load_pct']:.1f} % is above 80 %; use a faster bus (--fd) or pass --accept-overload",
            file=sys.stderr,
        )
        return 2
    return 0


def _say(*lines: str, err: bool = False) -> None:
    """Print, but never fail on a closed terminal (SIGHUP): the run's files hold the result."""
    try:
        print(*lines, sep="\n", file=sys.stderr if err else sys.stdout, flush=True)
    except OSError:
        pass


def cmd_run(args) -> int:
    from .rig.safety import StopRequest, stop_on_signals

    stop = StopRequest()
    with stop_on_signals(stop):  # from here on a signal is a stop request, never a traceback or a kill
        code = _run(args, stop)
    return code


def _run(args, stop) -> int:
    from .reports.output import run_dir
    from .rig.can_io import check_loop_on_bus
    from .rig.loop import bus_config
    from .rig.workflow import load_verified_tuning, run_rig, sensor_noise_report
    from .sim.simulate import Scenario

    given = _given_params(args)
    tuning = load_verified_tuning(args.tuning)
    params = _tuned_params(args, tuning, given)
    sc = Scenario(
        c_em_N_s_m=args.cem,
        cem_profile=_cem_profile(args),
        compensation=tuning.compensation,
        road_class=args.road_class,
        speed_kmh=args.speed_kmh,
        road_convention=args.road_convention,
        duration_s=args.duration,
        seed=args.seed,
        road_file=args.road,
    ).validate()
    limits, rt_opts, watchdog = _rig_settings(args, params)
    targets = _targets(args, params)
    cfg = bus_config(args.interface, args.channel, args.bitrate, args.arm)  # refuse before writing anything
    check_loop_on_bus(params.controller.Ts, sc.c_em_N_s_m, cfg)
    deployment = _deployment_gate(tuning, params, [sc.c_em_N_s_m], (sc.road_class, sc.speed_kmh, sc.road_convention), args.override_gate)
    log = args.log or str(run_dir(None, "run") / "run.blf")
    truth = _truth(args.truth) if args.truth else None  # the twin applies its oil temperature itself
    extra = {"deployment_gate": deployment, "sensor_noise": sensor_noise_report(params, truth, cfg["interface"], not args.no_twin)}
    mon = None
    if args.monitor is not None:  # the live monitor, in its own process
        from .monitor.process import Monitor

        mon = Monitor(args.monitor, title=log).start()  # logs "live monitor on URL"
    try:
        res = run_rig(
            tuning,
            params,
            sc,
            interface=args.interface,
            channel=args.channel,
            bitrate=args.bitrate,
            clock=args.clock,
            log_path=log,
            arm=args.arm,
            twin_truth=truth,
            with_twin=not args.no_twin,
            limits=limits,
            build_dir=args.build,
            force=args.force,
            force_build=args.force,
            rt_options=rt_opts,
            watchdog=watchdog,
            stop_request=stop,
            telemetry=mon.link if mon else None,
            stop_event=mon.link.stop_event if mon else None,
            events_extra=extra,
            transport=args.transport,
            eds=args.eds,
        )
    finally:
        if mon is not None:
            mon.close()
    if "fit_ratio_pct" in res.summary:  # the run's figures against the targets
        from .margins import margins_over_loads
        from .verdict import evaluate

        dm = margins_over_loads(params, tuning, [sc.c_em_N_s_m])[0].delay_margin_s
        extra = {**extra, "verdict": evaluate([{**res.summary, "c_em_N_s_m": sc.c_em_N_s_m, "delay_margin_s": dm}], targets)}
    return _rig_report(args, res.reason, res.exit_code, res.summary, res.files, extra)


def _rig_report(args, reason: str, exit_code: int, s: dict, files: dict, extra: dict, what: str = "rig loop") -> int:
    """What run and sweep print: the JSON summary, or the reason, figures, safe stop and files; the
    stop reason on stderr (one line) when the loop did not complete."""
    from .reports.output import to_json
    from .rig.safety import EXIT_CODES

    _warn(s.get("warnings", []))
    if args.json:
        _say(to_json({**{k: v for k, v in s.items() if k != "last_ticks"}, "files": files, "exit_code": exit_code, **extra}))
    else:
        lines = [
            f"{what} ({s['clock']} clock, {args.interface or 'configured'} bus): {reason}" + (f" — {s['detail']}" if s["detail"] else "")
        ]
        if "fit_ratio_pct" in s:
            t = s["timing"]
            g = f"g = {s['fit_ratio_pct']:.2f} %, " if what == "rig loop" else ""  # a sweep's g says nothing
            peaks = f"peak {s['peak_current_A']:.1f} A (commanded {s['peak_command_A']:.1f} A)"
            lines.append(f"  {s['duration_s']:.2f} s: {g}RMS current {s['rms_current_A']:.2f} A, {peaks}")
            lat = t.get("latency")
            lines.append(
                f"  per-tick work: median {t['work_us_median']:.1f} us, p99 {t['work_us_p99']:.1f} us, max "
                f"{t['work_us_max']:.0f} us"
                + (
                    f"; deadline misses {lat['misses']} ({lat['miss_pct']:.2f} %), tick-to-command p99 {lat['p99_us']:.0f} us"
                    if lat
                    else ""
                )
            )
        drv = s.get("drive", {})
        if drv.get("transport") == "canopen":
            lines.append(
                f"  drive: CANopen node {drv['node_id']} ({drv['eds']}, {drv['target']}); CiA 402 states "
                + " -> ".join(s.lower() for s in drv["states_402"])
            )
        ss = s["safe_stop"]
        lines.append(
            f"  safe stop: current ramped from {ss['ramp_from_A']:.2f} A to 0, REmSA off"
            if ss["ok"]
            else f"  SAFE STOP INCOMPLETE: {ss['failed_sends']} frames could not be sent ({ss.get('error')})"
        )
        if "sensor_noise" in extra:
            sn = extra["sensor_noise"]
            used = sn["twin"] or sn["assumed"]
            lines.append(
                f"  sensor noise ({sn['applied_by']}){'' if sn['twin'] else '; the predictions assumed'}: "
                f"angle {used['angle_noise_deg']:g} deg std (step {used['angle_lsb_deg']:g} deg), "
                f"force {used['force_noise_N']:g} N std (step {used['force_lsb_N']:g} N)"
            )
        lines += [f"wrote {v}" for v in files.values() if v]
        _say(*lines)
        if "verdict" in extra and not exit_code:  # a stopped run's figures are of part of a run: its stop says why
            _say_verdict(extra["verdict"])
    problems = [e for e in [s["log"]["error"], *s["write_errors"]] if e]
    if exit_code or problems:
        head = f"{what} completed, but" if reason == "completed" else f"{what} stopped: {reason}: {s['detail'] or 'completed'};"
        _say(f"remsa-tune: {head} {'; '.join(problems)}".rstrip(" ;"), err=True)
    return exit_code or (EXIT_CODES["disk_full"] if problems else 0)


def cmd_twin(args) -> int:
    from .rig.workflow import serve_twin

    _check("--seed", args.seed, 0, 2**63 - 1)
    truth = _truth(args.truth, args.sets, args.override, default="nominal.toml")
    k = serve_twin(
        truth, args.interface, args.channel, args.bitrate, args.clock, args.seed, args.max_seconds, transport=args.transport, eds=args.eds
    )
    print(__import__("remsa_tune.reports.output", fromlist=["to_json"]).to_json({"steps": k}) if args.json else f"twin served {k} steps")
    return 0


def cmd_campaign(args) -> int:
    from pathlib import Path

    from .campaign import Campaign, load_campaign
    from .reports.output import to_json

    spec = load_campaign(args.file)
    folder = Path(args.out) if args.out else Path("remsa-out") / f"campaign-{Path(args.file).stem}"
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out {folder}: exists and is not a folder")
    camp = Campaign(spec, folder, scheduler=args.scheduler)
    if args.dry_run:
        rows = camp.plan()
        if args.json:
            print(to_json({"folder": folder, "plan": rows}))
            return 0
        print(f"campaign {spec.source} -> {folder}  (bench: {spec.bench.interface}{', armed' if spec.bench.arm else ''})")
        for r in rows:
            pred = ""
            if "predicted_rms_current_A" in r:
                pred = (
                    f"  predicted {r['predicted_rms_current_A']:.2f} A RMS, {r['predicted_peak_current_A']:.1f} A peak"
                    + (f", g {r['predicted_fit_ratio_pct']:.1f} %" if "predicted_fit_ratio_pct" in r else "")
                    + f", {'feasible' if r['feasible'] else 'NOT FEASIBLE'} ({r['note']})"
                )
            print(f"  {r['stage']:<16} {'done' if r['done'] else 'to run':<7}{pred}")
        return 0
    print(f"campaign {spec.source} -> {folder}", file=sys.stderr)
    recs = camp.run(progress=lambda line: print(line, file=sys.stderr, flush=True))
    if args.json:
        print(to_json({"folder": folder, "stages": recs}))
        return 0
    print(f"report: {recs['report']['outputs']['report']}")
    return 0


def cmd_rtcheck(args) -> int:
    from .reports.output import to_json
    from .rig.rt import RtOptions, rt_check

    rep = rt_check(args.seconds, opts=RtOptions(priority=args.rt_priority, cpu=args.cpu), work_budget_us=args.work_us)
    if args.json:
        print(to_json(rep))
        return 0
    print(f"wake-up latency at {rep['rate_hz']:.0f} Hz, {rep['seconds']:g} s per mode:")
    print(f"  {'mode':<14} {'settings':<52} {'p50':>6} {'p99':>6} {'p99.9':>7} {'max':>7}  over budget")
    for name, m in rep["modes"].items():
        got = ", ".join(m["options"]["granted"]) or "none"
        if m["spin_us"]:
            got += f", spin {m['spin_us']:.0f} us"
        print(
            f"  {name:<14} {got:<52} {m['p50_us']:>6.0f} {m['p99_us']:>6.0f} {m['p999_us']:>7.0f} {m['max_us']:>7.0f}"
            f"  {m['miss_pct']:.3f} %"
        )
    print(f"  (us; over budget: later than one tick minus {rep['work_budget_us']:.0f} us of work)")
    print(rep["verdict"])
    return 0


def cmd_monitor(args) -> int:
    from .monitor.replay import replay

    n = replay(args.log, _params(args), port=args.port, speed=args.speed, exit_at_end=args.exit_at_end)
    print(f"replayed {n} snapshots of {args.log}")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(_params(args), args.out)
    return 0


COMMANDS = {
    "demo": cmd_demo,
    "campaign": cmd_campaign,
    "analyse": cmd_analyse,
    "analyze": cmd_analyse,
    "simulate": cmd_simulate,
    "params": cmd_params,
    "sweep": cmd_sweep,
    "identify": cmd_identify,
    "optimise": cmd_optimise,
    "optimize": cmd_optimise,
    "capability": cmd_capability,
    "codegen": cmd_codegen,
    "tuning": cmd_tuning,
    "busload": cmd_busload,
    "run": cmd_run,
    "twin": cmd_twin,
    "rtcheck": cmd_rtcheck,
    "monitor": cmd_monitor,
}


#: library field names (errors.UserError.fields) -> this command line's options
FLAGS = {
    "force": "--force",
    "override_gate": "--override-gate",
    "fmu": "--fmu",
    "accept_implausible": "--accept-implausible",
    "duration_s": "--duration",
    "seed": "--seed",
    "c_em_N_s_m": "--cem",
    "cem_profile": "--cem-profile",
    "road_file": "--road",
    "plant_differs": "--plant-differs",
    "params": "--params",
    "speed_kmh": "--speed-kmh",
    "road_class": "--road-class",
    "road_convention": "--road-convention",
    "compensation": "--compensation",
    "sensor_noise_deg": "--sensor-noise",
    "sensor_noise_N": "--sensor-noise",
    "scheduler": "--scheduler",
    "column_map": "--map",
    "resample": "--resample",
    "free": "--free",
    "bounds": "--bound",
    "sets": "--set",
    "reference": "--reference",
    "speed": "--speed",
    "bitrate": "--bitrate",
    "data_bitrate": "--data-bitrate",
    "clock": "--clock",
    "interface": "--interface",
    "channel": "--channel",
    "arm": "--arm",
    "log_path": "--log",
    "out_path": "--out",
    "build_dir": "--build",
    "priority": "--rt-priority",
    "cpu": "--cpu",
    "require": "--require-rt",
    "seconds": "--seconds",
    "angle_max_deg": "--angle-limit-deg",
    "pressure_max_bar": "--pressure-max-bar",
    "pressure_min_bar": "--pressure-min-bar",
    "amplitude_deg": "--amplitude-deg",
    "chirp": "--chirp",
    "f0_hz": "--f0-hz",
    "f1_hz": "--f1-hz",
    "monitor_port": "--monitor",
    "max_seconds": "--max-seconds",
    "transport": "--transport",
    "eds": "--eds",
    "work_budget_us": "--work-us",
    "target_fit_ratio_min_pct": "--target-g",
    "target_rms_current_max_A": "--target-rms",
    "target_peak_command_max_A": "--target-peak",
    "target_saturated_max_pct": "--target-saturated-pct",
    "target_delay_margin_min_ms": "--target-delay-ms",
    "validation": "--validate",
}

#: where a command spells a field differently from FLAGS
COMMAND_FLAGS = {"monitor": {"monitor_port": "--port"}}


def cli_message(exc: UserError | InfeasibleError, command: str | None = None) -> str:
    """The library's message with the fields it names said as this CLI's options (of ``command``):
    ``field = True`` is the bare flag, ``field = value`` and ``field value`` the flag and the value."""
    flags = {**FLAGS, **COMMAND_FLAGS.get(command or "", {})}
    msg = str(exc)
    for f in getattr(exc, "fields", ()):
        if f in flags:

            def as_option(m: re.Match[str], f: str = f) -> str:
                return flags[f] + ("" if m.group(1) in (None, " = True") else " ")

            msg = re.sub(rf"(?<![\w-]){re.escape(f)}(?!\w)( = True(?!\w)| = )?", as_option, msg)
    return msg


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time (tests and notebooks swap it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass

    def format(self, record):
        kind = "" if record.levelno < logging.WARNING else f"{record.levelname.lower()}: "
        return f"remsa-tune: {kind}{record.getMessage()}"


def _setup_logging(quiet: bool) -> None:
    """The library's progress log (logger ``remsa_tune``) on stderr: INFO, or WARNING with --quiet."""
    lg = logging.getLogger("remsa_tune")
    if not any(isinstance(h, _StderrHandler) for h in lg.handlers):
        lg.addHandler(_StderrHandler())
        lg.propagate = False
    lg.setLevel(logging.WARNING if quiet else logging.INFO)


def main(argv: list[str] | None = None) -> int:
    if _early.interrupted():  # Ctrl-C while the program was importing
        print("remsa-tune: interrupted", file=sys.stderr)
        return 130
    try:
        args = build_parser().parse_args(argv)
    except UserError as exc:
        print(f"remsa-tune: error: {exc}", file=sys.stderr)
        return 2
    _setup_logging(getattr(args, "quiet", False))
    try:
        return COMMANDS[args.command](args)
    except UserError as exc:
        print(f"remsa-tune: error: {cli_message(exc, args.command)}", file=sys.stderr)
        return exc.exit_code
    except InfeasibleError as exc:
        print(f"remsa-tune: {cli_message(exc, args.command)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("remsa-tune: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (`| head`): stop quietly, as a shell tool does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit flush cannot fail again
        return 141  # 128 + SIGPIPE
    except OSError as exc:  # a file the library did not expect to fail (full disk, read-only, gone)
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"remsa-tune: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
