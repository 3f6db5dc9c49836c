"""The regressor model's Case 1 / Case 2 laws of the library's systems (float only).

:class:`~flexjoint_drake.FlexibleJointPlant`, :class:`~flexjoint_drake.AdaptiveEstimator`,
:class:`~flexjoint_drake.ReferenceGenerator` and :class:`~flexjoint_drake.LyapunovMonitor`
are one class each for every arm: given ``law=`` (:mod:`.laws`, bound to a derived rigid model, any n),
they hand their ports, parameters, state and calcs to the laws here (Case 3: to those of
:mod:`.case3`); without it they run the paper's closed-form one-link model (batched,
scalar-convertible). The port layouts are the same: the one-link ones are these at n = 1.

Every port vector is stacked signal by signal, each signal a block of n
joint entries (e.g. ``measurement`` = [q1 (n), q1' (n), q1'' (n), q2 (n), q2' (n)]),
as the one-link systems stack theirs. Numeric parameters live in the Context.
The math is in :mod:`.model`.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, NumericParameterIndex

from ..config import ConfigError, Gains
from ..tracking import tracking_signals
from ..backend import Backend
from ..rigid import fast
from ..rigid.base import ModelError
from ..sliding import SlidingController
from . import certified, fused, model

__all__ = ["NLinkPlantLaw", "NLinkEstimatorLaw", "NLinkReferenceLaw", "NLinkMonitorLaw",
           "sliding_controller", "sliding_joint_values"]


def _param(system, values):
    return system.DeclareNumericParameter(BasicVector(np.asarray(values, dtype=float)))


def _ticket(system, index):
    return system.numeric_parameter_ticket(NumericParameterIndex(index))


def _blocks(x, n):
    return np.asarray(x).reshape(-1, n)


def tracking_vector(meas, qd, lam) -> np.ndarray:
    """The ``tracking_error`` port of every n-link estimator: [e1, e1', e1'', r, r', v, a, a'] (8n).

    ``meas`` the (5, n) measurement blocks, ``qd`` the (5, n) q1d blocks.
    """
    return np.concatenate(tracking_signals(meas[0], meas[1], meas[2], qd, lam))


def _split(context, index, sizes):
    # Plain slices: np.split costs ~10-20 us per call (it is called ~6 times per evaluation).
    v = context.get_numeric_parameter(index).get_value()
    out, start = [], 0
    for size in sizes:
        out.append(v[start:start + size])
        start += size
    return out


class NLinkPlantLaw:
    """Spong's flexible-joint arm (2.1)-(2.2), K diagonal, true parameters in the Context.

    .. pydrake_system::

        name: FlexibleJointPlant (regressor model)
        input_ports:
        - u
        - d
        output_ports:
        - measurement
        - state
        - true_parameters

    State [q1, q1', q2, q2'] (4n). ``measurement`` = [q1, q1', q1'', q2, q2']
    (q1'' from the state: no feedthrough from ``u``). ``true_parameters`` =
    [theta_r (p), J (n), K (n)]: rigid base parameters in the regressor's basis,
    motor inertias, joint stiffnesses (``K`` a scalar means K = k I).
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, theta_r, J, K, backend: Backend):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        n, p = self.n, self.p
        self._p = _param(system, self._values(theta_r, J, K))
        self._law = fast.LawCache(regressor, fused.plant_function, backend)
        system.DeclareContinuousState(4 * n)
        self._u = system.DeclareVectorInputPort("u", n)
        self._d = system.DeclareVectorInputPort("d", n)
        deps = {system.all_state_ticket(), _ticket(system, self._p)}
        self._meas = system.DeclareVectorOutputPort("measurement", 5 * n, self._calc_measurement,
                                                  prerequisites_of_calc=deps)
        system.DeclareVectorOutputPort("state", 4 * n, self._calc_state,
                                     prerequisites_of_calc={system.all_state_ticket()})
        system.DeclareVectorOutputPort("true_parameters", p + 2 * n, self._calc_parameters,
                                     prerequisites_of_calc={_ticket(system, self._p)})

    def _values(self, theta_r, J, K):
        theta_r = np.array(theta_r, dtype=float)
        if theta_r.shape != (self.p,):
            raise ModelError(f"theta_r must have {self.p} entries (base parameters), "
                             f"got shape {theta_r.shape}")
        J = model.check_joint_vector("J (motor inertia)", J, self.n)
        K = model.check_joint_vector("K (joint stiffness)", np.broadcast_to(K, (self.n,))
                                     if np.ndim(K) == 0 else K, self.n)
        if np.any(K <= 0.0) or np.any(J <= 0.0):
            raise ModelError(f"J and K must be > 0, got J = {J}, K = {K}")
        return np.concatenate([theta_r, J, K])

    def set_parameters(self, context, theta_r, J, K) -> None:
        """Write true parameters into this system's ``context`` (``K`` scalar: K = k I)."""
        context.get_mutable_numeric_parameter(self._p).SetFromVector(self._values(theta_r, J, K))

    def get_parameters(self, context):
        """(theta_r, J, K) in ``context``; K is the (n,) diagonal."""
        theta_r, J, K = _split(context, self._p, (self.p, self.n, self.n))
        return theta_r.copy(), J.copy(), K.copy()

    def _calc_measurement(self, context, output):
        # q1'' = D^-1 (K z - C q1' - G) (model.link_acceleration), with D and C q1' + G
        # formed as products with theta_r (model.mass_and_bias: one regressor call).
        x = context.get_continuous_state_vector().CopyToVector()
        law = self._law.get()
        if law is not None:         # the same, recorded as one (compiled) call (fused.py)
            law.into((x, context.get_numeric_parameter(self._p).get_value()),
                     output.get_mutable_value())
            return
        theta_r, _, K = _split(context, self._p, (self.p, self.n, self.n))
        q1, q1dot, q2, q2dot = _blocks(x, self.n)
        D, h = model.mass_and_bias(self.reg, q1, q1dot, theta_r, self.backend)
        q1ddot = np.linalg.solve(D, K * (q2 - q1) - h)
        output.SetFromVector(np.concatenate([q1, q1dot, q1ddot, q2, q2dot]))

    def _calc_state(self, context, output):
        output.SetFromVector(context.get_continuous_state_vector().CopyToVector())

    def _calc_parameters(self, context, output):
        output.SetFromVector(context.get_numeric_parameter(self._p).get_value())

    def calc_time_derivatives(self, context, derivatives):
        # The cached measurement port: q1'' is computed once per evaluation (the
        # controller evaluated it already through its inputs).
        q1, q1dot, q1ddot, q2, q2dot = _blocks(self._meas.Eval(context), self.n)
        _, J, k = _split(context, self._p, (self.p, self.n, self.n))
        u, d = self._u.Eval(context), self._d.Eval(context)
        q2ddot = (u + d - k * (q2 - q1)) / J
        derivatives.get_mutable_vector().SetFromVector(np.concatenate([q1dot, q1ddot, q2dot, q2ddot]))


class NLinkEstimatorLaw:
    """theta_hat (p) as continuous state, driven by the adaptation law (2.14b).

    .. pydrake_system::

        name: AdaptiveEstimator (regressor model)
        input_ports:
        - measurement
        - q1d
        output_ports:
        - tracking_error
        - theta_hat
        - adaptation

    ``tracking_error`` = [e1, e1', e1'', r, r', v, a, a'] (8n); ``theta_hat`` = [theta_hat, theta_hat'] (2p; theta_hat''
    needs Y', which the reference generator computes anyway, so it lives
    there); ``adaptation`` = [1] while adapting, [0] inside the Remark 2 dead
    zone ||[e1; e1']|| <= ``gains["dead_zone"]`` (a radius; 0: off), where
    theta_hat' = 0. The reference generator reads it for theta_hat''.
    Numeric parameter: [lambda (n), gamma_inv (p), dead_zone (1)].

    With the dead zone on, theta_hat' jumps between 0 and -Gamma^-1 Y^T r
    where ||[e1; e1']|| crosses the radius (as in the one-link estimator), so
    zd' and sigma jump there too; the integrator's error control has to
    step over these instants.
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, gains: dict, theta_hat0, backend: Backend):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        n, p = self.n, self.p
        theta_hat0 = np.array(theta_hat0, dtype=float)
        if theta_hat0.shape != (p,):
            raise ModelError(f"theta_hat0 must have {p} entries, got shape {theta_hat0.shape}")
        self.dead_zone = _dead_zone_radius_value(gains)
        self._p = _param(system, np.concatenate([gains["lam"], gains["gamma_inv"], [self.dead_zone]]))
        self._law = fast.LawCache(regressor, fused.adaptation_function, backend)
        system.DeclareContinuousState(BasicVector(theta_hat0))
        self._meas = system.DeclareVectorInputPort("measurement", 5 * n)
        self._qd = system.DeclareVectorInputPort("q1d", 5 * n)
        deps = {system.all_input_ports_ticket(), _ticket(system, self._p)}
        self._tracking = system.DeclareVectorOutputPort("tracking_error", 8 * n, self._calc_tracking,
                                                      prerequisites_of_calc=deps)
        self._theta = system.DeclareVectorOutputPort(
            "theta_hat", 2 * p, self._calc_theta,
            prerequisites_of_calc=deps | {system.all_state_ticket()})
        self._adaptation = system.DeclareVectorOutputPort("adaptation", 1, self._calc_adaptation,
                                                        prerequisites_of_calc=deps)

    def _calc_tracking(self, context, output):
        lam, _, _ = _split(context, self._p, (self.n, self.p, 1))
        output.SetFromVector(tracking_vector(_blocks(self._meas.Eval(context), self.n),
                                             _blocks(self._qd.Eval(context), self.n), lam))

    def _calc_adaptation(self, context, output):
        dz = context.get_numeric_parameter(self._p).get_value()[-1]
        inside = False
        if dz > 0.0:
            e1, e1dot = _blocks(self._tracking.Eval(context), self.n)[:2]
            inside = bool(e1 @ e1 + e1dot @ e1dot <= dz * dz)
        output.SetFromVector([0.0 if inside else 1.0])

    def _calc_theta(self, context, output):
        values = context.get_numeric_parameter(self._p).get_value()  # [lambda, gamma_inv, dz]
        theta = context.get_continuous_state_vector().CopyToVector()
        if values[-1] > 0.0 and self._adaptation.Eval(context)[0] == 0.0:   # Remark 2 dead zone
            output.SetFromVector(np.concatenate([theta, np.zeros(self.p)]))
            return
        # e1, r, a from tracking_errors directly, not through the tracking_error port: no
        # derivative evaluation needs that port, so integration never computes it.
        law = self._law.get()
        if law is not None:         # the same, recorded as one (compiled) call (fused.py)
            out = output.get_mutable_value()
            out[:self.p] = theta
            law.into((self._meas.Eval(context), self._qd.Eval(context), values), out[self.p:])
            return
        lam, gamma_inv, _ = _split(context, self._p, (self.n, self.p, 1))
        meas, qd = _blocks(self._meas.Eval(context), self.n), _blocks(self._qd.Eval(context), self.n)
        _, _, _, r, _, v, a, _ = tracking_signals(meas[0], meas[1], meas[2], qd, lam)
        rate = -gamma_inv * self.reg.transpose_times(meas[0], meas[1], v, a, r,
                                                     backend=self.backend)
        output.SetFromVector(np.concatenate([theta, rate]))

    def calc_time_derivatives(self, context, derivatives):
        derivatives.get_mutable_vector().SetFromVector(self._theta.Eval(context)[self.p:])


def _dead_zone_radius_value(gains: dict) -> float:
    """The resolved dead-zone radius in ``gains`` (0 when absent); "auto" must be resolved by the builder."""
    dz = model.check_dead_zone(gains.get("dead_zone", 0.0))
    if dz == "auto":
        raise ConfigError("dead_zone 'auto' must be resolved to a radius before building the "
                          "estimator (build_nlink_diagram does it)")
    return dz


class NLinkReferenceLaw:
    """zd ((2.3a) or (2.14a)), zd', zd''_0 (nominal link jerk) and the bound F on |f - f0|.

    .. pydrake_system::

        name: ReferenceGenerator (regressor model)
        input_ports:
        - measurement
        - q1d
        - theta_hat
        - adaptation
        output_ports:
        - zd

    ``adaptation`` is the estimator's port: [0] inside the Remark 2 dead zone,
    where theta_hat' = 0 and so theta_hat'' = 0 (the Gamma^-1 of theta_hat'' is
    multiplied by it; the dead-zone test itself is made once, in the
    estimator). Left unconnected it counts as [1] (always adapting).

    ``zd`` = [zd, zd', zd''_0, F] (4n). Numeric parameter: [lambda (n),
    k_D (n), gamma_inv (p), theta0 (p), K0 (n), zscale (n)]: the nominal
    stiffness per joint (Case 2: k0; Case 1: the known K) and the output
    scale (Case 2: 1; Case 1: K^-1). The box vertices used by F are fixed at
    construction from ``box`` (``exhaustive`` tells whether all of them are
    used, see :meth:`NLinkBox.corners`); their stiffness enters as the ratio
    k_c / k0 (Case 1: 1, the box's k fields are ignored).

    One code path for both cases (see model.py, "Case 1"): Step 1 runs on
    Y theta_hat - K_D r, the jerk on K0 z', and zd, zd', zd''_0 and Psi are
    multiplied by ``zscale``.
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, gains: dict, box: model.NLinkBox, K, backend: Backend):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        n, p = self.n, self.p
        if box.n != n or box.p != p:
            raise ModelError(f"parameter box is for n = {box.n}, p = {box.p}; arm has n = {n}, p = {p}")
        self.case = gains.get("case", 2)
        K0, zscale, box = model.case_stiffness(self.case, box, K, n)
        self._p = _param(system, np.concatenate([gains["lam"], gains["k_D"], gains["gamma_inv"],
                                               box.theta0, K0, zscale]))
        theta_c, k_c, self.exhaustive = box.corners()
        self.corners = (theta_c, k_c / box.k0)
        self.f_margin = float(gains.get("f_margin", 1.5))
        # The linear and certified bounds' box: half-widths about theta0 and of k / k0 (Case 1: 0).
        self._dtheta = np.maximum(box.theta_upper - box.theta0, box.theta0 - box.theta_lower)
        self._dk = float(np.max(np.abs(self.corners[1] - 1.0)))
        # "auto" = "certified" (refused here if the box cannot be certified; rho: its sampled
        # max spectral radius); "linear" / "vertices" warn (certified.choose_bound)
        self.f_bound, self.rho = certified.choose_bound(gains.get("f_bound", "auto"), regressor,
                                                        box.theta0, self._dtheta)
        # The fused law's constant inputs (rigid/fast.py): the linear bound's box, and for
        # the vertex bound its m vertices.
        self._m = len(self.corners[1]) if self.f_bound == "vertices" else 0
        self._law_constants = np.concatenate([self._dtheta, [self._dk, self.f_margin]] + (
            [self.corners[0].ravel(), self.corners[1]] if self._m else []))
        self._one = np.ones(1)
        self._law = fast.LawCache(regressor, self._fused_law, backend)
        self._meas = system.DeclareVectorInputPort("measurement", 5 * n)
        self._qd = system.DeclareVectorInputPort("q1d", 5 * n)
        self._theta = system.DeclareVectorInputPort("theta_hat", 2 * p)
        self._adaptation = system.DeclareVectorInputPort("adaptation", 1)
        system.DeclareVectorOutputPort("zd", 4 * n, self._calc, prerequisites_of_calc={
            system.all_input_ports_ticket(), _ticket(system, self._p)})

    def signals(self, context):
        """Everything the reference computes: dict of zd, zd_dot, zd_ddot0, Psi, j0, F, ..."""
        n, p = self.n, self.p
        lam, k_D, gamma_inv, theta0, K0, zscale = _split(context, self._p, (n, n, p, p, n, n))
        meas = _blocks(self._meas.Eval(context), n)
        qd = _blocks(self._qd.Eval(context), n)
        th = self._theta.Eval(context)
        if self._adaptation.HasValue(context):      # 0 in the dead zone: theta_hat'' = 0
            gamma_inv = gamma_inv * self._adaptation.Eval(context)[0]
        Kzdot = K0 * (meas[4] - meas[1])             # K0 z': the jerk's stiffness term
        # One regressor call for T, Yb, Y, Y', Y'' and Psi (model.fast_reference_signals; it
        # equals the jerk_bias_regressor + nominal_jerk + reference_signals route).
        zd, zd_dot, zd_ddot0, Psi, th_ddot, j0, T, Yb = model.fast_reference_signals(
            self.reg, meas, qd, lam, k_D, gamma_inv, th[:p], th[p:], theta0, Kzdot, self.backend)
        zd, zd_dot, zd_ddot0, Psi = zscale * zd, zscale * zd_dot, zscale * zd_ddot0, zscale[:, None] * Psi
        if self.f_bound == "certified":            # +inf where the certificate fails
            dev = certified.jerk_deviation_certified(T, Yb, Kzdot, theta0, self._dtheta, self._dk)
        elif self.f_bound == "linear":
            dev = model.jerk_deviation_linear(T, Yb, Kzdot, theta0, self._dtheta, self._dk,
                                              self.f_margin)
        else:
            dev = model.jerk_deviation_bound(T, Yb, Kzdot, theta0, 1.0, self.corners)
        F = np.abs(Psi) @ dev
        return dict(zd=zd, zd_dot=zd_dot, zd_ddot0=zd_ddot0, F=F, Psi=Psi, j0=j0,
                    theta_hat_ddot=th_ddot, T=T, Yb=Yb)

    def _calc(self, context, output):
        law = self._law.get()
        if law is not None:         # one recorded (compiled) call
            adapt = self._adaptation.Eval(context) if self._adaptation.HasValue(context) else self._one
            law.into((self._meas.Eval(context), self._qd.Eval(context), self._theta.Eval(context),
                      adapt, context.get_numeric_parameter(self._p).get_value(),
                      self._law_constants), output.get_mutable_value())
            self._check(context, output)
            return
        s = self.signals(context)
        output.SetFromVector(np.concatenate([s["zd"], s["zd_dot"], s["zd_ddot0"], s["F"]]))
        self._check(context, output)

    def _check(self, context, output):
        # certified F = inf: rho(E_bar) >= 1 at this q; CertificateError naming it
        if self.f_bound != "certified":
            return
        F = output.get_value()[3 * self.n:]
        if not np.all(np.isfinite(F)):
            certified.check_certified(F, self.reg, self._meas.Eval(context)[:self.n],
                                      _split(context, self._p, (self.n, self.n, self.p, self.p))[3],
                                      self._dtheta, context.get_time(), self.backend)

    def _fused_law(self, cr):
        # fused.reference_law's callable for the regressor's CasADi functions ``cr`` (None:
        # the numpy route: no CasADi, or a vertex bound too large to record)
        if not (self.f_bound != "vertices" or fused.records_vertex_law(cr, self._m)):
            return None
        return fused.reference_function(cr, self._m, certified=self.f_bound == "certified")


def sliding_joint_values(gains: dict, box, K=None) -> dict:
    """Per-joint values of the sliding controller (sliding.PARAMETER_NAMES) for each case.

    [phi, delta, eps, J0, dJ, Jmax, k0, dk] (n each): Case 2 k0 = the nominal k,
    dk = max |k - k0| over the box; Case 1 k0 = K (known), dk = 0 (u = ... + K z, no
    stiffness-mismatch term in k_s); Case 3 (``box`` a :class:`~.craig.Case3Box`) K0 and
    dK per joint.
    """
    n = box.n
    case = gains.get("case", 2)
    if case == 3:                        # Case3Box: per-joint K0 and K bounds
        K0, dk = box.K0, np.maximum(box.K0 - box.K_lower, box.K_upper - box.K0)
    else:
        K0, _, _ = model.case_stiffness(case, box, K, n)
        dk = np.full(n, max(box.k0 - box.k_lower, box.k_upper - box.k0) if case == 2 else 0.0)
    dJ = np.maximum(box.J0 - box.J_lower, box.J_upper - box.J0)
    return dict(phi=gains["phi"], delta=gains["delta"], eps=gains["eps"], J0=box.J0, dJ=dJ,
                Jmax=box.J_upper, k0=K0, dk=dk)


def sliding_controller(gains: dict, box, K=None, backend: Backend | None = None):
    """The n-link sliding law u = K0 z + J0 (-f0 - k_s sat(sigma/delta)) per joint: the
    one-link :class:`~flexjoint_drake.sliding.SlidingController` itself with per-joint
    values (:func:`sliding_joint_values`), ports of n entries per signal, and the same
    reaching-time witness (each joint's first |sigma_i| <= delta_i; the arm's reaching time
    is the last of them). ``backend``: whether its float calcs run the numba kernel (None:
    the default).
    """
    return SlidingController(Gains(switching=gains.get("switching", "sat")),
                             joints=sliding_joint_values(gains, box, K), backend=backend)


class NLinkMonitorLaw:
    """V, the exact V' and the boundary-layer term (Case 2: r^T eta; Case 1: r^T K eta).

    .. pydrake_system::

        name: LyapunovMonitor (regressor model)
        input_ports:
        - measurement
        - tracking_error
        - theta_hat
        - sliding
        - true_parameters
        output_ports:
        - lyapunov

    V  = 1/2 r^T (D/k) r + e1^T Lambda K_D e1 + 1/2 th~^T Gamma th~,  th~ = theta_hat - theta_r/k
    V' = -e1'^T K_D e1' - e1^T Lambda K_D Lambda e1 + r^T eta     (exact along the plant)
         + th~^T (Gamma theta_hat' + Y^T r)                        (0 except in the dead zone)

    Derivation: (D/k) r' + (C/k) r = z - (D a + C v + G)/k = Y th~ - K_D r + eta;
    D' - 2C skew removes 1/2 r^T (D'/k) r - r^T (C/k) r; (2.14b) cancels r^T Y th~.

    Case 1 (2.9), th~ = theta_hat - theta_r, P = 2 Lambda K_D:

    V  = 1/2 r^T D r + e1^T Lambda K_D e1 + 1/2 th~^T Gamma th~
    V' = -e1'^T K_D e1' - e1^T Lambda K_D Lambda e1 + r^T K eta

    from D r' + C r = K z - (D a + C v + G) = Y th~ - K_D r + K eta (zd of (2.3a)).
    ``lyapunov`` = [V, V', boundary-layer term]. Numeric parameter: [lambda, k_D (n), gamma_inv (p)].
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, gains: dict, backend: Backend):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        n, p = self.n, self.p
        self.case = gains.get("case", 2)
        self._p = _param(system, np.concatenate([gains["lam"], gains["k_D"], gains["gamma_inv"]]))
        self._ports = [system.DeclareVectorInputPort(name, size) for name, size in (
            ("measurement", 5 * n), ("tracking_error", 8 * n), ("theta_hat", 2 * p),
            ("sliding", 6 * n), ("true_parameters", p + 2 * n))]
        system.DeclareVectorOutputPort("lyapunov", 3, self._calc, prerequisites_of_calc={
            system.all_input_ports_ticket(), _ticket(system, self._p)})

    def _calc(self, context, output):
        n, p = self.n, self.p
        lam, k_D, gamma_inv = _split(context, self._p, (n, n, p))
        meas, tr, th, sl, par = (port.Eval(context) for port in self._ports)
        q1, q1dot = _blocks(meas, n)[:2]
        e1, e1dot, _, r = _blocks(tr, n)[:4]
        eta = _blocks(sl, n)[1]
        theta_r, K = par[:p], par[p + n:]
        # Case 2: V divided by k, term r^T eta; Case 1: k -> 1, term r^T K eta
        k, w = (K[0], np.ones(n)) if self.case == 2 else (1.0, K)
        T, _, _ = model.mass_and_bias_regressors(self.reg, q1, q1dot, self.backend)
        V = model.lyapunov_function(T, theta_r, k, e1, r, th[:p], lam, k_D, gamma_inv)
        r_eta = float(r @ (w * eta))
        # th~^T (Gamma theta_hat' + Y^T r): 0 while the law (2.14b)/(2.3b) runs, not in the
        # dead zone (theta_hat' = 0 there)
        v, a = _blocks(tr, n)[5:7]
        tt = th[:p] - theta_r / k
        frozen = float(tt @ (th[p:2 * p] / gamma_inv
                             + self.reg.transpose_times(q1, q1dot, v, a, r, backend=self.backend)))
        V_dot = -e1dot @ (k_D * e1dot) - e1 @ (lam * k_D * lam * e1) + r_eta + frozen
        output.SetFromVector([V, V_dot, r_eta])
