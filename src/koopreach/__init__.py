"""Koopman-spectrum reachable sets for python-control nonlinear systems.

Use as ``import koopreach as kr``.
"""

from ._warnings import AccuracyWarning

__all__ = ["AccuracyWarning"]
__version__ = "0.1.0"
