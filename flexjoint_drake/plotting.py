"""Figures of one run: the paper's Fig. 1 panels with V(t) and theta_hat(t); n-joint runs.

The helpers here are shared by the one-link and the n-link figures:

* :func:`clip_spikes`: a start-up spike (the on-surface start's torque, motor angle and
  V') does not set the
  axis; the axis stays on the body of the signal and a triangle on its edge marks the
  clipped peak, its value and time in the legend;
* :func:`draw_signal`: a signal logged more densely than a panel has pixel columns (the
  ideal sgn switching logged at every step) is drawn as its min/max band per bin with the
  bin mean; a sgn run logged more coarsely than it steps (:func:`sign_sampling`) records
  u and sigma at every step too, and they are drawn as their min/max band per log
  interval with its mean (:func:`chatter_of`); one without that record (a diagram built
  without it) is drawn as dots, with a note saying that they are samples, not the range;
* :func:`draw_lyapunov`: V on a log axis, or V - V(0) when V spans less than a decade
  (a log axis would label it 1.1625x10^-7, 1.1630x10^-7, ...).
"""

from __future__ import annotations

import os
import sys
import textwrap
import traceback
from pathlib import Path

# No backend is forced here: matplotlib falls back to Agg on a machine without a
# display, honours MPLBACKEND, and keeps Jupyter's inline backend in notebooks.
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import is_color_like

__all__ = ["plot_run", "plot_runs", "plot_arm_run", "clip_spikes", "clipped_legend", "draw_signal",
           "draw_lyapunov", "sign_sampling", "chatter_of", "top_title", "wrap_lines",
           "BAND_BINS", "save_figures", "tight_layout"]

#: Bins of a min/max band across a panel: about one per pixel column (the panels of these
#: figures are 400-700 pixels wide). A signal with more than 4 samples a bin is banded.
BAND_BINS = 500
#: Fraction of the samples in each tail left out of a signal's body: a start-up spike is
#: shorter than 2 % of the run (the on-surface start's torque over 10 s: 12 of 1001 samples).
SPIKE_TAIL = 0.02
#: A side of the axis is clipped when the signal sticks out past its body by more than
#: SPIKE_HEIGHT body heights (drawn whole, the body would fill less than half the axis);
#: the axis then ends SPIKE_MARGIN body heights past the values kept.
SPIKE_HEIGHT = 1.0
SPIKE_MARGIN = 0.25
#: Passes that trim the spike off the body: a spike longer than SPIKE_TAIL of the run
#: (the on-surface start's torque over 5 s: 12 of 501 samples) is in the first pass's
#: quantiles, so its outer part is trimmed and the body measured again, until nothing
#: sticks out (an exponential decay needs a pass per halving of its excess).
SPIKE_PASSES = 10
#: gid of the mark (a triangle on the axis edge) of a clipped peak.
CLIPPED_PEAK = "clipped_peak"
#: gid of the boundary-layer band |sigma| <= delta.
BOUNDARY_LAYER = "boundary_layer"
#: Dashes of the desired trajectory q1d, drawn over q1 (longer than matplotlib's "--").
Q1D_DASHES = (0, (4, 3))


def tight_layout(fig, *, rect=None, **kwargs) -> None:
    """``fig.tight_layout(rect=rect, **kwargs)`` at half its cost, then no layout engine left
    on ``fig``.

    ``Figure.tight_layout(rect=...)`` measures every Axes' decorations (ticks, labels,
    titles: most of a study figure's layout time) twice, at the same positions, so both
    passes measure the same extents; the second only fits the result into ``rect``. Here
    the layout without ``rect`` is measured once and fitted into ``rect`` as that second
    pass does (same margins, same absolute gaps between the panels: see :func:`_fit_into`;
    equal to matplotlib's own to rounding, tests/test_plotting.py).

    ``Figure.tight_layout`` also leaves a placeholder engine behind, and ``savefig`` then
    draws the whole figure once more (with rendering off) before drawing it for the file:
    every tick and text laid out again, ~40 % of a study figure's save (measured). A figure
    laid out here and changed afterwards needs this called again.
    """
    fig.tight_layout(**kwargs)
    fig.set_layout_engine(None)
    if rect is not None:
        _fit_into(fig, rect)


def _fit_into(fig, rect) -> None:
    """Fit ``fig``'s tight subplot parameters into ``rect`` = (left, bottom, right, top),
    as matplotlib's second tight-layout pass does: each margin grows by ``rect``'s offset
    from the figure's edge (``None``: unchanged), and wspace and hspace (fractions of the
    Axes' mean width and height) are rescaled so that the gaps between the Axes stay the
    same in figure units."""
    p = fig.subplotpars
    rows, cols = _grid_shape(fig)
    left, bottom, right, top = rect
    new = {"left": p.left + (left or 0.0), "bottom": p.bottom + (bottom or 0.0),
           "right": p.right - (0.0 if right is None else 1.0 - right),
           "top": p.top - (0.0 if top is None else 1.0 - top)}
    if cols > 1:                # the gap in figure units, then as a fraction again
        gap = p.wspace * (p.right - p.left) / (cols + p.wspace * (cols - 1))
        width = (new["right"] - new["left"] - gap * (cols - 1)) / cols
        new["wspace"] = gap / width
    if rows > 1:
        gap = p.hspace * (p.top - p.bottom) / (rows + p.hspace * (rows - 1))
        height = (new["top"] - new["bottom"] - gap * (rows - 1)) / rows
        new["hspace"] = gap / height
    fig.subplots_adjust(**new)


def _grid_shape(fig) -> tuple[int, int]:
    """(rows, columns) of the largest grid among ``fig``'s subplots, as tight_layout uses."""
    specs = [ax.get_subplotspec() for ax in fig.axes]
    grids = [ss.get_gridspec() for ss in specs if ss is not None]
    return (max((g.nrows for g in grids), default=1), max((g.ncols for g in grids), default=1))


def _in_jupyter_kernel() -> bool:
    """Whether this process is a Jupyter (IPython ZMQ) kernel: ipykernel merely imported
    (e.g. by a notebook runner) does not count."""
    ipython = sys.modules.get("IPython")
    shell = ipython.get_ipython() if ipython is not None else None
    return shell is not None and type(shell).__name__ == "ZMQInteractiveShell"


def save_figures(jobs, out, *, dpi: int = 100, parallel: bool = True) -> list[str]:
    """Draw and write figures: ``jobs`` = [(file name, make), ...], ``make()`` returning a
    Figure, saved as ``out / name`` at ``dpi`` and closed. Returns the names, in order.

    matplotlib draws in Python, one artist at a time (a 24-panel figure takes ~2 s, mostly
    ticks and text), so with ``parallel`` the first job (give the largest first) is drawn
    in a forked child process while this one draws the rest: on two cores the figures of a
    study take about the time of the largest. Only where forking is safe and useful: a
    POSIX ``os.fork``, more than one core, and not inside a Jupyter kernel (whose threads
    and sockets a child would inherit); elsewhere, and with ``parallel=False``, one by one
    here. A child that fails (its traceback is printed) leaves its figure to be drawn here
    after all, so no figure is lost to the fork.
    """
    out = Path(out)

    def draw(name, make):
        fig = make()
        try:
            fig.savefig(out / name, dpi=dpi)
        finally:
            plt.close(fig)

    jobs = list(jobs)
    fork = (parallel and len(jobs) > 1 and hasattr(os, "fork") and (os.cpu_count() or 1) > 1
            and not _in_jupyter_kernel())
    child = None
    if fork:
        sys.stdout.flush()
        sys.stderr.flush()
        child = os.fork()
        if child == 0:          # the child: the first figure, then leave without cleanup
            code = 1
            try:
                draw(*jobs[0])
                code = 0
            except BaseException:   # noqa: BLE001 - reported; the parent draws it instead
                traceback.print_exc()
            finally:
                sys.stderr.flush()
                os._exit(code)
    try:
        for job in jobs[1:] if child else jobs:
            draw(*job)
    finally:
        if child:
            code = _wait_child(child, FIGURE_TIMEOUT)
    if child and code != 0:
        why = (f"took more than {FIGURE_TIMEOUT:g} s (stopped)" if code is None
               else "failed")
        print(f"drawing {jobs[0][0]} in a child process {why}; drawn here", file=sys.stderr)
        draw(*jobs[0])
    return [name for name, _ in jobs]


#: Seconds a figure's child process may take (:func:`save_figures`) before it is stopped and
#: its figure drawn in the parent instead: far above the ~2 s a study figure takes, so
#: only a child that hangs (e.g. on a lock held by another thread when it was forked).
FIGURE_TIMEOUT = 300.0


def _wait_child(pid: int, timeout: float):
    """The exit code of child ``pid``, or None if it ran past ``timeout`` seconds (then it
    is killed and reaped)."""
    import signal
    import time
    end = time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.monotonic() > end:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return None
        time.sleep(0.005)


def wrap_lines(fig, text: str, fontsize: float, share: float = 0.9) -> str:
    """Each line of ``text`` wrapped to ``share`` of the width of ``fig`` (a longer line
    is cut off at the figure's edges)."""
    # a character of DejaVu Sans is on average 0.55 em wide
    width = int(share * fig.get_figwidth() * 72.0 / (0.55 * fontsize))
    return "\n".join(textwrap.fill(line, width) for line in text.split("\n"))


def top_title(fig, text: str, fontsize: float = 11.0):
    """``fig.suptitle`` of ``text``, wrapped to the figure's width (:func:`wrap_lines`),
    0.1 inch below the figure's top: ``tight_layout`` makes room for a title as if it
    were at the top; at its default place, 2 % of the height down (0.3 inch on a 16-inch
    figure), it runs into the panels' titles."""
    return fig.suptitle(wrap_lines(fig, text, fontsize), fontsize=fontsize,
                        y=1.0 - 0.1 / fig.get_figheight())


def _mark_reaching(axes, time, color):
    """A dotted vertical at the reaching time ``time`` (None or NaN: not reached) on ``axes``."""
    if time is not None and np.isfinite(time):
        for ax in axes:
            ax.axvline(time, color=color, lw=0.8, ls=":", alpha=0.8)


def sign_sampling(res):
    """(fixed step h [s], log period [s]) of a sgn-switching run logged more coarsely than
    it steps, else None.

    Such a run's torque and sigma switch at every step; samples every log period are
    aliased draws of that chattering (often phase-locked to one side), not its range: the
    run also records them at every step (:func:`chatter_of`), unless built without it.
    """
    config = getattr(res, "config", None)
    switching = getattr(getattr(config, "gains", None), "switching", "sat")
    if switching != "sign":
        return None
    from .config import chatter_step_of
    h = chatter_step_of(config.simulation, switching)
    return None if h is None else (h, config.simulation.log_period)


def chatter_of(res, name: str):
    """(line, band) of signal ``name`` of ``res``: a sgn run's per-log-interval mean and
    (min, max) of its every-step record (:func:`~flexjoint_drake.results.chatter_band`:
    u and sigma), else (the logged signal, None)."""
    if f"{name}_min" in res.signals:
        return res[f"{name}_mean"], (res[f"{name}_min"], res[f"{name}_max"])
    return res[name], None


def _extent(t, line, band):
    """(t, x) covering what is drawn of a signal: its band's min and max, else its line
    (for :func:`clip_spikes` and the axis limits)."""
    if band is None:
        return t, line
    return np.concatenate([t, t]), np.concatenate([band[0], band[1]])


def _sign_note(res, label: str = "") -> str:
    """The figure's note on a run :func:`sign_sampling` finds logged more coarsely than it steps."""
    h, period = sign_sampling(res)
    head = (f"{label + ': ' if label else ''}sgn switching chatters on the surface at the "
            f"{1e3 * h:g} ms step; ")
    if chatter_of(res, "u")[1] is not None:
        return head + (f"shaded: min-max of u and sigma over each {1e3 * period:g} ms log "
                       "interval, line: their mean")
    return head + (f"the dots of u and sigma are samples every {1e3 * period:g} ms, not "
                   f"their range (--log-period {h:g} draws it)")


def _binned(t, x, bins: int):
    """(bin centre, min, max, mean) of x over ``bins`` equal bins of t (t sorted; NaN ignored)."""
    edges = np.linspace(t[0], t[-1], bins + 1)
    starts = np.unique(np.searchsorted(t, edges[:-1], side="left"))
    starts = starts[starts < len(t)]
    finite = np.isfinite(x)
    count = np.add.reduceat(finite.astype(float), starts)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.add.reduceat(np.where(finite, x, 0.0), starts) / count
    lo, hi = np.fmin.reduceat(x, starts), np.fmax.reduceat(x, starts)
    centre = 0.5 * (t[starts] + t[np.r_[starts[1:] - 1, len(t) - 1]])
    return centre, lo, hi, np.where(count > 0, mean, np.nan)


def _banded(t) -> bool:
    """Whether :func:`draw_signal` draws signals over ``t`` as bands (> 4 samples a bin)."""
    return len(t) > 4 * BAND_BINS


def draw_signal(ax, t, x, *, color, ls="-", lw=1.5, label=None, dots: bool = False,
                band=None) -> None:
    """Draw x(t) on ``ax``: a line, dots (``dots``), the line over a shaded ``band`` (lo, hi)
    (a sgn run's chattering per log interval, :func:`chatter_of`), or, when it has more
    than 4 samples per bin of :data:`BAND_BINS`, its min/max band per bin with the bin
    mean as the line (the mean of a chattering torque is its equivalent control)."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    if band is not None:
        ax.fill_between(t, band[0], band[1], color=color, alpha=0.3, lw=0)
        ax.plot(t, x, color=color, ls=ls, lw=lw, label=label)
    elif dots:
        ax.plot(t, x, ".", color=color, ms=2.5, label=label)
    elif not _banded(t):
        ax.plot(t, x, color=color, ls=ls, lw=lw, label=label)
    else:
        centre, lo, hi, mean = _binned(t, x, BAND_BINS)
        ax.fill_between(centre, lo, hi, color=color, alpha=0.3, lw=0)
        ax.plot(centre, mean, color=color, ls=ls, lw=lw, label=label)


def clip_spikes(ax, series, unit: str = "") -> list:
    """Keep the y axis of ``ax`` on the body of the drawn signals; mark each clipped peak.

    ``series``: (t, x, color, name) for each signal drawn (x (T,) or (T, n), column j
    named joint j + 1; ``color`` one, or one per column). The body is the range between
    the :data:`SPIKE_TAIL` and 1 - SPIKE_TAIL quantiles of all their values (measured
    again without the values that stick out, :data:`SPIKE_PASSES`). Values beyond it by
    more than :data:`SPIKE_HEIGHT` body heights are a spike: the axis ends
    :data:`SPIKE_MARGIN` body heights past the other values on that side, and a triangle
    on the axis edge at the time of each series' clipped peak (gid :data:`CLIPPED_PEAK`),
    pointing off the axis, is labelled with the peak's value and time for the panel's
    legend. A side without a spike keeps the data's extreme. Returns the triangles (none
    when nothing is clipped).
    """
    values = np.concatenate([np.ravel(np.asarray(x, float)) for _, x, _, _ in series])
    values = values[np.isfinite(values)]
    if not len(values):
        return []
    body = values
    for _ in range(SPIKE_PASSES):  # a spike's tail in the quantiles widens the body: trim
        lo, hi = np.quantile(body, [SPIKE_TAIL, 1.0 - SPIKE_TAIL])
        height = max(hi - lo, 1e-6 * float(np.max(np.abs(body))))  # 1e-6: a constant body
        if height == 0.0:
            return []
        spike_top, spike_bottom = hi + SPIKE_HEIGHT * height, lo - SPIKE_HEIGHT * height
        inside = (body <= spike_top) & (body >= spike_bottom)
        if inside.all():
            break
        body = body[inside]
    clip_top, clip_bottom = values.max() > spike_top, values.min() < spike_bottom
    if not (clip_top or clip_bottom):
        return []
    top = body.max() + SPIKE_MARGIN * height if clip_top else values.max()
    bottom = body.min() - SPIKE_MARGIN * height if clip_bottom else values.min()
    pad = 0.05 * (top - bottom)  # matplotlib's own margin, on a side not clipped
    ax.set_ylim(bottom - (0.0 if clip_bottom else pad), top + (0.0 if clip_top else pad))
    marks = []
    for side, clipped, edge, marker in ((1.0, clip_top, top, "^"),
                                        (-1.0, clip_bottom, bottom, "v")):
        if not clipped:
            continue
        for t, x, color, name in series:
            x = np.asarray(x, float).reshape(len(t), -1)
            i, j = divmod(int(np.argmax(np.where(np.isfinite(x), side * x, -np.inf))), x.shape[1])
            if not side * x[i, j] > side * edge:
                continue
            joint = f" (joint {j + 1})" if x.shape[1] > 1 else ""
            mark, = ax.plot([t[i]], [edge], marker=marker, ms=9, ls="none",
                            color=color if is_color_like(color) else color[j],
                            clip_on=False, zorder=5,
                            label=f"{name + ': ' if name else ''}off scale, peak "
                                  f"{x[i, j]:.3g}{unit}{joint} at t = {t[i]:.3g} s")
            mark.set_gid(CLIPPED_PEAK)
            mark.clipped_peak = (name, float(x[i, j]), float(t[i]))   # for clipped_legend
            marks.append(mark)
    return marks


def clipped_legend(ax, marks, unit: str = "", **legend_kw):
    """A legend of :func:`clip_spikes`' ``marks`` with one entry per signal (its peaks above
    and below, and by when they occur) rather than one per triangle: for panels where
    several signals are clipped at once. Returns the legend."""
    from matplotlib.lines import Line2D
    groups: dict = {}
    for mark in marks:
        name, value, t = mark.clipped_peak
        groups.setdefault(name, []).append((mark, value, t))
    handles = []
    for name, items in groups.items():
        peaks = " / ".join(f"{v:.3g}" for _, v, _ in items)
        first = items[0][0]
        handles.append(Line2D([], [], marker=first.get_marker(), color=first.get_color(),
                              ls="none", ms=7,
                              label=f"{name + ': ' if name else ''}off scale, peak"
                                    f"{'s' * (len(items) > 1)} {peaks}{unit} "
                                    f"(t <= {max(t for *_, t in items):.2g} s)"))
    legend_kw.setdefault("fontsize", 7)
    return ax.legend(handles=handles, **legend_kw)


def draw_lyapunov(ax, series, unit: str = "", floor: float = 1e-300) -> bool:
    """V of each (t, V, color, label) on ``ax``: on a log axis (values below ``floor``
    drawn at it), or, when all of them together span less than a decade (no decade tick
    on a log axis), as V(t) - V(0) with V(0) in the label. Returns whether relative."""
    positive = np.concatenate([v[np.isfinite(v) & (v > 0)] for _, v, _, _ in series])
    relative = len(positive) > 0 and positive.max() < 10.0 * positive.min()
    suffix = f" [{unit}]" if unit else ""
    for t, V, color, label in series:
        if relative:
            draw_signal(ax, t, V - V[0], color=color,
                        label=f"{label + ', ' if label else ''}V(0) = {V[0]:.6g} {unit}".rstrip())
        else:
            draw_signal(ax, t, np.maximum(V, floor), color=color, label=label or None)
    if relative:
        ax.set_ylabel("V(t) - V(0)" + suffix)
    else:
        ax.set_yscale("log")
        ax.set_ylabel("V (log scale)" + suffix)
    return relative


def plot_runs(results, path=None, title="Kwan & Yeung (1993), Fig. 1: one-link flexible joint"):
    """Fig. 1 panels (q1 with q1d, q2, e1, u, sigma) plus V, V' and theta_hat.

    ``results`` is a list of :class:`Result`, drawn over each other (labelled by name);
    q1d (the first run's) is drawn dashed on top. Dotted vertical lines mark the reaching
    time. The axes of q2, u and V' (where an on-surface start spikes) are kept on the body
    of the signals (:func:`clip_spikes`); sigma
    is on a symmetric log axis, linear inside the boundary layer, when it starts far
    outside it; the layer |sigma| <= delta is shaded for ``sat`` switching only (sgn has
    none). Saves a PNG to ``path`` when given; returns the figure.
    """
    fig, axes = plt.subplots(4, 2, figsize=(11, 11), sharex=True)
    ax = axes.ravel()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    torques, motors, rates, lyapunov, notes = [], [], [], [], []
    for i, res in enumerate(results):
        c = colors[i % len(colors)]
        t, lab = res.t, res.name
        (u, u_band), (sigma, sigma_band) = chatter_of(res, "u"), chatter_of(res, "sigma")
        coarse = sign_sampling(res) is not None
        dots = coarse and u_band is None
        if coarse:
            notes.append(_sign_note(res, lab if len(results) > 1 else ""))
        draw_signal(ax[0], t, res["q1"], color=c, label=f"q1 ({lab})")
        draw_signal(ax[1], t, res["q2"], color=c, label=lab)
        draw_signal(ax[2], t, res["e1"], color=c, label=lab)
        draw_signal(ax[3], t, u, color=c, label=lab, dots=dots, band=u_band)
        draw_signal(ax[4], t, sigma, color=c, label=lab, dots=dots, band=sigma_band)
        name = lab if len(results) > 1 else ""
        torques.append((*_extent(t, u, u_band), c, name))
        motors.append((t, res["q2"], c, name))
        rates += [(t, res["V_dot"], c, f"V' ({lab})" if name else "V'"),
                  (t, res["r_eta"], c, f"r eta ({lab})" if name else "r eta")]
        lyapunov.append((t, res["V"], c, lab))
        draw_signal(ax[6], t, res["V_dot"], color=c, label=f"V' ({lab})")
        draw_signal(ax[6], t, res["r_eta"], color=c, ls="--", lw=0.8, label=f"r eta ({lab})")
        for j in (1, 2):
            draw_signal(ax[7], t, res[f"theta_hat_{j}"], color=c, ls="-" if j == 1 else "-.",
                        label=f"theta_hat_{j} ({lab})")
        _mark_reaching(ax, res.reaching_time, c)
    res0 = results[0]
    exponential = res0.config.trajectory.kind == "exponential"
    ax[0].plot(res0.t, res0["q1d"], color="k", ls=Q1D_DASHES, lw=1.2, zorder=3,
               label="q1d = 1 - exp(-t)" if exponential else "q1d")
    for j, val in enumerate(res0.config.plant.theta):
        ax[7].axhline(val, color="k", lw=0.8, ls=":" if j else "--",
                      label=f"true theta_{j + 1} = {val:.3g}")
    sigma_title = _sigma_axis(ax[4], results)
    relative = draw_lyapunov(ax[5], lyapunov, unit="rad^2", floor=1e-12)
    for a, series, unit in ((ax[1], motors, " rad"), (ax[3], torques, " N m"),
                            (ax[6], rates, " rad^2/s")):
        clip_spikes(a, series, unit)
    labels = [("link angle q1 and desired q1d", "q1, q1d [rad]"), ("motor angle q2", "q2 [rad]"),
              ("tracking error e1 = q1 - q1d", "e1 [rad]"), ("control torque u", "u [N m]"),
              (sigma_title, "sigma [rad/s]"),
              ("Lyapunov function V (2.9a)" + (", change from t = 0" if relative else ""), None),
              ("V' and its boundary-layer term r eta", "V', r eta [rad^2/s]"),
              ("estimates theta_hat = [I/k, MgL/k]", "I/k [s^2], MgL/k [rad]")]
    for a, (ttl, ylab) in zip(ax, labels):
        a.set_title(ttl, fontsize=10)
        if ylab:
            a.set_ylabel(ylab)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="best")
    for a in axes[-1]:
        a.set_xlabel("time t [s]")
    banded = any(_banded(r.t) for r in results)
    top_title(fig, title + "\n(dotted verticals: reaching time, first |sigma| <= delta"
              + ("; shaded: min-max of the samples in each bin, line: their mean"
                 if banded else "") + ")" + "".join("\n" + note for note in notes))
    tight_layout(fig)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


def _sigma_axis(ax, results) -> str:
    """Shade the boundary layer of the first ``sat`` run (none for sgn); make the sigma
    axis symmetric-log, linear within |sigma| <= delta, when sigma goes beyond 20 delta
    (the layer would be a hairline). Returns the panel's title."""
    layer = next((r.config.gains.delta for r in results if r.config.gains.switching == "sat"),
                 None)
    if layer is not None:
        band = ax.axhspan(-layer, layer, color="0.85", zorder=0,
                          label=f"boundary layer |sigma| <= {layer:g} rad/s")
        band.set_gid(BOUNDARY_LAYER)
    scale = layer if layer is not None else results[0].config.gains.delta
    sigma = np.concatenate([np.ravel(_extent(r.t, *chatter_of(r, "sigma"))[1]) for r in results])
    sigma = sigma[np.isfinite(sigma)]
    title = "sliding variable sigma" + ("" if layer is not None else " (sgn switching: no layer)")
    if len(sigma) and np.max(np.abs(sigma)) > 20.0 * scale:
        ax.set_yscale("symlog", linthresh=scale, linscale=1.0)
        # 2: 0.3 decade of margin beyond the data, at least the layer on each side
        ax.set_ylim(-2.0 * max(-sigma.min(), scale), 2.0 * max(sigma.max(), scale))
        title += f"\nsymmetric log axis, linear for |sigma| <= {scale:g}"
    return title


def plot_run(result, path=None, **kwargs):
    """:func:`plot_runs` for a single result."""
    return plot_runs([result], path=path, **kwargs)


def plot_arm_run(res, path=None, title: str = "", axes=None):
    """An n-joint run: q1 against q1d, e1, u and sigma per joint, and V. Returns the figure.

    One legend, above the top panel, names the joints (the colours of every panel) and
    the line styles of q1 and q1d. Dotted verticals mark each joint's reaching time (the
    arm's is the last). The torque axis is kept on the body of the signal
    (:func:`clip_spikes`); V spanning less than a decade is drawn as V - V(0)
    (:func:`draw_lyapunov`). ``res`` is a :class:`~flexjoint_drake.results.Result`; saves
    a PNG to ``path`` when given.
    """
    from matplotlib.lines import Line2D
    n = res.n
    if axes is None:
        fig, axes = plt.subplots(5, 1, figsize=(9, 10), sharex=True)
    else:
        fig = axes[0].figure
    as_joints = lambda x: np.reshape(x, (len(res.t), n))  # noqa: E731  (one joint: (T,) -> (T, 1))
    q1, q1d, e1 = as_joints(res["q1"]), as_joints(res["q1d"]), as_joints(res["e1"])
    (u, u_band), (sigma, sigma_band) = chatter_of(res, "u"), chatter_of(res, "sigma")
    u, sigma = as_joints(u), as_joints(sigma)
    bands = {k: None if b is None else tuple(as_joints(x) for x in b)
             for k, b in (("u", u_band), ("sigma", sigma_band))}
    coarse = sign_sampling(res) is not None
    dots = coarse and u_band is None
    joint = lambda b, i: None if b is None else (b[0][:, i], b[1][:, i])  # noqa: E731
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    times = res.reaching_times if res.reaching_times is not None else [res.reaching_time] * n
    for i in range(n):
        c = colors[i % len(colors)]
        draw_signal(axes[0], res.t, q1[:, i], color=c)
        axes[0].plot(res.t, q1d[:, i], color=c, ls=Q1D_DASHES, lw=1)
        draw_signal(axes[1], res.t, e1[:, i], color=c)
        draw_signal(axes[2], res.t, u[:, i], color=c, dots=dots, band=joint(bands["u"], i))
        draw_signal(axes[3], res.t, sigma[:, i], color=c, dots=dots,
                    band=joint(bands["sigma"], i))
        _mark_reaching(axes, times[i], c)
    clip_spikes(axes[2], [(*_extent(res.t, u, bands["u"]), [colors[i % len(colors)] for i in range(n)],
                           "")], " N m")
    draw_lyapunov(axes[4], [(res.t, res["V"], colors[0], "")])
    for ax, lab in zip(axes[:4], ("q1, q1d [rad]", "e1 [rad]", "u [N m]", "sigma [rad/s]")):
        ax.set_ylabel(lab)
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[2:]:
        if ax.get_legend_handles_labels()[0]:  # clipped peaks (u), V(0) (V)
            ax.legend(loc="best", fontsize=7)
    handles = [Line2D([], [], color=colors[i % len(colors)], label=f"joint {i + 1}")
               for i in range(n)]
    handles += [Line2D([], [], color="0.4", label="q1 (solid)"),
                Line2D([], [], color="0.4", ls=Q1D_DASHES, lw=1, label="q1d (dashed)"),
                Line2D([], [], color="0.4", ls=":", lw=0.8, label="reaching time")]
    ncol = max(5, -(-len(handles) // 2))  # at most two rows above the top panel
    axes[0].legend(handles=handles, loc="lower left", bbox_to_anchor=(0.0, 1.02), ncol=ncol,
                   fontsize=8, borderaxespad=0.0, frameon=False)
    axes[-1].set_xlabel("t [s]")
    lines = [title] if title else []
    if coarse:
        lines.append(_sign_note(res))
    if lines:
        top_title(fig, "\n".join(lines))
    tight_layout(fig)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
    return fig
