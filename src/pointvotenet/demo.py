"""The one-command demonstration: synthesise, train, detect, evaluate, draw.

Everything goes under one output folder and every step resumes: a second run reuses the
rendered frames, the cached training examples and finished training runs.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pointvotenet.config import DEFAULT_PRESET, preset
from pointvotenet.errors import InputError
from pointvotenet.evaluation import Evaluation
from pointvotenet.layout import RunFolder


@dataclass
class DemoSettings:
    """What the demo builds (defaults: about 11 minutes on two CPU cores).

    Attributes:
        objects: built-in object ids to learn and find (see ``pointvotenet.synth.objects``).
        train_scenes, train_frames: training scenes and camera views per scene.
        test_scenes, test_frames: held-out scenes (another seed) and views per scene.
        preset: the config preset trained and used for detection.
        epochs: training epochs (None: the preset's).
        seed: seed of the training split; the test split uses ``seed + 1``.
    """

    objects: tuple[int, ...] = (5,)
    train_scenes: int = 40
    train_frames: int = 3
    test_scenes: int = 8
    test_frames: int = 2
    preset: str = DEFAULT_PRESET
    epochs: int | None = None
    seed: int = 0


@dataclass
class DemoResult:
    """Where the demo put its outputs, and its evaluation."""

    dataset_dir: Path
    results_csv: Path
    evaluation_json: Path
    overlays_dir: Path
    evaluation: Evaluation
    seconds_per_frame: float


def run_demo(out_dir: str | Path, settings: DemoSettings | None = None, cache_dir: str | Path | None = None,
             log: Callable[[str], None] = print) -> DemoResult:
    """Run the whole pipeline on built-in objects (see the module docstring)."""
    import numpy as np

    from pointvotenet import atomic
    from pointvotenet.benchmark import detector_estimator, frames_with_object, run_frames
    from pointvotenet.bop import BopDataset
    from pointvotenet.calibration import calibrate_run
    from pointvotenet.detector import Detector
    from pointvotenet.evaluation import evaluate
    from pointvotenet.results import write_bop_csv
    from pointvotenet.synth.generate import SynthConfig, generate
    from pointvotenet.synth.sources import builtin
    from pointvotenet.train import train
    from pointvotenet.viz import render_frames

    s = settings or DemoSettings()
    out_dir = Path(out_dir)
    available = {o.obj_id: o for o in builtin()}
    missing = [i for i in s.objects if i not in available]
    if missing or not s.objects:
        raise InputError(f"unknown built-in object(s) {missing}; expected ids among {sorted(available)}")
    objects = [available[i] for i in s.objects]
    preset(s.preset)  # an unknown name fails here, before any rendering
    data = out_dir / "data"
    config = SynthConfig(targets_per_scene=len(objects))
    log(f"[1/5] rendering {s.train_scenes} x {s.train_frames} training and {s.test_scenes} x {s.test_frames} "
        f"test frames of object(s) {', '.join(map(str, s.objects))} into {data}")
    generate(data, objects, s.train_scenes, s.train_frames, s.seed, "train", config)
    generate(data, objects, s.test_scenes, s.test_frames, s.seed + 1, "test", config)
    dataset = BopDataset(data)
    runs = {}
    for k, obj_id in enumerate(s.objects, start=1):
        run_dir = out_dir / "runs" / f"obj_{obj_id:06d}"
        log(f"[2/5] training object {obj_id} ({k}/{len(s.objects)}), {s.preset} preset, into {run_dir}")
        resume = RunFolder(run_dir).last.is_file()
        train(data, obj_id, run_dir, preset(s.preset), seed=s.seed, resume=resume, cache_dir=cache_dir, progress=True,
              log=log, epochs=s.epochs)
        log(f"      calibrated: {calibrate_run(run_dir, data, seed=s.seed).summary()}")
        runs[obj_id] = run_dir
    log("[3/5] detecting in the held-out test frames")
    rows, seconds = [], []
    for obj_id, run_dir in runs.items():
        frames = frames_with_object(dataset, "test", obj_id, min_visib=0.0)
        run = run_frames("PointVoteNet", detector_estimator(Detector(run_dir, seed=s.seed)), frames, obj_id)
        rows += run.rows
        seconds += run.frame_seconds
    results_csv = out_dir / "results.csv"
    write_bop_csv(results_csv, rows)
    log("[4/5] evaluating")
    evaluation = evaluate(dataset, rows, "test", s.objects)
    evaluation_json = out_dir / "evaluation.json"
    atomic.write_json(evaluation_json, evaluation.to_json())
    log("[5/5] drawing the poses")
    overlays = out_dir / "overlays"
    render_frames(dataset, list(dataset.frames("test")), rows, s.objects, True, overlays)
    return DemoResult(data, results_csv, evaluation_json, overlays, evaluation, float(np.median(seconds)) if seconds else float("nan"))
