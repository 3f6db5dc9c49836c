"""One n-link run of ``flexjoint-drake simulate --model two-link|ARM.urdf|ARM.sdf``, Case 1, 2 or 3.

The options are ``simulate``'s (:mod:`flexjoint_drake.simulate_options`); this module turns
them into arms, a box, gains and a run.

Outputs follow the one-link contract: ``<out>/summary.json`` (``runs[name]``),
``<out>/<name>/trajectory.csv`` (per joint i the one-link columns with the
suffix ``_i``, then theta_hat_j, V, V_dot) and ``<out>/<name>.png``.

Models: ``two-link`` (the planar 2-link arm of :mod:`flexjoint_drake.rigid.planar`;
the true plant is a perturbed arm inside the +/-3 % base-parameter box, as in
tests/test_nlink.py) or a ``.urdf`` / ``.sdf`` file (the true plant is the
file's arm itself: no inertia mismatch; only J differs, by half the J box).
A file whose links are not attached to the world gets its root link welded to
the world (``--base-link NAME`` welds another, see
:meth:`~flexjoint_drake.rigid.MultibodyArm.from_string`); the run prints which
and records it as ``welded_base`` (None: the file was attached already).

Desired trajectories: joint i moves 0 -> +/-``--amplitude`` rad (alternating sign)
with a C^4 rest-to-rest segment over 2 s (``--trajectory waypoints``, the default;
``sinusoid`` and ``exponential`` move by the same size). ``--start``: ``rest`` (default) at
rest with q1(0) = q1d(0) + --q1-offset (alternating sign) and the springs
pre-tensioned, q2 = q1 + zd(0), motors at rest (sigma(0) = -zd'(0), a short
reaching phase); ``surface``: the same q1 and sigma(0) = 0 exactly (needs a
motor-speed step q2'(0) = q1'(0) + zd'(0): a torque spike at t = 0, huge on
big arms); ``unloaded``: q2 = q1, q2' = 0.

Gains: ``--kd auto`` (default) places the rigid loop's r-pole of each joint
at ``--bandwidth`` (default 50 rad/s) for the nominal arm at q = 0:
D_ii r_i' = -K_i k_D,i r_i (Case 2, zd on the z scale) gives
k_D,i = bandwidth D_ii(0) / K_i, and Case 1 (zd = K^-1 (... - K_D r))
k_D,i = bandwidth D_ii(0). A uniform k_D on an arm whose distal inertias
are 1e3 times smaller than the proximal ones (the 7-joint chain) puts
those poles at ~1e7 /s and the integrator at ~1e-6 s steps. gamma_inv
defaults (:func:`flexjoint_drake.nlink.model.default_gamma_inv`, also the default of
``NLinkGains``, "auto") to 1 (Case 2) and mean K (Case 1: the same closed loop for
K = k I, see tests/test_nlink.py::test_case1_equals_case2_rescaled_when_k_is_known).
Case 3 (Craig's law): Kp = lambda^2, Kv = 2 lambda, Q = I, gamma_inv = 0.005
(its rate is driven by w = D1^^-T B^T P x, about K D^-1 times Case 2's r,
so the Case 2 value would be ~100x too fast on the planar arm), projection on.
Case 3 takes any diagonal K (one --stiffness value per joint); the true K is
K (1 + --k-error), inside the per-joint +/-6 % box, with a +/-2 % base-parameter
box (D1_hat = K^-1 D proven invertible over it on the planar arm; wider boxes make
it singular there).

Cost: the plain install has CasADi (compiled laws); the
README's n-link section has the measured cost per evaluation and per run
(``python benchmarks/nlink.py`` reproduces them). The
``--start surface --q1-offset 0.05`` start makes the first millisecond
stiff: the motors must start at |z'| ~ 1e3 rad/s, k_s(0) ~ 1e6. Case 3's
default gamma_inv (0.005, set for the planar arm) is stiff on arms with light
distal links: chain7 (K = 500) takes about 1e5 steps for 2 s with it, 507 with
``--gamma-inv 1e-6 --kp 100 --kv 20``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import ConfigError, DisturbanceConfig, SimulationOptions, TrajectoryConfig, check_real, check_values
from .results import write_summary
from .simulate_options import dead_zone_value

__all__ = ["cli_main", "run_nlink", "nlink_config", "nominal_arm"]


def _rigid_arms(model: str, base_link: str | None = None, quiet: bool = False):
    """(nominal, true) rigid arms of ``--model``: the planar 2-link arm and its perturbed
    twin, or the file's arm twice (its root link welded to the world, or ``base_link``'s;
    the weld is printed unless ``quiet``)."""
    from .rigid import MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
    if model == "two-link":
        nom = PlanarTwoLinkParameters()
        return (MultibodyArm.from_string(planar_two_link_urdf(nom)),
                MultibodyArm.from_string(planar_two_link_urdf(nom.replace(m1=1.015, m2=1.015,
                                                                          I1=0.0845))))
    rigid = MultibodyArm.from_file(model, base_link=base_link)
    if rigid.base_note is not None and not quiet:
        hint = " (choose another with --base-link)" if base_link is None else ""
        print(f"[nlink] {rigid.base_note}{hint}", flush=True)
    return rigid, rigid


def nominal_arm(args, quiet: bool = False):
    """The nominal FlexibleArm of the resolved options (``--model``, ``--base-link``,
    ``--stiffness``, ``--motor-inertia``)."""
    from .rigid import FlexibleArm
    rigid_nom, _ = _rigid_arms(args.model, getattr(args, "base_link", None), quiet)
    J0, K = _joint_values(args, rigid_nom.n)
    return FlexibleArm(rigid_nom, J=J0, K=K)


def _joint_values(args, n):
    K = np.array(args.stiffness, dtype=float)
    J0 = np.array(args.motor_inertia, dtype=float)
    for name, x in (("--stiffness", K), ("--motor-inertia", J0)):
        if x.shape not in ((1,), (n,)):
            raise ConfigError(f"{name} takes 1 or {n} values (one per joint), got {len(x)}")
        check_values(name, x, None, "positive")
    if args.case == 2 and K.shape != (1,) and not np.all(K == K[0]):
        raise ConfigError("Case 2 needs K = k I: give one --stiffness (or use --case 1 or 3)")
    return np.broadcast_to(J0, (n,)).copy(), np.broadcast_to(K, (n,)).copy()


def _uncertain_arms(args, rigid_nom):
    """((nominal, true, box), record) of ``--uncertainty``: the box derived from it, the true
    arm ``--true-arm`` (nominal, random with ``--seed``, vertex: the corner worst for F at
    random states and the run's reference, or a file) and its record (the summary's
    ``true_arm``: the choice and the true arm's physical values,
    :func:`~flexjoint_drake.nlink.uncertainty.choose_true_arm`)."""
    from .rigid import FlexibleArm, MultibodyArm
    from .nlink.uncertainty import (TRUE_ARM_CHOICES, Uncertainty, choose_true_arm, derive_box,
                                    jerk_states, nominal_factors, factor_names)
    J0, K = _joint_values(args, rigid_nom.n)
    nominal = FlexibleArm(rigid_nom, J=J0, K=K)
    uncertainty = Uncertainty.parse(args.uncertainty)
    box, _ = derive_box(nominal, uncertainty, args.case)
    choice, index = args.true_arm or "nominal", 0
    if choice.startswith("random:"):           # random:I, sample I of the study of --seed
        try:
            index = int(choice.split(":", 1)[1])
        except ValueError:
            index = -1
        if index < 0:
            raise ConfigError(f"--true-arm random:I takes a sample index I >= 0, got {choice!r}")
        choice = "random"
    if choice in TRUE_ARM_CHOICES:
        states = None
        if choice == "vertex":
            check_real("--t-final", args.t_final, "positive", whole_rule=True)
            states = jerk_states(nominal, _trajectories(args, nominal.n), args.t_final)
        true, record = choose_true_arm(nominal, uncertainty, args.case, choice, seed=args.seed,
                                       states=states, index=index)
        return (nominal, true, box), record
    if Path(choice).suffix.lower() not in (".urdf", ".sdf"):
        raise ConfigError(f"--true-arm takes {', '.join(TRUE_ARM_CHOICES)}, random:I or a "
                          f".urdf/.sdf file, "
                          f"got {choice!r}")
    if not Path(choice).is_file():
        raise ConfigError(f"--true-arm {choice}: no such file")
    true = FlexibleArm(MultibodyArm.from_file(choice, base_link=getattr(args, "base_link", None)),
                       J=J0, K=K)
    if true.rigid.regressor_model.n_theta != rigid_nom.regressor_model.n_theta or true.n != nominal.n:
        raise ConfigError(f"--true-arm {choice} is not an arm of --model {args.model}'s geometry")
    missing = box.contains(true.rigid.theta(), J0, float(K[0])) if args.case != 3 else \
        box.rigid.contains(true.rigid.theta(), J0, float(K[0]))
    missing = [m for m in missing if not m.startswith("k")]
    if missing and not args.allow_outside_box:
        raise ConfigError(f"--true-arm {choice} lies outside the box --uncertainty derives: "
                          f"{'; '.join(missing[:3])}; pass --allow-outside-box to simulate it "
                          f"anyway (no reaching guarantee)")
    # the file's link values (its principal moments in ascending order, as the nominal's)
    factors = dict(zip(factor_names(nominal), nominal_factors(true).tolist()))
    return (nominal, true, box), {"choice": choice, "seed": None, "factors": factors}


def _resolved_arms(args):
    """((nominal, true, box), true-arm record or None) of the resolved options."""
    from .rigid import FlexibleArm
    from .nlink.craig import Case3Box
    from .nlink.model import NLinkBox
    rigid_nom, rigid_true = _rigid_arms(args.model, getattr(args, "base_link", None))
    if getattr(args, "uncertainty", None) is not None:
        return _uncertain_arms(args, rigid_nom)
    if getattr(args, "true_arm", None) is not None:
        raise ConfigError("--true-arm needs --uncertainty (the box it must lie in)")
    J0, K = _joint_values(args, rigid_nom.n)
    k_rel = 0.06 if args.case == 3 else 0.1
    if args.case in (2, 3) and not abs(args.k_error) <= k_rel:
        raise ConfigError(f"--k-error must lie in the +/-{100 * k_rel:g} % K box of Case {args.case}, "
                          f"got {args.k_error}")
    K_true = K * (1.0 + args.k_error) if args.case in (2, 3) else K
    nominal = FlexibleArm(rigid_nom, J=J0, K=K)
    true = FlexibleArm(rigid_true, J=1.03 * J0, K=K_true)
    if args.case == 3:
        box = Case3Box.around(rigid_nom.theta(), nominal.J, K, theta_rel=0.02, J_rel=0.05, k_rel=k_rel)
    else:
        box = NLinkBox.around(rigid_nom.theta(), nominal.J, float(np.mean(K)), theta_rel=0.03,
                              J_rel=0.05, k_rel=0.1)
    return (nominal, true, box), None


def _arms(args):
    return _resolved_arms(args)[0]


def _kd(args, nominal):
    """k_D from --kd: a number, or auto (per joint, r-pole at --bandwidth; see the module doc)."""
    if args.kd != "auto":
        try:
            kd = float(args.kd)
        except ValueError:
            raise ConfigError(f"--kd must be a number or 'auto', got {args.kd!r}") from None
        return kd
    if not args.bandwidth > 0.0:
        raise ConfigError(f"--bandwidth must be > 0, got {args.bandwidth}")
    K = np.asarray(nominal.K, float)
    D0 = np.diag(nominal.rigid.mass_matrix(np.zeros(nominal.n)))
    return args.bandwidth * D0 if args.case == 1 else args.bandwidth * D0 / K


def _f_bound(args) -> str:
    """--f-bound, or with --uncertified the first-order bound ("linear") unless --f-bound names
    another uncertified one."""
    if not args.uncertified:
        return args.f_bound
    if args.f_bound == "certified":
        raise ConfigError("--uncertified contradicts --f-bound certified")
    return "linear" if args.f_bound == "auto" else args.f_bound


def nlink_config(args, arms=None):
    """The :class:`~flexjoint_drake.nlink.NLinkConfig` that the resolved n-link options
    ``args`` describe (arms, box, gains, trajectories, disturbances, start, simulation);
    ``arms``: (nominal, true, box) instead of the ones ``--model`` and ``--k-error`` make
    (the n-link studies pass their derived box)."""
    from .nlink.config import NLinkConfig
    from .nlink.model import DEFAULT_DELTA, NLinkGains, default_gamma_inv
    for option, value in (("--t-final", args.t_final), ("--log-period", args.log_period)):
        check_real(option, value, "positive", whole_rule=True)
    # the scalar gains by their option names, before anything is built (NLinkGains checks
    # them again, by the gains' names, for Python callers)
    for option, value in (("--lambda", args.lam), ("--phi", args.phi), ("--eps", args.eps),
                          ("--boundary-layer", args.boundary_layer), ("--kp", args.kp),
                          ("--kv", args.kv)):
        if value is not None and not isinstance(value, str):
            check_real(option, value, "positive", whole_rule=True)
    for value in np.ravel([] if args.gamma_inv is None else args.gamma_inv):
        check_real("--gamma-inv", value, "positive", whole_rule=True)
    nominal, true, box = _arms(args) if arms is None else arms
    n, K = nominal.n, np.asarray(nominal.K, float)
    kd = _kd(args, nominal)
    # the per-case default: the one table, shared with NLinkGains(gamma_inv="auto")
    gi = args.gamma_inv if args.gamma_inv is not None else default_gamma_inv(args.case, K)
    # boundary layer "auto" (no --boundary-layer): 0.1 in Cases 1, 2; Case 3 derives it when
    # the diagram is built (nlink/layer.py; the run's record says which and how)
    delta = args.boundary_layer
    if isinstance(delta, str) and args.case != 3:
        delta = DEFAULT_DELTA
    gains = NLinkGains(case=args.case, lam=args.lam, k_D=kd, gamma_inv=gi, phi=args.phi,
                       delta=delta, eps=args.eps, switching=args.switching,
                       kp=args.kp, kv=args.kv, projection=not args.no_projection,
                       dead_zone=dead_zone_value(args.dead_zone), f_bound=_f_bound(args),
                       f_margin=args.f_margin)
    traj = _trajectories(args, n)
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    dist = [DisturbanceConfig(amplitude=args.disturbance_amplitude,
                              frequency=args.disturbance_frequency,
                              offset=args.disturbance_offset, phase=float(i)) for i in range(n)]
    name = args.name or f"nlink_{Path(args.model).stem}_case{args.case}"
    return NLinkConfig(true_arm=true, nominal_arm=nominal, gains=gains, box=box,
                       allow_outside_box=bool(getattr(args, "allow_outside_box", False)),
                       trajectories=tuple(traj), disturbances=tuple(dist), start=args.start,
                       q1=tuple(args.q1_offset * sign), name=name,
                       simulation=SimulationOptions(t_final=args.t_final, log_period=args.log_period,
                                                    integrator=args.integrator,
                                                    accuracy=args.accuracy,
                                                    fixed_step=args.fixed_step))


def run_nlink(args) -> dict:
    """Build, run and save one n-link run described by parsed ``args``; returns the summary."""
    from .closed_loop import simulate
    arms, true_record = _resolved_arms(args)
    config = nlink_config(args, arms=arms)
    n, name = config.n, config.name
    print(f"[nlink] {args.model}, n = {n}, case {args.case}: simulating {args.t_final:g} s ...",
          flush=True)
    res = simulate(config, progress=lambda line: print(line, flush=True))
    res.record["model"] = args.model
    res.record["welded_base"] = getattr(config.nominal_arm.rigid, "welded_base", None)
    if getattr(args, "uncertainty", None) is not None:
        from .nlink.uncertainty import Uncertainty
        res.record["uncertainty"] = Uncertainty.parse(args.uncertainty).to_dict()
        res.record["true_arm"] = true_record
    res.extra["finite"] = bool(all(np.all(np.isfinite(v)) for v in res.ports.values()))
    summary = res.summary()
    out = Path(args.out)
    csv_path = res.to_csv(out / name / "trajectory.csv")
    write_summary(out / "summary.json", {name: summary})
    print(res.table(), flush=True)
    layer = res.record.get("boundary_layer")
    if layer is not None:             # Case 3: the layer delta chosen or checked per joint
        from .nlink.layer import LayerChoice
        print(f"[nlink] {LayerChoice.describe(layer)}", flush=True)
    print(f"[nlink] wrote {csv_path} and run {name!r} in {out / 'summary.json'}")
    if not args.no_plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig = res.plot(out / f"{name}.png",
                       title=f"Kwan-Yeung Case {args.case}, {Path(args.model).name} (n = {n})")
        plt.close(fig)
        print(f"[nlink] wrote {out / f'{name}.png'}")
    return summary


def _trajectories(args, n: int) -> list[TrajectoryConfig]:
    """The joints' desired trajectories (:func:`_trajectory`, sign alternating by joint)."""
    return [_trajectory(args, 1.0 if i % 2 == 0 else -1.0) for i in range(n)]


def _trajectory(args, sign: float) -> TrajectoryConfig:
    """Joint i's desired trajectory: the move of size --amplitude, sign alternating by joint."""
    amp = sign * args.amplitude
    if args.trajectory == "waypoints":
        return TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, amp))
    if args.trajectory == "sinusoid":
        return TrajectoryConfig(kind="sinusoid", amplitude=amp, frequency=args.frequency)
    return TrajectoryConfig(kind="exponential", final=amp)


def cli_main(args) -> int:
    from .rigid.base import ModelError
    try:
        summary = run_nlink(args)
    except ModelError as exc:
        raise ConfigError(str(exc)) from exc
    return 0 if summary["finite"] and not summary["diverged"] else 1
