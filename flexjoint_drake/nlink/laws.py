"""The n-link laws inside the library's systems, chosen by case.

``FlexibleJointPlant``, ``AdaptiveEstimator``, ``ReferenceGenerator`` and ``LyapunovMonitor``
(one class each for n = 1 and n > 1) take ``law=``, one of these functions bound to an arm's
regressor model; the base systems never import this package (it plugs into them). It attaches
the law object (:mod:`.systems` for Cases 1 and 2, :mod:`.case3` for Case 3) that declares the
ports, parameters and state on that system and computes its calcs.
"""

from __future__ import annotations

from ..backend import Backend
from .case3 import Case3EstimatorLaw, Case3MonitorLaw, Case3ReferenceLaw
from .systems import NLinkEstimatorLaw, NLinkMonitorLaw, NLinkPlantLaw, NLinkReferenceLaw

__all__ = ["plant_law", "estimator_law", "reference_law", "monitor_law"]


def _float_only(T, name: str) -> None:
    if T is not float:
        raise TypeError(f"{name} with a regressor model runs on float only (its laws are "
                        "compiled numpy/CasADi code); scalar conversion to AutoDiffXd or "
                        "Expression needs the closed-form one-link model (no regressor)")


def _no_options(name: str, options: dict) -> None:
    if options:
        raise TypeError(f"{name}: unknown option(s) {sorted(options)} for this case")


def plant_law(regressor, theta_r, J, K):
    """``FlexibleJointPlant(law=plant_law(regressor, theta_r, J, K))``: the arm of a regressor
    model with the true theta_r, J, K (:class:`NLinkPlantLaw`); ``theta_r`` of shape (N, p):
    an ensemble of N arms (``J``, ``K`` then per sample, (N, n), or shared)."""
    def attach(system, T, backend: Backend):
        _float_only(T, "FlexibleJointPlant")
        return NLinkPlantLaw(system, regressor, theta_r, J, K, backend)
    return attach


def estimator_law(regressor, **options):
    """``AdaptiveEstimator(gains, theta_hat0, law=estimator_law(regressor, ...))``: Case 1/2
    :class:`NLinkEstimatorLaw`; Case 3 (``gains["case"]``): Craig's law with ``options`` mask,
    lower, upper, projection (:class:`~.case3.Case3EstimatorLaw`)."""
    def attach(system, T, backend: Backend, gains: dict, theta_hat0, batch_size: int = 1):
        _float_only(T, "AdaptiveEstimator")
        opts = dict(options)
        if gains.get("case", 2) == 3:
            return Case3EstimatorLaw(system, regressor, opts.pop("mask"), gains, theta_hat0,
                                     backend=backend, batch_size=batch_size, **opts)
        _no_options("AdaptiveEstimator", opts)
        return NLinkEstimatorLaw(system, regressor, gains, theta_hat0, backend, batch_size)
    return attach


def reference_law(regressor, **options):
    """``ReferenceGenerator(gains, box, law=reference_law(regressor, ...))``: Case 1/2
    :class:`NLinkReferenceLaw` (option K, the known stiffness of Case 1); Case 3:
    :class:`~.case3.Case3ReferenceLaw` (option mask)."""
    def attach(system, T, backend: Backend, gains: dict, box, batch_size: int = 1):
        _float_only(T, "ReferenceGenerator")
        opts = dict(options)
        if gains.get("case", 2) == 3:
            return Case3ReferenceLaw(system, regressor, opts.pop("mask"), gains, box, backend,
                                     batch_size=batch_size, **opts)
        K = opts.pop("K", None)
        _no_options("ReferenceGenerator", opts)
        return NLinkReferenceLaw(system, regressor, gains, box, K, backend, batch_size)
    return attach


def monitor_law(regressor, **options):
    """``LyapunovMonitor(gains, law=monitor_law(regressor, ...))``: Case 1/2
    :class:`NLinkMonitorLaw`; Case 3: :class:`~.case3.Case3MonitorLaw` (option mask)."""
    def attach(system, T, backend: Backend, gains: dict, batch_size: int = 1):
        _float_only(T, "LyapunovMonitor")
        opts = dict(options)
        if gains.get("case", 2) == 3:
            return Case3MonitorLaw(system, regressor, opts.pop("mask"), gains,
                                   batch_size=batch_size, **opts)
        _no_options("LyapunovMonitor", opts)
        return NLinkMonitorLaw(system, regressor, gains, backend, batch_size)
    return attach
