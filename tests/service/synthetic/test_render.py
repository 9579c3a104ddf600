"""Synthetic image rendering, checked against the forward model and against OpenCV.

The reference of every geometric test is independent of the renderer's backward tracing:
ground points are projected FORWARD by the collinearity equations and the interior
orientation's ``ideal_mm_to_pixel`` (distortion ``to_measured`` and the scan transform), and
the renderer must show them there. Fiducials are found by ``detect_fiducials`` at the scan
transform's positions. Feature tests use OpenCV's SIFT and the true geometry of the block.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from service.photogrammetry.collinearity import project
from service.photogrammetry.distortion import BrownDistortion, RadialTableDistortion
from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NonFiniteInput,
    ShapeMismatch,
)
from service.photogrammetry.fiducials import FiducialMark, detect_fiducials
from service.photogrammetry.interior import InteriorOrientation
from service.photogrammetry.rotation import rotation_matrix
from service.synthetic.render import (
    FilmFrame,
    GroundTexture,
    ground_texture,
    render_image,
    terrain_intersection,
)
from service.synthetic.scan import scan_geometry
from service.synthetic.simulate import SyntheticBlock, simulate_block

# The seed's LMK 15 no. 263790 A protocol: fiducials and PPA (service/formats/data).
from tests.lmk15 import LMK, PPA

F_FILM = 152.135
# The seed's mean distortion row, exaggerated 60 times (up to 0.42 mm, about 1 px at the test
# scans' pixel) so that a renderer that ignored or inverted the distortion fails the tests.
RADII = [0, 20, 40, 60, 80, 100, 120, 140]
DR_UM = [60 * v for v in (0, 1, 1, 0, -3, -1, 3, 3)]
FILM_DIST = RadialTableDistortion.symmetric(
    radius_mm=RADII, distortion_um=DR_UM, interpolation="cubic", tol_mm=1e-7
)
# A digital 50 mm camera, 24 x 36 mm sensor, with a strong Brown distortion (~2 px at corners).
F_DIG = 50.0
DIG_PP = (0.03, -0.02)
DIG_DIST = BrownDistortion(k1=-8e-6, k2=4e-9, p1=3e-6, p2=-2e-6, tol_mm=1e-7)


def film_block(n: int, seed: int = 0) -> SyntheticBlock:
    return simulate_block(
        rng_seed=seed,
        focal_mm=F_FILM,
        principal_point_mm=PPA,
        pixel_mm=240.0 / n,
        check_points=0,
        control="corners",
    )


def film_interior(n: int, rotation_deg: float = 0.3) -> InteriorOrientation:
    P = scan_geometry(
        shape=(n, n),
        pixel_size_mm=240.0 / n,
        rotation_deg=rotation_deg,
        scale=(0.99975, 0.9999),
        offset_mm=(0.6, -0.4),
    )
    return InteriorOrientation(
        camera_kind="film",
        transform_kind="affine",
        film_from_pixel=np.linalg.inv(P),
        principal_point_mm=PPA,
        distortion=FILM_DIST,
        image_size=(n, n),
    )


def digital_setup(long_px: int) -> tuple[SyntheticBlock, InteriorOrientation, tuple[int, int]]:
    p = 36.0 / long_px
    w, h = round(24.0 / p), long_px
    block = simulate_block(
        rng_seed=1,
        focal_mm=F_DIG,
        format_mm=(24.0, 36.0),
        pixel_mm=p,
        principal_point_mm=DIG_PP,
        flying_height_m=800.0,
        tilt_sigma_deg=1.0,
        control="none",
    )
    io = InteriorOrientation.digital(
        width=w, height=h, pixel_size_mm=p, principal_point_mm=DIG_PP, distortion=DIG_DIST
    )
    return block, io, (h, w)


@dataclass(frozen=True)
class Dots:
    """A dark ground with Gaussian bright dots of standard deviation ``sigma_m``."""

    xy: np.ndarray
    sigma_m: float

    def sample(self, *, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.full(np.shape(x), 20.0)
        for cx, cy in self.xy:  # a handful of dots
            out += 200.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * self.sigma_m**2))
        return out.astype(np.float32)


def centroid(img: np.ndarray, near: np.ndarray, radius: int) -> np.ndarray:
    """Intensity-weighted centroid (pixel convention: centre of the top-left pixel (0.5, 0.5))
    of the background-free image in a window around ``near`` (col, row)."""
    c0, r0 = (round(v) for v in near)
    win = img[r0 - radius : r0 + radius + 1, c0 - radius : c0 + radius + 1].astype(float) - 20.0
    win[win < 0.5] = 0.0
    rr, cc = np.mgrid[r0 - radius : r0 + radius + 1, c0 - radius : c0 + radius + 1]
    return np.array([((cc + 0.5) * win).sum(), ((rr + 0.5) * win).sum()]) / win.sum()


def ground_points(block: SyntheticBlock, image: int, offsets_m: np.ndarray) -> np.ndarray:
    """Points on the terrain at planimetric offsets from an image's projection centre."""
    xy = block.true_position[image, :2] + offsets_m
    return np.column_stack([xy, block.terrain.height(x=xy[:, 0], y=xy[:, 1])])


BLOCK_600 = film_block(600)
IO_600 = film_interior(600)
OFFSETS = np.array([[0, 0], [-700, -650], [650, -700], [-680, 690], [700, 600], [300, -120]])


@pytest.mark.parametrize(("camera", "supersample"), [("film", 1), ("film", 2), ("digital", 1)])
def test_rendered_dot_lands_at_its_projection(camera: str, supersample: int) -> None:
    """Dots at known ground points appear where collinearity + interior orientation put them
    (within 0.05 px; the brief's bound is 0.5 px), at the centre and near the corners."""
    if camera == "film":
        n = 700
        block, io, shape, f, pp = film_block(n), film_interior(n), (n, n), F_FILM, PPA
        image, offsets, sigma = 5, OFFSETS, 2.0 * film_block(n).gsd_m
    else:
        block, io, shape = digital_setup(720)
        f, pp, image = F_DIG, DIG_PP, 2
        offsets, sigma = OFFSETS * np.array([0.2, 0.3]), 2.0 * block.gsd_m
    R = rotation_matrix(*block.true_angles[image])
    X = ground_points(block, image, offsets)
    img = render_image(
        shape=shape,
        interior=io,
        focal_mm=f,
        position=block.true_position[image],
        rotation=R,
        terrain=block.terrain,
        texture=Dots(xy=X[:, :2], sigma_m=sigma),
        noise_dn=0.0,
        supersample=supersample,
    )
    ideal = project(
        object_xyz=X, position=block.true_position[image], rotation=R, focal_mm=f,
        principal_point_mm=pp,
    )  # fmt: skip
    expected = io.ideal_mm_to_pixel(ideal)
    inside = np.all((expected > 15) & (expected < np.array(shape[::-1]) - 15), axis=1)
    assert inside.sum() >= 5
    found = np.array([centroid(img, e, 8) for e in expected[inside]])
    err = np.hypot(*(found - expected[inside]).T)
    assert err.max() < 0.05, err
    # the distortion matters: without it the dots would be several tolerances off
    no_dist = InteriorOrientation(
        camera_kind=io.camera_kind,
        transform_kind=io.transform_kind,
        film_from_pixel=io.film_from_pixel,
        principal_point_mm=io.principal_point_mm,
    )
    off = np.hypot(*(no_dist.ideal_mm_to_pixel(ideal)[inside] - expected[inside]).T)
    assert off.max() > 0.2


def test_fiducials_at_the_scan_transform() -> None:
    """detect_fiducials finds the rendered marks at pixel_from_film @ fiducial within 0.3 px."""
    n = 800
    block, io = film_block(n), film_interior(n, rotation_deg=-0.35)
    mark = FiducialMark(kind="dot", diameter_mm=1.5)
    img = render_image(
        shape=(n, n),
        interior=io,
        focal_mm=F_FILM,
        position=block.true_position[1],
        rotation=rotation_matrix(*block.true_angles[1]),
        terrain=block.terrain,
        texture=ground_texture(seed=3, gsd_m=block.gsd_m),
        film=FilmFrame(fiducials_mm=LMK, mark=mark),
        seed=4,
    )
    det = detect_fiducials(img, fiducials_mm=LMK, mark=mark)
    assert sorted(det) == sorted(LMK)
    truth = io.film_mm_to_pixel(np.array([LMK[k] for k in sorted(LMK)]))
    found = np.array([det[k] for k in sorted(LMK)])
    assert np.hypot(*(found - truth).T).max() < 0.3
    # outside the format the film border is dark; inside, the terrain texture
    assert img[:5].mean() < 40
    assert img[n // 2 - 50 : n // 2 + 50].std() > 15


def test_sift_features_and_consistent_matches() -> None:
    """OpenCV SIFT: > 1000 keypoints per 1000 px scan, spread over the format, and the ratio-test
    matches of two overlapping scans agree with the true geometry (terrain intersection in one
    image, projection into the other) within 1.5 px."""
    n = 1000
    block = film_block(n, seed=2)
    tex = ground_texture(seed=2, gsd_m=block.gsd_m)
    frame = FilmFrame(fiducials_mm=LMK, mark=FiducialMark(kind="dot", diameter_mm=1.5))
    ios = [film_interior(n, 0.25), film_interior(n, -0.2)]
    R = rotation_matrix(*block.true_angles.T)
    imgs = [
        render_image(
            shape=(n, n),
            interior=ios[j],
            focal_mm=F_FILM,
            position=block.true_position[i],
            rotation=R[i],
            terrain=block.terrain,
            texture=tex,
            film=frame,
            seed=i,
        )
        for j, i in enumerate((1, 2))
    ]
    sift = cv2.SIFT_create()
    feats = [sift.detectAndCompute(im, None) for im in imgs]
    for kp, _ in feats:
        assert len(kp) > 1000
        pts = np.array([k.pt for k in kp])
        cells, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=4, range=[[50, n - 50]] * 2)
        assert cells.min() > 50  # every sixteenth of the format has features
    matches = cv2.BFMatcher().knnMatch(feats[0][1], feats[1][1], k=2)
    good = [m for m, second in matches if m.distance < 0.8 * second.distance]
    # OpenCV: the centre of the top-left pixel is (0, 0) (PITFALLS.md)
    p0 = np.array([feats[0][0][m.queryIdx].pt for m in good]) + 0.5
    p1 = np.array([feats[1][0][m.trainIdx].pt for m in good]) + 0.5
    X = terrain_intersection(
        pixels=p0,
        interior=ios[0],
        focal_mm=F_FILM,
        position=block.true_position[1],
        rotation=R[1],
        terrain=block.terrain,
    )
    q = ios[1].ideal_mm_to_pixel(
        project(object_xyz=X, position=block.true_position[2], rotation=R[2], focal_mm=F_FILM,
                principal_point_mm=PPA)
    )  # fmt: skip
    err = np.hypot(*(q - p1).T)
    consistent = err < 1.5
    assert consistent.sum() > 1000
    assert consistent.mean() > 0.85
    assert np.median(err[consistent]) < 0.3


@settings(max_examples=40, deadline=None)
@given(
    col=st.floats(1.0, 599.0),
    row=st.floats(1.0, 599.0),
    image=st.integers(0, 7),
)
def test_terrain_intersection_round_trip(col: float, row: float, image: int) -> None:
    """The intersection lies on the terrain and projects back to its pixel (1e-6 px)."""
    block, io = BLOCK_600, IO_600
    R = rotation_matrix(*block.true_angles[image])
    X = terrain_intersection(
        pixels=[[col, row]],
        interior=io,
        focal_mm=F_FILM,
        position=block.true_position[image],
        rotation=R,
        terrain=block.terrain,
        tol_m=1e-6,
    )
    assert abs(X[0, 2] - block.terrain.height(x=X[0, 0], y=X[0, 1])) < 1e-5
    back = io.ideal_mm_to_pixel(
        project(object_xyz=X, position=block.true_position[image], rotation=R, focal_mm=F_FILM,
                principal_point_mm=PPA)
    )  # fmt: skip
    assert_allclose(back[0], [col, row], atol=1e-6)


def small_render(**kw: object) -> np.ndarray:
    block = BLOCK_600
    args: dict[str, object] = dict(
        shape=(300, 320),
        interior=IO_600,
        focal_mm=F_FILM,
        position=block.true_position[3],
        rotation=rotation_matrix(*block.true_angles[3]),
        terrain=block.terrain,
        texture=ground_texture(seed=5, gsd_m=block.gsd_m, targets_xy=[[2700.0, 0.0]]),
    )
    args.update(kw)
    return render_image(**args)  # type: ignore[arg-type]


def test_bands_and_seeds() -> None:
    """The bands do not show: any band height gives the same pixels (also with sub-samples);
    the same seed gives the same image, another seed other noise only."""
    a = small_render(band_rows=128)
    assert_array_equal(a, small_render(band_rows=7))
    assert_array_equal(small_render(supersample=2), small_render(supersample=2, band_rows=5))
    assert_array_equal(a, small_render())
    b = small_render(seed=1)
    diff = a.astype(int) - b
    assert 1.0 < diff.std() < 4.0
    assert abs(diff.mean()) < 0.2
    clean = small_render(noise_dn=0.0)
    assert 1.5 < (a.astype(float) - clean).std() < 2.5


def test_texture_tiles_join_and_repeat() -> None:
    """Neighbouring tiles share their edge nodes exactly; sampling at nodes gives the node
    values; the same seed gives the same texture, another seed a different one."""
    tex = ground_texture(seed=7, gsd_m=0.8, targets_xy=[[204.8, 100.0]])
    t00, t01, t10 = tex.tile(0, 0), tex.tile(0, 1), tex.tile(1, 0)
    assert_array_equal(t00[:, -1], t01[:, 0])
    assert_array_equal(t00[-1, :], t10[0, :])
    tm = tex.tile(-1, -2)  # negative indices work too
    assert_array_equal(tm[-1, -1], tex.tile(0, -1)[0, 0])  # node (row 0, col -512)
    i, j = np.array([3, 511, 512, 100]), np.array([5, 512, 40, 511])
    x = tex.origin_m[0] + j * tex.cell_m
    y = tex.origin_m[1] + i * tex.cell_m
    big = np.block([[t00[:-1, :-1], t01[:-1, :]], [t10[:, :-1], tex.tile(1, 1)]])
    assert_allclose(tex.sample(x=x, y=y), big[i, j], atol=1e-4)
    again = ground_texture(seed=7, gsd_m=0.8, targets_xy=[[204.8, 100.0]])
    assert_array_equal(again.tile(0, 0), t00)
    assert np.abs(ground_texture(seed=8, gsd_m=0.8).tile(0, 0) - t00).mean() > 10
    # the target: white at its centre, a dark ring around
    centre = tex.sample(x=np.array([204.8]), y=np.array([100.0]))
    ring = tex.sample(x=np.array([204.8 + 1.5 * tex.target_radius_m]), y=np.array([100.0]))
    assert centre[0] > 230
    assert ring[0] < 40
    assert 15 < t00.std() < 70
    assert 100 < t00.mean() < 160


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ShapeMismatch, match="shape"):
        small_render(shape=(1, 10))
    with pytest.raises(ShapeMismatch, match="supersample"):
        small_render(supersample=0)
    with pytest.raises(ShapeMismatch, match="film"):
        small_render(
            interior=InteriorOrientation.digital(width=320, height=300, pixel_size_mm=0.02),
            film=FilmFrame(fiducials_mm=LMK),
        )
    with pytest.raises(NonFiniteInput, match="position"):
        small_render(position=[0.0, np.nan, 1800.0])
    with pytest.raises(ShapeMismatch, match="rotation"):
        small_render(rotation=np.eye(2))
    looking_up = rotation_matrix(np.pi, 0.0, 0.0)
    with pytest.raises(DegenerateConfiguration, match="pixel"):
        small_render(rotation=looking_up)
    with pytest.raises(ShapeMismatch, match="octave_weights"):
        GroundTexture(seed=0, origin_m=(0.0, 0.0), cell_m=1.0, octave_weights=(0.0, 0.0))
    with pytest.raises(ShapeMismatch, match="bush_radius_m"):
        GroundTexture(seed=0, origin_m=(0.0, 0.0), cell_m=1.0, bush_radius_m=6.0)
    with pytest.raises(ShapeMismatch, match="cell_m"):
        GroundTexture(seed=0, origin_m=(0.0, 0.0), cell_m=-1.0)
