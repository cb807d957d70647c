"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.
"""

from ._warnings import AccuracyWarning
from .analysis.envelope import (
           BumpEvents,
           Envelope,
           monte_carlo_envelope,
           reach_envelope,
           smallest_design,
)
from .analysis.params import Interval
from .analysis.safety import Bound, BoundCheck, DesignPoint, check_bounds, design_sweep, support
from .analysis.sensitivity import SensitivityTable, sensitivity
from .analysis.tube import simulate_tube
from .estimator.reach import KoopmanReach, ReachableSet
from .estimator.union import UnionSet, reach_union
from .plot import reachable_set_plot
from .sets.base import Ball, Box, Ellipsoid, LevelSet, Set
from .sets.projection import ProjectedSet
from .systems.quarter_car import quarter_car
from .systems.road import BumpRoad, RoadOutput, road_car, road_outputs

__all__ = ["AccuracyWarning", "Set", "Ball", "Box", "Ellipsoid", "LevelSet",
           "quarter_car", "simulate_tube", "KoopmanReach", "ReachableSet",
           "ProjectedSet", "reachable_set_plot", "Interval", "UnionSet", "reach_union",
           "sensitivity", "SensitivityTable", "support", "check_bounds", "Bound", "BoundCheck",
           "design_sweep", "DesignPoint", "BumpRoad", "RoadOutput", "road_car", "road_outputs",
           "BumpEvents", "Envelope", "reach_envelope", "monte_carlo_envelope", "smallest_design"]
__version__ = "0.1.0"
