"""Finite-difference checks of the n-link closed loop (its systems are float only), and the
dense sampling of the jerk deviation the bounds F are tested against.

Derived formulas (sigma' = f0 + J0^-1 (...), V' identities, theta_hat'') are
checked by differencing the diagram's own outputs along the diagram's own
time derivatives, which is how tests/test_nlink*.py use these helpers:
x(t +/- h) = x(t) +/- h x'(t) is exact to O(h^2) for smooth signals.
"""

from __future__ import annotations

import itertools

import numpy as np

from .model import _rows_times

__all__ = ["port_reader", "rate_along_loop", "sampled_jerk_deviation"]


def rate_along_loop(system, context, read, h: float = 1e-6):
    """d/dt read(context) along the closed loop's own derivatives, by central differences.

    ``system`` is an :class:`~flexjoint_drake.nlink.diagram.NLinkDiagram`;
    ``read(context)`` returns an array (e.g. a :func:`port_reader`). Error:
    h^2/6 |read'''| truncation plus eps |read| / h rounding.
    """
    x = context.get_continuous_state_vector().CopyToVector()
    xdot = system.diagram.EvalTimeDerivatives(context).CopyToVector()
    vals = []
    for s in (h, -h):
        c = context.Clone()
        c.SetTime(context.get_time() + s)
        c.SetContinuousState(x + s * xdot)
        vals.append(read(c))
    return (vals[0] - vals[1]) / (2 * h)


def port_reader(system, name: str, port: str):
    """``read(root_context)`` giving a copy of output ``port`` of subsystem ``name`` (e.g. "controller")."""
    sub = getattr(system, name)
    return lambda c: sub.GetOutputPort(port).Eval(sub.GetMyContextFromRoot(c)).copy()


def sampled_jerk_deviation(T, Yb, Kzdot, theta0, dtheta, dk, points: int = 10_000, seed: int = 0,
                           Psi=None, refine: int = 4):
    """max over sampled plants in the box of |j - j0| (n) at one state, and of |Psi (j - j0)|.

    The plants: theta = theta0 + u dtheta and K z' = (1 + u_k dk) K0 z' (``Kzdot`` = K0 z');
    ``dk`` a scalar (Case 2: one kappa = k/k0; Case 1: 0) or per joint (Case 3, dK_i / K0_i).
    j0 = D0^-1 (K0 z' - b0) is the controller's nominal jerk, j = D^-1 (K z' - b) the plant's.
    ``points`` plants (u in [-1, 1]): every vertex when they are at most points/4; for each
    joint i and sign s the vertex u = s sign(d j_i / du), taken at u = 0 (the first-order
    worst vertex) and again at that vertex, ``refine`` times (a sign iteration towards the
    vertex maximum); the rest half random vertices, half uniform in the box. Returns
    (sup |j - j0| (n), sup |Psi (j - j0)| (n) or None, number of plants).
    """
    rng = np.random.default_rng(seed)
    n, p = T.shape[0], T.shape[-1]
    dk = np.asarray(dk, float)
    nk = n if dk.ndim else 1
    width = np.concatenate([dtheta, np.broadcast_to(dk, (nk,))])
    free = np.flatnonzero(width > 0.0)
    TY = np.concatenate([T.reshape(n * n, p), Yb]).T            # D and b in one product
    D0 = T.reshape(n * n, p) @ theta0
    j0 = np.linalg.solve(D0.reshape(n, n), Kzdot - Yb @ theta0)

    def jerks(U):
        Db = _rows_times(theta0 + U[:, :p] * dtheta, TY.T)     # not a (threaded) gemm
        D = Db[:, :n * n].reshape(-1, n, n)
        rhs = (1.0 + U[:, p:] * dk) * Kzdot - Db[:, n * n:]
        return D, np.linalg.solve(D, rhs[..., None])[..., 0]

    U = [np.zeros((1, p + nk))]
    if 2 ** len(free) <= points // 4:
        V = np.zeros((2 ** len(free), p + nk))
        V[:, free] = 2.0 * np.array(list(itertools.product((0, 1), repeat=len(free)))) - 1.0
        U.append(V)
    # sign iteration per joint and sign: u <- s sign(grad_u j_i(u)), from u = 0
    joint = np.repeat(np.arange(n), 2)
    sign = np.tile([1.0, -1.0], n)
    u = np.zeros((2 * n, p + nk))
    for _ in range(refine):
        D, j = jerks(u)
        row = np.linalg.inv(D)[np.arange(2 * n), joint]                       # row i of D^-1
        g_theta = -np.einsum("bi,bim->bm", row, np.einsum("ikm,bk->bim", T, j) + Yb) * dtheta
        g_k = (row * Kzdot * dk) if nk == n else (row @ Kzdot)[:, None] * dk
        u = sign[:, None] * np.sign(np.concatenate([g_theta, g_k], 1))
        U.append(u)
    rest = max(points - sum(len(x) for x in U), 0)
    R = np.zeros((rest, p + nk))
    half = rest // 2
    R[:, free] = 2.0 * rng.random((rest, len(free))) - 1.0
    R[:half] = np.sign(R[:half])                     # random vertices
    U = np.concatenate(U + [R])
    dj = jerks(U)[1] - j0
    f = None if Psi is None else np.abs(dj @ np.asarray(Psi).T).max(0)
    return np.abs(dj).max(0), f, len(U)
