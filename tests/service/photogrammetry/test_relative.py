"""Tests of service.photogrammetry.relative (relative orientation without initial values).

References: seeded synthetic stereo pairs with known truth (built with the collinearity
equations of :mod:`.collinearity`, not with anything of :mod:`.relative`), OpenCV's
``findEssentialMat`` + ``recoverPose``, pycolmap's ``estimate_relative_pose`` +
``refine_relative_pose``, a two-view bundle adjustment with ``scipy.optimize.least_squares``
in its own parameterisation, and Monte-Carlo runs for sigma0 and the covariance.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from service.photogrammetry.collinearity import image_to_object, project
from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NoConvergence,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.intersection import intersect
from service.photogrammetry.relative import RelativeOrientationResult, relative_orientation
from service.photogrammetry.rotation import angles_from_matrix, rotation_matrix

F_MM = 152.0
HALF_FORMAT = 115.0  # 23 cm x 23 cm aerial format
FLIP = np.diag([1.0, -1.0, -1.0])  # image space <-> OpenCV / COLMAP camera frame
KINDS = ["normal", "convergent", "diagonal"]


@dataclasses.dataclass
class Pair:
    left: np.ndarray
    right: np.ndarray
    R: np.ndarray  # right image's rotation in the model frame (true)
    b: np.ndarray  # unit base in the model frame (true)
    model: np.ndarray  # true points in the model frame (base length 1)
    points: np.ndarray  # true object points (m)
    CL: np.ndarray
    RL: np.ndarray
    length: float  # true base length (m)


def make_pair(
    rng: np.random.Generator,
    n: int,
    kind: str = "normal",
    *,
    H: float | None = None,
    relief: float = 0.1,
    tilt_deg: float = 5.0,
    focal: tuple[float, float] = (F_MM, F_MM),
    pp: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0)),
) -> Pair:
    """A synthetic aerial stereo pair (noise-free image coordinates, mm).

    ``normal``: the aerial normal case, 60 % forward overlap, flying height 1000-3000 m,
    omega/phi of both images up to ``tilt_deg``, any kappa of the left image and the right one
    within +-10 deg of it, small deviations of the base from the flight line.
    ``convergent``: both images tilted by about 20 deg towards each other.
    ``diagonal``: a base along neither axis, with a height step.
    Relief: object heights uniform in ``+-relief * H``.
    """
    H = float(rng.uniform(1000.0, 3000.0)) if H is None else H
    cover = H / focal[0] * 2 * HALF_FORMAT
    B = 0.4 * cover
    t = np.deg2rad(tilt_deg)
    omL, phL, omR, phR = rng.uniform(-t, t, 4)
    kaL = rng.uniform(-np.pi, np.pi)
    kaR = kaL + rng.uniform(-np.deg2rad(10.0), np.deg2rad(10.0))
    CL = np.array([0.0, 0.0, H])
    if kind == "normal":
        CR = np.array([B, rng.uniform(-0.05, 0.05) * B, H * (1 + rng.uniform(-0.02, 0.02))])
    elif kind == "convergent":
        CL = np.array([-0.75 * B, 0.0, H])
        CR = np.array([0.75 * B, 0.0, H])
        phL, phR = -np.deg2rad(20.0) + phL / 2, np.deg2rad(20.0) + phR / 2
        kaL = rng.uniform(-0.1, 0.1)
        kaR = kaL + rng.uniform(-np.deg2rad(10.0), np.deg2rad(10.0))
    elif kind == "diagonal":
        CR = np.array([0.5 * B, 0.8 * B, H + 0.1 * B])
    else:
        raise AssertionError(kind)
    RL = rotation_matrix(omL, phL, kaL)
    RR = rotation_matrix(omR, phR, kaR)
    m = 20 * n + 100
    xy = rng.uniform(-HALF_FORMAT, HALF_FORMAT, (m, 2)) + np.asarray(pp[0])
    Z = rng.uniform(-relief, relief, m) * H
    X = image_to_object(
        image_mm=xy, Z=Z, position=CL, rotation=RL, focal_mm=focal[0], principal_point_mm=pp[0]
    )
    xr = project(
        object_xyz=X,
        position=CR,
        rotation=RR,
        focal_mm=focal[1],
        principal_point_mm=pp[1],
        allow_behind=True,
    )
    ok = (np.abs(xr - np.asarray(pp[1])).max(axis=1) < HALF_FORMAT) & (((X - CR) @ RR)[:, 2] < 0)
    sel = np.flatnonzero(ok)[:n]
    assert sel.size == n
    X = X[sel]
    xl = project(
        object_xyz=X, position=CL, rotation=RL, focal_mm=focal[0], principal_point_mm=pp[0]
    )
    base = CR - CL
    length = float(np.linalg.norm(base))
    return Pair(
        left=xl,
        right=xr[sel],
        R=RL.T @ RR,
        b=RL.T @ base / length,
        model=(X - CL) @ RL / length,
        points=X,
        CL=CL,
        RL=RL,
        length=length,
    )


def _err(a: Any, b: Any) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max())


def _all_solutions(res: RelativeOrientationResult) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(res.rotation, res.position), *res.alternatives]


def _rot_angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def _from_cv(R_cv: np.ndarray, t_cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV/COLMAP ``x2 = R x1 + t`` (camera frames x right, y down, z forward) -> ours.

    Camera frame = FLIP @ image space, and X_left = R X_right + b, so
    ``R_cv = FLIP R^T FLIP`` and ``t_cv = -FLIP R^T b``.
    """
    R = FLIP @ R_cv.T @ FLIP
    b = -FLIP @ R_cv.T @ np.ravel(t_cv)
    return R, b / np.linalg.norm(b)


def _normalised_cv(xy: np.ndarray, f: float = F_MM) -> np.ndarray:
    """Our image coordinates -> OpenCV normalised coordinates (x, -y) / f."""
    return np.ascontiguousarray(np.column_stack([xy[:, 0], -xy[:, 1]]) / f)


def _rays_cv(xy: np.ndarray, f: float = F_MM) -> np.ndarray:
    r = np.column_stack([xy[:, 0], -xy[:, 1], np.full(len(xy), f)])
    return np.ascontiguousarray(r / np.linalg.norm(r, axis=1, keepdims=True))


# ----------------------------------------------------------------------------- noise-free


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n", [6, 7, 8, 100])
@pytest.mark.parametrize("seed", [0, 1])
def test_noise_free_recovery(kind: str, n: int, seed: int) -> None:
    rng = np.random.default_rng(1000 * seed + n)
    pair = make_pair(rng, n, kind, tilt_deg=5.0 if seed == 0 else 10.0)
    res = relative_orientation(left_mm=pair.left, right_mm=pair.right, focal_mm=F_MM)
    assert res.method == ("eight-point" if n >= 8 else "five-point")
    assert _err(res.rotation, pair.R) < 1e-9
    assert _err(res.position, pair.b) < 1e-9
    assert abs(np.linalg.norm(res.position) - 1.0) < 1e-12
    assert res.alternatives == ()
    # Model points: the true object points after the similarity transform (scale = base).
    obj = pair.CL + pair.length * res.model_points @ pair.RL.T
    assert _err(obj, pair.points) < 1e-9 * pair.CL[2]
    assert _err(res.model_points, pair.model) < 1e-9
    assert _err(res.angles, angles_from_matrix(pair.R)) < 1e-9
    assert res.dof == n - 5
    assert np.abs(res.residuals).max() < 1e-9
    assert res.sigma0 < 1e-9
    assert res.iterations >= 1


@pytest.mark.parametrize("kind", KINDS)
def test_five_points_truth_among_the_solutions(kind: str) -> None:
    rng = np.random.default_rng(55)
    for _ in range(4):
        pair = make_pair(rng, 5, kind)
        res = relative_orientation(left_mm=pair.left, right_mm=pair.right, focal_mm=F_MM)
        assert res.dof == 0
        assert np.isnan(res.sigma0)
        sols = _all_solutions(res)
        errs = [max(_err(R, pair.R), _err(b, pair.b)) for R, b in sols]
        assert min(errs) < 1e-9
        # Every solution fits exactly (coplanarity of all five ray pairs).
        pL = np.column_stack([pair.left, np.full(5, -F_MM)])
        pR = np.column_stack([pair.right, np.full(5, -F_MM)])
        for R, b in sols:
            g = np.cross(pL, pR @ R.T) @ b
            assert np.abs(g / np.linalg.norm(pL, axis=1) / np.linalg.norm(pR, axis=1)).max() < 1e-9
        # The documented tie-break: the smallest rotation angle is returned.
        assert _rot_angle(res.rotation) <= min(_rot_angle(R) for R, _ in sols) + 1e-12
        if errs[0] < 1e-9:
            assert _err(res.model_points, pair.model) < 1e-9


def test_five_points_aerial_normal_case_returns_the_truth() -> None:
    rng = np.random.default_rng(100)
    for _ in range(10):
        pair = make_pair(rng, 5, "normal")
        res = relative_orientation(left_mm=pair.left, right_mm=pair.right, focal_mm=F_MM)
        assert _err(res.rotation, pair.R) < 1e-9
        assert _err(res.position, pair.b) < 1e-9
        assert _err(res.model_points, pair.model) < 1e-9


@pytest.mark.parametrize("kind", KINDS)
def test_five_point_solutions_equal_opencv(kind: str) -> None:
    """Our admissible five-point solutions are exactly OpenCV's (cheirality on all 5 points)."""
    rng = np.random.default_rng(7)
    for _ in range(4):
        pair = make_pair(rng, 5, kind)
        res = relative_orientation(left_mm=pair.left, right_mm=pair.right, focal_mm=F_MM)
        nl, nr = _normalised_cv(pair.left), _normalised_cv(pair.right)
        E, _ = cv2.findEssentialMat(nl, nr, np.eye(3), method=cv2.RANSAC, threshold=1e-6)
        theirs = []
        for i in range(E.shape[0] // 3):
            count, R_cv, t_cv, _, _ = cv2.recoverPose(
                E[3 * i : 3 * i + 3], nl, nr, np.eye(3), distanceThresh=1e9
            )
            if count == 5:
                theirs.append(_from_cv(R_cv, t_cv))
        ours = _all_solutions(res)

        def found(s: tuple[np.ndarray, np.ndarray], among: list[Any]) -> bool:
            return any(_err(s[0], o[0]) < 1e-7 and _err(s[1], o[1]) < 1e-7 for o in among)

        assert len(ours) == len(theirs)
        assert all(found(s, theirs) for s in ours)
        assert all(found(s, ours) for s in theirs)


@pytest.mark.parametrize("n", [8, 20, 100])
def test_flat_terrain_falls_back_to_five_point(n: int) -> None:
    """Points in one plane: the eight-point null space is 3-dimensional (H&Z sec. 11.9)."""
    rng = np.random.default_rng(n)
    pair = make_pair(rng, n, "normal", relief=0.0)
    res = relative_orientation(left_mm=pair.left, right_mm=pair.right, focal_mm=F_MM)
    assert res.method == "five-point"
    assert _err(res.rotation, pair.R) < 1e-9
    assert _err(res.position, pair.b) < 1e-9
    assert _err(res.model_points, pair.model) < 1e-9


def test_per_image_focal_and_principal_point() -> None:
    rng = np.random.default_rng(3)
    f = (152.0, 120.5)
    pp = ((0.012, -0.021), (-0.03, 0.015))
    pair = make_pair(rng, 30, "normal", focal=f, pp=pp)
    res = relative_orientation(
        left_mm=pair.left, right_mm=pair.right, focal_mm=f, principal_point_mm=pp
    )
    assert _err(res.rotation, pair.R) < 1e-9
    assert _err(res.position, pair.b) < 1e-9
    assert _err(res.model_points, pair.model) < 1e-9
    # One focal length for both is a different, wrong model here.
    wrong = relative_orientation(
        left_mm=pair.left, right_mm=pair.right, focal_mm=152.0, principal_point_mm=pp
    )
    assert wrong.sigma0 > 1e-3


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    kind=st.sampled_from(KINDS),
    n=st.sampled_from([6, 9, 40]),
)
def test_swapping_the_images_inverts_the_orientation(seed: int, kind: str, n: int) -> None:
    """Right-left swap: X_right = R^T X_left - R^T b, so R' = R^T and b' = -R^T b."""
    pair = make_pair(np.random.default_rng(seed), n, kind)
    a = relative_orientation(left_mm=pair.left, right_mm=pair.right, focal_mm=F_MM)
    b = relative_orientation(left_mm=pair.right, right_mm=pair.left, focal_mm=F_MM)
    assert _err(b.rotation, a.rotation.T) < 1e-9
    assert _err(b.position, -a.rotation.T @ a.position) < 1e-9


# ----------------------------------------------------------------------------- references


@pytest.mark.parametrize("kind", KINDS)
def test_against_opencv(kind: str) -> None:
    rng = np.random.default_rng(21)
    pair = make_pair(rng, 50, kind)
    for noise, tol in [(0.0, 1e-9), (0.005, 2e-3)]:
        left = pair.left + rng.normal(0.0, noise, pair.left.shape)
        right = pair.right + rng.normal(0.0, noise, pair.right.shape)
        res = relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM)
        nl, nr = _normalised_cv(left), _normalised_cv(right)
        E, _ = cv2.findEssentialMat(
            nl, nr, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=max(1e-9, 3 * noise / F_MM)
        )
        _, R_cv, t_cv, _ = cv2.recoverPose(E[:3], nl, nr, np.eye(3))
        R, b = _from_cv(R_cv, t_cv)
        assert _err(res.rotation, R) < tol
        assert _err(res.position, b) < tol


@pytest.mark.parametrize("kind", KINDS)
def test_against_pycolmap(kind: str) -> None:
    """pycolmap's LO-RANSAC plus refinement on all points (tangent Sampson error on unit rays).

    Its error weights the rays by angle, ours the image coordinates in mm: on noisy data the
    two minima differ by about 0.1 of a standard deviation (measured 1.5e-5 at sd 1e-4).
    """
    rng = np.random.default_rng(22)
    pair = make_pair(rng, 50, kind)
    for noise, tol in [(0.0, 1e-9), (0.005, 5e-5)]:
        left = pair.left + rng.normal(0.0, noise, pair.left.shape)
        right = pair.right + rng.normal(0.0, noise, pair.right.shape)
        res = relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM)
        r1, r2 = _rays_cv(left), _rays_cv(right)
        options = pycolmap.RANSACOptions()
        options.max_error = max(1e-6, 3 * noise / F_MM)
        est = pycolmap.estimate_relative_pose(r1, r2, options)
        assert est is not None
        ref = pycolmap.refine_relative_pose(est["cam2_from_cam1"], r1, r2, np.ones((50, 1), bool))
        assert ref is not None
        pose = ref["cam2_from_cam1"]
        R, b = _from_cv(pose.rotation.matrix(), pose.translation)
        assert _err(res.rotation, R) < tol
        assert _err(res.position, b) < tol
        if noise:  # the agreement is well inside the precision, parameter by parameter
            d = np.concatenate(
                [res.angles - angles_from_matrix(R), res.base_tangents @ (res.position - b)]
            )
            ratio = np.abs(d) / np.sqrt(np.diag(res.covariance))
            assert np.all(ratio < 0.3)


def test_against_two_view_bundle_adjustment() -> None:
    """Same minimum as a scipy bundle adjustment over (rotation vector, base angles, points).

    The Gauss-Helmert solution minimises ``sum p v^2`` subject to coplanarity, which is the
    weighted reprojection error of the two images with free model points.
    """
    rng = np.random.default_rng(31)
    pair = make_pair(rng, 30, "convergent")
    sig = np.array([0.003, 0.004, 0.006, 0.008])
    left = pair.left + rng.normal(0.0, 1.0, pair.left.shape) * sig[:2]
    right = pair.right + rng.normal(0.0, 1.0, pair.right.shape) * sig[2:]
    weights = np.tile(1.0 / sig**2, (30, 1))
    res = relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM, weights=weights)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        az, el = x[3], x[4]
        b = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return R, b, x[5:].reshape(-1, 3)

    def fun(x: np.ndarray) -> np.ndarray:
        R, b, X = unpack(x)
        xl = project(object_xyz=X, position=np.zeros(3), rotation=np.eye(3), focal_mm=F_MM)
        xr = project(object_xyz=X, position=b, rotation=R, focal_mm=F_MM)
        return np.concatenate([((xl - left) / sig[:2]).ravel(), ((xr - right) / sig[2:]).ravel()])

    # Start from the truth (perturbed): an independent minimiser, not our start values.
    az0 = np.arctan2(pair.b[1], pair.b[0]) + 0.01
    el0 = np.arcsin(pair.b[2]) - 0.01
    x0 = np.concatenate(
        [Rotation.from_matrix(pair.R).as_rotvec() + 0.01, [az0, el0], (pair.model * 1.01).ravel()]
    )
    sol = least_squares(fun, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    R, b, X = unpack(sol.x)
    assert _err(res.rotation, R) < 1e-8
    assert _err(res.position, b) < 1e-8
    assert _err(res.model_points, X) < 1e-7
    assert res.sigma0 == pytest.approx(np.sqrt(np.sum(sol.fun**2) / 25), rel=1e-8)


def test_residuals_are_the_intersection_residuals() -> None:
    rng = np.random.default_rng(41)
    pair = make_pair(rng, 40, "diagonal")
    left = pair.left + rng.normal(0.0, 0.005, pair.left.shape)
    right = pair.right + rng.normal(0.0, 0.005, pair.right.shape)
    w = rng.uniform(0.5, 2.0, 40) / 0.005**2
    res = relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM, weights=w)
    inter = intersect(
        image_mm=np.concatenate([left, right]),
        point_index=np.concatenate([np.arange(40), np.arange(40)]),
        image_index=np.repeat([0, 1], 40),
        position=np.stack([np.zeros(3), res.position]),
        rotation=np.stack([np.eye(3), res.rotation]),
        focal_mm=F_MM,
        weights=np.concatenate([w, w]),
    )
    v = np.concatenate([inter.residuals[:40], inter.residuals[40:]], axis=1)
    assert _err(res.residuals, v) < 1e-9
    assert np.abs(res.residuals).max() > 1e-3  # not trivially zero
    assert res.sigma0**2 * res.dof == pytest.approx(np.sum(w[:, None] * v**2), rel=1e-9)


# ----------------------------------------------------------------------------- statistics


def _monte_carlo(
    pair: Pair, sig: np.ndarray, weights: np.ndarray | None, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """200 noisy runs: sigma0, parameter errors (omega, phi, kappa, t1, t2) and predicted sd."""
    ang_true = np.array(angles_from_matrix(pair.R))
    s0, errs, var = [], [], []
    for _ in range(200):
        left = pair.left + rng.normal(0.0, 1.0, pair.left.shape) * sig[:2]
        right = pair.right + rng.normal(0.0, 1.0, pair.right.shape) * sig[2:]
        res = relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM, weights=weights)
        s0.append(res.sigma0)
        errs.append(
            np.concatenate([res.angles - ang_true, res.base_tangents @ (res.position - pair.b)])
        )
        var.append(np.diag(res.covariance))
    return np.array(s0), np.array(errs), np.sqrt(np.mean(var, axis=0))


def test_monte_carlo_sigma0_and_covariance() -> None:
    """5 um noise, 50 points, 200 trials, unit weights: sigma0 in mm."""
    rng = np.random.default_rng(2024)
    pair = make_pair(rng, 50, "normal", H=2000.0)
    s0, errs, predicted = _monte_carlo(pair, np.full(4, 0.005), None, rng)
    assert np.mean(s0) == pytest.approx(0.005, rel=0.10)
    spread = errs.std(axis=0)
    np.testing.assert_allclose(spread / predicted, 1.0, atol=0.15)
    # Unbiased to within 4 standard errors of the mean.
    assert np.all(np.abs(errs.mean(axis=0)) < 4 * spread / np.sqrt(200))


def test_monte_carlo_with_weights() -> None:
    """Per-image sigmas (3 um left, 8 um right) as weights: sigma0 unitless, about 1."""
    rng = np.random.default_rng(77)
    pair = make_pair(rng, 50, "convergent", H=1500.0)
    sig = np.array([0.003, 0.003, 0.008, 0.008])
    s0, errs, predicted = _monte_carlo(pair, sig, np.tile(1.0 / sig**2, (50, 1)), rng)
    assert np.mean(s0) == pytest.approx(1.0, rel=0.10)
    np.testing.assert_allclose(errs.std(axis=0) / predicted, 1.0, atol=0.15)


def test_result_is_frozen_and_consistent() -> None:
    rng = np.random.default_rng(5)
    pair = make_pair(rng, 20, "normal")
    res = relative_orientation(
        left_mm=pair.left + rng.normal(0.0, 0.005, pair.left.shape),
        right_mm=pair.right,
        focal_mm=F_MM,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.sigma0 = 0.0  # type: ignore[misc]
    for arr in (res.rotation, res.position, res.angles, res.model_points, res.residuals):
        with pytest.raises(ValueError, match="read-only"):
            arr[...] = 0.0
    e = res.base_tangents
    np.testing.assert_allclose(e @ e.T, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(e @ res.position, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(e[0], e[1]), res.position, atol=1e-12)
    np.testing.assert_allclose(res.covariance, res.covariance.T, atol=0)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
    np.testing.assert_allclose(res.covariance, res.sigma0**2 * res.cofactor, rtol=1e-12)
    np.testing.assert_allclose(
        rotation_matrix(*res.angles), res.rotation, atol=1e-14
    )  # angles are of the returned rotation


# ----------------------------------------------------------------------------- bad input


def _good(n: int = 10, seed: int = 9) -> Pair:
    return make_pair(np.random.default_rng(seed), n, "normal")


def _pure_rotation(n: int, noise: float, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = np.column_stack(
        [rng.uniform(-900, 900, n), rng.uniform(-900, 900, n), rng.uniform(-100, 100, n)]
    )
    C = np.array([0.0, 0.0, 2000.0])
    left = project(
        object_xyz=X, position=C, rotation=rotation_matrix(0.01, -0.02, 0.3), focal_mm=F_MM
    )
    right = project(
        object_xyz=X, position=C, rotation=rotation_matrix(-0.03, 0.02, 0.1), focal_mm=F_MM
    )
    return left + rng.normal(0, noise, left.shape), right + rng.normal(0, noise, right.shape)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"n": 4}, TooFewPoints, "at least 5"),
        ({"left_mm": np.zeros((10, 3))}, ShapeMismatch, "left_mm"),
        ({"right_mm": "cut"}, ShapeMismatch, "differ in length"),
        ({"focal_mm": (152.0, 152.0, 152.0)}, ShapeMismatch, "focal_mm"),
        ({"focal_mm": 0.0}, ShapeMismatch, "focal_mm"),
        ({"focal_mm": (152.0, -1.0)}, ShapeMismatch, "focal_mm"),
        ({"principal_point_mm": (0.0, 0.0, 0.0)}, ShapeMismatch, "principal_point_mm"),
        ({"weights": np.ones((10, 3))}, ShapeMismatch, "weights"),
        ({"weights": "zero"}, ShapeMismatch, "weights.*point 3"),
        ({"weights": "negative"}, ShapeMismatch, "weights.*point 3"),
        ({"max_iterations": 0}, ShapeMismatch, "max_iterations"),
        ({"tolerance": 0.0}, ShapeMismatch, "tolerance"),
        ({"left_mm": "nan"}, NonFiniteInput, "left_mm"),
        ({"right_mm": "inf"}, NonFiniteInput, "right_mm"),
        ({"focal_mm": float("nan")}, NonFiniteInput, "focal_mm"),
        ({"principal_point_mm": (0.0, float("nan"))}, NonFiniteInput, "principal_point_mm"),
        ({"weights": "nan"}, NonFiniteInput, "weights"),
    ],
)
def test_bad_arguments(change: dict[str, Any], error: type[Exception], match: str) -> None:
    pair = _good()
    kw: dict[str, Any] = {"left_mm": pair.left, "right_mm": pair.right, "focal_mm": F_MM}
    for key, value in change.items():
        if key == "n":
            kw["left_mm"], kw["right_mm"] = pair.left[:value], pair.right[:value]
        elif key == "weights" and isinstance(value, str):
            w = np.ones(10)
            w[3] = {"zero": 0.0, "negative": -1.0, "nan": float("nan")}[value]
            kw[key] = w
        elif isinstance(value, str) and value == "cut":
            kw[key] = pair.right[:-1]
        elif isinstance(value, str):
            bad = kw[key].copy()
            bad[3, 1] = float(value)
            kw[key] = bad
        else:
            kw[key] = value
    with pytest.raises(error, match=match):
        relative_orientation(**kw)


def test_all_points_identical() -> None:
    with pytest.raises(DegenerateConfiguration, match="only 1 distinct"):
        relative_orientation(
            left_mm=np.tile([1.0, 2.0], (8, 1)),
            right_mm=np.tile([-3.0, 2.5], (8, 1)),
            focal_mm=F_MM,
        )


def test_repeated_points_leave_too_few() -> None:
    pair = _good()
    idx = [0, 1, 2, 3, 0, 1, 2, 3, 3]
    with pytest.raises(DegenerateConfiguration, match="only 4 distinct"):
        relative_orientation(left_mm=pair.left[idx], right_mm=pair.right[idx], focal_mm=F_MM)


def test_zero_base() -> None:
    """The same image twice (same centre, same rotation): no parallax at all."""
    pair = _good(20)
    with pytest.raises(DegenerateConfiguration, match="no parallax"):
        relative_orientation(left_mm=pair.left, right_mm=pair.left.copy(), focal_mm=F_MM)


@pytest.mark.parametrize("n", [5, 8, 50])
def test_pure_rotation_noise_free(n: int) -> None:
    left, right = _pure_rotation(n, 0.0)
    with pytest.raises(DegenerateConfiguration, match="no parallax"):
        relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM)


@pytest.mark.parametrize(("n", "seed"), [(6, 1), (8, 2), (50, 3), (200, 4)])
def test_pure_rotation_noisy(n: int, seed: int) -> None:
    """5 um noise on a rotating camera: the rays only look like parallax; the F-test says so."""
    left, right = _pure_rotation(n, 0.005, seed)
    with pytest.raises(DegenerateConfiguration, match="no measurable parallax"):
        relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM)


def test_a_short_but_real_base_passes_the_parallax_test() -> None:
    """B/H = 1:400 at 5 um noise: weak, but the base is significant and found."""
    rng = np.random.default_rng(12)
    n = 50
    X = np.column_stack(
        [rng.uniform(-900, 900, n), rng.uniform(-900, 900, n), rng.uniform(-100, 100, n)]
    )
    C = np.array([0.0, 0.0, 2000.0])
    R1, R2 = rotation_matrix(0.01, -0.02, 0.3), rotation_matrix(-0.03, 0.02, 0.1)
    left = project(object_xyz=X, position=C, rotation=R1, focal_mm=F_MM)
    right = project(object_xyz=X, position=C + [5.0, 0.0, 0.0], rotation=R2, focal_mm=F_MM)
    res = relative_orientation(
        left_mm=left + rng.normal(0, 0.005, left.shape),
        right_mm=right + rng.normal(0, 0.005, right.shape),
        focal_mm=F_MM,
    )
    b_true = R1.T @ np.array([1.0, 0.0, 0.0])
    sd = np.sqrt(np.diag(res.covariance))[3:]
    assert np.all(np.abs(res.base_tangents @ (res.position - b_true)) < 4 * sd)


def test_points_in_a_plane_through_the_base() -> None:
    """All object points in a plane containing both projection centres (a critical surface)."""
    rng = np.random.default_rng(8)
    n = 20
    X = np.column_stack([rng.uniform(-600, 600, n), np.zeros(n), rng.uniform(-100, 100, n)])
    C = np.array([0.0, 0.0, 2000.0])
    left = project(object_xyz=X, position=C, rotation=np.eye(3), focal_mm=F_MM)
    right = project(
        object_xyz=X,
        position=C + [800.0, 0.0, 0.0],
        rotation=rotation_matrix(0.01, 0.02, 0.03),
        focal_mm=F_MM,
    )
    with pytest.raises(DegenerateConfiguration, match="singular"):
        relative_orientation(left_mm=left, right_mm=right, focal_mm=F_MM)


def test_no_convergence() -> None:
    pair = _good(30)
    rng = np.random.default_rng(1)
    with pytest.raises(NoConvergence, match="1 iterations"):
        relative_orientation(
            left_mm=pair.left + rng.normal(0.0, 0.005, pair.left.shape),
            right_mm=pair.right,
            focal_mm=F_MM,
            max_iterations=1,
        )
