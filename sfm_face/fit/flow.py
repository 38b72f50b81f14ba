"""Scene flow for the tracking (issue 20, part 2): where the fit's vertices go from one rig instant to the next, seen in the images.

Nearest-point matching onto each instant's cloud sees only the motion *across* the surface; a jaw that opens stretches
the skin and moves it *along* the surface too (docs/fit.md). The images see that motion: the texture moves. For the
instants ``a -> b`` of a rig workspace (the rig's phones fixed, each instant's images one pose of the rig in the subject
frame, docs/rig.md), :func:`flow_targets`:

1. takes the fitted template's vertices at ``a`` and, per phone, those the phone sees: in the image, facing it and not
   hidden by the fit itself (a ray cast from the camera centre onto the fit's triangles, Open3D's ``RaycastingScene``);
2. projects them into that phone's image of ``a`` and carries the pixels along the dense optical flow (DIS, Kroeger et
   al. 2016, ``cv2.DISOpticalFlow``) from the phone's image of ``a`` to its image of ``b``, through the phone's images
   between them when the workspace holds them (``images/phoneK/frame_NNNN.png`` of the names in between: shorter steps);
   a pixel whose backward flow does not bring it back within ``fb_px`` (forward-backward consistency) is dropped;
3. triangulates each vertex that 2+ phones still hold from the phones' rays at ``b`` (least-squares midpoint of the
   rays, Hartley & Zisserman 2004, 12.5 in spirit), dropping one whose reprojection misses a ray by more than
   ``reproj_px`` or whose rays meet at less than ``min_angle_deg``.

The result, a 3-D target per such vertex at ``b``, enters the refinement beside the cloud as a soft correspondence
(``refine``'s landmark term, with the weight ``FlowConfig.weight``), which holds the motion along the surface.
Pixels follow COLMAP's convention (the centre of the top-left pixel at (0.5, 0.5)); the flow field is OpenCV's (at
(0, 0)). Deterministic: the flow is computed with one fixed preset, no randomness.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.geometry.mesh import raycasting_scene, rays_to
from sfm_face.images import natural_key, read_image

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class FlowConfig:
    """The image correspondences of the tracking (:func:`flow_targets`); lengths in pixels of the workspace's images."""

    weight: float = 0.0  # the flow targets' weight in the refinement against one vertex's cloud distance (``refine``'s
    # landmark term); 0: off, the tracking by nearest points alone. Tuned on seed 0 of scripts/bench_fit.py --track-videos:
    # 0.3 / 1 / 3 give worst instants 2.57-2.58 / 2.42 / 2.53% (off: 2.56%), means 1.60-1.65 / 1.68 / 1.84% (off: 1.61%);
    # 1 is not better on every seed (docs/fit.md), so FramesConfig keeps it off
    fb_px: float = 1.0  # a pixel whose forward-then-backward flow lands further than this from where it started is dropped
    reproj_px: float = 2.0  # a triangulated vertex that misses one of its phones' tracked pixels by more is dropped
    min_angle_deg: float = 3.0  # a vertex whose phones' rays meet at less than this angle is dropped (depth too unsure)
    preset: int = 2  # cv2.DISOPTICAL_FLOW_PRESET_*: 0 ultrafast, 1 fast, 2 medium (seed 0, the truth as the fit: pixel error
    # median 0.3-0.8 px against 0.9-1.6 px with fast; full-resolution DIS halves it but takes 9-15 s an instant and did
    # not track better, docs/fit.md)
    min_cos: float = 0.4  # a phone sees a vertex whose normal makes at least this cosine with the way to it (grazing
    # vertices lie by the silhouette, where the flow mixes the subject with what is behind it: seed 0, the truth as the
    # fit, the pixel error's p90 over the seen vertices 1.7-3.6 px at 0.05, 1.0-2.5 px at 0.4)
    on_cloud: float = 0.0  # a target further than this share of the diagonal from the instant's cloud is dropped (the flow
    # or the triangulation went wrong: the point it gives is not on the surface the phones saw); 0: no such test
    through: bool = True  # carry the pixels through the phone's images between the two instants (shorter steps)
    persist: bool = True  # each vertex's pixels are carried on from where the flow put them at the previous instant (tracks
    # from the first instant), not projected again from the previous fit, whose error along the surface the flow would
    # then keep and add up; a vertex whose track was lost (or that comes into view) starts again from the fit

    def __post_init__(self) -> None:
        from sfm_face.config import check_value

        check_value(self, "weight", lo=0.0, hi=1e6, why="a weight (0: off)")
        check_value(self, "fb_px", lo=0.0, hi=1000.0, why="pixels")
        check_value(self, "reproj_px", lo=0.0, hi=1000.0, why="pixels")
        check_value(self, "min_angle_deg", lo=0.0, hi=90.0, why="degrees")
        check_value(self, "min_cos", lo=-1.0, hi=1.0, why="a cosine")
        check_value(self, "on_cloud", lo=0.0, hi=10.0, why="share of the diagonal (0: off)")
        check_value(self, "preset", lo=0, hi=2, integer=True, why="cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, _FAST or _MEDIUM")




def carry(images: list[NDArray[np.uint8]], uv: NDArray[np.float64], *, preset: int = 2, fb_px: float = 1.0) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Pixels carried along the dense flow through ``images`` (one phone, in time order), with a forward-backward check.

    Args:
        images: K >= 2 grey images of one shape.
        uv: (N, 2) pixels in the first (COLMAP's convention).
    Returns:
        (N, 2) where they are in the last, (N,) kept: inside every image on the way and back within ``fb_px``.
    """
    dis = cv2.DISOpticalFlow_create(preset)

    def step(x: NDArray[np.float64], flow: NDArray[np.float32], ok: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        h, w = flow.shape[:2]
        m = (x - 0.5).astype(np.float32)  # OpenCV's pixel centres
        ok = ok & (m[:, 0] >= 0) & (m[:, 1] >= 0) & (m[:, 0] <= w - 1) & (m[:, 1] <= h - 1)
        d = cv2.remap(flow, m[:, 0].reshape(-1, 1), m[:, 1].reshape(-1, 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return x + d.reshape(-1, 2).astype(np.float64), ok

    x, ok = np.asarray(uv, np.float64).copy(), np.ones(len(uv), bool)
    for a, b in zip(images[:-1], images[1:], strict=True):
        x, ok = step(x, dis.calc(a, b, None), ok)
    end = x.copy()
    for a, b in zip(images[:0:-1], images[-2::-1], strict=True):
        x, ok = step(x, dis.calc(a, b, None), ok)
    ok &= np.linalg.norm(x - uv, axis=1) <= fb_px
    return end, ok


def triangulate(centres: NDArray[np.float64], directions: NDArray[np.float64], valid: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares meeting point of each point's rays (the point nearest all its rays), vectorised over points.

    Args:
        centres: (K, 3) the cameras' centres.
        directions: (K, N, 3) unit rays of N points from each camera.
        valid: (K, N) which rays a point has.
    Returns:
        (N, 3) points (nan where fewer than 2 rays), (N,) the widest angle between two of a point's rays (degrees).
    """
    P = np.eye(3)[None, None] - directions[..., :, None] * directions[..., None, :]  # (K, N, 3, 3): off-ray projectors
    P = P * valid[..., None, None]
    A = P.sum(axis=0)
    b = np.einsum("knij,kj->ni", P, centres)
    two = valid.sum(axis=0) >= 2
    X = np.full((directions.shape[1], 3), np.nan)
    if two.any():
        X[two] = np.linalg.solve(A[two], b[two][..., None])[..., 0]
    cos = np.einsum("kni,lni->kln", directions, directions)
    pair = valid[:, None, :] & valid[None, :, :]
    angle = np.degrees(np.arccos(np.clip(np.where(pair, cos, 1.0), -1.0, 1.0))).max(axis=(0, 1))
    return X, angle


def _visible(vertices: NDArray[np.float64], triangles: NDArray[np.int64], normals: NDArray[np.float64],
             centre: NDArray[np.float64], min_cos: float = 0.05) -> NDArray[np.bool_]:
    """(V,) the vertices a camera at ``centre`` sees: facing it and the first thing its ray meets (the mesh itself)."""
    dist, dirs, t = rays_to(raycasting_scene(vertices, triangles), centre, vertices)
    facing = np.einsum("ij,ij->i", normals, -dirs) > min_cos
    return facing & (t >= dist * (1 - 1e-3) - 1e-6 * dist.max())


def flow_targets(images_dir: Path, rec: Any, ids_a: list[int], ids_b: list[int], vertices: NDArray[np.float64],
                 triangles: NDArray[np.int64], config: FlowConfig, tracks: dict[str, NDArray[np.float64]] | None = None
                 ) -> tuple[NDArray[np.int64], NDArray[np.float64], dict[str, Any], dict[str, NDArray[np.float64]]]:
    """3-D targets at instant ``b`` of the template's vertices at ``a`` (module docstring), all in COLMAP's frame.

    Args:
        images_dir: the workspace's ``images/`` (rig layout ``phoneK/frame_NNNN.png``).
        rec: the rig's pycolmap model (``sparse/0``).
        ids_a, ids_b: the registered images of the two instants (one per phone).
        vertices: (V, 3) the fitted template at ``a``, COLMAP's frame.
        triangles: (F, 3) its triangles, outward winding.
        tracks: per phone, (V, 2) each vertex's pixel at ``a`` from the previous call (nan: none), with ``persist``.
    Returns:
        (M,) the vertices with a target, (M, 3) their targets at ``b``, figures (``phones``, ``tracked``, ``targets``, ``carried``),
        and per phone (V, 2) the pixels at ``b`` (nan where lost): the next call's ``tracks``.
    """
    from sfm_face.fit.nonrigid import vertex_normals

    by_phone_a = {rec.images[i].name.split("/")[0]: i for i in ids_a}
    by_phone_b = {rec.images[i].name.split("/")[0]: i for i in ids_b}
    phones = sorted(set(by_phone_a) & set(by_phone_b))
    normals = vertex_normals(vertices, triangles)
    n = len(vertices)
    centres, dirs, valid, pix = [], [], [], []
    cams_b = []
    carried = 0
    for phone in phones:
        im_a, im_b = rec.images[by_phone_a[phone]], rec.images[by_phone_b[phone]]
        cam_a, cam_b = rec.cameras[im_a.camera_id], rec.cameras[im_b.camera_id]
        Ta = np.asarray(im_a.cam_from_world().matrix())
        centre_a = -Ta[:, :3].T @ Ta[:, 3]
        in_a = vertices @ Ta[:, :3].T + Ta[:, 3]
        seen = _visible(vertices, triangles, normals, centre_a, config.min_cos) & (in_a[:, 2] > 1e-9)
        uv = np.asarray(cam_a.img_from_cam(np.where(seen[:, None], in_a, [0.0, 0.0, 1.0])), np.float64).reshape(n, 2)
        seen &= (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cam_a.width) & (uv[:, 1] < cam_a.height)
        if config.persist and tracks is not None and phone in tracks:
            held = seen & np.isfinite(tracks[phone]).all(axis=1)
            uv[held] = tracks[phone][held]
            carried += int(held.sum())
        name_a, name_b = im_a.name.split("/")[1], im_b.name.split("/")[1]
        folder = images_dir / phone
        names = [name_a, name_b]
        if config.through:
            lo, hi = sorted([natural_key(name_a), natural_key(name_b)])
            between = sorted((p.name for p in folder.glob("*.png") if lo < natural_key(p.name) < hi), key=natural_key)
            names = [name_a, *(between if natural_key(name_a) < natural_key(name_b) else between[::-1]), name_b]
        uv_b, ok = carry([read_image(folder / nm, grayscale=True) for nm in names], uv, preset=config.preset, fb_px=config.fb_px)
        ok &= seen
        Tb = np.asarray(im_b.cam_from_world().matrix())
        centre_b = -Tb[:, :3].T @ Tb[:, 3]
        ray_cam = np.asarray(cam_b.cam_from_img(np.where(ok[:, None], uv_b, [cam_b.width / 2, cam_b.height / 2])), np.float64)
        ray = np.concatenate([ray_cam.reshape(n, 2), np.ones((n, 1))], 1) @ Tb[:, :3]  # R^T d, as rows
        centres.append(centre_b)
        dirs.append(ray / np.linalg.norm(ray, axis=1, keepdims=True))
        valid.append(ok)
        pix.append(uv_b)
        cams_b.append((cam_b, Tb))
    out_tracks = {phone: np.where(ok[:, None], uv_b, np.nan) for phone, ok, uv_b in zip(phones, valid, pix, strict=True)}
    if len(phones) < 2:
        return np.zeros(0, np.int64), np.zeros((0, 3)), {"phones": len(phones), "tracked": 0, "targets": 0, "carried": carried}, out_tracks
    C, D, W = np.array(centres), np.array(dirs), np.array(valid)
    X, angle = triangulate(C, D, W)
    keep = (W.sum(0) >= 2) & (angle >= config.min_angle_deg)
    for k, (cam_b, Tb) in enumerate(cams_b):  # reprojection into each phone that holds the vertex
        in_b = np.where(keep[:, None], X, 0.0) @ Tb[:, :3].T + Tb[:, 3]
        front = in_b[:, 2] > 1e-9
        proj = np.asarray(cam_b.img_from_cam(np.where(front[:, None], in_b, [0.0, 0.0, 1.0])), np.float64).reshape(n, 2)
        miss = ~front | (np.linalg.norm(proj - pix[k], axis=1) > config.reproj_px)
        keep &= ~(W[k] & miss)
    idx = np.flatnonzero(keep)
    figures = {"phones": len(phones), "tracked": int((W.sum(0) >= 2).sum()), "targets": len(idx), "carried": carried}
    logger.debug("flow targets: %d phones, %d vertices held by 2+, %d targets", len(phones), figures["tracked"], len(idx))
    return idx, X[idx], figures, out_tracks


__all__ = ["FlowConfig", "carry", "flow_targets", "triangulate"]
