"""Input disturbance d(t) (torque ripple), eq. (3.1b): d = 0.5 sin(t) N m in the paper."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import NumericParameterIndex, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from . import _math as m
from ._drake import declare_parameter, parameters
from .config import DisturbanceConfig

__all__ = ["DisturbanceSource", "DisturbanceSource_"]


@TemplateSystem.define("DisturbanceSource_")
def DisturbanceSource_(T):

    class Impl(LeafSystem_[T]):
        """d(t) = offset + amplitude sin(frequency t + phase), and its bound.

        .. pydrake_system::

            name: DisturbanceSource
            output_ports:
            - d
            - d_bound

        ``d`` [N m]; ``d_bound`` = |offset| + |amplitude| [N m], the bound the
        switching gain k_s uses. Numeric parameter: [amplitude, frequency
        (rad/s), phase (rad), offset (N m)]. With ``batch_size`` N both ports
        repeat the same value N times (one per sample of an ensemble).
        """

        def _construct(self, config: DisturbanceConfig = DisturbanceConfig(), batch_size: int = 1,
                       converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.config, self.batch_size = config, int(batch_size)
            N = self.batch_size
            self._p = declare_parameter(
                self, T, [config.amplitude, config.frequency, config.phase, config.offset])
            self.DeclareVectorOutputPort(
                "d", N, self._calc_d,
                prerequisites_of_calc={self.time_ticket(), self.numeric_parameter_ticket(NumericParameterIndex(self._p))})
            self.DeclareVectorOutputPort(
                "d_bound", N, self._calc_bound,
                prerequisites_of_calc={self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.config, other.batch_size, converter=converter)

        def _calc_d(self, context, output):
            A, w, ph, off = parameters(context, self._p)
            output.SetFromVector(np.array([off + A * m.sin(w * context.get_time() + ph)] * self.batch_size))

        def _calc_bound(self, context, output):
            A, _, _, off = parameters(context, self._p)
            output.SetFromVector(np.array([abs(off) + abs(A)] * self.batch_size))

        def set_disturbance(self, context, config: DisturbanceConfig) -> None:
            """Write a new disturbance into ``context`` (this system's context)."""
            context.get_mutable_numeric_parameter(self._p).SetFromVector(
                [config.amplitude, config.frequency, config.phase, config.offset])

    return Impl


DisturbanceSource = DisturbanceSource_[None]
