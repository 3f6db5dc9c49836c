"""Summary and figures of a Monte Carlo study (:mod:`flexjoint_drake.study`).

Everything here reads the study's files back (``samples.csv``, the time-major
``e1_<controller>.npy``), so a finished or resumed study can be summarised
again without simulating: :func:`summarize_study`.

* ``summary.json``: counts per status, fraction diverged, the failures (first
  :data:`MAX_LISTED` per controller), quantiles of each metric over the ``ok``
  samples, the worst sample of each metric, Spearman rank correlations of each
  metric (and of divergence) with each varied parameter ("which parameter
  drives the worst case"), and the run's timing (start-up, sampling time,
  samples/s over the sampling only).
  ``reaching_condition``: per controller, of the samples whose ``reaching_violation``
  was measured (``ok`` and ``diverged`` rows, up to the divergence; none for Spong's
  law), how many held sigma sigma' <= -eps |sigma| outside the layer at every log time:
  violation <= :data:`~flexjoint_drake.ensemble.REACHING_RESOLUTION` (the measurement's
  resolution, recorded alongside), and that fraction (None when none was measured).
* ``envelope.csv``: per controller, quantiles of e1 across samples at every
  grid time, over the samples still running then (a diverged sample drops out
  at its divergence time; ``error`` samples never count), and that count.
* ``e1_envelope.png``, ``metric_histograms.png``, ``metric_vs_parameter.png``,
  and with several controllers ``controllers.png`` (fraction diverged against
  each parameter, side by side on the same samples). A metric with nothing to
  draw (no value, or the same value for every sample: V's rise when V never
  rises; the divergence time without diverged samples) gets no histogram and
  no scatter row; a line at the figure's bottom says which and why.
"""

from __future__ import annotations

import json
import math
import textwrap
import warnings
from pathlib import Path

import numpy as np

from ..config import NAMES
from ..ensemble import METRIC_NAMES, REACHING_RESOLUTION
from .files import load_samples

__all__ = ["summarize_study", "envelope", "spearman", "reaching_condition_summary", "MAX_LISTED",
           "ENVELOPE_QUANTILES"]

MAX_LISTED = 50
ENVELOPE_QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
SUMMARY_QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)
METRIC_LABELS = {
    "max_abs_e1": "max |e1| [rad]",
    "max_abs_e1_last_second": "max |e1|, last second [rad]",
    "rms_e1": "RMS e1 [rad]",
    "max_abs_u": "max |u| [N m]",
    "tv_u": "total variation of u [N m]",
    "reaching_time": "reaching time |sigma| <= delta [s]",
    "V_rise_after_reaching": "largest rise of V after reaching [rad^2]",
    "reaching_violation": "reaching condition: largest violation [rad^2/s^3]",
}
PARAMETER_LABELS = {"I": "link inertia I [kg m^2]", "J": "motor inertia J [kg m^2]",
                    "MgL": "gravity moment MgL [N m]", "k": "joint stiffness k [N m/rad]"}
LABELS = {"kwan_yeung": "Kwan-Yeung", "spong": "Spong"}
SHORT = {"kwan_yeung": "KY", "spong": "Sp"}


def spearman(x, y) -> float | None:
    """Spearman rank correlation of two samples (None with fewer than 3 or a constant one)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if len(x) < 3:
        return None
    rx, ry = _ranks(x), _ranks(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return None
    return float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))


def _ranks(x):
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    # average ranks of ties (e.g. a metric that is 0 for most samples)
    xs = x[order]
    starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])
    ends = np.r_[starts[1:], len(xs)]
    for a, b in zip(starts, ends):
        if b - a > 1:
            ranks[order[a:b]] = 0.5 * (a + b - 1)
    return ranks


def envelope(out, spec, controller: str):
    """(t, quantiles (len(ENVELOPE_QUANTILES), len(t)), running count (len(t))) of e1.

    Reads ``e1_<controller>.npy`` one time point at a time (memory O(samples)).
    """
    path = Path(out) / f"e1_{controller}.npy"
    mm = np.load(path, mmap_mode="r")
    offset, (n_t, S) = mm.offset, mm.shape
    del mm
    q = np.full((len(ENVELOPE_QUANTILES), n_t), np.nan)
    alive = np.zeros(n_t, int)
    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN time points
        for j in range(n_t):
            fh.seek(offset + 4 * j * S)
            row = np.fromfile(fh, dtype=np.float32, count=S).astype(float)
            alive[j] = int(np.count_nonzero(np.isfinite(row)))
            if alive[j]:
                q[:, j] = np.nanquantile(row, ENVELOPE_QUANTILES)
    return spec.grid, q, alive


def _trace(out, controller: str, index: int) -> np.ndarray:
    """e1 of one sample on the grid."""
    mm = np.load(Path(out) / f"e1_{controller}.npy", mmap_mode="r")
    x = np.array(mm[:, index], dtype=float)
    del mm
    return x


def _clean(x):
    """JSON-ready: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _quantiles(v) -> dict:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"n": 0}
    qs = np.quantile(v, SUMMARY_QUANTILES)
    d = {"n": int(len(v)), "mean": float(np.mean(v))}
    d.update({("min" if p == 0 else "max" if p == 1 else f"q{int(round(100 * p)):02d}"): float(x)
              for p, x in zip(SUMMARY_QUANTILES, qs)})
    return d


def reaching_condition_summary(d: dict, status) -> dict:
    """How many of the measured samples (status ok or diverged, finite violation) held the
    reaching condition (violation <= REACHING_RESOLUTION) over the whole run, and the
    fraction. A diverged sample is measured up to its divergence: where the condition held
    until then it counts in ``held_until_divergence``, not in ``held``."""
    v = np.asarray(d["reaching_violation"], float) if "reaching_violation" in d \
        else np.full(len(status), np.nan)           # an older study's samples.csv: none
    measured = (status != "error") & np.isfinite(v)
    within = measured & (np.where(measured, v, np.inf) <= REACHING_RESOLUTION)
    held, until = within & (status == "ok"), within & (status == "diverged")
    n, k = int(np.count_nonzero(measured)), int(np.count_nonzero(held))
    worst = float(np.max(v[measured])) if n else None
    return {"measured": n, "held": k, "held_until_divergence": int(np.count_nonzero(until)),
            "fraction_held": k / n if n else None,
            "largest_violation": worst, "resolution": REACHING_RESOLUTION}


def summarize_study(out, spec, timing: dict | None = None, *, plot: bool = True) -> dict:
    """Write ``summary.json``, ``envelope.csv`` (and the figures) of the study in ``out``.

    ``spec``: a one-link :class:`~.spec.StudySpec`, or a spec that names its own sampled
    parameters and metrics (``parameter_names``, ``metric_names``), describes itself
    (``describe()``) and draws its own figures (``plot_study``), as the n-link
    :class:`~.arms.ArmStudySpec` does.
    """
    out = Path(out)
    names = getattr(spec, "parameter_names", NAMES)
    metrics = getattr(spec, "metric_names", METRIC_NAMES)
    data = load_samples(out)
    n_rows = len(data["index"])
    done = n_rows // len(spec.controllers)
    per = {c: {k: v[data["controller"] == c] for k, v in data.items()} for c in spec.controllers}
    study = spec.describe() if hasattr(spec, "describe") else {
        "samples": spec.samples, "seed": spec.seed,
        "distributions": {n: spec.distributions[n].to_dict() for n in NAMES},
        "t_final": spec.base.simulation.t_final, "fixed_step": spec.fixed_step,
        "integrator": spec.integrator, "log_period": spec.base.simulation.log_period,
        "allow_outside_box": spec.allow_outside_box}
    summary: dict = {
        "study": {**study, "completed": done, "controllers": list(spec.controllers)},
        "counts": {}, "fraction_diverged": {}, "reaching_condition": {}, "failures": {},
        "quantiles": {}, "worst": {}, "drivers": {},
    }
    for c, d in per.items():
        status = d["status"]
        counts = {s: int(np.count_nonzero(status == s)) for s in ("ok", "diverged", "error")}
        summary["counts"][c] = counts
        summary["fraction_diverged"][c] = counts["diverged"] / len(status) if len(status) else None
        summary["reaching_condition"][c] = reaching_condition_summary(d, status)
        bad = np.flatnonzero(status != "ok")
        summary["failures"][c] = {
            "total": int(len(bad)),
            "listed": [{"index": int(d["index"][i]), "seed": int(d["seed"][i]),
                        "status": str(status[i]), "reason": str(d["reason"][i]),
                        "divergence_time": float(d["divergence_time"][i]),
                        "parameters": {n: float(d[n][i]) for n in names}}
                       for i in bad[:MAX_LISTED]]}
        ok = status == "ok"
        summary["quantiles"][c] = {m: _quantiles(d[m][ok]) for m in metrics}
        worst = {}
        for m in metrics:
            v = np.where(ok & np.isfinite(d[m]), d[m], -np.inf)
            if len(v) and np.isfinite(v.max()):
                i = int(np.argmax(v))
                worst[m] = {"index": int(d["index"][i]), "seed": int(d["seed"][i]),
                            "value": float(v[i]), "parameters": {n: float(d[n][i]) for n in names}}
        summary["worst"][c] = worst
        drivers = {m: {n: spearman(d[n][ok], d[m][ok]) for n in spec.varied} for m in metrics}
        valid = status != "error"
        drivers["diverged"] = {n: spearman(d[n][valid], (status[valid] == "diverged").astype(float))
                               for n in spec.varied}
        div = status == "diverged"
        drivers["divergence_time"] = {n: spearman(d[n][div], d["divergence_time"][div])
                                      for n in spec.varied}
        summary["drivers"][c] = drivers
    if len(spec.controllers) > 1:
        a, b = spec.controllers[:2]
        da, db = per[a]["status"] == "diverged", per[b]["status"] == "diverged"
        summary["comparison"] = {
            "same_samples": True,
            f"diverged_{a}_only": int(np.count_nonzero(da & ~db)),
            f"diverged_{b}_only": int(np.count_nonzero(db & ~da)),
            "diverged_both": int(np.count_nonzero(da & db)),
            "diverged_neither": int(np.count_nonzero(~da & ~db)),
        }
    envelopes = {c: envelope(out, spec, c) for c in spec.controllers}
    _write_envelope_csv(out / "envelope.csv", envelopes)
    timing = dict(timing or {})
    summary["wall_time_s"] = timing.get("wall_time_s")
    summary["samples_per_s"] = timing.get("samples_per_s")
    summary["timing"] = timing
    files = ["samples.csv", "study.json", "envelope.csv"] + [f"e1_{c}.npy" for c in spec.controllers]
    if plot:
        plots = getattr(spec, "plot_study", None)
        files += (plots(out, per, envelopes, summary) if plots is not None
                  else _plot_all(out, spec, per, envelopes, summary))
    summary["files"] = files
    summary = _clean(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return summary


def _write_envelope_csv(path: Path, envelopes: dict):
    cols, arrays = ["t"], []
    t = next(iter(envelopes.values()))[0]
    arrays.append(t)
    for c, (_, q, alive) in envelopes.items():
        for p, row in zip(ENVELOPE_QUANTILES, q):
            cols.append(f"{c}_e1_q{int(round(100 * p)):02d}")
            arrays.append(row)
        cols.append(f"{c}_running")
        arrays.append(alive)
    with open(path, "w") as fh:
        fh.write(",".join(cols) + "\n")
        for row in zip(*arrays):
            fh.write(",".join(repr(float(x)) for x in row) + "\n")


# ---------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------

# pyplot is imported where a figure is drawn: every worker process imports this package
# (flexjoint_drake.study), and none of them draws.
def _plot_all(out, spec, per, envelopes, summary) -> list[str]:
    from ..plotting import save_figures
    args = (out, spec, per, envelopes, summary)
    jobs = [("metric_vs_parameter.png", _plot_scatter), ("e1_envelope.png", _plot_envelope),
            ("metric_histograms.png", _plot_histograms)]   # the largest first (save_figures)
    if len(spec.controllers) > 1:
        jobs.append(("controllers.png", _plot_controllers))
    save_figures([(name, lambda fn=fn: fn(*args)) for name, fn in jobs], out)
    return [name for name, _ in sorted(jobs, key=lambda j: _ORDER.index(j[0]))]


#: The figures' order in summary.json's file list.
_ORDER = ("e1_envelope.png", "metric_histograms.png", "metric_vs_parameter.png", "controllers.png")


def _colors():
    from ..plotting import plt
    return plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _title(spec, done) -> str:
    return (f"{done} samples, seed {spec.seed}, t_final {spec.base.simulation.t_final:g} s, "
            f"varied: {', '.join(spec.varied) or 'none'}")


def _height(fig, text: str, fontsize: float) -> float:
    """The fraction of the figure's height ``text`` takes (1.25 em a line, 0.6 em margin)."""
    return (text.count("\n") + 1.6) * 1.25 * fontsize / (72.0 * fig.get_figheight())


def _layout(fig, title, left_out=(), fontsize: float = 11.0) -> None:
    """Title ``fig`` with the lines ``title``, write ``left_out`` (what the figure does not
    draw, and why) at its bottom, both wrapped to its width, and lay the panels out
    between them."""
    from ..plotting import tight_layout, top_title, wrap_lines
    top_title(fig, "\n".join(title), fontsize)
    bottom = 0.0
    if left_out:
        note = wrap_lines(fig, "\n".join("Not drawn: " + why for why in left_out), 10.0,
                          share=0.95)
        fig.text(0.01, 0.005, note, fontsize=10.0, va="bottom", ha="left", gid="left_out")
        bottom = _height(fig, note, 10.0)
    tight_layout(fig, rect=(0.0, bottom, 1.0, 1.0))


def _nothing_to_draw(values: np.ndarray, label: str, samples: str, empty: str):
    """Why ``values`` (their finite ones, of the ``samples``) make no histogram or scatter
    worth drawing (``empty`` when none is finite, the value when all are equal), or None."""
    v = values[np.isfinite(values)]
    if len(v) == 0:
        return f"{label}: {empty}"
    if v.min() == v.max():
        return f"{label}: {v[0]:g} for all {len(v)} {samples}"
    return None


def _axis_label(label: str, width: int = 34) -> str:
    """A metric's label on at most a few lines of ``width``, its [unit] kept whole."""
    if len(label) <= width or " [" not in label:
        return label
    name, unit = label.rsplit(" [", 1)
    return textwrap.fill(name, width) + "\n[" + unit


def _plot_envelope(out, spec, per, envelopes, summary):
    from ..plotting import plt
    cs = spec.controllers
    fig, axes = plt.subplots(2, len(cs), figsize=(6.5 * len(cs), 7), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": [3, 1]})
    for k, c in enumerate(cs):
        t, q, alive = envelopes[c]
        n = max(1, len(per[c]["status"]))
        # quantiles of a handful of survivors are noise: drawn where >= 10 % (and 3) still run
        q = np.where(alive >= max(3, 0.1 * n), q, np.nan)
        ax = axes[0, k]
        ax.fill_between(t, q[0], q[4], color="C0", alpha=0.25, label="5-95 %")
        ax.fill_between(t, q[1], q[3], color="C0", alpha=0.45, label="25-75 %")
        ax.plot(t, q[2], color="C0", lw=1.5, label="median")
        worst = summary["worst"][c].get("max_abs_e1")
        if worst is not None:
            ax.plot(t, _trace(out, c, worst["index"]), color="C3", lw=0.8,
                    label=f"worst max|e1| (sample {worst['index']})")
        if np.nanmax(np.abs(q), initial=0.0) > 10.0:
            ax.set_yscale("symlog", linthresh=1e-2)
        ax.set_title(f"{LABELS.get(c, c)}: tracking error e1 across samples", fontsize=10)
        ax.set_ylabel("e1 = q1 - q1d [rad]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax2 = axes[1, k]
        ax2.plot(t, alive / n, color="k")
        ax2.set_ylim(-0.02, 1.02)
        ax2.set_ylabel("fraction running")
        ax2.set_xlabel("time t [s]")
        ax2.grid(True, alpha=0.3)
        frac = summary["fraction_diverged"][c]
        ax2.set_title(f"not diverged (fraction diverged by t_final: {frac:.3f})", fontsize=9)
    _layout(fig, ["e1(t) envelope: quantiles over the samples still running",
                  "(drawn where at least 10 % of them run)",
                  _title(spec, len(per[cs[0]]["status"]))])
    return fig


def _plot_histograms(out, spec, per, envelopes, summary):
    """A histogram per metric over the ok samples (none for a metric constant over them:
    a footnote says so), and the fraction of samples by status."""
    from ..plotting import plt
    cs, colors = spec.controllers, _colors()
    vals = {m: {c: per[c][m][per[c]["status"] == "ok"] for c in cs} for m in METRIC_NAMES}
    left_out = {m: _nothing_to_draw(np.concatenate(list(vals[m].values())), METRIC_LABELS[m],
                                    "ok samples", "no ok sample has a value")
                for m in METRIC_NAMES}
    drawn = [m for m in METRIC_NAMES if left_out[m] is None]
    ncols = 4
    nrows = -(-(len(drawn) + 1) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(16, 3.75 * nrows), squeeze=False)
    axes = axes.ravel()
    for ax in axes[len(drawn) + 1:]:
        ax.set_axis_off()
    for ax, m in zip(axes, drawn):
        finite = {c: v[np.isfinite(v)] for c, v in vals[m].items()}
        allv = np.concatenate(list(finite.values()))
        lo, hi = float(allv.min()), float(allv.max())
        log = lo > 0 and hi / lo > 1e3
        bins = np.geomspace(lo, hi, 41) if log else np.linspace(lo, hi, 41)
        for i, c in enumerate(cs):
            if len(finite[c]):
                # one filled outline, not a patch per bin (the same picture, drawn faster)
                ax.hist(finite[c], bins=bins, color=colors[i], alpha=0.6, histtype="stepfilled",
                        label=f"{LABELS.get(c, c)} ({len(finite[c])})")
        if log:
            ax.set_xscale("log")
        ax.set_title(METRIC_LABELS[m], fontsize=10)
        ax.set_ylabel("samples")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[len(drawn)]
    width = 0.8 / len(cs)
    for i, c in enumerate(cs):
        counts = summary["counts"][c]
        n = max(1, sum(counts.values()))
        x = np.arange(3) + (i - (len(cs) - 1) / 2) * width
        ax.bar(x, [counts[s] / n for s in ("ok", "diverged", "error")], width, color=colors[i],
               label=LABELS.get(c, c))
    ax.set_xticks(range(3), ["ok", "diverged", "error"])
    ax.set_ylim(0, 1.05)
    ax.set_title("fraction of samples by status", fontsize=10)
    ax.grid(True, alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    _layout(fig, ["Metric histograms over the ok samples", _title(spec, len(per[cs[0]]["status"]))],
            [why for why in left_out.values() if why])
    return fig


def _plot_scatter(out, spec, per, envelopes, summary):
    """Each metric (ok samples) and the divergence time (diverged samples) against each
    varied parameter; rows with nothing to draw (no diverged samples, a metric constant
    over the samples) are left out, and a footnote says so."""
    from matplotlib.ticker import MaxNLocator

    from ..plotting import plt
    cs, colors = spec.controllers, _colors()
    params = spec.varied or NAMES
    chosen = {m: {c: (per[c]["status"] == ("diverged" if m == "divergence_time" else "ok"))
                  for c in cs} for m in list(METRIC_NAMES) + ["divergence_time"]}
    label = dict(METRIC_LABELS, divergence_time="divergence time [s] (diverged samples)")
    left_out = {m: _nothing_to_draw(np.concatenate([per[c][m][sel[c]] for c in cs]),
                                    *(("divergence time [s]", "diverged samples",
                                       "no diverged samples") if m == "divergence_time" else
                                      (label[m], "ok samples", "no ok sample has a value")))
                for m, sel in chosen.items()}
    rows = [m for m in chosen if left_out[m] is None]
    fig, axes = plt.subplots(max(1, len(rows)), len(params),
                             figsize=(3.8 * len(params), 2.8 * max(1, len(rows)) + 1.2),
                             squeeze=False, sharex="col", sharey="row")
    for r, m in enumerate(rows):
        for k, n in enumerate(params):
            ax = axes[r, k]
            rhos = []
            for i, c in enumerate(cs):
                d, sel = per[c], chosen[m][c]
                ax.scatter(d[n][sel], d[m][sel], s=8, color=colors[i], alpha=0.5, lw=0,
                           rasterized=True, label=LABELS.get(c, c))
                rho = summary["drivers"][c][m].get(n)
                rhos.append(f"{SHORT.get(c, c)} {rho:+.2f}" if rho is not None
                            else f"{SHORT.get(c, c)} n/a")
            ax.set_title("Spearman rho: " + ", ".join(rhos), fontsize=9)
            ax.tick_params(labelsize=8)
            ax.xaxis.set_major_locator(MaxNLocator(5))
            ax.grid(True, alpha=0.3)
            if k == 0:
                ax.set_ylabel(_axis_label(label[m]), fontsize=9)
    for k, n in enumerate(params):
        axes[-1, k].set_xlabel(PARAMETER_LABELS.get(n, n), fontsize=10)
    if rows:
        axes[0, 0].legend(fontsize=8, markerscale=3)
    _layout(fig, [("Each metric against each varied parameter (ok samples; divergence time: "
                   "diverged samples); rho = Spearman rank correlation"),
                  _title(spec, len(per[cs[0]]["status"]))],
            [why for why in left_out.values() if why])
    return fig


def _plot_controllers(out, spec, per, envelopes, summary):
    from ..plotting import plt
    cs, colors = spec.controllers, _colors()
    params = spec.varied or NAMES
    fig, axes = plt.subplots(1, len(params) + 1, figsize=(3.6 * (len(params) + 1), 3.8))
    ax = axes[0]
    for i, c in enumerate(cs):
        ax.bar(i, summary["fraction_diverged"][c], color=colors[i])
    ax.set_xticks(range(len(cs)), [LABELS.get(c, c) for c in cs])
    ax.set_ylim(0, 1.05)
    ax.set_title("fraction diverged (same samples)", fontsize=10)
    ax.grid(True, alpha=0.3, axis="y")
    for k, n in enumerate(params):
        ax = axes[k + 1]
        x = per[cs[0]][n]
        edges = np.unique(np.quantile(x, np.linspace(0, 1, 11))) if len(x) else np.zeros(0)
        if len(edges) < 2:
            continue
        mid = 0.5 * (edges[1:] + edges[:-1])
        for i, c in enumerate(cs):
            d = per[c]
            b = np.clip(np.searchsorted(edges, d[n], side="right") - 1, 0, len(edges) - 2)
            div = d["status"] == "diverged"
            frac = [np.mean(div[b == j]) if np.any(b == j) else np.nan for j in range(len(mid))]
            ax.plot(mid, frac, "o-", color=colors[i], label=LABELS.get(c, c))
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel(PARAMETER_LABELS.get(n, n))
        ax.set_title(f"fraction diverged vs {n} (deciles)", fontsize=10)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    _layout(fig, ["Kwan-Yeung and Spong on the same samples: "
                  + _title(spec, len(per[cs[0]]["status"]))], fontsize=10)
    return fig
