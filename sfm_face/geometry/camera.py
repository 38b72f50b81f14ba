"""Cameras: the ``cam_from_world`` pose and the one conversion of COLMAP's intrinsics into OpenCV's.

Conventions (docs/conventions.md): ``cam_from_world`` = (R, t) maps world points into the camera,
x_cam = R x_world + t; the camera centre is ``C = -R^T t``. COLMAP puts the centre of the first pixel at
(0.5, 0.5), OpenCV at (0, 0): the same camera has ``cx_opencv = cx_colmap - 0.5`` (and cy), the focal
lengths and distortion coefficients are the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError


@dataclass(frozen=True, kw_only=True)
class CameraPose:
    """One camera's ``cam_from_world`` pose (and optional intrinsics matrix, in the convention of its source)."""

    R: NDArray[np.float64]  # (3, 3) rotation cam_from_world
    t: NDArray[np.float64]  # (3,) translation cam_from_world
    K: NDArray[np.float64] | None = None  # (3, 3) intrinsics, when known

    @property
    def centre(self) -> NDArray[np.float64]:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t


# COLMAP camera model -> (index of fx, of fy (None: fx), of cx, of cy, indices of the OpenCV distortion
# coefficients k1, k2, p1, p2, k3, k4, k5, k6 in COLMAP's params, in that order)
_COLMAP_MODELS: dict[str, tuple[int, int | None, int, int, tuple[int, ...]]] = {
    "SIMPLE_PINHOLE": (0, None, 1, 2, ()),
    "PINHOLE": (0, 1, 2, 3, ()),
    "SIMPLE_RADIAL": (0, None, 1, 2, (3,)),
    "RADIAL": (0, None, 1, 2, (3, 4)),
    "OPENCV": (0, 1, 2, 3, (4, 5, 6, 7)),
    "FULL_OPENCV": (0, 1, 2, 3, (4, 5, 6, 7, 8, 9, 10, 11)),
}


def opencv_from_colmap(model: str, params: NDArray[np.float64] | list[float], where: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(K, dist) in OpenCV's convention of a COLMAP camera: pixel centres at integers (cx, cy 0.5 lower), and the
    distortion coefficients (k1, k2, p1, p2, k3) (5,), or (k1, k2, p1, p2, k3, k4, k5, k6) (8,) for FULL_OPENCV.

    Args:
        model: COLMAP's model name (``camera.model.name``).
        params: its parameters (``camera.params``).
        where: the file or model named in the error.
    Raises:
        InputError: a model without an OpenCV equivalent here (fisheye and the like), or the wrong parameter count.
    """
    spec = _COLMAP_MODELS.get(model)
    if spec is None:
        raise InputError(f"{where}: COLMAP camera model {model} is not supported here; undistort the images or use one of "
                         f"{', '.join(_COLMAP_MODELS)}")
    p = np.asarray(params, np.float64).ravel()
    ifx, ify, icx, icy, idist = spec
    need = max((ifx, ify or 0, icx, icy, *idist)) + 1
    if len(p) != need:
        raise InputError(f"{where}: a {model} camera has {need} parameters, this one {len(p)}; check cameras.txt")
    fx = p[ifx]
    fy = p[ify] if ify is not None else fx
    K = np.array([[fx, 0.0, p[icx] - 0.5], [0.0, fy, p[icy] - 0.5], [0.0, 0.0, 1.0]])
    dist = np.zeros(8 if len(idist) > 5 else 5)
    dist[: len(idist)] = p[list(idist)]
    return K, dist


def colmap_from_opencv(K: NDArray[np.float64], dist: NDArray[np.float64]) -> tuple[str, list[float]]:
    """(model, params) of the COLMAP camera of an OpenCV (K, dist): the inverse of :func:`opencv_from_colmap`.

    ``dist`` (k1, k2, p1, p2[, k3, k4, k5, k6]) gives OPENCV when k3..k6 are 0 (or absent), else FULL_OPENCV.
    """
    d = np.zeros(8)
    d[: len(dist)] = np.asarray(dist, np.float64).ravel()[:8]
    params = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]
    if np.any(d[4:]):
        return "FULL_OPENCV", params + [float(v) for v in d]
    return "OPENCV", params + [float(v) for v in d[:4]]
