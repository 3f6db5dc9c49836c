"""A proof that Case 3's D1^ is invertible for every configuration and every estimate in the box.

Used by :func:`.craig.certify_invertible_over_box` (which falls back to the sampled check
where this proof is not tractable).

The parameter part: vertices
----------------------------
D1^[i, k] = sum_p T[i, k, p](q) theta_i[p]: row i of D1^ is linear in row i's own block
theta_i only. The determinant is affine in each row, so at a fixed q det D1^ is affine in
each block theta_i separately (multi-affine). An affine function on a box is extremal at a
vertex; fixing every block but one and iterating, the minimum (and maximum) of det D1^ over
the product box [lo, hi] is attained at a vertex of it. So at fixed q

    min over the box of det D1^(q, theta) = min over the vertices v of det D1^(q, v),

exactly; det > 0 at every vertex proves det > 0, hence D1^ invertible, on the whole box.
Only the coordinates that can move row i count: those of block i with a positive width
and a column T[i, :, p] that is not identically zero (an identically zero column, as a
trigonometric polynomial, see below). The cofactors are multi-affine too (cofactor (i, j)
does not contain row i and is affine in each other row), so |cofactor| is largest at a
vertex, which bounds ||D1^^-1||_2 <= ||adj D1^||_F / |det D1^| over the box at fixed q.

The configuration part: a grid and a Lipschitz bound
----------------------------------------------------
For revolute joints every entry of T is a trigonometric polynomial in the joint angles.
:func:`trig_structure` finds the joints T depends on (changing one joint angle alone at
random points; the planar 2-link arm: q2 only) and the smallest common degree N <= 4 per
joint: it fits T's coefficients from a (2N + 1)^d grid by the FFT (exact for a trig
polynomial of degree <= N) and checks that they reproduce T, to rounding (relative 1e-10),
at 32 random configurations in *all* joints (which checks the joints left out too). That
check is numerical, the structure it confirms is the revolute chain's.

det D1^(q, v) at a vertex v is then a trig polynomial of degree <= n N per joint; its
coefficients c_k come exactly (to rounding) from the FFT of its values on a
(2 n N + 3)^d grid (two more points than needed; the extra frequencies must vanish to
rounding, checked: aliasing would show there). |d det / d q_j| <= L_j = sum_k |c_k| |k_j|
everywhere. On a uniform grid of G points per joint (spacing h = 2 pi / G) every q of the
torus lies within h / 2 of a grid point g in each coordinate, so by the mean value theorem

    det D1^(q, v) >= det D1^(g, v) - sum_j L_j(v) h / 2,

and min over g, v of the right side > 0 proves det > 0 for every q and theta in the box.
The grid values are evaluated directly (regressor, not the fit). G doubles from 256 until
the bound is positive or the grid has :data:`MAX_GRID_POINTS` points (then "inconclusive").

A grid point and vertex with det <= 0 is a real singularity: det > 0 at the true
parameters (K^-1 D with D positive definite), which the box contains, so det changes sign
in the connected box ("singular", not "inconclusive").

Floating point: det and the grid values carry relative errors ~ n eps of the Hadamard
bound prod_i ||row_i||; the bound must exceed 64 n eps times that (not interval
arithmetic: a rounding allowance, 1e-13 of the determinants on the 2-link arm).

Tractable: d <= :data:`MAX_JOINTS` configuration angles (the grid has G^d points: chain7's
6 would need ~10^14) and at most :data:`MAX_VERTICES` vertices (2^m for m moving
coordinates); otherwise :func:`certify` returns None with the reason, and the caller samples.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

__all__ = ["D1Certificate", "TrigStructure", "certify", "mass_columns", "trig_structure",
           "MAX_VERTICES", "MAX_JOINTS", "MAX_GRID_POINTS"]

#: Most vertices of the moving coordinates' product box the proof enumerates.
MAX_VERTICES = 4096
#: Most configuration angles D1^ may depend on for the grid (G^d points).
MAX_JOINTS = 2
#: Most grid points (G^d) before the certificate is declared inconclusive.
MAX_GRID_POINTS = 2 ** 16
#: Largest trigonometric degree per joint tried for T.
MAX_DEGREE = 4
#: The first grid size per joint.
GRID0 = 256
_EPS = np.finfo(float).eps


@dataclass(frozen=True, eq=False)
class D1Certificate:
    """What the invertibility check of D1^ over the widened box established.

    ``method`` "certified" (proof: vertices x grid + Lipschitz, module doc) or "sampled"
    (4096 random q and theta, no proof; ``reason`` says why). ``min_det``: the proven lower
    bound on det D1^ over every q and theta in the box (certified) or the smallest sampled
    det (sampled). ``vertices``: vertices enumerated; ``grid``: points per joint of
    ``joints`` (the angles D1^ depends on); ``lipschitz``: max over vertices of the bound
    on |d det / d q_j| per joint of ``joints``; ``slack`` the largest sum_j L_j h / 2;
    ``inverse_norm``: a proven bound on ||D1^^-1||_2 over the box (certified only).
    ``grid_q`` (G^d, d) and ``grid_bound`` (G^d): the grid and min_v (det(g, v) - slack_v)
    there (det >= it within h / 2 of g, for every theta in the box).
    """

    method: str
    min_det: float
    vertices: int = 0
    grid: tuple = ()
    joints: tuple = ()
    degree: int | None = None
    lipschitz: tuple = ()
    slack: float = 0.0
    inverse_norm: float | None = None
    reason: str | None = None
    grid_q: np.ndarray | None = field(default=None, repr=False)
    grid_bound: np.ndarray | None = field(default=None, repr=False)

    def record(self) -> dict:
        """JSON-ready summary (no arrays)."""
        return dict(method=self.method, min_det=float(self.min_det), vertices=int(self.vertices),
                    grid=[int(g) for g in self.grid], joints=[int(j) for j in self.joints],
                    degree=self.degree, lipschitz=[float(x) for x in self.lipschitz],
                    inverse_norm=None if self.inverse_norm is None else float(self.inverse_norm),
                    reason=self.reason)

    def bound_at(self, q) -> np.ndarray:
        """The certified lower bound on det D1^ at configurations q (s, n): ``grid_bound`` at
        the nearest grid point (the test of the proof's consistency)."""
        q = np.atleast_2d(q)
        idx = np.zeros(len(q), int)
        for a, (j, G) in enumerate(zip(self.joints, self.grid)):
            m = np.rint(np.mod(q[:, j], 2 * np.pi) / (2 * np.pi / G)).astype(int) % G
            idx = idx * G + m
        return self.grid_bound[idx]


@dataclass(frozen=True, eq=False)
class TrigStructure:
    """T(q) as a trig polynomial: ``joints`` it depends on, common ``degree`` per joint,
    ``residual`` (max relative misfit at the check points), ``zero`` (n, p): row i's
    column T[i, :, p] identically zero."""

    joints: tuple
    degree: int
    residual: float
    zero: np.ndarray


def mass_columns(reg, q, chunk: int = 2048) -> np.ndarray:
    """T (s, n, n, p) at configurations q (s, n): T[s, i, k] = row i of Y(q, 0, 0, e_k) - Y(q, 0, 0, 0)."""
    q = np.atleast_2d(np.asarray(q, float))
    n = reg.n
    a = np.vstack([np.zeros(n), np.eye(n)])
    out = []
    for s in range(0, len(q), chunk):
        qs = q[s:s + chunk]
        b = (len(qs), n + 1, n)
        Y = reg(np.broadcast_to(qs[:, None], b), np.zeros(b), np.zeros(b), np.broadcast_to(a, b))
        out.append(np.swapaxes(Y[:, 1:] - Y[:, :1], 1, 2))
    return np.concatenate(out)


def _grid(joints, sizes, n):
    """(prod sizes, n) configurations: uniform grids 2 pi m / G on ``joints``, 0 elsewhere."""
    axes = [2 * np.pi * np.arange(G) / G for G in sizes]
    q = np.zeros((int(np.prod(sizes, dtype=int)), n))
    if axes:
        mesh = np.meshgrid(*axes, indexing="ij")
        for j, m in zip(joints, mesh):
            q[:, j] = m.ravel()
    return q


def _fit(values, d, M):
    """Trig coefficients (M^d, ...) of values (M^d, ...) on the grid, and the frequencies (M^d, d)."""
    shape = (M,) * d + values.shape[1:]
    C = np.fft.fftn(values.reshape(shape), axes=tuple(range(d))) / M ** d if d else values.reshape(shape)
    k = np.fft.fftfreq(M, 1.0 / M)
    freq = np.stack(np.meshgrid(*([k] * d), indexing="ij"), -1).reshape(-1, d) if d else np.zeros((1, 0))
    return C.reshape((M ** d,) + values.shape[1:]), freq


def trig_structure(reg, max_degree: int = MAX_DEGREE, checks: int = 32, seed: int = 11,
                   tol: float = 1e-10) -> TrigStructure | None:
    """T(q) as a trig polynomial (module doc), or None (not one of degree <= ``max_degree``,
    e.g. a prismatic joint). ``tol``: the relative misfit allowed at the check points
    (rounding of the regressor, ~1e-15 relative, times the fit's sum over the grid)."""
    n = reg.n
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(-np.pi, np.pi, (checks, n))
    T0 = mass_columns(reg, q0)
    scale = max(float(np.abs(T0).max()), np.finfo(float).tiny)
    joints = []
    for j in range(n):
        q1 = q0.copy()
        q1[:, j] = rng.uniform(-np.pi, np.pi, checks)
        if np.abs(mass_columns(reg, q1) - T0).max() > tol * scale:
            joints.append(j)
    d = len(joints)
    if d > MAX_JOINTS + 1:                 # the fit grid alone would be large; not certifiable anyway
        return TrigStructure(tuple(joints), -1, np.inf, np.zeros(T0.shape[1:2] + T0.shape[3:], bool))
    for N in range(max_degree + 1):
        M = 2 * N + 1
        C, freq = _fit(mass_columns(reg, _grid(joints, (M,) * d, n)), d, M)
        E = np.exp(1j * q0[:, joints] @ freq.T)                      # (checks, M^d)
        fit = np.einsum("sm,m...->s...", E, C).real
        residual = float(np.abs(fit - T0).max() / scale)
        if residual <= tol:
            zero = np.abs(C).max(axis=(0, 2)) <= tol * scale         # (n, p): column of row i
            return TrigStructure(tuple(joints), N, residual, zero)
    return None


def _row_vertices(lo_b, hi_b, movable):
    """Per row i, the vertices (V_i, p) of block i's moving coordinates (others at lo)."""
    out = []
    for i in range(lo_b.shape[0]):
        free = np.flatnonzero(movable[i])
        picks = np.array(list(itertools.product((0, 1), repeat=len(free))), bool)
        picks = picks.reshape(2 ** len(free), len(free))           # (1, 0) when nothing moves
        th = np.tile(lo_b[i], (len(picks), 1))
        th[:, free] = np.where(picks, hi_b[i, free], lo_b[i, free])
        out.append(th)
    return out


def _combine(T, rows):
    """D1^ (s, V, n, n) at configurations with T (s, n, n, p) at every vertex of the product box."""
    n = T.shape[1]
    R = [np.einsum("skp,vp->svk", T[:, i], rows[i]) for i in range(n)]     # (s, V_i, n)
    idx = np.indices([len(r) for r in rows]).reshape(n, -1)
    return np.stack([R[i][:, idx[i]] for i in range(n)], axis=2)           # (s, V, n, n)


def _cofactors(M):
    """Cofactor matrix (..., n, n) of M (..., n, n)."""
    n = M.shape[-1]
    if n == 1:
        return np.ones_like(M)
    C = np.empty_like(M)
    for i in range(n):
        for j in range(n):
            minor = np.delete(np.delete(M, i, axis=-2), j, axis=-1)
            C[..., i, j] = (-1) ** (i + j) * np.linalg.det(minor)
    return C


def _det_lipschitz(coef, freq):
    """(V, d): sum_k |c_k| |k_j| for each vertex's coefficients ``coef`` (M^d, V)."""
    return np.abs(coef).T @ np.abs(freq)


def _cofactor_lipschitz(coef, freq):
    """(V, n, n, d): as :func:`_det_lipschitz` for the cofactors' coefficients (M^d, V, n, n)."""
    return np.einsum("mvij,md->vijd", np.abs(coef), np.abs(freq))


def certify(reg, mask, lower, upper, max_vertices: int = MAX_VERTICES, max_joints: int = MAX_JOINTS,
            max_grid_points: int = MAX_GRID_POINTS, grid0: int = GRID0, structure=None):
    """(D1Certificate or None, reason, singular) for det D1^ > 0 over the torus x [lower, upper].

    ``singular`` is None, or (det, q, theta) of a grid point and vertex where det <= 0 (then
    the certificate is None). The certificate is None with a ``reason`` when the proof is not
    tractable or inconclusive (module doc); ``structure``: a :class:`TrigStructure` (default
    :func:`trig_structure`).
    """
    n = reg.n
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    S = trig_structure(reg) if structure is None else structure
    if S is None:
        return None, f"T(q) is not a trigonometric polynomial of degree <= {MAX_DEGREE}", None
    d = len(S.joints)
    if d > max_joints:
        m = int(np.count_nonzero(upper > lower))
        return None, (f"D1_hat depends on {d} joint angles (grid over at most {max_joints}); "
                      f"up to 2^{m} vertices"), None
    lo_b, hi_b = np.zeros(mask.shape), np.zeros(mask.shape)
    lo_b[mask], hi_b[mask] = lower, upper
    movable = (hi_b > lo_b) & ~S.zero
    rows = _row_vertices(lo_b, hi_b, movable)
    V = int(np.prod([len(r) for r in rows]))
    if V > max_vertices:
        return None, f"{V} vertices (2^{int(movable.sum())}; at most {max_vertices})", None
    N = S.degree
    # exact coefficients of det and cofactors at every vertex (degree <= n N, (n - 1) N per joint)
    M = 2 * n * N + 3 if d else 1
    D = _combine(mass_columns(reg, _grid(S.joints, (M,) * d, n)), rows)        # (M^d, V, n, n)
    det_c, freq = _fit(np.linalg.det(D), d, M)
    cof_c, _ = _fit(_cofactors(D), d, M)
    high = np.any(np.abs(freq) > n * N, axis=1)
    alias = max(float(np.abs(det_c[high]).max(initial=0.0) / max(np.abs(det_c).max(), 1e-300)),
                float(np.abs(cof_c[high]).max(initial=0.0) / max(np.abs(cof_c).max(), 1e-300)))
    if alias > 1e-9:     # rounding is ~1e-15 relative: a larger high frequency is a degree above n N
        return None, f"det D1_hat is not of degree <= {n * N} per joint (alias {alias:.2g})", None
    L = _det_lipschitz(det_c, freq)                                           # (V, d)
    Lc = _cofactor_lipschitz(cof_c, freq)                                     # (V, n, n, d)
    G = grid0 if d else 1
    while True:
        h = 2 * np.pi / G
        slack = L.sum(axis=1) * h / 2                                          # (V,)
        cslack = Lc.sum(axis=-1) * h / 2                                       # (V, n, n)
        q = _grid(S.joints, (G,) * d, n)
        bound = np.empty(len(q))
        num = np.empty(len(q))
        den = np.empty(len(q))
        hadamard = 0.0
        chunk = max(1, int(4e6 // (V * n * n)))
        for s in range(0, len(q), chunk):
            Dg = _combine(mass_columns(reg, q[s:s + chunk]), rows)                # (c, V, n, n)
            det = np.linalg.det(Dg)                                            # (c, V)
            bad = np.argwhere(det <= 0.0)
            if len(bad):
                g, v = bad[np.argmin(det[bad[:, 0], bad[:, 1]])]
                theta = _vertex_theta(rows, v)[mask]
                return None, "singular", (float(det[g, v]), q[s + g], theta)
            hadamard = max(hadamard, float(np.prod(np.linalg.norm(Dg, axis=-1), axis=-1).max()))
            bound[s:s + chunk] = (det - slack).min(axis=1)
            den[s:s + chunk] = bound[s:s + chunk]
            cof = (np.abs(_cofactors(Dg)) + cslack).max(axis=1)                # (c, n, n)
            num[s:s + chunk] = np.sqrt((cof ** 2).sum(axis=(1, 2)))
        rounding = 64 * n * _EPS * hadamard
        lowest = float(bound.min())
        if lowest > rounding:
            inv = float(np.max(num / den))
            cert = D1Certificate("certified", lowest, V, (G,) * d, S.joints, N,
                                 tuple(float(x) for x in L.max(axis=0)), float(slack.max()), inv,
                                 None, q[:, list(S.joints)], bound)
            return cert, None, None
        if G ** d * 2 ** d > max_grid_points or d == 0:
            return None, (f"certificate inconclusive: smallest det on the {G}^{d} grid minus the "
                          f"Lipschitz slack is {lowest:.3g} <= 0 (det > 0 at every grid point and "
                          f"vertex)"), None
        G *= 2


def _vertex_theta(rows, v):
    """The blocks (n, p) of combined vertex index v (row-major over the rows' vertices)."""
    idx = np.unravel_index(v, [len(r) for r in rows])
    return np.stack([rows[i][idx[i]] for i in range(len(rows))])
