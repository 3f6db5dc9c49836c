"""Case 3's boundary-layer width delta from the arm and the gains: the layer's own loop.

Inside the boundary layer (|sigma_i| <= delta_i) sat(sigma/delta) is linear, and the sliding
law is a loop of finite gain, not the reaching condition: the width delta_i sets that gain,
k_s/delta_i. :func:`layer_stability_limit` gives, per joint, the widest delta for which this
loop is stable for every arm of the box; :func:`choose_case3_layer` picks the default delta
from it (:data:`LAYER_SAFETY` of that limit, at most the CLI's 0.1) and checks a given one
(a RuntimeWarning above the limit). The diagram builder does both (Case 3, sat): NLinkGains'
delta "auto" (the default, and the CLI's without --boundary-layer) is derived, a given one
checked; the run's record holds the choice (``boundary_layer``).

Derivation (joint i, near rest, where the loop's frozen-time Jacobian is that of the error
coordinates; along a moving reference it is not, see below). The motor side is
J z'' = u - K z - J q1'' (z = q2 - q1) with u = K0 z + J0 (-f0 - k_s sigma/delta), and
f0 = phi eta' - q1'' - zd''_0 contains the measured link acceleration q1''. With
sigma = eta' + phi eta:

    sigma' = -(J0/J)(k_s/delta) sigma + (1 - J0/J)(phi eta' - q1'') - (K - K0)/J eta
             + D1^ Kv (e1''' - (J0/J) e1'''_0) + (forcing, terms with speeds),

the motor's feed-forward -J0 q1'' covers J q1'' only to (1 - J0/J). The link side, from
D1 q1'' + C1 q1' + G1 = z = zd + eta and (2.16): e1'' + Kv e1' + Kp e1 = A eta + (forcing),
A = D1^-1 = D^-1 K (the link's acceleration per unit spring deflection), and
e1''' ~ A eta' + ..., D1^ A ~ 1. With eps_J = 1 - J0/J, c_K = (K - K0)/J, b = (J0/J) k_s/delta
and only joint i's diagonal A = A_ii (the coupling through A's off-diagonal entries and the
terms with speeds dropped; the measurements below show what that costs), the state [e1, e1', eta, sigma] obeys

    e1'    = e1'
    e1''   = -Kp e1 - Kv e1' + A eta
    eta'   = sigma - phi eta
    sigma' = eps_J Kp e1 + eps_J Kv e1' - (eps_J A + c_K + eps_J (phi + Kv) phi) eta
             - (b - eps_J (phi + Kv)) sigma.

For eps_J = c_K = 0 (the nominal arm) the modes are -phi, -b and those of s^2 + Kv s + Kp:
stable at every delta. A motor lighter than its nominal value (J < J0, eps_J < 0) feeds
back -eps_J q1'' = |eps_J| A eta (positive feedback through the link's acceleration): the
(eta, sigma) pair, (s + phi)(s + b) + eps_J A s^2/(s^2 + Kv s + Kp) = 0 at high frequency,
loses stability once |eps_J| A exceeds ~ phi b = phi (J0/J) k_s/delta, so the widest stable
delta falls like 1/(|eps_J| A_ii): large A_ii (light distal links with stiff joints) needs a
thin layer. k_s >= (Jmax/J0)(F + eps) >= (Jmax/J0) eps (sliding.switching_gain), and a
larger k_s only raises b, so the limit is taken at that floor. The box enters at its
corners: J at J_lower and J_upper, K at K_lower and K_upper, A_ii at the ends of its range
over q and the box (:func:`d1_inverse_diagonal_range`: D1^-1 of the box's D1 = K^-1 D at
sampled q and box points; sampled, not proven).

Measured on chain7 (K = 500, Case 3, the README's chain7 gains Kp 100, Kv 20, box
mass=0.02,inertia=0.02,J=0.05,K=0.05; ``python tests/measure_case3_layer.py modes``): the
model with an arm's own J_7, K_7 and A_77 (at q = 0) against the whole loop's finite-difference
Jacobian at the rest start (:func:`.step.closed_loop_eigenvalues` at t = 0), delta_7 varied,
the other joints at 0.1. Random arm 0 of tests/test_chain7_reaching.py (J_7 = 0.968 J0):
model / loop +20.9 +/- 5.3i / +21.2 +/- 10.2i at 0.1, +6.9 +/- 21.9i / +8.0 +/- 22.7i at 0.05,
-2.4 +/- 22.7i / stable at 0.03. The J-low arm (every J = 0.95 J0, the box's corner): +63.4 /
+61.6 at 0.1, +6.7 +/- 23.0i / +6.2 +/- 22.9i at 0.03, +2.8 / +2.6 at 0.025, -1.4 / stable at
0.02; its model limit 0.0216 against the loop's threshold in (0.020, 0.025). In the runs
(``runs``) joint 7 alone decides: 0.1 except joint 7 at 0.01 tracks, 0.01 except joint 7 at
0.1 diverges, and delta_7 = 0.04 diverges the J-low arm (0.62 s).

Why the linearization along the reference is no criterion: :func:`.step.closed_loop_eigenvalues`
at states t > 0 of the moving reference gives Re lambda = +26.6 1/s (t = 0.3 s) even for the
nominal arm at delta_7 = 0.01 (``modes``; +45 at 0.02, +91 at 0.1), whose error dynamics are the stable triangular system above. A
frozen-time Jacobian's eigenvalues are not invariant under the time-varying change to error
coordinates (T A T^-1 + T' T^-1; T' grows with the reference's speed), so they say nothing
about stability there; at rest (T' = 0) they are the error system's, which is why this module
evaluates the loop near rest.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..config import ConfigError

__all__ = ["LAYER_SAFETY", "LayerChoice", "layer_modes", "layer_stability_limit",
           "d1_inverse_diagonal_range", "choose_case3_layer", "DEFAULT_CASE3_LAYER"]

#: The chosen delta is this fraction of the widest stable one (:func:`layer_stability_limit`):
#: the margin for what the model drops (off-diagonal terms, speeds) and for the light damping
#: near the limit. Measured on chain7 (``python tests/measure_case3_layer.py runs``, 1 s, the
#: random arms 0, 1 and the J-low arm): joint 7 at 0.02 (its limit 0.0194) tracks, but its
#: |e1| over the last 0.1 s is 1.7e-3 .. 2.4e-3 rad; at half of it (0.0097) 1.0e-4 .. 7.3e-4
#: rad; at 0.04 the J-low arm diverges (0.62 s).
LAYER_SAFETY = 0.5

#: The widest default layer (the CLI's n-link boundary_layer), where the limit allows more.
DEFAULT_CASE3_LAYER = 0.1


def layer_modes(delta, phi, kp, kv, k_s, J0, J, K0, K, A) -> np.ndarray:
    """The four modes (eigenvalues) of one joint's loop inside the layer (module notes), at
    layer width ``delta``, gains ``phi``, ``kp``, ``kv``, switching gain ``k_s``, motor
    inertia J (nominal J0), stiffness K (nominal K0) and A = (D^-1 K)_ii. Scalars."""
    eJ = 1.0 - J0 / J
    cK = (K - K0) / J
    b = (J0 / J) * k_s / delta
    M = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-kp, -kv, A, 0.0],
                  [0.0, 0.0, -phi, 1.0],
                  [eJ * kp, eJ * kv, -(eJ * A + cK + eJ * (phi + kv) * phi), -(b - eJ * (phi + kv))]])
    return np.linalg.eigvals(M)


def _stable(delta, corners, phi, kp, kv, k_s) -> bool:
    return all(layer_modes(delta, phi, kp, kv, k_s, *c).real.max() < 0.0 for c in corners)


def layer_stability_limit(phi, kp, kv, eps, J0, J_lower, J_upper, K0, K_lower, K_upper,
                          A_lower, A_upper, ceiling: float = 1e3, rtol: float = 1e-3) -> np.ndarray:
    """Per joint, the widest delta for which :func:`layer_modes` is stable at every corner
    (J in {J_lower, J_upper}, K in {K_lower, K_upper}, A in {A_lower, A_upper}) with k_s at its
    floor (J_upper/J0) eps (module notes); ``inf`` where it is stable up to ``ceiling``.
    Bisection in log delta to ``rtol`` (the modes' real part grows with delta: b = k_s/delta
    is the only damping of the destabilized pair)."""
    args = [np.broadcast_to(np.asarray(x, float), np.shape(J0)) for x in
            (phi, kp, kv, eps, J0, J_lower, J_upper, K0, K_lower, K_upper, A_lower, A_upper)]
    out = np.empty(np.shape(J0))
    for i in range(out.size):
        ph, p, v, e, j0, jl, ju, k0, kl, ku, al, au = (x.flat[i] for x in args)
        if not (ph > 0 and p > 0 and v > 0 and e > 0 and 0 < jl <= j0 <= ju and 0 < kl <= k0 <= ku
                and 0 < al <= au):
            raise ConfigError(f"layer_stability_limit: joint {i}: needs phi, kp, kv, eps > 0, "
                              f"0 < J_lower <= J0 <= J_upper, 0 < K_lower <= K0 <= K_upper, "
                              f"0 < A_lower <= A_upper; got phi {ph}, kp {p}, kv {v}, eps {e}, "
                              f"J {jl}/{j0}/{ju}, K {kl}/{k0}/{ku}, A {al}/{au}")
        corners = [(j0, J, k0, K, A) for J in (jl, ju) for K in (kl, ku) for A in (al, au)]
        k_s = (ju / j0) * e
        if _stable(ceiling, corners, ph, p, v, k_s):
            out.flat[i] = np.inf
            continue
        lo, hi = ceiling, ceiling
        while not _stable(lo, corners, ph, p, v, k_s):
            lo /= 10.0
            if lo < 1e-12:
                raise ConfigError(f"layer_stability_limit: joint {i}: the layer's loop is unstable "
                                  f"at every delta down to 1e-12 (phi {ph}, kp {p}, kv {v})")
        hi = lo * 10.0
        while hi / lo > 1.0 + rtol:
            mid = np.sqrt(lo * hi)
            lo, hi = (mid, hi) if _stable(mid, corners, ph, p, v, k_s) else (lo, mid)
        out.flat[i] = lo
    return out


def d1_inverse_diagonal_range(reg, mask, lower, upper, samples: int = 4096, seed: int = 5):
    """(min, max) per joint of diag(D1^-1) = diag(D^-1 K) over sampled q and theta in the Case 3
    box [lower, upper] (:func:`.craig._sampled_d1_hat`: random q, half the points uniform in
    the box, half at its vertices). Sampled, **not proven**. ConfigError if a diagonal entry
    is not positive (then the sampled D1 is not positive definite somewhere)."""
    from .craig import _sampled_d1_hat
    M = _sampled_d1_hat(reg, mask, lower, upper, samples, seed)
    diag = np.diagonal(np.linalg.inv(M), axis1=1, axis2=2)
    if not np.all(diag > 0.0):
        raise ConfigError("Case 3 boundary layer: diag(D1^-1) over the box is not positive at "
                          "every sample (D1 = K^-1 D not positive definite there); give "
                          "boundary_layer explicitly")
    return diag.min(axis=0), diag.max(axis=0)


@dataclass(frozen=True)
class LayerChoice:
    """Case 3's layer width per joint: ``delta`` (n) used; ``limit`` (n) the widest stable
    one (:func:`layer_stability_limit`); ``method`` "derived" (delta = min(ceiling, safety
    limit)) or "given" (the user's delta, checked); ``wide`` the joints (0-based) whose delta
    exceeds the limit (a corner of the box then has an unstable layer loop); ``A_range`` the
    diag(D1^-1) range used."""

    delta: np.ndarray
    limit: np.ndarray
    method: str
    safety: float
    wide: tuple
    A_range: tuple

    @staticmethod
    def describe(record: dict) -> str:
        """One line for the terminal from :meth:`to_dict`'s ``record`` (a run's or a
        study's ``boundary_layer``)."""
        limits = ", ".join("-" if x is None else f"{x:.3g}" for x in record["limit"])
        return (f"boundary layer delta ({record['method']}, flexjoint_drake.nlink.layer): "
                f"{', '.join(f'{x:.3g}' for x in record['delta'])} rad/s; the layer loop's "
                f"stability limits {limits}")

    def to_dict(self) -> dict:
        """JSON-ready (a limit of inf, stable up to the bisection's ceiling, is None)."""
        return dict(delta=self.delta.tolist(),
                    limit=[float(x) if np.isfinite(x) else None for x in self.limit],
                    method=self.method, safety=self.safety, wide=list(self.wide),
                    A_min=self.A_range[0].tolist(), A_max=self.A_range[1].tolist(),
                    rule="flexjoint_drake.nlink.layer.layer_stability_limit")


def choose_case3_layer(gains: dict, box, A_range, delta=None, safety: float = LAYER_SAFETY,
                       ceiling: float = DEFAULT_CASE3_LAYER, warn: bool = True) -> LayerChoice:
    """Case 3's delta: with ``delta`` None, min(``ceiling``, ``safety`` x the limit) per joint;
    a given ``delta`` (scalar or n) is kept and, where it exceeds the limit, a RuntimeWarning
    names the joints, their delta, the limit and diag(D1^-1)'s maximum. ``gains``: resolved (phi, kp, kv, eps
    per joint); ``box``: a :class:`.craig.Case3Box`; ``A_range``: (min, max) of diag(D1^-1)."""
    if not 0.0 < safety <= 1.0:
        raise ConfigError(f"layer safety must be in (0, 1], got {safety}")
    A_lo, A_hi = (np.asarray(x, float) for x in A_range)
    limit = layer_stability_limit(gains["phi"], gains["kp"], gains["kv"], gains["eps"],
                                  box.J0, box.J_lower, box.J_upper, box.K0, box.K_lower,
                                  box.K_upper, A_lo, A_hi)
    n = len(limit)
    if delta is None:
        chosen, method = np.minimum(ceiling, safety * limit), "derived"
    else:
        chosen, method = np.broadcast_to(np.asarray(delta, float), (n,)).copy(), "given"
    wide = tuple(int(i) for i in np.flatnonzero(chosen > limit))
    if wide and warn:
        joints = ", ".join(f"joint {i + 1}: delta {chosen[i]:.3g} > limit {limit[i]:.3g} "
                           f"(diag(D1^-1) up to {A_hi[i]:.3g} 1/s^2)" for i in wide)
        warnings.warn(f"Case 3 boundary layer too wide for the layer's loop to be stable over the "
                      f"box ({joints}; flexjoint_drake.nlink.layer): inside the layer a motor "
                      f"lighter than J0 feeds the link acceleration back; pass a thinner "
                      f"boundary_layer", RuntimeWarning, stacklevel=3)
    return LayerChoice(delta=chosen, limit=limit, method=method, safety=float(safety), wide=wide,
                       A_range=(A_lo, A_hi))
