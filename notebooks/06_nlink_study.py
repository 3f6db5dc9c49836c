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
# # 6. Your own arm: its uncertainty, the certified bound, and a study of the three cases
#
# The paper's robustness claim is for *every* plant in a parameter box: if the bound
# $F \ge |f - f_0|$ holds over the box, then outside the boundary layer
# $\sigma_i\dot\sigma_i \le -\varepsilon_i|\sigma_i|$, so $\sigma$ reaches the layer and the
# links track. This notebook takes an arm from a URDF file, states its uncertainty per
# physical quantity (each link's mass, centre of mass and inertia, each motor inertia $J_i$
# and stiffness $K_i$), lets the library derive the controller's box from it, shows what
# the builder proved about that box, and runs a Monte Carlo study of Cases 1, 2 and 3 on
# the same sampled arms. The command-line twin of every cell is
# `flexjoint-drake montecarlo --model my_arm.urdf --case all --uncertainty ...`.

# %%
import json
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from flexjoint_drake import build_closed_loop, show_diagram
from flexjoint_drake.config import ConfigError
from flexjoint_drake.nlink import NLinkConfig, NLinkGains
from flexjoint_drake.nlink.uncertainty import Uncertainty, derive_box
from flexjoint_drake.rigid import PlanarTwoLinkParameters, planar_two_link_urdf
from flexjoint_drake.study import load_samples, run_study
from flexjoint_drake.study.arms import ArmStudySpec

# The test suite sets FLEXJOINT_NOTEBOOK_SHORT=1: 4 arms of 0.3 s instead of 100 of 4 s.
SHORT = os.environ.get("FLEXJOINT_NOTEBOOK_SHORT", "") not in ("", "0")
SAMPLES, T_FINAL = (4, 0.3) if SHORT else (100, 4.0)
WORKDIR = Path(tempfile.mkdtemp(prefix="flexjoint_study_"))

# %% [markdown]
# ## The arm
#
# Any serial chain of revolute joints in a URDF or SDFormat file will do (a root link
# without a joint to the world is welded to it; `--base-link` chooses another). Here a
# planar 2-link arm with a heavier first and a lighter second link than the built-in one,
# written to a file as a user's own description would be. The motors (J = 1 kg m^2) and
# springs (K = 20 N m/rad) are the command line's defaults (`--motor-inertia`,
# `--stiffness`).

# %%
urdf = WORKDIR / "my_arm.urdf"
urdf.write_text(planar_two_link_urdf(PlanarTwoLinkParameters(m1=1.2, m2=0.8, lc2=0.4, I2=0.05)))
uncertainty = Uncertainty.parse("mass=0.03,inertia=0.03,J=0.05,K=0.05")
spec = ArmStudySpec(samples=SAMPLES, seed=0, model=str(urdf), cases=(1, 2, 3),
                    uncertainty=uncertainty, options={"t_final": T_FINAL})
nominal = spec.nominal_arm()
reg = nominal.rigid.regressor_model
print(f"{nominal.n} joints, {reg.n_theta} base parameters theta_r:")
for name, value in zip(reg.names(), nominal.rigid.theta()):
    print(f"  {value:+.5f}  {name}")

# %% [markdown]
# ## From physical uncertainty to the controller's box
#
# The controller needs bounds on the *base* parameters $\theta_r$ (combinations of masses,
# first moments and inertias), on $J$ and on $K$. `derive_box` computes them by interval
# arithmetic over the per-link ranges, conservatively: every arm the sampler can draw lies
# inside. Each sampled arm is physical (positive mass, inertia satisfying the triangle
# inequalities) or is re-drawn; the study counts the re-draws.

# %%
box, record = derive_box(nominal, uncertainty, 2)
print(record["method"])
print("theta_r relative half-widths:", np.round(record["theta_relative_half_width"], 4))
print("J in", record["J_lower"], record["J_upper"], "; K in", record["K_lower"], record["K_upper"])

# %% [markdown]
# ## What the builder proves about the box
#
# For each case the diagram builder checks, before any sample runs:
#
# * **the bound F** (`f_bound="certified"`, the default): with
#   $\bar E = \sum_m |D_0^{-1} T_m| \Delta\theta_m$, if $\rho(\bar E) < 1$ then
#   $|j - j_0| \le (I - \bar E)^{-1} L$ for every plant in the box, a proof, checked at
#   every evaluation of a run (`flexjoint_drake/nlink/certified.py`). The build samples
#   configurations and refuses a box whose $\rho(\bar E)$ reaches 1;
# * **Case 3**: that $\hat D_1 = \hat K^{-1}\hat D$ stays invertible over the widened
#   projection box (for every $q$ on this arm: "certified"), and the boundary-layer width
#   $\delta$ per joint for which the layer's own loop is stable at every corner of the box
#   (`flexjoint_drake/nlink/layer.py`).

# %%
for case in spec.cases:
    built = spec.controller_record(case)
    line = f"Case {case}: F {built['bound']}, sampled max rho(E_bar) = {built['certificate_rho']:.3f}"
    if "boundary_layer" in built:
        layer = built["boundary_layer"]
        line += (f"; D1_hat invertible: {built['d1_hat_invertible']}; delta {layer['method']} "
                 f"{layer['delta']} (limits {np.round(layer['limit'], 1).tolist()})")
    print(line)
# E_bar is linear in the widths: the widest certifiable theta_r box is about 3 % / rho
rho = spec.controller_record(2)["certificate_rho"]
print(f"widest certifiable theta_r half-width on this arm: about {0.03 / rho:.1%} (sampled)")

# %% [markdown]
# A box wider than that is refused with the quantity that failed, rather than run with a
# bound that is not one (`--uncertified` runs the first-order bound with a warning):

# %%
try:
    ArmStudySpec(samples=2, seed=0, model=str(urdf), cases=(2,),
                 uncertainty=Uncertainty.parse("mass=0.3,inertia=0.3"),
                 options={"t_final": T_FINAL}).describe()
except ConfigError as exc:
    print("refused:", exc)

# %% [markdown]
# ## One closed loop of this arm, as a Drake diagram
#
# The same systems as the paper's one-link example, given this arm's regressor; here
# Case 3 with the derived box (the nominal arm as the plant).

# %%
box3, _ = derive_box(nominal, uncertainty, 3)
loop = build_closed_loop(NLinkConfig(nominal, nominal, gains=NLinkGains(case=3, gamma_inv=0.005),
                                     box=box3))
show_diagram(loop.diagram, hide_loggers=True)

# %% [markdown]
# ## The study: the three cases on the same sampled arms
#
# `run_study` is what `flexjoint-drake montecarlo` runs: batched ensembles (every sample's
# trajectory the same whatever its batch), one CSV row per sample and case, a summary, the
# figures; `backend="processes"` spreads the batches over worker processes. Each sample's
# reaching condition $\sigma_i\dot\sigma_i \le -\varepsilon_i|\sigma_i|$ outside the layer is
# measured along its run.

# %%
out = WORKDIR / "study"
summary = run_study(spec, out, backend="serial")
for case in spec.controllers:
    rc = summary["reaching_condition"][case]
    print(f"{case}: {summary['counts'][case]}; reaching condition held in {rc['held']} of "
          f"{rc['measured']} samples (largest violation {rc['largest_violation']:.3g})")
print(json.dumps(summary["study"]["controllers_built"]["case3"]["boundary_layer"]["delta"]))

# %% [markdown]
# The study's own figures: per case, the distributions of the metrics side by side, and the
# envelope of max over joints of |e1(t)| (median and quantiles over the samples).

# %%
display(Image(filename=str(out / "cases.png")))
display(Image(filename=str(out / "envelope.png")))

# %% [markdown]
# `samples.csv` holds every sampled physical parameter and every metric, per joint too;
# `load_samples` reads it back as columns, and `summary.json`'s `drivers` ranks the sampled
# quantities by their Spearman correlation with each metric. Here, per case, the quantity
# that drives the tracking error over the last second most, against that error. (On this
# arm and box no single quantity dominates: with 100 samples the strongest correlation
# is below 0.2 in every case; a wider range of one quantity would show up here.)

# %%
data = load_samples(out)
fig, axes = plt.subplots(1, len(spec.controllers), figsize=(13, 3.2))
for ax, case in zip(axes, spec.controllers):
    ranks = {k: v for k, v in summary["drivers"][case]["max_abs_e1_last_second"].items()
             if v is not None}
    driver = max(ranks, key=lambda k: abs(ranks[k])) if ranks else "J_1"
    rows = data["controller"] == case
    ax.semilogy(data[driver][rows], data["max_abs_e1_last_second"][rows], "o", alpha=0.6)
    ax.set_xlabel(driver + (f" (Spearman {ranks[driver]:+.2f})" if ranks else ""))
    ax.set_title(case)
    ax.grid(alpha=0.3)
axes[0].set_ylabel("max |e1|, last second [rad]")
fig.suptitle(f"{SAMPLES} sampled arms of {urdf.name}, {T_FINAL:g} s runs: what drives the error")
fig.tight_layout()
plt.show()
