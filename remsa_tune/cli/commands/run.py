"""`remsa-tune run`: the rig loop: compiled step over CAN against the rig or its digital twin.

``add_parser`` declares its options, ``cmd_run`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ...errors import UserError
from ...scenario import Scenario
from ..common import (
    _deployment_gate,
    _given_params,
    _noise_seed,
    _plant,
    _rig_report,
    _rig_settings,
    _scenario,
    _targets,
    _truth,
    _tuned_params,
)
from ..options import (
    SCENARIO,
    _cem_profile_arg,
    _duration_seed_args,
    _in_file,
    _noise_seed_args,
    _path,
    _rig_args,
    _road_args,
    _road_file_arg,
    _sensor_noise_arg,
    _target_args,
    _transport_args,
    _tuned_param_args,
)


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="the rig loop: compiled step over CAN against the rig or its digital twin")
    p.add_argument("--tuning", metavar="FILE", type=_path, required=True, help="tuning.json from optimise (its digest is verified)")
    _rig_args(
        p, "remsa-out/run-<time>/run.blf; decoded signals go beside it (<stem>.csv, or <stem>.signals.csv when the log itself is .csv)"
    )
    p.add_argument("--truth", metavar="FILE", type=_in_file, help="plant of the in-process twin (default: the parameter file)")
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
        "--cem",
        type=float,
        default=SCENARIO.c_em_N_s_m,
        metavar="N*s/m",
        help="REmSA damping c_em, sent in REMSA_CMD (default %(default)g)",
    )
    _cem_profile_arg(g)
    _road_file_arg(g)
    _road_args(g)
    _duration_seed_args(g)
    _noise_seed_args(g, "the in-process twin adds to its readings")
    _sensor_noise_arg(g, "the in-process twin adds, quantisation none (default: the plant's [sensors] table, noise and quantisation")
    _target_args(p)
    _tuned_param_args(p)


def cmd_run(args) -> int:
    from ...rig.safety import StopRequest, stop_on_signals

    stop = StopRequest()
    with stop_on_signals(stop):  # from here on a signal is a stop request, never a traceback or a kill
        code = _run(args, stop)
    return code


def _check_sensor_noise(noise, twin: bool, interface) -> None:
    """--sensor-noise DEG N within a scenario's bounds, and only where the in-process twin has sensors to set."""
    Scenario(sensor_noise_deg=noise[0], sensor_noise_N=noise[1]).validate()
    if not twin:
        raise UserError(
            f"--sensor-noise sets the in-process twin's sensors; on the {interface} bus"
            + (" with --no-twin" if interface == "virtual" else "")
            + " the readings are the bench's own"
        )


def _twin_sensors(plant, noise):
    """``plant`` with the sensors of --sensor-noise DEG N: that noise (std), no quantisation."""
    import dataclasses

    sensors = dataclasses.replace(plant.sensors, angle_noise_deg=noise[0], angle_lsb_deg=0.0, force_noise_N=noise[1], force_lsb_N=0.0)
    return dataclasses.replace(plant, sensors=sensors)


def _run(args, stop) -> int:
    from ...reports.output import run_dir
    from ...rig.can_io import check_loop_on_bus
    from ...rig.loop import bus_config
    from ...rig.workflow import load_verified_tuning, run_rig, sensor_noise_report

    given = _given_params(args)
    tuning = load_verified_tuning(args.tuning)
    params = _tuned_params(args, tuning, given)
    sc = _scenario(args, tuning.compensation)
    limits, rt_opts, watchdog = _rig_settings(args, params)
    noise_seed = _noise_seed(args)
    targets = _targets(args, params)
    cfg = bus_config(args.interface, args.channel, args.bitrate, args.arm)  # refuse before writing anything
    check_loop_on_bus(params.controller.Ts, sc.c_em_N_s_m, cfg)
    twin = cfg["interface"] == "virtual" and not args.no_twin  # the in-process twin simulates the plant
    if args.sensor_noise is not None:
        _check_sensor_noise(args.sensor_noise, twin, cfg["interface"])
    deployment = _deployment_gate(tuning, params, [sc.c_em_N_s_m], (sc.road_class, sc.speed_kmh, sc.road_convention), args.override_gate)
    log = args.log or str(run_dir(None, "run") / "run.blf")
    truth = _truth(args.truth) if args.truth else None  # the twin applies its oil temperature itself
    if args.sensor_noise is not None:
        truth = _twin_sensors(truth or params, args.sensor_noise)
    extra = {"deployment_gate": deployment, "sensor_noise": sensor_noise_report(params, truth, cfg["interface"], not args.no_twin)}
    if twin:
        noise = f" with --sensor-noise {args.sensor_noise[0]:g} {args.sensor_noise[1]:g}" if args.sensor_noise else ""
        extra["plant"] = _plant(args, truth or params, tuning, extra=noise)
    mon = None
    if args.monitor is not None:  # the live monitor, in its own process
        from ...monitor.process import Monitor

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
            twin_seed=noise_seed,
        )
    finally:
        if mon is not None:
            mon.close()
    if "fit_ratio_pct" in res.summary:  # the run's figures against the targets
        from ...margins import margins_over_loads
        from ...verdict import evaluate

        dm = margins_over_loads(params, tuning, [sc.c_em_N_s_m])[0].delay_margin_s
        extra = {**extra, "verdict": evaluate([{**res.summary, "c_em_N_s_m": sc.c_em_N_s_m, "delay_margin_s": dm}], targets)}
    return _rig_report(args, res.reason, res.exit_code, res.summary, res.files, extra)
