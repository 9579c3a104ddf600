"""pycolmap's Ceres bundle adjustment on a :class:`BundleProblem`: the benchmark's baseline.

The problem's tie points (and, on request, its control points used as tie points) are put into
a pycolmap ``Reconstruction`` built by hand and adjusted by
``create_default_ceres_bundle_adjuster(options, config, rec).solve()`` (PITFALLS.md, "Bundle
adjustment as a baseline"). Check points never enter (as in our adjustment).

Conventions (CONVENTIONS.md, "Coordinate systems" and "Rotation")
-----------------------------------------------------------------
- Camera: ``PINHOLE`` with ``fx = fy = f / p`` (``p`` the pixel size in mm), constant.
  Image mm -> pixels: ``col = (x' - x0) / p + cx``, ``row = -(y' - y0) / p + cy`` with
  ``cx = W/2 + x0/p``, ``cy = H/2 - y0/p``, i.e. ``col = x'/p + W/2``, ``row = -y'/p + H/2``
  (COLMAP's camera y axis points down).
- Poses: ``R_cw = diag(1, -1, -1) R^T`` (:func:`rotation.cam_from_world_from_rotation`),
  ``t = -R_cw (C - o)``. COLMAP's world frame is ours shifted by ``o``, the initial centre of
  image 0 (smaller translations; it also makes the gauge below close to a baseline component).
- Cost: Ceres minimises ``0.5 sum r^2`` over pixel residuals. With all ``obs_sigma_mm`` equal
  to ``sigma`` and ``p = sigma`` (the default), our ``v'Pv = sum (v / sigma)^2 = 2 * cost``;
  in general ``v'Pv = 2 cost (p / sigma)^2``. Ceres has no per-observation weights here, so
  the problem's image sigmas must all be equal.

Gauge (COLMAP's ``FixGaugeWithTwoCamsFromWorld``, estimators/bundle_adjustment.cc)
-------------------------------------------------------------------------------
Read from COLMAP's source and verified on pycolmap 4.2.1 by tests/bench/test_ceres_baseline.py
(the constant values after the solve, and the covariances against a dense inverse with exactly
this constraint).
We set image 0's pose constant and call ``config.fix_gauge(TWO_CAMS_FROM_WORLD)``. COLMAP then
takes image 0 as its first camera (a constant pose, a reference sensor of its trivial rig) and
as the second camera the next image in id order whose baseline
``b = (cam1_from_world * cam2_from_world^-1).translation = R_cw,0 (C_1 - C_0)`` (image 1's
centre in image 0's *camera* frame, at the start values) has ``max |b_d| > 1e-9``: our image 1.
It keeps image 1's rotation free and makes ONE component of image 1's ``cam_from_world``
*translation* constant, ``t_1[d]`` with ``d = argmax_d |b_d|`` (a subset manifold on the
translation). So the fixed quantity is ``t_1[d] = -(diag(1,-1,-1) R_1^T (C_1 - o))[d]``, a
coordinate of the shifted world origin in image 1's camera frame, not a coordinate of C_1:
with image 0 fixed the only free datum parameter left is a scale about ``C_0``, and both fix it,
but at slightly different scales. To compare solutions, fix image 0 in ours as well and align
the one remaining parameter with :func:`align_scale` (or impose ``t_1[d]`` itself). For
aerial blocks flown along X, ``d = 0`` and ``t_1[0] ~ -(X_1 - X_0)`` for kappa = 0.

Convergence: with Ceres's defaults the solve stops about 5e-7 (relative) above the minimum
cost, and on a free network of 1000 images that leaves the parameters decimetres from the
converged ones (the weak bending modes); pycolmap's defaults run on to rounding (solutions
agree run to run to 1e-7 m). Compare parameters against ``settings="pycolmap"``.

Solver settings
---------------
``settings="pycolmap"``: pycolmap's solver defaults (function tolerance 0, gradient 1e-4,
parameter 0, 100 iterations). ``settings="ceres"``: Ceres's own defaults (1e-6, 1e-10, 1e-8).
Both: ``SPARSE_SCHUR`` forced (``auto_select_solver_type=False``; pycolmap would switch to
ITERATIVE_SCHUR above 1000 images), ``num_threads`` threads and
``min_num_residuals_for_cpu_multi_threading=1`` (default 50000, below which pycolmap silently
runs one thread), trivial loss, intrinsics constant, points refined.

Exterior-orientation covariances: ``pycolmap.estimate_ba_covariance`` (POSES) on the solved
adjuster, in the tangent space ``[rotation, translation]`` of ``cam_from_world``. The rotation
block is in Ceres' quaternion (half-angle) tangent: ``R_cw' = Exp(2 delta) R_cw``, so it is
scaled by 2 (PITFALLS.md). It is then propagated to our ``X0, Y0, Z0, omega, phi, kappa`` by
``dC/dtheta = -R_cw^T [t]x``, ``dC/dt = -R_cw^T``, ``d(angles)/dtheta = -M^-1 R_cw^T`` with
``M = [e_x, Rx(omega) e_y, R e_z]`` (``dR = [psi]x R``, :func:`rotation.rotation_derivatives`),
and scaled from COLMAP's 1 px sigma to the problem's sigma.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pycolmap
from numpy.typing import NDArray
from pycolmap import _core as _pycolmap_core

from service.photogrammetry.bundle.problem import BundleProblem, PointRole
from service.photogrammetry.errors import ShapeMismatch, TooFewPoints
from service.photogrammetry.rotation import (
    angles_from_matrix,
    cam_from_world_from_rotation,
    rotation_from_cam_from_world,
    rotation_matrix,
    skew,
)

__all__ = [
    "CERES_DEFAULTS",
    "PYCOLMAP_DEFAULTS",
    "CeresResult",
    "Gauge",
    "align_scale",
    "solve_ceres",
]

FloatArray = NDArray[np.float64]
Settings = Literal["pycolmap", "ceres"]

_pyceres = _pycolmap_core.pyceres

#: (function, gradient, parameter) tolerances of each setting.
PYCOLMAP_DEFAULTS = (0.0, 1e-4, 0.0)
CERES_DEFAULTS = (1e-6, 1e-10, 1e-8)
_TOLERANCES = {"pycolmap": PYCOLMAP_DEFAULTS, "ceres": CERES_DEFAULTS}


@dataclass(frozen=True)
class Gauge:
    """The datum COLMAP fixed (see the module docstring).

    Attributes
    ----------
    fixed_image : int
        Image whose whole pose is constant (0).
    scale_image : int
        Image with one constant translation component (1).
    scale_component : int
        ``d``: index of the constant component of its ``cam_from_world`` translation.
    scale_value : float
        That component, ``t_1[d] = -(diag(1,-1,-1) R_1^T (C_1 - origin))[d]`` (m).
    origin : (3,)
        Our coordinates of COLMAP's world origin (the initial centre of image 0).
    """

    fixed_image: int
    scale_image: int
    scale_component: int
    scale_value: float
    origin: FloatArray


@dataclass(frozen=True)
class CeresResult:
    """A pycolmap/Ceres solution in our conventions, with its costs and timings.

    Attributes
    ----------
    settings : "pycolmap" or "ceres"
        Which solver tolerances were used (module docstring).
    position, angles : (k, 3)
        Adjusted projection centres (m) and omega, phi, kappa (rad; each within pi of its
        start value).
    points : (n, 3)
        Adjusted points; points not in the adjustment (check points) keep their start values.
    in_adjustment : (n,) bool
        Points that were adjusted.
    pixel_mm : float
        Pixel size used (mm); costs are in these pixels.
    initial_cost, final_cost : float
        Ceres' ``0.5 sum r^2`` (px^2). Our ``v'Pv = 2 cost (pixel_mm / sigma)^2``.
    iterations, successful_steps, unsuccessful_steps : int
        Ceres' iterations (= successful + unsuccessful steps, as in its BriefReport).
    wall_time_s : float
        Wall time of ``solve()`` alone.
    ceres_time_s : float
        Ceres' own ``total_time_in_seconds``.
    setup_time_s : float
        Building the reconstruction and the adjuster (not part of the comparison).
    termination, message : str
    linear_solver : str
        Linear solver Ceres used (``SPARSE_SCHUR``).
    threads_used : int
    gauge : Gauge
    exterior_covariance : (k, 6, 6) or None
        Covariance of ``X0, Y0, Z0, omega, phi, kappa`` of every image (m^2, rad^2) in COLMAP's
        gauge, at the problem's a priori sigma (no sigma0 applied); zero for image 0 and of
        rank 5 for image 1. None unless asked for.
    covariance_time_s : float or None
        Wall time of ``estimate_ba_covariance`` (POSES).
    report : str
        Ceres' BriefReport.
    """

    settings: str
    position: FloatArray
    angles: FloatArray
    points: FloatArray
    in_adjustment: NDArray[np.bool_]
    pixel_mm: float
    initial_cost: float
    final_cost: float
    iterations: int
    successful_steps: int
    unsuccessful_steps: int
    wall_time_s: float
    ceres_time_s: float
    setup_time_s: float
    termination: str
    message: str
    linear_solver: str
    threads_used: int
    gauge: Gauge
    exterior_covariance: FloatArray | None
    covariance_time_s: float | None
    report: str


def _ro(a: Any, dtype: Any = np.float64) -> Any:
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


def _used_observations(problem: BundleProblem, control_as_tie: bool) -> NDArray[np.bool_]:
    if problem.gnss_image.size or problem.imu_image.size:
        raise ShapeMismatch("problem: the Ceres baseline takes no GNSS/IMU observations")
    role = problem.point_role
    has_ctl = bool(np.isfinite(problem.control_sigma_m[role == PointRole.CONTROL]).any())
    if has_ctl and not control_as_tie:
        raise ShapeMismatch(
            "problem: has control points; the Ceres baseline has no control "
            "(pass control_as_tie=True to use them as tie points)"
        )
    used_point: NDArray[np.bool_] = role != PointRole.CHECK
    out: NDArray[np.bool_] = used_point[problem.obs_point]
    return out


def _gauge_component(R_cw0: FloatArray, C0: FloatArray, C1: FloatArray) -> int:
    baseline = R_cw0 @ (C1 - C0)
    if np.abs(baseline).max() <= 1e-9:
        raise ShapeMismatch("position: images 0 and 1 coincide; COLMAP's gauge needs a baseline")
    return int(np.argmax(np.abs(baseline)))


def _options(settings: Settings, num_threads: int, max_iterations: int) -> Any:
    if settings not in _TOLERANCES:
        raise ShapeMismatch(f"settings: expected 'pycolmap' or 'ceres', got {settings!r}")
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = False
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.auto_select_solver_type = False
    opts.ceres.min_num_residuals_for_cpu_multi_threading = 1
    so = opts.ceres.solver_options
    so.linear_solver_type = _pyceres.LinearSolverType.SPARSE_SCHUR
    so.num_threads = int(num_threads)
    so.max_num_iterations = int(max_iterations)
    ftol, gtol, ptol = _TOLERANCES[settings]
    so.function_tolerance = ftol
    so.gradient_tolerance = gtol
    so.parameter_tolerance = ptol
    return opts


def _exterior_covariance(
    cov: Any, R_cw: FloatArray, t: FloatArray, angles: FloatArray, gauge: Gauge, scale: float
) -> FloatArray:
    """Propagate COLMAP's tangent-space pose covariances to X0, Y0, Z0, omega, phi, kappa."""
    k = R_cw.shape[0]
    out = np.zeros((k, 6, 6))
    R = rotation_from_cam_from_world(R_cw)
    Rx = rotation_matrix(angles[:, 0], np.zeros(k), np.zeros(k))
    M = np.stack([np.broadcast_to([1.0, 0.0, 0.0], (k, 3)), Rx[:, :, 1], R[:, :, 2]], axis=-1)
    RT = np.swapaxes(R_cw, -1, -2)
    J = np.zeros((k, 6, 6))  # rows: C, angles; columns: theta (full angle), t
    J[:, :3, :3] = -RT @ skew(t)
    J[:, :3, 3:] = -RT
    J[:, 3:, :3] = -np.linalg.solve(M, RT)
    half = np.diag([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])  # Ceres' half-angle tangent -> angle
    for i in range(k):  # one call per image: pycolmap returns each block separately
        if i == gauge.fixed_image:
            continue
        block = cov.get_cam_cov_from_world(i + 1)
        if block is None:
            raise TooFewPoints(f"image {i}: pycolmap returned no covariance")
        cols = [
            c for c in range(6) if not (i == gauge.scale_image and c == 3 + gauge.scale_component)
        ]
        if block.shape != (len(cols), len(cols)):
            raise ShapeMismatch(f"image {i}: covariance of shape {block.shape}")
        Ji = J[i][:, cols] @ half[np.ix_(cols, cols)]
        out[i] = scale * (Ji @ block @ Ji.T)
    return out


def solve_ceres(
    *,
    problem: BundleProblem,
    settings: Settings = "pycolmap",
    pixel_mm: float | None = None,
    num_threads: int = 2,
    max_iterations: int = 100,
    covariance: bool = False,
    control_as_tie: bool = False,
) -> CeresResult:
    """Adjust ``problem`` with pycolmap's Ceres bundle adjuster (see the module docstring).

    Parameters
    ----------
    problem : BundleProblem
        Tie points only (control only with ``control_as_tie``; no GNSS/IMU); all image sigmas
        equal; check points are left out.
    settings : "pycolmap" or "ceres"
        pycolmap's or Ceres's default tolerances.
    pixel_mm : float, optional
        Pixel size for the conversion to pixels; default the image sigma, so that
        ``v'Pv = 2 * cost``.
    num_threads, max_iterations : int
    covariance : bool
        Also estimate every image's exterior-orientation covariance (timed separately).
    control_as_tie : bool
        Use control points as tie points (their given coordinates are ignored).

    Returns
    -------
    CeresResult

    Raises
    ------
    ShapeMismatch
        Control/GNSS/IMU in the problem, unequal image sigmas, no baseline between images 0
        and 1, a bad option.
    TooFewPoints
        A point in fewer than two images.
    """
    t_setup = time.perf_counter()
    used = _used_observations(problem, control_as_tie)
    oi = problem.obs_image[used]
    op = problem.obs_point[used]
    xy = problem.obs_mm[used]
    sig = problem.obs_sigma_mm[used]
    if sig.size == 0:
        raise TooFewPoints("problem: no observations")
    sigma = float(sig[0, 0])
    if not np.allclose(sig, sigma, rtol=1e-12, atol=0.0):
        raise ShapeMismatch("obs_sigma_mm: the Ceres baseline needs equal sigmas (no weights)")
    pix = sigma if pixel_mm is None else float(pixel_mm)
    if not pix > 0:
        raise ShapeMismatch(f"pixel_mm: must be > 0, got {pixel_mm}")
    k, n = problem.n_images, problem.n_points
    in_adj = np.zeros(n, dtype=bool)
    in_adj[op] = True
    # a point needs two different images
    pairs = np.unique(np.column_stack([op, oi]), axis=0)
    n_img = np.bincount(pairs[:, 0], minlength=n)
    few = in_adj & (n_img < 2)
    if few.any():
        j = int(np.flatnonzero(few)[0])
        raise TooFewPoints(
            f"point {problem.point_names[j]}: in {int(n_img[j])} image(s), at least 2 needed"
        )

    R = rotation_matrix(problem.angles[:, 0], problem.angles[:, 1], problem.angles[:, 2])
    R_cw = cam_from_world_from_rotation(R)
    origin = np.array(problem.position[0], dtype=np.float64)
    t = -np.einsum("kij,kj->ki", R_cw, problem.position - origin)
    d = _gauge_component(R_cw[0], problem.position[0], problem.position[1])
    gauge = Gauge(
        fixed_image=0,
        scale_image=1,
        scale_component=d,
        scale_value=float(t[1, d]),
        origin=_ro(origin),
    )

    rec = pycolmap.Reconstruction()
    ext = np.abs(xy - problem.principal_point_mm[problem.image_camera[oi]]).max() / pix
    width = height = 2 * int(np.ceil(ext)) + 2
    for c in range(problem.focal_mm.shape[0]):
        fpx = float(problem.focal_mm[c]) / pix
        x0, y0 = (float(v) for v in problem.principal_point_mm[c])
        cam = pycolmap.Camera(
            model="PINHOLE",
            width=width,
            height=height,
            params=[fpx, fpx, width / 2 + x0 / pix, height / 2 - y0 / pix],
            camera_id=c + 1,
        )
        rec.add_camera_with_trivial_rig(cam)
    uv = np.column_stack([xy[:, 0] / pix + width / 2, -xy[:, 1] / pix + height / 2])
    by_image = np.argsort(oi, kind="stable")
    starts = np.searchsorted(oi[by_image], np.arange(k + 1))
    point2d = np.empty(oi.size, dtype=np.int64)
    for i in range(k):
        sel = by_image[starts[i] : starts[i + 1]]
        point2d[sel] = np.arange(sel.size)
        img = pycolmap.Image(
            name=problem.image_names[i],
            keypoints=uv[sel],
            camera_id=int(problem.image_camera[i]) + 1,
            image_id=i + 1,
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw[i]), t[i])
        rec.add_image_with_trivial_frame(img, pose)
    by_point = np.argsort(op, kind="stable")
    pstarts = np.searchsorted(op[by_point], np.arange(n + 1))
    point_ids = np.zeros(n, dtype=np.int64)
    for j in np.flatnonzero(in_adj).tolist():
        sel = by_point[pstarts[j] : pstarts[j + 1]]
        track = pycolmap.Track(
            [pycolmap.TrackElement(int(oi[o]) + 1, int(point2d[o])) for o in sel]
        )
        point_ids[j] = rec.add_point3D(problem.points[j] - origin, track)

    opts = _options(settings, num_threads, max_iterations)
    config = pycolmap.BundleAdjustmentConfig()
    for i in range(k):
        config.add_image(i + 1)
    config.set_constant_rig_from_world_pose(1)  # frame of image 0 (trivial frames: id = image)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec)
    setup = time.perf_counter() - t_setup

    t0 = time.perf_counter()
    summary: Any = adjuster.solve()  # a CeresBundleAdjustmentSummary
    wall = time.perf_counter() - t0
    cs = summary.ceres_summary

    R_out = np.empty((k, 3, 3))
    t_out = np.empty((k, 3))
    for i in range(k):
        pose = rec.image(i + 1).cam_from_world()
        R_out[i] = pose.rotation.matrix()
        t_out[i] = pose.translation
    C_out = -np.einsum("kji,kj->ki", R_out, t_out) + origin
    om, ph, ka = angles_from_matrix(rotation_from_cam_from_world(R_out))
    ang = np.column_stack([om, ph, ka])
    ang = ang + 2 * np.pi * np.round((problem.angles - ang) / (2 * np.pi))
    X = np.array(problem.points, dtype=np.float64)
    for j in np.flatnonzero(in_adj).tolist():
        X[j] = rec.point3D(int(point_ids[j])).xyz + origin

    ext_cov: FloatArray | None = None
    cov_time: float | None = None
    if covariance:
        cov_opts = pycolmap.BACovarianceOptions()
        cov_opts.params = pycolmap.BACovarianceOptionsParams.POSES
        t1 = time.perf_counter()
        cov = pycolmap.estimate_ba_covariance(cov_opts, rec, adjuster)
        if cov is None:
            raise TooFewPoints("pycolmap: estimate_ba_covariance failed")
        ext_cov = _exterior_covariance(cov, R_out, t_out, ang, gauge, (sigma / pix) ** 2)
        cov_time = time.perf_counter() - t1

    return CeresResult(
        settings=settings,
        position=_ro(C_out),
        angles=_ro(ang),
        points=_ro(X),
        in_adjustment=_ro(in_adj, bool),
        pixel_mm=pix,
        initial_cost=float(cs.initial_cost),
        final_cost=float(cs.final_cost),
        iterations=int(cs.num_successful_steps + cs.num_unsuccessful_steps),
        successful_steps=int(cs.num_successful_steps),
        unsuccessful_steps=int(cs.num_unsuccessful_steps),
        wall_time_s=wall,
        ceres_time_s=float(cs.total_time_in_seconds),
        setup_time_s=setup,
        termination=str(cs.termination_type).rsplit(".", 1)[-1],
        message=str(cs.message),
        linear_solver=str(cs.linear_solver_type_used).rsplit(".", 1)[-1],
        threads_used=int(cs.num_threads_used),
        gauge=gauge,
        exterior_covariance=None if ext_cov is None else _ro(ext_cov),
        covariance_time_s=cov_time,
        report=str(cs.BriefReport()),
    )


def align_scale(
    *,
    centre: FloatArray,
    position: FloatArray,
    points: FloatArray,
    reference_position: FloatArray,
    reference_points: FloatArray,
) -> tuple[float, FloatArray, FloatArray]:
    """Scale a solution about ``centre`` onto a reference that shares the fixed image 0.

    With image 0's pose fixed in both, two solutions of the same problem differ only by a
    scale about image 0's centre (the last datum parameter). Least squares over all centres
    and points: ``s = sum (r - c).(x - c) / sum |x - c|^2``; returns ``s`` and the scaled
    ``centre + s (x - centre)`` centres and points.
    """
    c = np.asarray(centre, dtype=np.float64)
    x = np.concatenate([np.asarray(position), np.asarray(points)]) - c
    r = np.concatenate([np.asarray(reference_position), np.asarray(reference_points)]) - c
    s = float((r * x).sum() / (x * x).sum())
    return s, c + s * (np.asarray(position) - c), c + s * (np.asarray(points) - c)
