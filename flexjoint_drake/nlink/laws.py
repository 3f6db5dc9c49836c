"""The n-link laws inside the library's systems, chosen by case.

``FlexibleJointPlant``, ``AdaptiveEstimator``, ``ReferenceGenerator`` and ``LyapunovMonitor``
(one class each for n = 1 and n > 1) take ``regressor=``; these functions attach the law
object (:mod:`.systems` for Cases 1 and 2, :mod:`.case3` for Case 3) that declares the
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


def plant_law(system, T, regressor, theta_r, J, K, backend: Backend):
    """The plant of a regressor model: :class:`NLinkPlantLaw` (true theta_r, J, K)."""
    _float_only(T, "FlexibleJointPlant")
    return NLinkPlantLaw(system, regressor, theta_r, J, K, backend)


def estimator_law(system, T, regressor, gains: dict, theta_hat0, backend: Backend, **options):
    """Case 1/2: :class:`NLinkEstimatorLaw`; Case 3 (``gains["case"]``): Craig's law with
    ``options`` mask, lower, upper, projection (:class:`~.case3.Case3EstimatorLaw`)."""
    _float_only(T, "AdaptiveEstimator")
    if gains.get("case", 2) == 3:
        return Case3EstimatorLaw(system, regressor, options.pop("mask"), gains, theta_hat0,
                                 backend=backend, **options)
    _no_options("AdaptiveEstimator", options)
    return NLinkEstimatorLaw(system, regressor, gains, theta_hat0, backend)


def reference_law(system, T, regressor, gains: dict, box, backend: Backend, **options):
    """Case 1/2: :class:`NLinkReferenceLaw` (option K, the known stiffness of Case 1);
    Case 3: :class:`~.case3.Case3ReferenceLaw` (option mask)."""
    _float_only(T, "ReferenceGenerator")
    if gains.get("case", 2) == 3:
        return Case3ReferenceLaw(system, regressor, options.pop("mask"), gains, box, backend,
                                 **options)
    K = options.pop("K", None)
    _no_options("ReferenceGenerator", options)
    return NLinkReferenceLaw(system, regressor, gains, box, K, backend)


def monitor_law(system, T, regressor, gains: dict, backend: Backend, **options):
    """Case 1/2: :class:`NLinkMonitorLaw`; Case 3: :class:`~.case3.Case3MonitorLaw` (option mask)."""
    _float_only(T, "LyapunovMonitor")
    if gains.get("case", 2) == 3:
        return Case3MonitorLaw(system, regressor, options.pop("mask"), gains, **options)
    _no_options("LyapunovMonitor", options)
    return NLinkMonitorLaw(system, regressor, gains, backend)
