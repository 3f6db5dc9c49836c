"""flexjoint_drake: Kwan & Yeung (1993) robust adaptive sliding control as Drake systems.

Where each equation of the paper lives (one-link example, Case 2):

==========================  ==================================================
paper                       code
==========================  ==================================================
(3.1a), (3.1b) plant        plant.FlexibleJointPlant, model.link_acceleration,
                            model.motor_acceleration
(2.13) theta, Y             model.regressor, config.PlantParameters.theta
e1, v, r, a (Sec. 2.1)      tracking.tracking_errors
(2.14b) adaptation law      estimator.adaptation_law, estimator.AdaptiveEstimator
Remark 2 dead zone          estimator.dead_zone_radius, Gains.dead_zone
(2.14a)/(3.3) zd            reference.reference_signal, reference.ReferenceGenerator
q1''' (elimination)         model.link_jerk (nominal, in reference_signal)
|f - f0| bound F            reference.reference_signal, model.jerk_deviation_coefficients
(3.4) eta, sigma            sliding.sliding_control
(3.5) f0                    sliding.sliding_control
(2.7) u, k_s                sliding.sliding_control, sliding.switching_gain
reaching time               sliding.SlidingController (witness function)
(2.9a) V, (2.9b) V'         lyapunov.lyapunov_function, lyapunov.lyapunov_derivative
Fig. 2, Spong (1989) law    spong.spong_control, spong.SpongController, spong.SpongConfig
closed-loop eigenvalues     analysis.linearize_closed_loop, analysis.stability_map
any closed loop             closed_loop.build_closed_loop, closed_loop.simulate
                            (KwanYeungConfig, SpongConfig, nlink.NLinkConfig)
==========================  ==================================================

Quick use::

    from flexjoint_drake import KwanYeungConfig, simulate
    result = simulate(KwanYeungConfig())       # the paper's example
    print(result.table()); result.plot("fig1.png")

``simulate`` and ``build_closed_loop`` take a :class:`SpongConfig` or an
:class:`~flexjoint_drake.nlink.NLinkConfig` (n links) the same way.
"""

from .backend import Backend
from .config import (ConfigError, DisturbanceConfig, DivergenceBounds, Gains, InitialState,
                     KwanYeungConfig, NOMINAL, PAPER_BOX, ParameterBox, PlantParameters,
                     SimulationOptions, TRAJECTORY_KINDS, TRUE_PLANT, TrajectoryConfig)
from .diagram import KwanYeungDiagram, add_kwan_yeung, build_kwan_yeung_diagram
from .disturbance import DisturbanceSource
from .estimator import AdaptiveEstimator, dead_zone_radius
from .lyapunov import LyapunovMonitor
from .plant import FlexibleJointPlant
from .reference import ReferenceGenerator
from .results import Result, load_trajectory_csv, write_summary
from .simulation import DivergenceGuard, make_simulator, simulate_kwan_yeung
from .spong import SpongConfig, SpongController, SpongGains, build_spong_diagram
from .closed_loop import build_closed_loop, simulate
from .analysis import linearize_closed_loop, stability_map
from .sliding import SlidingController
from .testing import LyapunovIncreaseError, assert_lyapunov_nonincreasing
from .trajectories import DesiredTrajectory
from .visualization import save_diagram, show_diagram

__version__ = "0.1.0"

__all__ = [
    "Backend", "ConfigError", "DisturbanceConfig", "DivergenceBounds", "Gains", "InitialState",
    "KwanYeungConfig", "NOMINAL", "PAPER_BOX", "ParameterBox", "PlantParameters",
    "SimulationOptions", "TRAJECTORY_KINDS", "TRUE_PLANT", "TrajectoryConfig",
    "KwanYeungDiagram", "add_kwan_yeung", "build_kwan_yeung_diagram",
    "DisturbanceSource", "AdaptiveEstimator", "dead_zone_radius", "LyapunovMonitor",
    "FlexibleJointPlant", "ReferenceGenerator", "Result", "load_trajectory_csv",
    "write_summary", "DivergenceGuard", "make_simulator", "simulate", "simulate_kwan_yeung",
    "build_closed_loop", "SlidingController",
    "LyapunovIncreaseError", "assert_lyapunov_nonincreasing", "DesiredTrajectory",
    "save_diagram", "show_diagram",
    "SpongConfig", "SpongController", "SpongGains", "build_spong_diagram",
    "linearize_closed_loop", "stability_map",
]
