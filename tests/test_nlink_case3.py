"""Case 3 (K diagonal, unknown; Craig's law with projection) on the planar 2-link arm.

Derivatives are checked by central differences of the diagram's own outputs
along its own time derivatives (as in test_nlink.py): the systems are float-only.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flexjoint_drake.config import ConfigError, TrajectoryConfig
from flexjoint_drake.nlink import NLinkGains, build_nlink_diagram, craig, simulate_nlink
from flexjoint_drake.nlink import model as nmodel
from flexjoint_drake.rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
from flexjoint_drake.rigid.regressor import sample_points
from flexjoint_drake.nlink.systems import _split
from flexjoint_drake.nlink.verification import port_reader, rate_along_loop

NOM = PlanarTwoLinkParameters()
TRUE = NOM.replace(m1=1.015, m2=1.015, I1=0.0845)  # inside the +/-2 % base-parameter box
K_NOM, K_TRUE = [20.0, 15.0], [20.8, 14.4]         # inside the +/-6 % K box, unequal: Case 3
GAINS = NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005)
TRAJ = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, 0.5)),
        TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, -0.4))]


@pytest.fixture(scope="module")
def arms():
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(NOM)), J=[1.0, 1.0], K=K_NOM)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(TRUE)), J=[1.03, 1.03], K=K_TRUE)
    # +/-2 %, +/-6 %: on +/-3 %, +/-10 % the sampled D1_hat turns singular near q2 = 0
    box = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, K_NOM, theta_rel=0.02, J_rel=0.05,
                                k_rel=0.06)
    return nominal, true, box


def _random_context(system, rng, box):
    """Random plant state and time; theta_hat uniform in the parameter box (projection inactive)."""
    n = system.n
    q1, q1dot = rng.uniform(-1, 1, (2, n))
    ctx = system.create_context(q1=q1, q1dot=q1dot, q2=q1 + 0.3 * rng.standard_normal(n),
                                q2dot=q1dot + 0.3 * rng.standard_normal(n))
    ctx.SetTime(rng.uniform(0, 2))
    lo, hi = craig.parameter_bounds(system.estimator.mask, box)
    system.estimator.GetMyMutableContextFromRoot(ctx).SetContinuousState(lo + rng.uniform(0, 1, len(lo)) * (hi - lo))
    return ctx


def test_case3_parameters_reproduce_K_inverse_dynamics(arms):
    """Y1 theta = K^-1 (D q'' + C q' + G): the blocks theta_r / K_i and the active-column mask."""
    nominal, true, _ = arms
    reg = nominal.rigid.regressor_model
    mask = craig.active_columns(reg)
    theta = craig.case3_theta(mask, reg.theta(true.rigid.lumped_parameters()), true.K)
    q, qdot, _, qddot = sample_points(reg.n, 20, seed=7)
    Y = reg(q, qdot, qdot, qddot)                                   # (20, n, p)
    blocks = np.zeros(mask.shape)
    blocks[mask] = theta
    lhs = np.einsum("sip,ip->si", Y, blocks)
    tau = true.rigid.regressor(q, qdot, qdot, qddot) @ true.rigid.theta()
    # both sides are the same sums of O(1..10) terms evaluated two ways: rounding only
    np.testing.assert_allclose(lhs, tau / np.asarray(K_TRUE), rtol=1e-10, atol=1e-12)
    assert mask.sum() < mask.size                      # joint 2's row does not see link 1's parameters


def test_lyapunov_matrix_solves_the_lyapunov_equation():
    kp, kv = np.array([4.0, 9.0]), np.array([4.0, 6.0])
    Q = np.diag([1.0, 2.0, 3.0, 4.0])
    P, A = craig.lyapunov_matrix(kp, kv, Q)
    # Drake's solver: residual at rounding level of |P| ~ 1
    np.testing.assert_allclose(A.T @ P + P @ A, -Q, atol=1e-12)
    assert np.linalg.eigvalsh(P).min() > 0.0


def test_case3_sigma_dot_equals_nominal_model_with_nominal_plant(arms):
    """Plant = nominal model: q1''' = j0, so sigma' = f0 + J0^-1 (u - K0 z + d) (zd'' by jets is exact)."""
    nominal, _, box = arms
    system = build_nlink_diagram(nominal, nominal, box=box, gains=GAINS)
    rng = np.random.default_rng(3)
    n = system.n
    for _ in range(4):
        ctx = _random_context(system, rng, box)
        sl = port_reader(system, "controller", "sliding")(ctx).reshape(6, n)
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        d = port_reader(system, "disturbance", "d")(ctx)
        model = sl[4] + (sl[5] - np.asarray(K_NOM) * (meas[3] - meas[0]) + d) / nominal.J
        fd = rate_along_loop(system, ctx, lambda c: port_reader(system, "controller", "sliding")(c)[:n])
        # central differences with h = 1e-6: truncation h^2/6 |sigma'''| and rounding
        # eps |sigma| / h are both <~ 1e-5 for |sigma| <~ 1e2, |sigma'''| <~ 1e6; 1e-5 relative to
        # the torque scale leaves margin, while a missing term of zd'' (>= 1e-2) fails.
        scale = max(1.0, np.max(np.abs(sl[5])))
        assert np.max(np.abs(fd - model)) <= 1e-5 * scale


def test_case3_V_dot_identity_off_nominal_plant(arms):
    """V' = -1/2 x^T Q x + w^T eta + th~^T Gamma (rate - raw) against the FD of V (true plant != model)."""
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box, gains=GAINS)
    rng = np.random.default_rng(4)
    lyap = port_reader(system, "monitor", "lyapunov")
    for _ in range(4):
        ctx = _random_context(system, rng, box)
        fd = rate_along_loop(system, ctx, lambda c: lyap(c)[0])
        # same error budget as above, V' ~ 0.1..10
        assert abs(fd - lyap(ctx)[1]) <= 1e-5 * max(1.0, abs(lyap(ctx)[1]))


def test_projection_is_smooth_and_keeps_the_sign_of_the_Lyapunov_term():
    lo, hi = np.zeros(3), np.ones(3)
    adapt, band = craig.projection_band(lo, hi)
    theta = np.array([0.5, 1.05, -0.2])
    raw = np.array([1.0, 1.0, -1.0])
    rate, c, dc = craig.project_rate(theta, raw, lo, hi, adapt, band)
    np.testing.assert_allclose(c, [1.0, 0.5, 0.0])      # inside, half-way across the band, beyond it
    np.testing.assert_allclose(dc, [0.0, -10.0, 0.0])
    # any true theta in [lo, hi]: th~ (rate - raw) <= 0 (Gamma = 1)
    for true in (lo, hi, 0.5 * (lo + hi)):
        assert np.all((theta - true) * (rate - raw) <= 0.0)
    # continuity in theta across the box edge
    r1, _, _ = craig.project_rate(np.array([1.0 - 1e-12]), np.array([1.0]), lo[:1], hi[:1], adapt[:1], band[:1])
    r2, _, _ = craig.project_rate(np.array([1.0 + 1e-12]), np.array([1.0]), lo[:1], hi[:1], adapt[:1], band[:1])
    assert abs(r1[0] - r2[0]) < 1e-10                   # c changes by 2e-12 / band = 2e-11


@pytest.fixture(scope="module")
def sliding_run(arms):
    """True plant in the box, started 0.05 rad off and on the surface, sat (delta = 0.1), 0.3 s."""
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box, gains=GAINS, trajectories=TRAJ, log_period=0.01)
    ctx = system.create_context(q1=[0.05, -0.05], on_surface=True)
    return system, simulate_nlink(system, 0.3, ctx)


def test_case3_V_nonincreasing_in_sliding_up_to_boundary_layer_term(sliding_run):
    """V' <= w^T eta (sliding, projection term <= 0): V rises at most by the integral of max(w^T eta, 0)."""
    _, r = sliding_run
    V, bl = r.V, r.ports["lyapunov"][:, 2]
    assert np.all(r.ports["lyapunov"][:, 1] - bl <= 1e-12)   # the rest of V' is <= 0 (rounding)
    rise = V - np.minimum.accumulate(V)
    allowance = np.trapezoid(np.maximum(bl, 0.0), r.t)
    # + 1e-6 V(0): the integrator's relative accuracy (1e-6) on V
    assert rise.max() <= allowance + 1e-6 * V[0]
    assert V[-1] < 0.9 * V[0]


def test_case3_tracking_converges_and_sigma_stays_in_layer(sliding_run):
    _, r = sliding_run
    e1 = np.abs(r.block("tracking_error", 0))
    assert e1[0].max() > 0.04
    # x = [e1, e1'] decays like the critically damped e1'' + 4 e1' + 4 e1 = 0 from 0.05 rad
    # (0.05 (1 + 2t) e^-2t = 0.046 at 0.3 s) plus the layer's |eta| <= delta/phi = 4e-3:
    # 0.048 would be no decay at all beyond the layer, so require below 0.045.
    assert e1[-1].max() < 0.045
    assert np.all(np.abs(r.sigma) <= 1.05 * 0.1)            # 5 %: integrator error at the layer edge


def test_case3_reaching_bound_covers_true_jerk_along_run(sliding_run):
    """|f - f0| = |Psi (j - j0)| <= F per joint with the true plant's jerk j = D^-1 (K z' - b)."""
    system, r = sliding_run
    n, m = system.n, system.estimator.m
    ctx = system.diagram.CreateDefaultContext()
    theta_r, _, K = system.plant.get_parameters(system.plant.GetMyContextFromRoot(ctx))
    ref = system.reference
    for i in range(0, len(r.t), 5):
        meas = r.ports["measurement"][i].reshape(5, n)
        system.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(meas[[0, 1, 3, 4]].ravel())
        system.estimator.GetMyMutableContextFromRoot(ctx).SetContinuousState(r.ports["theta_hat"][i][:m])
        ctx.SetTime(r.t[i])
        s = ref.signals(ref.GetMyContextFromRoot(ctx))
        j = nmodel.nominal_jerk(s["T"], s["Yb"], theta_r, 1.0, K * (meas[4] - meas[1]))
        assert np.all(np.abs(s["Psi"] @ (j - s["j0"])) <= s["F"] + 1e-9)   # 1e-9: rounding of D^-1


def _min_rcond_along(system, r):
    """Smallest 1/cond(D1_hat) over the logged run."""
    n, m = system.n, system.estimator.m
    reg, mask = system.estimator.reg, system.estimator.mask
    worst = np.inf
    for k in range(len(r.t)):
        q = r.ports["measurement"][k][:n]
        T, _, _ = nmodel.mass_and_bias_regressors(reg, q, np.zeros(n))
        blocks = np.zeros(mask.shape)
        blocks[mask] = r.ports["theta_hat"][k][:m]
        worst = min(worst, 1.0 / np.linalg.cond(craig.d1_hat(T, blocks)))
    return worst


def test_projection_keeps_estimate_in_box_and_D1_hat_invertible_from_a_bad_start(arms):
    """theta_hat(0) at the corner of the widened box farthest from the truth, 0.3 rad off.

    With projection theta_hat stays in [lower - band, upper + band] (where the
    builder's sampled check found D1_hat invertible) and the run completes.
    Without projection the same start breaks down: measured, the integrator
    gives up at t = 2.6 ms after 24,000 steps (4 min), too slow for the suite;
    here the unprojected rate at t = 0 is shown to point out of the box.
    """
    nominal, true, box = arms
    reg = nominal.rigid.regressor_model
    mask = craig.active_columns(reg)
    lo, hi = craig.parameter_bounds(mask, box)
    adapt, band = craig.projection_band(lo, hi)
    lo_w, hi_w = lo - np.where(adapt, band, 0.0), hi + np.where(adapt, band, 0.0)
    truth = craig.case3_theta(mask, reg.theta(true.rigid.lumped_parameters()), true.K)
    bad = np.where(truth > 0.5 * (lo + hi), lo_w, hi_w)     # the corner farthest from the truth
    system = build_nlink_diagram(true, nominal, box=box, gains=GAINS, trajectories=TRAJ, theta_hat0=bad,
                                 log_period=0.005)
    ctx = system.create_context(q1=[0.3, -0.3], on_surface=True)
    m = system.estimator.m
    th0 = port_reader(system, "estimator", "theta_hat")(ctx)
    raw0 = th0[2 * m:3 * m]
    # not vacuous: the unprojected law (2.23) points out of the widened box at t = 0
    assert np.any(((bad >= hi_w) & (raw0 > 0)) | ((bad <= lo_w) & (raw0 < 0)))
    r = simulate_nlink(system, 0.1, ctx)
    assert not r.diverged and abs(r.t[-1] - 0.1) < 1e-12
    th, c = r.ports["theta_hat"][:, :m], r.ports["theta_hat"][:, 3 * m:4 * m]
    assert np.any(c[:, adapt] < 1.0)                        # the projection acted along the run
    # the band edge is reached only asymptotically (c -> 0 linearly): 1e-9 of a box width of ~1e-3
    tol = 1e-9 * np.maximum(hi - lo, 1e-12)
    assert np.all(th >= lo_w - tol) and np.all(th <= hi_w + tol)
    # the sampled check at build time found 1/cond(D1_hat) >= 1e-6 on the widened box; along
    # the run it stays far from singular (measured ~1e-2)
    assert _min_rcond_along(system, r) > 1e-3


def test_case3_bad_input_gives_clear_errors(arms):
    nominal, true, box = arms
    with pytest.raises(ConfigError, match="gain Q"):
        build_nlink_diagram(true, nominal, box=box, gains=dataclasses.replace(GAINS, Q=[1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(ConfigError, match="gain kp"):
        build_nlink_diagram(true, nominal, box=box, gains=dataclasses.replace(GAINS, kp=[1.0, 0.0]))
    with pytest.raises(ConfigError, match="outside the projection box"):
        build_nlink_diagram(true, nominal, box=box, gains=GAINS, theta_hat0=np.full(box.p + 3, 10.0))
    with pytest.raises(ConfigError, match="does not contain K0"):
        craig.Case3Box(box.rigid, K_NOM, [21.0, 10.0], [25.0, 20.0])
    wide = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, K_NOM, theta_rel=0.95, k_rel=0.9)
    with pytest.raises(ConfigError, match="D1_hat"):
        build_nlink_diagram(true, nominal, box=wide, gains=GAINS)
    with pytest.raises(ConfigError, match="case must be 1"):
        NLinkGains(case=4).resolved(2, 3)


def test_two_link_example_command_writes_figure_summary_and_csv(tmp_path):
    """`flexjoint-drake two-link-example` end to end, 0.05 s per case."""
    import json
    from flexjoint_drake.cli import main
    from flexjoint_drake.results import load_trajectory_csv
    assert main(["two-link-example", "--t-final", "0.05", "--out", str(tmp_path)]) == 0
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert set(runs) == {"two_link_case1", "two_link_case2", "two_link_case3"}
    # D1_hat's invertibility over the +/-2 %, +/-6 % box is proven (tests/test_nlink_d1_certificate.py)
    assert runs["two_link_case3"]["d1_hat_invertible"] == "certified"
    assert runs["two_link_case3"]["d1_hat_certificate"]["joints"] == [1]
    assert "d1_hat_invertible" not in runs["two_link_case2"]
    for run in runs.values():
        assert run["diverged"] is False and abs(run["t_final"] - 0.05) < 1e-12
        assert len(run["per_joint"]["max_abs_e1"]["whole"]) == 2 and run["V"]["initial"] > 0.0
    csv = load_trajectory_csv(tmp_path / "two_link_case3" / "trajectory.csv")
    assert len(csv["t"]) == 6 and "theta_hat_9" in csv        # 9 active Case 3 parameters
    assert (tmp_path / "two_link_cases.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["two-link-example", "--t-final", "-1", "--out", str(tmp_path)]) == 2


def test_two_link_cases_figure_reads_at_a_glance(tmp_path):
    """two_link_cases.png over the first second: one legend above the panels (q1d and the
    three cases), the torques' start-up peaks (Case 2: -147 N m at joint 1 against a body
    of about 15-35 N m) off the axes and marked, V and max |sigma| on log axes with units."""
    import matplotlib.pyplot as plt
    from flexjoint_drake.plotting import CLIPPED_PEAK
    from flexjoint_drake.two_link_example import plot_cases, run_example
    results = run_example(1.0, out=tmp_path, progress=None)
    assert (tmp_path / "two_link_cases.png").stat().st_size > 50_000
    fig = plot_cases(results)
    legend, = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["q1d", "Case 1", "Case 2", "Case 3"]
    axes = fig.axes
    u_axes = [ax for ax in axes if ax.get_ylabel() == "u [N m]"]
    u1 = min(res.block("sliding", 5)[:, 0].min() for res, _ in results.values())
    assert len(u_axes) == 2 and u1 < -100.0 < u_axes[0].get_ylim()[0]
    marks = [m for m in u_axes[0].get_lines() if m.get_gid() == CLIPPED_PEAK]
    assert any(f"peak {u1:.3g} N m" in m.get_label() for m in marks)
    for ax in axes:
        legend = ax.get_legend()
        assert legend is None or ax in u_axes      # the panels' legends: clipped peaks only
    for ax in u_axes:   # one entry per case, its peaks above and below together
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        cases = [label.split(":")[0] for label in labels]
        assert len(cases) == len(set(cases)) and len(labels) <= 3, labels
    assert any(f"{u1:.3g} N m" in t.get_text() for t in u_axes[0].get_legend().get_texts())
    log_axes = [ax for ax in axes if ax.get_yscale() == "log"]
    assert [ax.get_ylabel() for ax in log_axes] == ["V (each case's own; log)",
                                                    "max_i |sigma_i| [rad/s] (log)"]
    plt.close(fig)


def test_case3_sigma_dot_along_the_run_matches_f0_Psi_and_the_true_jerk(sliding_run):
    """At logged states of the run (true plant != model): FD of sigma equals
    f0 - Psi (j - j0) + J^-1 (u - K z + d), with the true J, K and jerk j = D^-1 (K z' - b).

    This checks f0 (zd''_0 by jets), Psi and the jerk elimination along a simulated trajectory.
    """
    system, r = sliding_run
    n, m = system.n, system.estimator.m
    ctx = system.diagram.CreateDefaultContext()
    theta_r, J, K = system.plant.get_parameters(system.plant.GetMyContextFromRoot(ctx))
    ref = system.reference
    worst = 0.0
    for i in range(1, len(r.t), 6):
        meas = r.ports["measurement"][i].reshape(5, n)
        system.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(meas[[0, 1, 3, 4]].ravel())
        system.estimator.GetMyMutableContextFromRoot(ctx).SetContinuousState(r.ports["theta_hat"][i][:m])
        ctx.SetTime(r.t[i])
        s = ref.signals(ref.GetMyContextFromRoot(ctx))
        sl = port_reader(system, "controller", "sliding")(ctx).reshape(6, n)
        d = port_reader(system, "disturbance", "d")(ctx)
        j = nmodel.nominal_jerk(s["T"], s["Yb"], theta_r, 1.0, K * (meas[4] - meas[1]))
        model = sl[4] - s["Psi"] @ (j - s["j0"]) + (sl[5] - K * (meas[3] - meas[0]) + d) / J
        fd = rate_along_loop(system, ctx, lambda c: port_reader(system, "controller", "sliding")(c)[:n])
        # the FD budget of test_case3_sigma_dot_equals_nominal_model_with_nominal_plant
        scale = max(1.0, np.max(np.abs(sl[5])))
        assert np.max(np.abs(fd - model)) <= 1e-5 * scale, r.t[i]
        worst = max(worst, float(np.max(np.abs(s["Psi"] @ (j - s["j0"])))))
    assert worst > 1e-3        # the model error term is not negligible: the check sees Psi (j - j0)


def test_user_assertion_helpers_take_n_link_runs(sliding_run):
    """flexjoint_drake.testing works on n-link results: the assertion a user's pytest would make."""
    from flexjoint_drake.testing import (LyapunovIncreaseError, assert_lyapunov_nonincreasing,
                                         boundary_layer_allowance)
    _, r = sliding_run
    assert r.reaching_time == 0.0                        # started on the surface
    # V may rise by the boundary-layer term's integral; + 1e-6 V(0) for the integrator's accuracy
    assert_lyapunov_nonincreasing(r, after_reaching=True,
                                  atol=boundary_layer_allowance(r) + 1e-6 * r["V"][0])
    with pytest.raises(LyapunovIncreaseError):        # reversed in time V rises: the check can fail
        assert_lyapunov_nonincreasing(t=r.t, V=r["V"][::-1])
    assert r["sigma"].shape == (len(r.t), 2)           # one column per joint, by name
    with pytest.raises(KeyError, match="unknown signal"):
        r["sigma_hat"]


def test_fused_case3_reference_equals_the_step_by_step_route(arms):
    """fast_craig_reference_signals (one regressor call, Psi in closed form) equals the route
    mass_and_bias_regressors + jerk_bias_regressor + nominal_jerk + craig_reference_signals
    (n + 1 jets, Psi as a difference of zd'' values).

    Tolerance 1e-12 of each quantity's scale: the same double sums in another order. For Psi
    the scale is |zd''|: the step-by-step Psi is a difference of zd'' values ~1e2..1e4 times
    larger than Psi, so its own rounding is ~1e-16 |zd''|.
    """
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box, gains=GAINS)
    rng = np.random.default_rng(8)
    est, ref = system.estimator, system.reference
    m, n = est.m, system.n
    for _ in range(4):
        ctx = _random_context(system, rng, box)
        rc = ref.GetMyContextFromRoot(ctx)
        kp, kv, gi, theta0, K0, P = _split(rc, ref._p, ref._sizes)
        P = P.reshape(2 * n, 2 * n)
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        qd = port_reader(system, "trajectory", "q1d")(ctx).reshape(5, n)
        th = port_reader(system, "estimator", "theta_hat")(ctx)
        theta, rate, raw, c, dc = (th[i * m:(i + 1) * m] for i in range(5))
        w = th[5 * m:]
        T, _, _ = nmodel.mass_and_bias_regressors(est.reg, meas[0], meas[1])
        Yb = nmodel.jerk_bias_regressor(est.reg, meas[0], meas[1], meas[2])
        j0 = nmodel.nominal_jerk(T, Yb, theta0, 1.0, K0 * (meas[4] - meas[1]))
        slow = craig.craig_reference_signals(est.reg, est.mask, meas, qd, kp, kv, P, theta, rate, raw, c, dc,
                                             w, gi, j0)
        fast = craig.fast_craig_reference_signals(est.reg, est.mask, meas, qd, kp, kv, P, theta, rate, raw,
                                                  c, dc, w, gi, theta0, K0 * (meas[4] - meas[1]))
        zdd_scale = np.max(np.abs(slow[2]))
        for k, (a, b) in enumerate(zip(slow, fast[:5])):
            scale = zdd_scale if k == 3 else np.max(np.abs(a))
            assert np.max(np.abs(a - b)) <= 1e-12 * max(scale, 1.0), k
        np.testing.assert_allclose(fast[5], j0, rtol=1e-12, atol=1e-12 * np.max(np.abs(j0)))
        np.testing.assert_allclose(fast[6], T, rtol=0, atol=1e-13)
        np.testing.assert_allclose(fast[7], Yb, rtol=0, atol=1e-12 * np.max(np.abs(Yb)))


def test_case3_regressor_bundle_casadi_equals_numpy(arms):
    """craig_regressors on CasADi's SX virtual machine equals the numpy route (same sums,
    recorded once; 1e-13 of each quantity's scale: measured 5e-16 on the 2-link arm and 3e-15
    on chain7)."""
    from conftest import casadi_backend, numpy_backend
    casadi, numpy = casadi_backend(), numpy_backend()
    reg = arms[0].rigid.regressor_model
    rng = np.random.default_rng(9)
    for _ in range(3):
        args = rng.uniform(-1, 1, (6, reg.n))
        a = craig.craig_regressors(reg, *args, backend=numpy)
        b = craig.craig_regressors(reg, *args, backend=casadi)
        for key in a:
            assert np.max(np.abs(a[key] - b[key])) <= 1e-13 * max(1.0, np.max(np.abs(a[key]))), key


@pytest.mark.filterwarnings("ignore:f_bound=:UserWarning")     # the uncertified bounds warn
@pytest.mark.parametrize("bound", ["certified", "vertices", "linear"])
def test_fused_case3_reference_equals_the_numpy_route(arms, bound):
    """Case3ReferenceLaw's zd port (fast_craig_reference_signals recorded on SX and compiled,
    nlink/fused.py) equals signals() on the numpy back end, for the three F bounds.

    1e-11 of each block's scale: the same code; CasADi solves by QR and numpy by LU with
    D1_hat / D0 of cond <~ 1e3 on this box (~1e-13).
    """
    import dataclasses

    from conftest import casadi_backend, mirrored_context, numpy_backend
    nominal, true, box = arms
    casadi = casadi_backend()
    system, numpy_system = (
        build_nlink_diagram(true, nominal, box=box, gains=dataclasses.replace(GAINS, f_bound=bound),
                            backend=b) for b in (casadi, numpy_backend()))
    ref, ref_np = system.reference, numpy_system.reference
    assert ref.f_bound == bound
    rng = np.random.default_rng(11)
    for _ in range(4):
        ctx = _random_context(system, rng, box)
        port = ref.get_output_port(0).Eval(ref.GetMyContextFromRoot(ctx))
        s = ref_np.signals(ref_np.GetMyContextFromRoot(mirrored_context(numpy_system, ctx)))
        for k, name in enumerate(("zd", "zd_dot", "zd_ddot0", "F")):
            scale = max(1.0, np.abs(s[name]).max())
            assert np.abs(port[2 * k:2 * k + 2] - s[name]).max() <= 1e-11 * scale, name
        assert np.all(s["F"] > 0.0)


@pytest.mark.parametrize("kernel", [True, False])
@pytest.mark.parametrize("projection", [True, False])
@pytest.mark.parametrize("dead_zone", [0.0, 0.5])
def test_fused_case3_adaptation_equals_the_numpy_route(arms, projection, dead_zone, kernel):
    """Case3EstimatorLaw's theta_hat port (craig.adaptation_terms recorded on SX and compiled,
    nlink/fused.py, projection and dead zone as symbolic if_else) equals terms() on the
    numpy back end, with theta_hat inside the box, in the projection band (both rate signs)
    and beyond it, and (dead_zone 0.5) both inside and outside the zone.

    ``kernel``: with numba the projection runs in craig._projection_kernel on the free law's
    output; without, inside the compiled law. Both are compared with the numpy route.

    1e-11 of each block's scale: the same code; w = D1_hat^-T s by QR (CasADi) against LU
    (numpy), D1_hat of cond <~ 1e3 on this box (~1e-13). c and dc take the same bound: they
    are piecewise linear in theta_hat, and no sampled theta_hat lies within rounding of a
    band edge, where the two routes could pick different branches.
    """
    from conftest import casadi_backend
    from flexjoint_drake import Backend
    if kernel:
        pytest.importorskip("numba")
    _check_fused_case3_adaptation(arms, projection, dead_zone,
                                  Backend(casadi_backend().laws, kernels=kernel))


def _check_fused_case3_adaptation(arms, projection, dead_zone, casadi):
    from conftest import mirrored_context, numpy_backend
    nominal, true, box = arms
    system, numpy_system = (
        build_nlink_diagram(true, nominal, box=box, backend=b,
                            gains=dataclasses.replace(GAINS, dead_zone=dead_zone, projection=projection))
        for b in (casadi, numpy_backend()))
    est, est_np = system.estimator, numpy_system.estimator
    m = est.m
    lo, hi = craig.parameter_bounds(est.mask, box)
    rng = np.random.default_rng(12)
    seen = {"band": False, "inside": False, "outside": False}
    for k in range(9):
        ctx = _random_context(system, rng, box)
        if k == 8:                  # on the trajectory: e1 = e1' = 0, inside any dead zone
            qd = system.trajectory.GetOutputPort("q1d").Eval(
                system.trajectory.GetMyContextFromRoot(ctx)).reshape(5, system.n)
            pc = system.plant.GetMyMutableContextFromRoot(ctx)
            x = pc.get_continuous_state_vector().CopyToVector().reshape(4, system.n)
            x[0], x[1] = qd[0], qd[1]
            pc.SetContinuousState(x.ravel())
        elif k % 2:                 # theta_hat across the band [hi, hi + 0.1 w] and beyond
            width = hi - lo
            u = rng.uniform(-0.15, 1.15, m)
            est.GetMyMutableContextFromRoot(ctx).SetContinuousState(
                np.where(rng.uniform(size=m) < 0.5, hi + u * 0.1 * width, lo - u * 0.1 * width))
        ec = est.GetMyContextFromRoot(ctx)
        port = est.GetOutputPort("theta_hat").Eval(ec)
        t = est_np.terms(est_np.GetMyContextFromRoot(mirrored_context(numpy_system, ctx)))
        seen["inside" if not t["adapting"] else "outside"] = True
        seen["band"] |= bool(np.any((t["c"] > 0.0) & (t["c"] < 1.0)))
        for j, name in enumerate(("rate", "raw_rate", "c", "dc", "w")):
            size = m if name != "w" else system.n
            got = port[m + j * m:m + j * m + size]
            scale = max(1.0, np.abs(t[name]).max())
            assert np.abs(got - t[name]).max() <= 1e-11 * scale, (name, k)
    assert seen["band"] == projection          # the band was exercised (not without projection)
    assert seen["outside"] and seen["inside"] == (dead_zone > 0.0)
