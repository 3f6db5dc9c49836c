"""Wiring the n-link Case 1 / Case 2 closed loop, and running it.

    NLinkTrajectory --q1d--> NLinkEstimator --theta_hat--> NLinkReference --zd--> NLinkSlidingController
    NLinkPlant --measurement--> (estimator, reference, controller, monitor)
    NLinkSlidingController --u--> NLinkPlant <--d-- NLinkDisturbance --d_bound--> controller
    NLinkLyapunovMonitor <-- measurement, tracking_error, theta_hat, sliding, true_parameters
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator, SimulatorConfig
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from ..config import ConfigError, DisturbanceConfig, TrajectoryConfig
from ..rigid import FlexibleArm
from ..rigid.base import ModelError
from . import model
from .model import NLinkBox, NLinkGains
from .systems import (NLinkDisturbance, NLinkEstimator, NLinkLyapunovMonitor, NLinkPlant,
                      NLinkReference, NLinkSlidingController, NLinkTrajectory)

__all__ = ["NLinkDiagram", "build_nlink_diagram", "simulate_nlink", "NLinkResult", "case2_stiffness",
           "case1_stiffness"]

LOGGED = {"measurement": ("plant", "measurement"), "q1d": ("trajectory", "q1d"),
          "tracking_error": ("estimator", "tracking_error"), "theta_hat": ("estimator", "theta_hat"),
          "zd": ("reference", "zd"), "sliding": ("controller", "sliding"),
          "lyapunov": ("monitor", "lyapunov"), "d": ("disturbance", "d")}


def case2_stiffness(arm: FlexibleArm) -> float:
    """The common stiffness k of a FlexibleArm with K = k I; ModelError otherwise (Case 2)."""
    K = np.asarray(arm.K)
    if not np.allclose(K, K[0], rtol=0.0, atol=0.0):
        raise ModelError(f"Case 2 needs K = k I (equal stiffness at every joint), got K = {K}")
    return float(K[0])


def case1_stiffness(true_arm: FlexibleArm, nominal_arm: FlexibleArm) -> np.ndarray:
    """The known diagonal K (n) of Case 1: the nominal arm's, which must equal the true arm's."""
    K_true, K_nom = np.asarray(true_arm.K, float), np.asarray(nominal_arm.K, float)
    if not np.allclose(K_true, K_nom, rtol=1e-12, atol=0.0):
        raise ModelError(f"Case 1 assumes K known: true K = {K_true} differs from the "
                         f"controller's K = {K_nom} (use case 2 for an unknown k)")
    return K_nom.copy()


def true_theta(regressor, rigid) -> np.ndarray:
    """Base parameters of ``rigid`` in ``regressor``'s basis (same geometry, other inertias)."""
    return regressor.theta(rigid.lumped_parameters())


@dataclass
class NLinkDiagram:
    """The built diagram and handles to its systems."""

    diagram: object
    plant: NLinkPlant
    trajectory: NLinkTrajectory
    disturbance: NLinkDisturbance
    estimator: NLinkEstimator
    reference: NLinkReference
    controller: NLinkSlidingController
    monitor: NLinkLyapunovMonitor
    logs: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.plant.n

    def create_context(self, q1=None, q1dot=None, q2=None, q2dot=None, on_surface=False):
        """A context with the given initial state (default 0; q2 = q1 when q2 is None).

        ``on_surface``: overwrite q2, q2' so that eta = eta' = 0 (sigma = 0) at t = 0:
        zd does not depend on q2 or q2'; zd' depends on q2 only (through q1''), so
        q2 = q1 + zd, then q2' = q1' + zd'.
        """
        n = self.n
        vec = {name: model.check_joint_vector(f"initial {name}", np.zeros(n) if x is None else x, n)
               for name, x in (("q1", q1), ("q1dot", q1dot), ("q2", q2), ("q2dot", q2dot))}
        if q2 is None:
            vec["q2"] = vec["q1"].copy()
        context = self.diagram.CreateDefaultContext()
        pc = self.plant.GetMyMutableContextFromRoot(context)
        x = np.concatenate([vec["q1"], vec["q1dot"], vec["q2"], vec["q2dot"]])
        pc.SetContinuousState(x)
        if on_surface:
            port = self.reference.get_output_port(0)
            rc = self.reference.GetMyContextFromRoot(context)
            x[2 * n:3 * n] = vec["q1"] + port.Eval(rc)[:n]
            pc.SetContinuousState(x)
            x[3 * n:] = vec["q1dot"] + port.Eval(rc)[n:2 * n]
            pc.SetContinuousState(x)
        return context


def build_nlink_diagram(true_arm: FlexibleArm, nominal_arm: FlexibleArm, box: NLinkBox | None = None,
                        gains: NLinkGains = NLinkGains(), trajectories=None, disturbances=None,
                        theta_hat0=None, log_period: float | None = None) -> NLinkDiagram:
    """Build the Case 1 or Case 2 closed loop (``gains.case``) for an n-link flexible-joint arm.

    Parameters
    ----------
    true_arm, nominal_arm : FlexibleArm
        The simulated plant and the controller's model; same geometry (joint
        frames), other inertias allowed. Case 2: both with K = k I. Case 1:
        any diagonal K, the same in both (K known).
    box : NLinkBox, optional
        Parameter bounds; default :meth:`NLinkBox.around` the nominal arm
        (+/-10 % theta_r and J, +/-50 % k; Case 1 ignores the k fields).
    gains : NLinkGains
        ``gains.case`` selects Case 1 (2.3) or Case 2 (2.14).
    trajectories, disturbances : sequences of n TrajectoryConfig / DisturbanceConfig
        Default: smooth 0 -> 0.5 rad steps (9th-order smoothstep over 2 s) and no disturbance.
    theta_hat0 : array (p,), optional
        Initial estimate of theta = theta_r/k (Case 2; default theta0/k0) or of
        theta = theta_r (Case 1; default theta0), theta0 the nominal arm's.
    log_period : float, optional
        Log every port of :data:`LOGGED` at this period [s].
    """
    n = nominal_arm.n
    if true_arm.n != n:
        raise ModelError(f"true arm has {true_arm.n} joints, nominal arm {n}")
    reg = nominal_arm.rigid.regressor_model
    theta0 = true_theta(reg, nominal_arm.rigid)
    g = gains.resolved(n, reg.n_theta)      # validates gains.case first
    case = gains.case
    if case == 1:
        K = case1_stiffness(true_arm, nominal_arm)
        k0 = float(np.mean(K))           # only a placeholder for the box's (ignored) k fields
    else:
        K, k0 = None, case2_stiffness(nominal_arm)
    box = box if box is not None else NLinkBox.around(theta0, nominal_arm.J, k0)
    trajectories = (list(trajectories) if trajectories is not None else
                    [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, 0.5))] * n)
    disturbances = (list(disturbances) if disturbances is not None else
                    [DisturbanceConfig(amplitude=0.0)] * n)
    for name, seq in (("trajectories", trajectories), ("disturbances", disturbances)):
        if len(seq) != n:
            raise ModelError(f"{name} must have one entry per joint ({n}), got {len(seq)}")
    g["switching"], g["case"] = gains.switching, case
    if theta_hat0 is None:
        theta_hat0 = theta0 if case == 1 else theta0 / k0

    b = DiagramBuilder()
    add = b.AddNamedSystem
    h = dict(
        plant=add("plant", NLinkPlant(reg, true_theta(reg, true_arm.rigid), true_arm.J,
                                      K if case == 1 else case2_stiffness(true_arm))),
        trajectory=add("trajectory", NLinkTrajectory(trajectories)),
        disturbance=add("disturbance", NLinkDisturbance(disturbances)),
        estimator=add("estimator", NLinkEstimator(reg, g, theta_hat0)),
        reference=add("reference", NLinkReference(reg, g, box, K)),
        controller=add("controller", NLinkSlidingController(g, box, K)),
        monitor=add("monitor", NLinkLyapunovMonitor(reg, g)))
    wires = [("trajectory", "q1d", "estimator", "q1d"), ("plant", "measurement", "estimator", "measurement"),
             ("plant", "measurement", "reference", "measurement"), ("trajectory", "q1d", "reference", "q1d"),
             ("estimator", "theta_hat", "reference", "theta_hat"),
             ("plant", "measurement", "controller", "measurement"), ("reference", "zd", "controller", "zd"),
             ("disturbance", "d_bound", "controller", "d_bound"), ("controller", "u", "plant", "u"),
             ("disturbance", "d", "plant", "d"), ("plant", "measurement", "monitor", "measurement"),
             ("estimator", "tracking_error", "monitor", "tracking_error"),
             ("estimator", "theta_hat", "monitor", "theta_hat"), ("controller", "sliding", "monitor", "sliding"),
             ("plant", "true_parameters", "monitor", "true_parameters")]
    for src, out, dst, inp in wires:
        b.Connect(h[src].GetOutputPort(out), h[dst].GetInputPort(inp))
    logs = {}
    if log_period is not None:
        for name, (sys, port) in LOGGED.items():
            logs[name] = LogVectorOutput(h[sys].GetOutputPort(port), b, log_period)
    diagram = b.Build()
    diagram.set_name(f"kwan_yeung_nlink_case{case}")
    return NLinkDiagram(diagram=diagram, logs=logs, **h)


@dataclass
class NLinkResult:
    """Logged signals of a run: ``t`` and per-port arrays (time, entries), sliced by name."""

    t: np.ndarray
    data: dict
    n: int
    wall_time: float
    steps: int

    def block(self, port: str, index: int) -> np.ndarray:
        """Signal ``index`` (block of n joints) of a logged port, shape (time, n)."""
        return self.data[port][:, index * self.n:(index + 1) * self.n]

    @property
    def q1(self):
        return self.block("measurement", 0)

    @property
    def sigma(self):
        return self.block("sliding", 0)

    @property
    def V(self):
        return self.data["lyapunov"][:, 0]


def simulate_nlink(system: NLinkDiagram, t_final: float, context=None, accuracy: float = 1e-6,
                   max_step: float = 0.01, integrator: str = "runge_kutta3") -> NLinkResult:
    """Integrate ``system`` (built with a ``log_period``) to ``t_final`` [s]."""
    if not system.logs:
        raise ConfigError("build the diagram with a log_period to simulate_nlink it")
    context = system.create_context() if context is None else context
    sim = Simulator(system.diagram, context)
    ApplySimulatorConfig(SimulatorConfig(integration_scheme=integrator, max_step_size=max_step,
                                         accuracy=accuracy, publish_every_time_step=False), sim)
    start = time.perf_counter()
    sim.Initialize()
    sim.AdvanceTo(t_final)
    wall = time.perf_counter() - start
    data = {}
    for name, log in system.logs.items():
        lg = log.FindLog(context)
        data[name] = lg.data().T.copy()
        t = lg.sample_times().copy()
    return NLinkResult(t=t, data=data, n=system.n, wall_time=wall, steps=sim.get_num_steps_taken())
