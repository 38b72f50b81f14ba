#!/usr/bin/env python
"""What fusing ORB with SIFT gives (seed 002 reports +50% matches over SIFT alone on its data).

    python scripts/bench_fusion.py IMAGES [--gt PAR_FILE_OR_GT_DIR] [--work DIR]

Runs the sparse pipeline twice on the same images, SIFT alone and SIFT + ORB fused, and prints
for each: putative and verified matches, verified pairs, registered images, points, mean track
length, seconds, and pose errors against ground truth when given.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (OpenCV before pycolmap, see sfm_face/__init__.py)
import numpy as np
import pycolmap

from sfm_face import sparse
from sfm_face.config import SparseConfig
from sfm_face.evaluate.poses import (
    pose_errors,
    poses_from_reconstruction,
    read_gt_poses,
    relative_rotation_errors_deg,
)
from sfm_face.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", type=Path)
    ap.add_argument("--gt", type=Path, help="Middlebury *_par.txt or a COLMAP model folder (gt/ of sfm-face synth)")
    ap.add_argument("--work", type=Path)
    args = ap.parse_args()
    pycolmap.logging.minloglevel = 2
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_fusion_"))
    base = SparseConfig()
    variants = {
        "SIFT": dataclasses.replace(base, features=dataclasses.replace(base.features, orb=False)),
        "SIFT+ORB": dataclasses.replace(base, features=dataclasses.replace(base.features, orb=True, orb_max_images=0)),
    }
    gt = read_gt_poses(args.gt) if args.gt else None
    print(f"\n{args.images}")
    print(f"{'features':<9} {'putative':>9} {'inliers':>8} {'pairs':>6} {'reg':>7} {'points':>7} {'track':>6} {'sec':>6}" + (f" {'rot med':>8} {'rel max':>8}" if gt else ""))
    rows = {}
    for label, cfg in variants.items():
        ws = Workspace(work / label.replace("+", "_"))
        t0 = time.perf_counter()
        try:
            rec = pycolmap.Reconstruction(str(sparse.run(args.images, ws, cfg, overwrite=True)))
        except Exception as exc:  # noqa: BLE001 - a benchmark reports and goes on
            print(f"{label}: failed: {exc}")
            continue
        secs = time.perf_counter() - t0
        m = ws.read_npz(ws.matches_path)
        putative = int(np.diff(m["putative_offsets"]).sum())
        inliers = int(np.diff(m["inlier_offsets"]).sum())
        rows[label] = inliers
        line = (
            f"{label:<9} {putative:>9} {inliers:>8} {int(m['verified'].sum()):>6} {rec.num_reg_images():>3}/{len(m['names']):<3} "
            f"{rec.num_points3D():>7} {rec.compute_mean_track_length():>6.2f} {secs:>6.1f}"
        )
        if gt:
            est = poses_from_reconstruction(rec)
            rel = relative_rotation_errors_deg(est, gt)
            line += f" {pose_errors(est, gt).rotation_median_deg:>8.3f} {rel.max() if len(rel) else float('nan'):>8.3f}"
        print(line)
    if len(rows) == 2 and rows["SIFT"]:
        print(f"fusion: {100 * (rows['SIFT+ORB'] / rows['SIFT'] - 1):+.0f}% verified matches over SIFT alone")


if __name__ == "__main__":
    main()
