"""`remsa-tune monitor`: replay a finished run's CAN log (BLF) in the live monitor page.

``add_parser`` declares its options, ``cmd_monitor`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ..common import _params
from ..options import _param_args, _path


def add_parser(sub) -> None:
    p = sub.add_parser("monitor", help="replay a finished run's CAN log (BLF) in the live monitor page")
    p.add_argument("log", metavar="LOG", type=_path, help="the run's CAN log (run.blf); its signal table beside it adds theta_ref")
    p.add_argument("--port", type=int, default=5006, help="serve on http://127.0.0.1:PORT/ (default 5006; 0: free)")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed, x real time (default 1)")
    p.add_argument("--exit-at-end", action="store_true", help="exit when the replay ends (default: serve until Stop or Ctrl-C)")
    _param_args(p)


def cmd_monitor(args) -> int:
    from ...monitor.replay import replay

    n = replay(args.log, _params(args), port=args.port, speed=args.speed, exit_at_end=args.exit_at_end)
    print(f"replayed {n} snapshots of {args.log}")
    return 0
