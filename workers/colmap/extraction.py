"""Feature extraction: the COLMAP database, its cameras and images, masks and SIFT
(:func:`extract_features`), and keypoints mapped through per-image pixel transforms
(:func:`transform_keypoints`)."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap

from .types import (
    CancelCheck,
    ColmapCamera,
    ColmapDatabaseError,
    ColmapInputError,
    ExtractionReport,
    FeatureExtractionError,
    FeatureOptions,
    FloatArray,
    ImageInput,
    ProgressCallback,
    _check_positive,
    _check_threads,
    _names,
    _raise_input,
    _to_pycolmap_camera,
)
from .watch import _database, _pycolmap_call, _RowCounter, _Watch


def _mask_dir(database_path: Path) -> Path:
    return database_path.parent / f"{database_path.stem}_masks"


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
