"""The focal length a ChArUco board gives in rig mode: a calibration target of known geometry, seen by every phone.

Rig mode (videos, docs/rig.md) shares one focal length between the phones of one image size and takes it from the
rig adjustment's cost, which is nearly flat in it: the subject is small against its distance, so the focal length
trades with that distance, and it came out -0.9 to +0.3% off on the benchmark's head (docs/scale.md). The structure
is then scaled against the phones' layout by about as much, and the board, which stands by the subject, measures the
structure, not the layout.

The board stands still with the phones, so in the rig's frame (the reference phone's camera frame) it is one object
with one pose, seen by every phone through the rig's ``sensor_from_rig``. :func:`rig_board_focal` fits, to the board's
corners in every image, one focal length per image size, the board's pose in the rig and its scale (units per mm), the
rig's layout as mapped but for each phone's rotation in the rig, which may turn under a prior of ``rotation_sigma_deg``
(a reprojection least squares, each view weighted by its corners' noise: the RMS of a homography fitted to them, which
a plane's corners obey exactly). The rotations matter: the rig adjustment's are 0.02-0.28 degrees off (docs/rig.md),
and held as mapped they pulled the focal length 0.5-0.7% off on one capture even with the true corners. Each phone
alone fixes the focal length badly (a board seen nearly face-on, or small and far, trades focal length for tilt: one
phone alone 0.01% to 43% off); tied through the rig the views fix it together, the baselines triangulating the board. The scale stage sets the result, adjusts the rig
again with it (:func:`sfm_face.sfm.rig.readjust_with_focal`) and repeats until the focal length stops moving, then
measures the board on that model.

Free per-view board poses (OpenCV's ``calibrateCamera`` with the principal point, aspect ratio and distortion held)
were tried first: -0.23% and -0.83% off on two captures where this fit gives +0.12% and +0.03% (docs/scale.md).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from sfm_face.scale.board import Detection
from sfm_face.scale.spec import BoardSpec

logger = logging.getLogger(__name__)

MIN_VIEW_SIGMA_PX = 0.02  # floor of a view's corner noise (a homography fitted exactly to few corners is no weight)


@dataclass(frozen=True, kw_only=True)
class FocalEstimate:
    """The board's focal length for the cameras of one image size."""

    size: str  # "WxH"
    camera_ids: list[int]  # the pycolmap cameras of that size
    before_px: float  # their focal length in the model (the mean, when they differ)
    focal_px: float  # the board's
    sigma_px: float  # its standard deviation from the fit (the images of one phone at several instants show the board
    # in one pose: their errors are not independent, so this under-states it)
    views: int  # images used
    phones: int  # cameras (phones) among them


@dataclass(frozen=True, kw_only=True)
class RigBoardFit:
    """What :func:`rig_board_focal` fitted."""

    focal: list[FocalEstimate]  # per image size
    mm_per_unit: float  # the board's scale in the fit (1 / units per mm), the rig's layout held
    rms_weighted: float  # RMS of the residuals over each view's corner noise (1: the corners' own noise)
    view_sigma_px: dict[str, float]  # per phone, the median corner noise of its views
    rotation_moved_deg: dict[str, float]  # per phone, how far the fit turned its rotation in the rig from the mapped one


def _homography_sigma(object_xy: NDArray[np.float64], uv: NDArray[np.float64]) -> float:
    """Corner noise (px) of one view: the RMS of a homography fitted to its (N, 2) corners, per degree of freedom."""
    H, _ = cv2.findHomography(object_xy, uv, 0)
    if H is None:
        return float("inf")
    p = cv2.perspectiveTransform(object_xy.reshape(-1, 1, 2), H).reshape(-1, 2)
    return max(float(np.sqrt(np.sum((p - uv) ** 2) / max(2 * len(uv) - 8, 1))), MIN_VIEW_SIGMA_PX)


def _sensors(rec: pycolmap.Reconstruction) -> dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Camera id -> (R, t) of ``sensor_from_rig`` (identity for the reference sensor), for the rigs' cameras."""
    out: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    for rig in rec.rigs.values():
        for sid in rig.sensor_ids():
            if sid.type != pycolmap.SensorType.CAMERA:
                continue
            if rig.is_ref_sensor(sid):
                out[sid.id] = (np.eye(3), np.zeros(3))
            elif rig.has_sensor_from_rig(sid):
                pose = rig.sensor_from_rig(sid)
                out[sid.id] = (np.asarray(pose.rotation.matrix(), np.float64), np.asarray(pose.translation, np.float64))
    return out


def rig_board_focal(detections: list[Detection], rec: pycolmap.Reconstruction, board: BoardSpec, mm_per_unit: float, *,
                    min_corners: int, rotation_sigma_deg: float = 0.1, min_cameras: int = 2) -> RigBoardFit | None:
    """The focal length per image size, the board's pose in the rig and its scale that fit the board's corners in every
    image of a rig model (see the module docstring).

    The corners are undistorted with each image's camera (its principal point and distortion held) into pinhole pixels
    at the model's focal length, centred on the image; the fit starts from the model's focal length, the board's pose
    in the view with most corners (``cv2.solvePnP``) and ``mm_per_unit`` (the triangulated board's).

    Args:
        detections: The corners each registered image shows (COLMAP pixels).
        rec: A rig model (images of one instant in one frame, the phones' ``sensor_from_rig``).
        board: The printed board.
        mm_per_unit: The board's scale to start from.
        min_corners: A view takes part with this many corners.
        rotation_sigma_deg: Each phone's rotation in the rig (``sensor_from_rig``, the reference's excepted) may move by
            about this much in the fit (a prior of this standard deviation, counted once per view of that phone: the
            instants repeat one board pose); 0 holds the rotations as mapped.
        min_cameras: The fit needs views of this many phones (one phone sees the board at one angle).

    Returns:
        The fit, or None when fewer than ``min_cameras`` phones of the rig see the board.
    """
    object_mm = np.asarray(board.board().getChessboardCorners(), np.float64).reshape(-1, 3)
    sensors = _sensors(rec)
    by_name = {im.name: im for im in rec.images.values() if im.has_pose and im.camera_id in sensors}
    sizes: dict[tuple[int, int], list[int]] = defaultdict(list)
    for cid in sorted({im.camera_id for im in by_name.values()}):
        cam = rec.cameras[cid]
        sizes[(int(cam.width), int(cam.height))].append(cid)
    group = {cid: g for g, ids in enumerate(sizes.values()) for cid in ids}
    f0 = np.array([np.mean([rec.cameras[c].mean_focal_length() for c in ids]) for ids in sizes.values()])
    centre = np.array([[w / 2.0 - 0.5, h / 2.0 - 0.5] for w, h in sizes])  # OpenCV's pixel centres
    views: list[tuple[int, NDArray[np.int64], NDArray[np.float64], float]] = []  # camera, corner ids, pinhole px, noise
    for d in sorted(detections, key=lambda d: d.name):
        im = by_name.get(d.name)
        if im is None or len(d.ids) < min_corners:
            continue
        g = group[im.camera_id]
        uv = np.asarray(rec.cameras[im.camera_id].cam_from_img(d.pixels), np.float64).reshape(-1, 2) * f0[g] + centre[g]
        views.append((im.camera_id, d.ids, uv, _homography_sigma(object_mm[d.ids, :2], uv)))
    cams_seen = sorted({v[0] for v in views})
    if len(cams_seen) < min_cameras:
        return None
    G = len(f0)
    # the start: the board's pose in the view with most corners, carried into the rig frame
    cid, ids, uv, _ = max(views, key=lambda v: (len(v[1]), -v[0]))
    g = group[cid]
    K = np.array([[f0[g], 0.0, centre[g, 0]], [0.0, f0[g], centre[g, 1]], [0.0, 0.0, 1.0]])
    ok, rvec, tvec = cv2.solvePnP(object_mm[ids], uv, K, None)
    if not ok:
        return None
    Rk, tk = sensors[cid]
    u0 = 1.0 / mm_per_unit
    R_board0 = Rk.T @ Rotation.from_rotvec(np.asarray(rvec, np.float64).ravel()).as_matrix()  # rig_from_board's rotation
    t_board0 = Rk.T @ (u0 * np.asarray(tvec, np.float64).ravel() - tk)
    # every corner observation at once: its board point (mm), pinhole pixel, view's sensor_from_rig, size group, noise
    obs_view = np.concatenate([np.full(len(v[1]), k) for k, v in enumerate(views)])
    obs_mm = object_mm[np.concatenate([v[1] for v in views])]
    obs_uv = np.concatenate([v[2] for v in views])
    obs_R = np.array([sensors[v[0]][0] for v in views])[obs_view]
    obs_t = np.array([sensors[v[0]][1] for v in views])[obs_view]
    g_all = np.array([group[v[0]] for v in views])
    obs_g = g_all[obs_view]
    obs_sig = np.array([v[3] for v in views])[obs_view]
    # the phones whose rotation may move (not the reference: it is the rig's frame), each observation's index among them
    movable = [c for c in cams_seen if sensors[c][1].any() or not np.allclose(sensors[c][0], np.eye(3))] if rotation_sigma_deg > 0 else []
    slot = {c: i for i, c in enumerate(movable)}
    obs_slot = np.array([slot.get(v[0], -1) for v in views])[obs_view]
    prior_w = np.array([np.sqrt(sum(v[0] == c for v in views)) for c in movable]) / np.radians(max(rotation_sigma_deg, 1e-12))
    P = G + 7  # where the rotation corrections start in x

    def residuals(x: NDArray[np.float64]) -> NDArray[np.float64]:
        f = f0 * np.exp(x[:G])
        Rb = Rotation.from_rotvec(x[G + 1 : G + 4]).as_matrix() @ R_board0
        X_rig = np.exp(x[G]) * obs_mm @ Rb.T + x[G + 4 : G + 7]
        R = obs_R
        if movable:
            dR = np.concatenate([Rotation.from_rotvec(x[P:].reshape(-1, 3)).as_matrix(), np.eye(3)[None]])
            R = np.einsum("mij,mjk->mik", dR[obs_slot], obs_R)  # slot -1: the identity (the reference phone)
        X = np.einsum("mij,mj->mi", R, X_rig) + obs_t  # (M, 3) in each observation's camera frame
        r = ((f[obs_g][:, None] * X[:, :2] / X[:, 2:3] + centre[obs_g] - obs_uv) / obs_sig[:, None]).ravel()
        if not movable:
            return r
        return np.concatenate([r, (x[P:].reshape(-1, 3) * prior_w[:, None]).ravel()])

    x0 = np.concatenate([np.zeros(G), [np.log(u0)], np.zeros(3), t_board0, np.zeros(3 * len(movable))])
    sol = least_squares(residuals, x0, method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    r = sol.fun[: 2 * len(obs_view)]
    dof = max(len(sol.fun) - len(x0), 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * float(sol.fun @ sol.fun) / dof
        sd_log = np.sqrt(np.clip(np.diag(cov)[:G], 0.0, None))
    except np.linalg.LinAlgError:
        sd_log = np.full(G, np.inf)
    f = f0 * np.exp(sol.x[:G])
    focal = []
    for gi, ((w, h), ids_g) in enumerate(sizes.items()):
        n_views = int(np.sum(g_all == gi))
        if n_views == 0:
            continue
        focal.append(FocalEstimate(size=f"{w}x{h}", camera_ids=list(ids_g), before_px=float(f0[gi]), focal_px=float(f[gi]),
                                   sigma_px=float(f[gi] * sd_log[gi]), views=n_views,
                                   phones=len({v[0] for v, gv in zip(views, g_all, strict=True) if gv == gi})))
    phone_sigma: dict[int, list[float]] = defaultdict(list)
    for v in views:
        phone_sigma[v[0]].append(v[3])
    names = {im.camera_id: im.name.split("/")[0] for im in by_name.values()}
    turned = {names[c]: float(np.degrees(np.linalg.norm(sol.x[P + 3 * i : P + 3 * i + 3]))) for i, c in enumerate(movable)}
    return RigBoardFit(focal=focal, mm_per_unit=float(np.exp(-sol.x[G])), rms_weighted=float(np.sqrt(np.mean(r**2))),
                       view_sigma_px={names[c]: float(np.median(s)) for c, s in sorted(phone_sigma.items())}, rotation_moved_deg=turned)


def as_record(est: FocalEstimate) -> dict[str, Any]:
    """The estimate as a row of scale.json's ``details.focal``."""
    return {"size": est.size, "before_px": est.before_px, "focal_px": est.focal_px, "change_rel": est.focal_px / est.before_px - 1.0,
            "sigma_px": est.sigma_px, "views": est.views, "phones": est.phones}
