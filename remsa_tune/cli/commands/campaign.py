"""`remsa-tune campaign`: a whole test campaign from one file, resumable: sweeps, identify, tune, codegen,
verification runs, HTML report.

``add_parser`` declares its options, ``cmd_campaign`` maps them onto the library and prints the result.
"""

from __future__ import annotations

import sys

from ...errors import UserError
from ..options import _in_file, _path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "campaign", help="a whole test campaign from one file, resumable: sweeps, identify, tune, codegen, verification runs, HTML report"
    )
    p.add_argument("file", metavar="campaign.toml", type=_in_file, help="the campaign file (see the README)")
    p.add_argument(
        "--out",
        metavar="DIR",
        type=_path,
        help="campaign folder (default remsa-out/campaign-<file stem>/; a second "
        "call with the same folder resumes and repeats no finished stage)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan with the predicted current and feasibility of every run; move nothing"
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="Dask scheduler for the tuning's scenario maps (default: $REMSA_TUNE_SCHEDULER, else a local cluster)",
    )
    p.add_argument("--json", action="store_true", help="print the plan or the stage records as JSON")


def cmd_campaign(args) -> int:
    from pathlib import Path

    from ...campaign import Campaign, load_campaign
    from ...reports.output import to_json

    spec = load_campaign(args.file)
    folder = Path(args.out) if args.out else Path("remsa-out") / f"campaign-{Path(args.file).stem}"
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out {folder}: exists and is not a folder")
    camp = Campaign(spec, folder, scheduler=args.scheduler)
    if args.dry_run:
        rows = camp.plan()
        if args.json:
            print(to_json({"folder": folder, "plan": rows}))
            return 0
        print(f"campaign {spec.source} -> {folder}  (bench: {spec.bench.interface}{', armed' if spec.bench.arm else ''})")
        for r in rows:
            pred = ""
            if "predicted_rms_current_A" in r:
                pred = (
                    f"  predicted {r['predicted_rms_current_A']:.2f} A RMS, {r['predicted_peak_current_A']:.1f} A peak"
                    + (f", g {r['predicted_fit_ratio_pct']:.1f} %" if "predicted_fit_ratio_pct" in r else "")
                    + f", {'feasible' if r['feasible'] else 'NOT FEASIBLE'} ({r['note']})"
                )
            print(f"  {r['stage']:<16} {'done' if r['done'] else 'to run':<7}{pred}")
        return 0
    print(f"campaign {spec.source} -> {folder}", file=sys.stderr)
    recs = camp.run(progress=lambda line: print(line, file=sys.stderr, flush=True))
    if args.json:
        print(to_json({"folder": folder, "stages": recs}))
        return 0
    print(f"report: {recs['report']['outputs']['report']}")
    return 0
