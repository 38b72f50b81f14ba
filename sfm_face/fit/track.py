"""Tracking a fitted template from instant to instant (issue 20, part 2), and its glTF animation (pure maths + I/O).

Each instant's scan is fitted starting from the previous instant's fit (``TrackConfig.order`` "outward": from its
neighbour nearer the instant the start lies on best, :func:`tracking_order`): :func:`sfm_face.fit.nonrigid.refine` with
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
    rest_moving: float = 0.0  # with ``rest_first`` and ``hold``: the springs of the parts that moved and were followed rest
    # on the fit of the instant it is tracked from, not on the first fit: a vertex's share is (1 - its ``hold`` weight: the
    # first fit off the cloud) x (the same weight of the neighbour's fit with this width, a share of the diagonal: that fit on
    # the cloud), the blend of both shapes between; the still parts and those no phone sees rest on the first fit, the jaw
    # and the ears bend from their last pose, not back towards the first fit's (0: off)
    coarse: NonrigidConfig | None = None  # a first refinement of each instant before ``refine`` (None: none): e.g. stiff
    # as-rigid-as-possible springs, a wide matching distance and the scan -> template term, so that a part that turned
    # further than ``refine``'s matching distance (an ear) is caught before the fine refinement
    hold: float = 0.0  # the sliding term only where the rest shape already lies on the instant's cloud: each vertex's
    # weight of ``mu`` is 1 where the rest vertex lies within ``hold`` of the cloud (its nearest point, averaged over its
    # neighbours 3 times), falling to 0 at 2 ``hold``: the parts that did not move keep their place along the surface,
    # the moving ones are free (0: the same weight everywhere)

    order: str = "forward"  # the order the instants are tracked in: "forward" from the first instant to the last, each
    # from the one before; "outward" from the instant whose cloud ``start`` lies on best (:func:`nearest_instant`: the one
    # nearest the start's pose) forward to the last, then from it backward to the first, each instant from its neighbour
    # nearer that one (no instant is reached from the start in one jump across the widest motion)
    passes: int = 1  # sweeps over the instants in the same order: after the first, each instant is refined again (its
    # coarse and fine refinements) from its own fit of the sweep before, its photometric term taken anew there

    def __post_init__(self) -> None:
        check_value(self, "hold", lo=0.0, hi=1.0, why="share of the diagonal (0: off)")
        check_value(self, "passes", lo=1, hi=10, integer=True, why="sweeps over the instants")
        check_value(self, "rest_moving", lo=0.0, hi=1.0, why="share of the diagonal (0: off)")
        if self.order not in ("forward", "outward"):
            from sfm_face.errors import ConfigError

            raise ConfigError(f"TrackConfig.order {self.order!r} is not one of ('forward', 'outward'); give one of them")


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


def nearest_instant(start: NDArray[np.float64], clouds: Sequence[tuple[NDArray[np.float64], NDArray[np.float64]]]) -> int:
    """The instant whose cloud ``start`` lies on best: the least median distance of its vertices to the cloud's nearest
    point (ties: the first). ``TrackConfig.order`` "outward" tracks from it; `fit --frames` takes its photometric reference there.

    Args:
        start: (V, 3) the fit (of the mesh of every instant).
        clouds: per instant, (S, 3) points and their normals.
    """
    from scipy.spatial import cKDTree

    x = np.asarray(start, np.float64)
    return int(np.argmin([np.median(cKDTree(np.asarray(pts, np.float64)).query(x)[0]) for pts, _ in clouds]))


def tracking_order(n: int, order: str, first: int) -> list[tuple[int, int | None]]:
    """(instant, the instant it starts from or None for the first one tracked) in the order :func:`track_clouds` fits them.

    Args:
        n: the number of instants.
        order: ``TrackConfig.order``: "forward" (0, 1, ..., n - 1) or "outward" (``first``, ``first + 1``, ..., n - 1,
            then ``first - 1``, ..., 0).
        first: the instant tracked first with "outward" (0 <= first < n).
    """
    if order == "forward" or n == 0:
        return [(k, k - 1 if k > 0 else None) for k in range(n)]
    if not 0 <= first < n:
        raise InputError(f"track: instant {first} to track first is not one of the {n} instants; give 0 to {n - 1}")
    return [(first, None), *((k, k - 1) for k in range(first + 1, n)), *((k, k + 1) for k in range(first - 1, -1, -1))]


def track_clouds(start: NDArray[np.float64], triangles: NDArray[np.int64], clouds: Sequence[tuple[NDArray[np.float64], NDArray[np.float64]]],
                 config: TrackConfig | None = None, *, diagonal: float | None = None,
                 targets: Callable[[int, NDArray[np.float64]], tuple[NDArray[np.int64], NDArray[np.float64]]] | None = None,
                 target_weight: float = 0.0,
                 photo: Callable[[int, str, NDArray[np.float64]], Callable[[NDArray[np.float64]], Any] | None] | None = None,
                 first: int | None = None) -> list[Refined]:
    """:func:`track` on oriented point clouds: each instant's refinement, fitted from its neighbour's (``TrackConfig.order``).

    Args:
        start: (V, 3) the template fitted to the first instant (or to the mesh of all instants).
        triangles: (F, 3) its triangles (outward normals by their winding).
        clouds: per instant, (S, 3) points and (S, 3) unit outward normals (a dense cloud: oriented patches).
        config: the per-instant refinement and the order.
        diagonal: the length every weight's distance is a share of; None: each cloud's own bounding-box diagonal
            (a partial cloud's box changes from instant to instant: give the mesh's to keep the weights fixed).
        targets: ``targets(k, x)`` -> (M,) vertex indices and (M, 3) their targets at instant k (k >= 1), given the
            (V, 3) fit ``x`` of instant k - 1 (the image correspondences, :func:`sfm_face.fit.flow.flow_targets`);
            they enter the refinement as its landmark term with the weight ``target_weight``. None: none. Needs the
            order "forward" and one pass.
        photo: ``photo(k, "coarse" | "fine", x)`` -> the photometric term of instant k for that refinement (or None), given
            the (V, 3) fit ``x`` of the instant it is tracked from (``start`` for the first one tracked;
            :class:`sfm_face.fit.photo.PhotoTerm`). None: none.
        first: with the order "outward", the instant tracked first; None: :func:`nearest_instant` of ``start``.
    Returns:
        One refinement per cloud, in the clouds' order (``vertices`` (V, 3), ``matched`` (V,), the energies).
    Raises:
        InputError: a cloud without points, or points and normals of different shapes; image targets with the order
            "outward" or more than one pass.
    """
    cfg = config or TrackConfig()
    first_fit = np.asarray(start, np.float64)
    tri = np.asarray(triangles, np.int64)
    n = len(clouds)
    k0 = (first if first is not None else nearest_instant(first_fit, clouds)) if cfg.order == "outward" and n else 0
    if targets is not None and target_weight > 0 and (cfg.order != "forward" or cfg.passes != 1):
        raise InputError(f"track: instant {k0} is tracked first ({cfg.order}, {cfg.passes} pass(es)), but image "
                         "targets run from each previous instant; give TrackConfig.order 'forward' and passes 1")
    order = tracking_order(n, cfg.order, k0)
    done: dict[int, Refined] = {}
    no_index = np.zeros(0, np.int64)
    no_points = np.zeros((0, 3))
    for sweep in range(cfg.passes):
        for k, came_from in order:  # one refinement per instant (each a vectorised sparse solve)
            pts, nrm = clouds[k]
            pts = np.asarray(pts, np.float64)
            if len(pts) == 0:
                raise InputError(f"track: instant {k} has no scan points; give every instant a cloud (or leave the instant out)")
            nrm = np.asarray(nrm, np.float64)
            prev = first_fit if came_from is None else done[came_from].vertices  # the fit of the instant it is tracked from
            x = done[k].vertices if sweep > 0 else prev  # a later sweep: from the instant's own fit of the sweep before
            idx, goal, rcfg, ccfg = no_index, no_points, cfg.refine, cfg.coarse
            if targets is not None and came_from is not None and target_weight > 0:
                idx, goal = targets(k, prev)
                rcfg = replace(cfg.refine, landmark=target_weight)
                ccfg = replace(ccfg, landmark=target_weight) if ccfg is not None else None
            rest = first_fit if cfg.rest_first else prev
            diag = float(diagonal) if diagonal is not None else float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
            weights = hold_weights(rest, tri, pts, cfg.hold * diag) if cfg.hold > 0 else None
            if cfg.rest_first and cfg.rest_moving > 0 and weights is not None and came_from is not None:
                # the parts that moved (the first fit off the cloud) and were followed (the neighbour's fit on it) bend from
                # the neighbour's fit; the others, the parts no phone sees included, from the first fit
                followed = (1.0 - weights) * hold_weights(prev, tri, pts, cfg.rest_moving * diag)
                rest = (1.0 - followed[:, None]) * first_fit + followed[:, None] * prev
            if ccfg is not None:
                x = refine(x, tri, pts, nrm, idx, goal, ccfg, diagonal=diagonal, rest=rest, slide_weights=weights,
                           photo=photo(k, "coarse", prev) if photo is not None else None).vertices
            done[k] = refine(x, tri, pts, nrm, idx, goal, rcfg, diagonal=diagonal, rest=rest, slide_weights=weights,
                             photo=photo(k, "fine", prev) if photo is not None else None)
    return [done[k] for k in range(n)]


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
