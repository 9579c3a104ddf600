"""Fiducial detection on synthetic scans with known truth (scans.py in this folder)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.fiducials import (
    ArrayWindowReader,
    FiducialDetection,
    FiducialMark,
    LearnedMark,
    detect_fiducials,
    learn_mark,
)
from service.photogrammetry.interior import fit_interior
from service.synthetic.scan import (
    SyntheticScanReader,
    render_film_scan,
    scan_geometry,
)

# The seed's LMK 15 no. 263790 A protocol: fiducials and PPA (tests/data).
from tests.lmk15 import LMK
from tests.service.photogrammetry.scans import DOT, JpegReader, errors_px, make_scan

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
