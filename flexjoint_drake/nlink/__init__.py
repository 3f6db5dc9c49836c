"""Kwan & Yeung (1993) Cases 1, 2 and 3 on n-link flexible-joint arms.

Select the case with ``NLinkGains(case=1|2|3)`` (default 2): 1, K known;
2, K = k I with k unknown; 3, K diagonal and unknown (Craig's law with
projection, :mod:`.case3`). Case 1 reuses the Case 2 code paths (jerk
elimination, F bound, k_s); see model.py, "Case 1". Case 3 has its own
estimator, reference and monitor laws and shares the plant, the sources and
the sliding controller.

The systems are the library's own (:class:`~flexjoint_drake.FlexibleJointPlant`,
:class:`~flexjoint_drake.AdaptiveEstimator`, :class:`~flexjoint_drake.ReferenceGenerator`,
:class:`~flexjoint_drake.SlidingController`, :class:`~flexjoint_drake.LyapunovMonitor`,
...), one class each for n = 1 and n > 1: given ``law=`` (:mod:`.laws`) they run the laws of
:mod:`.systems` and :mod:`.case3` below, with the one-link port layouts at n joints.

Equation map (details and the derivations in :mod:`.model`):

==========================================  ==============================================
paper                                       here
==========================================  ==============================================
(2.1)-(2.2) plant, K diagonal              systems.NLinkPlantLaw
e1, v, r, a; adaptation (2.3b) / (2.14b)    systems.NLinkEstimatorLaw
zd (2.3a) / (2.14a), zd', zd''_0, jerk      model.fast_reference_signals, model.nominal_jerk,
elimination                                 model.case_stiffness, systems.NLinkReferenceLaw
bound F >= |f - f0|, proven over the box    certified.jerk_deviation_certified (default),
(uncertified: vertices, first order x       certified.choose_bound; model.jerk_deviation_bound,
margin)                                     model.jerk_deviation_linear
sigma, u (2.7), k_s (inequality after 2.7)  sliding.SlidingController (per joint)
V, V' (2.9) (Case 2: divided by k)         systems.NLinkMonitorLaw
Case 3: (2.16) zd, (2.23) + projection,     case3.Case3ReferenceLaw, case3.Case3EstimatorLaw,
(2.21) V, (2.24) V', P from Q               case3.Case3MonitorLaw, craig.lyapunov_matrix
Case 3: D1_hat invertible over the box      d1_certificate.certify (every q),
                                            d1_certificate.certify_at (per configuration)
Case 3: boundary layer delta per joint      layer.choose_case3_layer
closed loop                                 config.NLinkConfig with flexjoint_drake.simulate;
                                            diagram.build_nlink_diagram, simulate_nlink
N arms in one diagram (ensembles)           ensemble.simulate_nlink_ensemble with
                                            diagram.ArmParameters; port layout: samples
==========================================  ==============================================

Scalar type: float only (the closed-form one-link model converts). The regressor's Taylor jets (Y', Y'') take float
arrays only (``Regressor.jet`` casts to float), so the reference generator,
and hence the diagram, cannot be converted to AutoDiffXd; derivative checks
in tests use finite differences along runs instead.
"""

import importlib

#: Where each exported name lives. The package imports a module the first time one of its
#: names is used (PEP 562), so that importing ``flexjoint_drake`` or a light submodule of
#: this package (for the one-link example and its studies) does not load Drake's
#: multibody parser and the n-link laws (~0.2 s).
_EXPORTS = {
    "ArmParameters": "diagram", "NLinkDiagram": "diagram", "build_nlink_diagram": "diagram",
    "case1_stiffness": "diagram", "case2_stiffness": "diagram", "simulate_nlink": "diagram",
    "build_nlink_ensemble": "ensemble", "simulate_nlink_ensemble": "ensemble",
    "Case3Box": "craig", "NLinkConfig": "config", "NLinkBox": "model", "NLinkGains": "model",
    "default_gamma_inv": "model", "sliding_controller": "systems",
}

__all__ = ["ArmParameters", "Case3Box", "NLinkBox", "NLinkConfig", "NLinkDiagram", "NLinkGains",
           "sliding_controller", "build_nlink_diagram", "build_nlink_ensemble", "case1_stiffness",
           "case2_stiffness", "default_gamma_inv", "simulate_nlink", "simulate_nlink_ensemble"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value           # once imported, an ordinary attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
