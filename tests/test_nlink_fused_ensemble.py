"""The fused n-link ensemble derivatives (nlink.ensemble.fused_nlink_derivatives): bitwise the
ports' derivatives, logged signals and rates at single evaluations, and bitwise the ports'
runs (e1, metrics, divergence) for Cases 1, 2 and 3, with and without a dead zone, with a
disturbance, for sampled arms, in any batch, with a sample that diverges; Case 3 also with
the projection clipping, with the per-configuration D1^ certificate failing in a run (the
same CertificateError, time and message), and on chain7 (the certificate checked at every
configuration); where it does not apply (one arm, the Simulator) the ports are used."""

from __future__ import annotations

import numpy as np
import pytest

import dataclasses
import warnings

from flexjoint_drake.config import (DisturbanceConfig, DivergenceBounds, SimulationOptions,
                                    TrajectoryConfig)
from flexjoint_drake.ensemble import LoopRates, state_parts
from flexjoint_drake.nlink import NLinkConfig, NLinkGains, craig
from flexjoint_drake.nlink import d1_certificate as d1c
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import (build_nlink_ensemble, fused_applies,
                                            fused_nlink_derivatives, simulate_nlink_ensemble)
from flexjoint_drake.nlink.uncertainty import Uncertainty, sample_arms
from flexjoint_drake.rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
from flexjoint_drake.tracking import outside_dead_zone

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
#: Case 3: the gains of tests/test_nlink_case3.py (delta = 0.1, gamma_inv = 0.005). With the
#: default gains (the derived layer, gamma_inv 0.005 over a narrower delta) these sampled arms
#: with a dead zone (radius 1e-3 .. 0.3) diverged at H on both routes alike (measured).
GAINS3 = dict(case=3, lam=2.0, delta=0.1, gamma_inv=0.005)


@pytest.fixture(scope="module")
def arms():
    return planar_two_link_arms()


def _box3(nominal, theta_rel=0.02, k_rel=0.05):
    """Case 3's box: narrow enough for D1_hat = K^-1 D to stay invertible (test_nlink_case3)."""
    return craig.Case3Box.around(nominal.rigid.theta(), nominal.J, np.asarray(nominal.K, float),
                                 theta_rel=theta_rel, J_rel=0.05, k_rel=k_rel)


def _config(arms, case, dead_zone=0.0, disturbed=True, t_final=0.3, theta_hat0=None, **sim):
    nominal, true, box = arms
    if case == 1:
        true = FlexibleArm(true.rigid, J=true.J, K=nominal.K)       # Case 1: K known
    # Cases 1, 2: gamma_inv = 1, the gains this was measured with (NLinkGains' default before
    # "auto", the per-case default)
    gains = NLinkGains(**GAINS3) if case == 3 else NLinkGains(case=case, gamma_inv=1.0)
    return NLinkConfig(true_arm=true, nominal_arm=nominal, box=_box3(nominal) if case == 3 else box,
                       gains=dataclasses.replace(gains, dead_zone=dead_zone), theta_hat0=theta_hat0,
                       disturbances=DISTURBANCE if disturbed else None,
                       simulation=SimulationOptions(t_final=t_final, log_period=0.01,
                                                    fixed_step=H, **sim))


def _sampled(config, N, first=0):
    drawn, _, _ = sample_arms(config.nominal_arm, U, config.gains.case, range(first, first + N))
    return drawn


def _corner(config):
    """Case 3: theta_hat(0) at the corner of the widened projection box farthest from the box's
    centre, where the projection clips the outward rates from the start."""
    mask = craig.active_columns(config.nominal_arm.rigid.regressor_model)
    lo, hi = craig.parameter_bounds(mask, config.box)
    lo_w, hi_w = craig.widened_bounds(lo, hi)
    return np.where(craig.case3_theta(mask, config.box.theta0, config.box.K0) > 0.5 * (lo + hi),
                    lo_w, hi_w)


def _adapting(system, context, dead_zone):
    """(flags, c): per sample 1 while adapting, 0 inside the dead zone (Cases 1, 2: the
    adaptation port; Case 3: ||[e1; e1']|| against the radius, and c = 0 on every parameter
    there, checked); c: Case 3's projection factors of the adapting parameters (m' x N),
    None in Cases 1, 2."""
    est = system.estimator
    ctx = est.GetMyContextFromRoot(context)
    if not hasattr(est, "m"):
        return est.GetOutputPort("adaptation").Eval(ctx), None
    m, N, n = est.m, system.batch_size, system.n
    e1, e1dot = est.GetOutputPort("tracking_error").Eval(ctx)[:2 * N * n].reshape(2, N, n)
    flags = (outside_dead_zone(e1, e1dot, dead_zone, axis=1).astype(float) if dead_zone > 0.0
             else np.ones(N))
    c = est.GetOutputPort("theta_hat").Eval(ctx)[3 * m * N:4 * m * N].reshape(m, N)
    assert np.all(c[:, flags == 0.0] == 0.0)
    bounds = est.parameters(ctx)
    adapt, _ = craig.projection_band(bounds["lower"], bounds["upper"])
    return flags, c[adapt]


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


@pytest.mark.parametrize("case", [1, 2, 3])
def test_fused_evaluations_equal_the_ports(arms, case):
    """At random states (some samples inside the dead zone, one frozen): the derivatives, the
    logged probes and sigma' of the fused evaluation are bitwise the ports'. Case 3: theta_hat
    also drawn over the widened projection box and a little beyond it, so that the projection
    passes some rates (c = 1), scales some down (0 < c < 1) and stops some (c = 0)."""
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
    flags_seen, c_seen = set(), set()
    est = parts[1]
    if case == 3:
        mask = craig.active_columns(config.nominal_arm.rigid.regressor_model)
        lo_w, hi_w = craig.widened_bounds(*craig.parameter_bounds(mask, config.box))
    for k in range(4):
        t = 0.25 * k + 0.05
        x = x0 + 0.01 * rng.standard_normal(x0.shape) * (k > 0)
        if case == 3 and k > 0:    # theta_hat (m x N) over the widened box, +/-10 % beyond
            u = rng.uniform(-0.1, 1.1, (len(lo_w), N))
            x[est] = (lo_w[:, None] + u * (hi_w - lo_w)[:, None]).ravel()
        context.SetTime(t)
        context.SetContinuousState(x)
        ports = np.concatenate([s.EvalTimeDerivatives(s.GetMyContextFromRoot(context))
                                .CopyToVector() for s in leaves])
        assert np.array_equal(fused(t, x, np.empty_like(x)), ports)
        flags, c = _adapting(system, context, DEAD_ZONE)
        flags_seen.update(flags.tolist())
        if c is not None:          # the adapting samples' projection factors
            active = c[:, flags == 1.0]
            c_seen.update(name for name, hit in (
                ("stopped", np.any(active == 0.0)), ("passed", np.any(active == 1.0)),
                ("scaled", np.any((active > 0.0) & (active < 1.0)))) if hit)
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
    assert c_seen == (set() if case != 3 else {"stopped", "passed", "scaled"})
    assert n == 2


@pytest.mark.parametrize("case,dead_zone,disturbed,corner", [
    (1, 0.0, True, False), (1, DEAD_ZONE, False, False), (2, 0.0, True, False),
    (2, DEAD_ZONE, True, False), (3, 0.0, True, False), (3, DEAD_ZONE, True, False),
    (3, 0.0, True, True), (3, DEAD_ZONE, False, True)])
def test_fused_runs_equal_the_port_runs(arms, case, dead_zone, disturbed, corner):
    """Whole runs of sampled arms: e1, every metric, the divergence report and the steps are
    the same with the fused derivatives (the default) as through the ports. ``corner``
    (Case 3): theta_hat(0) at a corner of the widened box and q1(0) 30 mrad off the
    reference (outside the dead zone, so that the rates are not 0), the projection clipping
    from the start (checked: c < 1 on some rate at t = 0)."""
    config = _config(arms, case, dead_zone, disturbed)
    if corner:
        config = dataclasses.replace(config, theta_hat0=_corner(config), q1=(0.03, -0.03))
    batch = _sampled(config, 4, first=10 * case)
    if corner:
        system = build_nlink_ensemble(config, batch)
        context = system.diagram.CreateDefaultContext()
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                    *batch.law_arguments())
        system.set_initial_state(context, **config.initial_state())
        flags, c = _adapting(system, context, dead_zone)
        assert np.any(c < 1.0) and np.all(flags == 1.0)
    fused = simulate_nlink_ensemble(config, batch)
    ports = simulate_nlink_ensemble(config, batch, fused=False)
    assert fused.extra["fused"] and not ports.extra["fused"]
    assert not fused.diverged.any(), fused.divergence_reason
    _same_result(fused, ports)


@pytest.mark.parametrize("case", [1, 2, 3])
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


@pytest.mark.parametrize("case", [1, 2, 3])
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


def _forced_per_configuration(monkeypatch):
    """The builder's box check replaced: "per-configuration" without the build-time samples
    (a box they would refuse reaches the run; tests/test_nlink_d1_per_configuration.py)."""
    def accept(reg, mask, lower, upper):
        return d1c.D1Certificate("per-configuration", float("nan"), reason="test: not sampled")
    monkeypatch.setattr(craig, "certify_invertible_over_box", accept)


def d1_failure_setup(monkeypatch):
    """(config, [arm, heavy]): Case 3 with the per-configuration D1^ certificate on the 2-link
    arm, the (2 %, 6 %) box x 1.3, where it fails for |q2| < ~0.25
    (tests/test_nlink_d1_per_configuration.py), q2 driven from 0.6 to 0 (the builder's box
    check replaced: :func:`_forced_per_configuration`)."""
    _forced_per_configuration(monkeypatch)
    rigid = MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters()))
    K = np.array([20.0, 15.0])
    arm = FlexibleArm(rigid, J=[1.0, 1.0], K=K)
    heavy = FlexibleArm(rigid, J=[1.02, 1.01], K=K * 1.01)
    box = craig.Case3Box.around(rigid.theta(), arm.J, K, theta_rel=0.026, J_rel=0.05, k_rel=0.078)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.0, 0.0)),
            TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.6, 0.0))]
    config = NLinkConfig(true_arm=arm, nominal_arm=arm, box=box, trajectories=traj, q1=[0.0, 0.6],
                         gains=NLinkGains(**GAINS3),
                         simulation=SimulationOptions(t_final=0.6, log_period=0.01, fixed_step=H))
    return config, [arm, heavy]


def test_a_d1_certificate_failure_ends_both_routes_alike(monkeypatch):
    """Case 3 with the per-configuration D1^ certificate on the 2-link arm: the (2 %, 6 %) box
    x 1.3, where it fails for |q2| < ~0.25 (tests/test_nlink_d1_per_configuration.py), q2
    driven from 0.6 to 0; an ensemble of two arms: the run ends at the same stage time with
    the same "certificate failure" reason (the CertificateError's message) on both routes,
    with the same logs up to it."""
    config, (arm, heavy) = d1_failure_setup(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's, not ours
        system = build_nlink_ensemble(config, [arm, heavy])
        fused = simulate_nlink_ensemble(config, [arm, heavy], system=system)
        ports = simulate_nlink_ensemble(config, [arm, heavy], system=system, fused=False)
    assert system.estimator.d1_check is not None and fused.extra["fused"]
    assert fused.diverged.all() and 0.05 < fused.divergence_time[0] < 0.5
    reason = fused.divergence_reason[0]
    assert reason.startswith("certificate failure: at t = ") and "spectral radius" in reason, reason
    _same_result(fused, ports)


def test_fused_applies_to_ensembles_with_kernels(arms):
    """Case 3 ensembles are fused (the default) like Cases 1 and 2; a single arm and the
    Simulator stepper keep the ports, and asking for fused there is an error."""
    config3 = _config(arms, 3, t_final=0.02)
    _, true, _ = arms
    assert simulate_nlink_ensemble(config3, [true, true]).extra["fused"]
    with pytest.raises(ValueError, match="Case 1, 2 or 3"):
        simulate_nlink_ensemble(config3, [true], fused=True)
    config2 = _config(arms, 2, t_final=0.02)
    with pytest.raises(ValueError, match="Case 1, 2 or 3"):
        simulate_nlink_ensemble(config2, [true], fused=True)
    with pytest.raises(ValueError, match="Case 1, 2 or 3"):
        simulate_nlink_ensemble(config2, [true, true], fused=True, stepper="simulator")


def test_chain7_case3_fused_equals_the_ports():
    """chain7, Case 3 (K = 500, the gains and step of tests/test_chain7_reaching.py), two sampled
    arms, 0.05 s: the fused route equals the ports (e1, metrics, steps), and D1^'s
    per-configuration certificate ran on it (the builder could not prove it for every q)."""
    from test_chain7_reaching import SETTINGS, STEP, _setup
    uncertainty, options = SETTINGS[3]
    config, batch, _ = _setup(3, uncertainty, options, ("random 0", "random 1"))
    config = dataclasses.replace(config, simulation=config.simulation.replace(t_final=0.05))
    system = build_nlink_ensemble(config, batch)
    check = system.estimator.d1_check
    assert system.d1_certificate.method == "per-configuration" and check is not None
    fused = simulate_nlink_ensemble(config, batch, fixed_step=STEP, system=system)
    calls = check.calls
    ports = simulate_nlink_ensemble(config, batch, fixed_step=STEP, system=system, fused=False)
    assert fused.extra["fused"] and not ports.extra["fused"]
    assert not fused.diverged.any(), fused.divergence_reason
    assert calls >= fused.steps         # a new q at every step at least (each stage's is)
    _same_result(fused, ports)
