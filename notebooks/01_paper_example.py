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
# # 1. The paper's example: one flexible joint under the Kwan-Yeung controller
#
# Kwan & Yeung (1993), Section 3: one link on an elastic joint,
#
# $$I\ddot q_1 + MgL\sin q_1 = k(q_2 - q_1) \quad (3.1a), \qquad
#   J\ddot q_2 - k(q_1 - q_2) = u + d \quad (3.1b),$$
#
# with a very soft spring (true $k = 7.5$ N m/rad, nominal $k_0 = 5$), every
# parameter uncertain (the true plant is the corner nominal + uncertainty of the
# parameter box), and a torque ripple $d = 0.5\sin t$ N m. The link must follow
# $q_{1d} = 1 - e^{-t}$.
#
# The controller has the paper's three steps, and each step is one Drake
# `LeafSystem` of this package:
#
# | step | system | equations |
# |---|---|---|
# | 1. adaptive reference $z_d$ for $z = q_2 - q_1$ | `AdaptiveEstimator` ($\hat\theta$, tracking errors), `ReferenceGenerator` ($z_d$) | (2.14b), (3.3) |
# | 2. sliding control drives $\eta = z - z_d$ to 0 | `SlidingController` | (3.4), (3.5), (2.7) |
# | 3. Lyapunov function of the reduced loop | `LyapunovMonitor` (a side branch, for plots and tests) | (2.9a), (2.9b) |
#
# This notebook builds that diagram system by system, draws it, simulates it,
# plots the panels of the paper's Fig. 1, and then changes one gain.

# %%
import os

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from flexjoint_drake import (AdaptiveEstimator, DesiredTrajectory, DisturbanceSource,
                             FlexibleJointPlant, KwanYeungConfig, KwanYeungDiagram,
                             LyapunovMonitor, ReferenceGenerator, SimulationOptions,
                             SlidingController, show_diagram, simulate)
from flexjoint_drake.diagram import LOGGED_PORTS
from flexjoint_drake.plotting import plot_runs

# The test suite sets FLEXJOINT_NOTEBOOK_SHORT=1 to run this notebook quickly
# (shorter runs); leave it unset to see the paper's full 10 s.
SHORT = os.environ.get("FLEXJOINT_NOTEBOOK_SHORT", "") not in ("", "0")
T_FINAL = 5.0 if SHORT else 10.0

# %% [markdown]
# ## The configuration
#
# `KwanYeungConfig()` is the paper's example: nominal model $I_0 = J_0 = 1$,
# $(MgL)_0 = 10$, $k_0 = 5$; uncertainties $\Delta I = \Delta J = 0.1$,
# $\Delta MgL = 5$, $\Delta k = 2.5$; gains $k_D = 10$, $\lambda = 1$,
# $g_1 = 1$, $g_2 = 80$, $\phi = 25$, boundary layer $\delta = 0.1$ rad/s.
# The print does not give the initial state; the default starts at rest,
# $q_1 = \dot q_1 = q_2 = \dot q_2 = 0$, with $\hat\theta(0)$ at the nominal
# $\theta_0 = [I_0/k_0, (MgL)_0/k_0]$.

# %%
config = KwanYeungConfig(simulation=SimulationOptions(t_final=T_FINAL))
print("true plant:   ", config.plant)
print("nominal model:", config.box.nominal)
print("gains:        ", config.gains)

# %% [markdown]
# ## Building the diagram, system by system
#
# Each system is constructed from a piece of the configuration and added under a
# name; the wires are the signals of the paper. (`flexjoint_drake.add_kwan_yeung`
# does exactly this; it is written out here so you can see and change it.)

# %%
builder = DiagramBuilder()
g, box = config.gains, config.box
plant = builder.AddNamedSystem("plant", FlexibleJointPlant(config.plant))          # (3.1)
trajectory = builder.AddNamedSystem("trajectory", DesiredTrajectory(config.trajectory))
disturbance = builder.AddNamedSystem("disturbance", DisturbanceSource(config.disturbance))
estimator = builder.AddNamedSystem("estimator", AdaptiveEstimator(g, config.theta_hat0))  # (2.14b)
reference = builder.AddNamedSystem("reference", ReferenceGenerator(g, box))        # (3.3)
controller = builder.AddNamedSystem("controller", SlidingController(g, box))       # (3.4)-(3.5), (2.7)
monitor = builder.AddNamedSystem("monitor", LyapunovMonitor(g))                    # (2.9)


def wire(src, output, dst, input_):
    builder.Connect(src.GetOutputPort(output), dst.GetInputPort(input_))


# Step 1: tracking errors and theta_hat from the desired trajectory and the measurement.
wire(trajectory, "q1d", estimator, "q1d")
wire(plant, "measurement", estimator, "measurement")
# ... and the reference zd (with its derivatives) built from them.
wire(plant, "measurement", reference, "measurement")
wire(trajectory, "q1d", reference, "q1d")
wire(estimator, "theta_hat", reference, "theta_hat")
wire(estimator, "adaptation", reference, "adaptation")
# Step 2: the sliding controller closes the loop through the motor torque u.
wire(plant, "measurement", controller, "measurement")
wire(reference, "zd", controller, "zd")
wire(disturbance, "d_bound", controller, "d_bound")
wire(controller, "u", plant, "u")
wire(disturbance, "d", plant, "d")
# Step 3: the Lyapunov monitor reads the loop (it needs the true parameters, which
# only the plant knows; the controller never sees them).
wire(plant, "measurement", monitor, "measurement")
wire(estimator, "tracking_error", monitor, "tracking_error")
wire(estimator, "theta_hat", monitor, "theta_hat")
wire(controller, "sliding", monitor, "sliding")
wire(plant, "true_parameters", monitor, "true_parameters")

# Log the ports that simulate() turns into named signals.
systems = dict(plant=plant, trajectory=trajectory, disturbance=disturbance, estimator=estimator,
               reference=reference, controller=controller, monitor=monitor)
logs = {name: LogVectorOutput(systems[system].GetOutputPort(port), builder,
                              config.simulation.log_period)
        for name, (system, port) in LOGGED_PORTS.items()}
diagram = builder.Build()
diagram.set_name("kwan_yeung")

# %% [markdown]
# ## The picture
#
# Drake describes the diagram in Graphviz; `show_diagram` renders it here (with
# the pip package `pygraphviz`, no system Graphviz needed). Each box is one
# system (class name, then the name it was added under) with its input ports on
# the left and output ports on the right. The plant is split in two nodes, its
# outputs on the far left and its inputs on the far right, so the feedback loop
# reads left to right: measurement $\to$ estimator $\to$ reference generator
# $\to$ sliding controller $\to u \to$ plant. The loggers are hidden
# (`hide_loggers=False` shows them); the Lyapunov monitor only listens.

# %%
show_diagram(diagram, options={"plant/split": "I/O"}, hide_loggers=True)

# %% [markdown]
# ## Simulating
#
# `simulate` runs a diagram with Drake's `Simulator` (error-controlled
# Runge-Kutta 3) and collects the logs. It normally builds the diagram itself
# from the configuration; here it is handed the diagram built above. The
# reaching time is the first time $|\sigma| \le \delta$, found by a witness
# function in the `SlidingController`.

# %%
handmade = KwanYeungDiagram(diagram=diagram, config=config, logs=logs, **systems)
paper = simulate(config, name="paper", system=handmade)
print(paper.table())

# The same run from the package's own wiring gives the same numbers.
packaged = simulate(config, name="add_kwan_yeung")
assert np.allclose(paper["q1"], packaged["q1"], rtol=0, atol=1e-12)
assert np.allclose(paper["u"], packaged["u"], rtol=0, atol=1e-9)

# %% [markdown]
# ## Fig. 1
#
# The first five panels are the paper's Fig. 1: link angle $q_1$ against
# $q_{1d}$, motor angle $q_2$, tracking error $e_1 = q_1 - q_{1d}$, torque $u$
# of (2.7) with $\mathrm{sat}(\sigma/\delta)$, and the sliding variable
# $\sigma = \dot\eta + \phi\eta$ of (3.4). The last three panels are not in the
# paper: the Lyapunov function $V$ of (2.9a), its derivative with the
# boundary-layer term $r\eta$, and the estimates $\hat\theta$ of (2.14b).
#
# What to see: starting from rest, $z_d(0) \approx 10$ rad while $z(0) = 0$,
# so $\sigma(0) = -250$ rad/s, far outside the boundary layer. The switching
# gain only guarantees the reaching condition $\sigma\dot\sigma \le
# -\varepsilon|\sigma|$ with $\varepsilon = 10$, so the reaching phase is long
# (at most $(|\sigma(0)| - \delta)/\varepsilon \approx 25$ s; here about
# 8.6 s, dotted line). During it the link lags ($|e_1|$ up to about 0.8 rad)
# and $V$ grows; once $\sigma$ is in the layer, $e_1$ and $V$ decay, and the
# torque settles near the static value that holds the arm against gravity.

# %%
fig = plot_runs([paper])

# %% [markdown]
# ## Change a gain and see the effect
#
# The reaching margin $\varepsilon$ (the "+ 10" in the print's $k_s$) sets how
# fast $\sigma$ must approach the layer. Raising it from 10 to 40 shortens the
# reaching phase roughly four-fold (bound $\approx 6$ s, actual about 2.7 s)
# and with it the tracking error, but the switching gain $k_s$, and so the
# torque, grows with it. Edit `eps` (or any other field of `Gains`: `phi`,
# `delta`, `k_D`, `lam`, `gamma_inv`) and re-run the cell.
# `replace` validates the new value: a negative gain raises a `ConfigError`.

# %%
faster = simulate(config.replace(gains=config.gains.replace(eps=40.0)), name="eps = 40")
print(faster.table())
fig = plot_runs([paper, faster], title="Kwan & Yeung Fig. 1 with a larger reaching margin")

# %%
for run in (paper, faster):
    s = run.summary()
    reach = "not reached" if s["reaching_time"] is None else f"{s['reaching_time']:.2f} s"
    print(f"{run.name:28s} reaching time {reach:>11s}   max |e1| {s['max_abs_e1']['whole']:.3f} rad"
          f"   torque range [{s['u_range'][0]:.1f}, {s['u_range'][1]:.1f}] N m")
assert faster.summary()["u_range"][0] < paper.summary()["u_range"][0]  # the price: more torque
