"""What several commands do with their options: read the parameters, tuning and truth, check numbers, print."""

from __future__ import annotations

import sys

from ..errors import UserError
from ..inputs import bounded


def _warn(warnings) -> None:
    """Each warning of a result (metrics.result_warnings) as one line on stderr."""
    for w in warnings:
        print(f"remsa-tune: warning: {w}", file=sys.stderr)


def _say(*lines: str, err: bool = False) -> None:
    """Print, but never fail on a closed terminal (SIGHUP): the run's files hold the result."""
    try:
        print(*lines, sep="\n", file=sys.stderr if err else sys.stdout, flush=True)
    except OSError:
        pass


def _check(option: str, values, lo: float, hi: float, unit: str = "", low_open: bool = False) -> None:
    """Each value of an option is a finite number within [lo, hi] (or (lo, hi]); else one UserError."""
    rel = ">" if low_open else ">="
    for v in values if isinstance(values, (list, tuple)) else [values]:
        say = f"{{label}} {{value:g}}: must be {rel} {{lo:g}} and <= {{hi:g}}{' ' + unit if unit else ''}"
        bounded(option, v, lo, hi, unit, low_open=low_open, fields=(), say=say)


def _limits():
    """The scenario bounds (``scenario.MAX_*``)."""
    from .. import scenario

    return scenario


def _noise_seed(args, old_spelling: bool = False) -> int:
    """The sensor-noise seed of --noise-seed (or of --seed where ``old_spelling``: sweep, twin), checked; default 0."""
    given = {"--noise-seed": args.noise_seed, "--seed": getattr(args, "seed", None) if old_spelling else None}
    given = {k: v for k, v in given.items() if v is not None}
    if len(set(given.values())) > 1:
        raise UserError(f"--noise-seed {args.noise_seed} and --seed {args.seed}: two sensor-noise seeds; give --noise-seed alone")
    for option, v in given.items():
        _check(option, v, 0, 2**63 - 1)
    return next(iter(given.values()), 0)


def _plant(args, params, tuning=None, sweep: bool = False, extra: str = "") -> dict:
    """The plant a command simulates (its file) and why it is that one, by the one default-plant rule
    (docs/commands.md, "Which plant is simulated"): ``--truth`` when given; else the command's
    parameters (``--params``, the model the tuning carries, or the built-in nominal); only a sweep,
    which records a plant for identify to find, defaults to the built-in hot-oil twin (truth_hot.toml)."""
    if getattr(args, "truth", None):
        why = "--truth"
    elif sweep:
        why = "sweep's default: the built-in hot-oil twin; --truth FILE for another"
    elif tuning is not None and not getattr(args, "plant_differs", False):
        why = "the model the tuning carries"
    elif getattr(args, "params", None) or getattr(args, "override", None):
        why = "--params" if getattr(args, "params", None) else "the built-in nominal parameters with --override"
    else:
        why = "the built-in nominal parameters"
    sets = getattr(args, "sets", None)
    return {"file": params.source + (f" with --set {' '.join(sets)}" if sets else "") + extra, "why": why}


def _plant_line(plant: dict) -> str:
    """The line every command that simulates a plant prints: which file, and why that one."""
    return f"plant: {plant['file']} ({plant['why']})"


def _tuning(path):
    """The --tuning of a command that builds or simulates its controller: its digest verified, as run's
    and codegen's are (a hand-edited tuning is refused; a trim goes through `tuning set`)."""
    if not path:
        return None
    from ..rig.workflow import load_verified_tuning

    return load_verified_tuning(path)


def _setup(params, mode, c_em, tuning):
    from ..tuning import controller_setup

    return controller_setup(params, mode, c_em, tuning)


def _params(args):
    from ..params import resolve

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


def _scenario(args, compensation: str, **extra):
    """The validated Scenario of the shared scenario options (simulate, run), for this compensation; extra
    fields a command adds (simulate's sensor noise)."""
    from ..scenario import Scenario

    return Scenario(
        c_em_N_s_m=args.cem,
        cem_profile=_cem_profile(args),
        compensation=compensation,
        road_class=args.road_class,
        speed_kmh=args.speed_kmh,
        road_convention=args.road_convention,
        duration_s=args.duration,
        seed=args.seed,
        road_file=args.road,
        **extra,
    ).validate()


def _cem_profile(args):
    from ..cem_profile import CemProfile

    return CemProfile.parse(args.cem_profile) if getattr(args, "cem_profile", None) else None


def _truth(path, sets=(), overrides=(), default="truth_hot.toml"):
    from ..params import resolve
    from ..resources import data_path

    return resolve(path or data_path(default), overrides, sets)


def _targets(args, params, **defaults):
    """The verdict's targets from the --target-* options over ``defaults`` (Targets fields)."""
    from ..verdict import Targets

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
    from ..verdict import failures, summary_line

    _say(summary_line(v, what))
    miss = failures(v)
    if miss:
        _warn([f"{len(miss)} target{'s' if len(miss) > 1 else ''} missed (first: {miss[0]}); the verdict above lists them"])


def _rig_settings(args, params):
    """(Limits, RtOptions, Watchdog) of the rig options, checked (UserError naming the option)."""

    from ..rig.rt import RtOptions
    from ..rig.safety import Limits, Watchdog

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
    overrun_ms = given("overrun_ms", Watchdog().overrun_late_s * 1e3)
    bounded("overrun_ms", overrun_ms, Ts * 1e3, 100.0, "ms", fields=(), say="--overrun-ms {value:g}: must be in {lo:g}..{hi:g} ms")
    watchdog = Watchdog(overrun_late_s=overrun_ms / 1e3, overrun_misses=max(1, round(overrun_ms / 1e3 / Ts)))
    return limits, rt_opts, watchdog


def _deployment_gate(tuning, params, loads, road, override: bool) -> dict:
    """The deployment gate (remsa_tune.gate) before code generation or arming; --override-gate (and only
    it: --force only overwrites) overrides it. The record names the option that overrode it."""
    from .. import gate

    rep = gate.check(tuning, params, loads, road=road)
    if not rep.ok and not override:
        gate.require(rep)
    if not rep.ok:
        print(f"remsa-tune: warning: deployment gate overridden by --override-gate: {rep.failures[0].line()}", file=sys.stderr)
    return {**rep.as_dict(), "overridden": not rep.ok, "overridden_by": "override_gate" if not rep.ok else None}


def _rig_report(args, reason: str, exit_code: int, s: dict, files: dict, extra: dict, what: str = "rig loop") -> int:
    """What run and sweep print: the JSON summary, or the reason, figures, safe stop and files; the
    stop reason on stderr (one line) when the loop did not complete."""
    from ..reports.output import to_json
    from ..rig.safety import EXIT_CODES

    _warn(s.get("warnings", []))
    if args.json:
        _say(to_json({**{k: v for k, v in s.items() if k != "last_ticks"}, "files": files, "exit_code": exit_code, **extra}))
    else:
        lines = [
            f"{what} ({s['clock']} clock, {args.interface or 'configured'} bus): {reason}" + (f" — {s['detail']}" if s["detail"] else "")
        ]
        if "plant" in extra:
            lines.append(f"  {_plant_line(extra['plant'])}")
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
