"""Error vs matching-window size (seed 000's "optimal window" question) on pairs with ground truth.

Pairs: a synthetic fronto-parallel plane (exact disparity d = 20.4 px) and the Middlebury
templeRing pair templeR0013/0014 with its GT cameras (stereo depth vs the GT-camera triangulation
of SIFT matches, :func:`sfm_face.stereo.selfcheck.feature_depth_check`). Prints a table; ``--csv``
writes it too.

    .venv/bin/python scripts/sweep_stereo_window.py --windows 3 5 7 9 11 15
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfm_face.evaluate.poses import read_middlebury_par  # noqa: E402
from sfm_face.stereo import (  # noqa: E402
    StereoConfig,
    StereoMethod,
    calibration_from_poses,
    non_black_mask,
    stereo_pair_cloud,
)
from sfm_face.stereo.selfcheck import feature_depth_check  # noqa: E402


def synthetic(d: float = 20.4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    left = cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (320, 240), interpolation=cv2.INTER_CUBIC)
    left = cv2.add(left, rng.integers(0, 40, left.shape, dtype=np.uint8))
    h, w = left.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    right = cv2.remap(left, xs + d, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
    return left, right, K


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, nargs="+", default=[3, 5, 7, 9, 11, 15])
    ap.add_argument("--temple", type=Path, default=REPO.parent / "shared" / "data" / "middlebury_templeRing")
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    left, right, K = synthetic()
    have_temple = (args.temple / "templeR_par.txt").is_file()
    if have_temple:
        poses = read_middlebury_par(args.temple / "templeR_par.txt")
        cal = calibration_from_poses(poses["templeR0013.png"], poses["templeR0014.png"])
        tl, tr = cv2.imread(str(args.temple / "templeR0013.png")), cv2.imread(str(args.temple / "templeR0014.png"))
        mask = non_black_mask(tl)
    for method in (StereoMethod.SGBM, StereoMethod.NCC):
        for win in args.windows:
            cfg = StereoConfig(method=method, window=win, min_disparity=5, max_disparity=40)
            res = stereo_pair_cloud(left, right, K, None, K, None, np.eye(3), np.array([-0.1, 0, 0]), cfg)
            d_est = 400.0 * 0.1 / res.points_in_left[:, 2]
            row = {"method": str(method), "window": win, "synth_rmse_px": float(np.sqrt(np.mean((d_est - 20.4) ** 2))),
                   "synth_valid": len(d_est) / (left.shape[0] * left.shape[1])}
            if have_temple:
                res = stereo_pair_cloud(tl, tr, cal.K1, cal.dist1, cal.K2, cal.dist2, cal.R, cal.t,
                                        StereoConfig(method=method, window=win), roi_left=mask)
                chk = feature_depth_check(tl, tr, cal, res)
                row.update({"temple_points": len(res.points_in_left), "temple_median_mm": 1000 * chk.median_abs,
                            "temple_inlier_rmse_mm": 1000 * chk.rmse_inliers, "temple_outliers": chk.outlier_share,
                            "seconds": res.seconds_matching})
            rows.append(row)
    keys = list(rows[0])
    print(" ".join(f"{k:>22}" for k in keys))
    for r in rows:
        print(" ".join(f"{v:>22.4g}" if isinstance(v, float) else f"{v!s:>22}" for v in r.values()))
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=keys)
            wr.writeheader()
            wr.writerows(rows)


if __name__ == "__main__":
    main()
