"""Fiducial detection and the per-image interior orientation, on synthetic scans with known truth.

The scans are rendered through a known scan transform (rotation, film shrinkage, offset; see
service.synthetic.scan): the true pixel position of every mark is
``pixel_from_film @ (x, y, 1)``, independent of the detector. Windows are rendered on demand
(SyntheticScanReader), so a 20 um scan of 12500 x 12500 px costs only what the detector reads.
JPEG is OpenCV's encoder and decoder applied to 8-aligned windows, which for a grey baseline
JPEG (8 x 8 blocks coded independently) gives the same pixels as compressing the whole scan
(checked below).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from service.photogrammetry.distortion import BrownDistortion, RadialTableDistortion
from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.interior import (
    ArrayWindowReader,
    FiducialDetection,
    FiducialMark,
    InteriorOrientation,
    LearnedMark,
    detect_fiducials,
    feature_mask,
    fit_interior,
    learn_mark,
)
from service.synthetic.scan import (
    SyntheticScanReader,
    render_film_scan,
    scan_geometry,
)

# The seed's LMK 15 no. 263790 A protocol: fiducials and PPA (service/formats/data).
from tests.lmk15 import LMK, PPA

# Seed, "Radiální zkreslení", the mean row ("průměr"): r (mm), dr (um).
RADII = [0, 20, 40, 60, 80, 100, 120, 140]
MEAN_UM = [0, 1, 1, 0, -3, -1, 3, 3]
DOT = FiducialMark(kind="dot", diameter_mm=1.2)


class JpegReader:
    """A JPEG-compressed view of a reader: each window is widened to the 8 x 8 block grid,
    encoded and decoded with OpenCV (grey, baseline), and cropped."""

    def __init__(self, reader: Any, quality: int = 90) -> None:
        self.reader = reader
        self.shape = reader.shape
        self.quality = quality

    def read(self, row0: int, row1: int, col0: int, col1: int) -> np.ndarray:
        r0, c0 = row0 // 8 * 8, col0 // 8 * 8
        r1 = min(self.shape[0], -(-row1 // 8) * 8)
        c1 = min(self.shape[1], -(-col1 // 8) * 8)
        win = self.reader.read(r0, r1, c0, c1)
        ok, buf = cv2.imencode(".jpg", win, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        assert ok
        dec = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        return dec[row0 - r0 : row1 - r0, col0 - c0 : col1 - c0]


def make_scan(
    pixel_mm: float,
    *,
    mark: FiducialMark = DOT,
    polarity: str = "dark",
    seed: int = 0,
    rotation_deg: float = 0.3,
    scale: tuple[float, float] = (0.9995, 0.9990),
    offset_mm: tuple[float, float] = (1.3, -0.8),
    scan_rotation_deg: float = 0.0,
    extent_mm: float = 250.0,
    **render: Any,
) -> tuple[SyntheticScanReader, np.ndarray]:
    """A windowed synthetic scan of the LMK layout and its ``pixel_from_film``."""
    n = round(extent_mm / pixel_mm)
    shape = (n, n)
    P = scan_geometry(
        shape=shape,
        pixel_size_mm=pixel_mm,
        rotation_deg=rotation_deg,
        scale=scale,
        offset_mm=offset_mm,
        scan_rotation_deg=scan_rotation_deg,
    )
    opts = {"noise_dn": 3.0, "seed": seed, **render}
    reader = SyntheticScanReader(
        shape,
        {"pixel_from_film": P, "fiducials_mm": LMK, "mark": mark, "polarity": polarity, **opts},
    )
    return reader, P


def truth_px(P: np.ndarray, names: Any = LMK) -> dict[str, np.ndarray]:
    out = {}
    for k in names:
        h = P @ np.array([*LMK[k], 1.0])
        out[k] = h[:2] / h[2]
    return out


def errors_px(det: FiducialDetection, P: np.ndarray) -> np.ndarray:
    t = truth_px(P)
    return np.array([np.subtract(det[k], t[k]) for k in det])


# ----------------------------------------------------------------------------- detection


def test_jpeg_test_double_matches_whole_image_jpeg() -> None:
    reader, _ = make_scan(0.12)
    whole = reader.read(0, reader.shape[0], 0, reader.shape[1])
    _, buf = cv2.imencode(".jpg", whole, [cv2.IMWRITE_JPEG_QUALITY, 90])
    dec = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    jr = JpegReader(reader, 90)
    for r0, r1, c0, c1 in [(13, 301, 1701, 2083), (1000, 1037, 5, 90)]:
        assert np.array_equal(jr.read(r0, r1, c0, c1), dec[r0:r1, c0:c1])
    # ... and the renderer's windows agree with the whole image.
    assert np.array_equal(reader.read(500, 700, 900, 1333), whole[500:700, 900:1333])


def test_120um_jpeg_unknown_scale_within_a_tenth_of_a_pixel() -> None:
    reader, P = make_scan(0.12, seed=1)
    img = JpegReader(reader, 85)
    det = detect_fiducials(img, fiducials_mm=LMK, mark=FiducialMark(kind="dot", diameter_mm=1.2))
    assert sorted(det) == sorted(LMK), det.missing
    e = errors_px(det, P)
    assert np.sqrt(np.mean(e**2)) < 0.1  # requirement 0.3 px RMS; measured ~0.04
    assert det.pixel_size_mm == pytest.approx(0.12, rel=2e-3)  # shrinkage is 0.05-0.1 %
    assert det.scan_rotation_deg == 0
    assert all(d.found and d.sigma_px is not None for d in det.diagnostics)


def test_120um_whole_array_and_memmap(tmp_path: Any) -> None:
    reader, P = make_scan(0.12, seed=2, bit_depth=16)
    whole = reader.read(0, reader.shape[0], 0, reader.shape[1])
    mm = np.lib.format.open_memmap(
        tmp_path / "scan.npy", mode="w+", dtype=np.uint16, shape=whole.shape
    )
    mm[:] = whole
    mm.flush()
    ro = np.load(tmp_path / "scan.npy", mmap_mode="r")
    det = detect_fiducials(ArrayWindowReader(ro), fiducials_mm=LMK, pixel_size_mm=0.12, mark=DOT)
    det2 = detect_fiducials(whole, fiducials_mm=LMK, pixel_size_mm=0.12, mark=DOT)
    assert dict(det) == dict(det2)
    colour = detect_fiducials(
        np.dstack([whole] * 3), fiducials_mm=LMK, pixel_size_mm=0.12, mark=DOT
    )  # channels are averaged
    assert_allclose([colour[k] for k in LMK], [det[k] for k in LMK], atol=1e-6)
    assert np.sqrt(np.mean(errors_px(det, P) ** 2)) < 0.1
    # Only the windows about the marks are read, not the scan.
    assert det.pixels_read < 0.1 * whole.size


@pytest.mark.parametrize(
    ("kind", "polarity"),
    [
        ("dot", "bright"),
        ("cross", "dark"),
        ("cross", "bright"),
        ("ring_dot", "dark"),
        ("ring_dot", "bright"),
    ],
)
def test_mark_kinds_and_polarities_120um(kind: str, polarity: str) -> None:
    mark = FiducialMark(kind=kind, diameter_mm=1.2)  # type: ignore[arg-type]
    reader, P = make_scan(0.12, mark=mark, polarity=polarity, seed=3)
    # The default templates (1 mm dot, cross, ring, either polarity) across the scale bracket.
    det = detect_fiducials(JpegReader(reader, 90), fiducials_mm=LMK)
    assert sorted(det) == sorted(LMK), det.missing
    assert np.sqrt(np.mean(errors_px(det, P) ** 2)) < 0.3
    assert {d.polarity for d in det.diagnostics} == {polarity}


@pytest.mark.parametrize(
    ("kind", "polarity", "known_scale"),
    [("ring_dot", "bright", False), ("cross", "dark", True)],
)
def test_20um_windowed_scan(kind: str, polarity: str, known_scale: bool) -> None:
    mark = FiducialMark(kind=kind, diameter_mm=1.0)  # type: ignore[arg-type]
    reader, P = make_scan(
        0.02, mark=mark, polarity=polarity, seed=4, rotation_deg=-0.7, offset_mm=(-2.0, 1.5)
    )
    det = detect_fiducials(
        JpegReader(reader, 90),
        fiducials_mm=LMK,
        mark=mark,
        pixel_size_mm=0.02 if known_scale else None,
    )
    assert sorted(det) == sorted(LMK), det.missing
    assert np.sqrt(np.mean(errors_px(det, P) ** 2)) < 0.3  # measured ~0.02-0.05
    n = reader.shape[0] * reader.shape[1]
    assert det.pixels_read < (0.08 if known_scale else 0.2) * n


def test_scan_rotated_90_deg() -> None:
    reader, P = make_scan(0.12, seed=5, scan_rotation_deg=90)
    det = detect_fiducials(reader, fiducials_mm=LMK, mark=DOT, scan_rotation_deg=90)
    assert sorted(det) == sorted(LMK)
    assert np.sqrt(np.mean(errors_px(det, P) ** 2)) < 0.1
    # The LMK layout is symmetric under 90 deg to 0.07 mm: relabelled marks fit an affine
    # nearly as well, so letting the detector choose is refused rather than guessed.
    with pytest.raises(DegenerateConfiguration, match="scan_rotation_deg"):
        detect_fiducials(reader, fiducials_mm=LMK, mark=DOT, scan_rotation_deg=None)
    # A camera without mark 8 is not symmetric: under any other rotation one label falls on
    # the empty corner, so 90 deg finds the most marks and is chosen.
    seven = {k: v for k, v in LMK.items() if k != "8"}
    reader7, _ = make_scan(0.12, seed=5, scan_rotation_deg=90, omit=("8",))
    auto = detect_fiducials(
        reader7, fiducials_mm=seven, mark=DOT, scan_rotation_deg=None, pixel_size_mm=0.12
    )
    assert auto.scan_rotation_deg == 90
    assert sorted(auto) == sorted(seven)
    assert_allclose([auto[k] for k in seven], [det[k] for k in seven], atol=1e-9)


def test_rotation_ambiguity_is_refused() -> None:
    # A perfectly symmetric layout cannot tell 0 from 90 deg.
    sym = {"a": (110, 0), "b": (0, 110), "c": (-110, 0), "d": (0, -110)}
    n = 2100
    P = scan_geometry(shape=(n, n), pixel_size_mm=0.12, rotation_deg=0.2)
    img = render_film_scan(shape=(n, n), pixel_from_film=P, fiducials_mm=sym, mark=DOT, noise_dn=3)
    with pytest.raises(DegenerateConfiguration, match="scan_rotation_deg"):
        detect_fiducials(
            img, fiducials_mm=sym, mark=DOT, scan_rotation_deg=None, pixel_size_mm=0.12
        )


def test_missing_mark_is_reported_not_guessed() -> None:
    reader, _ = make_scan(0.12, seed=6, omit=("3",))
    det = detect_fiducials(JpegReader(reader), fiducials_mm=LMK, mark=DOT)
    assert "3" not in det
    assert sorted(det) == sorted(set(LMK) - {"3"})
    assert "3" in det.missing
    assert det.missing["3"]
    diag = {d.mark: d for d in det.diagnostics}
    assert not diag["3"].found
    assert diag["3"].reason == det.missing["3"]
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    assert "3" in fit.missing
    assert fit.missing["3"] == det.missing["3"]
    assert fit.rejected == ()


def test_blank_scan_finds_nothing_and_the_fit_says_so() -> None:
    reader, _ = make_scan(0.12, blank=True)
    det = detect_fiducials(reader, fiducials_mm=LMK, mark=DOT)
    assert len(det) == 0
    assert set(det.missing) == set(LMK)
    assert all("min_score" in r for r in det.missing.values())
    with pytest.raises(TooFewPoints, match=r"0 of 8 fiducial marks found \(none\)"):
        fit_interior(marks_px=det, fiducials_mm=LMK)


def test_scan_with_two_visible_marks() -> None:
    reader, P = make_scan(0.12, seed=7, omit=("1", "2", "3", "4", "6", "8"))
    det = detect_fiducials(reader, fiducials_mm=LMK, mark=DOT)
    assert sorted(det) == ["5", "7"]
    assert np.sqrt(np.mean(errors_px(det, P) ** 2)) < 0.1
    with pytest.raises(TooFewPoints, match=r"2 of 8 fiducial marks found \(5, 7\)"):
        fit_interior(marks_px=det, fiducials_mm=LMK)
    # A similarity needs only two.
    sim = fit_interior(marks_px=det, fiducials_mm=LMK, kind="similarity")
    assert sim.dof == 0
    assert sim.warnings


def test_one_visible_mark_cannot_be_verified() -> None:
    reader, _ = make_scan(0.12, seed=8, omit=tuple(k for k in LMK if k != "5"))
    det = detect_fiducials(reader, fiducials_mm=LMK, mark=DOT)
    assert len(det) == 0
    assert "verify" in det.missing["5"]


# ----------------------------------------------------------------------------- any mark

# A reduced format (marks at about +-18 mm, texture inside +-20 mm) so that scans of 10 um stay
# small: the search windows (about 13 mm square) do not depend on the format, the number of
# marks does. The layout is not symmetric (so a wrong label cannot fit).
SMALL = {"1": (18.02, 17.97), "2": (-17.96, 18.03), "3": (-18.01, -17.98), "4": (17.99, -18.04)}
SMALL_PRIORS = {"max_offset_mm": 1.0, "max_rotation_deg": 1.0, "max_border_mm": 8.0}


def small_scan(
    pixel_mm: float, mark: FiducialMark, polarity: str, seed: int, **render: Any
) -> tuple[SyntheticScanReader, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = round(48.0 / pixel_mm)
    P = scan_geometry(
        shape=(n, n),
        pixel_size_mm=pixel_mm,
        rotation_deg=float(rng.uniform(-0.8, 0.8)),
        scale=(0.9996, 0.9991),
        offset_mm=(float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.8, 0.8))),
    )
    opts = {"noise_dn": 3.0, "seed": seed, "format_half_mm": 20.0, **render}
    reader = SyntheticScanReader(
        (n, n),
        {"pixel_from_film": P, "fiducials_mm": SMALL, "mark": mark, "polarity": polarity, **opts},
    )
    return reader, P


def small_errors(det: FiducialDetection, P: np.ndarray) -> np.ndarray:
    out = []
    for k in det:
        h = P @ np.array([*SMALL[k], 1.0])
        out.append(np.subtract(det[k], h[:2] / h[2]))
    return np.array(out)


@pytest.mark.parametrize(
    ("kind", "size_mm", "pixel_um", "polarity"),
    [
        ("dot", 0.5, 120, "dark"),
        ("cross", 4.0, 120, "bright"),
        ("ring", 0.5, 120, "bright"),
        ("square", 4.0, 120, "dark"),
        ("ring_dot", 0.5, 10, "bright"),
        ("cross_ring", 4.0, 10, "dark"),
        ("square", 0.5, 10, "dark"),
        ("ring", 4.0, 10, "bright"),
        ("cross_ring", 1.0, 60, "bright"),
        ("cross", 2.0, 25, "dark"),
    ],
)
def test_any_mark_without_a_template(
    kind: str, size_mm: float, pixel_um: int, polarity: str
) -> None:
    """Marks of six kinds, 0.5-4 mm, on scans of 10-120 um, dark and bright: no template, no
    size given (the sizes 0.4-5 mm are searched), every mark found to <= 0.3 px RMS (measured
    0.01-0.2 px) and reported as the kind, polarity and size it is."""
    mark = FiducialMark(kind=kind, diameter_mm=size_mm)  # type: ignore[arg-type]
    p = pixel_um / 1000
    reader, P = small_scan(p, mark, polarity, seed=pixel_um + int(10 * size_mm))
    det = detect_fiducials(
        JpegReader(reader, 90),
        fiducials_mm=SMALL,
        pixel_size_mm=p if pixel_um < 60 else None,
        **SMALL_PRIORS,  # type: ignore[arg-type]
    )
    assert sorted(det) == sorted(SMALL), det.missing
    assert np.sqrt(np.mean(small_errors(det, P) ** 2)) <= 0.3
    diag = [d for d in det.diagnostics if d.found]
    assert {d.polarity for d in diag} == {polarity}
    assert len({(d.kind, d.diameter_mm) for d in diag}) == 1  # each the scan's own mark
    if size_mm / p >= 12:  # well resolved: the size is the mark's (the kind may be another
        # of about the same outline: a square and a disc correlate to ~0.95)
        assert diag[0].diameter_mm == pytest.approx(size_mm, rel=0.25)


def test_coarse_scan_without_a_template() -> None:
    """A 240 um scan (the synthetic block's 1000 px default; 2.4 mm dots of 10 px): the size
    search starts at 3 px (smaller is noise), and templates too thin to draw are left out
    (pytest turns their 0/0 correlation warning into an error)."""
    mark = FiducialMark(kind="dot", diameter_mm=2.4)
    reader, P = make_scan(0.24, mark=mark, seed=12, extent_mm=240.0)
    det = detect_fiducials(reader, fiducials_mm=LMK)
    assert sorted(det) == sorted(LMK), det.missing
    assert np.sqrt(np.mean(errors_px(det, P) ** 2)) <= 0.3


def test_old_one_mm_templates_miss_a_large_fine_mark_that_the_search_finds() -> None:
    """The user's case: 3 mm marks at 15 um. The 1 mm templates of the three old kinds find
    no mark; the size search finds all."""
    mark = FiducialMark(kind="cross", diameter_mm=3.0)
    reader, P = small_scan(0.015, mark, "dark", seed=31)
    old = detect_fiducials(
        reader,
        fiducials_mm=SMALL,
        mark=[FiducialMark(kind=k) for k in ("dot", "cross", "ring_dot")],  # type: ignore[misc]
        pixel_size_mm=0.015,
        **SMALL_PRIORS,  # type: ignore[arg-type]
    )
    assert len(old) < len(SMALL)
    new = detect_fiducials(
        reader,
        fiducials_mm=SMALL,
        pixel_size_mm=0.015,
        **SMALL_PRIORS,  # type: ignore[arg-type]
    )
    assert sorted(new) == sorted(SMALL), new.missing
    assert np.sqrt(np.mean(small_errors(new, P) ** 2)) <= 0.3


@pytest.mark.parametrize(
    ("kind", "size_mm", "learn_um", "use_um", "polarity"),
    [("cross_ring", 3.0, 30, 12, "bright"), ("dot", 0.6, 80, 20, "dark")],
)
def test_mark_learned_from_user_marks_finds_the_other_scans(
    kind: str, size_mm: float, learn_um: int, use_um: int, polarity: str
) -> None:
    """A mark cut out at a user's measurements (truth + 0.5 px noise) on one scan finds the
    marks of another scan of the same camera at another resolution to <= 0.3 px."""
    mark = FiducialMark(kind=kind, diameter_mm=size_mm)  # type: ignore[arg-type]
    reader, P = small_scan(learn_um / 1000, mark, polarity, seed=41)
    rng = np.random.default_rng(5)
    user = {k: (P @ np.array([*v, 1.0]))[:2] + rng.normal(0.0, 0.5, 2) for k, v in SMALL.items()}
    learned = learn_mark(reader, marks_px=user, pixel_size_mm=learn_um / 1000, source="user")
    assert isinstance(learned, LearnedMark)
    assert learned.polarity == polarity
    assert learned.diameter_mm == pytest.approx(size_mm, rel=0.2)
    other, P2 = small_scan(use_um / 1000, mark, polarity, seed=43)
    det = detect_fiducials(
        JpegReader(other, 90),
        fiducials_mm=SMALL,
        mark=learned,
        **SMALL_PRIORS,  # type: ignore[arg-type]
    )
    assert sorted(det) == sorted(SMALL), det.missing
    assert {d.kind for d in det.diagnostics} == {"learned"}
    assert np.sqrt(np.mean(small_errors(det, P2) ** 2)) <= 0.3


@dataclass(frozen=True)
class FourDots:
    """A composite mark: four dots of 0.35 mm at the corners of a 1.4 mm square (no shape the
    detector knows); duck-typed for the renderer."""

    diameter_mm: float = 2.4
    kind: str = "four_dots"

    def coverage(self, dx: Any, dy: Any) -> np.ndarray:
        x, y = np.asarray(dx, dtype=float), np.asarray(dy, dtype=float)
        out = np.zeros(np.broadcast(x, y).shape, dtype=bool)
        for sx in (-0.7, 0.7):
            for sy in (-0.7, 0.7):
                out |= (x - sx) ** 2 + (y - sy) ** 2 <= 0.175**2
        return out


def test_composite_mark_is_taught_by_user_marks() -> None:
    """Four dots around the centre: the template-free search locks onto one dot of every mark
    (consistently, so the layout cannot tell; 0.7 mm = 23 px off), which is why a user's marks
    can teach the detector: cut out there, the mark is found at its centre on another scan."""
    reader, P = small_scan(0.03, FourDots(), "dark", seed=1)  # type: ignore[arg-type]
    generic = detect_fiducials(reader, fiducials_mm=SMALL, pixel_size_mm=0.03, **SMALL_PRIORS)  # type: ignore[arg-type]
    assert np.all(np.hypot(*small_errors(generic, P).T) > 20)
    rng = np.random.default_rng(2)
    user = {k: (P @ np.array([*v, 1.0]))[:2] + rng.normal(0, 0.4, 2) for k, v in SMALL.items()}
    learned = learn_mark(reader, marks_px=user, pixel_size_mm=0.03)
    other, P2 = small_scan(0.02, FourDots(), "dark", seed=3)  # type: ignore[arg-type]
    det = detect_fiducials(other, fiducials_mm=SMALL, mark=learned, **SMALL_PRIORS)  # type: ignore[arg-type]
    assert sorted(det) == sorted(SMALL), det.missing
    assert np.sqrt(np.mean(small_errors(det, P2) ** 2)) <= 0.3


def test_learned_mark_template_and_errors() -> None:
    dot = FiducialMark(kind="dot", diameter_mm=1.0)
    # A learned image of a drawn dot resamples to the drawn template at another pixel size.
    src = dot.template(0.01, supersample=8)
    lm = LearnedMark(image=src, pixel_mm=0.01, diameter_mm=1.0, polarity="dark")
    t = lm.template(0.05)
    assert t.shape == dot.template(0.05).shape
    assert np.abs(t - dot.template(0.05, supersample=8)).max() < 0.2
    assert np.corrcoef(t.ravel(), dot.template(0.05).ravel())[0, 1] > 0.98
    with pytest.raises(ShapeMismatch, match=r"mark\.image"):
        LearnedMark(image=np.zeros((4, 4)), pixel_mm=0.01, diameter_mm=1.0, polarity="dark")
    with pytest.raises(ShapeMismatch, match=r"mark\.image"):
        LearnedMark(image=np.zeros((7, 7)), pixel_mm=0.01, diameter_mm=1.0, polarity="dark")
    blank, _ = make_scan(0.12, blank=True)
    with pytest.raises(DegenerateConfiguration, match="mark 1"):
        learn_mark(blank, marks_px={"1": (1000.0, 1000.0)}, pixel_size_mm=0.12)
    with pytest.raises(ShapeMismatch, match="marks_px"):
        learn_mark(blank, marks_px={}, pixel_size_mm=0.12)
    with pytest.raises(ShapeMismatch, match="mark_size_mm"):
        detect_fiducials(blank, fiducials_mm=LMK, mark_size_mm=(2.0, 1.0))


def test_new_mark_kinds_are_point_symmetric_and_sized() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-3, 3, (2000, 2))
    for kind in ("dot", "cross", "ring_dot", "ring", "cross_ring", "square"):
        m = FiducialMark(kind=kind, diameter_mm=2.0)  # type: ignore[arg-type]
        cov = m.coverage(xy[:, 0], xy[:, 1])
        assert np.array_equal(cov, m.coverage(-xy[:, 0], -xy[:, 1])), kind
        assert cov.any(), kind
        outside = np.max(np.abs(xy), axis=1) > 1.0
        assert not cov[outside].any(), kind  # nothing beyond the diameter (square: its side)
    ring = FiducialMark(kind="ring", diameter_mm=2.0)
    assert not ring.coverage(0.0, 0.0)
    assert ring.coverage(0.95, 0.0)
    cr = FiducialMark(kind="cross_ring", diameter_mm=2.0)
    assert cr.coverage(0.0, 0.0)
    assert cr.coverage(0.5, 0.0)
    assert not cr.coverage(0.5, 0.5)
    with pytest.raises(ShapeMismatch, match=r"mark\.kind"):
        FiducialMark(kind="star", diameter_mm=1.0)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- the fit


def _hat(px: np.ndarray) -> np.ndarray:
    A = np.column_stack([np.ones(len(px)), px])
    return A @ np.linalg.solve(A.T @ A, A.T)


def test_affine_residuals_are_the_detection_errors_seen_by_the_fit() -> None:
    reader, P = make_scan(0.12, seed=9)
    det = detect_fiducials(JpegReader(reader), fiducials_mm=LMK, mark=DOT, pixel_size_mm=0.12)
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    assert fit.rejected == ()
    assert fit.dof == 10
    px = fit.marks_px
    e = errors_px(det, P)  # in the order of LMK, which is fit.names
    F = np.linalg.inv(P)
    # mm_i = F(truth_i) = F(px_i) - L e_i exactly (the truth is affine), so the least-squares
    # residuals are -(I - H) L e with H the hat matrix of the regression on (1, col, row).
    expect = -(np.eye(8) - _hat(px)) @ (e @ F[:2, :2].T)
    assert_allclose(fit.residuals_mm, expect, atol=1e-9)
    # sigma0 (px) against the RMS of the true errors: same noise, chi-square spread (dof 10).
    ratio = fit.sigma0_mm / 0.12 / np.sqrt(np.mean(e**2))
    assert 0.5 < ratio < 1.6
    assert fit.rms_px == pytest.approx(fit.rms_mm / 0.12, rel=2e-3)


def test_fit_statistics_monte_carlo() -> None:
    """200 scans' worth of marks with 0.2 px Gaussian noise: sigma0 and the normalised
    residuals follow their distributions (E[sigma0^2] = sigma^2, E[w^2] = 2 per mark)."""
    rng = np.random.default_rng(10)
    P = scan_geometry(
        shape=(2000, 2000), pixel_size_mm=0.12, rotation_deg=0.3, scale=(0.9995, 0.999)
    )
    t = truth_px(P)
    s0, w2 = [], []
    noise = rng.normal(0, 0.2, (200, 8, 2))
    for k in range(200):
        marks = {m: t[m] + noise[k, i] for i, m in enumerate(LMK)}
        fit = fit_interior(marks_px=marks, fiducials_mm=LMK, threshold_mm=None)
        s0.append(fit.sigma0_mm)
        w2.append(np.mean((fit.normalized * fit.sigma0_mm / (0.2 * 0.12)) ** 2))
    ratio = np.mean(np.square(s0)) / (0.2 * 0.12) ** 2
    assert abs(ratio - 1) < 3 * np.sqrt(2 / (200 * 10))
    # With the true sigma, w_i^2 ~ chi-square(2) for each mark, mean 2.
    assert abs(np.mean(w2) - 2) < 0.15


def test_displaced_mark_is_rejected_and_named() -> None:
    reader, _ = make_scan(0.12, seed=11, displace_mm={"6": (0.028, -0.028)})  # 40 um
    det = detect_fiducials(JpegReader(reader), fiducials_mm=LMK, mark=DOT)
    assert sorted(det) == sorted(LMK)
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    assert fit.rejected == ("6",)
    assert "6" not in fit.used
    assert len(fit.used) == 7
    i6 = fit.names.index("6")
    assert np.hypot(*fit.residuals_mm[i6]) == pytest.approx(0.040, abs=0.008)
    assert fit.rms_mm < 0.006
    assert fit.to_dict()["marks"]["6"]["status"] == "rejected"
    # The same with the 3-sigma test against an a-priori sigma of 6 um (0.05 px).
    fit3 = fit_interior(
        marks_px=det, fiducials_mm=LMK, threshold_mm=None, k_sigma=3.0, sigma_mm=0.006
    )
    assert fit3.rejected == ("6",)
    # Without that mark nothing is rejected.
    clean = fit_interior(marks_px={k: v for k, v in det.items() if k != "6"}, fiducials_mm=LMK)
    assert clean.rejected == ()


def test_four_marks_cannot_tell_which_is_wrong() -> None:
    P = scan_geometry(shape=(2000, 2000), pixel_size_mm=0.12)
    t = truth_px(P, ["5", "6", "7", "8"])
    t["5"] = t["5"] + [0.5, 0.0]  # 60 um
    fit = fit_interior(marks_px=t, fiducials_mm=LMK)
    assert fit.rejected == ()
    assert fit.warnings
    assert "none rejected" in fit.warnings[0]


def test_given_marks_reproduce_the_scan_transform() -> None:
    for kind in ("affine", "projective"):
        P = scan_geometry(
            shape=(11000, 11000),
            pixel_size_mm=0.021,
            rotation_deg=-1.1,
            scale=(0.9993, 1.0004),
            offset_mm=(3.0, 2.0),
        )
        fit = fit_interior(marks_px=truth_px(P), fiducials_mm=LMK, kind=kind)  # type: ignore[arg-type]
        F = np.linalg.inv(P)
        assert_allclose(
            fit.film_from_pixel / fit.film_from_pixel[2, 2], F / F[2, 2], rtol=1e-9, atol=1e-12
        )
        assert fit.rms_mm < 1e-9


def test_fit_minimum_marks_and_bad_input() -> None:
    P = scan_geometry(shape=(2000, 2000), pixel_size_mm=0.12)
    t = truth_px(P)
    with pytest.raises(TooFewPoints, match=r"3 of 8 .*\(1, 2, 3\).*projective.*at least 4"):
        fit_interior(marks_px={k: t[k] for k in "123"}, fiducials_mm=LMK, kind="projective")
    with pytest.raises(TooFewPoints, match=r"similarity.*at least 2"):
        fit_interior(marks_px={"1": t["1"]}, fiducials_mm=LMK, kind="similarity")
    with pytest.raises(ShapeMismatch, match="9"):
        fit_interior(marks_px={**t, "9": (1.0, 2.0)}, fiducials_mm=LMK)
    with pytest.raises(NonFiniteInput):
        fit_interior(marks_px={**t, "1": (np.nan, 2.0)}, fiducials_mm=LMK)
    with pytest.raises(DegenerateConfiguration, match="marks 1, 2, 3"):
        fit_interior(  # three measured marks on one line
            marks_px={"1": (0.0, 0.0), "2": (10.0, 0.0), "3": (20.0, 0.0)},
            fiducials_mm={"1": (0, 0), "2": (1, 1), "3": (2, 5)},
        )


# ----------------------------------------------------------------------------- orientation


def _seed_distortion() -> RadialTableDistortion:
    return RadialTableDistortion.symmetric(
        radius_mm=RADII, distortion_um=MEAN_UM, interpolation="cubic"
    )


@settings(max_examples=40, deadline=None)
@given(
    angle=st.floats(-3, 3),
    sx=st.floats(0.998, 1.002),
    sy=st.floats(0.998, 1.002),
    pixel=st.floats(0.005, 0.12),
    kind=st.sampled_from(["affine", "projective"]),
    seed=st.integers(0, 2**31),
)
def test_round_trip_pixel_mm_pixel(
    angle: float, sx: float, sy: float, pixel: float, kind: str, seed: int
) -> None:
    n = int(240 / pixel)
    P = scan_geometry(shape=(n, n), pixel_size_mm=pixel, rotation_deg=angle, scale=(sx, sy))
    if kind == "projective":
        P = P.copy()
        P[2, :2] = [1e-8, -2e-8]
    io = InteriorOrientation(
        camera_kind="film",
        transform_kind=kind,
        film_from_pixel=np.linalg.inv(P),
        principal_point_mm=PPA,
        distortion=_seed_distortion(),
        image_size=(n, n),
    )
    rng = np.random.default_rng(seed)
    px = rng.uniform(0, n, (500, 2))
    mm = io.pixel_to_ideal_mm(px)
    assert_allclose(io.ideal_mm_to_pixel(mm), px, atol=1e-6, rtol=0)
    # Independent composition: OpenCV's homography, then the table correction about the PPA.
    film = cv2.perspectiveTransform(px[None], io.film_from_pixel)[0]
    expect = np.asarray(PPA) + _seed_distortion().to_ideal(film - PPA)
    assert_allclose(mm, expect, atol=1e-9)


def test_distortion_correction_is_applied_about_the_ppa() -> None:
    P = scan_geometry(shape=(2000, 2000), pixel_size_mm=0.12)
    io = InteriorOrientation(
        camera_kind="film",
        transform_kind="affine",
        film_from_pixel=np.linalg.inv(P),
        principal_point_mm=PPA,
        distortion=_seed_distortion(),
    )
    # A point 80 mm from the PPA along x: the table says dr(80) = -3 um (measured inside), so
    # the ideal point lies 3 um further out (to first order, the slope at 80 mm is small).
    film = np.array([[PPA[0] + 80.0, PPA[1]]])
    px = io.film_mm_to_pixel(film)
    ideal = io.pixel_to_ideal_mm(px)
    assert ideal[0, 0] - film[0, 0] == pytest.approx(0.003, abs=2e-4)
    assert ideal[0, 1] == pytest.approx(PPA[1], abs=1e-9)


def test_digital_camera() -> None:
    w, h, p = 6000, 4000, 0.0039
    dist = BrownDistortion(k1=-2e-5, p1=1e-6)
    io = InteriorOrientation.digital(
        width=w, height=h, pixel_size_mm=p, principal_point_mm=(0.01, -0.02), distortion=dist
    )
    px = np.array([[0.0, 0.0], [w / 2, h / 2], [w, h], [123.4, 3456.7]])
    film = io.pixel_to_film_mm(px)
    assert_allclose(film[:, 0], (px[:, 0] - w / 2) * p, atol=1e-12)
    assert_allclose(film[:, 1], (h / 2 - px[:, 1]) * p, atol=1e-12)
    rng = np.random.default_rng(12)
    q = rng.uniform([0, 0], [w, h], (1000, 2))
    assert_allclose(io.ideal_mm_to_pixel(io.pixel_to_ideal_mm(q)), q, atol=1e-6, rtol=0)
    assert io.mm_per_pixel == pytest.approx(p, rel=1e-12)


def test_serialisation_round_trip() -> None:
    reader, _ = make_scan(0.12, seed=13)
    det = detect_fiducials(reader, fiducials_mm=LMK, mark=DOT, pixel_size_mm=0.12)
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    io = InteriorOrientation.from_fit(
        fit,
        principal_point_mm=PPA,
        distortion=_seed_distortion(),
        image_size=(reader.shape[1], reader.shape[0]),
    )
    back = InteriorOrientation.from_dict(
        json.loads(json.dumps(io.to_dict())), distortion=_seed_distortion()
    )
    assert np.array_equal(back.film_from_pixel, io.film_from_pixel)
    assert back.principal_point_mm == io.principal_point_mm
    assert back.image_size == io.image_size
    assert back.transform_kind == "affine"
    px = np.array([[10.0, 20.0], [1500.5, 999.25]])
    assert np.array_equal(back.pixel_to_ideal_mm(px), io.pixel_to_ideal_mm(px))
    report = json.loads(json.dumps(fit.to_dict()))
    assert set(report["marks"]) == set(LMK)
    assert report["kind"] == "affine"
    with pytest.raises(ShapeMismatch, match="keys"):
        InteriorOrientation.from_dict({"camera_kind": "film"})


# ----------------------------------------------------------------------------- mask


def test_feature_mask_hides_marks_and_border() -> None:
    reader, P = make_scan(0.12, seed=14)
    io = InteriorOrientation(
        camera_kind="film",
        transform_kind="affine",
        film_from_pixel=np.linalg.inv(P),
        image_size=(reader.shape[1], reader.shape[0]),
    )
    d = 4
    mask = feature_mask(
        interior=io, fiducials_mm=LMK, downscale=d, fiducial_radius_mm=3.0, margin_mm=2.0
    )
    assert mask.dtype == np.uint8
    assert mask.shape == (-(-reader.shape[0] // d),) * 2
    assert set(np.unique(mask)) == {0, 255}

    def at(x: float, y: float) -> int:
        c, r = (P @ [x, y, 1.0])[:2] / d
        return int(mask[int(r), int(c)])

    assert at(0, 0) == 255
    assert at(100, -100) == 255
    assert at(*LMK["3"]) == 0  # the mark's disc
    assert at(LMK["3"][0], LMK["3"][1] - 2.5) == 0
    assert at(LMK["3"][0] + 5, LMK["3"][1] - 3.5) == 255  # beside it, inside the area
    assert at(0, 109) == 0  # the hull (y ~ 110) shrunk by 2 mm
    assert at(0, 107) == 255
    assert at(0, -118) == 0  # the data strip
    # The kept area: the shrunk 220 mm square less the eight discs, in mask pixels.
    area = (219.99 - 4) ** 2 - 8 * np.pi * 9 + 5 * 0.5 * np.pi * 9  # half discs at the edges
    kept = np.count_nonzero(mask) * (0.12 * d) ** 2
    assert kept == pytest.approx(area, rel=0.02)


def test_feature_mask_digital_and_errors() -> None:
    io = InteriorOrientation.digital(width=400, height=300, pixel_size_mm=0.01)
    assert np.all(feature_mask(interior=io) == 255)
    area = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    m = feature_mask(interior=io, area_mm=area, margin_mm=0.0)
    assert np.count_nonzero(m) == 200 * 200
    with pytest.raises(DegenerateConfiguration, match="margin_mm"):
        feature_mask(interior=io, area_mm=area, margin_mm=1.5)
    with pytest.raises(ShapeMismatch, match="downscale"):
        feature_mask(interior=io, downscale=0)


# ----------------------------------------------------------------------------- inputs


class _BadReader:
    shape = (3000, 3000)

    def read(self, row0: int, row1: int, col0: int, col1: int) -> np.ndarray:
        return np.zeros((5, 5), dtype=np.uint8)


def test_bad_images_and_options_are_named() -> None:
    with pytest.raises(ShapeMismatch, match=r"read\(.*returned shape"):
        detect_fiducials(_BadReader(), fiducials_mm=LMK)
    with pytest.raises(ShapeMismatch, match="image"):
        detect_fiducials("scan.tif", fiducials_mm=LMK)
    with pytest.raises(ShapeMismatch, match="too small"):
        detect_fiducials(np.zeros((8, 8)), fiducials_mm=LMK)
    with pytest.raises(ShapeMismatch, match="scan_rotation_deg"):
        detect_fiducials(np.zeros((100, 100)), fiducials_mm=LMK, scan_rotation_deg=45)
    with pytest.raises(ShapeMismatch, match="pixel_size_mm"):
        detect_fiducials(np.zeros((100, 100)), fiducials_mm=LMK, pixel_size_mm=-1.0)
    with pytest.raises(NonFiniteInput, match="fiducials_mm"):
        detect_fiducials(np.zeros((100, 100)), fiducials_mm={"1": (np.inf, 0), "2": (0, 1)})
    with pytest.raises(ShapeMismatch, match=r"mark\.line_width_mm"):
        FiducialMark(kind="cross", diameter_mm=1.0, line_width_mm=0.6)
