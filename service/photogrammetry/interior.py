"""The per-image interior orientation (vnitřní orientace) of scanned film and digital cameras.

A film scan's pixel coordinates mean nothing until the fiducial marks (rámové značky) are found
and the 2D transform from the scan to the calibrated fiducial frame is fitted for that image
(CONVENTIONS.md, "Coordinate systems": pixel to image coordinates, film camera; the seed's
"Snímkové souřadnice"). :mod:`.fiducials` finds the marks (:func:`~.fiducials.detect_fiducials`,
to sub-pixel, reading only windows of the scan); this module does the rest, and the
digital-camera equivalent:

1. :func:`fit_interior` fits the transform pixel -> image mm (affine by default) with the
   residual of every mark and names the marks it rejects.
2. :class:`InteriorOrientation` maps pixels to ideal image coordinates (transform, then the
   distortion correction about the principal point PPA) and back, vectorised, for film and
   digital cameras; :func:`feature_mask` hides the marks and the film border from feature
   extraction.

Pixel convention (CONVENTIONS.md): ``(col, row)``, col right, row down, the centre of the
top-left pixel at ``(0.5, 0.5)`` as in COLMAP. Image frame: ``x'`` right, ``y'`` up, in mm, the
frame in which the calibration protocol gives the fiducial coordinates (its origin the fiducial
centre); the PPA ``(x0, y0)`` is given in that frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import FloatArray, as_float_array, as_points, positive_scalar, readonly
from .distortion import DistortionModel
from .errors import DegenerateConfiguration, ShapeMismatch, TooFewPoints
from .fiducials import FiducialDetection, fiducial_layout
from .transforms2d import MIN_POINTS, Transform2D, Transform2DFit, TransformKind, fit_transform2d

__all__ = [
    "InteriorFit",
    "InteriorOrientation",
    "feature_mask",
    "fit_interior",
]

#: ``(x, y)`` -> ``(x, -y)``: pixel (col, row) to a right-handed frame (col, -row), so that the
#: congruent and similarity kinds, which cannot reflect, map pixels to image mm (y up).
_FLIP = np.diag([1.0, -1.0, 1.0])


# ============================================================================ interior fit


@dataclass(frozen=True, kw_only=True, eq=False)
class InteriorFit:
    """The fitted pixel -> image mm transform of one scan, with every mark's residual.

    Attributes
    ----------
    kind : {'similarity', 'affine', 'projective', 'congruent'}
    names : tuple of str
        The measured marks, in layout order; the rows of the arrays below.
    used, rejected : tuple of str
        Marks in the final fit, and marks rejected (in the order they were rejected).
    missing : mapping str -> str
        Marks of the layout without a measurement (with the detector's reason, if known).
    marks_px : (n, 2)
        Measured (col, row).
    fiducials_mm : (n, 2)
        Calibrated (x', y').
    residuals_mm : (n, 2)
        ``fiducial - transform(mark)`` (mm) against the final fit, rejected marks included.
    residuals_px : (n, 2)
        ``mark - transform^-1(fiducial)`` (px), the same discrepancy in the scan.
    normalized : (n,)
        ``sqrt(v' Q_vv^-1 v) / sigma`` per mark (Baarda's data snooping, Mikhail et al.,
        "Introduction to Modern Photogrammetry", App. B; ``sigma`` the a-priori ``sigma_mm``
        or else sigma0); for rejected marks the prediction error over its standard deviation
        ``sigma^2 (I + J Q J')``. Zero where the fit has no redundancy.
    film_from_pixel : (3, 3)
        Homogeneous matrix (col, row, 1) -> (x', y', w) (mm).
    fit : Transform2DFit
        The final least-squares fit, from ``(col, -row)`` (pixels turned right-handed, so that
        the similarity and congruent kinds apply) to mm, with its covariance.
    sigma0_mm : float or None
        A-posteriori sigma0 of the final fit (mm), None without redundancy.
    dof : int
    rms_mm, rms_px : float
        RMS of the residual vectors of the used marks (mm, px).
    warnings : tuple of str
        E.g. marks beyond the threshold that the redundancy did not allow to reject.
    """

    kind: TransformKind
    names: tuple[str, ...]
    used: tuple[str, ...]
    rejected: tuple[str, ...]
    missing: Mapping[str, str]
    marks_px: FloatArray
    fiducials_mm: FloatArray
    residuals_mm: FloatArray
    residuals_px: FloatArray
    normalized: FloatArray
    film_from_pixel: FloatArray
    fit: Transform2DFit
    sigma0_mm: float | None
    dof: int
    rms_mm: float
    rms_px: float
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report: transform, parameters, and every mark's residual in mm and px."""
        marks = {}
        for i, name in enumerate(self.names):
            marks[name] = {
                "px": [float(v) for v in self.marks_px[i]],
                "mm": [float(v) for v in self.fiducials_mm[i]],
                "residual_mm": [float(v) for v in self.residuals_mm[i]],
                "residual_px": [float(v) for v in self.residuals_px[i]],
                "normalized": float(self.normalized[i]),
                "status": "rejected" if name in self.rejected else "used",
            }
        return {
            "kind": self.kind,
            "film_from_pixel": [[float(v) for v in row] for row in self.film_from_pixel],
            "params_source": "(col, -row)",
            "params": {
                n: float(v) for n, v in zip(self.fit.param_names, self.fit.params, strict=True)
            },
            "param_std": {
                n: float(v) for n, v in zip(self.fit.param_names, self.fit.param_std, strict=True)
            },
            "sigma0_mm": self.sigma0_mm,
            "dof": self.dof,
            "rms_mm": self.rms_mm,
            "rms_px": self.rms_px,
            "marks": marks,
            "rejected": list(self.rejected),
            "missing": dict(self.missing),
            "warnings": list(self.warnings),
        }


def _flip(px: FloatArray) -> FloatArray:
    out: FloatArray = px * np.array([1.0, -1.0])
    return out


def _param_jacobian(t: Transform2D, src: FloatArray, cofactor: FloatArray) -> FloatArray:
    """``d apply(src) / d params`` (n, 2, u) by central differences, steps 1e-4 of each
    parameter's cofactor standard deviation (exact for the linear kinds)."""
    u = t.params.size
    step = 1e-4 * np.sqrt(np.abs(np.diag(cofactor)))
    step = np.where(step > 0, step, 1e-9 * np.maximum(np.abs(t.params), 1.0))
    J = np.empty((src.shape[0], 2, u))
    for k in range(u):  # a loop over the (at most 8) parameters
        e = np.zeros(u)
        e[k] = step[k]
        hi = Transform2D(kind=t.kind, params=t.params + e).apply(src)
        lo = Transform2D(kind=t.kind, params=t.params - e).apply(src)
        J[:, :, k] = (hi - lo) / (2 * step[k])
    return J


def _quad(v: FloatArray, C: FloatArray) -> FloatArray:
    """``sqrt(v_i' C_i^+ v_i)`` for (n, 2) vectors and (n, 2, 2) matrices."""
    Ci = np.linalg.pinv(C, hermitian=True)
    q = np.einsum("ni,nij,nj->n", v, Ci, v)
    out: FloatArray = np.sqrt(np.maximum(q, 0.0))
    return out


def fit_interior(
    *,
    marks_px: Mapping[str, ArrayLike],
    fiducials_mm: Mapping[str, ArrayLike] | Mapping[int, ArrayLike],
    kind: TransformKind = "affine",
    threshold_mm: float | None = 0.010,
    k_sigma: float | None = None,
    sigma_mm: float | None = None,
) -> InteriorFit:
    """Fit the pixel -> image mm transform of one scan from its fiducial marks.

    Least squares (transforms2d, CONVENTIONS.md "Transforms": affine by default for scanned
    film) from the measured pixels to the calibrated fiducial coordinates, then iterative
    rejection (data snooping, Baarda 1968; Mikhail et al., "Introduction to Modern
    Photogrammetry", App. B): while a mark's residual exceeds ``threshold_mm`` (or its
    normalised residual exceeds ``k_sigma``), the mark with the largest normalised residual is
    rejected and the fit repeated, as long as the remaining marks are at least one more than
    the kind's minimum (otherwise the fit is kept and :attr:`InteriorFit.warnings` names the
    marks over the threshold).

    Parameters
    ----------
    marks_px : mapping id -> (col, row)
        Measured marks (COLMAP convention), e.g. a :class:`FiducialDetection` or the marks a
        user gave.
    fiducials_mm : mapping id -> (x, y)
        The calibrated layout (mm).
    kind : {'affine', 'similarity', 'projective', 'congruent'}
    threshold_mm : float or None
        Largest accepted residual (length of the residual vector, mm); None: no mm test.
    k_sigma : float or None
        Largest accepted normalised residual; None: no sigma test.
    sigma_mm : float, optional
        A-priori standard deviation of a fiducial coordinate for the sigma test (default: the
        fit's sigma0).

    Returns
    -------
    InteriorFit

    Raises
    ------
    TooFewPoints
        Fewer measured marks than the kind needs (3 affine, 2 similarity, 4 projective); the
        message lists the marks found and, from a detection, why the others are missing.
    ShapeMismatch
        A mark id that is not in the layout, a bad coordinate, an unknown kind.
    DegenerateConfiguration
        Marks on one line (affine, projective) or coincident, named.
    """
    names_all, layout = fiducial_layout(fiducials_mm)
    if kind not in MIN_POINTS:
        raise ShapeMismatch(
            f"kind: unknown transform kind {kind!r}; expected one of {tuple(MIN_POINTS)}"
        )
    if not isinstance(marks_px, Mapping):
        raise ShapeMismatch("marks_px: expected a mapping {mark id: (col, row)}")
    given = {str(k): v for k, v in marks_px.items()}
    unknown = [k for k in given if k not in names_all]
    if unknown:
        raise ShapeMismatch(
            f"marks_px: mark(s) {', '.join(unknown)} not in the fiducial layout "
            f"({', '.join(names_all)})"
        )
    for nm, val in (("threshold_mm", threshold_mm), ("k_sigma", k_sigma), ("sigma_mm", sigma_mm)):
        if val is not None:
            positive_scalar(nm, val)
    detected_missing = dict(marks_px.missing) if isinstance(marks_px, FiducialDetection) else {}
    names = tuple(n for n in names_all if n in given)
    missing = {n: detected_missing.get(n, "not measured") for n in names_all if n not in given}
    minimum = MIN_POINTS[kind]
    if len(names) < minimum:
        found = ", ".join(names) if names else "none"
        why = "; ".join(f"{k}: {v}" for k, v in missing.items())
        raise TooFewPoints(
            f"marks_px: {len(names)} of {len(names_all)} fiducial marks found ({found}); a {kind} "
            f"interior orientation needs at least {minimum}. Missing: {why}"
        )
    px = as_points("marks_px", cast(ArrayLike, [given[n] for n in names]), 2)
    mm = layout[[names_all.index(n) for n in names]]
    active = np.ones(len(names), dtype=bool)
    rejected: list[str] = []
    warnings: list[str] = []
    while True:
        idx = np.flatnonzero(active)
        try:
            fit = fit_transform2d(kind, source=_flip(px[idx]), target=mm[idx])
        except (DegenerateConfiguration, TooFewPoints) as exc:
            which = ", ".join(names[i] for i in idx)
            raise type(exc)(f"marks_px (marks {which}): {exc}") from exc
        J = _param_jacobian(fit.transform, _flip(px), fit.cofactor)
        JQJ = np.einsum("nik,kl,njl->nij", J, fit.cofactor, J)
        v_all = mm - fit.apply(_flip(px))
        sigma = sigma_mm if sigma_mm is not None else fit.sigma0
        norm = np.zeros(len(names))
        if sigma is not None and sigma > 0:
            eye = np.eye(2)[None]
            Qvv = eye - JQJ  # used marks: residual cofactor
            Qpred = eye + JQJ  # rejected marks: prediction-error cofactor
            norm = np.where(active, _quad(v_all, Qvv), _quad(v_all, Qpred)) / sigma
        length = np.hypot(v_all[:, 0], v_all[:, 1])
        exceed = np.zeros(len(names), dtype=bool)
        if threshold_mm is not None:
            exceed |= length > threshold_mm
        if k_sigma is not None and sigma is not None:
            exceed |= norm > k_sigma
        exceed &= active
        if not exceed.any() or fit.dof == 0:
            if fit.dof == 0:
                warnings.append(
                    f"no redundancy: {len(idx)} marks determine the {kind} transform exactly, "
                    "so no mark can be checked"
                )
            break
        if idx.size - 1 < minimum + 1:
            bad = ", ".join(names[i] for i in np.flatnonzero(exceed))
            warnings.append(
                f"mark(s) {bad} exceed the threshold, but with {idx.size} marks a {kind} fit "
                "cannot tell which is wrong; none rejected"
            )
            break
        # Largest normalised residual first (the plain length when there is no sigma).
        rank = np.where(exceed, norm if np.any(norm > 0) else length, -np.inf)
        worst = int(np.argmax(rank))
        active[worst] = False
        rejected.append(names[worst])
    used = tuple(names[i] for i in np.flatnonzero(active))
    M = fit.matrix @ _FLIP
    inv = fit.inverse().apply(mm)
    res_px = px - _flip(inv)
    a = active
    return InteriorFit(
        kind=kind,
        names=names,
        used=used,
        rejected=tuple(rejected),
        missing=missing,
        marks_px=readonly(px),
        fiducials_mm=readonly(mm),
        residuals_mm=readonly(v_all),
        residuals_px=readonly(res_px),
        normalized=readonly(norm),
        film_from_pixel=readonly(M),
        fit=fit,
        sigma0_mm=fit.sigma0,
        dof=fit.dof,
        rms_mm=float(np.sqrt(np.mean(np.sum(v_all[a] ** 2, axis=1)))),
        rms_px=float(np.sqrt(np.mean(np.sum(res_px[a] ** 2, axis=1)))),
        warnings=tuple(warnings),
    )


# ============================================================================ orientation


def _apply_h(M: FloatArray, xy: FloatArray) -> FloatArray:
    w = xy @ M[2, :2] + M[2, 2]
    out: FloatArray = (xy @ M[:2, :2].T + M[:2, 2]) / w[:, None]
    return out


@dataclass(frozen=True, kw_only=True, eq=False)
class InteriorOrientation:
    """Pixel <-> ideal image coordinates of one image (film scan or digital camera).

    ``pixel_to_ideal_mm``: pixel (col, row) -> image frame (x', y') by ``film_from_pixel``
    (the fiducial transform for film, CONVENTIONS.md "Coordinate systems"; for a digital camera
    ``x' = (col - w/2) p``, ``y' = (h/2 - row) p``), then the distortion correction about the
    PPA: ``ideal = PPA + to_ideal(x' - PPA)`` (CONVENTIONS.md "Interior orientation"). The result
    is in the image frame (origin the fiducial centre, or the sensor centre), the frame in which
    collinearity takes ``x0, y0`` (:mod:`.collinearity`). ``ideal_mm_to_pixel`` is the inverse.

    Attributes
    ----------
    camera_kind : {'film', 'digital'}
    transform_kind : str
        'affine', 'similarity', 'projective', 'congruent' (film) or 'digital'.
    film_from_pixel : (3, 3)
        Homogeneous (col, row, 1) -> image mm.
    principal_point_mm : (x0, y0)
    distortion : DistortionModel or None
        The camera's distortion (None: no correction).
    image_size : (width, height) or None
        Pixels, when known.
    """

    camera_kind: Literal["film", "digital"]
    transform_kind: str
    film_from_pixel: FloatArray
    principal_point_mm: tuple[float, float] = (0.0, 0.0)
    distortion: DistortionModel | None = None
    image_size: tuple[int, int] | None = None
    pixel_from_film: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.camera_kind not in ("film", "digital"):
            raise ShapeMismatch(f"camera_kind: expected film or digital, got {self.camera_kind!r}")
        M = as_float_array("film_from_pixel", self.film_from_pixel)
        if M.shape != (3, 3):
            raise ShapeMismatch(f"film_from_pixel: expected shape (3, 3), got {M.shape}")
        if abs(np.linalg.det(M)) <= 1e-14 * float(np.max(np.abs(M))) ** 3:
            raise DegenerateConfiguration("film_from_pixel: the transform is singular")
        pp = as_float_array("principal_point_mm", self.principal_point_mm)
        if pp.shape != (2,):
            raise ShapeMismatch(f"principal_point_mm: expected (x0, y0), got shape {pp.shape}")
        if self.distortion is not None and not (
            callable(getattr(self.distortion, "to_ideal", None))
            and callable(getattr(self.distortion, "to_measured", None))
        ):
            raise ShapeMismatch("distortion: expected an object with to_ideal and to_measured")
        if self.image_size is not None:
            w, h = (int(v) for v in self.image_size)
            if w < 1 or h < 1:
                raise ShapeMismatch(
                    f"image_size: expected positive (width, height), {self.image_size}"
                )
            object.__setattr__(self, "image_size", (w, h))
        object.__setattr__(self, "film_from_pixel", readonly(M))
        object.__setattr__(
            self, "pixel_from_film", readonly(np.asarray(np.linalg.inv(M), dtype=np.float64))
        )
        object.__setattr__(self, "principal_point_mm", (float(pp[0]), float(pp[1])))

    # -------------------------------------------------------------------- constructors

    @classmethod
    def from_fit(
        cls,
        fit: InteriorFit,
        *,
        principal_point_mm: ArrayLike = (0.0, 0.0),
        distortion: DistortionModel | None = None,
        image_size: tuple[int, int] | None = None,
    ) -> InteriorOrientation:
        """A film scan's interior orientation from its :func:`fit_interior` result."""
        pp = as_float_array("principal_point_mm", principal_point_mm)
        return cls(
            camera_kind="film",
            transform_kind=fit.kind,
            film_from_pixel=fit.film_from_pixel,
            principal_point_mm=(float(pp[0]), float(pp[1])),
            distortion=distortion,
            image_size=image_size,
        )

    @classmethod
    def digital(
        cls,
        *,
        width: int,
        height: int,
        pixel_size_mm: float,
        principal_point_mm: ArrayLike = (0.0, 0.0),
        distortion: DistortionModel | None = None,
    ) -> InteriorOrientation:
        """A digital camera: ``x' = (col - w/2) p``, ``y' = (h/2 - row) p`` (CONVENTIONS.md)."""
        p = positive_scalar("pixel_size_mm", pixel_size_mm)
        w = int(positive_scalar("width", width))
        h = int(positive_scalar("height", height))
        M = np.array([[p, 0.0, -w * p / 2], [0.0, -p, h * p / 2], [0.0, 0.0, 1.0]])
        pp = as_float_array("principal_point_mm", principal_point_mm)
        return cls(
            camera_kind="digital",
            transform_kind="digital",
            film_from_pixel=M,
            principal_point_mm=(float(pp[0]), float(pp[1])),
            distortion=distortion,
            image_size=(w, h),
        )

    # -------------------------------------------------------------------- maps

    @property
    def mm_per_pixel(self) -> float:
        """Mean scale ``sqrt(|det A|)`` of the transform (mm per px), at the image centre for a
        projective one."""
        M = self.film_from_pixel
        if self.image_size is not None:
            c = np.array([self.image_size[0] / 2, self.image_size[1] / 2, 1.0])
        else:
            c = np.array([0.0, 0.0, 1.0])
        w = float(M[2] @ c)
        f = (M[:2] @ c) / w
        A = (M[:2, :2] - np.outer(f, M[2, :2])) / w
        return float(np.sqrt(abs(np.linalg.det(A))))

    def pixel_to_film_mm(self, pixels: ArrayLike) -> FloatArray:
        """Pixels (n, 2) -> image frame mm (n, 2), without the distortion correction."""
        return _apply_h(self.film_from_pixel, as_points("pixels", pixels, 2))

    def film_mm_to_pixel(self, image_mm: ArrayLike) -> FloatArray:
        """Image frame mm (n, 2) -> pixels (n, 2), without distortion."""
        return _apply_h(self.pixel_from_film, as_points("image_mm", image_mm, 2))

    def pixel_to_ideal_mm(self, pixels: ArrayLike) -> FloatArray:
        """Pixels (n, 2) -> ideal (distortion-free) image coordinates (n, 2), mm."""
        film = self.pixel_to_film_mm(pixels)
        if self.distortion is None:
            return film
        pp = np.asarray(self.principal_point_mm)
        out: FloatArray = pp + np.asarray(self.distortion.to_ideal(film - pp), dtype=np.float64)
        return out

    def ideal_mm_to_pixel(self, image_mm: ArrayLike) -> FloatArray:
        """Ideal image coordinates (n, 2), mm -> pixels (n, 2)."""
        ideal = as_points("image_mm", image_mm, 2)
        if self.distortion is not None:
            pp = np.asarray(self.principal_point_mm)
            ideal = pp + np.asarray(self.distortion.to_measured(ideal - pp), dtype=np.float64)
        return _apply_h(self.pixel_from_film, ideal)

    # -------------------------------------------------------------------- storage

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the distortion is the camera's and is stored with the camera)."""
        return {
            "camera_kind": self.camera_kind,
            "transform_kind": self.transform_kind,
            "film_from_pixel": [[float(v) for v in row] for row in self.film_from_pixel],
            "principal_point_mm": list(self.principal_point_mm),
            "image_size": None if self.image_size is None else list(self.image_size),
        }

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], *, distortion: DistortionModel | None = None
    ) -> InteriorOrientation:
        """Inverse of :meth:`to_dict`; ``distortion`` re-attaches the camera's model."""
        if not isinstance(data, Mapping):
            raise ShapeMismatch("data: expected a mapping from InteriorOrientation.to_dict()")
        keys = {
            "camera_kind",
            "transform_kind",
            "film_from_pixel",
            "principal_point_mm",
            "image_size",
        }
        if set(data) != keys:
            raise ShapeMismatch(
                f"data: expected keys {sorted(keys)}, got {sorted(str(k) for k in data)}"
            )
        size = data["image_size"]
        return cls(
            camera_kind=data["camera_kind"],
            transform_kind=str(data["transform_kind"]),
            film_from_pixel=np.asarray(data["film_from_pixel"], dtype=np.float64),
            principal_point_mm=tuple(data["principal_point_mm"]),
            distortion=distortion,
            image_size=None if size is None else (int(size[0]), int(size[1])),
        )


# ============================================================================ mask


def _convex_hull(xy: FloatArray) -> FloatArray:
    """Counter-clockwise convex hull (Andrew's monotone chain, 1979)."""
    pts = sorted({(float(x), float(y)) for x, y in xy})
    if len(pts) < 3:
        return np.array(pts)

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2:
                (ax, ay), (bx, by) = out[-2], out[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > 0:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def feature_mask(
    *,
    interior: InteriorOrientation,
    fiducials_mm: Mapping[str, ArrayLike] | Mapping[int, ArrayLike] | None = None,
    image_shape: tuple[int, int] | None = None,
    downscale: int = 1,
    fiducial_radius_mm: float = 3.0,
    margin_mm: float = 2.0,
    area_mm: ArrayLike | None = None,
) -> NDArray[np.uint8]:
    """Mask for feature extraction: 255 where features may be taken, 0 where to ignore.

    Hidden: a disc of ``fiducial_radius_mm`` about every fiducial, and everything outside the
    usable area (the film border, the data strip): the convex polygon ``area_mm`` (image frame,
    mm), by default the convex hull of the fiducials, shrunk by ``margin_mm`` (negative values
    grow it). Each mask pixel is tested at its centre, mapped to the image frame by
    ``interior.pixel_to_film_mm`` (no distortion: the format is a film-frame shape).

    Parameters
    ----------
    interior : InteriorOrientation
    fiducials_mm : mapping id -> (x, y), optional
        The layout (None for a digital camera: no fiducial discs, and the area is ``area_mm``
        or the whole image).
    image_shape : (rows, cols), optional
        Full-resolution size; default ``interior.image_size`` (width, height) turned around.
    downscale : int
        The mask has ``ceil(rows / downscale) x ceil(cols / downscale)`` pixels, mask pixel
        ``(i, j)`` standing for full-resolution pixel centre ``((j + 0.5) d, (i + 0.5) d)``.

    Returns
    -------
    uint8 array

    Raises
    ------
    ShapeMismatch
        No image size, bad downscale, a polygon with fewer than 3 corners.
    DegenerateConfiguration
        The shrunk area is empty.
    """
    if image_shape is None:
        if interior.image_size is None:
            raise ShapeMismatch("image_shape: not given and interior.image_size is unknown")
        image_shape = (interior.image_size[1], interior.image_size[0])
    rows, cols = (int(v) for v in image_shape)
    if rows < 1 or cols < 1:
        raise ShapeMismatch(f"image_shape: expected positive (rows, cols), got {image_shape}")
    if int(downscale) != downscale or downscale < 1:
        raise ShapeMismatch(f"downscale: expected an integer >= 1, got {downscale}")
    d = int(downscale)
    radius = float(as_float_array("fiducial_radius_mm", fiducial_radius_mm))
    margin = float(as_float_array("margin_mm", margin_mm))
    fid = fiducial_layout(fiducials_mm)[1] if fiducials_mm is not None else np.zeros((0, 2))
    if area_mm is not None:
        poly = _convex_hull(as_points("area_mm", area_mm, 2, minimum=3))
    elif fid.shape[0] >= 3:
        poly = _convex_hull(fid)
    else:
        poly = np.zeros((0, 2))
    if poly.shape[0] and poly.shape[0] < 3:
        raise ShapeMismatch("area_mm: the polygon has fewer than 3 distinct corners")
    # Half-planes n . x <= c of the counter-clockwise polygon, shifted inwards by the margin.
    if poly.shape[0]:
        e = np.roll(poly, -1, axis=0) - poly
        n = np.column_stack([e[:, 1], -e[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        c = np.einsum("ij,ij->i", n, poly) - margin
        centre = poly.mean(axis=0)
        if np.any(n @ centre > c) and not _any_inside(n, c, poly):
            raise DegenerateConfiguration(
                f"margin_mm: the usable area is empty after shrinking by {margin} mm"
            )
    mr, mc = -(-rows // d), -(-cols // d)
    out = np.empty((mr, mc), dtype=np.uint8)
    xs = (np.arange(mc) + 0.5) * d
    chunk = max(1, (1 << 20) // mc)
    for i0 in range(0, mr, chunk):  # bounded memory: a band of mask rows at a time
        i1 = min(mr, i0 + chunk)
        ys = (np.arange(i0, i1) + 0.5) * d
        P = np.column_stack([np.tile(xs, i1 - i0), np.repeat(ys, mc)])
        xy = interior.pixel_to_film_mm(P)
        ok = np.ones(P.shape[0], dtype=bool)
        if poly.shape[0]:
            ok &= np.all(xy @ n.T <= c, axis=1)
        if fid.shape[0] and radius > 0:
            d2 = np.min(
                (xy[:, None, 0] - fid[None, :, 0]) ** 2 + (xy[:, None, 1] - fid[None, :, 1]) ** 2,
                axis=1,
            )
            ok &= d2 > radius * radius
        out[i0:i1] = np.where(ok, 255, 0).reshape(i1 - i0, mc)
    return out


def _any_inside(n: FloatArray, c: FloatArray, poly: FloatArray) -> bool:
    """Whether the half-planes ``n x <= c`` have a common point (checked on a grid)."""
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 101), np.linspace(lo[1], hi[1], 101)), -1)
    return bool(np.any(np.all(g.reshape(-1, 2) @ n.T <= c, axis=1)))
