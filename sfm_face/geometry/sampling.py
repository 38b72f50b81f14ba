"""Texture lookup shared by the synthetic renderer and the texture stage's writers."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def sample_texture(
    texture: NDArray[np.float32], uv: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Bilinear, wrapping texture lookup (OpenCV `remap`, 1/32 texel interpolation steps).

    Args:
        texture: (H, W, C) float32 image, row 0 at the top.
        uv: (N, 2) OBJ texture coordinates (v up); any real values, the texture repeats.

    Returns:
        (N, C) float32 colours.
    """
    h, w = texture.shape[:2]
    n = uv.shape[0]
    if n == 0:
        return np.zeros((0, texture.shape[2]), np.float32)
    # Texel centres are at integer + 0.5 in (u * W, (1 - v) * H); remap wants them at integers.
    x = np.mod(uv[:, 0] * w - 0.5, w).astype(np.float32)
    y = np.mod((1.0 - uv[:, 1]) * h - 0.5, h).astype(np.float32)
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.pad(x, (0, pad)).reshape(rows, cols)
    my = np.pad(y, (0, pad)).reshape(rows, cols)
    out = cv2.remap(texture, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(rows * cols, -1)[:n]
