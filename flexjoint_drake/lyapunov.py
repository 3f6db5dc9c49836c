"""Step 3: the closed-loop Lyapunov function of the one-link example (Case 2).

    V  = 1/2 (I/k) r^2 + lambda k_D e1^2 + 1/2 (th~1^2/g1 + th~2^2/g2),  th~ = theta_hat - theta
    V' = -k_D e1'^2 - k_D lambda^2 e1^2 + r eta          (exact, along the plant)
         + th~^T (Gamma th' + Y^T r)                      (0 except in the dead zone)

Derivation: (I/k) r' = (I/k)(q1'' - a) = z - (MgL/k) sin q1 - (I/k) a
= zd + eta - Y theta = Y th~ - k_D r + eta; the adaptation law cancels r Y th~;
P = 2 lambda k_D gives d/dt(lambda k_D e1^2) = 2 lambda k_D e1 e1'. In ideal
sliding eta = 0 and V' <= 0 ((2.9b)); with the boundary layer |eta| <= delta/phi
and r eta is the term that can make V rise. Inside the Remark 2 dead zone th' = 0 and
the last term (which the adaptation law makes 0) is kept. The same V and V' are the
n-link monitor's (flexjoint_drake.nlink) at n = 1, and its port layouts.
"""

from __future__ import annotations

from pydrake.systems.framework import NumericParameterIndex, LeafSystem_, SystemScalarConverter

from . import _batch as batch
from . import _math as m
from ._drake import (declare_parameter, law_attribute, pack, parameters, require_fused,
                     template_system, unpack)
from .backend import resolve
from .config import Gains

__all__ = ["LyapunovMonitor", "LyapunovMonitor_", "lyapunov_function", "lyapunov_derivative",
           "LYAPUNOV_NAMES"]

LYAPUNOV_NAMES = ("V", "V_dot", "r_eta")


def lyapunov_function(e1, r, theta_hat, true_params, lam, k_D, g1, g2):
    """V of the one-link example; ``true_params`` = (I, MgL, J, k) (the plant's port)."""
    I, MgL, _, k = true_params
    t1, t2 = theta_hat[0] - I / k, theta_hat[1] - MgL / k
    return 0.5 * (I / k) * r * r + lam * k_D * e1 * e1 + 0.5 * (t1 * t1 / g1 + t2 * t2 / g2)


batch.jitable(lyapunov_function)   # the fused log of the numpy stepper (ensemble.py)


def lyapunov_derivative(q1, tracking, theta_hat, true_params, eta, lam, k_D, g1, g2):
    """(V', r eta): the exact V' along the plant, and its boundary-layer term.

    ``tracking`` = [e1, e1', e1'', r, r', v, a, a']; ``theta_hat`` = [th1, th2, th1', th2'].
    The last term th~^T (Gamma th' + Y^T r), Y = [a, sin q1], is 0 while the law
    (2.14b) runs and -th~^T Gamma th'_law inside the dead zone (th' = 0).
    """
    e1, e1dot, r, a = tracking[0], tracking[1], tracking[3], tracking[6]
    I, MgL, _, k = true_params
    t1, t2 = theta_hat[0] - I / k, theta_hat[1] - MgL / k
    frozen = t1 * (theta_hat[2] / g1 + a * r) + t2 * (theta_hat[3] / g2 + m.sin(q1) * r)
    r_eta = r * eta
    return -k_D * e1dot * e1dot - k_D * lam * lam * e1 * e1 + r_eta + frozen, r_eta


@template_system("LyapunovMonitor_", __name__)
def LyapunovMonitor_(T):

    class Impl(LeafSystem_[T]):
        """V(t), the exact V'(t) and the boundary-layer term r eta, as a port.

        .. pydrake_system::

            name: LyapunovMonitor
            input_ports:
            - measurement
            - tracking_error
            - theta_hat
            - sliding
            - true_parameters
            output_ports:
            - lyapunov

        ``lyapunov`` = [V, V', r eta]. ``true_parameters`` = [I, MgL, J, k]
        (theta_r = [I, MgL], J, K: the n-link plant's layout at n = 1).
        Numeric parameter: [lambda, k_D, g1, g2] (the same gains as the
        controller's; the diagram builder keeps them equal). With
        ``batch_size`` N every signal has N entries (one V per sample).

        n joints: ``LyapunovMonitor(gains, law=nlink.laws.monitor_law(reg))`` gives V and V' of Case 1
        or 2 for that arm (:class:`~flexjoint_drake.nlink.systems.NLinkMonitorLaw`),
        ``gains["case"] == 3`` those of Craig's law (option ``mask``;
        :class:`~flexjoint_drake.nlink.case3.Case3MonitorLaw`). Float only.
        """

        def _construct(self, gains: Gains = Gains(), batch_size: int = 1, converter=None, *,
                       law=None, backend=None):
            # A law's system runs on float only and declares so: an empty scalar converter
            # (Drake then says which conversion it lacks), not a TypeError inside a conversion.
            LeafSystem_[T].__init__(self, converter if law is None else SystemScalarConverter())
            self.backend = resolve(backend)   # the route of the calcs, fixed here (backend.py)
            self._impl, self._law = None, law
            if law is not None:
                self.gains, self.batch_size = gains, int(batch_size)
                self._impl = law(self, T, self.backend, gains, self.batch_size)
                return
            self.gains, self.batch_size = gains, int(batch_size)
            N = self.batch_size
            self._p = declare_parameter(self, T, [gains.lam, gains.k_D, *gains.gamma_inv])
            self._ports = [self.DeclareVectorInputPort(name, size * N) for name, size in (
                ("measurement", 5), ("tracking_error", 8), ("theta_hat", 4), ("sliding", 6),
                ("true_parameters", 4))]
            self.DeclareVectorOutputPort(
                "lyapunov", 3 * N, self._calc,
                prerequisites_of_calc={self.all_input_ports_ticket(),
                                       self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.batch_size, converter=converter,
                            backend=other.backend, law=other._law)

        __getattr__ = law_attribute

        def fused_parameters(self, context) -> tuple:
            """(lambda, k_D, g1, g2): the numeric parameter this one-joint ensemble's port calc
            reads from ``context`` (this system's), for the numpy stepper's fused evaluation
            (:func:`~flexjoint_drake.ensemble.fused_derivatives`)."""
            require_fused(self, self._law is None and T is float and self.batch_size > 1)
            return tuple(parameters(context, self._p))

        def set_gains(self, context, gains: Gains) -> None:
            context.get_mutable_numeric_parameter(self._p).SetFromVector(
                [gains.lam, gains.k_D, *gains.gamma_inv])

        def _calc(self, context, output):
            lam, k_D, g1, g2 = parameters(context, self._p)
            meas, tracking, theta, sliding, params = (
                unpack(port.Eval(context), size) for port, size in zip(self._ports, (5, 8, 4, 6, 4)))
            V = lyapunov_function(tracking[0], tracking[3], theta, params, lam, k_D, g1, g2)
            V_dot, r_eta = lyapunov_derivative(meas[0], tracking, theta, params, sliding[1],
                                               lam, k_D, g1, g2)
            output.SetFromVector(pack((V, V_dot, r_eta)))

    return Impl


LyapunovMonitor = LyapunovMonitor_[None]
