"""`sfm-face evaluate WS --gt GT`: how close a reconstruction came to the ground truth.

Aligns the sparse model to the GT cameras (similarity of camera centres, Umeyama 1991), reports
registered cameras, rotation and centre errors, then scores the best available geometry of the
workspace (dense cloud, else mesh vertices, else sparse points) with accuracy and completeness
(:mod:`sfm_face.evaluate.surface`), optionally after an ICP refinement on the surface. Figures
are written into ``report.json`` under ``evaluate``.

The ground truth of a video capture (``sfm-face synth --videos``: ``gt/subject_poses.json``)
is that of a moving subject: each keyframe image ``phoneK/frame_NNNN.png`` is compared with its
own camera in the subject's frame (:mod:`sfm_face.evaluate.rig`, which needs the workspace's
``keyframes.json``), and the geometry with ``gt/mesh_subject.ply``. The static phones of
``gt/images.txt`` are the rig, not the cameras of any image.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sfm_face.config import check_value
from sfm_face.errors import ConfigError, InputError
from sfm_face.evaluate.poses import (
    pose_errors,
    poses_from_reconstruction,
    read_gt_poses,
    relative_rotation_errors_deg,
    umeyama,
)
from sfm_face.evaluate.surface import (
    apply_similarity,
    icp_refine,
    load_surface_gt,
    score_points,
    visual_hull_mask,
)
from sfm_face.geometry import frame
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class EvaluateConfig:
    """Options of `sfm-face evaluate`."""

    icp: bool = False  # refine the camera-centre alignment by point-to-plane ICP on the surface
    threshold_rel: float = 0.006  # completeness threshold, fraction of the GT diagonal (0.6%, issue 8)
    accuracy_quantile: float = 0.9  # accuracy = distance covering this share of points (Middlebury: 90%)
    min_views: int = 2  # GT points seen by fewer cameras do not count in completeness
    geometry: str = "auto"  # which geometry to score: auto (dense, else mesh, else sparse), dense, mesh, sparse
    crop_margin_rel: float = 0.05  # score only points inside the GT subject's box grown by this fraction of its
    # diagonal (the backdrop is not the subject; DTU and Middlebury also crop to the object)
    visual_hull: bool = True  # and only points inside the subject's GT silhouettes (DTU's observation masks)

    def __post_init__(self) -> None:
        check_value(self, "threshold_rel", lo=1e-6, hi=1.0, flag="--threshold", why="a share of the GT diagonal")
        check_value(self, "accuracy_quantile", lo=0.01, hi=1.0, why="a share of the points")
        check_value(self, "min_views", lo=1, integer=True, why="cameras that see a GT point")
        check_value(self, "crop_margin_rel", lo=0.0, hi=10.0, why="a share of the GT diagonal")
        if self.geometry not in ("auto", "dense", "mesh", "sparse"):
            raise ConfigError(f"--geometry {self.geometry!r}: choose auto, dense, mesh or sparse")


def _geometry_points(ws: Workspace, which: str, rec: Any) -> tuple[str, np.ndarray]:
    import open3d as o3d

    dense = ws.dense_points_path
    meshes = sorted(ws.mesh_dir.glob("*.ply")) if ws.mesh_dir.is_dir() else []
    if which in ("auto", "dense") and dense.exists():
        pts = np.asarray(o3d.io.read_point_cloud(str(dense)).points, np.float64)
        return "dense", pts
    if which == "dense":
        raise InputError(f"{dense}: no dense cloud; run `sfm-face dense {ws.root}` first")
    if which in ("auto", "mesh") and meshes:
        pts = np.asarray(o3d.io.read_triangle_mesh(str(meshes[-1])).vertices, np.float64)
        return "mesh", frame.in_colmap(ws, pts)  # the mesh is in the model frame: back to sparse/0's, as the cameras are
    if which == "mesh":
        raise InputError(f"{ws.root / 'mesh'}: no mesh; run `sfm-face mesh {ws.root}` first")
    pts = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    return "sparse", pts


def is_video_capture(gt_dir: str | Path) -> bool:
    """Whether ``gt_dir`` is the ``gt/`` of a video capture (a subject moving before static phones)."""
    return Path(gt_dir).is_dir() and (Path(gt_dir) / "subject_poses.json").exists()


def _run_video(workspace: Workspace, gt_dir: Path, config: EvaluateConfig, rec: Any) -> dict[str, Any]:
    """The figures of a workspace made from a video capture, in the subject's frame (:mod:`sfm_face.evaluate.rig`)."""
    from sfm_face.evaluate import rig

    keyframes = workspace.read_json(workspace.keyframes_path)
    if not keyframes or not keyframes.get("keyframes"):
        raise InputError(
            f"{workspace.root / 'keyframes.json'}: missing; {gt_dir} is a video capture's ground truth, compared image by image "
            f"with the keyframes: reconstruct the videos with `sfm-face run {gt_dir.parent / 'videos'}/*.mp4 -o {workspace.root}`"
        )
    gt = rig.load_rig_ground_truth(gt_dir, keyframes)
    instants = rig.model_instants(rec, gt)
    if not instants:
        raise InputError(f"{workspace.sparse_model_dir(0)}: none of its images is a keyframe of keyframes.json (phoneK/frame_NNNN.png)")
    kind, pts = _geometry_points(workspace, config.geometry, rec)
    figures = rig.evaluate(
        rec, pts, gt, instants=instants, icp=config.icp, threshold_rel=config.threshold_rel,
        crop_margin_rel=config.crop_margin_rel, accuracy_quantile=config.accuracy_quantile,
        min_phones=config.min_views, visual_hull=config.visual_hull,
    )
    figures["geometry"] = kind
    figures["gt_diagonal"] = gt.surface.diagonal
    return figures


def run(workspace: Workspace, gt_dir: str | Path, config: EvaluateConfig) -> dict[str, Any]:
    """Evaluate ``workspace`` against ``gt_dir``; returns (and stores in report.json) the figures."""
    import pycolmap

    workspace.require()
    model_dir = workspace.sparse_model_dir(0)
    if not (model_dir / "images.bin").exists() and not (model_dir / "images.txt").exists():
        raise InputError(f"{model_dir}: no sparse model; run `sfm-face sparse IMAGES -o {workspace.root}` first")
    rec = pycolmap.Reconstruction(str(model_dir))
    if is_video_capture(gt_dir):
        figures = _run_video(workspace, Path(gt_dir), config, rec)
        workspace.update_report("evaluate", figures)
        return figures
    est = poses_from_reconstruction(rec)
    gt_poses = read_gt_poses(gt_dir)
    errs = pose_errors(est, gt_poses)
    rel = relative_rotation_errors_deg(est, gt_poses)
    figures: dict[str, Any] = {
        "cameras": errs.as_dict(),
        "relative_rotation_median_deg": float(np.median(rel)) if len(rel) else float("nan"),
        "relative_rotation_max_deg": float(np.max(rel)) if len(rel) else float("nan"),
    }
    gt_path = Path(gt_dir)
    if gt_path.is_dir() and (gt_path / "mesh_world.ply").exists() and len(errs.names) >= 3:
        gt = load_surface_gt(gt_path)
        c_est = np.array([est[n].centre for n in errs.names])
        gt_by_base = {Path(k).name: v for k, v in gt_poses.items()}
        c_gt = np.array([gt_by_base[Path(n).name].centre for n in errs.names])
        s, R, t = umeyama(c_est, c_gt)
        kind, pts = _geometry_points(workspace, config.geometry, rec)
        pts = apply_similarity(pts, s, R, t)
        margin = config.crop_margin_rel * gt.diagonal
        inside = np.all((pts >= gt.vertices.min(0) - margin) & (pts <= gt.vertices.max(0) + margin), axis=1)
        if config.visual_hull and inside.any():
            cams = [
                (np.array(img.camera.calibration_matrix()), np.array(img.cam_from_world().matrix()), (img.camera.width, img.camera.height))
                for img in pycolmap.Reconstruction(str(gt_path)).images.values()
            ]
            inside[inside] = visual_hull_mask(pts[inside], gt, cams)
        figures["points_outside_crop"] = int((~inside).sum())
        pts = pts[inside]
        if config.icp and len(pts) >= 10:
            T = icp_refine(pts, gt, max_distance=0.02 * gt.diagonal)
            pts = pts @ T[:3, :3].T + T[:3, 3]
        scores = score_points(
            pts, gt, threshold_rel=config.threshold_rel, accuracy_quantile=config.accuracy_quantile, min_views=config.min_views
        )
        figures["geometry"] = kind
        figures["alignment"] = "camera centres + ICP" if config.icp else "camera centres"
        figures["surface"] = scores.as_dict()
        figures["gt_diagonal"] = gt.diagonal
        if workspace.masks_dir.is_dir():
            from sfm_face.evaluate.masks import mask_ious

            ious = mask_ious(workspace, gt_path)
            figures["masks"] = {"iou": ious, "iou_median": float(np.median(list(ious.values()))), "iou_min": float(min(ious.values())),
                                "source": workspace.read_subject().get("masks_source", "user")}
    workspace.update_report("evaluate", figures)
    return figures
