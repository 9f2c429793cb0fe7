"""Benchmark: every object of a model set at once against one object at a time.

    .venv/bin/python benchmarks/model_set_benchmark.py MODELS_DIR DATASET_DIR [--split test]
        [--train-split train] [--train-frames 24] [--max-frames 40] [--min-visib 0.3]
        [--workers 2] [--json OUT.json]

Four measurements, in one sitting on this machine:

1. **Example building**, the part of training that the objects share: the first
   ``--train-frames`` frames of ``--train-split`` (those showing any object of the set) in
   one pass for every object, against one pass per object (each reading, thinning and
   featurising the frames again). Both are projected to the whole split by its frame counts.
2. **Training** itself, per object (the networks are per object, so all at once and one by
   one train the same epochs): the seconds its epochs took when it was trained (the run's
   ``metrics.jsonl``, with the code and the load of that day), and what they take with
   today's code: ``--steps`` training steps of its network timed now, in float32 and with
   bfloat16 autocast, times its steps (its examples projected from the sample) and epochs.
   With 1 this gives the total training time of the set either way.
3. **Detection** on the frames of ``--split`` (``--max-frames`` of them): the model set in one
   pass (the scene stage once per frame) against each object's detector on its own (the
   scene stage again for each), with the seconds per frame and the ADD(-S) recall per object
   at 0.1 d (targets at least ``--min-visib`` visible) of both.
4. **Detection over worker processes** (``detect --workers``), the same frames: the wall clock
   per frame of ``--workers`` processes, their start-up included and, apart, the seconds to
   the first frame's result (1: skipped).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def example_building(dataset, split: str, detectors: dict, frames: int) -> dict[str, float]:
    """Seconds to build the examples of the first ``frames`` frames: one pass for all objects,
    and the sum of one pass per object; and the split's frame counts to project them."""
    import tempfile

    from pointvotenet.training.dataset_builder import build_examples_for_objects, object_model, training_frames

    config = next(iter(detectors.values())).config
    use_rgb = next(iter(detectors.values())).use_rgb
    ids = sorted(detectors)
    shown = {i: {(f.scene_id, f.im_id) for f in training_frames(dataset, split, i)} for i in ids}
    union = [f for f in dataset.frames(split) if any((f.scene_id, f.im_id) in shown[i] for i in ids)]
    chosen = {(f.scene_id, f.im_id) for f in union[:frames]}
    subset = _FrameSubset(dataset, split, chosen)
    models = {i: object_model(dataset, i, config) for i in ids}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        stores = build_examples_for_objects(subset, split, models, config, use_rgb, 0, Path(tmp) / "together", progress=False)
        together = time.perf_counter() - start
        examples = {i: len(stores[i]) for i in ids}
        alone = 0.0
        for i in ids:
            start = time.perf_counter()
            build_examples_for_objects(subset, split, {i: models[i]}, config, use_rgb, 0, Path(tmp) / f"alone{i}", progress=False)
            alone += time.perf_counter() - start
    per_object_frames = sum(len(s) for s in shown.values())
    sampled_object_frames = sum(len(s & chosen) for s in shown.values())
    sampled = {i: len(shown[i] & chosen) for i in ids}
    projected = {i: examples[i] * len(shown[i]) / max(sampled[i], 1) for i in ids}
    return {"frames": len(chosen), "together_s": together, "alone_s": alone, "split_frames": len(union),
            "split_object_frames": per_object_frames, "sampled_object_frames": sampled_object_frames,
            "projected_examples": projected}


class _FrameSubset:
    """A dataset seen through a subset of the frames of one split (for timing a sample)."""

    def __init__(self, dataset, split: str, keep: set[tuple[int, int]]):
        self._dataset, self._split, self._keep = dataset, split, keep

    def __getattr__(self, name):
        return getattr(self._dataset, name)

    def frames(self, split: str, *args, **kwargs):
        frames = self._dataset.frames(split, *args, **kwargs)
        return [f for f in frames if split != self._split or (f.scene_id, f.im_id) in self._keep]


def training_seconds(run_dir: Path) -> float:
    """The measured seconds of a run's epochs (its metrics.jsonl)."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return float(sum(json.loads(line)["seconds"] for line in lines if line.strip()))


def detection(dataset, split: str, model_set, frames, min_visib: float) -> dict:
    """Seconds per frame and ADD(-S) recall per object: the set in one pass, and each alone."""
    from tqdm import tqdm

    from pointvotenet.evaluation.metrics import pose_error

    objects = {i: dataset.object(i) for i in model_set.detectors}
    vertices = {i: dataset.load_model(i).vertices for i in objects}
    together_s, alone_s = [], []
    correct = {"together": {i: [] for i in objects}, "alone": {i: [] for i in objects}}
    for frame in tqdm(frames, desc="frames", unit="frame", leave=False):
        depth = frame.depth_m()
        cloud = frame.cloud(model_set.use_rgb, depth)
        K, size = frame.camera.K, (depth.shape[1], depth.shape[0])
        start = time.perf_counter()
        together = model_set.detect(cloud, K, size, 1, depth)
        together_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        alone = {i: d.detect(cloud, K, size, 1, depth) for i, d in model_set.detectors.items()}
        alone_s.append(time.perf_counter() - start)
        for i, obj in objects.items():
            gts = [g for g in frame.instances if g.obj_id == i and (g.visib_fract is None or g.visib_fract >= min_visib)]
            if not gts:
                continue
            for name, found in (("together", together.detections[i]), ("alone", alone[i].detections)):
                error = pose_error(found[0].T_cam_model, gts[0].T_cam_model, vertices[i], obj.symmetric)[0] if found else np.inf
                correct[name][i].append(bool(error < 0.1 * obj.diameter_m))
    return {"together_s": float(np.mean(together_s)), "alone_s": float(np.mean(alone_s)),
            "recall": {name: {i: (float(np.mean(v)) if v else float("nan"), len(v)) for i, v in per.items()}
                       for name, per in correct.items()}}


def with_workers(models: str, frames, workers: int) -> dict[str, float]:
    """Wall-clock seconds per frame of the frames detected by ``workers`` processes (their
    start-up included), and the seconds until the first frame's result."""
    from pointvotenet.detection.frame_workers import detect_frames

    start = time.perf_counter()
    first = None
    for _ in detect_frames(frames, 1, workers, dict(path=models)):
        first = first if first is not None else time.perf_counter() - start
    return {"per_frame_s": (time.perf_counter() - start) / len(frames), "first_s": float(first or 0.0)}


def main() -> None:
    from train_speed import time_steps  # benchmarks/train_speed.py, beside this script

    from pointvotenet.detection.model_set import ModelSetDetector
    from pointvotenet.io.bop import BopDataset

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models")
    parser.add_argument("dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--train-split", default="train")
    parser.add_argument("--train-frames", type=int, default=24, help="frames whose example building is timed")
    parser.add_argument("--max-frames", type=int, default=40)
    parser.add_argument("--min-visib", type=float, default=0.3)
    parser.add_argument("--steps", type=int, default=10, help="training steps timed per object and arithmetic")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of measurement 4 (1: skip it)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    dataset = BopDataset(args.dataset)
    model_set = ModelSetDetector(args.models)
    ids = sorted(model_set.detectors)
    print(f"{len(ids)} objects ({', '.join(map(str, ids))}) of {args.models}; preset {model_set.detectors[ids[0]].config.name}")

    build = example_building(dataset, args.train_split, model_set.detectors, args.train_frames)
    scale_together = build["split_frames"] / build["frames"]
    scale_alone = build["split_object_frames"] / max(build["sampled_object_frames"], 1)
    examples_together, examples_alone = build["together_s"] * scale_together, build["alone_s"] * scale_alone
    recorded = sum(training_seconds(d.checkpoint_path.parent) for d in model_set.detectors.values())
    now = {}
    for dtype_name in ("float32", "bfloat16"):  # the epochs with today's code, from timed steps
        total = 0.0
        for i, d in model_set.detectors.items():
            t = d.config.training
            steps = build["projected_examples"][i] * (1 - t.validation_fraction) // t.batch_size
            seconds = time_steps(d.config, args.steps, d.model.num_keypoints, "cpu", dtype_name,
                                 d.checkpoint.in_channels)  # this object's own network shape
            total += seconds * steps * t.epochs
        now[dtype_name] = total
    print(f"\nexample building, {build['frames']} of the {build['split_frames']} {args.train_split} frames: "
          f"{build['together_s']:.1f} s in one pass for all, {build['alone_s']:.1f} s one object at a time")
    print("| training (2 cores) | examples (projected to the split) | epochs as recorded in metrics.jsonl | "
          "epochs now, float32 (timed steps) | epochs now, bfloat16 autocast | total now, float32 / bfloat16 |")
    print("|---|---|---|---|---|---|")
    for name, examples in (("all objects at once", examples_together), ("one object at a time", examples_alone)):
        print(f"| {name} | {examples / 60:.1f} min | {recorded / 60:.1f} min | {now['float32'] / 60:.1f} min | "
              f"{now['bfloat16'] / 60:.1f} min | **{(examples + now['float32']) / 3600:.2f} h / "
              f"{(examples + now['bfloat16']) / 3600:.2f} h** |")

    frames = [f for f in dataset.frames(args.split) if any(g.obj_id in ids for g in f.instances)][: args.max_frames]
    found = detection(dataset, args.split, model_set, frames, args.min_visib)
    print(f"\ndetection, {len(frames)} frames of {args.dataset}/{args.split}: {found['together_s']:.2f} s per frame "
          f"for all {len(ids)} at once, {found['alone_s']:.2f} s one object at a time")
    print("| object | targets | ADD(-S) recall, at once | one at a time |")
    print("|---|---|---|---|")
    for i in ids:
        (r_t, n), (r_a, _) = found["recall"]["together"][i], found["recall"]["alone"][i]
        print(f"| {i} | {n} | {r_t * 100:.1f} % | {r_a * 100:.1f} % |")
    parallel = with_workers(args.models, frames, args.workers) if args.workers > 1 else None
    if parallel is not None:
        print(f"\ndetection by {args.workers} worker processes, the same frames: {parallel['per_frame_s']:.2f} s per "
              f"frame (wall clock, start-up included; the first frame's result after {parallel['first_s']:.1f} s)")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"examples": build, "recorded_epochs_s": recorded, "epochs_now_s": now, "detection": found,
                       "workers": {"processes": args.workers, **(parallel or {})}}, handle, indent=1)


if __name__ == "__main__":
    main()
