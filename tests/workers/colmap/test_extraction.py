"""workers.colmap.extraction: SIFT keypoints, masks, the database, keypoint transforms."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from tests.workers.colmap.conftest import (
    CAMERA,
    FAST,
    Extracted,
    F,
    H,
    Scene,
    W,
    copy_db,
    db_keypoints,
)
from workers.colmap.extraction import extract_features, transform_keypoints
from workers.colmap.types import (
    ColmapCamera,
    ColmapDatabaseError,
    ColmapInputError,
    FeatureExtractionError,
    FeatureOptions,
    ImageInput,
)

pytestmark = pytest.mark.slow


def test_keypoints_use_the_colmap_pixel_convention(tmp_path: Path) -> None:
    """Gaussian blobs at known sub-pixel centres (centre of the top-left pixel at (0.5, 0.5)):
    SIFT finds them there, not half a pixel off."""
    rng = np.random.default_rng(7)
    w, h = 480, 360
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    img = np.full((h, w), 40.0)
    centres = []
    for gy in range(40, h - 30, 50):
        for gx in range(40, w - 30, 50):
            c = (gx + rng.uniform(-5, 5), gy + rng.uniform(-5, 5))
            centres.append(c)
            img += 180 * np.exp(-((cols - c[0]) ** 2 + (rows - c[1]) ** 2) / (2 * 3.0**2))
    centres_a = np.array(centres)
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "blobs.png"), np.clip(img, 0, 255).astype(np.uint8))
    cam = ColmapCamera(model="SIMPLE_PINHOLE", width=w, height=h, params=(500.0, w / 2, h / 2))
    extract_features(
        database_path=tmp_path / "db.db",
        image_dir=tmp_path / "img",
        images=[ImageInput(name="blobs.png", path=tmp_path / "img" / "blobs.png", camera_key="k")],
        cameras={"k": cam},
        options=FeatureOptions(num_threads=1, min_keypoints=0),
    )
    kp = db_keypoints(tmp_path / "db.db")["blobs.png"]
    d = np.linalg.norm(kp[:, None, :] - centres_a[None], axis=2)
    near = d.min(axis=1) < 1.5
    assert near.sum() >= len(centres_a)  # every blob found (twice: two orientations)
    offset = kp[near] - centres_a[d.argmin(axis=1)[near]]
    # measured: mean offset ~0.001 px, spread ~0.01 px; OpenCV's convention would give -0.5
    assert np.all(np.abs(offset.mean(axis=0)) < 0.05), offset.mean(axis=0)
    assert np.all(offset.std(axis=0) < 0.05)


def test_extraction_report(scene: Scene, extracted: Extracted) -> None:
    rep = extracted.report
    assert set(rep.keypoints) == set(scene.names)
    assert min(rep.keypoints.values()) > 1000
    assert rep.weak_images == ()
    assert rep.max_image_size == W  # full resolution
    assert rep.camera_ids == {"cam": 1}
    db = pycolmap.Database.open(extracted.database)
    try:
        (cam,) = db.read_all_cameras()
        assert cam.has_prior_focal_length
        assert cam.model_name == "PINHOLE"
        assert (cam.width, cam.height) == (W, H)
        np.testing.assert_array_equal(cam.params, CAMERA.params)
        assert db.num_images() == len(scene.names) == db.num_frames()
    finally:
        db.close()


def test_full_resolution_unless_asked(scene: Scene, tmp_path: Path) -> None:
    """Features at full resolution by default: the same keypoints when max_image_size is above
    the image size, fewer (and different) below it."""
    one = scene.inputs(["a2.png"])

    def run(tag: str, size: int | None) -> tuple[int, np.ndarray, int]:
        db = tmp_path / f"{tag}.db"
        opts = FeatureOptions(first_octave=0, max_features=4000, num_threads=1, max_image_size=size)
        rep = extract_features(
            database_path=db,
            image_dir=scene.image_dir,
            images=one,
            cameras={"cam": CAMERA},
            options=opts,
        )
        return rep.keypoints["a2.png"], db_keypoints(db)["a2.png"], rep.max_image_size

    n_full, kp_full, size_full = run("full", None)
    n_big, kp_big, _ = run("big", 5000)
    n_small, _, size_small = run("small", 400)
    assert size_full == W
    assert size_small == 400
    assert n_big == n_full
    np.testing.assert_array_equal(kp_big, kp_full)
    assert n_small < 0.7 * n_full, (n_small, n_full)


def test_masks_suppress_features(scene: Scene, tmp_path: Path) -> None:
    mask = np.full((H, W), 255, np.uint8)
    mask[:, : W // 2] = 0  # left half
    mask[400:, :] = 0  # and the bottom third
    cv2.imwrite(str(tmp_path / "m.tif"), mask)  # any format pycolmap reads
    img = [
        ImageInput(
            name="a3.png",
            path=scene.image_dir / "a3.png",
            camera_key="cam",
            mask_path=tmp_path / "m.tif",
        ),
        ImageInput(name="a4.png", path=scene.image_dir / "a4.png", camera_key="cam"),
    ]
    rep = extract_features(
        database_path=tmp_path / "m.db",
        image_dir=scene.image_dir,
        images=img,
        cameras={"cam": CAMERA},
        options=FAST,
    )
    assert rep.masked_images == ("a3.png",)
    kp = db_keypoints(tmp_path / "m.db")
    masked = kp["a3.png"]
    assert masked.shape[0] > 300
    assert np.all(masked[:, 0] >= W // 2)
    assert np.all(masked[:, 1] < 400)
    # the unmasked image keeps features everywhere
    other = kp["a4.png"]
    assert np.mean(other[:, 0] < W // 2) > 0.3
    assert np.mean(other[:, 1] >= 400) > 0.2


def test_bad_extraction_inputs(scene: Scene, tmp_path: Path) -> None:
    one = scene.inputs(["a0.png"])
    with pytest.raises(ColmapInputError, match="unknown camera key"):
        extract_features(
            database_path=tmp_path / "x.db", image_dir=scene.image_dir, images=one, cameras={}
        )
    wrong = ColmapCamera(model="PINHOLE", width=1000, height=600, params=(F, F, 500.0, 300.0))
    with pytest.raises(FeatureExtractionError, match=r"a0\.png: the image is 800 x 600 px"):
        extract_features(
            database_path=tmp_path / "y.db",
            image_dir=scene.image_dir,
            images=one,
            cameras={"cam": wrong},
            options=FAST,
        )
    with pytest.raises(ColmapDatabaseError, match="exists already"):
        extract_features(
            database_path=tmp_path / "y.db",
            image_dir=scene.image_dir,
            images=one,
            cameras={"cam": CAMERA},
        )
    bad_mask = tmp_path / "small.png"
    cv2.imwrite(str(bad_mask), np.full((10, 10), 255, np.uint8))
    with pytest.raises(ColmapInputError, match=r"a0\.png: mask .* is 10 x 10 px"):
        extract_features(
            database_path=tmp_path / "z.db",
            image_dir=scene.image_dir,
            images=[ImageInput("a0.png", scene.image_dir / "a0.png", "cam", bad_mask)],
            cameras={"cam": CAMERA},
        )
    with pytest.raises(ColmapInputError, match="white space"):
        extract_features(
            database_path=tmp_path / "w.db",
            image_dir=scene.image_dir,
            images=[ImageInput("a 0.png", scene.image_dir / "a 0.png", "cam")],
            cameras={"cam": CAMERA},
        )
    with pytest.raises(ColmapInputError, match="not a COLMAP camera model"):
        ColmapCamera(model="PINHOLEX", width=W, height=H, params=(F, F, 1.0, 1.0))
    with pytest.raises(ColmapInputError, match="wrong number"):
        ColmapCamera(model="PINHOLE", width=W, height=H, params=(F, 1.0, 1.0))


def test_transform_keypoints(extracted: Extracted, tmp_path: Path) -> None:
    """Positions go through the map, the affine shapes through its Jacobian."""
    db = copy_db(extracted, tmp_path)
    a = np.radians(0.7)
    M = 1.002 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    shift = np.array([2.5, -1.25])

    def fn(px: np.ndarray) -> np.ndarray:
        return px @ M.T + shift

    before = pycolmap.Database.open(db)
    try:
        ids = {im.name: im.image_id for im in before.read_all_images()}
        old = before.read_keypoints(ids["a1.png"]).astype(np.float64)
    finally:
        before.close()
    done = transform_keypoints(database_path=db, transforms={"a1.png": fn})
    assert done == {"a1.png": old.shape[0]}
    after = pycolmap.Database.open(db)
    try:
        new = after.read_keypoints(ids["a1.png"]).astype(np.float64)
        untouched = after.read_keypoints(ids["a2.png"])
    finally:
        after.close()
    np.testing.assert_allclose(new[:, :2], fn(old[:, :2]), atol=2e-3)  # float32 storage
    np.testing.assert_allclose(
        new[:, 2:6].reshape(-1, 2, 2), M @ old[:, 2:6].reshape(-1, 2, 2), atol=1e-5
    )
    np.testing.assert_array_equal(untouched[:, :2], db_keypoints(extracted.database)["a2.png"])
    with pytest.raises(ColmapInputError, match=r"not in the database: x\.png"):
        transform_keypoints(database_path=db, transforms={"x.png": fn})
    with pytest.raises(ColmapInputError, match=r"a2\.png: the transform returned non-finite"):
        transform_keypoints(database_path=db, transforms={"a2.png": lambda p: p * np.nan})
