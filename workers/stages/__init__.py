"""The pipeline's stages, one short function each (DESIGN.md "Pipeline"), and their order.

:data:`STAGES` is the registry the runner (:mod:`workers.pipeline`) walks: each stage's name
(also the name of its function here and of its saved output) with its share of a typical run's
time (for the progress fraction and the estimate of the time left). The runner looks each
function up by name on this module when it runs it.
"""

from .absolute import absolute
from .adjust import adjust
from .ingest import ingest
from .interior import interior
from .report import report
from .sfm import features, matching, sfm

#: Stages in order with their share of a typical run's time (for the progress fraction).
STAGES: tuple[tuple[str, float], ...] = (
    ("ingest", 0.02),
    ("interior", 0.08),
    ("features", 0.25),
    ("matching", 0.25),
    ("sfm", 0.25),
    ("absolute", 0.03),
    ("adjust", 0.10),
    ("report", 0.02),
)

__all__ = [
    "STAGES",
    "absolute",
    "adjust",
    "features",
    "ingest",
    "interior",
    "matching",
    "report",
    "sfm",
]
