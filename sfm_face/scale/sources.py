"""Millimetres from a measured length: the distance between two phones (``distance:A,B,MM``) or between two
points (``known:MM`` with ``--scale-points P.json``).

Phones (:func:`resolve_phone`): an image name (``phone1.png``, ``phone2/frame_0003.png``), its stem (``phone1``),
or a phone folder of the videos' layout (``phone1`` = every ``phone1/frame_NNNN.png``). A phone's position is its
camera centre (the lens: measure lens to lens). Two folders whose images share frame names (rig mode: the model is
in the subject's frame and the rig moves through it, one position per instant) give one distance per instant
(the phones' baseline, the same at every instant up to the reconstruction's error): the estimate uses their mean,
the uncertainty their spread. Other sets of several images (a phone on a tripod taking several photos of a
still subject) stand at their mean centre, the uncertainty from the centres' spread.

Points file (:func:`read_points`): a JSON object with exactly two entries, each a point of the sparse model's
frame ``[x, y, z]`` (picked in COLMAP's GUI, or in MeshLab on ``dense/points.ply``), or an object of two or more
image names to pixels ``{"phone1.png": [u, v], "phone2.png": [u, v]}`` (COLMAP's pixels: the top-left corner of
the image at (0, 0), so the pixel an image viewer calls (i, j) is (i + 0.5, j + 0.5)), triangulated with the
registered cameras.
"""

from __future__ import annotations

import json
import math
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.config import read_json_file
from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera
from sfm_face.scale.triangulate import picked_point


def _stem(name: str) -> str:
    p = PurePosixPath(name)
    return str(p.with_suffix("")) if p.suffix else name


def resolve_phone(token: str, names: list[str], *, spec: str) -> list[str]:
    """The images ``token`` names among ``names`` (every image of the workspace): itself, the one image of that
    stem, or the images of that phone folder.

    Raises:
        InputError: no image or folder of that name, or a stem several images share.
    """
    if token in names:
        return [token]
    by_stem = [n for n in names if _stem(n) == token or PurePosixPath(n).stem == token]
    if len(by_stem) == 1:
        return by_stem
    folder = token.rstrip("/") + "/"
    in_folder = [n for n in names if n.startswith(folder)]
    if in_folder:
        return in_folder
    if by_stem:
        raise InputError(f"--scale {spec}: {token!r} is the stem of {len(by_stem)} images ({', '.join(by_stem[:3])}, ...); "
                         "give an image name with its folder, or the phone folder")
    some = sorted({n.split("/")[0] if "/" in n else _stem(n) for n in names})
    raise InputError(f"--scale {spec}: no image, stem or phone folder {token!r} in the workspace (it has {', '.join(some[:8])}"
                     f"{', ...' if len(some) > 8 else ''}); give one of those")


def phone_distance(a_names: list[str], b_names: list[str], centres: dict[str, NDArray[np.float64]], *, spec: str,
                   a: str, b: str) -> tuple[float, float, dict[str, Any]]:
    """The distance between two phones in COLMAP units, its relative spread, and how it was measured.

    Args:
        a_names, b_names: The images of each phone (:func:`resolve_phone`).
        centres: Camera centre (3,) of every registered image.
        spec: The `--scale` value (for messages).
        a, b: The phones as the user named them.
    Raises:
        InputError: a phone with no registered image.
    """
    for token, group in ((a, a_names), (b, b_names)):
        if not any(n in centres for n in group):
            reg = sorted(centres)
            raise InputError(
                f"--scale {spec}: {token} ({', '.join(group[:3])}{', ...' if len(group) > 3 else ''}) is not registered in sparse/0 "
                f"({len(reg)} images are: {', '.join(reg[:4])}{', ...' if len(reg) > 4 else ''}); measure between two registered phones"
            )
    ra = [n for n in a_names if n in centres]
    rb = [n for n in b_names if n in centres]
    if set(ra) & set(rb):
        raise InputError(f"--scale {spec}: {a} and {b} name the same image(s) ({sorted(set(ra) & set(rb))[0]}); give two different phones")
    inst_a = {n.split("/", 1)[1]: n for n in ra if "/" in n}
    inst_b = {n.split("/", 1)[1]: n for n in rb if "/" in n}
    common = sorted(set(inst_a) & set(inst_b))
    if len(ra) > 1 and len(rb) > 1 and common:
        d = np.array([np.linalg.norm(centres[inst_a[k]] - centres[inst_b[k]]) for k in common])
        mean = float(d.mean())
        spread = float(d.std(ddof=1) / mean) if len(d) >= 2 else 0.0
        return mean, spread, {"how": "per instant", "instants": len(common), "distances": d.tolist()}
    ca = np.array([centres[n] for n in ra])
    cb = np.array([centres[n] for n in rb])
    mean = float(np.linalg.norm(ca.mean(0) - cb.mean(0)))
    if mean <= 0:
        raise InputError(f"--scale {spec}: {a} and {b} stand at the same place in sparse/0; give two phones apart")
    var = float(((ca - ca.mean(0)) ** 2).sum(1).mean() + ((cb - cb.mean(0)) ** 2).sum(1).mean())
    how = "camera centres" if len(ra) == len(rb) == 1 else "mean camera centres"
    return mean, math.sqrt(var) / mean, {"how": how, "images_a": ra, "images_b": rb}


def read_points(path: Path) -> dict[str, Any]:
    """The two points of a ``--scale-points`` file (see the module docstring): name -> [x, y, z] or {image: [u, v]}.

    Raises:
        InputError: a missing or malformed file, naming what is wrong.
    """
    form = 'two entries, each [x, y, z] in sparse/0\'s frame or {"image.png": [u, v], ...} in 2+ images'
    data = read_json_file(path, what="points file", option="--scale-points P.json", form=form)
    if not isinstance(data, dict) or len(data) != 2:
        raise InputError(f"{path}: expected a JSON object with {form}; it has {len(data) if isinstance(data, dict) else type(data).__name__}")
    out: dict[str, Any] = {}
    for name, value in data.items():
        if isinstance(value, list) and len(value) == 3 and all(isinstance(v, int | float) and math.isfinite(v) for v in value):
            out[name] = np.asarray(value, np.float64)
            continue
        if isinstance(value, dict) and len(value) >= 2 and all(
                isinstance(uv, list) and len(uv) == 2 and all(isinstance(v, int | float) and math.isfinite(v) for v in uv) for uv in value.values()):
            out[name] = {str(k): np.asarray(v, np.float64) for k, v in value.items()}
            continue
        raise InputError(f"{path}: point {name!r} is {json.dumps(value)[:80]}; give [x, y, z] or {{\"image.png\": [u, v], ...}} in 2+ images")
    return out


def point_from_pixels(name: str, pixels: dict[str, NDArray[np.float64]], cameras: dict[str, Camera], *, path: Path,
                      max_error_px: float) -> tuple[NDArray[np.float64], float]:
    """The 3D point (3,) of one named point's pixels in 2+ registered images, and its position's standard error
    (COLMAP units: the reprojection RMS times depth over focal length, over the square root of the views).

    Raises:
        InputError: an image that is not registered, or pixels that do not meet in one point.
    """
    X, rms, cams = picked_point(name, pixels, cameras, what="point", path=path, max_error_px=max_error_px)
    depth = float(np.mean([c.points_in_cam(X[None])[0, 2] for c in cams]))
    focal = float(np.mean([c.focal for c in cams]))
    return X, max(rms, 0.5) * depth / focal / math.sqrt(len(cams))
