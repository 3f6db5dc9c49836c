"""Wiring the Kwan-Yeung closed loop in a DiagramBuilder.

Data flow (each value computed once, passed along ports):

    DesiredTrajectory --q1d--> (AdaptiveEstimator, ReferenceGenerator)
    AdaptiveEstimator --theta_hat, adaptation (0 in the Remark 2 dead zone)--> ReferenceGenerator
    FlexibleJointPlant --measurement--> (estimator, reference generator, sliding controller, monitor)
    ReferenceGenerator --zd--> SlidingController --u--> FlexibleJointPlant <--d-- DisturbanceSource
    DisturbanceSource --d_bound--> SlidingController
    LyapunovMonitor <-- measurement, tracking_error, theta_hat, sliding, true_parameters   (side branch)
"""

from __future__ import annotations

from dataclasses import dataclass

from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

import numpy as np

from .backend import Backend, resolve
from .config import InitialState, KwanYeungConfig
from .disturbance import DisturbanceSource
from .estimator import AdaptiveEstimator
from .lyapunov import LyapunovMonitor
from .plant import FlexibleJointPlant
from .reference import ReferenceGenerator
from .sliding import SlidingController
from .trajectories import DesiredTrajectory

__all__ = ["ClosedLoopHandles", "KwanYeungDiagram", "build_kwan_yeung_diagram", "add_kwan_yeung", "LOGGED_PORTS",
           "add_step_log",
           "WIRES", "connect_closed_loop"]


class ClosedLoopHandles:
    """What every built closed loop offers (Kwan-Yeung's and Spong's).

    Subclasses are dataclasses with at least ``diagram``, ``plant``,
    ``estimator`` and ``config`` (whose ``theta_hat0`` gives the initial estimates).
    """

    def create_context(self):
        """A context with the configuration's initial state set."""
        context = self.diagram.CreateDefaultContext()
        self.set_initial_state(context, self.config.initial)
        return context

    @property
    def batch_size(self) -> int:
        """Number of samples simulated together (1 for a single run)."""
        return self.plant.batch_size

    def set_initial_state(self, context, initial: InitialState, samples=None) -> None:
        """Plant state and estimates from ``initial`` (estimates default: ``config.theta_hat0``).

        ``samples`` (indices) restricts the change to those samples of an ensemble.
        """
        N = self.batch_size
        idx = np.arange(N) if samples is None else np.asarray(samples, int)
        plant_ctx = self.plant.GetMyMutableContextFromRoot(context)
        x = plant_ctx.get_continuous_state_vector().CopyToVector().reshape(4, N)
        x[:, idx] = np.array([[initial.q1], [initial.q1dot], [initial.q2], [initial.q2dot]])
        est_ctx = self.estimator.GetMyMutableContextFromRoot(context)
        th = est_ctx.get_continuous_state_vector().CopyToVector().reshape(2, N)
        theta0 = initial.theta_hat if initial.theta_hat is not None else self.config.theta_hat0
        th[:, idx] = np.asarray(theta0, float).reshape(2, 1)
        est_ctx.SetContinuousState(th.ravel())
        plant_ctx.SetContinuousState(x.ravel())

    def state_names(self) -> list[str]:
        """Names of the diagram's continuous state entries, in order."""
        N = self.batch_size
        suffix = (lambda name: [name]) if N == 1 else (lambda name: [f"{name}[{i}]" for i in range(N)])
        names = []
        for system in self.diagram.GetSystems():
            if system is self.plant:
                names += [x for s in ("q1", "q1_dot", "q2", "q2_dot") for x in suffix(s)]
            elif system is self.estimator:
                names += [x for s in ("theta_hat_1", "theta_hat_2") for x in suffix(s)]
            else:
                names += [f"{system.get_name()}[{i}]" for i in range(system.num_continuous_states())]
        return names

    def state_index(self, name: str) -> int:
        return self.state_names().index(name)


@dataclass
class KwanYeungDiagram(ClosedLoopHandles):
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
    #: The sliding port logged at every step of a sgn run (``chatter_step``), or None.
    step_log: object = None

    def set_initial_state(self, context, initial: InitialState, samples=None) -> None:
        """Set plant state and estimates; with ``on_surface``, put sigma(0) on 0.

        ``samples`` (indices) restricts the change to those samples of an ensemble.
        """
        super().set_initial_state(context, initial, samples)
        if initial.on_surface:
            # zd does not depend on q2 or q2'; zd' depends on q2 only (through q1''),
            # so q2 = q1 + zd, then q2' = q1' + zd' make eta = eta' = 0, hence sigma = 0.
            N = self.batch_size
            idx = np.arange(N) if samples is None else np.asarray(samples, int)
            plant_ctx = self.plant.GetMyMutableContextFromRoot(context)
            x = plant_ctx.get_continuous_state_vector().CopyToVector().reshape(4, N)
            zd_port, ref_ctx = self.reference.get_output_port(0), self.reference.GetMyContextFromRoot(context)
            x[2, idx] = initial.q1 + zd_port.Eval(ref_ctx).reshape(4, N)[0, idx]
            plant_ctx.SetContinuousState(x.ravel())
            x[3, idx] = initial.q1dot + zd_port.Eval(ref_ctx).reshape(4, N)[1, idx]
            plant_ctx.SetContinuousState(x.ravel())


#: The closed loop's wires (source role, output port, destination role, input port): the
#: same for the one-link example and every n-link arm (flexjoint_drake.nlink.diagram).
#: Wires in :data:`OPTIONAL_WIRES` are made where both ports exist: the adaptation wire
#: (the Remark 2 dead-zone flag; Case 3's estimator has no such port).
WIRES = (
    ("trajectory", "q1d", "estimator", "q1d"),
    ("plant", "measurement", "estimator", "measurement"),
    ("plant", "measurement", "reference", "measurement"),
    ("trajectory", "q1d", "reference", "q1d"),
    ("estimator", "theta_hat", "reference", "theta_hat"),
    ("estimator", "adaptation", "reference", "adaptation"),
    ("plant", "measurement", "controller", "measurement"),
    ("reference", "zd", "controller", "zd"),
    ("disturbance", "d_bound", "controller", "d_bound"),
    ("controller", "u", "plant", "u"),
    ("disturbance", "d", "plant", "d"),
    ("plant", "measurement", "monitor", "measurement"),
    ("estimator", "tracking_error", "monitor", "tracking_error"),
    ("estimator", "theta_hat", "monitor", "theta_hat"),
    ("controller", "sliding", "monitor", "sliding"),
    ("plant", "true_parameters", "monitor", "true_parameters"),
)


OPTIONAL_WIRES = frozenset({("estimator", "adaptation", "reference", "adaptation")})


def connect_closed_loop(builder: DiagramBuilder, systems: dict) -> None:
    """Make the :data:`WIRES` between ``systems`` (role -> system, already in ``builder``)."""
    for wire in WIRES:
        src, out, dst, inp = wire
        if wire in OPTIONAL_WIRES and not (systems[src].HasOutputPort(out)
                                           and systems[dst].HasInputPort(inp)):
            continue
        builder.Connect(systems[src].GetOutputPort(out), systems[dst].GetInputPort(inp))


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


def add_kwan_yeung(builder: DiagramBuilder, config: KwanYeungConfig, plants=None,
                   detect_reaching: bool = True, backend: Backend | None = None) -> dict:
    """Add the closed loop's systems to ``builder``, connect them, return them by name.

    ``plants``: a list of N true-plant parameter sets simulates an ensemble of N
    samples in this one diagram (every port carries N entries per signal);
    default: the single ``config.plant``. ``backend``: the route of the calcs
    (:class:`~flexjoint_drake.backend.Backend`; None: :meth:`Backend.default`), handed
    to every system.
    """
    g, box = config.gains, config.box
    b = resolve(backend)
    plants = [config.plant] if plants is None else list(plants)
    N = len(plants)
    plant = builder.AddNamedSystem("plant", FlexibleJointPlant(plants if N > 1 else plants[0],
                                                               backend=b))
    trajectory = builder.AddNamedSystem("trajectory", DesiredTrajectory(config.trajectory))
    disturbance = builder.AddNamedSystem("disturbance", DisturbanceSource(config.disturbance, N))
    estimator = builder.AddNamedSystem("estimator", AdaptiveEstimator(g, config.theta_hat0, N,
                                                                      backend=b))
    reference = builder.AddNamedSystem("reference", ReferenceGenerator(g, box, N, backend=b))
    controller = builder.AddNamedSystem("controller", SlidingController(g, box, N, detect_reaching,
                                                                        backend=b))
    monitor = builder.AddNamedSystem("monitor", LyapunovMonitor(g, N, backend=b))
    systems = dict(plant=plant, trajectory=trajectory, disturbance=disturbance,
                   estimator=estimator, reference=reference, controller=controller,
                   monitor=monitor)
    connect_closed_loop(builder, systems)
    return systems


def build_kwan_yeung_diagram(config: KwanYeungConfig = KwanYeungConfig(),
                             log_period: float | None = None, plants=None,
                             logged=None, detect_reaching: bool = True,
                             backend: Backend | None = None,
                             chatter_step: float | None = None) -> KwanYeungDiagram:
    """Build the paper example's closed loop from ``config``.

    With ``log_period`` [s], the ports of :data:`LOGGED_PORTS` (or the names in
    ``logged``) are logged at that period (``KwanYeungDiagram.logs``). Note
    that a logging period makes the integrator stop at every publish time.
    ``plants``, ``backend``: see :func:`add_kwan_yeung` (ensembles, the calcs' route).
    With ``chatter_step`` [s] (:func:`~flexjoint_drake.config.chatter_step_of`: a sgn run
    logged more coarsely than it steps), the sliding port is also logged at that period
    (``step_log``; :func:`add_step_log`).
    """
    builder = DiagramBuilder()
    handles = add_kwan_yeung(builder, config, plants, detect_reaching, backend)
    logs = {}
    if log_period is not None:
        for name, (system, port) in LOGGED_PORTS.items():
            if logged is not None and name not in logged:
                continue
            logs[name] = LogVectorOutput(handles[system].GetOutputPort(port), builder, log_period)
            logs[name].set_name(f"log_{name}")
    step_log = add_step_log(builder, handles["controller"], chatter_step)
    diagram = builder.Build()
    diagram.set_name("kwan_yeung")
    return KwanYeungDiagram(diagram=diagram, config=config, logs=logs, step_log=step_log,
                            **handles)


def add_step_log(builder: DiagramBuilder, controller, chatter_step: float | None):
    """A log sink of ``controller``'s sliding port (sigma, u, ...) every ``chatter_step``
    [s], the step of a sgn-switching run, for the min/max band of its chattering per log
    interval (:func:`~flexjoint_drake.results.chatter_band`); None without a step."""
    if chatter_step is None:
        return None
    sink = LogVectorOutput(controller.GetOutputPort("sliding"), builder, chatter_step)
    sink.set_name("log_sliding_every_step")
    return sink
