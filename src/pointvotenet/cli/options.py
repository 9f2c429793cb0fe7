"""What several commands parse and print: id lists, numbers, a camera's intrinsics, the
depth range check and the result tables."""
from __future__ import annotations

import warnings
from pathlib import Path

import typer

from pointvotenet.errors import PointVoteNetError


def parse_ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise PointVoteNetError(f"expected comma-separated integers, got {text!r}") from None



def parse_ints(text: str, option: str, count: int) -> list[int]:
    """``count`` comma-separated integers, or a usage error naming ``option``."""
    try:
        values = parse_ids(text)
    except PointVoteNetError:
        values = []
    if len(values) != count:
        raise typer.BadParameter(f"{option} expects {count} comma-separated integers, got {text!r}")
    return values



def parse_floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = []
    if not values or any(v <= 0 for v in values):
        raise PointVoteNetError(f"expected comma-separated positive numbers, got {text!r}")
    return values



def parse_intrinsics(text: str | None):
    """``(K (3, 3), (width, height))`` from 'fx,fy,cx,cy,width,height' or a BOP camera.json;
    LINEMOD's camera, with a warning, when None."""
    import json

    from pointvotenet.detection.detector import DEFAULT_K
    from pointvotenet.io.cloud import intrinsics_matrix

    if text is None:
        warnings.warn("no --intrinsics: the occlusion test assumes a 640x480 camera with LINEMOD's focal length 572.4 px",
                      stacklevel=2)
        return DEFAULT_K, (640, 480)
    path = Path(text)
    if path.suffix.lower() == ".json":
        if not path.is_file():
            raise PointVoteNetError(f"{path}: camera file not found")
        try:
            cam = json.loads(path.read_text())
            values = [float(cam[k]) for k in ("fx", "fy", "cx", "cy", "width", "height")]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError):
            raise PointVoteNetError(f"{path}: expected a BOP camera.json with fx, fy, cx, cy, width and height") from None
    else:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) != 6:
            raise PointVoteNetError(f"--intrinsics expects 'fx,fy,cx,cy,width,height' or a camera.json, got {text!r}")
    fx, fy, cx, cy, width, height = values
    if not (fx > 0 and fy > 0 and width >= 1 and height >= 1 and 0 < cx < width and 0 < cy < height):
        raise PointVoteNetError(f"--intrinsics: focal lengths must be positive and the principal point inside the "
                                f"{width:g}x{height:g} image, got fx={fx:g}, fy={fy:g}, cx={cx:g}, cy={cy:g}")
    return intrinsics_matrix((fx, fy, cx, cy)), (int(width), int(height))



def check_in_range(depth_m, max_depth: float | None, source: Path) -> None:
    """Refuse a --max-depth that leaves no point of the (first) input: every pose would be missing."""
    import numpy as np

    depth = np.asarray(depth_m, dtype=np.float64).ravel()
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if max_depth is not None and len(depth) and not (depth <= max_depth).any():
        raise PointVoteNetError(f"--max-depth {max_depth:g} m leaves no point of {source}: its nearest point is "
                                f"{depth.min():.3f} m from the camera")



METHOD_LABELS = {"pointvotenet": "PointVoteNet", "ppf": "PPF (OpenCV)", "fpfh": "FPFH+RANSAC (Open3D)"}



def evaluation_table(evaluation, title: str):
    """The paper-style table of one evaluation: a row per object and the mean."""
    import numpy as np
    from rich.table import Table

    scores = list(evaluation.objects.values())
    table = Table(title=title)
    table.add_column("obj_id", justify="right")
    table.add_column("metric")
    table.add_column("targets", justify="right")
    table.add_column("detected", justify="right")
    thresholds = list(scores[0].recall) if scores else [evaluation.threshold]
    for t in thresholds:
        table.add_column(f"recall @{t:g}d (%)", justify="right")
    table.add_column("mean error (mm)", justify="right")
    for s in scores:
        row = [str(s.obj_id), s.metric.upper().replace("ADDS", "ADD-S"), str(s.n), str(s.detected)]
        table.add_row(*row, *[f"{s.recall[t] * 100:.1f}" for t in thresholds], f"{s.mean_error_mm:.1f}")
    mean = ["mean", "", str(sum(s.n for s in scores)), str(sum(s.detected for s in scores))]
    mean += [f"{np.mean([s.recall[t] for s in scores]) * 100:.1f}" for t in thresholds] + [f"{evaluation.mean_error_mm:.1f}"]
    table.add_row(*mean, style="bold")
    table.caption = f"median time per frame: {evaluation.median_time_s:.2f} s (frames with a pose)"
    return table



def bop_table(recall, title: str):
    """BOP's average recalls: a row per object and the pooled row (BOP's headline)."""
    from rich.table import Table

    table = Table(title=title)
    for name in ("obj_id", "targets", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR"):
        table.add_column(name, justify="right")
    rows = [(str(i), a) for i, a in sorted(recall.objects.items())] + [("all", recall.overall)]
    for name, a in rows:
        table.add_row(name, str(a.targets), *(f"{x:.3f}" for x in (a.vsd, a.mssd, a.mspd, a.ar)),
                      style="bold" if name == "all" else None)
    table.caption = "'all' pools the targets of every object, as the BOP Challenge reports"
    return table
