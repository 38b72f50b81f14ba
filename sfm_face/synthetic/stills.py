"""Ground-truth still captures: N virtual phones photograph a textured mesh at one instant.

On-disk layout written by `render_stills(mesh_path, out_dir, config)`:

    out_dir/
      images/phone1.png ... phoneN.png   8-bit RGB renders
      gt/cameras.txt                     COLMAP text, one PINHOLE camera per phone (id k)
      gt/images.txt                      COLMAP text, image k = phonek.png, cam_from_world
      gt/points3D.txt                    empty
      gt/mesh_world.ply                  the subject in the world frame (vertex colours)
      gt/mesh_subject.ply                the subject in its own (file) frame
      gt/visibility.npz                  surface samples and which camera sees them
      gt/scene.json                      world_from_subject, shading and config values
      gt/board.json                      with a board (`StillsConfig.board`): its corners in the world

`visibility.npz` (no pickle) holds `points_in_world` (P, 3) float64, `normals_in_world`
(P, 3), `albedo` (P, 3) float32 in [0, 1] (texture colour at the point), `shaded` (P, 3)
float32 in [0, 1] (the noise-free rendered colour of the point), `face_ids` (P,),
`barycentrics` (P, 2) and `visible` (P, N) bool: in the image, front-facing, not occluded.

Camera and pixel conventions are those of COLMAP; see `sfm_face.synthetic.camera`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError
from sfm_face.geometry.camera import Camera
from sfm_face.synthetic.board import Board, BoardConfig, place_board, write_board_json
from sfm_face.synthetic.camera import (
    PhoneRigConfig,
    make_phone_arc,
    write_colmap_model,
)
from sfm_face.synthetic.mesh import (
    DetailConfig,
    TexturedMesh,
    load_mesh,
    sample_surface,
    transform_points,
    with_detail,
    write_ply,
)
from sfm_face.synthetic.render import RenderConfig, RenderScene, lambert, make_backdrop, visibility

logger = logging.getLogger(__name__)

SPOT_YAW_DEG = 180.0  # Keenan Crane's Spot (cow.obj) faces -z in its file; turn it to face +z


@dataclass(frozen=True, kw_only=True)
class StillsConfig:
    """Options of `render_stills`."""

    rig: PhoneRigConfig = field(default_factory=PhoneRigConfig)  # phones and their cameras
    render: RenderConfig = field(default_factory=RenderConfig)  # shading, noise, backdrop
    detail: DetailConfig | None = field(default_factory=DetailConfig)  # None: texture as is
    subject_yaw_deg: float | None = None  # turn about +y so the face looks at +z; None: 180
    # for a file named cow.obj (Spot), else 0
    texture: str | None = None  # image replacing the mesh's own texture (mesh needs UVs); None: the mesh's
    board: BoardConfig | None = None  # a printed ChArUco board beside the subject (gt/board.json); None: none
    num_surface_samples: int = 100_000  # P, ground-truth surface points in visibility.npz
    seed: int = 0  # seed of sensor noise and surface sampling


@dataclass(frozen=True, kw_only=True)
class SubjectSetup:
    """Everything shared by stills and videos: the mesh, its rest pose, the phones, the scene."""

    mesh: TexturedMesh  # the subject in its file frame, detail texture baked in
    world_from_subject_rest: NDArray[np.float64]  # (4, 4) centre at the origin, face to +z
    cameras: list[Camera]  # the phones, left to right
    scene: RenderScene  # ray-casting scene with the backdrop
    board: Board | None = None  # the printed board beside the subject, or None


def rotation_y(angle_deg: float) -> NDArray[np.float64]:
    """(4, 4) rotation about +y (yaw) by `angle_deg`, right-handed."""
    a = math.radians(angle_deg)
    out = np.eye(4)
    out[0, 0], out[0, 2], out[2, 0], out[2, 2] = math.cos(a), math.sin(a), -math.sin(a), math.cos(a)
    return out


def rotation_x(angle_deg: float) -> NDArray[np.float64]:
    """(4, 4) rotation about +x (pitch) by `angle_deg`, right-handed."""
    a = math.radians(angle_deg)
    out = np.eye(4)
    out[1, 1], out[1, 2], out[2, 1], out[2, 2] = math.cos(a), -math.sin(a), math.sin(a), math.cos(a)
    return out


def prepare_subject(
    mesh_path: Path | str,
    *,
    rig: PhoneRigConfig,
    render: RenderConfig,
    detail: DetailConfig | None,
    subject_yaw_deg: float | None,
    texture: Path | str | None = None,
    board: BoardConfig | None = None,
) -> SubjectSetup:
    """Load the mesh, centre and orient it, place the phones and build the scene.

    The rest pose puts the centre of the subject's bounding box at the world origin and turns
    it by `subject_yaw_deg` about +y; the floor of the backdrop touches the subject's lowest
    point; the distance of the phones is chosen from the subject's height (see
    `make_phone_arc`).

    Args:
        mesh_path: The mesh file.
        rig: Phone options.
        render: Render options.
        detail: Detail texture options, or None.
        subject_yaw_deg: Yaw of the rest pose in degrees, or None for the default (see
            `StillsConfig`).
        texture: Optional image replacing the mesh's texture.
        board: A printed board to stand beside the subject (`sfm_face.synthetic.board.place_board`), or None.

    Returns:
        The setup.
    """
    mesh_path = Path(mesh_path)
    mesh = with_detail(load_mesh(mesh_path, texture=texture), detail)
    if subject_yaw_deg is None:
        subject_yaw_deg = SPOT_YAW_DEG if mesh_path.name.lower() == "cow.obj" else 0.0
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    centre = 0.5 * (lo + hi)
    shift = np.eye(4)
    shift[:3, 3] = -centre
    rest = rotation_y(subject_yaw_deg) @ shift
    in_world = transform_points(rest, mesh.vertices)
    height = float(in_world[:, 1].max() - in_world[:, 1].min())
    radius = float(np.linalg.norm(in_world, axis=1).max())
    if height <= 0:
        raise InputError(f"{mesh_path}: the mesh has no vertical extent; check its up axis (+y)")
    cameras = make_phone_arc(rig, subject_height=height)
    distance = float(np.linalg.norm(cameras[0].centre))
    if distance <= radius:
        raise ConfigError(
            f"camera distance {distance:.3g} is inside the subject (radius {radius:.3g}); "
            "lower fill_fraction or raise distance"
        )
    floor_y = float(in_world[:, 1].min())
    low = min(float(c.centre[1]) for c in cameras)
    if render.backdrop and low <= floor_y:
        raise ConfigError(
            f"a phone stands at height {low:.3g}, below the backdrop floor {floor_y:.3g}; "
            "lower height_jitter"
        )
    backdrop = None
    if render.backdrop:
        backdrop = make_backdrop(
            half_size=render.backdrop_scale * max(distance, radius),
            floor_y=floor_y,
            tile=render.backdrop_tile * distance,
            texture_px=render.backdrop_texture_px,
            seed=render.seed,
        )
    if board is None:
        scene = RenderScene(mesh, render, backdrop=backdrop)
        return SubjectSetup(
            mesh=mesh, world_from_subject_rest=rest, cameras=cameras, scene=scene
        )
    axis_radius = 1.05 * float(np.linalg.norm(in_world[:, [0, 2]], axis=1).max())  # 5%: a nod tilts it a little
    placed = place_board(board, cameras, subject_radius=axis_radius, floor_y=floor_y)
    scene = RenderScene(mesh, render, backdrop=backdrop, board=placed, board_supersample=board.supersample)
    return SubjectSetup(mesh=mesh, world_from_subject_rest=rest, cameras=cameras, scene=scene, board=placed)


def write_png(path: Path, rgb: NDArray[np.uint8]) -> None:
    """Write an RGB image atomically (temporary name, then rename).

    Args:
        path: Output .png file.
        rgb: (H, W, 3) uint8 RGB.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise InputError(f"{path}: cannot write image; check that the folder is writable")
    tmp.replace(path)


def phone_names(n: int) -> list[str]:
    """Names phone1..phoneN."""
    return [f"phone{k + 1}" for k in range(n)]


def render_stills(mesh_path: Path | str, out_dir: Path | str, config: StillsConfig) -> Path:
    """Render N phone photos of the mesh at one instant, with ground truth (see module doc).

    Args:
        mesh_path: Textured mesh (OBJ+MTL, PLY with vertex colours, glTF).
        out_dir: Output folder (created; existing files are overwritten).
        config: Options.

    Returns:
        out_dir.
    """
    out_dir = Path(out_dir)
    if config.num_surface_samples < 1:
        raise ConfigError(
            f"num_surface_samples={config.num_surface_samples}: need at least 1; use e.g. 100000"
        )
    t0 = time.perf_counter()
    setup = prepare_subject(
        mesh_path,
        rig=config.rig,
        render=config.render,
        detail=config.detail,
        subject_yaw_deg=config.subject_yaw_deg,
        texture=config.texture,
        board=config.board,
    )
    world_from_subject = setup.world_from_subject_rest
    names = phone_names(len(setup.cameras))
    rng = np.random.default_rng(config.seed)
    t1 = time.perf_counter()
    for cam, name in zip(setup.cameras, names, strict=True):
        img = setup.scene.render(cam, world_from_subject, rng=rng)
        write_png(out_dir / "images" / f"{name}.png", img)
    t2 = time.perf_counter()
    gt = out_dir / "gt"
    write_colmap_model(setup.cameras, [f"{n}.png" for n in names], gt)
    write_ply(setup.mesh, gt / "mesh_world.ply", target_from_subject=world_from_subject)
    write_ply(setup.mesh, gt / "mesh_subject.ply")
    write_visibility(setup, world_from_subject, gt / "visibility.npz", config=config)
    write_scene_json(gt / "scene.json", setup, world_from_subject, config)
    if setup.board is not None:
        write_board_json(gt / "board.json", setup.board)
    logger.info(
        "rendered %d stills in %.2f s (setup %.2f s), ground truth in %.2f s",
        len(names),
        t2 - t1,
        t1 - t0,
        time.perf_counter() - t2,
    )
    return out_dir


def write_visibility(
    setup: SubjectSetup,
    world_from_subject: NDArray[np.float64],
    path: Path,
    *,
    config: StillsConfig,
) -> Path:
    """Sample the surface, test visibility in every camera and save `visibility.npz`.

    Args:
        setup: The subject setup.
        world_from_subject: (4, 4) pose at which the images were rendered.
        path: Output .npz file.
        config: Options (sample count, seed, shading).

    Returns:
        path.
    """
    samples = sample_surface(setup.mesh, config.num_surface_samples, seed=config.seed + 1)
    points = transform_points(world_from_subject, samples.points)
    normals = samples.normals @ world_from_subject[:3, :3].T
    setup.scene.set_pose(world_from_subject)
    vis = visibility(points, normals, setup.cameras, setup.scene)
    shaded = lambert(samples.albedo, normals, config.render)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(
        tmp,
        points_in_world=points,
        normals_in_world=normals,
        albedo=samples.albedo,
        shaded=shaded,
        face_ids=samples.face_ids,
        barycentrics=samples.barycentrics,
        visible=vis,
    )
    tmp.replace(path)
    logger.info("visibility: %d points, seen by %s cameras on average", len(points), vis.sum(1).mean())
    return path


def _jsonable(obj: object) -> object:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def write_scene_json(
    path: Path,
    setup: SubjectSetup,
    world_from_subject: NDArray[np.float64],
    config: object,
) -> Path:
    """Write the scene description (poses, distance, config) as JSON.

    Args:
        path: Output file.
        setup: The subject setup.
        world_from_subject: (4, 4) pose of the stills (or the rest pose for videos).
        config: The stage config (a dataclass), recorded verbatim.

    Returns:
        path.
    """
    doc = {
        "world_frame": "right-handed, +y up, subject centre at origin, subject faces +z",
        "camera_convention": "COLMAP/OpenCV: x right, y down, z forward; pixel centres at i+0.5",
        "world_from_subject": world_from_subject,
        "world_from_subject_rest": setup.world_from_subject_rest,
        "cameras": [
            {
                "name": name,
                "cam_from_world": cam.cam_from_world,
                "K": cam.K,
                "width": cam.width,
                "height": cam.height,
            }
            for name, cam in zip(phone_names(len(setup.cameras)), setup.cameras, strict=True)
        ],
        "config": asdict(config),  # type: ignore[call-overload]
    }
    if doc["config"].get("board", 0) is None:  # type: ignore[attr-defined]
        del doc["config"]["board"]  # type: ignore[attr-defined]  # captures without a board: the scene.json they always had
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(doc), indent=1))
    return path
