"""Typed options of the capture stages (`sync`, `keyframes`)."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class SyncMethod(enum.StrEnum):
    """How the time offsets between videos are found."""

    AUTO = "auto"  # audio where both videos have a confident audio match, the visual method elsewhere
    AUDIO = "audio"  # audio only (GCC-PHAT); pairs without audio on both sides are left out
    VISUAL = "visual"  # light switches seen by both videos, else motion (the audio is ignored)
    MANUAL = "manual"  # offsets given by hand (`SyncConfig.offsets_s`)


@dataclass(frozen=True, kw_only=True)
class SyncConfig:
    """Time synchronisation of hand-started phone videos (stage `sync`)."""

    method: SyncMethod = SyncMethod.AUTO  # see SyncMethod
    offsets_s: tuple[float, ...] = ()  # manual offsets, one per video (world = offset + local); sets method MANUAL
    max_offset_s: float = 0.0  # largest |offset| searched; 0: any that leaves min_overlap_s of common time
    min_overlap_s: float = 0.5  # clips must share at least this much time (shorter overlaps are not searched)
    audio_band_hz: tuple[float, float] = (200.0, 8000.0)  # band kept before GCC-PHAT: claps and voices, no hum/hiss
    audio_envelope_hz: float = 1000.0  # rate of the coarse whitened-envelope search over the whole lag window (1 ms samples: 48x less than 48 kHz)
    audio_fine_segment: int = 1 << 15  # samples per segment of the fine, full-rate GCC-PHAT around the coarse peak (0.68 s at 48 kHz; its memory)
    audio_lobe_s: float = 0.002  # half width of the correlation's main lobe, excluded from the sidelobe statistics of the confidence
    audio_min_psr: float = 12.0  # audio pairs below this peak-to-sidelobe ratio are weak (noise-only PSR ~ 4-5, measured)
    visual_max_size: int = 160  # longest side of the grey frames of the motion signal (160 px: 3 ms/frame at 1080p)
    visual_upsample: int = 10  # grid step of the motion signal = 1 / (upsample * highest fps): sub-frame lags
    visual_grid: int = 8  # the frame is split into grid x grid cells, one flow-speed series per cell
    visual_cells: int = 16  # cells kept per video: those with the highest mean speed (the moving subject)
    visual_top_k: int = 10  # cell pairs (of cells^2) averaged per lag: only some cells of two views see the same motion
    visual_min_ratio: float = 1.1  # visual pairs whose best z-score is below this x the best outside the peak are weak
    flash_min_step: float = 0.1  # light switches: smallest brightness change counted, log units (0.1: 10%)
    flash_exposure_frames: float = 1.0  # exposure time / frame interval assumed when timing a switch (phones indoors: ~1)
    flash_scale_frames: float = 0.1  # residual scale of light-switch pairs in the robust solve, frames
    max_fps_ratio: float = 4.0  # videos whose frame rates differ by more than this factor are refused
    warn_confidence: float = 1.0  # a pair with confidence (PSR / audio_min_psr, or (z ratio - 1) / (visual_min_ratio - 1)) below this is logged
    audio_scale_s: float = 0.0005  # residual scale of audio pairs in the robust solve (0.5 ms: AAC frame jitter, measured)
    visual_scale_frames: float = 0.25  # residual scale of visual pairs, in frames of the slower video
    cameras: str = ""  # calibration of the static phones (COLMAP model folder or cameras JSON, docs/capture_sync.md): the motion offsets are refined by silhouette coherence (frame-exact); "": off
    silhouette_max_size: int = 480  # longest side of the frames the silhouettes are computed on (decoded at twice this, halved)
    silhouette_close_px: int = 9  # MaskConfig.close_px of those silhouettes (analysis px; measured on pose2sim with threshold 5)
    silhouette_threshold_k: float = 5.0  # MaskConfig.threshold_k of those silhouettes
    silhouette_background_passes: int = 2  # the median background is re-estimated this many times without the masked pixels (ghosts of a still subject)
    silhouette_voxels: int = 500_000  # voxels of the grid over the region where every view's silhouettes meet (before pruning; pose2sim: ~4 cm, ~80k kept)
    silhouette_search_s: float = 2.0  # each pair's lag is searched this far either side of the starting offsets (motion can be far off on short clips)
    silhouette_min_overlap: float = 0.5  # ... among the lags that leave this share of the shorter clip (and min_overlap_s) in common
    silhouette_shift_px: float = 8.0  # each view's projections may shift up to this many analysis pixels (2 px steps): calibration error, mask bias
    silhouette_window_s: float = 10.0  # at most this much common time is used (the middle of the common span)
    silhouette_contrast: float = 0.01  # confidence 1 = the score one frame off is this share worse than at the result (pose2sim: 1.2-2.2% worse)
    bootstrap: bool = False  # no --cameras and phones synced by motion: calibrate the rig from the videos themselves (static
    # background SfM, else rig SfM at the rough instants) and refine by silhouette coherence (capture/bootstrap.py, issue 17);
    # opt-in (--bootstrap) until it meets the quarter-frame bound on the synthetic sweep (docs/capture_sync.md)
    bootstrap_frames: int = 30  # frames spread over each clip whose median is the phone's background image (and whose masks
    # tell whether the subject moves)
    bootstrap_mask_dilate_px: int = 15  # the union of the subject's masks is grown by this (analysis px, 480 px frames) before
    # the rest of the image counts as static background for the features
    bootstrap_min_motion: float = 0.002  # below this share of the image changing silhouette between sampled frames (every
    # phone), the subject is taken as still: silhouette coherence cannot time it and the motion estimate stands
    bootstrap_focal_factor: float = 0.85  # prior focal length of the bootstrap SfM, x the longest image side: a 60-degree
    # horizontal field of view, a phone's main camera filming video (COLMAP's 1.2 is 45 degrees); refined by the SfM
    bootstrap_affine_tilt: int = 3  # ASIFT tilts (FeatureConfig.affine_max_tilt) of the background SfM: the phones see the walls
    # from 30-90 degrees apart
    bootstrap_instants: int = 8  # rough-instants fallback: instants of the common span at the current offsets whose frames
    # enter a rig SfM on the subject (docs/rig.md: 8-10 hold the rig)
    bootstrap_max_iterations: int = 3  # calibration -> silhouette coherence rounds at most, while the offsets still move
    bootstrap_tolerance_frames: float = 0.1  # ... by more than this (frames) between rounds (issue 17)
    epipolar: bool = True  # no --cameras and pairs synced by motion (no usable audio, no light switch): their delays by the
    # epipolar fit of keypoint trajectories instead, chosen jointly (capture/epipolar_sync.py, issue 17); on by default
    # (--no-epipolar: motion alone): within a quarter frame on 24 of 24 synthetic 960x540 runs, small or real videos
    # left on motion and flagged (docs/capture_sync.md)
    epipolar_max_size: int = 960  # longest side of the grey frames the trajectories are tracked on
    epipolar_ref_frames: int = 3  # frames spread over each clip where SIFT keypoints start trajectories (and are matched)
    epipolar_features: int = 1500  # SIFT keypoints per reference frame
    epipolar_static_grey: int = 12  # pixels whose grey level spans less than this over the clip are the static room ...
    epipolar_static_radius_px: int = 4  # ... unless a changing pixel is this close (analysis px); keypoints there are not tracked
    epipolar_fb_px: float = 1.0  # a Lucas-Kanade step is kept when its forward-backward error is below this (analysis px)
    epipolar_ratio: float = 0.8  # Lowe's ratio test of the trajectory matches between two phones
    epipolar_min_matches: int = 30  # pairs sharing fewer (moving) trajectories get no epipolar delay (motion's stands)
    epipolar_max_matches: int = 600  # at most this many trajectory pairs enter the fits (2/3 moving, 1/3 static, spread evenly)
    epipolar_frame_step: int = 3  # every this many frames of phone a enter the fit
    epipolar_coarse_step: int = 4  # the one-frame grid over the whole window fits every this many trajectory pairs (the
    # sub-frame search and the rescoring use all)
    epipolar_moving_px: float = 1.0  # trajectories that travel farther than this (analysis px) are the subject's; under half of it, the room's
    epipolar_irls: int = 3  # Cauchy reweighting rounds of each fundamental-matrix fit
    epipolar_scale_px: float = 1.0  # Cauchy scale of the Sampson error in those fits (analysis px)
    epipolar_truncate_px: float = 3.0  # Sampson errors are capped at this in the cost (outlier matches count the same at every delay)
    epipolar_lobe_frames: float = 3.0  # a phone's confidence compares the joint result with the best one whose offset is
    # more than this far (frames); a pair's sharpness, its cost this far either side
    epipolar_contrast: float = 0.1  # confidence 1 = that alternative's summed relative pair costs exceed the result's by this
    # (one pair 10% worse); a pair's confidence is also at most its sharpness / this
    epipolar_beam: int = 20_000  # partial offset vectors kept by the joint search (exact for 4 phones of 3 s: 91^2 = 8281)
    epipolar_scale_frames: float = 0.1  # residual scale of epipolar pairs in the robust solve, frames


@dataclass(frozen=True, kw_only=True)
class KeyframeConfig:
    """Choice and export of synchronised keyframes (stage `keyframes`)."""

    num_keyframes: int = 24  # instants kept (K-means clusters, seed 002); 0: every candidate instant
    every_s: float = 0.0  # spacing of candidate instants in seconds; 0: every frame of the slowest video
    analysis_max_size: int = 320  # longest side of the frames used for features, sharpness and motion
    hist_bins: tuple[int, int, int] = (8, 4, 4)  # HSV colour histogram bins (hue, saturation, value)
    orb_features: int = 300  # ORB keypoints per analysis frame (Rublee et al. 2011) for descriptor statistics
    time_weight: float = 0.5  # weight of the instant's time among the K-means features (spreads keyframes over time)
    min_sharpness_ratio: float = 0.5  # instants whose variance of Laplacian is below this x the video's median are rejected (Pech-Pacheco 2000)
    max_motion_ratio: float = 3.0  # instants whose frame difference exceeds this x the video's median are rejected as motion-blurred
    kmeans_attempts: int = 5  # cv2.kmeans restarts (k-means++ seeding, Arthur & Vassilvitskii 2007)
    seed: int = 0  # random seed of K-means
    image_format: str = "png"  # written image format (png: lossless, what COLMAP reads)
    resample: bool = True  # synthesize each phone's image at the exact instant from its two frames around it
    # (optical flow): phones are not genlocked, their nearest frames are up to half a frame apart, and a turning
    # head moves in that time (rig mode on Spot: phone baselines 2.2% off without, see docs/rig.md)
    resample_min_ms: float = 1.0  # images whose nearest frame is closer to the instant than this are not resampled


class MaskMode(enum.StrEnum):
    """Where the subject masks of stage `masks` come from."""

    NONE = "none"  # no masks: features and densification use the whole image (hand-held phones)
    MOTION = "motion"  # static phones: the subject is what differs from the clip's median background
    FILE = "file"  # copied from a folder in COLMAP's mask layout (`MaskConfig.folder`)


@dataclass(frozen=True, kw_only=True)
class MaskConfig:
    """Subject masks of the keyframes (stage `masks`); see docs/masks.md for the measurements."""

    mode: MaskMode = MaskMode.NONE  # opt-in: with moving phones the background moves and motion masks fail
    analysis_max_size: int = 480  # longest side of the frames the masks are computed on (upsampled after); 480: ~15 ms/frame
    background_frames: int = 50  # frames sampled evenly over the clip for the per-pixel median background
    blur_sigma: float = 1.0  # Gaussian blur (analysis px) of frame and background before differencing: noise, block artefacts
    threshold_k: float = 6.0  # a pixel is subject where max-channel |frame - background| > k x robust noise (best of 4/6/8 on synthetic)
    min_threshold: float = 6.0  # floor of that threshold, grey levels (compressed video: the noise estimate can be ~0); 4/6/8/10/12 measured on synthetic, 6 best
    open_px: int = 3  # morphological opening, analysis px: removes speckle
    close_px: int = 17  # morphological closing, analysis px: joins limbs split by background-coloured parts
    min_area_fraction: float = 0.002  # connected components smaller than this fraction of the frame are dropped
    keep_ratio: float = 0.2  # components smaller than this x the largest are dropped (reflections, a bystander's hand)
    fill_holes: bool = True  # fill holes not connected to the border (parts of the subject that look like the background)
    margin_px: int = 8  # dilation of the final mask in full-resolution px, so edge features keep their support
    grabcut: bool = False  # refine with GrabCut (Rother et al. 2004) seeded by the motion mask; slower, see docs/masks.md
    grabcut_iterations: int = 3  # GrabCut iterations when `grabcut` is on
    warn_coverage: float = 0.6  # a mask covering more than this fraction of the frame (or nothing) is logged as suspect
    folder: str | None = None  # FILE mode: folder holding phoneK/frame_NNNN.png.png (COLMAP mask layout)
