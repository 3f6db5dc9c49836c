"""Spong's flexible-joint arm (2.1)-(2.2): a rigid arm plus motor inertias J and stiffness K.

    D(q1) q1'' + C(q1, q1') q1' + G(q1) = K (q2 - q1)      link side
    J q2'' + K (q2 - q1)               = u + d            motor side

J and K are diagonal; they are stored as vectors of their diagonals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import ModelError, RigidArm, joint_array, joint_arrays


def _diagonal(name: str, value, n: int, *, allow_scalar: bool) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ModelError(f"{name} must be real numbers, got {value!r}") from None
    if arr.ndim == 0 and allow_scalar:
        arr = np.full(n, float(arr))
    elif arr.ndim == 2:
        if arr.shape != (n, n):
            raise ModelError(f"{name} as a matrix must be {n} x {n} (one row per joint), "
                             f"got {arr.shape}")
        off = arr - np.diag(np.diag(arr))
        if np.any(off != 0.0):
            i, j = np.argwhere(off != 0.0)[0]
            raise ModelError(f"{name} must be diagonal (one spring per joint, eq. (2.1)): "
                             f"entry [{i}, {j}] is {arr[i, j]}")
        arr = np.diag(arr).copy()
    elif arr.shape != (n,):
        raise ModelError(f"{name} must have {n} entries (one per joint), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} must be finite, got {arr}")
    bad = np.flatnonzero(arr <= 0.0)
    if bad.size:
        raise ModelError(f"{name} must be > 0 for every joint: entry {bad[0]} is {arr[bad[0]]}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class FlexibleArm:
    """A rigid arm with a motor of inertia J_i behind a spring of stiffness K_i at each joint.

    Parameters
    ----------
    rigid : RigidArm
        The link side (D, C, G).
    J : array (n,) or (n, n) diagonal
        Motor (rotor) inertias [kg m^2], each > 0.
    K : float, array (n,) or (n, n) diagonal
        Joint stiffnesses [N m/rad], each > 0; a scalar k means K = k I (Case 2).
    """

    rigid: RigidArm
    J: np.ndarray
    K: np.ndarray

    def __post_init__(self):
        if not isinstance(self.rigid, RigidArm):
            raise ModelError(f"rigid must be a RigidArm (mass_matrix, coriolis_times, gravity, "
                             f"regressor, theta), got {type(self.rigid).__name__}")
        n = self.rigid.n
        J = _diagonal("J (motor inertia)", self.J, n, allow_scalar=False)
        K = _diagonal("K (joint stiffness)", self.K, n, allow_scalar=True)
        object.__setattr__(self, "J", J)
        object.__setattr__(self, "K", K)

    @property
    def n(self) -> int:
        return self.rigid.n

    def link_acceleration(self, q1, q1dot, q2) -> np.ndarray:
        """q1'' = D^-1 (K (q2 - q1) - C(q1, q1') q1' - G(q1)), (..., n)."""
        q1, q1dot, q2 = joint_arrays(self.n, q1=q1, q1dot=q1dot, q2=q2)
        rhs = (self.K * (q2 - q1) - self.rigid.coriolis_times(q1, q1dot, q1dot)
               - self.rigid.gravity(q1))
        return np.linalg.solve(self.rigid.mass_matrix(q1), rhs[..., None])[..., 0]

    def motor_acceleration(self, q1, q2, u, d=0.0) -> np.ndarray:
        """q2'' = J^-1 (u + d - K (q2 - q1)), (..., n)."""
        q1, q2 = joint_arrays(self.n, q1=q1, q2=q2)
        u = joint_array("u", u, self.n)
        return (u + d - self.K * (q2 - q1)) / self.J
