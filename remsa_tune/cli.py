"""Command-line interface: a thin layer over the library (params, analysis, sim, reports)."""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .errors import InfeasibleError, UserError


def _param_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("parameters")
    g.add_argument("--params", metavar="FILE", help="complete parameter file (default: built-in nominal, data/nominal.toml)")
    g.add_argument("--override", metavar="FILE", action="append", default=[],
                   help="partial parameter file laid over --params (repeatable)")
    g.add_argument("--set", metavar="NAME=VALUE", action="append", default=[], dest="sets",
                   help="override one parameter, e.g. --set k_h=2e13 (repeatable; SI units)")


def _out_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", help="output folder (default: a new remsa-out/<command>-<time>/)")
    p.add_argument("--force", action="store_true", help="allow overwriting existing output files")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout")


def _scenario_args(p: argparse.ArgumentParser, cem_default: float = 0.0) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--cem", type=float, default=cem_default, metavar="N*s/m", help="REmSA damping c_em (default 0)")
    g.add_argument("--compensation", default="mf", choices=("mf", "inverse", "none"), help="default mf")
    g.add_argument("--road-class", default="B", metavar="A-H", help="ISO 8608 class (default B)")
    g.add_argument("--speed-kmh", type=float, default=70.0, help="vehicle speed [km/h] (default 70)")
    g.add_argument("--road-convention", default="iso8608", choices=("iso8608", "paper"),
                   help="road amplitude: iso8608 (correct, default) or paper (eq 14 as printed)")
    g.add_argument("--duration", type=float, default=20.0, metavar="S", help="duration [s] (default 20)")
    g.add_argument("--seed", type=int, default=0, help="road noise seed (default 0)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="remsa-tune", description=__doc__.splitlines()[0] + "\n"
                                 "HiL testing of rotary electromagnetic shock absorbers (Tornabene et al. 2024).")
    ap.add_argument("--version", action="version", version=f"remsa-tune {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("demo", help="end-to-end demo on built-in defaults: analysis, simulation, plots")
    p.add_argument("--out", metavar="DIR", help="output folder (default: a new remsa-demo/<time>/)")
    _param_args(p)

    p = sub.add_parser("analyse", aliases=["analyze"], help="bench FRF (Fig 5) and HiL poles (Fig 6)")
    p.add_argument("--cem", type=float, nargs="+", default=[0.0, 500.0, 1000.0, 1500.0], metavar="N*s/m",
                   help="REmSA damping values (default 0 500 1000 1500)")
    _out_args(p)
    _param_args(p)

    p = sub.add_parser("simulate", help="run the HiL loop on a road: fit ratio, current, tracking plot")
    _scenario_args(p)
    p.add_argument("--format", default="csv", choices=("csv", "parquet"), help="time-history format (default csv)")
    _out_args(p)
    _param_args(p)

    p = sub.add_parser("params", help="print the resolved parameters (validates files and --set)")
    _param_args(p)
    return ap


def _params(args):
    from .params import resolve

    return resolve(args.params, args.override, args.sets)


def cmd_params(args) -> int:
    from .params import dumps_params

    sys.stdout.write(dumps_params(_params(args)))
    return 0


def cmd_analyse(args) -> int:
    from . import analysis
    from .reports import plots
    from .reports.output import claim, run_dir, to_json

    params = _params(args)
    for c in args.cem:
        if not c >= 0:
            raise UserError(f"--cem {c}: REmSA damping must be >= 0 N*s/m")
    res = analysis.analyse(params, cems=args.cem)
    out = run_dir(args.out, "analyse")
    freqs = analysis.default_freqs(params)
    frfs = {m: (freqs, analysis.bench_frf(params, m, args.cem[0], freqs)) for m in ("none", "inverse", "mf")}
    files = {"bode_png": plots.bode(frfs, claim(out / "bode_fig5.png", args.force),
                                    title=f"Closed-loop bench θ_l/θ_l,ref, c_em = {args.cem[0]:g} N·s/m (Fig 5)"),
             "poles_png": plots.poles({m: {c: analysis.hil_poles(params, m, c) for c in args.cem} for m in ("none", "mf")},
                                      claim(out / "poles_fig6.png", args.force))}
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
    print("G_p(s) = k1 (s+z1) / (s (s+p1) (s^2+a1 s+a2)), theta_l[rad]/i_in[A], from the model at c_em = "
          f"{params.compensation.gp_cem:g} N·s/m:")
    print("  " + ", ".join(f"{k} = {v:.4g}" for k, v in gp.items() if k != "integrator_root"))
    for k, v in files.items():
        print(f"wrote {v}")
    return 0


def cmd_simulate(args) -> int:
    from .reports import plots
    from .reports.output import claim, run_dir, to_json, write_table
    from .sim.simulate import Scenario, simulate

    params = _params(args)
    sc = Scenario(c_em_N_s_m=args.cem, compensation=args.compensation, road_class=args.road_class,
                  speed_kmh=args.speed_kmh, road_convention=args.road_convention, duration_s=args.duration,
                  seed=args.seed).validate()
    res = simulate(params, sc)
    out = run_dir(args.out, "simulate")
    stem = f"sim_{sc.compensation}_cem{sc.c_em_N_s_m:g}_{sc.road_class.upper()}{sc.speed_kmh:g}_{sc.road_convention}_s{sc.seed}"
    files = {"history": write_table(res.frame(), out / f"{stem}.{args.format}", args.force),
             "tracking_png": plots.tracking(res, claim(out / f"{stem}.png", args.force))}
    summary = {**res.summary(), "params": params.source, "files": files}
    if args.json:
        print(to_json(summary))
        return 0
    m = res.metrics
    print(f"HiL simulation: {plots.LABELS[sc.compensation]}, c_em = {sc.c_em_N_s_m:g} N·s/m, ISO-{sc.road_class.upper()} "
          f"{sc.speed_kmh:g} km/h ({sc.road_convention} road), {sc.duration_s:g} s, seed {sc.seed}")
    print(f"  fit ratio g vs quarter-car stroke demand : {m['fit_ratio_pct']:.2f} %")
    print(f"  fit ratio g vs G_d-filtered reference    : {m['fit_ratio_gd_pct']:.2f} %")
    print(f"  input-motor current RMS / peak           : {m['rms_current_A']:.2f} A / {m['peak_current_A']:.1f} A"
          f"  (demand peak {m['peak_current_demand_A']:.1f} A, limit {params.bench.i_sat:g} A)")
    print(f"  time saturated                           : {m['saturated_pct']:.2f} %")
    print(f"  RMS road / stroke demand                 : {m['rms_road_mm']:.2f} mm / {m['rms_stroke_demand_mm']:.2f} mm")
    up = ", ".join(f"{p['freq_hz']:.2f} Hz (Re {p['real_per_s']:+.2f}/s)" for p in m["unstable_poles"])
    print(f"  stable                                   : {'yes' if m['stable'] else 'NO'}" + (f" — unstable poles {up}" if up else ""))
    if m["saturated_pct"] > 1.0:
        print(f"  warning: the drive saturates {m['saturated_pct']:.1f} % of the time: g is not meaningful for this "
              "scenario at this current limit")
    for k, v in files.items():
        print(f"wrote {v}")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(_params(args), args.out)
    return 0


COMMANDS = {"demo": cmd_demo, "analyse": cmd_analyse, "analyze": cmd_analyse, "simulate": cmd_simulate,
            "params": cmd_params}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except UserError as exc:
        print(f"remsa-tune: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except InfeasibleError as exc:
        print(f"remsa-tune: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("remsa-tune: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
