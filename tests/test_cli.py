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
