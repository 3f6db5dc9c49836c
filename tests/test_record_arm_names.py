"""Every single-run record names the true arm the same way: ``"arm"``.

A one-link run (closed forms, its ``summary.json`` written by ``flexjoint-drake simulate``),
Spong's baseline and a planar 2-link run all carry ``arm = {theta_r, theta_r_names, J, K}``
(flexjoint_drake.results.arm_record): the one link's theta_r in the n-link pendulum basis
[MgL, I], named as the n-link record of the same arm names it; the values are the true
plant's, not the nominal's. The paper's names (true_parameters: I, J, MgL, k) stay.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from flexjoint_drake import KwanYeungConfig, SimulationOptions, SpongConfig, simulate
from flexjoint_drake.cli import main
from flexjoint_drake.config import TRUE_PLANT

from conftest import planar_two_link_arms

KEYS = ["theta_r", "theta_r_names", "J", "K"]
SHORT = SimulationOptions(t_final=0.05)


@pytest.fixture(scope="module")
def two_link_summary():
    from flexjoint_drake.nlink import NLinkConfig
    nominal, true, box = planar_two_link_arms()
    cfg = NLinkConfig(true_arm=true, nominal_arm=nominal, box=box,
                      simulation=SimulationOptions(t_final=0.02, accuracy=1e-4))
    return simulate(cfg).summary(), (nominal, true)


def test_one_link_cli_record_has_the_arm_block(tmp_path):
    """summary.json of ``simulate`` (one link): arm = the true plant's [MgL, I], [J], [k]."""
    assert main(["simulate", "--t-final", "0.05", "--stiffness", "6", "--no-plot",
                 "--name", "one", "--out", str(tmp_path)]) == 0
    run = json.loads((tmp_path / "summary.json").read_text())["runs"]["one"]
    arm, true = run["arm"], run["true_parameters"]
    assert list(arm) == KEYS
    assert arm["theta_r"] == [true["MgL"], true["I"]]
    assert arm["J"] == [true["J"]] and arm["K"] == [true["k"]] == [6.0]
    assert run["nominal_parameters"]["k"] != 6.0          # the true plant's k, not k0
    assert set(true) == {"I", "J", "MgL", "k"}             # the paper's names stay


def test_one_link_names_are_the_n_link_records_of_the_same_arm():
    """The one-link record's arm block is the one its n-link translation's record has."""
    from flexjoint_drake.nlink.one_link import one_link_nlink_config
    cfg = KwanYeungConfig(simulation=SHORT)
    one = simulate(cfg).summary()["arm"]
    nlink = one_link_nlink_config(cfg).record()["arm"]
    assert one["theta_r_names"] == nlink["theta_r_names"]
    np.testing.assert_allclose(one["theta_r"], nlink["theta_r"], rtol=1e-12)
    assert (one["J"], one["K"]) == (nlink["J"], nlink["K"])
    assert one["theta_r"] == [TRUE_PLANT.MgL, TRUE_PLANT.I]


def test_spong_record_has_the_arm_block():
    run = simulate(SpongConfig(simulation=SHORT)).summary()
    assert list(run["arm"]) == KEYS
    assert run["arm"]["theta_r"] == [run["true_parameters"]["MgL"], run["true_parameters"]["I"]]


def test_two_link_record_has_the_same_keys_with_the_true_values(two_link_summary):
    run, (nominal, true) = two_link_summary
    arm = run["arm"]
    assert list(arm) == KEYS
    reg = nominal.rigid.regressor_model
    assert arm["theta_r_names"] == reg.names() and len(arm["theta_r"]) == reg.n_theta
    np.testing.assert_allclose(arm["theta_r"], reg.theta(true.rigid.lumped_parameters()))
    assert not np.allclose(arm["theta_r"], nominal.rigid.theta())
    assert arm["J"] == [1.03, 1.03] and arm["K"] == [21.0, 21.0]    # the true arm's, not 1, 20
    assert arm["theta_r"] == run["true_parameters"]["theta_r"]      # the old keys stay
