"""`remsa-tune rtcheck`: this machine's scheduling latency at 4 kHz (cyclictest-like), with and without the
real-time options: is 4 kHz realistic here?.

``add_parser`` declares its options, ``cmd_rtcheck`` maps them onto the library and prints the result.
"""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser(
        "rtcheck",
        help="this machine's scheduling latency at 4 kHz (cyclictest-like), with and "
        "without the real-time options: is 4 kHz realistic here?",
    )
    p.add_argument("--seconds", type=float, default=3.0, help="measuring time per mode (default 3 s)")
    p.add_argument("--rt-priority", type=int, default=50, metavar="N", help="SCHED_FIFO priority (default 50)")
    p.add_argument("--cpu", type=int, metavar="K", help="pin to CPU K (default: not pinned)")
    p.add_argument("--work-us", type=float, default=100.0, help="time the loop's work needs per tick (default 100 us)")
    p.add_argument("--json", action="store_true", help="print the latencies of every mode and the verdict as JSON")


def cmd_rtcheck(args) -> int:
    from ...reports.output import to_json
    from ...rig.rt import RtOptions, rt_check

    rep = rt_check(args.seconds, opts=RtOptions(priority=args.rt_priority, cpu=args.cpu), work_budget_us=args.work_us)
    if args.json:
        print(to_json(rep))
        return 0
    print(f"wake-up latency at {rep['rate_hz']:.0f} Hz, {rep['seconds']:g} s per mode:")
    print(f"  {'mode':<14} {'settings':<52} {'p50':>6} {'p99':>6} {'p99.9':>7} {'max':>7}  over budget")
    for name, m in rep["modes"].items():
        got = ", ".join(m["options"]["granted"]) or "none"
        if m["spin_us"]:
            got += f", spin {m['spin_us']:.0f} us"
        print(
            f"  {name:<14} {got:<52} {m['p50_us']:>6.0f} {m['p99_us']:>6.0f} {m['p999_us']:>7.0f} {m['max_us']:>7.0f}"
            f"  {m['miss_pct']:.3f} %"
        )
    print(f"  (us; over budget: later than one tick minus {rep['work_budget_us']:.0f} us of work)")
    print(rep["verdict"])
    return 0
