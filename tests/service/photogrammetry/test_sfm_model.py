"""An oriented model as arrays (service.photogrammetry.sfm_model): its GSD, a similarity
applied, models merged, measurements at one spot; on plain arrays."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from service.photogrammetry.errors import ShapeMismatch
from service.photogrammetry.rotation import rotation_matrix
from service.photogrammetry.sfm_model import (
    OrientedModel,
    merge_models,
    model_gsd,
    same_spot_pairs,
    similar_model,
)


def _model(n_images: int, n_points: int, seed: int) -> OrientedModel:
    rng = np.random.default_rng(seed)
    return OrientedModel(
        C=rng.normal(0, 10, (n_images, 3)),
        R=np.stack([rotation_matrix(*rng.normal(0, 0.1, 3)) for _ in range(n_images)]),
        points=rng.normal(0, 10, (n_points, 3)),
        obs_image=np.arange(2 * n_points, dtype=np.int64) % n_images,
        obs_point=np.arange(2 * n_points, dtype=np.int64) // 2,
        obs_mm=rng.normal(0, 50, (2 * n_points, 2)),
    )


def test_gsd_is_the_median_depth_times_pixel_over_focal() -> None:
    """Nadir images 1000 m above points at heights 0 and 100 m: depths 1000, 900 m; a
    12 um pixel of a 150 mm lens: 8e-5 of the depth, so 0.08 and 0.072 m."""
    C = np.array([[0.0, 0.0, 1000.0], [500.0, 0.0, 1000.0]])
    R = np.stack([np.eye(3), np.eye(3)])
    X = np.array([[100.0, 0.0, 0.0], [400.0, 0.0, 100.0]])
    kw = dict(position=C, rotation=R, points=X, pixel_over_focal=[0.012 / 150.0] * 2)
    one = model_gsd(obs_image=[0, 1, 1], obs_point=[0, 0, 0], **kw)  # type: ignore[arg-type]
    assert one == pytest.approx(0.08)
    med = model_gsd(obs_image=[0, 1, 0], obs_point=[1, 1, 0], **kw)  # type: ignore[arg-type]
    assert med == pytest.approx(0.072)  # 0.072, 0.072, 0.08
    with pytest.raises(ShapeMismatch):
        model_gsd(obs_image=[], obs_point=[], **kw)  # type: ignore[arg-type]
    with pytest.raises(ShapeMismatch):
        model_gsd(obs_image=[0], obs_point=[0, 1], **kw)  # type: ignore[arg-type]


def test_gsd_does_not_change_with_a_similarity_of_the_model_beyond_its_scale() -> None:
    m = _model(4, 30, 1)
    m = OrientedModel(m.C + [0, 0, 100.0], m.R, m.points, m.obs_image, m.obs_point, m.obs_mm)
    Rs = rotation_matrix(0.4, -0.3, 1.2)
    moved = similar_model(m, scale=2.5, rotation=Rs, translation=[7.0, -3.0, 40.0])

    def gsd(x: OrientedModel) -> float:
        return model_gsd(
            position=x.C,
            rotation=x.R,
            points=x.points,
            obs_image=x.obs_image,
            obs_point=x.obs_point,
            pixel_over_focal=np.full(4, 1e-4),
        )

    assert gsd(moved) == pytest.approx(2.5 * gsd(m), rel=1e-12)


def test_similar_model_maps_centres_points_and_rotations() -> None:
    m = _model(3, 5, 2)
    Rs = rotation_matrix(0.1, 0.2, -0.7)
    T = np.array([100.0, 200.0, 300.0])
    out = similar_model(m, scale=0.5, rotation=Rs, translation=T)
    assert_allclose(out.C, [T + 0.5 * Rs @ c for c in m.C], atol=1e-12)
    assert_allclose(out.points, [T + 0.5 * Rs @ x for x in m.points], atol=1e-12)
    assert_allclose(out.R, [Rs @ r for r in m.R], atol=1e-14)
    # a direction of an image ray turns with the model
    assert_allclose(out.R[1] @ [0, 0, -1.0], Rs @ (m.R[1] @ [0, 0, -1.0]), atol=1e-14)
    assert out.obs_mm is m.obs_mm
    assert out.obs_image is m.obs_image


def test_merged_models_keep_their_points_apart_with_shifted_indices() -> None:
    a, b, c = _model(3, 4, 3), _model(2, 5, 4), _model(1, 2, 5)
    m = merge_models([a, b, c])
    assert m.C.shape == (6, 3)
    assert m.R.shape == (6, 3, 3)
    assert m.points.shape == (11, 3)
    assert m.obs_image.dtype == np.int64
    assert m.obs_point.dtype == np.int64
    assert m.obs_image.tolist() == (
        a.obs_image.tolist() + (b.obs_image + 3).tolist() + (c.obs_image + 5).tolist()
    )
    assert m.obs_point.tolist() == (
        a.obs_point.tolist() + (b.obs_point + 4).tolist() + (c.obs_point + 9).tolist()
    )
    # every observation still names its own model's image and point
    for k, (i, p) in enumerate(zip(m.obs_image, m.obs_point, strict=True)):
        src, ki, kp, kk = (
            (a, 0, 0, k) if k < 8 else (b, 3, 4, k - 8) if k < 18 else (c, 5, 9, k - 18)
        )
        assert_allclose(m.C[i], src.C[i - ki])
        assert_allclose(m.points[p], src.points[p - kp])
        assert_allclose(m.obs_mm[k], src.obs_mm[kk])
    one = merge_models([a])
    assert np.array_equal(one.C, a.C)
    assert np.array_equal(one.obs_point, a.obs_point)
    with pytest.raises(ShapeMismatch):
        merge_models([])


def test_same_spot_pairs_are_close_measurements_of_one_image() -> None:
    image = ["i1", "i2", "i1", "i2", "i1"]
    col_row = [[100.0, 200.0], [5.0, 5.0], [101.0, 201.5], [90.0, 9.0], [103.0, 200.0]]
    pairs = same_spot_pairs(image, col_row, 3.0)
    assert [(a, b) for a, b, _ in pairs] == [(0, 2), (0, 4), (2, 4)]
    assert pairs[0][2] == pytest.approx(np.hypot(1.0, 1.5))
    assert pairs[1][2] == 3.0  # the tolerance itself is a spot
    assert same_spot_pairs(image, col_row, 0.5) == []
    assert same_spot_pairs([], np.zeros((0, 2)), 3.0) == []
    with pytest.raises(ShapeMismatch):
        same_spot_pairs(image[:2], col_row, 3.0)
