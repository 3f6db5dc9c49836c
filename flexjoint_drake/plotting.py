"""Figures of one run: the paper's Fig. 1 panels with V(t) and theta_hat(t); n-joint runs."""

from __future__ import annotations

from pathlib import Path

# No backend is forced here: matplotlib falls back to Agg on a machine without a
# display, honours MPLBACKEND, and keeps Jupyter's inline backend in notebooks.
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["plot_run", "plot_runs", "plot_arm_run"]


def _mark_reaching(ax, res, color):
    if res.reaching_time is not None:
        ax.axvline(res.reaching_time, color=color, lw=0.8, ls=":", alpha=0.8)


def plot_runs(results, path=None, title="Kwan & Yeung (1993), Fig. 1: one-link flexible joint"):
    """Fig. 1 panels (q1 with q1d, q2, e1, u, sigma) plus V, V' and theta_hat.

    ``results`` is a list of :class:`Result`, drawn over each other
    (labelled by name). Dotted vertical lines mark the reaching time.
    Saves a PNG to ``path`` when given; returns the figure.
    """
    fig, axes = plt.subplots(4, 2, figsize=(11, 11), sharex=True)
    ax = axes.ravel()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, res in enumerate(results):
        c = colors[i % len(colors)]
        t, lab = res.t, res.name
        ax[0].plot(t, res["q1"], color=c, label=f"q1 ({lab})")
        if i == 0:
            ax[0].plot(t, res["q1d"], "k--", lw=1, label="q1d = 1 - exp(-t)"
                       if res.config.trajectory.kind == "exponential" else "q1d")
        ax[1].plot(t, res["q2"], color=c, label=lab)
        ax[2].plot(t, res["e1"], color=c, label=lab)
        ax[3].plot(t, res["u"], color=c, label=lab)
        ax[4].plot(t, res["sigma"], color=c, label=lab)
        ax[5].semilogy(t, np.maximum(res["V"], 1e-12), color=c, label=lab)
        ax[6].plot(t, res["V_dot"], color=c, label=f"V' ({lab})")
        ax[6].plot(t, res["r_eta"], color=c, ls="--", lw=0.8, label=f"r eta ({lab})")
        for j in (1, 2):
            ax[7].plot(t, res[f"theta_hat_{j}"], color=c, ls="-" if j == 1 else "-.",
                       label=f"theta_hat_{j} ({lab})")
        for a in ax:
            _mark_reaching(a, res, c)
    res0 = results[0]
    th = res0.config.plant.theta
    for j, val in enumerate(th):
        ax[7].axhline(val, color="k", lw=0.8, ls=":" if j else "--",
                      label=f"true theta_{j + 1} = {val:.3g}")
    d = res0.config.gains.delta
    ax[4].axhspan(-d, d, color="0.85", label=f"boundary layer |sigma| <= {d}")
    labels = [("link angle q1 [rad]", "q1, q1d"), ("motor angle q2 [rad]", "q2"),
              ("tracking error e1 = q1 - q1d [rad]", "e1"), ("control torque u [N m]", "u"),
              ("sliding variable sigma [rad/s]", "sigma"), ("Lyapunov function V", "V (log)"),
              ("V' [1/s] and boundary-layer term r eta", "V'"),
              ("estimates theta_hat = [I/k, MgL/k]", "theta_hat")]
    for a, (ttl, ylab) in zip(ax, labels):
        a.set_title(ttl, fontsize=10)
        a.set_ylabel(ylab)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="best")
    for a in axes[-1]:
        a.set_xlabel("time t [s]")
    fig.suptitle(title + "\n(dotted verticals: reaching time, first |sigma| <= delta)", fontsize=11)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig


def plot_run(result, path=None, **kwargs):
    """:func:`plot_runs` for a single result."""
    return plot_runs([result], path=path, **kwargs)


def plot_arm_run(res, path=None, title: str = "", axes=None):
    """An n-joint run: q1 against q1d, e1, u and sigma per joint, and V. Returns the figure.

    ``res`` is a :class:`~flexjoint_drake.results.Result`; saves a PNG to ``path`` when given.
    """
    n = res.n
    if axes is None:
        fig, axes = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
    else:
        fig = axes[0].figure
    as_joints = lambda x: np.reshape(x, (len(res.t), n))  # noqa: E731  (one joint: (T,) -> (T, 1))
    q1, q1d, e1 = as_joints(res["q1"]), as_joints(res["q1d"]), as_joints(res["e1"])
    u, sigma = as_joints(res["u"]), as_joints(res["sigma"])
    for i in range(n):
        line, = axes[0].plot(res.t, q1[:, i], label=f"q1,{i + 1}")
        axes[0].plot(res.t, q1d[:, i], "--", color=line.get_color(), lw=1, label=f"q1d,{i + 1}")
        axes[1].plot(res.t, e1[:, i], label=f"joint {i + 1}")
        axes[2].plot(res.t, u[:, i], label=f"joint {i + 1}")
        axes[3].plot(res.t, sigma[:, i], label=f"joint {i + 1}")
    axes[4].semilogy(res.t, np.maximum(res["V"], 1e-300))
    for ax, lab in zip(axes, ("q1, q1d [rad]", "e1 [rad]", "u [N m]", "sigma", "V")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=7, ncol=2)
    axes[1].legend(loc="best", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
    return fig
