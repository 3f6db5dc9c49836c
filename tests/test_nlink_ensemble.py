"""Ensembles of n-link arms (flexjoint_drake.nlink.ensemble): batch independence, agreement
with single runs, divergence isolation, the port layout, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake import simulate
from flexjoint_drake.config import ConfigError, DivergenceBounds, SimulationOptions
from flexjoint_drake.nlink import NLinkConfig, NLinkGains, craig
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import build_nlink_ensemble, simulate_nlink_ensemble
from flexjoint_drake.nlink.samples import Layout
from flexjoint_drake.rigid import FlexibleArm, ModelError

from conftest import planar_two_link_arms

#: Fixed steps per case [s]: stable for the planar 2-link arm from the ``rest`` start
#: (Cases 1, 2: 2 ms diverges, the boundary layer's pole times h leaves RK3's stability
#: interval; Case 3's default gains with gamma_inv = 1 are stiffer: 1 ms diverges, 0.5 ms does
#: not). gamma_inv = 1 in every case (:func:`_config`): the gains these steps and tolerances
#: were measured with (NLinkGains' default before "auto", the per-case default).
H = {1: 1e-3, 2: 1e-3, 3: 5e-4}


@pytest.fixture(scope="module")
def arms():
    return planar_two_link_arms()


def _config(arms, case, t_final=0.4, **sim):
    nominal, true, box = arms
    if case == 1:
        true = FlexibleArm(true.rigid, J=true.J, K=nominal.K)       # Case 1: K known
    if case == 3:   # a box narrow enough for D1_hat = K^-1 D to stay invertible (test_nlink_case3)
        box = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, np.asarray(nominal.K, float),
                                    theta_rel=0.02, J_rel=0.05, k_rel=0.05)
    return NLinkConfig(true_arm=true, nominal_arm=nominal, box=box,
                       gains=NLinkGains(case=case, gamma_inv=1.0),   # see H
                       simulation=SimulationOptions(t_final=t_final, log_period=0.01, fixed_step=H[case],
                                                    **sim))


def _samples(config, N, seed=0, spread=0.01):
    """N arms around the config's true arm: base parameters within +/-``spread`` (inside
    the +/-2-3 % boxes); Case 2 a common k per arm, Case 3 one K_i per joint."""
    reg = config.nominal_arm.rigid.regressor_model
    base = ArmParameters.of(reg, config.true_arm)
    rng = np.random.default_rng(seed)
    theta = base.theta_r * (1 + spread * rng.uniform(-1, 1, (N, base.theta_r.shape[1])))
    J = base.J * (1 + spread * rng.uniform(-1, 1, (N, base.J.shape[1])))
    K = np.repeat(base.K, N, 0)
    if config.gains.case == 2:
        K = K * (1 + spread * rng.uniform(-1, 1, (N, 1)))
    elif config.gains.case == 3:
        K = K * (1 + spread * rng.uniform(-1, 1, K.shape))
    return ArmParameters(theta, J, K)


def _subset(arms: ArmParameters, idx):
    return ArmParameters(arms.theta_r[idx], arms.J[idx], arms.K[idx])


@pytest.mark.parametrize("case", [1, 2, 3])
def test_each_sample_is_bitwise_the_same_in_any_batch(arms, case):
    """A sample's trajectory does not depend on its batch: alone, in a batch of 5, in a
    batch of 2 with another order, and with Drake's Simulator stepper (exact equality:
    the laws run per sample, the RK3 sums entry by entry)."""
    config = _config(arms, case)
    batch = _samples(config, 5, seed=case)
    full = simulate_nlink_ensemble(config, batch)
    assert not full.diverged.any(), full.divergence_reason
    assert full.e1.shape == (5, len(full.t), 2) and full.batch_size == 5
    alone = simulate_nlink_ensemble(config, batch.sample(3))
    pair = simulate_nlink_ensemble(config, _subset(batch, [4, 3]))
    assert np.array_equal(alone.e1[0], full.e1[3])
    assert np.array_equal(pair.e1[1], full.e1[3]) and np.array_equal(pair.e1[0], full.e1[4])
    for name in ("max_abs_e1", "reaching_time", "max_abs_u", "V_rise_after_reaching"):
        assert alone.metrics[name][0] == full.metrics[name][3]
    sim = simulate_nlink_ensemble(config, batch, stepper="simulator")
    assert np.array_equal(sim.e1, full.e1)
    assert sim.steps == full.steps
    # the samples differ (a test that the batch is not N copies of one arm)
    assert len(set(full.metrics["max_abs_e1"].tolist())) == 5


@pytest.mark.parametrize("case", [1, 2])
def test_ensemble_sample_matches_an_error_controlled_single_run(arms, case):
    """The fixed-step sample of the true arm tracks as the library's own single run does.
    (Case 3's single run from this start takes ~1e5 steps, ~100 s: it is checked by
    convergence in h below.)"""
    config = _config(arms, case, t_final=0.4)
    ens = simulate_nlink_ensemble(config, [config.true_arm])
    single = simulate(config.replace(simulation=config.simulation.replace(fixed_step=None,
                                                                         accuracy=1e-6)))
    e_single = single.summary()["max_abs_e1"]["whole"]
    # 10 %: the ensemble reads max |e1| at the 10 ms log times with RK3 at h = H[case], the
    # single run at the same log times with error control (1e-6); the trajectories agree
    # to O(h^3) per step, so the maxima differ by a few %, a missing term by far more.
    assert ens.metrics["max_abs_e1"][0] == pytest.approx(e_single, rel=0.1)
    # reaching time: within 2 log periods (both read sigma at the 10 ms log times or
    # locate it by witness; the single run's witness is exact, the log's interpolation
    # is linear between samples 10 ms apart)
    assert abs(ens.metrics["reaching_time"][0] - single.reaching_time) < 0.02


def test_case3_fixed_step_is_converged(arms):
    """Case 3 at its step H[3] against a 5x finer step: the per-sample metrics agree."""
    config = _config(arms, 3)
    batch = _samples(config, 2, seed=3)
    coarse = simulate_nlink_ensemble(config, batch)
    fine = simulate_nlink_ensemble(config, batch, fixed_step=H[3] / 5)
    # 2 %: measured 0.4 % (RK3's O(h^3) local error at h = 0.5 ms against 0.1 ms); an
    # unstable or wrong step differs by orders of magnitude (1 ms diverges).
    np.testing.assert_allclose(coarse.metrics["max_abs_e1"], fine.metrics["max_abs_e1"], rtol=0.02)
    # reaching time within one log period (10 ms, the resolution of the log's scan)
    np.testing.assert_allclose(coarse.metrics["reaching_time"], fine.metrics["reaching_time"],
                               atol=0.01)


def test_diverging_sample_is_frozen_and_the_others_go_on(arms):
    """One sample with a tiny motor inertia leaves the bounds; it is reported with its time
    and reason, the other samples' trajectories are unchanged (bitwise)."""
    config = _config(arms, 2, t_final=0.3,
                     divergence=DivergenceBounds(velocity=1e3))
    batch = _samples(config, 3, seed=7)
    J = batch.J.copy()
    J[1] *= 1e-3                    # the fast pole (J0/J) k_s / delta * h leaves RK3's region
    bad = ArmParameters(batch.theta_r, J, batch.K)
    res = simulate_nlink_ensemble(config, bad)
    assert res.diverged.tolist() == [False, True, False]
    assert np.isfinite(res.divergence_time[1]) and "exceeds the bound" in res.divergence_reason[1]
    good = simulate_nlink_ensemble(config, _subset(bad, [0, 2]))
    assert np.array_equal(good.e1, res.e1[[0, 2]])
    assert np.all(np.isnan(res.e1[1][res.t > res.divergence_time[1]]))


def test_layout_rows_round_trip_and_matches_the_sliding_controller():
    """The batch layout: joint signals sample-major, parameter-indexed signals p x N."""
    N, n, p = 3, 2, 4
    layout = Layout([(n, True), (p, False), (1, True)], N)
    rows = np.arange(N * layout.width, dtype=float).reshape(N, layout.width)
    vec = layout.vector(rows)
    assert vec.shape == (layout.size,) == (N * (n + p + 1),)
    assert np.array_equal(layout.rows(vec), rows)
    # joint j of sample s at s n + j; parameter k of sample s at N n + k N + s
    assert vec[1 * n + 1] == rows[1, 1]
    assert vec[N * n + 2 * N + 1] == rows[1, n + 2]


def test_ensemble_bad_input_names_the_rule(arms):
    config = _config(arms, 2)
    reg = config.nominal_arm.rigid.regressor_model
    base = ArmParameters.of(reg, config.true_arm)
    with pytest.raises(ModelError, match="J and K must be > 0"):
        ArmParameters(base.theta_r, -base.J, base.K)
    with pytest.raises(ModelError, match=r"theta_r \(N, p\)"):
        ArmParameters(base.theta_r[0], base.J, base.K)
    with pytest.raises(ModelError, match="K = k I"):      # Case 2: one k per arm
        simulate_nlink_ensemble(config, ArmParameters(base.theta_r, base.J, base.K * [1.0, 1.1]))
    with pytest.raises(ConfigError, match="NLinkConfig"):
        build_nlink_ensemble("not a config", base)
    system = build_nlink_ensemble(config, _samples(config, 2))
    with pytest.raises(ValueError, match="built for 2 arms, got 3"):
        simulate_nlink_ensemble(config, _samples(config, 3), system=system)
