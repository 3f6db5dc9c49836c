"""Desired link trajectories q1d(t) with four derivatives (Assumption 2).

:class:`DesiredTrajectory` is a source system whose output ``q1d`` stacks
[q1d, q1d', q1d'', q1d''', q1d''''] (one block of n entries each).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from .config import ConfigError, TrajectoryConfig

__all__ = ["DesiredTrajectory", "DesiredTrajectory_", "trajectory_derivatives"]

N_DERIVATIVES = 5  # q1d and its derivatives up to the 4th order

# 9th-order smoothstep s(tau): s(0) = 0, s(1) = 1, derivatives 1..4 zero at both ends.
_SMOOTHSTEP = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)


def _poly_derivatives(coeffs, tau, order):
    """Values of a polynomial and its first ``order`` derivatives at tau."""
    out = []
    c = list(coeffs)
    for _ in range(order + 1):
        val = 0.0 * tau
        for ck in reversed(c):
            val = val * tau + ck
        out.append(val)
        c = [i * ck for i, ck in enumerate(c)][1:] or [0.0]
    return out


def _exp(t):
    return math.exp(t) if isinstance(t, float) else np.exp(np.array([t], dtype=object))[0]


def _sin(t):
    return math.sin(t) if isinstance(t, float) else np.sin(np.array([t], dtype=object))[0]


def _cos(t):
    return math.cos(t) if isinstance(t, float) else np.cos(np.array([t], dtype=object))[0]


def trajectory_derivatives(cfg: TrajectoryConfig, t) -> list:
    """[q1d, q1d', q1d'', q1d''', q1d''''] at time t (float or AutoDiffXd)."""
    if cfg.kind == "exponential":
        # q1d = F (1 - e^{-rho t}); d^k/dt^k = -F (-rho)^k e^{-rho t}, k >= 1
        e = _exp(-cfg.rate * t)
        out = [cfg.final * (1.0 - e)]
        for k in range(1, N_DERIVATIVES):
            out.append(-cfg.final * (-cfg.rate) ** k * e)
        return out
    if cfg.kind == "sinusoid":
        w, A = cfg.frequency, cfg.amplitude
        s, c = _sin(w * t), _cos(w * t)
        return [cfg.offset + A * s, A * w * c, -A * w**2 * s, -A * w**3 * c, A * w**4 * s]
    # waypoints: rest-to-rest smoothstep segments
    times, pts = cfg.times, cfg.waypoints
    tv = float(t) if isinstance(t, float) else t.value()
    if tv <= times[0]:
        return [pts[0] + 0.0 * t] + [0.0 * t] * (N_DERIVATIVES - 1)
    if tv >= times[-1]:
        return [pts[-1] + 0.0 * t] + [0.0 * t] * (N_DERIVATIVES - 1)
    i = int(np.searchsorted(times, tv, side="right")) - 1
    T = times[i + 1] - times[i]
    tau = (t - times[i]) / T
    s = _poly_derivatives(_SMOOTHSTEP, tau, N_DERIVATIVES - 1)
    dq = pts[i + 1] - pts[i]
    return [pts[i] + dq * s[0]] + [dq * s[k] / T**k for k in range(1, N_DERIVATIVES)]


@TemplateSystem.define("DesiredTrajectory_")
def DesiredTrajectory_(T):

    class Impl(LeafSystem_[T]):
        """Source of the desired link trajectory and its derivatives, for one joint or n.

        .. pydrake_system::

            name: DesiredTrajectory
            output_ports:
            - q1d

        ``config``: one :class:`~flexjoint_drake.config.TrajectoryConfig` (one
        joint) or a sequence of n (one per joint of an n-link arm).
        ``q1d`` = [q1d, q1d', q1d'', q1d''', q1d''''] [rad, rad/s, ..., rad/s^4],
        each a block of n entries (joint i at index i of every block).
        """

        def _construct(self, config=TrajectoryConfig(), converter=None):
            LeafSystem_[T].__init__(self, converter)
            configs = (config,) if isinstance(config, TrajectoryConfig) else tuple(config)
            if not configs or not all(isinstance(c, TrajectoryConfig) for c in configs):
                raise ConfigError("trajectories must be a TrajectoryConfig or a non-empty "
                                  "sequence of them, one per joint")
            self.config, self.configs, self.n = config, configs, len(configs)
            self.DeclareVectorOutputPort("q1d", N_DERIVATIVES * self.n, self._calc,
                                         prerequisites_of_calc={self.time_ticket()})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.config, converter=converter)

        def _calc(self, context, output):
            t = context.get_time()
            if self.n == 1:
                output.SetFromVector(trajectory_derivatives(self.configs[0], t))
                return
            rows = [trajectory_derivatives(c, t) for c in self.configs]   # (n, 5)
            kind = float if isinstance(t, float) else object
            output.SetFromVector(np.array(rows, dtype=kind).T.ravel())

    return Impl


DesiredTrajectory = DesiredTrajectory_[None]
