"""Errors of the pipeline and the workers.

PipelineError                a job that cannot go on; ``stage`` and ``code`` say where/why
├── InputError               the block's inputs are wrong (a file, a line, a point named)
├── StageFailed              a stage's computation failed (geometry, too few images, ...)
└── Cancelled                the job was cancelled (between or inside a stage)
"""

from __future__ import annotations


class PipelineError(Exception):
    """A job that cannot go on. ``code`` is a short machine-readable reason."""

    code = "pipeline_error"

    def __init__(self, message: str, *, stage: str | None = None, code: str | None = None) -> None:
        super().__init__(message)
        self.stage = stage
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        msg = super().__str__()
        return f"{self.stage}: {msg}" if self.stage else msg


class InputError(PipelineError):
    code = "bad_input"


class StageFailed(PipelineError):
    code = "stage_failed"


class Cancelled(PipelineError):
    code = "canceled"
