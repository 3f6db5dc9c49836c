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

Steppers. ``"numpy"`` (the default for RK3) steps the diagram's time
derivatives with a numpy loop that repeats what Drake's Simulator does with
``RungeKutta3Integrator`` in fixed-step mode operation for operation: the
same Butcher tableau summed in the same order (``VectorBase::PlusEqScaled``
on the diagram's Supervector state), the same step sizes (steps of h, a step
stretched by up to 1 % or shortened to land on each log time, the time then
set to the log time exactly), the log times of Drake's periodic events
(``ceil(t / period) * period``), and the divergence guard called as the
Simulator's monitor (at initialization and after every step; a sample found
is frozen where the Simulator's run would stop and be frozen). So it gives
bitwise the Simulator's trajectories, logs and metrics (tests check it),
while skipping the integrator's element-by-element updates of the Supervector
state (with the calcs compiled, the numpy loop was 3.8-4.0x faster at N = 4000,
2.9-3.5x at N = 1000, benchmarks/montecarlo.py); and it needs
no log sinks (their preallocated logs cost ~0.12 MB per sample and context):
it reads e1, sigma, u and V from the ports at the log times. Like Drake's
integrator, a step's first stage reuses the port values the logs and the guard
evaluated at its start state. When the diagram's :class:`~.backend.Backend` has
kernels (numba), the RK3 sums and the guard's bound check are compiled loops (the same
operations in the same order; the calcs' kernels are described in :mod:`._batch`). ``"simulator"``, the
reference, runs Drake's Simulator with log sinks; it is the only choice for
the other integrators.

Fused (one-link ensembles with kernels, the default there; :func:`fused_derivatives`):
the numpy stepper then never evaluates the ports. The steps between two guard events
(a log time, a torque check) are one compiled call (:func:`_closed_loop_steps`), and
at the log times e1, sigma, u, V (:func:`_closed_loop_log_kernel`) and the rate sigma'
(:func:`_closed_loop_sigma_rate_kernel`) come from the same inline law
(:func:`_closed_loop_law`, :func:`_closed_loop_rates`) that the port calcs' kernels
call, in the wires' order: bitwise the ports' values (tests/test_ensemble_fused.py).
The wiring is thus stated in :data:`~.diagram.WIRES` and, for this loop, in those
kernels' call order; the bitwise tests guard the two against each other. The n-link
ensembles (Cases 1, 2 and 3) have their own ``fused`` factory
(:func:`~flexjoint_drake.nlink.ensemble.fused_nlink_derivatives`: per evaluation, the
systems' law methods on the sample rows; no multi-step call).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import _batch as batch
from . import model
from .backend import Backend
from .config import KwanYeungConfig, PlantParameters
from .diagram import build_kwan_yeung_diagram
from .estimator import adaptation_law, outside_dead_zone
from .reference import reference_signal
from .sliding import _sliding_law
from .tracking import tracking_signals
from .simulation import DivergenceGuard, failure_reason, make_simulator
from .lyapunov import lyapunov_function
from .testing import rise_after

__all__ = ["ENSEMBLE_FIXED_STEP", "METRIC_NAMES", "STEPPERS", "EnsembleResult",
           "simulate_ensemble", "build_ensemble_system", "run_ensemble", "logged_signal",
           "reaching_time_from_log", "reaching_violation", "LoopRates", "RATE_STEP",
           "REACHING_RESOLUTION", "default_stepper", "advance_numpy", "advance_ensemble",
           "freeze", "fused_derivatives", "state_parts", "stage_sources"]

#: Default fixed step [s] of ensemble runs (RK3). The fastest pole of the loop,
#: inside the boundary layer, is near -(J0/J) k_s/delta (a few hundred 1/s for
#: the paper's box); h = 2e-3 keeps h |pole| within RK3's stability interval,
#: and matched per-sample metrics of tight error-controlled runs (tests).
ENSEMBLE_FIXED_STEP = 2e-3

#: Per-sample metrics of :func:`simulate_ensemble`.
METRIC_NAMES = ("max_abs_e1", "max_abs_e1_last_second", "rms_e1", "max_abs_u", "tv_u",
                "reaching_time", "V_rise_after_reaching", "reaching_violation")

#: Step [s] of the central differences that measure sigma' along the loop (:class:`LoopRates`).
RATE_STEP = 1e-6

#: The reaching condition counts as held (a study's summary) where the measured violation
#: (:func:`reaching_violation`) is at most this [rad^2/s^3]: ~100x the error of sigma sigma'
#: as :class:`LoopRates` measures it (|sigma| <= 10), and 1e-3 of the smallest required
#: decrease eps |sigma| outside the layer at the default eps delta = 10 x 0.1.
REACHING_RESOLUTION = 1e-3


#: How an ensemble is advanced (see the module notes): the numpy RK3 loop or Drake's Simulator.
STEPPERS = ("numpy", "simulator")

#: Drake's IntegratorBase stretch factor (not exposed to Python): a fixed step that would
#: end within 1 % of h before an event is stretched to end on the event.
_STRETCH = 1.01

#: Most steps the fused evaluation takes in one compiled call (:func:`_closed_loop_steps`); a
#: call ends earlier at the next log time or torque check (every log period), where the
#: loop hands back to Python (the logs, the guard).
STEP_CHUNK = 32


def _next_step(t: float, T: float, period: float, h_max: float) -> tuple[float, bool]:
    """(the end of the step from t, whether it ends on a log time), as Drake's fixed-step
    RK3 with periodic publish events every ``period`` up to ``T`` computes them."""
    # The next log time as Drake's periodic events compute it (offset 0).
    k = math.ceil(t / period)
    next_log = k * period
    if next_log <= t:
        next_log = (k + 1) * period
    # IntegratorBase::IntegrateNoFurtherThanTime in fixed-step mode.
    target, at_log = (next_log, True) if next_log <= T else (T, False)
    if (t + h_max < target) if not at_log else (t + h_max * _STRETCH < target):
        target, at_log = t + h_max, False
    return target, at_log


def default_stepper(integrator: str = "runge_kutta3", stepper: str | None = None) -> str:
    """The stepper used for ``integrator``: ``stepper`` if given (checked), else ``"numpy"``
    for RK3 and ``"simulator"`` for every other integrator."""
    if stepper is None:
        return "numpy" if integrator == "runge_kutta3" else "simulator"
    if stepper not in STEPPERS:
        raise ValueError(f"stepper must be one of {STEPPERS}, got {stepper!r}")
    if stepper == "numpy" and integrator != "runge_kutta3":
        raise ValueError(f"the numpy stepper is fixed-step RK3 only, not {integrator!r}")
    return stepper


def reaching_time_from_log(t, sigma, delta):
    """First time |sigma| <= delta, linearly interpolated between logged samples (NaN if
    never): a float for ``sigma`` (len(t),), an array for rows (..., len(t)) of samples."""
    a = np.abs(np.asarray(sigma, float))
    inside = a <= delta
    k = np.argmax(inside, axis=-1)
    found = np.take_along_axis(inside, k[..., None], axis=-1)[..., 0]
    km = np.maximum(k - 1, 0)
    ak = np.take_along_axis(a, k[..., None], axis=-1)[..., 0]
    am = np.take_along_axis(a, km[..., None], axis=-1)[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):   # (k = 0: not used)
        frac = (am - delta) / (am - ak)
        inter = t[km] + frac * (t[k] - t[km])
    out = np.where(~found, np.nan, np.where(k == 0, t[0], inter))
    return float(out) if out.ndim == 0 else out


def reaching_violation(sigma, sigma_dot, delta, eps, axis: int = 0):
    """The largest violation of the reaching condition sigma sigma' <= -eps |sigma| outside
    the boundary layer: max over the entries along ``axis`` where |sigma| > delta of
    max(0, sigma sigma' + eps |sigma|); 0 when it held (or sigma never left the layer).

    ``sigma``, ``sigma_dot``: arrays of one shape (e.g. (T,) for one joint, or (T, n) with
    ``delta``, ``eps`` of shape (n,) broadcast over the joints). NaN where delta or eps is
    not finite (a law without a layer) and where an entry outside the layer has a NaN rate.
    The one formula of the one-link and the n-link metrics.
    """
    sigma, sigma_dot = np.asarray(sigma, float), np.asarray(sigma_dot, float)
    delta, eps = np.asarray(delta, float), np.asarray(eps, float)
    a = np.abs(sigma)
    excess = np.where(a > delta, np.maximum(0.0, sigma * sigma_dot + eps * a), 0.0)
    out = np.max(excess, axis=axis, initial=0.0)       # NaN rates outside propagate
    no_layer = np.broadcast_to(~(np.isfinite(delta) & np.isfinite(eps)), np.shape(out))
    return np.where(no_layer, np.nan, out)


class LoopRates:
    """Time derivatives along the closed loop of port entries, measured at the log times.

    ``probes``: (subsystem, output port name, block, width), as :func:`advance_numpy`'s
    (entries ``block * width .. (block + 1) * width`` of the port). At a log time, root
    context state (t, x) and derivative x' = f(t, x), each entry y is evaluated along the
    straight line (t + s, x + s x') at s = 0 (the context's own value), h and 2h (on a
    clone), h = :data:`RATE_STEP`, and its rate is the second-order forward difference
    (4 y(h) - 3 y(0) - y(2h)) / (2h). d/ds y(t + s, x + s x') at s = 0 is y' along the loop
    exactly (chain rule), so the only errors are the difference's: h^2/3 times the third
    derivative of y along that line, plus rounding ~ 4 eps_mach |y| / h. For y = sigma
    (sigma = eta' + phi eta, a smooth function of the state: the switching sat(sigma/delta)
    enters sigma' through u, not sigma itself) both are tiny. Forward, not centered: the
    centered difference reaches t - h < 0 at the start, where the loop's signals are not
    smooth in t (measured on the 2-link arm: an error first order in h there, h = 1e-5 and
    1e-6 differing by 9e-5 rad/s^2 at t = 0 only), and at a kink of sigma in the state
    (e.g. a projection's band) a forward difference gives the right derivative, the one the
    trajectory follows.

    Measured along runs (planar 2-link arm, Cases 1-3, 0.3 s, |sigma'| up to 20, 250 and
    600 rad/s^2): h = 1e-5 and 1e-6 agree to 5e-8, 8e-7 and 4e-4 rad/s^2 (truncation, ~h^2:
    100x less at 1e-6); h = 1e-7 and 1e-6 to 4e-7, 6e-6 and 4e-6 (rounding, ~1/h: 10x less
    at 1e-6). So at h = 1e-6 sigma' is good to ~1e-6 rad/s^2 (Case 3 ~5e-6), and sigma
    sigma' to ~1e-5 for |sigma| <= 10: :data:`REACHING_RESOLUTION` is 100x that. At random
    states (tests/test_reaching_violation.py) the rates equal the model's exact sigma' =
    phi eta' + z'' - zd'' (z'' from the plant's derivatives, zd'' = zd''_0 + Psi (j - j0)
    with the true link jerk j) to <= 3e-9 of its largest term, one-link and n-link; and
    they agree with centered differences of sigma logged every 1e-4 s (Case 3: 1e-5 s, its
    sigma moves faster) to those differences' own O(period^2) error.
    The logged sigma differenced over the studies' log period (10 ms) would not do:
    inside the layer sigma relaxes with the pole (J0/J) k_s/delta ~ 1e2-1e4 1/s, faster
    than one log period; against these rates a centered difference of the 10 ms log was
    off by up to 2, 130 and 72 rad/s^2 (Cases 1-3, 0.4 s), and in Case 2 it showed a
    violation of 1.06 rad^2/s^3 where the rates show the condition held with a margin.

    Both steppers call :meth:`record` at every log time before a sample found diverged
    there is frozen (the numpy stepper with the x' it evaluates anyway for the next step's
    first stage, the Simulator's monitor with the diagram's), so the rates are bitwise the
    same for both, and for a sample whatever its batch (the laws run per sample). Cost: two
    evaluations of the probed ports (and of what they depend on) and a context clone per
    log time.
    """

    def __init__(self, system, probes, period: float, h: float = RATE_STEP):
        self.system, self.probes, self.period, self.h = system, list(probes), period, h
        self._values: dict = {}

    def is_log_time(self, t: float) -> bool:
        """Whether ``t`` is one of the periodic log times k * period (Drake's event times)."""
        return round(t / self.period) * self.period == t

    def record(self, context, xdot=None, rates=None):
        """Measure the rates at ``context`` (once per time: the first call wins, as the
        log's first entry at a time does, :func:`logged_signal`): through the ports, on a
        clone of ``context``; or ``rates(t, x, s1, s2)``, the probes' rates themselves with
        the difference below formed by the caller along (t + s, x + s x') at s = 0, s1 = h,
        s2 = 2h (the fused evaluation's compiled loop, bitwise the ports' values).
        """
        t = context.get_time()
        if t in self._values:
            return
        if rates is not None:
            x = context.get_continuous_state_vector().CopyToVector()
            self._values[t] = rates(t, x, self.h, 2 * self.h)
            return
        if xdot is None:
            xdot = self.system.diagram.EvalTimeDerivatives(context).CopyToVector()
        x = context.get_continuous_state_vector().CopyToVector()

        def read(ctx):
            return [sub.GetOutputPort(name).Eval(sub.GetMyContextFromRoot(ctx))
                    [block * w:(block + 1) * w].copy() for sub, name, block, w in self.probes]

        vals = [read(context)]       # s = 0: the values the log has just read (cached)
        c = context.Clone()
        for s in (self.h, 2 * self.h):
            c.SetTime(t + s)
            c.SetContinuousState(x + s * xdot)
            vals.append(read(c))
        self._values[t] = [(4.0 * b - 3.0 * a - c2) / (2.0 * self.h) for a, b, c2 in zip(*vals)]

    def signals(self, t) -> list:
        """Each probe's rates at the log times ``t``, (width, len(t)); NaN where not recorded."""
        out = [np.full((w, len(t)), np.nan) for *_, w in self.probes]
        for k, tk in enumerate(np.asarray(t, float)):
            for o, v in zip(out, self._values.get(float(tk), ())):
                o[:, k] = v
        return out


@dataclass
class EnsembleResult:
    """Per-sample outcome of an ensemble run (arrays over the N samples): one-link
    (:func:`simulate_ensemble`, Spong's) and n-link
    (:func:`~flexjoint_drake.nlink.ensemble.simulate_nlink_ensemble`, ``plants`` its
    :class:`~flexjoint_drake.nlink.diagram.ArmParameters`) alike."""

    plants: list
    metrics: dict            # name -> (N,) array, see METRIC_NAMES
    diverged: np.ndarray     # (N,) bool
    divergence_time: np.ndarray  # (N,) float, NaN where not diverged
    divergence_reason: list  # (N,) str or None
    t: np.ndarray            # log times
    e1: np.ndarray           # (N, len(t)) tracking error (n-link: (N, len(t), n)); NaN after a divergence
    steps: int
    wall_time: float
    extra: dict = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        """N, the number of samples (``plants`` is a list for one link, an
        :class:`~flexjoint_drake.nlink.diagram.ArmParameters` of N arms for n links)."""
        return len(self.diverged)


def _divergence_report(guard, N, failure, t_now):
    """(divergence time per sample (NaN: none), reason per sample) after a batch run."""
    div_t = np.full(N, np.nan)
    reasons = [None] * N
    for i, (t_i, why) in guard.samples.items():
        div_t[i], reasons[i] = t_i, why
    if failure is not None:
        for i in range(N):
            if np.isnan(div_t[i]):
                div_t[i], reasons[i] = t_now, failure
    return div_t, reasons


def build_ensemble_system(config: KwanYeungConfig, plants, stepper: str = "numpy",
                          backend: Backend | None = None):
    """The diagram :func:`simulate_ensemble` builds for ``len(plants)`` samples.

    Pass it back as ``system=`` to simulate other plants (same count, same
    ``config``, same ``stepper``) without building again: Python LeafSystems
    in a Diagram are never freed by pydrake, so a loop over batches should
    reuse one. ``stepper="simulator"`` adds the log sinks that stepper reads
    (each context then holds their preallocated logs, ~0.13 MB per sample);
    the numpy stepper reads the ports and needs none. ``backend``: the calcs' route
    (:class:`~flexjoint_drake.backend.Backend`, e.g. kernels or not; None: the default).
    """
    logged = stepper == "simulator"
    return build_kwan_yeung_diagram(
        config.replace(allow_outside_box=True),
        log_period=config.simulation.log_period if logged else None,
        plants=list(plants), logged=("tracking_error", "sliding", "lyapunov"),
        detect_reaching=False, backend=backend)


def simulate_ensemble(config: KwanYeungConfig, plants, *, fixed_step: float | None = None,
                      integrator: str = "runge_kutta3", system=None,
                      stepper: str | None = None,
                      backend: Backend | None = None,
                      fused: bool | None = None, threads: int = 1) -> EnsembleResult:
    """Simulate one closed loop per entry of ``plants`` (PlantParameters), all in one diagram.

    ``config`` supplies everything but the true plant (gains, box, initial state,
    disturbance, trajectory, t_final, log period, divergence bounds).
    ``system``: a diagram from :func:`build_ensemble_system` for the same
    ``config``, number of plants and stepper, reused (a fresh context carries
    ``plants``). ``stepper``: ``"numpy"`` (default for RK3) or ``"simulator"``
    (see the module notes; bitwise the same results). ``backend``: see
    :func:`build_ensemble_system` (ignored with ``system``, which has its own).
    ``fused``: the numpy stepper evaluates the derivatives with :func:`fused_derivatives`
    (bitwise the same, without the ports' cost); None: wherever it applies (more than one
    sample, a backend with kernels); False: through the ports. ``threads``: the fused
    evaluation's compiled steps run the samples in that many threads (contiguous blocks;
    the results do not depend on it, each sample's arithmetic being its own).
    """
    stepper = default_stepper(integrator, stepper)
    return run_ensemble(config, plants, lambda c, p: build_ensemble_system(c, p, stepper, backend),
                        _kwan_yeung_signals, fixed_step=fixed_step, integrator=integrator,
                        system=system, stepper=stepper, probes=_kwan_yeung_probes,
                        rate_probes=_kwan_yeung_rates,
                        fused=(None if fused is False else fused_derivatives if threads == 1
                               else functools.partial(fused_derivatives, threads=threads)),
                        fused_required=bool(fused))


def run_ensemble(config, plants, build, signals, *, fixed_step=None, integrator="runge_kutta3",
                 system=None, extra=None, stepper="simulator", probes=None,
                 rate_probes=None, fused=None, fused_required=False) -> EnsembleResult:
    """The ensemble run shared by both controllers.

    ``build(config, plants)`` makes the diagram (unless ``system`` is given).
    Simulator stepper: ``signals(system, context, N)`` returns the logged (t,
    e1, sigma, u, V), each signal (N, len(t)), NaN where a controller has no
    such signal. Numpy stepper: ``probes(system)`` lists, for (e1, sigma, u,
    V), the (subsystem, output port name, block) whose entries
    ``block * N .. (block + 1) * N`` of that port are the signal (None: NaN);
    they are read at the log times. ``rate_probes(system)``: the (subsystem, port, block,
    width) whose entries are sigma, measured as sigma' along the loop (:class:`LoopRates`)
    for the ``reaching_violation`` metric (None: no sliding surface, NaN). ``fused``: see
    :func:`advance_numpy`; used where it applies (numpy stepper, N > 1, a backend with
    kernels), else an error with ``fused_required``.
    """
    plants = list(plants)
    if not plants or not all(isinstance(p, PlantParameters) for p in plants):
        raise TypeError("plants must be a non-empty list of PlantParameters")
    N = len(plants)
    opts = config.simulation
    h = fixed_step or opts.fixed_step or ENSEMBLE_FIXED_STEP
    sim_opts = opts.replace(fixed_step=h, integrator=integrator)
    stepper = default_stepper(integrator, stepper)
    if stepper == "numpy" and probes is None:
        raise ValueError("the numpy stepper needs probes (which ports carry e1, sigma, u, V)")
    if system is None:
        system = build(config, plants)
    elif system.batch_size != N:
        raise ValueError(f"system was built for {system.batch_size} samples, got {N} plants")
    if stepper == "simulator" and not system.logs:
        raise ValueError("system has no log sinks (built for the numpy stepper); build it "
                         "with stepper='simulator'")
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context), plants)
    system.set_initial_state(context, config.initial)  # after the parameters (on_surface)
    switching = getattr(config.gains, "switching", "sat")
    restart = _restart(system, context, config)
    if fused is not None and not (stepper == "numpy" and N > 1 and system.plant.backend.kernels):
        if fused_required:
            raise ValueError("fused derivatives need the numpy stepper, more than one sample "
                             "and a backend with kernels")
        fused = None
    rates = None if rate_probes is None else LoopRates(system, rate_probes(system), opts.log_period)
    if stepper == "numpy":
        div_t, reasons, steps, wall, t, (e1, sigma, u, V) = advance_numpy(
            system, context, sim_opts, probes(system), restart, rates, fused)
    else:
        div_t, reasons, steps, wall = advance_ensemble(system, context, sim_opts, switching,
                                                       restart, rates)
        t, e1, sigma, u, V = signals(system, context, N)
    sigma_dot = np.full_like(sigma, np.nan) if rates is None else rates.signals(t)[0]
    metrics = _metrics(t, e1, sigma, u, V, div_t, config, sigma_dot)
    e1 = np.where(t[None, :] > div_t[:, None], np.nan, e1)
    return EnsembleResult(plants=plants, metrics=metrics, diverged=~np.isnan(div_t),
                          divergence_time=div_t, divergence_reason=reasons, t=t, e1=e1,
                          steps=steps, wall_time=wall,
                          extra={"fixed_step": h, "integrator": integrator, "stepper": stepper,
                                 **(extra or {})})


def advance_ensemble(system, context, opts, switching="sat", restart=None, rates=None):
    """Advance an ensemble to ``opts.t_final`` with Drake's Simulator, freezing each sample
    that diverges (the others go on).

    ``opts``: the :class:`~flexjoint_drake.config.SimulationOptions` (integrator, fixed
    step, divergence bounds); ``restart(samples)`` replaces a frozen sample's non-finite
    state by a finite one (:func:`freeze`); ``rates``: a :class:`LoopRates`, recorded at
    every log time. Returns (divergence times (N,), NaN where none; reasons; steps; wall
    time). Shared by every controller's ensembles.
    """
    N = system.batch_size
    simulator = make_simulator(system, context, opts, switching)
    guard = DivergenceGuard(system, opts.divergence, torque_period=opts.log_period)
    if rates is None:
        simulator.set_monitor(guard)
    else:
        def monitor(ctx):   # after the step (and a log time's publish), before any freeze
            if rates.is_log_time(ctx.get_time()):
                rates.record(ctx)
            return guard(ctx)
        simulator.set_monitor(monitor)
    start = time.perf_counter()
    simulator.Initialize()
    failure = None
    while True:
        try:
            simulator.AdvanceTo(opts.t_final)
        except RuntimeError as exc:  # not expected with fixed steps; recorded, not raised
            failure = failure_reason(exc)
            break
        new = sorted(set(guard.samples) - guard.ignore)
        if not new or N == 1 or context.get_time() >= opts.t_final:
            break
        freeze(system, context, new, restart)
        guard.ignore.update(new)
        if len(guard.ignore) == N:  # every sample diverged: nothing left to integrate
            break
    wall = time.perf_counter() - start
    div_t, reasons = _divergence_report(guard, N, failure, context.get_time())
    return div_t, reasons, simulator.get_num_steps_taken(), wall


def advance_numpy(system, context, sim_opts, probes, restart=None, rates=None, fused=None):
    """:func:`advance_ensemble` with Drake's fixed-step RK3 redone in numpy (module notes).

    ``probes``: for each signal to record, (subsystem, output port name, block[, width])
    or None: entries ``block * width .. (block + 1) * width`` of that port (width default
    N; n-joint arms N n). ``rates``: a :class:`LoopRates`, recorded at every log time.
    ``fused(system, context)``: a factory of ``derivatives(t, x, out)``, the diagram's time
    derivatives evaluated without its ports (:func:`fused_derivatives`; called again after
    samples are frozen); None: the leaves' ``EvalTimeDerivatives``. Returns (divergence
    times, reasons, steps, wall time, log times, the probed signals, each (width, len(t));
    NaN for a None probe).
    """
    N, opts = system.batch_size, sim_opts
    diagram = system.diagram
    kernels = system.plant.backend.kernels   # the RK3 sums' route: the diagram's (backend.py)
    if context.num_discrete_state_groups() or context.num_abstract_states() \
            or diagram.GetWitnessFunctions(context):
        raise ValueError("the numpy stepper needs a diagram with continuous state only "
                         "(no discrete or abstract state, no witness functions)")
    if context.get_time() != 0.0:
        raise ValueError("the numpy stepper starts at t = 0")
    # The diagram's state is the concatenation of its leaves' states (in GetSystems order);
    # each leaf's is contiguous, so set and read it leaf by leaf.
    leaves, parts = state_parts(diagram)
    contexts = [s.GetMyMutableContextFromRoot(context) for s in leaves]
    x = context.get_continuous_state_vector().CopyToVector()
    xdot = [np.empty_like(x) for _ in range(3)]

    def set_state(t, x):
        context.SetTime(t)
        for c, part in zip(contexts, parts):
            c.SetContinuousState(x[part])

    def port_derivatives(t, x, out):
        if x is not None:  # None: the context holds the state already (its caches are kept)
            set_state(t, x)
        for s, c, part in zip(leaves, contexts, parts):
            out[part] = s.EvalTimeDerivatives(c).get_vector().get_value()  # a view: copied
        return out

    derivatives = port_derivatives if fused is None else fused(system, context)
    if fused is not None and rates is not None:
        if [p[:3] for p in rates.probes] != [(system.controller, "sliding", 0)]:
            raise ValueError("fused derivatives measure the rate of sigma only")

    def read_state():
        return np.concatenate([c.get_continuous_state_vector().CopyToVector() for c in contexts])

    # Probes: one evaluation per port per log time; the rows of each signal copied out
    # (recorded time-major, so each log writes contiguous rows; transposed at the end).
    ports = {}
    for probe in probes:
        if probe is not None:
            sub, name = probe[:2]
            ports.setdefault((id(sub), name),
                             (sub.GetOutputPort(name), sub.GetMyContextFromRoot(context)))
    T, period, h_max = opts.t_final, opts.log_period, sim_opts.fixed_step
    n_max = int(math.floor(T / period)) + 2
    width = [N if p is None or len(p) < 4 else p[3] for p in probes]
    rec = [np.full((n_max, w), np.nan) for w in width]
    n_log = 0

    rows = {key: [(j, probe[2], width[j]) for j, probe in enumerate(probes)
                  if probe is not None and (id(probe[0]), probe[1]) == key] for key in ports}

    # Fused: the probes (e1, sigma, u, V) from the compiled law, and u for the guard's
    # torque checks (the port's value, without evaluating the diagram), at the current (t, x)
    fused_log = (fused is not None
                 and [p[:3] for p in probes] == [p[:3] for p in _kwan_yeung_probes(system)])
    scratch = [np.empty(w) for w in width]

    def fused_signals(t):
        derivatives.signals(t, x, *scratch)
        return scratch

    def log(t):
        nonlocal n_log
        if fused_log:
            for j, value in enumerate(fused_signals(t)):
                rec[j][n_log] = value
        else:
            for key, (port, ctx) in ports.items():
                value = port.EvalBasicVector(ctx).get_value()  # a view: copied out right away
                for j, block, w in rows[key]:
                    rec[j][n_log] = value[block * w:(block + 1) * w]
        times[n_log] = t
        n_log += 1
        if rates is not None and fused is None:
            # x' at the log state: the leaves' cached derivatives, which the next step's
            # first stage reuses (so this changes no value and adds no evaluation)
            rates.record(context, derivatives(t, None, xdot[0]).copy())
        elif rates is not None:
            # fused: x', sigma along the line and the difference in one compiled loop
            rates.record(context, rates=derivatives.sigma_rate)

    times = np.empty(n_max)
    guard = DivergenceGuard(system, opts.divergence, torque_period=opts.log_period)
    # The guard is called where the Simulator calls it; between its torque checks (every
    # log period, scheduled as the guard schedules them) a state entry within its bound
    # (|x| <= bound, false for NaN) cannot trip it, so one comparison over the state
    # replaces the call while every entry is. Frozen samples' bounds are inf.
    b = opts.divergence
    bound = np.full(len(x), np.inf)
    for s, part in zip(leaves, parts):
        if s is system.plant:      # [q1, q1', q2, q2'], N n entries each
            bound[part] = np.repeat([b.angle, b.velocity, b.angle, b.velocity],
                                    (part.stop - part.start) // 4)
        elif s is system.estimator:
            bound[part] = b.theta_hat
    next_torque = -math.inf

    def monitor(t):
        nonlocal next_torque
        if t < next_torque and _within(x, bound, kernels):
            return False
        torque_due = t >= next_torque
        if torque_due:
            next_torque = t + guard.torque_period
        u = fused_signals(t)[2] if fused_log and torque_due else None
        if (torque_due and u is not None and _within(x, bound, kernels)
                and np.all(np.abs(u) <= b.torque)):     # (false for NaN)
            # every state and torque within its bound: the guard would find nothing; it
            # is only told that its torque check is done (its schedule stays the same)
            guard.torque_checked(t)
            return False
        found = guard.check_samples(context, u=u)
        for i, why in found.items():
            guard.samples.setdefault(i, (t, why))
        return bool(found)

    stage = [np.empty_like(x) for _ in range(2)]  # the stages' states, and the next state

    def _frozen() -> bool:
        """Where the Simulator's run would stop: freeze the samples the guard found, go on;
        True when the run ends here instead (one sample, the end time, or none left)."""
        nonlocal x, derivatives, chunked
        new = sorted(set(guard.samples) - guard.ignore)
        if N == 1 or t >= T:
            return True
        freeze(system, context, new, restart)
        guard.ignore.update(new)
        if len(guard.ignore) == N:
            return True
        x = read_state()
        if fused is not None:   # the frozen samples' masks are bound anew
            getattr(derivatives, "close", lambda: None)()
            derivatives = fused(system, context)
            chunked = getattr(derivatives, "steps", None)
        for s, part in zip(leaves, parts):
            if s is system.plant:       # (4, N, n): joint signals
                bound[part].reshape(4, N, -1)[:, new] = np.inf
            elif s is system.estimator:  # (p, N): parameter-indexed
                bound[part].reshape(-1, N)[:, new] = np.inf
        return False

    start = time.perf_counter()
    t, steps, failure, now = 0.0, 0, None, 0.0
    try:
        log(t)        # the Simulator publishes the periodic logs at the start time ...
        monitor(t)    # ... then calls its monitor (a sample found is frozen after the first step)
    except RuntimeError as exc:  # a law's certificate failing at the start state: recorded
        failure = failure_reason(exc)
    chunked = getattr(derivatives, "steps", None)   # the fused evaluation's compiled steps
    while t < T and failure is None:
        if chunked is not None:
            # Steps up to the next log time or torque check (or STEP_CHUNK), in one call: the
            # steps between are those where the guard's only test is the bound check, which
            # the call makes after each step, handing back at the first step that fails it.
            plan, tj = [], t
            while tj < T and len(plan) < STEP_CHUNK:
                target, at_log = _next_step(tj, T, period, h_max)
                plan.append((tj, target - tj, target, at_log))
                tj = target
                if at_log or tj >= next_torque:
                    break
            taken = chunked([(a, h) for a, h, _, _ in plan], x, bound)
            if taken:
                _, _, t, at_log = plan[taken - 1]
                steps += taken
                set_state(t, x)
                if at_log:
                    log(t)
                if monitor(t) and _frozen():
                    break
                continue
            # None taken: the compiled steps hand this one to the evaluations below (the
            # n-link kernel where a certified F fails: the evaluation's check then raises)
        target, at_log = _next_step(t, T, period, h_max)
        h = target - t
        try:  # RungeKutta3Integrator::DoStep, sums in PlusEqScaled's order (see _rk3_*)
            # The context holds (t, x) (set after the last step, or the initial / refrozen
            # state), so, as in Drake, k1 reuses what the logs and the guard just evaluated.
            # ``now``: the stage's time, a failure's (the ports' context holds it then; the
            # fused derivatives do not set the context)
            now = t
            k1 = derivatives(t, None if fused is None else x, xdot[0])
            now = t + h / 2
            k2 = derivatives(now, _rk3_stage2(x, k1, h / 2, stage[0], kernels), xdot[1])
            now = t + h
            k3 = derivatives(now, _rk3_stage3(x, k1, k2, -h, 2 * h, stage[0], kernels), xdot[2])
            h6 = h / 6.0
            x, stage[1] = _rk3_step(x, k1, k2, k3, h6, 4 * h6, stage[1], kernels), x
        except RuntimeError as exc:  # as the Simulator path: recorded, not raised
            failure = failure_reason(exc)
            break
        t = target
        set_state(t, x)
        steps += 1
        try:    # the logs and the guard evaluate the laws too (e.g. a certificate at t)
            if at_log:
                log(t)
            stop = monitor(t) and _frozen()
        except RuntimeError as exc:
            failure, now = failure_reason(exc), t
            break
        if stop:
            break
    getattr(derivatives, "close", lambda: None)()
    wall = time.perf_counter() - start
    div_t, reasons = _divergence_report(guard, N, failure,
                                        context.get_time() if failure is None else now)
    signals = []
    while rec:  # one signal at a time: its time-major record is freed once transposed
        signals.append(np.ascontiguousarray(rec.pop(0)[:n_log].T))
    return div_t, reasons, steps, wall, times[:n_log].copy(), signals


def stage_sources(plan, q1d, disturbance, qds, ds, hs, d_stage) -> None:
    """For the compiled steps' ``plan`` ((t, h) each): ``hs[j]`` = h, and q1d and d at the
    stage times t, t + h/2, t + h of step j into ``qds[j, s]`` and ``ds[j, s]`` (s = 0, 1,
    2), the sources' own calls ``q1d(t, out)``, ``disturbance(t, out)`` (``d_stage`` its
    buffer; ``ds[j, s]`` of the one-link steps is a scalar, of the n-link ones N n entries)."""
    for j, (t, h) in enumerate(plan):
        hs[j] = h
        for s, ts in enumerate((t, t + h / 2, t + h)):   # the stage times of the loop
            q1d(ts, qds[j, s])
            disturbance(ts, d_stage)
            ds[j, s] = d_stage.reshape(ds.shape[2:])


def state_parts(diagram):
    """(leaves with continuous state, in GetSystems order; the slice of each one's state in
    the diagram's state vector, their concatenation)."""
    leaves = [s for s in diagram.GetSystems() if s.num_continuous_states()]
    ends = np.cumsum([s.num_continuous_states() for s in leaves])
    return leaves, [slice(int(a), int(b)) for a, b in zip([0, *ends[:-1]], ends)]


def fused_derivatives(system, context, threads: int = 1):
    """``derivatives(t, x, out)`` of a one-link Kwan-Yeung ensemble (:func:`build_ensemble_system`)
    without its ports: the time derivatives ``EvalTimeDerivatives`` gives at (t, x), computed
    by one compiled loop over the samples (:func:`_closed_loop_kernel`) that calls, per
    sample, the law functions the systems' port calcs call, in the order the diagram's
    wires (:data:`~flexjoint_drake.diagram.WIRES`) make them depend on each other:

        q1d(t), d(t), d_bound (the sources' values, shared by the samples);
        measurement (link_acceleration) -> tracking_signals -> adaptation flag
        (outside_dead_zone) -> theta_hat rates (adaptation_law) -> zd (reference_signal)
        -> u (the sliding law) -> plant derivatives (motor_acceleration), estimator rates,

    each with the numeric parameters its system reads (each system's ``fused_parameters``).
    The same operations on the same values as the ports, so bitwise the same derivatives
    (tests/test_ensemble_fused.py compares evaluations and whole runs), without the ports'
    cost in Python (~0.7 ms per evaluation of the diagram at any N; a 10 s run makes
    15,000) or the arrays between the calcs. Parameters are read once: call again after a
    change of the context's parameters (a frozen sample's mask). Raises ValueError for a
    diagram it does not describe (not one-link, N = 1, no kernels, a reaching witness).

    ``derivatives.steps(plan, x, bound)`` takes several steps in one compiled call
    (:func:`_closed_loop_steps`), its samples split over ``threads`` threads in contiguous
    blocks (the results do not depend on it: each sample's arithmetic is its own).
    """
    plant, estimator = system.plant, system.estimator
    leaves, parts = state_parts(system.diagram)
    if [id(s) for s in leaves] != [id(plant), id(estimator)]:
        raise ValueError("fused derivatives: the diagram's state is not [plant, estimator]")

    def own(s):
        return s.GetMyContextFromRoot(context)

    p, plant_active = plant.fused_parameters(own(plant))
    lam, g1, g2, dz, estimator_active = estimator.fused_parameters(own(estimator))
    ref = system.reference.fused_parameters(own(system.reference))
    sl, saturate = system.controller.fused_parameters(own(system.controller))
    q1d = system.trajectory.fused_calcs()["q1d"]
    sources = system.disturbance.fused_calcs(own(system.disturbance))
    d_bound = np.empty(1)
    sources["d_bound"](d_bound)
    qd, d = np.empty(5), np.empty(1)
    kernel = batch.compiled(_closed_loop_kernel)
    px, ex = parts
    N = system.batch_size

    def derivatives(t, x, out):
        q1d(t, qd)
        sources["d"](t, d)
        kernel(qd, d[0], d_bound[0], p, x[px].reshape(4, N), x[ex].reshape(2, N),
               plant_active, estimator_active, lam, g1, g2, dz, ref, sl, saturate,
               out[px].reshape(4, N), out[ex].reshape(2, N))
        return out

    steps_kernel = batch.compiled(_closed_loop_steps)
    qds, ds, hs = np.empty((STEP_CHUNK, 3, 5)), np.empty((STEP_CHUNK, 3)), np.empty(STEP_CHUNK)
    d_stage = np.empty(1)
    if not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    blocks = [(N * j // threads, N * (j + 1) // threads) for j in range(threads)]
    pool = None
    if threads > 1:
        from concurrent.futures import ThreadPoolExecutor
        pool = ThreadPoolExecutor(threads, thread_name_prefix="flexjoint-steps")

    def steps(plan, x, bound):
        """Take the steps ``plan`` ((t, h) each, at most :data:`STEP_CHUNK`) from (t, x), x
        in place; returns how many were taken (fewer when a state left ``bound``)."""
        m = len(plan)
        stage_sources(plan, q1d, sources["d"], qds, ds, hs, d_stage)
        xs, th, bx, bt = (x[px].reshape(4, N), x[ex].reshape(2, N), bound[px].reshape(4, N),
                          bound[ex].reshape(2, N))

        def run(k, lo, hi):
            return steps_kernel(qds[:k], ds[:k], hs[:k], d_bound[0], p, xs, th, plant_active,
                                estimator_active, lam, g1, g2, dz, ref, sl, saturate, bx, bt,
                                lo, hi)

        if pool is None:
            return run(m, 0, N)
        # Each block of samples in its own thread (the kernel releases the GIL). A block
        # that stops early (a state out of bound) makes every block redo the chunk up to
        # that step, from the chunk's start, so that all samples stand at the same time.
        x0 = x.copy()
        taken = list(pool.map(lambda b: run(m, *b), blocks))
        k = min(taken)
        if k < m and max(taken) > k:
            x[:] = x0
            list(pool.map(lambda b: run(k, *b), blocks))
        return k

    log_kernel = batch.compiled(_closed_loop_log_kernel)
    mon = np.array(system.monitor.fused_parameters(own(system.monitor)))

    def signals(t, x, e1, sigma, u, V):
        """The logged signals at (t, x) into e1, sigma, u, V (N each), as the ports give
        them (the probes of :func:`_kwan_yeung_probes`)."""
        q1d(t, qd)
        log_kernel(qd, d_bound[0], p, x[px].reshape(4, N), x[ex].reshape(2, N), lam, g1, g2,
                   dz, ref, sl, saturate, mon, e1, sigma, u, V)

    rate_kernel = batch.compiled(_closed_loop_sigma_rate_kernel)
    qd3 = np.empty((3, 5))

    def sigma_rate(t, x, s1, s2):
        """[sigma' (N,)] at (t, x): :class:`LoopRates`' difference along (t + s, x + s x'),
        s = 0, s1, s2 = h, 2h, with x' the loop's own derivatives."""
        for j, s in enumerate((0.0, s1, s2)):
            q1d(t if j == 0 else t + s, qd3[j])
        sources["d"](t, d)
        out = np.empty(N)
        rate_kernel(qd3, d[0], d_bound[0], p, x[px].reshape(4, N), x[ex].reshape(2, N),
                    plant_active, estimator_active, lam, g1, g2, dz, ref, sl, saturate, s1, s2,
                    out)
        return [out]

    derivatives.sigma_rate = sigma_rate
    derivatives.signals = signals
    derivatives.steps = steps
    derivatives.close = (lambda: None) if pool is None else pool.shutdown  # the threads end
    return derivatives


def _closed_loop_law(qd, I, MgL, k, q1, q1dot, q2, q2dot, th1, th2, lam, g1, g2, dz, ref):
    """One sample's (measurement, th1' and th2' (the flagged rates), zd, the tracking
    signals): the calcs of
    plant.measurement, estimator.tracking_error / adaptation / theta_hat and reference.zd,
    as their kernels run them; the sliding law follows in each kernel."""
    q1ddot = model.link_acceleration(I, MgL, k, q1, q2 - q1)
    meas = (q1, q1dot, q1ddot, q2, q2dot)
    tr = tracking_signals(q1, q1dot, q1ddot, qd, lam)
    if dz <= 0.0:
        flag = 1.0
    else:
        flag = tr[0] * 0.0 + (1.0 if outside_dead_zone(tr[0], tr[1], dz) else 0.0)
    rate1, rate2, _, _ = adaptation_law(q1, q1dot, tr, g1, g2)
    rate1, rate2 = flag * rate1, flag * rate2
    zd = reference_signal(meas, qd, (th1, th2, rate1, rate2), flag, ref[0], ref[1], ref[2],
                          ref[3], (ref[4], ref[5], ref[6]), ref[7], ref[8])
    return meas, rate1, rate2, zd, tr


batch.jitable(_closed_loop_law, inline=True)


def _closed_loop_rates(qd, d, d_bound, I, MgL, J, k, q1, q1dot, q2, q2dot, th1, th2, a, b,
                       lam, g1, g2, dz, ref, sl, saturate):
    """One sample's time derivatives (q1', q1'', q2', q2'', th1', th2'): :func:`_closed_loop_law`,
    the sliding law's u (controller.sliding) and the plant's q2'', times the plant's and the
    estimator's 0/1 sample masks ``a``, ``b``, as the two DoCalcTimeDerivatives apply them."""
    meas, rate1, rate2, zd, _ = _closed_loop_law(qd, I, MgL, k, q1, q1dot, q2, q2dot, th1,
                                                 th2, lam, g1, g2, dz, ref)
    u = _sliding_law(meas, zd, d_bound, sl[0], sl[1], sl[2], sl[3], sl[4], sl[5], sl[6],
                     sl[7], saturate)[0]
    q2ddot = model.motor_acceleration(J, k, q2 - q1, u, d)
    return q1dot * a, meas[2] * a, q2dot * a, q2ddot * a, rate1 * b, rate2 * b


batch.jitable(_closed_loop_rates, inline=True)


@batch.kernel
def _closed_loop_kernel(qd, d, d_bound, p, x, theta, plant_active, estimator_active,
                        lam, g1, g2, dz, ref, sl, saturate, out_x, out_theta):
    """The one-link closed loop's time derivatives per sample (column): :func:`_closed_loop_rates`."""
    for i in range(x.shape[1]):
        (out_x[0, i], out_x[1, i], out_x[2, i], out_x[3, i], out_theta[0, i],
         out_theta[1, i]) = _closed_loop_rates(
            qd, d, d_bound, p[0, i], p[1, i], p[2, i], p[3, i], x[0, i], x[1, i], x[2, i],
            x[3, i], theta[0, i], theta[1, i], plant_active[i], estimator_active[i], lam, g1,
            g2, dz, ref, sl, saturate)


@batch.kernel
def _closed_loop_steps(qds, ds, hs, d_bound, p, x, theta, plant_active, estimator_active,
                       lam, g1, g2, dz, ref, sl, saturate, bound_x, bound_theta, lo, hi):
    """``len(hs)`` fixed RK3 steps of every sample (column), in place on ``x`` (4, N) and
    ``theta`` (2, N): the numpy stepper's stages and sums (:func:`_rk3_stage2`,
    :func:`_rk3_stage3`, :func:`_rk3_step`, each entry as their kernels form it) with the
    derivatives of :func:`_closed_loop_rates`, step j of size ``hs[j]`` with q1d and d at the
    stage times in ``qds[j, s]`` (5) and ``ds[j, s]`` (s = 0, 1, 2: t, t + h/2, t + h).
    Returns the number of steps taken: all of them, or fewer when after a step some entry is
    not within its bound (|x| <= bound, false for NaN: the guard's cheap test,
    :func:`_within_kernel`), so that the guard looks at that step. A sample's arithmetic is
    its own, so it is bitwise the per-stage loop's whatever the samples beside it."""
    for j in range(hs.shape[0]):
        h = hs[j]
        c1, c2, c3 = h / 2, -h, 2 * h
        h6 = h / 6.0
        h46 = 4 * h6
        ok = True
        for i in range(lo, hi):
            I, MgL, J, k = p[0, i], p[1, i], p[2, i], p[3, i]
            a, b = plant_active[i], estimator_active[i]
            s0, s1, s2, s3, s4, s5 = x[0, i], x[1, i], x[2, i], x[3, i], theta[0, i], theta[1, i]
            k10, k11, k12, k13, k14, k15 = _closed_loop_rates(
                qds[j, 0], ds[j, 0], d_bound, I, MgL, J, k, s0, s1, s2, s3, s4, s5, a, b,
                lam, g1, g2, dz, ref, sl, saturate)
            k20, k21, k22, k23, k24, k25 = _closed_loop_rates(
                qds[j, 1], ds[j, 1], d_bound, I, MgL, J, k,
                s0 + (0.0 + k10 * c1), s1 + (0.0 + k11 * c1), s2 + (0.0 + k12 * c1),
                s3 + (0.0 + k13 * c1), s4 + (0.0 + k14 * c1), s5 + (0.0 + k15 * c1), a, b,
                lam, g1, g2, dz, ref, sl, saturate)
            k30, k31, k32, k33, k34, k35 = _closed_loop_rates(
                qds[j, 2], ds[j, 2], d_bound, I, MgL, J, k,
                s0 + ((0.0 + k10 * c2) + k20 * c3), s1 + ((0.0 + k11 * c2) + k21 * c3),
                s2 + ((0.0 + k12 * c2) + k22 * c3), s3 + ((0.0 + k13 * c2) + k23 * c3),
                s4 + ((0.0 + k14 * c2) + k24 * c3), s5 + ((0.0 + k15 * c2) + k25 * c3), a, b,
                lam, g1, g2, dz, ref, sl, saturate)
            x[0, i] = s0 + (((0.0 + k10 * h6) + k20 * h46) + k30 * h6)
            x[1, i] = s1 + (((0.0 + k11 * h6) + k21 * h46) + k31 * h6)
            x[2, i] = s2 + (((0.0 + k12 * h6) + k22 * h46) + k32 * h6)
            x[3, i] = s3 + (((0.0 + k13 * h6) + k23 * h46) + k33 * h6)
            theta[0, i] = s4 + (((0.0 + k14 * h6) + k24 * h46) + k34 * h6)
            theta[1, i] = s5 + (((0.0 + k15 * h6) + k25 * h46) + k35 * h6)
            for r in range(4):
                if not abs(x[r, i]) <= bound_x[r, i]:
                    ok = False
            for r in range(2):
                if not abs(theta[r, i]) <= bound_theta[r, i]:
                    ok = False
        if not ok:
            return j + 1
    return hs.shape[0]


def _closed_loop_sigma(qd, I, MgL, k, q1, q1dot, q2, q2dot, th1, th2, d_bound, lam, g1, g2, dz,
                       ref, sl, saturate):
    """One sample's sigma (the sliding port's first block): :func:`_closed_loop_law` and the
    sliding law."""
    meas, _, _, zd, _ = _closed_loop_law(qd, I, MgL, k, q1, q1dot, q2, q2dot, th1, th2, lam, g1,
                                         g2, dz, ref)
    return _sliding_law(meas, zd, d_bound, sl[0], sl[1], sl[2], sl[3], sl[4], sl[5], sl[6],
                        sl[7], saturate)[1]


batch.jitable(_closed_loop_sigma, inline=True)


@batch.kernel
def _closed_loop_sigma_rate_kernel(qd3, d, d_bound, p, x, theta, plant_active, estimator_active,
                                   lam, g1, g2, dz, ref, sl, saturate, s1, s2, out):
    """sigma' per sample as :class:`LoopRates` measures it, in one pass: x' at (t, x)
    (:func:`_closed_loop_rates`, d = d(t)), sigma at (t, x) and (t + s, x + s x') for s = s1,
    s2 (q1d at t, t + s1, t + s2 in ``qd3``), and (4 sigma(s1) - 3 sigma(0) - sigma(s2)) / (2 s1),
    each entry formed as the numpy expressions form it."""
    for i in range(x.shape[1]):
        I, MgL, J, k = p[0, i], p[1, i], p[2, i], p[3, i]
        s0, v0, s2_, v2, t0, t1 = x[0, i], x[1, i], x[2, i], x[3, i], theta[0, i], theta[1, i]
        r0, r1, r2, r3, r4, r5 = _closed_loop_rates(
            qd3[0], d, d_bound, I, MgL, J, k, s0, v0, s2_, v2, t0, t1, plant_active[i],
            estimator_active[i], lam, g1, g2, dz, ref, sl, saturate)
        a = _closed_loop_sigma(qd3[0], I, MgL, k, s0, v0, s2_, v2, t0, t1, d_bound, lam, g1, g2,
                               dz, ref, sl, saturate)   # s = 0: at x itself, as the ports read it
        b = _closed_loop_sigma(qd3[1], I, MgL, k, s0 + s1 * r0, v0 + s1 * r1, s2_ + s1 * r2,
                               v2 + s1 * r3, t0 + s1 * r4, t1 + s1 * r5, d_bound, lam, g1,
                               g2, dz, ref, sl, saturate)
        c = _closed_loop_sigma(qd3[2], I, MgL, k, s0 + s2 * r0, v0 + s2 * r1, s2_ + s2 * r2,
                               v2 + s2 * r3, t0 + s2 * r4, t1 + s2 * r5, d_bound, lam, g1,
                               g2, dz, ref, sl, saturate)
        out[i] = (4.0 * b - 3.0 * a - c) / (2.0 * s1)


@batch.kernel
def _closed_loop_log_kernel(qd, d_bound, p, x, theta, lam, g1, g2, dz, ref, sl, saturate, mon,
                            e1, sigma, u, V):
    """The logged signals per sample, as the ports give them: e1 (the estimator's
    tracking_error[0]), sigma and u (the controller's sliding[0], [5]) and V (the monitor's
    lyapunov[0], :func:`~flexjoint_drake.lyapunov.lyapunov_function` with the monitor's
    parameters ``mon`` = (lambda, k_D, g1, g2)). None depends on d(t)."""
    for i in range(x.shape[1]):
        meas, _, _, zd, tr = _closed_loop_law(
            qd, p[0, i], p[1, i], p[3, i], x[0, i], x[1, i], x[2, i], x[3, i], theta[0, i],
            theta[1, i], lam, g1, g2, dz, ref)
        out = _sliding_law(meas, zd, d_bound, sl[0], sl[1], sl[2], sl[3], sl[4], sl[5], sl[6],
                           sl[7], saturate)
        e1[i], sigma[i], u[i] = tr[0], out[1], out[0]
        V[i] = lyapunov_function(tr[0], tr[3], (theta[0, i], theta[1, i]),
                                 (p[0, i], p[1, i], p[2, i], p[3, i]), mon[0], mon[1], mon[2],
                                 mon[3])


# The RK3 sums, x + sum_j (c_j k_j) as PlusEqScaled forms them ((0.0 + c1 k1) + c2 k2 ...),
# into ``out``: compiled loops for float states (the diagram's backend has kernels), else the
# same numpy expressions.

@batch.kernel
def _stage2_kernel(x, k1, c1, out):
    for i in range(x.size):
        out[i] = x[i] + (0.0 + k1[i] * c1)


@batch.kernel
def _stage3_kernel(x, k1, k2, c1, c2, out):
    for i in range(x.size):
        out[i] = x[i] + ((0.0 + k1[i] * c1) + k2[i] * c2)


@batch.kernel
def _step_kernel(x, k1, k2, k3, c1, c2, out):
    for i in range(x.size):
        out[i] = x[i] + (((0.0 + k1[i] * c1) + k2[i] * c2) + k3[i] * c1)


@batch.kernel
def _within_kernel(x, bound):
    for i in range(x.size):
        if not abs(x[i]) <= bound[i]:
            return False
    return True


def _rk3_stage2(x, k1, c1, out, kernels):
    if kernels:
        _stage2_kernel(x, k1, c1, out)
        return out
    return x + (0.0 + k1 * c1)


def _rk3_stage3(x, k1, k2, c1, c2, out, kernels):
    if kernels:
        _stage3_kernel(x, k1, k2, c1, c2, out)
        return out
    return x + ((0.0 + k1 * c1) + k2 * c2)


def _rk3_step(x, k1, k2, k3, c1, c2, out, kernels):
    """The step's new state: x + (h/6) k1 + (4h/6) k2 + (h/6) k3 with c1 = h/6, c2 = 4h/6."""
    if kernels:
        _step_kernel(x, k1, k2, k3, c1, c2, out)
        return out
    return x + (((0.0 + k1 * c1) + k2 * c2) + k3 * c1)


def _within(x, bound, kernels: bool) -> bool:
    """Whether |x| <= bound entrywise (False for NaN); ``kernels``: as a compiled loop."""
    if kernels:
        return _within_kernel(x, bound)
    return bool(np.all(np.abs(x) <= bound))


def freeze(system, context, samples, restart=None):
    """Mask off the dynamics of diverged samples; ``restart(bad)`` gives those of them whose
    state is not finite a finite one (their initial state), so that the batch stays finite."""
    system.plant.freeze(system.plant.GetMyMutableContextFromRoot(context), samples)
    system.estimator.freeze(system.estimator.GetMyMutableContextFromRoot(context), samples)
    N = system.batch_size
    bad = set()
    for sub, by_sample in ((system.plant, True), (system.estimator, False)):
        x = sub.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector()
        finite = np.isfinite(x.reshape(4, N, -1) if by_sample else x.reshape(-1, N))
        ok = np.all(finite, axis=(0, 2)) if by_sample else np.all(finite, axis=0)
        bad.update(i for i in samples if not ok[i])
    if bad and restart is not None:
        restart(sorted(bad))


def _restart(system, context, config):
    """The one-link ensembles' restart: the configured initial state, off the surface."""
    return lambda bad: system.set_initial_state(context, config.initial.replace(on_surface=False), bad)


def logged_signal(system, context, name):
    """(t, data) of the log ``name``; a resumed run may log its stop time twice (dropped)."""
    log = system.logs[name].FindLog(context)
    t, keep = np.unique(np.array(log.sample_times(), copy=True), return_index=True)
    return t, np.array(log.data(), copy=True)[:, keep]


def _kwan_yeung_probes(system):
    """(e1, sigma, u, V) for the numpy stepper: the ports the simulator stepper logs."""
    return [(system.estimator, "tracking_error", 0), (system.controller, "sliding", 0),
            (system.controller, "sliding", 5), (system.monitor, "lyapunov", 0)]


def _kwan_yeung_rates(system):
    """sigma, whose rate along the loop :class:`LoopRates` measures."""
    return [(system.controller, "sliding", 0, system.batch_size)]


def _kwan_yeung_signals(system, context, N):
    t, tracking = logged_signal(system, context, "tracking_error")
    _, sliding = logged_signal(system, context, "sliding")
    _, lyap = logged_signal(system, context, "lyapunov")
    return t, tracking[:N], sliding[:N], sliding[5 * N:6 * N], lyap[:N]


def _metrics(t, e1, sigma, u, V, div_t, config, sigma_dot):
    """Per-sample metrics (:data:`METRIC_NAMES`, (N,) each) of the logs (N, len(t)), each
    sample's over its logs up to its divergence time: the samples that did not diverge in
    one pass over their rows, each diverged sample over its own prefix."""
    N = e1.shape[0]
    T = config.simulation.t_final
    delta = getattr(config.gains, "delta", math.nan)  # Spong: no sliding layer
    eps = getattr(config.gains, "eps", math.nan)
    out = {name: np.full(N, np.nan) for name in METRIC_NAMES}
    whole = ~np.isfinite(div_t)
    groups = [(np.flatnonzero(whole), np.ones(len(t), bool))]
    groups += [(np.array([i]), t <= div_t[i]) for i in np.flatnonzero(~whole)]
    for rows, valid in groups:
        if len(rows) and valid.any():
            v = np.ix_(rows, valid)
            for name, value in _metric_rows(t[valid], e1[v], sigma[v], u[v], V[v], sigma_dot[v],
                                            T, delta, eps).items():
                out[name][rows] = value
    return out


def _metric_rows(t, e1, sigma, u, V, sigma_dot, T, delta, eps) -> dict:
    """The metrics of rows (samples) of logs at the times ``t`` (at least one), as arrays over
    the rows; every reduction is along a row (a sample's values do not depend on the others)."""
    a = np.abs(e1)
    last = t >= T - 1.0
    n = len(e1)
    out = {"max_abs_e1": np.max(a, axis=1),
           "max_abs_e1_last_second": np.max(a[:, last], axis=1) if last.any() else np.full(n, np.nan),
           "rms_e1": np.sqrt(np.mean(e1 * e1, axis=1)),
           "max_abs_u": np.max(np.abs(u), axis=1),
           "tv_u": np.sum(np.abs(np.diff(u, axis=1)), axis=1),
           "reaching_violation": reaching_violation(sigma, sigma_dot, delta, eps, axis=1)}
    reach = reaching_time_from_log(t, sigma, delta)
    out["reaching_time"] = reach
    out["V_rise_after_reaching"] = rise_after(t, V, reach)
    return out
