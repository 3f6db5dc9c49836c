"""Whole runs: tracking, the reaching-time witness, divergence, output contracts, conversion."""

import json
import re

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd

from flexjoint_drake import (DisturbanceConfig, DisturbanceSource, DivergenceBounds, Gains,
                             InitialState, KwanYeungConfig, SimulationOptions, TrajectoryConfig,
                             build_kwan_yeung_diagram, load_trajectory_csv, simulate)
from flexjoint_drake.results import CSV_COLUMNS
from flexjoint_drake.trajectories import trajectory_derivatives

from conftest import central_difference


def test_tracking_converges_from_the_all_zero_state(paper_run):
    """After the reaching phase e1 is small and still shrinking (10 s run)."""
    r = paper_run
    assert not r.diverged
    assert r.reaching_time is not None and r.reaching_time < 9.5
    s = r.summary()["max_abs_e1"]
    assert s["last_second"] < 0.01                 # 1 % of the 1 rad step
    assert s["last_second"] < 0.5 * s["last_half"]  # still shrinking


def test_tracking_from_the_surface(surface_run):
    r = surface_run
    s = r.summary()["max_abs_e1"]
    assert s["whole"] < 0.01
    assert s["last_second"] < 1e-4
    assert s["last_second"] < 0.1 * s["last_half"]


def test_reaching_time_from_witness_matches_the_log(paper_run):
    """The witness time is the first |sigma| <= delta, to within one log period."""
    r = paper_run
    inside = np.flatnonzero(np.abs(r["sigma"]) <= r.config.gains.delta)
    first_logged = r.t[inside[0]]
    period = r.config.simulation.log_period
    assert first_logged - period <= r.reaching_time <= first_logged + 1e-12


def test_divergence_guard_ends_the_run_cleanly():
    """A bound crossed ends the run: diverged, when, which signal, logs kept."""
    cfg = KwanYeungConfig(simulation=SimulationOptions(divergence=DivergenceBounds(velocity=0.5)))
    r = simulate(cfg)
    assert r.diverged
    assert re.fullmatch(r"\|q[12]_dot\| = 0\.5\d* exceeds the bound 0\.5", r.divergence_reason)
    assert 0.0 < r.divergence_time < 10.0
    assert r.t[-1] <= r.divergence_time and len(r.t) > 10
    s = r.summary()
    assert s["diverged"] is True and s["divergence_time"] == pytest.approx(r.divergence_time)


def test_divergence_guard_on_torque():
    cfg = KwanYeungConfig(simulation=SimulationOptions(divergence=DivergenceBounds(torque=12.0)))
    r = simulate(cfg)
    assert r.diverged and r.divergence_reason.startswith("|u|")


def test_summary_and_csv_contract(paper_run, tmp_path):
    s = paper_run.summary()
    for key in ("controller", "t_final", "true_parameters", "nominal_parameters", "gains",
                "initial_state", "diverged", "divergence_time", "reaching_time", "max_abs_e1",
                "u_range", "V"):
        assert key in s
    assert set(s["true_parameters"]) == {"I", "J", "MgL", "k"}
    assert set(s["max_abs_e1"]) == {"whole", "last_half", "last_second"}
    assert set(s["V"]) == {"initial", "max", "final", "max_rise_after_reaching"}
    json.dumps(s, allow_nan=False)  # strict JSON: no NaN in the contract
    path = paper_run.to_csv(tmp_path / "trajectory.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header == list(CSV_COLUMNS)
    assert header[:4] == ["t", "q1_1", "q1_dot_1", "q1_ddot_1"] and header[-2:] == ["V", "V_dot"]
    back = load_trajectory_csv(path)
    assert np.array_equal(back["t"], paper_run.t)  # repr round-trips floats exactly
    assert np.array_equal(back["e1_1"], paper_run["e1"])
    assert np.array_equal(back["V"], paper_run["V"])


@pytest.mark.parametrize("traj", [TrajectoryConfig(), TrajectoryConfig(kind="sinusoid"),
                                  TrajectoryConfig(kind="waypoints")])
def test_trajectory_derivatives_by_automatic_differentiation(traj):
    """Each listed derivative is d/dt of the previous one (AD of the trajectory at random t)."""
    for t in np.random.default_rng(0).uniform(0.05, 9.95, 25):
        vals = trajectory_derivatives(traj, AutoDiffXd(float(t), np.array([1.0])))
        for k in range(4):
            # AD is exact: agreement to rounding relative to the derivative's size
            assert vals[k].derivatives()[0] == pytest.approx(vals[k + 1].value(), rel=1e-9, abs=1e-9)


def test_waypoint_trajectory_passes_through_waypoints_and_is_C4():
    traj = TrajectoryConfig(kind="waypoints")
    for t, w in zip(traj.times, traj.waypoints):
        d = trajectory_derivatives(traj, float(t))
        assert d[0] == pytest.approx(w, abs=1e-12)
        assert np.allclose(d[1:], 0.0, atol=1e-9)  # rest at each waypoint: derivatives 1-4 vanish


def test_disturbance_and_its_bound():
    cfg = DisturbanceConfig(amplitude=0.3, frequency=2.0, offset=-0.1)
    src = DisturbanceSource(cfg)
    ctx = src.CreateDefaultContext()
    ctx.SetTime(0.7)
    assert src.GetOutputPort("d").Eval(ctx)[0] == pytest.approx(-0.1 + 0.3 * np.sin(1.4))
    assert src.GetOutputPort("d_bound").Eval(ctx)[0] == pytest.approx(0.4)
    src.set_disturbance(ctx, DisturbanceConfig(amplitude=0.0))
    assert src.GetOutputPort("d").Eval(ctx)[0] == 0.0


def test_other_trajectories_track():
    # 4 s (two waypoint segments, most of a sine period): the last second's error was 6.6e-4
    # (sinusoid) and 1.4e-3 rad (waypoints) at 4 s, 1.3e-5 and 4.7e-4 at 10 s, at half the cost
    sim = SimulationOptions(t_final=4.0)
    for kind in ("sinusoid", "waypoints"):
        r = simulate(KwanYeungConfig(trajectory=TrajectoryConfig(kind=kind), simulation=sim,
                                     initial=InitialState(on_surface=True)), name=kind)
        assert not r.diverged
        assert r.summary()["max_abs_e1"]["last_second"] < 0.01  # 1 % of the trajectory's size


def test_every_system_converts_to_autodiff_and_agrees():
    """Scalar conversion round trip: the AutoDiffXd diagram gives the float diagram's values."""
    system = build_kwan_yeung_diagram(KwanYeungConfig(initial=InitialState(q1=0.3, q2=1.0)))
    ctx = system.create_context()
    ctx.SetTime(0.8)
    ad = system.diagram.ToAutoDiffXd()
    ad_ctx = ad.CreateDefaultContext()
    ad_ctx.SetTimeStateAndParametersFrom(ctx)
    xd = system.diagram.EvalTimeDerivatives(ctx).CopyToVector()
    xd_ad = np.array([v.value() for v in ad.EvalTimeDerivatives(ad_ctx).CopyToVector()])
    assert np.allclose(xd, xd_ad, rtol=1e-14, atol=0)  # same arithmetic, same rounding
    for sub in system.diagram.GetSystems():
        ad_sub = ad.GetSubsystemByName(sub.get_name())
        assert type(ad_sub).__name__.endswith("AutoDiffXd𝓤")
        for i in range(sub.num_output_ports()):
            f = sub.get_output_port(i).Eval(sub.GetMyContextFromRoot(ctx))
            a = ad_sub.get_output_port(i).Eval(ad_sub.GetMyContextFromRoot(ad_ctx))
            assert np.allclose(f, [v.value() for v in a], rtol=1e-14, atol=1e-300)
        # and back to float through the AutoDiffXd copy
        assert ad_sub.ToScalarType[float]().num_output_ports() == sub.num_output_ports()


def test_dead_zone_freezes_adaptation_near_zero_error(surface_run):
    from flexjoint_drake import dead_zone_radius
    g = Gains()
    radius = dead_zone_radius(g)
    assert radius == pytest.approx(np.sqrt(2) * (0.1 / 25) / 10)  # formula for lambda = 1
    r = simulate(KwanYeungConfig(gains=g.replace(dead_zone=1e-3),
                                 initial=InitialState(q1dot=1.0, on_surface=True)), name="dz")
    inside = np.hypot(r["e1"], r["e1_dot"]) < 0.9e-3
    assert inside.sum() > 10
    # adaptation rates are exactly zero inside the zone
    assert np.all(r["theta_hat_1_dot"][inside] == 0.0) and np.all(r["theta_hat_2_dot"][inside] == 0.0)
    # once inside, the estimates stop drifting; without the zone they keep moving
    late = r.t >= 5.0
    drift = lambda res: abs(res["theta_hat_2"][late][-1] - res["theta_hat_2"][late][0])  # noqa: E731
    assert drift(r) < 0.1 * drift(surface_run)


def test_fd_of_logged_theta_hat_is_the_adaptation_law(fine_reaching_run):
    r = fine_reaching_run
    fd = central_difference(r.t, r["theta_hat_2"])
    # integrated state vs its logged rate: central-difference error h^2/6 |th'''|;
    # relative 1e-4 of the rate's range is far above that for a 1 ms log
    assert np.max(np.abs(fd - r["theta_hat_2_dot"][1:-1])) < 1e-4 * np.ptp(r["theta_hat_2_dot"])


def test_desired_trajectory_serves_one_joint_or_n_and_converts_to_autodiff():
    """One source for n = 1 and n > 1: with n configs the q1d port stacks 5 blocks of n
    entries, each joint's equal to the one-joint source's (the same function, exactly);
    the n-joint source converts to AutoDiffXd (derivative of q1d = q1d')."""
    from pydrake.autodiffutils import AutoDiffXd
    from flexjoint_drake.config import ConfigError
    from flexjoint_drake.trajectories import DesiredTrajectory
    configs = [TrajectoryConfig(), TrajectoryConfig(kind="sinusoid"), TrajectoryConfig(kind="waypoints")]
    many = DesiredTrajectory(configs)
    ctx = many.CreateDefaultContext()
    ctx.SetTime(1.3)
    blocks = many.get_output_port(0).Eval(ctx).reshape(5, 3)
    for i, cfg in enumerate(configs):
        one = DesiredTrajectory(cfg)
        c1 = one.CreateDefaultContext()
        c1.SetTime(1.3)
        assert np.array_equal(blocks[:, i], one.get_output_port(0).Eval(c1))
    ad = many.ToAutoDiffXd()
    actx = ad.CreateDefaultContext()
    actx.SetTime(AutoDiffXd(1.3, np.array([1.0])))
    out = ad.get_output_port(0).Eval(actx).reshape(5, 3)
    for i in range(3):   # AD is exact: rounding relative to the derivative's size
        assert out[0, i].derivatives()[0] == pytest.approx(out[1, i].value(), rel=1e-9, abs=1e-9)
    with pytest.raises(ConfigError, match="one per joint"):
        DesiredTrajectory([])


def test_disturbance_source_serves_one_joint_or_n():
    """One disturbance source for n = 1 and n > 1: with n configs the d / d_bound ports hold
    n entries (N copies with batch_size N, entry s n + j), each joint's equal to the one-joint
    source's; it converts to AutoDiffXd; a wrong number of configs is refused."""
    from pydrake.autodiffutils import AutoDiffXd
    from flexjoint_drake.config import ConfigError, DisturbanceConfig
    from flexjoint_drake.disturbance import DisturbanceSource
    configs = [DisturbanceConfig(amplitude=0.5), DisturbanceConfig(amplitude=0.2, frequency=3.0,
                                                                   phase=1.0, offset=-0.1)]
    many = DisturbanceSource(configs, batch_size=3)
    ctx = many.CreateDefaultContext()
    ctx.SetTime(0.7)
    d, bound = (many.get_output_port(i).Eval(ctx) for i in (0, 1))
    for j, cfg in enumerate(configs):
        one = DisturbanceSource(cfg)
        c1 = one.CreateDefaultContext()
        c1.SetTime(0.7)
        assert np.array_equal(d[j::2], np.full(3, one.get_output_port(0).Eval(c1)[0]))
        assert np.array_equal(bound[j::2], np.full(3, one.get_output_port(1).Eval(c1)[0]))
    ad = DisturbanceSource(configs).ToAutoDiffXd()
    actx = ad.CreateDefaultContext()
    actx.SetTime(AutoDiffXd(0.7, np.array([1.0])))
    out = ad.get_output_port(0).Eval(actx)
    # d' = A w cos(w t + phase): AD is exact, rounding relative to the value's size
    for j, cfg in enumerate(configs):
        expected = cfg.amplitude * cfg.frequency * np.cos(cfg.frequency * 0.7 + cfg.phase)
        assert out[j].derivatives()[0] == pytest.approx(expected, rel=1e-12, abs=1e-12)
    with pytest.raises(ConfigError, match="one per joint"):
        many.set_disturbance(many.CreateDefaultContext(), configs[0])
    with pytest.raises(ConfigError, match="one per joint"):
        DisturbanceSource([])
