"""The pipeline's stages, one short function each (DESIGN.md "Pipeline")."""

from .absolute import absolute
from .adjust import adjust
from .ingest import ingest
from .interior import interior
from .report import report
from .sfm import features, matching, sfm

__all__ = ["absolute", "adjust", "features", "ingest", "interior", "matching", "report", "sfm"]
