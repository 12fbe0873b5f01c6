"""`remsa-tune busload`: CAN bus load of the rig loop at 4 kHz, classic CAN or CAN FD.

``add_parser`` declares its options, ``cmd_busload`` maps them onto the library and prints the result.
"""

from __future__ import annotations

import sys


def add_parser(sub) -> None:
    p = sub.add_parser("busload", help="CAN bus load of the rig loop at 4 kHz, classic CAN or CAN FD")
    p.add_argument("--bitrate", type=float, default=1e6, help="nominal bit rate [bit/s] (default 1e6)")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switch")
    p.add_argument("--data-bitrate", type=float, default=5e6, help="CAN FD data bit rate [bit/s] (default 5e6)")
    p.add_argument("--typical", action="store_true", help="without worst-case bit stuffing")
    p.add_argument("--accept-overload", action="store_true", help="accept a configuration above 80 %% (exit 0)")
    p.add_argument("--json", action="store_true", help="print the frames, the load and whether it is accepted as JSON")


def cmd_busload(args) -> int:
    from ...can_frames import bus_load
    from ...reports.output import to_json

    r = bus_load(args.bitrate, args.fd, args.data_bitrate, worst_case=not args.typical)
    over = r["load_pct"] > 80.0
    if args.json:
        print(to_json({**r, "accepted": not over or args.accept_overload}))
    else:
        kind = (
            f"CAN FD {args.bitrate / 1e6:g}/{args.data_bitrate / 1e6:g} Mbit/s" if args.fd else f"classic CAN {args.bitrate / 1e6:g} Mbit/s"
        )
        print(f"{kind}, {'typical' if args.typical else 'worst-case'} bit stuffing, 4 kHz loop:")
        for f in r["frames"]:
            print(f"  {f['frame']:<10} {f['dlc']} B at {f['rate_hz']:>6g} Hz: {f['frame_us']:6.1f} us/frame, {f['load_pct']:5.1f} %")
        print(f"  bus load {r['load_pct']:.1f} %")
    if over and not args.accept_overload:
        print(
            f"remsa-tune: error: bus load {r['load_pct']:.1f} % is above 80 %; use a faster bus (--fd) or pass --accept-overload",
            file=sys.stderr,
        )
        return 2
    return 0
