"""Camera refinement from patches: subject tracks measured in the images, then a bundle adjustment.

With a few phones the sparse model's tracks lie mostly on the background (it changes from phone
to phone, so nearly all its tracks have two views) and the few on the subject leave the relative
poses weakly fixed: 4-phone Spot in a barn, 370 subject points, all in 2-3 views; the poses come
out 0.05-0.1 deg off, enough to split the dense surface into layers. Furukawa & Ponce ("Accurate
camera calibration from multi-view stereo and bundle adjustment", IJCV 2009) add the patches of a
quick dense pass as tracks:

1. a coarse dense pass on the subject (:func:`sfm_face.dense.pmvs.densify` at pyramid level 1,
   one round, no hole filling);
2. every kept patch is tracked in each image of its V*: the reference image's window around the
   patch centre is warped into the image by the patch plane's homography and the warp's
   translation is searched in 2D (not along the current epipolar line, so the measurement does
   not inherit the current poses' error), the NCC peak refined to sub-pixel by a parabola per axis;
3. a bundle adjustment over the sparse points and these tracks (robust loss, intrinsics refined
   as in the mapping), after which the poses, intrinsics and sparse points of ``sparse/0`` are
   replaced, the model moved back onto its old camera centres by a similarity (so that the
   subject box of ``subject.json`` stays in place). The tracks themselves are not kept: ``sparse/0``
   stays consistent with ``database.db``.

Simulated with exact subject observations and 0.15-0.2 px noise, 2000-3000 such tracks take the
relative rotations of the demo and Spot from 0.074 deg to 0.011-0.017 deg (docs/dense.md).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from numpy.typing import NDArray

from sfm_face.config import MapperConfig
from sfm_face.dense.config import DenseConfig
from sfm_face.dense.photo import Cameras, sample
from sfm_face.dense.pmvs import densify
from sfm_face.dense.views import View, load_views
from sfm_face.errors import ConfigError
from sfm_face.progress import Progress
from sfm_face.workspace import StageResult, Workspace, atomic_dir

logger = logging.getLogger(__name__)

STAGE = "refine"
FORMAT = 1


@dataclass(frozen=True, kw_only=True)
class RefineConfig:
    """Camera refinement from patch tracks (see the module docstring)."""

    enabled: bool = True  # run it at all
    max_images: int = 8  # only for captures of at most this many registered images: the gain was measured on 4 phones
    # (relative rotations 0.07-0.09 -> 0.01-0.02 deg); with more views the sparse tracks are long (templeSparseRing, 16
    # views: mean track length 4) and the coarse pass grows with the views
    level: int = 1  # pyramid level of the coarse dense pass (1: a quarter of the pixels, ~5x faster than level 0)
    max_tracks: int = 4000  # patches tracked at most (evenly subsampled; simulation: 3000 tracks at 0.15 px reach 0.017 deg)
    window_px: int = 11  # side of the tracked window in the reference image, full-resolution pixels (odd)
    search_px: float = 2.0  # the window is searched this far (px) from where the current poses put it, in 2D
    search_step_px: float = 0.5  # step of the search grid (px); the peak is refined to sub-pixel
    min_ncc: float = 0.9  # a track's observation needs this NCC at its peak (Spot: 0.8 -> 0.9 p90 error under the true
    # cameras 0.60 -> 0.44 px)
    min_texture: float = 3.0  # std (grey levels) of the reference window below which a patch is not tracked
    loss_scale_px: float = 0.25  # Cauchy scale of the bundle adjustment (Spot, relative rotations: 0.045 deg at 0.5, 0.037 at 0.25)
    rounds: int = 1  # coarse pass + tracking + adjustment rounds
    normal_neighbours: int = 30  # the tracked windows are warped by the plane of PCA normals over this many nearest patches
    # (surface_normals; Spot, true cameras: track error p90 0.31 -> 0.24 px, drift from the true poses 0.032 -> 0.025 deg;
    # 16: 0.27 px); 0: the patches' own normals
    max_view_angle_deg: float = 60.0  # observations of views seeing the patch beyond this angle from its normal are not made
    # (Spot, true cameras: track error p90 0.50 -> 0.31 px at 60; the tracked poses drift 0.032 deg from the truth instead of 0.039);
    # the reference is the patch's most frontal view of V*

    def __post_init__(self) -> None:
        if self.window_px < 3 or self.window_px % 2 == 0:
            raise ConfigError(f"refine.window_px={self.window_px}: must be odd and >= 3; use 11")
        if not (self.search_px > 0 and self.search_step_px > 0 and self.search_step_px <= self.search_px):
            raise ConfigError(f"refine.search_px={self.search_px}, search_step_px={self.search_step_px}: need 0 < step <= search; use 2 and 0.5")
        if not 0 < self.min_ncc < 1:
            raise ConfigError(f"refine.min_ncc={self.min_ncc}: must be in (0, 1); use 0.8")
        for name in ("max_images", "max_tracks", "rounds"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"refine.{name}={v!r}: must be an integer >= 1")
        if self.level not in (0, 1, 2):
            raise ConfigError(f"refine.level={self.level}: use 0, 1 or 2")


@dataclass(frozen=True, kw_only=True)
class Tracks:
    """Observations of T tracked patches: per track, the views and the pixels (pinhole frame of the views)."""

    view: NDArray[np.int64]  # (M,) view index of each observation
    track: NDArray[np.int64]  # (M,) track index of each observation
    xy: NDArray[np.float64]  # (M, 2) pixel (COLMAP convention) in the undistorted view
    xyz: NDArray[np.float64]  # (T, 3) patch centres (initial 3D points)
    source: NDArray[np.int64]  # (T,) index of each track's patch in the arrays given to track_patches


def _homographies(cams: Cameras, ref: NDArray[np.int64], j: int, centre: NDArray[np.float64], normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, 3, 3) homographies from reference pixels to view-j pixels induced by each patch's plane.

    A reference ray X = C_r + lam A_r (u, 1) meets the plane n.(X - c) = 0 at lam = s / (n^T A_r (u, 1)) with
    s = n.(c - C_r); its image in j is e + lam M (u, 1) with M = K_j R_j A_r and e = K_j (R_j C_r + t_j), so
    H ~ M + e (n^T A_r) / s.
    """
    M = cams.KRA[j, ref]  # (B, 3, 3)
    e = cams.e[j, ref]  # (B, 3)
    nA = np.einsum("bi,bij->bj", normal, cams.A[ref])  # (B, 3)
    s = np.einsum("bi,bi->b", normal, centre - cams.C[ref])
    s = np.where(np.abs(s) < 1e-12, 1e-12, s)
    return M + e[:, :, None] * nA[:, None, :] / s[:, None, None]


def _apply(H: NDArray[np.float64], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, 3, 3) homographies applied to (B, K, 2) points -> (B, K, 2)."""
    x = np.einsum("bij,bkj->bki", H[:, :, :2], uv) + H[:, None, :, 2]
    z = x[..., 2:3]
    return x[..., :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)


def _normalise(a: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    a = a - a.mean(axis=-1, keepdims=True)
    std = np.sqrt((a * a).mean(axis=-1))
    return a / np.maximum(std, 1e-6)[..., None], std


def track_patches(views: list[View], centre: NDArray[np.float64], normal: NDArray[np.float64], ref: NDArray[np.int64],
                  vstar: NDArray[np.bool_], config: RefineConfig) -> Tracks:
    """Measure where every patch's reference window lies in each view of its V* (2D search, sub-pixel peak).

    Args:
        views: the undistorted views.
        centre: (B, 3) patch centres.
        normal: (B, 3) unit normals.
        ref: (B,) reference views.
        vstar: (B, V) photo-consistent views (reference included).
        config: window, search grid, NCC bound.
    Returns:
        The tracks with at least two observations (the reference and one more).
    """
    cams = Cameras.of(views)
    B, V = vstar.shape
    to_cam = cams.C[None, :, :] - centre[:, None, :]  # (B, V, 3)
    cosv = np.einsum("bvi,bi->bv", to_cam, normal) / np.linalg.norm(to_cam, axis=2)
    usable = vstar & (cosv >= np.cos(np.radians(config.max_view_angle_deg)))
    ref = np.where(usable.any(1), np.argmax(np.where(vstar, cosv, -2.0), axis=1), ref)
    vstar = usable
    h = config.window_px // 2
    gx, gy = np.meshgrid(np.arange(-h, h + 1, dtype=np.float64), np.arange(-h, h + 1, dtype=np.float64))
    win = np.stack([gx.ravel(), gy.ravel()], 1)  # (K, 2)
    n_steps = int(round(config.search_px / config.search_step_px))
    steps = np.arange(-n_steps, n_steps + 1) * config.search_step_px
    ox, oy = np.meshgrid(steps, steps)
    offsets = np.stack([ox.ravel(), oy.ravel()], 1)  # (O, 2), row-major over (dy, dx)
    S = len(steps)
    # Reference windows at the patch centres' projections.
    x = np.einsum("bij,bj->bi", cams.R[ref], centre) + cams.t[ref]
    c_ref = np.einsum("bij,bj->bi", cams.K[ref][:, :2, :2], x[:, :2] / x[:, 2:3]) + cams.K[ref][:, :2, 2]
    images = [v.pyramid[0] for v in views]
    ref_vals = np.empty((B, len(win)), np.float32)
    for r in np.unique(ref):
        sel = np.nonzero(ref == r)[0]
        ref_vals[sel] = sample(images[r], c_ref[sel, None, :] + win[None], 0)
    ref_n, ref_std = _normalise(ref_vals)
    textured = ref_std >= config.min_texture
    obs_view, obs_track, obs_xy = [ref[textured]], [np.nonzero(textured)[0]], [c_ref[textured]]
    counts = np.ones(B, np.int64) * textured
    chunk = max(1, min(2_000_000 // (len(offsets) * len(win)), 30000 // len(offsets)))  # remap rows < SHRT_MAX
    for j in range(V):
        sel_all = np.nonzero(vstar[:, j] & (ref != j) & textured)[0]
        for a in range(0, len(sel_all), chunk):
            sel = sel_all[a : a + chunk]
            H = _homographies(cams, ref[sel], j, centre[sel], normal[sel])
            base = _apply(H, c_ref[sel, None, :] + win[None])  # (b, K, 2)
            pts = base[:, None, :, :] + offsets[None, :, None, :]  # (b, O, K, 2)
            vals = sample(images[j], pts.reshape(-1, len(win), 2), 0).reshape(len(sel), len(offsets), len(win))
            vn, _ = _normalise(vals)
            ncc = np.einsum("bok,bk->bo", vn, ref_n[sel]) / len(win)  # (b, O)
            best = np.argmax(ncc, axis=1)
            iy, ix = np.divmod(best, S)
            inner = (ix > 0) & (ix < S - 1) & (iy > 0) & (iy < S - 1)
            peak = ncc[np.arange(len(sel)), best]
            ok = inner & (peak >= config.min_ncc)
            grid = ncc.reshape(len(sel), S, S)
            k = np.nonzero(ok)[0]
            cy, cx = iy[k], ix[k]
            nb = np.stack([grid[k, cy + dy, cx + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], 1)  # (k, 9)
            sub = _quadratic_peak(nb)
            delta = np.stack([steps[cx] + sub[:, 0] * config.search_step_px, steps[cy] + sub[:, 1] * config.search_step_px], 1)
            centre_j = _apply(H[k], c_ref[sel[k], None, :])[:, 0]
            obs_view.append(np.full(len(k), j))
            obs_track.append(sel[k])
            obs_xy.append(centre_j + delta)
            counts[sel[k]] += 1
    view = np.concatenate(obs_view)
    track = np.concatenate(obs_track)
    xy = np.concatenate(obs_xy)
    keep = counts[track] >= 2
    # Renumber the kept tracks 0..T-1.
    used, inverse = np.unique(track[keep], return_inverse=True)
    return Tracks(view=view[keep], track=inverse, xy=xy[keep], xyz=centre[used], source=used)


# Least-squares fit of f = a + b x + c y + d x^2 + e x y + g y^2 to a 3x3 neighbourhood (x, y in -1, 0, 1, row-major).
_NB = np.array([[1.0, x, y, x * x, x * y, y * y] for y in (-1, 0, 1) for x in (-1, 0, 1)])
_NB_PINV = np.linalg.pinv(_NB)  # (6, 9)


def _quadratic_peak(values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sub-pixel vertex (in grid steps, within [-1, 1]) of the 2D quadric fitted to (N, 9) 3x3 neighbourhoods.

    A full 2D quadric, not one parabola per axis: an NCC peak elongated along a slanted direction (an edge,
    a foreshortened patch) has its per-axis maxima off the true vertex, always to the same side.
    """
    a = values.astype(np.float64) @ _NB_PINV.T  # (N, 6)
    hxx, hxy, hyy = 2 * a[:, 3], a[:, 4], 2 * a[:, 5]
    det = hxx * hyy - hxy * hxy
    ok = (det > 1e-12) & (hxx < 0)  # a maximum
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(ok, (-hyy * a[:, 1] + hxy * a[:, 2]) / det, 0.0)
        y = np.where(ok, (hxy * a[:, 1] - hxx * a[:, 2]) / det, 0.0)
    return np.clip(np.stack([x, y], 1), -1.0, 1.0)


def surface_normals(centre: NDArray[np.float64], normal: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """Normals of the patches' surface: PCA of each centre's ``k`` nearest centres, oriented like ``normal``.

    A patch's own normal (optimised on its few views) is off by ~10 deg (median; Spot); the window warp of the
    tracking inherits it (a 12 deg error biases the 2D match by 0.1 px median, 0.4 px max on a plane). The
    neighbourhood of a few cells fixes the tangent plane better.
    """
    from scipy.spatial import cKDTree

    if len(centre) < k:
        return normal
    _, idx = cKDTree(centre).query(centre, k=k)
    nb = centre[idx] - centre[idx].mean(1, keepdims=True)  # (N, k, 3)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    return np.where((np.einsum("ni,ni->n", n, normal) < 0)[:, None], -n, n)


def _subsample(P: Any, max_tracks: int, seed: int = 0) -> NDArray[np.int64]:
    """Indices of at most ``max_tracks`` patches, evenly spread (a seeded random subset)."""
    n = len(P)
    if n <= max_tracks:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, max_tracks, replace=False))


def _distorted(im: Any, xy_pinhole: NDArray[np.float64], K: NDArray[np.float64]) -> NDArray[np.float64]:
    """Undistorted pinhole pixels of a view -> pixels of its original (distorted) image."""
    n = np.c_[xy_pinhole, np.ones(len(xy_pinhole))] @ np.linalg.inv(K).T
    return np.asarray(im.camera.img_from_cam(n, check_cheirality=False), np.float64).reshape(-1, 2)


def augmented_bundle_adjustment(rec: Any, views: list[View], tracks: Tracks, image_ids: list[int], mapper: MapperConfig,
                                config: RefineConfig, *, log_path: Path | None = None) -> dict[str, Any]:
    """Bundle-adjust ``rec`` together with the patch tracks; ``rec``'s poses, intrinsics and points are updated in place.

    The tracks live in a temporary copy of the model (their 2D points are not in the COLMAP database);
    only the adjusted poses, intrinsics and sparse points are copied back, after a similarity that puts
    the camera centres back where they were.
    """
    from sfm_face.geometry.transforms import umeyama
    from sfm_face.sfm.adjust import adjustment_options
    from sfm_face.sfm.mapping import pipeline_options
    from sfm_face.sfm.rig import _stderr_to

    aug = pycolmap.Reconstruction()
    for cam in rec.cameras.values():
        aug.add_camera_with_trivial_rig(cam)
    extra: dict[int, list[NDArray[np.float64]]] = {}
    for v, iid in enumerate(image_ids):
        sel = tracks.view == v
        extra[iid] = [_distorted(rec.images[iid], tracks.xy[sel], views[v].K)]
    first_new: dict[int, int] = {}
    for iid in image_ids:
        im = rec.images[iid]
        pts = [p.xy for p in im.points2D]
        first_new[iid] = len(pts)
        new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid)
        new.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy=np.asarray(p)) for p in pts] + [pycolmap.Point2D(xy=p) for p in extra[iid][0]])
        aug.add_image_with_trivial_frame(new, im.cam_from_world())
    old_ids: dict[int, int] = {}
    for pid, p in rec.points3D.items():
        old_ids[pid] = aug.add_point3D(p.xyz, pycolmap.Track(p.track.elements), p.color)
    # New tracks: observation k of view v is point2D first_new[iid] + (its rank among view v's observations).
    rank = np.zeros(len(tracks.view), np.int64)
    for v in range(len(image_ids)):
        sel = np.nonzero(tracks.view == v)[0]
        rank[sel] = np.arange(len(sel))
    order = np.argsort(tracks.track, kind="stable")
    bounds = np.searchsorted(tracks.track[order], np.arange(len(tracks.xyz) + 1))
    for t in range(len(tracks.xyz)):
        obs = order[bounds[t] : bounds[t + 1]]
        track = pycolmap.Track()
        for o in obs:
            iid = image_ids[int(tracks.view[o])]
            track.add_element(iid, int(first_new[iid] + rank[o]))
        aug.add_point3D(tracks.xyz[t], track, np.zeros(3, np.uint8))
    popts = pipeline_options(mapper, len(image_ids))
    opts = adjustment_options(mapper)
    opts.refine_focal_length = popts.ba_refine_focal_length
    opts.refine_principal_point = popts.ba_refine_principal_point
    opts.refine_extra_params = popts.ba_refine_extra_params
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = config.loss_scale_px
    before = [np.asarray(rec.images[i].projection_center()) for i in image_ids]
    with _stderr_to(log_path):
        pycolmap.bundle_adjustment(aug, opts)
    after = [np.asarray(aug.images[i].projection_center()) for i in image_ids]
    s, R, t = umeyama(np.array(after), np.array(before))
    aug.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
    for cid, cam in aug.cameras.items():
        rec.cameras[cid].params = cam.params
    for iid in image_ids:
        rec.frames[rec.images[iid].frame_id].rig_from_world = aug.images[iid].cam_from_world()
    for pid, aid in old_ids.items():
        rec.points3D[pid].xyz = aug.points3D[aid].xyz
    moved = [float(np.linalg.norm(np.asarray(aug.images[i].projection_center()) - b)) for i, b in zip(image_ids, before, strict=True)]
    return {"tracks": len(tracks.xyz), "observations": len(tracks.view), "centre_moved_max": max(moved)}


def run(workspace: Workspace, config: RefineConfig, dense: DenseConfig, mapper: MapperConfig, *, overwrite: bool = False,
        progress: Progress | None = None) -> StageResult:
    """Refine the cameras of ``sparse/0`` from patch tracks on the subject (see the module docstring).

    Skipped (nothing written) when disabled, in rig mode (images in phone folders are one rig) and
    above ``max_images`` registered images. Resumable: the manifest records the model it refined;
    the refined ``sparse/0`` is current while the mapping, the subject and this config are.

    Returns:
        ``sparse/0``.
    """
    progress = progress or Progress()
    model_dir = workspace.sparse_model_dir(0)
    rec = workspace.read_sparse_model(min_registered=2, needed_by="camera refinement")
    image_ids = sorted((i for i, im in rec.images.items() if im.has_pose), key=lambda i: rec.images[i].name)
    st = workspace.stage(STAGE, config, dense, mapper, FORMAT, after=["mapping", "subject"], updates=[model_dir], overwrite=overwrite)
    if st.current:
        return st.skipped(model_dir)
    why = None
    if not config.enabled:
        why = "off"
    elif mapper.rig:
        why = "rig mode (the rig adjustment ties the phones)"
    elif len(image_ids) > config.max_images:
        why = f"{len(image_ids)} images > max_images {config.max_images}"
    elif len(image_ids) < 3:
        why = f"{len(image_ids)} registered images (the refined cameras are put back in the mapped frame by their centres: 3 or more)"
    elif workspace.read_subject().get("masks_source") in (None, "none"):
        why = "no subject masks (the coarse pass would cover the whole frames)"
    if why is not None:
        logger.info("refine: skipped (%s)", why)
        workspace.update_report(STAGE, {"skipped": why})
        return StageResult(stage=STAGE, path=model_dir, figures={"skipped": why}, ran=False)
    t0 = time.perf_counter()
    figs: dict[str, Any] = {"rounds": []}
    cheap = dataclasses.replace(dense, level=config.level, rounds=1, fill=False, contour=False, rescue=False, protrusion=False)
    with progress.task("refine cameras (patch tracks)", total=config.rounds) as task:
        for _ in range(config.rounds):
            views, index = load_views(workspace, rec, levels=cheap.level + 3, mask_margin_px=dense.mask_margin_px)
            ids = list(rec.points3D.keys())
            pts = np.array([rec.points3D[p].xyz for p in ids], np.float64).reshape(-1, 3)
            trk = [np.array([index[e.image_id] for e in rec.points3D[p].track.elements if e.image_id in index], np.int64) for p in ids]
            P, _ = densify(views, pts, trk, cheap)
            normals = surface_normals(P.centre, P.normal, config.normal_neighbours) if config.normal_neighbours > 0 else P.normal
            sel = _subsample(P, config.max_tracks)
            tracks = track_patches(views, P.centre[sel], normals[sel], P.ref[sel], P.vstar[sel], config)
            view_ids = sorted(index, key=lambda i: index[i])
            if len(tracks.xyz) == 0:
                figs["rounds"].append({"patches": len(P), "tracks": 0})
                break
            r = augmented_bundle_adjustment(rec, views, tracks, view_ids, mapper, config, log_path=workspace.logs_dir / "pycolmap_refine.log")
            figs["rounds"].append({"patches": len(P), **r})
            task.advance()
    with atomic_dir(model_dir) as tmp:
        rec.write(str(tmp))
    figs["seconds"] = round(time.perf_counter() - t0, 3)
    result = st.done(figs, path=model_dir)
    logger.info("refine: %s tracks, %.1f s", [r.get("tracks") for r in figs["rounds"]], figs["seconds"])
    return result
