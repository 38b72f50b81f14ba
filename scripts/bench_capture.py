"""Decode and keyframe-analysis speed of the capture stage, per video, against real time.

Usage: .venv/bin/python scripts/bench_capture.py VIDEO... [--analysis-size 320]

Prints, per video: duration, frames, seconds to decode (full size, BGR), seconds to decode
downscaled grey (the sync motion signal), seconds of the keyframe analysis, and each as a
multiple of real time (> 1: faster than real time).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from sfm_face.capture.config import KeyframeConfig, SyncConfig
from sfm_face.capture.decode import iter_frames, probe
from sfm_face.capture.keyframes import analyse_video
from sfm_face.capture.sync import visual_signals


def main() -> None:
    """Run the benchmark and print a table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("videos", nargs="+", type=Path)
    ap.add_argument("--analysis-size", type=int, default=320)
    args = ap.parse_args()
    print(f"{'video':<28} {'codec':>5} {'size':>10} {'dur s':>6} {'frames':>6} {'decode s':>8} {'x rt':>6} "
          f"{'sync s':>7} {'x rt':>6} {'kf s':>6} {'x rt':>6}")
    for v in args.videos:
        info = probe(v)
        dur = max(info.end_s - info.start_s, 1e-9) + 1.0 / info.fps
        t0 = time.perf_counter()
        n = sum(1 for _ in iter_frames(v))
        t_dec = time.perf_counter() - t0
        t0 = time.perf_counter()
        sync_cfg = SyncConfig()
        visual_signals(v, sync_cfg.visual_max_size, sync_cfg.visual_grid, sync_cfg.visual_cells)
        t_sync = time.perf_counter() - t0
        t0 = time.perf_counter()
        analyse_video(v, KeyframeConfig(analysis_max_size=args.analysis_size))
        t_kf = time.perf_counter() - t0
        print(f"{v.name:<28} {info.codec:>5} {info.width:>4}x{info.height:<5} {dur:6.2f} {n:6d} {t_dec:8.2f} {dur / t_dec:6.2f} "
              f"{t_sync:7.2f} {dur / t_sync:6.2f} {t_kf:6.2f} {dur / t_kf:6.2f}")


if __name__ == "__main__":
    main()
