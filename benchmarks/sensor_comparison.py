"""Benchmark: how our rendered depth compares with a real sensor's, number by number.

    .venv/bin/python benchmarks/sensor_comparison.py REAL_DATASET OURS_DATASET [--real-split test]
        [--split test] [--frames 20] [--picture sensors.png]

Reads the depth images of both BOP datasets (every frame of the real split, --frames of ours,
evenly spread) and prints, for each, the statistics a structured-light sensor leaves in them:

- **holes**: the share of pixels without depth; their connected regions per 10,000 pixels, the
  median and 90th percentile of their areas (pixels), and the share of the missing pixels in
  regions of at most 4 pixels (scattered single pixels rather than shadows and blobs);
- **shadow bands**: along image rows, the runs of missing pixels between two surfaces that lie
  at least 2 cm apart in depth (the projector's shadow beside an occluding edge): their number
  per frame and the median and 90th percentile of their widths in pixels;
- **edge profiles**: along image rows, the jumps of at least 5 cm from where a surface ends to
  where the next one has settled, within 6 pixels, and how many pixels between them lie at
  neither depth (more than 1 cm from both: flying pixels smeared across the edge) per jump;
- **noise against depth**: on smooth surfaces (neighbours within 1 cm), the pixel-scale
  roughness ``std(z[i-1] - 2 z[i] + z[i+1]) / sqrt(6)`` (millimetres; white noise of that sigma
  gives it) per depth band, and the share of horizontal neighbours with exactly the same
  depth (the plateaus that disparity quantisation leaves).

With ``--picture``, writes one PNG: a real frame's depth (top left) beside one of ours (top
right), on one colour scale, and below each its pixels without depth in black.
"""
from __future__ import annotations

import argparse

import numpy as np

DEPTH_BANDS_M = ((0.4, 0.8), (0.8, 1.2), (1.2, 1.8), (1.8, 3.0))
SHADOW_JUMP_M = 0.02
EDGE_JUMP_M = 0.05
EDGE_SPAN_PX = 6
SMOOTH_M = 0.01
SMALL_HOLE_PX = 4


def hole_statistics(depth: np.ndarray) -> dict[str, float]:
    from scipy.ndimage import label

    missing = depth <= 0
    labels, count = label(missing)
    areas = np.bincount(labels.ravel())[1:] if count else np.zeros(0, int)
    return {"missing": float(missing.mean()),
            "regions per 10k px": 1e4 * count / missing.size,
            "median region px": float(np.median(areas)) if count else 0.0,
            "p90 region px": float(np.percentile(areas, 90)) if count else 0.0,
            "missing in small regions": float(areas[areas <= SMALL_HOLE_PX].sum() / max(areas.sum(), 1))}


def _runs(mask: np.ndarray):
    """Row, start and end (exclusive) of every horizontal run of True in ``mask``."""
    padded = np.pad(mask, ((0, 0), (1, 1))).astype(np.int8)
    change = np.diff(padded, axis=1)
    rows, starts = np.nonzero(change == 1)
    _, ends = np.nonzero(change == -1)
    return rows, starts, ends


def shadow_statistics(depth: np.ndarray) -> dict[str, float]:
    rows, starts, ends = _runs(depth <= 0)
    inside = (starts > 0) & (ends < depth.shape[1])
    rows, starts, ends = rows[inside], starts[inside], ends[inside]
    left, right = depth[rows, starts - 1], depth[rows, ends]
    band = np.abs(left - right) >= SHADOW_JUMP_M
    widths = (ends - starts)[band]
    return {"shadow bands": float(len(widths)),
            "median band px": float(np.median(widths)) if len(widths) else 0.0,
            "p90 band px": float(np.percentile(widths, 90)) if len(widths) else 0.0}


def edge_statistics(depth: np.ndarray) -> dict[str, float]:
    """Along rows: where a surface ends (the next valid pixel more than SMOOTH_M away), the
    first valid pixel within EDGE_SPAN_PX that has settled on another surface (its own next
    neighbour within SMOOTH_M) at least EDGE_JUMP_M away is the jump's far side; the valid
    pixels between them at neither depth are flying."""
    jumps, flying = 0, 0
    for row in depth:
        v = np.flatnonzero(row > 0)
        z = row[v]
        i = 0
        while i < len(v) - 1:
            if abs(z[i + 1] - z[i]) < SMOOTH_M:
                i += 1
                continue
            j = i + 1
            while j < len(v) - 1 and v[j] - v[i] <= EDGE_SPAN_PX and abs(z[j + 1] - z[j]) >= SMOOTH_M:
                j += 1
            if j < len(v) - 1 and v[j] - v[i] <= EDGE_SPAN_PX and abs(z[j] - z[i]) >= EDGE_JUMP_M:
                between = z[i + 1:j]
                flying += int(np.sum((np.abs(between - z[i]) > SMOOTH_M) & (np.abs(between - z[j]) > SMOOTH_M)))
                jumps += 1
                i = j
            else:
                i += 1
    return {"jumps": float(jumps), "flying px per jump": flying / jumps if jumps else 0.0}


def noise_statistics(depth: np.ndarray) -> dict[str, float]:
    left, centre, right = depth[:, :-2], depth[:, 1:-1], depth[:, 2:]
    smooth = (left > 0) & (centre > 0) & (right > 0) & (np.abs(left - centre) < SMOOTH_M) & (np.abs(right - centre) < SMOOTH_M)
    second = left - 2 * centre + right
    out: dict[str, float] = {}
    for lo, hi in DEPTH_BANDS_M:
        band = smooth & (centre >= lo) & (centre < hi)
        out[f"roughness mm {lo:g}-{hi:g} m"] = float(np.std(second[band]) / np.sqrt(6) * 1000) if band.sum() > 100 else np.nan
    pairs = (depth[:, :-1] > 0) & (depth[:, 1:] > 0) & (np.abs(depth[:, :-1] - depth[:, 1:]) < SMOOTH_M)
    out["equal neighbours"] = float(np.mean(depth[:, :-1][pairs] == depth[:, 1:][pairs])) if pairs.any() else np.nan
    return out


def frame_statistics(depth: np.ndarray) -> dict[str, float]:
    return hole_statistics(depth) | shadow_statistics(depth) | edge_statistics(depth) | noise_statistics(depth)


def _depths(root: str, split: str, frames: int | None) -> list[np.ndarray]:
    from pointvotenet.io.bop import BopDataset

    all_frames = list(BopDataset(root).frames(split))
    if frames is not None and len(all_frames) > frames:
        all_frames = [all_frames[i] for i in np.unique(np.linspace(0, len(all_frames) - 1, frames).astype(int))]
    return [f.depth_m() for f in all_frames]


def picture(real: np.ndarray, ours: np.ndarray, path: str) -> None:
    """Top: a real frame's depth beside one of ours (one colour scale, holes black); below:
    their pixels without depth (black)."""
    from pointvotenet.evaluation.viz import colorize_depth, side_by_side
    from pointvotenet.io.images import write_image

    both = np.concatenate([real[real > 0], ours[ours > 0]])
    near, far = np.percentile(both, [1, 99])
    holes = [np.repeat(np.where(d > 0, 255, 0).astype(np.uint8)[..., None], 3, axis=2) for d in (real, ours)]
    top = side_by_side(colorize_depth(real, near, far), colorize_depth(ours, near, far))
    bottom = side_by_side(*holes)
    write_image(path, np.concatenate([top, np.full((8, top.shape[1], 3), 255, np.uint8), bottom]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("real", help="a BOP dataset of real frames")
    parser.add_argument("ours", help="a BOP dataset rendered by pointvotenet synth")
    parser.add_argument("--real-split", default="test")
    parser.add_argument("--split", default="test", help="the split of ours")
    parser.add_argument("--frames", type=int, default=20, help="at most this many of our frames, evenly spread")
    parser.add_argument("--picture", default=None, help="write a PNG of a real frame beside one of ours")
    args = parser.parse_args()
    from rich.console import Console
    from rich.table import Table

    real, ours = _depths(args.real, args.real_split, None), _depths(args.ours, args.split, args.frames)
    stats = {name: [frame_statistics(d) for d in depths] for name, depths in (("real", real), ("ours", ours))}
    table = Table(title=f"depth statistics: {args.real} ({len(real)} frames) against {args.ours} ({len(ours)} frames)")
    for column in ("statistic", "real", "ours (mean, min-max over frames)"):
        table.add_column(column, justify="right")
    for key in stats["real"][0]:
        r = np.array([s[key] for s in stats["real"]])
        o = np.array([s[key] for s in stats["ours"]])
        fmt = (lambda x: f"{x:.4f}") if np.nanmax(np.abs(np.r_[r, o])) < 1 else (lambda x: f"{x:.1f}")
        table.add_row(key, fmt(np.nanmean(r)), f"{fmt(np.nanmean(o))} ({fmt(np.nanmin(o))}-{fmt(np.nanmax(o))})")
    Console(width=140).print(table)
    if args.picture:
        picture(real[0], ours[0], args.picture)
        print(f"picture: {args.picture}")


if __name__ == "__main__":
    main()
