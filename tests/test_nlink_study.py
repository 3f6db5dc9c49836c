"""Monte Carlo studies of n-link arms: the uncertainty per physical quantity, the derived
box, the study files and the command line (flexjoint_drake.study.arms, nlink.uncertainty)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from flexjoint_drake.cli import main
from flexjoint_drake.config import ConfigError
from flexjoint_drake.nlink.uncertainty import (Uncertainty, body_parameters, derive_box,
                                               sample_arms)
from flexjoint_drake.study import load_samples, run_study
from flexjoint_drake.study.arms import ArmStudySpec

from conftest import planar_two_link_arms

U = Uncertainty.parse("mass=0.05,com=0.02,inertia=0.05,J=0.05,K=0.1")


@pytest.fixture(scope="module")
def nominal():
    return planar_two_link_arms()[0]


def test_uncertainty_parse_and_bad_input():
    assert U.mass == (0.05,) and U.K == (0.1,) and U.com == (0.02,)
    per_link = Uncertainty.parse("mass=0.05:0.03")
    assert per_link.mass == (0.05, 0.03) and per_link.J == (0.0,)
    for text, match in (("mas=0.1", "NAME in"), ("mass=1.5", r"\[0, 1\)"), ("mass=x", "not a number"),
                        ("mass=0.1,mass=0.2", "twice"), ("K=-0.1", r"\[0, 1\)")):
        with pytest.raises(ConfigError, match=match):
            Uncertainty.parse(text)
    with pytest.raises(ConfigError, match="one per link"):
        Uncertainty.parse("mass=0.1:0.1:0.1").per("mass", 2, "links")


@pytest.mark.parametrize("case", [1, 2, 3])
def test_derived_box_contains_every_sampled_arm_and_is_not_loose(nominal, case):
    """2000 sampled arms lie in the derived box; the box is the sampled range within a few %.

    A derivation that drops a term (e.g. the parallel-axis m |c|^2) puts samples outside;
    one that pads the box shows up as the sampled range covering less of it."""
    box, record = derive_box(nominal, U, case)
    arms, factors, redraws = sample_arms(nominal, U, case, range(2000))
    rigid = box.rigid if case == 3 else box
    # 1e-12 relative: the interval bound and the sample are the same products rounded apart
    tol = 1e-12 * np.maximum(1.0, np.abs(rigid.theta0))
    assert np.all(arms.theta_r >= rigid.theta_lower - tol)
    assert np.all(arms.theta_r <= rigid.theta_upper + tol)
    assert np.all((arms.J >= rigid.J_lower - 1e-15) & (arms.J <= rigid.J_upper + 1e-15))
    width = rigid.theta_upper - rigid.theta_lower
    varied = width > 0
    coverage = (arms.theta_r.max(0) - arms.theta_r.min(0))[varied] / width[varied]
    # measured 0.92-1.0 on this arm (2000 uniform draws nearly reach the corners); 0.8
    # catches a box padded by a quarter
    assert np.all(coverage > 0.8), coverage
    if case == 1:
        assert np.all(arms.K == np.asarray(nominal.K))          # K known: not sampled
    elif case == 2:
        assert np.all(arms.K == arms.K[:, :1])                 # K = k I per arm
        assert np.all((arms.K >= box.k_lower) & (arms.K <= box.k_upper))
    else:
        assert np.all((arms.K >= box.K_lower) & (arms.K <= box.K_upper))
    assert record["method"].startswith("interval arithmetic")
    assert redraws.sum() < 20          # +/-5 % moments rarely break a triangle inequality


def test_sampled_links_are_physical_and_redraws_are_counted(nominal):
    wide = Uncertainty.parse("mass=0.5,inertia=0.9")
    arms, factors, redraws = sample_arms(nominal, wide, 2, range(300))
    # every sampled link: positive mass and principal moments meeting the triangle inequality
    nb = len(body_parameters(nominal.rigid.lumped_parameters()))
    f = factors[:, :7 * nb].reshape(300, nb, 7)
    assert np.all(f[..., 0] > 0)
    lam = np.sort(f[..., 4:7], axis=-1)
    assert np.all(lam[..., 0] + lam[..., 1] >= lam[..., 2])
    assert redraws.sum() > 0           # +/-90 % moments do break it, and are re-drawn
    # a sample depends on its seed only
    again, f2, _ = sample_arms(nominal, wide, 2, [7, 3])
    assert np.array_equal(again.theta_r[1], arms.theta_r[3]) and np.array_equal(f2[0], factors[7])


def test_arm_study_files_and_batch_independence(tmp_path):
    """Three cases on the same arms; samples.csv is the same byte for byte for any batch size."""
    spec = ArmStudySpec(samples=5, seed=3, cases=(1, 2, 3),
                        uncertainty=Uncertainty.parse("mass=0.02,inertia=0.02,J=0.05,K=0.05"),
                        options={"t_final": 0.3})
    a = run_study(spec, tmp_path / "a", backend="serial", batch_size=5, progress=False)
    run_study(spec, tmp_path / "b", backend="serial", batch_size=2, progress=False, plot=False)
    assert (tmp_path / "a" / "samples.csv").read_bytes() == (tmp_path / "b" / "samples.csv").read_bytes()
    assert a["counts"] == {c: {"ok": 5, "diverged": 0, "error": 0} for c in ("case1", "case2", "case3")}
    for name in ("cases.png", "envelope.png", "summary.json"):
        assert (tmp_path / "a" / name).stat().st_size > 1000
    e1 = np.load(tmp_path / "a" / "e1_case3.npy")
    assert e1.shape == (len(spec.grid), 5) and np.all(np.isfinite(e1)) and np.all(e1 >= 0)
    data = load_samples(tmp_path / "a")
    assert list(data["controller"][:3]) == ["case1", "case2", "case3"]
    # the same sampled arm in every case (the link factors), K only where the case samples it
    rows = {c: data["controller"] == c for c in ("case1", "case2", "case3")}
    assert np.array_equal(data["m_link1"][rows["case1"]], data["m_link1"][rows["case3"]])
    assert np.all(data["K_0"][rows["case2"]] == data["K_1"][rows["case2"]])
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["study"]["boxes"]["case2"]["method"].startswith("interval arithmetic")
    # what the builder chose, recorded once per case: the certified F; Case 3's derived
    # layer (0.1 on the planar arm: its limits are far wider) and D1_hat's certificate
    built = summary["study"]["controllers_built"]
    assert [built[c]["bound"] for c in ("case1", "case2", "case3")] == ["certified"] * 3
    assert "boundary_layer" not in built["case2"]
    layer = built["case3"]["boundary_layer"]
    assert layer["method"] == "derived" and layer["delta"] == [0.1, 0.1] and layer["wide"] == []
    assert built["case3"]["d1_hat_invertible"] == "certified"     # the 2-link arm: all q
    assert summary["quantiles"]["case2"]["max_abs_e1_0"]["n"] == 5
    # the reaching condition, per joint and over joints, and its summary: every sampled arm
    # lies in the derived box, so it held (measured violation 0) for every sample and case
    for j in (0, 1):
        assert np.all(data[f"reaching_violation_{j}"] == 0.0)
    assert np.all(data["reaching_violation"] == 0.0)
    for c in ("case1", "case2", "case3"):
        rc = summary["reaching_condition"][c]
        assert rc["measured"] == 5 and rc["held"] == 5 and rc["fraction_held"] == 1.0, rc
        assert rc["largest_violation"] == 0.0 and rc["resolution"] > 0.0


def test_montecarlo_cli_n_link_options_and_study_file(tmp_path, capsys):
    assert main(["montecarlo", "--model", "two-link", "--param", "I=uniform",
                 "--out", str(tmp_path / "x")]) == 2
    assert "--param does not apply to --model two-link" in capsys.readouterr().err
    assert main(["montecarlo", "--case", "3", "--out", str(tmp_path / "x")]) == 2
    assert "--case does not apply to --model one-link" in capsys.readouterr().err
    study = tmp_path / "study.toml"
    study.write_text('[study]\nmodel = "two-link"\ncase = 2\nsamples = 3\nseed = 4\n'
                     f'out = "{tmp_path / "s"}"\nuncertainty = "mass=0.02,J=0.05"\n'
                     't_final = 0.3\nbackend = "serial"\n[options]\nkd = "auto"\n')
    assert main(["montecarlo", "--study", str(study), "--samples", "2", "--no-plot",
                 "--no-progress"]) == 0
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["study"]["samples"] == 2 and summary["study"]["seed"] == 4   # CLI over file
    assert summary["study"]["uncertainty"]["mass"] == [0.02]
    timing = summary["timing"]
    assert timing["startup_parts_s"]["case2"] == timing["startup_s"] > 0.0
    # 1e-3 relative: samples_per_s is rounded to 1e-3 samples/s, sampling_s to 1 us of a
    # sampling time of >= 10 ms (both roundings below 1e-4 relative)
    assert timing["samples_per_s"] == pytest.approx(2 / timing["sampling_s"], rel=1e-3)
    assert "start-up: building the arm" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nsampels = 3\n')
    assert main(["montecarlo", "--study", str(bad), "--out", str(tmp_path / "y")]) == 2
    assert "unknown [study] key(s) ['sampels']" in capsys.readouterr().err


def test_montecarlo_cli_case3_says_its_boundary_layer(tmp_path, capsys):
    """The study's start-up names Case 3's derived layer, as summary.json records it."""
    assert main(["montecarlo", "--model", "two-link", "--case", "3", "--samples", "1",
                 "--t-final", "0.05", "--backend", "serial", "--no-plot", "--no-progress",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"case 3: boundary layer delta \(derived, flexjoint_drake\.nlink\.layer\): "
                     r"0\.1, 0\.1 rad/s", out), out
    built = json.loads((tmp_path / "summary.json").read_text())["study"]["controllers_built"]
    assert built["case3"]["boundary_layer"]["delta"] == [0.1, 0.1]


def test_simulate_with_uncertainty_and_a_true_arm(tmp_path, capsys):
    """The same uncertainty drives one run: the derived box, a random true arm by --seed
    (study sample 0 of that seed), recorded in the summary; bad combinations exit 2."""
    out = tmp_path / "run"
    assert main(["simulate", "--model", "two-link", "--uncertainty", "mass=0.05,J=0.05,K=0.1",
                 "--true-arm", "random", "--seed", "3", "--t-final", "0.2", "--out", str(out),
                 "--no-plot"]) == 0
    run = json.loads((out / "summary.json").read_text())["runs"]["nlink_two-link_case2"]
    assert run["uncertainty"]["mass"] == [0.05]
    assert run["true_arm"]["choice"] == "random" and run["true_arm"]["seed"] == 3
    spec = ArmStudySpec(samples=1, seed=3, uncertainty=Uncertainty.parse("mass=0.05,J=0.05,K=0.1"))
    drawn, factors, _ = sample_arms(spec.nominal_arm(), spec.uncertainty, 2, [spec.sample_seed(0)])
    assert run["true_parameters"]["theta_r"] == drawn.theta_r[0].tolist()
    assert list(run["true_arm"]["factors"].values()) == factors[0].tolist()
    assert not run["diverged"]
    capsys.readouterr()
    assert main(["simulate", "--model", "two-link", "--true-arm", "random", "--out", str(out)]) == 2
    assert "--true-arm needs --uncertainty" in capsys.readouterr().err
    assert main(["simulate", "--uncertainty", "mass=0.1", "--out", str(out)]) == 2
    assert "--uncertainty does not apply to --model one-link" in capsys.readouterr().err


def test_arm_study_resume_after_interrupt_is_byte_identical(tmp_path, monkeypatch, capsys):
    """`montecarlo --model two-link --case 2`: Ctrl-C while the third batch (of 2 samples)
    runs leaves 4 whole rows; --resume (another batch size) completes the study, and
    samples.csv and e1_case2.npy are byte for byte those of an uninterrupted run.

    The Ctrl-C is the KeyboardInterrupt Python's SIGINT handler raises in the main thread,
    raised where the third batch ends, as tests/test_montecarlo.py does for one-link studies.
    """
    from flexjoint_drake.study import backends
    args = ["montecarlo", "--model", "two-link", "--case", "2", "--samples", "6", "--seed", "2",
            "--t-final", "0.2", "--backend", "serial", "--no-plot", "--no-progress"]
    ref, part = tmp_path / "ref", tmp_path / "part"
    assert main(args + ["--batch-size", "6", "--out", str(ref)]) == 0
    real = backends.run_batch

    def interrupted(spec, a, b, *threads):
        res = real(spec, a, b, *threads)
        if a >= 4:
            raise KeyboardInterrupt
        return res

    monkeypatch.setattr(backends, "run_batch", interrupted)
    assert main(args + ["--batch-size", "2", "--out", str(part)]) == 130
    monkeypatch.setattr(backends, "run_batch", real)
    text = (part / "samples.csv").read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 1 + 4       # header + 2 batches
    assert not (part / "summary.json").exists()
    assert main(args + ["--batch-size", "2", "--out", str(part)]) == 2    # neither --resume nor --overwrite
    assert main(args + ["--batch-size", "3", "--out", str(part), "--resume"]) == 0
    for name in ("samples.csv", "e1_case2.npy"):
        assert (part / name).read_bytes() == (ref / name).read_bytes(), name
    summary = json.loads((part / "summary.json").read_text())
    assert summary["timing"]["resumed_from"] == 4 and summary["timing"]["samples_this_run"] == 2
    assert summary["counts"]["case2"] == {"ok": 6, "diverged": 0, "error": 0}
    rc = summary["reaching_condition"]["case2"]
    assert rc["measured"] == 6 and rc["fraction_held"] == 1.0
    assert "reaching condition held in 6 of 6 samples" in capsys.readouterr().out


#: A spatial 2-link arm (a yaw joint about z, then a pitch joint about -y: gravity loads the
#: second joint only, the first joint's inertia depends on q2), welded to the world.
YAW_PITCH_URDF = """<?xml version="1.0"?>
<robot name="yaw_pitch">
  <link name="base"/>
  <joint name="weld" type="fixed"><parent link="world"/><child link="base"/></joint>
  <link name="turret">
    <inertial><origin xyz="0 0 0.05"/><mass value="2.0"/>
      <inertia ixx="0.02" iyy="0.02" izz="0.03" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="yaw" type="continuous"><parent link="base"/><child link="turret"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/></joint>
  <link name="boom">
    <inertial><origin xyz="0.25 0 0"/><mass value="1.0"/>
      <inertia ixx="0.002" iyy="0.021" izz="0.021" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="pitch" type="continuous"><parent link="turret"/><child link="boom"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 -1 0"/></joint>
</robot>
"""


def test_urdf_arm_study_tracks_and_holds_the_reaching_condition(tmp_path):
    """A study of an arm from a URDF written here, all three cases on the same sampled arms,
    started 0.05 rad off the trajectory: every sample tracks (its error shrinks) and the
    reaching condition held at every log time outside the layer (the sampled arms lie in
    the derived box), which summary.json reports."""
    path = tmp_path / "yaw_pitch.urdf"
    path.write_text(YAW_PITCH_URDF)
    spec = ArmStudySpec(samples=3, seed=1, model=str(path), cases=(1, 2, 3),
                        uncertainty=Uncertainty.parse("mass=0.02,inertia=0.02,J=0.05,K=0.05"),
                        options={"t_final": 1.0, "q1_offset": 0.05})
    summary = run_study(spec, tmp_path / "s", backend="serial", batch_size=3, progress=False,
                        plot=False)
    data = load_samples(tmp_path / "s")
    for c in spec.controllers:
        assert summary["counts"][c] == {"ok": 3, "diverged": 0, "error": 0}
        e1 = np.load(tmp_path / "s" / f"e1_{c}.npy")        # max_j |e1_j| on the grid
        assert np.all(e1[0] == pytest.approx(0.05))
        # tracks: Cases 1, 2 decay ~e^{-lambda t} (lambda = 2: 0.14 of the start at 1 s,
        # measured 0.13), Case 3 slower (measured 0.46-0.60); a loop that does not track
        # keeps >= the start. 0.7 of the start separates the two for every case.
        assert np.all(e1[-1] < 0.7 * 0.05), (c, e1[-1])
        rc = summary["reaching_condition"][c]
        assert rc["measured"] == 3 and rc["fraction_held"] == 1.0 and rc["largest_violation"] == 0.0
        rows = data["controller"] == c
        assert np.all(data["reaching_violation_0"][rows] == 0.0)
        assert np.all(data["reaching_violation_1"][rows] == 0.0)
        # the condition was in force: sigma started outside the layer and reached it later
        # (measured 0.72-0.76 s in Cases 1, 2; 0.05 s in Case 3)
        assert np.all(data["reaching_time"][rows] > 0.02)


def test_arm_study_figures_read_at_a_glance(tmp_path, monkeypatch):
    """cases.png: a row whose values span decades (Case 3's |e1| ~1e3 x Case 1's) is drawn on
    a log axis with log bins, a row that does not on a linear one; envelope.png has no
    'fraction running' row when no sample diverged (a flat line at 1), and has it when one did."""
    from types import SimpleNamespace

    import numpy as np

    from flexjoint_drake.plotting import plt
    from flexjoint_drake.study.arm_plots import CASE_METRICS, plot_arm_study

    figures = []
    monkeypatch.setattr(plt, "close", lambda fig: figures.append(fig))
    rng = np.random.default_rng(0)
    cases = ("case1", "case3")
    spec = SimpleNamespace(controllers=cases, model="two-link", seed=1,
                           uncertainty=SimpleNamespace(to_text=lambda: "mass=0.03"))

    def per(scale, status):
        d = {m: rng.uniform(1.0, 2.0, 50) * scale for m in CASE_METRICS}
        d["max_abs_u"] = rng.uniform(50.0, 60.0, 50)       # the same size in both cases
        return {**d, "status": np.array(status)}

    summary = {"study": {"completed": 50, "t_final": 2.0},
               "counts": {c: {"ok": 50, "diverged": 0, "error": 0} for c in cases}}
    t = np.linspace(0.0, 2.0, 41)
    for diverged in (False, True):
        figures.clear()
        status = ["ok"] * 50
        alive = np.full(len(t), 50.0)
        if diverged:
            alive[20:] = 49.0
        data = {"case1": per(1e-5, status), "case3": per(1e-2, status)}
        env = {c: (t, np.tile(np.linspace(1e-4, 1e-3, len(t)), (5, 1)), alive) for c in cases}
        assert plot_arm_study(spec, tmp_path, data, env, summary) == ["cases.png", "envelope.png"]
        cases_fig, envelope_fig = figures
        scales = {ax.get_xlabel(): ax.get_xscale() for ax in cases_fig.axes}
        assert scales[CASE_METRICS["max_abs_e1"] + " (log scale)"] == "log"
        assert scales[CASE_METRICS["max_abs_u"]] == "linear"
        ylabels = [ax.get_ylabel() for ax in envelope_fig.axes]
        assert ("fraction running" in ylabels) is diverged
        assert len(envelope_fig.axes) == (4 if diverged else 2)
        assert (tmp_path / "cases.png").stat().st_size > 20_000    # a real picture


def test_a_study_sample_rerun_alone_with_simulate_matches_its_row(tmp_path):
    """`simulate --true-arm random:I --seed S` runs study row I's arm: the same physical
    values, and, with the study's fixed-step RK3, the same metrics to the integration's
    agreement (the single run's reaching witness moves a few step boundaries: measured
    3.6e-5 relative in max |e1| here, so 1e-3 relative, ~30x that; max |u| came out equal,
    it peaks at t = 0, before any witness)."""
    unc = "mass=0.03,inertia=0.03,J=0.05,K=0.05"
    spec = ArmStudySpec(samples=3, seed=3, cases=(2,), uncertainty=Uncertainty.parse(unc),
                        options={"t_final": 0.3})
    run_study(spec, tmp_path / "study", backend="serial", progress=False, plot=False)
    data = load_samples(tmp_path / "study")
    out = tmp_path / "run"
    assert main(["simulate", "--model", "two-link", "--case", "2", "--uncertainty", unc,
                 "--true-arm", "random:2", "--seed", "3", "--t-final", "0.3",
                 "--integrator", "runge_kutta3", "--fixed-step", "1e-3",
                 "--out", str(out), "--no-plot"]) == 0
    run = json.loads((out / "summary.json").read_text())["runs"]["nlink_two-link_case2"]
    assert run["true_arm"]["sample_index"] == 2
    for name, value in run["true_arm"]["factors"].items():   # the row's arm, exactly
        assert data[name][2] == value, name
    assert run["max_abs_e1"]["whole"] == pytest.approx(data["max_abs_e1"][2], rel=1e-3)
    assert run["u_range"][1] - run["u_range"][0] > 0.0
    assert max(abs(u) for u in run["u_range"]) == pytest.approx(data["max_abs_u"][2], rel=1e-3)
    assert main(["simulate", "--model", "two-link", "--uncertainty", unc,
                 "--true-arm", "random:x", "--out", str(out)]) == 2


def test_a_study_wider_than_the_controllers_box_is_refused_or_marked(tmp_path, capsys):
    """--box-uncertainty narrower than --uncertainty (a user error) is refused naming the
    quantity; with --allow-outside-box the study runs and samples.csv marks each sampled arm
    outside the case's box, checked here against the box itself. Without --box-uncertainty
    the columns are as before (no outside_box)."""
    from flexjoint_drake.nlink.config import outside_box
    from flexjoint_drake.study.arms import _prepared
    base = ["montecarlo", "--model", "two-link", "--case", "2", "--samples", "6", "--t-final",
            "0.05", "--uncertainty", "mass=0.06,J=0.05,K=0.05", "--backend", "serial",
            "--no-plot", "--no-progress"]
    narrow = ["--box-uncertainty", "mass=0.03,J=0.05,K=0.05"]
    assert main(base + narrow + ["--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "wider than the controller's box_uncertainty in mass 0.06 > 0.03" in err, err
    assert "--allow-outside-box" in err
    assert main(base + narrow + ["--allow-outside-box", "--out", str(tmp_path / "b")]) == 0
    data = load_samples(tmp_path / "b")
    spec = ArmStudySpec(samples=6, seed=0, model="two-link", cases=(2,),
                        uncertainty=Uncertainty.parse("mass=0.06,J=0.05,K=0.05"),
                        options={"t_final": 0.05},
                        box_uncertainty=Uncertainty.parse("mass=0.03,J=0.05,K=0.05"),
                        allow_outside_box=True)
    config, _ = _prepared(spec, 2)
    drawn, _, _ = sample_arms(config.nominal_arm, spec.uncertainty, 2,
                              [spec.sample_seed(i) for i in range(6)])
    expected = [1.0 if outside_box(config.box, drawn.theta_r[i], drawn.J[i], drawn.K[i]) else 0.0
                for i in range(6)]
    assert list(data["outside_box"]) == expected
    # +/-6 % masses against a +/-3 % box: some arms leave it, some stay (measured 4 of 6
    # outside; the derived box is wider than +/-3 % per mass), so marking all or none fails
    assert 0.0 < np.mean(expected) < 1.0, expected
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["study"]["box_uncertainty"]["mass"] == [0.03]
    assert main(base + ["--out", str(tmp_path / "c")]) == 0
    assert "outside_box" not in load_samples(tmp_path / "c")
    with pytest.raises(ConfigError, match="mass 0.1 > 0.03"):
        ArmStudySpec(samples=2, uncertainty=Uncertainty.parse("mass=0.1"),
                     box_uncertainty=Uncertainty.parse("mass=0.03"))


def test_simulate_a_true_arm_file_outside_the_box_on_request(tmp_path, capsys):
    """simulate --true-arm FILE whose second link is 20 % heavier than a +/-2 % box allows:
    refused by default (exit 2, naming the parameter and --allow-outside-box); with
    --allow-outside-box it runs and the summary records which parameters lie outside."""
    from flexjoint_drake.rigid import PlanarTwoLinkParameters, planar_two_link_urdf
    heavy = tmp_path / "heavy.urdf"
    heavy.write_text(planar_two_link_urdf(PlanarTwoLinkParameters(m2=1.2)))
    base = ["simulate", "--model", "two-link", "--uncertainty", "mass=0.02", "--true-arm",
            str(heavy), "--t-final", "0.05", "--no-plot", "--out", str(tmp_path / "r")]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "lies outside the box --uncertainty derives: theta_r[" in err and \
        "--allow-outside-box" in err, err
    assert main(base + ["--allow-outside-box"]) == 0
    run = next(iter(json.loads((tmp_path / "r" / "summary.json").read_text())["runs"].values()))
    assert run["allow_outside_box"] is True
    assert run["outside_box"] and all(m.startswith("theta_r[") for m in run["outside_box"])
