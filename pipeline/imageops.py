"""Crop and resize of camera images and masks, with the matching change of intrinsics.

Pixel convention (docs/ARCHITECTURE.md): pixel (u, v) has its centre at integer
coordinates.  ``cv2.resize`` (INTER_LINEAR and INTER_AREA) maps an output pixel
centre u' to the input coordinate ``(u' + 0.5) / s - 0.5`` with s = W_out / W_in,
so a point at u in the input lands at ``u' = (u + 0.5) * s - 0.5``.  The same
holds per axis; the two axes may have different factors (nuScenes 1600x900 ->
800x448 is 0.5 horizontally, 0.4978 vertically).
"""
from __future__ import annotations

import os

import cv2
import numpy as np


def crop_resize_K(K: np.ndarray, crop_xy: tuple[int, int], crop_hw: tuple[int, int],
                  out_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics after cropping ``crop_hw`` (H, W) at top-left ``crop_xy`` (x0, y0), then resizing to ``out_hw``.

    K [3,3] pixels (input image) -> [3,3] pixels (output image), float64.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    x0, y0 = crop_xy
    (ch, cw), (oh, ow) = crop_hw, out_hw
    sx, sy = ow / cw, oh / ch
    crop = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    resize = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return resize @ crop @ K


def crop_resize_image(img: np.ndarray, crop_xy: tuple[int, int], crop_hw: tuple[int, int],
                      out_hw: tuple[int, int], what: str = "image") -> np.ndarray:
    """Crop then resize an image [H,W] or [H,W,C] (any dtype cv2 resizes) to ``out_hw``.

    INTER_AREA when shrinking (no aliasing), INTER_LINEAR when enlarging.
    ``what`` names the image in errors (e.g. its file path).
    """
    x0, y0 = crop_xy
    ch, cw = crop_hw
    oh, ow = out_hw
    if img.shape[0] < y0 + ch or img.shape[1] < x0 + cw:
        raise ValueError(f"{what}: size {img.shape[1]}x{img.shape[0]} is smaller than the crop "
                         f"{cw}x{ch} at ({x0}, {y0})")
    img = img[y0:y0 + ch, x0:x0 + cw]
    if (ch, cw) == (oh, ow):
        return np.ascontiguousarray(img)
    interp = cv2.INTER_AREA if oh <= ch and ow <= cw else cv2.INTER_LINEAR
    return cv2.resize(img, (ow, oh), interpolation=interp)


def crop_resize_mask(mask: np.ndarray, crop_xy: tuple[int, int], crop_hw: tuple[int, int],
                     out_hw: tuple[int, int], what: str = "mask") -> np.ndarray:
    """Boolean mask [H,W] cropped and resized: True where at least half of the covered input area is True."""
    area = crop_resize_image(np.asarray(mask, dtype=np.float32), crop_xy, crop_hw, out_hw, what)
    return area >= 0.5


class MissingInputError(FileNotFoundError, ValueError):
    """A file the dataset's index names is not on disk (a ValueError too: it is bad input, and the
    command line reports ValueErrors as clear errors)."""


def read_rgb(path: str) -> np.ndarray:
    """Image file -> uint8 [H,W,3] RGB.  Raises MissingInputError / ValueError naming the file."""
    if not os.path.isfile(path):
        raise MissingInputError(f"image file missing: {path}")
    img = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"image file does not decode: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
