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
import numpy as np
from pydrake.systems.framework import EventStatus

from .config import (SIGN_FIXED_STEP, ConfigError, DivergenceBounds, KwanYeungConfig,
                     SimulationOptions, chatter_step_of, fixed_step_of)
from .diagram import KwanYeungDiagram, build_kwan_yeung_diagram
from .results import Result, collect_result

__all__ = ["simulate_kwan_yeung", "advance", "RunOutcome", "make_simulator", "DivergenceGuard",
           "Progress", "SIGN_FIXED_STEP", "fixed_step_of"]

@dataclass
class DivergenceGuard:
    """Ends a run when a state or the torque leaves its bound or is not finite.

    ``system`` is any diagram handle with ``plant`` (its state is checked),
    ``estimator`` (its state, the estimates, is checked; may be None) and
    ``controller`` (its ``u`` output port is checked): a
    :class:`KwanYeungDiagram` or a :class:`~flexjoint_drake.spong.SpongDiagram`.
    Call :meth:`__call__` as the Simulator's monitor (after every step). After
    the run, ``tripped`` tells whether it fired, ``time`` when and ``reason``
    which signal crossed which bound.

    States are checked after every step. The torque is checked every
    ``torque_period`` seconds of simulated time (default: every step): reading
    u costs a fresh evaluation of the controller chain, except at logging
    times, where the loggers have just computed it, so ``torque_period`` =
    the log period makes the check nearly free. A non-finite u shows up in
    the very next step's state in any case.

    Ensembles (plant.batch_size = N > 1): each sample is checked on its own;
    ``samples`` maps a diverged sample's index to (time, reason), and samples
    listed in ``ignore`` (already frozen) are skipped. Arms of n > 1 joints
    (``plant.n``) name the joint: ``|q1[2]| = ...`` (joints from 0).
    """

    system: object
    bounds: DivergenceBounds
    torque_period: float = 0.0
    tripped: bool = False
    time: float | None = None
    reason: str | None = None

    def __post_init__(self):
        self._plant = self.system.plant
        self._estimator = getattr(self.system, "estimator", None)
        self._u_port = self.system.controller.GetOutputPort("u")
        self._controller = self.system.controller
        self._N = getattr(self._plant, "batch_size", 1)
        self._n = getattr(self._plant, "n", 1)
        self._next_torque = -math.inf
        self.samples: dict[int, tuple[float, str]] = {}
        self.ignore: set[int] = set()

    def check_samples(self, context, u=None) -> dict[int, str]:
        """{sample index: reason} for every sample not finite or out of bounds at ``context``;
        ``u``: the controller's u port value at ``context`` when the caller has it already
        (the numpy stepper's fused evaluation), read when a torque check is due."""
        N, n, b = self._N, self._n, self.bounds
        x = self._plant.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
        rows = [("q1", b.angle), ("q1_dot", b.velocity), ("q2", b.angle), ("q2_dot", b.velocity)]
        values = list(x.reshape(4, N * n))
        if self._estimator is not None:
            th = self._estimator.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
            values += list(th.reshape(-1, N))
            rows += [(f"theta_hat_{j + 1}", b.theta_hat) for j in range(len(th) // N)]
        t = context.get_time()
        if t >= self._next_torque:
            self._next_torque = t + self.torque_period
            rows.append(("u", b.torque))
            values.append(self._u_port.Eval(self._controller.GetMyContextFromRoot(context))
                          if u is None else u)
        found: dict[int, str] = {}
        for (name, bound), v in zip(rows, values):
            unit = " N m" if name == "u" else ""
            per_joint = n > 1 and len(v) == N * n      # theta_hat rows are one entry a sample
            bad = ~np.isfinite(v) | (np.abs(v) > bound)
            for i in np.flatnonzero(bad):
                sample = int(i) // n if per_joint else int(i)
                if sample in found or sample in self.ignore:
                    continue
                label = f"{name}[{int(i) % n}]" if per_joint else name
                found[sample] = (f"{label} is not finite ({v[i]})" if not math.isfinite(v[i]) else
                                 f"|{label}| = {abs(v[i]):.3g}{unit} exceeds the bound "
                                 f"{bound:.3g}{unit}")
        return found

    def torque_checked(self, t: float) -> None:
        """Record a torque check at time ``t`` made by the caller (which found every state
        and torque within its bound, so :meth:`check_samples` would find nothing): the next
        torque check falls where it would had :meth:`check_samples` made this one."""
        if t >= self._next_torque:
            self._next_torque = t + self.torque_period

    def check(self, context) -> str | None:
        """The reason the state at ``context`` counts as diverged (first sample), or None."""
        self._next_torque = -math.inf  # always include the torque here
        found = self.check_samples(context)
        return found[min(found)] if found else None

    def __call__(self, context):
        found = self.check_samples(context)
        if not found:
            return EventStatus.Succeeded()
        t = context.get_time()
        for i, reason in found.items():
            self.samples.setdefault(i, (t, reason))
        i0 = min(found)
        self.tripped, self.time, self.reason = True, t, found[i0]
        return EventStatus.ReachedTermination(self._controller, found[i0])


def make_simulator(system: KwanYeungDiagram, context, options: SimulationOptions,
                   switching: str = "sat") -> Simulator:
    """A Simulator for ``system`` set up from ``options`` (integrator, step, accuracy)."""
    simulator = Simulator(system.diagram, context)
    fixed = fixed_step_of(options, switching)
    cfg = SimulatorConfig(
        integration_scheme=options.integrator,
        max_step_size=fixed if fixed is not None else options.max_step,
        accuracy=options.accuracy,
        use_error_control=fixed is None,
        publish_every_time_step=False,
        start_time=context.get_time())  # (SimulatorConfig would otherwise reset the time to 0)
    ApplySimulatorConfig(cfg, simulator)
    # Witness isolation (the reaching time) reads the accuracy from the context.
    context.SetAccuracy(options.accuracy)
    return simulator


@dataclass
class RunOutcome:
    """How a guarded run ended (see :func:`advance`)."""

    diverged: bool
    divergence_time: float | None
    divergence_reason: str | None
    wall_time: float
    steps: int


def failure_reason(exc: BaseException) -> str:
    """The divergence reason of a run the integrator's ``AdvanceTo`` ended with ``exc``: its
    first line, labelled by the exception's ``failure_label`` (e.g. a certificate of the
    laws that fails at a state reached, :class:`~flexjoint_drake.nlink.certified.CertificateError`)
    or "integrator failure" (step size, non-finite derivative)."""
    return f"{getattr(exc, 'failure_label', 'integrator failure')}: {str(exc).splitlines()[0]}"


def advance(system, context, options: SimulationOptions, switching: str = "sat",
            report=None) -> RunOutcome:
    """Advance ``system`` from ``context`` to ``options.t_final`` under a :class:`DivergenceGuard`.

    ``system`` is any diagram handle the guard accepts (one link, n links, Spong). The run
    ends early, cleanly, when the guard fires or the integrator fails; ``context`` (and
    the logs in it) then holds everything up to that moment. ``report(t, steps)``, if
    given, is called after every step the guard accepts (e.g. a progress line).
    """
    simulator = make_simulator(system, context, options, switching)
    guard = DivergenceGuard(system, options.divergence, torque_period=options.log_period)
    if report is None:
        simulator.set_monitor(guard)
    else:
        def monitor(ctx):
            status = guard(ctx)
            if not guard.tripped:
                report(ctx.get_time(), simulator.get_num_steps_taken())
            return status
        simulator.set_monitor(monitor)
    start = time.perf_counter()
    failure = None
    try:
        simulator.Initialize()
        simulator.AdvanceTo(options.t_final)
    except RuntimeError as exc:  # integrator gave up (step size, non-finite derivative)
        failure = failure_reason(exc)
    wall = time.perf_counter() - start
    diverged = guard.tripped or failure is not None
    if failure is not None and not guard.tripped:
        # Which signal went wrong? Check the last state the integrator reached (which may
        # not evaluate either: a CertificateError of the laws there, the failure itself).
        try:
            reason = guard.check(context)
        except RuntimeError:
            reason = None
        guard.time, guard.reason = context.get_time(), failure + (f" ({reason})" if reason else "")
    return RunOutcome(diverged=diverged, divergence_time=guard.time if diverged else None,
                      divergence_reason=guard.reason if diverged else None, wall_time=wall,
                      steps=simulator.get_num_steps_taken())


class Progress:
    """A progress line every ``period`` s of wall time; pass it as :func:`advance`'s ``report``.

    ``write`` (e.g. ``print``) receives ``"[label] t = ... / t_final s, steps, wall"``.
    """

    def __init__(self, write, period: float, t_final: float, label: str = "run"):
        self.write, self.period, self.t_final, self.label = write, float(period), t_final, label
        self.start = time.perf_counter()
        self.next = self.start + self.period

    def __call__(self, t, steps):
        now = time.perf_counter()
        if now >= self.next:
            self.next = now + self.period
            self.write(f"[{self.label}] t = {t:.4g} / {self.t_final:g} s, "
                       f"{steps:,} steps, {now - self.start:.0f} s wall")


def simulate_kwan_yeung(config: KwanYeungConfig = KwanYeungConfig(), *, name: str | None = None,
                        system: KwanYeungDiagram | None = None, progress=None,
                        progress_period: float = 5.0) -> Result:
    """Simulate one one-link Kwan-Yeung run described by ``config``.

    The lower-level route of :func:`flexjoint_drake.simulate` (which takes every
    closed-loop config, :mod:`flexjoint_drake.closed_loop`).

    Parameters
    ----------
    config : KwanYeungConfig
        The run; any other type raises :class:`~flexjoint_drake.config.ConfigError`.
    name : str, optional
        The run's name (default ``"kwan_yeung"``).
    system : KwanYeungDiagram, optional
        A diagram built from ``config`` with ``log_period = config.simulation.log_period``,
        reused (default: built here).
    progress : callable, optional
        Called with a progress line every ``progress_period`` seconds of wall time.

    Returns
    -------
    Result
        The logged arrays, the reaching time (from the controller's witness
        function) and the divergence report.
    """
    if not isinstance(config, KwanYeungConfig):
        raise ConfigError(f"simulate_kwan_yeung takes a KwanYeungConfig, got "
                          f"{type(config).__name__} (flexjoint_drake.simulate takes every "
                          f"closed-loop config)")
    name = name or "kwan_yeung"
    opts = config.simulation
    if system is None:
        system = build_kwan_yeung_diagram(
            config, log_period=opts.log_period,
            chatter_step=chatter_step_of(opts, config.gains.switching))
    context = system.create_context()
    report = None if progress is None else Progress(progress, progress_period, opts.t_final, name)
    outcome = advance(system, context, opts, config.gains.switching, report=report)
    return collect_result(name=name, system=system, context=context, config=config,
                          outcome=outcome)
