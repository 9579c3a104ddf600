"""Images: multipart upload of several files, sha256 and size, list, get, delete; fiducial
marks and the approximate (GNSS/IMU) orientation."""

from __future__ import annotations

import hashlib

import pytest

from tests.api.conftest import Block, Env, H, W, assert_problem, files_part, image_bytes


def test_upload_several_files(env: Env, block: Block) -> None:
    blobs = {
        "d.png": image_bytes("png", 80, 60, seed=10),
        "e.jpeg": image_bytes("jpg", 33, 17, seed=11),
        "f.tiff": image_bytes("tif", 20, 30, seed=12),
    }
    sizes = {"d.png": (80, 60), "e.jpeg": (33, 17), "f.tiff": (20, 30)}
    r = env.post(
        f"{block.base}/images",
        files=[files_part(n, b) for n, b in blobs.items()],
        data={"camera_id": block.film_id},
    )
    assert r.status_code == 201, r.text
    items = r.json()["items"]
    assert [i["name"] for i in items] == list(blobs)
    for i in items:
        assert i["sha256"] == hashlib.sha256(blobs[i["name"]]).hexdigest()
        assert i["bytes"] == len(blobs[i["name"]])
        assert (i["width"], i["height"]) == sizes[i["name"]]
        assert i["camera_id"] == block.film_id
        assert env.get(f"{block.base}/images/{i['id']}").json() == i
    # the stored file is the upload, byte for byte, under an id (not the client's name)
    stored = sorted((env.data_dir / "projects" / block.project_id / "images").iterdir())
    assert len(stored) == 6
    by_id = {p.stem: p for p in stored}
    for i in items:
        assert by_id[i["id"]].read_bytes() == blobs[i["name"]]
    # no upload left in flight
    assert not list((env.data_dir / "projects").rglob("*.part"))


def test_digital_camera_sensor_size(env: Env, block: Block) -> None:
    r = env.post(
        f"{block.base}/images",
        files=[files_part("g.png", image_bytes("png", W, H, seed=5))],
        data={"camera_id": block.digital_id},
    )
    assert r.status_code == 201, r.text
    r = env.post(
        f"{block.base}/images",
        files=[files_part("h.png", image_bytes("png", W + 1, H, seed=5))],
        data={"camera_id": block.digital_id},
    )
    assert_problem(r, 422, "h.png", "65 x 48")


def test_list_get_delete(env: Env, block: Block) -> None:
    page = env.get(f"{block.base}/images").json()
    assert [i["name"] for i in page["items"]] == ["a.png", "b.jpg", "c.tif"]
    assert page["next_cursor"] is None
    p1 = env.get(f"{block.base}/images", params={"limit": 2}).json()
    assert len(p1["items"]) == 2
    assert p1["next_cursor"]
    p2 = env.get(f"{block.base}/images", params={"limit": 2, "cursor": p1["next_cursor"]}).json()
    assert [i["name"] for i in p2["items"]] == ["c.tif"]
    assert p2["next_cursor"] is None

    img = block.images["b.jpg"]
    path = env.data_dir / "projects" / block.project_id / "images" / f"{img['id']}.jpg"
    assert path.is_file()
    assert env.delete(f"{block.base}/images/{img['id']}").status_code == 204
    assert not path.exists()
    assert_problem(env.get(f"{block.base}/images/{img['id']}"), 404, img["id"])
    # its measurements went with it
    obs = env.get(f"{block.base}/observations").json()["items"]
    assert len(obs) == 10
    assert all(o["image"] != "b.jpg" for o in obs)
    assert env.get(block.base).json()["counts"]["images"] == 2


def test_fiducials(env: Env, block: Block) -> None:
    img = block.images["a.png"]
    marks = {"1": [60.5, 24.0], "2": [3.5, 24.25], "3": [32.0, 2.0], "4": [32.0, 46.0]}
    r = env.put(f"{block.base}/images/{img['id']}/fiducials", json={"marks": marks})
    assert r.status_code == 200, r.text
    assert r.json()["fiducials"] == marks
    assert env.get(f"{block.base}/images/{img['id']}").json()["fiducials"] == marks
    # a new PUT replaces the marks
    r = env.put(f"{block.base}/images/{img['id']}/fiducials", json={"marks": {"5": [1, 1]}})
    assert r.status_code == 200
    assert r.json()["fiducials"] == {"5": [1.0, 1.0]}


def test_fiducials_of_a_digital_image_are_refused(env: Env, block: Block) -> None:
    r = env.post(
        f"{block.base}/images",
        files=[files_part("g.png", image_bytes("png", W, H))],
        data={"camera_id": block.digital_id},
    )
    img = r.json()["items"][0]
    r = env.put(f"{block.base}/images/{img['id']}/fiducials", json={"marks": {"1": [1, 1]}})
    assert_problem(r, 422, "g.png", "digital")


def test_approximate_orientation(env: Env, block: Block) -> None:
    img = block.images["c.tif"]
    body = {"X": 460400.0, "Y": 5550300.0, "Z": 1800.0, "sigma_position_m": 0.1}
    r = env.put(f"{block.base}/images/{img['id']}/approximate-orientation", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["approximate_orientation"] == body
    full = {**body, "omega": 0.1, "phi": -0.2, "kappa": 99.5, "sigma_angle": 0.05}
    r = env.put(f"{block.base}/images/{img['id']}/approximate-orientation", json=full)
    assert r.status_code == 200
    assert r.json()["approximate_orientation"] == full
    assert env.get(f"{block.base}/images/{img['id']}").json()["approximate_orientation"] == full


def test_a_path_in_the_file_name_is_reduced_to_its_last_part(env: Env, block: Block) -> None:
    root = env.data_dir.parent
    before = {p for p in root.rglob("*") if p.is_file()}
    r = env.post(
        f"{block.base}/images",
        files=[
            files_part("../../evil.png", image_bytes(seed=30)),
            files_part("C:\\scans\\strip 1\\0001.tif", image_bytes("tif", seed=31)),
        ],
        data={"camera_id": block.film_id},
    )
    assert r.status_code == 201, r.text
    assert [i["name"] for i in r.json()["items"]] == ["evil.png", "0001.tif"]
    new = {p for p in root.rglob("*") if p.is_file()} - before
    images = env.data_dir / "projects" / block.project_id / "images"
    assert {p.parent for p in new} <= {images, env.data_dir}  # plus the database's files
    assert not any("evil" in p.name for p in root.rglob("*"))
    assert not (root.parent / "evil.png").exists()


def test_unicode_name(env: Env, block: Block) -> None:
    r = env.post(
        f"{block.base}/images",
        files=[files_part("snímek č. 7.tif", image_bytes("tif", seed=40))],
        data={"camera_id": block.film_id},
    )
    assert r.status_code == 201, r.text
    assert r.json()["items"][0]["name"] == "snímek č. 7.tif"
    obs = {"image": "snímek č. 7.tif", "point": "101", "col": 1.0, "row": 2.0}
    r = env.post(f"{block.base}/observations", json={"items": [obs]})
    assert r.status_code == 200, r.text


def test_a_full_disk_is_507_and_keeps_nothing(
    env: Env, block: Block, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    from service.storage import Upload

    def full(self: Upload, chunk: bytes) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Upload, "write", full)
    before = sorted(p.name for p in (env.data_dir / "projects").rglob("*") if p.is_file())
    r = env.post(
        f"{block.base}/images",
        files=[files_part("g.png", image_bytes("png", 8, 8))],
        data={"camera_id": block.film_id},
    )
    assert_problem(r, 507, "full")
    after = sorted(p.name for p in (env.data_dir / "projects").rglob("*") if p.is_file())
    assert after == before
    assert "g.png" not in [i["name"] for i in env.get(f"{block.base}/images").json()["items"]]


def test_the_hostile_corpus_is_refused_through_the_api_and_nothing_is_kept(
    env: Env, block: Block
) -> None:
    """Each file of tests/hostile_images.py: 422 problem+json naming it (never a 5xx), and not
    a row or a file more, alone or beside good files; the good ones of the corpus are then
    taken with their sizes (the polyglots among them, see the corpus)."""
    from tests.api.conftest import snapshot
    from tests.hostile_images import ACCEPTED, REFUSED

    def post(parts: list[tuple[str, bytes]]) -> object:
        return env.post(
            f"{block.base}/images",
            files=[files_part(n, b, "application/octet-stream") for n, b in parts],
            data={"camera_id": block.film_id},
        )

    before = snapshot(env)
    good = [(n, b) for n, b, _ in ACCEPTED]
    for name, data, why in REFUSED:
        assert_problem(post([(name, data)]), 422, name, why)
        assert snapshot(env) == before, name
    name, data, _ = REFUSED[0]
    assert_problem(post([*good, (name, data)]), 422, name)  # all or nothing
    assert snapshot(env) == before
    r = post(good)
    assert r.status_code == 201, r.text
    sizes = {i["name"]: (i["width"], i["height"]) for i in r.json()["items"]}
    assert sizes == {n: wh for n, _, wh in ACCEPTED}
