"""The option groups several commands share (parameters, truth, scenario and road, targets, rig), and the parser."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UserError
from ..limits import Limits
from ..scenario import CONVENTIONS, MAX_DURATION_S, Scenario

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


def _in_file(text: str) -> str:
    """An input file option: as _path, and a bare name that is no file here but a built-in data file
    (``truth_hot.toml``, ``nominal.toml``, ``road_bump_20mm.csv``, ...) is that file, as in a campaign file."""
    text = _path(text)
    from ..resources import data_path

    try:
        if Path(text).name == text and not Path(text).exists():
            return str(data_path(text))
    except UserError:  # not a built-in file either: the command says the file is not found
        pass
    except OSError:  # a name the file system cannot hold (too long): the command's reader says so in one line
        pass
    return text


def _overrides(g, base: str, example: str) -> None:
    """--override FILE and --set NAME=VALUE, laid over ``base`` (the --params or the --truth file)."""
    g.add_argument(
        "--override",
        metavar="FILE",
        type=_in_file,
        action="append",
        default=[],
        help=f"partial parameter file laid over {base} (repeatable)",
    )
    g.add_argument(
        "--set", metavar="NAME=VALUE", action="append", default=[], dest="sets", help=f"override one parameter, e.g. --set {example}"
    )


#: the compensation modes (models.modes' registry, which tests/test_modes.py holds this to; listed here so
#: that the parser is built without importing the model)
COMPENSATIONS = ("none", "inverse", "mf", "preview", "preview_lq")


def _param_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("parameters")
    g.add_argument("--params", metavar="FILE", type=_in_file, help="complete parameter file (default: built-in nominal, data/nominal.toml)")
    _overrides(g, "--params", "k_h=2e13 (repeatable; SI units)")


def _tuned_param_args(p: argparse.ArgumentParser) -> None:
    """--params and --plant-differs on a command that takes a tuning, which carries its own model."""
    g = p.add_argument_group("parameters")
    g.add_argument(
        "--params",
        metavar="FILE",
        type=_in_file,
        help="complete parameter file (default: the model the tuning carries; without a tuning, the built-in nominal)",
    )
    _overrides(g, "--params", "k_h=2e13 (repeatable; SI units)")
    g.add_argument(
        "--plant-differs",
        action="store_true",
        help="the plant is not the model the tuning was made on: use --params as the plant (refused otherwise)",
    )


def _loads_arg(p: argparse.ArgumentParser, what: str) -> None:
    """--cem N*s/m ...: the REmSA loads of a command that works over several (analyse, optimise),
    default the paper's four."""
    from ..params import PAPER_LOADS_N_S_M

    p.add_argument(
        "--cem",
        type=float,
        nargs="+",
        default=list(PAPER_LOADS_N_S_M),
        metavar="N*s/m",
        help=f"{what} (default {' '.join(f'{c:g}' for c in PAPER_LOADS_N_S_M)})",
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
        type=_in_file,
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


def _noise_seed_args(p, what: str, old_spelling: bool = False) -> None:
    """--noise-seed, the seed of the sensor noise (``--seed`` is the road's); ``old_spelling``: also
    ``--seed``, which sweep and twin (they drive no road) took for it before."""
    p.add_argument("--noise-seed", type=int, metavar="N", help=f"seed of the sensor noise {what} (default 0; 0 to 2**63-1)")
    if old_spelling:
        p.add_argument("--seed", type=int, metavar="N", help="the older spelling of --noise-seed")


def _target_args(p: argparse.ArgumentParser, rms: str = "12 A", delay: str = "1 ms") -> None:
    """The verdict's targets (remsa_tune.verdict.Targets); None: the command's default."""
    g = p.add_argument_group("verdict targets (pass/fail per load and overall)")
    g.add_argument("--target-g", type=float, metavar="PCT", help="least fit ratio g (default 95 %%)")
    g.add_argument("--target-rms", type=float, metavar="A", help=f"largest RMS current (default {rms})")
    g.add_argument("--target-peak", type=float, metavar="A", help="largest commanded peak current (default 60 %% of i_sat: 42 A)")
    g.add_argument("--target-saturated-pct", type=float, metavar="PCT", help="largest time at the drive limit (default 0.01 %%)")
    g.add_argument("--target-delay-ms", type=float, metavar="MS", help=f"least delay margin at the drive input (default {delay})")


def _out_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", type=_path, help="output folder (default: a new remsa-out/<command>-<time>/)")
    p.add_argument("--force", action="store_true", help="allow overwriting existing output files")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout")


def _scenario_args(p: argparse.ArgumentParser, cem_default: float = SCENARIO.c_em_N_s_m) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--cem", type=float, default=cem_default, metavar="N*s/m", help="REmSA damping c_em (default %(default)g)")
    g.add_argument("--compensation", default=SCENARIO.compensation, choices=COMPENSATIONS, help="default %(default)s")
    _road_file_arg(g)
    _road_args(g)
    _duration_seed_args(g)


def _road_convention_arg(g) -> None:
    g.add_argument(
        "--road-convention",
        default=SCENARIO.road_convention,
        choices=CONVENTIONS,
        help="road amplitude: paper (eq 14 as printed: the paper's operating point) or iso8608 "
        "(a correctly scaled ISO 8608 road, which saturates this bench's drive); default %(default)s",
    )


def _road_args(g) -> None:
    """The generated road (scenario.Road): ISO 8608 class, speed, amplitude convention."""
    g.add_argument("--road-class", default=SCENARIO.road_class, metavar="A-H", help="ISO 8608 class (default %(default)s)")
    g.add_argument("--speed-kmh", type=float, default=SCENARIO.speed_kmh, help="vehicle speed [km/h] (default %(default)g)")
    _road_convention_arg(g)


def _duration_seed_args(g) -> None:
    """A scenario's length and its road seed (the sensor noise has its own, --noise-seed)."""
    g.add_argument(
        "--duration",
        type=float,
        default=SCENARIO.duration_s,
        metavar="S",
        help=f"duration [s] (default %(default)g, max {MAX_DURATION_S:g})",
    )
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
    p.add_argument("--eds", metavar="FILE", type=_in_file, help="the drive's EDS file (its PDO mapping), with --transport canopen")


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
    p.add_argument("--channel", metavar="NAME", help="python-can channel (default: python-can's configuration)")
    p.add_argument("--bitrate", type=int, help="bit rate for real interfaces (default: the interface's)")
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
        "--log", metavar="PATH", type=_path, help="CAN log (BLF by default; .mf4/.asc/.csv/.log by extension); default " + log_default
    )
    from ..rig.safety import Watchdog

    lim = Limits()  # the watchdog's limits and its overrun bound: the library's defaults
    late_ms = Watchdog().overrun_late_s * 1e3
    p.add_argument(
        "--angle-limit-deg",
        type=float,
        default=d(lim.angle_max_deg),
        help=f"watchdog lever-angle limit (default {lim.angle_max_deg:g} deg)",
    )
    p.add_argument(
        "--pressure-max-bar",
        type=float,
        default=d(lim.pressure_max_bar),
        help=f"over-pressure limit (default {lim.pressure_max_bar:g} bar)",
    )
    p.add_argument(
        "--pressure-min-bar", type=float, default=d(lim.pressure_min_bar), help=f"cavitation limit (default {lim.pressure_min_bar:g} bar)"
    )
    g = parser.add_argument_group("real time (wall clock)")
    g.add_argument(
        "--overrun-ms",
        type=float,
        default=d(late_ms),
        metavar="MS",
        help="stop when a tick starts this late, or this long of commands in a row miss their deadline "
        f"(default {late_ms:g} ms, at most 100)",
    )
    g.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="SCHED_FIFO priority 1-99 for the loop, with locked memory (default: the ordinary scheduler)",
    )
    g.add_argument("--cpu", type=int, metavar="K", help="pin the loop to CPU K (default: not pinned)")
    g.add_argument(
        "--require-rt",
        action="store_true",
        default=d(False),
        help="refuse to run when real-time scheduling is refused (default: one warning line, then run)",
    )
    return p
