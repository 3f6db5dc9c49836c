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
# # 3. Spong versus Kwan-Yeung: the paper's Fig. 2
#
# Kwan & Yeung (1993) compare their controller with Spong's adaptive
# flexible-joint controller (M.W. Spong, *Adaptive control of flexible joint
# manipulators*, Systems & Control Letters 13 (1989) 15-21). They report that
# on their example (a very soft joint, $k = 7.5$ N m/rad) Spong's design goes
# unstable: link angle and torque blow up within 5 s (Fig. 2: link angle
# $\sim 4\cdot10^4$ rad, torque $\sim 2\cdot10^8$ N m). Spong's own example has
# $k = 1600$.
#
# The paper does not restate Spong's law or say which gains it used. This
# notebook uses the form and gains documented in `flexjoint_drake.spong` (the
# module docstring says where each number comes from) and
#
# 1. draws Spong's closed loop,
# 2. reproduces Fig. 2: Spong on $k = 7.5$ diverges, Kwan-Yeung tracks on the
#    same plant, and both track at $k = 1600$,
# 3. takes Drake's linearisation of both closed loops at the settled operating
#    point and compares the unstable eigenvalue with the growth seen in a
#    simulation,
# 4. sweeps the stiffness (stability map) to find where Spong's design loses
#    stability,
# 5. checks whether a different fast damping $K_v$ would have saved it.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from flexjoint_drake import (DivergenceBounds, KwanYeungConfig, SimulationOptions, SpongConfig,
                             SpongGains, build_spong_diagram, linearize_closed_loop,
                             show_diagram, simulate, stability_map)
from flexjoint_drake.analysis import (linearizable_loop, config_for_stiffness, growth_rate,
                                      operating_point, plot_stability_map, stability_threshold,
                                      stiffness_threshold)
from flexjoint_drake.comparison import comparison_configs
from flexjoint_drake.simulation import advance
from flexjoint_drake.spong import critical_fast_damping, plot_fig2

# The test suite sets FLEXJOINT_NOTEBOOK_SHORT=1: the stability map then uses the
# eigenvalues only (no nonlinear run per point), and the divergence guard of the
# diverging Spong run stops it at |q'| = 1e4 instead of 1e6 rad/s (it spares the
# integrator the last, stiffest 0.1 s of the blow-up). The Fig. 2 runs keep the
# paper's 10 s: Kwan-Yeung's reaching phase at k = 1600 lasts almost 9 s.
SHORT = os.environ.get("FLEXJOINT_NOTEBOOK_SHORT", "") not in ("", "0")
GUARD = DivergenceBounds(velocity=1e4) if SHORT else DivergenceBounds()

# %% [markdown]
# ## Spong's law
#
# Spong's design is composite (singular perturbation). As $k \to \infty$ the
# flexible joint tends to the rigid model, $q_2 = q_1$:
#
# $$(I + J)\ddot q_1 + MgL\sin q_1 = u, \qquad \theta_s = [I + J,\ MgL].$$
#
# The *slow* part $u_s$ is the Slotine-Li adaptive law for this rigid model,
# with the same $e_1$, $v$, $r$, $a$ as Kwan-Yeung:
#
# $$e_1 = q_1 - q_{1d},\quad v = \dot q_{1d} - \lambda e_1,\quad r = \dot q_1 - v,
#   \quad a = \dot v,$$
#
# $$u_s = Y_s\hat\theta_s - K_D r,\quad Y_s = [a,\ \sin q_1],\qquad
#   \dot{\hat\theta}_s = -\Gamma^{-1} Y_s^T r .$$
#
# The *fast* part damps the elastic mode, the deflection $q_2 - q_1$:
#
# $$u_f = K_v(\dot q_1 - \dot q_2), \qquad u = u_s + u_f .$$
#
# Gains (`SpongGains()`): $\lambda = 1$, $\Gamma^{-1} = \mathrm{diag}(1, 80)$
# (Kwan-Yeung's values), $K_D = 50$ N m s/rad $= k_0 k_D$ (Kwan-Yeung's
# $k_D = 10$ acts on a deflection, which the spring turns into a torque), and
# $K_v = 2\zeta_f J_0\sqrt{k_0(1/I_0 + 1/J_0)}$ with $\zeta_f = 1$: critical
# damping of the fast mode at the *nominal* stiffness, which grows like
# $\sqrt{k_0}$. $\hat\theta_s(0) = [I_0 + J_0,\ (MgL)_0] = [2, 10]$.
# Spong's law uses no parameter bounds, only the nominal values.

# %%
for name, cfg in (("paper's box, k0 = 5", SpongConfig()),
                  ("k = 1600 box, k0 = 1066.7", comparison_configs()["spong_k1600"])):
    print(f"{name:26s} Kv = {cfg.fast_damping:6.2f} N m s/rad   gains: {cfg.resolved_gains}")
assert np.isclose(SpongConfig().fast_damping, critical_fast_damping(SpongConfig().box))

# %% [markdown]
# ### The picture
#
# The Spong loop reuses the Kwan-Yeung `AdaptiveEstimator` (its regressor
# $Y = [a, \sin q_1]$ and its adaptation law have the same form; here its
# `theta_hat` is $[\widehat{I+J},\ \widehat{MgL}]$); only the torque law is
# new (`SpongController`, with $u$ and the parts $[u_s, u_f, u]$ on its
# `spong` port). There is no reference generator: no $z_d$, no sliding
# surface, no bound on the parameters. Compare with the diagram of notebook 1:
# the controller has no model of the spring; the elastic mode only enters
# through the damping $K_v$ (tuned from $k_0$).

# %%
show_diagram(build_spong_diagram(SpongConfig()).diagram, options={"plant/split": "I/O"})

# %% [markdown]
# ## Fig. 2: soft joint and stiff joint
#
# `flexjoint_drake.comparison.comparison_configs()` holds the runs of the
# paper's comparison (the same ones `flexjoint-drake reproduce` writes):
# Spong on the paper's plant (true $k = 7.5$, box $k_0 = 5 \pm 2.5$), and both
# controllers on Spong's $k = 1600$ with a box around it in which the true
# plant has the paper's relative place ($k_0 = 1066.7$, $k \in [533, 1600]$),
# so Kwan-Yeung's switching gain keeps its guarantee. The Kwan-Yeung run on the
# paper's plant is `KwanYeungConfig()`. All four have the paper's task and
# disturbance $0.5\sin t$, and start at rest (the package's reading of the
# unstated initial state).
#
# Every run has the package's divergence guard (the Simulator's monitor): it
# ends a run cleanly when a state or the torque leaves its bound ($|q| \le 10^4$ rad,
# $|\dot q| \le 10^6$ rad/s, $|u| \le 10^9$ N m, $|\hat\theta| \le 10^8$) and
# says when and which signal (short mode: $|\dot q| \le 10^4$ rad/s for the
# diverging run, see the first cell).

# %%
configs = comparison_configs()
soft_spong = configs["spong_k7.5"]
soft_spong = soft_spong.replace(simulation=soft_spong.simulation.replace(divergence=GUARD))
runs = {
    "spong_k7.5": simulate(soft_spong, name="Spong, k = 7.5"),
    "kwan_yeung_k7.5": simulate(KwanYeungConfig(), name="Kwan-Yeung, k = 7.5"),
    "spong_k1600": simulate(configs["spong_k1600"], name="Spong, k = 1600"),
    "kwan_yeung_k1600": simulate(configs["kwan_yeung_k1600"], name="Kwan-Yeung, k = 1600"),
}
for run in runs.values():
    print(run.table(), "\n")

spong_soft = runs["spong_k7.5"]
print(f"Spong, k = 7.5: the guard ended the run at t = {spong_soft.divergence_time:.3f} s: "
      f"{spong_soft.divergence_reason}")
peaks = spong_soft.extra["peak_abs"]
print("largest |value| logged before that: " +
      ", ".join(f"{k} {v:.3g}" for k, v in peaks.items()))
assert spong_soft.diverged and spong_soft.divergence_time < 5.0   # "within 5 s"
assert not any(runs[k].diverged for k in ("kwan_yeung_k7.5", "spong_k1600", "kwan_yeung_k1600"))

# %% [markdown]
# The figure shows, for the four runs, $q_1$, $q_2$, the estimates, $u$ and
# $\ddot q_1$: on the left signed and clipped to the tracking scale, on the
# right $|\cdot|$ on a log axis, where exponential growth is a straight line
# (a cross marks where the guard stopped a run).
#
# What to see: Spong's loop on the soft joint oscillates with a growing
# amplitude from the start; the oscillation speeds up as $\widehat{I+J}$ winds
# up (adaptation feeds the instability), and at $t \approx 2.9$ s the motor
# velocity $\dot q_2$ reaches the guard's $10^6$ rad/s (in short mode the
# guard's $10^4$ rad/s, at 2.76 s). By then the torque is
# $\sim 5\cdot10^7$ N m and $q_2 \sim 5\cdot10^3$ rad, while the link, behind
# the soft spring, has only reached $\sim 20$ rad: the same blow-up within 5 s
# as the paper's Fig. 2, though the sizes are not the paper's (its gains are
# not known, and the guard stops the run before the paper's $4\cdot10^4$
# rad). Kwan-Yeung on the same plant tracks (the curves of notebook 1). On
# the stiff joint both track: Spong's design, made for this case, follows
# closely from the start ($|e_1| < 0.05$ rad), while Kwan-Yeung again lags
# during its long reaching phase (about 8.9 s, as on the soft joint) and then
# converges.

# %%
fig = plot_fig2(list(runs.values()))

# %% [markdown]
# ## Closed-loop eigenvalues at the settled point
#
# `linearize_closed_loop` puts each closed loop at its equilibrium once the
# task has settled ($q_{1d} = 1$, $t = 50$ s, $d = 0$; the operating point is
# solved by Newton's method on the diagram's derivatives) and takes the
# Jacobian of the *whole Drake diagram* by scalar conversion to AutoDiffXd,
# with Drake's `FirstOrderTaylorApproximation` (the Kwan-Yeung loop is built
# for this without the reaching-time witness, whose discrete state the
# function does not accept). Two versions are reported:
#
# - **estimates frozen** (adaptation gains 0): the four plant states
#   $q_1, \dot q_1, q_2, \dot q_2$, the loop a fixed-gain design would give;
# - **with adaptation**: the six states with $\hat\theta$; one eigenvalue is
#   structurally 0 ($\hat\theta_1$ multiplies $a = 0$ at rest, a line of
#   equilibria) and is left out of the largest real part.
#
# Kwan-Yeung's $k_s$ contains $|\dot z|$, $|\dot q_1|$, $|f_0|$, all zero at
# the operating point, so its vector field has kinks there; `one-sided` is the
# range of the largest real part over the Jacobians just off those kinks.

# %%
linearizations = {name: linearize_closed_loop(runs[name].config) for name in runs}


def fmt_eig(z):
    if abs(z.imag) <= 1e-9:
        return f"{z.real:.3g}"
    return f"{z.real:.3g} {'-' if z.imag < 0 else '+'} {abs(z.imag):.3g}j"


for name, lin in linearizations.items():
    frozen = ", ".join(fmt_eig(z) for z in lin.eigenvalues if np.imag(z) >= 0)
    lo, hi = lin.one_sided_max_real
    print(f"{runs[name].name:22s} frozen: {frozen}")
    print(f"{'':22s} largest real part: frozen {lin.max_real:+.3f}, with adaptation "
          f"{lin.max_real_adaptive:+.3f} 1/s   (one-sided {lo:+.4f} .. {hi:+.4f}; {lin.method})")
soft = linearizations["spong_k7.5"]
assert soft.max_real > 0 and soft.max_real_adaptive > 0
assert all(linearizations[k].max_real < 0 and linearizations[k].max_real_adaptive < 0
           for k in ("kwan_yeung_k7.5", "spong_k1600", "kwan_yeung_k1600"))

# %%
fig, ax = plt.subplots(figsize=(9, 4.5))
markers = {"spong_k7.5": "o", "spong_k1600": "s", "kwan_yeung_k7.5": "^", "kwan_yeung_k1600": "v"}
for name, lin in linearizations.items():
    eig = np.array(lin.eigenvalues)
    ax.plot(eig.real, eig.imag, markers[name], ms=9, mfc="none", mew=1.8,
            color="tab:red" if name.startswith("spong") else "tab:blue", label=runs[name].name)
ax.axvline(0.0, color="k", lw=0.8)
ax.set_xscale("symlog", linthresh=1.0)
ax.set_xlim(-2e4, 10.0)
ax.set_xlabel("real part [1/s] (symmetric log axis)")
ax.set_ylabel("imaginary part [rad/s]")
ax.set_title("Closed-loop eigenvalues at the settled point, estimates frozen")
ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# What you see: Spong's loop on the soft joint has a complex pair in the right
# half plane, $1.63 \pm 6.37j$ (about one oscillation per second, growing by
# $e^{1.63}$ per second); adaptation makes it worse ($+1.98$). On the stiff
# joint the same design has all its eigenvalues on the left, the slowest at
# $\approx -\lambda$, the link error's own decay $\dot e_1 = -\lambda e_1$
# once $r = 0$. Kwan-Yeung's slowest eigenvalue is $\approx -\lambda$ at
# *both* stiffnesses: its link dynamics are set by the gains, not by the
# spring; its other modes move with $k$ but stay far on the left ($-22$ and
# faster).
#
# ## The growth rate in simulation
#
# Does the eigenvalue describe the blow-up of Fig. 2? The Fig. 2 run starts
# from rest, far from the operating point ($q_1 = 0$ against $q_{1d} \to 1$),
# with the disturbance on; its oscillation is nonlinear from the start and the
# winding-up estimates speed it up. The log-slope of the peaks of $|e_1|$
# before the explosive last 0.7 s (`analysis.growth_rate`, a least
# squares line through $\log|e_1|$ at its peaks) is 2.08 1/s: of the size of
# the eigenvalue with adaptation (1.98), not equal to it.
#
# The clean check: start the loop *at* the operating point (no disturbance)
# displaced by $10^{-7}$ along the dominant eigenvector of the adaptive
# Jacobian. Then the run stays linear (amplitude $\ll 1$) for 8 s and the
# log-slope of its peaks is the real part of the eigenvalue to about four
# digits.

# %%
lin_soft = linearizations["spong_k7.5"]
t, e1 = spong_soft.t, spong_soft["e1"]
early = (t >= 0.5) & (t <= 2.2)
slope_fig2 = growth_rate(t[early], e1[early])

cfg = configs["spong_k7.5"]
cfg = cfg.replace(disturbance=cfg.disturbance.replace(amplitude=0.0))
system = linearizable_loop(cfg, log_period=0.01)
context = operating_point(system).context
x0 = context.get_continuous_state_vector().CopyToVector()
mode, vector = lin_soft.dominant_eigenvector(adaptive=True)
context.SetContinuousState(x0 + 1e-7 * vector.real / np.linalg.norm(vector.real))
t_start = context.get_time()  # the operating time, 50 s
outcome = advance(system, context, SimulationOptions(t_final=t_start + 8.0, log_period=0.01,
                                                     accuracy=1e-9))
log = system.logs["measurement"].FindLog(context)
t_lin = log.sample_times() - t_start
dq1 = log.data()[0] - x0[0]
slope_linear = growth_rate(t_lin, dq1)

print(f"largest real part: frozen {lin_soft.max_real:.4f}, with adaptation "
      f"{lin_soft.max_real_adaptive:.4f} 1/s (mode {fmt_eig(mode)})")
print(f"Fig. 2 run, peaks of |e1| in 0.5-2.2 s:      growth rate {slope_fig2:.2f} 1/s")
print(f"from the operating point, 1e-7 along the mode: growth rate {slope_linear:.4f} 1/s "
      f"(max |q1 - q1*| = {np.max(np.abs(dq1)):.1e} rad, diverged: {outcome.diverged})")
assert abs(slope_linear - lin_soft.max_real_adaptive) < 1e-3 * lin_soft.max_real_adaptive

# %%
fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(11, 4))
ax_a.semilogy(t, np.abs(e1), color="tab:red", label="|e1|, Spong k = 7.5 (Fig. 2 run)")
t0 = t[early][np.argmax(np.abs(e1[early]))]
for rate, ls, what in ((lin_soft.max_real, ":", "frozen"), (lin_soft.max_real_adaptive, "--",
                                                             "with adaptation")):
    ax_a.semilogy(t, np.max(np.abs(e1[early])) * np.exp(rate * (t - t0)), "k", ls=ls, lw=1,
                  label=f"exp({rate:.2f} t), largest Re, {what}")
ax_a.axvspan(0.5, 2.2, color="0.9", label=f"fit window: slope {slope_fig2:.2f} 1/s")
ax_a.axvline(spong_soft.divergence_time, color="tab:red", ls=":", lw=1)
ax_a.set_ylim(1e-3, 1e3)
ax_a.set_title("Fig. 2 run: from rest, nonlinear", fontsize=10)
ax_b.semilogy(t_lin, np.abs(dq1), color="tab:red", lw=0.8, label="|q1 - q1*| from 1e-7 on the mode")
ax_b.semilogy(t_lin, np.max(np.abs(dq1)) * np.exp(lin_soft.max_real_adaptive * (t_lin - t_lin[-1])),
              "k--", lw=1, label=f"exp({lin_soft.max_real_adaptive:.4f} t)")
ax_b.set_title(f"linear regime: fitted slope {slope_linear:.4f} 1/s", fontsize=10)
for ax in (ax_a, ax_b):
    ax.set_xlabel("time since start [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
fig.tight_layout()

# %% [markdown]
# ## The stability map over stiffness
#
# `analysis.stability_map` repeats the linearisation over a sweep of the true
# stiffness $k$ for both controllers; every point gets the box around its own
# $k$ (`stiffness_box`: $k_0 = k/1.5$, $\Delta k = k_0/2$), so Spong's $K_v$ is
# re-tuned to each $k_0$ and Kwan-Yeung's switching gain keeps its guarantee.
# In full mode each point also runs the paper's task (10 s) and a cross marks
# the runs that diverged; in short mode only the eigenvalues are computed.
# `stiffness_threshold` then bisects the crossing in $\log k$.

# %%
k_sweep = np.geomspace(2.0, 5000.0, 9)
stab = stability_map(k_sweep, simulate=not SHORT)
fig = plot_stability_map(stab)

threshold = stiffness_threshold("spong")
threshold_adaptive = stiffness_threshold("spong", key="max_real_adaptive")
for name in ("spong", "kwan-yeung"):
    print(f"{name:10s} max Re (frozen): " +
          " ".join(f"{q['max_real']:+.2f}" for q in stab["controllers"][name]) +
          f"   stable for every swept k >= {stability_threshold(stab, name):.4g}")
print(f"Spong's loop becomes stable at k = {threshold:.0f} N m/rad (estimates frozen), "
      f"{threshold_adaptive:.0f} N m/rad (with adaptation)")
plant = configs["spong_k7.5"].plant
for k in (7.5, threshold_adaptive):
    omega = np.sqrt(k * (1 / plant.I + 1 / plant.J))
    print(f"  k = {k:6.1f}: elastic frequency sqrt(k (1/I + 1/J)) = {omega:5.1f} rad/s; "
          f"rigid loop K_D/(I + J) = {SpongGains().K_D / (plant.I + plant.J):.1f} 1/s")
if not SHORT:
    for name in ("spong", "kwan-yeung"):
        print(f"{name:10s} diverged: " + " ".join("x" if q["diverged"] else "." for q in
                                               stab["controllers"][name]))
assert all(q["max_real"] < 0 and q["max_real_adaptive"] < 0
           for q in stab["controllers"]["kwan-yeung"])
assert 7.5 < threshold < 1600.0

# %% [markdown]
# What you see: Kwan-Yeung's largest real part sits at $\approx -\lambda = -1$
# over the whole range, three and a half decades of stiffness. Spong's is
# positive for every soft joint and crosses zero only at $k \approx 150$ N
# m/rad (frozen; $\approx 180$ with adaptation), twenty times the paper's
# stiffness; in full mode the nonlinear runs diverge exactly where the
# eigenvalues are on the right. The reason is the singular-perturbation
# premise: the design needs the elastic mode to be much faster than the rigid
# loop it closes. At $k = 7.5$ the joint's elastic frequency (3.7 rad/s) is
# far *below* the rigid loop's bandwidth ($K_D/(I+J) \approx 23$ 1/s), and
# near the threshold they are comparable. Kwan-Yeung's design takes the spring
# into the model (the deflection $z = q_2 - q_1$ is the virtual control of the
# link) and needs no time-scale separation.
#
# ## Would another fast damping $K_v$ have saved Spong's design?
#
# Cheap to check with the linearisation: sweep a fixed $K_v$ on the paper's
# plant, and the damping ratio $\zeta_f$ of the default rule for the
# threshold.

# %%
kv_values = np.geomspace(1.0, 3000.0, 9)
at_soft = [linearize_closed_loop(config_for_stiffness("spong", 7.5, spong_gains=SpongGains(Kv=kv)),
                                 one_sided=False) for kv in kv_values]
print("k = 7.5, fixed Kv [N m s/rad]:   " + " ".join(f"{kv:7.1f}" for kv in kv_values))
print("  max Re, estimates frozen:      " + " ".join(f"{q.max_real:+7.3f}" for q in at_soft))
print("  max Re, with adaptation:       "
      + " ".join(f"{q.max_real_adaptive:+7.3f}" for q in at_soft))
for zeta in (0.5, 1.0, 2.0, 4.0):
    gains = SpongGains(zeta_f=zeta)
    print(f"zeta_f = {zeta:3.1f}: stable from k = "
          f"{stiffness_threshold('spong', spong_gains=gains):5.0f} (frozen), "
          f"{stiffness_threshold('spong', spong_gains=gains, key='max_real_adaptive'):5.0f} "
          "(with adaptation) N m/rad")
fixed10 = stability_map(k_sweep, controllers=("spong",), spong_gains=SpongGains(Kv=10.0),
                        simulate=False)
print("fixed Kv = 10 over the sweep, max Re: " +
      " ".join(f"{q['max_real']:+.2f}" for q in fixed10["controllers"]["spong"]))
assert all(q.max_real > 0 and q.max_real_adaptive > 0 for q in at_soft)

# %%
fig, ax = plt.subplots(figsize=(8, 3.5))
ax.loglog(kv_values, [q.max_real for q in at_soft], "o-", color="tab:red",
          label="estimates frozen")
ax.loglog(kv_values, [q.max_real_adaptive for q in at_soft], "s--", color="tab:red", mfc="none",
          label="with adaptation")
ax.axvline(configs["spong_k7.5"].fast_damping, color="0.5", ls=":",
           label=f"default Kv = {configs['spong_k7.5'].fast_damping:.2f}")
ax.set_xlabel("fast damping Kv [N m s/rad]")
ax.set_ylabel("largest real part [1/s]")
ax.set_title("Spong's loop on the paper's plant (k = 7.5) for fixed Kv: the largest real part "
             "stays positive (log axis)", fontsize=10)
ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# No: on the paper's plant every $K_v$ from 1 to 3000 N m s/rad leaves an
# eigenvalue in the right half plane. More damping pushes it towards the imaginary axis (a large
# $K_v$ all but locks $\dot q_2$ to $\dot q_1$) but never across, and with
# adaptation the margin is worse still. Raising $\zeta_f$ in the default rule
# lowers the frozen threshold (to $\approx 40$ N m/rad at $\zeta_f = 4$), but
# the adaptive loop's threshold stays at about 100 N m/rad or more; halving
# $\zeta_f$ pushes it past 500. The first fixed choice, $K_v = 10$, is
# unstable over the *whole* sweep: at stiff joints Routh's condition needs
# $K_v > J(\lambda + K_D/(I+J)) \approx 26$ (see `flexjoint_drake.spong`). The
# failure of Fig. 2 is the design's, not a tuning accident.
