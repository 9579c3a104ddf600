"""Seeded synthetic aerial blocks with known truth, for tests and benchmarks.

A block is flown as in practice (Kraus, "Photogrammetry", vol. 1, sec. 5.1 "Flight planning";
Wolf & Dewitt, "Elements of Photogrammetry", ch. 18): parallel strips along the object X axis,
``images_per_strip`` images per strip with air base ``B = (1 - p) s_x H / f`` and strip spacing
``A = (1 - q) s_y H / f`` (``p`` forward and ``q`` side overlap, ``s_x, s_y`` the image format,
``H`` the flying height above the mean terrain, ``f`` the camera constant). Strips are flown
alternately east and west (kappa 0 and 180 deg) unless ``alternate_headings=False``; each image
gets small random omega, phi and kappa deviations. The ground sampling distance is
``GSD = pixel H / f``.

The terrain is a smooth analytic surface (a few plane waves and Gaussian hills, scaled to the
requested peak-to-valley relief), so the height of every ground point is known exactly. Tie,
control and check points lie on it; their image coordinates are the collinearity projections
(:func:`service.photogrammetry.collinearity.project`, CONVENTIONS.md "Rotation") into every
image whose usable format contains them. Tie point tracks can be shortened to a chosen length by
keeping a random subset of the images that see the point. Noise, blunders and perturbed start
values are then added.

Every random part draws from its own stream of ``numpy.random.SeedSequence(rng_seed)``, so that
switching one option (say, adding a blunder) leaves the others unchanged: the same seed with
and without blunders gives identical geometry, noise and start values.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service.photogrammetry._validate import FloatArray, as_float_array, positive_scalar, readonly
from service.photogrammetry.bundle.problem import BundleProblem, PointRole, problem_from_arrays
from service.photogrammetry.collinearity import project
from service.photogrammetry.errors import ShapeMismatch, TooFewPoints
from service.photogrammetry.rotation import rotation_matrix

__all__ = ["SyntheticBlock", "Terrain", "large_block", "simulate_block"]

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Points are measured where ``|x'| < USABLE * format_x`` and ``|y'| < USABLE * format_y``
#: (110.4 mm on a 230 mm film frame: the outer 5 mm carry the fiducials and the data strip).
USABLE = 0.48

# Independent random streams (indices into SeedSequence(rng_seed).spawn(...)).
_S_TERRAIN, _S_ATTITUDE, _S_TIE, _S_TRACK, _S_CONTROL, _S_NOISE, _S_INITIAL, _S_BLUNDER = range(8)
_N_STREAMS = 8

ControlLayout = Literal["none", "corners", "corners+edges", "line"]


def _ro_int(arr: ArrayLike) -> IntArray:
    out = np.array(arr, dtype=np.int64, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Terrain:
    """A smooth analytic terrain ``Z = base + scale * h(X, Y)``.

    ``h`` is a sum of plane waves ``a_i sin(k_i . (X, Y) + phase_i)`` and Gaussian hills
    ``b_j exp(-|(X, Y) - c_j|^2 / (2 s_j^2))``; ``scale`` and ``base`` are chosen so that on the
    block area the surface has the requested peak-to-valley relief and mean height (both
    measured on a 201 x 201 grid over the area).

    Attributes
    ----------
    wave_vector : (w, 2) rad/m, wave_amplitude : (w,), wave_phase : (w,) rad
    hill_centre : (g, 2) m, hill_amplitude : (g,), hill_width : (g,) m
    scale, base : float
    extent : (4,) m
        ``X_min, X_max, Y_min, Y_max`` of the area on which relief and mean were set.
    """

    wave_vector: FloatArray
    wave_amplitude: FloatArray
    wave_phase: FloatArray
    hill_centre: FloatArray
    hill_amplitude: FloatArray
    hill_width: FloatArray
    scale: float
    base: float
    extent: FloatArray

    def _raw(self, X: FloatArray, Y: FloatArray) -> FloatArray:
        P = np.stack([X, Y], axis=-1)
        phase = P @ self.wave_vector.T + self.wave_phase
        h: FloatArray = np.sin(phase) @ self.wave_amplitude
        d2 = ((P[..., None, :] - self.hill_centre) ** 2).sum(axis=-1)
        hills: FloatArray = np.exp(-d2 / (2.0 * self.hill_width**2)) @ self.hill_amplitude
        return h + hills

    def height(self, *, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """Terrain height Z (m) at object coordinates ``x, y`` (broadcast together)."""
        X, Y = np.broadcast_arrays(as_float_array("x", x), as_float_array("y", y))
        out: FloatArray = self.base + self.scale * self._raw(X, Y)
        return out

    def grid(self, n: int = 201) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``X, Y, Z`` of an ``n x n`` grid over :attr:`extent`."""
        x0, x1, y0, y1 = (float(v) for v in self.extent)
        X, Y = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
        return X, Y, self.height(x=X, y=Y)


def _make_terrain(
    rng: np.random.Generator, extent: FloatArray, relief: float, mean: float
) -> Terrain:
    x0, x1, y0, y1 = extent
    size = max(x1 - x0, y1 - y0)
    n_waves, n_hills = 3, 2
    wavelength = rng.uniform(0.6, 1.6, n_waves) * size
    direction = rng.uniform(0.0, np.pi, n_waves)
    kvec = (2.0 * np.pi / wavelength)[:, None] * np.column_stack(
        [np.cos(direction), np.sin(direction)]
    )
    t = Terrain(
        wave_vector=readonly(kvec),
        wave_amplitude=readonly(rng.uniform(0.5, 1.0, n_waves)),
        wave_phase=readonly(rng.uniform(0.0, 2.0 * np.pi, n_waves)),
        hill_centre=readonly(rng.uniform([x0, y0], [x1, y1], (n_hills, 2))),
        hill_amplitude=readonly(rng.choice([-1.0, 1.0], n_hills) * rng.uniform(0.8, 1.5, n_hills)),
        hill_width=readonly(rng.uniform(0.1, 0.25, n_hills) * size),
        scale=1.0,
        base=0.0,
        extent=readonly(np.asarray(extent, dtype=np.float64)),
    )
    _, _, Z = t.grid()
    span = float(Z.max() - Z.min())
    scale = relief / span if span > 0 else 0.0
    return Terrain(
        wave_vector=t.wave_vector,
        wave_amplitude=t.wave_amplitude,
        wave_phase=t.wave_phase,
        hill_centre=t.hill_centre,
        hill_amplitude=t.hill_amplitude,
        hill_width=t.hill_width,
        scale=scale,
        base=mean - scale * float(Z.mean()),
        extent=t.extent,
    )


@dataclass(frozen=True)
class SyntheticBlock:
    """A synthetic block: the problem as a solver sees it, and the truth behind it.

    Attributes
    ----------
    problem : BundleProblem
        Noisy observations (image, control, GNSS, IMU), perturbed initial values.
    true_position, true_angles : (k, 3)
        True projection centres (m) and omega, phi, kappa (rad).
    true_points : (n, 3)
        True object coordinates of every point (tie, control and check).
    true_image_mm : (m, 2)
        Noise-free, blunder-free image coordinates of every observation of ``problem``.
    strip : (k,) int
        Strip of each image (images are numbered strip by strip in flight order).
    gsd_m : float
        Ground sampling distance ``pixel_mm * flying_height_m / focal_mm`` at the mean terrain.
    pixel_mm : float
        Pixel size the GSD refers to (mm).
    flying_height_m : float
        Nominal flying height above the mean terrain (m).
    base_m, strip_spacing_m : float
        Air base and distance between strips (m).
    footprint_m : (2,)
        Ground extent of the full format at the mean terrain, along and across the flight (m).
    terrain : Terrain
    blunder_obs : (b,) int, blunder_mm : (b, 2)
        Observations of ``problem`` with an injected blunder and the blunder added (mm).
    control_blunder_point : (c,) int, control_blunder_m : (c, 3)
        Control points whose given coordinates carry an injected error, and that error (m).
    """

    problem: BundleProblem
    true_position: FloatArray
    true_angles: FloatArray
    true_points: FloatArray
    true_image_mm: FloatArray
    strip: IntArray
    gsd_m: float
    pixel_mm: float
    flying_height_m: float
    base_m: float
    strip_spacing_m: float
    footprint_m: FloatArray
    terrain: Terrain
    blunder_obs: IntArray
    blunder_mm: FloatArray
    control_blunder_point: IntArray
    control_blunder_m: FloatArray

    @property
    def track_length(self) -> IntArray:
        """Number of observations of each point."""
        counts = np.bincount(self.problem.obs_point, minlength=self.problem.n_points)
        return _ro_int(counts)

    @property
    def control_points(self) -> IntArray:
        """Indices of the control points."""
        return _ro_int(np.flatnonzero(self.problem.point_role == PointRole.CONTROL))

    @property
    def check_points(self) -> IntArray:
        """Indices of the check points."""
        return _ro_int(np.flatnonzero(self.problem.point_role == PointRole.CHECK))


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    grid: IntArray  # (strips, images_per_strip): image index at strip s, position j (X ascending)
    position: FloatArray  # (k, 3) true centres
    angles: FloatArray  # (k, 3) true angles
    strip: IntArray  # (k,)
    x_first: float  # X of position index 0
    y_first: float  # Y of strip 0
    base: float
    spacing: float
    footprint: FloatArray  # (2,)
    half_usable: FloatArray  # (2,) mm
    bound: FloatArray  # (2,) m: |X - X0|, |Y - Y0| beyond which an image cannot see a point
    reach: tuple[int, int]  # candidate search half-widths in strips and in positions
    extent: FloatArray  # (4,) area covered by the images at the mean terrain


def _layout(
    *,
    strips: int,
    images_per_strip: int,
    n_images: int,
    forward_overlap: float,
    side_overlap: float,
    focal_mm: float,
    format_mm: FloatArray,
    flying_height_m: float,
    terrain_mean_m: float,
    tilt_sigma_deg: float,
    kappa_sigma_deg: float,
    position_jitter_m: float,
    alternate_headings: bool,
    rng: np.random.Generator,
    strip_end_images: int = 0,
    strip_end_overlap: float | None = None,
) -> _Layout:
    scale = flying_height_m / focal_mm  # m per mm at the mean terrain
    footprint = format_mm * scale
    base = (1.0 - forward_overlap) * footprint[0]
    spacing = (1.0 - side_overlap) * footprint[1]
    s_idx, j_idx = np.divmod(np.arange(strips * images_per_strip), images_per_strip)
    west = alternate_headings & (s_idx % 2 == 1)
    pos_j = np.where(west, images_per_strip - 1 - j_idx, j_idx)  # position along X
    keep = np.arange(strips * images_per_strip) < n_images
    # A strip end joined by one pair: strip 0 alone flies the first positions, after a gap.
    keep &= (s_idx == 0) | (pos_j > strip_end_images if strip_end_images else True)
    s_idx, pos_j, west = s_idx[keep], pos_j[keep], west[keep]
    k = int(keep.sum())
    grid = np.full((strips, images_per_strip), -1, dtype=np.int64)
    grid[s_idx, pos_j] = np.arange(k)
    gap = 0.0
    if strip_end_images and strip_end_overlap is not None:
        gap = (forward_overlap - strip_end_overlap) * float(footprint[0])
    x = pos_j * base - np.where(pos_j < strip_end_images, gap, 0.0)
    C = np.column_stack([x, s_idx * spacing, np.full(k, terrain_mean_m + flying_height_m)])
    C = C + rng.normal(0.0, 1.0, (k, 3)) * position_jitter_m
    tilt = np.deg2rad(tilt_sigma_deg)
    ang = np.column_stack(
        [
            rng.normal(0.0, 1.0, k) * tilt,
            rng.normal(0.0, 1.0, k) * tilt,
            np.where(west, np.pi, 0.0) + rng.normal(0.0, 1.0, k) * np.deg2rad(kappa_sigma_deg),
        ]
    )
    # Candidate search: a ground point is seen at most half a footprint from an image's
    # centre, plus the shifts from relief (30 % covers relief up to H/2), tilt and jitter.
    tilt_shift = flying_height_m * np.tan(np.deg2rad(min(4.0 * tilt_sigma_deg, 30.0)))
    bound = 0.65 * footprint + tilt_shift + 4.0 * position_jitter_m
    bound[0] += abs(gap)
    reach = (int(np.ceil(bound[1] / spacing)), int(np.ceil(bound[0] / base)))
    extent = np.array(
        [
            -0.5 * footprint[0] - max(gap, 0.0),
            (images_per_strip - 1) * base + 0.5 * footprint[0],
            -0.5 * footprint[1],
            (strips - 1) * spacing + 0.5 * footprint[1],
        ]
    )
    return _Layout(
        grid=grid,
        position=C,
        angles=ang,
        strip=s_idx.astype(np.int64),
        x_first=0.0,
        y_first=0.0,
        base=base,
        spacing=spacing,
        footprint=footprint,
        half_usable=USABLE * format_mm,
        bound=bound,
        reach=reach,
        extent=extent,
    )


def _visible(
    lay: _Layout,
    X: FloatArray,
    R: FloatArray,
    focal_mm: float,
    principal_point_mm: FloatArray,
) -> tuple[IntArray, BoolArray]:
    """Candidate images of each point ``(n, c)`` (-1 = none) and whether the point is seen.

    Seen: in front of the image and inside the usable format.
    """
    strips, per_strip = lay.grid.shape
    if X.shape[0] == 0:
        width = (2 * lay.reach[0] + 1) * (2 * lay.reach[1] + 1)
        return np.zeros((0, width), dtype=np.int64), np.zeros((0, width), dtype=bool)
    s0 = np.rint((X[:, 1] - lay.y_first) / lay.spacing).astype(np.int64)
    j0 = np.rint((X[:, 0] - lay.x_first) / lay.base).astype(np.int64)
    ds = np.arange(-lay.reach[0], lay.reach[0] + 1)
    dj = np.arange(-lay.reach[1], lay.reach[1] + 1)
    sg = (s0[:, None, None] + ds[None, :, None]).repeat(dj.size, axis=2).reshape(X.shape[0], -1)
    jg = (j0[:, None, None] + dj[None, None, :]).repeat(ds.size, axis=1).reshape(X.shape[0], -1)
    inside = (sg >= 0) & (sg < strips) & (jg >= 0) & (jg < per_strip)
    cand = np.where(inside, lay.grid[np.clip(sg, 0, strips - 1), np.clip(jg, 0, per_strip - 1)], -1)
    ok = cand >= 0
    # cheap planimetric pre-selection, then the collinearity test on the remaining pairs only
    ci = np.where(ok, cand, 0)
    off = np.abs(X[:, None, :2] - lay.position[ci, :2])
    ok &= (off[..., 0] < lay.bound[0]) & (off[..., 1] < lay.bound[1])
    pi, pc = np.nonzero(ok)
    img = cand[pi, pc]
    Xp = X[pi]
    Rp = R[img]
    depth = -np.einsum("nj,nj->n", Rp[:, :, 2], Xp - lay.position[img])  # -q3: > 0 in front
    xy = project(
        object_xyz=Xp,
        position=lay.position[img],
        rotation=Rp,
        focal_mm=focal_mm,
        principal_point_mm=principal_point_mm,
        allow_behind=True,
    )
    rel = np.abs(xy - principal_point_mm)
    ok[pi, pc] = (depth > 0) & (rel[:, 0] < lay.half_usable[0]) & (rel[:, 1] < lay.half_usable[1])
    return cand, ok


def _tie_points(
    *,
    lay: _Layout,
    terrain: Terrain,
    R: FloatArray,
    focal_mm: float,
    principal_point_mm: FloatArray,
    target: int,
    track_length: int | tuple[int, int] | None,
    rng: np.random.Generator,
    track_rng: np.random.Generator,
) -> tuple[FloatArray, IntArray, BoolArray]:
    """Tie points with about ``target`` observations in all.

    Without a track length: uniform points seen by >= 2 images, measured in all of them, until
    ``target`` observations. With lengths ``low..high``: the same number of points of each
    length (so that the mean track length is exactly ``(low + high) / 2``), each drawn among
    the uniform points seen by at least that many images.
    """
    if track_length is None:
        classes: list[int] = []
    else:
        lo, hi = (
            (track_length, track_length)
            if isinstance(track_length, int | np.integer)
            else track_length
        )
        if int(lo) < 2 or int(hi) < int(lo):
            raise ShapeMismatch(f"track_length: need 2 <= low <= high, got {track_length!r}")
        classes = list(range(int(lo), int(hi) + 1))
    per_class = round(target / sum(classes)) if classes else 0
    k = int(lay.position.shape[0])
    strips, per_strip = lay.grid.shape
    batch = int(np.ceil(2.0 * target / 3.0 * strips * per_strip / k)) + 64
    x0, x1, y0, y1 = lay.extent
    parts: list[tuple[FloatArray, IntArray, BoolArray, IntArray]] = []
    drawn = 0
    for _ in range(16):
        XY = rng.uniform([x0, y0], [x1, y1], (batch, 2))
        Xb = np.column_stack([XY, terrain.height(x=XY[:, 0], y=XY[:, 1])])
        cand, seen = _visible(lay, Xb, R, focal_mm, principal_point_mm)
        n_seen = seen.sum(axis=1)
        if classes:
            lengths = track_rng.integers(classes[0], classes[-1] + 1, batch).astype(np.int64)
            keys = np.where(seen, track_rng.random(seen.shape), -1.0)
            rank = np.argsort(np.argsort(-keys, axis=1, kind="stable"), axis=1, kind="stable")
            sel = seen & (rank < lengths[:, None])
            good = n_seen >= lengths
        else:
            lengths = n_seen.astype(np.int64)
            sel = seen
            good = n_seen >= 2
        parts.append((Xb[good], cand[good], sel[good], lengths[good]))
        lens = np.concatenate([p[3] for p in parts])
        drawn = batch if len(parts) == 1 else drawn + batch
        if classes:
            got = np.array([int((lens == c).sum()) for c in classes])
            missing = np.maximum(per_class - got, 0) / np.maximum(got, 1) * drawn
        else:
            missing = np.array([max(target - int(lens.sum()), 0) / max(int(lens.sum()), 1) * drawn])
        if not missing.any():
            break
        batch = int(1.2 * missing.max()) + 64  # the yield so far, with 20 % to spare
    else:
        raise TooFewPoints(
            "track_length: the overlaps give too few points seen by "
            f"{classes[-1] if classes else 2} images"
        )
    X = np.concatenate([p[0] for p in parts])
    cand = np.concatenate([p[1] for p in parts])
    sel = np.concatenate([p[2] for p in parts])
    if classes:
        keep = np.sort(np.concatenate([np.flatnonzero(lens == c)[:per_class] for c in classes]))
    else:
        keep = np.arange(int(np.searchsorted(np.cumsum(lens), target, side="left")) + 1)
    return X[keep], cand[keep], sel[keep]


def _three(name: str, value: float | Sequence[float]) -> FloatArray:
    arr = np.broadcast_to(as_float_array(name, value), (3,)).astype(np.float64)
    if np.any(arr < 0):
        raise ShapeMismatch(f"{name}: must be >= 0")
    return arr


_COMPONENTS = {"xyz": (True, True, True), "xy": (True, True, False), "z": (False, False, True)}


def _control_sites(lay: _Layout, layout: ControlLayout, spacing_bases: float) -> FloatArray:
    """Planimetric positions of a control layout (on the block perimeter)."""
    strips, per_strip = lay.grid.shape
    x_lo, x_hi = 0.0, (per_strip - 1) * lay.base
    edge = 0.3 * lay.footprint[1]  # towards the outer edge of the outer strips
    y_lo, y_hi = -edge, (strips - 1) * lay.spacing + edge
    if layout == "none":
        return np.zeros((0, 2))
    if layout == "line":
        # Nearly on a line: along the block's middle, from end to end, alternating 2 % of
        # the block's width to either side (the weak rotation about it is what it tests).
        n_line = max(4, int(np.floor((x_hi - x_lo) / lay.base)) + 1)
        xs_line = np.linspace(x_lo, x_hi, n_line)
        width = y_hi - y_lo
        y_mid = 0.5 * (y_lo + y_hi)
        offs = 0.02 * width * np.where(np.arange(n_line) % 2 == 0, 1.0, -1.0)
        if strips % 2 == 0:  # no strip centre in the middle: the side overlap's middle
            y_mid = (strips // 2 - 0.5) * lay.spacing
        return np.column_stack([xs_line, y_mid + offs])
    corners = np.array([[x_lo, y_lo], [x_hi, y_lo], [x_lo, y_hi], [x_hi, y_hi]])
    if layout == "corners":
        return corners
    n_along = max(int(np.floor((x_hi - x_lo) / (spacing_bases * lay.base))), 1)
    xs = np.linspace(x_lo, x_hi, n_along + 1)[1:-1]
    long_edges = np.concatenate(
        [np.column_stack([xs, np.full(xs.size, y)]) for y in (y_lo, y_hi)]
    ).reshape(-1, 2)
    # short edges: one point in the side overlap of every pair of neighbouring strips
    ys = (np.arange(strips - 1) + 0.5) * lay.spacing
    short_edges = np.concatenate(
        [np.column_stack([np.full(ys.size, x), ys]) for x in (x_lo, x_hi)]
    ).reshape(-1, 2)
    return np.concatenate([corners, long_edges, short_edges])


# --------------------------------------------------------------------------------------------
# Public generators
# --------------------------------------------------------------------------------------------


def simulate_block(
    *,
    rng_seed: int,
    strips: int = 2,
    images_per_strip: int = 4,
    n_images: int | None = None,
    forward_overlap: float = 0.6,
    side_overlap: float = 0.3,
    focal_mm: float = 152.0,
    format_mm: tuple[float, float] = (230.0, 230.0),
    pixel_mm: float = 0.012,
    principal_point_mm: tuple[float, float] = (0.0, 0.0),
    flying_height_m: float = 1500.0,
    terrain_mean_m: float = 300.0,
    terrain_relief_m: float = 100.0,
    tilt_sigma_deg: float = 1.5,
    kappa_sigma_deg: float = 1.0,
    position_jitter_m: float = 0.0,
    alternate_headings: bool = True,
    tie_points_per_image: int = 150,
    track_length: int | tuple[int, int] | None = None,
    image_sigma_mm: float = 0.003,
    image_noise: bool = True,
    control: ControlLayout | int = "corners+edges",
    control_spacing_bases: float = 4.0,
    control_components: str | Sequence[str] = "xyz",
    control_sigma_m: float | Sequence[float] = 0.02,
    control_noise: bool = True,
    check_points: int = 0,
    gnss_sigma_m: float | Sequence[float] | None = None,
    imu_sigma_deg: float | Sequence[float] | None = None,
    exterior_noise: bool = True,
    initial_position_sigma_m: float = 2.0,
    initial_angle_sigma_deg: float = 0.2,
    initial_point_sigma_m: float = 2.0,
    initial_points: Literal["perturb", "intersect"] = "perturb",
    image_blunders: int = 0,
    image_blunder_sigmas: float = 20.0,
    control_blunders: int = 0,
    control_blunder_m: float = 1.0,
    strip_end_images: int = 0,
    strip_end_overlap: float | None = None,
    strip_end_control: int = 0,
) -> SyntheticBlock:
    """A seeded synthetic aerial block with known truth (see the module docstring).

    Parameters
    ----------
    rng_seed : int
        Seed of every random part (independent streams, see the module docstring).
    strips, images_per_strip : int
        Block layout; images are numbered strip by strip in flight order.
    n_images : int, optional
        Keep only the first ``n_images`` images (the last strip is then shorter).
    forward_overlap, side_overlap : float
        ``p`` and ``q`` of the flight plan (fractions of the format at the mean terrain).
    focal_mm, format_mm, pixel_mm, principal_point_mm
        One camera: camera constant, format along and across the flight (x', y' for kappa 0),
        pixel size (for the GSD only) and principal point. Film: 152 mm, 230 x 230 mm,
        12 um scan; a digital 50 mm camera with a 36 x 24 mm sensor is
        ``focal_mm=50, format_mm=(24, 36), pixel_mm=0.006`` (short side along the flight).
    flying_height_m, terrain_mean_m, terrain_relief_m : float
        Flying height above the mean terrain, the terrain's mean height and its
        peak-to-valley relief over the block area.
    tilt_sigma_deg, kappa_sigma_deg : float
        Standard deviations of the random omega, phi and of kappa about 0 / 180 deg.
    position_jitter_m : float
        Standard deviation of random shifts of the projection centres from the flight plan.
    alternate_headings : bool
        Fly every other strip west (kappa 180 deg).
    tie_points_per_image : int
        Mean number of tie point observations per image.
    track_length : int or (low, high), optional
        Each tie point gets a length drawn uniformly from ``low..high`` and is measured in a
        random subset of that many of the images that see it; a point seen by fewer images is
        not used, so tracks have exactly the drawn lengths (and tie points concentrate in the
        multiple-overlap areas). Default: every point seen by >= 2 images, measured in all.
    image_sigma_mm : float
        Standard deviation of the image coordinates (mm), stated in the problem and, when
        ``image_noise``, added to them as normal noise.
    control : "none", "corners", "corners+edges", "line" or int
        Control layout: the four block corners; corners plus perimeter points every
        ``control_spacing_bases`` bases along the long edges and one in each side overlap on
        the short edges; "line": one point per base along the block's middle, alternately 2 %
        of the block's width to either side (nearly collinear); or that many points at random
        positions. Control and check points
        are measured in every image that sees them.
    control_components : "xyz", "xy", "z" or a sequence of them
        Components given for each control point (a sequence is cycled over the points).
    control_sigma_m : float or (3,)
        Standard deviations of the given X, Y, Z (m); added as noise when ``control_noise``.
    check_points : int
        Number of check points at random positions (their given coordinates are the truth).
    gnss_sigma_m, imu_sigma_deg : float or (3,), optional
        GNSS projection centres / IMU attitudes of every image with these sigmas (noise
        added when ``exterior_noise``).
    initial_position_sigma_m, initial_angle_sigma_deg, initial_point_sigma_m : float
        Normal perturbations of the true values giving the problem's start values.
    initial_points : "perturb" or "intersect"
        Start points by perturbing the truth, or by forward intersection of the (noisy)
        observations with the perturbed start orientations.
    image_blunders, image_blunder_sigmas : int, float
        Number of tie point observations (of points with >= 3 rays, at most one per point)
        that get an error of ``image_blunder_sigmas * image_sigma_mm`` in x' or y'.
    control_blunders, control_blunder_m : int, float
        Number of control points whose given coordinates get an error of this length (in a
        random direction within their given components).
    strip_end_images, strip_end_overlap : int, float
        A strip end joined to the block by one pair: only strip 0 flies the first
        ``strip_end_images`` positions and the next one (along X; the other strips leave them
        out, so that the end overlaps no other strip), and with
        ``strip_end_overlap`` they are moved away from the rest by a gap in the flight, so that
        the forward overlap between the last of them and the next image of strip 0 is
        ``strip_end_overlap`` instead of ``forward_overlap`` (below ``forward_overlap``; below
        half of it no point is seen from both sides of the gap and a third image).
    strip_end_control : int
        That many more control points (after the others) at random positions seen by at
        least 2 images of the strip end and by no other image: control of its own, for a
        strip end that shares too little with the block to be joined by tie points.

    Returns
    -------
    SyntheticBlock

    Raises
    ------
    ShapeMismatch
        An out-of-range option (named).
    TooFewPoints
        A layout that gives an image fewer than 6 observations or a control or check point
        fewer than 2 rays.
    """
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(rng_seed).spawn(_N_STREAMS)]
    for name, v in (("strips", strips), ("images_per_strip", images_per_strip)):
        if int(v) < 1:
            raise ShapeMismatch(f"{name}: must be >= 1, got {v}")
    k_full = int(strips) * int(images_per_strip)
    k = k_full if n_images is None else int(n_images)
    if not 2 <= k <= k_full:
        raise ShapeMismatch(f"n_images: must be in 2..{k_full}, got {n_images}")
    for name, ov in (("forward_overlap", forward_overlap), ("side_overlap", side_overlap)):
        if not 0.0 <= float(ov) < 1.0:
            raise ShapeMismatch(f"{name}: must be in [0, 1), got {ov}")
    f = positive_scalar("focal_mm", focal_mm)
    fmt = as_float_array("format_mm", format_mm).reshape(-1)
    if fmt.shape != (2,) or np.any(fmt <= 0):
        raise ShapeMismatch(f"format_mm: expected two positive sizes, got {format_mm!r}")
    pix = positive_scalar("pixel_mm", pixel_mm)
    pp = as_float_array("principal_point_mm", principal_point_mm).reshape(2)
    H = positive_scalar("flying_height_m", flying_height_m)
    relief = float(terrain_relief_m)
    if not 0.0 <= relief < 0.5 * H:
        raise ShapeMismatch(f"terrain_relief_m: must be in [0, H/2), got {terrain_relief_m}")
    sigma_img = positive_scalar("image_sigma_mm", image_sigma_mm)
    if int(tie_points_per_image) < 6:
        raise ShapeMismatch("tie_points_per_image: must be >= 6")

    n_end = int(strip_end_images)
    if not 0 <= n_end < int(images_per_strip):
        raise ShapeMismatch(
            f"strip_end_images: must be in 0..{int(images_per_strip) - 1}, got {strip_end_images}"
        )
    if strip_end_overlap is not None and not 0.0 < float(strip_end_overlap) <= float(
        forward_overlap
    ):
        raise ShapeMismatch(
            f"strip_end_overlap: must be in (0, forward_overlap], got {strip_end_overlap}"
        )
    if n_end and k < k_full:
        raise ShapeMismatch("strip_end_images: not with n_images")
    if n_end and not isinstance(control, int | np.integer) and control != "none":
        raise ShapeMismatch(
            "strip_end_images: the perimeter control layouts need full strips; give a number "
            "of control points"
        )
    lay = _layout(
        strips=int(strips),
        images_per_strip=int(images_per_strip),
        n_images=k,
        strip_end_images=n_end,
        strip_end_overlap=None if strip_end_overlap is None else float(strip_end_overlap),
        forward_overlap=float(forward_overlap),
        side_overlap=float(side_overlap),
        focal_mm=f,
        format_mm=fmt,
        flying_height_m=H,
        terrain_mean_m=float(terrain_mean_m),
        tilt_sigma_deg=float(tilt_sigma_deg),
        kappa_sigma_deg=float(kappa_sigma_deg),
        position_jitter_m=float(position_jitter_m),
        alternate_headings=bool(alternate_headings),
        rng=streams[_S_ATTITUDE],
    )
    k = int(lay.position.shape[0])  # fewer than k_full with a strip end
    terrain = _make_terrain(streams[_S_TERRAIN], lay.extent, relief, float(terrain_mean_m))
    R_true = rotation_matrix(lay.angles[:, 0], lay.angles[:, 1], lay.angles[:, 2])

    # ---- tie points: uniform on the covered area, a track per point, trimmed to the target.
    X_tie, cand_tie, sel_tie = _tie_points(
        lay=lay,
        terrain=terrain,
        R=R_true,
        focal_mm=f,
        principal_point_mm=pp,
        target=int(tie_points_per_image) * k,
        track_length=track_length,
        rng=streams[_S_TIE],
        track_rng=streams[_S_TRACK],
    )

    # ---- control and check points: every image that sees them.
    crng = streams[_S_CONTROL]

    def random_sites(count: int) -> tuple[FloatArray, IntArray, BoolArray]:
        if count == 0:
            return (np.zeros((0, 3)), *_visible(lay, np.zeros((0, 3)), R_true, f, pp))
        xs: list[FloatArray] = []
        cs: list[IntArray] = []
        ms: list[BoolArray] = []
        got = 0
        x0, x1, y0, y1 = lay.extent
        for _ in range(50):
            if got >= count:
                break
            XY = crng.uniform([x0, y0], [x1, y1], (4 * count + 8, 2))
            Xc = np.column_stack([XY, terrain.height(x=XY[:, 0], y=XY[:, 1])])
            cand, seen = _visible(lay, Xc, R_true, f, pp)
            good = seen.sum(axis=1) >= 2
            xs.append(Xc[good])
            cs.append(cand[good])
            ms.append(seen[good])
            got += int(good.sum())
        if got < count:
            raise TooFewPoints(f"could not place {count} points seen by 2 images")
        return (
            np.concatenate(xs)[:count],
            np.concatenate(cs)[:count],
            np.concatenate(ms)[:count],
        )

    if isinstance(control, int | np.integer):
        if int(control) < 0:
            raise ShapeMismatch(f"control: count must be >= 0, got {control}")
        X_ctl, cand_ctl, sel_ctl = random_sites(int(control))
    else:
        if control not in ("none", "corners", "corners+edges", "line"):
            raise ShapeMismatch(
                "control: expected 'none', 'corners', 'corners+edges', 'line' or a count, "
                f"got {control!r}"
            )
        if n_images is not None and k < k_full and control != "none":
            raise ShapeMismatch("control: a perimeter layout needs full strips (n_images unset)")
        XY = _control_sites(lay, control, float(control_spacing_bases))
        X_ctl = np.column_stack([XY, terrain.height(x=XY[:, 0], y=XY[:, 1])])
        cand_ctl, sel_ctl = _visible(lay, X_ctl, R_true, f, pp)
        few = sel_ctl.sum(axis=1) < 2
        if np.any(few):
            i = int(np.flatnonzero(few)[0])
            raise TooFewPoints(
                f"control: layout point {i} at {XY[i].round(1).tolist()} is seen by fewer than "
                "2 images (block too small for this layout)"
            )
    if int(check_points) < 0:
        raise ShapeMismatch(f"check_points: must be >= 0, got {check_points}")
    X_chk, cand_chk, sel_chk = random_sites(int(check_points))
    if int(strip_end_control) < 0:
        raise ShapeMismatch(f"strip_end_control: must be >= 0, got {strip_end_control}")
    if int(strip_end_control):
        if not n_end:
            raise ShapeMismatch("strip_end_control: needs strip_end_images")
        end = lay.grid[0, :n_end]
        x_end = lay.position[end, 0]
        y_end = lay.position[end, 1]
        xs_: list[FloatArray] = []
        for _ in range(50):
            XY = crng.uniform(
                [x_end.min() - lay.bound[0], y_end.min() - lay.bound[1]],
                [x_end.max() + lay.bound[0], y_end.max() + lay.bound[1]],
                (200, 2),
            )
            Xc = np.column_stack([XY, terrain.height(x=XY[:, 0], y=XY[:, 1])])
            cand, seen = _visible(lay, Xc, R_true, f, pp)
            in_end = np.isin(cand, end) & seen
            good = (in_end.sum(axis=1) >= 2) & ~(seen & ~np.isin(cand, end)).any(axis=1)
            xs_.append(Xc[good])
            if sum(len(x) for x in xs_) >= int(strip_end_control):
                break
        X_end = np.concatenate(xs_)[: int(strip_end_control)]
        if len(X_end) < int(strip_end_control):
            raise TooFewPoints(
                f"strip_end_control: could not place {strip_end_control} points seen by 2 "
                "images of the strip end and no other"
            )
        cand_end, sel_end = _visible(lay, X_end, R_true, f, pp)
        X_ctl = np.concatenate([X_ctl, X_end])
        cand_ctl = np.concatenate([cand_ctl, cand_end])  # one candidate width per layout
        sel_ctl = np.concatenate([sel_ctl, sel_end])

    n_tie, n_ctl, n_chk = X_tie.shape[0], X_ctl.shape[0], X_chk.shape[0]
    X_true = np.concatenate([X_tie, X_ctl, X_chk])
    cand_all = np.concatenate([cand_tie, cand_ctl, cand_chk])
    sel_all = np.concatenate([sel_tie, sel_ctl, sel_chk])
    n = X_true.shape[0]
    role = np.concatenate(
        [
            np.full(n_tie, PointRole.TIE),
            np.full(n_ctl, PointRole.CONTROL),
            np.full(n_chk, PointRole.CHECK),
        ]
    ).astype(np.int64)

    # ---- observations, ordered by point then by image.
    p_idx, c_pos = np.nonzero(sel_all)
    i_idx = cand_all[p_idx, c_pos]
    order = np.lexsort((i_idx, p_idx))
    p_idx, i_idx = p_idx[order].astype(np.int64), i_idx[order].astype(np.int64)
    xy_true = project(
        object_xyz=X_true[p_idx],
        position=lay.position[i_idx],
        rotation=R_true[i_idx],
        focal_mm=f,
        principal_point_mm=pp,
    )
    per_image = np.bincount(i_idx, minlength=k)
    if per_image.min() < 6:
        i = int(np.argmin(per_image))
        raise TooFewPoints(f"image {i}: only {int(per_image[i])} observations")

    nrng = streams[_S_NOISE]
    noise = nrng.normal(0.0, sigma_img, xy_true.shape)
    obs = xy_true + (noise if image_noise else 0.0)

    # ---- control coordinates.
    comps = [control_components] if isinstance(control_components, str) else control_components
    comps = list(comps)
    if not comps or any(c not in _COMPONENTS for c in comps):
        raise ShapeMismatch(
            f"control_components: expected 'xyz', 'xy', 'z' or a sequence, got {comps!r}"
        )
    given = np.array([_COMPONENTS[comps[i % len(comps)]] for i in range(n_ctl)], dtype=bool)
    given = given.reshape(n_ctl, 3)
    csig = _three("control_sigma_m", control_sigma_m)
    if np.any(csig <= 0):
        raise ShapeMismatch("control_sigma_m: must be > 0")
    ctl_noise = nrng.normal(0.0, 1.0, (n_ctl, 3)) * csig
    ctl_xyz = X_ctl + (ctl_noise if control_noise else 0.0)
    control_xyz = np.zeros((n, 3))
    control_sigma = np.full((n, 3), np.inf)
    control_xyz[n_tie : n_tie + n_ctl] = np.where(given, ctl_xyz, 0.0)
    control_sigma[n_tie : n_tie + n_ctl] = np.where(given, csig, np.inf)
    control_xyz[n_tie + n_ctl :] = X_chk

    # ---- GNSS and IMU.
    gnss_kw: dict[str, FloatArray | IntArray] = {}
    if gnss_sigma_m is not None:
        gs = _three("gnss_sigma_m", gnss_sigma_m)
        g_noise = nrng.normal(0.0, 1.0, (k, 3)) * gs
        gnss_kw = dict(
            gnss_image=np.arange(k),
            gnss_xyz=lay.position + (g_noise if exterior_noise else 0.0),
            gnss_sigma_m=np.broadcast_to(gs, (k, 3)),
        )
    imu_kw: dict[str, FloatArray | IntArray] = {}
    if imu_sigma_deg is not None:
        a_s = np.deg2rad(_three("imu_sigma_deg", imu_sigma_deg))
        a_noise = nrng.normal(0.0, 1.0, (k, 3)) * a_s
        imu_kw = dict(
            imu_image=np.arange(k),
            imu_angles=lay.angles + (a_noise if exterior_noise else 0.0),
            imu_sigma_rad=np.broadcast_to(a_s, (k, 3)),
        )

    # ---- blunders (their own stream: switching them on changes nothing else).
    brng = streams[_S_BLUNDER]
    n_blunder = int(image_blunders)
    blunder_obs = np.zeros(0, dtype=np.int64)
    blunder_mm = np.zeros((0, 2))
    if n_blunder:
        counts = np.bincount(p_idx, minlength=n)
        first_obs = np.searchsorted(p_idx, np.arange(n))
        eligible = np.flatnonzero((role == PointRole.TIE) & (counts >= 3))
        if n_blunder > eligible.size:
            raise ShapeMismatch(f"image_blunders: at most {eligible.size} possible")
        pts = brng.choice(eligible, n_blunder, replace=False)
        blunder_obs = np.sort(first_obs[pts] + brng.integers(0, counts[pts]))
        axis = brng.integers(0, 2, n_blunder)
        sign = brng.choice([-1.0, 1.0], n_blunder)
        blunder_mm = np.zeros((n_blunder, 2))
        blunder_mm[np.arange(n_blunder), axis] = sign * float(image_blunder_sigmas) * sigma_img
        obs[blunder_obs] += blunder_mm
    n_cb = int(control_blunders)
    cb_point = np.zeros(0, dtype=np.int64)
    cb_m = np.zeros((0, 3))
    if n_cb:
        if n_cb > n_ctl:
            raise ShapeMismatch(f"control_blunders: only {n_ctl} control points")
        local = np.sort(brng.choice(n_ctl, n_cb, replace=False))
        direction = brng.normal(0.0, 1.0, (n_cb, 3)) * given[local]
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        cb_m = direction * float(control_blunder_m)
        cb_point = local + n_tie
        control_xyz[cb_point] += cb_m

    # ---- start values.
    irng = streams[_S_INITIAL]
    C0 = lay.position + irng.normal(0.0, 1.0, (k, 3)) * float(initial_position_sigma_m)
    A0 = lay.angles + irng.normal(0.0, 1.0, (k, 3)) * np.deg2rad(initial_angle_sigma_deg)
    X0 = X_true + irng.normal(0.0, 1.0, (n, 3)) * float(initial_point_sigma_m)
    if initial_points == "intersect":
        from service.photogrammetry.intersection import intersect

        X0 = np.array(
            intersect(
                image_mm=obs,
                point_index=p_idx,
                image_index=i_idx,
                position=C0,
                rotation=rotation_matrix(A0[:, 0], A0[:, 1], A0[:, 2]),
                focal_mm=f,
                principal_point_mm=pp,
            ).points
        )
    elif initial_points != "perturb":
        raise ShapeMismatch(
            f"initial_points: expected 'perturb' or 'intersect', got {initial_points!r}"
        )

    strip_no = lay.strip
    pos_in_strip = np.arange(k) - np.searchsorted(strip_no, strip_no)
    image_names = tuple(f"S{s:02d}_{j:03d}" for s, j in zip(strip_no, pos_in_strip, strict=True))
    prefix = {PointRole.TIE: "T", PointRole.CONTROL: "C", PointRole.CHECK: "K"}
    point_names = tuple(f"{prefix[PointRole(r)]}{j}" for j, r in enumerate(role))
    problem = problem_from_arrays(
        image_camera=np.zeros(k, dtype=np.int64),
        position=C0,
        angles=A0,
        focal_mm=[f],
        principal_point_mm=[pp],
        points=X0,
        point_role=role,
        obs_image=i_idx,
        obs_point=p_idx,
        obs_mm=obs,
        obs_sigma_mm=sigma_img,
        control_xyz=control_xyz,
        control_sigma_m=control_sigma,
        image_names=image_names,
        point_names=point_names,
        **gnss_kw,
        **imu_kw,
    )
    return SyntheticBlock(
        problem=problem,
        true_position=readonly(lay.position),
        true_angles=readonly(lay.angles),
        true_points=readonly(X_true),
        true_image_mm=readonly(xy_true),
        strip=_ro_int(strip_no),
        gsd_m=pix * H / f,
        pixel_mm=pix,
        flying_height_m=H,
        base_m=float(lay.base),
        strip_spacing_m=float(lay.spacing),
        footprint_m=readonly(lay.footprint),
        terrain=terrain,
        blunder_obs=_ro_int(blunder_obs),
        blunder_mm=readonly(blunder_mm),
        control_blunder_point=_ro_int(cb_point),
        control_blunder_m=readonly(cb_m),
    )


def large_block(
    *,
    n_images: int,
    points_per_image: int = 150,
    track_length: int | tuple[int, int] | None = (3, 4),
    rng_seed: int = 0,
    image_sigma_mm: float = 0.003,
    image_noise: bool = True,
    initial_position_sigma_m: float = 2.0,
    initial_angle_sigma_deg: float = 0.2,
    initial_point_sigma_m: float = 2.0,
    initial_points: Literal["perturb", "intersect"] = "perturb",
) -> SyntheticBlock:
    """A large tie-point-only block for benchmarks (fixed film camera, 60/30 % overlap).

    ``n_images`` images in about ``sqrt(n_images / 2)`` strips (the last strip may be
    shorter), 152 mm camera, 230 mm format, flying height 1500 m over 100 m of relief, 1.5 deg
    tilts, no control, no check points; ``points_per_image`` tie point observations per image
    with tracks of ``track_length`` images. Same generator as :func:`simulate_block`.
    """
    k = int(n_images)
    if k < 2:
        raise ShapeMismatch(f"n_images: must be >= 2, got {n_images}")
    strips = max(1, round(np.sqrt(k / 2.0)))
    per_strip = int(np.ceil(k / strips))
    if per_strip < 2:
        strips, per_strip = 1, k
    return simulate_block(
        rng_seed=rng_seed,
        strips=strips,
        images_per_strip=per_strip,
        n_images=k,
        tie_points_per_image=points_per_image,
        track_length=track_length,
        image_sigma_mm=image_sigma_mm,
        image_noise=image_noise,
        control="none",
        initial_position_sigma_m=initial_position_sigma_m,
        initial_angle_sigma_deg=initial_angle_sigma_deg,
        initial_point_sigma_m=initial_point_sigma_m,
        initial_points=initial_points,
    )
