"""Commands that learn: ``train`` and ``calibrate``."""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import typer

from pointvotenet import atomic
from pointvotenet.cli.entry import app
from pointvotenet.cli.options import parse_ids
from pointvotenet.config import DEFAULT_PRESET
from pointvotenet.errors import PointVoteNetError
from pointvotenet.workers import default_workers

WORKERS_HELP = ("Processes that build the training examples and detect the calibration frames, 2 by default (1 on one "
                "core): the same examples and poses as one process, each using cores / workers threads; one under torchrun.")


@app.command("train")
def train_command(
    dataset_dir: Path = typer.Argument(..., help="A BOP dataset (real, or made by 'pointvotenet synth')."),
    object_id: int = typer.Option(None, "--object", help="BOP id of the one object to learn (--out is then a run folder)."),
    objects: str = typer.Option(None, "--objects", help="'all' or comma-separated BOP ids: learn each into a model set (--out is then a folder of run folders obj_000001/..., resumed object by object when run again)."),
    out: Path = typer.Option(..., "--out", help="Run folder (best.pt, last.pt, config.yaml, metrics.jsonl) or, with --objects, model-set folder."),
    preset_name: str = typer.Option(DEFAULT_PRESET, "--preset", help="Config preset: 'fast' (for a laptop CPU: 512 points, 256-wide encoder, 8 epochs and a 9th at a tenth of the learning rate, scenes thinned to 6 mm), 'cpu' (the same with 4 mm thinning) or 'paper' (2048 points, 1024-wide encoder, 80 epochs)."),
    config_file: Path = typer.Option(None, "--config", help="A YAML config (as written into run folders) instead of a preset."),
    epochs: int = typer.Option(None, min=1, help="Total epochs (default: the preset's, or the resumed run's)."),
    rgb: bool = typer.Option(True, "--rgb/--no-rgb", help="Use RGB as point features (needs colour images)."),
    split: str = typer.Option("train", help="Split with the annotated training frames."),
    device: str = typer.Option("cpu", help="cpu or cuda (cuda:N); under torchrun each process takes its LOCAL_RANK GPU."),
    seed: int = typer.Option(0, help="Seed of example generation, validation split, initialisation and batch order."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.pt (--objects always resumes)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start afresh in an --out that holds a run of the same object (another object's is still refused)."),
    cache_dir: Path = typer.Option(Path("~/.cache/pointvotenet").expanduser(), help="Where generated training examples are cached and reused."),
    calibrate: bool = typer.Option(True, "--calibrate/--no-calibrate", help="After training, set the run's detection threshold on its validation frames (1-2 s per frame with fast on 2 cores; see 'pointvotenet calibrate')."),
    workers: int = typer.Option(default_workers(), min=1, help=WORKERS_HELP),
) -> None:
    """Train the PointNet classifier and keypoint segmenter of one object, or of several into a model set (data-parallel under torchrun)."""
    from pointvotenet.config import load_config, preset
    from pointvotenet.training.train import train, train_objects

    if (object_id is None) == (objects is None):
        raise PointVoteNetError("give exactly one of --object ID and --objects all|ID,ID,...")
    atomic.check_output_dir(out)
    atomic.check_output_dir(cache_dir)
    config = load_config(config_file) if config_file else preset(preset_name)
    if objects is not None:
        if epochs is not None:
            config.training.epochs = epochs
        ids = None if objects == "all" else parse_ids(objects)
        train_objects(dataset_dir, ids, out, config, split=split, use_rgb=rgb, device=device, seed=seed,
                      cache_dir=cache_dir, progress=True, log=typer.echo, calibrate=calibrate, workers=workers)
        typer.echo(f"model set in {out}")
        return
    result = train(dataset_dir, object_id, out, config, split=split, use_rgb=rgb, device=device, seed=seed,
                   resume=resume, cache_dir=cache_dir, progress=True, log=typer.echo, epochs=epochs, overwrite=overwrite,
                   workers=workers)
    if result.metrics:
        best = result.metrics[result.best_epoch - 1]
        on = "val" if best.get("accuracy_on", "validation") == "validation" else "train (no validation frame)"
        typer.echo(f"best epoch {result.best_epoch}: {on} cls acc {best['cls_acc']:.3f}, seg acc {best['seg_acc']:.3f}, "
                   f"fg seg acc {best['fg_seg_acc']:.3f}; checkpoints in {result.run_dir}")
    if calibrate and not result.num_val:
        warnings.warn(f"{out}: not calibrated: training held out no validation frame (too few frames); every "
                      f"verified pose will be reported")
    elif calibrate and int(os.environ.get("RANK", "0")) == 0:
        calibrate_and_say(out, dataset_dir, device, seed, workers=workers)



def calibrate_and_say(run_dir: Path, dataset_dir: Path, device: str, seed: int, max_absent: int | None = None,
               wrong_as_false: bool | None = None, erase_object: bool | None = None,
               acceptor: bool | None = None, workers: int = 1) -> None:
    from pointvotenet.training.calibration import calibrate_run

    result = calibrate_run(run_dir, dataset_dir, max_absent, device, seed, wrong_as_false=wrong_as_false,
                           erase_object=erase_object, acceptor=acceptor, workers=workers)
    typer.echo(f"calibrated {run_dir}: {result.summary()}")



@app.command("calibrate")
def calibrate_command(
    run_dir: Path = typer.Argument(..., help="A run folder written by 'pointvotenet train'."),
    dataset_dir: Path = typer.Argument(..., help="The BOP dataset it was trained on (its validation frames are read from there)."),
    absent_frames: int = typer.Option(None, min=0, help="At most this many frames of the split without the object (evenly spread) where any pose is a false one. Default: the run's calibration.absent_frames (48 in every preset)."),
    device: str = typer.Option("cpu", help="cpu or cuda."),
    seed: int = typer.Option(0, help="Seed of the sphere sampling."),
    count_wrong: bool = typer.Option(None, "--count-wrong/--no-count-wrong", help="Count a wrong best pose on a validation frame as a false one: a tighter threshold that reports fewer wrong poses and finds fewer objects (measured on the third hard split for the eight LM-O objects: recall 67.1 against 70.6 %, 81 against 72 % of the reported poses right). Default: the run's calibration.wrong_as_false (off in every preset)."),
    erase_object: bool = typer.Option(None, "--erase-object/--no-erase-object", help="Also detect on every validation frame with the object erased (no depth on the pixels within training.background_threshold_m, 2 cm, of the posed model), the best pose there a false one: frames without the object for a dataset in which every frame shows it, at twice the calibration time (measured on the eight LM-O objects: recall 60.5 against 70.6 % on the third hard split, 86 against 72 % of the reported poses right, no false pose on the real LINEMOD frame at five seeds against 7). Default: the run's calibration.erase_object (off in every preset)."),
    workers: int = typer.Option(default_workers(), min=1, help="Processes that detect the frames, 2 by default (1 on one core): the same poses as one process, each using cores / workers threads."),
    acceptor: bool = typer.Option(None, "--acceptor/--no-acceptor", help="Also fit the acceptor that then decides which poses are reported: a logistic regression on four numbers of each pose (log l_loc, the share of its silhouette the depth image explains, the share where the camera sees through it, the share of its anchor's foreground it explains), right poses of the validation frames against false ones (frames without the object, and the validation frames with it erased, as --erase-object). A pose is reported at probability >= calibration.min_probability (0.5). Default: the run's calibration.acceptor (on in the cpu and fast presets)."),
) -> None:
    """Set what a run reports (its acceptor, or its l_loc threshold) from its held-out validation frames.

    Detects with no threshold on the validation frames and on frames without the object; a best pose is right under 0.1 diameter ADD (ADD-S if symmetric), and false on a frame without the object. The threshold keeping the most right poses minus false ones goes into calibration.json, with the acceptor fitted on the same poses (--acceptor), the checkpoint epoch they hold for and what they were chosen from; checkpoints and config are not touched. 'train' does this at its end unless --no-calibrate.
    """
    calibrate_and_say(run_dir, dataset_dir, device, seed, absent_frames, count_wrong, erase_object, acceptor, workers)
