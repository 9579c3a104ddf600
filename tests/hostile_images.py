"""A corpus of hostile image files, and a few good ones, built in memory (each a few hundred
bytes to a few hundred kB), for the upload's check (service.storage.inspect_image): the unit
tests (tests/service/test_storage.py) and the REST test (tests/api/test_images.py) read the
same files.

``REFUSED``: (file name, bytes, a phrase the 422's detail must hold). ``ACCEPTED``: (file name,
bytes, (width, height)). The PNG and TIFF files are written here from their specifications
(PNG: ISO/IEC 15948 chunks with CRC-32; TIFF 6.0 and BigTIFF: one IFD right after the header,
one strip), the JPEG files are OpenCV's encodings, edited.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png(width: int, height: int, rows: bytes, *, bit_depth: int = 8, colour: int = 0) -> bytes:
    """A PNG of one IDAT chunk holding ``rows`` (each row its filter byte and its samples)."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    return (
        PNG_SIGNATURE
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(rows, 9))
        + _chunk(b"IEND", b"")
    )


def grey_rows(width: int, height: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (height, width), dtype=np.uint8)
    return b"".join(b"\x00" + img[r].tobytes() for r in range(height))


def tiff(
    width: int,
    height: int,
    strip: bytes,
    *,
    order: str = "<",
    big: bool = False,
    bits: int = 8,
    compression: int = 1,
    strip_bytes: int | None = None,
) -> bytes:
    """A grey TIFF (BlackIsZero) of one strip, its IFD right after the header; ``strip_bytes``
    is the StripByteCounts it claims (default: the strip's length)."""
    mark = b"II" if order == "<" else b"MM"
    if big:
        head = mark + struct.pack(order + "HHHQ", 43, 8, 0, 16)
    else:
        head = mark + struct.pack(order + "HI", 42, 8)
    tags = [
        (256, 4, width),
        (257, 4, height),
        (258, 3, bits),
        (259, 3, compression),
        (262, 3, 1),
        (273, 4, 0),  # StripOffsets, set below
        (277, 3, 1),
        (278, 4, height),
        (279, 4, len(strip) if strip_bytes is None else strip_bytes),
    ]
    entry, count, value = (20, "Q", 8) if big else (12, "H", 4)
    data_at = len(head) + struct.calcsize(count) + len(tags) * entry + value
    ifd = struct.pack(order + count, len(tags))
    for tag, kind, v in tags:
        v = data_at if tag == 273 else v
        field = struct.pack(order + ("H" if kind == 3 else "I"), v).ljust(value, b"\x00")
        ifd += struct.pack(order + "HH" + ("Q" if big else "I"), tag, kind, 1) + field
    ifd += bytes(value)  # no next IFD
    assert len(head) + len(ifd) == data_at
    return head + ifd + strip


def _encoded(ext: str, img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return bytes(buf)


def _encoded_with(ext: str, img: np.ndarray, *, progressive: bool) -> bytes:
    ok, buf = cv2.imencode(ext, img, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
    assert ok
    return bytes(buf)


def noise(width: int, height: int, channels: int = 3, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (height, width, channels) if channels > 1 else (height, width)
    return rng.integers(0, 256, shape, dtype=np.uint8)


def jpeg(width: int, height: int, seed: int = 0) -> bytes:
    return _encoded(".jpg", noise(width, height, 3, seed))


def _sof(data: bytes) -> int:
    """Offset of the (baseline) SOF0 marker of OpenCV's JPEG."""
    at = data.find(b"\xff\xc0")
    assert at > 0
    return at


def jpeg_claiming(data: bytes, width: int, height: int) -> bytes:
    """``data`` with its frame header's size replaced."""
    at = _sof(data)
    out = bytearray(data)
    out[at + 5 : at + 9] = struct.pack(">HH", height, width)
    return bytes(out)


def _scan(data: bytes) -> tuple[int, int]:
    """Start and end (before EOI) of the entropy-coded data after the SOS segment."""
    sos = data.find(b"\xff\xda")
    assert sos > 0
    start = sos + 2 + struct.unpack(">H", data[sos + 2 : sos + 4])[0]
    assert data.endswith(b"\xff\xd9")
    return start, len(data) - 2


def jpeg_middle_cut(data: bytes) -> bytes:
    """The middle third of the entropy-coded data cut out; the end (and its EOI) kept."""
    a, b = _scan(data)
    third = (b - a) // 3
    return data[: a + third] + data[b - third :]


def jpeg_cut_eoi_back(data: bytes) -> bytes:
    """The second half of the entropy-coded data cut off and an EOI marker put back."""
    a, b = _scan(data)
    return data[: (a + b) // 2] + b"\xff\xd9"


def flipped(data: bytes, start: int, end: int, n: int = 8) -> bytes:
    """``n`` bytes between ``start`` and ``end`` inverted (an 0xFF made 0x00 and the reverse)."""
    out = bytearray(data)
    for k in range(n):
        out[start + (k + 1) * (end - start) // (n + 1)] ^= 0xFF
    return bytes(out)


def _zip_of(name: str, payload: bytes) -> bytes:
    """A stored (uncompressed) ZIP archive of one file (PKWARE APPNOTE 4.3)."""
    crc = zlib.crc32(payload)
    n = name.encode()
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 0, 0, 0, crc, len(payload),
                        len(payload), len(n), 0) + n + payload  # fmt: skip
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 0, 0, 0, crc,
                          len(payload), len(payload), len(n), 0, 0, 0, 0, 0, 0) + n  # fmt: skip
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(local), 0)
    return local + central + end


def _build() -> tuple[list[tuple[str, bytes, str]], list[tuple[str, bytes, tuple[int, int]]]]:
    big = 100_000
    good_png = _encoded(".png", noise(60, 40, 3, 1))
    good_jpg = jpeg(96, 64, 2)
    good_tif = _encoded(".tif", noise(50, 30, 1, 3))  # OpenCV's: LZW, its IFD at the end
    small_jpg = _encoded(".jpg", noise(16, 16, 1, 4))
    bomb_rows = zlib.compress(b"\x00" * (big + 1) * 4, 9)  # 4 of 10^5 rows, of ~400 bytes
    tiny = grey_rows(10, 10)
    jpg_head, jpg_end = _scan(good_jpg)
    png_idat = good_png.find(b"IDAT")
    deflated = tiff(40, 30, zlib.compress(noise(40, 30, 1).tobytes()), compression=8)
    zip_payload = _zip_of("readme.txt", b"not an image\n" * 8)

    refused: list[tuple[str, bytes, str]] = [
        # decompression bombs: a few hundred bytes claiming 10^10 pixels
        (
            "bomb.png",
            png(big, big, b"")[:33] + _chunk(b"IDAT", bomb_rows) + _chunk(b"IEND", b""),
            "100000 x 100000 px",
        ),
        (
            "bomb.tif",
            tiff(big, big, zlib.compress(b"\x00" * big * 4), compression=8),
            "100000 x 100000 px",
        ),
        (
            "bomb-mm.tif",
            tiff(big, big, zlib.compress(b"\x00" * big), order=">", compression=8),
            "100000 x 100000 px",
        ),
        (
            "bomb-big.tif",
            tiff(big, big, zlib.compress(b"\x00" * big), big=True, compression=8),
            "100000 x 100000 px",
        ),
        ("bomb.jpg", jpeg_claiming(small_jpg, 65535, 65535), "65535 x 65535 px"),
        ("bomb-60k.jpg", jpeg_claiming(small_jpg, 60000, 60000), "60000 x 60000 px"),
        ("long-side.png", png(1 << 21, 1, b""), "2097152 x 1 px"),
        # under the limit, but more pixels than any file of that size can hold (the bounds of
        # deflate and of Huffman coding): never decoded (the JPEG would cost 5 s and 2.4 GB)
        ("bomb-34k.jpg", jpeg_claiming(small_jpg, 34000, 34000), "34000 x 34000 px, which"),
        ("bomb-34k.png", png(34000, 34000, tiny), "34000 x 34000 px, which"),
        # headers that lie about the size
        ("lie.png", png(2000, 2000, tiny), "2000 x 2000 px, which a PNG file cannot hold"),
        ("lie-200.png", png(200, 200, tiny), "Not enough image data"),
        ("lie.tif", tiff(2000, 2000, noise(10, 10, 1).tobytes()), "cannot be decoded"),
        ("lie.jpg", jpeg_claiming(small_jpg, 2000, 2000), "2000 x 2000 px, which a JPEG"),
        ("lie-bigger.jpg", jpeg_claiming(good_jpg, 400, 300), "damaged JPEG"),
        ("lie-small.jpg", jpeg_claiming(good_jpg, 48, 32), "JPEG"),
        # truncated, each format
        ("half.png", good_png[: len(good_png) // 2], "truncated PNG"),
        ("no-iend.png", good_png[:-12], "truncated PNG"),
        ("half.jpg", good_jpg[: len(good_jpg) // 2], "truncated JPEG"),
        ("half.tif", good_tif[: len(good_tif) // 2], "truncated TIFF"),
        (
            "strip-cut.tif",
            tiff(40, 30, noise(40, 30, 1).tobytes()[:600], strip_bytes=1200),
            "cannot be decoded",
        ),
        ("header-only.jpg", small_jpg[: _sof(small_jpg) + 4], "truncated JPEG"),
        ("ihdr-cut.png", good_png[:20], "truncated PNG"),
        ("ifd-cut.tif", tiff(40, 30, noise(40, 30, 1).tobytes())[:40], "truncated TIFF"),
        # the JPEG with its middle cut out and EOI put back, and the cut one with EOI re-added
        ("middle-cut.jpg", jpeg_middle_cut(good_jpg), "damaged JPEG"),
        ("cut-eoi.jpg", jpeg_cut_eoi_back(good_jpg), "JPEG"),
        # corrupt data: flipped bytes in the entropy-coded segment, in a PNG's IDAT
        ("flipped.jpg", flipped(good_jpg, jpg_head, jpg_end), "damaged JPEG"),
        ("flipped.png", flipped(good_png, png_idat + 40, png_idat + 200, 2), "damaged PNG"),
        ("flipped.tif", flipped(deflated, 200, len(deflated) - 10), "cannot be decoded"),
        # not what it says, or not an image at all
        ("zip.png", zip_payload, "not a TIFF, JPEG or PNG"),
        (
            "html.png",
            PNG_SIGNATURE + b"<html><script>alert(1)</script></html>" * 4,
            "damaged PNG",
        ),
        (
            "text.jpg",
            b"\xff\xd8\xff" + b"just text after a JPEG's first bytes " * 10,
            "damaged JPEG",
        ),
        ("empty.tif", b"", "empty"),
        # a zero dimension
        ("zero.png", png(0, 10, b""), "0 x 10 px"),
        ("zero.tif", tiff(10, 0, b""), "10 x 0 px"),
        ("zero.jpg", jpeg_claiming(small_jpg, 16, 0), "16 x 0 px"),
    ]
    g16 = (np.arange(40 * 30, dtype=np.uint16) * 50).reshape(30, 40)
    accepted: list[tuple[str, bytes, tuple[int, int]]] = [
        ("grey8.tif", good_tif, (50, 30)),
        ("grey16.tif", _encoded(".tif", g16), (40, 30)),
        ("rgb.tif", _encoded(".tif", noise(33, 21, 3, 5)), (33, 21)),
        ("grey-mm.tif", tiff(40, 30, g16.astype(">u2").tobytes(), order=">", bits=16), (40, 30)),
        ("grey-big.tif", tiff(40, 30, noise(40, 30, 1).tobytes(), big=True), (40, 30)),
        ("rgb.jpg", good_jpg, (96, 64)),
        ("progressive.jpg", _encoded_with(".jpg", noise(70, 50, 3, 6), progressive=True), (70, 50)),
        ("grey.jpg", small_jpg, (16, 16)),
        ("rgb.png", good_png, (60, 40)),
        ("grey.png", png(10, 10, tiny), (10, 10)),
        ("grey16.png", _encoded(".png", g16), (40, 30)),
        # the polyglot: a whole PNG (or JPEG) followed by a ZIP archive. Accepted: data after
        # a complete image is ignored by every decoder (cameras put MPF previews and videos
        # after a JPEG's EOI), and the service keeps the file as an image, never serves it.
        ("polyglot.png", good_png + zip_payload, (60, 40)),
        ("polyglot.jpg", good_jpg + zip_payload, (96, 64)),
    ]
    return refused, accepted


REFUSED, ACCEPTED = _build()
