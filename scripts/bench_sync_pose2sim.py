"""Visual sync of the pose2sim videos trimmed by known frame counts: motion alone vs silhouette coherence.

The four 60 fps videos are genlocked (frame k of each is one instant). Each is re-encoded without its
first s_k frames (PTS from 0), so the true offsets are s_k - s_1 frames. Then ``sfm-face sync
--method visual`` runs twice on the copies: motion alone, and with ``--cameras`` (the Qualisys
calibration, written as a cameras JSON for the videos' pixels: cam01/cam02 are 1080 px wide while the
calibration is for 1088, so their K is mapped through the affine between each video's median frame and
its 1088x1920 extrinsics still, as in ``bench_pose2sim.py``). Prints per trim set the recovered
offsets in frames, their errors, confidences and seconds.

    python scripts/bench_sync_pose2sim.py [--sets 0,7,3,12 7,8,12,15 ...] [--random N --seed S] [--out /tmp/bench_sync]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import time
from fractions import Fraction
from pathlib import Path
from types import ModuleType

import av
import cv2
import numpy as np

from sfm_face.capture import sync
from sfm_face.capture.config import SyncConfig, SyncMethod
from sfm_face.capture.decode import iter_frames

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "pose2sim_demo_singleperson"
CAMS = ("cam01", "cam02", "cam03", "cam04")


def trim_copy(src: Path, dst: Path, skip: int) -> None:
    """Re-encode ``src`` without its first ``skip`` frames, PTS restarting at 0 (60 fps, H.264)."""
    tb = Fraction(1, 15360)
    with av.open(str(src)) as ci, av.open(str(dst), "w") as co:
        vi = ci.streams.video[0]
        vo = co.add_stream("libx264", rate=60)
        vo.width, vo.height = vi.codec_context.width, vi.codec_context.height
        vo.pix_fmt = "yuv420p"
        vo.options = {"crf": "23", "preset": "ultrafast"}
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


def _bench_pose2sim() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_pose2sim", Path(__file__).resolve().parent / "bench_pose2sim.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def qualisys_cameras_json(data: Path, out: Path) -> Path:
    """The Qualisys calibration as a cameras JSON (docs/capture_sync.md) for the videos' own pixels, keys phone1..phone4."""
    src = json.loads((data / "calibration" / "cameras_opencv_derived.json").read_text())
    cams = {}
    for k, cam in enumerate(CAMS):
        frames = [f.image for f in iter_frames(data / "videos" / f"{cam}.mp4") if f.index % 5 == 0]
        median = np.median(np.stack(frames), axis=0).astype(np.uint8)
        h, w = median.shape[:2]
        K = np.array(src[cam]["K"], dtype=np.float64)
        still = cv2.imread(str(data / "calibration" / "extrinsics" / f"{cam}_ext.png"))
        if still.shape[:2] != (h, w):
            A = _bench_pose2sim().video_from_still(median, still)  # x_still = a x_video + b  =>  K_video = diag(1/a) (K_still - b)
            K[0] = [K[0, 0] / A[0, 0], 0.0, (K[0, 2] - A[0, 2]) / A[0, 0]]
            K[1] = [0.0, K[1, 1] / A[1, 1], (K[1, 2] - A[1, 2]) / A[1, 1]]
        cams[f"phone{k + 1}"] = {"K": K.tolist(), "dist": [*src[cam]["dist_k1k2p1p2_as_pose2sim"], 0.0], "image_size": [w, h],
                                 "R": src[cam]["R_world_to_cam"], "t": src[cam]["t_world_to_cam_m"]}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cameras": cams}, indent=1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_sync_pose2sim"))
    ap.add_argument("--sets", nargs="*", default=["0,7,3,12"], help="trim sets, frames per video, comma-separated")
    ap.add_argument("--random", type=int, default=0, help="this many more random sets (0..15 frames)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-motion", action="store_true", help="only the silhouette run")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    cams = out / "cameras.json"
    if not cams.exists():
        qualisys_cameras_json(args.data, cams)
    sets = [tuple(int(x) for x in s.split(",")) for s in args.sets]
    rng = np.random.default_rng(args.seed)
    sets += [tuple(int(x) for x in rng.integers(0, 16, len(CAMS))) for _ in range(args.random)]
    rows = []
    for trims in sets:
        copies = []
        for cam, s in zip(CAMS, trims, strict=True):
            p = out / f"{cam}_trim{s}.mp4"
            if not p.exists():
                trim_copy(args.data / "videos" / f"{cam}.mp4", p, s)
            copies.append(p)
        true = np.array([s - trims[0] for s in trims], dtype=np.float64)
        for label, cfg in (("motion", SyncConfig(method=SyncMethod.VISUAL)),
                           ("silhouette", SyncConfig(method=SyncMethod.VISUAL, cameras=str(cams)))):
            if label == "motion" and args.skip_motion:
                continue
            t0 = time.perf_counter()
            res = sync.measure_offsets(copies, cfg)
            sec = time.perf_counter() - t0
            got = np.array([p["offset_s"] * 60.0 for p in res["phones"].values()])
            conf = [p["confidence"] for p in res["phones"].values()][1:]
            exact = bool((np.round(got) == true).all())
            rows.append({"trims": trims, "method": label, "frames": got.round(2).tolist(), "error": (got - true).round(2).tolist(),
                         "exact": exact, "confidence": conf, "seconds": round(sec, 1)})
            print(f"trims {trims} {label:10s} offsets {np.round(got, 2).tolist()} error {np.round(got - true, 2).tolist()} "
                  f"exact after rounding: {exact}; confidence {[round(c, 2) for c in conf]}; {sec:.0f} s", flush=True)
    sil = [r for r in rows if r["method"] == "silhouette"]
    print(f"silhouette coherence: {sum(r['exact'] for r in sil)} of {len(sil)} trim sets exact; "
          f"largest |error| {max(abs(e) for r in sil for e in r['error']):.2f} frames")
    (out / "results.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
