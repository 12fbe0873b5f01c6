"""`remsa-tune simulate`: run the HiL loop on a road: fit ratio, current, tracking plot.

``add_parser`` declares its options, ``cmd_simulate`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ..common import _given_params, _noise_seed, _plant, _plant_line, _scenario, _tuned_params, _tuning, _warn
from ..options import _cem_profile_arg, _noise_seed_args, _out_args, _path, _scenario_args, _sensor_noise_arg, _tuned_param_args


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="run the HiL loop on a road: fit ratio, current, tracking plot")
    _scenario_args(p)
    p.add_argument(
        "--tuning",
        metavar="FILE",
        type=_path,
        help="tuning.json from optimise (its controller and G_p model; default: the parameter file's own controller)",
    )
    _sensor_noise_arg(p, "of the real-time side (default: the parameter file's [sensors] table, noise and quantisation")
    _noise_seed_args(p, "the real-time side's readings get (independent of the road's --seed)")
    _cem_profile_arg(p)
    p.add_argument("--format", default="csv", choices=("csv", "parquet"), help="time-history format (default csv)")
    p.add_argument("--plot", action="store_true", help="also draw the tracking plot (Fig 8; adds about 1 s)")
    _out_args(p)
    _tuned_param_args(p)


def cmd_simulate(args) -> int:
    from ...reports import plots
    from ...reports.output import claim, run_dir, to_json, write_table
    from ...sim.simulate import simulate

    given = _given_params(args)
    tuning = _tuning(args.tuning)
    params = _tuned_params(args, tuning, given)
    noise = args.sensor_noise or (None, None)
    sc = _scenario(args, args.compensation, sensor_noise_deg=noise[0], sensor_noise_N=noise[1], noise_seed=_noise_seed(args))
    res = simulate(params, sc, tuning=tuning)
    sc = res.scenario
    out = run_dir(args.out, "simulate")
    stem = f"sim_{sc.compensation}_cem{sc.c_em_N_s_m:g}_{sc.road_class.upper()}{sc.speed_kmh:g}_{sc.road_convention}_s{sc.seed}"
    stem += f"_n{sc.noise_seed}" if sc.noise_seed else ""  # another noise seed: another file, not a clash
    files = {"history": write_table(res.columns(), claim(out / f"{stem}.{args.format}", args.force), args.force)}
    if args.plot:
        files["tracking_png"] = plots.tracking(
            res, claim(out / f"{stem}.png", args.force), plant=plots.plant_label(params), i_sat_A=params.bench.i_sat
        )
    plant = _plant(args, params, tuning)
    summary = {**res.summary(), "params": params.source, "plant": plant, "tuning": args.tuning, "files": files}
    _warn(res.metrics["warnings"])
    if args.json:
        print(to_json(summary))
        return 0
    m = res.metrics
    print(
        f"HiL simulation: {plots.LABELS[sc.compensation]}, c_em = {sc.c_em_N_s_m:g} N·s/m, ISO-{sc.road_class.upper()} "
        f"{sc.speed_kmh:g} km/h ({sc.road_convention} road), {sc.duration_s:g} s, seed {sc.seed}, noise seed {sc.noise_seed}"
    )
    print(f"  {_plant_line(plant)}")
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
