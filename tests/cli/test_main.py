"""The aerotri command line."""

from __future__ import annotations

from importlib.metadata import version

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
