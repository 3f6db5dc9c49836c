"""The comparisons of runs: Spong's controller beside Kwan-Yeung (the paper's Fig. 2), and the
paper's one-link example on its two paths (:func:`compare_one_link_paths`,
``python -m flexjoint_drake.comparison``).

Fig. 2: Spong's controller beside Kwan-Yeung on soft and stiff joints.

Runs added to ``flexjoint-drake reproduce`` (same RUN contract as
``kwan_yeung``, plus ``divergence_time``/``divergence_reason``, which every
run has, and ``closed_loop_eigenvalues``):

=====================  =====================================================
run                    configuration
=====================  =====================================================
``spong_k7.5``         the paper's plant and box (k = 7.5, k0 = 5), Spong's
                       default gains (:class:`~flexjoint_drake.spong.SpongGains`:
                       K_D = 50, Kv = 6.32 from critical fast damping at k0)
``spong_k1600``        k = 1600 (Spong's own example), box k0 = 1066.7 +/- 50 %
                       (:func:`~flexjoint_drake.analysis.stiffness_box`),
                       Kv = 92.4 (same rule)
``kwan_yeung_k1600``   k = 1600, the same box (its k_s is built from it)
=====================  =====================================================

The k = 1600 plant lies outside the paper's box; instead of
``allow_outside_box`` both k = 1600 runs get a box around it in which the true
plant has the paper's relative place (upper corner), so the Kwan-Yeung
switching gain keeps its guarantee. The summary records the box
(``parameter_box``) and says so (``parameter_box_rule``).

The one-link example on both paths: the one-link closed forms
(``simulate(KwanYeungConfig())``) against the generic n-link laws on the same run
(:func:`~flexjoint_drake.nlink.one_link.one_link_nlink_config`: the pendulum URDF, n = 1,
p = 2), for each choice of the n-link bound F; the numbers of
tests/test_one_link_as_nlink.py and of the README's "The paper's example as n = 1".
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .analysis import eigenvalue_record, stiffness_box
from .closed_loop import simulate
from .config import KwanYeungConfig, TRUE_PLANT
from .spong import SpongConfig, plot_fig2

__all__ = ["comparison_configs", "run_comparison", "BOX_RULE", "compare_one_link_paths"]

BOX_RULE = ("box around the true stiffness: k0 = k/1.5, delta k = k0/2 (the paper's relative "
            "placement, true plant at the upper corner); I, J, MgL as in the paper")


def comparison_configs() -> dict:
    """{run name: config} of the Fig. 2 comparison runs (see the module docstring)."""
    stiff = TRUE_PLANT.replace(k=1600.0)
    return {
        "spong_k7.5": SpongConfig(),
        "spong_k1600": SpongConfig(plant=stiff, box=stiffness_box(1600.0)),
        "kwan_yeung_k1600": KwanYeungConfig(plant=stiff, box=stiffness_box(1600.0)),
    }


def run_comparison(out, summary_path, plot: bool = True, reference=None) -> dict:
    """Simulate :func:`comparison_configs`, write CSVs, summary entries and ``fig2_spong.png``.

    ``reference``: an already simulated Kwan-Yeung run on the paper's plant,
    drawn in Fig. 2 for contrast. Returns the results by run name.
    """
    from .results import write_summary
    out = Path(out)
    results = {}
    for name, cfg in comparison_configs().items():
        print(f"[{name}] simulating {cfg.simulation.t_final:g} s ...", flush=True)
        res = simulate(cfg, name=name, progress=lambda line: print(line, flush=True))
        res.extra.update(eigenvalue_record(cfg))
        if name.endswith("k1600"):
            res.extra["parameter_box_rule"] = BOX_RULE
        res.to_csv(out / name / "trajectory.csv")
        write_summary(summary_path, {name: res.summary()})
        print(res.table(), flush=True)
        _print_eigenvalues(name, res.extra)
        results[name] = res
    if plot:
        import matplotlib.pyplot as plt
        runs = [results["spong_k7.5"]] + ([reference] if reference is not None else []) + [
            results["spong_k1600"], results["kwan_yeung_k1600"]]
        plt.close(plot_fig2(runs, out / "fig2_spong.png"))
        print(f"wrote {out / 'fig2_spong.png'}")
    return results


def _print_eigenvalues(name: str, extra: dict) -> None:
    if "closed_loop_eigenvalues" not in extra:
        return
    eig = ", ".join(f"{re:.3g}{im:+.3g}j" for re, im in extra["closed_loop_eigenvalues"])
    print(f"  closed-loop eigenvalues (estimates frozen): {eig}\n"
          f"  largest real part: frozen {extra['closed_loop_max_real']:+.3f}, "
          f"with adaptation {extra['closed_loop_max_real_adaptive']:+.3f} 1/s", flush=True)


def compare_one_link_paths(config: KwanYeungConfig = KwanYeungConfig(),
                           f_bounds=("vertices", "certified", "linear"), backend=None) -> list[dict]:
    """The one-link run of ``config`` against its n-link translation
    (:func:`~flexjoint_drake.nlink.one_link.one_link_nlink_config`) for each ``f_bound``:
    one row per path with steps, reaching time [s], the largest differences from the
    one-link run of e1 [rad], u [N m], sigma [rad/s], theta_hat (the paper's order) and V,
    and max |e1| over the last second [rad] (the numbers of tests/test_one_link_as_nlink.py).
    ``backend``: the n-link laws' route (None: the default)."""
    # the n-link laws (and Drake's multibody parser) only when compared, not for reproduce
    from .nlink.one_link import PAPER_ORDER, one_link_nlink_config

    def flat(x):
        return np.asarray(x, float).reshape(len(x), -1)[:, 0]

    def last_second(r):
        return float(np.max(np.abs(flat(r["e1"])[r.t >= r.t[-1] - 1.0])))

    ref = simulate(config)
    th_ref = np.column_stack([ref["theta_hat_1"], ref["theta_hat_2"]])
    rows = [dict(path="one-link", steps=ref.steps, reaching_time=ref.reaching_time,
                 last_second_e1=last_second(ref))]
    for f_bound in f_bounds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)        # the uncertified bounds' warning
            r = simulate(one_link_nlink_config(config, f_bound=f_bound), backend=backend)
        row = dict(path=f"n-link {f_bound}", steps=r.steps, reaching_time=r.reaching_time,
                   last_second_e1=last_second(r))
        same_t = len(r.t) == len(ref.t) and np.allclose(r.t, ref.t)
        for name in ("e1", "u", "sigma", "V"):
            x = flat(r[name]) if same_t else np.interp(ref.t, r.t, flat(r[name]))
            row[f"max_d{name}"] = float(np.max(np.abs(x - flat(ref[name]))))
        th = np.asarray(r["theta_hat"])[:, :2][:, PAPER_ORDER]
        if same_t:
            row["max_dtheta_hat"] = float(np.max(np.abs(th - th_ref)))
        rows.append(row)
    return rows


def main() -> None:
    """``python -m flexjoint_drake.comparison``: :func:`compare_one_link_paths` on the paper's
    run, printed (the Fig. 2 comparison runs in ``flexjoint-drake reproduce``)."""
    for row in compare_one_link_paths():
        print("  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in row.items()))


if __name__ == "__main__":
    main()
