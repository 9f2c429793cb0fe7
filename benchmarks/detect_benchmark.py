"""Benchmark: detection time per stage and ADD recall, for one or more presets, on the same frames.

    .venv/bin/python benchmarks/detect_benchmark.py RUN_DIR DATASET_DIR [--split test] [--presets cpu,paper]
        [--max-frames N] [--min-visib 0.1] [--absent-frames 16] [--json OUT.json]
    .venv/bin/python benchmarks/detect_benchmark.py MODEL_SET DATASET_DIR [--split test] [--presets run] [--max-frames N] [--json OUT.json]
        [--object-workers 2]

With a model set (``train --objects``), every object of each frame is detected in one pass, as
``detect`` does: any BOP dataset serves, one without training data too (a real frame with its
models), and its annotated instances are scored (those of the set's objects, at least
--min-visib visible); the poses of objects not annotated in a frame are listed apart (on a
frame that is fully annotated, they are false). The time to load the set is printed apart.
With ``--object-workers N`` each frame's objects are shared among N processes
(``detect --object-workers``): the total is then the wall clock's, and the stages' times are
summed over the processes.

Frames are those of the split where the run's object is annotated with a visible fraction of
at least --min-visib (the first is detected once, untimed, before the timed pass: library
initialisation and first-call kernels are not counted). ADD (ADD-S for symmetric objects) is correct below 0.1 x the diameter.
Then up to --absent-frames frames where the object is not annotated at all: any pose
returned there is a false detection. Each frame is detected once with the threshold lifted;
recall and false poses are given as the run reports them (its calibrated acceptor, or its
threshold ``verification.max_l_loc``; none for another preset) and without. ``--json`` keeps every frame's error and verification loss.

Each stage's time is printed beside its floor. For the network stages (proposal,
segmentation): the FLOPs they ran (counted per sample by torch's FlopCounterMode, times the
samples of each frame; a prescreen's smaller samples count as the share of a full one that
their points are) divided by the matrix-product throughput measured in the same run, in
the network's arithmetic (bfloat16 or float32). For the others: the time of one pass over the frame's input points (a sum over the
array), the least any stage that looks at every point can take.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def matmul_throughput(dtype=None, size: int = 1024, repeats: int = 10) -> float:
    """FLOP/s of a square matrix product in ``dtype`` (float32 by default) on this machine,
    now (the best of ``repeats``)."""
    import torch

    dtype = dtype or torch.float32
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best


def sample_flops(detector) -> tuple[float, float]:
    """FLOPs of the network on one sample: classifying (proposal.num_points points) and
    segmenting (sampling.num_points points). Counted on the checkpoint's network as trained
    (its products are the folded network's; FlopCounterMode does not see oneDNN's fused kernel)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from pointvotenet.config import scoring_points

    c, ckpt = detector.config, detector.checkpoint
    net = ckpt.network()
    counts = []
    for points, run in ((scoring_points(c), net.classify), (c.sampling.num_points, net)):
        with FlopCounterMode(display=False) as counter, torch.inference_mode():
            run(torch.randn(1, ckpt.in_channels, points))
        counts.append(float(counter.get_total_flops()))
    return counts[0], counts[1]


def count_samples(detector) -> dict[str, float]:
    """Wrap the network stage so that it counts the samples it classifies and segments; the
    prescreen's smaller samples count as the share of a full one that their points are (the
    network's work is per point, but for its small heads)."""
    from pointvotenet.config import scoring_points

    counted = {"proposal": 0.0, "segmentation": 0.0}
    network = detector.network
    classify, segment = network.classify, network.segment
    full = scoring_points(detector.config)

    def counting_classify(features, indices, batch=None):
        counted["proposal"] += len(indices) * indices.shape[1] / full
        return classify(features, indices, batch)

    def counting_segment(features, indices):
        counted["segmentation"] += len(indices)
        return segment(features, indices)

    network.classify, network.segment = counting_classify, counting_segment
    return counted


def main() -> None:
    from tqdm import tqdm

    from pointvotenet.detection.detector import Detector, everything_reported
    from pointvotenet.evaluation.benchmark import frames_with_object, frames_without_object
    from pointvotenet.evaluation.metrics import pose_error
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.mesh import sample_surface
    from pointvotenet.layout import is_model_set

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run")
    parser.add_argument("dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--presets", default=None, help="comma-separated; 'run' keeps the checkpoint's settings "
                        "(default: cpu,paper for a run, run for a model set)")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--min-visib", type=float, default=0.1)
    parser.add_argument("--absent-frames", type=int, default=16)
    parser.add_argument("--json", default=None, help="write each frame's ADD(-S) error (m) and verification loss here")
    parser.add_argument("--object-workers", type=int, default=1, help="with a model set: each frame's objects shared "
                        "among this many processes (default 1: all in this one)")
    args = parser.parse_args()
    ds = BopDataset(args.dataset)
    if is_model_set(Path(args.run)):
        args.presets = args.presets or "run"
        return model_set_main(args, ds)
    args.presets = args.presets or "cpu,paper"
    report = {}
    for name in args.presets.split(","):
        detector = Detector(args.run, None if name == "run" else name)

        def reported(detection) -> bool:  # what the run reports, its acceptor or threshold in place
            return detection is not None and detector.accepts(detection)

        obj = ds.object(detector.object_id)
        points, _, _ = sample_surface(ds.load_model(obj.obj_id), 2000, np.random.default_rng(0))
        frames = frames_with_object(ds, args.split, obj.obj_id, min_visib=args.min_visib, max_frames=args.max_frames)
        stages: dict[str, float] = {}
        errors, losses, totals, bests = [], [], [], []
        if frames:  # one untimed detection first: library initialisation and first-call kernels
            detector.detect_frame(frames[0])
        samples = count_samples(detector)
        one_pass = 0.0
        with everything_reported(detector):  # every frame's best pose; what the run reports is decided below
            for frame in tqdm(frames, desc=f"preset {name}", unit="frame", leave=False):
                result, floor, seconds = timed_detection(detector, frame, stages)
                one_pass += floor
                totals.append(seconds)
                gt = next(i for i in frame.instances if i.obj_id == obj.obj_id)
                best = result.detections[0] if result.detections else None
                errors.append(pose_error(best.T_cam_model, gt.T_cam_model, points, obj.symmetric)[0] if best else np.inf)
                losses.append(best.l_loc if best else np.inf)
                bests.append(best)
        errors, losses, kept = np.array(errors), np.array(losses), np.array([reported(b) for b in bests], bool)
        n = max(len(frames), 1)
        print(f"preset {name}: object {obj.obj_id}, {len(frames)} frames of {args.dataset}/{args.split}")
        print("  " + "  ".join(f"{k} {v / n * 1e3:.0f} ms" for k, v in stages.items()) + f"  | total {np.mean(totals) * 1e3:.0f} ms/frame")
        print_floors(stages, n, one_pass, [detector], [samples])
        correct = errors < 0.1 * obj.diameter_m
        finite = errors[np.isfinite(errors)]
        metric = f"ADD{'-S' if obj.symmetric else ''}"
        threshold = detector.config.verification.max_l_loc
        decides = "the acceptor" if detector.acceptor is not None else f"threshold max loss {threshold:.3g}"
        print(f"  {decides}: {metric} recall {(correct & kept).mean() * 100:.1f} % "
              f"({(correct & kept).sum()}/{len(frames)}), {len(frames) - kept.sum()} frames without a pose")
        print(f"  no threshold: {metric} recall {correct.mean() * 100:.1f} % ({correct.sum()}/{len(frames)}), "
              f"median error {np.median(finite) * 1e3 if len(finite) else float('nan'):.1f} mm, {len(frames) - len(finite)} without detection")
        absent = frames_without_object(ds, args.split, obj.obj_id)[: args.absent_frames]
        with everything_reported(detector):
            absent_best = [next(iter(detector.detect_frame(f).detections), None) for f in absent]
        absent_losses = [d.l_loc if d is not None else np.inf for d in absent_best]
        if absent:
            print(f"  object absent: {sum(map(reported, absent_best))} of {len(absent)} frames returned a pose "
                  f"({sum(np.isfinite(b) for b in absent_losses)} with no threshold)")
        report[name] = {"object": obj.obj_id, "max_l_loc": threshold, "diameter_m": obj.diameter_m,
                        "frames": [[f.scene_id, f.im_id, e, loss] for f, e, loss in zip(frames, errors.tolist(), losses)],
                        "absent": [[f.scene_id, f.im_id, b] for f, b in zip(absent, absent_losses)]}
    if args.json:
        with open(args.json, "w") as handle:  # inf is written as Infinity (Python's json reads it back)
            json.dump(report, handle, indent=1)


def timed_detection(detector, frame, stages: dict[str, float]):
    """Detect in one frame, the frame read untimed: ``(result, seconds of one pass over its
    points, seconds of the detection)``, each stage's seconds added to ``stages``."""
    depth = frame.depth_m()
    cloud = frame.cloud(detector.use_rgb, depth)
    start = time.perf_counter()
    cloud.points.sum(axis=0)
    one_pass = time.perf_counter() - start
    start = time.perf_counter()
    result = detector.detect(cloud, frame.camera.K, (depth.shape[1], depth.shape[0]), depth_m=depth)
    seconds = time.perf_counter() - start
    for stage, spent in result.timings.items():
        stages[stage] = stages.get(stage, 0.0) + spent
    return result, one_pass, seconds


def print_floors(stages: dict[str, float], n: int, one_pass: float, detectors: list,
                 samples: list[dict[str, float]] | None) -> None:
    """Each stage's seconds per frame beside its floor (see the module docstring), the network
    stages' floors summed over ``detectors`` (each with its counted ``samples``; None: the
    samples ran in other processes, uncounted, and those floors are not given)."""
    dtype = getattr(detectors[0].network.net, "dtype", None)  # the folded CPU network's arithmetic
    throughput = matmul_throughput(dtype)
    flops = {"proposal": 0.0, "segmentation": 0.0}
    counts = {"proposal": 0.0, "segmentation": 0.0}
    for detector, counted in zip(detectors, samples or []):
        for stage, per_sample in zip(("proposal", "segmentation"), sample_flops(detector)):
            flops[stage] += per_sample * counted[stage]
            counts[stage] += counted[stage]
    print(f"  floors ({str(dtype or 'float32').replace('torch.', '')} matmul {throughput / 1e9:.0f} GFLOP/s now; one pass over the input points "
          f"{one_pass / n * 1e3:.2f} ms):")
    for stage, seconds in stages.items():
        if stage in flops and samples is None:
            print(f"    {stage:>12} {seconds / n * 1e3:8.1f} ms  (its samples ran in the object workers, uncounted)")
            continue
        if stage in flops:
            floor = flops[stage] / n / throughput
            why = f"{counts[stage] / n:.0f} samples, {flops[stage] / max(counts[stage], 1) / 1e6:.1f} MFLOP each"
        else:
            floor, why = one_pass / n, "one pass"
        print(f"    {stage:>12} {seconds / n * 1e3:8.1f} ms  floor {floor * 1e3:8.2f} ms  ({why}; "
              f"{seconds / n / max(floor, 1e-9):.0f}x)")


def model_set_main(args, ds) -> None:
    """The model-set report: load time, stage times beside their floors, and per object its
    reported poses scored against the annotated instances (see the module docstring)."""
    from tqdm import tqdm

    from pointvotenet.detection.model_set import ModelSetDetector
    from pointvotenet.evaluation.metrics import pose_error
    from pointvotenet.io.mesh import sample_surface

    report = {}
    for name in args.presets.split(","):
        start = time.perf_counter()
        model_set = ModelSetDetector(args.run, None if name == "run" else name, object_workers=args.object_workers)
        load_seconds = time.perf_counter() - start
        detectors = list(model_set.detectors.values())
        frames = list(ds.frames(args.split))[: args.max_frames]
        if not frames:
            raise SystemExit(f"error: no frames in {args.dataset}/{args.split}")
        model_set.detect_frame(frames[0])  # untimed: library initialisation and first-call kernels
        samples = [count_samples(d) for d in detectors]
        points = {i: sample_surface(ds.load_model(i), 2000, np.random.default_rng(0))[0] for i in model_set.detectors}
        stages: dict[str, float] = {}
        totals, one_pass, rows = [], 0.0, []
        for frame in tqdm(frames, desc=f"preset {name}", unit="frame", leave=False):
            result, floor, seconds = timed_detection(model_set, frame, stages)
            one_pass += floor
            totals.append(seconds)
            for obj_id, found in result.detections.items():
                obj = ds.object(obj_id)
                targets = [g for g in frame.instances if g.obj_id == obj_id and (g.visib_fract is None or g.visib_fract >= args.min_visib)]
                best = found[0] if found else None
                error = pose_error(best.T_cam_model, targets[0].T_cam_model, points[obj_id], obj.symmetric)[0] if best and targets else None
                annotated = any(g.obj_id == obj_id for g in frame.instances)
                rows.append({"frame": [frame.scene_id, frame.im_id], "object": obj_id, "annotated": annotated, "target": bool(targets),
                             "pose": best is not None, "error_m": error, "right": error is not None and error < 0.1 * obj.diameter_m})
        model_set.close()
        n = len(frames)
        shared = f", each frame's objects over {args.object_workers} processes (stages summed over them)" \
            if args.object_workers > 1 else ""
        print(f"preset {name}: model set of {len(detectors)} objects ({', '.join(map(str, model_set.detectors))}), "
              f"{n} frame(s) of {args.dataset}/{args.split}{shared}; loading the set {load_seconds:.1f} s (apart)")
        print("  " + "  ".join(f"{k} {v / n * 1e3:.0f} ms" for k, v in stages.items()) + f"  | total {np.mean(totals) * 1e3:.0f} ms/frame")
        print_floors(stages, n, one_pass, detectors, samples if args.object_workers == 1 else None)
        print(f"  {'object':>6} {'targets':>7} {'right':>5} {'wrong':>5} {'none':>5} {'poses where not annotated':>26}")
        for obj_id in model_set.detectors:
            mine = [r for r in rows if r["object"] == obj_id]
            scored = [r for r in mine if r["target"]]
            right = sum(r["right"] for r in scored)
            found = sum(r["pose"] for r in scored)
            print(f"  {obj_id:>6} {len(scored):>7} {right:>5} {found - right:>5} {len(scored) - found:>5} "
                  f"{sum(r['pose'] for r in mine if not r['annotated']):>15} of {sum(not r['annotated'] for r in mine)}")
        report[name] = {"load_seconds": load_seconds, "seconds_per_frame": float(np.mean(totals)),
                        "stages": {k: v / n for k, v in stages.items()}, "rows": rows}
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(report, handle, indent=1)


if __name__ == "__main__":
    main()
