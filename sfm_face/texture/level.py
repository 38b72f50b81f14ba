"""Colour levelling across the seams of a labelled mesh (Waechter et al. 2014, sec. 4.3; Lempitsky & Ivanov 2007).

Every vertex gets one colour per label (view) of the faces around it: a **node** ``(vertex, label)``; a vertex on a
seam has several. ``f_n`` is the colour the node's view shows at the vertex.

* **Global levelling**: an additive correction ``g_n`` per node and channel minimising

      sum_(seam vertex v, labels a < b at v) (f_va + g_va - f_vb - g_vb)^2 + mu sum_(chart edges ab) (g_a - g_b)^2
      + eps sum g^2

  (equal colours on both sides of every seam, a correction that varies slowly inside a chart, ``eps`` fixes the
  free offset of charts without seams); ``mu`` = ``level_smoothness`` (Waechter et al.'s 1 / lambda = 10). The
  normal equations are one sparse symmetric system (SciPy's SuperLU), three right-hand sides.
* **Local blending** at the seams: what the levelling leaves, ``d_n = mean_(nodes of v) (f + g) - (f_n + g_n)`` at
  a seam vertex, is spread into each chart ring by ring (each new vertex takes the mean of its already reached
  neighbours) and faded linearly to 0 over ``band`` rings: both sides meet at the seam's mean colour, like
  Waechter et al.'s Poisson editing of a strip along the seam.

The correction of a texel is the barycentric interpolation of its face's three nodes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

EPSILON = 1e-4  # weight of the pull of every correction towards 0 (relative to a seam equation's weight of 1)


@dataclass(frozen=True, kw_only=True)
class Nodes:
    """The (vertex, label) pairs of a labelled mesh and how they connect."""

    vertex: NDArray[np.int64]  # (N,) vertex of each node
    label: NDArray[np.int64]  # (N,) label (view) of each node
    corner: NDArray[np.int64]  # (F, 3) node of every corner of a labelled face, -1 for unlabelled faces
    edges: NDArray[np.int64]  # (Q, 2) node pairs joined by an edge of a labelled face (unique, lower first)
    seam_pairs: NDArray[np.int64]  # (P, 2) nodes of one vertex with different labels (every pair)

    @property
    def seam(self) -> NDArray[np.bool_]:
        """(N,) nodes on a seam."""
        out = np.zeros(len(self.vertex), bool)
        out[self.seam_pairs.ravel()] = True
        return out


def make_nodes(triangles: NDArray[np.int64], labels: NDArray[np.int64], num_views: int) -> Nodes:
    """The nodes of the faces with a label (>= 0).

    Args:
        triangles: (F, 3).
        labels: (F,) view per face, negative for none.
        num_views: C (labels are < C).
    Returns:
        The nodes, sorted by vertex then label.
    """
    F = len(triangles)
    lab = np.flatnonzero(labels >= 0)
    key = triangles[lab].astype(np.int64) * (num_views + 1) + labels[lab][:, None]
    ukey, inv = np.unique(key.ravel(), return_inverse=True)
    corner = np.full((F, 3), -1, np.int64)
    corner[lab] = inv.reshape(-1, 3)
    vertex, label = ukey // (num_views + 1), ukey % (num_views + 1)
    e = np.concatenate([corner[lab][:, [0, 1]], corner[lab][:, [1, 2]], corner[lab][:, [2, 0]]])
    e = np.sort(e, axis=1)
    ek = np.unique(e[:, 0] * max(len(ukey), 1) + e[:, 1])
    e = np.stack([ek // max(len(ukey), 1), ek % max(len(ukey), 1)], 1)
    pairs = []
    N = len(vertex)
    for d in range(1, num_views):  # nodes of one vertex are consecutive (sorted keys): pair those d apart
        if d >= N:
            break
        same = vertex[d:] == vertex[:-d]
        if not same.any():
            break
        i = np.flatnonzero(same)
        pairs.append(np.stack([i, i + d], 1))
    seam_pairs = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    return Nodes(vertex=vertex, label=label, corner=corner, edges=e, seam_pairs=seam_pairs)


def global_levelling(nodes: Nodes, colours: NDArray[np.float64], *, smoothness: float) -> NDArray[np.float64]:
    """(N, 3) corrections ``g`` of the node colours ``colours`` (N, 3) (see module docstring)."""
    from scipy.sparse import coo_matrix, identity
    from scipy.sparse.linalg import splu

    N = len(nodes.vertex)
    P, Q = len(nodes.seam_pairs), len(nodes.edges)
    if N == 0 or P == 0:
        return np.zeros((N, 3))
    rows = np.repeat(np.arange(P), 2)
    A = coo_matrix((np.tile([1.0, -1.0], P), (rows, nodes.seam_pairs.ravel())), shape=(P, N)).tocsr()
    G = coo_matrix((np.tile([1.0, -1.0], Q), (np.repeat(np.arange(Q), 2), nodes.edges.ravel())), shape=(Q, N)).tocsr()
    L = (A.T @ A + smoothness * (G.T @ G) + EPSILON * identity(N)).tocsc()
    rhs = -(A.T @ (A @ colours))
    return np.asarray(splu(L).solve(np.ascontiguousarray(rhs)), np.float64)


def seam_blending(nodes: Nodes, colours: NDArray[np.float64], *, band: int) -> NDArray[np.float64]:
    """(N, 3) local corrections ``h`` that make both sides of every seam meet at their mean (see module docstring).

    Args:
        nodes: the nodes.
        colours: (N, 3) node colours after the global levelling.
        band: rings of vertices the correction fades over (0: none).
    """
    from scipy.sparse import coo_matrix

    N = len(nodes.vertex)
    out = np.zeros((N, 3))
    if band <= 0 or len(nodes.seam_pairs) == 0:
        return out
    seam = nodes.seam
    idx = np.flatnonzero(seam)
    v = nodes.vertex[idx]
    cnt = np.bincount(v, minlength=int(v.max()) + 1).astype(np.float64)
    mean = np.stack([np.bincount(v, weights=colours[idx, c], minlength=len(cnt)) for c in range(3)], 1) / np.maximum(cnt, 1)[:, None]
    delta = np.zeros((N, 3))
    delta[idx] = mean[v] - colours[idx]
    e = nodes.edges
    adj = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(N, N)).tocsr()
    reached = seam.copy()
    ring = np.where(seam, 0, band + 1)
    for r in range(1, band + 1):
        w = reached.astype(np.float64)
        n = adj @ w
        new = ~reached & (n > 0)
        if not new.any():
            break
        delta[new] = (adj @ (delta * w[:, None]))[new] / n[new][:, None]
        ring[new] = r
        reached |= new
    fade = np.clip(1.0 - ring / (band + 1.0), 0.0, 1.0)
    return delta * fade[:, None]
