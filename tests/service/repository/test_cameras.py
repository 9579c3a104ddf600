"""The camera queries (service.repository.cameras) against the database itself."""

from __future__ import annotations

import pytest
from sqlalchemy import event

from service.db import Camera, Database, Image
from service.errors import Conflict
from service.ids import new_id, utcnow
from service.repository.cameras import create_camera, delete_camera
from service.repository.projects import create_project
from tests.lmk15 import CALIBRATION


def test_deleting_a_camera_that_an_image_takes_meanwhile_is_a_conflict(database: Database) -> None:
    # delete_camera counts the camera's images, then deletes; an upload committing an image of
    # that camera in between makes the delete break the foreign key: a 409, not a 500.
    with database.session() as s:
        p = create_project(
            s,
            name="p",
            horizontal="EPSG:25833",
            vertical="ellipsoidal",
            angle_unit="deg",
            allow_ballpark_vertical=False,
        )
        cam = create_camera(s, p.id, {**CALIBRATION.to_dict(), "name": "c"})
        pid, cid = p.id, cam.id
    fired: list[bool] = []

    def upload_meanwhile(*_args: object) -> None:
        if fired:
            return
        fired.append(True)
        with database.session() as other:
            other.add(
                Image(
                    id=new_id(),
                    project_id=pid,
                    camera_id=cid,
                    name="a.tif",
                    width=1,
                    height=1,
                    bytes=1,
                    sha256="0" * 64,
                    path="projects/x/images/a.tif",
                    created_at=utcnow(),
                )
            )
            other.commit()

    with database.session() as s:
        event.listen(s, "before_flush", upload_meanwhile)
        with pytest.raises(Conflict, match="image"):
            delete_camera(s, pid, cid)
    with database.session() as s:
        assert s.get(Camera, cid) is not None
