"""Fixtures of the REST tests: settings on a temporary folder, the app and a client with an API
key, small images, a film (the seed's LMK 15) and a digital camera body, a project with cameras,
images, points and observations, and a snapshot of everything stored (every row of every table
and every file with its size) to show that a rejected request changed nothing.

Each test runs on SQLite and, when a server is reachable on 127.0.0.1:5432, on PostgreSQL in a
database of its own made for the test session (dropped at the end; rows deleted after each test).
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from starlette.exceptions import StarletteDeprecationWarning

from api.app import create_app
from service.config import Settings
from service.db import Base, Database
from service.repository import keys
from tests.lmk15 import CALIBRATION, TEXT
from tests.postgres import pg_database

with warnings.catch_warnings():
    # Starlette warns, once at import, that it would like httpx2 (not a dependency here).
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient


#: Every path of API.md (the OpenAPI document must hold each).
API_PATHS = (
    "/healthz",
    "/readyz",
    "/v1/info",
    "/v1/projects",
    "/v1/projects/{project_id}",
    "/v1/projects/{project_id}/cameras",
    "/v1/projects/{project_id}/cameras:import",
    "/v1/projects/{project_id}/cameras/{camera_id}",
    "/v1/projects/{project_id}/images",
    "/v1/projects/{project_id}/images/{image_id}",
    "/v1/projects/{project_id}/images/{image_id}/fiducials",
    "/v1/projects/{project_id}/images/{image_id}/approximate-orientation",
    "/v1/projects/{project_id}/points",
    "/v1/projects/{project_id}/points/{point_id}",
    "/v1/projects/{project_id}/observations",
    "/v1/projects/{project_id}/observations/{observation_id}",
    "/v1/projects/{project_id}/imports/gcp-list",
    "/v1/projects/{project_id}/jobs",
    "/v1/jobs/{job_id}",
    "/v1/jobs/{job_id}/cancel",
    "/v1/jobs/{job_id}/events",
    "/v1/jobs/{job_id}/results/exterior-orientation",
    "/v1/jobs/{job_id}/results/points",
    "/v1/jobs/{job_id}/results/interior-orientation",
    "/v1/jobs/{job_id}/results/report",
    "/v1/jobs/{job_id}/results/tie-points",
)

W, H = 64, 48


# ----------------------------------------------------------------------------- databases


@pytest.fixture(scope="session")
def pg_url(pg_admin: str) -> Iterator[str]:
    """The PostgreSQL database of this test session's function-scoped apps."""
    with pg_database(pg_admin, "aerotri_api") as url:
        yield url


def _wipe(url: str) -> None:
    eng = sa.create_engine(url)
    try:
        with eng.begin() as conn:
            for table in reversed(Base.metadata.sorted_tables):
                conn.execute(table.delete())
    finally:
        eng.dispose()


@dataclass
class Env:
    """One running app: its settings, client, database and an API key."""

    settings: Settings
    app: FastAPI
    client: TestClient
    key: str
    backend: str

    @property
    def db(self) -> Database:
        db: Database = self.app.state.db
        return db

    @property
    def data_dir(self) -> Path:
        return self.settings.data_dir

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.key}"}

    def request(self, method: str, url: str, **kw: Any) -> Any:
        headers = {**self.auth, **kw.pop("headers", {})}
        return self.client.request(method, url, headers=headers, **kw)

    def get(self, url: str, **kw: Any) -> Any:
        return self.request("GET", url, **kw)

    def post(self, url: str, **kw: Any) -> Any:
        return self.request("POST", url, **kw)

    def put(self, url: str, **kw: Any) -> Any:
        return self.request("PUT", url, **kw)

    def patch(self, url: str, **kw: Any) -> Any:
        return self.request("PATCH", url, **kw)

    def delete(self, url: str, **kw: Any) -> Any:
        return self.request("DELETE", url, **kw)


@contextmanager
def running(root: Path, url: str | None, backend: str, **overrides: Any) -> Iterator[Env]:
    """Start the app on ``root`` (its data folder is ``root/data``) with an API key."""
    values: dict[str, Any] = {"data_dir": root / "data", "events_poll_seconds": 0.02}
    if url is not None:
        values["database_url"] = url
    values.update(overrides)
    settings = Settings(**values)
    app = create_app(settings)
    try:
        with TestClient(app, raise_server_exceptions=False) as client:
            with app.state.db.session() as s:
                _, key = keys.create_api_key(s, "tests")
            yield Env(settings, app, client, key, backend)
    finally:
        if backend == "postgresql" and url is not None:
            _wipe(url)


@pytest.fixture(params=["sqlite", "postgresql"])
def env(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Env]:
    """A fresh app per test, on each backend."""
    url = request.getfixturevalue("pg_url") if request.param == "postgresql" else None
    with running(tmp_path, url, request.param) as e:
        yield e


# ----------------------------------------------------------------------------- inputs


def image_bytes(fmt: str = "png", w: int = W, h: int = H, seed: int = 0) -> bytes:
    """A small noise image encoded by OpenCV (``fmt`` png, jpg or tif)."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode("." + fmt, img)
    assert ok
    return bytes(buf)


def film_camera(name: str = "LMK 15 263790 A") -> dict[str, Any]:
    """The seed's LMK 15 no. 263790 A protocol as the API's JSON body."""
    body = CALIBRATION.to_dict()
    body["name"] = name
    return body


def digital_camera(name: str = "DSC 64x48") -> dict[str, Any]:
    return {
        "name": name,
        "kind": "digital",
        "focal_mm": 8.8,
        "principal_point_mm": {"x": 0.01, "y": -0.02},
        "pixel_size_um": 2.4,
        "sensor_px": [W, H],
        "radial_distortion": {"k1": 1e-4, "k2": -1e-7},
        "decentring": {"p1": 1e-6, "p2": -2e-6},
    }


def protocol_text() -> str:
    return TEXT


PROJECT_BODY: dict[str, Any] = {
    "name": "block",
    "crs": {"horizontal": "EPSG:25833", "vertical": "ellipsoidal"},
    "angle_unit": "gon",
}

#: Control and check points of the block (metres, EPSG:25833).
POINTS: list[dict[str, Any]] = [
    {"name": "101", "role": "control", "X": 460000.0, "Y": 5550000.0, "Z": 300.0},
    {"name": "102", "role": "control", "X": 460900.0, "Y": 5550050.0, "Z": 310.5},
    {"name": "103", "role": "control", "X": 460450.0, "Y": 5550800.0, "Z": 305.25},
    {
        "name": "104",
        "role": "control",
        "X": 460100.0,
        "Y": 5550700.0,
        "Z": 299.0,
        "components": "xy",
        "sigma_xy_m": 0.05,
    },
    {"name": "201", "role": "check", "X": 460500.0, "Y": 5550400.0, "Z": 303.0},
]


def files_part(
    name: str, data: bytes, ctype: str = "image/png"
) -> tuple[str, tuple[str, bytes, str]]:
    return ("files", (name, data, ctype))


@dataclass
class Block:
    """A project with a film and a digital camera, 3 film images (PNG, JPEG, TIFF), 4 control
    and 1 check point, each measured in each image."""

    project_id: str
    film_id: str
    digital_id: str
    images: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> Image
    points: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> Point
    observations: list[dict[str, Any]] = field(default_factory=list)

    @property
    def base(self) -> str:
        return f"/v1/projects/{self.project_id}"


def make_block(e: Env, name: str = "block") -> Block:
    r = e.post("/v1/projects", json={**PROJECT_BODY, "name": name})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = e.post(f"/v1/projects/{pid}/cameras", json=film_camera())
    assert r.status_code == 201, r.text
    film = r.json()["id"]
    r = e.post(f"/v1/projects/{pid}/cameras", json=digital_camera())
    assert r.status_code == 201, r.text
    digital = r.json()["id"]
    b = Block(pid, film, digital)
    files = [
        files_part("a.png", image_bytes("png", seed=1)),
        files_part("b.jpg", image_bytes("jpg", seed=2), "image/jpeg"),
        files_part("c.tif", image_bytes("tif", seed=3), "image/tiff"),
    ]
    r = e.post(f"{b.base}/images", files=files, data={"camera_id": film})
    assert r.status_code == 201, r.text
    b.images = {i["name"]: i for i in r.json()["items"]}
    r = e.post(f"{b.base}/points", json={"items": POINTS})
    assert r.status_code == 200, r.text
    b.points = {p["name"]: p for p in r.json()["items"]}
    obs = [
        {"image": img, "point": p["name"], "col": 5.0 + 10 * k, "row": 4.0 + 8 * j}
        for j, img in enumerate(b.images)
        for k, p in enumerate(POINTS)
    ]
    r = e.post(f"{b.base}/observations", json={"items": obs})
    assert r.status_code == 200, r.text
    b.observations = r.json()["items"]
    return b


@pytest.fixture
def block(env: Env) -> Block:
    return make_block(env)


# ----------------------------------------------------------------------------- snapshots


Snapshot = tuple[dict[str, list[tuple[Any, ...]]], list[tuple[str, int]]]


def snapshot(e: Env) -> Snapshot:
    """Every row of every table, and every file under the test's folder (the data folder and
    around it) with its size; the SQLite database files themselves are left out."""
    rows: dict[str, list[tuple[Any, ...]]] = {}
    with e.db.engine.connect() as c:
        for t in Base.metadata.sorted_tables:
            q = sa.select(t).order_by(*t.primary_key.columns)
            rows[t.name] = [tuple(r) for r in c.execute(q)]
    root = e.data_dir.parent
    files = sorted(
        (str(p.relative_to(root)), p.stat().st_size)
        for p in root.rglob("*")
        if p.is_file() and not p.name.startswith("aerotri.db")
    )
    return rows, files


def assert_problem(r: Any, status: int, *needles: str) -> dict[str, Any]:
    """A problem+json answer with ``status`` whose detail holds every needle."""
    assert r.status_code == status, f"{r.status_code} != {status}: {r.text}"
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body: dict[str, Any] = r.json()
    for k in ("type", "title", "status", "detail"):
        assert k in body, body
    assert body["status"] == status
    assert body["type"].startswith("https://")
    for n in needles:
        assert n in body["detail"], f"{n!r} not in detail {body['detail']!r}"
    return body


MakeEnv = Callable[..., Any]


def npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()
