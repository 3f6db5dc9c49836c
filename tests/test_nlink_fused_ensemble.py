"""The fused n-link ensemble derivatives (nlink.ensemble.fused_nlink_derivatives): bitwise the
ports' derivatives, logged signals and rates at single evaluations, and bitwise the ports'
runs (e1, metrics, divergence) for Cases 1 and 2, with and without a dead zone, with a
disturbance, for sampled arms, in any batch, with a sample that diverges; where it does not
apply (Case 3, one arm) the ports are used."""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake.config import DisturbanceConfig, DivergenceBounds, SimulationOptions
from flexjoint_drake.ensemble import LoopRates, state_parts
from flexjoint_drake.nlink import NLinkConfig, NLinkGains, craig
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import (build_nlink_ensemble, fused_applies,
                                            fused_nlink_derivatives, simulate_nlink_ensemble)
from flexjoint_drake.nlink.uncertainty import Uncertainty, sample_arms
from flexjoint_drake.rigid import FlexibleArm

from conftest import planar_two_link_arms

#: Inside the planar 2-link tests' box (+/-3 % base parameters, J +/-5 %, k +/-10 %).
U = Uncertainty(mass=0.01, inertia=0.01, J=0.02, K=0.05)
DISTURBANCE = [DisturbanceConfig(amplitude=0.3, frequency=7.0, phase=0.2, offset=0.1),
               DisturbanceConfig(amplitude=0.2, frequency=3.0)]
#: Remark 2's radius for these gains is ~1e-3; a radius this size puts the samples' errors
#: inside the dead zone for part of the run (the flags switch; checked below).
DEAD_ZONE = 0.02
#: Fixed step [s]: the sampled arms with the lighter motors diverge at 1 ms (the boundary
#: layer's pole times h at the edge of RK3's stability interval); 0.5 ms is stable.
H = 5e-4


@pytest.fixture(scope="module")
def arms():
    return planar_two_link_arms()


def _config(arms, case, dead_zone=0.0, disturbed=True, t_final=0.3, **sim):
    nominal, true, box = arms
    if case == 1:
        true = FlexibleArm(true.rigid, J=true.J, K=nominal.K)       # Case 1: K known
    return NLinkConfig(true_arm=true, nominal_arm=nominal, box=box,
                       gains=NLinkGains(case=case, dead_zone=dead_zone),
                       disturbances=DISTURBANCE if disturbed else None,
                       simulation=SimulationOptions(t_final=t_final, log_period=0.01,
                                                    fixed_step=H, **sim))


def _sampled(config, N, first=0):
    drawn, _, _ = sample_arms(config.nominal_arm, U, config.gains.case, range(first, first + N))
    return drawn


def _subset(arms: ArmParameters, idx):
    return ArmParameters(arms.theta_r[idx], arms.J[idx], arms.K[idx])


def _same_result(a, b):
    assert np.array_equal(a.t, b.t)
    assert np.array_equal(a.e1, b.e1, equal_nan=True)
    assert a.metrics.keys() == b.metrics.keys()
    for name in a.metrics:
        assert np.array_equal(a.metrics[name], b.metrics[name], equal_nan=True), name
    assert np.array_equal(a.divergence_time, b.divergence_time, equal_nan=True)
    assert a.divergence_reason == b.divergence_reason
    assert a.steps == b.steps


@pytest.mark.parametrize("case", [1, 2])
def test_fused_evaluations_equal_the_ports(arms, case):
    """At random states (some samples inside the dead zone, one frozen): the derivatives, the
    logged probes and sigma' of the fused evaluation are bitwise the ports'."""
    config = _config(arms, case, dead_zone=DEAD_ZONE)
    N = 6
    system = build_nlink_ensemble(config, _sampled(config, N))
    assert fused_applies(system)
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                *_sampled(config, N).law_arguments())
    system.set_initial_state(context, **config.initial_state())
    system.plant.freeze(system.plant.GetMyMutableContextFromRoot(context), [4])
    system.estimator.freeze(system.estimator.GetMyMutableContextFromRoot(context), [4])
    leaves, parts = state_parts(system.diagram)
    x0 = context.get_continuous_state_vector().CopyToVector()
    fused = fused_nlink_derivatives(system, context)
    rng = np.random.default_rng(case)
    n, W = system.n, N * system.n
    flags_seen = set()
    for k in range(4):
        t = 0.25 * k + 0.05
        x = x0 + 0.01 * rng.standard_normal(x0.shape) * (k > 0)
        context.SetTime(t)
        context.SetContinuousState(x)
        ports = np.concatenate([s.EvalTimeDerivatives(s.GetMyContextFromRoot(context))
                                .CopyToVector() for s in leaves])
        assert np.array_equal(fused(t, x, np.empty_like(x)), ports)
        flags_seen.update(system.estimator.GetOutputPort("adaptation").Eval(
            system.estimator.GetMyContextFromRoot(context)).tolist())
        got = [np.empty(W), np.empty(W), np.empty(W), np.empty(N)]
        fused.signals(t, x, *got)

        def port(sub, name):
            return sub.GetOutputPort(name).Eval(sub.GetMyContextFromRoot(context))
        sliding = port(system.controller, "sliding")
        want = [port(system.estimator, "tracking_error")[:W], sliding[:W], sliding[5 * W:],
                port(system.monitor, "lyapunov")[:N]]
        for g, w in zip(got, want):
            assert np.array_equal(g, w)
        probes = [(system.controller, "sliding", 0, W)]
        by_ports, by_fused = (LoopRates(system, probes, 0.01) for _ in range(2))
        by_ports.record(context, ports)
        by_fused.record(context, rates=fused.sigma_rate)
        assert np.array_equal(by_ports.signals([t])[0], by_fused.signals([t])[0])
    assert flags_seen == {0.0, 1.0}           # the dead zone is met by some samples, not all
    assert n == 2


@pytest.mark.parametrize("case,dead_zone,disturbed", [(1, 0.0, True), (1, DEAD_ZONE, False),
                                                      (2, 0.0, True), (2, DEAD_ZONE, True)])
def test_fused_runs_equal_the_port_runs(arms, case, dead_zone, disturbed):
    """Whole runs of sampled arms: e1, every metric, the divergence report and the steps are
    the same with the fused derivatives (the default) as through the ports."""
    config = _config(arms, case, dead_zone, disturbed)
    batch = _sampled(config, 4, first=10 * case)
    fused = simulate_nlink_ensemble(config, batch)
    ports = simulate_nlink_ensemble(config, batch, fused=False)
    assert fused.extra["fused"] and not ports.extra["fused"]
    assert not fused.diverged.any(), fused.divergence_reason
    _same_result(fused, ports)


@pytest.mark.parametrize("case", [1, 2])
def test_fused_sample_is_the_same_in_any_batch(arms, case):
    """A sample's trajectory does not depend on its batch with the fused derivatives: alone
    (one arm: the ports), in a batch of 5, in a pair in another order."""
    config = _config(arms, case, DEAD_ZONE)
    batch = _sampled(config, 5, first=3)
    full = simulate_nlink_ensemble(config, batch)
    alone = simulate_nlink_ensemble(config, batch.sample(2))
    pair = simulate_nlink_ensemble(config, _subset(batch, [4, 2]))
    assert full.extra["fused"] and pair.extra["fused"] and not alone.extra["fused"]
    assert np.array_equal(alone.e1[0], full.e1[2])
    assert np.array_equal(pair.e1[1], full.e1[2]) and np.array_equal(pair.e1[0], full.e1[4])
    for name in full.metrics:
        assert np.array_equal(alone.metrics[name][0], full.metrics[name][2], equal_nan=True)


@pytest.mark.parametrize("case", [1, 2])
def test_a_diverging_sample_is_frozen_and_reported_the_same(arms, case):
    """One sample with a tiny motor inertia diverges: frozen at the same time with the same
    reason on both routes, the others' trajectories unchanged (bitwise) and equal to a batch
    without it."""
    config = _config(arms, case, t_final=0.3, divergence=DivergenceBounds(velocity=1e3))
    batch = _sampled(config, 3, first=20)
    J = batch.J.copy()
    J[1] *= 1e-3                    # the fast pole (J0/J) k_s / delta * h leaves RK3's region
    bad = ArmParameters(batch.theta_r, J, batch.K)
    fused = simulate_nlink_ensemble(config, bad)
    ports = simulate_nlink_ensemble(config, bad, fused=False)
    assert fused.diverged.tolist() == [False, True, False]
    assert "exceeds the bound" in fused.divergence_reason[1]
    _same_result(fused, ports)
    good = simulate_nlink_ensemble(config, _subset(bad, [0, 2]))
    assert np.array_equal(good.e1, fused.e1[[0, 2]])


def test_a_step_too_long_diverges_the_same_on_both_routes(arms):
    """A fixed step beyond RK3's stability for the boundary layer's pole (1.5 ms): every
    sample diverges, one after another (each frozen while the others go on), at the same
    times and with the same reasons on both routes."""
    config = _config(arms, 2, t_final=0.3)
    batch = _sampled(config, 3, first=30)
    fused = simulate_nlink_ensemble(config, batch, fixed_step=1.5e-3)
    ports = simulate_nlink_ensemble(config, batch, fixed_step=1.5e-3, fused=False)
    assert fused.diverged.all() and len(set(fused.divergence_time)) == 3
    _same_result(fused, ports)


def test_fused_applies_to_cases_1_2_ensembles_only(arms):
    """Case 3 and a single arm keep the ports (the default); asking for fused there is an error."""
    nominal, true, _ = arms
    box3 = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, np.asarray(nominal.K, float),
                                 theta_rel=0.02, J_rel=0.05, k_rel=0.05)
    config3 = NLinkConfig(true_arm=true, nominal_arm=nominal, box=box3, gains=NLinkGains(case=3),
                          simulation=SimulationOptions(t_final=0.02, log_period=0.01,
                                                       fixed_step=5e-4))
    res = simulate_nlink_ensemble(config3, [true, true])
    assert not res.extra["fused"]
    with pytest.raises(ValueError, match="Case 1 or 2"):
        simulate_nlink_ensemble(config3, [true, true], fused=True)
    config2 = _config(arms, 2, t_final=0.02)
    with pytest.raises(ValueError, match="Case 1 or 2"):
        simulate_nlink_ensemble(config2, [true], fused=True)
    with pytest.raises(ValueError, match="Case 1 or 2"):
        simulate_nlink_ensemble(config2, [true, true], fused=True, stepper="simulator")
