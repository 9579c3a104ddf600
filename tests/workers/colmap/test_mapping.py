"""workers.colmap.mapping: the kept model against the truth, its arrays, the images left out
and why."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from service.photogrammetry.similarity3d import fit_similarity3d
from tests.workers.colmap.conftest import BASE, CAMERA, FAST, THREADS, F, H, Scene, W
from workers.colmap.extraction import extract_features
from workers.colmap.mapping import reconstruct
from workers.colmap.matching import match
from workers.colmap.types import ImageInput, MapperOptions, MatchOptions, NoModelError

pytestmark = pytest.mark.slow


def test_model_orients_the_strip(scene: Scene, model) -> None:
    rec = model
    assert rec.image_names == tuple(scene.strip)
    assert rec.other_models == (tuple(scene.group),)
    assert rec.deregistered == {}
    assert set(rec.unregistered) == {*scene.group, scene.stray}
    assert "overlaps nothing" in rec.unregistered[scene.stray]
    assert all("separate model" in rec.unregistered[n] for n in scene.group)
    # The separate model kept in its own frame (for a join through control, workers.stages).
    (part,) = rec.parts
    assert part.image_names == tuple(scene.group)
    assert part.parts == ()
    assert part.other_models == ()
    assert len(part.xyz) >= 30
    assert (part.model_dir / "images.bin").exists()
    est_p = np.array([part.images[n].centre for n in part.image_names])
    true_p = np.array([scene.truth[n][1] for n in part.image_names])
    # Its own frame and scale: the centres' distances in proportion to the true ones.
    d_est = np.linalg.norm(est_p[:, None] - est_p[None], axis=2)[np.triu_indices(3, 1)]
    d_true = np.linalg.norm(true_p[:, None] - true_p[None], axis=2)[np.triu_indices(3, 1)]
    np.testing.assert_allclose(d_est / d_est.sum(), d_true / d_true.sum(), atol=0.01)
    for name in rec.image_names:
        img = rec.images[name]
        assert img.camera == CAMERA  # fixed: unchanged by the mapping
        assert img.num_points3d >= 30
    assert rec.mean_reprojection_error < 0.5

    # Camera centres match the truth after a 7-parameter similarity.
    est = np.array([rec.images[n].centre for n in rec.image_names])
    true = np.array([scene.truth[n][1] for n in rec.image_names])
    fit = fit_similarity3d(source=est, target=true)
    err = np.linalg.norm(fit.residuals, axis=1)
    # metres at a 1 m ground pixel and 600 m flying height; measured 0.05-0.17 m
    assert err.max() < 0.4, err
    assert 0.9 < fit.scale * np.linalg.norm(est[-1] - est[0]) / (5 * BASE) < 1.1
    # Relative rotations R_i R_j^T do not depend on the model frame (the centres of a single
    # strip are nearly collinear and leave the similarity's roll weak); measured <= 0.034 deg.
    names = rec.image_names
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            est_ab = rec.images[a].R_cw @ rec.images[b].R_cw.T
            true_ab = scene.truth[a][0] @ scene.truth[b][0].T
            cos = (np.trace(est_ab @ true_ab.T) - 1) / 2
            angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            assert angle < 0.1, (a, b, angle)


def test_model_arrays_are_consistent(scene: Scene, model) -> None:
    """Tracks, keypoints and point ids agree; every observation reprojects within the
    mapper's 4 px filter."""
    rec = model
    m = rec.track_point.shape[0]
    assert rec.track_image.shape == rec.track_keypoint.shape == (m,)
    assert rec.xyz.shape == (rec.point_ids.shape[0], 3)
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    for k, name in enumerate(rec.image_names):
        img = rec.images[name]
        sel = rec.track_image == k
        kp_idx = rec.track_keypoint[sel]
        np.testing.assert_array_equal(img.point3d_ids[kp_idx], rec.point_ids[rec.track_point[sel]])
        assert np.count_nonzero(img.point3d_ids >= 0) == kp_idx.size
        x = (img.R_cw @ rec.xyz[rec.track_point[sel]].T).T + img.t
        uv = (K @ x.T).T
        uv = uv[:, :2] / uv[:, 2:]
        assert np.max(np.linalg.norm(uv - img.keypoints[kp_idx], axis=1)) < 4.0
    # repeated observations of one point in one image are flagged, and only those
    pairs = list(zip(rec.track_point.tolist(), rec.track_image.tolist(), strict=True))
    seen: set[tuple[int, int]] = set()
    flagged = np.zeros(rec.point_ids.shape[0], bool)
    for p in pairs:
        if p in seen:
            flagged[p[0]] = True
        seen.add(p)
    np.testing.assert_array_equal(flagged, rec.repeated_in_image)
    # every point has rays from two different images
    distinct = {(p, i) for p, i in pairs}
    per_point = np.bincount([p for p, _ in distinct], minlength=rec.point_ids.shape[0])
    assert per_point.min() >= 2
    # the saved model reads back
    saved = pycolmap.Reconstruction(rec.model_dir)
    assert saved.num_reg_images() == len(rec.image_names)
    assert saved.num_points3D() == rec.point_ids.shape[0]
    assert not rec.xyz.flags.writeable
    assert not rec.images[rec.image_names[0]].t.flags.writeable


def test_weak_images_are_deregistered_and_named(
    scene: Scene, model, matched: tuple[Path, object], tmp_path: Path
) -> None:
    counts = {n: model.images[n].num_points3d for n in model.image_names}
    # a threshold between the strip ends (fewest points) and the middle images
    ends = max(counts[scene.strip[0]], counts[scene.strip[-1]])
    middle = min(counts[n] for n in scene.strip[1:-1])
    assert ends < middle
    rec = reconstruct(
        database_path=matched[0],
        image_dir=scene.image_dir,
        output_dir=tmp_path,
        options=MapperOptions(num_threads=THREADS, min_points_per_image=ends + 1),
    )
    gone = set(rec.deregistered)
    assert {scene.strip[0], scene.strip[-1]} <= gone
    for n in gone:
        assert f"only {rec.deregistered[n]} 3D points" in rec.unregistered[n]
    assert set(rec.image_names) == set(scene.strip) - gone
    assert all(rec.images[n].num_points3d >= ends + 1 for n in rec.image_names)


def test_weak_and_isolated_images_are_named(scene: Scene, tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for n in (scene.strip[0], scene.stray):
        shutil.copy(scene.image_dir / n, images / n)
    cv2.imwrite(str(images / "blank.png"), np.full((H, W), 128, np.uint8))
    names = ["a0.png", "blank.png", "stray.png"]
    db = tmp_path / "iso.db"
    ext = extract_features(
        database_path=db,
        image_dir=images,
        images=[ImageInput(n, images / n, "cam") for n in names],
        cameras={"cam": CAMERA},
        options=FAST,
    )
    assert ext.keypoints["blank.png"] == 0
    assert ext.weak_images == ("blank.png",)
    assert ext.warnings == ("image blank.png: only 0 keypoints (< 100)",)
    rep = match(database_path=db, strategy="exhaustive", options=MatchOptions(num_threads=THREADS))
    assert rep.pairs_tried == 3
    assert rep.pairs_verified == 0
    assert rep.isolated_images == tuple(names)
    with pytest.raises(NoModelError, match=r"without any: a0\.png, blank\.png, stray\.png"):
        reconstruct(database_path=db, image_dir=images, output_dir=tmp_path)
