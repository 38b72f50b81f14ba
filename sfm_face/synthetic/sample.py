"""A procedural, seeded, head-like textured mesh: the sample subject shipped as code, not data.

The head is a star-shaped surface r(direction) around its centre: a deformed ellipsoid skull,
a snout with a nose tip (+z, the face direction), two eye bumps and two pointed ears, on a
latitude-longitude grid (default 64 x 128: 16k triangles).
Its texture is an equirectangular skin/fur map with a darker nose, dark eyes and multi-octave
high-frequency detail. Frame: +y up, +z out of the face, units of metres (about 0.25 m tall).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError
from sfm_face.synthetic.procedural import fractal_noise

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SampleHeadConfig:
    """Shape and texture options of `make_sample_head`."""

    n_lat: int = 64  # latitude rings from pole to pole (64 x 128 gives 16k triangles)
    n_lon: int = 128  # longitude segments around the vertical axis
    texture_width: int = 1024  # equirectangular texture width; the height is half of it
    detail_strength: float = 0.3  # relative amplitude of the high-frequency skin detail
    seed: int = 0  # seed of the texture noise


# Feature bumps: (unit direction (x, y, z) before normalisation, angular width in radians,
# radial gain as a fraction of the base radius).
_BUMPS: list[tuple[tuple[float, float, float], float, float]] = [
    ((0.0, -0.15, 1.0), 0.45, 0.45),  # snout
    ((0.0, -0.05, 1.0), 0.16, 0.18),  # nose tip on the snout
    ((0.38, 0.28, 1.0), 0.13, 0.08),  # left eye
    ((-0.38, 0.28, 1.0), 0.13, 0.08),  # right eye
    ((0.55, 1.0, -0.1), 0.17, 0.55),  # left ear
    ((-0.55, 1.0, -0.1), 0.17, 0.55),  # right ear
]
_SEMI_AXES = np.array([0.095, 0.11, 0.105])  # skull semi-axes x, y, z in metres


def _radius(dirs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Radius of the head surface along unit directions (N, 3) -> (N,)."""
    # Ellipsoid radius along each direction, then Gaussian bumps in angle.
    r = 1.0 / np.sqrt(((dirs / _SEMI_AXES) ** 2).sum(axis=1))
    r = r * (1.0 - 0.08 * np.clip(-dirs[:, 1], 0, 1) ** 2)  # narrower jaw
    base = float(_SEMI_AXES.mean())
    for d, width, gain in _BUMPS:
        c = np.asarray(d, np.float64)
        c /= np.linalg.norm(c)
        ang = np.arccos(np.clip(dirs @ c, -1.0, 1.0))
        r = r + gain * base * np.exp(-0.5 * (ang / width) ** 2)
    return r


def _bump_weight(dirs: NDArray[np.float64], index: int, scale: float = 1.0) -> NDArray[np.float64]:
    d, width, _ = _BUMPS[index]
    c = np.asarray(d, np.float64)
    c /= np.linalg.norm(c)
    ang = np.arccos(np.clip(dirs @ c, -1.0, 1.0))
    return np.exp(-0.5 * (ang / (width * scale)) ** 2)


def _directions(theta: NDArray[np.float64], phi: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit vectors for polar angle theta from +y and azimuth phi from +z towards +x."""
    st = np.sin(theta)
    return np.stack([st * np.sin(phi), np.cos(theta), st * np.cos(phi)], axis=-1)


def _texture(cfg: SampleHeadConfig) -> NDArray[np.float32]:
    w = cfg.texture_width
    h = w // 2
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    theta = (v + 0.5) / h * np.pi
    phi = (u + 0.5) / w * 2 * np.pi - np.pi
    dirs = _directions(theta, phi).reshape(-1, 3)
    fur = np.array([0.72, 0.52, 0.36])
    dark = np.array([0.30, 0.20, 0.14])
    low = fractal_noise(h, w, finest_period_px=32, octaves=3, persistence=1.0, seed=cfg.seed)
    patches = np.clip(0.6 + 0.3 * low, 0, 1).reshape(-1, 1)
    img = patches * fur + (1 - patches) * (0.5 * fur + 0.5 * dark)
    nose = np.clip(1.6 * _bump_weight(dirs, 1, 1.3), 0, 1)[:, None]
    img = img * (1 - nose) + nose * np.array([0.12, 0.08, 0.08])
    for eye in (2, 3):
        e = np.clip(2.0 * _bump_weight(dirs, eye, 0.9), 0, 1)[:, None]
        img = img * (1 - e) + e * np.array([0.05, 0.04, 0.03])
    muzzle = _bump_weight(dirs, 0, 0.8)[:, None] * (1 - nose)
    img = img * (1 - 0.5 * muzzle) + 0.5 * muzzle * np.array([0.85, 0.75, 0.65])
    img = img.reshape(h, w, 3)
    fine = fractal_noise(h, w, finest_period_px=1.5, octaves=5, persistence=0.7, seed=cfg.seed + 1)
    img = img * (1.0 + cfg.detail_strength * fine[..., None])
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def make_sample_head_arrays(
    config: SampleHeadConfig,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float32]]:
    """Build the head as arrays.

    Args:
        config: Shape and texture options.

    Returns:
        vertices (V, 3), triangles (F, 3), corner UVs (F, 3, 2) (OBJ convention, v up) and the
        texture (H, W, 3) float32.
    """
    nl, nm = config.n_lat, config.n_lon
    if nl < 4 or nm < 8:
        raise ConfigError(f"n_lat={nl}, n_lon={nm}: need n_lat >= 4 and n_lon >= 8; raise them")
    theta = np.arange(1, nl) / nl * np.pi  # interior rings
    phi = np.arange(nm) / nm * 2 * np.pi - np.pi
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.concatenate(
        [[[0.0, 1.0, 0.0]], _directions(tt, pp).reshape(-1, 3), [[0.0, -1.0, 0.0]]], axis=0
    )
    verts = dirs * _radius(dirs)[:, None]
    top, bottom = 0, len(dirs) - 1

    def vid(i: int, j: int) -> int:  # ring i in 1..nl-1, segment j (wraps)
        return 1 + (i - 1) * nm + (j % nm)

    tris: list[tuple[int, int, int]] = []
    uvs: list[tuple[tuple[float, float], ...]] = []

    def uv(i: int, j: int) -> tuple[float, float]:
        return (j / nm, 1.0 - i / nl)

    # Triangles counter-clockwise seen from outside. Azimuth grows from +z towards +x, i.e.
    # clockwise seen from above, and theta grows downwards.
    for j in range(nm):
        tris.append((top, vid(1, j + 1), vid(1, j)))
        uvs.append((((j + 0.5) / nm, 1.0), uv(1, j + 1), uv(1, j)))
        tris.append((bottom, vid(nl - 1, j), vid(nl - 1, j + 1)))
        uvs.append((((j + 0.5) / nm, 0.0), uv(nl - 1, j), uv(nl - 1, j + 1)))
    for i in range(1, nl - 1):
        for j in range(nm):
            a, b, c, d = vid(i, j), vid(i, j + 1), vid(i + 1, j), vid(i + 1, j + 1)
            tris.append((a, b, d))
            uvs.append((uv(i, j), uv(i, j + 1), uv(i + 1, j + 1)))
            tris.append((a, d, c))
            uvs.append((uv(i, j), uv(i + 1, j + 1), uv(i + 1, j)))
    triangles = np.asarray(tris, np.int64)
    corner_uvs = np.asarray(uvs, np.float64)
    texture = _texture(config)
    # Make the winding outward: flip if the signed volume is negative.
    v = verts[triangles]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum()
    if vol < 0:
        triangles = triangles[:, [0, 2, 1]]
        corner_uvs = corner_uvs[:, [0, 2, 1]]
    return verts, triangles, corner_uvs, texture


def make_sample_head(out_dir: Path | str, config: SampleHeadConfig | None = None) -> Path:
    """Write the procedural sample head as `head.obj`, `head.mtl` and `head_texture.png`.

    Args:
        out_dir: Folder to write into (created).
        config: Shape and texture options; defaults if None.

    Returns:
        Path of `head.obj`.
    """
    cfg = config or SampleHeadConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    verts, tris, corner_uvs, texture = make_sample_head_arrays(cfg)
    png = out_dir / "head_texture.png"
    if not cv2.imwrite(str(png), np.round(texture[:, :, ::-1] * 255).astype(np.uint8)):
        raise InputError(f"{png}: cannot write texture; check that the folder is writable")
    (out_dir / "head.mtl").write_text(
        "newmtl skin\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd head_texture.png\n"
    )
    flat_uv = corner_uvs.reshape(-1, 2)
    lines = ["# procedural sample head (sfm_face.synthetic.sample), +y up, +z face, metres",
             "mtllib head.mtl", "usemtl skin"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in flat_uv]
    for f, (a, b, c) in enumerate(tris):
        t = 3 * f + 1
        lines.append(f"f {a + 1}/{t} {b + 1}/{t + 1} {c + 1}/{t + 2}")
    obj = out_dir / "head.obj"
    tmp = obj.with_name("head.tmp.obj")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(obj)
    logger.info("sample head: %d vertices, %d triangles -> %s", len(verts), len(tris), obj)
    return obj
