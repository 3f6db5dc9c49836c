"""Step 3 of the paper: the closed-loop Lyapunov function V, eq. (2.9), Case 2."""

import numpy as np
import pytest

from flexjoint_drake import LyapunovIncreaseError, assert_lyapunov_nonincreasing, simulate
from flexjoint_drake.testing import boundary_layer_allowance
from flexjoint_drake.verification import lyapunov_rate_on_surface

from conftest import central_difference, central_difference_error_bound, sign_surface_config


@pytest.fixture(scope="module")
def surface_samples():
    # 16 box corners + 16 random plants, 30 states each = 960 samples.
    return lyapunov_rate_on_surface(parameter_samples=16, state_samples=30, seed=1)


def test_samples_lie_on_the_sliding_surface(surface_samples):
    """sigma = eta' + phi eta = 0: eta = 0 (q2 = q1 + zd) and eta' = 0 (q2' = q1' + zd')."""
    c = surface_samples
    # eta and eta' are formed from q2 = q1 + zd and q2' = q1' + zd': rounding only
    # (|zd| ~ 1e2, |zd'| ~ 1e3: a few ulps of those)
    assert np.max(np.abs(c.eta)) < 1e-11
    assert np.max(np.abs(c.eta_dot)) < 1e-10
    assert np.max(np.abs(c.sigma)) < 1e-9     # eta' + phi eta, phi ~ 10: the two above
    # so the sliding law acts with sat(sigma/delta) = 0: its torque is the equivalent control
    # k0 z - J0 f0 (the switching term vanishes); rounding relative to the terms (|u| ~ 1e3)
    scale = np.maximum(1.0, np.abs(c.u_equivalent))
    assert np.max(np.abs(c.u - c.u_equivalent) / scale) < 1e-9
    # and the samples are not trivially at rest: the motor moves
    assert np.median(np.abs(c.u)) > 1e-2


def test_V_nonincreasing_on_sliding_surface_across_the_box(surface_samples):
    """The Lyapunov claim (2.9b): V' <= 0 wherever eta = 0, every plant in the box.

    V' here is d/dt V(x(t), t) along the closed loop's own time derivatives
    (BatchEvalTimeDerivatives on the diagram), by automatic differentiation of
    the monitor's V, so neither the V' formula nor the hand derivation enters.
    """
    c = surface_samples
    assert np.all(c.V_dot_autodiff <= 1e-12)  # 1e-12: rounding of the AD sums (|terms| <= 1e3)
    # strictly negative away from e1 = e1' = 0, and equal to the theory's quadratic form
    away = np.hypot(c.e1, c.e1_dot) > 1e-3
    assert away.sum() > 0.9 * len(c.e1)
    assert np.all(c.V_dot_autodiff[away] < 0.0)
    # AD and -k_D e1'^2 - k_D lambda^2 e1^2 are both exact: they agree to rounding,
    # relative to the size of the terms (up to ~3e2).
    scale = np.maximum(1.0, np.abs(c.V_dot_theory))
    assert np.max(np.abs(c.V_dot_autodiff - c.V_dot_theory) / scale) < 1e-10


def test_exact_V_dot_identity_off_the_surface():
    """Off the surface V' = -k_D e1'^2 - k_D lambda^2 e1^2 + r eta (the monitor's V_dot)."""
    c = lyapunov_rate_on_surface(parameter_samples=4, state_samples=25, seed=2, off_surface=0.5)
    assert np.max(np.abs(c.eta)) > 0.1  # really off the surface
    scale = np.maximum(1.0, np.abs(c.V_dot_monitor))
    # both sides exact; rounding relative to the terms' size
    assert np.max(np.abs(c.V_dot_autodiff - c.V_dot_monitor) / scale) < 1e-10
    # and the boundary-layer term is what separates it from the surface's quadratic form
    assert np.max(np.abs(c.V_dot_monitor - c.V_dot_theory)) > 1e-2


def test_exact_V_dot_identity_inside_the_dead_zone():
    """Inside the Remark 2 dead zone theta_hat' = 0, so the adaptation law no longer cancels
    r Y th~: the monitor keeps the term th~^T (Gamma theta_hat' + Y^T r) and stays exact."""
    from flexjoint_drake import Gains, KwanYeungConfig
    # a radius no sampled state reaches: every sample is inside the zone
    cfg = KwanYeungConfig(gains=Gains(dead_zone=1e3))
    inside = lyapunov_rate_on_surface(cfg, parameter_samples=4, state_samples=25, seed=2,
                                      off_surface=0.5)
    adapting = lyapunov_rate_on_surface(parameter_samples=4, state_samples=25, seed=2,
                                        off_surface=0.5)
    assert np.array_equal(inside.states, adapting.states)     # the same states, same seed
    scale = np.maximum(1.0, np.abs(inside.V_dot_monitor))
    # both sides exact; rounding relative to the terms' size (as off the surface)
    assert np.max(np.abs(inside.V_dot_autodiff - inside.V_dot_monitor) / scale) < 1e-10
    # the frozen-adaptation term is really there: V' differs from the adapting loop's
    assert np.max(np.abs(inside.V_dot_monitor - adapting.V_dot_monitor)) > 1e-2


def test_monitor_V_dot_equals_finite_difference_of_V(fine_reaching_run):
    """Along a simulated run (1 ms log), V_dot from the monitor = dV/dt by central differences."""
    r = fine_reaching_run
    fd = central_difference(r.t, r["V"])
    # truncation bound h^2/6 |V'''| (estimated from the data), plus the integrator's
    # error (accuracy 1e-8 relative on states, V ~ 6: contributes < 1e-6 over 2h)
    tol = central_difference_error_bound(r.t, r["V"]) + 1e-6
    err = np.abs(fd - r["V_dot"][1:-1])
    assert np.all(err <= tol), f"worst at t = {r.t[1:-1][np.argmax(err - tol)]:.3f}"
    assert np.max(np.abs(r["V_dot"])) > 1.0  # a real signal, not a flat line


def test_V_nonincreasing_in_ideal_sliding_from_the_surface():
    """sgn switching started on the surface: ideal sliding, V' <= 0 up to the chattering band.

    A fixed step h leaves sigma chattering about 0 instead of sigma = 0 exactly, so
    eta (eta' + phi eta = sigma) is not exactly 0; V' = (<= 0) + r eta, so V can rise
    at most by T max|r| max|eta| (both from the ports, not from V). The band must
    shrink with h: ideal sliding is recovered as h -> 0.
    """
    etas = []
    for h in (2e-4, 1e-4):
        res = simulate(sign_surface_config(h), name=f"sign_h{h}")
        assert not res.diverged
        eta = np.max(np.abs(res["eta"]))
        etas.append(eta)
        T = res.t[-1] - res.t[0]
        assert_lyapunov_nonincreasing(res, atol=T * np.max(np.abs(res["r"])) * eta)
        assert res["V"][-1] < 0.1 * res["V"][0]  # V really decreases: not a flat signal
        assert res.reaching_time == 0.0
    # measured: max|eta| = 4.8e-3 at h = 2e-4 and 2.5e-3 at 1e-4 (first order in h)
    assert etas[1] < 0.75 * etas[0]


def test_V_after_reaching_with_boundary_layer(paper_run, surface_run):
    """With sat(sigma/delta) V' = (<= 0) + r eta: V may rise, by at most the integral of (r eta)+.

    The bound uses r and eta from the estimator's and controller's ports, not V.
    """
    for res in (paper_run, surface_run):
        assert res.reaching_time is not None
        # integral of (r eta)+ after reaching; + 1e-9: integrator/log rounding of V
        allowed = boundary_layer_allowance(res) + 1e-9
        assert_lyapunov_nonincreasing(res, after_reaching=True, atol=allowed)


def test_V_rises_during_reaching_so_the_helper_can_fail(paper_run):
    """From the all-zero state V rises during reaching: the helper must report it."""
    with pytest.raises(LyapunovIncreaseError, match=r"V rose by .* from V\(.* s\)"):
        assert_lyapunov_nonincreasing(paper_run, atol=1e-3)


def test_helper_argument_errors(paper_run):
    with pytest.raises(TypeError):
        assert_lyapunov_nonincreasing(t=[0, 1])
    with pytest.raises(LyapunovIncreaseError, match="no samples"):
        assert_lyapunov_nonincreasing(paper_run, t_from=50.0)
    with pytest.raises(LyapunovIncreaseError, match="not finite"):
        assert_lyapunov_nonincreasing(t=[0.0, 1.0], V=[1.0, np.nan])


def _rise_brute_force(t, V, t_from):
    """max V(t2) - V(t1) over t_from <= t1 <= t2 by enumerating every pair (the oracle)."""
    idx = [i for i in range(len(t)) if t[i] >= t_from]
    if not np.isfinite(t_from) or not idx:
        return float("nan")
    return max(V[j] - V[i] for i in idx for j in idx if j >= i)


def test_rise_after_is_the_largest_increase_over_every_pair_of_times():
    """testing.rise_after (the one definition of V's rise after reaching: single runs,
    one-link and n-link ensembles) against the pairwise enumeration, row by row."""
    from flexjoint_drake.testing import largest_rise, rise_after
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 2.0, 41)
    V = np.cumsum(rng.normal(size=(7, len(t))), axis=1)
    t_from = np.array([0.0, 0.5, 1.0, 1.97, 2.0, 2.5, np.nan])   # last two: no window
    rows = rise_after(t, V, t_from)
    for i in range(len(V)):
        want = _rise_brute_force(t, V[i], t_from[i])
        scalar = rise_after(t, V[i], t_from[i])
        if np.isnan(want):
            assert np.isnan(rows[i]) and np.isnan(scalar)
        else:
            # the same max of the same differences (no arithmetic beyond one subtraction)
            assert rows[i] == want == scalar
    assert rise_after(t, -t, 0.0) == 0.0                      # V never rises
    assert rise_after(t, V[0], 0.0) == largest_rise(t, V[0])[0]
