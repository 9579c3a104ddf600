"""The scene of the workers.colmap tests: seeded synthetic images with known geometry
(pycolmap 4.2.1), and the database, matches and model built from it once for all of them.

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
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from workers.colmap import (
    ColmapCamera,
    FeatureOptions,
    ImageInput,
    MapperOptions,
    MatchOptions,
    extract_features,
    match,
    reconstruct,
)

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


@pytest.fixture(scope="package")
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


@pytest.fixture(scope="package")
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


def copy_db(extracted: Extracted, tmp_path: Path, name: str = "copy.db") -> Path:
    target = tmp_path / name
    shutil.copy(extracted.database, target)
    return target


@pytest.fixture(scope="package")
def matched(extracted: Extracted) -> tuple[Path, object]:
    db = extracted.work / "matched.db"
    shutil.copy(extracted.database, db)
    report = match(
        database_path=db, strategy="exhaustive", options=MatchOptions(num_threads=THREADS)
    )
    return db, report


@pytest.fixture(scope="package")
def model(scene: Scene, matched: tuple[Path, object], tmp_path_factory: pytest.TempPathFactory):
    db, _ = matched
    out = tmp_path_factory.mktemp("model")
    return reconstruct(
        database_path=db,
        image_dir=scene.image_dir,
        output_dir=out,
        options=MapperOptions(num_threads=THREADS),
    )


def db_keypoints(database: Path) -> dict[str, np.ndarray]:
    db = pycolmap.Database.open(database)
    try:
        return {im.name: db.read_keypoints(im.image_id)[:, :2] for im in db.read_all_images()}
    finally:
        db.close()
