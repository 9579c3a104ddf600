"""service.storage: client names never become paths, uploads stream with a size limit and a
checksum, the decode check names what is wrong, and a crashing decoder costs a 422, not the
server."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from service import storage as st
from service.errors import InvalidInput, PayloadTooLarge


def _image(path: Path, w: int = 123, h: int = 77, ext: str = ".png") -> Path:
    rng = np.random.default_rng(0)
    ok, data = cv2.imencode(ext, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    assert ok
    path.write_bytes(data.tobytes())
    return path


@pytest.mark.parametrize("name", ["a.tif", "scan 0001.TIFF", "x.jpeg", "Ä.png", "..tif"])
def test_plain_image_names_pass(name: str) -> None:
    assert st.check_image_name(name) == name


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("", "1 to 255"),
        ("a" * 300 + ".tif", "1 to 255"),
        ("../a.tif", "plain file name"),
        ("a/b.tif", "plain file name"),
        ("a\\b.tif", "plain file name"),
        ("a\x00.tif", "plain file name"),
        (" a.tif", "plain file name"),
        ("..", "plain"),
        ("a.gif", "must end in"),
    ],
)
def test_bad_image_names_are_named(name: str, why: str) -> None:
    with pytest.raises(InvalidInput, match=why):
        st.check_image_name(name)


def test_upload_streams_with_checksum_and_limit(tmp_path: Path) -> None:
    s = st.Storage(tmp_path)
    u = s.begin_upload("P1", name="a.tif", limit=10)
    u.write(b"12345")
    u.write(b"67890")
    assert u.finish() == hashlib.sha256(b"1234567890").hexdigest()
    s.commit(u, s.image_rel("P1", "I1", ".tif"))
    assert (tmp_path / "projects/P1/images/I1.tif").read_bytes() == b"1234567890"
    assert not u.path.exists()
    big = s.begin_upload("P1", name="b.tif", limit=4)
    with pytest.raises(PayloadTooLarge, match=r"b\.tif"):
        big.write(b"12345")
    assert not big.path.exists()  # nothing left behind
    stray = s.begin_upload("P1", name="c.tif", limit=4)
    stray.write(b"1")  # a crash here leaves a .part file: the next start sweeps it
    stray._fh.close()  # (the crashed process's file is closed by the kernel)
    assert s.sweep_uploads() == 1
    assert list((tmp_path / "projects/P1/uploads").iterdir()) == []


def test_stored_paths_cannot_leave_the_data_folder(tmp_path: Path) -> None:
    s = st.Storage(tmp_path)
    with pytest.raises(ValueError, match="leaves"):
        s.path("../outside")
    with pytest.raises(ValueError, match="leaves"):
        s.path("/etc/passwd")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".tif"])
def test_inspect_reads_format_and_size(tmp_path: Path, ext: str) -> None:
    p = _image(tmp_path / f"a{ext}", 123, 77, ext)
    info = st.inspect_image(p, name=p.name)
    assert (info.width, info.height) == (123, 77)
    assert info.suffix == {".png": ".png", ".jpg": ".jpg", ".tif": ".tif"}[ext]


@pytest.mark.parametrize(
    ("ext", "cut", "why"),
    [
        (".jpg", 0.5, "truncated JPEG"),
        (".png", 0.5, "truncated PNG"),
        (".tif", 0.5, "cannot be decoded"),
        (".jpg", 1.0, None),
    ],
)
def test_inspect_names_truncated_files(
    tmp_path: Path, ext: str, cut: float, why: str | None
) -> None:
    p = _image(tmp_path / f"a{ext}", 200, 150, ext)
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * cut)])
    if why is None:
        assert st.inspect_image(p, name="a").width == 200
        return
    with pytest.raises(InvalidInput, match=why):
        st.inspect_image(p, name="a" + ext)


def test_inspect_refuses_empty_and_non_images(tmp_path: Path) -> None:
    (tmp_path / "e.tif").write_bytes(b"")
    with pytest.raises(InvalidInput, match="empty"):
        st.inspect_image(tmp_path / "e.tif", name="e.tif")
    (tmp_path / "t.tif").write_bytes(b"this is text, not a TIFF")
    with pytest.raises(InvalidInput, match="not a TIFF, JPEG or PNG"):
        st.inspect_image(tmp_path / "t.tif", name="t.tif")


def _crash(path: str, fmt: str) -> tuple[int, int] | None:
    os._exit(11)  # what a segfaulting decoder does to its process


def test_a_crashing_decoder_costs_its_process_not_the_server(tmp_path: Path) -> None:
    p = _image(tmp_path / "a.png")
    assert st._decode_isolated(p, "png", _crash) == "crashed"
    assert st._decode_isolated(p, "png") == (123, 77)  # a new decoding process


def test_the_decoding_process_ends_with_its_parent(tmp_path: Path) -> None:
    import subprocess
    import sys
    import time

    png = _image(tmp_path / "a.png")
    script = (
        "import sys, time\nfrom pathlib import Path\nfrom service import storage as st\n"
        "print(st._decode_isolated(Path(sys.argv[1]), 'png'), flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", script, str(png)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert parent.stdout is not None
    assert parent.stdout.readline().strip() == "(123, 77)"
    children = [
        int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit() and _ppid(p) == parent.pid
    ]
    assert children  # the decoding process
    parent.kill()  # SIGKILL: no atexit, no pool shutdown
    parent.wait()
    parent.stdout.close()
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{c}").exists() for c in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(
        Path(f"/proc/{c}/status").exists() and "zombie" not in Path(f"/proc/{c}/status").read_text()
        for c in children
    )


def _ppid(proc: Path) -> int | None:
    try:
        for line in (proc / "status").read_text().splitlines():
            if line.startswith("PPid:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def test_an_undecodable_jpeg_is_not_scanned_byte_by_byte(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # _jpeg_size walks the file a byte at a time until a start-of-frame marker: about 70 s per
    # GB of a file that has none. A file OpenCV could not decode is refused without that walk.
    p = tmp_path / "g.jpg"
    p.write_bytes(b"\xff\xd8\xff\xe0\x00\x10" + b"\x00" * 14 + b"\x01" * 4096 + b"\xff\xd9")
    walks: list[Path] = []
    real = st._jpeg_size

    def counted(path: Path) -> tuple[int, int] | None:
        walks.append(path)
        return real(path)

    monkeypatch.setattr(st, "_jpeg_size", counted)
    with pytest.raises(InvalidInput, match=r"g\.jpg: the JPEG image cannot be decoded"):
        st.inspect_image(p, name="g.jpg")
    assert walks == []
    good = _image(tmp_path / "a.jpg", 200, 150, ".jpg")
    assert st.inspect_image(good, name="a.jpg").width == 200  # a good one still reads its size
    assert walks == [good]
