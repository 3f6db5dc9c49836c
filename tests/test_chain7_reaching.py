"""chain7 from an offset start with off-nominal true arms: the reaching phase outside the layer.

tests/test_true_arm_vertex.py runs chain7 only from starts inside the boundary layer, so its
reaching condition sigma_i sigma_i' <= -eps_i |sigma_i| where |sigma_i| > delta_i is never
exercised there. Here every link starts an offset off its reference (alternating sign per
joint, the CLI's ``--q1-offset``; springs pre-tensioned, motors at rest), which puts sigma
far outside the layer on some joints of every arm, and four true arms run in one n-link
ensemble (fixed-step RK3, :func:`~flexjoint_drake.nlink.ensemble.simulate_nlink_ensemble`):
the nominal arm, the worst box corner for the bound F (:func:`~.uncertainty.worst_corner` at
the run's reference, as ``--true-arm vertex``) and the study's random arms 0 and 1 (seed 0).
Each case checks (a) the reaching condition where |sigma| > delta, measured along the loop at
every log time (``reaching_violation``, :class:`~flexjoint_drake.ensemble.LoopRates`), and its
integral, the reaching time within (|sigma(0)| - delta)/eps; (b) every joint reached the
layer and stayed in it; (c) tracking: Cases 1, 2 bring the offset down to a tenth; Case 3
(Craig's law) tracks at its own level, which is the parameter error's response to the move,
not below the offset (test_chain7_case3_tracks_at_craigs_level says what was measured).
Case 3 at the fixed layer delta = 0.1 (the CLI's former default) diverges for the random arms
even from rest (test_chain7_case3_wide_layer_is_flagged_and_diverges, with the measurements);
the CLI's default is now derived per joint (flexjoint_drake/nlink/layer.py) and with it they
track (test_chain7_case3_default_layer_tracks_random_arms).

Settings (measured on chain7, Case 2, these four arms unless said):

- K = 500 N m/rad (as tests/test_nlink_chain7.py). The default 20 N m/rad is too soft for a
  short run: from a 50 mrad offset (lam 2) joint 6's sigma still sat at ~390 delta at 0.3 s.
- lam = 5 (default 2), Cases 1, 2: inside the layer e1 decays like exp(-lam t), so at lam = 2
  the offset had only fallen to ~0.3 of itself after 1 s; at 5 it falls below a tenth.
- Offset 1 mrad (Cases 1, 2): the switching gain k_s grows with the motor speeds that the
  reaching phase builds up, so the step the layer's pole ~(J0/J) k_s/delta needs shrinks
  fast with the offset. At 1 mrad the largest k_s/delta inside the layer was 8.2e3 /s (h
  |pole| = 1.6, in RK3's stability interval |h pole| < 2.51) and sigma(0) reached 55 delta;
  at 50 mrad (lam 2) k_s/delta reached ~1e6 /s, and RK3 chattered sigma out of the layer
  after reaching by up to 100 delta at h = 2e-4 s, 24 delta at 5e-5 s, while the condition
  held at the log times (violation <= 4e-6): an artefact of the step.
- STEP = 2e-4 s: against 1e-4 s, reaching times within 2 ms and max |e1| in the last 0.2 s
  within 4 % (Case 3: the same max |e1| to 2 digits); 5e-4 s ran 0.3 s but diverged within
  1 s (lam 2), 1e-3 s at once.
- T_FINAL = 1 s (Cases 1, 2 reach at 0.31-0.35 s, then 0.65 s in the layer) and log period
  1 ms (the condition is checked at ~240-350 log times per joint outside the layer; Case 3
  reaches in 12 ms: 13 log times on its farthest joint).

Test time: ~50 s (the three four-arm ensembles ~12 s each, the two 0.45 s Case 3 runs
~5 s each).
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import numpy as np
import pytest

from flexjoint_drake.ensemble import REACHING_RESOLUTION
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.ensemble import build_nlink_ensemble, simulate_nlink_ensemble
from flexjoint_drake.nlink.uncertainty import Uncertainty, choose_true_arm, derive_box, jerk_states
from flexjoint_drake.simulate_arm import _trajectories, nlink_config, nominal_arm
from flexjoint_drake.simulate_options import DEFAULTS, N_LINK

CHAIN7 = Path(__file__).resolve().parents[1] / "flexjoint_drake" / "rigid" / "data" / "chain7.urdf"
#: Cases 1, 2: every physical quantity uncertain (Case 1 keeps K at its nominal value: K
#: known). Case 3 (Craig's law) with the box tests/test_true_arm_vertex.py gives it: D1^ =
#: K^-1 D must stay invertible over it; on chain7 (D depends on 6 angles) that is proven per
#: configuration (at sampled q by the builder, at every q of the run by the estimator; checked
#: below), not for every q at once as on the planar arm.
U12 = Uncertainty.parse("mass=0.05,com=0.02,inertia=0.05,J=0.05,K=0.05")
U3 = Uncertainty.parse("mass=0.02,inertia=0.02,J=0.05,K=0.05")
T_FINAL = 1.0
STEP = 2e-4
LOG = 1e-3
#: simulate's n-link options common to every run here (the rest: the CLI's defaults)
COMMON = dict(stiffness=[500.0], t_final=T_FINAL, log_period=LOG)
#: per case: the box and the options over COMMON; q1_offset is the start offset [rad]
SETTINGS = {
    1: (U12, dict(lam=5.0, q1_offset=1e-3)),
    2: (U12, dict(lam=5.0, q1_offset=1e-3)),
    # Case 3: Kp, Kv, gamma_inv as the README's chain7 run (the default gamma_inv 0.005 is
    # stiff on chain7: with it a 1 mrad start diverged at h = 2e-4 s within 20 ms); its own
    # layer delta = 0.01 on every joint (joint 7: 3 % above the derived default's 0.0097,
    # half its limit 0.0194, see test_chain7_case3_default_layer_tracks_random_arms); offset
    # 10 mrad: from 1 mrad sigma(0) stayed inside the layer (0.22 delta at delta = 0.1)
    3: (U3, dict(q1_offset=1e-2, boundary_layer=0.01, gamma_inv=1e-6, kp=100.0, kv=20.0)),
}
ARMS = ("nominal", "vertex", "random 0", "random 1")
CASES = [1, 2, 3]


def _initial_sigma(system, config, arms):
    """sigma(0) (N, n): the initial state simulate_nlink_ensemble sets (the ``rest`` start)."""
    context = system.diagram.CreateDefaultContext()
    system.plant.set_parameters(system.plant.GetMyMutableContextFromRoot(context),
                                *arms.law_arguments())
    system.set_initial_state(context, q1=np.array(config.q1), on_surface=False, pretension=True)
    ctrl = system.controller
    sliding = ctrl.GetOutputPort("sliding").Eval(ctrl.GetMyContextFromRoot(context))
    return sliding[:arms.batch_size * system.n].reshape(arms.batch_size, system.n).copy()


def _setup(case, uncertainty, options, choices):
    """(NLinkConfig, ArmParameters, vertex record or None) of simulate's options for ``case``
    and the true arms ``choices`` ("nominal", "vertex", "random I": sample I of seed 0)."""
    args = argparse.Namespace(**{**DEFAULTS[N_LINK], "model": str(CHAIN7), "case": case,
                                 **COMMON, **options})
    nominal = nominal_arm(args, quiet=True)
    box, _ = derive_box(nominal, uncertainty, case)
    parts, record = [], None
    for choice in choices:
        if choice == "nominal":
            parts.append(ArmParameters.of(nominal.rigid.regressor_model, nominal))
        elif choice == "vertex":      # worst for F at random states and the run's reference
            states = jerk_states(nominal, _trajectories(args, nominal.n), T_FINAL)
            arm, record = choose_true_arm(nominal, uncertainty, case, "vertex", states=states)
            parts.append(arm)
        else:
            index = int(choice.split()[1])
            parts.append(choose_true_arm(nominal, uncertainty, case, "random", seed=0,
                                         index=index)[0])
    arms = ArmParameters(*(np.concatenate([getattr(a, k) for a in parts])
                           for k in ("theta_r", "J", "K")))
    config = nlink_config(args, arms=(nominal, nominal, box))
    assert config.start == "rest"                 # the start _initial_sigma sets
    return config, arms, record


@functools.lru_cache(maxsize=None)
def _run(case):
    """(EnsembleResult, NLinkConfig, sigma(0) (4, 7), the vertex's record, the diagram) of
    the four arms from the offset start."""
    uncertainty, options = SETTINGS[case]
    config, arms, record = _setup(case, uncertainty, options, ARMS)
    system = build_nlink_ensemble(config, arms)
    sigma0 = _initial_sigma(system, config, arms)
    res = simulate_nlink_ensemble(config, arms, fixed_step=STEP, system=system)
    return res, config, sigma0, record, system


def _offset(case):
    return SETTINGS[case][1]["q1_offset"]


def _layer(config):
    n = config.n
    return (np.broadcast_to(config.gains.delta, (n,)), np.broadcast_to(config.gains.eps, (n,)))


@pytest.mark.parametrize("case", CASES)
def test_chain7_offset_start_is_outside_the_layer_for_every_arm(case):
    res, config, sigma0, record, system = _run(case)
    delta, _ = _layer(config)
    assert res.e1.shape[0] == 4 and res.extra["n"] == 7 and res.extra["fixed_step"] == STEP
    # the four arms are four: the vertex and the random arms are off-nominal, and differ
    theta = res.plants.theta_r
    assert all(not np.array_equal(theta[i], theta[j]) for i in range(4) for j in range(i))
    wc = record["worst_corner"]
    assert wc["uncertified_states"] == 0 and wc["ratio"] <= 1.0   # a corner F covers
    if case == 3:   # D1^'s invertibility over the box: per configuration (6 angles), checked in the run
        assert system.d1_certificate.method == "per-configuration"
        assert system.estimator.d1_check is not None and system.estimator.d1_check.calls > 0
    # the offset start: e1(0) = q1(0) - q1d(0) = +/-offset exactly (q1d(0) = 0)
    assert np.array_equal(res.e1[:, 0], np.broadcast_to(config.q1, (4, 7)))
    # at least one joint of every arm starts outside the layer (measured: joints 2, 4, 6 at
    # 55, 49 and 29 delta in Cases 1, 2; joints 1-4 at 1.6, 22, 1.3 and 9 delta in Case 3;
    # the others inside)
    out = np.abs(sigma0) > delta
    assert np.all(out.any(axis=1)), np.abs(sigma0).max(1)
    # ... and one far outside, so that the reaching phase is not over within a log period or
    # two (10 delta: a floor under the measured 22-55 delta; measured 240-350 log times per
    # such joint outside the layer in Cases 1, 2, 13 in Case 3, whose sigma falls faster)
    assert np.all((np.abs(sigma0) / delta).max(axis=1) >= 10.0)
    # reaching_time_from_log agrees: a joint starting outside has a positive reaching time
    assert np.array_equal(res.metrics["reaching_time_per_joint"] > 0.0, out)


@pytest.mark.parametrize("case", CASES)
def test_chain7_reaching_condition_holds_outside_the_layer(case):
    """sigma_i sigma_i' <= -eps_i |sigma_i| where |sigma_i| > delta_i, every arm and joint."""
    res, config, sigma0, _, _ = _run(case)
    delta, eps = _layer(config)
    assert not res.diverged.any(), res.divergence_reason
    # (a) measured along the loop at every log time outside the layer. REACHING_RESOLUTION
    # (1e-3 rad^2/s^3) is ~100x the error of sigma sigma' as LoopRates measures it. Measured
    # violation 0 in every case, arm and joint; it is tight: at t = 0 the vertex arm (J at
    # its high end, K at an end) holds sigma sigma' + eps |sigma| = -5e-9 rad^2/s^3 on joints
    # 2 and 4 (Case 2), the bound's equality to rounding, and 1 % margin at t = 47 ms (joint 6)
    viol = res.metrics["reaching_violation_per_joint"]
    assert np.all(viol <= REACHING_RESOLUTION), (np.unravel_index(np.argmax(viol), viol.shape),
                                                 viol.max())
    # its integral: d|sigma|/dt <= -eps outside the layer, so |sigma| reaches delta by
    # (|sigma(0)| - delta)/eps. One LOG of slack: the reaching time is interpolated between
    # the log times around the crossing. Measured: 0.56-0.89 of the bound (k_s exceeds what
    # the arm needs, so sigma falls faster than eps); Case 3's joints 1 and 3, from 1.2-1.6
    # delta (bound 0.2-0.6 ms, inside the first log period), 1.0-1.3 of it: the slack's case
    bound = np.maximum(np.abs(sigma0) - delta, 0.0) / eps
    reach = res.metrics["reaching_time_per_joint"]
    assert np.all(reach <= bound + LOG), (reach / np.maximum(bound, LOG)).max()


@pytest.mark.parametrize("case", CASES)
def test_chain7_every_arm_reaches_the_layer_and_stays_in_it(case):
    res, config, _, _, _ = _run(case)
    m = res.metrics
    # (b) every joint of every arm reached the layer (measured: the last joint of each arm
    # at 0.31-0.35 s in Cases 1, 2, at 12 ms in Case 3), before the last 0.2 s
    assert np.all(np.isfinite(m["reaching_time_per_joint"]))
    assert np.all(m["reaching_time"] <= T_FINAL - 0.2), m["reaching_time"]
    # ... and no joint's |sigma| exceeded delta at a log time after its reaching time. No
    # tolerance: the first log time counted is the first one inside the layer (|sigma| <=
    # delta by definition; measured up to 0.996 delta), and by the next, 1 ms later, sigma
    # has moved in by ~eps x 1 ms (0.1 delta in Cases 1, 2); measured max after it: 0.86
    # delta (Cases 1, 2), 0.22 delta (Case 3)
    assert np.all(m["left_layer_after_reaching"] == 0.0), m["left_layer_after_reaching"]


@pytest.mark.parametrize("case", [1, 2])
def test_chain7_tracks_after_reaching(case):
    res, config, _, _, _ = _run(case)
    offset = _offset(case)
    e1 = np.abs(res.e1)
    last = res.t >= T_FINAL - 0.2 - 1e-12
    # (c) the offset decays: max |e1| over the last 0.2 s at most a tenth of the offset
    # (measured 5.4e-5 .. 6.7e-5 rad in Cases 1 and 2, every arm: exp(-lam (t - t_reach))
    # of the offset plus the layer's error; an arm that does not track keeps an error of
    # the offset's size)
    worst = e1[:, last].max(axis=(1, 2))
    assert np.all(worst <= 0.1 * offset), worst
    # and the reaching phase does not throw the arm off: measured whole-run max 1.26 offset
    # (the links lag while the motors catch up); 2 offsets is 0.74 offset above that
    assert np.all(e1.max(axis=(1, 2)) <= 2 * offset), e1.max(axis=(1, 2))


def test_chain7_case3_tracks_at_craigs_level():
    """Case 3 tracks as Craig's law does on chain7, not to a tenth of the offset.

    Its error is the parameter error's response to the move (adaptation slow; the CLI's
    chain7 Case 3 run tracks to 1.9e-2, tests/test_nlink_chain7.py): from rest (no offset)
    the vertex arm's max |e1| grows with the move's speed to 1.5e-2 rad at t = 1 s (joint 4;
    3.3e-2 at 1.2 s). From the 10 mrad offset the last 0.2 s measured 3.6e-3, 1.5e-2,
    5.5e-3 and 2.8e-3 rad (nominal, vertex, random 0, 1): 0.3-1.5 offsets, so (c) of Cases
    1, 2 does not hold here and is not asserted."""
    res, config, _, _, _ = _run(3)
    e1 = np.abs(res.e1)
    # 2.5e-2 = 10 % of the 0.25 rad moved by t = 1 s, the chain7 Case 3 bound of
    # tests/test_nlink_chain7.py; measured whole-run max 1.54e-2 (the vertex arm, at 1 s)
    assert np.all(e1.max(axis=(1, 2)) <= 2.5e-2), e1.max(axis=(1, 2))
    # the nominal arm (its estimates start exact) brings the offset down to a third; measured
    # 0.36 offset over the last 0.2 s (joint 6; presumably the estimates moved during the
    # reaching phase: w = D1^^-T B^T P x is large on the light distal links), 0.5 leaves
    # 0.14 offset
    last = res.t >= T_FINAL - 0.2 - 1e-12
    assert e1[0, last].max() <= 0.5 * _offset(3), e1[0, last].max()


def _case3_from_rest(delta=None, t_final=0.45):
    """The random arms 0, 1 from rest under Case 3 at the CLI's defaults (delta None: its
    default "auto", derived by nlink/layer.py) or at ``delta``, run ``t_final``."""
    uncertainty, options = SETTINGS[3]
    options = {k: v for k, v in options.items() if k not in ("boundary_layer", "q1_offset")}
    if delta is not None:
        options["boundary_layer"] = delta
    config, arms, _ = _setup(3, uncertainty, options, ("random 0", "random 1"))
    assert config.q1 == (0.0,) * 7                                   # the rest start
    config = config.replace(simulation=config.simulation.replace(t_final=t_final))
    return simulate_nlink_ensemble(config, arms, fixed_step=STEP), config


def test_chain7_case3_default_layer_tracks_random_arms():
    """The CLI's Case 3 default layer is derived per joint (nlink/layer.py: half the widest
    delta for which the layer's own loop is stable over the box, at most 0.1), and with it
    the random arms track from rest. Formerly a strict xfail at the fixed 0.1 (see
    test_chain7_case3_wide_layer_is_flagged_and_diverges)."""
    res, config = _case3_from_rest()
    assert config.gains.delta == "auto"                              # the CLI's default
    layer = res.extra["boundary_layer"]
    assert layer["method"] == "derived" and layer["wide"] == []
    # measured: 0.1 on joints 1-4 and 6, 0.066 on joint 5, 0.0097 on joint 7 (half the
    # limits 0.132, 0.0194); joint 7 the thinnest, and not the CLI's 0.1
    delta = res.extra["delta"]
    assert np.argmin(delta) == 6 and delta[6] < 0.02 and np.all(delta <= 0.1), delta
    # tracking at Craig's level (the bound of test_chain7_case3_tracks_at_craigs_level);
    # measured max |e1| 1.0e-3 rad over the 0.45 s (both arms)
    assert not res.diverged.any(), (res.divergence_time, res.divergence_reason)
    assert np.nanmax(np.abs(res.e1)) <= 2.5e-2


def test_chain7_case3_wide_layer_is_flagged_and_diverges():
    """delta = 0.1 given (the CLI's former Case 3 default): the builder warns, naming joint
    7 (limit 0.0194), and the arms do diverge. Measured: e1 of joint 7 grows ~5x per 50 ms while
    |sigma| <= 0.2 delta (0.06 and 0.3 rad at 0.3 s), the guard stops them at 0.39 and
    0.33 s; not the step (h = 1e-4 s diverges too) nor the adaptation (gamma_inv 1e-9 too).
    The mechanism (nlink/layer.py): inside the layer a motor lighter than J0 (these arms'
    J_7 = 0.968, 0.964 J0) feeds the link acceleration back through -J0 q1'', with gain
    (1 - J0/J) (D^-1 K)_77 ~ -1.3e4 1/s^2 against the layer's phi k_s/delta = 2.6e3; the
    loop's modes at rest +21 +/- 10i and +34 1/s (closed_loop_eigenvalues at t = 0). Joint
    7 alone decides: 0.1 except joint 7 at 0.01 tracks, 0.01 except joint 7 at 0.1 diverges
    (tests/test_case3_layer.py's module notes)."""
    with pytest.warns(RuntimeWarning, match=r"joint 7: delta 0\.1 > limit 0\.019"):
        res, _ = _case3_from_rest(0.1)
    assert res.extra["boundary_layer"]["wide"] == [6]
    # both diverge before 0.45 s (measured 0.39, 0.33 s)
    assert res.diverged.all(), res.divergence_time
