"""The ``aerotri`` command line (typer). More commands arrive with the pipeline and service."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import typer

app = typer.Typer(
    name="aerotri",
    help="Aerial triangulation: tie points, bundle block adjustment with control, reports.",
    no_args_is_help=True,
    add_completion=False,
)


def _version() -> str:
    try:
        return version("aerotri")
    except PackageNotFoundError:  # running from a checkout that is not installed
        return "0+unknown"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"aerotri {_version()}")
        raise typer.Exit()


@app.callback()
def main(
    show_version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """Aerial triangulation service and tools."""


@app.command()
def info() -> None:
    """Print the versions of aerotri and of the numeric libraries it uses."""
    import numpy
    import pyproj
    import scipy

    typer.echo(f"aerotri {_version()}")
    typer.echo(f"numpy {numpy.__version__}, scipy {scipy.__version__}")
    typer.echo(f"pyproj {pyproj.__version__}, PROJ {pyproj.proj_version_str}")
