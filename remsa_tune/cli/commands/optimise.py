"""`remsa-tune optimise`: tune PID, G_d and G_p for tracking and current.

``add_parser`` declares its options, ``cmd_optimise`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ...errors import UserError
from ..common import _check, _limits, _params, _say_verdict, _targets, _truth
from ..options import _in_file, _loads_arg, _param_args, _path, _road_args, _sensor_noise_arg, _target_args


def add_parser(sub) -> None:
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
    _loads_arg(p, "loads to tune on with --robust")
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
    p.add_argument("--truth", metavar="FILE", type=_in_file, help="also evaluate the tuning on this plant (e.g. a twin's truth)")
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
        help="Dask scheduler for the scenario map (default: $REMSA_TUNE_SCHEDULER, else a local cluster; 'synchronous' runs in-process)",
    )
    _road_args(p)
    p.add_argument("--force", action="store_true", help="allow overwriting the tuning file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    _target_args(p, rms="--rms-max", delay="--delay-margin-ms")
    _param_args(p)


def cmd_optimise(args) -> int:
    from ...optimise.robust import RobustOptions
    from ...optimise.workflow import run_robust
    from ...reports.output import to_json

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
        from ...twin import effective_params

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
        from ...optimise.preview_lead import choose_lead
        from ...tuning import load_tuning

        road = {"road_class": args.road_class, "speed_kmh": args.speed_kmh, "road_convention": args.road_convention}
        mf = load_tuning(rep["tuning"])
        from ...gate import peak_limits

        peak_A = peak_limits(mf, mf.params_for())[0]  # the scan's cap is the commanded peak the gate will hold the build to
        pv, scan = choose_lead(
            mf.params_for(), mf, cems, seeds=tuple(range(min(args.seeds, 3))), rms_max_A=args.rms_max, peak_max_A=peak_A, **road
        )
        pv.write(rep["tuning"], force=True)
        rep["preview"] = {**scan, "scan": {f"{k * 1e3:g} ms": {f"{c:g}": v for c, v in per.items()} for k, per in scan["scan"].items()}}
        from ...optimise.preview_lead import append_four_way, four_way, four_way_markdown

        rows = four_way(mf.params_for(), mf, pv, cems, bound=not args.no_bound, **road)  # bound, MF, preview, paper per load
        rep["preview"]["four_way"] = rows
        append_four_way(rep["report"]["report_md"], rows)
        if not args.json:
            print("\n".join(line for line in four_way_markdown(rows) if line.startswith(("|", "##"))))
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
    if "preview" in rep:  # the figures and the verdict above are the MF tuning's, the preview's base
        print("  (the figures and the verdict above are the causal MF tuning's; the preview's are its four-way table)")
    print(f"wrote {rep['tuning']} and {rep['report']['report_md']}")
    return 0
