"""The store: SQLAlchemy 2 models, the engine (SQLite WAL / PostgreSQL) and Alembic migrations."""

from .engine import Database, open_database
from .models import (
    ApiKey,
    Base,
    Camera,
    Image,
    Job,
    Observation,
    Point,
    Project,
    Result,
    ResultExterior,
    ResultPoint,
    Worker,
)

__all__ = [
    "ApiKey",
    "Base",
    "Camera",
    "Database",
    "Image",
    "Job",
    "Observation",
    "Point",
    "Project",
    "Result",
    "ResultExterior",
    "ResultPoint",
    "Worker",
    "open_database",
]
