"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.
"""

from ._warnings import AccuracyWarning
from .sets import Ball, Box, Ellipsoid, LevelSet, Set

__all__ = ["AccuracyWarning", "Set", "Ball", "Box", "Ellipsoid", "LevelSet"]
__version__ = "0.1.0"
