"""`remsa-tune codegen`: C code of the real-time step for a tuning: sources, header, library, test program.

``add_parser`` declares its options, ``cmd_codegen`` maps them onto the library and prints the result.
"""

from __future__ import annotations

from ...errors import UserError
from ..common import _check, _deployment_gate, _given_params, _limits, _tuned_params
from ..options import _path, _tuned_param_args


def add_parser(sub) -> None:
    p = sub.add_parser("codegen", help="C code of the real-time step for a tuning: sources, header, library, test program")
    p.add_argument("--tuning", metavar="FILE", type=_path, help="tuning.json from optimise (its digest is verified)")
    p.add_argument("tuning_file", metavar="TUNING", nargs="?", type=_path, help="the same as --tuning (the older spelling)")
    p.add_argument("--out", metavar="DIR", type=_path, default="build", help="build folder (default build/)")
    p.add_argument(
        "--cem",
        type=float,
        default=0.0,
        metavar="N*s/m",
        help="the c_em input's default in the constants (a scheduled MF step takes c_em every tick; default 0)",
    )
    p.add_argument("--force", action="store_true", help="overwrite a non-empty build folder")
    p.add_argument("--override-gate", action="store_true", help="generate code for a tuning the deployment gate refuses (recorded)")
    p.add_argument(
        "--fmu",
        action="store_true",
        help="also an FMI 2.0 co-simulation FMU of the same step (<out>/remsa_rt_tick_<mode>.fmu, sources inside)",
    )
    p.add_argument("--json", action="store_true", help="print the build (folder, library, test program, manifest) as JSON")
    _tuned_param_args(p)


def _tuning_path(args) -> str:
    """--tuning, or the positional TUNING (the older spelling); one of them, once."""
    given = [t for t in (args.tuning, args.tuning_file) if t is not None]
    if not given:
        raise UserError("codegen: the following arguments are required: TUNING or --tuning FILE (see remsa-tune codegen --help)")
    if len(set(given)) > 1:
        raise UserError(f"codegen: two tunings, {given[1]} and --tuning {given[0]}; give one (see remsa-tune codegen --help)")
    return given[0]


def cmd_codegen(args) -> int:
    from ...codegen.build import generate
    from ...models.road import coefficients as road_coefficients
    from ...reports.output import to_json
    from ...rig.workflow import load_verified_tuning
    from ...sim.simulate import Scenario

    _check("--cem", args.cem, 0.0, _limits().MAX_CEM_N_S_M, "N*s/m")
    given = _given_params(args)
    args.tuning = _tuning_path(args)
    tuning = load_verified_tuning(args.tuning)  # code for a target: only what optimise wrote
    params = _tuned_params(args, tuning, given)
    sc = tuning.scenarios or {}
    d = Scenario()
    road = (sc.get("road_class", d.road_class), sc.get("speed_kmh", d.speed_kmh), sc.get("road_convention", d.road_convention))
    gain, omega0, _ = road_coefficients(params, *road)
    loads = sorted({float(args.cem), *(float(c) for c in sc.get("c_em_N_s_m", []))})
    deployment = _deployment_gate(tuning, params, loads, road, args.override_gate)
    b = generate(
        tuning, params, args.out, c_em=args.cem, force=args.force, road_gain=gain, omega0=omega0, deployment=deployment, fmu=args.fmu
    )
    if args.json:
        print(to_json({"folder": b.folder, "library": b.library, "test_program": b.test_program, "manifest": b.manifest}))
        return 0
    print(f"generated {b.manifest['function']} ({b.manifest['nx_rt']} states) for tuning {b.manifest['tuning_digest']}")
    carried = "the model the tuning carries" if b.manifest["model"]["carried_by_tuning"] else "a plant that differs from the tuning's model"
    sched = "G_p scheduled on the c_em of each tick" if b.manifest["scheduled"] else f"G_p built at c_em = {tuning.gp_cem:g} N·s/m"
    print(f"  model: {b.manifest['model']['source']} ({carried}); {sched}")
    for f in b.manifest["files"]:
        print(f"  {b.folder / f}")
    print(f"  {b.folder / 'manifest.json'}")
    if b.manifest.get("fmu"):
        print(f"FMI 2.0 co-simulation FMU: {b.folder / b.manifest['fmu']['file']}")
    return 0
