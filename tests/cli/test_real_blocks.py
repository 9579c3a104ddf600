"""Issue 10's "What it must show", through the REST API: small synthetic blocks made by
``aerotri synth`` for each case (fiducial marks other than the default, a control point a few
GSD off with a centimetre sigma, a mislabelled control measurement, a camera from EXIF without a
protocol, control nearly on a line with unknown heights) are pushed through a real
``aerotri serve`` (one worker, a temporary data folder) with :func:`cli.submit.upload_block`,
and everything asserted comes from the results endpoints: every image oriented or named, the
wrong measurement or point named, the check points at the level of a clean block, the
estimated control measurement sigma near the rendered noise, and the reported exterior
orientation sigmas honest against truth/exterior.csv.

One server serves the module; each block is small (2 x 3 or 2 x 4 images, 700-800 px). The
wrong-control and the mislabelled blocks have the same images (seed 22): the server's stage
cache gives the second its features, matches and SfM model.

Also: a strip end joined to the block by one pair only (``--strip-end-images``), and a
narrow-angle camera (``--camera narrow``)."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from cli.submit import Client, upload_block
from tests.cli.test_serve import Server, _rows, _wait, _worker_pids, create_key

pytestmark = pytest.mark.slow

GROUPS = {"position": ("X", "Y", "Z"), "attitude": ("omega", "phi", "kappa")}


def synth(out: Path, *args: str) -> dict[str, Any]:
    """Make a block with the ``aerotri synth`` command; its truth/block.json."""
    r = CliRunner().invoke(app, ["synth", str(out), *args])
    assert r.exit_code == 0, r.output
    return dict(json.loads((out / "truth" / "block.json").read_text()))


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Client]:
    root = tmp_path_factory.mktemp("real-blocks")
    key = create_key(root / "data")
    server = Server(root / "data", root / "serve.log", {})
    server.start()
    client = Client(server.url, key)
    t0 = time.monotonic()
    try:
        yield client
    finally:
        print(f"\nreal blocks: {time.monotonic() - t0:.1f} s with the server up")
        client.http.close()
        if server.proc and server.proc.poll() is None:
            server.proc.terminate()
            server.proc.wait(30)
        for pid in _worker_pids(root / "data"):
            os.kill(pid, signal.SIGKILL)


def run(c: Client, pid: str, timeout: float = 240) -> dict[str, Any]:
    job = c.call("POST", f"/v1/projects/{pid}/jobs")
    return _wait(
        c, job["id"], lambda j: j["status"] in ("succeeded", "failed", "canceled"), timeout
    )


def results(
    c: Client, job: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    jid = job["id"]
    if job["status"] != "succeeded":
        rep = c.call("GET", f"/v1/jobs/{jid}/results/report", expect=(200, 409))
        raise AssertionError(f"job {job['status']}: {job['error']}; warnings {rep.get('warnings')}")
    eo = c.call("GET", f"/v1/jobs/{jid}/results/exterior-orientation")
    pts = c.call("GET", f"/v1/jobs/{jid}/results/points")
    rep = c.call("GET", f"/v1/jobs/{jid}/results/report")
    return eo, pts, rep


def eo_errors(block: Path, eo: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """Per element: error against truth/exterior.csv and the reported sigma, over images."""
    assert eo["angle_unit"] == "deg"
    truth = {r["image"]: r for r in _rows((block / "truth" / "exterior.csv").read_text())}
    out: dict[str, dict[str, np.ndarray]] = {}
    for k in ("X", "Y", "Z", "omega", "phi", "kappa"):
        err = np.array([e[k] - float(truth[e["image"]][k]) for e in eo["items"]])
        if k in ("omega", "phi", "kappa"):
            err = (err + 180.0) % 360.0 - 180.0
        out[k] = {"error": err, "sigma": np.array([e["sigma"][k] for e in eo["items"]])}
    return out


def honesty(name: str, block: Path, eo: dict[str, Any]) -> dict[str, float]:
    """RMS over images and elements of error / reported sigma, per group (printed)."""
    e = eo_errors(block, eo)
    out = {
        g: float(np.sqrt(np.mean([(e[k]["error"] / e[k]["sigma"]) ** 2 for k in ks])))
        for g, ks in GROUPS.items()
    }
    rms = {k: float(np.sqrt(np.mean(v["error"] ** 2))) for k, v in e.items()}
    sig = {k: float(np.sqrt(np.mean(v["sigma"] ** 2))) for k, v in e.items()}
    print(
        f"\n{name}: RMS(error/sigma) position {out['position']:.2f}, attitude "
        f"{out['attitude']:.2f}; RMS error (RMS sigma) m, deg: "
        + ", ".join(f"{k} {rms[k]:.4g} ({sig[k]:.3g})" for k in e)
    )
    return out


def centre_error(block: Path, eo: dict[str, Any]) -> np.ndarray:
    e = eo_errors(block, eo)
    return np.sqrt(e["X"]["error"] ** 2 + e["Y"]["error"] ** 2 + e["Z"]["error"] ** 2)


def check_variance_components(rep: dict[str, Any], truth: dict[str, Any]) -> None:
    """With every group's variance component applied sigma0 is 1 by construction and tests
    nothing; the estimate that the truth can check is the control measurements' sigma against
    the noise the renderer put on them (tests/workers/test_pipeline._assert_precision_honest)."""
    groups = {c["group"]: c for c in rep["variance_components"]}
    print(
        "variance components: "
        + ", ".join(
            f"{g} {c['sigma']:.3g} {c['unit']} ({'applied' if c['applied'] else 'not applied'})"
            for g, c in groups.items()
            if c["sigma"] is not None
        )
    )
    noise = float(truth["noise"]["observation_px"])
    cm = groups["control_measurements"]
    if cm["applied"]:
        assert 0.6 * noise < cm["sigma"] < 1.8 * noise, (cm, noise)
    if not all(c["applied"] for c in groups.values()):
        assert 0.8 <= rep["sigma0"] <= 1.25, rep["sigma0"]


def check_accuracy(pts: dict[str, Any], gsd: float, plan: float = 1.0, height: float = 1.5) -> None:
    check = pts["summary"]["check"]
    assert check["count"] >= 4, check
    assert max(check["rmse_X"], check["rmse_Y"]) <= plan * gsd, (check, gsd)
    assert check["rmse_Z"] <= height * gsd, (check, gsd)


# The loose band of RMS(error / reported sigma) per group that cases 1-3 are asserted in. The
# issue's goal 0.7-1.4 is for the ratio pooled over many blocks: on one block of 6-8 images the
# errors share the block's datum (a few effective samples), and one block's ratio is a draw of
# a wide distribution. Measured here (position, attitude): film cross_ring 0.60, 0.72; wrong
# control 1.85, 1.85 (without the point 1.89, 1.88; corrected 1.26, 1.35); mislabelled 1.17,
# 1.33. bench/honesty.py (the pipeline on seeds 100-114, no REST): one block's ratio 0.23-1.9,
# pooled within the goal: film 2x3 (15 seeds) 0.94, 1.12; digital 2x4 (15 seeds) 0.81, 1.00;
# digital with a control point 4 m off (5 seeds) 0.73, 0.98 (per element: Z lowest, 0.76-0.80;
# kappa highest, 1.34 digital, 1.47 film).
HONEST = (0.4, 2.0)


def test_film_with_bright_cross_ring_marks(api: Client, tmp_path: Path) -> None:
    block = tmp_path / "film"
    truth = synth(
        block,
        "--camera", "film", "--strips", "2", "--images-per-strip", "3", "--scan-px", "800",
        "--seed", "21", "--fiducial-shape", "cross_ring", "--fiducial-size-mm", "3",
        "--fiducial-polarity", "bright",
    )  # fmt: skip
    pid, ids = upload_block(api, block, "film cross_ring 3 mm bright")
    t0 = time.monotonic()
    eo, pts, rep = results(api, run(api, pid))
    print(f"\nfilm cross_ring: {time.monotonic() - t0:.1f} s, check {pts['summary']['check']}")
    assert len(eo["items"]) == len(ids) == 6
    assert rep["oriented_images"] == 6
    for name, io in rep["interior_orientation"].items():  # every mark found
        assert io["rms_px"] is not None, (name, io)
        assert io["rms_px"] < 0.5, (name, io)
    check_accuracy(pts, truth["gsd_m"])
    check_variance_components(rep, truth)
    h = honesty("film cross_ring", block, eo)
    assert all(HONEST[0] <= v <= HONEST[1] for v in h.values()), h


def test_control_point_off_by_three_gsd_with_a_centimetre_sigma(
    api: Client, tmp_path: Path
) -> None:
    """The wrong point is named and not used as control; the block's projection centres are
    as good as those of the same job re-run with the point corrected through the API (a
    control change: features, matches and the SfM model come from the stage cache)."""
    block = tmp_path / "wrong"
    truth = synth(
        block,
        "--camera", "digital", "--strips", "2", "--images-per-strip", "4", "--scan-px", "800",
        "--seed", "22", "--wrong-control", "1", "--wrong-control-m", "4",
    )  # fmt: skip
    gsd = truth["gsd_m"]
    (wrong,) = truth["wrong_control"]
    off = float(np.linalg.norm(wrong["given_minus_true_m"]))
    assert 2.5 * gsd < off < 5 * gsd, (off, gsd)
    pid, ids = upload_block(api, block, "digital, one control point 3 GSD off")
    t0 = time.monotonic()
    eo, pts, rep = results(api, run(api, pid))
    first_s = time.monotonic() - t0
    assert len(eo["items"]) == len(ids) == 8
    name = wrong["name"]
    named = [w for w in rep["warnings"] if f"'{name}'" in w]
    tests = {t["point"]: t for t in rep["control_point_tests"]}
    print(
        f"\nwrong control {name} ({off:.2f} m, GSD {gsd:.2f} m): warnings {named}; "
        f"test {tests.get(name)}"
    )
    assert named or tests.get(name, {}).get("failed"), rep["warnings"]
    (p,) = [p for p in pts["items"] if p["name"] == name]
    # Turned into a tie point, or (when some of its components pass on their own) only its
    # failing components left out.
    partly = [w for w in named if "left out (each failing on its own)" in w]
    assert p["used_as_control"] is bool(partly), (p, named)
    others = [t for n, t in tests.items() if n != name]
    assert not any(t["failed"] for t in others), others
    check_accuracy(pts, gsd)
    check_variance_components(rep, truth)
    h = honesty("wrong control", block, eo)
    assert all(HONEST[0] <= v <= HONEST[1] for v in h.values()), h

    # The same block re-run (from the stage cache) through two control changes: the point as a
    # check point (the block without it: what the geometry allows once it is left out), and
    # the point corrected (its given coordinates minus the offset: the block without the error).
    given = {r["name"]: r for r in _rows((block / "points.csv").read_text())}[name]
    row: dict[str, Any] = {
        k: (v if k in ("name", "role", "components") else float(v))
        for k, v in given.items()
        if v != ""
    }
    for a, k in enumerate("XYZ"):
        row[k] -= wrong["given_minus_true_m"][a]
    rms: dict[str, float] = {"wrong": float(np.sqrt(np.mean(centre_error(block, eo) ** 2)))}
    seconds = {"wrong": first_s}
    for case, role in (("without", "check"), ("corrected", "control")):
        api.call("POST", f"/v1/projects/{pid}/points", json={"items": [{**row, "role": role}]})
        t0 = time.monotonic()
        eo2, pts2, _ = results(api, run(api, pid))
        seconds[case] = time.monotonic() - t0
        rms[case] = float(np.sqrt(np.mean(centre_error(block, eo2) ** 2)))
        honesty(f"wrong control, {case}", block, eo2)
        (p2,) = [p for p in pts2["items"] if p["name"] == name]
        assert p2["used_as_control"] is (role == "control"), p2
    print(
        "centres RMS (GSD): "
        + ", ".join(f"{k} {v / gsd:.3f} ({seconds[k]:.1f} s)" for k, v in rms.items())
        + f"; wrong/without {rms['wrong'] / rms['without']:.2f}, "
        f"wrong/corrected {rms['wrong'] / rms['corrected']:.2f}"
    )
    assert seconds["corrected"] < 0.5 * seconds["wrong"]  # a control change re-runs little
    assert rms["wrong"] <= 1.3 * rms["without"] + 0.05 * gsd, rms


def test_mislabelled_measurement_is_named(api: Client, tmp_path: Path) -> None:
    # The images of the wrong-control block (seed 22: the control options do not change them),
    # so that the first job takes its features, matches and SfM model from the stage cache.
    block = tmp_path / "mislabelled"
    truth = synth(
        block,
        "--camera", "digital", "--strips", "2", "--images-per-strip", "4", "--scan-px", "800",
        "--seed", "22", "--mislabelled", "1",
    )  # fmt: skip
    (bad,) = truth["mislabelled"]
    pid, ids = upload_block(api, block, "digital, a mislabelled measurement")
    eo, pts, rep = results(api, run(api, pid))
    assert len(eo["items"]) == len(ids) == 8
    named = [
        w for w in rep["warnings"] if f"'{bad['listed_as']}'" in w and f"'{bad['image']}'" in w
    ]
    print(f"\nmislabelled {bad}: {named}; check {pts['summary']['check']}")
    assert named, rep["warnings"]
    check_accuracy(pts, truth["gsd_m"])
    check_variance_components(rep, truth)
    h = honesty("mislabelled", block, eo)
    assert all(HONEST[0] <= v <= HONEST[1] for v in h.values()), h

    # As clean: the same job re-run (from the stage cache) with the measurement deleted.
    obs: list[dict[str, Any]] = []
    cursor: str | None = None
    while True:
        page = api.call(
            "GET",
            f"/v1/projects/{pid}/observations",
            params={"limit": 100, **({"cursor": cursor} if cursor else {})},
        )
        obs += page["items"]
        cursor = page["next_cursor"]
        if not cursor:
            break
    (o,) = [o for o in obs if o["image"] == bad["image"] and o["point"] == bad["listed_as"]]
    api.call("DELETE", f"/v1/projects/{pid}/observations/{o['id']}", expect=(204,))
    eo2, pts2, _ = results(api, run(api, pid))
    gsd = truth["gsd_m"]
    c1, c2 = pts["summary"]["check"], pts2["summary"]["check"]
    r1, r2 = (float(np.sqrt(np.mean(centre_error(block, e) ** 2))) for e in (eo, eo2))
    print(
        f"mislabelled: check RMSE X Y Z {c1['rmse_X']:.3f} {c1['rmse_Y']:.3f} {c1['rmse_Z']:.3f}"
        f" m, clean {c2['rmse_X']:.3f} {c2['rmse_Y']:.3f} {c2['rmse_Z']:.3f} m; centres RMS "
        f"{r1 / gsd:.3f} GSD, clean {r2 / gsd:.3f} GSD"
    )
    for k in ("rmse_X", "rmse_Y", "rmse_Z"):
        assert c1[k] <= 1.3 * c2[k] + 0.05 * gsd, (k, c1, c2)
    assert r1 <= 1.3 * r2 + 0.05 * gsd, (r1, r2)


@pytest.mark.parametrize("camera", ["digital", "consumer"])
def test_camera_from_exif_without_a_protocol(api: Client, tmp_path: Path, camera: str) -> None:
    block = tmp_path / camera
    truth = synth(
        block,
        "--camera", camera, "--no-protocol", "--strips", "2", "--images-per-strip", "3",
        "--scan-px", "800", "--seed", "24",
    )  # fmt: skip
    assert not list(block.glob("camera*"))
    assert not (block / "cameras").exists()
    pid, ids = upload_block(api, block, f"{camera} from EXIF")
    cams = api.call("GET", f"/v1/projects/{pid}/cameras")["items"]
    print(f"\n{camera} from EXIF: {cams}")
    assert len(cams) == 1
    assert cams[0]["approximate"], cams[0]  # what came from EXIF is marked approximate
    true_f = json.loads((block / "truth" / "camera.json").read_text())["focal_mm"]
    assert cams[0]["calibration"]["focal_mm"] == pytest.approx(true_f, rel=0.05)
    images = api.call("GET", f"/v1/projects/{pid}/images")["items"]
    assert {im["camera_id"] for im in images} == {cams[0]["id"]}
    eo, pts, rep = results(api, run(api, pid))
    print(
        f"check {pts['summary']['check']}, sigma0 {rep['sigma0']:.3f}, warnings {rep['warnings']}"
    )
    assert len(eo["items"]) == len(ids) == 6
    check_accuracy(pts, truth["gsd_m"], plan=1.5, height=2.5)
    honesty(f"{camera} from EXIF", block, eo)  # printed, not asserted


@pytest.mark.parametrize("components", ["xy", "xyz"])
def test_control_nearly_on_a_line(api: Client, tmp_path: Path, components: str) -> None:
    """Handheld-GPS control (2 m) nearly on a line: with unknown heights the job is refused at
    its submission (the datum rule, service/datum.py, as at ingest and in absolute), saying
    which control is missing; with heights the job succeeds, names the rotation about the line
    as weak with its sigma, and reports attitude sigmas about the line of that size, honest
    against the truth."""
    block = tmp_path / "line"
    synth(
        block,
        "--camera", "digital", "--strips", "2", "--images-per-strip", "3", "--scan-px", "800",
        "--seed", "26", "--control", "line", "--control-components", components,
        "--control-sigma-m", "2",
    )  # fmt: skip
    pid, _ = upload_block(api, block, f"control on a line, {components}")
    if components == "xy":
        refused = api.http.post(f"/v1/projects/{pid}/jobs")
        assert refused.status_code == 422, refused.text
        problem = refused.json()
        assert refused.headers["content-type"].startswith("application/problem+json")
        assert "no control point has a height" in problem["detail"], problem
        assert "give the heights of at least 3 points" in problem["detail"], problem
        assert api.call("GET", f"/v1/projects/{pid}/jobs")["items"] == []  # nothing queued
        return
    t0 = time.monotonic()
    job = run(api, pid)
    seconds = time.monotonic() - t0
    rep = api.call("GET", f"/v1/jobs/{job['id']}/results/report", expect=(200, 409))
    print(
        f"\ncontrol on a line ({components}): {job['status']} in {seconds:.1f} s, "
        f"{job['error']}; warnings {rep.get('warnings')}"
    )
    # The job succeeds (the adjustment once stopped as "crawling" along the weak rotation)
    # and names the weak rotation with its sigma in the warnings.
    assert job["status"] == "succeeded", (job["error"], rep.get("warnings"))
    weak = [
        w for w in rep["warnings"] if w.startswith("weak datum") and "rotation about the line" in w
    ]
    assert weak, rep["warnings"]
    m = re.search(r"azimuth ([-\d.]+) deg.*standard deviation of ([\d.]+) deg", weak[0])
    assert m, weak[0]
    azimuth, warned_sigma = float(m[1]), float(m[2])
    # The adjustment's reported attitude sigmas about the line are large (degrees, as the
    # warning's, not the millidegrees of a block with control spread over it) and honest: the
    # block's error about the line is one draw of its datum, within 3 of its sigmas. About
    # the line: omega about grid east, phi about grid north; the line at ``azimuth`` from
    # north has the direction (sin, cos) in (east, north).
    eo = api.call("GET", f"/v1/jobs/{job['id']}/results/exterior-orientation")
    e = eo_errors(block, eo)
    a = np.radians(azimuth)
    err = np.sin(a) * e["omega"]["error"] + np.cos(a) * e["phi"]["error"]
    sig = np.hypot(np.sin(a) * e["omega"]["sigma"], np.cos(a) * e["phi"]["sigma"])
    z = float(np.sqrt(np.mean((err / sig) ** 2)))
    print(
        f"about the line (azimuth {azimuth:.1f} deg): warned sigma {warned_sigma:.2f} deg, "
        f"reported RMS sigma {np.sqrt(np.mean(sig**2)):.2f} deg, RMS error "
        f"{np.sqrt(np.mean(err**2)):.3f} deg, RMS(error/sigma) {z:.2f}"
    )
    assert np.all(sig > 0.25 * warned_sigma), (sig, warned_sigma)
    assert np.all(sig < 4.0 * warned_sigma), (sig, warned_sigma)
    assert z < 3.0, (err, sig)


def test_strip_end_joined_by_one_pair(api: Client, tmp_path: Path) -> None:
    """Three images at a strip end joined to the block by one pair (a gap in the flight: 42 %
    forward overlap instead of 60 %, no other strip there; test_pipeline's weak strip end):
    every image oriented or named in the warnings with the reason; the check points at the
    level of the other cases."""
    block = tmp_path / "strip_end"
    truth = synth(
        block,
        "--camera", "digital", "--strips", "2", "--images-per-strip", "6", "--scan-px", "800",
        "--seed", "1", "--strip-end-images", "3", "--strip-end-overlap", "0.42",
        "--control", "8",
    )  # fmt: skip
    pid, ids = upload_block(api, block, "digital, a strip end joined by one pair")
    eo, pts, rep = results(api, run(api, pid))
    names = {p.name for p in (block / "images").iterdir()}
    assert len(names) == len(ids) == 8
    oriented = {e["image"] for e in eo["items"]}
    missing = names - oriented
    print(
        f"\nstrip end: {len(oriented)} of {len(names)} images oriented; check "
        f"{pts['summary']['check']}; warnings {rep['warnings']}"
    )
    assert rep["oriented_images"] == len(oriented)
    for n in sorted(missing):
        why = [w for w in rep["warnings"] if f"'{n}'" in w and "not oriented" in w]
        assert why, (n, rep["warnings"])
    assert len(missing) <= 3  # at most the strip end
    check_accuracy(pts, truth["gsd_m"])
    check_variance_components(rep, truth)


def test_narrow_angle_camera(api: Client, tmp_path: Path) -> None:
    """A calibrated 100 mm lens on a 48 x 36 mm sensor (base/height 0.19): every image
    oriented, the check points at the GSD level; the honesty of the reported exterior
    orientation sigmas printed. In height the GSD level of a normal-angle block (1.5 GSD at
    base/height 0.4) scales with height/base (the normal case of a stereo pair: sigma_Z =
    (H / B) * (H / c) * sigma_x', sigma_X = (H / c) * sigma_x'): 1.5 * 0.4 / 0.19 = 3.2 GSD,
    asserted 3 GSD (measured 2.0 GSD on this 2 x 3 block at 800 px, 0.37 GSD in plan)."""
    block = tmp_path / "narrow"
    truth = synth(
        block,
        "--camera", "narrow", "--strips", "2", "--images-per-strip", "3", "--scan-px", "800",
        "--seed", "27",
    )  # fmt: skip
    pid, ids = upload_block(api, block, "narrow-angle digital camera")
    eo, pts, rep = results(api, run(api, pid))
    print(
        f"\nnarrow: check {pts['summary']['check']}, sigma0 {rep['sigma0']:.3f}, GSD "
        f"{truth['gsd_m']:.3f} m, warnings {rep['warnings']}"
    )
    assert len(eo["items"]) == len(ids) == 6
    assert rep["oriented_images"] == 6
    honesty("narrow", block, eo)  # printed, not asserted
    check_accuracy(pts, truth["gsd_m"], height=3.0)
