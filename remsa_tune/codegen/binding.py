"""ctypes binding of the generated real-time step (``libremsa_rt.so``), preallocated buffers.

Per call it writes the measured values into ctypes arrays, calls the compiled function and
reads the current back: no numpy, no allocation, a few microseconds from Python.
"""

from __future__ import annotations

import ctypes
import json
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..limits import FLAGS, LIMITS
from ..models.hil import RT_OUTPUTS
from ..sim.compiled import NativeFunction
from .abi import RT_MEASUREMENTS, M

MANIFEST_KEYS = ("function", "nx_rt", "n_coeffs", "parameters", "files")


def build_defect(folder: str | Path) -> tuple[dict | None, str | None]:
    """(manifest, None) for a complete, unmodified codegen build; else (None, what is wrong): no
    manifest (an interrupted or foreign folder), or a file missing or not matching its recorded
    SHA-256 (a partial or corrupt build)."""
    import hashlib

    folder = Path(folder)
    try:
        man = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"not a remsa-tune codegen build (manifest.json: {exc})"
    if not isinstance(man, dict) or any(k not in man for k in MANIFEST_KEYS) or not isinstance(man["files"], dict):
        return None, f"manifest.json is not a remsa-tune codegen manifest (needs {', '.join(MANIFEST_KEYS)})"
    for name, digest in man["files"].items():
        try:
            actual = hashlib.sha256((folder / name).read_bytes()).hexdigest()
        except OSError:
            return None, f"partial codegen build: {name} is missing"
        if actual != digest:
            return None, f"corrupt codegen build: {name} does not match its manifest"
    return man, None


def check_build(folder: str | Path) -> dict:
    """The manifest of a complete, unmodified codegen build; else one UserError naming the folder
    and what is wrong (see :func:`build_defect`)."""
    man, problem = build_defect(folder)
    if problem:
        raise UserError(f"{folder}: {problem}; regenerate it with codegen")
    assert man is not None  # build_defect gives a manifest or a problem
    return man


class RtStep:
    """The compiled rt_tick of a build folder, with its constants (theta, coeffs, limits)."""

    manifest: dict  # set by from_build

    def __init__(self, library: str | Path, function: str, nx: int, n_theta: int, n_coeffs: int, n_preview: int = 0):
        #: road samples ahead the step takes (the manifest's n_preview): ``step``'s w is then the
        #: row [w_k .. w_{k+H}, preview valid]
        self.n_preview = n_preview
        n_road = n_preview + 2 if n_preview else 1
        self.nf = NativeFunction(
            library, function, [nx, len(RT_MEASUREMENTS), n_road, 3, n_theta, n_coeffs, len(LIMITS)], [nx, 1, len(RT_OUTPUTS), len(FLAGS)]
        )
        self.x, self.meas, self.w, self.scen, self.theta, self.coeffs, self.limits = self.nf.inputs
        self.xn, self.i_in, self.y, self.flags = self.nf.outputs
        self.nx = nx
        self._nbytes = ctypes.sizeof(ctypes.c_double) * nx
        self._call = self.nf._fn
        self._args = self.nf._args

    @staticmethod
    def from_build(folder: str | Path, theta=None, coeffs=None) -> RtStep:
        folder = Path(folder)
        man = check_build(folder)
        rt = RtStep(
            folder / "libremsa_rt.so", man["function"], man["nx_rt"], len(man["parameters"]), man["n_coeffs"], int(man.get("n_preview", 0))
        )
        lib = rt.nf._lib
        const = lambda name, n: list((ctypes.c_double * n).in_dll(lib, name))  # noqa: E731
        rt.load(
            theta if theta is not None else const("remsa_rt_theta", len(man["parameters"])),
            coeffs if coeffs is not None else const("remsa_rt_coeffs", man["n_coeffs"]),
            const("remsa_rt_limits", len(LIMITS)),
        )
        rt.set_scenario(*const("remsa_rt_scenario", 3))
        rt.manifest = man
        return rt

    def load(self, theta, coeffs, limits) -> None:
        for dst, src in ((self.theta, theta), (self.coeffs, coeffs), (self.limits, limits)):
            if src is not None:
                for i, v in enumerate(src):
                    dst[i] = float(v)

    def set_scenario(self, c_em: float, road_gain: float, omega0: float) -> None:
        self.scen[0], self.scen[1], self.scen[2] = c_em, road_gain, omega0

    def step(self, theta_rad: float, force_N: float, p_a_Pa: float, p_b_Pa: float, w) -> float:
        """One tick; returns the applied current [A]. Outputs stay in self.y, flags in self.flags.
        ``w``: the road sample, or for a preview step the row [w_k .. w_{k+H}, preview valid]."""
        m = self.meas
        m[M.theta_l_rad], m[M.F_p_N], m[M.p_a_Pa], m[M.p_b_Pa] = theta_rad, force_N, p_a_Pa, p_b_Pa
        if self.n_preview:
            self.w[:] = w
        else:
            self.w[0] = w
        if self._call(*self._args):
            raise RuntimeError("the real-time step returned an error")
        ctypes.memmove(self.x, self.xn, self._nbytes)
        return self.i_in[0]

    def state(self) -> np.ndarray:
        return np.array(self.x[:])
