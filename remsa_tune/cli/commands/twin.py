"""`remsa-tune twin`: its options and what it does with them."""

from __future__ import annotations

from ..common import _check, _truth
from ..options import _in_file, _transport_args, _truth_overrides


def add_parser(sub) -> None:
    p = sub.add_parser("twin", help="serve the digital twin on a CAN bus as its own process")
    p.add_argument("--interface", metavar="NAME", required=True, help="python-can interface, e.g. remote")
    p.add_argument("--channel", metavar="NAME", help="e.g. 127.0.0.1:54701 for python-can-remote")
    p.add_argument("--bitrate", type=int)
    p.add_argument("--truth", metavar="FILE", type=_in_file, help="truth parameter file (default: the nominal file)")
    p.add_argument("--clock", default="lockstep", choices=("wall", "lockstep"))
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--max-seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help='print {"steps": ...} as JSON on stdout when it stops')
    _transport_args(p)
    _truth_overrides(p)


def cmd_twin(args) -> int:
    from ...rig.workflow import serve_twin

    _check("--seed", args.seed, 0, 2**63 - 1)
    truth = _truth(args.truth, args.sets, args.override, default="nominal.toml")
    k = serve_twin(
        truth, args.interface, args.channel, args.bitrate, args.clock, args.seed, args.max_seconds, transport=args.transport, eds=args.eds
    )
    print(__import__("remsa_tune.reports.output", fromlist=["to_json"]).to_json({"steps": k}) if args.json else f"twin served {k} steps")
    return 0
