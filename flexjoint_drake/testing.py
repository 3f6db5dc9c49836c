"""Assertions for users' own tests (and the project's): is V non-increasing?"""

from __future__ import annotations

import numpy as np

__all__ = ["LyapunovIncreaseError", "assert_lyapunov_nonincreasing", "largest_rise", "rise_after",
           "boundary_layer_allowance"]


class LyapunovIncreaseError(AssertionError):
    """V rose by more than the tolerance inside the checked window."""


def largest_rise(t, V):
    """(rise, t1, t2): the largest V(t2) - V(t1) with t1 <= t2 (rise >= 0)."""
    t, V = np.asarray(t, float), np.asarray(V, float)
    if len(V) == 0:
        return 0.0, float("nan"), float("nan")
    rise = V - np.minimum.accumulate(V)
    j = int(np.argmax(rise))
    i = int(np.argmin(V[: j + 1]))
    return float(rise[j]), float(t[i]), float(t[j])


def rise_after(t, V, t_from):
    """The largest rise max V(t2) - V(t1) over t_from <= t1 <= t2 (0 if V never rises) of
    each row of ``V`` (..., len(t)), with ``t_from`` one time per row (broadcast).

    NaN for a row whose ``t_from`` is not finite (e.g. never reached) or later than every
    ``t``. The one definition of "V's rise after reaching" for single runs
    (results.max_rise), one-link and n-link ensembles."""
    t, V = np.asarray(t, float), np.asarray(V, float)
    t_from = np.asarray(t_from, float)[..., None]
    with np.errstate(invalid="ignore"):          # NaN t_from: compares False, masked below
        after = t >= t_from
    Va = np.where(after, V, np.inf)
    with np.errstate(invalid="ignore"):          # inf - inf before t_from: not used
        rise = np.where(after, Va - np.minimum.accumulate(Va, axis=-1), -np.inf)
    some = after.any(axis=-1)
    out = np.where(some, np.max(rise, axis=-1, initial=0.0), np.nan)
    return float(out) if out.ndim == 0 else out


def boundary_layer_allowance(result, t_from=None) -> float:
    """How much V may rise with a boundary layer: the integral of max(r eta, 0) dt.

    V' = -k_D e1'^2 - k_D lambda^2 e1^2 + r eta exactly, so V can rise only through
    the boundary-layer term r eta; its positive part integrated over the window
    (from ``t_from``, default the reaching time) bounds any rise. The integrand
    comes from the estimator's r and the controller's eta, not from V.
    """
    t_from = result.reaching_time if t_from is None else t_from
    if t_from is None:
        raise LyapunovIncreaseError(f"run {result.name!r} never reached the boundary layer")
    sel = result.t >= t_from
    return float(np.trapezoid(np.maximum(result["r_eta"][sel], 0.0), result.t[sel]))


def assert_lyapunov_nonincreasing(result=None, *, t=None, V=None, t_from=None, t_to=None,
                                  after_reaching=False, atol=0.0, rtol=0.0):
    """Assert V(t2) <= V(t1) + atol + rtol |V(t1)| for all t_from <= t1 <= t2 <= t_to.

    Parameters
    ----------
    result : Result, optional
        A run; its ``t`` and ``V`` are checked. Or pass ``t`` and ``V`` arrays.
    t_from, t_to : float, optional
        The window [s]; defaults to the whole run.
    after_reaching : bool
        Start the window at the run's reaching time (first |sigma| <= delta);
        fails if the run never reached the boundary layer.
    atol, rtol : float
        Allowed rise, absolute and relative to V(t1). Say in your test why the
        tolerance has its size (e.g. the boundary-layer term r eta, or the
        chattering band of a fixed-step sgn run).

    Raises
    ------
    LyapunovIncreaseError
        Naming when V rose (t1, t2) and by how much.
    """
    if result is not None:
        t, V = result.t, result["V"]
        if after_reaching:
            if result.reaching_time is None:
                raise LyapunovIncreaseError(
                    f"run {result.name!r} never reached the boundary layer; "
                    "no window 'after reaching' to check")
            t_from = max(t_from or -np.inf, result.reaching_time)
    elif t is None or V is None:
        raise TypeError("pass a Result or both t and V")
    elif after_reaching:
        raise TypeError("after_reaching needs a Result")
    t, V = np.asarray(t, float), np.asarray(V, float)
    if t.shape != V.shape:
        raise ValueError(f"t and V must have the same shape, got {t.shape} and {V.shape}")
    sel = np.ones(len(t), bool)
    if t_from is not None:
        sel &= t >= t_from
    if t_to is not None:
        sel &= t <= t_to
    if not np.any(sel):
        raise LyapunovIncreaseError(f"no samples of V in the window [{t_from}, {t_to}]")
    if not np.all(np.isfinite(V[sel])):
        bad = t[sel][~np.isfinite(V[sel])][0]
        raise LyapunovIncreaseError(f"V is not finite at t = {bad:.6g} s")
    ts, Vs = t[sel], V[sel]
    # allowed rise depends on V(t1): check against the running minimum of V - tol(V)
    allowed = atol + rtol * np.abs(Vs)
    floor = np.minimum.accumulate(Vs + allowed)
    excess = Vs - floor
    j = int(np.argmax(excess))
    if excess[j] > 0.0:
        i = int(np.argmin(np.abs((Vs + allowed)[: j + 1] - floor[j])))
        raise LyapunovIncreaseError(
            f"V rose by {Vs[j] - Vs[i]:.3e} from V({ts[i]:.4f} s) = {Vs[i]:.6e} to "
            f"V({ts[j]:.4f} s) = {Vs[j]:.6e}, more than the tolerance "
            f"(atol={atol:g}, rtol={rtol:g}) allows")
