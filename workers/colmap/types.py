"""Types of the pycolmap boundary: errors, inputs, options, results, the camera.

Everything here is plain Python, numpy arrays and frozen dataclasses; pycolmap is used only to
check a :class:`ColmapCamera` and to project through it (:func:`camera_img_from_cam`,
:func:`camera_cam_from_img`). The ``_``-names are shared by the modules of the package only.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NoReturn, TypeVar

import numpy as np
import pycolmap
from numpy.typing import NDArray

from ..errors import InputError, PipelineError

#: ``cancel()``: True once the job is cancelled (called from a helper thread too).
CancelCheck = Callable[[], bool]
#: ``progress(done, total)``: images extracted or pairs matched so far, of the total.
ProgressCallback = Callable[[int, int], None]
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

    Held fixed in the mapping, unless its id is in :attr:`MapperOptions.refine_cameras` (a
    camera without a protocol).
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
        ... nearer than this (units of ``positions``; None: no limit).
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


def _raise_input(msg: str) -> NoReturn:
    raise ColmapInputError(msg)
