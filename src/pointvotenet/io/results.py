"""Pose results in the BOP challenge CSV format, and JSON for single clouds.

CSV columns: ``scene_id,im_id,obj_id,score,R,t,time``; R is the row-major rotation (9 numbers
separated by spaces), t the translation in millimetres, time the seconds the frame took.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.errors import InputError
from pointvotenet.geometry.transforms import make_transform

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclass
class PoseRow:
    """One estimated pose of one frame (``T_cam_model`` in metres)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_model: np.ndarray
    time_s: float


def write_bop_csv(path: str | Path, rows: list[PoseRow]) -> None:
    """Write rows as a BOP results CSV, atomically."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(HEADER)
    for r in rows:
        R = " ".join(f"{x:.8f}" for x in r.T_cam_model[:3, :3].reshape(-1))
        t = " ".join(f"{x * 1000.0:.4f}" for x in r.T_cam_model[:3, 3])
        writer.writerow([r.scene_id, r.im_id, r.obj_id, f"{r.score:.6g}", R, t, f"{r.time_s:.4f}"])
    atomic.write_text(path, out.getvalue())


def read_bop_csv(path: str | Path) -> list[PoseRow]:
    """Read a BOP results CSV into rows (metres)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("results file not found", path)
    rows = []
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != HEADER:
            raise InputError(f"expected the BOP CSV header {','.join(HEADER)}", path)
        for line_no, fields in enumerate(reader, start=2):
            try:
                if len(fields) != len(HEADER):
                    raise ValueError
                R = np.array([float(x) for x in fields[4].split()]).reshape(3, 3)
                t = np.array([float(x) for x in fields[5].split()]) / 1000.0
                row = PoseRow(int(fields[0]), int(fields[1]), int(fields[2]), float(fields[3]),
                              make_transform(R, t), float(fields[6]))
            except (ValueError, IndexError):
                raise InputError(f"line {line_no}: expected 7 fields with R of 9 and t of 3 numbers", path) from None
            if not (np.all(np.isfinite(row.T_cam_model)) and np.isfinite(row.score) and np.isfinite(row.time_s)):
                raise InputError(f"line {line_no}: score, R, t and time must be finite numbers", path)
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
                raise InputError(f"line {line_no}: R is not a rotation matrix (orthonormal, determinant +1)", path)
            rows.append(row)
    return rows


def write_json(path: str | Path, detections, timings: dict[str, float], T_cloud_cam: np.ndarray | None = None) -> None:
    """Detections of one cloud as JSON: pose (metres and BOP mm), score and diagnostics.

    With ``T_cloud_cam`` (the cloud was given in another frame than the camera's), the file
    also holds it and each pose in the cloud's frame, ``T_cloud_model``.
    """
    items = []
    for d in detections:
        item = {
            "obj_id": d.object_id, "score": d.score, "T_cam_model": d.T_cam_model.tolist(),
            "cam_R_m2c": d.T_cam_model[:3, :3].reshape(-1).tolist(), "cam_t_m2c_mm": (d.T_cam_model[:3, 3] * 1000).tolist(),
            "anchor_score": d.anchor_score, "num_correspondences": d.num_correspondences, "kde_score": d.kde_score,
            "icp_fitness": d.icp_fitness, "explained": d.explained, "l_geometric_m": d.l_geometric, "l_color": d.l_color, "l_loc": d.l_loc,
        }
        if d.depth is not None:
            c = d.depth
            item["depth_check"] = {"cells": c.cells, "inliers": c.inliers, "violations": c.violations,
                                   "occluded": c.occluded, "missing": c.missing, "explained": c.explained}
        if T_cloud_cam is not None:
            item["T_cloud_model"] = (T_cloud_cam @ d.T_cam_model).tolist()
        items.append(item)
    data = {"detections": items, "timings_s": timings}
    if T_cloud_cam is not None:
        data["T_cloud_cam"] = np.asarray(T_cloud_cam).tolist()
    atomic.write_json(path, data)



