#!/usr/bin/env python
"""Is the model upright? The model frame's +Y against the ground-truth up on synthetic captures (issue 16, bound 2 deg).

    python scripts/check_upright.py [--work DIR] [--captures demo spot head] [--seeds 0]

For each capture (rendered with exact ground truth: +Y up, the subject's face towards +z) the script runs the
`sparse` and `subject` stages on the images alone, estimates the model frame as the mesh stage does
(`sfm_face.surface.stage.orientation_of`: the phones' x axes, a floor plane when clearly found, the subject's
box) and brings its axes into the ground truth's frame through the evaluation's alignment (Umeyama on the
camera centres). It prints the angle of the model's +Y to the GT up, that of the phones' mean image up alone
(``mean(-R[1, :])``, for comparison), whether a floor was used, and the angle of the model's +Z to the GT front.

- ``demo``: the demo capture (`sfm-face demo`'s: the procedural head in the barn, 4 phones 960x540, 90 deg arc,
  heights +-5% of the distance);
- ``spot``: `sfm-face synth ../shared/data/spot_cow/cow.obj` (defaults: the same rig);
- ``head``: `sfm-face synth` of the sample head (`make_sample_head`) with 4 phones on a 60 deg arc, heights +-10%
  of the distance (`--arc 60 --height-jitter 0.1`: the phones tilt up to 5.7 deg towards the subject).
  (5 phones on a 120 deg arc, +-10%: the sparse model itself comes out wrong, cameras 20-57 deg off after
  alignment; not a capture to measure the frame on.)

``--seeds`` draws other phone heights (PhoneRigConfig.seed). The captures are cached in ``--work``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import cv2  # noqa: F401 - OpenCV before pycolmap, see sfm_face/__init__.py
import numpy as np

from sfm_face import sparse, subject
from sfm_face.config import SparseConfig
from sfm_face.evaluate.poses import poses_from_reconstruction, read_gt_poses
from sfm_face.geometry import frame
from sfm_face.geometry.transforms import umeyama
from sfm_face.subject.config import SubjectConfig
from sfm_face.surface.stage import orientation_of
from sfm_face.synthetic import StillsConfig, make_sample_head, render_stills
from sfm_face.synthetic.camera import PhoneRigConfig
from sfm_face.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
SPOT = REPO.parent / "shared" / "data" / "spot_cow" / "cow.obj"
BOUND_DEG = 2.0


def capture(kind: str, seed: int, work: Path) -> Path:
    """The rendered capture (images/ and gt/), cached in ``work``."""
    out = work / f"{kind}_seed{seed}" / "capture"
    if (out / "gt" / "images.txt").exists():
        return out
    if kind == "demo":
        from sfm_face.demo import DemoConfig

        cfg = DemoConfig().stills
        mesh = make_sample_head(out / "subject")
    elif kind == "spot":
        if not SPOT.exists():
            raise SystemExit(f"{SPOT}: not found (../shared/data/spot_cow)")
        cfg, mesh = StillsConfig(rig=PhoneRigConfig(height_jitter=0.05)), SPOT
    elif kind == "head":
        cfg = StillsConfig(rig=PhoneRigConfig(num_phones=4, arc_deg=60.0, height_jitter=0.1))
        mesh = make_sample_head(out / "subject")
    else:
        raise SystemExit(f"unknown capture {kind!r}: choose demo, spot, head")
    cfg = dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, seed=seed))
    render_stills(mesh, out, cfg)
    return out


def measure(kind: str, seed: int, work: Path) -> dict[str, object]:
    cap = capture(kind, seed, work)
    ws = Workspace(cap.parent / "ws")
    t0 = time.perf_counter()
    sparse.run(cap / "images", ws, SparseConfig())
    subject.run(ws, SubjectConfig())
    rec = ws.read_sparse_model(min_registered=2, needed_by="the upright check")
    o = orientation_of(ws, rec, (np.zeros(3), np.zeros(3)), frame.FrameConfig())
    est = poses_from_reconstruction(rec)
    gt = {Path(k).name: v for k, v in read_gt_poses(cap / "gt").items()}
    names = sorted(n for n in est if Path(n).name in gt)
    if len(names) < 3:
        return {"capture": f"{kind} (seed {seed})", "cameras": f"{len(names)}/{len(gt)}", "up from": "-", "+Y vs GT up": float("nan"),
                "mean image up vs GT": float("nan"), "+Z vs GT front": float("nan"), "floor": "fewer than 3 cameras registered: no alignment",
                "seconds": time.perf_counter() - t0}
    _, gt_from_colmap, _ = umeyama(np.array([est[n].centre for n in names]), np.array([gt[Path(n).name].centre for n in names]))
    y_axes = np.asarray(o.up_estimates["camera_y_axes"], np.float64)
    return {
        "capture": f"{kind} (seed {seed})", "cameras": f"{len(names)}/{len(gt)}", "up from": o.up_from,
        "+Y vs GT up": frame.angle_deg(gt_from_colmap @ o.up_in_colmap, [0, 1, 0]),
        "mean image up vs GT": frame.angle_deg(gt_from_colmap @ y_axes, [0, 1, 0]),
        "+Z vs GT front": frame.angle_deg(gt_from_colmap @ o.forward_in_colmap, [0, 0, 1]),
        "floor": o.floor_why, "seconds": time.perf_counter() - t0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/check_upright"), help="where captures and workspaces are kept")
    ap.add_argument("--captures", nargs="+", default=["demo", "spot", "head"], help="demo, spot, head")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="phone-height seeds (PhoneRigConfig.seed)")
    args = ap.parse_args()
    rows = [measure(k, s, args.work) for k in args.captures for s in args.seeds]
    print(f"{'capture':<16} {'cams':>5} {'up from':<14} {'+Y vs GT up':>12} {'mean img up':>12} {'+Z vs front':>12}  floor")
    for r in rows:
        print(f"{r['capture']:<16} {r['cameras']:>5} {r['up from']:<14} {r['+Y vs GT up']:>10.3f} d {r['mean image up vs GT']:>10.3f} d "
              f"{r['+Z vs GT front']:>10.3f} d  {r['floor']}")
    worst = max((float(r["+Y vs GT up"]) for r in rows if r["+Y vs GT up"] == r["+Y vs GT up"]), default=float("nan"))  # type: ignore[arg-type]
    print(f"worst +Y vs GT up: {worst:.3f} deg (bound {BOUND_DEG} deg): {'met' if worst <= BOUND_DEG else 'NOT met'}")
    return 0 if worst <= BOUND_DEG else 1


if __name__ == "__main__":
    sys.exit(main())
