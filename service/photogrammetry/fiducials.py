"""Detection of the fiducial marks (rámové značky) of a film scan, to sub-pixel.

The first step of a film scan's interior orientation (CONVENTIONS.md, "Coordinate systems":
pixel to image coordinates, film camera): :func:`detect_fiducials` finds the marks in a scan,
reading only windows of the image through a :class:`WindowReader` (the pipeline's stage
decodes each scan whole with OpenCV and reads windows of that array; a reader that decodes
windows only, such as the benchmarks' synthetic scans, works unchanged); :mod:`.interior` then
fits the transform pixel -> image mm from them
(:func:`~.interior.fit_interior`).

Pixel convention (CONVENTIONS.md): ``(col, row)``, col right, row down, the centre of the
top-left pixel at ``(0.5, 0.5)`` as in COLMAP. The layout ``{id: (x, y)}`` is in the image
frame (``x'`` right, ``y'`` up, mm) of the calibration protocol.

Detection (what is supported)
-----------------------------
The film frame is assumed roughly centred in the scan: its centre within ``max_offset_mm`` of
the scan centre, rotated by at most ``max_rotation_deg`` from one of the four scan rotations
0, 90, 180, 270 deg (``scan_rotation_deg``; ``None`` tries all four and refuses when the
layout cannot tell them apart), not mirrored (a film scanned emulsion down must be flipped by
the caller). The pixel size is either given or bracketed from the image size: the scan must
contain the fiducial layout and extend at most ``max_border_mm`` beyond it on each side. Marks
are point-symmetric (dots, crosses, rings with or without a central dot, crosses in a ring,
squares, or any other point-symmetric mark learned from a scan), dark on bright or bright on
dark, on a locally uniform surround, at least ~4 px across. Grey or colour (averaged), 8 or
16 bit, or float data.

The method per mark (a loop over marks, each reading its own window):

- coarse: the window where the mark must lie given the priors is read block-averaged by an
  integer factor ``k``, and correlated with synthetic templates of the mark and its uniform
  surround (two diameters square) by zero-mean normalised cross-correlation (Lewis 1995, "Fast
  normalized cross-correlation", with running sums for the local statistics); the best peaks
  (of either sign when the polarity is ``"auto"``) are candidates. Without a given mark the
  search is scale-adaptive: every kind at diameters ``2^(1/3)`` apart across ``mark_size_mm``
  (default 0.4-5 mm; the pixel size's own uncertainty only widens that range in pixels), each
  size correlated at the octave of a block-averaged pyramid where it is 6-12 px across, image
  and templates smoothed alike (Gaussian, 0.7 px) so that thin bars and rings score alike at
  any sub-pixel phase, the peaks of all levels merged (Lindeberg 1994, "Scale-Space Theory in
  Computer Vision", ch. 13). A given mark is correlated at sizes 10 % apart across the
  pixel-size bracket, with ``k`` putting it ~10 px across;
- appearance: the marks of one camera look alike, so candidates scoring more than
  ``score_spread`` below the best candidate of the scan are dropped as image texture;
- consistency: the candidates of all marks are matched to the layout by a two-point similarity
  hypothesis and consensus (RANSAC, Fischler & Bolles 1981, evaluated exhaustively over the
  pairs), which must agree with the priors on scale, rotation and offset; marks without a
  consistent candidate are searched again in a small window around their predicted position.
  Two or three consistent marks can be chance agreement of texture peaks (the priors leave
  room for that), so then each must also score ``min_score_few``; a single mark cannot be
  verified at all and is reported missing;
- the scan's own mark (scale-adaptive search only): the kind and polarity that found most
  marks, at their median size, is searched again in the small window about every mark's
  predicted position, so that all marks are refined and reported as the same mark;
- fine: the centre of point symmetry, ``I(c + d) = I(c - d)`` for all offsets ``d`` within a
  disc about the mark, solved by Gauss-Newton on a cubic-spline interpolation of the pixels
  with a linear background term, first on the block-averaged patch then at full resolution
  (the symmetry criterion of e.g. Luhmann et al., "Close-Range Photogrammetry and 3D Imaging",
  2nd ed., sec. 5.4.2, template-free, so it is unbiased for any point-symmetric mark and does
  not depend on the template's size being right);
- a final similarity fit rejects marks off by more than ``tolerance_mm``.

A mark that is not found is left out of the result, never guessed, and
:attr:`FiducialDetection.missing` says why.

:func:`learn_mark` cuts a camera's mark out of a scan at known mark positions (the user's
measurements, or a detection's) as a :class:`LearnedMark`, the template for the camera's other
scans at any pixel size.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as _fft
from scipy import ndimage

from ._validate import FloatArray, as_float_array, as_points, positive_scalar, readonly
from .errors import DegenerateConfiguration, ShapeMismatch, TooFewPoints
from .transforms2d import Transform2D, Transform2DFit, fit_transform2d

__all__ = [
    "DEFAULT_MARK_SIZE_MM",
    "ArrayWindowReader",
    "FiducialDetection",
    "FiducialMark",
    "LearnedMark",
    "MarkDiagnostics",
    "MarkKind",
    "MarkSpec",
    "Polarity",
    "WindowReader",
    "as_window_reader",
    "detect_fiducials",
    "fiducial_layout",
    "learn_mark",
]

MarkKind = Literal["dot", "cross", "ring_dot", "ring", "cross_ring", "square"]
Polarity = Literal["dark", "bright", "auto"]

_KINDS: tuple[MarkKind, ...] = ("dot", "cross", "ring_dot", "ring", "cross_ring", "square")
#: The marks tried when no mark is given: every kind, at unit diameter (the size is searched).
_GENERIC: tuple[MarkKind, ...] = _KINDS
#: Default range of mark diameters (mm) searched when no mark is given.
DEFAULT_MARK_SIZE_MM = (0.4, 5.0)
#: Pixels held at once while block-averaging a window (a band of rows at a time).
_BAND_PIXELS = 1 << 22


# ============================================================================ image access


@runtime_checkable
class WindowReader(Protocol):
    """An image that can read a window without decoding the rest.

    ``shape`` is ``(rows, cols)`` or ``(rows, cols, channels)``; ``read(row0, row1, col0, col1)``
    returns the pixels ``[row0:row1, col0:col1]`` (``0 <= row0 < row1 <= rows``, likewise for
    the columns) as an array of shape ``(row1 - row0, col1 - col0[, channels])``.
    :class:`ArrayWindowReader` wraps an array or a ``numpy.memmap``; the pipeline uses it over
    the whole scan decoded by OpenCV (workers/stages/interior.py), there is no TIFF tile or
    strip reader. The synthetic scans of the tests and benchmarks render windows on demand.
    """

    @property
    def shape(self) -> tuple[int, ...]:
        """Image shape, ``(rows, cols)`` or ``(rows, cols, channels)``."""
        ...

    def read(self, row0: int, row1: int, col0: int, col1: int) -> NDArray[Any]:
        """The pixels ``[row0:row1, col0:col1]``."""
        ...


@dataclass(frozen=True, eq=False)
class ArrayWindowReader:
    """:class:`WindowReader` over an in-memory array or a ``numpy.memmap`` (windows are views).

    Raises
    ------
    ShapeMismatch
        Not a 2D (grey) or 3D (colour) numeric array.
    """

    array: NDArray[Any]

    def __post_init__(self) -> None:
        a = self.array
        if not isinstance(a, np.ndarray) or a.ndim not in (2, 3):
            raise ShapeMismatch(
                f"image: expected a 2D or 3D array, got {getattr(a, 'shape', type(a).__name__)}"
            )
        if a.dtype.kind not in "uif" or a.size == 0:
            raise ShapeMismatch(f"image: expected a non-empty numeric array, got dtype {a.dtype}")

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the wrapped array."""
        return tuple(int(s) for s in self.array.shape)

    def read(self, row0: int, row1: int, col0: int, col1: int) -> NDArray[Any]:
        """A view of ``array[row0:row1, col0:col1]``."""
        return self.array[row0:row1, col0:col1]


def as_window_reader(image: object) -> WindowReader:
    """Return ``image`` as a :class:`WindowReader` (arrays and memmaps are wrapped).

    Raises
    ------
    ShapeMismatch
        Neither an array nor an object with ``shape`` and ``read``.
    """
    if isinstance(image, np.ndarray):
        return ArrayWindowReader(image)
    if isinstance(image, WindowReader):
        shape = tuple(image.shape)
        if len(shape) not in (2, 3) or min(shape[:2]) < 1:
            raise ShapeMismatch(f"image: reader shape must be (rows, cols[, channels]), {shape}")
        return image
    raise ShapeMismatch(
        f"image: expected a numpy array or an object with shape and read(row0, row1, col0, col1),"
        f" got {type(image).__name__}"
    )


class _CountingReader:
    """Wraps a reader, checks each window and counts the pixels read."""

    def __init__(self, reader: WindowReader) -> None:
        self.reader = reader
        self.rows, self.cols = (int(s) for s in reader.shape[:2])
        self.pixels_read = 0

    def gray(self, r0: int, r1: int, c0: int, c1: int) -> NDArray[Any]:
        """The window as a 2D array (channels averaged), in its own dtype when grey."""
        a = np.asarray(self.reader.read(r0, r1, c0, c1))
        want = (r1 - r0, c1 - c0)
        if a.shape[:2] != want or a.ndim not in (2, 3):
            raise ShapeMismatch(
                f"image: read({r0}, {r1}, {c0}, {c1}) returned shape {a.shape}, expected {want}"
            )
        if a.dtype.kind not in "uif":
            raise ShapeMismatch(f"image: read() returned dtype {a.dtype}, expected numeric")
        self.pixels_read += want[0] * want[1]
        if a.ndim == 3:
            a = a.mean(axis=2, dtype=np.float32)
        return a

    def decimated(self, r0: int, r1: int, c0: int, c1: int, k: int) -> FloatArray:
        """Block means ``k x k`` of the window (cropped to whole blocks), read band by band."""
        nb, nc = (r1 - r0) // k, (c1 - c0) // k
        out = np.empty((nb, nc))
        band = max(1, _BAND_PIXELS // max(1, (c1 - c0) * k))
        for b0 in range(0, nb, band):
            b1 = min(nb, b0 + band)
            a = self.gray(r0 + b0 * k, r0 + b1 * k, c0, c0 + nc * k)
            if k == 1:
                out[b0:b1] = a
                continue
            acc: type[np.generic] = np.float64
            if a.dtype == np.uint8 and k * k * 255 < 1 << 16:
                acc = np.uint16
            elif a.dtype in (np.uint8, np.uint16) and k * k * 65535 < 1 << 32:
                acc = np.uint32
            rows = a.reshape(b1 - b0, k, nc * k).sum(axis=1, dtype=acc)
            out[b0:b1] = rows.reshape(b1 - b0, nc, k).sum(axis=2, dtype=np.float64) / (k * k)
        return out


# ============================================================================ marks


@dataclass(frozen=True, kw_only=True)
class FiducialMark:
    """Shape of a fiducial mark, in film mm.

    Every kind is point-symmetric about its centre (the detector's sub-pixel step relies on
    that), axis-aligned with the film frame x', y'.

    Attributes
    ----------
    kind : {'dot', 'cross', 'ring_dot', 'ring', 'cross_ring', 'square'}
        A filled disc; a cross of two bars along x' and y'; a ring with a central dot; a ring
        (circle); a cross inside a ring, its arms touching the ring; a filled square.
    diameter_mm : float
        Disc diameter, the cross's length from arm end to arm end, the ring's outer diameter,
        the square's side.
    line_width_mm : float, optional
        Width of the cross's bars (default ``diameter / 6``), of the ring (``diameter / 10``),
        of the bars and the ring of a cross in a ring (``diameter / 12``); unused by dots and
        squares.
    dot_diameter_mm : float, optional
        Diameter of the ring's central dot (default ``0.3 * diameter``).
    polarity : {'dark', 'bright', 'auto'}
        Dark mark on a bright surround, bright on dark, or either.
    """

    kind: MarkKind = "dot"
    diameter_mm: float = 1.0
    line_width_mm: float | None = None
    dot_diameter_mm: float | None = None
    polarity: Polarity = "auto"

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ShapeMismatch(f"mark.kind: expected one of {_KINDS}, got {self.kind!r}")
        if self.polarity not in ("dark", "bright", "auto"):
            raise ShapeMismatch(f"mark.polarity: expected dark, bright or auto, {self.polarity!r}")
        d = positive_scalar("mark.diameter_mm", self.diameter_mm)
        object.__setattr__(self, "diameter_mm", d)
        lw = self.line_width_mm
        if lw is None:
            lw = {"cross": d / 6, "cross_ring": d / 12}.get(self.kind, d / 10)
        lw = positive_scalar("mark.line_width_mm", lw)
        dd = positive_scalar(
            "mark.dot_diameter_mm",
            0.3 * d if self.dot_diameter_mm is None else self.dot_diameter_mm,
        )
        if lw >= d / 2:
            raise ShapeMismatch(f"mark.line_width_mm: {lw} must be below half the diameter {d}")
        if self.kind == "ring_dot" and dd / 2 >= d / 2 - lw:
            raise ShapeMismatch(
                f"mark.dot_diameter_mm: the dot ({dd} mm) must fit inside the ring "
                f"(inner diameter {d - 2 * lw} mm)"
            )
        object.__setattr__(self, "line_width_mm", lw)
        object.__setattr__(self, "dot_diameter_mm", dd)

    def coverage(self, dx: ArrayLike, dy: ArrayLike) -> NDArray[np.bool_]:
        """True where the offsets ``(dx, dy)`` (mm, film frame) from the centre are on the mark."""
        x = np.asarray(dx, dtype=np.float64)
        y = np.asarray(dy, dtype=np.float64)
        h = self.diameter_mm / 2
        w = float(self.line_width_mm or 0.0) / 2
        if self.kind == "dot":
            out: NDArray[np.bool_] = x * x + y * y <= h * h
            return out
        if self.kind == "cross":
            ax, ay = np.abs(x), np.abs(y)
            out = ((ax <= h) & (ay <= w)) | ((ay <= h) & (ax <= w))
            return out
        if self.kind == "square":
            out = (np.abs(x) <= h) & (np.abs(y) <= h)
            return out
        r2 = x * x + y * y
        ring = (r2 <= h * h) & (r2 >= (h - 2 * w) ** 2)
        if self.kind == "ring":
            return ring
        if self.kind == "cross_ring":
            ax, ay = np.abs(x), np.abs(y)
            bars = ((ax <= w) | (ay <= w)) & (r2 <= h * h)
            out = ring | bars
            return out
        rd = float(self.dot_diameter_mm or 0.0) / 2
        out = ring | (r2 <= rd * rd)
        return out

    def template(self, pixel_mm: float, *, span: float = 2.0, supersample: int = 4) -> FloatArray:
        """Anti-aliased image of the mark (coverage 0..1) on a square grid of ``pixel_mm``.

        The grid spans ``span`` diameters (odd size), so that the mark's uniform surround is
        part of the template; the mark's centre is the centre pixel.
        """
        t = max(2, math.ceil(span * self.diameter_mm / pixel_mm / 2))
        s = supersample
        sub = (np.arange(s) + 0.5) / s - 0.5
        u = (np.arange(-t, t + 1)[:, None] + sub[None, :]).ravel() * pixel_mm
        cov = self.coverage(u[None, :], u[:, None]).astype(np.float64)
        n = 2 * t + 1
        tmpl: FloatArray = cov.reshape(n, s, n, s).mean(axis=(1, 3))
        return tmpl


@dataclass(frozen=True, kw_only=True, eq=False)
class LearnedMark:
    """A camera's fiducial mark as seen in a scan, cut out and used as the template.

    Made by :func:`learn_mark` from marks found or measured in one scan; used by
    :func:`detect_fiducials` (``mark=``) on the other scans of the camera, at any pixel size
    (the template is resampled). The mark must be point-symmetric, as every mark the detector
    refines (module docstring).

    Attributes
    ----------
    image : (n, n) float array, n odd
        The mark's mean appearance, scaled so that its surround is 0 and the mark about 1
        whatever its polarity; the mark's centre is the centre pixel.
    pixel_mm : float
        Spacing of ``image`` (film mm).
    diameter_mm : float
        Outer diameter of the mark (mm), from the size that matched it best.
    polarity : {'dark', 'bright'}
        The mark's polarity in the scan it was learned from.
    source : str
        Where it was learned (e.g. ``"user marks of image 'x.tif'"``), for reports.
    """

    image: FloatArray
    pixel_mm: float
    diameter_mm: float
    polarity: Literal["dark", "bright"]
    source: str = ""
    kind: Literal["learned"] = field(default="learned", init=False)

    def __post_init__(self) -> None:
        img = as_float_array("mark.image", self.image)
        if img.ndim != 2 or img.shape[0] != img.shape[1] or img.shape[0] % 2 != 1:
            raise ShapeMismatch(f"mark.image: expected an odd square array, got {img.shape}")
        if img.shape[0] < 5 or float(np.ptp(img)) <= 0:
            raise ShapeMismatch("mark.image: too small or flat to be a template")
        if self.polarity not in ("dark", "bright"):
            raise ShapeMismatch(f"mark.polarity: expected dark or bright, {self.polarity!r}")
        object.__setattr__(self, "image", readonly(img))
        object.__setattr__(self, "pixel_mm", positive_scalar("mark.pixel_mm", self.pixel_mm))
        d = positive_scalar("mark.diameter_mm", self.diameter_mm)
        object.__setattr__(self, "diameter_mm", d)

    def template(self, pixel_mm: float, *, span: float = 2.0, supersample: int = 4) -> FloatArray:
        """The learned image resampled to a grid of ``pixel_mm`` (odd size, ``span`` diameters
        across, centre at the centre pixel): Gaussian pre-filtering when the grid is coarser
        than the learned one (sigma ``0.5 sqrt(r^2 - 1)`` source pixels for a ratio ``r``),
        then cubic spline interpolation; outside the learned image the surround (0)."""
        del supersample
        p = positive_scalar("pixel_mm", pixel_mm)
        t = max(2, math.ceil(span * self.diameter_mm / p / 2))
        ratio = p / self.pixel_mm
        src = np.asarray(self.image, dtype=np.float64)
        if ratio > 1:
            src = ndimage.gaussian_filter(src, 0.5 * math.sqrt(ratio * ratio - 1), mode="nearest")
        c = (src.shape[0] - 1) / 2
        u = np.arange(-t, t + 1) * ratio + c
        rr, cc = np.meshgrid(u, u, indexing="ij")
        out: FloatArray = ndimage.map_coordinates(src, [rr, cc], order=3, mode="constant", cval=0)
        return out


#: A mark the detector can search for: a drawn shape or one learned from a scan.
MarkSpec = FiducialMark | LearnedMark


def _default_marks(mark: MarkSpec | Sequence[MarkSpec] | None) -> tuple[MarkSpec, ...]:
    """The given marks; ``None``: every kind at unit diameter (sizes are then searched)."""
    if mark is None:
        return tuple(FiducialMark(kind=k, diameter_mm=1.0) for k in _GENERIC)
    if isinstance(mark, (FiducialMark, LearnedMark)):
        return (mark,)
    marks = tuple(mark)
    if not marks or not all(isinstance(m, (FiducialMark, LearnedMark)) for m in marks):
        raise ShapeMismatch(
            "mark: expected a FiducialMark or LearnedMark or a non-empty sequence of them"
        )
    return marks


def fiducial_layout(fiducials_mm: object) -> tuple[tuple[str, ...], FloatArray]:
    """Names and ``(n, 2)`` coordinates of a fiducial layout ``{id: (x, y)}``."""
    if not isinstance(fiducials_mm, Mapping) or not fiducials_mm:
        raise ShapeMismatch("fiducials_mm: expected a non-empty mapping {mark id: (x, y)} in mm")
    names = tuple(str(k) for k in fiducials_mm)
    if len(set(names)) != len(names):
        raise ShapeMismatch("fiducials_mm: mark ids are not distinct as strings")
    xy = as_points("fiducials_mm", cast(ArrayLike, [fiducials_mm[k] for k in fiducials_mm]), 2)
    return names, xy


# ============================================================================ numerics


#: Template spectra kept for the windows of one scan (bytes).
_SPECTRUM_CACHE_BYTES = 32 << 20


class _Correlator:
    """Zero-mean normalised cross-correlation of one image with many templates (Lewis 1995,
    "Fast normalized cross-correlation"; OpenCV's TM_CCOEFF_NORMED), 'valid' part.

    The image's FFT and its running sums (float64, of the image less its mean, so that the
    local variance does not cancel catastrophically) are computed once for all templates up
    to ``max_size`` pixels square.
    """

    def __init__(self, image: FloatArray, max_size: int) -> None:
        self.shape = image.shape
        img = image - image.mean()
        self.fshape = tuple(_fft.next_fast_len(s + max_size - 1, real=True) for s in image.shape)
        self.spectrum = _fft.rfft2(img, self.fshape)
        self.c1 = self._integral(img)
        self.c2 = self._integral(img * img)
        self.flat_var = (1e-6 * float(np.max(np.abs(img)))) ** 2 if img.size else 0.0
        self._den: dict[tuple[int, int], FloatArray] = {}

    @staticmethod
    def _integral(a: FloatArray) -> FloatArray:
        c = np.zeros((a.shape[0] + 1, a.shape[1] + 1))
        np.cumsum(np.cumsum(a, axis=0), axis=1, out=c[1:, 1:])
        return c

    @staticmethod
    def _box(c: FloatArray, h: int, w: int) -> FloatArray:
        out: FloatArray = c[h:, w:] - c[:-h, w:] - c[h:, :-w] + c[:-h, :-w]
        return out

    def ncc(
        self, template: FloatArray, cache: dict[Any, Any] | None = None, key: object = None
    ) -> FloatArray:
        """``out[i, j]``: the template's top-left corner at ``image[i, j]``; flat windows
        (no variance) score 0. ``cache`` (with a ``key`` naming the template) keeps the
        template's spectrum for windows of the same FFT size; the local variances of the last
        template size are kept."""
        th, tw = template.shape
        H, W = self.shape
        ck = (key, self.fshape)
        if cache is not None and ck in cache:
            spec_t, tn = cache[ck]
        else:
            t = template - template.mean()
            tn = float(np.sqrt(np.sum(t * t)))
            spec_t = _fft.rfft2(t[::-1, ::-1], self.fshape)
            used = int(cache.get("bytes", 0)) if cache is not None else 0
            if cache is not None and used + spec_t.nbytes <= _SPECTRUM_CACHE_BYTES:
                cache[ck] = (spec_t, tn)
                cache["bytes"] = used + spec_t.nbytes
        if not tn > 0:  # a flat template correlates with nothing
            return np.zeros((H - th + 1, W - tw + 1))
        corr = _fft.irfft2(self.spectrum * spec_t, self.fshape)
        corr = corr[th - 1 : H, tw - 1 : W]
        den = self._den.get((th, tw))
        if den is None:
            n = th * tw
            s1 = self._box(self.c1, th, tw)
            var = np.maximum(self._box(self.c2, th, tw) - s1 * s1 / n, 0.0)
            flat = var <= self.flat_var * n + 1e-300
            den = np.where(flat, np.inf, np.sqrt(np.where(flat, 1.0, var)))
            self._den = {(th, tw): den}  # the last size only: templates come size by size
        out: FloatArray = np.clip(corr / (den * tn), -1.0, 1.0)
        return out


def _peaks(score: FloatArray, threshold: float, radius: int, count: int) -> FloatArray:
    """Up to ``count`` local maxima ``>= threshold``: rows ``(row, col, value)`` with a
    sub-pixel (parabola) position, best first."""
    if score.size == 0:
        return np.zeros((0, 3))
    size = 2 * radius + 1
    mx = ndimage.maximum_filter(score, size=size, mode="constant", cval=-np.inf)
    cand = np.argwhere((score >= mx) & (score >= threshold))
    if cand.size == 0:
        return np.zeros((0, 3))
    val = score[cand[:, 0], cand[:, 1]]
    order = np.argsort(-val, kind="stable")[:count]
    cand, val = cand[order], val[order]
    pad = np.pad(score, 1, mode="edge")
    r, c = cand[:, 0] + 1, cand[:, 1] + 1
    offs = []
    for left, mid, right in (
        (pad[r - 1, c], pad[r, c], pad[r + 1, c]),
        (pad[r, c - 1], pad[r, c], pad[r, c + 1]),
    ):
        den = left - 2 * mid + right
        offs.append(
            np.where(
                den < 0, np.clip(0.5 * (left - right) / np.where(den < 0, den, -1), -0.5, 0.5), 0.0
            )
        )
    return np.column_stack([cand[:, 0] + offs[0], cand[:, 1] + offs[1], val])


class _RefineFailed(Exception):
    pass


@dataclass(frozen=True)
class _Centre:
    xy: FloatArray  # (2,) continuous (col, row) in the patch
    cov: FloatArray  # (2, 2) px^2
    symmetry: float
    iterations: int


def _symmetry_centre(
    patch: FloatArray, start: FloatArray, radius: float, max_shift: float, step: float
) -> _Centre:
    """Centre of point symmetry of ``patch`` near ``start`` (continuous (col, row) coordinates).

    Minimises ``sum_d (I(c + d) - I(c - d) - 2 g . d)^2`` over the centre ``c`` and a linear
    background gradient ``g``, for offsets ``d`` on a grid of spacing ``step`` in the half
    disc of ``radius``, with ``I`` the cubic spline through the pixels (Unser 1999, "Splines:
    a perfect fit for signal and image processing"). Gauss-Newton with step halving; the
    derivatives by ``c`` are central differences of the spline.
    """
    H, W = patch.shape
    coef = ndimage.spline_filter(patch, order=3, mode="mirror")
    n = int(radius // step)
    g = np.arange(-n, n + 1) * step
    dx, dy = np.meshgrid(g, g)
    keep = (dx * dx + dy * dy <= radius * radius) & ((dy > 0) | ((dy == 0) & (dx > 0)))
    d = np.column_stack([dx[keep], dy[keep]])
    nd = d.shape[0]
    if nd < 8:
        raise _RefineFailed("the mark is too small to refine (fewer than 8 samples)")
    h = 0.05
    # Offsets of the 10 sample sets: c + d, c - d, then each of them shifted by +-h in x, y.
    shifts = np.array([[0, 0], [h, 0], [-h, 0], [0, h], [0, -h]], dtype=np.float64)

    def sample(pts: FloatArray) -> FloatArray:
        if pts[:, 0].min() < 1.0 or pts[:, 1].min() < 1.0:
            raise _RefineFailed("the mark lies too close to the edge of the scan")
        if pts[:, 0].max() > W - 1 or pts[:, 1].max() > H - 1:
            raise _RefineFailed("the mark lies too close to the edge of the scan")
        out: FloatArray = ndimage.map_coordinates(
            coef, [pts[:, 1] - 0.5, pts[:, 0] - 0.5], order=3, prefilter=False, mode="mirror"
        )
        return out

    def values(c: FloatArray) -> tuple[FloatArray, FloatArray]:
        v = sample(np.concatenate([c + d, c - d]))
        return v[:nd], v[nd:]

    def residual(ip: FloatArray, im: FloatArray, grad: FloatArray) -> FloatArray:
        r: FloatArray = ip - im - 2 * d @ grad
        return r

    c = np.asarray(start, dtype=np.float64).copy()
    grad = np.zeros(2)
    ip, im = values(c)
    r = residual(ip, im, grad)
    cost = float(r @ r)
    it = 0
    J = np.zeros((nd, 4))
    J[:, 2:] = -2 * d
    converged = False
    for it in range(1, 31):  # noqa: B007
        pts = np.concatenate([(c + d)[None] + shifts[1:, None], (c - d)[None] + shifts[1:, None]])
        v = sample(pts.reshape(-1, 2)).reshape(8, nd)
        J[:, 0] = (v[0] - v[1] - v[4] + v[5]) / (2 * h)
        J[:, 1] = (v[2] - v[3] - v[6] + v[7]) / (2 * h)
        N = J.T @ J
        try:
            delta = -np.linalg.solve(N, J.T @ r)
        except np.linalg.LinAlgError as exc:
            raise _RefineFailed("the patch has no structure to locate (singular normals)") from exc
        t = 1.0
        for _ in range(20):
            cn, gn = c + t * delta[:2], grad + t * delta[2:]
            ipn, imn = values(cn)
            rn = residual(ipn, imn, gn)
            cn_cost = float(rn @ rn)
            if cn_cost <= cost * (1 + 1e-12) + 1e-300:
                break
            t *= 0.5
        else:
            converged = True  # no descent step: at the minimum within rounding
            break
        c, grad, r, cost, ip, im = cn, gn, rn, cn_cost, ipn, imn
        if np.linalg.norm(c - start) > max_shift:
            raise _RefineFailed(
                f"the symmetry centre moved {np.linalg.norm(c - start):.1f} px from the "
                f"correlation peak (more than {max_shift:.1f} px)"
            )
        if float(np.abs(t * delta[:2]).max()) < 1e-4:
            converged = True
            break
    if not converged:
        raise _RefineFailed("the symmetry centre did not converge in 30 iterations")
    allv = np.concatenate([ip, im])
    spread = float(np.sum((allv - allv.mean()) ** 2))
    symmetry = 1.0 - cost / spread if spread > 0 else 0.0
    dof = max(1, nd - 4)
    try:
        Q = np.linalg.inv(J.T @ J)[:2, :2]
    except np.linalg.LinAlgError:
        Q = np.full((2, 2), np.inf)
    cov = Q * cost / dof
    return _Centre(xy=c, cov=cov, symmetry=symmetry, iterations=it)


def _refine(
    cr: _CountingReader, xy: FloatArray, diameter_px: float, k: int
) -> tuple[FloatArray, FloatArray, float]:
    """Sub-pixel centre (full-resolution (col, row)), its covariance and symmetry score."""
    rho = 0.65 * diameter_px + 1.0
    # The coarse step at least puts the mark ~20 px across: a large mark's candidate from a
    # coarse pyramid level may be several percent of its size off.
    k = max(k, int(diameter_px / 20))
    half = math.ceil(rho + 6 * k + 7)
    ci, ri = math.floor(xy[0]), math.floor(xy[1])
    r0, r1 = max(0, ri - half), min(cr.rows, ri + half + 1)
    c0, c1 = max(0, ci - half), min(cr.cols, ci + half + 1)
    if r1 - r0 < 8 or c1 - c0 < 8:
        raise _RefineFailed("the mark lies too close to the edge of the scan")
    patch = np.asarray(cr.gray(r0, r1, c0, c1), dtype=np.float64)
    origin = np.array([c0, r0], dtype=np.float64)
    start = xy - origin
    if k >= 2:
        ph, pw = (patch.shape[0] // k) * k, (patch.shape[1] // k) * k
        dec = patch[:ph, :pw].reshape(ph // k, k, pw // k, k).mean(axis=(1, 3))
        coarse = _symmetry_centre(dec, start / k, rho / k, max_shift=4.0, step=1.0)
        start = coarse.xy * k
    max_shift = max(2.0, 1.5 * k, 0.2 * diameter_px)
    step = max(1.0, rho / 28)
    if step > 1.5:
        # A large mark is sampled sparsely: smoothed to about the sample spacing, its edges
        # reach the samples, so that the criterion is smooth in the centre (a symmetric
        # kernel keeps the centre of symmetry where it is).
        patch = ndimage.gaussian_filter(patch, 0.5 * step, mode="nearest")
    fine = _symmetry_centre(patch, start, rho, max_shift=max_shift, step=step)
    return fine.xy + origin, fine.cov, fine.symmetry


# ============================================================================ detection


@dataclass(frozen=True, kw_only=True)
class MarkDiagnostics:
    """What the detector found, or did not, for one mark.

    Attributes
    ----------
    mark : str
        The mark's id.
    found : bool
    reason : str
        Why the mark is missing ("" when found).
    window : (row0, row1, col0, col1) or None
        The search window (full-resolution pixels), None when it lies outside the scan.
    score : float or None
        Normalised cross-correlation of the best candidate with its template, signed so that
        the expected polarity is positive.
    kind, polarity : str or None
        Template kind (``"learned"`` for a :class:`LearnedMark`) and polarity of the accepted
        candidate.
    diameter_mm : float or None
        The accepted candidate's mark diameter (mm at the fitted pixel size): the size of the
        template that found it (when sizes are searched) or the given mark's.
    sigma_px : (float, float) or None
        Standard deviation of the centre (col, row) from the symmetry fit (px).
    symmetry : float or None
        ``1 - sum r^2 / sum (I - mean I)^2`` of the symmetry fit (1 = perfectly symmetric).
    residual_mm : float or None
        Distance from the layout's similarity fit over all found marks (mm).
    """

    mark: str
    found: bool
    reason: str = ""
    window: tuple[int, int, int, int] | None = None
    score: float | None = None
    kind: MarkKind | Literal["learned"] | None = None
    polarity: Literal["dark", "bright"] | None = None
    diameter_mm: float | None = None
    sigma_px: tuple[float, float] | None = None
    symmetry: float | None = None
    residual_mm: float | None = None


@dataclass(frozen=True, kw_only=True, eq=False)
class FiducialDetection(Mapping[str, tuple[float, float]]):
    """Detected fiducial marks: a read-only mapping ``{mark id: (col, row)}`` with diagnostics.

    Only found marks are keys (COLMAP pixel convention, sub-pixel). A missing mark is a key of
    :attr:`missing` with the reason.

    Attributes
    ----------
    marks : mapping str -> (col, row)
    missing : mapping str -> str
        Every mark of the layout that was not found, with why.
    diagnostics : tuple of MarkDiagnostics
        One per mark of the layout, in layout order.
    pixel_size_mm : float or None
        Mean pixel size (mm) of the similarity fit of the found marks (None with < 2 marks).
    scan_rotation_deg : int
        The scan rotation (0, 90, 180, 270) the marks were found under.
    similarity : Transform2D or None
        Similarity ``(col, -row) -> (x', y')`` of the found marks (None with < 2).
    pixels_read : int
        Full-resolution pixels read from the image (windows may be read more than once).
    image_shape : (rows, cols)
    """

    marks: Mapping[str, tuple[float, float]]
    missing: Mapping[str, str]
    diagnostics: tuple[MarkDiagnostics, ...]
    pixel_size_mm: float | None
    scan_rotation_deg: int
    similarity: Transform2D | None
    pixels_read: int
    image_shape: tuple[int, int]

    def __getitem__(self, key: str) -> tuple[float, float]:
        return self.marks[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.marks)

    def __len__(self) -> int:
        return len(self.marks)

    def describe_missing(self) -> str:
        """``"4: <reason>; 7: <reason>"`` (empty when nothing is missing)."""
        return "; ".join(f"{k}: {v}" for k, v in self.missing.items())


@dataclass(frozen=True)
class _Priors:
    p_lo: float
    p_hi: float
    rotation: float  # scan rotation (rad)
    max_rotation: float  # rad
    max_offset_mm: float
    tolerance_mm: float
    diameter_mm: float
    k: int
    pad_diameters: float = 0.7  # window margin beyond the offset prior, in mark diameters


def _pixel_size_range(
    shape: tuple[int, int],
    layout: FloatArray,
    rotation_deg: int,
    diameter_mm: float,
    pixel_size_mm: float | None,
    max_border_mm: float,
) -> tuple[float, float]:
    if pixel_size_mm is not None:
        p = positive_scalar("pixel_size_mm", pixel_size_mm)
        return p, p
    rows, cols = shape
    ext = layout.max(axis=0) - layout.min(axis=0)
    ex, ey = (ext[1], ext[0]) if rotation_deg % 180 else (ext[0], ext[1])
    lows = ((ex + diameter_mm) / cols, (ey + diameter_mm) / rows)
    highs = ((ex + 2 * max_border_mm) / cols, (ey + 2 * max_border_mm) / rows)
    lo, hi = max(lows), min(highs)
    if lo > hi:  # a very unequal border: fall back to the hull of both brackets
        lo, hi = min(lows), max(highs)
    return float(lo), float(hi)


def _windows(
    shape: tuple[int, int], w: NDArray[np.complex128], pr: _Priors
) -> list[tuple[int, int, int, int] | None]:
    """Search window ``(row0, row1, col0, col1)`` of each mark (None when outside the scan)."""
    rows, cols = shape
    zc = complex(cols / 2, -rows / 2)
    th = pr.rotation + np.linspace(-pr.max_rotation, pr.max_rotation, 9)
    s = 1.0 / np.array([pr.p_lo, 0.5 * (pr.p_lo + pr.p_hi), pr.p_hi])
    a = (s[:, None] * np.exp(1j * th)[None, :]).ravel()
    z = zc + a[None, :] * w[:, None]  # (marks, hypotheses)
    pad = (pr.max_offset_mm + pr.pad_diameters * pr.diameter_mm) / pr.p_lo + 2 * pr.k + 2
    c_lo, c_hi = z.real.min(axis=1) - pad, z.real.max(axis=1) + pad
    r_lo, r_hi = (-z.imag).min(axis=1) - pad, (-z.imag).max(axis=1) + pad
    out: list[tuple[int, int, int, int] | None] = []
    for i in range(w.shape[0]):
        r0, r1 = max(0, int(r_lo[i])), min(rows, (math.ceil(r_hi[i])))
        c0, c1 = max(0, int(c_lo[i])), min(cols, (math.ceil(c_hi[i])))
        out.append((r0, r1, c0, c1) if r1 - r0 >= 4 * pr.k and c1 - c0 >= 4 * pr.k else None)
    return out


@dataclass(frozen=True)
class _Search:
    xy: FloatArray  # (n, 2) full-res (col, row)
    score: FloatArray  # (n,)
    spec: NDArray[np.intp]  # (n,) index into the mark specs
    sign: NDArray[np.intp]  # (n,) +1 bright, -1 dark
    best: float  # best score in the window (also below the threshold)
    size_px: FloatArray  # (n,) diameter of the template that scored (full-res px)


@dataclass(frozen=True)
class _Level:
    """Templates correlated at one decimation: ``factor`` times the plan's base ``k``."""

    factor: int
    templates: tuple[tuple[int, FloatArray, float], ...]  # (spec, template, diameter full-res px)
    sep: float  # peak separation (px at this level)


@dataclass(frozen=True)
class _Plan:
    """How a window is searched: read block-averaged by ``k``, then each level."""

    k: int
    levels: tuple[_Level, ...]
    specs: tuple[MarkSpec, ...]
    adaptive: bool  # sizes searched (True) or taken from the given marks
    smooth: bool = False  # Gaussian-smooth image and templates (_SMOOTH_PX)
    cache: dict[Any, Any] = field(default_factory=dict, compare=False)  # template spectra


def _fixed_plan(
    k: int, pixel_mm: tuple[float, float], specs: tuple[MarkSpec, ...], smooth: bool = False
) -> _Plan:
    """The given marks at sizes 10 % apart across the pixel-size bracket, at decimation ``k``
    (``smooth``: image and templates smoothed as in the scale-adaptive search)."""
    lo, hi = pixel_mm
    steps = max(1, math.ceil(math.log(hi / lo) / math.log(1.1)) + 1) if hi > 1.05 * lo else 1
    sizes = np.geomspace(lo, hi, steps) if steps > 1 else np.array([math.sqrt(lo * hi)])
    templates = tuple(
        (j, spec.template(float(q) * k), spec.diameter_mm / float(q))
        for j, spec in enumerate(specs)
        for q in sizes
    )
    if smooth:
        templates = tuple(
            (j, ndimage.gaussian_filter(t, _SMOOTH_PX, mode="constant"), d) for j, t, d in templates
        )
    sep = 0.5 * max(s.diameter_mm for s in specs) / hi / k
    return _Plan(k, (_Level(1, templates, sep),), specs, adaptive=False, smooth=smooth)


#: Scale-adaptive search: template diameters at a level (px), ratio between sizes.
_LEVEL_PX = (6.0, 12.0)
_SIZE_RATIO = 2.0 ** (1 / 3)
#: Gaussian smoothing (level px) of the image and the templates of a scale-adaptive search: the
#: thin bars and rings of a mark are about a pixel wide at their level, and the correlation of
#: such a line with its template would depend on where it falls within the pixel.
_SMOOTH_PX = 0.7


def _adaptive_plan(size_px: tuple[float, float], specs: tuple[MarkSpec, ...]) -> _Plan:
    """Every kind at diameters ``_SIZE_RATIO`` apart across ``size_px`` (full-resolution px),
    each correlated at the octave of a pyramid where it is 6-12 px across (a scale space of
    templates, Lindeberg 1994, "Scale-Space Theory in Computer Vision", ch. 13: the search
    at each size is at a resolution proportional to the size)."""
    # Below 3 px a mark is a blob of a pixel or two: nothing to tell it from noise by shape.
    d_lo = max(size_px[0], 3.0)
    d_hi = max(size_px[1], d_lo)
    k = max(1, int(d_lo / _LEVEL_PX[0]))
    n = max(1, math.ceil(math.log(d_hi / d_lo) / math.log(_SIZE_RATIO)) + 1)
    sizes = np.geomspace(d_lo, d_hi, n) if n > 1 else np.array([d_lo])
    by_level: dict[int, list[tuple[int, FloatArray, float]]] = {}
    for d in sizes:
        lev = max(0, math.floor(math.log2(d / k / _LEVEL_PX[0]))) if d / k > 12 else 0
        f = 1 << lev
        for j, spec in enumerate(specs):
            tmpl = spec.template(spec.diameter_mm * k * f / d)
            tmpl = ndimage.gaussian_filter(tmpl, _SMOOTH_PX, mode="constant")
            if float(np.ptp(tmpl)) > 0:  # a bar thinner than the supersampling can vanish
                by_level.setdefault(f, []).append((j, tmpl, d))
    levels = tuple(
        _Level(f, tuple(t), max(1.0, 0.5 * min(d for _, _, d in t) / (k * f)))
        for f, t in sorted(by_level.items())
    )
    return _Plan(k, levels, specs, adaptive=True, smooth=True)


def _search(
    cr: _CountingReader,
    window: tuple[int, int, int, int],
    plan: _Plan,
    min_score: float,
    count: int,
) -> _Search:
    """Candidates of a mark in a window: NCC peaks of the plan's templates.

    The window is read block-averaged by ``plan.k``; each level block-averages it further. The
    correlation maps of all templates and signs of a level are aligned on the template centre
    and their maximum is searched for peaks; the peaks of all levels are merged (a peak near a
    better one of another level is the same mark at another size).
    """
    r0, r1, c0, c1 = window
    base = cr.decimated(r0, r1, c0, c1, plan.k)
    xs: list[FloatArray] = []
    scores: list[FloatArray] = []
    spec_l: list[NDArray[np.intp]] = []
    sign_l: list[NDArray[np.intp]] = []
    size_l: list[FloatArray] = []
    best = 0.0
    for level in plan.levels:
        f = level.factor
        if f == 1:
            img = base
        else:
            h, w = base.shape[0] // f, base.shape[1] // f
            if h < 4 or w < 4:
                continue
            img = base[: h * f, : w * f].reshape(h, f, w, f).mean(axis=(1, 3))
        kk = plan.k * f
        if plan.smooth:
            img = ndimage.gaussian_filter(img, _SMOOTH_PX, mode="nearest")
        templates = [tp for tp in level.templates if tp[1].shape[0] <= min(img.shape)]
        if not templates:
            continue
        # The best template per pixel (the correlation maps aligned on the template centre).
        best_map = np.full(img.shape, -np.inf)
        which = np.zeros(img.shape, dtype=np.intp)
        pos_map = np.ones(img.shape, dtype=bool)
        corr = _Correlator(img, max(tp[1].shape[0] for tp in templates))
        for ti, (j, tmpl, dpx) in enumerate(templates):
            t = tmpl.shape[0] // 2
            ncc = corr.ncc(tmpl, plan.cache, (f, j, dpx))
            polarity = plan.specs[j].polarity
            view = (slice(t, img.shape[0] - t), slice(t, img.shape[1] - t))
            val = np.abs(ncc) if polarity == "auto" else (ncc if polarity == "bright" else -ncc)
            bm = best_map[view]
            better = val > bm
            np.copyto(bm, val, where=better)
            np.copyto(which[view], ti, where=better)
            np.copyto(
                pos_map[view],
                ncc >= 0 if polarity == "auto" else polarity == "bright",
                where=better,
            )
        spec_of = np.array([tp[0] for tp in templates], dtype=np.intp)
        size_of = np.array([tp[2] for tp in templates])
        spec_map = spec_of[which]
        sign_map = np.where(pos_map, 1, -1).astype(np.intp)
        size_map = size_of[which]
        finite = np.isfinite(best_map)
        if not np.any(finite):
            continue
        best = max(best, float(best_map[finite].max()))
        pk = _peaks(np.where(finite, best_map, -1.0), min_score, max(1, int(level.sep)), count)
        ri, ci = np.rint(pk[:, 0]).astype(np.intp), np.rint(pk[:, 1]).astype(np.intp)
        xs.append(np.column_stack([c0 + kk * (pk[:, 1] + 0.5), r0 + kk * (pk[:, 0] + 0.5)]))
        scores.append(pk[:, 2])
        spec_l.append(spec_map[ri, ci])
        sign_l.append(sign_map[ri, ci])
        size_l.append(size_map[ri, ci])
    e = np.zeros(0, dtype=np.intp)
    if best < min_score or not xs:
        return _Search(np.zeros((0, 2)), np.zeros(0), e, e, max(best, 0.0), np.zeros(0))
    xy, sc = np.concatenate(xs), np.concatenate(scores)
    sp, sg, sz = np.concatenate(spec_l), np.concatenate(sign_l), np.concatenate(size_l)
    if len(xs) > 1:
        # Merge the levels: best first, dropping peaks near a better one. Each level keeps its
        # own best ``count``: small templates match image texture more easily than large ones
        # (a blob of a few pixels is everywhere), so the large marks must not be crowded out;
        # the consistency test sorts them out.
        order = np.argsort(-sc, kind="stable")
        keep: list[int] = []
        for i in order:
            near = [
                q
                for q in keep
                if np.hypot(*(xy[i] - xy[q])) <= 0.3 * min(sz[i], sz[q]) + 2 * plan.k
            ]
            if not near:
                keep.append(int(i))
        idx = np.asarray(keep, dtype=np.intp)
        xy, sc, sp, sg, sz = xy[idx], sc[idx], sp[idx], sg[idx], sz[idx]
    return _Search(xy, sc, sp, sg, best, sz)


def _consensus(
    cand_mark: NDArray[np.intp],
    cand_z: NDArray[np.complex128],
    cand_score: FloatArray,
    w: NDArray[np.complex128],
    zc: complex,
    pr: _Priors,
) -> tuple[complex, complex] | None:
    """Best similarity ``z = a w + b`` from two candidates of different marks (most marks
    with a candidate within tolerance, then the highest sum of scores), within the priors."""
    i, j = np.triu_indices(cand_z.shape[0], k=1)
    sel = cand_mark[i] != cand_mark[j]
    i, j = i[sel], j[sel]
    if i.size == 0:
        return None
    a = (cand_z[j] - cand_z[i]) / (w[cand_mark[j]] - w[cand_mark[i]])
    b = cand_z[i] - a * w[cand_mark[i]]
    s = np.abs(a)
    dth = np.angle(a * np.exp(-1j * pr.rotation))
    ok = (
        (s >= 0.97 / pr.p_hi)
        & (s <= 1.03 / pr.p_lo)
        & (np.abs(dth) <= pr.max_rotation + math.radians(0.5))
        & (np.abs(b - zc) <= 1.5 * (pr.max_offset_mm + pr.tolerance_mm) * s + 4 * pr.k)
    )
    a, b, s = a[ok], b[ok], s[ok]
    if a.size == 0:
        return None
    pred = a[:, None] * w[None, cand_mark] + b[:, None]  # (hyp, candidates)
    inl = np.abs(cand_z[None, :] - pred) <= pr.tolerance_mm * s[:, None]
    # Per hypothesis and mark: the best inlier score (marks counted once).
    order = np.argsort(cand_mark, kind="stable")
    marks_sorted = cand_mark[order]
    starts = np.flatnonzero(np.r_[True, marks_sorted[1:] != marks_sorted[:-1]])
    S = np.where(inl[:, order], cand_score[order][None, :], -np.inf)
    per_mark = np.maximum.reduceat(S, starts, axis=1)
    count = np.sum(np.isfinite(per_mark), axis=1)
    total = np.sum(np.where(np.isfinite(per_mark), per_mark, 0.0), axis=1)
    best = int(np.lexsort((-total, -count))[0])
    return complex(a[best]), complex(b[best])


def _to_z(xy: FloatArray) -> NDArray[np.complex128]:
    z: NDArray[np.complex128] = xy[..., 0] - 1j * xy[..., 1]
    return z


@dataclass
class _Found:
    xy: FloatArray
    cov: FloatArray
    symmetry: float
    score: float
    kind: MarkKind | Literal["learned"]
    sign: int
    diameter_px: float


def _majority_mark(found: dict[int, _Found], pixel_mm: float) -> FiducialMark | None:
    """The scan's own mark: the kind and polarity of the found marks with the highest summed
    score, at the median size of those marks (None when nothing was found)."""
    votes: dict[tuple[str, int], float] = {}
    for f in found.values():
        votes[(f.kind, f.sign)] = votes.get((f.kind, f.sign), 0.0) + f.score
    if not votes:
        return None
    kind, sign = max(votes, key=lambda kv: votes[kv])
    if kind == "learned":
        return None
    size = float(
        np.median([f.diameter_px for f in found.values() if (f.kind, f.sign) == (kind, sign)])
    )
    return FiducialMark(
        kind=cast(MarkKind, kind),
        diameter_mm=size * pixel_mm,
        polarity="bright" if sign > 0 else "dark",
    )


def _diameter_px(plan: _Plan, srch: _Search, j: int, pixel_mm: float) -> float:
    """The candidate's mark diameter (full-resolution px): the size of the template that found
    it (sizes searched), or the given mark's diameter at the fitted pixel size."""
    if plan.adaptive:
        return float(srch.size_px[j])
    return plan.specs[int(srch.spec[j])].diameter_mm / pixel_mm


def _detect_rotation(
    cr: _CountingReader,
    names: tuple[str, ...],
    layout: FloatArray,
    specs: tuple[MarkSpec, ...],
    size_mm: tuple[float, float] | None,
    rotation_deg: int,
    pixel_size_mm: float | None,
    max_rotation_deg: float,
    max_offset_mm: float,
    max_border_mm: float,
    min_score: float,
    min_symmetry: float,
    tolerance_mm: float,
    candidates: int,
    score_spread: float,
    min_score_few: float,
) -> FiducialDetection:
    shape = (cr.rows, cr.cols)
    if size_mm is None:
        diameter = smallest = max(s.diameter_mm for s in specs)
    else:
        smallest, diameter = size_mm
    p_lo, p_hi = _pixel_size_range(
        shape, layout, rotation_deg, smallest, pixel_size_mm, max_border_mm
    )
    if size_mm is None:
        p_mid = 0.5 * (p_lo + p_hi)
        k = max(1, int(diameter / p_mid / 10))
        plan = _fixed_plan(k, (p_lo, p_hi), specs)
    else:
        plan = _adaptive_plan((size_mm[0] / p_hi, size_mm[1] / p_lo), specs)
        k = plan.k
    pr = _Priors(
        p_lo,
        p_hi,
        math.radians(rotation_deg),
        math.radians(max_rotation_deg),
        max_offset_mm,
        tolerance_mm,
        diameter,
        k,
        # Searched sizes: the largest template (two diameters) must fit about the mark.
        1.05 if plan.adaptive else 0.7,
    )
    w = layout[:, 0] + 1j * layout[:, 1]
    zc = complex(cr.cols / 2, -cr.rows / 2)
    windows = _windows(shape, w, pr)
    reasons: dict[int, str] = {}
    searches: dict[int, _Search] = {}
    for m, win in enumerate(windows):
        if win is None:
            reasons[m] = "its search window lies outside the scan"
            continue
        searches[m] = _search(cr, win, plan, min_score, candidates)
        if searches[m].score.size == 0:
            reasons[m] = (
                f"no mark-like peak in its window (best correlation {searches[m].best:.2f} "
                f"below min_score {min_score:g})"
            )
    cm = np.concatenate(
        [np.full(s.score.size, m, dtype=np.intp) for m, s in searches.items()]
        + [np.zeros(0, np.intp)]
    )
    cxy = np.concatenate([s.xy for s in searches.values()] + [np.zeros((0, 2))])
    csc = np.concatenate([s.score for s in searches.values()] + [np.zeros(0)])
    cid = np.concatenate(
        [np.arange(s.score.size, dtype=np.intp) for s in searches.values()] + [np.zeros(0, np.intp)]
    )
    # The marks of one camera look alike: candidates much weaker than the best one in the scan
    # are image texture, not marks.
    pool_min = max(min_score, float(csc.max()) - score_spread) if csc.size else min_score
    keep = csc >= pool_min
    for m, srch in searches.items():
        if m not in reasons and not np.any(keep[cm == m]):
            reasons[m] = (
                f"its best candidate (correlation {float(srch.score.max()):.2f}) is much weaker "
                f"than the best mark of the scan ({float(csc.max()):.2f}; score_spread "
                f"{score_spread:g})"
            )
    cm, cxy, csc, cid = cm[keep], cxy[keep], csc[keep], cid[keep]
    hyp = _consensus(cm, _to_z(cxy), csc, w, zc, pr) if cm.size else None
    found: dict[int, _Found] = {}
    if hyp is None:
        for m in searches:
            if m not in reasons:
                reasons[m] = (
                    "candidates found, but no two marks agree with the layout and the priors "
                    "(scale, rotation, offset), so none can be verified"
                )
    else:
        a, b = hyp
        pred = a * w + b
        tol_px = tolerance_mm * abs(a)
        d = np.abs(_to_z(cxy) - pred[cm])
        for m, srch in searches.items():
            if m in reasons:
                continue
            mine = np.flatnonzero((cm == m) & (d <= tol_px))
            if mine.size == 0:
                near = float(d[cm == m].min()) / abs(a)
                reasons[m] = (
                    f"no candidate agrees with the layout (the nearest is {near:.2f} mm from "
                    f"the predicted position, tolerance {tolerance_mm:g} mm)"
                )
                continue
            c = mine[np.argmax(csc[mine])]
            j = int(cid[c])
            _accept(
                cr,
                m,
                srch.xy[j],
                float(srch.score[j]),
                plan.specs[int(srch.spec[j])].kind,
                int(srch.sign[j]),
                _diameter_px(plan, srch, j, 1.0 / abs(a)),
                k,
                min_symmetry,
                found,
                reasons,
            )
    sim = _check_similarity(names, layout, found, reasons, tolerance_mm)
    if sim is not None:
        # Second chance for marks not found above: a small window about the prediction. When
        # the sizes were searched, every mark is searched again there with the scan's own mark
        # (the marks of one camera look alike): the kind and polarity that found most of them,
        # at their median size, so that each is refined and reported as the same mark.
        p_fit = sim.transform.scale
        plan2, k2, diameter2 = plan, k, diameter
        if plan.adaptive:
            own = _majority_mark(found, p_fit)
            if own is not None:
                k2 = max(1, int(own.diameter_mm / p_fit / 10))
                plan2 = _fixed_plan(k2, (p_fit, p_fit), (own,), smooth=True)
                diameter2 = own.diameter_mm
        for m in range(len(names)):
            if windows[m] is None or (m in found and plan2 is plan):
                continue
            pz = sim.inverse().apply(layout[m : m + 1])[0]
            pxy = np.array([pz[0], -pz[1]])
            # The window holds the template (two diameters) at every position within the
            # tolerance (given marks: as before, 0.7 diameters).
            margin = 1.05 if plan.adaptive else 0.7
            half = (tolerance_mm + margin * diameter2) / p_fit + 2 * k2 + 2
            r0, r1 = max(0, int(pxy[1] - half)), min(cr.rows, (math.ceil(pxy[1] + half)))
            c0, c1 = max(0, int(pxy[0] - half)), min(cr.cols, (math.ceil(pxy[0] + half)))
            if r1 - r0 < 4 * k2 or c1 - c0 < 4 * k2:
                continue
            # The scan's own mark, about a predicted position: the texture filter is moot.
            floor = min_score if plan2 is not plan else pool_min
            srch = _search(cr, (r0, r1, c0, c1), plan2, floor, 1)
            if srch.score.size == 0:
                continue
            trial: dict[int, _Found] = {}
            trial_reasons: dict[int, str] = {}
            _accept(
                cr,
                m,
                srch.xy[0],
                float(srch.score[0]),
                plan2.specs[int(srch.spec[0])].kind,
                int(srch.sign[0]),
                _diameter_px(plan2, srch, 0, p_fit),
                k2,
                min_symmetry,
                trial,
                trial_reasons,
            )
            if m in trial:
                v = layout[m] - sim.apply(np.array([[trial[m].xy[0], -trial[m].xy[1]]]))[0]
                if float(np.hypot(*v)) <= tolerance_mm:
                    found[m] = trial[m]
                    reasons.pop(m, None)
        sim = _check_similarity(names, layout, found, reasons, tolerance_mm)
    if 2 <= len(found) < 4:
        # Two or three marks agreeing with the layout can be chance agreement of texture peaks
        # (the priors leave that room); they must each look like a mark.
        weak = [m for m, f in found.items() if f.score < min_score_few]
        agree = len(found)
        for m in weak:
            reasons[m] = (
                f"only {agree} marks agree with the layout, too few to rule out chance "
                f"agreement of image texture, and this one's correlation {found[m].score:.2f} "
                f"is below min_score_few {min_score_few:g}"
            )
            del found[m]
        if weak:
            sim = _check_similarity(names, layout, found, reasons, tolerance_mm)
    return _result(
        names, layout, windows, searches, found, reasons, sim, rotation_deg, specs, cr, shape
    )


def _accept(
    cr: _CountingReader,
    m: int,
    xy: FloatArray,
    score: float,
    kind: MarkKind | Literal["learned"],
    sign: int,
    diameter_px: float,
    k: int,
    min_symmetry: float,
    found: dict[int, _Found],
    reasons: dict[int, str],
) -> None:
    """Refine a candidate and record it as found, or record why not."""
    try:
        pos, cov, sym = _refine(cr, xy, diameter_px, k)
    except _RefineFailed as exc:
        reasons[m] = f"sub-pixel refinement failed: {exc}"
        return
    if sym < min_symmetry:
        reasons[m] = f"the candidate is not point-symmetric (symmetry {sym:.2f} < {min_symmetry:g})"
        return
    found[m] = _Found(pos, cov, sym, score, kind, sign, diameter_px)


def _check_similarity(
    names: tuple[str, ...],
    layout: FloatArray,
    found: dict[int, _Found],
    reasons: dict[int, str],
    tolerance_mm: float,
) -> Transform2DFit | None:
    """Similarity (col, -row) -> mm of the found marks; drop marks beyond the tolerance,
    the largest first, while at least three remain."""
    while len(found) >= 2:
        idx = sorted(found)
        src = np.array([[found[m].xy[0], -found[m].xy[1]] for m in idx])
        fit = fit_transform2d("similarity", source=src, target=layout[idx])
        v = np.hypot(fit.residuals[:, 0], fit.residuals[:, 1])
        worst = int(np.argmax(v))
        if v[worst] <= tolerance_mm or len(found) < 3:
            return fit
        m = idx[worst]
        reasons[m] = (
            f"{v[worst]:.2f} mm off the similarity fit of the other marks (tolerance "
            f"{tolerance_mm:g} mm)"
        )
        del found[m]
    return None


def _result(
    names: tuple[str, ...],
    layout: FloatArray,
    windows: list[tuple[int, int, int, int] | None],
    searches: dict[int, _Search],
    found: dict[int, _Found],
    reasons: dict[int, str],
    sim: Transform2DFit | None,
    rotation_deg: int,
    specs: tuple[MarkSpec, ...],
    cr: _CountingReader,
    shape: tuple[int, int],
) -> FiducialDetection:
    if sim is None and len(found) == 1:
        (m,) = found
        reasons[m] = (
            f"a candidate was found (correlation {found[m].score:.2f}), but no second mark to "
            "verify it against the layout"
        )
        found.clear()
    diags = []
    marks: dict[str, tuple[float, float]] = {}
    missing: dict[str, str] = {}
    for m, name in enumerate(names):
        if m in found:
            f = found[m]
            marks[name] = (float(f.xy[0]), float(f.xy[1]))
            res = None
            if sim is not None:
                v = layout[m] - sim.apply(np.array([[f.xy[0], -f.xy[1]]]))[0]
                res = float(np.hypot(*v))
            sd = np.sqrt(np.abs(np.diag(f.cov)))
            diags.append(
                MarkDiagnostics(
                    mark=name,
                    found=True,
                    window=windows[m],
                    score=f.score,
                    kind=f.kind,
                    polarity="bright" if f.sign > 0 else "dark",
                    diameter_mm=None if sim is None else f.diameter_px * sim.transform.scale,
                    sigma_px=(float(sd[0]), float(sd[1])),
                    symmetry=f.symmetry,
                    residual_mm=res,
                )
            )
        else:
            reason = reasons.get(m, "not found")
            missing[name] = reason
            srch = searches.get(m)
            best = float(srch.score[0]) if srch is not None and srch.score.size else None
            diags.append(
                MarkDiagnostics(
                    mark=name, found=False, reason=reason, window=windows[m], score=best
                )
            )
    return FiducialDetection(
        marks=marks,
        missing=missing,
        diagnostics=tuple(diags),
        pixel_size_mm=None if sim is None else sim.transform.scale,
        scan_rotation_deg=rotation_deg,
        similarity=None if sim is None else sim.transform,
        pixels_read=cr.pixels_read,
        image_shape=shape,
    )


def detect_fiducials(
    image: object,
    *,
    fiducials_mm: Mapping[str, ArrayLike] | Mapping[int, ArrayLike],
    pixel_size_mm: float | None = None,
    mark: MarkSpec | Sequence[MarkSpec] | None = None,
    mark_size_mm: tuple[float, float] = DEFAULT_MARK_SIZE_MM,
    scan_rotation_deg: int | None = 0,
    max_rotation_deg: float = 3.0,
    max_offset_mm: float = 5.0,
    max_border_mm: float = 25.0,
    min_score: float = 0.5,
    min_symmetry: float = 0.5,
    tolerance_mm: float = 0.5,
    candidates: int = 5,
    score_spread: float = 0.2,
    min_score_few: float = 0.8,
) -> FiducialDetection:
    """Find the fiducial marks of a film scan to sub-pixel, reading only windows of it.

    Parameters
    ----------
    image : array (rows, cols[, channels]) or WindowReader
        The scan; arrays and ``numpy.memmap`` are wrapped in :class:`ArrayWindowReader`. Any
        numeric dtype (8 or 16 bit, float); colour channels are averaged.
    fiducials_mm : mapping id -> (x, y)
        The calibrated fiducial coordinates (image frame, mm), e.g.
        ``CameraCalibration.fiducials_mm``.
    pixel_size_mm : float, optional
        Scan pixel size (mm); bracketed from the image size when omitted (module docstring).
    mark : FiducialMark, LearnedMark or a sequence of them, optional
        Expected marks, at their size. By default (None) the size is searched too: every kind
        of :class:`FiducialMark` (dot, cross, ring with a dot, ring, cross in a ring, square),
        either polarity, at diameters ``2^(1/3)`` apart across ``mark_size_mm`` (a scale-space
        search, module docstring). Giving the camera's own mark (e.g. one learned from an
        earlier scan, :func:`learn_mark`) is faster and more selective.
    mark_size_mm : (min, max)
        Range of mark diameters searched when ``mark`` is None (mm).
    scan_rotation_deg : {0, 90, 180, 270} or None
        Counter-clockwise rotation of the film in the scan (0: x' to the right, y' up). None
        tries all four; see Raises.
    max_rotation_deg, max_offset_mm : float
        Priors: the film's rotation from ``scan_rotation_deg`` and the offset of its centre
        from the scan centre.
    max_border_mm : float
        Largest margin of the scan beyond the fiducial layout per side (scale bracket when
        ``pixel_size_mm`` is None).
    min_score : float
        Smallest normalised cross-correlation of a candidate.
    min_symmetry : float
        Smallest point-symmetry score of a refined mark (see :class:`MarkDiagnostics`).
    tolerance_mm : float
        Largest distance of a mark from the similarity fit of the others (gross errors only; the
        interior orientation's own test is :func:`~.interior.fit_interior`'s).
    candidates : int
        Candidates kept per mark for the consistency test (per octave of sizes when the sizes
        are searched).
    score_spread : float
        Candidates scoring more than this below the best candidate of the scan are taken for
        image texture (the marks of one camera look alike).
    min_score_few : float
        When only two or three marks agree with the layout (chance agreement of texture peaks
        cannot be ruled out by geometry alone), each must score at least this.

    Returns
    -------
    FiducialDetection
        A mapping ``{id: (col, row)}`` of the marks found, with ``missing`` (why each other mark
        is missing) and per-mark diagnostics.

    Raises
    ------
    ShapeMismatch
        Bad image, layout or options (named).
    DegenerateConfiguration
        ``scan_rotation_deg=None`` and two scan rotations explain the marks equally well (a
        layout symmetric under that rotation): the caller must say how the film was scanned.

    Notes
    -----
    Method and sources: module docstring. Missing marks are never guessed: a blank scan
    returns an empty mapping; :func:`~.interior.fit_interior` then raises
    :class:`TooFewPoints` naming what was found.
    """
    cr = _CountingReader(as_window_reader(image))
    if cr.rows < 16 or cr.cols < 16:
        raise ShapeMismatch(f"image: {cr.rows} x {cr.cols} px is too small to hold a film frame")
    names, layout = fiducial_layout(fiducials_mm)
    if len(names) < 2:
        raise TooFewPoints(f"fiducials_mm: {len(names)} mark given, at least 2 needed")
    specs = _default_marks(mark)
    size_mm: tuple[float, float] | None = None
    if mark is None:
        lo = positive_scalar("mark_size_mm", mark_size_mm[0])
        hi = positive_scalar("mark_size_mm", mark_size_mm[1])
        if hi < lo:
            raise ShapeMismatch(f"mark_size_mm: expected (min, max), got {mark_size_mm}")
        size_mm = (lo, hi)
    for nm, val in (
        ("max_rotation_deg", max_rotation_deg),
        ("max_offset_mm", max_offset_mm),
        ("max_border_mm", max_border_mm),
        ("tolerance_mm", tolerance_mm),
    ):
        v = float(as_float_array(nm, val))
        if v < 0:
            raise ShapeMismatch(f"{nm}: must be >= 0, got {v}")
    for nm, val in (
        ("min_score", min_score),
        ("min_score_few", min_score_few),
        ("min_symmetry", min_symmetry),
        ("score_spread", score_spread),
    ):
        if not 0 < val <= 1:
            raise ShapeMismatch(f"{nm}: must be in (0, 1], got {val}")
    if candidates < 1:
        raise ShapeMismatch(f"candidates: must be >= 1, got {candidates}")
    if scan_rotation_deg is not None and scan_rotation_deg not in (0, 90, 180, 270):
        raise ShapeMismatch(
            f"scan_rotation_deg: expected 0, 90, 180, 270 or None, got {scan_rotation_deg!r}"
        )
    rotations = (0, 90, 180, 270) if scan_rotation_deg is None else (int(scan_rotation_deg),)
    args = (
        max_rotation_deg,
        max_offset_mm,
        max_border_mm,
        min_score,
        min_symmetry,
        tolerance_mm,
        candidates,
        score_spread,
        min_score_few,
    )
    results = [
        _detect_rotation(cr, names, layout, specs, size_mm, rot, pixel_size_mm, *args)
        for rot in rotations
    ]
    if len(results) == 1:
        return results[0]
    return _choose_rotation(results, layout, names)


def learn_mark(
    image: object,
    *,
    marks_px: Mapping[str, ArrayLike],
    pixel_size_mm: float,
    mark_size_mm: tuple[float, float] = DEFAULT_MARK_SIZE_MM,
    diameter_mm: float | None = None,
    polarity: Literal["dark", "bright"] | None = None,
    source: str = "",
) -> LearnedMark:
    """Cut a camera's fiducial mark out of a scan at known mark positions (a template learned
    from the scan itself).

    At each given position (measured by a user, or found by :func:`detect_fiducials`):

    1. the scale-adaptive search of :func:`detect_fiducials` in a window of the largest mark
       size about it gives the mark's size and polarity (the best candidate within a third of
       its size of the position; the median size and the majority polarity over the marks);
    2. the centre is the mark's centre of point symmetry (as in detection) when that converges
       within a fifth of the size of the position, else the position as given;
    3. the windows of two diameters about the centres are resampled on a common grid of the
       scan's pixel (cubic spline, Unser 1999) and their median is taken; it is scaled so that
       the surround (the median of the ring at 0.75-1 diameter) is 0 and the mark (the 99th
       percentile of the deviation, in the mark's polarity) is 1.

    Parameters
    ----------
    image : array or WindowReader
        The scan.
    marks_px : mapping id -> (col, row)
        Positions of at least one mark (COLMAP pixel convention).
    pixel_size_mm : float
        The scan's pixel size (e.g. from the fit of the marks to the calibrated layout).
    mark_size_mm : (min, max)
        Range of mark diameters searched (mm).
    diameter_mm, polarity : optional
        The mark's size and polarity when known (e.g. from :class:`MarkDiagnostics` of a
        detection): step 1 is skipped when both are given.
    source : str
        Recorded in :attr:`LearnedMark.source`.

    Returns
    -------
    LearnedMark

    Raises
    ------
    ShapeMismatch
        Bad image, positions or options (named).
    DegenerateConfiguration
        No mark-like structure at a given position (the mark named).
    """
    cr = _CountingReader(as_window_reader(image))
    p = positive_scalar("pixel_size_mm", pixel_size_mm)
    if not isinstance(marks_px, Mapping) or not marks_px:
        raise ShapeMismatch("marks_px: expected a non-empty mapping {mark id: (col, row)}")
    names = [str(k) for k in marks_px]
    xy = as_points("marks_px", cast(ArrayLike, [marks_px[k] for k in marks_px]), 2)
    lo = positive_scalar("mark_size_mm", mark_size_mm[0])
    hi = positive_scalar("mark_size_mm", mark_size_mm[1])
    if hi < lo:
        raise ShapeMismatch(f"mark_size_mm: expected (min, max), got {mark_size_mm}")
    plan = _adaptive_plan((lo / p, hi / p), _default_marks(None))
    sizes: list[float] = []
    signs: list[int] = []
    if diameter_mm is not None and polarity is not None:
        sizes = [positive_scalar("diameter_mm", diameter_mm) / p]
        if polarity not in ("dark", "bright"):
            raise ShapeMismatch(f"polarity: expected dark or bright, got {polarity!r}")
        signs = [1 if polarity == "bright" else -1]
        names, xy = names[:0], xy[:0]  # nothing to search
    for name, c in zip(names, xy, strict=True):  # a loop over the (few) marks
        half = math.ceil(1.2 * hi / p) + 2 * plan.k + 4
        r0, r1 = max(0, int(c[1]) - half), min(cr.rows, int(c[1]) + half + 1)
        c0, c1 = max(0, int(c[0]) - half), min(cr.cols, int(c[0]) + half + 1)
        if r1 - r0 < 8 or c1 - c0 < 8:
            raise ShapeMismatch(f"marks_px: mark {name} at {tuple(c)} lies outside the scan")
        srch = _search(cr, (r0, r1, c0, c1), plan, 0.05, 10)
        d = np.hypot(*(srch.xy - c).T) if srch.score.size else np.zeros(0)
        near = np.flatnonzero(d <= srch.size_px / 3 + 2 * plan.k + 1)
        if near.size == 0:
            raise DegenerateConfiguration(
                f"marks_px: no mark-like structure at mark {name} ({c[0]:.1f}, {c[1]:.1f}); "
                "is the position right?"
            )
        j = near[np.argmax(srch.score[near])]
        sizes.append(float(srch.size_px[j]))
        signs.append(int(srch.sign[j]))
    d_px = float(np.median(sizes))
    sign = 1 if sum(signs) > 0 else -1
    t = math.ceil(d_px) + 2
    g = np.arange(-t, t + 1, dtype=np.float64)
    gx, gy = np.meshgrid(g, g)
    stack = []
    xy = as_points("marks_px", cast(ArrayLike, [marks_px[k] for k in marks_px]), 2)
    for c in xy:  # a loop over the marks: centre, then resample about it
        centre = c
        try:
            pos, _, _ = _refine(cr, c, d_px, max(1, int(d_px / 10)))
            if float(np.hypot(*(pos - c))) <= 0.2 * d_px + 1:
                centre = pos
        except _RefineFailed:
            pass
        half = t + 4
        ci, ri = math.floor(centre[0]), math.floor(centre[1])
        r0, r1 = ri - half, ri + half + 1
        c0, c1 = ci - half, ci + half + 1
        if r0 < 0 or c0 < 0 or r1 > cr.rows or c1 > cr.cols:
            continue
        patch = np.asarray(cr.gray(r0, r1, c0, c1), dtype=np.float64)
        coef = ndimage.spline_filter(patch, order=3, mode="mirror")
        rr = centre[1] - 0.5 - r0 + gy
        cc = centre[0] - 0.5 - c0 + gx
        stack.append(
            ndimage.map_coordinates(coef, [rr, cc], order=3, prefilter=False, mode="mirror")
        )
    if not stack:
        raise DegenerateConfiguration("marks_px: every mark lies too close to the scan's edge")
    mean = np.median(np.stack(stack), axis=0)
    r = np.hypot(gx, gy)
    ring = (r >= 0.75 * d_px) & (r <= 1.0 * d_px)
    surround = float(np.median(mean[ring])) if np.any(ring) else float(np.median(mean))
    dev = sign * (mean - surround)
    level = float(np.percentile(dev[r <= 0.55 * d_px], 99))
    if not level > 0:
        raise DegenerateConfiguration("marks_px: the marks show no contrast to their surround")
    return LearnedMark(
        image=dev / level,
        pixel_mm=p,
        diameter_mm=d_px * p,
        polarity="bright" if sign > 0 else "dark",
        source=source,
    )


def _choose_rotation(
    results: list[FiducialDetection], layout: FloatArray, names: tuple[str, ...]
) -> FiducialDetection:
    """The scan rotation whose marks fit the layout best: most marks, then the smallest RMS of
    an affine fit; refuses when the best two are not clearly apart (RMS ratio < 3)."""

    def rms(r: FiducialDetection) -> float:
        if len(r) < 4:
            return math.inf
        idx = [names.index(k) for k in r]
        src = np.array([[c, -rr] for c, rr in r.values()])
        fit = fit_transform2d("affine", source=src, target=layout[idx])
        return float(np.sqrt(np.mean(fit.residuals**2)))

    n = [len(r) for r in results]
    top = [r for r in results if len(r) == max(n)]
    if max(n) == 0 or len(top) == 1:
        return top[0]
    ranked = sorted(top, key=rms)
    r0, r1 = rms(ranked[0]), rms(ranked[1])
    if not (r0 * 3 < r1):
        raise DegenerateConfiguration(
            f"scan_rotation_deg: rotations {ranked[0].scan_rotation_deg} and "
            f"{ranked[1].scan_rotation_deg} deg both find {max(n)} marks (affine RMS "
            f"{r0 * 1000:.1f} and {r1 * 1000:.1f} um); the layout cannot tell them apart, "
            "pass scan_rotation_deg"
        )
    return ranked[0]
