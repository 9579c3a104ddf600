"""aerotri's photogrammetry core: pure numpy/scipy (numba for compiled kernels), no storage,
no web, no pycolmap. The synthetic blocks and scans built on it are in
:mod:`service.synthetic`.

- :mod:`.rotation`, :mod:`.collinearity`: the conventions of CONVENTIONS.md (shared docs).
- :mod:`.transforms2d`, :mod:`.similarity3d`: plane and spatial transforms by least squares.
- :mod:`.resection`, :mod:`.intersection`, :mod:`.relative`: orientation methods.
- :mod:`.control`: placing a model by control, the datum rule; :mod:`.sfm_model`: an
  oriented model as arrays (its GSD, a similarity applied, models merged, measurements at
  one spot).
- :mod:`.calibration`, :mod:`.distortion`, :mod:`.fiducials`, :mod:`.interior`: calibration
  protocols, lens distortion, fiducial detection and the per-image interior orientation.
- :mod:`.bundle`: the bundle block adjustment (problem, solver, its statistics on plain
  arrays, variance components, self-calibration set-up).
- :mod:`.errors`: the one error tree of the library.
"""
