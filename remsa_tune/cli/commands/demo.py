"""`remsa-tune demo`: the whole chain on built-in defaults: analysis, simulation, sweep, identify, robust
tuning, codegen, rig loop on the twin.

``add_parser`` declares its options, ``cmd_demo`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ..common import _params
from ..options import _param_args, _path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole chain on built-in defaults: analysis, simulation, sweep, identify, robust tuning, codegen, rig loop on the twin",
    )
    p.add_argument("--out", metavar="DIR", type=_path, help="output folder (default: a new remsa-demo/<time>/)")
    _param_args(p)


def cmd_demo(args) -> int:
    from ...demo import run_demo

    run_demo(_params(args), args.out)
    return 0
