"""Step 2: the sliding controller that drives eta = z - zd to zero, (2.4)-(2.7), (3.4)-(3.5).

    eta = z - zd,  z = q2 - q1,  sigma = eta' + phi eta                     (3.4)
    sigma' = phi eta' + z'' - zd'',  z'' = q2'' - q1'' = J^-1 (u + d - k z) - q1''
           = f + J^-1 (u - k z + d),   f = phi eta' - q1'' - zd''           (3.5)
    f0 = phi eta' - q1'' - zd''_0   (nominal link jerk; see reference.py)
    u  = k0 z + J0 (-f0 - k_s sw(sigma)),   sw = sat(sigma/delta) or sgn(sigma)

The term -q1'' comes from z'' = q2'' - q1''. Switching gain (derived here; the
print is garbled): multiplying sigma' by J/J0 > 0,

    (J/J0) sigma' = (J/J0)(f - f0) + (J/J0 - 1) f0 + ((k0 - k) z + d)/J0 - k_s sw,

so with |f - f0| <= F (over the box), J <= Jmax, |J - J0| <= dJ, |k - k0| <= dk,
|d| <= d_bound, the gain

    k_s = (Jmax/J0)(F + eps) + (dJ/J0)|f0| + (dk |z| + d_bound)/J0

gives sigma sigma' <= -(J0/J)(Jmax/J0) eps |sigma| <= -eps |sigma| wherever
sw = sgn(sigma) (outside the boundary layer): the reaching condition, for every
plant in the box.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import (
    NumericParameterIndex,
    EventStatus, LeafSystem_, UnrestrictedUpdateEvent_, WitnessFunctionDirection)

from . import _batch as batch
from . import _math as m
from ._drake import declare_parameter, pack, parameters, require_fused, template_system, unpack
from .backend import resolve
from .config import ConfigError, Gains, ParameterBox, check_values

__all__ = ["SlidingController", "SlidingController_", "switching_gain", "sliding_control",
           "SLIDING_NAMES"]

SLIDING_NAMES = ("sigma", "eta", "eta_dot", "k_s", "f0", "u")


def switching_gain(F, f0, z, d_bound, J0, dJ, Jmax, dk, eps):
    """k_s = (Jmax/J0)(F + eps) + (dJ/J0)|f0| + (dk |z| + d_bound)/J0."""
    return (Jmax / J0) * (F + eps) + (dJ / J0) * m.abs(f0) + (dk * m.abs(z) + d_bound) / J0


def sliding_control(meas, zd_port, d_bound, phi, delta, eps, J0, dJ, Jmax, k0, dk, switching):
    """(u, sigma, eta, eta', k_s, f0) of the Kwan-Yeung sliding law (``switching``: "sat" or "sign")."""
    return _sliding_law(meas, zd_port, d_bound, phi, delta, eps, J0, dJ, Jmax, k0, dk,
                        switching == "sat")


def _sliding_law(meas, zd_port, d_bound, phi, delta, eps, J0, dJ, Jmax, k0, dk, saturate):
    """:func:`sliding_control` with the switching as a flag (compiled kernels test a bool
    per sample far faster than a string)."""
    q1, q1dot, q1ddot, q2, q2dot = meas
    zd, zd_dot, zd_ddot0, F = zd_port
    z, zdot = q2 - q1, q2dot - q1dot
    eta, eta_dot = z - zd, zdot - zd_dot
    sigma = eta_dot + phi * eta
    f0 = phi * eta_dot - q1ddot - zd_ddot0
    k_s = switching_gain(F, f0, z, d_bound, J0, dJ, Jmax, dk, eps)
    sw = m.sat(sigma / delta) if saturate else m.sign(sigma)
    u = k0 * z + J0 * (-f0 - k_s * sw)
    return u, sigma, eta, eta_dot, k_s, f0


#: The sliding controller's numeric parameter, in order (one value per joint).
PARAMETER_NAMES = ("phi", "delta", "eps", "J0", "dJ", "Jmax", "k0", "dk")


def _joint_values(joints: dict) -> dict:
    """Per-joint values by name, checked: every name of PARAMETER_NAMES, equal lengths,
    finite; phi, delta, J0, Jmax > 0; eps, dJ, dk >= 0."""
    unknown = set(joints) - set(PARAMETER_NAMES)
    missing = set(PARAMETER_NAMES) - set(joints)
    if unknown or missing:
        raise ConfigError(f"sliding controller joint values: unknown {sorted(unknown)}, "
                          f"missing {sorted(missing)} (need {', '.join(PARAMETER_NAMES)})")
    n = len(np.atleast_1d(np.asarray(joints["phi"], dtype=float)))
    return {k: check_values(f"sliding controller {k}", np.atleast_1d(joints[k]), n,
                            "nonnegative" if k in ("eps", "dJ", "dk") else "positive",
                            scalar=False)
            for k in PARAMETER_NAMES}


def _parameter_values(gains: Gains, box: ParameterBox):
    nom, lo, hi = box.nominal, box.lower, box.upper
    dJ = max(nom.J - lo.J, hi.J - nom.J)
    dk = max(nom.k - lo.k, hi.k - nom.k)
    return [gains.phi, gains.delta, gains.eps, nom.J, dJ, hi.J, nom.k, dk]


@template_system("SlidingController_", __name__)
def SlidingController_(T):

    class Impl(LeafSystem_[T]):
        """The robust sliding law u of (2.7)/(3.5) with boundary layer or ideal sgn.

        .. pydrake_system::

            name: SlidingController
            input_ports:
            - measurement
            - zd
            - d_bound
            output_ports:
            - u
            - sliding

        ``u`` motor torque [N m]; ``sliding`` = [sigma, eta, eta', k_s, f0, u]
        (everything is computed once per context, in ``sliding``; ``u`` is its
        last entry; with n > 1 joints and numba, ``u`` runs the same compiled
        kernel itself, so that a derivative evaluation needs no ``sliding``
        calc: that port is then evaluated only where it is logged).
        Numeric parameter: [phi, delta, eps, J0, dJ, Jmax, k0, dk].
        Discrete state: the reaching time of each sample (NaN until
        |sigma| <= delta first holds), set by one witness function: the
        smallest |sigma_i| - delta over the samples not yet reached (for a
        single run, simply |sigma| - delta). With ``batch_size`` N every
        signal has N entries. ``detect_reaching=False`` removes the witness
        and the discrete state (for an ensemble, whose samples must not share
        event times: each witness isolation adds a step boundary for every
        sample; and for Drake's linearisation, which needs a purely
        continuous-state diagram).
        """

        def _construct(self, gains: Gains = Gains(), box: ParameterBox = ParameterBox(),
                       batch_size: int = 1, detect_reaching: bool = True, converter=None,
                       joints: dict | None = None, backend=None):
            LeafSystem_[T].__init__(self, converter)
            self.backend = resolve(backend)   # kernels or not, fixed here (backend.py)
            self.gains, self.box, self.switching = gains, box, gains.switching
            self.batch_size = N = int(batch_size)
            self.detect_reaching = bool(detect_reaching)
            self.joints = None if joints is None else _joint_values(joints)
            self.n = 1 if joints is None else len(self.joints["phi"])
            values = (_parameter_values(gains, box) if joints is None else
                      np.concatenate([self.joints[k] for k in PARAMETER_NAMES]))
            self._p = declare_parameter(self, T, values)
            W = N * self.n                    # entries per signal: joint j of sample s at s n + j
            self._meas = self.DeclareVectorInputPort("measurement", 5 * W)
            self._zd = self.DeclareVectorInputPort("zd", 4 * W)
            self._d_bound = self.DeclareVectorInputPort("d_bound", W)
            self._read = batch.vector_reader(T)
            ticket = {self.all_input_ports_ticket(),
                      self.numeric_parameter_ticket(NumericParameterIndex(self._p))}
            self.DeclareVectorOutputPort("u", W, self._calc_u, prerequisites_of_calc=ticket)
            self._sliding = self.DeclareVectorOutputPort("sliding", 6 * W, self._calc_sliding,
                                                         prerequisites_of_calc=ticket)
            if self.detect_reaching:
                self._reach = self.DeclareDiscreteState(np.full(W, np.nan))
                self._witness = self.MakeWitnessFunction(
                    "reaching |sigma| <= delta", WitnessFunctionDirection.kPositiveThenNonPositive,
                    self._reaching_margin, UnrestrictedUpdateEvent_[T](self._on_reached))
                self.DeclareInitializationUnrestrictedUpdateEvent(self._on_reached)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.box, other.batch_size, other.detect_reaching,
                            converter=converter, joints=other.joints, backend=other.backend)

        def set_design(self, context, gains: Gains, box: ParameterBox) -> None:
            """Write new gains / parameter box into this system's ``context`` (one joint)."""
            if self.n > 1:
                raise ConfigError("set_design is for one joint; write per-joint values with "
                                  "set_joint_values")
            context.get_mutable_numeric_parameter(self._p).SetFromVector(_parameter_values(gains, box))

        def set_joint_values(self, context, joints: dict) -> None:
            """Write per-joint values (see :data:`PARAMETER_NAMES`) into this system's ``context``."""
            values = _joint_values(joints)
            if len(values["phi"]) != self.n:
                raise ConfigError(f"need values for {self.n} joints, got {len(values['phi'])}")
            context.get_mutable_numeric_parameter(self._p).SetFromVector(
                np.concatenate([values[k] for k in PARAMETER_NAMES]))

        def parameters(self, context) -> dict:
            """The numeric parameter by name (:data:`PARAMETER_NAMES`): arrays of n per joint."""
            v = np.array(m.value(context.get_numeric_parameter(self._p).CopyToVector()), float)
            return dict(zip(PARAMETER_NAMES, v.reshape(len(PARAMETER_NAMES), self.n)))

        def _calc_sliding(self, context, output):
            if self.n > 1:
                self._calc_joints(context, output)
                return
            meas, zd = self._read(self._meas, context), self._read(self._zd, context)
            d_bound = self._read(self._d_bound, context)
            if batch.use_kernel(meas, 5, self.backend.kernels):
                self._ensemble_law(context)(meas, zd, d_bound, output.get_mutable_value())
                return
            phi, delta, eps, J0, dJ, Jmax, k0, dk = parameters(context, self._p)
            u, *rest = sliding_control(unpack(meas, 5), unpack(zd, 4), unpack(d_bound, 1)[0],
                                       phi, delta, eps, J0, dJ, Jmax, k0, dk, self.switching)
            output.SetFromVector(pack((*rest, u)))

        def _calc_joints(self, context, output):
            # n joints: the same sliding_control on arrays, each parameter a block of n
            # (repeated over the samples of an ensemble)
            meas, zd = self._meas.Eval(context), self._zd.Eval(context)
            # float: the same law per entry, compiled
            if batch.use_kernel(meas, 5, self.backend.kernels):
                self._joints_kernel(context, meas, zd, output.get_mutable_value())
                return
            p = unpack(context.get_numeric_parameter(self._p).CopyToVector(), len(PARAMETER_NAMES))
            if self.batch_size > 1:
                p = [np.tile(x, self.batch_size) for x in p]
            u, *rest = sliding_control(unpack(meas, 5), unpack(zd, 4),
                                       self._read(self._d_bound, context), *p, self.switching)
            output.SetFromVector(pack((*rest, u)))

        def _joints_kernel(self, context, meas, zd, out):
            self._ensemble_law(context)(meas, zd, self._d_bound.Eval(context), out)

        def _ensemble_law(self, context):
            """``law(meas, zd, d_bound, out)``: the ``sliding`` port's value of a float
            ensemble with kernels (6 N n, into ``out``) from the input ports' values, with the
            numeric parameter of ``context`` (this system's) bound: the compiled kernel of
            one joint (:func:`_sliding_kernel`) or of n (:func:`_joints_kernel`)."""
            saturate = self.switching == "sat"
            if self.n == 1:
                phi, delta, eps, J0, dJ, Jmax, k0, dk = parameters(context, self._p)

                def law(meas, zd, d_bound, out):
                    _sliding_kernel(batch.blocks(meas, 5), batch.blocks(zd, 4), d_bound, phi,
                                    delta, eps, J0, dJ, Jmax, k0, dk, saturate,
                                    batch.blocks(out, 6))
                return law
            par, n = context.get_numeric_parameter(self._p).get_value(), self.n

            def law(meas, zd, d_bound, out):
                _joints_kernel(meas, zd, d_bound, par, n, saturate, out)
            return law

        def fused_law(self, context):
            """:meth:`_ensemble_law`, checked: this system's law for the numpy stepper's fused
            evaluation of n-link ensembles (a float ensemble with kernels, no witness;
            :func:`~flexjoint_drake.nlink.ensemble.fused_nlink_derivatives`), reading the
            numeric parameter of ``context`` as it is at each call."""
            require_fused(self, T is float and self.batch_size > 1 and not self.detect_reaching,
                          "ensemble without the reaching witness")
            return self._ensemble_law(context)

        def _calc_u(self, context, output):
            W = self.batch_size * self.n
            if self.n > 1:
                # n joints (no witness): the kernel's law evaluated here, so that a derivative
                # evaluation needs no sliding port (one calc less; that port, the same law,
                # is evaluated only where it is logged or monitored)
                meas = self._meas.Eval(context)
                if batch.use_kernel(meas, 5, self.backend.kernels):
                    out = np.empty(6 * W)
                    self._joints_kernel(context, meas, self._zd.Eval(context), out)
                    output.get_mutable_value()[:] = out[5 * W:]
                    return
            output.SetFromVector(self._read(self._sliding, context)[5 * W:6 * W])

        def fused_parameters(self, context) -> tuple:
            """((phi, delta, eps, J0, dJ, Jmax, k0, dk), saturate): the numeric parameter this
            one-joint ensemble's port calc reads from ``context`` (this system's) and the
            switching as a flag, for the numpy stepper's fused evaluation
            (:func:`~flexjoint_drake.ensemble.fused_derivatives`)."""
            require_fused(self, self.n == 1 and T is float and self.batch_size > 1
                          and not self.detect_reaching)
            return tuple(parameters(context, self._p)), self.switching == "sat"

        def fused_joint_parameters(self, context) -> tuple:
            """(numeric parameter (PARAMETER_NAMES blocks of n, a copy), saturate): what
            :func:`_joints_kernel` reads, for the compiled steps of n-link ensembles
            (:mod:`flexjoint_drake.nlink.loop_kernel`, which calls :func:`_sliding_law` per
            joint with these values)."""
            require_fused(self, T is float and self.batch_size > 1 and not self.detect_reaching,
                          "ensemble without the reaching witness")
            return context.get_numeric_parameter(self._p).get_value().copy(), self.switching == "sat"

        # -- reaching time (witness) -------------------------------------------
        def reaching_times(self, context) -> np.ndarray:
            """First time |sigma| <= delta held, per entry of sigma (n joints of each sample;
            NaN where not yet or not detected)."""
            if not self.detect_reaching:
                return np.full(self.batch_size * self.n, np.nan)
            return np.asarray(m.value(context.get_discrete_state(self._reach).CopyToVector()), float)

        def reaching_time(self, context) -> float:
            """The reaching time of the (first) sample: the time by which every joint has
            had |sigma_i| <= delta_i (the last joint's first entry; NaN if one has not yet)."""
            first = self.reaching_times(context)[:self.n]
            return float("nan") if np.any(np.isnan(first)) else float(np.max(first))

        def _margins(self, context):
            W = self.batch_size * self.n
            sigma = self._sliding.Eval(context)[:W]
            p = context.get_numeric_parameter(self._p)
            if self.n == 1:
                return np.abs(sigma) - p.GetAtIndex(1)
            return np.abs(sigma) - np.tile(p.get_value()[self.n:2 * self.n], self.batch_size)

        def _reaching_margin(self, context):
            g = self._margins(context)[np.isnan(self.reaching_times(context))]
            return g.min() if g.dtype == object else float(g.min())

        def _on_reached(self, context, *args):
            state = args[-1]
            new = np.isnan(self.reaching_times(context)) & (m.value(self._margins(context)) <= 0.0)
            reach = state.get_mutable_discrete_state(self._reach)
            for i in np.flatnonzero(new):
                reach.SetAtIndex(int(i), context.get_time())
            return EventStatus.Succeeded()

        def DoGetWitnessFunctions(self, context):
            if self.detect_reaching and np.any(np.isnan(self.reaching_times(context))):
                return [self._witness]
            return []

    return Impl


SlidingController = SlidingController_[None]

batch.jitable(switching_gain)
batch.jitable(_sliding_law)


@batch.kernel
def _sliding_kernel(meas, zd, d_bound, phi, delta, eps, J0, dJ, Jmax, k0, dk, saturate, out):
    """Ensemble sliding port [sigma, eta, eta', k_s, f0, u]: :func:`sliding_control` per sample."""
    for i in range(meas.shape[1]):
        u, out[0, i], out[1, i], out[2, i], out[3, i], out[4, i] = _sliding_law(
            (meas[0, i], meas[1, i], meas[2, i], meas[3, i], meas[4, i]),
            (zd[0, i], zd[1, i], zd[2, i], zd[3, i]), d_bound[i],
            phi, delta, eps, J0, dJ, Jmax, k0, dk, saturate)
        out[5, i] = u


@batch.kernel
def _joints_kernel(meas, zd, d_bound, par, n, saturate, out):
    """n-joint sliding port [sigma, eta, eta', k_s, f0, u] (``out``, flat as the port):
    :func:`sliding_control` per entry i (joint i mod n of sample i // n) with joint i mod n's
    values (``par``: the numeric parameter, PARAMETER_NAMES blocks of n)."""
    W = d_bound.shape[0]
    for i in range(W):
        j = i % n
        u, out[i], out[W + i], out[2 * W + i], out[3 * W + i], out[4 * W + i] = _sliding_law(
            (meas[i], meas[W + i], meas[2 * W + i], meas[3 * W + i], meas[4 * W + i]),
            (zd[i], zd[W + i], zd[2 * W + i], zd[3 * W + i]), d_bound[i],
            par[j], par[n + j], par[2 * n + j], par[3 * n + j], par[4 * n + j], par[5 * n + j],
            par[6 * n + j], par[7 * n + j], saturate)
        out[5 * W + i] = u
