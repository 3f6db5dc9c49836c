"""Linearisation of the closed loops (Drake's Taylor approximation / AutoDiffXd), its agreement
with hand-derived Jacobians and with the growth rate of simulations, the stability map, and
scalar conversion of every system."""

import json
import math

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd
from pydrake.systems.framework import OutputPortSelection
from pydrake.systems.primitives import FirstOrderTaylorApproximation

from flexjoint_drake import FlexibleJointPlant, TRUE_PLANT, SimulationOptions
from flexjoint_drake.analysis import (_set_adaptation, linearizable_loop, config_for_stiffness,
                                      eigenvalue_record, growth_rate, linearize_closed_loop,
                                      operating_point, stability_map, stiffness_box,
                                      taylor_jacobian)
from flexjoint_drake.cli import main
from flexjoint_drake.simulation import advance

PLANT_STATES = ("q1", "q1_dot", "q2", "q2_dot")


def test_plant_linearisation_matches_the_hand_derived_jacobian():
    """(3.1) about any state: A and B of the plant alone, via FirstOrderTaylorApproximation."""
    p = TRUE_PLANT
    plant = FlexibleJointPlant(p)
    ctx = plant.CreateDefaultContext()
    x = np.array([0.7, -0.3, 1.9, 0.4])
    ctx.SetContinuousState(x)
    plant.GetInputPort("u").FixValue(ctx, [2.0])
    plant.GetInputPort("d").FixValue(ctx, [0.1])
    lin = FirstOrderTaylorApproximation(plant, ctx, plant.GetInputPort("u").get_index(),
                                        OutputPortSelection.kNoOutput)
    I, J, MgL, k = p.as_tuple()
    A = [[0, 1, 0, 0],
         [-(k + MgL * math.cos(x[0])) / I, 0, k / I, 0],
         [0, 0, 0, 1],
         [k / J, 0, -k / J, 0]]
    np.testing.assert_allclose(lin.A(), A, atol=1e-14)         # AD is exact: round-off only
    np.testing.assert_allclose(lin.B(), [[0], [0], [0], [1 / J]], atol=1e-14)


@pytest.fixture(scope="module")
def spong_lin():
    return linearize_closed_loop(config_for_stiffness("spong", 7.5))


def test_spong_operating_point_is_the_settled_equilibrium(spong_lin):
    """q1 = 1, the spring holds gravity, theta_hat_2 = MgL (e1 = 0), all derivatives 0."""
    p = TRUE_PLANT
    op = dict(zip(spong_lin.state_names, spong_lin.x0))
    assert op["q1"] == pytest.approx(1.0, abs=1e-12)
    assert op["q2"] == pytest.approx(1.0 + p.MgL * math.sin(1.0) / p.k, abs=1e-12)
    assert op["theta_hat_2"] == pytest.approx(p.MgL, abs=1e-10)
    assert spong_lin.residual < 1e-12


def test_spong_closed_loop_jacobian_by_hand(spong_lin):
    """Estimates frozen at (I+J, MgL): u = th1 a + th2 sin q1 - K_D r + Kv (q1' - q2'), with
    a = -lambda q1', r = q1' + lambda (q1 - 1) at the settled point."""
    p, cfg = TRUE_PLANT, config_for_stiffness("spong", 7.5)
    I, J, MgL, k = p.as_tuple()
    g, Kv = cfg.gains, cfg.fast_damping
    th1, th2, c = I + J, MgL, math.cos(1.0)
    du = [th2 * c - g.K_D * g.lam, -th1 * g.lam - g.K_D + Kv, 0.0, -Kv]   # d u / d x
    A = np.array([[0, 1, 0, 0],
                  [-(k + MgL * c) / I, 0, k / I, 0],
                  [0, 0, 0, 1],
                  [(du[0] + k) / J, du[1] / J, (du[2] - k) / J, du[3] / J]])
    np.testing.assert_allclose(spong_lin.A_frozen, A, atol=1e-12)  # exact AD, round-off only
    assert spong_lin.method == "FirstOrderTaylorApproximation"


def test_taylor_approximation_and_autodiff_jacobian_agree():
    """Drake's FirstOrderTaylorApproximation and the direct AutoDiffXd route: same A."""
    system = linearizable_loop(config_for_stiffness("spong", 7.5))
    ctx = operating_point(system).context
    f1, A1 = taylor_jacobian(system, ctx, "taylor")
    f2, A2 = taylor_jacobian(system, ctx, "autodiff")
    np.testing.assert_allclose(A1, A2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f1, f2, rtol=0, atol=1e-12)
    # Kwan-Yeung's linearisation diagram has no reaching-time witness, so Drake's tool applies
    kwan = linearizable_loop(config_for_stiffness("kwan-yeung", 7.5))
    kctx = operating_point(kwan).context
    _, K1 = taylor_jacobian(kwan, kctx, "taylor")
    _, K2 = taylor_jacobian(kwan, kctx, "autodiff")
    np.testing.assert_allclose(K1, K2, rtol=1e-12, atol=1e-9)  # same AD, entries up to ~1e4
    # a diagram with the witness's discrete state is refused (Drake's tool would abort)
    from flexjoint_drake import build_kwan_yeung_diagram
    witness = build_kwan_yeung_diagram(config_for_stiffness("kwan-yeung", 7.5))
    with pytest.raises(ValueError, match="only continuous"):
        taylor_jacobian(witness, witness.create_context(), "taylor")


def test_kwan_yeung_operating_point_lies_inside_the_boundary_layer():
    """k != k0 needs sigma != 0 at rest (J0 k_s sat(sigma/delta) = (k0 - k) z): inside |sigma| < delta."""
    cfg = config_for_stiffness("kwan-yeung", 7.5)
    system = linearizable_loop(cfg)
    ctx = operating_point(system).context
    sliding = system.controller.GetOutputPort("sliding").Eval(system.controller.GetMyContextFromRoot(ctx))
    sigma, k_s = sliding[0], sliding[3]
    x = system.plant.GetMyContextFromRoot(ctx).get_continuous_state_vector().CopyToVector()
    z = x[2] - x[0]
    assert 0.0 < abs(sigma) < cfg.gains.delta
    assert x[0] == pytest.approx(1.0, abs=1e-12)
    box = cfg.box
    assert box.nominal.J * k_s * sigma / cfg.gains.delta == pytest.approx(
        (box.nominal.k - cfg.plant.k) * z, rel=1e-9)


@pytest.mark.parametrize("controller", ["spong", "kwan-yeung"])
def test_kinks_and_conventions(controller):
    """Spong's loop is smooth at the operating point (one-sided Jacobians identical); Kwan-Yeung's
    k_s has |z'|, |q1'|, |f0| kinks there, which move its dominant eigenvalue by < 0.2 %."""
    lin = linearize_closed_loop(config_for_stiffness(controller, 7.5))
    lo, hi = lin.one_sided_max_real
    assert lo <= lin.max_real <= hi
    spread = 1e-12 if controller == "spong" else 2e-3 * abs(lin.max_real)
    assert hi - lo <= spread


def _perturbed_growth(controller, k, adaptive, duration):
    """Start at the operating point plus 1e-7 along the dominant mode; fit the log-amplitude slope."""
    cfg = config_for_stiffness(controller, k)
    cfg = cfg.replace(disturbance=cfg.disturbance.replace(amplitude=0.0))
    system = linearizable_loop(cfg, log_period=1e-3)
    lin = linearize_closed_loop(system, one_sided=False)
    ctx = operating_point(system).context
    x0 = ctx.get_continuous_state_vector().CopyToVector()
    _, v = lin.dominant_eigenvector(adaptive=adaptive)
    dx = np.zeros_like(x0)
    if adaptive:
        dx[:] = v.real
    else:
        dx[[lin.state_names.index(n) for n in PLANT_STATES]] = v.real
    ctx.SetContinuousState(x0 + 1e-7 * dx / np.linalg.norm(dx))
    _set_adaptation(system, ctx, adaptive)
    outcome = advance(system, ctx, SimulationOptions(t_final=ctx.get_time() + duration,
                                                     log_period=1e-3, accuracy=1e-9))
    assert not outcome.diverged
    log = system.logs["measurement"].FindLog(ctx)
    dq1 = log.data()[0] - x0[0]
    return lin, growth_rate(log.sample_times(), dq1), float(np.max(np.abs(dq1)))


@pytest.mark.parametrize("adaptive", [False, True], ids=["frozen", "adaptive"])
def test_eigenvalue_predicts_the_simulated_growth_rate_of_spongs_loop(adaptive):
    """k = 7.5: the unstable mode's Re(lambda) is the log-amplitude slope of the nonlinear run.

    Started on the dominant eigenvector the other modes are not excited, and
    the peaks of |dq1| are spaced by half a period, so their log slope is Re
    lambda exactly for the linear dynamics. What remains is the nonlinearity,
    relative size ~ amplitude (< 1e-3 here), and the integration error
    (accuracy 1e-9): 1e-3 relative covers both with margin.
    """
    lin, slope, amplitude = _perturbed_growth("spong", 7.5, adaptive, duration=4.0)
    expected = lin.max_real_adaptive if adaptive else lin.max_real
    assert expected > 1.0                      # unstable, as Fig. 2 says
    assert amplitude < 1e-3                    # stayed in the linear regime
    assert slope == pytest.approx(expected, rel=1e-3)


def test_kwan_yeung_decay_rate_matches_its_slowest_mode():
    """k = 7.5, estimates frozen: the slowest mode (~ -lambda) is the decay rate of the run.

    The kinks of k_s make the vector field one-sided at the operating point:
    a real mode keeps q1' and z' of one sign, so the decay is set by the
    Jacobian on that side; the slope must lie in the one-sided range (plus
    the 1e-3 relative allowance of the test above).
    """
    lin = linearize_closed_loop(config_for_stiffness("kwan-yeung", 7.5))
    _, slope, _ = _perturbed_growth("kwan-yeung", 7.5, False, duration=3.0)
    lo, hi = lin.one_sided_max_real
    assert lo * (1 + 1e-3) <= slope <= hi * (1 - 1e-3)


def test_stability_map_separates_the_two_designs(tmp_path, capsys):
    """Coarse sweep, through the CLI: Spong unstable on soft joints and stable on Spong's own,
    Kwan-Yeung stable everywhere; JSON and PNG written, a progress line per point."""
    assert main(["stability-map", "--k-min", "7.5", "--k-max", "1600", "--points", "2",
                 "--t-final", "3", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "stability_map.json").read_text())
    assert (tmp_path / "stability_map.png").stat().st_size > 10_000
    spong, kwan = doc["controllers"]["spong"], doc["controllers"]["kwan-yeung"]
    assert [p["k"] for p in spong] == pytest.approx([7.5, 1600.0])
    assert spong[0]["max_real"] > 0 and spong[0]["diverged"]
    assert spong[1]["max_real"] < 0 and not spong[1]["diverged"]
    assert all(p["max_real"] < 0 and p["max_real_adaptive"] < 0 and not p["diverged"] for p in kwan)
    assert doc["threshold"] == {"kwan-yeung": 7.5, "spong": 1600.0}
    out = capsys.readouterr().out
    assert out.count("] spong k = ") == 2 and out.count("] kwan-yeung k = ") == 2


def test_stability_map_without_simulation_is_eigenvalues_only():
    res = stability_map([2.0, 5000.0], controllers=("spong",), simulate=False)
    pts = res["controllers"]["spong"]
    assert "diverged" not in pts[0]
    assert pts[0]["max_real"] > 0 > pts[1]["max_real"]   # soft unstable, very stiff stable
    assert len(pts[0]["eigenvalues"]) == 4


def test_eigenvalue_record_only_for_settling_trajectories():
    cfg = config_for_stiffness("spong", 7.5)
    rec = eigenvalue_record(cfg)
    assert rec["closed_loop_max_real"] == pytest.approx(max(re for re, _ in rec["closed_loop_eigenvalues"]))
    assert eigenvalue_record(cfg.replace(trajectory=cfg.trajectory.replace(kind="sinusoid"))) == {}


def test_stiffness_box_keeps_the_papers_relative_place():
    assert stiffness_box(7.5) == config_for_stiffness("kwan-yeung", 7.5).box
    box = stiffness_box(1600.0)
    assert (box.lower.k, box.nominal.k, box.upper.k) == pytest.approx((1600 / 3, 1600 / 1.5, 1600))


@pytest.mark.parametrize("controller", ["kwan-yeung", "spong"])
def test_scalar_conversion_round_trip_of_every_system(controller):
    """Every system of both diagrams converts float -> AutoDiffXd -> float, and the converted
    diagrams compute the same derivatives (AutoDiffXd values) as the original."""
    cfg = config_for_stiffness(controller, 7.5)
    system = linearizable_loop(cfg)
    for leaf in system.diagram.GetSystems():
        ad = leaf.ToAutoDiffXd()
        back = ad.ToScalarType[float]()
        assert type(back) is type(leaf), leaf.get_name()
        assert back.num_continuous_states() == leaf.num_continuous_states()
        assert back.num_numeric_parameter_groups() == leaf.num_numeric_parameter_groups()
        for i in range(leaf.num_numeric_parameter_groups()):
            np.testing.assert_array_equal(
                back.CreateDefaultContext().get_numeric_parameter(i).CopyToVector(),
                leaf.CreateDefaultContext().get_numeric_parameter(i).CopyToVector())
    ctx = system.create_context()
    ctx.SetTime(0.37)
    rng = np.random.default_rng(0)
    ctx.SetContinuousState(ctx.get_continuous_state_vector().CopyToVector()
                           + 0.1 * rng.standard_normal(ctx.num_continuous_states()))
    xdot = system.diagram.EvalTimeDerivatives(ctx).CopyToVector()
    for diagram in (system.diagram.ToAutoDiffXd(), system.diagram.ToAutoDiffXd().ToScalarType[float]()):
        c = diagram.CreateDefaultContext()
        c.SetTimeStateAndParametersFrom(ctx)
        got = diagram.EvalTimeDerivatives(c).CopyToVector()
        values = np.array([g.value() if isinstance(g, AutoDiffXd) else g for g in got])
        np.testing.assert_allclose(values, xdot, rtol=1e-14, atol=1e-14)  # same arithmetic


@pytest.mark.parametrize("factor, stable", [(0.98, False), (1.02, True)])
def test_routh_bound_on_the_fast_damping_for_stiff_joints(factor, stable):
    """spong.py's Routh condition: as k -> infinity the frozen loop needs Kv > J (lambda + K_D/(I+J)).

    At k = 1e5 the O(1/k) corrections to the bound are ~1e-5 relative, far
    inside the +/- 2 % bracket tested here.
    """
    from flexjoint_drake.spong import SpongGains
    p, g = TRUE_PLANT, SpongGains()
    bound = p.J * (g.lam + g.K_D / (p.I + p.J))
    cfg = config_for_stiffness("spong", 1e5, spong_gains=SpongGains(Kv=factor * bound))
    assert (linearize_closed_loop(cfg, one_sided=False).max_real < 0.0) is stable


def test_stability_map_figure_names_the_reference_stiffnesses_off_the_curves(tmp_path):
    """The paper's k = 7.5 and Spong's k = 1600 are named on a top axis, not written along
    their verticals through the curves; one legend; the PNG is a real picture."""
    from flexjoint_drake.analysis import plot_stability_map
    ks = np.geomspace(2.0, 5000.0, 5)
    pts = lambda re, div: [dict(k=k, max_real=r, max_real_adaptive=r + 0.3, diverged=d)  # noqa: E731
                           for k, r, d in zip(ks, re, div)]
    result = {"controllers": {"kwan-yeung": pts([-1.0] * 5, [False] * 5),
                              "spong": pts([1.3, 1.6, -0.5, -1.0, -1.0], [True, True] + [False] * 3)},
              "spong_gains": {"K_D": 50.0, "Kv": None, "zeta_f": 1.0}}
    fig = plot_stability_map(result, tmp_path / "map.png")
    ax, = [a for a in fig.axes if a.get_legend() is not None]
    assert not ax.texts                                  # nothing written inside the axes
    names = [t.get_text() for a in ax.child_axes for t in a.get_xticklabels()]  # the top axis
    assert names == ["paper\nk = 7.5", "Spong's example\nk = 1600"]
    assert (tmp_path / "map.png").stat().st_size > 30_000
    import matplotlib.pyplot as plt
    plt.close(fig)
