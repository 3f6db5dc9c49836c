"""Remark 2 dead zone for the n-link Cases 1, 2 and 3 on the planar 2-link arm.

(a) the radius formulas against a brute-force search over directions; (b) the law:
theta_hat' = theta_hat'' = 0 inside the zone, the plain law outside; (c) the sigma'
identity of the closed loop with the dead zone on; (d) validation; and one short run.
Derivatives are central differences along the diagram's own derivatives (float-only
systems), as in tests/test_nlink.py.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize

from flexjoint_drake.config import ConfigError, TrajectoryConfig
from flexjoint_drake.nlink import NLinkBox, NLinkGains, build_nlink_diagram, craig, simulate_nlink
from flexjoint_drake.nlink import model as nmodel
from flexjoint_drake.simulate_arm import run_nlink
from flexjoint_drake.simulate_options import add_simulate_arguments, resolve
from flexjoint_drake.rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
from flexjoint_drake.nlink.verification import port_reader, rate_along_loop

NOM = PlanarTwoLinkParameters()
TRUE = NOM.replace(m1=1.02, m2=1.02, I1=0.085)    # inside the +/-3 % box (Cases 1, 2)
TRUE3 = NOM.replace(m1=1.005, m2=1.005)           # inside the +/-1 % box (Case 3)
K0, K1 = 20.0, np.array([20.0, 30.0])             # Case 2 nominal k; Case 1 known, unequal K
K3_NOM, K3_TRUE = np.array([20.0, 15.0]), np.array([20.6, 14.6])   # Case 3, inside +/-5 %
GAINS3 = NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005)


def _rigid(params):
    return MultibodyArm.from_string(planar_two_link_urdf(params))


@pytest.fixture(scope="module")
def arms():
    """{case: (nominal, true, box)}. Case 3: a +/-1 % theta_r, +/-5 % K box (see test_case3_auto_...)."""
    rn, rt = _rigid(NOM), _rigid(TRUE)
    out = {2: (FlexibleArm(rn, J=[1.0, 1.0], K=K0), FlexibleArm(rt, J=[1.03, 1.03], K=21.0),
               NLinkBox.around(rn.theta(), [1.0, 1.0], K0, theta_rel=0.03, J_rel=0.05, k_rel=0.1)),
           1: (FlexibleArm(rn, J=[1.0, 1.0], K=K1), FlexibleArm(rt, J=[1.03, 1.03], K=K1),
               NLinkBox.around(rn.theta(), [1.0, 1.0], 25.0, theta_rel=0.03, J_rel=0.05))}
    box3 = craig.Case3Box.around(rn.theta(), [1.0, 1.0], K3_NOM, theta_rel=0.01, J_rel=0.05, k_rel=0.05)
    true3 = FlexibleArm(_rigid(TRUE3), J=[1.03, 1.03], K=K3_TRUE)
    assert box3.contains(true3.rigid.theta(), true3.J, true3.K) == []
    out[3] = (FlexibleArm(rn, J=[1.0, 1.0], K=K3_NOM), true3, box3)
    return out


def _gains(case, **kw):
    # Cases 1, 2: gamma_inv = 1 unless given (the gains these tests were measured with,
    # NLinkGains' default before "auto", the per-case default)
    return (dataclasses.replace(GAINS3, **kw) if case == 3
            else NLinkGains(case=case, **{"gamma_inv": 1.0, **kw}))


def _context_at_error(system, e1, e1dot, eta=None, t=0.0):
    """Context with q1 = q1d + e1, q1' = q1d' + e1' at time t; q2 so that eta = z - zd (default 0)."""
    n = system.n
    ctx = system.create_context()
    ctx.SetTime(t)
    qd = port_reader(system, "trajectory", "q1d")(ctx).reshape(5, n)
    q1, q1dot = qd[0] + e1, qd[1] + e1dot
    ctx = system.create_context(q1=q1, q1dot=q1dot, q2=q1, q2dot=q1dot)
    ctx.SetTime(t)
    zd = port_reader(system, "reference", "zd")(ctx)[:n]          # zd does not depend on q2, q2'
    eta = np.zeros(n) if eta is None else eta
    ctx = system.create_context(q1=q1, q1dot=q1dot, q2=q1 + zd + eta, q2dot=q1dot)
    ctx.SetTime(t)
    return ctx


# ---- (a) the radius formulas ------------------------------------------------------------
def _unit(rng, count, dim):
    u = rng.standard_normal((count, dim))
    return u / np.linalg.norm(u, axis=1)[:, None]


def _worst_directions(ratio, dim, rng, samples=20000, starts=10):
    """Unit vectors maximising ``ratio`` (homogeneous of degree -1): random samples, then BFGS."""
    U = _unit(rng, samples, dim)
    vals = ratio(U)
    best = U[np.argsort(vals)[-starts:]]
    out = [best]
    for u0 in best:
        res = minimize(lambda u: -ratio(u[None] / np.linalg.norm(u))[0], u0, method="BFGS")
        out.append((res.x / np.linalg.norm(res.x))[None])
    return np.vstack([U] + out)


def _case12_terms(lam, k_D, W):
    """(yHy, ||W r||) of rows y = [e1; e1'], H = diag(Lambda K_D Lambda, K_D), r = [Lambda I] y."""
    n = len(lam)

    def terms(Y):
        e1, e1dot = Y[:, :n], Y[:, n:]
        return (np.sum(lam * k_D * lam * e1 ** 2 + k_D * e1dot ** 2, axis=1),
                np.linalg.norm(W * (e1dot + lam * e1), axis=1))
    return terms


def _case12_bound(terms, e):
    """y -> max over ||eta|| <= e of V' = -y^T H y + r^T W eta = -y^T H y + e ||W r|| (eta along W r)."""
    def bound(Y):
        yHy, Wr = terms(Y)
        return -yHy + e * Wr
    return bound


@pytest.mark.parametrize("case", [1, 2])
@pytest.mark.parametrize("lam", [1.0, 2.0])
def test_case12_radius_against_brute_force(case, lam):
    """V' bound <= 0 on the sphere 1.01 R; > 0 somewhere on 0.9 R when the formula is sharp (lambda = 1)."""
    n = 2
    lam_v, k_D = np.full(n, lam), np.array([10.0, 10.0])
    delta, phi = np.array([0.1, 0.08]), np.array([25.0, 30.0])
    W = K1 if case == 1 else np.ones(n)
    R = nmodel.dead_zone_radius(lam_v, k_D, delta, phi, K1 if case == 1 else None)
    e = np.sqrt(n) * delta.max() / phi.min()                       # (2.11b)
    terms = _case12_terms(lam_v, k_D, W)
    bound = _case12_bound(terms, e)
    ratio = lambda U: e * terms(U)[1] / terms(U)[0]                # noqa: E731  (sharp radius along u)
    U = _worst_directions(ratio, 2 * n, np.random.default_rng(case))
    # no tolerance: at 1.01 R the bound is <= lmin(H) 1.01 R (R - 1.01 R) < 0, a 1 % margin
    assert np.all(bound(1.01 * R * U) <= 0.0)
    sharp = np.max(ratio(U))                                       # brute-force sharp radius
    if lam == 1.0:       # H = k_D I: the formula is sharp, 0.9 R is too small
        assert np.max(bound(0.9 * R * U)) > 0.0
        # BFGS stops at gradient norm 1e-5 (default gtol): measured 1.8e-5 below R; a formula
        # off by a missing factor (sqrt 2, 2) would be far outside 1e-4
        assert sharp == pytest.approx(R, rel=1e-4)
    else:                # conservative by the factor the docstring states (1.81 for lambda = 2)
        assert R / sharp == pytest.approx(1.8076, rel=2e-3)        # 2e-3: BFGS's convergence on the ratio


@pytest.mark.parametrize("case", [1, 2])
def test_case12_auto_radius_and_monitor_V_dot_at_worst_eta(arms, case):
    """The diagram's "auto" radius, and its monitor's exact V' <= 0 at 1.01 R with the worst eta."""
    nominal, true, box = arms[case]
    g = NLinkGains(case=case, lam=2.0, dead_zone="auto", gamma_inv=1.0)   # as measured (_gains)
    system = build_nlink_diagram(nominal, nominal, box=box, gains=g)
    n = system.n
    r = g.resolved(n, system.estimator.p)
    W = K1 if case == 1 else np.ones(n)
    R = nmodel.dead_zone_radius(r["lam"], r["k_D"], r["delta"], r["phi"], K1 if case == 1 else None)
    assert system.estimator.dead_zone == R
    e = np.sqrt(n) * r["delta"].max() / r["phi"].min()
    terms = _case12_terms(r["lam"], r["k_D"], W)
    bound = _case12_bound(terms, e)
    # the sharpest directions of the bound (found numerically) and a random one
    U = _worst_directions(lambda U: terms(U)[1] / terms(U)[0], 2 * n, np.random.default_rng(10 + case),
                          samples=2000, starts=2)
    for u in U[-3:]:
        y = 1.01 * R * u
        rr = y[n:] + r["lam"] * y[:n]
        eta = e * W * rr / np.linalg.norm(W * rr)                    # maximises r^T W eta
        ctx = _context_at_error(system, y[:n], y[n:], eta)
        assert port_reader(system, "estimator", "adaptation")(ctx)[0] == 1.0        # outside the zone
        # eta = (q1 + zd + eta - q1) - zd: rounding of |zd| ~ 1 only
        np.testing.assert_allclose(port_reader(system, "controller", "sliding")(ctx).reshape(6, n)[1], eta,
                                   rtol=1e-9, atol=1e-12)
        V_dot = port_reader(system, "monitor", "lyapunov")(ctx)[1]
        # the monitor's exact V' is the bound at this eta; 1e-6 relative: the 1e-12 error of eta
        # times |W r| ~ 1e-2 against |V'| ~ 1e-7..1e-5
        assert V_dot == pytest.approx(bound(y[None])[0], rel=1e-6)
        assert V_dot <= 0.0


def _case3_setup(system):
    """(P, Q, the bound on ||D1_hat^-1|| over the widened box the builder uses: the
    certificate's proven one where it certified, else the sampled max) as it computes them."""
    est = system.estimator
    ctx = est.CreateDefaultContext()
    p = est.parameters(ctx)
    adapt, band = craig.projection_band(p["lower"], p["upper"])
    lo_w, hi_w = p["lower"] - np.where(adapt, band, 0.0), p["upper"] + np.where(adapt, band, 0.0)
    cert = system.d1_certificate
    d = (cert.inverse_norm if cert is not None and cert.method == "certified"
         else craig.max_d1_hat_inverse_norm(est.reg, est.mask, lo_w, hi_w))
    P, _ = craig.lyapunov_matrix(p["kp"], p["kv"], np.eye(2 * system.n))
    return p["P"], P, d, (lo_w, hi_w)


def test_case3_radius_against_brute_force(arms):
    """V' bound -1/2 x^T Q x + d ||B^T P x|| e (d: the builder's bound on ||D1_hat^-1||, proven
    here) <= 0 at 1.01 R, > 0 at 0.9 R."""
    nominal, true, box = arms[3]
    system = build_nlink_diagram(true, nominal, box=box, gains=dataclasses.replace(GAINS3, dead_zone="auto"))
    n = system.n
    P, P_check, d, (lo_w, hi_w) = _case3_setup(system)
    np.testing.assert_allclose(P, P_check, rtol=1e-12)              # Q = 1 (default): same solve
    Q = np.eye(2 * n)
    e = np.sqrt(n) * 0.1 / 25.0
    R = craig.dead_zone_radius(P, Q, np.full(n, 0.1), np.full(n, 25.0), d)
    assert system.estimator.dead_zone == R
    BtP = P[n:]
    bound = lambda X: -0.5 * np.sum(X * (X @ Q), axis=1) + d * e * np.linalg.norm(X @ BtP.T, axis=1)  # noqa: E731
    ratio = lambda U: d * e * np.linalg.norm(U @ BtP.T, axis=1) / (0.5 * np.sum(U * (U @ Q), axis=1))  # noqa: E731
    U = _worst_directions(ratio, 2 * n, np.random.default_rng(3))
    assert np.all(bound(1.01 * R * U) <= 0.0)    # 1 % margin, as in Cases 1 and 2
    assert np.max(bound(0.9 * R * U)) > 0.0      # Q = I: sharp in x for this d
    # the actual w^T eta at sampled D1_hat (the very samples behind d) stays under the bound
    M = craig._sampled_d1_hat(system.estimator.reg, system.estimator.mask, lo_w, hi_w, 4096, 3)
    X = 1.01 * R * U[:200]
    S = X @ BtP.T                                                    # (200, n): B^T P x
    Wv = np.linalg.solve(np.swapaxes(M[:50, None], -1, -2), S[None, :, :, None])[..., 0]
    worst = -0.5 * np.sum(X * (X @ Q), axis=1)[None] + e * np.linalg.norm(Wv, axis=-1)
    assert np.all(worst <= 0.0)


def test_case3_sampled_inverse_norm_converges_on_the_narrow_box(arms):
    """4096 samples (the default) vs 65536: within 1 % on the +/-1 % / +/-5 % box."""
    nominal, true, box = arms[3]
    system = build_nlink_diagram(true, nominal, box=box, gains=GAINS3)
    _, _, proven, (lo_w, hi_w) = _case3_setup(system)
    est = system.estimator
    d = craig.max_d1_hat_inverse_norm(est.reg, est.mask, lo_w, hi_w)
    d_many = craig.max_d1_hat_inverse_norm(est.reg, est.mask, lo_w, hi_w, samples=65536, seed=6)
    # measured: 652.5 vs 655.2 (0.4 %); a sampled maximum approaches the supremum from below
    assert d <= d_many * 1.001 and d >= 0.99 * d_many
    # the builder's bound is the certificate's proven one: above every sampled value (no
    # tolerance: sampled <= sup <= proven exactly); measured 742.6, 1.13x the 65536 samples'
    assert system.d1_certificate.method == "certified" and proven >= d_many


def test_case3_refuses_a_box_where_D1_hat_gets_singular(arms):
    """On the +/-3 % theta_r, +/-10 % K box det D1_hat changes sign among 4096 samples.

    Both the builder's invertibility check (4096 samples) and "auto" (no bound on
    ||D1_hat^-1|| there) must refuse it.
    """
    nominal = arms[3][0]
    wide = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, K3_NOM, theta_rel=0.03, J_rel=0.05,
                                 k_rel=0.1)
    with pytest.raises(ConfigError, match="singular"):
        build_nlink_diagram(nominal, nominal, box=wide, gains=GAINS3)
    with pytest.raises(ConfigError, match="singular"):
        build_nlink_diagram(nominal, nominal, box=wide, gains=dataclasses.replace(GAINS3, dead_zone="auto"))


# ---- (b) the law inside and outside the zone ----------------------------------------------
def _rates(system, ctx):
    """(theta_hat', theta_hat'' of the reference) at ``ctx``."""
    est = system.estimator
    th = port_reader(system, "estimator", "theta_hat")(ctx)
    m = getattr(est, "m", getattr(est, "p", None))
    ref = system.reference
    return th[m:2 * m], ref.signals(ref.GetMyContextFromRoot(ctx))["theta_hat_ddot"]


@pytest.mark.parametrize("case", [1, 2, 3])
def test_no_adaptation_inside_the_zone_and_plain_law_outside(arms, case):
    # plant = nominal model: Case 3's theta_hat'' is evaluated at the nominal link jerk j0
    # (Y1' contains the jerk), which is then the plant's, so the FD check below is exact to O(h^2)
    nominal, _, box = arms[case]
    radius = 0.05
    on = build_nlink_diagram(nominal, nominal, box=box, gains=_gains(case, dead_zone=radius))
    off = build_nlink_diagram(nominal, nominal, box=box, gains=_gains(case))
    n = on.n
    rng = np.random.default_rng(20 + case)
    for scale, inside in ((0.5, True), (3.0, False)):
        y = rng.standard_normal(2 * n)
        y *= scale * radius / np.linalg.norm(y)
        eta = 0.01 * rng.standard_normal(n)
        c_on, c_off = (_context_at_error(s, y[:n], y[n:], eta, t=0.7) for s in (on, off))
        rate, thdd = _rates(on, c_on)
        rate0, thdd0 = _rates(off, c_off)
        assert np.max(np.abs(rate0)) > 0.0 and np.max(np.abs(thdd0)) > 0.0
        if inside:
            assert np.all(rate == 0.0) and np.all(thdd == 0.0)              # exactly
            if case == 3:                                                   # folded into c, dc
                m = on.estimator.m
                th = port_reader(on, "estimator", "theta_hat")(c_on)
                assert np.all(th[3 * m:5 * m] == 0.0)
            else:
                assert port_reader(on, "estimator", "adaptation")(c_on)[0] == 0.0
        else:
            # the same floating-point operations (the factor 1.0 is exact): bitwise equal
            np.testing.assert_array_equal(rate, rate0)
            np.testing.assert_array_equal(thdd, thdd0)
        # theta_hat'' of the reference is the time derivative of the estimator's theta_hat'
        fd = rate_along_loop(on, c_on, lambda c: _rates(on, c)[0])
        # central differences, h = 1e-6: truncation h^2/6 |theta_hat'''| and rounding
        # eps |theta_hat'| / h; measured <= 2e-9 (|theta_hat''| up to ~6e2), while a theta_hat''
        # that ignored the dead zone (or missed a term) is off by O(|theta_hat''|)
        assert np.max(np.abs(fd - thdd)) <= 1e-6 * max(1.0, np.max(np.abs(thdd0)))


# ---- (c) the closed loop's sigma' identity with the dead zone on ---------------------------
@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("radius", [0.05, 10.0])
def test_sigma_dot_identity_with_dead_zone(arms, case, radius):
    """Plant = nominal model: sigma' = f0 + J0^-1 (u - K0 z + d), outside (0.05) and inside (10) the zone."""
    nominal, _, box = arms[case]
    system = build_nlink_diagram(nominal, nominal, box=box, gains=_gains(case, dead_zone=radius))
    n = system.n
    K = np.asarray(nominal.K, float)
    rng = np.random.default_rng(30 + case)
    for _ in range(2):
        y = rng.uniform(-1.0, 1.0, 2 * n)
        # away from the edge: the FD steps (~1e-6) must not cross it
        assert abs(np.linalg.norm(y) - radius) > 1e-2 and (np.linalg.norm(y) > radius) == (radius < 1.0)
        ctx = _context_at_error(system, y[:n], y[n:], 0.05 * rng.standard_normal(n), t=rng.uniform(0, 2))
        sl = port_reader(system, "controller", "sliding")(ctx).reshape(6, n)
        meas = port_reader(system, "plant", "measurement")(ctx).reshape(5, n)
        d = port_reader(system, "disturbance", "d")(ctx)
        expected = sl[4] + (sl[5] - K * (meas[3] - meas[0]) + d) / nominal.J
        fd = rate_along_loop(system, ctx, lambda c: port_reader(system, "controller", "sliding")(c)[:n])
        # the error budget of tests/test_nlink.py: h = 1e-6 central differences, <~ 1e-5 of |u|
        assert np.max(np.abs(fd - expected)) <= 1e-5 * max(1.0, np.max(np.abs(sl[5])))


@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("radius", [0.05, 10.0])
def test_monitor_V_dot_is_the_time_derivative_of_V_with_dead_zone(arms, case, radius):
    """The monitor's V' against the FD of its V, true plant != model, outside (0.05) and inside (10).

    Inside the zone theta_hat' = 0, so V' carries th~^T (Gamma theta_hat' + Y^T r) (Cases 1/2)
    or the projection-factor term (Case 3); without it V' was off by ~2 % (measured).
    """
    nominal, true, box = arms[case]
    system = build_nlink_diagram(true, nominal, box=box, gains=_gains(case, dead_zone=radius))
    n = system.n
    rng = np.random.default_rng(40 + case)
    lyap = port_reader(system, "monitor", "lyapunov")
    for _ in range(2):
        y = rng.uniform(-1.0, 1.0, 2 * n)
        assert abs(np.linalg.norm(y) - radius) > 1e-2     # the FD steps must not cross the edge
        ctx = _context_at_error(system, y[:n], y[n:], 0.05 * rng.standard_normal(n), t=rng.uniform(0, 2))
        fd = rate_along_loop(system, ctx, lambda c: lyap(c)[0])
        # h = 1e-6 central differences of V ~ 1e-3..10: truncation and rounding <~ 1e-7, and
        # 1e-5 relative to |V'| (~1..10) leaves margin while the missing term (~2e-1) fails
        assert abs(fd - lyap(ctx)[1]) <= 1e-5 * max(1.0, abs(lyap(ctx)[1]))


# ---- (d) validation and the CLI ------------------------------------------------------------
@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "automatic", "0.1", True, [0.1, 0.2], None])
def test_bad_dead_zone_raises(arms, bad):
    nominal, _, box = arms[2]
    with pytest.raises(ConfigError, match="dead_zone"):
        NLinkGains(dead_zone=bad).resolved(2, 6)
    with pytest.raises(ConfigError, match="dead_zone"):
        build_nlink_diagram(nominal, nominal, box=box, gains=NLinkGains(dead_zone=bad))


def test_case3_auto_needs_projection(arms):
    nominal, _, box = arms[3]
    with pytest.raises(ConfigError, match="dead_zone"):
        build_nlink_diagram(nominal, nominal, box=box,
                            gains=dataclasses.replace(GAINS3, dead_zone="auto", projection=False))


def test_dead_zone_defaults_off_and_valid_values_resolve():
    assert NLinkGains().dead_zone == 0.0 and NLinkGains().resolved(2, 6)["dead_zone"] == 0.0
    assert NLinkGains(dead_zone=0.02).resolved(2, 6)["dead_zone"] == 0.02
    assert NLinkGains(dead_zone="auto").resolved(2, 6)["dead_zone"] == "auto"


def test_cli_dead_zone_option(tmp_path):
    p = argparse.ArgumentParser()
    add_simulate_arguments(p)
    assert resolve(p.parse_args(["--model", "two-link"]))[1].dead_zone == "0"
    _, args = resolve(p.parse_args(["--model", "two-link", "--dead-zone", "nope",
                                    "--out", str(tmp_path)]))
    with pytest.raises(ConfigError, match="--dead-zone"):
        run_nlink(args)


# ---- one short run crossing the zone's edge ------------------------------------------------
def test_run_crosses_into_the_dead_zone_and_stops_adapting(arms):
    """Case 2, 0.2 s on the surface from 0.02 rad off, radius 0.05: inside, out (e1' builds up), back in.

    Measured ||[e1; e1']||: 0.028 at 0, 0.058 at 0.05 s, 0.047 at 0.15 s.
    """
    nominal, true, box = arms[2]
    radius = 0.05
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, 0.5)),
            TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, -0.4))]
    system = build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(lam=2.0, dead_zone=radius),
                                 trajectories=traj, log_period=0.005)
    ctx = system.create_context(q1=[0.02, -0.02], on_surface=True)
    theta0 = system.estimator.GetMyContextFromRoot(ctx).get_continuous_state_vector().CopyToVector()
    r = simulate_nlink(system, 0.2, ctx)
    assert not r.diverged
    n, p = system.n, system.estimator.p
    ynorm = np.linalg.norm(r.ports["tracking_error"][:, :2 * n], axis=1)
    theta, rate = r.ports["theta_hat"][:, :p], r.ports["theta_hat"][:, p:]
    inside = ynorm <= radius
    assert inside[0] and not inside.all() and inside[-1]         # in, out, back in
    assert np.all(rate[inside] == 0.0)                           # the logged law, exactly
    assert np.all(np.abs(rate[~inside]).max(axis=1) > 0.0)
    first_out, last_out = np.flatnonzero(~inside)[[0, -1]]
    # frozen while inside (y moves smoothly, it does not leave between 5 ms samples): exactly
    np.testing.assert_array_equal(theta[:first_out], np.broadcast_to(theta0, theta[:first_out].shape))
    np.testing.assert_array_equal(theta[last_out + 1:], np.broadcast_to(theta[last_out + 1],
                                                                         theta[last_out + 1:].shape))
    assert np.any(theta[last_out] != theta0)                     # it adapted while outside
    assert np.all(np.abs(r.sigma) <= 1.05 * 0.1)                 # 5 %: integrator error at the layer edge


# ---- the one dead-zone test every estimator calls -------------------------------------------
def test_outside_dead_zone_on_floats_batches_joints_and_symbols():
    """tracking.outside_dead_zone: ||y|| = radius counts as inside (3-4-5: exact squares); one
    joint elementwise over samples; n joints summed over an axis; recorded on CasADi SX
    (craig.adaptation_terms' route) it gives the float flags."""
    from flexjoint_drake.tracking import outside_dead_zone
    assert not outside_dead_zone(3.0, 4.0, 5.0) and outside_dead_zone(3.0, 4.0, 4.99)
    np.testing.assert_array_equal(outside_dead_zone(np.array([3.0, 0.1]), np.array([4.0, 0.1]), 1.0),
                                  [True, False])
    e1, e1dot = np.array([[3.0, 0.0], [0.1, 0.1]]), np.array([[0.0, 4.0], [0.1, 0.1]])
    np.testing.assert_array_equal(outside_dead_zone(e1, e1dot, 5.0, axis=1), [False, False])
    np.testing.assert_array_equal(outside_dead_zone(e1, e1dot, 4.9, axis=1), [True, False])
    ca = pytest.importorskip("casadi")
    x, r = ca.SX.sym("x", 4), ca.SX.sym("r")
    flag = ca.Function("f", [x, r], [outside_dead_zone(np.array([x[0], x[1]]), np.array([x[2], x[3]]),
                                                       r, axis=-1)])
    for row, row_dot in zip(e1, e1dot):
        for radius in (5.0, 4.9, 0.1, 0.2):
            assert float(flag(np.concatenate([row, row_dot]), radius)) == float(
                outside_dead_zone(row, row_dot, radius, axis=-1)), (row, radius)
