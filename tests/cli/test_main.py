"""The aerotri command line."""

from __future__ import annotations

import subprocess
from importlib.metadata import version
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.main import app


def test_version() -> None:
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"aerotri {version('aerotri')}"


def test_info_names_proj() -> None:
    result = CliRunner().invoke(app, ["info"])
    assert result.exit_code == 0
    assert "PROJ" in result.stdout


def test_the_workers_of_serve_get_the_pixel_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A worker reads the stored images with OpenCV (the interior stage): it is started with the
    # same pixel limit as the upload's check, so an image the check took is one it can read.
    from cli.service import _Workers
    from service.config import Settings

    seen: list[dict[str, str]] = []

    def popen(args: list[str], env: dict[str, str]) -> None:
        seen.append(env)

    monkeypatch.setattr(subprocess, "Popen", popen)
    _Workers(1, Settings(data_dir=tmp_path, max_image_pixels=1234567)).spawn()
    assert seen[0]["OPENCV_IO_MAX_IMAGE_PIXELS"] == "1234567"
