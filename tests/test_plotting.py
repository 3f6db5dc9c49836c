"""The run figures read at a glance: spikes clipped and marked, sgn switching drawn honestly,
Fig. 1's q1d, sigma axis and units, n-link legends and V axis, Fig. 2's panels.

Real runs where the issue saw the fault (the on-surface starts, sgn switching); synthetic
:class:`~flexjoint_drake.results.Result` objects where only the drawing logic is tested.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from conftest import sign_surface_config
from matplotlib.collections import PolyCollection

from flexjoint_drake import InitialState, KwanYeungConfig, SimulationOptions, simulate
from flexjoint_drake.plotting import (BAND_BINS, BOUNDARY_LAYER, CLIPPED_PEAK, clip_spikes,
                                      plot_arm_run, plot_runs, sign_sampling)
from flexjoint_drake.results import Result
from flexjoint_drake.simulation import SIGN_FIXED_STEP
from flexjoint_drake.spong import SpongConfig, plot_fig2


def _marks(ax):
    return [line for line in ax.get_lines() if line.get_gid() == CLIPPED_PEAK]


def _torque_axis(fig):
    return next(ax for ax in fig.axes if ax.get_ylabel() == "u [N m]")


def _sigma_axis(fig):
    return next(ax for ax in fig.axes if ax.get_ylabel() == "sigma [rad/s]")


def test_fig1_torque_axis_on_the_body_and_the_spike_marked(paper_run, surface_run, tmp_path):
    """Fig. 1 (the paper's run and the on-surface start): the on-surface start's -190 N m
    at t = 0 is off the axis, marked with its value and time; the zero start's own dip
    (-4 N m at 0.07 s, part of the body) stays in view."""
    assert surface_run["u"].min() < -150.0 < -10.0 < paper_run["u"].min()  # the case drawn
    fig = plot_runs([paper_run, surface_run], tmp_path / "fig1.png")
    ax = _torque_axis(fig)
    bottom, top = ax.get_ylim()
    # the zero start's torque lies in [-4.3, 14.6] N m: the axis holds it; its bottom,
    # measured -16.0 N m, is the lowest value kept (the spike's tail within one body height,
    # 13 N m, of the body) less a quarter body height, not -190
    assert -17.0 < bottom < paper_run["u"].min() and top > paper_run["u"].max()
    marks = _marks(ax)
    assert len(marks) == 1 and marks[0].get_ydata()[0] == bottom  # on the lower edge
    label = marks[0].get_label()
    assert "on_surface" in label and "-190 N m" in label and "t = 0 s" in label
    assert label in [t.get_text() for t in ax.get_legend().get_texts()]
    assert (tmp_path / "fig1.png").stat().st_size > 50_000  # a real 1210 x 1210 picture
    plt.close(fig)


def test_fig1_q1d_on_top_sigma_layer_visible_and_units(paper_run, surface_run):
    fig = plot_runs([paper_run, surface_run])
    q1_ax = fig.axes[0]
    q1d = next(line for line in q1_ax.get_lines() if line.get_label().startswith("q1d"))
    assert q1d.get_linestyle() == "--"
    assert q1d.get_zorder() > max(line.get_zorder() for line in q1_ax.get_lines()
                                  if line.get_label().startswith("q1 ("))
    ax = _sigma_axis(fig)
    # sigma(0) = -250 rad/s against the layer delta = 0.1: a symmetric log axis, linear
    # inside the layer, so the band |sigma| <= delta is a visible part of the axis
    assert ax.get_yscale() == "symlog" and ax.get_ylim()[0] < -250.0
    band = [p for p in ax.patches if p.get_gid() == BOUNDARY_LAYER]
    assert len(band) == 1
    lo, hi = (ax.transData.transform([(0.0, y)])[0, 1] for y in (-0.1, 0.1))
    # measured 36 % of the axis' height; 5 % is still plainly visible (linear: < 0.1 %)
    assert hi - lo > 0.05 * ax.bbox.height
    for ax in fig.axes:
        assert "[" in ax.get_ylabel(), ax.get_title()  # every axis has its unit
    plt.close(fig)


def test_on_surface_start_without_q1dot_keeps_its_spikes_off_the_axes():
    """`simulate --on-surface` alone: u(0) = 3.5e4 N m against a body of about 13 N m."""
    cfg = KwanYeungConfig(initial=InitialState(on_surface=True),
                          simulation=SimulationOptions(t_final=5.0))
    run = simulate(cfg, name="on_surface")
    assert run["u"].max() > 3e4
    fig = run.plot()
    ax = _torque_axis(fig)
    # the torque after the first 0.2 s stays within [-1.4, 13.1] N m: the axis shows that;
    # its top, measured 27.7 N m, is the highest value kept (24.3 N m, the spike's tail
    # within one body height, about 13 N m, of the body) plus a quarter body height
    assert ax.get_ylim()[1] < 30.0 and ax.get_ylim()[0] < run["u"][run.t > 0.2].min()
    marks = _marks(ax)
    assert len(marks) == 1 and "peak 3.5e+04 N m at t = 0 s" in marks[0].get_label()
    # the same start-up spike in q2 (10 rad against a body in [0.1, 2.7] rad; the axis top,
    # measured 5.6 rad, keeps the spike's tail within one body height) and in V' (-10
    # rad^2/s against a body within 3e-3 of 0): clipped and marked by the same helper
    q2_ax, rate_ax = (next(a for a in fig.axes if a.get_ylabel().startswith(lab))
                      for lab in ("q2 [", "V', r eta ["))
    assert run["q2"][run.t > 0.2].max() < q2_ax.get_ylim()[1] < 6.0
    assert rate_ax.get_ylim()[0] > -0.1
    (q2_mark,), (rate_mark,) = _marks(q2_ax), _marks(rate_ax)
    assert "peak 10 rad at t = 0 s" in q2_mark.get_label()
    assert rate_mark.get_label().startswith("V': off scale, peak -10 rad^2/s")
    plt.close(fig)


def test_clip_spikes_leaves_a_signal_without_spike_alone():
    fig, ax = plt.subplots()
    t = np.linspace(0.0, 10.0, 1001)
    x = np.sin(t) + 0.2 * (t < 0.05)  # a start-up bump of a fifth of the body: no spike
    ax.plot(t, x)
    before = ax.get_ylim()
    assert clip_spikes(ax, [(t, x, "C0", "")], " N m") == []
    assert ax.get_ylim() == before
    x[0] = 50.0  # one sample at 25 body heights: a spike
    assert len(clip_spikes(ax, [(t, x, "C0", "")], " N m")) == 1
    assert ax.get_ylim()[1] < 2.0  # the body is sin in [-1, 1.2]: on it, not on the 50
    plt.close(fig)


def test_sign_switching_logged_coarsely_is_drawn_as_its_band_per_log_interval():
    """The default sgn run (logged every 10 ms, stepped every 0.2 ms) also records sigma and
    u at every step: drawn as their min/max over each log interval (which holds the logged
    sample) around the interval's mean; no boundary layer (sgn has none)."""
    run = simulate(sign_surface_config(SIGN_FIXED_STEP, t_final=0.5), name="sgn")
    assert sign_sampling(run) == (SIGN_FIXED_STEP, 0.01)
    for name in ("u", "sigma"):
        lo, hi = run[f"{name}_min"], run[f"{name}_max"]
        assert lo.shape == hi.shape == run[name].shape
        assert np.all(lo <= run[name]) and np.all(run[name] <= hi)
        assert np.all(lo <= run[f"{name}_mean"]) and np.all(run[f"{name}_mean"] <= hi)
    # the chattering the 10 ms samples miss: sigma's range within the log intervals
    assert np.median(run["sigma_max"] - run["sigma_min"]) > 0.0
    assert {"u_min_1", "u_max_1", "sigma_mean_1"} <= set(run.columns())
    fig = run.plot()
    for ax, name in ((_torque_axis(fig), "u"), (_sigma_axis(fig), "sigma")):
        band, = [c for c in ax.collections if isinstance(c, PolyCollection)]
        drawn = band.get_paths()[0].vertices[:, 1]
        assert max(drawn) == run[f"{name}_max"].max() and min(drawn) == run[f"{name}_min"].min()
        line = next(line for line in ax.get_lines() if line.get_label() == "sgn")
        assert line.get_marker() == "None" and np.array_equal(line.get_ydata(), run[f"{name}_mean"])
    assert not [p for p in _sigma_axis(fig).patches if p.get_gid() == BOUNDARY_LAYER]
    assert "no layer" in _sigma_axis(fig).get_title()
    note = " ".join(fig._suptitle.get_text().split())     # as wrapped to the figure's width
    assert "chatters on the surface at the 0.2 ms step" in note
    assert "min-max of u and sigma over each 10 ms log interval" in note
    plt.close(fig)


def test_sign_switching_without_its_step_record_is_drawn_as_samples_with_a_note():
    """A diagram built without the every-step record: the 10 ms samples as dots, and a note
    that they are not the range."""
    from flexjoint_drake.diagram import build_kwan_yeung_diagram
    cfg = sign_surface_config(SIGN_FIXED_STEP, t_final=0.2)
    run = simulate(cfg, name="sgn", system=build_kwan_yeung_diagram(cfg, log_period=0.01))
    assert "u_min" not in run.signals
    fig = run.plot()
    u_line = next(line for line in _torque_axis(fig).get_lines() if line.get_label() == "sgn")
    assert u_line.get_linestyle() == "None" and u_line.get_marker() == "."
    note = fig._suptitle.get_text()
    assert "chatters on the surface at the 0.2 ms step" in note and "--log-period 0.0002" in note
    plt.close(fig)


def test_sign_switching_logged_at_every_step_is_drawn_as_its_band():
    """Logged at the step, the chattering is in the data: a min/max band per bin."""
    cfg = sign_surface_config(SIGN_FIXED_STEP, t_final=0.5)
    cfg = cfg.replace(simulation=cfg.simulation.replace(log_period=SIGN_FIXED_STEP))
    run = simulate(cfg, name="sgn")
    assert sign_sampling(run) is None
    fig = run.plot()
    ax = _torque_axis(fig)
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 1
    mean = next(line for line in ax.get_lines() if line.get_label() == "sgn")
    assert len(mean.get_xdata()) <= BAND_BINS < len(run.t)  # drawn per bin, not per sample
    # the band runs through each bin's min and max of the samples (BAND_BINS equal bins)
    u, edges = run["u"], np.linspace(run.t[0], run.t[-1], BAND_BINS + 1)
    k = np.minimum(np.searchsorted(edges, run.t, side="right") - 1, BAND_BINS - 1)
    drawn = set(bands[0].get_paths()[0].vertices[:, 1])
    assert {u[k == i].min() for i in np.unique(k)} <= drawn
    assert {u[k == i].max() for i in np.unique(k)} <= drawn
    assert max(drawn) == u.max() and min(drawn) == u.min()
    assert "chatters" not in fig._suptitle.get_text()
    plt.close(fig)


def _synthetic(n, T=51, controller="kwan_yeung", name="run", config=None, V=None):
    """A Result with smooth signals of n joints (n = 1: (T,) arrays) over 0.5 s."""
    t = np.linspace(0.0, 0.5, T)
    shape = (T,) if n == 1 else (T, n)
    wave = np.sin(np.outer(t, np.arange(1, n + 1))).reshape(shape)
    signals = {k: wave for k in ("q1", "q1d", "e1", "u", "sigma", "q2", "q1_ddot")}
    signals.update(theta_hat_1=np.ones(T), theta_hat_2=2.0 * np.ones(T),
                   V=1.1634e-7 + 4e-11 * np.cos(t) if V is None else V)
    return Result(name=name, t=t, signals=signals, t_final=0.5, reaching_time=0.1,
                  diverged=False, divergence_time=None, divergence_reason=None, wall_time=0.0,
                  steps=T, controller=controller, n=n, config=config,
                  reaching_times=tuple(0.1 * (i + 1) / n for i in range(n)) if n > 1 else None)


def test_nlink_figure_one_joint_legend_relative_V_and_reaching_marks():
    """chain7's figure: one legend (7 joints, the two line styles, the reaching mark) above
    the panels, not 14 entries over q1; V that varies by 4e-11 around 1.1634e-7 drawn as
    V - V(0) on a linear axis; a dotted mark at each joint's reaching time; sigma's unit."""
    res = _synthetic(7)
    u = res["u"].copy()
    u[0, 3] = 30.0  # a start-up torque spike on joint 4
    res.signals["u"] = u
    fig = plot_arm_run(res)
    axes = fig.axes
    legend = axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()][:7] == [f"joint {i}" for i in range(1, 8)]
    assert len(legend.get_texts()) == 10 and axes[1].get_legend() is None
    assert axes[4].get_yscale() == "linear" and axes[4].get_ylabel() == "V(t) - V(0)"
    V_line = next(line for line in axes[4].get_lines() if line.get_linestyle() == "-")
    assert np.max(np.abs(V_line.get_ydata())) < 1e-10  # the change (< 8e-11), not V itself
    assert "V(0) = 1.1638e-07" in axes[4].get_legend().get_texts()[0].get_text()
    assert axes[3].get_ylabel() == "sigma [rad/s]"
    verticals = [line for line in axes[3].get_lines() if line.get_linestyle() == ":"]
    assert sorted(line.get_xdata()[0] for line in verticals) == pytest.approx(res.reaching_times)
    marks = _marks(axes[2])
    # the body is sin in [0, 1] N m: an axis ending below 2 N m is on it, not on the 30
    assert len(marks) == 1 and "(joint 4)" in marks[0].get_label() and axes[2].get_ylim()[1] < 2.0
    plt.close(fig)


def test_nlink_V_over_decades_stays_on_a_log_axis():
    t = np.linspace(0.0, 0.5, 51)
    fig = plot_arm_run(_synthetic(2, V=np.exp(-20.0 * t)))  # 4.3 decades
    assert fig.axes[4].get_yscale() == "log"
    plt.close(fig)


def test_fig2_estimates_on_their_own_axes_legends_and_units():
    """Spong's [I + J, MgL] and Kwan-Yeung's [I/k, MgL/k] estimates on separate rows; a
    legend in every panel; the unit in every axis label, the log panels' too."""
    spong = _synthetic(1, controller="spong", name="spong_k7.5", config=SpongConfig())
    ky = _synthetic(1, name="kwan_yeung", config=KwanYeungConfig())
    fig = plot_fig2([spong, ky])
    rows = {ax.get_ylabel(): ax for ax in fig.axes}
    spong_rows = [ax for label, ax in rows.items() if "I + J" in label]
    ky_rows = [ax for label, ax in rows.items() if "I/k" in label]
    assert len(spong_rows) == len(ky_rows) == 2  # signed and log, each
    for ax in spong_rows:
        assert {line.get_label() for line in ax.get_lines()} & {"kwan_yeung"} == set()
    for ax in ky_rows:
        assert "spong_k7.5" not in {line.get_label() for line in ax.get_lines()}
    for ax in fig.axes:
        assert ax.get_legend() is not None
        assert "[" in ax.get_ylabel()
    assert "|q1| [rad]" in rows and "|u| [N m]" in rows
    fig.canvas.draw()  # a 16-inch figure: the title stays clear of the panels' titles
    title = fig._suptitle.get_window_extent()
    assert max(ax.title.get_window_extent().y1 for ax in fig.axes) <= title.y0 + 1.0  # 1 px
    plt.close(fig)
    fig = plot_fig2([spong])  # a Spong run alone: no Kwan-Yeung estimate row
    assert not [ax for ax in fig.axes if "I/k" in ax.get_ylabel()] and len(fig.axes) == 10
    plt.close(fig)


def _figure(label):
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1, 2], [0, 1, 0 if label == "a" else 2])
    ax.set_title(label)
    return fig


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="forks a child process")
def test_save_figures_in_a_child_equals_drawn_here(tmp_path):
    """save_figures: the figure the forked child draws is the file drawing it here writes
    (byte for byte: Agg and the PNG writer are deterministic); the list keeps the order."""
    from flexjoint_drake.plotting import save_figures
    jobs = [("a.png", lambda: _figure("a")), ("b.png", lambda: _figure("b"))]
    (tmp_path / "fork").mkdir()
    (tmp_path / "here").mkdir()
    assert save_figures(jobs, tmp_path / "fork", parallel=True) == ["a.png", "b.png"]
    assert save_figures(jobs, tmp_path / "here", parallel=False) == ["a.png", "b.png"]
    for name in ("a.png", "b.png"):
        assert (tmp_path / "fork" / name).read_bytes() == (tmp_path / "here" / name).read_bytes()


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="forks a child process")
def test_save_figures_draws_here_what_the_child_failed_to_draw(tmp_path, capfd):
    """A child that fails (here: the first job raises in any process but this one) is
    reported, and its figure is drawn here after all: no figure is lost to the fork."""
    import os

    from flexjoint_drake.plotting import save_figures
    parent = os.getpid()

    def fails_in_a_child():
        if os.getpid() != parent:
            raise RuntimeError("drawing failed in the child")
        return _figure("a")

    save_figures([("a.png", fails_in_a_child), ("b.png", lambda: _figure("b"))], tmp_path)
    assert (tmp_path / "a.png").stat().st_size > 0 and (tmp_path / "b.png").stat().st_size > 0
    err = capfd.readouterr().err
    if (os.cpu_count() or 1) > 1:    # (one core: no child, nothing to report)
        assert "drawing failed in the child" in err and "drawn here" in err


@pytest.mark.skipif(not hasattr(__import__("os"), "fork") or (__import__("os").cpu_count() or 1) < 2,
                    reason="forks a child process")
def test_save_figures_stops_a_child_that_hangs(tmp_path, capfd, monkeypatch):
    """A child that runs past FIGURE_TIMEOUT (here 1 s; the child sleeps 60 s) is stopped
    and its figure drawn here, so a hung child cannot hang the study."""
    import os
    import time

    from flexjoint_drake import plotting
    monkeypatch.setattr(plotting, "FIGURE_TIMEOUT", 1.0)
    parent = os.getpid()

    def hangs_in_a_child():
        if os.getpid() != parent:
            time.sleep(60.0)
        return _figure("a")

    t0 = time.perf_counter()
    plotting.save_figures([("a.png", hangs_in_a_child), ("b.png", lambda: _figure("b"))],
                          tmp_path)
    # 1 s of timeout plus drawing two small figures; far below the child's 60 s sleep
    assert time.perf_counter() - t0 < 30.0
    assert (tmp_path / "a.png").stat().st_size > 0 and (tmp_path / "b.png").stat().st_size > 0
    assert "took more than 1 s (stopped); drawn here" in capfd.readouterr().err


def _tight_test_figure(rows, cols, suptitle):
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows + 1.0), squeeze=False,
                             sharex="col", sharey="row")
    for k, ax in enumerate(axes.flat):
        ax.plot(np.arange(10) * (k + 1), np.arange(10) ** 2 * 1e3)
        ax.set_title(f"panel {k}: a title of some length", fontsize=9)
        ax.set_ylabel("a label\nover two lines [unit]")
        ax.set_xlabel("x [s]")
    if suptitle:
        fig.suptitle("A figure title\nand its second line", y=0.99)
    return fig


@pytest.mark.parametrize("rows, cols, rect, suptitle", [
    (6, 4, (0.0, 0.08, 1.0, 1.0), True),      # the study scatter figure's shape
    (2, 3, (0.05, 0.0, 0.9, 0.93), False),   # every side of rect moved
    (1, 3, (0.0, 0.12, 1.0, 1.0), True),      # one row: no hspace
    (3, 1, (0.0, 0.0, 1.0, 0.95), False),     # one column: no wspace
])
def test_tight_layout_into_rect_equals_matplotlibs_two_passes(rows, cols, rect, suptitle):
    """plotting.tight_layout measures the decorations once and fits them into rect; the
    subplot parameters must be matplotlib's own Figure.tight_layout(rect=...)."""
    from flexjoint_drake.plotting import tight_layout
    theirs = _tight_test_figure(rows, cols, suptitle)
    theirs.tight_layout(rect=rect)
    ours = _tight_test_figure(rows, cols, suptitle)
    tight_layout(ours, rect=rect)
    for name in ("left", "bottom", "right", "top", "wspace", "hspace"):
        # both are the same sums and quotients of the same measured extents, evaluated in
        # a different order: they agree to rounding (1e-12 is ~1e-9 of a pixel)
        assert getattr(ours.subplotpars, name) == pytest.approx(
            getattr(theirs.subplotpars, name), abs=1e-12), name
    assert ours.get_layout_engine() is None
    plt.close(theirs)
    plt.close(ours)
