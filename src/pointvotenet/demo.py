"""The one-command demonstration: synthesise, train, detect, evaluate, draw.

Everything goes under one output folder and every step resumes: a second run reuses the
rendered frames, the cached training examples and finished training runs. Besides the
held-out frames of the learnt objects, the demo renders frames that hold another built-in
object in their place (``absent/``): any pose reported there is false, and the demo counts them.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pointvotenet.config import DEFAULT_PRESET, Config, preset
from pointvotenet.errors import InputError
from pointvotenet.evaluation.add_recall import Evaluation
from pointvotenet.layout import RunFolder


@dataclass
class DemoSettings:
    """What the demo builds (defaults: 6-8 minutes on two CPU cores, docs/results.md).

    Attributes:
        objects: built-in object ids to learn and find (see ``pointvotenet.synth.objects``).
            The duck (6): 100 % of its held-out frames at three seeds with these settings,
            where the drill (5), whose two sides mirror each other, reached 84-88 %
            (docs/results.md).
        train_scenes, train_frames: training scenes and camera views per scene.
        test_scenes, test_frames: held-out scenes (another seed) and views per scene.
        absent_scenes: held-out scenes (a third seed, ``test_frames`` views each) where the
            first built-in object not learnt stands in place of the learnt ones.
        preset: the config preset trained and used for detection.
        epochs: training epochs (None: the preset's). The demo's 5, the last ``decay_epochs``
            of them at the preset's decayed learning rate, were as accurate on its held-out
            frames over three seeds (88.5 % on average) as the ``fast`` preset's 9 with one
            decayed (85.4 %), in 5/9 of the training time (docs/results.md).
        decay_epochs: the last epochs at the decayed learning rate (None: the preset's); at
            most ``epochs - 1``, so that one epoch at least runs at the full rate.
        seed: seed of the training split; the test split uses ``seed + 1``.
    """

    objects: tuple[int, ...] = (6,)
    train_scenes: int = 60
    train_frames: int = 3
    test_scenes: int = 16
    test_frames: int = 2
    absent_scenes: int = 8
    preset: str = DEFAULT_PRESET
    epochs: int | None = 5
    decay_epochs: int | None = 2
    seed: int = 0

    def training_config(self) -> Config:
        """The preset with the demo's schedule."""
        config = preset(self.preset)
        t = config.training
        if self.epochs is not None:
            t.epochs = self.epochs
        if self.decay_epochs is not None:
            t.decay_epochs = max(0, min(self.decay_epochs, t.epochs - 1))
        return config


@dataclass
class DemoResult:
    """Where the demo put its outputs, and its evaluation."""

    dataset_dir: Path
    results_csv: Path
    evaluation_json: Path
    overlays_dir: Path
    evaluation: Evaluation
    seconds_per_frame: float
    absent_frames: int = 0
    false_poses: dict[int, int] = field(default_factory=dict)


def run_demo(out_dir: str | Path, settings: DemoSettings | None = None, cache_dir: str | Path | None = None,
             log: Callable[[str], None] = print) -> DemoResult:
    """Run the whole pipeline on built-in objects (see the module docstring)."""
    import numpy as np

    from pointvotenet import atomic
    from pointvotenet.detection.detector import Detector
    from pointvotenet.evaluation.add_recall import evaluate
    from pointvotenet.evaluation.benchmark import detector_estimator, frames_with_object, run_frames
    from pointvotenet.evaluation.viz import render_frames
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.results import write_bop_csv
    from pointvotenet.synth.generate import SynthConfig, generate
    from pointvotenet.synth.sources import builtin
    from pointvotenet.training.calibration import calibrate_run
    from pointvotenet.training.train import train
    from pointvotenet.workers import default_workers

    s = settings or DemoSettings()
    out_dir = Path(out_dir)
    available = {o.obj_id: o for o in builtin()}
    missing = [i for i in s.objects if i not in available]
    if missing or not s.objects:
        raise InputError(f"unknown built-in object(s) {missing}; expected ids among {sorted(available)}")
    objects = [available[i] for i in s.objects]
    stand_in = next((o for i, o in sorted(available.items()) if i not in s.objects), None)
    if stand_in is None and s.absent_scenes:
        raise InputError("no built-in object is left to stand in the frames without the learnt ones; learn fewer "
                         "objects, or give --absent-scenes 0")
    preset(s.preset)  # an unknown name fails here, before any rendering
    data, absent_data = out_dir / "data", out_dir / "absent"
    config = SynthConfig(targets_per_scene=len(objects))
    log(f"[1/5] rendering {s.train_scenes} x {s.train_frames} training and {s.test_scenes} x {s.test_frames} "
        f"test frames of object(s) {', '.join(map(str, s.objects))} into {data}"
        + (f", and {s.absent_scenes} x {s.test_frames} frames holding object {stand_in.obj_id} in their place into "
           f"{absent_data}" if s.absent_scenes else ""))
    generate(data, objects, s.train_scenes, s.train_frames, s.seed, "train", config)
    generate(data, objects, s.test_scenes, s.test_frames, s.seed + 1, "test", config)
    if s.absent_scenes:
        generate(absent_data, [stand_in], s.absent_scenes, s.test_frames, s.seed + 2, "test", SynthConfig(targets_per_scene=1))
    dataset = BopDataset(data)
    runs = {}
    for k, obj_id in enumerate(s.objects, start=1):
        run_dir = out_dir / "runs" / f"obj_{obj_id:06d}"
        log(f"[2/5] training object {obj_id} ({k}/{len(s.objects)}), {s.preset} preset, into {run_dir}")
        resume = RunFolder(run_dir).last.is_file()
        # epochs again for a resumed run, which trains on with its own stored config (extended to them)
        train(data, obj_id, run_dir, s.training_config(), seed=s.seed, resume=resume, cache_dir=cache_dir,
              progress=True, log=log, epochs=s.epochs, workers=default_workers())
        log(f"      calibrated: {calibrate_run(run_dir, data, seed=s.seed, workers=default_workers()).summary()}")
        runs[obj_id] = run_dir
    log("[3/5] detecting in the held-out test frames" + (" and in the frames without the learnt objects" if s.absent_scenes else ""))
    absent_frames = list(BopDataset(absent_data).frames("test")) if s.absent_scenes else []
    rows, seconds, false_poses = [], [], {}
    for obj_id, run_dir in runs.items():
        estimate = detector_estimator(Detector(run_dir, seed=s.seed))
        frames = frames_with_object(dataset, "test", obj_id, min_visib=0.0)
        run = run_frames("PointVoteNet", estimate, frames, obj_id)
        rows += run.rows
        seconds += run.frame_seconds
        false_poses[obj_id] = len(run_frames("PointVoteNet", estimate, absent_frames, obj_id).rows) if absent_frames else 0
    results_csv = out_dir / "results.csv"
    write_bop_csv(results_csv, rows)
    log("[4/5] evaluating")
    evaluation = evaluate(dataset, rows, "test", s.objects)
    evaluation_json = out_dir / "evaluation.json"
    atomic.write_json(evaluation_json, evaluation.to_json())
    log("[5/5] drawing the poses")
    overlays = out_dir / "overlays"
    render_frames(dataset, list(dataset.frames("test")), rows, s.objects, True, overlays)
    return DemoResult(data, results_csv, evaluation_json, overlays, evaluation, float(np.median(seconds)) if seconds else float("nan"),
                      len(absent_frames), false_poses)
