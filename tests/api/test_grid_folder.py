"""The service's PROJ grid folder (setting proj_data_dir, AEROTRI_PROJ_DATA_DIR): a project
whose vertical datum needs a geoid grid that only that folder holds is accepted with the
setting and refused without it, the refusal naming the setting; a block's inputs with the
folder (as the worker and ``aerotri process --proj-data-dir`` give them) use it too; a setting
that is not a folder stops the service at start, not a request."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from service.config import Settings
from tests.api.conftest import running
from tests.service.test_crs import grid_available, write_geoid_geotiff

BODY = {
    "name": "Baltic heights",
    "crs": {"horizontal": "EPSG:5514", "vertical": "EPSG:8357"},  # S-JTSK / Krovak, Bpv
    "angle_unit": "gon",
}


@pytest.fixture
def grid_folder(tmp_path: Path) -> Path:
    """A folder with a (fake, constant 45 m) CR-2005 geoid grid over Czechia."""
    folder = tmp_path / "grids"
    folder.mkdir()
    write_geoid_geotiff(folder / "cz_cuzk_CR-2005.tif", west=11.0, north=52.0, step=0.5,
                        value=45.0, cols=15, rows=7)  # fmt: skip
    return folder


def test_the_grid_folder_setting_serves_every_project(tmp_path: Path, grid_folder: Path) -> None:
    if grid_available("EPSG:5514", "EPSG:8357"):
        pytest.skip("the CR-2005 grid is installed on this machine")
    with running(tmp_path / "without", None, "sqlite") as env:
        r = env.post("/v1/projects", json=BODY)
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert "cz_cuzk_CR-2005.tif" in detail
        assert "AEROTRI_PROJ_DATA_DIR" in detail
    with running(tmp_path / "with", None, "sqlite", proj_data_dir=grid_folder) as env:
        r = env.post("/v1/projects", json=BODY)
        assert r.status_code == 201, r.text
        pid = r.json()["id"]
        # A change of the CRS is checked with the same folder.
        r = env.patch(f"/v1/projects/{pid}", json={"crs": BODY["crs"]})
        assert r.status_code == 200, r.text


def test_a_grid_folder_that_is_not_a_folder_stops_the_service(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="proj_data_dir"):
        Settings(data_dir=tmp_path / "data", proj_data_dir=tmp_path / "nope")


def test_block_inputs_use_the_grid_folder(grid_folder: Path, tmp_path: Path) -> None:
    if grid_available("EPSG:5514", "EPSG:8357"):
        pytest.skip("the CR-2005 grid is installed on this machine")
    import dataclasses

    from tests.lmk15 import CALIBRATION
    from workers.block import BlockInputs
    from workers.errors import InputError

    inputs = BlockInputs(
        root=tmp_path,
        crs_horizontal="EPSG:5514",
        crs_vertical="EPSG:8357",
        angle_unit="gon",
        allow_ballpark_vertical=False,
        cameras={"lmk": CALIBRATION},
        images=("a.tif", "b.tif"),
        points=(),
        observations=(),
    )
    with pytest.raises(InputError, match="AEROTRI_PROJ_DATA_DIR"):
        inputs.project_crs()
    crs = dataclasses.replace(inputs, proj_data_dir=grid_folder).project_crs()
    assert not crs.ballpark_vertical
