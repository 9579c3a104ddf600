"""The bundle block adjustment problem: unknowns, observations, weights, datum.

A :class:`BundleProblem` holds everything the solver needs, as arrays with one row per image,
point or observation (DESIGN.md "Bundle block adjustment"):

- images ``k``: camera index, initial projection centre (m) and omega-phi-kappa (rad);
- cameras ``c``: camera constant f and principal point (mm) — the interior orientation is
  already applied to the observations, which are *ideal* image coordinates in mm;
- points ``n``: initial object coordinates (m) and a role: tie, control or check;
- observations ``m``: image coordinates (mm) of a point in an image, with sigmas (mm);
- control: given coordinates of control points with per-component sigmas (m); a component
  that is not given (xy-only or z-only control) has sigma ``inf``;
- optional GNSS projection centres and IMU attitudes with sigmas;
- optional weighted priors on each camera's self-calibration parameters (f, x0, y0, K1, K2,
  K3, P1, P2 of :func:`._kernels._design`): a value and a sigma per parameter, ``inf`` free,
  0 held at the value, finite a weighted observation ``prior = parameter`` that counts in the
  redundancy (used only for the parameters that :attr:`.solver.AdjustmentOptions.self_calibration`
  estimates).

Check points are measured in images but never enter the adjustment: their observations are
kept apart and the points are intersected with the adjusted images afterwards.

The names and units of the unknowns (:data:`EXTERIOR_ELEMENTS`, :data:`CALIBRATION_PARAMETERS`)
are those of the design rows and of the results' and messages' parameter names.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validate import FloatArray, as_float_array, readonly
from ..errors import NonFiniteInput, ShapeMismatch, TooFewPoints

__all__ = [
    "CALIBRATION_PARAMETERS",
    "CALIBRATION_UNITS",
    "EXTERIOR_ELEMENTS",
    "EXTERIOR_UNITS",
    "BundleProblem",
    "PointRole",
    "problem_from_arrays",
]

IntArray = NDArray[np.int64]

#: Self-calibration parameters of a camera, in the order of the design rows.
CALIBRATION_PARAMETERS = ("f", "x0", "y0", "K1", "K2", "K3", "P1", "P2")
#: Units of the calibration parameters (K and P in mm at the normalising radius r0).
CALIBRATION_UNITS = ("mm", "mm", "mm", "mm@r0", "mm@r0", "mm@r0", "mm@r0", "mm@r0")
#: Exterior orientation elements of an image, in the order of the design rows.
EXTERIOR_ELEMENTS = ("X0", "Y0", "Z0", "omega", "phi", "kappa")
#: Units of the exterior orientation elements.
EXTERIOR_UNITS = ("m", "m", "m", "rad", "rad", "rad")


class PointRole(IntEnum):
    """Role of an object point in the adjustment."""

    TIE = 0
    CONTROL = 1
    CHECK = 2


@dataclass(frozen=True)
class BundleProblem:
    """A validated bundle adjustment problem (build it with :func:`problem_from_arrays`).

    Attributes
    ----------
    image_camera : (k,) int
        Camera (interior orientation group) of each image.
    position, angles : (k, 3)
        Initial projection centres (m) and omega, phi, kappa (rad).
    focal_mm : (c,), principal_point_mm : (c, 2)
        Camera constants and principal points.
    points : (n, 3)
        Initial object coordinates (m).
    point_role : (n,) int
        :class:`PointRole` of each point.
    obs_image, obs_point : (m,) int
        Image and point of each observation.
    obs_mm : (m, 2)
        Ideal image coordinates (mm).
    obs_sigma_mm : (m, 2)
        Standard deviations of the image coordinates (mm).
    obs_mm_per_px : (m,)
        Size of a pixel of each observation's image in mm (from its interior orientation),
        to report residuals in pixels; 1 when unknown.
    control_xyz : (n, 3)
        Given coordinates of control and check points (m); zero for tie points.
    control_sigma_m : (n, 3)
        Standard deviations of the given coordinates (m); ``inf`` where a component is not
        given (and for tie and check points).
    gnss_image, gnss_xyz, gnss_sigma_m
        Observed projection centres of some images (``(g,)``, ``(g, 3)``, ``(g, 3)``).
    imu_image, imu_angles, imu_sigma_rad
        Observed omega, phi, kappa of some images (``(a,)``, ``(a, 3)``, ``(a, 3)``).
    calibration_prior : (c, 8)
        Prior values of each camera's f, x0, y0 (mm), K1, K2, K3, P1, P2 (mm at the
        normalising radius, :func:`._kernels._design`); default: the start (``focal_mm``,
        ``principal_point_mm``, no distortion).
    calibration_prior_sigma : (c, 8)
        Their standard deviations (same units): ``inf`` free (the default), 0 held at the
        prior value, finite a weighted prior observation.
    calibration_start : (c, 8)
        Start values of the self-calibration parameters (a warm start); default
        ``focal_mm``, ``principal_point_mm`` and no distortion (which stay the default
        prior).
        (``dataclasses.replace`` of ``focal_mm`` does not move the start or the prior:
        build a changed camera with :func:`problem_from_arrays`.)
    image_names, point_names, camera_names
        Names used in messages and results.
    """

    image_camera: IntArray
    position: FloatArray
    angles: FloatArray
    focal_mm: FloatArray
    principal_point_mm: FloatArray
    points: FloatArray
    point_role: IntArray
    obs_image: IntArray
    obs_point: IntArray
    obs_mm: FloatArray
    obs_sigma_mm: FloatArray
    obs_mm_per_px: FloatArray
    control_xyz: FloatArray
    control_sigma_m: FloatArray
    gnss_image: IntArray
    gnss_xyz: FloatArray
    gnss_sigma_m: FloatArray
    imu_image: IntArray
    imu_angles: FloatArray
    imu_sigma_rad: FloatArray
    image_names: tuple[str, ...]
    point_names: tuple[str, ...]
    calibration_prior: FloatArray = field(default_factory=lambda: np.zeros((0, 8)))
    calibration_prior_sigma: FloatArray = field(default_factory=lambda: np.zeros((0, 8)))
    camera_names: tuple[str, ...] = ()
    calibration_start: FloatArray = field(default_factory=lambda: np.zeros((0, 8)))

    def __post_init__(self) -> None:
        c = int(self.focal_mm.shape[0])
        if self.calibration_start.shape != (c, 8):
            start = np.zeros((c, 8))
            start[:, 0] = self.focal_mm
            start[:, 1:3] = self.principal_point_mm
            object.__setattr__(self, "calibration_start", readonly(start))
        if self.calibration_prior.shape != (c, 8):
            prior = np.zeros((c, 8))
            prior[:, 0] = self.focal_mm
            prior[:, 1:3] = self.principal_point_mm
            object.__setattr__(self, "calibration_prior", readonly(prior))
        if self.calibration_prior_sigma.shape != (c, 8):
            object.__setattr__(self, "calibration_prior_sigma", readonly(np.full((c, 8), np.inf)))
        if len(self.camera_names) != c:
            object.__setattr__(self, "camera_names", tuple(f"#{i}" for i in range(c)))

    @property
    def n_cameras(self) -> int:
        return int(self.focal_mm.shape[0])

    @property
    def n_images(self) -> int:
        return int(self.position.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_observations(self) -> int:
        return int(self.obs_mm.shape[0])

    @property
    def has_control(self) -> bool:
        """True when control points or GNSS centres can fix a datum."""
        ctrl = self.point_role == PointRole.CONTROL
        return bool(np.isfinite(self.control_sigma_m[ctrl]).any() or self.gnss_image.size)


def _ints(name: str, value: ArrayLike | None, length: int | None, upper: int) -> IntArray:
    arr = np.asarray([] if value is None else value)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ShapeMismatch(f"{name}: must be integers")
    arr = arr.astype(np.int64).reshape(-1)
    if length is not None and arr.shape[0] != length:
        raise ShapeMismatch(f"{name}: expected {length} entries, got {arr.shape[0]}")
    if arr.size and (arr.min() < 0 or arr.max() >= upper):
        bad = int(arr[(arr < 0) | (arr >= upper)][0])
        raise ShapeMismatch(f"{name}: index {bad} out of range 0..{upper - 1}")
    return arr


def _rows(name: str, value: ArrayLike | None, n: int, dim: int, *, default: float) -> FloatArray:
    if value is None:
        return np.full((n, dim), default)
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0 or (arr.ndim == 1 and arr.shape[0] == n and (dim > 1 or n != 1)):
        arr = np.repeat(np.broadcast_to(arr, (n,))[:, None], dim, axis=1)
    if arr.shape != (n, dim):
        try:
            arr = np.broadcast_to(arr, (n, dim))
        except ValueError:
            raise ShapeMismatch(
                f"{name}: expected a scalar, ({n},) or ({n}, {dim}), got shape {arr.shape}"
            ) from None
    if np.isnan(arr).any():
        raise NonFiniteInput(f"{name}: NaN at row {int(np.argwhere(np.isnan(arr))[0][0])}")
    return np.array(arr)


def _sigmas(name: str, value: ArrayLike | None, n: int, dim: int, default: float) -> FloatArray:
    arr = _rows(name, value, n, dim, default=default)
    if np.any(arr <= 0):
        raise ShapeMismatch(f"{name}: sigmas must be > 0 (row {int(np.argwhere(arr <= 0)[0][0])})")
    return arr


def problem_from_arrays(
    *,
    image_camera: ArrayLike,
    position: ArrayLike,
    angles: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike,
    points: ArrayLike,
    point_role: ArrayLike,
    obs_image: ArrayLike,
    obs_point: ArrayLike,
    obs_mm: ArrayLike,
    obs_sigma_mm: ArrayLike,
    obs_mm_per_px: ArrayLike | None = None,
    control_xyz: ArrayLike | None = None,
    control_sigma_m: ArrayLike | None = None,
    gnss_image: ArrayLike | None = None,
    gnss_xyz: ArrayLike | None = None,
    gnss_sigma_m: ArrayLike | None = None,
    imu_image: ArrayLike | None = None,
    imu_angles: ArrayLike | None = None,
    imu_sigma_rad: ArrayLike | None = None,
    image_names: tuple[str, ...] | list[str] | None = None,
    point_names: tuple[str, ...] | list[str] | None = None,
    calibration_prior: ArrayLike | None = None,
    calibration_prior_sigma: ArrayLike | None = None,
    camera_names: Sequence[str] | NDArray[Any] | None = None,
    calibration_start: ArrayLike | None = None,
) -> BundleProblem:
    """Validate arrays into a :class:`BundleProblem`.

    Sigmas broadcast: a scalar, one per row or one per component. ``control_sigma_m`` may be
    ``inf`` for components that are not given (``components: "xy"`` or ``"z"`` in API.md).
    ``calibration_prior`` and ``calibration_prior_sigma`` are ``(c, 8)`` (one row per camera,
    columns f, x0, y0, K1, K2, K3, P1, P2) or broadcast to it; sigmas ``>= 0`` (``inf`` free,
    0 held).

    Raises
    ------
    ShapeMismatch, NonFiniteInput, TooFewPoints
        Naming the argument and row.
    """
    C = as_float_array("position", position).reshape(-1, 3)
    k = C.shape[0]
    if k == 0:
        raise TooFewPoints("position: no images")
    A = as_float_array("angles", angles)
    if A.shape != (k, 3):
        raise ShapeMismatch(f"angles: expected shape ({k}, 3), got {A.shape}")
    f = as_float_array("focal_mm", focal_mm).reshape(-1)
    c = f.shape[0]
    if np.any(f <= 0):
        raise ShapeMismatch("focal_mm: must be > 0")
    pp = as_float_array("principal_point_mm", principal_point_mm).reshape(-1, 2)
    if pp.shape[0] == 1 and c > 1:
        pp = np.repeat(pp, c, axis=0)
    if pp.shape != (c, 2):
        raise ShapeMismatch(f"principal_point_mm: expected shape ({c}, 2), got {pp.shape}")
    cam = _ints("image_camera", image_camera, k, c)
    X = as_float_array("points", points).reshape(-1, 3)
    n = X.shape[0]
    role = _ints("point_role", point_role, n, 3)
    obs = as_float_array("obs_mm", obs_mm).reshape(-1, 2)
    m = obs.shape[0]
    oi = _ints("obs_image", obs_image, m, k)
    op = _ints("obs_point", obs_point, m, n)
    osig = _sigmas("obs_sigma_mm", obs_sigma_mm, m, 2, 1.0)
    if not np.all(np.isfinite(osig)):
        raise NonFiniteInput("obs_sigma_mm: must be finite")
    opx = _sigmas("obs_mm_per_px", obs_mm_per_px, m, 1, 1.0)[:, 0]
    if not np.all(np.isfinite(opx)):
        raise NonFiniteInput("obs_mm_per_px: must be finite")
    cxyz = _rows("control_xyz", control_xyz, n, 3, default=0.0)
    if not np.all(np.isfinite(cxyz)):
        raise NonFiniteInput("control_xyz: must be finite")
    csig = _sigmas("control_sigma_m", control_sigma_m, n, 3, np.inf)
    csig = np.where((role == PointRole.CONTROL)[:, None], csig, np.inf)
    gi = _ints("gnss_image", gnss_image, None, k)
    g = gi.shape[0]
    gxyz = as_float_array("gnss_xyz", np.zeros((0, 3)) if gnss_xyz is None else gnss_xyz)
    gxyz = gxyz.reshape(-1, 3)
    if gxyz.shape[0] != g:
        raise ShapeMismatch(f"gnss_xyz: expected {g} rows, got {gxyz.shape[0]}")
    gsig = _sigmas("gnss_sigma_m", gnss_sigma_m, g, 3, 1.0)
    ai = _ints("imu_image", imu_image, None, k)
    a = ai.shape[0]
    aang = as_float_array("imu_angles", np.zeros((0, 3)) if imu_angles is None else imu_angles)
    aang = aang.reshape(-1, 3)
    if aang.shape[0] != a:
        raise ShapeMismatch(f"imu_angles: expected {a} rows, got {aang.shape[0]}")
    asig = _sigmas("imu_sigma_rad", imu_sigma_rad, a, 3, 1.0)
    inames = tuple(image_names) if image_names is not None else tuple(f"#{i}" for i in range(k))
    pnames = tuple(point_names) if point_names is not None else tuple(f"#{j}" for j in range(n))
    if len(inames) != k or len(pnames) != n:
        raise ShapeMismatch("image_names/point_names: one name per image and per point")
    cnames = (
        tuple(str(x) for x in camera_names)
        if camera_names is not None
        else tuple(f"#{i}" for i in range(c))
    )
    if len(cnames) != c:
        raise ShapeMismatch(f"camera_names: expected {c} names, got {len(cnames)}")
    given = np.zeros((c, 8))
    given[:, 0] = f
    given[:, 1:3] = pp
    start = given
    if calibration_start is not None:
        start = _cal_rows("calibration_start", calibration_start, c)
        if not np.all(np.isfinite(start)) or np.any(start[:, 0] <= 0):
            raise NonFiniteInput("calibration_start: must be finite, with f > 0")
    qprior = (
        given if calibration_prior is None else _cal_rows("calibration_prior", calibration_prior, c)
    )
    if not np.all(np.isfinite(qprior)):
        bad = np.argwhere(~np.isfinite(qprior))[0]
        raise NonFiniteInput(
            f"calibration_prior: not finite at camera {cnames[bad[0]]!r}, {_CAL[bad[1]]}"
        )
    if np.any(qprior[:, 0] <= 0):
        raise ShapeMismatch("calibration_prior: f must be > 0")
    qsig = (
        np.full((c, 8), np.inf)
        if calibration_prior_sigma is None
        else _cal_rows("calibration_prior_sigma", calibration_prior_sigma, c)
    )
    if np.isnan(qsig).any() or np.any(qsig < 0):
        bad = np.argwhere(np.isnan(qsig) | (qsig < 0))[0]
        raise ShapeMismatch(
            f"calibration_prior_sigma: must be >= 0 (inf free, 0 held) at camera "
            f"{cnames[bad[0]]!r}, {_CAL[bad[1]]}"
        )
    return BundleProblem(
        image_camera=cam,
        position=readonly(C),
        angles=readonly(A),
        focal_mm=readonly(f),
        principal_point_mm=readonly(pp),
        points=readonly(X),
        point_role=role,
        obs_image=oi,
        obs_point=op,
        obs_mm=readonly(obs),
        obs_sigma_mm=readonly(osig),
        obs_mm_per_px=readonly(opx),
        control_xyz=readonly(cxyz),
        control_sigma_m=readonly(csig),
        gnss_image=gi,
        gnss_xyz=readonly(gxyz),
        gnss_sigma_m=readonly(gsig),
        imu_image=ai,
        imu_angles=readonly(aang),
        imu_sigma_rad=readonly(asig),
        image_names=inames,
        point_names=pnames,
        calibration_prior=readonly(qprior),
        calibration_prior_sigma=readonly(qsig),
        camera_names=cnames,
        calibration_start=readonly(start),
    )


#: Self-calibration parameters of a camera (columns of the prior arrays).
_CAL = ("f", "x0", "y0", "K1", "K2", "K3", "P1", "P2")


def _cal_rows(name: str, value: ArrayLike, c: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    try:
        out = np.array(np.broadcast_to(arr, (c, 8)))
    except ValueError:
        raise ShapeMismatch(f"{name}: expected shape ({c}, 8) or (8,), got {arr.shape}") from None
    return out
