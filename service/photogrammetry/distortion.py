"""Lens distortion: protocol tables, the odd polynomial, Brown radial + decentring.

Convention (CONVENTIONS.md "Interior orientation"): coordinates are image mm RELATIVE TO THE
PPA, x right, y up. Radial distortion dr (um in tables, mm in coefficients) at the IDEAL radius
moves a point outwards when positive::

    r_measured = r_ideal + dr(r_ideal),   x_measured = x_ideal (1 + dr(r_ideal) / r_ideal)

so ``to_measured`` (ideal -> measured) is closed form. ``to_ideal`` (measured -> ideal) solves,
for each point, ``r_ideal + dr(r_ideal) = r_measured`` by the fixed-point iteration
``r_ideal <- r_measured - dr(r_ideal)`` started at ``r_measured`` (the seed's correction
``x_ideal = x_measured (1 - dr(r)/r)`` iterated), then ``x_ideal = x_measured r_ideal /
r_measured``; it stops when ``|r_ideal + dr(r_ideal) - r_measured| <= tol_mm`` for every point
(default 1e-10 mm, CONVENTIONS.md asks for 1e-6 mm). The displacement is radial, so the azimuth
is the same for both points and the iteration is one-dimensional along the ray. Table slopes of
real protocols are ~1e-4, so each step gains ~4 digits; slopes >= 0.5 are refused (the inverse
would not be unique or the iteration would not contract).

Models, each with the same vectorised methods ``to_ideal(xy)``, ``to_measured(xy)``
(``(n, 2) -> (n, 2)`` or ``(2,) -> (2,)``) and ``max_abs_um(bounds_mm=...)``:

- :class:`NoDistortion`: the identity.
- :class:`RadialTableDistortion`: a protocol table, ``interpolation="linear"`` (np.interp
  style, piecewise linear) or ``"cubic"`` (scipy ``CubicSpline`` with ``dr''(0) = 0`` at r = 0
  and not-a-knot at the far end; see the class for why not PCHIP). Symmetric (one row, usually
  the mean) or per-diagonal (asymmetric): each semi-diagonal row acts along the azimuth of its
  fiducial, and a point between two diagonals gets the row values interpolated linearly in
  azimuth. Optional decentring as below.
- :class:`BrownDistortion`: Brown (1971) radial + decentring in the forward (distorting) sense
  of OpenCV and COLMAP, in mm; the odd polynomial of CONVENTIONS.md is its radial part.

:func:`fit_odd_polynomial` fits ``dr = k1 r^3 + k2 r^5 + k3 r^7 (+ k0 r)`` to a table by least
squares and reports the residual at every table radius.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline

from ._validate import FloatArray, as_float_array, as_points, positive_scalar, readonly
from .calibration import (
    MEAN_ROW,
    CalibrationError,
    CameraCalibration,
    DistortionTable,
    RadialCoefficients,
)
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints

__all__ = [
    "BrownDistortion",
    "ColmapModel",
    "DistortionModel",
    "Interpolation",
    "NoDistortion",
    "PolynomialFit",
    "RadialTableDistortion",
    "distortion_from_calibration",
    "fit_odd_polynomial",
    "format_grid",
]

Interpolation = Literal["linear", "cubic"]
ColmapModel = Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]

_DEFAULT_TOL_MM = 1e-10
_MAX_ITER = 60


class DistortionModel(Protocol):
    """What every distortion model offers (used by :mod:`.interior`)."""

    def to_ideal(self, xy: ArrayLike) -> FloatArray:
        """Measured -> ideal image coordinates (mm, relative to the PPA)."""
        ...

    def to_measured(self, xy: ArrayLike) -> FloatArray:
        """Ideal -> measured image coordinates (mm, relative to the PPA)."""
        ...

    def max_abs_um(
        self, *, bounds_mm: tuple[float, float, float, float], samples: int = 101
    ) -> float:
        """Largest displacement |measured - ideal| (um) over a rectangle of ideal points."""
        ...


# ----------------------------------------------------------------------------- helpers


def _xy_in(xy: ArrayLike) -> tuple[FloatArray, bool]:
    arr = as_float_array("xy", xy)
    single = arr.shape == (2,)
    return as_points("xy", arr, 2), single


def _xy_out(arr: FloatArray, single: bool) -> FloatArray:
    return arr[0] if single else arr


def format_grid(*, bounds_mm: tuple[float, float, float, float], samples: int = 101) -> FloatArray:
    """A ``samples x samples`` grid of points (``(samples**2, 2)``) over ``(xmin, ymin, xmax,
    ymax)``, edges and corners included."""
    if len(bounds_mm) != 4:
        raise ShapeMismatch(f"bounds_mm: expected (xmin, ymin, xmax, ymax), got {bounds_mm!r}")
    b = as_float_array("bounds_mm", bounds_mm)
    if not (b[2] > b[0] and b[3] > b[1]):
        raise ShapeMismatch(f"bounds_mm: expected xmin < xmax and ymin < ymax, got {bounds_mm}")
    if samples < 2:
        raise TooFewPoints(f"samples: at least 2 needed, got {samples}")
    gx, gy = np.meshgrid(np.linspace(b[0], b[2], samples), np.linspace(b[1], b[3], samples))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _max_abs_um(
    model: DistortionModel, bounds_mm: tuple[float, float, float, float], samples: int
) -> float:
    grid = format_grid(bounds_mm=bounds_mm, samples=samples)
    d = model.to_measured(grid) - grid
    return float(np.max(np.hypot(d[:, 0], d[:, 1])) * 1000.0)


def _decentring_delta(x: FloatArray, y: FloatArray, p1: float, p2: float) -> FloatArray:
    r2 = x * x + y * y
    return np.column_stack(
        [p1 * (r2 + 2 * x * x) + 2 * p2 * x * y, 2 * p1 * x * y + p2 * (r2 + 2 * y * y)]
    )


# ----------------------------------------------------------------------------- identity


@dataclass(frozen=True)
class NoDistortion:
    """No distortion: ``to_ideal`` and ``to_measured`` return their input (as float arrays)."""

    def to_ideal(self, xy: ArrayLike) -> FloatArray:
        """Identity."""
        arr, single = _xy_in(xy)
        return _xy_out(arr.copy(), single)

    def to_measured(self, xy: ArrayLike) -> FloatArray:
        """Identity."""
        arr, single = _xy_in(xy)
        return _xy_out(arr.copy(), single)

    def max_abs_um(
        self, *, bounds_mm: tuple[float, float, float, float], samples: int = 101
    ) -> float:
        """Always 0."""
        format_grid(bounds_mm=bounds_mm, samples=samples)
        return 0.0


# ----------------------------------------------------------------------------- tables


@dataclass(frozen=True, eq=False)
class RadialTableDistortion:
    """Radial distortion from a protocol table, symmetric or per semi-diagonal.

    Build with :meth:`symmetric` (one row) or :meth:`per_diagonal` (rows with azimuths), or
    from a calibration with :func:`distortion_from_calibration`.

    Radius interpolation of each row (``interpolation``, no default):

    - ``"linear"``: piecewise linear between table radii.
    - ``"cubic"``: ``scipy.interpolate.CubicSpline`` with ``bc_type=((2, 0.0), "not-a-knot")``.
      Radial distortion is an odd function of r, so its second derivative vanishes at r = 0;
      a C2 spline follows the smooth physical curve. PCHIP was not chosen: it forces a zero
      slope at every local extremum of the tabulated values (e.g. the -7 um at 80 mm of row 5
      of the seed), flattening the curve where the true extremum lies between table radii.

    A table not starting at r = 0 gets the point (0, 0) prepended. Beyond the last radius the
    curve is continued linearly with its end value and end slope (C1), for both
    interpolations: film corners lie past the last tabulated radius (the seed's table ends at
    140 mm, its corner fiducials are at 155.6 mm).

    Per-diagonal (asymmetric) scheme: row k acts along the azimuth ``theta_k`` of its fiducial
    seen from the PPA. A point at azimuth theta between the neighbouring azimuths ``theta_a <=
    theta < theta_b`` (cyclically) gets ``dr = (1 - t) dr_a(r) + t dr_b(r)``, ``t = (theta -
    theta_a) / (theta_b - theta_a)``. The displacement stays radial, so the azimuth of the ideal
    and the measured point is the same and the inverse is the 1-D iteration of the module text.

    Decentring ``p1, p2`` (1/mm, Fryer & Brown 1986 term order, see :class:`BrownDistortion`)
    may be added; the inverse is then the 2-D fixed-point iteration ``x <- x_m - delta(x)``,
    which reduces to the 1-D one when ``p1 = p2 = 0``.
    """

    radius_mm: FloatArray
    rows_um: FloatArray  # (m, K): one column per row
    azimuths_rad: FloatArray  # (K,), sorted ascending in [-pi, pi); empty for symmetric
    interpolation: Interpolation
    p1: float = 0.0
    p2: float = 0.0
    tol_mm: float = _DEFAULT_TOL_MM

    # -- construction

    @classmethod
    def symmetric(
        cls,
        *,
        radius_mm: ArrayLike,
        distortion_um: ArrayLike,
        interpolation: Interpolation,
        p1: float = 0.0,
        p2: float = 0.0,
        tol_mm: float = _DEFAULT_TOL_MM,
    ) -> RadialTableDistortion:
        """One row for every azimuth (usually the protocol's mean row)."""
        dr = as_float_array("distortion_um", distortion_um)
        if dr.ndim != 1:
            raise ShapeMismatch(f"distortion_um: expected shape (m,), got {dr.shape}")
        return cls._build(radius_mm, dr[:, None], np.zeros(0), interpolation, p1, p2, tol_mm)

    @classmethod
    def per_diagonal(
        cls,
        *,
        radius_mm: ArrayLike,
        rows_um: Sequence[ArrayLike],
        azimuths_rad: ArrayLike,
        interpolation: Interpolation,
        p1: float = 0.0,
        p2: float = 0.0,
        tol_mm: float = _DEFAULT_TOL_MM,
    ) -> RadialTableDistortion:
        """Rows for semi-diagonals at the given azimuths (rad, from +x towards +y)."""
        az = as_float_array("azimuths_rad", azimuths_rad)
        if az.ndim != 1 or len(rows_um) != az.shape[0]:
            raise ShapeMismatch(
                f"azimuths_rad: one per row expected, got {az.shape} for {len(rows_um)} rows"
            )
        if az.shape[0] < 2:
            raise TooFewPoints(f"rows_um: at least 2 semi-diagonals needed, got {az.shape[0]}")
        rows = np.column_stack([as_float_array(f"rows_um[{i}]", r) for i, r in enumerate(rows_um)])
        az = np.mod(az + np.pi, 2 * np.pi) - np.pi
        order = np.argsort(az)
        az = az[order]
        if np.any(np.diff(az) <= 1e-9) or (az[0] + 2 * np.pi - az[-1]) <= 1e-9:
            raise DegenerateConfiguration("azimuths_rad: two semi-diagonals share an azimuth")
        return cls._build(radius_mm, rows[:, order], az, interpolation, p1, p2, tol_mm)

    @classmethod
    def _build(
        cls,
        radius_mm: ArrayLike,
        rows: FloatArray,
        az: FloatArray,
        interpolation: Interpolation,
        p1: float,
        p2: float,
        tol_mm: float,
    ) -> RadialTableDistortion:
        if interpolation not in ("linear", "cubic"):
            raise ShapeMismatch(
                f"interpolation: must be 'linear' or 'cubic', got {interpolation!r}"
            )
        r = as_float_array("radius_mm", radius_mm)
        if r.ndim != 1 or r.shape[0] != rows.shape[0]:
            raise ShapeMismatch(
                f"radius_mm: {r.shape[0] if r.ndim == 1 else r.shape} radii but "
                f"{rows.shape[0]} values per row"
            )
        if r.shape[0] < 1 or r[0] < 0:
            raise ShapeMismatch("radius_mm: radii must be >= 0")
        bad = np.flatnonzero(np.diff(r) <= 0)
        if bad.size:
            raise ShapeMismatch(f"radius_mm: must be strictly increasing (index {int(bad[0]) + 1})")
        if r[0] == 0.0:
            if np.any(rows[0] != 0.0):
                raise ShapeMismatch("distortion_um: must be 0 at radius 0")
        else:
            r = np.concatenate([[0.0], r])
            rows = np.vstack([np.zeros((1, rows.shape[1])), rows])
        if interpolation == "cubic" and r.shape[0] < 4:
            raise TooFewPoints(
                f"radius_mm: cubic interpolation needs at least 4 radii (with 0), got {r.shape[0]}"
            )
        if r.shape[0] < 2:
            raise TooFewPoints("radius_mm: at least one radius > 0 needed")
        tol = positive_scalar("tol_mm", tol_mm)
        model = cls(
            radius_mm=readonly(r),
            rows_um=readonly(rows),
            azimuths_rad=readonly(az),
            interpolation=interpolation,
            p1=float(as_float_array("p1", p1)),
            p2=float(as_float_array("p2", p2)),
            tol_mm=tol,
        )
        slope = model._max_slope()
        if slope >= 0.5:
            raise DegenerateConfiguration(
                f"distortion_um: the table's slope reaches {slope:.3g} (dr per r); >= 0.5 "
                "leaves no unique, iterable inverse"
            )
        return model

    # -- evaluation

    def _spline(self) -> CubicSpline:
        cached = self.__dict__.get("_cs")
        if cached is None:
            cached = CubicSpline(
                self.radius_mm,
                self.rows_um,
                axis=0,
                bc_type=((2, np.zeros(self.rows_um.shape[1])), "not-a-knot"),
            )
            object.__setattr__(self, "_cs", cached)
        return cached

    def _rows_at(self, r: FloatArray) -> FloatArray:
        """dr (mm) of every row at radii r: ``(n, K)``."""
        rt, rows = self.radius_mm, self.rows_um
        rmax = rt[-1]
        inside = np.minimum(r, rmax)
        if self.interpolation == "linear":
            i = np.clip(np.searchsorted(rt, inside, side="right") - 1, 0, rt.shape[0] - 2)
            slope = (rows[i + 1] - rows[i]) / (rt[i + 1] - rt[i])[:, None]
            out = rows[i] + slope * (r - rt[i])[:, None]
        else:
            cs = self._spline()
            out = cs(inside)
            beyond = r > rmax
            if np.any(beyond):
                end = cs(rmax)
                end_slope = cs(rmax, 1)
                out = np.where(beyond[:, None], end + end_slope * (r - rmax)[:, None], out)
        return np.asarray(out, dtype=np.float64) / 1000.0

    def _dr_mm(self, r: FloatArray, theta: FloatArray) -> FloatArray:
        rows = self._rows_at(r)
        if self.azimuths_rad.shape[0] == 0:
            return rows[:, 0]
        az = self.azimuths_rad
        k = az.shape[0]
        th = np.mod(theta - az[0], 2 * np.pi) + az[0]  # in [az0, az0 + 2 pi)
        a = np.clip(np.searchsorted(az, th, side="right") - 1, 0, k - 1)
        b = (a + 1) % k
        az_b = np.where(b == 0, az[0] + 2 * np.pi, az[b])
        t = (th - az[a]) / (az_b - az[a])
        n = np.arange(r.shape[0])
        return np.asarray((1 - t) * rows[n, a] + t * rows[n, b], dtype=np.float64)

    def _delta(self, xy: FloatArray) -> FloatArray:
        x, y = xy[:, 0], xy[:, 1]
        r = np.hypot(x, y)
        dr = self._dr_mm(r, np.arctan2(y, x))
        factor = np.where(r > 0, dr / np.where(r > 0, r, 1.0), 0.0)
        delta = xy * factor[:, None]
        if self.p1 or self.p2:
            delta = delta + _decentring_delta(x, y, self.p1, self.p2)
        return np.asarray(delta, dtype=np.float64)

    def _max_slope(self) -> float:
        rt = self.radius_mm
        if self.interpolation == "linear":
            s = np.abs(np.diff(self.rows_um, axis=0) / np.diff(rt)[:, None])
            slope = float(s.max()) / 1000.0
        else:
            cs = self._spline()
            dense = np.linspace(0.0, rt[-1], 50 * rt.shape[0])
            slope = float(np.abs(cs(dense, 1)).max()) / 1000.0
        # Decentring's Lipschitz bound over the table's range.
        slope += 8.0 * (abs(self.p1) + abs(self.p2)) * float(rt[-1])
        return slope

    def dr_um(self, *, radius_mm: ArrayLike, azimuth_rad: ArrayLike | float = 0.0) -> FloatArray:
        """The interpolated radial distortion dr (um) at ideal radii (and azimuths)."""
        r = as_float_array("radius_mm", radius_mm)
        th = np.broadcast_to(as_float_array("azimuth_rad", azimuth_rad), r.shape)
        if np.any(r < 0):
            raise ShapeMismatch("radius_mm: must be >= 0")
        flat = self._dr_mm(r.ravel(), th.ravel())
        return np.asarray(flat.reshape(r.shape) * 1000.0, dtype=np.float64)

    # -- the model interface

    def to_measured(self, xy: ArrayLike) -> FloatArray:
        """Ideal -> measured: ``x_m = x_i + x_i dr(r_i)/r_i (+ decentring at x_i)``."""
        arr, single = _xy_in(xy)
        return _xy_out(arr + self._delta(arr), single)

    def to_ideal(self, xy: ArrayLike) -> FloatArray:
        """Measured -> ideal by the fixed-point iteration ``x_i <- x_m - delta(x_i)``.

        Without decentring this is ``r_i <- r_m - dr(r_i)`` along the ray of the point (see
        the module text). Raises :class:`NoConvergence` naming the worst point if the residual
        ``|x_i + delta(x_i) - x_m|`` is not below ``tol_mm`` within 60 iterations.
        """
        xm, single = _xy_in(xy)
        xi = xm.copy()
        for _ in range(_MAX_ITER):
            xi = xm - self._delta(xi)
            res = np.hypot(*(xi + self._delta(xi) - xm).T)
            if res.size == 0 or float(res.max()) <= self.tol_mm:
                return _xy_out(xi, single)
        worst = int(np.argmax(res))
        raise NoConvergence(
            f"xy: point {worst} did not converge to {self.tol_mm} mm "
            f"(residual {float(res[worst]):.3g} mm)"
        )

    def max_abs_um(
        self, *, bounds_mm: tuple[float, float, float, float], samples: int = 101
    ) -> float:
        """Largest |measured - ideal| (um) over a ``samples x samples`` grid of ideal points."""
        return _max_abs_um(self, bounds_mm, samples)


# ----------------------------------------------------------------------------- Brown


@dataclass(frozen=True)
class BrownDistortion:
    """Brown radial + decentring distortion in image mm (forward, distorting sense).

    With x, y the IDEAL coordinates relative to the PPA (mm, y up) and ``r^2 = x^2 + y^2``::

        x_m = x (1 + k0 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 x^2) + 2 p2 x y
        y_m = y (1 + k0 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 y^2)

    The radial part is ``dr = k0 r + k1 r^3 + k2 r^5 + k3 r^7`` (CONVENTIONS.md's odd
    polynomial; k0 r is a change of the camera constant f by ``k0 f``). The terms are Brown's
    (D. C. Brown, "Close-range camera calibration", PE 37(8), 1971) with the decentring term
    order of Fryer & Brown ("Lens distortion for close-range photogrammetry", PE&RS 52(1),
    1986): p1 goes with ``r^2 + 2 x^2``. SIGN and SENSE: the terms are evaluated at the ideal
    point and added to give the measured one, as OpenCV and COLMAP do. Brown and Fryer &
    Brown write them as corrections evaluated at the measured point and added to it; such
    coefficients are, to first order, the negatives of these.

    Units: k1 in mm^-2, k2 mm^-4, k3 mm^-6, p1, p2 mm^-1. OpenCV's (normalised x/f, y down):
    ``k1_cv = k1 f^2, k2_cv = k2 f^4, k3_cv = k3 f^6, p1_cv = -p2 f, p2_cv = p1 f`` (the y flip
    turns p2 into -p1_cv; OpenCV pairs p1 with 2xy in x): see :meth:`to_opencv`.

    ``to_ideal`` is Newton's method on the 2x2 analytic Jacobian (symmetric), started at the
    measured point, until ``|forward(x_i) - x_m| <= tol_mm`` for every point.
    """

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k0: float = 0.0
    tol_mm: float = _DEFAULT_TOL_MM

    def __post_init__(self) -> None:
        for name in ("k0", "k1", "k2", "k3", "p1", "p2"):
            object.__setattr__(self, name, float(as_float_array(name, getattr(self, name))))
        positive_scalar("tol_mm", self.tol_mm)

    @classmethod
    def from_opencv(
        cls, *, focal_mm: float, k1: float, k2: float, p1: float, p2: float, k3: float = 0.0
    ) -> BrownDistortion:
        """From OpenCV's coefficients (normalised coordinates, y down); see the class text."""
        f = positive_scalar("focal_mm", focal_mm)
        return cls(k1=k1 / f**2, k2=k2 / f**4, k3=k3 / f**6, p1=p2 / f, p2=-p1 / f)

    def to_opencv(self, *, focal_mm: float) -> tuple[float, float, float, float, float]:
        """OpenCV's ``(k1, k2, p1, p2, k3)`` for a camera of constant ``focal_mm`` (k0 = 0)."""
        f = positive_scalar("focal_mm", focal_mm)
        if self.k0:
            raise ShapeMismatch("k0: OpenCV has no linear radial term; fold it into f")
        return (self.k1 * f**2, self.k2 * f**4, -self.p2 * f, self.p1 * f, self.k3 * f**6)

    def _forward(self, xy: FloatArray) -> FloatArray:
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        s = self.k0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        out = xy * (1.0 + s)[:, None]
        if self.p1 or self.p2:
            out = out + _decentring_delta(x, y, self.p1, self.p2)
        return np.asarray(out, dtype=np.float64)

    def _jacobian(self, xy: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Entries (a, b, d) of the symmetric Jacobian [[a, b], [b, d]] of the forward map."""
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        s = self.k0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        t = 2 * self.k1 + r2 * (4 * self.k2 + 6 * self.k3 * r2)  # ds/dx = t x
        a = 1 + s + t * x * x + 6 * self.p1 * x + 2 * self.p2 * y
        b = t * x * y + 2 * self.p1 * y + 2 * self.p2 * x
        d = 1 + s + t * y * y + 2 * self.p1 * x + 6 * self.p2 * y
        return a, b, d

    def dr_um(self, *, radius_mm: ArrayLike) -> FloatArray:
        """Radial distortion dr (um) at ideal radii."""
        r = as_float_array("radius_mm", radius_mm)
        r2 = r * r
        dr = r * (self.k0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3)))
        return np.asarray(dr * 1000.0, dtype=np.float64)

    def to_measured(self, xy: ArrayLike) -> FloatArray:
        """Ideal -> measured (closed form, the class formula)."""
        arr, single = _xy_in(xy)
        return _xy_out(self._forward(arr), single)

    def to_ideal(self, xy: ArrayLike) -> FloatArray:
        """Measured -> ideal by Newton's method; :class:`NoConvergence` names a failing point."""
        xm, single = _xy_in(xy)
        xi = xm.copy()
        res = np.zeros(xm.shape[0])
        for _ in range(_MAX_ITER):
            e = self._forward(xi) - xm
            res = np.hypot(e[:, 0], e[:, 1])
            if res.size == 0 or float(res.max()) <= self.tol_mm:
                return _xy_out(xi, single)
            a, b, d = self._jacobian(xi)
            det = a * d - b * b
            if np.any(det <= 0):
                i = int(np.flatnonzero(det <= 0)[0])
                raise NoConvergence(
                    f"xy: point {i} lies beyond the fold of the distortion (Jacobian "
                    f"determinant {float(det[i]):.3g}); no unique ideal point"
                )
            xi = (
                xi
                - np.column_stack([d * e[:, 0] - b * e[:, 1], a * e[:, 1] - b * e[:, 0]])
                / (det[:, None])
            )
        worst = int(np.argmax(res))
        raise NoConvergence(
            f"xy: point {worst} did not converge to {self.tol_mm} mm "
            f"(residual {float(res[worst]):.3g} mm)"
        )

    def max_abs_um(
        self, *, bounds_mm: tuple[float, float, float, float], samples: int = 101
    ) -> float:
        """Largest |measured - ideal| (um) over a ``samples x samples`` grid of ideal points."""
        return _max_abs_um(self, bounds_mm, samples)


# ----------------------------------------------------------------------------- from a protocol


def distortion_from_calibration(
    *,
    calibration: CameraCalibration,
    interpolation: Interpolation | None,
    use: Literal["mean", "per_diagonal"] = "mean",
    tol_mm: float = _DEFAULT_TOL_MM,
) -> RadialTableDistortion | BrownDistortion | NoDistortion:
    """The distortion model of a calibration protocol.

    Parameters
    ----------
    calibration : CameraCalibration
    interpolation : {"linear", "cubic"} or None
        Required (no default): how a table is interpolated in radius. A calibration with a
        distortion table needs "linear" or "cubic"; None is accepted only for coefficient or
        distortion-free calibrations (which have nothing to interpolate).
    use : {"mean", "per_diagonal"}, default "mean"
        Which rows of a table: the mean row (symmetric model; the protocol must have it), or
        the semi-diagonal rows each along its fiducial's azimuth from the PPA (asymmetric).
    tol_mm : float
        Convergence tolerance of ``to_ideal`` (mm).

    Returns
    -------
    RadialTableDistortion for a table, BrownDistortion for coefficients and/or decentring
    alone, NoDistortion when the protocol has neither.
    """
    if not isinstance(calibration, CameraCalibration):
        raise ShapeMismatch("calibration: expected a CameraCalibration")
    if use not in ("mean", "per_diagonal"):
        raise ShapeMismatch(f"use: must be 'mean' or 'per_diagonal', got {use!r}")
    rd = calibration.radial_distortion
    dec = calibration.decentring
    p1, p2 = (dec.p1, dec.p2) if dec is not None else (0.0, 0.0)
    if isinstance(rd, DistortionTable):
        if interpolation is None:
            raise ShapeMismatch(
                "interpolation: the protocol has a distortion table; choose 'linear' or 'cubic'"
            )
        if use == "mean":
            if not rd.has_mean:
                raise CalibrationError(
                    "radial_distortion.distortion_um",
                    "no mean row; use='per_diagonal' or give the mean",
                )
            return RadialTableDistortion.symmetric(
                radius_mm=rd.radius_mm,
                distortion_um=rd.rows_um[MEAN_ROW],
                interpolation=interpolation,
                p1=p1,
                p2=p2,
                tol_mm=tol_mm,
            )
        keys = rd.diagonal_keys
        if len(keys) < 2:
            raise CalibrationError(
                "radial_distortion.distortion_um",
                f"per-diagonal use needs at least 2 semi-diagonal rows, got {len(keys)}",
            )
        x0, y0 = calibration.principal_point_mm
        az = [
            math.atan2(calibration.fiducials_mm[k][1] - y0, calibration.fiducials_mm[k][0] - x0)
            for k in keys
        ]
        return RadialTableDistortion.per_diagonal(
            radius_mm=rd.radius_mm,
            rows_um=[rd.rows_um[k] for k in keys],
            azimuths_rad=az,
            interpolation=interpolation,
            p1=p1,
            p2=p2,
            tol_mm=tol_mm,
        )
    if use != "mean":
        raise ShapeMismatch("use: 'per_diagonal' needs a distortion table with diagonal rows")
    if isinstance(rd, RadialCoefficients) or dec is not None:
        k = rd if isinstance(rd, RadialCoefficients) else RadialCoefficients(k1=0.0)
        return BrownDistortion(k1=k.k1, k2=k.k2, k3=k.k3, p1=p1, p2=p2, tol_mm=tol_mm)
    return NoDistortion()


# ----------------------------------------------------------------------------- polynomial fit


@dataclass(frozen=True, eq=False)
class PolynomialFit:
    """Least-squares fit of ``dr = k0 r + k1 r^3 + k2 r^5 + k3 r^7`` to a table row.

    Attributes
    ----------
    model : BrownDistortion
        The fitted radial model (p1 = p2 = 0); k's in mm units (r, dr in mm).
    k0, k1, k2, k3 : float
        The coefficients (k0 = 0 unless ``include_k0``).
    radius_mm : (m,)
        The table radii.
    residuals_um : (m,)
        Table minus fit at each radius (um).
    rms_um, max_abs_residual_um : float
        RMS and largest |residual| over the radii (um).
    dof : int
        Redundancy: number of radii > 0 minus the number of coefficients.
    """

    model: BrownDistortion
    k0: float
    k1: float
    k2: float
    k3: float
    radius_mm: FloatArray
    residuals_um: FloatArray
    rms_um: float
    max_abs_residual_um: float
    dof: int


def fit_odd_polynomial(
    *, radius_mm: ArrayLike, distortion_um: ArrayLike, include_k0: bool = False
) -> PolynomialFit:
    """Fit the odd polynomial of CONVENTIONS.md to a distortion table row by least squares.

    ``dr = k1 r^3 + k2 r^5 + k3 r^7``, plus ``k0 r`` when ``include_k0`` (default False;
    k0 r is a change of the camera constant by ``k0 f``, so a protocol normally leaves it out).
    Each table value has equal weight. Solved with ``numpy.linalg.lstsq`` on columns scaled by
    the largest radius (``(r / r_max)^j``), which keeps the system well conditioned.
    Radii at 0 carry no information (every term vanishes) and are not counted in ``dof``.
    """
    r = as_float_array("radius_mm", radius_mm)
    dr = as_float_array("distortion_um", distortion_um)
    if r.ndim != 1 or dr.shape != r.shape:
        raise ShapeMismatch(f"distortion_um: {dr.shape} values for radius_mm of shape {r.shape}")
    if np.any(r < 0):
        raise ShapeMismatch("radius_mm: must be >= 0")
    powers = [1, 3, 5, 7] if include_k0 else [3, 5, 7]
    n_info = int(np.unique(r[r > 0]).shape[0])
    if n_info < len(powers):
        raise TooFewPoints(f"radius_mm: {n_info} distinct radii > 0, at least {len(powers)} needed")
    scale = float(r.max())
    a = (r[:, None] / scale) ** np.array(powers, dtype=np.float64)[None, :]
    c, _, rank, _ = np.linalg.lstsq(a, dr / 1000.0, rcond=None)
    if rank < len(powers):
        raise DegenerateConfiguration("radius_mm: the radii do not determine the coefficients")
    coef = c / scale ** np.array(powers, dtype=np.float64)
    ks = dict(
        zip(["k0", "k1", "k2", "k3"] if include_k0 else ["k1", "k2", "k3"], coef, strict=True)
    )
    k0, k1, k2, k3 = (float(ks.get(n, 0.0)) for n in ("k0", "k1", "k2", "k3"))
    model = BrownDistortion(k0=k0, k1=k1, k2=k2, k3=k3)
    res = dr - model.dr_um(radius_mm=r)
    return PolynomialFit(
        model=model,
        k0=k0,
        k1=k1,
        k2=k2,
        k3=k3,
        radius_mm=readonly(r),
        residuals_um=readonly(res),
        rms_um=float(np.sqrt(np.mean(res**2))),
        max_abs_residual_um=float(np.max(np.abs(res))),
        dof=n_info - len(powers),
    )
