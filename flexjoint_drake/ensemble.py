"""Ensembles: N parameter samples simulated together in one diagram.

The same LeafSystems as a single run, built with a list of N plants: every
port carries N entries per signal and every calc runs numpy over the batch,
so the per-step Python overhead is paid once per batch, not once per sample.

Integration is fixed-step (default RK3, h = :data:`ENSEMBLE_FIXED_STEP`): with
error control one stiff sample would set the step of the whole batch, and
every sample's trajectory would depend on which others share its batch. With
a fixed step and no witness functions (their isolation would add step
boundaries for all samples) each sample's arithmetic is the same whatever the
batch, so a sample re-run alone gives the identical trajectory.

A sample that diverges is frozen (its dynamics masked off) and recorded with
its time and reason; the others go on.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .config import KwanYeungConfig, PlantParameters
from .diagram import build_kwan_yeung_diagram
from .simulation import DivergenceGuard, make_simulator
from .testing import largest_rise

__all__ = ["ENSEMBLE_FIXED_STEP", "METRIC_NAMES", "EnsembleResult", "simulate_ensemble",
           "build_ensemble_system", "run_ensemble", "logged_signal",
           "reaching_time_from_log"]

#: Default fixed step [s] of ensemble runs (RK3). The fastest pole of the loop,
#: inside the boundary layer, is near -(J0/J) k_s/delta (a few hundred 1/s for
#: the paper's box); h = 2e-3 keeps h |pole| within RK3's stability interval,
#: and matched per-sample metrics of tight error-controlled runs (tests).
ENSEMBLE_FIXED_STEP = 2e-3

#: Per-sample metrics of :func:`simulate_ensemble`.
METRIC_NAMES = ("max_abs_e1", "max_abs_e1_last_second", "rms_e1", "max_abs_u", "tv_u",
                "reaching_time", "V_rise_after_reaching")


def reaching_time_from_log(t, sigma, delta) -> float:
    """First time |sigma| <= delta, linearly interpolated between logged samples (NaN if never)."""
    a = np.abs(sigma)
    inside = np.flatnonzero(a <= delta)
    if len(inside) == 0:
        return math.nan
    k = int(inside[0])
    if k == 0:
        return float(t[0])
    frac = (a[k - 1] - delta) / (a[k - 1] - a[k])
    return float(t[k - 1] + frac * (t[k] - t[k - 1]))


@dataclass
class EnsembleResult:
    """Per-sample outcome of an ensemble run (arrays over the N samples)."""

    plants: list
    metrics: dict            # name -> (N,) array, see METRIC_NAMES
    diverged: np.ndarray     # (N,) bool
    divergence_time: np.ndarray  # (N,) float, NaN where not diverged
    divergence_reason: list  # (N,) str or None
    t: np.ndarray            # log times
    e1: np.ndarray           # (N, len(t)) tracking error; NaN after a divergence
    steps: int
    wall_time: float
    extra: dict = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return len(self.plants)


def build_ensemble_system(config: KwanYeungConfig, plants):
    """The diagram :func:`simulate_ensemble` builds for ``len(plants)`` samples.

    Pass it back as ``system=`` to simulate other plants (same count, same
    ``config``) without building again: Python LeafSystems in a Diagram are
    never freed by pydrake (each diagram keeps its log sinks' preallocated
    logs, ~0.15 MB per sample), so a loop over batches should reuse one.
    """
    return build_kwan_yeung_diagram(
        config.replace(allow_outside_box=True), log_period=config.simulation.log_period,
        plants=list(plants), logged=("tracking_error", "sliding", "lyapunov"),
        detect_reaching=False)


def simulate_ensemble(config: KwanYeungConfig, plants, *, fixed_step: float | None = None,
                      integrator: str = "runge_kutta3", system=None) -> EnsembleResult:
    """Simulate one closed loop per entry of ``plants`` (PlantParameters), all in one diagram.

    ``config`` supplies everything but the true plant (gains, box, initial state,
    disturbance, trajectory, t_final, log period, divergence bounds).
    ``system``: a diagram from :func:`build_ensemble_system` for the same
    ``config`` and number of plants, reused (a fresh context carries ``plants``).
    """
    return run_ensemble(config, plants, build_ensemble_system, _kwan_yeung_signals,
                        fixed_step=fixed_step, integrator=integrator, system=system)


def run_ensemble(config, plants, build, signals, *, fixed_step=None, integrator="runge_kutta3",
                 system=None, extra=None) -> EnsembleResult:
    """The ensemble run shared by both controllers.

    ``build(config, plants)`` makes the diagram (unless ``system`` is given);
    ``signals(system, context, N)`` returns the logged (t, e1, sigma, u, V), each
    signal (N, len(t)), NaN where a controller has no such signal.
    """
    plants = list(plants)
    if not plants or not all(isinstance(p, PlantParameters) for p in plants):
        raise TypeError("plants must be a non-empty list of PlantParameters")
    N = len(plants)
    opts = config.simulation
    h = fixed_step or opts.fixed_step or ENSEMBLE_FIXED_STEP
    sim_opts = opts.replace(fixed_step=h, integrator=integrator)
    if system is None:
        system = build(config, plants)
    elif system.batch_size != N:
        raise ValueError(f"system was built for {system.batch_size} samples, got {N} plants")
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context), plants)
    system.set_initial_state(context, config.initial)  # after the parameters (on_surface)
    div_t, reasons, steps, wall = _advance_ensemble(
        system, context, config, sim_opts, getattr(config.gains, "switching", "sat"))
    t, e1, sigma, u, V = signals(system, context, N)
    metrics = _metrics(t, e1, sigma, u, V, div_t, config)
    e1 = np.where(t[None, :] > div_t[:, None], np.nan, e1)
    return EnsembleResult(plants=plants, metrics=metrics, diverged=~np.isnan(div_t),
                          divergence_time=div_t, divergence_reason=reasons, t=t, e1=e1,
                          steps=steps, wall_time=wall,
                          extra={"fixed_step": h, "integrator": integrator, **(extra or {})})


def _advance_ensemble(system, context, config, sim_opts, switching="sat"):
    """Advance an ensemble to t_final, freezing each sample that diverges (the others go on).

    Returns (divergence times (N,), NaN where none; reasons; steps; wall time).
    Shared by :func:`simulate_ensemble` and :func:`~flexjoint_drake.spong.simulate_spong_ensemble`.
    """
    N, opts = system.batch_size, config.simulation
    simulator = make_simulator(system, context, sim_opts, switching)
    guard = DivergenceGuard(system, opts.divergence, torque_period=opts.log_period)
    simulator.set_monitor(guard)
    start = time.perf_counter()
    simulator.Initialize()
    failure = None
    while True:
        try:
            simulator.AdvanceTo(opts.t_final)
        except RuntimeError as exc:  # not expected with fixed steps; recorded, not raised
            failure = f"integrator failure: {str(exc).splitlines()[0]}"
            break
        new = sorted(set(guard.samples) - guard.ignore)
        if not new or N == 1 or context.get_time() >= opts.t_final:
            break
        _freeze(system, context, new, config)
        guard.ignore.update(new)
        if len(guard.ignore) == N:  # every sample diverged: nothing left to integrate
            break
    wall = time.perf_counter() - start
    div_t = np.full(N, np.nan)
    reasons = [None] * N
    for i, (t_i, why) in guard.samples.items():
        div_t[i], reasons[i] = t_i, why
    if failure is not None:
        for i in range(N):
            if np.isnan(div_t[i]):
                div_t[i], reasons[i] = context.get_time(), failure
    return div_t, reasons, simulator.get_num_steps_taken(), wall


def _freeze(system, context, samples, config):
    """Mask off the dynamics of diverged samples; replace non-finite state by the initial one."""
    system.plant.freeze(system.plant.GetMyMutableContextFromRoot(context), samples)
    system.estimator.freeze(system.estimator.GetMyMutableContextFromRoot(context), samples)
    for sub in (system.plant, system.estimator):
        ctx = sub.GetMyMutableContextFromRoot(context)
        x = ctx.get_continuous_state_vector().CopyToVector()
        if not np.all(np.isfinite(x)):
            bad = [i for i in samples if not np.all(np.isfinite(x.reshape(-1, system.batch_size)[:, i]))]
            if bad:
                system.set_initial_state(context, config.initial.replace(on_surface=False), bad)


def logged_signal(system, context, name):
    """(t, data) of the log ``name``; a resumed run may log its stop time twice (dropped)."""
    log = system.logs[name].FindLog(context)
    t, keep = np.unique(np.array(log.sample_times(), copy=True), return_index=True)
    return t, np.array(log.data(), copy=True)[:, keep]


def _kwan_yeung_signals(system, context, N):
    t, tracking = logged_signal(system, context, "tracking_error")
    _, sliding = logged_signal(system, context, "sliding")
    _, lyap = logged_signal(system, context, "lyapunov")
    return t, tracking[:N], sliding[:N], sliding[5 * N:6 * N], lyap[:N]


def _metrics(t, e1, sigma, u, V, div_t, config):
    N = e1.shape[0]
    T = config.simulation.t_final
    delta = getattr(config.gains, "delta", math.nan)  # Spong: no sliding layer
    out = {name: np.full(N, np.nan) for name in METRIC_NAMES}
    for i in range(N):
        valid = t <= div_t[i] if np.isfinite(div_t[i]) else np.ones(len(t), bool)
        ti, ei, ui = t[valid], e1[i, valid], u[i, valid]
        if len(ti) == 0:
            continue
        out["max_abs_e1"][i] = np.max(np.abs(ei))
        last = ti >= T - 1.0
        out["max_abs_e1_last_second"][i] = np.max(np.abs(ei[last])) if np.any(last) else np.nan
        out["rms_e1"][i] = math.sqrt(float(np.mean(ei * ei)))
        out["max_abs_u"][i] = np.max(np.abs(ui))
        out["tv_u"][i] = float(np.sum(np.abs(np.diff(ui))))
        reach = reaching_time_from_log(ti, sigma[i, valid], delta)
        out["reaching_time"][i] = reach
        if np.isfinite(reach):
            after = ti >= reach
            out["V_rise_after_reaching"][i] = largest_rise(ti[after], V[i, valid][after])[0]
    return out
