"""Cameras without a protocol: from an image's EXIF on request (cameras:from-image) and on
upload without camera_id; a digital camera body without a principal point."""

from __future__ import annotations

from typing import Any

from service.formats.exif import exif_bytes, with_exif
from tests.api.conftest import (
    PROJECT_BODY,
    Env,
    assert_problem,
    files_part,
    image_bytes,
    snapshot,
)

W, H = 64, 48


def exif_jpeg(
    model: str = "FC6310",
    *,
    make: str = "DJI",
    focal: float = 8.8,
    width_mm: float | None = 13.2,
    serial: str | None = None,
    seed: int = 0,
    w: int = W,
    h: int = H,
) -> bytes:
    """A small JPEG with camera EXIF (focal plane resolution in px per inch for its size)."""
    res = None if width_mm is None else (w / (width_mm / 25.4),) * 2
    payload = exif_bytes(
        make=make,
        model=model,
        focal_mm=focal,
        focal_plane_res=res,
        focal_plane_unit=None if res is None else 2,
        pixel_size=(w, h),
        serial=serial,
    )
    return with_exif(image_bytes("jpg", w, h, seed=seed), payload)


def _project(env: Env, name: str = "exif") -> str:
    r = env.post("/v1/projects", json={**PROJECT_BODY, "name": name})
    assert r.status_code == 201, r.text
    pid: str = r.json()["id"]
    return pid


def _upload(env: Env, pid: str, files: list[tuple[str, bytes]], **data: str) -> Any:
    parts = [files_part(n, b, "image/jpeg") for n, b in files]
    return env.post(f"/v1/projects/{pid}/images", files=parts, data=data)


def _cameras(env: Env, pid: str) -> list[dict[str, Any]]:
    r = env.get(f"/v1/projects/{pid}/cameras")
    assert r.status_code == 200
    items: list[dict[str, Any]] = r.json()["items"]
    return items


def test_upload_without_camera_makes_one_camera_for_one_exif_camera(env: Env) -> None:
    pid = _project(env)
    files = [(f"IMG_{i}.jpg", exif_jpeg(serial="0K8T", seed=i)) for i in range(3)]
    r = _upload(env, pid, files)
    assert r.status_code == 201, r.text
    items = r.json()["items"]
    assert len({i["camera_id"] for i in items}) == 1
    (cam,) = _cameras(env, pid)
    assert cam["id"] == items[0]["camera_id"]
    assert cam["kind"] == "digital"
    assert cam["name"] == f"DJI FC6310 8.8 mm {W}x{H} #0K8T"
    cal = cam["calibration"]
    assert cal["focal_mm"] == 8.8
    assert abs(cal["pixel_size_um"] - 13.2 / W * 1000) < 1e-5
    assert cal["sensor_px"] == [W, H]
    assert cal["principal_point_mm"] == {"x": 0.0, "y": 0.0}
    assert "radial_distortion" not in cal
    expected = [
        "decentring",
        "focal_mm",
        "pixel_size_um",
        "principal_point_mm",
        "radial_distortion",
    ]
    assert cal["approximate"] == expected
    assert cam["approximate"] == expected
    assert (cal["camera_type"], cal["serial"]) == ("DJI FC6310", "0K8T")
    # more images of that camera later: the same camera
    r = _upload(env, pid, [("IMG_9.jpg", exif_jpeg(serial="0K8T", seed=9))])
    assert r.status_code == 201, r.text
    assert r.json()["items"][0]["camera_id"] == cam["id"]
    assert len(_cameras(env, pid)) == 1
    assert env.get(f"/v1/projects/{pid}").json()["counts"]["cameras"] == 1


def test_two_exif_cameras_in_one_upload_make_two_cameras(env: Env) -> None:
    pid = _project(env)
    files = [
        ("a1.jpg", exif_jpeg(serial="A", seed=1)),
        ("b1.jpg", exif_jpeg("ILCE-6000", make="SONY", focal=20.0, width_mm=None, seed=2)),
        ("a2.jpg", exif_jpeg(serial="A", seed=3)),
        ("b2.jpg", exif_jpeg("ILCE-6000", make="SONY", focal=20.0, width_mm=None, seed=4)),
        ("c1.jpg", exif_jpeg(serial="C", seed=5)),  # same model, another body: its own camera
    ]
    r = _upload(env, pid, files)
    assert r.status_code == 201, r.text
    cam_of = {i["name"]: i["camera_id"] for i in r.json()["items"]}
    assert cam_of["a1.jpg"] == cam_of["a2.jpg"]
    assert cam_of["b1.jpg"] == cam_of["b2.jpg"]
    assert len(set(cam_of.values())) == 3
    cams = {c["id"]: c for c in _cameras(env, pid)}
    assert len(cams) == 3
    sony = cams[cam_of["b1.jpg"]]["calibration"]
    assert abs(sony["pixel_size_um"] - 23.5 / W * 1000) < 1e-5  # from the sensor table
    assert sony["focal_mm"] == 20.0


def test_upload_without_camera_and_without_exif_is_422_and_keeps_nothing(env: Env) -> None:
    pid = _project(env)
    before = snapshot(env)
    files = [
        ("good.jpg", exif_jpeg(seed=1)),
        ("plain.jpg", image_bytes("jpg", W, H, seed=2)),
    ]
    body = assert_problem(_upload(env, pid, files), 422, "plain.jpg", "EXIF", "camera_id")
    assert "good.jpg" not in body["detail"]
    r = _upload(
        env,
        pid,
        [("nofocal.jpg", with_exif(image_bytes("jpg"), exif_bytes(make="Acme", model="Q")))],
    )
    assert_problem(r, 422, "nofocal.jpg", "no FocalLength in EXIF", "focal_mm")
    r = _upload(env, pid, [("nopitch.jpg", exif_jpeg("Q", make="Acme", width_mm=None))])
    assert_problem(r, 422, "nopitch.jpg", "pixel_size_um")
    assert snapshot(env) == before


def test_upload_with_camera_id_ignores_exif(env: Env) -> None:
    pid = _project(env)
    body = {
        "name": "given",
        "kind": "digital",
        "focal_mm": 8.0,
        "pixel_size_um": 2.0,
        "sensor_px": [W, H],
        "principal_point_mm": [0.01, 0.0],
    }
    cid = env.post(f"/v1/projects/{pid}/cameras", json=body).json()["id"]
    r = _upload(env, pid, [("a.jpg", exif_jpeg())], camera_id=cid)
    assert r.status_code == 201, r.text
    assert r.json()["items"][0]["camera_id"] == cid
    assert len(_cameras(env, pid)) == 1


def test_camera_from_image(env: Env) -> None:
    pid = _project(env)
    given = {
        "name": "given",
        "kind": "digital",
        "focal_mm": 8.0,
        "pixel_size_um": 2.0,
        "sensor_px": [W, H],
        "principal_point_mm": [0, 0],
    }
    cid = env.post(f"/v1/projects/{pid}/cameras", json=given).json()["id"]
    r = _upload(
        env,
        pid,
        [
            ("a.jpg", exif_jpeg("FC330", focal=3.61, width_mm=None)),
            ("p.jpg", image_bytes("jpg", W, H)),
        ],
        camera_id=cid,
    )
    assert r.status_code == 201, r.text
    img = {i["name"]: i for i in r.json()["items"]}
    r = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image_id": img["a.jpg"]["id"]})
    assert r.status_code == 201, r.text
    cam = r.json()
    assert cam["approximate"]
    assert cam["calibration"]["approximate"] == cam["approximate"]
    assert abs(cam["calibration"]["pixel_size_um"] - 6.17 / W * 1000) < 1e-5  # sensor table
    assert cam["calibration"]["focal_mm"] == 3.61
    # the same EXIF camera again: the existing one, 200
    r = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "a.jpg"})
    assert r.status_code == 200, r.text
    assert r.json()["id"] == cam["id"]
    # with a name: a new camera
    r = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "a.jpg", "name": "n"})
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "n"
    r = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "a.jpg", "name": "n"})
    assert_problem(r, 409, "n")
    # the image keeps its camera
    assert env.get(f"/v1/projects/{pid}/images/{img['a.jpg']['id']}").json()["camera_id"] == cid
    before = snapshot(env)
    r = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "p.jpg"})
    assert_problem(r, 422, "p.jpg", "EXIF")
    assert_problem(
        env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "x.jpg"}), 404, "x.jpg"
    )
    assert_problem(env.post(f"/v1/projects/{pid}/cameras:from-image", json={}), 422, "image")
    assert_problem(
        env.post(
            f"/v1/projects/{pid}/cameras:from-image",
            json={"image": "a.jpg", "image_id": img["a.jpg"]["id"]},
        ),
        422,
        "image",
    )
    assert_problem(
        env.post(f"/v1/projects/{pid}/cameras:from-image", json={"img": "a.jpg"}), 422, "img"
    )
    assert snapshot(env) == before


def test_digital_camera_without_principal_point(env: Env) -> None:
    pid = _project(env)
    body = {
        "name": "phone",
        "kind": "digital",
        "focal_mm": 4.2,
        "pixel_size_um": 1.4,
        "sensor_px": [W, H],
        "approximate": ["focal_mm"],
    }
    r = env.post(f"/v1/projects/{pid}/cameras", json=body)
    assert r.status_code == 201, r.text
    c = r.json()
    assert c["calibration"]["principal_point_mm"] == {"x": 0.0, "y": 0.0}
    assert c["approximate"] == ["focal_mm", "principal_point_mm"]
    # given: not approximate
    r = env.post(
        f"/v1/projects/{pid}/cameras",
        json={**body, "name": "p2", "principal_point_mm": [0.1, 0], "approximate": []},
    )
    assert r.status_code == 201, r.text
    assert r.json()["approximate"] == []
    assert "approximate" not in r.json()["calibration"]
    before = snapshot(env)
    film = {
        "name": "f",
        "kind": "film",
        "focal_mm": 152.0,
        "fiducials_mm": {"1": [1, 0], "2": [0, 1], "3": [-1, 0], "4": [0, -1]},
    }
    assert_problem(env.post(f"/v1/projects/{pid}/cameras", json=film), 422, "principal_point_mm")
    assert_problem(
        env.post(
            f"/v1/projects/{pid}/cameras", json={**body, "name": "x", "approximate": ["colour"]}
        ),
        422,
        "approximate",
    )
    assert snapshot(env) == before


def test_openapi_documents_exif_cameras(env: Env) -> None:
    doc = env.get("/openapi.json").json()
    op = doc["paths"]["/v1/projects/{project_id}/cameras:from-image"]["post"]
    assert "EXIF" in op["description"]
    assert {"200", "201", "404", "409", "422"} <= set(op["responses"])
    create = doc["components"]["schemas"]["CameraCreate"]
    assert "principal_point_mm" not in create.get("required", [])
    assert "sensor centre" in create["properties"]["principal_point_mm"]["description"]
    assert "approximate" in create["properties"]
    upload = doc["paths"]["/v1/projects/{project_id}/images"]["post"]
    form = upload["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["required"] == ["files"]
    assert "EXIF" in form["properties"]["camera_id"]["description"]


def test_two_uploads_of_a_new_exif_camera_at_the_same_moment_share_it(
    env: Env, monkeypatch: Any
) -> None:
    """Two requests that both find no camera for the same EXIF identity: the second one to
    commit clashes on the camera's name, takes the camera the first one made and succeeds
    (was 409 "added concurrently"). The race is made deterministic: the first request's
    camera plan is made, then the other upload runs to its end, then the first commits."""
    from service.repository import images

    pid = _project(env)
    original = images._cameras_from_exif
    calls = {"n": 0}
    other: dict[str, Any] = {}

    def racing(*args: Any, **kw: Any) -> Any:
        plan = original(*args, **kw)
        calls["n"] += 1
        if calls["n"] == 1:  # the other request, start to end, inside this one's window
            other["r"] = _upload(env, pid, [("B.jpg", exif_jpeg(serial="R1", seed=2))])
        return plan

    monkeypatch.setattr(images, "_cameras_from_exif", racing)
    r = _upload(env, pid, [("A.jpg", exif_jpeg(serial="R1", seed=1))])
    assert other["r"].status_code == 201, other["r"].text
    assert r.status_code == 201, r.text
    assert calls["n"] == 3  # A's plan, B's plan, A's second plan after the clash
    (cam,) = _cameras(env, pid)
    assert r.json()["items"][0]["camera_id"] == cam["id"]
    assert other["r"].json()["items"][0]["camera_id"] == cam["id"]
    names = {i["name"] for i in env.get(f"/v1/projects/{pid}/images").json()["items"]}
    assert names == {"A.jpg", "B.jpg"}


def test_an_image_name_taken_at_the_same_moment_is_still_a_conflict(
    env: Env, monkeypatch: Any
) -> None:
    """The retry is for the camera only: the same image name uploaded by another request in
    the window is 409 naming it, and the loser leaves no file or camera behind."""
    from service.repository import images

    pid = _project(env)
    original = images._cameras_from_exif
    other: dict[str, Any] = {}

    def racing(*args: Any, **kw: Any) -> Any:
        plan = original(*args, **kw)
        if not other:
            other["r"] = None  # the other request's own plan does not race again
            other["r"] = _upload(env, pid, [("A.jpg", exif_jpeg(serial="R2", seed=2))])
        return plan

    monkeypatch.setattr(images, "_cameras_from_exif", racing)
    before = {p for p in env.data_dir.rglob("*") if p.is_file()}
    r = _upload(env, pid, [("A.jpg", exif_jpeg(serial="R2", seed=1))])
    assert other["r"].status_code == 201, other["r"].text
    assert_problem(r, 409, "A.jpg")
    assert len(_cameras(env, pid)) == 1
    after = {p for p in env.data_dir.rglob("*") if p.is_file()}
    stored = [p for p in after - before if "images" in p.parts]
    assert len(stored) == 1, stored  # B's upload only


def test_two_cameras_from_one_image_at_the_same_moment_are_one_camera(
    env: Env, monkeypatch: Any
) -> None:
    """Two cameras:from-image requests for the same EXIF camera that both find none: the
    second to write finds the name taken, looks again, and answers the first one's camera
    with 200 (was 409 "exists already"). The race is made deterministic: the other request
    runs start to end after this one has chosen the camera's name."""
    from service.repository import cameras

    pid = _project(env)
    given = {
        "name": "given",
        "kind": "digital",
        "focal_mm": 8.0,
        "pixel_size_um": 2.0,
        "sensor_px": [W, H],
        "principal_point_mm": [0, 0],
    }
    cid = env.post(f"/v1/projects/{pid}/cameras", json=given).json()["id"]
    r = _upload(env, pid, [("a.jpg", exif_jpeg(serial="R3"))], camera_id=cid)
    assert r.status_code == 201, r.text
    original = cameras.free_name
    other: dict[str, Any] = {}

    def racing(*args: Any, **kw: Any) -> Any:
        name = original(*args, **kw)
        if not other:
            other["r"] = None  # the other request's own choice does not race again
            other["r"] = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "a.jpg"})
        return name

    monkeypatch.setattr(cameras, "free_name", racing)
    r = env.post(f"/v1/projects/{pid}/cameras:from-image", json={"image": "a.jpg"})
    assert other["r"].status_code == 201, other["r"].text
    assert r.status_code == 200, r.text
    assert r.json()["id"] == other["r"].json()["id"]
    assert len(_cameras(env, pid)) == 2  # "given" and the one from EXIF
