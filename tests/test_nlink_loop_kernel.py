"""The compiled steps of n-link ensembles (nlink/loop_kernel.py): the steps between guard
events, the logged signals and sigma' in compiled calls of the laws' own C code. Whole runs
are bitwise the per-evaluation fused route's and the ports' (e1, every metric, divergence
times and reasons, steps) for Cases 1 and 2, with and without a dead zone and a
disturbance, for the one-link arm as n = 1 and the planar 2-link arm, in any batch, with a
sample that diverges, and with the certified F failing mid-run (the same CertificateError
message and time, through the step the kernel hands back); where they do not apply (Case 3,
no compiled laws) the per-evaluation route runs, and asking for them is an error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flexjoint_drake import KwanYeungConfig
from flexjoint_drake.backend import Backend, find_compiler
from flexjoint_drake.config import DivergenceBounds, SimulationOptions
from flexjoint_drake.nlink import NLinkBox, NLinkConfig, certified
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import (build_nlink_ensemble, compiled_steps_apply,
                                            fused_nlink_derivatives, simulate_nlink_ensemble)
from flexjoint_drake.nlink.one_link import one_link_nlink_config
from flexjoint_drake.rigid import FlexibleArm
from flexjoint_drake.rigid.pendulum import one_link_arm

from test_nlink_fused_ensemble import DEAD_ZONE, _config, _sampled, _same_result, _subset
from conftest import planar_two_link_arms

pytestmark = pytest.mark.skipif(find_compiler() is None,
                                reason="the compiled steps call the laws' C code: no C compiler")

@pytest.fixture(scope="module")
def arms():
    return planar_two_link_arms()


#: The three routes of an ensemble run: compiled steps (the default), the per-evaluation fused
#: calls, the diagram's ports.
ROUTES = (dict(), dict(compiled_steps=False), dict(fused=False))


def _three(config, arms, **kw):
    steps, evaluations, ports = (simulate_nlink_ensemble(config, arms, **kw, **r) for r in ROUTES)
    assert steps.extra["compiled_steps"] and not evaluations.extra["compiled_steps"]
    assert evaluations.extra["fused"] and not ports.extra["fused"]
    return steps, evaluations, ports


@pytest.mark.parametrize("case,dead_zone,disturbed", [
    (1, 0.0, True), (1, DEAD_ZONE, False), (2, 0.0, False), (2, DEAD_ZONE, True)])
def test_compiled_steps_equal_the_evaluations_and_the_ports(arms, case, dead_zone, disturbed):
    """Sampled 2-link arms, Cases 1 and 2, with and without a dead zone (the flags switch in
    this run: tests/test_nlink_fused_ensemble.py) and a disturbance: the three routes'
    results are bitwise equal."""
    config = _config(arms, case, dead_zone, disturbed)
    batch = _sampled(config, 4, first=10 * case + 1)
    steps, evaluations, ports = _three(config, batch)
    assert not steps.diverged.any(), steps.divergence_reason
    _same_result(steps, evaluations)
    _same_result(steps, ports)


def test_one_link_as_n1_compiled_steps_equal_the_other_routes():
    """The paper's one-link arm as n = 1 (the pendulum, theta_r = [MgL, I]; the vertex F):
    8 plants of the paper's box for 2 s, the three routes bitwise equal, and equal to the
    one-link closed forms' ensemble to rounding (tests/test_one_link_as_nlink.py bounds that
    difference for single runs)."""
    base = KwanYeungConfig(simulation=SimulationOptions(t_final=2.0))
    rng = np.random.default_rng(4)
    lo, hi = base.box.lower, base.box.upper
    plants = [dataclasses.replace(base.plant, **{k: rng.uniform(getattr(lo, k), getattr(hi, k))
                                                 for k in ("I", "MgL", "J", "k")})
              for _ in range(8)]
    config = one_link_nlink_config(base)
    steps, evaluations, ports = _three(config, [one_link_arm(p) for p in plants],
                                       fixed_step=2e-3)
    _same_result(steps, evaluations)
    _same_result(steps, ports)


@pytest.mark.parametrize("case", [1, 2])
def test_a_compiled_sample_is_the_same_in_any_batch(arms, case):
    """A sample's trajectory does not depend on its batch with the compiled steps: in a
    batch of 5 and in a pair in another order (a single arm runs the ports: equal too)."""
    config = _config(arms, case, DEAD_ZONE)
    batch = _sampled(config, 5, first=3)
    full = simulate_nlink_ensemble(config, batch)
    pair = simulate_nlink_ensemble(config, _subset(batch, [4, 2]))
    alone = simulate_nlink_ensemble(config, batch.sample(2))
    assert full.extra["compiled_steps"] and pair.extra["compiled_steps"]
    assert np.array_equal(pair.e1[1], full.e1[2]) and np.array_equal(pair.e1[0], full.e1[4])
    assert np.array_equal(alone.e1[0], full.e1[2])
    for name in full.metrics:
        assert np.array_equal(pair.metrics[name][1], full.metrics[name][2], equal_nan=True)


@pytest.mark.parametrize("case", [1, 2])
def test_a_diverging_sample_is_frozen_the_same_with_compiled_steps(arms, case):
    """One sample with a tiny motor inertia diverges (its bound check hands the steps back
    to the guard): frozen at the same time with the same reason on the three routes; the
    others go on, bitwise as in a batch without it."""
    config = _config(arms, case, t_final=0.3, divergence=DivergenceBounds(velocity=1e3))
    batch = _sampled(config, 3, first=20)
    J = batch.J.copy()
    J[1] *= 1e-3
    bad = ArmParameters(batch.theta_r, J, batch.K)
    steps, evaluations, ports = _three(config, bad)
    assert steps.diverged.tolist() == [False, True, False]
    _same_result(steps, evaluations)
    _same_result(steps, ports)
    good = simulate_nlink_ensemble(config, _subset(bad, [0, 2]))
    assert np.array_equal(good.e1, steps.e1[[0, 2]])


def test_a_step_too_long_diverges_the_same_with_compiled_steps(arms):
    """At 1.5 ms (beyond RK3's stability for the boundary layer's pole) every sample
    diverges, one after another: the same times and reasons on the three routes."""
    config = _config(arms, 2, t_final=0.3)
    batch = _sampled(config, 3, first=30)
    steps, evaluations, ports = _three(config, batch, fixed_step=1.5e-3)
    assert steps.diverged.all() and len(set(steps.divergence_time)) == 3
    _same_result(steps, evaluations)
    _same_result(steps, ports)


def test_a_certified_F_failing_mid_run_ends_the_three_routes_alike(arms, monkeypatch):
    """Case 2's certified F on the 2-link arm over a box of +/-30 % of every base parameter:
    rho(E_bar(q)) < 1 only for |q2| in about (1.0, 2.1) and beyond (0.3 at q2 = pi/2, 0.88
    at 1.05, 1.82 at 0.52: measured with certified.deviation_matrix). The builder's box check
    is replaced (it would refuse the box). Motors 1000x heavier than the nominal ones keep
    the loop slow while k_s ~ 1/(1 - rho) grows (with the nominal motors the boundary layer's
    pole k_s / delta leaves RK3's region first, and the run ends as a divergence), and the
    links, started at q2 = 1.3 swinging at -8 rad/s, cross rho = 1 at t ~ 0.02 s: F becomes
    inf, the kernel hands that step back, the evaluation's check ends the run. The same
    "certificate failure" reason, time and logs on the three routes."""
    nominal, _, _ = arms
    theta0 = nominal.rigid.theta()
    wide = NLinkBox(theta0=theta0, theta_lower=theta0 - 0.3 * np.abs(theta0),
                    theta_upper=theta0 + 0.3 * np.abs(theta0), J0=nominal.J,
                    J_lower=0.95 * nominal.J, J_upper=1.05 * nominal.J, k0=float(nominal.K[0]),
                    k_lower=0.9 * float(nominal.K[0]), k_upper=1.1 * float(nominal.K[0]))
    monkeypatch.setattr(certified, "check_box", lambda reg, theta0, dtheta, **kw: 0.5)
    heavy = [FlexibleArm(nominal.rigid, J=nominal.J * s, K=nominal.K) for s in (1e3, 1.1e3)]
    config = NLinkConfig(true_arm=nominal, nominal_arm=nominal, box=wide, q1=[0.0, 1.3],
                         q1dot=[0.0, -8.0],
                         simulation=SimulationOptions(t_final=0.3, log_period=0.01,
                                                      fixed_step=5e-4))
    steps, evaluations, ports = _three(config, heavy)
    assert steps.diverged.all() and 0.005 < steps.divergence_time[0] < 0.1, steps.divergence_time
    reason = steps.divergence_reason[0]
    assert reason.startswith("certificate failure: at t = ") and "spectral radius" in reason, reason
    _same_result(steps, evaluations)
    _same_result(steps, ports)


def test_compiled_steps_hand_back_a_step_where_F_fails(arms, monkeypatch):
    """At a state where the certified F is inf (q2 = 0.3 in the box above; the motors at the
    links, "unloaded", whose start needs no zd), the compiled steps
    take no step and leave the state as it was (bitwise), so that the stepper takes that step
    through the evaluations, whose check raises; from a state where F is finite they take
    the whole plan."""
    nominal, _, _ = arms
    theta0 = nominal.rigid.theta()
    wide = NLinkBox(theta0=theta0, theta_lower=theta0 - 0.3 * np.abs(theta0),
                    theta_upper=theta0 + 0.3 * np.abs(theta0), J0=nominal.J,
                    J_lower=0.95 * nominal.J, J_upper=1.05 * nominal.J, k0=float(nominal.K[0]),
                    k_lower=0.9 * float(nominal.K[0]), k_upper=1.1 * float(nominal.K[0]))
    monkeypatch.setattr(certified, "check_box", lambda reg, theta0, dtheta, **kw: 0.5)
    taken = {}
    for q2 in (0.3, np.pi / 2):
        config = NLinkConfig(true_arm=nominal, nominal_arm=nominal, box=wide, q1=[0.0, q2],
                             start="unloaded",
                             simulation=SimulationOptions(t_final=0.1, fixed_step=5e-4))
        system = build_nlink_ensemble(config, [nominal, nominal])
        context = system.diagram.CreateDefaultContext()
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                    *ArmParameters.of(nominal.rigid.regressor_model,
                                                      [nominal, nominal]).law_arguments())
        system.set_initial_state(context, **config.initial_state())
        derivatives = fused_nlink_derivatives(system, context)
        x = context.get_continuous_state_vector().CopyToVector()
        x0 = x.copy()
        taken[q2] = derivatives.steps([(j * 5e-4, 5e-4) for j in range(4)], x,
                                      np.full(len(x), np.inf))
        if q2 == 0.3:
            assert np.array_equal(x, x0)
    assert taken == {0.3: 0, np.pi / 2: 4}


def test_where_compiled_steps_do_not_apply(arms):
    """Case 3 (Craig's law), and laws on CasADi's virtual machine (no C code to call), run
    the per-evaluation route; asking for compiled steps there is a ValueError naming what
    they need."""
    _, true, _ = arms
    config3 = _config(arms, 3, t_final=0.02)
    r = simulate_nlink_ensemble(config3, [true, true])
    assert r.extra["fused"] and not r.extra["compiled_steps"]
    with pytest.raises(ValueError, match="compiled steps need"):
        simulate_nlink_ensemble(config3, [true, true], compiled_steps=True)
    config2 = _config(arms, 2, t_final=0.02)
    vm = Backend(laws="casadi-vm", kernels=True)
    system = build_nlink_ensemble(config2, [true, true], backend=vm)
    assert not compiled_steps_apply(system)
    r = simulate_nlink_ensemble(config2, [true, true], system=system)
    assert r.extra["fused"] and not r.extra["compiled_steps"]
    with pytest.raises(ValueError, match="compiled to C"):
        simulate_nlink_ensemble(config2, [true, true], system=system, compiled_steps=True)
