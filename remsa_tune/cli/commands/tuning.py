"""`remsa-tune tuning`: hand trimming of a tuning, re-checked by the deployment gate.

``add_parser`` declares its options, ``cmd_tuning`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ...errors import UserError
from ..common import _params
from ..options import _param_args, _path


def add_parser(sub) -> None:
    p = sub.add_parser("tuning", help="hand trimming of a tuning, re-checked by the deployment gate")
    tsub = p.add_subparsers(dest="tuning_command", metavar="ACTION", required=True)
    q = tsub.add_parser("set", help="apply named changes (pid.P=3.2 gd.p4=600), re-run the gate and the robustness checks, write")
    q.add_argument("--tuning", metavar="FILE", type=_path, help="tuning.json to trim (its digest is verified)")
    q.add_argument("tuning_file", metavar="TUNING", nargs="?", type=_path, help="the same as --tuning (the older spelling)")
    q.add_argument("changes", nargs="+", metavar="NAME=VALUE", help="pid.*, gd.*, gp.c_em_N_s_m or gp.params.* in SI units")
    q.add_argument("--out", metavar="FILE", type=_path, required=True, help="the trimmed tuning to write")
    q.add_argument("--force", action="store_true", help="allow overwriting --out")
    q.add_argument("--json", action="store_true", help="print the changes, the gate's figures and the before/after figures as JSON")
    _param_args(q)


def _tuning_and_changes(args) -> tuple[str, list[str]]:
    """--tuning, or the positional TUNING (the older spelling), once; and the NAME=VALUE changes.

    argparse hands the first positional to TUNING whenever there are two, so a leading positional
    without '=' is the tuning, and one with '=' is the first change."""
    items = [*([args.tuning_file] if args.tuning_file is not None else []), *args.changes]
    lead = items[0] if items and "=" not in items[0] else None
    changes = items[1:] if lead is not None else items
    given = [t for t in (args.tuning, lead) if t is not None]
    if not given:
        raise UserError("tuning set: the following arguments are required: TUNING or --tuning FILE (see remsa-tune tuning set --help)")
    if len(set(given)) > 1:
        raise UserError(f"tuning set: two tunings, {given[1]} and --tuning {given[0]}; give one (see remsa-tune tuning set --help)")
    if not changes:
        raise UserError("tuning set: the following arguments are required: NAME=VALUE (see remsa-tune tuning set --help)")
    return given[0], changes


def cmd_tuning(args) -> int:
    """`tuning set`: the library's trim (remsa_tune.trim) and a table of the change at every load."""
    from ...reports.output import to_json
    from ...rig.workflow import load_verified_tuning
    from ...trim import parse_changes, trim

    args.tuning, args.changes = _tuning_and_changes(args)
    original, params = load_verified_tuning(args.tuning), _params(args)
    rep = trim(original, parse_changes(args.changes), params, args.out, force=args.force)
    if args.json:
        print(to_json(rep))
        return 0
    changed = ", ".join(f"{k} {v['from']:g} -> {v['to']:g}" for k, v in rep["changed"].items())
    print(f"trimmed tuning {rep['from_digest']} -> {rep['digest']}: {changed}; gate passed")
    print("c_em [N*s/m]   g [%] (change)    RMS [A] (change)   peak [A] (change)")
    for c, a in rep["after"].items():
        b = rep["before"][c]
        cols = [(a[k], a[k] - b[k]) for k in ("fit_ratio_pct", "rms_current_A", "peak_current_A")]
        print(f"{c:>12} " + "  ".join(f"{v:8.2f} ({d:+7.2f})" for v, d in cols))
    print(f"wrote {rep['tuning']}")
    return 0
