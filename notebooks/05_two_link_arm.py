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
# # 5. An n-link arm: the three cases of the paper on a planar 2-link arm (and a URDF arm)
#
# Section 2 of Kwan & Yeung (1993) is written for $n$ links and three cases:
#
# | case | stiffness | Step 1 (reference $z_d$) | adaptation | Lyapunov function |
# |---|---|---|---|---|
# | 1 | $K$ known, diagonal | (2.3a) $z_d = K^{-1}(\hat D a + \hat C v + \hat G - K_D r)$ | (2.3b) $\dot{\hat\theta} = -\Gamma^{-1}Y^T r$ | (2.9a) |
# | 2 | $K = kI$, $k$ unknown | (2.14a) same without $K^{-1}$, $\theta = \theta_r/k$ | (2.14b) | (2.9a) divided by $k$ |
# | 3 | $K$ diagonal, unknown | (2.16) Craig: $z_d = \hat D_1(\ddot q_{1d} - K_v\dot e_1 - K_p e_1) + \hat C_1\dot q_1 + \hat G_1$ | (2.23) with projection | (2.21) $\tfrac12 x^TPx + \tfrac12\tilde\theta^T\Gamma\tilde\theta$ |
#
# Steps 2 and 3 (the sliding law (2.7) on $\sigma = \dot\eta + \Phi\eta$, $\eta = z - z_d$,
# and the stability argument in sliding) are the same for all three.
#
# Nothing here is typed per robot: the rigid dynamics $D, C, G$ come from a URDF
# through Drake's `MultibodyPlant`, the linear parametrization $Y\theta$ is
# derived by machine (a Newton-Euler regressor reduced to base parameters),
# and the time derivatives that the controller needs ($\dot z_d$, $\ddot z_d$,
# with the link jerk eliminated through the model) come from exact Taylor jets
# of that regressor.

# %%
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display

from flexjoint_drake import show_diagram
from flexjoint_drake.animation import animate_arm, plot_arm_strobe
from flexjoint_drake.nlink import simulate_nlink
from flexjoint_drake.two_link_example import (CASES, build_example, example_arms,
                                           plot_cases)
from flexjoint_drake.rigid import MultibodyArm, planar_two_link_urdf

# The test suite sets FLEXJOINT_NOTEBOOK_SHORT=1: 0.3 s per case instead of 8 s.
SHORT = os.environ.get("FLEXJOINT_NOTEBOOK_SHORT", "") not in ("", "0")
T_FINAL = 0.3 if SHORT else 8.0
WORKDIR = tempfile.TemporaryDirectory(prefix="flexjoint_nlink_")

# %% [markdown]
# ## The arm and its machine-derived regressor
#
# `MultibodyArm` parses the URDF with Drake's `Parser` (here the planar 2-link
# arm of `flexjoint_drake.rigid.planar`; any serial chain of revolute joints
# works, e.g. `MultibodyArm.from_file("arm.urdf")`). Its `regressor_model`
# gives $Y(q, \dot q, v, a)$ with $Y\theta = D(q)a + C(q,\dot q)v + G(q)$ and
# the base parameters $\theta$. The cell checks $Y\theta$ against Drake's own
# inverse dynamics at random points.

# %%
true_arm, nominal_arm, box = example_arms(2)
arm = nominal_arm.rigid
reg = arm.regressor_model
print(f"{arm.n} joints, {reg.n_theta} base parameters (derived in {reg.derivation_time * 1e3:.0f} ms):")
for name, value in zip(reg.names(), arm.theta()):
    print(f"  {value:+.5f}  {name}")
rng = np.random.default_rng(0)
q, qd, a = rng.uniform(-1, 1, (3, 5, arm.n))
tau_drake = np.array([arm.mass_matrix(q[i]) @ a[i] + arm.coriolis_times(q[i], qd[i], qd[i]) + arm.gravity(q[i])
                      for i in range(5)])
tau_regressor = np.einsum("sip,p->si", reg(q, qd, qd, a), arm.theta())
print("max |Y theta - (D a + C v + G)| =", np.abs(tau_regressor - tau_drake).max())

# %% [markdown]
# ## The closed loop as a Drake diagram
#
# The same systems as the one-link example's, for every case and every arm: the
# `FlexibleJointPlant` (2.1)-(2.2), the trajectory and ripple sources, the
# `AdaptiveEstimator` (the case's adaptation law and the tracking errors), the
# `ReferenceGenerator` ($z_d$, $\dot z_d$, $\ddot z_{d,0}$ and the bound
# $F \ge |f - f_0|$), the `SlidingController` (2.7), and the `LyapunovMonitor`
# of the case. Given the arm's `regressor=`, each runs that arm's law. Here is Case 3.

# %%
system3, _ = build_example(3)
show_diagram(system3.diagram, hide_loggers=True)

# %% [markdown]
# ## The example: rest-to-rest moves with parameter uncertainty and torque ripple
#
# One true arm for all three cases (`flexjoint_drake.two_link_example`): link
# masses +1.5 % and link-1 inertia +1.4 % against the model, motor inertias
# +3 %, $K = 21 I$ N m/rad, ripple $d_i = 0.5\sin(t + i)$ N m. Case 1 is told
# $K$; Case 2 knows only $k \in [18, 22]$ (and that $K = kI$); Case 3 knows
# only each $K_i \in [18.8, 21.2]$. Case 3 gets narrower bounds because its
# parameter box (each row of $K^{-1}(Da + Cv + G)$ with its own unknown
# $1/K_i$) is looser: on Case 2's box the estimated $\hat D_1$ could turn
# singular near the stretched arm, which the builder detects and refuses.
# The arm starts at rest with the motors pre-tensioned against gravity.

# %%
results = {}
for case in CASES:
    system, ctx = build_example(case)
    results[case] = (simulate_nlink(system, T_FINAL, ctx), system)
    print(f"Case {case}:")
    print(results[case][0].table())
fig = plot_cases(results)
plt.show()

# %% [markdown]
# What the figure shows: in all three cases the links follow the moves to a
# fraction of a degree despite the wrong model and the ripple. Cases 1 and 2
# feed back the torque-level error $K K_D r$; Case 3's Craig law feeds back
# $\hat D_1 (K_v \dot e_1 + K_p e_1)$ through the estimated inertia and needs
# larger $K_p$, $K_v$ (here 100 and 20). Even so, over the full 8 s run
# Case 3 keeps an error of about $2\cdot10^{-3}$ rad (0.1 degree) on joint 1,
# against $10^{-6}$ rad for Cases 1 and 2: its error dynamics (2.19),
# $\ddot e_1 + K_v\dot e_1 + K_p e_1 = \hat D_1^{-1} Y_1\tilde\theta$, are driven
# by the parameter error, which Craig's law removes slowly at this gain (in 3 s
# runs, a 40x larger $\Gamma^{-1}$ lowers it by a third at 2.3x the peak
# torque). $\sigma$ leaves the boundary layer only in the first instants (the
# start is not on the surface).
#
# ## Step 3 per case: $V$ is non-increasing in sliding, up to the boundary-layer term
#
# Each monitor computes its case's $V$ and the exact $\dot V$ along the plant,
# split into the part the theorem says is $\le 0$ and the boundary-layer term
# ($r^T\eta$ in Case 2, $r^T K\eta$ in Case 1, $w^T\eta$ with
# $w = \hat D_1^{-T}B^TPx$ in Case 3).

# %%
fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
for ax, case in zip(axes, CASES):
    res = results[case][0]
    lyap = res.ports["lyapunov"]
    ax.plot(res.t, lyap[:, 1] - lyap[:, 2], label=r"$\dot V$ - boundary-layer term (theorem: $\leq 0$)")
    ax.plot(res.t, lyap[:, 2], label="boundary-layer term")
    ax.set_title(f"Case {case}")
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
    print(f"Case {case}: largest (V' - boundary term) = {np.max(lyap[:, 1] - lyap[:, 2]):.3g}")
    assert np.max(lyap[:, 1] - lyap[:, 2]) <= 1e-9
axes[0].legend(fontsize=7)
plt.show()

# %% [markdown]
# ## The arm moving
#
# Drake's Meshcat plays the Case 3 run (the desired motion as a translucent
# ghost). The page is saved as one self-contained HTML file and shown inline;
# `anim.meshcat.web_url()` gives the live viewer while the kernel runs. Below
# it, a strobe picture of the same run with matplotlib.

# %%
res3 = results[3][0]
q1d = res3.block("q1d", 0)
anim = animate_arm(planar_two_link_urdf(), res3.t, res3.q1, q_ghost=q1d,
                   html_path=Path(WORKDIR.name) / "two_link_case3.html")
print(f"saved {anim.html_path} ({Path(anim.html_path).stat().st_size / 1e6:.1f} MB)")
display(anim.iframe())

# %%
fig, ax = plt.subplots(figsize=(5, 4))
plot_arm_strobe(planar_two_link_urdf(), res3.t, res3.q1, ax=ax, count=6, q_ghost=q1d)
plt.show()

# %% [markdown]
# ## A URDF arm: the 7-joint chain
#
# The same builder takes any serial revolute arm. `MultibodyArm.chain7()` is an
# iiwa-like 7-joint chain shipped as URDF. The cell derives its regressor and
# evaluates the Case 2 closed loop's time derivatives once (a run of the 7-joint
# arm is left to `flexjoint-drake simulate --model-file ...`, see the README).

# %%
import time

from flexjoint_drake.nlink import NLinkBox, NLinkGains, build_nlink_diagram
from flexjoint_drake.rigid import FlexibleArm

start = time.perf_counter()
chain = MultibodyArm.chain7()
nominal7 = FlexibleArm(chain, J=np.ones(7), K=200.0)
theta7 = chain.theta()
system7 = build_nlink_diagram(nominal7, nominal7, box=NLinkBox.around(theta7, nominal7.J, 200.0, 0.02, 0.05, 0.1),
                              gains=NLinkGains(case=2))
print(f"7 joints, {chain.regressor_model.n_theta} base parameters, built in {time.perf_counter() - start:.1f} s")
ctx7 = system7.create_context(q1=np.full(7, 0.1))
start = time.perf_counter()
xdot = system7.diagram.EvalTimeDerivatives(ctx7).CopyToVector()
print(f"one derivative evaluation of the 7-joint loop: {1e3 * (time.perf_counter() - start):.1f} ms;"
      f" finite: {np.all(np.isfinite(xdot))}")

# %%
WORKDIR.cleanup()
