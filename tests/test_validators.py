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
