"""`remsa-tune sweep`: record the closed-loop sine sweep (section III-A): on the digital twin, or over CAN
through the rig loop with any rig option.

``add_parser`` declares its options, ``cmd_sweep`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ..common import _check, _limits, _noise_seed, _plant, _plant_line, _rig_report, _rig_settings, _say, _truth
from ..options import RIG_OPTIONS, _in_file, _noise_seed_args, _path, _rig_args, _truth_overrides


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="record the closed-loop sine sweep (section III-A): on the digital twin, or over CAN through the rig loop with any rig option",
    )
    p.add_argument(
        "--truth",
        metavar="FILE",
        type=_in_file,
        help="truth parameter file with an optional [twin] table: the offline "
        "twin, or the in-process twin on the virtual bus (default: built-in data/truth_hot.toml)",
    )
    p.add_argument("--out", metavar="FILE", type=_path, required=True, help="sweep file to write (.csv or .csv.gz)")
    _noise_seed_args(p, "of the twin's readings", old_spelling=True)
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
        "--params", metavar="FILE", type=_in_file, help="the rig's parameter file: its PID, Ts and i_sat (default: the built-in nominal)"
    )
    p.add_argument("--json", action="store_true", help="print the result (over CAN: the loop's summary) as JSON")
    _truth_overrides(p)


def cmd_sweep(args) -> int:
    args.noise_seed = _noise_seed(args, old_spelling=True)
    _check("--duration", args.duration, 0.0, _limits().MAX_DURATION_S, "s", low_open=True)
    if any(getattr(args, name) not in (None, False) for name in (*RIG_OPTIONS, "params")):
        from ...rig.safety import StopRequest, stop_on_signals

        stop = StopRequest()
        with stop_on_signals(stop):  # a signal is a stop request from here on (as for run)
            return _sweep_over_can(args, stop)
    from ...rig.sweep import record_on_twin

    truth = _truth(args.truth, args.sets, args.override)
    path = record_on_twin(truth, _sweep_spec(args), args.out, seed=args.noise_seed, force=args.force)
    plant = _plant(args, truth, sweep=True)
    if args.json:
        from ...reports.output import to_json

        print(to_json({"plant": plant, "files": {"sweep": path}}))
    else:
        print(_plant_line(plant))
        print(f"wrote {path}")
    return 0


def _sweep_spec(args):
    from ...rig.sweep import SweepSpec

    return SweepSpec(
        amplitude_deg=args.amplitude_deg,
        f0_hz=args.f0_hz,
        f1_hz=args.f1_hz,
        chirp=args.chirp,
        duration_s=args.duration,
        c_em_N_s_m=args.cem,
    )


def _sweep_over_can(args, stop) -> int:
    from ...params import resolve
    from ...rig.sweep import run_sweep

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
        seed=args.noise_seed,
        force=args.force,
        log_path=args.log,
        watchdog=watchdog,
        limits=limits,
        rt_options=rt_opts,
        stop_request=stop,
    )
    from ...rig.loop import bus_config
    from ...rig.workflow import sensor_noise_report

    sw = res.summary["sweep"]
    iface = bus_config(args.interface, args.channel, args.bitrate, bool(args.arm))["interface"]
    noise = sensor_noise_report(params, twin_truth, iface, not args.no_twin)
    extra = {"sweep": sw, "sensor_noise": noise}
    if iface == "virtual" and not args.no_twin:  # the in-process twin simulates the plant
        extra["plant"] = _plant(args, twin_truth, sweep=True)
    code = _rig_report(args, res.reason, res.exit_code, res.summary, res.files, extra, what="sweep")
    if not args.json and not sw["complete"] and sw["file"]:
        _say(f"  the sweep did not complete: what it recorded is in {sw['file']} (not under {args.out})")
    return code or res.exit_code
