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
   spot of one image are named (service.photogrammetry.sfm_model.same_spot_pairs).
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
parts' appended with their image and point indices shifted: sfm_model.merge_models).

The models' poses come from COLMAP's (service.photogrammetry.rotation.poses_from_cam_from_world)
and their GSD in model units from sfm_model.model_gsd; the wording of the stage's warnings is
in :mod:`workers.stages.absolute_messages`.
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
from service.photogrammetry.interior import InteriorOrientation
from service.photogrammetry.intersection import intersect_measured
from service.photogrammetry.rotation import poses_from_cam_from_world
from service.photogrammetry.sfm_model import (
    OrientedModel,
    merge_models,
    model_gsd,
    same_spot_pairs,
    similar_model,
)

from ..context import StageContext
from ..errors import InputError, StageFailed
from ..outputs import AbsoluteOutput, InteriorOutput, ModelArrays, SfmOutput
from . import absolute_messages as say
from .interior import sfm_camera, sfm_interior_orientations

#: Uncertainty of the SfM poses seen in the image (px), added to each measurement's sigma.
MODEL_PX = 1.0
#: Two measurements of different points closer than this in one image are named (px).
SAME_SPOT_PX = 3.0

V = TypeVar("V")


def absolute(ctx: StageContext) -> None:
    sfm = ctx.output(SfmOutput)
    interior = ctx.output(InteriorOutput)
    cams = _Cameras(
        ctx,
        sfm.refined_cameras,
        sfm_interior_orientations(ctx, sfm.refined_cameras),
        {n: interior.mm_per_px(n) for n in interior.images},
    )
    block = cams.model(sfm.images, sfm.model)

    # 1. Each point's rays tested and intersected (one measured in a separate model's images
    # is not named as missing from the block).
    in_parts = {n for part in sfm.parts for n in part.images}
    rays = _intersect_points(
        ctx,
        block,
        cams,
        missing=lambda name: (
            not any(o.image in in_parts for o in ctx.inputs.observations if o.point == name)
        ),
    )
    # 2. The datum rule: control, or GNSS positions of the projection centres.
    d = _datum_points(ctx, block, rays)
    # 4. The adjustment frame at the datum's centre.
    frame = LocalFrame.create(crs=ctx.inputs.project_crs(), centre=d.centre)
    if frame.ballpark_vertical:
        ctx.warnings.extend(frame.notes)
    # 3. The block placed by it, the control's geometry judged.
    models = [_place_block(ctx, block, rays, d, frame)]
    # 5. The separate models of the SfM, each placed by its own control.
    for part in sfm.parts:
        placed = _place_part(ctx, cams.model(part.images, part.model), frame, cams)
        if placed is not None:
            models.append(placed)
    ctx.save_output(_output(ctx, d, frame, models))


@dataclass(frozen=True)
class _Model:
    """One SfM model (the block's or a separate part's) in its own frame, model units."""

    names: list[str]
    geometry: OrientedModel
    f: np.ndarray
    pp: np.ndarray
    gsd: float  # the median depth of the tie points times pixel / focal length
    index: dict[str, int]  # of the images

    @property
    def C(self) -> np.ndarray:
        return self.geometry.C

    @property
    def R(self) -> np.ndarray:
        return self.geometry.R

    @property
    def extent(self) -> np.ndarray:
        """The projection centres and (up to about 2000) tie points."""
        pts = self.geometry.points
        return np.vstack([self.C, pts[:: max(1, len(pts) // 2000)]])


@dataclass(frozen=True)
class _Cameras:
    """The images' cameras after the SfM: pixels -> ideal mm (``ios``), mm per pixel."""

    ctx: StageContext
    refined: dict[str, Any] | None  # the sfm stage's refined cameras
    ios: dict[str, InteriorOrientation]
    mm_px: dict[str, float]

    def model(self, names: list[str], arr: ModelArrays) -> _Model:
        """The SfM model of the images ``names`` with its cameras and GSD."""
        C, R = poses_from_cam_from_world(arr.R_cw, arr.t)
        cams = [sfm_camera(self.ctx, n, self.refined) for n in names]
        f = np.array([c.focal_mm for c in cams])
        pp = np.array([c.principal_point_mm for c in cams])
        geometry = OrientedModel(
            C=C,
            R=R,
            points=np.asarray(arr.points),
            obs_image=np.asarray(arr.obs_image, dtype=np.int64),
            obs_point=np.asarray(arr.obs_point, dtype=np.int64),
            obs_mm=np.asarray(arr.obs_mm),
        )
        gsd = 1.0  # no tie observations: one unit of the model
        if len(geometry.obs_image):
            gsd = model_gsd(
                position=C,
                rotation=R,
                points=geometry.points,
                obs_image=geometry.obs_image,
                obs_point=geometry.obs_point,
                pixel_over_focal=np.array([self.mm_px[n] for n in names]) / f,
            )
        return _Model(list(names), geometry, f, pp, gsd, {n: i for i, n in enumerate(names)})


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
    cams: _Cameras,
    missing: Callable[[str], bool] = lambda name: True,
) -> _Rays:
    """Step 1 of the module docstring in one model; ``missing(name)`` says whether a point
    measured in fewer than 2 of its images is named as left out."""
    by_point: dict[str, list[Any]] = {}
    for o in ctx.inputs.observations:
        if o.image in model.index:
            by_point.setdefault(o.point, []).append(o)
    _same_spot(ctx, by_point)
    out = _Rays([], {}, {}, {}, [])
    for p in ctx.inputs.points:
        obs = by_point.get(p.name, [])
        label = f"{p.role} point '{p.name}'"
        if len({o.image for o in obs}) >= 2:
            _intersect_point(ctx, model, cams, p.name, label, obs, out)
        elif missing(p.name):
            ctx.warnings.append(say.not_in_two_images(label, len(obs)))
    return out


def _intersect_point(
    ctx: StageContext,
    model: _Model,
    cams: _Cameras,
    name: str,
    label: str,
    obs: list[Any],
    out: _Rays,
) -> None:
    """One point's rays tested and the kept ones intersected in the model, into ``out``:
    its intersection and precision, its ray tests, its kept measurements (in ideal mm) and
    its dropped ones (named in the warnings, as a point left out)."""
    # The one conversion of the control measurements: pixels -> ideal mm.
    xy = np.vstack([cams.ios[o.image].pixel_to_ideal_mm([[o.col, o.row]]) for o in obs])
    px = np.array([cams.mm_px[o.image] for o in obs])
    sigma_mm = np.array([o.sigma_px for o in obs]) * px
    try:
        mp = intersect_measured(
            image_mm=xy,
            image_index=np.array([model.index[o.image] for o in obs]),
            position=model.C,
            rotation=model.R,
            focal_mm=model.f,
            principal_point_mm=model.pp,
            sigma_mm=np.hypot([o.sigma_px for o in obs], MODEL_PX) * px,
            floor_mm=ctx.options.control_observation_tolerance_px * px,
        )
    except PhotogrammetryError as exc:
        ctx.warnings.append(f"{label}: {exc}; left out")
        return
    imgs = [o.image for o in obs]
    cons = mp.consensus
    if mp.point is None or mp.cofactor is None:
        reason = cons.no_consensus_reason(imgs)
        ctx.warnings.append(f"{label}: {reason}; left out (check its measurements)")
        out.ray_tests[name] = {"status": cons.status, "images": imgs}
        return
    res_px = cons.residual_mm / px
    agreeing = [imgs[k] for k in np.flatnonzero(cons.inliers)]
    for j in mp.dropped:
        out.dropped.append(
            {
                "image": imgs[j],
                "point": name,
                "residual_px": float(res_px[j]),
                "statistic": float(cons.statistic[j]),
                "rays_agreeing": len(agreeing),
            }
        )
        ctx.warnings.append(say.dropped_measurement(name, imgs[j], res_px[j], agreeing))
    out.ray_tests[name] = {
        "status": cons.status,
        "images": imgs,
        "used": [imgs[j] for j in np.flatnonzero(mp.kept)],
        "residual_px": [float(v) for v in res_px],
    }
    out.model_xyz[name] = mp.point.tolist()
    # its own precision and a model deformation of one GSD
    out.model_sigma[name] = float(np.sqrt(np.trace(mp.cofactor) / 3.0 + model.gsd**2))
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


def _same_spot(ctx: StageContext, by_point: dict[str, list[Any]]) -> None:
    """Name two points measured at the same spot of one image (one of them mislabelled)."""
    obs = [o for measured in by_point.values() for o in measured]
    pairs = same_spot_pairs([o.image for o in obs], [[o.col, o.row] for o in obs], SAME_SPOT_PX)
    for a, b, d in pairs:
        if obs[a].point != obs[b].point:  # one point measured twice there is no mislabel
            ctx.warnings.append(say.same_spot(obs[a].point, obs[b].point, obs[a].image, d))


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


@dataclass
class _Placed:
    """A model of the SfM (the block's or a separate part's) in the adjustment frame."""

    names: list[str]
    geometry: OrientedModel
    placement: Placement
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
        return cls(
            names=list(model.names),
            geometry=similar_model(model.geometry, scale=s, rotation=Rs, translation=T),
            placement=placed,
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


def _place_block(
    ctx: StageContext, block: _Model, rays: _Rays, d: _DatumPoints, frame: LocalFrame
) -> _Placed:
    """Step 3: the block placed by its datum points, the points excluded from it named; a
    datum they cannot fix refuses the job, its weak directions are named."""
    try:
        placed = _place(block, d.source, d.source_sigma, d.given, d.sigma, frame, d.centre[2])
    except PhotogrammetryError as exc:
        raise StageFailed(
            f"control ({', '.join(d.labels)}): {exc}", stage="absolute", code="absolute_failed"
        ) from exc
    rob, assessment = placed.robust, placed.assessment
    excluded = _excluded(rob, d.keys, d.gnss)
    for e, x in zip(rob.excluded, excluded, strict=True):
        ctx.warnings.append(say.excluded_from_datum(d.labels[e], x))
    what = "GNSS positions" if d.gnss else "control"
    if assessment.undetermined:
        raise InputError(
            f"{what} ({', '.join(k for k, u in zip(d.keys, rob.kept, strict=True) if u)}): "
            f"{assessment.reason}",
            stage="absolute",
            code="weak_control",
        )
    ctx.warnings.extend(
        say.weak_directions(assessment, f"weak datum from the {what}", "the block's")
    )
    return _Placed.of(block, rays, placed, None if d.gnss else d.keys, excluded)


def _place_part(
    ctx: StageContext, model: _Model, frame: LocalFrame, cams: _Cameras
) -> _Placed | None:
    """A separate model (its own arbitrary frame, no usable tie points with the block) put
    into the adjustment frame by its own control, as the block in steps 1-3: the control
    points measured in at least 2 of its images intersected in its frame, the datum rule
    (no GNSS), the placing. Returns None, with the part named and the reason in the
    warnings, when its control cannot place it."""
    label = say.part_label(model.names)
    rays = _intersect_points(ctx, model, cams, missing=lambda name: False)
    control = [p for p in ctx.inputs.points if p.role == "control" and p.name in rays.model_xyz]
    listed = ", ".join(p.name for p in control) or "none"

    def left_out(why: str) -> None:
        ctx.warnings.append(say.part_left_out(label, why))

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
    ctx.warnings.extend(say.excluded_from_part(x, label) for x in excluded)
    ctx.warnings.extend(
        say.weak_directions(assessment, f"weak placing of {label} by its control", "its")
    )
    res = np.where(np.isfinite(ts[kept]), local[kept] - fit.apply(src[kept]), np.nan)
    rms = float(np.sqrt(np.nanmean(res**2)))
    ctx.warnings.append(say.part_joined(label, used, rms))
    return _Placed.of(model, rays, placed, [p.name for p in control], excluded)


def _first(dicts: Iterable[dict[str, V]]) -> dict[str, V]:
    """The dictionaries merged, the first one's entry of a key kept."""
    out: dict[str, V] = {}
    for d in dicts:
        for key, value in d.items():
            out.setdefault(key, value)
    return out


def _others_local(
    ctx: StageContext,
    frame: LocalFrame,
    model_xyz: dict[str, list[float]],
    given_local: dict[str, list[float]],
) -> dict[str, list[float]]:
    """The check points (and control left out of the datum) intersected in the models, in
    the adjustment frame: their given coordinates, a missing component from the model point
    (``model_xyz``, in that frame)."""
    others = [p for p in ctx.inputs.points if p.name in model_xyz and p.name not in given_local]
    if not others:
        return {}
    xyz = control_coordinates(others)[0]
    model_crs = frame.from_local(enu=np.array([model_xyz[p.name] for p in others]))
    xyz = np.where(np.isfinite(xyz), xyz, model_crs)
    return {p.name: row.tolist() for p, row in zip(others, frame.to_local(xyz=xyz), strict=True)}


def _output(
    ctx: StageContext, d: _DatumPoints, frame: LocalFrame, models: list[_Placed]
) -> AbsoluteOutput:
    """The block (``models[0]``, with the datum's fit and tests) and its placed parts in one:
    their arrays merged (:func:`merge_models`), the first model's entry of a point kept."""
    rob, assessment = models[0].placement.robust, models[0].placement.assessment
    fit, kept = rob.fit, rob.kept
    merged = merge_models([m.geometry for m in models])
    ctrl_model = _first(m.ctrl_model for m in models)
    given_local = _first(m.given_local for m in models)
    given_local.update(_others_local(ctx, frame, ctrl_model, given_local))
    return AbsoluteOutput(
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
        ray_tests=_first(m.rays.ray_tests for m in models),
        points_initial=ctrl_model,
        control_given_local=given_local,
        images=[n for m in models for n in m.names],
        C=merged.C,
        R=merged.R,
        points=merged.points,
        obs_image=merged.obs_image,
        obs_point=merged.obs_point,
        obs_mm=merged.obs_mm,
    )
