"""The numpy stepper's fused derivative evaluation (ensemble.fused_derivatives) against the ports.

The fused evaluation calls each system's own kernels (``fused_calcs``) on arrays in the
order of the diagram's wires, instead of evaluating the ports through Drake. It must
give the very numbers ``EvalTimeDerivatives`` gives: the checks are bitwise (any
difference means the fused order or a bound parameter has drifted from the diagram).
"""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake import (Backend, DisturbanceConfig, DivergenceBounds, Gains,
                             KwanYeungConfig, PlantParameters, SimulationOptions, TrajectoryConfig)
from flexjoint_drake.ensemble import (METRIC_NAMES, LoopRates, build_ensemble_system, freeze,
                                      fused_derivatives, simulate_ensemble)
from flexjoint_drake.study import StudySpec, Uniform

from test_ensemble_kernels import N, PLANTS   # the 7 sampled plants of the kernel tests

pytest.importorskip("numba")

CASES = {
    "paper": KwanYeungConfig(),
    # ideal signum switching, a dead zone holding some samples (Remark 2), a disturbance
    # with an offset and phase, a sinusoidal reference
    "sign_dead_zone": KwanYeungConfig(
        gains=Gains(switching="sign", dead_zone=0.27),
        disturbance=DisturbanceConfig(amplitude=0.3, frequency=2.0, phase=0.4, offset=0.1),
        trajectory=TrajectoryConfig(kind="sinusoid", amplitude=0.5, frequency=1.5)),
}


def _context(cfg, t=0.3, seed=0):
    system = build_ensemble_system(cfg, PLANTS, backend=Backend("numpy", kernels=True))
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context), PLANTS)
    rng = np.random.default_rng(seed)
    x = np.array([0.3, 0.5, 0.4, 0.2])[:, None] + rng.normal(0.0, 0.05, (4, N))
    theta = np.array([0.2, 2.0])[:, None] + rng.normal(0.0, 0.1, (2, N))
    context.SetTime(t)
    system.plant.GetMyMutableContextFromRoot(context).SetContinuousState(x.ravel())
    system.estimator.GetMyMutableContextFromRoot(context).SetContinuousState(theta.ravel())
    return system, context


@pytest.mark.parametrize("case", CASES)
def test_fused_derivatives_equal_the_ports(case):
    """At a perturbed state, before and after freezing two samples: bitwise equal."""
    system, context = _context(CASES[case])
    for frozen in ([], [1, 4]):
        if frozen:
            freeze(system, context, frozen)
        expected = system.diagram.EvalTimeDerivatives(context).CopyToVector()
        x = context.get_continuous_state_vector().CopyToVector()
        got = fused_derivatives(system, context)(context.get_time(), x, np.full_like(x, np.nan))
        assert np.array_equal(got, expected), frozen
        if frozen:  # the frozen samples' derivatives are masked off, the others' are not
            blocks = got.reshape(6, N)
            assert not blocks[:, frozen].any() and blocks[:, 0].any()
    if case == "sign_dead_zone":   # the dead zone holds some samples and not others
        rates = got.reshape(6, N)[4:]
        assert 0 < np.count_nonzero(rates[0] == 0.0) < N
    # sigma' along the loop (LoopRates) from the ports, on a clone, and from the one compiled
    # pass (derivatives.sigma_rate); and the logged signals (e1, sigma, u, V) from the ports
    # and from derivatives.signals: bitwise
    probes = [(system.controller, "sliding", 0, N)]
    by_ports, fused = LoopRates(system, probes, 0.01), LoopRates(system, probes, 0.01)
    by_ports.record(context)
    derivs = fused_derivatives(system, context)
    fused.record(context, rates=derivs.sigma_rate)
    t = np.array([context.get_time()])
    assert np.array_equal(by_ports.signals(t)[0], fused.signals(t)[0])
    assert np.isfinite(fused.signals(t)[0]).all()
    logged = [np.empty(N) for _ in range(4)]
    derivs.signals(context.get_time(), x, *logged)
    ports = [(system.estimator, "tracking_error", 0), (system.controller, "sliding", 0),
             (system.controller, "sliding", 5), (system.monitor, "lyapunov", 0)]
    for (sub, name, block), value in zip(ports, logged):
        port = sub.GetOutputPort(name).Eval(sub.GetMyContextFromRoot(context))
        assert np.array_equal(port[block * N:(block + 1) * N], value), name


@pytest.mark.parametrize("case", ["paper_divergences", "sign_dead_zone"])
def test_fused_run_equals_port_run(case):
    """Whole ensemble runs, fused and through the ports: the same trajectories, metrics,
    divergence times and reasons, bitwise; the first case has samples that diverge and are
    frozen mid-run (the fused evaluation is rebuilt with their masks)."""
    if case == "paper_divergences":
        spec = StudySpec(samples=12, seed=5, distributions={"I": Uniform(0.05, 1.1)},
                         allow_outside_box=True, base=KwanYeungConfig(simulation=SimulationOptions(
                             t_final=2.0, divergence=DivergenceBounds(theta_hat=6.1))))
        cfg, plants = spec.base, [PlantParameters(**spec.sample_parameters(i)) for i in range(12)]
    else:
        cfg = CASES[case].replace(simulation=SimulationOptions(t_final=1.0))
        plants = PLANTS
    b = simulate_ensemble(cfg, plants, fused=False)
    # fused in one thread, and in 5 threads (blocks of 2-3 samples, unequal)
    for a in (simulate_ensemble(cfg, plants, fused=True, threads=k) for k in (1, 5)):
        assert np.array_equal(a.t, b.t) and np.array_equal(a.e1, b.e1, equal_nan=True)
        assert np.array_equal(a.divergence_time, b.divergence_time, equal_nan=True)
        assert a.divergence_reason == b.divergence_reason and a.steps == b.steps
        for m in METRIC_NAMES:
            assert np.array_equal(a.metrics[m], b.metrics[m], equal_nan=True), m
    if case == "paper_divergences":   # the case exercises freezing: some, not all, diverge
        assert 0 < a.diverged.sum() < len(plants)


@pytest.mark.parametrize("threads", [1, 3])
def test_fused_steps_stop_where_a_state_leaves_its_bound(threads):
    """derivatives.steps: several RK3 steps in one compiled call equal the same steps taken
    one evaluation at a time (the numpy stepper's stages and sums, the ports' derivatives),
    bitwise; a call stops after the first step at which a state is out of its bound, in
    every thread's block of samples (3 threads: the other blocks redo the chunk up to it)."""
    from flexjoint_drake.ensemble import _rk3_stage2, _rk3_stage3, _rk3_step

    system, context = _context(CASES["sign_dead_zone"])
    t0, x0 = context.get_time(), context.get_continuous_state_vector().CopyToVector()
    h = 2e-3
    plan = [(t0 + j * h, h) for j in range(6)]
    by_step = [x0]
    for t, hj in plan:   # one evaluation at a time, as the stepper's per-stage loop
        x = by_step[-1]

        def f(tt, xx):
            context.SetTime(tt)
            context.SetContinuousState(xx)
            return system.diagram.EvalTimeDerivatives(context).CopyToVector()

        k1 = f(t, x)
        k2 = f(t + hj / 2, _rk3_stage2(x, k1, hj / 2, None, False))
        k3 = f(t + hj, _rk3_stage3(x, k1, k2, -hj, 2 * hj, None, False))
        by_step.append(_rk3_step(x, k1, k2, k3, hj / 6.0, 4 * (hj / 6.0), None, False))
    context.SetTime(t0)
    context.SetContinuousState(x0)
    steps = fused_derivatives(system, context, threads=threads).steps
    x = x0.copy()
    assert steps(plan, x, np.full_like(x, np.inf)) == len(plan)
    assert np.array_equal(x, by_step[-1])
    # a bound on sample N - 1's q1' (the last block's) that its value crosses before the
    # chunk's end: the third smallest |q1'| after steps 1..6, exceeded first after `crossed`
    speed = [abs(xs.reshape(6, N)[1, N - 1]) for xs in by_step[1:]]
    B = sorted(speed)[2]
    crossed = 1 + next(j for j, v in enumerate(speed) if v > B)
    assert crossed < len(plan)        # mid-chunk: the other blocks have gone further
    bound = np.full_like(x0, np.inf)
    bound.reshape(6, N)[1, N - 1] = B
    x = x0.copy()
    assert steps(plan, x, bound) == crossed
    assert np.array_equal(x, by_step[crossed])   # every sample stands after that step


def test_fused_refused_where_it_does_not_apply():
    """A single sample, or a backend without kernels: fused=True is an error, not ignored."""
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=0.1))
    with pytest.raises(ValueError, match="more than one sample"):
        simulate_ensemble(cfg, PLANTS[:1], fused=True)
    with pytest.raises(ValueError, match="kernels"):
        simulate_ensemble(cfg, PLANTS, fused=True, backend=Backend("numpy", kernels=False))
    system, context = _context(KwanYeungConfig())
    for bad in (0, 1.5, "2"):     # the thread count names itself and its rule
        with pytest.raises(ValueError, match="threads must be an integer >= 1"):
            fused_derivatives(system, context, threads=bad)
    numpy = build_ensemble_system(KwanYeungConfig(), PLANTS, backend=Backend("numpy", kernels=False))
    with pytest.raises(ValueError, match="kernels"):
        fused_derivatives(numpy, numpy.diagram.CreateDefaultContext())
