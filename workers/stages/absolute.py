"""Stage 6, absolute: the control points into the model, the model into the adjustment frame.

1. Each control and check point's measurements (pixels -> ideal mm here, once, through the
   SfM's cameras: the unit of ``control_observations`` that adjust reads) are tested and
   intersected in the SfM model (service.photogrammetry.intersection.intersect_measured: the
   consensus of its rays by their own precision, ``sigma_px`` of the measurement and
   ``MODEL_PX`` of the SfM poses). Rays outside the consensus are dropped and named
   (PITFALLS.md: mislabelled measurements are common) unless they are within
   ``control_observation_tolerance_px`` (a floor: a ray is never dropped for less). A point
   whose rays have no consensus (two rays that disagree: no test can say which is wrong;
   several equal sets) is left out and named with its images. Two points measured at the same
   spot of one image are named.
2. The datum rule (service.datum.datum_of, as at submission and ingest): the control
   intersected here when it can fix the datum, else GNSS positions of 3 or more oriented
   images (the model's projection centres mapped onto them), else the job is refused with the
   reason.
3. The model is placed by it (service.photogrammetry.control.place_by_control): the robust
   7-parameter similarity, each point tested against the others with its stated sigma, its
   model point's precision and a model deformation of one GSD, no fixed distance; missing
   heights of planimetric points (and the local frame's curvature for them) from the model;
   then the control's geometry judged: weak directions are named in the warnings with their
   sigmas; a datum the control cannot fix refuses the job with the reason.
4. The adjustment frame is a local ENU frame at the control's centre (service.crs.LocalFrame).
5. Separate models of the SfM (``parts`` of the sfm stage: images that share no usable tie
   points with the block, each model in its own arbitrary frame) are each placed in the
   adjustment frame by their own control (:func:`_place_part`): the control points measured in
   at least 2 of its images are intersected in its frame as in step 1, and the same rule and
   placing as in steps 2 and 3 (no GNSS) put it there. A placed part is named ("joined to the
   block through control points ...") and adjusted with the block (its tie points separate
   points, the control tying it to the frame); a part its control cannot place is named with
   the reason and left out.

Output keys read by adjust: ``images`` (the block's and the joined parts' images, in the order
of the arrays), ``excluded_control``, ``dropped_observations``, ``control_observations`` (each
with ``image_mm`` and ``sigma_mm``: the measurement in ideal mm and its own sigma, besides
the pixels), ``points_initial``, ``frame_centre``, ``control_given_local`` (the given
coordinates in the adjustment frame; a component not given holds the model's value, so it is
finite, and its sigma in adjust is infinite); arrays ``C``, ``R``, ``points`` (tie points)
and the tie observations ``obs_image``, ``obs_point``, ``obs_mm`` (the sfm stage's, the
parts' appended with their image and point indices shifted).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from service.crs import LocalFrame
from service.datum import control_coordinates, datum_of, datum_refusal
from service.photogrammetry.control import (
    MIN_CONTROL_POINTS,
    Placement,
    RobustSimilarity,
    place_by_control,
)
from service.photogrammetry.errors import PhotogrammetryError
from service.photogrammetry.intersection import intersect_measured
from service.photogrammetry.rotation import rotation_from_cam_from_world

from ..context import StageContext
from ..errors import InputError, StageFailed
from ..outputs import AbsoluteOutput, InteriorOutput, ModelArrays, SfmOutput
from .interior import sfm_camera, sfm_interior_orientations

#: Uncertainty of the SfM poses seen in the image (px), added to each measurement's sigma.
MODEL_PX = 1.0
#: Two measurements of different points closer than this in one image are named (px).
SAME_SPOT_PX = 3.0

V = TypeVar("V")


def model_poses(model: ModelArrays) -> tuple[np.ndarray, np.ndarray]:
    """Projection centres ``C = -R_cw^T t`` and image-to-model rotations of the SfM model."""
    R_cw, t = model.R_cw, model.t
    C = -np.einsum("kji,kj->ki", R_cw, t)
    return C, rotation_from_cam_from_world(R_cw)


@dataclass(frozen=True)
class _Model:
    """One SfM model (the block's or a separate part's), model units."""

    names: list[str]
    C: np.ndarray
    R: np.ndarray
    f: np.ndarray
    pp: np.ndarray
    gsd: float  # the median depth of the tie points times pixel / focal length
    arrays: ModelArrays
    index: dict[str, int]  # of the images

    @property
    def extent(self) -> np.ndarray:
        """The projection centres and (up to about 2000) tie points."""
        pts = self.arrays.points
        return np.vstack([self.C, pts[:: max(1, len(pts) // 2000)]])


def _model(
    ctx: StageContext,
    names: list[str],
    arr: ModelArrays,
    refined: dict[str, Any] | None,
    mm_px: dict[str, float],
) -> _Model:
    C, R = model_poses(arr)
    f = np.array([sfm_camera(ctx, n, refined).focal_mm for n in names])
    pp = np.array([sfm_camera(ctx, n, refined).principal_point_mm for n in names])
    oi, op = arr.obs_image, arr.obs_point
    gsd = 1.0
    if len(oi):
        depth = np.einsum("kji,kj->ki", R[oi], arr.points[op] - C[oi])[:, 2]
        px_f = np.array([mm_px[n] for n in names]) / f
        gsd = float(np.median(np.abs(depth) * px_f[oi]))
    return _Model(list(names), C, R, f, pp, gsd, arr, {n: i for i, n in enumerate(names)})


def _angle(rad: float) -> str:
    deg = float(np.degrees(rad))
    return f"{deg:.2f} deg" if deg >= 1.0 else f"{1000 * deg:.0f} mdeg"


def _weak_messages(assessment: Any, lead: str, whose: str) -> list[str]:
    """One warning per weak datum direction of a control assessment (its sigma, the shift
    it allows at the edge, the control that would fix it)."""
    out = []
    for w in assessment.weak:
        size = _angle(w.sigma) if w.kind == "rotation" else f"{1e6 * w.sigma:.0f} ppm"
        out.append(
            f"{lead}: {w.name} has a standard deviation of {size} (moves {whose} edge by "
            f"{w.effect_m:.2f} m); control that would fix it: {w.advice}"
        )
    return out


def _excluded(rob: RobustSimilarity, keys: list[str], gnss: bool) -> list[dict[str, Any]]:
    """The points the robust similarity excluded, with their leave-one-out test."""
    out = []
    for e in (int(x) for x in rob.excluded):
        d = rob.residual[e]
        out.append(
            {
                "point": keys[e],
                "gnss": gnss,
                "loo_residual_m": float(np.linalg.norm(np.nan_to_num(d))),
                "residual_m": [None if not np.isfinite(v) else float(v) for v in d],
                "sigma_m": float(np.sqrt(np.nansum(rob.sigma_residual[e] ** 2))),
                "statistic": float(rob.statistic[e]),
                "p_value": float(rob.p_value[e]),
            }
        )
    return out


def _first(dicts: Iterable[dict[str, V]]) -> dict[str, V]:
    """The dictionaries merged, the first one's entry of a key kept."""
    out: dict[str, V] = {}
    for d in dicts:
        for key, value in d.items():
            out.setdefault(key, value)
    return out


def _place(
    model: _Model,
    src: np.ndarray,
    src_sigma: np.ndarray,
    given: np.ndarray,
    ts: np.ndarray,
    frame: LocalFrame,
    height_start: float,
) -> Placement:
    return place_by_control(
        source=src,
        source_sigma=src_sigma,
        given=given,
        given_sigma=ts,
        extent=model.extent,
        source_gsd=model.gsd,
        up=model.R[:, :, 2].mean(axis=0),  # image +z' (towards the sky for an aerial image)
        height_start=height_start,
        to_target=lambda xyz: frame.to_local(xyz=xyz),
        from_target=lambda enu: frame.from_local(enu=enu),
    )


def absolute(ctx: StageContext) -> None:
    inputs = ctx.inputs
    sfm = ctx.output(SfmOutput)
    refined = sfm.refined_cameras
    ios = sfm_interior_orientations(ctx, refined)
    interior = ctx.output(InteriorOutput)
    mm_px = {n: interior.mm_per_px(n) for n in interior.images}
    block = _model(ctx, sfm.images, sfm.model, refined, mm_px)

    # 1. Each point's rays tested and intersected.
    in_parts = {n for part in sfm.parts for n in part.images}
    rays = _intersect_points(
        ctx,
        block,
        ios,
        mm_px,
        missing=lambda name: (
            not any(o.image in in_parts for o in inputs.observations if o.point == name)
        ),
    )
    # 2. The datum rule: control, or GNSS positions of the projection centres.
    d = _datum_points(ctx, block, rays)
    frame = LocalFrame.create(crs=inputs.project_crs(), centre=d.centre)
    if frame.ballpark_vertical:
        ctx.warnings.extend(frame.notes)

    # 3. The similarity and the control's geometry.
    try:
        placed = _place(block, d.source, d.source_sigma, d.given, d.sigma, frame, d.centre[2])
    except PhotogrammetryError as exc:
        raise StageFailed(
            f"control ({', '.join(d.labels)}): {exc}", stage="absolute", code="absolute_failed"
        ) from exc
    rob, assessment = placed.robust, placed.assessment
    fit, kept = rob.fit, rob.kept
    excluded = _excluded(rob, d.keys, d.gnss)
    for e, x in zip(rob.excluded, excluded, strict=True):
        ctx.warnings.append(
            f"{d.labels[e]} excluded from the datum: its given coordinates are "
            f"{x['loo_residual_m']:.2f} m from where the others put it (expected within about "
            f"{x['sigma_m']:.2f} m from its stated sigma and the model's precision; test "
            f"statistic {rob.statistic[e]:.1f}, p = {rob.p_value[e]:.1e})"
        )
    what = "GNSS positions" if d.gnss else "control"
    if assessment.undetermined:
        raise InputError(
            f"{what} ({', '.join(k for k, u in zip(d.keys, kept, strict=True) if u)}): "
            f"{assessment.reason}",
            stage="absolute",
            code="weak_control",
        )
    ctx.warnings.extend(_weak_messages(assessment, f"weak datum from the {what}", "the block's"))
    models = [_Placed.of(block, rays, placed, None if d.gnss else d.keys, excluded)]

    # 5. The separate models of the SfM, each placed by its own control.
    for part in sfm.parts:
        got = _place_part(
            ctx, _model(ctx, part.images, part.model, refined, mm_px), frame, ios, mm_px
        )
        if got is not None:
            models.append(got)
    # The block and its placed parts in one: their images, tie points and observations (each
    # part's image and point indices shifted), the first model's entry of a point kept.
    image_at = np.cumsum([0] + [len(m.names) for m in models])
    point_at = np.cumsum([0] + [len(m.points) for m in models])
    ray_tests = _first(m.rays.ray_tests for m in models)
    ctrl_model = _first(m.ctrl_model for m in models)
    given_local = _first(m.given_local for m in models)
    # Check points (and control left out above) in the adjustment frame; a missing
    # component from the model point.
    others = [p for p in inputs.points if p.name in ctrl_model and p.name not in given_local]
    if others:
        xyz = control_coordinates(others)[0]
        model_crs = frame.from_local(enu=np.array([ctrl_model[p.name] for p in others]))
        xyz = np.where(np.isfinite(xyz), xyz, model_crs)
        for p, row in zip(others, frame.to_local(xyz=xyz), strict=True):
            given_local[p.name] = row.tolist()
    ctx.save_output(
        AbsoluteOutput(
            frame_centre=d.centre.tolist(),
            scale=fit.scale,
            similarity_residuals_m={
                key: fit.residuals[i].tolist() for i, key in enumerate(d.keys) if kept[i]
            },
            similarity_tests={
                key: {
                    "statistic": None if not np.isfinite(rob.statistic[i]) else rob.statistic[i],
                    "dof": int(rob.dof[i]),
                    "kept": bool(kept[i]),
                }
                for i, key in enumerate(d.keys)
            },
            datum="gnss" if d.gnss else "control",
            datum_assessment=assessment.to_dict(),
            excluded_control=[x for m in models for x in m.excluded],
            dropped_observations=[x for m in models for x in m.rays.dropped],
            control_observations=[x for m in models for x in m.rays.used_obs],
            ray_tests=ray_tests,
            points_initial=ctrl_model,
            control_given_local=given_local,
            images=[n for m in models for n in m.names],
            C=np.vstack([m.C for m in models]),
            R=np.concatenate([m.R for m in models]),
            points=np.vstack([m.points for m in models]),
            obs_image=np.concatenate(
                [m.obs_image + i for m, i in zip(models, image_at, strict=False)]
            ).astype(np.int64),
            obs_point=np.concatenate(
                [m.obs_point + i for m, i in zip(models, point_at, strict=False)]
            ).astype(np.int64),
            obs_mm=np.vstack([m.obs_mm for m in models]),
        )
    )


@dataclass(frozen=True)
class _DatumPoints:
    """What fixes the block's datum: its control points or the GNSS positions of images."""

    gnss: bool
    keys: list[str]  # point or image names
    labels: list[str]  # for messages
    source: np.ndarray  # (n, 3) in the model
    source_sigma: np.ndarray
    given: np.ndarray  # (n, 3) in the project CRS, NaN for a height not given
    sigma: np.ndarray  # (n, 3), inf for a component not given
    centre: np.ndarray  # of the adjustment frame


def _datum_points(ctx: StageContext, block: _Model, rays: _Rays) -> _DatumPoints:
    """The datum rule (:func:`service.datum.datum_of`, as at submission and ingest) on the
    control intersected in the oriented images and their GNSS positions; refuses the block
    when neither can fix the datum."""
    inputs = ctx.inputs
    control = [p for p in inputs.points if p.role == "control" and p.name in rays.model_xyz]
    gnss = [n for n in block.names if n in inputs.approximate]
    verdict = datum_of(control, len(gnss))
    if verdict.source is None:
        raise InputError(
            f"control: {datum_refusal(verdict, 'intersected', ' in the oriented images')} "
            f"(points: {', '.join(repr(p.name) for p in control) or 'none'})",
            stage="absolute",
            code="too_few_control",
        )
    if verdict.source == "gnss":
        if control:
            ctx.warnings.append(
                f"control not used for the datum: {verdict.control_defect}; GNSS positions used"
            )
        apx = [inputs.approximate[n] for n in gnss]
        given = np.array([[a.X, a.Y, a.Z] for a in apx])
        return _DatumPoints(
            gnss=True,
            keys=list(gnss),
            labels=[f"GNSS position of image '{n}'" for n in gnss],
            source=block.C[[block.index[n] for n in gnss]],
            source_sigma=np.full(len(gnss), block.gsd),
            given=given,
            sigma=np.array([[a.sigma_position_m] * 3 for a in apx]),
            centre=given.mean(axis=0),
        )
    given, sigma = control_coordinates(control)
    hz = np.isfinite(given[:, 2])
    return _DatumPoints(
        gnss=False,
        keys=[p.name for p in control],
        labels=[f"control point '{p.name}'" for p in control],
        source=np.array([rays.model_xyz[p.name] for p in control]),
        source_sigma=np.array([rays.model_sigma[p.name] for p in control]),
        given=given,
        sigma=sigma,
        centre=np.array(
            [given[:, 0].mean(), given[:, 1].mean(), given[hz, 2].mean() if hz.any() else 0.0]
        ),
    )


@dataclass
class _Placed:
    """A model of the SfM (the block's or a separate part's) in the adjustment frame."""

    names: list[str]
    C: np.ndarray
    R: np.ndarray
    points: np.ndarray
    obs_image: np.ndarray
    obs_point: np.ndarray
    obs_mm: np.ndarray
    rays: _Rays
    ctrl_model: dict[str, list[float]]
    given_local: dict[str, list[float]]
    excluded: list[dict[str, Any]]

    @classmethod
    def of(
        cls,
        model: _Model,
        rays: _Rays,
        placed: Placement,
        control: list[str] | None,
        excluded: list[dict[str, Any]],
    ) -> _Placed:
        """The model through the placing's similarity; ``control``: the names of the rows
        of ``placed.target`` (the given coordinates in the adjustment frame), None when the
        placing was by GNSS positions."""
        fit = placed.robust.fit
        s, Rs, T = fit.scale, fit.rotation, fit.translation
        arr = model.arrays
        return cls(
            names=list(model.names),
            C=T + s * model.C @ Rs.T,
            R=np.einsum("ij,kjl->kil", Rs, model.R),
            points=T + s * arr.points @ Rs.T,
            obs_image=np.asarray(arr.obs_image, dtype=np.int64),
            obs_point=np.asarray(arr.obs_point, dtype=np.int64),
            obs_mm=np.asarray(arr.obs_mm),
            rays=rays,
            ctrl_model={
                n: (T + s * Rs @ np.asarray(x)).tolist() for n, x in rays.model_xyz.items()
            },
            given_local=(
                {}
                if control is None
                else {n: row.tolist() for n, row in zip(control, placed.target, strict=True)}
            ),
            excluded=excluded,
        )


def _place_part(
    ctx: StageContext,
    model: _Model,
    frame: LocalFrame,
    ios: dict[str, Any],
    mm_px: dict[str, float],
) -> _Placed | None:
    """A separate model (its own arbitrary frame, no usable tie points with the block) put
    into the adjustment frame by its own control, as the block in steps 1-3: the control
    points measured in at least 2 of its images intersected in its frame, the datum rule
    (no GNSS), the placing. Returns None, with the part named and the reason in the
    warnings, when its control cannot place it."""
    inputs = ctx.inputs
    names = model.names
    label = f"a separate model of {len(names)} images ({', '.join(names)})"
    rays = _intersect_points(ctx, model, ios, mm_px, missing=lambda name: False)
    control = [p for p in inputs.points if p.role == "control" and p.name in rays.model_xyz]
    listed = ", ".join(p.name for p in control) or "none"

    def left_out(why: str) -> None:
        ctx.warnings.append(f"{label} was left out: {why}")

    given, ts = control_coordinates(control)
    verdict = datum_of(control, 0)
    if verdict.source is None:
        if len(control) < MIN_CONTROL_POINTS:
            left_out(
                f"{len(control)} control point(s) measured in at least 2 of its images "
                f"({listed}), {MIN_CONTROL_POINTS} needed to place it"
            )
        else:
            left_out(f"its control ({listed}) cannot place it: {verdict.control_defect}")
        return None
    src = np.array([rays.model_xyz[p.name] for p in control])
    src_sigma = np.array([rays.model_sigma[p.name] for p in control])
    z0 = float(frame.from_local(enu=np.zeros((1, 3)))[0, 2])
    try:
        placed = _place(model, src, src_sigma, given, ts, frame, z0)
    except PhotogrammetryError as exc:
        left_out(f"no similarity from its control ({listed}): {exc}")
        return None
    rob, assessment, local = placed.robust, placed.assessment, placed.target
    fit, kept = rob.fit, rob.kept
    used = [p.name for p, u in zip(control, kept, strict=True) if u]
    if assessment.undetermined:
        left_out(f"its control ({', '.join(used)}) cannot place it: {assessment.reason}")
        return None
    excluded = _excluded(rob, [p.name for p in control], False)
    for x in excluded:
        ctx.warnings.append(
            f"control point '{x['point']}' excluded from the placing of {label}: its "
            f"given coordinates are {x['loo_residual_m']:.2f} m from where the others put it"
        )
    ctx.warnings.extend(
        _weak_messages(assessment, f"weak placing of {label} by its control", "its")
    )
    res = np.where(np.isfinite(ts[kept]), local[kept] - fit.apply(src[kept]), np.nan)
    rms = float(np.sqrt(np.nanmean(res**2)))
    ctx.warnings.append(
        f"{label} joined to the block through control points {', '.join(used)} "
        f"(similarity residuals {rms:.3f} m RMS)"
    )
    return _Placed.of(model, rays, placed, [p.name for p in control], excluded)


@dataclass
class _Rays:
    """The control and check points intersected in one model (:func:`_intersect_points`)."""

    dropped: list[dict[str, Any]]
    ray_tests: dict[str, dict[str, Any]]
    model_xyz: dict[str, list[float]]
    model_sigma: dict[str, float]
    used_obs: list[dict[str, Any]]


def _intersect_points(
    ctx: StageContext,
    model: _Model,
    ios: dict[str, Any],
    mm_px: dict[str, float],
    missing: Callable[[str], bool] = lambda name: True,
) -> _Rays:
    """Step 1 of the module docstring in one model; ``missing(name)`` says whether a point
    measured in fewer than 2 of its images is named as left out."""
    index = model.index
    by_point: dict[str, list[Any]] = {}
    for o in ctx.inputs.observations:
        if o.image in index:
            by_point.setdefault(o.point, []).append(o)
    _same_spot(ctx, by_point)
    out = _Rays([], {}, {}, {}, [])
    for p in ctx.inputs.points:
        obs = by_point.get(p.name, [])
        label = f"{p.role} point '{p.name}'"
        if len({o.image for o in obs}) < 2:
            if missing(p.name):
                ctx.warnings.append(
                    f"{label} is measured in {len(obs)} oriented image(s): "
                    "outside the block or not measured; left out"
                )
            continue
        # The one conversion of the control measurements: pixels -> ideal mm.
        xy = np.vstack([ios[o.image].pixel_to_ideal_mm([[o.col, o.row]]) for o in obs])
        px = np.array([mm_px[o.image] for o in obs])
        sigma_mm = np.array([o.sigma_px for o in obs]) * px
        try:
            mp = intersect_measured(
                image_mm=xy,
                image_index=np.array([index[o.image] for o in obs]),
                position=model.C,
                rotation=model.R,
                focal_mm=model.f,
                principal_point_mm=model.pp,
                sigma_mm=np.hypot([o.sigma_px for o in obs], MODEL_PX) * px,
                floor_mm=ctx.options.control_observation_tolerance_px * px,
            )
        except PhotogrammetryError as exc:
            ctx.warnings.append(f"{label}: {exc}; left out")
            continue
        imgs = [o.image for o in obs]
        cons = mp.consensus
        if mp.point is None or mp.cofactor is None:
            ctx.warnings.append(
                f"{label}: {_no_consensus(imgs, cons.status, cons.candidates)}; left out "
                "(check its measurements)"
            )
            out.ray_tests[p.name] = {"status": cons.status, "images": imgs}
            continue
        res_px = cons.residual_mm / px
        agreeing = np.flatnonzero(cons.inliers)
        for j in mp.dropped:
            out.dropped.append(
                {
                    "image": imgs[j],
                    "point": p.name,
                    "residual_px": float(res_px[j]),
                    "statistic": float(cons.statistic[j]),
                    "rays_agreeing": int(agreeing.size),
                }
            )
            ctx.warnings.append(
                f"measurement of '{p.name}' in image '{imgs[j]}' dropped: {res_px[j]:.1f} px "
                f"from the intersection of its {agreeing.size} agreeing rays "
                f"(images {', '.join(repr(imgs[k]) for k in agreeing)}); "
                "a measurement of another target?"
            )
        out.ray_tests[p.name] = {
            "status": cons.status,
            "images": imgs,
            "used": [imgs[j] for j in np.flatnonzero(mp.kept)],
            "residual_px": [float(v) for v in res_px],
        }
        out.model_xyz[p.name] = mp.point.tolist()
        # its own precision and a model deformation of one GSD
        out.model_sigma[p.name] = float(np.sqrt(np.trace(mp.cofactor) / 3.0 + model.gsd**2))
        out.used_obs += [
            {
                "image": o.image,
                "point": o.point,
                "col": o.col,
                "row": o.row,
                "sigma_px": o.sigma_px,
                "image_mm": xy[j].tolist(),
                "sigma_mm": float(sigma_mm[j]),
            }
            for j, o in enumerate(obs)
            if mp.kept[j]
        ]
    return out


def _no_consensus(imgs: list[str], status: str, candidates: tuple[tuple[int, ...], ...]) -> str:
    """Why the rays of a point in the images ``imgs`` have no consensus."""
    if len(imgs) == 2:
        return (
            "its 2 rays (images "
            + ", ".join(f"'{i}'" for i in imgs)
            + ") disagree: no test can say which measurement is wrong"
        )
    head = f"its {len(imgs)} rays (images {', '.join(repr(i) for i in imgs)}) have no consensus"
    if status != "ambiguous":
        return head + ": no two of them agree"
    sets = "; ".join("+".join(repr(imgs[j]) for j in cand) for cand in candidates)
    return (
        head
        + f": equally large sets agree ({sets}), the data cannot tell which measurement is wrong"
    )


def _same_spot(ctx: StageContext, by_point: dict[str, list[Any]]) -> None:
    """Name two points measured at the same spot of one image (one of them mislabelled)."""
    per_image: dict[str, list[Any]] = {}
    for obs in by_point.values():
        for o in obs:
            per_image.setdefault(o.image, []).append(o)
    for image, obs in per_image.items():
        for a in range(len(obs)):
            for b in range(a + 1, len(obs)):
                d = float(np.hypot(obs[a].col - obs[b].col, obs[a].row - obs[b].row))
                if d <= SAME_SPOT_PX:
                    ctx.warnings.append(
                        f"points '{obs[a].point}' and '{obs[b].point}' are measured at the "
                        f"same spot of image '{image}' ({d:.1f} px apart): one of them is "
                        "probably mislabelled"
                    )
