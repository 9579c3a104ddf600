"""Block folders: the layout (:mod:`.reader`'s docstring), read by :func:`read_block` and
written by the writers of :mod:`.writer` (:func:`write_block` for a whole block)."""

from .reader import (
    SINGLE_CAMERA,
    ApproximateOrientation,
    BlockInputs,
    read_block,
)
from .writer import (
    APPROXIMATE_COLUMNS,
    CameraFile,
    add_image,
    camera_json,
    write_approximate,
    write_block,
    write_cameras,
    write_fiducials,
    write_observations,
    write_points,
    write_project,
)

__all__ = [
    "APPROXIMATE_COLUMNS",
    "SINGLE_CAMERA",
    "ApproximateOrientation",
    "BlockInputs",
    "CameraFile",
    "add_image",
    "camera_json",
    "read_block",
    "write_approximate",
    "write_block",
    "write_cameras",
    "write_fiducials",
    "write_observations",
    "write_points",
    "write_project",
]
