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

from .._drake import freeze_samples
from ..config import ConfigError, Gains, check_values
from ..tracking import outside_dead_zone, tracking_signals
from ..backend import Backend
from ..rigid import fast
from ..rigid.base import ModelError
from ..sliding import SlidingController
from . import certified, fused, model
from .samples import Layout, joint_signals, rows_into

__all__ = ["NLinkPlantLaw", "NLinkEstimatorLaw", "NLinkReferenceLaw", "NLinkMonitorLaw",
           "sliding_controller", "sliding_joint_values"]


#: The certified bound's build-time box checks passed in this process (:func:`choose_bound`).
_BOUND_CHOICES: dict = {}


def choose_bound(f_bound: str, reg, theta0, dtheta):
    """:func:`certified.choose_bound <flexjoint_drake.nlink.certified.choose_bound>`, its
    certified routes remembered per box: ``(bound, rho)`` for ``NLinkGains.f_bound``.

    The check of a box (:func:`~flexjoint_drake.nlink.certified.check_box`, ~0.3-0.5 s on
    chain7: 1024 sampled configurations) depends on the regressor and the box alone, and
    every diagram on that box repeats it (a study's start-up, its derived fixed step, each
    worker's batch sizes): a box that passed is not checked again in this process (keyed by
    the regressor object, theta0, dtheta and the check function itself, so a test that
    replaces the check is not answered from before). A box that fails raises each time;
    the uncertified routes warn each time."""
    if f_bound not in ("auto", "certified"):
        return certified.choose_bound(f_bound, reg, theta0, dtheta, stacklevel=4)
    check = certified.check_box
    key = (id(check), id(reg), np.asarray(theta0, float).tobytes(),
           np.asarray(dtheta, float).tobytes())
    hit = _BOUND_CHOICES.get(key)
    if hit is None or hit[0] is not reg or hit[1] is not check:
        if len(_BOUND_CHOICES) >= 64:      # a long session trying many boxes: start over
            _BOUND_CHOICES.clear()
        hit = _BOUND_CHOICES[key] = (reg, check, certified.choose_bound(f_bound, reg, theta0,
                                                                        dtheta))
    return hit[2]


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
    """A numeric parameter's blocks of the given sizes (views)."""
    return _split_vector(context.get_numeric_parameter(index).get_value(), sizes)


def _split_vector(v, sizes):
    # Plain slices: np.split costs ~10-20 us per call (it is called ~6 times per evaluation).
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

    Ensembles: ``theta_r`` of shape (N, p) (and ``J``, ``K`` per sample (N, n), or
    shared) simulates N arms, every port stacked as :mod:`.samples` describes
    (``true_parameters`` = [theta_r (p x N), J (N x n), K (N x n)]); a frozen
    sample (:meth:`freeze`) keeps its state.
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, theta_r, J, K, backend: Backend):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        n, p = self.n, self.p
        theta_r = np.array(theta_r, dtype=float)
        self.N = N = theta_r.shape[0] if theta_r.ndim == 2 else 1
        self._params = Layout([(p, False), (n, True), (n, True)], N)
        self._states = joint_signals(4, n, N)
        self._measurements = joint_signals(5, n, N)
        self._p = _param(system, self._values(theta_r, J, K))
        # Ensembles: a 0/1 mask per sample (a frozen sample's dynamics are 0)
        self._active = _param(system, np.ones(N)) if N > 1 else None
        self._law = fast.LawCache(regressor, fused.plant_function, backend)
        W = N * n
        system.DeclareContinuousState(4 * W)
        self._u = system.DeclareVectorInputPort("u", W)
        self._d = system.DeclareVectorInputPort("d", W)
        deps = {system.all_state_ticket(), _ticket(system, self._p)}
        self._meas = system.DeclareVectorOutputPort("measurement", 5 * W, self._calc_measurement,
                                                  prerequisites_of_calc=deps)
        system.DeclareVectorOutputPort("state", 4 * W, self._calc_state,
                                     prerequisites_of_calc={system.all_state_ticket()})
        system.DeclareVectorOutputPort("true_parameters", self._params.size, self._calc_parameters,
                                     prerequisites_of_calc={_ticket(system, self._p)})

    def _values(self, theta_r, J, K):
        """The numeric parameter (the ``true_parameters`` layout) of one or N arms."""
        theta_r = np.array(theta_r, dtype=float)
        N = self.N
        if theta_r.shape != ((self.p,) if N == 1 else (N, self.p)):
            want = f"{self.p}" if N == 1 else f"({N}, {self.p})"
            raise ModelError(f"theta_r must have shape {want} (base parameters"
                             f"{'' if N == 1 else ' per sample'}), got shape {theta_r.shape}")
        rows = np.empty((N, self._params.width))
        rows[:, :self.p] = theta_r.reshape(N, self.p)
        for at, name, x in ((self.p, "J (motor inertia)", J), (self.p + self.n, "K (joint stiffness)", K)):
            x = np.array(x, dtype=float)
            x = np.full(self.n, float(x)) if x.ndim == 0 else x       # K scalar: K = k I
            x = np.broadcast_to(x, (N,) + x.shape) if x.ndim == 1 else x   # shared by the samples
            if x.ndim != 2 or x.shape[0] != N:
                raise ModelError(f"{name} must have {self.n} entries (one per joint) or shape "
                                 f"({N}, {self.n}) (one row per sample), got shape {np.shape(x)}")
            for i in range(N):
                rows[i, at:at + self.n] = check_values(name, x[i], self.n, "positive",
                                                       scalar=False, error=ModelError)
        return self._params.vector(rows)

    def set_parameters(self, context, theta_r, J, K) -> None:
        """Write true parameters into this system's ``context`` (``K`` scalar: K = k I;
        an ensemble: ``theta_r`` (N, p), ``J``, ``K`` per sample or shared)."""
        context.get_mutable_numeric_parameter(self._p).SetFromVector(self._values(theta_r, J, K))

    def get_parameters(self, context):
        """(theta_r, J, K) in ``context``; K is the (n,) diagonal (an ensemble: (N, p), (N, n), (N, n))."""
        rows = self._params.rows(context.get_numeric_parameter(self._p).get_value())
        theta_r, J, K = rows[:, :self.p], rows[:, self.p:self.p + self.n], rows[:, self.p + self.n:]
        return (theta_r[0], J[0], K[0]) if self.N == 1 else (theta_r, J, K)

    def _calc_measurement(self, context, output):
        # q1'' = D^-1 (K z - C q1' - G) (model.link_acceleration), with D and C q1' + G
        # formed as products with theta_r (model.mass_and_bias: one regressor call).
        x = context.get_continuous_state_vector().CopyToVector()
        values = context.get_numeric_parameter(self._p).get_value()
        law = self._law.get()
        if self.N == 1:
            if law is not None:     # the same, recorded as one (compiled) call (fused.py)
                law.into((x, values), output.get_mutable_value())
            else:
                output.SetFromVector(self._measurement(x, values))
            return
        out = self.measurement_rows(self._states.rows(x), self._params.rows(values))
        self._measurements.write(out, output.get_mutable_value())

    def measurement_rows(self, states, params) -> np.ndarray:
        """The (N, 5n) measurement rows of an ensemble from its (N, 4n) state rows and its
        (N, p + 2n) parameter rows: the port's calc, and the fused evaluation's
        (:func:`~flexjoint_drake.nlink.ensemble.fused_nlink_derivatives`)."""
        law = self._law.get()
        out = np.empty((self.N, self._measurements.width))
        if law is not None:
            rows_into(law, (states, params), out)
        else:
            for i in range(self.N):
                out[i] = self._measurement(states[i], params[i])
        return out

    def _measurement(self, x, values):
        """One sample's measurement from its state and [theta_r, J, K] (the numpy route)."""
        theta_r, _, K = (values[:self.p], values[self.p:self.p + self.n], values[self.p + self.n:])
        q1, q1dot, q2, q2dot = _blocks(x, self.n)
        D, h = model.mass_and_bias(self.reg, q1, q1dot, theta_r, self.backend)
        q1ddot = np.linalg.solve(D, K * (q2 - q1) - h)
        return np.concatenate([q1, q1dot, q1ddot, q2, q2dot])

    def _calc_state(self, context, output):
        output.SetFromVector(context.get_continuous_state_vector().CopyToVector())

    def _calc_parameters(self, context, output):
        output.SetFromVector(context.get_numeric_parameter(self._p).get_value())

    def calc_time_derivatives(self, context, derivatives):
        # The cached measurement port: q1'' is computed once per evaluation (the
        # controller evaluated it already through its inputs). Entry by entry, so the
        # same for a sample alone or in an ensemble.
        derivatives.get_mutable_vector().SetFromVector(self.time_derivatives(
            self._meas.Eval(context), context.get_numeric_parameter(self._p).get_value(),
            self._u.Eval(context), self._d.Eval(context), self.state_mask(context)))

    def state_mask(self, context):
        """The 0/1 mask of the state's entries (4 N n; a frozen sample's 0), None for one arm."""
        if self._active is None:
            return None
        return np.tile(np.repeat(context.get_numeric_parameter(self._active).get_value(), self.n), 4)

    def time_derivatives(self, meas, values, u, d, mask) -> np.ndarray:
        """[q1', q1'', q2', q2''] (4 N n) from the ``measurement`` port's value, the numeric
        parameter, the ``u`` and ``d`` ports' and :meth:`state_mask`: entry by entry, so the
        same for a sample alone or in an ensemble (the calc, and the fused evaluation)."""
        q1, q1dot, q1ddot, q2, q2dot = _blocks(meas, self.n * self.N)
        W = self.n * self.N
        J, k = values[self.p * self.N:self.p * self.N + W], values[self.p * self.N + W:]
        q2ddot = (u + d - k * (q2 - q1)) / J
        xdot = np.concatenate([q1dot, q1ddot, q2dot, q2ddot])
        return xdot if mask is None else xdot * mask

    def freeze(self, context, samples) -> None:
        """Stop the dynamics of the given samples of an ensemble (their state is kept)."""
        freeze_samples(context, self._active, samples)


class EstimatorState:
    """What the n-link estimator laws (Cases 1, 2: :class:`NLinkEstimatorLaw`, Case 3:
    :class:`~.case3.Case3EstimatorLaw`) share: the ``tracking_error`` port's value, the
    state's time derivatives (the ``theta_hat`` port's block after theta^, ``estimates`` x N
    entries) with the frozen samples' mask, and freezing. Uses ``n``, ``N``, ``estimates``,
    the ``_theta`` port and the ``_active`` parameter (None for one arm); the numeric
    parameter begins with lambda (n)."""

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def tracking(self, meas, qd, values) -> np.ndarray:
        """The ``tracking_error`` port's value from the ``measurement`` and ``q1d`` ports' and
        the numeric parameter: entry by entry (the samples' joints side by side), the same for
        a sample alone (the calc, and the fused evaluation)."""
        lam = values[:self.n]
        return tracking_vector(_blocks(meas, self.n * self.N),
                               np.tile(_blocks(qd, self.n), self.N), np.tile(lam, self.N))

    def calc_time_derivatives(self, context, derivatives):
        derivatives.get_mutable_vector().SetFromVector(
            self.time_derivatives(self._theta.Eval(context), self.state_mask(context)))

    def state_mask(self, context):
        """The 0/1 mask of the state's entries (``estimates`` N; a frozen sample's 0), None
        for one arm."""
        if self._active is None:
            return None
        return np.tile(context.get_numeric_parameter(self._active).get_value(), self.estimates)

    def time_derivatives(self, theta_port, mask) -> np.ndarray:
        """theta_hat' (``estimates`` N) from the ``theta_hat`` port's value and :meth:`state_mask`."""
        k = self.estimates * self.N
        rates = theta_port[k:2 * k]
        return rates if mask is None else rates * mask

    def freeze(self, context, samples) -> None:
        """Stop adaptation for the given samples of an ensemble."""
        freeze_samples(context, self._active, samples)


class NLinkEstimatorLaw(EstimatorState):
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

    Ensembles (``batch_size`` N): the ports and the state stacked as :mod:`.samples`
    describes (theta_hat p x N, ``adaptation`` one flag a sample); the gains are shared.
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, gains: dict, theta_hat0, backend: Backend,
                 batch_size: int = 1):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        self.estimates = self.p     # EstimatorState: theta_hat and its rate, p x N each
        self.N = N = int(batch_size)
        n, p, W = self.n, self.p, N * self.n
        theta_hat0 = np.array(theta_hat0, dtype=float)
        if theta_hat0.shape != (p,):
            raise ModelError(f"theta_hat0 must have {p} entries, got shape {theta_hat0.shape}")
        self.dead_zone = _dead_zone_radius_value(gains)
        self._p = _param(system, np.concatenate([gains["lam"], gains["gamma_inv"], [self.dead_zone]]))
        self._active = _param(system, np.ones(N)) if N > 1 else None
        self._measurements = joint_signals(5, n, N)
        self._law = fast.LawCache(regressor, fused.adaptation_function, backend)
        system.DeclareContinuousState(BasicVector(np.repeat(theta_hat0, N)))
        self._meas = system.DeclareVectorInputPort("measurement", 5 * W)
        self._qd = system.DeclareVectorInputPort("q1d", 5 * n)
        deps = {system.all_input_ports_ticket(), _ticket(system, self._p)}
        self._tracking = system.DeclareVectorOutputPort("tracking_error", 8 * W, self._calc_tracking,
                                                      prerequisites_of_calc=deps)
        self._theta = system.DeclareVectorOutputPort(
            "theta_hat", 2 * p * N, self._calc_theta,
            prerequisites_of_calc=deps | {system.all_state_ticket()})
        self._adaptation = system.DeclareVectorOutputPort("adaptation", N, self._calc_adaptation,
                                                        prerequisites_of_calc=deps)

    def _calc_tracking(self, context, output):
        output.SetFromVector(self.tracking(self._meas.Eval(context), self._qd.Eval(context),
                                           context.get_numeric_parameter(self._p).get_value()))

    def _calc_adaptation(self, context, output):
        values = context.get_numeric_parameter(self._p).get_value()
        output.SetFromVector(self.flags(lambda: self._tracking.Eval(context), values))

    def flags(self, tracking, values) -> np.ndarray:
        """The ``adaptation`` port's value (N): 1 while adapting, 0 inside the dead zone;
        ``tracking()`` gives the ``tracking_error`` port's value (called only with a dead zone)."""
        dz = values[-1]
        flags = np.ones(self.N)
        if dz > 0.0:
            e1, e1dot = _blocks(tracking(), self.N * self.n)[:2]
            by_sample = (self.N, self.n)          # the samples' joints side by side
            flags[:] = outside_dead_zone(e1.reshape(by_sample), e1dot.reshape(by_sample), dz, axis=1)
        return flags

    def _calc_theta(self, context, output):
        values = context.get_numeric_parameter(self._p).get_value()  # [lambda, gamma_inv, dz]
        theta = context.get_continuous_state_vector().CopyToVector()
        N, p = self.N, self.p
        # e1, r, a from tracking_errors directly, not through the tracking_error port: no
        # derivative evaluation needs that port, so integration never computes it.
        law = self._law.get()
        out = output.get_mutable_value()
        out[:p * N] = theta
        if N == 1:
            if values[-1] > 0.0 and self._adaptation.Eval(context)[0] == 0.0:   # Remark 2 dead zone
                out[p:] = 0.0
            elif law is not None:   # the same, recorded as one (compiled) call (fused.py)
                law.into((self._meas.Eval(context), self._qd.Eval(context), values), out[p:])
            else:
                out[p:] = self._rate(self._meas.Eval(context), self._qd.Eval(context), values)
            return
        rates = self.rate_rows(self._measurements.rows(self._meas.Eval(context)),
                               self._qd.Eval(context), values,
                               lambda: self._adaptation.Eval(context))
        self.theta_port(theta, rates, out)

    def theta_port(self, theta, rates, out) -> np.ndarray:
        """The ensemble's ``theta_hat`` port [theta_hat (p x N), theta_hat' (p x N)] into
        ``out`` from the state and the (N, p) :meth:`rate_rows`."""
        N, p = self.N, self.p
        out[:p * N] = theta
        out[p * N:].reshape(p, N)[:] = rates.T
        return out

    def rate_rows(self, meas, qd, values, flags) -> np.ndarray:
        """theta_hat' per sample (N, p) from the (N, 5n) measurement rows, the ``q1d`` port's
        value and the numeric parameter; 0 where ``flags()`` (the ``adaptation`` port's value,
        asked for only with a dead zone) is 0 (the calc, and the fused evaluation)."""
        law = self._law.get()
        rates = np.empty((self.N, self.p))
        if law is not None:
            rows_into(law, (meas, qd, values), rates)
        else:
            for i in range(self.N):
                rates[i] = self._rate(meas[i], qd, values)
        if values[-1] > 0.0:                                               # Remark 2 dead zone
            rates[flags() == 0.0] = 0.0
        return rates

    def _rate(self, meas, qd, values):
        """One sample's theta_hat' = -Gamma^-1 Y^T r (the numpy route)."""
        lam, gamma_inv = values[:self.n], values[self.n:self.n + self.p]
        meas, qd = _blocks(meas, self.n), _blocks(qd, self.n)
        _, _, _, r, _, v, a, _ = tracking_signals(meas[0], meas[1], meas[2], qd, lam)
        return -gamma_inv * self.reg.transpose_times(meas[0], meas[1], v, a, r, backend=self.backend)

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

    Ensembles (``batch_size`` N): the ports stacked as :mod:`.samples` describes
    (``q1d`` shared); the gains and the box are shared.
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, gains: dict, box: model.NLinkBox, K, backend: Backend,
                 batch_size: int = 1):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        self.N = N = int(batch_size)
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
        # max spectral radius); "linear" / "vertices" warn (certified.choose_bound; the
        # certified check remembered per box: choose_bound)
        self.f_bound, self.rho = choose_bound(gains.get("f_bound", "auto"), regressor,
                                              box.theta0, self._dtheta)
        # The fused law's constant inputs (rigid/fast.py): the linear bound's box, and for
        # the vertex bound its m vertices.
        self._m = len(self.corners[1]) if self.f_bound == "vertices" else 0
        self._law_constants = np.concatenate([self._dtheta, [self._dk, self.f_margin]] + (
            [self.corners[0].ravel(), self.corners[1]] if self._m else []))
        self._one = np.ones(N)
        self._law = fast.LawCache(regressor, self._fused_law, backend)
        self._measurements = joint_signals(5, n, N)
        self._thetas = Layout([(p, False), (p, False)], N)
        self._outputs = joint_signals(4, n, N)
        self._meas = system.DeclareVectorInputPort("measurement", 5 * n * N)
        self._qd = system.DeclareVectorInputPort("q1d", 5 * n)
        self._theta = system.DeclareVectorInputPort("theta_hat", 2 * p * N)
        self._adaptation = system.DeclareVectorInputPort("adaptation", N)
        system.DeclareVectorOutputPort("zd", 4 * n * N, self._calc, prerequisites_of_calc={
            system.all_input_ports_ticket(), _ticket(system, self._p)})

    def _inputs(self, context):
        """The ports' values (measurement, q1d, theta_hat, adaptation), unconnected adaptation: 1."""
        adapt = self._adaptation.Eval(context) if self._adaptation.HasValue(context) else self._one
        return self._meas.Eval(context), self._qd.Eval(context), self._theta.Eval(context), adapt

    def signals(self, context, sample: int = 0) -> dict:
        """Everything the reference computes for one sample: dict of zd, zd_dot, zd_ddot0,
        Psi, j0, F, ..."""
        meas, qd, th, adapt = self._inputs(context)
        if self.N > 1:
            meas, th = self._measurements.rows(meas)[sample], self._thetas.rows(th)[sample]
        return self._signals(meas, qd, th, adapt[sample],
                             context.get_numeric_parameter(self._p).get_value())

    def _signals(self, meas, qd, th, adapt, values) -> dict:
        # one sample: the numpy route
        n, p = self.n, self.p
        lam, k_D, gamma_inv, theta0, K0, zscale = _split_vector(values, (n, n, p, p, n, n))
        meas, qd = _blocks(meas, n), _blocks(qd, n)
        gamma_inv = gamma_inv * adapt                # 0 in the dead zone: theta_hat'' = 0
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

    def _row(self, meas, qd, th, adapt, values):
        s = self._signals(meas, qd, th, adapt, values)
        return np.concatenate([s["zd"], s["zd_dot"], s["zd_ddot0"], s["F"]])

    def _calc(self, context, output):
        law = self._law.get()
        meas, qd, th, adapt = self._inputs(context)
        values = context.get_numeric_parameter(self._p).get_value()
        if self.N == 1:
            if law is not None:     # one recorded (compiled) call
                law.into((meas, qd, th, adapt, values, self._law_constants),
                         output.get_mutable_value())
            else:
                output.SetFromVector(self._row(meas, qd, th, adapt[0], values))
            self._check(context, output)
            return
        meas_rows = self._measurements.rows(meas)
        self.zd_port(meas_rows, qd, self._thetas.rows(th), adapt, values, output.get_mutable_value())
        self.check(output.get_value(), meas_rows, values, context.get_time())

    def zd_port(self, meas, qd, th, adapt, values, out) -> np.ndarray:
        """The ensemble's ``zd`` port into ``out`` from the (N, 5n) measurement rows, the
        ``q1d`` port's value, the (N, 2p) theta_hat rows, the ``adaptation`` port's value (N)
        and the numeric parameter (the calc, and the fused evaluation; each then calls
        :meth:`check`)."""
        law = self._law.get()
        rows = np.empty((self.N, self._outputs.width))
        if law is not None:
            rows_into(law, (meas, qd, th, adapt[:, None], values, self._law_constants), rows)
        else:
            for i in range(self.N):
                rows[i] = self._row(meas[i], qd, th[i], adapt[i], values)
        self._outputs.write(rows, out)
        return out

    def _check(self, context, output):
        meas = self._meas.Eval(context)
        self.check(output.get_value(), meas.reshape(1, -1) if self.N == 1 else
                   self._measurements.rows(meas), context.get_numeric_parameter(self._p).get_value(),
                   context.get_time())

    def check(self, zd, meas, values, t) -> None:
        """Certified F = inf (in the ``zd`` port's value ``zd``): rho(E_bar) >= 1 at this q;
        CertificateError naming it (``meas``: the (N, 5n) measurement rows, ``values``: the
        numeric parameter, ``t`` the time)."""
        check_certified_F(self, zd, meas, _split_vector(values, (self.n, self.n, self.p, self.p))[3], t)

    def _fused_law(self, cr):
        # fused.reference_law's callable for the regressor's CasADi functions ``cr`` (None:
        # the numpy route: no CasADi, or a vertex bound too large to record)
        if not (self.f_bound != "vertices" or fused.records_vertex_law(cr, self._m)):
            return None
        return fused.reference_function(cr, self._m, certified=self.f_bound == "certified")


def check_certified_F(law, zd, meas, theta0, t) -> None:
    """The certificate check of a reference law ``law`` (Cases 1, 2 and 3) with a certified
    F: where F = inf in the ``zd`` port's value ``zd`` (rho(E_bar) >= 1 at that q), the
    CertificateError of :func:`.certified.check_certified` for the first such sample
    (``meas``: the (N, 5n) measurement rows, ``theta0`` the box's centre, ``t`` the time)."""
    if law.f_bound != "certified":
        return
    n = law.n
    F = zd[3 * n * law.N:]
    if not np.all(np.isfinite(F)):
        i = int(np.flatnonzero(~np.isfinite(F))[0]) // n      # the first such sample
        certified.check_certified(F[i * n:(i + 1) * n], law.reg, meas[i, :n], theta0,
                                  law._dtheta, t, law.backend)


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


def sliding_controller(gains: dict, box, K=None, backend: Backend | None = None,
                       batch_size: int = 1, detect_reaching: bool = True):
    """The n-link sliding law u = K0 z + J0 (-f0 - k_s sat(sigma/delta)) per joint: the
    one-link :class:`~flexjoint_drake.sliding.SlidingController` itself with per-joint
    values (:func:`sliding_joint_values`), ports of n entries per signal, and the same
    reaching-time witness (each joint's first |sigma_i| <= delta_i; the arm's reaching time
    is the last of them). ``backend``: whether its float calcs run the numba kernel (None:
    the default). ``batch_size`` N: an ensemble's (the same values for every sample);
    ``detect_reaching`` False: no witness (ensembles read the reaching time from their log).
    """
    return SlidingController(Gains(switching=gains.get("switching", "sat")), batch_size=batch_size,
                             detect_reaching=detect_reaching,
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
    Ensembles (``batch_size`` N): the ports stacked as :mod:`.samples` describes
    (``lyapunov`` = [V (N), V' (N), term (N)]).
    """

    system_glue = True   # port calcs of a system (compile_cache.source_hash skips them)

    def __init__(self, system, regressor, gains: dict, backend: Backend, batch_size: int = 1):
        self.system, self.backend = system, backend
        self.reg, self.n, self.p = regressor, regressor.n, regressor.n_theta
        self.N = N = int(batch_size)
        n, p = self.n, self.p
        self.case = gains.get("case", 2)
        self._p = _param(system, np.concatenate([gains["lam"], gains["k_D"], gains["gamma_inv"]]))
        self._layouts = monitor_layouts(n, N, Layout([(p, False)] * 2, N), p)
        self._ports = [system.DeclareVectorInputPort(name, layout.size)
                       for name, layout in self._layouts.items()]
        self._law = fast.LawCache(regressor, lambda cr: fused.monitor_function(cr, self.case),
                                  backend)
        system.DeclareVectorOutputPort("lyapunov", 3 * N, self._calc, prerequisites_of_calc={
            system.all_input_ports_ticket(), _ticket(system, self._p)})

    def _calc(self, context, output):
        output.get_mutable_value()[:] = self.lyapunov(
            [port.Eval(context) for port in self._ports],
            context.get_numeric_parameter(self._p).get_value())

    def lyapunov(self, inputs, values) -> np.ndarray:
        """The ``lyapunov`` port's value [V (N), V' (N), term (N)] from the values of the input
        ports (in :func:`monitor_layouts` order) and the numeric parameter (the calc, and the
        fused evaluation's logs): one recorded (compiled) call per sample (a batch: CasADi's
        serial map), or :meth:`sample` per sample."""
        law = self._law.get()
        if law is None:
            return monitor_rows(self, inputs, values)
        rows = [layout.rows(x) for layout, x in zip(self._layouts.values(), inputs)]
        out = np.empty((self.N, 3))
        rows_into(law, (*rows, values), out)
        return out.T.ravel()

    def sample(self, values, meas, tr, th, sl, par):
        """[V, V', r^T eta] of one sample from its rows of the five input ports (numpy route)."""
        n, p = self.n, self.p
        lam, k_D, gamma_inv = _split_vector(values, (n, n, p))
        q1, q1dot = _blocks(meas, n)[:2]
        e1, e1dot, _, r, _, v, a, _ = _blocks(tr, n)
        theta_r, K = par[:p], par[p + n:]
        # Case 2: V divided by k, term r^T eta; Case 1: k -> 1, term r^T K eta
        k, w = (K[0], np.ones(n)) if self.case == 2 else (1.0, K)
        T, _, _ = model.mass_and_bias_regressors(self.reg, q1, q1dot, self.backend)
        YTr = self.reg.transpose_times(q1, q1dot, v, a, r, backend=self.backend)
        return model.lyapunov_values((T @ theta_r) @ r, YTr, theta_r, k, w, e1, e1dot, r,
                                     _blocks(sl, n)[1], th[:p], th[p:2 * p], lam, k_D, gamma_inv)


def monitor_layouts(n: int, N: int, theta_hat: Layout, p: int) -> dict:
    """The Lyapunov monitor's input ports (name -> :class:`.samples.Layout`), every case:
    ``theta_hat`` is the estimator's (Cases 1, 2: [theta_hat, theta_hat'], Case 3 its own)."""
    return {"measurement": joint_signals(5, n, N), "tracking_error": joint_signals(8, n, N),
            "theta_hat": theta_hat, "sliding": joint_signals(6, n, N),
            "true_parameters": Layout([(p, False), (n, True), (n, True)], N)}


def monitor_rows(law, inputs, values) -> np.ndarray:
    """The ``lyapunov`` port of a monitor law from the values ``inputs`` of its input ports
    (in :func:`monitor_layouts` order) and its numeric parameter: ``law.sample`` per sample,
    stacked [V, V', term] (the numpy route)."""
    rows = [layout.rows(x) for layout, x in zip(law._layouts.values(), inputs)]
    out = np.array([law.sample(values, *(r[i] for r in rows)) for i in range(law.N)])
    return out.T.ravel()
