"""Input disturbance d(t) (torque ripple), eq. (3.1b): d = 0.5 sin(t) N m in the paper."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import NumericParameterIndex, LeafSystem_

from . import _math as m
from ._drake import declare_parameter, parameters, template_system
from .config import ConfigError, DisturbanceConfig

__all__ = ["DisturbanceSource", "DisturbanceSource_", "disturbance", "disturbance_bound"]


@template_system("DisturbanceSource_", __name__)
def DisturbanceSource_(T):

    class Impl(LeafSystem_[T]):
        """d(t) = offset + amplitude sin(frequency t + phase), and its bound, per joint.

        .. pydrake_system::

            name: DisturbanceSource
            output_ports:
            - d
            - d_bound

        ``config``: one :class:`~flexjoint_drake.config.DisturbanceConfig` (one
        joint) or a sequence of n (one per joint of an n-link arm).
        ``d`` [N m]; ``d_bound`` = |offset| + |amplitude| [N m], the bound the
        switching gain k_s uses. Numeric parameter: [amplitude, frequency
        (rad/s), phase (rad), offset (N m)], each a block of n. With
        ``batch_size`` N both ports repeat the n values N times (one per sample
        of an ensemble; entry s n + j is joint j of sample s).
        """

        def _construct(self, config=DisturbanceConfig(), batch_size: int = 1, converter=None):
            LeafSystem_[T].__init__(self, converter)
            configs = (config,) if isinstance(config, DisturbanceConfig) else tuple(config)
            if not configs or not all(isinstance(c, DisturbanceConfig) for c in configs):
                raise ConfigError("disturbances must be a DisturbanceConfig or a non-empty "
                                  "sequence of them, one per joint")
            self.config, self.batch_size = config, int(batch_size)
            self.n = len(configs)
            N = self.batch_size
            self._p = declare_parameter(self, T, _values(configs))
            self.DeclareVectorOutputPort(
                "d", N * self.n, self._calc_d,
                prerequisites_of_calc={self.time_ticket(), self.numeric_parameter_ticket(NumericParameterIndex(self._p))})
            self.DeclareVectorOutputPort(
                "d_bound", N * self.n, self._calc_bound,
                prerequisites_of_calc={self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.config, other.batch_size, converter=converter)

        def _params(self, context):
            # one joint: Python scalars (the single run's fast path); n joints: blocks of n
            return parameters(context, self._p) if self.n == 1 else parameters(context, self._p, 4)

        def _calc_d(self, context, output):
            _fill(output, disturbance(*self._params(context), context.get_time()), self.batch_size)

        def _calc_bound(self, context, output):
            _fill(output, disturbance_bound(*self._params(context)), self.batch_size)

        def fused_calcs(self, context) -> dict:
            """``d(t, out)`` and ``d_bound(out)`` (N n each, or any multiple of n): the ports'
            values as functions, the numeric parameters of ``context`` (this system's) bound
            (the numpy stepper's fused evaluations,
            :func:`~flexjoint_drake.ensemble.fused_derivatives` and
            :func:`~flexjoint_drake.nlink.ensemble.fused_nlink_derivatives`)."""
            values = self._params(context)

            def d(t, out):
                _write(out, disturbance(*values, t))

            def d_bound(out):
                _write(out, disturbance_bound(*values))

            return {"d": d, "d_bound": d_bound}

        def set_disturbance(self, context, config) -> None:
            """Write a new disturbance (one config, or one per joint) into ``context`` (this
            system's context)."""
            configs = (config,) if isinstance(config, DisturbanceConfig) else tuple(config)
            if len(configs) != self.n:
                raise ConfigError(f"need {self.n} disturbance configs (one per joint), got {len(configs)}")
            context.get_mutable_numeric_parameter(self._p).SetFromVector(_values(configs))

    return Impl


DisturbanceSource = DisturbanceSource_[None]


def disturbance(A, w, ph, off, t):
    """d(t) = offset + amplitude sin(frequency t + phase) [N m] (per joint: blocks of n)."""
    return off + A * m.sin(w * t + ph)


def disturbance_bound(A, w, ph, off):
    """The bound |d(t)| <= |offset| + |amplitude| the switching gain uses [N m]."""
    return abs(off) + abs(A)


def _values(configs) -> list:
    return [getattr(c, f) for f in ("amplitude", "frequency", "phase", "offset") for c in configs]


def _fill(output, value, N: int) -> None:
    """The output, N copies of ``value`` (a scalar, or n joints' values): written in place
    for floats, else set (AutoDiffXd...)."""
    if type(value) is float or (isinstance(value, np.ndarray) and value.dtype == np.float64):
        _write(output.get_mutable_value(), value)
    elif isinstance(value, np.ndarray):
        output.SetFromVector(np.tile(value, N))
    else:
        output.SetFromVector(np.array([value] * N))


def _write(out, value) -> None:
    """``out`` (float), copies of ``value`` (a scalar, or n joints' values) one after another."""
    out.reshape(-1, np.size(value))[:] = value
