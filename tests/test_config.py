"""Bad input gets a clear error naming the parameter and the rule."""

import math

import pytest

from flexjoint_drake import (ConfigError, DisturbanceConfig, Gains, InitialState, KwanYeungConfig,
                             NOMINAL, PAPER_BOX, ParameterBox, PlantParameters, SimulationOptions,
                             TRUE_PLANT, TrajectoryConfig)
from flexjoint_drake.cli import main


@pytest.mark.parametrize("field, value, words", [
    ("I", 0.0, ["I (link inertia)", "> 0"]),
    ("I", -1.0, ["I (link inertia)", "> 0"]),
    ("J", 0.0, ["J (motor inertia)", "> 0"]),
    ("k", -7.5, ["k (joint stiffness)", "> 0"]),
    ("MgL", -1.0, ["MgL", ">= 0"]),
    ("k", math.nan, ["k (joint stiffness)", "finite"]),
    ("I", math.inf, ["I (link inertia)", "finite"]),
    ("J", "heavy", ["J (motor inertia)", "real number"]),
])
def test_plant_parameter_rules(field, value, words):
    with pytest.raises(ConfigError) as err:
        PlantParameters(**{field: value})
    for w in words:
        assert w in str(err.value)


def test_zero_gravity_moment_is_allowed():
    assert PlantParameters(MgL=0.0).MgL == 0.0


@pytest.mark.parametrize("field, value, name", [
    ("lam", 0.0, "lambda"), ("k_D", -1.0, "k_D"), ("phi", 0.0, "phi"),
    ("delta", 0.0, "delta"), ("eps", -2.0, "eps"), ("lam", math.nan, "lambda"),
])
def test_gain_rules(field, value, name):
    with pytest.raises(ConfigError, match=name):
        Gains(**{field: value})


def test_adaptation_gains_rules():
    with pytest.raises(ConfigError, match="g2"):
        Gains(gamma_inv=(1.0, 0.0))
    with pytest.raises(ConfigError, match="2 entries"):
        Gains(gamma_inv=(1.0, 2.0, 3.0))


def test_unknown_switching_and_option():
    with pytest.raises(ConfigError, match="switching must be one of"):
        Gains(switching="tanh")
    with pytest.raises(ConfigError, match="no option 'kd'.*valid options"):
        Gains().replace(kd=3.0)
    with pytest.raises(ConfigError, match="trajectory kind"):
        TrajectoryConfig(kind="step")
    with pytest.raises(ConfigError, match="integrator"):
        SimulationOptions(integrator="rk45")


def test_box_must_contain_nominal():
    with pytest.raises(ConfigError, match="bounds .* do not contain the nominal value"):
        ParameterBox(nominal=NOMINAL, lower=PlantParameters(I=1.05), upper=PlantParameters(I=1.1))
    with pytest.raises(ConfigError, match="lower bound of k non-positive"):
        ParameterBox.symmetric(NOMINAL, {"k": 5.0})
    with pytest.raises(ConfigError, match="delta I"):
        ParameterBox.symmetric(NOMINAL, {"I": -0.1})
    with pytest.raises(ConfigError, match="unknown parameter"):
        ParameterBox.symmetric(NOMINAL, {"mass": 0.1})


def test_true_plant_must_lie_in_box_unless_allowed():
    outside = TRUE_PLANT.replace(k=9.0)
    with pytest.raises(ConfigError, match=r"outside the parameter box \(k=9.0 not in \[2.5, 7.5\]\)"):
        KwanYeungConfig(plant=outside)
    assert KwanYeungConfig(plant=outside, allow_outside_box=True).plant.k == 9.0


def test_dimensions_and_finite_initial_state():
    with pytest.raises(ConfigError, match="theta_hat must have 2 entries"):
        InitialState(theta_hat=(1.0,))
    with pytest.raises(ConfigError, match="initial q2dot must be finite"):
        InitialState(q2dot=math.nan)
    with pytest.raises(ConfigError, match="times and waypoints must have equal length"):
        TrajectoryConfig(kind="waypoints", times=(0, 1, 2), waypoints=(0, 1))
    with pytest.raises(ConfigError, match="strictly increasing"):
        TrajectoryConfig(kind="waypoints", times=(0, 2, 1), waypoints=(0, 1, 0))
    with pytest.raises(ConfigError, match="disturbance amplitude must be finite"):
        DisturbanceConfig(amplitude=math.inf)
    with pytest.raises(ConfigError, match="plant must be a PlantParameters"):
        KwanYeungConfig(plant=(1.1, 1.1, 15.0, 7.5))


def test_paper_defaults():
    cfg = KwanYeungConfig()
    assert cfg.plant.as_tuple() == (1.1, 1.1, 15.0, 7.5)
    assert (PAPER_BOX.lower.k, PAPER_BOX.upper.k) == (2.5, 7.5)
    assert cfg.theta_hat0 == (0.2, 2.0)
    g = cfg.gains
    assert (g.lam, g.k_D, g.gamma_inv, g.phi, g.delta) == (1.0, 10.0, (1.0, 80.0), 25.0, 0.1)
    assert cfg.disturbance.bound == 0.5


@pytest.mark.parametrize("argv, words", [
    (["simulate", "--stiffness", "0"], ["k (joint stiffness)", "> 0"]),
    (["simulate", "--stiffness", "9"], ["outside the parameter box", "--allow-outside-box"]),
    (["simulate", "--boundary-layer", "-0.1"], ["delta", "> 0"]),
    (["simulate", "--dead-zone", "wide"], ["--dead-zone"]),
    (["simulate", "--t-final", "nan"], ["t_final", "finite"]),
])
def test_cli_reports_bad_input(argv, words, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err


def test_cli_rejects_unknown_option(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--stifness", "7"])
    assert exc.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err
