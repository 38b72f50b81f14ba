"""Stage `sync`: time offsets of hand-started phone videos, from their audio or their motion.

Convention (as in :mod:`sfm_face.synthetic.video`): ``world_time = offset_k + local_time_k``,
where ``local_time_k`` is the PTS in seconds of a frame (or audio sample) of video k on its own
container clock, and the world clock is the first video's clock (``offset_1 = 0``). A positive
offset means the video started *later* than the first one.

Audio: GCC-PHAT (Knapp & Carter 1976) of every pair, peak refined by a parabola (sub-sample,
i.e. ~10 us at 48 kHz), confidence = peak-to-sidelobe ratio. Visual fallback: light switches
(a torch, a flash, a room light) seen by both videos, timed to a fraction of a frame from the
partly exposed frame (:func:`sfm_face.capture.signals.light_events`); else optical-flow
speed of a grid of cells of downscaled grey frames (the moving cells), resampled from each
video's own timestamps onto a fine common grid; every cell of one video is correlated with
every cell of the other and the best-agreeing cell pairs pick the lag (Fisher z over the
overlap, so short overlaps do not win).
All pairs enter one weighted least-squares solve with Cauchy reweighting
(:func:`sfm_face.capture.signals.solve_offsets`). Without a calibration, by default (``epipolar``), the motion pairs
are timed again by the epipolar geometry of keypoint trajectories (:mod:`sfm_face.capture.epipolar_sync`). Motion offsets
are then refined by silhouette coherence, with the calibration given (``cameras``) or, opt-in (``bootstrap``), one
bootstrapped from the videos (:mod:`sfm_face.capture.bootstrap`).
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.signal import resample_poly

from sfm_face.capture import epipolar_sync
from sfm_face.capture.bootstrap import BootstrapResult, bootstrap_offsets
from sfm_face.capture.config import SyncConfig, SyncMethod
from sfm_face.capture.decode import VideoInfo, iter_frames, probe, read_audio
from sfm_face.capture.signals import (
    LightEvent,
    Peak,
    aggregate_peak,
    gcc_phat_two_stage,
    light_events,
    masked_ncc_multi,
    match_light_events,
    solve_offsets,
)
from sfm_face.capture.silhouette_sync import (
    SilhouetteResult,
    read_rig_cameras,
    refine_offsets,
)
from sfm_face.config import config_to_dict
from sfm_face.errors import ConfigError, InputError
from sfm_face.geometry.camera import Camera
from sfm_face.progress import Progress
from sfm_face.workspace import FORMAT_VERSION, StageResult, Workspace

logger = logging.getLogger(__name__)

STAGE = "sync"
CONVENTION = "world_time = offset_s + local_time (local = PTS seconds of the video's own clock); offset of phone1 = 0"


@dataclass(frozen=True, kw_only=True)
class PairResult:
    """The delay measured between two videos."""

    a: int  # index of the first video
    b: int  # index of the second video
    method: str  # "audio", "flash" (light switches), "epipolar" (keypoint trajectories) or "visual" (motion)
    delay_s: float  # local_a(event) - local_b(event) = offset_b - offset_a, seconds
    confidence: float  # normalised: >= 1 is a confident match (PSR / audio_min_psr; flash: events matched; visual: (z ratio - 1) / (visual_min_ratio - 1))
    psr: float  # peak-to-sidelobe ratio of the correlation
    peak: float  # correlation value at the peak


def phone_names(n: int) -> list[str]:
    """``phone1`` .. ``phoneN``: the rig folder names of the videos, in the order given."""
    return [Workspace.phone_name(k) for k in range(n)]


def probe_videos(videos: list[Path], config: SyncConfig) -> list[VideoInfo]:
    """Probe every video and check that they can be used together.

    Raises:
        InputError: fewer than one video, an unreadable one, or frame rates too far apart.
    """
    if not videos:
        raise InputError("no videos given; pass two or more phone videos (VIDEO...)")
    infos = [probe(v) for v in videos]
    lo = min(infos, key=lambda i: i.fps)
    hi = max(infos, key=lambda i: i.fps)
    if lo.fps <= 0 or hi.fps / lo.fps > config.max_fps_ratio:
        raise InputError(
            f"{hi.path}: {hi.fps:.1f} fps against {lo.fps:.1f} fps in {lo.path} (more than "
            f"{config.max_fps_ratio:g}x apart); record at similar frame rates or re-encode, e.g. ffmpeg -i IN -r 30 OUT"
        )
    return infos


def _lag_window(ia: VideoInfo, ib: VideoInfo, config: SyncConfig) -> tuple[float, float]:
    """Delays (offset_b - offset_a) that leave ``min_overlap_s`` of common time."""
    m = config.min_overlap_s
    lo = ia.start_s - ib.end_s + m
    hi = ia.end_s - ib.start_s - m
    if config.max_offset_s > 0:
        lo, hi = max(lo, -config.max_offset_s), min(hi, config.max_offset_s)
    return lo, hi


def _audio_pair(
    a: int, b: int, tracks: list[tuple[NDArray[np.float32], int, float] | None], infos: list[VideoInfo], config: SyncConfig
) -> PairResult | None:
    ta, tb = tracks[a], tracks[b]
    if ta is None or tb is None:
        return None
    xa, rate, sa = ta
    xb, _, sb = tb
    lo, hi = _lag_window(infos[a], infos[b], config)
    if hi < lo:
        return None
    # delay = (sa - sb) + lag / rate
    lmin = int(math.floor((lo - (sa - sb)) * rate))
    lmax = int(math.ceil((hi - (sa - sb)) * rate))
    # A 1 kHz whitened-envelope search over the whole window, then full rate around its peak:
    # memory does not follow the tracks' length (docs/capture_sync.md, "Audio sync memory").
    pk: Peak = gcc_phat_two_stage(xa, xb, min_lag=lmin, max_lag=lmax, lobe_s=config.audio_lobe_s, band=config.audio_band_hz, rate=rate,
                                  envelope_rate=config.audio_envelope_hz, segment=config.audio_fine_segment)
    delay = (sa - sb) + pk.lag / rate
    return PairResult(a=a, b=b, method="audio", delay_s=delay, confidence=pk.psr / config.audio_min_psr, psr=pk.psr, peak=pk.value)


@dataclass(frozen=True, kw_only=True)
class VisualSignals:
    """What the visual sync reads from one video, in one decoding pass."""

    times: NDArray[np.float64]  # (F-1,) midpoints of consecutive frame PTS, seconds
    speeds: NDArray[np.float64]  # (F-1, C) optical-flow speed of the C most moving cells, px/s
    frame_times: NDArray[np.float64]  # (F,) frame PTS, seconds
    thumbs: NDArray[np.float32]  # (F, h, w) grey frames pooled to ~thumb_size px (light events)


def visual_signals(path: Path, max_size: int, grid: int, cells: int, thumb_size: int = 32) -> VisualSignals:
    """Optical-flow speed per image cell (the moving parts) and small frames (light events).

    Dense Farneback flow (2003) between consecutive blurred grey frames, divided by their PTS
    interval (a speed in px/s, comparable across variable frame rates), its magnitude averaged
    over each cell of a ``grid`` x ``grid`` partition; the ``cells`` cells with the highest mean
    speed (on the subject) are kept. Speed, unlike the signed flow, does not flip between a
    front and a back view, and unlike the frame difference it does not depend on the texture.

    Args:
        path: Video file.
        max_size: Longest side of the grey frames.
        grid: Cells per side.
        cells: Cells kept.
        thumb_size: Longest side of the pooled frames kept for :func:`signals.light_events`.

    Returns:
        VisualSignals (empty arrays for a video without frames).
    """
    times: list[float] = []
    speeds: list[NDArray[np.float64]] = []
    frame_times: list[float] = []
    thumbs: list[NDArray[np.float32]] = []
    prev: NDArray[np.uint8] | None = None
    t_prev = 0.0
    for fr in iter_frames(path, max_size=max_size, grey=True):
        h0, w0 = fr.image.shape
        pool = max(1, max(h0, w0) // max(thumb_size, 1))
        hp, wp = h0 // pool, w0 // pool
        thumbs.append(fr.image[: hp * pool, : wp * pool].reshape(hp, pool, wp, pool).mean(axis=(1, 3), dtype=np.float32))
        frame_times.append(fr.time_s)
        cur = cv2.GaussianBlur(fr.image, (0, 0), 1.0)
        if prev is not None and prev.shape == cur.shape and fr.time_s > t_prev:
            flow = cv2.calcOpticalFlowFarneback(prev, cur, None, 0.5, 3, 9, 3, 5, 1.1, 0)
            sp = np.sqrt((flow * flow).sum(axis=2)) / (fr.time_s - t_prev)
            h, w = sp.shape
            hs, ws = max(h // grid, 1), max(w // grid, 1)
            gy, gx = h // hs, w // ws
            speeds.append(sp[: gy * hs, : gx * ws].reshape(gy, hs, gx, ws).mean(axis=(1, 3)).ravel())
            times.append(0.5 * (t_prev + fr.time_s))
        prev, t_prev = cur, fr.time_s
    shapes = {t.shape for t in thumbs}
    th = np.stack(thumbs) if len(shapes) == 1 else np.zeros((0, 1, 1), np.float32)
    if not speeds:
        return VisualSignals(times=np.zeros(0), speeds=np.zeros((0, 0)), frame_times=np.asarray(frame_times), thumbs=th)
    x = np.asarray(speeds, dtype=np.float64)
    keep = np.argsort(x.mean(axis=0))[::-1][: max(1, cells)]
    return VisualSignals(times=np.asarray(times), speeds=x[:, np.sort(keep)], frame_times=np.asarray(frame_times), thumbs=th)


def _grid_signal(times: NDArray[np.float64], values: NDArray[np.float64], step: float) -> tuple[NDArray[np.float64], float]:
    """Linear resampling onto ``g0 + i * step`` covering the samples; returns (signal, g0).

    ``values`` is (F,) or (F, C); the result is (n,) or (n, C), NaN outside the samples.
    """
    g0 = math.floor(times[0] / step) * step
    n = int(math.floor((times[-1] - g0) / step)) + 1
    grid = g0 + np.arange(n) * step
    v = np.asarray(values, np.float64)
    flat = v.reshape(len(v), -1)
    sig = np.stack([np.interp(grid, times, flat[:, c]) for c in range(flat.shape[1])], axis=1)
    sig[(grid < times[0]) | (grid > times[-1])] = np.nan
    return (sig[:, 0] if v.ndim == 1 else sig), g0


def _visual_pair(
    a: int, b: int, signals: dict[int, tuple[NDArray[np.float64], float]], step: float, infos: list[VideoInfo], config: SyncConfig
) -> PairResult | None:
    xa, ga = signals[a]
    xb, gb = signals[b]
    lo, hi = _lag_window(infos[a], infos[b], config)
    if hi < lo or len(xa) < 4 or len(xb) < 4:
        return None
    lmin = int(math.floor((lo - (ga - gb)) / step))
    lmax = int(math.ceil((hi - (ga - gb)) / step))
    min_overlap = max(4, int(config.min_overlap_s / step))
    lobe = max(2, int(round(config.visual_upsample)))
    lags, corr, overlap, valid = masked_ncc_multi(xa, xb, min_lag=lmin, max_lag=lmax, min_overlap=min_overlap)
    pk = aggregate_peak(
        corr, lags, overlap, valid, top_k=config.visual_top_k, lobe=lobe, samples_per_frame=config.visual_upsample
    )
    delay = (ga - gb) + pk.lag * step
    conf = max(pk.second_ratio - 1.0, 1e-4) / max(config.visual_min_ratio - 1.0, 1e-9)
    return PairResult(a=a, b=b, method="visual", delay_s=delay, confidence=conf, psr=pk.psr, peak=pk.value)


def _flash_pair(
    a: int, b: int, lights: dict[int, list[LightEvent]], infos: list[VideoInfo], config: SyncConfig
) -> PairResult | None:
    """Delay from light switches seen by both videos (see :func:`signals.light_events`)."""
    lo, hi = _lag_window(infos[a], infos[b], config)
    fps = min(infos[a].fps, infos[b].fps)
    m = match_light_events(lights.get(a, []), lights.get(b, []), min_delay=lo, max_delay=hi, tolerance_s=1.0 / fps)
    if m is None:
        return None
    delay, count = m
    return PairResult(a=a, b=b, method="flash", delay_s=delay, confidence=float(count), psr=float(count), peak=1.0)


def _pair_scale(p: PairResult, infos: list[VideoInfo], config: SyncConfig) -> float:
    """Expected precision (seconds) of a pair's delay, the residual scale of the robust solve."""
    if p.method == "audio":
        return config.audio_scale_s
    fps = min(infos[p.a].fps, infos[p.b].fps)
    scale = {"flash": config.flash_scale_frames, "epipolar": config.epipolar_scale_frames}.get(p.method, config.visual_scale_frames)
    return scale / fps


def measure_offsets(
    videos: list[Path], config: SyncConfig, *, progress: Progress | None = None
) -> dict[str, Any]:
    """Find the offset of every video against the first (see the module doc for the sign).

    Args:
        videos: N >= 1 video files, phone1..phoneN in this order.
        config: Options.
        progress: Optional progress reporting.

    Returns:
        The content of ``sync.json`` (see docs/capture_sync.md).

    Raises:
        InputError: unusable videos, clips that do not overlap, no usable signal for a video.
        ConfigError: manual offsets of the wrong length.
    """
    progress = progress or Progress()
    if not (config.audio_envelope_hz > 0 and config.audio_fine_segment >= 256 and config.audio_lobe_s > 0):
        raise ConfigError(
            f"sync: audio_envelope_hz {config.audio_envelope_hz:g}, audio_fine_segment {config.audio_fine_segment} and "
            f"audio_lobe_s {config.audio_lobe_s:g} must be > 0, >= 256 and > 0; fix the config (defaults 1000, 32768, 0.002)"
        )
    videos = [Path(v) for v in videos]
    infos = probe_videos(videos, config)
    n = len(videos)
    rig = read_rig_cameras(Path(config.cameras), videos, infos) if config.cameras and n > 1 else None
    names = phone_names(n)
    method = SyncMethod.MANUAL if config.offsets_s else config.method
    warnings: list[str] = []
    pairs: list[PairResult] = []
    silhouette: SilhouetteResult | None = None
    boot: BootstrapResult | None = None
    epipolar: dict[str, Any] | None = None
    if method == SyncMethod.MANUAL:
        if len(config.offsets_s) != n:
            raise ConfigError(
                f"--offsets has {len(config.offsets_s)} values for {n} videos; give one offset per video, e.g. 0,{','.join(['0.0'] * (n - 1))}"
            )
        offsets = np.asarray(config.offsets_s, dtype=np.float64) - config.offsets_s[0]
        conf = np.full(n, np.inf)
        per_method = ["manual"] * n
    else:
        todo = list(itertools.combinations(range(n), 2))
        if method in (SyncMethod.AUTO, SyncMethod.AUDIO) and n > 1:
            tracks: list[tuple[NDArray[np.float32], int, float] | None] = []
            with progress.task("sync: audio", total=n) as task:
                rate0 = 0
                for v in videos:
                    tr = read_audio(v)
                    if tr is None or tr.samples.size < 16:
                        tracks.append(None)
                    else:
                        rate0 = rate0 or tr.rate
                        x = tr.samples if tr.rate == rate0 else resample_poly(tr.samples, rate0, tr.rate).astype(np.float32)
                        tracks.append((x, rate0, tr.start_s))
                    task.advance()
            missing = [names[k] for k in range(n) if tracks[k] is None]
            if missing:
                logger.info("no audio in %s", ", ".join(missing))
            for a, b in todo:
                r = _audio_pair(a, b, tracks, infos, config)
                if r is not None:
                    pairs.append(r)
                    logger.info("%s-%s audio: delay %.5f s, PSR %.1f", names[a], names[b], r.delay_s, r.psr)
        if method in (SyncMethod.AUTO, SyncMethod.VISUAL) and n > 1:
            strong = {(p.a, p.b) for p in pairs if p.confidence >= 1.0}
            need = [(a, b) for a, b in todo if (a, b) not in strong]
            if method == SyncMethod.AUTO and _connected(n, strong):
                need = []
            if need:
                fps_max = max(i.fps for i in infos)
                step = 1.0 / (fps_max * config.visual_upsample)
                want = sorted({k for ab in need for k in ab})
                signals: dict[int, tuple[NDArray[np.float64], float]] = {}
                lights: dict[int, list[LightEvent]] = {}
                with progress.task("sync: motion", total=len(want)) as task:
                    for k in want:
                        vsig = visual_signals(videos[k], config.visual_max_size, config.visual_grid, config.visual_cells)
                        if len(vsig.times) < 4:
                            raise InputError(
                                f"{videos[k]}: only {len(vsig.times) + 1} frames, too few to sync by motion; give longer clips or --offsets"
                            )
                        signals[k] = _grid_signal(vsig.times, vsig.speeds, step)
                        lights[k] = light_events(
                            vsig.frame_times, vsig.thumbs, exposure_frames=config.flash_exposure_frames, min_step=config.flash_min_step
                        )
                        if lights[k]:
                            logger.info(
                                "%s: light switches at %s s",
                                names[k],
                                ", ".join(f"{e.time_s:.4f} ({'on' if e.sign > 0 else 'off'})" for e in lights[k]),
                            )
                        task.advance()
                for a, b in need:
                    r = _flash_pair(a, b, lights, infos, config)
                    if r is None:
                        r = _visual_pair(a, b, signals, step, infos, config)
                    if r is not None:
                        pairs.append(r)
                        logger.info("%s-%s %s: delay %.5f s, confidence %.2f", names[a], names[b], r.method, r.delay_s, r.confidence)
        if rig is None and config.epipolar and any(p.method == "visual" for p in pairs):
            epi_t0 = time.perf_counter()
            pairs, epipolar = _epipolar_pairs(videos, infos, pairs, config, progress)
            epipolar["seconds"] = round(time.perf_counter() - epi_t0, 2)
        offsets, conf, per_method = _solve(n, pairs, infos, config, videos, warnings)
        if epipolar is not None:
            _epipolar_warnings(videos, per_method, epipolar, warnings)
            _epipolar_path(names, per_method, conf, epipolar)
        if rig is not None and any(m == "visual" for m in per_method[1:]):
            silhouette = _silhouette_refine(videos, infos, rig, offsets, per_method, config, progress)
            for k in range(1, n):
                if per_method[k] == "visual":
                    offsets[k], conf[k], per_method[k] = silhouette.offsets_s[k], silhouette.confidence[k], "silhouette"
        elif rig is None and config.bootstrap and any(m == "visual" for m in per_method[1:]):
            boot = _bootstrap_refine(videos, infos, offsets, conf, per_method, config, warnings, progress)
            silhouette = boot.silhouette if boot.refined else None
    _check_overlap(videos, infos, offsets)
    for k in range(1, n):
        if conf[k] < config.warn_confidence:
            msg = (
                f"{videos[k]}: low sync confidence {conf[k]:.2f} (< {config.warn_confidence:g}); check the offset "
                f"{offsets[k]:+.4f} s or give --offsets by hand (a clap at the start makes audio sync reliable)"
            )
            warnings.append(msg)
            logger.warning(msg)
    methods_used = sorted(set(per_method[1:])) or ["none"]
    extra: dict[str, Any] = {} if boot is None else {"bootstrap": boot.record}
    if epipolar is not None:
        epipolar["phones"] = {names[k]: per_method[k] for k in range(1, n)}
        extra["epipolar"] = epipolar
    if silhouette is not None:
        extra["silhouette"] = {
            "cameras": str(Path(config.cameras).absolute()) if config.cameras else f"bootstrap ({boot.path if boot else '-'})",
            "lattice_frames": silhouette.lattice_frames.tolist(),
            "pair_lags_frames": [[names[a], names[b], lag] for a, b, lag in silhouette.pair_lags],
            "shifts_px": [list(s) for s in silhouette.shifts_px],
            "score": silhouette.score,
            "num_voxels": silhouette.num_voxels,
            "voxel_size": silhouette.voxel_m,
        }
    return {
        "format_version": FORMAT_VERSION,
        "convention": CONVENTION,
        "reference": names[0],
        "method": methods_used[0] if len(methods_used) == 1 else "mixed",
        "low_confidence": bool(warnings),
        "warnings": warnings,
        "phones": {
            names[k]: {
                "video": str(videos[k].absolute()),
                "offset_s": float(offsets[k]),
                "method": per_method[k],
                "confidence": None if not np.isfinite(conf[k]) else float(conf[k]),
                "fps": infos[k].fps,
                "num_frames": infos[k].num_frames,
                "start_s": infos[k].start_s,
                "end_s": infos[k].end_s,
                "width": infos[k].width,
                "height": infos[k].height,
                "rotation": infos[k].rotation,
                "codec": infos[k].codec,
                "has_audio": infos[k].has_audio,
            }
            for k in range(n)
        },
        "pairs": [
            {
                "a": names[p.a],
                "b": names[p.b],
                "method": p.method,
                "delay_s": p.delay_s,
                "confidence": p.confidence,
                "psr": p.psr,
                "peak": p.peak,
                "residual_s": float(p.delay_s - (offsets[p.b] - offsets[p.a])),
            }
            for p in pairs
        ],
        **extra,
        "config": config_to_dict(config),
    }


def _epipolar_pairs(videos: list[Path], infos: list[VideoInfo], pairs: list[PairResult], config: SyncConfig,
                    progress: Progress) -> tuple[list[PairResult], dict[str, Any]]:
    """The motion pairs measured again by epipolar geometry, their delays chosen jointly
    (:func:`sfm_face.capture.epipolar_sync.measure_offsets`); a confident epipolar delay replaces the pair's motion
    delay, the others keep it. Returns the pairs and ``sync.json``'s ``epipolar`` block (per pair the delay, its
    confidence, or why there is none)."""
    names = phone_names(len(videos))
    todo = {(p.a, p.b) for p in pairs if p.method == "visual"}
    phones = sorted({k for ab in todo for k in ab})
    found, reasons = epipolar_sync.measure_offsets(videos, infos, phones, config, progress=progress)
    by_pair = {(e.a, e.b): e for e in found}
    out: list[PairResult] = []
    record: list[dict[str, Any]] = []
    for p in pairs:
        if (p.a, p.b) not in todo:
            out.append(p)
            continue
        e = by_pair.get((p.a, p.b))
        entry: dict[str, Any] = {"a": names[p.a], "b": names[p.b]}
        if e is not None:
            used = e.confidence >= config.warn_confidence
            entry.update(delay_s=e.delay_s, confidence=round(e.confidence, 3), sharpness=round(e.ratio, 4), cost_px2=round(e.cost, 4),
                         moving_matches=e.num_matches, used=used)
            if used:
                out.append(PairResult(a=p.a, b=p.b, method="epipolar", delay_s=e.delay_s, confidence=e.confidence, psr=e.ratio, peak=e.cost))
                logger.info("%s-%s epipolar: delay %.5f s, confidence %.2f", names[p.a], names[p.b], e.delay_s, e.confidence)
            else:
                entry["reason"] = (f"its cost is not sharp, or another set of offsets fits almost as well (confidence "
                                   f"{e.confidence:.2f} < {config.warn_confidence:g}): the motion delay stands")
                out.append(p)
        else:
            entry.update(used=False, reason=f"{reasons.get((p.a, p.b), 'no delay')}: the motion delay stands")
            out.append(p)
        record.append(entry)
    return out, {"pairs": record}


def _epipolar_path(names: list[str], per_method: list[str], conf: NDArray[np.float64], epipolar: dict[str, Any]) -> None:
    """``sync.json``'s ``epipolar`` block gets the path taken (``epipolar``: every phone timed by it, ``partial``, or
    ``motion``: none, the motion offsets stand), each phone's confidence and, for a fallback, why (the phones' reasons)."""
    timed = [k for k in range(1, len(names)) if per_method[k] == "epipolar"]
    epipolar["path"] = "epipolar" if len(timed) == len(names) - 1 else ("partial" if timed else "motion")
    epipolar["confidence"] = {names[k]: None if not np.isfinite(conf[k]) else round(float(conf[k]), 3) for k in range(1, len(names))}
    why = epipolar.pop("why", {})
    epipolar["reason"] = "; ".join(f"{names[k]}: {why[names[k]]}" for k in range(1, len(names)) if names[k] in why)


def _epipolar_warnings(videos: list[Path], per_method: list[str], epipolar: dict[str, Any], warnings: list[str]) -> None:
    """One line per phone left on the motion estimate although the epipolar sync ran: why (its pairs' reasons, also
    kept in the block's ``why`` for :func:`_epipolar_path`)."""
    names = phone_names(len(videos))
    epipolar["why"] = {}
    for k in range(1, len(videos)):
        if per_method[k] != "visual":
            continue
        mine = [e for e in epipolar["pairs"] if names[k] in (e["a"], e["b"]) and "reason" in e]
        weak = [f"{e['confidence']:.2f}" for e in mine if "confidence" in e]
        why = sorted({e["reason"].split(": the motion delay stands")[0] for e in mine if "confidence" not in e})
        if weak:
            why.append(f"its cost is not sharp, or another set of offsets fits almost as well: confidence {', '.join(weak)} < 1")
        epipolar["why"][names[k]] = "; ".join(why) or "no pair measured"
        msg = (f"{videos[k]}: no confident epipolar delay with another phone ({epipolar['why'][names[k]]}): the motion "
               "estimate stands, not sub-frame; give --offsets, --cameras or audio")
        warnings.append(msg)
        logger.warning(msg)


def _silhouette_refine(videos: list[Path], infos: list[VideoInfo], cams: list[Camera], offsets: NDArray[np.float64],
                       per_method: list[str], config: SyncConfig, progress: Progress) -> SilhouetteResult:
    """Frame-exact offsets of the motion-synced phones by silhouette coherence (:mod:`sfm_face.capture.silhouette_sync`)."""
    fixed = {k for k in range(len(videos)) if per_method[k] != "visual"}
    res = refine_offsets(videos, infos, cams, offsets, fixed, config, progress=progress)
    logger.info("silhouette coherence: lattice offsets %s frames, score %.4f, %d voxels of %.3f", res.lattice_frames.tolist(),
                res.score, res.num_voxels, res.voxel_m)
    return res


def _bootstrap_refine(videos: list[Path], infos: list[VideoInfo], offsets: NDArray[np.float64], conf: NDArray[np.float64],
                      per_method: list[str], config: SyncConfig, warnings: list[str], progress: Progress) -> BootstrapResult:
    """No ``--cameras``: calibrate the rig from the videos and refine the motion-synced phones in place
    (:mod:`sfm_face.capture.bootstrap`); a fallback is logged as a warning, so the result is low-confidence."""
    fixed = {k for k in range(len(videos)) if per_method[k] != "visual"}
    res = bootstrap_offsets(videos, infos, offsets, conf, fixed, config, progress=progress)
    if res.refined:
        for k in range(1, len(videos)):
            if k not in fixed:
                offsets[k], conf[k], per_method[k] = res.offsets_s[k], res.confidence[k], "silhouette"
    if not res.refined:
        msg = f"{videos[0]}: {res.reason}"
        warnings.append(msg)
        logger.warning(msg)
    else:
        # Measured (docs/capture_sync.md): bootstrapped calibrations can leave silhouette coherence confident and 1.5
        # frames off, so these offsets are never reported as verified.
        msg = (f"{videos[0]}: offsets refined by silhouette coherence with a calibration bootstrapped from the videos "
               f"({res.path}{'; ' + res.reason if res.reason else ''}); not verified to a quarter frame: check them or give --cameras")
        warnings.append(msg)
        logger.warning(msg)
    return res


def _connected(n: int, edges: set[tuple[int, int]]) -> bool:
    seen = {0}
    frontier = [0]
    while frontier:
        k = frontier.pop()
        for a, b in edges:
            for u, v in ((a, b), (b, a)):
                if u == k and v not in seen:
                    seen.add(v)
                    frontier.append(v)
    return len(seen) == n


def _solve(
    n: int, pairs: list[PairResult], infos: list[VideoInfo], config: SyncConfig, videos: list[Path], warnings: list[str]
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[str]]:
    if n == 1:
        return np.zeros(1), np.full(1, np.inf), ["reference"]
    usable = [p for p in pairs if p.confidence > 0]
    for k in range(1, n):
        if not any(k in (p.a, p.b) for p in usable):
            what = "audio" if config.method == SyncMethod.AUDIO else "sound or motion"
            raise InputError(
                f"{videos[k]}: no {what} in common with the other videos (no audio track, or clips that do not overlap "
                "in time); record overlapping clips, use --method auto, or give --offsets by hand"
            )
    if not _connected(n, {(p.a, p.b) for p in usable}):
        raise InputError(
            f"{videos[0]}: the videos fall into groups with no common signal; give --offsets by hand"
        )
    idx = np.asarray([(p.a, p.b) for p in usable], dtype=np.int64)
    delays = np.asarray([p.delay_s for p in usable])
    scales = np.asarray([_pair_scale(p, infos, config) for p in usable])
    conf = np.asarray([min(p.confidence, 10.0) for p in usable])
    # Weak pairs keep a small weight: enough to connect the graph, never enough to outvote.
    prior = np.where(conf >= 1.0, conf, 1e-3 * conf) / scales**2
    sol = solve_offsets(n, idx, delays, prior, scales)
    per_conf = np.zeros(n)
    per_conf[0] = np.inf
    per_method = ["reference"] + ["none"] * (n - 1)
    for p, r in zip(usable, sol.residuals, strict=True):
        # A pair that the solve rejected (large residual) does not vouch for its videos.
        c = p.confidence if abs(r) < 3.0 * _pair_scale(p, infos, config) else 0.0
        for k in (p.a, p.b):
            if k and c > per_conf[k]:
                per_conf[k] = c
                per_method[k] = p.method
    for k in range(1, n):
        if per_method[k] == "none":
            per_method[k] = max((p for p in usable if k in (p.a, p.b)), key=lambda p: p.confidence).method
    # A pair between two phones vouches for their offsets only as far as one of them is tied to the reference: a
    # phone's confidence is the weakest pair on its best path to phone1 (a confident phone2-phone3 pair does not
    # make phone2 sure when phone1-phone2 is a guess).
    path = np.zeros(n)
    path[0] = np.inf
    links = [(p.a, p.b, p.confidence if abs(r) < 3.0 * _pair_scale(p, infos, config) else 0.0) for p, r in zip(usable, sol.residuals, strict=True)]
    for _ in range(n):
        for a, b, c in links:
            path[b] = max(path[b], min(path[a], c))
            path[a] = max(path[a], min(path[b], c))
    per_conf = np.minimum(per_conf, path)
    per_conf[0] = np.inf
    return sol.offsets, per_conf, per_method


def _check_overlap(videos: list[Path], infos: list[VideoInfo], offsets: NDArray[np.float64]) -> None:
    starts = np.asarray([o + i.start_s for o, i in zip(offsets, infos, strict=True)])
    ends = np.asarray([o + i.end_s for o, i in zip(offsets, infos, strict=True)])
    if ends.min() <= starts.max():
        k = int(np.argmax(starts))
        j = int(np.argmin(ends))
        raise InputError(
            f"{videos[k]}: starts at world time {starts[k]:.3f} s, after {videos[j]} ends ({ends[j]:.3f} s): the clips do not "
            "overlap in time; record overlapping clips or fix --offsets"
        )


def read_sync(workspace: Workspace) -> dict[str, Any]:
    """Read ``WS/sync.json``.

    Raises:
        InputError: when it is missing.
    """
    data = workspace.read_json(sync_path(workspace))
    if not data or "phones" not in data:
        raise InputError(f"{sync_path(workspace)}: no sync result; run `sfm-face sync VIDEO... -o {workspace.root}` first")
    return data


def sync_path(workspace: Workspace) -> Path:
    """``WS/sync.json``."""
    return workspace.sync_path


def video_signature(videos: list[Path]) -> list[list[Any]]:
    """(path, size, mtime) of each video: part of the stage hash, so a changed input reruns it."""
    out = []
    for v in videos:
        p = Path(v).absolute()
        try:
            st = p.stat()
            out.append([str(p), st.st_size, st.st_mtime_ns])
        except OSError:
            out.append([str(p), -1, -1])
    return out


def run(
    videos: list[Path],
    workspace: Workspace,
    config: SyncConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> StageResult:
    """Stage `sync`: measure the offsets and write ``WS/sync.json`` (skipped when current).

    Args:
        videos: Video files, phone1..phoneN in this order.
        workspace: Workspace (created when missing).
        config: Options (default :class:`SyncConfig`).
        overwrite: Redo even when the output is current.
        progress: Optional progress reporting.

    Returns:
        Path of ``sync.json``.
    """
    config = config or SyncConfig()
    if config.offsets_s and config.method not in (SyncMethod.AUTO, SyncMethod.MANUAL):
        raise ConfigError(f"--offsets with --method {config.method.value}: give one or the other")
    if config.offsets_s:
        config = replace(config, method=SyncMethod.MANUAL)
    elif config.method == SyncMethod.MANUAL:
        raise ConfigError("--method manual needs --offsets with one value per video, e.g. --offsets 0,0.42,1.3")
    videos = [Path(v) for v in videos]
    workspace.create()
    out = sync_path(workspace)
    signature = video_signature(videos)
    if config.cameras:  # a new calibration in the same place makes the result stale too
        cam = Path(config.cameras)
        files = sorted(cam.iterdir()) if cam.is_dir() else [cam]
        signature = [*signature, [[str(f), f.stat().st_size, f.stat().st_mtime_ns] for f in files if f.is_file()]]
    st = workspace.stage(STAGE, config, signature, outputs=[out], overwrite=overwrite)
    if st.current:
        return st.skipped(out)
    t0 = time.perf_counter()
    result = measure_offsets(videos, config, progress=progress)
    result["seconds"] = time.perf_counter() - t0
    workspace.write_json(out, result)
    return st.done(
        {
            "seconds": result["seconds"],
            "method": result["method"],
            "low_confidence": result["low_confidence"],
            "offsets_s": {k: v["offset_s"] for k, v in result["phones"].items()},
            "confidence": {k: v["confidence"] for k, v in result["phones"].items()},
        },
        path=out,
    )
