"""Rig mode: static phones filming a moving subject, reconstructed in the subject's frame.

Relative to the subject the phones move together: each synchronized instant is one pose of a
rig whose sensors are the phones (COLMAP's rigs and frames). The keyframe layout says which
image is which: ``phoneK/frame_NNNN.png``, the folder is the sensor and the file name the
frame (the same name = the same instant).

After the incremental mapping has registered the images one by one (each with its own pose),
:func:`apply_rig` hands pycolmap the rig configuration with phone1 as the reference sensor:
``pycolmap.apply_rig_config`` derives every phone's ``sensor_from_rig`` from the registered
images (COLMAP's rig configurator) and groups the images of one instant into one frame, then a
bundle adjustment refines ``rig_from_world`` per instant and ``sensor_from_rig`` per phone
(shared by every instant) with the points. ``cam_from_world`` of an image is then
``sensor_from_rig(phone) @ rig_from_world(instant)``.

Phones of one image size share one focal length, kept fixed in that adjustment: the median
of the mapping's per-phone estimates to start, then the value that minimises the adjustment's
cost (:func:`search_shared_focal`), and the rig is adjusted again with it. With a ChArUco board
(`--scale board:`) the scale stage replaces it by the board's and adjusts again
(:func:`readjust_with_focal`, :mod:`sfm_face.scale.calibrate`).

If the subject did not move between the instants there are no new views: every frame pose is
the same. :func:`rig_figures` measures the largest rotation between frame poses and
:func:`apply_rig` logs a plain warning below ``MapperConfig.rig_min_motion_deg``.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from sfm_face.config import MapperConfig, RobustLoss
from sfm_face.errors import ConfigError
from sfm_face.geometry.transforms import rotation_angle_deg
from sfm_face.images import natural_key
from sfm_face.sfm.adjust import adjustment_options

logger = logging.getLogger(__name__)


def rig_sensors(names: list[str]) -> list[str]:
    """The phone folders (``phone1`` ...) of rig-layout image names, reference first (sorted).

    Raises:
        ConfigError: images outside folders, or fewer than two folders.
    """
    loose = [n for n in names if "/" not in n]
    if loose:
        raise ConfigError(
            f"{loose[0]}: rig mode needs the keyframe layout images/phoneK/frame_NNNN.png (one folder per phone); "
            "run from videos (`sfm-face run VIDEO...`) or use --mode static"
        )
    folders = sorted({n.split("/")[0] for n in names}, key=natural_key)
    if len(folders) < 2:
        raise ConfigError(f"{folders[0]}/: rig mode needs two or more phone folders; use --mode static")
    return folders


def _rotation_deg(r: np.ndarray) -> float:
    return float(rotation_angle_deg(r))


def rig_figures(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    """Per instant (frame) what registered and how well; the subject's motion between instants.

    Returns:
        {"instants": {frame name: {"registered_images", "images", "reprojection_error_px"}},
        "registered_instants", "subject_motion_deg" (largest rotation between two frame poses),
        "sensor_from_rig": {phone: {"rotation_deg", "translation"}}}.
    """
    err_sum: dict[int, float] = defaultdict(float)
    err_n: dict[int, int] = defaultdict(int)
    for p in rec.points3D.values():
        for el in p.track.elements:
            err_sum[el.image_id] += p.error
            err_n[el.image_id] += 1
    instants: dict[str, dict[str, Any]] = {}
    rots: list[np.ndarray] = []
    for frame in rec.frames.values():
        ids = [d.id for d in frame.data_ids]
        imgs = [rec.images[i] for i in ids if i in rec.images]
        if not imgs:
            continue
        name = Path(imgs[0].name).name
        reg = [im for im in imgs if im.has_pose]
        n_obs = sum(err_n[im.image_id] for im in reg)
        instants[name] = {
            "registered_images": len(reg),
            "images": len(imgs),
            "reprojection_error_px": float(sum(err_sum[im.image_id] for im in reg) / n_obs) if n_obs else float("nan"),
        }
        if frame.has_pose:
            rots.append(np.asarray(frame.rig_from_world.rotation.matrix()))
    motion = 0.0
    for i in range(len(rots)):
        for j in range(i + 1, len(rots)):
            motion = max(motion, _rotation_deg(rots[i] @ rots[j].T))
    sensors: dict[str, Any] = {}
    for rig in rec.rigs.values():
        for sid in rig.sensor_ids():
            cam = rec.cameras[sid.id] if sid.id in rec.cameras else None
            phone = next((Path(im.name).parts[0] for im in rec.images.values() if im.camera_id == sid.id), str(sid.id))
            if rig.is_ref_sensor(sid):
                sensors[phone] = {"reference": True}
            elif rig.has_sensor_from_rig(sid):
                pose = rig.sensor_from_rig(sid)
                sensors[phone] = {
                    "rotation_deg": _rotation_deg(np.asarray(pose.rotation.matrix())),
                    "translation": [float(v) for v in pose.translation],
                    "camera_id": int(cam.camera_id) if cam is not None else None,
                }
    return {
        "instants": dict(sorted(instants.items())),
        "registered_instants": sum(1 for v in instants.values() if v["registered_images"] == v["images"]),
        "subject_motion_deg": motion,
        "sensor_from_rig": sensors,
    }


def share_focal_lengths(rec: pycolmap.Reconstruction) -> dict[str, float]:
    """Give the cameras of one image size the median of their focal lengths (in place).

    A rig needs one camera per phone, so COLMAP refines each phone's focal length on its own;
    with a narrow field of view the focal length trades with the phone's distance to the subject,
    and the phones' baselines come out ~1-2% wrong (Spot 640x360, per-phone focal lengths 0.2-2%
    off). Phones of one model film at one size with one focal length: the median of their
    estimates is kept fixed in the rig adjustment (baselines 0.2-0.3% off; a common focal error
    mostly scales the model). Videos give no EXIF, so the image size stands for the model.
    The median is where :func:`search_shared_focal` starts.

    Returns:
        {"WxH": focal length} per size shared by two or more cameras.
    """
    groups: dict[tuple[int, int], list[pycolmap.Camera]] = defaultdict(list)
    for cam in rec.cameras.values():
        groups[(int(cam.width), int(cam.height))].append(cam)
    out: dict[str, float] = {}
    for (w, h), cams in groups.items():
        if len(cams) < 2:
            continue
        idx = [list(c.focal_length_idxs()) for c in cams]
        f = float(np.median([np.asarray(c.params)[i].mean() for c, i in zip(cams, idx, strict=True)]))
        for c, i in zip(cams, idx, strict=True):
            p = np.asarray(c.params, np.float64).copy()
            p[i] = f
            c.params = p
        out[f"{w}x{h}"] = f
    return out


#: Shared focal length search (:func:`search_shared_focal`): first steps either side of the median (share of f), the
#: farthest it may go, the step below which it stops, and the relative cost change that ends each trial adjustment.
FOCAL_SEARCH_STEP = 0.02
FOCAL_SEARCH_RANGE = 0.25  # the median start came out 18.7% long on a deforming head (8 instants, 640x360, seed 1): at
# 0.10 the walk stopped at its edge (+6.9%); on that model the cost falls on to 560 px (+1.1%) and rises at 545
FOCAL_SEARCH_TOL = 0.001
FOCAL_SEARCH_FUNCTION_TOL = 1e-7


def _set_focal(cams: list[pycolmap.Camera], f: float) -> None:
    for c in cams:
        p = np.asarray(c.params, np.float64).copy()
        p[list(c.focal_length_idxs())] = f
        c.params = p


def _adjustment_cost(rec: pycolmap.Reconstruction, opts: pycolmap.BundleAdjustmentOptions) -> float:
    """Final (robust) cost of the rig bundle adjustment of ``rec`` (in place) with ``opts``."""
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        cfg.add_image(image_id)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    summary = pycolmap.create_default_ceres_bundle_adjuster(opts, cfg, rec).solve()
    return float(summary.ceres_summary.final_cost)


def search_shared_focal(rec: pycolmap.Reconstruction, opts: pycolmap.BundleAdjustmentOptions) -> dict[str, Any]:
    """The shared focal length of each image size that minimises the rig adjustment's cost (sets it in ``rec``).

    The median of the per-phone focal lengths of the incremental mapping is a start, not an
    estimate of the rig's: each phone's trades with its distance to the subject, and the median
    came out 0.7-4.6% long (Spot 960x540 12 instants +0.68%; procedural head 640x360, 8 instants
    +1.59%, 6 instants +2.13%, +4.6% with ORB). A focal length that is x% long scales the subject
    by about x% against its cameras (head, 8 instants: mesh 0.505% of the diagonal, 0.31% after an
    ICP). With it fixed, the rig adjustment's final cost is a smooth, nearly parabolic function
    of the shared focal length whose minimum lies within 0.14-0.6% of the truth in the same four
    runs: each trial (from the same model, ``FOCAL_SEARCH_FUNCTION_TOL``) evaluates it; a parabola
    through three bracketing trials gives the next, until the step is below ``FOCAL_SEARCH_TOL``.
    Several image sizes are searched one after the other.

    Returns:
        {"WxH": {"start_px", "focal_px", "trials": [[f, cost], ...]}}.
    """
    groups: dict[tuple[int, int], list[pycolmap.Camera]] = defaultdict(list)
    for cam in rec.cameras.values():
        groups[(int(cam.width), int(cam.height))].append(cam)
    trial_opts = copy.deepcopy(opts)
    trial_opts.ceres.solver_options.function_tolerance = FOCAL_SEARCH_FUNCTION_TOL
    out: dict[str, Any] = {}
    for (w, h), cams in groups.items():
        if len(cams) < 2:
            continue
        f0 = float(np.asarray(cams[0].params)[list(cams[0].focal_length_idxs())].mean())
        best, trials = _search_focal(rec, [c.camera_id for c in cams], f0, trial_opts)
        f = f0 * (1.0 + best)
        _set_focal(cams, f)
        out[f"{w}x{h}"] = {"start_px": f0, "focal_px": f, "trials": [[f0 * (1.0 + v), trials[v]] for v in sorted(trials)]}
    return out


def _search_focal(
    rec: pycolmap.Reconstruction, camera_ids: list[int], f0: float, opts: pycolmap.BundleAdjustmentOptions
) -> tuple[float, dict[float, float]]:
    """(best x, {x: cost}) over shared focal lengths f0 (1 + x) of ``camera_ids`` (see :func:`search_shared_focal`)."""
    trials: dict[float, float] = {}

    def cost(x: float) -> float:
        x = round(x, 6)
        if x not in trials:
            trial = pycolmap.Reconstruction(rec)
            _set_focal([trial.cameras[i] for i in camera_ids], f0 * (1.0 + x))
            trials[x] = _adjustment_cost(trial, opts)
        return trials[x]

    step, reach = FOCAL_SEARCH_STEP, FOCAL_SEARCH_RANGE
    lo, mid, hi = -step, 0.0, step
    while cost(lo) < cost(mid) and lo > -reach:  # walk down until the minimum is bracketed
        lo, mid, hi = round(max(lo - step, -reach), 6), lo, mid
    while cost(hi) < cost(mid) and hi < reach:  # or up
        lo, mid, hi = mid, hi, round(min(hi + step, reach), 6)
    for _ in range(6):
        a, b, _ = np.polyfit([lo, mid, hi], [cost(lo), cost(mid), cost(hi)], 2)
        if a <= 0:
            break
        x = float(np.clip(-b / (2.0 * a), lo, hi))
        cost(x)
        if abs(x - mid) < FOCAL_SEARCH_TOL:
            break
        pts = sorted(v for v in trials if lo <= v <= hi)
        k = pts.index(min(pts, key=cost))
        if k in (0, len(pts) - 1):
            break
        lo, mid, hi = pts[k - 1], pts[k], pts[k + 1]
    return min(trials, key=lambda v: trials[v]), trials


_LOSS = {
    RobustLoss.TRIVIAL: pycolmap.LossFunctionType.TRIVIAL,
    RobustLoss.SOFT_L1: pycolmap.LossFunctionType.SOFT_L1,
    RobustLoss.HUBER: pycolmap.LossFunctionType.HUBER,
    RobustLoss.CAUCHY: pycolmap.LossFunctionType.CAUCHY,
}


@contextlib.contextmanager
def _stderr_to(path: Path | None) -> Iterator[None]:
    """Send file descriptor 2 to ``path`` (appended) for the block: pycolmap's bundle adjustment
    logs to stderr whatever glog's flags say; its lines belong in WS/logs, not on the console."""
    if path is None:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "ab") as f:
            os.dup2(f.fileno(), 2)
            yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def rig_adjustment_options(config: MapperConfig, *, fixed_focal: bool, calibrated: bool = False) -> pycolmap.BundleAdjustmentOptions:
    """The rig bundle adjustment's options: ``rig_from_world`` per instant, ``sensor_from_rig`` per phone and the points;
    the intrinsics as ``config`` says (none when ``calibrated``, no focal length when ``fixed_focal``); the robust loss
    ``config.rig_loss``."""
    opts = adjustment_options(config)
    opts.refine_focal_length = config.ba_refine_focal_length and not fixed_focal and not calibrated
    opts.refine_principal_point = config.ba_refine_principal_point and not calibrated
    opts.refine_extra_params = config.ba_refine_extra_params and config.rig_refine_distortion and not calibrated
    opts.refine_sensor_from_rig = True
    opts.refine_rig_from_world = True
    opts.print_summary = False
    if config.rig_loss is not RobustLoss.TRIVIAL:
        # A few features straddle the mask edge (background that is still relative to the phones) or
        # an artefact of the resampled images; least squares lets them bend the rig (docs/rig.md).
        opts.ceres.loss_function_type = _LOSS[config.rig_loss]
        opts.ceres.loss_function_scale = config.rig_loss_scale_px
    return opts


def readjust_with_focal(rec: pycolmap.Reconstruction, focal_px: dict[int, float], config: MapperConfig, *,
                        log_path: Path | None = None) -> dict[str, Any]:
    """Set the focal lengths of cameras ``focal_px`` (camera id -> px), kept fixed, and bundle-adjust the rig model again
    (in place; :func:`rig_adjustment_options`); then move the model back onto its old camera centres by a similarity,
    so that what was placed in its frame before (the subject's box, ``subject.json``) stays where it was.

    The scale stage calls this with the focal length a ChArUco board gives (:mod:`sfm_face.scale.calibrate`).

    Returns:
        {"centre_moved_max": largest move of an image's centre (model units), "similarity_scale": the scale of that
        similarity (new layout -> old)}.
    """
    from sfm_face.geometry.transforms import umeyama

    ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    before = np.array([np.asarray(rec.images[i].projection_center()) for i in ids])
    for cid, f in focal_px.items():
        _set_focal([rec.cameras[cid]], f)
    opts = rig_adjustment_options(config, fixed_focal=True)
    with _stderr_to(log_path):
        pycolmap.bundle_adjustment(rec, opts)
    after = np.array([np.asarray(rec.images[i].projection_center()) for i in ids])
    s, R, t = umeyama(after, before)
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
    moved = np.linalg.norm(np.array([np.asarray(rec.images[i].projection_center()) for i in ids]) - before, axis=1)
    return {"centre_moved_max": float(moved.max()) if len(moved) else 0.0, "similarity_scale": float(s)}


def apply_rig(
    database_path: Path, rec: pycolmap.Reconstruction, config: MapperConfig, *, log_path: Path | None = None
) -> dict[str, Any]:
    """Turn a model of rig-layout images into a rig model (in place) and bundle-adjust it.

    Args:
        database_path: The COLMAP database (its rigs and frames are rewritten to match).
        rec: The model from incremental mapping; modified in place.
        config: Mapping options (``ba_refine_*``, ``rig_*``).
        log_path: File that receives pycolmap's log of the adjustment (None: stderr).

    Returns:
        :func:`rig_figures` of the adjusted model, with ``warning`` when the subject did not move.

    Raises:
        ConfigError: images not in the rig layout; a robust loss with a scale <= 0.
    """
    if config.rig_loss is not RobustLoss.TRIVIAL and not config.rig_loss_scale_px > 0:
        raise ConfigError(
            f"mapper.rig_loss_scale_px={config.rig_loss_scale_px}: the robust loss needs a scale > 0 px; "
            "use 0.5 (docs/rig.md) or mapper.rig_loss=trivial"
        )
    names = [im.name for im in rec.images.values()]
    phones = rig_sensors(names)
    cfg = pycolmap.RigConfig(
        cameras=[pycolmap.RigConfigCamera(image_prefix=f"{p}/", ref_sensor=(k == 0)) for k, p in enumerate(phones)]
    )
    db = pycolmap.Database.open(str(database_path))
    try:
        pycolmap.apply_rig_config([cfg], db, rec)
    finally:
        db.close()
    calibrated = bool(config.intrinsics)  # intrinsics from a file are kept as they are
    shared = share_focal_lengths(rec) if config.rig_shared_focal and not calibrated else {}
    opts = rig_adjustment_options(config, fixed_focal=bool(shared) or calibrated, calibrated=calibrated)
    search: dict[str, Any] = {}
    with _stderr_to(log_path):
        pycolmap.bundle_adjustment(rec, opts)
        if shared:  # the median is a start: the shared focal length the rig adjustment fits best, then adjust again
            search = search_shared_focal(rec, opts)
            pycolmap.bundle_adjustment(rec, opts)
    for size, v in search.items():
        shared[size] = v["focal_px"]
        logger.info("rig: shared focal length %s %.1f px (median of the phones %.1f px, %d trial adjustments)",
                    size, v["focal_px"], v["start_px"], len(v["trials"]))
    figs = rig_figures(rec)
    figs["shared_focal_px"] = shared
    figs["shared_focal_search"] = search
    figs["loss"] = {"function": str(config.rig_loss), "scale_px": config.rig_loss_scale_px}
    if figs["subject_motion_deg"] < config.rig_min_motion_deg:
        figs["warning"] = (
            f"the subject turned at most {figs['subject_motion_deg']:.2f} deg relative to the phones between the instants "
            f"(< {config.rig_min_motion_deg:g}): rig mode adds no new views here; the result is that of one instant "
            "(use --mode static, or film while the head turns)"
        )
        logger.warning("%s", figs["warning"])
    logger.info(
        "rig: %d phones, %d/%d instants fully registered, subject motion %.1f deg",
        len(phones), figs["registered_instants"], len(figs["instants"]), figs["subject_motion_deg"],
    )
    return figs
