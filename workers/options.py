"""Typed options of a pipeline run (the job's ``options`` of API.md), with defaults that work
on an ordinary block."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class InteriorOptions:
    """Interior orientation: the fiducial transform and the distortion table's use."""

    transform: Literal["affine", "similarity", "projective"] = "affine"
    #: A fiducial mark off by more than this (and more than a quarter pixel) is rejected.
    fiducial_threshold_um: float = 10.0
    distortion_interpolation: Literal["linear", "cubic"] = "cubic"
    distortion_use: Literal["mean", "per_diagonal"] = "mean"
    scan_rotation_deg: int | None = 0


@dataclass(frozen=True)
class MatchingOptions:
    """Feature extraction and matching (pycolmap SIFT)."""

    strategy: Literal["exhaustive", "sequential", "spatial"] = "exhaustive"
    max_image_size: int | None = None  # None: full resolution
    max_features: int = 8192
    sequential_overlap: int = 6
    #: Spatial: each image is paired with this many nearest images (projection centres from
    #: the GNSS positions of approximate.csv) ...
    spatial_neighbours: int = 10
    #: ... no further apart than this (metres in the adjustment frame; None: no limit).
    spatial_max_distance_m: float | None = None


@dataclass(frozen=True)
class AdjustmentSettings:
    """The bundle adjustment (service.photogrammetry.bundle)."""

    #: Sigma of the tie point measurements; None: estimated from the block (a variance
    #: component, starting from half a pixel of each image; workers/stages/adjust.py).
    image_sigma_um: float | None = None
    robust: Literal["none", "huber", "cauchy"] = "none"
    blunder_detection: bool = True
    self_calibration: tuple[Literal["focal", "principal_point", "radial", "decentring"], ...] = ()
    max_iterations: int = 100
    #: Observation groups whose sigmas are kept as given (the others' are estimated as
    #: variance components and applied; service.photogrammetry.bundle.variance). With
    #: ``image_sigma_um`` the tie measurements are fixed too.
    fixed_sigma_groups: tuple[
        Literal[
            "tie_measurements",
            "control_measurements",
            "control_coordinates",
            "gnss_positions",
            "imu_attitudes",
        ],
        ...,
    ] = ()


@dataclass(frozen=True)
class PipelineOptions:
    interior: InteriorOptions = field(default_factory=InteriorOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    adjustment: AdjustmentSettings = field(default_factory=AdjustmentSettings)
    min_points_per_image: int = 30
    #: Floor of the ray consensus test (workers/stages/absolute.py): a measurement outside
    #: the consensus of its point's rays is dropped (and named) only when also this far off.
    control_observation_tolerance_px: float = 5.0
    #: Ignored: control points are tested by their own stated sigmas and the model's
    #: precision (workers/stages/absolute.py), not a fixed distance. Kept for old job options.
    control_tolerance_m: float = 0.5
