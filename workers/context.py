"""What a stage sees (:class:`StageContext`): the block's inputs, the job's options, the
work folder's store and paths, and the progress and cancel hooks.

It sits below both the stages (:mod:`workers.stages`) and the runner
(:mod:`workers.pipeline`), so that neither imports the other's module for it (an
import-linter layers contract in pyproject.toml keeps ``pipeline > stages > context``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

from service.options import JobOptions

from .block import BlockInputs
from .errors import Cancelled
from .outputs import StageOutput
from .store import StageStore, WorkDir

CancelFn = Callable[[], bool]
_O = TypeVar("_O", bound=StageOutput)


class ReportProgress(Protocol):
    """A stage's progress hook: the fraction of the stage done (0..1) and, optionally, what
    it is doing in words a person follows ("12 of 40 images")."""

    def __call__(self, fraction: float, detail: str | None = None) -> None: ...


@dataclass
class StageContext:
    """What a stage sees: the inputs, options, the store, and progress/cancel hooks."""

    inputs: BlockInputs
    workdir: Path
    options: JobOptions
    store: StageStore
    stage: str
    report_progress: ReportProgress
    cancelled: CancelFn
    warnings: list[str] = field(default_factory=list)
    t0: float = field(default_factory=time.perf_counter)
    #: The digest of the code that runs the stage (workers.cache.code_digest), saved with its
    #: output: a work folder resumed by other code recomputes from the first stage it wrote.
    code: str | None = None

    def save(self, meta: dict[str, Any], arrays: dict[str, Any] | None = None) -> None:
        """Save this stage's output (marks it done), with its time and warnings."""
        meta = {**meta, "_seconds": time.perf_counter() - self.t0, "_warnings": self.warnings}
        if self.code is not None:
            meta["_code"] = self.code
        self.store.save(self.stage, meta, arrays)

    def load(self, stage: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """The saved output of an earlier stage, as the store's dicts."""
        return self.store.load(stage)

    def save_output(self, output: StageOutput) -> None:
        """Save this stage's typed output (:mod:`workers.outputs`)."""
        if self.stage != output.STAGE:
            raise TypeError(f"stage {self.stage} cannot save the output of {output.STAGE}")
        self.save(*output.to_json())

    def output(self, kind: type[_O]) -> _O:
        """The typed output of an earlier stage (:mod:`workers.outputs`)."""
        return self.store.output(kind)

    @property
    def paths(self) -> WorkDir:
        """The paths of the work folder (:class:`~workers.store.WorkDir`)."""
        return WorkDir(self.workdir)

    def check_cancel(self) -> None:
        if self.cancelled():
            raise Cancelled("the job was canceled", stage=self.stage)
