"""Case 3 of Kwan & Yeung (1993) as systems: the law objects that the estimator, the
reference generator and the Lyapunov monitor run for an n-link arm with K diagonal and
every parameter unknown (Craig's adaptive law). The equations, the box and the
projection are in :mod:`.craig`; the compiled laws in :mod:`.fused`.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector

from ..backend import Backend
from ..config import ConfigError
from ..rigid import fast
from ..rigid.base import ModelError
from . import certified, d1_certificate, fused, model
from .craig import (Case3Box, PROJECTION_BAND, _projection_kernel, adaptation_terms, case3_theta,
                    fast_craig_reference_signals, jerk_deviation_linear_diag, widened_bounds)
from .samples import Layout, joint_signals, rows_into
from .systems import (EstimatorState, _blocks, _param, _split_vector,
                      check_certified_F, choose_bound, monitor_layouts, monitor_rows)

__all__ = ["Case3EstimatorLaw", "Case3ReferenceLaw", "Case3MonitorLaw"]


class Case3EstimatorLaw(EstimatorState):
    """theta^ (Case 3, Craig's law (2.23) with projection) as continuous state.

    .. pydrake_system::

        name: AdaptiveEstimator (Case 3)
        input_ports:
        - measurement
        - q1d
        output_ports:
        - tracking_error
        - theta_hat

    ``tracking_error`` = [e1, e1', e1'', r, r', v, a, a'] (8n, the layout of
    the other cases; r = e1' + lambda e1 is only logged here: with the
    default Kv = 2 lambda, Kp = lambda^2, e1'' + Kv e1' + Kp e1 = r' + lambda r).
    ``theta_hat`` = [theta^, theta^' (projected), unprojected rate, c,
    dc/dtheta (the projection's factor, :func:`project_rate`), w] (5 m + n,
    m = active parameters; w = D1^^-T B^T P x, computed here once for the
    reference generator and the monitor). With ``gains["dead_zone"]`` > 0
    (a radius; Remark 2) c = dc = 0 while ||[e1; e1']|| <= radius, so theta^' = 0
    there and the reference's theta^'' = 0 (:func:`adaptation_terms`).
    Numeric parameter: [lambda, Kp, Kv (n), gamma_inv, lower, upper (m), P (4 n^2), dead_zone (1)].
    ``d1_check`` (the builder sets it where D1^'s invertibility over the widened box is
    proven per configuration, not for every q: chain7): every evaluation of ``theta_hat``
    first checks that certificate at the measured q1 of each sample
    (:class:`~.d1_certificate.RuntimeCheck` on the context's projection bounds, widened by
    ``band``)
    and raises :class:`~.certified.CertificateError` (time, q, rho) where it fails. The
    reference and the monitor use D1^ only at a state whose ``theta_hat`` they read, so
    every D1^ the loop uses is proven nonsingular.
    Ensembles (``batch_size`` N): the ports and the state stacked as :mod:`.samples`
    describes (theta^ and the four rates m x N each, w N x n).
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, mask, gains: dict, theta_hat0, lower, upper, projection=True,
                 band=PROJECTION_BAND, *, backend: Backend, batch_size: int = 1,
                 d1_check: bool = False):
        self.system, self.backend = system, backend
        self.reg, self.n, self.mask = regressor, regressor.n, mask
        self.m = m = int(mask.sum())
        self.estimates = m          # EstimatorState: theta^ and its rate, m x N each
        self.N = N = int(batch_size)
        self.projection, self.band = bool(projection), float(band)
        self._band = np.array([self.band])
        # D1^ invertible over the widened box proven per configuration: checked at every
        # configuration the estimator is evaluated at (CertificateError where it fails)
        self.d1_check = (d1_certificate.RuntimeCheck(regressor, mask, *widened_bounds(
            lower, upper, self.band), backend) if d1_check and self.projection else None)
        self._d1_bounds = (np.asarray(lower, float).tobytes()      # the bounds d1_check has
                           + np.asarray(upper, float).tobytes())
        # With numba the projection runs in a kernel on the free law's output (half the
        # compiled code: the projection's if_else are ~47 operations per parameter);
        # without it, the projected law records the projection too. The same values.
        self._law = fast.LawCache(
            regressor, lambda cr: fused.case3_adaptation_function(cr, mask, self.projection), backend)
        self._free_law = fast.LawCache(
            regressor, lambda cr: fused.case3_adaptation_function(cr, mask, False), backend)
        n = self.n
        dz = model.check_dead_zone(gains.get("dead_zone", 0.0))
        if dz == "auto":
            raise ConfigError("dead_zone 'auto' must be resolved to a radius before building the "
                              "estimator (build_nlink_diagram does it)")
        self.dead_zone = dz
        self._p = _param(system, np.concatenate([gains["lam"], gains["kp"], gains["kv"], gains["gamma_inv"],
                                               lower, upper, np.ravel(gains["P"]), [dz]]))
        self._active = _param(system, np.ones(N)) if N > 1 else None
        self._sizes = (n, n, n, m, m, m, 4 * n * n, 1)
        theta_hat0 = np.array(theta_hat0, dtype=float)
        if theta_hat0.shape != (m,):
            raise ModelError(f"Case 3 theta_hat0 must have {m} entries (active blocks of "
                             f"theta_r / K_i), got shape {theta_hat0.shape}")
        self._measurements = joint_signals(5, n, N)
        self.theta_layout = case3_theta_layout(m, n, N)
        self._rates = Layout([(m, False)] * 4 + [(n, True)], N)   # the port after theta^
        system.DeclareContinuousState(BasicVector(np.repeat(theta_hat0, N)))
        self._meas = system.DeclareVectorInputPort("measurement", 5 * n * N)
        self._qd = system.DeclareVectorInputPort("q1d", 5 * n)
        pdeps = {system.all_input_ports_ticket(), system.all_parameters_ticket()}
        self._tracking = system.DeclareVectorOutputPort(
            "tracking_error", 8 * n * N, self._calc_tracking, prerequisites_of_calc=pdeps)
        deps = pdeps | {system.all_state_ticket()}
        self._theta = system.DeclareVectorOutputPort("theta_hat", self.theta_layout.size,
                                                   self._calc_theta, prerequisites_of_calc=deps)

    def parameters(self, context) -> dict:
        """lam, kp, kv, gamma_inv, lower, upper, P from ``context``."""
        return self._parameters(context.get_numeric_parameter(self._p).get_value())

    def _parameters(self, values) -> dict:
        # parameters() from the numeric parameter's value
        n = self.n
        v = _split_vector(values, self._sizes)
        return dict(zip(("lam", "kp", "kv", "gamma_inv", "lower", "upper"), v[:6]), P=v[6].reshape(2 * n, 2 * n),
                    dead_zone=float(v[7][0]))

    def terms(self, context, sample: int = 0) -> dict:
        """:func:`~.craig.adaptation_terms` of one sample at ``context``."""
        meas = self._measurements.rows(self._meas.Eval(context))[sample]
        theta = context.get_continuous_state_vector().CopyToVector().reshape(self.m, self.N)[:, sample]
        return self._terms(meas, self._qd.Eval(context), theta,
                           context.get_numeric_parameter(self._p).get_value())

    def _terms(self, meas, qd, theta, values) -> dict:
        # terms() of one sample from its measurement row, q1d, its theta^ and the parameter
        n, g = self.n, self._parameters(values)
        return adaptation_terms(self.reg, self.mask, _blocks(meas, n),
                                _blocks(qd, n), g["kp"], g["kv"], g["P"],
                                theta, g["gamma_inv"],
                                g["lower"], g["upper"], self.band, self.projection, g["dead_zone"],
                                backend=self.backend)

    def _calc_tracking(self, context, output):
        output.SetFromVector(self.tracking(self._meas.Eval(context), self._qd.Eval(context),
                                           context.get_numeric_parameter(self._p).get_value()))

    def _calc_theta(self, context, output):
        meas, qd = self._meas.Eval(context), self._qd.Eval(context)
        values = context.get_numeric_parameter(self._p).get_value()
        self.check(meas, values, context.get_time())
        theta = context.get_continuous_state_vector().CopyToVector()
        m, out = self.m, output.get_mutable_value()
        kernel = self.projection and self.backend.kernels
        law = (self._free_law if kernel else self._law).get()
        if self.N == 1 and law is not None:    # one recorded (compiled) call (fused.py)
            out[:m] = theta
            law.into((meas, qd, values, theta, self._band), out[m:])
            if kernel:              # the projection, in place (_projection_kernel, N = 1)
                lower, upper = _split_vector(values, self._sizes)[4:6]
                _projection_kernel(theta.reshape(m, 1), lower, upper, self.band,
                                   out[m:].reshape(1, -1))
            return
        self.theta_port(theta, self.rate_rows(self._measurements.rows(meas), qd, values, theta), out)

    def check(self, meas, values, t) -> None:
        """The per-configuration D1^ certificate (``d1_check``; nothing without it) at the
        measured q1 of every sample, over the projection box of the numeric parameter's value
        ``values`` widened by the band (``meas``: the ``measurement`` port's value, ``t``
        the time): every use of D1^ (w here, the reference's) is at this q. The ``theta_hat``
        calc's first step, and the fused evaluation's."""
        if self.d1_check is None:
            return
        self.d1_blocks(values)
        self.d1_check(meas[:self.n * self.N].reshape(self.N, self.n), t)

    def d1_blocks(self, values):
        """``d1_check``'s box (centre, half-width blocks (n, p)) for the numeric parameter's
        value ``values`` (its projection bounds widened by the band; set on ``d1_check`` where
        they changed): what :meth:`check` tests, and the Case 3 compiled steps
        (nlink/loop_kernel.py). ``d1_check`` must be set."""
        bounds = _split_vector(values, self._sizes)[4:6]
        key = bounds[0].tobytes() + bounds[1].tobytes()
        if key != self._d1_bounds:
            self.d1_check.set_bounds(*widened_bounds(*bounds, self.band))
            self._d1_bounds = key
        return self.d1_check._blocks

    def rate_rows(self, meas, qd, values, theta) -> np.ndarray:
        """The (N, 4m + n) rows [theta^', raw rate, c, dc, w] per sample from the (N, 5n)
        measurement rows, the ``q1d`` port's value, the numeric parameter and the state
        theta^ (m x N): the compiled law per sample (the free law and the projection's
        kernel where kernels are on), else :meth:`terms` per sample (the calc, and the fused
        evaluation)."""
        m, N = self.m, self.N
        kernel = self.projection and self.backend.kernels
        law = (self._free_law if kernel else self._law).get()
        thetas = theta.reshape(m, N).T
        if law is None:             # the numpy route, sample by sample
            return np.array([self._terms_row(meas[i], qd, thetas[i], values) for i in range(N)])
        rows = np.empty((N, self._rates.width))
        rows_into(law, (meas, qd, values, thetas, self._band), rows)
        if kernel:                  # the projection, every sample in one call
            lower, upper = _split_vector(values, self._sizes)[4:6]
            _projection_kernel(theta.reshape(m, N), lower, upper, self.band, rows)
        return rows

    def theta_port(self, theta, rows, out) -> np.ndarray:
        """The ``theta_hat`` port [theta^ (m x N), then :meth:`rate_rows`' signals stacked]
        into ``out`` from the state and the rows."""
        out[:self.m * self.N] = theta
        self._rates.write(rows, out[self.m * self.N:])
        return out

    def _terms_row(self, meas, qd, theta, values):
        t = self._terms(meas, qd, theta, values)
        return np.concatenate([t["rate"], t["raw_rate"], t["c"], t["dc"], t["w"]])


def case3_theta_layout(m: int, n: int, N: int) -> Layout:
    """The Case 3 estimator's ``theta_hat`` port: [theta^, theta^', raw rate, c, dc] (m each,
    parameter-indexed) and w (a joint signal)."""
    return Layout([(m, False)] * 5 + [(n, True)], N)


class Case3ReferenceLaw:
    """zd (2.16), zd', zd''_0 (nominal link jerk) and the bound F on |f - f0| for Case 3.

    .. pydrake_system::

        name: ReferenceGenerator (Case 3)
        input_ports:
        - measurement
        - q1d
        - theta_hat
        output_ports:
        - zd

    ``zd`` = [zd, zd', zd''_0, F] (4n), the layout of the other cases.
    Numeric parameter: [Kp, Kv (n), gamma_inv (m), theta0 (p), K0 (n), P (4 n^2)].
    The box vertices of F are fixed at construction (``exhaustive`` as in
    NLinkReferenceLaw). Ensembles (``batch_size`` N): the ports stacked as
    :mod:`.samples` describes (``q1d`` shared).
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, mask, gains: dict, box: Case3Box, backend: Backend,
                 batch_size: int = 1):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p, self.mask = regressor, regressor.n, regressor.n_theta, mask
        n, p, self.m = self.n, self.p, int(mask.sum())
        self.N = N = int(batch_size)
        if box.n != n or box.p != p:
            raise ModelError(f"parameter box is for n = {box.n}, p = {box.p}; arm has n = {n}, p = {p}")
        self._p = _param(system, np.concatenate([gains["kp"], gains["kv"], gains["gamma_inv"], box.theta0,
                                               box.K0, np.ravel(gains["P"])]))
        self._sizes = (n, n, self.m, p, n, 4 * n * n)
        theta_c, K_c, self.exhaustive = box.corners()
        self.corners = (theta_c, K_c)
        self.f_margin = float(gains.get("f_margin", 1.5))
        r = box.rigid                    # the linear bound's box: half-widths about theta0, K0
        self._dtheta = np.maximum(r.theta_upper - r.theta0, r.theta0 - r.theta_lower)
        self._dK = np.maximum(box.K_upper - box.K0, box.K0 - box.K_lower)
        # "auto" = "certified" (refused here if the box cannot be certified, as NLinkReferenceLaw)
        self.f_bound, self.rho = choose_bound(gains.get("f_bound", "auto"), regressor,
                                              r.theta0, self._dtheta)
        # the fused law's constants (nlink/fused.py): the linear bound's box, or the vertices
        self._m = len(K_c) if self.f_bound == "vertices" else 0
        self._law_constants = np.concatenate([self._dtheta, self._dK, [self.f_margin]] + (
            [theta_c.ravel(), K_c.ravel()] if self._m else []))
        self._law = fast.LawCache(regressor, self._fused_law, backend)
        self._measurements = joint_signals(5, n, N)
        self._thetas = case3_theta_layout(self.m, n, N)
        self._outputs = joint_signals(4, n, N)
        self._meas = system.DeclareVectorInputPort("measurement", 5 * n * N)
        self._qd = system.DeclareVectorInputPort("q1d", 5 * n)
        self._theta = system.DeclareVectorInputPort("theta_hat", self._thetas.size)
        system.DeclareVectorOutputPort("zd", 4 * n * N, self._calc, prerequisites_of_calc={
            system.all_input_ports_ticket(), system.all_parameters_ticket()})

    def _fused_law(self, cr):
        # fused.case3_reference_law's callable (None: the numpy route, a vertex bound too
        # large to record)
        if not (self.f_bound != "vertices" or fused.records_vertex_law(cr, self._m)):
            return None
        return fused.case3_reference_function(cr, self.mask, self._m,
                                              certified=self.f_bound == "certified")

    def signals(self, context, sample: int = 0) -> dict:
        """Everything the reference computes for one sample: zd, zd_dot, zd_ddot0, F, Psi, j0,
        theta_hat_ddot, T, Yb."""
        meas, th = self._meas.Eval(context), self._theta.Eval(context)
        if self.N > 1:
            meas, th = self._measurements.rows(meas)[sample], self._thetas.rows(th)[sample]
        return self._signals(meas, self._qd.Eval(context), th,
                             context.get_numeric_parameter(self._p).get_value())

    def _signals(self, meas, qd, th, values) -> dict:
        # one sample: the numpy route
        n, m = self.n, self.m
        kp, kv, gi, theta0, K0, P = _split_vector(values, self._sizes)
        P = P.reshape(2 * n, 2 * n)
        meas, qd = _blocks(meas, n), _blocks(qd, n)
        theta, rate, raw, c, dc = (th[i * m:(i + 1) * m] for i in range(5))
        w = th[5 * m:]
        q1, q1dot, q1ddot, q2, q2dot = meas
        zd, zd_dot, zd_ddot0, Psi, thdd, j0, T, Yb = fast_craig_reference_signals(
            self.reg, self.mask, meas, qd, kp, kv, P, theta, rate, raw, c, dc, w, gi, theta0,
            K0 * (q2dot - q1dot), backend=self.backend)
        if self.f_bound == "certified":              # +inf where the certificate fails
            dev = certified.jerk_deviation_certified(T, Yb, K0 * (q2dot - q1dot), theta0,
                                                     self._dtheta,
                                                     dKzdot=np.abs(q2dot - q1dot) * self._dK)
        elif self.f_bound == "linear":
            dev = jerk_deviation_linear_diag(T, Yb, q2dot - q1dot, theta0, K0, self._dtheta,
                                             self._dK, self.f_margin)
        else:
            dev = model.jerk_deviation_bound(T, Yb, q2dot - q1dot, theta0, K0, self.corners)
        F = np.abs(Psi) @ dev
        return dict(zd=zd, zd_dot=zd_dot, zd_ddot0=zd_ddot0, F=F, Psi=Psi, j0=j0, theta_hat_ddot=thdd,
                    T=T, Yb=Yb)

    def _row(self, meas, qd, th, values):
        s = self._signals(meas, qd, th, values)
        return np.concatenate([s["zd"], s["zd_dot"], s["zd_ddot0"], s["F"]])

    def _calc(self, context, output):
        meas, qd, th = self._meas.Eval(context), self._qd.Eval(context), self._theta.Eval(context)
        values = context.get_numeric_parameter(self._p).get_value()
        if self.N == 1:
            law = self._law.get()
            if law is not None:                           # one recorded (compiled) call
                law.into((meas, qd, th, values, self._law_constants), output.get_mutable_value())
            else:
                output.SetFromVector(self._row(meas, qd, th, values))
            self.check(output.get_value(), meas.reshape(1, -1), values, context.get_time())
            return
        meas_rows = self._measurements.rows(meas)
        self.zd_port(meas_rows, qd, self._thetas.rows(th), values, output.get_mutable_value())
        self.check(output.get_value(), meas_rows, values, context.get_time())

    def zd_port(self, meas, qd, th, values, out) -> np.ndarray:
        """The ensemble's ``zd`` port into ``out`` from the (N, 5n) measurement rows, the
        ``q1d`` port's value, the (N, 5m + n) theta_hat rows and the numeric parameter (the
        calc, and the fused evaluation; each then calls :meth:`check`)."""
        law = self._law.get()
        rows = np.empty((self.N, self._outputs.width))
        if law is not None:
            rows_into(law, (meas, qd, th, values, self._law_constants), rows)
        else:
            for i in range(self.N):
                rows[i] = self._row(meas[i], qd, th[i], values)
        self._outputs.write(rows, out)
        return out

    def check(self, zd, meas, values, t) -> None:
        """Certified F = inf (in the ``zd`` port's value ``zd``): rho(E_bar) >= 1 at this q;
        CertificateError naming it (:func:`~.systems.check_certified_F`; ``meas``: the
        (N, 5n) measurement rows, ``values``: the numeric parameter, ``t`` the time)."""
        check_certified_F(self, zd, meas, _split_vector(values, self._sizes)[3], t)


class Case3MonitorLaw:
    """V (2.21), V' (2.24) with the boundary-layer and projection terms, for Case 3.

    .. pydrake_system::

        name: LyapunovMonitor (Case 3)
        input_ports:
        - measurement
        - tracking_error
        - theta_hat
        - sliding
        - true_parameters
        output_ports:
        - lyapunov

    V  = 1/2 x^T P x + 1/2 th~^T Gamma th~,  th~ = theta^ - theta (theta: blocks theta_r / K_i)
    V' = -1/2 x^T Q x + w^T eta + th~^T Gamma (theta^' - unprojected rate)

    ``lyapunov`` = [V, V', w^T eta] (the layout of the other cases: the
    third entry is the boundary-layer term). Numeric parameter: [gamma_inv (m), P, Q (4 n^2 each)].
    Ensembles (``batch_size`` N): the ports stacked as :mod:`.samples` describes.
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, mask, gains: dict, batch_size: int = 1):
        self.system = system
        self.reg, self.n, self.p, self.mask = regressor, regressor.n, regressor.n_theta, mask
        n, p, self.m = self.n, self.p, int(mask.sum())
        self.N = N = int(batch_size)
        self._p = _param(system, np.concatenate([gains["gamma_inv"], np.ravel(gains["P"]), np.ravel(gains["Q"])]))
        self._sizes = (self.m, 4 * n * n, 4 * n * n)
        self._layouts = monitor_layouts(n, N, case3_theta_layout(self.m, n, N), p)
        self._ports = [system.DeclareVectorInputPort(name, layout.size)
                       for name, layout in self._layouts.items()]
        system.DeclareVectorOutputPort("lyapunov", 3 * N, self._calc, prerequisites_of_calc={
            system.all_input_ports_ticket(), system.all_parameters_ticket()})

    def _calc(self, context, output):
        output.SetFromVector(self.lyapunov([port.Eval(context) for port in self._ports],
                                           context.get_numeric_parameter(self._p).get_value()))

    def lyapunov(self, inputs, values) -> np.ndarray:
        """The ``lyapunov`` port's value [V (N), V' (N), w^T eta (N)] from the values of the
        input ports (in :func:`~.systems.monitor_layouts` order) and the numeric parameter:
        :meth:`sample` per sample (the calc, and the fused evaluation's logs)."""
        return monitor_rows(self, inputs, values)

    def sample(self, values, meas, tr, th, sl, par):
        """[V, V', w^T eta] of one sample from its rows of the five input ports."""
        n, p, m = self.n, self.p, self.m
        gi, P, Q = _split_vector(values, self._sizes)
        P, Q = P.reshape(2 * n, 2 * n), Q.reshape(2 * n, 2 * n)
        e1, e1dot = _blocks(tr, n)[:2]
        eta = _blocks(sl, n)[1]
        theta, rate, raw, w = th[:m], th[m:2 * m], th[2 * m:3 * m], th[5 * m:]
        tt = theta - case3_theta(self.mask, par[:p], par[p + n:])
        x = np.concatenate([e1, e1dot])
        V = 0.5 * x @ P @ x + 0.5 * tt @ (tt / gi)
        bl = float(w @ eta)
        V_dot = -0.5 * x @ Q @ x + bl + tt @ ((rate - raw) / gi)
        return [V, V_dot, bl]
