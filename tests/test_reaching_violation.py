"""The reaching-condition metric: the formula on synthetic logs, the measured sigma' (LoopRates)
against the model's exact sigma' at random states (one-link and n-link), and real ensemble runs
(the condition holds for arms in the box, and is reported violated for an arm far outside it).

reaching_violation = max over the log times with |sigma| > delta of
max(0, sigma sigma' + eps |sigma|), 0 when sigma sigma' <= -eps |sigma| held.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexjoint_drake import KwanYeungConfig, PlantParameters, SimulationOptions
from flexjoint_drake import model as one_link_model
from flexjoint_drake.ensemble import (LoopRates, REACHING_RESOLUTION, build_ensemble_system,
                                      reaching_violation, simulate_ensemble)
from flexjoint_drake.nlink import model as nlink_model
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import (NLINK_PER_JOINT, build_nlink_ensemble, nlink_metrics,
                                            simulate_nlink_ensemble)

from conftest import planar_two_link_arms
from test_nlink_ensemble import _config, _samples


# --- the formula, on synthetic logs ------------------------------------------------------

def test_violation_of_synthetic_signals_is_the_known_amount():
    """sigma(t) = s0 - c t, sigma' = -c: sigma sigma' + eps |sigma| = |sigma| (eps - c) (sigma > 0),
    so the condition holds iff c >= eps and is otherwise violated most where |sigma| is largest
    outside the layer: s0 (eps - c). Entries inside the layer never count. (t <= 0.15 s: sigma
    stays > 0.1 for every c here; past its zero, sigma' = -c would violate the condition.)"""
    t = np.linspace(0.0, 0.15, 16)
    delta, eps, s0 = 0.1, 10.0, 2.0
    for c, expected in ((12.0, 0.0), (10.0, 0.0), (7.5, s0 * 2.5), (1.0, s0 * 9.0)):
        sigma = s0 - c * t
        sigma_dot = np.full_like(t, -c)
        got = reaching_violation(sigma, sigma_dot, delta, eps)
        # exact up to the rounding of one product and sum of numbers ~20
        assert got == pytest.approx(expected, abs=1e-12), c
    # negative sigma: sigma sigma' = |sigma| c' with sigma' = +c: the same amounts
    assert reaching_violation(-(s0 - 7.5 * t), np.full_like(t, 7.5), delta, eps) == \
        pytest.approx(s0 * 2.5, abs=1e-12)
    # a sample inside the layer with sigma' of the wrong sign does not count; outside it does
    sigma = np.array([0.5, 0.05, -0.2])
    sigma_dot = np.array([-20.0, 1e6, -1.0])       # entry 2: sigma sigma' = +0.2 > 0
    assert reaching_violation(sigma, sigma_dot, delta, eps) == pytest.approx(0.2 + 10.0 * 0.2, abs=1e-12)
    # exactly on the layer's edge: inside (|sigma| > delta is the condition's domain)
    assert reaching_violation(np.array([0.1]), np.array([100.0]), delta, eps) == 0.0
    # per joint (T, n) with per-joint delta, eps; empty log -> 0; no layer -> NaN
    sig = np.array([[1.0, 1.0], [0.5, 0.05]])
    sd = np.array([[-5.0, -5.0], [-5.0, -5.0]])
    np.testing.assert_allclose(reaching_violation(sig, sd, np.array([0.1, 0.1]), np.array([10.0, 4.0])),
                               [5.0, 0.0], atol=1e-12)
    assert reaching_violation(np.empty(0), np.empty(0), delta, eps) == 0.0
    assert math.isnan(reaching_violation(sigma, sigma_dot, math.nan, math.nan))
    # a NaN rate outside the layer is no silent 0
    assert math.isnan(reaching_violation(np.array([1.0]), np.array([math.nan]), delta, eps))


def test_nlink_metrics_report_the_violation_per_joint_and_over_joints():
    """nlink_metrics on constructed logs: joint 0 holds the condition, joint 1 violates it by a
    known amount in sample 1 only; log times after a divergence do not count. (atol 1e-12:
    the values are one product and sum of numbers <= 20, exact to rounding.)"""
    N, T, n = 2, 51, 2
    t = np.linspace(0.0, 0.5, T)
    delta, eps = np.array([0.1, 0.2]), np.array([10.0, 5.0])
    sigma = np.empty((N, T, n))
    sigma_dot = np.empty((N, T, n))
    # sigma = s0 - c t > delta throughout (t <= 0.5 s), sigma' = -c: violation s0 (eps - c)^+
    sigma[:, :, 0], sigma_dot[:, :, 0] = 20.0 - 20.0 * t, -20.0      # holds: c = 20 > eps = 10
    sigma[0, :, 1], sigma_dot[0, :, 1] = 5.0 - 8.0 * t, -8.0         # holds: 8 > 5
    sigma[1, :, 1], sigma_dot[1, :, 1] = 2.0 - 3.0 * t, -3.0         # violated: 2 (5 - 3) = 4
    e1 = np.zeros((N, T, n))
    u = np.zeros((N, T, n))
    V = np.ones((N, T))
    m = nlink_metrics(t, e1, sigma, u, V, np.full(N, np.nan), 0.5, delta, sigma_dot, eps)
    assert "reaching_violation" in NLINK_PER_JOINT
    np.testing.assert_allclose(m["reaching_violation_per_joint"], [[0.0, 0.0], [0.0, 4.0]], atol=1e-12)
    np.testing.assert_allclose(m["reaching_violation"], [0.0, 4.0], atol=1e-12)
    # sample 1 diverged at t = 0.2: its violation is the largest of the logged part, still at t = 0
    sigma_dot[1, :, 1] = np.where(t > 0.2, 1e3, -3.0)     # garbage after the divergence
    m = nlink_metrics(t, e1, sigma, u, V, np.array([np.nan, 0.2]), 0.5, delta, sigma_dot, eps)
    np.testing.assert_allclose(m["reaching_violation"], [0.0, 4.0], atol=1e-12)
    # no measured rate: NaN, never 0
    m = nlink_metrics(t, e1, sigma, u, V, np.full(N, np.nan), 0.5, delta)
    assert np.all(np.isnan(m["reaching_violation"]))


# --- the measured sigma' against the model's exact one ---------------------------------

def test_one_link_loop_rate_is_the_exact_sigma_dot():
    """At random states of a one-link ensemble (plants off the nominal model):
    sigma' = phi eta' + (q2'' - q1'') - zd'', with q1'', q2'' the plant's derivatives and the
    true zd'' = zd''_0 + Psi (j - j0), Psi = -(lambda th1_hat + k_D), j and j0 the true and
    nominal link jerks (reference.py)."""
    cfg = KwanYeungConfig()
    plants = [PlantParameters(I=1.1, J=0.9, MgL=12.0, k=6.0), PlantParameters(I=0.9, J=1.1, MgL=8.0, k=4.5)]
    system = build_ensemble_system(cfg, plants)
    N, g, nom = 2, cfg.gains, cfg.box.nominal
    rng = np.random.default_rng(5)
    for _ in range(4):
        ctx = system.diagram.CreateDefaultContext()
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(ctx), plants)
        ctx.SetTime(rng.uniform(0.0, 5.0))
        system.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(rng.uniform(-1, 1, 4 * N))
        est = system.estimator.GetMyMutableContextFromRoot(ctx)
        th = est.get_continuous_state_vector().CopyToVector()
        est.SetContinuousState(th * (1 + 0.2 * rng.standard_normal(len(th))))
        rates = LoopRates(system, [(system.controller, "sliding", 0, N)], cfg.simulation.log_period)
        rates.record(ctx)
        measured = rates.signals([ctx.get_time()])[0][:, 0]

        def port(sub, name, rows):
            return sub.GetOutputPort(name).Eval(sub.GetMyContextFromRoot(ctx)).reshape(rows, N)
        meas = port(system.plant, "measurement", 5)
        th_hat = port(system.estimator, "theta_hat", 4)
        zd = port(system.reference, "zd", 4)
        sl = port(system.controller, "sliding", 6)
        xdot = system.plant.EvalTimeDerivatives(system.plant.GetMyContextFromRoot(ctx)) \
            .CopyToVector().reshape(4, N)
        zdot = meas[4] - meas[1]
        for i, p in enumerate(plants):
            j = one_link_model.link_jerk(p.I, p.MgL, p.k, meas[0, i], meas[1, i], zdot[i])
            j0 = one_link_model.link_jerk(nom.I, nom.MgL, nom.k, meas[0, i], meas[1, i], zdot[i])
            zd_ddot = zd[2, i] - (g.lam * th_hat[0, i] + g.k_D) * (j - j0)
            exact = g.phi * sl[2, i] + (xdot[3, i] - xdot[1, i]) - zd_ddot
            # forward difference, h = 1e-6: truncation h^2/3 |sigma'''| plus rounding
            # ~4 eps_mach |terms| / h, relative to the largest term (|q2''| up to ~8e3 rad/s^2
            # at these states) ~1e-10; measured <= 4e-10. 1e-7 leaves 250x, while an error of
            # 1e-7 of the largest term (<= 1e-3 rad/s^2 here) fails.
            scale = max(1.0, abs(exact), abs(xdot[3, i]))
            assert abs(measured[i] - exact) <= 1e-7 * scale, (measured[i], exact)


@pytest.mark.parametrize("case", [1, 2])
def test_nlink_loop_rate_is_the_exact_sigma_dot(case):
    """The same on a 2-link ensemble of 2 arms off the nominal model: the true zd'' is
    zd''_0 + Psi (j - j0) with the reference's Psi, j0 and the arm's true jerk
    j = D^-1 (K z' - b) (nlink/model.py); z'' from the plant's derivatives."""
    arms = planar_two_link_arms()
    config = _config(arms, case)
    batch = _samples(config, 2, seed=case, spread=0.02)
    system = build_nlink_ensemble(config, batch)
    N, n = 2, system.n
    phi = np.asarray(system.controller.joints["phi"], float)
    rng = np.random.default_rng(case)
    for _ in range(3):
        ctx = system.diagram.CreateDefaultContext()
        system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(ctx), *batch.law_arguments())
        ctx.SetTime(rng.uniform(0.0, 2.0))
        q1, q1dot = rng.uniform(-1, 1, (2, N * n))
        x = np.concatenate([q1, q1dot, q1 + 0.3 * rng.standard_normal(N * n),
                            q1dot + 0.3 * rng.standard_normal(N * n)])
        system.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(x)
        est = system.estimator.GetMyMutableContextFromRoot(ctx)
        th = est.get_continuous_state_vector().CopyToVector()
        est.SetContinuousState(th * (1 + 0.2 * rng.standard_normal(len(th))))
        rates = LoopRates(system, [(system.controller, "sliding", 0, N * n)], 0.01)
        rates.record(ctx)
        measured = rates.signals([ctx.get_time()])[0][:, 0].reshape(N, n)
        sl = system.controller.GetOutputPort("sliding").Eval(
            system.controller.GetMyContextFromRoot(ctx)).reshape(6, N, n)
        meas = system.plant.GetOutputPort("measurement").Eval(
            system.plant.GetMyContextFromRoot(ctx)).reshape(5, N, n)
        xdot = system.plant.EvalTimeDerivatives(system.plant.GetMyContextFromRoot(ctx)) \
            .CopyToVector().reshape(4, N, n)
        ref_ctx = system.reference.GetMyContextFromRoot(ctx)
        for i in range(N):
            s = system.reference.signals(ref_ctx, sample=i)
            K = batch.K[i]
            j = nlink_model.nominal_jerk(s["T"], s["Yb"], batch.theta_r[i], 1.0,
                                         K * (meas[4, i] - meas[1, i]))
            zd_ddot = s["zd_ddot0"] + s["Psi"] @ (j - s["j0"])
            exact = phi * sl[2, i] + (xdot[3, i] - xdot[1, i]) - zd_ddot
            # as the one-link test (|q2''| up to ~7e4 rad/s^2 at these states): measured
            # <= 3.2e-9 of the largest term; 1e-7 leaves 30x, an error of 1e-7 of it fails.
            scale = max(1.0, np.max(np.abs(exact)), np.max(np.abs(xdot[3, i])))
            assert np.max(np.abs(measured[i] - exact)) <= 1e-7 * scale, (measured[i], exact)


# --- real runs --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def arms():
    return planar_two_link_arms()


@pytest.mark.parametrize("case", [1, 2, 3])
def test_reaching_condition_holds_for_arms_in_the_box(arms, case):
    """Arms inside the box (Cases 1, 2 start outside their layers): the measured violation is 0
    (not merely below the resolution: the design's margin (Jmax/J - 1) eps |sigma| + the slack
    of F is far larger than the measurement error), and the same in any batch and stepper."""
    config = _config(arms, case, t_final=0.3)
    batch = _samples(config, 3, seed=case)
    res = simulate_nlink_ensemble(config, batch)
    assert not res.diverged.any()
    assert res.metrics["reaching_violation_per_joint"].shape == (3, 2)
    assert np.all(res.metrics["reaching_violation_per_joint"] == 0.0)
    assert np.all(res.metrics["reaching_violation"] == 0.0)
    alone = simulate_nlink_ensemble(config, batch.sample(2))
    sim = simulate_nlink_ensemble(config, batch.sample(2), stepper="simulator")
    for r in (alone, sim):
        for k in ("reaching_violation", "left_layer_after_reaching", "reaching_time"):
            assert np.array_equal(r.metrics[k][0], res.metrics[k][2], equal_nan=True), k


def test_reaching_condition_violated_by_an_arm_far_outside_the_box(arms):
    """Case 2, motor inertias 3x the nominal (the box allows a few %): the switching gain no
    longer dominates, and the metric reports it (by an amount far above the resolution), per
    joint, bitwise the same with Drake's Simulator stepper. The arm in the box: 0."""
    config = _config(arms, 2, t_final=0.3)
    b = _samples(config, 1, seed=2)
    heavy = ArmParameters(np.concatenate([b.theta_r, b.theta_r]), np.concatenate([b.J, 3.0 * b.J]),
                          np.concatenate([b.K, b.K]))
    res = simulate_nlink_ensemble(config, heavy)
    v = res.metrics["reaching_violation_per_joint"]
    assert np.all(v[0] == 0.0)
    # measured 266 and 188 rad^2/s^3: a factor 10 either way still far above REACHING_RESOLUTION
    assert np.all(v[1] > 10.0) and np.all(v[1] < 3e3), v[1]
    assert res.metrics["reaching_violation"][1] == v[1].max()
    sim = simulate_nlink_ensemble(config, heavy, stepper="simulator")
    assert np.array_equal(sim.metrics["reaching_violation_per_joint"], v)
    assert REACHING_RESOLUTION < 1e-2


def test_one_link_ensemble_reports_the_violation():
    """The one-link ensemble computes the same metric with the same formula and rates:
    0 for plants in the box, NaN for Spong's
    controller (no sliding surface), bitwise the same with the Simulator stepper."""
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=1.0))
    plants = [PlantParameters(I=1.1, J=0.9, MgL=12.0, k=6.0), PlantParameters()]
    res = simulate_ensemble(cfg, plants)
    assert np.all(res.metrics["reaching_violation"] == 0.0)
    # the paper's example takes seconds to reach its layer: every log time of this 1 s run is
    # outside it, in the condition's domain
    assert np.all(np.isnan(res.metrics["reaching_time"]))
    sim = simulate_ensemble(cfg, plants, stepper="simulator")
    assert np.array_equal(sim.metrics["reaching_violation"], res.metrics["reaching_violation"])
    from flexjoint_drake.spong import SpongConfig, simulate_spong_ensemble
    sp = simulate_spong_ensemble(SpongConfig(simulation=SimulationOptions(t_final=0.2)), plants[:1])
    assert np.isnan(sp.metrics["reaching_violation"][0])


def test_summary_counts_a_diverged_sample_apart():
    """The study summary's reaching_condition: ok samples within the resolution are "held";
    a diverged one within it held only until its divergence; errors are not measured."""
    import numpy as np

    from flexjoint_drake.ensemble import REACHING_RESOLUTION
    from flexjoint_drake.study.plots import reaching_condition_summary
    status = np.array(["ok", "ok", "diverged", "diverged", "error"])
    v = np.array([0.0, 2.0, 0.0, 5.0, np.nan])
    rc = reaching_condition_summary({"reaching_violation": v}, status)
    assert rc["measured"] == 4 and rc["held"] == 1 and rc["held_until_divergence"] == 1
    assert rc["fraction_held"] == 0.25 and rc["largest_violation"] == 5.0
    # a violation at the resolution itself counts as held (<=), just above it does not
    edge = reaching_condition_summary(
        {"reaching_violation": np.array([REACHING_RESOLUTION, 1.01 * REACHING_RESOLUTION])},
        np.array(["ok", "ok"]))
    assert edge["held"] == 1
