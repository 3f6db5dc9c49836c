"""Step 2: sigma' = f + J^-1 (u - k z + d), f0, the bound F >= |f - f0|, the switching gain."""

import itertools

import numpy as np
import pytest

from flexjoint_drake import (KwanYeungConfig, NOMINAL, PAPER_BOX, PlantParameters,
                             SimulationOptions, build_kwan_yeung_diagram, simulate)
from flexjoint_drake.model import jerk_deviation_coefficients
from flexjoint_drake.verification import (box_plants, evaluate_ports, port_rate, random_states,
                                          time_derivatives)

from conftest import central_difference, central_difference_error_bound

SLIDING = ("sigma", "eta", "eta_dot", "k_s", "f0", "u")


def sampled(plant: PlantParameters, n: int = 40, seed: int = 0, off_surface: float = 2.0):
    """sigma' by AD along the closed loop, and the controller's signals, at random states."""
    rng = np.random.default_rng(seed)
    system = build_kwan_yeung_diagram(KwanYeungConfig(plant=plant, allow_outside_box=True))
    ctx = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(ctx), plant)
    t, x = random_states(system, ctx, rng, n, PAPER_BOX, off_surface=off_surface)
    xdot = time_derivatives(system, ctx, t, x)
    sigma_dot = port_rate(system, ctx, t, x, xdot, "controller", "sliding", 0)
    vals = evaluate_ports(system, ctx, t, x, ["controller.sliding", "reference.zd",
                                              "plant.measurement", "disturbance.d",
                                              "estimator.theta_hat"])
    sl = dict(zip(SLIDING, vals["controller.sliding"]))
    q1, q1dot, q1ddot, q2, q2dot = vals["plant.measurement"]
    return dict(sigma_dot=sigma_dot, z=q2 - q1, zdot=q2dot - q1dot, q1=q1, q1dot=q1dot,
                d=vals["disturbance.d"][0], F=vals["reference.zd"][3],
                th1=vals["estimator.theta_hat"][0], **sl)


def test_f0_is_sigma_dot_of_the_nominal_plant():
    """With the true plant = the nominal model, sigma' = f0 + J0^-1 (u - k0 z + d) exactly."""
    s = sampled(NOMINAL)
    pred = s["f0"] + (s["u"] - NOMINAL.k * s["z"] + s["d"]) / NOMINAL.J
    # both sides exact (AD vs formula); rounding relative to |terms| up to ~1e4
    assert np.max(np.abs(s["sigma_dot"] - pred) / np.maximum(1.0, np.abs(pred))) < 1e-9
    assert np.max(np.abs(s["sigma_dot"])) > 10.0


def test_f0_along_a_nominal_run(nominal_fine_run):
    """The same identity by central differences of the logged sigma along a run (1 ms log)."""
    r = nominal_fine_run
    pred = r["f0"] + (r["u"] - NOMINAL.k * (r["q2"] - r["q1"]) + r["d"]) / NOMINAL.J
    fd = central_difference(r.t, r["sigma"])
    # truncation bound h^2/6 |sigma'''| from the data, + integrator error (accuracy 1e-8
    # on states of size <= 1e2, divided by 2h = 2e-3: < 1e-3)
    tol = central_difference_error_bound(r.t, r["sigma"]) + 1e-3
    err = np.abs(fd - pred[1:-1])
    assert np.all(err <= tol), f"worst at t = {r.t[1:-1][np.argmax(err - tol)]:.3f} s"


@pytest.mark.parametrize("plant", [PlantParameters(1.1, 1.1, 15.0, 7.5), PlantParameters(0.9, 0.9, 5.0, 2.5),
                                   PlantParameters(0.9, 1.0, 15.0, 7.5)])
def test_structure_of_f_minus_f0(plant):
    """f - f0 = (lambda th1 + k_D) [(k/I - k0/I0) z' - (MgL/I - MgL0/I0) cos(q1) q1'] (reading guide)."""
    s = sampled(plant, seed=3)
    f = s["sigma_dot"] - (s["u"] - plant.k * s["z"] + s["d"]) / plant.J
    nom = NOMINAL
    expected = (1.0 * s["th1"] + 10.0) * ((plant.k / plant.I - nom.k / nom.I) * s["zdot"]
                                          - (plant.MgL / plant.I - nom.MgL / nom.I)
                                          * np.cos(s["q1"]) * s["q1dot"])
    # exact identity up to rounding of terms up to ~1e4
    assert np.max(np.abs((f - s["f0"]) - expected) / np.maximum(1.0, np.abs(f))) < 1e-9
    assert np.max(np.abs(expected)) > 1.0


def test_jerk_deviation_coefficients_cover_the_whole_box():
    """A_z, A_g are the max of |k/I - k0/I0|, |MgL/I - MgL0/I0| over a dense grid of the box."""
    a_z, a_g = jerk_deviation_coefficients(PAPER_BOX)
    grid = np.linspace(0, 1, 11)
    lo, hi = PAPER_BOX.lower, PAPER_BOX.upper
    best_z = best_g = 0.0
    for fi, fm, fk in itertools.product(grid, grid, grid):
        I = lo.I + fi * (hi.I - lo.I)
        MgL = lo.MgL + fm * (hi.MgL - lo.MgL)
        k = lo.k + fk * (hi.k - lo.k)
        best_z = max(best_z, abs(k / I - 5.0))
        best_g = max(best_g, abs(MgL / I - 10.0))
    assert a_z == pytest.approx(best_z, rel=1e-12)  # vertices are on the grid
    assert a_g == pytest.approx(best_g, rel=1e-12)
    # The print's 0.5 k0/I0 and 0.5 MgL0/I0 hold I at I0 and miss part of the box:
    assert a_z > 0.5 * 5.0 and a_g > 0.5 * 10.0


@pytest.mark.parametrize("plant", box_plants(PAPER_BOX, np.random.default_rng(0), 4))
def test_F_bounds_f_minus_f0_and_reaching_condition_at_sampled_states(plant):
    """For every plant of the box: |f - f0| <= F, and sigma sigma' <= -eps |sigma| outside the layer."""
    s = sampled(plant, n=30, seed=5)
    f = s["sigma_dot"] - (s["u"] - plant.k * s["z"] + s["d"]) / plant.J
    assert np.all(np.abs(f - s["f0"]) <= s["F"] * (1 + 1e-9) + 1e-9)  # rounding only
    outside = np.abs(s["sigma"]) > 0.1
    assert outside.sum() > 20
    eps = KwanYeungConfig().gains.eps
    lhs = s["sigma"][outside] * s["sigma_dot"][outside]
    # the derivation gives <= -(Jmax/J) eps |sigma|; exact, rounding relative to |lhs|
    assert np.all(lhs <= -eps * np.abs(s["sigma"][outside]) + 1e-9 * np.abs(lhs))


@pytest.fixture(scope="module")
def corner_runs():
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=3.0, log_period=2e-3, accuracy=1e-7))
    return [simulate(cfg.replace(plant=p), name=str(p.as_tuple())) for p in PAPER_BOX.corners()]


def test_reaching_condition_along_runs_at_box_corners(corner_runs, paper_run):
    """sigma sigma' <= -eps |sigma| outside the boundary layer along runs of all 16 corners.

    (The paper's true plant is one of the corners.) sigma' by central differences;
    samples whose neighbours lie inside the layer are skipped (the difference would
    straddle the kink of sat at |sigma| = delta).
    """
    assert any(r.config.plant == paper_run.config.plant for r in corner_runs)
    eps, delta = paper_run.config.gains.eps, paper_run.config.gains.delta
    for r in corner_runs:
        s = r["sigma"]
        fd = central_difference(r.t, s)
        tol = central_difference_error_bound(r.t, s) + 1e-3  # truncation + integrator error
        outside = (np.abs(s[:-2]) > delta) & (np.abs(s[1:-1]) > delta) & (np.abs(s[2:]) > delta)
        assert outside.sum() > 100
        margin = (np.sign(s[1:-1]) * fd + eps)[outside]
        assert np.all(margin <= tol[outside]), f"{r.name}: reaching condition fails"


def _joint_controller(values, switching="sat", batch_size=1, backend=None):
    from flexjoint_drake.config import Gains
    from flexjoint_drake.sliding import SlidingController
    return SlidingController(Gains(switching=switching), joints=values, detect_reaching=False,
                             batch_size=batch_size, backend=backend)


@pytest.fixture(params=["numpy", "kernel"])
def kernels(request):
    """The Backend of float calcs with or without the compiled per-entry kernels
    (flexjoint_drake._batch)."""
    from flexjoint_drake import Backend
    if request.param == "kernel":
        pytest.importorskip("numba")
    return Backend("numpy", kernels=request.param == "kernel")


@pytest.mark.parametrize("switching", ["sat", "sign"])
def test_one_sliding_controller_for_one_joint_or_n(switching, kernels):
    """The n-link arms use the one-link SlidingController with per-joint values: a 2-joint
    controller's ports equal two 1-joint controllers' entry by entry, bitwise (the same
    sliding_control on arrays, or per entry in the compiled kernel, instead of floats: the
    same IEEE operations per entry), and it converts to AutoDiffXd."""
    rng = np.random.default_rng(8)
    values = dict(phi=[25.0, 20.0], delta=[0.1, 0.05], eps=[10.0, 5.0], J0=[1.0, 0.5],
                  dJ=[0.1, 0.05], Jmax=[1.1, 0.55], k0=[20.0, 30.0], dk=[2.0, 0.0])
    both = _joint_controller(values, switching, backend=kernels)
    ctx = both.CreateDefaultContext()
    meas, zd, dbound = rng.standard_normal(10), rng.standard_normal(8), np.abs(rng.standard_normal(2))
    zd[6:] = np.abs(zd[6:])                                    # F >= 0
    for i, x in enumerate((meas, zd, dbound)):
        both.get_input_port(i).FixValue(ctx, x)
    out = both.get_output_port(1).Eval(ctx).reshape(6, 2)
    for j in range(2):
        one = _joint_controller({k: [v[j]] for k, v in values.items()}, switching, backend=kernels)
        c1 = one.CreateDefaultContext()
        for i, x in enumerate((meas.reshape(5, 2)[:, j], zd.reshape(4, 2)[:, j], dbound[j:j + 1])):
            one.get_input_port(i).FixValue(c1, x)
        assert np.array_equal(out[:, j], one.get_output_port(1).Eval(c1))
    assert set(both.parameters(ctx)) == {"phi", "delta", "eps", "J0", "dJ", "Jmax", "k0", "dk"}
    assert np.array_equal(both.parameters(ctx)["k0"], [20.0, 30.0])
    ad = both.ToAutoDiffXd()
    assert ad.get_output_port(1).size() == 12


def test_ensemble_of_n_joint_controllers_equals_each_sample(kernels):
    """batch_size 3 with 2 joints (entry s n + j: joint j of sample s) gives each sample's
    2-joint result bitwise: the kernel's joint index (i mod n) and the numpy path's tiling."""
    rng = np.random.default_rng(9)
    values = dict(phi=[25.0, 20.0], delta=[0.1, 0.05], eps=[10.0, 5.0], J0=[1.0, 0.5],
                  dJ=[0.1, 0.05], Jmax=[1.1, 0.55], k0=[20.0, 30.0], dk=[2.0, 0.0])
    N, n = 3, 2
    many = _joint_controller(values, batch_size=N, backend=kernels)
    ctx = many.CreateDefaultContext()
    meas, zd, dbound = (rng.standard_normal(5 * N * n), rng.standard_normal(4 * N * n),
                        np.abs(rng.standard_normal(N * n)))
    zd[3 * N * n:] = np.abs(zd[3 * N * n:])                    # F >= 0
    for i, x in enumerate((meas, zd, dbound)):
        many.get_input_port(i).FixValue(ctx, x)
    out = many.get_output_port(1).Eval(ctx).reshape(6, N, n)
    one = _joint_controller(values, backend=kernels)
    c1 = one.CreateDefaultContext()
    for s in range(N):
        for i, (x, k) in enumerate(((meas, 5), (zd, 4), (dbound, 1))):
            one.get_input_port(i).FixValue(c1, x.reshape(k, N, n)[:, s].ravel())
        assert np.array_equal(out[:, s].ravel(), one.get_output_port(1).Eval(c1))


@pytest.mark.parametrize("change, words", [
    (dict(delta=[0.1]), r"^sliding controller delta must have 2 entries \(one per joint\)"),
    (dict(delta=[0.1, -0.1]), r"^sliding controller delta must be finite and > 0, got \[0.1, -0.1\]"),
    (dict(dk=[0.0, float("nan")]), r"^sliding controller dk must be finite and >= 0, got \[0.0, nan\]"),
    (dict(extra=[1.0, 1.0]), "unknown"),
])
def test_sliding_joint_values_are_checked(change, words):
    from flexjoint_drake.config import ConfigError
    values = dict(phi=[25.0, 20.0], delta=[0.1, 0.05], eps=[10.0, 5.0], J0=[1.0, 0.5],
                  dJ=[0.1, 0.05], Jmax=[1.1, 0.55], k0=[20.0, 30.0], dk=[2.0, 0.0])
    with pytest.raises(ConfigError, match=words):
        _joint_controller({**values, **change})
    with pytest.raises(ConfigError, match="missing"):
        _joint_controller({k: v for k, v in values.items() if k != "eps"})


def test_reaching_witness_per_joint():
    """n joints share the one-link reaching witness: each joint's first |sigma_i| <= delta_i
    is recorded on its own, and the arm has reached when the last joint has."""
    from pydrake.systems.analysis import Simulator
    from flexjoint_drake.config import Gains
    from flexjoint_drake.sliding import SlidingController
    values = dict(phi=[25.0, 20.0], delta=[0.1, 0.05], eps=[10.0, 5.0], J0=[1.0, 0.5],
                  dJ=[0.1, 0.05], Jmax=[1.1, 0.55], k0=[20.0, 30.0], dk=[2.0, 0.0])
    ctrl = SlidingController(Gains(), joints=values)
    ctx = ctrl.CreateDefaultContext()
    ctrl.get_input_port(0).FixValue(ctx, np.zeros(10))              # at rest: z = 0
    zd = np.zeros(8)
    zd[1] = 1.0                                                     # joint 2: eta = -1, |sigma| = 20
    ctrl.get_input_port(1).FixValue(ctx, zd)
    ctrl.get_input_port(2).FixValue(ctx, np.zeros(2))
    assert np.all(np.isnan(ctrl.reaching_times(ctx)))
    sim = Simulator(ctrl, ctx)
    sim.Initialize()                                                # the initialization event
    reach = ctrl.reaching_times(sim.get_context())
    assert reach[0] == 0.0 and np.isnan(reach[1])
    assert np.isnan(ctrl.reaching_time(sim.get_context()))          # joint 2 has not reached
