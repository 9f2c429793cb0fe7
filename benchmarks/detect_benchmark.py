"""Benchmark: detection time per stage and ADD recall, for one or more presets, on the same frames.

    .venv/bin/python benchmarks/detect_benchmark.py RUN_DIR DATASET_DIR [--split test] [--presets cpu,paper]
        [--max-frames N] [--min-visib 0.1] [--absent-frames 16] [--json OUT.json]

Frames are those of the split where the run's object is annotated with a visible fraction of
at least --min-visib. ADD (ADD-S for symmetric objects) is correct below 0.1 x the diameter.
Then up to --absent-frames frames where the object is not annotated at all: any pose
returned there is a false detection. Each frame is detected once with the threshold lifted;
recall and false poses are given with the run's calibrated threshold (``verification.max_l_loc``,
none for another preset) and without it. ``--json`` keeps every frame's error and l_loc.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    from pointvotenet.benchmark import frames_with_object, frames_without_object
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
    parser.add_argument("--absent-frames", type=int, default=16)
    parser.add_argument("--json", default=None, help="write each frame's ADD(-S) error (m) and l_loc here")
    args = parser.parse_args()
    ds = BopDataset(args.dataset)
    report = {}
    for name in args.presets.split(","):
        detector = Detector(args.run, None if name == "run" else name)
        threshold, detector.config.verification.max_l_loc = detector.config.verification.max_l_loc, float("inf")
        obj = ds.object(detector.object_id)
        points, _, _ = sample_surface(ds.load_model(obj.obj_id), 2000, np.random.default_rng(0))
        frames = frames_with_object(ds, args.split, obj.obj_id, min_visib=args.min_visib, max_frames=args.max_frames)
        stages: dict[str, float] = {}
        errors, losses, totals = [], [], []
        for frame in tqdm(frames, desc=f"preset {name}", unit="frame", leave=False):
            depth = frame.depth_m()
            cloud = frame.cloud(detector.use_rgb, depth)
            start = time.perf_counter()
            result = detector.detect(cloud, frame.camera.K, (depth.shape[1], depth.shape[0]), depth_m=depth)
            totals.append(time.perf_counter() - start)
            for stage, seconds in result.timings.items():
                stages[stage] = stages.get(stage, 0.0) + seconds
            gt = next(i for i in frame.instances if i.obj_id == obj.obj_id)
            best = result.detections[0] if result.detections else None
            errors.append(pose_error(best.T_cam_model, gt.T_cam_model, points, obj.symmetric)[0] if best else np.inf)
            losses.append(best.l_loc if best else np.inf)
        errors, losses = np.array(errors), np.array(losses)
        kept = np.isfinite(losses) & (losses <= threshold)  # inf: no pose, whatever the threshold
        n = max(len(frames), 1)
        print(f"preset {name}: object {obj.obj_id}, {len(frames)} frames of {args.dataset}/{args.split}")
        print("  " + "  ".join(f"{k} {v / n * 1e3:.0f} ms" for k, v in stages.items()) + f"  | total {np.mean(totals) * 1e3:.0f} ms/frame")
        correct = errors < 0.1 * obj.diameter_m
        finite = errors[np.isfinite(errors)]
        metric = f"ADD{'-S' if obj.symmetric else ''}"
        print(f"  threshold max l_loc {threshold:.3g}: {metric} recall {(correct & kept).mean() * 100:.1f} % "
              f"({(correct & kept).sum()}/{len(frames)}), {len(frames) - kept.sum()} frames without a pose")
        print(f"  no threshold: {metric} recall {correct.mean() * 100:.1f} % ({correct.sum()}/{len(frames)}), "
              f"median error {np.median(finite) * 1e3 if len(finite) else float('nan'):.1f} mm, {len(frames) - len(finite)} without detection")
        absent = frames_without_object(ds, args.split, obj.obj_id)[: args.absent_frames]
        absent_losses = [min((d.l_loc for d in detector.detect_frame(f).detections), default=np.inf) for f in absent]
        if absent:
            print(f"  object absent: {sum(np.isfinite(b) and b <= threshold for b in absent_losses)} of {len(absent)} frames returned a pose "
                  f"({sum(np.isfinite(b) for b in absent_losses)} with no threshold)")
        report[name] = {"object": obj.obj_id, "max_l_loc": threshold, "diameter_m": obj.diameter_m,
                        "frames": [[f.scene_id, f.im_id, e, loss] for f, e, loss in zip(frames, errors.tolist(), losses)],
                        "absent": [[f.scene_id, f.im_id, b] for f, b in zip(absent, absent_losses)]}
    if args.json:
        with open(args.json, "w") as handle:  # inf is written as Infinity (Python's json reads it back)
            json.dump(report, handle, indent=1)


if __name__ == "__main__":
    main()
