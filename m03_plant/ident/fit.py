"""Equation-error fitting of a PlantModel to prepared log data — generic over plants.

Formulation (why: it needs nothing but the model's own ``ode`` and ``output_fn``, works for every
plant of the framework and for users' own models, is linear-time in the log length, and has no
simulation drift, which matters for chaotic rigs such as the double pendulum):

* **States from data.** Every state of the plant is obtained, in this order of preference, as
  (a) a mapped column naming the state; (b) a mapped output whose ``output_fn`` row is
  ``y = c(p)·x_i + d(p)`` (an encoder reading a state through a gear ratio or offset), so
  ``x_i = (y − d)/c``; (c) the derivative of a known state through a *kinematic* ode row
  ``ẋ_j = c(p)·x_i`` (a velocity from its position); (d) otherwise the state is *internal*
  (an effect state: hysteresis, a delay's lag, ...) and is integrated along the data by RK4 from
  the measured signals, starting from ``initial_state(p)``.
* **Residuals.** For each known state with a non-kinematic ode row (the acceleration rows):
  ``r = ode_j(x, u, p) − ẋ_j`` with ``ẋ_j`` the Savitzky–Golay derivative of the data (unit: the
  state's unit per second, e.g. rad/s²). When the plant has torque inputs (unit N·m) that enter
  those rows through a square, structurally invertible ``B = ∂ode/∂u`` (not only through states,
  as a motor's filtered t_ff does), the residual is mapped to input units,
  ``r_τ = −B⁻¹ r`` (the torque the model would have needed minus the torque applied): the classic
  inverse-dynamics residual in N·m. For every measured output not used to reconstruct a state
  (e.g. a motor's reported torque): ``r = output_fn_k(x, u, p) − y_k``.
* **Fit.** ``scipy.optimize.least_squares`` (trust-region reflective, parameter bounds from the
  model) on the residuals divided by their robust scale (1.4826·MAD of the starting residuals, kept
  fixed for all candidates so that costs compare), with the ``soft_l1`` loss: spikes that escape
  despiking cost linearly, not quadratically. Jacobians are exact (CasADi AD). Declared priors
  (``prior.py``, the map's ``[fit.prior]``) add one quadratic residual per free parameter that has
  one (MAP); the held-out cost (``cost``) never contains them.
* Residuals are evaluated every ``stride`` samples of the uniform grid (stride ≈ SG window / 5,
  larger for long logs so that at most ``MAX_EVAL`` samples are evaluated): the smoothed signals
  carry nothing above the filter's bandwidth, so a denser evaluation repeats correlated samples
  and only costs time. Internal states are integrated from the log's start on a grid of every
  ``zstride`` samples (``stride``, or its largest divisor not above a fifth of the filter window
  when a long log's stride grew: a coarser grid biases a hysteresis state driven by a stretch
  rate), with RK4 sub-steps of at most 0.5 ms on the smoothed signals interpolated by cubic Hermite
  polynomials (values from their first, first derivatives from their second derivatives).
* Evaluation (why it is fast enough for a 60 s, 1 kHz log): the per-sample residual and its
  Jacobian are SX functions mapped over the evaluated samples and called on bound numpy buffers
  (``Function.buffer``: no conversions per call); the internal-state integration of a long log,
  with its sensitivities, runs as generated C (``accumulate.py``: one RK4 sub-step compiled by
  gcc, looped over the log), CasADi's virtual machine for short logs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from ..framework import PlantModel
from . import units
from .accumulate import Accumulator
from .errors import DataError, MapError
from .preprocess import Prepared
from .prior import prior_rows


@dataclass
class StateSource:
    kind: str          # "column", "output", "kinematic", "internal"
    source: str = ""   # the signal it comes from (column/output name, or the state it derives from)


def _is_const_linear(expr: ca.SX, wrt: ca.SX, others: list[ca.SX]) -> tuple[int, ca.SX] | None:
    """If ``expr`` = c·wrt[i] + d with c, d free of ``wrt`` and of ``others``: (i, c); else None."""
    J = ca.jacobian(expr, wrt)
    if J.nnz() != 1:
        return None
    for o in others:
        if o.numel() and ca.jacobian(expr, o).nnz():
            return None
    i = J.sparsity().get_col()[0]
    c = J[0, i]
    if ca.depends_on(c, wrt):
        return None
    d = ca.substitute(expr, wrt, ca.DM.zeros(wrt.shape)) if True else None
    if ca.depends_on(d, wrt):
        return None
    return i, c


class _BufferedMap:
    """A CasADi Function mapped over the evaluated samples, evaluated on bound numpy buffers
    (``Function.buffer``): no conversion of inputs and outputs per call (the conversions of a
    4000-sample map cost as much as its evaluation). ``f`` takes (data, internal states,
    parameters) per sample; the data are bound once, the parameters repeated for every sample
    (a plain map builds in 0.3 ms; sharing them by ``reduce_in`` wraps it in an MX function,
    2.5 ms). ``__call__(Z, p)`` returns copies of the outputs, each (rows, n·cols) as CasADi's
    map lays them out."""

    def __init__(self, f: ca.Function, n: int, D: np.ndarray):
        args = f.sx_in()
        f = ca.Function(f.name(), args, [ca.densify(o) for o in f.call(args)])
        self.f = f.map(n)
        self.buf, self._eval = self.f.buffer()
        self._D = np.asarray(D, float).ravel(order="F").copy()
        self._Z = np.zeros(self.f.nnz_in(1))
        self._P = np.zeros((n, f.nnz_in(2)))     # row k: the parameters of sample k
        self._out = [np.zeros(self.f.nnz_out(k)) for k in range(self.f.n_out())]
        self.buf.set_arg(0, memoryview(self._D))
        self.buf.set_arg(1, memoryview(self._Z))
        self.buf.set_arg(2, memoryview(self._P.reshape(-1)))
        for k, o in enumerate(self._out):
            self.buf.set_res(k, memoryview(o))

    def __call__(self, Z: np.ndarray, p: np.ndarray) -> list[np.ndarray]:
        self._Z[:] = np.asarray(Z, float).ravel(order="F")
        self._P[:] = np.asarray(p, float).ravel()[None, :]
        self._eval()
        if self.buf.ret():
            raise RuntimeError(f"evaluation of {self.f.name()} failed (code {self.buf.ret()})")
        return [o.reshape(self.f.size_out(k), order="F").copy() for k, o in enumerate(self._out)]


class EquationError:
    """The equation-error residual of one plant on one prepared log.

    ``residuals(p)`` -> (n_signals, n_eval) array in signal units; ``signals`` names its rows and
    ``signal_units`` their units; ``fit(p0, free)`` fits the named parameters.
    """

    def __init__(self, model: PlantModel, prep: Prepared, constants: dict[str, float] | None = None,
                 derive: tuple[str, ...] = (), stride: int | None = None, substeps: int | None = None,
                 edge: int | None = None, exclude_outputs: tuple[str, ...] = (),
                 z_cache: dict | None = None, data_cache: dict | None = None):
        self.model = model
        self.prep = prep
        constants = dict(constants or {})
        self.constants = constants
        xs = ca.SX.sym("x", model.nx)
        us = ca.SX.sym("u", model.nu)
        ps = ca.SX.sym("p", model.np)
        f = model.ode(xs, us, ps)
        y = model.output_fn(xs, us, ps)
        snames = [v.name for v in model.states]
        inames = [v.name for v in model.inputs]
        onames = [v.name for v in model.outputs]
        measured = list(prep.value)
        for d in derive:
            if d not in snames:
                raise MapError(f"[fit] derive names {d!r}, which is not a state of {model.name}; "
                               f"states: {', '.join(snames)}")

        # data symbols: value, d1, d2 of every measured signal
        ns = len(measured)
        dk = ca.SX.sym("d", 3 * ns)
        val = {m: dk[3 * i] for i, m in enumerate(measured)}
        d1 = {m: dk[3 * i + 1] for i, m in enumerate(measured)}
        d2 = {m: dk[3 * i + 2] for i, m in enumerate(measured)}

        # inputs
        u = []
        for n in inames:
            if n in val:
                u.append(val[n])
            elif n in constants:
                u.append(ca.SX(constants[n]))
            else:
                raise MapError(f"input {n!r} of {model.name} is neither mapped to a column nor given "
                               f"in [constants]")
        u = ca.vertcat(*u) if u else ca.SX(0, 1)

        # kinematic rows: xdot_j = c * x_i
        kin = {}
        for j in range(model.nx):
            r = _is_const_linear(f[j], xs, [us])
            if r is not None:
                kin[j] = r

        # states from data
        sval: dict[int, ca.SX] = {}
        sd1: dict[int, ca.SX] = {}
        sd2: dict[int, ca.SX] = {}
        self.sources: dict[str, StateSource] = {}
        used_outputs = set()
        unit_of = {v.name: v.unit for v in (*model.states, *model.inputs, *model.outputs)}
        sunit = {i: model.states[i].unit for i in range(model.nx)}
        for i, n in enumerate(snames):
            if n in val and n not in derive:
                sval[i], sd1[i], sd2[i] = val[n], d1[n], d2[n]
                self.sources[n] = StateSource("column", n)
        for k, on in enumerate(onames):
            if on not in val:
                continue
            r = _is_const_linear(y[k], xs, [us])
            if r is None:
                continue
            i, c = r
            if i in sval or snames[i] in derive:
                continue
            dconst = ca.substitute(y[k], xs, ca.DM.zeros(model.nx))
            sval[i] = (val[on] - dconst) / c
            sd1[i], sd2[i] = d1[on] / c, d2[on] / c
            sunit[i] = sunit[i] or unit_of[on]
            self.sources[snames[i]] = StateSource("output", on)
            used_outputs.add(on)
        changed = True
        while changed:
            changed = False
            for j, (i, c) in kin.items():
                if j in sval and i not in sval:
                    sval[i], sd1[i] = sd1[j] / c, sd2[j] / c
                    sd2[i] = ca.SX.nan()  # third derivative not estimated (not needed: i's row is dynamic)
                    self.sources[snames[i]] = StateSource("kinematic", snames[j])
                    sunit[i] = sunit[i] or (_per_second(sunit[j]) if sunit[j] else "")
                    changed = True
        internal = [i for i in range(model.nx) if i not in sval]
        for i in internal:
            self.sources[snames[i]] = StateSource("internal")
        self.internal = [snames[i] for i in internal]
        nz = len(internal)
        zs = ca.SX.sym("z", nz)
        xfull = []
        for i in range(model.nx):
            xfull.append(sval[i] if i in sval else zs[internal.index(i)])
        xexpr = ca.vertcat(*xfull)
        fx = ca.substitute(f, ca.vertcat(xs, us), ca.vertcat(xexpr, u))
        yx = ca.substitute(y, ca.vertcat(xs, us), ca.vertcat(xexpr, u))

        # residual rows: acceleration rows first (n_dyn of them), then output rows
        dyn = [j for j in range(model.nx) if j in sval and j not in kin]
        rows, names, runits = [], [], []
        acc = ca.vertcat(*[fx[j] - sd1[j] for j in dyn]) if dyn else ca.SX(0, 1)
        self.n_dyn = len(dyn)
        self.dyn_states = [snames[j] for j in dyn]
        torque_inputs = [k for k, v in enumerate(model.inputs)
                         if n_unit(v.unit) == "torque" and v.name in val]
        self._B = None
        # torque inputs that reach the acceleration rows only through states (the motor's t_ff
        # filter of the MIT law): B is structurally singular, -B^-1 would map every residual to 0
        self.torque_map_skipped: list[str] = []
        Bsym = (ca.jacobian(ca.vertcat(*[f[j] for j in dyn]), us[torque_inputs])
                if dyn and len(torque_inputs) == len(dyn) else None)
        if Bsym is not None and ca.sprank(Bsym) < len(dyn):
            self.torque_map_skipped = [inames[k] for k in torque_inputs]
            Bsym = None
        if Bsym is not None:
            # B is evaluated numerically per sample (it may hold the torque clamp's branches)
            B = ca.substitute(Bsym, ca.vertcat(xs, us), ca.vertcat(xexpr, u))
            self._B = ca.Function("B", [dk, zs, ps], [ca.densify(ca.vec(B))])
            names += [inames[k] for k in torque_inputs]
            runits += [model.inputs[k].unit for k in torque_inputs]
        if self._B is not None:
            refs = [val[inames[k]] for k in torque_inputs]
        else:
            refs = [sd1[j] for j in dyn]
        if self._B is None and dyn:
            names += [f"der({snames[j]})" for j in dyn]
            runits += [_per_second(sunit[j]) for j in dyn]
        rows.append(acc)
        null_rows = [-sd1[j] for j in dyn]   # the model that predicts nothing (uncertainty.py)
        self.parameter_free_outputs = []
        for k, on in enumerate(onames):
            if on in val and on not in used_outputs and on not in exclude_outputs:
                rk = yx[k] - val[on]
                if not (ca.depends_on(rk, ps) or ca.depends_on(rk, zs)):
                    # e.g. a measured rate whose state was derived from the position: a consistency
                    # check of the data that no parameter can change
                    self.parameter_free_outputs.append(on)
                rows.append(rk)
                null_rows.append(-val[on])
                refs.append(val[on])
                names.append(on)
                runits.append(model.outputs[k].unit)
        if len(names) == 0:
            raise MapError(f"the mapped signals give no residual for {model.name}: map at least the "
                           f"states (or outputs) whose dynamics carry the parameters, and the inputs")
        self.signals = names
        self.signal_units = runits
        self._refs = ca.Function("refs", [dk, ps], [ca.vertcat(*refs)])
        self._null = ca.Function("null_model", [dk, ps], [ca.vertcat(*null_rows)])
        rvec = ca.vertcat(*rows)
        g = ca.Function("g", [dk, zs, ps], [rvec])
        self.nr = rvec.numel()

        # data matrix (``data_cache``: shared by the models fitted to the same prepared log, which
        # must not change while the cache is in use)
        N = prep.t.size
        cache = data_cache if data_cache is not None else {}
        if ("D", tuple(measured)) not in cache:
            D = np.empty((3 * ns, N))
            for i, m in enumerate(measured):
                D[3 * i], D[3 * i + 1], D[3 * i + 2] = prep.value[m], prep.d1[m], prep.d2[m]
            D.flags.writeable = False
            cache[("D", tuple(measured))] = D
        D = self.D = cache[("D", tuple(measured))]
        w = prep.window
        self.edge = w if edge is None else int(edge)   # SG 'interp' edges are less accurate: drop
        self.stride = (max(1, w // 5, int(np.ceil((N - 2 * self.edge) / self.MAX_EVAL)))
                       if stride is None else int(stride))
        idx = np.arange(self.edge, N - self.edge, self.stride)
        if idx.size < 20:
            # the time base in the message: a wrong [time] unit (ms declared as s) shows as a
            # sample interval and filter edges of seconds, which nothing else would name
            raise DataError(f"log too short: {idx.size} residual samples after dropping the filter "
                            f"edges (need 20): {N} samples at dt = {prep.dt:.4g} s, {self.edge} "
                            f"samples = {self.edge * prep.dt:.4g} s dropped at each end; check the "
                            f"map's [time] unit against the log")
        self.eval_idx = idx
        self.t_eval = prep.t[idx]

        # numeric evaluation: per-sample SX functions mapped over the evaluated samples (CasADi's VM
        # on bound buffers), internal states by accumulated RK4 sub-steps with forward
        # sensitivities dz/dp (compiled to C for long logs)
        n_eval = idx.size
        self.Dsel = D[:, idx]
        self._dsel_dm = None
        self._gmap = _BufferedMap(g, n_eval, self.Dsel)
        self._g_parts = (dk, zs, ps, rvec)
        self._gJmaps: dict[tuple, ca.Function] = {}
        self.nz = nz
        # internal states are integrated on a grid of every `zstride` samples from the log's start:
        # the evaluation stride, or for a long log whose stride grew beyond a fifth of the filter
        # window its largest divisor not above that, RK4 sub-steps of at most 0.5 ms, the smoothed
        # signals Hermite in between. The long log's coarse grid biased a hysteresis state driven
        # by the stretch rate: on 60 s at 1 kHz (stride 15) the fitted Dahl f_h was 31 N for 40 N
        # true, 38.6 N on a 5-sample grid. The sub-step count, hence the cost, is the same.
        zmax = max(1, w // 5)
        self.zstride = max(d for d in range(1, self.stride + 1) if self.stride % d == 0 and d <= zmax)
        first = self.edge % self.zstride
        self._zidx = np.arange(first, N, self.zstride)
        self._zpos = (idx - first) // self.zstride
        # the integration data are block means over each zstride (an anti-aliasing boxcar): the
        # smoothed rates still carry some high-frequency noise, which point samples would alias
        zkey = ("Dz", tuple(measured), self.zstride, first)
        if zkey not in cache:
            if self.zstride > 1:
                c = np.cumsum(np.pad(D, ((0, 0), (1, 0))), axis=1)
                lo = np.clip(self._zidx - self.zstride // 2, 0, N)
                hi = np.clip(self._zidx + (self.zstride + 1) // 2, 0, N)
                Dz = (c[:, hi] - c[:, lo]) / (hi - lo)
            else:
                Dz = D[:, self._zidx]
            Dz.flags.writeable = False
            cache[zkey] = Dz
        self.Dz = cache[zkey]
        self.z_cache = z_cache if z_cache is not None else {}
        if nz:
            h = prep.dt * self.zstride
            m_sub = int(substeps) if substeps else max(1, int(np.ceil(h / 5e-4 - 1e-9)))
            fz = ca.Function("fz", [dk, zs, ps], [ca.vertcat(*[fx[i] for i in internal])])
            za = ca.SX.sym("za", nz)
            dka = ca.SX.sym("dka", 3 * ns)
            dkb = ca.SX.sym("dkb", 3 * ns)
            # one RK4 sub-step from the fraction a0 of the step to a2 (midpoint a1), step length h,
            # sub-step length hs: the table of these constants (one column per sub-step) is the
            # accumulator's, so that the sub-step's code is the same for every step length
            cs = ca.SX.sym("c", 5)
            a0, a1, a2, h_, hs_ = (cs[k] for k in range(5))
            interp = _hermite_interp(ns)
            dA, dM, dB = interp(dka, dkb, a0, h_), interp(dka, dkb, a1, h_), interp(dka, dkb, a2, h_)
            k1 = fz(dA, za, ps)
            k2 = fz(dM, za + hs_ / 2 * k1, ps)
            k3 = fz(dM, za + hs_ / 2 * k2, ps)
            k4 = fz(dB, za + hs_ * k3, ps)
            zn = za + hs_ / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            self._zsub_table = np.array([[s_ / m_sub, (s_ + 0.5) / m_sub, (s_ + 1.0) / m_sub, h, h / m_sub]
                                         for s_ in range(m_sub)]).T
            x0 = model.initial_state(ps)
            z0 = ca.vertcat(*[x0[i] for i in internal])
            self._z0 = ca.Function("z0", [ps], [z0, ca.jacobian(z0, ps)])
            # the parameters the internal-state trajectory depends on (structurally); the sub-step
            # functions take only those (pz = p[z_dep]), so that another candidate model with the
            # same internal states has the same sub-step (the same compiled code, see accumulate.py)
            cols = set(ca.jacobian(zn, ps).sparsity().get_col()) | set(ca.jacobian(z0, ps).sparsity().get_col())
            self._z_dep = sorted(cols)
            pz = ca.SX.sym("pz", len(self._z_dep))
            zn = ca.substitute(zn, ps[self._z_dep], pz) if self._z_dep else zn
            self._zsub = ca.Function("zsub", [za, dka, dkb, cs, pz], [zn])
            self._zacc_fn = None      # built (and maybe compiled) on first use: a shared
            self._m_sub = m_sub       # trajectory from the cache may make it unnecessary
            self._zsub_parts = (za, dka, dkb, cs, pz, zn)
            self._zsacc: dict[tuple, Accumulator] = {}
        known_idx = [i for i in range(model.nx) if i in sval]
        self._known_names = [snames[i] for i in known_idx]
        self._xknown = ca.Function("xk", [dk, ps], [ca.vertcat(*[sval[i] for i in known_idx])])
        self.pnames = [p.name for p in model.parameters]
        self.W = None
        if self._B is not None:
            self.set_weights(self.torque_weights(np.array(model.parameter_values(), float)))

    # ------------------------------------------------------------------ torque weighting
    def torque_weights(self, p: np.ndarray) -> np.ndarray | None:
        """Per evaluated sample, W = −B⁻¹ (B = ∂(acceleration rows)/∂(torque inputs)) at ``p``:
        maps acceleration residuals to torque residuals. None when the plant has no such inputs."""
        if self._B is None:
            return None
        nd = self.n_dyn
        B = np.asarray(self._B.map(self.t_eval.size)(self._Dsel_dm, self._zsel(p), self._pm(p, 0)))
        B = B.reshape(nd, nd, -1, order="F")  # (nd*nd, n), each column a column-major B
        B = np.moveaxis(B, 2, 0)
        # pinv: a sample where a torque input is clamped (B singular) gets no torque residual there
        return -np.linalg.pinv(B, rcond=1e-9)

    def set_weights(self, W: np.ndarray | None) -> None:
        """Fix the acceleration-to-torque map (kept from the baseline fit, so that every candidate
        model's residual is the same quantity and costs compare)."""
        self.W = W

    def _apply_w(self, r: np.ndarray) -> np.ndarray:
        if self.W is None:
            return r
        r = r.copy()
        r[: self.n_dyn] = np.einsum("kij,jk->ik", self.W, r[: self.n_dyn])
        return r

    def _apply_w_jac(self, jac: np.ndarray) -> np.ndarray:
        if self.W is None:
            return jac
        n = self.t_eval.size
        j3 = jac.reshape(n, self.nr, -1).copy()
        j3[:, : self.n_dyn] = np.einsum("kij,kjf->kif", self.W, j3[:, : self.n_dyn])
        return j3.reshape(n * self.nr, -1)

    # ------------------------------------------------------------------ evaluation
    MAX_EVAL = 4000       # evaluated samples at most (the stride grows for long logs)
    JIT_MIN_WORK = 40000  # state-steps × sub-steps above which the accumulation is compiled to C

    def _accumulator(self, sub: ca.Function, width: int) -> Accumulator:
        """The RK4 sub-step accumulated over the integration grid: compiled to C for long
        accumulations (``width`` states and sensitivities), CasADi's virtual machine otherwise."""
        Nz = self._zidx.size
        return Accumulator(sub, self.Dz[:, :-1], self.Dz[:, 1:], self._zsub_table,
                           compile=Nz * self._m_sub * width >= self.JIT_MIN_WORK)

    def _gJ(self, free: tuple[int, ...]) -> _BufferedMap:
        """Residuals with their Jacobians to p[free] and to the internal states, per sample."""
        if free not in self._gJmaps:
            dk, zs, ps, rvec = self._g_parts
            f = ca.Function("gJ", [dk, zs, ps], [rvec, ca.jacobian(rvec, ps[list(free)]),
                                                 ca.jacobian(rvec, zs)])
            self._gJmaps[free] = _BufferedMap(f, self.t_eval.size, self.Dsel)
        return self._gJmaps[free]

    def _zs_acc(self, zfree: tuple[int, ...]) -> Accumulator:
        """Accumulation of the internal states with their sensitivities to p[zfree] (indices
        into the full parameter vector, each one of ``_z_dep``)."""
        if zfree not in self._zsacc:
            za, dka, dkb, cs, pz, zn = self._zsub_parts
            loc = [self._z_dep.index(i) for i in zfree]
            nf = len(zfree)
            Ssym = ca.SX.sym("S", self.nz, nf)
            Sn = ca.mtimes(ca.jacobian(zn, za), Ssym) + ca.jacobian(zn, pz[loc])
            f = ca.Function("zssub", [ca.vertcat(za, ca.vec(Ssym)), dka, dkb, cs, pz],
                            [ca.vertcat(zn, ca.vec(Sn))])
            self._zsacc[zfree] = self._accumulator(f, self.nz * (1 + nf))
        return self._zsacc[zfree]

    @property
    def _Dsel_dm(self) -> ca.DM:
        """The evaluated samples' data as a CasADi matrix (for the rarely called maps; converted
        once, on first use)."""
        if self._dsel_dm is None:
            self._dsel_dm = ca.DM(self.Dsel)
        return self._dsel_dm

    def _pz(self, p) -> np.ndarray:
        """The parameters the internal-state steps take: p[z_dep]."""
        return np.asarray(p, float)[self._z_dep]

    @staticmethod
    def _pm(p, n):
        # a single column: CasADi's map broadcasts an input of the unmapped size
        return np.asarray(p, float).reshape(-1, 1)

    def measured_rms(self, p: np.ndarray, mask: np.ndarray) -> dict[str, float]:
        """RMS of the measured quantity each residual row compares with (the torque applied, the
        estimated acceleration, the measured output) on the masked samples: the scale against
        which a residual is small or large."""
        R = np.asarray(self._refs.map(self.t_eval.size)(self._Dsel_dm, self._pm(p, 0)))
        return {s: float(np.sqrt(np.mean(R[i, mask] ** 2))) for i, s in enumerate(self.signals)}

    def null_residuals(self, p: np.ndarray | None = None) -> np.ndarray:
        """The residual of a model that predicts nothing (zero acceleration, zero outputs), with
        the fixed acceleration-to-torque map: (n_signals, n_eval). ``p`` (default: the model's
        nominal values) only enters where a state is read through an output's gain."""
        p = np.array(self.model.parameter_values(), float) if p is None else p
        R = np.asarray(self._null.map(self.t_eval.size)(self._Dsel_dm, self._pm(p, 0)))
        return self._apply_w(R)

    def known_states(self, p: np.ndarray) -> dict[str, np.ndarray]:
        """The states reconstructed from data, by name, on the evaluated samples."""
        X = np.asarray(self._xknown.map(self.t_eval.size)(self._Dsel_dm, self._pm(p, 0)))
        return {n: X[k] for k, n in enumerate(self._known_names)}

    def internal_states(self, p: np.ndarray) -> np.ndarray | None:
        """Internal (effect) states on the integration grid (every ``zstride`` samples from the
        start), (nz, n); None when there are none."""
        if not self.nz:
            return None
        z0, _ = self._z0(p)
        if self._zacc_fn is None:
            self._zacc_fn = self._accumulator(self._zsub, self.nz)
        Z = self._zacc_fn(z0, self._pz(p))
        return np.hstack([np.asarray(z0).reshape(-1, 1), Z])

    def _zkey(self, p) -> tuple:
        # the trajectory depends only on the parameters its equations contain (structurally); the
        # cache may be shared between candidate models (same internal states, same values of the
        # parameters they depend on -> same trajectory)
        return (tuple(self.internal), tuple((self.pnames[i], float(p[i])) for i in self._z_dep))

    def _zstore(self, key: tuple, Z: np.ndarray) -> None:
        if len(self.z_cache) >= 16:
            self.z_cache.pop(next(iter(self.z_cache)))
        self.z_cache[key] = Z

    def _zsel(self, p):
        """Internal states on the evaluated samples, from the cache when this trajectory was
        already integrated (a fit's last Jacobian evaluation, the cost and residuals after it,
        other candidates at the same values)."""
        if not self.nz:
            return np.zeros((0, self.t_eval.size))
        key = self._zkey(p)
        if key not in self.z_cache:
            self._zstore(key, self.internal_states(p)[:, self._zpos])
        return self.z_cache[key]

    def residuals(self, p: np.ndarray) -> np.ndarray:
        """Residual array (n_signals, n_eval) at the full parameter vector ``p``."""
        r, = self._gmap(self._zsel(p), p)
        return self._apply_w(r)

    def residuals_and_jacobian(self, p: np.ndarray, free: list[int] | None = None
                               ) -> tuple[np.ndarray, np.ndarray]:
        """(residuals (nr, n_eval), d vec_F(residuals)/dp[free] (n_eval*nr, n_free)) at ``p``
        (``free`` None: all parameters) — rows in the order of ``residuals(p).ravel(order='F')``:
        sample by sample."""
        n = self.t_eval.size
        npar = self.model.np
        free = list(range(npar)) if free is None else list(free)
        nf = len(free)
        S = None
        if self.nz:
            zfree = [i for i in free if i in self._z_dep]
            if not zfree:
                # the trajectory does not move with these parameters: reuse it
                Z = self._zsel(p)
            else:
                z0, dz0 = self._z0(p)
                dz0 = np.asarray(dz0).reshape(self.nz, npar)[:, zfree]
                zs0 = np.concatenate([np.asarray(z0).ravel(), dz0.ravel(order="F")])
                acc = self._zs_acc(tuple(zfree))(zs0, self._pz(p))
                acc = np.hstack([zs0.reshape(-1, 1), acc])[:, self._zpos]
                Z = acc[: self.nz]
                self._zstore(self._zkey(p), Z)
                Sz = acc[self.nz:].reshape(self.nz, len(zfree), n, order="F")
                S = np.zeros((self.nz, nf, n))
                for c, i in enumerate(zfree):
                    S[:, free.index(i)] = Sz[:, c]
        else:
            Z = np.zeros((0, n))
        r, Jp, Jz = self._gJ(tuple(free))(Z, p)
        J = Jp.reshape(self.nr, n, nf).transpose(1, 0, 2)
        if S is not None:
            Jz = Jz.reshape(self.nr, n, self.nz).transpose(1, 0, 2)
            J = J + np.einsum("kiz,zjk->kij", Jz, S)
        J = J.reshape(n * self.nr, nf)
        return self._apply_w(r), self._apply_w_jac(J)

    def jacobian(self, p: np.ndarray, free: list[int]) -> np.ndarray:
        """d vec(residuals) / d p[free] at p (rows ordered as ``residuals(p).ravel(order='F')``)."""
        return self.residuals_and_jacobian(p, free)[1]

    def fit(self, p0: np.ndarray, free: list[int], scale: np.ndarray, mask: np.ndarray,
            loss: str = "soft_l1", max_nfev: int = 60, prior=None) -> tuple[np.ndarray, dict]:
        """Fit ``p[free]`` from ``p0`` on the samples where ``mask`` (n_eval bool) is True.

        ``scale`` (n_signals): the residuals' robust scale; they are divided by it. ``prior``
        (a :class:`m03_plant.ident.prior.Prior`, optional): Gaussian priors on named free
        parameters, appended as residuals ``√κ·(θ−μ)/σ`` with a quadratic loss (MAP).
        Returns the full parameter vector and a summary (cost: the data's robust cost plus the
        prior's, ``prior_cost``, nfev, status, message)."""
        p0 = np.asarray(p0, float).copy()
        names = [pp.name for pp in self.model.parameters]
        pk, pmu, psd, plg = (prior.arrays(names, list(free)) if prior else
                             (np.zeros(0, int), np.zeros(0), np.zeros(0), np.zeros(0, bool)))
        pw = math.sqrt(prior.weight) if prior else 1.0
        if not free:
            return p0, {"nfev": 0, "status": "nothing free", "cost": self.cost(p0, scale, mask, loss),
                        "prior_cost": 0.0}
        wrow = np.tile(1.0 / scale, self.t_eval.size)
        sel = np.repeat(mask, self.nr)
        lo = np.array([self.model.parameters[i].min if self.model.parameters[i].min is not None else -np.inf
                       for i in free])
        hi = np.array([self.model.parameters[i].max if self.model.parameters[i].max is not None else np.inf
                       for i in free])
        th0 = np.clip(p0[free], lo, hi)
        # least_squares needs a strictly interior start
        span = np.where(np.isfinite(hi - lo), hi - lo, np.maximum(1.0, np.abs(th0)))
        th0 = np.clip(th0, lo + 1e-9 * span, hi - 1e-9 * span)
        cache = {}

        def ev(th):
            key = th.tobytes()
            if key not in cache:
                cache.clear()
                p = p0.copy()
                p[free] = th
                r, jac = self.residuals_and_jacobian(p, free)
                r = r.ravel(order="F") * wrow
                jac = jac * wrow[:, None]
                # a trial step into a region where the model blows up costs a lot, not an overflow
                r = clip_scaled(r)
                jac = np.clip(np.nan_to_num(jac, nan=0.0, posinf=0.0, neginf=0.0), -1e12, 1e12)
                r, jac = r[sel], jac[sel]
                if pk.size:
                    # the prior's rows: sqrt(kappa)*(theta - mu)/sigma, one per parameter with a prior
                    rp, dp = prior_rows(th[pk], pmu, psd, plg)
                    jp = np.zeros((pk.size, len(free)))
                    jp[np.arange(pk.size), pk] = pw * dp
                    r = np.concatenate([r, pw * rp])
                    jac = np.vstack([jac, jp])
                cache[key] = (r, jac)
            return cache[key]

        n_data = int(sel.sum())
        lossf = loss if not pk.size else _mixed_loss(loss, n_data)
        sol = least_squares(lambda th: ev(th)[0], th0, jac=lambda th: ev(th)[1], bounds=(lo, hi),
                            loss=lossf, f_scale=1.0, x_scale="jac", method="trf", max_nfev=max_nfev,
                            xtol=1e-10, ftol=1e-10, gtol=1e-10)
        p = p0.copy()
        p[free] = sol.x
        pc = float(prior.weight * np.sum(prior_rows(sol.x[pk], pmu, psd, plg)[0] ** 2)) if pk.size else 0.0
        return p, {"nfev": int(sol.nfev), "status": int(sol.status), "message": sol.message,
                   "cost": self.cost(p, scale, mask, loss) + pc, "prior_cost": pc}

    def cost(self, p: np.ndarray, scale: np.ndarray, mask: np.ndarray, loss: str = "soft_l1") -> float:
        """Sum of the robust loss of the scaled residuals on the masked samples."""
        r = (self.residuals(p)[:, mask] / scale[:, None]).ravel()
        return float(np.sum(robust_rho(clip_scaled(r) ** 2, loss)))


def _mixed_loss(loss: str, n_data: int):
    """least_squares' loss as a callable: ``loss`` on the first ``n_data`` residuals (the data),
    quadratic on the rest (a Gaussian prior's rows)."""
    rho0, rho1, rho2 = _loss(loss)

    def rho(z):
        out = np.empty((3, z.size))
        zd = z[:n_data]
        out[0, :n_data], out[1, :n_data], out[2, :n_data] = rho0(zd), rho1(zd), rho2(zd)
        out[0, n_data:], out[1, n_data:], out[2, n_data:] = z[n_data:], 1.0, 0.0
        return out
    return rho


_HERMITE: list[ca.Function] = []


def _hermite_interp(ns: int) -> ca.Function:
    """``interp(dka, dkb, a, h)``: the data vector (value, d1, d2 of ``ns`` signals) at the
    fraction ``a`` of a step of length ``h`` between two samples: cubic Hermite for each value
    (from its derivative) and each first derivative (from the second), the second derivative
    linear. A linear interpolation's O(h²) error would swamp small differences of large signals,
    such as a cable's stretch rate. One SX function per ``ns``, inlined into the RK4 sub-step's
    expression by CasADi (built once: building it in Python per sub-step cost most of a
    candidate model's set-up time)."""
    for f in _HERMITE:
        if f.size1_in(0) == 3 * ns:
            return f
    dka, dkb = ca.SX.sym("dka", 3 * ns), ca.SX.sym("dkb", 3 * ns)
    a, h = ca.SX.sym("a"), ca.SX.sym("h")
    h00, h10 = 2 * a ** 3 - 3 * a ** 2 + 1, a ** 3 - 2 * a ** 2 + a
    h01, h11 = -2 * a ** 3 + 3 * a ** 2, a ** 3 - a ** 2
    v0, g0, c0 = dka[0::3], dka[1::3], dka[2::3]
    v1, g1, c1 = dkb[0::3], dkb[1::3], dkb[2::3]
    val = h00 * v0 + h10 * h * g0 + h01 * v1 + h11 * h * g1
    der = h00 * g0 + h10 * h * c0 + h01 * g1 + h11 * h * c1
    acc = (1 - a) * c0 + a * c1
    out = ca.reshape(ca.horzcat(val, der, acc).T, 3 * ns, 1)
    _HERMITE.append(ca.Function("interp", [dka, dkb, a, h], [out]))
    return _HERMITE[-1]


RESIDUAL_CLIP = 1e6   # scaled residuals beyond this many robust standard deviations count as this many


def clip_scaled(r: np.ndarray) -> np.ndarray:
    """Scaled residuals with NaN/±Inf and magnitudes beyond ``RESIDUAL_CLIP`` clipped to it: a
    model evaluated where it blows up (a trial step, a wild start value) costs a lot, and its
    cost neither overflows (the squares of 1e160 did, on the backlash case) nor turns NaN."""
    r = np.nan_to_num(np.asarray(r, float), nan=RESIDUAL_CLIP, posinf=RESIDUAL_CLIP, neginf=-RESIDUAL_CLIP)
    return np.clip(r, -RESIDUAL_CLIP, RESIDUAL_CLIP)


# scipy.optimize.least_squares' loss functions of z = r² (f_scale = 1): rho(z), rho'(z), rho''(z)
_LOSSES = {
    "linear": (lambda z: z, lambda z: 1.0, lambda z: 0.0),
    "soft_l1": (lambda z: 2.0 * (np.sqrt(1.0 + z) - 1.0), lambda z: (1.0 + z) ** -0.5,
                lambda z: -0.5 * (1.0 + z) ** -1.5),
    "huber": (lambda z: np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0),
              lambda z: np.where(z <= 1.0, 1.0, z ** -0.5),
              lambda z: np.where(z <= 1.0, 0.0, -0.5 * z ** -1.5)),
    "cauchy": (lambda z: np.log1p(z), lambda z: 1.0 / (1.0 + z), lambda z: -1.0 / (1.0 + z) ** 2),
}


def _loss(loss: str):
    """(rho, rho', rho'') of a least_squares loss name; ValueError for an unknown one."""
    try:
        return _LOSSES[loss]
    except KeyError:
        raise ValueError(f"unknown loss {loss!r}") from None


def robust_rho(z: np.ndarray, loss: str) -> np.ndarray:
    """scipy.optimize.least_squares' loss functions rho(z), z = r² (f_scale = 1)."""
    return _loss(loss)[0](z)


def n_unit(unit: str) -> str:
    try:
        return units.dimension(unit)
    except MapError:
        return ""


def _per_second(unit: str) -> str:
    if not unit:
        return "1/s"
    if unit.endswith("/s"):
        return unit + "2" if not unit.endswith("/s2") else unit
    return f"{unit}/s"
