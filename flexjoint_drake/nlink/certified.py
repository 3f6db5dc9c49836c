"""A proven bound F >= |f - f0| over the whole parameter box: ``f_bound="certified"``.

Notation of model.py ("Bound F"): at one state, D(theta) = sum_m T_m theta_m (T_m =
T[:, :, m], the regressor's mass columns), b(theta) = Yb theta, and the controller's
nominal jerk j0 = D0^-1 (K0 z' - b0), D0 = D(theta0), b0 = Yb theta0, x1 = D0^-1 K0 z'.
The plant's jerk is j = D^-1 (K z' - b) for theta = theta0 + delta, |delta_m| <= dtheta_m,
and Case 2: K = kappa K0 with kappa = k/k0, |kappa - 1| <= dk; Case 1: K = K0 (dk = 0);
Case 3: K = K0 + dK, |dK_i| <= dK_i,max (K diagonal).

The exact deviation
-------------------
With dD = D - D0 = sum_m T_m delta_m and E = D0^-1 dD, D = D0 (I + E), and
D0^-1 (K z' - b) = j0 + D0^-1 (K - K0) z' - D0^-1 Yb delta. Subtracting
(I + E) j0 = j0 + E j0 from (I + E) j = D0^-1 (K z' - b) gives, exactly,

    (I + E) (j - j0) = r,    r = D0^-1 (K - K0) z' - sum_m D0^-1 (T_m j0 + Yb_m) delta_m.

r is *linear* in the box coordinates (delta, kappa - 1): every product of parameter
errors (the dk E x1, E E j0, ... of a Taylor expansion) sits in (I + E)^-1. So its
maximum over the box is, per joint and exactly (a linear function of independent
interval coordinates reaches sum |coefficient| x half-width at a vertex),

    |r| <= L = sum_m |D0^-1 (T_m j0 + Yb_m)| dtheta_m + dk |x1|        (Cases 1, 2)
    |r| <= L = sum_m |D0^-1 (T_m j0 + Yb_m)| dtheta_m + |D0^-1| (|z'| dK_max)   (Case 3)

The stiffness enters r only, not E (K does not multiply D), and exactly: Case 2 through
max |kappa - 1| over [k_lower, k_upper] / k0 (asymmetric intervals included). L is
model.jerk_deviation_linear (margin 1) with its two parts in one absolute value
(T_m x1 - T_m x2 = T_m j0), hence L <= that first-order bound.

Neumann series
--------------
|E| <= E_bar = sum_m |D0^-1 T_m| dtheta_m elementwise (the triangle inequality). If
rho(E_bar) < 1, then rho(E) <= rho(|E|) <= rho(E_bar) < 1 (Perron-Frobenius: the spectral
radius is monotone on nonnegative matrices and rho(E) <= rho(|E|)), so I + E, hence
D = D0 (I + E), is nonsingular for every theta in the box, (I + E)^-1 = sum_k (-E)^k, and

    |j - j0| = |(I + E)^-1 r| <= sum_k |E|^k |r| <= sum_k E_bar^k L = (I - E_bar)^-1 L,

((I - E_bar)^-1 = sum_k E_bar^k >= 0). With Psi = d zd''/dj (the controller's, exact),
F = |Psi| (I - E_bar)^-1 L >= |Psi (j - j0)| = |f - f0| for every plant in the box.

rho(E_bar) < 1 without eigenvalues (so that the law records on SX): solve
(I - E_bar) u = 1. If rho(E_bar) < 1, u = sum_k E_bar^k 1 >= 1 > 0. Conversely, if u > 0,
E_bar u = u - 1 < u, and Collatz-Wielandt gives rho(E_bar) <= max_i (E_bar u)_i / u_i
= 1 - 1/max(u) < 1. So "u > 0" *is* "rho(E_bar) < 1", and 1 - 1/max(u) bounds rho.
One solve with I - E_bar gives u and (I - E_bar)^-1 L. Where the test fails the bound is
+inf (no certificate). Cost O(n^3 p) (D0^-1 T_m for every m; chain7: ~15k multiplications),
against O(n^2 p) for the first-order bound and O(2^p n^2 p) for the vertices.

The argument is exact arithmetic; evaluated in floating point E_bar, L and u carry relative
errors of order cond(D0) 1e-16 (cond(D0) <~ 1e3 on the arms here), which no margin covers
formally but which is 1e-13 of F. Interval arithmetic would make that rigorous too.

Per state, checked at every evaluation
---------------------------------------
E_bar depends on the configuration q (through T and D0), not on q', z' or the estimates,
so the certificate is per configuration. A proof for every q at once would need
sup_q rho(E_bar(q)) < 1: D(q) is a trigonometric polynomial but D0(q)^-1 is not, and a
grid with a Lipschitz (Bernstein) bound over chain7's six configuration angles (D does not
depend on q_1) needs ~10^11 points. Decision: the reference law evaluates the certificate
at every evaluation and raises :class:`CertificateError` (naming rho(E_bar) at that q)
where it fails, so every F a run uses is proven; the builder (:func:`choose_bound`)
samples configurations and refuses (ConfigError) a box whose sampled
max rho(E_bar) >= 1: such a box cannot be certified there; a box accepted is still
checked at every evaluation. For a relative box (dtheta = theta_rel |theta0|),
E_bar = theta_rel E_1(q), so the widest certifiable theta_rel is 1 / sup_q rho(E_1(q)),
whatever the J and k widths (they do not enter E): benchmarks/certified_bound.py.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..config import ConfigError
from . import _linalg as _la
from .model import MAX_CORNERS, _rows_times, mass_and_bias_regressors

__all__ = ["BUILD_SAMPLES", "CertificateError", "bound_kind", "check_box", "check_certified",
           "choose_bound", "deviation_matrix", "jerk_deviation_certified", "sampled_mass_columns",
           "spectral_radius"]

#: Configurations sampled by the build-time check of :func:`check_box`.
BUILD_SAMPLES = 1024


class CertificateError(RuntimeError):
    """A certificate of the laws fails at a state reached by a run (rho(E_bar) < 1 for F,
    or D1_hat's over the box): no proof there. A run it ends reports "certificate failure"."""

    failure_label = "certificate failure"     # simulation.failure_reason


def jerk_deviation_certified(T, Yb, Kzdot, theta0, dtheta, dk=0.0, dKzdot=None):
    """Per joint, (I - E_bar)^-1 L >= |j - j0| for every plant in the box, or +inf (module doc).

    ``T`` (n, n, p), ``Yb`` (n, p) at the state; ``Kzdot`` = K0 z' (the nominal stiffness
    times z'); ``dtheta`` (p) the half-widths; ``dk`` the bound on |k/k0 - 1| (Case 2;
    Case 1: 0); Case 3: ``dKzdot`` = |z'| dK_max (n) instead (then ``dk`` is unused).
    Every entry is +inf where rho(E_bar) >= 1. Runs on floats and on object arrays of SX
    (nlink/fused.py records it).
    """
    n, p = T.shape[0], T.shape[-1]
    D0 = _rows_times(theta0, T.reshape(n * n, -1)).reshape(n, n)     # as model.nominal_jerk
    b0 = _rows_times(theta0, Yb)
    extra = [] if dKzdot is None else [np.eye(n)]
    rhs = np.concatenate([Kzdot[:, None], b0[:, None], Yb, T.reshape(n, n * p)] + extra, 1)
    # on SX D0^-1 once and then products, which fold T's structural zeros (about half of
    # its entries on chain7): fewer instructions than a QR solve with n p + p + 2 columns
    S = _la.inv(D0) @ rhs if _la.symbolic(D0) else np.linalg.solve(D0, rhs)
    x1, j0 = S[:, 0], S[:, 0] - S[:, 1]
    A = S[:, 2 + p:2 + p + n * p].reshape(n, n, p)                   # A[:, :, m] = D0^-1 T_m
    E_bar = np.abs(A) @ dtheta                                       # (n, n)
    coef = (A * j0[None, :, None]).sum(1) + S[:, 2:2 + p]            # D0^-1 (T_m j0 + Yb_m)
    L = np.abs(coef) @ dtheta
    L = L + (dk * np.abs(x1) if dKzdot is None else np.abs(S[:, -n:]) @ dKzdot)
    return _neumann(E_bar, L)


def _neumann(E_bar, L):
    """(I - E_bar)^-1 L where u = (I - E_bar)^-1 1 > 0 (i.e. rho(E_bar) < 1), else +inf."""
    n = len(L)
    M = np.eye(n) - E_bar
    rhs = np.stack([np.ones(n), L], -1)
    if not _la.symbolic(M, rhs):
        try:
            W = np.linalg.solve(M, rhs)
        except np.linalg.LinAlgError:                # I - E_bar singular: rho(E_bar) >= 1
            return np.full(n, np.inf)
        return W[:, 1] if np.all(W[:, 0] > 0.0) else np.full(n, np.inf)
    W = _la.solve(M, rhs)
    positive = _la.greater(W[:, 0], 0.0)
    ok = positive[0]
    for u_i in positive[1:]:                            # all(u > 0), one symbolic 0/1
        ok = _la.logic_and(ok, u_i)[()]
    return _la.where(ok, W[:, 1], np.inf)


def deviation_matrix(T, theta0, dtheta):
    """E_bar = sum_m |D0^-1 T_m| dtheta_m (..., n, n) for mass columns T (..., n, n, p)."""
    T = np.asarray(T, float)
    n, p = T.shape[-3], T.shape[-1]
    D0 = T @ theta0
    A = np.linalg.solve(D0, T.reshape(T.shape[:-3] + (n, n * p))).reshape(T.shape)
    return np.abs(A) @ dtheta


def spectral_radius(E_bar):
    """rho of nonnegative matrices (..., n, n): the Perron root, by eigenvalues."""
    return np.max(np.abs(np.linalg.eigvals(E_bar)), axis=-1)


def sampled_mass_columns(reg, samples: int = BUILD_SAMPLES, seed: int = 5, chunk: int = 256):
    """(q (s, n), T (s, n, n, p)): q = 0 and ``samples`` - 1 uniform in [-pi, pi]^n.

    T[s, i, k] = row i of Y(q_s, 0, 0, e_k) - Y(q_s, 0, 0, 0) (batched regressor calls).
    """
    n = reg.n
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (samples, n))
    q[0] = 0.0
    a = np.vstack([np.zeros(n), np.eye(n)])
    out = []
    for s in range(0, samples, chunk):
        qs = q[s:s + chunk]
        b = (len(qs), n + 1, n)
        Y = reg(np.broadcast_to(qs[:, None], b), np.zeros(b), np.zeros(b), np.broadcast_to(a, b))
        out.append(np.swapaxes(Y[:, 1:] - Y[:, :1], 1, 2))
    return q, np.concatenate(out)


def check_box(reg, theta0, dtheta, samples: int = BUILD_SAMPLES, seed: int = 5,
              what: str = "theta_rel") -> float:
    """Largest rho(E_bar(q)) over sampled configurations (:func:`sampled_mass_columns`).

    ConfigError if it is >= 1 (the box cannot be certified at that q); a value below 1
    does not prove the certificate at every q (module doc): the law checks each evaluation.
    ``what``: the box width the message tells to narrow.
    """
    q, T = sampled_mass_columns(reg, samples, seed)
    rho = spectral_radius(deviation_matrix(T, theta0, dtheta))
    worst = int(np.argmax(rho))
    if not rho[worst] < 1.0:
        raise ConfigError(
            f"spectral radius of D0^-1 dD over the box is {rho[worst]:.3g} >= 1 (at q = "
            f"{np.array2string(q[worst], precision=3)}): the box is too wide for a certified bound; "
            f"narrow {what} (at least {rho[worst]:.3g}x) or pass --uncertified (Python: "
            f"NLinkGains(f_bound='linear'), the first-order bound)")
    return float(rho[worst])


def choose_bound(f_bound: str, reg, theta0, dtheta, stacklevel: int = 3):
    """(the bound used, sampled max rho(E_bar) or None) for ``NLinkGains.f_bound``.

    "auto" and "certified": "certified", after :func:`check_box` (ConfigError when the box
    cannot be certified). "linear" and "vertices" (uncertified, the --uncertified route):
    used as asked, with a warning that F is not proven over the box; except "vertices" on
    one joint, where every vertex is evaluated and the vertices are a proof (below).
    """
    if f_bound in ("auto", "certified"):
        return "certified", check_box(reg, theta0, dtheta)
    if f_bound == "vertices" and reg.n == 1 and 2 ** (len(theta0) + 1) <= MAX_CORNERS:
        # one joint: j - j0 = (k z' - b(theta)) / D(theta) - j0 with b and D linear in
        # theta, a linear-fractional (quasi-linear) function of the parameters, so its
        # largest and smallest values over the box are at vertices, and every vertex is
        # evaluated (2^(p+1) of them): the vertex bound is a proof here, no warning
        return f_bound, None
    warnings.warn(f"f_bound={f_bound!r}: F is {bound_kind(f_bound)}, not proven over the box "
                  f"(f_bound='certified' is)", UserWarning, stacklevel=stacklevel)
    return f_bound, None


def bound_kind(f_bound) -> str | None:
    """What a run's bound is, for its summary: "certified", "first-order" or "vertices"."""
    return {"certified": "certified", "linear": "first-order", "vertices": "vertices"}.get(f_bound)


def check_certified(F, reg, q, theta0, dtheta, t=None, backend=None):
    """CertificateError if the certified ``F`` is not finite: rho(E_bar) >= 1 at configuration ``q``
    (the reference laws call it after each evaluation of F; rho computed only then)."""
    if np.all(np.isfinite(F)):
        return
    T = mass_and_bias_regressors(reg, q, np.zeros_like(q), backend)[0]
    rho = float(spectral_radius(deviation_matrix(T, theta0, dtheta)))
    at = "" if t is None else f"at t = {t:.6g} s, "
    raise CertificateError(
        f"{at}q = {np.array2string(np.asarray(q), precision=4)}: spectral radius of D0^-1 dD "
        f"over the box is {rho:.4g} >= 1 at this configuration, so no certified bound F exists "
        f"here (the build-time check samples configurations only); narrow theta_rel or pass "
        f"--uncertified (NLinkGains(f_bound='linear'))")
