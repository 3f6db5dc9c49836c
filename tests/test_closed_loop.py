"""One builder and one simulate for every closed loop (flexjoint_drake.closed_loop).

Each route through :func:`flexjoint_drake.simulate` must be the lower-level route it
dispatches to, bitwise: the same diagram, the same initial state, the same integrator
settings. No tolerances: any difference means the two routes differ.
"""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake import (ConfigError, KwanYeungConfig, SimulationOptions, SpongConfig,
                             build_closed_loop, simulate, simulation, spong)
from flexjoint_drake.nlink import NLinkConfig, NLinkGains, build_nlink_diagram, simulate_nlink
from flexjoint_drake.rigid import FlexibleArm, MultibodyArm

from conftest import planar_two_link_arms

K0 = 20.0


def _same(a, b, names):
    for k in names:
        x, y = a[k], b[k]
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), k


@pytest.fixture(scope="module")
def arms():
    nominal, true, box = planar_two_link_arms()   # as tests/test_nlink.py
    return true, nominal, box


@pytest.fixture(scope="module")
def nlink_config(arms):
    true, nominal, box = arms
    return NLinkConfig(true_arm=true, nominal_arm=nominal, box=box,
                       simulation=SimulationOptions(t_final=0.05, accuracy=1e-4))


def test_one_link_simulate_is_simulate_kwan_yeung_bitwise():
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=1.0))
    a, b = simulate(cfg), simulation.simulate_kwan_yeung(cfg)
    _same(a, b, ("q1", "u", "V"))
    assert a.name == b.name == "kwan_yeung" and a.steps == b.steps
    assert np.array_equal(a.t, b.t) and a.reaching_time == b.reaching_time


def test_spong_simulate_is_simulate_spong_bitwise():
    cfg = SpongConfig(simulation=SimulationOptions(t_final=1.0))
    a, b = simulate(cfg), spong.simulate_spong(cfg)
    _same(a, b, ("q1", "u", "V"))
    assert a.name == b.name == "spong" and a.controller == "spong" and a.steps == b.steps


def test_nlink_simulate_is_the_lower_level_route_bitwise(arms, nlink_config):
    true, nominal, box = arms
    res = simulate(nlink_config)
    system = build_nlink_diagram(true, nominal, box=box, log_period=0.01)
    ref = simulate_nlink(system, 0.05, system.create_context(pretension=True))
    assert res.n == ref.n == 2 and res.steps == ref.steps and np.array_equal(res.t, ref.t)
    _same(res, ref, ("q1", "u", "V", "theta_hat", "sigma"))
    assert res.name == ref.name == "kwan_yeung_nlink_case2" and res.config is nlink_config
    s = res.summary()
    assert set(s["max_abs_e1"]) >= {"whole", "last_half", "last_second"}
    assert "V" in s and len(s["per_joint"]["max_abs_e1"]["whole"]) == 2   # one entry per joint
    assert s["case"] == 2 and s["model"] == "URDF text"
    assert s["true_parameters"]["K"] == [21.0, 21.0] and s["nominal_parameters"]["J"] == [1.0, 1.0]
    assert len(s["true_parameters"]["theta_r"]) == len(s["nominal_parameters"]["theta_r"])
    assert s["gains"]["case"] == 2 and s["initial_state"]["start"] == "rest"


def test_nlink_start_and_q1_reach_the_context(arms, nlink_config):
    """start="surface" and q1 set the state as create_context(on_surface=True, q1=...)."""
    true, nominal, box = arms
    cfg = nlink_config.replace(start="surface", q1=(0.05, -0.05),
                               simulation=SimulationOptions(t_final=0.01, log_period=0.01,
                                                            accuracy=1e-4))
    res = simulate(cfg, name="surface")
    system = build_nlink_diagram(true, nominal, box=box, log_period=0.01)
    ref = simulate_nlink(system, 0.01, system.create_context(q1=[0.05, -0.05], on_surface=True))
    assert res.name == "surface"
    _same(res, ref, ("q1", "q2", "u"))


def test_build_closed_loop_returns_the_handles(nlink_config):
    for cfg in (KwanYeungConfig(), SpongConfig(), nlink_config):
        system = build_closed_loop(cfg)
        for role in ("plant", "controller", "estimator"):
            assert getattr(system, role) is not None, (type(cfg).__name__, role)
        assert not system.logs     # log_period None: no loggers, as the builders below
    logged = build_closed_loop(KwanYeungConfig(), log_period=0.01)
    assert set(logged.logs) and logged.plant is not None


def test_simulate_refuses_a_system_without_logs():
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=0.1))
    with pytest.raises(ConfigError, match="log_period"):
        simulate(cfg, system=build_closed_loop(cfg))


@pytest.mark.parametrize("field, changes, message", [
    ("start", dict(start="moving"), "start must be one of"),
    ("q1", dict(q1=(0.1,)), "q1 must have 2"),
    ("q1", dict(q1=(0.1, float("nan"))), "q1 must be finite"),
    ("trajectories", dict(trajectories=()), "trajectories must have one"),
    ("speed", dict(speed=1.0), "speed"),
])
def test_nlink_config_errors_name_the_field(nlink_config, field, changes, message):
    with pytest.raises(ConfigError, match=message) as err:
        nlink_config.replace(**changes)
    assert field in str(err.value)


PENDULUM = """<?xml version="1.0"?><robot name="pendulum"><link name="base"/>
<joint name="weld" type="fixed"><parent link="world"/><child link="base"/></joint>
<link name="link"><inertial><origin xyz="0 0 -0.5"/><mass value="1.0"/>
<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
<joint name="j" type="continuous"><parent link="base"/><child link="link"/><axis xyz="0 1 0"/></joint>
</robot>"""


def test_nlink_config_arms_must_have_the_same_joints(arms):
    _, nominal, _ = arms
    with pytest.raises(ConfigError, match="true_arm must be a FlexibleArm"):
        NLinkConfig(true_arm=nominal.rigid, nominal_arm=nominal)
    one = FlexibleArm(MultibodyArm.from_string(PENDULUM), J=[1.0], K=K0)
    with pytest.raises(ConfigError, match="true_arm has 1 joints, nominal_arm 2"):
        NLinkConfig(true_arm=one, nominal_arm=nominal)


def test_nlink_config_defaults(nlink_config):
    cfg = NLinkConfig(true_arm=nlink_config.true_arm, nominal_arm=nlink_config.nominal_arm)
    assert cfg.start == "rest" and cfg.q1 is None and cfg.box is None
    assert cfg.simulation.t_final == 2.0 and cfg.simulation.accuracy == 1e-4
    assert cfg.gains == NLinkGains() and cfg.n == 2


def test_unknown_config_type_names_the_accepted_types():
    for call in (simulate, build_closed_loop):
        with pytest.raises(ConfigError, match="KwanYeungConfig, a SpongConfig or an NLinkConfig"):
            call(object())
    with pytest.raises(ConfigError, match="KwanYeungConfig"):
        simulation.simulate_kwan_yeung(SpongConfig())
