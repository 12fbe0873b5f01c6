"""`remsa-tune capability`: road class x speed: predicted g and current, and where the drive saturates.

``add_parser`` declares its options, ``cmd_capability`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ...scenario import MAP_CLASSES, MAP_SPEEDS_KMH
from ..common import _check, _limits, _params, _say_verdict, _targets, _tuning, _warn
from ..options import _out_args, _param_args, _path, _road_convention_arg, _target_args


def add_parser(sub) -> None:
    p = sub.add_parser("capability", help="road class x speed: predicted g and current, and where the drive saturates")
    p.add_argument("--tuning", metavar="FILE", type=_path, help="tuning.json (default: the parameter file's own controller)")
    p.add_argument(
        "--classes", nargs="+", default=list(MAP_CLASSES), metavar="A-H", help=f"ISO 8608 classes (default {' '.join(MAP_CLASSES)})"
    )
    p.add_argument(
        "--speeds",
        type=float,
        nargs="+",
        default=list(MAP_SPEEDS_KMH),
        metavar="KM/H",
        help=f"vehicle speeds [km/h] (default {' '.join(f'{v:g}' for v in MAP_SPEEDS_KMH)})",
    )
    p.add_argument("--cem", type=float, nargs="+", default=[0.0], metavar="N*s/m", help="REmSA loads (default 0)")
    _road_convention_arg(p)
    p.add_argument(
        "--max-saturated-pct", type=float, default=0.1, help="saturation share above which a scenario is infeasible (default 0.1 %%)"
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler (default: $REMSA_TUNE_SCHEDULER, else a local cluster)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _out_args(p)
    _target_args(p)
    _param_args(p)


def cmd_capability(args) -> int:
    from ...capability import capability_map, plot_map
    from ...models.road import roughness_coefficient
    from ...reports.output import claim, run_dir, to_json

    params = _params(args)
    tuning = _tuning(args.tuning)
    for c in args.classes:
        roughness_coefficient(c, params.road.n0)
    _check("--speeds", args.speeds, 0.0, _limits().MAX_SPEED_KMH, "km/h", low_open=True)
    _check("--cem", args.cem, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    _check("--max-saturated-pct", args.max_saturated_pct, 0.0, 100.0, "%")
    from ...reports.plots import plant_label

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
    from ...capability import map_verdict
    from ...margins import margins_over_loads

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
