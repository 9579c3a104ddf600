"""Synthetic data with known truth, apart from the numeric core it is built on (numpy/scipy
only, like the core; it imports :mod:`service.photogrammetry`, never the other way round).

- :mod:`.simulate`: seeded synthetic blocks (flight plan, terrain, control, observations with
  noise and blunders) as a bundle problem with its truth.
- :mod:`.scan`: synthetic film scans with known geometry (fiducials, texture, noise), rendered
  whole or window by window.
- :mod:`.render`: images of a synthetic block, traced back through the camera onto the terrain.
"""
