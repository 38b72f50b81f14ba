"""Rectification and disparity of a calibrated pair: SGBM (Hirschmuller 2008) and area NCC (seed 001).

All disparity code works on a *canonical* rectified pair: the second camera lies along +x of the
first in rectified coordinates, so a scene point at left column ``x`` appears at right column
``x - d`` with ``d > 0``. :func:`rectify_pair` transposes (vertical baselines) and mirrors (second
camera on the -x side) the rectified images to get there; :class:`RectifiedPair` remembers how.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from sfm_face.errors import ConfigError, InputError
from sfm_face.stereo.calibration import StereoCalibration

logger = logging.getLogger(__name__)


class StereoMethod(enum.StrEnum):
    """Disparity algorithm."""

    SGBM = "sgbm"  # OpenCV StereoSGBM, semi-global matching (Hirschmuller 2008; seed 003)
    NCC = "ncc"  # area normalised cross-correlation, winner-take-all + parabola + left-right check (seed 001)


class SgbmPreset(enum.StrEnum):
    """SGBM parameter sets."""

    DEFAULT = "default"  # disparity range from the depth range or from feature matches; P1/P2 as the OpenCV docs advise
    SEED003 = "seed003"  # seed 003 Table 4.3 verbatim (ZED camera, soil at 0.5-1 m)


#: Seed 003, Table 4.3 (parameters of StereoSGBM_create).
SEED003_SGBM = {
    "minDisparity": 16, "numDisparities": 176, "blockSize": 3, "P1": 600, "P2": 2400,
    "disp12MaxDiff": 200, "uniquenessRatio": 1, "speckleWindowSize": 3, "speckleRange": 12,
}


@dataclass(frozen=True, kw_only=True)
class StereoConfig:
    """Stereo-pair reconstruction (command `stereo`)."""

    method: StereoMethod = StereoMethod.SGBM  # SGBM is ~10x faster than NCC at similar accuracy (docs/stereo.md)
    sgbm_preset: SgbmPreset = SgbmPreset.DEFAULT  # SGBM parameters; seed003 ignores window/range options
    window: int = 7  # matching window (odd, px): NCC window, SGBM blockSize; temple sweep (scripts/sweep_stereo_window.py): SGBM flat for 3-9, NCC outliers 27% at 5 -> 14% at 7
    min_disparity: float | None = None  # smallest disparity searched (px, canonical rectified); None: from depth range or features
    max_disparity: float | None = None  # largest disparity searched (px); None: from depth range or features
    min_depth: float | None = None  # nearest expected depth (calibration units); sets max_disparity = f B / min_depth
    max_depth: float | None = None  # farthest expected depth; sets min_disparity = f B / max_depth
    range_margin: float = 0.15  # widening of a feature-estimated disparity range on both sides (fraction of its width)
    ncc_min_score: float = 0.5  # NCC below this is rejected (seed 001 prunes weak hypotheses; 0.5 measured on the temple)
    min_texture: float = 2.0  # NCC: reject windows whose grey-level std is below this (flat regions have no defined NCC)
    lr_max_diff: float = 1.0  # left-right consistency: |d_L(x) - d_R(x - d_L)| <= this (px) (seed 001's visibility constraint)
    uniqueness: float = 10.0  # SGBM uniquenessRatio (%), OpenCV docs suggest 5-15
    speckle_window: int = 100  # SGBM speckleWindowSize (px), OpenCV docs suggest 50-200
    speckle_range: int = 2  # SGBM speckleRange (disparity units x16 internally), OpenCV docs suggest 1-2
    alpha: float = 0.0  # stereoRectify free scaling: 0 keeps only valid pixels (no black borders), 1 keeps all source pixels

    def __post_init__(self) -> None:
        if self.window < 1 or self.window % 2 == 0:
            raise ConfigError(f"window={self.window}: the matching window must be a positive odd number of pixels (e.g. 7)")
        if (self.min_depth is not None and self.min_depth <= 0) or (self.max_depth is not None and self.max_depth <= 0):
            raise ConfigError("min_depth/max_depth must be positive (calibration units, e.g. metres)")
        if self.min_depth is not None and self.max_depth is not None and self.min_depth >= self.max_depth:
            raise ConfigError(f"min_depth={self.min_depth} >= max_depth={self.max_depth}; give near < far")
        if self.min_disparity is not None and self.max_disparity is not None and self.min_disparity >= self.max_disparity:
            raise ConfigError(f"min_disparity={self.min_disparity} >= max_disparity={self.max_disparity}")


@dataclass(frozen=True, kw_only=True)
class RectifiedPair:
    """A canonical rectified pair and the geometry to go back to the left camera."""

    left: np.ndarray  # (H', W', 3) uint8 canonical rectified left image (transposed/mirrored as below)
    right: np.ndarray  # (H', W', 3) uint8 canonical rectified right image
    valid_left: np.ndarray  # (H', W') bool: left pixel maps inside the source image (and inside the ROI)
    valid_right: np.ndarray  # (H', W') bool
    R1: np.ndarray  # (3, 3) rectified_left_from_left rotation (cv2.stereoRectify R1)
    P1: np.ndarray  # (3, 4) projection of the rectified left camera (original orientation)
    focal: float  # rectified focal length (px)
    baseline: float  # |T| of the rectified pair (calibration units)
    transposed: bool  # vertical baseline: canonical images are the transposed rectified images
    mirrored: bool  # second camera on the -x (or -y) side: canonical images are mirrored along x

    def to_rectified_pixels(self, xc: np.ndarray, yc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Canonical (x, y) -> pixel (u, v) of the rectified left image in its original orientation."""
        w = self.left.shape[1]
        x = (w - 1 - xc) if self.mirrored else xc
        return (yc, x) if self.transposed else (x, yc)


def _to_canonical(img: np.ndarray, transposed: bool, mirrored: bool) -> np.ndarray:
    out = np.ascontiguousarray(np.swapaxes(img, 0, 1)) if transposed else img
    return np.ascontiguousarray(out[:, ::-1]) if mirrored else out


def rectify_pair(image_left: np.ndarray, image_right: np.ndarray, calib: StereoCalibration, *,
                 alpha: float = 0.0, roi_left: np.ndarray | None = None) -> RectifiedPair:
    """Rectify a calibrated pair (cv2.stereoRectify + initUndistortRectifyMap, Bouguet's method).

    Args:
        image_left: (H, W, 3) or (H, W) uint8.
        image_right: same size as the left image.
        calib: the pair's calibration (R, t right_from_left).
        alpha: free scaling of stereoRectify (0: valid pixels only).
        roi_left: optional (H, W) mask of the left image; pixels outside are dropped.
    """
    if image_left.shape[:2] != image_right.shape[:2]:
        raise InputError(f"left image {image_left.shape[:2]} and right image {image_right.shape[:2]} differ in size; resize them alike")
    if image_left.ndim == 2:
        image_left = cv2.cvtColor(image_left, cv2.COLOR_GRAY2BGR)
    if image_right.ndim == 2:
        image_right = cv2.cvtColor(image_right, cv2.COLOR_GRAY2BGR)
    h, w = image_left.shape[:2]
    if roi_left is not None and roi_left.shape[:2] != (h, w):
        raise InputError(f"ROI mask {roi_left.shape[:2]} differs from the left image {(h, w)}; give a mask of the same size")
    R1, R2, P1, P2, _Q, _, _ = cv2.stereoRectify(
        calib.K1, calib.dist1, calib.K2, calib.dist2, (w, h), calib.R, calib.t.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
    )
    maps1 = cv2.initUndistortRectifyMap(calib.K1, calib.dist1, R1, P1, (w, h), cv2.CV_32FC1)
    maps2 = cv2.initUndistortRectifyMap(calib.K2, calib.dist2, R2, P2, (w, h), cv2.CV_32FC1)
    left = cv2.remap(image_left, *maps1, cv2.INTER_LINEAR)
    right = cv2.remap(image_right, *maps2, cv2.INTER_LINEAR)
    ones = np.full((h, w), 255, np.uint8) if roi_left is None else np.where(roi_left > 0, 255, 0).astype(np.uint8)
    valid_l = cv2.remap(ones, *maps1, cv2.INTER_NEAREST, borderValue=0) > 0
    valid_r = cv2.remap(np.full((h, w), 255, np.uint8), *maps2, cv2.INTER_NEAREST, borderValue=0) > 0
    transposed = abs(P2[1, 3]) > abs(P2[0, 3])
    shift = P2[1, 3] if transposed else P2[0, 3]
    mirrored = bool(shift > 0)  # x_r = x_l + f T / Z: standard (d = x_l - x_r > 0) needs T < 0
    focal = float(P1[0, 0])
    logger.debug("rectified: f=%.1f px, baseline %.4g, %s%s", focal, abs(shift) / focal,
                 "vertical" if transposed else "horizontal", ", mirrored" if mirrored else "")
    return RectifiedPair(
        left=_to_canonical(left, transposed, mirrored), right=_to_canonical(right, transposed, mirrored),
        valid_left=_to_canonical(valid_l, transposed, mirrored), valid_right=_to_canonical(valid_r, transposed, mirrored),
        R1=R1, P1=P1, focal=focal, baseline=abs(float(shift)) / focal, transposed=bool(transposed), mirrored=mirrored,
    )


def feature_disparity_range(pair: RectifiedPair, *, margin: float = 0.15, max_features: int = 4000) -> tuple[float, float] | None:
    """Disparity range of a canonical pair from SIFT matches on the same row (2nd-98th percentile).

    Returns:
        (d_min, d_max) widened by ``margin`` of the width on both sides, or None (< 20 matches).
    """
    gl = cv2.cvtColor(pair.left, cv2.COLOR_BGR2GRAY)
    gr = cv2.cvtColor(pair.right, cv2.COLOR_BGR2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_features)
    kl, dl = sift.detectAndCompute(gl, pair.valid_left.astype(np.uint8))
    kr, dr = sift.detectAndCompute(gr, pair.valid_right.astype(np.uint8))
    if dl is None or dr is None or len(kl) < 20 or len(kr) < 20:
        return None
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dl, dr, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if not good:
        return None
    pl = np.array([kl[m.queryIdx].pt for m in good])
    pr = np.array([kr[m.trainIdx].pt for m in good])
    d = pl[:, 0] - pr[:, 0]
    keep = (np.abs(pl[:, 1] - pr[:, 1]) < 1.5) & (d > 0)
    if keep.sum() < 20:
        return None
    lo, hi = np.percentile(d[keep], [2, 98])
    pad = margin * max(hi - lo, 8.0)
    return max(0.0, float(lo - pad)), float(hi + pad)


def disparity_range(pair: RectifiedPair, config: StereoConfig) -> tuple[float, float]:
    """The disparity search range: explicit > depth range (d = f B / Z, seed 003 eq. 4.1) > features > [0, 128)."""
    lo, hi = config.min_disparity, config.max_disparity
    fb = pair.focal * pair.baseline
    if hi is None and config.min_depth is not None:
        hi = fb / config.min_depth
    if lo is None and config.max_depth is not None:
        lo = fb / config.max_depth
    if lo is None or hi is None:
        est = feature_disparity_range(pair, margin=config.range_margin)
        if est is None:
            logger.warning("no feature matches to estimate the disparity range; searching [0, 128) px (set --min-depth/--max-depth)")
            est = (0.0, 128.0)
        lo = est[0] if lo is None else lo
        hi = est[1] if hi is None else hi
    if hi <= lo:
        raise ConfigError(f"disparity range [{lo:.1f}, {hi:.1f}] is empty; check --min-depth/--max-depth against the baseline")
    return float(lo), float(hi)


def disparity_sgbm(left: np.ndarray, right: np.ndarray, config: StereoConfig, d_range: tuple[float, float]) -> np.ndarray:
    """SGBM disparity of a canonical pair (OpenCV StereoSGBM, Hirschmuller 2008).

    Args:
        left, right: (H, W, 3) uint8 canonical rectified images.
        config: window, preset and filters.
        d_range: (min, max) disparity searched (ignored by the seed003 preset).
    Returns:
        (H, W) float32 disparity in px; NaN where SGBM found none.
    """
    if config.sgbm_preset == SgbmPreset.SEED003:
        params = dict(SEED003_SGBM)
    else:
        lo = int(np.floor(d_range[0]))
        num = int(np.ceil((d_range[1] - lo) / 16.0)) * 16
        cn = 3
        bs = config.window
        params = {
            "minDisparity": lo, "numDisparities": max(16, num), "blockSize": bs,
            "P1": 8 * cn * bs * bs, "P2": 32 * cn * bs * bs,  # OpenCV documentation's recommendation
            "disp12MaxDiff": int(np.ceil(config.lr_max_diff)), "uniquenessRatio": int(config.uniqueness),
            "speckleWindowSize": config.speckle_window, "speckleRange": config.speckle_range,
        }
    sgbm = cv2.StereoSGBM_create(mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY, **params)
    raw = sgbm.compute(left, right).astype(np.float32) / 16.0
    raw[raw < params["minDisparity"]] = np.nan
    return raw


def _box(img: np.ndarray, win: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (win, win), normalize=True, borderType=cv2.BORDER_REFLECT)


def ncc_cost_volume(left_gray: np.ndarray, right_gray: np.ndarray, disparities: np.ndarray, window: int,
                    *, min_texture: float = 2.0) -> np.ndarray:
    """Zero-mean NCC of a window around each left pixel with the right window shifted by each d.

    NCC(x, d) = (E[LR_d] - E[L] E[R_d]) / (s_L s_R_d), window means by box filters (seed 001's
    area-based cross-correlation; Faugeras et al. 1993), so the cost is O(D H W) with no
    per-pixel loop: one box filter of L * R_d per disparity.

    Args:
        left_gray, right_gray: (H, W) float32 canonical rectified images.
        disparities: (D,) int disparities.
        window: odd window side (px).
        min_texture: windows with a grey-level std below this get NCC = -1.
    Returns:
        (D, H, W) float32 NCC in [-1, 1]; -1 where the shifted window leaves the image.
    """
    h, w = left_gray.shape
    mu_l = _box(left_gray, window)
    sd_l = np.sqrt(np.maximum(_box(left_gray * left_gray, window) - mu_l * mu_l, 0))
    mu_r = _box(right_gray, window)
    sd_r = np.sqrt(np.maximum(_box(right_gray * right_gray, window) - mu_r * mu_r, 0))
    vol = np.full((len(disparities), h, w), -1.0, np.float32)
    for i, d in enumerate(disparities):
        d = int(d)
        if d >= w or d <= -w:
            continue
        # right pixel x - d for left pixel x: shifting the right image by +d columns
        shifted = np.zeros_like(right_gray)
        mu_s = np.zeros_like(mu_r)
        sd_s = np.zeros_like(sd_r)
        if d >= 0:
            shifted[:, d:], mu_s[:, d:], sd_s[:, d:] = right_gray[:, : w - d], mu_r[:, : w - d], sd_r[:, : w - d]
        else:
            shifted[:, :d], mu_s[:, :d], sd_s[:, :d] = right_gray[:, -d:], mu_r[:, -d:], sd_r[:, -d:]
        cross = _box(left_gray * shifted, window) - mu_l * mu_s
        denom = sd_l * sd_s
        ok = (sd_l >= min_texture) & (sd_s >= min_texture)
        lo_col = max(d, 0) + window // 2
        ok[:, :lo_col] = False
        vol[i] = np.where(ok, cross / np.maximum(denom, 1e-6), -1.0)
    return vol


def _parabola(c_m: np.ndarray, c_0: np.ndarray, c_p: np.ndarray) -> np.ndarray:
    """Sub-pixel offset in [-0.5, 0.5] of the maximum of the parabola through three scores."""
    den = c_m - 2 * c_0 + c_p
    off = np.where(den < 0, 0.5 * (c_m - c_p) / np.where(den < 0, den, -1.0), 0.0)
    return np.clip(off, -0.5, 0.5)


def disparity_ncc(left: np.ndarray, right: np.ndarray, config: StereoConfig, d_range: tuple[float, float]) -> np.ndarray:
    """NCC winner-take-all disparity with parabola sub-pixel refinement and a left-right check.

    Seed 001 (Enciso et al.): area correlation over a predefined disparity range, sub-pixel
    correction of the integer disparity by interpolating the correlation scores, pruning by the
    visibility constraint (here: left-right consistency).

    Args:
        left, right: (H, W, 3) uint8 canonical rectified images.
        config: window, thresholds.
        d_range: (min, max) disparity searched (px).
    Returns:
        (H, W) float32 disparity (px); NaN where rejected.
    """
    gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY).astype(np.float32)
    d0, d1 = int(np.floor(d_range[0])), int(np.ceil(d_range[1]))
    disps = np.arange(d0, d1 + 1)
    vol = ncc_cost_volume(gl, gr, disps, config.window, min_texture=config.min_texture)
    D, h, w = vol.shape
    best = np.argmax(vol, axis=0)
    rows, cols = np.indices((h, w))
    score = vol[best, rows, cols]
    c_m = vol[np.maximum(best - 1, 0), rows, cols]
    c_p = vol[np.minimum(best + 1, D - 1), rows, cols]
    interior = (best > 0) & (best < D - 1)  # a maximum at the range end is not a true peak
    disp = disps[best].astype(np.float32) + np.where(interior, _parabola(c_m, score, c_p), 0).astype(np.float32)
    # right-image disparity from the same volume: right pixel xr pairs with left xr + d
    vol_r = np.full_like(vol, -1.0)
    for i, d in enumerate(disps):
        if 0 <= d < w:
            vol_r[i, :, : w - d] = vol[i, :, d:]
        elif -w < d < 0:
            vol_r[i, :, -d:] = vol[i, :, :d]
    disp_r = disps[np.argmax(vol_r, axis=0)].astype(np.float32)
    xr = np.clip(np.round(cols - disp).astype(np.int64), 0, w - 1)
    lr_ok = np.abs(disp - disp_r[rows, xr]) <= config.lr_max_diff + 0.5  # +0.5: disp_r is integer
    ok = interior & (score >= config.ncc_min_score) & lr_ok
    return np.where(ok, disp, np.nan).astype(np.float32)


def compute_disparity(pair: RectifiedPair, config: StereoConfig) -> tuple[np.ndarray, tuple[float, float]]:
    """Disparity of a canonical pair with the configured method; invalid pixels NaN.

    Returns:
        (H', W') float32 disparity (canonical), and the (min, max) range searched.
    """
    d_range = disparity_range(pair, config) if config.sgbm_preset != SgbmPreset.SEED003 or config.method == StereoMethod.NCC else (
        float(SEED003_SGBM["minDisparity"]), float(SEED003_SGBM["minDisparity"] + SEED003_SGBM["numDisparities"]))
    if config.method == StereoMethod.SGBM:
        disp = disparity_sgbm(pair.left, pair.right, config, d_range)
    else:
        disp = disparity_ncc(pair.left, pair.right, config, d_range)
    disp[~pair.valid_left] = np.nan
    return disp, d_range
