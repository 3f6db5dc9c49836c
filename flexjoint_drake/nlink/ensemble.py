"""Ensembles of n-link arms: N true arms of one geometry under one controller, in one diagram.

The n-link counterpart of :func:`flexjoint_drake.ensemble.simulate_ensemble`: the same
systems as a single run (:func:`.build_nlink_diagram` given an :class:`.ArmParameters`
of N arms), every port stacked as :mod:`.samples` describes, every law run per sample
(a compiled law as CasADi's serial map of the one-sample function). Integration is
the one-link ensembles' fixed-step RK3 (Drake's Simulator, or the numpy stepper that
repeats it operation for operation: :mod:`flexjoint_drake.ensemble`), with no witness
function, so each sample's trajectory is bitwise the same whatever batch it is in and
whatever the batch size (tests/test_nlink_ensemble.py). A sample that diverges is
frozen and reported; the others go on. Cases 1, 2 and 3, any arm.

Ensembles (more than one arm, kernels) of every case evaluate the derivatives fused by
default (:func:`fused_nlink_derivatives`): the same law methods the port calcs call, run on
the sample rows without Drake's ports, bitwise the ports' results, the certificates' checks
included (tests/test_nlink_fused_ensemble.py); ``fused=False`` keeps the ports. Where the
laws are compiled to C, the fused route takes the steps between guard events (Cases 1, 2: also
the logs and sigma') in compiled calls of those laws' C code (:mod:`.loop_kernel`; bitwise the
same, tests/test_nlink_loop_kernel.py); ``compiled_steps=False`` evaluates once per stage.

The fixed step must resolve the fastest pole of the loop (a joint mode, or the boundary
layer's near -(J0/J) k_s/delta); :data:`NLINK_FIXED_STEP` does for the shipped arms and
gains from the default ``rest`` start (an ``surface`` start has k_s(0) ~ 1e6: use an
error-controlled single run, or a much smaller step).
:func:`~flexjoint_drake.nlink.step.derive_fixed_step` derives a step from the loop's own
poles (the n-link studies' default).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ..backend import Backend
from ..config import ConfigError
from ..ensemble import (STEP_CHUNK, EnsembleResult, LoopRates, advance_ensemble, advance_numpy,
                        default_stepper, logged_signal, reaching_time_from_log,
                        reaching_violation, state_parts)
from ..testing import rise_after
from .config import NLinkConfig
from .diagram import ArmParameters, NLinkDiagram, build_nlink_diagram
from .case3 import Case3EstimatorLaw, Case3MonitorLaw, Case3ReferenceLaw
from .loop_kernel import loop_applies, loop_calls, loop_calls3
from .systems import NLinkEstimatorLaw, NLinkMonitorLaw, NLinkPlantLaw, NLinkReferenceLaw

__all__ = ["NLINK_FIXED_STEP", "NLINK_METRIC_NAMES", "NLINK_PER_JOINT", "build_nlink_ensemble",
           "simulate_nlink_ensemble", "nlink_metrics", "fused_nlink_derivatives",
           "fused_applies"]

#: Default fixed step [s] of n-link ensembles (RK3).
NLINK_FIXED_STEP = 1e-4

#: Per-sample metrics (N,) of :func:`simulate_nlink_ensemble`: over joints the largest
#: (``reaching_time``: the last joint's; ``tv_u``, ``rms_e1``: over all joints), and for
#: :data:`NLINK_PER_JOINT` per joint (N, n) under the same name + ``_per_joint``.
#: ``V_rise_after_reaching``: from the last joint's reaching time; ``left_layer_after_reaching``:
#: 1.0 if some joint's |sigma_j| > delta_j at a log time after its reaching time, else 0.0
#: (both NaN while a joint has not reached); ``reaching_violation``: the largest of
#: max(0, sigma_j sigma_j' + eps_j |sigma_j|) at the log times with |sigma_j| > delta_j
#: (:func:`~flexjoint_drake.ensemble.reaching_violation`; 0 when the reaching condition
#: held; sigma' measured along the loop, :class:`~flexjoint_drake.ensemble.LoopRates`).
NLINK_METRIC_NAMES = ("max_abs_e1", "max_abs_e1_last_second", "rms_e1", "max_abs_u", "tv_u",
                      "reaching_time", "V_rise_after_reaching", "left_layer_after_reaching",
                      "reaching_violation")

#: The metrics also given per joint (``<name>_per_joint``, (N, n)).
NLINK_PER_JOINT = ("max_abs_e1", "max_abs_u", "reaching_time", "reaching_violation")


def _arms(config: NLinkConfig, arms) -> ArmParameters:
    reg = config.nominal_arm.rigid.regressor_model
    if isinstance(arms, ArmParameters):
        return arms
    try:
        return ArmParameters.of(reg, arms)
    except TypeError:
        raise ConfigError("arms must be an ArmParameters or a sequence of FlexibleArms") from None


def build_nlink_ensemble(config: NLinkConfig, arms, stepper: str = "numpy",
                         backend: Backend | None = None) -> NLinkDiagram:
    """The diagram :func:`simulate_nlink_ensemble` builds for the N ``arms`` (an
    :class:`.ArmParameters` or a sequence of FlexibleArms; ``config.true_arm`` is not used).

    Pass it back as ``system=`` to simulate other arms of the same count without building
    again. ``stepper="simulator"`` adds the log sinks that stepper reads.
    """
    if not isinstance(config, NLinkConfig):
        raise ConfigError(f"config must be an NLinkConfig, got {type(config).__name__}")
    opts = config.simulation
    return build_nlink_diagram(_arms(config, arms), config.nominal_arm, box=config.box,
                               gains=config.gains, trajectories=config.trajectories,
                               disturbances=config.disturbances, theta_hat0=config.theta_hat0,
                               log_period=opts.log_period if stepper == "simulator" else None,
                               backend=backend, detect_reaching=False)


#: The law objects (plant, estimator, reference, monitor) :func:`fused_nlink_derivatives`
#: runs: Cases 1, 2 and Case 3.
_FUSED_LAWS = ((NLinkPlantLaw, NLinkEstimatorLaw, NLinkReferenceLaw, NLinkMonitorLaw),
               (NLinkPlantLaw, Case3EstimatorLaw, Case3ReferenceLaw, Case3MonitorLaw))

#: What :func:`fused_nlink_derivatives` needs (its ValueError's, and simulate_nlink_ensemble's).
_FUSED_NEEDS = ("an ensemble (N > 1) of Case 1, 2 or 3 whose controller runs kernels without a "
                "reaching witness")


def fused_applies(system: NLinkDiagram) -> bool:
    """Whether :func:`fused_nlink_derivatives` describes ``system``: an ensemble (N > 1) of
    Case 1, 2 or 3 (their plant, estimator, reference and monitor laws), float, whose
    controller runs kernels and has no reaching witness."""
    impls = [getattr(s, "_impl", None) for s in (system.plant, system.estimator,
                                                  system.reference, system.monitor)]
    c = system.controller
    return (system.batch_size > 1 and c.backend.kernels and not c.detect_reaching
            and any(all(isinstance(i, k) for i, k in zip(impls, laws)) for laws in _FUSED_LAWS))


#: What the compiled steps need besides the fused route (compiled_steps_apply).
_STEPS_NEED = ("the plant, estimator and reference laws compiled to C (a C compiler; not on "
               "CasADi's virtual machine; Cases 1, 2 the monitor's too, and at most 7 joints "
               "with a dead zone; Case 3 with a per-configuration D1_hat certificate the "
               "regressor's mass_bias too)")


def compiled_steps_apply(system: NLinkDiagram) -> bool:
    """Whether :mod:`.loop_kernel` steps ``system`` (with :func:`fused_applies`): Case 1, 2 or
    3 and its laws compiled to C (:func:`.loop_kernel.loop_applies`)."""
    impls = [s._impl for s in (system.plant, system.estimator, system.reference,
                               system.monitor)]
    if not any(all(isinstance(i, k) for i, k in zip(impls, laws)) for laws in _FUSED_LAWS):
        return False
    plant, est, ref, mon = impls
    return loop_applies(plant, est, ref, mon, est.dead_zone > 0.0)


def fused_nlink_derivatives(system: NLinkDiagram, context, compiled_steps: bool = True):
    """``derivatives(t, x, out)`` of an n-link ensemble (Case 1, 2 or 3) without its ports:
    the time derivatives ``EvalTimeDerivatives`` gives at (t, x), the numpy stepper's
    ``fused`` factory (:func:`~flexjoint_drake.ensemble.advance_numpy`).

    Each evaluation calls, in the order the diagram's wires
    (:data:`~flexjoint_drake.diagram.WIRES`) make them depend on each other, the methods
    that the systems' port calcs themselves call, on the same values:

        q1d(t), d(t), d_bound (the sources' ``fused_calcs``);
        measurement rows (:meth:`.NLinkPlantLaw.measurement_rows`: the compiled law) ->
        adaptation flags (:meth:`.NLinkEstimatorLaw.flags` on its ``tracking``, with a dead
        zone) -> theta_hat' rows (``rate_rows``) -> the theta_hat port (``theta_port``) ->
        zd (:meth:`.NLinkReferenceLaw.zd_port`, then its certificate ``check``) -> the
        sliding port (the controller's ``fused_law``: its compiled kernel) -> the plant's
        and the estimator's ``time_derivatives`` with their frozen-sample masks;

    in Case 3 the estimator's step is instead its D1^ certificate ``check`` (the
    per-configuration :class:`~.d1_certificate.RuntimeCheck`, where the builder set one) ->
    its ``rate_rows`` (the compiled law and the projection's kernel) -> ``theta_port``, and
    the reference's :meth:`.Case3ReferenceLaw.zd_port` has no adaptation flags (the dead
    zone is inside the law),

    so the derivatives are bitwise the ports' (tests/test_nlink_fused_ensemble.py), without
    Drake's port evaluations and caches and the port-layout copies between the calcs.
    ``compiled_steps`` (where :func:`.loop_kernel.loop_applies`): ``steps`` (Cases 1, 2 also
    ``signals`` and ``sigma_rate``) are compiled calls of the laws' C code instead
    (:func:`.loop_kernel.loop_calls`, Case 3 :func:`.loop_kernel.loop_calls3`), the same
    values.
    ``derivatives.signals(t, x, e1, sigma, u, V)``: the logged probes (e1, sigma, u: N n
    each, V: N, the monitor's ``lyapunov``); ``derivatives.sigma_rate(t, x, s1, s2)``: sigma'
    as :class:`~flexjoint_drake.ensemble.LoopRates` measures it. The parameters and masks
    are read once: call again after samples are frozen. Raises ValueError where
    :func:`fused_applies` is False.
    """
    if not fused_applies(system):
        raise ValueError(f"fused n-link derivatives need {_FUSED_NEEDS}")
    leaves, (px, ex) = state_parts(system.diagram)
    if [id(s) for s in leaves] != [id(system.plant), id(system.estimator)]:
        raise ValueError("fused derivatives: the diagram's state is not [plant, estimator]")
    plant, est, ref, mon = (s._impl for s in (system.plant, system.estimator, system.reference,
                                              system.monitor))

    def own(s):
        return s.GetMyContextFromRoot(context)

    def values(law):
        return own(law.system).get_numeric_parameter(law._p).get_value().copy()

    N, n = system.batch_size, system.n
    W = N * n
    p_values, e_values, r_values, m_values = (values(x) for x in (plant, est, ref, mon))
    p_rows = plant._params.rows(p_values)
    p_mask, e_mask = plant.state_mask(own(system.plant)), est.state_mask(own(system.estimator))
    sliding = system.controller.fused_law(own(system.controller))
    q1d = system.trajectory.fused_calcs()["q1d"]
    sources = system.disturbance.fused_calcs(own(system.disturbance))
    d_bound, d, qd = np.empty(W), np.empty(W), np.empty(5 * n)
    sources["d_bound"](d_bound)
    theta, zd, sl = np.empty(ref._thetas.size), np.empty(4 * W), np.empty(6 * W)

    if isinstance(est, Case3EstimatorLaw):
        def estimate(t, x, meas_rows, meas):
            """Case 3: the D1^ certificate, the theta_hat port, zd; no tracking_error port."""
            est.check(meas, e_values, t)
            est.theta_port(x[ex], est.rate_rows(meas_rows, qd, e_values, x[ex]), theta)
            ref.zd_port(meas_rows, qd, ref._thetas.rows(theta), r_values, zd)
    else:
        adapting = np.ones(N)
        dead_zone = e_values[-1] > 0.0

        def estimate(t, x, meas_rows, meas):
            """Cases 1, 2: the flags, the theta_hat port, zd; the tracking_error port read
            for the flags (a dead zone) or None."""
            tracking = est.tracking(meas, qd, e_values) if dead_zone else None
            flags = est.flags(lambda: tracking, e_values) if dead_zone else adapting
            est.theta_port(x[ex], est.rate_rows(meas_rows, qd, e_values, lambda: flags), theta)
            ref.zd_port(meas_rows, qd, ref._thetas.rows(theta), flags, r_values, zd)
            return tracking

    def loop(t, x):
        """The calcs at (t, x) up to the sliding port (into ``sl``); (measurement rows, the
        measurement port, the tracking_error port or None)."""
        q1d(t, qd)
        meas_rows = plant.measurement_rows(plant._states.rows(x[px]), p_rows)
        meas = plant._measurements.vector(meas_rows)
        tracking = estimate(t, x, meas_rows, meas)
        ref.check(zd, meas_rows, r_values, t)
        sliding(meas, zd, d_bound, sl)
        return meas_rows, meas, tracking

    def derivatives(t, x, out):
        _, meas, _ = loop(t, x)
        sources["d"](t, d)
        out[px] = plant.time_derivatives(meas, p_values, sl[5 * W:], d, p_mask)
        out[ex] = est.time_derivatives(theta, e_mask)
        return out

    def signals(t, x, e1, sigma, u, V):
        """The logged probes at (t, x), as the ports give them: e1 (the estimator's
        tracking_error[:N n]), sigma and u (the controller's sliding, blocks 0 and 5) and V
        (the monitor's lyapunov[:N])."""
        _, meas, tracking = loop(t, x)
        if tracking is None:
            tracking = est.tracking(meas, qd, e_values)
        e1[:], sigma[:], u[:] = tracking[:W], sl[:W], sl[5 * W:]
        V[:] = mon.lyapunov([meas, tracking, theta, sl, p_values], m_values)[:N]

    xdot = np.empty(px.stop - px.start + ex.stop - ex.start)

    def sigma_rate(t, x, s1, s2):
        """[sigma' (N n)] at (t, x): LoopRates' difference along (t + s, x + s x'), s = 0, s1,
        s2, with x' the loop's own derivatives (the ports' route's values and operations)."""
        derivatives(t, x, xdot)
        vals = []
        for s in (0.0, s1, s2):
            if s == 0.0:
                loop(t, x)           # s = 0: at x itself, as the ports read it
            else:
                loop(t + s, x + s * xdot)
            vals.append(sl[:W].copy())
        a, b, c = vals
        return [(4.0 * b - 3.0 * a - c) / (2.0 * s1)]

    derivatives.signals = signals
    derivatives.sigma_rate = sigma_rate
    case3 = isinstance(est, Case3EstimatorLaw)
    if compiled_steps and loop_applies(plant, est, ref, mon, not case3 and dead_zone):
        # The laws compiled to C: the steps between guard events (Cases 1, 2: also the logs
        # and sigma') in compiled calls of the same laws (loop_kernel.py; bitwise these)
        par, saturate = system.controller.fused_joint_parameters(own(system.controller))
        if case3:
            calls = loop_calls3(plant, est, ref, par, saturate, N, p_rows, e_values, r_values,
                                p_mask, e_mask, d_bound, q1d, sources["d"], STEP_CHUNK)
        else:
            calls = loop_calls(plant, est, ref, mon, par, saturate, N, p_rows, e_values,
                               r_values, m_values, p_mask, e_mask, d_bound, q1d, sources["d"],
                               STEP_CHUNK, signals, sigma_rate)
        for name, call in calls.items():
            setattr(derivatives, name, call)
    return derivatives


def simulate_nlink_ensemble(config: NLinkConfig, arms, *, fixed_step: float | None = None,
                            integrator: str = "runge_kutta3", system: NLinkDiagram | None = None,
                            stepper: str | None = None, backend: Backend | None = None,
                            fused: bool | None = None,
                            compiled_steps: bool | None = None) -> EnsembleResult:
    """Simulate one closed loop per arm of ``arms``, all in one diagram (fixed step).

    ``config`` supplies everything but the true arms (nominal arm, gains, box, start,
    trajectories, disturbances, t_final, log period, divergence bounds); ``arms``: an
    :class:`.ArmParameters` of N arms or a sequence of FlexibleArms. ``fixed_step``
    [s]: default ``config.simulation.fixed_step`` or :data:`NLINK_FIXED_STEP`.
    ``stepper``: ``"numpy"`` (default for RK3) or ``"simulator"`` (Drake's Simulator
    with log sinks; bitwise the same). ``system``: a diagram from
    :func:`build_nlink_ensemble` for the same config, count and stepper, reused.
    ``fused``: the numpy stepper evaluates the derivatives with
    :func:`fused_nlink_derivatives` (bitwise the same, without the ports' cost); None:
    wherever it applies (:func:`fused_applies`: more than one arm, kernels, no reaching
    witness), True: required (an error where it does not apply), False: through the ports.
    ``compiled_steps``: the fused route's steps (Cases 1, 2: and logs and sigma') in compiled
    calls of the laws' C code (:mod:`.loop_kernel`, bitwise the same); None: where they apply
    (:func:`compiled_steps_apply`: the laws compiled to C), True: required,
    False: one fused evaluation per stage. ``extra`` records ``fused`` and ``compiled_steps``.

    Returns an :class:`~flexjoint_drake.ensemble.EnsembleResult`: ``metrics``
    (:data:`NLINK_METRIC_NAMES`, (N,) each, and ``<name>_per_joint`` (N, n)),
    ``diverged``, ``divergence_time``, ``divergence_reason``, the log times ``t`` and
    ``e1`` of shape (N, len(t), n) (NaN after a divergence); ``plants`` is ``arms``.
    """
    arms = _arms(config, arms)
    N = arms.batch_size
    opts = config.simulation
    h = fixed_step or opts.fixed_step or NLINK_FIXED_STEP
    sim_opts = opts.replace(fixed_step=h, integrator=integrator)
    stepper = default_stepper(integrator, stepper)
    if system is None:
        system = build_nlink_ensemble(config, arms, stepper, backend)
    elif system.batch_size != N:
        raise ValueError(f"system was built for {system.batch_size} arms, got {N}")
    if stepper == "simulator" and not system.logs:
        raise ValueError("system has no log sinks (built for the numpy stepper); build it "
                         "with stepper='simulator'")
    n = system.n
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                *arms.law_arguments())
    start = config.initial_state()
    system.set_initial_state(context, **start)

    def restart(bad):
        system.set_initial_state(context, **dict(start, on_surface=False), samples=bad)

    W = N * n
    rates = LoopRates(system, [(system.controller, "sliding", 0, W)], opts.log_period)  # sigma'
    applies = stepper == "numpy" and fused_applies(system)
    if fused and not applies:
        raise ValueError(f"fused derivatives need the numpy stepper and {_FUSED_NEEDS}")
    stepped = applies and fused is not False and compiled_steps_apply(system)
    if compiled_steps and not stepped:
        raise ValueError("compiled steps need the fused derivatives (the numpy stepper and "
                         f"{_FUSED_NEEDS}) and {_STEPS_NEED}")
    stepped = stepped and compiled_steps is not False
    if stepper == "numpy":
        probes = [(system.estimator, "tracking_error", 0, W), (system.controller, "sliding", 0, W),
                  (system.controller, "sliding", 5, W), (system.monitor, "lyapunov", 0, N)]
        div_t, reasons, steps, wall, t, (e1, sigma, u, V) = advance_numpy(
            system, context, sim_opts, probes, restart, rates,
            functools.partial(fused_nlink_derivatives, compiled_steps=stepped)
            if applies and fused is not False else None)
    else:
        div_t, reasons, steps, wall = advance_ensemble(system, context, sim_opts,
                                                       config.gains.switching, restart, rates)
        t, tracking = logged_signal(system, context, "tracking_error")
        _, sliding = logged_signal(system, context, "sliding")
        _, lyap = logged_signal(system, context, "lyapunov")
        e1, sigma, u, V = tracking[:W], sliding[:W], sliding[5 * W:6 * W], lyap[:N]
    sigma_dot = rates.signals(t)[0]
    # (W, T) -> (N, T, n): sample s, joint j at row s n + j
    e1, sigma, sigma_dot, u = (np.ascontiguousarray(x.reshape(N, n, -1).transpose(0, 2, 1))
                               for x in (e1, sigma, sigma_dot, u))
    joints = system.controller.joints
    delta, eps = (np.broadcast_to(np.asarray(joints[k], float), (n,)) for k in ("delta", "eps"))
    metrics = nlink_metrics(t, e1, sigma, u, V, div_t, opts.t_final, delta, sigma_dot, eps)
    e1 = np.where((t[None, :] > div_t[:, None])[..., None], np.nan, e1)
    return EnsembleResult(plants=arms, metrics=metrics, diverged=~np.isnan(div_t),
                          divergence_time=div_t, divergence_reason=reasons, t=t, e1=e1,
                          steps=steps, wall_time=wall,
                          extra={"fixed_step": h, "integrator": integrator, "stepper": stepper,
                                 "n": n, "case": int(config.gains.case), "delta": delta.copy(),
                                 "fused": bool(applies and fused is not False),
                                 "compiled_steps": bool(stepped),
                                 "boundary_layer": None if system.layer_choice is None
                                 else system.layer_choice.to_dict()})


def nlink_metrics(t, e1, sigma, u, V, div_t, t_final: float, delta, sigma_dot=None,
                  eps=None) -> dict:
    """Per-sample metrics of n-link logs (see :data:`NLINK_METRIC_NAMES`).

    ``e1``, ``sigma``, ``u``, ``sigma_dot`` (sigma' at the log times): (N, T, n); ``V``:
    (N, T); ``div_t``: (N,) (NaN: none); ``delta``, ``eps``: (n,) the boundary layers and
    reaching margins (``sigma_dot`` or ``eps`` None: reaching_violation NaN). Only the
    samples logged up to a divergence count.
    """
    N, _, n = e1.shape
    out = {name: np.full(N, np.nan) for name in NLINK_METRIC_NAMES}
    per = {name: np.full((N, n), np.nan) for name in NLINK_PER_JOINT}
    for i in range(N):
        valid = t <= div_t[i] if np.isfinite(div_t[i]) else np.ones(len(t), bool)
        ti, ei, si, ui = t[valid], e1[i, valid], sigma[i, valid], u[i, valid]
        if len(ti) == 0:
            continue
        per["max_abs_e1"][i] = np.max(np.abs(ei), axis=0)
        per["max_abs_u"][i] = np.max(np.abs(ui), axis=0)
        out["max_abs_e1"][i] = per["max_abs_e1"][i].max()
        out["max_abs_u"][i] = per["max_abs_u"][i].max()
        last = ti >= t_final - 1.0
        out["max_abs_e1_last_second"][i] = np.max(np.abs(ei[last])) if np.any(last) else np.nan
        out["rms_e1"][i] = math.sqrt(float(np.mean(ei * ei)))
        out["tv_u"][i] = float(np.sum(np.abs(np.diff(ui, axis=0))))
        reach = np.array([reaching_time_from_log(ti, si[:, j], delta[j]) for j in range(n)])
        per["reaching_time"][i] = reach
        if sigma_dot is not None and eps is not None:
            per["reaching_violation"][i] = reaching_violation(si, sigma_dot[i, valid], delta, eps)
            out["reaching_violation"][i] = per["reaching_violation"][i].max()
        if np.all(np.isfinite(reach)):
            out["reaching_time"][i] = reach.max()
            out["V_rise_after_reaching"][i] = rise_after(ti, V[i, valid], reach.max())
            left = [np.any(np.abs(si[ti > reach[j], j]) > delta[j]) for j in range(n)]
            out["left_layer_after_reaching"][i] = float(any(left))
    out.update({f"{name}_per_joint": value for name, value in per.items()})
    return out
