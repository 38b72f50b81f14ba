"""The scan's landmarks for `sfm-face fit`: given in 3D, picked in 2+ images (triangulated), or found automatically.

``--landmarks L.json`` is one JSON object, landmark name -> either

- ``[x, y, z]``: a point in the frame and unit of the workspace's mesh (the model frame of ``WS/orientation.json``:
  what MeshLab or Blender show on ``WS/mesh/*.ply``), or
- ``{"image.png": [u, v], ...}``: the same spot picked in two or more registered images (pixels in COLMAP's
  convention, the first pixel's centre at (0.5, 0.5)); triangulated with the registered cameras
  (:mod:`sfm_face.scale.triangulate`, Hartley & Zisserman 12.2) and brought into the model frame.

Every name must be a landmark of the template. Without a file (or with ``auto_landmarks``) the template's
landmarks are carried over automatically (:func:`auto_landmarks`): a similarity from the template to the scan
(centroids, RMS radii, then scaled ICP both ways: Besl & McKay 1992 with Umeyama 1991's closed form in each step),
each landmark snapped to the scan, then moved to the most prominent scan point near it along the template's
normal there, outwards where the template bulges (the tip of a muzzle, an ear, a horn; an eye), inwards where it
is dented (a nostril): the curvature extremes the landmarks sit on. The user's points win over the automatic ones of the same name.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sfm_face.errors import InputError
from sfm_face.geometry.transforms import umeyama

logger = logging.getLogger(__name__)

FORM = 'a JSON object of landmark name -> [x, y, z] in the mesh\'s frame, or {"image.png": [u, v], ...} in 2+ images'


@dataclass(frozen=True, kw_only=True)
class ScanLandmark:
    """One landmark on the scan."""

    point: NDArray[np.float64]  # (3,) in the model frame (the mesh's)
    source: str  # "given" (3D), "triangulated" (pixels) or "auto"
    views: int = 0  # images it was picked in (triangulated)
    reprojection_px: float = 0.0  # RMS reprojection error of the triangulated point


def _is_xyz(value: Any) -> bool:
    return isinstance(value, list) and len(value) == 3 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)


def _is_uv(value: Any) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)


def read_landmarks(path: Path, template_names: list[str]) -> dict[str, Any]:
    """``L.json``: name -> (3,) point or {image: (2,) pixel} (module docstring), checked against the template's names.

    Raises:
        InputError: a missing or malformed file, a name the template lacks, a point picked in fewer than 2 images.
    """
    from sfm_face.config import read_json_file

    data = read_json_file(path, what="landmarks file", option="--landmarks L.json", form=FORM)
    if not isinstance(data, dict) or not data:
        raise InputError(f"{path}: expected {FORM}; got {type(data).__name__ if not isinstance(data, dict) else 'an empty object'}")
    missing = [n for n in data if n not in template_names]
    if missing:
        raise InputError(f"{path}: landmark {missing[0]!r} is not a landmark of the template (it has {', '.join(template_names)}); "
                         "rename it or add it to the template's landmarks JSON")
    out: dict[str, Any] = {}
    for name, value in data.items():
        if _is_xyz(value):
            out[name] = np.asarray(value, np.float64)
        elif isinstance(value, dict) and value and all(_is_uv(uv) for uv in value.values()):
            if len(value) < 2:
                raise InputError(f"{path}: landmark {name!r} is picked in {len(value)} image only; pick it in 2 or more registered "
                                 "images so it can be triangulated (or give [x, y, z])")
            out[name] = {str(k): np.asarray(v, np.float64) for k, v in value.items()}
        else:
            raise InputError(f"{path}: landmark {name!r} is {json.dumps(value)[:80]}; give [x, y, z] or "
                             '{"image.png": [u, v], ...} in 2+ images')
    return out


def similarity_to_scan(template: NDArray[np.float64], scan: NDArray[np.float64], *, iterations: int = 40,
                       keep: float = 0.8, samples: int = 5000, seed: int = 0) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Similarity ``scan_from_template`` (s, R (3, 3), t (3,)) of (V, 3) template vertices onto (S, 3) scan points.

    Start: the centroids matched, the scale from the RMS radii, no rotation (template and model frame are both
    +Y up, +Z the face). Then trimmed ICP with scale, both ways: each step matches every template vertex to its
    nearest scan point and ``samples`` scan points (seeded) to their nearest template vertex, keeps the ``keep``
    share nearest of each, and fits the similarity to all the pairs in closed form (Umeyama 1991). The scan ->
    template pairs hold a partial scan (the phones' side of the head) where it is, not at the template's centre.
    """
    tree = cKDTree(scan)
    rng = np.random.default_rng(seed)
    pts = scan[np.sort(rng.choice(len(scan), size=min(samples, len(scan)), replace=False))]
    ct, cs = template.mean(axis=0), scan.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((scan - cs) ** 2, axis=1)) / np.mean(np.sum((template - ct) ** 2, axis=1))))
    R = np.eye(3)
    t = cs - s * ct
    for _ in range(iterations):
        moved = s * template @ R.T + t
        d, idx = tree.query(moved)
        sel = d <= np.quantile(d, keep)
        d2, j = cKDTree(moved).query(pts)
        sel2 = d2 <= np.quantile(d2, keep)
        src = np.concatenate([template[sel], template[j[sel2]]])
        dst = np.concatenate([scan[idx[sel]], pts[sel2]])
        s_new, R_new, t_new = umeyama(src, dst)
        change = abs(s_new - s) / s + float(np.linalg.norm(R_new - R)) + float(np.linalg.norm(t_new - t)) / (s * np.ptp(template, axis=0).max())
        s, R, t = s_new, R_new, t_new
        if change < 1e-7:
            break
    return s, R, t


def auto_landmarks(template: NDArray[np.float64], triangles: NDArray[np.int64], landmarks: dict[str, int], scan: NDArray[np.float64],
                   *, radius: float = 0.02) -> dict[str, ScanLandmark]:
    """The template's landmarks carried onto the scan (module docstring).

    Args:
        template: (V, 3) template vertices.
        triangles: (F, 3) its triangles.
        landmarks: name -> template vertex.
        scan: (S, 3) scan points.
        radius: how far from the snapped point the prominent point is looked for, as a share of the scan's diagonal.
    """
    from sfm_face.fit.nonrigid import edges_of, laplacian, vertex_normals

    s, R, t = similarity_to_scan(template, scan)
    moved = s * template @ R.T + t
    normals = vertex_normals(moved, triangles)
    # the umbrella vector (degree x - sum of neighbours) along the normal: > 0 on a tip, < 0 in a dent
    bulge = np.sign(np.einsum("ij,ij->i", laplacian(edges_of(triangles), len(moved)) @ moved, normals))
    tree = cKDTree(scan)
    r = radius * float(np.linalg.norm(scan.max(axis=0) - scan.min(axis=0)))
    out: dict[str, ScanLandmark] = {}
    for name, vi in landmarks.items():  # one per landmark (about a dozen), each vectorised over its neighbours
        _, nearest = tree.query(moved[vi])
        near = np.asarray(tree.query_ball_point(scan[nearest], r), np.int64)
        height = (scan[near] - moved[vi]) @ normals[vi]
        best = near[int(np.argmax(bulge[vi] * height))] if len(near) and bulge[vi] != 0 else nearest
        out[name] = ScanLandmark(point=scan[best].copy(), source="auto")
    return out
