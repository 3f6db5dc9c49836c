"""The certified bound F (f_bound="certified", nlink/certified.py) is a bound, and the check can fail.

- Dense sampling: on +/-3 %, +/-5 %, +/-10 % boxes of the planar 2-link arm and chain7,
  at 300 states each (q = 0, the worst configuration of both arms, and random ones),
  >= 10^4 plants per state (every vertex when there are few, the first-order worst
  vertex of each joint refined by a sign iteration, random vertices, interior points;
  nlink.verification.sampled_jerk_deviation): the sampled sup of |j - j0| and of
  |f - f0| = |Psi (j - j0)| never exceeds the certified bound, or the box is refused.
- The same check catches a bound that is not one: the first-order value with margin 1.0
  at +/-5 % (and the old default margin 1.5 at +/-10 %).
- Refusal: a box the certificate cannot hold is refused when the law is built, naming
  the spectral radius; a state where it fails during a run raises CertificateError.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from conftest import casadi_backend, numpy_backend
from flexjoint_drake.config import ConfigError
from flexjoint_drake.nlink import NLinkBox, NLinkGains, build_nlink_diagram, certified, model
from flexjoint_drake.nlink.verification import sampled_jerk_deviation
from flexjoint_drake.rigid import (FlexibleArm, MultibodyArm, PlanarTwoLinkParameters,
                                   planar_two_link_urdf)

K0 = 20.0
STATES = 300
POINTS = 10_000
#: Relative tolerance of "sup <= bound": the bound is sharp at some states (the sampled sup
#: equals it to ~1e-15 on the 2-link arm, where one vertex aligns every sign), and the two
#: sides are computed by different solves (LU of D at each plant vs one LU of D0 and of
#: I - E_bar), each with relative error ~cond(D) 1e-16 <~ 1e-13. 1e-10 is far above that
#: and far below the excess of a wrong bound (>= 5 %, see the mutation test).
RTOL = 1e-10


def _rigid(which):
    if which == "two-link":
        return MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters()))
    return MultibodyArm.chain7()


_SAMPLES = {}


def _sampled(which, rel):
    """Per state: (certified, first-order at margin 1, sup |j - j0|, |Psi|, sup |f - f0|, plants),
    and the box's half-widths; None if the box is refused (its ConfigError then)."""
    key = (which, rel)
    if key in _SAMPLES:
        return _SAMPLES[key]
    rigid = _rigid(which)
    reg, theta0 = rigid.regressor_model, rigid.theta()
    n = reg.n
    box = NLinkBox.around(theta0, np.ones(n), K0, theta_rel=rel, J_rel=0.05, k_rel=rel)
    dtheta = np.maximum(box.theta_upper - box.theta0, box.theta0 - box.theta_lower)
    dk = max(box.k_upper - box.k0, box.k0 - box.k_lower) / box.k0
    try:
        certified.check_box(reg, theta0, dtheta)
    except ConfigError as err:
        _SAMPLES[key] = err
        return err
    rng = np.random.default_rng(7)
    rows = []
    for s in range(STATES):
        q = np.zeros(n) if s == 0 else rng.uniform(-np.pi, np.pi, n)
        q1dot, q1ddot, zdot = rng.standard_normal((3, n))
        meas = np.stack([q, q1dot, q1ddot, q + 0.1 * rng.standard_normal(n), q1dot + zdot])
        qd = rng.standard_normal((5, n))
        theta_hat = theta0 / K0 * (1.0 + 0.05 * rng.standard_normal(len(theta0)))
        Kzdot = K0 * zdot
        *_, Psi, _, _, T, Yb = model.fast_reference_signals(
            reg, meas, qd, np.full(n, 2.0), np.full(n, 10.0), np.ones(len(theta0)), theta_hat,
            0.1 * rng.standard_normal(len(theta0)), theta0, Kzdot, numpy_backend())
        cert = certified.jerk_deviation_certified(T, Yb, Kzdot, theta0, dtheta, dk)
        linear = model.jerk_deviation_linear(T, Yb, Kzdot, theta0, dtheta, dk, margin=1.0)
        sup, fsup, m = sampled_jerk_deviation(T, Yb, Kzdot, theta0, dtheta, dk, POINTS, seed=s,
                                              Psi=Psi)
        rows.append((cert, linear, sup, np.abs(Psi), fsup, m))
    out = [np.array([r[i] for r in rows]) for i in range(6)]
    _SAMPLES[key] = out
    return out


CASES = [(w, rel) for w in ("two-link", "chain7") for rel in (0.03, 0.05, 0.10)]


@pytest.mark.parametrize("which, rel", CASES)
def test_certified_bound_covers_the_densely_sampled_deviation(which, rel):
    """sup |j - j0| <= (I - E_bar)^-1 L and sup |f - f0| <= F = |Psi| (I - E_bar)^-1 L at every
    state, or the box is refused (chain7 +/-10 %: its sampled max rho(E_bar) is ~1.05)."""
    got = _sampled(which, rel)
    if isinstance(got, ConfigError):
        assert (which, rel) == ("chain7", 0.10)          # the only box here that is too wide
        assert "spectral radius of D0^-1 dD over the box is" in str(got)
        return
    cert, _, sup, absPsi, fsup, m = got
    assert np.all(m >= POINTS)
    # the build-time check passed; at a state where the certificate still failed the law
    # would raise (CertificateError); none of these states does
    assert np.all(np.isfinite(cert))
    assert np.all(sup <= cert * (1 + RTOL)), np.max(sup / cert)
    F = np.einsum("sij,sj->si", absPsi, cert)
    assert np.all(fsup <= F * (1 + RTOL)), np.max(fsup / F)


@pytest.mark.parametrize("which", ["two-link", "chain7"])
def test_the_check_detects_a_bound_that_is_not_one(which):
    """The mutation: the first-order value with margin 1.0 (model.jerk_deviation_linear), at
    +/-5 %, the same samples: the check must fail (measured sup / first-order up to ~1.5).
    And the old default margin 1.5 at +/-10 % on the 2-link arm (chain7's box is refused)."""
    _, linear, sup, absPsi, fsup, _ = _sampled(which, 0.05)
    assert np.any(sup > linear * (1 + RTOL)), "the check does not see a too small bound"
    F_mutated = np.einsum("sij,sj->si", absPsi, linear)
    assert np.any(fsup > F_mutated * (1 + RTOL))
    # 1.05: the excess is a real violation, not rounding (it is ~1.5 measured)
    assert np.max(sup / linear) > 1.05
    if which == "two-link":
        _, linear10, sup10, *_ = _sampled(which, 0.10)
        assert np.max(sup10 / (1.5 * linear10)) > 1.0


@pytest.mark.parametrize("which", ["two-link", "chain7"])
def test_certified_bound_is_close_at_small_boxes(which):
    """Conservatism at +/-3 %: the median of bound / sampled sup per joint stays below 1.3
    (measured ~1.02 on the 2-link arm, ~1.1 on chain7; the bound is exact in the parameters
    but for the Neumann series, whose relative excess is ~rho(E_bar) <~ 0.3 here). A bound
    built on norms, or on the split first-order L, would be looser."""
    cert, _, sup, *_ = _sampled(which, 0.03)
    assert np.median(cert / sup) < 1.3


def _two_link_arms():
    nom = PlanarTwoLinkParameters()
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom)), J=[1.0, 1.0], K=K0)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom.replace(m1=1.02))),
                       J=[1.03, 1.03], K=21.0)
    return nominal, true


def test_a_box_too_wide_is_refused_naming_the_spectral_radius():
    """2-link +/-12 %: rho(E_bar) at q2 = 0 is 12 % x 8.94 = 1.07 >= 1: refused at build time
    (ConfigError); +/-10 % (rho 0.89) builds. chain7 +/-10 %: 1.05, refused."""
    nominal, true = _two_link_arms()
    theta0 = nominal.rigid.theta()
    with pytest.raises(ConfigError, match=r"spectral radius of D0\^-1 dD over the box is 1\.07 >= 1"):
        build_nlink_diagram(true, nominal, box=NLinkBox.around(theta0, nominal.J, K0, theta_rel=0.12))
    ref = build_nlink_diagram(true, nominal, box=NLinkBox.around(theta0, nominal.J, K0,
                                                                theta_rel=0.10)).reference
    assert ref.f_bound == "certified" and 0.89 < ref.rho < 0.9     # 10 % x 8.937
    rigid = MultibodyArm.chain7()
    with pytest.raises(ConfigError, match="narrow theta_rel"):
        certified.check_box(rigid.regressor_model, rigid.theta(), 0.10 * np.abs(rigid.theta()))
    # the uncertified route builds the refused box, with a warning
    with pytest.warns(UserWarning, match="not proven"):
        build_nlink_diagram(true, nominal, box=NLinkBox.around(theta0, nominal.J, K0, theta_rel=0.12),
                            gains=NLinkGains(f_bound="linear"))


@pytest.mark.parametrize("route", ["numpy", "casadi"])
def test_a_state_where_the_certificate_fails_raises(monkeypatch, route):
    """A box the build-time check let through (here: the check switched off) and a state where
    rho(E_bar) >= 1 (2-link +/-12 % at q2 = 0): evaluating F raises CertificateError naming
    rho there, on the numpy route and through the recorded law (whose F is +inf there)."""
    backend = numpy_backend() if route == "numpy" else casadi_backend()
    monkeypatch.setattr(certified, "check_box", lambda *args, **kw: 0.5)
    nominal, true = _two_link_arms()
    box = NLinkBox.around(nominal.rigid.theta(), nominal.J, K0, theta_rel=0.12)
    system = build_nlink_diagram(true, nominal, box=box, backend=backend)
    ref = system.reference
    ok = system.create_context(q1=np.array([0.3, 1.2]))           # q2 = 1.2: rho ~ 0.5
    assert np.all(np.isfinite(ref.get_output_port(0).Eval(ref.GetMyContextFromRoot(ok))))
    bad = system.create_context(q1=np.zeros(2))
    with pytest.raises(certified.CertificateError, match=r"spectral radius .* is 1\.07"):
        ref.get_output_port(0).Eval(ref.GetMyContextFromRoot(bad))


def test_certified_bound_handles_the_stiffness_interval_exactly():
    """dk enters L only (as dk |x1|), E_bar not at all: with dtheta = 0 the bound is exactly
    dk |D0^-1 K0 z'|, attained at kappa = 1 +/- dk (j - j0 = (kappa - 1) x1); rounding only."""
    rigid = _rigid("two-link")
    reg, theta0 = rigid.regressor_model, rigid.theta()
    rng = np.random.default_rng(3)
    q, qdot, qddot, zdot = rng.uniform(-1, 1, (4, 2))
    T, _, _ = model.mass_and_bias_regressors(reg, q, qdot)
    Yb = model.jerk_bias_regressor(reg, q, qdot, qddot)
    cert = certified.jerk_deviation_certified(T, Yb, K0 * zdot, theta0, np.zeros(6), 0.2)
    x1 = np.linalg.solve(T @ theta0, K0 * zdot)
    assert np.allclose(cert, 0.2 * np.abs(x1), rtol=1e-14, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")      # no division by zero or the like
        sup, _, _ = sampled_jerk_deviation(T, Yb, K0 * zdot, theta0, np.zeros(6), 0.2, 100)
    assert np.allclose(sup, cert, rtol=1e-12, atol=0)


@pytest.mark.parametrize("which, rel, k_rel", [("two-link", 0.02, 0.06), ("two-link", 0.05, 0.10),
                                               ("chain7", 0.02, 0.06)])
def test_case3_certified_bound_covers_the_densely_sampled_deviation(which, rel, k_rel):
    """Case 3 (K diagonal, each K_i in K0 (1 +/- k_rel) on its own): the same check with
    dKzdot = |z'| dK, K = 500 I as the CLI's chain7 Case 3 (the CLI's box is +/-2 %, +/-6 %).
    Only |j - j0| (F = |Psi| times it is monotone in it, as the Case 2 test checks)."""
    rigid = _rigid(which)
    reg, theta0 = rigid.regressor_model, rigid.theta()
    n, K = reg.n, 500.0
    dtheta, dK = rel * np.abs(theta0), np.full(n, k_rel * K)
    certified.check_box(reg, theta0, dtheta)
    rng = np.random.default_rng(8)
    worst = 0.0
    for s in range(STATES):
        q = np.zeros(n) if s == 0 else rng.uniform(-np.pi, np.pi, n)
        q1dot, q1ddot, zdot = rng.standard_normal((3, n))
        T, _, _ = model.mass_and_bias_regressors(reg, q, q1dot, numpy_backend())
        Yb = model.jerk_bias_regressor(reg, q, q1dot, q1ddot)
        cert = certified.jerk_deviation_certified(T, Yb, K * zdot, theta0, dtheta,
                                                  dKzdot=np.abs(zdot) * dK)
        sup, _, m = sampled_jerk_deviation(T, Yb, K * zdot, theta0, dtheta, dK / K, POINTS, seed=s)
        assert m >= POINTS and np.all(np.isfinite(cert))
        worst = max(worst, float(np.max(sup / cert)))
    assert worst <= 1 + RTOL, worst


def test_cli_records_the_bound_and_runs_uncertified_on_request(tmp_path, capsys):
    """`simulate --model two-link`: the summary records bound "certified" (its +/-3 % box
    certifies); --uncertified runs the first-order bound with a warning and records
    "first-order"; --uncertified with --f-bound certified, or on the one-link model, exits 2."""
    import json

    from flexjoint_drake.cli import main
    out = ["--model", "two-link", "--t-final", "0.02", "--out", str(tmp_path), "--no-plot"]
    assert main(["simulate", *out, "--name", "c"]) == 0
    with pytest.warns(UserWarning, match="first-order, not proven"):
        assert main(["simulate", *out, "--name", "u", "--uncertified"]) == 0
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert (runs["c"]["bound"], runs["c"]["f_bound"]) == ("certified", "certified")
    assert (runs["u"]["bound"], runs["u"]["f_bound"]) == ("first-order", "linear")
    capsys.readouterr()
    assert main(["simulate", *out, "--uncertified", "--f-bound", "certified"]) == 2
    assert "--uncertified contradicts --f-bound certified" in capsys.readouterr().err
    assert main(["simulate", "--uncertified", "--out", str(tmp_path)]) == 2
    assert "--uncertified does not apply to --model one-link" in capsys.readouterr().err
