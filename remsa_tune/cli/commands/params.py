"""`remsa-tune params`: print the resolved parameters (validates files and --set).

``add_parser`` declares its options, ``cmd_params`` maps them onto the library and prints the result.
"""

from __future__ import annotations

import sys

from ..common import _params
from ..options import _param_args


def add_parser(sub) -> None:
    p = sub.add_parser("params", help="print the resolved parameters (validates files and --set)")
    p.add_argument("--json", action="store_true", help='print {"source", "parameters": {name: {value, unit, group}}} as JSON')
    _param_args(p)


def cmd_params(args) -> int:
    from ...params import dumps_params, param_info

    p = _params(args)
    if args.json:
        from ...reports.output import to_json

        info = param_info()
        print(
            to_json(
                {
                    "source": p.source,
                    "parameters": {k: {"value": v, "unit": info[k]["unit"], "group": info[k]["group"]} for k, v in p.as_dict().items()},
                }
            )
        )
        return 0
    sys.stdout.write(dumps_params(p))
    return 0
