"""workers.worker: the job's stored options (service.options.JobOptions, the API's schema,
which the pipeline takes as they are) reach the pipeline; the block folder written for a job
reads back as the project's inputs."""

from __future__ import annotations

import pytest

from service.options import JobOptions


def test_options_reach_the_pipeline() -> None:
    # As the job row stores them (JSON): the worker validates them with the API's schema.
    opts = JobOptions.model_validate(
        {
            "matching": {"strategy": "spatial", "spatial_neighbours": 4},
            "adjustment": {"self_calibration": ["focal", "radial"], "robust": "huber"},
            "control_tolerance_m": 1.5,
        }
    )
    assert opts.matching.strategy == "spatial"
    assert opts.matching.spatial_neighbours == 4
    assert opts.adjustment.self_calibration == ["focal", "radial"]
    assert opts.adjustment.robust == "huber"
    assert opts.control_tolerance_m == 1.5


def test_the_block_written_for_a_job_reads_back_as_the_project(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import cv2
    import numpy as np

    from service.db import Job, open_database
    from service.formats.tables import ImageObservation, PointRecord
    from service.ids import new_id, utcnow
    from service.repository import cameras, images, points, projects
    from service.storage import Storage
    from tests.lmk15 import CALIBRATION
    from workers.block import read_block
    from workers.worker import write_job_block

    db = open_database(f"sqlite:///{tmp_path / 'a.db'}")
    storage = Storage(tmp_path / "data")
    storage.ensure()
    rng = np.random.default_rng(1)
    with db.session() as s:
        p = projects.create_project(
            s,
            name="p",
            horizontal="EPSG:5514",
            vertical="ellipsoidal",
            angle_unit="gon",
            allow_ballpark_vertical=False,
        )
        film = cameras.create_camera(s, p.id, CALIBRATION.to_dict())
        digital = cameras.create_camera(
            s,
            p.id,
            {
                "name": "D",
                "kind": "digital",
                "focal_mm": 8.8,
                "principal_point_mm": [0, 0],
                "pixel_size_um": 2.4,
                "sensor_px": [64, 48],
            },
        )
        names = {}
        for cam, name, size in (
            (film, "f1.tif", (60, 60)),
            (film, "f2.tif", (60, 60)),
            (digital, "d1.png", (64, 48)),
        ):
            ok, data = cv2.imencode(name[-4:], rng.integers(0, 255, size[::-1], dtype=np.uint8))
            assert ok
            u = storage.begin_upload(p.id, name=name, limit=10**6)
            u.write(data.tobytes())
            u.finish()
            names[name] = images.add_images(s, storage, p.id, cam.id, [u])[0].id
        points.upsert_points(
            s,
            p.id,
            [
                PointRecord("A", "control", -743000.5, -1043000.25, 300.0),
                PointRecord("B", "check", -743100.0, -1043100.0, 301.0, "xy", 0.05, 0.1),
                PointRecord("C", "control", -743200.0, -1043200.0, None, "xy", 2.0),
                PointRecord("H", "control", -743300.0, -1043300.0, 299.5, "z", 5.0, 0.003),
            ],
        )
        points.upsert_observations(
            s,
            p.id,
            [
                ImageObservation("f1.tif", "A", 10.5, 20.25, 0.3),
                ImageObservation("d1.png", "B", 5.0, 6.0),
            ],
        )
        images.set_fiducials(s, p.id, names["f1.tif"], {"1": [50.0, 30.0], "2": [10.0, 30.0]})
        images.set_approximate(
            s,
            p.id,
            names["d1.png"],
            {"X": -743050.0, "Y": -1043050.0, "Z": 1500.0, "sigma_position_m": 0.1},
        )
        job = Job(
            id=new_id(),
            project_id=p.id,
            options={},
            created_at=utcnow(),
            timings={},
            workdir=storage.job_rel(p.id, "j"),
        )
        s.add(job)
        s.commit()
    write_job_block(db, storage, job, tmp_path / "block")
    b = read_block(tmp_path / "block")
    assert (b.crs_horizontal, b.angle_unit) == ("EPSG:5514", "gon")
    assert b.images == ("d1.png", "f1.tif", "f2.tif")
    assert b.camera_of("f2.tif") == CALIBRATION
    assert b.camera_of("d1.png").kind == "digital"
    assert {(q.name, q.role, q.X, q.components, q.sigma_z_m) for q in b.points} == {
        ("A", "control", -743000.5, "xyz", 0.02),
        ("B", "check", -743100.0, "xy", 0.1),
        ("C", "control", -743200.0, "xy", 0.02),
        ("H", "control", -743300.0, "z", 0.003),
    }
    by_name = {q.name: q for q in b.points}
    assert (by_name["C"].Z, by_name["C"].sigma_xy_m) == (None, 2.0)  # no Z, metres of sigma
    assert by_name["H"].Z == 299.5
    assert {(o.image, o.point, o.col, o.row, o.sigma_px) for o in b.observations} == {
        ("f1.tif", "A", 10.5, 20.25, 0.3),
        ("d1.png", "B", 5.0, 6.0, 0.5),
    }
    assert b.fiducials == {"f1.tif": {"1": (50.0, 30.0), "2": (10.0, 30.0)}}
    assert b.approximate["d1.png"].Z == 1500.0
    assert b.approximate["d1.png"].sigma_position_m == 0.1
    # Images are the stored files themselves (hard links), byte for byte.
    assert (tmp_path / "block/images/f1.tif").read_bytes() == storage.path(
        f"projects/{p.id}/images/{names['f1.tif']}.tif"
    ).read_bytes()
    # The upload's checksums key the stage cache (the same as reading the block's files) ...
    from workers.cache import file_sha256
    from workers.worker import known_checksums

    truth = {n: file_sha256(tmp_path / "block" / "images" / n) for n in b.images}
    assert known_checksums(db, storage, job, tmp_path / "block") == truth
    # ... but not for an image that is no longer the stored file (replaced since).
    (tmp_path / "block/images/f2.tif").unlink()
    (tmp_path / "block/images/f2.tif").write_bytes(b"other")
    assert set(known_checksums(db, storage, job, tmp_path / "block")) == {"d1.png", "f1.tif"}
    db.dispose()


def test_a_heartbeat_that_cannot_renew_for_a_whole_lease_stops_the_job(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # Once the lease has run out unrenewed another worker may claim the job: this worker must
    # stop working on it (lost), not go on writing the same work folder beside the other.
    import time
    from contextlib import contextmanager

    from sqlalchemy.exc import OperationalError

    from service.config import Settings
    from workers.worker import _Beat

    class Away:
        @contextmanager
        def session(self):  # type: ignore[no-untyped-def]
            raise OperationalError("SELECT 1", {}, Exception("database is locked"))
            yield

    settings = Settings(data_dir=tmp_path, lease_seconds=0.6, heartbeat_seconds=0.1)
    beat = _Beat(Away(), settings, "J", "w")  # type: ignore[arg-type]
    beat.start()
    try:
        deadline = time.monotonic() + 5.0
        while not beat.lost.is_set() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert beat.lost.is_set()
        assert beat.cancel.is_set()
    finally:
        beat.done.set()
        beat.join()


def test_a_job_whose_project_was_deleted_after_the_claim_is_given_up(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # DELETE /v1/projects/{id} removes its queued jobs; a worker that claimed one just before
    # gives it up ("lost") instead of ending its process on an assertion.
    from service.config import Settings
    from service.db import Job, open_database
    from service.ids import new_id, utcnow
    from service.storage import Storage
    from workers.worker import run_job

    settings = Settings(data_dir=tmp_path)
    db = open_database(settings.url)
    try:
        jid = new_id()
        job = Job(
            id=jid,
            project_id=new_id(),
            status="running",
            options={},
            attempts=1,
            created_at=utcnow(),
            timings={},
            workdir=f"projects/x/jobs/{jid}",
            lease_owner="w",
        )
        assert run_job(db, Storage(tmp_path), settings, job, "w") == "lost"
    finally:
        db.dispose()


def test_opk_files_are_in_degrees_whatever_the_project_unit() -> None:
    from service.formats.exports import exterior_opk

    e = [
        {
            "image": "a.tif",
            "X": 1.0,
            "Y": 2.0,
            "Z": 3.0,
            "omega": 100.0,
            "phi": -50.0,
            "kappa": 200.0,
        }
    ]
    for unit, scale in (("deg", 1.0), ("gon", 0.9), ("rad", 57.29577951308232)):
        line = exterior_opk(exterior=e, angle_unit=unit).splitlines()[1].split()
        assert [float(v) for v in line[4:]] == [
            round(100.0 * scale, 8),
            round(-50.0 * scale, 8),
            round(200.0 * scale, 8),
        ]


def test_the_block_of_a_project_without_images_is_refused_by_the_reader(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """No image, so no camera file: read_block names what is missing (as before the writers)."""
    from service.db import Job, open_database
    from service.ids import new_id, utcnow
    from service.repository import projects
    from service.storage import Storage
    from workers.block import read_block
    from workers.errors import InputError
    from workers.worker import write_job_block

    db = open_database(f"sqlite:///{tmp_path / 'a.db'}")
    storage = Storage(tmp_path / "data")
    storage.ensure()
    with db.session() as s:
        p = projects.create_project(
            s,
            name="p",
            horizontal="EPSG:5514",
            vertical="ellipsoidal",
            angle_unit="deg",
            allow_ballpark_vertical=False,
        )
        job = Job(
            id=new_id(),
            project_id=p.id,
            options={},
            created_at=utcnow(),
            timings={},
            workdir=storage.job_rel(p.id, "j"),
        )
        s.add(job)
        s.commit()
    write_job_block(db, storage, job, tmp_path / "block")
    with pytest.raises(InputError, match=r"images/: 0 image\(s\)"):
        read_block(tmp_path / "block")
