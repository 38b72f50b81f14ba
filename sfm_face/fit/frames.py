"""A mesh per instant (issue 20, part 2): each rig instant's own dense cloud, and the fit tracked through them.

In rig mode (docs/rig.md) ``sparse/0`` holds every synchronized instant as one pose of the phone rig in the subject's
frame: the images ``phoneK/frame_NNNN.png`` of one file name are one instant. `sfm-face fit WS --frames`:

1. **Per-instant clouds** (stage ``instants``, :func:`run_clouds`): for every instant with 2+ registered images, the
   dense stage's own code (:func:`sfm_face.dense.pmvs.densify`, Furukawa & Ponce 2010) on that instant's images only,
   with the rig's poses as they are in ``sparse/0`` (no new SfM, nothing adjusted), their subject masks, and as seeds
   the sparse points that 2+ of those images observe. 3-4 views: 2-image patches, hole filling and the rescue are on
   (the dense stage's choice for <= 4 views); ``FramesConfig.dense`` sets the level. As in the dense stage, masks the
   user or the videos' motion gave are taken as they are: no protrusion pass beyond them (only beyond the subject
   stage's own masks, ``masks_source`` ``auto``). Each cloud is
   ``dense/instants/frame_NNNN.ply`` (COLMAP's frame, like ``dense/points.ply``) with a ``.json`` beside it (its
   figures and the key it was made with): an interrupted run keeps the instants it finished, and the next one makes
   only the others.
2. **Tracking** (stage ``frames``, :func:`run_frames`): the fit of the workspace's mesh (``fit/fitted.obj``, the `fit`
   stage) is refined onto the cloud of the instant it lies on best (the one nearest rest), then each instant from its
   neighbour nearer that one, forward to the last and backward to the first (:func:`sfm_face.fit.track.track_clouds`:
   :data:`TRACK`, two as-rigid-as-possible refinements an instant, the sliding term only where the fit already lies on the
   cloud, the springs of the parts that moved resting on the neighbour's fit), the clouds brought into the model frame (``orientation.json``) and
   every weight's length a share of the mesh's diagonal (fixed over the instants), both refinements with the photometric term
   (``FramesConfig.photo``, :mod:`sfm_face.fit.photo`: the faces' grey levels in every phone kept at the rest instant's,
   :func:`_photo_terms`); with ``FramesConfig.flow.weight`` > 0 the
   vertices' image correspondences from the previous instant (:func:`sfm_face.fit.flow.flow_targets`: optical flow in
   each phone, triangulated with the rig's poses) are soft targets beside the cloud. Writes ``fit/frames/frame_NNNN.obj``
   (the template's vertices and triangles, one topology), ``fit/frames/frames.json`` (per instant: time, points,
   matched share, distance to the cloud) and ``fit/animation.glb`` (:func:`sfm_face.fit.track.write_animation_glb`: a
   morph target per frame after the first, a STEP ``weights`` animation at the instants' times).

A workspace that is not rig mode (photos, `--mode static`, or fewer than 2 instants with 2+ registered images) is
refused in one line before anything is written (:func:`rig_instants`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.dense.config import DenseConfig
from sfm_face.errors import InputError
from sfm_face.fit.flow import FlowConfig, flow_targets
from sfm_face.fit.photo import PhotoConfig
from sfm_face.fit.track import (
    TrackConfig,
    nearest_instant,
    track_clouds,
    tracking_order,
    write_animation_glb,
)
from sfm_face.images import natural_key
from sfm_face.progress import Progress
from sfm_face.workspace import StageResult, Workspace, atomic_dir, atomic_path

logger = logging.getLogger(__name__)

STAGE_CLOUDS = "instants"
STAGE_FRAMES = "frames"
FORMAT = 2  # format of dense/instants/*.ply + .json and of fit/frames/frames.json (2: no protrusion beyond given masks)


_FINE = dataclasses.replace(TrackConfig().refine, tangent=0.01, reject=0.02)
TRACK_BEFORE = TrackConfig(refine=dataclasses.replace(_FINE, spring=1.0, slide=0.0), rest_first=True)
# (before) a one-sided, noisy cloud: vertices beyond its rim (1% of the diagonal along it) unmatched, the springs resting on
# the first fit (not on the previous instant: the noise does not add up), no sliding term (`slide` 0: TrackConfig's 1 held
# the jaw back, worst instants 3.06 / 3.51 / 2.82% against 2.76 / 3.35 / 2.57%, seeds 0-2, the camera gauge), and a
# cloud point further than 2% of the diagonal not matched (`reject`; a tenth of a cloud's points lie 1-2% off the surface,
# and at 5% they pulled the still parts), springs 1
TRACK = TrackConfig(
    coarse=dataclasses.replace(_FINE, rotations=True, spring=10.0, reject=0.06, coverage=2.0, slide=10.0),
    refine=dataclasses.replace(_FINE, rotations=True, spring=3.0, coverage=2.0, slide=10.0), rest_first=True, hold=0.01,
    order="outward", rest_moving=0.02)
# (now) each instant in two refinements, both with as-rigid-as-possible springs (`rotations`: a turning ear or jaw bends
# nothing), the scan -> template term (`coverage` 2: the cloud's points on a part that moved further than the matching
# distance pull the template there), and the sliding term only where the first fit already lies on the instant's cloud
# (`hold` 1% of the diagonal: the still parts keep their place along the surface, the moving ones are free): first stiff
# and wide (springs 10, matches up to 6% of the diagonal: the ears turn 7%), then as before (2%, springs 3).
# scripts/bench_fit.py --track-videos (--track-before for TRACK_BEFORE), seed 0 tuned on, the surface gauge, nothing given:
# worst instant 2.69 -> 2.13%, mean over the 8 instants 1.65 -> 1.33%; seeds 1, 2: worst 3.13 -> 2.20%, 2.52 -> 2.19%, mean
# 1.89 -> 1.61%, 1.76 -> 1.48%; +0.8-1.3 s of tracking per instant (docs/fit.md); the bound, 1.5%, is not met by this
# geometry alone (with FramesConfig.photo, the pictures: met on seeds 0 and 2, 1.60% on seed 1).
# Since 2026-12-25 (issue 20 part 2): tracked outward from the instant the rest fit lies on best (`order`: forward to the last,
# backward to the first, each from its neighbour nearer it; before, from the first instant, whose jaw may be the widest
# open), and the springs of the parts that moved and were followed resting on the neighbour's fit (`rest_moving` 2% of the
# diagonal: not pulled back towards the rest fit's jaw; the still parts' and the unseen ones' on the first fit). With the
# photometric term, the clouds of 2026-12-25, seeds 0-3 (seed 1 tuned on, 3 never seen before): worst instant 1.19 -> 1.13,
# 1.52 -> 1.37, 1.27 -> 1.25, 1.24 -> 1.20%, mean 0.94 -> 0.93, 1.20 -> 1.15, 1.00 -> 0.99, 1.04 -> 1.03%; over all vertices
# (the unseen back too) 0.0-0.2 points worse at most instants (docs/fit.md)


@dataclass(frozen=True, kw_only=True)
class FramesConfig:
    """How `sfm-face fit WS --frames` makes each instant's cloud and tracks the fit through them."""

    dense: DenseConfig = field(default_factory=lambda: DenseConfig(level=1))  # each instant's dense cloud (3-4 images);
    # level 1 (half size): scripts/bench_fit.py --track-videos, 640x360, measured 4-8 s per instant at level 1 against
    # 15-30 s at level 0 on 2 loaded cores, the vertex error within 0.1% of the diagonal of level 0's (docs/fit.md)
    track: TrackConfig = field(default_factory=lambda: TRACK)  # the per-instant refinement (sfm_face.fit.track): TRACK below;
    # TRACK_BEFORE, the tracking before 2026-12-24 night (`scripts/bench_fit.py --track-before`)
    flow: FlowConfig = field(default_factory=FlowConfig)  # image correspondences from instant to instant (scene flow,
    # sfm_face.fit.flow): the fit's vertices carried by each phone's optical flow and triangulated, a soft target each
    # in the refinement beside the cloud (`weight`; 0, the default: off, the nearest-point tracking alone). Weight 1,
    # scripts/bench_fit.py --track-videos --flow-weight 1, seeds 0-2: worst instant 2.56 -> 2.42%, 3.13 -> 3.13%,
    # 2.49 -> 2.37%, but the mean over the instants 1.61 -> 1.68%, 1.90 -> 2.10%, 1.73 -> 1.78% (near rest the targets'
    # noise pulls the fit off; docs/fit.md), +1.1-1.4 s per instant: not better on every seed, so off
    photo: PhotoConfig = field(default_factory=PhotoConfig)  # the photometric term (sfm_face.fit.photo): each face sample's
    # grey level in every phone that sees it kept at its reference (the rest fit at the instant it lies on best), beside the
    # cloud, in both refinements (the coarse one on a blurred pyramid level); `weight` 0: off. scripts/bench_fit.py
    # --track-videos, seeds 0 / 1 / 2 (0 tuned on), off -> on: worst instant 2.07 -> 1.30, 2.23 -> 1.60, 2.19 -> 1.24%, mean
    # 1.33 -> 1.04, 1.55 -> 1.25, 1.48 -> 0.99%; about 3x the tracking's time (docs/fit.md)
    min_images: int = 2  # an instant needs this many registered images (phones) for a cloud; others are left out
    min_points: int = 200  # an instant whose cloud has fewer points is left out of the tracking (named in the log)

    def __post_init__(self) -> None:
        from sfm_face.config import check_value

        check_value(self, "min_images", lo=2, hi=100, integer=True, why="registered images of one instant")
        check_value(self, "min_points", lo=1, integer=True, why="points of one instant's cloud")


_FRAME = re.compile(r"^[^/]+/([^/]+)$")


def rig_instants(workspace: Workspace, rec: Any, *, min_images: int = 2) -> dict[str, list[int]]:
    """Instant name (``frame_NNNN.png``) -> the ids of its registered images (by phone), in time order of the names.

    Raises:
        InputError: not a rig-mode model: images outside phone folders, or fewer than 2 instants with
            ``min_images`` registered images each.
    """
    groups: dict[str, list[tuple[str, int]]] = {}
    loose = 0
    for im in rec.images.values():
        if not im.has_pose:
            continue
        m = _FRAME.match(im.name)
        if m is None:
            loose += 1
            continue
        groups.setdefault(m.group(1), []).append((im.name, int(im.image_id)))
    kept = {name: [i for _, i in sorted(ims)] for name, ims in groups.items() if len(ims) >= min_images}
    if len(kept) < 2:
        why = (f"its {loose} registered images are not in phone folders" if loose and not groups else
               f"{len(kept)} instant(s) with {min_images}+ registered images")
        raise InputError(f"{workspace.root}: --frames needs a rig-mode workspace (synchronized videos: images/phoneK/frame_NNNN.png, "
                         f"2+ instants), but {why}; run `sfm-face run VIDEO... -o {workspace.root} --mode rig`, or fit without --frames")
    return dict(sorted(kept.items(), key=lambda kv: natural_key(kv[0])))


def instant_times(workspace: Workspace, names: list[str]) -> list[float]:
    """Seconds of each instant from the first (``keyframes.json``'s ``instant_s``; 0, 1, 2, ... without it)."""
    kf = workspace.read_json(workspace.keyframes_path) or {}
    by_name = {k.get("name"): k.get("instant_s") for k in kf.get("keyframes", []) if isinstance(k, dict)}
    t = [by_name.get(n) for n in names]
    if any(not isinstance(v, int | float) for v in t) or len(set(t)) != len(t):
        return [float(k) for k in range(len(names))]
    return [float(v) - float(t[0]) for v in t]  # type: ignore[arg-type]


class _InstantModel:
    """The registered images of one instant of a model, with its points: what the dense stage's loaders read
    (``images``, ``points3D``; the poses are the model's, untouched)."""

    def __init__(self, rec: Any, image_ids: list[int]) -> None:
        self.images = {i: rec.images[i] for i in image_ids}
        self.points3D = rec.points3D


def instant_cloud(workspace: Workspace, rec: Any, image_ids: list[int], config: DenseConfig) -> dict[str, NDArray[Any]]:
    """The dense cloud of one instant: the dense stage's patches on ``image_ids`` only (module docstring).

    Returns:
        {"points": (N, 3), "normals": (N, 3), "colours": (N, 3) uint8, "score": (N,), "support": (N,)}, COLMAP's frame.
    """
    from sfm_face.dense.pmvs import densify
    from sfm_face.dense.stage import patch_colours, resolve_level, resolve_protrusion, seed_points
    from sfm_face.dense.views import load_views

    model = _InstantModel(rec, image_ids)
    cfg = resolve_protrusion(resolve_level(config, model), workspace)  # the dense stage's rules: level, no protrusion beyond given masks
    views, index = load_views(workspace, model, levels=cfg.level + 3, mask_margin_px=cfg.mask_margin_px)  # type: ignore[operator]
    points, tracks_all = seed_points(rec, index)
    keep = [k for k, tr in enumerate(tracks_all) if len(np.unique(tr)) >= 2]  # seeds: points 2+ of this instant's images observe
    P, _ = densify(views, points[keep].reshape(-1, 3), [tracks_all[k] for k in keep], cfg)
    colours = patch_colours(views, P)
    return {"points": P.centre, "normals": P.normal, "colours": colours, "score": P.score, "support": P.vstar.sum(1)}


def run_clouds(workspace: Workspace, config: FramesConfig, *, overwrite: bool = False, progress: Progress | None = None) -> StageResult:
    """Stage ``instants``: ``dense/instants/frame_NNNN.ply`` for every instant of the rig model (module docstring).

    Returns:
        ``dense/instants/``; figures: ``instants`` (per name: points, images, seconds, reused), ``seconds_per_instant``.
    Raises:
        InputError: no sparse model, or not a rig-mode one.
    """
    from sfm_face.dense.ply import write_points_ply
    from sfm_face.geometry.ply import check_ply

    progress = progress or Progress()
    rec = workspace.read_sparse_model(min_registered=2, needed_by="the per-instant clouds (--frames)")
    instants = rig_instants(workspace, rec, min_images=config.min_images)
    out_dir = workspace.instant_clouds_dir
    from sfm_face.dense.stage import stage_inputs

    st = workspace.stage(STAGE_CLOUDS, config.dense, FORMAT, inputs=stage_inputs(workspace), after=["mapping", "subject", "refine"],
                         outputs=[out_dir], overwrite=overwrite)
    if st.current:
        return st.skipped(out_dir)
    # what each cloud is made from: an instant's cloud whose sidecar holds this key is reused (an interrupted run resumes)
    key = json.dumps([st.config_hash, st.record, FORMAT], sort_keys=True, default=str)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob("*.ply"):
        if stale.stem not in {Path(n).stem for n in instants}:
            stale.unlink()
            stale.with_suffix(".json").unlink(missing_ok=True)
    figures: dict[str, Any] = {}
    with progress.task("fit --frames: a dense cloud per instant", total=len(instants)) as task:
        for name, image_ids in instants.items():
            ply = workspace.instant_cloud_path(name)
            side = ply.with_suffix(".json")
            prior = workspace.read_json(side) or {}
            reused = False
            if not overwrite and prior.get("key") == key and ply.exists():
                try:
                    check_ply(ply, shown=ply, fix="rerun `sfm-face fit WS --frames`")
                    reused = True
                except InputError:
                    reused = False
            if reused:
                fig = {k: prior[k] for k in ("points", "images", "seconds") if k in prior}
            else:
                t0 = time.perf_counter()
                c = instant_cloud(workspace, rec, image_ids, config.dense)
                write_points_ply(ply, c["points"], c["normals"], c["colours"], c["score"], c["support"])
                fig = {"points": len(c["points"]), "images": len(image_ids), "seconds": round(time.perf_counter() - t0, 3)}
                Workspace.write_json(side, {"format_version": FORMAT, "key": key, **fig,
                                            "images_used": [rec.images[i].name for i in image_ids]})
                logger.info("fit --frames: %s: %d points from %d images in %.1f s", name, fig["points"], len(image_ids), fig["seconds"])
            figures[name] = {**fig, "reused": reused}
            task.advance()
    made = [f["seconds"] for f in figures.values() if not f["reused"]]
    return st.done({"instants": figures, "clouds": len(figures),
                    "seconds_per_instant": round(float(np.median(made)), 3) if made else None}, path=out_dir)


def _read_fitted(path: Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    from sfm_face.fit.template import _read_obj

    return _read_obj(path)


def run_frames(workspace: Workspace, config: FramesConfig, *, overwrite: bool = False, progress: Progress | None = None) -> StageResult:
    """Stage ``frames``: the fit tracked through the per-instant clouds -> ``fit/frames/``, ``fit/animation.glb``.

    Needs the ``fit`` stage's ``fit/fitted.obj`` and the ``instants`` stage's clouds (:func:`run_clouds`).

    Returns:
        ``fit/animation.glb``.
    Raises:
        InputError: no fit (run `sfm-face fit WS` first), fewer than 2 instants with a cloud of ``min_points``.
    """
    from sfm_face.dense.ply import read_points_ply
    from sfm_face.fit.nonrigid import vertex_normals
    from sfm_face.fit.stage import STAGE as FIT_STAGE
    from sfm_face.geometry import frame

    progress = progress or Progress()
    fitted = workspace.fitted_mesh_path
    if not fitted.exists():
        raise InputError(f"{fitted}: no fit to track; run `sfm-face fit {workspace.root}` first")
    folder = workspace.instant_clouds_dir
    names = sorted((f"{p.stem}.png" for p in folder.glob("*.ply") if p.with_suffix(".json").exists()) if folder.is_dir() else [],
                   key=natural_key)
    st = workspace.stage(STAGE_FRAMES, config.track, config.min_points, config.flow, *([config.photo] if config.photo.weight > 0 else []), FORMAT, inputs=[workspace.orientation_path],
                         after=[FIT_STAGE, STAGE_CLOUDS], outputs=[workspace.fit_frames_dir, workspace.fit_animation_path],
                         overwrite=overwrite)
    if st.current:
        return st.skipped(workspace.fit_animation_path)
    t0 = time.perf_counter()
    vertices, triangles = _read_fitted(fitted)
    model_from_colmap = frame.load(workspace) or frame.Similarity.identity()
    fit_doc = workspace.read_json(workspace.fit_json_path) or {}
    diag = float(fit_doc.get("scan_diagonal") or np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    clouds, used, left_out = [], [], []
    for name in names:
        pts = read_points_ply(workspace.instant_cloud_path(name))
        if len(pts) < config.min_points:
            left_out.append(name)
            continue
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
        nrm = np.stack([pts["nx"], pts["ny"], pts["nz"]], axis=1).astype(np.float64)
        clouds.append((model_from_colmap.apply(xyz), model_from_colmap.apply_directions(nrm)))
        used.append(name)
    if left_out:
        logger.warning("fit --frames: %d instant(s) with fewer than %d cloud points left out: %s", len(left_out), config.min_points,
                       ", ".join(left_out))
    if len(clouds) < 2:
        raise InputError(f"{workspace.instant_clouds_dir}: {len(clouds)} instant(s) with a cloud of {config.min_points}+ points; "
                         "tracking needs 2 or more (check the masks of the instants, WS/masks)")
    # the template's winding may be inside out for the clouds' normals: turn it for the refinement when most disagree
    from scipy.spatial import cKDTree

    tris = triangles
    _, near = cKDTree(clouds[0][0]).query(vertices)
    if np.median(np.einsum("ij,ij->i", vertex_normals(vertices, tris), clouds[0][1][near])) < 0:
        tris = tris[:, [0, 2, 1]]
    flow_figures: dict[str, Any] = {}
    targets = None
    if config.flow.weight > 0:
        rec = workspace.read_sparse_model(min_registered=2, needed_by="the tracking's image correspondences (--frames)")
        ids = rig_instants(workspace, rec, min_images=config.min_images)
        colmap_from_model = model_from_colmap.inverse()
        tracks: dict[str, NDArray[np.float64]] = {}

        def targets(k: int, x: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
            nonlocal tracks
            t_flow = time.perf_counter()
            idx, goal, fig, tracks = flow_targets(workspace.images_dir, rec, ids[used[k - 1]], ids[used[k]], colmap_from_model.apply(x),
                                                  tris, config.flow, tracks)
            goal = model_from_colmap.apply(goal) if len(goal) else goal
            if config.flow.on_cloud > 0 and len(goal):
                near = cKDTree(clouds[k][0]).query(goal)[0] < config.flow.on_cloud * diag  # the target lies on the instant's cloud
                idx, goal = idx[near], goal[near]
            flow_figures[used[k]] = {**fig, "targets": len(idx), "seconds": round(time.perf_counter() - t_flow, 3)}
            return idx, goal

    track_cfg = config.track
    if targets is not None and (track_cfg.order != "forward" or track_cfg.passes != 1):  # the flow runs from each previous instant
        logger.info("fit --frames: the image correspondences track forward in one pass (TrackConfig.order 'forward', passes 1)")
        track_cfg = dataclasses.replace(track_cfg, order="forward", passes=1)
    first = nearest_instant(vertices, clouds)  # the instant the rest fit lies on best: tracked first, the photometric reference
    times = instant_times(workspace, used)
    photo = _photo_terms(workspace, config, used, clouds, vertices, tris, model_from_colmap, diag, first, track_cfg) \
        if config.photo.weight > 0 else None
    with progress.task("fit --frames: tracking", total=1) as task:
        results = track_clouds(vertices, tris, clouds, track_cfg, diagonal=diag, targets=targets, target_weight=config.flow.weight,
                               photo=photo, first=first)
        task.advance()
    from sfm_face.fit.stage import _write_plain_obj, distance_to_surface

    per: dict[str, Any] = {}
    for name, (pts, _), r, t in zip(used, clouds, results, times, strict=True):
        # the distance of each cloud point to the tracked surface, over the points near it (the cloud's own outliers
        # and the parts the template lacks left out at the refinement's rejection distance)
        d = distance_to_surface(pts, r.vertices, triangles) / diag
        near_pts = d[d < config.track.refine.reject]
        per[name] = {"time_s": round(t, 6), "points": len(pts), "matched": float(r.matched.mean()), "iterations": r.iterations,
                     "cloud_to_fit_p90_rel": float(np.percentile(near_pts, 90)) if len(near_pts) else None,
                     "matched_vertices": r.matched.astype(np.int8), **({"flow": flow_figures[name]} if name in flow_figures else {})}
    frames = [r.vertices for r in results]
    with atomic_dir(workspace.fit_frames_dir) as tmp:
        for name, x in zip(used, frames, strict=True):
            _write_plain_obj(tmp / f"{Path(name).stem}.obj", x, triangles)
        Workspace.write_json(tmp / "frames.json", {"format_version": FORMAT, "frames": per, "left_out": left_out,
                                                  "vertices": len(vertices), "faces": len(triangles), "diagonal": diag})
    orientation = frame.read(workspace) or {}
    mpu = 0.001 if orientation.get("units") == "mm" else None
    with atomic_path(workspace.fit_animation_path, suffix=".glb") as tmp_glb:
        write_animation_glb(tmp_glb, frames, triangles, times, metres_per_unit=mpu)
    rel = [f["cloud_to_fit_p90_rel"] for f in per.values() if f["cloud_to_fit_p90_rel"] is not None]
    figures = {"frames": len(frames), "left_out": left_out, "vertices": len(vertices), "faces": len(triangles),
               "instants": {n: {k: v for k, v in f.items() if k != "matched_vertices"} for n, f in per.items()},
               "matched_min": min(f["matched"] for f in per.values()),
               "cloud_to_fit_p90_rel_max": max(rel) if rel else None, "seconds_tracking": round(time.perf_counter() - t0, 3)}
    logger.info("fit --frames: %d frames of %d vertices -> %s, %s", len(frames), len(vertices), workspace.fit_frames_dir,
                workspace.fit_animation_path)
    return st.done(figures, path=workspace.fit_animation_path)


def _photo_terms(workspace: Workspace, config: FramesConfig, used: list[str], clouds: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
                 vertices: NDArray[np.float64], triangles: NDArray[np.int64], model_from_colmap: Any, diagonal: float, ref_k: int,
                 track_cfg: TrackConfig) -> Any:
    """The tracking's photometric terms (``track_clouds``' ``photo``): each instant's phones as :class:`sfm_face.fit.photo.View`
    in the model frame, the reference colours of the rest fit ``vertices`` at the instant ``ref_k`` whose cloud it lies on
    best (:func:`sfm_face.fit.track.nearest_instant`); with the reference "previous", each instant's from the instant it is
    tracked from (``track_cfg``'s order)."""
    from sfm_face.fit.photo import PhotoTerm, make_view, reference_colours
    from sfm_face.images import read_image

    pc = config.photo
    rec = workspace.read_sparse_model(min_registered=2, needed_by="the tracking's photometric term (--frames)")
    ids = rig_instants(workspace, rec, min_images=config.min_images)
    cm = model_from_colmap.inverse()  # colmap_from_model: x_c = s R x + t
    levels = max(pc.coarse_level, pc.fine_level) + 1
    views = []
    for name in used:
        vs = []
        for i in ids[name]:
            im = rec.images[i]
            T = np.asarray(im.cam_from_world().matrix())  # cam_from_colmap
            cam_from_model = np.concatenate([T[:, :3] @ (cm.s * cm.R), (T[:, :3] @ cm.t + T[:, 3])[:, None]], axis=1)
            K = np.asarray(rec.cameras[im.camera_id].calibration_matrix(), np.float64)
            vs.append(make_view(read_image(workspace.images_dir / im.name, grayscale=True), K, cam_from_model, levels=levels,
                                normalise_px=pc.normalise_px))
        views.append(vs)
    on_ref = vertices
    if pc.settle:  # the rest fit refined onto the reference instant's cloud by the tracking alone (one refinement, one pass)
        settle = dataclasses.replace(config.track, order="forward", passes=1)
        on_ref = track_clouds(vertices, triangles, [clouds[ref_k]], settle, diagonal=diagonal)[0].vertices
    came_from = dict(tracking_order(len(used), track_cfg.order, ref_k))
    rest_ref = {lv: reference_colours(views[ref_k], on_ref, triangles, pc, lv) for lv in {pc.coarse_level, pc.fine_level}}
    logger.info("fit --frames: photometric reference at %s", used[ref_k])

    def photo(k: int, which: str, prev: NDArray[np.float64]) -> PhotoTerm:
        level = pc.coarse_level if which == "coarse" else pc.fine_level
        weight = pc.coarse_weight if which == "coarse" and pc.coarse_weight is not None else pc.weight
        src = came_from[k]
        ref = rest_ref[level] if pc.reference == "rest" or src is None else reference_colours(views[src], prev, triangles, pc, level)
        return PhotoTerm(views[k], triangles, ref[0], ref[1], pc, level, weight)

    return photo


def check_rig(workspace: Workspace, config: FramesConfig) -> dict[str, list[int]]:
    """Refuse a workspace that is not rig mode before anything is written (:func:`rig_instants`)."""
    rec = workspace.read_sparse_model(min_registered=2, needed_by="the per-instant clouds (--frames)")
    return rig_instants(workspace, rec, min_images=config.min_images)


def run(workspace: Workspace, config: FramesConfig, *, overwrite: bool = False, progress: Progress | None = None) -> tuple[StageResult, StageResult]:
    """Both stages: the per-instant clouds, then the tracking (module docstring)."""
    clouds = run_clouds(workspace, config, overwrite=overwrite, progress=progress)
    return clouds, run_frames(workspace, config, overwrite=overwrite, progress=progress)


__all__ = ["STAGE_CLOUDS", "STAGE_FRAMES", "TRACK", "TRACK_BEFORE", "FramesConfig", "check_rig", "instant_cloud", "instant_times", "rig_instants", "run",
           "run_clouds", "run_frames"]
