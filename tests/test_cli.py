"""The README's main job end to end: `flexjoint-drake reproduce` writes the figures and contracts."""

import json

from flexjoint_drake.cli import main
from flexjoint_drake.results import CSV_COLUMNS


def test_reproduce_writes_figures_and_contracts(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "reaching time" in out and "max |e1|" in out  # the terminal table
    for fig in ("fig1_kwan_yeung.png", "fig2_spong.png"):
        data = (tmp_path / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000  # a real picture
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert {"kwan_yeung", "spong_k7.5", "spong_k1600", "kwan_yeung_k1600"} <= set(runs)
    ky, sp = runs["kwan_yeung"], runs["spong_k7.5"]
    assert ky["diverged"] is False and ky["reaching_time"] is not None
    assert sp["diverged"] is True and 0.0 < sp["divergence_time"] < 10.0 and sp["divergence_reason"]
    assert runs["spong_k1600"]["diverged"] is False
    assert "closed_loop_eigenvalues" in runs["spong_k7.5"]
    header = (tmp_path / "kwan_yeung" / "trajectory.csv").read_text().splitlines()[0]
    assert header.split(",") == list(CSV_COLUMNS)


def test_simulate_writes_its_run(tmp_path):
    assert main(["simulate", "--t-final", "2", "--stiffness", "5", "--name", "k5",
                 "--out", str(tmp_path)]) == 0
    run = json.loads((tmp_path / "summary.json").read_text())["runs"]["k5"]
    assert run["true_parameters"]["k"] == 5.0 and run["t_final"] == 2.0
    assert (tmp_path / "k5" / "trajectory.csv").exists() and (tmp_path / "k5.png").exists()


def test_one_command_line_for_every_arm(tmp_path, capsys):
    """`simulate --model one-link|two-link|PATH.urdf`: an option of the other kind of arm
    exits 2 naming what to use instead; a model that is neither exits 2; `nlink` is an alias."""
    out = ["--out", str(tmp_path), "--no-plot"]
    assert main(["simulate", "--model", "two-link", "--on-surface", "--q1-0", "0.1"] + out) == 2
    err = capsys.readouterr().err
    assert "--q1-0 does not apply to --model two-link" in err and "--q1-offset" in err
    assert main(["simulate", "--case", "3"] + out) == 2             # one-link is the default model
    assert "--case does not apply to --model one-link" in capsys.readouterr().err
    assert main(["simulate", "--model", "three-link"] + out) == 2
    assert "--model must be one-link, two-link or a .urdf/.sdf file" in capsys.readouterr().err
    assert main(["simulate", "--model", str(tmp_path / "missing.urdf")] + out) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["simulate", "--gamma-inv", "1"] + out) == 2
    assert "--gamma-inv takes 2 values for --model one-link" in capsys.readouterr().err
    assert main(["simulate", "--model", "two-link", "--gamma-inv", "1", "2"] + out) == 2
    assert "--gamma-inv takes one value for an n-link arm" in capsys.readouterr().err
    assert main(["nlink", "--kd", "auto", "--model", "one-link"] + out) == 2  # alias, then one link
    assert "'auto' is for n-link arms" in capsys.readouterr().err


def test_simulate_urdf_arm_by_path_shares_the_options(tmp_path):
    """--model PATH.urdf with the shared disturbance, trajectory and integrator options lands
    in the run's record; the summary has the run contract of every arm."""
    from pathlib import Path
    urdf = Path(__file__).resolve().parents[1] / "flexjoint_drake" / "rigid" / "data" / "chain7.urdf"
    assert main(["simulate", "--model", str(urdf), "--t-final", "2e-4", "--log-period", "1e-4",
                 "--disturbance-amplitude", "0.2", "--trajectory", "sinusoid", "--amplitude", "0.1",
                 "--stiffness", "500", "--gamma-inv", "1e-6", "--name", "c7", "--no-plot",
                 "--out", str(tmp_path)]) == 0
    run = json.loads((tmp_path / "summary.json").read_text())["runs"]["c7"]
    assert run["n"] == 7 and run["model"] == str(urdf)
    assert run["disturbances"][0]["amplitude"] == 0.2 and run["trajectories"][0]["kind"] == "sinusoid"
    assert run["trajectories"][1]["amplitude"] == -0.1          # alternating sign per joint
    assert run["gains"]["gamma_inv"] == 1e-6
    assert set(run["max_abs_e1"]) == {"whole", "last_half", "last_second"}
    assert len(run["per_joint"]["u_range"]) == 7 and run["true_parameters"]["K"] == [525.0] * 7


def test_input_errors_stop_before_simulating_and_point_the_way(tmp_path, capsys):
    """A bad --out fails at once with one line naming it (nothing simulated), a mistyped
    option suggests the right one, the box error names --box-k0, --version answers."""
    import pytest
    afile = tmp_path / "afile"
    afile.write_text("")
    for out in ("/proc/x", str(afile)):
        assert main(["simulate", "--t-final", "20", "--out", out]) == 2
        err = capsys.readouterr()
        assert err.err.startswith(f"flexjoint-drake: error: cannot write --out {out}: ")
        assert "simulating" not in err.out                  # it failed before the run
    with pytest.raises(SystemExit) as stop:
        main(["simulate", "--stifness", "5", "--out", str(tmp_path)])
    assert stop.value.code == 2 and "did you mean --stiffness?" in capsys.readouterr().err
    # the suggestion comes from the command's own options; another command's is named as such
    with pytest.raises(SystemExit) as stop:
        main(["montecarlo", "--sampels", "5"])
    assert stop.value.code == 2 and "did you mean --samples?" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["montecarlo", "--stifness", "5"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--stiffness is an option of `simulate`" in err
    # n-link runs name the option at fault, and that it must be finite
    for option in ("--t-final", "--log-period"):
        assert main(["simulate", "--model", "two-link", option, "nan", "--out", str(tmp_path)]) == 2
        assert f"{option} must be finite and > 0, got nan" in capsys.readouterr().err
    assert main(["simulate", "--stiffness", "100", "--out", str(tmp_path)]) == 2
    assert "--box-k0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.startswith("flexjoint-drake 0.")


def test_simulate_figure_is_titled_with_its_run():
    """The one-link figure says which run it shows, not always the paper's Fig. 1."""
    import matplotlib.pyplot as plt
    from flexjoint_drake import Gains, InitialState, KwanYeungConfig, SimulationOptions, simulate
    from flexjoint_drake.cli import run_title
    cfg = KwanYeungConfig(plant=KwanYeungConfig().plant.replace(k=5.0),
                          gains=Gains(switching="sign"), initial=InitialState(on_surface=True),
                          simulation=SimulationOptions(t_final=0.02))
    fig = simulate(cfg, name="k5").plot(title=run_title(cfg, "k5"))
    title = fig._suptitle.get_text()
    plt.close(fig)
    assert "run k5" in title and "k = 5 N m/rad" in title and "sign switching" in title
    assert "on-surface start" in title


def _robot_descriptions(tmp_path):
    """URDF files of the planar two-link arm as vendors ship arms: 'root.urdf' (root link
    'base', no joint to the world), 'welded.urdf' (the same with a fixed joint from 'world'),
    'mounted.urdf' ('base' fixed to a root link 'mount', rotated), 'two_roots.urdf' (plus a
    free link 'cart')."""
    from flexjoint_drake.rigid import planar_two_link_urdf
    welded = planar_two_link_urdf()
    weld = ('  <joint name="base_weld" type="fixed">\n    <parent link="world"/>\n'
            '    <child link="base"/>\n  </joint>\n')
    assert weld in welded
    root = welded.replace(weld, "")
    mounted = root.replace('  <link name="base"/>', """  <link name="mount"/>
  <link name="base"/>
  <joint name="mount_base" type="fixed">
    <parent link="mount"/><child link="base"/><origin rpy="0.3 0.5 -0.2"/>
  </joint>""")
    cart = ('  <link name="cart"><inertial><mass value="1"/><inertia ixx="0.1" iyy="0.1" '
            'izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial></link>\n</robot>')
    files = {"root": root, "welded": welded, "mounted": mounted,
             "two_roots": root.replace("</robot>", cart)}
    for name, text in files.items():
        (tmp_path / f"{name}.urdf").write_text(text)
    return {name: str(tmp_path / f"{name}.urdf") for name in files}


def test_a_urdf_without_world_joint_runs_with_its_root_link_welded(tmp_path, capsys):
    """`simulate --model ARM.urdf` on a file whose root link has no joint to the world welds
    it, prints one line saying so, records it, and runs the explicitly welded file's run;
    --base-link chooses another link."""
    import numpy as np
    files = _robot_descriptions(tmp_path)
    run = ["--t-final", "2e-3", "--log-period", "1e-3", "--no-plot", "--out", str(tmp_path)]
    assert main(["simulate", "--model", files["root"], "--name", "root"] + run) == 0
    out = capsys.readouterr().out
    line = "[nlink] welded root link 'base' to the world (choose another with --base-link)"
    assert out.splitlines().count(line) == 1
    assert main(["simulate", "--model", files["welded"], "--name", "welded"] + run) == 0
    assert "welded root link" not in capsys.readouterr().out     # attached: nothing to say
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert runs["root"]["welded_base"] == "base" and runs["welded"]["welded_base"] is None
    # No tolerance: the two plants give bitwise the same dynamics (tests/test_rigid.py), so
    # the runs are the same floating-point operations.
    a, b = (np.loadtxt(tmp_path / name / "trajectory.csv", delimiter=",", skiprows=1)
            for name in ("root", "welded"))
    assert a.shape[0] >= 3 and np.array_equal(a, b)
    assert main(["simulate", "--model", files["mounted"], "--base-link", "base",
                 "--name", "chosen"] + run) == 0
    assert ("[nlink] welded link 'base' to the world, as asked (root link 'mount' is fixed "
            "to it)") in capsys.readouterr().out.splitlines()
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert runs["chosen"]["welded_base"] == "base"


def test_a_base_that_cannot_be_welded_exits_2_with_one_line(tmp_path, capsys):
    """A mistyped --base-link (did you mean), several root links, or --base-link with an arm
    that has no file: exit 2, one line naming --base-link, nothing simulated, no traceback."""
    files = _robot_descriptions(tmp_path)
    out = ["--out", str(tmp_path), "--no-plot"]
    for argv, words in [
        (["--model", files["root"], "--base-link", "bsae"],
         ["base_link (--base-link) 'bsae' is not a link", "did you mean 'base'?"]),
        (["--model", files["mounted"], "--base-link", "link2"],
         ["'link2' is moved by revolute joint 'joint2'", "'mount', 'base'"]),
        (["--model", files["two_roots"]],
         ["floating base", "'base', 'cart'", "--base-link NAME"]),
        (["--model", "two-link", "--base-link", "base"],
         ["--base-link does not apply to --model two-link", "ARM.urdf"]),
        (["--base-link", "base"], ["--base-link does not apply to --model one-link"]),
    ]:
        assert main(["simulate"] + argv + out) == 2
        captured = capsys.readouterr()
        lines = captured.err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("flexjoint-drake: error: "), captured.err
        assert "Traceback" not in captured.err and "simulating" not in captured.out
        for w in words:
            assert w in lines[0], lines[0]
