"""The adaptive reference signal zd of Case 2 (2.14a), (3.3), and its derivatives.

    zd   = th1 a + th2 sin q1 - k_D r                                   (3.3)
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

from pydrake.systems.framework import NumericParameterIndex, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from . import _batch as batch
from . import _math as m
from . import model
from ._drake import declare_parameter, pack, parameters, unpack
from .config import Gains, ParameterBox

__all__ = ["ReferenceGenerator", "ReferenceGenerator_", "reference_signal", "ZD_NAMES"]

ZD_NAMES = ("zd", "zd_dot", "zd_ddot_0", "F")


def reference_signal(meas, qd, tracking, theta, lam, k_D, nominal, a_z, a_g):
    """(zd, zd', zd''_0, F) from the measurement, q1d, tracking errors and theta_hat.

    ``nominal`` = (I0, MgL0, k0); ``theta`` = (th1, th2, th1', th2', th1'', th2'').
    """
    q1, q1dot, q1ddot, q2, q2dot = meas
    _, _, e1ddot, r, rdot, a, adot = tracking
    th1, th2, th1d, th2d, th1dd, th2dd = theta
    s, c = m.sin(q1), m.cos(q1)
    zdot = q2dot - q1dot
    e1dddot = model.link_jerk(*nominal, q1, q1dot, zdot) - qd[3]
    addot = qd[4] - lam * e1dddot
    rddot = e1dddot + lam * e1ddot
    zd = th1 * a + th2 * s - k_D * r
    zd_dot = th1d * a + th1 * adot + th2d * s + th2 * c * q1dot - k_D * rdot
    zd_ddot0 = (th1dd * a + 2.0 * th1d * adot + th1 * addot + th2dd * s
                + 2.0 * th2d * c * q1dot + th2 * (c * q1ddot - s * q1dot * q1dot) - k_D * rddot)
    F = m.abs(lam * th1 + k_D) * (a_z * m.abs(zdot) + a_g * m.abs(c * q1dot))
    return zd, zd_dot, zd_ddot0, F


def _parameter_values(gains: Gains, box: ParameterBox):
    a_z, a_g = model.jerk_deviation_coefficients(box)
    nom = box.nominal
    return [gains.lam, gains.k_D, nom.I, nom.MgL, nom.k, a_z, a_g]


@TemplateSystem.define("ReferenceGenerator_")
def ReferenceGenerator_(T):

    class Impl(LeafSystem_[T]):
        """zd (Step 1) and the derivatives the sliding controller needs (Step 2).

        .. pydrake_system::

            name: ReferenceGenerator
            input_ports:
            - measurement
            - q1d
            - tracking_error
            - theta_hat
            output_ports:
            - zd

        ``zd`` = [zd, zd', zd''_0, F]: the reference, its first derivative, its
        second derivative with the nominal-model link jerk, and the bound F on
        |zd'' - zd''_0| over the parameter box. Numeric parameter:
        [lambda, k_D, I0, MgL0, k0, A_z, A_g]. With ``batch_size`` N every signal
        has N entries (``q1d`` is shared).
        """

        def _construct(self, gains: Gains = Gains(), box: ParameterBox = ParameterBox(),
                       batch_size: int = 1, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.gains, self.box, self.batch_size = gains, box, int(batch_size)
            N = self.batch_size
            self._p = declare_parameter(self, T, _parameter_values(gains, box))
            self._inputs = [self.DeclareVectorInputPort(name, size) for name, size in (
                ("measurement", 5 * N), ("q1d", 5), ("tracking_error", 7 * N), ("theta_hat", 6 * N))]
            self._read = batch.vector_reader(T)
            self.DeclareVectorOutputPort(
                "zd", 4 * N, self._calc,
                prerequisites_of_calc={self.all_input_ports_ticket(),
                                       self.numeric_parameter_ticket(NumericParameterIndex(self._p))})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.box, other.batch_size, converter=converter)

        def set_design(self, context, gains: Gains, box: ParameterBox) -> None:
            """Write new gains / parameter box into this system's ``context``."""
            context.get_mutable_numeric_parameter(self._p).SetFromVector(_parameter_values(gains, box))

        def _calc(self, context, output):
            lam, k_D, I0, MgL0, k0, a_z, a_g = parameters(context, self._p)
            meas, qd, tracking, theta = (self._read(port, context) for port in self._inputs)
            if batch.use_kernel(meas, 5):
                _reference_kernel(batch.blocks(meas, 5), qd, batch.blocks(tracking, 7),
                                  batch.blocks(theta, 6), lam, k_D, I0, MgL0, k0, a_z, a_g,
                                  batch.blocks(output.get_mutable_value(), 4))
                return
            meas, qd, tracking, theta = (unpack(x, size) for x, size
                                         in zip((meas, qd, tracking, theta), (5, 5, 7, 6)))
            out = reference_signal(meas, qd, tracking, theta, lam, k_D, (I0, MgL0, k0), a_z, a_g)
            output.SetFromVector(pack(out))

    return Impl


ReferenceGenerator = ReferenceGenerator_[None]

batch.jitable(model.link_jerk)
batch.jitable(reference_signal)


@batch.kernel
def _reference_kernel(meas, qd, tracking, theta, lam, k_D, I0, MgL0, k0, a_z, a_g, out):
    """Ensemble zd port: :func:`reference_signal` per sample (column)."""
    for i in range(meas.shape[1]):
        out[0, i], out[1, i], out[2, i], out[3, i] = reference_signal(
            (meas[0, i], meas[1, i], meas[2, i], meas[3, i], meas[4, i]), qd,
            (tracking[0, i], tracking[1, i], tracking[2, i], tracking[3, i], tracking[4, i],
             tracking[5, i], tracking[6, i]),
            (theta[0, i], theta[1, i], theta[2, i], theta[3, i], theta[4, i], theta[5, i]),
            lam, k_D, (I0, MgL0, k0), a_z, a_g)
