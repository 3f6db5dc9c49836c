"""The tracking errors of Section 2.1, for one joint or n (elementwise):

    e1 = q1 - q1d,  v = q1d' - lambda e1,  r = q1' - v = e1' + lambda e1,  a = v'

Pure arithmetic on floats, AutoDiffXd, numpy arrays (joints, batches) and CasADi
symbols alike: the estimator, the reference generator, the n-link laws and their
recorded (compiled) versions all call these two functions; Step 1's reference
zd = Y theta_hat - K_D r and its two derivatives from the jet of Y theta_hat
(:func:`reference_jet`: the one-link closed form, the n-link regressor route and
its recording on CasADi SX call it); and the Remark 2
dead-zone test on y = [e1; e1'] (:func:`outside_dead_zone`), which the one-link
and n-link estimators, Case 3's :func:`~flexjoint_drake.nlink.craig.adaptation_terms`
(also recorded on CasADi SX) and the one-link numba kernels all call.
"""

from __future__ import annotations

__all__ = ["tracking_errors", "tracking_signals", "reference_jet", "outside_dead_zone",
           "TRACKING_NAMES"]

TRACKING_NAMES = ("e1", "e1_dot", "e1_ddot", "r", "r_dot", "v", "a", "a_dot")


def tracking_errors(q1, q1dot, q1ddot, qd, lam):
    """[e1, e1', e1'', r, r', a, a'] from the measurement and q1d derivatives ``qd``."""
    e1, e1dot, e1ddot = q1 - qd[0], q1dot - qd[1], q1ddot - qd[2]
    return (e1, e1dot, e1ddot,
            e1dot + lam * e1, e1ddot + lam * e1dot,      # r, r'
            qd[2] - lam * e1dot, qd[3] - lam * e1ddot)   # a = v', a'


def tracking_signals(q1, q1dot, q1ddot, qd, lam):
    """The ``tracking_error`` port's signals [e1, e1', e1'', r, r', v, a, a'] (v = q1d' - lambda e1)."""
    e1, e1dot, e1ddot, r, rdot, a, adot = tracking_errors(q1, q1dot, q1ddot, qd, lam)
    return e1, e1dot, e1ddot, r, rdot, qd[1] - lam * e1, a, adot


def reference_jet(Yth, Yth_dot, Yth_ddot, k_D, lam, r, rdot, e1ddot, e1dddot):
    """(zd, zd', zd'') of Step 1, (2.14a) / (2.3a) / (3.3): zd = Y theta_hat - K_D r.

    ``Yth``, ``Yth_dot``, ``Yth_ddot``: Y theta_hat and its first two time derivatives,
    formed by the caller's model (the one-link closed form, the n-link regressor jet, or
    its Newton-Euler recording on SX); r, r' as :func:`tracking_errors` gives them; r'' =
    e1''' + lambda e1'' with the link jerk in ``e1dddot`` = q1''' - q1d''' (the nominal
    jerk's for zd''_0). Elementwise, on every scalar type of this module (numba too).
    """
    rddot = e1dddot + lam * e1ddot
    return Yth - k_D * r, Yth_dot - k_D * rdot, Yth_ddot - k_D * rddot


def outside_dead_zone(e1, e1dot, dead_zone, axis=None):
    """||[e1; e1']|| > ``dead_zone`` (a radius), the Remark 2 test: True where theta_hat adapts.

    One joint (``axis`` None): e1, e1' floats or float arrays, elementwise (a batch of
    samples); the one-link numba kernels call it so. n joints: the joints on axis ``axis``
    of e1, e1' (float arrays, or object arrays of CasADi SX: the result is then an SX 0/1),
    the squares summed over them, e1's and e1''s apiece, then added. A radius of 0 (the
    dead zone off) is the callers' switch: they skip the test, which would be False at y = 0.
    """
    squares, rate_squares = e1 * e1, e1dot * e1dot
    if axis is not None:
        squares, rate_squares = squares.sum(axis), rate_squares.sum(axis)
    return squares + rate_squares > dead_zone * dead_zone
