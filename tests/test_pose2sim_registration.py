"""Pose2Sim demo (4 phones far apart around a room): our sparse stage with checkerboard intrinsics.

Measured with scripts/bench_pose2sim.py (docs/rig.md, "Real videos: pose2sim registration"):
on the first frames with the person masked out, only the front pair cam01+cam02 registers,
with the calibrated focal lengths kept, and a relative rotation 14.7 deg off the Qualisys one
(baseline direction 24.8 deg off): the views share too few true matches (15 of 185 putative).
pycolmap's default pipeline registers none. This test checks that the calibrated intrinsics are applied (FULL_OPENCV, COLMAP pixel
centres) and kept through mapping; the wrong front-pair geometry is recorded, not asserted.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2  # before pycolmap
import numpy as np
import pycolmap

from sfm_face import sparse
from sfm_face.capture.decode import iter_frames
from sfm_face.capture.masks import background_model, subject_mask
from sfm_face.config import MapperConfig, SparseConfig
from sfm_face.evaluate.poses import poses_from_reconstruction
from sfm_face.stereo.calibration import calibrate_cameras, write_intrinsics_json
from sfm_face.workspace import Workspace
from tests.conftest import shared_dataset

CAMS = ("cam01", "cam02", "cam03", "cam04")


def test_calibrated_intrinsics_are_applied_and_kept(tmp_path: Path) -> None:
    data = shared_dataset("pose2sim_demo_singleperson")
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    sizes = {}
    for cam in CAMS:
        frames = [f.image for k, f in enumerate(iter_frames(data / "videos" / f"{cam}.mp4")) if k % 4 == 0]
        person = subject_mask(frames[0], background_model(frames))
        cv2.imwrite(str(images / f"{cam}.png"), frames[0])
        cv2.imwrite(str(masks / f"{cam}.png.png"), 255 - cv2.dilate(person, np.ones((31, 31), np.uint8)))
        sizes[cam] = (frames[0].shape[1], frames[0].shape[0])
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
    mapper = MapperConfig(intrinsics=str(intr), num_threads=2)  # intrinsics from a file are held fixed
    model = sparse.run(images, ws, SparseConfig(mapper=mapper), masks_folder=masks)
    rec = pycolmap.Reconstruction(str(model))
    est = {Path(n).stem: p for n, p in poses_from_reconstruction(rec).items()}
    assert {"cam01", "cam02"} <= set(est), f"registered {sorted(est)}"
    for img in rec.images.values():
        key = Path(img.name).stem
        cal = next(c for n, c in calib["cameras"].items() if key in n)
        assert img.camera.model.name == "FULL_OPENCV"
        assert abs(img.camera.params[0] / cal["K"][0][0] - 1) < 1e-3  # the calibrated focal length is kept
        assert abs(img.camera.params[2] - (cal["K"][0][2] + 0.5)) < 1e-6  # COLMAP pixel centres (+0.5)
    # Not asserted: the front pair's geometry is wrong (relative rotation 14.7 deg off Qualisys,
    # too few true matches across 49 degrees of viewpoint); docs/rig.md records it.
