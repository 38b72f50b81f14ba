"""Visual sync without audio and without a calibration: motion alone vs the epipolar delays vs the bootstrap (issue 17).

Renders ``sfm-face synth --videos --no-audio 1,2,3,4`` captures (4 phones, 960x540, 3 s at 30 fps, random start
offsets up to 1 s drawn from the seed; the turning, nodding procedural head and Spot), then runs
``sync.measure_offsets(--method visual)`` on all 4 phones and on the first 3 of them (a 3-phone capture of the same
scene: phones 1-3 span 60 degrees of the 90-degree arc). Prints per run the error of every phone's offset against
``gt/sync.json`` in ms, the path taken (``bootstrap.path``, or the phones' methods), the confidences and the seconds,
and the worst error, the wall and CPU seconds and the load; ``OUT/results.json`` keeps every run's ``epipolar`` block
of sync.json (path, confidences, per pair sharpness and why a pair fell back). Nothing is given: no audio, no cameras,
no masks.

    python scripts/bench_sync_visual.py [--seeds 1 2 3] [--subjects head spot] [--phones 3 4] [--out /tmp/bench_sync_visual]
    python scripts/bench_sync_visual.py --runs epipolar motion ...   # the default (epipolar delays) and --no-epipolar, alternated
    python scripts/bench_sync_visual.py --render-only ...   # only the renders (cached in OUT)
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from sfm_face.capture import sync
from sfm_face.capture.config import SyncConfig, SyncMethod

REPO = Path(__file__).resolve().parents[1]
SPOT = REPO.parent / "shared" / "data" / "spot_cow" / "cow.obj"


def render(out: Path, subject: str, seed: int) -> Path:
    """``OUT/<subject>_s<seed>``: a 4-phone capture without audio (cached)."""
    root = out / f"{subject}_s{seed}"
    if (root / "gt" / "sync.json").exists():
        return root
    if subject == "head":
        from sfm_face.synthetic.sample import make_sample_head

        mesh = make_sample_head(out / "head_mesh")
    else:
        mesh = SPOT
    subprocess.run(["sfm-face", "synth", str(mesh), "-o", str(root), "--videos", "--phones", "4", "--no-audio", "1,2,3,4",
                    "--seed", str(seed)], check=True, env={**os.environ})
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_sync_visual"))
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3])
    ap.add_argument("--subjects", nargs="*", default=["head", "spot"], choices=["head", "spot"])
    ap.add_argument("--phones", type=int, nargs="*", default=[4, 3], choices=[3, 4])
    ap.add_argument("--render-only", action="store_true")
    ap.add_argument("--motion", action="store_true", help="also run motion alone (the method without the bootstrap)")
    ap.add_argument("--runs", nargs="*", default=None, choices=["bootstrap", "epipolar", "motion"],
                    help="methods to run, in this order per capture (default: bootstrap, and motion with --motion)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for subject in args.subjects:
        for seed in args.seeds:
            root = render(args.out, subject, seed)
            if args.render_only:
                continue
            gt = json.loads((root / "gt" / "sync.json").read_text())
            for n in args.phones:
                videos = sorted((root / "videos").glob("phone*.mp4"))[:n]
                names = [v.stem for v in videos]
                true = np.array([gt["phones"][k]["offset_s"] - gt["phones"][names[0]]["offset_s"] for k in names])
                # "epipolar" is what `sfm-face sync VIDEOS -o WS` does (the defaults: no usable audio, no --cameras);
                # "motion" is `--no-epipolar`.
                configs = {"bootstrap": SyncConfig(method=SyncMethod.VISUAL, bootstrap=True, epipolar=False),
                           "epipolar": SyncConfig(),
                           "motion": SyncConfig(epipolar=False)}
                names_run = args.runs or (["bootstrap"] + (["motion"] if args.motion else []))
                runs = [(r, configs[r]) for r in names_run]
                for label, cfg in runs:
                    t0, c0 = time.perf_counter(), time.process_time()
                    res = sync.measure_offsets(videos, cfg)
                    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
                    got = np.array([p["offset_s"] for p in res["phones"].values()])
                    err_ms = (got - true) * 1e3
                    conf = [p["confidence"] for p in res["phones"].values()][1:]
                    boot = res.get("bootstrap", {})
                    path = boot.get("path") or "+".join(sorted({p["method"] for p in list(res["phones"].values())[1:]}))
                    row = {"subject": subject, "seed": seed, "phones": n, "run": label, "error_ms": err_ms.round(2).tolist(),
                           "max_error_ms": float(np.abs(err_ms).max()), "path": path,
                           "confidence": [None if c is None else round(c, 2) for c in conf], "low_confidence": res["low_confidence"],
                           "seconds": round(sec, 1), "cpu_seconds": round(cpu, 1), "bootstrap_seconds": boot.get("seconds"),
                           "load": round(os.getloadavg()[0], 1), "epipolar": res.get("epipolar"), "warnings": res["warnings"]}
                    rows.append(row)
                    print(f"{subject} seed {seed} {n} phones {label:9s} path {row['path']:14s} error ms {row['error_ms']} "
                          f"max {row['max_error_ms']:.2f}; confidence {row['confidence']}; low_confidence {row['low_confidence']}; "
                          f"{sec:.0f} s, {cpu:.0f} s CPU (bootstrap {row['bootstrap_seconds']} s); load {os.getloadavg()[0]:.1f}", flush=True)
    for label in sorted({r["run"] for r in rows}):
        sel = [r for r in rows if r["run"] == label]
        flagged_ok = sum(r["max_error_ms"] > 1e3 / 120 and r["low_confidence"] for r in sel)
        print(f"{label}: worst |error| {max(r['max_error_ms'] for r in sel):.2f} ms over {len(sel)} runs (bound 8.33 ms); "
              f"{sum(r['max_error_ms'] <= 1e3 / 120 for r in sel)} of {len(sel)} within, {flagged_ok} outside and flagged "
              f"low-confidence; load {os.getloadavg()}")
    if rows:
        (args.out / "results.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
