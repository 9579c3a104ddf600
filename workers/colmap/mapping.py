"""Mapping: pycolmap's incremental mapping with fixed cameras (:func:`reconstruct`), the check
of every registered image, the other models as separate parts, the joining of weak parts
into the kept model, and the conversion of a model into a :class:`Reconstruction`."""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .matching import _DbState, _read_db_state
from .types import (
    _USABLE_CONFIGS,
    CancelCheck,
    MapperOptions,
    MappingError,
    NoModelError,
    Reconstruction,
    RegisteredImage,
    _check_positive,
    _check_threads,
    _from_pycolmap_camera,
    _names,
    _raise_input,
    _ro,
)
from .watch import _database, _pycolmap_call, _Watch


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
