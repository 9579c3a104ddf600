"""Render synthetic aerial images of a textured terrain, with known geometry.

Every pixel is traced backwards (the inverse of the observation model, CONVENTIONS.md):

1. pixel (col, row) -> ideal image coordinates (mm) by the image's
   :class:`~service.photogrammetry.interior.InteriorOrientation` (film: the scan's 2D
   transform, then the camera's distortion correction ``to_ideal``; digital:
   ``x' = (col - w/2) p``, ``y' = (h/2 - row) p``); pixel centres at ``(j + 0.5, i + 0.5)``
   (the top-left pixel's centre is (0.5, 0.5));
2. ideal image point -> object-space ray ``R (x' - x0, y' - y0, -f)``
   (:func:`service.photogrammetry.collinearity.image_rays`);
3. ray -> terrain: the height of the intersection by the fixed-point iteration
   ``Z <- h(X(Z), Y(Z))`` with ``(X, Y)(Z) = C + (Z - Z0) d_xy / d_z`` (the iterative
   intersection of a ray with a DTM of monoplotting and orthophoto production, Kraus,
   "Photogrammetry", vol. 1, sec. 6.2), vectorised over all pixels. It starts from a cubic
   spline of the converged heights on a coarse pixel grid, so one terrain evaluation per pixel
   usually proves convergence (``|h(X(Z0)) - Z0| <= tol``); pixels that do not pass go on
   iterating;
4. ground point -> grey value of a :class:`Texture` (optionally ``s x s`` sub-samples per
   pixel, placed by the local Jacobian of the pixel -> ground map; with the blur of step 5 the
   pixel centre alone already matches SIFT features between images to 0.2 px RMS, the same as
   2 x 2 sub-samples, so the default is 1);
5. film scans: the dark border outside the format, the data strip and the fiducial marks come
   from :func:`.scan.render_film_scan` through the same scan transform; then a mild
   Gaussian blur (optics), Gaussian noise, rounding to uint8.

The result is consistent with the forward model by construction: a ground point's
collinearity projection (:func:`service.photogrammetry.collinearity.project`), taken to pixels by
``InteriorOrientation.ideal_mm_to_pixel``, lands where the image shows that ground point.

:class:`GroundTexture` is a deterministic, unbounded, procedural ground texture: lattice value
noise (Perlin, "An image synthesizer", SIGGRAPH 1985; Ebert et al., "Texturing and Modeling",
3rd ed., ch. 2) of octaves of 2, 4, ... 128 raster cells (1 to 64 GSD on the default raster of
half the GSD), each interpolated by the cubic B-spline (Unser, "Splines: a perfect fit for
signal and image processing", IEEE SPM 16(6), 1999), plus field parcels, roads, bushes (dark
Gaussian blobs) and optional white targets with a dark ring. Lattice values are a hash (the
splitmix64 finaliser; Steele, Lea & Flood, "Fast splittable pseudorandom number generators",
OOPSLA 2014) of the seed and the node index, so any part of the texture can be computed on its
own and always agrees with the rest: the raster is built in tiles of 513 x 513 nodes on demand
(an LRU cache of 160 tiles, about 170 MB) and sampled bilinearly, and memory stays bounded
whatever the block size.

Cost (2 cores, numpy): a 2000 x 2000 film scan takes about 2 s once the texture tiles it sees
are built, 3 s in a strip of 60 % overlap, 4.5 s for the first image of a block; one terrain
evaluation, the distortion correction and the texture lookup per pixel dominate.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import RectBivariateSpline
from scipy.ndimage import gaussian_filter

from service.photogrammetry._validate import FloatArray, as_float_array, as_points, positive_scalar
from service.photogrammetry.collinearity import image_rays
from service.photogrammetry.errors import DegenerateConfiguration, NoConvergence, ShapeMismatch
from service.photogrammetry.fiducials import FiducialMark
from service.photogrammetry.interior import InteriorOrientation

from .scan import render_film_scan
from .simulate import Terrain

__all__ = [
    "FilmFrame",
    "GroundTexture",
    "Texture",
    "ground_texture",
    "render_image",
    "terrain_intersection",
]

F32 = NDArray[np.float32]
IntArray = NDArray[np.int64]
U64 = NDArray[np.uint64]

#: Radius of the uniform surround of a fiducial mark in :func:`.scan.render_film_scan`
#: (``1.6 d + 0.5`` mm for a mark of diameter ``d``): the scan's pixels there are kept.
_SURROUND_DIAMETERS, _SURROUND_MM = 1.6, 0.5
_TILE = 512  # texture tile: (_TILE + 1)^2 nodes, the last row/column shared with the neighbour
_MAX_ITER = 60


# ============================================================================ texture


class Texture(Protocol):
    """A grey-value function on the ground: ``sample(x=, y=)`` -> 8-bit DN (float32).

    ``x, y`` are object coordinates (m) of any (equal) shape; the result has that shape.
    """

    def sample(self, *, x: FloatArray, y: FloatArray) -> F32:
        """Grey values (0..255) at ground points ``x, y``."""
        ...


_M_A = np.uint64(0x9E3779B97F4A7C15)
_M_B = np.uint64(0xD6E8FEB86659FD93)
_M_1 = np.uint64(0xBF58476D1CE4E5B9)
_M_2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))


def _mix(h: U64) -> U64:
    """The splitmix64 finaliser (Steele, Lea & Flood 2014), elementwise, modulo 2^64."""
    h = h ^ (h >> _S30)
    h = h * _M_1
    h = h ^ (h >> _S27)
    h = h * _M_2
    out: U64 = h ^ (h >> _S31)
    return out


def _hash01(key: int, i: ArrayLike, j: ArrayLike) -> FloatArray:
    """Uniform deviates in [0, 1) that depend only on ``(key, i, j)`` (integer arrays)."""
    ii = np.atleast_1d(np.asarray(i, dtype=np.int64)).astype(np.uint64)
    jj = np.atleast_1d(np.asarray(j, dtype=np.int64)).astype(np.uint64)
    k = np.uint64(key & 0xFFFFFFFFFFFFFFFF)
    h = _mix(_mix(ii * _M_A + k) ^ (jj * _M_B))
    out: FloatArray = (h >> _S11).astype(np.float64) * 2.0**-53
    return out


def _key(seed: int, part: int, level: int = 0) -> int:
    return (int(seed) * 1_000_003 + part * 7919 + level * 104_729) & 0xFFFFFFFFFFFFFFFF


def _bspline_taps(n0: int, count: int, spacing: int) -> tuple[IntArray, F32, int, int]:
    """Cubic B-spline taps of fine nodes ``n0 .. n0 + count - 1`` on a lattice of ``spacing``
    fine cells (Unser 1999, eq. 4): lattice indices ``(4, count)`` relative to the first lattice
    node used, their weights ``(4, count)``, that first node and the number of nodes used."""
    idx = np.arange(n0, n0 + count, dtype=np.int64)
    a = np.floor_divide(idx, spacing)
    f = ((idx - a * spacing) / spacing).astype(np.float32)
    first = int(a[0]) - 1
    f2, f3 = f * f, f * f * f
    w = np.stack(
        [
            (1.0 - f) ** 3 / 6.0,
            (3.0 * f3 - 6.0 * f2 + 4.0) / 6.0,
            (-3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0) / 6.0,
            f3 / 6.0,
        ]
    ).astype(np.float32)
    taps = (a - first)[None, :] + np.arange(-1, 3)[:, None]
    return taps, w, first, int(a[-1]) + 2 - first + 1


def _octave(key: int, i0: int, j0: int, n: int, spacing: int) -> F32:
    """One value-noise octave on the ``n x n`` fine nodes from ``(i0, j0)``: lattice values
    ``2 u - 1`` (``u`` = hash of the node) interpolated by the separable cubic B-spline."""
    ty, wy, a0, ma = _bspline_taps(i0, n, spacing)
    tx, wx, b0, mb = _bspline_taps(j0, n, spacing)
    ia, jb = np.meshgrid(np.arange(a0, a0 + ma), np.arange(b0, b0 + mb), indexing="ij")
    V = (2.0 * _hash01(key, ia, jb) - 1.0).astype(np.float32)
    cols = V[:, tx[0]] * wx[0][None, :]  # along x on the (small) lattice rows first,
    for o in range(1, 4):
        cols += V[:, tx[o]] * wx[o][None, :]
    out: F32 = wy[0][:, None] * cols[ty[0]]  # then along y, gathering whole rows
    for o in range(1, 4):
        out += wy[o][:, None] * cols[ty[o]]
    return out


@dataclass(frozen=True)
class GroundTexture:
    """A deterministic procedural ground texture (module text); build with :func:`ground_texture`.

    The raster has nodes at ``(origin_x + j cell_m, origin_y + i cell_m)`` for all integers
    ``i, j``; grey values between nodes are bilinear. All fields are plain numbers or tuples, so
    that the texture is hashable (it keys the tile cache).

    Attributes
    ----------
    seed : int
    origin_m : (x, y)
        Object coordinates of node (0, 0) (m).
    cell_m : float
        Node spacing (m), typically half the ground sampling distance.
    octave_weights : tuple of float
        Amplitude of the value-noise octave of ``2**k`` cells, k = 0, 1, ...
    noise_dn : float
        Standard deviation of the summed value noise (8-bit DN) in a parcel of gain 1.
    field_m : float
        Width of the field strips (m); parcel lengths vary from 0.6 to 2 times it.
    field_dn : float
        Parcel brightness offsets are uniform in ``[-field_dn, field_dn]``.
    field_angle_rad : float
        Direction of the field strips.
    road_m, road_dn : float
        Road width (m) and brightness offset.
    bush_cell_m, bush_radius_m, bush_dn, bush_fraction : float
        Bushes: at most one per square cell of ``bush_cell_m``, present with probability
        ``bush_fraction``, a Gaussian dome of radius up to ``bush_radius_m`` and depth
        ``bush_dn`` (dark).
    targets_xy : tuple of (x, y)
        Centres of targets (m): a white disc of ``target_radius_m`` with a dark ring out to
        twice that radius.
    target_radius_m : float
    """

    seed: int
    origin_m: tuple[float, float]
    cell_m: float
    octave_weights: tuple[float, ...] = (0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.8, 0.6)
    noise_dn: float = 30.0
    field_m: float = 150.0
    field_dn: float = 30.0
    field_angle_rad: float = 0.3
    road_m: float = 5.0
    road_dn: float = 60.0
    bush_cell_m: float = 10.0
    bush_radius_m: float = 2.5
    bush_dn: float = 70.0
    bush_fraction: float = 0.35
    targets_xy: tuple[tuple[float, float], ...] = ()
    target_radius_m: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "cell_m",
            "noise_dn",
            "field_m",
            "road_m",
            "bush_cell_m",
            "bush_radius_m",
            "target_radius_m",
        ):
            object.__setattr__(self, name, positive_scalar(name, getattr(self, name)))
        ow = as_float_array("octave_weights", self.octave_weights)
        if ow.ndim != 1 or ow.size == 0 or np.any(ow < 0) or not np.any(ow > 0):
            raise ShapeMismatch("octave_weights: expected non-negative weights, not all zero")
        object.__setattr__(self, "octave_weights", tuple(float(v) for v in ow))
        o = as_float_array("origin_m", self.origin_m)
        if o.shape != (2,):
            raise ShapeMismatch(f"origin_m: expected (x, y), got shape {o.shape}")
        object.__setattr__(self, "origin_m", (float(o[0]), float(o[1])))
        t = as_points(
            "targets_xy", np.reshape(np.asarray(self.targets_xy, dtype=float), (-1, 2)), 2
        )
        object.__setattr__(self, "targets_xy", tuple((float(a), float(b)) for a, b in t))
        if not 0.0 <= float(self.bush_fraction) <= 1.0:
            raise ShapeMismatch(f"bush_fraction: must be in [0, 1], got {self.bush_fraction}")
        if self.bush_radius_m * 2.0 >= self.bush_cell_m:
            raise ShapeMismatch("bush_radius_m: must be below half of bush_cell_m")

    # ------------------------------------------------------------------ tiles

    def tile(self, ti: int, tj: int) -> F32:
        """Node values of tile ``(ti, tj)``: rows ``ti*512 .. ti*512+512``, same for columns
        (``513 x 513``, float32, read-only; cached)."""
        return _tile(self, int(ti), int(tj))

    def _build_tile(self, ti: int, tj: int) -> F32:
        n = _TILE + 1
        i0, j0 = ti * _TILE, tj * _TILE
        # value noise: separable B-spline interpolation of each octave's lattice
        noise = np.zeros((n, n), dtype=np.float32)
        weights = np.asarray(self.octave_weights)
        for k, w in enumerate(weights):  # a loop over the octaves
            if w > 0:
                noise += np.float32(w) * _octave(_key(self.seed, 1, k), i0, j0, n, 2**k)
        # the B-spline of uniform[-1, 1] deviates has a standard deviation of about 0.28
        noise *= np.float32(self.noise_dn / (0.28 * float(np.sqrt(np.sum(weights**2)))))
        x1 = self.origin_m[0] + np.arange(j0, j0 + n) * self.cell_m  # node columns
        y1 = self.origin_m[1] + np.arange(i0, i0 + n) * self.cell_m  # node rows
        # fields: strips across u, parcels along v, roads on some parcel edges. Hashes are
        # taken on the small grids of strip / parcel / bush-cell indices present in the tile.
        c, s = math.cos(self.field_angle_rad), math.sin(self.field_angle_rad)
        L = self.field_m
        u = (x1 * (c / L))[None, :] + (y1 * (s / L))[:, None]  # in strip widths
        v = (y1 * c)[:, None] - (x1 * s)[None, :]
        strip = np.floor(u).astype(np.int64)
        s0 = int(strip.min())
        srange = np.arange(s0, int(strip.max()) + 1)
        zero = np.zeros_like(srange)
        ks = strip - s0
        h_len = L * (0.6 + 1.4 * _hash01(_key(self.seed, 2), srange, zero))
        inv_len = (1.0 / h_len)[ks]
        offset = v * inv_len + _hash01(_key(self.seed, 3), srange, zero)[ks]  # in parcel lengths
        parcel = np.floor(offset).astype(np.int64)
        p0 = int(parcel.min())
        si, pj = np.meshgrid(srange, np.arange(p0, int(parcel.max()) + 1), indexing="ij")
        kp = ks * si.shape[1] + (parcel - p0)  # flat index into the (strip, parcel) grid
        main_road = _hash01(_key(self.seed, 6), srange, zero) < 0.4
        cross_road = _hash01(_key(self.seed, 7), si, pj) < 0.25
        road = ((u - strip) < self.road_m / L) & main_road[ks]
        road |= ((offset - parcel) * h_len[ks] < self.road_m) & cross_road.ravel()[kp]
        look = np.stack(
            [
                self.field_dn * (2.0 * _hash01(_key(self.seed, 4), si, pj) - 1.0),  # brightness
                0.45 + 0.55 * _hash01(_key(self.seed, 5), si, pj),  # texture gain
            ]
        ).astype(np.float32)
        looks = look.reshape(2, -1)[:, kp]
        bright = np.where(road, np.float32(self.road_dn), looks[0])
        gain = np.where(road, np.float32(0.25), looks[1])
        val = np.float32(128.0) + bright + noise * gain
        # bushes: one Gaussian dome per cell at most, wholly inside its cell
        S, rmax = self.bush_cell_m, self.bush_radius_m
        ci, cj = np.floor(y1 / S).astype(np.int64), np.floor(x1 / S).astype(np.int64)
        gi, gj = np.meshgrid(
            np.arange(int(ci[0]), int(ci[-1]) + 1),
            np.arange(int(cj[0]), int(cj[-1]) + 1),
            indexing="ij",
        )
        kb = (ci - ci[0])[:, None] * gi.shape[1] + (cj - cj[0])[None, :]  # flat bush-cell index
        rad = rmax * (0.4 + 0.6 * _hash01(_key(self.seed, 9), gi, gj))
        span = S - 2.0 * rad
        bx = gj * S + rad + span * _hash01(_key(self.seed, 10), gi, gj)
        by = gi * S + rad + span * _hash01(_key(self.seed, 11), gi, gj)
        present = _hash01(_key(self.seed, 8), gi, gj) < self.bush_fraction
        # exp(-4 d^2 / r^2) as exp2(-(a dx)^2 - (a dy)^2), a = 2 sqrt(log2 e) / r; absent: a = 0
        scale = np.where(present, 2.0 * np.sqrt(np.log2(np.e)) / rad, 0.0)
        cell = np.stack([scale, bx, by]).reshape(3, -1)[:, kb]
        sb = cell[0].astype(np.float32)
        dx = (x1[None, :] - cell[1]).astype(np.float32) * sb
        dy = (y1[:, None] - cell[2]).astype(np.float32) * sb
        dome = np.exp2(-(dx * dx + dy * dy))
        val -= np.where(sb > 0, np.float32(self.bush_dn) * dome, np.float32(0.0))
        np.clip(val, 8.0, 247.0, out=val)
        # targets: white disc with a dark ring, a one-cell linear ramp at each edge
        if self.targets_xy:
            X, Y = np.meshgrid(x1, y1)
            T = np.asarray(self.targets_xy)
            r = self.target_radius_m
            x_lo, y_lo = float(X[0, 0]), float(Y[0, 0])
            x_hi, y_hi = float(X[0, -1]), float(Y[-1, 0])
            near = (
                (T[:, 0] > x_lo - 2.5 * r)
                & (T[:, 0] < x_hi + 2.5 * r)
                & (T[:, 1] > y_lo - 2.5 * r)
                & (T[:, 1] < y_hi + 2.5 * r)
            )
            for tx, ty in T[near]:  # a loop over the few targets that touch this tile
                d = np.hypot(X - tx, Y - ty)
                ring = np.clip((2.0 * r - d) / self.cell_m + 0.5, 0.0, 1.0)
                disc = np.clip((r - d) / self.cell_m + 0.5, 0.0, 1.0)
                val += (ring * (25.0 - val)).astype(np.float32)
                val += (disc * (240.0 - val)).astype(np.float32)
        out: F32 = val.astype(np.float32, copy=False)
        out.flags.writeable = False
        return out

    # ------------------------------------------------------------------ sampling

    def sample(self, *, x: FloatArray, y: FloatArray) -> F32:
        """Bilinear interpolation of the node values at ground points ``x, y`` (m).

        Raises
        ------
        NonFiniteInput
            NaN or inf in ``x`` or ``y``.
        """
        X, Y = np.broadcast_arrays(as_float_array("x", x), as_float_array("y", y))
        if X.size == 0:
            return np.zeros(X.shape, dtype=np.float32)
        u = (X.ravel() - self.origin_m[0]) / self.cell_m
        v = (Y.ravel() - self.origin_m[1]) / self.cell_m
        fu, fv = np.floor(u), np.floor(v)
        ix, iy = fu.astype(np.int64), fv.astype(np.int64)
        wx, wy = (u - fu).astype(np.float32), (v - fv).astype(np.float32)
        ti, tj = np.floor_divide(iy, _TILE), np.floor_divide(ix, _TILE)
        ti0, tj0 = int(ti.min()), int(tj.min())
        need = np.zeros((int(ti.max()) - ti0 + 1, int(tj.max()) - tj0 + 1), dtype=bool)
        need[ti - ti0, tj - tj0] = True
        ids = np.full(need.shape, -1, dtype=np.int64)
        ids[need] = np.arange(int(need.sum()))
        stack = np.stack(
            [self.tile(ti0 + int(a), tj0 + int(b)) for a, b in np.argwhere(need)]
        ).reshape(-1)
        n = _TILE + 1
        flat = ids[ti - ti0, tj - tj0] * (n * n) + (iy - ti * _TILE) * n + (ix - tj * _TILE)
        v00, v01 = stack[flat], stack[flat + 1]
        v10, v11 = stack[flat + n], stack[flat + n + 1]
        top = v00 + wx * (v01 - v00)
        bottom = v10 + wx * (v11 - v10)
        out: F32 = (top + wy * (bottom - top)).reshape(X.shape)
        return out


@functools.lru_cache(maxsize=160)
def _tile(texture: GroundTexture, ti: int, tj: int) -> F32:
    return texture._build_tile(ti, tj)


def ground_texture(
    *,
    seed: int,
    gsd_m: float,
    origin_m: tuple[float, float] = (0.0, 0.0),
    cell_fraction: float = 0.5,
    targets_xy: ArrayLike | None = None,
    target_radius_gsd: float = 2.5,
    **options: Any,
) -> GroundTexture:
    """A :class:`GroundTexture` scaled to a ground sampling distance.

    Raster cells of ``cell_fraction * gsd_m``; one bush cell per 10 x 10 GSD (dome radius up to
    4 GSD, a 1/e half-width of 0.35-0.7 of that), so that blob-like features exist at the
    scale of a few pixels; fields (strips of at least 150 m), roads (3 GSD, at least 4 m) and
    the octaves up to 128 cells (64 GSD) give the larger scales; targets of
    ``target_radius_gsd`` at ``targets_xy``. ``options`` override any other
    :class:`GroundTexture` field.
    """
    g = positive_scalar("gsd_m", gsd_m)
    frac = positive_scalar("cell_fraction", cell_fraction)
    targets = () if targets_xy is None else as_points("targets_xy", targets_xy, 2)
    params: dict[str, Any] = {
        "bush_cell_m": 10.0 * g,
        "bush_radius_m": 4.0 * g,
        "road_m": max(3.0 * g, 4.0),
        "field_m": max(150.0, 120.0 * g),
        "field_angle_rad": float(np.random.default_rng(int(seed)).uniform(0.0, np.pi)),
    }
    params.update(options)
    return GroundTexture(
        seed=int(seed),
        origin_m=(float(origin_m[0]), float(origin_m[1])),
        cell_m=frac * g,
        targets_xy=tuple((float(a), float(b)) for a, b in np.reshape(targets, (-1, 2))),
        target_radius_m=positive_scalar("target_radius_gsd", target_radius_gsd) * g,
        **params,
    )


# ============================================================================ geometry


def _camera(
    position: ArrayLike, rotation: ArrayLike, focal_mm: float
) -> tuple[FloatArray, FloatArray, float]:
    C = as_float_array("position", position).reshape(-1)
    if C.shape != (3,):
        raise ShapeMismatch(f"position: expected (3,), got {np.shape(position)}")
    R = as_float_array("rotation", rotation)
    if R.shape != (3, 3):
        raise ShapeMismatch(f"rotation: expected (3, 3), got {R.shape}")
    return C, R, positive_scalar("focal_mm", focal_mm)


def _rays(pixels: FloatArray, interior: InteriorOrientation, R: FloatArray, f: float) -> FloatArray:
    ideal = interior.pixel_to_ideal_mm(pixels)
    d = image_rays(
        image_mm=ideal, rotation=R, focal_mm=f, principal_point_mm=interior.principal_point_mm
    )
    up = d[:, 2] >= -1e-9
    if np.any(up):
        i = int(np.flatnonzero(up)[0])
        raise DegenerateConfiguration(
            f"pixels: the ray of pixel {pixels[i].tolist()} does not point down to the terrain"
        )
    return d


def _iterate_heights(
    C: FloatArray,
    d: FloatArray,
    Z: FloatArray,
    terrain: Terrain,
    tol_m: float,
    pixels: FloatArray,
) -> FloatArray:
    """Fixed-point iteration ``Z <- h(C + (Z - Z0) d / d_z)`` until every step is <= tol_m;
    returns the last iterate (module text, step 3). Only unconverged rays are iterated."""
    Z = np.array(Z, dtype=np.float64, copy=True)
    todo = np.arange(Z.shape[0])
    step = np.zeros(0)
    for _ in range(_MAX_ITER):
        s = (Z[todo] - C[2]) / d[todo, 2]
        new = terrain.height(x=C[0] + s * d[todo, 0], y=C[1] + s * d[todo, 1])
        step = np.abs(new - Z[todo])
        Z[todo] = new
        keep = step > tol_m
        if not np.any(keep):
            return Z
        todo, step = todo[keep], step[keep]
    worst = int(todo[int(np.argmax(step))])
    raise NoConvergence(
        f"pixels: the terrain intersection of pixel {pixels[worst].tolist()} did not converge "
        f"to {tol_m} m in {_MAX_ITER} iterations (last step {float(step.max()):.3g} m)"
    )


def terrain_intersection(
    *,
    pixels: ArrayLike,
    interior: InteriorOrientation,
    focal_mm: float,
    position: ArrayLike,
    rotation: ArrayLike,
    terrain: Terrain,
    tol_m: float = 1e-4,
) -> FloatArray:
    """Object points (n, 3) where the rays of ``pixels`` (n, 2; col, row) meet the terrain.

    Steps 1-3 of the module text, started at the terrain's base height; the height is
    converged to ``tol_m`` (the last fixed-point step).

    Raises
    ------
    DegenerateConfiguration
        A ray that does not point downwards (named by its pixel).
    NoConvergence
        A ray whose height iteration does not converge (named by its pixel).
    """
    px = as_points("pixels", pixels, 2)
    C, R, f = _camera(position, rotation, focal_mm)
    tol = positive_scalar("tol_m", tol_m)
    d = _rays(px, interior, R, f)
    Z = _iterate_heights(C, d, np.full(px.shape[0], float(terrain.base)), terrain, tol, px)
    s = (Z - C[2]) / d[:, 2]
    return np.column_stack([C[0] + s * d[:, 0], C[1] + s * d[:, 1], Z])


# ============================================================================ rendering


@dataclass(frozen=True)
class FilmFrame:
    """What a film scan shows besides the terrain (drawn by
    :func:`.scan.render_film_scan`).

    Attributes
    ----------
    fiducials_mm : mapping id -> (x, y)
        Where the marks are drawn (the calibrated fiducial coordinates, mm).
    mark : FiducialMark
    polarity : {'dark', 'bright'}
        Dark marks on a bright round surround, or bright on dark.
    format_half_mm : float
        The exposed format is ``|x'|, |y'| <= format_half_mm``; outside it the film border.
    """

    fiducials_mm: Mapping[str, tuple[float, float]] = field(hash=False)
    mark: FiducialMark = field(default_factory=lambda: FiducialMark(kind="dot", diameter_mm=1.2))
    polarity: Literal["dark", "bright"] = "dark"
    format_half_mm: float = 115.0

    def __post_init__(self) -> None:
        fids = {str(k): v for k, v in self.fiducials_mm.items()}
        xy = as_points("fiducials_mm", cast(ArrayLike, list(fids.values())), 2, minimum=1)
        object.__setattr__(
            self,
            "fiducials_mm",
            {k: (float(a), float(b)) for k, (a, b) in zip(fids, xy, strict=True)},
        )
        if not isinstance(self.mark, FiducialMark):
            raise ShapeMismatch("mark: expected a FiducialMark")
        if self.polarity not in ("dark", "bright"):
            raise ShapeMismatch(f"polarity: expected 'dark' or 'bright', got {self.polarity!r}")
        positive_scalar("format_half_mm", self.format_half_mm)


def _grid(n: int, step: int) -> FloatArray:
    """Pixel-centre coordinates of a coarse grid along an axis of ``n`` pixels (both ends)."""
    g = np.arange(0, n, step, dtype=np.float64) + 0.5
    if g[-1] < n - 0.5:
        g = np.append(g, n - 0.5)
    return g


def render_image(
    *,
    shape: tuple[int, int],
    interior: InteriorOrientation,
    focal_mm: float,
    position: ArrayLike,
    rotation: ArrayLike,
    terrain: Terrain,
    texture: Texture,
    film: FilmFrame | None = None,
    blur_px: float = 0.5,
    noise_dn: float = 2.0,
    seed: int = 0,
    supersample: int = 1,
    band_rows: int = 128,
    grid_px: int = 16,
    tol_m: float = 1e-4,
) -> NDArray[np.uint8]:
    """Render one image (uint8, ``shape``) of ``terrain`` covered by ``texture``.

    Parameters
    ----------
    shape : (rows, cols)
    interior : InteriorOrientation
        Pixel -> ideal image mm of this image (film: the scan's transform and the camera's
        distortion; digital: the sensor formula), with the PPA ``(x0, y0)``.
    focal_mm : float
        Camera constant f.
    position, rotation : (3,), (3, 3)
        Projection centre and image-to-object rotation R (CONVENTIONS.md "Rotation") in the
        frame of ``terrain`` and ``texture``.
    terrain : Terrain
    texture : Texture
        E.g. :func:`ground_texture`.
    film : FilmFrame, optional
        Film scans: border, data strip and fiducial marks through ``interior.pixel_from_film``.
    blur_px : float
        Standard deviation of the Gaussian blur (px); 0 for none.
    noise_dn : float
        Standard deviation of the Gaussian pixel noise (DN), seeded by ``seed``.
    supersample : int
        ``s x s`` texture samples per pixel (anti-aliasing), 1 for the pixel centre only.
    band_rows : int
        Rows rendered at a time: the working memory is about ``band_rows * cols * 1 kB``.
    grid_px, tol_m
        Spacing of the coarse grid of the height start values (px) and the height tolerance (m).

    Returns
    -------
    uint8 array ``(rows, cols)``.

    Raises
    ------
    ShapeMismatch
        Bad sizes or options (named).
    DegenerateConfiguration, NoConvergence
        As :func:`terrain_intersection`.
    """
    rows, cols = (int(v) for v in shape)
    if rows < 2 or cols < 2:
        raise ShapeMismatch(f"shape: expected at least 2 x 2 pixels, got {shape}")
    C, R, f = _camera(position, rotation, focal_mm)
    tol = positive_scalar("tol_m", tol_m)
    ss = int(supersample)
    band = int(band_rows)
    step = int(grid_px)
    for name, v in (("supersample", ss), ("band_rows", band), ("grid_px", step)):
        if v < 1:
            raise ShapeMismatch(f"{name}: must be >= 1, got {v}")
    blur, sigma_dn = float(blur_px), float(noise_dn)
    if not blur >= 0:
        raise ShapeMismatch(f"blur_px: must be >= 0, got {blur_px}")
    if not sigma_dn >= 0:
        raise ShapeMismatch(f"noise_dn: must be >= 0, got {noise_dn}")
    if film is not None and interior.camera_kind != "film":
        raise ShapeMismatch("film: given for a digital camera's interior orientation")

    # Start heights: converged on a coarse grid of pixels, a bicubic spline in between.
    gr, gc = _grid(rows, step), _grid(cols, step)
    G = np.stack(np.meshgrid(gc, gr), axis=-1).reshape(-1, 2)
    dg = _rays(G, interior, R, f)
    Zg = _iterate_heights(C, dg, np.full(G.shape[0], float(terrain.base)), terrain, tol, G)
    spline = RectBivariateSpline(
        gr, gc, Zg.reshape(gr.size, gc.size), kx=min(3, gr.size - 1), ky=min(3, gc.size - 1)
    )
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    oc, orow = (o.ravel()[:, None, None] for o in np.meshgrid(sub, sub))
    cc = np.arange(cols, dtype=np.float64) + 0.5
    img = np.empty((rows, cols), dtype=np.float32)
    for r0 in range(0, rows, band):  # a loop over the bands, vectorised over their pixels
        r1 = min(rows, r0 + band)
        h0, h1 = max(0, r0 - 1), min(rows, r1 + 1)  # one halo row for the Jacobian
        rr = np.arange(h0, h1, dtype=np.float64) + 0.5
        px = np.stack(np.meshgrid(cc, rr), axis=-1).reshape(-1, 2)
        d = _rays(px, interior, R, f)
        Z = _iterate_heights(C, d, spline(rr, cc).ravel(), terrain, tol, px)
        s = (Z - C[2]) / d[:, 2]
        gx = (C[0] + s * d[:, 0]).reshape(rr.size, cols)
        gy = (C[1] + s * d[:, 1]).reshape(rr.size, cols)
        keep = slice(r0 - h0, r0 - h0 + (r1 - r0))
        if ss == 1:
            val = texture.sample(x=gx[keep], y=gy[keep])
        else:  # sub-samples by the local Jacobian of pixel -> ground, all in one lookup
            jx = (np.gradient(gx, axis=1)[keep], np.gradient(gx, axis=0)[keep])
            jy = (np.gradient(gy, axis=1)[keep], np.gradient(gy, axis=0)[keep])
            xs = gx[keep][None] + oc * jx[0][None] + orow * jx[1][None]
            ys = gy[keep][None] + oc * jy[0][None] + orow * jy[1][None]
            val = texture.sample(x=xs, y=ys).mean(axis=0, dtype=np.float32)
        if film is not None:
            val = _film_composite(val, film, interior, (rows, cols), r0, r1, seed)
        img[r0:r1] = val
    if blur > 0:
        img = gaussian_filter(img, blur, mode="nearest")
    if sigma_dn > 0:
        noise = np.random.default_rng(int(seed)).standard_normal((rows, cols), dtype=np.float32)
        img += np.float32(sigma_dn) * noise
    out: NDArray[np.uint8] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out


def _film_composite(
    val: F32,
    film: FilmFrame,
    interior: InteriorOrientation,
    shape: tuple[int, int],
    r0: int,
    r1: int,
    seed: int,
) -> F32:
    """Rows ``r0:r1`` of the terrain ``val`` with the scan's border, data strip and marks
    (:func:`.scan.render_film_scan`, noise-free) where the film shows them."""
    cols = shape[1]
    scan = render_film_scan(
        shape=shape,
        pixel_from_film=interior.pixel_from_film,
        fiducials_mm=film.fiducials_mm,
        mark=film.mark,
        polarity=film.polarity,
        window=(r0, r1, 0, cols),
        noise_dn=0.0,
        seed=seed,
        format_half_mm=film.format_half_mm,
    ).astype(np.float32)
    cc = np.arange(cols, dtype=np.float64) + 0.5
    rr = np.arange(r0, r1, dtype=np.float64) + 0.5
    fm = interior.pixel_to_film_mm(np.stack(np.meshgrid(cc, rr), axis=-1).reshape(-1, 2))
    X, Y = fm[:, 0].reshape(r1 - r0, cols), fm[:, 1].reshape(r1 - r0, cols)
    hf = film.format_half_mm
    own = (np.abs(X) > hf) | (np.abs(Y) > hf)
    rs = _SURROUND_DIAMETERS * film.mark.diameter_mm + _SURROUND_MM
    for fx, fy in film.fiducials_mm.values():  # a loop over the marks
        own |= (X - fx) ** 2 + (Y - fy) ** 2 <= rs * rs
    out: F32 = np.where(own, scan, val)
    return out
