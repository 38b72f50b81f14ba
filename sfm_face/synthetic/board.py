"""A printed ChArUco board standing beside the subject (``sfm-face synth --board``): the truth of the scale stage.

The board is a textured plane in the world frame, static (in a video the subject turns, the board stays with
the phones and the barn). Its print is OpenCV's own (``CharucoBoard.generateImage``) with a white paper margin;
sizes are millimetres, turned into scene units by ``mm_per_unit`` (1000: the mesh is in metres, as the sample
head; Spot read as metres is 1.69 m tall).

Board frame (OpenCV's ChArUco object points, millimetres): origin at the top-left corner of the squares, x along
the width, y down the height, z = x cross y into the board; the printed face looks along -z. In the world::

    x_world = origin_in_world + R_world_from_board @ (x_board_mm / mm_per_unit)

Placement (:func:`place_board`): standing upright on the floor beside the subject, clear of the vertical cylinder
about the subject's axis that holds it (its largest horizontal radius, 5% more for a nod: a subject turning
about the vertical never touches the board), facing the phones' mean centre. A few positions (left or right
side, nearer or farther forward) are tried; the first that every phone sees whole (all four corners inside the
frame, the lines of sight clear of the cylinder, the face within 60 degrees of them) is kept, else the one most
phones see. Fewer than two is a ConfigError: the scale stage needs two views.

A board pixel is rendered as the mean of ``supersample`` x ``supersample`` rays through its area, each intersected
with the board's plane in closed form: a camera integrates light over its pixel, and an aliased checker would move
the corners OpenCV finds by a tenth of a pixel.

``gt/board.json`` (:func:`write_board_json`): ``source`` (the `--scale` value that names the board),
``mm_per_unit``, ``origin_in_world``, ``R_world_from_board``, ``corner_ids`` (N,), ``corners_in_world`` (N, 3) scene
units, ``corners_mm`` (N, 3) board frame, and ``seen_by`` (the phones that see the whole board at the rest pose).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError
from sfm_face.geometry.camera import Camera
from sfm_face.geometry.sampling import sample_texture
from sfm_face.scale.spec import BoardSpec

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class BoardConfig:
    """A board to render into a synthetic capture."""

    spec: BoardSpec  # the printed board: squares, markers (mm), dictionary (sfm_face.scale.spec)
    mm_per_unit: float = 1000.0  # millimetres per scene (mesh) unit: 1000 for a mesh in metres (the sample head)
    margin_squares: float = 0.5  # white paper margin round the squares, in squares
    gap_rel: float = 0.05  # gap between the subject's cylinder and the board, share of the phone distance
    px_per_square: int = 64  # texels per square of the print (the renders' squares are 15-40 px: never magnified much)
    supersample: int = 4  # a board pixel is the mean of supersample^2 rays through it (see the module docstring)
    black: float = 0.06  # albedo of the print's black
    white: float = 0.92  # albedo of the paper
    forward_rel: tuple[float, ...] = (0.15, 0.3, 0.0, 0.45)  # board positions tried in front of the subject's centre
    # (towards the phones), shares of the phone distance, nearest first; each on the right, then on the left
    max_view_angle_deg: float = 60.0  # a phone sees the board when its face is within this of the line of sight

    def __post_init__(self) -> None:
        if not (isinstance(self.mm_per_unit, int | float) and math.isfinite(self.mm_per_unit) and self.mm_per_unit > 0):
            raise ConfigError(f"--mm-per-unit {self.mm_per_unit!r}: give the millimetres of one mesh unit (1000 for metres)")
        if self.supersample < 1 or self.px_per_square < 8:
            raise ConfigError(f"board supersample={self.supersample}, px_per_square={self.px_per_square}: need >= 1 and >= 8")


@dataclass(frozen=True, kw_only=True)
class Board:
    """A placed board: its print and where it stands."""

    spec: BoardSpec  # the printed board
    mm_per_unit: float  # millimetres per scene unit
    origin_in_world: NDArray[np.float64]  # (3,) the squares' top-left corner, scene units
    R_world_from_board: NDArray[np.float64]  # (3, 3) columns: the board's x, y, z axes in the world
    margin_mm: float  # paper margin round the squares, mm
    texture: NDArray[np.float32]  # (H, W, 3) the print with its margin, albedo in [0, 1], row 0 at the board's top
    seen_by: tuple[str, ...] = field(default=())  # phones that see the whole board (rest pose)

    @property
    def normal_in_world(self) -> NDArray[np.float64]:
        """(3,) unit normal of the printed face (towards the phones): -z of the board."""
        return -self.R_world_from_board[:, 2]

    def board_to_world(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) world points (scene units) of board-frame points (N, 3) in mm (or (N, 2) on the plane)."""
        p = np.asarray(points_mm, np.float64)
        if p.shape[1] == 2:
            p = np.hstack([p, np.zeros((len(p), 1))])
        return self.origin_in_world + (p / self.mm_per_unit) @ self.R_world_from_board.T

    def outline_mm(self) -> NDArray[np.float64]:
        """(4, 2) corners of the print with its margin, board mm, clockwise from the top-left."""
        m, w, h = self.margin_mm, self.spec.width_mm, self.spec.height_mm
        return np.array([[-m, -m], [w + m, -m], [w + m, h + m], [-m, h + m]])

    def triangles_in_world(self) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """(4, 3) vertices and (2, 3) triangles of the print (both faces are hit by Embree)."""
        return self.board_to_world(self.outline_mm()), np.array([[0, 1, 2], [0, 2, 3]], np.int64)

    def corners(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """(N,) ChArUco corner ids and (N, 3) their board coordinates in mm (OpenCV's ``getChessboardCorners``)."""
        pts = np.asarray(self.spec.board().getChessboardCorners(), np.float64).reshape(-1, 3)
        return np.arange(len(pts), dtype=np.int64), pts

    def albedo_at_mm(self, xy_mm: NDArray[np.float64]) -> NDArray[np.float32]:
        """(N, 3) albedo of board points (N, 2) in mm (the paper beyond the margin)."""
        m = self.margin_mm
        u = (xy_mm[:, 0] + m) / (self.spec.width_mm + 2 * m)
        v = 1.0 - (xy_mm[:, 1] + m) / (self.spec.height_mm + 2 * m)
        return sample_texture(self.texture, np.clip(np.stack([u, v], axis=1), 0.0, 1.0))

    def shade_pixels(self, camera: Camera, pixels: NDArray[np.int64], supersample: int) -> NDArray[np.float32]:
        """(N, 3) mean albedo over the area of pixels (N,) (row-major indices) whose centre ray hits the board.

        Each pixel is sampled by ``supersample`` x ``supersample`` rays, intersected with the board's plane.
        """
        n = len(pixels)
        if n == 0:
            return np.zeros((0, 3), np.float32)
        s = supersample
        offs = (np.arange(s) + 0.5) / s
        col = (pixels % camera.width).astype(np.float64)
        row = (pixels // camera.width).astype(np.float64)
        su = (col[:, None, None] + offs[None, None, :]).repeat(s, axis=1).reshape(n, -1)
        sv = (row[:, None, None] + offs[None, :, None]).repeat(s, axis=2).reshape(n, -1)
        K = camera.K
        xn = ((su - K[0, 2]) / K[0, 0]).ravel()
        yn = ((sv - K[1, 2]) / K[1, 1]).ravel()
        # the ray d = R^T (xn, yn, 1) (world_from_cam), written out: (M, 3) @ (3, 3) through BLAS is slow for tall arrays
        R, B = camera.R, self.R_world_from_board
        c = camera.centre
        nrm = B[:, 2]
        dn = R @ nrm  # d . n = (xn, yn, 1) . (R n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.origin_in_world - c) @ nrm) / (xn * dn[0] + yn * dn[1] + dn[2])
        # board coordinates of c + t d: B^T (c - origin) + t B^T R^T (xn, yn, 1)
        M = B.T @ R.T  # (3, 3)
        base = B.T @ (c - self.origin_in_world)
        bx = (base[0] + t * (M[0, 0] * xn + M[0, 1] * yn + M[0, 2])) * self.mm_per_unit
        by = (base[1] + t * (M[1, 0] * xn + M[1, 1] * yn + M[1, 2])) * self.mm_per_unit
        alb = self.albedo_at_mm(np.nan_to_num(np.stack([bx, by], axis=1)))
        return alb.reshape(n, s * s, 3).mean(axis=1).astype(np.float32)


def print_texture(spec: BoardSpec, config: BoardConfig) -> tuple[NDArray[np.float32], float]:
    """The board's print: (H, W, 3) albedo with a white margin, and that margin in mm."""
    pps = config.px_per_square
    img = spec.board().generateImage((spec.squares_x * pps, spec.squares_y * pps), marginSize=0, borderBits=1)
    margin_px = int(round(config.margin_squares * pps))
    img = cv2.copyMakeBorder(img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    alb = config.black + (config.white - config.black) * (img.astype(np.float32) / 255.0)
    return np.repeat(alb[:, :, None], 3, axis=2), margin_px * spec.square_mm / pps


def _frame_facing(centre: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3, 3) board axes in the world: the face (-z) towards ``target``, the board's y down (world -y made orthogonal)."""
    n = target - centre
    n /= np.linalg.norm(n)
    up = np.array([0.0, 1.0, 0.0]) - n[1] * n
    up /= np.linalg.norm(up)
    z = -n
    y = -up
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _sees(camera: Camera, points: NDArray[np.float64], normal: NDArray[np.float64], radius: float, max_angle_deg: float) -> bool:
    """Whether ``camera`` sees all ``points`` (N, 3): in front, inside the frame with a 3% margin, the segments to them
    clear of the vertical cylinder of ``radius`` about the y axis (seen from above: the subject at any height), and
    the face turned to it within ``max_angle_deg``."""
    uv, z = camera.project(points)
    mx, my = 0.03 * camera.width, 0.03 * camera.height
    if np.any(z <= 0) or np.any((uv[:, 0] < mx) | (uv[:, 0] > camera.width - mx) | (uv[:, 1] < my) | (uv[:, 1] > camera.height - my)):
        return False
    c = camera.centre[[0, 2]]
    d = points[:, [0, 2]] - c
    t = np.clip(-(d @ c) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
    closest = c + t[:, None] * d
    if np.any(np.linalg.norm(closest, axis=1) < radius):
        return False
    c = camera.centre
    to_cam = c - points.mean(axis=0)
    cos = float(to_cam @ normal) / float(np.linalg.norm(to_cam))
    return cos >= math.cos(math.radians(max_angle_deg))


def place_board(config: BoardConfig, cameras: list[Camera], *, subject_radius: float, floor_y: float) -> Board:
    """Stand the board beside the subject (see the module docstring).

    Args:
        config: The board and its placement options.
        cameras: The phones (world frame; the subject's centre at the origin).
        subject_radius: Largest horizontal distance of the subject from the vertical through the origin, scene units.
        floor_y: Height of the floor (the subject's lowest point), scene units.
    Returns:
        The placed board, with the phones that see it whole.
    Raises:
        ConfigError: fewer than two phones see the whole board wherever it is tried.
    """
    spec = config.spec
    texture, margin_mm = print_texture(spec, config)
    unit = config.mm_per_unit
    half_w = (spec.width_mm / 2 + margin_mm) / unit
    half_h = (spec.height_mm / 2 + margin_mm) / unit
    centres = np.array([c.centre for c in cameras])
    distance = float(np.mean(np.linalg.norm(centres, axis=1)))
    mean_centre = centres.mean(axis=0)
    side_dir = np.cross(np.array([0.0, 1.0, 0.0]), mean_centre / max(np.linalg.norm(mean_centre), 1e-12))  # right of the subject
    side_dir[1] = 0.0
    side_dir /= np.linalg.norm(side_dir)
    fwd = np.array([mean_centre[0], 0.0, mean_centre[2]])
    fwd /= max(float(np.linalg.norm(fwd)), 1e-12)
    lateral = subject_radius + config.gap_rel * distance + half_w
    best: tuple[int, Board] | None = None
    for forward in config.forward_rel:
        for side in (-1.0, 1.0):  # side_dir is the phones' right (image +x): their left first
            centre = side * lateral * side_dir + forward * distance * fwd
            centre[1] = floor_y + half_h + 0.02 * distance
            R = _frame_facing(centre, mean_centre)
            origin = centre - R @ np.array([spec.width_mm / 2, spec.height_mm / 2, 0.0]) / unit
            board = Board(spec=spec, mm_per_unit=unit, origin_in_world=origin, R_world_from_board=R, margin_mm=margin_mm, texture=texture)
            outline = board.board_to_world(np.array([[0, 0], [spec.width_mm, 0], [spec.width_mm, spec.height_mm], [0, spec.height_mm]], float))
            seen = tuple(c.name for c in cameras if _sees(c, outline, board.normal_in_world, subject_radius, config.max_view_angle_deg))
            if best is None or len(seen) > best[0]:
                best = (len(seen), Board(spec=spec, mm_per_unit=unit, origin_in_world=origin, R_world_from_board=R,
                                         margin_mm=margin_mm, texture=texture, seen_by=seen))
            if len(seen) == len(cameras):
                break
        if best is not None and best[0] == len(cameras):
            break
    assert best is not None
    if best[0] < 2:
        raise ConfigError(
            f"--board {spec.text}: wherever it stands beside the subject, {best[0]} phone(s) see it whole and the scale needs 2; "
            f"give a smaller board (it is {spec.width_mm:g} x {spec.height_mm:g} mm, {2 * half_w:.3g} x {2 * half_h:.3g} mesh units at "
            f"--mm-per-unit {unit:g}), a narrower --arc or a longer --distance"
        )
    logger.info("board %s beside the subject, seen whole by %s", spec.text, ", ".join(best[1].seen_by))
    return best[1]


def write_board_json(path: Path, board: Board) -> Path:
    """``gt/board.json`` (see the module docstring)."""
    ids, mm = board.corners()
    doc = {
        "source": f"board:{board.spec.text}",
        "mm_per_unit": board.mm_per_unit,
        "frame": "board: OpenCV ChArUco object points in mm (origin at the squares' top-left corner, x along the width, "
                 "y down); x_world = origin_in_world + R_world_from_board @ (x_board_mm / mm_per_unit)",
        "origin_in_world": board.origin_in_world.tolist(),
        "R_world_from_board": board.R_world_from_board.tolist(),
        "corner_ids": ids.tolist(),
        "corners_mm": mm.tolist(),
        "corners_in_world": board.board_to_world(mm).tolist(),
        "seen_by": list(board.seen_by),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))
    return path
