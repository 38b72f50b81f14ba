"""The registered images of a sparse model as texturing views, with COLMAP's distortion models.

Points are projected with the COLMAP camera itself (``pycolmap.Camera.img_from_cam``: SIMPLE_RADIAL,
OPENCV, ...), so the images are used as captured (no resampling before the texture lookup).
Pixel convention (COLMAP): the centre of the top-left pixel is (0.5, 0.5); image coordinate u is
array index u - 0.5.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class TexView:
    """One registered image.

    Attributes:
        name: image name.
        R: (3, 3) rotation cam_from_world.
        t: (3,) translation cam_from_world.
        focal: mean focal length in pixels (for the resolution weight).
        width, height: image size.
        rgb: (H, W, 3) float32 in [0, 1].
        mask: (H, W) bool subject mask, or None.
        camera: the pycolmap.Camera (projection with distortion).
    """

    name: str
    R: NDArray[np.float64]
    t: NDArray[np.float64]
    focal: float
    width: int
    height: int
    rgb: NDArray[np.float32]
    mask: NDArray[np.bool_] | None
    camera: object

    @property
    def centre(self) -> NDArray[np.float64]:
        """(3,) camera centre in the world."""
        return -self.R.T @ self.t

    def project(self, points_in_world: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(N, 2) COLMAP image coordinates and (N,) depths of world points (distortion applied)."""
        p = np.asarray(points_in_world, np.float64)
        # explicit products: (N, 3) @ (3, 3) through BLAS is several times slower for tall thin arrays
        x = p[:, 0:1] * self.R[:, 0] + p[:, 1:2] * self.R[:, 1] + p[:, 2:3] * self.R[:, 2] + self.t
        uv = np.asarray(self.camera.img_from_cam(x, False), np.float64).reshape(-1, 2)  # type: ignore[attr-defined]
        return uv, x[:, 2]

    def pixel_rays_in_cam(self) -> NDArray[np.float64]:
        """(H * W, 3) unnormalised camera-frame rays through the pixel centres (distortion removed)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        xy = np.asarray(self.camera.cam_from_img(np.stack([u.ravel(), v.ravel()], 1)), np.float64)  # type: ignore[attr-defined]
        return np.hstack([xy, np.ones((len(xy), 1))])


def sample_image(img: NDArray[np.float32], uv: NDArray[np.float64]) -> NDArray[np.float32]:
    """Bilinear lookup of an image at COLMAP coordinates (N, 2) -> (N, C); outside reads replicate the border."""
    n = len(uv)
    if n == 0:
        return np.zeros((0, img.shape[2] if img.ndim == 3 else 1), np.float32)
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.pad((uv[:, 0] - 0.5).astype(np.float32), (0, pad)).reshape(rows, cols)
    my = np.pad((uv[:, 1] - 0.5).astype(np.float32), (0, pad)).reshape(rows, cols)
    out = cv2.remap(img, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def load_views(images_dir: Path, rec: object, masks_dir: Path | None = None) -> list[TexView]:
    """Every registered image of ``rec`` (pycolmap.Reconstruction) read from ``images_dir``, sorted by name.

    Raises:
        InputError: an image is missing, unreadable or of the wrong size.
    """
    import pycolmap

    views = []
    for im in sorted((i for i in rec.images.values() if i.has_pose), key=lambda i: i.name):  # type: ignore[attr-defined]
        path = images_dir / im.name
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.exists() else None
        if bgr is None:
            raise InputError(f"{path}: image of the sparse model missing or unreadable; restore it or rerun sparse")
        # an owned copy: im.camera points into `rec`, which may be freed before the views are used
        cam = pycolmap.Camera(model=im.camera.model, width=im.camera.width, height=im.camera.height, params=im.camera.params)
        if (bgr.shape[1], bgr.shape[0]) != (cam.width, cam.height):
            raise InputError(f"{path}: {bgr.shape[1]}x{bgr.shape[0]} but the model says {cam.width}x{cam.height}; rerun sparse")
        mask = None
        if masks_dir is not None and (masks_dir / f"{im.name}.png").exists():
            m = cv2.imread(str(masks_dir / f"{im.name}.png"), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != bgr.shape[:2]:
                raise InputError(f"{masks_dir / (im.name + '.png')}: unreadable or wrong-size mask; fix or delete it")
            mask = m > 0
        m4 = np.asarray(im.cam_from_world().matrix(), np.float64)
        K = np.asarray(cam.calibration_matrix(), np.float64)
        views.append(TexView(
            name=im.name, R=m4[:, :3], t=m4[:, 3], focal=float(0.5 * (K[0, 0] + K[1, 1])), width=int(cam.width),
            height=int(cam.height), rgb=(bgr[:, :, ::-1].astype(np.float32) / 255.0), mask=mask, camera=cam,
        ))
    if not views:
        raise InputError(f"{images_dir}: the sparse model has no registered images; rerun `sfm-face sparse`")
    return views
