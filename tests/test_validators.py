"""The shared number validators of :mod:`flexjoint_drake.config` (issue 13): one set of rules
(finite, > 0, >= 0; a scalar or one value per joint) whose errors name the parameter and the rule."""
import math

import numpy as np
import pytest

from flexjoint_drake.config import ConfigError, check_entries, check_real, check_values
from flexjoint_drake.rigid.base import ModelError


@pytest.mark.parametrize("rule, value, words", [
    ("finite", "x", "gain must be a real number, got 'x'"),
    ("finite", math.nan, "gain must be finite, got nan"),
    ("finite", math.inf, "gain must be finite, got inf"),
    ("positive", math.nan, "gain must be finite, got nan"),
    ("positive", 0.0, "gain must be > 0, got 0.0"),
    ("nonnegative", -1.0, "gain must be >= 0, got -1.0"),
])
def test_scalar_rules_name_the_parameter_and_the_rule(rule, value, words):
    with pytest.raises(ConfigError, match=f"^{words}$"):
        check_real("gain", value, rule)


def test_scalar_values_that_keep_the_rule_pass_as_floats():
    assert check_real("gain", 2, "positive") == 2.0 and isinstance(check_real("gain", 2), float)
    assert check_real("gain", 0, "nonnegative") == 0.0
    assert check_real("gain", -3.5) == -3.5
    with pytest.raises(ConfigError, match=r"^--t-final must be finite and > 0, got -1.0$"):
        check_real("--t-final", -1, "positive", whole_rule=True)
    with pytest.raises(ValueError, match="rule must be one of"):
        check_real("gain", 1.0, "even")


def test_per_joint_form():
    assert np.array_equal(check_values("lam", 2.0, 3, "positive"), [2.0, 2.0, 2.0])
    assert np.array_equal(check_values("lam", [1, 2], 2, "positive"), [1.0, 2.0])
    assert np.array_equal(check_values("theta", [0.0, -1.0, 3.0]), [0.0, -1.0, 3.0])   # any length
    for value, n, rule, words in (
            ([1.0, 2.0, 3.0], 2, "positive", r"lam must be a scalar or have 2 entries \(one per joint\), "
                                             r"got shape \(3,\)"),
            ([1.0, -2.0], 2, "positive", r"lam must be finite and > 0, got \[1.0, -2.0\]"),
            ([0.0, -2.0], 2, "nonnegative", r"lam must be finite and >= 0, got \[0.0, -2.0\]"),
            ([1.0, math.nan], 2, "finite", r"lam must be finite, got \[1.0, nan\]"),
            ([1.0, math.nan], 2, "positive", r"lam must be finite and > 0, got \[1.0, nan\]"),
            (["a", 1.0], 2, "finite", "lam must be real numbers"),
            ([[1.0]], None, "finite", r"lam must be a 1-d sequence of numbers, got shape \(1, 1\)")):
        with pytest.raises(ConfigError, match=f"^{words}"):
            check_values("lam", value, n, rule)
    with pytest.raises(ModelError, match=r"^q1 must have 2 entries \(one per joint\), got shape \(\)"):
        check_values("q1", 1.0, 2, scalar=False, error=ModelError)


def test_fixed_count_of_named_entries():
    assert check_entries("gamma_inv", [1, 2], 2, "positive") == (1.0, 2.0)
    with pytest.raises(ConfigError, match=r"^gamma_inv must have 2 entries \(g1, g2\), got 3$"):
        check_entries("gamma_inv", [1, 2, 3], 2, "positive", why=" (g1, g2)")
    with pytest.raises(ConfigError, match=r"^adaptation gain g2 must be > 0, got -2.0$"):
        check_entries("gamma_inv", [1, -2], 2, "positive", labels=("adaptation gain g1", "adaptation gain g2"))
    with pytest.raises(ConfigError, match=r"^theta_hat\[1\] must be finite, got nan$"):
        check_entries("theta_hat", [1, math.nan], 2)


@pytest.mark.parametrize("gains, words", [
    (dict(gamma_inv=[1.0, 2.0]), r"gamma_inv must be a scalar or have 6 entries \(one per base "
                                 r"parameter\), got shape \(2,\)"),
    (dict(gamma_inv=-1.0), r"gamma_inv must be finite and > 0, got \[-1.0, -1.0"),
    (dict(gamma_inv=math.nan), r"gamma_inv must be finite and > 0, got \[nan"),
    (dict(f_margin=0.5), r"^f_margin must be >= 1, got 0.5$"),
    (dict(f_margin=math.inf), r"^f_margin must be finite, got inf$"),
    (dict(f_margin=[1.5, 2.0]), r"^f_margin must be a real number, got \[1.5, 2.0\]$"),
])
def test_nlink_gains_name_the_gain_and_the_rule(gains, words):
    from flexjoint_drake.nlink import NLinkGains
    with pytest.raises(ConfigError, match=words):
        NLinkGains(**gains).resolved(2, 6)


def test_sliding_controller_values_name_the_value_and_the_rule():
    from flexjoint_drake.sliding import PARAMETER_NAMES, _joint_values
    good = {k: [1.0, 2.0] for k in PARAMETER_NAMES}
    assert np.array_equal(_joint_values(good)["phi"], [1.0, 2.0])
    for k, bad, words in (("delta", [1.0, 0.0], "must be finite and > 0"),
                          ("eps", [-1.0, 0.0], "must be finite and >= 0"),
                          ("dk", [1.0, math.nan], "must be finite and >= 0"),
                          ("J0", [1.0], r"must have 2 entries \(one per joint\)")):
        with pytest.raises(ConfigError, match=f"^sliding controller {k} {words}"):
            _joint_values({**good, k: bad})


def test_nlink_plant_parameters_name_J_or_K_and_the_rule():
    from conftest import planar_two_link_arms

    from flexjoint_drake.nlink import build_nlink_diagram
    nominal, true, box = planar_two_link_arms()
    plant = build_nlink_diagram(true, nominal, box=box).plant
    context = plant.CreateDefaultContext()
    n, p = plant.n, plant.p
    vec = context.get_numeric_parameter(0).get_value()
    theta_r, J, K = vec[:p], vec[p:p + n], vec[p + n:p + 2 * n]
    plant.set_parameters(context, theta_r, J, K)                       # the valid arm passes
    with pytest.raises(ModelError, match=r"^K \(joint stiffness\) must be finite and > 0"):
        plant.set_parameters(context, theta_r, J, -K)
    with pytest.raises(ModelError, match=r"^J \(motor inertia\) must be finite and > 0"):
        plant.set_parameters(context, theta_r, [J[0], math.nan], K)
