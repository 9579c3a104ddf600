"""The aerial triangulation pipeline of one job: stages, resume, progress, cancel, timings.

``run_pipeline(inputs, workdir, options, progress, cancelled)`` runs the stages in order
(DESIGN.md "Pipeline"): ingest, interior, features, matching, sfm, absolute, adjust, report.
Each stage is a short function in :mod:`workers.stages` that loads what earlier stages saved,
calls the library, and saves its own output in ``<workdir>/stages`` (:class:`StageStore`);
a second run over the same work folder resumes after the last finished stage. ``cancelled``
is checked between stages and handed to the long ones (pycolmap's extraction, matching and
mapping), which raise :class:`~workers.errors.Cancelled`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .block import BlockInputs
from .errors import Cancelled, PipelineError, StageFailed
from .options import PipelineOptions
from .store import StageStore

ProgressFn = Callable[[str, float], None]
CancelFn = Callable[[], bool]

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


@dataclass
class StageContext:
    """What a stage sees: the inputs, options, the store, and progress/cancel hooks."""

    inputs: BlockInputs
    workdir: Path
    options: PipelineOptions
    store: StageStore
    stage: str
    report_progress: Callable[[float], None]
    cancelled: CancelFn
    warnings: list[str] = field(default_factory=list)
    t0: float = field(default_factory=time.perf_counter)

    def save(self, meta: dict[str, Any], arrays: dict[str, Any] | None = None) -> None:
        """Save this stage's output (marks it done), with its time and warnings."""
        meta = {**meta, "_seconds": time.perf_counter() - self.t0, "_warnings": self.warnings}
        self.store.save(self.stage, meta, arrays)

    def load(self, stage: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """The saved output of an earlier stage."""
        return self.store.load(stage)

    def check_cancel(self) -> None:
        if self.cancelled():
            raise Cancelled("the job was canceled", stage=self.stage)


@dataclass(frozen=True)
class PipelineResult:
    """Where the results are and how long each stage took (seconds; resumed stages: 0)."""

    workdir: Path
    timings: dict[str, float]
    resumed: tuple[str, ...]
    report: dict[str, Any]


def run_pipeline(
    inputs: BlockInputs,
    workdir: Path | str,
    options: PipelineOptions | None = None,
    progress: ProgressFn | None = None,
    cancelled: CancelFn | None = None,
    *,
    stop_after: str | None = None,
) -> PipelineResult:
    """Run (or resume) the pipeline; see the module docstring.

    ``stop_after`` ends the run after the named stage (for tests and for resuming).
    """
    from . import stages as stage_functions

    opts = options or PipelineOptions()
    wd = Path(workdir)
    store = StageStore(wd)
    notify = progress or (lambda stage, fraction: None)
    is_cancelled = cancelled or (lambda: False)
    total = sum(w for _, w in STAGES)
    done_weight = 0.0
    timings: dict[str, float] = {}
    resumed: list[str] = []
    for name, weight in STAGES:
        if store.done(name):
            resumed.append(name)
            meta, _ = store.load(name)
            timings[name] = float(meta.get("_seconds", 0.0))
            done_weight += weight
            notify(name, done_weight / total)
            continue
        if is_cancelled():
            raise Cancelled("the job was canceled", stage=name)
        base = done_weight

        def report(
            fraction: float, base: float = base, weight: float = weight, name: str = name
        ) -> None:
            notify(name, (base + weight * min(max(fraction, 0.0), 1.0)) / total)

        ctx = StageContext(inputs, wd, opts, store, name, report, is_cancelled)
        notify(name, base / total)
        t0 = time.perf_counter()
        try:
            getattr(stage_functions, name)(ctx)
        except PipelineError as exc:
            exc.stage = exc.stage or name
            raise
        except (ValueError, ArithmeticError) as exc:
            # The library's errors (PhotogrammetryError is a ValueError) name what is wrong.
            raise StageFailed(str(exc), stage=name) from exc
        timings[name] = time.perf_counter() - t0
        done_weight += weight
        notify(name, done_weight / total)
        if stop_after == name:
            break
    report_meta: dict[str, Any] = store.load("report")[0] if store.done("report") else {}
    return PipelineResult(wd, timings, tuple(resumed), report_meta)
