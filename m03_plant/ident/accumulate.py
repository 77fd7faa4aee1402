"""Sequential accumulation of a CasADi sub-step function over a long log, compiled to C.

``Accumulator(sub, A, B, C)`` evaluates, for every step k = 0 … n−1, the ``m`` sub-steps
``x ← sub(x, a_k, b_k, c_s, p)`` (s = 0 … m−1; ``c_s`` the columns of a constant table, e.g. the
sub-step's fractions of the step) and returns the state after each step: the internal (effect)
states of the equation-error fit integrated along the data by RK4 sub-steps, with or without
their forward sensitivities.

Why not CasADi's own ``Function.mapaccum`` alone: it unrolls the recursion into an MX graph with
one call node per step. On the 60 s, 1 kHz joint-bench log (12,000 steps of a 3,400-instruction SX
step with sensitivities) that costs 0.4 s to build and 0.34 s per evaluation in the virtual
machine (0.12 s with the step JIT-compiled: the per-node overhead of the MX graph dominates), and
generating C for the unrolled graph is impractical. Here CasADi generates C for the *sub-step*
only (``CodeGenerator``) and a short driver loops over steps and sub-steps; gcc builds a shared
library loaded by ``ctypes`` (12,000 steps: 45 ms). The sub-step takes its step length and
fractions from the table, and only the parameters it depends on, so the same sub-step of
another candidate model or of another stretch of the log is the same source, compiled once per
process (~0.1 s). Short accumulations, or a machine without a working C compiler, use
``mapaccum`` over the sub-steps composed symbolically into one SX step, in CasADi's virtual
machine: the same numbers to rounding (a test compares both).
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

MIN_WORK = 40000   # steps × sub-steps × states from which the accumulation is compiled (gcc -O1: ~0.1 s; -O2 compiles twice as long and runs no faster)

_DRIVER = r"""
/* the driver: m sub-steps x <- sub(x, a_k, b_k, c_s, p) per step k; the columns of a, b, c and
   out are contiguous; the state after each step goes to out's column k */
#include <stdlib.h>
CASADI_SYMBOL_EXPORT int m03_accumulate(casadi_int n, casadi_int m, casadi_int nx, casadi_int na,
                                        casadi_int nc, const casadi_real* x0, const casadi_real* a,
                                        const casadi_real* b, const casadi_real* c,
                                        const casadi_real* p, casadi_real* out) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, k, s;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real *w, *tmp, *xout;
  const casadi_real* xin;
  int flag = 0;
  m03_ident_sub_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  arg = (const casadi_real**) calloc(sz_arg > 5 ? sz_arg : 5, sizeof(casadi_real*));
  res = (casadi_real**) calloc(sz_res > 1 ? sz_res : 1, sizeof(casadi_real*));
  iw = (casadi_int*) calloc(sz_iw > 0 ? sz_iw : 1, sizeof(casadi_int));
  w = (casadi_real*) calloc(sz_w > 0 ? sz_w : 1, sizeof(casadi_real));
  tmp = (casadi_real*) calloc(2 * nx > 0 ? 2 * nx : 1, sizeof(casadi_real));
  if (!arg || !res || !iw || !w || !tmp) flag = 2;
  for (k = 0; k < n && !flag; ++k) {
    xin = k ? out + (k - 1) * nx : x0;
    for (s = 0; s < m && !flag; ++s) {
      /* ping-pong buffers: a sub-step never writes the state it reads */
      xout = s == m - 1 ? out + k * nx : tmp + (s % 2) * nx;
      arg[0] = xin;
      arg[1] = a + k * na;
      arg[2] = b + k * na;
      arg[3] = c + s * nc;
      arg[4] = p;
      res[0] = xout;
      flag = m03_ident_sub(arg, res, iw, w, 0);
      xin = xout;
    }
  }
  free(arg); free(res); free(iw); free(w); free(tmp);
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


def _library(sub: ca.Function) -> ctypes.CDLL | None:
    """The sub-step's C code plus the driver, compiled once per distinct source; None without gcc."""
    cg = ca.CodeGenerator("m03_step", {"with_header": False, "casadi_int": "long long int",
                                       "casadi_real": "double"})
    cg.add(sub)
    src = cg.dump() + _DRIVER
    compiler = os.environ.get("CC") or "gcc"
    key = hashlib.sha1((compiler + "\n" + src).encode()).hexdigest()
    if key not in _LIBS:
        cc = shutil.which(compiler)
        lib = None
        if cc:
            try:
                d = _build_dir()
                c_file, so_file = os.path.join(d, f"{key}.c"), os.path.join(d, f"{key}.so")
                with open(c_file, "w") as fh:
                    fh.write(src)
                subprocess.run([cc, "-O1", "-fPIC", "-shared", "-Wl,-Bsymbolic", "-o", so_file, c_file, "-lm"],
                               check=True, capture_output=True, timeout=120)
                lib = ctypes.CDLL(so_file)
                f = lib.m03_accumulate
                f.restype = ctypes.c_int
                dp = ctypes.POINTER(ctypes.c_double)
                f.argtypes = [ctypes.c_longlong] * 5 + [dp] * 6
            except (OSError, subprocess.SubprocessError):
                lib = None   # no working compiler (or no writable temp folder): the virtual machine
                             # is correct, only slower
        _LIBS[key] = lib
    return _LIBS[key]


class Accumulator:
    """``acc(x0, p)`` -> (nx, n) array: the states after each of the ``n`` steps along the data.

    ``sub(x, a, b, c, p) -> x_next`` is an SX function with dense inputs and output; ``A`` and
    ``B`` are (na, n) arrays (step k gets their columns k), ``C`` a (nc, m) table (sub-step s
    gets its column s), all fixed for the accumulator's life (converted once: a conversion per
    call cost as much as the evaluation); ``p`` is constant over the steps. ``compile`` None:
    compiled when steps × sub-steps × states ≥ ``MIN_WORK``."""

    def __init__(self, sub: ca.Function, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                 compile: bool | None = None):
        self.na, self.n = A.shape
        C = np.asarray(C, float).reshape(sub.size1_in(3), -1)
        self.nc, self.m = C.shape
        if B.shape != A.shape or sub.size1_in(1) != self.na or sub.size1_in(2) != self.na:
            raise ValueError(f"accumulation data of shape {A.shape}, {B.shape} for a sub-step taking "
                             f"{sub.size1_in(1)} data values")
        self.nx = sub.size1_out(0)
        args = sub.sx_in()
        self.sub = ca.Function("m03_ident_sub", args, [ca.densify(sub.call(args)[0])])
        if compile is None:
            compile = self.n * self.m * self.nx >= MIN_WORK
        self._lib = _library(self.sub) if compile else None
        if self._lib is None:
            # the sub-steps composed into one SX step (constants folded), accumulated by mapaccum
            x, a, b, _, p = args
            xs = x
            for s in range(self.m):
                xs = self.sub(xs, a, b, ca.DM(C[:, s]), p)
            self._vm = ca.Function("step", [x, a, b, p], [xs]).mapaccum("acc", self.n)
            self._A, self._B = ca.DM(A), ca.DM(B)
        else:
            self._A = np.asfortranarray(A, dtype=float)
            self._B = np.asfortranarray(B, dtype=float)
            self._C = np.asfortranarray(C, dtype=float)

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
        flag = self._lib.m03_accumulate(self.n, self.m, self.nx, self.na, self.nc, x0.ctypes.data_as(dp),
                                        self._A.ctypes.data_as(dp), self._B.ctypes.data_as(dp),
                                        self._C.ctypes.data_as(dp), p.ctypes.data_as(dp),
                                        out.ctypes.data_as(dp))
        if flag:
            raise RuntimeError(f"compiled state accumulation failed (flag {flag})")
        return np.ascontiguousarray(out)
