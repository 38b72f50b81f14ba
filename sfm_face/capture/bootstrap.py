"""Visual sync without audio and without a calibration: bootstrap the rig's calibration from the videos (issue 17).

Silhouette coherence (:mod:`sfm_face.capture.silhouette_sync`) times static phones to a fraction of a frame, but it
needs their calibration, and only up to a similarity: the hull is carved in whatever frame and scale the cameras
share. Static phones film a static room, and the room needs no sync at all, so:

1. the motion estimate (:mod:`sfm_face.capture.sync`) gives rough offsets;
2. **background**: per phone, the per-pixel median of ``bootstrap_frames`` frames spread over the clip is the room
   without the subject (Cucchiara et al. 2003), and the union of the subject's motion masks over those frames
   (:func:`sfm_face.capture.motion.subject_mask`), grown by ``bootstrap_mask_dilate_px``, is left out; our features,
   matching (AC-RANSAC) and pycolmap mapping (:func:`sfm_face.sparse.run`) register these N background images to
   each other. **Rough instants** (where the background is too plain or not shared): the frames of every phone at
   ``bootstrap_instants`` instants of the common span at the current offsets, features inside the subject's masks,
   go through rig mode's SfM (``MapperConfig.rig``, docs/rig.md); the images of one instant that every phone
   registered give the phones' relative poses (in the subject's frame at that instant: a rigid motion of the world);
3. silhouette coherence with that calibration gives the sub-frame offsets. The rough-instants calibration depends on
   the offsets, so 2-3 repeat while the offsets move by more than ``bootstrap_tolerance_frames``; the background's
   does not, and one round is final.

When no calibration can be made (backgrounds that share nothing, no subject features), or the subject does not move
(its silhouettes do not change, so no offset changes the score), the motion offsets stand, and the result says why
(:class:`BootstrapResult`), so that ``sync.json`` never claims a sub-frame accuracy it does not have. A silhouette
round is accepted only when every refined phone is confident and every pair's own lag agrees with the joint solution
within a frame; even then the caller flags the offsets as not verified (measured in docs/capture_sync.md: bootstrapped
calibrations of the synthetic captures are degrees off, and silhouette coherence was once confident and 1.5 frames off).
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.capture.config import MaskConfig, SyncConfig
from sfm_face.capture.decode import VideoInfo, iter_frames
from sfm_face.capture.motion import background_model, sample_indices, subject_mask
from sfm_face.capture.silhouette_sync import SilhouetteResult, refine_offsets
from sfm_face.errors import InputError, ReconstructionError
from sfm_face.geometry.camera import Camera
from sfm_face.progress import Progress
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)

#: Longest side of the frames the subject's masks are computed on (as the silhouettes of silhouette_sync).
MASK_SIZE = 480


@dataclass(frozen=True, kw_only=True)
class BackgroundView:
    """What one phone's video tells about its static background."""

    image: NDArray[np.uint8]  # (H, W, 3) BGR per-pixel median of the sampled frames, at the video's displayed size
    static: NDArray[np.uint8]  # (H, W) 255 where the subject never came (background features allowed), 0 elsewhere
    motion: float  # mean share of the image whose subject mask changes between consecutive sampled frames
    frame_times: NDArray[np.float64]  # (F,) every frame's local time (PTS seconds)
    background_small: NDArray[np.float32]  # (h, w, 3) median background at MASK_SIZE, for the subject masks


@dataclass(frozen=True, kw_only=True)
class Calibration:
    """Cameras of every phone in one common frame (up to a similarity), or why there are none."""

    cameras: list[Camera] | None  # one per video (its displayed size), cam_from_world; None when not registered
    source: str  # "background" or "rough-instants"
    registered: list[int]  # indices of the phones registered in the model
    num_points: int  # 3-D points of the model
    reprojection_px: float  # its mean reprojection error
    reason: str = ""  # why it failed (empty when cameras is not None)


@dataclass(frozen=True, kw_only=True)
class BootstrapResult:
    """Offsets from the bootstrap, and the record for ``sync.json``'s ``bootstrap`` block."""

    offsets_s: NDArray[np.float64]  # (N,) offsets (world = offset + local), the inputs' where no refinement happened
    confidence: NDArray[np.float64]  # (N,) silhouette confidence of the refined phones, the inputs' elsewhere
    refined: bool  # whether silhouette coherence set the offsets (False: the motion estimate stands)
    path: str  # "background", "rough-instants", "still-subject" or "motion" (no confident calibration: the motion offsets stand)
    reason: str  # why a fallback happened ("" when the background path worked)
    silhouette: SilhouetteResult | None  # the last silhouette coherence round
    record: dict[str, Any] = field(default_factory=dict)  # the JSON block


def background_view(video: Path, info: VideoInfo, config: SyncConfig) -> BackgroundView:
    """The median background of one static phone, the region its subject never enters, and how much the subject moves.

    Args:
        video: Video file.
        info: Its probe.
        config: ``bootstrap_frames``, ``bootstrap_mask_dilate_px``.

    Raises:
        InputError: a video with fewer than 3 frames.
    """
    want = set(sample_indices(info.num_frames, config.bootstrap_frames))
    frames: list[NDArray[np.uint8]] = []
    times: list[float] = []
    for fr in iter_frames(video):
        times.append(fr.time_s)
        if fr.index in want:
            frames.append(fr.image)
    if len(frames) < 3:
        raise InputError(f"{video}: only {len(frames)} frames; give clips of a second or more to sync by their pictures")
    median = background_model(frames, MaskConfig(blur_sigma=0.0))
    h, w = frames[0].shape[:2]
    s = min(1.0, MASK_SIZE / max(h, w))
    size = (max(1, round(w * s)), max(1, round(h * s)))
    small = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]
    cfg = MaskConfig(close_px=config.silhouette_close_px, threshold_k=config.silhouette_threshold_k)
    bg = background_model(small, cfg)
    masks = np.stack([subject_mask(f, bg, cfg) > 0 for f in small])  # (S, h, w)
    motion = float(np.mean(masks[1:] ^ masks[:-1])) if len(masks) > 1 else 0.0
    k = 2 * config.bootstrap_mask_dilate_px + 1
    grown = cv2.dilate(masks.any(0).astype(np.uint8) * 255, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    static = np.where(cv2.resize(grown, (w, h), interpolation=cv2.INTER_NEAREST) > 0, 0, 255).astype(np.uint8)
    return BackgroundView(image=np.clip(np.round(median), 0, 255).astype(np.uint8), static=static, motion=motion,
                          frame_times=np.asarray(times), background_small=bg)


def _map(images: dict[str, NDArray[np.uint8]], masks: dict[str, NDArray[np.uint8]], root: Path, *, rig: bool,
         focal_factor: float, affine_tilt: int) -> Any:
    """Our sparse stage on ``images`` ({name: BGR}) with feature masks; the largest pycolmap model, or None."""
    import pycolmap

    from sfm_face import sparse
    from sfm_face.config import CameraMode, FeatureConfig, MapperConfig, SparseConfig

    src, msk = root / "images", root / "masks"
    for name, img in images.items():
        for folder, data, suffix in ((src, img, ""), (msk, masks[name], ".png")):
            p = folder / f"{name}{suffix}"
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), data)
    # Rig mode as the pipeline runs it: SIFT only (docs/rig.md, `PipelineConfig.rig_orb`), here on <= 640 px for speed.
    features = FeatureConfig(orb=False, max_image_size=640) if rig else FeatureConfig(affine_max_tilt=affine_tilt)
    # No shared-focal search in the rig case (rig.search_shared_focal: 6 min of trial adjustments on 32 images under load).
    mapper = MapperConfig(rig=rig, camera_mode=CameraMode.PER_FOLDER, focal_length_factor=focal_factor, rig_shared_focal=False)
    try:
        res = sparse.run(src, Workspace(root / "ws"), SparseConfig(features=features, mapper=mapper),
                         masks_folder=msk)
    except (ReconstructionError, InputError) as exc:
        logger.info("bootstrap SfM (%s): %s", "rig" if rig else "background", exc)
        return None
    return pycolmap.Reconstruction(str(res.path))


def _figures(rec: Any) -> tuple[int, float]:
    return int(rec.num_points3D()), float(rec.compute_mean_reprojection_error())


def calibrate_from_background(videos: list[Path], views: list[BackgroundView], config: SyncConfig, scratch: Path) -> Calibration:
    """Register the phones to each other by SfM on their median background images (features off the subject).

    Plain SIFT + ORB first; when a phone is left out, again with ASIFT (``bootstrap_affine_tilt``): phones 30-90 degrees
    apart see the walls foreshortened differently (synthetic 4-phone head: phone4 matched phones 2 and 3 on features no
    third view shared, so it had no 3-D point to register on; with tilts up to 3 all four register).
    """
    names = [Workspace.phone_name(k) for k in range(len(videos))]
    images = {f"{n}/background.png": v.image for n, v in zip(names, views, strict=True)}
    masks = {f"{n}/background.png": v.static for n, v in zip(names, views, strict=True)}
    tilts = [0] + ([config.bootstrap_affine_tilt] if config.bootstrap_affine_tilt > 0 else [])
    cal = Calibration(cameras=None, source="background", registered=[], num_points=0, reprojection_px=float("nan"),
                      reason="no two background images share enough features")
    for tilt in tilts:
        rec = _map(images, masks, scratch / f"background_tilt{tilt}", rig=False, focal_factor=config.bootstrap_focal_factor,
                   affine_tilt=tilt)
        if rec is None:
            continue
        by_name = {im.name: im for im in rec.images.values() if im.has_pose}
        reg = [k for k, n in enumerate(names) if f"{n}/background.png" in by_name]
        pts, err = _figures(rec)
        if len(reg) == len(names):
            cams = [Camera.from_pycolmap(by_name[f"{n}/background.png"], where="bootstrap (background)") for n in names]
            return Calibration(cameras=cams, source="background", registered=reg, num_points=pts, reprojection_px=err)
        if len(reg) >= len(cal.registered):
            miss = ", ".join(names[k] for k in range(len(names)) if k not in reg)
            cal = Calibration(cameras=None, source="background", registered=reg, num_points=pts, reprojection_px=err,
                              reason=f"the backgrounds of {miss} share too few features with the others")
        logger.info("background SfM (ASIFT tilt %d): %d of %d phones registered", tilt, len(reg), len(names))
    return cal


def calibrate_from_instants(videos: list[Path], infos: list[VideoInfo], views: list[BackgroundView],
                            offsets_s: NDArray[np.float64], config: SyncConfig, scratch: Path) -> Calibration:
    """Rig SfM (rig mode, docs/rig.md) on every phone's frames nearest ``bootstrap_instants`` instants at ``offsets_s``.

    The phones' poses of one instant that every phone registered are their relative poses (in the subject's frame at
    that instant). At rough offsets the frames of an instant are up to a few frames apart: the poses are rough too,
    which is why the caller iterates.
    """
    n = len(videos)
    names = [Workspace.phone_name(k) for k in range(n)]
    lo = max(float(offsets_s[k] + v.frame_times[0]) for k, v in enumerate(views))
    hi = min(float(offsets_s[k] + v.frame_times[-1]) for k, v in enumerate(views))
    fail = Calibration(cameras=None, source="rough-instants", registered=[], num_points=0, reprojection_px=float("nan"),
                       reason="the clips share no time at the motion offsets")
    if hi <= lo:
        return fail
    inst = np.linspace(lo, hi, config.bootstrap_instants + 2)[1:-1]  # (I,) world times, off the span's ends
    images: dict[str, NDArray[np.uint8]] = {}
    masks: dict[str, NDArray[np.uint8]] = {}
    cfg = MaskConfig(close_px=config.silhouette_close_px, threshold_k=config.silhouette_threshold_k)
    for k in range(n):
        ft = views[k].frame_times
        idx = np.abs(ft[None, :] - (inst[:, None] - offsets_s[k])).argmin(axis=1)  # (I,) nearest frames
        want = {int(j): i for i, j in enumerate(idx)}
        for fr in iter_frames(videos[k], indices=set(want)):
            h, w = fr.image.shape[:2]
            small = cv2.resize(fr.image, views[k].background_small.shape[1::-1], interpolation=cv2.INTER_AREA)
            m = cv2.resize(subject_mask(small, views[k].background_small, cfg), (w, h), interpolation=cv2.INTER_NEAREST)
            for i, j in enumerate(idx):
                if int(j) == fr.index:
                    images[f"{names[k]}/frame_{i:04d}.png"] = fr.image
                    masks[f"{names[k]}/frame_{i:04d}.png"] = m
    rec = _map(images, masks, scratch / "instants", rig=True, focal_factor=config.bootstrap_focal_factor, affine_tilt=0)
    if rec is None:
        return Calibration(cameras=None, source="rough-instants", registered=[], num_points=0, reprojection_px=float("nan"),
                           reason="the subject's features at the motion offsets do not register the phones either")
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    pts, err = _figures(rec)
    reg = sorted({k for k in range(n) for name in by_name if name.startswith(names[k] + "/")})
    for i in range(len(inst)):
        keys = [f"{names[k]}/frame_{i:04d}.png" for k in range(n)]
        if all(key in by_name for key in keys):
            cams = [Camera.from_pycolmap(by_name[key], where="bootstrap (rough instants)") for key in keys]
            return Calibration(cameras=cams, source="rough-instants", registered=reg, num_points=pts, reprojection_px=err)
    return Calibration(cameras=None, source="rough-instants", registered=reg, num_points=pts, reprojection_px=err,
                       reason="no instant at the motion offsets has every phone registered")


def bootstrap_offsets(videos: list[Path], infos: list[VideoInfo], offsets_s: NDArray[np.float64], confidence: NDArray[np.float64],
                      fixed: set[int], config: SyncConfig, *, progress: Progress | None = None) -> BootstrapResult:
    """Calibrate the static phones from their videos, then refine the motion offsets by silhouette coherence.

    Args:
        videos: The N videos, phone1..phoneN.
        infos: Their probes.
        offsets_s: (N,) rough offsets (the motion estimate; world = offset + local).
        confidence: (N,) their confidences (kept where no refinement happens).
        fixed: Phones whose offsets are not refined (audio, light switches; the reference).
        config: ``bootstrap_*`` and ``silhouette_*`` options.
        progress: Optional progress reporting.

    Returns:
        The offsets, confidences, which path was taken and why.
    """
    progress = progress or Progress()
    t0 = time.perf_counter()
    n = len(videos)
    names = [Workspace.phone_name(k) for k in range(n)]
    fps = min(i.fps for i in infos)
    with progress.task("sync: backgrounds", total=n) as task:
        views = []
        for v, i in zip(videos, infos, strict=True):
            views.append(background_view(v, i, config))
            task.advance()
    motion = [round(v.motion, 5) for v in views]
    record: dict[str, Any] = {"subject_motion": dict(zip(names, motion, strict=True)), "rounds": []}

    def done(off: NDArray[np.float64], conf: NDArray[np.float64], refined: bool, path: str, reason: str,
             sil: SilhouetteResult | None) -> BootstrapResult:
        record.update(path=path, reason=reason, refined=refined, seconds=round(time.perf_counter() - t0, 2))
        return BootstrapResult(offsets_s=off, confidence=conf, refined=refined, path=path, reason=reason, silhouette=sil, record=record)

    still = [names[k] for k in range(n) if views[k].motion < config.bootstrap_min_motion]
    if len(still) == n:
        reason = (f"the subject's silhouette does not change in any video (changing share {max(motion):.4f} < "
                  f"{config.bootstrap_min_motion:g}): silhouette coherence cannot time a still subject, the motion estimate stands")
        return done(offsets_s.copy(), confidence.copy(), False, "still-subject", reason, None)
    reasons: list[str] = []
    free = [k for k in range(n) if k not in fixed]

    def refine(cams: list[Camera], start: NDArray[np.float64], source: str) -> SilhouetteResult | None:
        """One silhouette coherence round; None (and the reason noted) when it does not give a confident answer."""
        try:
            res = refine_offsets(videos, infos, cams, start, fixed, config, progress=progress)
        except InputError as exc:  # the silhouettes do not meet in 3-D with these cameras
            reasons.append(f"{source}: silhouette coherence failed ({exc})")
            return None
        c = res.confidence[free]
        # With a wrong calibration the pair searches run to the ends of their range and disagree with the joint
        # solution; a right one has every pair within a frame of it.
        spread = max((abs(lag - int(res.lattice_frames[b] - res.lattice_frames[a])) for a, b, lag in res.pair_lags), default=0)
        ok = bool(np.isfinite(res.score) and np.isfinite(c).all() and (c >= config.warn_confidence).all() and spread <= 1)
        move = float(np.abs(res.offsets_s - start).max() * fps)
        record["rounds"].append({"source": source, "move_frames": round(move, 3), "score": res.score if np.isfinite(res.score) else None,
                                 "lattice_frames": res.lattice_frames.tolist(), "confidence": [None if not np.isfinite(x) else round(float(x), 3) for x in c],
                                 "pair_disagreement_frames": int(spread), "accepted": ok})
        logger.info("bootstrap (%s): offsets %s s, moved %.2f frames, score %.4f, confidence %s", source,
                    np.round(res.offsets_s, 5).tolist(), move, res.score, np.round(c, 2).tolist())
        if not ok:
            reasons.append(f"{source}: silhouette coherence with these cameras is not confident (confidence "
                           f"{', '.join(f'{x:.2f}' for x in c)}, need >= {config.warn_confidence:g}; pairs up to {spread} frames "
                           "from the joint offsets, need <= 1)")
            return None
        return res

    with tempfile.TemporaryDirectory(prefix="sfm_face_bootstrap_") as tmp:
        scratch = Path(tmp)
        with progress.task("sync: background SfM", total=1) as task:
            cal = calibrate_from_background(videos, views, config, scratch)
            task.advance()
        record["background"] = _cal_record(cal, names)
        if cal.cameras is not None:
            res = refine(cal.cameras, offsets_s, "background")
            if res is not None:  # the background's calibration does not depend on the offsets: one round is final
                return done(*_apply(res, offsets_s, confidence, free), True, "background", "", res)
        else:
            reasons.append(f"background: {cal.reason}")
        # Rough instants: the subject at the current offsets; the calibration improves with the offsets, so iterate.
        off, best = offsets_s.copy(), None
        for r in range(max(1, config.bootstrap_max_iterations)):
            with progress.task("sync: rig SfM at the rough instants", total=1) as task:
                cal = calibrate_from_instants(videos, infos, views, off, config, scratch / f"round{r}")
                task.advance()
            record.setdefault("rough_instants", []).append(_cal_record(cal, names))
            if cal.cameras is None:
                reasons.append(f"rough instants: {cal.reason}")
                break
            res = refine(cal.cameras, off, "rough-instants")
            if res is None:
                break
            move = float(np.abs(res.offsets_s - off).max() * fps)
            off, best = res.offsets_s.copy(), res
            if move <= config.bootstrap_tolerance_frames:
                break
    if best is None:
        registered = record["background"]["ok"] or any(c["ok"] for c in record.get("rough_instants", []))
        what = ("silhouette coherence gave no confident offsets with the bootstrapped calibration" if registered
                else "the phones could not be registered to each other")
        reason = f"{what} ({'; '.join(reasons)}): the motion offsets stand, low confidence; give --cameras, --offsets or audio"
        return done(offsets_s.copy(), confidence.copy(), False, "motion", reason, None)
    return done(*_apply(best, offsets_s, confidence, free), True, "rough-instants", "; ".join(reasons), best)


def _apply(res: SilhouetteResult, offsets_s: NDArray[np.float64], confidence: NDArray[np.float64],
           free: list[int]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    off, conf = offsets_s.copy(), confidence.copy()
    off[free] = res.offsets_s[free]
    conf[free] = res.confidence[free]
    return off, conf


def _cal_record(cal: Calibration, names: list[str]) -> dict[str, Any]:
    return {"registered": [names[k] for k in cal.registered], "num_points": cal.num_points,
            "reprojection_px": None if not np.isfinite(cal.reprojection_px) else round(cal.reprojection_px, 3),
            "ok": cal.cameras is not None, "reason": cal.reason}
