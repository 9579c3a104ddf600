"""An oriented SfM model as arrays: its ground sample distance, a similarity applied to it,
several models merged into one, and measurements of different points at one spot.

A model (:class:`OrientedModel`) is the images' projection centres ``C`` and image-to-object
rotations ``R`` (CONVENTIONS.md, "Rotation"), its tie points and their image observations
(the image and point of each, and its image coordinates). These are plain arrays: the names
of the images and points, and what to say about them, are the caller's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import FloatArray, as_float_array, as_points
from .errors import ShapeMismatch

__all__ = [
    "OrientedModel",
    "merge_models",
    "model_gsd",
    "same_spot_pairs",
    "similar_model",
]

IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class OrientedModel:
    """One oriented model of ``n`` images and ``m`` tie points, ``k`` tie observations.

    Attributes
    ----------
    C : (n, 3)
        Projection centres.
    R : (n, 3, 3)
        Image-to-object rotations.
    points : (m, 3)
        Tie points.
    obs_image, obs_point : (k,) int64
        The image and the tie point of each observation (indices into ``C`` and ``points``).
    obs_mm : (k, 2)
        The observations' image coordinates.
    """

    C: FloatArray
    R: FloatArray
    points: FloatArray
    obs_image: IntArray
    obs_point: IntArray
    obs_mm: FloatArray


def model_gsd(
    *,
    position: ArrayLike,
    rotation: ArrayLike,
    points: ArrayLike,
    obs_image: ArrayLike,
    obs_point: ArrayLike,
    pixel_over_focal: ArrayLike,
) -> float:
    """The ground sample distance of a model in its own units: the median over the tie
    observations of the point's depth in its image times that image's pixel over focal
    length (the footprint of one pixel at the point's distance, the pinhole model: Kraus,
    "Photogrammetry", vol. 1, sec. 4.1, image scale ``1 : h / c``).

    Parameters
    ----------
    position : (n, 3)
        Projection centres.
    rotation : (n, 3, 3)
        Image-to-object rotations (the depth is along image ``-z'``; its size is taken).
    points : (m, 3)
    obs_image, obs_point : (k,) int, k >= 1
    pixel_over_focal : (n,)
        Each image's pixel size divided by its focal length (the same length unit).

    Raises
    ------
    ShapeMismatch
        No observations, or inconsistent shapes.
    """
    C = as_points("position", position, 3)
    R = as_float_array("rotation", rotation)
    X = as_points("points", points, 3)
    oi = np.asarray(obs_image, dtype=np.int64)
    op = np.asarray(obs_point, dtype=np.int64)
    px_f = as_float_array("pixel_over_focal", pixel_over_focal)
    if R.shape != (len(C), 3, 3) or px_f.shape != (len(C),):
        raise ShapeMismatch(
            f"rotation, pixel_over_focal: expected shapes ({len(C)}, 3, 3) and ({len(C)},), "
            f"got {R.shape} and {px_f.shape}"
        )
    if oi.ndim != 1 or oi.shape != op.shape or not len(oi):
        raise ShapeMismatch(
            f"obs_image, obs_point: expected two equal shapes (k,), k >= 1, got {oi.shape} "
            f"and {op.shape}"
        )
    depth = np.einsum("kji,kj->ki", R[oi], X[op] - C[oi])[:, 2]
    return float(np.median(np.abs(depth) * px_f[oi]))


def similar_model(
    model: OrientedModel, *, scale: float, rotation: ArrayLike, translation: ArrayLike
) -> OrientedModel:
    """The model through the similarity ``X = translation + scale * rotation @ x``: its
    projection centres and tie points mapped, its rotations turned (``rotation @ R``), its
    observations unchanged."""
    Rs = as_float_array("rotation", rotation)
    T = as_float_array("translation", translation)
    s = float(scale)
    return OrientedModel(
        C=T + s * model.C @ Rs.T,
        R=np.einsum("ij,kjl->kil", Rs, model.R),
        points=T + s * model.points @ Rs.T,
        obs_image=model.obs_image,
        obs_point=model.obs_point,
        obs_mm=model.obs_mm,
    )


def merge_models(models: Sequence[OrientedModel]) -> OrientedModel:
    """Several models (in one frame) as one: their images, tie points and observations in
    order, each model's image and point indices shifted by the images and points of the
    models before it (the tie points stay separate points)."""
    if not models:
        raise ShapeMismatch("models: at least one model needed")
    image_at = np.cumsum([0] + [len(m.C) for m in models])
    point_at = np.cumsum([0] + [len(m.points) for m in models])
    return OrientedModel(
        C=np.vstack([m.C for m in models]),
        R=np.concatenate([m.R for m in models]),
        points=np.vstack([m.points for m in models]),
        obs_image=np.concatenate(
            [m.obs_image + i for m, i in zip(models, image_at, strict=False)]
        ).astype(np.int64),
        obs_point=np.concatenate(
            [m.obs_point + i for m, i in zip(models, point_at, strict=False)]
        ).astype(np.int64),
        obs_mm=np.vstack([m.obs_mm for m in models]),
    )


def same_spot_pairs(
    image: Sequence[str], col_row: ArrayLike, tolerance_px: float
) -> list[tuple[int, int, float]]:
    """The pairs of measurements of one image at most ``tolerance_px`` apart.

    Parameters
    ----------
    image : (k,)
        The image of each measurement.
    col_row : (k, 2)
        The measurements (pixels).
    tolerance_px : float

    Returns
    -------
    list of (a, b, distance)
        Indices ``a < b`` into the measurements, grouped by image in the order of each
        image's first measurement, then by ``a``, then by ``b``.
    """
    if not len(image):
        return []
    xy = as_points("col_row", col_row, 2)
    if len(image) != len(xy):
        raise ShapeMismatch(f"image: {len(image)} names for {len(xy)} measurements")
    per_image: dict[str, list[int]] = {}
    for k, name in enumerate(image):
        per_image.setdefault(name, []).append(k)
    out = []
    for ks in per_image.values():
        for i, a in enumerate(ks):
            for b in ks[i + 1 :]:
                d = float(np.hypot(xy[a, 0] - xy[b, 0], xy[a, 1] - xy[b, 1]))
                if d <= tolerance_px:
                    out.append((a, b, d))
    return out
