"""Pose2Sim demo (4 phones far apart around a room): our sparse stage with checkerboard intrinsics.

Measured with scripts/bench_pose2sim.py (docs/rig.md, "Real videos: pose2sim registration"):
pycolmap's default pipeline registers none of the four first frames. With the board intrinsics,
ASIFT features (``FeatureConfig.affine_max_tilt``) and essential-matrix verification, the front
pair cam01+cam02 (49 degrees apart) registers on each camera's median frame (the person removed)
with a relative rotation 0.70 deg and a baseline direction 0.27 deg off the Qualisys calibration;
plain SIFT gave 14.7 deg (15 true matches of 185). The back cameras share no view with any other
camera: of each other pair's putative matches at most 9 agree with the Qualisys geometry.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2  # before pycolmap
import numpy as np
import pycolmap

from sfm_face import sparse
from sfm_face.capture.decode import frame_times, iter_frames
from sfm_face.config import FeatureConfig, MapperConfig, SparseConfig
from sfm_face.evaluate.poses import (
    poses_from_reconstruction,
    rotation_angle_deg,
    umeyama,
)
from sfm_face.geometry.camera import Camera
from sfm_face.stereo.calibration import calibrate_cameras, write_intrinsics_json
from sfm_face.workspace import Workspace
from tests.conftest import shared_dataset

CAMS = ("cam01", "cam02", "cam03", "cam04")


def test_front_pair_registers_with_the_qualisys_geometry(tmp_path: Path) -> None:
    data = shared_dataset("pose2sim_demo_singleperson")
    images = tmp_path / "images"
    images.mkdir()
    sizes = {}
    for cam in CAMS:
        video = data / "videos" / f"{cam}.mp4"
        every_4th = set(range(0, len(frame_times(video)), 4))  # the others are decoded but not converted to arrays
        frames = np.stack([f.image for f in iter_frames(video, indices=every_4th)])
        cv2.imwrite(str(images / f"{cam}.png"), np.median(frames, axis=0).astype(np.uint8))  # the static room
        sizes[cam] = (frames.shape[2], frames.shape[1])
    photos = sorted((data / "calibration" / "intrinsics").glob("int_cam0?_img/*.jpg"))
    raw = write_intrinsics_json(calibrate_cameras(photos, board=(4, 7), square=0.06), tmp_path / "raw.json", board=(4, 7), square=0.06)
    calib = json.loads(raw.read_text())
    for name, cam in calib["cameras"].items():
        w, h = sizes[name.split("_")[1]]
        if [w, h] != cam["image_size"]:
            # cam01/02 videos (1080x1920) are the 1088x1920 calibration frame scaled by 1080/1088 about
            # x = 0 and the middle row (bench_pose2sim.py measures it from the extrinsics stills).
            s, K = w / cam["image_size"][0], np.array(cam["K"])
            cam["K"] = [[K[0, 0] * s, 0, K[0, 2] * s], [0, K[1, 1] * s, (K[1, 2] - h / 2) * s + h / 2], [0, 0, 1]]
            cam["image_size"] = [w, h]
    intr = tmp_path / "intrinsics.json"
    intr.write_text(json.dumps(calib))

    ws = Workspace(tmp_path / "ws")
    cfg = SparseConfig(
        features=FeatureConfig(affine_max_tilt=5, max_image_size=1152),  # ASIFT for 49 degrees of viewpoint
        mapper=MapperConfig(intrinsics=str(intr), num_threads=2),  # intrinsics from a file are held fixed
    )
    model = sparse.run(images, ws, cfg).path
    rec = pycolmap.Reconstruction(str(model))
    est = {Path(n).stem: p for n, p in poses_from_reconstruction(rec).items()}
    assert {"cam01", "cam02"} <= set(est), f"registered {sorted(est)}"
    for img in rec.images.values():
        key = Path(img.name).stem
        cal = next(c for n, c in calib["cameras"].items() if key in n)
        assert img.camera.model.name == "FULL_OPENCV"
        assert abs(img.camera.params[0] / cal["K"][0][0] - 1) < 1e-3  # the calibrated focal length is kept
        assert abs(img.camera.params[2] - (cal["K"][0][2] + 0.5)) < 1e-6  # COLMAP pixel centres (+0.5)

    qual = json.loads((data / "calibration" / "cameras_opencv_derived.json").read_text())
    gt = {k: Camera.from_opencv(np.array(v["K"]), np.array(v["dist_k1k2p1p2_as_pose2sim"]), np.array(v["R_world_to_cam"]),
                                np.array(v["t_world_to_cam_m"]), int(v["width"]), int(v["height"]), name=k) for k, v in qual.items()}
    a, b = est["cam01"], est["cam02"]
    rel_err = float(rotation_angle_deg((b.R @ a.R.T) @ (gt["cam02"].R @ gt["cam01"].R.T).T))
    d_est = a.R @ (b.centre - a.centre)
    d_gt = gt["cam01"].R @ (gt["cam02"].centre - gt["cam01"].centre)
    dir_err = float(np.degrees(np.arccos(np.clip(d_est @ d_gt / np.linalg.norm(d_est) / np.linalg.norm(d_gt), -1, 1))))
    # Measured: 0.70 deg and 0.27 deg (plain SIFT: 14.7 and 24.8).
    assert rel_err < 2.0 and dir_err < 2.0, (rel_err, dir_err)
    if len(est) >= 3:  # a back camera registered: it must then be right too
        names = sorted(est)
        src = np.array([est[n].centre for n in names])
        dst = np.array([gt[n].centre for n in names])
        s, R, t = umeyama(src, dst)
        err = np.linalg.norm((s * (R @ src.T)).T + t - dst, axis=1)
        assert err.max() < 0.1 * np.linalg.norm(dst[:, None] - dst[None], axis=2).max(), dict(zip(names, err, strict=True))
