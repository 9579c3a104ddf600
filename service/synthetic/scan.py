"""Synthetic film scans with known geometry, for tests, benchmarks and the synthetic block.

A scan is rendered through a known 2D transform ``pixel_from_film`` (3 x 3, film mm -> pixel
(col, row), COLMAP convention: the centre of the top-left pixel is (0.5, 0.5), CONVENTIONS.md),
so that the true pixel position of every fiducial is ``pixel_from_film @ (x, y, 1)``. Every pixel
is a function of its own position only (the texture is a sum of sinusoids in film mm, the noise
a fixed seeded tile of normal deviates indexed by the pixel's row and column), so that any window
can be rendered on its own and agrees with the whole image: :class:`SyntheticScanReader` renders
windows on demand and stands in for a scan of any size.

Content (film frame, mm): the image format ``|x'|, |y'| <= format_half_mm`` carries a texture of
sinusoids (wavelengths 0.6-40 mm, blob-like at the scale of the marks); outside it the film
border is uniform, with a data strip of text-like blocks below the format. Every fiducial sits
on a uniform round surround (radius 1.6 diameters + 0.5 mm) and is drawn anti-aliased
(``supersample**2`` samples per pixel). Marks can be left out (painted over by their surround)
or displaced, to test the detector's rejection.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from service.photogrammetry._validate import FloatArray, as_float_array, as_points, positive_scalar
from service.photogrammetry.errors import DegenerateConfiguration, ShapeMismatch
from service.photogrammetry.fiducials import FiducialMark

__all__ = ["SyntheticScanReader", "render_film_scan", "scan_geometry"]


def scan_geometry(
    *,
    shape: tuple[int, int],
    pixel_size_mm: float,
    rotation_deg: float = 0.0,
    scale: tuple[float, float] = (1.0, 1.0),
    offset_mm: tuple[float, float] = (0.0, 0.0),
    scan_rotation_deg: float = 0.0,
) -> FloatArray:
    """The 3 x 3 ``pixel_from_film`` of a scan (film mm -> pixel (col, row)).

    Film ``(x, y)`` is shrunk by ``scale`` (film shrinkage per axis), rotated counter-clockwise
    by ``rotation_deg + scan_rotation_deg``, shifted by ``offset_mm`` from the scan centre, and
    sampled with square pixels of ``pixel_size_mm``:
    ``col = cols/2 + X / p``, ``row = rows/2 - Y / p`` (the digital-camera convention of
    CONVENTIONS.md applied to the scanner).
    """
    rows, cols = (int(s) for s in shape)
    p = positive_scalar("pixel_size_mm", pixel_size_mm)
    sx, sy = (positive_scalar("scale", s) for s in scale)
    t = math.radians(float(rotation_deg) + float(scan_rotation_deg))
    c, s = math.cos(t), math.sin(t)
    film_to_scan = np.array(
        [[c * sx, -s * sy, offset_mm[0]], [s * sx, c * sy, offset_mm[1]], [0.0, 0.0, 1.0]]
    )
    scan_to_pixel = np.array([[1 / p, 0.0, cols / 2], [0.0, -1 / p, rows / 2], [0.0, 0.0, 1.0]])
    out: FloatArray = scan_to_pixel @ film_to_scan
    return out


_TILE = 2048


@functools.lru_cache(maxsize=4)
def _noise_tile(seed: int) -> NDArray[np.float32]:
    """A ``2048 x 2048`` tile of standard normal deviates (float32), the same for a seed."""
    tile = np.random.default_rng(seed).standard_normal((_TILE, _TILE), dtype=np.float32)
    tile.flags.writeable = False
    return tile


def _noise(r0: int, r1: int, c0: int, c1: int, seed: int) -> NDArray[np.float32]:
    """Deterministic pixel noise of a window: the tile, indexed by the pixel's row and column
    with a column shift per tile row so that the pattern does not repeat along the diagonal."""
    rows = np.arange(r0, r1)
    cols = np.arange(c0, c1)
    shift = (rows // _TILE) * 7919
    ri = (rows % _TILE)[:, None]
    ci = (cols[None, :] + shift[:, None]) % _TILE
    out: NDArray[np.float32] = _noise_tile(seed)[ri, ci]
    return out


def _texture_params(seed: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Frequencies (rad/mm) along x and y, phases and amplitudes of the texture's sinusoids."""
    rng = np.random.default_rng(seed + 7919)
    n = 24
    lam = np.exp(rng.uniform(np.log(0.6), np.log(40.0), n))
    th = rng.uniform(0, np.pi, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    amp = 2.5 * 70.0 * np.sqrt(lam / lam.sum()) / np.sqrt(n)
    f = 2 * np.pi / lam
    return f * np.cos(th), f * np.sin(th), ph, amp


def _texture(
    F: FloatArray,
    X: NDArray[np.floating[Any]],
    Y: NDArray[np.floating[Any]],
    rr: FloatArray,
    cc: FloatArray,
    seed: int,
) -> NDArray[np.floating[Any]]:
    """Terrain-like texture: 24 sinusoids of random direction, wavelengths 0.6-40 mm.

    For an affine ``F`` the phase of each sinusoid is linear in (col, row) and
    ``sin(u + v) = sin u cos v + cos u sin v`` turns the sum into one matrix product.
    """
    fx, fy, ph, amp = _texture_params(seed)
    if np.array_equal(F[2], [0.0, 0.0, 1.0]):
        alpha = fx * F[0, 0] + fy * F[1, 0]  # per column
        beta = fx * F[0, 1] + fy * F[1, 1]  # per row
        gamma = fx * F[0, 2] + fy * F[1, 2] + ph
        u = cc[0][:, None] * alpha[None, :] + gamma[None, :]  # (cols, n)
        v = rr[:, 0][:, None] * beta[None, :]  # (rows, n)
        left = np.concatenate([np.cos(v) * amp, np.sin(v) * amp], axis=1)
        right = np.concatenate([np.sin(u), np.cos(u)], axis=1)
        tex: FloatArray = left @ right.T
        return tex
    out: NDArray[np.floating[Any]] = np.zeros_like(X)
    for k in range(fx.size):  # a loop over the sinusoids, vectorised over the pixels
        out += amp[k] * np.sin(fx[k] * X + fy[k] * Y + ph[k])
    return out


def render_film_scan(
    *,
    shape: tuple[int, int],
    pixel_from_film: ArrayLike,
    fiducials_mm: Mapping[str, ArrayLike],
    mark: FiducialMark,
    polarity: Literal["dark", "bright"] = "dark",
    window: tuple[int, int, int, int] | None = None,
    noise_dn: float = 2.0,
    seed: int = 0,
    bit_depth: Literal[8, 16] = 8,
    supersample: int = 8,
    omit: Collection[str] = (),
    displace_mm: Mapping[str, ArrayLike] | None = None,
    format_half_mm: float = 115.0,
    contrast_dn: float = 150.0,
    blank: bool = False,
) -> NDArray[Any]:
    """Render a window ``(row0, row1, col0, col1)`` (default: all) of a synthetic film scan.

    Parameters
    ----------
    shape : (rows, cols)
        Size of the whole scan (px).
    pixel_from_film : (3, 3)
        Film mm -> pixel (col, row), e.g. from :func:`scan_geometry`.
    fiducials_mm : mapping id -> (x, y)
        Where the marks are drawn (film mm).
    mark : FiducialMark
        Shape of every mark (its ``polarity`` is ignored; see ``polarity``).
    polarity : {'dark', 'bright'}
        Dark marks on a bright surround, or bright on dark.
    noise_dn : float
        Standard deviation of the Gaussian pixel noise (8-bit digital numbers).
    omit : ids of marks not drawn (their surround stays, "painted out").
    displace_mm : mapping id -> (dx, dy), marks drawn displaced by this much (film mm).
    blank : bool
        A uniform grey scan (plus noise), for the failure tests.

    Returns
    -------
    uint8 or uint16 array (row1 - row0, col1 - col0); 16-bit values are 257 x the 8-bit scale.
    """
    rows, cols = (int(s) for s in shape)
    P = as_float_array("pixel_from_film", pixel_from_film)
    if P.shape != (3, 3):
        raise ShapeMismatch(f"pixel_from_film: expected (3, 3), got {P.shape}")
    try:
        F = np.asarray(np.linalg.inv(P), dtype=np.float64)
    except np.linalg.LinAlgError as exc:
        raise DegenerateConfiguration("pixel_from_film: singular matrix") from exc
    r0, r1, c0, c1 = window if window is not None else (0, rows, 0, cols)
    if not (0 <= r0 < r1 <= rows and 0 <= c0 < c1 <= cols):
        raise ShapeMismatch(f"window: {window} is not inside the scan {shape}")
    names = [str(k) for k in fiducials_mm]
    fxy = as_points("fiducials_mm", cast(ArrayLike, [fiducials_mm[k] for k in fiducials_mm]), 2)
    if displace_mm:
        for k, dv in displace_mm.items():
            fxy[names.index(str(k))] += as_float_array("displace_mm", dv)
    drawn = np.array([n not in {str(o) for o in omit} for n in names])
    ss = int(supersample)

    def to_film(col: FloatArray, row: FloatArray) -> tuple[FloatArray, FloatArray]:
        w = F[2, 0] * col + F[2, 1] * row + F[2, 2]
        x = (F[0, 0] * col + F[0, 1] * row + F[0, 2]) / w
        y = (F[1, 0] * col + F[1, 1] * row + F[1, 2]) / w
        return x, y

    X_shape = (r1 - r0, c1 - c0)
    rr = np.arange(r0, r1, dtype=np.float64)[:, None] + 0.5
    cc = np.arange(c0, c1, dtype=np.float64)[None, :] + 0.5
    if np.array_equal(F[2], [0.0, 0.0, 1.0]):  # affine: one broadcast sum per coordinate
        X = (F[0, 0] * cc + F[0, 2]).astype(np.float32) + (F[0, 1] * rr).astype(np.float32)
        Y = (F[1, 0] * cc + F[1, 2]).astype(np.float32) + (F[1, 1] * rr).astype(np.float32)
    else:
        Xd, Yd = to_film(np.broadcast_to(cc, (r1 - r0, c1 - c0)), np.broadcast_to(rr, X_shape))
        X, Y = Xd.astype(np.float32), Yd.astype(np.float32)
    bright_surround = polarity == "dark"
    sur_val = 205.0 if bright_surround else 45.0
    mark_val = sur_val - contrast_dn if bright_surround else sur_val + contrast_dn
    if blank:
        img = np.full(X.shape, 128.0, dtype=np.float32)
    else:
        inside = (np.abs(X) <= format_half_mm) & (np.abs(Y) <= format_half_mm)
        img = np.where(inside, 128.0 + _texture(F, X, Y, rr, cc, seed).astype(np.float32), 25.0)
        img = img.astype(np.float32, copy=False)
        # Data strip below the format: text-like blocks of 1.2 x 1.6 mm cells.
        below = -Y - format_half_mm
        strip = (~inside) & (below > 2) & (below < 7) & (np.abs(X) < 90)
        if np.any(strip):
            cx, cy = np.floor(X / 1.2).astype(np.int64), np.floor(Y / 1.6).astype(np.int64)
            on = ((cx * 7919 + cy * 104729) % 3 != 0) & (np.mod(X, 1.2) < 0.9)
            img[strip & on & (np.mod(Y, 1.6) < 1.2)] = 230.0
        pix_mm = float(np.sqrt(abs(np.linalg.det(F[:2, :2]))))
        R_s = 1.6 * mark.diameter_mm + 0.5
        reach = 0.5 * mark.diameter_mm * 1.05 + 1.5 * pix_mm
        sub = (np.arange(ss) + 0.5) / ss - 0.5
        for i in range(fxy.shape[0]):  # a loop over the marks, vectorised over their pixels
            pc = P @ np.array([fxy[i, 0], fxy[i, 1], 1.0])
            pc = pc[:2] / pc[2]
            rad = 1.05 * R_s / pix_mm + 3
            a0, a1 = max(r0, int(pc[1] - rad)), min(r1, int(pc[1] + rad) + 1)
            b0, b1 = max(c0, int(pc[0] - rad)), min(c1, int(pc[0] + rad) + 1)
            if a0 >= a1 or b0 >= b1:
                continue
            sl = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))
            d2 = (X[sl] - fxy[i, 0]) ** 2 + (Y[sl] - fxy[i, 1]) ** 2
            box = img[sl]
            box[d2 <= R_s**2] = sur_val
            if not drawn[i]:
                continue
            # The mark, anti-aliased: supersample the pixels near it. When its thinnest
            # feature is wider than a pixel's diagonal (1.5 px), a pixel whose four corners are
            # all on or all off the mark is whole (a strip wider than the diagonal that meets
            # the pixel holds a corner), and only the others are supersampled.
            near = np.argwhere(d2 <= reach**2)
            if near.size == 0:
                continue
            cov = np.zeros(near.shape[0])
            todo: NDArray[np.bool_] = np.ones(near.shape[0], dtype=bool)
            if _thinnest_mm(mark) > 1.5 * pix_mm:
                kc = (b0 + near[:, 1])[:, None] + np.array([0.0, 1.0, 0.0, 1.0])[None, :]
                kr = (a0 + near[:, 0])[:, None] + np.array([0.0, 0.0, 1.0, 1.0])[None, :]
                kx, ky = to_film(kc, kr)
                corners = mark.coverage(kx - fxy[i, 0], ky - fxy[i, 1])
                whole = np.asarray(corners.all(axis=1), dtype=bool)
                cov[whole] = 1.0
                todo = np.asarray(~whole & corners.any(axis=1), dtype=bool)
            if np.any(todo):
                sc = (b0 + near[todo, 1] + 0.5)[:, None] + np.repeat(sub, ss)[None, :]
                sr = (a0 + near[todo, 0] + 0.5)[:, None] + np.tile(sub, ss)[None, :]
                sx, sy = to_film(sc, sr)
                cov[todo] = mark.coverage(sx - fxy[i, 0], sy - fxy[i, 1]).mean(axis=1)
            v = box[near[:, 0], near[:, 1]]
            box[near[:, 0], near[:, 1]] = v + cov * (mark_val - v)
    if noise_dn > 0:
        img += np.float32(noise_dn) * _noise(r0, r1, c0, c1, seed)
    if bit_depth == 16:
        return np.clip(np.rint(img * np.float32(257.0)), 0, 65535).astype(np.uint16)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _thinnest_mm(mark: FiducialMark) -> float:
    """Width of the mark's thinnest feature (a bar, the ring, the dot; mm)."""
    widths = [mark.diameter_mm]
    if mark.kind in ("cross", "ring", "ring_dot", "cross_ring"):
        widths.append(float(mark.line_width_mm or 0.0))
    if mark.kind == "ring_dot":
        widths.append(float(mark.dot_diameter_mm or 0.0))
    return min(widths)


@dataclass(frozen=True, eq=False)
class SyntheticScanReader:
    """A :class:`~service.photogrammetry.fiducials.WindowReader` that renders each requested
    window on demand.

    ``render`` holds the keyword arguments of :func:`render_film_scan` except ``shape`` and
    ``window``. Reading a window costs rendering it only, so a 20 um scan of 12000 x 12000 px
    can be "read" by the detector in a fraction of a second.
    """

    shape: tuple[int, int]
    render: Mapping[str, Any] = field(default_factory=dict)

    def read(self, row0: int, row1: int, col0: int, col1: int) -> NDArray[Any]:
        """Render ``[row0:row1, col0:col1]``."""
        return render_film_scan(shape=self.shape, window=(row0, row1, col0, col1), **self.render)
