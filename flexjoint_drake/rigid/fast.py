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

Compilation. When the machine has a C compiler (``$CC``, ``cc`` or ``gcc``), each
recorded function is also generated as C, compiled once (``-O1``) and loaded
with ``casadi.external``; the library is cached under
``$FLEXJOINT_DRAKE_CACHE`` (default ~/.cache/flexjoint_drake), keyed by the
hash of its source, so later processes load it at once. Measured on chain7:
the 58k-instruction reference bundle runs in 21 us instead of 168 us and
compiles in ~6 s. ``FLEXJOINT_DRAKE_COMPILE=never`` (or :func:`set_compile`)
keeps the virtual machine; a failed compilation warns and falls back to it.

The fused reference law (:meth:`CasadiRegressor.reference_law`) records all of
NLinkReference's output for ``f_bound="linear"`` (nlink/model.py) as one
function: the products Y theta through the Newton-Euler recursion instead of
the n x p regressors, and the linearized bound with the solves by D0. On
chain7 it costs ~15 us compiled (one call), against ~0.5 ms for the regressor
bundle plus numpy and the 256-vertex bound it replaces; its first compilation
takes ~12 s (once per machine: cached).

Selection. ``FLEXJOINT_DRAKE_REGRESSOR`` = ``numpy`` (never), ``casadi``
(always; error if CasADi is missing) or ``auto`` (default: CasADi when it is
importable), read at import. :func:`set_backend` overrides it in-process. numpy stays
the reference path; both give the same numbers to rounding
(tests/test_rigid.py, tests/test_nlink.py).

CasADi is optional (``pip install casadi``, ~280 MB installed, 93 MB wheel).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from pathlib import Path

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


_COMPILE_CHOICES = ("auto", "never")
#: ``auto`` (default): compile the recorded functions to C with the machine's C compiler
#: (``$CC``, else ``cc``/``gcc``) when there is one, cached on disk; ``never``: CasADi's
#: SX virtual machine only. Read at import; :func:`set_compile` overrides it in-process.
_COMPILE_ENV = os.environ.get("FLEXJOINT_DRAKE_COMPILE", "auto")
_compile_override: str | None = None
#: -O1: chain7's 58k-instruction bundle compiles in ~6 s and runs 8x faster than the
#: virtual machine (21 vs 168 us); -O2 compiles much slower for little gain (measured).
_CFLAGS = ("-O1", "-fPIC", "-shared")


def set_compile(choice: str | None) -> None:
    """``auto``, ``never``, or None (back to ``FLEXJOINT_DRAKE_COMPILE``)."""
    global _compile_override
    if choice is not None and choice not in _COMPILE_CHOICES:
        raise ValueError(f"compile must be one of {_COMPILE_CHOICES}, got {choice!r}")
    _compile_override = choice


def _compiler() -> str | None:
    choice = _compile_override or _COMPILE_ENV
    if choice not in _COMPILE_CHOICES:
        raise ValueError(f"FLEXJOINT_DRAKE_COMPILE must be one of {_COMPILE_CHOICES}, got {choice!r}")
    if choice == "never":
        return None
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cache_dir() -> Path:
    """Where compiled functions are kept: ``$FLEXJOINT_DRAKE_CACHE``, else ~/.cache/flexjoint_drake."""
    root = os.environ.get("FLEXJOINT_DRAKE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "flexjoint_drake"


#: name -> seconds spent compiling in this process (0 for a cache hit), for benchmarks/notes.
COMPILE_TIMES: dict = {}


def compiled(function):
    """``function`` as C compiled by the machine's compiler (cached by its source's hash),
    or ``function`` itself when compilation is off or fails (the virtual machine: the same
    numbers, tests/test_nlink_fast.py). A failed compilation warns once and falls back."""
    import casadi as ca
    cc = _compiler()
    if cc is None:
        return function
    name = function.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(function)
    code = gen.dump().encode()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{name}.c"
        src.write_bytes(code)
        key = hashlib.sha256(code + " ".join((cc, *_CFLAGS, ca.__version__)).encode()).hexdigest()[:16]
        lib = cache_dir() / f"{name}-{key}.so"
        start = time.perf_counter()
        if not lib.exists():
            try:
                lib.parent.mkdir(parents=True, exist_ok=True)
                part = lib.with_suffix(f".{os.getpid()}.part")
                subprocess.run([cc, *_CFLAGS, str(src), "-o", str(part)], check=True,
                               capture_output=True, timeout=600)
                os.replace(part, lib)   # atomic: concurrent processes see all or nothing
            except (OSError, subprocess.SubprocessError) as exc:
                warnings.warn(f"flexjoint_drake: compiling {name} with {cc} failed ({exc}); "
                              "using CasADi's virtual machine", RuntimeWarning, stacklevel=2)
                return function
        COMPILE_TIMES[name] = COMPILE_TIMES.get(name, 0.0) + time.perf_counter() - start
    return ca.external(name, str(lib))


class _Compiled:
    """A CasADi Function evaluated through a preallocated buffer (zero-copy in and out).

    ``Function.buffer`` skips the Python <-> DM conversions of ``f(x)`` (~5-20 us a
    call). The buffers are shared, so a lock makes concurrent calls (threads) safe.
    The function is compiled to C first when :func:`compiled` can.
    """

    def __init__(self, function, n_out):
        function = compiled(function)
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
        self._chain, self._idx, self._lumped = chain, idx, reg.lumped_from_theta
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

    # Sizes of the inputs of the fused reference law, in order (see reference_law).
    # In the order of NLinkReference's ports and numeric parameter, so that its calc
    # passes them with one concatenate.
    def _law_sizes(self):
        n, p = self.n, self.p
        return (("meas", 5 * n), ("qd", 5 * n), ("theta_hat", p), ("theta_hat_dot", p),
                ("adaptation", 1), ("lam", n), ("k_D", n), ("gamma_inv", p), ("theta0", p),
                ("K0", n), ("zscale", n), ("dtheta", p), ("dk", 1), ("margin", 1))

    def _reference_law_bundle(self, ca):
        # The NLinkReference output [zd, zd', zd''_0, F] (4n) with the linearized bound F
        # (nlink.model.fast_reference_signals + jerk_deviation_linear), recorded as one
        # function: products Y theta through the Newton-Euler recursion (never the n x p
        # regressors but for the three the bound needs), the solves with D0 symbolic.
        n, p = self.n, self.p
        sizes = self._law_sizes()
        s = ca.SX.sym("s", sum(k for _, k in sizes))
        parts, at = {}, 0
        for name, k in sizes:
            arr = np.empty(k, dtype=object)
            for i in range(k):
                arr[i] = s[at + i]
            parts[name], at = arr, at + k
        meas, qd = parts["meas"].reshape(5, n), parts["qd"].reshape(5, n)
        lam, k_D = parts["lam"], parts["k_D"]
        gi = np.array([g * parts["adaptation"][0] for g in parts["gamma_inv"]], dtype=object)  # 0: dead zone
        th, thd, th0 = parts["theta_hat"], parts["theta_hat_dot"], parts["theta0"]
        K0, zscale, dth = parts["K0"], parts["zscale"], parts["dtheta"]
        dk, margin = parts["dk"][0], parts["margin"][0]
        chain, idx, lumped = self._chain, self._idx, self._lumped
        q, qdot, qddot = meas[0], meas[1], meas[2]
        e1, e1d, e1dd = q - qd[0], qdot - qd[1], qddot - qd[2]
        v, a, ad = qd[1] - lam * e1, qd[2] - lam * e1d, qd[3] - lam * e1dd
        r, rd = e1d + lam * e1, e1dd + lam * e1d
        add0 = qd[4] + lam * qd[3]
        Kzdot = K0 * (meas[4] - meas[1])
        zero = np.zeros(n)
        eye = np.eye(n)
        t2, t1 = JetOps(2), JetOps(1)

        def jet(ops, *stacks):     # _Terms on derivative stacks (Taylor coefficients inside)
            return _Terms(chain, *(to_taylor(np.stack(x)) for x in stacks), ops)

        def plain(w, vv, aa):
            return _Terms(chain, q, w, vv, aa, PLAIN)

        step1 = jet(t2, (q, qdot, qddot), (qdot, qddot, zero), (v, a, ad), (a, ad, add0))
        Yth = from_taylor(step1.times(lumped(th)))              # Y th, Y' th, Y''(j=0) th
        step1_1 = jet(t1, (q, qdot), (qdot, qddot), (v, a), (a, ad))
        Ythd = from_taylor(step1_1.times(lumped(thd)))          # Y thd, Y' thd
        YTr = from_taylor(step1_1.transpose_times(to_taylor(np.stack([r, rd])))[..., idx])
        thdd = -gi * YTr[1]                                     # -Gamma^-1 (Y'^T r + Y^T r')
        step1_0 = plain(qdot, v, a)
        Ythdd = step1_0.times(lumped(thdd))
        G_th = plain(zero, zero, zero).times(lumped(th))
        G_0 = plain(zero, zero, zero).times(lumped(th0))
        Dh = np.stack([plain(zero, zero, eye[k]).times(lumped(th)) - G_th for k in range(n)], 1)
        D0 = np.stack([plain(zero, zero, eye[k]).times(lumped(th0)) - G_0 for k in range(n)], 1)
        Cq = np.stack([plain(eye[i], v, zero).times(lumped(th)) - G_th for i in range(n)], 1)
        bias = jet(t1, (q, qdot), (qdot, qddot), (qdot, qddot), (qddot, zero))
        b0 = from_taylor(bias.times(lumped(th0)))[1]
        D0m = ca.SX(n, n)
        for i in range(n):
            for k in range(n):
                D0m[i, k] = D0[i, k]
        x12 = ca.solve(D0m, ca.horzcat(_column(ca, Kzdot), _column(ca, b0)))
        x1 = np.array([x12[i, 0] for i in range(n)], dtype=object)
        x2 = np.array([x12[i, 1] for i in range(n)], dtype=object)
        j0 = x1 - x2                                            # D0^-1 (K0 z' - b0)
        PsiY = Cq - Dh * lam[None, :]
        rdd = (j0 - qd[3]) + lam * e1dd
        zd = Yth[0] - k_D * r
        zd_dot = Yth[1] + Ythd[0] - k_D * rd
        zd_ddot0 = Yth[2] + PsiY @ j0 + 2.0 * Ythd[1] + Ythdd - k_D * rdd
        Psi = zscale[:, None] * (PsiY - np.diag(k_D))
        # The linearized bound (nlink.model.jerk_deviation_linear): the T x products as
        # regressors of the accelerations x, Yb as the bias point's jet.
        Yg = plain(zero, zero, zero).regressor()[..., idx]
        TX1 = plain(zero, zero, x1).regressor()[..., idx] - Yg
        TX2 = plain(zero, zero, x2).regressor()[..., idx] - Yg
        Yb = from_taylor(bias.regressor()[..., idx])[1]
        rhs = ca.SX(n, 2 * p)
        for i in range(n):
            for k in range(p):
                rhs[i, k] = -TX1[i, k]
                rhs[i, p + k] = Yb[i, k] - TX2[i, k]
        L = ca.solve(D0m, rhs)
        dev = []
        for i in range(n):
            t = dk * ca.fabs(x1[i])
            for k in range(p):
                t = t + (ca.fabs(L[i, k]) + ca.fabs(L[i, p + k])) * dth[k]
            dev.append(margin * t)
        F = [sum((ca.fabs(Psi[i, k]) * dev[k] for k in range(n)), ca.SX(0)) for i in range(n)]
        out = _cse(ca, ca.vertcat(_column(ca, zscale * zd), _column(ca, zscale * zd_dot),
                                  _column(ca, zscale * zd_ddot0), ca.vertcat(*F)))
        return _Compiled(ca.Function("reference_law", [s], [out]), 4 * n)

    def reference_law(self, x):
        """[zd, zd', zd''_0, F] (4n) of NLinkReference with the linearized bound, one call.

        ``x`` concatenates, in this order: meas (5n), qd (5n), theta_hat, theta_hat_dot
        (p each), adaptation (1: 1 adapting, 0 in the dead zone), lam, k_D (n), gamma_inv,
        theta0 (p), K0, zscale (n), dtheta (p), dk, margin (see ``_law_sizes``).
        """
        return self._get("reference_law")(x)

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
