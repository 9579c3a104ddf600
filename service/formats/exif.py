"""A digital camera from an image's EXIF: a camera without a calibration protocol.

Reading (:func:`read_exif`) takes only the metadata: the APP1 ``Exif`` segment of a JPEG (the
markers before the first scan), the first IFD of a TIFF, the ``eXIf`` chunk of a PNG; the pixels
are never decoded (the upload's decode check does that once, in its own process), and the
tags are parsed by Pillow's EXIF reader (``PIL.Image.Exif``). Tags read (EXIF 2.32, CIPA
DC-008-2019): Make (0x010F), Model (0x0110), FocalLength (0x920A), FocalLengthIn35mmFilm
(0xA405), FocalPlaneXResolution / YResolution / ResolutionUnit (0xA20E / 0xA20F / 0xA210),
PixelXDimension / PixelYDimension (0xA002 / 0xA003), BodySerialNumber (0xA431, else the DNG
CameraSerialNumber 0xC62F) and LensModel (0xA434).

The camera (:func:`camera_from_exif`) is a :class:`CameraCalibration` of kind ``"digital"``:
the focal length from FocalLength, the sensor size in pixels from the image, the principal
point at the sensor centre (0, 0) and no distortion; every one of these is named in
``approximate``. The pixel pitch comes, in this order, from

1. the focal plane resolution: ``pitch = unit / FocalPlaneXResolution`` with the unit of
   FocalPlaneResolutionUnit (2 inch = 25.4 mm, the EXIF default; 3 cm; 4 mm; 5 um), taken for
   the size the camera wrote (PixelXDimension) and scaled to the stored image's width. Some
   cameras write it for the full sensor although they store a smaller image: when a reference
   sensor width (the table, else the 35 mm equivalent) disagrees by more than 15 %, the
   reference is used and the reason is given in :attr:`ExifCameraResult.notes`;
2. :data:`SENSOR_WIDTH_MM`, a small table of common sensors (long side in mm);
3. FocalLengthIn35mmFilm: the crop factor ``f35 / f`` against the 43.27 mm diagonal of the
   36 x 24 mm frame gives the sensor diagonal ``d = 43.27 f / f35`` (the EXIF definition of the
   tag; CIPA DC-008 4.6.5), and ``pitch = d / hypot(w, h)``. The tag is an integer (rounded
   by the camera), so this pitch is good to a few per cent.

Images from one camera share a camera: :func:`exif_identity` (make, model, serial, focal
length, image size) is stored in the camera's own fields (``camera_type`` = make and model,
``serial``, ``focal_mm``, ``sensor_px``), so :func:`identity_of_calibration` finds it again.
"""

from __future__ import annotations

import io
import math
import struct
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import IO, Any

from service.photogrammetry.calibration import CalibrationError, CameraCalibration

__all__ = [
    "EXIF_APPROXIMATE",
    "SENSOR_WIDTH_MM",
    "ExifCamera",
    "ExifCameraResult",
    "ExifError",
    "camera_body_defaults",
    "camera_from_exif",
    "default_name",
    "exif_bytes",
    "exif_identity",
    "identity_of_calibration",
    "read_exif",
    "sensor_width_mm",
    "with_exif",
]

#: What a camera from EXIF knows only approximately (all of its interior orientation).
EXIF_APPROXIMATE = (
    "decentring",
    "focal_mm",
    "pixel_size_um",
    "principal_point_mm",
    "radial_distortion",
)

#: Millimetres per FocalPlaneResolutionUnit (EXIF 2.32 table 8: 2 inch, 3 cm; 4 mm and 5 um
#: are written by some cameras although the standard lists only 1..3).
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}

#: The diagonal of the 36 x 24 mm frame that FocalLengthIn35mmFilm refers to (mm).
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)

#: Sensor width (long side, mm) of common cameras without focal plane tags, keyed by
#: (make, model) in lower case with the make's first word (``"nikon"`` for ``"NIKON
#: CORPORATION"``). Sources: the makers' specification sheets (sensor type and size):
#: DJI Phantom 4 Pro (FC6310, 1" 13.2 x 8.8 mm), Phantom 4 (FC330), Mavic Pro (FC220) and
#: Mini 2 (FC7303), all 1/2.3" 6.17 x 4.55 mm; Mavic 2 Pro's Hasselblad L1D-20c (1", 13.2 mm);
#: Sony RX1R (35.8 x 23.9 mm), a7R ILCE-7R (35.9 x 24.0 mm), a6000 ILCE-6000 (APS-C 23.5 x
#: 15.6 mm); Canon EOS 5D Mark III and 5DS R (36.0 x 24.0 mm), EOS 80D (22.3 x 14.9 mm);
#: Nikon D800 / D810 / D850 (35.9 mm), D7500 (23.5 mm); GoPro HERO4 / HERO5 Black (1/2.3").
SENSOR_WIDTH_MM: Mapping[tuple[str, str], float] = {
    ("dji", "fc6310"): 13.2,
    ("dji", "fc330"): 6.17,
    ("dji", "fc220"): 6.17,
    ("dji", "fc7303"): 6.17,
    ("hasselblad", "l1d-20c"): 13.2,
    ("sony", "dsc-rx1r"): 35.8,
    ("sony", "ilce-7r"): 35.9,
    ("sony", "ilce-6000"): 23.5,
    ("canon", "eos 5d mark iii"): 36.0,
    ("canon", "eos 5ds r"): 36.0,
    ("canon", "eos 80d"): 22.3,
    ("nikon", "d800"): 35.9,
    ("nikon", "d810"): 35.9,
    ("nikon", "d850"): 35.9,
    ("nikon", "d7500"): 23.5,
    ("gopro", "hero4 black"): 6.17,
    ("gopro", "hero5 black"): 6.17,
}

#: Relative disagreement between the focal plane tags and a reference sensor width beyond
#: which the tags are taken to describe another image size (the full sensor).
_FOCAL_PLANE_TOLERANCE = 0.15

_IFD_EXIF = 0x8769
_TAGS_IFD0 = {"make": 0x010F, "model": 0x0110, "dng_serial": 0xC62F}
_TAGS_EXIF = {
    "focal_mm": 0x920A,
    "focal_35mm": 0xA405,
    "fp_x": 0xA20E,
    "fp_y": 0xA20F,
    "fp_unit": 0xA210,
    "pixel_x": 0xA002,
    "pixel_y": 0xA003,
    "serial": 0xA431,
    "lens": 0xA434,
}


class ExifError(ValueError):
    """An image's EXIF does not give a camera; the message names the image and the tag."""

    def __init__(self, image: str, tag: str, message: str) -> None:
        self.image = image
        self.tag = tag
        super().__init__(message)


@dataclass(frozen=True)
class ExifCamera:
    """The camera tags of one image's EXIF (None where absent or unusable)."""

    make: str | None = None
    model: str | None = None
    serial: str | None = None
    lens: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    focal_plane_x_res: float | None = None
    focal_plane_y_res: float | None = None
    focal_plane_unit: int | None = None
    pixel_x: int | None = None
    pixel_y: int | None = None
    #: Why the EXIF could not be read (damaged), or None.
    problem: str | None = None
    #: (width, height) of the stored image from the file's header (not an EXIF tag).
    frame_size: tuple[int, int] | None = None

    @property
    def present(self) -> bool:
        """Whether the image has any of the tags above."""
        return any(
            v is not None
            for v in (self.make, self.model, self.focal_mm, self.focal_35mm, self.focal_plane_x_res)
        )

    @property
    def camera_type(self) -> str | None:
        """Make and model, the make not repeated (``"Canon EOS 5D Mark III"``)."""
        make, model = self.make, self.model
        if make and model and model.casefold().startswith(make.split()[0].casefold()):
            return model
        return " ".join(v for v in (make, model) if v) or None


@dataclass(frozen=True)
class ExifCameraResult:
    """:func:`camera_from_exif`'s answer: the camera and how its pixel pitch was found."""

    calibration: CameraCalibration
    pitch_source: str  # "focal_plane", "sensor_table", "35mm_equivalent"
    notes: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- reading


def _text(value: Any) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str):
        return None
    value = " ".join(value.replace("\x00", " ").split())
    return value or None


def _number(value: Any) -> float | None:
    if isinstance(value, tuple) and len(value) == 2:  # a rational as (num, den)
        value = value[0] / value[1] if value[1] else math.nan
    elif isinstance(value, tuple | list) and len(value) == 1:
        value = value[0]
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _integer(value: Any) -> int | None:
    v = _number(value)
    return int(v) if v is not None and v == int(v) else None


def _jpeg_exif(fp: IO[bytes]) -> tuple[bytes | None, tuple[int, int] | None]:
    """The payload of the first APP1 ``Exif`` segment (ITU-T T.81 B.1.1; CIPA DC-008 4.5.4)
    and the frame size of the start-of-frame header (B.2.2), looking only at the markers up
    to the first frame header."""
    payload: bytes | None = None
    if fp.read(2) != b"\xff\xd8":
        return None, None
    for _ in range(256):
        head = fp.read(4)
        if len(head) < 4 or head[0] != 0xFF:
            break
        marker, length = head[1], struct.unpack(">H", head[2:])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            sof = fp.read(5)
            if len(sof) == 5:
                h, w = struct.unpack(">HH", sof[1:5])
                return payload, (w, h) if w and h else None
            break
        if marker == 0xDA or length < 2:
            break
        if marker == 0xE1 and payload is None:
            data = fp.read(length - 2)
            if data.startswith(b"Exif\x00\x00"):
                payload = data
        else:
            fp.seek(length - 2, io.SEEK_CUR)
    return payload, None


def _png_exif(fp: IO[bytes]) -> tuple[bytes | None, tuple[int, int] | None]:
    """The ``eXIf`` chunk (PNG 3rd edition, 11.3.3.5) before the image data, and the size of
    the IHDR chunk."""
    if fp.read(8) != b"\x89PNG\r\n\x1a\n":
        return None, None
    size: tuple[int, int] | None = None
    for _ in range(4096):
        head = fp.read(8)
        if len(head) < 8:
            break
        length, kind = struct.unpack(">I", head[:4])[0], head[4:]
        if kind in (b"IDAT", b"IEND"):
            break
        if kind == b"IHDR" and length >= 8:
            w, h = struct.unpack(">II", fp.read(8))
            size = (w, h) if w and h else None
            fp.seek(length - 8 + 4, io.SEEK_CUR)
        elif kind == b"eXIf":
            return b"Exif\x00\x00" + fp.read(length), size
        else:
            fp.seek(length + 4, io.SEEK_CUR)
    return None, size


def _tags(exif: Any, size: tuple[int, int] | None) -> ExifCamera:
    ifd0 = {k: exif.get(t) for k, t in _TAGS_IFD0.items()}
    sub = exif.get_ifd(_IFD_EXIF)
    tags = {k: sub.get(t) for k, t in _TAGS_EXIF.items()}
    unit = _integer(tags["fp_unit"])
    return ExifCamera(
        make=_text(ifd0["make"]),
        model=_text(ifd0["model"]),
        serial=_text(tags["serial"]) or _text(ifd0["dng_serial"]),
        lens=_text(tags["lens"]),
        focal_mm=_number(tags["focal_mm"]),
        focal_35mm=_number(tags["focal_35mm"]),
        focal_plane_x_res=_number(tags["fp_x"]),
        focal_plane_y_res=_number(tags["fp_y"]),
        focal_plane_unit=unit,
        pixel_x=_integer(tags["pixel_x"]),
        pixel_y=_integer(tags["pixel_y"]),
        frame_size=size,
    )


def read_exif(fp: IO[bytes]) -> ExifCamera:
    """The camera tags of a JPEG, TIFF or PNG file open for binary reading, and the image
    size from its header (JPEG start of frame, PNG IHDR, TIFF ImageWidth/ImageLength).

    Only the metadata is read (module text); a file without EXIF gives an
    :class:`ExifCamera` without tags, damaged EXIF one whose ``problem`` says why. Never
    raises for the file's content.
    """
    from PIL import Image

    exif = Image.Exif()
    size: tuple[int, int] | None = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow warns on odd IFD entries: skipped
            fp.seek(0)
            head = fp.read(4)
            fp.seek(0)
            if head[:2] == b"\xff\xd8":
                data, size = _jpeg_exif(fp)
            elif head[:4] == b"\x89PNG":
                data, size = _png_exif(fp)
            elif head[:4] in (b"II*\x00", b"MM\x00*"):
                exif.load_from_fp(fp)
                w, h = _integer(exif.get(256)), _integer(exif.get(257))
                return _tags(exif, (w, h) if w and h else None)
            else:
                return ExifCamera()
            if data is None:
                return ExifCamera(frame_size=size)
            exif.load(data)
            return _tags(exif, size)
    except Exception as exc:  # Pillow raises many kinds on damaged IFDs
        return ExifCamera(
            problem=f"the EXIF cannot be read ({type(exc).__name__}: {exc})", frame_size=size
        )


# ----------------------------------------------------------------------------- the camera


def _make_key(make: str | None) -> str:
    return make.split()[0].casefold() if make else ""


def sensor_width_mm(make: str | None, model: str | None) -> float | None:
    """The long side of the sensor from :data:`SENSOR_WIDTH_MM`, or None."""
    if not model:
        return None
    mk = _make_key(make)
    m = " ".join(model.casefold().split())
    if mk and m.startswith(mk + " "):
        m = m[len(mk) + 1 :]
    return SENSOR_WIDTH_MM.get((mk, m))


def _focal_plane_pitch_mm(exif: ExifCamera, width: int) -> tuple[float | None, str | None]:
    """Pitch (mm) of the stored image from the focal plane tags, or (None, why not)."""
    if exif.focal_plane_x_res is None:
        return None, "no FocalPlaneXResolution"
    unit = 2 if exif.focal_plane_unit is None else exif.focal_plane_unit
    if unit not in _UNIT_MM:
        return None, f"FocalPlaneResolutionUnit {unit} is no length unit"
    pitch = _UNIT_MM[unit] / exif.focal_plane_x_res
    if exif.pixel_x is not None and exif.pixel_x != width:
        pitch *= exif.pixel_x / width  # written for PixelXDimension, the image was resized
    return pitch, None


def camera_from_exif(
    exif: ExifCamera, *, image: str, size: tuple[int, int], name: str | None = None
) -> ExifCameraResult:
    """A digital camera from an image's EXIF (module text).

    Parameters
    ----------
    exif
        The image's tags (:func:`read_exif`).
    image
        The image's name, for the errors.
    size
        The stored image's (width, height) in pixels (the decoded size): the sensor.
    name
        The camera's name; default :func:`default_name`.

    Raises
    ------
    ExifError
        No EXIF, no FocalLength, or no way to the pixel pitch; the message names the image
        and the tag and says what to do.
    """
    hint = "create the camera with focal_mm, pixel_size_um and sensor_px"
    if exif.problem is not None:
        raise ExifError(image, "EXIF", f"image {image!r}: {exif.problem}; {hint}")
    if not exif.present:
        raise ExifError(
            image,
            "EXIF",
            f"image {image!r}: no camera EXIF (no Make, Model or FocalLength); {hint}",
        )
    if exif.focal_mm is None:
        raise ExifError(
            image,
            "FocalLength",
            f"image {image!r}: no FocalLength in EXIF; create the camera with focal_mm",
        )
    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise ExifError(image, "size", f"image {image!r}: no image size")
    f = exif.focal_mm
    table = sensor_width_mm(exif.make, exif.model)
    eq35 = None
    if exif.focal_35mm is not None:
        eq35 = FULL_FRAME_DIAGONAL_MM * f / exif.focal_35mm / math.hypot(w, h)  # pitch, mm
    reference, ref_name = (
        (table / max(w, h), "the sensor table")
        if table is not None
        else (eq35, "FocalLengthIn35mmFilm")
        if eq35 is not None
        else (None, "")
    )
    notes: list[str] = []
    pitch, why = _focal_plane_pitch_mm(exif, w)
    source = "focal_plane"
    if (
        pitch is not None
        and reference is not None
        and abs(pitch / reference - 1.0) > _FOCAL_PLANE_TOLERANCE
    ):
        notes.append(
            f"FocalPlaneXResolution gives {pitch * 1000:.3f} um for {w} px, {ref_name} "
            f"{reference * 1000:.3f} um: the tags describe another image size (the full "
            f"sensor); {ref_name} is used"
        )
        pitch = None
    if pitch is None:
        if table is not None:
            pitch, source = table / max(w, h), "sensor_table"
        elif eq35 is not None:
            pitch, source = eq35, "35mm_equivalent"
        else:
            raise ExifError(
                image,
                "FocalPlaneXResolution",
                f"image {image!r}: no pixel pitch in EXIF ({why}, camera "
                f"{exif.camera_type or 'unknown'!r} not in the sensor table, no "
                "FocalLengthIn35mmFilm); create the camera with pixel_size_um",
            )
    try:
        calib = CameraCalibration(
            name=name or default_name(exif, (w, h)),
            kind="digital",
            focal_mm=f,
            principal_point_mm=(0.0, 0.0),
            pixel_size_um=round(pitch * 1000.0, 6),
            sensor_px=(w, h),
            serial=exif.serial,
            lens=exif.lens,
            camera_type=exif.camera_type,
            approximate=EXIF_APPROXIMATE,
        )
    except CalibrationError as exc:
        raise ExifError(image, exc.field, f"image {image!r}: EXIF {exc}") from exc
    return ExifCameraResult(calib, source, tuple(notes))


def default_name(exif: ExifCamera, size: tuple[int, int]) -> str:
    """``"<make model> <f> mm <w>x<h> [serial]"``, e.g. ``"DJI FC6310 8.8 mm 5472x3648"``."""
    parts = [exif.camera_type or "camera", f"{exif.focal_mm or 0:g} mm", f"{size[0]}x{size[1]}"]
    if exif.serial:
        parts.append(f"#{exif.serial}")
    return " ".join(parts)[:200]


Identity = tuple[str, str, float, int, int]


def exif_identity(exif: ExifCamera, size: tuple[int, int]) -> Identity:
    """What makes two images one camera: (make and model, serial, focal length, image size)."""
    return (
        (exif.camera_type or "").casefold(),
        (exif.serial or "").casefold(),
        round(exif.focal_mm or 0.0, 4),
        int(size[0]),
        int(size[1]),
    )


def identity_of_calibration(calib: CameraCalibration) -> Identity | None:
    """The :func:`exif_identity` of a camera made from EXIF (None for any other camera)."""
    if calib.kind != "digital" or "focal_mm" not in calib.approximate or calib.sensor_px is None:
        return None
    return (
        (calib.camera_type or "").casefold(),
        (calib.serial or "").casefold(),
        round(calib.focal_mm, 4),
        calib.sensor_px[0],
        calib.sensor_px[1],
    )


def camera_body_defaults(body: Mapping[str, Any]) -> dict[str, Any]:
    """A camera body (API.md "Cameras") with the defaults of a camera without a protocol:
    a digital camera without ``principal_point_mm`` has it at the sensor centre (0, 0), and
    then ``principal_point_mm`` is named in ``approximate``. Any other body is returned as is
    (a film camera without a principal point stays an error of the calibration)."""
    out = dict(body)
    if out.get("kind") == "digital" and out.get("principal_point_mm") is None:
        out["principal_point_mm"] = {"x": 0.0, "y": 0.0}
        approx = out.get("approximate") or []
        if isinstance(approx, list | tuple):
            out["approximate"] = sorted({*approx, "principal_point_mm"})
    return out


# ----------------------------------------------------------------------------- writing


def exif_bytes(
    *,
    make: str | None = None,
    model: str | None = None,
    focal_mm: float | None = None,
    focal_35mm: int | None = None,
    focal_plane_res: tuple[float, float] | None = None,
    focal_plane_unit: int | None = None,
    pixel_size: tuple[int, int] | None = None,
    serial: str | None = None,
    lens: str | None = None,
) -> bytes:
    """An APP1 ``Exif`` payload (``b"Exif\\0\\0"`` and the TIFF structure, by Pillow's
    ``Image.Exif.tobytes``) with the given camera tags; None leaves a tag out."""
    from PIL import Image
    from PIL.TiffImagePlugin import IFDRational

    exif = Image.Exif()
    if make is not None:
        exif[_TAGS_IFD0["make"]] = make
    if model is not None:
        exif[_TAGS_IFD0["model"]] = model
    sub = exif.get_ifd(_IFD_EXIF)
    values: dict[str, Any] = {
        "focal_mm": None if focal_mm is None else IFDRational(round(focal_mm * 10000), 10000),
        "focal_35mm": focal_35mm,
        "fp_x": None if focal_plane_res is None else IFDRational(focal_plane_res[0]),
        "fp_y": None if focal_plane_res is None else IFDRational(focal_plane_res[1]),
        "fp_unit": focal_plane_unit,
        "pixel_x": None if pixel_size is None else int(pixel_size[0]),
        "pixel_y": None if pixel_size is None else int(pixel_size[1]),
        "serial": serial,
        "lens": lens,
    }
    for key, value in values.items():
        if value is not None:
            sub[_TAGS_EXIF[key]] = value
    data: bytes = exif.tobytes()
    return data


def with_exif(jpeg: bytes, payload: bytes) -> bytes:
    """A JPEG with an APP1 ``Exif`` segment inserted right after its start-of-image marker
    (where CIPA DC-008 4.5.4 puts it); the pixel data stay as they are."""
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no start-of-image marker)")
    if len(payload) + 2 > 0xFFFF:
        raise ValueError(f"EXIF of {len(payload)} bytes does not fit one APP1 segment")
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]
