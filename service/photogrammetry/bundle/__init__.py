"""Bundle block adjustment.

- :mod:`.problem`: the problem (unknowns, observations, weights, datum) and the names and
  units of its unknowns;
- :mod:`.solver`: the options, the result and :func:`.solver.adjust`, the Levenberg-Marquardt
  driver (blunder rounds, the self-calibration's hold rule, check points);
- :mod:`.linearize`: the observations' layout, the state, the whitened residuals and the
  normal-equation blocks (numba kernels in :mod:`._kernels`);
- :mod:`.normal_equations`: the reduced camera system (points eliminated by the Schur
  complement, bordered by the calibration) and its solution, the redundancy;
- :mod:`.datum`: the similarity directions of a free network and the datum and geometry
  checks;
- :mod:`.calibration_stats`: the self-calibration's statistics and hold rule;
- :mod:`.diagnostics`: why a run did not converge;
- :mod:`.statistics` (with :mod:`._kernels_stats`): cofactors, redundancy numbers, data
  snooping and calibration correlations on plain arrays;
- :mod:`.variance`: variance components and control point tests;
- :mod:`.self_calibration`: the self-calibration set-up of a block's cameras;
- :mod:`.results`: the adjusted block's results for the report (residuals of measured points,
  standard deviations, RMS) on plain arrays.
"""
