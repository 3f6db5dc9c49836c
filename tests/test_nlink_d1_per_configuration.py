"""Case 3's per-configuration certificate that D1_hat is invertible over the widened box
(nlink/d1_certificate.py, "Per configuration"), where the all-q proof is intractable (chain7).

- at random q, where it certifies, det D1_hat has one sign at every vertex (2-link: all 512)
  or at many random vertices and interior points (chain7), and the bound on ||D1_hat^-1||
  covers the sampled maximum; the compiled kernel gives the numpy route's bound;
- where brute force finds a sign change (2-link, a box just past the singular one), it does
  not certify: the mutation test (a weaker G_bar, e.g. G/2 or without the absolute value,
  certifies there, see test_it_does_not_certify_where_det_changes_sign);
- a wide box is refused when the diagram is built, with the spectral radius and q;
- a chain7 Case 3 diagram records "per-configuration" and checks at every evaluation;
- a run that reaches a configuration where it fails ends cleanly, the time and q reported.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from conftest import numpy_backend
from flexjoint_drake.config import ConfigError, TrajectoryConfig
from flexjoint_drake.nlink import NLinkGains, build_nlink_diagram, craig, simulate_nlink
from flexjoint_drake.nlink import d1_certificate as d1c
from flexjoint_drake.rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf

K2 = np.array([20.0, 15.0])
K7 = np.full(7, 500.0)
#: relative tolerance of the norm bound against the sampled max ||D1_hat^-1||_2: both carry
#: rounding of ~cond(D1_hat) eps (cond <~ 4e3 on chain7, i.e. ~1e-12); 1e-9 is far above
#: that and far below any real miss (a halved G_bar lowers the bound by tens of percent)
NORM_RTOL = 1e-9


def _rigid(which):
    if which == "two-link":
        return MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters()))
    return MultibodyArm.chain7()


_SETUP = {}


def _setup(which):
    if which not in _SETUP:
        rigid = _rigid(which)
        reg = rigid.regressor_model
        _SETUP[which] = rigid, reg, craig.active_columns(reg)
    return _SETUP[which]


def _widened(which, theta_rel, k_rel):
    """(reg, mask, lo_w, hi_w): the Case 3 box around the arm (J 1, K2 or K7), widened by the
    projection band as _build_case3 does."""
    rigid, reg, mask = _setup(which)
    n = reg.n
    K0 = K2 if n == 2 else K7
    box = craig.Case3Box.around(rigid.theta(), np.ones(n), K0, theta_rel=theta_rel, J_rel=0.05,
                                k_rel=k_rel)
    return (reg, mask, *craig.widened_bounds(*craig.parameter_bounds(mask, box)))


def _points(mask, lo, hi, rng, vertices, interior):
    """Estimates theta (V, m) in the box: every vertex (``vertices`` None) or that many random
    ones, plus ``interior`` uniform points."""
    m = int(mask.sum())
    if vertices is None:
        t = np.array(list(itertools.product((0.0, 1.0), repeat=m)))
    else:
        t = rng.integers(0, 2, (vertices, m)).astype(float)
    t = np.vstack([t, rng.uniform(0, 1, (interior, m))])
    return lo + t * (hi - lo)


def _d1_hat(T, mask, theta):
    """D1_hat (s, V, n, n) at mass columns T (s, n, n, p) and estimates theta (V, m)."""
    blocks = np.zeros((len(theta),) + mask.shape)
    blocks[:, mask] = theta
    return np.einsum("sikp,vip->svik", T, blocks)


@pytest.mark.parametrize("which, theta_rel, k_rel, count, vertices", [
    ("two-link", 0.02, 0.06, 48, None),       # the CLI box: rho(G_bar) <= 0.86
    ("two-link", 0.022, 0.066, 48, None),     # 1.1 x it: up to 0.94 near q2 = 0
    ("chain7", 0.02, 0.05, 8, 1024),          # up to 0.88
    ("chain7", 0.02, 0.06, 8, 1024)])         # the CLI box: up to ~1.0 (split where needed)
def test_where_it_certifies_det_has_one_sign_and_the_norm_bound_holds(which, theta_rel, k_rel,
                                                                     count, vertices):
    reg, mask, lo, hi = _widened(which, theta_rel, k_rel)
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, (count, reg.n))
    q[0] = 0.0                                 # the 2-link arm's worst configuration (q2 = 0)
    cert = d1c.certify_at(reg, mask, lo, hi, q)
    assert np.all(cert.ok), cert.radius        # these boxes are certified at every q
    assert np.all(cert.rho < 1.0) and np.all(cert.pieces >= 1)
    T = d1c.mass_columns(reg, q)
    D = _d1_hat(T, mask, _points(mask, lo, hi, rng, vertices, 512))        # (s, V, n, n)
    det = np.linalg.det(D)
    centre = np.linalg.det(_d1_hat(T, mask, 0.5 * (lo + hi)[None]))[:, 0]
    assert np.all(det * np.sign(centre)[:, None] > 0.0)                    # one sign per q
    sampled = 1.0 / np.linalg.svd(D, compute_uv=False)[..., -1].min(axis=1)
    assert np.all(sampled <= cert.inverse_norm * (1 + NORM_RTOL))
    # the compiled kernel (RuntimeCheck with kernels) gives the numpy bound of the whole box;
    # same operations in another order: rtol 1e-12 (measured 1.4e-15 on chain7)
    out = np.zeros(1)
    for k in np.flatnonzero(cert.pieces == 1):
        d1c._neumann_kernel(np.ascontiguousarray(np.swapaxes(T[k], 0, 1)),
                            *d1c.box_blocks(mask, lo, hi), out)
        assert out[0] == pytest.approx(cert.rho[k], rel=1e-12)


def test_it_does_not_certify_where_det_changes_sign():
    """2-link arm, the (2 %, 6 %) box x 1.2 (singular from x 1.1675: d1_certificate's
    vertex proof, craig's docstring): at every q2 of a grid near 0 where det D1_hat takes both
    signs over the 512 vertices, the certificate must fail (it is a proof where it holds).
    Mutations checked by hand (monkeypatching d1_certificate._neumann_test): G_bar / 2, and
    |sum_p w B| instead of sum_p w |B|, both certify at q2 = 0 here and fail this test (and
    give a norm bound below the sampled one in the test above). Measured: the intact
    certificate fails at exactly the 25 grid points |q2| <= 0.12 where brute force finds the
    sign change (sharp here, with the splitting)."""
    reg, mask, lo, hi = _widened("two-link", 0.024, 0.072)
    q = np.stack([np.zeros(61), np.linspace(-0.3, 0.3, 61)], 1)
    cert = d1c.certify_at(reg, mask, lo, hi, q)
    det = np.linalg.det(_d1_hat(d1c.mass_columns(reg, q), mask,
                                _points(mask, lo, hi, np.random.default_rng(0), None, 0)))
    changes = (det.min(axis=1) < 0.0) & (det.max(axis=1) > 0.0)
    assert changes.sum() >= 3                      # the box is singular at q2 = 0 and near it
    assert not np.any(cert.ok[changes])
    assert np.all(cert.ok[np.abs(q[:, 1]) >= 0.2])     # and it certifies away from q2 = 0


def test_a_wide_box_is_refused_with_the_spectral_radius():
    """chain7 +/-2 % theta_r, +/-8 % K: rho(G_bar) >= 1 over the whole box at ~10 % of the
    sampled configurations, and q = 0 fails even split into 64 pieces (measured 1.24)."""
    reg, mask, lo, hi = _widened("chain7", 0.02, 0.08)
    with pytest.raises(ConfigError, match=r"too wide for the per-configuration certificate.*"
                                          r"q = \[0\. 0\. .*spectral radius of G_bar .* is 1\.2\d* >= 1.*"
                                          r"64 pieces; narrow the theta_r or K bounds"):
        craig.certify_invertible_over_box(reg, mask, lo, hi)


def test_chain7_case3_diagram_records_and_checks_the_certificate():
    rigid, reg, _ = _setup("chain7")
    arm = FlexibleArm(rigid, J=np.full(7, 0.1), K=K7)
    box = craig.Case3Box.around(rigid.theta(), arm.J, K7, theta_rel=0.02, J_rel=0.05, k_rel=0.06)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's, not ours
        system = build_nlink_diagram(arm, arm, box=box, gains=NLinkGains(
            case=3, lam=2.0, delta=0.1, gamma_inv=1e-6, kp=100.0, kv=20.0))
    cert = system.d1_certificate
    assert cert.method == "per-configuration" and "6 joint angles" in cert.reason
    assert cert.rho < 1.0 and cert.samples == 4096
    assert cert.record()["method"] == "per-configuration"
    check = system.estimator.d1_check
    assert check is not None and check.calls == 0
    ctx = system.create_context(q1=np.full(7, 0.1))
    est = system.estimator
    est.GetOutputPort("theta_hat").Eval(est.GetMyContextFromRoot(ctx))
    assert check.calls == 1


def _forced_per_configuration(monkeypatch):
    """The builder's box check replaced: "per-configuration" without the build-time samples
    (a box they would refuse reaches the run)."""
    def accept(reg, mask, lower, upper):
        return d1c.D1Certificate("per-configuration", float("nan"), reason="test: not sampled")
    monkeypatch.setattr(craig, "certify_invertible_over_box", accept)


@pytest.mark.parametrize("route", ["default", "numpy"])
def test_a_run_reaching_a_configuration_where_it_fails_ends_cleanly(monkeypatch, route):
    """2-link arm, the (2 %, 6 %) box x 1.3 (the certificate fails for |q2| < 0.25), forced
    per configuration, q2 driven from 0.6 to 0 in 0.5 s: the run stops where |q2| first
    gets below ~0.25, with the time and q in the divergence reason; the logs until then are
    kept. "default": the kernel route of RuntimeCheck (where numba is), "numpy": numpy laws."""
    _forced_per_configuration(monkeypatch)
    rigid, reg, mask = _setup("two-link")
    arm = FlexibleArm(rigid, J=[1.0, 1.0], K=K2)
    box = craig.Case3Box.around(rigid.theta(), arm.J, K2, theta_rel=0.026, J_rel=0.05, k_rel=0.078)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.0, 0.0)),
            TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.6, 0.0))]
    kw = {} if route == "default" else dict(backend=numpy_backend())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's, not ours
        system = build_nlink_diagram(arm, arm, box=box, trajectories=traj, log_period=0.01,
                                     gains=NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005),
                                     **kw)
    assert system.estimator.d1_check is not None
    r = simulate_nlink(system, 0.6, system.create_context(q1=[0.0, 0.6], on_surface=True))
    assert r.diverged and 0.05 < r.divergence_time < 0.5
    reason = r.divergence_reason
    assert reason.startswith("certificate failure: "), reason       # not the integrator's
    assert "at t = " in reason and "q = [" in reason and "spectral radius" in reason, reason
    q2 = float(reason.split("q = [")[1].split("]")[0].split()[1])
    # it stopped at the band's edge (on a grid of 0.0087 rad it fails at |q2| <= 0.2531, not
    # at 0.2618), not deep inside: the first q that fails ends the run (0.2: a margin of ~40 ms
    # at the trajectory's ~1.2 rad/s; measured 0.2584 at t = 0.264 s)
    assert 0.2 < q2 < 0.2618, reason
    assert np.all(np.isfinite(r.signals["e1"])) and r.t[-1] <= r.divergence_time + 1e-12


def test_the_runtime_check_uses_the_contexts_projection_bounds(monkeypatch):
    """The projection box is a numeric parameter: a context whose bounds are wider than the
    built ones gets its D1_hat checked over *its* box. The 2-link (2 %, 6 %) box passes
    along the run (the all-q proof holds there up to 1.167x); the same diagram with the
    context's bounds set to the 1.3x box of the test above stops where |q2| < ~0.25 (a
    check still on the built bounds lets this run finish: checked by disabling the update)."""
    _forced_per_configuration(monkeypatch)
    rigid, reg, mask = _setup("two-link")
    arm = FlexibleArm(rigid, J=[1.0, 1.0], K=K2)
    narrow = craig.Case3Box.around(rigid.theta(), arm.J, K2, theta_rel=0.02, J_rel=0.05, k_rel=0.06)
    wide = craig.Case3Box.around(rigid.theta(), arm.J, K2, theta_rel=0.026, J_rel=0.05, k_rel=0.078)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.0, 0.0)),
            TrajectoryConfig(kind="waypoints", times=(0.0, 0.5), waypoints=(0.6, 0.0))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's, not ours
        system = build_nlink_diagram(arm, arm, box=narrow, trajectories=traj, log_period=0.01,
                                     gains=NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005))
    start = dict(q1=[0.0, 0.6], on_surface=True)
    assert not simulate_nlink(system, 0.6, system.create_context(**start)).diverged
    ctx = system.create_context(**start)
    est = system.estimator
    values = est.GetMyMutableContextFromRoot(ctx).get_mutable_numeric_parameter(est._p)
    v = values.get_value().copy()
    n, m = 2, int(mask.sum())
    lower, upper = craig.parameter_bounds(mask, wide)
    v[3 * n + m:3 * n + 2 * m], v[3 * n + 2 * m:3 * n + 3 * m] = lower, upper   # [.., lower, upper, ..]
    values.SetFromVector(v)
    assert np.array_equal(est.parameters(est.GetMyContextFromRoot(ctx))["upper"], upper)
    r = simulate_nlink(system, 0.6, ctx)
    assert r.diverged and r.divergence_reason.startswith("certificate failure: "), r.divergence_reason
    q2 = float(r.divergence_reason.split("q = [")[1].split("]")[0].split()[1])
    assert 0.2 < q2 < 0.2618, r.divergence_reason        # the band of the test above


@pytest.mark.parametrize("fused", [True, False])
def test_an_ensemble_starting_where_it_fails_ends_cleanly_at_t0(monkeypatch, fused):
    """The 1.3x box of the tests above, forced per configuration, two arms started at
    q2 = 0.1 (inside the band |q2| < ~0.25 where the certificate fails): the first
    evaluation is the start's log, outside the steps; the ensemble reports every sample
    diverged at t = 0 with the certificate's reason instead of raising (both routes)."""
    from flexjoint_drake.config import SimulationOptions
    from flexjoint_drake.nlink import NLinkConfig
    from flexjoint_drake.nlink.ensemble import simulate_nlink_ensemble
    _forced_per_configuration(monkeypatch)
    rigid, reg, mask = _setup("two-link")
    arm = FlexibleArm(rigid, J=[1.0, 1.0], K=K2)
    box = craig.Case3Box.around(rigid.theta(), arm.J, K2, theta_rel=0.026, J_rel=0.05, k_rel=0.078)
    config = NLinkConfig(arm, arm, box=box, q1=(0.0, 0.1), start="unloaded",
                         gains=NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005),
                         simulation=SimulationOptions(t_final=0.05, log_period=0.01))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the layer check's, not ours
        res = simulate_nlink_ensemble(config, [arm, arm], fixed_step=5e-4, fused=fused)
    assert res.extra["fused"] is fused
    assert res.diverged.all() and np.all(res.divergence_time == 0.0), res.divergence_time
    for reason in res.divergence_reason:
        assert reason.startswith("certificate failure: ") and "q = [" in reason, reason
