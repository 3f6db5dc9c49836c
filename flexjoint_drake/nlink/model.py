"""Cases 1 (K known) and 2 (K = k I, k unknown) of Kwan & Yeung (1993) on n links: the math.

Everything here is plain float numpy on one sample (joint axis last). The
rigid dynamics come from the machine-derived base-parameter regressor of
:mod:`flexjoint_drake.rigid` (``reg(q, q', v, a) theta = D a + C(q, q') v + G``),
so nothing is typed per robot. Notation: theta_r are the *rigid* base
parameters (kg m^2, kg m, ...); Case 2 estimates theta = theta_r / k (2.13).

Equations as implemented
------------------------
Step 1 (2.14), with Lambda, K_D, Gamma diagonal::

    e1 = q1 - q1d,  v = q1d' - Lambda e1,  r = e1' + Lambda e1,  a = v' = q1d'' - Lambda e1'
    zd = Y(q1, q1', v, a) theta_hat - K_D r                              (2.14a)
    theta_hat'  = -Gamma^-1 Y^T r                                         (2.14b)
    theta_hat'' = -Gamma^-1 (Y'^T r + Y^T r')
    zd'  = Y' theta_hat + Y theta_hat' - K_D r'
    zd'' = Y'' theta_hat + 2 Y' theta_hat' + Y theta_hat'' - K_D r''

Y', Y'' are exact Taylor jets of the regressor along the trajectory
(:meth:`Regressor.jet`) with the derivative stacks q1: [q1, q1', q1''],
q1': [q1', q1'', j], v: [v, a, a'], a: [a, a', a''], where
a' = q1d''' - Lambda e1'', a'' = q1d'''' - Lambda (j - q1d'''),
r'' = (j - q1d''') + Lambda e1''; j = q1''' is the link jerk.

Jerk elimination. j is not measured. Differentiating the link equation
D q1'' + C q1' + G = k z once,

    D j = k z' - b,   b = D' q1'' + (C q1')' + G' = d/dt[Y(q1, q1', q1', q1'') theta_r] |_(q1'''=0)

and ``b`` is computed *by machine*: it is row 1 of the regressor jet with the
stacks q1: [q1, q1'], q1': [q1', q1''], v: [q1', q1''], a: [q1'', 0], times
theta_r (:func:`jerk_bias_regressor`; the a-row 1 = q1''' part is D j, left
out). The controller uses the nominal model, j0 = D0^-1 (k0 z' - b0), which
gives zd''_0. zd'' is affine in j (:func:`fast_reference_signals`):

    zd'' - zd''_0 = Psi (j - j0),    Psi = d zd'' / d j   (n x n, exact: two jet rows)

Psi is exact in closed form (:func:`reference_regressors`: Y'' is affine in j);
tests/test_nlink.py checks it, and every other output, against the step-by-step
route that evaluates the regressor jet's zd'' at j0 and at j0 + e_i.

Bound F >= |f - f0| (f - f0 = -(zd'' - zd''_0), sliding.py). Split

    j - j0 = (k D^-1 - k0 D0^-1) z'  -  (D^-1 b - D0^-1 b0)

and bound each joint's two parts by their largest magnitude over the
*vertices* of the parameter box (theta_r box x k interval; see
:class:`NLinkBox`), at the current state:

    F = |Psi| (max_c |(k_c D_c^-1 - k0 D0^-1) z'| + max_c |D_c^-1 b_c - D0^-1 b0|)

Neither bound below is a proof; ``f_bound="certified"`` (the default,
:mod:`.certified`) is: F = |Psi| (I - E_bar)^-1 L, exact in the parameters,
with the Neumann-series certificate rho(E_bar) < 1 checked at every state.
The two sampled or first-order bounds remain as the uncertified route.

``f_bound="linear"`` (NLinkGains; before "certified" the default when the vertices
are too many to use them all, e.g. chain7's 2^44) replaces the vertex maxima by the exact
maximum of their first-order change over the *whole* box
(:func:`jerk_deviation_linear`: D0^-1 times the theta-derivatives of D x and
of b, O(n^2 p)), times ``f_margin`` for the second-order rest. Measured on
+/-3 % theta boxes (random states; the sup over the box estimated from 4000
vertex and interior samples each): the sup exceeded the first-order bound by
up to 22 % (planar 2-link) and 27 % (chain7); Case 3's +/-2 % theta_r,
+/-6 % K box on chain7: 8 % (craig.jerk_deviation_linear_diag). Hence the
default margin 1.5 (tests/test_nlink_fused.py checks it on these boxes).
The vertex bound is no proof either when its vertices are sampled: on
chain7 the sup exceeded the bound of the 256 sampled vertices by up to 27 %
(median 15 %); with all vertices (2-link) it misses only interior maxima.
The second-order rest grows with the square of the box's width: widen the
margin with the box.

For n = 1 this is exactly the one-link bound |lambda th1 + k_D| (A_z |z'| +
A_g |cos q1 q1'|) of reference.py (the ratios k/I, MgL/I are monotone, so
vertices give their extremes). For n > 1 D^-1 is not monotone in theta_r,
so the vertex maximum is **not a proof** of a bound over the interior of the
box; it is a conservative sampled bound (the split into two maxima and |Psi|
summed by absolute values add margin). tests/test_nlink.py checks the
reaching condition per joint along runs with interior plants.

The switching gain per joint (the coupled inequality after (2.7) with
M = diag(|J0^-1 dJ|): J diagonal, so it decouples) is sliding.switching_gain:

    k_s,i = (Jmax_i/J0_i)(F_i + eps_i) + (dJ_i/J0_i)|f0_i| + (dk |z_i| + d_bound_i)/J0_i

Case 1 (K = diag(K_i) known, (2.3)) on the same code path
------------------------------------------------------------
theta_hat estimates the rigid theta_r itself (not theta_r / k) and

    zd = K^-1 (Y(q1, q1', v, a) theta_hat - K_D r)                       (2.3a)
    theta_hat' = -Gamma^-1 Y^T r                                          (2.3b)
    u = J0 (-f0 - k_s sat(sigma/delta)) + K z                             (2.7), K known

K^-1 is constant, so zd', zd'' and Psi are the Case 2 expressions (with
theta_hat = rigid estimate) times K^-1: :func:`fast_reference_signals` is reused
unchanged and its outputs are scaled row-wise (``zscale`` = K^-1; Case 2:
1). The jerk is j = D^-1 (K z' - b) in both cases, so the code works on
K0 z' (K0 = k0 1 in Case 2, K in Case 1) with unit stiffness in
:func:`nominal_jerk` / :func:`jerk_deviation_bound`; a Case 2 vertex k_c
enters as the ratio k_c / k0 (k_c D^-1 z' = (k_c / k0) D^-1 (k0 z')), a
Case 1 vertex has ratio 1 (only theta_r varies). k_s has dk = 0 (no K
mismatch). V (2.9a) is :func:`lyapunov_values` with k = 1 and
V' = -e1'^T K_D e1' - e1^T Lambda K_D Lambda e1 + r^T K eta (systems.NLinkMonitorLaw).
See :func:`case_stiffness`.

Remark 2 dead zone (optional, ``NLinkGains.dead_zone``)
------------------------------------------------------
With sat(sigma/delta), ||eta|| <= sqrt(n) delta/phi only, and V' = -y^T H y + r^T W eta
(y = [e1; e1'], W = K in Case 1, I in Case 2) is no longer <= 0 near y = 0. Adaptation
stops (theta_hat' = 0, hence theta_hat'' = 0) while ||y|| <= radius; the estimator
makes that test (port ``adaptation``) and the reference multiplies Gamma^-1 of
theta_hat'' by it. ``"auto"``: :func:`dead_zone_radius` (derivation there; no factor 2).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from ..config import ConfigError, check_real, check_values
from ..tracking import reference_jet, tracking_signals
from ..rigid import fast
from . import _linalg as _la
from ..rigid.base import ModelError

__all__ = ["NLinkGains", "NLinkBox", "default_gamma_inv", "DEFAULT_GAMMA_INV",
           "mass_and_bias_regressors", "mass_and_bias", "jerk_bias_regressor",
           "reference_regressors", "fast_reference_signals",
           "link_acceleration", "nominal_jerk", "case_stiffness", "jerk_deviation_bound",
           "jerk_deviation_linear", "F_BOUNDS",
           "lyapunov_values", "dead_zone_radius", "check_dead_zone", "MAX_CORNERS"]

#: Above this many box vertices, a fixed random subset of vertices is used (chain7: 2^43).
MAX_CORNERS = 256

#: Choices of NLinkGains.f_bound ("auto" is "certified", :mod:`.certified`).
F_BOUNDS = ("auto", "certified", "vertices", "linear")

#: delta = "auto" in Cases 1, 2 (the CLI's n-link boundary layer [rad/s]); Case 3's "auto" is
#: derived from the arm and the gains (:func:`.layer.choose_case3_layer`).
DEFAULT_DELTA = 0.1

#: gamma_inv = "auto" of Cases 2 and 3 (Case 1's is the mean of the known K):
#: :func:`default_gamma_inv`, the one table of the per-case defaults.
DEFAULT_GAMMA_INV = {2: 1.0, 3: 0.005}


def default_gamma_inv(case: int, K=None) -> float:
    """The default adaptation gain Gamma^-1 (one value for every adapted parameter) of ``case``.

    Case 1: the mean of the known stiffness ``K`` (required; theta_hat estimates theta_r
    itself, so mean K gives the closed loop of Case 2's 1 for K = k I, tests/test_nlink.py::
    test_case1_equals_case2_rescaled_when_k_is_known); Case 2: 1; Case 3: 0.005 (Craig's
    rate is driven by w = D1_hat^-T B^T P x, about K D^-1 times Case 2's r, so 1 would be
    ~100x too fast on the planar arm; see :mod:`flexjoint_drake.simulate_arm`). The one
    place of these defaults: ``NLinkGains(gamma_inv="auto")`` and ``simulate``'s
    ``--gamma-inv`` default both resolve here.
    """
    if case == 1:
        if K is None:
            raise ConfigError("gamma_inv 'auto' in Case 1 is the mean of the known stiffness K: "
                              "give K (NLinkGains.resolved(n, p, K=...)) or a number")
        return float(np.mean(check_values("K (known stiffness)", np.ravel(K), None, "positive",
                                         scalar=False)))
    if case not in DEFAULT_GAMMA_INV:
        raise ConfigError(f"case must be 1 (K known), 2 (K = k I, k unknown) or 3 (K diagonal, "
                          f"unknown), got {case!r}")
    return DEFAULT_GAMMA_INV[case]


@dataclass(frozen=True)
class NLinkGains:
    """Design gains of the n-link Case 2 controller; scalars apply to every joint.

    ``lam``, ``k_D``, ``phi``, ``delta``, ``eps``: per joint (n); ``gamma_inv``:
    per base parameter (p), a scalar, or "auto" (the default): the CLI's per-case default,
    :func:`default_gamma_inv` (Case 1: mean of the known K, the closed loop of Case 2's
    value for K = k I; Case 2: 1; Case 3: 0.005, since Craig's rate, driven by
    w = D1_hat^-T B^T P x ~ K D^-1 times Case 2's r, would be ~100x too fast with 1 on the
    planar arm; with 1, 32 of 100 sampled 2-link Case 3 arms diverged at the 0.5 ms fixed
    step, none with 0.005, benchmarks/README.md). The diagram builder resolves it (Case 1
    with the nominal arm's K, the known one); runs record the number; ``switching``: "sat"
    or "sign";
    ``case``: 1 (K known, (2.3): theta = theta_r, zd = K^-1 (...)), 2
    (K = k I, k unknown, (2.14): theta = theta_r / k) or 3 (K diagonal
    unknown, Craig's law (2.16)-(2.23), see :mod:`.case3`).
    Case 3 only: ``kp``, ``kv`` (per joint; default lambda^2 and 2 lambda,
    critical damping of e1'' + Kv e1' + Kp e1 = 0), ``Q`` (> 0: a scalar,
    2n diagonal entries or a 2n x 2n SPD matrix; default 1, P then solves
    A^T P + P A = -Q), ``projection`` (keep theta_hat in the box, default True).
    ``f_bound``: how F >= |f - f0| is bounded over the box (module
    doc, "Bound F"): "certified" (proven over the whole box at every state,
    :mod:`.certified`; a box it cannot certify is refused with a ConfigError),
    "auto" (the default: "certified"), or, uncertified (the ``--uncertified``
    route; the builder warns), "vertices" (the largest deviation over the box's
    vertices) or "linear" (first order over the whole box, times ``f_margin``
    >= 1, default 1.5; O(n^2 p) a call).
    ``delta`` may be "auto" (the default): :data:`DEFAULT_DELTA` in Cases 1, 2; in Case 3
    the builder derives it per joint from the arm, the box and the gains
    (:func:`.layer.choose_case3_layer`: half the widest delta for which the layer's own
    loop is stable, at most 0.1) and checks a given one (a warning where it is too wide).
    ``dead_zone`` (Remark 2, every case): 0 (off, the default), a radius > 0,
    or "auto": adaptation stops while ||[e1; e1']|| <= radius; "auto" is
    :func:`dead_zone_radius` (Cases 1, 2) or :func:`.craig.dead_zone_radius`
    (Case 3), computed by the diagram builder.
    Call :meth:`resolved` to get validated arrays for an arm.
    """

    lam: object = 1.0
    k_D: object = 10.0
    gamma_inv: object = "auto"
    phi: object = 25.0
    delta: object = "auto"
    eps: object = 10.0
    switching: str = "sat"
    case: int = 2
    kp: object = None
    kv: object = None
    Q: object = 1.0
    projection: bool = True
    dead_zone: object = 0.0
    f_bound: str = "auto"
    f_margin: float = 1.5

    def resolved_gamma_inv(self, K=None):
        """``gamma_inv`` with "auto" replaced by :func:`default_gamma_inv` (``K``: Case 1's
        known stiffness); a number or sequence unchanged (checked by :meth:`resolved`)."""
        gi = self.gamma_inv
        if isinstance(gi, str):
            if gi != "auto":
                raise ConfigError(f"gamma_inv must be a positive number, one per base parameter "
                                  f"or 'auto' (the case's default), got {gi!r}")
            return default_gamma_inv(self.case, K)
        return gi

    def resolved(self, n: int, p: int, K=None) -> dict:
        """Validated per-joint arrays; ``p``: number of adapted parameters (Case 3: active blocks);
        ``K``: the known stiffness (n), needed by Case 1's ``gamma_inv="auto"``."""
        if self.switching not in ("sat", "sign"):
            raise ConfigError(f"switching must be 'sat' or 'sign', got {self.switching!r}")
        if self.case not in (1, 2, 3):
            raise ConfigError(f"case must be 1 (K known), 2 (K = k I, k unknown) or 3 (K diagonal, "
                              f"unknown), got {self.case!r}")
        delta = self.delta
        if isinstance(delta, str):
            if delta != "auto":
                raise ConfigError(f"gain delta must be a number, one per joint or 'auto', "
                                  f"got {delta!r}")
            # Cases 1, 2: the CLI's 0.1; Case 3: derived by the diagram builder (.layer)
            delta = DEFAULT_DELTA if self.case != 3 else 1.0
        out = {k: check_values(f"gain {k}", delta if k == "delta" else getattr(self, k), n,
                               "positive") for k in ("lam", "k_D", "phi", "delta", "eps")}
        if isinstance(self.delta, str) and self.case == 3:
            out["delta"] = "auto"     # build_nlink_diagram: layer.choose_case3_layer
        if self.case == 3:
            kp = out["lam"] ** 2 if self.kp is None else self.kp
            kv = 2.0 * out["lam"] if self.kv is None else self.kv
            out["kp"] = check_values("gain kp", kp, n, "positive")
            out["kv"] = check_values("gain kv", kv, n, "positive")
            Q = np.array(self.Q, dtype=float)
            if Q.ndim == 0 or Q.ndim == 1:
                Q = np.diag(check_values("gain Q", Q, 2 * n, "positive"))
            if Q.shape != (2 * n, 2 * n) or not np.all(np.isfinite(Q)) or not np.allclose(Q, Q.T) \
                    or np.linalg.eigvalsh(0.5 * (Q + Q.T)).min() <= 0.0:
                raise ConfigError(f"gain Q must be a positive scalar, {2 * n} positive entries or a "
                                  f"{2 * n} x {2 * n} symmetric positive definite matrix")
            out["Q"] = 0.5 * (Q + Q.T)
            out["projection"] = bool(self.projection)
        out["gamma_inv"] = check_values("gamma_inv", self.resolved_gamma_inv(K), p, "positive",
                                        each="base parameter")
        out["dead_zone"] = check_dead_zone(self.dead_zone)
        if self.f_bound not in F_BOUNDS:
            raise ConfigError(f"f_bound must be one of {F_BOUNDS}, got {self.f_bound!r}")
        out["f_bound"] = self.f_bound
        out["f_margin"] = check_real("f_margin", self.f_margin, "at_least_one")
        return out


def check_dead_zone(value):
    """``value`` as a float radius >= 0 (0: off) or the string "auto"; ConfigError naming dead_zone."""
    if isinstance(value, str):
        if value == "auto":
            return value
        raise ConfigError(f"dead_zone must be 0 (off), a radius > 0 or 'auto', got {value!r}")
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"dead_zone must be 0 (off), a radius > 0 or 'auto', got {value!r}")
    if not (np.isfinite(value) and value >= 0.0):
        raise ConfigError(f"dead_zone must be finite and >= 0 (0: off) or 'auto', got {value!r}")
    return float(value)


def dead_zone_radius(lam, k_D, delta, phi, W=None) -> float:
    """Remark 2 for n links: the radius of ||y||, y = [e1; e1'], outside which V' <= 0 (Cases 1, 2).

    ``lam``, ``k_D``, ``delta``, ``phi``: per joint (n); ``W`` (n): the diagonal
    of the boundary-layer coupling, Case 1 the known K, Case 2 None (= 1).

        R = lmax(W) p sqrt(n) (delta/phi) / lmin(H),   p = ||[Lambda I]||_2 = max_i sqrt(1 + lambda_i^2)
        H = diag(Lambda K_D Lambda, K_D),  lmin(H) = min_i k_D,i min(lambda_i^2, 1),
        delta = max delta_i, phi = min phi_i  (2.11b)

    Derivation. With sat(sigma/delta), sigma stays in the layer |sigma_i| <= delta_i
    (after the reaching phase), so eta_i' + phi_i eta_i = sigma_i gives
    |eta_i| <= e^(-phi_i t) |eta_i(0)| + delta_i/phi_i, i.e. (transient gone, or
    eta(0) = 0 as the paper sets) ||eta|| <= sqrt(n) delta/phi (2.11b). Along the
    plant (systems.NLinkMonitorLaw, Case 2 with V divided by k),

        V' = -y^T H y + r^T W eta,   r = e1' + Lambda e1 = [Lambda I] y,   W = K (Case 1), I (Case 2)

    and Cauchy-Schwarz with ||W r|| <= lmax(W) ||r|| <= lmax(W) p ||y|| gives

        V' <= -lmin(H) ||y||^2 + lmax(W) p ||y|| ||eta||
            = -lmin(H) ||y|| (||y|| - lmax(W) p ||eta|| / lmin(H)),

    which is <= 0 as soon as ||y|| >= R. The factor 2 in the OCR text of
    Remark 2 ("(2m,x(K) p sqrt(n) delta/phi)/Amin(H)") is the OCR of the
    symbol lambda (lambda_max(K)): the same glyph "2m,~(K)" stands for
    lambda_max(K) in the inequality line just above, where a factor 2 cannot
    come from Cauchy-Schwarz. The derivation has no 2 (n = 1, Case 2: the
    one-link estimator.dead_zone_radius, sqrt(1 + lambda^2) (delta/phi)/lmin(H)).

    R is sharp (some y with ||y|| slightly below R and some admissible eta give
    V' > 0) only when one joint attains lmin(H) and lmax(W) p with the same
    direction, i.e. lambda_i = 1 there (then y_i ~ [1, 1] is both H's and
    [Lambda I]'s extreme direction). Otherwise it is conservative: for
    uniform lambda = 2 it is 1.81x the sharp radius e max_u ||W [Lambda I] u|| /
    u^T H u (||u|| = 1, e = sqrt(n) delta/phi), measured by optimisation in
    tests/test_nlink_dead_zone.py. The guarantee needs the bound on eta, so it
    holds only after the reaching phase and the transient of eta.
    """
    lam, k_D, delta, phi = (np.asarray(x, float) for x in (lam, k_D, delta, phi))
    n = len(lam)
    W = np.ones(n) if W is None else np.asarray(W, float)
    lmin_H = float(np.min(k_D * np.minimum(lam ** 2, 1.0)))
    p = float(np.sqrt(1.0 + np.max(lam ** 2)))
    eta_bound = np.sqrt(n) * np.max(delta) / np.min(phi)
    return float(np.max(np.abs(W)) * p * eta_bound / lmin_H)


@dataclass(frozen=True, eq=False)
class NLinkBox:
    """Known parameter bounds (Assumption 1) for Case 2 and the nominal model.

    ``theta0`` (p) nominal rigid base parameters with elementwise bounds
    ``theta_lower`` <= theta0 <= ``theta_upper``; motor inertias J0 (n) in
    [J_lower, J_upper]; stiffness k0 in [k_lower, k_upper] (K = k I).
    The box is on the base parameters (not on masses and lengths): make it
    small enough that D stays positive definite at every vertex.
    """

    theta0: np.ndarray
    theta_lower: np.ndarray
    theta_upper: np.ndarray
    J0: np.ndarray
    J_lower: np.ndarray
    J_upper: np.ndarray
    k0: float
    k_lower: float
    k_upper: float

    def __post_init__(self):
        p = np.asarray(self.theta0).shape[-1:]
        for name in ("theta0", "theta_lower", "theta_upper"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != p:
                raise ConfigError(f"{name} must have {p[0]} entries, got shape {arr.shape}")
            object.__setattr__(self, name, arr)
        n = np.asarray(self.J0).shape
        for name in ("J0", "J_lower", "J_upper"):
            object.__setattr__(self, name, check_values(name, getattr(self, name), n[0], "positive"))
        if not np.all((self.theta_lower <= self.theta0) & (self.theta0 <= self.theta_upper)):
            raise ConfigError("theta box does not contain theta0")
        if not np.all((self.J_lower <= self.J0) & (self.J0 <= self.J_upper)):
            raise ConfigError("J box does not contain J0")
        if not 0.0 < self.k_lower <= self.k0 <= self.k_upper:
            raise ConfigError(f"need 0 < k_lower <= k0 <= k_upper, got {self.k_lower}, "
                              f"{self.k0}, {self.k_upper}")

    @classmethod
    def around(cls, theta0, J0, k0, theta_rel=0.1, J_rel=0.1, k_rel=0.5):
        """theta0 (1 +/- theta_rel), J0 (1 +/- J_rel), k0 (1 +/- k_rel) (relative widths)."""
        theta0, J0 = np.asarray(theta0, float), np.asarray(J0, float)
        w = np.abs(theta0) * theta_rel
        return cls(theta0, theta0 - w, theta0 + w, J0, J0 * (1 - J_rel), J0 * (1 + J_rel),
                   float(k0), k0 * (1 - k_rel), k0 * (1 + k_rel))

    @property
    def n(self) -> int:
        return len(self.J0)

    @property
    def p(self) -> int:
        return len(self.theta0)

    def contains(self, theta_r, J, k, rtol=1e-12) -> list[str]:
        """Names of the true parameters outside the box (empty if inside)."""
        out = []
        for name, x, lo, hi in (("theta_r", theta_r, self.theta_lower, self.theta_upper),
                                ("J", J, self.J_lower, self.J_upper),
                                ("k", k, self.k_lower, self.k_upper)):
            x, lo, hi = (np.atleast_1d(np.asarray(y, float)) for y in (x, lo, hi))
            tol = rtol * np.maximum(1.0, np.maximum(abs(lo), abs(hi)))
            for i in np.flatnonzero((x < lo - tol) | (x > hi + tol)):
                out.append(f"{name}[{i}] = {x[i]:.6g} not in [{lo[i]:.6g}, {hi[i]:.6g}]")
        return out

    def corners(self, max_corners: int = MAX_CORNERS, seed: int = 0):
        """Vertices (theta_r (m, p), k (m,), exhaustive) of the theta_r x k box.

        Parameters of zero width are held. With more than ``max_corners``
        vertices, a fixed random subset of that many vertices (plus the two
        with all-lower and all-upper values) is returned: then the bound is
        sampled, not a vertex maximum (``exhaustive`` is False).
        """
        pts, exhaustive = box_vertices(np.append(self.theta_lower, self.k_lower),
                                       np.append(self.theta_upper, self.k_upper), max_corners, seed)
        return pts[:, :-1], pts[:, -1], exhaustive


def box_vertices(lo, hi, max_corners: int = MAX_CORNERS, seed: int = 0):
    """(vertices (m, len(lo)), exhaustive) of the box [lo, hi]; zero-width entries are held.

    With more than ``max_corners`` vertices: a fixed random subset of that
    many (plus the all-lower and all-upper ones), ``exhaustive`` False.
    """
    free = np.flatnonzero(hi - lo > 1e-12 * np.maximum(1.0, np.abs(hi)))
    if 2 ** len(free) <= max_corners:
        picks = np.array(list(itertools.product((0, 1), repeat=len(free))), dtype=bool)
        exhaustive = True
    else:
        rng = np.random.default_rng(seed)
        picks = rng.integers(0, 2, (max_corners - 2, len(free))).astype(bool)
        picks = np.vstack([np.zeros(len(free), bool), np.ones(len(free), bool), picks])
        exhaustive = False
    pts = np.tile(lo, (len(picks), 1))
    pts[:, free] = np.where(picks, hi[free], lo[free])
    return pts, exhaustive


# ---- rigid model pieces, linear in theta_r --------------------------------------------
def mass_and_bias_regressors(reg, q, qdot, backend=None):
    """(T, Yg, Yh): D(theta)[i, k] = T[i, k] . theta, G = Yg theta, C(q, q') q' + G = Yh theta.

    One batched regressor call at the one configuration q (kinematics shared):
    Y(q, 0, 0, 0) (gravity), Y(q, 0, 0, e_k) - that (column k of D), Y(q, q', q', 0) (bias).
    ``backend``: the route (:func:`~flexjoint_drake.rigid.fast.for_regressor`; None: the
    default), as for every function here that takes it.
    """
    f = fast.for_regressor(reg, backend)
    if f is not None:
        return f.mass_and_bias_regressors(q, qdot)
    n = reg.n
    zero = np.zeros(n)
    w = np.vstack([np.zeros((n + 1, n)), qdot])
    a = np.vstack([zero, np.eye(n), zero])
    Y = reg.at_configuration(q, w, w, a)         # (n + 2, n, p)
    T = np.swapaxes(Y[1:n + 1] - Y[0], 0, 1)     # T[i, k] = column k's row i
    return T, Y[0], Y[n + 1]


def mass_and_bias(reg, q, qdot, theta_r, backend=None):
    """(D, C(q, q') q' + G) for parameters theta_r: the plant's products, without forming Y."""
    f = fast.for_regressor(reg, backend)
    if f is not None:
        return f.mass_and_bias(q, qdot, theta_r)
    n = reg.n
    w = np.vstack([np.zeros((n + 1, n)), qdot])
    a = np.vstack([np.zeros(n), np.eye(n), np.zeros(n)])
    tau = reg.times_at_configuration(q, w, w, a, theta_r)   # (n + 2, n)
    return (tau[1:n + 1] - tau[0]).T, tau[n + 1]


def jerk_bias_regressor(reg, q, qdot, qddot):
    """Yb with Yb theta_r = b = D' q'' + (C q')' + G' (the jerk-free part of d/dt (D q'' + Cq' + G))."""
    zero = np.zeros_like(q)
    jet = reg.jet(np.stack([q, qdot]), np.stack([qdot, qddot]), np.stack([qdot, qddot]),
                  np.stack([qddot, zero]))
    return jet[1]


def link_acceleration(T, Yh, theta_r, k, z):
    """q1'' = D^-1 (k z - C q1' - G) for rigid parameters theta_r."""
    return np.linalg.solve(T @ theta_r, k * z - Yh @ theta_r)


def _rows_times(x, M):
    """x @ M.T for x (..., p), M (..., k, p) (leading axes broadcast): the same sums as
    einsum, as a stack of vector products.

    Not one matrix product: for chain7's 257 vertices (257 x 43 times 43 x 49) that
    is a gemm, which multithreaded OpenBLAS runs on its threads; woken between the
    Python calls of a simulation it costs ~1 ms, against ~0.07 ms for the stack of
    row products (measured, 2 shared cores); einsum costs ~0.14-0.5 ms.
    """
    return np.matmul(x[..., None, :], np.swapaxes(M, -1, -2))[..., 0, :]


def nominal_jerk(T, Yb, theta_r, k, zdot):
    """j = D^-1 (k z' - b) for parameters (theta_r, k); batches of theta_r (m, p), k (m,) allowed.

    States may be batched too: T (..., n, n, p), Yb (..., n, p), zdot (..., n) broadcast
    against theta_r (..., p) and k (...) (uncertainty.py's corners x states: theta_r
    (m, 1, p), k = 1 with zdot = K z' (m, S, n) for a K per joint).
    """
    theta_r = np.asarray(theta_r)
    n = T.shape[-3]
    D = _rows_times(theta_r, T.reshape(T.shape[:-3] + (n * n, -1)))
    D = D.reshape(D.shape[:-1] + (n, n))
    rhs = np.asarray(k)[..., None] * zdot - _rows_times(theta_r, Yb)
    return _la.solve(D, rhs[..., None])[..., 0]


def jerk_deviation_bound(T, Yb, zdot, theta0, K0, corners):
    """Per joint: max_c |(D_c^-1 K_c - D0^-1 K0) z'| + max_c |D_c^-1 b_c - D0^-1 b0| (module doc).

    ``K0`` a scalar or one stiffness per joint (n); ``corners`` = (theta_c (m, p), K_c):
    K_c (m,) one scalar per vertex (Cases 1 and 2: called with z' = K0 z', K0 = 1 and
    K_c = k_c / k0) or (m, n) per joint (Case 3's diagonal K, craig.py). Runs on floats and
    on object arrays of SX (nlink/fused.py records it). D and b by :func:`_rows_times`, as
    :func:`nominal_jerk` (Case 3 used einsum before: the same sums to rounding).
    """
    theta_c, K_c = corners
    th = np.vstack([theta0, theta_c])
    n = T.shape[0]
    K_c = np.asarray(K_c)
    K = (np.append(K0, K_c)[:, None] if K_c.ndim == 1
         else np.vstack([np.broadcast_to(K0, K_c.shape[1:]), K_c]))
    D = _rows_times(th, T.reshape(n * n, -1)).reshape(-1, n, n)
    rhs = np.stack([K * zdot, _rows_times(th, Yb)], -1)
    sol = _la.solve(D, rhs)                      # (m+1, n, 2): D^-1 K z', D^-1 b
    dev = np.abs(sol[1:] - sol[0])
    return _la.amax(dev[..., 0], 0) + _la.amax(dev[..., 1], 0)


def jerk_deviation_linear(T, Yb, Kzdot, theta0, dtheta, dk=0.0, margin=1.0, dKzdot=None,
                          T_times=None, D0=None):
    """The linearized bound: ``margin`` (first-order change of x1 and of x2 over the box).

    x1 = D0^-1 K0 z' and x2 = D0^-1 b0 (b0 = Yb theta0) are the two parts of the
    nominal jerk (j0 = x1 - x2; ``Kzdot`` = K0 z'). Over the whole box
    |theta - theta0| <= dtheta and the stiffness box, their first-order change is exactly
    bounded by

        |d(D^-1 K z')| <= sum_m |D0^-1 T_m x1| dtheta_m + (K part),
        |d(D^-1 b)|    <= sum_m |D0^-1 (Yb_m - T_m x2)| dtheta_m,

    (T_m x = d(D x)/d theta_m, Yb_m = column m of Yb). K part: Cases 1 and 2 (K = k K0,
    ``dk`` >= |k/k0 - 1|, Case 1: 0) dk |x1|; Case 3 (K diagonal, ``dKzdot`` = |z'| dK (n),
    then ``dk`` is unused) sum_i |D0^-1 e_i| |z'_i| dK_i = |D0^-1| dKzdot
    (craig.jerk_deviation_linear_diag). The second-order rest is left to ``margin``
    (module doc, "Bound F"). Cost O(n^2 p), against O(2^p n^2 p) for the vertices: the
    bound for arms with many parameters.

    Runs on floats and on object arrays of SX (nlink/fused.py records it; pass ``dk`` and
    ``margin`` as (1,) arrays there: not SX * array). ``T_times(x)`` = sum_k T[:, k] x_k
    (n, p) and ``D0`` (n, n), if given, replace the products with T (fused.py: one
    regressor point each; then ``T`` may be None). Case 3 (``dKzdot``) needs D0^-1 itself
    and multiplies by it; otherwise it solves with D0 (numpy's LU, CasADi's QR). These are
    the operations of the copies this replaced (here, craig's _diag and fused.py's Case 2
    recording), but for D0 = :func:`_rows_times` as in :func:`nominal_jerk` (was T @ theta0
    here) and, in fused.py's Case 2, the sum's order (was dk |x1| first, then
    (|L_m| + |L_p+m|) dtheta_m per m): the same values to rounding (~1e-15 relative).
    """
    n = len(Kzdot)
    if D0 is None:
        D0 = _rows_times(theta0, T.reshape(n * n, -1)).reshape(n, n)   # as nominal_jerk
    if dKzdot is None:
        solve = lambda B: _la.solve(D0, B)                         # noqa: E731
    else:
        D0inv = _la.inv(D0)
        solve = lambda B: D0inv @ B                                # noqa: E731
    x = solve(np.stack([Kzdot, Yb @ theta0], -1))                  # (n, 2)
    if T_times is None:
        Tx = np.einsum("ijm,jc->cim", T, x)                        # (2, n, p)
    else:
        Tx = np.stack([T_times(x[:, 0]), T_times(x[:, 1])])
    L = solve(np.concatenate([-Tx[0], Yb - Tx[1]], 1))             # (n, 2p)
    K_part = dk * np.abs(x[:, 0]) if dKzdot is None else np.abs(D0inv) @ dKzdot
    return margin * (np.abs(L) @ np.concatenate([dtheta, dtheta]) + K_part)


def reference_regressors(reg, q, qdot, qddot, v, a, adot, addot0, backend=None):
    """Every regressor the reference needs at one sample, from one batched jet call.

    Returns (T, Yg, Yb, Y, Yd, Ydd0, Yq): T, Yg as :func:`mass_and_bias_regressors`;
    Yb as :func:`jerk_bias_regressor`; Y, Y', Y'' of the Step 1 trajectory
    at link jerk j = 0 (a'' = ``addot0``);
    Yq (n, n, p) with Yq[i] = Y(q, e_i, v, 0) - Yg, the regressor of C(q, e_i) v.

    Y'' is affine in j, which enters only through the jerk row of q1' and through
    a'' = addot0 - Lambda j: Y''(j) = Ydd0 + sum_i j_i (Yq[i] - lambda_i T[:, i])
    (Y is linear in a and bilinear in (q', v)), so one jet at j = 0 and the
    plain points Yq replace n + 1 jets (one per jerk j0, j0 + e_i). All
    points share the configuration jet [q, q', q''] (kinematics once); a plain
    point is a jet with constant rows, whose row 0 is the plain Y.
    """
    f = fast.for_regressor(reg, backend)
    if f is not None:                     # CasADi SX virtual machine (rigid/fast.py)
        return f.reference_regressors(q, qdot, qddot, v, a, adot, addot0)
    n = reg.n
    B = 2 * n + 3
    eye = np.eye(n)
    w, vv, aa = np.zeros((3, 3, B, n))
    aa[0, 1:n + 1] = eye                                  # T columns
    w[0, n + 1:2 * n + 1] = eye                           # C(q, e_i) v
    vv[0, n + 1:2 * n + 1] = v
    w[:2, 2 * n + 1:] = np.stack([qdot, qddot])[:, None]  # the Yb point and the Step 1 point
    vv[:2, 2 * n + 1] = np.stack([qdot, qddot])
    aa[0, 2 * n + 1] = qddot
    vv[:, 2 * n + 2] = np.stack([v, a, adot])
    aa[:, 2 * n + 2] = np.stack([a, adot, addot0])
    Yj = reg.at_configuration(np.stack([q, qdot, qddot]), w, vv, aa, order=2)
    Y0 = Yj[0]
    Yg = Y0[0]
    T = np.swapaxes(Y0[1:n + 1] - Yg, 0, 1)
    Yq = Y0[n + 1:2 * n + 1] - Yg
    return T, Yg, Yj[1, 2 * n + 1], Y0[2 * n + 2], Yj[1, 2 * n + 2], Yj[2, 2 * n + 2], Yq


def fast_reference_signals(reg, meas, qd, lam, k_D, gamma_inv, theta_hat, theta_hat_dot, theta0,
                           Kzdot, backend=None):
    """(zd, zd', zd''_0, Psi) of Step 1 (:func:`~flexjoint_drake.tracking.reference_jet`) with
    j0 = :func:`nominal_jerk` (T, Yb, theta0, 1, Kzdot), fused.

    Returns (zd, zd', zd''_0, Psi, theta_hat'', j0, T, Yb) from one regressor
    call (:func:`reference_regressors`); the same values to rounding
    (tests/test_nlink.py). Psi = d zd''/d j has columns
    Yq[i] theta_hat - lambda_i D_hat[:, i] - K_D e_i, D_hat = T theta_hat.
    """
    q, qdot, qddot = meas[0], meas[1], meas[2]
    e1, e1dot, e1ddot, r, rdot, v, a, adot = tracking_signals(q, qdot, qddot, qd, lam)
    addot0 = qd[4] + lam * qd[3]                   # a'' at j = 0
    T, _, Yb, Y, Yd, Ydd0, Yq = reference_regressors(reg, q, qdot, qddot, v, a, adot, addot0, backend)
    j0 = nominal_jerk(T, Yb, theta0, 1.0, Kzdot)
    theta_hat_ddot = -gamma_inv * (Yd.T @ r + Y.T @ rdot)
    PsiY = (Yq @ theta_hat).T - (T @ theta_hat) * lam[None, :]   # d (Y'' theta_hat) / d j
    zd, zd_dot, zd_ddot0 = reference_jet(
        Y @ theta_hat, Yd @ theta_hat + Y @ theta_hat_dot,
        Ydd0 @ theta_hat + PsiY @ j0 + 2.0 * Yd @ theta_hat_dot + Y @ theta_hat_ddot,
        k_D, lam, r, rdot, e1ddot, j0 - qd[3])
    return zd, zd_dot, zd_ddot0, PsiY - np.diag(k_D), theta_hat_ddot, j0, T, Yb


def lyapunov_values(Dr, YTr, theta_r, k, w, e1, e1dot, r, eta, theta_hat, theta_hat_dot, lam, k_D,
                    gamma_inv):
    """[V, V', r^T W eta] of Cases 1 and 2 (systems.NLinkMonitorLaw has the derivation).

    V  = 1/2 r^T (D/k) r + e1^T Lambda K_D e1 + 1/2 th~^T Gamma th~,  th~ = theta_hat - theta_r/k
    V' = -e1'^T K_D e1' - e1^T Lambda K_D Lambda e1 + r^T W eta + th~^T (Gamma theta_hat' + Y^T r)

    Case 2 (2.9 divided by k): ``k`` the true k, W = I (``w`` ones); Case 1 (2.9a,
    P = 2 Lambda K_D): k = 1, W = K (``w`` the known K). ``Dr`` = D(q1) r and ``YTr`` =
    Y(q1, q1', v, a)^T r are the two regressor products (numpy, or recorded symbols:
    nlink/fused.py records this function itself). The last term is 0 while the law
    (2.14b)/(2.3b) runs, not in the dead zone (theta_hat' = 0 there).
    """
    tt = theta_hat - theta_r / k
    V = 0.5 * (r @ Dr) / k + e1 @ (lam * k_D * e1) + 0.5 * tt @ (tt / gamma_inv)
    r_eta = r @ (w * eta)
    frozen = tt @ (theta_hat_dot / gamma_inv + YTr)
    V_dot = -e1dot @ (k_D * e1dot) - e1 @ (lam * k_D * lam * e1) + r_eta + frozen
    return V, V_dot, r_eta


def case_stiffness(case, box, K, n):
    """(K0 (n), zscale (n), box for the vertices) of Case 1 or 2 (see module doc, "Case 1").

    Case 2: K0 = k0 (box nominal), zscale = 1, the box as given. Case 1: K0 = ``K``
    (known, required), zscale = K^-1, the box with its k interval collapsed to k0
    (its k fields are otherwise ignored).
    """
    if case == 2:
        return np.full(n, float(box.k0)), np.ones(n), box
    if case != 1:
        raise ConfigError(f"case must be 1 or 2, got {case!r}")
    if K is None:
        raise ModelError("Case 1 needs the known stiffness K (n entries)")
    K = check_values("K (known stiffness)", K, n, "positive", error=ModelError)
    return K, 1.0 / K, dataclasses.replace(box, k_lower=box.k0, k_upper=box.k0)


def check_joint_vector(name, x, n):
    """``x`` as a float array of n finite entries, or a ModelError naming it."""
    return check_values(name, x, n, scalar=False, error=ModelError)
