"""The options of ``flexjoint-drake simulate``: one command line for every arm.

``--model one-link|two-link|PATH.urdf|PATH.sdf`` chooses the arm (``--model-file PATH``
is an alias). Options that make sense for every arm (gains, disturbance, trajectory,
integrator, output, and the plant's stiffness and motor inertia) are shared; their
defaults depend on the arm (the paper's values for one link). An option that applies
to one kind of arm only fails on the other with exit status 2 and a message that names
what to use instead (:class:`~flexjoint_drake.config.ConfigError`); so does an option of
robot descriptions (``--base-link``) given with the built-in ``two-link`` arm.

:func:`add_simulate_arguments` declares the options (every default None: "not given");
:func:`resolve` checks them against the model and fills in the model's defaults.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .config import (ConfigError, DisturbanceConfig, Gains, INTEGRATORS, SimulationOptions,
                     TRAJECTORY_KINDS, TRUE_PLANT)
from .spong import SpongGains

__all__ = ["add_simulate_arguments", "resolve", "ONE_LINK_ONLY", "N_LINK_ONLY", "FILE_ONLY",
           "model_kind", "dead_zone_value"]

ONE_LINK = "one-link"
N_LINK = "n-link"

_ARM_INERTIA = ("an n-link arm's link masses and inertias come from its model (the URDF/SDF "
                "file, or the built-in two-link arm)")
#: Options of the one-link example only, with what an n-link run offers instead.
ONE_LINK_ONLY = {
    "link_inertia": _ARM_INERTIA,
    "mgl": _ARM_INERTIA,
    "box_k0": "an n-link arm's box is built around --stiffness (see --k-error)",
    "q1_0": "use --q1-offset for an n-link arm",
    "q1dot_0": "the CLI starts an n-link arm's links at rest (use --start; in Python NLinkConfig.q1dot)",
    "q2_0": "use --start rest|surface|unloaded for an n-link arm",
    "q2dot_0": "use --start rest|surface|unloaded for an n-link arm",
    "theta_hat_0": "an n-link run starts its estimates at the nominal arm's",
    "controller": "Spong's controller is implemented for --model one-link only",
    "spong_kd": "Spong's controller is implemented for --model one-link only",
    "zeta_f": "Spong's controller is implemented for --model one-link only",
}
#: Options of n-link arms only, with what the one-link example offers instead.
N_LINK_ONLY = {
    "case": "the one-link example is the paper's Case 2 (K = k I, k unknown); use --model "
            "two-link or an URDF/SDF arm for Cases 1 and 3",
    "k_error": "set the true stiffness with --stiffness and the box with --box-k0 for --model one-link",
    "bandwidth": "give --kd for --model one-link",
    "kp": "--kp is Case 3's gain (n-link arms)",
    "no_projection": "--no-projection is Case 3's (n-link arms)",
    "f_bound": "the one-link bound F is exact (a maximum over the box's vertices)",
    "f_margin": "the one-link bound F is exact (a maximum over the box's vertices)",
    "uncertainty": "set the true plant with --link-inertia, --mgl, --stiffness, --motor-inertia "
                   "and the box with --box-k0 for --model one-link",
    "true_arm": "set the true plant with --link-inertia, --mgl, --stiffness, --motor-inertia "
                "for --model one-link",
    "seed": "the one-link run draws nothing (montecarlo --seed draws plants)",
    "uncertified": "the one-link bound F is exact (a maximum over the box's vertices)",
    "start": "use --on-surface or --q1-0 --q1dot-0 --q2-0 --q2dot-0 for --model one-link",
    "q1_offset": "use --q1-0 for --model one-link",
    "base_link": "the one-link example has no robot description; --base-link is for --model "
                 "ARM.urdf|ARM.sdf",
}
#: Options of robot descriptions (files) only, with what the built-in two-link arm offers.
FILE_ONLY = {
    "base_link": "the built-in two-link arm is fixed to the world; --base-link is for --model "
                 "ARM.urdf|ARM.sdf",
}

_G, _D, _S, _SG = Gains(), DisturbanceConfig(), SimulationOptions(), SpongGains()
#: Defaults of the shared options, per kind of arm.
DEFAULTS = {
    ONE_LINK: dict(stiffness=[TRUE_PLANT.k], motor_inertia=[TRUE_PLANT.J], lam=_G.lam,
                   kd=str(_G.k_D), gamma_inv=list(_G.gamma_inv), phi=_G.phi,
                   boundary_layer=_G.delta, eps=_G.eps, switching=_G.switching, dead_zone="0",
                   kv=None, disturbance_amplitude=_D.amplitude,
                   disturbance_frequency=_D.frequency, disturbance_offset=_D.offset,
                   trajectory="exponential", amplitude=0.5, frequency=1.0,
                   t_final=_S.t_final, log_period=_S.log_period, integrator=_S.integrator,
                   accuracy=_S.accuracy, fixed_step=None, on_surface=False, name="simulate",
                   out="results", no_plot=False,
                   link_inertia=TRUE_PLANT.I, mgl=TRUE_PLANT.MgL, allow_outside_box=False,
                   box_k0=None, q1_0=0.0, q1dot_0=0.0, q2_0=0.0, q2dot_0=0.0, theta_hat_0=None,
                   controller="kwan-yeung", spong_kd=_SG.K_D, zeta_f=_SG.zeta_f),
    N_LINK: dict(allow_outside_box=False, stiffness=[20.0], motor_inertia=[1.0], lam=2.0,
                 kd="auto", gamma_inv=None,
                 phi=25.0, boundary_layer="auto", eps=10.0, switching="sat", dead_zone="0", kv=None,
                 disturbance_amplitude=0.0, disturbance_frequency=1.0, disturbance_offset=0.0,
                 trajectory="waypoints", amplitude=0.5, frequency=1.0,
                 t_final=0.5, log_period=0.01, integrator="runge_kutta3", accuracy=1e-4,
                 fixed_step=None, on_surface=False, name=None, out="results", no_plot=False,
                 case=2, k_error=0.05, bandwidth=50.0, kp=None, no_projection=False,
                 f_bound="auto", f_margin=1.5, uncertified=False, start="rest", q1_offset=0.0,
                 base_link=None, uncertainty=None, true_arm=None, seed=0),
}


def dead_zone_value(value) -> str | float:
    """``--dead-zone``: ``'auto'`` or a radius [rad] (validated again by the gains)."""
    value = str(value)
    if value == "auto":
        return value
    try:
        return float(value)
    except ValueError:
        raise ConfigError(f"--dead-zone must be a radius [rad] or 'auto', got {value!r}") from None


def model_kind(model: str) -> str:
    """``one-link`` or ``n-link`` for a ``--model`` value; a file must exist and be URDF/SDF."""
    if model == ONE_LINK:
        return ONE_LINK
    if model == "two-link":
        return N_LINK
    path = Path(model)
    if path.suffix.lower() not in (".urdf", ".sdf"):
        raise ConfigError(f"--model must be one-link, two-link or a .urdf/.sdf file, got {model!r}")
    if not path.is_file():
        raise ConfigError(f"--model {model}: no such file")
    return N_LINK


def _both(one, n):
    return f"(default: one-link {one}; n-link {n})"


def add_simulate_arguments(p: argparse.ArgumentParser) -> None:
    """Declare every ``simulate`` option on ``p`` (defaults None; see :func:`resolve`)."""
    one, nl = DEFAULTS[ONE_LINK], DEFAULTS[N_LINK]
    arm = p.add_argument_group("arm")
    arm.add_argument("--model", default=None, metavar="one-link|two-link|ARM.urdf|ARM.sdf",
                     help="the arm: the paper's one-link example (default), the planar "
                          "two-link arm, or a serial revolute arm from a URDF/SDF file (a file "
                          "that does not attach it to the world gets its root link welded, "
                          "see --base-link)")
    arm.add_argument("--model-file", default=None, metavar="ARM.urdf",
                     help="alias of --model ARM.urdf")
    arm.add_argument("--stiffness", type=float, nargs="+", default=None, metavar="K",
                     help="joint stiffness [N m/rad]: one-link the true k; n-link the nominal K, "
                          "one value (K = k I) or one per joint (Cases 1 and 3) "
                          + _both(one["stiffness"][0], nl["stiffness"][0]))
    arm.add_argument("--motor-inertia", type=float, nargs="+", default=None, metavar="J",
                     help="motor inertia [kg m^2]: one-link the true J; n-link the nominal J0, "
                          "one value or one per joint, the true J = 1.03 J0 "
                          + _both(one["motor_inertia"][0], nl["motor_inertia"][0]))
    ctl = p.add_argument_group("controller gains (every arm)")
    ctl.add_argument("--lambda", dest="lam", type=float, default=None,
                     help="lambda [1/s] " + _both(one["lam"], nl["lam"]))
    ctl.add_argument("--kd", default=None, metavar="KD|auto",
                     help="k_D; n-link also 'auto': per joint from --bandwidth "
                          + _both(one["kd"], nl["kd"]))
    ctl.add_argument("--gamma-inv", type=float, nargs="+", default=None, metavar="G",
                     help="adaptation gains: one-link two values g1 g2 (default "
                          f"{one['gamma_inv'][0]:g} {one['gamma_inv'][1]:g}); n-link one value for "
                          "every base parameter (default Case 1: mean K, Case 2: 1, Case 3: 0.005; "
                          "nlink.model.default_gamma_inv)")
    ctl.add_argument("--phi", type=float, default=None,
                     help="sliding slope phi [1/s] " + _both(one["phi"], nl["phi"]))
    ctl.add_argument("--boundary-layer", type=float, default=None, metavar="DELTA",
                     help="boundary-layer width delta [rad/s] "
                          + _both(one["boundary_layer"], "Cases 1, 2: 0.1; Case 3: derived per "
                                  "joint from the arm, box and gains, at most 0.1 (a given "
                                  "delta is checked: a warning where the layer's loop is "
                                  "unstable)"))
    ctl.add_argument("--eps", type=float, default=None,
                     help="reaching rate eps in sigma sigma' <= -eps|sigma| [rad/s^2] "
                          + _both(one["eps"], nl["eps"]))
    ctl.add_argument("--switching", choices=("sat", "sign"), default=None,
                     help="sat(sigma/delta) boundary layer, or the ideal sgn(sigma) simulated with "
                          "a fixed step (default sat)")
    ctl.add_argument("--dead-zone", default=None, metavar="RADIUS|auto",
                     help="Remark 2 dead zone: no adaptation while ||[e1, e1']|| <= RADIUS [rad]; "
                          "'auto' for the boundary-layer radius; 0 for none (default 0)")
    ctl.add_argument("--kv", type=float, default=None,
                     help="Spong's fast damping Kv [N m s/rad] (one-link --controller spong; "
                          "default critical damping of the fast mode) or Case 3's Kv (n-link; "
                          "default 2 lambda)")
    dist = p.add_argument_group("disturbance d_i = offset + amplitude sin(frequency t + i - 1) "
                                "at joint i")
    dist.add_argument("--disturbance-amplitude", type=float, default=None, metavar="A",
                      help="[N m] " + _both(one["disturbance_amplitude"], nl["disturbance_amplitude"]))
    dist.add_argument("--disturbance-frequency", type=float, default=None, metavar="W",
                      help="[rad/s] (default 1)")
    dist.add_argument("--disturbance-offset", type=float, default=None, metavar="D0",
                      help="[N m] (default 0)")
    traj = p.add_argument_group("desired trajectory")
    traj.add_argument("--trajectory", choices=TRAJECTORY_KINDS, default=None,
                      help="exponential: 1 - exp(-t) (the paper's); sinusoid: A sin(w t); "
                           "waypoints: C^4 rest-to-rest segments; n-link arms move joint i by "
                           "+/- --amplitude (alternating sign) "
                           + _both(one["trajectory"], nl["trajectory"] + " over 2 s"))
    traj.add_argument("--amplitude", type=float, default=None,
                      help="sinusoid amplitude A [rad]; n-link also the size of the move "
                           "(default 0.5)")
    traj.add_argument("--frequency", type=float, default=None,
                      help="sinusoid frequency w [rad/s] (default 1)")
    start = p.add_argument_group("initial state")
    start.add_argument("--on-surface", action="store_true", default=None,
                       help="start on the sliding surface, sigma(0) = 0 (n-link: --start surface)")
    sim = p.add_argument_group("simulation")
    sim.add_argument("--t-final", type=float, default=None,
                     help="duration [s] " + _both(one["t_final"], nl["t_final"]))
    sim.add_argument("--log-period", type=float, default=None,
                     help="logging period [s]; the integrator stops at each log time (default 0.01)")
    sim.add_argument("--integrator", choices=INTEGRATORS, default=None,
                     help="Drake integration scheme (default runge_kutta3)")
    sim.add_argument("--accuracy", type=float, default=None,
                     help="error-control accuracy " + _both(one["accuracy"], nl["accuracy"]))
    sim.add_argument("--fixed-step", type=float, default=None,
                     help="fixed step [s] without error control (default: error control; "
                          "sign switching uses 2e-4)")
    out = p.add_argument_group("output")
    out.add_argument("--out", default=None, help="output directory (default ./results)")
    out.add_argument("--name", default=None,
                     help="run name in summary.json (default: one-link simulate; n-link "
                          "nlink_<model>_case<case>)")
    out.add_argument("--no-plot", action="store_true", default=None, help="do not write the figure")

    p.add_argument("--allow-outside-box", action="store_true", default=None,
                   help="simulate a true plant (one link) or --true-arm FILE (n links) outside "
                        "the controller's parameter box (no reaching guarantee; the summary "
                        "records the parameters outside)")
    one_g = p.add_argument_group("one-link example only (--model one-link)")
    one_g.add_argument("--link-inertia", type=float, default=None, metavar="I",
                       help=f"true link inertia I [kg m^2] (default {one['link_inertia']})")
    one_g.add_argument("--mgl", type=float, default=None, metavar="MGL",
                       help=f"true gravity moment MgL [N m] (default {one['mgl']})")
    one_g.add_argument("--box-k0", type=float, default=None, metavar="K0",
                       help="nominal stiffness k0 of the parameter box, with delta k = k0/2 (the "
                            "paper's ratio); e.g. 1066.67 for k = 1600 (default the paper's box, "
                            "k0 = 5)")
    one_g.add_argument("--q1-0", type=float, default=None, help="link angle q1(0) [rad] (default 0)")
    one_g.add_argument("--q1dot-0", type=float, default=None,
                       help="link velocity q1'(0) [rad/s] (default 0)")
    one_g.add_argument("--q2-0", type=float, default=None, help="motor angle q2(0) [rad] (default 0)")
    one_g.add_argument("--q2dot-0", type=float, default=None,
                       help="motor velocity q2'(0) [rad/s] (default 0)")
    one_g.add_argument("--theta-hat-0", type=float, nargs=2, metavar=("TH1", "TH2"), default=None,
                       help="initial estimates of [I/k, MgL/k] [kg m^2/(N m), rad] "
                            "(default nominal: I0/k0, MgL0/k0 = 0.2, 2); with --controller spong "
                            "the estimates of [I + J, MgL] (default I0 + J0, MgL0 = 2, 10)")
    one_g.add_argument("--controller", choices=("kwan-yeung", "spong"), default=None,
                       help="Kwan-Yeung's sliding design or Spong's (1989) adaptive design "
                            "(default kwan-yeung); the sliding options (--phi, --boundary-layer, "
                            "--eps, --switching, --on-surface) do not apply to spong and are ignored")
    one_g.add_argument("--spong-kd", type=float, default=None, metavar="K_D",
                       help=f"Spong's torque gain K_D on r [N m s/rad] (default {_SG.K_D:g} = k0 k_D)")
    one_g.add_argument("--zeta-f", type=float, default=None,
                       help="Spong's fast-mode damping ratio used when --kv is not given "
                            f"(default {_SG.zeta_f:g})")

    nl_g = p.add_argument_group("n-link arms only (--model two-link|ARM.urdf|ARM.sdf)")
    nl_g.add_argument("--case", type=int, choices=(1, 2, 3), default=None,
                      help="1: K known (2.3); 2: K = k I, k unknown (2.14); 3: K diagonal, unknown, "
                           "Craig's law (2.16)-(2.23) (default 2)")
    nl_g.add_argument("--k-error", type=float, default=None,
                      help="Cases 2 and 3: relative error of the true K against the nominal, inside "
                           "the K box (+/-10 %%, Case 3 +/-6 %%) (default 0.05)")
    nl_g.add_argument("--bandwidth", type=float, default=None,
                      help="--kd auto: the r-pole of each joint [rad/s] (default 50)")
    nl_g.add_argument("--kp", type=float, default=None, help="Case 3: Kp (default lambda^2)")
    nl_g.add_argument("--no-projection", action="store_true", default=None,
                      help="Case 3: adapt without parameter projection (D1_hat may become singular)")
    nl_g.add_argument("--f-bound", choices=("auto", "certified", "vertices", "linear"), default=None,
                      help="how F >= |f - f0| is bounded over the box: certified (proven over "
                           "the whole box; a box it cannot certify is refused), or, not proven, "
                           "the box's vertices or first order over the whole box times "
                           "--f-margin; auto = certified (the default)")
    nl_g.add_argument("--f-margin", type=float, default=None,
                      help="margin of --f-bound linear on its second-order rest (default 1.5)")
    nl_g.add_argument("--uncertainty", default=None, metavar="SPEC",
                      help="the arm's uncertainty per physical quantity, e.g. mass=0.05,com=0.02,"
                           "inertia=0.05,J=0.05,K=0.1 (relative half-widths, one value or one per "
                           "link): the controller's box is derived from it (default: a +/-3 %% "
                           "base-parameter box, Case 3 +/-2 %%, and --k-error)")
    nl_g.add_argument("--true-arm", default=None, metavar="nominal|random[:I]|vertex|FILE",
                      help="with --uncertainty: the simulated arm, the nominal one (default), one "
                           "drawn with --seed (random:I: sample I of a montecarlo study with "
                           "that seed, the same arm as its row; random = random:0), the corner "
                           "of the uncertainty ranges worst for the bound F (vertex), or "
                           "another URDF/SDF file of the same geometry; the summary's true_arm "
                           "records the choice and the arm's physical values")
    nl_g.add_argument("--seed", type=int, default=None,
                      help="--true-arm random: the draw's (the study's) seed (default 0)")
    nl_g.add_argument("--uncertified", action="store_true", default=None,
                      help="run a box the certified bound refuses with the first-order bound "
                           "(--f-bound linear, not proven; warns)")
    nl_g.add_argument("--start", choices=("rest", "surface", "unloaded"), default=None,
                      help="rest: springs pre-tensioned, motors at rest (default); surface: "
                           "sigma(0) = 0; unloaded: q2 = q1")
    nl_g.add_argument("--q1-offset", type=float, default=None,
                      help="|q1(0) - q1d(0)| [rad], alternating sign per joint (default 0)")
    nl_g.add_argument("--base-link", default=None, metavar="NAME",
                      help="URDF/SDF files: the link welded to the world (its frame becomes the "
                           "world frame), a root link or one fixed to it (default: a file "
                           "not attached to the world gets its one root link welded; a file "
                           "with a joint from 'world' is used as it is)")


def resolve(args: argparse.Namespace) -> tuple[str, argparse.Namespace]:
    """``(kind, args)``: the arm's kind (``one-link`` or ``n-link``) and ``args`` with its
    defaults filled in. Raises :class:`ConfigError` for an option of the other kind of arm
    (naming what to use instead) or a value count that does not fit the arm."""
    if args.model is not None and args.model_file is not None:
        raise ConfigError("give --model or --model-file, not both")
    model = args.model_file or args.model or ONE_LINK
    kind = model_kind(model)
    foreign = ONE_LINK_ONLY if kind == N_LINK else N_LINK_ONLY
    if model == "two-link":
        foreign = {**foreign, **FILE_ONLY}
    for dest, advice in foreign.items():
        if getattr(args, dest, None) is not None:
            option = "--" + dest.replace("_", "-")
            raise ConfigError(f"{option} does not apply to --model {model}: {advice}")
    values = dict(DEFAULTS[kind])
    values.update({k: v for k, v in vars(args).items() if v is not None and k in values})
    ns = argparse.Namespace(**{**vars(args), **values, "model": model})
    if kind == ONE_LINK:
        for option, x, count in (("--stiffness", ns.stiffness, 1), ("--motor-inertia", ns.motor_inertia, 1),
                                 ("--gamma-inv", ns.gamma_inv, 2)):
            if len(x) != count:
                raise ConfigError(f"{option} takes {count} value{'s' * (count > 1)} for --model "
                                  f"one-link, got {len(x)}")
        ns.stiffness, ns.motor_inertia = ns.stiffness[0], ns.motor_inertia[0]
        try:
            ns.kd = float(ns.kd)
        except ValueError:
            raise ConfigError(f"--kd must be a number for --model one-link ('auto' is for "
                              f"n-link arms), got {ns.kd!r}") from None
    else:
        if ns.gamma_inv is not None:
            if len(ns.gamma_inv) != 1:
                raise ConfigError(f"--gamma-inv takes one value for an n-link arm (every base "
                                  f"parameter), got {len(ns.gamma_inv)}")
            ns.gamma_inv = ns.gamma_inv[0]
        if ns.on_surface:
            if args.start not in (None, "surface"):
                raise ConfigError(f"--on-surface contradicts --start {args.start}")
            ns.start = "surface"
    return kind, ns
