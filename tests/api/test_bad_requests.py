"""The bad-request corpus: each request is answered with its 4xx as application/problem+json
whose detail names the field, line, point or file, never a 5xx, and changes nothing stored
(every row of every table and every file around the data folder, before and after).

One app per backend serves the whole table (module scope): the state it starts from is a
block with a film and a digital camera, 3 images, points, observations, a queued job under an
Idempotency-Key, a failed and a succeeded job, a project with one image and one without control.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from service import jobs as joblife
from service.repository import keys
from tests.api.conftest import (
    PROJECT_BODY,
    Env,
    assert_problem,
    digital_camera,
    film_camera,
    image_bytes,
    make_block,
    pg_database,
    protocol_text,
    running,
    snapshot,
)
from tests.api.test_results import succeeded_job

LIMIT = 30_000  # max_upload_bytes of this app; the test images are about 9 kB
BODY_LIMIT = 20_000  # max_json_bytes and max_body_bytes: JSON, CSV and text bodies

PNG = image_bytes("png", seed=7)
JPG = image_bytes("jpg", seed=8)
TIF = image_bytes("tif", seed=9)


@dataclass
class World:
    env: Env
    ids: dict[str, str]
    revoked_key: str


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def world(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[World]:
    with ExitStack() as stack:
        url = None
        if request.param == "postgresql":  # a database of its own, beside the other tests'
            url = stack.enter_context(pg_database(request.getfixturevalue("pg_admin"), "corpus"))
        root = tmp_path_factory.mktemp(f"corpus-{request.param}")
        yield stack.enter_context(_world(root, url, request.param))


@contextmanager
def _world(root: Path, url: str | None, backend: str) -> Iterator[World]:
    limits = {"max_upload_bytes": LIMIT, "max_json_bytes": BODY_LIMIT, "max_body_bytes": BODY_LIMIT}
    with running(root, url, backend, **limits) as e:
        b = make_block(e)
        ids = {
            "p": b.project_id,
            "film": b.film_id,
            "digital": b.digital_id,
            "img": b.images["a.png"]["id"],
            "pt": b.points["101"]["id"],
            "obs": b.observations[0]["id"],
        }
        done = succeeded_job(e, b)
        ids["done"] = done.job_id
        assert e.post(f"{b.base}/jobs").status_code == 202
        with e.db.session() as s:
            failed = joblife.claim(s, "w1", lease_seconds=60, max_attempts=3)
            assert failed is not None
            assert joblife.fail(s, failed.id, "w1", code="x", message="x", stage="ingest")
        ids["failed"] = failed.id
        r = e.post(f"{b.base}/jobs", headers={"Idempotency-Key": "k1"})
        assert r.status_code == 202
        ids["job"] = r.json()["id"]
        # a digital image (sensor 64 x 48)
        r = e.post(
            f"{b.base}/images",
            files=[("files", ("d.png", image_bytes("png", seed=4), "image/png"))],
            data={"camera_id": b.digital_id},
        )
        assert r.status_code == 201
        ids["dimg"] = r.json()["items"][0]["id"]
        # a project with one image, and one with two images but no control
        thin = e.post("/v1/projects", json={**PROJECT_BODY, "name": "thin"}).json()["id"]
        bare = e.post("/v1/projects", json={**PROJECT_BODY, "name": "bare"}).json()["id"]
        for pid, n in ((thin, 1), (bare, 2)):
            cam = e.post(f"/v1/projects/{pid}/cameras", json=digital_camera()).json()["id"]
            files = [
                ("files", (f"i{k}.png", image_bytes(seed=20 + k), "image/png")) for k in range(n)
            ]
            assert (
                e.post(
                    f"/v1/projects/{pid}/images", files=files, data={"camera_id": cam}
                ).status_code
                == 201
            )
        ids["thin"], ids["bare"] = thin, bare
        with e.db.session() as s:
            row, revoked = keys.create_api_key(s, "old")
            keys.revoke_api_key(s, row.id)
        yield World(e, ids, revoked)


# ----------------------------------------------------------------------------- request bodies


def raw_json(text: str) -> Callable[[World], dict[str, Any]]:
    return lambda w: {"content": text.encode(), "headers": {"Content-Type": "application/json"}}


def as_json(body: Any) -> Callable[[World], dict[str, Any]]:
    return lambda w: {"json": body}


def text(body: str | bytes, ctype: str = "text/plain") -> Callable[[World], dict[str, Any]]:
    data = body.encode() if isinstance(body, str) else body
    return lambda w: {"content": data, "headers": {"Content-Type": ctype}}


def csv(body: str | bytes) -> Callable[[World], dict[str, Any]]:
    return text(body, "text/csv")


BOUNDARY = "aerotri-test-boundary"


def multipart(
    files: list[tuple[bytes, bytes]], camera: str | None = "film", boundary: str = BOUNDARY
) -> Callable[[World], dict[str, Any]]:
    """A multipart body built by hand (file names as raw bytes: NUL, control characters)."""

    def make(w: World) -> dict[str, Any]:
        out = b""
        if camera is not None:
            cid = w.ids.get(camera, camera)
            out += (
                f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="camera_id"\r\n\r\n{cid}\r\n'
            ).encode()
        for name, data in files:
            out += (
                f"--{BOUNDARY}\r\n".encode()
                + b'Content-Disposition: form-data; name="files"; filename="'
                + name
                + b'"\r\nContent-Type: application/octet-stream\r\n\r\n'
                + data
                + b"\r\n"
            )
        out += f"--{BOUNDARY}--\r\n".encode()
        return {
            "content": out,
            "headers": {"Content-Type": f"multipart/form-data; boundary={boundary}"},
        }

    return make


def camera(**changes: Any) -> Callable[[World], dict[str, Any]]:
    body = film_camera("new camera")
    for k, v in changes.items():
        if v is DROP:
            body.pop(k, None)
        else:
            body[k] = v
    return as_json(body)


DROP = object()
PROTOCOL = protocol_text()


def point(**changes: Any) -> dict[str, Any]:
    p: dict[str, Any] = {"name": "N1", "role": "control", "X": 1.0, "Y": 2.0, "Z": 3.0}
    for k, v in changes.items():
        if v is DROP:
            p.pop(k)
        else:
            p[k] = v
    return p


def obs(**changes: Any) -> dict[str, Any]:
    o: dict[str, Any] = {"image": "a.png", "point": "102", "col": 10.0, "row": 10.0}
    o.update(changes)
    return o


def options(opts: Any) -> Callable[[World], dict[str, Any]]:
    return as_json({"options": opts})


def nothing(w: World) -> dict[str, Any]:
    return {}


@dataclass(frozen=True)
class Case:
    id: str
    method: str
    path: str
    status: int
    needles: tuple[str, ...] = ()
    make: Callable[[World], dict[str, Any]] = nothing
    auth: str = "key"  # key, none, wrong, revoked


def C(
    id: str,
    method: str,
    path: str,
    status: int,
    *needles: str,
    make: Callable[[World], dict[str, Any]] = nothing,
    auth: str = "key",
) -> Case:
    return Case(id, method, path, status, needles, make, auth)


P = "/v1/projects/{p}"
UNKNOWN = "01ZZZZZZZZZZZZZZZZZZZZZZZZ"
CRS_OK = {"horizontal": "EPSG:25833", "vertical": "ellipsoidal"}

CASES = [
    # ------------------------------------------------------------------ projects
    C("project-empty-body", "POST", "/v1/projects", 422, "name", make=as_json({})),
    C("project-missing-crs", "POST", "/v1/projects", 422, "crs", make=as_json({"name": "n"})),
    C("project-name-wrong-type", "POST", "/v1/projects", 422, "name",
      make=as_json({"name": 5, "crs": CRS_OK})),
    C("project-name-empty", "POST", "/v1/projects", 422, "name",
      make=as_json({"name": "", "crs": CRS_OK})),
    C("project-unknown-field", "POST", "/v1/projects", 422, "colour",
      make=as_json({"name": "n", "crs": CRS_OK, "colour": "red"})),
    C("project-unknown-crs-field", "POST", "/v1/projects", 422, "datum",
      make=as_json({"name": "n", "crs": {**CRS_OK, "datum": "x"}})),
    C("project-unknown-crs", "POST", "/v1/projects", 422, "crs.horizontal", "EPSG:999999",
      make=as_json({"name": "n", "crs": {"horizontal": "EPSG:999999"}})),
    C("project-garbage-crs", "POST", "/v1/projects", 422, "crs.horizontal",
      make=as_json({"name": "n", "crs": {"horizontal": "no such thing"}})),
    C("project-geocentric-crs", "POST", "/v1/projects", 422, "crs.horizontal", "geocentric",
      make=as_json({"name": "n", "crs": {"horizontal": "EPSG:4978"}})),
    C("project-vertical-unknown", "POST", "/v1/projects", 422, "crs.vertical",
      make=as_json({"name": "n", "crs": {"horizontal": "EPSG:25833", "vertical": "EPSG:1234567"}})),
    C("project-vertical-not-vertical", "POST", "/v1/projects", 422, "crs.vertical",
      make=as_json({"name": "n", "crs": {"horizontal": "EPSG:25833", "vertical": "EPSG:25833"}})),
    C("project-bad-angle-unit", "POST", "/v1/projects", 422, "angle_unit",
      make=as_json({"name": "n", "crs": CRS_OK, "angle_unit": "grad"})),
    C("project-ballpark-wrong-type", "POST", "/v1/projects", 422, "allow_ballpark_vertical",
      make=as_json({"name": "n", "crs": CRS_OK, "allow_ballpark_vertical": "perhaps"})),
    C("project-nan", "POST", "/v1/projects", 422, "allow_ballpark_vertical",
      make=raw_json('{"name": "n", "crs": {"horizontal": "EPSG:25833"}, '
                    '"allow_ballpark_vertical": NaN}')),
    C("project-broken-json", "POST", "/v1/projects", 422, "JSON",
      make=raw_json('{"name": "n", ')),
    C("project-broken-json-no-key", "POST", "/v1/projects", 401, "API key",
      make=raw_json('{"name": "n", '), auth="none"),
    C("project-json-not-utf8", "POST", "/v1/projects", 422, "not UTF-8", "offset 11",
      make=text(b'{"name": "n\xe9", "crs": {"horizontal": "EPSG:25833"}}', "application/json")),
    C("project-over-body-limit", "POST", "/v1/projects", 413, str(BODY_LIMIT),
      make=raw_json('{"name": "n"' + " " * 30_000 + "}")),
    C("job-scan-rotation-false", "POST", f"{P}/jobs", 422, "scan_rotation_deg",
      make=as_json({"options": {"interior": {"scan_rotation_deg": False}}})),
    C("project-json-array", "POST", "/v1/projects", 422, make=raw_json("[1, 2]")),
    C("project-text-plain", "POST", "/v1/projects", 415, "Content-Type",
      make=text(json.dumps({"name": "n", "crs": CRS_OK}))),
    C("project-duplicate", "POST", "/v1/projects", 409, "'block'",
      make=as_json({"name": "block", "crs": CRS_OK})),
    C("patch-duplicate-name", "PATCH", P, 409, "'thin'", make=as_json({"name": "thin"})),
    C("patch-unknown-crs", "PATCH", "/v1/projects/{thin}", 422, "crs.horizontal",
      make=as_json({"crs": {"horizontal": "EPSG:999999"}})),
    C("patch-crs-while-job-queued", "PATCH", P, 409, "job",
      make=as_json({"crs": {"horizontal": "EPSG:5514"}})),
    C("patch-unknown-field", "PATCH", P, 422, "owner", make=as_json({"owner": "me"})),
    C("patch-bad-angle-unit", "PATCH", P, 422, "angle_unit", make=as_json({"angle_unit": "mil"})),
    C("patch-unknown-project", "PATCH", f"/v1/projects/{UNKNOWN}", 404, UNKNOWN,
      make=as_json({"name": "x"})),
    C("get-unknown-project", "GET", f"/v1/projects/{UNKNOWN}", 404, UNKNOWN),
    C("get-not-an-id", "GET", "/v1/projects/..%2F..", 404),
    C("delete-unknown-project", "DELETE", f"/v1/projects/{UNKNOWN}", 404, UNKNOWN),
    C("list-limit-0", "GET", "/v1/projects?limit=0", 422, "limit"),
    C("list-limit-5000", "GET", "/v1/projects?limit=5000", 422, "limit"),
    C("list-limit-text", "GET", "/v1/projects?limit=ten", 422, "limit"),
    C("list-bad-cursor", "GET", "/v1/projects?cursor=nonsense", 422, "cursor"),
    C("list-images-bad-cursor", "GET", f"{P}/images?cursor=%27%3B--", 422, "cursor"),
    C("list-jobs-limit-5000", "GET", f"{P}/jobs?limit=5000", 422, "limit"),
    C("list-cameras-limit-0", "GET", f"{P}/cameras?limit=0", 422, "limit"),
    C("list-points-unknown-project", "GET", f"/v1/projects/{UNKNOWN}/points", 404, UNKNOWN),
    C("list-obs-unknown-project", "GET", f"/v1/projects/{UNKNOWN}/observations", 404, UNKNOWN),
    C("unknown-route", "GET", "/v1/nothing-here", 404),
    C("method-not-allowed", "PUT", "/v1/projects", 405),
    # ------------------------------------------------------------------ auth
    C("no-key", "GET", "/v1/projects", 401, "API key", auth="none"),
    C("wrong-key", "GET", "/v1/projects", 401, "API key", auth="wrong"),
    C("revoked-key", "GET", "/v1/projects", 401, "revoked", auth="revoked"),
    C("no-key-delete", "DELETE", P, 401, auth="none"),
    C("wrong-key-upload", "POST", f"{P}/images", 401, auth="wrong",
      make=multipart([(b"new.png", PNG)])),
    C("revoked-key-points", "POST", f"{P}/points", 401, auth="revoked",
      make=as_json({"items": [point()]})),
    C("no-key-info", "GET", "/v1/info", 401, auth="none"),
    # ------------------------------------------------------------------ cameras
    C("camera-missing-focal", "POST", f"{P}/cameras", 422, "focal_mm", make=camera(focal_mm=DROP)),
    C("camera-negative-focal", "POST", f"{P}/cameras", 422, "focal_mm", make=camera(focal_mm=-1)),
    C("camera-focal-text", "POST", f"{P}/cameras", 422, "focal_mm", make=camera(focal_mm="long")),
    C("camera-focal-nan", "POST", f"{P}/cameras", 422, "focal_mm",
      make=raw_json('{"name": "c", "kind": "film", "focal_mm": NaN, '
                    '"principal_point_mm": [0, 0]}')),
    C("camera-focal-infinity", "POST", f"{P}/cameras", 422, "focal_mm",
      make=raw_json('{"name": "c", "kind": "digital", "focal_mm": Infinity, '
                    '"principal_point_mm": [0, 0], "pixel_size_um": 3, "sensor_px": [9, 9]}')),
    C("camera-film-without-fiducials", "POST", f"{P}/cameras", 422, "fiducials_mm",
      make=camera(fiducials_mm=DROP)),
    C("camera-three-fiducials", "POST", f"{P}/cameras", 422, "fiducials_mm",
      make=camera(fiducials_mm={"1": [1, 0], "2": [0, 1], "3": [-1, 0]}, radial_distortion=DROP)),
    C("camera-collinear-fiducials", "POST", f"{P}/cameras", 422, "fiducials_mm",
      make=camera(fiducials_mm={"1": [1, 0], "2": [2, 0], "3": [3, 0], "4": [4, 0]},
                  radial_distortion=DROP)),
    C("camera-fiducial-one-value", "POST", f"{P}/cameras", 422, "fiducials_mm",
      make=camera(fiducials_mm={"1": [1], "2": [0, 1], "3": [-1, 0], "4": [0, -1]},
                  radial_distortion=DROP)),
    C("camera-unknown-field", "POST", f"{P}/cameras", 422, "colour", make=camera(colour="red")),
    C("camera-bad-kind", "POST", f"{P}/cameras", 422, "kind", make=camera(kind="video")),
    C("camera-missing-name", "POST", f"{P}/cameras", 422, "name", make=camera(name=DROP)),
    C("camera-bad-date", "POST", f"{P}/cameras", 422, "calibration_date",
      make=camera(calibration_date="8.12.2003")),
    C("camera-radius-decreasing", "POST", f"{P}/cameras", 422, "radius_mm",
      make=camera(radial_distortion={"radius_mm": [0, 20, 10], "distortion_um": [0, 1, 1]})),
    C("camera-distortion-length", "POST", f"{P}/cameras", 422, "radial_distortion",
      make=camera(radial_distortion={"radius_mm": [0, 20, 40], "distortion_um": [0, 1]})),
    C("camera-distortion-row-no-fiducial", "POST", f"{P}/cameras", 422, "'9'",
      make=camera(radial_distortion={"radius_mm": [0, 20], "distortion_um": {"9": [0, 1]}})),
    C("camera-digital-missing-pixel-size", "POST", f"{P}/cameras", 422, "pixel_size_um",
      make=as_json({**digital_camera("x"), "pixel_size_um": None})),
    C("camera-digital-bad-sensor", "POST", f"{P}/cameras", 422, "sensor_px",
      make=as_json({**digital_camera("x"), "sensor_px": [64]})),
    C("camera-digital-with-fiducials", "POST", f"{P}/cameras", 422, "fiducials_mm",
      make=as_json({**digital_camera("x"), "fiducials_mm": {"1": [1, 1]}})),
    C("camera-duplicate-name", "POST", f"{P}/cameras", 409, "LMK 15 263790 A",
      make=as_json(film_camera())),
    C("camera-unknown-project", "POST", f"/v1/projects/{UNKNOWN}/cameras", 404, UNKNOWN,
      make=as_json(film_camera())),
    C("camera-text-plain", "POST", f"{P}/cameras", 415, "Content-Type",
      make=text(json.dumps(film_camera("t")))),
    C("import-garbage", "POST", f"{P}/cameras:import", 422, "focal_mm",
      make=text("hello\nworld\n")),
    C("import-bad-focal-line", "POST", f"{P}/cameras:import", 422, "line 8", "focal_mm",
      make=text(PROTOCOL.replace("152,135", "abc"))),
    C("import-negative-focal", "POST", f"{P}/cameras:import", 422, "line 8", "focal_mm",
      make=text(PROTOCOL.replace("152,135", "-152,135"))),
    C("import-bad-fiducial", "POST", f"{P}/cameras:import", 422, "line 13", "fiducials_mm",
      make=text(PROTOCOL.replace("+110,033", "zz"))),
    C("import-bad-distortion", "POST", f"{P}/cameras:import", 422, "line 30",
      make=text(PROTOCOL.replace("průměr\t0\t1", "průměr\t0\tx"))),
    C("import-no-fiducials", "POST", f"{P}/cameras:import", 422, "fiducials_mm",
      make=text(PROTOCOL.split("Souřadnice rámových")[0])),
    C("import-empty", "POST", f"{P}/cameras:import", 422, "empty", make=text("")),
    C("import-not-utf8", "POST", f"{P}/cameras:import", 422, "UTF-8",
      make=text(b"\xff\xfe\x00garbage")),
    C("import-duplicate", "POST", f"{P}/cameras:import", 409, "LMK 15 263790 A",
      make=text(PROTOCOL)),
    C("import-unknown-project", "POST", f"/v1/projects/{UNKNOWN}/cameras:import", 404, UNKNOWN,
      make=text(PROTOCOL)),
    C("get-unknown-camera", "GET", f"{P}/cameras/{UNKNOWN}", 404, UNKNOWN),
    C("delete-unknown-camera", "DELETE", f"{P}/cameras/{UNKNOWN}", 404, UNKNOWN),
    C("delete-camera-in-use", "DELETE", f"{P}/cameras/{{film}}", 409, "image"),
    C("camera-of-other-project", "GET", "/v1/projects/{thin}/cameras/{film}", 404),
    # ------------------------------------------------------------------ images
    C("upload-empty-file", "POST", f"{P}/images", 422, "new.png", "empty",
      make=multipart([(b"new.png", b"")])),
    C("upload-truncated-jpeg", "POST", f"{P}/images", 422, "new.jpg",
      make=multipart([(b"new.jpg", JPG[: len(JPG) // 2])])),
    C("upload-truncated-png", "POST", f"{P}/images", 422, "new.png",
      make=multipart([(b"new.png", PNG[: len(PNG) // 2])])),
    C("upload-truncated-tiff", "POST", f"{P}/images", 422, "new.tif",
      make=multipart([(b"new.tif", TIF[:200])])),
    C("upload-text-as-tif", "POST", f"{P}/images", 422, "new.tif",
      make=multipart([(b"new.tif", b"this is not an image at all\n" * 10)])),
    C("upload-png-bytes-jpeg-end", "POST", f"{P}/images", 422, "new.png",
      make=multipart([(b"new.png", PNG[:16] + b"\xff\xd9" * 20)])),
    C("upload-no-image-suffix", "POST", f"{P}/images", 422, "new.txt",
      make=multipart([(b"new.txt", PNG)])),
    C("upload-no-suffix", "POST", f"{P}/images", 422, "README",
      make=multipart([(b"README", PNG)])),
    C("upload-nul-in-name", "POST", f"{P}/images", 422, "image name",
      make=multipart([(b"ne\x00w.png", PNG)])),
    C("upload-control-char-in-name", "POST", f"{P}/images", 422, "image name",
      make=multipart([(b"ne\x01w.png", PNG)])),
    C("upload-empty-name", "POST", f"{P}/images", 422, "image name",
      make=multipart([(b"", PNG)])),
    C("upload-dotdot-name", "POST", f"{P}/images", 422, "image name",
      make=multipart([(b"..", PNG)])),
    C("upload-traversal-onto-existing", "POST", f"{P}/images", 409, "a.png",
      make=multipart([(b"../../a.png", PNG)])),
    C("upload-duplicate-in-project", "POST", f"{P}/images", 409, "a.png",
      make=multipart([(b"new.png", PNG), (b"a.png", PNG)])),
    C("upload-twice-in-request", "POST", f"{P}/images", 409, "new.png",
      make=multipart([(b"new.png", PNG), (b"new.png", JPG)])),
    C("points-csv-over-body-limit", "POST", f"{P}/points", 413, str(BODY_LIMIT),
      make=csv("name,role,X,Y,Z\n" + "".join(f"P{i},control,1,2,3\n" for i in range(2000)))),
    C("job-json-over-body-limit", "POST", f"{P}/jobs", 413, "limit",
      make=raw_json('{"options": {}' + " " * 30_000 + "}")),
    C("upload-over-limit", "POST", f"{P}/images", 413, "new.png", str(LIMIT),
      make=multipart([(b"new.png", image_bytes("png", 200, 200))])),
    C("upload-second-over-limit", "POST", f"{P}/images", 413, "big.png",
      make=multipart([(b"ok.png", PNG), (b"big.png", image_bytes("png", 200, 200))])),
    C("upload-json", "POST", f"{P}/images", 415, "multipart/form-data",
      make=as_json({"files": []})),
    C("upload-no-boundary", "POST", f"{P}/images", 415, "multipart/form-data",
      make=text(b"xx", "multipart/form-data")),
    C("upload-missing-camera", "POST", f"{P}/images", 422, "camera_id",
      make=multipart([(b"new.png", PNG)], camera=None)),
    C("upload-unknown-camera", "POST", f"{P}/images", 422, "camera_id", UNKNOWN,
      make=multipart([(b"new.png", PNG)], camera=UNKNOWN)),
    C("upload-camera-of-other-project", "POST", "/v1/projects/{thin}/images", 422, "camera_id",
      make=multipart([(b"new.png", PNG)], camera="film")),
    C("upload-one-bad-of-two", "POST", f"{P}/images", 422, "bad.jpg",
      make=multipart([(b"ok.png", PNG), (b"bad.jpg", JPG[:300])])),
    C("upload-camera-field-too-long", "POST", f"{P}/images", 422, "camera_id",
      make=multipart([(b"new.png", PNG)], camera="c" * 5000)),
    C("upload-no-files", "POST", f"{P}/images", 422, "files", make=multipart([])),
    C("upload-wrong-sensor-size", "POST", f"{P}/images", 422, "new.png", "64 x 48",
      make=multipart([(b"new.png", image_bytes("png", 48, 64))], camera="digital")),
    C("upload-unknown-project", "POST", f"/v1/projects/{UNKNOWN}/images", 404, UNKNOWN,
      make=multipart([(b"new.png", PNG)])),
    C("upload-broken-multipart", "POST", f"{P}/images", 422,
      make=lambda w: {
          "content": f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"files\"; "
          f"filename=\"x.png\"\r\n\r\n".encode() + PNG[:100],
          "headers": {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"},
      }),
    C("get-unknown-image", "GET", f"{P}/images/{UNKNOWN}", 404, UNKNOWN),
    C("delete-unknown-image", "DELETE", f"{P}/images/{UNKNOWN}", 404, UNKNOWN),
    C("image-of-other-project", "DELETE", "/v1/projects/{thin}/images/{img}", 404),
    # ------------------------------------------------------------------ fiducials, GNSS/IMU
    C("fiducials-unknown-mark", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks.9",
      make=as_json({"marks": {"9": [1, 1]}})),
    C("fiducials-outside", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks.1", "outside",
      make=as_json({"marks": {"1": [65, 1]}})),
    C("fiducials-negative", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks.2",
      make=as_json({"marks": {"2": [-1, 1]}})),
    C("fiducials-one-value", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks.1",
      make=as_json({"marks": {"1": [1]}})),
    C("fiducials-three-values", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks.1",
      make=as_json({"marks": {"1": [1, 2, 3]}})),
    C("fiducials-nan", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks",
      make=raw_json('{"marks": {"1": [NaN, 1]}}')),
    C("fiducials-empty", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks",
      make=as_json({"marks": {}})),
    C("fiducials-missing", "PUT", f"{P}/images/{{img}}/fiducials", 422, "marks", make=as_json({})),
    C("fiducials-digital", "PUT", f"{P}/images/{{dimg}}/fiducials", 422, "d.png", "digital",
      make=as_json({"marks": {"1": [1, 1]}})),
    C("fiducials-unknown-image", "PUT", f"{P}/images/{UNKNOWN}/fiducials", 404, UNKNOWN,
      make=as_json({"marks": {"1": [1, 1]}})),
    C("approx-missing-z", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422, "Z",
      make=as_json({"X": 1, "Y": 2})),
    C("approx-infinity", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422, "X",
      make=raw_json('{"X": Infinity, "Y": 1, "Z": 1}')),
    C("approx-nan", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422, "Y",
      make=raw_json('{"X": 1, "Y": NaN, "Z": 1}')),
    C("approx-text", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422, "Z",
      make=as_json({"X": 1, "Y": 2, "Z": "high"})),
    C("approx-one-angle", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422, "omega",
      make=as_json({"X": 1, "Y": 2, "Z": 3, "omega": 0.1, "sigma_angle": 0.1})),
    C("approx-angles-no-sigma", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422,
      "sigma_angle", make=as_json({"X": 1, "Y": 2, "Z": 3, "omega": 0, "phi": 0, "kappa": 0})),
    C("approx-negative-sigma", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422,
      "sigma_position_m", make=as_json({"X": 1, "Y": 2, "Z": 3, "sigma_position_m": -1})),
    C("approx-unknown-field", "PUT", f"{P}/images/{{img}}/approximate-orientation", 422, "yaw",
      make=as_json({"X": 1, "Y": 2, "Z": 3, "yaw": 1})),
    C("approx-unknown-image", "PUT", f"{P}/images/{UNKNOWN}/approximate-orientation", 404,
      UNKNOWN, make=as_json({"X": 1, "Y": 2, "Z": 3})),
    # ------------------------------------------------------------------ points
    C("points-missing-role", "POST", f"{P}/points", 422, "items.0.role",
      make=as_json({"items": [point(role=DROP)]})),
    C("points-missing-items", "POST", f"{P}/points", 422, "items", make=as_json({})),
    C("points-empty-items", "POST", f"{P}/points", 422, "items", make=as_json({"items": []})),
    C("points-x-text", "POST", f"{P}/points", 422, "items.1.X",
      make=as_json({"items": [point(name="A"), point(X="abc")]})),
    C("points-nan", "POST", f"{P}/points", 422, "items.0.X",
      make=raw_json('{"items": [{"name": "n", "role": "control", "X": NaN, "Y": 1, "Z": 1}]}')),
    C("points-infinity", "POST", f"{P}/points", 422, "items.0.Z",
      make=raw_json('{"items": [{"name": "n", "role": "check", "X": 1, "Y": 1, "Z": -Infinity}]}')),
    C("points-boolean-x", "POST", f"{P}/points", 422, "items.0.X",
      make=raw_json('{"items": [{"name": "n", "role": "control", "X": true, "Y": 1, "Z": 1}]}')),
    C("points-string-number", "POST", f"{P}/points", 422, "items.0.Y",
      make=raw_json('{"items": [{"name": "n", "role": "control", "X": 1, "Y": "2", "Z": 1}]}')),
    C("points-bad-role", "POST", f"{P}/points", 422, "role",
      make=as_json({"items": [point(role="tie")]})),
    C("points-bad-components", "POST", f"{P}/points", 422, "components",
      make=as_json({"items": [point(components="xz")]})),
    C("points-zero-sigma", "POST", f"{P}/points", 422, "sigma_xy_m",
      make=as_json({"items": [point(sigma_xy_m=0)]})),
    C("points-unknown-field", "POST", f"{P}/points", 422, "colour",
      make=as_json({"items": [point(colour="red")]})),
    C("points-name-too-long", "POST", f"{P}/points", 422, "name",
      make=as_json({"items": [point(name="x" * 201)]})),
    C("points-twice", "POST", f"{P}/points", 422, "'N1'",
      make=as_json({"items": [point(), point(X=5)]})),
    C("points-update-and-bad", "POST", f"{P}/points", 422, "items.1",
      make=as_json({"items": [point(name="101", X=0.0), point(Y=None)]})),
    C("points-xml", "POST", f"{P}/points", 415, "Content-Type",
      make=text("<p/>", "application/xml")),
    C("points-unknown-project", "POST", f"/v1/projects/{UNKNOWN}/points", 404, UNKNOWN,
      make=as_json({"items": [point()]})),
    C("points-csv-missing-column", "POST", f"{P}/points", 422, "line 1", "Y",
      make=csv("name,role,X\nA,control,1\n")),
    C("points-csv-missing-z", "POST", f"{P}/points", 422, "line 2", "Z", "'xy'",
      make=csv("name,role,X,Y\nA,control,1,2\n")),
    C("points-json-missing-z", "POST", f"{P}/points", 422, "Z", "'xy'",
      make=as_json({"items": [{"name": "A", "role": "control", "X": 1.0, "Y": 2.0}]})),
    C("points-csv-unknown-column", "POST", f"{P}/points", 422, "line 1", "colour",
      make=csv("name,role,X,Y,Z,colour\nA,control,1,2,3,red\n")),
    C("points-csv-bad-number", "POST", f"{P}/points", 422, "line 3", "Y",
      make=csv("name,role,X,Y,Z\nA,control,1,2,3\nB,control,1,two,3\n")),
    C("points-csv-nan", "POST", f"{P}/points", 422, "line 2", "X",
      make=csv("name,role,X,Y,Z\nA,control,nan,2,3\n")),
    C("points-csv-field-count", "POST", f"{P}/points", 422, "line 4",
      make=csv("name,role,X,Y,Z\n# comment\nA,control,1,2,3\nB,control,1,2\n")),
    C("points-csv-bad-role", "POST", f"{P}/points", 422, "line 2", "role",
      make=csv("name,role,X,Y,Z\nA,tie,1,2,3\n")),
    C("points-csv-twice", "POST", f"{P}/points", 422, "line 3", "'A'",
      make=csv("name,role,X,Y,Z\nA,control,1,2,3\nA,check,1,2,3\n")),
    C("points-csv-empty", "POST", f"{P}/points", 422, "line 1", make=csv("")),
    C("points-csv-header-only", "POST", f"{P}/points", 422, make=csv("name,role,X,Y,Z\n")),
    C("points-csv-not-utf8", "POST", f"{P}/points", 422, "UTF-8",
      make=csv("name,role,X,Y,Z\nA\xff,control,1,2,3\n".encode("latin-1"))),
    C("delete-unknown-point", "DELETE", f"{P}/points/{UNKNOWN}", 404, UNKNOWN),
    C("delete-point-of-other-project", "DELETE", "/v1/projects/{thin}/points/{pt}", 404),
    # ------------------------------------------------------------------ observations
    C("obs-unknown-image", "POST", f"{P}/observations", 422, "zz.png",
      make=as_json({"items": [obs(image="zz.png")]})),
    C("obs-unknown-point", "POST", f"{P}/observations", 422, "'999'",
      make=as_json({"items": [obs(point="999")]})),
    C("obs-outside-image", "POST", f"{P}/observations", 422, "a.png", "outside",
      make=as_json({"items": [obs(col=64.5)]})),
    C("obs-negative-row", "POST", f"{P}/observations", 422, "outside",
      make=as_json({"items": [obs(row=-0.1)]})),
    C("obs-zero-sigma", "POST", f"{P}/observations", 422, "sigma_px",
      make=as_json({"items": [obs(sigma_px=0)]})),
    C("obs-nan", "POST", f"{P}/observations", 422, "items.0.col",
      make=raw_json('{"items": [{"image": "a.png", "point": "101", "col": NaN, "row": 1}]}')),
    C("obs-missing-col", "POST", f"{P}/observations", 422, "col",
      make=as_json({"items": [{"image": "a.png", "point": "101", "row": 1}]})),
    C("obs-twice", "POST", f"{P}/observations", 422, "twice",
      make=as_json({"items": [obs(), obs(col=11)]})),
    C("obs-second-bad", "POST", f"{P}/observations", 422, "items[1]",
      make=as_json({"items": [obs(), obs(point="999")]})),
    C("obs-empty", "POST", f"{P}/observations", 422, "items", make=as_json({"items": []})),
    C("obs-csv-bad-number", "POST", f"{P}/observations", 422, "line 2", "col",
      make=csv("image,point,col,row\na.png,101,x,1\n")),
    C("obs-csv-missing-column", "POST", f"{P}/observations", 422, "line 1", "row",
      make=csv("image,point,col\na.png,101,1\n")),
    C("obs-csv-twice", "POST", f"{P}/observations", 422, "line 3",
      make=csv("image,point,col,row\na.png,101,1,1\na.png,101,2,2\n")),
    C("obs-csv-unknown-image", "POST", f"{P}/observations", 422, "zz.png",
      "observations CSV line 3", make=csv("image,point,col,row\na.png,101,1,1\nzz.png,101,1,1\n")),
    C("obs-csv-outside", "POST", f"{P}/observations", 422, "outside", "line 2",
      make=csv("image,point,col,row\na.png,101,1,48.5\n")),
    C("obs-csv-negative-sigma", "POST", f"{P}/observations", 422, "line 2", "sigma_px",
      make=csv("image,point,col,row,sigma_px\na.png,101,1,1,-1\n")),
    C("obs-wrong-type", "POST", f"{P}/observations", 415, make=text("x", "application/pdf")),
    C("delete-unknown-observation", "DELETE", f"{P}/observations/{UNKNOWN}", 404, UNKNOWN),
    # ------------------------------------------------------------------ gcp_list.txt
    C("gcp-unreadable-crs", "POST", f"{P}/imports/gcp-list", 422, "line 1",
      make=text("not a crs at all\n460000 5550000 300 10 10 a.png G1\n")),
    C("gcp-geocentric-crs", "POST", f"{P}/imports/gcp-list", 422, "line 1", "geocentric",
      make=text("EPSG:4978\n4000000 1000000 4800000 10 10 a.png G1\n")),
    C("gcp-empty", "POST", f"{P}/imports/gcp-list", 422, "line 1", make=text("")),
    C("gcp-only-crs", "POST", f"{P}/imports/gcp-list", 422, "no measurements",
      make=text("EPSG:25833\n")),
    C("gcp-too-few-fields", "POST", f"{P}/imports/gcp-list", 422, "line 2",
      make=text("EPSG:25833\n460000 5550000 300 10 10\n")),
    C("gcp-not-a-number", "POST", f"{P}/imports/gcp-list", 422, "line 3", "geo_y",
      make=text("EPSG:25833\n460000 5550000 300 10 10 a.png G1\n460000 north 300 1 1 b.jpg G2\n")),
    C("gcp-nan", "POST", f"{P}/imports/gcp-list", 422, "line 2", "im_x",
      make=text("EPSG:25833\n460000 5550000 300 nan 10 a.png G1\n")),
    C("gcp-unknown-image", "POST", f"{P}/imports/gcp-list", 422, "line 3", "zz.png",
      make=text("EPSG:25833\n460000 5550000 300 10 10 a.png G1\n"
                "460000 5550000 300 1 1 zz.png G1\n")),
    C("gcp-outside-image", "POST", f"{P}/imports/gcp-list", 422, "outside",
      make=text("EPSG:25833\n460000 5550000 300 100 10 a.png G1\n")),
    C("gcp-point-moves", "POST", f"{P}/imports/gcp-list", 422, "line 3", "'G1'",
      make=text("EPSG:25833\n460000 5550000 300 10 10 a.png G1\n"
                "460001 5550000 300 1 1 b.jpg G1\n")),
    C("gcp-untransformable", "POST", f"{P}/imports/gcp-list", 422, "EPSG:4326",
      make=text("EPSG:4326\n15 200 300 10 10 a.png G1\n")),
    C("gcp-not-utf8", "POST", f"{P}/imports/gcp-list", 422, "UTF-8", make=text(b"EPSG:\xff\n")),
    C("gcp-unknown-project", "POST", f"/v1/projects/{UNKNOWN}/imports/gcp-list", 404, UNKNOWN,
      make=text("EPSG:25833\n460000 5550000 300 10 10 a.png G1\n")),
    # ------------------------------------------------------------------ jobs
    C("job-unknown-option", "POST", f"{P}/jobs", 422, "options.foo", make=options({"foo": 1})),
    C("job-unknown-nested-option", "POST", f"{P}/jobs", 422, "options.matching.mode",
      make=options({"matching": {"mode": "all"}})),
    C("job-negative-max-features", "POST", f"{P}/jobs", 422, "options.matching.max_features",
      make=options({"matching": {"max_features": -1}})),
    C("job-bad-strategy", "POST", f"{P}/jobs", 422, "options.matching.strategy",
      make=options({"matching": {"strategy": "foo"}})),
    C("job-bad-robust", "POST", f"{P}/jobs", 422, "options.adjustment.robust",
      make=options({"adjustment": {"robust": "tukey"}})),
    C("job-bad-self-calibration", "POST", f"{P}/jobs", 422, "self_calibration",
      make=options({"adjustment": {"self_calibration": ["lens"]}})),
    C("job-zero-iterations", "POST", f"{P}/jobs", 422, "max_iterations",
      make=options({"adjustment": {"max_iterations": 0}})),
    C("job-nan-sigma", "POST", f"{P}/jobs", 422, "image_sigma_um",
      make=raw_json('{"options": {"adjustment": {"image_sigma_um": NaN}}}')),
    C("job-boolean-features", "POST", f"{P}/jobs", 422, "max_features",
      make=raw_json('{"options": {"matching": {"max_features": true}}}')),
    C("job-top-level-unknown", "POST", f"{P}/jobs", 422, "opts", make=as_json({"opts": {}})),
    C("job-broken-json", "POST", f"{P}/jobs", 422, "JSON", make=raw_json("{")),
    C("job-one-image", "POST", "/v1/projects/{thin}/jobs", 422, "1 image"),
    C("job-no-control", "POST", "/v1/projects/{bare}/jobs", 422, "control point"),
    C("job-unknown-project", "POST", f"/v1/projects/{UNKNOWN}/jobs", 404, UNKNOWN),
    C("job-idempotency-other-options", "POST", f"{P}/jobs", 409, "Idempotency-Key",
      make=lambda w: {"json": {"options": {"matching": {"strategy": "sequential"}}},
                      "headers": {"Idempotency-Key": "k1"}}),
    C("job-idempotency-key-too-long", "POST", f"{P}/jobs", 422, "idempotency",
      make=lambda w: {"headers": {"Idempotency-Key": "k" * 201}}),
    C("get-unknown-job", "GET", f"/v1/jobs/{UNKNOWN}", 404, UNKNOWN),
    C("cancel-unknown-job", "POST", f"/v1/jobs/{UNKNOWN}/cancel", 404, UNKNOWN),
    C("events-unknown-job", "GET", f"/v1/jobs/{UNKNOWN}/events", 404, UNKNOWN),
    C("cancel-failed-job", "POST", "/v1/jobs/{failed}/cancel", 409, "failed"),
    C("cancel-succeeded-job", "POST", "/v1/jobs/{done}/cancel", 409, "succeeded"),
    # ------------------------------------------------------------------ results
    *(
        C(f"results-{part}-queued", "GET", f"/v1/jobs/{{job}}/results/{part}", 409, "queued")
        for part in ("exterior-orientation", "points", "interior-orientation", "report",
                     "tie-points")
    ),
    C("results-failed", "GET", "/v1/jobs/{failed}/results/points", 409, "failed"),
    C("results-unknown-job", "GET", f"/v1/jobs/{UNKNOWN}/results/points", 404, UNKNOWN),
    C("results-bad-format", "GET", "/v1/jobs/{done}/results/exterior-orientation?format=xml",
      422, "format"),
    C("report-bad-format", "GET", "/v1/jobs/{done}/results/report?format=pdf", 422, "format"),
    C("tie-points-limit-0", "GET", "/v1/jobs/{done}/results/tie-points?limit=0", 422, "limit"),
    C("tie-points-limit-5000", "GET", "/v1/jobs/{done}/results/tie-points?limit=5000", 422,
      "limit"),
    C("tie-points-bad-cursor", "GET", "/v1/jobs/{done}/results/tie-points?cursor=abc", 422,
      "cursor"),
    C("tie-points-cursor-past-end", "GET", "/v1/jobs/{done}/results/tie-points?cursor=99", 422,
      "cursor"),
    C("tie-points-bad-format", "GET", "/v1/jobs/{done}/results/tie-points?format=e57", 422,
      "format"),
]  # fmt: skip


def _headers(w: World, case: Case) -> dict[str, str]:
    if case.auth == "key":
        return w.env.auth
    if case.auth == "wrong":
        return {"Authorization": "Bearer atk_not-a-key"}
    if case.auth == "revoked":
        return {"Authorization": f"Bearer {w.revoked_key}"}
    return {}


def _files_outside(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_request(world: World, case: Case) -> None:
    e = world.env
    url = case.path.format(**world.ids)
    kw = case.make(world)
    headers = {**_headers(world, case), **kw.pop("headers", {})}
    before = snapshot(e)
    r = e.client.request(case.method, url, headers=headers, **kw)
    after = snapshot(e)
    assert r.status_code < 500, r.text
    body = assert_problem(r, case.status, *case.needles)
    assert body["title"]
    assert body["detail"]
    if case.status == 422 and "errors" in body:
        assert all({"loc", "msg"} <= set(item) for item in body["errors"])
    assert before[1] == after[1], "files changed"
    assert before[0] == after[0], "rows changed"


def test_the_table_covers_every_status() -> None:
    assert {c.status for c in CASES} == {401, 404, 405, 409, 413, 415, 422}
    assert len({c.id for c in CASES}) == len(CASES)


def test_the_snapshot_sees_rows_and_files(env: Env) -> None:
    """The corpus's before/after comparison would see a stored change (it can fail)."""
    b = make_block(env)
    s0 = snapshot(env)
    r = env.post(f"{b.base}/points", json={"items": [point(name="101", X=1.0)]})
    assert r.status_code == 200
    s1 = snapshot(env)
    assert s1[0] != s0[0]
    assert s1[1] == s0[1]
    r = env.post(
        f"{b.base}/images",
        files=[("files", ("z.png", PNG, "image/png"))],
        data={"camera_id": b.film_id},
    )
    assert r.status_code == 201
    s2 = snapshot(env)
    assert s2[1] != s1[1]
    (tmp := env.data_dir.parent / "outside.tif").write_bytes(b"x")
    assert snapshot(env)[1] != s2[1]  # a file beside the data folder is seen too
    tmp.unlink()
