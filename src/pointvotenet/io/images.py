"""Reading and writing the images of a BOP dataset (PNG/JPEG), with clear errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from pointvotenet import atomic
from pointvotenet.errors import ImageError


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise ImageError("image file not found", path)
    try:
        image = Image.open(path)
        image.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ImageError(f"cannot decode the image ({exc.__class__.__name__}); expected a valid PNG or JPEG", path) from None
    return image


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image, read from its header."""
    path = Path(path)
    if not path.is_file():
        raise ImageError("image file not found", path)
    try:
        with Image.open(path) as image:
            return image.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ImageError(f"cannot decode the image ({exc.__class__.__name__}); expected a valid PNG or JPEG", path) from None


def read_rgb(path: str | Path) -> np.ndarray:
    """``(H, W, 3) uint8`` RGB image."""
    return np.asarray(_open(Path(path)).convert("RGB"))


def read_depth_raw(path: str | Path) -> np.ndarray:
    """``(H, W)`` raw single-channel depth values (uint16 PNG in BOP) as float64, unscaled."""
    path = Path(path)
    image = _open(path)
    if image.mode not in ("I;16", "I;16B", "I", "L", "F"):
        raise ImageError(f"expected a single-channel (16-bit) depth PNG, got mode {image.mode}", path)
    return np.asarray(image).astype(np.float64)


def read_mask(path: str | Path) -> np.ndarray:
    """``(H, W) bool`` mask (non-zero is inside)."""
    return np.asarray(_open(Path(path)).convert("L")) > 0


def write_image(path: str | Path, array: np.ndarray, quality: int = 95) -> None:
    """Write bool masks (1-bit), uint8 RGB/grey or uint16 grey images as PNG (or JPEG by suffix), atomically."""
    path = Path(path)
    array = np.asarray(array)
    if array.dtype not in (np.bool_, np.uint8, np.uint16):
        raise ImageError(f"expected a uint8 or uint16 array, got {array.dtype}", path)
    image = Image.fromarray(array)
    with atomic.atomic_path(path) as tmp:
        if path.suffix.lower() in (".jpg", ".jpeg"):
            image.save(tmp, format="JPEG", quality=quality)
        else:
            image.save(tmp, format="PNG", compress_level=1)  # fast; size matters less than time
