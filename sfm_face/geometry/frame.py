"""The model frame: the similarity ``model_from_colmap`` that puts the subject upright, centred and (when scaled) in mm.

A sparse model comes out in COLMAP's frame: its origin, axes and unit are whatever the first image pair gave
(world up is -Y on the demo, so Y-up viewers show the head upside down). The mesh and texture stages write
their outputs in the **model frame** instead (docs/conventions.md, "The model frame"):

- the origin at the subject's centre (the subject stage's box, else the mesh stage's crop box);
- **+Y up**: the direction the phones agree is up. Phones stand upright (tripods, hands), so each one's image
  x axis (row 0 of its ``cam_from_world`` rotation) is horizontal whatever its tilt towards the subject, and
  up is the direction orthogonal to all of them (the least eigenvector of ``sum x x^T``, signed by the mean
  of ``-R[1, :]``, the phones' mean image up). When the x axes are nearly parallel (phones side by side,
  all facing one way: ``FrameConfig.min_axes_spread``) that is ill-determined, and the mean image up with its
  component along the mean x axis removed is used. A large plane found below the subject (a floor: RANSAC on the sparse points, accepted
  only when clearly found, :func:`find_floor`) refines it;
- **+Z forward**: from the subject towards the phones' mean centre, made orthogonal to up (the face looks at
  the phones); when the phones stand all around the subject (their mean centre is near it), towards the
  first phone;
- **+X = Y x Z** (right-handed);
- the unit: millimetres when ``WS/scale.json`` gives ``mm_per_unit``, else COLMAP's (arbitrary).

``x_model = s * R @ x_colmap + t``; ``WS/orientation.json`` records s, R, t, the units and how each axis was
found. ``sparse/0`` (and ``dense/``) stay in COLMAP's frame: other tools read them.

    from sfm_face.geometry import frame
    model_from_colmap = frame.load(workspace)            # Similarity, or None before `sfm-face mesh`
    colmap_from_model = model_from_colmap.inverse()
    vertices_in_colmap = colmap_from_model.apply(vertices_in_model)

This module is on the geometry floor: it imports nothing of ours but the errors; the mesh stage estimates the
frame and writes the JSON through the workspace's atomic writer.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError

#: Bumped when orientation.json changes meaning.
FORMAT = 1

#: The file name in the workspace (``Workspace.orientation_path``).
ORIENTATION_NAME = "orientation.json"


@dataclass(frozen=True, kw_only=True)
class Similarity:
    """A similarity ``x_b = s * R @ x_a + t`` (name instances by frame: ``model_from_colmap``)."""

    s: float  # scale, > 0
    R: NDArray[np.float64]  # (3, 3) rotation, det +1
    t: NDArray[np.float64]  # (3,) translation

    def __post_init__(self) -> None:
        R, t = np.asarray(self.R, np.float64), np.asarray(self.t, np.float64)
        if R.shape != (3, 3) or t.shape != (3,):
            raise InputError(f"similarity: R (3, 3) and t (3,) expected, got {R.shape} and {t.shape}")
        if not (math.isfinite(self.s) and self.s > 0 and np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise InputError(f"similarity: scale {self.s!r} must be finite and > 0, R and t finite")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError("similarity: R is not a rotation (orthonormal, det +1)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "s", float(self.s))

    @classmethod
    def identity(cls) -> Similarity:
        return cls(s=1.0, R=np.eye(3), t=np.zeros(3))

    def apply(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """``s R p + t`` of (N, 3) points (or one (3,) point)."""
        p = np.asarray(points, np.float64)
        if p.shape[-1:] != (3,) or p.ndim > 2:
            raise InputError(f"similarity.apply: points (N, 3) or (3,) expected, got shape {p.shape}")
        return self.s * (p @ self.R.T) + self.t

    def apply_directions(self, directions: NDArray[np.floating]) -> NDArray[np.float64]:
        """``R d`` of (N, 3) directions or normals (no scale, no translation)."""
        d = np.asarray(directions, np.float64)
        if d.shape[-1:] != (3,) or d.ndim > 2:
            raise InputError(f"similarity.apply_directions: (N, 3) or (3,) expected, got shape {d.shape}")
        return d @ self.R.T

    def inverse(self) -> Similarity:
        """``a_from_b`` of this ``b_from_a``: ``x_a = R^T (x_b - t) / s``."""
        return Similarity(s=1.0 / self.s, R=self.R.T.copy(), t=-(self.R.T @ self.t) / self.s)

    def compose(self, other: Similarity) -> Similarity:
        """``self ∘ other``: ``c_from_a`` of ``self`` = c_from_b and ``other`` = b_from_a."""
        return Similarity(s=self.s * other.s, R=self.R @ other.R, t=self.s * (self.R @ other.t) + self.t)

    @property
    def matrix(self) -> NDArray[np.float64]:
        """(4, 4) homogeneous ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.s * self.R
        m[:3, 3] = self.t
        return m

    def as_dict(self) -> dict[str, Any]:
        return {"s": self.s, "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Similarity:
        """From ``{"s": float, "R": 3x3, "t": 3}``; a rotation rounded in the file (printed with fewer digits than ours,
        which round-trip exactly) is re-orthonormalised."""
        R = np.asarray(data["R"], np.float64)
        if R.shape == (3, 3):
            off = float(np.abs(R @ R.T - np.eye(3)).max())
            if 1e-12 < off < 1e-6:
                U, _, Vt = np.linalg.svd(R)
                R = U @ Vt
        return cls(s=float(data["s"]), R=R, t=np.asarray(data["t"], np.float64))


@dataclass(frozen=True, kw_only=True)
class FrameConfig:
    """How the model frame is found (defaults measured on the demo and synthetic captures, docs/surface.md)."""

    min_axes_spread: float = 0.1  # the phones' image x axes fix up when the middle eigenvalue of sum(x x^T) / C is at
    # least this: two phones 37 degrees apart or more (sin^2 of half their angle); the demo's 4-phone 90 degree arc gives
    # 0.28, two phones side by side 0. Below it a phone's roll would tilt up by about 1/sin(spread) times itself: the
    # mean image up (roll removed) is used instead
    floor: bool = True  # refine up by a floor plane when one is clearly found below the subject
    floor_threshold_rel: float = 0.01  # a floor point lies within this share of the median camera-to-subject
    # distance of the plane (1 cm at 1 m)
    floor_min_points: int = 50  # at least this many sparse points on the plane
    floor_min_share: float = 0.1  # ... and at least this share of the sparse points (a large plane)
    floor_min_extent_rel: float = 0.3  # its points spread over at least this share of the camera distance in
    # both directions of the plane (a floor, not a shelf or a strip of ground)
    floor_max_tilt_deg: float = 15.0  # the plane's normal within this angle of the cameras' up (phones do not
    # stand on a slope steeper than this, and walls are at 90 degrees)
    floor_min_drop_rel: float = 0.05  # the subject's centre stands at least this share of the camera distance above it
    floor_iterations: int = 400  # RANSAC hypotheses (three points each)
    floor_max_points: int = 20000  # points scored per hypothesis (a seeded subsample of larger clouds)
    forward_min_rel: float = 0.1  # the phones' mean centre must lie this share of their distance off the subject's
    # vertical to give +Z; nearer (phones all around) +Z points at the first phone
    seed: int = 0  # seed of the RANSAC sampling

    def __post_init__(self) -> None:
        checks = {"min_axes_spread": (0.0, 0.5), "floor_threshold_rel": (1e-6, 1.0), "floor_min_share": (0.0, 1.0),
                  "floor_min_extent_rel": (0.0, 100.0), "floor_max_tilt_deg": (0.0, 89.0), "floor_min_drop_rel": (0.0, 100.0),
                  "forward_min_rel": (0.0, 1.0)}
        for name, (lo, hi) in checks.items():
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"FrameConfig.{name} {v!r}: give a number from {lo:g} to {hi:g}")
        for name in ("floor_min_points", "floor_iterations", "floor_max_points"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 3):
                raise ConfigError(f"FrameConfig.{name} {v!r}: give a whole number of 3 or more")


@dataclass(frozen=True, kw_only=True)
class FloorPlane:
    """A plane ``n . x = d`` found below the subject (COLMAP's frame), with its support."""

    normal: NDArray[np.float64]  # (3,) unit, pointing up (towards the cameras)
    offset: float  # d of n . x = d
    inliers: int  # sparse points within the threshold
    share: float  # inliers / points
    extent_rel: tuple[float, float]  # 5-95% spread of the inliers along two in-plane axes / camera distance
    drop_rel: float  # height of the subject's centre above the plane / camera distance
    tilt_deg: float  # angle between its normal and the cameras' up

    def as_dict(self) -> dict[str, Any]:
        return {"normal": self.normal.tolist(), "offset": self.offset, "inliers": self.inliers, "share": round(self.share, 4),
                "extent_rel": [round(e, 4) for e in self.extent_rel], "drop_rel": round(self.drop_rel, 4),
                "tilt_deg": round(self.tilt_deg, 3)}


@dataclass(frozen=True, kw_only=True)
class Orientation:
    """The model frame and how it was found (what ``WS/orientation.json`` holds)."""

    model_from_colmap: Similarity  # x_model = s R x_colmap + t
    units: str  # "mm" (scale.json given) or "colmap" (the sparse model's arbitrary unit)
    scale: dict[str, Any] | None  # scale.json's content, or None
    centre_in_colmap: NDArray[np.float64]  # (3,) the subject's centre, the model's origin
    centre_from: str  # where the centre came from
    up_in_colmap: NDArray[np.float64]  # (3,) unit, the model's +Y
    up_from: str  # "camera x axes", "camera y axes" or "floor plane"
    up_estimates: dict[str, list[float] | None]  # every estimate of up (COLMAP's frame): camera_y_axes, camera_x_axes, floor
    floor: FloorPlane | None  # the floor plane when found
    floor_why: str  # why the floor was (not) used
    forward_in_colmap: NDArray[np.float64]  # (3,) unit, the model's +Z
    forward_from: str  # "phones' mean centre", "first phone" or "none"
    cameras: int  # registered cameras used

    def as_dict(self) -> dict[str, Any]:
        """The JSON of ``WS/orientation.json``."""
        est = {k: None if v is None else [round(float(x), 9) for x in v] for k, v in self.up_estimates.items()}
        return {
            "format_version": FORMAT,
            "frame": "model_from_colmap: x_model = s * R @ x_colmap + t (x_colmap in the frame of sparse/0)",
            **self.model_from_colmap.as_dict(),
            "units": self.units,
            "scale": self.scale,
            "centre_in_colmap": self.centre_in_colmap.tolist(),
            "centre_from": self.centre_from,
            "up_in_colmap": self.up_in_colmap.tolist(),
            "up_from": self.up_from,
            "up_estimates": est,
            "up_angles_deg": {k: None if v is None else round(angle_deg(np.asarray(v), self.up_in_colmap), 4) for k, v in est.items()},
            "floor": None if self.floor is None else self.floor.as_dict(),
            "floor_why": self.floor_why,
            "forward_in_colmap": self.forward_in_colmap.tolist(),
            "forward_from": self.forward_from,
            "cameras": self.cameras,
        }


def angle_deg(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Angle in degrees between two (3,) vectors."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c = float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / max(float(np.linalg.norm(v)), 1e-300)


def up_from_cameras(cam_from_world_R: NDArray[np.float64], config: FrameConfig) -> tuple[NDArray[np.float64], str, NDArray[np.float64], NDArray[np.float64] | None]:
    """The world's up from the phones' orientations (COLMAP cameras: image y points down).

    Args:
        cam_from_world_R: (C, 3, 3) rotations of the registered cameras, C >= 1.
        config: ``min_axes_spread``.
    Returns:
        (up (3,) unit, how: "camera x axes" | "camera y axes", the mean image up ``mean(-R[:, 1, :])`` normalised,
        the x-axes estimate or None when their spread is too small).
    Raises:
        InputError: no camera, or rotations of another shape.
    """
    R = np.asarray(cam_from_world_R, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0:
        raise InputError(f"up_from_cameras: (C, 3, 3) rotations with C >= 1 expected, got shape {R.shape}")
    mean_up = -R[:, 1, :].mean(0)
    if np.linalg.norm(mean_up) < 1e-9:
        raise InputError("up_from_cameras: the cameras' image up directions cancel out (half of them upside down); "
                         "no up direction: check the sparse model")
    y_up = _unit(mean_up)
    x = R[:, 0, :]
    w, v = np.linalg.eigh(x.T @ x / len(x))  # ascending
    x_up: NDArray[np.float64] | None = None
    if w[1] >= config.min_axes_spread:
        x_up = v[:, 0] * (1.0 if v[:, 0] @ y_up >= 0 else -1.0)
        return x_up, "camera x axes", y_up, x_up
    # x axes (nearly) parallel: they fix up only in one direction; keep the mean image up without its roll
    mx = _unit(x.mean(0))
    up = y_up - (y_up @ mx) * mx
    return (_unit(up) if np.linalg.norm(up) > 1e-6 else y_up), "camera y axes", y_up, None


def find_floor(points: NDArray[np.float64], up: NDArray[np.float64], centre: NDArray[np.float64], centres: NDArray[np.float64],
               distance: float, config: FrameConfig) -> tuple[FloorPlane | None, str]:
    """A large plane below the subject that the cameras stand above (RANSAC, then a least-squares refit).

    Hypotheses are planes through 3 random points (seeded) whose normal lies within ``floor_max_tilt_deg``
    of ``up``; the one with the most points within ``floor_threshold_rel * distance`` wins, is refit to
    its inliers (SVD) and accepted only when clearly a floor: enough points (``floor_min_points`` and
    ``floor_min_share``), spread over ``floor_min_extent_rel * distance`` both ways, the subject's centre
    ``floor_min_drop_rel * distance`` above it and every camera above it.

    Args:
        points: (N, 3) sparse points (COLMAP's frame).
        up: (3,) unit, the cameras' up.
        centre: (3,) the subject's centre.
        centres: (C, 3) camera centres.
        distance: median camera-to-subject distance (> 0).
        config: the floor options.
    Returns:
        (the plane or None, why in words).
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not config.floor:
        return None, "floor refinement off"
    if len(pts) < config.floor_min_points:
        return None, f"{len(pts)} sparse points, a floor needs {config.floor_min_points}"
    # only points below the subject's centre can be its floor
    below = pts[(pts - centre) @ up < -config.floor_min_drop_rel * distance]
    if len(below) < config.floor_min_points:
        return None, f"{len(below)} sparse points below the subject, a floor needs {config.floor_min_points}"
    rng = np.random.default_rng(config.seed)
    scored = below if len(below) <= config.floor_max_points else below[np.sort(rng.choice(len(below), config.floor_max_points, replace=False))]
    tri = below[rng.integers(0, len(below), (config.floor_iterations, 3))]  # (K, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    n[ok] /= norm[ok, None]
    n *= np.where(n @ up < 0, -1.0, 1.0)[:, None]
    cos_tilt = math.cos(math.radians(config.floor_max_tilt_deg))
    ok &= n @ up >= cos_tilt
    if not ok.any():
        return None, f"no plane of the points below the subject lies within {config.floor_max_tilt_deg:g} deg of level"
    n, d0 = n[ok], np.einsum("kj,kj->k", n[ok], tri[ok, 0])
    thr = config.floor_threshold_rel * distance
    counts = (np.abs(scored @ n.T - d0) <= thr).sum(0)  # (K,)
    best = int(np.argmax(counts))
    normal, offset = n[best], float(d0[best])
    for _ in range(2):  # refit to the inliers (least squares), twice: the refit moves the inlier set a little
        inl = below[np.abs(below @ normal - offset) <= thr]
        if len(inl) < 3:
            break
        mu = inl.mean(0)
        normal = np.linalg.svd(inl - mu, full_matrices=False)[2][2]
        normal = normal * (1.0 if normal @ up >= 0 else -1.0)
        offset = float(normal @ mu)
    inl = pts[np.abs(pts @ normal - offset) <= thr]
    share = len(inl) / len(pts)
    tilt = angle_deg(normal, up)
    a = _unit(np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]))
    b = np.cross(normal, a)
    spread = [float(np.subtract(*np.quantile(inl @ axis, [0.95, 0.05]))) / distance if len(inl) else 0.0 for axis in (a, b)]
    drop = float(centre @ normal - offset) / distance
    plane = FloorPlane(normal=normal, offset=offset, inliers=len(inl), share=share, extent_rel=(spread[0], spread[1]), drop_rel=drop,
                       tilt_deg=tilt)
    if len(inl) < config.floor_min_points or share < config.floor_min_share:
        return None, f"the best level plane holds {len(inl)} points ({100 * share:.1f}%), a floor needs {config.floor_min_points} and {100 * config.floor_min_share:g}%"
    if min(spread) < config.floor_min_extent_rel:
        return None, f"the best level plane spans {min(spread):.2f} camera distances, a floor needs {config.floor_min_extent_rel:g}"
    if tilt > config.floor_max_tilt_deg or drop < config.floor_min_drop_rel:
        return None, f"the refit plane is {tilt:.1f} deg off level or not below the subject"
    if np.any(centres @ normal - offset <= 0):
        return None, "a camera stands below the best level plane: not a floor"
    return plane, f"floor plane: {len(inl)} points ({100 * share:.1f}%), {tilt:.2f} deg from the cameras' up"


def estimate_orientation(cam_from_world_R: NDArray[np.float64], centres: NDArray[np.float64], centre: NDArray[np.float64], *,
                         points: NDArray[np.float64] | None = None, centre_from: str = "given", scale: dict[str, Any] | None = None,
                         config: FrameConfig | None = None) -> Orientation:
    """The model frame of a reconstruction: its subject centred, +Y up, +Z towards the phones (module docstring).

    Args:
        cam_from_world_R: (C, 3, 3) rotations of the registered cameras (COLMAP's frame), C >= 1.
        centres: (C, 3) their centres.
        centre: (3,) the subject's centre (the model's origin).
        points: (N, 3) sparse points for the floor plane, or None (no floor).
        centre_from: how ``centre`` was found (recorded).
        scale: ``WS/scale.json`` (``mm_per_unit`` > 0: the model in mm), or None (COLMAP's unit).
        config: options (defaults: :class:`FrameConfig`).
    Returns:
        The orientation, ``model_from_colmap`` among it.
    Raises:
        InputError: arrays of the wrong shapes, a scale that is not a positive number.
    """
    config = config or FrameConfig()
    R = np.asarray(cam_from_world_R, np.float64)
    C = np.asarray(centres, np.float64)
    c = np.asarray(centre, np.float64)
    if C.shape != (len(R), 3) or c.shape != (3,):
        raise InputError(f"estimate_orientation: centres (C, 3) for {len(R)} rotations and centre (3,) expected, got {C.shape} and {c.shape}")
    s = 1.0
    if scale is not None:
        mm = scale.get("mm_per_unit")
        if not (isinstance(mm, int | float) and not isinstance(mm, bool) and math.isfinite(mm) and mm > 0):
            raise InputError(f"scale.json: mm_per_unit {mm!r} is not a positive number; rerun with a valid --scale (or delete scale.json)")
        s = float(mm)
    up_cam, up_from, y_up, x_up = up_from_cameras(R, config)
    distance = float(np.median(np.linalg.norm(C - c, axis=1)))
    floor, floor_why = (None, "no sparse points")
    if points is not None and distance > 0:
        floor, floor_why = find_floor(points, up_cam, c, C, distance, config)
    up = floor.normal if floor is not None else up_cam
    if floor is not None:
        up_from = "floor plane"
    f = C.mean(0) - c
    f = f - (f @ up) * up
    forward_from = "phones' mean centre"
    if distance <= 0 or np.linalg.norm(f) < config.forward_min_rel * distance:
        f = C[0] - c
        f = f - (f @ up) * up
        forward_from = "first phone (the phones stand all around the subject)"
    if np.linalg.norm(f) < 1e-9 * max(distance, 1e-300):  # a camera straight above the subject: any horizontal direction
        f = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        forward_from = "none (an arbitrary horizontal direction)"
    z = _unit(f)
    x = np.cross(up, z)
    rot = np.stack([x, up, z])  # rows: the model's axes in COLMAP's frame
    model_from_colmap = Similarity(s=s, R=rot, t=-s * (rot @ c))
    return Orientation(
        model_from_colmap=model_from_colmap, units="mm" if scale is not None else "colmap", scale=scale,
        centre_in_colmap=c, centre_from=centre_from, up_in_colmap=up, up_from=up_from,
        up_estimates={"camera_y_axes": y_up.tolist(), "camera_x_axes": None if x_up is None else x_up.tolist(),
                      "floor": None if floor is None else floor.normal.tolist()},
        floor=floor, floor_why=floor_why, forward_in_colmap=z, forward_from=forward_from, cameras=len(R),
    )


def identity_orientation(why: str, *, scale: dict[str, Any] | None = None) -> Orientation:
    """The frame of a reconstruction without cameras: COLMAP's axes and origin (scaled when ``scale`` is given)."""
    s = float(scale["mm_per_unit"]) if scale is not None else 1.0
    return Orientation(model_from_colmap=Similarity(s=s, R=np.eye(3), t=np.zeros(3)), units="mm" if scale is not None else "colmap",
                       scale=scale, centre_in_colmap=np.zeros(3), centre_from=why, up_in_colmap=np.array([0.0, 1.0, 0.0]),
                       up_from=why, up_estimates={}, floor=None, floor_why=why, forward_in_colmap=np.array([0.0, 0.0, 1.0]),
                       forward_from=why, cameras=0)


class _HasOrientationPath(Protocol):
    @property
    def orientation_path(self) -> Path: ...


def read(source: _HasOrientationPath | str | os.PathLike[str]) -> dict[str, Any] | None:
    """``orientation.json`` of a workspace (``Workspace``, its root folder, or the file itself); None when absent.

    Raises:
        InputError: the file is unreadable, of another format version, or holds no valid similarity.
    """
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        path = path / ORIENTATION_NAME if path.is_dir() else path
    else:
        path = source.orientation_path
    fix = f"rerun `sfm-face mesh {path.parent} --overwrite` to write it again"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable ({exc}); {fix}") from None
    if not isinstance(data, dict) or data.get("format_version") != FORMAT:
        raise InputError(f"{path}: not an orientation.json of format {FORMAT}; {fix}")
    try:
        Similarity.from_dict(data)
    except (KeyError, TypeError, ValueError, InputError) as exc:
        raise InputError(f"{path}: no valid similarity s, R, t ({exc}); {fix}") from None
    return data


def load(source: _HasOrientationPath | str | os.PathLike[str]) -> Similarity | None:
    """``model_from_colmap`` of a workspace (``Workspace``, its root folder or the file), or None before `sfm-face mesh`.

    Raises:
        InputError: as :func:`read`.
    """
    data = read(source)
    return None if data is None else Similarity.from_dict(data)


def in_colmap(source: _HasOrientationPath | str | os.PathLike[str], points: NDArray[np.floating]) -> NDArray[np.float64]:
    """(N, 3) points of the workspace's mesh/ or texture/ (in the model frame) in sparse/0's frame, where the
    cameras are; as they are (float64) when the workspace has no ``orientation.json``.

    Raises:
        InputError: as :func:`read`.
    """
    model_from_colmap = load(source)
    return np.asarray(points, np.float64) if model_from_colmap is None else model_from_colmap.inverse().apply(points)


__all__ = ["FORMAT", "ORIENTATION_NAME", "FloorPlane", "FrameConfig", "Orientation", "Similarity", "angle_deg", "estimate_orientation",
           "find_floor", "identity_orientation", "in_colmap", "load", "read", "up_from_cameras"]
