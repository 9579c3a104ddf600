"""Files of the service: the only module of the core that touches the filesystem.

Layout under the data folder (DESIGN.md "Data and storage")::

    projects/<project_id>/images/<image_id>.<tif|jpg|png>   images as uploaded
    projects/<project_id>/uploads/.<random>.part             uploads in flight
    projects/<project_id>/jobs/<job_id>/                     a job's work folder and results

Every path is built from ids made by the service and a suffix chosen from the file's content;
no name from a client ever reaches the filesystem. An upload streams into a temporary file in
the project's folder while its SHA-256 and size are taken, is decoded once to check that it is an
image, and is renamed into place only then (:meth:`Storage.commit`), so a crash leaves either no
file or a whole one. Its EXIF camera tags, when asked for, are read then from the metadata alone
(:func:`service.formats.exif.read_exif`: the markers before the pixels), in this process,
without decoding the pixels a second time. A stray ``.part`` file is removed by
:meth:`Storage.sweep_uploads`.
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import shutil
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

from .defaults import IMAGE_SUFFIXES
from .errors import InvalidInput, PayloadTooLarge
from .formats.exif import ExifCamera, read_exif

_BAD_NAME = re.compile(r"[\x00-\x1f\x7f/\\]")


def check_image_name(name: str, *, loc: list[str | int] | None = None) -> str:
    """A client's image name: a plain file name with an image suffix (it names the image in
    results and in control measurements; it is never used as a path)."""
    loc = loc or ["files"]
    if not name or len(name) > 255:
        raise InvalidInput(f"image name {name!r}: must be 1 to 255 characters", loc=loc)
    if _BAD_NAME.search(name) or name in (".", "..") or name != name.strip():
        raise InvalidInput(
            f"image name {name!r}: must be a plain file name (no folders, control characters "
            "or surrounding spaces)",
            loc=loc,
        )
    if not name.lower().endswith(IMAGE_SUFFIXES):
        raise InvalidInput(
            f"image name {name!r}: must end in {', '.join(IMAGE_SUFFIXES[:-1])} or "
            f"{IMAGE_SUFFIXES[-1]}",
            loc=loc,
        )
    return name


@dataclass(frozen=True)
class ImageInfo:
    format: str  # "tiff", "jpeg", "png"
    suffix: str
    width: int
    height: int
    #: The camera tags of the file's EXIF (metadata only, read after the decode check).
    exif: ExifCamera = field(default_factory=ExifCamera)


def image_exif(path: Path) -> ExifCamera:
    """The camera tags of a stored image's EXIF; the pixels are not decoded."""
    with path.open("rb") as fh:
        return read_exif(fh)


def _format(head: bytes) -> tuple[str, str] | None:
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff", ".tif"
    if head[:3] == b"\xff\xd8\xff":
        return "jpeg", ".jpg"
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return "png", ".png"
    return None


def _jpeg_size(path: Path) -> tuple[int, int] | None:
    """Width and height from a JPEG's start-of-frame segment (ITU-T T.81, B.2.2)."""
    with path.open("rb") as fh:
        fh.seek(2)
        while True:
            b = fh.read(1)
            while b and b != b"\xff":
                b = fh.read(1)
            while b == b"\xff":
                b = fh.read(1)
            if not b:
                return None
            marker = b[0]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                continue
            seg = fh.read(2)
            if len(seg) < 2:
                return None
            length = int.from_bytes(seg, "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                sof = fh.read(5)
                if len(sof) < 5:
                    return None
                return int.from_bytes(sof[3:5], "big"), int.from_bytes(sof[1:3], "big")
            fh.seek(length - 2, os.SEEK_CUR)


def _decode_size(path: str, fmt: str) -> tuple[int, int] | None:
    """In the decoding process: decode once, the (width, height) of the result or None.

    A JPEG is decoded at an eighth of its size (libjpeg's DCT scaling: it still reads every
    entropy-coded block, so a damaged file fails), everything else in full."""
    import cv2

    flag = cv2.IMREAD_REDUCED_GRAYSCALE_8 if fmt == "jpeg" else cv2.IMREAD_UNCHANGED
    img = cv2.imread(path, flag)
    if img is None or img.size == 0:
        return None
    return int(img.shape[1]), int(img.shape[0])


def _exit_with_parent(parent: int) -> None:
    """In the decoding process: end when the process that started it is gone (killed, or
    ended without shutting the pool down), instead of living on as an orphan."""

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


_decoder: ProcessPoolExecutor | None = None
_decoder_lock = threading.Lock()


def _decode_isolated(
    path: Path, fmt: str, decode: Callable[[str, str], tuple[int, int] | None] | None = None
) -> tuple[int, int] | str | None:
    """Run :func:`_decode_size` in a separate process (one at a time).

    The server's memory stays flat whatever the image (OpenCV holds about two copies of a
    large TIFF while decoding it: 4.2 GB for a 2 GB file, measured by bench/api.py), and a
    decoder that crashes on a hostile file takes down that process, not the server: then
    ``"crashed"`` is returned and the next call starts a new process."""
    global _decoder
    with _decoder_lock:
        if _decoder is None:
            _decoder = ProcessPoolExecutor(
                max_workers=1,
                mp_context=get_context("spawn"),
                initializer=_exit_with_parent,
                initargs=(os.getpid(),),
            )
        pool = _decoder
    try:
        return pool.submit(decode or _decode_size, str(path), fmt).result()
    except BrokenProcessPool:
        with _decoder_lock:
            if _decoder is pool:
                _decoder = None
        return "crashed"


def inspect_image(path: Path, *, name: str, exif: bool = False) -> ImageInfo:
    """Decode the file once (in a separate process) and return its format and size, with
    ``exif`` also its EXIF camera tags (read from the metadata, after the decode check);
    :class:`InvalidInput` naming the file when it is empty, truncated or not a TIFF, JPEG or
    PNG image that OpenCV can decode."""
    size = path.stat().st_size
    if size == 0:
        raise InvalidInput(f"{name}: the file is empty", loc=["files", name])
    with path.open("rb") as fh:
        head = fh.read(16)
        fh.seek(max(size - 16, 0))
        tail = fh.read(16)
    kind = _format(head)
    if kind is None:
        raise InvalidInput(f"{name}: not a TIFF, JPEG or PNG image", loc=["files", name])
    fmt, suffix = kind
    if fmt == "jpeg" and b"\xff\xd9" not in tail:
        raise InvalidInput(f"{name}: truncated JPEG (no end-of-image marker)", loc=["files", name])
    if fmt == "png" and b"IEND" not in tail:
        raise InvalidInput(f"{name}: truncated PNG (no IEND chunk)", loc=["files", name])
    decoded = _decode_isolated(path, fmt)
    if decoded == "crashed":
        raise InvalidInput(
            f"{name}: the image decoder failed on this file (damaged or hostile data)",
            loc=["files", name],
        )
    if fmt == "jpeg":
        # Only a decoded file is walked for its frame size (the walk reads a byte at a time).
        wh = _jpeg_size(path) if isinstance(decoded, tuple) else None
        if wh is None or decoded is None or decoded != (-(-wh[0] // 8), -(-wh[1] // 8)):
            raise InvalidInput(f"{name}: the JPEG image cannot be decoded", loc=["files", name])
        return ImageInfo(fmt, suffix, wh[0], wh[1], image_exif(path) if exif else ExifCamera())
    if decoded is None or isinstance(decoded, str):
        raise InvalidInput(
            f"{name}: the {fmt.upper()} image cannot be decoded (damaged, truncated, or over "
            "OpenCV's limit of 2^30 pixels)",
            loc=["files", name],
        )
    return ImageInfo(
        fmt, suffix, decoded[0], decoded[1], image_exif(path) if exif else ExifCamera()
    )


class Upload:
    """A file streaming into a temporary name: size limit, SHA-256 and size on the way."""

    def __init__(self, path: Path, *, name: str, limit: int) -> None:
        self.path = path
        self.name = name
        self.limit = limit
        self.bytes = 0
        self.sha256 = ""
        self._hash = hashlib.sha256()
        self._fh = path.open("xb")

    def write(self, chunk: bytes) -> None:
        self.bytes += len(chunk)
        if self.bytes > self.limit:
            self.abort()
            raise PayloadTooLarge(
                f"{self.name}: larger than the upload limit of {self.limit} bytes"
            )
        self._hash.update(chunk)
        self._fh.write(chunk)

    def finish(self) -> str:
        """Flush to disk; the hex SHA-256."""
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self.sha256 = self._hash.hexdigest()
        return self.sha256

    def abort(self) -> None:
        if not self._fh.closed:
            self._fh.close()
        self.path.unlink(missing_ok=True)


class Storage:
    """The data folder's files (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()

    def ensure(self) -> None:
        (self.root / "projects").mkdir(parents=True, exist_ok=True)

    def path(self, rel: str) -> Path:
        """The absolute path of a stored relative path; refuses one that leaves the folder."""
        p = (self.root / rel).resolve()
        if not p.is_relative_to(self.root):
            raise ValueError(f"stored path {rel!r} leaves the data folder")
        return p

    def project_rel(self, project_id: str) -> str:
        return f"projects/{project_id}"

    def image_rel(self, project_id: str, image_id: str, suffix: str) -> str:
        return f"projects/{project_id}/images/{image_id}{suffix}"

    def job_rel(self, project_id: str, job_id: str) -> str:
        return f"projects/{project_id}/jobs/{job_id}"

    def begin_upload(self, project_id: str, *, name: str, limit: int) -> Upload:
        folder = self.path(f"projects/{project_id}/uploads")
        folder.mkdir(parents=True, exist_ok=True)
        return Upload(folder / f".{secrets.token_hex(12)}.part", name=name, limit=limit)

    def commit(self, upload: Upload, rel: str) -> None:
        """Rename a finished upload into place (atomic on one filesystem) and sync the folder."""
        dest = self.path(rel)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(upload.path, dest)
        fd = os.open(dest.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def delete(self, rel: str) -> None:
        self.path(rel).unlink(missing_ok=True)

    def delete_tree(self, rel: str) -> None:
        shutil.rmtree(self.path(rel), ignore_errors=True)

    def sweep_uploads(self) -> int:
        """Remove uploads left in flight by a crash; the number removed."""
        n = 0
        for p in (self.root / "projects").glob("*/uploads/.*.part"):
            p.unlink(missing_ok=True)
            n += 1
        return n

    def check(self) -> None:
        """Raise OSError unless the folder is writable (for /readyz)."""
        self.ensure()
        probe = self.root / "projects" / f".ready-{secrets.token_hex(4)}"
        probe.write_bytes(b"ok")
        probe.unlink()
