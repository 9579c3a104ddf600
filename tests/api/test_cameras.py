"""Cameras: JSON protocols (film, digital), the text import, list, get, delete."""

from __future__ import annotations

from tests.api.conftest import (
    PROJECT_BODY,
    Block,
    Env,
    assert_problem,
    digital_camera,
    film_camera,
    protocol_text,
)
from tests.lmk15 import CALIBRATION


def _project(env: Env) -> str:
    r = env.post("/v1/projects", json=PROJECT_BODY)
    assert r.status_code == 201
    pid: str = r.json()["id"]
    return pid


def test_film_camera_json(env: Env) -> None:
    pid = _project(env)
    r = env.post(f"/v1/projects/{pid}/cameras", json=film_camera())
    assert r.status_code == 201, r.text
    c = r.json()
    assert c["kind"] == "film"
    assert c["project_id"] == pid
    assert c["name"] == "LMK 15 263790 A"
    cal = c["calibration"]
    assert cal["focal_mm"] == 152.135
    assert cal["principal_point_mm"] == {"x": 0.015, "y": 0.006}
    assert cal["fiducials_mm"]["1"] == [110.033, 0.011]
    assert cal["fiducials_mm"]["8"] == [110.039, -109.998]
    assert cal["radial_distortion"]["radius_mm"][-1] == 140.0
    assert env.get(f"/v1/projects/{pid}/cameras/{c['id']}").json() == c


def test_camera_json_in_api_md_shape(env: Env) -> None:
    """The example body of API.md (fiducials as {id: [x, y]}, the mean row as a list)."""
    pid = _project(env)
    body = {
        "name": "LMK 15 263790 A",
        "kind": "film",
        "focal_mm": 152.135,
        "principal_point_mm": {"x": 0.015, "y": 0.006},
        "fiducials_mm": {k: list(v) for k, v in CALIBRATION.fiducials_mm.items()},
        "radial_distortion": {"radius_mm": [0, 20, 40], "distortion_um": [0, 1, 1]},
        "calibration_date": "2003-12-08",
        "serial": "263790 A",
        "lens": "7381668C",
    }
    r = env.post(f"/v1/projects/{pid}/cameras", json=body)
    assert r.status_code == 201, r.text
    cal = r.json()["calibration"]
    assert cal["calibration_date"] == "2003-12-08"
    assert cal["lens"] == "7381668C"
    assert cal["radial_distortion"] == {"radius_mm": [0.0, 20.0, 40.0], "distortion_um": [0, 1, 1]}


def test_digital_camera(env: Env) -> None:
    pid = _project(env)
    r = env.post(f"/v1/projects/{pid}/cameras", json=digital_camera())
    assert r.status_code == 201, r.text
    cal = r.json()["calibration"]
    assert r.json()["kind"] == "digital"
    assert cal["sensor_px"] == [64, 48]
    assert cal["pixel_size_um"] == 2.4
    assert cal["radial_distortion"] == {"k1": 1e-4, "k2": -1e-7, "k3": 0.0}
    assert cal["decentring"] == {"p1": 1e-6, "p2": -2e-6}


def test_import_protocol_text(env: Env) -> None:
    pid = _project(env)
    r = env.post(
        f"/v1/projects/{pid}/cameras:import",
        content=protocol_text().encode(),
        headers={"Content-Type": "text/plain; charset=utf-8"},
    )
    assert r.status_code == 201, r.text
    c = r.json()
    assert c["name"] == "LMK 15 263790 A"
    assert c["kind"] == "film"
    cal = c["calibration"]
    assert cal["focal_mm"] == 152.135
    assert cal["fiducials_mm"]["6"] == [-109.958, -109.981]
    assert cal["fiducial_centre_mm"] == {"x": 0.036, "y": 0.018}
    assert cal["radial_distortion"]["distortion_um"]["mean"] == [0, 1, 1, 0, -3, -1, 3, 3]
    # the same protocol under another name, and the same name again (409)
    r = env.post(
        f"/v1/projects/{pid}/cameras:import",
        params={"name": "second"},
        content=protocol_text().encode(),
        headers={"Content-Type": "text/plain"},
    )
    assert r.status_code == 201
    assert r.json()["name"] == "second"
    r = env.post(
        f"/v1/projects/{pid}/cameras:import",
        content=protocol_text().encode(),
        headers={"Content-Type": "text/plain"},
    )
    assert_problem(r, 409, "LMK 15 263790 A")


def test_list_get_delete(env: Env, block: Block) -> None:
    page = env.get(f"{block.base}/cameras").json()
    assert [c["id"] for c in page["items"]] == [block.film_id, block.digital_id]
    assert page["next_cursor"] is None
    first = env.get(f"{block.base}/cameras", params={"limit": 1}).json()
    assert [c["id"] for c in first["items"]] == [block.film_id]
    second = env.get(
        f"{block.base}/cameras", params={"limit": 1, "cursor": first["next_cursor"]}
    ).json()
    assert [c["id"] for c in second["items"]] == [block.digital_id]
    assert second["next_cursor"] is None

    # the film camera has images: 409, and it stays
    assert_problem(env.delete(f"{block.base}/cameras/{block.film_id}"), 409, "3 image")
    assert env.get(f"{block.base}/cameras/{block.film_id}").status_code == 200
    assert env.delete(f"{block.base}/cameras/{block.digital_id}").status_code == 204
    assert_problem(env.get(f"{block.base}/cameras/{block.digital_id}"), 404, block.digital_id)
    for name in block.images:
        assert env.delete(f"{block.base}/images/{block.images[name]['id']}").status_code == 204
    assert env.delete(f"{block.base}/cameras/{block.film_id}").status_code == 204


def test_camera_of_another_project_is_404(env: Env, block: Block) -> None:
    other = env.post("/v1/projects", json={**PROJECT_BODY, "name": "other"}).json()["id"]
    assert_problem(env.get(f"/v1/projects/{other}/cameras/{block.film_id}"), 404, block.film_id)
