"""Benchmark: can the proposal classifier tell the object from the clutter around it?

    .venv/bin/python benchmarks/proposal_benchmark.py RUN_DIR DATASET_DIR [--split test]
        [--max-frames N] [--min-visib 0.3] [--grey] [--json OUT.json]

For each frame where the run's object is annotated (visible fraction >= --min-visib) it runs
the detector's first four stages (features, anchors, sphere samples, classifier) and prints:
the anchors scored, those on the object (within 1 cm of the posed model), the share of anchors
farther than one diameter from the object's centre that score above 0.5, and the rank of the
best anchor on the object by logit and by float32 probability (the tie range: saturated
probabilities tie at 1.0). ``--grey`` repeats it with every colour replaced by the frame's
mean colour: how much the classifier leans on colour. Ends with medians over the frames.
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    from pointvotenet.benchmark import frames_with_object
    from pointvotenet.bop import BopDataset
    from pointvotenet.cloud import PointCloud
    from pointvotenet.detector import Detector
    from pointvotenet.evaluation import score_proposal

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run")
    parser.add_argument("dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--min-visib", type=float, default=0.3)
    parser.add_argument("--grey", action="store_true", help="also score with colours replaced by their mean")
    parser.add_argument("--json", default=None, help="write every frame's numbers here")
    args = parser.parse_args()
    ds = BopDataset(args.dataset)
    detector = Detector(args.run)
    obj = ds.object(detector.object_id)
    model = detector.model
    frames = frames_with_object(ds, args.split, obj.obj_id, min_visib=args.min_visib, max_frames=args.max_frames)
    variants = ["colour", "grey"] if args.grey else ["colour"]
    table = Table(title=f"proposal of object {obj.obj_id} ({args.run}) on {args.dataset} {args.split}")
    for column in ("scene/frame", "variant", "anchors", "on object", "far > 0.5", "rank (logit)", "rank (float32)"):
        table.add_column(column, justify="right")
    records = []
    for frame in frames:
        gt = next(i for i in frame.instances if i.obj_id == obj.obj_id)
        depth = frame.depth_m()
        cloud = frame.cloud(detector.use_rgb, depth)
        for variant in variants:
            if variant == "grey":
                if cloud.colors is None:
                    continue
                cloud = PointCloud(cloud.points, np.broadcast_to(cloud.colors.mean(axis=0), cloud.colors.shape).copy(), cloud.pixels)
            proposal = detector.propose(cloud, np.random.default_rng(detector.seed))
            if proposal is None:
                continue
            s = score_proposal(proposal.anchors, proposal.logits, gt.T_cam_model, model.surface_points,
                               model.centroid, model.diameter_m)
            records.append({"scene": frame.scene_id, "im": frame.im_id, "variant": variant, **s.__dict__})
            table.add_row(f"{frame.scene_id}/{frame.im_id}", variant, str(s.anchors), str(s.on_object),
                          f"{100 * s.far_above:.1f} %", str(s.rank), f"{s.rank_float32[0]}-{s.rank_float32[1]}")
    console = Console()
    console.print(table)
    for variant in variants:
        rows = [r for r in records if r["variant"] == variant]
        ranked = [r["rank"] for r in rows if r["rank"] > 0]
        if rows:
            console.print(f"{variant}: {len(rows)} frames, median far anchors above 0.5 {100 * np.nanmedian([r['far_above'] for r in rows]):.1f} %, "
                          f"median rank of the best on-object anchor {np.median(ranked) if ranked else float('nan'):.0f} "
                          f"(object missed by every anchor in {len(rows) - len(ranked)}), top-16 in {sum(r <= 16 for r in ranked)}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1, default=list)


if __name__ == "__main__":
    main()
