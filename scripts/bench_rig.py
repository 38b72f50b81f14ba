#!/usr/bin/env python
"""Rig mode against the single best instant on a synthetic video capture, with ground truth.

    python scripts/bench_rig.py OUT [--mesh ../shared/data/spot_cow/cow.obj] [--size 640x360]
        [--fps 15] [--instants 8] [--turn 40] [--no-resample] [--until dense|mesh] [--rig-only]

Renders 4 static phones filming the mesh turning by ``--turn`` degrees (and nodding) over 3 s
into OUT/capture (kept and reused), then runs `sfm-face run` twice as far as the dense stage
(``--until mesh``: the mesh stage too): ``--mode rig`` (OUT/rig) and ``--mode static`` with the
same masks (OUT/static; not with ``--rig-only``). Prints per instant what registered, the
phone-to-phone relative poses against the static phones' truth, and the dense clouds' (and
meshes' vertices') accuracy (90%) and completeness over the GT surface seen by two or more
phones at one of the instants (0.6% of the diagonal), with the seconds of each run. Everything
is scored in the subject frame (:mod:`sfm_face.evaluate.rig`, as `sfm-face evaluate WS --gt
OUT/capture/gt`), each image against its own ``cam_from_subject``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2  # noqa: F401 - before pycolmap (see docs/troubleshooting.md)
import numpy as np
import pycolmap

from sfm_face import pipeline
from sfm_face.capture.config import KeyframeConfig, MaskConfig, MaskMode
from sfm_face.dense.ply import read_points_ply
from sfm_face.evaluate.rig import evaluate, load_rig_ground_truth
from sfm_face.geometry import frame
from sfm_face.surface.poisson import read_mesh_ply
from sfm_face.surface.stage import latest_mesh
from sfm_face.workspace import Workspace


def render(out: Path, mesh: Path, size: str, fps: float, turn: float) -> Path:
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.video import VideoConfig, render_videos

    if (out / "videos" / "phone4.mp4").exists():
        return out
    w, h = (int(v) for v in size.lower().split("x"))
    cfg = VideoConfig(
        rig=PhoneRigConfig(num_phones=4, width=w, height=h), duration_s=3.0, fps=fps, max_offset_s=0.5,
        turn_deg=turn, nod_deg=8.0 if turn else 0.0, seed=2,
    )
    return render_videos(mesh, out, cfg)


def scores(ws: Workspace, capture: Path, instants: list[str] | None, icp: bool, geometry: str = "dense") -> dict:
    gt = load_rig_ground_truth(capture, json.loads((ws.root / "keyframes.json").read_text()))
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    if geometry == "mesh":
        xyz = read_mesh_ply(latest_mesh(ws)).vertices
        xyz = frame.in_colmap(ws, xyz)  # the mesh is in the model frame: back to sparse/0's
    else:
        pts = read_points_ply(ws.root / "dense" / "points.ply")
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    return evaluate(rec, xyz, gt, instants=instants, icp=icp)


def main() -> None:
    """Run both modes and print the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--mesh", type=Path, default=Path("../shared/data/spot_cow/cow.obj"))
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--instants", type=int, default=8)
    ap.add_argument("--turn", type=float, default=40.0)
    ap.add_argument("--no-resample", action="store_true")
    ap.add_argument("--until", choices=("dense", "mesh"), default="dense")
    ap.add_argument("--rig-only", action="store_true", help="skip the static-mode run")
    args = ap.parse_args()
    cap = render(args.out / "capture", args.mesh, args.size, args.fps, args.turn)
    videos = [str(p) for p in sorted((cap / "videos").glob("phone*.mp4"))]
    kf = KeyframeConfig(num_keyframes=args.instants, resample=not args.no_resample)
    rows = []
    modes = (pipeline.VideoMode.RIG,) if args.rig_only else (pipeline.VideoMode.RIG, pipeline.VideoMode.STATIC)
    for mode in modes:
        ws = Workspace(args.out / str(mode))
        masks = MaskConfig(mode=MaskMode.MOTION, margin_px=pipeline.RIG_MASK_MARGIN_PX)
        cfg = pipeline.PipelineConfig(keyframes=kf, until=pipeline.Stage(args.until), video_mode=mode, masks=masks)
        t0 = time.perf_counter()
        pipeline.run(videos, ws, cfg)
        secs = time.perf_counter() - t0
        geoms = ("dense", "mesh") if args.until == "mesh" else ("dense",)
        if mode is pipeline.VideoMode.RIG:
            figs = scores(ws, cap, None, icp=False)
            rig = ws.read_report()["stages"]["mapping"].get("rig", {})
            print(f"rig: subject turned {rig.get('subject_motion_deg', float('nan')):.1f} deg; shared focal {rig.get('shared_focal_px')}")
            for name, v in rig.get("instants", {}).items():
                print(f"  {name}: {v['registered_images']}/{v['images']} phones, reprojection {v['reprojection_error_px']:.2f} px")
            for phone, v in figs["relative_poses"].items():
                print(f"  {phone} from phone1: rotation {v['rotation_deg']:.3f} deg, baseline {100 * v['translation_share']:.2f}%")
            print(f"  images: centre error median {100 * figs['centre_error_median_share']:.3f}% of the diagonal, "
                  f"rotation error median {figs['cameras']['rotation_median_deg']:.3f} deg")
            instants, icp = None, False
        else:
            instants, icp = [Path(pipeline.best_instant_images(ws)[0]).name], True
        for geom in geoms:
            figs = scores(ws, cap, instants, icp=icp, geometry=geom)
            s = figs["surface"]
            rows.append((str(mode), geom, secs, figs["registered_images"], figs["images"], s["num_points"],
                         100 * s["accuracy_rel"], 100 * s["completeness"]))
    print(f"{'mode':<8} {'geometry':<8} {'seconds':>8} {'registered':>11} {'points':>8} {'accuracy %':>11} {'completeness %':>15}")
    for mode, geom, secs, reg, n, pts, acc, comp in rows:
        print(f"{mode:<8} {geom:<8} {secs:8.1f} {reg:>5}/{n:<5} {pts:8d} {acc:11.3f} {comp:15.1f}")


if __name__ == "__main__":
    main()
