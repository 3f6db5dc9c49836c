"""Case 3's D1_hat = K^-1 D invertible over the whole widened projection box, proven.

craig.certify_invertible_over_box (nlink/d1_certificate.py) on the planar 2-link arm:
the vertex argument at fixed q (det D1_hat is affine in each row's estimates) and a grid
over q2 with a Lipschitz bound from det's exact trig coefficients. The checks here test
the proof's claim, det D1_hat(q, theta) >= the certified bound at q's nearest grid point,
at random (q, theta); and that the same check catches a broken proof.
"""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake.config import ConfigError
from flexjoint_drake.nlink import NLinkGains, build_nlink_diagram, craig
from flexjoint_drake.nlink import d1_certificate as d1c
from flexjoint_drake.rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf

K_NOM = [20.0, 15.0]


@pytest.fixture(scope="module")
def arm():
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters())),
                          J=[1.0, 1.0], K=K_NOM)
    reg = nominal.rigid.regressor_model
    return nominal, reg, craig.active_columns(reg)


def _box(nominal, theta_rel, k_rel):
    return craig.Case3Box.around(nominal.rigid.theta(), nominal.J, K_NOM, theta_rel=theta_rel,
                                 J_rel=0.05, k_rel=k_rel)


def _widened(nominal, mask, theta_rel, k_rel):
    """[lo_w, hi_w]: the Case 3 parameter box widened by the projection band (as _build_case3)."""
    lower, upper = craig.parameter_bounds(mask, _box(nominal, theta_rel, k_rel))
    adapt, band = craig.projection_band(lower, upper)
    return lower - np.where(adapt, band, 0.0), upper + np.where(adapt, band, 0.0)


def _det(reg, mask, q, theta):
    """det D1_hat at configurations q (s, n) and estimates theta (s, m), from the regressor."""
    blocks = np.zeros((len(q),) + mask.shape)
    blocks[:, mask] = theta
    return np.linalg.det(np.einsum("sikp,sip->sik", d1c.mass_columns(reg, q), blocks))


def _violations(cert, reg, mask, lo, hi, count=2000, seed=0):
    """(det, certified bound) at ``count`` random q and theta in [lo, hi]: half uniform inside,
    half at random vertices (the proof's claim is det >= bound at every one)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (count, reg.n))
    t = rng.uniform(0.0, 1.0, (count, len(lo)))
    t[count // 2:] = rng.integers(0, 2, t[count // 2:].shape)
    det = _det(reg, mask, q, lo + t * (hi - lo))
    return det, cert.bound_at(q)


def test_cli_box_is_certified_and_the_claim_holds_at_random_points(arm):
    """The CLI's Case 3 box (+/-2 % theta_r, +/-6 % K, widened): det D1_hat > 0 proven; at 2000
    random (q, theta) det > 0 and det >= the certified bound at q's grid point."""
    nominal, reg, mask = arm
    lo, hi = _widened(nominal, mask, 0.02, 0.06)
    cert = craig.certify_invertible_over_box(reg, mask, lo, hi)
    assert cert.method == "certified" and cert.joints == (1,)      # D depends on q2 only
    # ... checked at 32 random q in both angles: T's degree-1 trig fit in q2 reproduces it
    # to rounding (1e-13: ~100 eps of the fit's few sums; measured 1.8e-15)
    assert d1c.trig_structure(reg).residual < 1e-13
    assert cert.min_det > 0.0 and cert.vertices == 128
    det, bound = _violations(cert, reg, mask, lo, hi)
    # no tolerance: the bound is below det at the grid point by the Lipschitz slack (~1e-5),
    # 1e11 times det's rounding (~1e-20), so rounding cannot decide these comparisons
    assert np.all(det > 0.0) and np.all(det >= bound)
    assert det.min() >= cert.min_det
    # the proof is sharp: the true minimum lies within one slack of the bound (the grid's
    # smallest det is a value of det); 10 slacks leave room for the 2000 random points
    # missing the minimum (measured: 1.3 slacks above the bound)
    assert det.min() <= cert.min_det + 10 * cert.slack
    # proven ||D1_hat^-1||_2 bound (adj / det) >= the sampled maximum (measured 2089 vs 1615)
    assert cert.inverse_norm >= craig.max_d1_hat_inverse_norm(reg, mask, lo, hi)
    assert cert.record()["method"] == "certified"


def test_singular_box_is_refused_with_the_sign_change(arm):
    """+/-3 % theta_r, +/-10 % K (tests/test_nlink_case3.py): the certificate finds a vertex with
    det D1_hat <= 0 near q2 = 0, while det > 0 at the nominal estimates there."""
    nominal, reg, mask = arm
    lo, hi = _widened(nominal, mask, 0.03, 0.1)
    cert, reason, singular = d1c.certify(reg, mask, lo, hi)
    assert cert is None and reason == "singular"
    det, q, theta = singular
    # the worst grid point: the stretched arm (measured: q2 = 0 exactly, a grid point);
    # 0.1 rad only says "near", it is not a rounding tolerance
    assert abs(np.mod(q[1] + np.pi, 2 * np.pi) - np.pi) < 0.1
    assert det <= 0.0 and _det(reg, mask, q[None], theta[None])[0] <= 0.0
    nominal_theta = craig.case3_theta(mask, nominal.rigid.theta(), np.asarray(K_NOM))
    assert _det(reg, mask, q[None], nominal_theta[None])[0] > 0.0
    with pytest.raises(ConfigError, match="singular"):
        craig.certify_invertible_over_box(reg, mask, lo, hi)
    with pytest.raises(ConfigError, match="singular"):
        build_nlink_diagram(nominal, nominal, box=_box(nominal, 0.03, 0.1),
                            gains=NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005))


@pytest.mark.parametrize("mutation", ["half_the_vertices", "no_lipschitz"])
def test_the_consistency_check_catches_a_broken_proof(arm, monkeypatch, mutation):
    """A proof skipping half the vertices (row 1's with its last coordinate at the lower bound),
    or with Lipschitz bound 0, "certifies" a bound that random (q, theta) violate; the intact
    proof on the same box and grid passes the same check."""
    nominal, reg, mask = arm
    lo, hi = _widened(nominal, mask, 0.02, 0.06)
    # 64 points over q2: the intact proof's first grid that certifies this box (from 16 it
    # doubles to 64), so intact and broken proofs bound the same grid
    intact = craig.certify_invertible_over_box(reg, mask, lo, hi, grid0=64)
    assert intact.grid == (64,)
    det, bound = _violations(intact, reg, mask, lo, hi)
    assert np.all(det >= bound)
    if mutation == "half_the_vertices":
        rows = d1c._row_vertices
        monkeypatch.setattr(d1c, "_row_vertices", lambda *a: [r[1::2] if i == 1 else r
                                                                for i, r in enumerate(rows(*a))])
    else:
        monkeypatch.setattr(d1c, "_det_lipschitz",
                            lambda coef, freq: np.zeros((coef.shape[1], freq.shape[1])))
    broken = craig.certify_invertible_over_box(reg, mask, lo, hi, grid0=64)
    assert broken.method == "certified" and broken.grid == (64,) and broken.min_det > intact.min_det
    det, bound = _violations(broken, reg, mask, lo, hi)
    # measured: 360 (half the vertices) and 34 (no Lipschitz) of the 2000 points violate it
    assert np.count_nonzero(det < bound) > 0


def test_intractable_falls_back_to_the_per_configuration_certificate(arm):
    """Too many angles for the grid (here max_joints=0; chain7 has 6): "per-configuration"
    with the reason; strict refuses with "not certified"; the singular +/-3 %, +/-10 % box
    fails the per-configuration certificate at sampled q."""
    nominal, reg, mask = arm
    lo, hi = _widened(nominal, mask, 0.02, 0.06)
    cert = craig.certify_invertible_over_box(reg, mask, lo, hi, max_joints=0)
    assert cert.method == "per-configuration" and "joint angles" in cert.reason
    assert cert.rho < 1.0 and cert.samples == 4096 and cert.record()["min_det"] is None
    with pytest.raises(ConfigError, match="not certified"):
        craig.certify_invertible_over_box(reg, mask, lo, hi, max_joints=0, strict=True)
    with pytest.raises(ConfigError, match="too wide for the per-configuration certificate"):
        craig.certify_invertible_over_box(reg, mask, *_widened(nominal, mask, 0.03, 0.1), max_joints=0)


def test_builder_records_the_certificate(arm):
    nominal, _, _ = arm
    system = build_nlink_diagram(nominal, nominal, box=_box(nominal, 0.02, 0.06),
                                 gains=NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005))
    assert system.d1_certificate.method == "certified"
