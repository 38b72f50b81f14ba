#!/usr/bin/env python
"""kill -9 at seeded random points of every stage, then rerun: the outputs must equal an uninterrupted run's.

    python scripts/fault_campaign.py [--out DIR] [--points 5] [--seed 0] [--stages features,matching,...]

The capture is tests/test_faults.py's (the demo's sample head at 480x270, 4 phones), run with `sfm-face run ... -d 8`. For
each stage S a workspace copy of the finished reference run has S and every later stage made stale (their
manifests removed), so that a run starts at S; its duration T is measured once; then ``--points`` times: a run is
killed with SIGKILL at a uniform random time in [0, T] (so the kills fall on start-up, S and the stages after it),
rerun to the end, and compared with the reference: the sparse model and the dense cloud bit for bit, the mesh to
1e-6 (Open3D's Poisson adds on threads). Printed per stage: kills, reruns that finished, reruns equal to the
reference, leftovers found after the rerun, and the one-line errors of reruns that failed (none expected).
"""

from __future__ import annotations

import argparse
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.test_faults import EXE, fingerprint, same  # noqa: E402  (the same capture and comparison as the tests)

#: `sfm-face run`'s options here: its defaults at octree depth 8 (the tests run a cheaper config, tests/test_faults.CHEAP).
RUN = ["--octree-depth", "8"]

#: The stages of a photo run, in order.
STAGES = ["features", "matching", "mapping", "subject", "refine", "dense", "mesh", "texture"]


def capture(out: Path) -> Path:
    import dataclasses

    from sfm_face.demo import DemoConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import render_stills

    cap = out / "capture"
    if not (cap / "images").is_dir():
        cfg = DemoConfig().stills
        cfg = dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, width=480, height=270))
        render_stills(make_sample_head(out / "head"), cap, cfg)
    return cap / "images"


def from_stage(ref: Path, dst: Path, stage: str) -> None:
    """``dst``: a copy of ``ref`` in which ``stage`` and the stages after it have not run."""
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(ref, dst, symlinks=True)
    for s in STAGES[STAGES.index(stage):]:
        (dst / "manifests" / f"{s}.json").unlink(missing_ok=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/sfm_face_faults"))
    ap.add_argument("--points", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stages", default=",".join(STAGES))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    images = capture(args.out)
    ref = args.out / "ref"
    if not (ref / "texture" / "model.obj").exists():
        subprocess.run([EXE, "run", str(images), "-o", str(ref), *RUN], check=True, capture_output=True)
    want = fingerprint(ref, 8)
    rng = random.Random(args.seed)
    print(f"{'stage':<9} {'T (s)':>6} {'kills':>5} {'rerun ok':>8} {'equal':>5} {'leftovers':>9}  errors")
    totals = [0, 0, 0, 0]
    for stage in args.stages.split(","):
        ws = args.out / f"ws_{stage}"
        from_stage(ref, ws, stage)
        t0 = time.perf_counter()
        subprocess.run([EXE, "run", str(images), "-o", str(ws), *RUN], check=True, capture_output=True)
        duration = time.perf_counter() - t0
        ok = equal = left = 0
        errors: list[str] = []
        for _ in range(args.points):
            from_stage(ref, ws, stage)
            at = rng.uniform(0.0, duration)
            p = subprocess.Popen([EXE, "run", str(images), "-o", str(ws), *RUN], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                p.wait(timeout=at)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGKILL)
                p.wait()
            r = subprocess.run([EXE, "run", str(images), "-o", str(ws), *RUN], capture_output=True, text=True)
            if r.returncode != 0:
                errors.append(f"kill at {at:.1f} s: exit {r.returncode}: {(r.stdout + r.stderr).strip().splitlines()[-1:]}")
                continue
            ok += 1
            equal += same(fingerprint(ws, 8), want)
            left += len([q for q in ws.rglob(".*") if q.name != ".sfm-face.lock"])
        totals = [totals[0] + args.points, totals[1] + ok, totals[2] + equal, totals[3] + left]
        print(f"{stage:<9} {duration:6.1f} {args.points:5d} {ok:8d} {equal:5d} {left:9d}  {'; '.join(errors) or '-'}", flush=True)
    print(f"{'all':<9} {'':>6} {totals[0]:5d} {totals[1]:8d} {totals[2]:5d} {totals[3]:9d}")


if __name__ == "__main__":
    main()
