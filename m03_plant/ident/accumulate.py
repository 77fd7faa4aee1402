"""Sequential accumulation of a CasADi step function over a long log, compiled to C.

``Accumulator(step, n_steps)`` evaluates ``x_{k+1} = step(x_k, a_k, b_k, p)`` for k = 0 … n−1 and
returns the columns x_1 … x_n: the internal (effect) states of the equation-error fit integrated
along the data, with or without their forward sensitivities.

Why not CasADi's own ``Function.mapaccum``: it unrolls the recursion into an MX graph with one call
node per step. On the 60 s, 1 kHz joint-bench log (12,000 steps of a 3,400-instruction SX step
with sensitivities) that costs 0.4 s to build and 0.34 s per evaluation in the virtual machine
(0.12 s with the step JIT-compiled: the per-node overhead of the MX graph dominates), and
generating C for the unrolled graph is impractical. Here CasADi generates C for the *step* only
(``CodeGenerator``) and a ten-line driver loops over the steps; gcc builds a shared library loaded
by ``ctypes``. Identical generated code (the same step of another candidate model: the step's
inputs are only the parameters it depends on) is compiled once per process. Short accumulations,
or a machine without a working C compiler, use ``mapaccum`` in CasADi's virtual machine: the same
numbers to rounding (a test compares both).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile

import casadi as ca
import numpy as np

MIN_WORK = 40000   # steps × state size above which the accumulation is compiled (~0.4 s of gcc -O1: -O2 takes twice as long to compile and runs no faster)

_DRIVER = r"""
/* the driver: x_{k+1} = step(x_k, a_k, b_k, p), columns of a, b and out contiguous */
#include <stdlib.h>
CASADI_SYMBOL_EXPORT int m03_accumulate(casadi_int n, casadi_int nx, casadi_int na,
                                        const casadi_real* x0, const casadi_real* a,
                                        const casadi_real* b, const casadi_real* p, casadi_real* out) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, k;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  int flag = 0;
  m03_ident_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  arg = (const casadi_real**) calloc(sz_arg > 4 ? sz_arg : 4, sizeof(casadi_real*));
  res = (casadi_real**) calloc(sz_res > 1 ? sz_res : 1, sizeof(casadi_real*));
  iw = (casadi_int*) calloc(sz_iw > 0 ? sz_iw : 1, sizeof(casadi_int));
  w = (casadi_real*) calloc(sz_w > 0 ? sz_w : 1, sizeof(casadi_real));
  if (!arg || !res || !iw || !w) flag = 2;
  for (k = 0; k < n && !flag; ++k) {
    arg[0] = k ? out + (k - 1) * nx : x0;
    arg[1] = a + k * na;
    arg[2] = b + k * na;
    arg[3] = p;
    res[0] = out + k * nx;
    flag = m03_ident_step(arg, res, iw, w, 0);
  }
  free(arg); free(res); free(iw); free(w);
  return flag;
}
"""

_LIBS: dict[str, ctypes.CDLL | None] = {}   # sha1 of the C source -> loaded library (None: failed)
_BUILD_DIR: list[str] = []


def _build_dir() -> str:
    if not _BUILD_DIR:
        _BUILD_DIR.append(tempfile.mkdtemp(prefix="m03_ident_accumulate_"))
        import atexit

        atexit.register(shutil.rmtree, _BUILD_DIR[0], True)
    return _BUILD_DIR[0]


def _library(step: ca.Function) -> ctypes.CDLL | None:
    """The step's C code plus the driver, compiled once per distinct source; None without gcc."""
    cg = ca.CodeGenerator("m03_step", {"with_header": False, "casadi_int": "long long int",
                                       "casadi_real": "double"})
    cg.add(step)
    src = cg.dump() + _DRIVER
    key = hashlib.sha1(src.encode()).hexdigest()
    if key not in _LIBS:
        cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
        lib = None
        if cc:
            d = _build_dir()
            c_file, so_file = os.path.join(d, f"{key}.c"), os.path.join(d, f"{key}.so")
            with open(c_file, "w") as fh:
                fh.write(src)
            try:
                subprocess.run([cc, "-O1", "-fPIC", "-shared", "-Wl,-Bsymbolic", "-o", so_file, c_file, "-lm"],
                               check=True, capture_output=True, timeout=120)
                lib = ctypes.CDLL(so_file)
                f = lib.m03_accumulate
                f.restype = ctypes.c_int
                dp = ctypes.POINTER(ctypes.c_double)
                f.argtypes = [ctypes.c_longlong] * 3 + [dp] * 5
            except (OSError, subprocess.SubprocessError):
                lib = None   # no working compiler: the virtual machine is correct, only slower
        _LIBS[key] = lib
    return _LIBS[key]


class Accumulator:
    """``acc(x0, p)`` -> (nx, n) array: the states after each of the ``n`` steps along the data.

    ``step(x, a, b, p) -> x_next`` is an SX function with dense inputs and output; ``A`` and ``B``
    are (na, n) arrays (step k gets their columns k), fixed for the accumulator's life (converted
    once: a conversion per call cost as much as the evaluation); ``p`` is constant over the steps.
    ``compile`` None: compiled when steps × states ≥ ``MIN_WORK``."""

    def __init__(self, step: ca.Function, A: np.ndarray, B: np.ndarray, compile: bool | None = None):
        self.na, self.n = A.shape
        if B.shape != A.shape or step.size1_in(1) != self.na:
            raise ValueError(f"accumulation data of shape {A.shape}, {B.shape} for a step taking "
                             f"{step.size1_in(1)} data values")
        self.nx = step.size1_out(0)
        args = step.sx_in()
        self.step = ca.Function("m03_ident_step", args, [ca.densify(step.call(args)[0])])
        if compile is None:
            compile = self.n * self.nx >= MIN_WORK
        self._lib = _library(self.step) if compile else None
        if self._lib is None:
            self._vm = self.step.mapaccum("acc", self.n)
            self._A, self._B = ca.DM(A), ca.DM(B)
        else:
            self._A = np.asfortranarray(A, dtype=float)
            self._B = np.asfortranarray(B, dtype=float)

    @property
    def compiled(self) -> bool:
        return self._lib is not None

    def __call__(self, x0, p) -> np.ndarray:
        x0 = np.ascontiguousarray(np.asarray(x0, float).ravel())
        p = np.ascontiguousarray(np.asarray(p, float).ravel())
        if self._lib is None:
            return np.asarray(self._vm(x0, self._A, self._B, p)).reshape(self.nx, self.n)
        out = np.empty((self.nx, self.n), order="F")
        dp = ctypes.POINTER(ctypes.c_double)
        flag = self._lib.m03_accumulate(self.n, self.nx, self.na, x0.ctypes.data_as(dp),
                                        self._A.ctypes.data_as(dp), self._B.ctypes.data_as(dp),
                                        p.ctypes.data_as(dp), out.ctypes.data_as(dp))
        if flag:
            raise RuntimeError(f"compiled state accumulation failed (flag {flag})")
        return np.ascontiguousarray(out)
