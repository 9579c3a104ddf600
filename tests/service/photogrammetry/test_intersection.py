"""Forward intersection: noise-free truth, OpenCV's triangulatePoints, honest statistics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from service.photogrammetry.collinearity import project
from service.photogrammetry.errors import DegenerateConfiguration, ShapeMismatch, TooFewPoints
from service.photogrammetry.intersection import intersect
from service.photogrammetry.rotation import cam_from_world_from_rotation, rotation_matrix

F = 152.0


def _block(rng: np.random.Generator, n: int, images: int = 3):  # type: ignore[no-untyped-def]
    C = np.column_stack([np.arange(images) * 400.0, np.zeros(images), np.full(images, 1000.0)])
    R = rotation_matrix(
        rng.normal(0, 0.02, images), rng.normal(0, 0.02, images), rng.normal(0, 0.02, images)
    )
    X = rng.uniform([-100, -300, -50], [(images - 1) * 400 + 100, 300, 50], (n, 3))
    pi = np.repeat(np.arange(n), images)
    ii = np.tile(np.arange(images), n)
    xy = project(object_xyz=X[pi], position=C[ii], rotation=R[ii], focal_mm=F)
    return C, R, X, pi, ii, xy


def test_noise_free_is_exact() -> None:
    rng = np.random.default_rng(1)
    C, R, X, pi, ii, xy = _block(rng, 500)
    res = intersect(image_mm=xy, point_index=pi, image_index=ii, position=C, rotation=R, focal_mm=F)
    assert_allclose(res.points, X, atol=1e-8)
    assert res.sigma0_pooled < 1e-9
    assert np.all(res.dof == 3)


def test_against_opencv_two_views() -> None:
    rng = np.random.default_rng(2)
    C, R, _X, pi, ii, xy = _block(rng, 200, images=2)
    xy = xy + rng.normal(0, 0.004, xy.shape)
    res = intersect(image_mm=xy, point_index=pi, image_index=ii, position=C, rotation=R, focal_mm=F)
    Ps = []
    for k in range(2):
        R_cw = cam_from_world_from_rotation(R[k])
        Ps.append(np.column_stack([R_cw, -R_cw @ C[k]]))
    # Normalised camera coordinates, OpenCV's y down: (x'/f, -y'/f).
    uv = [np.column_stack([xy[ii == k, 0] / F, -xy[ii == k, 1] / F]).T for k in range(2)]
    Xh = cv2.triangulatePoints(Ps[0], Ps[1], uv[0], uv[1])
    Xcv = (Xh[:3] / Xh[3]).T
    # The DLT minimises an algebraic error, we the image residuals: they agree to a fraction of
    # the point's precision (a few cm here), and exactly on noise-free data (above).
    sig = np.sqrt(res.covariance.diagonal(axis1=1, axis2=2))
    assert np.all(np.abs(res.points - Xcv) < 0.2 * sig + 1e-6)


def test_statistics_are_honest() -> None:
    """sigma0 recovers the noise and the covariance predicts the Monte-Carlo spread."""
    rng = np.random.default_rng(3)
    C, R, X, pi, ii, xy = _block(rng, 20)
    sigma = 0.005
    trials = 200
    errors = np.empty((trials, 20, 3))
    s0 = np.empty(trials)
    for t in range(trials):
        res = intersect(
            image_mm=xy + rng.normal(0, sigma, xy.shape),
            point_index=pi,
            image_index=ii,
            position=C,
            rotation=R,
            focal_mm=F,
            weights=np.full(len(pi), 1 / sigma**2),
        )
        errors[t] = res.points - X
        s0[t] = res.sigma0_pooled
    assert abs(s0.mean() - 1.0) < 0.10
    predicted = np.sqrt(res.cofactor.diagonal(axis1=1, axis2=2))  # a priori, sigma known
    observed = errors.std(axis=0)
    ratio = observed / predicted
    assert abs(np.median(ratio) - 1) < 0.15
    assert np.all(np.abs(ratio.mean(axis=0) - 1) < 0.15)


def test_errors_name_the_point() -> None:
    rng = np.random.default_rng(4)
    C, R, _X, pi, ii, xy = _block(rng, 5)
    keep = ~((pi == 3) & (ii > 0))  # point 3 only in image 0
    with pytest.raises(TooFewPoints, match="point 3"):
        intersect(
            image_mm=xy[keep],
            point_index=pi[keep],
            image_index=ii[keep],
            position=C,
            rotation=R,
            focal_mm=F,
        )
    # Two observations of point 2 in the same image are not an intersection (PITFALLS.md).
    sel = ~((pi == 2) & (ii == 2))
    ii2 = ii[sel].copy()
    ii2[(pi[sel] == 2)] = 0
    with pytest.raises(TooFewPoints, match="point 2"):
        intersect(
            image_mm=xy[sel],
            point_index=pi[sel],
            image_index=ii2,
            position=C,
            rotation=R,
            focal_mm=F,
        )
    with pytest.raises(ShapeMismatch, match="point_index"):
        intersect(
            image_mm=xy, point_index=pi[:-1], image_index=ii, position=C, rotation=R, focal_mm=F
        )


def test_parallel_rays_are_degenerate() -> None:
    C = np.array([[0.0, 0, 1000], [0.0, 0, 900]])  # one above the other, on the ray
    R = np.stack([np.eye(3), np.eye(3)])
    xy = np.array([[0.0, 0.0], [0.0, 0.0]])
    with pytest.raises(DegenerateConfiguration, match="point 0"):
        intersect(
            image_mm=xy,
            point_index=np.array([0, 0]),
            image_index=np.array([0, 1]),
            position=C,
            rotation=R,
            focal_mm=F,
        )


def test_point_behind_an_image_is_named() -> None:
    C = np.array([[0.0, 0, 1000], [400.0, 0, 1000]])
    R = np.stack([np.eye(3), np.eye(3)])
    X = np.array([200.0, 0, 1500])  # above both cameras: rays meet behind them
    xy = project(object_xyz=np.stack([X, X]), position=C, rotation=R, focal_mm=F, allow_behind=True)
    with pytest.raises(DegenerateConfiguration, match="point 0: lies behind"):
        intersect(
            image_mm=xy,
            point_index=np.array([0, 0]),
            image_index=np.array([0, 1]),
            position=C,
            rotation=R,
            focal_mm=F,
        )


# -- consensus of the rays of one point (intersect_consensus) ---------------------------------


def _rays(seed: int, k: int = 4):  # type: ignore[no-untyped-def]
    from service.photogrammetry.rotation import rotation_matrix

    rng = np.random.default_rng(seed)
    C = np.column_stack([np.arange(k) * 600.0, rng.normal(0, 50, k), np.full(k, 1000.0)])
    R = np.stack([rotation_matrix(*rng.normal(0, 0.02, 3)) for _ in range(k)])
    X = np.array([900.0, 100.0, 20.0])

    def proj(P: np.ndarray, i: int) -> np.ndarray:
        q = R[i].T @ (P - C[i])
        return -150.0 * q[:2] / q[2]

    xy = np.array([proj(X, i) for i in range(k)]) + rng.normal(0, 0.003, (k, 2))
    return C, R, X, xy, proj


@pytest.mark.parametrize("seed", range(5))
def test_consensus_names_the_wrong_ray_of_three(seed: int) -> None:
    """The report's case: two good rays and one measurement of another target 30 m away:
    the wrong ray is left out (not a good one), the point comes from the two good rays."""
    from service.photogrammetry.intersection import intersect_consensus

    C, R, X, xy, proj = _rays(seed, 3)
    bad = xy.copy()
    bad[seed % 3] = proj(X + np.array([25.0, 18.0, 0.0]), seed % 3)
    r = intersect_consensus(
        image_mm=bad,
        image_index=np.arange(3),
        position=C,
        rotation=R,
        focal_mm=150.0,
        sigma_mm=0.005,
    )
    assert r.status == "consensus"
    assert r.outliers.tolist() == [seed % 3]
    assert r.point is not None
    assert np.linalg.norm(r.point - X) < 0.5
    assert r.statistic[seed % 3] > r.threshold


def test_consensus_of_good_rays_keeps_all_and_the_statistic_is_chi2() -> None:
    """Good rays: all kept; the leave-one-out statistic is chi^2(2): over 200 seeded sets its
    mean is 2 within 15 % (800 values, 4 per set and correlated: 400 sets gave 1.91)."""
    from service.photogrammetry.intersection import intersect_consensus

    stats = []
    for seed in range(200):
        C, R, _X, xy, _ = _rays(seed, 4)
        r = intersect_consensus(
            image_mm=xy,
            image_index=np.arange(4),
            position=C,
            rotation=R,
            focal_mm=150.0,
            sigma_mm=0.003,
        )
        if r.status == "consensus" and r.inliers.all():
            stats.extend(r.statistic.tolist())
    assert len(stats) > 0.95 * 800
    assert np.mean(stats) == pytest.approx(2.0, rel=0.15)


def test_two_rays_that_disagree_have_no_consensus_and_two_that_agree_are_untested() -> None:
    from service.photogrammetry.intersection import intersect_consensus

    C, R, X, xy, proj = _rays(1, 2)
    kw = dict(image_index=np.arange(2), position=C, rotation=R, focal_mm=150.0, sigma_mm=0.005)
    r = intersect_consensus(image_mm=xy, **kw)  # type: ignore[arg-type]
    assert r.status == "two_rays"
    assert r.inliers.all()
    bad = xy.copy()
    bad[1] = proj(X + np.array([0.0, 30.0, 0.0]), 1)  # across the base: a y-parallax
    r = intersect_consensus(image_mm=bad, **kw)  # type: ignore[arg-type]
    assert r.status == "no_consensus"
    assert r.point is None
    assert not r.inliers.any()


# -- a measured point: consensus, floor, intersection of the kept rays (intersect_measured) ---


@pytest.mark.parametrize("seed", range(5))
def test_measured_point_drops_and_names_a_planted_blunder(seed: int) -> None:
    """4 rays of 3 um noise (sigma 5 um), one of them measuring a target 20 m away: that ray
    and only it is dropped and named; the point from the other three is within 0.3 m of the
    truth (3 um at 1:6700 is 2 cm; 0.3 m allows for the 600 m base)."""
    from service.photogrammetry.intersection import intersect_measured

    C, R, X, xy, proj = _rays(seed, 4)
    bad = xy.copy()
    j = seed % 4
    bad[j] = proj(X + np.array([20.0, -12.0, 0.0]), j)
    r = intersect_measured(
        image_mm=bad,
        image_index=np.arange(4),
        position=C,
        rotation=R,
        focal_mm=150.0,
        sigma_mm=0.005,
    )
    assert r.status == "consensus"
    assert r.dropped.tolist() == [j]
    assert r.kept.tolist() == [k != j for k in range(4)]
    assert r.point is not None
    assert r.cofactor is not None
    assert np.linalg.norm(r.point - X) < 0.3
    assert r.consensus.statistic[j] > r.consensus.threshold


@pytest.mark.parametrize("seed", range(5))
def test_measured_point_without_blunder_drops_nothing(seed: int) -> None:
    from service.photogrammetry.intersection import intersect_consensus, intersect_measured

    C, R, X, xy, _ = _rays(seed, 4)
    kw = dict(image_index=np.arange(4), position=C, rotation=R, focal_mm=150.0, sigma_mm=0.005)
    r = intersect_measured(image_mm=xy, **kw)  # type: ignore[arg-type]
    assert r.dropped.size == 0
    assert r.kept.all()
    assert r.point is not None
    assert np.linalg.norm(r.point - X) < 0.3
    # all rays kept: the consensus's own intersection
    c = intersect_consensus(image_mm=xy, **kw)  # type: ignore[arg-type]
    assert c.point is not None
    assert np.array_equal(r.point, c.point)


def test_measured_point_keeps_a_ray_within_the_floor() -> None:
    """A ray 30 um off across the base (6 sigma, dropped by its test; 36 um from the
    intersection of the others) is kept with a floor of 50 um: the point is then the
    intersection of all four rays (not the consensus's of three)."""
    from service.photogrammetry.intersection import intersect, intersect_measured

    C, R, _X, xy, _ = _rays(3, 4)
    bad = xy.copy()
    bad[2] += [0.0, 0.03]
    kw = dict(image_index=np.arange(4), position=C, rotation=R, focal_mm=150.0, sigma_mm=0.005)
    strict = intersect_measured(image_mm=bad, **kw)  # type: ignore[arg-type]
    assert strict.dropped.tolist() == [2]
    assert strict.consensus.residual_mm[2] < 0.05
    lenient = intersect_measured(image_mm=bad, floor_mm=0.05, **kw)  # type: ignore[arg-type]
    assert lenient.dropped.size == 0
    assert lenient.kept.all()
    assert lenient.consensus.outliers.tolist() == [2]  # the test still names it
    every = intersect(
        image_mm=bad,
        point_index=np.zeros(4, dtype=np.int64),
        image_index=np.arange(4),
        position=C,
        rotation=R,
        focal_mm=150.0,
        weights=np.full(4, 1 / 0.005**2),
    )
    assert lenient.point is not None
    assert_allclose(lenient.point, every.points[0], atol=1e-9)


def test_measured_point_of_two_disagreeing_rays_is_not_intersected() -> None:
    from service.photogrammetry.intersection import intersect_measured

    C, R, X, xy, proj = _rays(1, 2)
    bad = xy.copy()
    bad[1] = proj(X + np.array([0.0, 30.0, 0.0]), 1)
    r = intersect_measured(
        image_mm=bad, image_index=np.arange(2), position=C, rotation=R, focal_mm=150.0,
        sigma_mm=0.005, floor_mm=0.001,
    )  # fmt: skip
    assert r.status == "no_consensus"
    assert r.point is None
    assert r.cofactor is None
    assert not r.kept.any()
    assert r.dropped.size == 0
    with pytest.raises(TooFewPoints):
        intersect_measured(
            image_mm=xy, image_index=np.zeros(2, dtype=np.int64), position=C, rotation=R,
            focal_mm=150.0, sigma_mm=0.005,
        )  # fmt: skip


def test_no_consensus_reason_names_the_images_of_the_rays() -> None:
    """The reason a point's rays have no consensus (the absolute stage's warning), for two
    rays that disagree, rays of which no two agree, and equally large agreeing sets."""
    from service.photogrammetry.intersection import RayConsensus, intersect_consensus

    C, R, X, xy, proj = _rays(1, 2)
    bad = xy.copy()
    bad[1] = proj(X + np.array([0.0, 30.0, 0.0]), 1)
    kw = dict(image_index=np.arange(2), position=C, rotation=R, focal_mm=150.0, sigma_mm=0.005)
    r = intersect_consensus(image_mm=bad, **kw)  # type: ignore[arg-type]
    assert r.no_consensus_reason(["a.tif", "b.tif"]) == (
        "its 2 rays (images 'a.tif', 'b.tif') disagree: no test can say which measurement is wrong"
    )
    empty = np.zeros(0)

    def consensus(status: str, candidates: tuple[tuple[int, ...], ...] = ()) -> RayConsensus:
        return RayConsensus(
            status,  # type: ignore[arg-type]
            np.zeros(3, bool),
            np.zeros(0, np.int64),
            None,
            None,
            empty,
            empty,
            5.99,
            candidates,
        )

    three = ["a", "b", "c"]
    assert consensus("no_consensus").no_consensus_reason(three) == (
        "its 3 rays (images 'a', 'b', 'c') have no consensus: no two of them agree"
    )
    assert consensus("ambiguous", ((0, 1), (1, 2))).no_consensus_reason(three) == (
        "its 3 rays (images 'a', 'b', 'c') have no consensus: equally large sets agree "
        "('a'+'b'; 'b'+'c'), the data cannot tell which measurement is wrong"
    )
