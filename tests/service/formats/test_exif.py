"""service.formats.exif: camera tags from JPEG/TIFF/PNG metadata and the camera they give.

Test images are written by Pillow's own encoders (``Image.save(exif=...)``), not by the code
under test; the expected pixel pitches are the closed forms of the module text (unit / focal
plane resolution; sensor width / image width; 43.27 mm f / f35 / image diagonal).
"""

from __future__ import annotations

import io
import math
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from service.formats.exif import (
    EXIF_APPROXIMATE,
    ExifCamera,
    ExifError,
    camera_body_defaults,
    camera_from_exif,
    exif_bytes,
    exif_identity,
    identity_of_calibration,
    read_exif,
    sensor_width_mm,
    with_exif,
)
from service.photogrammetry.calibration import CameraCalibration

W, H = 96, 64


def pil_image(
    fmt: str,
    exif: dict[int, Any] | None,
    sub: dict[int, Any] | None,
    size: tuple[int, int] = (W, H),
) -> bytes:
    """An image of ``size`` encoded by Pillow with IFD0 tags ``exif`` and Exif-IFD tags
    ``sub``."""
    rng = np.random.default_rng(3)
    img = Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    ex = Image.Exif()
    for k, v in (exif or {}).items():
        ex[k] = v
    if sub:
        ifd = ex.get_ifd(0x8769)
        ifd.update(sub)
    buf = io.BytesIO()
    if exif is None and sub is None:
        img.save(buf, fmt)
    else:
        img.save(buf, fmt, exif=ex)
    return buf.getvalue()


def tags(
    make: str | None = "DJI", model: str | None = "FC6310", **sub: Any
) -> tuple[dict[int, Any], dict[int, Any]]:
    names = {
        "focal": 0x920A,
        "f35": 0xA405,
        "fpx": 0xA20E,
        "fpy": 0xA20F,
        "unit": 0xA210,
        "px": 0xA002,
        "py": 0xA003,
        "serial": 0xA431,
        "lens": 0xA434,
    }
    ifd0 = {k: v for k, v in ((0x010F, make), (0x0110, model)) if v is not None}
    return ifd0, {names[k]: v for k, v in sub.items()}


def exif_of(data: bytes) -> ExifCamera:
    return read_exif(io.BytesIO(data))


@pytest.mark.parametrize(("unit", "mm_per_unit"), [(2, 25.4), (3, 10.0), (4, 1.0), (None, 25.4)])
def test_focal_plane_resolution_in_each_unit(unit: int | None, mm_per_unit: float) -> None:
    width_mm = 13.2
    res = W / (width_mm / mm_per_unit)  # pixels per unit for the stored image
    sub = {"focal": IFDRational(88, 10), "fpx": res, "fpy": res, "px": W, "py": H}
    if unit is not None:
        sub["unit"] = unit
    data = pil_image("JPEG", *tags("Acme", "Q1", **sub))
    e = exif_of(data)
    assert (e.make, e.model, e.focal_plane_unit) == ("Acme", "Q1", unit)
    r = camera_from_exif(e, image="a.jpg", size=(W, H))
    cal = r.calibration
    assert r.pitch_source == "focal_plane"
    assert_allclose(cal.pixel_size_um, width_mm / W * 1000, rtol=1e-6)
    assert cal.kind == "digital"
    assert cal.focal_mm == pytest.approx(8.8)
    assert cal.sensor_px == (W, H)
    assert cal.principal_point_mm == (0.0, 0.0)
    assert cal.radial_distortion is None
    assert cal.decentring is None
    assert cal.approximate == tuple(sorted(EXIF_APPROXIMATE))
    assert {"principal_point_mm", "radial_distortion", "decentring"} <= set(cal.approximate)


def test_tags_of_a_resized_image_scale_with_pixel_x_dimension() -> None:
    # written by the camera for 2 W px (PixelXDimension), the file was then halved
    res = 2 * W / 0.6  # px per cm: a 6 mm sensor of 2 W px
    data = pil_image(
        "JPEG", *tags("Acme", "Q2", focal=4.0, fpx=res, fpy=res, unit=3, px=2 * W, py=2 * H)
    )
    cal = camera_from_exif(exif_of(data), image="a.jpg", size=(W, H)).calibration
    assert_allclose(cal.pixel_size_um, 6.0 / W * 1000, rtol=1e-6)


def test_full_sensor_tags_on_a_smaller_image_fall_back_to_the_table() -> None:
    # DJI FC6310 (13.2 mm) writes the tags for its 5472 px sensor; the file holds W px
    res = 5472 / (13.2 / 25.4)
    data = pil_image(
        "JPEG", *tags("DJI", "FC6310", focal=8.8, fpx=res, fpy=res, unit=2, px=W, py=H)
    )
    r = camera_from_exif(exif_of(data), image="small.jpg", size=(W, H))
    assert r.pitch_source == "sensor_table"
    assert_allclose(r.calibration.pixel_size_um, 13.2 / W * 1000, rtol=1e-6)
    assert len(r.notes) == 1
    assert "full sensor" in r.notes[0]


@pytest.mark.parametrize(
    ("make", "model", "width_mm"),
    [
        ("SONY", "ILCE-6000", 23.5),
        ("Canon", "Canon EOS 5D Mark III", 36.0),
        ("NIKON CORPORATION", "NIKON D850", 35.9),
        ("DJI", "FC7303", 6.17),
        ("Hasselblad", "L1D-20c", 13.2),
        ("GoPro", "HERO4 Black", 6.17),
    ],
)
def test_sensor_table(make: str, model: str, width_mm: float) -> None:
    assert sensor_width_mm(make, model) == width_mm
    data = pil_image("JPEG", *tags(make, model, focal=IFDRational(35, 1)), size=(120, 80))
    r = camera_from_exif(exif_of(data), image="t.jpg", size=(120, 80))
    assert r.pitch_source == "sensor_table"
    assert_allclose(r.calibration.pixel_size_um, width_mm / 120 * 1000, rtol=1e-6)
    assert r.calibration.camera_type == (
        model if model.lower().startswith(make.split()[0].lower()) else f"{make} {model}"
    )


def test_portrait_image_uses_its_long_side_for_the_table() -> None:
    data = pil_image("JPEG", *tags("SONY", "ILCE-6000", focal=20.0), size=(80, 120))
    cal = camera_from_exif(exif_of(data), image="p.jpg", size=(80, 120)).calibration
    assert_allclose(cal.pixel_size_um, 23.5 / 120 * 1000, rtol=1e-6)


@pytest.mark.parametrize(("f", "f35", "size"), [(4.5, 24, (120, 90)), (30.0, 45, (150, 100))])
def test_35mm_equivalent(f: float, f35: int, size: tuple[int, int]) -> None:
    data = pil_image("JPEG", *tags("Acme", "Unlisted", focal=f, f35=f35), size=size)
    r = camera_from_exif(exif_of(data), image="e.jpg", size=size)
    assert r.pitch_source == "35mm_equivalent"
    diagonal_mm = math.hypot(36, 24) * f / f35
    assert_allclose(r.calibration.pixel_size_um, diagonal_mm / math.hypot(*size) * 1000, rtol=1e-5)
    # e.g. 4.5 mm at 24 mm equivalent: a 1/2.3" class sensor (7.7 mm diagonal) within 6 %
    if f35 == 24:
        assert_allclose(diagonal_mm, 7.66, rtol=0.06)


def test_focal_plane_wins_over_a_consistent_35mm_equivalent() -> None:
    res = W / 0.617  # px per cm, 6.17 mm wide
    data = pil_image("JPEG", *tags("Acme", "Z", focal=4.5, f35=25, fpx=res, fpy=res, unit=3))
    r = camera_from_exif(exif_of(data), image="z.jpg", size=(W, H))
    assert r.pitch_source == "focal_plane"
    assert not r.notes
    assert_allclose(r.calibration.pixel_size_um, 6.17 / W * 1000, rtol=1e-6)


def test_serial_and_lens_and_the_name() -> None:
    data = pil_image("JPEG", *tags("DJI", "FC6310", focal=8.8, serial="0K8TG9", lens="24mm"))
    e = exif_of(data)
    assert (e.serial, e.lens) == ("0K8TG9", "24mm")
    cal = camera_from_exif(e, image="s.jpg", size=(W, H)).calibration
    assert cal.name == f"DJI FC6310 8.8 mm {W}x{H} #0K8TG9"
    assert (cal.serial, cal.lens, cal.camera_type) == ("0K8TG9", "24mm", "DJI FC6310")


def test_png_and_tiff_exif() -> None:
    png = pil_image("PNG", *tags("SONY", "ILCE-7R", focal=35.0))
    e = exif_of(png)
    assert (e.make, e.model, e.focal_mm) == ("SONY", "ILCE-7R", 35.0)
    # a TIFF: Pillow's TIFF writer keeps IFD0 (Make, Model) but not the Exif IFD
    tif = pil_image("TIFF", *tags("SONY", "ILCE-7R"))
    assert (exif_of(tif).make, exif_of(tif).model) == ("SONY", "ILCE-7R")
    assert exif_of(tif).focal_mm is None
    # the bare TIFF structure of an APP1 payload is a TIFF file with both IFDs
    raw = exif_bytes(make="SONY", model="ILCE-7R", focal_mm=35.0)[6:]
    assert exif_of(raw).focal_mm == 35.0


@pytest.mark.parametrize(
    ("image_tags", "tag", "needle"),
    [
        (None, "EXIF", "no camera EXIF"),
        (
            tags("Acme", "Q9"),
            "FocalLength",
            "no FocalLength in EXIF; create the camera with focal_mm",
        ),
        (tags("Acme", "Q9", focal=5.0), "FocalPlaneXResolution", "no pixel pitch"),
        (
            tags("Acme", "Q9", focal=5.0, fpx=300.0, fpy=300.0, unit=1),
            "FocalPlaneXResolution",
            "no length unit",
        ),
        (tags("Acme", "Q9", focal=0.0, f35=28), "FocalLength", "FocalLength"),
    ],
)
def test_missing_tags_are_named(image_tags: Any, tag: str, needle: str) -> None:
    data = pil_image("JPEG", *(image_tags or (None, None)))
    with pytest.raises(ExifError) as err:
        camera_from_exif(exif_of(data), image="x.jpg", size=(W, H))
    assert err.value.tag == tag
    assert "image 'x.jpg'" in str(err.value)
    assert needle in str(err.value)


def test_damaged_exif_is_named_not_raised() -> None:
    ok, buf = cv2.imencode(".jpg", np.zeros((H, W, 3), np.uint8))
    assert ok
    bad = with_exif(bytes(buf), b"Exif\x00\x00XY\x00*\x00\x00\x00\x08" + b"\x01" * 40)
    e = exif_of(bad)
    assert e.problem is not None
    with pytest.raises(ExifError, match=r"image 'bad\.jpg': the EXIF cannot be read"):
        camera_from_exif(e, image="bad.jpg", size=(W, H))
    assert exif_of(b"not an image").present is False


def test_with_exif_is_read_by_pillow_and_keeps_the_pixels() -> None:
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    payload = exif_bytes(
        make="aerotri",
        model="synthetic",
        focal_mm=35.0,
        focal_plane_res=(W / (36 / 25.4), W / (36 / 25.4)),
        focal_plane_unit=2,
        pixel_size=(W, H),
    )
    data = with_exif(bytes(buf), payload)
    pil = Image.open(io.BytesIO(data))
    ex = pil.getexif()
    assert (ex[0x010F], ex[0x0110]) == ("aerotri", "synthetic")
    sub = ex.get_ifd(0x8769)
    assert float(sub[0x920A]) == 35.0
    assert sub[0xA210] == 2
    assert sub[0xA002] == W
    same = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    orig = cv2.imdecode(np.frombuffer(bytes(buf), np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(same, orig)
    cal = camera_from_exif(exif_of(data), image="s.jpg", size=(W, H)).calibration
    assert_allclose(cal.pixel_size_um, 36.0 / W * 1000, rtol=1e-6)


def test_identity_groups_and_is_found_again_in_the_stored_camera() -> None:
    a = exif_of(pil_image("JPEG", *tags("DJI", "FC6310", focal=8.8, serial="A1")))
    b = exif_of(pil_image("JPEG", *tags("DJI", "FC6310", focal=8.8, serial="B2")))
    assert exif_identity(a, (W, H)) == exif_identity(a, (W, H))
    assert exif_identity(a, (W, H)) != exif_identity(b, (W, H))
    assert exif_identity(a, (W, H)) != exif_identity(a, (H, W))
    cal = camera_from_exif(a, image="a.jpg", size=(W, H)).calibration
    back = CameraCalibration.from_dict(cal.to_dict())
    assert back == cal
    assert back.is_approximate
    assert identity_of_calibration(back) == exif_identity(a, (W, H))
    protocol = CameraCalibration(
        name="p",
        kind="digital",
        focal_mm=8.8,
        principal_point_mm=(0, 0),
        pixel_size_um=2.4,
        sensor_px=(W, H),
    )
    assert identity_of_calibration(protocol) is None


def test_camera_body_defaults() -> None:
    body = {
        "name": "c",
        "kind": "digital",
        "focal_mm": 8.8,
        "pixel_size_um": 2.4,
        "sensor_px": [W, H],
        "approximate": ["focal_mm"],
    }
    out = camera_body_defaults(body)
    assert out["principal_point_mm"] == {"x": 0.0, "y": 0.0}
    assert out["approximate"] == ["focal_mm", "principal_point_mm"]
    cal = CameraCalibration.from_dict(out)
    assert cal.approximate == ("focal_mm", "principal_point_mm")
    film = {"name": "f", "kind": "film", "focal_mm": 152.0}
    assert camera_body_defaults(film) == film
    given = {**body, "principal_point_mm": {"x": 0.1, "y": 0.0}}
    assert camera_body_defaults(given) == given


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "TIFF"])
@pytest.mark.parametrize("with_tags", [True, False])
def test_frame_size_from_the_header(fmt: str, with_tags: bool) -> None:
    t = tags("Acme", "Q", focal=5.0) if with_tags else (None, None)
    data = pil_image(fmt, *t, size=(70, 30))
    assert exif_of(data).frame_size == (70, 30)


def test_the_upload_check_reads_exif_only_when_asked(tmp_path: Any) -> None:
    from service.storage import inspect_image

    p = tmp_path / "a.jpg"
    p.write_bytes(pil_image("JPEG", *tags("DJI", "FC6310", focal=8.8)))
    info = inspect_image(p, name="a.jpg", exif=True)
    assert (info.width, info.height) == (W, H)
    assert (info.exif.model, info.exif.focal_mm, info.exif.frame_size) == ("FC6310", 8.8, (W, H))
    assert not inspect_image(p, name="a.jpg").exif.present
