"""The pycolmap boundary: SIFT features, matching and incremental mapping (pycolmap 4.2).

This is the only module of the project that imports :mod:`pycolmap` (pyproject's import
contracts). Everything that leaves it is plain Python, numpy arrays and frozen dataclasses; no
pycolmap object crosses the boundary, and every pycolmap failure is translated into a
:class:`ColmapError` subclass that names the images concerned.

Stages
------
:func:`extract_features`
    Writes the cameras (one per ``camera_key``, e.g. one per film scan), the images and their
    trivial rigs and frames into a new COLMAP database, then runs CPU SIFT on all images at full
    resolution (pycolmap's default would downscale to 3200 px, PITFALLS.md) with the masks.
:func:`transform_keypoints`
    Optionally maps the keypoints in the database through per-image pixel transforms (e.g. to
    a distortion-free virtual pinhole image), between extraction and matching.
:func:`match`
    Builds the image pairs itself (exhaustive, sequential in the given strip order, or spatial
    from approximate positions), writes them as a pair list and lets pycolmap match and verify
    them (``match_image_pairs``).
:func:`reconstruct`
    Incremental mapping with every camera fixed (``ba_refine_*`` and the mapper's
    ``abs_pose_refine_*`` off, all cameras in ``constant_cameras``) but those named in
    ``MapperOptions.refine_cameras`` (refined in every bundle adjustment), and the
    structure-less registration fallback off (PITFALLS.md); the largest model is kept, images
    left out of it with a verified pair to it are registered by a second mapping continuing
    from it with lower thresholds (``join_weak_parts``), every registered image is checked for
    enough 3D points, and every image that is not in the result is named with a reason.

Conventions
-----------
- Pixel coordinates are COLMAP's: the centre of the top-left pixel is (0.5, 0.5), x to the
  right, y down, as in CONVENTIONS.md. pycolmap's SIFT keypoints use this convention (COLMAP's
  ``sift.cc`` adds 0.5 to VLFeat's positions; the tests check it on Gaussian blobs at known
  sub-pixel centres, mean offset 0.001 px).
- Poses are ``cam_from_world``: ``x_cam = R_cw @ X + t``, camera x right, y down, z forward;
  the projection centre is ``C = -R_cw.T @ t``. ``R_image_to_object = R_cw.T @ diag(1, -1, -1)``
  (CONVENTIONS.md, Rotation). ``Rotation3d.quat`` is xyzw; the matrix is taken from
  ``Rotation3d.matrix()``, so no quaternion order enters here.

Cancellation
------------
Each function takes ``cancel``, a callable returning True once the job is cancelled. It is
polled before and after every pycolmap call and, while pycolmap runs, from a helper thread
(every 50 ms) that then cancels the pycolmap ``CancellationToken`` passed to the call. So
``cancel`` must be callable from another thread (read a flag or an Event, or open its own
database connection). pycolmap checks its token once a second in extraction and matching and
stops after the images or the block of pairs in progress; the mapper checks it between
registrations (measured on 800 x 600 images, 2 cores: mapping stops 3-9 ms after ``cancel``
says so, matching after 0.5-1.0 s, extraction after 0.4-1.3 s with coarse SIFT and 2-3.3 s
with the default upsampled first octave, i.e. up to a second plus the SIFT time of the images
in progress: about 7 s for a 12 MP image). Every cancellation raises
:class:`Cancelled` (the pipeline's, :mod:`workers.errors`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NoReturn, Protocol, TypeVar

import numpy as np
import pycolmap
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .errors import Cancelled, InputError, PipelineError

__all__ = [
    "CancelCheck",
    "Cancelled",
    "ColmapCamera",
    "ColmapDatabaseError",
    "ColmapError",
    "ColmapInputError",
    "ExtractionReport",
    "FeatureExtractionError",
    "FeatureOptions",
    "ImageInput",
    "KeypointTransform",
    "MapperOptions",
    "MappingError",
    "MatchOptions",
    "MatchReport",
    "MatchingError",
    "NoModelError",
    "ProgressCallback",
    "Reconstruction",
    "RegisteredImage",
    "camera_cam_from_img",
    "camera_img_from_cam",
    "colmap_versions",
    "extract_features",
    "match",
    "reconstruct",
    "transform_keypoints",
    "write_mask",
]

CancelCheck = Callable[[], bool]
MatchStrategy = Literal["exhaustive", "sequential", "spatial"]
IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
_G = TypeVar("_G", bound=np.generic)

# Two-view geometries that the mapper uses (COLMAP's TwoViewGeometry::ConfigurationType).
_USABLE_CONFIGS = frozenset(
    {
        int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED),
        int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED),
        int(pycolmap.TwoViewGeometryConfiguration.PLANAR),
        int(pycolmap.TwoViewGeometryConfiguration.PANORAMIC),
        int(pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC),
        int(pycolmap.TwoViewGeometryConfiguration.MULTIPLE),
        int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED_RIG),
    }
)
_WATCH_INTERVAL_S = 0.05


# ----------------------------------------------------------------------------- errors


class ColmapError(PipelineError):
    """pycolmap (feature extraction, matching, mapping) failed; the message names the images."""

    code = "colmap_failed"


class ColmapInputError(ColmapError, InputError):
    """A bad argument or input file: unknown camera key, missing image, mask of the wrong size,
    image name with white space, unknown image in ``order`` or ``positions``, ..."""

    code = "bad_input"


class ColmapDatabaseError(ColmapError):
    """The COLMAP database cannot be created, opened or read (or already exists)."""

    code = "colmap_database"


class FeatureExtractionError(ColmapError):
    """SIFT extraction failed for one or more images (named, with the reason)."""

    code = "feature_extraction_failed"


class MatchingError(ColmapError):
    """Matching or geometric verification failed inside pycolmap."""

    code = "matching_failed"


class MappingError(ColmapError):
    """Incremental mapping failed inside pycolmap."""

    code = "mapping_failed"


class NoModelError(MappingError):
    """No usable model: too few images with verified pairs, no initial pair, or too few images
    left after the 3D-point check."""

    code = "no_model"


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class ColmapCamera:
    """A COLMAP camera: model name, image size and parameters (pixels, COLMAP convention).

    Usually :func:`service.photogrammetry.distortion.approximate_colmap_camera`'s result
    (:meth:`from_approximation`); it is a stand-in for matching and the first orientation
    only and is held fixed in the mapping, unless its id is in
    :attr:`MapperOptions.refine_cameras` (a camera without a protocol).
    """

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in pycolmap.CameraModelId.__members__ or self.model == "INVALID":
            raise ColmapInputError(f"camera model {self.model!r} is not a COLMAP camera model")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ColmapInputError(f"camera size {self.width} x {self.height} is not positive")
        p = np.asarray(self.params, dtype=np.float64)
        if p.ndim != 1 or not np.all(np.isfinite(p)):
            raise ColmapInputError(f"camera params {self.params!r}: not a finite 1-D list")
        if not _to_pycolmap_camera(self).verify_params():
            raise ColmapInputError(
                f"camera params {self.params!r}: wrong number for model {self.model}"
            )

    @classmethod
    def from_approximation(cls, approximation: _HasColmapCamera) -> ColmapCamera:
        """From :class:`~service.photogrammetry.distortion.ColmapCameraApproximation`."""
        return cls(
            model=str(approximation.model),
            width=int(approximation.width),
            height=int(approximation.height),
            params=tuple(float(p) for p in approximation.params),
        )


class _HasColmapCamera(Protocol):
    @property
    def model(self) -> str: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def params(self) -> tuple[float, ...]: ...


@dataclass(frozen=True)
class ImageInput:
    """One image for :func:`extract_features`.

    Attributes
    ----------
    name : str
        The image's name in the database and in every result; the file is ``image_dir / name``
        (a relative path; no white space, since COLMAP's pair lists are space-separated).
    path : Path
        The image file; must be ``image_dir / name``.
    camera_key : str
        Key into the ``cameras`` mapping (one camera per key; a film scan may have its own).
    mask_path : Path, optional
        A single-channel image of the same size: 0 = no features there, anything else = use.
        Any format pycolmap reads; it is copied as COLMAP wants it (``<mask dir>/<name>.png``).
        :func:`write_mask` writes one from an array (e.g. ``interior.feature_mask``).
    """

    name: str
    path: Path
    camera_key: str
    mask_path: Path | None = None


@dataclass(frozen=True)
class FeatureOptions:
    """SIFT options (pycolmap ``FeatureExtractionOptions`` / ``SiftExtractionOptions``).

    Attributes
    ----------
    max_image_size : int, optional
        Downscale images larger than this (px, longest side). None (default): full resolution
        (the longest side of the largest camera; pycolmap's own default is 3200 px).
    max_features : int
        ``sift.max_num_features``: the number of detections kept. With up to
        ``max_orientations`` orientations per detection the number of keypoints can exceed it
        (up to about 1.6 x on the test images).
    min_keypoints : int
        Images with fewer keypoints are named in :attr:`ExtractionReport.weak_images`.
    first_octave, peak_threshold, max_orientations : SIFT detector settings (COLMAP
        defaults: -1, i.e. upsampled once, 0.02 / 3, 2).
    num_threads : int
        Extraction threads (-1: all cores). CPU only.
    """

    max_image_size: int | None = None
    max_features: int = 8192
    min_keypoints: int = 100
    first_octave: int = -1
    peak_threshold: float = 0.02 / 3
    max_orientations: int = 2
    num_threads: int = -1


@dataclass(frozen=True)
class MatchOptions:
    """Matching, verification and pair selection options.

    Attributes
    ----------
    max_ratio, max_distance, cross_check, max_num_matches, guided_matching :
        pycolmap ``SiftMatchingOptions`` / ``FeatureMatchingOptions`` (Lowe ratio 0.8,
        descriptor distance 0.7, mutual nearest neighbours, 32768, off).
    min_num_inliers : int
        A pair is verified with at least this many inliers (``TwoViewGeometryOptions``).
    max_error : float
        RANSAC threshold (px).
    overlap : int
        Sequential: each image is paired with the next ``overlap`` images of ``order``.
    max_neighbours : int
        Spatial: each image is paired with up to this many nearest images ...
    max_pair_distance : float, optional
        ... no further than this (units of ``positions``; None: no limit).
    ignore_z : bool
        Spatial: distances in x, y only.
    block_size : int
        Pairs per pycolmap matching block (pycolmap looks at its cancellation token between
        blocks).
    num_threads : int
        -1: all cores. CPU only.
    """

    max_ratio: float = 0.8
    max_distance: float = 0.7
    cross_check: bool = True
    max_num_matches: int = 32768
    guided_matching: bool = False
    min_num_inliers: int = 15
    max_error: float = 4.0
    overlap: int = 10
    max_neighbours: int = 20
    max_pair_distance: float | None = None
    ignore_z: bool = False
    block_size: int = 50
    num_threads: int = -1


@dataclass(frozen=True)
class MapperOptions:
    """Incremental mapping options (the cameras are always held fixed).

    Attributes
    ----------
    min_points_per_image : int
        A registered image with fewer 3D points is deregistered and named (PITFALLS.md).
    min_model_size : int
        pycolmap discards models with fewer registered images (its default, 10, made whole
        strip ends vanish, PITFALLS.md); smaller models are reported, not kept.
    multiple_models : bool
        Let pycolmap start further models from the images left over.
    init_min_num_inliers, abs_pose_min_num_inliers, abs_pose_max_error, filter_max_reproj_error,
    min_num_matches : pycolmap ``IncrementalMapperOptions`` / ``IncrementalPipelineOptions``
        (defaults 100, 30, 12 px, 4 px, 15).
    random_seed : int
        Seed of pycolmap's RANSAC (>= 0: reproducible up to thread scheduling).
    num_threads : int
        -1: all cores.
    refine_cameras : tuple of int
        COLMAP camera ids whose intrinsics the mapping refines (cameras without a protocol:
        focal length and the model's distortion in every bundle adjustment, the principal
        point with ``refine_principal_point``); every other camera is held fixed
        (``constant_cameras``). The mapper's absolute-pose refinement of the intrinsics
        stays off: it would move a fixed camera at its first registration.
    refine_focal_length, refine_principal_point : bool
        ``ba_refine_focal_length`` and ``ba_refine_principal_point`` for ``refine_cameras``
        (COLMAP's defaults: on, off); the distortion (``ba_refine_extra_params``) is always
        refined for them.
    join_weak_parts : bool
        After the first mapping, images left out of the kept model (in a separate small model,
        or unregistered) that have verified pairs with its images are registered into it by a
        second incremental mapping that continues from the kept model with the lowered
        thresholds below (:attr:`Reconstruction.joined` names them).
    join_abs_pose_min_num_inliers, join_abs_pose_min_inlier_ratio, join_min_num_matches :
        The thresholds of that second mapping (first pass: 30, 0.25, 15). The 3D-point check
        (``min_points_per_image``) applies to the joined images as to all others.
    join_min_common_points, join_sim3_max_error :
        A separate model is first carried into the kept one by a similarity fitted to their
        common tie points: at least this many inliers, within this fraction of the median
        camera-to-point distance (``_join_weak_parts``).
    """

    min_points_per_image: int = 30
    min_model_size: int = 3
    multiple_models: bool = True
    init_min_num_inliers: int = 100
    abs_pose_min_num_inliers: int = 30
    abs_pose_max_error: float = 12.0
    filter_max_reproj_error: float = 4.0
    min_num_matches: int = 15
    random_seed: int = 0
    num_threads: int = -1
    refine_cameras: tuple[int, ...] = ()
    refine_focal_length: bool = True
    refine_principal_point: bool = False
    join_weak_parts: bool = True
    join_abs_pose_min_num_inliers: int = 12
    join_abs_pose_min_inlier_ratio: float = 0.1
    join_min_num_matches: int = 10
    join_min_common_points: int = 6
    join_sim3_max_error: float = 0.005


# ----------------------------------------------------------------------------- results


def _ro(arr: NDArray[_G]) -> NDArray[_G]:
    """A read-only copy that keeps the dtype (integer arrays, unlike ``_validate.readonly``)."""
    out: NDArray[_G] = np.array(arr, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class ExtractionReport:
    """What :func:`extract_features` did.

    Attributes
    ----------
    keypoints : mapping name -> int
        Keypoints per image.
    weak_images : tuple of str
        Images with fewer than ``options.min_keypoints`` keypoints (sorted by name).
    masked_images : tuple of str
        Images extracted with a mask.
    max_image_size : int
        The effective downscaling limit (px); equal to the longest image side unless the
        options asked for less.
    camera_ids : mapping camera key -> COLMAP camera id
    seconds : float
    warnings : tuple of str
        Human-readable lines naming the weak images.
    """

    keypoints: Mapping[str, int]
    weak_images: tuple[str, ...]
    masked_images: tuple[str, ...]
    max_image_size: int
    camera_ids: Mapping[str, int]
    seconds: float
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class MatchReport:
    """What :func:`match` did.

    Attributes
    ----------
    strategy : str
    image_names : tuple of str
        All images of the database, sorted.
    pairs : (n, 2) int
        The pairs tried (indices into ``image_names``, first < second).
    num_matches : (n,) int
        Raw (putative) matches per pair.
    num_inliers : (n,) int
        Inliers of the verified two-view geometry (0 when none).
    verified : (n,) bool
        The pair has a usable two-view geometry with ``>= min_num_inliers`` inliers.
    isolated_images : tuple of str
        Images without a verified pair: they overlap nothing and cannot be oriented.
    seconds : float
    """

    strategy: str
    image_names: tuple[str, ...]
    pairs: IntArray
    num_matches: IntArray
    num_inliers: IntArray
    verified: NDArray[np.bool_]
    isolated_images: tuple[str, ...]
    seconds: float

    @property
    def pairs_tried(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def pairs_verified(self) -> int:
        return int(np.count_nonzero(self.verified))

    def inliers(self) -> dict[tuple[str, str], int]:
        """Inlier count per verified pair, keyed by image names."""
        n = self.image_names
        return {
            (n[int(i)], n[int(j)]): int(k)
            for (i, j), k, v in zip(self.pairs, self.num_inliers, self.verified, strict=True)
            if v
        }


@dataclass(frozen=True, eq=False)
class RegisteredImage:
    """One oriented image of the model.

    Attributes
    ----------
    name : str
    camera : ColmapCamera
        The camera used (unchanged by the mapping: it is held fixed).
    R_cw : (3, 3)
        Rotation of ``cam_from_world`` (world to camera; camera x right, y down, z forward).
    t : (3,)
        Translation of ``cam_from_world``: ``x_cam = R_cw @ X + t``.
    keypoints : (k, 2)
        All keypoints of the image (px, centre of the top-left pixel at (0.5, 0.5)).
    point3d_ids : (k,) int
        The 3D point of each keypoint, -1 for none.
    """

    name: str
    camera: ColmapCamera
    R_cw: FloatArray
    t: FloatArray
    keypoints: FloatArray
    point3d_ids: IntArray

    @property
    def centre(self) -> FloatArray:
        """Projection centre ``C = -R_cw^T t`` (model frame)."""
        return np.asarray(-self.R_cw.T @ self.t, dtype=np.float64)

    @property
    def num_points3d(self) -> int:
        return int(np.count_nonzero(self.point3d_ids >= 0))


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """The kept model (the largest) in COLMAP's arbitrary model frame.

    Attributes
    ----------
    image_names : tuple of str
        The registered images, sorted.
    images : mapping name -> RegisteredImage
    point_ids : (n,) int
        COLMAP 3D point ids.
    xyz : (n, 3)
        Point coordinates (model frame).
    point_errors : (n,)
        Mean reprojection error per point (px).
    track_point, track_image, track_keypoint : (m,) int
        One row per observation: point index (into ``point_ids``), image index (into
        ``image_names``) and keypoint index (into that image's ``keypoints``).
    repeated_in_image : (n,) bool
        COLMAP tracks can hold two observations of one point in the same image (PITFALLS.md);
        they are kept and flagged here.
    other_models : tuple of tuple of str
        Image names of every other model pycolmap built that holds images not in this one.
    parts : tuple of Reconstruction
        Those other models (without the images of this one, checked as this one: images with
        too few 3D points deregistered, single-image points deleted), each in its own
        arbitrary frame, for a join through control by a later stage; only those left with
        at least 2 images, largest first. Their ``parts``, ``other_models`` and
        ``unregistered`` are empty.
    unregistered : mapping name -> str
        Every image of the database that is not in the model, with the reason.
    deregistered : mapping name -> int
        Images the mapper had registered but with fewer than ``min_points_per_image`` 3D
        points, with that count (also in ``unregistered``).
    model_dir : Path
        The kept model, saved in COLMAP's binary format.
    mean_reprojection_error : float
        px.
    seconds : float
    warnings : tuple of str
    joined : mapping name -> str
        Images that the first mapping left out of the kept model (in another model, or
        unregistered) and the joining pass registered into it (``MapperOptions.
        join_weak_parts``), with where they were before.
    """

    image_names: tuple[str, ...]
    images: Mapping[str, RegisteredImage]
    point_ids: IntArray
    xyz: FloatArray
    point_errors: FloatArray
    track_point: IntArray
    track_image: IntArray
    track_keypoint: IntArray
    repeated_in_image: NDArray[np.bool_]
    other_models: tuple[tuple[str, ...], ...]
    unregistered: Mapping[str, str]
    deregistered: Mapping[str, int]
    model_dir: Path
    mean_reprojection_error: float
    seconds: float = 0.0
    warnings: tuple[str, ...] = field(default=())
    joined: Mapping[str, str] = field(default_factory=dict)
    parts: tuple[Reconstruction, ...] = field(default=())


# ----------------------------------------------------------------------------- helpers


def colmap_versions() -> dict[str, str]:
    """pycolmap and COLMAP versions (for ``/v1/info``)."""
    return {
        "pycolmap": str(pycolmap.__version__),
        "colmap": str(getattr(pycolmap, "COLMAP_version", "unknown")),
        "colmap_build": str(getattr(pycolmap, "COLMAP_build", "unknown")),
        "cuda": str(bool(pycolmap.has_cuda)),
    }


def write_mask(*, path: Path, mask: NDArray[np.uint8]) -> None:
    """Write a feature mask (``(rows, cols)`` uint8, 0 = ignore) as a grey PNG for
    :attr:`ImageInput.mask_path`."""
    arr = np.asarray(mask)
    if arr.dtype != np.uint8 or arr.ndim != 2 or arr.size == 0:
        raise ColmapInputError(
            f"mask for {path}: expected a non-empty 2-D uint8 array, got {arr.dtype} {arr.shape}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not pycolmap.Bitmap.from_array(np.ascontiguousarray(arr)).write(path):
        raise ColmapInputError(f"mask {path}: cannot be written")


def camera_img_from_cam(camera: ColmapCamera, uv: NDArray[np.float64]) -> FloatArray:
    """pycolmap's ``Camera.img_from_cam``: normalised ideal ``(X/Z, Y/Z)`` (n, 2) -> pixels
    (n, 2) through the camera's model (the reference for our conversions)."""
    q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    xyz = np.column_stack([q, np.ones(q.shape[0])])
    return np.asarray(_to_pycolmap_camera(camera).img_from_cam(xyz), dtype=np.float64)


def camera_cam_from_img(camera: ColmapCamera, pixels: NDArray[np.float64]) -> FloatArray:
    """pycolmap's ``Camera.cam_from_img``: pixels (n, 2) -> normalised ideal (n, 2)."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    return np.asarray(_to_pycolmap_camera(camera).cam_from_img(px), dtype=np.float64)


def _to_pycolmap_camera(cam: ColmapCamera) -> pycolmap.Camera:
    c = pycolmap.Camera(
        model=cam.model,
        width=int(cam.width),
        height=int(cam.height),
        params=[float(p) for p in cam.params],
    )
    c.has_prior_focal_length = True
    return c


def _from_pycolmap_camera(cam: pycolmap.Camera) -> ColmapCamera:
    return ColmapCamera(
        model=str(cam.model_name),
        width=int(cam.width),
        height=int(cam.height),
        params=tuple(float(p) for p in np.asarray(cam.params, dtype=np.float64)),
    )


def _names(items: Sequence[str], limit: int = 20) -> str:
    items = list(items)
    shown = ", ".join(items[:limit])
    return shown + (f" (+{len(items) - limit} more)" if len(items) > limit else "")


def _check_positive(**values: float | int | None) -> None:
    for name, v in values.items():
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ColmapInputError(f"option {name}: must be > 0, got {v!r}")


def _check_threads(num_threads: int) -> None:
    if num_threads == 0 or num_threads < -1:
        raise ColmapInputError(f"option num_threads: must be -1 or >= 1, got {num_threads}")


class _Watch:
    """Polls ``cancel`` from a helper thread while pycolmap runs and fires the token."""

    def __init__(self, cancel: CancelCheck | None, what: str) -> None:
        self.cancel = cancel
        self.what = what
        self.token = pycolmap.CancellationToken()
        self.fired = False
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> bool:
        """Ask ``cancel`` (any thread); fire the token when it says so or raises."""
        if self.cancel is None or self.fired:
            return self.fired
        try:
            cancelled = bool(self.cancel())
        except BaseException as exc:  # re-raised in the calling thread
            self.error = exc
            cancelled = True
        if cancelled:
            self.fired = True
            self.token.cancel()
        return cancelled

    def check(self) -> None:
        """Raise :class:`Cancelled` (or the cancel check's own error) if cancelled."""
        self.poll()
        if self.error is not None:
            raise self.error
        if self.fired:
            raise Cancelled(f"cancelled during {self.what}")

    def _run(self) -> None:
        while not self._stop.wait(_WATCH_INTERVAL_S):
            if self.poll():
                return

    def __enter__(self) -> _Watch:
        self.check()
        if self.cancel is not None:
            self._thread = threading.Thread(
                target=self._run, name=f"colmap-cancel-{self.what}", daemon=True
            )
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


#: How often the progress of extraction and matching is read from the database (seconds).
_PROGRESS_INTERVAL_S = 0.5

#: ``progress(done, total)``: images extracted or pairs matched so far, of the total.
ProgressCallback = Callable[[int, int], None]


#: The counting process of :class:`_RowCounter`: prints the table's row count every interval
#: until its parent ends or closes its stdin.
_COUNTER_SCRIPT = """
import os, select, sqlite3, sys
uri, table, interval = sys.argv[1], sys.argv[2], float(sys.argv[3])
parent = os.getppid()
while os.getppid() == parent:
    try:
        con = sqlite3.connect(uri, uri=True, timeout=0.2)
        try:
            n = con.execute("SELECT COUNT(*) FROM " + table).fetchone()[0]
        finally:
            con.close()
        print(n, flush=True)
    except sqlite3.Error:
        pass
    if select.select([sys.stdin], [], [], interval)[0]:
        break
"""


class _RowCounter:
    """Reports the progress of a pycolmap call that writes one row per unit of work (a
    ``keypoints`` row per image extracted, a ``matches`` row per pair matched) by counting the
    table's rows while pycolmap works.

    The count is taken in a separate small process (Python's sqlite3, read-only), never in
    this one: pycolmap links its own SQLite, and two SQLite libraries in one process break
    each other's POSIX locks (closing one's file descriptor drops the other's locks; measured:
    pycolmap died with SIGBUS in its WAL checkpoint when this process read the database with
    the standard library's sqlite3). Across processes SQLite's locking holds, and COLMAP keeps
    its database in WAL mode, so the reader neither blocks the writer nor sees half a row.
    ``progress(done, total)`` is called from a helper thread with counts that only grow, and
    with the total once the call has succeeded.
    """

    def __init__(
        self,
        database_path: Path,
        table: Literal["keypoints", "matches"],
        total: int,
        progress: ProgressCallback | None,
        *,
        base: int = 0,
        interval: float | None = None,
    ) -> None:
        self.uri = f"{Path(database_path).resolve().as_uri()}?mode=ro"
        self.table = table
        self.total = int(total)
        self.progress = progress
        self.base = base
        self.interval = _PROGRESS_INTERVAL_S if interval is None else interval
        self.done = 0
        self._proc: subprocess.Popen[str] | None = None
        self._thread: threading.Thread | None = None

    def _seen(self, n: int) -> None:
        done = min(max(n - self.base, 0), self.total)
        if done > self.done and self.progress is not None:
            self.done = done
            self.progress(done, self.total)

    def _run(self) -> None:
        assert self._proc is not None
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            with contextlib.suppress(ValueError):
                self._seen(int(line))

    def __enter__(self) -> _RowCounter:
        if self.progress is None or self.total <= 0:
            return self
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _COUNTER_SCRIPT, self.uri, self.table, str(self.interval)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
        except OSError:  # no progress within the call, the call itself goes on
            return self
        self._thread = threading.Thread(
            target=self._run, name=f"colmap-progress-{self.table}", daemon=True
        )
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None:
            assert self._proc.stdin is not None
            with contextlib.suppress(OSError):
                self._proc.stdin.close()  # the counter ends at once
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._thread is not None:
            self._thread.join()
        if self._proc is not None and self._proc.stdout is not None:
            self._proc.stdout.close()
        if exc[0] is None and self.progress is not None and self.done < self.total:
            self.done = self.total
            self.progress(self.total, self.total)


@contextlib.contextmanager
def _pycolmap_call(watch: _Watch, error: type[ColmapError], context: str) -> Iterator[None]:
    """Translate pycolmap's exceptions (and its cancellation) into ours."""
    try:
        yield
    except InterruptedError as exc:  # pycolmap's ThrowCancelled
        if watch.error is not None:
            raise watch.error from exc
        raise Cancelled(f"cancelled during {watch.what}") from exc
    except Cancelled:
        raise
    except (RuntimeError, ValueError, OSError, TypeError) as exc:
        if watch.fired:
            raise Cancelled(f"cancelled during {watch.what}") from exc
        raise error(f"{context}: pycolmap failed: {exc}") from exc
    watch.check()


def _open_db(database_path: Path) -> pycolmap.Database:
    if not Path(database_path).is_file():
        raise ColmapDatabaseError(f"database {database_path} does not exist")
    try:
        return pycolmap.Database.open(Path(database_path))
    except (RuntimeError, ValueError, OSError) as exc:
        raise ColmapDatabaseError(f"database {database_path}: cannot be opened: {exc}") from exc


@contextlib.contextmanager
def _database(database_path: Path) -> Iterator[pycolmap.Database]:
    db = _open_db(database_path)
    try:
        yield db
    except (RuntimeError, ValueError) as exc:
        raise ColmapDatabaseError(f"database {database_path}: {exc}") from exc
    finally:
        db.close()


def _mask_dir(database_path: Path) -> Path:
    return database_path.parent / f"{database_path.stem}_masks"


def _raise_input(msg: str) -> NoReturn:
    raise ColmapInputError(msg)


# ----------------------------------------------------------------------------- extraction


def _validate_images(
    image_dir: Path, images: Sequence[ImageInput], cameras: Mapping[str, ColmapCamera]
) -> None:
    if not images:
        _raise_input("images: no images given")
    if not image_dir.is_dir():
        _raise_input(f"image_dir {image_dir} is not a folder")
    dupes = sorted(n for n, c in Counter(im.name for im in images).items() if c > 1)
    if dupes:
        _raise_input(f"images: names given more than once: {_names(dupes)}")
    for im in images:
        if not im.name or any(ch.isspace() for ch in im.name):
            _raise_input(f"image {im.name!r}: names must be non-empty without white space")
        if Path(im.name).is_absolute() or ".." in Path(im.name).parts:
            _raise_input(f"image {im.name!r}: the name must be a path relative to image_dir")
    unknown = sorted({im.name for im in images if im.camera_key not in cameras})
    if unknown:
        keys = sorted({im.camera_key for im in images if im.camera_key not in cameras})
        _raise_input(f"images {_names(unknown)}: unknown camera key(s) {_names(keys)}")
    for key, cam in cameras.items():
        if not isinstance(cam, ColmapCamera):
            _raise_input(f"cameras[{key!r}]: expected a ColmapCamera, got {type(cam).__name__}")
    root = image_dir.resolve()
    for im in images:
        if Path(im.path).resolve() != (root / im.name).resolve():
            _raise_input(
                f"image {im.name}: path {im.path} is not image_dir/{im.name} (COLMAP reads "
                "images by name below image_dir)"
            )
        if not (root / im.name).is_file():
            _raise_input(f"image {im.name}: file {im.path} does not exist")
        if im.mask_path is not None and not Path(im.mask_path).is_file():
            _raise_input(f"image {im.name}: mask {im.mask_path} does not exist")


def _prepare_masks(
    database_path: Path, images: Sequence[ImageInput], cameras: Mapping[str, ColmapCamera]
) -> Path:
    """Copy every mask as ``<mask dir>/<name>.png`` (what COLMAP's image reader looks for),
    checking its size against the camera."""
    mdir = _mask_dir(database_path)
    for im in images:
        if im.mask_path is None:
            continue
        bmp = pycolmap.Bitmap.read(Path(im.mask_path), False)
        if bmp is None:
            _raise_input(f"image {im.name}: mask {im.mask_path} cannot be read")
        cam = cameras[im.camera_key]
        if (bmp.width, bmp.height) != (cam.width, cam.height):
            _raise_input(
                f"image {im.name}: mask {im.mask_path} is {bmp.width} x {bmp.height} px, "
                f"the camera {im.camera_key!r} {cam.width} x {cam.height}"
            )
        target = mdir / f"{im.name}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        if not bmp.write(target):
            raise ColmapDatabaseError(f"image {im.name}: cannot write mask {target}")
    return mdir


def _diagnose_failed(
    image_dir: Path, im: ImageInput, cam: ColmapCamera, mask_dir: Path | None
) -> str:
    bmp = pycolmap.Bitmap.read(image_dir / im.name, False)
    if bmp is None:
        return f"{im.name}: the file cannot be read as an image"
    if (bmp.width, bmp.height) != (cam.width, cam.height):
        return (
            f"{im.name}: the image is {bmp.width} x {bmp.height} px, its camera "
            f"{im.camera_key!r} {cam.width} x {cam.height}"
        )
    if im.mask_path is not None and mask_dir is not None:
        return f"{im.name}: the mask {im.mask_path} could not be used"
    return f"{im.name}: SIFT extraction failed"


def extract_features(
    *,
    database_path: Path,
    image_dir: Path,
    images: Sequence[ImageInput],
    cameras: Mapping[str, ColmapCamera],
    options: FeatureOptions | None = None,
    cancel: CancelCheck | None = None,
    progress: ProgressCallback | None = None,
) -> ExtractionReport:
    """Create the COLMAP database and extract SIFT features of every image (CPU).

    The cameras are written first (one COLMAP camera and trivial rig per key, with
    ``has_prior_focal_length``), then every image with its camera and frame, so that COLMAP's
    image reader uses the given camera and refuses an image whose size differs from it. Masks
    are copied where COLMAP's reader looks for them (``<database stem>_masks/<name>.png``).

    Parameters
    ----------
    database_path : Path
        The database to create; it must not exist yet (a stage that did not finish leaves a
        partial database: remove it and run again).
    image_dir : Path
        Folder holding the images (``image_dir / name``).
    images : sequence of ImageInput
    cameras : mapping camera key -> ColmapCamera
    options : FeatureOptions, optional
    cancel : CancelCheck, optional
        See the module docstring (called from a helper thread too).
    progress : callable (done, total), optional
        Images extracted so far, of all (called from a helper thread, about twice a second
        while the count grows; :class:`_RowCounter`).

    Returns
    -------
    ExtractionReport

    Raises
    ------
    ColmapInputError
        Bad names, missing files, unknown camera keys, masks of the wrong size.
    ColmapDatabaseError
        The database exists already or cannot be written.
    FeatureExtractionError
        pycolmap failed, or images were left without features (each named with the reason:
        unreadable, size differs from its camera, mask unusable).
    Cancelled
    """
    t0 = time.perf_counter()
    opts = options or FeatureOptions()
    _check_positive(
        max_image_size=opts.max_image_size,
        max_features=opts.max_features,
        peak_threshold=opts.peak_threshold,
        max_orientations=opts.max_orientations,
    )
    _check_threads(opts.num_threads)
    if opts.min_keypoints < 0:
        _raise_input(f"option min_keypoints: must be >= 0, got {opts.min_keypoints}")
    database_path = Path(database_path)
    image_dir = Path(image_dir)
    _validate_images(image_dir, images, cameras)
    used_keys = sorted({im.camera_key for im in images})
    if database_path.exists():
        raise ColmapDatabaseError(
            f"database {database_path} exists already; remove it or use a new work folder"
        )
    watch = _Watch(cancel, "feature extraction")
    watch.check()
    masked = [im for im in images if im.mask_path is not None]
    mask_dir = _prepare_masks(database_path, masked, cameras) if masked else None

    # Cameras, rigs, images and frames, as COLMAP's image reader would write them.
    database_path.parent.mkdir(parents=True, exist_ok=True)
    camera_ids: dict[str, int] = {}
    try:
        db = pycolmap.Database.open(database_path)
    except (RuntimeError, ValueError, OSError) as exc:
        raise ColmapDatabaseError(f"database {database_path}: cannot be created: {exc}") from exc
    image_ids: dict[str, int] = {}
    try:
        rig_ids: dict[str, int] = {}
        for key in used_keys:
            cid = int(db.write_camera(_to_pycolmap_camera(cameras[key])))
            camera_ids[key] = cid
            rig = pycolmap.Rig()
            rig.add_ref_sensor(db.read_camera(cid).sensor_id)
            rig_ids[key] = int(db.write_rig(rig))
        for im in sorted(images, key=lambda i: i.name):
            iid = int(
                db.write_image(pycolmap.Image(name=im.name, camera_id=camera_ids[im.camera_key]))
            )
            image_ids[im.name] = iid
            frame = pycolmap.Frame()
            frame.rig_id = rig_ids[im.camera_key]
            frame.add_data_id(db.read_image(iid).data_id)
            db.write_frame(frame)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise ColmapDatabaseError(f"database {database_path}: cannot be written: {exc}") from exc
    finally:
        db.close()

    full = max(max(cameras[k].width, cameras[k].height) for k in used_keys)
    max_size = full if opts.max_image_size is None else int(opts.max_image_size)
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = max_size
    eo.num_threads = int(opts.num_threads)
    eo.use_gpu = False
    eo.sift.max_num_features = int(opts.max_features)
    eo.sift.first_octave = int(opts.first_octave)
    eo.sift.peak_threshold = float(opts.peak_threshold)
    eo.sift.max_num_orientations = int(opts.max_orientations)

    groups: list[tuple[list[str], Path | None]] = []
    plain = sorted(im.name for im in images if im.mask_path is None)
    if plain:
        groups.append((plain, None))
    if masked:
        groups.append((sorted(im.name for im in masked), mask_dir))
    with watch, _RowCounter(database_path, "keypoints", len(images), progress):
        for names, mdir in groups:
            ro = pycolmap.ImageReaderOptions()
            if mdir is not None:
                ro.mask_path = mdir
            with _pycolmap_call(watch, FeatureExtractionError, "feature extraction"):
                pycolmap.extract_features(
                    database_path,
                    image_dir,
                    image_names=names,
                    reader_options=ro,
                    extraction_options=eo,
                    device=pycolmap.Device.cpu,
                    cancellation_token=watch.token,
                )

    by_name = {im.name: im for im in images}
    counts: dict[str, int] = {}
    failed: list[str] = []
    with _database(database_path) as db:
        for name, iid in image_ids.items():
            if db.exists_keypoints(iid) and db.exists_descriptors(iid):
                counts[name] = int(db.num_keypoints_for_image(iid))
            else:
                im = by_name[name]
                failed.append(_diagnose_failed(image_dir, im, cameras[im.camera_key], mask_dir))
    if failed:
        raise FeatureExtractionError(
            f"no features for {len(failed)} image(s): " + "; ".join(failed[:20])
        )
    weak = tuple(sorted(n for n, c in counts.items() if c < opts.min_keypoints))
    warnings = tuple(
        f"image {n}: only {counts[n]} keypoints (< {opts.min_keypoints})" for n in weak
    )
    return ExtractionReport(
        keypoints=dict(sorted(counts.items())),
        weak_images=weak,
        masked_images=tuple(sorted(im.name for im in masked)),
        max_image_size=max_size,
        camera_ids=camera_ids,
        seconds=time.perf_counter() - t0,
        warnings=warnings,
    )


KeypointTransform = Callable[[FloatArray], FloatArray]


def transform_keypoints(
    *,
    database_path: Path,
    transforms: Mapping[str, KeypointTransform],
    cancel: CancelCheck | None = None,
    jacobian_step_px: float = 0.5,
) -> dict[str, int]:
    """Map the keypoints of images in the database through per-image pixel transforms.

    For COLMAP to work in another pixel geometry than the scan's (e.g. the distortion-free
    virtual pinhole image of an exact interior orientation), after :func:`extract_features`
    and before :func:`match`. Each ``transforms[name]`` maps ``(k, 2)`` pixels (COLMAP
    convention) to ``(k, 2)`` pixels of the new geometry, vectorised. The keypoints' affine
    shapes (columns 2-5: the 2x2 matrix whose columns are the keypoint's scaled x and y axes)
    are carried along by the transform's local Jacobian, by central differences of
    ``jacobian_step_px``. The database stores keypoints as float32 (1e-3 px at 12000 px).

    Returns
    -------
    dict name -> number of keypoints transformed

    Raises
    ------
    ColmapInputError
        A name not in the database; a transform that returns the wrong shape or non-finite
        values (the image is named).
    ColmapDatabaseError
    Cancelled
    """
    _check_positive(jacobian_step_px=jacobian_step_px)
    watch = _Watch(cancel, "keypoint transformation")
    done: dict[str, int] = {}
    with _database(Path(database_path)) as db:
        ids = {str(im.name): int(im.image_id) for im in db.read_all_images()}
        unknown = sorted(set(transforms) - set(ids))
        if unknown:
            _raise_input(f"transforms: images not in the database: {_names(unknown)}")
        for name in sorted(transforms):
            watch.check()
            iid = ids[name]
            if not db.exists_keypoints(iid):
                _raise_input(f"image {name}: no keypoints in the database to transform")
            kp = np.asarray(db.read_keypoints(iid), dtype=np.float64)
            if kp.shape[0] == 0:
                done[name] = 0
                continue
            xy = kp[:, :2]
            h = float(jacobian_step_px)
            ex, ey = np.array([h, 0.0]), np.array([0.0, h])
            fn = transforms[name]
            try:
                out = [np.asarray(fn(v), dtype=np.float64) for v in (xy, xy + ex, xy - ex)]
                out += [np.asarray(fn(v), dtype=np.float64) for v in (xy + ey, xy - ey)]
            except (ValueError, ArithmeticError) as exc:
                raise ColmapInputError(f"image {name}: keypoint transform failed: {exc}") from exc
            if any(o.shape != xy.shape for o in out):
                _raise_input(
                    f"image {name}: the transform returned {out[0].shape} for {xy.shape} pixels"
                )
            if not all(np.all(np.isfinite(o)) for o in out):
                _raise_input(f"image {name}: the transform returned non-finite pixels")
            new = kp.copy()
            new[:, :2] = out[0]
            if kp.shape[1] >= 6:
                jx = (out[1] - out[2]) / (2 * h)  # d(new)/dx, (k, 2)
                jy = (out[3] - out[4]) / (2 * h)
                J = np.stack([jx, jy], axis=2)  # (k, 2, 2): columns d/dx, d/dy
                A = kp[:, 2:6].reshape(-1, 2, 2)  # [[a11, a12], [a21, a22]]
                new[:, 2:6] = (J @ A).reshape(-1, 4)
            db.update_keypoints(iid, np.ascontiguousarray(new, dtype=np.float32))
            done[name] = int(kp.shape[0])
    watch.check()
    return done


# ----------------------------------------------------------------------------- matching


def _sequential_pairs(order: Sequence[str], overlap: int) -> list[tuple[str, str]]:
    return [
        (order[i], order[j])
        for i in range(len(order))
        for j in range(i + 1, min(i + 1 + overlap, len(order)))
    ]


def _spatial_pairs(
    names: Sequence[str],
    positions: Mapping[str, Sequence[float]],
    max_neighbours: int,
    max_distance: float | None,
    ignore_z: bool,
) -> list[tuple[str, str]]:
    try:
        xyz = np.array([[float(v) for v in positions[n]] for n in names], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ColmapInputError(f"positions: not numbers ({exc})") from exc
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        _raise_input(f"positions: expected (x, y, z) per image, got shape {xyz.shape}")
    bad = [names[int(i)] for i in np.flatnonzero(~np.all(np.isfinite(xyz), axis=1))]
    if bad:
        _raise_input(f"positions: non-finite position for {_names(bad)}")
    pts = xyz[:, :2] if ignore_z else xyz
    k = min(max_neighbours + 1, len(names))
    dist, idx = cKDTree(pts).query(
        pts, k=k, distance_upper_bound=np.inf if max_distance is None else max_distance
    )
    dist = np.asarray(dist).reshape(len(names), k)
    idx = np.asarray(idx).reshape(len(names), k)
    rows = np.repeat(np.arange(len(names)), k)
    cols = idx.ravel()
    ok = np.isfinite(dist.ravel()) & (cols != rows) & (cols < len(names))
    a, b = np.minimum(rows[ok], cols[ok]), np.maximum(rows[ok], cols[ok])
    uniq = np.unique(np.column_stack([a, b]), axis=0) if a.size else np.empty((0, 2), int)
    return [(names[int(i)], names[int(j)]) for i, j in uniq]


def match(
    *,
    database_path: Path,
    strategy: MatchStrategy,
    options: MatchOptions | None = None,
    order: Sequence[str] | None = None,
    positions: Mapping[str, Sequence[float]] | None = None,
    cancel: CancelCheck | None = None,
    progress: ProgressCallback | None = None,
) -> MatchReport:
    """Select image pairs, match their features and verify them geometrically (CPU).

    Pairs: ``"exhaustive"`` every pair of database images; ``"sequential"`` each image of
    ``order`` (strip order, every database image once) with the next ``options.overlap``;
    ``"spatial"`` each image with its ``options.max_neighbours`` nearest neighbours in
    ``positions`` (approximate projection centres, every database image) within
    ``options.max_pair_distance``. The list is written next to the database
    (``<stem>_pairs_<strategy>.txt``) and matched by pycolmap's ``match_image_pairs``
    (SIFT brute force, then two-view geometry with the cameras' priors). Pairs already matched
    in the database are not matched again. ``progress(done, total)`` receives the pairs
    matched so far (as :func:`extract_features`).

    Raises
    ------
    ColmapInputError
        Unknown strategy, missing or unknown names in ``order`` / ``positions``.
    ColmapDatabaseError
    MatchingError
        pycolmap failed.
    Cancelled
    """
    t0 = time.perf_counter()
    opts = options or MatchOptions()
    _check_positive(
        max_ratio=opts.max_ratio,
        max_distance=opts.max_distance,
        max_num_matches=opts.max_num_matches,
        min_num_inliers=opts.min_num_inliers,
        max_error=opts.max_error,
        overlap=opts.overlap,
        max_neighbours=opts.max_neighbours,
        max_pair_distance=opts.max_pair_distance,
        block_size=opts.block_size,
    )
    _check_threads(opts.num_threads)
    database_path = Path(database_path)
    with _database(database_path) as db:
        ids = {str(im.name): int(im.image_id) for im in db.read_all_images()}
        matched_before = len(db.read_num_matches()[0])
    names = sorted(ids)
    if len(names) < 2:
        raise MatchingError(f"database {database_path}: {len(names)} image(s), at least 2 needed")

    if strategy == "exhaustive":
        pairs = [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]
    elif strategy == "sequential":
        if order is None:
            _raise_input("match: strategy 'sequential' needs the strip order (order=...)")
        order = [str(n) for n in order]
        unknown = sorted(set(order) - set(ids))
        if unknown:
            _raise_input(f"order: images not in the database: {_names(unknown)}")
        dupes = sorted(n for n, c in Counter(order).items() if c > 1)
        if dupes:
            _raise_input(f"order: images listed more than once: {_names(dupes)}")
        missing = sorted(set(ids) - set(order))
        if missing:
            _raise_input(f"order: database images not listed: {_names(missing)}")
        pairs = _sequential_pairs(order, int(opts.overlap))
    elif strategy == "spatial":
        if positions is None:
            _raise_input("match: strategy 'spatial' needs approximate positions (positions=...)")
        unknown = sorted(set(positions) - set(ids))
        if unknown:
            _raise_input(f"positions: images not in the database: {_names(unknown)}")
        missing = sorted(set(ids) - set(positions))
        if missing:
            _raise_input(f"positions: no position for {_names(missing)}")
        pairs = _spatial_pairs(
            names, positions, int(opts.max_neighbours), opts.max_pair_distance, opts.ignore_z
        )
    else:
        _raise_input(
            f"match: strategy must be 'exhaustive', 'sequential' or 'spatial', got {strategy!r}"
        )

    watch = _Watch(cancel, "matching")
    if pairs:
        pair_file = database_path.parent / f"{database_path.stem}_pairs_{strategy}.txt"
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
        mo = pycolmap.FeatureMatchingOptions()
        mo.num_threads = int(opts.num_threads)
        mo.use_gpu = False
        mo.max_num_matches = int(opts.max_num_matches)
        mo.guided_matching = bool(opts.guided_matching)
        mo.sift.max_ratio = float(opts.max_ratio)
        mo.sift.max_distance = float(opts.max_distance)
        mo.sift.cross_check = bool(opts.cross_check)
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = pair_file
        po.block_size = int(opts.block_size)
        vo = pycolmap.TwoViewGeometryOptions()
        vo.min_num_inliers = int(opts.min_num_inliers)
        vo.ransac.max_error = float(opts.max_error)
        counter = _RowCounter(database_path, "matches", len(pairs), progress, base=matched_before)
        with watch, counter, _pycolmap_call(watch, MatchingError, f"matching {len(pairs)} pairs"):
            pycolmap.match_image_pairs(
                database_path,
                matching_options=mo,
                pairing_options=po,
                verification_options=vo,
                device=pycolmap.Device.cpu,
                cancellation_token=watch.token,
            )
    else:
        watch.check()

    with _database(database_path) as db:
        pid_list, nm_list = db.read_num_matches()
        raw = {int(p): int(n) for p, n in zip(pid_list, nm_list, strict=True)}
        tvg_ids, tvgs = db.read_two_view_geometries()
        geo = {
            int(p): (int(g.config), int(np.asarray(g.inlier_matches).shape[0]))
            for p, g in zip(tvg_ids, tvgs, strict=True)
        }
    index = {n: i for i, n in enumerate(names)}
    m = len(pairs)
    pair_idx = np.empty((m, 2), dtype=np.int64)
    n_matches = np.zeros(m, dtype=np.int64)
    n_inliers = np.zeros(m, dtype=np.int64)
    verified = np.zeros(m, dtype=bool)
    for k, (a, b) in enumerate(pairs):
        i, j = sorted((index[a], index[b]))
        pair_idx[k] = (i, j)
        pid = int(pycolmap.image_pair_to_pair_id(ids[a], ids[b]))
        n_matches[k] = raw.get(pid, 0)
        config, inl = geo.get(pid, (0, 0))
        if config in _USABLE_CONFIGS:
            n_inliers[k] = inl
            verified[k] = inl >= opts.min_num_inliers
    connected = np.zeros(len(names), dtype=bool)
    connected[pair_idx[verified].ravel()] = True
    return MatchReport(
        strategy=strategy,
        image_names=tuple(names),
        pairs=_ro(pair_idx),
        num_matches=_ro(n_matches),
        num_inliers=_ro(n_inliers),
        verified=_ro(verified),
        isolated_images=tuple(names[i] for i in np.flatnonzero(~connected)),
        seconds=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------- mapping


@dataclass(frozen=True)
class _DbState:
    names: dict[int, str]  # image id -> name
    cameras: dict[int, ColmapCamera]  # camera id -> camera as written
    keypoints: dict[str, int]
    partners: dict[str, list[tuple[str, int]]]  # verified partners and inlier counts


def _read_db_state(database_path: Path, min_inliers: int) -> _DbState:
    with _database(database_path) as db:
        images = db.read_all_images()
        names = {int(im.image_id): str(im.name) for im in images}
        cameras = {int(c.camera_id): _from_pycolmap_camera(c) for c in db.read_all_cameras()}
        keypoints = {
            names[i]: (int(db.num_keypoints_for_image(i)) if db.exists_keypoints(i) else 0)
            for i in names
        }
        tvg_ids, tvgs = db.read_two_view_geometries()
        partners: dict[str, list[tuple[str, int]]] = {n: [] for n in names.values()}
        for pid, g in zip(tvg_ids, tvgs, strict=True):
            n_in = int(np.asarray(g.inlier_matches).shape[0])
            if int(g.config) not in _USABLE_CONFIGS or n_in < min_inliers:
                continue
            i, j = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pid)))
            if i in names and j in names:
                partners[names[i]].append((names[j], n_in))
                partners[names[j]].append((names[i], n_in))
    return _DbState(names=names, cameras=cameras, keypoints=keypoints, partners=partners)


def _pipeline_options(
    opts: MapperOptions, camera_ids: Sequence[int]
) -> pycolmap.IncrementalPipelineOptions:
    o = pycolmap.IncrementalPipelineOptions()
    # The cameras stay as given (PITFALLS.md: prior_focal_length alone does not freeze it),
    # except those to refine: the BA flags are global, constant_cameras holds the rest.
    refine = {int(c) for c in opts.refine_cameras} & {int(c) for c in camera_ids}
    o.ba_refine_focal_length = bool(refine) and bool(opts.refine_focal_length)
    o.ba_refine_principal_point = bool(refine) and bool(opts.refine_principal_point)
    o.ba_refine_extra_params = bool(refine)
    o.ba_refine_sensor_from_rig = False
    o.mapper.abs_pose_refine_focal_length = False
    o.mapper.abs_pose_refine_extra_params = False
    o.constant_cameras = {int(c) for c in camera_ids} - refine
    # An image registered without 3D points can be far off (PITFALLS.md).
    o.structure_less_registration_fallback = False
    o.structure_less_registration_only = False
    o.multiple_models = bool(opts.multiple_models)
    o.min_model_size = int(opts.min_model_size)
    o.min_num_matches = int(opts.min_num_matches)
    o.extract_colors = False
    o.num_threads = int(opts.num_threads)
    o.random_seed = int(opts.random_seed)
    o.mapper.init_min_num_inliers = int(opts.init_min_num_inliers)
    o.mapper.abs_pose_min_num_inliers = int(opts.abs_pose_min_num_inliers)
    o.mapper.abs_pose_max_error = float(opts.abs_pose_max_error)
    o.mapper.filter_max_reproj_error = float(opts.filter_max_reproj_error)
    return o


def _model_names(rec: pycolmap.Reconstruction) -> tuple[str, ...]:
    return tuple(sorted(str(rec.image(i).name) for i in rec.reg_image_ids()))


def _drop_weak_images(rec: pycolmap.Reconstruction, min_points: int) -> dict[str, int]:
    """Deregister images with fewer than ``min_points`` 3D points until none is left (removing
    one image can take points from the others)."""
    dropped: dict[str, int] = {}
    while True:
        weak = [
            (str(rec.image(i).name), int(rec.image(i).num_points3D), int(rec.image(i).frame_id))
            for i in rec.reg_image_ids()
            if rec.image(i).num_points3D < min_points
        ]
        if not weak:
            return dropped
        for name, count, frame_id in weak:
            dropped.setdefault(name, count)
            rec.deregister_frame(frame_id)


def _drop_single_image_points(rec: pycolmap.Reconstruction) -> int:
    """Delete points whose observations all lie in one image (possible once images are
    deregistered, since a track can hold two observations in one image)."""
    bad = [
        pid for pid, p in rec.points3D.items() if len({el.image_id for el in p.track.elements}) < 2
    ]
    for pid in bad:
        rec.delete_point3D(pid)
    return len(bad)


def _links(name: str, state: _DbState, registered: set[str]) -> str:
    """The verified pairs of an image with images of the model, for a reason."""
    partners = state.partners.get(name, [])
    inside = sorted(((p, n) for p, n in partners if p in registered), key=lambda pn: -pn[1])
    if not inside:
        return f"no verified pair with an oriented image ({len(partners)} with others)"
    shown = ", ".join(f"{p} ({n} inliers)" for p, n in inside[:4])
    return f"{len(inside)} verified pairs with oriented images: {shown}"


def _unregistered_reason(
    name: str, state: _DbState, registered: set[str], others: Sequence[tuple[str, ...]]
) -> str:
    for k, model in enumerate(others):
        if name in model:
            return (
                f"in a separate model ({len(model)} images: {_names(model, 8)}) not joined to "
                f"the kept one (other model {k + 1} of {len(others)}); "
                f"{_links(name, state, registered)}"
            )
    if state.keypoints.get(name, 0) == 0:
        return "no keypoints"
    partners = state.partners.get(name, [])
    if not partners:
        return "no verified image pair: it overlaps nothing"
    inside = [(p, n) for p, n in partners if p in registered]
    if not inside:
        best = max(partners, key=lambda pn: pn[1])
        return (
            f"verified pairs only with images outside the model (best {best[0]}, {best[1]} inliers)"
        )
    best = max(inside, key=lambda pn: pn[1])
    return (
        f"the mapper could not register it ({len(inside)} verified pairs with registered "
        f"images, best {best[0]} with {best[1]} inliers)"
    )


def reconstruct(
    *,
    database_path: Path,
    image_dir: Path,
    output_dir: Path,
    options: MapperOptions | None = None,
    cancel: CancelCheck | None = None,
) -> Reconstruction:
    """Incremental mapping with fixed cameras; the largest model, checked and saved.

    pycolmap writes every model it builds below ``output_dir / "sparse"``; the kept model
    (after deregistering images with too few 3D points and deleting points left with one
    image) is saved in binary form to ``output_dir / "model"``. Both folders are replaced if
    they exist.

    Raises
    ------
    ColmapDatabaseError
    NoModelError
        Fewer than two images with a verified pair, no model, or fewer than two images left
        after the 3D-point check (the message names the images and the reasons).
    MappingError
        pycolmap failed.
    Cancelled
    """
    t0 = time.perf_counter()
    opts = options or MapperOptions()
    _check_positive(
        min_points_per_image=opts.min_points_per_image,
        min_model_size=opts.min_model_size,
        init_min_num_inliers=opts.init_min_num_inliers,
        abs_pose_min_num_inliers=opts.abs_pose_min_num_inliers,
        abs_pose_max_error=opts.abs_pose_max_error,
        filter_max_reproj_error=opts.filter_max_reproj_error,
        min_num_matches=opts.min_num_matches,
        join_abs_pose_min_num_inliers=opts.join_abs_pose_min_num_inliers,
        join_abs_pose_min_inlier_ratio=opts.join_abs_pose_min_inlier_ratio,
        join_min_num_matches=opts.join_min_num_matches,
        join_min_common_points=opts.join_min_common_points,
        join_sim3_max_error=opts.join_sim3_max_error,
    )
    _check_threads(opts.num_threads)
    if opts.min_model_size < 2:
        _raise_input(f"option min_model_size: must be >= 2, got {opts.min_model_size}")
    database_path = Path(database_path)
    image_dir = Path(image_dir)
    output_dir = Path(output_dir)
    if not image_dir.is_dir():
        _raise_input(f"image_dir {image_dir} is not a folder")
    state = _read_db_state(database_path, opts.min_num_matches)
    all_names = sorted(state.names.values())
    connected = [n for n in all_names if state.partners[n]]
    if len(connected) < 2:
        raise NoModelError(
            f"{len(connected)} image(s) with a verified pair, at least 2 needed; without any: "
            f"{_names([n for n in all_names if not state.partners[n]])}"
        )

    sparse_dir, model_dir = output_dir / "sparse", output_dir / "model"
    for d in (sparse_dir, model_dir):
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
    watch = _Watch(cancel, "mapping")

    def next_image() -> None:  # runs in pycolmap's mapper thread
        if watch.poll():
            watch.token.cancel()

    with watch, _pycolmap_call(watch, MappingError, "incremental mapping"):
        models = pycolmap.incremental_mapping(
            database_path,
            image_dir,
            sparse_dir,
            options=_pipeline_options(opts, sorted(state.cameras)),
            next_image_callback=next_image,
            cancellation_token=watch.token,
        )
    recs = sorted(
        models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True
    )
    if not recs:
        raise NoModelError(
            f"pycolmap built no model from {len(connected)} connected images (no initial pair "
            f"with >= {opts.init_min_num_inliers} inliers and enough triangulation angle, or "
            f"every model smaller than {opts.min_model_size} images)"
        )
    rec = recs[0]
    others = tuple(_model_names(r) for r in recs[1:])
    deregistered = _drop_weak_images(rec, int(opts.min_points_per_image))
    n_single = _drop_single_image_points(rec)
    watch.check()
    registered = set(_model_names(rec))
    joined: dict[str, str] = {}
    join_notes: dict[str, str] = {}
    if opts.join_weak_parts:
        rec, joined, more_dropped, more_single, join_notes = _join_weak_parts(
            rec=rec,
            database_path=database_path,
            image_dir=image_dir,
            output_dir=output_dir,
            opts=opts,
            camera_ids=sorted(state.cameras),
            all_names=all_names,
            others=others,
            other_recs=recs[1:],
            cancel=cancel,
        )
        for name, count in more_dropped.items():
            deregistered.setdefault(name, count)
        n_single += more_single
        registered = set(_model_names(rec))
        others = tuple(
            kept for kept in (tuple(n for n in m if n not in registered) for m in others) if kept
        )
        for name in registered:
            deregistered.pop(name, None)
    unregistered: dict[str, str] = {}
    for name, count in deregistered.items():
        unregistered[name] = (
            f"registered with only {count} 3D points (< {opts.min_points_per_image}): deregistered"
        )
    for name in all_names:
        if name not in registered and name not in unregistered:
            unregistered[name] = _unregistered_reason(name, state, registered, others)
            if name in join_notes:
                unregistered[name] += f"; not joined: {join_notes[name]}"
    if len(registered) < 2:
        raise NoModelError(
            f"{len(registered)} image(s) left in the model; "
            + "; ".join(f"{n}: {r}" for n, r in sorted(unregistered.items())[:20])
        )
    _write_model(rec, model_dir)
    result = _convert(
        database_path,
        rec,
        state,
        others,
        unregistered,
        deregistered,
        model_dir,
        t0,
        refined={int(c) for c in opts.refine_cameras},
    )
    warnings = list(result.warnings)
    if n_single:
        warnings.append(f"{n_single} points left with one image after deregistration deleted")
    parts = _separate_parts(recs[1:], registered, database_path, state, output_dir, opts, t0)
    return dataclasses.replace(
        result,
        warnings=tuple(warnings),
        seconds=time.perf_counter() - t0,
        joined=joined,
        parts=parts,
    )


def _separate_parts(
    other_recs: Sequence[pycolmap.Reconstruction],
    registered: set[str],
    database_path: Path,
    state: _DbState,
    output_dir: Path,
    opts: MapperOptions,
    t0: float,
) -> tuple[Reconstruction, ...]:
    """The other models without the kept model's images, checked and converted
    (:attr:`Reconstruction.parts`); each saved to ``output_dir / "part<k>"``."""
    parts: list[Reconstruction] = []
    for stale in output_dir.glob("part*"):
        shutil.rmtree(stale, ignore_errors=True)
    for other in other_recs:
        for iid in list(other.reg_image_ids()):
            if str(other.image(iid).name) in registered:
                other.deregister_frame(int(other.image(iid).frame_id))
        _drop_weak_images(other, int(opts.min_points_per_image))
        _drop_single_image_points(other)
        if other.num_reg_images() < 2 or other.num_points3D() == 0:
            continue
        part_dir = output_dir / f"part{len(parts) + 1}"
        if part_dir.exists():
            shutil.rmtree(part_dir)
        part_dir.mkdir(parents=True)
        _write_model(other, part_dir)
        parts.append(_convert(database_path, other, state, (), {}, {}, part_dir, t0))
    return tuple(parts)


def _write_model(rec: pycolmap.Reconstruction, path: Path) -> None:
    """Write a model in COLMAP's binary format; a named error if it cannot be written."""
    try:
        rec.write_binary(path)
    except (RuntimeError, ValueError, OSError) as exc:
        raise MappingError(f"cannot write the model to {path}: {exc}") from exc


def _join_weak_parts(
    *,
    rec: pycolmap.Reconstruction,
    database_path: Path,
    image_dir: Path,
    output_dir: Path,
    opts: MapperOptions,
    camera_ids: Sequence[int],
    all_names: Sequence[str],
    others: Sequence[tuple[str, ...]],
    other_recs: Sequence[pycolmap.Reconstruction],
    cancel: CancelCheck | None,
) -> tuple[pycolmap.Reconstruction, dict[str, str], dict[str, int], int, dict[str, str]]:
    """Join the images left out of ``rec``.

    1. Every other model that shares tie points with ``rec`` (the same keypoint of an image in
       both, or the two ends of an inlier match of a verified pair between an image of each)
       is carried into ``rec``'s frame by a 7-parameter similarity fitted to those common
       points (pycolmap ``estimate_sim3d_robust``, LO-RANSAC, inlier threshold
       ``join_sim3_max_error`` times the median camera-to-point distance of ``rec``; at least
       ``join_min_common_points`` inliers), and its images are added to ``rec`` with the
       transformed poses.
    2. A second incremental mapping continues from that model (``input_path``): it
       retriangulates every track between the registered images (so the added images get
       their own 3D points), runs a global bundle adjustment, and registers any other image
       with a verified pair to the model with the lowered ``join_*`` thresholds; the
       structure-less fallback stays off, and the 3D-point check is applied again.

    The result replaces ``rec`` only if it holds every image of ``rec`` and more.

    Returns the model, the joined images (name -> where they were), the images the check
    deregistered, the number of single-image points deleted, and why the images of other
    models that could not be carried over were not.
    """
    registered = set(_model_names(rec))
    state = _read_db_state(database_path, int(opts.join_min_num_matches))
    candidates = [
        n
        for n in all_names
        if n not in registered and any(p in registered for p, _ in state.partners.get(n, []))
    ]
    if not candidates:
        return rec, {}, {}, 0, {}
    merged: dict[str, str] = {}
    failed: dict[str, str] = {}
    for other in other_recs:
        added, why = _merge_by_similarity(rec, other, database_path, opts)
        merged.update(added)
        if why:
            failed.update({str(other.image(i).name): why for i in other.reg_image_ids()})
    seed_dir, join_dir = output_dir / "join_input", output_dir / "join"
    for d in (seed_dir, join_dir):
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
    _write_model(rec, seed_dir)
    o = _pipeline_options(
        dataclasses.replace(
            opts,
            multiple_models=False,
            abs_pose_min_num_inliers=int(opts.join_abs_pose_min_num_inliers),
            min_num_matches=int(opts.join_min_num_matches),
        ),
        camera_ids,
    )
    o.mapper.abs_pose_min_inlier_ratio = float(opts.join_abs_pose_min_inlier_ratio)
    watch = _Watch(cancel, "mapping (joining weak parts)")

    def next_image() -> None:
        if watch.poll():
            watch.token.cancel()

    with watch, _pycolmap_call(watch, MappingError, "incremental mapping (joining weak parts)"):
        models = pycolmap.incremental_mapping(
            database_path,
            image_dir,
            join_dir,
            options=o,
            input_path=seed_dir,
            next_image_callback=next_image,
            cancellation_token=watch.token,
        )
    shutil.rmtree(seed_dir, ignore_errors=True)
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    if best is None:
        return rec, {}, {}, 0, failed
    dropped = _drop_weak_images(best, int(opts.min_points_per_image))
    n_single = _drop_single_image_points(best)
    new = set(_model_names(best))
    if not registered <= new or len(new) <= len(registered):
        return rec, {}, {}, 0, failed
    where: dict[str, str] = {}
    for name in sorted(new - registered):
        model = next((m for m in others if name in m), None)
        where[name] = (
            f"from a separate model of {len(model)} images ({_names(model, 8)})"
            if model is not None
            else "unregistered by the first mapping"
        )
        if name in merged:
            where[name] += f", {merged[name]}"
    return best, where, dropped, n_single, failed


def _keypoint_points(rec: pycolmap.Reconstruction) -> dict[int, dict[int, int]]:
    """image id -> {keypoint index -> 3D point id} of the registered images."""
    out: dict[int, dict[int, int]] = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        out[int(iid)] = {k: int(p.point3D_id) for k, p in enumerate(im.points2D) if p.has_point3D()}
    return out


def _merge_by_similarity(
    rec: pycolmap.Reconstruction,
    other: pycolmap.Reconstruction,
    database_path: Path,
    opts: MapperOptions,
) -> tuple[dict[str, str], str]:
    """Step 1 of :func:`_join_weak_parts` for one other model; returns the added images, or
    why none was added."""
    main_ids = {int(i) for i in rec.reg_image_ids()}
    new_ids = [int(i) for i in other.reg_image_ids() if int(i) not in main_ids]
    if not new_ids:
        return {}, ""
    ka, kb = _keypoint_points(rec), _keypoint_points(other)
    pairs: set[tuple[int, int]] = set()
    for iid in set(ka) & set(kb):  # an image in both models
        pairs.update((pa, kb[iid][k]) for k, pa in ka[iid].items() if k in kb[iid])
    with _database(database_path) as db:
        tvg_ids, tvgs = db.read_two_view_geometries()
    for pid, g in zip(tvg_ids, tvgs, strict=True):
        if int(g.config) not in _USABLE_CONFIGS:
            continue
        i, j = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pid)))
        m = np.asarray(g.inlier_matches, dtype=np.int64).reshape(-1, 2)
        for a_img, b_img, cols in ((i, j, (0, 1)), (j, i, (1, 0))):
            if a_img in ka and b_img in kb:
                for a_kp, b_kp in m[:, cols]:
                    pa, pb = ka[a_img].get(int(a_kp)), kb[b_img].get(int(b_kp))
                    if pa is not None and pb is not None:
                        pairs.add((pa, pb))
    need = int(opts.join_min_common_points)
    if len(pairs) < need:
        return {}, (
            f"its model shares {len(pairs)} tie points with the kept one (>= {need} needed "
            "for a similarity: the scale across the link is not determined by the images)"
        )
    ordered = sorted(pairs)
    tgt = np.array([rec.point3D(a).xyz for a, _ in ordered], dtype=np.float64)
    src = np.array([other.point3D(b).xyz for _, b in ordered], dtype=np.float64)
    centres = np.array([rec.image(i).projection_center() for i in main_ids])
    depth = float(np.median(np.linalg.norm(tgt[:, None, :] - centres[None, :, :], axis=2).min(1)))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = float(opts.join_sim3_max_error) * depth
    # pycolmap 4.2.1 returns a dict (tgt_from_src, num_inliers, inlier_mask); its stub says Sim3d
    found: Any = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if found is None or int(found["num_inliers"]) < need:
        n_in = 0 if found is None else int(found["num_inliers"])
        return {}, (
            f"no similarity to the kept model: {n_in} of its {len(ordered)} common tie points "
            f"agree (>= {need} needed)"
        )
    sim = found["tgt_from_src"]
    scale = float(sim.scale)
    R_s = np.asarray(sim.rotation.matrix(), dtype=np.float64)
    t_s = np.asarray(sim.translation, dtype=np.float64).reshape(3)
    added: dict[str, str] = {}
    for iid in new_ids:
        im = other.image(iid)
        if int(im.frame_id) != iid:  # the trivial frames of extract_features
            continue
        pose = im.cam_from_world()
        # x_cam ~ R_b X_b + t_b with X_b = R_s^T (X_a - t_s) / s, scaled by s:
        R = np.asarray(pose.rotation.matrix(), dtype=np.float64) @ R_s.T
        t = scale * np.asarray(pose.translation, dtype=np.float64).reshape(3) - R @ t_s
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
        cam_id = int(im.camera_id)
        if not rec.exists_camera(cam_id):
            rec.add_camera_with_trivial_rig(other.camera(cam_id))
        if rec.exists_image(iid):
            rec.frame(iid).rig_from_world = rigid
            rec.register_frame(iid)
        else:
            kp = np.array([p.xy for p in im.points2D], dtype=np.float64).reshape(-1, 2)
            fresh = pycolmap.Image(name=str(im.name), keypoints=kp, camera_id=cam_id, image_id=iid)
            rec.add_image_with_trivial_frame(fresh, rigid)
        added[str(im.name)] = (
            f"carried over by a similarity fitted to {int(found['num_inliers'])} of "
            f"{len(ordered)} common tie points"
        )
    return added, ""


def _convert(
    database_path: Path,
    rec: pycolmap.Reconstruction,
    state: _DbState,
    others: tuple[tuple[str, ...], ...],
    unregistered: Mapping[str, str],
    deregistered: Mapping[str, int],
    model_dir: Path,
    t0: float,
    refined: set[int] | None = None,
) -> Reconstruction:
    reg_ids = sorted(rec.reg_image_ids(), key=lambda i: str(rec.image(i).name))
    names = tuple(str(rec.image(i).name) for i in reg_ids)
    image_index = {int(iid): k for k, iid in enumerate(reg_ids)}

    point_ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    point_index = {int(p): k for k, p in enumerate(point_ids)}
    n = point_ids.shape[0]
    xyz = np.empty((n, 3), dtype=np.float64)
    errors = np.empty(n, dtype=np.float64)
    tp: list[int] = []
    ti: list[int] = []
    tk: list[int] = []
    for pid, p in rec.points3D.items():
        k = point_index[int(pid)]
        xyz[k] = np.asarray(p.xyz, dtype=np.float64)
        errors[k] = float(p.error)
        for el in p.track.elements:
            tp.append(k)
            ti.append(image_index[int(el.image_id)])
            tk.append(int(el.point2D_idx))
    track_point = np.asarray(tp, dtype=np.int64)
    track_image = np.asarray(ti, dtype=np.int64)
    track_keypoint = np.asarray(tk, dtype=np.int64)
    # Two observations of one point in one image: a repeated (point, image) key.
    repeated = np.zeros(n, dtype=bool)
    if track_point.size:
        key = track_point * len(names) + track_image
        uniq, counts = np.unique(key, return_counts=True)
        repeated[(uniq[counts > 1] // len(names)).astype(np.int64)] = True

    # Keypoints from the database (numpy, in one piece; the model's points2D are the same
    # keypoints in the same order), the 3D point per keypoint from the tracks.
    images: dict[str, RegisteredImage] = {}
    with _database(database_path) as db:
        for k, iid in enumerate(reg_ids):
            im = rec.image(iid)
            kp = np.asarray(db.read_keypoints(iid), dtype=np.float64)[:, :2].reshape(-1, 2)
            if kp.shape[0] != im.num_points2D():
                raise MappingError(
                    f"image {im.name}: {kp.shape[0]} keypoints in the database but "
                    f"{im.num_points2D()} in the model"
                )
            ids = np.full(kp.shape[0], -1, dtype=np.int64)
            sel = track_image == k
            ids[track_keypoint[sel]] = point_ids[track_point[sel]]
            pose = im.cam_from_world()
            images[str(im.name)] = RegisteredImage(
                name=str(im.name),
                camera=_from_pycolmap_camera(rec.camera(im.camera_id)),
                R_cw=_ro(np.asarray(pose.rotation.matrix(), dtype=np.float64)),
                t=_ro(np.asarray(pose.translation, dtype=np.float64).reshape(3)),
                keypoints=_ro(kp),
                point3d_ids=_ro(ids),
            )
    warnings = []
    if repeated.any():
        warnings.append(
            f"{int(repeated.sum())} points have two observations in one image (kept, flagged "
            "in repeated_in_image)"
        )
    changed = [
        n
        for n, iid in zip(names, reg_ids, strict=True)
        if int(rec.image(iid).camera_id) not in (refined or set())
        and images[n].camera != state.cameras.get(int(rec.image(iid).camera_id))
    ]
    if changed:  # should not happen: the cameras are constant in the mapping
        warnings.append(f"camera parameters changed in the mapping for {_names(changed)}")
    return Reconstruction(
        image_names=names,
        images=images,
        point_ids=_ro(point_ids),
        xyz=_ro(xyz),
        point_errors=_ro(errors),
        track_point=_ro(track_point),
        track_image=_ro(track_image),
        track_keypoint=_ro(track_keypoint),
        repeated_in_image=_ro(repeated),
        other_models=others,
        unregistered=dict(sorted(unregistered.items())),
        deregistered=dict(sorted(deregistered.items())),
        model_dir=model_dir,
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
        seconds=time.perf_counter() - t0,
        warnings=tuple(warnings),
    )
