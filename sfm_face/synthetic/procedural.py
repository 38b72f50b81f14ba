"""Seeded procedural textures: fractal value noise, a detail layer for albedo, barn-like walls.

All images are float32 in [0, 1], row 0 at the top, and are deterministic given the seed.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)


def value_noise(
    height: int,
    width: int,
    *,
    period_px: float,
    rng: np.random.Generator,
    periodic: bool = True,
) -> NDArray[np.float32]:
    """One octave of smooth value noise.

    A random grid with one node every `period_px` pixels is upsampled with bicubic
    interpolation. With `periodic` the grid wraps, so the image tiles seamlessly.

    Args:
        height: Image height in pixels.
        width: Image width in pixels.
        period_px: Spacing of the random nodes in pixels (the feature size), >= 1.
        rng: Source of randomness.
        periodic: Whether the noise wraps around both image borders.

    Returns:
        (height, width) float32, zero mean, roughly unit standard deviation.
    """
    gh = max(2, round(height / period_px))
    gw = max(2, round(width / period_px))
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    if periodic:
        # Pad with wrapped nodes, resize the padded grid, then crop the central part so the
        # interpolation across the seam uses the wrapped neighbours.
        pad = 2
        grid_p = np.pad(grid, pad, mode="wrap")
        sy, sx = height / gh, width / gw
        big = cv2.resize(
            grid_p,
            (round((gw + 2 * pad) * sx), round((gh + 2 * pad) * sy)),
            interpolation=cv2.INTER_CUBIC,
        )
        y0, x0 = round(pad * sy), round(pad * sx)
        out = big[y0 : y0 + height, x0 : x0 + width]
        if out.shape != (height, width):
            out = cv2.resize(out, (width, height), interpolation=cv2.INTER_LINEAR)
    else:
        out = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    std = float(out.std()) or 1.0
    return ((out - out.mean()) / std).astype(np.float32)


def fractal_noise(
    height: int,
    width: int,
    *,
    finest_period_px: float,
    octaves: int,
    persistence: float,
    seed: int,
) -> NDArray[np.float32]:
    """Multi-octave (fBm) value noise, finest octave first.

    Octave k has period `finest_period_px * 2**k` and amplitude `persistence**(octaves-1-k)`
    relative to the coarsest, so `persistence < 1` weights the fine octaves less.

    Args:
        height: Image height in pixels.
        width: Image width in pixels.
        finest_period_px: Feature size of the finest octave in pixels.
        octaves: Number of octaves, >= 1.
        persistence: Amplitude ratio between successive finer octaves, in (0, 1].
        seed: Seed of the generator.

    Returns:
        (height, width) float32 with zero mean and unit standard deviation.
    """
    rng = np.random.default_rng(seed)
    acc = np.zeros((height, width), np.float32)
    amp = 1.0
    for k in range(octaves):
        acc += amp * value_noise(height, width, period_px=finest_period_px * 2**k, rng=rng)
        amp /= max(persistence, 1e-6)
    acc -= acc.mean()
    return (acc / (float(acc.std()) or 1.0)).astype(np.float32)


def modulate_albedo(
    albedo: NDArray[np.float32],
    *,
    strength: float,
    finest_period_px: float,
    octaves: int,
    seed: int,
) -> NDArray[np.float32]:
    """Multiply an albedo image by `1 + strength * noise`, with a slight per-channel tint.

    Args:
        albedo: (H, W, 3) float32 in [0, 1].
        strength: Relative modulation amplitude (standard deviation of the factor).
        finest_period_px: Feature size of the finest noise octave in texels.
        octaves: Number of noise octaves.
        seed: Seed of the noise.

    Returns:
        (H, W, 3) float32 in [0, 1].
    """
    h, w = albedo.shape[:2]
    lum = fractal_noise(
        h, w, finest_period_px=finest_period_px, octaves=octaves, persistence=0.7, seed=seed
    )
    tint = fractal_noise(
        h, w, finest_period_px=finest_period_px * 2, octaves=2, persistence=1.0, seed=seed + 1
    )
    factor = 1.0 + strength * lum
    out = albedo * factor[..., None]
    out[..., 0] *= 1.0 + 0.25 * strength * tint
    out[..., 2] *= 1.0 - 0.25 * strength * tint
    # A dim texture still needs contrast for corner detectors: add a small additive term too.
    out += (0.08 * strength * lum)[..., None]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def barn_texture(size: int, *, seed: int) -> NDArray[np.float32]:
    """Weathered vertical wooden planks with dark gaps, knots and grain; tiles seamlessly.

    Args:
        size: Side of the square image in pixels (a multiple of 8 is best).
        seed: Seed of the texture.

    Returns:
        (size, size, 3) float32 in [0, 1].
    """
    rng = np.random.default_rng(seed)
    n_planks = 8
    plank_w = size // n_planks
    x = np.arange(size)
    plank = np.minimum(x // plank_w, n_planks - 1)
    base = np.array([0.55, 0.36, 0.22], np.float32)
    plank_tone = 0.75 + 0.5 * rng.random(n_planks).astype(np.float32)
    # Grain: noise stretched along the plank (vertical) direction.
    grain_small = fractal_noise(
        size, size // 8, finest_period_px=1.5, octaves=3, persistence=0.8, seed=seed + 1
    )
    grain = cv2.resize(grain_small, (size, size), interpolation=cv2.INTER_CUBIC)
    blotch = fractal_noise(size, size, finest_period_px=4, octaves=5, persistence=0.6, seed=seed + 2)
    img = base[None, None, :] * plank_tone[plank][None, :, None]
    img = img * (1.0 + 0.18 * grain[..., None] + 0.22 * blotch[..., None])
    # Gaps between planks.
    gap = (x % plank_w) < max(2, plank_w // 24)
    img[:, gap] *= 0.25
    # Knots: a few dark elliptical spots.
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    for _ in range(6):
        cy, cx = rng.random(2) * size
        r = size * (0.01 + 0.015 * rng.random())
        d2 = ((xx - cx) / r) ** 2 + ((yy - cy) / (2.2 * r)) ** 2
        img *= (1.0 - 0.6 * np.exp(-d2))[..., None]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def straw_texture(size: int, *, seed: int) -> NDArray[np.float32]:
    """Straw-and-dirt floor texture, tiles seamlessly.

    Args:
        size: Side of the square image in pixels.
        seed: Seed of the texture.

    Returns:
        (size, size, 3) float32 in [0, 1].
    """
    n1 = fractal_noise(size, size, finest_period_px=2, octaves=5, persistence=0.7, seed=seed)
    n2 = fractal_noise(size, size, finest_period_px=16, octaves=3, persistence=1.0, seed=seed + 1)
    straw = np.array([0.78, 0.66, 0.38], np.float32)
    dirt = np.array([0.35, 0.27, 0.18], np.float32)
    mix = np.clip(0.5 + 0.35 * n2, 0.0, 1.0)[..., None]
    img = mix * straw + (1.0 - mix) * dirt
    img = img * (1.0 + 0.25 * n1[..., None])
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def value_noise_3d(
    points: NDArray[np.float64],
    *,
    period: float,
    rng: np.random.Generator,
    lattice: int = 32,
) -> NDArray[np.float32]:
    """One octave of smooth solid (3D) value noise evaluated at points.

    Random values on a cubic lattice with one node every `period` (in the points' units) are
    interpolated trilinearly with smoothstep weights; the lattice wraps after `lattice` nodes,
    so it repeats every `lattice * period`.

    Args:
        points: (N, 3) positions.
        period: Spacing of the lattice nodes (the feature size), > 0.
        rng: Source of randomness.
        lattice: Nodes per axis of the periodic lattice.

    Returns:
        (N,) float32, roughly zero mean and unit standard deviation.
    """
    grid = rng.standard_normal(lattice**3).astype(np.float32)  # node (i, j, k) at (i L + j) L + k
    q = points / period
    base = np.floor(q)
    f = (q - base).astype(np.float32)
    w1 = f * f * (3.0 - 2.0 * f)  # smoothstep: no creases at the lattice cells
    w0 = 1.0 - w1
    i0 = base.astype(np.int64) % lattice
    i1 = (i0 + 1) % lattice
    out = np.zeros(len(points), np.float32)
    for ix, wx in ((i0[:, 0], w0[:, 0]), (i1[:, 0], w1[:, 0])):
        for iy, wy in ((i0[:, 1], w0[:, 1]), (i1[:, 1], w1[:, 1])):
            row = (ix * lattice + iy) * lattice
            wxy = wx * wy
            out += wxy * (w0[:, 2] * grid[row + i0[:, 2]] + w1[:, 2] * grid[row + i1[:, 2]])
    # Trilinear blending of unit-variance nodes shrinks the variance; rescale to about one.
    return out / np.float32(0.6)


def fractal_noise_3d(
    points: NDArray[np.float64],
    *,
    finest_period: float,
    octaves: int,
    persistence: float,
    seed: int,
) -> NDArray[np.float32]:
    """Multi-octave (fBm) solid value noise at points, finest octave first.

    The 3D counterpart of `fractal_noise`: octave k has period `finest_period * 2**k` and
    amplitude `persistence**(octaves-1-k)` relative to the coarsest. Being a function of
    position, it has the same feature size everywhere on a surface, whatever its UV map.

    Args:
        points: (N, 3) positions.
        finest_period: Feature size of the finest octave, in the points' units.
        octaves: Number of octaves, >= 1.
        persistence: Amplitude ratio between successive finer octaves, in (0, 1].
        seed: Seed of the generator.

    Returns:
        (N,) float32 with zero mean and unit standard deviation (over the given points).
    """
    rng = np.random.default_rng(seed)
    acc = np.zeros(len(points), np.float32)
    amp = 1.0
    # An irrational offset per octave keeps the lattices of different octaves from aligning.
    for k in range(octaves):
        shift = np.float64(k) * 0.6180339887 * finest_period * 2**k
        acc += amp * value_noise_3d(points + shift, period=finest_period * 2**k, rng=rng)
        amp /= max(persistence, 1e-6)
    acc -= acc.mean()
    return (acc / (float(acc.std()) or 1.0)).astype(np.float32)
