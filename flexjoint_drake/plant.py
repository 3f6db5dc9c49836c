"""Spong's flexible-joint model, eqs. (2.1)-(2.2); here the one-link arm (3.1).

State x = [q1, q1', q2, q2'] (one block of n entries each; n = 1 here).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import NumericParameterIndex, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from . import _math as m
from . import model
from ._drake import declare_parameter, pack, parameters, unpack
from .config import PlantParameters

__all__ = ["FlexibleJointPlant", "FlexibleJointPlant_", "MEASUREMENT_NAMES", "STATE_NAMES"]

STATE_NAMES = ("q1", "q1_dot", "q2", "q2_dot")
MEASUREMENT_NAMES = ("q1", "q1_dot", "q1_ddot", "q2", "q2_dot")


@TemplateSystem.define("FlexibleJointPlant_")
def FlexibleJointPlant_(T):

    class Impl(LeafSystem_[T]):
        """The flexible-joint plant with true (unknown to the controller) parameters.

        .. pydrake_system::

            name: FlexibleJointPlant
            input_ports:
            - u
            - d
            output_ports:
            - measurement
            - state
            - true_parameters

        ``u`` motor torque [N m], ``d`` input disturbance [N m].
        ``measurement`` = [q1, q1', q1'', q2, q2'] (Assumption 3: the link
        acceleration is measured); q1'' depends on the state only, so the
        port has no direct feedthrough from ``u``. ``state`` = [q1, q1', q2, q2'].
        ``true_parameters`` = [I, J, MgL, k], read by the Lyapunov monitor
        (V needs the true parameters). The true parameters are a numeric
        parameter of the Context: set them with :meth:`set_parameters`.
        """

        def _construct(self, parameters: PlantParameters = PlantParameters(), converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.parameters = parameters
            n = model.N_JOINTS
            self._p = declare_parameter(self, T, parameters.as_tuple())
            self.DeclareContinuousState(4 * n)
            self._u = self.DeclareVectorInputPort("u", n)
            self._d = self.DeclareVectorInputPort("d", n)
            state_and_params = {self.all_state_ticket(), self.numeric_parameter_ticket(NumericParameterIndex(self._p))}
            self.DeclareVectorOutputPort("measurement", 5 * n, self._calc_measurement,
                                         prerequisites_of_calc=state_and_params)
            self.DeclareVectorOutputPort("state", 4 * n, self._calc_state,
                                         prerequisites_of_calc={self.all_state_ticket()})
            self.DeclareVectorOutputPort("true_parameters", 4, self._calc_parameters,
                                         prerequisites_of_calc={self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.parameters, converter=converter)

        def set_parameters(self, context, parameters: PlantParameters) -> None:
            """Write true parameters into this system's ``context``."""
            context.get_mutable_numeric_parameter(self._p).SetFromVector(parameters.as_tuple())

        def get_parameters(self, context) -> PlantParameters:
            vals = m.value(context.get_numeric_parameter(self._p).CopyToVector())
            return PlantParameters(*map(float, vals))

        def _calc_measurement(self, context, output):
            I, J, MgL, k = parameters(context, self._p)
            q1, q1dot, q2, q2dot = unpack(context.get_continuous_state_vector().CopyToVector(), 4)
            q1ddot = model.link_acceleration(I, MgL, k, q1, q2 - q1)
            output.SetFromVector(pack((q1, q1dot, q1ddot, q2, q2dot)))

        def _calc_state(self, context, output):
            output.SetFromVector(context.get_continuous_state_vector().CopyToVector())

        def _calc_parameters(self, context, output):
            output.SetFromVector(context.get_numeric_parameter(self._p).CopyToVector())

        def DoCalcTimeDerivatives(self, context, derivatives):
            I, J, MgL, k = parameters(context, self._p)
            q1, q1dot, q2, q2dot = unpack(context.get_continuous_state_vector().CopyToVector(), 4)
            u = unpack(self._u.Eval(context), 1)[0]
            d = unpack(self._d.Eval(context), 1)[0]
            z = q2 - q1
            derivatives.get_mutable_vector().SetFromVector(pack((
                q1dot, model.link_acceleration(I, MgL, k, q1, z),
                q2dot, model.motor_acceleration(J, k, z, u, d))))

    return Impl


FlexibleJointPlant = FlexibleJointPlant_[None]
