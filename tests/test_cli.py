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
