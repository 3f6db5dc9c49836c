"""Spong's flexible-joint model, eqs. (2.1)-(2.2); here the one-link arm (3.1).

State x = [q1, q1', q2, q2'] (one block of n entries each; n = 1 here).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from pydrake.systems.framework import NumericParameterIndex, LeafSystem_, SystemScalarConverter

from . import _batch as batch
from . import _math as m
from . import model
from .backend import resolve
from ._drake import (apply_mask, declare_parameter, freeze_samples, law_attribute, pack,
                     require_fused, template_system, unpack)
from .config import PlantParameters

__all__ = ["FlexibleJointPlant", "FlexibleJointPlant_", "MEASUREMENT_NAMES", "STATE_NAMES"]

STATE_NAMES = ("q1", "q1_dot", "q2", "q2_dot")
MEASUREMENT_NAMES = ("q1", "q1_dot", "q1_ddot", "q2", "q2_dot")


@template_system("FlexibleJointPlant_", __name__)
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
        ``true_parameters`` = [I, MgL, J, k] (theta_r = [I, MgL], then J and K:
        the n-link plant's layout at n = 1), read by the Lyapunov monitor
        (V needs the true parameters). The true parameters are a numeric
        parameter of the Context: set them with :meth:`set_parameters`.

        Ensembles: given a list of N parameter sets, the plant simulates N
        independent copies (one per sample); every port and the state then
        hold N entries per signal, signal by signal ([q1 of all samples, q1'
        of all samples, ...]).

        n joints: ``FlexibleJointPlant(law=nlink.laws.plant_law(reg, theta_r, J, K))``
        with a derived rigid model ``reg`` (:mod:`flexjoint_drake.rigid`) simulates
        (2.1)-(2.2) for that arm (float only): the same ports with n entries per
        signal (``true_parameters`` = [theta_r (p), J (n), K (n)]; ``K`` a scalar
        means K = k I). See :class:`flexjoint_drake.nlink.systems.NLinkPlantLaw`.
        """

        def _construct(self, parameters: PlantParameters | Sequence[PlantParameters] = PlantParameters(),
                       converter=None, *, law=None, backend=None):
            # A law's system runs on float only and declares so: an empty scalar converter
            # (Drake then says which conversion it lacks), not a TypeError inside a conversion.
            LeafSystem_[T].__init__(self, converter if law is None else SystemScalarConverter())
            self.backend = resolve(backend)   # the route of the calcs, fixed here (backend.py)
            self._impl, self._law = None, law
            if law is not None:
                self._impl = law(self, T, self.backend)
                self.parameters, self.samples, self._active = None, [None] * self._impl.N, None
                return
            self.parameters = parameters
            self.samples = _as_list(parameters)
            N = len(self.samples)
            n = model.N_JOINTS * N
            self._p = declare_parameter(self, T, _stack(self.samples))
            # Ensembles: a 0/1 mask per sample; a frozen sample (0) keeps its state.
            self._active = declare_parameter(self, T, np.ones(N)) if N > 1 else None
            self.DeclareContinuousState(4 * n)
            self._u = self.DeclareVectorInputPort("u", n)
            self._d = self.DeclareVectorInputPort("d", n)
            self._read, self._param = batch.vector_reader(T), batch.parameter_reader(T)
            state_and_params = {self.all_state_ticket(), self.numeric_parameter_ticket(NumericParameterIndex(self._p))}
            self._meas = self.DeclareVectorOutputPort("measurement", 5 * n, self._calc_measurement,
                                                      prerequisites_of_calc=state_and_params)
            self.DeclareVectorOutputPort("state", 4 * n, self._calc_state,
                                         prerequisites_of_calc={self.all_state_ticket()})
            self.DeclareVectorOutputPort("true_parameters", 4 * N, self._calc_parameters,
                                         prerequisites_of_calc={self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.parameters, converter=converter, backend=other.backend,
                            law=other._law)

        __getattr__ = law_attribute

        @property
        def batch_size(self) -> int:
            return len(self.samples)

        def set_parameters(self, context, parameters, *args) -> None:
            """Write true parameters (one set, or one per sample) into this system's ``context``.

            Regressor model: ``set_parameters(context, theta_r, J, K)``.
            """
            if self._impl is not None:
                return self._impl.set_parameters(context, parameters, *args)
            samples = _as_list(parameters)
            if len(samples) != self.batch_size:
                raise ValueError(f"plant simulates {self.batch_size} samples, got {len(samples)} "
                                 "parameter sets")
            context.get_mutable_numeric_parameter(self._p).SetFromVector(_stack(samples))

        def get_parameters(self, context):
            """The true parameters in ``context`` (a list when batch_size > 1).

            Regressor model: (theta_r, J, K), K the (n,) diagonal.
            """
            if self._impl is not None:
                return self._impl.get_parameters(context)
            vals = np.asarray(m.value(context.get_numeric_parameter(self._p).CopyToVector()))
            out = [PlantParameters(I=float(I), J=float(J), MgL=float(MgL), k=float(k))
                   for I, MgL, J, k in vals.reshape(4, -1).T]
            return out[0] if self.batch_size == 1 else out

        def _calc_measurement(self, context, output):
            p = self._param(context, self._p)
            x = self._continuous_state(context)
            if batch.use_kernel(x, 4, self.backend.kernels):
                _measurement_kernel(batch.blocks(p, 4), batch.blocks(x, 4),
                                    batch.blocks(output.get_mutable_value(), 5))
                return
            I, MgL, _, k = unpack(p, 4)
            q1, q1dot, q2, q2dot = unpack(x, 4)
            q1ddot = model.link_acceleration(I, MgL, k, q1, q2 - q1)
            output.SetFromVector(pack((q1, q1dot, q1ddot, q2, q2dot)))

        def _continuous_state(self, context):
            x = context.get_continuous_state_vector()
            return x.get_value() if T is float else x.CopyToVector()

        def _calc_state(self, context, output):
            output.SetFromVector(context.get_continuous_state_vector().CopyToVector())

        def _calc_parameters(self, context, output):
            output.SetFromVector(context.get_numeric_parameter(self._p).CopyToVector())

        def DoCalcTimeDerivatives(self, context, derivatives):
            if self._impl is not None:
                self._impl.calc_time_derivatives(context, derivatives)
                return
            # q1'' is the measurement's (computed once per state; the controller has read it)
            p = self._param(context, self._p)
            x = self._continuous_state(context)
            meas = self._read(self._meas, context)
            u, d = self._read(self._u, context), self._read(self._d, context)
            if batch.use_kernel(x, 4, self.backend.kernels):
                _derivative_kernel(batch.blocks(p, 4), batch.blocks(x, 4), meas[2 * len(u):3 * len(u)],
                                   u, d, self._param(context, self._active),
                                   batch.blocks(derivatives.get_mutable_vector().get_mutable_value(), 4))
                return
            _, _, J, k = unpack(p, 4)
            q1, q1dot, q2, q2dot = unpack(x, 4)
            q1ddot = unpack(meas, 5)[2]
            xdot = pack((q1dot, q1ddot, q2dot,
                         model.motor_acceleration(J, k, q2 - q1, unpack(u, 1)[0], unpack(d, 1)[0])))
            derivatives.get_mutable_vector().SetFromVector(apply_mask(context, self._active, xdot, 4))

        def fused_parameters(self, context):
            """(true parameters (4, N): rows I, MgL, J, k; the 0/1 sample mask (N,)): the
            numeric parameters this ensemble's port calcs read from ``context`` (this
            system's), copied, for the numpy stepper's fused evaluation
            (:func:`~flexjoint_drake.ensemble.fused_derivatives`)."""
            require_fused(self, self._impl is None and T is float and self.batch_size > 1)
            return (batch.blocks(self._param(context, self._p).copy(), 4),
                    self._param(context, self._active).copy())

        def freeze(self, context, samples) -> None:
            """Stop the dynamics of the given samples of an ensemble (their state is kept)."""
            if self._impl is not None:
                return self._impl.freeze(context, samples)
            freeze_samples(context, self._active, samples)

    return Impl


FlexibleJointPlant = FlexibleJointPlant_[None]

batch.jitable(model.link_acceleration)
batch.jitable(model.motor_acceleration)


@batch.kernel
def _measurement_kernel(p, x, out):
    """Ensemble measurement: per sample (column), as the calc's scalar path."""
    for i in range(x.shape[1]):
        out[0, i], out[1, i], out[3, i], out[4, i] = x[0, i], x[1, i], x[2, i], x[3, i]
        out[2, i] = model.link_acceleration(p[0, i], p[1, i], p[3, i], x[0, i], x[2, i] - x[0, i])


@batch.kernel
def _derivative_kernel(p, x, q1ddot, u, d, active, out):
    """Ensemble time derivatives times the 0/1 sample mask ``active``, per sample."""
    for i in range(x.shape[1]):
        a = active[i]
        out[0, i], out[1, i], out[2, i] = x[1, i] * a, q1ddot[i] * a, x[3, i] * a
        out[3, i] = model.motor_acceleration(p[2, i], p[3, i], x[2, i] - x[0, i], u[i], d[i]) * a


def _as_list(parameters) -> list:
    if isinstance(parameters, PlantParameters):
        return [parameters]
    samples = list(parameters)
    if not samples or not all(isinstance(p, PlantParameters) for p in samples):
        raise TypeError("parameters must be a PlantParameters or a non-empty sequence of them")
    return samples


def _stack(samples) -> list:
    """[I of every sample, MgL of every sample, J ..., k ...] (the true_parameters layout)."""
    return [getattr(p, name) for name in ("I", "MgL", "J", "k") for p in samples]
