"""Non-rigid refinement of a morphed template onto a scan: E = E_dis + E_spring (seed 001), one sparse solve a step.

Seed 001 (Enciso et al., section III) refines the landmark morph by minimising ``E = E_dis + E_spring``: the
distances between the scan and the prototype, plus zero-rest-length springs on the prototype's edges (Hoppe et
al., "Mesh optimization", 1993). Here, with every length divided by the scan's bounding-box diagonal:

    E(X) = sum_i rho_i                                                       template -> scan, every vertex:
             rho_i = pi (n_i . (x_i - p_i))^2 + beta |x_i - p_i|^2   if |x_i - p_i| < tau   (point to plane + point)
                   = (pi + beta) tau^2                                otherwise             (capped)
         + gamma V / S sum_k min(|x_j(k) - s_k|^2, tau^2)                  scan -> template (the seed's E_dis)
         + alpha sum_(i,j) in edges |(x_i - x_j) - (x0_i - x0_j)|^2         springs (E_spring)
         + lambda sum_l |x_l - q_l|^2                                         landmarks
         + mu sum_i (x_i - x0_i)^T T_i (x_i - x0_i)                          no sliding (T_i = I - m_i m_i^T)
         + epsilon sum_i |x_i - x0_i|^2                                       a faint anchor (epsilon = 1e-6)

with ``pi`` = ``plane``, ``beta`` = ``point``, ``gamma`` = ``coverage``, ``alpha`` = ``spring``, ``lambda`` =
``landmark``, ``mu`` = ``slide`` (:class:`NonrigidConfig`), ``V`` template vertices and ``S`` sampled scan points.
``x0`` is the rest shape (the morph; ``rest`` when given, in tracking the first instant's fit), the start of X
``start``. The sliding term weighs every vertex alike, matched or not, by ``mu`` against one vertex's distance
(``T_i`` is idempotent, so it is ``mu |T_i (x_i - x0_i)|^2``). Each step minimises the quadratic with the data
term ``sum_i w_i [pi (n_i . (x_i - p_i))^2 + beta |x_i - p_i|^2]`` in place of ``sum_i rho_i``.
``p_i`` is the scan point nearest the template vertex ``x_i`` (a KD-tree on the scan's points, ``n_i`` its
normal); ``w_i`` is 1 when it is nearer than ``tau`` and faces the same way as the template there (and, with
``tangent``, lies within it along the scan), else 0 (the solve does not pull the vertex); ``s_k`` are scan
points (a seeded sample) and ``j(k)`` the template vertex nearest each. The springs have rest length zero on the *displacement* from the morph ``x0``, not on the
positions: springs on positions pull every vertex towards its neighbours and shrink the mesh by its curvature
(a Laplacian flow); on the displacement they keep the morph's shape and only resist bending it. Neither the data
terms nor the springs resist a region sliding along the scan (a shift along the surface bends nothing), and on a
partial reconstruction, off the truth by its own error, the fit slid 1.3-1.6% of the diagonal away from where the
landmark morph had put the vertices (scripts/bench_fit.py); the sliding term charges the displacement's part along the
rest shape's surface (``m_i`` its unit normal at vertex i), so the fit moves a vertex across the surface freely and
along it only against ``mu``. The data term charges every vertex its truncated distance; the normal and rim tests only
choose which vertices the solve pulls (a vertex flipping between matched and not at a rim would make E jump).

With ``rotations`` (tracking a face whose parts turn) the springs are as rigid as possible (Sorkine & Alexa 2007):
``alpha sum_(i,j) |(x_i - x_j) - (R_i + R_j) / 2 (x0_i - x0_j)|^2``, ``R_i`` the rotation that best carries vertex i's rest
edges onto its current ones (the polar part of their covariance, one batched SVD per step, fixed during the solve: the
local step), so a part that turns bends no spring; without it ``R_i = I``. ``slide_weights`` (tracking) scale ``mu`` per
vertex. ``photo`` (tracking, :mod:`sfm_face.fit.photo`) adds a term linearised at every step's vertices (its Gauss-Newton
Hessian and gradient join the quadratic, its energy joins E).

Each step fixes the correspondences and solves the quadratic in X exactly: a (3V, 3V) sparse symmetric positive
definite system (SuperLU, scipy.sparse). With ``plane = 0`` every step lowers E (the closest points minimise each
term for fixed X, the solve for fixed correspondences; the truncation at ``tau`` keeps it so, as long as the normal and rim
tests exclude no vertex within ``tau``: an excluded vertex is not pulled, and its distance may grow); the plane term
converges faster along the surface normal and lowers E in practice. The loop stops when E's relative change is
below ``tolerance``, when ``patience`` steps in a row did not lower it, or after ``iterations`` steps; the
vertices of the lowest E are returned. Deterministic: no threads, one seeded sample.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sfm_face.config import check_value
from sfm_face.errors import InputError
from sfm_face.geometry.mesh import vertex_normals

logger = logging.getLogger(__name__)

_ANCHOR = 1e-6  # weight of every vertex's pull to its morphed position (against 1 for a matched vertex)


@dataclass(frozen=True, kw_only=True)
class NonrigidConfig:
    """Weights and stopping rule of :func:`refine` (lengths are shares of the scan's diagonal)."""

    iterations: int = 40  # most steps (`--iterations`); the sample head and Spot stop after 10-25 on the tolerance
    tolerance: float = 1e-4  # stop when E changes by less than this share of itself in one step
    patience: int = 3  # or when this many steps in a row did not lower the lowest E by that share (a partial scan's
    # rim: vertices flip between matched and not, E wobbles by ~0.5% and never settles); the lowest-E vertices are kept
    spring: float = 0.3  # alpha: the springs' weight per edge against one vertex's distance (scripts/bench_fit.py: 2 keeps
    # the morph's shape where a reconstruction differs from the template, 0.8% accuracy90 on the demo's mesh; 0.3 gives
    # 0.4% there and p90 vertex errors of 0.4-0.8% against truth; lower follows the scan's noise)
    plane: float = 1.0  # weight of the point-to-plane distance (0: point to point only, E then provably decreases)
    point: float = 0.1  # beta: weight of the point-to-point distance (keeps a vertex from sliding off along a flat scan)
    coverage: float = 0.5  # gamma: weight of the scan -> template distance, the seed's E_dis, per template vertex
    landmark: float = 10.0  # lambda: weight of a landmark's distance to its scan point, against one vertex's
    reject: float = 0.05  # tau: a correspondence further than this is dropped (its term the constant tau^2)
    min_cos: float = 0.0  # a template vertex whose normal makes a cosine below this with its scan point's normal is
    # not matched (the other side of an ear)
    tangent: float = 0.0  # a template vertex further than this from its scan point along the scan's surface is not matched
    # (its nearest point lies on the rim of a partial scan, a cloud seen from one side); 0: no such test (the fit: a trimmed
    # mesh's rim is handled by `covered_vertices`)
    slide: float = 10.0  # mu: weight of each vertex's displacement from the rest shape *along* the rest shape's surface
    # (the tangential part, against one vertex's distance; 0: none, the fit before it). The data terms leave a vertex free
    # to slide along the scan and the springs only resist a bend: on the demo's and Spot's reconstructions 0 gives p90
    # vertex errors of 1.3-1.7%, 10 gives 0.3-0.55% (scripts/bench_fit.py, seeds 0-2; the demo's seed 0: 1 gives 0.74%, 30
    # 0.34% as 10); the normal part stays free
    rotations: bool = False  # the springs rest on the rest shape's edges turned by each vertex's best rotation (as rigid as
    # possible, Sorkine & Alexa 2007): a part that turns (a jaw, an ear) bends nothing; False: on the edges as they are
    samples: int = 20000  # scan points in the scan -> template term (a seeded subsample)
    seed: int = 0  # seed of that subsample

    def __post_init__(self) -> None:
        check_value(self, "iterations", lo=0, hi=10000, integer=True, flag="--iterations", why="refinement steps")
        check_value(self, "tolerance", lo=0.0, hi=1.0, why="relative change of the energy")
        check_value(self, "patience", lo=1, integer=True, why="steps without a lower energy")
        for name in ("spring", "plane", "point", "coverage", "landmark", "slide"):
            check_value(self, name, lo=0.0, hi=1e6, why="a weight")
        check_value(self, "reject", lo=1e-6, hi=10.0, why="share of the scan's diagonal")
        check_value(self, "min_cos", lo=-1.0, hi=1.0, why="a cosine")
        check_value(self, "tangent", lo=0.0, hi=10.0, why="share of the scan's diagonal (0: off)")
        check_value(self, "samples", lo=1, integer=True, why="scan points")
        if self.spring <= 0 and self.point <= 0 and self.coverage <= 0:
            raise InputError("NonrigidConfig: spring, point and coverage are all 0; the system is singular, give spring > 0")


@dataclass(frozen=True, kw_only=True)
class Refined:
    """What :func:`refine` gives back."""

    vertices: NDArray[np.float64]  # (V, 3) the refined template at the lowest E, in the scan's frame and unit
    energies: list[float]  # E before the first step, then after each (in diagonal units)
    iterations: int  # steps taken
    converged: bool  # stopped on the tolerance (not on the step limit)
    matched: NDArray[np.bool_]  # (V,) the vertices matched to the scan at the lowest E (the scan covers them)


def edges_of(triangles: NDArray[np.int64]) -> NDArray[np.int64]:
    """(E, 2) unique undirected edges (i < j) of (F, 3) triangles."""
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def laplacian(edges: NDArray[np.int64], n: int) -> sp.csr_matrix:
    """(V, V) graph Laplacian D - A of the edges: x^T L x = sum over edges |x_i - x_j|^2."""
    i, j = edges[:, 0], edges[:, 1]
    A = sp.coo_matrix((np.ones(len(edges)), (i, j)), shape=(n, n))
    A = A + A.T
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()


class _Problem:
    """The fixed parts of E: the scan's trees, the springs, the landmarks (all in diagonal units)."""

    def __init__(self, x0: NDArray[np.float64], triangles: NDArray[np.int64], scan_points: NDArray[np.float64],
                 scan_normals: NDArray[np.float64], landmark_index: NDArray[np.int64], landmark_points: NDArray[np.float64],
                 config: NonrigidConfig, slide_weights: NDArray[np.float64] | None = None,
                 photo: Callable[[NDArray[np.float64]], tuple[sp.csr_matrix, NDArray[np.float64], float]] | None = None) -> None:
        self.cfg = config
        self.photo = photo  # in these (diagonal) units: x -> (H, g, e), see refine
        self.photo_lin: tuple[NDArray[np.float64], sp.csr_matrix, NDArray[np.float64], float] | None = None  # at the last correspond
        self.triangles = triangles
        self.n = len(x0)
        self.x0 = x0
        self.scan = scan_points
        self.scan_normals = scan_normals
        self.tree = cKDTree(scan_points)
        rng = np.random.default_rng(config.seed)
        take = rng.choice(len(scan_points), size=min(config.samples, len(scan_points)), replace=False)
        self.samples = scan_points[np.sort(take)]
        self.lm_index = landmark_index
        self.lm_points = landmark_points
        self.edges = edges_of(triangles)
        self.L = laplacian(self.edges, self.n)
        self.spring_rhs = self.L @ x0  # (V, 3): the springs' rest displacements
        self.rot: NDArray[np.float64] | None = None  # (V, 3, 3) each vertex's rotation of its rest edges (``rotations``)
        m = vertex_normals(x0, triangles)
        self.tangential = np.eye(3)[None] - m[:, :, None] * m[:, None, :]  # (V, 3, 3): projector on the rest shape's tangent plane
        if slide_weights is not None:  # per vertex: mu_i = mu w_i (the tangential term's Hessian block stays PSD for w_i >= 0)
            self.tangential = self.tangential * np.asarray(slide_weights, np.float64)[:, None, None]
        self.tau2 = config.reject**2
        self.cov_scale = config.coverage * self.n / len(self.samples)

    def correspond(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                                          NDArray[np.int64], NDArray[np.bool_]]:
        """Closest points: (V, 3) p, (V, 3) n, (V,) w; (S,) j(k) and (S,) which samples are within tau."""
        d, idx = self.tree.query(x)
        p, nrm = self.scan[idx], self.scan_normals[idx]
        tn = vertex_normals(x, self.triangles)
        ok = (d**2 < self.tau2) & (np.einsum("ij,ij->i", tn, nrm) >= self.cfg.min_cos)
        if self.cfg.tangent > 0:
            r = x - p
            along = r - np.einsum("ij,ij->i", r, nrm)[:, None] * nrm
            ok &= np.einsum("ij,ij->i", along, along) < self.cfg.tangent**2
        w = ok.astype(np.float64)
        if self.cfg.rotations:
            self.rot = self._rotations(x)
        if self.photo is not None:
            H, g, e = self.photo(x)
            self.photo_lin = (x.copy(), H, g, e)
        dk, jk = cKDTree(x).query(self.samples)
        return p, nrm, w, jk.astype(np.int64), dk**2 < self.tau2

    def _rotations(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(V, 3, 3) the rotation R_i minimising sum_j |(x_i - x_j) - R_i (x0_i - x0_j)|^2 over i's edges (the ARAP
        local step: the polar part of the edges' covariance, one batched SVD, reflections turned back)."""
        i, j = self.edges[:, 0], self.edges[:, 1]
        e0, e = self.x0[i] - self.x0[j], x[i] - x[j]
        cov = np.zeros((self.n, 3, 3))
        outer = e0[:, :, None] * e[:, None, :]
        np.add.at(cov, i, outer)
        np.add.at(cov, j, outer)
        U, _, Vt = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(np.einsum("vji,vkj->vik", Vt, U)))
        d[d == 0] = 1.0
        Vt[:, 2, :] *= d[:, None]
        return np.einsum("vji,vkj->vik", Vt, U)  # V U^T

    def _rest_edges(self) -> NDArray[np.float64]:
        """(E, 3) the springs' rest edge vectors: x0_i - x0_j, turned by the mean of the ends' rotations (``rotations``)."""
        i, j = self.edges[:, 0], self.edges[:, 1]
        e0 = self.x0[i] - self.x0[j]
        if self.rot is None:
            return e0
        return 0.5 * np.einsum("eab,eb->ea", self.rot[i] + self.rot[j], e0)

    def energy(self, x: NDArray[np.float64], p: NDArray[np.float64], nrm: NDArray[np.float64], w: NDArray[np.float64],
               jk: NDArray[np.int64], near: NDArray[np.bool_]) -> float:
        c = self.cfg
        r = x - p
        rn = np.einsum("ij,ij->i", r, nrm)
        # every vertex pays its truncated distance: the normal and rim tests only choose which vertices the solve pulls,
        # so a vertex flipping between matched and not near a partial scan's rim does not make E jump by tau^2
        d2 = np.einsum("ij,ij->i", r, r)
        data = np.sum(np.where(d2 < self.tau2, c.plane * rn**2 + c.point * d2, (c.plane + c.point) * self.tau2))
        rk = np.einsum("ij,ij->i", x[jk] - self.samples, x[jk] - self.samples)
        cover = self.cov_scale * np.sum(np.where(near, rk, self.tau2))
        disp = x - self.x0
        if self.rot is None:
            spring = c.spring * float(np.einsum("ij,ij->", disp, self.L @ disp))
        else:
            r_e = x[self.edges[:, 0]] - x[self.edges[:, 1]] - self._rest_edges()
            spring = c.spring * float(np.einsum("ij,ij->", r_e, r_e))
        lm = c.landmark * float(np.sum((x[self.lm_index] - self.lm_points) ** 2))
        slide = c.slide * float(np.einsum("vi,vij,vj->", disp, self.tangential, disp)) if c.slide > 0 else 0.0
        photo = self.photo_lin[3] if self.photo_lin is not None else 0.0
        return float(data + cover + spring + lm + slide + photo + _ANCHOR * np.sum(disp**2))

    def solve(self, p: NDArray[np.float64], nrm: NDArray[np.float64], w: NDArray[np.float64], jk: NDArray[np.int64],
              near: NDArray[np.bool_]) -> NDArray[np.float64]:
        """The X minimising E for these correspondences: (3V, 3V) sparse SPD system, one SuperLU solve."""
        c, n = self.cfg, self.n
        diag = c.point * w
        rhs = (c.point * w)[:, None] * p
        nnT = (c.plane * w)[:, None, None] * nrm[:, :, None] * nrm[:, None, :]  # (V, 3, 3)
        rhs += np.einsum("vab,vb->va", nnT, p)
        if c.slide > 0:  # mu |T_i (x_i - x0_i)|^2: T_i symmetric and idempotent, so its Hessian block is mu T_i
            nnT = nnT + c.slide * self.tangential
            rhs += c.slide * np.einsum("vab,vb->va", self.tangential, self.x0)
        cnt = np.bincount(jk[near], minlength=n).astype(np.float64)
        acc = np.zeros((n, 3))
        np.add.at(acc, jk[near], self.samples[near])
        diag = diag + self.cov_scale * cnt
        rhs += self.cov_scale * acc
        lm_diag = np.bincount(self.lm_index, minlength=n).astype(np.float64) * c.landmark
        diag = diag + lm_diag
        np.add.at(rhs, self.lm_index, c.landmark * self.lm_points)
        if self.rot is None:
            rhs += c.spring * self.spring_rhs
        else:  # d/dx of sum_e |x_i - x_j - r_e|^2 = 2 (L x - sum_e r_e (e_i - e_j))
            r_e = self._rest_edges()
            b = np.zeros((n, 3))
            np.add.at(b, self.edges[:, 0], r_e)
            np.add.at(b, self.edges[:, 1], -r_e)
            rhs += c.spring * b
        I3 = sp.identity(3, format="csr")
        H = sp.kron(c.spring * self.L + sp.diags(diag), I3, format="csr")
        rows = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
        cols = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
        H = H + sp.csr_matrix((nnT.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, 3 * n))
        if self.photo_lin is not None:  # E_photo(xk + d) ~ e + 2 g.d + d.Hp.d: adds Hp, and Hp xk - g to the right side
            xk, Hp, g, _ = self.photo_lin
            H = H + Hp
            rhs += (Hp @ xk.ravel() - g).reshape(n, 3)
        # a faint pull to the morph: a vertex of no face (no spring, no match) stays where the morph put it
        H = H + _ANCHOR * sp.identity(3 * n)
        rhs += _ANCHOR * self.x0
        return np.asarray(spla.spsolve(H.tocsc(), rhs.ravel()), np.float64).reshape(n, 3)


def refine(start: NDArray[np.float64], triangles: NDArray[np.int64], scan_points: NDArray[np.float64], scan_normals: NDArray[np.float64],
           landmark_index: NDArray[np.int64], landmark_points: NDArray[np.float64], config: NonrigidConfig,
           *, diagonal: float | None = None, rest: NDArray[np.float64] | None = None,
           slide_weights: NDArray[np.float64] | None = None,
           photo: Callable[[NDArray[np.float64]], tuple[sp.csr_matrix, NDArray[np.float64], float]] | None = None) -> Refined:
    """Refine the morphed template ``start`` onto the scan (see the module docstring).

    Args:
        start: (V, 3) the morphed template (x0; the springs' rest shape), in the scan's frame.
        triangles: (F, 3) the template's triangles.
        scan_points: (S, 3) points of the scan surface (its vertices).
        scan_normals: (S, 3) their unit normals (outward).
        landmark_index: (L,) template vertices with a scan landmark.
        landmark_points: (L, 3) those landmarks on the scan.
        config: weights and stopping rule.
        diagonal: the length every distance is divided by; None: the scan's bounding-box diagonal.
        rest: (V, 3) the springs' rest shape when it is not ``start`` (tracking: the first instant's fit, started from
            the previous instant's); None: ``start``.
        slide_weights: (V,) >= 0, each vertex's share of the sliding term's weight ``mu`` (tracking: slide only where the
            rest shape does not already lie on the scan); None: 1 everywhere.
        photo: a term linearised at the vertices, ``photo(x)`` -> ((3V, 3V) sparse H, (3V,) g, energy e) with
            ``E(x + d) ~ e + 2 g.d + d.H.d``, in the scan's frame and unit (:class:`sfm_face.fit.photo.PhotoTerm`); None: none.
    Returns:
        The refined vertices and the energy of every step.
    Raises:
        InputError: arrays of the wrong shapes.
    """
    x0 = np.asarray(start, np.float64)
    scan = np.asarray(scan_points, np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3 or scan.ndim != 2 or scan.shape[1] != 3 or np.shape(scan_normals) != scan.shape:
        raise InputError(f"refine: (V, 3) start, (S, 3) scan points and normals expected, got {x0.shape}, {scan.shape}, {np.shape(scan_normals)}")
    lm_i = np.asarray(landmark_index, np.int64).reshape(-1)
    lm_p = np.asarray(landmark_points, np.float64).reshape(-1, 3)
    if len(lm_i) != len(lm_p):
        raise InputError(f"refine: {len(lm_i)} landmark indices but {len(lm_p)} landmark points")
    diag = float(diagonal) if diagonal is not None else float(np.linalg.norm(scan.max(axis=0) - scan.min(axis=0)))
    origin = scan.mean(axis=0)

    def norm(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return (a - origin) / diag

    x_rest = x0 if rest is None else np.asarray(rest, np.float64)
    if x_rest.shape != x0.shape:
        raise InputError(f"refine: rest shape {x_rest.shape} but start {x0.shape}; give one (V, 3) array for both")
    if slide_weights is not None and (np.shape(slide_weights) != (len(x0),) or np.any(np.asarray(slide_weights) < 0)):
        raise InputError(f"refine: slide_weights must be ({len(x0)},) and >= 0, got shape {np.shape(slide_weights)}")
    photo_n = None
    if photo is not None:  # the term in the solve's units: x = diag x_n + origin, so H_n = diag^2 H, g_n = diag g

        def photo_n(xn: NDArray[np.float64]) -> tuple[sp.csr_matrix, NDArray[np.float64], float]:
            H, g, e = photo(xn * diag + origin)
            return H * diag**2, g * diag, e

    prob = _Problem(norm(x_rest), np.asarray(triangles, np.int64), norm(scan), np.asarray(scan_normals, np.float64), lm_i, norm(lm_p), config,
                    slide_weights, photo_n)
    x = norm(x0)
    corr = prob.correspond(x)
    energies = [prob.energy(x, *corr)]
    best_x, best_e, best_w, stale = x, energies[0], corr[2], 0
    converged = False
    steps = 0
    for steps in range(1, config.iterations + 1):  # noqa: B007 (steps is read after the loop)
        x = prob.solve(*corr)
        corr = prob.correspond(x)
        energies.append(prob.energy(x, *corr))
        change = abs(energies[-2] - energies[-1]) / max(energies[-2], 1e-300)
        if energies[-1] < best_e:
            stale = 0 if energies[-1] < best_e * (1 - config.tolerance) else stale + 1
            best_x, best_e, best_w = x, energies[-1], corr[2]
        else:
            stale += 1
        # settled: E changes by less than the tolerance, or flips between matchings without getting lower
        if change < config.tolerance or stale >= config.patience:
            converged = True
            break
    else:
        steps = config.iterations
    logger.debug("refine: %d steps, E %.6g -> %.6g (lowest %.6g)", steps, energies[0], energies[-1], best_e)
    return Refined(vertices=best_x * diag + origin, energies=energies, iterations=steps, converged=converged, matched=best_w > 0)
