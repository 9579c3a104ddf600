"""``aerotri process BLOCK --out OUT``: the pipeline on a block folder, without a server."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from workers.block import read_block
from workers.errors import PipelineError
from workers.options import MatchingOptions, PipelineOptions
from workers.pipeline import run_pipeline


def process(
    block: Annotated[Path, typer.Argument(help="Block folder (images/, camera.txt, ...).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (work files, results/).")],
    strategy: Annotated[
        str, typer.Option(help="Pairs: exhaustive, sequential or spatial.")
    ] = "exhaustive",
    max_features: Annotated[int, typer.Option(help="SIFT features per image.")] = 8192,
    fresh: Annotated[bool, typer.Option(help="Start over instead of resuming.")] = False,
) -> None:
    """Run the aerial triangulation on a block folder and write the results to OUT/results:
    exterior.csv, exterior.opk, points.csv and report.json. A second run with the same OUT
    resumes after the last finished stage."""
    if strategy not in ("exhaustive", "sequential", "spatial"):
        raise typer.BadParameter(
            "expected exhaustive, sequential or spatial", param_hint="strategy"
        )
    try:
        inputs = read_block(block)
    except PipelineError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if fresh and out.exists():
        shutil.rmtree(out)
    options = PipelineOptions(
        matching=MatchingOptions(strategy=strategy, max_features=max_features)  # type: ignore[arg-type]
    )
    with Progress(
        TextColumn("{task.description:<10}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        transient=False,
    ) as bar:
        task = bar.add_task("ingest", total=1.0)

        def progress(stage: str, fraction: float) -> None:
            bar.update(task, completed=fraction, description=stage)

        try:
            result = run_pipeline(inputs, out, options, progress)
        except PipelineError as exc:
            bar.stop()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
    rep = result.report
    typer.echo(
        json.dumps(
            {k: rep[k] for k in ("sigma0", "oriented_images", "images", "summary")}, indent=1
        )
    )
    for w in rep.get("warnings", []):
        typer.echo(f"warning: {w}")
    typer.echo(f"results in {out / 'results'}")
