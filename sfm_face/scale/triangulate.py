"""Multi-view triangulation of image points with known cameras, and the plane a view's rays hit (pure numpy/OpenCV).

Every function works on many points at once: observations are rows ``(point index, camera, pixel)``, and the
per-point sums of the normal equations are gathered with ``np.add.at``.

Triangulation (Hartley & Zisserman 2004, 12.2 and 12.5): the point nearest every observation's ray in the
least-squares sense, ``sum_i (I - d_i d_i^T)(X - C_i) = 0``, then Gauss-Newton on the reprojection error in pixels
(the error scaled by each camera's focal length). Observations further than a threshold from their point are
dropped and the points triangulated again.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera


def normalised_points(camera: Camera, pixels: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 2) undistorted normalised image coordinates (x/z, y/z in the camera frame) of pixels (N, 2).

    Args:
        camera: The camera (its K in COLMAP's pixels, OpenCV's distortion).
        pixels: (N, 2) pixels in COLMAP's convention (the first pixel's centre at (0.5, 0.5)).
    """
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    if len(px) == 0:
        return np.zeros((0, 2))
    if not np.any(camera.dist):
        K = camera.K
        return np.stack([(px[:, 0] - K[0, 2] - K[0, 1] * (px[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)  # to convergence, not OpenCV's fixed 5 steps
    out = cv2.undistortPoints((px - 0.5).reshape(-1, 1, 2), camera.K_opencv, camera.dist, criteria=criteria)
    return np.asarray(out, np.float64).reshape(-1, 2)


def _check(point: NDArray[np.int64], cam: NDArray[np.int64], xy: NDArray[np.float64]) -> None:
    if point.ndim != 1 or cam.shape != point.shape or xy.shape != (len(point), 2):
        raise InputError(f"triangulation needs (M,) point and camera indices and (M, 2) coordinates, got {point.shape}, {cam.shape}, {xy.shape}")


def triangulate(cameras: list[Camera], point: NDArray[np.int64], cam: NDArray[np.int64], xy: NDArray[np.float64], num_points: int,
                *, iterations: int = 10) -> NDArray[np.float64]:
    """(P, 3) world points from their observations (NaN where a point has fewer than 2).

    Args:
        cameras: The cameras the observations index.
        point: (M,) the point of each observation, in [0, num_points).
        cam: (M,) the camera of each observation.
        xy: (M, 2) undistorted normalised coordinates (:func:`normalised_points`).
        num_points: P.
        iterations: Gauss-Newton steps on the reprojection error.
    """
    point, cam, xy = np.asarray(point, np.int64), np.asarray(cam, np.int64), np.asarray(xy, np.float64)
    _check(point, cam, xy)
    R = np.array([c.R for c in cameras]).reshape(-1, 3, 3)[cam]  # (M, 3, 3)
    t = np.array([c.t for c in cameras]).reshape(-1, 3)[cam]
    f = np.array([c.focal for c in cameras])[cam]
    centres = -np.einsum("mji,mj->mi", R, t)
    d = np.einsum("mji,mj->mi", R, np.hstack([xy, np.ones((len(xy), 1))]))  # ray directions in the world
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.zeros((num_points, 3, 3))
    b = np.zeros((num_points, 3))
    np.add.at(A, point, proj)
    np.add.at(b, point, np.einsum("mij,mj->mi", proj, centres))
    count = np.bincount(point, minlength=num_points)
    ok = count >= 2
    X = np.full((num_points, 3), np.nan)
    if not ok.any():
        return X
    A_ok = A[ok] + 1e-12 * np.eye(3)[None]
    X[ok] = np.linalg.solve(A_ok, b[ok][:, :, None])[:, :, 0]
    for _ in range(iterations):
        xc = np.einsum("mij,mj->mi", R, X[point]) + t
        z = xc[:, 2]
        r = f[:, None] * (xc[:, :2] / z[:, None] - xy)  # pixels
        # d(x/z, y/z)/dX = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]] R, times f
        J = np.zeros((len(point), 2, 3))
        J[:, 0] = (R[:, 0] - (xc[:, 0] / z)[:, None] * R[:, 2]) / z[:, None]
        J[:, 1] = (R[:, 1] - (xc[:, 1] / z)[:, None] * R[:, 2]) / z[:, None]
        J *= f[:, None, None]
        H = np.zeros((num_points, 3, 3))
        g = np.zeros((num_points, 3))
        np.add.at(H, point, np.einsum("mki,mkj->mij", J, J))
        np.add.at(g, point, np.einsum("mki,mk->mi", J, r))
        H_ok = H[ok] + 1e-9 * np.eye(3)[None]
        step = np.linalg.solve(H_ok, g[ok][:, :, None])[:, :, 0]
        X[ok] -= step
        if np.max(np.abs(step)) < 1e-12 * max(1.0, float(np.nanmax(np.abs(X)))):
            break
    return X


def reprojection_errors(cameras: list[Camera], X: NDArray[np.float64], point: NDArray[np.int64], cam: NDArray[np.int64],
                        xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M,) reprojection error in pixels of each observation (the normalised error times the focal length; inf behind
    the camera or where the point is NaN)."""
    R = np.array([c.R for c in cameras]).reshape(-1, 3, 3)[cam]
    t = np.array([c.t for c in cameras]).reshape(-1, 3)[cam]
    f = np.array([c.focal for c in cameras])[cam]
    xc = np.einsum("mij,mj->mi", R, X[point]) + t
    with np.errstate(divide="ignore", invalid="ignore"):
        err = f * np.linalg.norm(xc[:, :2] / xc[:, 2:3] - xy, axis=1)
    return np.where((xc[:, 2] > 0) & np.isfinite(err), err, np.inf)


def picked_point(name: str, pixels: dict[str, NDArray[np.float64]], cameras: dict[str, Camera], *, what: str, path: Path,
                 max_error_px: float) -> tuple[NDArray[np.float64], float, list[Camera]]:
    """One point a user picked in 2+ registered images (the scale's ``--scale-points``, the fit's landmarks).

    Args:
        name: The point's name (for messages).
        pixels: image name -> (2,) pixel (COLMAP coordinates) in that image.
        cameras: image name -> its registered camera.
        what: What the point is called in messages (``point``, ``landmark``).
        path: The file the pixels came from (for messages).
        max_error_px: Largest RMS reprojection error accepted.

    Returns:
        (3,) the point in COLMAP's frame, its RMS reprojection error (px), and the cameras of ``pixels`` in order.

    Raises:
        InputError: an image that is not registered, or pixels that do not meet in one point.
    """
    missing = [n for n in pixels if n not in cameras]
    if missing:
        raise InputError(f"{path}: {what} {name!r}: image {missing[0]!r} is not registered in sparse/0; pick the {what} in registered images")
    cams = [cameras[n] for n in pixels]
    xy = np.concatenate([normalised_points(c, pixels[n].reshape(1, 2)) for c, n in zip(cams, pixels, strict=True)])
    idx = np.zeros(len(cams), np.int64)
    cam = np.arange(len(cams), dtype=np.int64)
    X = triangulate(cams, idx, cam, xy, 1)
    rms = float(np.sqrt(np.mean(reprojection_errors(cams, X, idx, cam, xy) ** 2)))
    if not np.isfinite(rms) or rms > max_error_px:
        raise InputError(f"{path}: {what} {name!r}: its pixels do not meet in one 3D point (reprojection {rms:.1f} px > "
                         f"{max_error_px:g}); pick the same spot in every image")
    return X[0], rms, cams


def triangulate_robust(cameras: list[Camera], point: NDArray[np.int64], cam: NDArray[np.int64], xy: NDArray[np.float64], num_points: int,
                       *, max_error_px: float, rounds: int = 3) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`triangulate`, dropping observations further than ``max_error_px`` from their point and triangulating again.

    Returns:
        (P, 3) points (NaN where fewer than 2 observations were kept) and (M,) which observations were kept.
    """
    keep = np.ones(len(point), bool)
    X = np.full((num_points, 3), np.nan)
    for _ in range(rounds):
        X = triangulate(cameras, point[keep], cam[keep], xy[keep], num_points)
        err = reprojection_errors(cameras, X, point, cam, xy)
        new = keep & (err <= max_error_px)
        # an observation with a large error drags its point: drop only the worst of each point per round
        worst = np.zeros(num_points)
        np.maximum.at(worst, point[keep], np.where(np.isfinite(err[keep]), err[keep], 1e30))
        drop = keep & ~new & (err >= worst[point])
        if not drop.any():
            break
        keep = keep & ~drop
    X = triangulate(cameras, point[keep], cam[keep], xy[keep], num_points)
    keep &= reprojection_errors(cameras, X, point, cam, xy) <= max_error_px
    counts = np.bincount(point[keep], minlength=num_points)
    X[counts < 2] = np.nan
    return X, keep


def intersect_plane(camera: Camera, xy: NDArray[np.float64], origin: NDArray[np.float64], normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) world points where the rays of normalised coordinates ``xy`` (N, 2) of ``camera`` meet the plane through
    ``origin`` (3,) with ``normal`` (3,) (NaN for rays parallel to it)."""
    d = np.hstack([xy, np.ones((len(xy), 1))]) @ camera.R  # world directions: R^T [x, y, 1]
    c = camera.centre
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((origin - c) @ normal) / (d @ normal)
    return c + s[:, None] * d
