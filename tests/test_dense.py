"""Dense stage (PMVS-style patches): exact answers on an analytic plane, accuracy on a synthetic head, bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfm_face.dense import DenseConfig, run
from sfm_face.dense.photo import Cameras, ncc_matrix, optimise
from sfm_face.dense.ply import read_points_ply, write_points_ply
from sfm_face.dense.views import View
from sfm_face.errors import ConfigError, InputError, ReconstructionError
from sfm_face.geometry.camera import Camera
from sfm_face.workspace import Workspace

W, H, F = 160, 120, 150.0
PLANE_POINT = np.array([0.0, 0.0, 4.0])
PLANE_NORMAL = np.array([0.25, -0.15, -1.0]) / np.linalg.norm([0.25, -0.15, -1.0])  # faces the cameras at z < 4


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def texture(a: np.ndarray, b: np.ndarray, freq: float = 1.0) -> np.ndarray:
    """A smooth, aperiodic grey texture on plane coordinates (a, b), values in [30, 225]; ``freq`` scales its frequencies."""
    a, b = a * freq, b * freq
    v = np.sin(28.1 * a + 1.3) + np.sin(21.3 * b + 0.4) + 0.7 * np.sin(16.1 * a + 25.3 * b) + 0.6 * np.cos(38.7 * a - 12.1 * b)
    return 127.5 + 29 * v


def plane_view(C: np.ndarray, name: str, freq: float = 1.0, supersample: int = 1) -> View:
    """A pinhole view from C (looking at PLANE_POINT) of the textured plane, rendered analytically (ray-plane intersection
    per pixel; with ``supersample`` s, the mean of s x s rays per pixel, as a sensor integrates over its pixels)."""
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    e1 = np.cross(PLANE_NORMAL, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(PLANE_NORMAL, e1)
    R, t = look_at(C, PLANE_POINT)
    img = np.zeros((H, W), np.float32)
    for sy in range(supersample):
        for sx in range(supersample):
            u, v = np.meshgrid(np.arange(W) + (sx + 0.5) / supersample, np.arange(H) + (sy + 0.5) / supersample)
            d = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1) @ R  # R^T d_cam
            s = ((PLANE_POINT - C) @ PLANE_NORMAL) / (d @ PLANE_NORMAL)
            X = C + s[..., None] * d - PLANE_POINT
            img += texture(X @ e1, X @ e2, freq).astype(np.float32) / supersample**2
    rgb = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return View(camera=Camera(K=K, R=R, t=t, width=W, height=H, name=name), pyramid=[img, cv2.pyrDown(img)], rgb=rgb, mask=None)


def plane_views(freq: float = 1.0, supersample: int = 1) -> list[View]:
    """Three views of the textured plane from side-by-side cameras."""
    return [plane_view(np.array([cx, 0.1 * k, 0.0]), f"v{k}.png", freq, supersample) for k, cx in enumerate((-0.9, 0.0, 0.9))]


def test_ncc_is_one_on_the_true_plane_and_lower_off_it() -> None:
    views = plane_views()
    cams = Cameras.of(views)
    which = np.ones((2, 3), bool)
    ref = np.array([1, 1])
    centre = np.stack([PLANE_POINT, PLANE_POINT * 1.05])
    ncc, std = ncc_matrix(views, cams, ref, centre, np.stack([PLANE_NORMAL, PLANE_NORMAL]), which, mu=7, level=0)
    assert np.isnan(ncc[:, 1]).all()  # the reference itself is not compared
    assert ncc[0, 0] > 0.995 and ncc[0, 2] > 0.995
    assert ncc[1, 0] < 0.9 and ncc[1, 2] < 0.9
    assert (std > 10).all()


def test_optimise_recovers_depth_and_normal_of_a_plane() -> None:
    views = plane_views()
    cams = Cameras.of(views)
    rng = np.random.default_rng(0)
    B = 12
    # Points on the plane seen from view 1 near the image centre, started 2% off in depth and 12 degrees off in normal.
    uv = np.stack([rng.uniform(60, 100, B), rng.uniform(45, 75, B)], 1)
    d = np.hstack([(uv - [W / 2, H / 2]) / F, np.ones((B, 1))]) @ cams.R[1]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s_true = ((PLANE_POINT - cams.C[1]) @ PLANE_NORMAL) / (d @ PLANE_NORMAL)
    truth = cams.C[1] + s_true[:, None] * d
    start = cams.C[1] + (s_true * (1 + rng.choice([-0.02, 0.02], B)))[:, None] * d
    tilt = np.cross(PLANE_NORMAL, rng.normal(size=(B, 3)))
    tilt /= np.linalg.norm(tilt, axis=1, keepdims=True)
    n0 = PLANE_NORMAL + np.tan(np.radians(12)) * tilt
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    S = np.ones((B, 3), bool)
    S[:, 1] = False
    cfg = DenseConfig()
    c, n = optimise(views, cams, np.ones(B, np.int64), start, n0, S, mu=7, level=0, iterations=cfg.optimise_iterations,
                    depth_step_px=cfg.depth_step_px, normal_step_deg=cfg.normal_step_deg,
                    depth_only=cfg.depth_only_iterations, lm_iterations=cfg.lm_iterations)
    depth_err = np.linalg.norm(c - truth, axis=1) / s_true
    ang = np.degrees(np.arccos(np.clip(n @ PLANE_NORMAL, -1, 1)))
    # Measured (defaults: 2 depth-only coordinate steps, 4 Levenberg-Marquardt steps): depth error median 0.022%,
    # max 0.057%; normal error median 1.2, max 5.6 degrees. The coordinate search alone (5 iterations, normals
    # searched from the first) stopped at median 7 degrees: at a wrong depth its normal search wanders off.
    assert np.median(depth_err) < 5e-4 and np.max(depth_err) < 2e-3, depth_err
    assert np.median(ang) < 2.0 and np.max(ang) < 8.0, ang


def test_homography_warp_matches_the_grid_points() -> None:
    """The plane-induced homography puts the samples where the grid points on the patch plane project."""
    from sfm_face.dense.photo import patch_points, project, ref_grid, sample, warp_samples

    views = plane_views()
    cams = Cameras.of(views)
    rng = np.random.default_rng(3)
    B = 5
    centre = PLANE_POINT + rng.normal(scale=0.05, size=(B, 3))
    normal = PLANE_NORMAL + rng.normal(scale=0.2, size=(B, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    ref = np.ones(B, np.int64)
    which = np.zeros((B, 3), bool)
    which[:, 2] = True
    g = ref_grid(views, cams, ref, centre, normal, which, mu=7, level=0)
    X, _, ok = patch_points(cams, ref, centre, normal, 7, 0)
    assert ok.all()
    bn, slot_view = warp_samples(views, cams, g, ref, centre, normal, which, mu=7)
    assert (slot_view[:, 0] == 2).all()
    uv, _ = project(cams, 2, X)
    want = sample(views[2].pyramid[0], uv, 0)
    want = (want - want.mean(1, keepdims=True)) / want.std(1, keepdims=True)
    np.testing.assert_allclose(bn[:, 0], want, atol=2e-3)


def _plane_point_seen_from(cams: Cameras, ref: int, uv: np.ndarray, normal: np.ndarray) -> np.ndarray:
    d = np.append((uv - [W / 2, H / 2]) / F, 1.0) @ cams.R[ref]
    s = ((PLANE_POINT - cams.C[ref]) @ normal) / (d @ normal)
    return cams.C[ref] + s * d


def test_stretched_grid_follows_the_foreshortening() -> None:
    """A pair whose other view sees the patch at a grazing angle (80 degrees) gets a grid stretched so that its steps
    there are about ``stretch_px`` pixels along both axes; the warp still samples where the grid points project."""
    from sfm_face.dense.photo import project, ref_grid, sample, warp_samples

    side = np.cross(PLANE_NORMAL, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    a = np.radians(80)
    grazing = plane_view(PLANE_POINT + 4.0 * (np.cos(a) * PLANE_NORMAL + np.sin(a) * side), "graze.png", freq=2.0, supersample=8)
    views = plane_views(freq=2.0, supersample=4)[1:2] + [grazing]
    cams = Cameras.of(views)
    ref, centre, normal = np.array([0]), PLANE_POINT[None], PLANE_NORMAL[None]
    which = np.array([[False, True]])
    g1 = ref_grid(views, cams, ref, centre, normal, which, mu=7, level=0)
    gs = ref_grid(views, cams, ref, centre, normal, which, mu=7, level=0, max_stretch=12, stretch_px=1.0, stretch_filter=1.5)
    assert g1.stretch[0, 0] == 1 and 3 < gs.stretch[0, 0] < 12, gs.stretch
    np.testing.assert_allclose(g1.offsets(7)[0, 0], grid_offsets_7(), atol=1e-6)  # the square grid is unchanged

    def steps_in_grazing_view(g: object) -> tuple[float, float]:
        uvr = g.uv0[0] + g.offsets(7)[0, 0]  # (49, 2) reference pixels
        X = np.stack([_plane_point_seen_from(cams, 0, u, PLANE_NORMAL) for u in uvr])
        uv2, _ = project(cams, 1, X)
        grid2 = uv2.reshape(7, 7, 2)
        return float(np.linalg.norm(np.diff(grid2, axis=1), axis=2).mean()), float(np.linalg.norm(np.diff(grid2, axis=0), axis=2).mean())

    sq = steps_in_grazing_view(g1)
    assert min(sq) < 0.4, sq  # the square grid: a fraction of a pixel along the compressed axis
    st = steps_in_grazing_view(gs)
    assert min(st) > 0.85 and max(st) < 1.6, st
    bn, _ = warp_samples(views, cams, gs, ref, centre, normal, which, mu=7)
    uvr = gs.uv0[0] + gs.offsets(7)[0, 0]
    uv2, _ = project(cams, 1, np.stack([_plane_point_seen_from(cams, 0, u, PLANE_NORMAL) for u in uvr]))
    want = sample(views[1].pyramid[0], uv2[None], 0)
    want = (want - want.mean(1, keepdims=True)) / want.std(1, keepdims=True)
    np.testing.assert_allclose(bn[0, 0], want[0], atol=2e-3)
    # The prefiltered, stretched grid correlates better with the grazing view than the square one.
    nsq, _ = ncc_matrix(views, cams, ref, centre, normal, which, mu=7, level=0)
    nst, _ = ncc_matrix(views, cams, ref, centre, normal, which, mu=7, level=0, max_stretch=12, stretch_px=1.0, stretch_filter=1.5)
    assert nst[0, 1] > nsq[0, 1] and nst[0, 1] > 0.9, (nsq, nst)


def grid_offsets_7() -> np.ndarray:
    from sfm_face.dense.photo import grid_offsets

    return grid_offsets(7, 0)


def test_two_view_peak_test_passes_the_true_plane_and_rejects_untextured_stripes() -> None:
    """`_sharp_along_depth`: a textured patch at its true depth peaks sharply; one on texture that is constant
    along the epipolar lines (smooth horizontal stripes in the images of side-by-side cameras) does not."""
    from sfm_face.dense.patches import _sharp_along_depth

    views = plane_views(freq=2.0, supersample=4)  # texture of 3-8 pixel wavelengths
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0)
    uv = np.array([[75.0, 55.0], [85.0, 62.0], [70.0, 64.0]])
    centre = np.stack([_plane_point_seen_from(cams, 1, u, PLANE_NORMAL) for u in uv])
    normal = np.repeat(PLANE_NORMAL[None], len(uv), axis=0)
    ref = np.ones(len(uv), np.int64)
    Vs = np.zeros((len(uv), 3), bool)
    Vs[:, 2] = True
    ncc, _ = ncc_matrix(views, cams, ref, centre, normal, Vs, mu=7, level=0)
    assert (ncc[:, 2] > 0.99).all()
    assert _sharp_along_depth(views, cams, ref, centre, normal, Vs, ncc[:, 2].astype(np.float64), Vs | (ref[:, None] == np.arange(3)), cfg).all()
    # Stripes along image y: every depth along the ray matches equally well.
    stripes = []
    for v in views:
        img = np.tile(127.5 + 60 * np.sin(np.arange(H) * 2 * np.pi / 16)[:, None], (1, W)).astype(np.float32)
        stripes.append(View(camera=v.camera, pyramid=[img, cv2.pyrDown(img)], rgb=v.rgb, mask=None))
    ncc_s, _ = ncc_matrix(stripes, cams, ref, centre, normal, Vs, mu=7, level=0)
    absolute = DenseConfig(level=0, two_view_sharp_rel=0.0)  # the relative term lets near-perfect matches peak broadly
    assert not _sharp_along_depth(stripes, cams, ref, centre, normal, Vs, np.nan_to_num(ncc_s[:, 2], nan=-1.0).astype(np.float64),
                                  Vs | (ref[:, None] == np.arange(3)), absolute).any()


def test_quadric_through_is_exact_on_a_paraboloid_and_close_on_a_sphere() -> None:
    """`_quadric_through`: rays through holes 0.2-0.3 across in a paraboloid z = 4 - 0.3 x^2 + 0.2 x y - 0.1 y^2 + 0.05 x
    meet the fitted height field within 5e-5 of the surface, with its normal (not exactly: the fit's frame is tilted by
    the neighbours' principal axes, where the paraboloid is no longer a quadratic height field); on a unit sphere the
    points of a hole about 0.1 across lie within 1e-4 of it."""
    from sfm_face.dense.holes import _quadric_through

    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, (5, 24))
    rad = rng.uniform(0.05, 0.15, (5, 24))  # neighbours on a ring around each hole
    hole = rng.uniform(-0.3, 0.3, (5, 2))
    x, y = hole[:, 0, None] + rad * np.cos(ang), hole[:, 1, None] + rad * np.sin(ang)

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 4 - 0.3 * x**2 + 0.2 * x * y - 0.1 * y**2 + 0.05 * x

    Q = np.stack([x, y, height(x, y)], axis=2)
    C = np.zeros((5, 3))
    target = np.stack([hole[:, 0], hole[:, 1], height(hole[:, 0], hole[:, 1])], axis=1)
    d = target / np.linalg.norm(target, axis=1, keepdims=True)
    X, n, rms, ok = _quadric_through(C, d, Q, np.ones((5, 24)))
    assert ok.all() and (rms < 1e-4).all()
    np.testing.assert_allclose(X, target, atol=5e-5)
    grad = np.stack([-0.6 * hole[:, 0] + 0.2 * hole[:, 1] + 0.05, 0.2 * hole[:, 0] - 0.2 * hole[:, 1], -np.ones(5)], axis=1)
    want = grad / np.linalg.norm(grad, axis=1, keepdims=True)  # facing the camera at the origin (z < 4)
    np.testing.assert_allclose(n, want, atol=1e-3)  # 0.06 degrees
    # A unit sphere centred at (0, 0, 4), seen from the origin; a third of the neighbours left out (weight 0).
    u = rng.normal(size=(5, 24, 3)) * [0.06, 0.06, 0.0] + [0.0, 0.0, -1.0]
    Q = u / np.linalg.norm(u, axis=2, keepdims=True) + [0.0, 0.0, 4.0]
    w = np.ones((5, 24))
    w[:, ::3] = 0
    d = np.array([0.0, 0.0, 1.0]) + rng.normal(size=(5, 3)) * [0.01, 0.01, 0.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X, n, rms, ok = _quadric_through(C, d, Q, w)
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(X - [0.0, 0.0, 4.0], axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(n, X - [0.0, 0.0, 4.0], atol=1e-3)


def test_tangent_ray_meets_a_sphere_at_its_contour_generator() -> None:
    """`_quadric_through` with ``tangent_gap``: rays from the origin that graze a unit sphere centred at (0, 0, 4) give
    the tangent points (perpendicular to the ray, on the sphere, within 2e-4 with neighbours up to 0.3 away); a ray
    passing 0.05 outside the sphere is refused with a gap limit of 0.01."""
    from sfm_face.dense.holes import _quadric_through

    rng = np.random.default_rng(1)
    centre = np.array([0.0, 0.0, 4.0])
    phi = rng.uniform(0, 2 * np.pi, 6)
    alpha = np.arcsin(1 / 4)  # half-angle of the sphere's visual cone
    d = np.stack([np.sin(alpha) * np.cos(phi), np.sin(alpha) * np.sin(phi), np.full(6, np.cos(alpha))], axis=1)
    touch = d * np.sqrt(15)  # tangent points: |C - X| = sqrt(4^2 - 1)
    # Neighbours: sphere points within 0.3 of the tangent point, on the side the camera sees (the contour is their edge).
    u = touch[:, None, :] - centre + rng.normal(size=(6, 24, 3)) * 0.15
    Q = centre + u / np.linalg.norm(u, axis=2, keepdims=True)
    C = np.zeros((6, 3))
    X, n, rms, ok = _quadric_through(C, d, Q, np.ones((6, 24)), tangent_gap=np.full(6, 0.01))
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(X - centre, axis=1), 1.0, atol=2e-4)
    np.testing.assert_allclose(X, touch, atol=0.05)  # along the ray the tangent point is only weakly fixed (second order)
    # The same rays moved 0.05 outwards along the sphere's normal at the tangent points (perpendicular to the rays).
    _, _, _, ok_off = _quadric_through(C + (touch - centre) * 0.05, d, Q, np.ones((6, 24)), tangent_gap=np.full(6, 0.01))
    assert not ok_off.any()


def test_silhouette_edges_find_the_outline_inside_a_grown_mask() -> None:
    """`silhouette_edges`: a bright disc of radius 40 px on a textured dark background, its mask grown by 3 px; the
    refined outline lies within 0.5 px of the disc's edge, with normals pointing to its centre."""
    from sfm_face.dense.patches import silhouette_edges

    h, w, r0 = 120, 160, 40.0
    yy, xx = np.mgrid[0:h, 0:w] + 0.5  # pixel centres, COLMAP convention
    rad = np.hypot(xx - 80, yy - 60)
    rng = np.random.default_rng(2)
    grey = np.where(rad < r0, 200.0, 40.0) + rng.normal(0, 3, (h, w))
    sub = np.clip(grey, 0, 255).astype(np.uint8)
    mask = cv2.dilate((rad < r0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    view = View(camera=Camera(K=np.eye(3), R=np.eye(3), t=np.zeros(3), width=w, height=h, name="disc.png"), pyramid=[sub.astype(np.float32)],
                rgb=np.repeat(sub[..., None], 3, axis=2), mask=mask)
    e, nrm = silhouette_edges(view, DenseConfig())
    assert len(e) > 200
    re = np.hypot(e[:, 0] - 80, e[:, 1] - 60)
    assert np.median(np.abs(re - r0)) < 0.3 and np.quantile(np.abs(re - r0), 0.95) < 0.5, np.quantile(np.abs(re - r0), [0.5, 0.95])
    to_centre = (np.array([80.0, 60.0]) - e) / re[:, None]
    assert (np.einsum("bi,bi->b", nrm, to_centre) > 0.95).all()


def sphere_view(C: np.ndarray, name: str, centre: np.ndarray, radius: float) -> View:
    """A pinhole view from C of a textured sphere (ray-sphere intersection per pixel) against a dark background, with
    its mask grown by 3 px as the benchmark's are."""
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    R, t = look_at(C, centre)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1) @ R
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    b = d @ (C - centre)
    disc = b**2 - (np.sum((C - centre) ** 2) - radius**2)
    hit = disc > 0
    s = -b - np.sqrt(np.maximum(disc, 0))
    X = C + s[..., None] * d - centre
    img = np.where(hit, 150 + 0.6 * texture(X[..., 0], X[..., 1] + 0.5 * X[..., 2], 0.5), 20.0).astype(np.float32)
    rgb = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    mask = cv2.dilate(hit.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    return View(camera=Camera(K=K, R=R, t=t, width=W, height=H, name=name), pyramid=[img, cv2.pyrDown(img)], rgb=rgb, mask=mask)


def test_contour_patches_lie_on_the_contour_generator_of_a_sphere() -> None:
    """`contour_patches`: a unit sphere seen by three cameras 60 degrees apart, its visible surface given as patches
    except where the side views see it beyond 75 degrees; the silhouettes give patches on the sphere (median 0.3 px,
    at most 0.7 px off it at the cameras' distance: one ray per pixel quantises the outline to half a pixel), with the
    cone's normal (median 2.5, at most 8.3 degrees off the sphere's: the outline's tangent on a 40-px disc)
    perpendicular to the silhouette view's ray, confidence 0."""
    from sfm_face.dense.holes import contour_patches
    from sfm_face.dense.patches import Grid, Patches

    centre, radius = np.array([0.0, 0.0, 4.0]), 1.0
    Cs = [centre + 4 * np.array([np.sin(a), 0.0, -np.cos(a)]) for a in np.radians([-60.0, 0.0, 60.0])]
    views = [sphere_view(C, f"s{k}.png", centre, radius) for k, C in enumerate(Cs)]
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0, max_view_angle_deg=88.0)
    rng = np.random.default_rng(3)
    nrm = rng.normal(size=(40000, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    X = centre + radius * nrm
    cosv = np.stack([np.einsum("bi,bi->b", nrm, (C - X) / np.linalg.norm(C - X, axis=1, keepdims=True)) for C in Cs], axis=1)
    keep = (cosv > np.cos(np.radians(75))).any(1) & (cosv[:, [0, 2]] < np.cos(np.radians(75))).all(1) | (cosv[:, 1] > 0.5)
    vstar = cosv[keep] > 0.2
    P = Patches(centre=X[keep], normal=nrm[keep], ref=np.argmax(cosv[keep], axis=1), vstar=vstar, score=np.ones(int(keep.sum())))
    grid = Grid(views, cfg)
    grid.rebuild(cams, P)
    out = contour_patches(views, cams, grid, P, cfg)
    assert len(out) > 50
    off = np.abs(np.linalg.norm(out.centre - centre, axis=1) - radius) / (4 / F)  # in pixels at the cameras' distance
    assert np.median(off) < 0.3 and off.max() < 0.7, np.quantile(off, [0.5, 1])
    true_n = (out.centre - centre) / np.linalg.norm(out.centre - centre, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.einsum("bi,bi->b", out.normal, true_n), -1, 1)))
    assert np.median(ang) < 3 and ang.max() < 10, np.quantile(ang, [0.5, 0.9, 1])  # the outline's tangent from a quantised mask
    sil = np.argmax(out.vstar & (np.arange(3)[None] != out.ref[:, None]), axis=1)  # the silhouette's view
    ray = out.centre - cams.C[sil]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    assert (np.abs(np.einsum("bi,bi->b", out.normal, ray)) < 1e-6).all()
    assert (out.score == 0).all() and (out.vstar.sum(1) == 2).all()


def test_holes_of_a_plane_are_filled_on_the_plane() -> None:
    """`fill_candidates` + `accept_filled`: patches on the true plane with a round hole in view 1; every cell of the
    hole gets a candidate on the plane (exact: a plane is a paraboloid in any frame) with its normal, and they are
    accepted; beyond the patches' straight edges only the first row of cells qualifies (a half-disc of neighbours,
    resultant 2/pi < `fill_surround`), beyond their corners none."""
    from sfm_face.dense.holes import accept_filled, fill_candidates
    from sfm_face.dense.patches import Grid, Patches, Stats

    views = plane_views()
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0, cell_size=2, fill_radius_cells=6, fill_min_neighbours=12)
    grid = Grid(views, cfg)
    u, v = np.meshgrid(np.arange(50, 110, 2.0) + 1, np.arange(30, 90, 2.0) + 1)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    hole_centre = np.array([80.0, 60.0])
    keep = np.linalg.norm(uv - hole_centre, axis=1) > 6
    X = np.stack([_plane_point_seen_from(cams, 1, p, PLANE_NORMAL) for p in uv[keep]])
    P = Patches(centre=X, normal=np.repeat(PLANE_NORMAL[None], len(X), axis=0), ref=np.ones(len(X), np.int64),
                vstar=np.ones((len(X), 3), bool), score=np.ones(len(X)))
    grid.rebuild(cams, P)
    c, n, r = fill_candidates(cams, grid, P, cfg)
    mine = r == 1
    from sfm_face.dense.photo import project

    uvc, _ = project(cams, 1, c[mine])
    in_hole = np.linalg.norm(uvc - hole_centre, axis=1) < 7
    assert in_hole.sum() >= 24  # about 28 cells of 2 x 2 pixels
    out = uvc[~in_hole]
    lo, hi = uv.min(0) - 1, uv.max(0) + 1  # the patches' block, cell edges
    dist_out = np.maximum(np.maximum(lo - out, out - hi), 0)
    assert ((dist_out > 0).sum(1) == 1).all() and (dist_out.max(1) < 2).all()  # one row along the edges, no corners
    np.testing.assert_allclose((c - PLANE_POINT) @ PLANE_NORMAL, 0, atol=1e-9)
    np.testing.assert_allclose(n, np.repeat(PLANE_NORMAL[None], len(n), axis=0), atol=1e-6)
    A = accept_filled(views, cams, grid, c[mine], n[mine], r[mine], cfg, stats=Stats())
    assert len(A) >= 0.9 * mine.sum() and (A.score > 0.95).all()
    assert A.vstar.all()  # both other views match


def test_rescue_brings_back_removed_patches_on_the_surface_in_empty_cells_only() -> None:
    """`pmvs.rescue_removed`: kept patches on the true plane with a round hole in view 1; of the removed patches offered,
    those on the plane inside the hole come back (one per cell), those 2 footprints off the plane, turned 40 degrees
    from it, or in cells that already hold a patch stay out."""
    from sfm_face.dense.patches import Grid, Patches, footprint
    from sfm_face.dense.photo import project
    from sfm_face.dense.pmvs import rescue_removed

    views = plane_views()
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0, cell_size=2)
    grid = Grid(views, cfg)
    u, v = np.meshgrid(np.arange(50, 110, 2.0) + 1, np.arange(30, 90, 2.0) + 1)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    hole_centre = np.array([80.0, 60.0])
    in_hole = np.linalg.norm(uv - hole_centre, axis=1) <= 6

    def patches(points: np.ndarray, normal: np.ndarray) -> Patches:
        return Patches(centre=points, normal=np.repeat(normal[None], len(points), axis=0), ref=np.ones(len(points), np.int64),
                       vstar=np.ones((len(points), 3), bool), score=np.full(len(points), 0.8))

    on_plane = np.stack([_plane_point_seen_from(cams, 1, p, PLANE_NORMAL) for p in uv])
    P = patches(on_plane[~in_hole], PLANE_NORMAL)
    grid.rebuild(cams, P)
    foot = footprint(cams, 1, np.linalg.norm(on_plane - cams.C[1], axis=1), cfg)
    e1 = np.cross(PLANE_NORMAL, [1.0, 0.0, 0.0])
    turned = np.cos(np.radians(40.0)) * PLANE_NORMAL + np.sin(np.radians(40.0)) * e1 / np.linalg.norm(e1)
    hole = on_plane[in_hole]
    pool = [patches(hole, PLANE_NORMAL),  # on the plane, in the hole: back
            patches(hole - 2 * foot[in_hole, None] * PLANE_NORMAL, PLANE_NORMAL),  # in front of the plane
            patches(hole, turned),  # turned away from the surface around it
            patches(on_plane[~in_hole][:40] + 0.1 * foot[~in_hole][:40, None] * PLANE_NORMAL, PLANE_NORMAL)]  # occupied cells
    back = rescue_removed(cams, grid, P, pool, cfg)
    assert len(back) == in_hole.sum()  # 32 cells of 2 x 2 pixels
    np.testing.assert_allclose((back.centre - PLANE_POINT) @ PLANE_NORMAL, 0, atol=1e-9)
    np.testing.assert_allclose(back.normal, np.repeat(PLANE_NORMAL[None], len(back), axis=0))
    uvb, _ = project(cams, 1, back.centre)
    assert (np.linalg.norm(uvb - hole_centre, axis=1) <= 7).all()
    assert len(rescue_removed(cams, grid, P, pool[1:], cfg)) == 0


def test_island_sweep_finds_the_plane_inside_an_uncovered_island_only() -> None:
    """`pmvs.sweep_candidates`: patches on the true plane with a round island of radius 16 px in view 1, and a ring of
    wrong patches 3% nearer that widens the depths swept; the island's cells (every 2nd, >= 2 cells from a patch) get
    candidates from their partners' NCC along the ray, on the true plane to a small share of a footprint, the cells
    near the patches none; with the true plane's texture smeared out (no NCC peak) none is kept above ``ncc_before``."""
    import dataclasses

    from sfm_face.dense.patches import Grid, Patches
    from sfm_face.dense.photo import project
    from sfm_face.dense.pmvs import sweep_candidates

    block = np.zeros((H, W), bool)
    block[20:100, 40:120] = True  # the subject's mask in view 1: the patches' block
    views = [dataclasses.replace(v, mask=block if k == 1 else np.ones((H, W), bool)) for k, v in enumerate(plane_views())]
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0, cell_size=2, max_stretch=1.0)
    u, v = np.meshgrid(np.arange(40, 120, 2.0) + 1, np.arange(20, 100, 2.0) + 1)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    centre = np.array([80.0, 60.0])
    r = np.linalg.norm(uv - centre, axis=1)
    X = np.stack([_plane_point_seen_from(cams, 1, p, PLANE_NORMAL) for p in uv[r > 16]])
    wrong = (r > 16) & (r < 19)
    X[wrong[r > 16]] = cams.C[1] + 0.9 * (X[wrong[r > 16]] - cams.C[1])  # 3-4 px off in the partners
    P = Patches(centre=X, normal=np.repeat(PLANE_NORMAL[None], len(X), axis=0), ref=np.ones(len(X), np.int64),
                vstar=np.ones((len(X), 3), bool), score=np.ones(len(X)))
    grid = Grid(views, cfg, np.array([False, True, False]))
    grid.rebuild(cams, P)
    c, n, ref = sweep_candidates(views, cams, grid, P, cfg)
    assert (ref == 1).all()
    uvc, _ = project(cams, 1, c)
    assert (np.linalg.norm(uvc - centre, axis=1) < 16).all()  # inside the island, >= 2 cells from the patches
    cells = {(int(a), int(b)) for a, b in np.floor(uvc / 2)}
    assert len(cells) >= 20  # of about 24 cells at stride 2 (the partners 0 and 2 give one candidate each)
    true = np.stack([_plane_point_seen_from(cams, 1, p, PLANE_NORMAL) for p in uvc])  # the plane on the candidates' rays
    off = np.minimum(*(np.linalg.norm(project(cams, j, c)[0] - project(cams, j, true)[0], axis=1) for j in (0, 2)))
    assert np.median(off) < 0.5 and np.quantile(off, 0.9) < 0.75, off  # px in the partners: on the plane within the sweep's step
    flat = [dataclasses.replace(v, pyramid=[np.full_like(p, 127.0) for p in v.pyramid]) for v in views]
    assert len(sweep_candidates(flat, cams, grid, P, cfg)[2]) == 0  # no texture: no candidate
    for bad in ({"island_stride": 0}, {"island_step_px": 0.0}, {"island_tilts_deg": (30.0, 95.0)}, {"island_partner_share": 1.5}):
        with pytest.raises(ConfigError, match="island_"):
            DenseConfig(**bad)


def test_expansion_candidate_comes_from_the_best_scoring_neighbour() -> None:
    """`pmvs.expand_candidates`: an empty cell between two new patches gets one candidate, laid on the plane of the
    better-scoring one whatever their order (``expand_best_parent``); off, the first in the 4-neighbour order lays it."""
    import dataclasses

    from sfm_face.dense.patches import Grid, Patches
    from sfm_face.dense.photo import project
    from sfm_face.dense.pmvs import expand_candidates

    views = plane_views()
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0, cell_size=2)
    e1 = np.cross(PLANE_NORMAL, [1.0, 0.0, 0.0])
    tilted = np.cos(np.radians(10.0)) * PLANE_NORMAL + np.sin(np.radians(10.0)) * e1 / np.linalg.norm(e1)
    left, right = (_plane_point_seen_from(cams, 1, np.array([x, 61.0]), PLANE_NORMAL) for x in (79.0, 83.0))  # cells 39 and 41

    def middle_normal(scores: tuple[float, float], normals: tuple[np.ndarray, np.ndarray], c: DenseConfig) -> np.ndarray:
        grid = Grid(views, c)
        P = Patches(centre=np.stack([left, right]), normal=np.stack(normals), ref=np.ones(2, np.int64),
                    vstar=np.array([[False, True, False]] * 2), score=np.array(scores))
        grid.rebuild(cams, P)
        cen, nrm, _ = expand_candidates(cams, grid, P, c)
        uv, _ = project(cams, 1, cen)
        mid = np.nonzero((np.floor(uv[:, 0] / 2) == 40) & (np.floor(uv[:, 1] / 2) == 30))[0]
        assert len(mid) == 1, uv
        return nrm[mid[0]]

    for normals in ((PLANE_NORMAL, tilted), (tilted, PLANE_NORMAL)):
        for scores in ((0.6, 0.9), (0.9, 0.6)):
            best = normals[int(np.argmax(scores))]
            np.testing.assert_allclose(middle_normal(scores, normals, cfg), best, atol=1e-12)
    first = middle_normal((0.6, 0.9), (PLANE_NORMAL, tilted), dataclasses.replace(cfg, expand_best_parent=False))
    np.testing.assert_allclose(first, PLANE_NORMAL, atol=1e-12)  # the left patch proposes (+1, 0) first


def test_grazing_hole_candidates_are_kept_inside_the_outline_only() -> None:
    """`accept_filled` with `fill_grazing_deg`: sphere points that the reference sees frontally and the only other
    view sees at 78-86 degrees (its NCC cannot judge them) are kept without a match (score 0); without the waiver
    almost none are. Moved 0.06 outwards (2.2 px outside the grazing view's silhouette, inside its mask grown by 3 px)
    they are refused by the refined-outline test (`fill_grazing_outline_px`), and kept without it."""
    from sfm_face.dense.holes import accept_filled
    from sfm_face.dense.patches import Grid, Stats

    centre, radius = np.array([0.0, 0.0, 4.0]), 1.0
    Cs = [centre + 4 * np.array([np.sin(a), 0.0, -np.cos(a)]) for a in np.radians([-60.0, 0.0, 60.0])]
    views = [sphere_view(C, f"s{k}.png", centre, radius) for k, C in enumerate(Cs)]
    cams = Cameras.of(views)
    rng = np.random.default_rng(4)
    nrm = rng.normal(size=(100_000, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    X = centre + radius * nrm
    ang = np.degrees(np.arccos(np.clip(np.stack([np.einsum("bi,bi->b", nrm, (C - X) / np.linalg.norm(C - X, axis=1, keepdims=True))
                                                 for C in Cs], axis=1), -1, 1)))
    sel = (ang[:, 0] > 78) & (ang[:, 0] < 86) & (ang[:, 1] < 65) & (ang[:, 2] > 90)
    X, nrm = X[sel], nrm[sel]
    assert len(X) > 50
    ref = np.ones(len(X), np.int64)

    def kept(offset: float, **over: float) -> tuple[int, int]:
        cfg = DenseConfig(level=0, max_view_angle_deg=88.0, **over)  # type: ignore[arg-type]
        A = accept_filled(views, cams, Grid(views, cfg), X + offset * nrm, nrm, ref, cfg, stats=Stats())
        return len(A), int((A.score == 0).sum())

    n, waived = kept(0.0)
    assert n >= 0.95 * len(X) and waived >= 0.8 * len(X), (n, waived, len(X))
    assert kept(0.0, fill_grazing_deg=90.0)[0] <= 0.2 * len(X)
    assert kept(0.06)[0] == 0
    assert kept(0.06, fill_grazing_outline_px=-1.0)[0] >= 0.95 * len(X)


def test_ply_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    pts, nor = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    col = rng.integers(0, 255, (5, 3)).astype(np.uint8)
    path = write_points_ply(tmp_path / "p.ply", pts, nor, col, np.linspace(0.7, 1, 5), np.array([2, 3, 4, 3, 2]))
    back = read_points_ply(path)
    np.testing.assert_allclose(back["x"], pts[:, 0], rtol=1e-6)
    assert list(back["num_images"]) == [2, 3, 4, 3, 2]
    assert back["red"][2] == col[2, 0]
    import open3d as o3d

    assert len(o3d.io.read_point_cloud(str(path)).points) == 5


@pytest.fixture(scope="module")
def head_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The procedural head, 4 phones at 480x270, with the GT cameras as the sparse model."""
    import pycolmap

    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import StillsConfig, render_stills

    root = tmp_path_factory.mktemp("dense_head")
    mesh = make_sample_head(root / "mesh")
    cap = render_stills(mesh, root / "cap", StillsConfig(rig=PhoneRigConfig(width=480, height=270), num_surface_samples=30_000))
    ws = Workspace(root / "ws").create()
    ws.sparse_model_dir(0).mkdir(parents=True)
    pycolmap.Reconstruction(str(cap / "gt")).write(str(ws.sparse_model_dir(0)))
    ws.images_dir.symlink_to(cap / "images")
    from sfm_face.evaluate.masks import write_gt_masks

    write_gt_masks(ws, cap)  # subject masks, as a segmentation stage would give
    return root


def test_head_capture_accuracy(head_capture: Path) -> None:
    from sfm_face.evaluate.surface import load_surface_gt, score_points

    ws = Workspace(head_capture / "ws")
    cfg = DenseConfig(level=1)  # half resolution keeps the test fast
    out = run(ws, cfg).path
    pts = read_points_ply(out)
    X = np.stack([pts["x"], pts["y"], pts["z"]], 1).astype(np.float64)
    gt = load_surface_gt(head_capture / "cap" / "gt")
    sc = score_points(X, gt)
    fig = ws.read_report()["stages"]["dense"]
    assert fig["points"] == len(pts) and len(fig["rounds"]) == 3
    assert sc.num_points > 2000, sc.as_dict()
    assert sc.accuracy_rel < ACC_TOL, sc.as_dict()
    assert sc.completeness > COMPL_TOL, sc.as_dict()
    n = np.stack([pts["nx"], pts["ny"], pts["nz"]], 1)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    # Confidence 0: contour-generator patches (a silhouette, no NCC, supports them); 2 images: reference + silhouette view.
    assert (pts["num_images"] >= 2).all() and ((pts["confidence"] > 0.5) | (pts["confidence"] == 0)).all()
    # Resumable: a second run with the same config is skipped.
    mtime = out.stat().st_mtime_ns
    again = run(ws, cfg)
    assert again.path == out and not again.ran and out.stat().st_mtime_ns == mtime


ACC_TOL = 0.013  # measured 1.09% of the diagonal on the cow's head (480x270, level 1; the worst tenth lies where the neck meets the floor and round the eyes, ears and horns); margin 1.2x. The earlier blob head measured 0.86% (0.80% before hole filling and contour patches, 0.77% before the grazing-view changes)
COMPL_TOL = 0.30  # measured 35.6% at 0.6% of the diagonal on the cow's head; the blob head measured 38.7% (36.0% before hole filling and contour patches, 36.9% before the grazing-view changes, 33% before the LM)


def _text_model(folder: Path, names: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 64 48 60 60 32 24\n")
    lines = [f"{k + 1} 1 0 0 0 {0.3 * k} 0 0 1 {n}\n\n" for k, n in enumerate(names)]
    (folder / "images.txt").write_text("".join(lines))
    (folder / "points3D.txt").write_text("")


def _workspace_with_model(tmp_path: Path, names: list[str], images: dict[str, np.ndarray]) -> Workspace:
    import pycolmap

    ws = Workspace(tmp_path / "ws").create()
    _text_model(tmp_path / "txt", names)
    ws.sparse_model_dir(0).mkdir(parents=True)
    pycolmap.Reconstruction(str(tmp_path / "txt")).write(str(ws.sparse_model_dir(0)))
    ws.images_dir.mkdir()
    for n, img in images.items():
        cv2.imwrite(str(ws.images_dir / n), img)
    return ws


def test_no_workspace_and_no_model_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such workspace"):
        run(Workspace(tmp_path / "missing"), DenseConfig())
    ws = Workspace(tmp_path / "empty").create()
    with pytest.raises(InputError, match="no sparse model"):
        run(ws, DenseConfig())


def test_one_registered_image_is_a_reconstruction_error(tmp_path: Path) -> None:
    ws = _workspace_with_model(tmp_path, ["a.png"], {"a.png": np.zeros((48, 64, 3), np.uint8)})
    with pytest.raises(ReconstructionError, match="at least 2"):
        run(ws, DenseConfig())


def test_missing_image_is_an_input_error(tmp_path: Path) -> None:
    ws = _workspace_with_model(tmp_path, ["a.png", "b.png"], {"a.png": np.zeros((48, 64, 3), np.uint8)})
    with pytest.raises(InputError, match="b.png"):
        run(ws, DenseConfig())


def test_black_images_give_an_empty_valid_ply(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    black = np.zeros((48, 64, 3), np.uint8)
    ws = _workspace_with_model(tmp_path, ["a.png", "b.png", "c.png"], {n: black for n in ("a.png", "b.png", "c.png")})
    with caplog.at_level(logging.WARNING, logger="sfm_face.dense"):
        out = run(ws, DenseConfig()).path
    assert len(read_points_ply(out)) == 0
    assert "no photo-consistent patch" in caplog.text
    assert ws.read_report()["stages"]["dense"]["points"] == 0


def test_cli_dense_without_model_is_one_line_exit_2(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from sfm_face.cli import app

    Workspace(tmp_path / "ws").create()
    res = CliRunner().invoke(app, ["dense", str(tmp_path / "ws")])
    assert res.exit_code == 2, res.output
    assert "no sparse model" in res.output


def test_compiled_warp_samples_many_patches_where_their_grid_points_project() -> None:
    """The compiled warp (dense/kernels.py) on 300 random patches in 3 views: every evaluated pair holds the
    normalised samples at the projections of the patch's grid points, and the pairs it leaves out are those whose
    grid leaves the image."""
    from sfm_face.dense.photo import patch_points, project, ref_grid, sample, warp_samples

    views = plane_views()
    cams = Cameras.of(views)
    rng = np.random.default_rng(11)
    B = 300
    centre = PLANE_POINT + rng.normal(scale=[0.5, 0.4, 0.05], size=(B, 3))
    normal = PLANE_NORMAL + rng.normal(scale=0.15, size=(B, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    ref = rng.integers(0, 3, B)
    which = rng.random((B, 3)) < 0.8
    which[np.arange(B), ref] = True
    g = ref_grid(views, cams, ref, centre, normal, which, mu=7, level=0)
    X, _, ok = patch_points(cams, ref, centre, normal, 7, 0)
    bn, slot_view = warp_samples(views, cams, g, ref, centre, normal, which, mu=7)
    evaluated = inside_all = 0
    for k in range(slot_view.shape[1]):
        for j in range(3):
            rows = np.nonzero((slot_view[:, k] == j) & which[:, j] & ok)[0]
            if len(rows) == 0:
                continue
            uv, z = project(cams, j, X[rows])
            inside = (z > 0).all(1) & (uv[..., 0].min(1) > 0.6) & (uv[..., 0].max(1) < W - 0.6) & (uv[..., 1].min(1) > 0.6) & (uv[..., 1].max(1) < H - 0.6)
            outside = (uv[..., 0].max(1) < 0) | (uv[..., 0].min(1) > W) | (uv[..., 1].max(1) < 0) | (uv[..., 1].min(1) > H)
            got = bn[rows, k]
            done = ~np.isnan(got).any(1)
            assert done[inside].all() and not done[outside].any()
            want = sample(views[j].pyramid[0], uv[done], 0)
            want = (want - want.mean(1, keepdims=True)) / want.std(1, keepdims=True)
            np.testing.assert_allclose(got[done], want, atol=2e-3)
            evaluated += int(done.sum())
            inside_all += int(inside.sum())
    assert evaluated >= 300 and inside_all >= 300, (evaluated, inside_all)


def test_references_spread_over_the_directions_and_views_keep_the_most_frontal() -> None:
    """choose_references picks k views spread around the scene (a ring of 24 cameras: 6 taken, no two within 45 deg);
    best_views keeps the reference and the k most frontal views of each patch."""
    from sfm_face.dense.patches import best_views
    from sfm_face.dense.pmvs import choose_references

    ring = []
    for a in np.radians(np.arange(24) * 15.0):
        C = PLANE_POINT + 4.0 * np.array([np.sin(a), 0.0, -np.cos(a)])
        R, t = look_at(C, PLANE_POINT)
        ring.append(View(camera=Camera(K=np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), R=R, t=t, width=W, height=H, name=f"r{len(ring)}.png"),
                         pyramid=[np.zeros((H, W), np.float32)], rgb=np.zeros((H, W, 3), np.uint8), mask=None))
    cams = Cameras.of(ring)
    pts = PLANE_POINT + np.random.default_rng(0).normal(scale=0.05, size=(50, 3))
    assert choose_references(cams, pts, 0).all() and choose_references(cams, pts, 30).all()
    sel = np.nonzero(choose_references(cams, pts, 6))[0]
    assert len(sel) == 6
    ang = np.sort(np.diff(np.sort(np.concatenate([sel, sel[:1] + 24]))) * 15)
    assert ang[0] >= 45, ang
    normal = np.array([[0.0, 0.0, -1.0]])  # faces camera 0
    vis = np.ones((1, 24), bool)
    kept = best_views(cams, vis, np.array([5]), PLANE_POINT[None], normal, 4)
    assert set(np.nonzero(kept[0])[0]) == {5, 0, 1, 23, 2} or set(np.nonzero(kept[0])[0]) == {5, 0, 1, 23, 22}


def test_floor_beyond_the_masks_is_found_and_only_its_patches_outside_the_masks_go() -> None:
    """`pmvs.find_support` / `patches.on_support`: level patches outside the masks on a plane below the subject are the
    floor (its normal and offset found within 1e-6); of the patches on it, those inside the masks (the subject's flat
    underside) stay, as do level patches outside the masks well above it (a horn's top) and everything without a floor."""
    import dataclasses

    from sfm_face.dense.patches import Grid, Patches, on_support, outside_masks
    from sfm_face.dense.pmvs import find_support
    from sfm_face.geometry.frame import FrameConfig, up_from_cameras

    base = plane_views()
    cams = Cameras.of(base)
    up = up_from_cameras(cams.R, FrameConfig())[0]
    e1 = np.cross(up, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    rng = np.random.default_rng(0)
    floor_point = PLANE_POINT - 0.6 * up
    ab = rng.uniform(-0.8, 0.8, (600, 2))
    floor = floor_point + ab[:, :1] * e1 + ab[:, 1:] * e2
    subject = PLANE_POINT + rng.uniform(-0.25, 0.25, (400, 3))  # a blob above the floor: inside the masks
    underside = floor_point + rng.uniform(-0.1, 0.1, (30, 1)) * e1 + rng.uniform(-0.1, 0.1, (30, 1)) * e2  # on the floor, masked
    masks = []
    for j in range(len(base)):
        m = np.zeros((H, W), np.uint8)
        for pts in (subject, underside):
            uv, _ = base[j].camera.project(pts)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            m[np.floor(uv[ok, 1]).astype(int), np.floor(uv[ok, 0]).astype(int)] = 1
        masks.append(cv2.dilate(m, np.ones((9, 9), np.uint8)) > 0)
    views = [dataclasses.replace(v, mask=m) for v, m in zip(base, masks, strict=True)]
    cfg = DenseConfig(level=0)
    grid = Grid(views, cfg)
    horn = PLANE_POINT + 1.2 * cams.R[1, 0] + 0.3 * up + rng.uniform(-0.05, 0.05, (20, 3))  # level patches well above the floor, outside the masks
    pts = np.concatenate([subject, floor, underside, horn])
    normals = np.concatenate([np.repeat(-cams.R[1, 2][None], len(subject), 0), np.repeat(up[None], len(pts) - len(subject), 0)])
    P = Patches(centre=pts, normal=normals, ref=np.ones(len(pts), np.int64), vstar=np.ones((len(pts), 3), bool), score=np.full(len(pts), 0.8))
    support, why = find_support(cams, grid, P, cfg)
    assert support is not None, why
    normal, offset, margin = support
    np.testing.assert_allclose(normal, up, atol=1e-6)
    assert offset == pytest.approx(float(up @ floor_point), abs=1e-6)
    grid.support = support
    flagged = on_support(cams, grid, P)
    k0, k1, k2 = len(subject), len(subject) + len(floor), len(subject) + len(floor) + len(underside)
    uv, _ = views[1].camera.project(floor)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    cell = np.floor(uv[inside] / grid.cs).astype(int)
    outside = np.zeros(len(floor), bool)
    outside[np.nonzero(inside)[0]] = ~grid.mask[1][cell[:, 1], cell[:, 0]]
    outside[~inside] = True
    assert outside.sum() > 400
    np.testing.assert_array_equal(flagged[k0:k1], outside)  # the floor outside the masks goes
    assert not flagged[:k0].any() and not flagged[k1:k2].any()  # the subject and its flat underside stay
    assert outside_masks(cams, grid, P)[k2:].all() and not flagged[k2:].any()  # the horn's top, outside the masks, stays
    grid.support = None
    assert not on_support(cams, grid, P).any()
    no_floor = P.take(np.r_[np.arange(k0), np.arange(k2, len(P))])
    assert find_support(cams, grid, no_floor, cfg)[0] is None  # a head: nothing level outside the masks


def test_protrusion_grows_the_surface_beyond_the_masks_on_the_surface_only() -> None:
    """`pmvs.protrude`: the plane's patches inside a mask that covers the left part of each view grow up to
    ``protrusion_px`` beyond it, on the plane (median within 0.05 footprints, 99% within 0.5); a patch 3 footprints off the surface or
    beyond the gap does not continue it (`pmvs.touching`)."""
    import dataclasses

    from sfm_face.dense.patches import Grid, Patches, Stats, footprint
    from sfm_face.dense.photo import project
    from sfm_face.dense.pmvs import protrude, touching

    base = plane_views()
    masks = [np.zeros((H, W), bool) for _ in base]
    for m in masks:
        m[20:100, 30:75] = True
    views = [dataclasses.replace(v, mask=m) for v, m in zip(base, masks, strict=True)]
    cams = Cameras.of(views)
    cfg = DenseConfig(level=0, protrusion_px=20)
    grid = Grid(views, cfg)
    u, v = np.meshgrid(np.arange(40, 74, 2.0) + 1, np.arange(30, 90, 2.0) + 1)
    on_plane = np.stack([_plane_point_seen_from(cams, 1, p, PLANE_NORMAL) for p in np.stack([u.ravel(), v.ravel()], 1)])
    n = len(on_plane)
    P = Patches(centre=on_plane, normal=np.repeat(PLANE_NORMAL[None], n, 0), ref=np.ones(n, np.int64), vstar=np.ones((n, 3), bool),
                score=np.full(n, 0.9))
    grid.rebuild(cams, P)
    out = protrude(views, cams, grid, P, cfg, two_view=True, stats=Stats())
    new = out.take(np.arange(n, len(out)))
    assert len(new) > 100
    foot = footprint(cams, new.ref, np.linalg.norm(new.centre - cams.C[new.ref], axis=1), cfg)
    off = np.abs((new.centre - PLANE_POINT) @ PLANE_NORMAL) / foot
    assert np.median(off) < 0.05 and np.quantile(off, 0.99) < 0.5 and off.max() < 2, np.quantile(off, [0.5, 0.99, 1])
    uvn, _ = project(cams, 1, new.centre[new.ref == 1])
    assert (new.ref == 1).sum() > 100
    beyond = cv2.distanceTransform((~masks[1]).astype(np.uint8), cv2.DIST_L2, 5)[np.floor(uvn[:, 1]).astype(int), np.floor(uvn[:, 0]).astype(int)]
    assert beyond.min() > 0 and beyond.max() < cfg.mask_margin_px + cfg.protrusion_px + 2 * grid.cs, (beyond.min(), beyond.max())
    f0 = footprint(cams, 1, np.linalg.norm(on_plane[:1] - cams.C[1], axis=1), cfg)[0]
    e = np.cross(PLANE_NORMAL, [0.0, 1.0, 0.0])
    e /= np.linalg.norm(e)
    edge = P.take(np.array([int(np.argmax(on_plane @ e))]))
    probe = Patches(centre=np.stack([edge.centre[0] + f0 * e, edge.centre[0] + f0 * e + 3 * f0 * PLANE_NORMAL, edge.centre[0] + 4 * f0 * e]),
                    normal=np.repeat(PLANE_NORMAL[None], 3, 0), ref=np.ones(3, np.int64), vstar=np.ones((3, 3), bool), score=np.full(3, 0.9))
    np.testing.assert_array_equal(touching(cams, P, probe, cfg), [True, False, False])


def test_protrusion_reach_follows_the_subjects_size_in_each_view() -> None:
    """The protrusion's reach beyond a mask is ``protrusion_share`` of the square root of the mask's area: a subject
    twice as large in a view (a phone filming at twice the resolution, or from half the distance) gets twice the reach
    (at 960x540 the auto masks leave out 29 px of Spot's horns, at 1920x1080 54 px; the fixed 30 px reach of before
    brought them back at the one size only). ``protrusion_px`` sets a fixed reach instead; a view without a mask gets none."""
    import dataclasses

    from sfm_face.dense.patches import Grid
    from sfm_face.dense.pmvs import protrusion_reach_cells

    base = plane_views()
    sides = (40, 80)  # mask sides in pixels: 20 and 40 cells of 2 px
    masks: list[np.ndarray | None] = []
    for side in sides:
        m = np.zeros((H, W), bool)
        m[10:10 + side, 20:20 + side] = True
        masks.append(m)
    masks.append(None)
    views = [dataclasses.replace(v, mask=m) for v, m in zip(base, masks, strict=True)]
    cfg = DenseConfig(level=0, protrusion_share=0.25)
    grid = Grid(views, cfg)
    radii = protrusion_reach_cells(grid, cfg)
    assert radii == [5, 10, 0], radii  # 0.25 x 20 cells, 0.25 x 40 cells: 10 and 20 px
    fixed = dataclasses.replace(cfg, protrusion_px=12)
    assert protrusion_reach_cells(Grid(views, fixed), fixed) == [6, 6, 0]


def test_protrusion_options_out_of_range_are_config_errors() -> None:
    from sfm_face.errors import ConfigError

    for bad in ({"protrusion_px": -1}, {"protrusion_waves": 0}, {"protrusion_share": -0.1}, {"protrusion_share": 1.5}, {"protrusion_gap_cells": 0.0}, {"zone_floor_margin": -0.1},
                {"zone_floor_tilt_deg": 90.0}, {"zone_floor_min_patches": 2}, {"zone_floor_hypotheses": 0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            DenseConfig(**bad)


def test_auto_level_counts_the_pixels_inside_the_masks(tmp_path: Path) -> None:
    """The automatic level goes by the reference pixels, an image with a mask counting those inside its mask only:
    15 views of 960x540 (7.8 MP) are at level 1 without masks, at level 0 with masks of a tenth of the frame (the
    Spot ring: 0.8 MP inside its masks); a mask missing for one image counts its whole frame."""
    import pycolmap

    from sfm_face.dense.stage import resolve_level

    W, H, N = 960, 540, 15
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[800.0, 800.0, W / 2, H / 2], camera_id=1))
    for k in range(N):
        rec.add_image_with_trivial_frame(pycolmap.Image(image_id=k + 1, name=f"p{k}.png", camera_id=1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([0.1 * k, 0.0, 0.0])))
    assert all(im.has_pose for im in rec.images.values())
    ws = Workspace(tmp_path / "ws").create()
    assert resolve_level(DenseConfig(), rec, ws).level == 1  # no masks: 7.8 MP
    ws.masks_dir.mkdir(parents=True, exist_ok=True)
    mask = np.zeros((H, W), np.uint8)
    mask[100:280, 300:588] = 255  # 180 x 288 = 51840 px, a tenth of the frame
    for k in range(N):
        cv2.imwrite(str(ws.mask_path(f"p{k}.png")), mask)
    assert resolve_level(DenseConfig(), rec, ws).level == 0  # 0.78 MP inside the masks
    assert resolve_level(DenseConfig(), rec).level == 1  # without the workspace: every pixel (fit --frames' rule)
    assert resolve_level(DenseConfig(auto_level_pixels=0.7e6), rec, ws).level == 1
    for k in range(8):
        ws.mask_path(f"p{k}.png").unlink()  # 8 whole frames (4.1 MP) + 7 masks
    assert resolve_level(DenseConfig(), rec, ws).level == 1
    assert resolve_level(DenseConfig(level=1), rec, ws).level == 1  # a level given is kept
    assert resolve_level(DenseConfig(level=0), rec).level == 0
