"""The Poisson surface pulled back inside the subject's silhouettes (a visual-hull constraint on the mesh).

Where the samples stop (an ear, a horn, a hoof, a flank seen at a grazing angle), screened Poisson closes the surface
a little outside them, and the density trimming leaves that closing where it lies: on the Spot capture the mesh's
box ends stood 6-30 mm (1-6 px) outside the true surface, outside the subject's masks in 2-4 of the 4 views. A
surface point that projects outside the subject's silhouette in a view that frames it cannot be the subject's
(Laurentini 1994, the visual hull). :func:`pull_into_hull` moves every such vertex inwards along its normal, by the
smallest step that brings it inside every silhouette that frames it (within ``hull_max_move_rel`` of the diagonal);
the topology is kept (no holes are cut, so no view looks through one).

A view's silhouette is its subject mask (``WS/masks``) grown by ``hull_margin_px``, together with the footprint of
the dense points (each point's pixel grown by the same margin): where the subject stage's own masks miss a part the
dense stage found beyond them (the horns; docs/dense.md), the points' footprint keeps it; a band narrower than 5 px
along the mask's outline is no such part (the dense points' own protrusion) and is left out.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera
from sfm_face.geometry.mesh import vertex_normals
from sfm_face.surface.poisson import Mesh, remove_vertices
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Silhouette:
    """One view's camera and where the subject may be in its image."""

    camera: Camera  # the registered image's camera (COLMAP pixels, distortion applied by project)
    inside: NDArray[np.bool_]  # (H, W) True where the subject may project


def _pixels(camera: Camera, points: NDArray[np.float64], shape: tuple[int, ...]
            ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Row, column (N,) of the pixel each point (N, 3) projects into, and whether it is in front and in the (H, W) frame."""
    uv, depth = camera.project(points)
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    return row, col, (depth > 0) & (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])


def silhouette(camera: Camera, mask: NDArray[np.bool_], points_in_world: NDArray[np.float64], *, margin_px: float) -> Silhouette:
    """The view's silhouette: ``mask`` (H, W) grown by ``margin_px``, or'ed with the footprint of the (N, 3) points.

    The footprint is every pixel a point projects into, closed (a 5 px disc: the points of a dense cloud are a few pixels
    apart in the image) and then opened by the same disc (a stray point outside the subject is no footprint); its part
    beyond the mask is opened by the disc once more, so only what is wider than it there joins the mask (a horn the mask
    missed, not the thin band of points that stand a pixel or two beyond the mask's outline); then grown by the margin.
    """
    foot = np.zeros(mask.shape, np.uint8)
    if len(points_in_world):
        row, col, ok = _pixels(camera, points_in_world, mask.shape)
        foot[row[ok], col[ok]] = 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        foot = cv2.morphologyEx(cv2.morphologyEx(foot, cv2.MORPH_CLOSE, disc), cv2.MORPH_OPEN, disc)
        # only the wide parts beyond the mask: one the mask missed (a horn) stays, the band a pixel or two wide that the
        # dense points' own protrusion draws along the whole outline goes (the demo's mesh stood 1.9-2.4 px outside its masks)
        foot = cv2.morphologyEx(foot & (~mask).astype(np.uint8), cv2.MORPH_OPEN, disc)
    both = (mask.astype(np.uint8) | foot)
    r = int(np.ceil(margin_px))
    if r > 0:
        both = cv2.dilate(both, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return Silhouette(camera=camera, inside=both.astype(bool))


def outside_count(points: NDArray[np.float64], silhouettes: Sequence[Silhouette]) -> NDArray[np.int64]:
    """(N,) in how many views each point (N, 3) projects in the frame, in front, but outside the silhouette."""
    out = np.zeros(len(points), np.int64)
    for s in silhouettes:
        row, col, ok = _pixels(s.camera, points, s.inside.shape)
        bad = np.zeros(len(points), bool)
        bad[ok] = ~s.inside[row[ok], col[ok]]
        out += bad
    return out


def pull_into_hull(mesh: Mesh, silhouettes: Sequence[Silhouette], *, max_move: float, steps: int, drop_rest: bool = False
                   ) -> tuple[Mesh, dict[str, int]]:
    """Move the vertices that lie outside a silhouette inwards along their normals until they lie inside all of them.

    Each such vertex tries the depths ``max_move * k / steps`` (k = 1..steps) along its inward normal and takes the
    first that no view puts outside its silhouette; a vertex that no step brings inside stays where it is, or goes
    (``drop_rest``: where the surface is turned inside out, the open rim of a trimmed closing, its normal points in and
    no step along it gets inside). Vectorised over the vertices (one projection per view and step).

    Args:
        mesh: the trimmed mesh, in the cameras' world frame.
        silhouettes: the views (:func:`silhouette`).
        max_move: the longest move, in world units.
        steps: depths tried up to ``max_move``.
        drop_rest: remove the vertices (and their faces) that no step brings inside.
    Returns:
        The mesh with the vertices moved (colours and densities kept) and the counts: ``hull_outside_vertices``
        (outside one silhouette or more), ``hull_moved_vertices``, ``hull_removed_vertices``.
    """
    v = mesh.vertices
    bad = np.flatnonzero(outside_count(v, silhouettes) > 0)
    counts = {"hull_outside_vertices": int(bad.size), "hull_moved_vertices": 0, "hull_removed_vertices": 0}
    if bad.size == 0:
        return mesh, counts
    n = vertex_normals(v, mesh.triangles)[bad]
    new = v.copy()
    todo = np.ones(bad.size, bool)
    for k in range(1, steps + 1):
        idx = np.flatnonzero(todo)
        if idx.size == 0:
            break
        p = v[bad[idx]] - (max_move * k / steps) * n[idx]
        ok = outside_count(p, silhouettes) == 0
        new[bad[idx[ok]]] = p[ok]
        todo[idx[ok]] = False
    counts["hull_moved_vertices"] = int(bad.size - todo.sum())
    out = Mesh(vertices=new, triangles=mesh.triangles, colours=mesh.colours, densities=mesh.densities)
    if drop_rest and todo.any():
        drop = np.zeros(len(v), bool)
        drop[bad[todo]] = True
        out = remove_vertices(out, drop)
        counts["hull_removed_vertices"] = int(todo.sum())
    return out, counts


def seen_faces(mesh: Mesh, silhouettes: Sequence[Silhouette], *, tolerance: float) -> NDArray[np.bool_]:
    """(F,) whether some view sees each face: its centroid projects inside the view's silhouette and the view's ray to it
    meets no other face of ``mesh`` more than ``tolerance`` (world units) before it (from the front or, through a hole,
    from behind: either way the face shows in that view's picture)."""
    import open3d as o3d

    T = np.asarray(mesh.triangles, np.int64)
    out = np.zeros(len(T), bool)
    if len(T) == 0:
        return out
    cent = mesh.vertices[T].mean(1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(T.astype(np.uint32)))
    for s in silhouettes:
        row, col, ok = _pixels(s.camera, cent, s.inside.shape)
        ok[ok] = s.inside[row[ok], col[ok]]
        idx = np.flatnonzero(ok & ~out)
        if idx.size == 0:
            continue
        d = cent[idx] - s.camera.centre
        dist = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(s.camera.centre, d.shape), d / np.maximum(dist, 1e-30)[:, None]]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))  # type: ignore[attr-defined]
        t_hit = hit["t_hit"].numpy().astype(np.float64)
        first = (hit["primitive_ids"].numpy().astype(np.int64) == idx) | (t_hit >= dist - tolerance)
        out[idx[first]] = True
    return out


def workspace_silhouettes(workspace: Workspace, rec: Any, points_in_world: NDArray[np.float64], *, margin_px: float,
                          footprint: bool | None) -> list[Silhouette]:
    """The silhouettes of the registered images of ``rec`` that have a mask in ``WS/masks`` ([] when none has).

    ``footprint`` None: the dense points' footprint joins the masks only when they are the subject stage's own
    (``subject.json``'s ``masks_source`` "auto", whose masks can miss a horn the dense stage found beyond them; the
    dense stage's protrusion rule, ``dense.stage.resolve_protrusion``); masks the user gave are taken as they are.

    Raises:
        InputError: an unreadable or wrong-size mask.
    """
    if rec is None or not workspace.masks_dir.is_dir():
        return []
    use_points = workspace.read_subject().get("masks_source") == "auto" if footprint is None else footprint
    pts = points_in_world if use_points else np.zeros((0, 3))
    out = []
    for im in sorted((i for i in rec.images.values() if i.has_pose), key=lambda i: i.name):
        path = workspace.masks_dir / f"{im.name}.png"
        if not path.exists():
            continue
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if mask is None or mask.shape != (im.camera.height, im.camera.width):
            raise InputError(f"{path}: unreadable or not {im.camera.width}x{im.camera.height}; fix or delete it and rerun `sfm-face mesh`")
        try:
            cam = Camera.from_pycolmap(im)
        except InputError:  # fisheye, FOV: as a pinhole with its K (a margin of a pixel or two covers the difference near the centre)
            cam = Camera.from_pycolmap(im, pinhole=True)
        out.append(silhouette(cam, mask > 0, pts, margin_px=margin_px))
    return out


__all__ = ["Silhouette", "outside_count", "pull_into_hull", "seen_faces", "silhouette", "workspace_silhouettes"]
