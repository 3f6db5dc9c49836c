"""Case 3's boundary-layer rule (flexjoint_drake/nlink/layer.py): the layer's own loop.

The measurements quoted here and in the module's docstring (chain7, K = 500, the README's
chain7 Case 3 gains, box mass=0.02,inertia=0.02,J=0.05,K=0.05, tests/test_chain7_reaching.py's
arms) are reproduced by ``PYTHONPATH=. python tests/measure_case3_layer.py runs|modes|rule``
(runs: 2e-4 s fixed-step ensembles from rest, 1 s; modes: the whole loop's Jacobian at the
rest start and on the moving reference, against layer_modes; rule: the limits).

Measured (``runs``, 1 s; random arms 0, 1 of seed 0 and "J-low": nominal links, every J
at 0.95 J0): delta_7 alone decides. 0.1 everywhere diverges (0.39, 0.33, 0.26 s), and so does
0.01 except joint 7 at 0.1 (0.40, 0.33, 0.25 s); 0.1 except joint 7 at 0.01 tracks (max |e1|
5.0e-3, 3.3e-3, 3.4e-3 rad). Joint 7 at 0.07 diverges all three (0.63, 0.37, 0.32 s), at 0.04
the J-low arm (0.62 s); at 0.03 and 0.02 all three run the second, joint 7's |e1| over the
last 0.1 s 4.0e-3 .. 6.2e-3 and 1.7e-3 .. 2.4e-3 rad; at the rule's 0.0097 1.0e-4 .. 7.3e-4.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from flexjoint_drake.config import ConfigError
from flexjoint_drake.nlink import NLinkGains, craig, layer
from flexjoint_drake.nlink.diagram import ArmParameters
from flexjoint_drake.nlink.model import mass_and_bias
from flexjoint_drake.nlink.step import closed_loop_eigenvalues

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_chain7_reaching as chain7_reaching  # noqa: E402  (its _setup and SETTINGS)


def _chain7(choices=("nominal",)):
    """(config, arms) of test_chain7_reaching's Case 3 run from rest at the default layer."""
    uncertainty, options = chain7_reaching.SETTINGS[3]
    options = {k: v for k, v in options.items() if k not in ("boundary_layer", "q1_offset")}
    config, arms, _ = chain7_reaching._setup(3, uncertainty, options, choices)
    return config, arms


def _choice(config, delta=None, warn=True):
    reg = config.nominal_arm.rigid.regressor_model
    mask = craig.active_columns(reg)
    lower, upper = craig.parameter_bounds(mask, config.box)
    A = layer.d1_inverse_diagonal_range(reg, mask, lower, upper)
    g = dataclasses.replace(config.gains, delta=0.1).resolved(config.n, int(mask.sum()))
    return layer.choose_case3_layer(g, config.box, A, delta=delta, warn=warn)


@pytest.mark.parametrize("delta", [1e-3, 0.1, 10.0])
def test_layer_modes_of_the_nominal_arm_are_the_triangular_ones(delta):
    # J = J0, K = K0: the modes are -phi, -b = -k_s/delta and those of s^2 + Kv s + Kp (a
    # double -10 at Kp 100, Kv 20); rtol 1e-6: the double root's eigenvalues are only
    # sqrt(machine eps) ~ 1e-8 relative apart from it (measured 2e-8)
    modes = layer.layer_modes(delta, 25.0, 100.0, 20.0, 10.5, 1.0, 1.0, 500.0, 500.0, 4e5)
    expected = np.sort([-25.0, -10.5 / delta, -10.0, -10.0])
    np.testing.assert_allclose(np.sort(modes.real), expected, rtol=1e-6)


def test_layer_limit_falls_like_one_over_the_inertia_error_times_A():
    # the destabilized pair: |eps_J| A ~ phi b = phi k_s / delta, so delta_max ~ 1/(|eps_J| A)
    # for large A. Four times A: 1/4 of the limit within 10 % (the e1 filter's and c_K's
    # share, measured 0.262 at A = 1e5 -> 4e5)
    lim = [layer.layer_stability_limit(25.0, 100.0, 20.0, 10.0, 1.0, 0.95, 1.05, 500.0, 475.0,
                                       525.0, A, A)[()] for A in (1e5, 4e5)]
    assert lim[1] / lim[0] == pytest.approx(0.25, rel=0.1), lim
    # and the nominal motor (J box of zero width) is stable at every delta up to the ceiling
    assert np.isinf(layer.layer_stability_limit(25.0, 100.0, 20.0, 10.0, 1.0, 1.0, 1.0, 500.0,
                                                500.0, 500.0, 4e5, 4e5)[()])
    with pytest.raises(ConfigError, match="J_lower <= J0"):
        layer.layer_stability_limit(25.0, 100.0, 20.0, 10.0, 1.0, 1.1, 1.2, 500.0, 500.0, 500.0,
                                    1.0, 1.0)


def test_rule_limit_agrees_with_the_full_loop_at_rest():
    """The model's limit for the J-low arm against the modes of the whole loop's Jacobian at
    the rest start (every leaf's time derivatives, .step.closed_loop_eigenvalues)."""
    config, arms = _chain7(("nominal",))
    nominal = config.nominal_arm
    D, _ = mass_and_bias(nominal.rigid.regressor_model, np.zeros(7), np.zeros(7),
                         arms.theta_r[0])
    A77 = float(np.linalg.inv(D)[6, 6] * nominal.K[6])
    # the J-low arm's own limit (its J, K, A at q = 0; k_s's floor from the box's J_upper)
    limit = layer.layer_stability_limit(25.0, 100.0, 20.0, 10.0, 1.0, 0.95, 1.05, 500.0, 500.0,
                                        500.0, A77, A77)[()]
    assert 0.02 < limit < 0.023, limit          # measured 0.0216 (A_77 = 3.95e5 1/s^2)
    J = arms.J.copy()
    J[0] = 0.95 * nominal.J
    jlow = ArmParameters(arms.theta_r, J, arms.K)
    rightmost = []
    for factor in (0.8, 1.2):   # 20 %: the model drops off-diagonal and speed terms; measured
        # the full loop's threshold between 0.020 and 0.025 (0.93-1.16 of the model's)
        delta = np.array([0.01] * 6 + [factor * limit])
        # the box's limit is 0.0194: the builder warns above it (1.2 x), naming joint 7
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            modes = closed_loop_eigenvalues(
                config.replace(gains=dataclasses.replace(config.gains, delta=delta)), jlow, [0.0])
        assert any("joint 7: delta" in str(w.message) for w in caught) == (factor > 1.0)
        rightmost.append(modes[0, 0].real.max())
    # measured +0 (the estimates' zero modes) and +4.5 1/s
    assert rightmost[0] <= 1e-9 and rightmost[1] > 1.0, rightmost


def test_chain7_rule_flags_the_default_and_thins_the_distal_joints():
    config, _ = _chain7()
    with pytest.warns(RuntimeWarning, match=r"joint 7: delta 0\.1 > limit 0\.019"):
        given = _choice(config, delta=0.1)
    # only joint 7 is flagged (limit 0.0194 measured, diag(D1^-1) up to 4.4e5 1/s^2); joint
    # 5's limit 0.132 (6.6e4 1/s^2) lies above 0.1, the others' at >= 0.23
    assert given.wide == (6,) and given.method == "given"
    assert np.all(given.delta == 0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        derived = _choice(config)
    assert derived.method == "derived" and derived.wide == ()
    np.testing.assert_array_equal(derived.delta, np.minimum(0.1, 0.5 * derived.limit))
    # joint 7 gets half its limit, ~0.0097 (0.1 would be 5x its limit); the factor 2 band:
    # the sampled A range moves the limit by a few %
    assert 0.007 < derived.delta[6] < 0.014, derived.delta
    assert np.all(derived.delta[[0, 1, 2, 3, 5]] == 0.1)


def test_two_link_case3_keeps_the_default_layer():
    """The planar arm of tests/test_nlink_case3.py: its limits are ~2000x 0.1, so the rule
    leaves delta = 0.1 and warns about nothing."""
    from flexjoint_drake.rigid import (FlexibleArm, MultibodyArm, PlanarTwoLinkParameters,
                                       planar_two_link_urdf)
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters())),
                          J=[1.0, 1.0], K=[20.0, 15.0])
    box = craig.Case3Box.around(nominal.rigid.theta(), nominal.J, [20.0, 15.0], theta_rel=0.02,
                                J_rel=0.05, k_rel=0.06)
    reg = nominal.rigid.regressor_model
    mask = craig.active_columns(reg)
    A = layer.d1_inverse_diagonal_range(reg, mask, *craig.parameter_bounds(mask, box))
    g = NLinkGains(case=3, lam=2.0, delta=0.1, gamma_inv=0.005).resolved(2, int(mask.sum()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        choice = layer.choose_case3_layer(g, box, A)
    # measured limits 219, 292 (diag(D1^-1) up to 107, 695 1/s^2); 10: far above 0.1
    assert np.all(choice.limit > 10.0) and np.all(choice.delta == 0.1), choice.limit
    # the gains' "auto" resolves to the builder's marker in Case 3, to 0.1 in Cases 1, 2
    assert NLinkGains(case=3).resolved(2, 3)["delta"] == "auto"
    assert np.all(NLinkGains(case=2).resolved(2, 3)["delta"] == 0.1)
    with pytest.raises(ConfigError, match="gain delta"):
        NLinkGains(case=3, delta="wide").resolved(2, 3)


def test_cli_case3_summary_records_the_layer(tmp_path, capsys):
    """`simulate --model two-link --case 3` without --boundary-layer: the run's summary says
    delta was derived (0.1 on the planar arm) and how, and the terminal says so; with
    --boundary-layer it was given."""
    import json

    from flexjoint_drake.cli import main
    out = ["--t-final", "0.02", "--log-period", "0.01", "--no-plot", "--out", str(tmp_path)]
    assert main(["simulate", "--model", "two-link", "--case", "3", "--name", "auto"] + out) == 0
    assert re.search(r"boundary layer delta \(derived, flexjoint_drake\.nlink\.layer\): 0\.1, "
                     r"0\.1 rad/s; the layer loop's stability limits 219, 219", capsys.readouterr().out)
    assert main(["simulate", "--model", "two-link", "--case", "3", "--name", "given",
                 "--boundary-layer", "0.05"] + out) == 0
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    auto, given = runs["auto"]["boundary_layer"], runs["given"]["boundary_layer"]
    assert auto["method"] == "derived" and auto["delta"] == [0.1, 0.1] and auto["wide"] == []
    assert auto["rule"] == "flexjoint_drake.nlink.layer.layer_stability_limit"
    assert all(x > 10.0 for x in auto["limit"]), auto["limit"]    # measured 219, 219
    assert given["method"] == "given" and given["delta"] == [0.05, 0.05]
    # Cases 1, 2 keep the fixed 0.1 and record no derivation
    assert main(["simulate", "--model", "two-link", "--case", "2", "--name", "c2"] + out) == 0
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert "boundary_layer" not in runs["c2"]


def test_layer_choice_to_dict_is_strict_json():
    # a joint stable at every delta (nominal motor: J box of zero width) has limit inf: null
    import json
    box = type("Box", (), dict(J0=np.ones(2), J_lower=np.ones(2), J_upper=np.ones(2),
                               K0=np.full(2, 500.0), K_lower=np.full(2, 500.0),
                               K_upper=np.full(2, 500.0)))()
    g = dict(phi=np.full(2, 25.0), kp=np.full(2, 100.0), kv=np.full(2, 20.0), eps=np.full(2, 10.0))
    choice = layer.choose_case3_layer(g, box, (np.full(2, 1e5), np.full(2, 4e5)))
    assert np.all(np.isinf(choice.limit)) and np.all(choice.delta == 0.1)
    assert json.loads(json.dumps(choice.to_dict(), allow_nan=False))["limit"] == [None, None]
