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
        (rad/s), phase (rad), offset (N m)].
        """

        def _construct(self, config: DisturbanceConfig = DisturbanceConfig(), converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.config = config
            self._p = declare_parameter(
                self, T, [config.amplitude, config.frequency, config.phase, config.offset])
            self.DeclareVectorOutputPort(
                "d", 1, self._calc_d,
                prerequisites_of_calc={self.time_ticket(), self.numeric_parameter_ticket(NumericParameterIndex(self._p))})
            self.DeclareVectorOutputPort(
                "d_bound", 1, self._calc_bound,
                prerequisites_of_calc={self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.config, converter=converter)

        def _calc_d(self, context, output):
            A, w, ph, off = parameters(context, self._p)
            output.SetFromVector(np.array([off + A * m.sin(w * context.get_time() + ph)]))

        def _calc_bound(self, context, output):
            A, _, _, off = parameters(context, self._p)
            output.SetFromVector(np.array([abs(off) + abs(A)]))

        def set_disturbance(self, context, config: DisturbanceConfig) -> None:
            """Write a new disturbance into ``context`` (this system's context)."""
            context.get_mutable_numeric_parameter(self._p).SetFromVector(
                [config.amplitude, config.frequency, config.phase, config.offset])

    return Impl


DisturbanceSource = DisturbanceSource_[None]
