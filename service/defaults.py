"""What a client may leave out, and which image files are taken, in one place: the API's schemas
and job options, the repository (the gcp_list.txt import), the CSV tables of a block folder, the
worker's block folder, ``aerotri submit`` and the synthetic blocks all read these.

They are the defaults of API.md's optional fields (``sigma_xy_m?``, ``sigma_z_m?``,
``sigma_px?``, ``sigma_position_m?``), each the value every copy had before they were gathered
here. Each answers "not stated"; it is not an estimate: the adjustment estimates every group's
sigma from the block as a variance component unless the job fixes it.
"""

from __future__ import annotations

#: Standard deviation of a given control or check point coordinate when none is stated (m),
#: X and Y (``sigma_xy_m``) and Z (``sigma_z_m``) alike.
POINT_SIGMA_M = 0.02

#: Standard deviation of an image measurement of a point when none is stated (px).
MEASUREMENT_SIGMA_PX = 0.5

#: Standard deviation of an image's GNSS position given without ``sigma_position_m`` (m); the
#: default of the job option ``default_gnss_sigma_m``.
GNSS_SIGMA_M = 0.5

#: File name suffixes of the images taken (compared in lower case): TIFF, JPEG and PNG, the
#: formats the upload's decode check reads (:func:`service.storage.inspect_image`).
IMAGE_SUFFIXES = (".tif", ".tiff", ".jpg", ".jpeg", ".png")
