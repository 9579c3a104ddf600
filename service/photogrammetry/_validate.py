"""Argument checks shared by the library's public functions (private module)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import NonFiniteInput, ShapeMismatch, TooFewPoints

FloatArray = NDArray[np.float64]


def as_float_array(name: str, value: ArrayLike) -> FloatArray:
    """Return ``value`` as a float64 array, raising :class:`NonFiniteInput` on NaN or inf."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeMismatch(f"{name}: not a numeric array ({exc})") from exc
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        where = tuple(int(i) for i in bad[0]) if bad.size else ()
        raise NonFiniteInput(f"{name}: non-finite value at index {where}")
    return arr


def as_points(name: str, value: ArrayLike, dim: int, *, minimum: int = 0) -> FloatArray:
    """Return an ``(n, dim)`` float array of finite points with ``n >= minimum``."""
    arr = as_float_array(name, value)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ShapeMismatch(f"{name}: expected shape (n, {dim}), got {arr.shape}")
    if arr.shape[0] < minimum:
        raise TooFewPoints(f"{name}: {arr.shape[0]} points given, at least {minimum} needed")
    return arr


def same_length(**arrays: Any) -> int:
    """Check that all arrays have the same first dimension and return it."""
    lengths = {name: int(np.shape(a)[0]) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        described = ", ".join(f"{k}: {v}" for k, v in lengths.items())
        raise ShapeMismatch(f"arrays differ in length ({described})")
    return next(iter(lengths.values()))


def positive_scalar(name: str, value: float) -> float:
    """Return ``value`` as a finite float > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ShapeMismatch(f"{name}: not a number ({value!r})") from exc
    if not np.isfinite(v):
        raise NonFiniteInput(f"{name}: non-finite value {v}")
    if v <= 0:
        raise ShapeMismatch(f"{name}: must be > 0, got {v}")
    return v


def weights_for(name: str, value: ArrayLike | None, n: int, dim: int) -> FloatArray:
    """Per-coordinate weights ``(n, dim)`` from ``None``, a per-point ``(n,)`` or ``(n, dim)``.

    Weights are inverse variances (``1 / sigma**2``); they must be finite and >= 0.
    """
    if value is None:
        return np.ones((n, dim))
    w = as_float_array(name, value)
    if w.shape == (n,):
        w = np.repeat(w[:, None], dim, axis=1)
    if w.shape != (n, dim):
        raise ShapeMismatch(f"{name}: expected shape ({n},) or ({n}, {dim}), got {w.shape}")
    if np.any(w < 0):
        i = int(np.argwhere(w < 0)[0][0])
        raise ShapeMismatch(f"{name}: negative weight at point {i}")
    return w


def readonly(arr: FloatArray) -> FloatArray:
    """Return ``arr`` (a fresh array) marked read-only, for frozen result dataclasses."""
    out = np.array(arr, dtype=np.float64, copy=True)
    out.flags.writeable = False
    return out
