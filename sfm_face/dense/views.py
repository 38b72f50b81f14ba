"""Registered images of a sparse model, undistorted to pinhole, with grey pyramids and masks.

Pixel convention (COLMAP): the centre of the top-left pixel is (0.5, 0.5); a point at COLMAP
coordinate u is sampled at array index u - 0.5. At pyramid level L (each level halves the
image with ``cv2.pyrDown``) the same point has coordinate u / 2^L.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera, ImageOnCamera
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)

_PINHOLE = {"PINHOLE", "SIMPLE_PINHOLE"}


@dataclass(frozen=True, kw_only=True)
class View(ImageOnCamera):
    """One registered image in the pinhole frame: its :class:`Camera` (undistorted: no distortion) and its images.

    The camera's properties (``name``, ``K``, ``R``, ``t``, ``centre``, ``axis``, ``P``, ``width``, ``height``,
    ``focal``, ``project``) are the view's, read-only.
    """

    camera: Camera  # the pinhole camera of the undistorted image: K in COLMAP pixels, cam_from_world, size of rgb
    pyramid: list[NDArray[np.float32]]  # grey images (H_L, W_L) float32 in [0, 255], level 0 first
    rgb: NDArray[np.uint8]  # (H, W, 3) colour image (undistorted)
    mask: NDArray[np.bool_] | None  # (H, W) subject mask, or None

    def __post_init__(self) -> None:
        if (self.rgb.shape[1], self.rgb.shape[0]) != self.camera.size:
            raise InputError(f"{self.camera.name}: image {self.rgb.shape[1]}x{self.rgb.shape[0]} but camera "
                             f"{self.camera.width}x{self.camera.height}; build the camera at the image's size")


#: Number of leading focal/centre parameters of the COLMAP models with distortion (the rest are coefficients).
_FOCAL_AND_CENTRE = {"SIMPLE_RADIAL": 3, "RADIAL": 3, "SIMPLE_RADIAL_FISHEYE": 3, "RADIAL_FISHEYE": 3, "OPENCV": 4, "FULL_OPENCV": 4,
                     "OPENCV_FISHEYE": 4, "THIN_PRISM_FISHEYE": 4}


def pinhole_maps(camera: object) -> tuple[NDArray[np.float64], NDArray[np.float32], NDArray[np.float32]] | None:
    """Undistortion maps from a COLMAP camera with distortion to a pinhole with the same f, c and size.

    Args:
        camera: a pycolmap.Camera.
    Returns:
        (K (3, 3), map_x (H, W) float32, map_y (H, W) float32) for ``cv2.remap`` (array-index
        convention), or None when the model has no distortion.
    """
    model = camera.model.name  # type: ignore[attr-defined]
    K = np.array(camera.calibration_matrix(), np.float64)  # type: ignore[attr-defined]
    if model in _PINHOLE or not np.any(np.asarray(camera.params)[_FOCAL_AND_CENTRE.get(model, 3):]):  # type: ignore[attr-defined]
        return None  # no distortion (or all its coefficients 0: few views keep them at 0): the image as it is
    w, h = int(camera.width), int(camera.height)  # type: ignore[attr-defined]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    rays = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
    uv = np.asarray(camera.img_from_cam(rays, False), np.float64)  # type: ignore[attr-defined]
    mx = (uv[:, 0] - 0.5).reshape(h, w).astype(np.float32)
    my = (uv[:, 1] - 0.5).reshape(h, w).astype(np.float32)
    return K, mx, my


def load_views(workspace: Workspace, rec: object, *, levels: int, mask_margin_px: int = 0) -> tuple[list[View], dict[int, int]]:
    """Undistort every registered image of ``rec`` to pinhole and build its grey pyramid.

    Args:
        workspace: the workspace (images in ``images/``, optional masks in ``masks/``).
        rec: pycolmap.Reconstruction.
        levels: pyramid levels to build (>= 1).
        mask_margin_px: masks are grown by this many pixels (a mask is the subject's outline; the
            dense stage looks a little beyond it).
    Returns:
        The views (sorted by name) and a map image_id -> view index.
    Raises:
        InputError: an image file is missing or unreadable.
    """
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)  # type: ignore[attr-defined]
    maps_cache: dict[int, tuple[NDArray[np.float64], NDArray[np.float32], NDArray[np.float32]] | None] = {}
    views: list[View] = []
    index: dict[int, int] = {}
    for im in images:
        path = workspace.images_dir / im.name
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.exists() else None
        if bgr is None:
            raise InputError(f"{path}: image of the sparse model missing or unreadable; restore it or rerun sparse")
        cam = im.camera
        if (bgr.shape[1], bgr.shape[0]) != (cam.width, cam.height):
            raise InputError(
                f"{path}: {bgr.shape[1]}x{bgr.shape[0]} but the model says {cam.width}x{cam.height}; rerun sparse"
            )
        if im.camera_id not in maps_cache:
            maps_cache[im.camera_id] = pinhole_maps(cam)
        maps = maps_cache[im.camera_id]
        mask = read_mask(workspace.mask_path(im.name), bgr.shape[:2])
        if mask is not None and mask_margin_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * mask_margin_px + 1, 2 * mask_margin_px + 1))
            mask = cv2.dilate(mask.astype(np.uint8), k) > 0
        if maps is not None:  # the pinhole keeps the camera's K (pinhole_maps), so the view's camera is its pinhole part
            _, mx, my = maps
            bgr = cv2.remap(bgr, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            if mask is not None:
                mask = cv2.remap(mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
        grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
        pyr = [grey]
        for _ in range(levels - 1):
            pyr.append(cv2.pyrDown(pyr[-1]))
        index[im.image_id] = len(views)
        views.append(View(camera=Camera.from_pycolmap(im, pinhole=True), pyramid=pyr, rgb=bgr[:, :, ::-1].copy(), mask=mask))
    return views, index


def read_mask(path: Path, shape: tuple[int, ...]) -> NDArray[np.bool_] | None:
    """The mask at ``path`` (True inside), or None when there is none; an unreadable one, or one not of ``shape`` (h, w), is an InputError."""
    if not path.exists():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"{path}: unreadable mask; replace it with an 8-bit PNG or delete it")
    if m.shape != shape[:2]:
        raise InputError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, image is {shape[1]}x{shape[0]}; resize the mask")
    return m > 0
