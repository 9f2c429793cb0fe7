"""Pictures: colour-mapped depth, side-by-side panels (PNG, no plotting library needed)."""
from __future__ import annotations

import numpy as np

# Anchor colours of a perceptually ordered map (dark blue - cyan - yellow - dark red).
_MAP = np.array([[0.19, 0.07, 0.23], [0.16, 0.47, 0.90], [0.10, 0.85, 0.65], [0.64, 0.99, 0.24],
                 [0.98, 0.73, 0.22], [0.89, 0.27, 0.06], [0.48, 0.02, 0.01]])


def colorize_depth(depth_m: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """``(H, W, 3) uint8`` colour map of a depth image; missing pixels (0) are black."""
    valid = depth_m > 0
    if not valid.any():
        return np.zeros(depth_m.shape + (3,), np.uint8)
    near = float(np.percentile(depth_m[valid], 1)) if near is None else near
    far = float(np.percentile(depth_m[valid], 99)) if far is None else far
    x = np.clip((depth_m - near) / max(far - near, 1e-6), 0, 1) * (len(_MAP) - 1)
    i = np.minimum(x.astype(int), len(_MAP) - 2)
    f = (x - i)[..., None]
    out = (1 - f) * _MAP[i] + f * _MAP[i + 1]
    out[~valid] = 0
    return np.round(out * 255).astype(np.uint8)


def side_by_side(*images: np.ndarray, gap: int = 8) -> np.ndarray:
    """Concatenate ``(H, W, 3) uint8`` images horizontally with a white gap."""
    height = max(im.shape[0] for im in images)
    parts = []
    for k, im in enumerate(images):
        pad = np.full((height, im.shape[1], 3), 255, np.uint8)
        pad[: im.shape[0]] = im
        parts.append(pad)
        if k < len(images) - 1:
            parts.append(np.full((height, gap, 3), 255, np.uint8))
    return np.concatenate(parts, axis=1)
