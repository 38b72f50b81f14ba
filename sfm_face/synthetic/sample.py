"""A procedural, seeded cow's head on its neck: the sample subject shipped as code, not data.

Shape. The head is a union of ellipsoids: a short thick neck cut flat by the floor (so the model
stands on it), skull and poll, a face swept down a line tilted 20 degrees off vertical (broad
flat forehead, narrow bridge, wide muzzle), jaw, throat and cheeks; then two bulging eyes,
two leaf-shaped ears sticking out sideways and two short horns; less two nostril dents and a
mouth groove. It is meshed slice by slice. Every horizontal plane y = const cuts the head in a
curve that is star-shaped about a centre on the mid-plane (the middle of the slice's extent
along z, smoothed hard over height), found in closed form by casting 720 rays from the centre
against the ellipsoids and following their union outwards (an ellipsoid counts once a ray
reaches it: across at most 3 cm of air for the mass, so hidden pockets are filled, and across
none for the ears and horns, which lie along rays of their slices, so nothing is webbed to
them). The radii of the mass are smoothed strongly (8 mm) before the small parts join it, the
carves press the surface in, and a light smoothing rounds every crease. Each slice curve is
resampled to `n_lon` points evenly spaced by arc length (that parametrisation smoothed across
slices, so the rings do not twist where a part appears), and `n_lat` rings are placed from the
floor up at even steps of the largest vertex displacement between slices, so flat-lying parts
(the top of the head, under the chin, the horns) get rings as dense as steep ones. The rings
are joined into a grid closed by a flat disc on the floor and a fan at the top of the head.
Horizontal slices never cross one another, so the surface is closed (one watertight
component without self-intersections, checked with Open3D) and mirror-symmetric in x.
Default 128 x 192: 49,152 triangles, about 1 s to build.

Texture. u runs round each ring from the back of the neck (u = 0 = 1, the seam, which no demo
phone sees) through the face (u = 0.5); v from the floor (0) to the top of the head (1), by the
mean vertex displacement between rings. Every texel is mapped back to its point on the surface
and coloured by solid (3D) fields there, so patches keep their size whatever the UV
stretch: Holstein black patches on a cream coat (thresholded 3D fractal noise, with black
ears, black round the eyes and a white blaze down the face), a pink nose pad with dark
freckles, dark nostrils and mouth, dark eyes with pale lids and a glint, pale horns with dark
tips and pink-grey inner ears; then high-frequency hair detail in texture space (fine streaks
up the face plus 4-20 mm speckle, additive as well as multiplicative so the black hair is
textured too) so that SIFT finds features all over the subject. The coat looks nothing like
the brown barn walls and straw floor of `sfm_face.synthetic.render`.

Frame: +y up, +z out of the face, +x the animal's left, metres; the floor (neck base) at
y = 0; 0.49 m tall, 0.47 m across the ears, 0.44 m deep.

Files written by `make_sample_head(out_dir)`:

    out_dir/head.obj          the mesh: v, vt (one per distinct UV), f v/vt (1-based)
    out_dir/head.mtl          one material, map_Kd head_texture.png
    out_dir/head_texture.png  8-bit RGB texture, texture_width x texture_width / 2
    out_dir/landmarks.json    {"muzzle_tip": 6817, ...}: landmark name -> vertex index

`landmarks.json` is one JSON object mapping each name of `LANDMARK_NAMES` to a 0-based index
into the OBJ's `v` lines (the vertex order `load_mesh` keeps; add 1 for an OBJ index):
`muzzle_tip` (front of the nose pad, on the mid-plane), `nostril_left` / `nostril_right`
(middle of the nostril dents), `eye_left` / `eye_right` (front of the eyeballs), `ear_left` /
`ear_right` (ear tips), `horn_left` / `horn_right` (horn tips), `forehead` (on the mid-plane,
between and above the eyes) and `chin` (bottom of the lower jaw's front, on the mid-plane).
Left and right are the animal's own: left is +x. Each is the mesh vertex nearest the landmark,
and the pairs are exact mirror images.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError
from sfm_face.synthetic.procedural import fractal_noise, fractal_noise_3d

logger = logging.getLogger(__name__)

LANDMARK_NAMES: tuple[str, ...] = (
    "muzzle_tip",
    "nostril_left",
    "nostril_right",
    "eye_left",
    "eye_right",
    "ear_left",
    "ear_right",
    "horn_left",
    "horn_right",
    "forehead",
    "chin",
)  # the keys of landmarks.json, in the order they are written


@dataclass(frozen=True, kw_only=True)
class SampleHeadConfig:
    """Shape and texture options of `make_sample_head`."""

    n_lat: int = 128  # rings from the floor to the top of the head (128 x 192: 49k triangles)
    n_lon: int = 192  # vertices per ring, evenly spaced along it
    texture_width: int = 2048  # texture width in texels; the height is half of it
    detail_strength: float = 0.3  # relative amplitude of the high-frequency hair detail
    black_fraction: float = 0.45  # about the share of the coat that is black, before the face markings
    seed: int = 0  # seed of the coat patches and the hair detail


@dataclass(frozen=True, kw_only=True)
class _Ellipsoid:
    """An ellipsoid {p : |diag(1 / semi_axes) R^T (p - centre)| <= 1}, R = Ry(yaw) Rx(pitch)."""

    centre: tuple[float, float, float]  # (x, y, z) in metres
    semi_axes: tuple[float, float, float]  # half-lengths along its own x, y, z in metres
    pitch_deg: float = 0.0  # about +x; negative tips its +y axis back (-z), as the face is
    yaw_deg: float = 0.0  # about +y; positive turns its +z axis towards +x

    def mirrored(self) -> _Ellipsoid:
        """The same ellipsoid mirrored in the plane x = 0."""
        x, y, z = self.centre
        return _Ellipsoid(
            centre=(-x, y, z), semi_axes=self.semi_axes, pitch_deg=self.pitch_deg, yaw_deg=-self.yaw_deg
        )

    def body_from_world(self) -> NDArray[np.float64]:
        """(3, 3) rotation R^T taking world offsets to the ellipsoid's axes."""
        p, w = math.radians(self.pitch_deg), math.radians(self.yaw_deg)
        rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
        ry = np.array([[math.cos(w), 0, math.sin(w)], [0, 1, 0], [-math.sin(w), 0, math.cos(w)]])
        return (ry @ rx).T

    def point(self, local: tuple[float, float, float]) -> NDArray[np.float64]:
        """World position of a point given in units of the semi-axes ((1, 0, 0): +x tip)."""
        body = np.asarray(local, np.float64) * np.asarray(self.semi_axes)
        return np.asarray(self.centre) + self.body_from_world().T @ body


# The face line runs from the forehead down and forward to the front of the muzzle at
# _MUZZLE_FRONT, _FACE_TILT degrees off vertical; the face is swept along it.
_FACE_TILT = 20.0
_MUZZLE_FRONT = (0.175, 0.19)  # (y, z) of the front of the nose pad on the mid-plane
# Face profile, from the muzzle up: distance up the face line, half-width, half-depth (m).
_FACE_PROFILE = np.array([
    [0.035, 0.074, 0.062],  # muzzle: wide
    [0.10, 0.060, 0.068],  # bridge of the nose: narrowest
    [0.18, 0.072, 0.085],
    [0.25, 0.094, 0.10],  # between the eyes: broad
    [0.29, 0.100, 0.095],  # forehead
    [0.315, 0.096, 0.085],  # top of the forehead, below the poll
])


def _sweep(
    start: tuple[float, float, float],
    end: tuple[float, float, float],
    half_widths: tuple[float, float],
    half_depths: tuple[float, float],
    count: int,
) -> tuple[_Ellipsoid, ...]:
    """Overlapping ellipsoids along a segment in the mid-plane, sizes interpolated: a tapered limb.

    Args:
        start: (x, y, z) of the first centre (m).
        end: (x, y, z) of the last centre (m).
        half_widths: Half-width in x at the start and at the end (m).
        half_depths: Half-thickness across the segment, in its vertical plane, at both ends (m).
        count: Number of ellipsoids (>= 2).
    """
    s, e = np.asarray(start), np.asarray(end)
    step = float(np.linalg.norm(e - s)) / (count - 1)
    d = (e - s) / np.linalg.norm(e - s)
    pitch = -math.degrees(math.atan2(d[2], d[1]))  # tips the ellipsoid's +y axis along (e - s)
    out = []
    for k in range(count):
        t = k / (count - 1)
        c = (1 - t) * s + t * e
        semi = ((1 - t) * half_widths[0] + t * half_widths[1], 1.6 * step,  # overlapping
                (1 - t) * half_depths[0] + t * half_depths[1])
        out.append(_Ellipsoid(centre=(float(c[0]), float(c[1]), float(c[2])), semi_axes=semi, pitch_deg=pitch))
    return tuple(out)


def _face_sweep(count: int) -> tuple[_Ellipsoid, ...]:
    """The face: ellipsoids tilted with the face line whose fronts touch it, sized by _FACE_PROFILE."""
    t = math.radians(_FACE_TILT)
    y0, z0 = _MUZZLE_FRONT
    along = np.linspace(_FACE_PROFILE[0, 0], _FACE_PROFILE[-1, 0], count)
    half_len = 1.6 * (along[1] - along[0])
    out = []
    for s in along:
        hw = float(np.interp(s, _FACE_PROFILE[:, 0], _FACE_PROFILE[:, 1]))
        hd = float(np.interp(s, _FACE_PROFILE[:, 0], _FACE_PROFILE[:, 2]))
        centre = (0.0, y0 + s * math.cos(t) - hd * math.sin(t), z0 - s * math.sin(t) - hd * math.cos(t))
        out.append(_Ellipsoid(centre=centre, semi_axes=(hw, half_len, hd), pitch_deg=-_FACE_TILT))
    return tuple(out)


_NECK = _Ellipsoid(centre=(0.0, 0.08, -0.13), semi_axes=(0.1, 0.27, 0.115), pitch_deg=14.0)
_SKULL = _Ellipsoid(centre=(0.0, 0.40, -0.065), semi_axes=(0.085, 0.07, 0.085))
_POLL = _Ellipsoid(centre=(0.0, 0.44, -0.055), semi_axes=(0.094, 0.032, 0.05))
_FACE = _face_sweep(12)
_JAW = _sweep((0.0, 0.155, 0.1), (0.0, 0.235, -0.06), (0.05, 0.068), (0.032, 0.075), 6)
_THROAT = _Ellipsoid(centre=(0.0, 0.19, -0.075), semi_axes=(0.07, 0.09, 0.08))
_CHEEK = _Ellipsoid(centre=(0.045, 0.27, -0.04), semi_axes=(0.042, 0.08, 0.07), pitch_deg=-20.0)
_EYE_RADIUS = 0.022
_EYE = _Ellipsoid(centre=(0.086, 0.368, 0.02), semi_axes=(_EYE_RADIUS,) * 3)

_BODY: tuple[_Ellipsoid, ...] = (
    _NECK, _SKULL, _POLL, *_FACE, *_JAW, _THROAT, _CHEEK, _CHEEK.mirrored(),
)  # the head's mass: unioned first and smoothed strongly
_NOSTRIL = _Ellipsoid(centre=(0.03, 0.2, 0.178), semi_axes=(0.011, 0.016, 0.02), yaw_deg=25.0)
_MOUTH = _Ellipsoid(centre=(0.0, 0.128, 0.17), semi_axes=(0.06, 0.0035, 0.03))
_CARVES: tuple[_Ellipsoid, ...] = (_NOSTRIL, _NOSTRIL.mirrored(), _MOUTH)  # dents pressed in
_NOSE_PAD = _Ellipsoid(centre=(0.0, 0.18, 0.13), semi_axes=(0.085, 0.07, 0.075), pitch_deg=-15.0)  # painted pink
_BODY_GAP = 0.03  # along a ray, air gaps in the mass up to this long (m) are filled
_SMOOTH_BODY = (8.0, 6.0)  # Gaussian sigma of the mass's radii (levels, ray directions)
_SMOOTH_PARTS = (3.0, 2.0)  # the same for the final surface

_N_LEVELS = 480  # horizontal slices sampled before the rings are placed (1 mm apart)
_N_ANGLES = 720  # ray directions per slice (0.5 degree)
_PARAM_SMOOTH = 12.0  # Gaussian sigma of the rings' length parametrisation across slices
_CENTRE_SMOOTH = 60.0  # Gaussian sigma of the slice centres' z across slices, in slices


def _y_extent(ell: _Ellipsoid) -> tuple[float, float]:
    """Lowest and highest y of an ellipsoid."""
    half = float(np.linalg.norm(np.asarray(ell.semi_axes) * ell.body_from_world()[:, 1]))
    return ell.centre[1] - half, ell.centre[1] + half


def _ray_intervals(
    ell: _Ellipsoid, origins: NDArray[np.float64], dirs: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Entry and exit distances of rays through an ellipsoid.

    Args:
        ell: The ellipsoid.
        origins: (L, 3) ray origins.
        dirs: (K, 3) unit ray directions.

    Returns:
        t_in, t_out, each (L, K); +inf and -inf where a ray misses.
    """
    rot = ell.body_from_world() / np.asarray(ell.semi_axes)[:, None]
    o = (origins - np.asarray(ell.centre)) @ rot.T  # (L, 3) in unit-sphere coordinates
    d = dirs @ rot.T  # (K, 3)
    a = (d * d).sum(1)[None, :]
    b = o @ d.T  # half the linear coefficient
    c = ((o * o).sum(1) - 1.0)[:, None]
    disc = b * b - a * c
    hit = disc > 0
    root = np.sqrt(np.where(hit, disc, 0.0))
    t_in = np.where(hit, (-b - root) / a, np.inf)
    t_out = np.where(hit, (-b + root) / a, -np.inf)
    return t_in, t_out


def _slice_centres_z(levels: NDArray[np.float64]) -> NDArray[np.float64]:
    """z of the slice centres (L,): the middle of the mass's extent along x = 0, smoothed hard.

    The radii are smoothed across slices in polar coordinates about these centres, so the
    centres must move slowly (a kink in them would show as a ridge round the neck); they are
    kept within the middle half of each slice's extent so every slice stays star-shaped.
    """
    origins = np.stack([np.zeros_like(levels), levels, np.zeros_like(levels)], axis=1)
    lo = np.full(len(levels), np.inf)
    hi = np.full(len(levels), -np.inf)
    for ell in _BODY:
        t_in, t_out = _ray_intervals(ell, origins, np.array([[0.0, 0.0, 1.0]]))
        lo = np.minimum(lo, t_in[:, 0])
        hi = np.maximum(hi, t_out[:, 0])
    good = np.isfinite(lo) & np.isfinite(hi)
    lo = np.interp(levels, levels[good], lo[good])
    hi = np.interp(levels, levels[good], hi[good])
    mid = cv2.GaussianBlur((0.5 * (lo + hi))[:, None], (1, 0), sigmaX=0.1, sigmaY=_CENTRE_SMOOTH,
                           borderType=cv2.BORDER_REPLICATE)[:, 0]
    return np.clip(mid, 0.75 * lo + 0.25 * hi, 0.25 * lo + 0.75 * hi)


@functools.cache
def _centre_curve() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Slice heights and slice-centre z of the mass, (L,) each."""
    levels = np.linspace(0.0, max(_y_extent(e)[1] for e in _BODY), _N_LEVELS)
    return levels, _slice_centres_z(levels)


def _radial(y: float, azimuth_deg: float, span: tuple[float, float], half_height: float,
            half_thickness: float) -> _Ellipsoid:
    """An ellipsoid lying along a ray of the slice at height y, so that slices cut it whole.

    Args:
        y: Height of its axis (m).
        azimuth_deg: Direction of the ray from the slice centre, from +z towards +x.
        span: Distances from the slice centre where it starts and ends (m).
        half_height: Half its extent in y (m).
        half_thickness: Half its extent across the ray, horizontally (m).
    """
    levels, cz = _centre_curve()
    a = math.radians(azimuth_deg)
    mid = 0.5 * (span[0] + span[1])
    return _Ellipsoid(
        centre=(mid * math.sin(a), y, float(np.interp(y, levels, cz)) + mid * math.cos(a)),
        semi_axes=(0.5 * (span[1] - span[0]), half_height, half_thickness),
        yaw_deg=azimuth_deg - 90.0,
    )


@functools.cache
def _parts() -> dict[str, _Ellipsoid]:
    """The left (+x) ear and horn (a thick base and a slim tip), along rays of their slices.

    Each starts at the slice centre, so every slice that cuts it joins it to the head.
    """
    return {
        "ear": _radial(0.39, 100.0, (0.0, 0.25), 0.04, 0.011),
        "horn": _radial(0.452, 82.0, (0.0, 0.15), 0.022, 0.022),
        "horn_tip": _radial(0.452, 80.0, (0.0, 0.205), 0.011, 0.011),
    }


def _part_solids() -> tuple[_Ellipsoid, ...]:
    """Small parts added to the smoothed mass, both sides: eyes, ears, horns."""
    left = (_EYE, *_parts().values())
    return left + tuple(e.mirrored() for e in left)


def _grow(
    r: NDArray[np.float64],
    solids: tuple[_Ellipsoid, ...],
    levels: NDArray[np.float64],
    origins: NDArray[np.float64],
    dirs: NDArray[np.float64],
    gap: float,
) -> NDArray[np.float64]:
    """Extend radii (L, K) outwards through the solids a ray reaches (see `_slice_radii`)."""
    spans = []
    for ell in solids:
        lo, hi = _y_extent(ell)
        rows = np.flatnonzero((levels >= lo) & (levels <= hi))
        if rows.size:
            spans.append((rows, *_ray_intervals(ell, origins[rows], dirs)))
    r = r.copy()
    for _ in range(len(spans)):
        changed = False
        for rows, t_in, t_out in spans:
            cur = r[rows]
            new = np.where(t_in <= cur + gap, np.maximum(cur, t_out), cur)
            if not changed and not np.array_equal(new, cur):
                changed = True
            r[rows] = new
        if not changed:
            break
    return r


def _smooth_radii(r: NDArray[np.float64], sigma: tuple[float, float]) -> NDArray[np.float64]:
    """Gaussian smoothing of (L, K) radii with sigma (levels, directions).

    Directions wrap round; the floor (level 0) is mirrored, and above the top there is nothing
    (radius 0), so the top of the head is rounded off rather than cut flat.
    """
    pad_k = int(4 * sigma[1]) + 1
    pad_l = int(4 * sigma[0]) + 1
    padded = np.concatenate([r[:, -pad_k:], r, r[:, :pad_k]], axis=1)
    padded = np.concatenate([padded, np.zeros((pad_l, padded.shape[1]))], axis=0)
    out = cv2.GaussianBlur(padded, (0, 0), sigmaX=sigma[1], sigmaY=sigma[0], borderType=cv2.BORDER_REFLECT)
    return out[: len(r), pad_k:-pad_k]


def _slice_radii(
    levels: NDArray[np.float64], origins: NDArray[np.float64], dirs: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Distance from each slice centre to the head's surface along each direction (L, K).

    Along a ray the union of the ellipsoids' intervals is followed outwards from the centre:
    an ellipsoid counts once the ray has reached it without crossing more than a set gap of
    air (`_BODY_GAP` for the mass, so hidden pockets are filled, none for the small parts, so a
    part that a slice does not join to the rest is dropped rather than webbed to it). The mass
    is smoothed strongly before the parts join it; the carves then press the surface in to
    their entry point, and a light smoothing rounds every crease.
    """
    r = _grow(np.zeros((len(levels), len(dirs))), _BODY, levels, origins, dirs, _BODY_GAP)
    r = _smooth_radii(r, _SMOOTH_BODY)
    r = _grow(r, _part_solids(), levels, origins, dirs, 0.0)
    for ell in _CARVES:
        lo, hi = _y_extent(ell)
        rows = np.flatnonzero((levels >= lo) & (levels <= hi))
        t_in, t_out = _ray_intervals(ell, origins[rows], dirs)
        cur = r[rows]
        r[rows] = np.where((t_in < cur) & (cur < t_out) & (t_in > 0), t_in, cur)
    return _smooth_radii(r, _SMOOTH_PARTS)


def _resample_closed(points: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """n points along each closed polyline, evenly spaced by a length smoothed across polylines.

    Each polyline is parametrised by its arc-length fraction, and that parametrisation is
    smoothed across neighbouring polylines, so where a part appears between two slices the
    vertices of every ring do not all slide round to make room at once (which would twist the
    triangles between rings).

    Args:
        points: (L, K, 2) polylines (slices), all starting at the same direction.
        n: Points per output polyline.

    Returns:
        (L, n, 2), starting at each polyline's first point.
    """
    closed = np.concatenate([points, points[:, :1]], axis=1)
    seg = np.linalg.norm(np.diff(closed, axis=1), axis=2)
    frac = np.concatenate([np.zeros((len(points), 1)), np.cumsum(seg, axis=1)], axis=1)
    total = frac[:, -1:]
    even = np.linspace(0.0, 1.0, closed.shape[1])[None, :]
    frac = np.where(total > 1e-9, frac / np.maximum(total, 1e-12), even)  # a point: any spacing
    frac = cv2.GaussianBlur(frac, (1, 0), sigmaX=0.1, sigmaY=_PARAM_SMOOTH, borderType=cv2.BORDER_REPLICATE)
    frac = np.maximum.accumulate(frac, axis=1)  # monotone, also after rounding
    knots = np.arange(closed.shape[1], dtype=np.float64)
    t = np.arange(n) / n
    out = np.empty((len(points), n, 2))
    for level in range(len(points)):
        idx = np.interp(t, frac[level], knots)
        out[level, :, 0] = np.interp(idx, knots, closed[level, :, 0])
        out[level, :, 1] = np.interp(idx, knots, closed[level, :, 1])
    return out


@dataclass(frozen=True, kw_only=True)
class _Rings:
    """The head surface as a grid of rings plus its two pole vertices."""

    rings: NDArray[np.float64]  # (n_lat, n_lon, 3) ring vertices, floor first
    bottom: NDArray[np.float64]  # (3,) centre of the floor disc
    top: NDArray[np.float64]  # (3,) top of the head
    v: NDArray[np.float64]  # (n_lat + 1,) texture v of each ring and of the top, increasing


def _rings(n_lat: int, n_lon: int) -> _Rings:
    """Slice the solid, resample the slices and place the rings (see the module doc)."""
    levels, cz = _centre_curve()
    solids_top = float(levels[-1])
    angles = -np.pi + 2 * np.pi * np.arange(_N_ANGLES) / _N_ANGLES  # from the back, via +x
    dirs = np.stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)], axis=1)
    origins = np.stack([np.zeros_like(levels), levels, cz], axis=1)
    r = _slice_radii(levels, origins, dirs)
    r[-1] = 0.0  # the top level is a point
    xz = np.stack([r * dirs[None, :, 0], cz[:, None] + r * dirs[None, :, 2]], axis=2)
    xz = _resample_closed(xz, n_lon)
    dense = np.concatenate(
        [xz[..., :1], np.broadcast_to(levels[:, None, None], xz[..., :1].shape), xz[..., 1:]], axis=2
    )
    # Rings at even steps of the largest vertex displacement between consecutive slices (so
    # the horns and ears get rings as dense as the face), texture v by the mean displacement
    # (so the coat's texel size does not change from one band of rings to the next).
    moves = np.linalg.norm(np.diff(dense, axis=0), axis=2)
    cum = np.concatenate([[0.0], np.cumsum(moves.max(axis=1))])
    at = np.interp(np.arange(n_lat + 1) / n_lat * cum[-1], cum, np.arange(_N_LEVELS))
    lo = np.minimum(np.floor(at).astype(np.int64), _N_LEVELS - 2)
    frac = (at - lo)[:, None, None]
    placed = (1.0 - frac) * dense[lo] + frac * dense[lo + 1]
    cum_mean = np.concatenate([[0.0], np.cumsum(moves.mean(axis=1))])
    v = np.interp(at, np.arange(_N_LEVELS), cum_mean) / cum_mean[-1]
    top = np.array([0.0, solids_top, cz[-1]])
    return _Rings(rings=placed[:n_lat], bottom=np.array([0.0, 0.0, cz[0]]), top=top, v=v)


def _triangles(n_lat: int, n_lon: int, v: NDArray[np.float64], tex_h: int) -> tuple[
    NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]
]:
    """Triangles of the ring grid and their UVs.

    Vertex 0 is the centre of the floor disc, then come the rings (floor first, n_lon each),
    then the top. UV (j / n_lon, v_i) belongs to ring i, vertex j (j = n_lon repeats j = 0 at
    u = 1); the two fans take the u of their triangle's middle at the poles.

    Args:
        n_lat: Rings.
        n_lon: Vertices per ring.
        v: (n_lat + 1,) texture v of the rings and of the top, from 0 to 1.
        tex_h: Texture height in texels.

    Returns:
        triangles (F, 3), UV indices of their corners (F, 3) and the UVs (T, 2).
    """
    half = 0.5 / tex_h  # keep v half a texel inside, so wrapping lookups never mix top and floor
    vv = half + (1.0 - 2.0 * half) * v
    jj = np.arange(n_lon)
    grid_uv = np.stack(np.meshgrid(np.arange(n_lon + 1) / n_lon, vv[:n_lat], indexing="xy"), axis=-1).reshape(-1, 2)
    mid_u = (jj + 0.5) / n_lon
    pole_uv = np.concatenate([np.stack([mid_u, np.full(n_lon, vv[0])], 1), np.stack([mid_u, np.full(n_lon, vv[-1])], 1)])
    uv_table = np.concatenate([grid_uv, pole_uv])
    bottom_uv0, top_uv0 = n_lat * (n_lon + 1), n_lat * (n_lon + 1) + n_lon

    i, j = (g.ravel() for g in np.meshgrid(np.arange(n_lat - 1), jj, indexing="ij"))
    a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
    c, d = a + n_lon, b + n_lon
    ta, tb = i * (n_lon + 1) + j, i * (n_lon + 1) + j + 1
    tc, td = ta + n_lon + 1, tb + n_lon + 1
    last = n_lat - 1
    tris = np.concatenate([
        np.stack([a, b, d], 1), np.stack([a, d, c], 1),
        np.stack([np.zeros(n_lon, np.int64), 1 + (jj + 1) % n_lon, 1 + jj], 1),  # floor disc
        np.stack([np.full(n_lon, 1 + n_lat * n_lon), 1 + last * n_lon + jj, 1 + last * n_lon + (jj + 1) % n_lon], 1),
    ])
    uv_index = np.concatenate([
        np.stack([ta, tb, td], 1), np.stack([ta, td, tc], 1),
        np.stack([bottom_uv0 + jj, jj + 1, jj], 1),
        np.stack([top_uv0 + jj, last * (n_lon + 1) + jj, last * (n_lon + 1) + jj + 1], 1),
    ])
    return tris.astype(np.int64), uv_index.astype(np.int64), uv_table


def _texel_points(rings: _Rings, width: int, height: int) -> NDArray[np.float32]:
    """Surface point under every texel centre (H, W, 3), by bilinear lookup in the ring grid."""
    n_lat, n_lon, _ = rings.rings.shape
    grid = np.concatenate([rings.rings, np.broadcast_to(rings.top, (1, n_lon, 3))], axis=0)
    grid = np.concatenate([grid, grid[:, :1]], axis=1).astype(np.float32)  # u = 1 is u = 0
    half = 0.5 / height
    u = (np.arange(width) + 0.5) / width
    v_tex = 1.0 - (np.arange(height) + 0.5) / height
    v = (v_tex - half) / (1.0 - 2.0 * half)
    map_x = np.broadcast_to((u * n_lon).astype(np.float32)[None, :], (height, width))
    row = np.interp(v, rings.v, np.arange(n_lat + 1)).astype(np.float32)
    map_y = np.broadcast_to(row[:, None], (height, width))
    return cv2.remap(grid, np.ascontiguousarray(map_x), np.ascontiguousarray(map_y),
                     interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _inside(ell: _Ellipsoid, points: NDArray[np.float32], grow: float = 1.0) -> NDArray[np.float32]:
    """Squared normalised distance (...,) of points (..., 3) to the centre of `ell` scaled by
    `grow`: below 1 inside."""
    rot = (ell.body_from_world() / (grow * np.asarray(ell.semi_axes))[:, None]).astype(np.float32)
    body = (points - np.asarray(ell.centre, np.float32)) @ rot.T
    return (body * body).sum(-1)


def _smoothstep(edge0: float, edge1: float, x: NDArray[np.float32]) -> NDArray[np.float32]:
    """0 below edge0, 1 above edge1 (or the reverse if edge0 > edge1), smooth in between."""
    t = np.clip((x - np.float32(edge0)) / np.float32(edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


class _Overlay:
    """Colour layers painted over the coat, premultiplied: `paint` lays one over the others."""

    def __init__(self, shape: tuple[int, int]) -> None:
        """An empty (transparent) overlay of (H, W) texels."""
        self.colour = np.zeros((*shape, 3), np.float32)  # premultiplied colour (H, W, 3)
        self.alpha = np.zeros(shape, np.float32)  # coverage (H, W)

    def paint(
        self,
        box: tuple[slice, slice],
        weight: NDArray[np.float32],
        colour: NDArray[np.float32] | tuple[float, float, float],
    ) -> None:
        """Lay `colour` ((3,) or (h, w, 3)) with coverage `weight` (h, w) over the texels in `box`."""
        w = np.clip(weight, 0.0, 1.0).astype(np.float32)
        self.colour[box] = self.colour[box] * (1.0 - w[..., None]) + w[..., None] * np.asarray(colour, np.float32)
        self.alpha[box] = self.alpha[box] * (1.0 - w) + w


def _box(coarse: NDArray[np.float32], scale: int, shape: tuple[int, int], *ells: _Ellipsoid,
         grow: float) -> tuple[slice, slice]:
    """The texels (at `scale` times the resolution of the points `coarse`) near some ellipsoids.

    Args:
        coarse: (h, w, 3) surface points of a coarse texel grid.
        scale: How many fine texels one coarse texel spans.
        shape: (H, W) of the fine grid.
        ells: Ellipsoids; texels inside any of them, grown by `grow`, are kept.
        grow: Scale on their semi-axes.

    Returns:
        Row and column slices of the fine grid (empty if nothing is near).
    """
    near = np.zeros(coarse.shape[:2], bool)
    for ell in ells:
        near |= _inside(ell, coarse, grow) < 1.0
    rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
    if rows.size == 0:
        return slice(0, 0), slice(0, 0)
    return (slice(max(0, (rows[0] - 1) * scale), min(shape[0], (rows[-1] + 2) * scale)),
            slice(max(0, (cols[0] - 1) * scale), min(shape[1], (cols[-1] + 2) * scale)))


def _coat(cfg: SampleHeadConfig, p: NDArray[np.float32]) -> NDArray[np.float32]:
    """Black-patch field of the coat at points (H, W, 3): > 0 black, < 0 cream."""
    coat = fractal_noise_3d(p.reshape(-1, 3).astype(np.float64), finest_period=0.028, octaves=3,
                            persistence=0.6, seed=cfg.seed).reshape(p.shape[:2])
    thr = float(np.quantile(coat, 1.0 - cfg.black_fraction))
    # A white blaze down the front of the face, from the forehead to the muzzle: near the
    # mid-plane and at most a few cm behind the face line (signed distance along its normal).
    t = math.radians(_FACE_TILT)
    y0, z0 = _MUZZLE_FRONT
    behind_face = (p[..., 1] - y0) * math.sin(t) + (p[..., 2] - z0) * math.cos(t)
    face_front = _smoothstep(-0.07, -0.03, behind_face)
    blaze = np.exp(-((p[..., 0] / 0.05) ** 2)) * face_front * _smoothstep(0.2, 0.26, p[..., 1])
    bias = -2.0 * blaze
    for eye in (_EYE, _EYE.mirrored()):  # black round the eyes
        d2 = ((p - np.asarray(eye.centre, np.float32)) ** 2).sum(-1)
        bias += 1.3 * np.exp(-d2 / 0.04**2)
    for ear in (_parts()["ear"], _parts()["ear"].mirrored()):  # black ears
        bias += 2.5 * (1.0 - _smoothstep(1.0, 1.6, _inside(ear, p, 1.2)))
    return (coat - thr + bias).astype(np.float32)


def _features(cfg: SampleHeadConfig, p: NDArray[np.float32], coarse: NDArray[np.float32]) -> _Overlay:
    """Muzzle, nostrils, mouth, eyes, inner ears and horns painted at surface points.

    Args:
        cfg: Options (seed).
        p: (H, W, 3) surface points of the texel grid to paint.
        coarse: (H / 2, W / 2, 3) the same at half the resolution, to find where each part is.

    Returns:
        The overlay, (H, W).
    """
    layer = _Overlay(p.shape[:2])
    shape = p.shape[:2]
    parts = _parts()
    for ear in (parts["ear"], parts["ear"].mirrored()):  # pale pink-grey inside, on the front
        box = _box(coarse, 2, shape, ear, grow=1.2)
        q = p[box]
        inner = (1.0 - _smoothstep(0.7, 1.0, _inside(ear, q, 1.1))) * _smoothstep(0.0, 0.006, q[..., 2] - ear.centre[2])
        layer.paint(box, 0.85 * inner, (0.78, 0.62, 0.6))
    box = _box(coarse, 2, shape, _NOSE_PAD, grow=1.2)
    q = p[box]
    mott = fractal_noise_3d(q.reshape(-1, 3).astype(np.float64), finest_period=0.006, octaves=2,
                            persistence=0.7, seed=cfg.seed + 3).reshape(q.shape[:2])
    pad = np.sqrt(_inside(_NOSE_PAD, q)) + 0.1 * mott
    muzzle = (1.0 - _smoothstep(0.92, 1.0, pad)) * _smoothstep(0.09, 0.13, q[..., 2])
    layer.paint(box, muzzle, (0.88, 0.66, 0.66))
    layer.paint(box, muzzle * _smoothstep(1.2, 1.9, mott), (0.45, 0.34, 0.35))  # dark freckles
    for ell in _CARVES:  # dark nostrils and mouth
        box = _box(coarse, 2, shape, ell, grow=2.0)
        layer.paint(box, 1.0 - _smoothstep(1.4, 3.2, _inside(ell, p[box])), (0.16, 0.09, 0.09))
    for eye in (_EYE, _EYE.mirrored()):  # a pale lid ring, a dark eyeball and a small glint
        box = _box(coarse, 2, shape, eye, grow=1.6)
        q = p[box]
        dist = np.linalg.norm(q - np.asarray(eye.centre, np.float32), axis=-1) / _EYE_RADIUS
        layer.paint(box, 1.0 - _smoothstep(1.22, 1.42, dist), (0.62, 0.5, 0.48))
        layer.paint(box, 1.0 - _smoothstep(1.04, 1.16, dist), (0.05, 0.035, 0.03))
        glint = eye.point((0.2 * np.sign(eye.centre[0]), 0.45, 0.87)).astype(np.float32)
        g = np.linalg.norm(q - glint, axis=-1) / (0.22 * _EYE_RADIUS)
        layer.paint(box, 0.9 * (1.0 - _smoothstep(0.6, 1.0, g)), (0.9, 0.9, 0.88))
    for horn, tip in ((parts["horn"], parts["horn_tip"]), (parts["horn"].mirrored(), parts["horn_tip"].mirrored())):
        box = _box(coarse, 2, shape, horn, tip, grow=1.25)  # pale at the base, dark at the tip
        q = p[box]
        base_x = abs(horn.centre[0]) + 0.1 * horn.semi_axes[0]
        t = (np.abs(q[..., 0]) - base_x) / (abs(tip.point((1.0, 0.0, 0.0))[0]) - base_x)
        near = np.minimum(_inside(horn, q), _inside(tip, q))
        dark = _smoothstep(0.45, 1.0, t)[..., None]
        colour = (1.0 - dark) * np.array([0.84, 0.8, 0.68], np.float32) + dark * np.array([0.24, 0.21, 0.19], np.float32)
        layer.paint(box, (1.0 - _smoothstep(1.15, 1.35, near)) * _smoothstep(-0.1, 0.0, t), colour)
    return layer


def _texture(cfg: SampleHeadConfig, rings: _Rings) -> NDArray[np.float32]:
    """The Holstein texture (H, W, 3) float32 in [0, 1] (see the module doc).

    The solid fields are evaluated at the surface points of a half-resolution texel grid (the
    coat patches at a quarter) and upsampled; only the hair detail is made at full resolution.
    """
    w = cfg.texture_width
    h = w // 2
    p = _texel_points(rings, w // 2, h // 2)
    quarter = cv2.resize(p, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    field = cv2.resize(_coat(cfg, quarter), (w, h), interpolation=cv2.INTER_CUBIC)
    cream = np.array([0.95, 0.93, 0.88], np.float32)
    ink = np.array([0.07, 0.065, 0.06], np.float32)
    img = cream + _smoothstep(-0.05, 0.05, field)[..., None] * (ink - cream)
    layer = _features(cfg, p, quarter)
    img *= 1.0 - cv2.resize(layer.alpha, (w, h), interpolation=cv2.INTER_LINEAR)[..., None]
    img += cv2.resize(layer.colour, (w, h), interpolation=cv2.INTER_LINEAR)
    # Hair: fine streaks along v (up the face) plus speckle of 4-20 mm, equal octaves, so
    # that the corners SIFT finds are a few pixels across in the demo's photos.
    # Periods are in texels of the default 2048-wide texture, scaled to keep their size in mm.
    scale = w / 2048
    streak = fractal_noise(h // 4, w, finest_period_px=max(1.0, 3 * scale), octaves=3, persistence=1.0, seed=cfg.seed + 1)
    speck = fractal_noise(h, w // 2, finest_period_px=max(1.0, 5 * scale), octaves=3, persistence=1.0, seed=cfg.seed + 2)
    fine = 0.35 * cv2.resize(streak, (w, h), interpolation=cv2.INTER_CUBIC)
    fine += 0.9 * cv2.resize(speck, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = (cfg.detail_strength * fine)[..., None]
    img += fine * (0.7 * img + 0.18)  # img (1 + 0.7 f) + 0.18 f: the additive part keeps black hair textured
    return np.clip(img, 0.0, 1.0, out=img)


def _landmarks(rings: _Rings) -> dict[str, int]:
    """Vertex index of each landmark (see the module doc), mirror-symmetric pairs."""
    n_lat, n_lon, _ = rings.rings.shape
    verts = rings.rings.reshape(-1, 3)

    def nearest(target: NDArray[np.float64]) -> int:
        return 1 + int(np.argmin(np.linalg.norm(verts - target, axis=1)))

    def mirror(index: int) -> int:
        i, j = divmod(index - 1, n_lon)
        return 1 + i * n_lon + (n_lon - j) % n_lon

    front = rings.rings[:, n_lon // 2]  # the mid-plane profile of the face (x = 0)
    muzzle_ring = int(np.argmax(np.where(front[:, 1] < 0.25, front[:, 2], -np.inf)))
    eye = _EYE.point((0.35, 0.1, 0.93))
    dent = verts[_inside(_NOSTRIL, verts, 1.2) < 1.0]  # the nostril's vertices; a coarse grid may have none
    out = {
        "muzzle_tip": 1 + muzzle_ring * n_lon + n_lon // 2,
        "nostril_left": nearest(dent.mean(axis=0) if len(dent) else np.asarray(_NOSTRIL.centre)),
        "eye_left": nearest(eye),
        "ear_left": nearest(_parts()["ear"].point((1.0, 0.0, 0.0))),
        "horn_left": nearest(_parts()["horn_tip"].point((1.0, 0.0, 0.0))),
        "forehead": nearest(_FACE[-3].point((0.0, 0.0, 1.0))),
        "chin": nearest(_JAW[0].point((0.0, 0.0, 1.0))),  # its +z axis points down and forward
    }
    for part in ("nostril", "eye", "ear", "horn"):
        out[f"{part}_right"] = mirror(out[f"{part}_left"])
    return {name: out[name] for name in LANDMARK_NAMES}


@dataclass(frozen=True, kw_only=True)
class _Head:
    """The built head, as `make_sample_head` writes it."""

    vertices: NDArray[np.float64]  # (V, 3) positions in metres
    triangles: NDArray[np.int64]  # (F, 3) vertex indices, counter-clockwise seen from outside
    uv_index: NDArray[np.int64]  # (F, 3) index into `uvs` of each corner
    uvs: NDArray[np.float64]  # (T, 2) distinct texture coordinates (OBJ convention, v up)
    texture: NDArray[np.float32]  # (H, W, 3) albedo in [0, 1]
    landmarks: dict[str, int]  # landmark name -> vertex index


def _build(config: SampleHeadConfig) -> _Head:
    """Check the options, then build the mesh, its UVs, texture and landmarks."""
    nl, nm = config.n_lat, config.n_lon
    if nl < 8 or nm < 16 or nm % 2:
        raise ConfigError(f"n_lat={nl}, n_lon={nm}: need n_lat >= 8 and an even n_lon >= 16; raise them")
    if config.texture_width < 64 or config.texture_width % 8:
        raise ConfigError(f"texture_width={config.texture_width}: need a multiple of 8, >= 64; use 2048")
    if not 0.0 <= config.black_fraction <= 1.0:
        raise ConfigError(f"black_fraction={config.black_fraction}: must be in [0, 1]; use 0.45")
    rings = _rings(nl, nm)
    verts = np.concatenate([rings.bottom[None], rings.rings.reshape(-1, 3), rings.top[None]])
    tris, uv_index, uv_table = _triangles(nl, nm, rings.v, config.texture_width // 2)
    # Make the winding outward: flip if the signed volume is negative.
    v = verts[tris]
    if np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() < 0:
        tris = tris[:, [0, 2, 1]]
        uv_index = uv_index[:, [0, 2, 1]]
    return _Head(vertices=verts, triangles=tris, uv_index=uv_index, uvs=uv_table,
                 texture=_texture(config, rings), landmarks=_landmarks(rings))


def make_sample_head_arrays(
    config: SampleHeadConfig,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float32]]:
    """Build the cow's head as arrays (see the module doc).

    Args:
        config: Shape and texture options.

    Returns:
        vertices (V, 3) in metres with V = n_lat * n_lon + 2, triangles (F, 3)
        counter-clockwise seen from outside with F = 2 * n_lat * n_lon, corner UVs (F, 3, 2)
        (OBJ convention, v up) and the texture (texture_width / 2, texture_width, 3) float32
        in [0, 1].

    Raises:
        ConfigError: Grid or texture too small, or black_fraction outside [0, 1].
    """
    head = _build(config)
    return head.vertices, head.triangles, head.uvs[head.uv_index], head.texture


def make_sample_head(out_dir: Path | str, config: SampleHeadConfig | None = None) -> Path:
    """Write the procedural cow's head: `head.obj`, `head.mtl`, `head_texture.png`, `landmarks.json`.

    Args:
        out_dir: Folder to write into (created).
        config: Shape and texture options; defaults if None.

    Returns:
        Path of `head.obj`.

    Raises:
        ConfigError: Invalid options (see `make_sample_head_arrays`).
        InputError: The folder cannot be written.
    """
    t0 = time.perf_counter()
    cfg = config or SampleHeadConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = _head_files(cfg)
    png = out_dir / "head_texture.png"
    try:
        png.write_bytes(files.png)
    except OSError as exc:
        raise InputError(f"{png}: cannot write texture; check that the folder is writable") from exc
    (out_dir / "head.mtl").write_text(files.mtl)
    obj = out_dir / "head.obj"
    tmp = obj.with_name("head.tmp.obj")
    tmp.write_text(files.obj)
    tmp.replace(obj)
    (out_dir / "landmarks.json").write_text(files.landmarks)
    logger.info("sample head: %d vertices, %d triangles -> %s in %.2f s", files.num_vertices, files.num_triangles, obj,
                time.perf_counter() - t0)
    return obj


@dataclass(frozen=True, kw_only=True)
class _HeadFiles:
    """What `make_sample_head` writes for one config."""

    png: bytes  # head_texture.png
    mtl: str  # head.mtl
    obj: str  # head.obj
    landmarks: str  # landmarks.json
    num_vertices: int  # vertices of the mesh
    num_triangles: int  # triangles of the mesh


@functools.lru_cache(maxsize=4)
def _head_files(config: SampleHeadConfig) -> _HeadFiles:
    """The files of the head of ``config``, made once per process for each of the last 4 configs (~6 MB each at the
    defaults): building and encoding them costs ~0.8 s of CPU, and the test suite writes the default head ~10 times."""
    head = _build(config)
    ok, png = cv2.imencode(".png", np.round(head.texture[:, :, ::-1] * 255).astype(np.uint8))  # cv2.imwrite's bytes
    if not ok:
        raise RuntimeError("OpenCV could not encode the sample head's texture as PNG")
    faces = np.stack([head.triangles + 1, head.uv_index + 1], axis=2).reshape(-1, 6)
    text = "".join([
        "# procedural cow's head (sfm_face.synthetic.sample), +y up, +z face, metres\n",
        "mtllib head.mtl\nusemtl coat\n",
        # One format call per block: a Python loop over the rows takes several times longer.
        ("v {:.6f} {:.6f} {:.6f}\n" * len(head.vertices)).format(*head.vertices.ravel().tolist()),
        ("vt {:.6f} {:.6f}\n" * len(head.uvs)).format(*head.uvs.ravel().tolist()),
        ("f {}/{} {}/{} {}/{}\n" * len(faces)).format(*faces.ravel().tolist()),
    ])
    return _HeadFiles(png=png.tobytes(), mtl="newmtl coat\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd head_texture.png\n", obj=text,
                      landmarks=json.dumps(head.landmarks, indent=1) + "\n", num_vertices=len(head.vertices),
                      num_triangles=len(head.triangles))
