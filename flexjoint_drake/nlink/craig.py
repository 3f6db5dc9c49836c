"""Case 3 of Kwan & Yeung (1993), the math: K diagonal, every parameter unknown; Craig's law.

The LeafSystem law objects that run it are in :mod:`.case3`; the compiled versions of
these functions are recorded by :mod:`.fused`.

Step 1 (Section 2.3). Multiply the link equation by K^-1:
D1 q1'' + C1 q1' + G1 = z with D1 = K^-1 D, C1 = K^-1 C, G1 = K^-1 G. Row i
of it is (1/K_i) Y_i(q1, q1', q1', q1'') theta_r, so the unknown parameter
vector of Case 3 is the blocks theta_i = theta_r / K_i (one block per joint),
and Y1 is block diagonal: row i of Y1 is Y_i in block i. Columns of Y that
are identically zero in row i (found by sampling, :func:`active_columns`)
are dropped, so theta has ``mask.sum()`` entries, joint-major.

    zd  = D1^ (q1d'' - Kv e1' - Kp e1) + C1^ q1' + G1^ = Y1(q1, q1', q1', a_c) theta^   (2.16)
    a_c = q1d'' - Kv e1' - Kp e1
    e1'' + Kv e1' + Kp e1 = D1^^-1 (Y1(q1, q1', q1', q1'') th~ + eta),  th~ = theta^ - theta   (2.19)
    x = [e1; e1'],  x' = A x + B D1^^-1 (Y1 th~ + eta),  A = [[0, I], [-Kp, -Kv]],  B = [0; I]
    A^T P + P A = -Q   (P from Drake's RealContinuousLyapunovEquation)
    s = B^T P x,  w = D1^^-T s
    theta^' = Proj(-Gamma^-1 Y1^T w)                                                     (2.23)
    V  = 1/2 x^T P x + 1/2 th~^T Gamma th~                                               (2.21)
    V' = -1/2 x^T Q x + w^T eta + th~^T Gamma (theta^' - (-Gamma^-1 Y1^T w))           (2.24)

(eta = z - zd enters as in (2.26a); it is 0 in ideal sliding.) The last term
is the projection's: zero while no bound is active, and <= 0 when one is,
because the true theta lies in the box and Gamma is diagonal. So in sliding
V' <= -1/2 x^T Q x + w^T eta.

Parameter projection (Craig; "needed to ensure the invertibility of D1^"):
theta^ is kept in the box the parameter bounds give, theta_i in
[theta_r lower, upper] / [K_i lower, upper] (interval division); a component
at a bound whose unprojected rate points out of the box is frozen. The box
guarantees D1^ invertible only if D1 is invertible for every theta in it (the widened
projection box, as theta^ may enter the band): :func:`certify_invertible_over_box`
proves that (:mod:`.d1_certificate`). Row i of D1^ is linear in row i's own block
theta_i only, so at a fixed q det D1^ is affine in each block separately and its minimum
over the product box is attained at a vertex; det > 0 at every vertex is det > 0 on
the whole box. Over q, det at each vertex is a trigonometric polynomial in the angles D
depends on (the planar 2-link arm: q2 only), with exact FFT coefficients that bound
|d det/dq_j|, so det >= (min over a grid) - L h / 2 > 0 covers the torus. Where that is
not tractable (chain7: D depends on 6 angles) the proof is per configuration, as for the
certified F (:mod:`.certified`): at a fixed q, with the box centre's D1c,
G_bar = |D1c A - I| + sum_p w_i[p] |T_i^T A| (A ~ D1c^-1) bounds |(D1^ - D1c) A| over the
whole box elementwise, and rho(G_bar) < 1 (tested as (I - G_bar) u = 1, u > 0,
G_bar u < u) proves D1^ nonsingular for every theta in the box at that q
(:func:`.d1_certificate.certify_at`, which splits the box where the whole one fails). The
builder checks it at 4096 sampled q and refuses the box where it fails; the estimator
checks it at every configuration the run reaches (CertificateError naming t, q and rho).
The run's summary records ``d1_hat_invertible`` "certified" or "per-configuration". The
builder refuses a box where det D1^ <= 0 is found. Measured on the planar 2-link arm
(K 20, 15): the CLI's +/-2 % theta_r, +/-6 % K box certifies (det >= 8.0e-5, 128
vertices, 256 points over q2).
A box of :meth:`Case3Box.around` gives every theta_i component the relative half-width w
with atanh w = atanh(theta_rel) + atanh(k_rel) (row scalings do not change det's sign), and
it certifies up to w = 0.0932 (along (2 %, 6 %) x s: s = 1.1674; singular found from
s = 1.1675, so the certificate is sharp; K only: k_rel 0.0932; at theta_rel 2 %: k_rel
0.0734). The per-configuration certificate (with the splitting) accepts the same widths on
the 2-link arm at the 4096 sampled q (s = 1.1674, k_rel 0.0932), and on chain7 (K 500)
s = 1.0107 (the CLI box has a 1 % margin), K only k_rel 0.0807. On the CLI boxes
rho(G_bar) of the whole box reaches 0.86 on the 2-link arm and 0.998 on chain7 (1.007 at
one of 1024 other samples, certified there by splitting the box into 7 pieces). Left
preconditioned (rho(|D1c^-1| B), B the bound on |D1^ - D1c|) it would not hold on them
(sampled rho 1.56 on the 2-link arm, 3.9 on chain7): the row-wise K scaling, harmless for
invertibility, counts as a perturbation there (:mod:`.d1_certificate`).

Step 2 (sliding) is the code of Cases 1 and 2 with per-joint nominal
stiffness K0 and mismatch dK_i = max |K_i - K0_i| over the box:
u = J0 (-f0 - k_s sat(sigma/delta)) + K0 z. The jerk j = D^-1 (K z' - b)
enters zd'' affinely (through a_c'', Y1'' and theta^''), so, as in Cases 1
and 2, zd'' is evaluated exactly at the nominal jerk j0 = D0^-1 (K0 z' - b0)
and at j0 + e_i, giving zd''_0 and Psi = d zd''/dj, and
F = |Psi| (max_c |(D_c^-1 K_c - D0^-1 K0) z'| + max_c |D_c^-1 b_c - D0^-1 b0|)
over the vertices c of the theta_r x K box (:meth:`Case3Box.corners`), or
(``f_bound="linear"``) the first-order change over the whole box times
``f_margin`` (:func:`jerk_deviation_linear_diag`; as model.py's "Bound F");
neither is a proof. The default (``"certified"``) is
certified.jerk_deviation_certified with the K part |D0^-1| (|z'| dK): proven
over the theta_r x K box (the Neumann-series certificate, as Cases 1 and 2).

Time derivatives (all exact, from the regressor's Taylor jets):
D1^' = T'(q1, q1') theta^ + T theta^' (T: Y's mass columns),
w' = D1^^-T (s' - D1^'^T w), s' = B^T P x',
theta^'' = Proj-mask (-Gamma^-1 (Y1'^T w + Y1^T w')), Y1' with the jerk in its a slot,
zd' = Y1c' theta^ + Y1c theta^', zd'' = Y1c'' theta^ + 2 Y1c' theta^' + Y1c theta^''.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RealContinuousLyapunovEquation

from .. import _batch as batch
from ..config import ConfigError, check_values
from ..rigid import fast
from ..rigid.regressor import sample_points
from ..tracking import outside_dead_zone
from . import _linalg as _la
from . import d1_certificate as _d1c
from . import model
from .model import MAX_CORNERS, NLinkBox

#: Width of the projection band outside the parameter box, relative to the box width.
PROJECTION_BAND = 0.1

__all__ = ["Case3Box", "active_columns", "lyapunov_matrix", "parameter_bounds",
           "check_invertible_over_box", "certify_invertible_over_box", "max_d1_hat_inverse_norm",
           "dead_zone_radius",
           "craig_reference_signals", "craig_regressors", "fast_craig_reference_signals",
           "jerk_deviation_linear_diag", "case3_theta",
           "project_rate", "projected_entry", "projection_band", "widened_bounds",
           "adaptation_terms", "d1_hat"]


@dataclass(frozen=True, eq=False)
class Case3Box:
    """Known bounds for Case 3: the rigid theta_r and J bounds of ``rigid`` and per-joint K.

    ``rigid`` is an :class:`NLinkBox` (its scalar k fields are ignored);
    ``K0`` (n) nominal stiffnesses in [``K_lower``, ``K_upper``] (n each).
    """

    rigid: NLinkBox
    K0: np.ndarray
    K_lower: np.ndarray
    K_upper: np.ndarray

    def __post_init__(self):
        n = self.rigid.n
        for name in ("K0", "K_lower", "K_upper"):
            object.__setattr__(self, name, check_values(name, getattr(self, name), n, "positive"))
        if not np.all((self.K_lower <= self.K0) & (self.K0 <= self.K_upper)):
            raise ConfigError(f"K box [{self.K_lower}, {self.K_upper}] does not contain K0 = {self.K0}")

    @classmethod
    def around(cls, theta0, J0, K0, theta_rel=0.1, J_rel=0.1, k_rel=0.5):
        """theta0 (1 +/- theta_rel), J0 (1 +/- J_rel), K0 (1 +/- k_rel) per joint."""
        K0 = np.asarray(K0, float)
        rigid = NLinkBox.around(theta0, J0, float(np.mean(K0)), theta_rel, J_rel, 0.0)
        return cls(rigid, K0, K0 * (1 - k_rel), K0 * (1 + k_rel))

    # the rigid box's fields, so the sliding controller can take either box
    n = property(lambda self: self.rigid.n)
    p = property(lambda self: self.rigid.p)
    theta0 = property(lambda self: self.rigid.theta0)
    J0 = property(lambda self: self.rigid.J0)
    J_lower = property(lambda self: self.rigid.J_lower)
    J_upper = property(lambda self: self.rigid.J_upper)

    def contains(self, theta_r, J, K, rtol=1e-12) -> list[str]:
        """Names of the true parameters outside the box (empty if inside)."""
        out = [s for s in self.rigid.contains(theta_r, J, self.rigid.k0, rtol)]
        K = np.asarray(K, float)
        tol = rtol * np.maximum(1.0, self.K_upper)
        for i in np.flatnonzero((K < self.K_lower - tol) | (K > self.K_upper + tol)):
            out.append(f"K[{i}] = {K[i]:.6g} not in [{self.K_lower[i]:.6g}, {self.K_upper[i]:.6g}]")
        return out

    def corners(self, max_corners: int = MAX_CORNERS, seed: int = 0):
        """Vertices (theta_r (m, p), K (m, n), exhaustive) of the theta_r x K box (as NLinkBox.corners)."""
        r = self.rigid
        pts, exhaustive = model.box_vertices(np.concatenate([r.theta_lower, self.K_lower]),
                                             np.concatenate([r.theta_upper, self.K_upper]), max_corners, seed)
        return pts[:, :r.p], pts[:, r.p:], exhaustive


def active_columns(reg, samples: int = 64, seed: int = 1, tol: float = 1e-12) -> np.ndarray:
    """(n, p) bool: base parameter k appears in row i of Y (sampled at random points)."""
    Y = reg(*sample_points(reg.n, samples, seed))
    scale = np.abs(Y).max()
    return np.abs(Y).max(axis=0) > tol * max(scale, 1.0)


def case3_theta(mask, theta_r, K) -> np.ndarray:
    """The Case 3 parameter vector: blocks theta_r / K_i, active entries, joint-major."""
    K = np.asarray(K, float)
    return (np.asarray(theta_r, float)[None, :] / K[:, None])[mask]


def parameter_bounds(mask, box: Case3Box):
    """(lower, upper) of the Case 3 parameters: theta_r bounds divided by K_i bounds."""
    r = box.rigid
    c = np.stack([r.theta_lower[None, :] / box.K_lower[:, None], r.theta_lower[None, :] / box.K_upper[:, None],
                  r.theta_upper[None, :] / box.K_lower[:, None], r.theta_upper[None, :] / box.K_upper[:, None]])
    return c.min(axis=0)[mask], c.max(axis=0)[mask]


def lyapunov_matrix(kp, kv, Q):
    """P solving A^T P + P A = -Q, A = [[0, I], [-Kp, -Kv]] (Drake's RealContinuousLyapunovEquation)."""
    n = len(kp)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.diag(kp), -np.diag(kv)]])
    P = RealContinuousLyapunovEquation(A, Q)
    return 0.5 * (P + P.T), A


def _scatter(mask, values):
    values = np.asarray(values)
    kind = object if values.dtype == object else float     # object: SX symbols (fused.py)
    out = np.zeros(mask.shape + values.shape[1:], dtype=kind)
    out[mask] = values
    return out


def d1_hat(T, th_blocks):
    """D1^ (n, n): row i = T[i] theta_i (T[i, k] = mass column k's row i of Y)."""
    return np.einsum("ikp,ip->ik", T, th_blocks)


def _sampled_d1_hat(reg, mask, lower, upper, samples, seed):
    """D1^ (samples, n, n) at random q and theta in [lower, upper] (half uniform, half vertices)."""
    rng = np.random.default_rng(seed)
    n = reg.n
    q = rng.uniform(-np.pi, np.pi, (samples, n))
    t = rng.uniform(0.0, 1.0, (samples, len(lower)))
    t[samples // 2:] = rng.integers(0, 2, t[samples // 2:].shape)   # half of them at vertices
    t[0], t[1] = 0.0, 1.0
    th = lower + t * (upper - lower)
    zero = np.zeros((samples, n + 1, n))
    a = np.broadcast_to(np.vstack([np.zeros(n), np.eye(n)]), (samples, n + 1, n))
    Y = reg(np.broadcast_to(q[:, None], (samples, n + 1, n)), zero, zero, a)
    T = np.swapaxes(Y[:, 1:] - Y[:, :1], 1, 2)            # (s, i, k, p)
    blocks = np.zeros((samples,) + mask.shape)
    blocks[:, mask] = th
    return np.einsum("sikp,sip->sik", T, blocks)


def check_invertible_over_box(reg, mask, lower, upper, samples: int = 4096, seed: int = 2,
                              min_rcond: float = 1e-6, note: str = "sampled") -> float:
    """Smallest sampled 1/cond(D1^) over random q and theta in [lower, upper].

    ConfigError if it is below ``min_rcond`` or det D1^ takes both signs
    among the samples (then, by continuity, D1^ is singular somewhere in the box).

    A sampled check (random q; half the points uniform in the box, half at
    random vertices, plus the all-lower and all-upper corners), not a proof
    that D1^ is invertible on the whole box: :func:`certify_invertible_over_box` proves it
    (for every q where tractable, else per configuration; ``note`` heads the message's detail).
    """
    return _check_sampled(_sampled_d1_hat(reg, mask, lower, upper, samples, seed), min_rcond, note)


def _check_sampled(M, min_rcond=1e-6, note="sampled"):
    """:func:`check_invertible_over_box` on the sampled D1^ ``M`` (samples, n, n)."""
    rcond = 1.0 / np.linalg.cond(M)
    worst = float(np.min(rcond))
    sign = np.sign(np.linalg.det(M))
    # det D1^ is continuous on the connected set (q, theta in the box): both signs => a zero
    if not worst > min_rcond or np.any(sign != sign[0]):
        raise ConfigError(f"Case 3 parameter box too wide: D1_hat = K^-1 D gets singular inside it "
                          f"({note}: det D1_hat changes sign: {bool(np.any(sign != sign[0]))}, "
                          f"smallest 1/cond = {worst:.3g}, limit {min_rcond:g}); narrow the "
                          f"theta_r or K bounds")
    return worst


def certify_invertible_over_box(reg, mask, lower, upper, samples: int = 4096, seed: int = 2,
                                strict: bool = False, **limits) -> _d1c.D1Certificate:
    """Prove det D1^ > 0 for every q and every theta in [lower, upper] (:mod:`.d1_certificate`).

    Returns a :class:`~.d1_certificate.D1Certificate`: ``method`` "certified" (the vertex
    argument at fixed q, exact, and a grid over the joint angles D1^ depends on with a
    Lipschitz bound from the determinant's exact trig coefficients) or, where that is not
    tractable (more than ``MAX_JOINTS`` angles, e.g. chain7's 6; more than ``MAX_VERTICES``
    vertices; T not a trig polynomial) or inconclusive, "per-configuration": the
    per-configuration certificate (:func:`.d1_certificate.certify_at`: D1^ nonsingular for
    every theta in the box at that q) holds at ``samples`` random configurations (``seed``;
    and q = 0), ``reason`` says why not "certified", and the run checks the certificate at
    every configuration it reaches (:class:`.d1_certificate.RuntimeCheck`, in the estimator).

    ConfigError "singular" when a grid point and vertex with det D1^ <= 0 is found (a real
    sign change: D1^ is singular inside the box); ConfigError "too wide for the
    per-configuration certificate" when that fails at a sampled q (rho(G_bar) >= 1 even
    after splitting the box: :data:`.d1_certificate.MAX_PIECES` pieces); with ``strict`` also
    when the all-q certificate is not obtained ("not certified": inconclusive or intractable).
    ``limits``: max_vertices, max_joints, max_grid_points, grid0 of
    :func:`.d1_certificate.certify`.
    """
    cert, reason, singular = _d1c.certify(reg, mask, lower, upper, **limits)
    if singular is not None:
        det, q, theta = singular
        raise ConfigError(
            f"Case 3 parameter box too wide: D1_hat = K^-1 D is singular inside the (widened) "
            f"projection box (certificate: det D1_hat = {det:.3g} <= 0 at q = "
            f"{np.array2string(q, precision=4)} and the box vertex theta = "
            f"{np.array2string(theta, precision=4)}, while det > 0 at the true parameters, which the "
            f"box contains (K^-1 D, D positive definite): det changes sign in it); "
            f"narrow the theta_r or K bounds")
    if cert is not None:
        return cert
    if strict:
        raise ConfigError(f"Case 3: D1_hat's invertibility over the projection box is not certified "
                          f"for every q ({reason}); narrow the theta_r or K bounds or accept the "
                          f"per-configuration certificate")
    # the per-configuration certificate (d1_certificate.certify_at) at sampled configurations;
    # the run checks it again wherever it goes (d1_certificate.RuntimeCheck)
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (samples, reg.n))
    q[0] = 0.0
    per = _d1c.certify_at(reg, mask, lower, upper, q, stop=True)
    if not np.all(per.ok):
        k = int(np.flatnonzero(~per.ok & (per.pieces > 1))[0])      # failed even split
        whole = np.count_nonzero(~per.ok | (per.pieces > 1))
        raise ConfigError(
            f"Case 3 parameter box too wide for the per-configuration certificate of D1_hat "
            f"(the all-q proof is not tractable: {reason}): rho(G_bar) >= 1 over the whole box "
            f"at {whole} of {samples} sampled configurations (largest "
            f"{np.nanmax(per.radius):.4g}), e.g. at {_d1c.failure_text(per, k)}; narrow the "
            f"theta_r or K bounds")
    return _d1c.D1Certificate(
        "per-configuration", float("nan"), reason=reason, rho=float(per.rho.max()),
        radius=float(per.radius[per.pieces == 1].max(initial=0.0)),
        pieces=int(per.pieces.max()), samples=int(samples),
        inverse_norm=float(per.inverse_norm.max()))


def max_d1_hat_inverse_norm(reg, mask, lower, upper, samples: int = 4096, seed: int = 3) -> float:
    """Largest sampled ||D1^^-1||_2 = 1 / sigma_min(D1^) over random q and theta in [lower, upper].

    The samples of :func:`check_invertible_over_box` (random q; half uniform in
    the box, half at random vertices, plus the two extreme corners), more of
    them. A sampled maximum, **not a proven bound**: the supremum over the
    box can be larger (sigma_min is not monotone in theta, and q is sampled).
    :func:`certify_invertible_over_box` gives a proven bound where it certifies
    (``inverse_norm``: ||adj D1^||_F / det D1^ with the cofactors' vertex maxima; 2089
    against this sampled 1615 on the CLI's 2-link box); the "auto" dead-zone radius still
    uses this sampled value.
    ConfigError if det D1^ takes both signs among the samples (then D1^ is
    singular in the box and the supremum is infinite). Measured on the planar
    2-link arm (tests/test_nlink_dead_zone.py): on a +/-1 % theta_r, +/-5 % K
    box 4096 samples give 652.5 against 655.2 with 65536; on the +/-3 %,
    +/-10 % box of tests/test_nlink_case3.py det D1^ changes sign among 4096
    samples (D1^ with independently estimated rows gets singular near
    q2 = 0), which the 256 samples of :func:`check_invertible_over_box` miss.
    Used by :func:`dead_zone_radius`.
    """
    M = _sampled_d1_hat(reg, mask, lower, upper, samples, seed)
    smin = np.linalg.svd(M, compute_uv=False)[:, -1]
    sign = np.sign(np.linalg.det(M))
    if not np.all(smin > 0.0) or np.any(sign != sign[0]):
        # continuity: det D1^ takes both signs, so it is 0 somewhere and ||D1^^-1|| is unbounded
        raise ConfigError(f"Case 3: D1_hat gets singular inside the projection box (det D1_hat changes "
                          f"sign among {samples} samples), so ||D1_hat^-1|| has no bound there and no "
                          f"dead-zone radius follows; narrow the theta_r or K bounds or give a radius")
    return float(1.0 / smin.min())


def dead_zone_radius(P, Q, delta, phi, d1_inv_norm) -> float:
    """Remark 3 (Case 3's version of Remark 2): the radius of ||x||, x = [e1; e1'], outside which V' <= 0.

        R = 2 ||D1^^-1||_max ||B^T P||_2 sqrt(n) (delta/phi) / lmin(Q),   delta = max delta_i, phi = min phi_i

    ``d1_inv_norm`` is ||D1^^-1||_max, a bound on ||D1^^-1||_2 over q and the
    (widened) projection box: the builder passes the proven bound of
    :func:`certify_invertible_over_box` where it certified (``inverse_norm``), else the
    *sampled* one of :func:`max_d1_hat_inverse_norm` (then the radius is as good as that
    sample).

    Derivation. In the boundary layer x' = A x + B D1^^-1 (Y1 th~ + eta), and
    with A^T P + P A = -Q and theta^' = Proj(raw), raw = -Gamma^-1 Y1^T w,

        V' = -1/2 x^T Q x + w^T eta + th~^T Gamma (theta^' - raw),   w = D1^^-T B^T P x,

    the last term <= 0 (projection, see :func:`project_rate`). With
    ||eta|| <= sqrt(n) delta/phi (2.11b) and Cauchy-Schwarz,
    |w^T eta| <= ||D1^^-1|| ||B^T P|| ||x|| ||eta||, so

        V' <= -1/2 lmin(Q) ||x||^2 + ||D1^^-1|| ||B^T P|| ||x|| ||eta||
            = -1/2 lmin(Q) ||x|| (||x|| - 2 ||D1^^-1|| ||B^T P|| ||eta|| / lmin(Q)),

    <= 0 once ||x|| >= R. Here the factor 2 is real: it comes from the 1/2
    of -1/2 x^T Q x (2.24). For Q = q I (the default Q = 1) the bound is
    sharp in x (the top right singular vector of B^T P is an lmin(Q)
    eigenvector); it is conservative in D1^, whose actual norm at the state is
    used in place of the maximum. Inside the zone theta^' = 0, and the
    th~^T Gamma (0 - raw) term of V' has no sign.
    """
    P, Q = np.asarray(P, float), np.asarray(Q, float)
    n = P.shape[0] // 2
    BtP = np.linalg.norm(P[n:], 2)
    eta_bound = np.sqrt(n) * np.max(delta) / np.min(phi)
    return float(2.0 * d1_inv_norm * BtP * eta_bound / np.linalg.eigvalsh(Q).min())


def projection_band(lower, upper, band=PROJECTION_BAND):
    """(adapt, width): which parameters adapt (box width > 0) and each one's band width."""
    width = upper - lower
    adapt = _la.greater(width, 1e-12 * _la.maximum(1.0, np.abs(upper)))
    return adapt, _la.where(adapt, band * width, 1.0)


def widened_bounds(lower, upper, band=PROJECTION_BAND):
    """(lo_w, hi_w): the box theta^ stays in under the projection, [lower, upper] widened by
    the band on the adapting parameters (:func:`projection_band`)."""
    adapt, width = projection_band(lower, upper, band)
    return lower - np.where(adapt, width, 0.0), upper + np.where(adapt, width, 0.0)


def project_rate(theta, raw, lower, upper, adapt, band):
    """Smooth projection: (rate, c, dc/dtheta) with rate = c(theta, sign raw) raw.

    c = 1 inside [lower, upper]; an outward rate is scaled down linearly to 0
    across the band [upper, upper + band] (or [lower - band, lower]), so
    theta^ stays in the widened box and theta^' is continuous (zd' and
    sigma stay continuous). Because the band lies outside the true box,
    theta^ - theta has the sign of the outward rate there, so
    th~^T Gamma (rate - raw) <= 0 (Gamma diagonal). Parameters with zero box
    width (``adapt`` False, e.g. centre-of-mass offsets known to be 0) do not
    adapt: c = 0.
    """
    out = _la.greater(raw, 0.0)
    hi, lo = upper + band, lower - band
    cu = _la.clip((hi - theta) / band, 0.0, 1.0)
    cl = _la.clip((theta - lo) / band, 0.0, 1.0)
    dcu = _la.where(_la.logic_and(_la.greater(theta, upper), _la.less(theta, hi)), -1.0 / band, 0.0)
    dcl = _la.where(_la.logic_and(_la.less(theta, lower), _la.greater(theta, lo)), 1.0 / band, 0.0)
    c = _la.where(adapt, _la.where(out, cu, cl), 0.0)
    dc = _la.where(adapt, _la.where(out, dcu, dcl), 0.0)
    return c * raw, c, dc


@batch.jitable
def projected_entry(theta, raw, lower, upper, band):
    """(rate, c, dc) of :func:`projection_band` + :func:`project_rate` for one parameter
    (scalars), with the same IEEE operations in the same order (compiled by numba for
    :func:`_projection_kernel`; tests/test_nlink_case3.py compares the two routes)."""
    width = upper - lower
    adapt = width > 1e-12 * max(1.0, abs(upper))
    bw = band * width if adapt else 1.0
    hi, lo = upper + bw, lower - bw
    if not adapt:
        return 0.0 * raw, 0.0, 0.0
    if raw > 0.0:
        c = min(max((hi - theta) / bw, 0.0), 1.0)
        dc = -1.0 / bw if (theta > upper and theta < hi) else 0.0
    else:
        c = min(max((theta - lo) / bw, 0.0), 1.0)
        dc = 1.0 / bw if (theta < lower and theta > lo) else 0.0
    return c * raw, c, dc


@batch.kernel
def _projection_kernel(theta, lower, upper, band, rows):
    """Project the free law's rows in place, every sample in one call: ``theta`` the
    estimator's state (m x N), ``rows`` (N, 4m + n) of ``case3_adaptation_free``, each
    [rate, raw, c, dc, w] (rate = raw; c = 1, or 0 in the dead zone; dc = 0), become the
    projected law's (:func:`projected_entry` per parameter; 0 in the dead zone, as there).
    One arm: N = 1 (a (m, 1) state and a (1, 4m + n) row)."""
    N = theta.shape[1]
    for i in range(N):
        project_row(theta[:, i], lower, upper, band, rows[i])


def project_row(theta, lower, upper, band, row):
    """One sample's :func:`_projection_kernel`: its free law's row ``row`` (4m + n) projected
    in place at its state ``theta`` (m) (:func:`projected_entry` per parameter; rate, c, dc
    stay 0 in the dead zone). Also the Case 3 compiled steps' (nlink/loop_kernel.py)."""
    m = theta.shape[0]
    for j in range(m):
        if row[2 * m + j] == 0.0:          # the dead zone: rate, c, dc stay 0
            continue
        row[j], row[2 * m + j], row[3 * m + j] = projected_entry(
            theta[j], row[m + j], lower[j], upper[j], band)


batch.jitable(project_row, inline=True)


def _mass_jets(reg, q, qdot):
    """(T, T') with T[i, k] = row i of Y(q, 0, 0, e_k) - Y(q, 0, 0, 0) and T' its time derivative."""
    n = reg.n
    a0 = np.vstack([np.zeros(n), np.eye(n)])                        # (n + 1, n)
    b = np.broadcast_to
    zero = np.zeros((2, n + 1, n))
    jet = reg.jet(np.stack([b(q, (n + 1, n)), b(qdot, (n + 1, n))]), zero, zero,
                  np.stack([a0, np.zeros((n + 1, n))]))              # (2, n + 1, n, p)
    T = np.swapaxes(jet[0, 1:] - jet[0, 0], 0, 1)
    Td = np.swapaxes(jet[1, 1:] - jet[1, 0], 0, 1)
    return T, Td


def adaptation_terms(reg, mask, meas, qd, kp, kv, P, theta, gamma_inv, lower, upper, band, projection=True,
                     dead_zone=0.0, regressors=None, backend=None):
    """Step 1 of Case 3 at one state: dict of x, s, w, D1^, Y1 (measured), rates (see module doc).

    ``dead_zone`` (a radius, 0: off; Remark 2 / 3): while ||x|| <= dead_zone the
    factor c and dc are 0, so theta^' = c raw = 0 and theta^'' = c raw' + dc theta^' raw
    = 0 (:func:`craig_reference_signals` needs no change); ``adapting`` is False
    there. theta^' jumps at the zone's edge (as in the one-link estimator).
    ``regressors(q, q', q'')`` -> (T, Y1) replaces the calls of ``reg`` (nlink/fused.py
    passes symbolic ones and records this function on SX; ``adapting`` is then the
    symbolic 0/1 factor); or (T, Y1, d1) with ``d1(blocks)`` = D1^ (then T may be None).
    ``backend``: the route of ``reg``'s calls (None: the default).
    """
    n = len(meas[0])
    q, qdot, qddot = meas[0], meas[1], meas[2]
    e, ed = q - qd[0], qdot - qd[1]
    x = np.concatenate([e, ed])
    s = P[n:] @ x
    d1 = None
    if regressors is None:
        T = model.mass_and_bias_regressors(reg, q, qdot, backend)[0]
        Y1 = reg(q, qdot, qdot, qddot, backend=backend)   # rows Y_i(q, q', q', q'')
    else:
        T, Y1, *d1 = regressors(q, qdot, qddot)
    blocks = _scatter(mask, theta)
    M = d1[0](blocks) if d1 else d1_hat(T, blocks)
    w = _la.solve(M.T, s)
    raw = -gamma_inv * (Y1 * w[:, None])[mask]
    if projection:
        adapt, width = projection_band(lower, upper, band)
        rate, c, dc = project_rate(theta, raw, lower, upper, adapt, width)
    else:
        rate, c, dc = raw, np.ones_like(raw), np.zeros_like(raw)
    if _la.symbolic(x, dead_zone):           # recorded: the zone as a symbolic factor
        inside = _la.logic_and(dead_zone > 0.0, _la.logic_not(outside_dead_zone(e, ed, dead_zone, axis=-1)))
        rate, c, dc = (_la.where(inside, 0.0, v) for v in (rate, c, dc))
        adapting = _la.where(inside, 0.0, 1.0)
    else:
        adapting = not dead_zone > 0.0 or bool(outside_dead_zone(e, ed, dead_zone, axis=-1))
        if not adapting:                     # Remark 2 dead zone folded into the factor c
            rate, c, dc = np.zeros_like(raw), np.zeros_like(raw), np.zeros_like(raw)
    return dict(x=x, s=s, w=w, M=M, Y1=Y1, T=T, raw_rate=raw, rate=rate, c=c, dc=dc, adapting=adapting)


def craig_reference_signals(reg, mask, meas, qd, kp, kv, P, theta, theta_dot, raw, c, dc, w,
                            gamma_inv, j0):
    """(zd, zd', zd''_0, Psi, theta^'') of Case 3 with the link jerk j0 (see module doc).

    ``w`` = D1^^-T B^T P x, ``raw`` the unprojected rate, ``c``, ``dc`` the
    projection's factor and its theta-derivative, all from the estimator
    (:func:`adaptation_terms`): theta^'' = c raw' + dc theta^' raw.
    """
    n = reg.n
    q, qdot, qddot = meas[0], meas[1], meas[2]
    e, ed, edd = q - qd[0], qdot - qd[1], qddot - qd[2]
    jerks = j0 + np.vstack([np.zeros(n), np.eye(n)])                 # (n + 1, n)
    eddd = jerks - qd[3]
    ac, acd = qd[2] - kv * ed - kp * e, qd[3] - kv * edd - kp * ed
    acdd = qd[4] - kv * eddd - kp * edd
    P21, P22 = P[n:, :n], P[n:, n:]
    sd = P21 @ ed + P22 @ edd
    th, thd = _scatter(mask, theta), _scatter(mask, theta_dot)
    T, Td = _mass_jets(reg, q, qdot)
    M = d1_hat(T, th)
    Md = d1_hat(Td, th) + d1_hat(T, thd)
    wd = np.linalg.solve(M.T, sd - Md.T @ w)
    b = np.broadcast_to
    N = (n + 1, n)
    # Y1(q, q', q', q'') and its derivative, the jerk in the a slot (one row per jerk)
    Ym = reg.jet(np.stack([b(q, N), b(qdot, N)]), np.stack([b(qdot, N), b(qddot, N)]),
                 np.stack([b(qdot, N), b(qddot, N)]), np.stack([b(qddot, N), jerks]))
    gi = _scatter(mask, gamma_inv)
    raw_dot = -gi * (Ym[1] * w[:, None] + Ym[0] * wd[:, None])       # (n + 1, n, p)
    thdd = _scatter(mask, c) * raw_dot + _scatter(mask, dc * theta_dot * raw)
    # Y1(q, q', q', a_c) and two derivatives (q' in the v slot: C1^ q1')
    Yc = reg.jet(np.stack([b(q, N), b(qdot, N), b(qddot, N)]),
                 np.stack([b(qdot, N), b(qddot, N), jerks]),
                 np.stack([b(qdot, N), b(qddot, N), jerks]),
                 np.stack([b(ac, N), b(acd, N), acdd]))
    rows = lambda Y, t: np.einsum("...ip,...ip->...i", Y, t)        # noqa: E731
    zd = rows(Yc[0, 0], th)
    zd_dot = rows(Yc[1, 0], th) + rows(Yc[0, 0], thd)
    zd_ddot = rows(Yc[2], th) + 2.0 * rows(Yc[1], thd) + rows(Yc[0], thdd)   # (n + 1, n)
    Psi = (zd_ddot[1:] - zd_ddot[0]).T
    return zd, zd_dot, zd_ddot[0], Psi, thdd[0][mask]


def craig_regressors(reg, q, qdot, qddot, ac, acd, acdd0, backend=None):
    """Every regressor Case 3's reference needs at one sample, from one batched jet call.

    Returns a dict with T, Td (mass columns and their time derivative), Yb (the
    jerk bias regressor, as :func:`model.jerk_bias_regressor`), Y1m = Y(q, q', q', q'')
    and its derivative Y1m_d0 at link jerk j = 0, Yc = Y(q, q', q', a_c) with its
    first two derivatives at j = 0, and Yqv[k], the regressor of C(q, e_k) q', and
    Yvq[k], that of C(q, q') e_k.

    Y is linear in a and bilinear in (q', v), so the jerk enters affinely:
    dY1m/dt (j) = Y1m_d0 + sum_k j_k T[:, k] (through a' = j) and
    d2Yc/dt2 (j) = Yc_dd0 + sum_k j_k (Yqv[k] + Yvq[k] - Kv_k T[:, k]) (through
    q1'' -> j in the q' and v slots, and a_c'' = a_c''(0) - Kv j). All points
    share the configuration jet [q, q', q''] (kinematics once). ``backend``: the route
    (None: the default).
    """
    f = fast.for_regressor(reg, backend)
    if f is not None:                     # CasADi SX virtual machine (rigid/fast.py)
        return f.craig_regressors(q, qdot, qddot, ac, acd, acdd0)
    n = reg.n
    B = 3 * n + 3
    eye = np.eye(n)
    w, vv, aa = np.zeros((3, 3, B, n))
    aa[0, :n] = eye                                       # T columns (point n: gravity only)
    im, ic = n + 1, n + 2                                 # the Y1m and Yc points
    w[:2, im], vv[:2, im] = np.stack([qdot, qddot]), np.stack([qdot, qddot])
    aa[0, im] = qddot
    w[:2, ic], vv[:2, ic] = np.stack([qdot, qddot]), np.stack([qdot, qddot])
    aa[:, ic] = np.stack([ac, acd, acdd0])
    w[0, n + 3:2 * n + 3], vv[0, n + 3:2 * n + 3] = eye, qdot    # C(q, e_k) q'
    w[0, 2 * n + 3:], vv[0, 2 * n + 3:] = qdot, eye               # C(q, q') e_k
    Yj = reg.at_configuration(np.stack([q, qdot, qddot]), w, vv, aa, order=2)
    G, Gd = Yj[0, n], Yj[1, n]
    return dict(T=np.swapaxes(Yj[0, :n] - G, 0, 1), Td=np.swapaxes(Yj[1, :n] - Gd, 0, 1),
                Y1m=Yj[0, im], Y1m_d0=Yj[1, im], Yb=Yj[1, im],
                Yc=Yj[0, ic], Yc_d=Yj[1, ic], Yc_dd0=Yj[2, ic],
                Yqv=Yj[0, n + 3:2 * n + 3] - G, Yvq=Yj[0, 2 * n + 3:] - G)


def _t_times(R, x):
    """sum_k T[:, k] x_k (n, p), the regressor of D x; ``R["T_times"]`` when the regressors'
    source gives it (nlink/fused.py: Y(q, 0, 0, x) - Y(q, 0, 0, 0), fewer operations)."""
    f = R.get("T_times")
    return np.einsum("ikp,k->ip", R["T"], x) if f is None else f(x)


def _d1_hat_jet(R, th):
    """(D1^, T' theta) at fixed theta (row i: T[i] theta_i and T'[i] theta_i); ``R["D1_jet"]``
    when the regressors' source gives it (nlink/fused.py: one product per row, by D = D^T)."""
    f = R.get("D1_jet")
    return (d1_hat(R["T"], th), d1_hat(R["Td"], th)) if f is None else f(th)


def _c_rows(R, th, Dd):
    """(i, k) -> (Yqv[k] + Yvq[k])_i . theta_i = 2 C(theta_i)(q, q')[i, k] (Christoffel C);
    ``R["C_rows"]`` when the regressors' source gives it (nlink/fused.py, by D' = C + C^T
    with D' (theta_i)[i, k] = ``Dd[i, k]`` = T'[i, k] . theta_i)."""
    f = R.get("C_rows")
    if f is not None:
        return f(th, Dd)
    return np.einsum("kip,ip->ik", R["Yqv"], th) + np.einsum("kip,ip->ik", R["Yvq"], th)


def fast_craig_reference_signals(reg, mask, meas, qd, kp, kv, P, theta, theta_dot, raw, c, dc, w,
                                 gamma_inv, theta0, K0zdot, craig=None, backend=None):
    """:func:`craig_reference_signals` with j0 = the nominal jerk, fused (one regressor call).

    Returns (zd, zd', zd''_0, Psi, theta^'', j0, T, Yb); the same values to
    rounding (tests/test_nlink_case3.py). ``craig``: the regressors' source
    (default :func:`craig_regressors`; nlink/fused.py passes symbolic ones,
    and the whole function then records itself on CasADi SX; its dict may also
    give the products ``T_times``, ``D1_jet`` and ``C_rows`` that replace
    contractions of T, T', Yqv and Yvq, see :func:`_t_times`, :func:`_d1_hat_jet`,
    :func:`_c_rows`, and then need not hold those). Psi = d zd''/dj in closed form:
    Psi[i, k] = (Yqv[k] + Yvq[k] - Kv_k T[:, k])_i . theta_i
                + Yc_i . (c_i (-Gamma_i^-1) T[i, k] w_i)     (the theta^'' part).
    """
    n = len(meas[0])
    q, qdot, qddot = meas[0], meas[1], meas[2]
    e, ed, edd = q - qd[0], qdot - qd[1], qddot - qd[2]
    ac, acd = qd[2] - kv * ed - kp * e, qd[3] - kv * edd - kp * ed
    acdd0 = qd[4] + kv * qd[3] - kp * edd                  # a_c'' at j = 0
    R = (craig or (lambda *x: craig_regressors(reg, *x, backend)))(q, qdot, qddot, ac, acd, acdd0)
    T, Yb = R["T"], R["Yb"]
    j0 = model.nominal_jerk(T, Yb, theta0, 1.0, K0zdot)
    sd = P[n:, :n] @ ed + P[n:, n:] @ edd
    th, thd = _scatter(mask, theta), _scatter(mask, theta_dot)
    M, Dd = _d1_hat_jet(R, th)
    Md = Dd + d1_hat(T, thd)
    wd = _la.solve(M.T, sd - Md.T @ w)
    gi, cf = _scatter(mask, gamma_inv), _scatter(mask, c)
    Y1m_d = R["Y1m_d0"] + _t_times(R, j0)
    thdd = cf * (-gi * (Y1m_d * w[:, None] + R["Y1m"] * wd[:, None])) + _scatter(mask, dc * theta_dot * raw)
    # (A[k] . theta)_i with A[k] = Yqv[k] + Yvq[k] - Kv_k T[:, k]: T[:, k] . theta = M[:, k]
    PA = _c_rows(R, th, Dd) - kv[None, :] * M
    Yc, Yc_d = R["Yc"], R["Yc_d"]
    Psi = PA + np.einsum("ip,ikp->ik", Yc * cf * (-gi), T) * w[:, None]
    zd = np.einsum("ip,ip->i", Yc, th)
    zd_dot = np.einsum("ip,ip->i", Yc_d, th) + np.einsum("ip,ip->i", Yc, thd)
    # (Yc_dd0 + sum_k j0_k A[k]) . theta row by row = Yc_dd0 . theta + PA j0
    zd_ddot0 = (np.einsum("ip,ip->i", R["Yc_dd0"], th) + PA @ j0
                + 2.0 * np.einsum("ip,ip->i", Yc_d, thd) + np.einsum("ip,ip->i", Yc, thdd))
    return zd, zd_dot, zd_ddot0, Psi, thdd[mask], j0, T, Yb


def jerk_deviation_linear_diag(T, Yb, zdot, theta0, K0, dtheta, dK, margin=1.0, T_times=None):
    """The linearized bound with K diagonal: model.jerk_deviation_linear with K0 z' and the K
    part |D0^-1| (|z'| dK), i.e. over the whole box |theta - theta0| <= dtheta,
    |K_i - K0_i| <= dK_i, with x1 = D0^-1 K0 z', x2 = D0^-1 b0,

        sum_m |D0^-1 T_m x1| dtheta_m + sum_i |D0^-1 e_i| |z'_i| dK_i      (the K z' part)
      + sum_m |D0^-1 (Yb_m - T_m x2)| dtheta_m                             (the b part),

    times ``margin`` for the second-order rest. O(n^2 p) against the vertices' O(2^(p+n)).
    ``T_times(x)`` = sum_k T[:, k] x_k (n, p), if given, replaces the products with T
    (nlink/fused.py: one regressor point each).
    """
    return model.jerk_deviation_linear(T, Yb, K0 * zdot, theta0, dtheta, margin=margin,
                                       dKzdot=np.abs(zdot) * dK, T_times=T_times)
