"""`remsa-tune twin`: serve the digital twin on a CAN bus as its own process.

``add_parser`` declares its options, ``cmd_twin`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ..common import _noise_seed, _plant, _plant_line, _truth
from ..options import _in_file, _noise_seed_args, _transport_args, _truth_overrides


def add_parser(sub) -> None:
    p = sub.add_parser("twin", help="serve the digital twin on a CAN bus as its own process")
    p.add_argument("--interface", metavar="NAME", required=True, help="python-can interface, e.g. remote")
    p.add_argument("--channel", metavar="NAME", help="e.g. 127.0.0.1:54701 for python-can-remote (default: python-can's configuration)")
    p.add_argument("--bitrate", type=int, help="bit rate for real interfaces (default: the interface's)")
    p.add_argument("--truth", metavar="FILE", type=_in_file, help="truth parameter file (default: the nominal file)")
    p.add_argument(
        "--clock",
        default="lockstep",
        choices=("wall", "lockstep"),
        help="lockstep: one step per DRIVE_CMD frame (default); wall: 4 kHz real time",
    )
    _noise_seed_args(p, "the twin adds to its readings", old_spelling=True)
    p.add_argument("--max-seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help='print {"steps": ...} as JSON on stdout when it stops')
    _transport_args(p)
    _truth_overrides(p)


def cmd_twin(args) -> int:
    from ...rig.workflow import serve_twin

    seed = _noise_seed(args, old_spelling=True)
    truth = _truth(args.truth, args.sets, args.override, default="nominal.toml")
    k = serve_twin(
        truth, args.interface, args.channel, args.bitrate, args.clock, seed, args.max_seconds, transport=args.transport, eds=args.eds
    )
    plant = _plant(args, truth)
    if args.json:
        print(__import__("remsa_tune.reports.output", fromlist=["to_json"]).to_json({"steps": k, "plant": plant}))
    else:
        print(f"{_plant_line(plant)}\ntwin served {k} steps")
    return 0
