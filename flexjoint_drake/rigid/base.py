"""The interface every rigid-link model offers, and the input checks they share.

A *rigid arm* is the link side of Spong's model (2.1) without the spring:

    D(q) a + C(q, q') v + G(q) = Y(q, q', v, a) theta

with C in the Christoffel form (D' - 2C skew-symmetric). Every method takes
arrays whose last axis has n entries (one per joint, base to tip) and any
leading batch shape; results keep that batch shape.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..config import ConfigError


class ModelError(ConfigError):
    """A robot model or an argument broke a rule; the message names it and the rule."""


@runtime_checkable
class RigidArm(Protocol):
    """Rigid-link dynamics of an n-joint revolute arm and its linear parametrisation.

    Attributes
    ----------
    n : int
        Number of joints.
    n_theta : int
        Length p of the parameter vector theta (base parameters).
    joint_names : tuple of str
        Joint names, base to tip (the order of every joint vector).
    """

    n: int
    n_theta: int
    joint_names: tuple[str, ...]

    def mass_matrix(self, q) -> np.ndarray:
        """D(q), shape (..., n, n) [kg m^2]."""

    def coriolis_times(self, q, qdot, v) -> np.ndarray:
        """C(q, q') v in the Christoffel form, shape (..., n) [N m]."""

    def gravity(self, q) -> np.ndarray:
        """G(q), shape (..., n) [N m]."""

    def regressor(self, q, qdot, v, a) -> np.ndarray:
        """Y(q, q', v, a), shape (..., n, n_theta), with Y theta = D a + C v + G."""

    def theta(self, params=None) -> np.ndarray:
        """theta of ``params`` (None: the model's own parameters), shape (n_theta,)."""


def inverse_dynamics(arm: RigidArm, q, qdot, v, a) -> np.ndarray:
    """D(q) a + C(q, q') v + G(q) from an arm's dynamics (not its regressor)."""
    a = joint_array("a", a, arm.n)
    D = arm.mass_matrix(q)
    return (D @ a[..., None])[..., 0] + arm.coriolis_times(q, qdot, v) + arm.gravity(q)


def joint_array(name: str, x, n: int) -> np.ndarray:
    """``x`` as an array whose last axis has ``n`` entries, or a clear ModelError.

    Float input becomes a float array; an object array (AutoDiffXd entries)
    is kept as it is.
    """
    arr = np.asarray(x)
    if arr.dtype != object:
        try:
            arr = arr.astype(float)
        except (TypeError, ValueError):
            raise ModelError(f"{name} must be an array of real numbers, got {x!r}") from None
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ModelError(
            f"{name} must have {n} entries per sample (one per joint) in its last axis, "
            f"got shape {arr.shape}")
    return arr


def joint_arrays(n: int, **arrays) -> list[np.ndarray]:
    """Check several joint arrays and broadcast them to one batch shape."""
    checked = [joint_array(k, v, n) for k, v in arrays.items()]
    try:
        return list(np.broadcast_arrays(*checked))
    except ValueError:
        shapes = ", ".join(f"{k} {a.shape}" for k, a in zip(arrays, checked))
        raise ModelError(f"batch shapes do not broadcast: {shapes}") from None
