# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     notebook_metadata_filter: -jupytext.text_representation.jupytext_version
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 4. Monte Carlo study over the parameter box
#
# Kwan & Yeung's design is *robust*: the controller only knows the nominal
# model and the box of uncertainty around it,
#
# $$I, J \in [0.9, 1.1], \quad MgL \in [5, 15], \quad k \in [2.5, 7.5],$$
#
# and the switching gain $k_s$ of (2.7), built from the bounds $F$ on
# $|f - f_0|$, guarantees the reaching condition $\sigma\dot\sigma \le
# -\varepsilon|\sigma|$ for **every** plant in the box (Section 2, Theorem).
# Notebook 1 ran one plant: the paper's, at the corner
# $I = J = 1.1$, $MgL = 15$, $k = 7.5$. This notebook checks the claim over the
# whole box: it draws true plants uniformly from the box, runs the same
# controller (same gains, same task $q_{1d} = 1 - e^{-t}$, same ripple
# $d = 0.5 \sin t$) on each, and asks
#
# 1. does any sample fail (diverge)?
# 2. how spread out is the tracking error $e_1(t)$ across the box (median and
#    5-95 % envelope)?
# 3. which parameter drives the worst case?
# 4. what do the worst samples look like (Fig. 1 panels), and does re-running
#    one sample alone give exactly its row of the study?
#
# Everything runs through `flexjoint_drake.study` (the same code as the
# command line `flexjoint-drake montecarlo`).

# %%
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from flexjoint_drake import (PAPER_BOX, TRUE_PLANT, KwanYeungConfig, PlantParameters,
                             SimulationOptions, show_diagram, simulate)
from flexjoint_drake.config import NAMES
from flexjoint_drake.ensemble import METRIC_NAMES, build_ensemble_system
from flexjoint_drake.plotting import plot_runs
from flexjoint_drake.study import (StudySpec, envelope, load_samples, run_study,
                                   sample_rows, sample_seed)

# The test suite sets FLEXJOINT_NOTEBOOK_SHORT=1: 24 samples of 5 s instead of
# 200 samples of the paper's 10 s (the reaching phase then is not over for most
# samples; the text below quotes the full run).
SHORT = os.environ.get("FLEXJOINT_NOTEBOOK_SHORT", "") not in ("", "0")
SAMPLES = 24 if SHORT else 200
T_FINAL = 5.0 if SHORT else 10.0

# The study's files go to a temporary directory (removed in the last cell).
WORKDIR = tempfile.TemporaryDirectory(prefix="flexjoint_mc_")
OUT = Path(WORKDIR.name) / "study"

# %% [markdown]
# ## The study specification
#
# A `StudySpec` is plain, frozen data: the number of samples, the study seed,
# one distribution per parameter, the controller(s) and a `KwanYeungConfig`
# that supplies everything except the true plant (box, gains, initial state,
# disturbance, trajectory, $t_{final}$). A parameter left out is `Uniform()`
# over the box. `TruncatedNormal(mean, std)` and `Fixed(value)` are the other
# choices. With `allow_outside_box=True` a distribution may also leave the box,
# where the theorem no longer holds.
#
# **Seeds.** Sample $i$ has its own seed, derived from (study seed, $i$) by
# numpy's `SeedSequence`, and parameter $j$ of that sample is drawn from
# `default_rng([sample_seed, j])`. So a sample's plant depends only on the
# study seed and its index. It does not depend on the number of samples, the
# batch size, the backend, or the distributions of the other parameters. The
# cell checks that: sample 5 of a 24-sample study is sample 5 of a
# 100 000-sample study, and fixing $k$ leaves $I$, $J$, $MgL$ of every sample
# unchanged.

# %%
base = KwanYeungConfig(simulation=SimulationOptions(t_final=T_FINAL))
spec = StudySpec(samples=SAMPLES, seed=0, base=base)   # uniform over PAPER_BOX
print(f"{spec.samples} samples, seed {spec.seed}, controllers {spec.controllers}, "
      f"t_final {spec.base.simulation.t_final:g} s, fixed RK3 step {spec.fixed_step:g} s")
for name in NAMES:
    d = spec.distributions[name]
    print(f"  {name:4s} {d}   (box [{getattr(PAPER_BOX.lower, name):g}, "
          f"{getattr(PAPER_BOX.upper, name):g}], paper's plant {getattr(TRUE_PLANT, name):g})")
print("first samples:")
for i in range(3):
    p = spec.sample_parameters(i)
    print(f"  {i}: seed {spec.sample_seed(i):20d}  " +
          "  ".join(f"{n} = {p[n]:.4f}" for n in NAMES))

big = spec.replace(samples=100_000)
fixed_k = spec.replace(distributions={"k": 5.0})
assert spec.sample_parameters(5) == big.sample_parameters(5)
assert spec.sample_seed(5) == sample_seed(0, 5)
assert all(spec.sample_parameters(i)[n] == fixed_k.sample_parameters(i)[n]
           for i in range(spec.samples) for n in ("I", "J", "MgL"))

# %% [markdown]
# ## The ensemble diagram: N samples in one Drake diagram
#
# The samples are not simulated one by one. A batch of $N$ plants is **one**
# diagram built from the same `LeafSystem`s as notebook 1, given a list of $N$
# plants (`build_ensemble_system`). Each port then carries $N$ copies of its
# signal, stacked signal by signal, and every calculation is one numpy
# operation over the batch. Python's per-step overhead is paid once per batch,
# not once per sample. The picture is the same loop as notebook 1, without
# log sinks: the default stepper (`stepper="numpy"`) reads $e_1$, $\sigma$,
# $u$ and $V$ from the ports at the log times itself. The reaching-time
# witness is left out: its event isolation would put extra step boundaries
# into every sample's integration.
#
# The table below the picture gives the port sizes for $N = 1$ and $N = 3$.
# Every signal is multiplied by $N$ except the desired trajectory $q_{1d}$,
# which all samples share. The batch is integrated with fixed-step RK3
# ($h = 2$ ms) instead of error control. With error control, one stiff sample
# would set the steps for all of them. With the fixed step, each sample's
# arithmetic is the same whatever batch it is in, so a sample gives bitwise the
# same result alone or in a batch of 1000. The step is a small numpy loop that
# repeats Drake's `RungeKutta3Integrator` operation for operation (bitwise the
# same results as Drake's `Simulator`, `stepper="simulator"`, which a test
# checks) at about half the cost for large batches.

# %%
three = [PlantParameters(**spec.sample_parameters(i)) for i in range(3)]
ensemble3 = build_ensemble_system(base, three)
ensemble1 = build_ensemble_system(base, three[:1])
show_diagram(ensemble3.diagram, options={"plant/split": "I/O"}, hide_loggers=True)

# %%
def port_sizes(diagram):
    return {(s.get_name(), s.get_output_port(j).get_name()): s.get_output_port(j).size()
            for s in diagram.GetSystems() for j in range(s.num_output_ports())}


n1, n3 = port_sizes(ensemble1.diagram), port_sizes(ensemble3.diagram)
print(f"{'system':12s} {'output port':16s} {'N = 1':>6s} {'N = 3':>6s}")
for (system, port), size in n1.items():
    print(f"{system:12s} {port:16s} {size:6d} {n3[system, port]:6d}")
assert all(n3[key] == 3 * n1[key] for key in n1 if key != ("trajectory", "q1d"))
assert ensemble3.batch_size == 3

# %% [markdown]
# ## Running the study
#
# `run_study(spec, out)` splits the samples into batches (contiguous index
# ranges), simulates each batch in one ensemble diagram and appends one CSV row
# per sample to `out/samples.csv`, always in index order. It keeps $e_1$ on a
# coarse grid (every 50 ms) in `e1_kwan_yeung.npy`. When the study completes
# it writes `summary.json` (counts, quantiles, worst samples, rank correlations),
# `envelope.csv` and three figures. A diverged sample (caught by the
# divergence guard) and a sample that raises become `diverged` and `error`
# rows, and the study goes on. An interrupted study continues with
# `resume=True`.
#
# The bar is tqdm's: a widget in Jupyter when `ipywidgets` is installed, the
# text bar otherwise (and in a terminal). This notebook uses the `serial`
# backend (in this process), which needs only a few seconds here. For
# thousands of samples, `backend="processes"` (a forkserver pool over all
# cores) or `backend="dask"` produce the same `samples.csv` byte for byte.

# %%
summary = run_study(spec, OUT, backend="serial", progress=True)
counts = summary["counts"]["kwan_yeung"]
timing = summary["timing"]
print(f"{counts['ok']} ok, {counts['diverged']} diverged, {counts['error']} error; "
      f"{timing['samples_this_run']} samples in {timing['wall_time_s']:.1f} s "
      f"({summary['samples_per_s']:.1f} samples/s, batch size {timing['batch_size']})")
print("files:", ", ".join(sorted(p.name for p in OUT.iterdir())))
rows = load_samples(OUT)  # {column: array}, one row per sample and controller
rows = {c: v[rows["controller"] == "kwan_yeung"] for c, v in rows.items()}
assert counts["diverged"] == 0 and counts["error"] == 0

# %% [markdown]
# ## The $e_1$ envelope
#
# The quantiles of $e_1(t)$ over the samples at every grid time: median, 25-75 %
# and 5-95 % bands, and the trace of the sample with the largest $|e_1|$ (red).
# The lower panel is the fraction of samples still running. It stays at 1:
# the divergence guard stopped no sample.
#
# What to see (full mode, 200 samples over 10 s): no sample diverges, as the
# theorem claims for plants in the box. The envelope is narrow: every sample
# lags like the paper's plant of notebook 1. $e_1$ falls to about $-0.78$ rad
# near $t = 2$ s (the worst sample to $-0.80$), comes back to about 0 by 6 s
# and stays there. Max $|e_1|$ only ranges from 0.76 to 0.80 rad over the whole
# box. The lag is set by the reaching dynamics, which come from the nominal
# model and the gains, much more than by the true plant. The spread is largest
# on the way back (3-5 s), where the plants differ in how fast the
# deflection $z$ catches up with $z_d$.
#
# %%
display(Image(filename=str(OUT / "e1_envelope.png")))

# %% [markdown]
# ## Metric histograms
#
# Per sample: max $|e_1|$ over the run and over its last second, RMS $e_1$,
# max $|u|$, the total variation of $u$ (a measure of chattering), the
# reaching time (first $|\sigma| \le \delta$, NaN if the run ends first) and
# the largest rise of the Lyapunov function $V$ of (2.9a) after reaching. The
# last panel gives the fraction of samples by status.
#
# The paper's Lyapunov argument (2.9b) says $V$ does not grow once the
# trajectory is inside the boundary layer, apart from the boundary-layer term
# $r\eta$ (notebook 2). The "rise of V after reaching" histogram is that check
# over the box. In full mode it is 0 for all 200 samples. Every sample reaches
# the layer, between 6.1 and 8.6 s, within the bound of about 25 s. By the
# last second $|e_1| \le 0.007$ rad. In short mode (5 s) no sample has
# reached the layer yet, so those two panels are empty.
#
# %%
display(Image(filename=str(OUT / "metric_histograms.png")))
q = summary["quantiles"]["kwan_yeung"]
for m in METRIC_NAMES:
    if q[m]["n"]:
        print(f"{m:24s} n {q[m]['n']:4d}   median {q[m]['q50']:10.4g}   95 % {q[m]['q95']:10.4g}"
              f"   max {q[m]['max']:10.4g}")
    else:
        print(f"{m:24s} n    0   (no sample reached the boundary layer)")

# %% [markdown]
# ## Which parameter drives the worst case?
#
# The package's figure plots every metric against every parameter. Each panel
# title gives the Spearman rank correlation $\rho$ (+1: the metric grows
# monotonically with the parameter). The smaller figure after it shows the
# metric that matters most, max $|e_1|$, against the two parameters that
# matter, with the worst samples marked.
#
# What to see (full mode): the inertias $I$, $J$ hardly matter
# ($|\rho| \lesssim 0.1$ for the tracking metrics; their range is only
# $\pm 10\%$). The **spring and the load** decide, and the worst case depends
# on the metric:
#
# - the largest lag (max $|e_1|$, RMS $e_1$) comes with a soft spring and a heavy
#   arm ($\rho \approx -0.7$ for $k$, $+0.7$ for $MgL$). A larger deflection
#   $z = q_2 - q_1 \approx MgL \sin q_1 / k$ must be built up to hold the link;
# - the reaching time and the residual error in the last second grow with the
#   stiffness ($\rho \approx +0.98$ for $k$). The worst sample there sits near
#   the paper's own corner $k = 7.5$: it reaches the layer last, so $e_1$ has the
#   least time to decay;
# - the peak torque grows with the load ($\rho \approx +0.87$ for $MgL$), and the
#   total variation of $u$ (chattering) with a soft spring ($\rho \approx -0.9$).
#
# So the paper's true plant is the worst case for the reaching time, but not for
# the tracking error.
#
# %%
display(Image(filename=str(OUT / "metric_vs_parameter.png")))

drivers = summary["drivers"]["kwan_yeung"]
print("Spearman rho with the parameters:")
for m in ("max_abs_e1", "max_abs_e1_last_second", "rms_e1", "max_abs_u", "tv_u"):
    print(f"  {m:24s} " + "  ".join(f"{n} {drivers[m][n]:+.2f}" for n in NAMES))

# %%
worst = summary["worst"]["kwan_yeung"]
picks = {}  # sample index -> why it is picked
for m in ("max_abs_e1", "max_abs_e1_last_second", "max_abs_u"):
    picks.setdefault(worst[m]["index"], f"worst {m}")

fig, axes = plt.subplots(1, 2, figsize=(11, 4))
for ax, (x, c) in zip(axes, (("k", "MgL"), ("MgL", "k"))):
    sc = ax.scatter(rows[x], rows["max_abs_e1"], c=rows[c], cmap="viridis", s=18)
    for i, why in picks.items():
        ax.annotate(f"{i}", (rows[x][i], rows["max_abs_e1"][i]), color="tab:red",
                    xytext=(4, 4), textcoords="offset points", fontsize=8)
        ax.plot(rows[x][i], rows["max_abs_e1"][i], "o", mfc="none", mec="tab:red", ms=9)
    ax.axvline(getattr(TRUE_PLANT, x), color="0.5", ls=":", label=f"paper's plant {x}")
    ax.set_xlabel(x)
    ax.set_ylabel("max |e1| [rad]")
    ax.set_title(f"max |e1| against {x} (colour: {c}, rho {drivers['max_abs_e1'][x]:+.2f})",
                 fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.colorbar(sc, ax=ax, label=c)
fig.tight_layout()

# %% [markdown]
# ## The worst samples, re-run alone
#
# The worst sample of a metric is stored with its index, seed and parameters.
# `spec.sample_parameters(index)` gives the same plant again (seeds!), so the
# sample can be re-run with the single-run `simulate` of notebook 1. That run
# uses error control and the reaching-time witness, and it logs every signal.
# The figure shows the worst samples of max $|e_1|$, of $|e_1|$ in the last
# second and of max $|u|$, together with the paper's plant. The panels are
# Fig. 1's (plus $V$, $\dot V$ and $\hat\theta$).
#
# What to see (full mode): the stiff sample that is worst in the last second
# (sample 123, $k = 7.44$) almost overlaps the paper's plant, its neighbour in
# the box. Both reach the layer last, at about 8.6 s. The worst max $|e_1|$
# sample (sample 120, $k = 2.69$, $MgL = 14.4$) lags a little more (0.80
# rad against 0.77 rad) but reaches the layer earlier, at 6.1 s. It also has
# the largest torque of the study, a spike of about 19 N m when it enters the
# layer (the paper's plant peaks at 14.6 N m). Its motor angle settles at
# 5.5 rad, because the soft spring needs a deflection $z \approx MgL\sin(1)/k
# \approx 4.5$ rad to hold the arm. In every run $e_1$ decays and $V$ stops
# growing once the run is in the layer, and $\hat\theta$ moves towards the
# sample's own $[I/k, MgL/k]$. (The dotted lines are the paper's plant's
# values.) In short mode the runs end at 5 s, before the layer is reached.
#
# %%
runs = [simulate(base.replace(plant=TRUE_PLANT), name="paper's plant")]
for i, why in picks.items():
    plant = PlantParameters(**spec.sample_parameters(i))
    run = simulate(base.replace(plant=plant),
                   name=f"sample {i} ({why}): k {plant.k:.2f}, MgL {plant.MgL:.1f}")
    runs.append(run)
    s = run.summary()
    # error-controlled run against the study's fixed-step row: integration error only
    assert np.isclose(s["max_abs_e1"]["whole"], rows["max_abs_e1"][i], rtol=1e-4)
    print(f"{run.name:55s} max|e1| {s['max_abs_e1']['whole']:.5f} rad (study row "
          f"{rows['max_abs_e1'][i]:.5f}), max|u| {np.max(np.abs(run['u'])):.2f} N m (row "
          f"{rows['max_abs_u'][i]:.2f})")
fig = plot_runs(runs, title="Worst samples of the Monte Carlo study, re-run alone "
                            f"({T_FINAL:g} s)")

# %% [markdown]
# The study also kept $e_1$ of every sample on its 50 ms grid. The re-runs
# fall on their own grid traces inside the envelope (the red trace of the
# envelope figure is the worst max $|e_1|$ sample).

# %%
t_grid, quant, alive = envelope(OUT, spec, "kwan_yeung")
e1_grid = np.load(OUT / "e1_kwan_yeung.npy")            # (grid times, samples), float32
fig, ax = plt.subplots(figsize=(9, 4))
ax.fill_between(t_grid, quant[0], quant[4], color="C0", alpha=0.2, label="5-95 % of the samples")
ax.plot(t_grid, quant[2], color="C0", label="median")
for k, (run, i) in enumerate(zip(runs[1:], picks)):
    ax.plot(run.t, run["e1"], color=f"C{k + 1}", lw=1, label=f"sample {i}, re-run")
    ax.plot(t_grid[::4], e1_grid[::4, i], "o", color=f"C{k + 1}", ms=3, mfc="none")
ax.plot(runs[0].t, runs[0]["e1"], "k--", lw=1, label="paper's plant")
ax.set_xlabel("time t [s]")
ax.set_ylabel("e1 [rad]")
ax.set_title("e1 envelope of the study; re-runs (lines) on the study's stored grid (circles)",
             fontsize=10)
ax.grid(True, alpha=0.3)
ax.legend(fontsize=7)
fig.tight_layout()

# %% [markdown]
# ## One sample alone reproduces its row exactly
#
# The single-run `simulate` agrees with the study to integration error (its
# steps are chosen by error control). `sample_rows(spec, index)` re-runs a
# sample the way the study ran it: the same fixed-step RK3 in an ensemble of
# $N = 1$, with the parameters drawn again from the sample's seed. Because a
# sample's arithmetic does not depend on its batch, the row it returns is
# **identical, character for character**, to the sample's line in
# `samples.csv`, though the study ran it inside a batch of all the samples.
# A suspicious sample of a large study can therefore be re-examined alone,
# without keeping anything but the spec.

# %%
lines = (OUT / "samples.csv").read_text().splitlines(keepends=True)
header = lines[0].strip().split(",")
i = worst["max_abs_e1"]["index"]
stored = "".join(line for line in lines[1:] if line.split(",")[0] == str(i))
alone = sample_rows(spec, i)  # one row per controller of the spec
print("samples.csv:", stored, end="")
print("alone:      ", alone, end="")
assert alone == stored
row = dict(zip(header, alone.strip().split(",")))
print("\n".join(f"  {c:24s} {row[c]}" for c in ("index", "seed", "status", *NAMES, "max_abs_e1",
                                                 "reaching_time")))

# %% [markdown]
# ## Try it
#
# Change the spec and re-run the notebook: more samples; a
# `TruncatedNormal(mean, std)` for $k$ (imported from
# `flexjoint_drake.study`); `controllers=("kwan_yeung", "spong")` to run
# Spong's controller on the same samples (notebook 3: it diverges on soft
# joints); or `Uniform(lo, hi)` reaching outside the box with
# `allow_outside_box=True`, to see where the robustness guarantee runs out.
# The command line does the same:
# `flexjoint-drake montecarlo --samples 1000 --out DIR`.

# %%
WORKDIR.cleanup()
