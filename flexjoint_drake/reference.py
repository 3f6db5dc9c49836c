"""The adaptive reference signal zd of Case 2 (2.14a), (3.3), and its derivatives.

    zd   = th1 a + th2 sin q1 - k_D r                                   (3.3)
    th'' = d/dt of (2.14b) (estimator.adaptation_law), times the dead-zone flag
    zd'  = th1' a + th1 a' + th2' sin q1 + th2 cos(q1) q1' - k_D r'
    zd'' = th1'' a + 2 th1' a' + th1 a'' + th2'' sin q1 + 2 th2' cos(q1) q1'
           + th2 (cos(q1) q1'' - sin(q1) q1'^2) - k_D r''
    with a'' = q1d'''' - lambda e1''',  r'' = e1''' + lambda e1'',  e1''' = q1''' - q1d'''.

zd'' contains the link jerk q1''', which is not measured. It is replaced by
the nominal-model jerk q1'''_0 = (k0 z' - MgL0 cos(q1) q1')/I0 (model.link_jerk),
which gives zd''_0. Since zd'' is affine in q1''' with coefficient
Psi = -(lambda th1 + k_D), the error is zd'' - zd''_0 = Psi (q1''' - q1'''_0),
bounded over the parameter box by

    F = |lambda th1 + k_D| (A_z |z'| + A_g |cos(q1) q1'|)      (model.jerk_deviation_coefficients)

and f - f0 = -(zd'' - zd''_0) (see sliding.py), so |f - f0| <= F.
"""

from __future__ import annotations

from pydrake.systems.framework import NumericParameterIndex, LeafSystem_, SystemScalarConverter

from . import _batch as batch
from . import _math as m
from . import model
from ._drake import (declare_parameter, law_attribute, pack, parameters, require_fused,
                     template_system, unpack)
from .backend import resolve
from .config import Gains, ParameterBox
from .estimator import adaptation_law
from .tracking import reference_jet, tracking_signals

__all__ = ["ReferenceGenerator", "ReferenceGenerator_", "reference_signal", "ZD_NAMES"]

ZD_NAMES = ("zd", "zd_dot", "zd_ddot_0", "F")


def reference_signal(meas, qd, theta, adapt, lam, k_D, g1, g2, nominal, a_z, a_g):
    """(zd, zd', zd''_0, F) from the measurement, q1d, theta_hat and the adaptation flag.

    ``nominal`` = (I0, MgL0, k0); ``theta`` = (th1, th2, th1', th2'); ``adapt`` the
    estimator's ``adaptation`` flag (0 in the dead zone, where th' = 0 and so th'' = 0).
    The tracking errors are formed here from ``meas`` and ``qd`` (3 subtractions and
    products each), as in the n-link reference, rather than read from a port.
    """
    q1, q1dot, q1ddot, q2, q2dot = meas
    tracking = tracking_signals(q1, q1dot, q1ddot, qd, lam)
    e1ddot, r, rdot, a, adot = tracking[2], tracking[3], tracking[4], tracking[6], tracking[7]
    th1, th2, th1d, th2d = theta
    _, _, th1dd, th2dd = adaptation_law(q1, q1dot, tracking, g1, g2)
    th1dd, th2dd = adapt * th1dd, adapt * th2dd
    s, c = m.sin(q1), m.cos(q1)
    zdot = q2dot - q1dot
    e1dddot = model.link_jerk(*nominal, q1, q1dot, zdot) - qd[3]
    addot = qd[4] - lam * e1dddot
    zd, zd_dot, zd_ddot0 = reference_jet(   # Y theta_hat = th1 a + th2 sin q1 and its jet
        th1 * a + th2 * s,
        th1d * a + th1 * adot + th2d * s + th2 * c * q1dot,
        (th1dd * a + 2.0 * th1d * adot + th1 * addot + th2dd * s
         + 2.0 * th2d * c * q1dot + th2 * (c * q1ddot - s * q1dot * q1dot)),
        k_D, lam, r, rdot, e1ddot, e1dddot)
    F = m.abs(lam * th1 + k_D) * (a_z * m.abs(zdot) + a_g * m.abs(c * q1dot))
    return zd, zd_dot, zd_ddot0, F


def _parameter_values(gains: Gains, box: ParameterBox):
    a_z, a_g = model.jerk_deviation_coefficients(box)
    nom = box.nominal
    return [gains.lam, gains.k_D, *gains.gamma_inv, nom.I, nom.MgL, nom.k, a_z, a_g]


@template_system("ReferenceGenerator_", __name__)
def ReferenceGenerator_(T):

    class Impl(LeafSystem_[T]):
        """zd (Step 1) and the derivatives the sliding controller needs (Step 2).

        .. pydrake_system::

            name: ReferenceGenerator
            input_ports:
            - measurement
            - q1d
            - theta_hat
            - adaptation
            output_ports:
            - zd

        ``zd`` = [zd, zd', zd''_0, F]: the reference, its first derivative, its
        second derivative with the nominal-model link jerk, and the bound F on
        |zd'' - zd''_0| over the parameter box. ``theta_hat`` = [th, th'] and
        ``adaptation`` (0 in the Remark 2 dead zone) are the estimator's; th'' is
        formed here. Numeric parameter: [lambda, k_D, g1, g2, I0, MgL0, k0, A_z, A_g].
        With ``batch_size`` N every signal has N entries (``q1d`` is shared).

        n joints: ``ReferenceGenerator(gains, box, law=nlink.laws.reference_law(reg))`` with resolved n-link
        gains and an :class:`~flexjoint_drake.nlink.NLinkBox` forms (2.14a) or, Case 1
        (option ``K``, the known stiffness), (2.3a) for that arm, with F from the box's
        vertices or its linear bound (:class:`~flexjoint_drake.nlink.systems.NLinkReferenceLaw`);
        ``gains["case"] == 3`` forms (2.16) (option ``mask``, a ``Case3Box``;
        :class:`~flexjoint_drake.nlink.case3.Case3ReferenceLaw`). Float only.
        """

        def _construct(self, gains: Gains = Gains(), box: ParameterBox = ParameterBox(),
                       batch_size: int = 1, converter=None, *, law=None, backend=None):
            # A law's system runs on float only and declares so: an empty scalar converter
            # (Drake then says which conversion it lacks), not a TypeError inside a conversion.
            LeafSystem_[T].__init__(self, converter if law is None else SystemScalarConverter())
            self.backend = resolve(backend)   # the route of the calcs, fixed here (backend.py)
            self._impl, self._law = None, law
            if law is not None:
                self.gains, self.box, self.batch_size = gains, box, int(batch_size)
                self._impl = law(self, T, self.backend, gains, box, self.batch_size)
                return
            self.gains, self.box, self.batch_size = gains, box, int(batch_size)
            N = self.batch_size
            self._p = declare_parameter(self, T, _parameter_values(gains, box))
            self._inputs = [self.DeclareVectorInputPort(name, size) for name, size in (
                ("measurement", 5 * N), ("q1d", 5), ("theta_hat", 4 * N), ("adaptation", N))]
            self._read = batch.vector_reader(T)
            self.DeclareVectorOutputPort(
                "zd", 4 * N, self._calc,
                prerequisites_of_calc={self.all_input_ports_ticket(),
                                       self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.box, other.batch_size, converter=converter,
                            backend=other.backend, law=other._law)

        __getattr__ = law_attribute

        def set_design(self, context, gains: Gains, box: ParameterBox) -> None:
            """Write new gains / parameter box into this system's ``context``."""
            context.get_mutable_numeric_parameter(self._p).SetFromVector(_parameter_values(gains, box))

        def _calc(self, context, output):
            lam, k_D, g1, g2, I0, MgL0, k0, a_z, a_g = parameters(context, self._p)
            meas, qd, theta, adapt = (self._read(port, context) for port in self._inputs)
            if batch.use_kernel(meas, 5, self.backend.kernels):
                _reference_kernel(batch.blocks(meas, 5), qd, batch.blocks(theta, 4), adapt,
                                  lam, k_D, g1, g2, I0, MgL0, k0, a_z, a_g,
                                  batch.blocks(output.get_mutable_value(), 4))
                return
            meas, qd, theta, adapt = (unpack(x, size) for x, size
                                      in zip((meas, qd, theta, adapt), (5, 5, 4, 1)))
            out = reference_signal(meas, qd, theta, adapt[0], lam, k_D, g1, g2, (I0, MgL0, k0),
                                   a_z, a_g)
            output.SetFromVector(pack(out))

        def fused_parameters(self, context) -> tuple:
            """(lambda, k_D, g1, g2, I0, MgL0, k0, A_z, A_g): the numeric parameter this
            ensemble's port calc reads from ``context`` (this system's), for the numpy
            stepper's fused evaluation (:func:`~flexjoint_drake.ensemble.fused_derivatives`)."""
            require_fused(self, self._impl is None and T is float and self.batch_size > 1)
            return tuple(parameters(context, self._p))

    return Impl


ReferenceGenerator = ReferenceGenerator_[None]

batch.jitable(model.link_jerk)
batch.jitable(reference_jet)
batch.jitable(reference_signal)


@batch.kernel
def _reference_kernel(meas, qd, theta, adapt, lam, k_D, g1, g2, I0, MgL0, k0, a_z, a_g, out):
    """Ensemble zd port: :func:`reference_signal` per sample (column)."""
    for i in range(meas.shape[1]):
        out[0, i], out[1, i], out[2, i], out[3, i] = reference_signal(
            (meas[0, i], meas[1, i], meas[2, i], meas[3, i], meas[4, i]), qd,
            (theta[0, i], theta[1, i], theta[2, i], theta[3, i]), adapt[i],
            lam, k_D, g1, g2, (I0, MgL0, k0), a_z, a_g)
