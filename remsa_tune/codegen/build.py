"""`remsa-tune codegen`: C sources for the real-time step, a header, a shared library, a small
C test program, and a manifest.

The generated function ``rt_tick_<mode>`` is the real-time half of the ONE HiL step
(``HilModel.rt_step``: quarter car, road, G_d, G_p^-1 feedforward, PID with anti-windup and the
drive saturation) plus the limit checks of the rig's watchdog, so the real-time target, the rig
loop and ``simulate`` run the same equations. ``design_<mode>`` (the compensation design from
the model parameters) is emitted too, for a target that schedules G_p on c_em itself.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import UserError
from ..limits import FLAG_LIMIT, FLAGS, LIMITS, Limits
from ..models import modes
from ..models.hil import MEASUREMENTS, RT_OUTPUTS, SCENARIO, design_coeffs, hil_model
from ..models.symbols import ParamView, theta_symbol
from ..params import Params, TwinParams
from ..reports.output import foreign_files, to_json, write_text
from ..sim.compiled import cache_dir, compiler, emit_c
from ..tuning import Tuning, differing_params
from .abi import CFLAGS, RT_MEASUREMENTS, M  # noqa: F401 (re-exported)


@cache
def rt_tick(mode: str) -> ca.Function:
    """(x_rt, meas=[theta_l rad, F_p N, p_a Pa, p_b Pa], w, scenario, theta, coeffs, limits)
    -> (x_rt_next, i_in, y, flags): rt_step plus the watchdog's limit checks."""
    m = hil_model(mode)
    theta = theta_symbol()
    x = ca.SX.sym("x_rt", m.nx_rt)
    meas = ca.SX.sym("meas", len(RT_MEASUREMENTS))
    w = ca.SX.sym(m.road_input, m.n_road)  # w_k, or a preview mode's [w_k .. w_{k+H}, valid]
    scen = ca.SX.sym("scenario", 3)
    co = ca.SX.sym("coeffs", m.n_coeffs)
    lim = ca.SX.sym("limits", len(LIMITS))
    xn, i_in, y = m.rt_step(x, meas[: len(MEASUREMENTS)], w, scen, theta, co)
    return ca.Function(
        "rt_tick_" + mode,
        [x, meas, w, scen, theta, co, lim],
        [xn, i_in, y, limit_flags(meas, y[RT_OUTPUTS.index("i_cmd_A")], lim)],
        ["x_rt", "meas", m.road_input, "scenario", "theta", "coeffs", "limits"],
        ["x_rt_next", "i_in", "y", "flags"],
    )


def limit_flags(meas, i_cmd, lim):
    """The watchdog's limit checks (FLAGS) on the readings and the current command. A line pressure
    not received yet (NaN) is not checked: C99 fmax/fmin return the other one."""
    p_a, p_b = meas[M.p_a_Pa], meas[M.p_b_Pa]
    flags = {
        "angle_limit": lambda limit: ca.fabs(meas[M.theta_l_rad]) > limit,
        "pressure_high": lambda limit: ca.fmax(p_a, p_b) > limit,
        "pressure_low": lambda limit: ca.fmin(p_a, p_b) < limit,
        "current_limit": lambda limit: ca.fabs(i_cmd) > limit,
    }
    return ca.vertcat(*(flags[f](lim[LIMITS.index(FLAG_LIMIT[f])]) for f in FLAGS))


@cache
def sweep_tick() -> ca.Function:
    """The real-time step of the closed-loop sweep (section III-A): the PID of
    ``control.controller_step`` in mode "none" (no compensation), with the reference theta_ref
    [rad] as its scalar input ``w``, and the watchdog's limit checks. The same signature as
    :func:`rt_tick` (``scenario`` unused), so the rig loop and a target's harness call either."""
    st = modes.structure("none")
    theta = theta_symbol()
    p = ParamView(theta)
    x = ca.SX.sym("x_rt", st.nx)
    meas = ca.SX.sym("meas", len(RT_MEASUREMENTS))
    w = ca.SX.sym("w")
    scen = ca.SX.sym("scenario", 3)
    co = ca.SX.sym("coeffs", modes.n_coeffs(st))
    lim = ca.SX.sym("limits", len(LIMITS))
    xn, out = modes.controller_step(x, w, meas[M.theta_l_rad], co, st, p)
    ys = {"theta_ref_rad": w, "theta_d_rad": out["theta_d"], "i_cmd_A": out["i_cmd"], "i_in_A": out["i_in"], "i_ff_A": out["i_ff"]}
    y = ca.vertcat(*(ys[n] for n in RT_OUTPUTS))
    return ca.Function(
        "sweep_tick",
        [x, meas, w, scen, theta, co, lim],
        [xn, out["i_in"], y, limit_flags(meas, out["i_cmd"], lim)],
        ["x_rt", "meas", "w", "scenario", "theta", "coeffs", "limits"],
        ["x_rt_next", "i_in", "y", "flags"],
    )


def _c_indices(kind: str, names) -> str:
    """C macros naming the positions of a vector: REMSA_RT_N<kind> and REMSA_RT_<kind>_<NAME>."""
    return f"#define REMSA_RT_N{kind} {len(names)}\n" + "".join(f"#define REMSA_RT_{kind}_{n.upper()} {i}\n" for i, n in enumerate(names))


def _c_array(name: str, values) -> str:
    vals = ",\n  ".join(f"{float(v)!r}" for v in values)
    return f"const double {name}[{len(values)}] = {{\n  {vals}\n}};\n"


TEST_MAIN = r"""/* remsa-tune generated test program: runs the real-time step over a pseudo-random input
 * sequence, prints a checksum of the outputs and the time per call. */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "@NAME@.h"
#include "remsa_rt_data.h"

static int cmp_double(const void* a, const void* b) {
  double d = *(const double*)a - *(const double*)b;
  return (d > 0) - (d < 0);
}

int main(int argc, char** argv) {
  long n = argc > 1 ? atol(argv[1]) : 1000000;
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  @NAME@_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const casadi_real* arg[16]; casadi_real* res[16];
  casadi_int iw[64]; casadi_real* w = (casadi_real*)malloc(sizeof(casadi_real) * (size_t)(sz_w + 1));
  double x[REMSA_RT_NX] = {0}, xn[REMSA_RT_NX], meas[REMSA_RT_NMEAS] = {0}, wn[REMSA_RT_NROAD] = {0};
  double i_in = 0, y[REMSA_RT_NY] = {0}, flags[REMSA_RT_NFLAG];
  meas[REMSA_RT_MEAS_P_A_PA] = meas[REMSA_RT_MEAS_P_B_PA] = REMSA_RT_PRECHARGE_PA;
  if (sz_arg > 16 || sz_res > 16 || sz_iw > 64) { fprintf(stderr, "work sizes exceed the test's buffers\n"); return 1; }
  unsigned long long s = 88172645463325252ULL;
  double sum = 0, worst = 0;
  int per_call = argc > 2; /* a second argument: time every call, print the median and the worst */
  double* t_call = per_call ? (double*)malloc(sizeof(double) * (size_t)n) : 0;
  struct timespec t0, t1, c0, c1;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (long k = 0; k < n; ++k) {
    s ^= s << 13; s ^= s >> 7; s ^= s << 17;
    for (int j = REMSA_RT_NROAD - 1; j > 0; --j) wn[j] = wn[j - 1]; /* the samples ahead shift by one */
    wn[0] = ((double)(s % 2000001) / 1000000.0 - 1.0);
    if (REMSA_RT_NPREVIEW > 0) wn[REMSA_RT_NROAD - 1] = 1.0; /* preview valid */
    meas[REMSA_RT_MEAS_THETA_L_RAD] = 0.5 * y[REMSA_RT_Y_THETA_REF_RAD] * (k > 0); meas[REMSA_RT_MEAS_F_P_N] = 0.0;
    arg[0] = x; arg[1] = meas; arg[2] = wn; arg[3] = remsa_rt_scenario; arg[4] = remsa_rt_theta;
    arg[5] = remsa_rt_coeffs; arg[6] = remsa_rt_limits;
    res[0] = xn; res[1] = &i_in; res[2] = y; res[3] = flags;
    if (per_call) clock_gettime(CLOCK_MONOTONIC, &c0);
    if (@NAME@(arg, res, iw, w, 0)) { fprintf(stderr, "step failed\n"); return 1; }
    if (per_call) {
      clock_gettime(CLOCK_MONOTONIC, &c1);
      t_call[k] = (c1.tv_sec - c0.tv_sec) * 1e9 + (c1.tv_nsec - c0.tv_nsec);
      if (t_call[k] > worst) worst = t_call[k];
    }
    for (int i = 0; i < REMSA_RT_NX; ++i) x[i] = xn[i];
    sum += i_in;
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  double ns = ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / (double)n;
  printf("steps %ld checksum %.17g ns_per_step %.1f\n", n, sum, ns);
  if (per_call) {
    qsort(t_call, (size_t)n, sizeof(double), cmp_double);
    printf("median_ns %.1f worst_ns %.1f\n", t_call[n / 2], worst);
    free(t_call);
  }
  free(w);
  return 0;
}
"""


@dataclass
class Build:
    folder: Path
    library: Path
    test_program: Path
    manifest: dict


def _precharge_Pa(params: Params) -> float:
    return (params.twin or TwinParams()).precharge_bar * 1e5


def default_limits(params: Params) -> np.ndarray:
    """The watchdog's default limits (:class:`remsa_tune.limits.Limits`) as the compiled step's ``limits`` input."""
    return np.array(Limits().checked(params).vector())


def generate(
    tuning: Tuning,
    params: Params,
    out_dir: str | Path,
    c_em: float = 0.0,
    limits=None,
    force: bool = False,
    road_gain: float = 0.0,
    omega0: float = 0.0,
    deployment: dict | None = None,
    fmu: bool = False,
) -> Build:
    """Write sources, compile the shared library and the test program, write manifest.json.

    ``deployment``: the deployment gate's figures (``remsa_tune.gate``) and whether it was
    overridden, recorded in the manifest. ``fmu``: also an FMI 2.0 co-simulation FMU of the same
    step (``codegen.fmu``), listed in the manifest."""
    out = _folder(out_dir, force)
    mode = tuning.compensation
    m = hil_model(mode)
    model = tuning.model_params(params)  # the model the step carries: design_<mode>(theta) gives its coefficients
    theta = np.array(model.vector())
    coeffs = design_coeffs(model, mode)
    lim = default_limits(params) if limits is None else np.asarray(limits, dtype=float)
    head = {
        "deployment_gate": deployment,
        "tuning_digest": tuning.digest(),
        "compensation": mode,
        "c_em_N_s_m": c_em,
        "scheduled": tuning.scheduled and modes.compensation(mode).scheduled,
        "model": {"source": params.source, "carried_by_tuning": _carries_its_model(tuning, params)},
    }
    return _build(
        out,
        rt_tick(mode),
        [m.design],
        theta,
        coeffs,
        lim,
        [c_em, road_gain, omega0],
        head,
        f"tuning {tuning.digest()}",
        "w" if not m.n_preview else f"road_preview [w_k .. w_(k+{m.n_preview}), preview valid]",
        _precharge_Pa(params),
        params.controller.Ts,
        fmu,
    )


def generate_sweep(params: Params, out_dir: str | Path, c_em: float = 0.0, limits=None, force: bool = False) -> Build:
    """The sweep tick (:func:`sweep_tick`) of ``params``' PID: sources, library, test program, manifest."""
    out = _folder(out_dir, force)
    theta = np.array(params.vector())
    coeffs = design_coeffs(theta, "none")
    lim = default_limits(params) if limits is None else np.asarray(limits, dtype=float)
    head = {"tuning_digest": None, "compensation": "none", "c_em_N_s_m": c_em, "scheduled": False, "params_source": params.source}
    return _build(
        out,
        sweep_tick(),
        [],
        theta,
        coeffs,
        lim,
        [c_em, 0.0, 0.0],
        head,
        f"the sweep PID of {params.source}",
        "w = theta_ref [rad]",
        _precharge_Pa(params),
        params.controller.Ts,
    )


def _carries_its_model(tuning: Tuning, params: Params) -> bool:
    """Whether the build's parameters are the model the tuning carries (False: the user said the plant differs)."""
    carried = tuning.carried_params()
    return False if carried is None else not differing_params(carried, params)


def _folder(out_dir, force: bool) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not force:
        raise UserError(f"{out}: exists and is not empty; set force to overwrite it", "force")
    problem = foreign_files(out) if out.is_dir() else None
    if problem:  # force replaces only a build this tool made, never a user's files
        raise UserError(f"{out}: {problem}; not overwritten, even with force (choose another folder)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "manifest.json").unlink(missing_ok=True)  # written last: a build without it is incomplete
    return out


def _build(out: Path, *args) -> Build:
    """:func:`_emit` into ``out``; a file that cannot be written (full disk, read-only) is one UserError
    naming the build folder (without its manifest, written last, the folder is an incomplete build)."""
    from ..reports.output import os_error

    fresh = not any(out.iterdir())  # an empty folder: whatever is in it after a failure is this call's
    try:
        return _emit(out, *args)
    except OSError as exc:
        if fresh:  # a failed new build leaves no half-written sources behind (a --force rebuild keeps its old files)
            import shutil

            for p in list(out.iterdir()):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
        raise os_error(out, exc, "cannot write the codegen build") from None


def _compile(out: Path, cmd: list[str]) -> None:
    r = subprocess.run(cmd, cwd=out, capture_output=True, text=True)
    if r.returncode != 0:
        raise UserError(f"{out}: compilation failed: {r.stderr.strip().splitlines()[-1] if r.stderr else r.returncode}")


def _step_object(out: Path, name: str, cc: str, version: str) -> Path:
    """The object file of the generated step ``out/<name>.c``, compiled with CFLAGS into the compiled-code
    cache (``sim.compiled.cache_dir``), keyed by the source, its header, the command and the compiler's version.
    The step's C depends only on the compensation mode (the build's numbers are in remsa_rt_data.c), so a
    rebuild, another c_em or another tuning of the same mode links the object already compiled."""
    cmd = [cc, *CFLAGS, "-c"]
    blob = b"".join((out / f).read_bytes() for f in (f"{name}.c", f"{name}.h"))
    key = hashlib.sha256(blob + " ".join([*cmd, version]).encode()).hexdigest()[:16]
    cache = cache_dir()
    obj = cache / f"{name}_{key}.o"
    if not obj.exists():
        tmp = cache / f"{obj.name}.{os.getpid()}.tmp.o"
        try:
            _compile(out, [*cmd, f"{name}.c", "-o", str(tmp)])
            os.replace(tmp, obj)  # atomic: a concurrent build never links a half-written object
        finally:
            tmp.unlink(missing_ok=True)
    return obj


def _emit(
    out: Path,
    fn: ca.Function,
    extra,
    theta,
    coeffs,
    lim,
    scenario,
    head: dict,
    what: str,
    w_doc: str,
    precharge_Pa: float,
    Ts_s: float,
    fmu: bool = False,
) -> Build:
    """Emit fn (and extra functions) with the constants, compile library and test program, write the manifest."""
    name = fn.name()
    nx = fn.size1_in(0)
    n_road = fn.size1_in(2)  # w_k, or [w_k .. w_{k+H}, valid]
    n_preview = n_road - 2 if n_road > 1 else 0
    emit_c(name, [fn, *extra], out)
    data_h = (
        f"/* remsa-tune: constants of {what} */\n#ifndef REMSA_RT_DATA_H\n#define REMSA_RT_DATA_H\n"
        f"#define REMSA_RT_NX {nx}\n#define REMSA_RT_NCOEFFS {len(coeffs)}\n"
        f"#define REMSA_RT_NPREVIEW {n_preview} /* road samples ahead the step takes */\n"
        f"#define REMSA_RT_NROAD {n_road} /* the road input: w_k, or [w_k .. w_(k+NPREVIEW), preview valid] */\n"
        + _c_indices("MEAS", RT_MEASUREMENTS)
        + _c_indices("Y", RT_OUTPUTS)
        + _c_indices("FLAG", FLAGS)
        + _c_indices("LIMIT", LIMITS)
        + _c_indices("SCEN", SCENARIO)
        + f"#define REMSA_RT_NTHETA {len(theta)}\n"
        + f"#define REMSA_RT_TS_S {float(Ts_s)!r} /* the tick: one call per sample time [s] */\n"
        + f"#define REMSA_RT_PRECHARGE_PA {precharge_Pa!r} /* the lines' static pre-charge [Pa] */\n"
        "extern const double remsa_rt_theta[];\nextern const double remsa_rt_coeffs[];\n"
        "extern const double remsa_rt_limits[];\nextern const double remsa_rt_scenario[];\n#endif\n"
    )
    (out / "remsa_rt_data.h").write_text(data_h)
    (out / "remsa_rt_data.c").write_text(
        '#include "remsa_rt_data.h"\n'
        + _c_array("remsa_rt_theta", theta)
        + _c_array("remsa_rt_coeffs", coeffs)
        + _c_array("remsa_rt_limits", lim)
        + _c_array("remsa_rt_scenario", scenario)
    )
    (out / "remsa_rt_test.c").write_text(TEST_MAIN.replace("@NAME@", name))
    cc = compiler()
    if cc is None:
        raise UserError("codegen needs a C compiler (gcc); none found on PATH")
    lib = out / "libremsa_rt.so"
    exe = out / "remsa_rt_test"
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    step = _step_object(out, name, cc, version)  # the generated step, compiled once per source (it holds no constant)
    for cmd in (
        [cc, *CFLAGS, "-shared", str(step), "remsa_rt_data.c", "-o", lib.name, "-lm"],
        [cc, "-O2", "remsa_rt_test.c", str(step), "remsa_rt_data.c", "-o", exe.name, "-lm"],
    ):
        _compile(out, cmd)
    if fmu:
        from .fmu import package

        head = {**head, "fmu": package(out, name, cc, head.get("tuning_digest") or "", Ts_s, precharge_Pa, scenario, lim, n_preview)}
    files = sorted(p.name for p in out.iterdir() if p.is_file() and p.name != "manifest.json")
    manifest = {
        **head,
        "function": name,
        "design_function": extra[0].name() if extra else None,
        "nx_rt": nx,
        "n_coeffs": len(coeffs),
        "n_preview": n_preview,
        "inputs": [
            "x_rt",
            "meas [theta_l rad, F_p N, p_a Pa, p_b Pa]",
            w_doc,
            "scenario [c_em, road_gain, omega0]",
            "theta",
            "coeffs",
            "limits " + str(list(LIMITS)),
        ],
        "outputs": ["x_rt_next", "i_in", "y " + str(list(RT_OUTPUTS)), "flags " + str(list(FLAGS))],
        "parameters": dict(zip(Params.names(), np.asarray(theta).tolist())),
        "limits": dict(zip(LIMITS, lim.tolist())),
        "casadi_version": ca.__version__,  # type: ignore[attr-defined]  # the stubs casadi ships omit it
        "compiler": version,
        "cflags": CFLAGS,
        "platform": platform.platform(),
        "files": {f: hashlib.sha256((out / f).read_bytes()).hexdigest() for f in files},
    }
    write_text(out / "manifest.json", to_json(manifest) + "\n", force=True)
    return Build(out, lib, exe, manifest)
