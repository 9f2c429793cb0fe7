"""Benchmark: an object given as a scan (a point cloud without faces) against its mesh.

    .venv/bin/python benchmarks/scan_benchmark.py OUT_DIR [--object 5] [--dense 20000] [--sparse 800]
        [--train-scenes 40] [--test-scenes 16] [--seed 0]

The built-in object's mesh is sampled into two scans: a dense one with normals and colours and
a sparse one with colours and no normals. Each scan is written as a PLY of points and read back
as ``synth --objects`` reads it (its surface reconstructed, :mod:`pointvotenet.io.scan`). For the
mesh and each scan: training frames rendered with that model (the plain style, as the demo),
the ``fast`` preset trained and calibrated, and detection on one test split rendered with the
true mesh, scored against the true mesh (ADD(-S) < 0.1 d). Prints the reconstruction's fit and
each model's recall and median time per frame; everything stays under OUT_DIR (reruns resume).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    from rich.console import Console
    from rich.table import Table

    from pointvotenet.config import preset
    from pointvotenet.detection.detector import Detector
    from pointvotenet.evaluation.add_recall import evaluate
    from pointvotenet.evaluation.benchmark import detector_estimator, frames_with_object, run_frames
    from pointvotenet.io.bop import BopDataset, ObjectInfo
    from pointvotenet.io.cloud import PointCloud, write_cloud
    from pointvotenet.io.mesh import sample_surface
    from pointvotenet.io.scan import mesh_from_scan, read_scan
    from pointvotenet.layout import RunFolder
    from pointvotenet.synth.generate import SynthConfig, SynthObject, generate
    from pointvotenet.synth.sources import builtin
    from pointvotenet.training.calibration import calibrate_run
    from pointvotenet.training.train import train

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--object", type=int, default=5, help="built-in object id (default 5, the drill)")
    parser.add_argument("--dense", type=int, default=20000, help="points of the dense scan (with normals)")
    parser.add_argument("--sparse", type=int, default=800, help="points of the sparse scan (no normals)")
    parser.add_argument("--train-scenes", type=int, default=40, help="training scenes of 3 views each")
    parser.add_argument("--test-scenes", type=int, default=16, help="test scenes of 2 views each")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    true = next(o for o in builtin() if o.obj_id == args.object)
    rng = np.random.default_rng(args.seed)
    config = SynthConfig(targets_per_scene=1)
    test_dir = args.out / "test_data"
    generate(test_dir, [true], args.test_scenes, 2, args.seed + 1, "test", config)
    test = BopDataset(test_dir)
    models = {"mesh": (true.mesh, "")}
    for name, count, with_normals in (("dense scan", args.dense, True), ("sparse scan", args.sparse, False)):
        points, normals, colors = sample_surface(true.mesh, count, rng)
        path = args.out / f"{name.replace(' ', '_')}.ply"
        write_cloud(PointCloud(points, colors), path)  # the normals of the dense scan are passed on as given
        points, _, colors = read_scan(path, "m")
        rec = mesh_from_scan(points, normals if with_normals else None, colors, path)
        models[name] = (rec.mesh, rec.summary())
    table = Table(title=f"built-in object {args.object}: mesh against scans, {len(list(test.frames('test')))} test frames")
    for column in ("model", "faces", "reconstruction", "ADD(-S) recall", "median s/frame"):
        table.add_column(column)
    for name, (mesh, summary) in models.items():
        key = name.replace(" ", "_")
        data = args.out / f"train_{key}"
        obj = true if name == "mesh" else SynthObject(args.object, mesh, ObjectInfo.from_mesh(args.object, mesh))
        generate(data, [obj], args.train_scenes, 3, args.seed, "train", config)
        run_dir = args.out / f"run_{key}"
        if not RunFolder(run_dir).calibration.is_file():
            train(data, args.object, run_dir, preset("fast"), seed=args.seed, resume=RunFolder(run_dir).last.is_file(),
                  cache_dir=args.out / "cache")
            calibrate_run(run_dir, data, seed=args.seed)
        frames = frames_with_object(test, "test", args.object, min_visib=0.0)
        run = run_frames("PointVoteNet", detector_estimator(Detector(run_dir, seed=args.seed)), frames, args.object)
        recall = evaluate(test, run.rows, "test", [args.object]).mean_recall
        table.add_row(name, str(len(mesh.faces)), summary.split(": ", 1)[-1][:90] or "-", f"{100 * recall:.1f} %",
                      f"{np.median(run.frame_seconds):.2f}")
        print(f"{name}: recall {100 * recall:.1f} % ({summary or 'the mesh itself'})")
    Console().print(table)


if __name__ == "__main__":
    main()
