"""Photometric tracking (issue 20, part 2): the fit's surface keeps its texture from instant to instant, in every phone.

Nearest-point matching onto each instant's cloud sees only the motion *across* the surface; a jaw that opens moves
the skin *along* it too (docs/fit.md). The pictures see that motion: the texture moves. Each face of the template
carries ``n^2`` sample points at fixed barycentric coordinates (the centroids of its ``n x n`` sub-triangles), so a
sample moves, turns and stretches with the mesh, ``p_s(X) = sum_j b_sj x_j``. At the reference instant (the rest fit
on the instant whose cloud it lies on best, :func:`reference_colours`) each sample's grey level is the mean over the
phones that see it (facing the phone, not hidden by the fit: a ray cast onto its triangles). At another instant the
term

    E_photo(X) = w / n^2 sum_(s, v) rho(I_v(pi_v(p_s(X))) - c_s)

sums, over the samples and the phones ``v`` that see them there, a Huber penalty ``rho`` of the difference between the
image's grey level at the sample's projection and the sample's reference (multi-view, unlike one phone's optical flow;
the sliding along the surface changes the grey level the phones see). :class:`PhotoTerm` linearises it at the
current vertices (Gauss-Newton: the image gradient times the projection's Jacobian, vectorised over samples and phones;
the Huber penalty as iteratively reweighted least squares), giving the sparse (3V, 3V) Hessian, the (3V,) gradient and
the energy that :func:`sfm_face.fit.nonrigid.refine` adds to its quadratic every step, beside the cloud, the springs
and the sliding term. Coarse to fine: the images are a Gaussian pyramid (``cv2.pyrDown``), the term's ``level``
picks one (the coarse refinement a blurred one, whose gradients reach further; the fine one a sharper one).

The shading: the light stays in the world while the head turns, so a point's grey level changes with its normal; with
``normalise_px`` > 0 every image is divided by its own Gaussian blur at that width (a ratio image: the slowly varying
shading cancels, the texture stays), before the pyramid.

Pixels follow COLMAP's convention (the centre of the top-left pixel at (0.5, 0.5)); images are sampled bilinearly
(``cv2.remap``). Deterministic: no randomness, no threads of ours.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from sfm_face.config import check_value
from sfm_face.geometry.mesh import raycasting_scene, rays_to

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class PhotoConfig:
    """The photometric term of the tracking (:class:`PhotoTerm`); intensities are grey levels in [0, 1]."""

    weight: float = 0.3  # w: the term's weight per face against one vertex's cloud distance (in diagonal units); 0: off.
    # scripts/bench_fit.py --track-videos, seed 0 (tuned on; worst instant / mean p90): 0.3 1.30 / 1.04%, 0.5 1.31 / 1.06%; with
    # the fine refinement on level 1: 0.1 1.53 / 1.10%, 0.3 1.43 / 1.11%, 1 1.50 / 1.22%, 10 2.54 / 1.97%; off 2.07 / 1.33%
    coarse_weight: float | None = None  # the coarse refinement's weight (None: ``weight``)
    samples: int = 3  # n: n^2 samples per face, the centroids of its n x n sub-triangles
    coarse_level: int = 2  # the pyramid level of the coarse refinement (0: the images as they are, 1: half size, ...; seed 0:
    # 1 gives 1.33 / 1.05%, 2 1.30 / 1.04%)
    fine_level: int = 0  # the pyramid level of the fine refinement (seed 0: 1 gives 1.43 / 1.11%, 0 1.30 / 1.04%)
    huber: float = 0.05  # the Huber penalty's corner (grey levels): larger differences (a hidden sample, a highlight) weigh less
    # (seed 0: 0.1 gives 1.33 / 1.07%)
    min_cos: float = 0.3  # a phone sees a sample whose face's normal makes at least this cosine with the way to it
    normalise_px: float = 0.0  # divide every image by its Gaussian blur of this sigma (pixels at full size; 0: no): the shading
    # (seed 0, weight 1, level 1: 8 px gives 1.52 / 1.31% against 1.61 / 1.24%: the instants near rest lose, so off)
    settle: bool = True  # the reference colours are taken on the rest fit refined onto the reference instant's cloud first (the
    # tracking without this term: it lies nearer the truth there than the fit of the mesh of every instant); False: the fit as it
    # is (seed 0: 1.36 / 1.04% against 1.30 / 1.04%)
    reference: str = "rest"  # the reference colours: "rest" (the rest fit at the instant it lies on best) or "previous"
    # (each instant against the previous instant's fit)

    def __post_init__(self) -> None:
        check_value(self, "weight", lo=0.0, hi=1e9, why="a weight (0: off)")
        if self.coarse_weight is not None:
            check_value(self, "coarse_weight", lo=0.0, hi=1e9, why="a weight (0: off)")
        check_value(self, "samples", lo=1, hi=10, integer=True, why="samples per face side")
        check_value(self, "coarse_level", lo=0, hi=5, integer=True, why="a pyramid level")
        check_value(self, "fine_level", lo=0, hi=5, integer=True, why="a pyramid level")
        check_value(self, "huber", lo=1e-6, hi=1.0, why="grey levels")
        check_value(self, "min_cos", lo=-1.0, hi=1.0, why="a cosine")
        check_value(self, "normalise_px", lo=0.0, hi=1000.0, why="pixels (0: off)")
        if self.reference not in ("rest", "previous"):
            from sfm_face.errors import ConfigError

            raise ConfigError(f"PhotoConfig.reference {self.reference!r} is not a reference; give 'rest' or 'previous'")


@dataclass(frozen=True, kw_only=True)
class View:
    """One phone at one instant: its grey image's pyramid and its projection from the tracking's frame."""

    pyramid: list[NDArray[np.float32]]  # level k: (H / 2^k, W / 2^k, 3) grey levels in [0, 1] and their x and y Sobel
    # derivatives (per pixel of that level), one 3-channel image so that one remap samples all three
    K: NDArray[np.float64]  # (3, 3) pinhole intrinsics, COLMAP's pixels
    cam_from_world: NDArray[np.float64]  # (3, 4) the tracking frame's point -> the camera's (a similarity's rows: any scale)

    @property
    def centre(self) -> NDArray[np.float64]:
        """(3,) the camera centre in the tracking frame."""
        M = self.cam_from_world
        return np.asarray(-np.linalg.solve(M[:, :3], M[:, 3]), np.float64)


def make_view(image: NDArray[np.generic], K: NDArray[np.float64], cam_from_world: NDArray[np.float64], *, levels: int = 3,
              normalise_px: float = 0.0) -> View:
    """A :class:`View` from a grey or RGB image (uint8 or float in [0, 1]): grey, optionally shading-normalised, its pyramid."""
    im = np.asarray(image)
    if im.ndim == 3:
        im = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.dtype == np.uint8 else im.mean(axis=2)
    g = im.astype(np.float32) / (255.0 if im.dtype == np.uint8 else 1.0)
    if normalise_px > 0:
        g = g / np.maximum(cv2.GaussianBlur(g, (0, 0), normalise_px), 0.02) * 0.5
    pyr = [g]
    for _ in range(levels - 1):
        pyr.append(cv2.pyrDown(pyr[-1]))
    stacks = [cv2.merge([p, cv2.Sobel(p, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8), cv2.Sobel(p, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)]) for p in pyr]
    return View(pyramid=stacks, K=np.asarray(K, np.float64), cam_from_world=np.asarray(cam_from_world, np.float64))


def barycentric_samples(n: int) -> NDArray[np.float64]:
    """(n^2, 3) barycentric coordinates of the centroids of a triangle's n x n sub-triangles."""
    out = []
    for i in range(n):
        for j in range(n - i):
            out.append(((i + 1 / 3), (j + 1 / 3), n - i - j - 2 / 3))  # the upright sub-triangle's centroid
            if i + j < n - 1:
                out.append(((i + 2 / 3), (j + 2 / 3), n - i - j - 4 / 3))  # the inverted one's
    return np.asarray(out, np.float64) / n


def _sample(stack: NDArray[np.float32], uv: NDArray[np.float64], level: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Grey level, (N, 2) gradient per full-size pixel and inside-ness at COLMAP pixels ``uv`` (N, 2) on pyramid ``level``
    (``stack``: the view's (h, w, 3) grey level and derivatives there)."""
    s = 2.0**level
    m = (uv / s - 0.5).astype(np.float32)
    h, w = stack.shape[:2]
    inside = (m[:, 0] >= 1) & (m[:, 1] >= 1) & (m[:, 0] <= w - 2) & (m[:, 1] <= h - 2)
    out = cv2.remap(stack, m[:, 0].reshape(-1, 1), m[:, 1].reshape(-1, 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = out.reshape(-1, 3).astype(np.float64)
    return out[:, 0], out[:, 1:] / s, inside


def _visible(points: NDArray[np.float64], normals: NDArray[np.float64], scene: Any, centre: NDArray[np.float64],
             min_cos: float) -> NDArray[np.bool_]:
    """(N,) points a camera at ``centre`` sees: facing it and not hidden by the mesh (``scene``: its
    :func:`sfm_face.geometry.mesh.raycasting_scene`)."""
    dist, dirs, t = rays_to(scene, centre, points)
    facing = np.einsum("ij,ij->i", normals, -dirs) >= min_cos
    return facing & (t >= dist * (1 - 2e-3))


def _face_normals(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> NDArray[np.float64]:
    fn = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]], vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    return fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)


def _project(view: View, pts: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """(N, 2) COLMAP pixels, (N, 2, 3) their Jacobian by the point, (N,) in front of the camera."""
    M = view.cam_from_world
    X = pts @ M[:, :3].T + M[:, 3]
    z = X[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    fx, fy, cx, cy, sk = view.K[0, 0], view.K[1, 1], view.K[0, 2], view.K[1, 2], view.K[0, 1]
    uv = np.stack([fx * X[:, 0] / zs + sk * X[:, 1] / zs + cx, fy * X[:, 1] / zs + cy], axis=1)
    A = M[:, :3]  # d uv / d pts = d uv / d X . A, the first factor written out per row
    du = (fx * A[0] + sk * A[1])[None] / zs[:, None] - ((fx * X[:, 0] + sk * X[:, 1]) / zs**2)[:, None] * A[2][None]
    dv = (fy * A[1])[None] / zs[:, None] - (fy * X[:, 1] / zs**2)[:, None] * A[2][None]
    return uv, np.stack([du, dv], axis=1), front


def reference_colours(views: Sequence[View], vertices: NDArray[np.float64], triangles: NDArray[np.int64], config: PhotoConfig,
                      level: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Each face sample's grey level on the mesh ``vertices`` seen by ``views`` (one instant): the mean over the phones
    that see it (module docstring).

    Returns:
        (F, n^2) grey levels, (F, n^2) whether any phone sees the sample.
    """
    tri = np.asarray(triangles, np.int64)
    bary = barycentric_samples(config.samples)
    pts = np.einsum("sj,fjk->fsk", bary, vertices[tri]).reshape(-1, 3)
    nrm = np.repeat(_face_normals(vertices, tri), len(bary), axis=0)
    total, count = np.zeros(len(pts)), np.zeros(len(pts))
    scene = raycasting_scene(vertices, tri)  # one scene, every view's rays
    for view in views:
        uv, _, front = _project(view, pts)
        vis = _visible(pts, nrm, scene, view.centre, config.min_cos) & front
        val, _, inside = _sample(view.pyramid[level], uv, level)
        ok = vis & inside
        total[ok] += val[ok]
        count[ok] += 1
    seen = count > 0
    return (np.where(seen, total / np.maximum(count, 1), 0.0)).reshape(len(tri), -1), seen.reshape(len(tri), -1)


class PhotoTerm:
    """``E_photo`` of one instant on one pyramid level, linearised at given vertices (module docstring).

    ``term(x)`` -> ((3V, 3V) sparse Hessian H, (3V,) gradient g, energy e) with ``E_photo(x + d) ~ e + 2 g.d + d.H.d``
    (the Huber weights and the phones that see each sample taken at ``x``), lengths in the tracking frame's unit.
    """

    def __init__(self, views: Sequence[View], triangles: NDArray[np.int64], colours: NDArray[np.float64], seen: NDArray[np.bool_],
                 config: PhotoConfig, level: int, weight: float) -> None:
        self.views = list(views)
        self.tri = np.asarray(triangles, np.int64)
        self.ref = np.asarray(colours, np.float64).ravel()
        self.ref_ok = np.asarray(seen, bool).ravel()
        self.cfg = config
        self.level = level
        self.bary = barycentric_samples(config.samples)
        self.weight = weight / len(self.bary)
        self.figures: dict[str, float] = {}
        self.seen: list[NDArray[np.bool_]] | None = None  # per view, which samples it sees: taken at the first call's vertices
        bb = self.bary[:, :, None] * self.bary[:, None, :]  # (S, 3, 3): b_sj b_sk
        self._bb = bb.reshape(len(self.bary), 9)

    def __call__(self, x: NDArray[np.float64]) -> tuple[sp.csr_matrix, NDArray[np.float64], float]:
        tri, bary, n = self.tri, self.bary, len(x)
        F, S = len(tri), len(bary)
        pts = np.einsum("sj,fjk->fsk", bary, x[tri]).reshape(-1, 3)
        nrm = np.repeat(_face_normals(x, tri), S, axis=0)
        A = np.zeros((F * S, 3, 3))  # per sample: sum over phones of w a a^T (a: d residual / d point)
        b = np.zeros((F * S, 3))  # sum over phones of w r a
        energy = 0.0
        used = 0
        if self.seen is None:  # the phones that see each sample, fixed for this term (the refinement's start)
            scene = raycasting_scene(x, tri)
            self.seen = [_visible(pts, nrm, scene, view.centre, self.cfg.min_cos) & self.ref_ok for view in self.views]
        for view, seen in zip(self.views, self.seen, strict=True):
            uv, J, front = _project(view, pts)
            vis = seen & front
            val, grad, inside = _sample(view.pyramid[self.level], uv, self.level)
            ok = vis & inside
            r = np.where(ok, val - self.ref, 0.0)
            a = np.einsum("ni,nij->nj", grad, J)  # (N, 3)
            ar = np.abs(r)
            w = np.where(ok, np.where(ar <= self.cfg.huber, 1.0, self.cfg.huber / np.maximum(ar, 1e-12)), 0.0)  # Huber's IRLS weight
            rho = np.where(ar <= self.cfg.huber, r**2, 2 * self.cfg.huber * ar - self.cfg.huber**2)
            energy += float(np.sum(np.where(ok, rho, 0.0)))
            A += w[:, None, None] * a[:, :, None] * a[:, None, :]
            b += (w * r)[:, None] * a
            used += int(ok.sum())
        A = A.reshape(F, S, 3, 3)
        b = b.reshape(F, S, 3)
        # the sample p = sum_j b_j x_j: d p / d x_j = b_j I; per face the (3 x 3 vertices) blocks sum_s b_sj b_sk A_s
        Hf = np.matmul(self._bb.T[None], A.reshape(F, S, 9)).reshape(F, 3, 3, 3, 3).transpose(0, 1, 3, 2, 4) * self.weight  # (F, j, a, k, b)
        gf = np.einsum("sj,fsa->fja", bary, b) * self.weight  # (F, 3, 3)
        rows = (3 * tri[:, :, None, None, None] + np.arange(3)[None, None, :, None, None]) + np.zeros((1, 1, 1, 3, 3), np.int64)
        cols = (3 * tri[:, None, None, :, None] + np.arange(3)[None, None, None, None, :]) + np.zeros((1, 3, 3, 1, 1), np.int64)
        H = sp.csr_matrix((Hf.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, 3 * n))
        g = np.zeros((n, 3))
        for j in range(3):  # the face's three corners (not a per-vertex loop)
            np.add.at(g, tri[:, j], gf[:, j])
        self.figures = {"samples": used, "energy": energy * self.weight}
        return H, g.ravel(), energy * self.weight


__all__ = ["PhotoConfig", "PhotoTerm", "View", "barycentric_samples", "make_view", "reference_colours"]
