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

Selection. ``FLEXJOINT_DRAKE_REGRESSOR`` = ``numpy`` (never), ``casadi``
(always; error if CasADi is missing) or ``auto`` (default: CasADi when it is
importable), read at import. :func:`set_backend` overrides it in-process. numpy stays
the reference path; both give the same numbers to rounding
(tests/test_rigid.py, tests/test_nlink.py).

CasADi is optional (``pip install casadi``, ~280 MB installed, 93 MB wheel).
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from .chain import _Terms
from .jet import PLAIN, JetOps, from_taylor, to_taylor

_BACKENDS = ("auto", "numpy", "casadi")
_override: str | None = None
#: Read once, at import (the check runs several times per evaluation).
_ENV = os.environ.get("FLEXJOINT_DRAKE_REGRESSOR", "auto")


def set_backend(name: str | None) -> None:
    """``numpy``, ``casadi``, ``auto``, or None (back to ``FLEXJOINT_DRAKE_REGRESSOR``)."""
    global _override
    if name is not None and name not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {name!r}")
    _override = name


def backend() -> str:
    """The back end in force: :func:`set_backend`'s, else ``FLEXJOINT_DRAKE_REGRESSOR``'s."""
    name = _override or _ENV
    if name not in _BACKENDS:
        raise ValueError(f"FLEXJOINT_DRAKE_REGRESSOR must be one of {_BACKENDS}, got {name!r}")
    return name


_AVAILABLE: bool | None = None


def casadi_available() -> bool:
    global _AVAILABLE
    if _AVAILABLE is None:
        try:
            import casadi  # noqa: F401
            _AVAILABLE = True
        except ImportError:
            _AVAILABLE = False
    return _AVAILABLE


def use_casadi(reg) -> bool:
    """Whether ``reg``'s per-sample products go through CasADi now."""
    name = backend()
    if name == "numpy":
        return False
    if name == "casadi":
        if not casadi_available():
            raise ImportError("FLEXJOINT_DRAKE_REGRESSOR=casadi but casadi is not installed "
                              "(pip install casadi)")
        return True
    return casadi_available()


def _symbols(ca, name, shape):
    sym = ca.SX.sym(name, int(np.prod(shape)))
    arr = np.empty(int(np.prod(shape)), dtype=object)
    for i in range(arr.size):
        arr[i] = sym[i]
    return sym, arr.reshape(shape)


def _column(ca, arr):
    return ca.vertcat(*[ca.SX(x) if not isinstance(x, ca.SX) else x for x in np.ravel(arr)])


class _Compiled:
    """A CasADi Function evaluated through a preallocated buffer (zero-copy in and out).

    ``Function.buffer`` skips the Python <-> DM conversions of ``f(x)`` (~5-20 us a
    call). The buffers are shared, so a lock makes concurrent calls (threads) safe.
    """

    def __init__(self, function, n_out):
        self.function = function
        self._in = np.zeros(function.size1_in(0))
        self._out = np.zeros(n_out)
        self._buf, self._trigger = function.buffer()
        self._buf.set_arg(0, memoryview(self._in))
        self._buf.set_res(0, memoryview(self._out))
        self._lock = threading.Lock()

    def __call__(self, x):
        with self._lock:
            self._in[:] = x
            self._trigger()
            return self._out.copy()


class CasadiRegressor:
    """The per-sample products of a :class:`~.regressor.Regressor`, recorded as SX functions.

    Built lazily by :func:`for_regressor`; ``record_time`` [s] is the recording time.
    """

    def __init__(self, reg):
        import casadi as ca
        start = time.perf_counter()
        self.n, self.p = n, p = reg.n, reg.n_theta
        chain, idx = reg.chain, reg.independent
        # One plain point and one order-2 jet, recorded once; the bundles call them.
        xs, x = _symbols(ca, "x", (4, n))
        Y = _Terms(chain, *x, PLAIN).regressor()[..., idx]
        self._Y = ca.Function("Y", [xs], [_column(ca, Y)])
        js, jx = _symbols(ca, "j", (4, 3, n))
        Yj = from_taylor(_Terms(chain, *(to_taylor(s) for s in jx), JetOps(2)).regressor()[..., idx])
        self._J = ca.Function("Yjet", [js], [_column(ca, Yj)])
        ths, th = _symbols(ca, "th", (p,))
        pi = reg.lumped_from_theta(th)
        tau = _Terms(chain, *x, PLAIN).times(pi)
        self._tau = ca.Function("Ytheta", [ca.vertcat(xs, ths)], [_column(ca, tau)])
        rs, r = _symbols(ca, "r", (n,))
        yt = _Terms(chain, *x, PLAIN).transpose_times(r)[..., idx]
        self._yt = ca.Function("YTr", [ca.vertcat(xs, rs)], [_column(ca, yt)])
        self._ca = ca
        self._compiled = {}
        self.record_time = time.perf_counter() - start

    def _get(self, name):
        c = self._compiled.get(name)
        if c is None:
            c = getattr(self, f"_{name}_bundle")(self._ca)
            self._compiled[name] = c
        return c

    @property
    def reference(self):
        return self._get("reference")

    @property
    def plant(self):
        return self._get("plant")

    def _transpose_bundle(self, ca):
        return _Compiled(self._yt, self.p)

    def _plain_bundle(self, ca):
        return _Compiled(self._Y, self.n * self.p)

    def _jet2_bundle(self, ca):
        return _Compiled(self._J, 3 * self.n * self.p)

    def _mass_bias_bundle(self, ca):
        # Inputs [q, q']; outputs Y at (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0).
        n = self.n
        s = ca.SX.sym("s", 2 * n)
        q, qd = s[:n], s[n:]
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        pts = ([(zero, zero, zero)] + [(zero, zero, eye[:, k]) for k in range(n)]
               + [(qd, qd, zero)])
        out = _cse(ca, ca.vertcat(*[self._Y(ca.vertcat(q, w, vv, aa)) for w, vv, aa in pts]))
        return _Compiled(ca.Function("mass_bias", [s], [out]), out.shape[0])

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
        f = ca.Function("reference", [s], [out])
        return _Compiled(f, out.shape[0])

    def _plant_bundle(self, ca):
        # Inputs [q, q', theta]; outputs Y theta at (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0).
        n, p = self.n, self.p
        s = ca.SX.sym("s", 2 * n + p)
        q, qd, th = s[:n], s[n:2 * n], s[2 * n:]
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        pts = ([(zero, zero, zero)] + [(zero, zero, eye[:, k]) for k in range(n)]
               + [(qd, qd, zero)])
        out = _cse(ca, ca.vertcat(*[self._tau(ca.vertcat(q, w, vv, aa, th)) for w, vv, aa in pts]))
        return _Compiled(ca.Function("plant", [s], [out]), out.shape[0])

    def _craig_bundle(self, ca):
        # Inputs [q, q', q'', a_c, a_c', a_c''(j = 0)]; outputs, n p each, in the order
        # jet of G (3 rows), jets of Y(q, 0, 0, e_k) (k = 1..n, 3 rows each), jet of the
        # Y1m point (3), jet of the Yc point (3), Y(q, e_k, q', 0) and Y(q, q', e_k, 0)
        # (k = 1..n) (see nlink.case3.craig_regressors).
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
        return _Compiled(ca.Function("craig", [s], [out]), out.shape[0])

    def craig_regressors(self, q, qdot, qddot, ac, acd, acdd0):
        """The dict of :func:`flexjoint_drake.nlink.case3.craig_regressors`."""
        n, p = self.n, self.p
        out = self._get("craig")(np.concatenate([q, qdot, qddot, ac, acd, acdd0]))
        k = 3 * (n + 3) * n * p
        jets = out[:k].reshape(n + 3, 3, n, p)
        plain = out[k:].reshape(2 * n, n, p)
        G = jets[0]
        Tj = jets[1:n + 1] - G
        return dict(T=np.swapaxes(Tj[:, 0], 0, 1), Td=np.swapaxes(Tj[:, 1], 0, 1),
                    Y1m=jets[n + 1, 0], Y1m_d0=jets[n + 1, 1], Yb=jets[n + 1, 1],
                    Yc=jets[n + 2, 0], Yc_d=jets[n + 2, 1], Yc_dd0=jets[n + 2, 2],
                    Yqv=plain[:n] - G[0], Yvq=plain[n:] - G[0])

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


def _cse(ca, expr):
    # Common subexpressions of the inlined calls (the kinematics of q, shared by all
    # points) are merged when CasADi has cse (>= 3.6); the values are unchanged.
    return ca.cse(expr) if hasattr(ca, "cse") else expr


def for_regressor(reg) -> CasadiRegressor | None:
    """The recorded CasADi functions of ``reg`` (built on first use), or None (numpy path)."""
    if not use_casadi(reg):
        return None
    fast = reg.__dict__.get("_casadi")
    if fast is None:
        fast = CasadiRegressor(reg)
        reg.__dict__["_casadi"] = fast
    return fast
