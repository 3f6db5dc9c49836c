"""The paper's comparison (Fig. 2): Spong's controller beside Kwan-Yeung on soft and stiff joints.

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
"""

from __future__ import annotations

from pathlib import Path

from .analysis import eigenvalue_record, stiffness_box
from .closed_loop import simulate
from .config import KwanYeungConfig, TRUE_PLANT
from .spong import SpongConfig, plot_fig2

__all__ = ["comparison_configs", "run_comparison", "BOX_RULE"]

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
