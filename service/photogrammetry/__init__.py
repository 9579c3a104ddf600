"""aerotri's photogrammetry core: pure numpy/scipy, no storage, no web, no pycolmap.

Modules: :mod:`.rotation`, :mod:`.collinearity`, :mod:`.transforms2d`, :mod:`.similarity3d`,
:mod:`.resection`, :mod:`.intersection`, :mod:`.relative`, and the errors in :mod:`.errors`.
Conventions are those of CONVENTIONS.md (shared with the project).
"""
