#!/usr/bin/env python
"""Cost of the n-link closed loop: per derivative evaluation, and a 10 s 2-link run vs the one-link example.

    python benchmarks/nlink.py [--t-final 10] [--evals 300] [--skip-runs] [--backends numpy casadi]

What it measures, in one process (the machine is noisy, +-30 % run to run: the
one-link reference run is made in the same process and ratios are against it):

1. Per derivative evaluation, for the planar 2-link arm and the 7-joint chain7
   (Case 2, started on the sliding surface, the states of a short run; chain7 with
   the F bounds ``f_bound`` = certified (the default), vertices and linear, see
   nlink/model.py and nlink/certified.py; and chain7
   in Case 3 with the CLI's gains, from rest), for each
   regressor back end (``numpy``; ``casadi-vm``, CasADi's virtual machine, and
   ``casadi``, compiled to C when the machine has a compiler, when CasADi is
   importable: the diagrams are built with ``backend=Backend(...)``, see
   flexjoint_drake/backend.py and flexjoint_drake/rigid/fast.py):

   - ``controller``: the estimator, reference and sliding calcs (the controller's
     ``u`` with the plant's measurement and the sources' outputs already cached),
   - ``diagram``: one whole ``CalcTimeDerivatives`` after a change of state,
   - the same split by system (plant measurement, estimator, reference).

   Best of 7 passes over ``--evals`` evaluations [us].
   ``floor``: the same controller ports with no math (:func:`floor_system`), measured
   in the same run: what Drake and pybind cost any Python LeafSystems wired like this
   (``controller_over_floor`` is the ratio).
2. Wall time of the one-link paper example (``simulate(KwanYeungConfig())``, default
   options, 10 s) and of a 2-link Case 2 run over ``--t-final`` s with
   ``simulate_nlink``'s default integrator settings, the default back end.
   Reported: wall, steps, derivative evaluations, the ratio to the one-link run.
3. What dominates: the top functions of a cProfile of 2-link evaluations.

The last line of stdout is one JSON object with every figure. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import time

import numpy as np

from flexjoint_drake import Backend, KwanYeungConfig, compile_cache, simulate
from flexjoint_drake.backend import find_compiler
from flexjoint_drake.config import TrajectoryConfig
from flexjoint_drake.nlink import (
    NLinkBox,
    NLinkGains,
    build_nlink_diagram,
    simulate_nlink,
)
from flexjoint_drake.rigid import (
    FlexibleArm,
    MultibodyArm,
    PlanarTwoLinkParameters,
    planar_two_link_urdf,
)


def two_link_system(log_period=0.01, f_bound="auto", backend=None):
    """The CLI's / tests' 2-link Case 2 setup: true plant inside a +/-3 % box, on the surface."""
    nom = PlanarTwoLinkParameters()
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom)), J=[1.0, 1.0], K=20.0)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom.replace(m1=1.02, m2=1.02,
                                                                                 I1=0.085))),
                       J=[1.03, 1.03], K=21.0)
    box = NLinkBox.around(nominal.rigid.theta(), nominal.J, 20.0, theta_rel=0.03, J_rel=0.05,
                          k_rel=0.1)
    return _system(nominal, true, box, log_period, f_bound, backend)


def chain7_system(log_period=0.01, f_bound="auto", backend=None):
    rigid = MultibodyArm.chain7()
    n = rigid.n
    nominal = FlexibleArm(rigid, J=np.ones(n), K=20.0)
    true = FlexibleArm(rigid, J=np.full(n, 1.03), K=21.0)
    box = NLinkBox.around(rigid.theta(), nominal.J, 20.0, theta_rel=0.03, J_rel=0.05, k_rel=0.1)
    return _system(nominal, true, box, log_period, f_bound, backend)


def chain7_case3_system(log_period=0.01, f_bound="auto", backend=None):
    """chain7, Case 3, as the CLI's `--case 3 --stiffness 500 --kp 100 --kv 20 --gamma-inv 1e-6`."""
    from flexjoint_drake.nlink.craig import Case3Box
    rigid = MultibodyArm.chain7()
    n = rigid.n
    nominal = FlexibleArm(rigid, J=np.ones(n), K=500.0)
    true = FlexibleArm(rigid, J=np.full(n, 1.03), K=525.0)
    box = Case3Box.around(rigid.theta(), nominal.J, np.full(n, 500.0), theta_rel=0.02, J_rel=0.05,
                          k_rel=0.06)
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, float(0.5 * s)))
            for s in sign]
    gains = NLinkGains(case=3, lam=2.0, kp=100.0, kv=20.0, gamma_inv=1e-6, f_bound=f_bound)
    system = build_nlink_diagram(true, nominal, box=box, gains=gains, trajectories=traj,
                                 log_period=log_period, backend=backend)
    return system, system.create_context(pretension=True)


def _system(nominal, true, box, log_period, f_bound="auto", backend=None):
    n = nominal.n
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    traj = [TrajectoryConfig(kind="waypoints", times=(0.0, 2.0), waypoints=(0.0, float(0.5 * s)))
            for s in sign]
    system = build_nlink_diagram(true, nominal, box=box, gains=NLinkGains(lam=2.0, f_bound=f_bound),
                                 trajectories=traj, log_period=log_period, backend=backend)
    return system, system.create_context(q1=0.05 * sign, on_surface=True)


def backend_named(name: str) -> Backend:
    """The Backend of a ``--backends`` name: numpy, casadi-vm, or casadi (compiled when the
    machine has a C compiler, else the virtual machine); kernels as the default's."""
    kernels = Backend.default().kernels
    if name == "casadi":
        return Backend("compiled" if find_compiler() else "casadi-vm", kernels=kernels)
    return Backend(name, kernels=kernels)


def _states(system, context, count):
    """``count`` (t, x) along the first 0.2 s of the run, as a simulation visits them."""
    n = system.n
    x0 = context.get_continuous_state_vector().CopyToVector()
    rng = np.random.default_rng(0)
    out = []
    for i in range(count):
        x = x0.copy()
        x[:4 * n] += 1e-3 * rng.standard_normal(4 * n)   # plant states
        out.append((0.2 * i / count, x))
    return out


def per_evaluation(system, context, evals):
    """Best-of-7 mean cost [us] of the controller calcs, the whole diagram and each system."""
    d = system.diagram
    c = context.Clone()
    deriv = d.AllocateTimeDerivatives()
    states = _states(system, c, evals)
    subs = {name: (getattr(system, name), port) for name, port in (
        ("plant", "measurement"), ("trajectory", "q1d"), ("disturbance", "d_bound"),
        ("estimator", "theta_hat"), ("reference", "zd"), ("controller", "u"))}
    ctxs = {name: s.GetMyContextFromRoot(c) for name, (s, _) in subs.items()}
    ports = {name: s.GetOutputPort(port) for name, (s, port) in subs.items()}

    def set_state(t, x):
        c.SetTime(t)
        c.SetContinuousState(x)

    best = {}
    for _ in range(7):
        acc = {"diagram": 0.0, "controller": 0.0, "plant": 0.0, "estimator": 0.0, "reference": 0.0}
        for t, x in states:
            set_state(t, x)
            s = time.perf_counter()
            d.CalcTimeDerivatives(c, deriv)
            acc["diagram"] += time.perf_counter() - s
            set_state(t, x)
            s = time.perf_counter()
            ports["plant"].Eval(ctxs["plant"])
            acc["plant"] += time.perf_counter() - s
            ports["trajectory"].Eval(ctxs["trajectory"])      # sources: not the controller
            ports["disturbance"].Eval(ctxs["disturbance"])
            s = time.perf_counter()
            ports["controller"].Eval(ctxs["controller"])     # estimator + reference + sliding
            acc["controller"] += time.perf_counter() - s
            set_state(t, x)
            ports["plant"].Eval(ctxs["plant"])
            ports["trajectory"].Eval(ctxs["trajectory"])
            s = time.perf_counter()
            ports["estimator"].Eval(ctxs["estimator"])
            acc["estimator"] += time.perf_counter() - s
            s = time.perf_counter()
            ports["reference"].Eval(ctxs["reference"])
            acc["reference"] += time.perf_counter() - s
        for k, v in acc.items():
            best[k] = min(best.get(k, np.inf), v / len(states) * 1e6)
    return best


def floor_system(n, theta_size, adaptation=True):
    """The controller's LeafSystems with its ports and no math: each calc Evals its inputs
    and writes a constant. Drake's and pybind's share of a controller evaluation (the floor
    any Python LeafSystems with these ports pay), measured in the same run as a baseline."""
    from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

    class Stub(LeafSystem):
        def __init__(self, inputs, outputs, state=0):
            super().__init__()
            ins = [self.DeclareVectorInputPort(k, size) for k, size in inputs]
            if state:
                self.DeclareContinuousState(state)
            for name, size in outputs:
                const = np.zeros(size)

                def calc(context, output, const=const):
                    for port in ins:
                        port.Eval(context)
                    output.get_mutable_value()[:] = const
                self.DeclareVectorOutputPort(name, size, calc, prerequisites_of_calc={
                    self.all_input_ports_ticket(), self.all_state_ticket(),
                    self.all_parameters_ticket()})
            self.DeclareNumericParameter(BasicVector(np.zeros(3)))

        def DoCalcTimeDerivatives(self, context, derivatives):
            pass

    b = DiagramBuilder()
    plant = b.AddSystem(Stub([], [("measurement", 5 * n)], state=4 * n))
    traj = b.AddSystem(Stub([], [("q1d", 5 * n), ("d_bound", n)]))
    flag = [("adaptation", 1)] if adaptation else []      # Case 3 has no adaptation port
    est = b.AddSystem(Stub([("measurement", 5 * n), ("q1d", 5 * n)],
                           [("theta_hat", theta_size)] + flag, state=theta_size))
    ref = b.AddSystem(Stub([("measurement", 5 * n), ("q1d", 5 * n), ("theta_hat", theta_size)]
                           + flag, [("zd", 4 * n)]))
    sl = b.AddSystem(Stub([("measurement", 5 * n), ("zd", 4 * n), ("d_bound", n)],
                          [("sliding", 6 * n), ("u", n)]))
    for dst in (est, ref, sl):
        b.Connect(plant.GetOutputPort("measurement"), dst.GetInputPort("measurement"))
    for dst in (est, ref):
        b.Connect(traj.GetOutputPort("q1d"), dst.GetInputPort("q1d"))
    b.Connect(est.GetOutputPort("theta_hat"), ref.GetInputPort("theta_hat"))
    if adaptation:
        b.Connect(est.GetOutputPort("adaptation"), ref.GetInputPort("adaptation"))
    b.Connect(ref.GetOutputPort("zd"), sl.GetInputPort("zd"))
    b.Connect(traj.GetOutputPort("d_bound"), sl.GetInputPort("d_bound"))
    diagram = b.Build()
    return diagram, (plant, traj, sl)


def floor_cost(system, evals):
    """Best-of-7 mean cost [us] of the floor's ``u`` (:func:`floor_system` with ``system``'s
    port sizes), evaluated as :func:`per_evaluation` evaluates the controller's."""
    est = system.estimator
    adaptation = any(est.get_output_port(i).get_name() == "adaptation"
                     for i in range(est.num_output_ports()))
    diagram, (plant, traj, sl) = floor_system(system.n, est.GetOutputPort("theta_hat").size(),
                                              adaptation)
    c = diagram.CreateDefaultContext()
    pc, tc, sc = (s.GetMyContextFromRoot(c) for s in (plant, traj, sl))
    x = c.get_continuous_state_vector().CopyToVector()
    best = np.inf
    for _ in range(7):
        acc = 0.0
        for i in range(evals):
            c.SetTime(1e-3 * i)
            c.SetContinuousState(x + 1e-9 * i)
            plant.GetOutputPort("measurement").Eval(pc)
            traj.GetOutputPort("q1d").Eval(tc)
            traj.GetOutputPort("d_bound").Eval(tc)
            s = time.perf_counter()
            sl.GetOutputPort("u").Eval(sc)        # n > 1: u needs no sliding calc (sliding.py)
            acc += time.perf_counter() - s
        best = min(best, acc / evals * 1e6)
    return best


def profile_top(system, context, evals, top=12):
    d = system.diagram
    c = context.Clone()
    deriv = d.AllocateTimeDerivatives()
    states = _states(system, c, evals)
    pr = cProfile.Profile()
    pr.enable()
    for t, x in states:
        c.SetTime(t)
        c.SetContinuousState(x)
        d.CalcTimeDerivatives(c, deriv)
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t-final", type=float, default=10.0, help="2-link run length [s] (default 10)")
    parser.add_argument("--evals", type=int, default=300, help="evaluations per timing pass (default 300)")
    parser.add_argument("--skip-runs", action="store_true", help="only the per-evaluation costs")
    parser.add_argument("--backends", nargs="+", default=None,
                        help="regressor back ends to time (default: numpy, and casadi if importable)")
    args = parser.parse_args(argv)
    default = Backend.default()
    have = default.casadi
    backends = args.backends or (["numpy"] + (["casadi-vm", "casadi"] if have else []))
    out = {"backends": backends, "default_backend": "casadi" if have else "numpy",
           "default": str(default), "compiler": find_compiler(), "per_eval_us": {}}
    for backend in backends:
        # casadi-vm: CasADi's virtual machine; casadi: compiled to C (cached; the first
        # use on a machine compiles, see setup_s and compile_s)
        b = backend_named(backend)
        for name, make, bound in (("two-link", two_link_system, "auto"),
                                  ("chain7", chain7_system, "certified"),
                                  ("chain7", chain7_system, "vertices"),
                                  ("chain7", chain7_system, "linear"),
                                  ("chain7-case3", chain7_case3_system, "certified"),
                                  ("chain7-case3", chain7_case3_system, "linear")):
            compile_before = sum(compile_cache.COMPILE_TIMES.values())
            start = time.perf_counter()
            system, context = make(f_bound=bound, backend=b)
            system.diagram.CalcTimeDerivatives(context, system.diagram.AllocateTimeDerivatives())
            setup = time.perf_counter() - start      # build + (casadi) recording / compiling
            cost = per_evaluation(system, context, args.evals)
            cost["floor"] = floor_cost(system, args.evals)
            cost["controller_over_floor"] = cost["controller"] / cost["floor"]
            cost["setup_s"] = setup
            cost["compile_s"] = sum(compile_cache.COMPILE_TIMES.values()) - compile_before
            cost["f_bound"] = system.reference.f_bound
            key = f"{name}/{backend}/{cost['f_bound']}"
            out["per_eval_us"][key] = cost
            print(f"[{key}] setup {setup:.2f} s (compiling {cost['compile_s']:.2f} s); per "
                  "evaluation [us]: " + ", ".join(f"{k} {v:.0f}" for k, v in cost.items()
                                                 if k not in ("setup_s", "compile_s", "f_bound",
                                                              "controller_over_floor"))
                  + f" (controller / floor {cost['controller_over_floor']:.2f})",
                  flush=True)
    system, context = two_link_system()
    print(f"\nprofile of 2-link evaluations (default back end: {default}):")
    print(profile_top(system, context, args.evals))
    if not args.skip_runs:
        one = simulate(KwanYeungConfig())
        out["one_link"] = {"wall_s": one.wall_time, "steps": one.steps, "t_final": 10.0}
        print(f"one-link paper example, 10 s: {one.wall_time:.2f} s wall, {one.steps} steps", flush=True)
        system, context = two_link_system()
        res = simulate_nlink(system, args.t_final, context)
        out["two_link"] = {
            "wall_s": res.wall_time, "steps": res.steps, "t_final": args.t_final,
            "ratio_to_one_link": res.wall_time / one.wall_time,
            "ratio_per_simulated_second": (res.wall_time / args.t_final) / (one.wall_time / 10.0),
            "max_abs_e1_final": float(np.abs(res.block("tracking_error", 0)[-1]).max())}
        print(f"2-link Case 2, {args.t_final:g} s: {res.wall_time:.2f} s wall, {res.steps} steps, "
              f"{out['two_link']['ratio_to_one_link']:.1f} x the one-link run", flush=True)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
