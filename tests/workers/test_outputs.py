"""workers.outputs: every stage's typed output goes through the work folder's files and back
unchanged, keeps the files' layout (a work folder written as dicts reads the same), ignores
the store's bookkeeping keys, and names a missing field."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.options import JobOptions
from workers.outputs import (
    OUTPUTS,
    AbsoluteOutput,
    AdjustOutput,
    FeaturesOutput,
    IngestOutput,
    InteriorOutput,
    MatchingOutput,
    ModelArrays,
    ReportOutput,
    SfmOutput,
    SfmPart,
)
from workers.store import StageStore

rng = np.random.default_rng(7)


def _model(n_img: int, n_pts: int, n_obs: int) -> ModelArrays:
    return ModelArrays(
        R_cw=rng.normal(size=(n_img, 3, 3)),
        t=rng.normal(size=(n_img, 3)),
        points=rng.normal(size=(n_pts, 3)),
        obs_image=rng.integers(0, n_img, n_obs),
        obs_point=rng.integers(0, n_pts, n_obs),
        obs_mm=rng.normal(size=(n_obs, 2)),
    )


def _samples() -> list[Any]:
    return [
        IngestOutput({"a.tif": [1000, 800], "b.tif": [1000, 800]}),
        InteriorOutput({"a.tif": {"width": 1000, "height": 800, "mm_per_px": 0.021}}),
        FeaturesOutput(
            keypoints={"a.tif": 812},
            virtual={"a.tif": {"p": 0.02, "w": 1000.0, "h": 800.0}},
            approximate_images={"a.tif": "phone"},
            refine_camera_ids=[2],
        ),
        MatchingOutput("exhaustive", 6, 5),
        SfmOutput(
            images=["a.tif", "b.tif"],
            model=_model(2, 5, 9),
            refined_cameras={"phone": {"focal_mm": 4.4}},
            refined_camera_model="OPENCV",
            joined={"c.tif": "second mapping"},
            mean_reprojection_error_px=0.4,
            parts=[SfmPart(["c.tif", "d.tif"], _model(2, 3, 6)), SfmPart(["e"], _model(1, 2, 2))],
        ),
        AbsoluteOutput(
            frame_centre=[1.0, 2.0, 3.0],
            scale=1.5,
            datum="control",
            excluded_control=[{"point": "101", "reason": "off"}],
            points_initial={"101": [1.0, 2.0, 3.0]},
            C=rng.normal(size=(2, 3)),
            R=rng.normal(size=(2, 3, 3)),
            points=rng.normal(size=(4, 3)),
            images=["a.tif", "b.tif"],
            obs_image=np.array([0, 1]),
            obs_point=np.array([3, 3]),
            obs_mm=rng.normal(size=(2, 2)),
        ),
        AdjustOutput(
            exterior=[{"image": "a.tif"}],
            points=[{"name": "101"}],
            sigma0=1.02,
            redundancy=120,
            observations=400,
            unknowns=280,
            iterations=4,
            datum="control",
            rms_image_residual_um=2.1,
            rms_image_residual_px=0.1,
            tie_points=4,
            multiplicity_histogram={"2": 3, "3": 1},
            rejected_observations=[],
            image_sigma_um=2.0,
            tie_point_xyz=rng.normal(size=(4, 3)),
            tie_obs_point=np.array([0, 0, 1, 1]),
            tie_obs_image=np.array([0, 1, 0, 1]),
            calibration=[[1.0, 0.1], [0.1, 1.0]],
        ),
        ReportOutput({"sigma0": 1.02, "warnings": ["w"]}),
    ]


def _equal(a: Any, b: Any) -> bool:
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray):
        return bool(np.array_equal(a, b))
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_equal, a, b))
    return bool(a == b)


@pytest.mark.parametrize("output", _samples(), ids=lambda o: o.STAGE)
def test_an_output_reads_back_unchanged(output: Any, tmp_path: Path) -> None:
    store = StageStore(tmp_path)
    meta, arrays = output.to_json()
    # The store adds its bookkeeping (the pipeline's time and warnings; a cache's key).
    store.save(output.STAGE, {**meta, "_seconds": 1.5, "_warnings": ["x"]}, arrays)
    back = store.output(type(output))
    assert _equal(back, output)
    assert OUTPUTS[output.STAGE] is type(output)


def test_every_stage_has_one_output_class() -> None:
    from workers.stages import STAGES

    assert list(OUTPUTS) == [name for name, _ in STAGES]


def test_the_files_keep_the_layout_of_the_dicts() -> None:
    """The saved names are those the stages wrote as dicts (old work folders and cache
    entries read the same): the SfM's parts as ``part<k>_`` arrays, the adjustment's tie
    points as the count in JSON and the coordinates in the arrays."""
    sfm, adjust = _samples()[4], _samples()[6]
    meta, arrays = sfm.to_json()
    assert meta["parts"] == [{"images": ["c.tif", "d.tif"]}, {"images": ["e"]}]
    assert {"R_cw", "t", "points", "obs_image", "obs_point", "obs_mm"} <= set(arrays)
    assert {"part1_R_cw", "part2_obs_mm"} <= set(arrays)
    meta, arrays = adjust.to_json()
    assert meta["tie_points"] == 4
    assert arrays["tie_points"].shape == (4, 3)
    assert "tie_point_xyz" not in meta
    assert "tie_point_xyz" not in arrays


def test_an_older_absolute_output_without_tracks_reads(tmp_path: Path) -> None:
    """An absolute output written before it carried the joined parts' tracks: those fields
    are None (the adjust stage then takes the SfM's)."""
    full = _samples()[5]
    meta, arrays = full.to_json()
    for k in ("obs_image", "obs_point", "obs_mm"):
        arrays.pop(k)
    meta.pop("images")
    back = AbsoluteOutput.from_json(meta, arrays)
    assert back.obs_image is None
    assert back.images is None
    assert np.array_equal(back.C, full.C)


def test_a_missing_field_is_named() -> None:
    meta, arrays = _samples()[3].to_json()
    meta.pop("pairs_verified")
    with pytest.raises(KeyError, match="matching stage has no 'pairs_verified'"):
        MatchingOutput.from_json(meta, arrays)


def test_a_stage_saves_only_its_own_output(tmp_path: Path) -> None:
    from workers.block import BlockInputs
    from workers.context import StageContext

    ctx = StageContext(
        inputs=BlockInputs.__new__(BlockInputs),
        workdir=tmp_path,
        options=JobOptions(),
        store=StageStore(tmp_path),
        stage="matching",
        report_progress=lambda fraction, detail=None: None,
        cancelled=lambda: False,
    )
    with pytest.raises(TypeError, match="cannot save the output of ingest"):
        ctx.save_output(IngestOutput({}))
    ctx.save_output(MatchingOutput("sequential", 3, 2))
    assert ctx.output(MatchingOutput).pairs_verified == 2
    meta, _ = ctx.store.load("matching")
    assert meta["_warnings"] == []
    assert meta["_seconds"] >= 0


@pytest.mark.parametrize(
    ("unit", "full_circle"), [("deg", 360.0), ("gon", 400.0), ("rad", 2 * np.pi)]
)
def test_angles_leave_the_pipeline_in_the_project_unit(unit: str, full_circle: float) -> None:
    """The adjustment's output keeps radians; ``exterior_in`` converts angles and their
    sigmas (and nothing else) once, for the result files and the service's rows."""
    e = {
        "image": "a.tif",
        "X": 1.0,
        "omega": np.pi / 2,
        "phi": -np.pi / 4,
        "kappa": np.pi,
        "sigma": {"X": 0.1, "omega": np.pi / 1800, "phi": None, "kappa": np.pi / 180},
    }
    adj = dataclasses.replace(_samples()[6], exterior=[e], exterior_angle_unit="rad")
    (out,) = adj.exterior_in(unit)
    assert out["omega"] == pytest.approx(full_circle / 4)
    assert out["phi"] == pytest.approx(-full_circle / 8)
    assert out["kappa"] == pytest.approx(full_circle / 2)
    assert out["sigma"]["omega"] == pytest.approx(full_circle / 3600)
    assert out["sigma"]["kappa"] == pytest.approx(full_circle / 360)
    assert out["sigma"]["phi"] is None
    assert (out["X"], out["sigma"]["X"]) == (1.0, 0.1)
    assert adj.exterior[0]["omega"] == np.pi / 2  # the output itself is unchanged
    # An output written before the angles were kept in radians has the project's unit.
    old = dataclasses.replace(adj, exterior_angle_unit=None)
    assert old.exterior_in(unit)[0]["omega"] == np.pi / 2
    with pytest.raises(ValueError, match="angle_unit"):
        adj.exterior_in("grad")
