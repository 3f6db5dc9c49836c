"""The one-link flexible-joint arm of Section 3, eq. (3.1).

    I q1'' + MgL sin(q1) = k (q2 - q1)           (3.1a)  link side
    J q2'' + k (q2 - q1) = u + d                 (3.1b)  motor side

Case 2 of the paper divides (3.1a) by k (eq. (2.13)):
    theta = [I/k, MgL/k],  Y(q1, a) = [a, sin q1],  (I/k) q1'' + (MgL/k) sin q1 = z.

Every function takes arrays with the same leading shape (batch of samples
times joints; one element per joint for a single run) and parameters that
broadcast against them, so a batch of N parameter samples is the same code.
"""

from __future__ import annotations

import itertools

from . import _math as m
from .config import ParameterBox

#: Number of joints and of Case-2 regressor parameters of this model.
N_JOINTS = 1
N_THETA = 2


def link_acceleration(I, MgL, k, q1, z):
    """q1'' from (3.1a): (k z - MgL sin q1) / I."""
    return (k * z - MgL * m.sin(q1)) / I


def motor_acceleration(J, k, z, u, d):
    """q2'' from (3.1b): (u + d - k z) / J."""
    return (u + d - k * z) / J


def link_jerk(I, MgL, k, q1, q1dot, zdot):
    """q1''' from (3.1a) differentiated once: (k z' - MgL cos(q1) q1') / I.

    q1''' is not measured; the controller evaluates this with nominal
    parameters (the source of f - f0).
    """
    return (k * zdot - MgL * m.cos(q1) * q1dot) / I


def regressor(q1, a):
    """Y of Case 2 (Section 3): Y = [a, sin q1], so Y theta = (I a + MgL sin q1)/k."""
    return a, m.sin(q1)


def jerk_deviation_coefficients(box: ParameterBox) -> tuple[float, float]:
    """(A_z, A_g) with |q1''' - q1'''_0| <= A_z |z'| + A_g |cos(q1) q1'| over the box.

    q1''' - q1'''_0 = (k/I - k0/I0) z' - (MgL/I - MgL0/I0) cos(q1) q1'; each
    ratio is monotone in each parameter, so its extreme deviation from the
    nominal ratio is at a vertex of the (I, MgL, k) box. The paper's printed
    k_s uses 0.5 k0/I0 and 0.5 MgL0/I0, the deviations with I held at I0: it
    ignores the inertia uncertainty dI.
    """
    nom = box.nominal
    a_z = a_g = 0.0
    for I, MgL, k in itertools.product((box.lower.I, box.upper.I),
                                       (box.lower.MgL, box.upper.MgL),
                                       (box.lower.k, box.upper.k)):
        a_z = max(a_z, abs(k / I - nom.k / nom.I))
        a_g = max(a_g, abs(MgL / I - nom.MgL / nom.I))
    return a_z, a_g
