"""The n-link studies' default fixed step, derived from the arm's own closed loop
(flexjoint_drake.nlink.step; ArmStudySpec.step): RK3's stability region, the eigenvalues
against a Jacobian taken column by column, the step against runs on either side of the
limit, the 2-link defaults kept, and what summary.json records."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from flexjoint_drake.cli import main
from flexjoint_drake.config import ConfigError, SimulationOptions
from flexjoint_drake.nlink import NLinkConfig, NLinkGains, craig, step
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import build_nlink_ensemble, simulate_nlink_ensemble
from flexjoint_drake.nlink.uncertainty import Uncertainty, derive_box, fast_corner
from flexjoint_drake.study import run_study
from flexjoint_drake.study.arms import CASE_FIXED_STEPS, ArmStudySpec, _configured

from conftest import planar_two_link_arms

CHAIN7 = str(Path(__file__).resolve().parents[1] / "flexjoint_drake" / "rigid" / "data"
             / "chain7.urdf")


def _R(z):
    return np.abs(1.0 + z + z * z / 2.0 + z ** 3 / 6.0)


def test_rk3_reach_is_where_the_stability_polynomial_reaches_one():
    """On the negative real axis the reach is the real root of R(-s) = -1, i.e.
    s^3 - 3 s^2 + 6 s - 12 = 0 (2.5127); on the imaginary axis sqrt(3) (|R(iy)|^2 =
    1 - y^4/12 + y^6/36); a mode with Re > 0 counts as on the imaginary axis, 0 limits
    nothing; and along any ray |R| <= 1 up to the reach and > 1 just past it."""
    roots = np.roots([1.0, -3.0, 6.0, -12.0])
    s_real = float(roots[np.abs(roots.imag) < 1e-12].real[0])
    s = step.rk3_reach([-1.0, 1j, -1j, 3.0 + 1j, 0.0, -2e-3 + 5.0j])
    # 50 bisections of a 1e-3 bracket leave ~1e-18; the rounding allowance of the test
    # |R| > 1 + 1e-12 moves the root by 1e-12 / (d|R|/ds) (2.3e-12 at i sqrt(3)): 1e-11
    assert s[0] == pytest.approx(s_real, abs=1e-11) and s_real == pytest.approx(2.5127, abs=1e-4)
    assert s[1] == pytest.approx(math.sqrt(3.0), abs=1e-11) and s[2] == s[1] and s[3] == s[1]
    assert s[4] == math.inf
    rng = np.random.default_rng(0)
    lam = -rng.uniform(0, 1, 200) + 1j * rng.normal(0, 1, 200)
    u = lam / np.abs(lam)
    reach = step.rk3_reach(lam)
    assert np.all(reach >= math.sqrt(3.0) - 1e-12) and np.all(reach <= 2.54)
    assert np.all(_R(0.999 * reach * u) <= 1.0) and np.all(_R(1.001 * reach * u) > 1.0)
    # the limit over modes: the one whose reach / |lambda| is least (here the imaginary one)
    h, i = step.rk3_step_limit([-1000.0, 800j, 0.0])
    assert i == 1 and h == pytest.approx(math.sqrt(3.0) / 800.0, rel=1e-12)
    assert step.rk3_step_limit([0.0, 0.0]) == (math.inf, -1)


def test_two_link_studies_keep_their_per_case_steps():
    """The planar 2-link arm's loop allows more than CASE_FIXED_STEPS in every case (so its
    studies, samples.csv included, are unchanged): the derived step is the cap itself."""
    spec = ArmStudySpec(samples=1, cases=(1, 2, 3))
    for c in (1, 2, 3):
        d = spec.step_derivation(c)
        assert spec.step(c) == CASE_FIXED_STEPS[c] and d.step == CASE_FIXED_STEPS[c]
        assert d.capped and d.cap == CASE_FIXED_STEPS[c]
        # measured limits 4.5e-3, 4.2e-3, 1.7e-2 s: the caps are not close to binding
        assert d.safety * d.limit > 3.0 * CASE_FIXED_STEPS[c], d


def _two_link_case3(t_final=0.4, log_period=0.01):
    """The nominal planar 2-link arm under Case 3's default gains but gamma_inv = 1 (the gains
    these limits were measured with, NLinkGains' default before "auto";
    tests/test_nlink_ensemble.py's box): a loop whose fastest mode is an oscillation
    (-0.02 + 2401i 1/s at t = 0.4 s)."""
    nominal, _, _ = planar_two_link_arms()
    box = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, np.asarray(nominal.K, float),
                                theta_rel=0.02, J_rel=0.05, k_rel=0.05)
    return NLinkConfig(true_arm=nominal, nominal_arm=nominal, box=box,
                       gains=NLinkGains(case=3, gamma_inv=1.0),
                       simulation=SimulationOptions(t_final=t_final, log_period=log_period))


def test_the_limit_predicts_where_fixed_step_rk3_diverges():
    """The derived limit is where the runs change: at 0.86 of it the 2-link Case 3 loop runs
    0.4 s bounded (max |u| that of half the step to 0.1 %), at 1.15 of it the same run
    diverges before 0.4 s (measured at 0.29 s). A limit 15 % too high or too low fails one
    side. The step is 0.85 of the limit, rounded down to divide the 10 ms log period."""
    config = _two_link_case3()
    d = step.derive_fixed_step(config)
    assert d.arm == "nominal" and not d.capped and d.cap is None
    # measured 7.2134e-4 s; finite differences and bisection move it by ~1e-9, so 0.1 %
    # flags a change of the loop or of the derivation, not noise
    assert d.limit == pytest.approx(7.213e-4, rel=1e-3)
    k = round(0.01 / d.step)
    assert k * d.step == pytest.approx(0.01, rel=1e-12) and d.step <= 0.85 * d.limit < 0.01 / (k - 1)
    arm = ArmParameters.of(config.nominal_arm.rigid.regressor_model, [config.nominal_arm])
    system = build_nlink_ensemble(config, arm)
    run = lambda h: simulate_nlink_ensemble(config, arm, fixed_step=h, system=system)  # noqa: E731
    fine, inside, past = run(0.43 * d.limit), run(0.86 * d.limit), run(1.15 * d.limit)
    assert not fine.diverged[0] and not inside.diverged[0]
    # measured 22.651 against 22.681 N m: the oscillation RK3 damps less near its limit
    assert inside.metrics["max_abs_u"][0] == pytest.approx(fine.metrics["max_abs_u"][0], rel=2e-3)
    assert past.diverged[0] and past.divergence_time[0] < 0.4


def _direct_eigenvalues(config, arm, x, t):
    """(forward, central): eigenvalues of the Jacobian of a one-sample loop of ``arm`` at
    state ``x``, time ``t``, by the diagram's EvalTimeDerivatives, one forward (as the
    derivation's) or central difference per column: no batching, no reduction, the
    independent check of closed_loop_eigenvalues."""
    system = build_nlink_ensemble(config, arm)
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                *arm.law_arguments())
    context.SetTime(t)

    def f(y):
        context.SetContinuousState(y)
        return system.diagram.EvalTimeDerivatives(context).CopyToVector()

    forward, central = np.empty((2, len(x), len(x)))
    f0 = f(x)
    for k in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[k]))
        e = np.zeros(len(x))
        e[k] = h
        up = f(x + e)
        forward[:, k] = (up - f0) / h
        central[:, k] = (up - f(x - e)) / (2 * h)
    return np.linalg.eigvals(forward), np.linalg.eigvals(central)


def _reference_state(config, t):
    """The nominal arm's state on the reference at ``t`` (on the surface, initial estimates)."""
    arm = ArmParameters.of(config.nominal_arm.rigid.regressor_model, [config.nominal_arm])
    system = build_nlink_ensemble(config, arm)
    context = system.diagram.CreateDefaultContext()
    context.SetTime(t)
    qd = system.trajectory.get_output_port(0).Eval(system.trajectory.GetMyContextFromRoot(context))
    n = system.n
    system.set_initial_state(context, q1=qd[:n], q1dot=qd[n:2 * n], on_surface=True)
    return context.get_continuous_state_vector().CopyToVector()


def test_chain7_step_agrees_with_a_direct_jacobian_and_holds():
    """chain7 at K = 500 N m/rad, Case 2, a 0.3 s study: the derived limit is the one of the
    Jacobian taken column by column at the state the derivation names (the fast corner
    arm at the nominal reference state); that arm runs bounded at the derived step and at
    0.95 of the limit, diverges at 1.15 of it (its fast mode is past RK3's reach from
    t = 0 on) and within a few steps at 3x the step (|R| ~ 9 per step)."""
    spec = ArmStudySpec(samples=1, model=CHAIN7, cases=(2,),
                        options={"stiffness": [500.0], "t_final": 0.3})
    d = spec.step_derivation(2)
    assert d.arm == "fast corner" and d.time == pytest.approx(0.3) and not d.capped
    config, _ = _configured(spec, 2)
    corner = fast_corner(config.nominal_arm, spec.uncertainty, 2)
    forward, central = _direct_eigenvalues(config, corner, _reference_state(config, d.time),
                                           d.time)
    # the same forward differences column by column: equal but for rounding (measured
    # 6e-14 relative; the batched copies evaluate bitwise as alone, the reduction to 8 n x 8 n
    # only reorders sums), where a wrong layout, column or coupling moves the limit by
    # >= 1e-5 (dropping the estimates' J_pe J_ep: 2.5e-5 on chain7)
    assert step.rk3_step_limit(forward)[0] == pytest.approx(d.limit, rel=1e-9)
    assert np.abs(forward).max() == pytest.approx(d.rho, rel=1e-9)
    # against central differences (their truncation error is second order: converged to
    # 1e-7 from 1e-5 to 1e-7 moves): the forward differences' own error, measured 3.3e-5
    # here, far inside the 15 % the step keeps from the limit
    assert step.rk3_step_limit(central)[0] == pytest.approx(d.limit, rel=1e-4)
    run = lambda h: simulate_nlink_ensemble(config, corner, fixed_step=h)   # noqa: E731
    held, near, past, blown = (run(h) for h in (d.step, 0.95 * d.limit, 1.15 * d.limit,
                                                3.0 * d.step))
    assert not held.diverged[0] and not near.diverged[0]
    # measured 49.74174019 N m at both (and at half the step): the fast mode is not excited
    # while inside RK3's reach; at 1.05 and 1.1 of the limit it grows to 5e3 and 5e4 N m
    assert held.metrics["max_abs_u"][0] < 60.0
    assert near.metrics["max_abs_u"][0] == pytest.approx(held.metrics["max_abs_u"][0], rel=1e-6)
    assert past.diverged[0] and blown.diverged[0]
    assert blown.divergence_time[0] < 0.02        # measured 0.0094 s: 5 steps


def test_summary_records_how_the_step_was_chosen(tmp_path, capsys):
    """summary.json: the step used per case and its source, "derived" (with the pole, the
    limit, the cap) or "given"; the start-up line says which; study.json's spec (what
    --resume compares) has the same keys as before."""
    spec = ArmStudySpec(samples=1, options={"t_final": 0.05})
    summary = run_study(spec, tmp_path / "a", progress=False, plot=False)
    study = summary["study"]
    assert study["fixed_steps"] == {"case2": 1e-3} and study["fixed_step"] is None
    assert study["fixed_step_source"] == "derived"
    rec = study["fixed_step_derivation"]["case2"]
    assert rec["step"] == 1e-3 and rec["capped"] and rec["cap"] == 1e-3 and rec["safety"] == 0.85
    assert rec["rho"] > 0 and len(rec["eigenvalue"]) == 2 and rec["arm"] in ("nominal", "fast corner")
    assert set(json.loads((tmp_path / "a" / "study.json").read_text())["spec"]) == set(spec.to_dict())
    assert "fixed_step_source" not in spec.to_dict()
    given = run_study(ArmStudySpec(samples=1, options={"t_final": 0.05}, fixed_step=5e-4),
                      tmp_path / "b", progress=False, plot=False)["study"]
    assert given["fixed_steps"] == {"case2": 5e-4} and given["fixed_step_source"] == "given"
    assert given["fixed_step_derivation"] is None
    capsys.readouterr()
    assert main(["montecarlo", "--model", "two-link", "--case", "2", "--samples", "1",
                 "--t-final", "0.05", "--backend", "serial", "--no-plot", "--no-progress",
                 "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "case 2: fixed step 0.001 s (derived from the closed loop's poles" in out
    assert "capped at 0.001 s" in out


def test_the_derivation_travels_with_the_spec(monkeypatch):
    """Derived once per spec object: a pickled spec (what the workers get) carries it, so a
    worker does not derive again; a spec rebuilt from its dict derives the same step."""
    spec = ArmStudySpec(samples=1, cases=(2, 3))
    steps = {c: spec.step(c) for c in spec.cases}
    sent = pickle.loads(pickle.dumps(spec))

    def refuse(*a, **k):
        raise AssertionError("derived again")

    monkeypatch.setattr(step, "derive_fixed_step", refuse)
    assert {c: sent.step(c) for c in sent.cases} == steps
    with pytest.raises(AssertionError, match="derived again"):
        ArmStudySpec.from_dict(spec.to_dict()).step(2)
    monkeypatch.undo()
    again = ArmStudySpec.from_dict(spec.to_dict())
    assert again == spec and {c: again.step(c) for c in again.cases} == steps


def test_the_step_divides_the_log_period_and_respects_the_cap():
    """A 3 ms log period: the step is 3e-3 / k, the largest such at most 0.85 of the limit;
    a cap below it is returned as given (it need not divide the log period)."""
    config = _two_link_case3(t_final=0.2, log_period=3e-3)
    d = step.derive_fixed_step(config)
    k = round(3e-3 / d.step)
    assert k * d.step == pytest.approx(3e-3, rel=1e-12)
    assert d.step <= 0.85 * d.limit < 3e-3 / (k - 1)
    capped = step.derive_fixed_step(config, cap=1.1e-4)
    assert capped.step == 1.1e-4 and capped.capped and capped.divided == d.divided


def test_fast_corner_is_the_light_stiff_end_of_the_uncertainty():
    """Every motor inertia at its low end, the stiffness at its high end (Case 1: known, so
    nominal), link masses and moments low: inside the derived box, on its boundary."""
    nominal, _, _ = planar_two_link_arms()
    u = Uncertainty.parse("mass=0.05,inertia=0.04,J=0.05,K=0.1")
    J0, K0 = np.asarray(nominal.J, float), np.broadcast_to(np.asarray(nominal.K, float), (2,))
    for case, K in ((1, K0), (2, 1.1 * K0), (3, 1.1 * K0)):
        corner = fast_corner(nominal, u, case)
        assert np.allclose(corner.J[0], 0.95 * J0, rtol=1e-15, atol=0)
        assert np.allclose(corner.K[0], K, rtol=1e-15, atol=0)
        box, _ = derive_box(nominal, u, case)
        rigid = box.rigid if case == 3 else box
        tol = 1e-12 * np.maximum(1.0, np.abs(rigid.theta0))      # rounding of the same products
        assert np.all(corner.theta_r[0] >= rigid.theta_lower - tol)
        assert np.all(corner.theta_r[0] <= rigid.theta_upper + tol)
    # with one width for masses and moments every lumped entry scales by it, and so does
    # theta_r (linear in them): the corner is the nominal shrunk by exactly 1 - w
    same = Uncertainty.parse("mass=0.04,inertia=0.04")
    assert np.allclose(fast_corner(nominal, same, 2).theta_r[0], 0.96 * nominal.rigid.theta(),
                       rtol=1e-13, atol=0)      # rounding of the lumped products


def test_bad_input_names_the_parameter():
    config = _two_link_case3(t_final=0.1)
    for kwargs, name in (({"safety": 0.0}, "safety"), ({"safety": 1.5}, "safety"),
                         ({"cap": -1e-3}, "cap"), ({"cap": math.inf}, "cap"),
                         ({"states": 1}, "states"), ({"states": True}, "states")):
        with pytest.raises(ConfigError, match=f"^{name} must"):
            step.derive_fixed_step(config, **kwargs)
    with pytest.raises(ConfigError, match="^config must be an NLinkConfig"):
        step.derive_fixed_step("two-link")
    with pytest.raises(ConfigError, match="case 3 is not one of the study's cases"):
        ArmStudySpec(samples=1, cases=(2,)).step_derivation(3)


def test_box_checks_are_remembered_per_box(monkeypatch):
    """The derivation builds one more diagram per case: the box checks every build runs
    (the certified bound's, Case 3's D1_hat certificate) are done once per box and process.
    A check that is replaced (a test's patch) is called, not answered from before; a box
    that fails raises at every build."""
    from flexjoint_drake.nlink import NLinkBox, certified
    from flexjoint_drake.nlink.diagram import build_nlink_diagram
    nominal, true, box = planar_two_link_arms()
    calls = {"check_box": 0, "certify": 0}

    def counting(name, real):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            return real(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(certified, "check_box", counting("check_box", certified.check_box))
    monkeypatch.setattr(craig, "certify_invertible_over_box",
                        counting("certify", craig.certify_invertible_over_box))
    for _ in range(2):
        build_nlink_diagram(true, nominal, box=box)
    assert calls["check_box"] == 1
    case3 = _two_link_case3()
    for _ in range(2):
        build_nlink_diagram(nominal, nominal, box=case3.box, gains=case3.gains)
    assert calls["certify"] == 1
    wide = NLinkBox.around(nominal.rigid.theta(), nominal.J, 20.0, theta_rel=0.12)  # rho 1.07
    before = calls["check_box"]
    for _ in range(2):
        with pytest.raises(ConfigError, match="narrow theta_rel"):
            build_nlink_diagram(true, nominal, box=wide)
    assert calls["check_box"] == before + 2


def test_cli_names_the_derived_step_when_every_sample_diverged(tmp_path, monkeypatch, capsys):
    """Every sample of an n-link study diverged: the advice names the case's own step (from
    ``fixed_steps``) and says it was derived, so that a smaller --fixed-step is the next try."""
    from flexjoint_drake.ensemble import METRIC_NAMES
    from flexjoint_drake.study import cli as study_cli

    def all_diverged(spec, out, **kw):
        q = {m: {"q50": None, "q95": None} for m in METRIC_NAMES}
        return {"study": {"fixed_step": None, "fixed_steps": {"case2": 1.25e-4},
                          "fixed_step_source": "derived"},
                "counts": {"case2": {"ok": 0, "diverged": 3, "error": 0}},
                "quantiles": {"case2": q}, "reaching_condition": {},
                "timing": {"samples_this_run": 3, "sampling_s": 0.1, "samples_per_s": 30.0,
                           "startup_s": 0.1, "workers": 1, "batch_size": 3}, "files": []}

    monkeypatch.setattr(study_cli, "run_study", all_diverged)
    assert main(["montecarlo", "--model", "two-link", "--samples", "3", "--t-final", "0.05",
                 "--out", str(tmp_path / "s"), "--no-plot", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "every sample diverged: the fixed step 0.000125 s (derived from the loop's poles" in out
    assert "try a smaller --fixed-step" in out
