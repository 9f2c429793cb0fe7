"""Benchmark: does the verification choose the right pose when one is among the candidates?

    .venv/bin/python benchmarks/candidates_benchmark.py MODEL_SET DATASET_DIR [--split test]
        [--max-frames N] [--min-visib 0.3] [--candidates 64] [--subsets 16,32,64] [--workers 2]
        [--dump OUT.json] [--load OUT.json]

For every object of the model set on each frame where it is annotated (visible fraction >=
--min-visib), it keeps every verified candidate pose of the top --candidates anchors, whatever
its loss (the detector's threshold does not apply), each compared with the depth image and
ranked three ways: by l_loc without the depth image (the ``fast`` preset's additions but for
``verification.depth_exponent``), by the share of its silhouette that the depth image explains
alone (``1 - share``), and by l_loc divided by the squared share (the ``fast`` preset's).
A candidate is right when its ADD(-S) to an annotated instance of its object is under 0.1 x
the diameter. For the candidates of the first K anchors (each K of --subsets) it prints, per
object and in all: the targets, the share with a right candidate (the *oracle* recall: right
whenever a right candidate exists), the share where each ranking chooses a right one (the
recall without a threshold), the targets whose right candidate was not chosen, and the median
rank of the first right candidate by each (1 = chosen).

Frames are spread over --workers processes (as ``detect --workers``). ``--dump`` writes every
candidate's numbers (anchor rank, the anchor's segmented foreground, the voting's density,
ICP's fitness, losses, the depth comparison's counts, error, its pose ``T_cam_model`` in
metres) as JSON;
``--load`` reads such a file instead of detecting.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

SCORES = ("l_loc", "1 - share", "l_loc / share^2")


def candidate_rows(frames, found, detectors, dataset, min_visib: float) -> tuple[list[dict], list[dict]]:
    """One row per candidate and one per target (an object annotated in a frame, visible
    enough), from each frame's :class:`~pointvotenet.detection.model_set.FrameDetections`."""
    from pointvotenet.evaluation.metrics import pose_error

    rows, targets = [], []
    for index, (frame, result) in enumerate(zip(frames, found)):
        for obj_id, detector in detectors.items():
            truth = [i for i in frame.instances if i.obj_id == obj_id]
            if not any(i.visib_fract is None or i.visib_fract >= min_visib for i in truth):
                continue
            model = detector.model
            exponent = detector.config.verification.depth_exponent
            points = model.surface_points[:: max(1, len(model.surface_points) // 1000)]
            symmetric = dataset.object(obj_id).symmetric
            targets.append({"frame": index, "object": obj_id})
            for d in result.detections.get(obj_id, []):
                error = min(pose_error(d.T_cam_model, i.T_cam_model, points, symmetric)[0] for i in truth)
                check = d.depth
                share = max(check.explained, 1e-3)
                plain = d.l_loc * share ** exponent  # l_loc as it was before the division by the share
                rows.append({"frame": index, "object": obj_id, "rank": d.anchor_rank, "l_loc": plain,
                             "1 - share": 1.0 - check.explained, "l_loc / share^2": plain / share ** 2,
                             "cells": check.cells, "inliers": check.inliers, "violations": check.violations,
                             "occluded": check.occluded, "missing": check.missing, "weighted": check.weighted,
                             "probes": check.probes, "continued": check.continued,
                             "probability": d.anchor_score, "foreground_explained": d.explained,
                             "correspondences": d.num_correspondences, "density": d.kde_score,
                             "icp_fitness": d.icp_fitness, "error_d": error / model.diameter_m,
                             "T_cam_model": np.asarray(d.T_cam_model).round(6).tolist()})
    return rows, targets


def summarise(rows: list[dict], targets: list[dict], k: int, score: str) -> dict[int, dict]:
    """Per object: targets, with a right candidate among the first ``k`` anchors, chosen right
    by ``score``, and the rank of the first right candidate by it (1-based, per target)."""
    by_target: dict[tuple[int, int], list[dict]] = {}
    for r in rows:
        if r["rank"] < k:
            by_target.setdefault((r["frame"], r["object"]), []).append(r)
    out: dict[int, dict] = {}
    for t in targets:
        s = out.setdefault(t["object"], {"targets": 0, "oracle": 0, "chosen": 0, "ranks": []})
        s["targets"] += 1
        ordered = sorted(by_target.get((t["frame"], t["object"]), []), key=lambda r: r[score])
        right = [i for i, r in enumerate(ordered) if r["error_d"] < 0.1]
        if right:
            s["oracle"] += 1
            s["chosen"] += right[0] == 0 and np.isfinite(ordered[0][score])
            s["ranks"].append(right[0] + 1)
    return out


def report(rows: list[dict], targets: list[dict], subsets: list[int], title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=160)
    for k in subsets:
        summaries = {score: summarise(rows, targets, k, score) for score in SCORES}
        table = Table(title=f"{title}: candidates of the first {k} anchors")
        for column in ("object", "targets", "with a right one (oracle)", *(f"chosen right: {s}" for s in SCORES),
                       *(f"right not chosen: {s}" for s in SCORES), *(f"median rank of right: {s}" for s in SCORES)):
            table.add_column(column, justify="right")
        objects = sorted(summaries[SCORES[0]])
        for obj_id in objects + ["all"]:
            parts = {s: [summaries[s][o] for o in (objects if obj_id == "all" else [obj_id])] for s in SCORES}
            n = sum(p["targets"] for p in parts[SCORES[0]])
            oracle = sum(p["oracle"] for p in parts[SCORES[0]])
            chosen = {s: sum(p["chosen"] for p in parts[s]) for s in SCORES}
            ranks = {s: [r for p in parts[s] for r in p["ranks"]] for s in SCORES}
            share = lambda x: f"{100 * x / n:.1f} %" if n else "-"  # noqa: E731
            table.add_row(str(obj_id), str(n), share(oracle), *(share(chosen[s]) for s in SCORES),
                          *(str(oracle - chosen[s]) for s in SCORES),
                          *(f"{np.median(ranks[s]):.0f}" if ranks[s] else "-" for s in SCORES))
        console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", help="a model set (or a run folder)")
    parser.add_argument("dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-frames", type=int, default=None, help="at most this many frames, evenly spread")
    parser.add_argument("--validation", action="store_true",
                        help="only the frames the runs held out for validation (their split, not --split)")
    parser.add_argument("--min-visib", type=float, default=0.3)
    parser.add_argument("--candidates", type=int, default=64, help="anchors passed on to segmentation (default 64)")
    parser.add_argument("--subsets", default="16,32,64", help="report for the candidates of the first K anchors")
    parser.add_argument("--workers", type=int, default=1, help="frames side by side in this many processes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dump", default=None, help="write every candidate's numbers here (JSON)")
    parser.add_argument("--load", default=None, help="read a --dump file instead of detecting")
    args = parser.parse_args()
    subsets = [int(k) for k in args.subsets.split(",") if k.strip()]
    if any(k > args.candidates for k in subsets):
        parser.error("--subsets: every K must be at most --candidates")
    title = f"{args.models} on {args.dataset} {args.split}"
    if args.load:
        with open(args.load) as fh:
            data = json.load(fh)
        report(data["candidates"], data["targets"], subsets, title)
        return

    from tqdm import tqdm

    from pointvotenet.detection.frame_workers import detect_frames
    from pointvotenet.detection.model_set import ModelSetDetector
    from pointvotenet.io.bop import BopDataset

    options = dict(path=args.models, seed=args.seed)
    detectors = ModelSetDetector(**options).detectors
    ds = BopDataset(args.dataset)
    split, wanted = args.split, None
    if args.validation:
        from pointvotenet.training.calibration import read_validation_frames

        held = [read_validation_frames(d.checkpoint_path.parent) for d in detectors.values()]
        split, wanted = held[0][0], {tuple(f) for _, ids in held for f in ids}
        title = f"{args.models} on {args.dataset} {split} (validation frames)"
    frames = [f for f in ds.frames(split) if (wanted is None or (f.scene_id, f.im_id) in wanted)
              and any(i.obj_id in detectors and (i.visib_fract is None or i.visib_fract >= args.min_visib)
                     for i in f.instances)]
    if args.max_frames is not None and len(frames) > args.max_frames:
        frames = [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, args.max_frames).astype(int))]
    if args.workers > 1:
        found = list(tqdm(detect_frames(frames, 1, args.workers, options, args.candidates), total=len(frames),
                          desc="candidates", unit="frame"))
    else:
        model_set = ModelSetDetector(**options)
        found = [model_set.detect_frame(f, candidates_top_k=args.candidates)
                 for f in tqdm(frames, desc="candidates", unit="frame")]
    rows, targets = candidate_rows(frames, found, detectors, ds, args.min_visib)
    print(f"{len(frames)} frames, {len(targets)} targets, {len(rows)} candidates, "
          f"{np.mean([r.seconds for r in found]):.2f} s per frame with {args.candidates} anchors per object")
    if args.dump:
        with open(args.dump, "w") as fh:
            json.dump({"models": args.models, "dataset": args.dataset, "split": split,
                       "frames": [[f.scene_id, f.im_id] for f in frames], "candidates": rows, "targets": targets}, fh)
    report(rows, targets, subsets, title)


if __name__ == "__main__":
    main()
