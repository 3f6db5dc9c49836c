"""Running the closed loop with Drake's Simulator: integrator set-up, divergence guard.

A run never ends in an integrator traceback: a divergence guard (the
Simulator's monitor, called after every step) stops the run cleanly when a
signal turns non-finite or leaves its bound, and an integrator failure is
caught and reported the same way. Everything logged up to that moment is kept.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pydrake.systems.analysis import ApplySimulatorConfig, Simulator, SimulatorConfig
from pydrake.systems.framework import EventStatus

from .config import DivergenceBounds, KwanYeungConfig, SimulationOptions
from .diagram import KwanYeungDiagram, build_kwan_yeung_diagram
from .results import SimulationResult, collect_result

__all__ = ["simulate", "make_simulator", "DivergenceGuard", "SIGN_FIXED_STEP"]

#: Fixed step [s] used for the ideal ``sign`` switching when none is given.
#: The discontinuity of sgn(sigma) is not located by events (on the surface it
#: would switch at every step, Zeno-like); with a fixed step the state chatters
#: in a band |sigma| = O(k_s h) about sigma = 0, a discretisation of the
#: Filippov sliding motion that converges to it as h -> 0.
SIGN_FIXED_STEP = 2e-4


@dataclass
class DivergenceGuard:
    """Ends a run when a state or the torque leaves its bound or is not finite.

    Call :meth:`__call__` as the Simulator's monitor. After the run,
    ``tripped`` tells whether it fired, ``time`` when and ``reason`` which
    signal crossed which bound.
    """

    system: KwanYeungDiagram
    bounds: DivergenceBounds
    tripped: bool = False
    time: float | None = None
    reason: str | None = None

    def __post_init__(self):
        self._plant = self.system.plant
        self._estimator = self.system.estimator
        self._u_port = self.system.controller.GetOutputPort("u")
        self._controller = self.system.controller

    def check(self, context) -> str | None:
        """The reason the state at ``context`` counts as diverged, or None."""
        x = self._plant.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
        th = self._estimator.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
        b = self.bounds
        for name, value, bound in (("q1", x[0], b.angle), ("q1_dot", x[1], b.velocity),
                                   ("q2", x[2], b.angle), ("q2_dot", x[3], b.velocity),
                                   ("theta_hat_1", th[0], b.theta_hat),
                                   ("theta_hat_2", th[1], b.theta_hat)):
            if not math.isfinite(value):
                return f"{name} is not finite ({value})"
            if abs(value) > bound:
                return f"|{name}| = {abs(value):.3g} exceeds the bound {bound:.3g}"
        u = self._u_port.Eval(self._controller.GetMyContextFromRoot(context))[0]
        if not math.isfinite(u):
            return f"u is not finite ({u})"
        if abs(u) > b.torque:
            return f"|u| = {abs(u):.3g} N m exceeds the bound {b.torque:.3g} N m"
        return None

    def __call__(self, context):
        reason = self.check(context)
        if reason is None:
            return EventStatus.Succeeded()
        self.tripped, self.time, self.reason = True, context.get_time(), reason
        return EventStatus.ReachedTermination(self._controller, reason)


def make_simulator(system: KwanYeungDiagram, context, options: SimulationOptions,
                   switching: str = "sat") -> Simulator:
    """A Simulator for ``system`` set up from ``options`` (integrator, step, accuracy)."""
    simulator = Simulator(system.diagram, context)
    fixed = options.fixed_step
    if fixed is None and switching == "sign":
        fixed = SIGN_FIXED_STEP
    cfg = SimulatorConfig(
        integration_scheme=options.integrator,
        max_step_size=fixed if fixed is not None else options.max_step,
        accuracy=options.accuracy,
        use_error_control=fixed is None,
        publish_every_time_step=False)
    ApplySimulatorConfig(cfg, simulator)
    # Witness isolation (the reaching time) reads the accuracy from the context.
    context.SetAccuracy(options.accuracy)
    return simulator


def simulate(config: KwanYeungConfig = KwanYeungConfig(), *, name: str = "kwan_yeung",
             system: KwanYeungDiagram | None = None) -> SimulationResult:
    """Simulate one closed-loop run described by ``config``.

    Returns a :class:`SimulationResult` with the logged arrays, the reaching
    time (from the controller's witness function), and the divergence report.
    """
    opts = config.simulation
    if system is None:
        system = build_kwan_yeung_diagram(config, log_period=opts.log_period)
    context = system.create_context()
    simulator = make_simulator(system, context, opts, config.gains.switching)
    guard = DivergenceGuard(system, opts.divergence)
    simulator.set_monitor(guard)
    start = time.perf_counter()
    failure = None
    try:
        simulator.Initialize()
        simulator.AdvanceTo(opts.t_final)
    except RuntimeError as exc:  # integrator gave up (step size, non-finite derivative)
        failure = f"integrator failure: {str(exc).splitlines()[0]}"
    wall = time.perf_counter() - start
    diverged = guard.tripped or failure is not None
    if failure is not None and not guard.tripped:
        # Which signal went wrong? Check the last state the integrator reached.
        reason = guard.check(context)
        guard.time, guard.reason = context.get_time(), failure + (f" ({reason})" if reason else "")
    return collect_result(
        name=name, system=system, context=context, config=config, wall_time=wall,
        steps=simulator.get_num_steps_taken(), diverged=diverged,
        divergence_time=guard.time if diverged else None,
        divergence_reason=guard.reason if diverged else None)

