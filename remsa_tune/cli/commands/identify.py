"""`remsa-tune identify`: fit k_h, c_h, c_p, F_c (or any bench parameter) to sweep recordings.

``add_parser`` declares its options, ``cmd_identify`` maps them onto the library and prints the result.
"""

from __future__ import annotations

import argparse
import sys

from ...errors import UserError
from ...identify.structures import STRUCTURES
from ...inputs import bounded
from ..common import _params, _truth
from ..options import _in_file, _param_args, _path


def _given(text: str) -> str:
    """--map, --reference, --free, --fix: an empty value (an unset shell variable) is refused, never skipped."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty value (an unset variable?)")
    return text


def add_parser(sub) -> None:
    p = sub.add_parser("identify", help="fit k_h, c_h, c_p, F_c (or any bench parameter) to sweep recordings")
    p.add_argument(
        "sweeps",
        nargs="+",
        metavar="SWEEP",
        type=_in_file,
        help="sweep recording(s): CSV (.csv, .csv.gz), Parquet, "
        "MATLAB .mat (v5, v7.3), MDF4 (.mf4) or the rig loop's BLF/ASC log; several are fitted jointly",
    )
    p.add_argument(
        "--validate", metavar="SWEEP", type=_in_file, action="append", default=[], help="held-out recording(s) for the validation fit"
    )
    p.add_argument(
        "--free",
        metavar="NAME",
        type=_given,
        action="append",
        default=[],
        help="free one more parameter (repeatable; default free: k_h, c_h, c_p, F_c)",
    )
    p.add_argument("--fix", metavar="NAME", type=_given, action="append", default=[], help="fix a default-free parameter (repeatable)")
    p.add_argument("--bound", metavar="NAME=LO:HI", action="append", default=[], help="bound a free parameter (SI)")
    p.add_argument(
        "--map",
        metavar="STD=NAME[:UNIT]",
        type=_given,
        action="append",
        default=[],
        help="signal names and units, e.g. i_in_A=Iq:mA,theta_deg=Angle:rad,p_a_bar=PA:kPa",
    )
    p.add_argument(
        "--reference",
        metavar="SPEC",
        type=_given,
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
        choices=("auto", *STRUCTURES),
        help="model structure: base, + free drive lag tau_drive, + free friction smoothing v_c, + free pump leakage C_l; "
        "auto (default) picks by BIC and reports why",
    )
    p.add_argument("--resample", action="store_true", help="resample non-uniform records onto the model's Ts grid")
    p.add_argument("--no-current", action="store_true", help="fit the lever angle only (not the drive current)")
    p.add_argument("--truth", metavar="FILE", type=_in_file, help="truth file of a twin recording: report the errors against it")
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

    from ...identify.data import parse_map
    from ...identify.fit import DEFAULT_FREE, FitOptions
    from ...identify.workflow import ImplausibleIdentification, run_identify
    from ...reports.output import run_dir, to_json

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
    from ...identify.fit import residual_colour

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
