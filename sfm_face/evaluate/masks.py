"""Subject masks against the truth: the GT mesh's silhouettes in the GT cameras, and per-image IoU."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.workspace import Workspace


def gt_silhouettes(gt_dir: str | Path) -> dict[str, NDArray[np.bool_]]:
    """The exact silhouette of ``gt_dir/mesh_world.ply`` in every camera of the GT model ``gt_dir``.

    One ray per pixel centre (COLMAP convention, pinhole GT cameras), Open3D ray casting.

    Returns:
        {image name: (H, W) bool}.
    """
    import open3d as o3d
    import pycolmap

    gt = Path(gt_dir)
    if not (gt / "mesh_world.ply").exists():
        raise InputError(f"{gt}: no mesh_world.ply; give the gt/ folder of an `sfm-face synth` capture")
    mesh = o3d.io.read_triangle_mesh(str(gt / "mesh_world.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    out: dict[str, NDArray[np.bool_]] = {}
    for im in pycolmap.Reconstruction(str(gt)).images.values():
        cam = im.camera
        u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        m = np.array(im.cam_from_world().matrix())
        k = np.array(cam.calibration_matrix())
        d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1).reshape(-1, 3) @ m[:, :3]
        c = -m[:, :3].T @ m[:, 3]
        rays = np.hstack([np.broadcast_to(c, d.shape), d]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        out[im.name] = np.isfinite(hit).reshape(cam.height, cam.width)
    return out


def mask_ious(workspace: Workspace, gt_dir: str | Path) -> dict[str, float]:
    """IoU of every mask in ``WS/masks`` with the GT silhouette of its image (0 for a missing mask)."""
    from sfm_face.subject.segment import iou

    out = {}
    for name, g in sorted(gt_silhouettes(gt_dir).items()):
        path = workspace.mask_path(name)
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.exists() else None
        out[name] = iou(m > 0, g) if m is not None and m.shape == g.shape else 0.0
    return out


def write_gt_masks(ws: Workspace, cap: Path) -> None:
    """Silhouettes of the GT mesh in every GT camera of ``cap/gt`` (a `sfm-face synth` capture) written as ``ws``'s
    COLMAP-layout masks (the dense stage grows them by DenseConfig.mask_margin_px): "GT masks given" benchmark rows."""
    for name, hit in gt_silhouettes(cap / "gt").items():
        ws.mask_path(name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(ws.mask_path(name)), hit.astype(np.uint8) * 255)
