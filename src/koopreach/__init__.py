"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.
"""

from ._warnings import AccuracyWarning
from .analysis.params import Interval
from .analysis.safety import Bound, BoundCheck, DesignPoint, check_bounds, design_sweep, support
from .analysis.sensitivity import SensitivityTable, sensitivity
from .analysis.tube import simulate_tube
from .estimator.reach import KoopmanReach, ReachableSet
from .estimator.union import UnionSet, reach_union
from .plot import reachable_set_plot
from .sets.base import Ball, Box, Ellipsoid, LevelSet, Set
from .sets.projection import ProjectedSet
from .systems.half_car import half_car
from .systems.quarter_car import quarter_car

__all__ = ["AccuracyWarning", "Set", "Ball", "Box", "Ellipsoid", "LevelSet",
           "quarter_car", "half_car", "simulate_tube", "KoopmanReach", "ReachableSet",
           "ProjectedSet", "reachable_set_plot", "Interval", "UnionSet", "reach_union",
           "sensitivity", "SensitivityTable", "support", "check_bounds", "Bound", "BoundCheck",
           "design_sweep", "DesignPoint"]
__version__ = "0.1.0"
