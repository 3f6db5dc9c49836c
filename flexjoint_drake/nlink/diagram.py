"""Wiring the n-link Case 1 / Case 2 closed loop, and running it.

    DesiredTrajectory --q1d--> AdaptiveEstimator --theta_hat--> ReferenceGenerator --zd--> SlidingController
    AdaptiveEstimator --adaptation (0 in the Remark 2 dead zone)--> ReferenceGenerator   (Cases 1, 2)
    FlexibleJointPlant --measurement--> (estimator, reference, controller, monitor)
    SlidingController --u--> FlexibleJointPlant <--d-- DisturbanceSource --d_bound--> controller
    LyapunovMonitor <-- measurement, tracking_error, theta_hat, sliding, true_parameters

The same systems as the one-link loop (flexjoint_drake.diagram), given the arm's
regressor model's laws (``law=``, :mod:`.laws`); the same wires.
"""

from __future__ import annotations

import warnings

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from ..config import (ConfigError, DisturbanceConfig, DivergenceBounds, SimulationOptions,
                      TrajectoryConfig)
from ..rigid import FlexibleArm
from ..diagram import LOGGED_PORTS, add_step_log, connect_closed_loop
from ..disturbance import DisturbanceSource
from ..estimator import AdaptiveEstimator
from ..lyapunov import LyapunovMonitor
from ..plant import FlexibleJointPlant
from ..reference import ReferenceGenerator
from ..results import Result, chatter_band, logged_ports, reaching_of, signals_of
from ..simulation import Progress, advance
from ..sliding import SlidingController
from ..trajectories import DesiredTrajectory
from ..rigid.base import ModelError
from . import laws, layer, model
from .model import NLinkBox, NLinkGains
from ..backend import Backend, resolve
from .systems import sliding_controller

__all__ = ["NLinkDiagram", "ArmParameters", "build_nlink_diagram", "simulate_nlink",
           "case2_stiffness", "case1_stiffness"]

LOGGED = LOGGED_PORTS    # the one-link loop's logged ports, the same for every n


def case2_stiffness(arm) -> float:
    """The common stiffness k of a FlexibleArm with K = k I; ModelError otherwise (Case 2).
    ``arm`` may be the (N, n) stiffnesses of an ensemble: then every sample's K = k_s I is
    checked and the (N,) k_s are returned."""
    K = np.asarray(arm.K if isinstance(arm, (FlexibleArm, ArmParameters)) else arm, float)
    rows = np.atleast_2d(K)
    if not np.all(rows == rows[:, :1]):
        bad = K if K.ndim == 1 else rows[np.flatnonzero(np.any(rows != rows[:, :1], 1))[0]]
        raise ModelError(f"Case 2 needs K = k I (equal stiffness at every joint), got K = {bad}")
    return float(K[0]) if K.ndim == 1 else rows[:, 0].copy()


def case1_stiffness(true_arm, nominal_arm: FlexibleArm) -> np.ndarray:
    """The known diagonal K (n) of Case 1: the nominal arm's, which must equal the true arm's
    (every true arm's, for an :class:`ArmParameters` ensemble)."""
    K_nom = np.asarray(nominal_arm.K, float)
    for K_true in np.atleast_2d(np.asarray(true_arm.K, float)):
        if not np.allclose(K_true, K_nom, rtol=1e-12, atol=0.0):
            raise ModelError(f"Case 1 assumes K known: true K = {K_true} differs from the "
                             f"controller's K = {K_nom} (use case 2 for an unknown k)")
    return K_nom.copy()


def true_theta(regressor, rigid) -> np.ndarray:
    """Base parameters of ``rigid`` in ``regressor``'s basis (same geometry, other inertias)."""
    return regressor.theta(rigid.lumped_parameters())


@dataclass(frozen=True, eq=False)
class ArmParameters:
    """The true parameters of N arms of one geometry: what an ensemble simulates.

    ``theta_r`` (N, p) rigid base parameters in the nominal arm's basis, ``J`` (N, n)
    motor inertias [kg m^2], ``K`` (N, n) joint stiffnesses [N m/rad]. Plain arrays:
    they pickle (worker processes rebuild no Drake plant for them).
    """

    theta_r: np.ndarray
    J: np.ndarray
    K: np.ndarray

    def __post_init__(self):
        arrays = [np.array(getattr(self, f), dtype=float) for f in ("theta_r", "J", "K")]
        if any(a.ndim != 2 for a in arrays) or len({a.shape[0] for a in arrays}) != 1 \
                or arrays[1].shape != arrays[2].shape:
            raise ModelError(f"ArmParameters needs theta_r (N, p), J (N, n) and K (N, n), got shapes "
                             f"{[a.shape for a in arrays]}")
        for name, a in zip(("theta_r", "J", "K"), arrays):
            if not np.all(np.isfinite(a)):
                raise ModelError(f"ArmParameters.{name} must be finite")
            object.__setattr__(self, name, a)
        if np.any(arrays[1] <= 0.0) or np.any(arrays[2] <= 0.0):
            bad = np.flatnonzero(np.any(arrays[1] <= 0.0, 1) | np.any(arrays[2] <= 0.0, 1))
            raise ModelError(f"ArmParameters: J and K must be > 0 (samples {bad.tolist()[:5]})")

    @classmethod
    def of(cls, regressor, arms) -> "ArmParameters":
        """The parameters of FlexibleArms (one, or a sequence) in ``regressor``'s basis."""
        arms = [arms] if isinstance(arms, FlexibleArm) else list(arms)
        n = regressor.n
        for a in arms:
            if not isinstance(a, FlexibleArm) or a.n != n:
                raise ModelError(f"true arms must be FlexibleArms of {n} joints")
        return cls(np.array([true_theta(regressor, a.rigid) for a in arms]),
                   np.array([np.broadcast_to(a.J, (n,)) for a in arms]),
                   np.array([np.broadcast_to(a.K, (n,)) for a in arms]))

    @property
    def batch_size(self) -> int:
        return self.theta_r.shape[0]

    def sample(self, i: int) -> "ArmParameters":
        """Sample ``i`` alone (a batch of one)."""
        return ArmParameters(self.theta_r[i:i + 1], self.J[i:i + 1], self.K[i:i + 1])

    def law_arguments(self):
        """(theta_r, J, K) as the plant law takes them: one arm's vectors, or the (N, .) rows."""
        if self.batch_size == 1:
            return self.theta_r[0], self.J[0], self.K[0]
        return self.theta_r, self.J, self.K


@dataclass
class NLinkDiagram:
    """The built diagram and handles to its systems."""

    diagram: object
    plant: FlexibleJointPlant
    trajectory: DesiredTrajectory
    disturbance: DisturbanceSource
    estimator: AdaptiveEstimator
    reference: ReferenceGenerator
    controller: SlidingController
    monitor: LyapunovMonitor
    logs: dict = field(default_factory=dict)
    #: The period [s] of the logs (None: not logged).
    log_period: float | None = None
    #: The sliding port logged at every step of a sgn run (``chatter_step``), or None.
    step_log: object = None
    #: Case 3 with projection: how D1_hat's invertibility over the widened projection box was
    #: established (:class:`~.d1_certificate.D1Certificate`: "certified" or
    #: "per-configuration"), or None.
    d1_certificate: object = None
    #: Case 3 with sat: the boundary layer's :class:`~.layer.LayerChoice` (derived or checked).
    layer_choice: object = None

    @property
    def n(self) -> int:
        return self.plant.n

    def controller_record(self) -> dict:
        """What the builder chose for the controller, JSON-ready, as single runs and studies
        record it: ``f_bound`` and ``bound`` ("certified", "first-order" or "vertices"),
        ``certificate_rho`` (the build-time sampled max rho(E_bar), or None) and, in Case 3,
        ``boundary_layer`` (:meth:`.layer.LayerChoice.to_dict`), ``d1_hat_invertible`` (how
        D1_hat's invertibility over the box was established) and ``d1_hat_certificate``."""
        from .certified import bound_kind
        f_bound = getattr(self.reference, "f_bound", None)
        rho = getattr(self.reference, "rho", None)
        out = {"f_bound": f_bound, "bound": bound_kind(f_bound),
               "certificate_rho": None if rho is None else float(rho)}
        if self.layer_choice is not None:
            out["boundary_layer"] = self.layer_choice.to_dict()
        if self.d1_certificate is not None:
            out["d1_hat_invertible"] = self.d1_certificate.method   # "certified" | "per-configuration"
            out["d1_hat_certificate"] = self.d1_certificate.record()
        return out

    @property
    def batch_size(self) -> int:
        """Number of arms simulated together (1 for a single run)."""
        return self.plant.batch_size

    def create_context(self, q1=None, q1dot=None, q2=None, q2dot=None, on_surface=False,
                       pretension=False):
        """A context with the given initial state (default 0; q2 = q1 when q2 is None).

        ``on_surface``: overwrite q2, q2' so that eta = eta' = 0 (sigma = 0) at t = 0:
        zd does not depend on q2 or q2'; zd' depends on q2 only (through q1''), so
        q2 = q1 + zd, then q2' = q1' + zd'. Off the trajectory or with a model
        error this asks for a motor-speed step (zd' ~ -K_D q1''), which costs
        a torque spike at t = 0.
        ``pretension``: overwrite q2 only, q2 = q1 + zd (eta(0) = 0, springs
        loaded as the controller wants), keeping q2' (default 0, motors at
        rest): sigma(0) = -zd'(0) is small and the reaching phase short.
        An ensemble: every sample starts from these joint values (q2 set per sample).
        """
        context = self.diagram.CreateDefaultContext()
        self.set_initial_state(context, q1, q1dot, q2, q2dot, on_surface, pretension)
        return context

    def set_initial_state(self, context, q1=None, q1dot=None, q2=None, q2dot=None,
                          on_surface=False, pretension=False, samples=None) -> None:
        """:meth:`create_context`'s initial state written into ``context`` (the estimates
        too: the estimator's initial ones); ``samples`` (indices) restricts it to those
        samples of an ensemble."""
        n, N = self.n, self.batch_size
        W = n * N
        vec = {name: model.check_joint_vector(f"initial {name}", np.zeros(n) if x is None else x, n)
               for name, x in (("q1", q1), ("q1dot", q1dot), ("q2", q2), ("q2dot", q2dot))}
        if q2 is None:
            vec["q2"] = vec["q1"].copy()
        pc = self.plant.GetMyMutableContextFromRoot(context)
        old = pc.get_continuous_state_vector().CopyToVector()
        x = np.concatenate([np.tile(vec[k], N) for k in ("q1", "q1dot", "q2", "q2dot")])
        pc.SetContinuousState(x)
        ec = self.estimator.GetMyMutableContextFromRoot(context)
        theta_old = ec.get_continuous_state_vector().CopyToVector()
        ec.SetContinuousState(self.estimator.CreateDefaultContext().get_continuous_state_vector()
                              .CopyToVector())           # the initial estimates
        port = self.reference.get_output_port(0)
        rc = self.reference.GetMyContextFromRoot(context)
        if on_surface or pretension:
            x[2 * W:3 * W] = np.tile(vec["q1"], N) + port.Eval(rc)[:W]
            pc.SetContinuousState(x)
        if on_surface:
            x[3 * W:] = np.tile(vec["q1dot"], N) + port.Eval(rc)[W:2 * W]
            pc.SetContinuousState(x)
        if samples is not None:                 # keep the other samples' state
            keep = np.ones(N, bool)
            keep[np.asarray(samples, int)] = False
            x.reshape(4, N, n)[:, keep] = old.reshape(4, N, n)[:, keep]
            pc.SetContinuousState(x)
            theta = ec.get_continuous_state_vector().CopyToVector()
            theta.reshape(-1, N)[:, keep] = theta_old.reshape(-1, N)[:, keep]
            ec.SetContinuousState(theta)


def build_nlink_diagram(true_arm, nominal_arm: FlexibleArm, box: NLinkBox | None = None,
                        gains: NLinkGains = NLinkGains(), trajectories=None, disturbances=None,
                        theta_hat0=None, log_period: float | None = None,
                        backend: Backend | None = None, detect_reaching: bool = True,
                        chatter_step: float | None = None) -> NLinkDiagram:
    """Build the Case 1 or Case 2 closed loop (``gains.case``) for an n-link flexible-joint arm.

    Parameters
    ----------
    true_arm, nominal_arm : FlexibleArm
        The simulated plant and the controller's model; same geometry (joint
        frames), other inertias allowed. Case 2: both with K = k I. Case 1:
        any diagonal K, the same in both (K known). ``true_arm`` an
        :class:`ArmParameters` of N arms: an ensemble, N closed loops in one
        diagram (every port stacked as :mod:`.samples` describes; the same
        controller, trajectory and disturbance for all).
    box : NLinkBox, optional
        Parameter bounds; default :meth:`NLinkBox.around` the nominal arm
        (+/-10 % theta_r and J, +/-50 % k; Case 1 ignores the k fields).
    gains : NLinkGains
        ``gains.case`` selects Case 1 (2.3) or Case 2 (2.14). ``gains.dead_zone``
        "auto" is resolved here to :func:`model.dead_zone_radius` (Case 1 with
        W = K) or, Case 3, :func:`craig.dead_zone_radius` with the sampled
        max ||D1_hat^-1|| over the widened projection box; the radius used is
        ``estimator.dead_zone``. ``gains.gamma_inv`` "auto" is resolved here too
        (:func:`model.default_gamma_inv`; Case 1 with the known K, the nominal arm's).
    trajectories, disturbances : sequences of n TrajectoryConfig / DisturbanceConfig
        Default: smooth 0 -> 0.5 rad steps (9th-order smoothstep over 2 s) and no disturbance.
    theta_hat0 : array (p,), optional
        Initial estimate of theta = theta_r/k (Case 2; default theta0/k0) or of
        theta = theta_r (Case 1; default theta0), theta0 the nominal arm's.
    log_period : float, optional
        Log every port of :data:`LOGGED` at this period [s].
    backend : Backend, optional
        The route of the laws and kernels (:class:`~flexjoint_drake.backend.Backend`),
        handed to every system; default :meth:`Backend.default` (the fastest available).
    detect_reaching : bool
        The sliding controller's reaching-time witness (False for the fixed-step
        ensembles, which read the reaching time from their log).
    chatter_step : float, optional
        Also log the sliding port at this period [s] (``step_log``: a sgn run logged more
        coarsely than it steps, :func:`~flexjoint_drake.config.chatter_step_of`).
    """
    n = nominal_arm.n
    reg = nominal_arm.rigid.regressor_model
    truth = true_arm if isinstance(true_arm, ArmParameters) else ArmParameters.of(reg, true_arm)
    if truth.J.shape[1] != n or truth.theta_r.shape[1] != reg.n_theta:
        raise ModelError(f"true arm has {truth.J.shape[1]} joints and {truth.theta_r.shape[1]} base "
                         f"parameters, nominal arm {n} and {reg.n_theta}")
    theta0 = true_theta(reg, nominal_arm.rigid)
    backend = resolve(backend)
    if gains.case == 3:
        return _build_case3(truth, nominal_arm, reg, theta0, box, gains, trajectories,
                            disturbances, theta_hat0, log_period, backend, detect_reaching,
                            chatter_step)
    case = gains.case
    K = case1_stiffness(truth, nominal_arm) if case == 1 else None
    g = gains.resolved(n, reg.n_theta, K=K)  # validates gains.case; gamma_inv "auto" (Case 1: mean K)
    if case == 1:
        k0 = float(np.mean(K))           # only a placeholder for the box's (ignored) k fields
    else:
        K, k0 = None, case2_stiffness(nominal_arm)
        case2_stiffness(truth)           # every true arm with K = k I
    box = box if box is not None else NLinkBox.around(theta0, nominal_arm.J, k0)
    g["switching"], g["case"] = gains.switching, case
    if g["dead_zone"] == "auto":            # Remark 2: W = K (Case 1) or I (Case 2)
        g["dead_zone"] = model.dead_zone_radius(g["lam"], g["k_D"], g["delta"], g["phi"],
                                                K if case == 1 else None)
    if theta_hat0 is None:
        theta_hat0 = theta0 if case == 1 else theta0 / k0
    N = truth.batch_size
    systems = dict(
        plant=FlexibleJointPlant(law=laws.plant_law(reg, *truth.law_arguments()), backend=backend),
        estimator=AdaptiveEstimator(g, theta_hat0, N, law=laws.estimator_law(reg), backend=backend),
        reference=ReferenceGenerator(g, box, N, law=laws.reference_law(reg, K=K), backend=backend),
        controller=sliding_controller(g, box, K, backend, N, detect_reaching),
        monitor=LyapunovMonitor(g, N, law=laws.monitor_law(reg), backend=backend))
    return _wire(systems, trajectories, disturbances, log_period, case, chatter_step)


def _defaults(n, trajectories, disturbances):
    trajectories = (list(trajectories) if trajectories is not None else
                    [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, 0.5))] * n)
    disturbances = (list(disturbances) if disturbances is not None else
                    [DisturbanceConfig(amplitude=0.0)] * n)
    for name, seq in (("trajectories", trajectories), ("disturbances", disturbances)):
        if len(seq) != n:
            raise ModelError(f"{name} must have one entry per joint ({n}), got {len(seq)}")
    return trajectories, disturbances


def _build_case3(truth, nominal_arm, reg, theta0, box, gains, trajectories, disturbances,
                 theta_hat0, log_period, backend: Backend, detect_reaching: bool = True,
                 chatter_step: float | None = None):
    """Case 3 (K diagonal, unknown; Craig's law with projection): see :mod:`.case3`;
    ``backend`` handed to every system."""
    from . import craig
    n = nominal_arm.n
    K0 = np.asarray(nominal_arm.K, float)
    if box is None:
        box = craig.Case3Box.around(theta0, nominal_arm.J, K0)
    elif isinstance(box, NLinkBox):           # its relative k width, per joint around K0
        box = craig.Case3Box(box, K0, K0 * box.k_lower / box.k0, K0 * box.k_upper / box.k0)
    if not isinstance(box, craig.Case3Box):
        raise ConfigError(f"Case 3 needs a Case3Box or an NLinkBox, got {type(box).__name__}")
    mask = craig.active_columns(reg)
    m = int(mask.sum())
    g = gains.resolved(n, m, K=K0)          # gamma_inv "auto": model.default_gamma_inv
    g["P"], _ = craig.lyapunov_matrix(g["kp"], g["kv"], g["Q"])
    g["switching"], g["case"] = gains.switching, 3
    lower, upper = craig.parameter_bounds(mask, box)
    lo_w, hi_w = craig.widened_bounds(lower, upper)
    certificate = None
    if g["projection"]:                       # theta_hat stays in the widened box [lo_w, hi_w]
        # proven for every q where tractable (vertices x grid + Lipschitz), else
        # per configuration (at sampled q here, and by the estimator at every q of the run)
        certificate = _box_check(craig.certify_invertible_over_box, reg, mask, lo_w, hi_w)
    per_q = certificate is not None and certificate.method == "per-configuration"
    # delta: derived ("auto") or checked against the layer's own loop (nlink/layer.py),
    # after D1_hat's invertibility over the box is established
    layer_choice = None
    if g["switching"] == "sat":
        derive = isinstance(g["delta"], str)
        try:
            A_range = _box_check(layer.d1_inverse_diagonal_range, reg, mask, lower, upper)
        except ConfigError as exc:
            if derive:                        # no delta without diag(D1^-1) over the box
                raise
            warnings.warn(f"Case 3 boundary layer not checked: {exc}", RuntimeWarning,
                          stacklevel=3)
            A_range = None
        if A_range is not None:
            layer_choice = layer.choose_case3_layer(g, box, A_range,
                                                    delta=None if derive else g["delta"])
            g["delta"] = layer_choice.delta
    elif isinstance(g["delta"], str):         # sgn: delta only marks the reaching log
        g["delta"] = np.full(n, model.DEFAULT_DELTA)
    if g["dead_zone"] == "auto":              # Remark 2 / 3 with a bound on ||D1_hat^-1||
        if not g["projection"]:
            raise ConfigError("dead_zone 'auto' in Case 3 needs the projection: without it "
                              "||D1_hat^-1|| has no bound (give a radius instead)")
        # the certificate's proven bound where it certified, else the sampled maximum
        proven = getattr(certificate, "inverse_norm", None)
        g["d1_inv_norm"] = (float(proven) if proven is not None and certificate.method == "certified"
                            else _box_check(craig.max_d1_hat_inverse_norm, reg, mask, lo_w, hi_w))
        g["dead_zone"] = craig.dead_zone_radius(g["P"], g["Q"], g["delta"], g["phi"], g["d1_inv_norm"])
    theta_hat0 = craig.case3_theta(mask, box.theta0, box.K0) if theta_hat0 is None else theta_hat0
    theta_hat0 = np.array(theta_hat0, dtype=float)
    if theta_hat0.shape != (m,):
        raise ModelError(f"Case 3 theta_hat0 must have {m} entries (active blocks of theta_r / K_i), "
                         f"got shape {theta_hat0.shape}")
    if g["projection"] and np.any((theta_hat0 < lo_w) | (theta_hat0 > hi_w)):
        bad = np.flatnonzero((theta_hat0 < lo_w) | (theta_hat0 > hi_w))
        raise ConfigError(f"Case 3 theta_hat0 entries {bad.tolist()} lie outside the projection box "
                          f"(theta_r bounds / K bounds, widened by the projection band): start the "
                          f"estimate inside it")
    N = truth.batch_size
    systems = dict(
        plant=FlexibleJointPlant(law=laws.plant_law(reg, *truth.law_arguments()), backend=backend),
        estimator=AdaptiveEstimator(g, theta_hat0, N, backend=backend, law=laws.estimator_law(
            reg, mask=mask, lower=lower, upper=upper, projection=g["projection"],
            d1_check=per_q)),
        reference=ReferenceGenerator(g, box, N, law=laws.reference_law(reg, mask=mask), backend=backend),
        controller=sliding_controller(g, box, backend=backend, batch_size=N,
                                      detect_reaching=detect_reaching),
        monitor=LyapunovMonitor(g, N, law=laws.monitor_law(reg, mask=mask), backend=backend))
    system = _wire(systems, trajectories, disturbances, log_period, 3, chatter_step)
    system.d1_certificate = certificate
    system.layer_choice = layer_choice
    return system


#: Case 3's box checks done in this process (:func:`_box_check`).
_BOX_CHECKS: dict = {}


def _box_check(check, reg, mask, lower, upper):
    """``check(reg, mask, lower, upper)`` (craig.certify_invertible_over_box,
    craig.max_d1_hat_inverse_norm), remembered per box: they depend on the regressor and the
    box alone, and every Case 3 diagram on a box repeats them (chain7: ~1.5 s of the
    per-configuration certificate at 4096 q; a study builds one per case at start-up, one
    for its derived fixed step and one per worker and batch size). Keyed by the check itself (a test that replaces it is not
    answered from before), the regressor object and the arrays' values; a check that
    raises is not remembered."""
    arrays = [np.asarray(a) for a in (mask, lower, upper)]
    key = (id(check), id(reg), *((a.dtype.str, a.shape, a.tobytes()) for a in arrays))
    hit = _BOX_CHECKS.get(key)
    if hit is None or hit[0] is not reg or hit[1] is not check:
        if len(_BOX_CHECKS) >= 64:        # a long session trying many boxes: start over
            _BOX_CHECKS.clear()
        hit = _BOX_CHECKS[key] = (reg, check, check(reg, mask, lower, upper))
    return hit[2]


def _wire(systems, trajectories, disturbances, log_period, case,
          chatter_step=None) -> NLinkDiagram:
    trajectories, disturbances = _defaults(systems["plant"].n, trajectories, disturbances)
    b = DiagramBuilder()
    add = b.AddNamedSystem
    systems = dict(systems, trajectory=DesiredTrajectory(trajectories),
                   disturbance=DisturbanceSource(disturbances, systems["plant"].batch_size))
    h = {name: add(name, system) for name, system in systems.items()}
    connect_closed_loop(b, h)
    logs = {}
    if log_period is not None:
        for name, (sys, port) in LOGGED.items():
            logs[name] = LogVectorOutput(h[sys].GetOutputPort(port), b, log_period)
    step_log = add_step_log(b, h["controller"], chatter_step)
    diagram = b.Build()
    diagram.set_name(f"kwan_yeung_nlink_case{case}")
    return NLinkDiagram(diagram=diagram, logs=logs, log_period=log_period, step_log=step_log, **h)


def simulate_nlink(system: NLinkDiagram, t_final: float, context=None, accuracy: float = 1e-4,
                   max_step: float = 0.01, integrator: str = "runge_kutta3",
                   bounds: DivergenceBounds | None = None, progress=None,
                   progress_period: float = 5.0, name: str | None = None,
                   record: dict | None = None, fixed_step: float | None = None) -> Result:
    """Integrate ``system`` (built with a ``log_period``) to ``t_final`` [s].

    Returns a :class:`~flexjoint_drake.results.Result` (the one result type of every
    run: signals of shape (T, n), :meth:`~flexjoint_drake.results.Result.summary` with
    the run contract); ``name`` defaults to the diagram's name, ``record`` (JSON-ready)
    describes the run in its summary (model, case, parameters, ...).

    ``fixed_step`` [s]: a fixed step without error control instead of ``accuracy``; the
    ideal ``sign`` switching without one runs at
    :data:`~flexjoint_drake.simulation.SIGN_FIXED_STEP`, as one link does (``make_simulator``).
    ``progress`` (e.g. ``print``): called with a line (simulated time, steps, wall
    time) every ``progress_period`` seconds of wall time while the run lasts.

    A run that diverges ends cleanly: a state or the torque that is not finite or
    leaves ``bounds`` (:class:`~flexjoint_drake.config.DivergenceBounds`; the states
    checked after every step, the torque at every logging time, by the one
    :class:`~flexjoint_drake.simulation.DivergenceGuard` of every run), or an
    integrator failure, stops it and sets ``diverged``, ``divergence_time`` and
    ``divergence_reason``; the logs up to then are kept. The reaching time comes from
    the sliding controller's witness function (each joint's first |sigma_i| <= delta_i;
    the run's is the last joint's).

    Defaults (measured on the 2-link Case 2 run of tests/test_nlink.py, 0.5 s, against
    runge_kutta5 at accuracy 1e-10): runge_kutta3 at accuracy 1e-4 is within 1.1e-9 rad
    in q1 and 1.5e-8 in theta_hat of the reference with 23 % fewer evaluations than
    at 1e-6 (1.1e-11 rad); 1e-3 saves nothing more (2.3e4 evaluations either way).
    The steps are not set by the accuracy but by stability: inside the boundary layer
    sigma has the pole -(J0/J) k_s / delta, and from an on-surface start k_s(0) is
    ~1e6 (F(0) from the motor speed z'(0) = zd'(0) ~ 1e3 rad/s), so RK3 runs at its
    stability limit h (J0/J) k_s / delta ~ 2.5 with h ~ 1e-7 s for the first
    millisecond (86 % of the steps of a 0.5 s run) until k_s decays. Implicit
    schemes cost more here (radau3 at 1e-6: 1.7x the evaluations; implicit_euler at
    1e-4: 3x; radau3 at 1e-4 had not covered 0.02 s after 4 min, > 10x): their
    Jacobians are finite differences of these Python systems.
    """
    if not system.logs:
        raise ConfigError("build the diagram with a log_period to simulate_nlink it")
    context = system.create_context() if context is None else context
    log_period = system.log_period
    options = SimulationOptions(t_final=t_final, integrator=integrator, accuracy=accuracy,
                                max_step=max_step, log_period=log_period, fixed_step=fixed_step,
                                divergence=DivergenceBounds() if bounds is None else bounds)
    report = None if progress is None else Progress(progress, progress_period, t_final, "nlink")
    outcome = advance(system, context, options, system.controller.switching, report=report)
    t, ports = logged_ports(system.logs, context)
    reach, per_joint = reaching_of(system.controller, context)
    est = system.estimator
    signals = {**signals_of(ports, system.n), **chatter_band(t, system.step_log, context, system.n)}
    return Result(name=name or system.diagram.get_name(), t=t, signals=signals,
                  t_final=float(t_final), reaching_time=reach, reaching_times=per_joint,
                  diverged=outcome.diverged, divergence_time=outcome.divergence_time,
                  divergence_reason=outcome.divergence_reason, wall_time=outcome.wall_time,
                  steps=outcome.steps, n=system.n, ports=ports, record=dict(record or {}),
                  estimates=getattr(est, "m", getattr(est, "p", 0)))
