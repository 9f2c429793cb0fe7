"""The ``demo`` command (:mod:`pointvotenet.demo`)."""
from __future__ import annotations

import time
from pathlib import Path

import typer

from pointvotenet.cli.entry import app
from pointvotenet.cli.options import evaluation_table, parse_ids
from pointvotenet.demo import DemoSettings, run_demo

_DEFAULTS = DemoSettings()


@app.command()
def demo(
    out: Path = typer.Option(Path("pointvotenet-demo"), "--out", help="Folder for everything the demo makes (data, runs, results, overlays)."),
    objects: str = typer.Option(",".join(map(str, _DEFAULTS.objects)), help="Comma-separated built-in object ids to learn (6 = duck, 5 = drill: the drill, whose sides mirror each other, is harder for the demo's short training, docs/results.md; each object adds 6-8 minutes on two cores)."),
    train_scenes: int = typer.Option(_DEFAULTS.train_scenes, min=1, help="Synthetic training scenes (table layouts)."),
    train_views: int = typer.Option(_DEFAULTS.train_frames, min=1, help="Camera views of each training scene."),
    test_scenes: int = typer.Option(_DEFAULTS.test_scenes, min=1, help=f"Held-out test scenes ({_DEFAULTS.test_frames} views each, another seed)."),
    absent_scenes: int = typer.Option(_DEFAULTS.absent_scenes, min=0, help=f"Held-out scenes ({_DEFAULTS.test_frames} views each, a third seed) holding another built-in object instead of the learnt ones; poses there are false (0: none)."),
    preset_name: str = typer.Option(_DEFAULTS.preset, "--preset", help="Config preset to train and detect with: fast, cpu or paper."),
    epochs: int = typer.Option(_DEFAULTS.epochs, min=1, help="Training epochs (the fast and cpu presets have 9; the demo's 5 were as accurate on its frames over three seeds in 5/9 of the time, docs/results.md)."),
    decay_epochs: int = typer.Option(_DEFAULTS.decay_epochs, min=0, help="The last epochs at a tenth of the learning rate (at most --epochs minus 1)."),
    seed: int = typer.Option(_DEFAULTS.seed, help="Seed of the whole demo."),
    cache_dir: Path = typer.Option(Path("~/.cache/pointvotenet").expanduser(), help="Where training examples are cached."),
) -> None:
    """Synthesise built-in objects, train the fast preset, calibrate, detect in held-out frames, evaluate and draw (6-8 min on two cores)."""
    from rich.console import Console

    settings = DemoSettings(objects=tuple(parse_ids(objects) or ()), train_scenes=train_scenes, train_frames=train_views,
                            test_scenes=test_scenes, absent_scenes=absent_scenes, preset=preset_name, epochs=epochs,
                            decay_epochs=decay_epochs, seed=seed)
    start = time.perf_counter()
    result = run_demo(out, settings, cache_dir, log=typer.echo)
    Console().print(evaluation_table(result.evaluation, f"PointVoteNet on {result.dataset_dir}/test"))
    scores = result.evaluation.objects.values()
    right = sum(round(s.recall[result.evaluation.threshold] * s.n) for s in scores)
    typer.echo(f"done in {(time.perf_counter() - start) / 60:.1f} min: ADD(-S) recall {result.evaluation.mean_recall * 100:.1f} % "
               f"({right} of {sum(s.n for s in scores)} held-out targets right), median {result.seconds_per_frame:.2f} s per frame")
    if result.absent_frames:
        counts = ", ".join(f"object {i}: {n}" for i, n in sorted(result.false_poses.items()))
        typer.echo(f"false poses in the {result.absent_frames} frames without the learnt objects: {counts}")
    typer.echo(f"results: {result.results_csv}, scores: {result.evaluation_json}")
    typer.echo(f"pictures: {result.overlays_dir}/ (magenta: estimated pose, yellow outline: ground truth)")
    typer.echo("next, your own object: pointvotenet synth data/mine --objects my_part.ply --units mm --style clutter, "
               "then pointvotenet train data/mine --object 1 --out runs/mine (README, 'Your own object')")
