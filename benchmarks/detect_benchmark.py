"""Benchmark: detection time per stage and ADD recall, for one or more presets, on the same frames.

    .venv/bin/python benchmarks/detect_benchmark.py RUN_DIR DATASET_DIR [--split test] [--presets cpu,paper]
        [--max-frames N] [--min-visib 0.1] [--absent-frames 8]

Frames are those of the split where the run's object is annotated with a visible fraction of
at least --min-visib. ADD (ADD-S for symmetric objects) is correct below 0.1 x the diameter.
Then up to --absent-frames frames where the object is not annotated at all: any pose
returned there is a false detection.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    from pointvotenet.benchmark import frames_with_object
    from pointvotenet.bop import BopDataset
    from pointvotenet.detector import Detector
    from pointvotenet.mesh import sample_surface
    from pointvotenet.metrics import pose_error
    from tqdm import tqdm

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run")
    parser.add_argument("dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--presets", default="cpu,paper", help="comma-separated; 'run' keeps the checkpoint's settings")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--min-visib", type=float, default=0.1)
    parser.add_argument("--absent-frames", type=int, default=8)
    args = parser.parse_args()
    ds = BopDataset(args.dataset)
    for name in args.presets.split(","):
        detector = Detector(args.run, None if name == "run" else name)
        obj = ds.object(detector.object_id)
        points, _, _ = sample_surface(ds.load_model(obj.obj_id), 2000, np.random.default_rng(0))
        frames = frames_with_object(ds, args.split, obj.obj_id, min_visib=args.min_visib, max_frames=args.max_frames)
        stages: dict[str, float] = {}
        errors, totals = [], []
        for frame in tqdm(frames, desc=f"preset {name}", unit="frame", leave=False):
            depth = frame.depth_m()
            cloud = frame.cloud(detector.use_rgb, depth)
            start = time.perf_counter()
            result = detector.detect(cloud, frame.camera.K, (depth.shape[1], depth.shape[0]), depth_m=depth)
            totals.append(time.perf_counter() - start)
            for stage, seconds in result.timings.items():
                stages[stage] = stages.get(stage, 0.0) + seconds
            gt = next(i for i in frame.instances if i.obj_id == obj.obj_id)
            if result.detections:
                errors.append(pose_error(result.detections[0].T_cam_model, gt.T_cam_model, points, obj.symmetric)[0])
            else:
                errors.append(float("inf"))
        errors = np.array(errors)
        n = max(len(frames), 1)
        print(f"preset {name}: object {obj.obj_id}, {len(frames)} frames of {args.dataset}/{args.split}")
        print("  " + "  ".join(f"{k} {v / n * 1e3:.0f} ms" for k, v in stages.items()) + f"  | total {np.mean(totals) * 1e3:.0f} ms/frame")
        correct = errors < 0.1 * obj.diameter_m
        finite = errors[np.isfinite(errors)]
        print(f"  ADD{'-S' if obj.symmetric else ''} recall {correct.mean() * 100:.1f} % ({correct.sum()}/{len(frames)}), "
              f"median error {np.median(finite) * 1e3 if len(finite) else float('nan'):.1f} mm, {len(frames) - len(finite)} without detection")
        absent = [f for f in ds.frames(args.split) if all(i.obj_id != obj.obj_id for i in f.instances)][: args.absent_frames]
        if absent:
            false = sum(bool(detector.detect_frame(f).detections) for f in absent)
            print(f"  object absent: {false} of {len(absent)} frames returned a pose")


if __name__ == "__main__":
    main()
