"""The figures of an n-link study (:class:`~.arms.ArmStudySpec`): the cases side by side.

``cases.png``: per case (columns) the histograms of the per-sample metrics (rows),
on shared axes per row so the cases compare at a glance (log-spaced bins on a log
axis where the row's values span more than two decades); a metric that is the same
for every sample (e.g. identically 0) is named in text instead of a one-bar
histogram. ``envelope.png``: per case the quantiles over the samples of
max_j |e1_j|(t), on a log axis, with the fraction of samples still running when some
sample diverged (the title says when none did).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_arm_study", "CASE_METRICS"]

#: The metrics drawn in ``cases.png`` (rows) with their labels.
CASE_METRICS = {
    "max_abs_e1": "max over joints and time |e1| [rad]",
    "max_abs_e1_last_second": "max |e1|, last second [rad]",
    "max_abs_u": "max over joints |u| [N m]",
    "reaching_time": "reaching time, last joint [s]",
}


def _title(spec, summary) -> str:
    done = summary["study"]["completed"]
    t_final = summary["study"]["t_final"]
    return (f"{spec.model}: {done} sampled arms, seed {spec.seed}, {t_final:g} s each; "
            f"uncertainty {spec.uncertainty.to_text()}")


def plot_arm_study(spec, out, per, envelopes, summary) -> list[str]:
    """Write ``cases.png`` and ``envelope.png``; returns their names."""
    from ..plotting import plt, tight_layout
    out = Path(out)
    cases = spec.controllers
    written = []
    fig, axes = plt.subplots(len(CASE_METRICS), len(cases), figsize=(4.2 * len(cases) + 1, 9),
                             squeeze=False, sharey="row")
    for r, (m, label) in enumerate(CASE_METRICS.items()):
        ok = {c: per[c][m][(per[c]["status"] == "ok") & np.isfinite(per[c][m])] for c in cases}
        values = np.concatenate(list(ok.values()))
        spread = len(values) and np.ptp(values) > 1e-12 * max(1.0, np.max(np.abs(values)))
        # cases whose values differ by orders of magnitude (Case 3's |e1| ~1e3 x Cases 1-2's)
        # share log-spaced bins on a log axis, so that each case's histogram is visible
        logx = bool(spread and values.min() > 0.0 and values.max() / values.min() > 100.0)
        bins = (np.geomspace(values.min(), values.max(), 31) if logx else
                np.linspace(values.min(), values.max(), 31) if spread else None)
        for k, c in enumerate(cases):
            ax = axes[r, k]
            v = ok[c]
            if len(v) and spread:
                ax.hist(v, bins=bins, color=f"C{k}", alpha=0.8)
                ax.axvline(np.median(v), color="k", lw=1, ls="--")
            else:
                what = "no ok samples" if not len(v) else f"every sample: {v[0]:.4g}"
                ax.text(0.5, 0.5, what, ha="center", va="center", transform=ax.transAxes)
            if r == 0:
                n = summary["counts"][c]
                rc = summary.get("reaching_condition", {}).get(c) or {}
                held = (f"\nreaching condition held: {rc['held']} of {rc['measured']}"
                        if rc.get("measured") else "")
                ax.set_title(f"Case {c[-1]} (ok {n['ok']}, diverged {n['diverged']}, "
                             f"error {n['error']}){held}", fontsize=10)
            if logx:
                ax.set_xscale("log")
            ax.set_xlabel(label + (" (log scale)" if logx else ""), fontsize=9)
            ax.grid(True, alpha=0.3)
            if k == 0:
                ax.set_ylabel("samples")
    fig.suptitle("Per-sample metrics by case (dashed: median)\n" + _title(spec, summary), fontsize=10)
    tight_layout(fig)
    fig.savefig(out / "cases.png", dpi=100)
    plt.close(fig)
    written.append("cases.png")

    # the fraction still running: a row only when some sample diverged (else a flat line at 1)
    running = any(np.any(envelopes[c][2] < max(1, len(per[c]["status"]))) for c in cases)
    fig, axes = plt.subplots(2 if running else 1, len(cases),
                             figsize=(4.8 * len(cases) + 1, 6 if running else 4.6), squeeze=False,
                             sharex=True, sharey="row",
                             gridspec_kw={"height_ratios": [3, 1] if running else [1]})
    for k, c in enumerate(cases):
        t, q, alive = envelopes[c]
        n = max(1, len(per[c]["status"]))
        q = np.where(alive >= max(3, 0.1 * n), q, np.nan)
        q = np.where(q > 0.0, q, np.nan)         # e1(0) = 0 on a log axis: not drawn
        ax = axes[0, k]
        ax.fill_between(t, q[0], q[4], color=f"C{k}", alpha=0.25, label="5-95 %")
        ax.plot(t, q[2], color=f"C{k}", lw=1.5, label="median")
        if np.any(np.isfinite(q) & (q > 0)):
            ax.set_yscale("log")
        ax.set_title(f"Case {c[-1]}", fontsize=10)
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=8)
        if k == 0:
            ax.set_ylabel("max over joints |e1| [rad]")
        if not running:
            ax.set_xlabel("time t [s]")
            continue
        ax2 = axes[1, k]
        ax2.plot(t, alive / n, color="k")
        ax2.set_ylim(-0.02, 1.02)
        ax2.set_xlabel("time t [s]")
        ax2.grid(True, alpha=0.3)
        if k == 0:
            ax2.set_ylabel("fraction running")
    fig.suptitle("Tracking error across the sampled arms, by case"
                 + ("" if running else " (no sample diverged: all run to the end)") + "\n"
                 + _title(spec, summary), fontsize=10)
    tight_layout(fig)
    fig.savefig(out / "envelope.png", dpi=100)
    plt.close(fig)
    written.append("envelope.png")
    return written
