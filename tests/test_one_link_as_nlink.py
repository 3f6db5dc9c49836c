"""The paper's one-link example (Section 3, Case 2) through the generic n-link path.

The n = 1, p = 2 instance: the pendulum URDF of flexjoint_drake.rigid.pendulum
(theta_r = [MgL, I], Y = [sin q1, a]) in an NLinkConfig made by
nlink.one_link.one_link_nlink_config from KwanYeungConfig(), run by the same
flexjoint_drake.simulate as the one-link closed forms.

Measured with ``python -m flexjoint_drake.comparison`` (compare_one_link_paths; the
fixtures below make the same runs), the paper's 10 s run, RK3 at 1e-6, default backend:

    f_bound      steps   reaching [s]   max|de1| [rad]  max|du| [N m]  last-1 s max|e1|
    one-link     2449    8.640          -               -              7.554e-3
    "vertices"   2449    8.640          1.6e-14         7.0e-11        7.554e-3
    "certified"  2293    none (10.25)   6.1e-2          6.6            8.943e-3
    "linear"     2584    5.125          1.4e-1          9.2            1.07e-4
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from flexjoint_drake import KwanYeungConfig, build_closed_loop, simulate
from flexjoint_drake.config import (ConfigError, DisturbanceConfig, Gains, InitialState, NOMINAL,
                                    SimulationOptions, TRUE_PLANT, TrajectoryConfig)
from flexjoint_drake.nlink.one_link import PAPER_ORDER, one_link_nlink_config
from flexjoint_drake.rigid import ModelError
from flexjoint_drake.rigid.pendulum import one_link_arm, one_link_urdf

# only the first-order bound warns here ("vertices" on one joint is a proof: test below)
pytestmark = pytest.mark.filterwarnings("ignore:f_bound='linear':UserWarning")


def _flat(x):
    return np.asarray(x, float).reshape(len(x), -1)[:, 0]


@pytest.fixture(scope="module")
def runs():
    """The paper's run on both paths: one-link closed forms, n-link with the one-link F
    ("vertices"), n-link with its default F ("certified")."""
    paper = KwanYeungConfig()
    return {"one-link": simulate(paper),
            "vertices": simulate(one_link_nlink_config(paper)),
            "certified": simulate(one_link_nlink_config(paper, f_bound="certified"))}


def test_pendulum_urdf_is_the_papers_one_link_model():
    """D = I, C = 0, G = MgL sin q1 and the base parameters theta_r = [MgL, I] with
    Y = [sin q1, a] (the paper's Y = [a, sin q1] permuted). Tolerance 1e-12: the regressor
    and Drake's dynamics are O(10) sums in double precision (~1e-15 relative)."""
    arm = one_link_arm(TRUE_PLANT)
    reg = arm.rigid.regressor_model
    assert reg.n_theta == 2
    assert np.allclose(arm.rigid.theta(), [TRUE_PLANT.MgL, TRUE_PLANT.I], rtol=1e-12, atol=0)
    assert np.allclose(arm.rigid.theta()[PAPER_ORDER] / arm.K[0], TRUE_PLANT.theta, rtol=1e-12)
    rng = np.random.default_rng(3)
    q, qdot, v, a = rng.uniform(-3, 3, (4, 20, 1))
    Y = reg(q, qdot, v, a)
    assert np.allclose(Y[..., 0, 0], np.sin(q[:, 0]), rtol=0, atol=1e-12)
    assert np.allclose(Y[..., 0, 1], a[:, 0], rtol=0, atol=1e-12)
    assert np.allclose(arm.rigid.gravity(q)[:, 0], TRUE_PLANT.MgL * np.sin(q[:, 0]), atol=1e-12)
    assert np.allclose(arm.rigid.mass_matrix(q)[:, 0, 0], TRUE_PLANT.I, rtol=1e-12)
    assert np.allclose(arm.rigid.coriolis_times(q, qdot, v), 0.0, atol=1e-12)
    assert np.all(arm.J == TRUE_PLANT.J) and np.all(arm.K == TRUE_PLANT.k)


def test_known_zero_parameter_is_what_makes_p_two_and_is_checked():
    """Without the known zero m cz, a URDF link has three base parameters (m cx, m cz,
    Iyy); with it, a lumped vector whose m cz is not 0 is refused (Y theta = W pi would
    not hold)."""
    from flexjoint_drake.rigid import MultibodyArm
    full = MultibodyArm.from_string(one_link_urdf(1.0, 10.0), gravity=[0, 0, -1.0])
    assert full.regressor_model.n_theta == 3
    arm = one_link_arm(NOMINAL).rigid
    pi = arm.lumped_parameters()
    pi[arm.chain.parameter_names.index("link1.mcz")] = 0.3
    with pytest.raises(ModelError, match=r"assumes link1\.mcz = 0"):
        arm.theta(pi)
    with pytest.raises(ModelError, match="no lumped parameter 'link1.mzz'"):
        arm.assume_zero(["link1.mzz"])


def test_nlink_path_with_the_one_link_bound_reproduces_the_papers_run(runs):
    """Same equations, same integrator and, as measured, the same 2449 steps: the two paths
    differ only by the order of floating-point operations (closed forms vs the regressor,
    a 1 x 1 solve), measured max |de1| 1.6e-14 rad, |du| 7.0e-11 N m, |dsigma| 2.2e-12,
    |dtheta_hat| 2.7e-13, |dV| 1.6e-13 (default backend, compiled CasADi laws; the numpy
    laws: |de1| 2.9e-14, |du| 3.0e-11, 11 s a run, so not run here). Tolerances 1e-9 (e1, theta_hat, V) and 1e-7 (u,
    sigma: ~1e2 times larger signals whose sliding gain amplifies rounding) leave >1e3
    margin and are far below any formula difference: the certified F alone moves e1 by
    6e-2 (next test), gamma_inv in the wrong order by 8e-2."""
    a, b = runs["one-link"], runs["vertices"]
    assert np.array_equal(a.t, b.t) and a.steps == b.steps
    assert b.signals["e1"].shape == a.t.shape       # one joint: (T,) signals, as one link
    for name, tol in (("e1", 1e-9), ("V", 1e-9), ("u", 1e-7), ("sigma", 1e-7), ("k_s", 1e-7)):
        diff = np.max(np.abs(_flat(a.signals[name]) - _flat(b.signals[name])))
        assert diff < tol, (name, diff)
    th_a = np.column_stack([a.signals["theta_hat_1"], a.signals["theta_hat_2"]])
    th_b = np.asarray(b.signals["theta_hat"])[:, :2][:, PAPER_ORDER]
    assert np.max(np.abs(th_a - th_b)) < 1e-9
    # the same witness function: reaching times equal to the event isolation's rounding
    assert abs(a.reaching_time - b.reaching_time) < 1e-9


# (one-link config, tolerance on max |de1| [rad], on max |du| / max |u|), each measured by
# the test's own comparison (session of this file; default backend):
_OPTIONS = {
    # Remark 2 dead zone, radius 0.05, entered in 45 % of the samples: the adaptation flag
    # is discontinuous in the state, so a rounding-level difference in ||[e1, e1']|| at a
    # crossing shifts a switch; measured |de1| 5.1e-11, |du| 2.9e-6 (2.0e-7 of max |u|)
    "dead zone": (dict(gains=Gains(dead_zone=0.05)), 1e-8, 1e-5),
    # sigma(0) = 0 start: a 3.5e4 N m torque spike in the first steps, where the error
    # control picks 3 steps more on one path (5594 vs 5591); |de1| 7.6e-12,
    # |du| 2.9e-3 (8.3e-8 of max |u|, at t = 0.01 s)
    "on surface": (dict(initial=InitialState(on_surface=True), simulation=SimulationOptions(
        t_final=4.0)), 1e-8, 1e-5),
    # the smooth cases: same steps, rounding only; |de1| <= 1.0e-13, |du| <= 1.9e-12 of max |u|
    "sinusoid, d offset, theta_hat(0)": (dict(
        trajectory=TrajectoryConfig(kind="sinusoid"), disturbance=DisturbanceConfig(offset=0.2),
        initial=InitialState(theta_hat=(0.3, 2.5)), simulation=SimulationOptions(t_final=4.0)),
        1e-9, 1e-8),
    "q1(0) = 0.4": (dict(initial=InitialState(q1=0.4, q2=0.4),
                         simulation=SimulationOptions(t_final=4.0)), 1e-9, 1e-8),
    # a moving link and a loaded, moving motor at t = 0 (start "given"): the same steps
    # (3115), rounding only; |de1| 7.1e-15, |du| 8.3e-13 of max |u|
    "q1'(0), q2(0), q2'(0) given": (dict(initial=InitialState(q1=0.2, q1dot=0.5, q2=0.3,
                                                               q2dot=-0.2),
                                         simulation=SimulationOptions(t_final=4.0)), 1e-9, 1e-8),
    # ideal sgn at the fixed step 2e-4 s: |de1| 1.1e-16, |du| 1.8e-14 of max |u|
    "sign": (dict(gains=Gains(switching="sign"), simulation=SimulationOptions(t_final=1.0)),
             1e-9, 1e-8),
}


@pytest.mark.parametrize("case", list(_OPTIONS))
def test_every_one_link_option_maps_onto_the_same_run(case):
    """Dead zone, start on the surface, other trajectory / disturbance / estimates, another
    q1(0), sgn switching: the translated n-link run is the one-link run (tolerances and
    measured values at _OPTIONS; a formula difference is >= 1e-3 rad, as the certified F's
    6e-2). Both paths keep the same reaching time (witness, same isolation)."""
    changes, tol_e1, tol_u = _OPTIONS[case]
    paper = KwanYeungConfig(**changes)
    a, b = simulate(paper), simulate(one_link_nlink_config(paper))
    assert np.max(np.abs(_flat(a.signals["e1"]) - _flat(b.signals["e1"]))) < tol_e1
    du = np.max(np.abs(_flat(a.signals["u"]) - _flat(b.signals["u"])))
    assert du < tol_u * np.max(np.abs(a.signals["u"]))
    assert (a.reaching_time is None) == (b.reaching_time is None)
    if a.reaching_time is not None:
        # measured <= 3.5e-11 s (dead zone); 1e-6 s: far below a step (>= 1e-4 s here)
        assert abs(a.reaching_time - b.reaching_time) < 1e-6


@pytest.mark.parametrize("f_bound", ["vertices", "certified"])
def test_nlink_path_tracks_the_papers_trajectory(runs, f_bound):
    """max |e1| over the last second (t in [9, 10] s of q1d = 1 - e^-t): measured 7.55e-3 rad
    (vertices, = the one-link run) and 8.94e-3 rad (certified, not yet in the boundary
    layer at 10 s). Bound 1.5e-2 rad (1.5 % of the 1 rad move, twice the paper run's own
    value): a run that adapts the wrong parameters (gamma_inv not permuted to the
    regressor's order) is measured at 8.0e-2 and fails it."""
    r = runs[f_bound]
    assert not r.diverged
    e1 = _flat(r.signals["e1"])
    assert np.max(np.abs(e1[r.t >= r.t[-1] - 1.0])) < 1.5e-2


def test_certified_bound_is_a_different_valid_run(runs):
    """The n-link default F (certified) is smaller than the one-link F where z' and
    cos q1 q1' share a sign, so k_s is smaller and the reaching phase slower: measured
    max |de1| = 6.1e-2 rad against the paper's run, reaching after 10 s (10.25 s in a 30 s
    run) instead of 8.64 s. A difference > 1e-2 rad (6x below the measured one) shows the
    choice of bound is not cosmetic; the reaching condition it keeps is checked at matched
    states in the next test."""
    a, c = runs["one-link"], runs["certified"]
    assert c.reaching_time is None and a.reaching_time == pytest.approx(8.64, abs=0.01)
    e_a, e_c = _flat(a.signals["e1"]), _flat(np.interp(a.t, c.t, _flat(c.signals["e1"])))
    assert np.max(np.abs(e_a - e_c)) > 1e-2


def _states(rng, count):
    for _ in range(count):
        q1, q1dot, dz, dzdot = rng.uniform(-1.5, 1.5, 4)
        th = np.array(NOMINAL.theta) * rng.uniform(0.5, 1.5, 2)
        yield dict(t=rng.uniform(0, 5), q1=q1, q1dot=q1dot, q2=q1 + dz, q2dot=q1dot + 5 * dzdot,
                   theta_hat=th)


def _one_link_ports(system, s):
    ctx = system.create_context()
    system.set_initial_state(ctx, InitialState(q1=s["q1"], q1dot=s["q1dot"], q2=s["q2"],
                                               q2dot=s["q2dot"], theta_hat=tuple(s["theta_hat"])))
    ctx.SetTime(s["t"])
    return _ports(system, ctx)


def _nlink_ports(system, s):
    ctx = system.create_context(q1=[s["q1"]], q1dot=[s["q1dot"]], q2=[s["q2"]], q2dot=[s["q2dot"]])
    system.estimator.GetMyMutableContextFromRoot(ctx).SetContinuousState(s["theta_hat"][PAPER_ORDER])
    ctx.SetTime(s["t"])
    return _ports(system, ctx)


def _ports(system, ctx):
    zd = system.reference.GetOutputPort("zd").Eval(system.reference.GetMyContextFromRoot(ctx))
    sl = system.controller.GetOutputPort("sliding").Eval(system.controller.GetMyContextFromRoot(ctx))
    meas = system.plant.GetOutputPort("measurement").Eval(system.plant.GetMyContextFromRoot(ctx))
    return np.array(zd), np.array(sl), np.array(meas)


@pytest.mark.parametrize("route", ["numpy", "casadi"])
def test_reference_and_switching_gain_at_matched_states(route):
    """At 8 random states (q1, q1', q2, q2', theta_hat, t) both paths' zd port
    [zd, zd', zd''_0, F] and sliding port [sigma, eta, eta', k_s, f0, u]:

    * "vertices": every entry equal (1e-12 of its size: the same formulas in another
      order of operations);
    * "certified": zd, zd', zd''_0, sigma, eta, f0 equal; F is the closed form of the
      certified bound for n = 1, |Psi| (dk |k0 z'| + dMgL |c q1'| + dI |j0|) / (I0 - dI)
      (Psi = -(lambda th1 + k_D), j0 = (k0 z' - MgL0 c q1')/I0), never above the one-link
      F, and at least the sup of |Psi (j - j0)| over an 11^3 grid of the (I, MgL, k) box
      (a valid bound); k_s differs by exactly (Jmax/J0) (F_cert - F_one) (same k_s formula).

    Both routes of the n-link laws (numpy, CasADi) against the one-link closed form.
    """
    from conftest import casadi_backend, numpy_backend
    backend = numpy_backend() if route == "numpy" else casadi_backend()
    paper = KwanYeungConfig()
    one = build_closed_loop(paper)
    vert = build_closed_loop(one_link_nlink_config(paper), backend=backend)
    cert = build_closed_loop(one_link_nlink_config(paper, f_bound="certified"), backend=backend)
    box, g = paper.box, paper.gains
    nom, lo, hi = box.nominal, box.lower, box.upper
    grid = np.array(list(itertools.product(*(np.linspace(a, b, 11) for a, b in
                                             ((lo.I, hi.I), (lo.MgL, hi.MgL), (lo.k, hi.k))))))
    rng = np.random.default_rng(11)
    smaller = 0
    for s in _states(rng, 8):
        zd1, sl1, meas = _one_link_ports(one, s)
        zdv, slv, _ = _nlink_ports(vert, s)
        zdc, slc, _ = _nlink_ports(cert, s)
        close = lambda x, y: np.allclose(x, y, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(y).max()))  # noqa: E731
        assert close(zdv, zd1) and close(slv, sl1), (s, zdv - zd1, slv - sl1)
        assert close(zdc[:3], zd1[:3]) and close(slc[[0, 1, 2, 4]], sl1[[0, 1, 2, 4]])
        q1, q1dot = meas[0], meas[1]
        zdot, cq = meas[4] - meas[1], np.cos(q1) * q1dot
        psi = abs(g.lam * s["theta_hat"][0] + g.k_D)
        j0 = (nom.k * zdot - nom.MgL * cq) / nom.I
        dI, dMgL, dk = nom.I - lo.I, nom.MgL - lo.MgL, (nom.k - lo.k) / nom.k
        F_formula = psi * (dk * abs(nom.k * zdot) + dMgL * abs(cq) + dI * abs(j0)) / (nom.I - dI)
        F_cert, F_one = zdc[3], zd1[3]
        assert F_cert == pytest.approx(F_formula, rel=1e-12)
        assert F_cert <= F_one * (1 + 1e-12)
        smaller += F_cert < F_one * (1 - 1e-6)
        j = (grid[:, 2] * zdot - grid[:, 1] * cq) / grid[:, 0]
        assert np.max(psi * np.abs(j - j0)) <= F_cert * (1 + 1e-12)
        Jmax, J0 = hi.J, nom.J
        assert slc[3] - sl1[3] == pytest.approx((Jmax / J0) * (F_cert - F_one), rel=1e-9, abs=1e-9)
    assert smaller > 0      # the two bounds are not the same function at these states


def test_translation_maps_start_and_estimates():
    """on_surface -> start "surface", theta_hat permuted to theta_r's order; a moving link
    and a loaded motor -> q1dot and start "given" with q2, q2dot; NLinkConfig refuses q2
    with a start that sets the motors itself, naming the start to use."""
    cfg = one_link_nlink_config(KwanYeungConfig(initial=InitialState(on_surface=True,
                                                                     theta_hat=(0.3, 2.5))))
    assert cfg.start == "surface" and cfg.theta_hat0 == (2.5, 0.3)
    assert list(cfg.gains.gamma_inv) == [80.0, 1.0]
    cfg = one_link_nlink_config(KwanYeungConfig(initial=InitialState(q1dot=1.0, q2=0.5)))
    assert (cfg.start, cfg.q1dot, cfg.q2, cfg.q2dot) == ("given", (1.0,), (0.5,), (0.0,))
    assert cfg.record()["initial_state"] == dict(start="given", q1=[0.0], q1dot=[1.0], q2=[0.5],
                                                 q2dot=[0.0])
    cfg = one_link_nlink_config(KwanYeungConfig(initial=InitialState(q1dot=1.0)))
    assert (cfg.start, cfg.q1dot, cfg.q2) == ("unloaded", (1.0,), None)
    with pytest.raises(ConfigError, match=r"q2 given with start='rest'.*pass start='given'"):
        cfg.replace(start="rest", q2=(0.1,))


def test_compare_reports_the_two_paths():
    """comparison.compare_one_link_paths (the command that measures this file's numbers) on a
    1 s run: one row per path, the vertex bound's differences at rounding (1e-9 rad: as in
    test_nlink_path_with_the_one_link_bound_reproduces_the_papers_run), the certified one's
    not (measured 5.9e-4 rad over this 1 s; > 1e-4 is 6x below it)."""
    from flexjoint_drake.comparison import compare_one_link_paths
    rows = compare_one_link_paths(KwanYeungConfig(simulation=SimulationOptions(t_final=1.0)),
                                  f_bounds=("vertices", "certified"))
    assert [r["path"] for r in rows] == ["one-link", "n-link vertices", "n-link certified"]
    assert rows[1]["steps"] == rows[0]["steps"] and rows[1]["max_de1"] < 1e-9
    assert rows[2]["max_de1"] > 1e-4


def test_the_vertex_bound_warns_on_two_joints_not_on_one():
    """choose_bound: on one joint the vertex bound is a proof (j - j0 is linear-fractional
    in the parameters: its extremes over the box are at vertices, and all 2^(p+1) are
    evaluated), so it does not warn; on the planar 2-link arm it still does."""
    import warnings

    from conftest import planar_two_link_arms

    from flexjoint_drake.nlink.certified import choose_bound
    arm = one_link_arm(NOMINAL)
    reg1, theta1 = arm.rigid.regressor_model, arm.rigid.theta()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert choose_bound("vertices", reg1, theta1, 0.1 * theta1) == ("vertices", None)
    nominal, _, _ = planar_two_link_arms()
    theta2 = nominal.rigid.theta()
    with pytest.warns(UserWarning, match="not proven over the box"):
        choose_bound("vertices", nominal.rigid.regressor_model, theta2, 0.03 * np.abs(theta2))
    with pytest.warns(UserWarning, match="not proven over the box"):
        choose_bound("linear", reg1, theta1, 0.1 * theta1)


def test_the_nlink_ensemble_of_one_link_arms_is_the_one_link_ensemble():
    """Ensembles as n = 1: 6 plants of the paper's box through the one-link ensemble (its
    compiled closed-form kernel) and as pendulum arms through simulate_nlink_ensemble (the
    generic regressor laws), same fixed step, 1 s. Measured max |de1| 1.8e-15 rad over 500
    plants and 10 s (benchmarks/one_link_as_nlink.py; that script also measures the cost);
    1e-12 rad: the two are the same arithmetic up to the order of operations (rounding,
    ~1e-15 of the O(1) rad signals, grows slowly along a run), while a formula difference
    (the certified F instead of the vertex one) is measured at >= 1e-4 rad over 1 s."""
    import dataclasses

    from flexjoint_drake.ensemble import simulate_ensemble
    from flexjoint_drake.nlink.ensemble import simulate_nlink_ensemble
    config = KwanYeungConfig(simulation=SimulationOptions(t_final=1.0))
    lo, hi, rng = config.box.lower, config.box.upper, np.random.default_rng(0)
    plants = [dataclasses.replace(TRUE_PLANT, **{k: rng.uniform(getattr(lo, k), getattr(hi, k))
                                                 for k in ("I", "MgL", "J", "k")})
              for _ in range(6)]
    one = simulate_ensemble(config, plants, fixed_step=1e-3)       # the study's step
    nl = simulate_nlink_ensemble(one_link_nlink_config(config), [one_link_arm(p) for p in plants],
                                 fixed_step=1e-3)
    assert not one.diverged.any() and not nl.diverged.any()
    assert np.asarray(nl.e1).shape[:2] == (6, len(one.t))
    assert np.max(np.abs(np.asarray(one.e1).reshape(6, -1) - np.asarray(nl.e1).reshape(6, -1))) < 1e-12
