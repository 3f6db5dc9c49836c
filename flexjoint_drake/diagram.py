"""Wiring the Kwan-Yeung closed loop in a DiagramBuilder.

Data flow (each value computed once, passed along ports):

    DesiredTrajectory --q1d--> AdaptiveEstimator --tracking_error, theta_hat--> ReferenceGenerator
    FlexibleJointPlant --measurement--> (estimator, reference generator, sliding controller)
    ReferenceGenerator --zd--> SlidingController --u--> FlexibleJointPlant <--d-- DisturbanceSource
    DisturbanceSource --d_bound--> SlidingController
    LyapunovMonitor <-- tracking_error, theta_hat, sliding, true_parameters   (side branch)
"""

from __future__ import annotations

from dataclasses import dataclass

from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from .config import InitialState, KwanYeungConfig
from .disturbance import DisturbanceSource
from .estimator import AdaptiveEstimator
from .lyapunov import LyapunovMonitor
from .plant import FlexibleJointPlant
from .reference import ReferenceGenerator
from .sliding import SlidingController
from .trajectories import DesiredTrajectory

__all__ = ["KwanYeungDiagram", "build_kwan_yeung_diagram", "add_kwan_yeung", "LOGGED_PORTS"]


@dataclass
class KwanYeungDiagram:
    """The built diagram and handles to its systems."""

    diagram: object
    plant: object
    trajectory: object
    disturbance: object
    estimator: object
    reference: object
    controller: object
    monitor: object
    config: KwanYeungConfig
    logs: dict

    def create_context(self):
        """A context with the configuration's initial state set."""
        context = self.diagram.CreateDefaultContext()
        self.set_initial_state(context, self.config.initial)
        return context

    def set_initial_state(self, context, initial: InitialState) -> None:
        """Set plant state and estimates; with ``on_surface``, put sigma(0) on 0."""
        plant_ctx = self.plant.GetMyMutableContextFromRoot(context)
        plant_ctx.SetContinuousState([initial.q1, initial.q1dot, initial.q2, initial.q2dot])
        theta0 = initial.theta_hat if initial.theta_hat is not None else self.config.box.nominal.theta
        self.estimator.GetMyMutableContextFromRoot(context).SetContinuousState(list(theta0))
        if initial.on_surface:
            # zd does not depend on q2 or q2'; zd' depends on q2 only (through q1''),
            # so q2 = q1 + zd, then q2' = q1' + zd' make eta = eta' = 0, hence sigma = 0.
            zd = self.reference.get_output_port(0).Eval(
                self.reference.GetMyContextFromRoot(context))
            plant_ctx.SetContinuousState([initial.q1, initial.q1dot, initial.q1 + zd[0], 0.0])
            zd = self.reference.get_output_port(0).Eval(
                self.reference.GetMyContextFromRoot(context))
            plant_ctx.SetContinuousState(
                [initial.q1, initial.q1dot, initial.q1 + zd[0], initial.q1dot + zd[1]])

    def state_names(self) -> list[str]:
        """Names of the diagram's continuous state entries, in order."""
        names = []
        for system in self.diagram.GetSystems():
            n = system.num_continuous_states()
            if n == 0:
                continue
            if system is self.plant:
                names += ["q1", "q1_dot", "q2", "q2_dot"]
            elif system is self.estimator:
                names += ["theta_hat_1", "theta_hat_2"]
            else:
                names += [f"{system.get_name()}[{i}]" for i in range(n)]
        return names

    def state_index(self, name: str) -> int:
        return self.state_names().index(name)


LOGGED_PORTS = {
    "measurement": ("plant", "measurement"),
    "q1d": ("trajectory", "q1d"),
    "d": ("disturbance", "d"),
    "tracking_error": ("estimator", "tracking_error"),
    "theta_hat": ("estimator", "theta_hat"),
    "zd": ("reference", "zd"),
    "sliding": ("controller", "sliding"),
    "lyapunov": ("monitor", "lyapunov"),
}


def add_kwan_yeung(builder: DiagramBuilder, config: KwanYeungConfig) -> dict:
    """Add the closed loop's systems to ``builder``, connect them, return them by name."""
    g, box = config.gains, config.box
    plant = builder.AddNamedSystem("plant", FlexibleJointPlant(config.plant))
    trajectory = builder.AddNamedSystem("trajectory", DesiredTrajectory(config.trajectory))
    disturbance = builder.AddNamedSystem("disturbance", DisturbanceSource(config.disturbance))
    estimator = builder.AddNamedSystem("estimator", AdaptiveEstimator(g, config.theta_hat0))
    reference = builder.AddNamedSystem("reference", ReferenceGenerator(g, box))
    controller = builder.AddNamedSystem("controller", SlidingController(g, box))
    monitor = builder.AddNamedSystem("monitor", LyapunovMonitor(g))
    wires = [
        (trajectory, "q1d", estimator, "q1d"),
        (plant, "measurement", estimator, "measurement"),
        (plant, "measurement", reference, "measurement"),
        (trajectory, "q1d", reference, "q1d"),
        (estimator, "tracking_error", reference, "tracking_error"),
        (estimator, "theta_hat", reference, "theta_hat"),
        (plant, "measurement", controller, "measurement"),
        (reference, "zd", controller, "zd"),
        (disturbance, "d_bound", controller, "d_bound"),
        (controller, "u", plant, "u"),
        (disturbance, "d", plant, "d"),
        (estimator, "tracking_error", monitor, "tracking_error"),
        (estimator, "theta_hat", monitor, "theta_hat"),
        (controller, "sliding", monitor, "sliding"),
        (plant, "true_parameters", monitor, "true_parameters"),
    ]
    for src, out, dst, inp in wires:
        builder.Connect(src.GetOutputPort(out), dst.GetInputPort(inp))
    return dict(plant=plant, trajectory=trajectory, disturbance=disturbance,
                estimator=estimator, reference=reference, controller=controller,
                monitor=monitor)


def build_kwan_yeung_diagram(config: KwanYeungConfig = KwanYeungConfig(),
                             log_period: float | None = None) -> KwanYeungDiagram:
    """Build the paper example's closed loop from ``config``.

    With ``log_period`` [s], every port of :data:`LOGGED_PORTS` is logged at
    that period (``KwanYeungDiagram.logs``). Note that a logging period makes
    the integrator stop at every publish time.
    """
    builder = DiagramBuilder()
    handles = add_kwan_yeung(builder, config)
    logs = {}
    if log_period is not None:
        for name, (system, port) in LOGGED_PORTS.items():
            logs[name] = LogVectorOutput(handles[system].GetOutputPort(port), builder, log_period)
            logs[name].set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("kwan_yeung")
    return KwanYeungDiagram(diagram=diagram, config=config, logs=logs, **handles)
