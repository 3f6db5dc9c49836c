"""The compiled steps of n-link ensembles (nlink/loop_kernel.py): the steps between guard
events, the logged signals and sigma' in compiled calls of the laws' own C code. Whole runs
are bitwise the per-evaluation fused route's and the ports' (e1, every metric, divergence
times and reasons, steps) for Cases 1 and 2, with and without a dead zone and a
disturbance, for the one-link arm as n = 1 and the planar 2-link arm, in any batch, with a
sample that diverges, and with the certified F failing mid-run (the same CertificateError
message and time, through the step the kernel hands back); for Case 3 (Craig's law with
projection: the steps only) with and without a dead zone, with the projection clipping
from the start, with the per-configuration D1^ certificate failing mid-run, and on chain7;
where they do not apply (laws on CasADi's virtual machine) the per-evaluation route runs,
and asking for them is an error. No tolerance anywhere: every comparison is bitwise."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from flexjoint_drake import KwanYeungConfig
from flexjoint_drake.backend import Backend, find_compiler
from flexjoint_drake.config import DivergenceBounds, SimulationOptions, TrajectoryConfig
from flexjoint_drake.nlink import NLinkBox, NLinkConfig, certified
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import (build_nlink_ensemble, compiled_steps_apply,
                                            fused_nlink_derivatives, simulate_nlink_ensemble)
from flexjoint_drake.nlink.one_link import one_link_nlink_config
from flexjoint_drake.rigid import FlexibleArm
from flexjoint_drake.rigid.pendulum import one_link_arm

from test_nlink_fused_ensemble import (DEAD_ZONE, H, _adapting, _config, _corner, _sampled,
                                       _same_result, _subset, d1_failure_setup)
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


def _wide_box(nominal, monkeypatch):
    """Case 2's box of +/-30 % of every base parameter around the 2-link arm, where
    rho(E_bar(q)) < 1 only for |q2| in about (1.0, 2.1) (0.3 at q2 = pi/2, 0.88 at 1.05,
    1.82 at 0.52: measured with certified.deviation_matrix); the builder's box check, which
    would refuse it, replaced."""
    theta0 = nominal.rigid.theta()
    monkeypatch.setattr(certified, "check_box", lambda reg, theta0, dtheta, **kw: 0.5)
    return NLinkBox(theta0=theta0, theta_lower=theta0 - 0.3 * np.abs(theta0),
                    theta_upper=theta0 + 0.3 * np.abs(theta0), J0=nominal.J,
                    J_lower=0.95 * nominal.J, J_upper=1.05 * nominal.J, k0=float(nominal.K[0]),
                    k_lower=0.9 * float(nominal.K[0]), k_upper=1.1 * float(nominal.K[0]))


def _fused_at_start(system, config, arms):
    """(the fused derivatives, the state vector) of ``system`` with the true ``arms`` at
    ``config``'s start."""
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                *ArmParameters.of(config.nominal_arm.rigid.regressor_model,
                                                  arms).law_arguments())
    system.set_initial_state(context, **config.initial_state())
    return (fused_nlink_derivatives(system, context),
            context.get_continuous_state_vector().CopyToVector())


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
    wide = _wide_box(nominal, monkeypatch)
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
    wide = _wide_box(nominal, monkeypatch)
    taken = {}
    for q2 in (0.3, np.pi / 2):
        config = NLinkConfig(true_arm=nominal, nominal_arm=nominal, box=wide, q1=[0.0, q2],
                             start="unloaded",
                             simulation=SimulationOptions(t_final=0.1, fixed_step=5e-4))
        system = build_nlink_ensemble(config, [nominal, nominal])
        derivatives, x = _fused_at_start(system, config, [nominal, nominal])
        x0 = x.copy()
        taken[q2] = derivatives.steps([(j * 5e-4, 5e-4) for j in range(4)], x,
                                      np.full(len(x), np.inf))
        if q2 == 0.3:
            assert np.array_equal(x, x0)
    assert taken == {0.3: 0, np.pi / 2: 4}


def test_where_compiled_steps_do_not_apply(arms):
    """Case 3 (Craig's law) with its laws compiled takes the compiled steps (the default, and
    asked for); laws on CasADi's virtual machine (no C code to call), Cases 2 and 3, run
    the per-evaluation route; asking for compiled steps there is a ValueError naming what
    they need."""
    _, true, _ = arms
    config3 = _config(arms, 3, t_final=0.02)
    r = simulate_nlink_ensemble(config3, [true, true])
    assert r.extra["fused"] and r.extra["compiled_steps"]
    asked = simulate_nlink_ensemble(config3, [true, true], compiled_steps=True)
    _same_result(asked, r)
    config2 = _config(arms, 2, t_final=0.02)
    vm = Backend(laws="casadi-vm", kernels=True)
    for config in (config2, config3):
        system = build_nlink_ensemble(config, [true, true], backend=vm)
        assert not compiled_steps_apply(system)
        r = simulate_nlink_ensemble(config, [true, true], system=system)
        assert r.extra["fused"] and not r.extra["compiled_steps"]
        with pytest.raises(ValueError, match="compiled steps need.*compiled to C"):
            simulate_nlink_ensemble(config, [true, true], system=system, compiled_steps=True)


@pytest.mark.parametrize("dead_zone,disturbed,corner", [
    (0.0, True, False), (DEAD_ZONE, True, False), (0.0, True, True), (DEAD_ZONE, False, True)])
def test_case3_compiled_steps_equal_the_evaluations_and_the_ports(arms, dead_zone, disturbed,
                                                                  corner):
    """Case 3 (Craig's law with projection; the dead zone inside its compiled law), sampled
    2-link arms, with and without a dead zone and a disturbance; ``corner``: theta_hat(0) at
    a corner of the widened projection box and q1(0) 30 mrad off the reference, the
    projection clipping from the start (checked: c < 1 on some rate at t = 0, every sample
    adapting). The three routes' results are bitwise equal (no tolerance)."""
    config = _config(arms, 3, dead_zone, disturbed)
    if corner:
        config = dataclasses.replace(config, theta_hat0=_corner(config), q1=(0.03, -0.03))
    batch = _sampled(config, 4, first=30)
    if corner:
        system = build_nlink_ensemble(config, batch)
        context = system.diagram.CreateDefaultContext()
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                    *batch.law_arguments())
        system.set_initial_state(context, **config.initial_state())
        flags, c = _adapting(system, context, dead_zone)
        assert np.any(c < 1.0) and np.all(flags == 1.0)
    steps, evaluations, ports = _three(config, batch)
    assert not steps.diverged.any(), steps.divergence_reason
    _same_result(steps, evaluations)
    _same_result(steps, ports)


def test_case3_d1_certificate_failure_ends_the_three_routes_alike(monkeypatch):
    """Case 3 with the per-configuration D1^ certificate (the setup of
    tests/test_nlink_fused_ensemble.py's test_a_d1_certificate_failure_ends_both_routes_alike:
    the 2-link arm, a box where it fails for |q2| < ~0.25, q2 driven from 0.6 to 0): the
    compiled steps test D1^ at each stage's q, hand back the step where it fails, and the
    evaluation's check raises; the run ends at the same stage time with the same
    "certificate failure" reason and the same logs on the three routes (bitwise)."""
    config, (arm, heavy) = d1_failure_setup(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's, not ours
        system = build_nlink_ensemble(config, [arm, heavy])
        assert system.estimator.d1_check is not None and compiled_steps_apply(system)
        steps, evaluations, ports = (
            simulate_nlink_ensemble(config, [arm, heavy], system=system, **r) for r in ROUTES)
    assert steps.extra["compiled_steps"] and not evaluations.extra["compiled_steps"]
    assert evaluations.extra["fused"] and not ports.extra["fused"]
    assert steps.diverged.all() and 0.05 < steps.divergence_time[0] < 0.5
    reason = steps.divergence_reason[0]
    assert reason.startswith("certificate failure: at t = ") and "spectral radius" in reason, reason
    _same_result(steps, evaluations)
    _same_result(steps, ports)


def test_chain7_case3_compiled_steps_equal_the_other_routes():
    """chain7, Case 3 (K = 500, the gains, box and step of tests/test_chain7_reaching.py; D1^'s
    certificate per configuration, tested at every stage's q by the compiled steps), two
    sampled arms, 0.05 s: the three routes bitwise equal."""
    from test_chain7_reaching import SETTINGS, STEP, _setup
    uncertainty, options = SETTINGS[3]
    config, batch, _ = _setup(3, uncertainty, options, ("random 0", "random 1"))
    config = dataclasses.replace(config, simulation=config.simulation.replace(t_final=0.05))
    system = build_nlink_ensemble(config, batch)
    check = system.estimator.d1_check
    assert system.d1_certificate.method == "per-configuration" and check is not None
    steps, evaluations, ports = (simulate_nlink_ensemble(config, batch, fixed_step=STEP,
                                                         system=system, **r) for r in ROUTES)
    assert steps.extra["compiled_steps"] and not evaluations.extra["compiled_steps"]
    assert not steps.diverged.any(), steps.divergence_reason
    _same_result(steps, evaluations)
    _same_result(steps, ports)


def test_case3_compiled_steps_hand_back_a_step_where_d1_fails(monkeypatch):
    """The box of the test above, at q2 = 0.1 (D1^ not proven invertible there) and 0.6
    (proven), the motors at the links ("unloaded": a start that evaluates no theta_hat,
    whose check would raise at q2 = 0.1): the compiled steps take no step from the first, the state left as it was
    (bitwise), so that the stepper takes it through the evaluations, whose check raises the
    CertificateError; from the second they take the whole plan, and D1^'s check counts 3
    calls a step (each stage's q)."""
    base, (arm, _) = d1_failure_setup(monkeypatch)
    taken = {}
    for q2 in (0.1, 0.6):
        traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.0, 0.0)),
                TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(q2, q2))]
        config = dataclasses.replace(base, trajectories=traj, q1=[0.0, q2], start="unloaded",
                                     simulation=SimulationOptions(t_final=0.1, fixed_step=H))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's
            system = build_nlink_ensemble(config, [arm, arm])
        derivatives, x = _fused_at_start(system, config, [arm, arm])
        x0 = x.copy()
        check = system.estimator.d1_check
        calls = check.calls
        taken[q2] = derivatives.steps([(j * H, H) for j in range(4)], x, np.full(len(x), np.inf))
        if q2 == 0.1:
            assert np.array_equal(x, x0) and check.calls == calls
            with pytest.raises(certified.CertificateError, match="spectral radius"):
                derivatives(0.0, x, np.empty_like(x))
        else:
            assert check.calls == calls + 12
    assert taken == {0.1: 0, 0.6: 4}
