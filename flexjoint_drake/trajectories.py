"""Desired link trajectories q1d(t) with four derivatives (Assumption 2).

:class:`DesiredTrajectory` is a source system whose output ``q1d`` stacks
[q1d, q1d', q1d'', q1d''', q1d''''] (one block of n entries each).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem_

from ._drake import template_system
from .config import ConfigError, TrajectoryConfig

__all__ = ["DesiredTrajectory", "DesiredTrajectory_", "trajectory_derivatives"]

N_DERIVATIVES = 5  # q1d and its derivatives up to the 4th order
#: The entries of the ``q1d`` port (a block of n joints each).
Q1D_NAMES = ("q1d", "q1d_dot", "q1d_ddot", "q1d_dddot", "q1d_ddddot")

# 9th-order smoothstep s(tau): s(0) = 0, s(1) = 1, derivatives 1..4 zero at both ends.
_SMOOTHSTEP = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)


def _derivative_tables(coeffs, order):
    """Coefficients (highest power first) of a polynomial and its first ``order`` derivatives."""
    tables, c = [], [float(x) for x in coeffs]
    for _ in range(order + 1):
        tables.append(tuple(reversed(c)))
        c = [i * ck for i, ck in enumerate(c)][1:] or [0.0]
    return tuple(tables)


_SMOOTHSTEP_TABLES = _derivative_tables(_SMOOTHSTEP, 4)


def _poly_derivatives(coeffs, tau, order):
    """Values of a polynomial and its first ``order`` derivatives at tau (Horner's rule;
    tau a float or AutoDiffXd). The smoothstep's derivative tables are computed once."""
    tables = (_SMOOTHSTEP_TABLES if coeffs is _SMOOTHSTEP and order <= 4
              else _derivative_tables(coeffs, order))
    out = []
    for table in tables[:order + 1]:
        val = 0.0 * tau
        for ck in table:
            val = val * tau + ck
        out.append(val)
    return out


def _exp(t):
    return math.exp(t) if isinstance(t, float) else np.exp(np.array([t], dtype=object))[0]


def _sin(t):
    return math.sin(t) if isinstance(t, float) else np.sin(np.array([t], dtype=object))[0]


def _cos(t):
    return math.cos(t) if isinstance(t, float) else np.cos(np.array([t], dtype=object))[0]


def trajectory_derivatives(cfg: TrajectoryConfig, t, memo: dict | None = None) -> list:
    """[q1d, q1d', q1d'', q1d''', q1d''''] at time t (float or AutoDiffXd).

    ``memo``: a dict shared by calls at the same t (the joints of one evaluation): the
    smoothstep segment of each waypoint time grid is then found and evaluated once.
    """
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
    segment = memo.get(times) if memo is not None else None
    if segment is None:
        segment = _segment(times, t)
        if memo is not None:
            memo[times] = segment
    i, T, s = segment
    if s is None:                                  # before the first / after the last time
        return [pts[i] + 0.0 * t] + [0.0 * t] * (N_DERIVATIVES - 1)
    dq = pts[i + 1] - pts[i]
    return [pts[i] + dq * s[0]] + [dq * s[k] / T**k for k in range(1, N_DERIVATIVES)]


def _segment(times, t):
    """(i, T, smoothstep derivatives at t) of the segment [times[i], times[i+1]] holding t;
    (0 or -1, None, None) before the first or after the last time."""
    tv = float(t) if isinstance(t, float) else t.value()
    if tv <= times[0]:
        return 0, None, None
    if tv >= times[-1]:
        return -1, None, None
    i = int(np.searchsorted(times, tv, side="right")) - 1
    T = times[i + 1] - times[i]
    return i, T, _poly_derivatives(_SMOOTHSTEP, (t - times[i]) / T, N_DERIVATIVES - 1)


@template_system("DesiredTrajectory_", __name__)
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
            output.SetFromVector(self._joints(t))

        def _joints(self, t):
            # n joints: the port's value at t, [q1d (n), q1d' (n), ...]
            memo = {}                                   # one segment search per time grid
            rows = [trajectory_derivatives(c, t, memo) for c in self.configs]   # (n, 5)
            kind = float if isinstance(t, float) else object
            return np.array(rows, dtype=kind).T.ravel()

        def fused_calcs(self, context=None) -> dict:
            """``q1d(t, out)`` (5 n entries): the port's value as a function of t (the numpy
            stepper's fused evaluations, :func:`~flexjoint_drake.ensemble.fused_derivatives`
            and :func:`~flexjoint_drake.nlink.ensemble.fused_nlink_derivatives`)."""
            if self.n != 1:
                # n joints: the values at the last few times kept (an RK3 step's last stage
                # time is the next step's first; a log time's rates revisit t)
                recent: dict = {}

                def q1d(t, out):
                    value = recent.get(t)
                    if value is None:
                        if len(recent) >= 4:
                            recent.clear()
                        value = recent[t] = self._joints(t)
                    out[:] = value
                return {"q1d": q1d}
            cfg = self.configs[0]

            def q1d(t, out):
                out[:] = trajectory_derivatives(cfg, t)

            return {"q1d": q1d}

    return Impl


DesiredTrajectory = DesiredTrajectory_[None]
