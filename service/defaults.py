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

#: Largest image taken, in pixels (the setting ``max_image_pixels``): 35000 x 35000 px. A
#: 23 cm x 23 cm film frame scanned at 7 um, the finest resolution common for aerial
#: triangulation, is 32 860 px a side, and a photogrammetric scanner scans the whole 24 cm of
#: the film's width with the fiducials and the data strip: 240 mm / 7 um = 34 290 px. This is
#: above OpenCV's own default cap of 2^30 px (32 768 x 32 768), which the service therefore
#: raises to it (:func:`service.storage.opencv_environment`). Decoded grey, as the pipeline
#: reads it, such an image is 1.2 GB (1 byte a pixel); the upload's decoding process peaks at
#: about 2.5 GB for 8-bit samples and 3.7 GB for 16-bit ones
#: (:func:`service.storage._decode_isolated`).
MAX_IMAGE_PIXELS = 35_000 * 35_000

#: Longest side of an image taken (px): OpenCV's CV_IO_MAX_IMAGE_WIDTH and _HEIGHT, 2^20.
MAX_IMAGE_SIDE = 1 << 20
