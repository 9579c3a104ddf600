"""The adjusted block's results on plain arrays, as the report gives them: the residuals of
measured points against their given coordinates, standard deviations from covariance matrices
and the RMS of residuals.

A measured point's residual is ``adjusted - given`` per component (the service's sign, API.md
"results": residual = adjusted - given). A component has one only when it was given, when the
control point test did not leave it out of the control (then the given value is not what the
block was adjusted to: :func:`.variance.adjust_with_variance_components`, ``partial_control``)
and when the block determined the point (a check point that could not be intersected from the
adjusted images has no coordinates: ``BundleResult.check_intersected``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def residual_components(
    *, given: ArrayLike, left_out: ArrayLike, determined: ArrayLike
) -> BoolArray:
    """Which components of ``n`` measured points have a residual (module docstring).

    Parameters
    ----------
    given : (n, 3) bool
        The components given (X, Y, Z).
    left_out : (n, 3) bool
        The components that the control point test left out of the control.
    determined : (n,) bool
        The points that the block determined (adjusted coordinates).
    """
    g = np.asarray(given, dtype=bool)
    out = np.asarray(left_out, dtype=bool)
    det = np.asarray(determined, dtype=bool)
    if g.ndim != 2 or g.shape[1] != 3 or out.shape != g.shape or det.shape != g.shape[:1]:
        raise ValueError(
            f"given, left_out: (n, 3) and determined: (n,), got {g.shape}, {out.shape}, {det.shape}"
        )
    result: BoolArray = g & ~out & det[:, None]
    return result


def point_residuals(
    *, adjusted: ArrayLike, given: ArrayLike, has_residual: ArrayLike
) -> FloatArray:
    """``adjusted - given`` (n, 3) of measured points, NaN where a component has no residual
    (``has_residual`` False, e.g. from :func:`residual_components`; ``given`` may hold NaN
    there)."""
    a = np.asarray(adjusted, dtype=np.float64)
    g = np.asarray(given, dtype=np.float64)
    has = np.asarray(has_residual, dtype=bool)
    if a.ndim != 2 or a.shape[1] != 3 or g.shape != a.shape or has.shape != a.shape:
        raise ValueError(
            f"adjusted, given, has_residual: (n, 3), got {a.shape}, {g.shape}, {has.shape}"
        )
    out: FloatArray = np.full(a.shape, np.nan)
    out[has] = a[has] - g[has]
    return out


def standard_deviations(covariance: ArrayLike) -> FloatArray:
    """The standard deviations (n, k) of ``n`` covariance matrices (n, k, k): the square roots
    of their diagonals, a diagonal element below zero (rounding) taken as zero."""
    c = np.asarray(covariance, dtype=np.float64)
    if c.ndim != 3 or c.shape[1] != c.shape[2]:
        raise ValueError(f"covariance: (n, k, k), got {c.shape}")
    out: FloatArray = np.sqrt(np.clip(np.diagonal(c, axis1=1, axis2=2), 0.0, None))
    return out


def rms(values: ArrayLike) -> float:
    """The root mean square of ``values`` (all elements; NaN for none)."""
    v = np.asarray(values, dtype=np.float64)
    return float(np.sqrt(np.mean(v**2)))
