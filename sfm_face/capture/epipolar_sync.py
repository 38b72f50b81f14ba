"""Sub-frame offsets of static phones from epipolar geometry alone: no audio, no calibration (issue 17).

Two static phones see the world through one fixed epipolar geometry (a fundamental matrix F), and that needs no
sync: the room and the subject both obey it, but the subject only when the two frames show the same instant. So
(sequence-to-sequence alignment from feature trajectories, Caspi & Irani 2002):

1. **Tracks.** Per video, SIFT keypoints (Lowe 2004) at ``epipolar_ref_frames`` frames spread over the clip
   (:func:`video_keypoints`), each followed over the whole clip by pyramidal Lucas-Kanade (Bouguet 2000) forward and
   backward from its frame, kept where the forward-backward error is below ``epipolar_fb_px``: a trajectory of one
   surface point per keypoint (static room points stay put, subject points move with it). Only keypoints matched in a
   pair that can be timed are followed (:func:`shared_keypoints`, :func:`follow_keypoints`).
2. **Correspondences.** Every reference frame of phone a is matched to every reference frame of phone b by their
   SIFT descriptors (exhaustive, ratio test, mutual), before the tracking. The two frames need not show the same
   instant: a match says that two trajectories follow the same surface point, at all times, which is what the lag
   search needs.
3. **Cost per delay.** For a delay ``d = offset_b - offset_a``, phone a's frame at local time ``t`` meets phone b's
   trajectory at local time ``t - d``, interpolated linearly between its frames (sub-frame, and variable frame rates).
   One F is fitted to all those point pairs (normalised 8-point, Hartley 1997, Cauchy-reweighted); the cost is their
   mean truncated Sampson error. Only at the true delay do the subject's pairs obey the rig's one F. Every delay of the
   window on a one-frame grid (:func:`pair_curve`).
4. **Joint choice.** One pair's cost is periodic with the subject's motion: two instants a nod apart differ by a turn,
   and a turn of the subject looks to two phones like the rig turned round it, which another F fits. So the offsets of
   all phones are chosen together, as those with the least summed relative cost over every pair (:func:`joint_offsets`),
   the result and each phone's best alternative scored again with all point pairs.
5. **Sub-frame.** Per pair, the delay within a frame of the joint one, in 0.25- and 0.05-frame steps, a parabola
   through the minimum (:func:`refine_delay`); the caller solves the pair delays by robust least squares.

Confidence of a phone = (summed relative cost of its best alternative more than ``epipolar_lobe_frames`` away - the
result's) / ``epipolar_contrast``; of a pair, the lower of its phones' and of its own sharpness (its cost a few frames
either side, with all its trajectory pairs) / ``epipolar_contrast``.
No correspondences (backgrounds that share nothing) or no moving ones (a still subject): no delay, and the reason.
Measured in docs/capture_sync.md ("No audio, no calibration: epipolar delays").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.capture.config import SyncConfig
from sfm_face.capture.decode import VideoInfo, iter_frames
from sfm_face.capture.motion import sample_indices
from sfm_face.errors import InputError
from sfm_face.progress import Progress

logger = logging.getLogger(__name__)

#: Fewest point pairs (trajectory x frame) a delay's fit is made of.
MIN_POINTS = 32


@dataclass(frozen=True, kw_only=True)
class VideoTracks:
    """Trajectories of keypoints of one video."""

    frame_times: NDArray[np.float64]  # (F,) frame PTS, seconds
    points: NDArray[np.float32]  # (T, F, 2) track positions in analysis pixels, NaN where not tracked
    ref_of: NDArray[np.int64]  # (T,) which reference frame (index into ref_frames) the track was detected in
    ref_frames: NDArray[np.int64]  # (R,) the reference frame indices
    descriptors: list[NDArray[np.float32]]  # per reference frame, (T_r, 128) SIFT descriptors of its tracks
    track_ids: list[NDArray[np.int64]]  # per reference frame, (T_r,) indices of its tracks in ``points``
    scale: float  # analysis pixels per video pixel
    static: NDArray[np.bool_] | None = None  # (T,) keypoints on the still room (never followed; None: not known)


@dataclass(frozen=True, kw_only=True)
class EpipolarPair:
    """The delay of one pair of phones from epipolar geometry."""

    a: int  # index of the first video
    b: int  # index of the second video
    delay_s: float  # offset_b - offset_a, seconds
    confidence: float  # (second-best cost / best - 1) / epipolar_contrast; >= 1 confident
    cost: float  # mean truncated Sampson error at the delay, analysis px^2
    num_matches: int  # trajectory correspondences
    ratio: float  # sharpness: the lower relative excess cost a few frames either side of the delay


def _grey_frames(path: Path, config: SyncConfig) -> tuple[list[NDArray[np.uint8]], list[float]]:
    """Every frame of a video, grey, at most ``epipolar_max_size``, and its PTS (s)."""
    frames: list[NDArray[np.uint8]] = []
    times: list[float] = []
    for fr in iter_frames(path, max_size=config.epipolar_max_size, grey=True):
        frames.append(fr.image)
        times.append(fr.time_s)
    return frames, times


def video_keypoints(path: Path, info: VideoInfo, config: SyncConfig) -> VideoTracks:
    """The keypoints of one video's reference frames, not yet followed (step 1 of the module doc, first half).

    Returns:
        VideoTracks whose ``points`` hold each keypoint at its reference frame only (NaN elsewhere), except the static
        room's (``static``), which keep their place in every frame; ``points`` is (0, F, 2) when no keypoint was found.
    """
    frames, times = _grey_frames(path, config)
    nf = len(frames)
    scale = frames[0].shape[1] / max(info.width if info.rotation in (0, 180) else info.height, 1) if nf else 1.0
    refs = np.asarray(sample_indices(nf, config.epipolar_ref_frames), dtype=np.int64) if nf else np.zeros(0, np.int64)
    sift = cv2.SIFT_create(nfeatures=config.epipolar_features)
    kps: list[NDArray[np.float32]] = []
    descs: list[NDArray[np.float32]] = []
    for r in refs:
        kp, de = sift.detectAndCompute(frames[int(r)], None)
        pts = np.asarray([k.pt for k in kp], np.float32).reshape(-1, 2)
        kps.append(pts)
        descs.append(np.asarray(de if de is not None else np.zeros((0, 128)), np.float32))
    counts = [len(k) for k in kps]
    total = int(sum(counts))
    points = np.full((total, nf, 2), np.nan, np.float32)
    ref_of = np.repeat(np.arange(len(refs)), counts).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    # The room does not move: a keypoint whose neighbourhood never changes over the clip keeps its place in every frame
    # and is not tracked (the subject covers a fraction of the image, so this saves most of the tracking).
    lo = frames[0].copy() if nf else np.zeros((1, 1), np.uint8)
    hi = lo.copy()
    for fr_img in frames[1:]:  # per frame, not per pixel: no second copy of the clip
        np.minimum(lo, fr_img, out=lo)
        np.maximum(hi, fr_img, out=hi)
    k = 2 * config.epipolar_static_radius_px + 1
    moving_px = cv2.dilate(((hi - lo) > config.epipolar_static_grey).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    static = np.zeros(total, bool)
    for r, pts in enumerate(kps):
        sl = slice(int(starts[r]), int(starts[r + 1]))
        points[sl, int(refs[r])] = pts
        ij = np.clip(np.round(pts).astype(np.int64), 0, [moving_px.shape[1] - 1, moving_px.shape[0] - 1])
        static[sl] = ~moving_px[ij[:, 1], ij[:, 0]]
    # A static keypoint keeps its place in every frame. Note: this reads frame ``ref_of`` (0, 1, 2), not the reference
    # frame ``refs[ref_of]``, so only the first reference frame's static keypoints keep a place; the others' are NaN and
    # count for nothing (the fits hold fewer room points than the 1/3 of step 3). Every measurement of
    # docs/capture_sync.md was made so; reading ``refs[ref_of]`` (the room's keypoints of every reference frame) was
    # measured worse: head seed 1, 3 phones, phone2-phone3 confidence 25.5 -> 0 (more of the room's wrong matches).
    points[static] = points[static, ref_of[static]][:, None, :] if static.any() else points[static]
    ids = [np.arange(int(starts[r]), int(starts[r + 1]), dtype=np.int64) for r in range(len(refs))]
    return VideoTracks(frame_times=np.asarray(times, np.float64), points=points, ref_of=ref_of, ref_frames=refs,
                       descriptors=descs, track_ids=ids, scale=scale, static=static)


def follow_keypoints(path: Path, keypoints: VideoTracks, wanted: NDArray[np.bool_], config: SyncConfig) -> VideoTracks:
    """The ``wanted`` (T,) keypoints of :func:`video_keypoints` followed over the whole clip (step 1, second half): pyramidal
    Lucas-Kanade forward and backward from each one's reference frame, a step kept while its forward-backward error is
    below ``epipolar_fb_px``. Each keypoint is followed on its own, so a trajectory does not depend on which others are
    followed; keypoints matched to no other phone are not followed (measured on the synthetic sweep: 1270-2000 of the
    3430-3780 moving keypoints of a 960x540 phone are matched), and a phone with none wanted is not decoded again.

    Returns:
        VideoTracks; the trajectories not wanted stay at their reference frame only (the static room everywhere).
    """
    move = wanted & ~keypoints.static if keypoints.static is not None else wanted.copy()
    if not move.any():
        return keypoints
    frames, _ = _grey_frames(path, config)
    nf = len(frames)
    if nf != len(keypoints.frame_times):
        raise InputError(f"{path}: decoded {nf} frames, {len(keypoints.frame_times)} the first time: the file changed while it was "
                         "read; copy the videos off the phone before syncing")
    points = keypoints.points.copy()
    refs, ref_of = keypoints.ref_frames, keypoints.ref_of
    lk = {"winSize": (21, 21), "maxLevel": 3, "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    # One sweep each way: a track starts at its reference frame and is followed until it fails the forward-backward test.
    for direction in (1, -1):
        order = range(nf) if direction == 1 else range(nf - 1, -1, -1)
        for i in order:
            j = i + direction
            if j < 0 or j >= nf:
                continue
            # Forward from the reference frame on, backward from it down.
            side = refs[ref_of] <= i if direction == 1 else refs[ref_of] >= i
            act = np.flatnonzero(np.isfinite(points[:, i, 0]) & side & np.isnan(points[:, j, 0]) & move)
            if act.size == 0:
                continue
            p0 = points[act, i].reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(frames[i], frames[j], p0, None, **lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(frames[j], frames[i], p1, None, **lk)
            fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < config.epipolar_fb_px)
            points[act[ok], j] = p1.reshape(-1, 2)[ok]
    return replace(keypoints, points=points)


def video_tracks(path: Path, info: VideoInfo, config: SyncConfig) -> VideoTracks:
    """Keypoint trajectories of one video, every keypoint followed (step 1 of the module doc).

    Args:
        path: Video file.
        info: Its probe.
        config: ``epipolar_max_size``, ``epipolar_ref_frames``, ``epipolar_features``, ``epipolar_fb_px``.

    Returns:
        VideoTracks; ``points`` is (0, F, 2) when no keypoint was found.
    """
    kp = video_keypoints(path, info, config)
    return follow_keypoints(path, kp, np.ones(len(kp.points), bool), config)


def match_tracks(ta: VideoTracks, tb: VideoTracks, config: SyncConfig) -> NDArray[np.int64]:
    """Trajectory correspondences of two videos: (M, 2) indices (track of a, track of b), from every reference frame of
    a matched to every reference frame of b (SIFT, exhaustive L2 matching, Lowe's ratio ``epipolar_ratio``, mutual),
    deduplicated. Exhaustive, not FLANN: OpenCV's randomised kd-trees gave 2461 or 2464 matches for the same two frames
    from one call to the next (same input, same output)."""
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs: list[NDArray[np.int64]] = []
    for ra, da in enumerate(ta.descriptors):
        for rb, db in enumerate(tb.descriptors):
            if len(da) < 2 or len(db) < 2:
                continue
            fw = _best_two(matcher.knnMatch(da, db, k=2))
            bw = _best_two(matcher.knnMatch(db, da, k=2))
            ok = (fw[:, 2] < config.epipolar_ratio * fw[:, 3]) & (bw[fw[:, 1].astype(np.int64), 1] == fw[:, 0])
            sel = fw[ok, :2].astype(np.int64)
            if len(sel):
                pairs.append(np.stack([ta.track_ids[ra][sel[:, 0]], tb.track_ids[rb][sel[:, 1]]], axis=1))
    if not pairs:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(pairs), axis=0)


def _best_two(knn: Any) -> NDArray[np.float64]:
    """(Q, 4) query index, best train index, best and second distances of OpenCV's k=2 matches (inf when missing)."""
    out = np.full((len(knn), 4), np.inf)
    out[:, 0] = np.arange(len(knn))
    out[:, 1] = -1
    for q, m in enumerate(knn):
        if len(m) >= 1:
            out[q, 1], out[q, 2] = m[0].trainIdx, m[0].distance
        if len(m) >= 2:
            out[q, 3] = m[1].distance
    return out


def _interp_tracks(points: NDArray[np.float32], times: NDArray[np.float64], query: NDArray[np.float64]) -> NDArray[np.float64]:
    """(T, Q, 2) positions of (T, F, 2) tracks at local times ``query`` (Q,), linear between frames, NaN outside."""
    j = np.clip(np.searchsorted(times, query) - 1, 0, len(times) - 2)
    w = ((query - times[j]) / np.maximum(times[j + 1] - times[j], 1e-9))[None, :, None]
    out = (1.0 - w) * points[:, j] + w * points[:, j + 1]
    out[:, (query < times[0]) | (query > times[-1])] = np.nan
    return out


def _normalise(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Hartley's isotropic normalisation of (P, 2) points: (P, 3) homogeneous points and the (3, 3) transform."""
    c = x.mean(axis=0)
    s = np.sqrt(2.0) / max(float(np.sqrt(((x - c) ** 2).sum(axis=1)).mean()), 1e-9)
    t = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])
    h = np.column_stack([x, np.ones(len(x))]) @ t.T
    return h, t


def sampson(f: NDArray[np.float64], xa: NDArray[np.float64], xb: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P,) squared Sampson distances of (P, 2) point pairs to ``x_b^T F x_a = 0`` (Hartley & Zisserman eq. 11.9)."""
    ha = np.column_stack([xa, np.ones(len(xa))])
    hb = np.column_stack([xb, np.ones(len(xb))])
    fa = ha @ f.T  # (P, 3) F x_a
    fb = hb @ f  # (P, 3) F^T x_b
    num = np.einsum("ij,ij->i", hb, fa) ** 2
    return num / np.maximum(fa[:, 0] ** 2 + fa[:, 1] ** 2 + fb[:, 0] ** 2 + fb[:, 1] ** 2, 1e-12)


def fit_fundamental(xa: NDArray[np.float64], xb: NDArray[np.float64], *, iterations: int, scale_px: float,
                    prior: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """F (3, 3) of (P, 2) point pairs by the normalised 8-point method, Cauchy-reweighted on the Sampson error
    (times ``prior``, (P,), when given).

    Returns:
        F and the (P,) squared Sampson distances under it.
    """
    ha, ta = _normalise(xa)
    hb, tb = _normalise(xb)
    rows = (hb[:, :, None] * ha[:, None, :]).reshape(len(xa), 9)  # x_b^T F x_a = rows . vec(F)
    base = np.ones(len(xa)) if prior is None else prior
    w = base.copy()
    f = np.eye(3)
    d2 = np.zeros(len(xa))
    for _ in range(max(1, iterations)):
        m = (rows * w[:, None]).T @ rows
        _, vec = np.linalg.eigh(m)
        fn = vec[:, 0].reshape(3, 3)
        u, s, vt = np.linalg.svd(fn)
        fn = u @ np.diag([s[0], s[1], 0.0]) @ vt
        f = tb.T @ fn @ ta
        d2 = sampson(f, xa, xb)
        w = base / (1.0 + d2 / scale_px**2)
    return f, d2


def _lag_cost(ta: VideoTracks, tb: VideoTracks, pa: NDArray[np.float32], pb: NDArray[np.float32], frames_a: NDArray[np.int64],
              delay_s: float, config: SyncConfig, min_points: int) -> float:
    """Mean truncated squared Sampson error of a's frames against b's tracks at ``t - delay_s`` under the F refitted
    there; NaN when fewer than ``min_points`` point pairs."""
    xa = pa[:, frames_a].astype(np.float64)  # (M, Fa, 2)
    xb = _interp_tracks(pb, tb.frame_times, ta.frame_times[frames_a] - delay_s)  # (M, Fa, 2)
    ok = np.isfinite(xa[..., 0]) & np.isfinite(xb[..., 0])
    if int(ok.sum()) < min_points:
        return float("nan")
    cap = config.epipolar_truncate_px**2
    _, d2 = fit_fundamental(xa[ok], xb[ok], iterations=config.epipolar_irls, scale_px=config.epipolar_scale_px)
    return float(np.minimum(d2, cap).mean())


@dataclass(frozen=True, kw_only=True)
class PairCurve:
    """The epipolar cost of one pair of phones at every delay of its window, on a one-frame grid."""

    a: int  # index of the first video
    b: int  # index of the second video
    delays_s: NDArray[np.float64]  # (D,) delays offset_b - offset_a, one frame apart
    cost: NDArray[np.float64]  # (D,) mean truncated squared Sampson error there (NaN: too few point pairs)
    num_matches: int  # moving trajectory correspondences
    points_a: NDArray[np.float32]  # (M, F_a, 2) the trajectory pairs kept, phone a's side
    points_b: NDArray[np.float32]  # (M, F_b, 2) phone b's side
    frame_s: float  # phone b's frame interval

    def excess(self, delays_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Relative cost above the pair's best, ``cost / min(cost) - 1``, at any delays (linear between grid points;
        outside the window, or where the cost is NaN, the pair's largest excess)."""
        c = self.cost / float(np.nanmin(self.cost)) - 1.0
        worst = float(np.nanmax(c))
        c = np.where(np.isfinite(c), c, worst)
        out = np.interp(delays_s, self.delays_s, c)
        return np.where((delays_s < self.delays_s[0] - 1e-9) | (delays_s > self.delays_s[-1] + 1e-9), worst, out)


def pair_curve(a: int, b: int, ta: VideoTracks, tb: VideoTracks, lo_s: float, hi_s: float, config: SyncConfig,
               matches: NDArray[np.int64] | None = None) -> PairCurve | str:
    """The epipolar cost of phones a and b at every delay in [lo_s, hi_s], one frame apart (steps 2-3 of the module
    doc), or why there is none (too few shared or moving trajectories). ``matches``: their :func:`match_tracks`, when
    already made."""
    m = match_tracks(ta, tb, config) if matches is None else matches
    if hi_s <= lo_s:
        return "the clips are too short to share half their length at any delay"
    if len(m) < config.epipolar_min_matches:
        return f"{len(m)} trajectories matched between the two views (< {config.epipolar_min_matches}): they share too little"
    pa, pb = ta.points[m[:, 0]], tb.points[m[:, 1]]
    # The moving trajectories carry the delay, the static ones (the room) hold F: spread choices of each.
    move = np.minimum(_travel(pa), _travel(pb))
    moving, still = np.flatnonzero(move > config.epipolar_moving_px), np.flatnonzero(move < 0.5 * config.epipolar_moving_px)
    if len(moving) < config.epipolar_min_matches:
        return (f"{len(moving)} of the {len(m)} matched trajectories move (< {config.epipolar_min_matches}): the subject does "
                "not move enough to time")
    n_still = config.epipolar_max_matches // 3
    keep = np.concatenate([_spread(moving, config.epipolar_max_matches - min(n_still, len(still))), _spread(still, n_still)])
    pa, pb = pa[keep], pb[keep]
    frames_a = np.arange(0, len(ta.frame_times), max(1, config.epipolar_frame_step))
    dt = float(np.median(np.diff(tb.frame_times))) if len(tb.frame_times) > 1 else 1.0 / 30.0
    # Every delay on a frame, with a quarter of the point pairs (the fine search uses all).
    sub = slice(None, None, max(1, config.epipolar_coarse_step))
    coarse = np.arange(lo_s, hi_s + 1e-12, dt)
    cost = np.array([_lag_cost(ta, tb, pa[sub], pb[sub], frames_a, d, config, MIN_POINTS) for d in coarse])
    if not np.isfinite(cost).any():
        return "too few point pairs at every delay"
    return PairCurve(a=a, b=b, delays_s=coarse, cost=cost, num_matches=int(len(moving)), points_a=pa, points_b=pb, frame_s=dt)


def refine_delay(curve: PairCurve, ta: VideoTracks, tb: VideoTracks, start_s: float, config: SyncConfig) -> tuple[float, float]:
    """Sub-frame delay of a pair near ``start_s`` (within a frame): the trajectory pairs that do not follow the F fitted
    there are dropped, then a quarter frame and 0.05 frame steps with all the others, a parabola through the minimum.

    Returns:
        The delay (s) and its cost.
    """
    dt = curve.frame_s
    pa, pb = curve.points_a, curve.points_b
    frames_a = np.arange(0, len(ta.frame_times), max(1, config.epipolar_frame_step))
    # Trajectory pairs that do not follow F there (wrong matches, drifting tracks) add noise to every delay.
    inl = _inliers(ta, tb, pa, pb, frames_a, start_s, config)
    if int(inl.sum()) >= config.epipolar_min_matches:
        pa, pb = pa[inl], pb[inl]
    centre = start_s
    for step, half in ((0.25, 1.0), (0.05, 0.25)):
        fine = centre + np.arange(-half, half + 1e-9, step) * dt
        fcost = np.array([_lag_cost(ta, tb, pa, pb, frames_a, d, config, MIN_POINTS) for d in fine])
        if not np.isfinite(fcost).any():
            return start_s, float("nan")
        j = int(np.nanargmin(fcost))
        centre = float(fine[j])
    delay = centre
    if 0 < j < len(fine) - 1 and np.isfinite(fcost[j - 1 : j + 2]).all():
        y0, y1, y2 = fcost[j - 1 : j + 2]
        den = y0 - 2.0 * y1 + y2
        if den > 0:
            delay += float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5)) * 0.05 * dt
    return delay, float(fcost[j])


def joint_offsets(n: int, curves: list[PairCurve], grid_s: float, windows: list[tuple[float, float]],
                  beam: int, lobe: float) -> tuple[NDArray[np.float64], NDArray[np.float64], list[NDArray[np.float64] | None]]:
    """Offsets of all phones (phone 0 at 0) on a ``grid_s`` grid that minimise the summed excess cost of every pair.

    A pair's own best delay can be wrong by a period of the subject's motion (a nod every 2 s: two instants 2 s apart
    differ by a turn, which looks like another rig); the other pairs then disagree, so the delays are chosen together.
    Beam search over phones 1..n-1 (exact while the candidates of all but the last phone fit in ``beam``).

    Args:
        n: Phones.
        curves: Pair cost curves (any subset of the pairs).
        grid_s: Grid step (a frame).
        windows: Per phone k the (lo, hi) of offset_k - offset_0 searched.
        beam: Partial solutions kept per step.
        lobe: Grid steps within which another offset counts as the same solution (for the ratios).

    Returns:
        (n,) offsets (NaN for a phone no curve reaches) and (n,) margins: how much the lowest total with that phone's
        offset more than ``lobe`` grid steps from the result exceeds the result's (inf for phone 0 and where there is
        no such offset, 0 for a phone no curve reaches), and per phone that best alternative (n,) (None: none).
    """
    by_pair = {(c.a, c.b): c for c in curves}
    cands = [np.zeros(1)] + [np.arange(lo, hi + 1e-12, grid_s) for lo, hi in windows[1:]]
    sols = np.zeros((1, 1))  # (S, k) offsets of phones 0..k-1
    tot = np.zeros(1)
    for k in range(1, n):
        c = cands[k]
        s_new = np.concatenate([np.repeat(sols, len(c), axis=0), np.tile(c, len(sols))[:, None]], axis=1)
        t_new = np.repeat(tot, len(c))
        for j in range(k):
            cv = by_pair.get((j, k))
            if cv is not None:
                t_new = t_new + cv.excess(s_new[:, k] - s_new[:, j])
        if k < n - 1 and len(t_new) > beam:
            idx = np.argsort(t_new, kind="stable")[:beam]
            s_new, t_new = s_new[idx], t_new[idx]
        sols, tot = s_new, t_new
    best = int(np.argmin(tot))
    off = sols[best].copy()
    margin = np.full(n, np.inf)
    alts: list[NDArray[np.float64] | None] = [None] * n
    for k in range(1, n):
        far = np.flatnonzero(np.abs(sols[:, k] - off[k]) > lobe * grid_s + 1e-9)
        if len(far):
            i = int(far[np.argmin(tot[far])])
            margin[k], alts[k] = float(tot[i] - tot[best]), sols[i].copy()
        if not any(k in (c.a, c.b) for c in curves):
            off[k], margin[k] = np.nan, 0.0
    return off, margin, alts


def _sharpness(curve: PairCurve, ta: VideoTracks, tb: VideoTracks, delay_s: float, config: SyncConfig) -> float:
    """Relative excess cost ``min(cost(d - L), cost(d + L)) / cost(d) - 1`` of a pair at ``epipolar_lobe_frames`` (L)
    either side of its delay d, with all its trajectory pairs (a side outside the window does not count; 0 when no
    side or no cost can be scored)."""
    frames_a = np.arange(0, len(ta.frame_times), max(1, config.epipolar_frame_step))
    lobe = config.epipolar_lobe_frames * curve.frame_s
    cost = np.array([_lag_cost(ta, tb, curve.points_a, curve.points_b, frames_a, d, config, MIN_POINTS)
                     if curve.delays_s[0] - 1e-9 <= d <= curve.delays_s[-1] + 1e-9 else np.nan
                     for d in (delay_s - lobe, delay_s, delay_s + lobe)])
    side = cost[[0, 2]][np.isfinite(cost[[0, 2]])]
    if not (np.isfinite(cost[1]) and cost[1] > 0 and len(side)):
        return 0.0
    return float(side.min() / cost[1] - 1.0)


def _inliers(ta: VideoTracks, tb: VideoTracks, pa: NDArray[np.float32], pb: NDArray[np.float32], frames_a: NDArray[np.int64],
             delay_s: float, config: SyncConfig) -> NDArray[np.bool_]:
    """(M,) trajectory pairs whose median Sampson error under the F fitted at ``delay_s`` is below ``epipolar_scale_px``."""
    xa = pa[:, frames_a].astype(np.float64)
    xb = _interp_tracks(pb, tb.frame_times, ta.frame_times[frames_a] - delay_s)
    ok = np.isfinite(xa[..., 0]) & np.isfinite(xb[..., 0])
    if int(ok.sum()) < 8:
        return np.ones(len(pa), bool)
    f, _ = fit_fundamental(xa[ok], xb[ok], iterations=config.epipolar_irls, scale_px=config.epipolar_scale_px)
    d2 = np.full(ok.shape, np.nan)
    d2[ok] = sampson(f, xa[ok], xb[ok])
    with np.errstate(all="ignore"):
        med = np.nanmedian(np.where(ok.any(axis=1, keepdims=True), d2, 0.0), axis=1)
    return ok.any(axis=1) & (med < config.epipolar_scale_px**2)


def _travel(points: NDArray[np.float32]) -> NDArray[np.float64]:
    """(T,) farthest distance of each (T, F, 2) trajectory from its median position (0 for a static point)."""
    ok = np.isfinite(points[..., 0])
    first = np.where(ok.any(axis=1), ok.argmax(axis=1), 0)
    d = np.linalg.norm(points - points[np.arange(len(points)), first][:, None, :], axis=2)  # from its first position
    return np.where(np.isfinite(d).any(axis=1), np.nanmax(np.where(np.isfinite(d), d, -1.0), axis=1), 0.0)


def _spread(idx: NDArray[np.int64], count: int) -> NDArray[np.int64]:
    """At most ``count`` of ``idx``, evenly spaced (deterministic)."""
    if len(idx) <= count:
        return idx
    return idx[np.linspace(0, len(idx) - 1, max(count, 0)).round().astype(np.int64)]


def lag_window(span_a: tuple[float, float], span_b: tuple[float, float], config: SyncConfig) -> tuple[float, float]:
    """Delays (offset_b - offset_a) of two clips spanning ``span_a`` and ``span_b`` (local start, end, s) that leave
    ``silhouette_min_overlap`` of the shorter clip (and ``min_overlap_s``) in common, within ``max_offset_s`` when set:
    over a short overlap a few frames fit any F."""
    m = max(config.min_overlap_s, config.silhouette_min_overlap * min(span_a[1] - span_a[0], span_b[1] - span_b[0]))
    lo, hi = span_a[0] - span_b[1] + m, span_a[1] - span_b[0] - m
    if config.max_offset_s > 0:
        lo, hi = max(lo, -config.max_offset_s), min(hi, config.max_offset_s)
    return lo, hi


def measure_offsets(videos: list[Path], infos: list[VideoInfo], phones: list[int], config: SyncConfig,
                    *, progress: Progress | None = None) -> tuple[list[EpipolarPair], dict[tuple[int, int], str]]:
    """Epipolar delays of every pair of ``phones`` (phone indices, the first the reference), chosen jointly.

    Args:
        videos: The N videos.
        infos: Their probes.
        phones: Indices of the phones to time (at least 2).
        config: ``epipolar_*`` options.
        progress: Optional progress reporting.

    Returns:
        See :func:`offsets_from_tracks` (pairs indexed by video).
    """
    progress = progress or Progress()
    with progress.task("sync: keypoints", total=len(phones)) as task:
        keypoints = []
        for k in phones:
            keypoints.append(video_keypoints(videos[k], infos[k], config))
            task.advance()
    # Match first, then follow only the keypoints that a pair can use: a pair whose matches off the still room are too
    # few is given up before any tracking (small or far-apart views, phones in different rooms, a still subject).
    matches, early, wanted = shared_keypoints(keypoints, config)
    tracks: list[VideoTracks] = []
    with progress.task("sync: trajectories", total=len(phones)) as task:
        for i, k in enumerate(phones):
            tracks.append(follow_keypoints(videos[k], keypoints[i], wanted[i], config))
            task.advance()
    spans = [(i.start_s, i.end_s) for i in (infos[k] for k in phones)]
    with progress.task("sync: epipolar costs", total=1) as task:
        pairs, reasons = offsets_from_tracks(tracks, spans, config, matches=matches, skip=early)
        task.advance()
    out = [EpipolarPair(a=phones[p.a], b=phones[p.b], delay_s=p.delay_s, confidence=p.confidence, cost=p.cost,
                        num_matches=p.num_matches, ratio=p.ratio) for p in pairs]
    return out, {(phones[a], phones[b]): r for (a, b), r in reasons.items()}


def shared_keypoints(keypoints: list[VideoTracks], config: SyncConfig) -> tuple[
        dict[tuple[int, int], NDArray[np.int64]], dict[tuple[int, int], str], list[NDArray[np.bool_]]]:
    """Every pair's keypoint matches (:func:`match_tracks`), before any tracking; the pairs that cannot reach
    ``epipolar_min_matches`` moving matches, with why; per phone the (T,) keypoints that the other pairs need followed
    (matched in a pair that can be timed)."""
    n = len(keypoints)
    matches: dict[tuple[int, int], NDArray[np.int64]] = {}
    early: dict[tuple[int, int], str] = {}
    wanted = [np.zeros(len(t.points), bool) for t in keypoints]
    lim = config.epipolar_min_matches
    for a in range(n):
        for b in range(a + 1, n):
            m = match_tracks(keypoints[a], keypoints[b], config)
            matches[(a, b)] = m
            sa, sb = (np.zeros(len(t.points), bool) if t.static is None else t.static for t in (keypoints[a], keypoints[b]))
            off_room = ~sa[m[:, 0]] & ~sb[m[:, 1]]
            if len(m) < lim:
                early[(a, b)] = f"{len(m)} trajectories matched between the two views (< {lim}): they share too little"
            elif int(off_room.sum()) < lim:
                early[(a, b)] = (f"at most {int(off_room.sum())} of the {len(m)} matched trajectories move (< {lim}): the subject "
                                 "does not move enough to time")
            else:  # every match: one with the still room on one side holds F as a still pair, so it is followed too
                wanted[a][m[:, 0]] = True
                wanted[b][m[:, 1]] = True
    return matches, early, wanted


def offsets_from_tracks(tracks: list[VideoTracks], spans: list[tuple[float, float]], config: SyncConfig, *,
                        matches: dict[tuple[int, int], NDArray[np.int64]] | None = None,
                        skip: dict[tuple[int, int], str] | None = None) -> tuple[list[EpipolarPair], dict[tuple[int, int], str]]:
    """Epipolar delays of every pair of phones from their trajectories, chosen jointly (steps 2-4 of the module doc).

    Args:
        tracks: Per phone its trajectories (phone 0 the reference).
        spans: Per phone its clip's (start, end), local seconds.
        config: ``epipolar_*`` options.
        matches: Per pair (a < b) its :func:`match_tracks`, when already made.
        skip: Pairs already given up (:func:`shared_keypoints`), with why.

    Returns:
        The pairs' sub-frame delays (confidence: the lower of its two phones' joint confidence and its own sharpness
        / ``epipolar_contrast``) and, for every pair without a cost curve, why.
    """
    n = len(tracks)
    curves: list[PairCurve] = []
    reasons: dict[tuple[int, int], str] = {}
    for a in range(n):
        for b in range(a + 1, n):
            lo, hi = lag_window(spans[a], spans[b], config)
            r = (skip or {}).get((a, b)) or pair_curve(a, b, tracks[a], tracks[b], lo, hi, config, (matches or {}).get((a, b)))
            if isinstance(r, str):
                logger.info("epipolar %d-%d: %s", a, b, r)
                reasons[(a, b)] = r
            else:
                curves.append(r)
    if not curves:
        return [], reasons
    grid = min(c.frame_s for c in curves)
    windows = [lag_window(spans[0], spans[k], config) for k in range(n)]
    off, margin, alts = joint_offsets(n, curves, grid, windows, config.epipolar_beam, config.epipolar_lobe_frames)
    # The coarse costs use a quarter of the point pairs; the result and every phone's best alternative are scored again
    # with all of them (the alternative a period of the motion away can be within the coarse noise).
    cands = [off] + [v for v in alts if v is not None]
    step = max(1, config.epipolar_frame_step)
    full = np.array([[_lag_cost(tracks[c.a], tracks[c.b], c.points_a, c.points_b, np.arange(0, len(tracks[c.a].frame_times), step),
                                float(v[c.b] - v[c.a]), config, MIN_POINTS) for c in curves] for v in cands])  # (V, P)
    full = np.where(np.isfinite(full), full, np.nanmax(full))
    rel = (full / full.min(axis=0, keepdims=True) - 1.0).sum(axis=1)  # (V,)
    win = int(np.argmin(rel))
    if win:
        logger.info("epipolar: all point pairs prefer %s to %s", np.round(cands[win], 4).tolist(), np.round(off, 4).tolist())
        off = cands[win].copy()
    for k in range(1, n):
        others = [i for i, v in enumerate(cands) if abs(v[k] - off[k]) > config.epipolar_lobe_frames * grid + 1e-9]
        if others and np.isfinite(margin[k]):
            margin[k] = float(min(rel[i] for i in others) - rel[win])
    joint = margin / config.epipolar_contrast
    out: list[EpipolarPair] = []
    for c in curves:
        if not (np.isfinite(off[c.a]) and np.isfinite(off[c.b])):
            continue
        delay, cost = refine_delay(c, tracks[c.a], tracks[c.b], float(off[c.b] - off[c.a]), config)
        # The pair's own sharpness: how much worse its cost is a few frames either side (wide baselines share few
        # moving trajectories and have flat costs; they must not pull the sharp pairs). Scored with all its point pairs:
        # on the coarse curve's quarter of them it moved by 0.2-0.9 (1.6-10 in confidence) on the synthetic sweep, which
        # made pairs marginal or a wrong one confident (docs/capture_sync.md).
        sharp = _sharpness(c, tracks[c.a], tracks[c.b], delay, config)
        pc = float(min(sharp / config.epipolar_contrast, joint[c.a], joint[c.b]))
        logger.info("epipolar %d-%d: %d moving matches, delay %.5f s, cost %.4f, sharpness %.3f, joint margins %.3f %.3f: "
                    "confidence %.2f", c.a, c.b, c.num_matches, delay, cost, sharp, margin[c.a], margin[c.b], pc)
        out.append(EpipolarPair(a=c.a, b=c.b, delay_s=delay, confidence=max(pc, 1e-4), cost=cost, num_matches=c.num_matches,
                                ratio=sharp))
    return out, reasons
