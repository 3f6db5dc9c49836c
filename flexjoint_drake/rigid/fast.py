"""Optional CasADi back end: the regressor at one sample through CasADi's SX virtual machine.

Why. One sample of the n-link closed loop needs Y, its Taylor jets and
products at a handful of points. In numpy that is ~100 array operations per
regressor call on arrays of a few dozen numbers, i.e. 0.15-0.5 ms of call
overhead whatever the arithmetic (see :mod:`.regressor`). The same numpy code
(:mod:`.chain`, :mod:`.jet`) also runs on object arrays of CasADi ``SX``
scalars: run once on symbols, it records the expression graph, and CasADi's
SX virtual machine then evaluates it in C++ (no code generation, no C
compiler). Products with the constant geometry's zeros and ones are folded
while recording, so the graph is much smaller than numpy's work.

Measured (2 shared cores, casadi 3.8.2; ``python benchmarks/nlink.py`` and
tests/test_rigid.py): the reference bundle of
:func:`flexjoint_drake.nlink.model.reference_regressors` is ~950 SX
instructions on the planar 2-link arm (~2 us a call through the buffer,
~9 us with the numpy unpacking) and ~58k on chain7 (~0.18 ms; ~0.26 ms
unpacked), against ~0.4 ms and ~1.5 ms in numpy; Y^T r costs ~3 / ~9 us.
Recording takes ~0.6 s (2-link) and ~3.5 s (chain7) on the first
single-sample call, once per regressor (it is dropped when pickling).

Compilation. With the laws ``"compiled"`` (:class:`~flexjoint_drake.backend.Backend`),
each recorded function is also generated as C, compiled once by the back end's compiler
and cached on disk (:mod:`flexjoint_drake.compile_cache`: keyed by the chain's geometry,
the recording code in memory, :func:`_sources`, CasADi's version, the compiler and the
CPU), so later processes load it at once with no recording. Measured on chain7 (at -O1):
the 58k-instruction reference bundle runs in 21 us instead of 168 us and compiles in ~6 s.
``"casadi-vm"`` keeps the virtual machine; a failed compilation warns and falls back to it.

The n-link control laws recorded on these building blocks live in
:mod:`flexjoint_drake.nlink.fused`.

Selection. The route is the :class:`~flexjoint_drake.backend.Backend` a system is built
with, passed to :func:`for_regressor` (and :class:`LawCache`): ``laws="numpy"`` gives
None (the numpy path), ``"casadi-vm"`` / ``"compiled"`` this module's functions, recorded
once per regressor and route. numpy stays the reference path; all give the same numbers
to rounding (tests/test_rigid.py, tests/test_nlink.py). The default
(:meth:`Backend.default`) is the fastest route available, within the environment
variables it reads.

CasADi is optional (``pip install casadi``, ~280 MB installed, 93 MB wheel).
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from ..backend import Backend, resolve
from ..compile_cache import _Compiled, compiled, library, load, source_hash
from .chain import _Terms
from .jet import PLAIN, JetOps, from_taylor, to_taylor


def _symbols(ca, name, shape):
    sym = ca.SX.sym(name, int(np.prod(shape)))
    arr = np.empty(int(np.prod(shape)), dtype=object)
    for i in range(arr.size):
        arr[i] = sym[i]
    return sym, arr.reshape(shape)


def _column(ca, arr):
    return ca.vertcat(*[ca.SX(x) if not isinstance(x, ca.SX) else x for x in np.ravel(arr)])


def _sources() -> str:
    # The recording code of this module (the SX helpers, the blocks and bundles) and the
    # math it runs (chain.py, jet.py): a change to any changes every cache key.
    key = _sources.__dict__.get("key")
    if key is None:
        from . import chain, jet
        methods = [f for name, f in vars(CasadiRegressor).items()
                   if name.startswith("_record_") or name.endswith("_bundle")]
        key = _sources.key = source_hash(
            [_symbols, _column, _cse, _matrix, _elements, unpack_craig, _weightless, *methods],
            [chain, jet])
    return key



class LawCache:
    """A system's compiled law for the regressor ``reg`` on ``backend``, made on first use.

    ``get()`` returns ``make(for_regressor(reg, backend))`` (a :class:`_Compiled`), or None
    for the numpy route (``backend.laws == "numpy"``, or ``make`` returns None). The route
    is the backend's, fixed at construction: a calc then pays one attribute test.
    """

    def __init__(self, reg, make, backend: Backend):
        self._reg, self._make, self._backend = reg, make, backend
        self._made = not backend.casadi      # the numpy route: nothing to make
        self._law = None

    def get(self):
        if not self._made:
            self._law = self._make(for_regressor(self._reg, self._backend))
            self._made = True
        return self._law


def _matrix(ca, arr):
    """An object array (r, c) of SX entries as an SX matrix."""
    out = ca.SX(*arr.shape)
    for i in range(arr.shape[0]):
        for k in range(arr.shape[1]):
            out[i, k] = arr[i, k]
    return out


def _elements(sx) -> np.ndarray:
    """The entries of an SX column as an object array (for numpy-style formulas)."""
    return np.array([sx[i] for i in range(sx.numel())], dtype=object)


def _fingerprint(reg) -> str:
    """What the recorded functions depend on: the chain's geometry and the base-parameter
    columns (not its inertial parameters, which enter as symbols)."""
    c = reg.chain
    h = hashlib.sha256()
    for x in (c.parent_R, c.parent_p, c.axes, c.body_joint, c.body_R, c.body_p, c.gravity,
              reg.independent):
        h.update(np.ascontiguousarray(x).tobytes())
        h.update(str(np.shape(x)).encode())
    return h.hexdigest()


class CasadiRegressor:
    """The per-sample products of a :class:`~.regressor.Regressor`, recorded as SX functions.

    Built lazily by :func:`for_regressor`. Each bundle is recorded on first use, unless
    its compiled library is in the cache (its key: the chain's geometry, the recording
    code, CasADi's version and the compiler; see :func:`~flexjoint_drake.compile_cache.library`), which then loads at
    once. ``record_time`` [s]: the recording done in this process.
    """

    def __init__(self, reg, compiler: str | None = None):
        import casadi as ca
        self.compiler = compiler            # None: CasADi's virtual machine, nothing compiled
        self._ca = ca
        self.n, self.p = reg.n, reg.n_theta
        self._chain, self._idx, self._lumped = reg.chain, reg.independent, reg.lumped_from_theta
        self._key = _fingerprint(reg) + _sources()
        self._blocks = {}
        self._compiled = {}
        self.record_time = 0.0

    # ---- the SX building blocks, recorded once on first use; the bundles call them ----
    def _block(self, name):
        f = self._blocks.get(name)
        if f is None:
            f = getattr(self, f"_record_{name}")(self._ca)
            self._blocks[name] = f
        return f

    def _record_Y(self, ca, chain=None):      # [q, q', v, a] -> Y (n p)
        xs, x = _symbols(ca, "x", (4, self.n))
        Y = _Terms(self._chain if chain is None else chain, *x, PLAIN).regressor()[..., self._idx]
        return ca.Function("Y", [xs], [_column(ca, Y)])

    def _record_J(self, ca):         # order-2 derivative stacks (4, 3, n) -> Y, Y', Y'' (3 n p)
        js, jx = _symbols(ca, "j", (4, 3, self.n))
        t = _Terms(self._chain, *(to_taylor(s) for s in jx), JetOps(2))
        return ca.Function("Yjet", [js], [_column(ca, from_taylor(t.regressor()[..., self._idx]))])

    def _record_tau(self, ca, chain=None):    # [q, q', v, a, theta] -> Y theta (n)
        xs, x = _symbols(ca, "x", (4, self.n))
        ths, th = _symbols(ca, "th", (self.p,))
        tau = _Terms(self._chain if chain is None else chain, *x, PLAIN).times(self._lumped(th))
        return ca.Function("Ytheta", [ca.vertcat(xs, ths)], [_column(ca, tau)])

    # The *_free blocks: the chain without gravity, so Y(q, w, v, a) - Y(q, 0, 0, 0) (D a +
    # C(q, w) v) in one evaluation, e.g. the mass columns Y(q, 0, 0, e_k) - Y(q, 0, 0, 0)
    # with no G to compute and subtract (nlink/fused.py's Case 3 laws).
    def _record_Y_free(self, ca):    # [q, q', v, a] -> Y without gravity (n p)
        return self._record_Y(ca, _weightless(self._chain))

    def _record_tau_free(self, ca):  # [q, q', v, a, theta] -> Y theta without gravity (n)
        return self._record_tau(ca, _weightless(self._chain))

    def _record_tauJ_free(self, ca):  # [stacks (4, 3, n), theta] -> the jet of Y theta without gravity
        return self._record_tauJ(ca, _weightless(self._chain))

    def _record_tauJ(self, ca, chain=None):   # [stacks (4, 3, n), theta] -> (Y theta)^(0..2) (3 n)
        js, jx = _symbols(ca, "j", (4, 3, self.n))
        ths, th = _symbols(ca, "th", (self.p,))
        t = _Terms(self._chain if chain is None else chain, *(to_taylor(s) for s in jx), JetOps(2))
        return ca.Function("Ythetajet", [ca.vertcat(js, ths)],
                           [_column(ca, from_taylor(t.times(self._lumped(th))))])

    def _record_tauJt(self, ca):     # [stacks (4, 3, n), theta stack (3, p)] -> (Y theta)^(0..2) (3 n)
        js, jx = _symbols(ca, "j", (4, 3, self.n))
        ths, th = _symbols(ca, "th", (3, self.p))
        t = _Terms(self._chain, *(to_taylor(s) for s in jx), JetOps(2))
        return ca.Function("Ythetajetjet", [ca.vertcat(js, ths)],
                           [_column(ca, from_taylor(t.times_jet(self._lumped(to_taylor(th)))))])

    def _record_yt(self, ca):        # [q, q', v, a, r] -> Y^T r (p)
        xs, x = _symbols(ca, "x", (4, self.n))
        rs, r = _symbols(ca, "r", (self.n,))
        yt = _Terms(self._chain, *x, PLAIN).transpose_times(r)[..., self._idx]
        return ca.Function("YTr", [ca.vertcat(xs, rs)], [_column(ca, yt)])

    def _record_ytJ(self, ca):       # [stacks (4, 2, n), r, r'] -> Y^T r, (Y^T r)' (2 p)
        js, jx = _symbols(ca, "j", (4, 2, self.n))
        rs, r = _symbols(ca, "r", (2, self.n))
        t = _Terms(self._chain, *(to_taylor(s) for s in jx), JetOps(1))
        yt = from_taylor(t.transpose_times(to_taylor(r))[..., self._idx])
        return ca.Function("YTrjet", [ca.vertcat(js, rs)], [_column(ca, yt)])

    @property
    def _Y(self):
        return self._block("Y")

    @property
    def _J(self):
        return self._block("J")

    @property
    def _tau(self):
        return self._block("tau")

    @property
    def _yt(self):
        return self._block("yt")

    def block(self, name):
        """A recorded SX building block for other modules' functions (:meth:`function`):
        ``Y``, ``J``, ``tau``, ``tauJ``, ``tauJt`` (theta a jet too), ``yt``, ``ytJ`` (see the
        ``_record_*`` methods), and ``Y_free``, ``tau_free``, ``tauJ_free``: ``Y``, ``tau``,
        ``tauJ`` with gravity 0 (Y(q, w, v, a) - Y(q, 0, 0, 0) in one evaluation)."""
        return self._block(name)

    def function(self, name: str, build, source: str = "") -> "_Compiled":
        """The function ``name`` recorded by ``build(self, casadi)`` (a ``casadi.Function``),
        compiled and cached as the bundles here are; ``source``: a hash of the code that
        records it (part of the cache key, with this regressor's)."""
        return self._get(name, build, source)

    def _get(self, name, build=None, source=""):
        c = self._compiled.get(name)
        if c is None:
            ca = self._ca
            lib = None if self.compiler is None else library(name, self._key + source, self.compiler)
            function = load(ca, name, lib) if lib is not None and lib.exists() else None
            if function is None:
                start = time.perf_counter()
                if build is not None:
                    function = build(self, ca)
                else:
                    function = getattr(self, f"_{name}_bundle")(ca)
                if function.name() != name:         # the library's symbol is the bundle's name
                    xs = function.sx_in()
                    function = ca.Function(name, xs, function.call(xs))
                self.record_time += time.perf_counter() - start
                if lib is not None:
                    function = compiled(function, lib, self.compiler)
            c = _Compiled(function, lib)
            self._compiled[name] = c
        return c

    @property
    def reference(self):
        return self._get("reference")

    @property
    def plant(self):
        return self._get("plant")

    def _transpose_bundle(self, ca):
        return self._yt

    def _plain_bundle(self, ca):
        return self._Y

    def _jet2_bundle(self, ca):
        return self._J

    def _mass_bias_bundle(self, ca):
        # Inputs [q, q']; outputs Y at (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0).
        n = self.n
        s = ca.SX.sym("s", 2 * n)
        q, qd = s[:n], s[n:]
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        pts = ([(zero, zero, zero)] + [(zero, zero, eye[:, k]) for k in range(n)]
               + [(qd, qd, zero)])
        out = _cse(ca, ca.vertcat(*[self._Y(ca.vertcat(q, w, vv, aa)) for w, vv, aa in pts]))
        return ca.Function("mass_bias", [s], [out])

    def _reference_bundle(self, ca):
        # Inputs [q, q', q'', v, a, a', a''(j = 0)]; outputs, n p each, in the order
        # Yg, Y(q, 0, 0, e_k) (k = 1..n), Y(q, e_i, v, 0) (i = 1..n), jet of the Yb
        # point (3 rows), jet of the Step 1 point (3 rows) (see model.reference_regressors).
        n = self.n
        s = ca.SX.sym("s", 7 * n)
        q, qd, qdd, v, a, ad, add0 = (s[i * n:(i + 1) * n] for i in range(7))
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        outs = [self._Y(ca.vertcat(q, zero, zero, zero))]
        outs += [self._Y(ca.vertcat(q, zero, zero, eye[:, k])) for k in range(n)]
        outs += [self._Y(ca.vertcat(q, eye[:, i], v, zero)) for i in range(n)]
        qj = ca.vertcat(q, qd, qdd)
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, qd, qdd, zero, qdd, zero, zero)))
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, v, a, ad, a, ad, add0)))
        out = _cse(ca, ca.vertcat(*outs))
        return ca.Function("reference", [s], [out])

    def _plant_bundle(self, ca):
        # Inputs [q, q', theta]; outputs Y theta at (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0).
        n, p = self.n, self.p
        s = ca.SX.sym("s", 2 * n + p)
        q, qd, th = s[:n], s[n:2 * n], s[2 * n:]
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        pts = ([(zero, zero, zero)] + [(zero, zero, eye[:, k]) for k in range(n)]
               + [(qd, qd, zero)])
        out = _cse(ca, ca.vertcat(*[self._tau(ca.vertcat(q, w, vv, aa, th)) for w, vv, aa in pts]))
        return ca.Function("plant", [s], [out])

    def _craig_bundle(self, ca):
        # Inputs [q, q', q'', a_c, a_c', a_c''(j = 0)]; outputs, n p each, in the order
        # jet of G (3 rows), jets of Y(q, 0, 0, e_k) (k = 1..n, 3 rows each), jet of the
        # Y1m point (3), jet of the Yc point (3), Y(q, e_k, q', 0) and Y(q, q', e_k, 0)
        # (k = 1..n) (see nlink.craig.craig_regressors).
        n = self.n
        s = ca.SX.sym("s", 6 * n)
        q, qd, qdd, ac, acd, acdd0 = (s[i * n:(i + 1) * n] for i in range(6))
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        qj = ca.vertcat(q, qd, qdd)
        still = ca.vertcat(zero, zero, zero, zero, zero, zero)
        outs = [self._J(ca.vertcat(qj, still, zero, zero, zero))]
        outs += [self._J(ca.vertcat(qj, still, eye[:, k], zero, zero)) for k in range(n)]
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, qd, qdd, zero, qdd, zero, zero)))
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, qd, qdd, zero, ac, acd, acdd0)))
        outs += [self._Y(ca.vertcat(q, eye[:, k], qd, zero)) for k in range(n)]
        outs += [self._Y(ca.vertcat(q, qd, eye[:, k], zero)) for k in range(n)]
        out = _cse(ca, ca.vertcat(*outs))
        return ca.Function("craig", [s], [out])

    def craig_regressors(self, q, qdot, qddot, ac, acd, acdd0):
        """The dict of :func:`flexjoint_drake.nlink.craig.craig_regressors`."""
        out = self._get("craig")(np.concatenate([q, qdot, qddot, ac, acd, acdd0]))
        return unpack_craig(out, self.n, self.p)

    # ---- the products (numpy in, numpy out) ---------------------------------------------
    def reference_regressors(self, q, qdot, qddot, v, a, adot, addot0):
        n, p = self.n, self.p
        out = self.reference(np.concatenate([q, qdot, qddot, v, a, adot, addot0]))
        plain = out[:(2 * n + 1) * n * p].reshape(2 * n + 1, n, p)
        jets = out[(2 * n + 1) * n * p:].reshape(2, 3, n, p)
        Yg = plain[0]
        T = np.swapaxes(plain[1:n + 1] - Yg, 0, 1)
        Yq = plain[n + 1:] - Yg
        return T, Yg, jets[0, 1], jets[1, 0], jets[1, 1], jets[1, 2], Yq

    def mass_and_bias(self, q, qdot, theta):
        n = self.n
        tau = self.plant(np.concatenate([q, qdot, theta])).reshape(n + 2, n)
        return (tau[1:n + 1] - tau[0]).T, tau[n + 1]

    def transpose_times(self, q, qdot, v, a, r):
        return self._get("transpose")(np.concatenate([q, qdot, v, a, r]))

    def regressor(self, q, qdot, v, a):
        return self._get("plain")(np.concatenate([q, qdot, v, a])).reshape(self.n, self.p)

    def jet2(self, q, qdot, v, a):
        """Y, Y', Y'' (3, n, p) from derivative stacks (3, n)."""
        x = np.concatenate([np.ravel(q), np.ravel(qdot), np.ravel(v), np.ravel(a)])
        return self._get("jet2")(x).reshape(3, self.n, self.p)

    def mass_and_bias_regressors(self, q, qdot):
        n, p = self.n, self.p
        Y = self._get("mass_bias")(np.concatenate([q, qdot])).reshape(n + 2, n, p)
        return np.swapaxes(Y[1:n + 1] - Y[0], 0, 1), Y[0], Y[n + 1]


def unpack_craig(out, n, p):
    """The dict of nlink.craig.craig_regressors from the Case 3 bundle's output vector
    (floats, or an object array of SX entries)."""
    k = 3 * (n + 3) * n * p
    jets = out[:k].reshape(n + 3, 3, n, p)
    plain = out[k:].reshape(2 * n, n, p)
    G = jets[0]
    Tj = jets[1:n + 1] - G
    return dict(T=np.swapaxes(Tj[:, 0], 0, 1), Td=np.swapaxes(Tj[:, 1], 0, 1),
                Y1m=jets[n + 1, 0], Y1m_d0=jets[n + 1, 1], Yb=jets[n + 1, 1],
                Yc=jets[n + 2, 0], Yc_d=jets[n + 2, 1], Yc_dd0=jets[n + 2, 2],
                Yqv=plain[:n] - G[0], Yvq=plain[n:] - G[0])


def _weightless(chain):
    """``chain`` with gravity 0 (the *_free blocks of :class:`CasadiRegressor`)."""
    import dataclasses
    return dataclasses.replace(chain, gravity=np.zeros(3))


def _cse(ca, expr):
    # Common subexpressions of the inlined calls (the kinematics of q, shared by all
    # points) are merged when CasADi has cse (>= 3.6); the values are unchanged.
    return ca.cse(expr) if hasattr(ca, "cse") else expr


def for_regressor(reg, backend: Backend | None = None) -> CasadiRegressor | None:
    """The recorded CasADi functions of ``reg`` on ``backend`` (None: :meth:`Backend.default`),
    or None for its numpy route. Built on first use and kept on ``reg``, one per route
    (compiled by one compiler, or the virtual machine): memoization, not a switch."""
    backend = resolve(backend)
    if not backend.casadi:
        return None
    routes = reg.__dict__.setdefault("_casadi", {})
    fast = routes.get(backend.compiler)
    if fast is None:
        fast = routes[backend.compiler] = CasadiRegressor(reg, backend.compiler)
    return fast
