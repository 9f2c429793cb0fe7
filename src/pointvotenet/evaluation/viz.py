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


ESTIMATE_COLOUR = (255, 0, 255)  # magenta
TRUTH_COLOUR = (255, 230, 0)  # yellow, outline only


def silhouette(points_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], splat_px: int = 2) -> np.ndarray:
    """``(H, W) bool`` image region covered by projected camera-frame points ``(N, 3)``.

    Each point in front of the camera marks its pixel; the marks are closed by ``splat_px``
    so that a dense surface sample gives a solid region. ``size`` is ``(width, height)``.
    """
    from scipy import ndimage

    width, height = size
    mask = np.zeros((height, width), dtype=bool)
    front = points_cam[:, 2] > 1e-6
    if not front.any():
        return mask
    p = points_cam[front]
    u = np.round(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    mask[v[inside], u[inside]] = True
    if splat_px > 0:
        mask = ndimage.binary_closing(ndimage.binary_dilation(mask, iterations=splat_px), iterations=splat_px)
    return mask


def draw_region(image: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int], fill_alpha: float = 0.25,
                outline_px: int = 2) -> np.ndarray:
    """Tint ``mask`` on an ``(H, W, 3) uint8`` image and outline it (black-edged, so that it shows
    on any background); returns a new image."""
    from scipy import ndimage

    out = image.astype(np.float64)
    c = np.asarray(colour, dtype=np.float64)
    out[mask] = (1 - fill_alpha) * out[mask] + fill_alpha * c
    edge = mask & ~ndimage.binary_erosion(mask, iterations=outline_px)
    out[ndimage.binary_dilation(edge, iterations=1)] = 0.0
    out[edge] = c
    return np.round(out).astype(np.uint8)


def render_frame(frame, rows, points_model: dict, objects, truth: bool, out_path) -> None:
    """Write one frame's picture: estimated poses (magenta, tinted and outlined), then the ground
    truth of ``objects`` on top (yellow outline), so both show where they overlap.

    Args:
        frame: the :class:`~pointvotenet.io.bop.Frame`; its colour image, or its colour-mapped
            depth when it has none, is the background.
        rows: the :class:`~pointvotenet.io.results.PoseRow` estimates of this frame.
        points_model: ``{obj_id: (M, 3)}`` dense surface samples (model frame, metres) of
            every object drawn.
        objects: object ids whose ground truth is drawn.
        out_path: PNG file, written atomically.
    """
    from pointvotenet.geometry.transforms import apply
    from pointvotenet.io.images import write_image

    depth = frame.depth_m()
    image = frame.rgb()
    image = colorize_depth(depth) if image is None else image
    size = (depth.shape[1], depth.shape[0])
    for row in rows:
        mask = silhouette(apply(row.T_cam_model, points_model[row.obj_id]), frame.camera.K, size)
        image = draw_region(image, mask, ESTIMATE_COLOUR, fill_alpha=0.35)
    if truth:
        for inst in frame.instances:
            if inst.obj_id in objects:
                mask = silhouette(apply(inst.T_cam_model, points_model[inst.obj_id]), frame.camera.K, size)
                image = draw_region(image, mask, TRUTH_COLOUR, fill_alpha=0.0)
    write_image(out_path, image)


def render_frames(dataset, frames, rows, objects, truth: bool, out_dir, progress: bool = True) -> int:
    """:func:`render_frame` for each frame into ``out_dir/<scene>_<image>.png``; returns the count.

    Each object's model is sampled once (30,000 surface points) for all frames.
    """
    from pathlib import Path

    from tqdm import tqdm

    from pointvotenet.io.mesh import sample_surface

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    by_frame: dict[tuple[int, int], list] = {}
    for r in rows:
        by_frame.setdefault((r.scene_id, r.im_id), []).append(r)
    drawn = sorted(set(objects) | {r.obj_id for r in rows})
    points_model = {i: sample_surface(dataset.load_model(i), 30000, np.random.default_rng(0))[0] for i in drawn}
    count = 0
    for frame in tqdm(frames, desc="drawing", unit="frame", disable=not progress):
        mine = by_frame.get((frame.scene_id, frame.im_id), [])
        render_frame(frame, mine, points_model, objects, truth, out_dir / f"{frame.scene_id:06d}_{frame.im_id:06d}.png")
        count += 1
    return count
