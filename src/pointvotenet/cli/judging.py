"""Commands that judge poses: ``evaluate``, ``baseline``, ``benchmark``, ``render``."""
from __future__ import annotations

import time
import warnings
from pathlib import Path

import typer

from pointvotenet import atomic
from pointvotenet.cli.entry import app
from pointvotenet.cli.options import METHOD_LABELS, bop_table, evaluation_table, parse_floats, parse_ids
from pointvotenet.errors import PointVoteNetError


@app.command("evaluate")
def evaluate_command(
    dataset_dir: Path = typer.Argument(..., help="The BOP dataset the results were computed on."),
    results: Path = typer.Argument(..., help="Results in the BOP CSV format (scene_id,im_id,obj_id,score,R,t,time)."),
    split: str = typer.Option("test", help="Split the results belong to."),
    json_out: Path = typer.Option(None, "--json", help="Also write the scores as JSON to this file."),
    objects: str = typer.Option(None, help="Comma-separated object ids to score (default: those in the results)."),
    scenes: str = typer.Option(None, help="Comma-separated scene ids (default: all scenes of the split)."),
    frames: str = typer.Option(None, help="Comma-separated image ids (default: all)."),
    thresholds: str = typer.Option("0.1", help="ADD(-S) thresholds as fractions of the object diameter, comma-separated; the first is the headline."),
    min_visib: float = typer.Option(0.1, min=0.0, max=1.0, help="Score only instances with at least this visible fraction (BOP: 0.1)."),
    surface_samples: int = typer.Option(0, min=0, help="Measure ADD(-S) on this many area-uniform surface samples (seed 0) instead of the model's vertices (0: vertices, as bop_toolkit)."),
    bop: bool = typer.Option(False, "--bop", help="Also compute BOP's average recalls AR_VSD, AR_MSSD, AR_MSPD and AR (over vertices; VSD with delta 15 mm)."),
) -> None:
    """Score pose results: ADD (ADD-S for symmetric objects) recall per object, mean error, time per frame."""
    from rich.console import Console

    from pointvotenet.evaluation.add_recall import check_rows_in_split, evaluate
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.results import read_bop_csv

    if json_out is not None:
        atomic.check_output_file(json_out)
    dataset = BopDataset(dataset_dir)
    rows = read_bop_csv(results)
    check_rows_in_split(dataset, rows, split, results)
    evaluation = evaluate(dataset, rows, split, parse_ids(objects), parse_ids(scenes), parse_ids(frames), parse_floats(thresholds),
                          min_visib, surface_samples=surface_samples)
    console = Console()
    console.print(evaluation_table(evaluation, f"{results.name} on {dataset_dir.name}/{split}"))
    data = evaluation.to_json()
    if bop:
        from pointvotenet.evaluation.bop_recall import evaluate_bop

        recall = evaluate_bop(dataset, rows, split, parse_ids(objects), parse_ids(scenes), parse_ids(frames), min_visib)
        console.print(bop_table(recall, f"BOP average recall, {results.name}"))
        data["bop"] = recall.to_json()
    if json_out is not None:
        atomic.write_results(json_out, lambda path: atomic.write_json(path, data))
        typer.echo(f"wrote {json_out}")



@app.command()
def baseline(
    method: str = typer.Argument(..., help="ppf (OpenCV surface matching + its ICP) or fpfh (Open3D FPFH + RANSAC + ICP)."),
    dataset_dir: Path = typer.Argument(..., help="A BOP dataset; the object's model comes from its models/ folder."),
    object_id: int = typer.Option(..., "--object", help="BOP id of the object to find."),
    out: Path = typer.Option(..., "--out", help="Results file (BOP CSV), scored by 'pointvotenet evaluate'."),
    split: str = typer.Option("test", help="Split to run on."),
    scenes: str = typer.Option(None, help="Comma-separated scene ids (default: all)."),
    frames: str = typer.Option(None, help="Comma-separated image ids (default: all)."),
    seed: int = typer.Option(0, help="Seed of the model sampling and of RANSAC."),
) -> None:
    """Run a classical peer on the frames of a split that show the object, in the same CSV format as 'detect'."""
    from pointvotenet.evaluation.baselines import PEERS, make_peer
    from pointvotenet.evaluation.benchmark import frames_with_object, peer_estimator, run_frames
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.results import write_bop_csv

    if method not in PEERS:
        raise typer.BadParameter(f"unknown method {method!r}; expected one of {', '.join(PEERS)}", param_hint="'METHOD'")
    atomic.check_output_file(out)

    dataset = BopDataset(dataset_dir)
    info = dataset.object(object_id)
    chosen = frames_with_object(dataset, split, object_id, parse_ids(scenes), parse_ids(frames), min_visib=0.0)
    if not chosen:
        raise PointVoteNetError(f"no frames of split {split!r} show object {object_id}", dataset_dir)
    peer = make_peer(method, dataset.load_model(object_id), info.diameter_m, seed)
    run = run_frames(method, peer_estimator(peer), chosen, object_id)
    atomic.write_results(out, lambda path: write_bop_csv(path, run.rows))
    typer.echo(f"{len(run.rows)} pose(s) in {len(chosen)} frame(s) written to {out}; "
               f"median {run.median_seconds:.2f} s per frame")



@app.command("benchmark")
def benchmark_command(
    dataset_dir: Path = typer.Argument(..., help="A BOP dataset with ground truth (e.g. the synthetic test split)."),
    object_id: int = typer.Option(..., "--object", help="BOP id of the object."),
    run_dir: Path = typer.Option(..., "--run", help="PointVoteNet training run of that object."),
    split: str = typer.Option("test", help="Split to run on."),
    methods: str = typer.Option("pointvotenet,ppf,fpfh", help="Comma-separated methods to compare."),
    max_frames: int = typer.Option(None, min=1, help="Use at most this many frames (default: every frame showing the object)."),
    min_visib: float = typer.Option(0.1, min=0.0, max=1.0, help="Frames and targets need at least this visible fraction."),
    preset_name: str = typer.Option(None, "--preset", help="PointVoteNet inference preset (default: the run's)."),
    out_dir: Path = typer.Option(None, help="Write each method's results CSV and benchmark.json here."),
    seed: int = typer.Option(0, help="Seed of PointVoteNet's sampling and of the peers' model sampling and RANSAC."),
) -> None:
    """Run PointVoteNet and the classical peers on the same frames in one process and print one table."""
    from rich.console import Console
    from rich.table import Table

    from pointvotenet.detection.detector import Detector
    from pointvotenet.evaluation.baselines import PEERS, make_peer
    from pointvotenet.evaluation.benchmark import compare, detector_estimator, frames_with_object, peer_estimator, run_frames
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.results import write_bop_csv

    names = [m.strip() for m in methods.split(",") if m.strip()]
    unknown = [m for m in names if m not in ("pointvotenet",) + PEERS]
    if unknown or not names:
        raise PointVoteNetError(f"unknown method(s) {unknown}; expected pointvotenet, {', '.join(PEERS)}")
    if out_dir is not None:
        atomic.check_output_dir(out_dir)
    dataset = BopDataset(dataset_dir)
    info = dataset.object(object_id)
    chosen = frames_with_object(dataset, split, object_id, min_visib=min_visib, max_frames=max_frames)
    if not chosen:
        raise PointVoteNetError(f"no frames of split {split!r} show object {object_id}", dataset_dir)
    runs = []
    for name in names:
        start = time.perf_counter()
        if name == "pointvotenet":
            detector = Detector(run_dir, preset_name, seed=seed)
            if detector.object_id != object_id:
                raise PointVoteNetError(f"the run is for object {detector.object_id}, not {object_id}", run_dir)
            estimate = detector_estimator(detector)
        else:
            try:
                estimate = peer_estimator(make_peer(name, dataset.load_model(object_id), info.diameter_m, seed))
            except PointVoteNetError as exc:
                warnings.warn(f"{name} skipped: {exc}")
                continue
        setup = time.perf_counter() - start
        run = run_frames(name, estimate, chosen, object_id)
        run.setup_seconds = setup
        runs.append(run)
    results = compare(dataset, runs, object_id, chosen, split, min_visib)
    reference = next((r.run.median_seconds for r in results if r.run.name == "pointvotenet"), None)
    metric = "ADD-S" if info.symmetric else "ADD"
    table = Table(title=f"Object {object_id} on {len(chosen)} frames of {dataset_dir.name}/{split}")
    for column in ("method", f"{metric} recall %", "mean error mm", "median s/frame", "time ratio", "set-up s"):
        table.add_column(column, justify="left" if column == "method" else "right", no_wrap=column == "method")
    summary = {}
    for r in results:
        score = r.evaluation.objects[object_id]
        ratio = f"{r.run.median_seconds / reference:.1f}x" if reference else "-"
        table.add_row(METHOD_LABELS[r.run.name], f"{score.recall[r.evaluation.threshold] * 100:.1f}", f"{score.mean_error_mm:.1f}",
                      f"{r.run.median_seconds:.2f}", ratio, f"{r.run.setup_seconds:.1f}")
        summary[r.run.name] = {**r.evaluation.to_json(), "median_seconds_per_frame": r.run.median_seconds,
                               "setup_seconds": r.run.setup_seconds}
        if out_dir is not None:
            atomic.write_results(out_dir / f"{r.run.name}.csv", lambda path, rows=r.run.rows: write_bop_csv(path, rows))
    table.caption = (f"{metric} correct below 0.1 x diameter = {info.diameter_m * 1e2:.1f} mm; mean error over frames with a pose; "
                     "time ratio: median seconds per frame over PointVoteNet's")
    Console().print(table)
    if out_dir is not None:
        report = {"object": object_id, "frames": len(chosen), "methods": summary}
        atomic.write_results(out_dir / "benchmark.json", lambda path: atomic.write_json(path, report))
        typer.echo(f"wrote results and benchmark.json to {out_dir}")



@app.command()
def render(
    results: Path = typer.Argument(..., help="Results in the BOP CSV format."),
    dataset_dir: Path = typer.Argument(..., help="The BOP dataset the results belong to."),
    out_dir: Path = typer.Argument(..., help="Folder to write one PNG per frame into."),
    split: str = typer.Option("test", help="Split of the results."),
    max_frames: int = typer.Option(None, min=1, help="Draw at most this many frames."),
    truth: bool = typer.Option(True, "--truth/--no-truth", help="Also draw the ground-truth poses."),
) -> None:
    """Draw estimated poses (magenta) and ground truth (yellow outline) over each frame's colour image, as PNG."""
    from pointvotenet.evaluation.add_recall import check_rows_in_split
    from pointvotenet.evaluation.viz import render_frames
    from pointvotenet.io.bop import BopDataset
    from pointvotenet.io.results import read_bop_csv

    atomic.check_output_dir(out_dir)
    dataset = BopDataset(dataset_dir)
    rows = read_bop_csv(results)
    objects = sorted({r.obj_id for r in rows})
    if not objects:
        raise PointVoteNetError("the results hold no poses to draw", results)
    check_rows_in_split(dataset, rows, split, results)
    with_rows = {(r.scene_id, r.im_id) for r in rows}
    chosen = [f for f in dataset.frames(split)
              if (f.scene_id, f.im_id) in with_rows or any(i.obj_id in objects for i in f.instances)][:max_frames]
    count = render_frames(dataset, chosen, rows, objects, truth, out_dir)
    typer.echo(f"wrote {count} picture(s) to {out_dir} (magenta: estimate, yellow outline: ground truth)")
