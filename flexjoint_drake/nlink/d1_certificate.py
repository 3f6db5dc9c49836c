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
coordinates); otherwise :func:`certify` returns None with the reason, and the caller falls
back to the per-configuration certificate below.

Per configuration: a Neumann-series certificate (where the all-q proof is intractable)
--------------------------------------------------------------------------------------
As the certified F (:mod:`.certified`): a proof at one q for *every* theta in the box,
evaluated wherever the law reaches a configuration. With the box's centre c and
half-widths w (blocks c_i, w_i of row i), Dc = D1^(q, c) and theta_i = c_i + delta_i,
|delta_i[p]| <= w_i[p], D1^(q, theta) = Dc + dD with row i of dD = T_i delta_i
(T_i = T[i], (n, p)). Take any A (numerically Dc^-1) and write

    D1^ A = I + E,   E = (Dc A - I) + dD A.

Row i of dD A is delta_i^T B_i with B_i = T_i^T A ((p, n): B_i[p, k] = sum_j T[i, j, p]
A[j, k]), linear in the independent coordinates delta_i[p], so its exact elementwise
maximum over the box is

    |(dD A)[i, k]| <= G[i, k] = sum_p w_i[p] |B_i[p, k]|,   |E| <= G_bar = |Dc A - I| + G

(the first term is the rounding of the inverse, ~cond(Dc) eps). If rho(G_bar) < 1 then
rho(E) <= rho(|E|) <= rho(G_bar) < 1 (Perron-Frobenius, monotone on nonnegative matrices),
(|E| <= G_bar holds for every theta in the box) so I + E, hence D1^ = (I + E) A^-1, is
nonsingular for every theta in the box at this q.
rho(G_bar) < 1 without eigenvalues, as :mod:`.certified`: solve (I - G_bar) u = 1; u > 0
iff rho(G_bar) < 1, and then rho(G_bar) <= 1 - 1/max u (Collatz-Wielandt). The test is
done on the computed u, whatever the solve's rounding: u > 0 and (G_bar u)_i < u_i for
every i prove rho(G_bar) <= max_i (G_bar u)_i / u_i < 1 (Collatz-Wielandt for any
positive u), and that ratio (= 1 - 1/max u for the exact u) is the ``rho`` reported. Also
D1^^-1 = A (I + E)^-1 with |(I + E)^-1| <= sum_k G_bar^k = (I - G_bar)^-1, so elementwise
|D1^^-1| <= |A| (I - G_bar)^-1 and ||D1^^-1||_2 <= || |A| (I - G_bar)^-1 ||_2 over the box
at q (the 2-norm is monotone on nonnegative matrices).

Why dD A and not A dD: the left-preconditioned E_bar = |Dc^-1| R, R[i, k] = sum_p
|T[i, k, p]| w_i[p] (the bound on |dD|) is the exact elementwise maximum of |Dc^-1 dD|
(entry (j, k) = sum_i sum_p A[j, i] T[i, k, p] delta_i[p] has no cancellation to keep),
and rho(|Dc^-1| R) = rho(R |Dc^-1|) >= rho(G) (G <= R |A| elementwise: the absolute value
moved inside the sum over j). G keeps the cancellation over j within a row: a change of
row i along its own centre (theta_i = (1 + e) c_i, the K_i part of the box) is dD A =
e e_i e_i^T exactly, which G counts as e sum_p |c_i[p] B_i[p, :]| (the sum over p without
its cancellation), A dD as the full e A e_i (row i of Dc). Measured at 1024 configurations
on the CLI boxes (+/-2 % theta_r, +/-6 % K, widened): rho(|Dc^-1| R) up to 3.9 on chain7
and 1.56 on the 2-link arm, rho(G) up to 1.007 and 0.86. Diagonal scalings of D1^ (rows or columns)
leave both radii unchanged (similar matrices), and normalising each row by its A-weighted
diagonal only rescales I - G by a positive diagonal (the same test).

Where the test fails at q, the box is split (:func:`certify_at`): a sub-box certified is
nonsingular on it, so D1^ is nonsingular on the whole box at q when every piece of a
partition is. The coordinate split is the one with the largest first-order share of
rho(G_bar) (w_i[p] l_i (|B_i[p]| r), l and r its Perron vectors), halving its width; at
most ``max_pieces`` pieces (:data:`MAX_PIECES`), otherwise "not certified at q". The rho
reported is the largest bound over the pieces (each < 1), the inverse-norm bound the
largest over the pieces.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .. import _batch as batch
from ..rigid import fast
from .certified import CertificateError
from .model import mass_and_bias_regressors

__all__ = ["D1Certificate", "TrigStructure", "PerConfiguration", "certify", "certify_at",
           "box_blocks", "RuntimeCheck", "failure_text", "mass_columns", "trig_structure",
           "MAX_VERTICES", "MAX_JOINTS", "MAX_GRID_POINTS", "MAX_PIECES"]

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
#: Most pieces the per-configuration certificate splits the box into at one q.
MAX_PIECES = 64
_EPS = np.finfo(float).eps


@dataclass(frozen=True, eq=False)
class D1Certificate:
    """What the invertibility check of D1^ over the widened box established.

    ``method`` "certified" (proof: vertices x grid + Lipschitz, module doc) or
    "per-configuration" (below; ``reason`` says why not "certified"). ``min_det``: the
    proven lower bound on det D1^ over every q and theta in the box. ``vertices``:
    vertices enumerated; ``grid``: points per joint of ``joints`` (the angles D1^ depends
    on); ``lipschitz``: max over vertices of the bound
    on |d det / d q_j| per joint of ``joints``; ``slack`` the largest sum_j L_j h / 2;
    ``inverse_norm``: a proven bound on ||D1^^-1||_2 over the box (certified only).
    ``grid_q`` (G^d, d) and ``grid_bound`` (G^d): the grid and min_v (det(g, v) - slack_v)
    there (det >= it within h / 2 of g, for every theta in the box).

    ``method`` "per-configuration" (the all-q proof not tractable, ``reason``; module doc
    "Per configuration"): the certificate held at ``samples`` sampled configurations, and
    the run checks it at every configuration it reaches (:class:`RuntimeCheck`). Then
    ``min_det`` is NaN (not computed), ``rho`` the largest bound on rho(G_bar)
    over the samples and their pieces, ``radius`` the largest rho(G_bar) (eigenvalues) over
    the samples certified without splitting, ``pieces`` the most pieces one sample needed,
    and ``inverse_norm`` the largest of the per-q bounds on ||D1^^-1||_2 at the samples (a
    proof at those q only).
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
    rho: float | None = None
    radius: float | None = None
    pieces: int = 0
    samples: int = 0

    def record(self) -> dict:
        """JSON-ready summary (no arrays; NaN as None)."""
        def real(x):
            return None if x is None or not np.isfinite(x) else float(x)
        out = dict(method=self.method, min_det=real(self.min_det), vertices=int(self.vertices),
                   grid=[int(g) for g in self.grid], joints=[int(j) for j in self.joints],
                   degree=self.degree, lipschitz=[float(x) for x in self.lipschitz],
                   inverse_norm=real(self.inverse_norm), reason=self.reason)
        if self.method == "per-configuration":
            out.update(rho=real(self.rho), radius=real(self.radius), pieces=int(self.pieces),
                       samples=int(self.samples))
        return out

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


def box_blocks(mask, lower, upper):
    """(centre, half-width) blocks (n, p) of the box [lower, upper] of the active entries."""
    c, w = np.zeros(mask.shape), np.zeros(mask.shape)
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    c[mask], w[mask] = 0.5 * (lower + upper), 0.5 * (upper - lower)
    return c, w


@dataclass(frozen=True, eq=False)
class PerConfiguration:
    """The per-configuration certificate at configurations ``q`` (s, n) (module doc).

    ``rho`` (s): the bound max_i (G_bar u)_i / u_i on rho(G_bar) (the largest over the pieces), +inf
    where not certified; ``radius`` (s): rho(G_bar) of the whole box by eigenvalues (for
    messages: >= 1 where the box needed splitting); ``inverse_norm`` (s): the bound on
    ||D1^^-1||_2 over the box at q (+inf where not certified; NaN when not asked for);
    ``pieces`` (s): the sub-boxes used (1: the box itself).
    """

    q: np.ndarray
    rho: np.ndarray
    radius: np.ndarray
    inverse_norm: np.ndarray
    pieces: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(s) bool: D1^ is proven nonsingular over the whole box at q."""
        return np.isfinite(self.rho)


def _neumann_test(T, c, w, norm=True):
    """The test on one box (c, w) at mass columns T (s, n, n, p): (rho bound (s), G_bar
    (s, n, n), B (s, n, p, n), inverse-norm bound (s)). +inf where not certified."""
    s, n = T.shape[0], T.shape[1]
    Dc = (T @ c[:, :, None])[..., 0]                                     # (s, n, n)
    rho = np.full(s, np.inf)
    inv_norm = np.full(s, np.inf if norm else np.nan)
    try:
        A = np.linalg.inv(Dc)
    except np.linalg.LinAlgError:            # some centre singular: one by one
        A = np.stack([np.linalg.pinv(D) for D in Dc])
    B = np.swapaxes(T, -1, -2) @ A[:, None]                              # B_i = T_i^T A (s, n, p, n)
    Gb = (w[:, None, :] @ np.abs(B))[:, :, 0] + np.abs(Dc @ A - np.eye(n))
    M = np.eye(n) - Gb
    try:
        u = np.linalg.solve(M, np.ones((s, n, 1)))[..., 0]       # (I - G_bar) u = 1
    except np.linalg.LinAlgError:                 # some I - G_bar singular: rho(G_bar) >= 1
        u = np.full((s, n), np.nan)
        for k in range(s):
            try:
                u[k] = np.linalg.solve(M[k], np.ones(n))
            except np.linalg.LinAlgError:
                pass
    # Collatz-Wielandt on the computed u (whatever the solve's rounding): u > 0 and
    # G_bar u < u elementwise prove rho(G_bar) <= max_i (G_bar u)_i / u_i < 1
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.max((Gb @ u[..., None])[..., 0] / u, axis=1)
    ok = np.all(u > 0.0, axis=1) & (ratio < 1.0)          # NaN compares False: not certified
    rho[ok] = ratio[ok]
    if norm and np.any(ok):
        inv_norm[ok] = np.linalg.norm(np.abs(A[ok]) @ np.linalg.inv(M[ok]), 2, axis=(1, 2))
    return rho, Gb, B, inv_norm


def _perron(G):
    """(rho, left, right) Perron root and vectors of nonnegative G (n, n) (eigenvalues)."""
    ev, right = np.linalg.eig(G)
    evl, left = np.linalg.eig(G.T)
    k, kl = int(np.argmax(ev.real)), int(np.argmax(evl.real))
    return float(np.max(np.abs(ev))), np.abs(right[:, k].real), np.abs(left[:, kl].real)


def _split(T1, c, w, max_pieces, norm):
    """(rho bound, inverse-norm bound, pieces) over a partition of the box (c, w) at one
    configuration (T1 (n, n, p)) into certified pieces; rho +inf after ``max_pieces``."""
    todo, rho, inv, pieces = [(c, w)], 0.0, 0.0, 0
    while todo:
        c1, w1 = todo.pop()
        r, Gb, B, nb = _neumann_test(T1[None], c1, w1, norm)
        if np.isfinite(r[0]):
            rho, inv, pieces = max(rho, float(r[0])), max(inv, float(nb[0])), pieces + 1
            continue
        if pieces + len(todo) + 2 > max_pieces:
            return np.inf, (np.inf if norm else np.nan), pieces + len(todo) + 1
        _, right, left = _perron(Gb[0])
        score = w1 * left[:, None] * (np.abs(B[0]) @ right)               # (n, p)
        i, p = np.unravel_index(int(np.argmax(score)), score.shape)
        for sign in (-1.0, 1.0):
            c2, w2 = c1.copy(), w1.copy()
            w2[i, p] = 0.5 * w1[i, p]
            c2[i, p] = c1[i, p] + sign * w2[i, p]
            todo.append((c2, w2))
    return rho, (inv if norm else np.nan), pieces


def certify_at(reg, mask, lower, upper, q, T=None, max_pieces: int = MAX_PIECES,
               norm: bool = True, spectral: bool = True, stop: bool = False) -> PerConfiguration:
    """D1^(q, theta) nonsingular for every theta in [lower, upper], at each configuration q
    (s, n) (module doc: "Per configuration"). ``T`` (s, n, n, p): the mass columns at q, if
    already computed (default :func:`mass_columns`); ``norm``: also bound ||D1^^-1||_2;
    ``spectral``: rho(G_bar) by eigenvalues where certified too (else NaN there); ``stop``:
    after the first configuration not certified even split, leave the others the whole box
    fails at unsplit (not certified; the build-time refusal needs one).
    Vectorised over q for the whole box; the pieces of a split, where needed, one q at a time.
    """
    q = np.atleast_2d(np.asarray(q, float))
    T = mass_columns(reg, q) if T is None else np.asarray(T, float)
    return _certify_blocks(q, T, *box_blocks(mask, lower, upper), max_pieces, norm, spectral, stop)


def _certify_blocks(q, T, c, w, max_pieces, norm, spectral, stop=False):
    """:func:`certify_at` on the box's (centre, half-width) blocks."""
    rho, Gb, _, inv = _neumann_test(T, c, w, norm)
    pieces = np.ones(len(q), int)
    radius = np.full(len(q), np.nan)
    failed = False
    for k in np.flatnonzero(~np.isfinite(rho)):
        radius[k] = _perron(Gb[k])[0] if np.all(np.isfinite(Gb[k])) else np.inf
        if not failed:
            rho[k], inv[k], pieces[k] = _split(T[k], c, w, max_pieces, norm)
            failed = stop and not np.isfinite(rho[k])
    done = pieces == 1
    if spectral and np.any(done):
        radius[done] = np.max(np.abs(np.linalg.eigvals(Gb[done])), axis=-1)
    return PerConfiguration(q, rho, radius, inv, pieces)


def _gauss_jordan(M):
    """Reduce M (n, m >= n) in place to [I | M[:, :n]^-1 M[:, n:]] (partial pivoting);
    False where a pivot is 0 (M[:, :n] singular)."""
    n, m = M.shape
    for col in range(n):
        piv, big = col, abs(M[col, col])
        for r in range(col + 1, n):
            if abs(M[r, col]) > big:
                piv, big = r, abs(M[r, col])
        if not big > 0.0:
            return False
        for k in range(m):
            M[col, k], M[piv, k] = M[piv, k], M[col, k]
        d = M[col, col]
        for k in range(m):
            M[col, k] /= d
        for r in range(n):
            if r != col and M[r, col] != 0.0:
                f = M[r, col]
                for k in range(m):
                    M[r, k] -= f * M[col, k]
    return True


batch.jitable(_gauss_jordan)


@batch.kernel
def _neumann_kernel(Tt, c, w, out):
    """The whole box's test (:func:`_neumann_test`) at one q, compiled: ``out[0]`` = the
    bound max_i (G_bar u)_i / u_i on rho(G_bar), or +inf where not certified
    (:func:`neumann_ratio`)."""
    out[0] = neumann_ratio(Tt, c, w)


def neumann_ratio(Tt, c, w):
    """The whole box's test (:func:`_neumann_test`) at one q, jitable (for
    :func:`_neumann_kernel` and the Case 3 compiled steps, nlink/loop_kernel.py): the bound
    max_i (G_bar u)_i / u_i on rho(G_bar), or +inf where not certified. ``Tt`` (n, n,
    p) the mass columns column-first (Tt[k, i] = T[i, k], as the regressor gives them), c
    and w (n, p). Gauss-Jordan with partial pivoting for A ~ Dc^-1 (its error is in G_bar
    through |Dc A - I|) and for u (the ratio is checked on the computed u)."""
    n, p = Tt.shape[0], Tt.shape[2]
    Dc = np.zeros((n, n))
    for k in range(n):
        for i in range(n):
            acc = 0.0
            for j in range(p):
                acc += Tt[k, i, j] * c[i, j]
            Dc[i, k] = acc
    M = np.zeros((n, 2 * n))                       # [Dc | I] -> [I | A]
    for i in range(n):
        for k in range(n):
            M[i, k] = Dc[i, k]
        M[i, n + i] = 1.0
    if not _gauss_jordan(M):
        return np.inf
    A = M[:, n:].copy()
    G = np.zeros((n, n))
    for i in range(n):                             # |Dc A - I|
        for k in range(n):
            acc = -1.0 if i == k else 0.0
            for j in range(n):
                acc += Dc[i, j] * A[j, k]
            G[i, k] = abs(acc)
    B = np.zeros((n, p))
    for i in range(n):                             # + sum_p w_i[p] |(T_i^T A)[p, k]|
        B[:, :] = 0.0
        for j in range(n):                         # B[k] = (T_i^T A)[:, k], contiguous in p
            for k in range(n):
                a = A[j, k]
                for q in range(p):
                    B[k, q] += Tt[j, i, q] * a
        for k in range(n):
            acc = 0.0
            for q in range(p):
                acc += w[i, q] * abs(B[k, q])
            G[i, k] += acc
    S = np.zeros((n, n + 1))                       # [I - G_bar | 1] -> u
    for i in range(n):
        for k in range(n):
            S[i, k] = (1.0 if i == k else 0.0) - G[i, k]
        S[i, n] = 1.0
    if not _gauss_jordan(S):
        return np.inf
    ratio = 0.0
    for i in range(n):
        u = S[i, n]
        if not u > 0.0:
            return np.inf
        acc = 0.0
        for k in range(n):
            acc += G[i, k] * S[k, n]
        ratio = max(ratio, acc / u)
    return ratio if ratio < 1.0 else np.inf


batch.jitable(neumann_ratio)


def failure_text(cert: PerConfiguration, k: int) -> str:
    """What failed at configuration k of ``cert``: q, rho(G_bar) and the pieces tried."""
    q = np.array2string(cert.q[k], precision=4)
    split = ("" if cert.pieces[k] <= 1 else
             f", still not after splitting the box into {cert.pieces[k]} pieces")
    return (f"q = {q}: D1_hat = K^-1 D is not proven invertible over the (widened) projection box "
            f"at this configuration: the spectral radius of G_bar = sup |(D1_hat - D1c) D1c^-1| "
            f"over the box is {cert.radius[k]:.6g} >= 1{split}")


class RuntimeCheck:
    """The per-configuration certificate where the Case 3 law reaches a configuration.

    ``check(q, t)``: q (N, n) (one row per sample) or (n); CertificateError at the first
    configuration where D1^ is not proven nonsingular over [lower, upper] (the time t, q and
    rho(G_bar) in the message); the last q checked is remembered (the estimator's port is
    evaluated again at the same state). T from the regressor's compiled mass columns
    (:func:`.model.mass_and_bias_regressors` on ``backend``), one q at a time; with
    ``backend.kernels`` the whole box's test runs compiled (:func:`_neumann_kernel`), and
    only where it fails the numpy route (:func:`certify_at`, splitting the box, the message).
    Measured on chain7 Case 3 (CLI box, one sample, compiled laws and kernels; a noisy
    machine): ~17 us per check (T ~7 us, the kernel ~7 us); one evaluation of the loop's
    time derivatives 117 -> 147 us (1.26x), the 1 s run of tests/test_nlink_chain7.py
    0.64 -> 0.70 s (1.09x; 3.6 checks per step). Without kernels: ~70 us per check.
    """

    def __init__(self, reg, mask, lower, upper, backend=None, max_pieces: int = MAX_PIECES):
        self.reg, self.mask, self.backend = reg, np.asarray(mask, bool), backend
        self.kernels = bool(getattr(backend, "kernels", False))
        self._out = np.zeros(1)
        self.max_pieces = int(max_pieces)
        self.calls = 0
        self.set_bounds(lower, upper)

    def set_bounds(self, lower, upper) -> None:
        """Check over [lower, upper] from now on (the caller's current box: the Case 3
        estimator passes its context's projection bounds, widened, when they change)."""
        self.lower, self.upper = np.array(lower, float), np.array(upper, float)
        self._blocks = box_blocks(self.mask, self.lower, self.upper)
        self._last = None

    def mass_law(self):
        """The compiled function of the regressor whose output gives T (``mass_bias``: Y at
        (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0), (n + 2, n, p) flat, from [q, q']; the
        route :func:`.model.mass_and_bias_regressors` takes here), or None (the numpy route):
        the Case 3 compiled steps call its C code (nlink/loop_kernel.py)."""
        f = fast.for_regressor(self.reg, self.backend)
        return None if f is None else f._get("mass_bias")

    def __call__(self, q, t=None):
        q = np.atleast_2d(np.asarray(q, float))
        key = q.tobytes()
        if key == self._last:
            return
        self.calls += 1
        zero = np.zeros(q.shape[1])
        T = [mass_and_bias_regressors(self.reg, qi, zero, self.backend)[0] for qi in q]
        if self.kernels:
            c, w = self._blocks
            for Ti in T:        # the compiled regressor's T is a transposed view: no copy
                _neumann_kernel(np.ascontiguousarray(np.swapaxes(Ti, 0, 1)), c, w, self._out)
                if not self._out[0] < 1.0:
                    break
            else:
                self._last = key
                return
        cert = _certify_blocks(q, np.stack(T), *self._blocks, self.max_pieces, False, False)
        if not np.all(cert.ok):
            k = int(np.flatnonzero(~cert.ok)[0])
            at = "" if t is None else f"at t = {t:.6g} s, "
            raise CertificateError(
                f"{at}{failure_text(cert, k)}; the build-time check samples configurations "
                f"only: narrow the theta_r or K bounds")
        self._last = key
