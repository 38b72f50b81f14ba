"""Binary PLY of an oriented, coloured point cloud with per-point confidence and support."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.geometry.ply import check_ply
from sfm_face.workspace import atomic_path

POINT_DTYPE = np.dtype([
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4"), ("num_images", "u1"),
])


def write_points_ply(path: Path, points: NDArray[np.float64], normals: NDArray[np.float64], colours: NDArray[np.uint8],
                     confidence: NDArray[np.float64], num_images: NDArray[np.int64]) -> Path:
    """Write N points atomically as binary little-endian PLY (x y z nx ny nz red green blue confidence num_images).

    Args:
        path: output file.
        points: (N, 3) world frame.
        normals: (N, 3) unit normals.
        colours: (N, 3) uint8 RGB.
        confidence: (N,) mean NCC over the supporting images.
        num_images: (N,) number of supporting images |V*(p)|.
    """
    n = len(points)
    for name, arr, shape in (("points", points, (n, 3)), ("normals", normals, (n, 3)), ("colours", colours, (n, 3)),
                             ("confidence", confidence, (n,)), ("num_images", num_images, (n,))):
        if arr.shape != shape:
            raise InputError(f"write_points_ply: {name} has shape {arr.shape}, expected {shape}")
    data = np.empty(n, POINT_DTYPE)
    for k, name in enumerate("xyz"):
        data[name] = points[:, k]
        data["n" + name] = normals[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        data[name] = colours[:, k]
    data["confidence"] = confidence
    data["num_images"] = np.clip(num_images, 0, 255)
    header = ["ply", "format binary_little_endian 1.0", "comment sfm-face dense (PMVS-style patches)", f"element vertex {n}"]
    types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {types[POINT_DTYPE[name].str.replace('|', '')]} {name}" for name in POINT_DTYPE.names or ()]
    header.append("end_header")
    with atomic_path(path, suffix=".ply") as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(data.tobytes())
        check_ply(tmp, shown=path, fix="free disk space and rerun `sfm-face dense`", written=True)
    return path


def read_points_ply(path: Path) -> NDArray[np.void]:
    """Read a PLY written by :func:`write_points_ply` into a structured array of POINT_DTYPE."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file; rerun `sfm-face dense`")
    header = raw[:end].decode("ascii").split("\n")
    n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    body = len(raw) - end - len(b"end_header\n")
    if body != n * POINT_DTYPE.itemsize:
        raise InputError(f"{path}: truncated cloud ({body} of the {n * POINT_DTYPE.itemsize} bytes of its {n} points; a full disk?); "
                         "rerun `sfm-face dense WS --overwrite`")
    return np.frombuffer(raw[end + len(b"end_header\n"):], POINT_DTYPE, count=n)
