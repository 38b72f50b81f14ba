"""Tracking a fitted template from instant to instant (issue 20, part 2), and its glTF animation (pure maths + I/O).

Each instant's scan is fitted starting from the previous instant's fit: :func:`sfm_face.fit.nonrigid.refine` with
the previous vertices as the start and as the springs' rest shape (so a still subject stays where it is, and a
moving one is followed by the smallest bend that meets its scan), and no landmarks. One topology throughout.

:func:`write_animation_glb` writes the frames as one binary glTF 2.0 mesh with one morph target per frame after
the first (``POSITION`` displacements from frame 0) and an animation whose ``weights`` channel switches frame k's
target on at its time (``STEP`` interpolation; glTF 2.0 specification, "Morph targets" and "Animations").

The scans are meshes (:func:`track`: the ground-truth benchmark) or oriented point clouds (:func:`track_clouds`: the
per-instant dense clouds of a rig workspace, :mod:`sfm_face.fit.frames`). ``TrackConfig.coarse`` adds a first
refinement per instant (in `fit --frames` stiff, wide and as rigid as possible: a turned ear is caught before the fine
one), ``TrackConfig.hold`` weighs the sliding term per vertex by how near the rest shape already lies to the instant's
cloud (:func:`hold_weights`). ``photo`` adds a term made per instant and refinement (:mod:`sfm_face.fit.photo`: the pictures,
which see the motion along the surface that nearest points cannot).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.config import check_value
from sfm_face.errors import InputError
from sfm_face.fit.nonrigid import NonrigidConfig, Refined, refine, vertex_normals


@dataclass(frozen=True, kw_only=True)
class TrackConfig:
    """How each instant is fitted from the previous one."""

    # the per-instant refinement: no scan -> template term and no point-to-point pull (both slide vertices along a
    # still scan towards its points: +14% p90 error in 8 instants with the fit's weights, +4% with point 0.05), stiffer
    # springs (0.6): on the deforming head (scripts/bench_fit.py --track 6) p90 <= 1.32% of the diagonal at every
    # instant (seeds 0-2)
    refine: NonrigidConfig = field(default_factory=lambda: NonrigidConfig(iterations=20, coverage=0.0, point=0.0, spring=0.6,
                                                                                         slide=1.0))
    # slide 1: the fit's 10 holds the jaw back (1.45% against 1.31% p90 at the widest opening, --track 6 seed 1), and
    # 0 lets a still subject drift (+10% in 6 instants in tests/test_fit.py, 0.27% -> 0.30%; slide 1: +0.6%)
    rest_first: bool = False  # the springs' rest shape is the first fit (``start``), not the previous instant's: each
    # instant is started from the previous one but bends only from the fit, so noise does not add up over the instants
    coarse: NonrigidConfig | None = None  # a first refinement of each instant before ``refine`` (None: none): e.g. stiff
    # as-rigid-as-possible springs, a wide matching distance and the scan -> template term, so that a part that turned
    # further than ``refine``'s matching distance (an ear) is caught before the fine refinement
    hold: float = 0.0  # the sliding term only where the rest shape already lies on the instant's cloud: each vertex's
    # weight of ``mu`` is 1 where the rest vertex lies within ``hold`` of the cloud (its nearest point, averaged over its
    # neighbours 3 times), falling to 0 at 2 ``hold``: the parts that did not move keep their place along the surface,
    # the moving ones are free (0: the same weight everywhere)

    def __post_init__(self) -> None:
        check_value(self, "hold", lo=0.0, hi=1.0, why="share of the diagonal (0: off)")


def track(start: NDArray[np.float64], triangles: NDArray[np.int64], scans: Sequence[tuple[NDArray[np.float64], NDArray[np.int64]]],
          config: TrackConfig | None = None) -> list[NDArray[np.float64]]:
    """(V, 3) vertices of the template at every instant, each fitted from the previous one.

    Args:
        start: (V, 3) the template fitted to the first instant (`fit_mesh`).
        triangles: (F, 3) its triangles.
        scans: per instant, the scan's (S, 3) vertices and (G, 3) triangles (the first instant's included).
        config: the per-instant refinement.
    Returns:
        One (V, 3) array per scan.
    """
    clouds = [(np.asarray(sv, np.float64), vertex_normals(np.asarray(sv, np.float64), np.asarray(sf, np.int64))) for sv, sf in scans]
    return [r.vertices for r in track_clouds(start, triangles, clouds, config)]


def track_clouds(start: NDArray[np.float64], triangles: NDArray[np.int64], clouds: Sequence[tuple[NDArray[np.float64], NDArray[np.float64]]],
                 config: TrackConfig | None = None, *, diagonal: float | None = None,
                 targets: Callable[[int, NDArray[np.float64]], tuple[NDArray[np.int64], NDArray[np.float64]]] | None = None,
                 target_weight: float = 0.0,
                 photo: Callable[[int, str, NDArray[np.float64]], Callable[[NDArray[np.float64]], Any] | None] | None = None) -> list[Refined]:
    """:func:`track` on oriented point clouds: each instant's refinement, fitted from the previous one.

    Args:
        start: (V, 3) the template fitted to the first instant (or to the mesh of all instants).
        triangles: (F, 3) its triangles (outward normals by their winding).
        clouds: per instant, (S, 3) points and (S, 3) unit outward normals (a dense cloud: oriented patches).
        config: the per-instant refinement.
        diagonal: the length every weight's distance is a share of; None: each cloud's own bounding-box diagonal
            (a partial cloud's box changes from instant to instant: give the mesh's to keep the weights fixed).
        targets: ``targets(k, x)`` -> (M,) vertex indices and (M, 3) their targets at instant k (k >= 1), given the
            (V, 3) fit ``x`` of instant k - 1 (the image correspondences, :func:`sfm_face.fit.flow.flow_targets`);
            they enter the refinement as its landmark term with the weight ``target_weight``. None: none.
        photo: ``photo(k, "coarse" | "fine", x)`` -> the photometric term of instant k for that refinement (or None), given
            the (V, 3) fit ``x`` of instant k - 1 (the start at k = 0; :class:`sfm_face.fit.photo.PhotoTerm`). None: none.
    Returns:
        One refinement per cloud (``vertices`` (V, 3), ``matched`` (V,), the energies).
    Raises:
        InputError: a cloud without points, or points and normals of different shapes.
    """
    cfg = config or TrackConfig()
    x = first = np.asarray(start, np.float64)
    tri = np.asarray(triangles, np.int64)
    out: list[Refined] = []
    no_index = np.zeros(0, np.int64)
    no_points = np.zeros((0, 3))
    for k, (pts, nrm) in enumerate(clouds):  # one refinement per instant (each a vectorised sparse solve)
        pts = np.asarray(pts, np.float64)
        if len(pts) == 0:
            raise InputError(f"track: instant {k} has no scan points; give every instant a cloud (or leave the instant out)")
        nrm = np.asarray(nrm, np.float64)
        idx, goal, rcfg, ccfg = no_index, no_points, cfg.refine, cfg.coarse
        if targets is not None and k > 0 and target_weight > 0:
            idx, goal = targets(k, x)
            rcfg = replace(cfg.refine, landmark=target_weight)
            ccfg = replace(ccfg, landmark=target_weight) if ccfg is not None else None
        rest = first if cfg.rest_first else x
        diag = float(diagonal) if diagonal is not None else float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        weights = hold_weights(rest, tri, pts, cfg.hold * diag) if cfg.hold > 0 else None
        prev = x
        if ccfg is not None:
            x = refine(x, tri, pts, nrm, idx, goal, ccfg, diagonal=diagonal, rest=rest, slide_weights=weights,
                       photo=photo(k, "coarse", prev) if photo is not None else None).vertices
        r = refine(x, tri, pts, nrm, idx, goal, rcfg, diagonal=diagonal, rest=rest, slide_weights=weights,
                   photo=photo(k, "fine", prev) if photo is not None else None)
        x = r.vertices
        out.append(r)
    return out


def hold_weights(rest: NDArray[np.float64], triangles: NDArray[np.int64], points: NDArray[np.float64], hold: float) -> NDArray[np.float64]:
    """(V,) the sliding term's weight per vertex (``TrackConfig.hold``): 1 where the rest vertex lies within ``hold`` of
    the cloud (the distance to its nearest point, averaged with its neighbours' 3 times), 0 beyond 2 ``hold``, linear between.

    Args:
        rest: (V, 3) the rest shape (the first fit).
        triangles: (F, 3) its triangles.
        points: (S, 3) the instant's cloud.
        hold: a length in the cloud's unit (> 0).
    """
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    from sfm_face.fit.nonrigid import edges_of

    n = len(rest)
    e = edges_of(triangles)
    adj = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr() + sp.identity(n)
    avg = sp.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj  # each vertex and its neighbours, alike
    d = cKDTree(points).query(rest)[0]
    for _ in range(3):
        d = avg @ d
    return np.clip((2.0 * hold - d) / hold, 0.0, 1.0)


_FLOAT, _UINT32, _ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 5126, 5125, 34962, 34963


def write_animation_glb(path: Path, frames: Sequence[NDArray[np.float64]], triangles: NDArray[np.int64], times_s: Sequence[float],
                        *, metres_per_unit: float | None = None) -> Path:
    """Write ``frames`` (each (V, 3), one topology) as a morph-target animation in binary glTF 2.0 (module docstring).

    Args:
        path: the ``.glb``.
        frames: per instant, (V, 3) vertices.
        triangles: (F, 3).
        times_s: the instants' times in seconds, increasing.
        metres_per_unit: the node's scale (0.001 for a model in mm), or None.
    Raises:
        InputError: frames of different shapes, or times that do not match or do not increase.
    """
    f0 = np.asarray(frames[0], np.float64)
    if any(np.shape(f) != f0.shape for f in frames) or f0.ndim != 2 or f0.shape[1] != 3:
        raise InputError(f"{path}: every frame must be (V, 3) with one V, got {[np.shape(f) for f in frames][:4]}")
    t = np.asarray(times_s, np.float32)
    if len(t) != len(frames) or (len(t) > 1 and np.any(np.diff(t) <= 0)):
        raise InputError(f"{path}: {len(t)} times for {len(frames)} frames, or times not increasing; give one time per frame")
    n_t = len(frames) - 1
    pos = np.ascontiguousarray(f0, np.float32)
    targets = [np.ascontiguousarray(np.asarray(f, np.float64) - f0, np.float32) for f in frames[1:]]
    weights = np.zeros((len(frames), n_t), np.float32)
    weights[np.arange(1, len(frames)), np.arange(n_t)] = 1.0  # frame k shows target k - 1 alone
    idx = np.ascontiguousarray(np.asarray(triangles, np.int64).ravel(), np.uint32)
    blobs: list[bytes] = []
    views: list[dict[str, Any]] = []
    offset = 0

    def add(data: bytes, target: int | None) -> int:
        nonlocal offset
        view: dict[str, Any] = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        pad = (-len(data)) % 4
        blobs.append(data + b"\0" * pad)
        offset += len(data) + pad
        return len(views) - 1

    def vec3(a: NDArray[np.float32]) -> dict[str, Any]:
        return {"bufferView": add(a.tobytes(), _ARRAY_BUFFER), "componentType": _FLOAT, "count": len(a), "type": "VEC3",
                "min": [float(v) for v in a.min(0)], "max": [float(v) for v in a.max(0)]}

    accessors = [vec3(pos), {"bufferView": add(idx.tobytes(), _ELEMENT_ARRAY_BUFFER), "componentType": _UINT32,
                             "count": int(idx.size), "type": "SCALAR"}]
    accessors += [vec3(d) for d in targets]
    primitive: dict[str, Any] = {"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}
    mesh: dict[str, Any] = {"name": "fitted", "primitives": [primitive]}
    doc: dict[str, Any] = {"asset": {"version": "2.0", "generator": "sfm-face fit"}, "scene": 0, "scenes": [{"nodes": [0]}],
                           "nodes": [{"mesh": 0, "name": "fitted", **({"scale": [float(metres_per_unit)] * 3} if metres_per_unit else {})}]}
    if n_t:
        primitive["targets"] = [{"POSITION": 2 + k} for k in range(n_t)]
        mesh["weights"] = [0.0] * n_t
        accessors.append({"bufferView": add(t.tobytes(), None), "componentType": _FLOAT, "count": len(t), "type": "SCALAR",
                          "min": [float(t.min())], "max": [float(t.max())]})
        accessors.append({"bufferView": add(weights.ravel().tobytes(), None), "componentType": _FLOAT, "count": int(weights.size),
                          "type": "SCALAR"})
        doc["animations"] = [{"name": "frames", "samplers": [{"input": len(accessors) - 2, "output": len(accessors) - 1,
                                                              "interpolation": "STEP"}],
                              "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}]
    binary = b"".join(blobs)
    doc.update(meshes=[mesh], accessors=accessors, bufferViews=views, buffers=[{"byteLength": len(binary)}])
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(binary)))
        fh.write(struct.pack("<II", len(js), 0x4E4F534A) + js)
        fh.write(struct.pack("<II", len(binary), 0x004E4942) + binary)
    return path
