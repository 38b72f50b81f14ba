"""One source view per face: a labelling that trades view quality against seams (Waechter et al. 2014, sec. 4.1).

The energy of a labelling ``l`` (one view per seen face) is

    E(l) = sum_f D_f(l_f) + sum_(f, g adjacent) w_fg [l_f != l_g]

* **Data term** ``D_f(c) = (a_f / mean a) (1 - q_fc / max_c' q_fc')``: ``q_fc`` is the face's quality in view c, its
  projected area per unit area ``cos^p (focal / depth)^2`` (seed 001's cosine weight times resolution, from
  :func:`sfm_face.texture.bake.view_weights`), so 0 for the face's best view and up to its relative area for a
  view that barely sees it; views that do not see the face are not candidates.
* **Smoothness** (Potts): ``w_fg = seam_cost * |e_fg| / mean |e|``, the length of the shared edge: a chart border
  costs its length.

No graph-cut library is at hand, so the energy is minimised by min-sum loopy belief propagation over the face
adjacency, every face restricted to its few candidate views ("slots"): sequential sweeps over the faces in index
order, forward then backward, compiled with numba (a loop over faces, one thread: the same input gives the same
labels), then by vectorised ICM sweeps that move only a set of faces no two of which are adjacent (each move lowers
the energy, so they stop at a local minimum). Ties go to the lower slot (the better view).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

UNSEEN = -1  # label of a face no view sees
_INVALID = np.float32(1e9)  # data cost of an empty slot (finite: messages subtract costs)


def edge_faces(triangles: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The interior edges of a mesh, the two faces on either side and where the edge sits in each.

    Edges with one face (the boundary) or more than two (non-manifold) are left out.

    Args:
        triangles: (F, 3) vertex indices.
    Returns:
        ``edges`` (E, 2) vertex pairs (lower index first), ``faces`` (E, 2) the faces on either side, ``slots``
        (E, 2, 2): ``slots[e, s]`` are the corners (0..2) of ``edges[e, 0]`` and ``edges[e, 1]`` in ``faces[e, s]``.
    """
    F = len(triangles)
    a, b = np.array([0, 1, 2]), np.array([1, 2, 0])
    va, vb = triangles[:, a].ravel(), triangles[:, b].ravel()  # (3F,) half-edges
    face = np.repeat(np.arange(F, dtype=np.int64), 3)
    sa, sb = np.tile(a, F), np.tile(b, F)
    swap = va > vb
    lo, hi = np.where(swap, vb, va), np.where(swap, va, vb)
    s_lo, s_hi = np.where(swap, sb, sa), np.where(swap, sa, sb)
    key = lo.astype(np.int64) * (int(triangles.max(initial=0)) + 1) + hi
    order = np.argsort(key, kind="stable")
    k = key[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    count = np.diff(np.r_[start, len(k)])
    two = start[count == 2]
    i, j = order[two], order[two + 1]
    edges = np.stack([lo[i], hi[i]], 1)
    faces = np.stack([face[i], face[j]], 1)
    slots = np.stack([np.stack([s_lo[i], s_hi[i]], 1), np.stack([s_lo[j], s_hi[j]], 1)], 1)
    return edges, faces, slots


@dataclass(frozen=True, kw_only=True)
class Candidates:
    """The views each face may take and what each costs (the data term)."""

    view: NDArray[np.int64]  # (F, K) candidate views, best first; UNSEEN in empty slots
    cost: NDArray[np.float32]  # (F, K) data cost D_f of each slot (_INVALID in empty slots)

    @property
    def seen(self) -> NDArray[np.bool_]:
        """(F,) faces with at least one candidate."""
        return self.view[:, 0] >= 0


def candidates(weight: NDArray[np.float64], visible: NDArray[np.bool_], areas: NDArray[np.float64]) -> Candidates:
    """The data term: every visible view of a face as a slot, best first (see module docstring).

    Args:
        weight: (F, C) view quality ``q`` (0 where not visible).
        visible: (F, C) which views may colour the face.
        areas: (F,) face areas.
    Returns:
        The candidates, ``K`` = the most views any face has (at least 1).
    """
    F, C = weight.shape
    q = np.where(visible, weight, -1.0)
    K = max(1, int(visible.sum(1).max(initial=0)))
    order = np.argsort(-q, axis=1, kind="stable")[:, :K]  # ties: the lower view index
    qk = np.take_along_axis(q, order, 1)
    ok = qk >= 0
    qmax = np.maximum(qk[:, :1], 1e-30)
    rel = areas / max(float(areas[visible.any(1)].mean()) if visible.any() else 1.0, 1e-30)
    cost = np.where(ok, rel[:, None] * (1.0 - np.clip(qk, 0.0, None) / qmax), _INVALID).astype(np.float32)
    return Candidates(view=np.where(ok, order, UNSEEN).astype(np.int64), cost=cost)


def seam_weights(vertices: NDArray[np.float64], edges: NDArray[np.int64], seam_cost: float) -> NDArray[np.float32]:
    """(E,) Potts weight of each edge: ``seam_cost`` times its length over the mean edge length."""
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return (seam_cost * length / max(float(length.mean()) if len(length) else 1.0, 1e-30)).astype(np.float32)


@dataclass(frozen=True, kw_only=True)
class Labelling:
    """A view per face and what it costs."""

    labels: NDArray[np.int64]  # (F,) view of each face, UNSEEN where no view sees it
    energy: float  # E(labels)
    data_energy: float  # its data part
    seam_energy: float  # its smoothness part
    bp_rounds: int  # belief-propagation rounds run
    icm_moves: int  # faces ICM moved afterwards


def energy(cand: Candidates, slot: NDArray[np.int64], faces: NDArray[np.int64], w: NDArray[np.float32]) -> tuple[float, float]:
    """Data and smoothness energy of the labelling ``cand.view[f, slot[f]]`` (``faces``/``w``: the graph's edges)."""
    seen = cand.seen
    F = len(slot)
    data = float(cand.cost[np.arange(F), slot][seen].sum(dtype=np.float64))
    lab = np.where(seen, cand.view[np.arange(F), slot], UNSEEN)
    cut = lab[faces[:, 0]] != lab[faces[:, 1]]
    return data, float(w[cut].sum(dtype=np.float64))


def label_faces(cand: Candidates, faces: NDArray[np.int64], w: NDArray[np.float32], *, iterations: int = 30,
                max_icm_sweeps: int = 50) -> Labelling:
    """Minimise the labelling energy (see module docstring): belief propagation, then ICM to a local minimum.

    Args:
        cand: the data term (F faces, K slots).
        faces: (E, 2) adjacent faces (an edge whose faces are not both seen is ignored).
        w: (E,) Potts weight of each edge.
        iterations: belief-propagation rounds (0: start ICM from the best view of each face).
        max_icm_sweeps: cap on the ICM sweeps.
    Returns:
        The labelling.
    """
    F, K = cand.view.shape
    seen = cand.seen
    keep = seen[faces[:, 0]] & seen[faces[:, 1]]
    faces, w = faces[keep], w[keep]
    E = len(faces)
    src = np.concatenate([faces[:, 0], faces[:, 1]])  # directed edge d: src[d] -> dst[d]; its reverse is (d + E) % 2E
    dst = np.concatenate([faces[:, 1], faces[:, 0]])
    w2 = np.concatenate([w, w])
    rev = np.concatenate([np.arange(E, 2 * E), np.arange(E)])
    D = cand.cost
    slot = np.zeros(F, np.int64)
    rounds = 0
    if iterations > 0 and E > 0 and K > 1:
        # a face's candidate views are distinct: for each of dst's slots, the one slot of src with the same view (or none)
        vs, vd = cand.view[src], cand.view[dst]
        eq = (vs[:, :, None] == vd[:, None, :]) & (vs[:, :, None] >= 0)  # (2E, K_src, K_dst)
        match = np.where(eq.any(1), eq.argmax(1), -1).astype(np.int64)  # (2E, K_dst)
        del eq, vs, vd
        order = np.argsort(src, kind="stable")  # the directed edges grouped by their source face (CSR)
        indptr = np.searchsorted(src[order], np.arange(F + 1)).astype(np.int64)
        where = np.empty(2 * E, np.int64)
        where[order] = np.arange(2 * E)
        slot, rounds = _bp(D, indptr, dst[order].astype(np.int64), w2[order].astype(np.float32), where[rev[order]],
                           match[order], iterations)
    slot, moves = _icm(cand, slot, src, dst, w2, max_icm_sweeps)
    data, smooth = energy(cand, slot, faces, w)
    labels = np.where(seen, cand.view[np.arange(F), slot], UNSEEN)
    logger.debug("labelling: %d BP rounds, %d ICM moves, energy %.1f (data %.1f, seams %.1f)", rounds, moves, data + smooth, data, smooth)
    return Labelling(labels=labels, energy=data + smooth, data_energy=data, seam_energy=smooth, bp_rounds=rounds, icm_moves=moves)


@nb.njit(cache=True)
def _bp(D: NDArray[np.float32], indptr: NDArray[np.int64], dst: NDArray[np.int64], w: NDArray[np.float32],
        rev: NDArray[np.int64], match: NDArray[np.int64], iterations: int) -> tuple[NDArray[np.int64], int]:
    """Min-sum belief propagation, sequential: sweeps over the faces, forward then backward, each face sending its
    messages from the latest ones it received (converges in far fewer rounds than the synchronous schedule).

    ``indptr``/``dst``/``w``: the directed edges leaving each face (CSR), ``rev[d]`` the edge coming back,
    ``match[d, b]``: the slot of the source face holding the view of the destination's slot ``b`` (-1: none).
    Returns the slot of every face (argmin of its belief) and the sweeps run; ties go to the lower slot.
    """
    F, K = D.shape
    M = np.zeros((dst.shape[0], K), np.float32)  # message along edge d over its destination's slots
    B = np.empty(K, np.float32)
    h = np.empty(K, np.float32)
    slot = np.zeros(F, np.int64)
    stable = 0
    rounds = 0
    while rounds < iterations:
        rounds += 1
        changed = 0
        for step in range(F):
            i = step if rounds % 2 == 1 else F - 1 - step
            for k in range(K):
                B[k] = D[i, k]
            for d in range(indptr[i], indptr[i + 1]):
                for k in range(K):
                    B[k] += M[rev[d], k]
            for d in range(indptr[i], indptr[i + 1]):
                hmin = np.float32(np.inf)
                for k in range(K):
                    h[k] = B[k] - M[rev[d], k]
                    hmin = min(hmin, h[k])
                low = np.float32(np.inf)
                for b in range(K):
                    a = match[d, b]
                    v = hmin + w[d]
                    if a >= 0 and h[a] < v:
                        v = h[a]
                    M[d, b] = v
                    low = min(low, v)
                for b in range(K):
                    M[d, b] -= low
            best = 0
            for k in range(1, K):
                if B[k] < B[best]:
                    best = k
            if best != slot[i]:
                slot[i] = best
                changed += 1
        stable = stable + 1 if changed == 0 else 0
        if stable >= 2:
            break
    return slot, rounds


def _icm(cand: Candidates, slot: NDArray[np.int64], src: NDArray[np.int64], dst: NDArray[np.int64], w2: NDArray[np.float32],
         max_sweeps: int) -> tuple[NDArray[np.int64], int]:
    """ICM on independent sets: each sweep moves every face whose best slot lowers the energy and that beats its
    moving neighbours (larger gain, then lower index), so no two adjacent faces move together."""
    F, K = cand.view.shape
    moves = 0
    total_w = np.bincount(src, weights=w2, minlength=F)
    for _ in range(max_sweeps):
        lab = cand.view[np.arange(F), slot]
        agree = cand.view[src] == lab[dst][:, None]  # (2E, K): src's slot k matches neighbour dst's label
        nb = np.stack([np.bincount(src, weights=w2 * agree[:, k], minlength=F) for k in range(K)], 1)
        local = cand.cost.astype(np.float64) + (total_w[:, None] - nb)
        best = np.argmin(local, axis=1)
        gain = local[np.arange(F), slot] - local[np.arange(F), best]
        want = gain > 1e-6
        if not want.any():
            break
        beaten = want[dst] & want[src] & ((gain[dst] > gain[src]) | ((gain[dst] == gain[src]) & (dst < src)))
        blocked = np.zeros(F, bool)
        blocked[src[beaten]] = True
        move = want & ~blocked
        slot = np.where(move, best, slot)
        moves += int(move.sum())
    return slot, moves
