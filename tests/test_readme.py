"""Every Python code block of the README runs, as a user would paste it (issue 16).

The blocks run in order in one namespace (the second builds on the first's ``cfg``), in a
temporary working directory (they write fig.png and run/trajectory.csv). The last block
works on "config: an NLinkConfig" that the README leaves to the reader: the test gives it
one, the built-in 2-link arm's Case 2 with a 0.05 s horizon (short mode: 20 arms at the
ensemble's 1e-4 s step). The other blocks run exactly as written.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_readme_has_python_blocks():
    # the README's usage sections: one run, Python diagrams, n-link arms, ensembles
    assert len(_blocks()) >= 4


def test_every_readme_python_block_runs(tmp_path, monkeypatch):
    pytest.importorskip("pygraphviz")   # show_diagram renders with it (the [test] extra)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {}
    for i, block in enumerate(_blocks()):
        if "config: an NLinkConfig" in block:
            from flexjoint_drake.nlink import NLinkConfig
            from flexjoint_drake.two_link_example import example_config
            namespace["config"] = example_config(2, t_final=0.05)
            assert isinstance(namespace["config"], NLinkConfig)
        exec(compile(block, f"README.md python block {i + 1}", "exec"), namespace)
    # what the blocks promised to write and return
    assert (tmp_path / "fig.png").stat().st_size > 20_000
    assert (tmp_path / "run" / "trajectory.csv").exists()
    assert namespace["res"].metrics["max_abs_e1"].shape == (20,)
