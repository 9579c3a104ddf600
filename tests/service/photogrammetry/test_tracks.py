"""service.photogrammetry.tracks: the one "seen in two images" rule and the multiplicity of a
block's points, against a brute-force count over (point, image) pairs on seeded random
tracks."""

from __future__ import annotations

import numpy as np
import pytest

from service.photogrammetry.tracks import (
    MIN_IMAGES,
    images_per_point,
    multiplicity,
    seen_in_two_images,
)


def _brute(p: np.ndarray, i: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    seen: set[tuple[int, int]] = set()
    first = np.zeros(len(p), bool)
    for k, key in enumerate(zip(p.tolist(), i.tolist(), strict=True)):
        if key not in seen:
            seen.add(key)
            first[k] = True
    n_img = np.array([len({b for a, b in seen if a == q}) for q in range(n)], dtype=np.int64)
    return first & (n_img[p] >= MIN_IMAGES), n_img


@pytest.mark.parametrize("seed", range(5))
def test_the_rule_matches_a_brute_force_count(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_points, n_images, n_obs = 40, 6, 150
    p = rng.integers(0, n_points, n_obs)
    i = rng.integers(0, n_images, n_obs)
    keep, n_img = seen_in_two_images(p, i, n_points)
    want_keep, want_n = _brute(p, i, n_points)
    assert np.array_equal(keep, want_keep)
    assert np.array_equal(n_img, want_n)
    assert np.array_equal(images_per_point(p, i, n_points), want_n)


def test_a_point_twice_in_one_image_is_one_ray() -> None:
    # Point 0: two keypoints in image 0 only (one ray); point 1: images 0 and 2;
    # point 2: never observed.
    p = np.array([0, 0, 1, 1, 1])
    i = np.array([0, 0, 0, 2, 2])
    keep, n_img = seen_in_two_images(p, i, 3)
    assert n_img.tolist() == [1, 2, 0]
    assert keep.tolist() == [False, False, True, True, False]  # the first of each pair


def test_empty_and_bad_shapes() -> None:
    keep, n_img = seen_in_two_images([], [], 4)
    assert keep.shape == (0,)
    assert n_img.tolist() == [0, 0, 0, 0]
    with pytest.raises(ValueError, match="obs_point and obs_image"):
        seen_in_two_images([0, 1], [0], 2)


@pytest.mark.parametrize("seed", range(3))
def test_the_multiplicity_matches_a_brute_force_count(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_points, n_images, n_obs = 60, 8, 300
    p = rng.integers(0, n_points, n_obs)
    i = rng.integers(0, n_images, n_obs)
    _, want_n = _brute(p, i, n_points)
    m = multiplicity(p, i, n_points)
    assert m.points == int(np.sum(want_n >= MIN_IMAGES))
    want = {k: int(np.sum(want_n == k)) for k in range(MIN_IMAGES, n_images + 1)}
    assert m.histogram == {k: v for k, v in want.items() if v}
    assert sum(m.histogram.values()) == m.points


def test_the_multiplicity_of_a_small_block() -> None:
    # Point 0: image 0 twice (one ray, not counted); 1: images 0, 1; 2: images 0, 1, 3;
    # 3: images 1, 2; 4: never observed.
    p = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3])
    i = np.array([0, 0, 0, 1, 0, 1, 3, 1, 2])
    m = multiplicity(p, i, 5)
    assert m.points == 3
    assert m.histogram == {2: 2, 3: 1}  # no entry for a count no point has
    empty = multiplicity([], [], 4)
    assert (empty.points, empty.histogram) == (0, {})
