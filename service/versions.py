"""The installed version of a distribution (aerotri, pycolmap, numpy, ...): one lookup for
``aerotri --version`` and ``aerotri info``, the OpenAPI document, ``/v1/info``, the workers'
reports of themselves and the stage cache's keys."""

from __future__ import annotations

from importlib import metadata

#: The answer for a distribution that is not installed (e.g. aerotri run from a checkout that
#: was never installed).
UNKNOWN = "unknown"


def package_version(dist: str = "aerotri") -> str:
    """The version of the installed distribution ``dist`` (its metadata, not its module's
    ``__version__``), :data:`UNKNOWN` when it is not installed."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return UNKNOWN
