"""Cases 1 and 2 on n links (flexjoint_drake.nlink): identities, sliding, tracking, n = 1 vs one-link code.

The systems are float-only (see flexjoint_drake.nlink), so derivatives are
checked by central differences of the diagram's own outputs along its own
time derivatives: x(t +/- h) = x +/- h x' (exact to O(h^2) for smooth signals).
"""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake import KwanYeungConfig, simulate, tracking
from flexjoint_drake.config import ConfigError, SimulationOptions, TrajectoryConfig
from flexjoint_drake.nlink import NLinkBox, NLinkConfig, NLinkGains, build_nlink_diagram, simulate_nlink
from flexjoint_drake.rigid import (FlexibleArm, ModelError, MultibodyArm, PlanarTwoLinkParameters,
                                   planar_two_link_urdf)
from flexjoint_drake.nlink.verification import port_reader, rate_along_loop

from conftest import planar_two_link_arms

NOM = PlanarTwoLinkParameters()
TRUE = NOM.replace(m1=1.02, m2=1.02, I1=0.085)   # inside the +/-3 % box below
K0 = 20.0


@pytest.fixture(scope="module")
def arms():
    return planar_two_link_arms()     # (nominal, true, box) with NOM, TRUE, K0 as above


def _random_context(system, rng, scale=0.3):
    n = system.n
    q1, q1dot = rng.uniform(-1, 1, (2, n))
    ctx = system.create_context(q1=q1, q1dot=q1dot, q2=q1 + scale * rng.standard_normal(n),
                                q2dot=q1dot + scale * rng.standard_normal(n))
    ctx.SetTime(rng.uniform(0, 2))
    est = system.estimator.GetMyMutableContextFromRoot(ctx)
    th = est.get_continuous_state_vector().CopyToVector()
    est.SetContinuousState(th * (1 + 0.2 * rng.standard_normal(len(th))))
    return ctx


def test_sigma_dot_equals_nominal_model_with_nominal_plant(arms):
    """With plant = nominal model, q1''' = j0 exactly, so sigma' = f0 + J0^-1 (u - k0 z + d)."""
    nominal, _, box = arms
    system = build_nlink_diagram(nominal, nominal, box=box)
    rng = np.random.default_rng(3)
    n = system.n
    for _ in range(5):
        ctx = _random_context(system, rng)
        sl = port_reader(system, "controller", "sliding")(ctx).reshape(6, n)
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        d = port_reader(system, "disturbance", "d")(ctx)
        z = meas[3] - meas[0]
        model = sl[4] + (sl[5] - K0 * z + d) / nominal.J
        fd = rate_along_loop(system, ctx, lambda c: port_reader(system, "controller", "sliding")(c)[:n])
        # central difference error h^2/6 |sigma'''| + rounding eps |sigma| / h: with
        # h = 1e-6, |sigma| <~ 1e2 and |sigma'''| <~ 1e6 both are <~ 1e-5; relative 1e-5 of
        # the terms (|u|/J0 up to ~1e3) leaves margin while any missing term (>= 1e-2) fails.
        scale = max(1.0, np.max(np.abs(sl[5])))
        assert np.max(np.abs(fd - model)) <= 1e-5 * scale


def test_V_dot_identity_off_nominal_plant(arms):
    """V' = -e1'^T K_D e1' - e1^T Lam K_D Lam e1 + r^T eta exactly, at random states, true plant != model."""
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box)
    rng = np.random.default_rng(4)
    for _ in range(5):
        ctx = _random_context(system, rng)
        lyap = port_reader(system, "monitor", "lyapunov")
        fd = rate_along_loop(system, ctx, lambda c: lyap(c)[0])
        V_dot = lyap(ctx)[1]
        # same error budget as above (V ~ 1..1e2, |V'| ~ 1e1..1e3)
        assert abs(fd - V_dot) <= 1e-5 * max(1.0, abs(V_dot))


@pytest.fixture(scope="module")
def sliding_run(arms):
    """2-link, true plant in the box, started on the surface, sat with delta = 0.1, lambda = 2, 0.5 s.

    (0.5 s, not longer: ~2.4e4 evaluations of ~0.5 ms (CasADi back end) to ~1.5 ms (numpy) each;
    86 % of the steps are in the stiff first millisecond, see simulate_nlink.)
    """
    nominal, true, box = arms
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, 0.5)),
            TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, -0.4))]
    system = build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(delta=0.1, lam=2.0),
                                 trajectories=traj, log_period=0.01)
    ctx = system.create_context(q1=[0.05, -0.05], on_surface=True)
    return system, simulate_nlink(system, 0.5, ctx)


def test_tracking_converges_on_two_link_arm(sliding_run):
    _, r = sliding_run
    e1 = np.abs(r.block("tracking_error", 0))
    assert e1[0].max() > 0.04                          # started 0.05 rad off
    # after 0.5 s the error decays at rates ~lambda = 2/s (0.05 e^-1 ~ 1.8e-2) and the layer
    # |eta| <= delta/phi = 4e-3 rad adds at most that much: 2.5e-2 is half the start.
    assert e1[-1].max() < 2.5e-2
    assert np.all(np.isfinite(r.ports["measurement"]))


def test_sigma_stays_in_the_boundary_layer(sliding_run):
    system, r = sliding_run
    # started on sigma = 0: sat keeps |sigma| <= delta (reaching condition outside the layer);
    # 1.05 delta allows the integrator's local error at the layer's edge.
    assert np.max(np.abs(r.sigma)) <= 1.05 * 0.1


def test_V_nonincreasing_in_sliding_up_to_boundary_layer_term(sliding_run):
    """V' = (<= 0) + r^T eta: V may rise at most by the integral of max(r^T eta, 0)."""
    _, r = sliding_run
    V, r_eta = r.V, r.ports["lyapunov"][:, 2]
    rise = V - np.minimum.accumulate(V)
    allowance = np.trapezoid(np.maximum(r_eta, 0.0), r.t)
    # + 1e-6 V(0): the integrator's relative accuracy on V
    assert rise.max() <= allowance + 1e-6 * V[0]
    assert V[-1] < V[0]


def test_reaching_condition_and_bound_along_run(sliding_run):
    """|f - f0| <= F per joint along the run (true plant interior, bound from vertices).

    f - f0 = -(zd'' - zd''_0) = -Psi (j - j0), with the true jerk j = D^-1 (k z' - b).
    """
    from flexjoint_drake.nlink import model
    system, r = sliding_run
    n = system.n
    theta_r, J, K = system.plant.get_parameters(system.plant.GetMyContextFromRoot(system.diagram.CreateDefaultContext()))
    ref = system.reference
    ctx = system.diagram.CreateDefaultContext()
    worst = 0.0
    for i in range(0, len(r.t), 20):
        x = np.concatenate([r.ports["measurement"][i].reshape(5, n)[[0, 1, 3, 4]].ravel()])
        pc = system.plant.GetMyMutableContextFromRoot(ctx)
        pc.SetContinuousState(x)
        system.estimator.GetMyMutableContextFromRoot(ctx).SetContinuousState(
            r.ports["theta_hat"][i][:system.estimator.p])
        ctx.SetTime(r.t[i])
        s = ref.signals(ref.GetMyContextFromRoot(ctx))
        meas = r.ports["measurement"][i].reshape(5, n)
        j = model.nominal_jerk(s["T"], s["Yb"], theta_r, 1.0, K * (meas[4] - meas[1]))
        dev = np.abs(s["Psi"] @ (j - s["j0"]))
        assert np.all(dev <= s["F"] + 1e-9), (r.t[i], dev, s["F"])   # 1e-9: rounding of D^-1
        worst = max(worst, float(np.max(dev / np.maximum(s["F"], 1e-300))))
    assert worst > 0.0


def _one_link_arm(I, MgL, J, k):
    """A 1-link pendulum URDF with I about the joint and G = MgL sin q (gravity 1 m/s^2)."""
    lc = 0.05
    m = MgL / lc
    Icom = I - m * lc * lc
    urdf = f"""<?xml version="1.0"?><robot name="pendulum"><link name="base"/>
<joint name="weld" type="fixed"><parent link="world"/><child link="base"/></joint>
<link name="link"><inertial><origin xyz="0 0 {-lc!r}"/><mass value="{m!r}"/>
<inertia ixx="{Icom!r}" iyy="{Icom!r}" izz="{Icom!r}" ixy="0" ixz="0" iyz="0"/></inertial></link>
<joint name="j" type="continuous"><parent link="base"/><child link="link"/><axis xyz="0 1 0"/></joint>
</robot>"""
    return FlexibleArm(MultibodyArm.from_string(urdf, gravity=[0, 0, -1.0]), J=[J], K=k)


@pytest.mark.filterwarnings("ignore:f_bound=:UserWarning")
def test_one_link_through_general_code_matches_one_link_example():
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=2.0, accuracy=1e-7))
    ref = simulate(cfg)
    nominal, true = _one_link_arm(1.0, 10.0, 1.0, 5.0), _one_link_arm(1.1, 15.0, 1.1, 7.5)
    reg = nominal.rigid.regressor_model
    th0 = reg.theta(nominal.rigid.lumped_parameters())
    # G = MgL sin q must come out of the URDF (sign and size): the test's premise
    G = nominal.rigid.gravity(np.array([0.7]))
    assert np.allclose(G, 10.0 * np.sin(0.7), rtol=1e-12)
    # the one-link box: I in [0.9, 1.1], MgL in [5, 15] (the m c parameter), k in [2.5, 7.5]
    th_true = reg.theta(true.rigid.lumped_parameters())
    lo, hi = np.minimum(th0 * 0.9, th0), np.maximum(th0 * 1.1, th0)
    iI = int(np.argmin(np.abs(th0 - 1.0)))
    imc = [i for i in range(len(th0)) if abs(th0[i]) > 1e-9 and i != iI]
    lo[imc] = np.minimum(th0[imc] * 0.5, th0[imc] * 1.5)
    hi[imc] = np.maximum(th0[imc] * 0.5, th0[imc] * 1.5)
    box = NLinkBox(th0, lo, hi, [1.0], [0.9], [1.1], 5.0, 2.5, 7.5)
    assert not box.contains(th_true, [1.1], 7.5)
    g = cfg.gains
    # The URDF's regressor also has m cx (Y = -cos q, true value 0), which the one-link
    # model omits; adaptation gain 1e-12 keeps its estimate at 0 (|change| < 1e-9).
    gamma = np.where(np.arange(len(th0)) == iI, g.gamma_inv[0], g.gamma_inv[1])
    gamma[[i for i in range(len(th0)) if i != iI and i not in imc]] = 1e-12
    # f_bound "vertices": the one-link example's F (its vertex maximum, exact for n = 1:
    # model.py "Bound F"); the default certified F is another valid bound (n = 1:
    # L / (1 - dI/I0)), and with it q1 differs from the example's by up to 5.7e-3 rad
    system = build_nlink_diagram(true, nominal, box=box, trajectories=[cfg.trajectory],
                                 disturbances=[cfg.disturbance],
                                 gains=NLinkGains(lam=g.lam, k_D=g.k_D, gamma_inv=gamma, phi=g.phi,
                                                  delta=g.delta, eps=g.eps, f_bound="vertices"),
                                 log_period=cfg.simulation.log_period)
    res = simulate_nlink(system, 2.0, accuracy=1e-7)
    q_ref = np.interp(res.t, ref.t, ref["q1"])
    # Same equations, same integrator, accuracy 1e-7: the runs differ by their step
    # sequences, i.e. by the integrator's error ~1e-7 per unit time on O(1) states; 1e-4 rad
    # leaves 1e2-1e3 margin and is far below a modelling difference (a wrong k_s term gives
    # >1e-3). One joint's signals are (T,) arrays, as the one-link example's.
    assert res.q1.shape == res.t.shape
    assert np.max(np.abs(res.q1 - q_ref)) < 1e-4
    # The same witness function decides the reaching time in both (over these 2 s the
    # paper's start has not reached the layer yet: both None).
    assert res.reaching_time == ref.reaching_time and res.reaching_times == ref.reaching_times


def _port_layout(system):
    """{role: ({input name: size}, {output name: size})} of a built closed loop."""
    layout = {}
    for role in ("plant", "trajectory", "disturbance", "estimator", "reference", "controller",
                 "monitor"):
        s = getattr(system, role)
        layout[role] = ({s.get_input_port(i).get_name(): s.get_input_port(i).size()
                         for i in range(s.num_input_ports())},
                        {s.get_output_port(i).get_name(): s.get_output_port(i).size()
                         for i in range(s.num_output_ports())})
    return layout


def _expected_layout(n, p):
    """The port sizes every closed loop (Cases 1, 2) has, for n joints and p parameters."""
    meas, qd, sl = 5 * n, 5 * n, 6 * n
    return {
        "plant": ({"u": n, "d": n}, {"measurement": meas, "state": 4 * n, "true_parameters": p + 2 * n}),
        "trajectory": ({}, {"q1d": qd}),
        "disturbance": ({}, {"d": n, "d_bound": n}),
        "estimator": ({"measurement": meas, "q1d": qd},
                      {"tracking_error": 8 * n, "adaptation": 1, "theta_hat": 2 * p}),
        "reference": ({"measurement": meas, "q1d": qd, "theta_hat": 2 * p, "adaptation": 1},
                      {"zd": 4 * n}),
        "controller": ({"measurement": meas, "zd": 4 * n, "d_bound": n}, {"u": n, "sliding": sl}),
        "monitor": ({"measurement": meas, "tracking_error": 8 * n, "theta_hat": 2 * p,
                     "sliding": sl, "true_parameters": p + 2 * n}, {"lyapunov": 3}),
    }


def test_one_set_of_systems_for_one_link_and_n_links(arms):
    """The one-link example and an n-link arm are built from the same classes, with the same
    ports, sized by n and p alone (the one-link closed form: n = 1, p = 2, theta_r = [I, MgL])."""
    from flexjoint_drake import build_kwan_yeung_diagram
    nominal, true, box = arms
    one = build_kwan_yeung_diagram(KwanYeungConfig())
    cases = {"one-link closed form": (one, 1, 2),
             "2-link, regressor": (build_nlink_diagram(true, nominal, box=box), 2,
                                   nominal.rigid.regressor_model.n_theta),
             "1-link URDF, regressor": (build_nlink_diagram(*(_one_link_arm(1.1, 15.0, 1.1, 7.5),
                                                              _one_link_arm(1.0, 10.0, 1.0, 5.0))),
                                        1, None)}
    for name, (system, n, p) in cases.items():
        for role in ("plant", "trajectory", "disturbance", "estimator", "reference", "controller",
                     "monitor"):
            assert type(getattr(system, role)) is type(getattr(one, role)), (name, role)
        p = p if p is not None else system.reference.p
        got, want = _port_layout(system), _expected_layout(n, p)
        for role in want:
            assert got[role] == want[role], (name, role)


def test_regressor_model_systems_are_float_only_and_reject_unknown_options(arms):
    """A regressor-model system declares that it is float only (its scalar converter has no
    conversion, so Drake names the one it lacks), the closed form declares and does every
    conversion; an option meant for one model given to the other is named."""
    from pydrake.autodiffutils import AutoDiffXd
    from pydrake.symbolic import Expression
    from flexjoint_drake import AdaptiveEstimator, Gains, ReferenceGenerator
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box)
    from flexjoint_drake import build_kwan_yeung_diagram
    one_link = build_kwan_yeung_diagram(KwanYeungConfig())
    for role in ("plant", "estimator", "reference", "monitor"):
        law_system, closed_form = getattr(system, role), getattr(one_link, role)
        converter = law_system.get_system_scalar_converter()
        assert not converter.IsConvertible[AutoDiffXd, float]()
        assert not converter.IsConvertible[Expression, float]()
        assert closed_form.get_system_scalar_converter().IsConvertible[AutoDiffXd, float]()
        with pytest.raises(RuntimeError, match="AutoDiffXd"):
            law_system.ToAutoDiffXd()
        closed_form.ToAutoDiffXd()                                    # the closed form converts
    with pytest.raises(TypeError, match="unexpected keyword argument 'mask'"):
        AdaptiveEstimator(Gains(), mask=[True])                # the closed form takes no law options
    from flexjoint_drake.nlink.laws import reference_law
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['mask'\]"):
        ReferenceGenerator(dict(case=2), box, law=reference_law(nominal.rigid.regressor_model,
                                                                 mask=[True]))


@pytest.mark.parametrize("kwargs, words", [
    (dict(trajectories=[TrajectoryConfig()]), "one entry per joint (2)"),
    (dict(theta_hat0=[1.0, 2.0]), "theta_hat0 must have 6 entries"),
    (dict(gains=NLinkGains(lam=[1.0, 2.0, 3.0])), "gain lam must be a scalar or have 2 entries"),
    (dict(gains=NLinkGains(gamma_inv=[1.0, 2.0])), "gamma_inv must be a scalar or have 6 entries (one per base parameter)"),
])
def test_wrong_vector_lengths_give_clear_errors(arms, kwargs, words):
    nominal, true, _ = arms
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        build_nlink_diagram(true, nominal, **kwargs)


def test_wrong_initial_state_and_stiffness(arms):
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box)
    with pytest.raises(ModelError, match="initial q1 must have 2 entries"):
        system.create_context(q1=[0.0, 0.0, 0.0])
    uneven = FlexibleArm(nominal.rigid, J=[1.0, 1.0], K=[10.0, 20.0])
    with pytest.raises(ModelError, match="Case 2 needs K = k I"):
        build_nlink_diagram(uneven, nominal)


# ---- Case 1 (K known, (2.3)): identities at random states, no long runs ---------------
K1 = np.array([20.0, 30.0])        # unequal: Case 1 allows any known diagonal K
# These tests pass gamma_inv=1.0: the gains they were written with (NLinkGains' default
# before "auto", whose Case 1 value is mean K = 25).


@pytest.fixture(scope="module")
def arms1():
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(NOM)), J=[1.0, 1.0], K=K1)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(TRUE)), J=[1.03, 1.03], K=K1)
    box = NLinkBox.around(nominal.rigid.theta(), nominal.J, 25.0, theta_rel=0.03, J_rel=0.05)
    return nominal, true, box


def test_case1_zd_is_K_inverse_of_rigid_regressor_law(arms1):
    """(2.3a): K zd = Y(q1, q1', v, a) theta_hat - K_D r, theta_hat estimating theta_r itself."""
    nominal, true, box = arms1
    system = build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(case=1, k_D=[10.0, 7.0],
                                                                          gamma_inv=1.0))
    assert system.diagram.get_name() == "kwan_yeung_nlink_case1"
    reg, n, p = system.estimator.reg, system.n, system.estimator.p
    est0 = system.estimator.GetMyContextFromRoot(system.diagram.CreateDefaultContext())
    assert np.allclose(est0.get_continuous_state_vector().CopyToVector(), nominal.rigid.theta())
    rng = np.random.default_rng(11)
    for _ in range(3):
        ctx = _random_context(system, rng)
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        tr = port_reader(system, "estimator", "tracking_error")(ctx).reshape(8, n)
        th = port_reader(system, "estimator", "theta_hat")(ctx)[:p]
        zd = port_reader(system, "reference", "zd")(ctx)[:n]
        rhs = reg(meas[0], meas[1], tr[5], tr[6]) @ th - np.array([10.0, 7.0]) * tr[3]
        assert np.allclose(K1 * zd, rhs, rtol=1e-12, atol=1e-12)


def test_case1_sigma_dot_equals_nominal_model_with_nominal_plant(arms1):
    """Case 1, plant = nominal model: sigma' = f0 + J0^-1 (u - K z + d) (K the known diagonal)."""
    nominal, _, box = arms1
    system = build_nlink_diagram(nominal, nominal, box=box, gains=NLinkGains(case=1, gamma_inv=1.0))
    rng = np.random.default_rng(5)
    n = system.n
    for _ in range(4):
        ctx = _random_context(system, rng)
        sl = port_reader(system, "controller", "sliding")(ctx).reshape(6, n)
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        d = port_reader(system, "disturbance", "d")(ctx)
        model = sl[4] + (sl[5] - K1 * (meas[3] - meas[0]) + d) / nominal.J
        fd = rate_along_loop(system, ctx, lambda c: port_reader(system, "controller", "sliding")(c)[:n])
        # error budget as in the Case 2 test above
        assert np.max(np.abs(fd - model)) <= 1e-5 * max(1.0, np.max(np.abs(sl[5])))


def test_case1_V_dot_identity_off_nominal_plant(arms1):
    """Case 1: V' = -e1'^T K_D e1' - e1^T Lam K_D Lam e1 + r^T K eta exactly (true plant != model)."""
    nominal, true, box = arms1
    system = build_nlink_diagram(true, nominal, box=box,
                                 gains=NLinkGains(case=1, lam=[1.0, 2.0], k_D=[10.0, 5.0],
                                                  gamma_inv=1.0))
    rng = np.random.default_rng(6)
    n = system.n
    for _ in range(4):
        ctx = _random_context(system, rng)
        lyap = port_reader(system, "monitor", "lyapunov")
        out = lyap(ctx)
        eta = port_reader(system, "controller", "sliding")(ctx).reshape(6, n)[1]
        r = port_reader(system, "estimator", "tracking_error")(ctx).reshape(8, n)[3]
        assert np.isclose(out[2], r @ (K1 * eta), rtol=1e-12, atol=1e-12)
        assert abs(out[2]) > 1e-3                       # the K eta term is exercised
        fd = rate_along_loop(system, ctx, lambda c: lyap(c)[0])
        assert abs(fd - out[1]) <= 1e-5 * max(1.0, abs(out[1]))


def test_case1_bound_covers_true_jerk_deviation_at_random_states(arms1):
    """|f - f0| = |Psi (j - j0)| <= F with the true (interior) plant, Case 1 (only theta_r varies)."""
    from flexjoint_drake.nlink import model
    nominal, true, box = arms1
    system = build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(case=1, gamma_inv=1.0))
    ref = system.reference
    # only the theta_r vertices (half of the theta_r x k box's), all with k ratio 1
    assert 2 * len(ref.corners[1]) == len(box.corners()[1]) and np.all(ref.corners[1] == 1.0)
    rng = np.random.default_rng(7)
    n = system.n
    for _ in range(5):
        ctx = _random_context(system, rng)
        theta_r, _, K = system.plant.get_parameters(system.plant.GetMyContextFromRoot(ctx))
        s = ref.signals(ref.GetMyContextFromRoot(ctx))
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        j = model.nominal_jerk(s["T"], s["Yb"], theta_r, 1.0, K * (meas[4] - meas[1]))
        dev = np.abs(s["Psi"] @ (j - s["j0"]))
        assert np.all(dev <= s["F"] + 1e-9) and np.all(dev > 0.0)
    # k_s has no stiffness-mismatch term: dK = 0 in the controller's parameters
    par = system.controller.GetMyContextFromRoot(ctx).get_numeric_parameter(0).get_value()
    assert np.allclose(par[-2 * n:], np.concatenate([K1, np.zeros(n)]))


def test_case1_equals_case2_rescaled_when_k_is_known():
    """K = k I known: Case 1 with (k theta_hat, k K_D, k Gamma^-1) is Case 2 with a zero-width k box.

    Both run the same reference code with different scalings, so u, sigma, k_s and
    the adaptation rates (theta_1' = k theta_2') must agree to rounding.
    """
    k = 20.0
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(NOM)), J=[1.0, 1.0], K=k)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(TRUE)), J=[1.03, 1.03], K=k)
    theta0 = nominal.rigid.theta()
    box = NLinkBox.around(theta0, nominal.J, k, theta_rel=0.03, J_rel=0.05, k_rel=0.0)
    s2 = build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(case=2, k_D=10.0, gamma_inv=0.5))
    s1 = build_nlink_diagram(true, nominal, box=box,
                             gains=NLinkGains(case=1, k_D=10.0 * k, gamma_inv=0.5 * k))
    rng = np.random.default_rng(8)
    p = s1.estimator.p
    for _ in range(3):
        c2 = _random_context(s2, rng)
        c1 = s1.diagram.CreateDefaultContext()
        c1.SetTime(c2.get_time())       # (not the parameters: those are the cases' own)
        c1.SetContinuousState(c2.get_continuous_state_vector().CopyToVector())
        est = s1.estimator.GetMyMutableContextFromRoot(c1)
        est.SetContinuousState(k * est.get_continuous_state_vector().CopyToVector())
        sl1, sl2 = port_reader(s1, "controller", "sliding")(c1), port_reader(s2, "controller", "sliding")(c2)
        assert np.allclose(sl1, sl2, rtol=1e-9, atol=1e-9)
        th1, th2 = port_reader(s1, "estimator", "theta_hat")(c1), port_reader(s2, "estimator", "theta_hat")(c2)
        assert np.allclose(th1[p:], k * th2[p:], rtol=1e-9, atol=1e-12)


def test_case1_needs_known_K_and_valid_case(arms1):
    nominal, true, _ = arms1
    wrong = FlexibleArm(true.rigid, J=true.J, K=[20.0, 31.0])
    with pytest.raises(ModelError, match="Case 1 assumes K known"):
        build_nlink_diagram(wrong, nominal, gains=NLinkGains(case=1))
    with pytest.raises(ValueError, match="case must be 1"):
        build_nlink_diagram(true, nominal, gains=NLinkGains(case=4))
    with pytest.raises(ModelError, match="Case 2 needs K = k I"):     # unequal K: Case 1 only
        build_nlink_diagram(true, nominal, gains=NLinkGains(case=2))


def test_simulate_nlink_reports_progress(arms):
    """Long runs print where they are: with progress_period 0 a line at every monitor call,
    each with the simulated time, the step count and the wall time."""
    nominal, true, box = arms
    system = build_nlink_diagram(true, nominal, box=box, log_period=0.01)
    lines = []
    res = simulate_nlink(system, 0.02, progress=lines.append, progress_period=0.0)
    # one at Initialize (t = 0, the monitor's first call) and one after every step
    assert len(lines) == res.steps + 1 and lines[0].startswith("[nlink] t = 0 / 0.02 s, 0 steps")
    assert lines[-1].startswith("[nlink] t = 0.02 / 0.02 s, ")
    assert f"{res.steps:,} steps" in lines[-1] and lines[-1].endswith(" s wall")
    quiet = []
    simulate_nlink(build_nlink_diagram(true, nominal, box=box, log_period=0.01), 0.02,
                   progress=quiet.append)    # 5 s period: a 0.02 s run prints nothing
    assert quiet == []


@pytest.mark.parametrize("argv", [["nlink", "--model", "two-link", "--case", "1"],
                                  ["simulate", "--model", "two-link", "--case", "3",
                                   "--stiffness", "20", "15", "--motor-inertia", "1", "1.2"]])
def test_cli_nlink_writes_summary_csv_and_figure(tmp_path, argv):
    """`simulate --model two-link` (and its alias `nlink`) end to end for a very short run."""
    import json
    from flexjoint_drake.cli import main
    from flexjoint_drake.results import load_trajectory_csv
    assert main(argv + ["--t-final", "5e-5", "--log-period", "2.5e-5", "--name", "c",
                        "--out", str(tmp_path)]) == 0
    run = json.loads((tmp_path / "summary.json").read_text())["runs"]["c"]
    assert run["case"] == int(argv[4]) and run["n"] == 2 and run["finite"] is True
    assert abs(run["t_final"] - 5e-5) < 1e-12
    # the run contract of every arm: windows as the maximum over joints, per joint beside them
    assert set(run["max_abs_e1"]) == {"whole", "last_half", "last_second"}
    assert run["max_abs_e1"]["whole"] == max(run["per_joint"]["max_abs_e1"]["whole"])
    assert len(run["per_joint"]["max_abs_e1"]["whole"]) == 2 and len(run["per_joint"]["u_range"]) == 2
    assert set(run["V"]) == {"initial", "max", "final", "max_rise_after_reaching"}
    csv = load_trajectory_csv(tmp_path / "c" / "trajectory.csv")
    assert {"t", "q1_1", "q1_2", "e1_2", "u_1", "sigma_2", "theta_hat_1", "V", "V_dot"} <= set(csv)
    assert len(csv["t"]) == 3 and np.all(np.isfinite(csv["V"]))
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_nlink_bad_input_exits_2(tmp_path, capsys):
    from flexjoint_drake.cli import main
    out = ["--out", str(tmp_path)]
    assert main(["nlink", "--case", "2", "--stiffness", "20", "30"] + out) == 2
    assert main(["simulate", "--model", "two-link", "--motor-inertia", "1", "2", "3"] + out) == 2
    assert "--motor-inertia takes 1 or 2 values" in capsys.readouterr().err
    assert main(["simulate", "--model", "two-link", "--stiffness", "-1"] + out) == 2
    assert "--stiffness must be finite and > 0" in capsys.readouterr().err
    # the gains by their option names, before anything is built or simulated
    for option, value in (("--boundary-layer", "nan"), ("--phi", "-1"), ("--lambda", "0"),
                          ("--gamma-inv", "0"), ("--kv", "nan")):
        assert main(["simulate", "--model", "two-link", "--case", "3", option, value] + out) == 2
        captured = capsys.readouterr()
        assert f"{option} must be finite and > 0" in captured.err, (option, captured.err)
        assert "simulating" not in captured.out


def step_by_step_reference_signals(reg, meas, qd, lam, k_D, gamma_inv, theta_hat, theta_hat_dot, j0):
    """(zd, zd', zd''_0, Psi, theta_hat''): Step 1 signals with the link jerk j0, the oracle of
    model.fast_reference_signals: one regressor jet per jerk j0, j0 + e_i (zd'' is affine
    in j, so Psi = its differences; nlink/model.py, module doc) and zd = Y theta_hat - K_D r
    written out here, not through tracking.reference_jet.

    ``meas`` = (q1, q1', q1'', q2, q2'); ``qd`` = (5, n) stack [q1d, ..., q1d''''].
    """
    n = reg.n
    q, qdot, qddot = meas[0], meas[1], meas[2]
    e1, e1dot, e1ddot, r, rdot, v, a, adot = tracking.tracking_signals(q, qdot, qddot, qd, lam)
    jerks = j0 + np.vstack([np.zeros(n), np.eye(n)])            # (n + 1, n)
    addot = qd[4] - lam * (jerks - qd[3])
    b = np.broadcast_to
    Yj = reg.jet(b(np.stack([q, qdot, qddot])[:, None], (3, n + 1, n)),
                 np.stack([b(qdot, (n + 1, n)), b(qddot, (n + 1, n)), jerks]),
                 b(np.stack([v, a, adot])[:, None], (3, n + 1, n)),
                 np.stack([b(a, (n + 1, n)), b(adot, (n + 1, n)), addot]))
    Y, Yd, Ydd = Yj[0, 0], Yj[1, 0], Yj[2]                       # Y, Y' do not depend on j
    theta_hat_ddot = -gamma_inv * (Yd.T @ r + Y.T @ rdot)
    zd = Y @ theta_hat - k_D * r
    zd_dot = Yd @ theta_hat + Y @ theta_hat_dot - k_D * rdot
    rddot = (jerks - qd[3]) + lam * e1ddot
    zd_ddot = (Ydd @ theta_hat + 2.0 * Yd @ theta_hat_dot + Y @ theta_hat_ddot - k_D * rddot)
    Psi = (zd_ddot[1:] - zd_ddot[0]).T                           # column i: d zd''/d j_i
    return zd, zd_dot, zd_ddot[0], Psi, theta_hat_ddot


@pytest.mark.parametrize("backend", ["numpy", "casadi"])
def test_fused_reference_equals_the_step_by_step_route(arms, backend):
    """NLinkReferenceLaw.signals (one regressor call, Psi in closed form) and the plant's
    q1'' (products with theta_r) equal the step-by-step route: mass_and_bias_regressors,
    jerk_bias_regressor, nominal_jerk, step_by_step_reference_signals and link_acceleration.

    Tolerance 1e-12 of each quantity's scale: both are the same double-precision sums in
    another order (~1e-15 relative). For Psi the scale is |zd''|: the step-by-step Psi is a
    difference zd''(j0 + e_i) - zd''(j0) of numbers ~1e2..1e6 times larger than Psi, so
    its own rounding error is ~1e-16 |zd''| (measured 2e-10 absolute on chain7 with
    |zd''| ~ 2e6, Psi ~ 10).
    """
    from flexjoint_drake.nlink import model
    from flexjoint_drake.nlink.systems import _blocks, _split
    from conftest import casadi_backend, numpy_backend
    nominal, true, box = arms
    b = casadi_backend() if backend == "casadi" else numpy_backend()
    system = build_nlink_diagram(true, nominal, box=box, backend=b)
    ref, n = system.reference, system.n
    p = ref.p
    rng = np.random.default_rng(40)
    for _ in range(4):
        ctx = _random_context(system, rng)
        rc = ref.GetMyContextFromRoot(ctx)
        s = ref.signals(rc)
        lam, k_D, gamma_inv, theta0, K0, zscale = _split(rc, ref._p, (n, n, p, p, n, n))
        meas = _blocks(ref.get_input_port(0).Eval(rc), n)
        qd = _blocks(ref.get_input_port(1).Eval(rc), n)
        th = ref.get_input_port(2).Eval(rc)
        T, _, Yh = model.mass_and_bias_regressors(ref.reg, meas[0], meas[1], b)
        Yb = model.jerk_bias_regressor(ref.reg, meas[0], meas[1], meas[2])
        j0 = model.nominal_jerk(T, Yb, theta0, 1.0, K0 * (meas[4] - meas[1]))
        zd, zd_dot, zd_ddot0, Psi, th_ddot = step_by_step_reference_signals(
            ref.reg, meas, qd, lam, k_D, gamma_inv, th[:p], th[p:], j0)
        zd_ddot_scale = max(1.0, np.abs(zd_ddot0).max())
        for name, expected, scale in (("zd", zd, None), ("zd_dot", zd_dot, None),
                                      ("zd_ddot0", zd_ddot0, None), ("theta_hat_ddot", th_ddot, None),
                                      ("j0", j0, None), ("T", T, None), ("Yb", Yb, None),
                                      ("Psi", Psi, zd_ddot_scale)):
            scale = scale or max(1.0, np.abs(expected).max())
            err = np.abs(s[name] - (zscale * expected if name in ("zd", "zd_dot", "zd_ddot0") else expected)).max()
            assert err <= 1e-12 * scale, (name, err, scale)
        theta_r, _, K = system.plant.get_parameters(system.plant.GetMyContextFromRoot(ctx))
        expected = model.link_acceleration(T, Yh, theta_r, K, meas[3] - meas[0])
        assert np.abs(meas[2] - expected).max() <= 1e-12 * max(1.0, np.abs(expected).max())


def test_nlink_config_refuses_a_true_arm_outside_its_box():
    """Assumption 1 in Python as on the command line: NLinkConfig names the true parameters
    outside the box (Cases 2 and 3), and allow_outside_box=True runs such an arm."""
    from flexjoint_drake.nlink import Case3Box, NLinkConfig, NLinkGains
    from flexjoint_drake.rigid import FlexibleArm
    nominal, true, box = planar_two_link_arms()          # box: J +/-5 %, k in [18, 22]
    assert NLinkConfig(true, nominal, box=box).outside_box() == []
    soft = FlexibleArm(true.rigid, J=[1.03, 1.2], K=25.0)
    with pytest.raises(ConfigError, match=r"true_arm lies outside box .*J\[1\] = 1\.2 not in "
                                          r"\[0\.95, 1\.05\]; k\[0\] = 25 not in \[18, 22\]; "
                                          r"widen the box or pass allow_outside_box=True"):
        NLinkConfig(soft, nominal, box=box)
    loose = NLinkConfig(soft, nominal, box=box, allow_outside_box=True)
    assert len(loose.outside_box()) == 2
    box3 = Case3Box.around(nominal.rigid.theta(), nominal.J, [20.0, 20.0], theta_rel=0.03,
                           J_rel=0.05, k_rel=0.1)
    stiff = FlexibleArm(true.rigid, J=[1.03, 1.03], K=[21.0, 23.0])
    with pytest.raises(ConfigError, match=r"K\[1\] = 23 not in \[18, 22\]"):
        NLinkConfig(stiff, nominal, box=box3, gains=NLinkGains(case=3))
    with pytest.raises(ConfigError, match="allow_outside_box must be True or False"):
        NLinkConfig(true, nominal, box=box, allow_outside_box="yes")




def test_case1_known_stiffness_is_not_tested_against_the_box():
    """Case 1 knows K: the box's k interval is unused, so a known K = [20, 30] (its mean 25
    the box's k0, 20 outside the +/-10 % interval) is inside the box (before: refused as
    k[0] = 20 not in [22.5, 27.5]); Case 2 tests k = K[0] against that interval."""
    from flexjoint_drake.nlink.config import outside_box
    nominal, _, _ = planar_two_link_arms()
    arm = FlexibleArm(nominal.rigid, J=nominal.J, K=[20.0, 30.0])
    box = NLinkBox.around(nominal.rigid.theta(), nominal.J, 25.0, theta_rel=0.03, J_rel=0.05,
                          k_rel=0.1)
    theta_r = nominal.rigid.regressor_model.theta(nominal.rigid.lumped_parameters())
    assert outside_box(box, theta_r, arm.J, arm.K, case=1) == []
    assert outside_box(box, theta_r, arm.J, arm.K, case=2) == ["k[0] = 20 not in [22.5, 27.5]"]
    config = NLinkConfig(arm, arm, box=box, gains=NLinkGains(case=1))
    assert config.outside_box() == []
    with pytest.raises(ConfigError, match=r"k\[0\] = 20 not in"):
        NLinkConfig(arm, arm, box=box, gains=NLinkGains(case=2))

def test_nlink_config_starts_the_links_moving_and_the_motors_where_given():
    """q1dot for every start; start="given" puts the motors at q2, q2dot; both are in the
    run's record. The logged state at t = 0 is the initial state itself (exact: the log
    copies the context's state), and a start that sets the motors refuses q2."""
    from flexjoint_drake.nlink import NLinkConfig
    nominal, true, box = planar_two_link_arms()
    sim = SimulationOptions(t_final=0.02, log_period=0.01)
    start = dict(q1=(0.1, -0.2), q1dot=(0.3, -0.1), q2=(0.12, -0.15), q2dot=(0.0, 0.4))
    res = simulate(NLinkConfig(true, nominal, box=box, start="given", simulation=sim, **start))
    for name, key in (("q1", "q1"), ("q1dot", "q1_dot"), ("q2", "q2"), ("q2dot", "q2_dot")):
        assert np.array_equal(np.asarray(res[key])[0], start[name]), name
    init = res.record["initial_state"]
    assert init == dict(start="given", **{k: list(v) for k, v in start.items()})
    moving = simulate(NLinkConfig(true, nominal, box=box, start="unloaded", simulation=sim,
                                  q1dot=(0.3, -0.1)))
    assert np.array_equal(np.asarray(moving["q1_dot"])[0], [0.3, -0.1])
    assert np.array_equal(np.asarray(moving["q2_dot"])[0], [0.0, 0.0])
    with pytest.raises(ConfigError, match=r"q2dot given with start='surface'"):
        NLinkConfig(true, nominal, box=box, start="surface", q2dot=(0.0, 0.0))
