"""The registered images of a sparse model as texturing views, with COLMAP's distortion models.

Points are projected with the view's :class:`~sfm_face.geometry.camera.Camera` (:meth:`Camera.project`: the
numbers of ``pycolmap.Camera.img_from_cam`` for SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV), or, for the COLMAP
models without an OpenCV equivalent (fisheye, FOV), with the pycolmap camera itself, so the images are used as
captured (no resampling before the texture lookup). Pixel convention (COLMAP): the centre of the top-left pixel is
(0.5, 0.5); image coordinate u is array index u - 0.5.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera, ImageOnCamera

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class TexView(ImageOnCamera):
    """One registered image as captured: its :class:`Camera` and its colour image and mask.

    The camera's properties (``name``, ``K``, ``R``, ``t``, ``centre``, ``axis``, ``P``, ``width``, ``height``,
    ``focal``) are the view's, read-only; :meth:`project` and :meth:`pixel_rays_in_cam` apply the distortion.
    """

    camera: Camera  # pose, K (COLMAP pixels), size; its distortion when the model is SIMPLE_RADIAL .. FULL_OPENCV
    colmap_camera: Any  # an owned pycolmap.Camera of the image: back-projection (cam_from_img), and the projection of the other models
    rgb: NDArray[np.float32]  # (H, W, 3) float32 in [0, 1]
    mask: NDArray[np.bool_] | None  # (H, W) bool subject mask, or None
    distorts: bool = True  # camera.dist is the model's distortion (False: a fisheye/FOV model, projected by colmap_camera)

    def project(self, points_in_world: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(N, 2) COLMAP image coordinates and (N,) depths of world points (N, 3) (distortion applied)."""
        if self.distorts:
            return self.camera.project(points_in_world)
        x = self.camera.points_in_cam(points_in_world)
        uv = np.asarray(self.colmap_camera.img_from_cam(x, False), np.float64).reshape(-1, 2)
        return uv, x[:, 2]

    def pixel_rays_in_cam(self) -> NDArray[np.float64]:
        """(H * W, 3) unnormalised camera-frame rays through the pixel centres (distortion removed)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        xy = np.asarray(self.colmap_camera.cam_from_img(np.stack([u.ravel(), v.ravel()], 1)), np.float64)
        return np.hstack([xy, np.ones((len(xy), 1))])


def sample_image(img: NDArray[np.float32], uv: NDArray[np.float64], *, cubic: bool = False) -> NDArray[np.float32]:
    """Lookup of an image at COLMAP coordinates (N, 2) -> (N, C); outside reads replicate the border.

    Bilinear, or with ``cubic`` bicubic (OpenCV's kernel over the 4x4 pixels around the point) clamped per channel to
    the range of the 2x2 pixels around it, so an edge (the subject's silhouette against the backdrop) never overshoots.
    """
    n = len(uv)
    if n == 0:
        return np.zeros((0, img.shape[2] if img.ndim == 3 else 1), np.float32)
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.pad((uv[:, 0] - 0.5).astype(np.float32), (0, pad)).reshape(rows, cols)
    my = np.pad((uv[:, 1] - 0.5).astype(np.float32), (0, pad)).reshape(rows, cols)
    out = cv2.remap(img, mx, my, interpolation=cv2.INTER_CUBIC if cubic else cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = out.reshape(rows * cols, -1)[:n]
    if not cubic:
        return out
    h, w = img.shape[:2]
    flat = img.reshape(h * w, -1)
    x0 = np.clip(np.floor(mx.ravel()[:n]).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(my.ravel()[:n]).astype(np.int64), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    q = flat[np.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1])]  # (4, N, C)
    return np.clip(out, q.min(0), q.max(0))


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
        try:
            camera, distorts = Camera.from_pycolmap(im), True
        except InputError:  # fisheye, FOV, ...: the pose and K here, the distortion through the pycolmap camera
            camera, distorts = Camera.from_pycolmap(im, pinhole=True), False
        views.append(TexView(camera=camera, colmap_camera=cam, rgb=(bgr[:, :, ::-1].astype(np.float32) / 255.0), mask=mask,
                             distorts=distorts))
    if not views:
        raise InputError(f"{images_dir}: the sparse model has no registered images; rerun `sfm-face sparse`")
    return views
