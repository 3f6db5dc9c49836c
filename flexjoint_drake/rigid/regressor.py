"""The base-parameter regressor Y(q, q', v, a) theta = D a + C(q, q') v + G of a chain.

Route (chosen for 6-7 joints, see DRAKE_NOTES "n-link dynamics and
regressors"): the lumped regressor W is evaluated numerically from the
chain's geometry by the Newton-Euler/Jacobian formula of :mod:`.chain`
(exact: the dynamics is linear in the lumped parameters pi). Nothing is typed
per robot and nothing symbolic is expanded, so "deriving" a new arm costs
only the base-parameter reduction below (milliseconds to a few tens of ms).

Base parameters. W has dependent columns (parameters that never act, and
combinations such as Izz1 + m2 l1^2 that act only together). On W stacked at
random points, Gram-Schmidt in the fixed column order (a QR that keeps the
order: body 1 before body 2, and within a body m, m c, I) keeps a column when
its distance from the span of the kept ones exceeds ``tol`` (columns scaled to
unit length), then

    W[:, dependent] = W[:, independent] beta     (solved in that basis, checked exact)
    Y = W[:, independent],   theta = pi[independent] + beta pi[dependent]

so Y theta = W pi for every pi. The order makes inner-link parameters absorb
outer ones (Khalil's grouping, e.g. theta_k = Izz1 + 0.09 m2 + ...).

Derivatives. Y is linear in a and bilinear in (q', v); its derivatives in q
(and time derivatives along a trajectory) come exactly from Taylor jets
(:class:`.jet.JetOps`): :meth:`Regressor.jet` and :meth:`Regressor.dq`.

One sample of a closed loop (``python benchmarks/nlink.py``):
:meth:`Regressor.at_configuration` evaluates a batch of points at one q
with the kinematics done once, and for single float samples ``__call__``,
``jet`` (two time derivatives) and ``transpose_times`` go through the
optional CasADi SX virtual machine of :mod:`.fast` when CasADi is installed
(same numbers to ~1e-15; numpy otherwise).

Cost (``python -m flexjoint_drake.rigid.benchmark``). Vectorised numpy: a
batch of N samples costs little more per call than one sample, so per
sample it is cheap in ensembles, while one sample at a time pays numpy's
call overhead (~100 array operations per Y). The same code also runs on
object arrays (AutoDiffXd, or symbolic scalars such as CasADi SX for code
generation), because it uses only arithmetic, matmul, sin and cos.
"""

from __future__ import annotations

import functools
import time

import numpy as np

from . import fast
from .base import ModelError, joint_array, joint_arrays
from .chain import N_LUMPED, SerialChain, _Terms
from .jet import PLAIN, JetOps, from_taylor, to_taylor

#: Default relative tolerance of the rank decision (unit-scaled columns).
#: Dependent columns leave a residual at rounding level (<= 1e-14 measured);
#: independent ones leave far more (>= 0.5 on chain7, >= 0.86 on the planar
#: arm: the distance of each kept column from the span of the others), so
#: 1e-8 separates them with margin on both sides. Only near-degenerate
#: geometry (offsets of micrometres) would come close to it. Columns shorter
#: than tol times the longest are parameters that never act (measured: exactly
#: 0 or ~1e-17 of the longest; the shortest acting one is ~0.06).
RANK_TOL = 1e-8


@functools.cache
def _jet_ops(order: int) -> JetOps:
    return JetOps(order)


def sample_points(n: int, count: int, seed: int = 0):
    """Random (q, q', v, a) of shape (count, n): q uniform in [-pi, pi], the rest N(0, 1)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (count, n))
    qdot, v, a = rng.standard_normal((3, count, n))
    return q, qdot, v, a


def base_parameters(W: np.ndarray, tol: float = RANK_TOL):
    """Independent columns of a stacked regressor and the grouping matrix beta.

    Parameters
    ----------
    W : array (rows, P)
        The lumped regressor stacked over many random points.
    tol : float
        Relative residual below which a unit-scaled column counts as dependent.

    Returns
    -------
    independent, dependent : int arrays
        Column indices (zero columns are in neither).
    beta : array (len(independent), len(dependent))
        W[:, dependent] = W[:, independent] @ beta.
    """
    norms = np.linalg.norm(W, axis=0)
    active = norms > tol * norms.max()
    Wn = W / np.where(active, norms, 1.0)
    basis = np.zeros((W.shape[0], 0))
    independent, dependent = [], []
    for k in np.flatnonzero(active):
        x = Wn[:, k]
        for _ in range(2):                  # re-orthogonalise: classical GS loses orthogonality
            x = x - basis @ (basis.T @ x)
        r = np.linalg.norm(x)
        if r > tol:
            independent.append(k)
            basis = np.column_stack([basis, x / r])
        else:
            dependent.append(k)
    independent, dependent = np.array(independent, int), np.array(dependent, int)
    # Wn[:, independent] = basis @ Rf (Rf upper triangular), and the dependent
    # columns lie in span(basis): Wn[:, dependent] = basis @ Rf @ beta_n.
    # (No LAPACK least squares: multithreaded OpenBLAS stalls for ~0.1 s when
    # the cores are busy, against ~2 ms for this.)
    Rf = basis.T @ Wn[:, independent]
    beta_n = np.linalg.solve(Rf, basis.T @ Wn[:, dependent])
    beta = beta_n * norms[dependent] / norms[independent][:, None]
    Wi, Wd = W[:, independent], W[:, dependent]
    resid = np.linalg.norm(Wd - Wi @ beta) if len(dependent) else 0.0
    if resid > 1e3 * tol * max(np.linalg.norm(Wd), 1e-300):
        raise RuntimeError(f"base-parameter grouping is not exact (residual {resid:.3g})")
    return independent, dependent, beta


class Regressor:
    """Y(q, q', v, a) (n x p) and theta (p,) of a serial chain, with Y theta = D a + C v + G.

    Parameters
    ----------
    chain : SerialChain
        Geometry and default lumped parameters.
    samples : int, optional
        Random points for the base-parameter reduction (default: enough for
        four rows per lumped parameter).
    seed : int
        Seed of those points (the reduction is deterministic).
    tol : float
        Rank tolerance, see :data:`RANK_TOL`.
    zero : sequence of str
        Lumped parameters (``chain.parameter_names``, e.g. ``"link1.mcz"``) known to be 0
        for every arm this regressor serves (true, nominal and the box): their columns are
        left out of the reduction, as parameters that never act, so theta has fewer
        entries. Y theta = W pi then holds for the lumped vectors pi with those entries 0;
        :meth:`theta` refuses a float vector with any of them nonzero. Default: none (the
        full base parameters). Example: a one-link pendulum whose centre of mass lies on
        the link's x axis (``link1.mcz`` = 0) has theta = [m cx, Iyy], Y = [g sin q, a]
        instead of three base parameters (:mod:`.pendulum`).

    Attributes
    ----------
    n, n_theta : int
        Joints and base parameters p.
    independent, dependent, beta
        The grouping (see :func:`base_parameters`).
    derivation_time : float
        Seconds spent on the reduction [s].

    Every evaluation takes arrays (..., n) with any batch shape (broadcast
    against each other); float arrays are evaluated vectorised, object arrays
    of AutoDiffXd element by element (slow, for scalar conversion only).
    """

    #: Indices of the lumped parameters known to be 0 (``zero``); none by default.
    zero = np.zeros(0, int)

    def __init__(self, chain: SerialChain, *, samples: int | None = None, seed: int = 0,
                 tol: float = RANK_TOL, zero=()):
        start = time.perf_counter()
        self.chain = chain
        self.n = chain.n
        P = N_LUMPED * chain.n_bodies
        names = chain.parameter_names
        unknown = [z for z in zero if z not in names]
        if isinstance(zero, str) or unknown:
            raise ModelError(f"zero must be a sequence of lumped parameter names (one of "
                             f"{', '.join(names)}), got {zero!r}")
        self.zero = np.array(sorted(names.index(z) for z in set(zero)), int)
        count = samples if samples is not None else max(16, -(-4 * P // self.n))
        W = _Terms(chain, *sample_points(self.n, count, seed), PLAIN).regressor().reshape(-1, P)
        W[:, self.zero] = 0.0          # known zero: a column that never acts
        self.independent, self.dependent, self.beta = base_parameters(W, tol)
        self.n_theta = len(self.independent)
        self.derivation_time = time.perf_counter() - start

    def __getstate__(self):
        # The recorded CasADi functions (fast.py) hold raw buffers: rebuild them on demand.
        return {k: v for k, v in self.__dict__.items() if k != "_casadi"}

    # ---- parameters -------------------------------------------------------------------
    def theta(self, lumped=None) -> np.ndarray:
        """Base parameters of a lumped vector pi (10 per body; None: the chain's own)."""
        pi = self.chain.lumped if lumped is None else np.asarray(lumped)
        if pi.shape[-1:] != (N_LUMPED * self.chain.n_bodies,):
            raise ModelError(
                f"lumped parameters need {N_LUMPED * self.chain.n_bodies} entries "
                f"(10 per body: {', '.join(self.chain.body_names)}), got shape {pi.shape}")
        if self.zero.size and pi.dtype != object and np.any(pi[..., self.zero] != 0.0):
            names = [self.chain.parameter_names[k] for k in self.zero]
            raise ModelError(f"this regressor assumes {', '.join(names)} = 0 (zero=...), "
                             f"got {pi[..., self.zero].tolist()}")
        return pi[..., self.independent] + pi[..., self.dependent] @ self.beta.T

    def lumped_from_theta(self, theta) -> np.ndarray:
        """A lumped vector with these base parameters (dependent entries 0).

        W @ lumped_from_theta(theta) = Y @ theta; it need not be physical.
        """
        theta = np.asarray(theta)
        if theta.shape[-1:] != (self.n_theta,):
            raise ModelError(f"theta must have {self.n_theta} entries, got shape {theta.shape}")
        pi = np.zeros(theta.shape[:-1] + (N_LUMPED * self.chain.n_bodies,), dtype=theta.dtype)
        pi[..., self.independent] = theta
        return pi

    def names(self, threshold: float = 1e-12) -> list[str]:
        """Each base parameter as its grouping of lumped parameters, e.g. 'l1.Izz + 0.09*l2.m'."""
        lumped = self.chain.parameter_names
        out = []
        for row, k in enumerate(self.independent):
            terms = [lumped[k]]
            for col, d in enumerate(self.dependent):
                b = self.beta[row, col]
                if abs(b) > threshold:
                    terms.append(f"{b:+.6g}*{lumped[d]}")
            out.append(" ".join(terms))
        return out

    # ---- evaluation ---------------------------------------------------------------------
    def _args(self, q, qdot, v, a):
        return joint_arrays(self.n, q=q, qdot=qdot, v=v, a=a)

    def _single(self, backend, *args):
        # The CasADi back end (fast.py) for one float sample, or None (numpy path).
        if all(isinstance(x, np.ndarray) and x.shape == (self.n,) and x.dtype == float
               for x in args):
            return fast.for_regressor(self, backend)
        return None

    def __call__(self, q, qdot, v, a, *, backend=None) -> np.ndarray:
        """Y(q, q', v, a), shape (..., n, n_theta).

        ``backend`` (a :class:`~flexjoint_drake.backend.Backend`; None: its default) routes
        one float sample through CasADi (:mod:`.fast`) unless its laws are numpy; batches
        and other scalars always take the numpy code. The same holds for
        :meth:`transpose_times` and :meth:`jet`.
        """
        f = self._single(backend, q, qdot, v, a)
        if f is not None:
            return f.regressor(q, qdot, v, a)
        return self.lumped(q, qdot, v, a)[..., self.independent]

    def lumped(self, q, qdot, v, a) -> np.ndarray:
        """The lumped regressor W, shape (..., n, 10 nb)."""
        return _Terms(self.chain, *self._args(q, qdot, v, a), PLAIN).regressor()

    def times(self, q, qdot, v, a, theta) -> np.ndarray:
        """Y(q, q', v, a) theta without forming Y, shape (..., n).

        ``theta`` is (p,) or a batch (..., p) broadcast against the points
        (one estimate per sample of an ensemble).
        """
        pi = self.lumped_from_theta(theta)
        return _Terms(self.chain, *self._args(q, qdot, v, a), PLAIN).times(pi)

    def transpose_times(self, q, qdot, v, a, r, *, backend=None) -> np.ndarray:
        """Y(q, q', v, a)^T r without forming Y (the adaptation law's product), (..., n_theta)."""
        f = self._single(backend, q, qdot, v, a, r)
        if f is not None:
            return f.transpose_times(q, qdot, v, a, r)
        q, qdot, v, a, r = joint_arrays(self.n, q=q, qdot=qdot, v=v, a=a, r=r)
        return _Terms(self.chain, q, qdot, v, a, PLAIN).transpose_times(r)[..., self.independent]

    def jet(self, q, qdot, v, a, *, backend=None) -> np.ndarray:
        """Time derivatives of Y along a trajectory.

        Each argument is a derivative stack of shape (K+1, ..., n): row k is
        the k-th time derivative (q, q', q'', ... for ``q``; q', q'', q''' for
        ``qdot``; v, v', ... ; a, a', ...). Returns (K+1, ..., n, n_theta):
        Y, Y', ..., Y^(K), exact. Y is affine in q''' (it enters only through
        ``qdot``'s row 2), so the part of Y'' linear in the jerk is
        ``jet(...)`` with that row minus the same with it zero.
        """
        args = [np.asarray(x, dtype=float) for x in (q, qdot, v, a)]
        f = fast.for_regressor(self, backend) if all(x.shape == (3, self.n) for x in args) else None
        if f is not None:
            return f.jet2(*args)
        K = args[0].shape[0] - 1
        if K < 1 or any(x.shape[0] != K + 1 for x in args):
            raise ModelError("jet arguments need the same number (>= 2) of derivative rows, "
                             f"got {[x.shape[0] for x in args]}")
        for name, x in zip(("q", "qdot", "v", "a"), args):
            joint_array(name, x, self.n)
        args = np.broadcast_arrays(*[to_taylor(x) for x in args])
        Y = _Terms(self.chain, *args, _jet_ops(K)).regressor()
        return from_taylor(Y[..., self.independent])

    def at_configuration(self, q, qdot, v, a, order: int = 0) -> np.ndarray:
        """Y (or its Taylor jet) at one configuration q and a batch of (q', v, a).

        The fast path for one sample of a closed loop: the kinematics of q (and
        the body Jacobians) are computed once and broadcast over the batch,
        where ``__call__``/``jet`` would repeat them per point. Values are the
        same as ``self(q, qdot[b], v[b], a[b])`` / ``self.jet(...)`` for each b
        (to rounding: the operations are the same, only broadcast).

        ``order`` 0: q (n,), qdot, v, a (B, n); returns (B, n, n_theta).
        ``order`` K >= 1: q a derivative stack (K+1, n), qdot, v, a (K+1, B, n)
        derivative stacks (see :meth:`jet`); returns (K+1, B, n, n_theta). Row 0
        of a point whose own rows are constant (rows >= 1 zero) is the plain Y
        at that point, so plain points can share one jet call with moving ones.
        """
        if order == 0:
            args = [np.asarray(x, dtype=float) for x in (q, qdot, v, a)]
            Y = _Terms(self.chain, args[0][None, :], *args[1:], PLAIN).regressor()
            return Y[..., self.independent]
        qj = to_taylor(np.asarray(q, dtype=float))[:, None, :]
        rest = [to_taylor(np.asarray(x, dtype=float)) for x in (qdot, v, a)]
        if qj.shape[0] != order + 1 or any(x.shape[0] != order + 1 for x in rest):
            raise ModelError(f"at_configuration(order={order}) needs {order + 1} derivative rows")
        Y = _Terms(self.chain, qj, *rest, _jet_ops(order)).regressor()
        return from_taylor(Y[..., self.independent])

    def times_at_configuration(self, q, qdot, v, a, theta) -> np.ndarray:
        """Y(q, q'[b], v[b], a[b]) theta for one q (n,) and a batch (B, n): shape (B, n)."""
        args = [np.asarray(x, dtype=float) for x in (q, qdot, v, a)]
        pi = self.lumped_from_theta(np.asarray(theta, dtype=float))
        return _Terms(self.chain, args[0][None, :], *args[1:], PLAIN).times(pi)

    def dq(self, q, qdot, v, a) -> np.ndarray:
        """Partial derivatives dY/dq_k: shape (..., n, n_theta, n), k in the last axis."""
        q, qdot, v, a = self._args(q, qdot, v, a)
        eye = np.eye(self.n)
        # One jet of order 1 per direction e_k, the directions as a batch axis.
        jets = [np.stack(np.broadcast_arrays(x[..., None, :], d)) for x, d in
                ((q, eye), (qdot, 0 * eye), (v, 0 * eye), (a, 0 * eye))]
        Y = _Terms(self.chain, *jets, _jet_ops(1)).regressor()[1][..., self.independent]
        return np.moveaxis(Y, -3, -1)

    # ---- dynamics from theta (e.g. an estimate theta_hat) -------------------------------
    def mass_matrix(self, q, theta=None) -> np.ndarray:
        """D(q) of the model with base parameters theta (None: the chain's own), (..., n, n)."""
        q = joint_array("q", q, self.n)
        th = np.asarray(self.theta() if theta is None else theta)
        eye = np.broadcast_to(np.eye(self.n), q.shape[:-1] + (self.n, self.n))
        zero = np.zeros_like(eye)
        qq = np.broadcast_to(q[..., None, :], eye.shape)
        # Column k = D e_k = Y(q, 0, 0, e_k) theta - G; the columns are one more batch axis.
        cols = self.times(qq, zero, zero, eye, th[..., None, :]) - self.gravity(q, th)[..., None, :]
        return np.swapaxes(cols, -1, -2)

    def coriolis_times(self, q, qdot, v, theta=None) -> np.ndarray:
        """C(q, q') v of the model with base parameters theta, (..., n)."""
        th = self.theta() if theta is None else theta
        q, qdot, v = joint_arrays(self.n, q=q, qdot=qdot, v=v)
        zero = np.zeros_like(q)
        return self.times(q, qdot, v, zero, th) - self.times(q, zero, zero, zero, th)

    def gravity(self, q, theta=None) -> np.ndarray:
        """G(q) of the model with base parameters theta, (..., n)."""
        th = self.theta() if theta is None else theta
        q = joint_array("q", q, self.n)
        zero = np.zeros_like(q)
        return self.times(q, zero, zero, zero, th)
