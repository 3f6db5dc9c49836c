"""Spong's (1989) controller beside Kwan-Yeung: Fig. 2 divergence, tracking on a stiff joint,
the divergence guard on a second diagram, the summary contract and the CLI."""

import json
import math
import re

import numpy as np
import pytest
from pydrake.systems.framework import OutputPortIndex
from pydrake.systems.primitives import FirstOrderTaylorApproximation

from flexjoint_drake import (DivergenceBounds, DivergenceGuard, PAPER_BOX, SimulationOptions,
                             load_trajectory_csv, simulate)
from flexjoint_drake.cli import build_parser, config_from_args, main
from flexjoint_drake.comparison import comparison_configs
from flexjoint_drake.results import CSV_COLUMNS
from flexjoint_drake.spong import (SpongConfig, SpongController, SpongGains, build_spong_diagram,
                                   critical_fast_damping)

# A diverging run's state explodes; what must be true of the log up to the guard.
BOUND_PATTERN = (r"\|(q1|q1_dot|q2|q2_dot|theta_hat_[12]|u)\| = [0-9.e+]+( N m)? exceeds the bound "
                 r"[0-9.e+]+( N m)?")


@pytest.fixture(scope="session")
def spong_paper_run():
    """Spong's controller, default gains, on the paper's plant (k = 7.5)."""
    return simulate(SpongConfig(), name="spong_k7.5")


@pytest.fixture(scope="session")
def spong_stiff_run():
    return simulate(comparison_configs()["spong_k1600"], name="spong_k1600")


@pytest.fixture(scope="session")
def kwan_yeung_stiff_run():
    return simulate(comparison_configs()["kwan_yeung_k1600"], name="kwan_yeung_k1600")


def test_spong_diverges_on_the_paper_plant(spong_paper_run):
    """Fig. 2: the paper reports a blow-up within 5 s at k = 7.5; the guard stops it cleanly."""
    r = spong_paper_run
    assert r.diverged
    assert r.divergence_time < 5.0  # "within 5 s" (Fig. 2); well before the 10 s run ends
    assert re.fullmatch(BOUND_PATTERN, r.divergence_reason), r.divergence_reason
    # Not a crawl into a wall: the explosion is real (|u| grew by > 4 decades from ~50 N m).
    assert np.max(np.abs(r["u"])) > 1e6


def test_diverged_run_keeps_everything_logged_before(spong_paper_run, tmp_path):
    """No sample lost: the log runs from 0 to the divergence time at the log period, all finite."""
    r = spong_paper_run
    period = r.config.simulation.log_period
    n_expected = math.floor(r.divergence_time / period + 1e-9) + 1
    assert len(r.t) == n_expected
    assert r.t[-1] <= r.divergence_time < r.t[-1] + period
    np.testing.assert_allclose(np.diff(r.t), period, rtol=1e-9)  # uniform: nothing dropped
    for key in ("q1", "q1_dot", "q2", "q2_dot", "u", "theta_hat_1", "theta_hat_2", "V"):
        assert np.all(np.isfinite(r[key])), key
    cols = load_trajectory_csv(r.to_csv(tmp_path / "spong" / "trajectory.csv"))
    assert list(cols) == CSV_COLUMNS
    np.testing.assert_array_equal(cols["u_1"], r["u"])
    assert np.all(np.isnan(cols["sigma_1"]))  # no sliding variable in Spong's design


def test_spong_tracks_on_spongs_own_plant(spong_stiff_run):
    """k = 1600 (Spong's example): no divergence, and e1 settles to the disturbance's imprint.

    d = 0.5 sin t acts through the torque-level loop stiffness lambda K_D = 50
    N m/rad, which leaves |e1| ~ 0.5/50 = 0.01 rad: the bound.
    """
    r = spong_stiff_run
    assert not r.diverged
    assert r.summary()["max_abs_e1"]["last_second"] < 0.01


@pytest.mark.parametrize("which", ["paper", "stiff"])
def test_kwan_yeung_tracks_at_both_stiffnesses(which, paper_run, kwan_yeung_stiff_run):
    """Kwan-Yeung on the same two plants: no divergence; e1 under 1 % of the 1 rad step at the end."""
    r = paper_run if which == "paper" else kwan_yeung_stiff_run
    assert not r.diverged
    assert r.summary()["max_abs_e1"]["last_second"] < 0.01


def test_spong_summary_has_the_kwan_yeung_run_contract(spong_paper_run, paper_run):
    s, ref = spong_paper_run.summary(), paper_run.summary()
    assert set(ref) <= set(s)
    assert s["controller"] == "spong" and s["diverged"] is True
    assert s["divergence_time"] == pytest.approx(spong_paper_run.divergence_time)
    assert s["spong_gains"] == {"K_D": 50.0, "Kv": pytest.approx(2.0 * math.sqrt(10.0))}
    json.dumps(s, allow_nan=False)  # the contract: strict JSON


def test_default_fast_damping_is_critical_at_the_nominal_stiffness():
    """Kv = 2 J0 omega_f0: the nominal fast mode w'' + (Kv/J0) w' + k0 (1/I0 + 1/J0) w has a double root."""
    kv = critical_fast_damping(PAPER_BOX)
    nom = PAPER_BOX.nominal
    roots = np.roots([1.0, kv / nom.J, nom.k * (1.0 / nom.I + 1.0 / nom.J)])
    assert roots[0] == pytest.approx(roots[1], abs=1e-6)  # np.roots' error at a double root ~ sqrt(eps)
    assert SpongConfig().fast_damping == kv
    assert SpongConfig(gains=SpongGains(Kv=3.0)).fast_damping == 3.0


def test_spong_torque_law_jacobian_by_hand():
    """d u / d inputs of u = th1 a + th2 sin q1 - K_D r + Kv (q1' - q2'), via Drake's linearisation."""
    gains = SpongGains(K_D=7.0, Kv=3.0)
    ctl = SpongController(gains)
    ctx = ctl.CreateDefaultContext()
    meas = np.array([0.3, -0.4, 0.5, 0.7, 1.1])     # q1, q1', q1'', q2, q2'
    track = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.55, 0.6, 0.7])  # e1, e1', e1'', r, r', v, a, a'
    theta = np.array([2.5, 12.0, 0.1, 0.2])                       # th1, th2, th1', th2'
    for port, value in zip(range(3), (meas, track, theta)):
        ctl.get_input_port(port).FixValue(ctx, value)
    u = ctl.GetOutputPort("u").Eval(ctx)[0]
    q1, r, a = meas[0], track[3], track[6]
    assert u == pytest.approx(theta[0] * a + theta[1] * math.sin(q1) - 7.0 * r + 3.0 * (meas[1] - meas[4]))
    expected = {
        0: [theta[1] * math.cos(q1), 3.0, 0.0, 0.0, -3.0],
        1: [0.0, 0.0, 0.0, -7.0, 0.0, 0.0, theta[0], 0.0],
        2: [a, math.sin(q1), 0.0, 0.0],
    }
    u_port = OutputPortIndex(ctl.GetOutputPort("u").get_index())
    for port, row in expected.items():
        lin = FirstOrderTaylorApproximation(ctl, ctx, ctl.get_input_port(port).get_index(), u_port)
        np.testing.assert_allclose(lin.D(), [row], atol=1e-12)  # exact AD: round-off only


def test_divergence_guard_works_on_the_spong_diagram():
    """The guard reads any handle with plant, estimator, controller: non-finite and bound checks."""
    system = build_spong_diagram(SpongConfig())
    ctx = system.create_context()
    guard = DivergenceGuard(system, DivergenceBounds(torque=10.0))
    # At t = 0, r = -q1d'(0) = -1, so u = K_D = 50 N m: above a 10 N m bound.
    assert guard.check(ctx) == "|u| = 50 N m exceeds the bound 10 N m"
    system.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState([0.0, 0.0, math.nan, 0.0])
    assert guard.check(ctx) == "q2 is not finite (nan)"


def test_guard_bound_ends_a_spong_run_through_the_simulator():
    """A torque bound: the monitor ends the run at the first check that sees |u| > bound."""
    cfg = SpongConfig(simulation=SimulationOptions(
        t_final=2.0, divergence=DivergenceBounds(torque=60.0)))
    r = simulate(cfg)
    assert r.diverged and r.divergence_reason.startswith("|u| = ")
    assert np.max(np.abs(r["u"][:-1])) <= 60.0  # every logged sample before the trip is in bounds
    assert r.t[-1] <= r.divergence_time < 2.0


def test_cli_simulate_spong_takes_every_simulate_option(tmp_path):
    """Each option of ``simulate`` is accepted with --controller spong and lands in the config."""
    argv = ["simulate", "--model", "one-link", "--controller", "spong",
            "--stiffness", "8", "--link-inertia", "1.05", "--motor-inertia", "1.02", "--mgl", "12",
            "--allow-outside-box", "--box-k0", "6",
            "--q1-0", "0.1", "--q1dot-0", "0.2", "--q2-0", "0.3", "--q2dot-0", "0.4",
            "--theta-hat-0", "2.1", "11", "--on-surface",
            "--lambda", "1.5", "--kd", "12", "--gamma-inv", "2", "90", "--phi", "20",
            "--boundary-layer", "0.2", "--eps", "5", "--switching", "sign", "--dead-zone", "0.01",
            "--spong-kd", "40", "--kv", "20", "--zeta-f", "0.7",
            "--disturbance-amplitude", "0.3", "--disturbance-frequency", "2",
            "--disturbance-offset", "0.1", "--trajectory", "sinusoid", "--amplitude", "0.4",
            "--frequency", "1.5", "--t-final", "0.5", "--log-period", "0.05",
            "--integrator", "runge_kutta5", "--accuracy", "1e-5", "--fixed-step", "1e-3",
            "--out", str(tmp_path), "--name", "sp", "--no-plot"]
    parser = build_parser()
    simulate_parser = parser._subparsers._group_actions[0].choices["simulate"]
    given = {a for a in argv if a.startswith("--")}
    every = {s for act in simulate_parser._actions for s in act.option_strings if s.startswith("--")}
    # the argv above really uses every option of one link (--model-file and the n-link
    # options select or apply to n-link arms)
    from flexjoint_drake.simulate_options import N_LINK_ONLY
    n_link = {"--" + d.replace("_", "-") for d in N_LINK_ONLY}
    assert every - given == {"--help", "--model-file"} | n_link
    cfg = config_from_args(parser.parse_args(argv))
    assert isinstance(cfg, SpongConfig)
    assert cfg.plant.as_tuple() == (1.05, 1.02, 12.0, 8.0) and cfg.box.nominal.k == 6.0
    assert cfg.gains == SpongGains(lam=1.5, K_D=40.0, gamma_inv=(2.0, 90.0), Kv=20.0, zeta_f=0.7,
                                   dead_zone=0.01)
    assert cfg.theta_hat0 == (2.1, 11.0)
    assert (cfg.initial.q1, cfg.initial.q2dot) == (0.1, 0.4)
    assert cfg.disturbance.offset == 0.1 and cfg.trajectory.kind == "sinusoid"
    assert cfg.simulation.fixed_step == 1e-3 and cfg.simulation.integrator == "runge_kutta5"
    assert main(argv) == 0
    run = json.loads((tmp_path / "summary.json").read_text())["runs"]["sp"]
    assert run["controller"] == "spong" and run["t_end"] == pytest.approx(0.5)
    assert "closed_loop_eigenvalues" not in run  # a sinusoid does not settle: no operating point


def test_lyapunov_flexibility_term_is_the_rigid_torque_error(spong_paper_run):
    """V_s' + K_D e1'^2 + K_D lambda^2 e1^2 = r ((I + J) q1'' + MgL sin q1 - u_s) (derived in spong.py)."""
    r, p = spong_paper_run, spong_paper_run.config.plant
    rigid_error = r["r"] * ((p.I + p.J) * r["q1_ddot"] + p.MgL * np.sin(r["q1"]) - r["u_s"])
    early = r.t < 2.0  # before the blow-up, where both sides are O(1e3) at most
    scale = np.max(np.abs(rigid_error[early]))
    np.testing.assert_allclose(r["V_dot_flex"][early], rigid_error[early], rtol=0,
                               atol=1e-9 * scale)  # two evaluations of one identity: round-off


# ---------------------------------------------------------------------------
# Ensembles: Spong's loop on N plants in one diagram (Monte Carlo batches)
# ---------------------------------------------------------------------------

def _box_plants(n, seed=1):
    from flexjoint_drake import PlantParameters
    from flexjoint_drake.study import StudySpec
    spec = StudySpec(samples=n, seed=seed)
    return [PlantParameters(**spec.sample_parameters(i)) for i in range(n)]


def test_batched_spong_controller_is_the_one_sample_law_per_entry():
    """batch_size N: ports of N entries per signal (signal-major); entry i is the N = 1 law
    on sample i's inputs, bitwise; scalar conversion keeps the batch size."""
    gains = SpongGains(K_D=7.0, Kv=3.0)
    N = 3
    rng = np.random.default_rng(0)
    meas, track, theta = rng.normal(size=(5, N)), rng.normal(size=(8, N)), rng.normal(size=(4, N))
    batch = SpongController(gains, N)
    assert [batch.get_input_port(i).size() for i in range(3)] == [5 * N, 8 * N, 4 * N]
    assert [batch.GetOutputPort(n).size() for n in ("u", "spong")] == [N, 3 * N]
    ctx = batch.CreateDefaultContext()
    for port, value in enumerate((meas, track, theta)):
        batch.get_input_port(port).FixValue(ctx, value.ravel())
    u, sp = batch.GetOutputPort("u").Eval(ctx), batch.GetOutputPort("spong").Eval(ctx).reshape(3, N)
    one = SpongController(gains)
    assert one.GetOutputPort("u").size() == 1 and one.batch_size == 1
    for i in range(N):
        c1 = one.CreateDefaultContext()
        for port, value in enumerate((meas, track, theta)):
            one.get_input_port(port).FixValue(c1, value[:, i])
        assert one.GetOutputPort("u").Eval(c1)[0] == u[i]
        assert np.array_equal(one.GetOutputPort("spong").Eval(c1), sp[:, i])
    ad = batch.ToAutoDiffXd()
    assert ad.batch_size == N and ad.GetOutputPort("u").size() == N


@pytest.fixture(scope="module")
def spong_box_ensemble():
    """Six samples of the paper's box, t_final 3.5 s: about half diverge before the end."""
    from flexjoint_drake.spong import simulate_spong_ensemble
    cfg = SpongConfig(simulation=SimulationOptions(t_final=3.5), allow_outside_box=True)
    plants = _box_plants(6)
    return cfg, plants, simulate_spong_ensemble(cfg, plants)


def test_spong_ensemble_equals_each_sample_alone_bitwise(spong_box_ensemble):
    """Each sample of a batch evolves bitwise as alone (N = 1): e1, metrics, divergence."""
    from flexjoint_drake.ensemble import METRIC_NAMES
    from flexjoint_drake.spong import simulate_spong_ensemble
    cfg, plants, ens = spong_box_ensemble
    for i, p in enumerate(plants):
        one = simulate_spong_ensemble(cfg, [p])
        n = len(one.t)  # an N = 1 run stops at its divergence; the batch goes on
        assert np.array_equal(one.t, ens.t[:n])
        assert np.array_equal(one.e1[0], ens.e1[i, :n], equal_nan=True)
        assert np.all(np.isnan(ens.e1[i, n:]))
        assert np.array_equal(one.divergence_time, ens.divergence_time[i:i + 1], equal_nan=True)
        assert one.divergence_reason[0] == ens.divergence_reason[i]
        for m in METRIC_NAMES:
            assert np.array_equal(one.metrics[m], ens.metrics[m][i:i + 1], equal_nan=True), m
    for m in ("reaching_time", "V_rise_after_reaching"):  # no sliding surface
        assert np.all(np.isnan(ens.metrics[m]))


def test_one_spong_divergence_does_not_stop_the_others(spong_box_ensemble):
    """Diverged samples are frozen at their own times; the others run to t_final."""
    cfg, plants, ens = spong_box_ensemble
    T = cfg.simulation.t_final
    assert 0 < ens.diverged.sum() < len(plants)  # both kinds in this batch
    div = ens.divergence_time[ens.diverged]
    assert len(set(div)) == len(div) and np.all(div < T)  # each at its own time
    assert all(re.fullmatch(BOUND_PATTERN, ens.divergence_reason[i])
               for i in np.flatnonzero(ens.diverged))
    assert ens.t[-1] == pytest.approx(T)
    for i in np.flatnonzero(~ens.diverged):  # survivors: whole log, all metrics
        assert np.all(np.isfinite(ens.e1[i])) and ens.divergence_reason[i] is None
        assert np.isfinite(ens.metrics["max_abs_e1_last_second"][i])
    for i in np.flatnonzero(ens.diverged):  # metrics up to the divergence; e1 NaN after it
        assert np.isfinite(ens.metrics["max_abs_e1"][i])
        after = ens.t > ens.divergence_time[i]
        assert np.any(after) and np.all(np.isnan(ens.e1[i, after]))


def test_spong_reused_ensemble_diagram_is_bitwise_fresh(spong_box_ensemble):
    from flexjoint_drake.spong import build_spong_ensemble_system, simulate_spong_ensemble
    cfg, plants, ens = spong_box_ensemble
    system = build_spong_ensemble_system(cfg, plants[3:])
    simulate_spong_ensemble(cfg, plants[3:], system=system)
    reused = simulate_spong_ensemble(cfg, plants[:3], system=system)
    assert np.array_equal(reused.e1, ens.e1[:3], equal_nan=True)
    assert np.array_equal(reused.divergence_time, ens.divergence_time[:3], equal_nan=True)
    with pytest.raises(ValueError, match="built for 3 samples"):
        simulate_spong_ensemble(cfg, plants[:2], system=system)


def test_montecarlo_spong_sample_rerun_alone_equals_its_row(tmp_path):
    """Spong runs in batches now: a sample re-run alone (N = 1) gives its samples.csv row."""
    from flexjoint_drake import KwanYeungConfig
    from flexjoint_drake.study import StudySpec, load_samples, run_study, sample_rows
    spec = StudySpec(samples=5, seed=1, controllers=("kwan_yeung", "spong"),
                     base=KwanYeungConfig(simulation=SimulationOptions(t_final=3.5)))
    run_study(spec, tmp_path, batch_size=5, progress=False, plot=False)
    lines = (tmp_path / "samples.csv").read_text().splitlines()[1:]
    data = load_samples(tmp_path)
    status = data["status"][data["controller"] == "spong"]
    assert "diverged" in status and "ok" in status
    for i in range(spec.samples):
        assert sample_rows(spec, i).splitlines() == lines[2 * i:2 * i + 2], i
