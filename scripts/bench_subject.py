#!/usr/bin/env python
"""Subject isolation with nothing given: mask IoU, dense points on the subject, accuracy, completeness, times.

    python scripts/bench_subject.py CAPTURE [CAPTURE ...] [--out DIR] [--with-all]
    python scripts/bench_subject.py demo spot head640 [--out DIR] [--seeds 0,1,2]   # render the issue's three rows first

CAPTURE is a `sfm-face synth` capture folder (images/ and gt/) or one of the names ``demo`` (the demo's
capture: the sample cow's head, 4 phones 960x540 in the barn), ``spot`` (../shared/data/spot_cow, same
rig) and ``head640`` (the sample head, 4 phones 640x360). For each, the product path runs with its
defaults and nothing but the images: sparse -> subject (auto) -> camera refinement -> dense. Printed per
capture: the mask IoU of every image against the GT silhouettes (median, min), the share of dense points
within 2% of the GT diagonal from the GT surface (on the subject), accuracy (90%) and completeness at 0.6%
of the diagonal (aligned by camera centres, and after ICP), the relative rotation error of the cameras
and the seconds of every stage. ``--with-all`` adds the peer row: the same capture with ``--subject all``
(what the pipeline did before: dense on the whole frames).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from sfm_face import dense, sparse, subject
from sfm_face.config import SparseConfig
from sfm_face.dense.refine import RefineConfig
from sfm_face.dense.refine import run as refine
from sfm_face.evaluate.masks import mask_ious
from sfm_face.evaluate.run import EvaluateConfig
from sfm_face.evaluate.run import run as evaluate
from sfm_face.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]


def render(name: str, out: Path, seed: int = 0) -> Path:
    """Render one of the named captures into ``out`` (reused when already there); ``seed`` sets the phones'
    height jitter and the sensor noise (another capture of the same subject and rig)."""
    import dataclasses

    from sfm_face.demo import DemoConfig
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import StillsConfig, render_stills

    cap = out / (f"capture_{name}" if seed == 0 else f"capture_{name}_seed{seed}")
    if (cap / "gt" / "images.txt").exists():
        return cap
    if name == "demo":
        cfg = DemoConfig().stills
    elif name == "spot":
        cfg = StillsConfig(rig=PhoneRigConfig(width=960, height=540, num_phones=4))
    elif name == "head640":
        cfg = StillsConfig(rig=PhoneRigConfig(num_phones=4, width=640, height=360, arc_deg=90.0, height_jitter=0.05))
    else:
        raise SystemExit(f"{name}: not a capture folder nor one of demo, spot, head640")
    cfg = dataclasses.replace(cfg, seed=seed, rig=dataclasses.replace(cfg.rig, seed=seed))
    mesh = REPO.parent / "shared" / "data" / "spot_cow" / "cow.obj" if name == "spot" else make_sample_head(out / "head")
    render_stills(mesh, cap, cfg)
    return cap


def on_subject_share(ws: Workspace, gt_dir: Path, within_rel: float = 0.02) -> float:
    """Share of the dense points within ``within_rel`` of the GT diagonal from the GT surface (camera-centre alignment)."""
    import open3d as o3d
    import pycolmap

    from sfm_face.evaluate.poses import poses_from_reconstruction, umeyama
    from sfm_face.evaluate.surface import apply_similarity, distances_to_mesh, load_surface_gt

    est = poses_from_reconstruction(pycolmap.Reconstruction(str(ws.sparse_model_dir(0))))
    gt = poses_from_reconstruction(pycolmap.Reconstruction(str(gt_dir)))
    names = sorted(set(est) & set(gt))
    s, R, t = umeyama(np.array([est[n].centre for n in names]), np.array([gt[n].centre for n in names]))
    pts = np.asarray(o3d.io.read_point_cloud(str(ws.root / "dense" / "points.ply")).points, np.float64)
    if len(pts) == 0:
        return 0.0
    g = load_surface_gt(gt_dir)
    d = distances_to_mesh(apply_similarity(pts, s, R, t), g.vertices, g.triangles)
    return float(np.mean(d <= within_rel * g.diagonal))


def run_one(cap: Path, ws_dir: Path, mode: str) -> dict[str, Any]:
    """The product path on ``cap``'s images with ``--subject mode``; the figures."""
    ws = Workspace(ws_dir)
    times: dict[str, float] = {}
    t = time.perf_counter()
    sparse.run(cap / "images", ws, SparseConfig())
    times["sparse"] = time.perf_counter() - t
    t = time.perf_counter()
    subject.run(ws, subject.parse_subject(mode))
    times["subject"] = time.perf_counter() - t
    t = time.perf_counter()
    refine(ws, RefineConfig(), dense.DenseConfig(), SparseConfig().mapper)
    times["refine"] = time.perf_counter() - t
    t = time.perf_counter()
    dense.run(ws, dense.DenseConfig())
    times["dense"] = time.perf_counter() - t
    out: dict[str, Any] = {"capture": cap.name, "subject": mode, "seconds": {k: round(v, 1) for k, v in times.items()}}
    if ws.masks_dir.is_dir():
        ious = mask_ious(ws, cap / "gt")
        out["mask_iou"] = ious
        out["mask_iou_median"] = float(np.median(list(ious.values())))
        out["mask_iou_min"] = float(np.min(list(ious.values())))
    out["on_subject_share"] = on_subject_share(ws, cap / "gt")
    for icp in (False, True):
        ev = evaluate(ws, cap / "gt", EvaluateConfig(geometry="dense", icp=icp))
        key = "icp" if icp else "centres"
        out[f"accuracy_{key}"] = ev["surface"]["accuracy_rel"]
        out[f"completeness_{key}"] = ev["surface"]["completeness"]
    out["relative_rotation_median_deg"] = ev["relative_rotation_median_deg"]
    out["dense_points"] = ws.read_report()["stages"]["dense"]["points"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("captures", nargs="+", help="capture folders, or demo / spot / head640 to render them")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_subject"), help="workspaces and renders go here")
    ap.add_argument("--with-all", action="store_true", help="also run --subject all (the peer row: no isolation; slow)")
    ap.add_argument("--seeds", default="0", help="render seeds of the named captures (comma-separated): other phone heights "
                    "and sensor noise, for the spread over captures")
    ap.add_argument("--json", type=Path, help="write every figure here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    rows = []
    seeds = [int(v) for v in args.seeds.split(",")]
    caps = [Path(c) for c in args.captures if Path(c).is_dir()] + [render(c, args.out, sd) for c in args.captures if not Path(c).is_dir() for sd in seeds]
    for cap in caps:
        for mode in ["auto"] + (["all"] if args.with_all else []):
            ws_dir = args.out / f"ws_{cap.name}_{mode}"
            if ws_dir.exists():
                import shutil

                shutil.rmtree(ws_dir)
            rows.append(run_one(cap, ws_dir, mode))
            r = rows[-1]
            print(json.dumps({k: v for k, v in r.items() if k != "mask_iou"}), flush=True)
    print()
    print("| capture | given | mask IoU median (min) | dense points on the subject | accuracy90 (centres / +ICP) | completeness (centres / +ICP) | "
          "relative rotations | sparse / subject / refine / dense s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        iou = f"{r['mask_iou_median']:.3f} ({r['mask_iou_min']:.3f})" if "mask_iou_median" in r else "-"
        s = r["seconds"]
        print(f"| {r['capture']} | nothing (--subject {r['subject']}) | {iou} | {100 * r['on_subject_share']:.1f}% | "
              f"{100 * r['accuracy_centres']:.3f}% / {100 * r['accuracy_icp']:.3f}% | {100 * r['completeness_centres']:.1f}% / "
              f"{100 * r['completeness_icp']:.1f}% | {r['relative_rotation_median_deg']:.3f} deg | "
              f"{s['sparse']} / {s['subject']} / {s['refine']} / {s['dense']} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
