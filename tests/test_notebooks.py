"""Every notebook in notebooks/ runs from top to bottom, and diagram pictures render.

Notebooks are jupytext percent-format ``.py`` files. Each is converted to a
notebook and executed in a fresh ``python3`` kernel (this environment's
ipykernel) with ``FLEXJOINT_NOTEBOOK_SHORT=1``, which the notebooks read to
shorten their runs. Any cell error fails the test.
"""

from __future__ import annotations

import json
import os
import re
import time
import warnings
from pathlib import Path

import pytest

from flexjoint_drake import build_kwan_yeung_diagram

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9]*.py"))
CELL_TIMEOUT_S = 300


def test_notebooks_are_found():
    assert len(NOTEBOOKS) >= 2, f"expected at least 2 notebooks in {NOTEBOOK_DIR}, found {NOTEBOOKS}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    import jupytext
    from nbclient import NotebookClient

    # The kernel inherits this environment: short mode on, and the backend Jupyter
    # uses (the suite's MPLBACKEND=Agg would hide the notebooks' figures).
    monkeypatch.setenv("FLEXJOINT_NOTEBOOK_SHORT", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = jupytext.read(path)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    client = NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the cell on any error
    elapsed = time.perf_counter() - start
    print(f"{path.name}: {elapsed:.1f} s")

    outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]
    assert any("image/svg+xml" in out.get("data", {}) for out in outputs), \
        "the notebook shows no diagram picture (SVG)"
    assert any("image/png" in out.get("data", {}) for out in outputs), \
        "the notebook shows no figure"


def test_notebooks_define_no_systems():
    """A system defined in a notebook cannot be sent to worker processes."""
    import jupytext
    for path in NOTEBOOKS:
        code = "\n".join(c.source for c in jupytext.read(path).cells if c.cell_type == "code")
        assert "LeafSystem" not in code and "\nclass " not in "\n" + code, \
            f"{path.name} defines a class; put it in the package and import it"


@pytest.fixture(scope="module")
def loop():
    return build_kwan_yeung_diagram(log_period=0.01).diagram


def test_diagram_svg_names_every_system(loop):
    from flexjoint_drake.visualization import diagram_svg

    svg = diagram_svg(loop)
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    for name in ("plant", "trajectory", "disturbance", "estimator", "reference",
                 "controller", "monitor"):
        assert f"name={name}" in svg, name
    for port in ("measurement", "zd", "theta_hat", "tracking_error", "true_parameters"):
        assert port in svg, port
    assert "VectorLogSink" in svg


def test_hide_loggers_drops_log_sinks_only(loop):
    from flexjoint_drake.visualization import diagram_svg

    svg = diagram_svg(loop, hide_loggers=True, options={"plant/split": "I/O"})
    assert "VectorLogSink" not in svg
    assert "name=controller" in svg and "(split)" in svg


def test_systems_are_titled_by_class_name(loop):
    from flexjoint_drake.visualization import diagram_svg

    assert ">FlexibleJointPlant<" in diagram_svg(loop)
    assert "flexjoint_drake.plant.FlexibleJointPlant_[float]" in diagram_svg(loop, short_names=False)


def test_show_diagram_fits_the_cell_width(loop):
    from flexjoint_drake.visualization import show_diagram

    root = re.search(r"<svg\b[^>]*>", show_diagram(loop).data).group(0)
    assert 'width="100%"' in root and "height=" not in root and "viewBox" in root
    root = re.search(r"<svg\b[^>]*>", show_diagram(loop, fit_width=False).data).group(0)
    assert re.search(r'width="[0-9.]+pt"', root)


def test_graphviz_messages_become_warnings_except_fontconfig_noise():
    from flexjoint_drake.visualization import _graphviz_messages

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with _graphviz_messages():
            os.write(2, b'Fontconfig warning: "x.conf", line 6: unknown element "reset-dirs"\n')
    with pytest.warns(RuntimeWarning, match="Graphviz: Warning: nocolor is not a known color"):
        with _graphviz_messages():
            os.write(2, b"Warning: nocolor is not a known color.\n")


def test_save_diagram_picks_format_from_suffix(loop, tmp_path):
    from flexjoint_drake.visualization import save_diagram

    png = save_diagram(loop, tmp_path / "loop.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="suffix"):
        save_diagram(loop, tmp_path / "loop")


def test_show_diagram_without_renderer_falls_back_to_dot(loop, monkeypatch):
    import sys

    from flexjoint_drake import visualization

    monkeypatch.setitem(sys.modules, "pygraphviz", None)  # import now raises ImportError
    with pytest.raises(visualization.RendererUnavailable, match="pip install"):
        visualization.diagram_svg(loop)
    with pytest.warns(UserWarning, match="Graphviz source"):
        shown = visualization.show_diagram(loop)
    assert "digraph" in shown.data


def test_notebooks_are_saved_as_jupyter_saves_them():
    """Opening and saving a notebook in Jupyter must not rewrite the file (clean diffs)."""
    import jupytext

    for path in NOTEBOOKS:
        text = path.read_text()
        assert jupytext.writes(jupytext.reads(text, "py:percent"), "py:percent") == text, \
            f"{path.name}: run `jupytext --to py:percent {path.name}` (or save it in Jupyter)"


def test_jupyterlab_opens_py_notebooks_as_notebooks():
    """notebooks/.jupyter (JUPYTER_CONFIG_PATH, see README) makes a click open a .py as a notebook."""
    overrides = NOTEBOOK_DIR / ".jupyter" / "labconfig" / "default_setting_overrides.json"
    viewers = json.loads(overrides.read_text())["@jupyterlab/docmanager-extension:plugin"]
    assert viewers["defaultViewers"]["python"] == "Jupytext Notebook"


def test_every_notebook_has_a_short_mode():
    for path in NOTEBOOKS:
        assert "FLEXJOINT_NOTEBOOK_SHORT" in path.read_text(), path.name
