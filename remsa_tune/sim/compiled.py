"""Compile CasADi step functions to native code with the system C compiler, cached on disk.

The C comes from CasADi's code generation of the one symbolic step function; a small generic
driver (``loop_driver.c.in``) loops over it in C, so a whole simulation is one call from Python
with preallocated numpy buffers (no per-step Python or numpy overhead). The cache key is the
hash of the generated source and the compiler command, so a changed model never reuses a stale
library. Without a C compiler the CasADi virtual machine runs the same function (slower, same
numbers).
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import UserError

_log = logging.getLogger(__name__)

CFLAGS = ("-O2", "-fPIC", "-shared")


@cache
def _private_cache(unusable: str) -> Path:
    """A cache for this process alone (removed at exit), when ``unusable``, the configured one, cannot be written."""
    _log.warning(
        "the compiled-code cache %s cannot be written: compiling into a temporary folder for this process "
        "(set REMSA_TUNE_CACHE to a writable folder to keep compiled code between runs)",
        unusable,
    )
    d = Path(tempfile.mkdtemp(prefix="remsa-tune-cache-"))
    atexit.register(shutil.rmtree, d, True)
    return d


def cache_dir() -> Path:
    """The compiled-code cache: $REMSA_TUNE_CACHE, else ~/.cache/remsa-tune; a private temporary folder
    (and one warning) where that cannot be created or written, such as a read-only home."""
    d = Path(os.environ.get("REMSA_TUNE_CACHE", Path.home() / ".cache" / "remsa-tune"))
    try:
        d.mkdir(parents=True, exist_ok=True)
        usable = os.access(d, os.W_OK | os.X_OK)
    except OSError:
        usable = False
    return d if usable else _private_cache(str(d))


def compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def emit_c(name: str, functions, directory: Path) -> Path:
    """CasADi code generation of ``functions`` into directory/name.c with its header name.h."""
    directory.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(name + ".c", {"with_header": True})
    for fn in functions:
        cg.add(fn)
    cg.generate(str(directory) + os.sep)
    return directory / (name + ".c")


def generate_sources(fn: ca.Function, directory: Path) -> list[Path]:
    """Write fn's C source and header (CasADi code generation) plus the loop driver."""
    name = fn.name()
    emit_c(name, [fn], directory)
    driver = resources.files("remsa_tune.sim").joinpath("loop_driver.c.in").read_text()
    (directory / f"{name}_loop.c").write_text(driver.replace("@NAME@", name))
    return [directory / f"{name}.c", directory / f"{name}.h", directory / f"{name}_loop.c"]


@dataclass
class CompiledLoop:
    """A compiled step function and its C loop. ``run`` is one native call for a whole run."""

    fn: ca.Function
    lib_path: Path | None

    def __post_init__(self):
        self.nx = self.fn.size1_out(0)
        self.ny = self.fn.size1_out(1)
        self.nu = self.fn.size1_in(1)
        self._loop = None
        if self.lib_path is not None:
            lib = ctypes.CDLL(str(self.lib_path))
            f = getattr(lib, self.fn.name() + "_loop")
            dp = ctypes.POINTER(ctypes.c_double)
            f.argtypes = [dp, dp, ctypes.c_int, ctypes.c_int, ctypes.POINTER(dp), ctypes.c_int, dp, dp]
            f.restype = ctypes.c_int
            self._lib, self._loop = lib, f

    @property
    def native(self) -> bool:
        return self._loop is not None

    def run(self, x0, u_seq, *consts) -> tuple[np.ndarray, np.ndarray, int]:
        """Run len(u_seq) steps. Returns (x_final, Y[n_steps, ny], completed_steps).

        Y is a view of signal-major storage: each output's column Y[:, i] is contiguous."""
        u = np.ascontiguousarray(np.asarray(u_seq, dtype=float).reshape(-1, self.nu))
        n = u.shape[0]
        x0 = np.ascontiguousarray(np.asarray(x0, dtype=float).ravel())
        cs = [np.ascontiguousarray(np.asarray(c, dtype=float).ravel()) for c in consts]
        Yt = np.full((self.ny, n), np.nan)  # signal-major: what the C loop writes
        Y = Yt.T
        xf = np.empty(self.nx)
        if self._loop is not None:
            dp = ctypes.POINTER(ctypes.c_double)
            ptr = lambda a: a.ctypes.data_as(dp)  # noqa: E731
            carr = (dp * len(cs))(*[ptr(c) for c in cs])
            done = self._loop(ptr(x0), ptr(u), self.nu, n, carr, len(cs), ptr(xf), ptr(Yt))
            return xf, Y, int(done)
        F = self.fn.mapaccum(n)
        X, Yc = F(x0, u.T, *cs)
        X, Yc = np.array(X), np.array(Yc)
        finite = np.all(np.isfinite(X), axis=0)
        done = int(np.argmin(finite)) if not finite.all() else n
        Y[:done] = Yc.T[:done]
        xf = X[:, done - 1] if done else x0
        return xf, Y, done


_SAID: list[bool] = []


def _no_compiler_said() -> None:
    """Say once per process, on the package's log (one line on the console), that simulations run slowly."""
    if not _SAID:
        _SAID.append(True)
        _log.warning("no C compiler (gcc) on PATH: simulating on CasADi's virtual machine (slower); install gcc")


def compile_loop(fn: ca.Function) -> CompiledLoop:
    """Compile fn (signature (x, u_k, consts...) -> (x_next, y)) and its loop; cached on disk."""
    cc = compiler()
    if cc is None:
        _no_compiler_said()
        return CompiledLoop(fn, None)
    with tempfile.TemporaryDirectory() as tmp:
        srcs = generate_sources(fn, Path(tmp))
        blob = b"".join(p.read_bytes() for p in srcs)
        cmd = [cc, *CFLAGS]
        key = hashlib.sha256(blob + " ".join(cmd).encode()).hexdigest()[:16]
        lib = cache_dir() / f"{fn.name()}_{key}.so"
        if not lib.exists():
            out = Path(tmp) / lib.name
            res = subprocess.run([*cmd, "-I", tmp, str(srcs[0]), str(srcs[2]), "-o", str(out), "-lm"], capture_output=True, text=True)
            if res.returncode != 0:
                why = res.stderr.strip()[:300]
                _log.warning("C compilation of %s failed (%s); simulating on CasADi's virtual machine (slower)", fn.name(), why)
                return CompiledLoop(fn, None)
            tmp_lib = cache_dir() / (lib.name + f".{os.getpid()}.tmp")
            shutil.copyfile(out, tmp_lib)
            os.replace(tmp_lib, lib)  # atomic: concurrent builders never load a half-written library
    return CompiledLoop(fn, lib)


_LOOPS: dict[str, CompiledLoop] = {}


def compiled_loop(fn: ca.Function) -> CompiledLoop:
    """Process-wide cache of :func:`compile_loop` by function name."""
    if fn.name() not in _LOOPS:
        _LOOPS[fn.name()] = compile_loop(fn)
    return _LOOPS[fn.name()]


class NativeFunction:
    """Direct ctypes call of one CasADi-generated function, with preallocated buffers.

    ``inputs[i]`` and ``outputs[j]`` are ctypes double arrays sized like the function's inputs and
    outputs: write inputs in place, ``call()``, read outputs. No numpy and no allocation per call,
    about a microsecond of overhead from Python.
    """

    def __init__(self, library: str | Path, name: str, sizes_in, sizes_out):
        self.library_path = str(library)
        self._lib = ctypes.CDLL(str(library))
        self._fn = getattr(self._lib, name)
        ci = ctypes.c_longlong
        sz = [ci() for _ in range(4)]
        getattr(self._lib, name + "_work")(*[ctypes.byref(s) for s in sz])
        D = ctypes.c_double
        P = ctypes.POINTER(D)
        self.inputs = [(D * max(1, n))() for n in sizes_in]
        self.outputs = [(D * max(1, n))() for n in sizes_out]
        self._arg = (P * max(len(sizes_in), sz[0].value))(*[ctypes.cast(a, P) for a in self.inputs])
        self._res = (P * max(len(sizes_out), sz[1].value))(*[ctypes.cast(a, P) for a in self.outputs])
        self._iw = (ci * max(1, sz[2].value))()
        self._w = (D * max(1, sz[3].value))()
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._args = (self._arg, self._res, self._iw, self._w, 0)

    @staticmethod
    def of(fn: ca.Function) -> NativeFunction:
        """Compile (cached) and bind a CasADi function."""
        loop = compiled_loop(fn)
        if loop.lib_path is None:
            raise UserError("the digital twin needs a C compiler (gcc); none found on PATH")
        return NativeFunction(
            loop.lib_path,
            fn.name(),
            [fn.size1_in(i) * fn.size2_in(i) for i in range(fn.n_in())],
            [fn.size1_out(i) * fn.size2_out(i) for i in range(fn.n_out())],
        )

    def call(self) -> None:
        if self._fn(*self._args):
            raise RuntimeError("native function returned an error")
