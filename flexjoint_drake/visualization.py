"""Pictures of Drake diagrams: Drake's Graphviz description rendered in-process.

:func:`render_diagram` lays out ``System.GetGraphvizString()`` with the pip
package ``pygraphviz`` (its wheels bundle Graphviz, so no system ``dot`` binary
is needed; it comes with the ``notebook`` and ``test`` extras).
:func:`show_diagram` is the notebook entry point: it returns an IPython SVG
display object scaled to the cell's width, or, when pygraphviz is missing, the
DOT source text with a warning that says what to install.

Example::

    from flexjoint_drake import build_kwan_yeung_diagram
    from flexjoint_drake.visualization import show_diagram
    show_diagram(build_kwan_yeung_diagram().diagram)   # last line of a notebook cell
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Mapping

__all__ = ["RendererUnavailable", "diagram_dot", "render_diagram", "diagram_svg",
           "save_diagram", "show_diagram"]

#: Drake's class name of the systems that ``LogVectorOutput`` adds.
LOGGER_CLASS = "VectorLogSink"

_INSTALL_HINT = ("install pygraphviz (pip install 'flexjoint_drake[notebook]', or "
                 "pip install 'pygraphviz>=2.0', whose wheels bundle Graphviz)")
# Drake titles a Python system with its module path and scalar type:
# "flexjoint_drake.plant.FlexibleJointPlant_[float]" -> "FlexibleJointPlant".
_PYTHON_CLASS_TITLE = re.compile(r"<B>(?:\w+\.)+(\w+?)_?\[\w+\]</B>")
# The Graphviz library bundled in the pygraphviz wheel reads the system's
# fontconfig files; an older fontconfig warns about newer elements there.
_HARMLESS_STDERR = ("Fontconfig warning",)


class RendererUnavailable(ImportError):
    """pygraphviz is not installed; the message says how to install it."""


def diagram_dot(system, max_depth: int | None = 1,
                options: Mapping[str, str] | None = None) -> str:
    """Drake's Graphviz (DOT) description of ``system``.

    Parameters
    ----------
    system : pydrake.systems.framework.System
        Usually a built Diagram.
    max_depth : int, optional
        Depth of nested diagrams to expand (0: one block; None: all).
    options : dict of str, optional
        Drake's Graphviz options, e.g. ``{"plant/split": "I/O"}`` draws the
        subsystem named ``plant`` as two nodes (inputs, outputs), which
        straightens the picture of a feedback loop.
    """
    return system.GetGraphvizString(max_depth=max_depth, options=dict(options or {}))


def _graph(dot: str, hide_loggers: bool, short_names: bool):
    try:
        import pygraphviz
    except ImportError as exc:
        raise RendererUnavailable(f"rendering a diagram needs pygraphviz: {_INSTALL_HINT}") from exc
    if short_names:
        dot = _PYTHON_CLASS_TITLE.sub(r"<B>\1</B>", dot)
    graph = pygraphviz.AGraph(string=dot)
    if hide_loggers:
        for node in list(graph.nodes()):
            if LOGGER_CLASS in (node.attr.get("label") or ""):
                graph.delete_node(node)  # its edges go with it
    return graph


@contextlib.contextmanager
def _graphviz_messages():
    """Collect what Graphviz writes to the C-level stderr; re-issue it as warnings.

    In-process Graphviz prints its messages on file descriptor 2, where Python
    cannot catch them (in Jupyter they would land in the cell's output).
    """
    fd = 2  # C's stderr (in Jupyter, sys.stderr.fileno() is another descriptor)
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode("utf-8", "replace")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith(_HARMLESS_STDERR)]
    if lines:
        warnings.warn("Graphviz: " + "\n".join(lines), RuntimeWarning, stacklevel=3)


def render_diagram(system, fmt: str = "svg", max_depth: int | None = 1,
                   options: Mapping[str, str] | None = None, hide_loggers: bool = False,
                   short_names: bool = True) -> bytes:
    """``system``'s diagram laid out by Graphviz ``dot``, as file contents.

    Parameters
    ----------
    system : pydrake.systems.framework.System
        The diagram (or any system) to draw.
    fmt : str
        A Graphviz output format: ``"svg"``, ``"png"``, ``"pdf"``, ...
    max_depth, options
        As for :func:`diagram_dot`.
    hide_loggers : bool
        Leave out the ``VectorLogSink`` systems (and their wires) that
        ``LogVectorOutput`` added, so the picture shows the control loop only.
    short_names : bool
        Title Python systems by class name (``FlexibleJointPlant``) instead of
        Drake's ``flexjoint_drake.plant.FlexibleJointPlant_[float]``.

    Returns
    -------
    bytes
        The rendered file.

    Raises
    ------
    RendererUnavailable
        When pygraphviz is not installed.
    """
    graph = _graph(diagram_dot(system, max_depth, options), hide_loggers, short_names)
    with _graphviz_messages():
        return graph.draw(format=fmt, prog="dot")


def diagram_svg(system, max_depth: int | None = 1, options: Mapping[str, str] | None = None,
                hide_loggers: bool = False, short_names: bool = True) -> str:
    """:func:`render_diagram` as SVG text (Graphviz's own size, in points)."""
    return render_diagram(system, "svg", max_depth, options, hide_loggers,
                          short_names).decode("utf-8")


def save_diagram(system, path, max_depth: int | None = 1,
                 options: Mapping[str, str] | None = None, hide_loggers: bool = False,
                 short_names: bool = True) -> Path:
    """Write the picture to ``path``; its suffix (``.svg``, ``.png``, ``.pdf``) picks the format."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if not fmt:
        raise ValueError(f"{path}: give a file suffix (.svg, .png, .pdf) to choose the format")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(render_diagram(system, fmt, max_depth, options, hide_loggers, short_names))
    return path


def _fit_width(svg: str) -> str:
    """Replace the root's fixed width and height by width="100%" (the viewBox keeps the shape)."""
    match = re.search(r"<svg\b[^>]*>", svg)
    if match is None or "viewBox" not in match.group(0):
        return svg
    tag = re.sub(r'\s(?:width|height)="[^"]*"', "", match.group(0))
    return svg[:match.start()] + tag.replace("<svg", '<svg width="100%"', 1) + svg[match.end():]


def show_diagram(system, max_depth: int | None = 1, options: Mapping[str, str] | None = None,
                 hide_loggers: bool = False, short_names: bool = True, fit_width: bool = True):
    """The diagram as a notebook picture (``IPython.display.SVG``).

    With ``fit_width`` the picture is scaled to the width of the output cell
    (a wide diagram is otherwise shown at its full size, with a scroll bar).
    Without pygraphviz, warns and returns the DOT source instead
    (``IPython.display.Code``), so a notebook still runs.
    """
    from IPython.display import SVG, Code

    try:
        svg = diagram_svg(system, max_depth, options, hide_loggers, short_names)
    except RendererUnavailable as exc:
        warnings.warn(f"{exc}; showing the Graphviz source instead", stacklevel=2)
        return Code(diagram_dot(system, max_depth, options), language="dot")
    return SVG(data=_fit_width(svg) if fit_width else svg)
