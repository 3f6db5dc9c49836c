"""Step 1 signals and the adaptation law (2.14b) of Case 2.

    e1 = q1 - q1d,  v = q1d' - lambda e1,  r = q1' - v = e1' + lambda e1,  a = v'
    theta_hat' = -Gamma^-1 Y^T r,   Y = [a, sin q1]   (Section 3: th1' = -g1 a r,
                                                       th2' = -g2 sin(q1) r)

The estimator owns the adaptation law: it passes theta_hat and theta_hat'
(port ``theta_hat``) and the dead-zone flag (port ``adaptation``) to the
reference generator, which forms theta_hat'' with the flag, and the tracking
errors (port ``tracking_error``) to the Lyapunov monitor. The port layouts are
the n-link estimator's (flexjoint_drake.nlink) at n = 1.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import NumericParameterIndex, BasicVector_, LeafSystem_, SystemScalarConverter

from . import _batch as batch
from . import _math as m
from ._drake import (apply_mask, declare_parameter, freeze_samples, law_attribute, pack,
                     parameters, require_fused, template_system, unpack)
from .backend import resolve
from .config import Gains
from .tracking import outside_dead_zone, tracking_errors, tracking_signals

__all__ = ["AdaptiveEstimator", "AdaptiveEstimator_", "adaptation_law", "adapting",
           "outside_dead_zone", "dead_zone_radius",
           "THETA_NAMES"]

THETA_NAMES = ("theta_hat_1", "theta_hat_2", "theta_hat_1_dot", "theta_hat_2_dot")


def adaptation_law(q1, q1dot, tracking, g1, g2):
    """(th1', th2', th1'', th2''): (2.14b) while adapting, and its time derivative.

    ``tracking`` = [e1, e1', e1'', r, r', v, a, a'] (:func:`.tracking.tracking_signals`).
    """
    r, rdot, a, adot = tracking[3], tracking[4], tracking[6], tracking[7]
    s, c = m.sin(q1), m.cos(q1)
    return (-g1 * a * r, -g2 * s * r,
            -g1 * (adot * r + a * rdot), -g2 * (c * q1dot * r + s * rdot))


def adapting(e1, e1dot, dead_zone):
    """The ``adaptation`` port: 1 while adapting, 0 inside the Remark 2 dead zone.

    The dead zone is ||[e1, e1']|| <= ``dead_zone`` (a radius; 0: off). The test is
    made on the values (AutoDiffXd: the derivative of the flag is 0), once per
    evaluation, here; the reference generator multiplies theta_hat'' by it.
    """
    if dead_zone <= 0.0:
        return e1 * 0.0 + 1.0
    outside = outside_dead_zone(m.value(e1), m.value(e1dot), dead_zone)
    if isinstance(outside, np.ndarray):
        return e1 * 0.0 + outside.astype(float)
    return e1 * 0.0 + (1.0 if outside else 0.0)


def dead_zone_radius(gains: Gains) -> float:
    """Smallest ||y||, y = [e1, e1'], beyond which V' < 0 despite the boundary layer.

    In the layer |eta| <= delta/phi (after the transient, (2.11)), and for Case 2
    V' = -y^T H y + r eta with H = diag(k_D lambda^2, k_D), r = [lambda, 1] y, so
    V' <= -lmin(H) |y|^2 + sqrt(1 + lambda^2) |y| delta/phi, which is <= 0 once
    |y| >= sqrt(1 + lambda^2) (delta/phi) / lmin(H). (Remark 2, for one link.)
    """
    lmin = min(gains.k_D * gains.lam**2, gains.k_D)
    return math.sqrt(1.0 + gains.lam**2) * (gains.delta / gains.phi) / lmin


@template_system("AdaptiveEstimator_", __name__)
def AdaptiveEstimator_(T):

    class Impl(LeafSystem_[T]):
        """theta_hat as continuous state, driven by the adaptation law (2.14b).

        .. pydrake_system::

            name: AdaptiveEstimator
            input_ports:
            - measurement
            - q1d
            output_ports:
            - tracking_error
            - theta_hat
            - adaptation

        ``tracking_error`` = [e1, e1', e1'', r, r', v, a, a'];
        ``theta_hat`` = [th1, th2, th1', th2'] (th'' needs the link jerk's model,
        which the reference generator has, so it is computed there);
        ``adaptation`` = 1 while adapting, 0 inside the Remark 2 dead zone
        ||[e1, e1']|| <= dead_zone, where th' = 0 (the reference generator reads it
        for th''). These are the n-link estimator's layouts at n = 1.
        Numeric parameter: [lambda, g1, g2, dead_zone]. With ``batch_size`` N
        (an ensemble) every signal has N entries; ``q1d`` is shared.

        n joints: ``AdaptiveEstimator(gains, theta_hat0, law=nlink.laws.estimator_law(reg))`` with the
        resolved n-link gains (a dict, :meth:`~flexjoint_drake.nlink.NLinkGains.resolved`)
        runs (2.14b) / (2.3b) for that arm, the same ports with n entries per signal
        and theta_hat of p entries (:class:`~flexjoint_drake.nlink.systems.NLinkEstimatorLaw`);
        ``gains["case"] == 3`` runs Craig's law (law options ``mask``, ``lower``,
        ``upper``, ``projection``; :class:`~flexjoint_drake.nlink.case3.Case3EstimatorLaw`).
        Float only.
        """

        def _construct(self, gains: Gains = Gains(), theta_hat0=(0.2, 2.0), batch_size: int = 1,
                       converter=None, *, law=None, backend=None):
            # A law's system runs on float only and declares so: an empty scalar converter
            # (Drake then says which conversion it lacks), not a TypeError inside a conversion.
            LeafSystem_[T].__init__(self, converter if law is None else SystemScalarConverter())
            self.backend = resolve(backend)   # the route of the calcs, fixed here (backend.py)
            self._impl, self._law = None, law
            if law is not None:
                self.gains, self.theta_hat0, self.batch_size = gains, theta_hat0, int(batch_size)
                self._impl = law(self, T, self.backend, gains, theta_hat0, self.batch_size)
                self._active = None
                return
            self.gains, self.theta_hat0, self.batch_size = gains, tuple(theta_hat0), int(batch_size)
            N = self.batch_size
            self._p = declare_parameter(self, T, [gains.lam, *gains.gamma_inv, gains.dead_zone])
            self._active = declare_parameter(self, T, np.ones(N)) if N > 1 else None
            self._ones = np.ones(N)
            self.DeclareContinuousState(BasicVector_[T](np.repeat(np.asarray(self.theta_hat0, float), N)))
            self._meas = self.DeclareVectorInputPort("measurement", 5 * N)
            self._qd = self.DeclareVectorInputPort("q1d", 5)
            self._read, self._param = batch.vector_reader(T), batch.parameter_reader(T)
            params = self.numeric_parameter_ticket(NumericParameterIndex(self._p))
            inputs = {self.all_input_ports_ticket(), params}
            self._tracking = self.DeclareVectorOutputPort(
                "tracking_error", 8 * N, self._calc_tracking, prerequisites_of_calc=inputs)
            self._theta = self.DeclareVectorOutputPort(
                "theta_hat", 4 * N, self._calc_theta,
                prerequisites_of_calc=inputs | {self.all_state_ticket()})
            self._adaptation = self.DeclareVectorOutputPort(
                "adaptation", N, self._calc_adaptation, prerequisites_of_calc=inputs)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.theta_hat0, other.batch_size, converter=converter,
                            backend=other.backend, law=other._law)

        __getattr__ = law_attribute

        def _calc_tracking(self, context, output):
            lam = context.get_numeric_parameter(self._p).GetAtIndex(0)
            meas, qd = self._read(self._meas, context), self._read(self._qd, context)
            if batch.use_kernel(meas, 5, self.backend.kernels):
                _tracking_kernel(batch.blocks(meas, 5), qd, lam,
                                 batch.blocks(output.get_mutable_value(), 8))
                return
            q1, q1dot, q1ddot, _, _ = unpack(meas, 5)
            output.SetFromVector(pack(tracking_signals(q1, q1dot, q1ddot, unpack(qd, 5), lam)))

        def _calc_adaptation(self, context, output):
            dz = m.value(context.get_numeric_parameter(self._p).GetAtIndex(3))
            N = self.batch_size
            if dz <= 0.0 and T is float:        # no dead zone: always adapting
                output.SetFromVector(self._ones)
                return
            tracking = self._read(self._tracking, context)
            flag = adapting(tracking[:N], tracking[N:2 * N], dz)
            output.SetFromVector(np.asarray(flag).reshape(N))

        def _calc_theta(self, context, output):
            _, g1, g2, dz = parameters(context, self._p)
            meas = self._read(self._meas, context)
            tracking = self._read(self._tracking, context)
            # without a dead zone the flag is 1: no need to evaluate the adaptation port
            flag = self._read(self._adaptation, context) if m.value(dz) > 0.0 else self._ones
            x = context.get_continuous_state_vector()
            theta = x.get_value() if T is float else x.CopyToVector()
            if batch.use_kernel(meas, 5, self.backend.kernels):
                _theta_kernel(batch.blocks(meas, 5), batch.blocks(tracking, 8), batch.blocks(theta, 2),
                              flag, g1, g2, batch.blocks(output.get_mutable_value(), 4))
                return
            q1, q1dot, _, _, _ = unpack(meas, 5)
            rate1, rate2, _, _ = adaptation_law(q1, q1dot, unpack(tracking, 8), g1, g2)
            flag = unpack(flag, 1)[0]
            output.SetFromVector(pack((*unpack(theta, 2), flag * rate1, flag * rate2)))

        def DoCalcTimeDerivatives(self, context, derivatives):
            if self._impl is not None:
                self._impl.calc_time_derivatives(context, derivatives)
                return
            N = self.batch_size
            rates = self._read(self._theta, context)[2 * N:4 * N]
            # the rates times the 0/1 sample mask, in place
            if batch.use_kernel(rates, 2, self.backend.kernels):
                out = batch.blocks(derivatives.get_mutable_vector().get_mutable_value(), 2)
                np.multiply(batch.blocks(rates, 2), self._param(context, self._active), out=out)
                return
            derivatives.get_mutable_vector().SetFromVector(apply_mask(context, self._active, rates, 2))

        def fused_parameters(self, context):
            """(lambda, g1, g2, dead-zone radius, the 0/1 sample mask (N,)): the numeric
            parameters this ensemble's port calcs read from ``context`` (this system's), for
            the numpy stepper's fused evaluation (:func:`~flexjoint_drake.ensemble.fused_derivatives`)."""
            require_fused(self, self._impl is None and T is float and self.batch_size > 1)
            return (*parameters(context, self._p), self._param(context, self._active).copy())

        def freeze(self, context, samples) -> None:
            """Stop adaptation for the given samples of an ensemble."""
            if self._impl is not None:
                return self._impl.freeze(context, samples)
            freeze_samples(context, self._active, samples)

    return Impl


AdaptiveEstimator = AdaptiveEstimator_[None]

batch.jitable(tracking_errors)
batch.jitable(tracking_signals)
batch.jitable(adaptation_law)
batch.jitable(outside_dead_zone)


@batch.kernel
def _tracking_kernel(meas, qd, lam, out):
    """Ensemble tracking errors: :func:`tracking_signals` per sample (column)."""
    for i in range(meas.shape[1]):
        (out[0, i], out[1, i], out[2, i], out[3, i], out[4, i], out[5, i], out[6, i],
         out[7, i]) = tracking_signals(meas[0, i], meas[1, i], meas[2, i], qd, lam)


@batch.kernel
def _theta_kernel(meas, tracking, theta, flag, g1, g2, out):
    """Ensemble theta_hat port: the state and flag times :func:`adaptation_law` per sample."""
    for i in range(meas.shape[1]):
        out[0, i], out[1, i] = theta[0, i], theta[1, i]
        rate1, rate2, _, _ = adaptation_law(
            meas[0, i], meas[1, i], (tracking[0, i], tracking[1, i], tracking[2, i], tracking[3, i],
                                     tracking[4, i], tracking[5, i], tracking[6, i], tracking[7, i]),
            g1, g2)
        out[2, i], out[3, i] = flag[i] * rate1, flag[i] * rate2
