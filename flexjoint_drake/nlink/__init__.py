"""Kwan & Yeung (1993) Cases 1 (K known) and 2 (K = k I, k unknown) on n-link flexible-joint arms.

Select the case with ``NLinkGains(case=1|2)`` (default 2). Case 1 reuses the
Case 2 code paths (jerk elimination, F bound, k_s); see model.py, "Case 1".

Equation map (details and the derivations in :mod:`.model`):

==========================================  ==============================================
paper                                       here
==========================================  ==============================================
(2.1)-(2.2) plant, K diagonal              systems.NLinkPlant
e1, v, r, a; adaptation (2.3b) / (2.14b)    systems.NLinkEstimator
zd (2.3a) / (2.14a), zd', zd''_0, jerk      model.reference_signals, model.nominal_jerk,
elimination                                 model.case_stiffness, systems.NLinkReference
bound F >= |f - f0| (box vertices)          model.jerk_deviation_bound
sigma, u (2.7), k_s (inequality after 2.7)  systems.NLinkSlidingController (sliding.py math)
V, V' (2.9) (Case 2: divided by k)         systems.NLinkLyapunovMonitor
closed loop                                 diagram.build_nlink_diagram, simulate_nlink
==========================================  ==============================================

Scalar type: float only. The regressor's Taylor jets (Y', Y'') take float
arrays only (``Regressor.jet`` casts to float), so the reference generator,
and hence the diagram, cannot be converted to AutoDiffXd; derivative checks
in tests use finite differences along runs instead.
"""

from .diagram import (NLinkDiagram, NLinkResult, build_nlink_diagram, case1_stiffness,
                      case2_stiffness, simulate_nlink)
from .model import NLinkBox, NLinkGains
from .systems import (NLinkDisturbance, NLinkEstimator, NLinkLyapunovMonitor, NLinkPlant,
                      NLinkReference, NLinkSlidingController, NLinkTrajectory)

__all__ = ["NLinkBox", "NLinkDiagram", "NLinkDisturbance", "NLinkEstimator", "NLinkGains",
           "NLinkLyapunovMonitor", "NLinkPlant", "NLinkReference", "NLinkResult",
           "NLinkSlidingController", "NLinkTrajectory", "build_nlink_diagram", "case1_stiffness",
           "case2_stiffness",
           "simulate_nlink"]
