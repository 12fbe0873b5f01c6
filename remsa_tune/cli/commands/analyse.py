"""`remsa-tune analyse`: bench FRF (Fig 5) and HiL poles (Fig 6).

``add_parser`` declares its options, ``cmd_analyse`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ..common import _check, _limits, _params, _setup, _tuning
from ..options import _loads_arg, _out_args, _param_args, _path


def add_parser(sub) -> None:
    p = sub.add_parser("analyse", aliases=["analyze"], help="bench FRF (Fig 5) and HiL poles (Fig 6)")
    _loads_arg(p, "REmSA damping values")
    p.add_argument(
        "--tuning",
        metavar="FILE",
        type=_path,
        help="tuning.json from optimise (its controller and G_p model; default: the parameter file's own controller)",
    )
    _out_args(p)
    _param_args(p)


def cmd_analyse(args) -> int:
    from ... import analysis
    from ...reports import plots
    from ...reports.output import claim, run_dir, to_json

    params = _params(args)
    _check("--cem", args.cem, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    tuning = _tuning(args.tuning)
    out = run_dir(args.out, "analyse")  # refuse an unusable folder before the work
    res = analysis.analyse(params, cems=args.cem, tuning=tuning)
    from ...margins import margins_over_loads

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
