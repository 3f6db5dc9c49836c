"""``--true-arm vertex`` (nlink.uncertainty.worst_corner) and closed loops with off-nominal true arms.

worst_corner: on the planar 2-link arm, Cases 1-3, the corner is a body, lies in the
derived box, uses at most all of the certified jerk bound (ratio <= 1) and at least as
much as 200 random corners and 200 sampled interior arms, scored by an independent
re-implementation of the score; the local search (forced) finds the enumerated optimum.

Closed loops (the n-link robustness issue): the 2-link arm, Cases 1, 2, 3, the true arm
at the worst corner and at one random point (3 s of the CLI's move: each joint 0 ->
+/-0.5 rad over 2 s, then at rest; started at rest, so an off-nominal arm starts outside
the layer): tracking in the last second, the reaching condition outside the layer and
sigma inside it after reaching. chain7, Case 2, at the worst corner for 1 s (its search
is the local one, checked against its random corners).
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import pytest

from flexjoint_drake._math import sample_seed
from flexjoint_drake.cli import main
from flexjoint_drake.config import TrajectoryConfig
from flexjoint_drake.nlink import certified, model
from flexjoint_drake.nlink import uncertainty as unc
from flexjoint_drake.nlink.uncertainty import (Uncertainty, body_parameters, choose_true_arm,
                                               derive_box, factor_names, jerk_states, sample_arms,
                                               worst_corner)

from conftest import planar_two_link_arms

CHAIN7 = Path(__file__).resolve().parents[1] / "flexjoint_drake" / "rigid" / "data" / "chain7.urdf"
# Cases 1, 2: every physical quantity uncertain. Case 3 (Craig's law) refuses that box
# (D1_hat = K^-1 D gets singular inside it): +/-2 % masses and moments, as the study tests.
U12 = Uncertainty.parse("mass=0.05,com=0.02,inertia=0.05,J=0.05,K=0.05")
U3 = Uncertainty.parse("mass=0.02,inertia=0.02,J=0.05,K=0.05")
UNCERTAINTY = {1: U12, 2: U12, 3: U3}


@pytest.fixture(scope="module")
def nominal():
    return planar_two_link_arms()[0]


@pytest.fixture(scope="module")
def states(nominal):
    """32 random states and 32 on a rest-to-rest move (the scoring states of the tests)."""
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, a))
            for a in (0.5, -0.5)]
    return jerk_states(nominal, traj, 2.0, samples=32)


def _widths(nominal, uncertainty, case):
    """Relative half-width of every factor (:func:`factor_names` order; Case 1: K none)."""
    n = nominal.n
    nb = len(body_parameters(nominal.rigid.lumped_parameters()))
    w = [uncertainty.per(k, nb, "links") for k in ("mass", "com", "com", "com", "inertia",
                                                    "inertia", "inertia")]
    return np.concatenate([np.stack(w, 1).ravel(), uncertainty.per("J", n, "joints"),
                           uncertainty.per("K", n, "joints") * (case != 1)])


def _rows_of(nominal, uncertainty, case, u):
    """Factor rows (m, q) of sign rows u (m, q) in {-1, +1} (Case 2: K's first sign for all)."""
    n = nominal.n
    u = np.array(u, float)
    if case == 2:
        u[:, -n:] = u[:, -n:-n + 1]
    return unc.nominal_factors(nominal) * (1.0 + _widths(nominal, uncertainty, case) * u)


def _valid(rows, nb):
    lam = np.sort(rows[:, :7 * nb].reshape(len(rows), nb, 7)[..., 4:7], -1)
    return np.all((lam[..., 0] > 0) & (lam[..., 0] + lam[..., 1] >= lam[..., 2]), 1)


def _independent_ratio(nominal, uncertainty, case, states, thetas, Ks):
    """r = max over states, joints of |j - j0| / B of arms (thetas (m, p), Ks (m, n)), from
    the model's nominal_jerk and the certified bound per state (not worst_corner's code)."""
    reg = nominal.rigid.regressor_model
    box, _ = derive_box(nominal, uncertainty, case)
    rigid = box.rigid if case == 3 else box
    th0 = rigid.theta0
    dth = np.maximum(rigid.theta_upper - th0, th0 - rigid.theta_lower)
    K0 = np.broadcast_to(np.asarray(nominal.K, float), (nominal.n,))
    r = np.zeros(len(thetas))
    Bs = []
    for q, qd, qdd, zd in zip(*states):
        T = model.mass_and_bias_regressors(reg, q, qd)[0]
        Yb = model.jerk_bias_regressor(reg, q, qd, qdd)
        if case == 3:
            dK = np.maximum(box.K_upper - K0, K0 - box.K_lower)
            B = certified.jerk_deviation_certified(T, Yb, K0 * zd, th0, dth, dKzdot=np.abs(zd) * dK)
        else:
            dk = max(rigid.k_upper - rigid.k0, rigid.k0 - rigid.k_lower) / rigid.k0
            B = certified.jerk_deviation_certified(T, Yb, K0 * zd, th0, dth, dk)
        j0 = model.nominal_jerk(T, Yb, th0, 1.0, K0 * zd)
        j = model.nominal_jerk(T, Yb, thetas, np.ones(len(thetas)), Ks * zd)
        Bs.append(B)
        keep = np.isfinite(B) & (B > 0.0)
        if keep.any():
            r = np.maximum(r, (np.abs(j - j0)[:, keep] / B[keep]).max(1))
    assert np.all(np.isfinite(Bs))             # every scoring state is certified
    return r


def _thetas(nominal, rows):
    reg = nominal.rigid.regressor_model
    bodies = body_parameters(nominal.rigid.lumped_parameters())
    return np.array([reg.theta(np.concatenate([unc._lumped(x[7 * i], x[7 * i + 1:7 * i + 4],
                                                           x[7 * i + 4:7 * i + 7], b["R"])
                                               for i, b in enumerate(bodies)])) for x in rows])


@pytest.mark.parametrize("case", [1, 2, 3])
def test_worst_corner_is_a_valid_corner_in_the_box_and_beats_random_arms(nominal, states, case):
    U = UNCERTAINTY[case]
    arm, row, record = worst_corner(nominal, U, case, states)
    n, nb, names = nominal.n, len(body_parameters(nominal.rigid.lumped_parameters())), factor_names(nominal)
    assert row.shape == (len(names),) and _valid(row[None], nb)[0]
    # every factor at an end of its range (or at its nominal value where it has no width,
    # e.g. a COM coordinate of 0, and K in Case 1)
    x0 = unc.nominal_factors(nominal)
    assert np.all(row[x0 == 0.0] == 0.0)
    rel = np.where(x0 != 0.0, np.abs(row / np.where(x0 != 0.0, x0, 1.0) - 1.0), 0.0)
    np.testing.assert_allclose(rel, np.where(x0 != 0.0, _widths(nominal, U, case), 0.0),
                               rtol=0, atol=1e-14)      # 1e-14: x0 (1 + w u) / x0 rounded
    # the arm is the row's: theta_r of its lumped parameters (scalar route), J, K
    np.testing.assert_allclose(arm.theta_r[0], _thetas(nominal, row[None])[0], rtol=0, atol=1e-14)
    assert np.array_equal(arm.J[0], row[7 * nb:7 * nb + n]) and np.array_equal(arm.K[0], row[-n:])
    # inside the derived box (1e-12 relative: the interval bound and the corner are the
    # same products rounded apart)
    box, _ = derive_box(nominal, U, case)
    rigid = box.rigid if case == 3 else box
    tol = 1e-12 * np.maximum(1.0, np.abs(rigid.theta0))
    assert np.all((arm.theta_r[0] >= rigid.theta_lower - tol) & (arm.theta_r[0] <= rigid.theta_upper + tol))
    assert np.all((arm.J[0] >= rigid.J_lower) & (arm.J[0] <= rigid.J_upper))
    K_lo, K_hi = (box.K_lower, box.K_upper) if case == 3 else (rigid.k_lower, rigid.k_upper)
    assert np.all((arm.K[0] >= K_lo) & (arm.K[0] <= K_hi))
    # all corners scored (2-link: 6-8 active factors)
    assert record["search"] == "all corners"
    assert record["corners_evaluated"] == 2 ** len(record["active_factors"])
    assert record["uncertified_states"] == 0 and record["states"] == 64
    # the score, re-computed independently: the same to rounding (1e-12 of a ratio ~1:
    # the two routes sum the same products in different orders)
    r_corner = _independent_ratio(nominal, U, case, states, arm.theta_r, arm.K)[0]
    assert abs(r_corner - record["ratio"]) <= 1e-12
    # certified: no arm in the box uses more than the whole bound (1e-12: rounding as above)
    assert record["ratio"] <= 1.0 + 1e-12
    # at least as bad as 200 random valid corners and 200 sampled (interior) arms; the
    # 1e-12 is rounding again (a random corner may be the worst one itself)
    rng = np.random.default_rng(11)
    rows = _rows_of(nominal, U, case, rng.choice([-1.0, 1.0], (400, len(names))))
    rows = rows[_valid(rows, nb)][:200]
    assert len(rows) == 200
    r_random = _independent_ratio(nominal, U, case, states, _thetas(nominal, rows), rows[:, -n:])
    assert np.all(r_random <= record["ratio"] + 1e-12), r_random.max()
    sampled, _, _ = sample_arms(nominal, U, case, range(200))
    r_sampled = _independent_ratio(nominal, U, case, states, sampled.theta_r, sampled.K)
    assert np.all(r_sampled <= record["ratio"] + 1e-12), r_sampled.max()
    # the corner matters: it uses clearly more of the bound than a typical interior arm
    # (measured at these states: ratio 0.92-0.99 against a sampled median 0.26-0.47 and
    # a sampled max 0.75-0.87)
    assert record["ratio"] > np.median(r_sampled) + 0.1


@pytest.mark.parametrize("case", [2, 3])
def test_local_search_finds_the_enumerated_worst_corner(nominal, states, case, monkeypatch):
    """Forced (no enumeration), the local search alone reaches the worst corner of all."""
    U = UNCERTAINTY[case]
    _, row, every = worst_corner(nominal, U, case, states)
    monkeypatch.setattr(unc, "MAX_ENUMERATED", 1)
    _, row_local, local = worst_corner(nominal, U, case, states)
    assert local["search"] == "local (first-order starts, single flips)"     # random did not beat it
    assert local["random_corners"] == unc.VERIFY_CORNERS
    assert local["ratio"] >= local["best_random_ratio"]
    assert local["ratio"] == every["ratio"]      # the same corner's score: the same arithmetic
    # without starts the search falls back on the best random corner, climbed
    monkeypatch.setattr(unc, "SEARCH_STARTS", 0)
    _, _, fallback = worst_corner(nominal, U, case, states)
    assert "a random corner beat it" in fallback["search"]
    assert fallback["ratio"] >= fallback["best_random_ratio"]


def test_worst_corner_with_nothing_that_changes_the_jerk(nominal):
    """Only J uncertain: F sees no difference (r = 0 at every corner); J at its high end."""
    arm, row, record = worst_corner(nominal, Uncertainty.parse("J=0.05"), 2)
    assert record["active_factors"] == [] and record["ratio"] == 0.0
    assert np.array_equal(arm.J[0], [1.05, 1.05]) and np.array_equal(arm.K[0], [20.0, 20.0])
    assert np.allclose(arm.theta_r[0], nominal.rigid.theta(), rtol=1e-14, atol=1e-15)  # rounding


def test_choose_true_arm_and_a_wrong_choice(nominal):
    arm, record = choose_true_arm(nominal, U12, 2, "random", seed=4)
    assert record["choice"] == "random" and record["seed"] == 4
    drawn, factors, _ = sample_arms(nominal, U12, 2, [sample_seed(4, 0)])    # the study's sample 0
    assert np.array_equal(arm.theta_r, drawn.theta_r) and list(record["factors"].values()) == factors[0].tolist()
    arm, record = choose_true_arm(nominal, U12, 2)
    assert arm is nominal and record["seed"] is None
    assert list(record["factors"].values()) == unc.nominal_factors(nominal).tolist()
    with pytest.raises(unc.ConfigError, match=r"one of \['nominal', 'random', 'vertex'\]"):
        choose_true_arm(nominal, U12, 2, "vertx")


def test_simulate_true_arm_vertex_cli(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--model", "two-link", "--uncertainty", "mass=0.05,J=0.05,K=0.05",
                 "--true-arm", "vertex", "--t-final", "1", "--out", str(out), "--no-plot"]) == 0
    run = json.loads((out / "summary.json").read_text())["runs"]["nlink_two-link_case2"]
    assert not run["diverged"] and run["finite"]
    rec = run["true_arm"]
    assert rec["choice"] == "vertex" and rec["seed"] is None
    wc = rec["worst_corner"]
    assert wc["search"] == "all corners" and 0.0 < wc["ratio"] <= 1.0
    # 64 random states + 64 on the run's reference (1 s of its move)
    assert wc["states"] == 128 and wc["corners_evaluated"] == 2 ** len(wc["active_factors"])
    # the Python twin at the same states gives the same arm and values
    nominal = planar_two_link_arms()[0]
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, a)) for a in (0.5, -0.5)]
    arm, twin = choose_true_arm(nominal, Uncertainty.parse("mass=0.05,J=0.05,K=0.05"), 2, "vertex",
                                states=jerk_states(nominal, traj, 1.0))
    assert rec["factors"] == twin["factors"] and rec["worst_corner"] == twin["worst_corner"]
    assert run["true_parameters"]["theta_r"] == arm.theta_r[0].tolist()
    assert run["true_parameters"]["K"] == arm.K[0].tolist() == [rec["factors"]["K_0"]] * 2
    # masses at an end of +/-5 %, J at its high end, K at an end of +/-5 %
    assert {round(rec["factors"][k], 12) for k in ("m_link1", "m_link2")} <= {0.95, 1.05}
    assert rec["factors"]["J_0"] == rec["factors"]["J_1"] == 1.05
    assert rec["factors"]["K_0"] in (19.0, 21.0)
    capsys.readouterr()
    for bad, message in (("vertx", "--true-arm takes nominal, random, vertex, random:I or a "
                                   ".urdf/.sdf file, got 'vertx'"),
                         ("random:-1", "random:I takes a sample index I >= 0"),
                         (str(tmp_path / "none.urdf"), "no such file")):
        assert main(["simulate", "--model", "two-link", "--uncertainty", "mass=0.05",
                     "--true-arm", bad, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err


# --- closed loops with off-nominal true arms -----------------------------------------------

#: the 2-link runs' horizon: the 2 s move, then 1 s at rest (the tracking window)
T_FINAL = 3.0
#: log period: ~10-30 samples in the reaching phases (12-30 ms measured) for the chords
LOG = 1e-3


@functools.lru_cache(maxsize=None)
def _run(model_name, case, choice, t_final, stiffness=20.0):
    """(Result, NLinkConfig, true-arm record) of simulate's run with ``--true-arm choice``."""
    from flexjoint_drake.closed_loop import simulate
    from flexjoint_drake.simulate_arm import _resolved_arms, nlink_config
    from flexjoint_drake.simulate_options import DEFAULTS, N_LINK
    args = argparse.Namespace(**{**DEFAULTS[N_LINK], "model": model_name, "case": case,
                                 "uncertainty": UNCERTAINTY[case].to_text(), "true_arm": choice,
                                 "t_final": t_final, "log_period": LOG, "stiffness": [stiffness]})
    arms, record = _resolved_arms(args)
    config = nlink_config(args, arms=arms)
    return simulate(config), config, record


def _delta(res, config):
    """The run's delta per joint: Case 3's default is derived when the diagram is built
    (nlink/layer.py, recorded in the run's record), Cases 1, 2 keep the gains' value."""
    layer = res.record.get("boundary_layer")
    return (np.asarray(layer["delta"]) if layer is not None
            else np.broadcast_to(config.gains.delta, (config.n,)))


def _chords(res, delta):
    """sign(sigma) (sigma(t+h) - sigma(t)) / h (T-1, n) and where both ends lie outside the
    layer on one side. A chord is sigma'(xi) at some xi in the step (mean value theorem), so
    where the step stays outside the layer the reaching condition bounds it by -eps."""
    sig = res["sigma"]
    out = np.abs(sig) > delta
    both = out[:-1] & out[1:] & (np.sign(sig[:-1]) == np.sign(sig[1:]))
    return np.sign(sig[:-1]) * np.diff(sig, axis=0) / np.diff(res.t)[:, None], both


RUNS = [(1, "vertex"), (1, "random"), (2, "vertex"), (2, "random"), (3, "vertex"), (3, "random")]

#: max |e1| in the last second (arm at rest at +/-0.5 rad). Nominal true arm (measured):
#: 1.2e-11 (Cases 1, 2), 6.8e-11 (Case 3): the model is exact, only the integrator errs.
#: Off-nominal (measured): Cases 1, 2: 2.4e-5 / 1.2e-5 (Case 1 vertex / random),
#: 4.2e-5 / 1.9e-5 (Case 2): the off-nominal error is the boundary layer's (|sigma| <=
#: delta, not 0) and the estimate's. 1e-3 = 0.2 % of the move, 25x the worst measured and
#: far below a loop that does not track (an error of the order of the move). Case 3
#: (Craig's law, Kp = lambda^2 = 4, adaptation slow): the error is the parameter error's
#: response, 2.5e-2 / 7.9e-3 measured; 5e-2 = 10 % of the move (as the chain7 Case 3 test).
E1_LAST = {1: 1e-3, 2: 1e-3, 3: 5e-2}


@pytest.mark.parametrize("case, choice", RUNS)
def test_offnominal_two_link_tracks(case, choice):
    res, config, record = _run("two-link", case, choice, T_FINAL)
    assert not res.diverged
    assert record["choice"] == choice
    assert record["factors"] != dict(zip(record["factors"], unc.nominal_factors(config.nominal_arm)))
    last = res.t >= T_FINAL - 1.0 - 1e-12
    e1 = np.abs(res["e1"])
    assert e1[last].max() <= E1_LAST[case], e1[last].max(0)
    # the move is tracked all along, too (measured whole-run max 6.5e-4 in Cases 1, 2,
    # 4.3e-2 in Case 3: the move's error, up to 2x the one at rest)
    assert e1.max() <= 2 * E1_LAST[case]


@pytest.mark.parametrize("case, choice", RUNS)
def test_offnominal_two_link_reaching_condition_outside_the_layer(case, choice):
    """sigma_i sigma_i' <= -eps_i |sigma_i| where |sigma_i| > delta_i, by chords of the log."""
    res, config, _ = _run("two-link", case, choice, T_FINAL)
    n = config.n
    delta = _delta(res, config)
    eps = np.broadcast_to(config.gains.eps, (n,))
    chord, outside = _chords(res, delta)
    # started at rest, the off-nominal arm starts outside the layer (sigma(0) = -zd'(0)):
    # there are chords to check (measured 2-29 on joint 1)
    assert outside[:, 0].sum() >= 1
    # 0.1 /s: the logged chords are the integrator's (accuracy 1e-4); against accuracy
    # 1e-7 they moved by <= 1.2e-2 /s (measured). The closest measured chords are -11.6
    # and -12.3 /s (Case 3 random, vertex) against -eps = -10: 1.6 /s from failing.
    for i in range(n):
        assert np.all(chord[outside[:, i], i] <= -eps[i] + 0.1), (i, chord[outside[:, i], i].max())


@pytest.mark.parametrize("case, choice", RUNS)
def test_offnominal_two_link_sigma_stays_in_the_layer_after_reaching(case, choice):
    res, config, _ = _run("two-link", case, choice, T_FINAL)
    delta = _delta(res, config)
    assert all(t is not None and t < 0.05 for t in res.reaching_times)   # measured <= 30 ms
    sig = np.abs(res["sigma"])
    for i, t_r in enumerate(res.reaching_times):
        after = res.t >= t_r
        # 1.01 delta: the integrator's error on sigma (accuracy 1e-4 against 1e-7: <= 4e-4
        # delta measured) at the layer's edge, 25x over; measured max 0.99 delta
        assert sig[after, i].max() <= 1.01 * delta[i], (i, sig[after, i].max() / delta[i])


def test_chain7_case2_at_the_worst_corner():
    """chain7 (K = 500 I), Case 2, the true arm at the worst corner (local search), 1 s."""
    res, config, record = _run(str(CHAIN7), 2, "vertex", 1.0, stiffness=500.0)
    wc = record["worst_corner"]
    # ~50 active factors: the local search, and no random corner beat it (measured ratio
    # 0.934 against the best of 256 random corners 0.931 at the random states)
    assert len(wc["active_factors"]) > 12 and wc["search"] == "local (first-order starts, single flips)"
    assert wc["best_random_ratio"] <= wc["ratio"] <= 1.0
    assert wc["uncertified_states"] == 0
    box = config.box
    tol = 1e-12 * np.maximum(1.0, np.abs(box.theta0))
    true = config.true_arm
    assert np.all((true.theta_r[0] >= box.theta_lower - tol) & (true.theta_r[0] <= box.theta_upper + tol))
    assert not res.diverged and res.n == 7
    # tracking: measured max |e1| 3.6e-5 over the 1 s (the CLI's nominal-box run 2.2e-5,
    # tests/test_nlink_chain7.py); 1e-3 = 0.4 % of the 0.25 rad moved by t = 1 s
    assert np.abs(res["e1"]).max() <= 1e-3
    # started in the layer (K = 500: the spring pre-tension error is small): the reaching
    # condition at the layer's edge keeps every joint inside all along; 1.01 delta as for
    # the 2-link runs (measured max 0.04 delta)
    delta = _delta(res, config)
    assert all(t == 0.0 for t in res.reaching_times)
    assert np.all(np.abs(res["sigma"]) <= 1.01 * delta)
