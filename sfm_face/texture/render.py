"""Render a textured mesh from a view (ray casting, triangle id + barycentrics -> UV -> texel) and PSNR.

Used to check the texture: rendered from each input camera, the textured mesh should reproduce
the input image on the subject. One ray per pixel centre, lens distortion undone with the COLMAP
camera (``cam_from_img``); bilinear texture lookup (:func:`sfm_face.geometry.sample_texture`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfm_face.geometry.sampling import sample_texture
from sfm_face.texture.bake import raycasting_scene
from sfm_face.texture.views import TexView


@dataclass(frozen=True, kw_only=True)
class Rendered:
    """The textured mesh seen from one view (the pixels ``[::stride, ::stride]``, (H', W') = ceil((H, W) / stride))."""

    image: NDArray[np.float32]  # (H', W', 3) in [0, 1], 0 where nothing is hit
    hit: NDArray[np.bool_]  # (H', W') the ray meets the mesh
    front: NDArray[np.bool_]  # (H', W') ... and its first face is met from the front (counter-clockwise = outside): what a
    # single-sided viewer (glTF's default) draws; a hit from behind looks into the mesh through an opening in it

    def window(self, rows: slice, cols: slice) -> Rendered:
        """The same render, cut to ``rows`` and ``cols`` of its pixels."""
        return Rendered(image=self.image[rows, cols], hit=self.hit[rows, cols], front=self.front[rows, cols])


def render_view(vertices: NDArray[np.float64], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
                texture: NDArray[np.float32], view: TexView, *, scene: object | None = None, stride: int = 1) -> Rendered:
    """Render the mesh from ``view``: colour, hits and front-facing hits.

    Args:
        vertices: (V, 3).
        triangles: (F, 3).
        corner_uvs: (F, 3, 2) OBJ UVs.
        texture: (H, W, 3) float32 in [0, 1].
        view: the camera.
        scene: RaycastingScene of the mesh (built when None).
        stride: render every ``stride``-th pixel of every ``stride``-th row only (the pixels ``[::stride, ::stride]``
            of the full render, for a quicker PSNR).
    """
    import open3d as o3d

    scene = scene or raycasting_scene(vertices, triangles)
    d_cam = view.pixel_rays_in_cam()
    h, w = view.height, view.width
    if stride > 1:
        d_cam = d_cam.reshape(h, w, 3)[::stride, ::stride].reshape(-1, 3)
        h, w = -(-h // stride), -(-w // stride)
    d = d_cam @ view.R  # world_from_cam rotation is R^T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.empty((len(d), 6), np.float32)
    rays[:, :3] = view.centre
    rays[:, 3:] = d
    hit = scene.cast_rays(o3d.core.Tensor(rays))  # type: ignore[attr-defined]
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(hit["t_hit"].numpy())
    b = hit["primitive_uvs"].numpy().astype(np.float64)[ok]
    c = corner_uvs[prim[ok]]
    uv = (1.0 - b[:, 0:1] - b[:, 1:2]) * c[:, 0] + b[:, 0:1] * c[:, 1] + b[:, 1:2] * c[:, 2]
    img = np.zeros((len(d), 3), np.float32)
    img[ok] = sample_texture(texture, uv)
    front = np.zeros(len(d), bool)
    front[ok] = np.einsum("ij,ij->i", hit["primitive_normals"].numpy()[ok], d[ok]) < 0  # the face's winding normal
    return Rendered(image=img.reshape(h, w, 3), hit=ok.reshape(h, w), front=front.reshape(h, w))


def render_textured(vertices: NDArray[np.float64], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
                    texture: NDArray[np.float32], view: TexView, *, scene: object | None = None,
                    stride: int = 1) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """:func:`render_view`'s (H', W', 3) image and (H', W') hit mask."""
    r = render_view(vertices, triangles, corner_uvs, texture, view, scene=scene, stride=stride)
    return r.image, r.hit


def psnr(a: NDArray[np.floating], b: NDArray[np.floating], mask: NDArray[np.bool_]) -> float:
    """PSNR in dB of two [0, 1] images inside ``mask`` (H, W), peak 1 (= 255 in 8 bits); inf if identical."""
    if not mask.any():
        return float("nan")
    diff = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[mask]
    mse = float(np.mean(diff**2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))
