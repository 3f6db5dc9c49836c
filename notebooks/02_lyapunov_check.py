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
# # 2. Checking the Lyapunov argument along a simulated run
#
# Step 3 of Kwan & Yeung (1993): once the system slides ($\sigma = 0$, so
# $\eta = z - z_d \to 0$), the link subsystem is the rigid adaptive loop, whose
# Lyapunov function (2.9a) is, for the one-link example (Case 2, $\theta =
# [I/k, MgL/k]$, $\tilde\theta = \hat\theta - \theta$, $P = 2\lambda k_D$),
#
# $$V = \tfrac12 \tfrac{I}{k} r^2 + \lambda k_D e_1^2
#       + \tfrac12\left(\tilde\theta_1^2/g_1 + \tilde\theta_2^2/g_2\right).$$
#
# Along the plant, exactly (the adaptation law (2.14b) cancels the
# $\tilde\theta$ terms),
#
# $$\dot V = \underbrace{-k_D \dot e_1^2 - k_D\lambda^2 e_1^2}_{(2.9b),\ \le 0}
#            + \; r\eta .$$
#
# In ideal sliding $\eta = 0$ and $V$ cannot rise. With the boundary layer
# $\mathrm{sat}(\sigma/\delta)$ that the paper simulates, $|\eta| \le
# \delta/\phi$ after the transient and $r\eta$ can make $V$ rise a little
# (Remark 2). Before sliding starts (the reaching phase) nothing keeps $V$ down.
#
# This notebook checks each of these statements on simulated runs, with the
# `LyapunovMonitor` system that computes $V$, $\dot V$ and $r\eta$ from the
# loop's signals (and the true parameters, which the controller never sees).

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from flexjoint_drake import (Gains, InitialState, KwanYeungConfig, LyapunovIncreaseError,
                             SimulationOptions, assert_lyapunov_nonincreasing,
                             build_kwan_yeung_diagram, dead_zone_radius, show_diagram,
                             simulate)
from flexjoint_drake.simulation import SIGN_FIXED_STEP
from flexjoint_drake.testing import boundary_layer_allowance

# The test suite sets FLEXJOINT_NOTEBOOK_SHORT=1: the fixed-step sgn run is the
# expensive one, so the sat-versus-sgn comparison gets shorter.
SHORT = os.environ.get("FLEXJOINT_NOTEBOOK_SHORT", "") not in ("", "0")
T_COMPARE = 1.0 if SHORT else 3.0


def integral(t, y):
    """Trapezoidal integral of samples y(t)."""
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


# %% [markdown]
# The monitor is a side branch of the closed loop: it reads the tracking
# errors and $\hat\theta$ from the estimator, $\eta$ from the controller's
# `sliding` port and the true parameters from the plant, and feeds nothing back.

# %%
show_diagram(build_kwan_yeung_diagram().diagram, options={"plant/split": "I/O"})

# %% [markdown]
# ## V and V' along the paper's run
#
# The paper's example from rest (10 s; cheap, so not shortened under test).
# First a machine check of the formula: the $\dot V$ the monitor reports must be
# the time derivative of the $V$ it reports. A central difference of the logged
# $V$ (every 10 ms) agrees with it to about $10^{-3}$, the size of the
# difference's own $O(h^2)$ error, against $|\dot V|$ up to about 6.

# %%
paper = simulate(KwanYeungConfig(), name="paper")
t, V, V_dot, r_eta = paper.t, paper["V"], paper["V_dot"], paper["r_eta"]
g = paper.config.gains
negative_part = -g.k_D * paper["e1_dot"] ** 2 - g.k_D * g.lam ** 2 * paper["e1"] ** 2  # (2.9b)

dV_dt = (V[2:] - V[:-2]) / (t[2:] - t[:-2])
print(f"max |V' - dV/dt (central difference)| = {np.max(np.abs(V_dot[1:-1] - dV_dt)):.1e}"
      f"   (max |V'| = {np.max(np.abs(V_dot)):.2f})")
assert np.max(np.abs(V_dot[1:-1] - dV_dt)) < 5e-3
assert np.allclose(V_dot, negative_part + r_eta, rtol=0, atol=1e-12)

# %%
fig, (ax_v, ax_d) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
ax_v.semilogy(t, V, label="V (2.9a)")
ax_v.set_ylabel("V")
ax_d.plot(t, V_dot, label="V' (monitor)")
ax_d.plot(t[1:-1], dV_dt, "k:", lw=1.5, label="dV/dt, central difference of logged V")
ax_d.plot(t, negative_part, "--", label="-k_D e1'^2 - k_D lambda^2 e1^2   (2.9b)")
ax_d.plot(t, r_eta, "--", label="r eta  (boundary-layer / reaching term)")
ax_d.set_ylabel("rate [1/s]")
ax_d.set_xlabel("time t [s]")
for ax in (ax_v, ax_d):
    ax.axvline(paper.reaching_time, color="0.4", ls=":", lw=1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
ax_v.set_title(f"paper's run from rest; dotted: reaching time {paper.reaching_time:.2f} s")
fig.tight_layout()

# %% [markdown]
# What you see: during the reaching phase (left of the dotted line) $\eta$ is
# far from 0 and $r\eta$ dominates; $V$ grows by a factor of about 80 before
# it falls. The (2.9b) part is never positive. After reaching, $r\eta$ is tiny
# and $V'$ is the (2.9b) part: $V$ only decreases.

# %% [markdown]
# ## The reaching time, from the witness function
#
# The `SlidingController` carries a Drake witness function on $|\sigma| -
# \delta$; the simulator locates its zero crossing to the integration accuracy,
# independently of the logging period. The switching gain $k_s$ is built so
# that the reaching condition $\sigma\dot\sigma \le -\varepsilon|\sigma|$
# holds for every plant in the parameter box ((2.7) and its $k_s$), so
# $|\sigma(t)| \le |\sigma(0)| - \varepsilon t$ until the layer is reached, and
# the reaching time is at most $(|\sigma(0)| - \delta)/\varepsilon$.

# %%
sigma = paper["sigma"]
t_reach = paper.reaching_time
first_logged = t[np.argmax(np.abs(sigma) <= g.delta)]
bound = (abs(sigma[0]) - g.delta) / g.eps
print(f"sigma(0) = {sigma[0]:.1f} rad/s")
print(f"reaching time: witness {t_reach:.4f} s, first logged sample in the layer {first_logged:.2f} s, "
      f"bound (|sigma(0)| - delta)/eps = {bound:.2f} s")
assert abs(first_logged - t_reach) <= paper.config.simulation.log_period + 1e-9
before = t < t_reach
assert np.all(np.abs(sigma[before]) <= abs(sigma[0]) - g.eps * t[before] + 1e-6)  # reaching condition

fig, ax = plt.subplots(figsize=(9, 3.5))
ax.semilogy(t, np.abs(sigma), label="|sigma|")
ax.semilogy(t[before], abs(sigma[0]) - g.eps * t[before], "k--", lw=1,
            label="|sigma(0)| - eps t  (slowest approach the reaching condition allows)")
ax.axhline(g.delta, color="0.5", lw=1, label=f"boundary layer delta = {g.delta}")
ax.axvline(t_reach, color="0.4", ls=":", lw=1, label=f"reaching time (witness) {t_reach:.2f} s")
ax.set_xlabel("time t [s]")
ax.set_ylabel("|sigma| [rad/s]")
ax.grid(True, alpha=0.3)
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## The assertion a test makes
#
# `flexjoint_drake.testing.assert_lyapunov_nonincreasing` checks
# $V(t_2) \le V(t_1) + \text{atol}$ for all $t_1 \le t_2$ in a window, and says
# when and by how much $V$ rose if it fails. Over the whole run it fails, as it
# should: the Lyapunov argument says nothing about the reaching phase.

# %%
try:
    assert_lyapunov_nonincreasing(paper)
except LyapunovIncreaseError as exc:
    print("whole run:", exc)
else:
    raise AssertionError("V should rise during the reaching phase")


# %% [markdown]
# After reaching, the tolerance has to cover the boundary layer: the only
# positive term in $\dot V$ is $r\eta$, so between any $t_1 \le t_2$ in the
# window $V$ can rise by at most $\int \max(r\eta, 0)\,dt$ over the window. That
# integral, computed from the same run, is the tolerance; in ideal sliding
# ($\eta = 0$) it is zero. The cell below is a pytest test as you would write it
# in `tests/`; here it is just called.

# %%
def test_lyapunov_nonincreasing_after_reaching():
    result = simulate(KwanYeungConfig(), name="paper")
    assert_lyapunov_nonincreasing(result, after_reaching=True,
                                  atol=boundary_layer_allowance(result))


test_lyapunov_nonincreasing_after_reaching()
print(f"passed; allowance {boundary_layer_allowance(paper):.1e} "
      f"(r eta is never positive after reaching on this run)")

# %% [markdown]
# ## Starting in sliding: sat versus sgn
#
# To look at the sliding regime itself, start on the surface ($\sigma(0) = 0$:
# `InitialState(on_surface=True)`, with the link on the trajectory). Compare
# the ideal switching $\mathrm{sgn}(\sigma)$ of (2.7) with
# $\mathrm{sat}(\sigma/\delta)$ for three layer widths. The sgn run is
# integrated with a fixed step (`SIGN_FIXED_STEP` = 0.2 ms): no error-controlled
# integrator can follow a discontinuity that switches at every step. Its state
# chatters in a band $|\sigma| = O(k_s h)$ around the surface, a discrete
# version of the ideal sliding motion.

# %%
on_surface = InitialState(q1dot=1.0, on_surface=True)
options = SimulationOptions(t_final=T_COMPARE, log_period=1e-3)
cases = {"sgn": Gains(switching="sign"), "sat, delta = 0.1 (paper)": Gains(delta=0.1),
         "sat, delta = 1": Gains(delta=1.0), "sat, delta = 20": Gains(delta=20.0)}
runs = {name: simulate(KwanYeungConfig(gains=gains, initial=on_surface, simulation=options),
                       name=name) for name, gains in cases.items()}

T0 = 0.2  # skip the first 0.2 s: the adaptation transient is the same for all
print(f"{'run':26s} {'chattering':>14s} {'max |eta|':>10s} {'delta/phi':>10s} "
      f"{'late |e1|':>9s} {'V rise':>9s} {'allowance':>9s}")
for name, run in runs.items():
    w = run.t >= T0
    gains = run.config.gains
    chatter = np.sum(np.abs(np.diff(run["u"][w]))) / (run.t[w][-1] - run.t[w][0])
    rise = run.summary()["V"]["max_rise_after_reaching"]
    layer = "-" if gains.switching == "sign" else f"{gains.delta / gains.phi:.1e}"
    late = run.t >= run.t[-1] - (run.t[-1] - T0) / 3  # the last third of the window
    print(f"{name:26s} {chatter:10.0f} N m/s {np.max(np.abs(run['eta'][w])):10.1e} {layer:>10s} "
          f"{np.max(np.abs(run['e1'][late])):9.1e} {rise:9.1e} {boundary_layer_allowance(run):9.1e}")
    assert run.reaching_time == 0.0
    assert_lyapunov_nonincreasing(run, after_reaching=True, atol=boundary_layer_allowance(run))
    if gains.switching == "sat":
        assert np.max(np.abs(run["eta"][w])) <= gains.delta / gains.phi  # Remark 2, (2.11)
print(f"sgn run: fixed step h = {SIGN_FIXED_STEP} s; "
      f"max |sigma| after {T0} s = {np.max(np.abs(runs['sgn']['sigma'][runs['sgn'].t >= T0])):.1e} rad/s")

# %%
fig, axes = plt.subplots(2, 2, figsize=(11, 7))
zoom = (0.5, 0.56)
for name, run in runs.items():
    w = run.t >= T0
    z = (run.t >= zoom[0]) & (run.t <= zoom[1])
    axes[0, 0].plot(run.t[z], run["u"][z], ".-" if name == "sgn" else "-", ms=2, lw=0.8, label=name)
    axes[0, 1].semilogy(run.t[w], np.abs(run["eta"][w]), lw=0.8, label=name)
    axes[1, 0].semilogy(run.t[w], np.abs(run["e1"][w]), lw=0.8, label=name)
    axes[1, 1].plot(run.t, run["V"] - np.minimum.accumulate(run["V"]), lw=0.8, label=name)
axes[0, 0].set_title(f"torque u, zoom on {zoom[0]}-{zoom[1]} s [N m]", fontsize=10)
axes[0, 1].set_title("|eta| = |z - zd| [rad]: how well z tracks zd", fontsize=10)
axes[1, 0].set_title("|e1| = |q1 - q1d| [rad]: link tracking", fontsize=10)
axes[1, 1].set_title("V(t) - min V up to t: how much V has risen", fontsize=10)
for run in runs.values():
    if run.config.gains.switching == "sat":
        axes[0, 1].axhline(run.config.gains.delta / run.config.gains.phi, color="0.6", ls=":", lw=1)
for ax in axes.ravel():
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_xlabel("time t [s]")
fig.suptitle("Starting on the surface: ideal sgn against the boundary layer sat(sigma/delta)"
             "\n(dotted in the eta panel: the Remark 2 bounds delta/phi)", fontsize=11)
fig.tight_layout()

# %% [markdown]
# What you see:
#
# - **Chattering.** With sgn the torque jumps between its extremes at the
#   integrator's step rate (total variation of tens of thousands of N m per
#   second); every sat run gives the same smooth torque.
# - **Tracking.** sgn keeps $\eta$ smallest. With sat, $|\eta|$ grows in
#   proportion to $\delta$ and stays inside the Remark 2 bound $\delta/\phi$
#   (dotted). $\eta$ reaches the link only as the input $k\eta$ of (2.8a), so
#   the link error $e_1$ ("late $|e_1|$": its largest value over the last third
#   of the window) is about the same for sgn and the layers up to
#   $\delta = 1$; with $\delta = 20$ it stops decaying and ends almost ten
#   times larger (in the full 3 s run).
# - **The Lyapunov function.** With sgn and the paper's $\delta = 0.1$, $V$
#   does not rise (or by $10^{-9}$, within the allowance). With $\delta = 20$,
#   $r\eta$ makes $V$ rise measurably, and the rise stays below the allowance
#   $\int\max(r\eta, 0)\,dt$: exactly the price of the boundary layer that
#   Remark 2 describes. The paper's remedy is a dead zone in the adaptation law
#   (`Gains(dead_zone=...)`): stop adapting while $\|[e_1, \dot e_1]\|$ is below
#   the radius where $-y^T H y$ can no longer dominate $r\eta$, for these gains:

# %%
print(f"dead-zone radius for delta = {g.delta}: {dead_zone_radius(g):.2e} (rad, rad/s)")
