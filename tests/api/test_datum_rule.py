"""The datum rule (service.datum) in its three places: the job's submission (REST), the ingest
stage and the absolute stage give the same verdict for the same block. Three height-only
control points (components 'z', spread in plan) fix no plan parameter: refused in all three
with the same reason; with GNSS positions of the images accepted in all three (absolute then
takes its datum from the GNSS positions).

The worker block is a synthetic 2 x 3 block of a 300 x 200 px camera (service.synthetic.
simulate) whose true orientation stands in for the SfM model (no pycolmap), with tiny images
for ingest to read."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from service.crs import LocalFrame, ProjectCRS
from service.formats.tables import ImageObservation, PointRecord
from service.options import JobOptions
from service.photogrammetry.bundle.problem import PointRole
from service.photogrammetry.calibration import CameraCalibration
from service.photogrammetry.interior import InteriorOrientation
from service.photogrammetry.rotation import cam_from_world_from_rotation, rotation_matrix
from service.synthetic.simulate import simulate_block
from tests.api.conftest import Block, Env, assert_problem
from workers.block import ApproximateOrientation, BlockInputs
from workers.context import StageContext
from workers.errors import InputError
from workers.stages.absolute import absolute
from workers.stages.ingest import ingest
from workers.store import StageStore

_W, _H, _P = 300, 200, 0.02  # px, px, mm
CRS = ("EPSG:25833", "ellipsoidal")
CENTRE = [460000.0, 5550000.0, 300.0]
#: The reason the rule gives for height-only control (service.photogrammetry.control).
HEIGHT_ONLY = "0 control point(s) with planimetric coordinates: the plan position"


def _worker_block(root: Path) -> tuple[BlockInputs, StageStore, list[PointRecord], dict[str, Any]]:
    """The block folder's inputs with three height-only control points measured in its
    images, the outputs of the interior and sfm stages (the true orientation as the model),
    and the GNSS positions of the images (their true centres)."""
    b = simulate_block(
        rng_seed=3,
        strips=2,
        images_per_strip=3,
        focal_mm=6.0,
        format_mm=(_W * _P, _H * _P),
        pixel_mm=_P,
        flying_height_m=120.0,
        terrain_mean_m=0.0,
        terrain_relief_m=5.0,
        tie_points_per_image=40,
        image_sigma_mm=0.002,
    )
    p = b.problem
    names = [f"{n}.png" for n in p.image_names]
    frame = LocalFrame.create(
        crs=ProjectCRS.create(horizontal=CRS[0], vertical=CRS[1]), centre=CENTRE
    )
    ctrl = np.flatnonzero(p.point_role == PointRole.CONTROL)
    xyz = np.asarray(p.control_xyz)[ctrl]
    chosen = [0, 3, 4]  # two opposite corners and an edge: spread, not on a line
    assert np.linalg.matrix_rank(np.c_[xyz[chosen, :2], np.ones(3)]) == 3
    given = frame.from_local(enu=xyz[chosen])
    points = [
        PointRecord(f"H{k}", "control", float(g[0]), float(g[1]), float(g[2]), "z", 0.05, 0.01)
        for k, g in enumerate(given)
    ]
    u = np.asarray(p.obs_mm)
    pix = np.column_stack([u[:, 0] / _P + _W / 2, _H / 2 - u[:, 1] / _P])
    obs = [
        ImageObservation(names[p.obs_image[o]], f"H{k}", float(pix[o, 0]), float(pix[o, 1]), 0.5)
        for k, j in enumerate(ctrl[chosen])
        for o in np.flatnonzero(p.obs_point == j)
    ]
    (root / "images").mkdir(parents=True)
    for n in names:
        cv2.imwrite(str(root / "images" / n), np.full((_H, _W), 128, np.uint8))
    cam = CameraCalibration.from_dict(
        {
            "name": "cam",
            "kind": "digital",
            "focal_mm": 6.0,
            "principal_point_mm": [0.0, 0.0],
            "pixel_size_um": 1000 * _P,
            "sensor_px": [_W, _H],
        }
    )
    inputs = BlockInputs(
        root=root,
        crs_horizontal=CRS[0],
        crs_vertical=CRS[1],
        angle_unit="deg",
        allow_ballpark_vertical=False,
        cameras={"cam": cam},
        images=tuple(names),
        points=tuple(points),
        observations=tuple(obs),
    )
    store = StageStore(root / "work")
    io = InteriorOrientation.digital(width=_W, height=_H, pixel_size_mm=_P)
    store.save(
        "interior", {"images": {n: {"mm_per_px": _P, "interior": io.to_dict()} for n in names}}
    )
    R = rotation_matrix(*np.asarray(p.angles).T)
    C = np.asarray(p.position)
    R_cw = cam_from_world_from_rotation(R)
    tie = ~np.isin(p.obs_point, ctrl)
    tie_pts = np.unique(p.obs_point[tie])
    store.save(
        "sfm",
        {"images": names},
        {
            "R_cw": R_cw,
            "t": -np.einsum("kij,kj->ki", R_cw, C),
            "points": np.asarray(p.points)[tie_pts],
            "obs_image": p.obs_image[tie].astype(np.int64),
            "obs_point": np.searchsorted(tie_pts, p.obs_point[tie]).astype(np.int64),
            "obs_mm": u[tie],
        },
    )
    centres = frame.from_local(enu=C)
    gnss = {
        n: ApproximateOrientation(X=float(c[0]), Y=float(c[1]), Z=float(c[2]), sigma_position_m=0.1)
        for n, c in zip(names, centres, strict=True)
    }
    return inputs, store, points, gnss


def _run(stage: str, inputs: BlockInputs, store: StageStore) -> InputError | None:
    """Run one stage; the InputError it refuses the block with, or None."""
    ctx = StageContext(
        inputs=inputs,
        workdir=inputs.root / "work",
        options=JobOptions(),
        store=store,
        stage=stage,
        report_progress=lambda f: None,
        cancelled=lambda: False,
    )
    try:
        (ingest if stage == "ingest" else absolute)(ctx)
    except InputError as exc:
        return exc
    return None


def _submit(env: Env, block: Block, points: list[PointRecord], gnss: bool) -> Any:
    """The REST block with its control replaced by ``points`` (measured in every image)."""
    for p in block.points.values():
        assert env.delete(f"{block.base}/points/{p['id']}").status_code == 204
    items = [
        {"name": p.name, "role": p.role, "X": p.X, "Y": p.Y, "Z": p.Z, "components": p.components}
        for p in points
    ]
    assert env.post(f"{block.base}/points", json={"items": items}).status_code == 200
    obs = [
        {"image": img, "point": p.name, "col": 5.0 + 10 * k, "row": 4.0 + 8 * j}
        for j, img in enumerate(block.images)
        for k, p in enumerate(points)
    ]
    assert env.post(f"{block.base}/observations", json={"items": obs}).status_code == 200
    if gnss:
        for i, img in enumerate(block.images.values()):
            r = env.put(
                f"{block.base}/images/{img['id']}/approximate-orientation",
                json={"X": CENTRE[0] + 40 * i, "Y": CENTRE[1] + 30 * (i % 2), "Z": 420.0},
            )
            assert r.status_code == 200, r.text
    return env.post(f"{block.base}/jobs")


def test_three_height_only_control_points_are_refused_in_all_three_places(
    env: Env, block: Block, tmp_path: Path
) -> None:
    inputs, store, points, _ = _worker_block(tmp_path)
    assert_problem(_submit(env, block, points, gnss=False), 422, "control point", HEIGHT_ONLY)
    at_ingest = _run("ingest", inputs, store)
    assert at_ingest is not None
    assert at_ingest.code == "too_few_control"
    assert at_ingest.stage == "ingest"
    assert HEIGHT_ONLY in str(at_ingest)
    at_absolute = _run("absolute", inputs, store)
    assert at_absolute is not None
    assert at_absolute.code == "too_few_control"
    assert at_absolute.stage == "absolute"
    assert HEIGHT_ONLY in str(at_absolute)


def test_three_height_only_control_points_with_gnss_are_accepted_in_all_three_places(
    env: Env, block: Block, tmp_path: Path
) -> None:
    inputs, store, points, gnss = _worker_block(tmp_path)
    inputs = dataclasses.replace(inputs, approximate=gnss)
    assert _submit(env, block, points, gnss=True).status_code == 202
    assert _run("ingest", inputs, store) is None
    assert _run("absolute", inputs, store) is None
    meta, _ = store.load("absolute")
    assert meta["datum"] == "gnss"
    assert any(
        "control not used for the datum" in w and HEIGHT_ONLY in w for w in meta["_warnings"]
    )
    assert meta["excluded_control"] == []


@pytest.mark.parametrize("n_gnss", [0, 3])
def test_datum_of_reads_point_records(n_gnss: int) -> None:
    """service.datum.datum_of on the block folder's point records (the database's Point has
    the same fields): three height-only points refused, with 3 GNSS positions the GNSS."""
    from service.datum import datum_of

    pts = [
        PointRecord(f"H{k}", "control", 460000.0 + 90 * k, 5550000.0 + 50 * k**2, 300.0, "z")
        for k in range(3)
    ]
    v = datum_of(pts, n_gnss)
    assert v.source == (None if n_gnss < 3 else "gnss")
    assert HEIGHT_ONLY in str(v.control_defect)
