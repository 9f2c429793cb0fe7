"""Benchmark: can the proposal classifier tell the object from the clutter around it?

    .venv/bin/python benchmarks/proposal_benchmark.py RUN_OR_MODEL_SET DATASET_DIR [--split test]
        [--max-frames N] [--min-visib 0.3] [--grey] [--variants grey,luminance,shuffled] [--absent IDS]
        [--json OUT.json]

For every object of the run (or of each run of a model set), on each frame where it is
annotated (visible fraction >= --min-visib), it runs the detector's first four stages
(features, anchors, sphere samples, classifier) and prints: the anchors scored, those on the
object (within 1 cm of the posed model), the share of anchors farther than one diameter from
the object's centre that score above 0.5, and the rank of the best anchor on the object by
logit and by float32 probability (the tie range: saturated probabilities tie at 1.0).

``--absent IDS`` names objects known not to be in any frame of the split (a real frame is
annotated for one object, but others may stand in it unannotated): for those, every frame's
share of all anchors above 0.5 and the top logit, which is what the classifier thinks of the
clutter alone. ``--grey`` repeats everything with every colour replaced by the frame's mean
colour: how much the classifier leans on colour. ``--variants`` names more such changes:
``luminance`` (each point's grey, its brightness kept) and ``shuffled`` (the frame's colours
dealt to its points at random: the colours' distribution without their places). Ends with
medians per object.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from pointvotenet.synth.palette import LUMA


def _shuffled(colors: np.ndarray) -> np.ndarray:
    return colors[np.random.default_rng(0).permutation(len(colors))]


# The colour changes a run can be scored under as well (besides the colours as they are).
COLOUR_CHANGES = {
    "grey": lambda c: np.broadcast_to(c.mean(axis=0), c.shape).copy(),
    "luminance": lambda c: np.repeat(c @ LUMA.astype(c.dtype)[:, None], 3, axis=1),
    "shuffled": _shuffled,
}


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    from pointvotenet.detection.model_set import ModelSetDetector
    from pointvotenet.evaluation.add_recall import score_proposal
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.cloud import PointCloud

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a run folder or a model set")
    parser.add_argument("dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--min-visib", type=float, default=0.3)
    parser.add_argument("--grey", action="store_true", help="also score with colours replaced by their mean")
    parser.add_argument("--variants", default="", help="comma-separated colour changes to score as well: grey, "
                                                       "luminance, shuffled")
    parser.add_argument("--absent", default="", help="comma-separated ids of objects that no frame shows")
    parser.add_argument("--json", default=None, help="write every frame's numbers here")
    args = parser.parse_args()
    ds = BopDataset(args.dataset)
    detectors = ModelSetDetector(args.run).detectors
    absent = {int(i) for i in args.absent.split(",") if i.strip()}
    def visible(instance) -> bool:
        return instance.obj_id in detectors and (instance.visib_fract is None or instance.visib_fract >= args.min_visib)

    frames = [f for f in ds.frames(args.split) if absent & detectors.keys() or any(visible(i) for i in f.instances)]
    frames = frames[:args.max_frames]
    variants = ["colour"] + (["grey"] if args.grey else [])
    for name in (v.strip() for v in args.variants.split(",") if v.strip()):
        if name not in COLOUR_CHANGES:
            parser.error(f"--variants: unknown {name!r}; expected some of {', '.join(COLOUR_CHANGES)}")
        variants += [name] if name not in variants else []
    table = Table(title=f"proposal of {args.run} on {args.dataset} {args.split}")
    for column in ("object", "scene/frame", "variant", "anchors", "on object", "far > 0.5", "all > 0.5",
                   "top logit", "rank (logit)", "rank (float32)"):
        table.add_column(column, justify="right")
    records = []
    for frame in frames:
        depth = frame.depth_m()
        colour_cloud = frame.cloud(any(d.use_rgb for d in detectors.values()), depth)
        truth = {i.obj_id: i for i in frame.instances if visible(i)}
        chosen = {o: d for o, d in detectors.items() if o in truth or o in absent}
        for variant in variants:
            cloud = colour_cloud
            if variant != "colour":
                if cloud.colors is None:
                    continue
                cloud = PointCloud(cloud.points, COLOUR_CHANGES[variant](cloud.colors), cloud.pixels)
            for obj_id, detector in chosen.items():
                proposal = detector.propose(cloud, np.random.default_rng(detector.seed))
                if proposal is None:
                    continue
                p32 = (1.0 / (1.0 + np.exp(-proposal.logits.astype(np.float64)))).astype(np.float32)
                record = {"object": obj_id, "scene": frame.scene_id, "im": frame.im_id, "variant": variant,
                          "anchors": len(p32), "all_above": float(np.mean(p32 > 0.5)),
                          "top_logit": float(proposal.logits.max())}
                if obj_id in truth:
                    model = detector.model
                    s = score_proposal(proposal.anchors, proposal.logits, truth[obj_id].T_cam_model, model.surface_points,
                                       model.centroid, model.diameter_m)
                    record.update(on_object=s.on_object, far_above=s.far_above, rank=s.rank, rank_float32=list(s.rank_float32))
                records.append(record)
                table.add_row(str(obj_id), f"{frame.scene_id}/{frame.im_id}", variant, str(record["anchors"]),
                              str(record.get("on_object", "absent")),
                              f"{100 * record['far_above']:.1f} %" if "far_above" in record else "",
                              f"{100 * record['all_above']:.1f} %", f"{record['top_logit']:.1f}",
                              str(record.get("rank", "")),
                              "-".join(map(str, record["rank_float32"])) if "rank_float32" in record else "")
    console = Console(width=150)
    console.print(table)
    for obj_id in detectors:
        for variant in variants:
            rows = [r for r in records if r["object"] == obj_id and r["variant"] == variant]
            present = [r for r in rows if "rank" in r]
            if present:
                ranked = [r["rank"] for r in present if r["rank"] > 0]
                console.print(f"object {obj_id}, {variant}: {len(present)} frames with it, median far anchors above 0.5 "
                              f"{100 * np.nanmedian([r['far_above'] for r in present]):.1f} %, median rank of the best "
                              f"on-object anchor {np.median(ranked) if ranked else float('nan'):.0f} (missed by every "
                              f"anchor in {len(present) - len(ranked)}), top-16 in {sum(r <= 16 for r in ranked)}")
            gone = [r for r in rows if "rank" not in r]
            if gone:
                console.print(f"object {obj_id}, {variant}: {len(gone)} frames without it, median share of anchors above "
                              f"0.5 {100 * np.median([r['all_above'] for r in gone]):.1f} %, median top logit "
                              f"{np.median([r['top_logit'] for r in gone]):.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)


if __name__ == "__main__":
    main()
