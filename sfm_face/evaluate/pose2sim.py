"""The pose2sim demo set (../shared/data/pose2sim_demo_singleperson, docs/capture_sync.md): its Qualisys
calibration for the videos' own pixels, and trimmed copies of its genlocked videos (known offsets).

Used by the sync tests and benchmarks (scripts/bench_sync_pose2sim.py, scripts/bench_pose2sim.py).
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from sfm_face.capture.decode import iter_frames, probe
from sfm_face.synthetic.video import x264_options

CAMS = ("cam01", "cam02", "cam03", "cam04")  # the four video cameras, phone1..phone4 in that order


def trim_copy(src: Path, dst: Path, skip: int) -> None:
    """Re-encode ``src`` without its first ``skip`` frames, PTS restarting at 0 (60 fps, H.264)."""
    tb = Fraction(1, 15360)
    with av.open(str(src)) as ci, av.open(str(dst), "w") as co:
        vi = ci.streams.video[0]
        vo = co.add_stream("libx264", rate=60)
        vo.width, vo.height = vi.codec_context.width, vi.codec_context.height
        vo.pix_fmt = "yuv420p"
        vo.options = x264_options(crf=23, preset="ultrafast")
        vo.time_base = tb
        vo.codec_context.time_base = tb
        for j, f in enumerate(ci.decode(vi)):
            if j < skip:
                continue
            g = f.reformat(format="yuv420p")
            g.pts = (j - skip) * 256
            g.time_base = tb
            for p in vo.encode(g):
                co.mux(p)
        for p in vo.encode():
            co.mux(p)


def video_from_still(median: np.ndarray, still: np.ndarray) -> np.ndarray:
    """(2, 3) affine x_still = A [x_video, 1] (OpenCV pixels), SIFT + RANSAC."""
    sift = cv2.SIFT_create(4000)
    ka, da = sift.detectAndCompute(cv2.cvtColor(median, cv2.COLOR_BGR2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(still, cv2.COLOR_BGR2GRAY), None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.7 * n.distance]
    pa = np.float32([ka[m.queryIdx].pt for m in good])
    pb = np.float32([kb[m.trainIdx].pt for m in good])
    A, _ = cv2.estimateAffine2D(pa, pb, ransacReprojThreshold=1.5)
    return np.asarray(A, np.float64)


def qualisys_cameras_json(data: Path, out: Path) -> Path:
    """The Qualisys calibration as a cameras JSON (docs/capture_sync.md) for the videos' own pixels, keys phone1..phone4."""
    src = json.loads((data / "calibration" / "cameras_opencv_derived.json").read_text())
    cams = {}
    for k, cam in enumerate(CAMS):
        video = data / "videos" / f"{cam}.mp4"
        info = probe(video)
        h, w = info.height, info.width
        K = np.array(src[cam]["K"], dtype=np.float64)
        still = cv2.imread(str(data / "calibration" / "extrinsics" / f"{cam}_ext.png"))
        if still.shape[:2] != (h, w):  # the still was taken at another crop: map it onto the video's median frame
            median = np.median(np.stack([f.image for f in iter_frames(video) if f.index % 5 == 0]), axis=0).astype(np.uint8)
            A = video_from_still(median, still)  # x_still = a x_video + b  =>  K_video = diag(1/a) (K_still - b)
            K[0] = [K[0, 0] / A[0, 0], 0.0, (K[0, 2] - A[0, 2]) / A[0, 0]]
            K[1] = [0.0, K[1, 1] / A[1, 1], (K[1, 2] - A[1, 2]) / A[1, 1]]
        cams[f"phone{k + 1}"] = {"K": K.tolist(), "dist": [*src[cam]["dist_k1k2p1p2_as_pose2sim"], 0.0], "image_size": [w, h],
                                 "R": src[cam]["R_world_to_cam"], "t": src[cam]["t_world_to_cam_m"]}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cameras": cams}, indent=1))
    return out
