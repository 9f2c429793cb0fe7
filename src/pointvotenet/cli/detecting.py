"""The ``detect`` command: a model set or run over BOP frames or one point cloud."""
from __future__ import annotations

import time
from pathlib import Path

import typer

from pointvotenet import atomic
from pointvotenet.cli.entry import app
from pointvotenet.cli.options import check_in_range, parse_ids, parse_intrinsics
from pointvotenet.errors import PointVoteNetError


@app.command()
def detect(
    run_dir: Path = typer.Argument(..., help="A training run folder (its best.pt is used), a checkpoint file, or a model set from 'train --objects' (every object in one pass)."),
    out: Path = typer.Option(..., "--out", help="Results: a BOP CSV with --dataset (one row per pose, every object; time = the frame's seconds for all objects), a JSON file with --cloud."),
    dataset: Path = typer.Option(None, help="A BOP dataset: detect in every frame of --split."),
    split: str = typer.Option("test", help="Split of --dataset."),
    scenes: str = typer.Option(None, help="Comma-separated scene ids (default: all)."),
    frames: str = typer.Option(None, help="Comma-separated image ids (default: all)."),
    cloud: Path = typer.Option(None, help="A single point cloud (.ply/.pcd); camera at the origin looking down +z unless a viewpoint is given. Its colours are used when the run was trained with RGB (then they are required)."),
    units: str = typer.Option("auto", help="Units of --cloud: m, mm or auto (guessed from its extent, with a warning)."),
    viewpoint: str = typer.Option(None, help="Camera of --cloud in the cloud's frame and units: 'tx,ty,tz' (looking at the cloud's centroid) or 'tx,ty,tz,qw,qx,qy,qz'; default: a .pcd header's VIEWPOINT, else the origin. Poses are then also given in the cloud's frame (T_cloud_model)."),
    intrinsics: str = typer.Option(None, help="With --cloud: the camera that saw it, for the occlusion test: 'fx,fy,cx,cy,width,height' in pixels, or a BOP camera.json (fx, fy, cx, cy, width, height). Default: 640x480 with LINEMOD's focal length 572.4, with a warning."),
    preset_name: str = typer.Option(None, "--preset", help="Inference settings (anchors, proposal, voting, ICP, verification) of this preset: 'cpu'/'fast' or 'paper'; default: the run's."),
    max_instances: int = typer.Option(1, min=1, help="Return up to this many verified poses per frame and object (duplicates suppressed)."),
    max_l_loc: float = typer.Option(None, "--max-l-loc", help="Report only poses with l_loc at most this (unitless; 'inf': all), instead of what each run's calibration decides (its acceptor, or its threshold where it has none: 'pointvotenet calibrate'); default: the calibration's, or none with --preset."),
    skip_broken: bool = typer.Option(False, "--skip-broken", help="With a model set: detect with the readable runs when some cannot be read (default: stop, naming the broken one)."),
    device: str = typer.Option("cpu", help="cpu or cuda."),
    seed: int = typer.Option(0, help="Seed of the sphere sampling."),
    network_dtype: str = typer.Option(None, help="The network's arithmetic: float32, bfloat16 or auto (bfloat16 where the CPU has AMX or AVX512-BF16 or the GPU supports it). Default: the run's preset (auto for cpu/fast, float32 for paper)."),
    max_depth: float = typer.Option(None, "--max-depth", help="A working range: detect only in the points at most this far in front of the camera (metres, along its axis, as a depth image measures), leaving out the room behind the scene; the occlusion test still sees the whole image. Default: every point."),
    workers: int = typer.Option(1, min=1, help="With --dataset: frames detected by this many processes at once, each loading the model set (its memory once per worker) and using cores / workers threads (or OMP_NUM_THREADS / workers when it is set). The poses are those of one process (scores can differ in their last digits: the network's sums round with the thread count); each frame's time is its own in its worker."),
    object_workers: int = typer.Option(1, min=1, help="With a model set: share each frame's objects among this many processes (each loading its objects' runs and using cores / N threads), for a frame in less time: the real LINEMOD frame's eight LM-O objects in 4.0-5.7 instead of 6.1-9.2 s with 2 on two cores. The same poses as one process (scores in their last digits); stage times are then summed over the processes. Not with --workers."),
) -> None:
    """Detect the objects of a run or model set and estimate their 6-DoF poses in BOP frames or in one point cloud."""
    from rich.console import Console
    from rich.table import Table

    from pointvotenet.detection.model_set import ModelSetDetector
    from pointvotenet.io.cloud import MAX_SCENE_M

    if (dataset is None) == (cloud is None):
        raise PointVoteNetError("give exactly one of --dataset and --cloud")
    for flag, value in (("--max-l-loc", max_l_loc), ("--max-depth", max_depth)):
        if value is not None and not value > 0:
            raise PointVoteNetError(f"{flag} must be positive, got {value}")
    if max_depth is not None and max_depth > MAX_SCENE_M:
        raise PointVoteNetError(f"--max-depth is in metres: {max_depth:g} m is beyond any depth camera's range "
                                f"({MAX_SCENE_M:g} m); millimetres? give {max_depth / 1000:g}")
    if workers > 1 and object_workers > 1:
        raise PointVoteNetError("give --workers (frames side by side) or --object-workers (one frame's objects side by "
                                "side), not both")
    atomic.check_output_file(out)
    options = dict(path=run_dir, preset_name=preset_name, device=device, seed=seed, skip_broken=skip_broken,
                   network_dtype=network_dtype, max_l_loc=max_l_loc, max_depth_m=max_depth)
    clock = time.perf_counter()
    detector = ModelSetDetector(**options, object_workers=object_workers)  # also checks the set before any worker starts
    typer.echo(f"loaded {len(detector.detectors)} object(s) from {run_dir} in {time.perf_counter() - clock:.1f} s "
               "(once per process; not in the times below)")
    totals: dict[str, float] = {}
    count = 0
    if cloud is not None:
        from pointvotenet.io.cloud import read_scene_cloud
        from pointvotenet.io.results import write_json

        K, size = parse_intrinsics(intrinsics)
        scene, T_cloud_cam = read_scene_cloud(cloud, units, viewpoint)
        check_in_range(scene.points[:, 2], max_depth, cloud)
        with detector:
            result = detector.detect(scene, K, size, max_instances=max_instances)
        atomic.write_results(out, lambda path: write_json(path, result.all(), result.timings, T_cloud_cam))
        totals, count = result.timings, 1
        typer.echo(f"{len(result.all())} detection(s) written to {out} ({result.seconds:.2f} s wall clock)")
    else:
        from tqdm import tqdm

        from pointvotenet.io.bop import BopDataset
        from pointvotenet.io.results import write_bop_csv

        ds = BopDataset(dataset)
        chosen = list(ds.frames(split, parse_ids(scenes), parse_ids(frames)))
        if not chosen:
            raise PointVoteNetError(f"no frames selected in split {split!r}", dataset)
        for frame in chosen:
            frame.check_images(need_rgb=detector.use_rgb)
        if max_depth is not None:
            check_in_range(chosen[0].depth_m(), max_depth, chosen[0].depth_path)
        rows = []
        start = time.perf_counter()
        if workers > 1:
            from pointvotenet.detection.frame_workers import detect_frames

            results = detect_frames(chosen, max_instances, workers, options)
        else:
            results = (detector.detect_frame(frame, max_instances) for frame in chosen)
        with detector:
            for frame, result in tqdm(zip(chosen, results), total=len(chosen), unit="frame",
                                      desc=f"detecting {len(detector.detectors)} object(s)"):
                for stage, seconds in result.timings.items():
                    totals[stage] = totals.get(stage, 0.0) + seconds
                rows.extend(result.rows(frame.scene_id, frame.im_id))
        count, wall = len(chosen), time.perf_counter() - start
        atomic.write_results(out, lambda path: write_bop_csv(path, rows))
        typer.echo(f"{len(rows)} pose(s) of {len(detector.detectors)} object(s) in {count} frame(s) written to {out}; "
                   f"{wall:.1f} s wall clock ({wall / count:.2f} s per frame, "
                   + (f"{object_workers} object workers)" if object_workers > 1 else f"{workers} worker(s))"))
    table = Table(title="Time per stage (all objects" + (f", summed over {object_workers} processes)" if object_workers > 1 else ")"))
    table.add_column("stage")
    table.add_column("ms per frame", justify="right")
    for stage, seconds in totals.items():
        table.add_row(stage, f"{seconds / count * 1e3:.0f}")
    table.add_row("total", f"{sum(totals.values()) / count * 1e3:.0f}")
    Console().print(table)
