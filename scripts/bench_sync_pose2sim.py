"""Visual sync of the pose2sim videos trimmed by known frame counts: motion alone vs silhouette coherence.

The four 60 fps videos are genlocked (frame k of each is one instant). Each is re-encoded without its
first s_k frames (PTS from 0), so the true offsets are s_k - s_1 frames. Then ``sfm-face sync
--method visual`` runs on the copies: motion alone, with ``--cameras`` (the Qualisys
calibration, written as a cameras JSON for the videos' pixels: cam01/cam02 are 1080 px wide while the
calibration is for 1088, so their K is mapped through the affine between each video's median frame and
its 1088x1920 extrinsics still, as in ``bench_pose2sim.py``), and with ``--bootstrap`` also without a calibration (the
rig calibrated from the videos, capture/bootstrap.py), with ``--epipolar`` by the epipolar delays of keypoint
trajectories (capture/epipolar_sync.py, no calibration either). Prints per trim set the recovered
offsets in frames, their errors, confidences and seconds.

    python scripts/bench_sync_pose2sim.py [--sets 0,7,3,12 7,8,12,15 ...] [--random N --seed S] [--out /tmp/bench_sync]
        [--bootstrap] [--epipolar] [--skip-motion] [--skip-cameras]
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from sfm_face.capture import sync
from sfm_face.capture.config import SyncConfig, SyncMethod
from sfm_face.evaluate.pose2sim import qualisys_cameras_json, trim_copy

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "pose2sim_demo_singleperson"
CAMS = ("cam01", "cam02", "cam03", "cam04")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_sync_pose2sim"))
    ap.add_argument("--sets", nargs="*", default=["0,7,3,12"], help="trim sets, frames per video, comma-separated")
    ap.add_argument("--random", type=int, default=0, help="this many more random sets (0..15 frames)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-motion", action="store_true", help="no motion-only run")
    ap.add_argument("--skip-cameras", action="store_true", help="no run with the Qualisys calibration (--cameras)")
    ap.add_argument("--bootstrap", action="store_true", help="also sync without --cameras, calibrating from the videos "
                    "(capture/bootstrap.py, issue 17)")
    ap.add_argument("--epipolar", action="store_true", help="also sync without --cameras by the epipolar delays "
                    "(capture/epipolar_sync.py, issue 17)")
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
        # "epipolar" is the default visual sync without --cameras; "motion" is --no-epipolar.
        for label, cfg in (("motion", SyncConfig(method=SyncMethod.VISUAL, epipolar=False)),
                           ("silhouette", SyncConfig(method=SyncMethod.VISUAL, cameras=str(cams))),
                           ("bootstrap", SyncConfig(method=SyncMethod.VISUAL, bootstrap=True, epipolar=False)),
                           ("epipolar", SyncConfig(method=SyncMethod.VISUAL))):
            if (label == "motion" and args.skip_motion) or (label == "silhouette" and args.skip_cameras) or (
                    label == "bootstrap" and not args.bootstrap) or (label == "epipolar" and not args.epipolar):
                continue
            t0 = time.perf_counter()
            res = sync.measure_offsets(copies, cfg)
            sec = time.perf_counter() - t0
            got = np.array([p["offset_s"] * 60.0 for p in res["phones"].values()])
            conf = [p["confidence"] for p in res["phones"].values()][1:]
            exact = bool((np.round(got) == true).all())
            rows.append({"trims": trims, "method": label, "frames": got.round(2).tolist(), "error": (got - true).round(2).tolist(),
                         "exact": exact, "confidence": conf, "seconds": round(sec, 1)})
            if label == "epipolar":
                e = res.get("epipolar", {})
                rows[-1].update(path=e.get("path"), reason=e.get("reason"), epipolar_seconds=e.get("seconds"))
                print(f"  epipolar path {e.get('path')}: phones {e.get('phones')}; {e.get('reason') or 'ok'}; {e.get('seconds')} s")
            if label == "bootstrap":
                b = res.get("bootstrap", {})
                rows[-1].update(path=b.get("path"), reason=b.get("reason"), bootstrap_seconds=b.get("seconds"))
                print(f"  bootstrap path {b.get('path')}: {b.get('reason') or 'ok'}; {b.get('seconds')} s")
            print(f"trims {trims} {label:10s} offsets {np.round(got, 2).tolist()} error {np.round(got - true, 2).tolist()} "
                  f"exact after rounding: {exact}; confidence {[round(c, 2) for c in conf]}; {sec:.0f} s", flush=True)
    sil = [r for r in rows if r["method"] == "silhouette"]
    if sil:
        print(f"silhouette coherence: {sum(r['exact'] for r in sil)} of {len(sil)} trim sets exact; "
              f"largest |error| {max(abs(e) for r in sil for e in r['error']):.2f} frames")
    (out / "results.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
