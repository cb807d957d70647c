"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.
"""

from ._warnings import AccuracyWarning
from .plot import reachable_set_plot
from .projection import ProjectedSet
from .quarter_car import quarter_car
from .reach import KoopmanReach, ReachableSet
from .sets import Ball, Box, Ellipsoid, LevelSet, Set
from .tube import simulate_tube

__all__ = ["AccuracyWarning", "Set", "Ball", "Box", "Ellipsoid", "LevelSet",
           "quarter_car", "simulate_tube", "KoopmanReach", "ReachableSet",
           "ProjectedSet", "reachable_set_plot"]
__version__ = "0.1.0"
