"""Errors of the photogrammetry core library.

Every function of :mod:`service.photogrammetry` raises only these (never a bare
``ValueError`` from deep inside numpy), and each message names the argument, the point or
the image that is wrong, so that a caller can pass it on to a user unchanged::

    PhotogrammetryError              base class (a ValueError: the input is at fault)
    ├── ShapeMismatch                an array has the wrong shape, or two arrays disagree
    ├── NonFiniteInput               NaN or infinity in an input array
    ├── TooFewPoints                 fewer points (or observations) than the method needs
    ├── DegenerateConfiguration      points on a line, gimbal lock, a singular normal matrix
    └── NoConvergence                an iteration did not converge within its limit
"""

from __future__ import annotations

__all__ = [
    "DegenerateConfiguration",
    "NoConvergence",
    "NonFiniteInput",
    "PhotogrammetryError",
    "ShapeMismatch",
    "TooFewPoints",
]


class PhotogrammetryError(ValueError):
    """Base class of every error the library raises on bad or unusable input."""


class ShapeMismatch(PhotogrammetryError):
    """An array argument has the wrong shape, or two arguments do not agree in length."""


class NonFiniteInput(PhotogrammetryError):
    """An input array holds NaN or infinity."""


class TooFewPoints(PhotogrammetryError):
    """Fewer points or observations than the method's minimum."""


class DegenerateConfiguration(PhotogrammetryError):
    """The geometry does not determine the unknowns (collinear points, gimbal lock, ...)."""


class NoConvergence(PhotogrammetryError):
    """An iterative solution did not converge within its iteration limit."""
