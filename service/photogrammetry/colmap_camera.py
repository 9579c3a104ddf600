"""COLMAP camera models <-> our interior orientation (digital cameras).

COLMAP (``src/colmap/sensor/models.h``) projects a camera-frame point (X, Y, Z), camera x
right, y down, z forward, through the normalised ideal coordinates ``u = X/Z, v = Y/Z``, a
distortion applied to them in the forward (distorting) sense and the focal lengths and
principal point in pixels (the centre of the top-left pixel at (0.5, 0.5))::

    SIMPLE_RADIAL (f, cx, cy, k):         d = k r^2
    RADIAL        (f, cx, cy, k1, k2):    d = k1 r^2 + k2 r^4
    OPENCV        (fx, fy, cx, cy, k1, k2, p1, p2):
        u_d = u (1 + d) + 2 p1 u v + p2 (r^2 + 2 u^2)
        v_d = v (1 + d) + p1 (r^2 + 2 v^2) + 2 p2 u v,    d = k1 r^2 + k2 r^4
    (SIMPLE_)PINHOLE: no distortion;      col = fx u_d + cx,  row = fy v_d + cy

with ``r^2 = u^2 + v^2`` of the IDEAL point, and ``u_d = u (1 + d)`` for the radial models.

Ours (CONVENTIONS.md, :class:`~.distortion.BrownDistortion`): image frame x' right, y' up from
the sensor centre, ``x' = (col - w/2) p``, ``y' = (h/2 - row) p`` (p the pixel size, mm); the
principal point (x0, y0) in that frame; Brown's polynomial also evaluated at the IDEAL radius
(mm, from the principal point) and added to give the measured point. The two therefore agree
exactly with

    f = fx p,  x0 = (cx - w/2) p,  y0 = (h/2 - cy) p,  x_ideal = f u,  y_ideal = -f v,
    K1 = k1 / f^2,  K2 = k2 / f^4,  P1 = p2 / f,  P2 = -p1 / f

(the y flip swaps the roles of the decentring terms: :meth:`BrownDistortion.from_opencv`). Our
model has one focal length (square pixels); OPENCV's fx and fy are refined separately, so its
conversion uses ``f = sqrt(fx fy)`` and reports the remaining affinity as the largest
disagreement over the frame (:attr:`ColmapConversion.max_error_px`, which is 0 up to rounding
for every other model). The focal length is determined in pixels only; the pixel size stays
the given (nominal) one and f in mm follows from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from ._validate import FloatArray, as_points, readonly
from .calibration import CameraCalibration, Decentring, RadialCoefficients
from .distortion import BrownDistortion, ColmapModel, format_grid
from .errors import ShapeMismatch

__all__ = [
    "COLMAP_REFINABLE_MODELS",
    "ColmapConversion",
    "calibration_from_colmap",
    "colmap_cam_from_img",
    "colmap_img_from_cam",
    "colmap_params_from_calibration",
]

#: COLMAP models that this module converts (all of them have our distortion as a subset).
COLMAP_REFINABLE_MODELS: tuple[ColmapModel, ...] = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
)
_N_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}


def _check(model: str, params: ArrayLike) -> FloatArray:
    if model not in _N_PARAMS:
        raise ShapeMismatch(f"model: must be one of {', '.join(_N_PARAMS)}, got {model!r}")
    p = np.asarray(params, dtype=np.float64).reshape(-1)
    if p.shape[0] != _N_PARAMS[model] or not np.all(np.isfinite(p)):
        raise ShapeMismatch(
            f"params: {model} needs {_N_PARAMS[model]} finite parameters, got {p.tolist()!r}"
        )
    return p


def _split(model: str, p: FloatArray) -> tuple[float, float, float, float, FloatArray]:
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        return float(p[0]), float(p[0]), float(p[1]), float(p[2]), p[3:]
    return float(p[0]), float(p[1]), float(p[2]), float(p[3]), p[4:]


def _distort(model: str, extra: FloatArray, u: FloatArray, v: FloatArray) -> FloatArray:
    r2 = u * u + v * v
    if model == "SIMPLE_RADIAL":
        d = extra[0] * r2
        return np.column_stack([u * (1 + d), v * (1 + d)])
    if model == "RADIAL":
        d = r2 * (extra[0] + extra[1] * r2)
        return np.column_stack([u * (1 + d), v * (1 + d)])
    if model == "OPENCV":
        k1, k2, p1, p2 = (float(x) for x in extra)
        d = r2 * (k1 + k2 * r2)
        uv = u * v
        return np.column_stack(
            [
                u * (1 + d) + 2 * p1 * uv + p2 * (r2 + 2 * u * u),
                v * (1 + d) + p1 * (r2 + 2 * v * v) + 2 * p2 * uv,
            ]
        )
    return np.column_stack([u, v])


def colmap_img_from_cam(*, model: str, params: ArrayLike, uv: ArrayLike) -> FloatArray:
    """COLMAP's ``img_from_cam`` for normalised ideal coordinates ``uv = (X/Z, Y/Z)``, (n, 2)
    -> pixels (n, 2) (the module text's formulas; tested against pycolmap)."""
    p = _check(model, params)
    q = as_points("uv", uv, 2)
    fx, fy, cx, cy, extra = _split(model, p)
    d = _distort(model, extra, q[:, 0], q[:, 1])
    return readonly(np.column_stack([fx * d[:, 0] + cx, fy * d[:, 1] + cy]))


def colmap_cam_from_img(*, model: str, params: ArrayLike, pixels: ArrayLike) -> FloatArray:
    """The inverse of :func:`colmap_img_from_cam`: pixels (n, 2) -> normalised ideal (n, 2),
    through our Brown model's Newton inverse (:meth:`BrownDistortion.to_ideal`, 1e-12 in
    normalised units) of the equivalent distortion at f = 1."""
    p = _check(model, params)
    px = as_points("pixels", pixels, 2)
    fx, fy, cx, cy, extra = _split(model, p)
    ud = np.column_stack([(px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy])
    brown = _brown_normalised(model, extra)
    if brown is None:
        return readonly(ud)
    # Brown works y up: flip v, undistort, flip back.
    ideal = brown.to_ideal(ud * np.array([1.0, -1.0]))
    return readonly(np.asarray(ideal, dtype=np.float64) * np.array([1.0, -1.0]))


def _brown_normalised(model: str, extra: FloatArray) -> BrownDistortion | None:
    """The distortion in OUR convention (y up) at f = 1 (normalised units)."""
    if model == "SIMPLE_RADIAL":
        return BrownDistortion(k1=float(extra[0]), tol_mm=1e-12)
    if model == "RADIAL":
        return BrownDistortion(k1=float(extra[0]), k2=float(extra[1]), tol_mm=1e-12)
    if model == "OPENCV":
        k1, k2, p1, p2 = (float(x) for x in extra)
        return BrownDistortion.from_opencv(focal_mm=1.0, k1=k1, k2=k2, p1=p1, p2=p2)
    return None


def colmap_params_from_calibration(
    *, calibration: CameraCalibration, model: ColmapModel
) -> tuple[float, ...]:
    """COLMAP parameters of a digital camera (the start of COLMAP's refinement): ``f/p`` and
    the principal point's pixel (module text), and its Brown coefficients converted when it
    has them (k3 and a decentring that the model cannot hold raise :class:`ShapeMismatch`; so
    does a distortion table, which no COLMAP model holds)."""
    if calibration.kind != "digital" or calibration.pixel_size_um is None:
        raise ShapeMismatch(f"calibration {calibration.name!r}: a digital camera is needed")
    if calibration.sensor_px is None:
        raise ShapeMismatch(f"calibration {calibration.name!r}: sensor_px is needed")
    if model not in _N_PARAMS:
        raise ShapeMismatch(f"model: must be one of {', '.join(_N_PARAMS)}, got {model!r}")
    s = calibration.pixel_size_um / 1000.0
    w, h = calibration.sensor_px
    f = calibration.focal_mm
    x0, y0 = calibration.principal_point_mm
    fp, cx, cy = f / s, w / 2 + x0 / s, h / 2 - y0 / s
    rd = calibration.radial_distortion
    if rd is not None and not isinstance(rd, RadialCoefficients):
        raise ShapeMismatch(
            f"calibration {calibration.name!r}: a distortion table has no COLMAP equivalent"
        )
    k1 = rd.k1 * f**2 if rd is not None else 0.0
    k2 = rd.k2 * f**4 if rd is not None else 0.0
    k3 = rd.k3 if rd is not None else 0.0
    dec = calibration.decentring
    P1, P2 = (dec.p1, dec.p2) if dec is not None else (0.0, 0.0)
    lost = {
        "k3": k3 != 0.0,
        "k2": k2 != 0.0 and model == "SIMPLE_RADIAL",
        "decentring": (P1 != 0.0 or P2 != 0.0) and model != "OPENCV",
        "distortion": (k1 != 0.0) and model in ("SIMPLE_PINHOLE", "PINHOLE"),
    }
    bad = [k for k, v in lost.items() if v]
    if bad:
        raise ShapeMismatch(
            f"calibration {calibration.name!r}: COLMAP model {model} cannot hold its "
            f"{', '.join(bad)}"
        )
    if model == "SIMPLE_PINHOLE":
        return (fp, cx, cy)
    if model == "PINHOLE":
        return (fp, fp, cx, cy)
    if model == "SIMPLE_RADIAL":
        return (fp, cx, cy, k1)
    if model == "RADIAL":
        return (fp, cx, cy, k1, k2)
    return (fp, fp, cx, cy, k1, k2, -P2 * f, P1 * f)


@dataclass(frozen=True, eq=False)
class ColmapConversion:
    """A COLMAP camera converted into our convention (:func:`calibration_from_colmap`).

    Attributes
    ----------
    calibration : CameraCalibration
        f (mm), principal point (mm, image frame), RadialCoefficients k1, k2 (k3 = 0) and
        Decentring p1, p2 (OPENCV only), the pixel size and everything else from ``base``.
    max_error_px : float
        Largest distance between COLMAP's projection and ours over a grid over the frame
        (OPENCV with fx != fy: the affinity our model lacks; otherwise rounding).
    aspect : float
        ``fy / fx`` (1 for the single-focal models).
    """

    calibration: CameraCalibration
    max_error_px: float
    aspect: float


def calibration_from_colmap(
    *,
    model: str,
    params: Sequence[float],
    width: int,
    height: int,
    base: CameraCalibration,
    samples: int = 21,
) -> ColmapConversion:
    """Our calibration of a COLMAP camera (module text), keeping ``base``'s pixel size, name,
    sensor and ``approximate`` fields.

    Parameters
    ----------
    model, params
        COLMAP's model name and parameters (pixels).
    width, height
        Image size (px); must equal ``base.sensor_px``.
    base : CameraCalibration
        The digital camera the COLMAP camera was started from.
    samples : int
        Check grid size per axis for :attr:`ColmapConversion.max_error_px`.
    """
    p = _check(model, params)
    if base.kind != "digital" or base.pixel_size_um is None:
        raise ShapeMismatch(f"base {base.name!r}: a digital camera is needed")
    if base.sensor_px is not None and tuple(base.sensor_px) != (int(width), int(height)):
        raise ShapeMismatch(
            f"width, height: {width} x {height} px, the camera {base.name!r} has "
            f"{base.sensor_px[0]} x {base.sensor_px[1]}"
        )
    s = base.pixel_size_um / 1000.0
    fx, fy, cx, cy, extra = _split(model, p)
    if not (fx > 0 and fy > 0):
        raise ShapeMismatch(f"params: focal lengths must be > 0, got {fx}, {fy}")
    fpx = math.sqrt(fx * fy)
    f = fpx * s
    x0, y0 = (cx - width / 2) * s, (height / 2 - cy) * s
    brown = _brown_normalised(model, extra)
    radial: RadialCoefficients | None = None
    dec: Decentring | None = None
    if brown is not None:
        radial = RadialCoefficients(k1=brown.k1 / f**2, k2=brown.k2 / f**4)
        if model == "OPENCV":
            dec = Decentring(p1=brown.p1 / f, p2=brown.p2 / f)
    cal = replace(
        base,
        focal_mm=float(f),
        principal_point_mm=(float(x0), float(y0)),
        radial_distortion=radial,
        decentring=dec,
    )
    # Check: COLMAP's projection of a grid of normalised rays against ours.
    grid = format_grid(bounds_mm=(0.0, 0.0, float(width), float(height)), samples=samples)
    uv = colmap_cam_from_img(model=model, params=p, pixels=grid)
    ours = BrownDistortion(
        k1=radial.k1 if radial else 0.0,
        k2=radial.k2 if radial else 0.0,
        p1=dec.p1 if dec else 0.0,
        p2=dec.p2 if dec else 0.0,
    )
    ideal = np.column_stack([uv[:, 0] * f, -uv[:, 1] * f])
    meas = np.asarray(ours.to_measured(ideal)) + np.array([x0, y0])
    px = np.column_stack([width / 2 + meas[:, 0] / s, height / 2 - meas[:, 1] / s])
    ref = colmap_img_from_cam(model=model, params=p, uv=uv)
    err = np.hypot(*(px - ref).T)
    return ColmapConversion(calibration=cal, max_error_px=float(err.max()), aspect=fy / fx)
