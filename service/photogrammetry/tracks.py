"""Tie point tracks: the one rule of which observations and points a block keeps.

A tie point is usable when it is seen in at least :data:`MIN_IMAGES` different images (one
ray fixes no point; two intersect it), and it contributes one observation per image: a COLMAP
track can hold two keypoints of one image (PITFALLS.md), of which the first is kept. The SfM
stage applies the rule to the model's tracks, the adjustment counts its tie points by it, and
the results keep only the tie points that still meet it after the adjustment's rejections
(:func:`multiplicity`: how many images see them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: A tie point needs rays from this many different images.
MIN_IMAGES = 2


def images_per_point(
    obs_point: ArrayLike, obs_image: ArrayLike, n_points: int
) -> NDArray[np.int64]:
    """The number of different images that see each of ``n_points`` points."""
    return seen_in_two_images(obs_point, obs_image, n_points)[1]


def _first_per_image(p: NDArray[np.int64], i: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Mask of the first observation of each (point, image) pair."""
    key = p * (int(i.max()) + 1) + i
    _, first = np.unique(key, return_index=True)
    keep = np.zeros(len(p), dtype=bool)
    keep[first] = True
    return keep


def seen_in_two_images(
    obs_point: ArrayLike, obs_image: ArrayLike, n_points: int
) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """The observations a block keeps (the first per point and image, of points seen in at
    least :data:`MIN_IMAGES` images) and the number of different images of each point."""
    p = np.asarray(obs_point, dtype=np.int64)
    i = np.asarray(obs_image, dtype=np.int64)
    if p.shape != i.shape or p.ndim != 1:
        raise ValueError(f"obs_point and obs_image: 1-D of one length, got {p.shape}, {i.shape}")
    if len(p) == 0:
        return np.zeros(0, dtype=bool), np.zeros(n_points, dtype=np.int64)
    keep = _first_per_image(p, i)
    n_img = np.bincount(p[keep], minlength=n_points).astype(np.int64)
    keep &= n_img[p] >= MIN_IMAGES
    return keep, n_img


@dataclass(frozen=True)
class Multiplicity:
    """How many different images see the points of a block.

    Attributes
    ----------
    points : int
        The points seen in at least :data:`MIN_IMAGES` images (the usable ones).
    histogram : dict of int to int
        Number of images -> number of points seen in that many, for every count from
        :data:`MIN_IMAGES` up that some point has.
    """

    points: int
    histogram: dict[int, int]


def multiplicity(obs_point: ArrayLike, obs_image: ArrayLike, n_points: int) -> Multiplicity:
    """The multiplicity of ``n_points`` points from their observations (:func:`images_per_point`:
    an image counts once per point)."""
    n_img = images_per_point(obs_point, obs_image, n_points)
    counts = np.bincount(n_img)
    return Multiplicity(
        points=int(np.sum(n_img >= MIN_IMAGES)),
        histogram={k: int(v) for k, v in enumerate(counts) if k >= MIN_IMAGES and v},
    )
