"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.  The package is layered, imports flowing
one way (see docs/architecture.md): systems, the Koopman core, sets, the
estimator, analyses, plots, and the paper job with its command line.
"""

from . import config
from ._warnings import AccuracyWarning
from .analysis.envelope import (
    Envelope,
    monte_carlo_envelope,
    reach_envelope,
    smallest_design,
)
from .analysis.events import BumpEvents
from .analysis.safety import (
    Bound,
    BoundCheck,
    DesignPoint,
    GuaranteedBound,
    check_bounds,
    design_sweep,
    support,
)
from .analysis.sensitivity import SensitivityTable, sensitivity
from .analysis.tube import simulate_tube
from .estimator.diagnostics import FitDiagnostics
from .estimator.guarantee import CalibratedSet, calibrate
from .estimator.parameters import Interval
from .estimator.parametric import ParametricUnion
from .estimator.persistence import load
from .estimator.reach import KoopmanReach
from .estimator.reachable_set import ReachableSet
from .estimator.union import reach_union
from .koopman.flow import IntegrationError
from .plot import reachable_set_plot
from .sets.base import ProjectedSet, Set
from .sets.convex import Ball, Box, Ellipsoid
from .sets.level import LevelSet
from .sets.shift import LevelShift
from .sets.union import UnionSet
from .systems.half_car import half_car
from .systems.quarter_car import quarter_car
from .systems.road import BumpRoad, RoadOutput, road_car, road_outputs

__all__ = ["AccuracyWarning", "Set", "Ball", "Box", "Ellipsoid", "LevelSet", "LevelShift",
           "quarter_car", "half_car", "simulate_tube", "KoopmanReach", "ReachableSet",
           "FitDiagnostics",
           "ProjectedSet", "reachable_set_plot", "Interval", "UnionSet", "ParametricUnion",
           "reach_union",
           "sensitivity", "SensitivityTable", "support", "check_bounds", "Bound", "BoundCheck",
           "design_sweep", "DesignPoint", "config", "load", "IntegrationError",
           "calibrate", "CalibratedSet", "GuaranteedBound", "BumpRoad", "RoadOutput", "road_car",
           "road_outputs", "BumpEvents", "Envelope", "reach_envelope", "monte_carlo_envelope",
           "smallest_design"]
__version__ = "0.1.0"
