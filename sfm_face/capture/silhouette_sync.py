"""Frame-exact time offsets of calibrated static phones from silhouette coherence.

When the phones stand still and their calibration is known (a COLMAP model of the static scene, or a
rig calibration file), the subject's silhouettes must agree in 3-D at the right offsets: the visual
hull carved by all views but one, projected into that view, covers its silhouette only when every
view shows the same instant (silhouette coherence, Hernandez, Schmitt & Cipolla, "Silhouette
coherence for camera calibration under circular motion", PAMI 2007, used here for time instead of
pose; Sinha & Pollefeys 2004 use the epipolar tangents of two views). A moving limb seen one frame
early in one view is carved away and leaves that view's silhouette uncovered, so the score is sharp
at the frame level where the motion signals (:mod:`sfm_face.capture.sync`) are smooth.

Steps (:func:`refine_offsets`): subject masks per frame from a median background that is re-estimated
twice without the masked pixels (the plain median keeps ghosts of a subject that stands still); a voxel
grid over the region every view's silhouettes meet in; for each pair, the 2-view score at every lag
within ``silhouette_search_s`` of the starting offsets (lags leaving less than ``silhouette_min_overlap`` of the shorter clip skipped), and a robust (Cauchy) solve of the pair
lags; then a per-view 2-D shift of the projections (a few pixels of calibration error or mask bias),
a joint local search of all views' lags, the shifts again, a last local search, and a parabola through
each view's score at -1, 0, +1 frame for a sub-frame value.

Offsets lie on the lattice where frame j of video k meets frame j + m of the reference (cameras that
are genlocked, or phones read at their nearest frames); times follow :mod:`sfm_face.capture.sync`'s
convention ``world = offset_k + local_k``.
"""

from __future__ import annotations

import itertools
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numba as nb
import numpy as np
from numpy.typing import NDArray

from sfm_face.capture.config import MaskConfig, SyncConfig
from sfm_face.capture.decode import VideoInfo, iter_frames
from sfm_face.capture.motion import background_model, subject_mask
from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera
from sfm_face.progress import Progress
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)

#: Bytes of closed hull images :meth:`_Hull.uncovered` keeps (bit-packed; pose2sim: ~9 kB each, a pair's lag search ~3.5 MB).
_HULL_CACHE_BYTES = 64 << 20


def project_scaled(camera: Camera, X: NDArray[np.float64], scale: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixels (B, 2) of world points X (B, 3) in the camera's image scaled by ``scale`` (OpenCV convention: pixel
    centres at integers, as the analysis masks are indexed), and depths (B,).

    ``cv2.projectPoints`` with the OpenCV K of the scaled image (``camera.scaled(scale).K_opencv``: scaled about the
    corner in COLMAP's convention) and the camera's distortion. Points far outside the field of view (1.5 times the
    image's half-extent in normalised coordinates) or behind the camera get (-1e6, -1e6): there a radial polynomial
    can fold back into the image.
    """
    K = camera.K_opencv
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), cv2.Rodrigues(camera.R)[0], camera.t, camera.scaled(scale).K_opencv, camera.dist)
    uv = uv.reshape(-1, 2)
    Xc = X @ camera.R.T + camera.t
    z = Xc[:, 2]
    w, h = camera.size
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Xc[:, :2] / z[:, None]
    lim_x = 1.5 * max(abs(-K[0, 2] / K[0, 0]), abs((w - K[0, 2]) / K[0, 0]))
    lim_y = 1.5 * max(abs(-K[1, 2] / K[1, 1]), abs((h - K[1, 2]) / K[1, 1]))
    far = ~(z > 0) | ~(np.abs(xn[:, 0]) < lim_x) | ~(np.abs(xn[:, 1]) < lim_y)
    uv[far] = -1e6
    return uv, z


def _matrix(path: Path, key: str, field: str, value: object, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != shape or not np.isfinite(a).all():
        raise InputError(f"{path}: camera {key!r} needs {field} as {'x'.join(map(str, shape))} numbers; see docs/capture_sync.md for the file format")
    return a


def read_rig_cameras(path: Path, videos: list[Path], infos: list[VideoInfo]) -> list[Camera]:
    """The calibration of every video's phone (at its video's displayed pixels), from a JSON file or a COLMAP model folder.

    JSON: ``{"cameras": {KEY: {"K": 3x3, "dist": [k1, k2, p1, p2(, k3)], "R": 3x3 cam_from_world, "t": [3],
    "image_size": [w, h]}}}`` with KEY the video's file name, its stem, or ``phoneK`` (K-th video).
    COLMAP model (``cameras.bin``/``images.bin`` or ``.txt``): the first registered image of each phone,
    named ``phoneK/...`` (the keyframes' rig layout) or starting with the video's stem.

    Raises:
        InputError: unreadable file, a phone without a camera, a calibration made at another image size.
    """
    names = [Workspace.phone_name(k) for k in range(len(videos))]
    out: list[Camera] = []
    if path.is_dir():
        import pycolmap

        try:
            rec = pycolmap.Reconstruction(str(path))
        except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError on unreadable models
            raise InputError(f"{path}: not a readable COLMAP model ({exc}); give a sparse model folder or a cameras JSON file") from None
        images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
        for k, v in enumerate(videos):
            im = next((i for i in images if i.name.startswith(names[k] + "/") or i.name.startswith(v.stem)), None)
            if im is None:
                raise InputError(f"{path}: no registered image of {names[k]} ({v.name}); register that phone first (sfm-face sparse) or give a cameras JSON file")
            out.append(Camera.from_pycolmap(im, where=f"{path} ({im.name})"))
    else:
        try:
            data = json.loads(path.read_text())
            cams = data["cameras"]
            if not isinstance(cams, dict):
                raise TypeError
        except FileNotFoundError:
            raise InputError(f"{path}: no such cameras file; check the path") from None
        except (OSError, ValueError, KeyError, TypeError):
            raise InputError(f"{path}: not a cameras JSON file ({{\"cameras\": {{...}}}}); see docs/capture_sync.md for the format") from None
        for k, v in enumerate(videos):
            key = next((c for c in (v.name, v.stem, names[k]) if c in cams), None)
            if key is None:
                raise InputError(f"{path}: no camera for {v.name} (keys tried: {v.name}, {v.stem}, {names[k]}); add one per video")
            c = cams[key]
            if not isinstance(c, dict):
                raise InputError(f"{path}: camera {key!r} is not an object; see docs/capture_sync.md for the format")
            dist = np.zeros(5)
            raw = c.get("dist", [0.0] * 5)
            d = _matrix(path, key, "dist", raw, (len(raw) if isinstance(raw, list) and len(raw) in (4, 5) else 5,))
            dist[: min(5, len(d))] = d[:5]
            K = _matrix(path, key, "K", c.get("K"), (3, 3))
            R = _matrix(path, key, "R", c.get("R"), (3, 3))
            t = _matrix(path, key, "t", c.get("t"), (3,))
            size = _matrix(path, key, "image_size", c.get("image_size"), (2,))
            out.append(Camera.from_opencv(K, dist, R, t, int(size[0]), int(size[1]), name=key))
    for k, (cam, info) in enumerate(zip(out, infos, strict=True)):
        if cam.size != (info.width, info.height):
            raise InputError(
                f"{path}: {names[k]} is calibrated at {cam.size[0]}x{cam.size[1]} but {videos[k].name} is "
                f"{info.width}x{info.height}; give the calibration at the video's size"
            )
    return out


# -- masks -------------------------------------------------------------------------------------------
def silhouettes(video: Path, info: VideoInfo, start_s: float, end_s: float, config: SyncConfig) -> tuple[
        NDArray[np.float64], NDArray[np.bool_], float]:
    """Subject masks of a video's frames with local times in [start_s, end_s].

    Frames are decoded at twice ``silhouette_max_size`` and halved (area filter); the median background
    (of at most 100 frames spread over the span) is re-estimated ``silhouette_background_passes`` times
    from the pixels outside the dilated masks.

    Returns:
        local times (T,), masks (T, h, w) bool, scale (analysis pixels per video pixel).
    """
    frames, times = [], []
    for f in iter_frames(video, max_size=2 * config.silhouette_max_size):
        if f.time_s < start_s - 1e-6 or f.time_s > end_s + 1e-6:
            continue
        h, w = f.image.shape[:2]
        frames.append(cv2.resize(f.image, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA))
        times.append(f.time_s)
    if len(frames) < 3:
        raise InputError(f"{video}: only {len(frames)} frames in the common time span; give clips that overlap longer")
    cfg = MaskConfig(close_px=config.silhouette_close_px, threshold_k=config.silhouette_threshold_k)
    sub = np.stack(frames[:: max(1, -(-len(frames) // 100))])
    bg = background_model(sub, cfg)
    kernel = np.ones((15, 15), np.uint8)
    for _ in range(config.silhouette_background_passes):
        away = np.stack([cv2.dilate(subject_mask(f, bg, cfg), kernel) == 0 for f in sub])
        med = _median_where(sub, away)
        med = np.where(away.any(0)[..., None], med, np.median(sub, axis=0))
        bg = cv2.GaussianBlur(med.astype(np.float32), (0, 0), cfg.blur_sigma)
    masks = np.stack([subject_mask(f, bg, cfg) > 0 for f in frames])
    return np.asarray(times), masks, masks.shape[2] / float(info.width)


# -- hull --------------------------------------------------------------------------------------------
def _median_where(frames: NDArray[np.uint8], valid: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Per-pixel median over the frames where ``valid`` (N, H, W) of uint8 ``frames`` (N, H, W, 3): (H, W, 3) float32,
    NaN where no frame is valid. The value of ``np.nanmedian`` (mean of the two middle values), by one sort of uint16
    with the invalid samples as 256 (numpy's nanmedian goes through masked arrays here: 26 of the sync's 163 s)."""
    v = np.where(valid[..., None], frames.astype(np.uint16), np.uint16(256))
    v.sort(axis=0)
    n = valid.sum(0)[None, ..., None]  # (1, H, W, 1)
    lo = np.take_along_axis(v, np.maximum((n - 1) // 2, 0), axis=0)[0].astype(np.float32)
    hi = np.take_along_axis(v, np.minimum(n // 2, len(v) - 1), axis=0)[0].astype(np.float32)
    out = (lo + hi) / np.float32(2)
    out[(n[0, ..., 0] == 0)] = np.nan
    return out


class _Hull:
    """Voxels of the region every view's silhouettes meet in, projected once into each view's analysis image."""

    def __init__(self, cams: list[Camera], masks: list[NDArray[np.bool_]], scales: list[float], config: SyncConfig,
                 names: list[str], source: Path) -> None:
        self.masks = [m.reshape(len(m), -1) for m in masks]
        self.counts = [np.count_nonzero(m, axis=1) for m in self.masks]  # (T,) silhouette pixels per frame
        self.hw = [m.shape[1:] for m in masks]
        union = [m.any(0) for m in masks]
        self.union = [u.reshape(-1) for u in union]  # (h w,) where each view's subject ever is
        C = np.stack([c.centre for c in cams])
        mid = C.mean(0)
        half = 1.5 * max(float(np.linalg.norm(C - mid, axis=1).max()), 1e-6)
        box = np.stack([mid - half, mid + half])
        # Phones on a narrow arc (3 phones over 60 degrees) stand closer to each other than to the subject, which then
        # lies outside that cube: grow it to hold the point the optical axes pass nearest (least squares) too.
        A = np.stack([np.eye(3) - np.outer(c.axis, c.axis) for c in cams])  # (N, 3, 3) projectors off each axis
        look = np.linalg.lstsq(A.sum(0), np.einsum("nij,nj->i", A, C), rcond=None)[0]
        if not ((look > box[0]) & (look < box[1])).all():
            box = np.stack([np.minimum(box[0], look - half), np.maximum(box[1], look + half)])
        for pass_ in range(3):  # two coarse carves shrink the box to the silhouettes' meeting region, then the grid
            ext = box[1] - box[0]
            step = float(ext.max()) / (40, 64)[pass_] if pass_ < 2 else float((np.prod(ext) / config.silhouette_voxels) ** (1 / 3))
            axes = [np.arange(box[0, i] + step / 2, box[1, i], step) for i in range(3)]
            X = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            inside = np.ones(len(X), bool)
            proj = []
            for k, cam in enumerate(cams):
                uv, z = project_scaled(cam, X, scales[k])
                h, w = self.hw[k]
                u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
                ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
                ok[ok] &= union[k][v[ok], u[ok]]
                inside &= ok
                proj.append(uv)
            if inside.sum() < 8:
                raise InputError(
                    f"{source}: the subject's silhouettes in {', '.join(names)} do not meet in 3-D with these cameras; "
                    "check that the calibration belongs to these videos (same phones, same order)"
                )
            P = X[inside]
            if pass_ < 2:
                box = np.stack([P.min(0) - step, P.max(0) + step])
        self.step = step
        self.uv = [p[inside] for p in proj]
        self.num_voxels = int(inside.sum())
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
        # per view: its last shift, and its voxels' pixel indices and whether they are in its image and union mask there;
        # its occupancy bits per frame at that shift
        self._pixels: dict[int, tuple[tuple[float, float], NDArray[np.int64], NDArray[np.bool_]]] = {}
        self._occupied: dict[int, dict[int, NDArray[np.uint64]]] = {}
        self.set_shifts([(0.0, 0.0)] * len(cams))

    def set_shifts(self, shifts: list[tuple[float, float]]) -> None:
        """Shift each view's projections by (du, dv) analysis pixels; voxels leaving a view's image or its union mask drop out."""
        idx, ok_all = [], np.ones(len(self.uv[0]), bool)
        for k, uv in enumerate(self.uv):
            last = self._pixels.get(k)
            if last is not None and last[0] == tuple(shifts[k]):  # the shift searches move one view at a time
                _, i, ok = last
            else:
                h, w = self.hw[k]
                u = np.round(uv[:, 0] + shifts[k][0]).astype(np.int64)
                v = np.round(uv[:, 1] + shifts[k][1]).astype(np.int64)
                ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
                i = np.where(ok, v * w + u, 0)
                ok &= self.union[k][i]
                self._pixels[k] = (tuple(shifts[k]), i, ok)
                self._occupied[k] = {}  # the view's occupancy bits follow its own shift only
            ok_all &= ok
            idx.append(i)
        # The voxels every view keeps, as a row of bits ANDed into every hull image: the views' occupancy bits cover all
        # the grid's voxels, so that a view's stay valid while only the other views' shifts move.
        self.valid = _words(np.packbits(ok_all, bitorder="little"))
        self.shifts = [tuple(s) for s in shifts]
        # Each view's hull image is drawn only in the box of its kept voxels' pixels, grown by 2 px: the 3x3 closing
        # reaches 1 px, so inside the box it is the full image's closing, and outside the box both are empty.
        self.box, self.box_idx = [], []
        for k, i in enumerate(idx):
            h, w = self.hw[k]
            v, u = np.divmod(i, w)
            vk, uk = v[ok_all], u[ok_all]
            y0, y1 = (max(int(vk.min()) - 2, 0), min(int(vk.max()) + 3, h)) if len(vk) else (0, 0)
            x0, x1 = (max(int(uk.min()) - 2, 0), min(int(uk.max()) + 3, w)) if len(uk) else (0, 0)
            self.box.append((y0, y1, x0, x1))
            self.box_idx.append((v - y0) * (x1 - x0) + (u - x0))  # in the box wherever ``valid`` is set
        self._hull_bits: dict[tuple[int, tuple[tuple[int, int], ...]], NDArray[np.uint8]] = {}
        self._sil_bits: dict[tuple[int, int], NDArray[np.uint8]] = {}

    def occupied(self, view: int, frame: int) -> NDArray[np.uint64]:
        """(ceil(grid voxels / 64),) words: bit b of word w says whether voxel 64 w + b projects into view's silhouette at
        that frame (:func:`_words`; the bits past the last voxel are 0; a voxel outside the view's image has any bit:
        :attr:`valid` masks it).

        Kept, bit-packed, until the view's shift changes: the lattice searches score the same frames many times, and the
        shift search moves one view's shift at a time.
        """
        cache = self._occupied[view]
        occ = cache.get(frame)
        if occ is None:
            occ = cache[frame] = _words(np.packbits(self.masks[view][frame][self._pixels[view][1]], bitorder="little"))
        return occ

    def uncovered(self, frames: list[int], views: tuple[int, ...], carvers: tuple[int, ...]) -> NDArray[np.float64]:
        """(V, 2) [silhouette pixels of view k the hull of the other carvers leaves uncovered, silhouette pixels] at one instant.

        View k's closed hull image depends only on the other carvers' frames: it is kept (bit-packed, in k's box, until the
        shifts change) and counted against k's silhouette by a popcount. The lag searches meet the same images many
        times: a pair's 241 lags see each frame of the other view in most of them, and a joint search's candidates that
        differ in view k's lag alone share k's image. The counts are those of the image drawn anew, bit for bit.
        """
        out = np.zeros((len(self.masks), 2))
        for k in views:
            others = tuple((j, frames[j]) for j in carvers if j != k)
            img = self._hull_bits.get((k, others))
            if img is None:
                img = self._hull_image(k, others)
            f = frames[k]
            sil = self._sil_bits.get((k, f))
            if sil is None:
                y0, y1, x0, x1 = self.box[k]
                sil = self._sil_bits[(k, f)] = np.packbits(self.masks[k][f].reshape(self.hw[k])[y0:y1, x0:x1])
            total = self.counts[k][f]
            out[k] = (total - _and_count(sil, img), total)
        return out

    def _hull_image(self, k: int, others: tuple[tuple[int, int], ...]) -> NDArray[np.uint8]:
        """View k's box, bit-packed: the pixels of the kept voxels every (view, frame) of ``others`` sees, closed (3x3)."""
        occ = np.stack([self.valid, *(self.occupied(j, f) for j, f in others)])
        y0, y1, x0, x1 = self.box[k]
        img = np.zeros((y1 - y0) * (x1 - x0), np.uint8)
        _draw_hull(occ, self.box_idx[k], img)
        bits = np.packbits(cv2.morphologyEx(img.reshape(y1 - y0, x1 - x0), cv2.MORPH_CLOSE, self.kernel))
        if len(self._hull_bits) * bits.nbytes >= _HULL_CACHE_BYTES:
            self._hull_bits.clear()  # what is kept changes the time only, never a count
        self._hull_bits[(k, others)] = bits
        return bits


def _words(packed: NDArray[np.uint8]) -> NDArray[np.uint64]:
    """Bytes of ``np.packbits(..., bitorder="little")`` as (ceil(len / 8),) words, zero-padded: bit b of word w is bit
    8 w + b of the packing, whatever the machine's byte order."""
    out = np.zeros(-(-len(packed) // 8) * 8, np.uint8)
    out[: len(packed)] = packed
    w = out.view(np.uint64)
    return w if sys.byteorder == "little" else w.byteswap()


#: Index of the lowest set bit of each byte value (0 for 0).
_LOWEST_BIT = np.array([0] + [(x & -x).bit_length() - 1 for x in range(1, 256)], np.int64)
#: Set bits of each byte value (``np.bitwise_count`` needs numpy 2; the project supports 1.26).
_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1).astype(np.int64)


@nb.njit(cache=True)
def _draw_hull(occ: NDArray[np.uint64], pixel: NDArray[np.int64], img: NDArray[np.uint8]) -> None:
    """``img[pixel[i]] = 255`` for the voxels i whose bit (:func:`_words`' order) is set in every row of ``occ``
    (m, ceil(n / 64)).

    One pass over the words, a byte at a time, each set bit found by :data:`_LOWEST_BIT` (a hull holds ~15% of the
    grid's voxels: a loop over every bit mostly tests zeros). The numpy version (unpack, boolean index, scatter) was
    most of the sync's time.
    """
    n = len(pixel)
    for w in range(occ.shape[1]):
        v = occ[0, w]
        for r in range(1, occ.shape[0]):
            v &= occ[r, w]
        base = 64 * w
        while v != 0:
            byte = np.int64(v & np.uint64(255))
            while byte != 0:
                i = base + _LOWEST_BIT[byte]
                if i < n:
                    img[pixel[i]] = 255
                byte &= byte - 1
            v >>= np.uint64(8)
            base += 8


@nb.njit(cache=True)
def _and_count(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> int:
    """Set bits of ``a & b`` (two bit-packed images of one size)."""
    total = 0
    for i in range(len(a)):
        total += _POPCOUNT[a[i] & b[i]]
    return total


@dataclass(frozen=True, kw_only=True)
class SilhouetteResult:
    """Offsets from silhouette coherence."""

    offsets_s: NDArray[np.float64]  # (N,) world = offset + local, offset of the first = 0
    lattice_frames: NDArray[np.int64]  # (N,) the best lattice offsets, in frames of the reference
    confidence: NDArray[np.float64]  # (N,) (mean score at -1/+1 frame - score) / (silhouette_contrast x score); inf for fixed phones
    pair_lags: list[tuple[int, int, int]]  # (a, b, lag of b against a in frames) of the 2-view step
    shifts_px: list[tuple[float, float]]  # per-view projection shifts found, in video pixels
    score: float  # sum over views of the uncovered share of the silhouettes at the result
    num_voxels: int  # voxels of the hull grid
    voxel_m: float  # voxel side, world units


def robust_lags(pairs: list[tuple[int, int, float]], n: int, fixed: dict[int, float], iterations: int = 20) -> NDArray[np.float64]:
    """Offsets (N,) from pair lags (a, b, o_b - o_a) by least squares with Cauchy reweighting (scale 1); ``fixed`` offsets are held."""
    free = [k for k in range(n) if k not in fixed]
    col = {k: i for i, k in enumerate(free)}
    A = np.zeros((len(pairs), len(free)))
    y = np.zeros(len(pairs))
    for r, (a, b, lag) in enumerate(pairs):
        y[r] = lag - fixed.get(b, 0.0) + fixed.get(a, 0.0)
        if b in col:
            A[r, col[b]] += 1
        if a in col:
            A[r, col[a]] -= 1
    w = np.ones(len(pairs))
    x = np.zeros(len(free))
    for _ in range(iterations):
        sw = np.sqrt(w)
        x = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
        w = 1.0 / (1.0 + (y - A @ x) ** 2)
    out = np.array([fixed.get(k, 0.0) for k in range(n)])
    for k, i in col.items():
        out[k] = x[i]
    return out


def refine_offsets(videos: list[Path], infos: list[VideoInfo], cams: list[Camera], offsets0: NDArray[np.float64],
                   fixed: set[int], config: SyncConfig, *, progress: Progress | None = None) -> SilhouetteResult:
    """Offsets of the non-fixed videos from silhouette coherence, searched around ``offsets0``.

    Args:
        videos: N >= 2 videos (phone1 first, its offset 0).
        infos: Their :class:`VideoInfo`.
        cams: Their calibrations (:func:`read_rig_cameras`).
        offsets0: (N,) starting offsets in seconds (audio, light switches or motion).
        fixed: Indices whose offsets are kept (the reference 0 always is).
        config: ``silhouette_*`` options.
        progress: Optional progress reporting.
    """
    progress = progress or Progress()
    n = len(videos)
    fixed = set(fixed) | {0}
    dt = 1.0 / infos[0].fps
    R = int(np.ceil(config.silhouette_search_s / dt))
    # Lattice: frame j of video k meets frame j + m of the reference when offset_k = start_0 - start_k + m dt.
    base = np.array([infos[0].start_s - i.start_s for i in infos])
    m0 = np.round((offsets0 - base) / dt).astype(np.int64)
    span_lo = max(offsets0[k] + infos[k].start_s for k in range(n))
    span_hi = min(offsets0[k] + infos[k].end_s for k in range(n))
    if span_hi - span_lo < dt:  # the starting offsets leave no common time: decode around their middle (pad covers the search)
        span_lo = span_hi = 0.5 * (span_lo + span_hi)
    if span_hi - span_lo > config.silhouette_window_s:
        mid = 0.5 * (span_lo + span_hi)
        span_lo, span_hi = mid - 0.5 * config.silhouette_window_s, mid + 0.5 * config.silhouette_window_s
    pad = (R + 3) * dt
    times, masks, scales = [], [], []
    with progress.task("sync: silhouettes", total=n) as task:
        for k in range(n):
            tk, mk, sk = silhouettes(videos[k], infos[k], span_lo - offsets0[k] - pad, span_hi - offsets0[k] + pad, config)
            times.append(tk)
            masks.append(mk)
            scales.append(sk)
            task.advance()
    names = [Workspace.phone_name(k) for k in range(n)]
    hull = _Hull(cams, masks, scales, config, names, videos[0])
    # Lags that leave too little common time are not scored: there any two silhouette sequences can agree.
    durations = [t[-1] - t[0] for t in times]

    def min_frames(views: tuple[int, ...]) -> float:
        return max(config.min_overlap_s, config.silhouette_min_overlap * min(durations[k] for k in views)) / dt

    def frames_at(m: NDArray[np.int64], step: int, views: tuple[int, ...]) -> list[list[int]]:
        """Per instant (frames of the lattice in the views' common span, every ``step``-th), each view's nearest frame."""
        off = base + m * dt
        lo = max(off[k] + times[k][0] for k in views) - 0.5 * dt
        hi = min(off[k] + times[k][-1] for k in views) + 0.5 * dt
        world = off[0] + times[0][0] + dt * np.arange(np.floor((lo - off[0] - times[0][0]) / dt), np.ceil((hi - off[0] - times[0][0]) / dt) + 1)
        inst = world[(world >= lo) & (world <= hi)][::step]
        idx = []
        for k in range(n):
            j = np.clip(np.searchsorted(times[k], inst - off[k]), 1, len(times[k]) - 1)
            j = np.where(np.abs(times[k][j - 1] - (inst - off[k])) <= np.abs(times[k][j] - (inst - off[k])), j - 1, j)
            idx.append(j)
        return [[int(idx[k][i]) for k in range(n)] for i in range(len(inst))]

    def score(m: NDArray[np.int64], step: int = 1, views: tuple[int, ...] | None = None) -> float:
        views = views or tuple(range(n))
        inst = frames_at(m, step, views)
        if len(inst) * step < min_frames(views):
            return float("inf")
        tot = np.zeros((n, 2))
        for fr in inst:
            tot += hull.uncovered(fr, views, views)
        return float((tot[list(views), 0] / np.maximum(tot[list(views), 1], 1)).sum())

    pair_lags = []
    with progress.task("sync: silhouette pairs", total=n * (n - 1) // 2) as task:
        for a, b in itertools.combinations(range(n), 2):
            best, lag_best = np.inf, 0
            for lag in range(-R, R + 1):
                m = m0.copy()
                m[b] += lag
                v = score(m, step=2, views=(a, b))
                if v < best:
                    best, lag_best = v, lag
            pair_lags.append((a, b, int(m0[b] - m0[a] + lag_best)))
            task.advance()
    m = np.round(robust_lags([(a, b, float(lag)) for a, b, lag in pair_lags], n, {k: float(m0[k]) for k in fixed})).astype(np.int64)
    logger.info("silhouette pairs %s -> lattice offsets %s", pair_lags, m.tolist())
    free = [k for k in range(n) if k not in fixed]
    rad = config.silhouette_shift_px
    grid = np.arange(-rad, rad + 1e-9, 2.0)

    def fit_shifts(m: NDArray[np.int64], *, full: bool) -> None:
        """Coordinate descent over the views' shifts: the whole grid once per view when ``full``, then 3 x 3 steps of
        2 px around each view's shift until none moves (at most 3 rounds). A shift that moves after the first sweep moves
        by a step or two (the other views' shifts moved it), so the local rounds find what a second full sweep did."""
        sh = [tuple(s) for s in hull.shifts]
        for round_ in range(4 if full else 3):
            moved = False
            for k in range(1, n):
                def f(s: tuple[float, float], k: int = k) -> float:
                    trial = list(sh)
                    trial[k] = s
                    hull.set_shifts(trial)
                    return score(m, step=4)
                if full and round_ == 0:
                    cands = list(itertools.product(grid, grid))
                else:
                    near = [float(np.clip(sh[k][i] + d, -rad, rad)) for i in (0, 1) for d in (-2.0, 0.0, 2.0)]
                    cands = [sh[k], *sorted(set(itertools.product(near[:3], near[3:])) - {sh[k]})]  # ties keep the shift
                best = min(cands, key=f)
                moved |= best != sh[k]
                sh[k] = best
            if not moved and (round_ > 0 or not full):
                break
        hull.set_shifts(sh)

    def local(m: NDArray[np.int64], r: int, step: int) -> NDArray[np.int64]:
        """Best lattice offsets within r frames of m for every free view: all combinations up to 4 free views, else coordinate descent."""
        offs = range(-r, r + 1)
        if len(free) <= 4:
            cands = []
            for e in itertools.product(offs, repeat=len(free)):
                c = m.copy()
                c[free] += np.asarray(e, dtype=np.int64)
                cands.append(c)
            return min(cands, key=lambda c: score(c, step=step))
        for _ in range(3):
            before = m.copy()
            for k in free:
                trials = []
                for e in offs:
                    c = m.copy()
                    c[k] += e
                    trials.append(c)
                m = min(trials, key=lambda c: score(c, step=step))
            if (m == before).all():
                break
        return m

    with progress.task("sync: silhouette refinement", total=2) as task:
        fit_shifts(m, full=True)
        m = local(m, 2, 2)
        task.advance()
        fit_shifts(m, full=False)
        m = local(m, 1, 1)
        task.advance()
    s0 = score(m)
    sub = m.astype(np.float64)
    conf = np.full(n, np.inf)
    for k in free:
        v = []
        for e in (-1, 1):
            c = m.copy()
            c[k] += e
            v.append(score(c))
        den = v[0] - 2 * s0 + v[1]
        if den > 0:
            sub[k] += float(np.clip(0.5 * (v[0] - v[1]) / den, -0.5, 0.5))
        conf[k] = (0.5 * (v[0] + v[1]) - s0) / (config.silhouette_contrast * max(s0, 1e-9))
    return SilhouetteResult(
        offsets_s=base + sub * dt, lattice_frames=m, confidence=conf, pair_lags=pair_lags,
        shifts_px=[(float(s[0] / scales[k]), float(s[1] / scales[k])) for k, s in enumerate(hull.shifts)],
        score=s0, num_voxels=hull.num_voxels, voxel_m=hull.step,
    )
