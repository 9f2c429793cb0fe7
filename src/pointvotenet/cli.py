"""The ``pointvotenet`` command line: a thin shell over the library.

Heavy imports happen inside the commands so that ``--help`` is instant. Every error of this
package (:class:`PointVoteNetError`) is printed on one line and exits with status 1.
"""
from __future__ import annotations

import sys
import warnings
from pathlib import Path

import typer

from pointvotenet import __version__
from pointvotenet.errors import PointVoteNetError

app = typer.Typer(
    name="pointvotenet",
    help="Find known rigid objects in depth images and point clouds and return their 6-DoF pose (PointVoteNet).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pointvotenet {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", help="Print the version and exit.", callback=_version, is_eager=True),
) -> None:
    """PointVoteNet (Hagelskjaer & Buch): PointNet proposals, keypoint segmentation, rotational subgroup voting, ICP."""


@app.command()
def info(
    dataset_dir: Path = typer.Argument(..., help="A BOP dataset folder (models/ and split folders)."),
    models: str = typer.Option("models", help="Name of the models folder inside DATASET_DIR."),
) -> None:
    """Summarise a BOP dataset: objects (diameter, symmetries), splits, scenes, frames, annotated instances."""
    from rich.console import Console
    from rich.table import Table

    from pointvotenet.bop import BopDataset

    dataset = BopDataset(dataset_dir, models_dir=models)
    console = Console()
    objects = Table(title=f"Objects in {dataset.models_dir}")
    for column in ("obj_id", "diameter (mm)", "size x/y/z (mm)", "symmetries", "model file"):
        objects.add_column(column, justify="right" if column != "model file" else "left")
    for obj_id, obj in sorted(dataset.objects.items()):
        symmetry = []
        if obj.symmetries_discrete:
            symmetry.append(f"{len(obj.symmetries_discrete)} discrete")
        if obj.symmetries_continuous:
            symmetry.append(f"{len(obj.symmetries_continuous)} continuous")
        path = dataset.model_path(obj_id)
        objects.add_row(
            str(obj_id),
            f"{obj.diameter_m * 1e3:.1f}",
            "/".join(f"{s * 1e3:.0f}" for s in obj.size_m),
            ", ".join(symmetry) or "none",
            path.name if path.is_file() else f"{path.name} (missing)",
        )
    console.print(objects)
    splits = Table(title="Splits")
    for column in ("split", "scenes", "frames", "instances", "instances per object"):
        splits.add_column(column, justify="left" if column in ("split", "instances per object") else "right")
    for split in dataset.splits():
        scene_ids = dataset.scene_ids(split)
        frames = instances = 0
        per_object: dict[int, int] = {}
        for frame in dataset.frames(split, scene_ids):
            frames += 1
            instances += len(frame.instances)
            for inst in frame.instances:
                per_object[inst.obj_id] = per_object.get(inst.obj_id, 0) + 1
        per = ", ".join(f"{k}: {v}" for k, v in sorted(per_object.items()))
        splits.add_row(split, str(len(scene_ids)), str(frames), str(instances), per)
    console.print(splits)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def main() -> None:
    """Console entry point: run the app, turning package errors into one line and exit 1."""
    warnings.showwarning = _one_line_warning
    try:
        app()
    except PointVoteNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
