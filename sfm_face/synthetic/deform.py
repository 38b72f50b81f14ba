"""Known deformations of a mesh: the moving sample head of `sfm-face synth --deform`, and random smooth fields.

Both are pure functions of the rest positions (and the time): the truth of a deformed capture or template is
recomputed from them, never stored.

**The moving sample head** (:func:`deform_sample_head`). Defined in the frame of `make_sample_head` (+y up, +z out
of the face, +x the animal's left, metres, the floor at y = 0); another mesh moves where it overlaps those regions.

- ``jaw``: the lower jaw opens, each vertex turned about the hinge axis (+x through (0, 0.17, -0.02)) by
  ``jaw_deg * w_jaw(v) * s(t)``; ``w_jaw`` is 1 below the nose pad and in front (y < 0.15, z > 0.08: the chin) and
  falls to 0 over 6 cm back and 2.5 cm up (smoothstep), so the skin stretches smoothly; the muzzle tip, the
  nostrils and everything above stay.
- ``ears``: each ear turns about a vertical axis through its base (x = +-0.11, z = -0.04) by
  ``+-ear_deg * w_ear(v) * s(t)`` (mirror images: both ears swing forwards together); ``w_ear`` is 1 beyond
  |x| = 0.15 in the ears' band of height (0.33 to 0.45 m) and 0 inside |x| = 0.11.
- ``s(t) = (1 - cos(2 pi t / period_s)) / 2``: at rest at t = 0, fully open at half a period.

**Random smooth fields** (:func:`smooth_field`): a sum of Gaussian bumps, each with a random centre inside the
bounding box and a random displacement, scaled so the displacement's RMS over the vertices is ``amplitude``;
with a random rotation, scale and shift on top. What `scripts/bench_fit.py` and tests/test_fit.py deform a
template by, so that the fit's true correspondence is known.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfm_face.config import check_value
from sfm_face.errors import ConfigError


class DeformPart(enum.StrEnum):
    """A moving part of the sample head."""

    JAW = "jaw"
    EARS = "ears"


@dataclass(frozen=True, kw_only=True)
class DeformConfig:
    """The motion of `sfm-face synth --deform` (module docstring)."""

    parts: tuple[DeformPart, ...] = ()  # what moves; () the rigid subject of every other capture
    jaw_deg: float = 15.0  # the jaw's widest opening, degrees
    ear_deg: float = 30.0  # the ears' widest turn, degrees
    period_s: float = 2.0  # seconds from rest through widest back to rest

    def __post_init__(self) -> None:
        check_value(self, "jaw_deg", lo=-60.0, hi=60.0, why="degrees")
        check_value(self, "ear_deg", lo=-90.0, hi=90.0, why="degrees")
        check_value(self, "period_s", lo=1e-3, why="seconds")


def parse_deform(text: str | None) -> DeformConfig | None:
    """``--deform jaw,ears`` -> its config; None for "" or None (no motion).

    Raises:
        ConfigError: an unknown part.
    """
    if not text or not text.strip():
        return None
    parts = []
    for token in (t.strip().lower() for t in text.split(",")):
        if not token:
            continue
        try:
            part = DeformPart(token)
        except ValueError:
            raise ConfigError(f"--deform {text!r}: unknown part {token!r}; choose from jaw, ears (comma-separated)") from None
        if part not in parts:
            parts.append(part)
    return DeformConfig(parts=tuple(parts)) if parts else None


def _smoothstep(e0: float, e1: float, x: NDArray[np.float64]) -> NDArray[np.float64]:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _rotate(points: NDArray[np.float64], pivot: NDArray[np.float64], axis: int, angle_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) points turned about the axis-aligned line through ``pivot`` (axis 0 = x, 1 = y) by per-point angles (N,)."""
    a, b = {0: (1, 2), 1: (2, 0)}[axis]  # right-handed: about x, y -> z; about y, z -> x
    d = points - pivot
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = points.copy()
    out[:, a] = pivot[a] + c * d[:, a] - s * d[:, b]
    out[:, b] = pivot[b] + s * d[:, a] + c * d[:, b]
    return out


def phase(t: float, config: DeformConfig) -> float:
    """``s(t)`` in [0, 1]: 0 at rest, 1 fully open."""
    return 0.5 * (1.0 - math.cos(2.0 * math.pi * t / config.period_s))


def deform_sample_head(vertices: NDArray[np.floating], t: float, config: DeformConfig) -> NDArray[np.float64]:
    """(V, 3) the rest ``vertices`` (V, 3) of the sample head moved to time ``t`` seconds (module docstring)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    out = v.copy()
    s = phase(t, config)
    if DeformPart.JAW in config.parts and s > 0:
        w = _smoothstep(0.02, 0.08, v[:, 2]) * _smoothstep(0.175, 0.15, v[:, 1])
        out = _rotate(out, np.array([0.0, 0.17, -0.02]), 0, np.radians(config.jaw_deg) * s * w)
    if DeformPart.EARS in config.parts and s > 0:
        ax = np.abs(v[:, 0])
        band = _smoothstep(0.31, 0.34, v[:, 1]) * _smoothstep(0.47, 0.44, v[:, 1])
        w = _smoothstep(0.11, 0.15, ax) * band
        side = np.sign(v[:, 0])
        # +x ear: a positive turn about +y swings its tip (+x) towards -z; forwards is -angle on the left, + on the right
        for sign in (1.0, -1.0):
            sel = side == sign
            pivot = np.array([0.11 * sign, 0.0, -0.04])
            out[sel] = _rotate(out[sel], pivot, 1, -sign * np.radians(config.ear_deg) * s * w[sel])
    return out


def smooth_field(vertices: NDArray[np.floating], *, amplitude: float, seed: int, bumps: int = 6, width: float = 0.35,
                 rotation_deg: float = 8.0, scale: float = 0.08, shift: float = 0.03) -> NDArray[np.float64]:
    """(V, 3) ``vertices`` moved by a seeded random smooth field (module docstring).

    Args:
        vertices: (V, 3) rest positions.
        amplitude: RMS of the smooth (non-affine) displacement over the vertices, as a share of the bounding
            box's diagonal.
        seed: seed of every draw.
        bumps: Gaussian bumps in the field.
        width: each bump's sigma, as a share of the diagonal.
        rotation_deg: the random rotation's largest angle.
        scale: the random scale lies in [1 - scale, 1 + scale].
        shift: the random shift's largest length, as a share of the diagonal.
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    if amplitude < 0 or bumps < 1 or width <= 0:
        raise ConfigError(f"smooth_field: amplitude {amplitude}, bumps {bumps}, width {width}: need amplitude >= 0, bumps >= 1, width > 0")
    rng = np.random.default_rng(seed)
    lo, hi = v.min(axis=0), v.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    centres = lo + rng.random((bumps, 3)) * (hi - lo)
    push = rng.standard_normal((bumps, 3))
    g = np.exp(-np.sum((v[:, None] - centres[None]) ** 2, axis=2) / (2 * (width * diag) ** 2))  # (V, B)
    d = g @ push
    rms = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    d *= amplitude * diag / max(rms, 1e-300)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(rotation_deg) * rng.uniform(-1, 1)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
    sc = 1.0 + scale * rng.uniform(-1, 1)
    t = shift * diag * rng.uniform(-1, 1, 3)
    centre = 0.5 * (lo + hi)
    return (sc * (v + d - centre)) @ R.T + centre + t
