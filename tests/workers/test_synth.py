"""The synthetic block folder: read back with the project's own readers, against the truth.

Every check re-derives what the folder claims from the files alone (protocol text, camera JSON,
CSVs, block.json) through independent code paths: the CRS through ``LocalFrame.to_local`` and
``station_rotation``, the measurements through collinearity and the interior orientation, the
fiducials through ``detect_fiducials``; the reference truth is ``simulate_block``'s.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from cli.main import app
from service.crs import LocalFrame, ProjectCRS
from service.formats.protocol_text import lmk15_protocol_text, read_protocol_text
from service.photogrammetry.calibration import CameraCalibration
from service.photogrammetry.collinearity import project
from service.photogrammetry.distortion import distortion_from_calibration
from service.photogrammetry.errors import ShapeMismatch
from service.photogrammetry.fiducials import FiducialMark, detect_fiducials
from service.photogrammetry.interior import InteriorOrientation
from service.photogrammetry.rotation import rotation_matrix
from workers.block import read_block
from workers.synth import SynthOptions, plan_block, write_block

FILM = dict(seed=3, strips=2, images_per_strip=3, scan_px=600, wrong_control=1)
DIGITAL = dict(seed=4, strips=2, images_per_strip=3, scan_px=600, camera="digital")


@pytest.fixture(scope="module")
def film_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("film") / "block"
    write_block(out, **FILM)
    return out


@pytest.fixture(scope="module")
def digital_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("digital") / "block"
    write_block(out, **DIGITAL)
    return out


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(encoding="utf-8", newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def frame_of(folder: Path) -> LocalFrame:
    crs = json.loads((folder / "project.json").read_text())["crs"]
    info = json.loads((folder / "truth" / "block.json").read_text())
    pcrs = ProjectCRS.create(horizontal=crs["horizontal"], vertical=crs["vertical"])
    return LocalFrame.create(crs=pcrs, centre=info["frame"]["centre"])


def interiors_of(folder: Path) -> dict[str, InteriorOrientation]:
    """Each image's interior orientation from the camera file and block.json alone."""
    info = json.loads((folder / "truth" / "block.json").read_text())
    if (folder / "camera.txt").exists():
        cal = read_protocol_text(text=(folder / "camera.txt").read_text(encoding="utf-8"))
        dm = info["distortion_model"]
        dist = distortion_from_calibration(
            calibration=cal, interpolation=dm["interpolation"], use=dm["use"]
        )
        return {
            im["name"]: InteriorOrientation(
                camera_kind="film",
                transform_kind="affine",
                film_from_pixel=np.linalg.inv(np.array(im["scan"]["pixel_from_film"])),
                principal_point_mm=cal.principal_point_mm,
                distortion=dist,
            )
            for im in info["images"]
        }
    if (folder / "cameras").exists():  # a mixed block: cameras/<name>.json, image_cameras.csv
        _, rows = read_csv(folder / "image_cameras.csv")
        cams = {r["image"]: folder / "cameras" / f"{r['camera']}.json" for r in rows}
    else:
        cams = {im["name"]: folder / "camera.json" for im in info["images"]}
    out = {}
    for name, path in cams.items():
        cal = CameraCalibration.from_dict(json.loads(path.read_text()))
        assert cal.sensor_px is not None
        assert cal.pixel_size_mm is not None
        out[name] = InteriorOrientation.digital(
            width=cal.sensor_px[0],
            height=cal.sensor_px[1],
            pixel_size_mm=cal.pixel_size_mm,
            principal_point_mm=cal.principal_point_mm,
            distortion=distortion_from_calibration(calibration=cal, interpolation=None),
        )
    return out


def focal_of(folder: Path) -> float:
    if (folder / "cameras").exists():
        return float(json.loads((folder / "cameras" / "A.json").read_text())["focal_mm"])
    if (folder / "camera.txt").exists():
        return read_protocol_text(text=(folder / "camera.txt").read_text("utf-8")).focal_mm
    return float(json.loads((folder / "camera.json").read_text())["focal_mm"])


def observation_residuals(folder: Path) -> np.ndarray:
    """observations.csv minus the projection of truth/points.csv into the truth/exterior.csv
    images through each image's interior orientation (px, (m, 2))."""
    frame = frame_of(folder)
    _, ext = read_csv(folder / "truth" / "exterior.csv")
    XYZ = np.array([[float(r[k]) for k in "XYZ"] for r in ext])
    opk = np.deg2rad([[float(r[k]) for k in ("omega", "phi", "kappa")] for r in ext])
    R_local = np.swapaxes(frame.station_rotation(xyz=XYZ), 1, 2) @ rotation_matrix(*opk.T)
    C_local = frame.to_local(xyz=XYZ)
    img_index = {r["image"]: i for i, r in enumerate(ext)}
    _, pts = read_csv(folder / "truth" / "points.csv")
    P_local = frame.to_local(xyz=np.array([[float(r[k]) for k in "XYZ"] for r in pts]))
    pt_index = {r["name"]: i for i, r in enumerate(pts)}
    _, obs = read_csv(folder / "observations.csv")
    ios = interiors_of(folder)
    f = focal_of(folder)
    res = []
    for o in obs:  # a few dozen measurements
        i, p = img_index[o["image"]], pt_index[o["point"]]
        io = ios[o["image"]]
        mm = project(
            object_xyz=P_local[p],
            position=C_local[i],
            rotation=R_local[i],
            focal_mm=f,
            principal_point_mm=io.principal_point_mm,
        )
        pred = io.ideal_mm_to_pixel(mm)[0]
        res.append([float(o["col"]) - pred[0], float(o["row"]) - pred[1]])
    return np.array(res)


def test_protocol_text_reads_back_as_the_seed(film_dir: Path) -> None:
    written = read_protocol_text(text=(film_dir / "camera.txt").read_text(encoding="utf-8"))
    seed = read_protocol_text(text=lmk15_protocol_text())
    assert written == seed
    assert written.focal_mm == 152.135
    assert written.principal_point_mm == (0.015, 0.006)


@pytest.mark.parametrize("which", ["film", "digital"])
def test_the_block_reader_reads_it(which: str, film_dir: Path, digital_dir: Path) -> None:
    """workers.block.read_block (the input of ``aerotri process``) accepts the folder."""
    folder = film_dir if which == "film" else digital_dir
    block = read_block(folder)
    assert len(block.images) == 6
    assert block.camera.kind == which
    assert {p.role for p in block.points} == {"control", "check"}
    lines = (folder / "observations.csv").read_text().splitlines()
    assert len(block.observations) == len(lines) - 1
    assert block.crs_horizontal == "EPSG:25833"
    assert block.angle_unit == "deg"


def test_folder_layout_and_columns(film_dir: Path) -> None:
    project_json = json.loads((film_dir / "project.json").read_text())
    assert project_json == {
        "crs": {"horizontal": "EPSG:25833", "vertical": "ellipsoidal"},
        "angle_unit": "deg",
    }
    head, points = read_csv(film_dir / "points.csv")
    assert head == ["name", "role", "X", "Y", "Z", "components", "sigma_xy_m", "sigma_z_m"]
    assert {r["role"] for r in points} == {"control", "check"}
    assert all(r["components"] == "xyz" and float(r["sigma_xy_m"]) == 0.02 for r in points)
    head, obs = read_csv(film_dir / "observations.csv")
    assert head == ["image", "point", "col", "row", "sigma_px"]
    images = sorted(p.name for p in (film_dir / "images").iterdir())
    assert len(images) == 6
    assert all(n.endswith(".tif") for n in images)
    img = cv2.imread(str(film_dir / "images" / images[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (600, 600)
    assert img.dtype == np.uint8
    names = {r["name"] for r in points}
    assert {o["point"] for o in obs} == names  # every point measured
    assert {o["image"] for o in obs} <= set(images)
    per_point = {n: sum(o["point"] == n for o in obs) for n in names}
    assert min(per_point.values()) >= 2
    cr = np.array([[float(o["col"]), float(o["row"])] for o in obs])
    assert np.all((cr > 0) & (cr < 600))
    assert {float(o["sigma_px"]) for o in obs} == {0.3}
    head, ext = read_csv(film_dir / "truth" / "exterior.csv")
    assert head == ["image", "X", "Y", "Z", "omega", "phi", "kappa"]
    assert [r["image"] for r in ext] == images
    head, _ = read_csv(film_dir / "truth" / "points.csv")
    assert head == ["name", "role", "X", "Y", "Z"]
    info = json.loads((film_dir / "truth" / "block.json").read_text())
    for key in ("gsd_m", "flying_height_m", "pixel_size_mm", "noise", "seed", "wrong_control"):
        assert key in info
    assert info["pixel_size_mm"] == pytest.approx(0.4)
    assert len(info["images"][0]["scan"]["pixel_from_film"]) == 3


@pytest.mark.parametrize("which", ["film", "digital"])
def test_measurements_are_noisy_projections_of_the_truth(
    which: str, film_dir: Path, digital_dir: Path
) -> None:
    """From the files alone: measurement - projection of the true point has mean ~0 and the
    stated 0.3 px standard deviation (bounds: 4 sigma of the sample estimates)."""
    res = observation_residuals(film_dir if which == "film" else digital_dir)
    m = res.size
    assert m >= 40
    assert np.abs(res.mean(axis=0)).max() < 4 * 0.3 / np.sqrt(m / 2)
    rms = float(np.sqrt(np.mean(res**2)))
    assert 0.3 * (1 - 4 / np.sqrt(2 * m)) < rms < 0.3 * (1 + 4 / np.sqrt(2 * m))


def test_a_mixed_block_of_two_digital_cameras(tmp_path: Path) -> None:
    """second_camera_px: strip 1 by camera B (the same lens, 450 px): its own files, image
    size and pixel size, and its measurements are projections through B's interior."""
    folder = tmp_path / "mixed"
    write_block(folder, **{**DIGITAL, "second_camera_px": 450})
    assert not (folder / "camera.json").exists()
    block = read_block(folder)
    assert block.camera_names == ("A", "B")
    for name in block.images:
        cam = block.camera_of(name)
        img = cv2.imread(str(folder / "images" / name), cv2.IMREAD_UNCHANGED)
        assert cam.sensor_px == (img.shape[1], img.shape[0])
        assert block.image_camera[name] == ("B" if name.startswith("S01") else "A")
    assert block.cameras["A"].sensor_px == (600, 400)
    assert block.cameras["B"].sensor_px == (450, 300)
    assert block.cameras["A"].focal_mm == block.cameras["B"].focal_mm
    res = observation_residuals(folder)
    m = res.size
    rms = float(np.sqrt(np.mean(res**2)))
    assert 0.3 * (1 - 4 / np.sqrt(2 * m)) < rms < 0.3 * (1 + 4 / np.sqrt(2 * m))
    with pytest.raises(ShapeMismatch, match="second_camera_px: only for camera 'digital'"):
        SynthOptions(second_camera_px=450)


def test_truth_round_trips_to_simulate(film_dir: Path) -> None:
    """truth/ in the CRS -> LocalFrame -> simulate frame: projection centres and points within
    1 mm, rotations within 1e-6 rad of simulate_block's truth."""
    plan = plan_block(SynthOptions(**FILM))  # type: ignore[arg-type]
    frame = frame_of(film_dir)
    _, ext = read_csv(film_dir / "truth" / "exterior.csv")
    XYZ = np.array([[float(r[k]) for k in "XYZ"] for r in ext])
    C_sim = frame.to_local(xyz=XYZ) + plan.shift
    assert_allclose(C_sim, plan.block.true_position, atol=1e-3, rtol=0)
    opk = np.deg2rad([[float(r[k]) for k in ("omega", "phi", "kappa")] for r in ext])
    R_sim = np.swapaxes(frame.station_rotation(xyz=XYZ), 1, 2) @ rotation_matrix(*opk.T)
    R_true = rotation_matrix(*plan.block.true_angles.T)
    dR = np.swapaxes(R_true, 1, 2) @ R_sim
    angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angle.max() < 1e-6
    # the grid attitude differs from the local one by the meridian convergence (~0.3 deg here)
    kappa_local = plan.block.true_angles[:, 2]
    d_kappa = np.angle(np.exp(1j * (opk[:, 2] - kappa_local)))
    assert np.abs(d_kappa).min() > 1e-3
    assert np.ptp(d_kappa) < 1e-3
    _, pts = read_csv(film_dir / "truth" / "points.csv")
    P = frame.to_local(xyz=np.array([[float(r[k]) for k in "XYZ"] for r in pts])) + plan.shift
    idx = np.concatenate([plan.control, plan.check])
    assert_allclose(P, plan.block.true_points[idx], atol=1e-3, rtol=0)


def test_wrong_control_is_named_and_moved(film_dir: Path) -> None:
    info = json.loads((film_dir / "truth" / "block.json").read_text())
    wrong = {w["name"] for w in info["wrong_control"]}
    assert len(wrong) == 1
    _, given = read_csv(film_dir / "points.csv")
    _, truth = read_csv(film_dir / "truth" / "points.csv")
    t = {r["name"]: np.array([float(r[k]) for k in "XYZ"]) for r in truth}
    for r in given:
        d = float(np.linalg.norm(np.array([float(r[k]) for k in "XYZ"]) - t[r["name"]]))
        if r["name"] in wrong:
            assert r["role"] == "control"
            assert 4.9 < d < 5.1
        elif r["role"] == "control":
            assert d < 0.15  # 2 cm control noise per component, 4 sigma of the 3D length
        else:
            assert d < 1e-3  # check points carry their true coordinates


def test_fiducials_of_the_written_scan(film_dir: Path) -> None:
    info = json.loads((film_dir / "truth" / "block.json").read_text())
    cal = read_protocol_text(text=(film_dir / "camera.txt").read_text(encoding="utf-8"))
    mark = FiducialMark(kind="dot", diameter_mm=info["fiducial_mark"]["diameter_mm"])
    for im in info["images"][:2]:
        img = cv2.imread(str(film_dir / "images" / im["name"]), cv2.IMREAD_UNCHANGED)
        det = detect_fiducials(img, fiducials_mm=cal.fiducials_mm, mark=mark)
        P = np.array(im["scan"]["pixel_from_film"])
        for k, (x, y) in cal.fiducials_mm.items():
            true = (P @ [x, y, 1.0])[:2]
            assert np.hypot(*(np.array(det[k]) - true)) < 0.3


def test_digital_block(digital_dir: Path) -> None:
    cal = CameraCalibration.from_dict(json.loads((digital_dir / "camera.json").read_text()))
    assert cal.kind == "digital"
    assert cal.focal_mm == 35.0
    assert cal.sensor_px == (600, 400)
    images = sorted((digital_dir / "images").iterdir())
    assert len(images) == 6
    assert all(p.suffix == ".jpg" for p in images)
    img = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (400, 600)  # rows, cols: the long side along x
    assert not (digital_dir / "camera.txt").exists()


def all_files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_reproducible_exact_and_in_epsg_5514(tmp_path: Path) -> None:
    """Same options, same bytes; another seed, other images. Without noise the measurements
    are the exact projections (to the CSV's 1e-4 px). Krovak coordinates are negative."""
    opts: dict[str, Any] = dict(
        seed=11, images_per_strip=2, scan_px=300, noise_px=0.0, crs="EPSG:5514"
    )
    write_block(tmp_path / "a", **opts)
    write_block(tmp_path / "b", **opts)
    a, b = all_files(tmp_path / "a"), all_files(tmp_path / "b")
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a)
    write_block(tmp_path / "c", **{**opts, "seed": 12})
    c = all_files(tmp_path / "c")
    assert a["images/S00_000.tif"] != c["images/S00_000.tif"]
    res = observation_residuals(tmp_path / "a")
    assert np.abs(res).max() < 2e-3
    _, ext = read_csv(tmp_path / "a" / "truth" / "exterior.csv")
    E = np.array([float(r["X"]) for r in ext])
    N = np.array([float(r["Y"]) for r in ext])
    assert np.all(np.abs(E + 743000) < 3000)
    assert np.all(np.abs(N + 1043000) < 3000)
    _, obs = read_csv(tmp_path / "a" / "observations.csv")
    assert {float(o["sigma_px"]) for o in obs} == {0.1}  # the floor for a noise-free block


def test_bad_options_are_named(tmp_path: Path) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(FileExistsError, match="out_dir"):
        write_block(tmp_path / "full", scan_px=300)
    with pytest.raises(ShapeMismatch, match="camera"):
        write_block(tmp_path / "a", camera="lidar")
    with pytest.raises(ShapeMismatch, match="scan_px"):
        write_block(tmp_path / "a", scan_px=50)
    with pytest.raises(ShapeMismatch, match="centre"):
        write_block(tmp_path / "a", crs="EPSG:32633")
    with pytest.raises(TypeError, match="colour"):
        write_block(tmp_path / "a", colour=True)
    assert not (tmp_path / "a").exists()  # nothing written on bad options

    def interrupt(done: int, total: int, name: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_block(tmp_path / "b", scan_px=300, images_per_strip=2, progress=interrupt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]  # no partial folder left


def test_cli_synth(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "blk"
    args = ["synth", str(out), "--camera", "digital", "--images-per-strip", "2"]
    result = runner.invoke(app, [*args, "--scan-px", "300", "--seed", "5", "--wrong-control", "1"])
    assert result.exit_code == 0, result.output
    assert "[4/4]" in result.stdout
    assert "GSD" in result.stdout
    assert len(list((out / "images").iterdir())) == 4
    info = json.loads((out / "truth" / "block.json").read_text())
    assert info["camera"] == "digital"
    assert len(info["wrong_control"]) == 1
    again = runner.invoke(app, [*args, "--scan-px", "300"])
    assert again.exit_code == 1
    assert "not an empty folder" in again.stderr


def test_cli_synth_strip_end_flags(tmp_path: Path) -> None:
    """``--strip-end-images 3 --strip-end-overlap 0.42``: the weak strip end of
    SynthOptions (the same flight as plan_block's); a layout it cannot have is named."""
    runner = CliRunner()
    out = tmp_path / "blk"
    args = ["synth", str(out), "--camera", "digital", "--images-per-strip", "6", "--scan-px"]
    extra = ["--strip-end-images", "3", "--strip-end-overlap", "0.42", "--control", "8"]
    result = runner.invoke(app, [*args, "300", "--seed", "1", *extra])
    assert result.exit_code == 0, result.output
    assert len(list((out / "images").iterdir())) == 8
    info = json.loads((out / "truth" / "block.json").read_text())
    assert [i["strip"] for i in info["images"]] == [0] * 6 + [1] * 2
    plan = plan_block(
        SynthOptions(
            camera="digital",
            images_per_strip=6,
            scan_px=300,
            seed=1,
            strip_end_images=3,
            strip_end_overlap=0.42,
            control=8,
        )
    )
    centres, _ = plan.exterior_crs()
    rows = list(csv.DictReader((out / "truth" / "exterior.csv").read_text().splitlines()))
    assert [r["image"] for r in rows] == list(plan.image_names)
    got = np.array([[float(r[c]) for c in "XYZ"] for r in rows])
    np.testing.assert_allclose(got, centres, atol=1e-3)
    step = np.hypot(*np.diff(got[:6, :2], axis=0).T)  # along strip 0
    # the gap: 42 % forward overlap across it instead of 60 %
    assert step[2] / step[1] == pytest.approx((1 - 0.42) / 0.4, rel=0.05)
    # --strip-end-control: control points seen only by the strip end's images
    sep = tmp_path / "sep"
    flags = ["--strip-end-overlap", "0.02", "--strip-end-control", "3"]
    extra = ["--strip-end-images", "3", *flags, "--control", "8"]
    sep_args = ["synth", str(sep), "--camera", "digital", "--images-per-strip", "6"]
    result = runner.invoke(app, [*sep_args, "--scan-px", "300", "--seed", "1", *extra])
    assert result.exit_code == 0, result.output
    end = {r["image"] for r in rows[:3]}
    seen: dict[str, set[str]] = {}
    for r in csv.DictReader((sep / "observations.csv").read_text().splitlines()):
        seen.setdefault(r["point"], set()).add(r["image"])
    points = list(csv.DictReader((sep / "points.csv").read_text().splitlines()))
    only_end = [
        p["name"]
        for p in points
        if p["role"] == "control" and seen.get(p["name"], set()) and seen[p["name"]] <= end
    ]
    assert len(only_end) >= 3, (only_end, seen)
    bad = runner.invoke(app, ["synth", str(tmp_path / "bad"), "--strip-end-images", "2"])
    assert bad.exit_code == 1
    assert "strip_end_images" in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_handheld_control_mislabelled_measurement_and_a_line(tmp_path: Path) -> None:
    """``--control-sigma-m 2 --control-components xy,xy,xyz --mislabelled 1 --control line``:
    the given coordinates are off by about their stated 2 m, "xy" points have no Z, the
    mislabelled measurement is the projection of the other point, and the line layout is
    nearly collinear."""
    runner = CliRunner()
    out = tmp_path / "blk"
    args = ["synth", str(out), "--camera", "digital", "--images-per-strip", "3", "--scan-px"]
    extra = ["--control-sigma-m", "2", "--control-components", "xy,xy,xyz", "--mislabelled", "1"]
    result = runner.invoke(app, [*args, "300", "--seed", "8", *extra])
    assert result.exit_code == 0, result.output
    block = read_block(out)
    rows = (out / "truth" / "points.csv").read_text().splitlines()
    truth = {r["name"]: r for r in csv.DictReader(rows)}
    ctl = [p for p in block.points if p.role == "control"]
    assert [p.components for p in ctl[:3]] == ["xy", "xy", "xyz"]
    assert all(p.Z is None for p in ctl if p.components == "xy")
    assert all(p.sigma_xy_m == 2.0 for p in ctl)
    d = np.array([[p.X - float(truth[p.name]["X"]), p.Y - float(truth[p.name]["Y"])] for p in ctl])
    assert 0.5 < float(np.sqrt(np.mean(d**2))) < 4.0  # about 2 m
    (bad,) = json.loads((out / "truth" / "block.json").read_text())["mislabelled"]
    listed = [o for o in block.observations if o.image == bad["image"]]
    assert bad["listed_as"] in {o.point for o in listed}
    assert bad["actually"] not in {o.point for o in listed}
    line = tmp_path / "line"
    result = runner.invoke(app, ["synth", str(line), "--camera", "digital", "--scan-px", "300",
                                 "--control", "line"])  # fmt: skip
    assert result.exit_code == 0, result.output
    xy = np.array([[p.X, p.Y] for p in read_block(line).points if p.role == "control"])
    sv = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
    assert sv[1] / sv[0] < 0.05


def test_bad_control_options_are_named() -> None:
    with pytest.raises(ShapeMismatch, match="control_components"):
        SynthOptions(control_components="xz")
    with pytest.raises(ShapeMismatch, match="control_sigma_m"):
        SynthOptions(control_sigma_m=0.0)
    with pytest.raises(ShapeMismatch, match="mislabelled"):
        SynthOptions(mislabelled=-1)


def test_consumer_narrow_and_weak_strip_end_options(tmp_path: Path) -> None:
    """camera="consumer" writes what EXIF gives (approximate, no distortion) and keeps the
    truth in block.json; "narrow" has base/height 0.19; a strip end is joined by one pair."""
    out = tmp_path / "consumer"
    write_block(out, seed=2, strips=1, images_per_strip=2, camera="consumer", scan_px=400)
    given = CameraCalibration.from_dict(json.loads((out / "camera.json").read_text()))
    true = CameraCalibration.from_dict(
        json.loads((out / "truth" / "block.json").read_text())["true_camera"]
    )
    assert given.is_approximate
    assert not true.is_approximate
    assert given.radial_distortion is None
    assert given.principal_point_mm == (0.0, 0.0)
    assert given.sensor_px == true.sensor_px == (400, 300)
    assert given.focal_mm / true.focal_mm == pytest.approx(5.5 / 5.56)
    # 44 px of barrel distortion at the corner of the full 4000 px frame (4.4 at 400 px)
    dist = distortion_from_calibration(calibration=true, interpolation=None)
    corner = np.array([3.2, 2.4])
    shift = np.hypot(
        *(corner - dist.to_ideal(corner - true.principal_point_mm) - true.principal_point_mm)
    ) / (true.pixel_size_um / 1000)
    assert 4.0 < shift < 5.0
    narrow = plan_block(SynthOptions(camera="narrow", scan_px=600, strips=2, images_per_strip=3))
    assert narrow.block.base_m / narrow.block.flying_height_m == pytest.approx(0.192, abs=0.005)
    weak = plan_block(
        SynthOptions(
            camera="digital",
            scan_px=600,
            strips=2,
            images_per_strip=6,
            strip_end_images=3,
            strip_end_overlap=0.42,
            control=8,
        )
    )
    x = np.asarray(weak.block.true_position)[:, 0]
    strip = np.asarray(weak.block.strip)
    assert len(x) == 8
    assert list(np.bincount(strip)) == [6, 2]
    footprint = weak.block.base_m / 0.4
    assert (x[3] - x[2]) / footprint == pytest.approx(1 - 0.42, abs=0.02)
    # no other strip next to the strip end: strip 1 starts one base after its joining image
    assert x[strip == 1].min() > x[3] + 0.5 * weak.block.base_m
    with pytest.raises(ShapeMismatch, match="strip_end_images"):
        plan_block(SynthOptions(camera="digital", strip_end_images=2))


def test_fiducial_mark_options() -> None:
    """Other fiducial marks: the plan's film frame carries the shape, size and polarity; the
    default stays the 1.2 mm dark dot (larger on coarse scans); bad values are named."""
    plan = plan_block(
        SynthOptions(
            **FILM,  # type: ignore[arg-type]
            fiducial_shape="cross_ring",
            fiducial_size_mm=3.5,
            fiducial_polarity="bright",
        )
    )
    assert plan.film is not None
    assert plan.film.mark == FiducialMark(kind="cross_ring", diameter_mm=3.5)
    assert plan.film.polarity == "bright"
    default = plan_block(SynthOptions(**FILM))  # type: ignore[arg-type]
    assert default.film is not None
    assert default.film.mark.kind == "dot"
    assert default.film.mark.diameter_mm == pytest.approx(max(1.2, 6 * 240 / 600), abs=1e-3)
    assert default.film.polarity == "dark"
    with pytest.raises(ShapeMismatch, match="fiducial_shape"):
        SynthOptions(fiducial_shape="star")
    with pytest.raises(ShapeMismatch, match="fiducial_size_mm"):
        SynthOptions(fiducial_size_mm=0.0)
    with pytest.raises(ShapeMismatch, match="fiducial_polarity"):
        SynthOptions(fiducial_polarity="grey")  # type: ignore[arg-type]


def test_session_synth_cache_tables_and_shared_images(tmp_path: Path) -> None:
    """tests/synth_cache.py: a block is written once per options; its tables without the
    rendering are the rendered block's; the measurement noise and the control options
    (wrong control, mislabelled) leave the images as they are (test_variance_pipeline and
    test_real_blocks share images and SfM models on that)."""
    from tests.synth_cache import SynthCache

    cache = SynthCache(tmp_path / "cache")
    opts: dict[str, Any] = {"camera": "digital", "strips": 2, "images_per_strip": 3}
    opts |= {"scan_px": 300, "seed": 4}
    a = cache.block(**opts)
    assert cache.block(**opts) == a
    assert len(cache.made) == 1
    t = cache.tables(**opts)
    for name in ("points.csv", "observations.csv", "truth/exterior.csv", "truth/points.csv"):
        assert (t / name).read_bytes() == (a / name).read_bytes(), name
    blank = cv2.imread(str(t / "images" / "S00_000.jpg"), cv2.IMREAD_GRAYSCALE)
    assert blank.shape == (200, 300)
    assert blank.max() < 10  # not rendered (JPEG ringing aside)
    images = {p.name: p.read_bytes() for p in (a / "images").iterdir()}
    for other in ({"noise_px": 0.2}, {"wrong_control": 1}, {"mislabelled": 1}):
        b = cache.block(**opts, **other)
        assert {p.name: p.read_bytes() for p in (b / "images").iterdir()} == images, other
    assert len(cache.made) == 5
