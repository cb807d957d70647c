"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.
"""

from ._warnings import AccuracyWarning
from .params import Interval
from .plot import reachable_set_plot
from .projection import ProjectedSet
from .quarter_car import quarter_car
from .reach import KoopmanReach, ReachableSet
from .safety import Bound, BoundCheck, DesignPoint, check_bounds, design_sweep, support
from .sensitivity import SensitivityTable, sensitivity
from .sets import Ball, Box, Ellipsoid, LevelSet, Set
from .tube import simulate_tube
from .union import UnionSet, reach_union

__all__ = ["AccuracyWarning", "Set", "Ball", "Box", "Ellipsoid", "LevelSet",
           "quarter_car", "simulate_tube", "KoopmanReach", "ReachableSet",
           "ProjectedSet", "reachable_set_plot", "Interval", "UnionSet", "reach_union",
           "sensitivity", "SensitivityTable", "support", "check_bounds", "Bound", "BoundCheck",
           "design_sweep", "DesignPoint"]
__version__ = "0.1.0"
