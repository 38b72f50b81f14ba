"""Motion masks of static-phone videos: the pure maths of the `masks` stage (docs/masks.md).

The temporal median background (Cucchiara et al. 2003), the per-frame subject (threshold on the robust
noise, morphology, components, hole filling, optional GrabCut) and the masks of chosen frames of a video.
No workspace here: the `masks` stage (capture/masks.py) and the silhouette sync (capture/silhouette_sync.py)
both build on it, so neither imports the other.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.capture.config import MaskConfig
from sfm_face.capture.decode import iter_frames, probe
from sfm_face.errors import InputError


def _blur(image: NDArray[Any], sigma: float) -> NDArray[np.float32]:
    img = image.astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img


def background_model(frames: Sequence[NDArray[np.uint8]] | NDArray[np.uint8], config: MaskConfig | None = None) -> NDArray[np.float32]:
    """Per-pixel median of sampled frames, blurred like the frames it is compared with.

    Args:
        frames: N frames, (N, H, W, 3) uint8 BGR (or a sequence of (H, W, 3)), all the same size.
        config: Blur options (default :class:`MaskConfig`).

    Returns:
        (H, W, 3) float32 background.
    """
    config = config or MaskConfig()
    stack = np.asarray(frames)
    if stack.ndim != 4 or stack.shape[-1] != 3 or len(stack) == 0:
        raise ValueError(f"background_model: frames have shape {stack.shape}, expected (N, H, W, 3) with N >= 1")
    # Row blocks keep the temporary sort buffer of np.median small.
    med = np.empty(stack.shape[1:], np.float32)
    step = max(1, 2_000_000 // max(1, stack.shape[0] * stack.shape[2] * 3))
    for r in range(0, stack.shape[1], step):
        med[r : r + step] = np.median(stack[:, r : r + step], axis=0)
    return _blur(med, config.blur_sigma)


def _fill_holes(mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    # Flood the background from a one-pixel frame around the image: what it cannot reach is a hole.
    h, w = mask.shape
    big = np.zeros((h + 2, w + 2), np.uint8)
    big[1:-1, 1:-1] = mask
    cv2.floodFill(big, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 128)
    return np.where(big[1:-1, 1:-1] == 128, 0, 255).astype(np.uint8)


def _ellipse(size: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def _grabcut(frame: NDArray[np.uint8], mask: NDArray[np.uint8], config: MaskConfig) -> NDArray[np.uint8]:
    """GrabCut seeded by the motion mask: eroded core sure subject, far outside sure background."""
    if not mask.any() or mask.all():
        return mask
    band = max(3, 2 * config.close_px + 1)
    gc = np.full(mask.shape, cv2.GC_PR_BGD, np.uint8)
    gc[cv2.dilate(mask, _ellipse(band)) == 0] = cv2.GC_BGD
    gc[mask > 0] = cv2.GC_PR_FGD
    gc[cv2.erode(mask, _ellipse(band)) > 0] = cv2.GC_FGD
    bgd = np.zeros((1, 65), np.float64)
    fgd = np.zeros((1, 65), np.float64)
    cv2.grabCut(frame, gc, None, bgd, fgd, config.grabcut_iterations, cv2.GC_INIT_WITH_MASK)
    return np.where((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD), 255, 0).astype(np.uint8)


def subject_mask(frame: NDArray[np.uint8], background: NDArray[np.float32], config: MaskConfig | None = None) -> NDArray[np.uint8]:
    """The moving subject of one frame, at the frame's size (no margin).

    Args:
        frame: (H, W, 3) uint8 BGR, the size of the background.
        background: (H, W, 3) float32 from :func:`background_model`.
        config: Threshold, morphology, component and GrabCut options.

    Returns:
        (H, W) uint8, 255 on the subject, 0 elsewhere.
    """
    config = config or MaskConfig()
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape != background.shape:
        raise ValueError(f"subject_mask: frame {frame.shape} and background {background.shape} must both be (H, W, 3)")
    d = cv2.absdiff(_blur(frame, config.blur_sigma), background.astype(np.float32, copy=False))
    diff = np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2])  # max over the channels (numpy's max(axis=2): 8x slower)
    noise = 1.4826 * float(np.median(diff))
    fg = ((diff > max(config.threshold_k * noise, config.min_threshold)) * 255).astype(np.uint8)
    if config.open_px > 1:
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, _ellipse(config.open_px))
    if config.close_px > 1:
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, _ellipse(config.close_px))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n > 1:
        area = stats[1:, cv2.CC_STAT_AREA]
        keep = np.zeros(n, bool)
        keep[1:] = (area >= config.min_area_fraction * fg.size) & (area >= config.keep_ratio * area.max())
        fg = np.where(keep[labels], 255, 0).astype(np.uint8)
    if config.fill_holes:
        fg = _fill_holes(fg)
    if config.grabcut:
        fg = _grabcut(frame, fg, config)
    return fg


def sample_indices(num_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly over ``[0, num_frames)`` (all when fewer)."""
    if num_frames <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, min(max(count, 1), num_frames))})


def motion_masks(video: Path, frame_indices: list[int], config: MaskConfig | None = None) -> dict[int, NDArray[np.uint8]]:
    """Subject masks of some frames of a static-phone video, at its full upright resolution.

    One streaming pass: the ``background_frames`` sampled frames and the requested frames are
    kept at the analysis size, so memory grows with those counts, not with the clip's length.

    Args:
        video: Video file.
        frame_indices: 0-based frame indices (decode order, as in keyframes.json).
        config: Options (default :class:`MaskConfig`).

    Returns:
        {frame index: (H, W) uint8 mask, 255 on the subject}, H x W the displayed video size.

    Raises:
        InputError: unreadable video, or a frame index past its end.
    """
    config = config or MaskConfig()
    video = Path(video)
    info = probe(video)
    samples = set(sample_indices(info.num_frames, config.background_frames))
    wanted = {int(i) for i in frame_indices}
    bg_frames: list[NDArray[np.uint8]] = []
    small: dict[int, NDArray[np.uint8]] = {}
    for fr in iter_frames(video, max_size=config.analysis_max_size, indices=samples | wanted):
        if fr.index in samples:
            bg_frames.append(fr.image)
        if fr.index in wanted:
            small[fr.index] = fr.image
    missing = sorted(wanted - set(small))
    if missing:
        raise InputError(
            f"{video}: has no frame {missing[0]} (it decodes {info.num_frames} frames); "
            "the video changed since `sfm-face keyframes`: rerun it with --overwrite"
        )
    background = background_model(bg_frames, config)
    out: dict[int, NDArray[np.uint8]] = {}
    for i, img in small.items():
        m = subject_mask(img, background, config)
        if m.shape != (info.height, info.width):
            m = np.where(cv2.resize(m, (info.width, info.height), interpolation=cv2.INTER_LINEAR) >= 128, 255, 0).astype(np.uint8)
        if config.margin_px > 0:
            m = cv2.dilate(m, _ellipse(2 * config.margin_px + 1))
        out[i] = m
    return out
