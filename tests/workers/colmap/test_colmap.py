"""workers.colmap against seeded synthetic images with known geometry (pycolmap 4.2.1).

The scene: three independent, strongly textured, gently undulating grounds (random noise at
three scales plus Gaussian blobs, seeded), seen by nadir pinhole cameras (800 x 600 px,
f = 600 px, 600 m above ground, ~1 m ground pixel, tilts of ~1.5 deg):

- strip A, six images along x with 60 % forward overlap (baseline 320 m);
- group B, three images with 60 % overlap over a second ground (a separate model);
- one stray image over a third ground (overlaps nothing).

Images are rendered by casting each pixel's ray (COLMAP pixel convention, the centre of the
top-left pixel at (0.5, 0.5)) onto the surface and sampling the ground texture with
``cv2.remap``, so the true poses are exact in COLMAP's convention.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from service.photogrammetry.similarity3d import fit_similarity3d
from workers.colmap import (
    Cancelled,
    ColmapCamera,
    ColmapDatabaseError,
    ColmapInputError,
    FeatureExtractionError,
    FeatureOptions,
    ImageInput,
    MapperOptions,
    MatchOptions,
    NoModelError,
    colmap_versions,
    extract_features,
    match,
    reconstruct,
    transform_keypoints,
    write_mask,
)

pytestmark = pytest.mark.slow

W, H, F = 800, 600, 600.0
FLY = 600.0
BASE = 320.0  # 60 % overlap along x (footprint 800 m)
TEX_GSD = 0.5
CAMERA = ColmapCamera(model="PINHOLE", width=W, height=H, params=(F, F, W / 2, H / 2))
# The model is built from ~7300 keypoints per image (COLMAP's SIFT with max_features=4000);
# with all 13400 of the defaults the matching takes three times as long and the camera centres
# are 0.13 m instead of 0.17 m off. Tests that need features but no geometry use coarser ones
# (no upsampled first octave: ~2600 per image, four times faster).
MAIN = FeatureOptions(max_features=4000, num_threads=2)
FAST = FeatureOptions(first_octave=0, max_features=4000, num_threads=2)
THREADS = 2


# ----------------------------------------------------------------------------- rendering


def _texture(rng: np.random.Generator, nx: int, ny: int) -> np.ndarray:
    t = np.zeros((ny, nx), np.float32)
    for cell, amp in ((96, 0.6), (24, 0.5), (6, 0.35)):
        small = rng.random((ny // cell + 2, nx // cell + 2)).astype(np.float32)
        big = cv2.resize(small, (nx + 2 * cell, ny + 2 * cell), interpolation=cv2.INTER_CUBIC)
        t += amp * big[cell : cell + ny, cell : cell + nx]
    n = nx * ny // 60
    imp = np.zeros_like(t)
    imp[rng.integers(0, ny, n), rng.integers(0, nx, n)] = rng.choice([-1.0, 1.0], n) * rng.uniform(
        0.5, 1.0, n
    )
    for s in (1.5, 3.0, 6.0):
        t += 4.0 * s * cv2.GaussianBlur(imp, (0, 0), s)
    t = cv2.GaussianBlur(t, (0, 0), 0.7)
    t = (t - t.min()) / (t.max() - t.min())
    return (t * 235 + 10).astype(np.float32)


def _height(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    return 25.0 * np.sin(X / 410.0) * np.cos(Y / 330.0) + 12.0 * np.sin((X + Y) / 170.0)


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    if axis == 1:
        R[i, j], R[j, i] = s, -s
    return R


def _nadir_R_cw(omega: float, phi: float, kappa: float) -> np.ndarray:
    """cam_from_world rotation from omega-phi-kappa (CONVENTIONS.md: R_image_to_object =
    Rx Ry Rz = R_cw^T diag(1, -1, -1))."""
    R = _rot(0, omega) @ _rot(1, phi) @ _rot(2, kappa)
    return (R @ np.diag([1.0, -1.0, -1.0])).T


@dataclass
class Ground:
    texture: np.ndarray
    origin: tuple[float, float]  # (X, Y) of the texture's top-left corner


def _ground(seed: int, x0: float, x1: float, y0: float, y1: float) -> Ground:
    rng = np.random.default_rng(seed)
    tex = _texture(rng, int((x1 - x0) / TEX_GSD), int((y1 - y0) / TEX_GSD))
    return Ground(tex, (x0, y1))


def _render(
    ground: Ground, R_cw: np.ndarray, C: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(cols - W / 2) / F, (rows - H / 2) / F, np.ones_like(cols)], -1) @ R_cw
    s = -C[2] / d[..., 2]
    for _ in range(6):  # fixed point onto Z = h(X, Y) (gentle slopes: converges fast)
        s = (_height(C[0] + s * d[..., 0], C[1] + s * d[..., 1]) - C[2]) / d[..., 2]
    X, Y = C[0] + s * d[..., 0], C[1] + s * d[..., 1]
    mx = ((X - ground.origin[0]) / TEX_GSD - 0.5).astype(np.float32)  # OpenCV: centre at 0
    my = ((ground.origin[1] - Y) / TEX_GSD - 0.5).astype(np.float32)
    img = cv2.remap(ground.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    img = img + rng.normal(0.0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class Scene:
    image_dir: Path
    truth: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (R_cw, C)
    strip: list[str]
    group: list[str]
    stray: str

    @property
    def names(self) -> list[str]:
        return sorted(self.truth)

    def inputs(self, names: list[str] | None = None) -> list[ImageInput]:
        return [
            ImageInput(name=n, path=self.image_dir / n, camera_key="cam")
            for n in (names or self.names)
        ]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    root = tmp_path_factory.mktemp("scene")
    image_dir = root / "images"
    image_dir.mkdir()
    rng = np.random.default_rng(20240605)
    ground_a = _ground(1, -700.0, 2700.0, -500.0, 500.0)
    ground_b = _ground(2, -700.0, 1300.0, -500.0, 500.0)
    ground_c = _ground(3, -700.0, 700.0, -500.0, 500.0)
    truth: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def shoot(name: str, ground: Ground, x: float) -> None:
        C = np.array([x, 0.0, FLY]) + rng.normal(0.0, 5.0, 3)
        R = _nadir_R_cw(*np.radians(rng.normal(0.0, 1.5, 3)))
        cv2.imwrite(str(image_dir / name), _render(ground, R, C, rng))
        truth[name] = (R, C)

    strip = [f"a{k}.png" for k in range(6)]
    for k, n in enumerate(strip):
        shoot(n, ground_a, k * BASE)
    group = [f"b{k}.png" for k in range(3)]
    for k, n in enumerate(group):
        shoot(n, ground_b, k * BASE)
    shoot("stray.png", ground_c, 0.0)
    return Scene(image_dir, truth, strip, group, "stray.png")


@dataclass
class Extracted:
    work: Path
    database: Path
    report: object


@pytest.fixture(scope="module")
def extracted(scene: Scene, tmp_path_factory: pytest.TempPathFactory) -> Extracted:
    work = tmp_path_factory.mktemp("work")
    db = work / "features.db"
    report = extract_features(
        database_path=db,
        image_dir=scene.image_dir,
        images=scene.inputs(),
        cameras={"cam": CAMERA},
        options=MAIN,
    )
    return Extracted(work, db, report)


def _copy_db(extracted: Extracted, tmp_path: Path, name: str = "copy.db") -> Path:
    target = tmp_path / name
    shutil.copy(extracted.database, target)
    return target


@pytest.fixture(scope="module")
def matched(extracted: Extracted) -> tuple[Path, object]:
    db = extracted.work / "matched.db"
    shutil.copy(extracted.database, db)
    report = match(
        database_path=db, strategy="exhaustive", options=MatchOptions(num_threads=THREADS)
    )
    return db, report


@pytest.fixture(scope="module")
def model(scene: Scene, matched: tuple[Path, object], tmp_path_factory: pytest.TempPathFactory):
    db, _ = matched
    out = tmp_path_factory.mktemp("model")
    return reconstruct(
        database_path=db,
        image_dir=scene.image_dir,
        output_dir=out,
        options=MapperOptions(num_threads=THREADS),
    )


def _db_keypoints(database: Path) -> dict[str, np.ndarray]:
    db = pycolmap.Database.open(database)
    try:
        return {im.name: db.read_keypoints(im.image_id)[:, :2] for im in db.read_all_images()}
    finally:
        db.close()


# ----------------------------------------------------------------------------- extraction


def test_versions() -> None:
    v = colmap_versions()
    assert v["pycolmap"] == pycolmap.__version__
    assert "COLMAP" in v["colmap"]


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
    kp = _db_keypoints(tmp_path / "db.db")["blobs.png"]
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
        return rep.keypoints["a2.png"], _db_keypoints(db)["a2.png"], rep.max_image_size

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
    kp = _db_keypoints(tmp_path / "m.db")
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
    write_mask(path=bad_mask, mask=np.full((10, 10), 255, np.uint8))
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
    db = _copy_db(extracted, tmp_path)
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
    np.testing.assert_array_equal(untouched[:, :2], _db_keypoints(extracted.database)["a2.png"])
    with pytest.raises(ColmapInputError, match=r"not in the database: x\.png"):
        transform_keypoints(database_path=db, transforms={"x.png": fn})
    with pytest.raises(ColmapInputError, match=r"a2\.png: the transform returned non-finite"):
        transform_keypoints(database_path=db, transforms={"a2.png": lambda p: p * np.nan})


# ----------------------------------------------------------------------------- matching


def test_exhaustive_pairs(scene: Scene, matched: tuple[Path, object]) -> None:
    _, rep = matched
    n = len(scene.names)
    assert rep.pairs_tried == n * (n - 1) // 2
    verified = set(rep.inliers())
    # Strip neighbours (60 % overlap) and second neighbours (20 %) are verified ...
    for names in (scene.strip, scene.group):
        for k in range(len(names) - 1):
            assert (names[k], names[k + 1]) in verified
    # ... and nothing across grounds.
    grounds = {n: n[0] for n in scene.names}
    assert all(grounds[a] == grounds[b] for a, b in verified)
    assert rep.isolated_images == (scene.stray,)
    assert min(rep.inliers()[(scene.strip[0], scene.strip[1])], 10**9) > 300


def test_sequential_pairs(scene: Scene, extracted: Extracted, tmp_path: Path) -> None:
    order = [*scene.strip, *scene.group, scene.stray]
    rep = match(
        database_path=_copy_db(extracted, tmp_path),
        strategy="sequential",
        order=order,
        options=MatchOptions(overlap=2, num_threads=THREADS),
    )
    idx = {n: i for i, n in enumerate(rep.image_names)}
    expected = {
        tuple(sorted((idx[order[i]], idx[order[j]])))
        for i in range(len(order))
        for j in range(i + 1, min(i + 3, len(order)))
    }
    assert rep.pairs_tried == len(expected) == 2 * len(order) - 3
    assert {tuple(p) for p in rep.pairs.tolist()} == expected
    verified = set(rep.inliers())
    assert all((scene.strip[k], scene.strip[k + 1]) in verified for k in range(5))
    assert rep.isolated_images == (scene.stray,)
    with pytest.raises(ColmapInputError, match=r"not in the database: nope\.png"):
        match(database_path=extracted.database, strategy="sequential", order=["nope.png"])
    with pytest.raises(ColmapInputError, match="database images not listed"):
        match(database_path=extracted.database, strategy="sequential", order=scene.strip)


def test_spatial_pairs(scene: Scene, extracted: Extracted, tmp_path: Path) -> None:
    # Approximate positions: the true centres, groups B and C moved far apart.
    shift = {"a": 0.0, "b": 10_000.0, "s": 20_000.0}
    pos = {n: tuple(C + [shift[n[0]], 0, 0]) for n, (_, C) in scene.truth.items()}
    rep = match(
        database_path=_copy_db(extracted, tmp_path),
        strategy="spatial",
        positions=pos,
        options=MatchOptions(max_neighbours=2, max_pair_distance=700.0, num_threads=THREADS),
    )
    # Independent reference: brute-force distances.
    names = rep.image_names
    xyz = np.array([pos[n] for n in names])
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    expected = set()
    for i in range(len(names)):
        for j in np.argsort(d[i])[1:3]:
            if d[i, j] <= 700.0:
                expected.add(tuple(sorted((i, int(j)))))
    assert {tuple(p) for p in rep.pairs.tolist()} == expected
    # strip A: 5 neighbours + (a0, a2) + (a3, a5); group B: 3; the stray image: none
    assert rep.pairs_tried == len(expected) == 10
    assert rep.pairs_verified == 10  # all overlap by 20 % or more
    assert rep.isolated_images == (scene.stray,)


# ----------------------------------------------------------------------------- mapping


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


# ----------------------------------------------------------------------------- cancellation


def _cancel_after(seconds: float) -> tuple[Callable[[], bool], list[float]]:
    """A cancel check that says yes after ``seconds``, and only when asked from another thread
    than the test's (the helper thread or pycolmap's callback: pycolmap is running)."""
    start = time.perf_counter()
    fired: list[float] = []
    lock = threading.Lock()

    def cancel() -> bool:
        now = time.perf_counter()
        if now - start < seconds or threading.current_thread() is threading.main_thread():
            return bool(fired)
        with lock:
            if not fired:
                fired.append(now)
        return True

    return cancel, fired


def test_cancel_mapping_within_a_second(
    scene: Scene, matched: tuple[Path, object], tmp_path: Path
) -> None:
    cancel, fired = _cancel_after(0.1)
    with pytest.raises(Cancelled, match="mapping"):
        reconstruct(
            database_path=matched[0],
            image_dir=scene.image_dir,
            output_dir=tmp_path,
            options=MapperOptions(num_threads=THREADS),
            cancel=cancel,
        )
    assert fired
    assert time.perf_counter() - fired[0] < 1.0


def test_cancel_matching_and_extraction(scene: Scene, extracted: Extracted, tmp_path: Path) -> None:
    cancel, fired = _cancel_after(0.3)
    with pytest.raises(Cancelled, match="matching"):
        match(
            database_path=_copy_db(extracted, tmp_path),
            strategy="exhaustive",
            options=MatchOptions(num_threads=THREADS, block_size=5),
            cancel=cancel,
        )
    # pycolmap looks at its token once a second, then finishes the block in progress
    # (measured 0.5-1.0 s)
    assert fired
    assert time.perf_counter() - fired[0] < 1.5

    cancel, fired = _cancel_after(0.3)
    with pytest.raises(Cancelled, match="feature extraction"):
        extract_features(
            database_path=tmp_path / "cx.db",
            image_dir=scene.image_dir,
            images=scene.inputs(),
            cameras={"cam": CAMERA},
            options=FAST,
            cancel=cancel,
        )
    # ... and finishes the images in progress (~0.3 s each here; measured 0.4-1.3 s in all)
    assert fired
    assert time.perf_counter() - fired[0] < 2.5

    with pytest.raises(Cancelled):  # already cancelled: nothing runs
        match(database_path=extracted.database, strategy="exhaustive", cancel=lambda: True)
