"""A small CPU ray caster (Open3D / Embree) for textured meshes in front of a textured backdrop.

One ray per pixel through the pixel centre (COLMAP coordinates (i + 0.5, j + 0.5), see
`sfm_face.synthetic.camera`). The first hit gives a triangle and barycentrics; the albedo is a
bilinear texture lookup at the interpolated UV; shading is Lambert with an ambient term,

    colour = albedo * (ambient + (1 - ambient) * max(0, n . l)),

with n the interpolated vertex normal and l the unit direction towards a distant light, all in
the world frame (values in [0, 1], 8-bit sRGB codes are treated as linear). The backdrop is an
inward-facing box (barn walls, straw floor) shaded with |n . l|. Gaussian sensor noise of
`noise_sigma` 8-bit levels is added before rounding to uint8.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
from numpy.typing import NDArray

from sfm_face.geometry.camera import Camera
from sfm_face.synthetic.board import Board
from sfm_face.synthetic.mesh import (
    TexturedMesh,
    albedo_at,
    interpolate_normals,
    sample_texture,
    transform_points,
    vertex_normals,
)
from sfm_face.synthetic.procedural import barn_texture, straw_texture

logger = logging.getLogger(__name__)

SUBJECT_GEOMETRY = 0  # geometry id of the subject in a `RenderScene`


@dataclass(frozen=True, kw_only=True)
class RenderConfig:
    """Shading, noise and backdrop of the renderer."""

    ambient: float = 0.35  # ambient fraction of the light; keeps back-lit parts textured
    light_dir_in_world: tuple[float, float, float] = (0.4, 0.8, 0.6)  # towards the light (normalised)
    noise_sigma: float = 2.0  # std of additive Gaussian sensor noise in 8-bit levels
    backdrop: bool = True  # whether to surround the scene with a textured box (barn)
    backdrop_scale: float = 2.5  # box half-size as a multiple of the camera distance
    backdrop_tile: float = 5.0  # texture tile size as a multiple of the camera distance; one
    # tile per wall (2 x backdrop_scale): a repeating texture gives SfM false matches between walls
    backdrop_texture_px: int = 2048  # side of the procedural wall/floor textures
    background_rgb: tuple[float, float, float] = (0.5, 0.55, 0.6)  # colour of rays that miss
    seed: int = 0  # seed of the backdrop textures


def lambert(
    albedo: NDArray[np.float32],
    normals_in_world: NDArray[np.float64],
    config: RenderConfig,
) -> NDArray[np.float32]:
    """Shaded colour of surface points (see module docstring).

    Args:
        albedo: (N, 3) float32 in [0, 1].
        normals_in_world: (N, 3) unit normals.
        config: Shading options (ambient, light direction).

    Returns:
        (N, 3) float32 colours in [0, 1] before noise.
    """
    light = np.asarray(config.light_dir_in_world, np.float64)
    light = light / np.linalg.norm(light)
    ndl = np.clip(normals_in_world @ light, 0.0, None).astype(np.float32)
    return albedo * (config.ambient + (1.0 - config.ambient) * ndl)[:, None]


@dataclass(frozen=True, kw_only=True)
class Backdrop:
    """An inward-facing textured box around the scene."""

    vertices: NDArray[np.float64]  # (V, 3) in the world frame
    triangles: NDArray[np.int64]  # (F, 3)
    corner_uvs: NDArray[np.float64]  # (F, 3, 2) UVs in texture tiles (wrapping)
    face_normals: NDArray[np.float64]  # (F, 3) unit normals pointing into the box
    is_floor: NDArray[np.bool_]  # (F,) floor triangles use the floor texture
    wall_texture: NDArray[np.float32]  # (H, W, 3)
    floor_texture: NDArray[np.float32]  # (H, W, 3)


def make_backdrop(
    *, half_size: float, floor_y: float, tile: float, texture_px: int, seed: int
) -> Backdrop:
    """Build a box of side 2 * half_size centred on the y axis with its floor at `floor_y`.

    Args:
        half_size: Half the side of the box.
        floor_y: World height of the floor (the subject's lowest point).
        tile: World size of one texture tile.
        texture_px: Side of the procedural textures in pixels.
        seed: Seed of the textures.

    Returns:
        The backdrop (12 triangles).
    """
    s = half_size
    y0, y1 = floor_y, floor_y + 2 * s
    quads = [  # four corners counter-clockwise seen from inside, and the inward normal
        ([(-s, y0, -s), (s, y0, -s), (s, y1, -s), (-s, y1, -s)], (0, 0, 1)),  # back wall z=-s
        ([(s, y0, s), (-s, y0, s), (-s, y1, s), (s, y1, s)], (0, 0, -1)),  # front wall z=+s
        ([(-s, y0, s), (-s, y0, -s), (-s, y1, -s), (-s, y1, s)], (1, 0, 0)),  # left wall x=-s
        ([(s, y0, -s), (s, y0, s), (s, y1, s), (s, y1, -s)], (-1, 0, 0)),  # right wall x=+s
        ([(-s, y0, s), (s, y0, s), (s, y0, -s), (-s, y0, -s)], (0, 1, 0)),  # floor
        ([(-s, y1, -s), (s, y1, -s), (s, y1, s), (-s, y1, s)], (0, -1, 0)),  # ceiling
    ]
    verts: list[tuple[float, float, float]] = []
    tris: list[tuple[int, int, int]] = []
    uvs: list[list[tuple[float, float]]] = []
    normals: list[tuple[int, int, int]] = []
    floor: list[bool] = []
    n_side = 2 * s / tile
    for qi, (corners, normal) in enumerate(quads):
        # Each wall starts at its own (irrational) place in the texture, so no two walls look alike.
        du, dv = (qi * 0.6180339887) % 1.0, (qi * 0.4142135624) % 1.0
        quad_uv = [(du, dv), (du + n_side, dv), (du + n_side, dv + n_side), (du, dv + n_side)]
        base = len(verts)
        verts.extend(corners)
        for a, b, c in ((0, 1, 2), (0, 2, 3)):
            tris.append((base + a, base + b, base + c))
            uvs.append([quad_uv[a], quad_uv[b], quad_uv[c]])
            normals.append(normal)
            floor.append(qi >= 4)
    wall_texture, floor_texture = _backdrop_textures(texture_px, seed)
    return Backdrop(
        vertices=np.asarray(verts, np.float64),
        triangles=np.asarray(tris, np.int64),
        corner_uvs=np.asarray(uvs, np.float64),
        face_normals=np.asarray(normals, np.float64),
        is_floor=np.asarray(floor, bool),
        wall_texture=wall_texture,
        floor_texture=floor_texture,
    )


@functools.lru_cache(maxsize=1)
def _backdrop_textures(texture_px: int, seed: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The backdrop's wall (:func:`barn_texture`, ``seed``) and floor (:func:`straw_texture`, ``seed + 7``) textures, read
    only: made once per process for the last size and seed (2 x 48 MB kept at 2048 px). They cost ~1.9 s of CPU at 2048
    px, and every capture rendered with the same render options has the same two (the test suite renders ~20)."""
    wall = barn_texture(texture_px, seed=seed)
    floor = straw_texture(texture_px, seed=seed + 7)
    wall.flags.writeable = False
    floor.flags.writeable = False
    return wall, floor


_STATIC_VIEWS_KEPT = 4  # cameras whose static part `RenderScene.render` keeps (a video renders one phone at a time)


@dataclass(frozen=True, kw_only=True)
class _StaticView:
    """What one camera sees of the static scene."""

    rays: NDArray[np.float32]  # (H * W, 6) its pixel rays (`pixel_rays`)
    t_hit: NDArray[np.float32]  # (H * W,) distance to the backdrop or board along each ray; inf where none
    colour: NDArray[np.float32]  # (H * W, 3) their shaded colour in [0, 1]; the background colour where none


def pixel_rays(camera: Camera) -> NDArray[np.float32]:
    """One ray per pixel centre, in the world frame, row-major.

    Args:
        camera: The camera.

    Returns:
        (H * W, 6) float32 rays (origin xyz, unit direction xyz) for Open3D.
    """
    w, h = camera.width, camera.height
    K = camera.K  # a pinhole: the distortion is not rendered
    xs = (np.arange(w, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
    d_cam = np.empty((h, w, 3), np.float64)
    d_cam[..., 0] = xs[None, :]
    d_cam[..., 1] = ys[:, None]
    d_cam[..., 2] = 1.0
    d_cam = d_cam.reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    r = camera.R
    rays = np.empty((h * w, 6), np.float32)
    rays[:, :3] = camera.centre
    rays[:, 3:] = d_cam @ r  # world_from_cam rotation is R^T: d_world = R^T d_cam
    return rays


class RenderScene:
    """The subject (posed by `world_from_subject`) plus an optional static backdrop.

    The subject's vertices are transformed to the world and the Embree scene is rebuilt for
    each pose (a few milliseconds for 20k triangles).
    """

    def __init__(
        self,
        mesh: TexturedMesh,
        config: RenderConfig,
        *,
        backdrop: Backdrop | None,
        board: Board | None = None,
        board_supersample: int = 4,
    ) -> None:
        """Prepare a scene.

        Args:
            mesh: The subject in its own frame.
            config: Render options.
            backdrop: The static backdrop in the world frame, or None for a plain background.
            board: A static printed board in the world frame (`sfm_face.synthetic.board`), or None.
            board_supersample: Rays per pixel side on the board.
        """
        self.mesh = mesh
        self._rest_mesh = mesh  # what set_subject_vertices(None) goes back to
        self.config = config
        self.backdrop = backdrop
        self.board = board
        self.board_supersample = board_supersample
        # Embree numbers the geometries in the order they are added: subject, backdrop, board
        self.board_geometry = SUBJECT_GEOMETRY + 1 + (backdrop is not None)
        self.normals_in_subject = vertex_normals(mesh.vertices, mesh.triangles)
        self._tri_subject = o3c.Tensor(mesh.triangles.astype(np.uint32))
        self._world_from_subject: NDArray[np.float64] | None = None
        self._scene: o3d.t.geometry.RaycastingScene | None = None
        # For `render`: the subject alone at its last pose, and each recent camera's static part
        self._subject_pose: NDArray[np.float64] | None = None
        self._subject_scene: o3d.t.geometry.RaycastingScene | None = None
        self._subject_vertices: NDArray[np.float64] | None = None
        self._subject_source: NDArray[np.float64] | None = None  # the mesh vertices they were posed from
        self._static_views: dict[bytes, _StaticView] = {}

    def set_subject_vertices(self, vertices: NDArray[np.float64] | None) -> None:
        """Deform the subject: (V, 3) its vertices in its own frame at this instant (`sfm_face.synthetic.deform`), the
        normals recomputed; None: back to the rest mesh. The next render or pose rebuilds the subject's scene."""
        rest = self._rest_mesh
        self.mesh = rest if vertices is None else dataclasses.replace(rest, vertices=np.asarray(vertices, np.float64))
        self.normals_in_subject = vertex_normals(self.mesh.vertices, self.mesh.triangles)
        self._world_from_subject = None  # set_pose caches by pose only

    def set_pose(self, world_from_subject: NDArray[np.float64]) -> None:
        """Move the subject; rebuilds the ray-casting scene if the pose changed.

        Args:
            world_from_subject: (4, 4) rigid transform.
        """
        if self._world_from_subject is not None and np.array_equal(
            self._world_from_subject, world_from_subject
        ):
            return
        scene = o3d.t.geometry.RaycastingScene()
        v = transform_points(world_from_subject, self.mesh.vertices).astype(np.float32)
        gid = scene.add_triangles(o3c.Tensor(v), self._tri_subject)
        assert gid == SUBJECT_GEOMETRY
        board_id = self._add_static(scene)
        assert self.board is None or board_id == self.board_geometry
        self._scene = scene
        self._world_from_subject = np.array(world_from_subject, np.float64)

    def _add_static(self, scene: o3d.t.geometry.RaycastingScene) -> int:
        """Add the backdrop, then the board, to ``scene``; returns the board's geometry id (-1: no board)."""
        if self.backdrop is not None:
            scene.add_triangles(
                o3c.Tensor(self.backdrop.vertices.astype(np.float32)),
                o3c.Tensor(self.backdrop.triangles.astype(np.uint32)),
            )
        if self.board is None:
            return -1
        bv, bt = self.board.triangles_in_world()
        return int(scene.add_triangles(o3c.Tensor(bv.astype(np.float32)), o3c.Tensor(bt.astype(np.uint32))))

    def cast(self, rays: NDArray[np.float32]) -> dict[str, NDArray]:
        """Cast rays into the current scene.

        Args:
            rays: (N, 6) float32 rays in the world frame.

        Returns:
            Open3D's result as numpy arrays: t_hit (N,), geometry_ids (N,), primitive_ids (N,),
            primitive_uvs (N, 2).
        """
        if self._scene is None:
            raise RuntimeError("RenderScene.set_pose must be called before casting")
        res = self._scene.cast_rays(o3c.Tensor(rays))
        return {k: res[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs")}

    def render(
        self,
        camera: Camera,
        world_from_subject: NDArray[np.float64],
        *,
        rng: np.random.Generator | None,
        gain: float = 1.0,
    ) -> NDArray[np.uint8]:
        """Render one image.

        The static part (backdrop and board: the phones stand still) is cast and shaded once per camera and
        kept for the next frames (:meth:`_static_view`); each frame casts only the pixels inside the bounding
        box of the subject's projected vertices against the subject alone, and the subject wins where its hit
        is nearer than the static one. That is the first hit of the whole scene, at about a third of the cost
        of casting every pixel against it (a 960x540 video frame: 0.18 s of rays and 0.13 s of backdrop shading
        per frame before).

        Args:
            camera: The camera.
            world_from_subject: (4, 4) pose of the subject.
            rng: Noise generator; None renders without sensor noise.
            gain: Factor on the radiance before noise (exposure x light level; a flash).

        Returns:
            (H, W, 3) uint8 RGB image.
        """
        static = self._static_view(camera)
        out = static.colour.copy()
        box = self._subject_box(camera, world_from_subject)
        if box is not None:
            (c0, r0), (c1, r1) = box
            idx = (np.arange(r0, r1, dtype=np.int64)[:, None] * camera.width + np.arange(c0, c1)[None, :]).ravel()
            scene = self._posed_subject(world_from_subject)
            res = scene.cast_rays(o3c.Tensor(static.rays[idx]))
            t_hit = res["t_hit"].numpy()
            near = np.flatnonzero(t_hit < static.t_hit[idx])
            if near.size:
                subj = idx[near]
                f = res["primitive_ids"].numpy()[near].astype(np.int64)
                b = res["primitive_uvs"].numpy()[near].astype(np.float64)
                alb = albedo_at(self.mesh, f, b)
                nrm = interpolate_normals(self.normals_in_subject, self.mesh.triangles, f, b)
                nrm = nrm @ world_from_subject[:3, :3].T
                out[subj] = lambert(alb, nrm, self.config)

        img = out.reshape(camera.height, camera.width, 3)
        img *= 255.0 * gain
        if rng is not None and self.config.noise_sigma > 0:
            noise = rng.standard_normal(img.shape, dtype=np.float32)
            noise *= self.config.noise_sigma
            img += noise
        img += 0.5
        np.clip(img, 0.0, 255.0, out=img)
        return img.astype(np.uint8)

    def _static_view(self, camera: Camera) -> _StaticView:
        """The camera's rays, and the first hit and shaded colour of the static scene (backdrop, board) along
        them: computed once per camera, the last few kept."""
        key = b"".join(
            np.ascontiguousarray(a, np.float64).tobytes()
            for a in (camera.K, camera.R, camera.t, np.asarray([camera.width, camera.height], np.float64))
        )
        view = self._static_views.get(key)
        if view is not None:
            return view
        rays = pixel_rays(camera)
        n = rays.shape[0]
        colour = np.empty((n, 3), np.float32)
        colour[:] = np.asarray(self.config.background_rgb, np.float32)
        t_hit = np.full(n, np.inf, np.float32)
        if self.backdrop is not None or self.board is not None:
            scene = o3d.t.geometry.RaycastingScene()
            board_id = self._add_static(scene)
            res = scene.cast_rays(o3c.Tensor(rays))
            t_hit = res["t_hit"].numpy().astype(np.float32)
            gid = res["geometry_ids"].numpy()
            prim = res["primitive_ids"].numpy()
            bary = res["primitive_uvs"].numpy()
            if self.backdrop is not None:
                back = np.flatnonzero(gid == 0)
                if back.size:
                    colour[back] = self._shade_backdrop(prim[back].astype(np.int64), bary[back])
            if self.board is not None:
                on_board = np.flatnonzero(gid == board_id)
                if on_board.size:
                    alb = self.board.shade_pixels(camera, on_board, self.board_supersample)
                    normal = np.broadcast_to(self.board.normal_in_world, (on_board.size, 3))
                    colour[on_board] = lambert(alb, normal, self.config)
        view = _StaticView(rays=rays, t_hit=t_hit, colour=colour)
        while len(self._static_views) >= _STATIC_VIEWS_KEPT:
            self._static_views.pop(next(iter(self._static_views)))
        self._static_views[key] = view
        return view

    def _posed_subject(self, world_from_subject: NDArray[np.float64]) -> o3d.t.geometry.RaycastingScene:
        """A ray-casting scene of the subject alone at this pose (rebuilt when the pose or the mesh changes)."""
        v = self._posed_vertices(world_from_subject)
        if self._subject_scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3c.Tensor(v.astype(np.float32)), self._tri_subject)
            self._subject_scene = scene
        return self._subject_scene

    def _posed_vertices(self, world_from_subject: NDArray[np.float64]) -> NDArray[np.float64]:
        """(V, 3) subject vertices in the world at this pose (cached with the pose)."""
        if (
            self._subject_vertices is None
            or self._subject_pose is None
            or self._subject_source is not self.mesh.vertices
            or not np.array_equal(self._subject_pose, world_from_subject)
        ):
            self._subject_vertices = transform_points(world_from_subject, self.mesh.vertices)
            self._subject_pose = np.array(world_from_subject, np.float64)
            self._subject_source = self.mesh.vertices
            self._subject_scene = None
        return self._subject_vertices

    def _subject_box(self, camera: Camera, world_from_subject: NDArray[np.float64]) -> tuple[tuple[int, int], tuple[int, int]] | None:
        """The pixels whose centres can see the subject: ((col0, row0), (col1, row1)), end-exclusive, from the
        bounding box of its projected vertices (a triangle in front of the camera projects inside its vertices'
        box); the whole image when a vertex is behind the camera; None when the box misses the image."""
        p_cam = self._posed_vertices(world_from_subject) @ camera.R.T + camera.t
        z = p_cam[:, 2]
        if not np.all(z > 0):
            return (0, 0), (camera.width, camera.height)
        uv = (p_cam[:, :2] / z[:, None]) @ camera.K[:2, :2].T + camera.K[:2, 2]  # pinhole, as the rays
        lo = np.floor(uv.min(axis=0) - 1.0)
        hi = np.ceil(uv.max(axis=0) + 1.0)
        c0, r0 = int(max(lo[0], 0)), int(max(lo[1], 0))
        c1, r1 = int(min(hi[0], camera.width)), int(min(hi[1], camera.height))
        if c1 <= c0 or r1 <= r0:
            return None
        return (c0, r0), (c1, r1)

    def _shade_backdrop(
        self, face_ids: NDArray[np.int64], bary: NDArray[np.float32]
    ) -> NDArray[np.float32]:
        """Shaded backdrop colour at (N,) hits given (N, 2) barycentrics; (N, 3) float32."""
        bd = self.backdrop
        assert bd is not None
        if not hasattr(self, "_bd_uv0"):
            c = bd.corner_uvs.astype(np.float32)
            self._bd_uv0 = c[:, 0]
            self._bd_du1 = c[:, 1] - c[:, 0]
            self._bd_du2 = c[:, 2] - c[:, 0]
            light = np.asarray(self.config.light_dir_in_world, np.float64)
            ndl = np.abs(bd.face_normals @ (light / np.linalg.norm(light)))
            amb = self.config.ambient
            self._bd_shade = (amb + (1.0 - amb) * ndl).astype(np.float32)
        uv = self._bd_uv0[face_ids]
        uv += bary[:, 0:1] * self._bd_du1[face_ids]
        uv += bary[:, 1:2] * self._bd_du2[face_ids]
        floor = bd.is_floor[face_ids]
        alb = np.empty((face_ids.size, 3), np.float32)
        iw = np.flatnonzero(~floor)
        ifl = np.flatnonzero(floor)
        alb[iw] = sample_texture(bd.wall_texture, uv[iw])
        alb[ifl] = sample_texture(bd.floor_texture, uv[ifl])
        alb *= self._bd_shade[face_ids][:, None]
        return alb


def subject_extent(mesh: TexturedMesh) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Axis-aligned bounds of the subject.

    Args:
        mesh: The mesh.

    Returns:
        (3,) minimum and (3,) maximum corner in the mesh's frame.
    """
    return mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)


def visibility(
    points_in_world: NDArray[np.float64],
    normals_in_world: NDArray[np.float64],
    cameras: list[Camera],
    scene: RenderScene,
    *,
    rel_eps: float = 1e-3,
) -> NDArray[np.bool_]:
    """Which camera sees which surface point: in the image, front-facing and not occluded.

    Occlusion is tested by casting a ray from each camera centre towards the point through
    the scene at its current pose; the point is seen when the first hit is on the subject no
    closer than `(1 - rel_eps)` times the point's distance.

    Args:
        points_in_world: (P, 3) points on the subject's surface.
        normals_in_world: (P, 3) their outward unit normals.
        cameras: N cameras.
        scene: The scene, already posed so the points lie on its subject surface.
        rel_eps: Relative depth tolerance of the occlusion test.

    Returns:
        (P, N) bool matrix.
    """
    p = points_in_world.shape[0]
    vis = np.zeros((p, len(cameras)), bool)
    for k, cam in enumerate(cameras):
        uv, z = cam.project(points_in_world)
        inside = (
            (z > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < cam.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < cam.height)
        )
        c = cam.centre
        to_cam = c[None, :] - points_in_world
        dist = np.linalg.norm(to_cam, axis=1)
        front = np.einsum("ij,ij->i", normals_in_world, to_cam) > 0
        cand = np.flatnonzero(inside & front)
        if cand.size == 0:
            continue
        d = -to_cam[cand] / dist[cand, None]
        rays = np.empty((cand.size, 6), np.float32)
        rays[:, :3] = c
        rays[:, 3:] = d
        hit = scene.cast(rays)
        seen = (hit["geometry_ids"] == SUBJECT_GEOMETRY) & (
            hit["t_hit"] >= dist[cand] * (1.0 - rel_eps)
        )
        vis[cand[seen], k] = True
    return vis
