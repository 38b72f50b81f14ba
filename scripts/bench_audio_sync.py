"""Audio sync: error and memory of the two-stage GCC-PHAT against the whole-track one it replaced (issue 19).

Synthesises the audio of 4 phones directly (no video): ``sfm_face.synthetic.video.make_audio``'s room noise plus
one clap at a world time, each track starting at its own random offset (uniform in [0, 3) s, drawn from the seed),
48 kHz float32, 30 s and 120 s long. For each case it runs ``sync._audio_pair`` on the 6 pairs, as
``sync.measure_offsets`` does once the tracks are decoded, with

- ``before``: the whole-track float64 GCC-PHAT of the previous release (copied below as it was), and
- ``after``: ``signals.gcc_phat_two_stage`` (what ``_audio_pair`` calls now),

and prints per case the worst pair-delay error and the worst offset error (``signals.solve_offsets`` on the 6
pairs) against the truth in ms, the lowest PSR of the 6 pairs (without a clap: the highest), the peak memory of the 6 correlations (tracemalloc; the tracks
themselves, 4 x 4 bytes a sample, are allocated before and not counted) and the seconds. A quiet clap
(``--quiet-peak``, 0.05 against the room noise's 0.003 RMS) and a track without clap (the PSR of noise alone, what
``SyncConfig.audio_min_psr`` = 12 must stay above) are measured too.

With ``--videos OUT`` it renders instead ``sfm-face synth --videos`` captures with AAC audio like
``tests/test_capture.py``'s (3 phones, 320x180, 2 s at 30 fps VFR, start offsets up to 0.5 s drawn from each seed;
cached in OUT) and prints the error of every phone's offset from ``sync.measure_offsets(--method audio)`` against
``gt/sync.json`` in ms, before and after.

    python scripts/bench_audio_sync.py [--seeds 0 1 2] [--durations 30 120] [--quiet-peak 0.05]
    python scripts/bench_audio_sync.py --videos /tmp/bench_audio_sync [--seeds 1 2 3 4]
"""

from __future__ import annotations

import argparse
import itertools
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from sfm_face.capture import signals, sync
from sfm_face.capture.config import SyncConfig
from sfm_face.capture.decode import VideoInfo
from sfm_face.synthetic.video import VideoConfig, make_audio

RATE = 48000
PHONES = 4


def gcc_phat_before(x: NDArray[np.floating], y: NDArray[np.floating], *, min_lag: int, max_lag: int, lobe: int,
                    band: tuple[float, float] | None = None, rate: float = 1.0) -> signals.Peak:
    """``signals.gcc_phat`` as it was before issue 19's memory work (whole tracks, float64, an index array)."""
    n = len(x) + len(y)
    nfft = sfft.next_fast_len(n, real=True)
    xf = sfft.rfft(np.asarray(x, np.float64) - np.mean(x), nfft)
    yf = sfft.rfft(np.asarray(y, np.float64) - np.mean(y), nfft)
    cross = xf * np.conj(yf)
    mag = np.abs(cross)
    cross /= np.maximum(mag, 1e-12 * max(float(mag.max()), 1e-30))
    if band is not None:
        freq = sfft.rfftfreq(nfft, 1.0 / rate)
        cross[(freq < band[0]) | (freq > band[1])] = 0.0
    r = sfft.irfft(cross, nfft)
    lags = np.arange(min_lag, max_lag + 1)
    corr = r[lags % nfft]
    return signals._peak(corr, lags, np.ones(len(lags), dtype=bool), lobe)


def before_pair(x: NDArray[np.floating], y: NDArray[np.floating], *, min_lag: int, max_lag: int, lobe_s: float,
                band: tuple[float, float] | None, rate: float) -> signals.Peak:
    """The previous ``_audio_pair`` call, with ``gcc_phat_two_stage``'s arguments."""
    return gcc_phat_before(x, y, min_lag=min_lag, max_lag=max_lag, lobe=max(2, int(lobe_s * rate)), band=band, rate=rate)


def tracks(seed: int, duration_s: float, clap_peak: float | None) -> tuple[list[NDArray[np.float32]], NDArray[np.float64]]:
    """4 tracks (local start 0) and the phones' offsets (world = offset + local); ``clap_peak`` None: no clap."""
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(0.0, 3.0, PHONES)
    clap_world = 3.0 + rng.uniform(0.0, duration_s - 6.0)
    cfg = VideoConfig(clap_peak=clap_peak or 0.0)
    out = []
    for k in range(PHONES):
        out.append(make_audio(int(duration_s * RATE), rate=RATE, clap_local_s=clap_world - offsets[k], config=cfg,
                              rng=np.random.default_rng([seed, k]), clap_rng_seed=1000 + seed))
    return out, offsets


def info(duration_s: float) -> VideoInfo:
    return VideoInfo(path=Path("synthetic"), codec="none", width=0, height=0, rotation=0, num_frames=int(duration_s * 30),
                     start_s=0.0, end_s=duration_s, fps=30.0, has_audio=True)


def run_case(xs: list[NDArray[np.float32]], offsets: NDArray[np.float64], duration_s: float, method: str) -> dict[str, Any]:
    """The 6 pairs of one case with one method: errors (ms), lowest PSR, peak memory (MB), seconds."""
    saved = sync.gcc_phat_two_stage
    if method == "before":
        sync.gcc_phat_two_stage = before_pair  # type: ignore[assignment]
    try:
        tr: list[tuple[NDArray[np.float32], int, float] | None] = [(x, RATE, 0.0) for x in xs]
        infos = [info(duration_s)] * PHONES
        cfg = SyncConfig()
        pairs = list(itertools.combinations(range(PHONES), 2))
        tracemalloc.start()
        t0 = time.perf_counter()
        res = [sync._audio_pair(a, b, tr, infos, cfg) for a, b in pairs]
        seconds = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    finally:
        sync.gcc_phat_two_stage = saved  # type: ignore[assignment]
    ok = [r for r in res if r is not None]
    delays = np.array([r.delay_s for r in ok])
    truth = np.array([offsets[r.b] - offsets[r.a] for r in ok])
    sol = signals.solve_offsets(PHONES, np.array([(r.a, r.b) for r in ok]), delays, np.ones(len(ok)),
                                np.full(len(ok), cfg.audio_scale_s))
    off_err = np.abs(sol.offsets - (offsets - offsets[0]))
    return {"pair_ms": 1e3 * float(np.abs(delays - truth).max()), "offset_ms": 1e3 * float(off_err.max()),
            "psr": float(min(r.psr for r in ok)), "max_psr": float(max(r.psr for r in ok)), "mb": peak / 1e6, "s": seconds}


def video_errors(out: Path, seeds: list[int]) -> None:
    """``--videos``: offsets of rendered captures with AAC audio, before and after, against gt/sync.json."""
    import json

    from sfm_face.capture.config import SyncMethod
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.video import render_videos

    mesh = make_sample_head(out / "head")
    print(f"{'capture':<10}{'method':<8}{'errors per phone, ms':<36}{'worst ms':>9}{'min PSR':>9}")
    worst = {"before": 0.0, "after": 0.0}
    for seed in seeds:
        root = out / f"s{seed}"
        if not (root / "gt" / "sync.json").exists():
            cfg = VideoConfig(rig=PhoneRigConfig(num_phones=3, width=320, height=180), duration_s=2.0, fps=30.0,
                              max_offset_s=0.5, variable_frame_rate=True, seed=seed)
            render_videos(mesh, root, cfg)
        gt = json.loads((root / "gt" / "sync.json").read_text())["phones"]
        videos = sorted((root / "videos").glob("phone*.mp4"))
        for method in ("before", "after"):
            saved = sync.gcc_phat_two_stage
            if method == "before":
                sync.gcc_phat_two_stage = before_pair  # type: ignore[assignment]
            try:
                data = sync.measure_offsets(videos, SyncConfig(method=SyncMethod.AUDIO))
            finally:
                sync.gcc_phat_two_stage = saved  # type: ignore[assignment]
            err = {k: 1e3 * abs(p["offset_s"] - (gt[k]["offset_s"] - gt["phone1"]["offset_s"])) for k, p in data["phones"].items()}
            worst[method] = max(worst[method], *err.values())
            psr = min(p["psr"] for p in data["pairs"]) if data.get("pairs") else float("nan")
            text = " ".join(f"{k[-1]}:{v:.3f}" for k, v in err.items())
            print(f"{f's{seed}':<10}{method:<8}{text:<36}{max(err.values()):>9.3f}{psr:>9.1f}", flush=True)
    print(f"worst offset error: before {worst['before']:.3f} ms, after {worst['after']:.3f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--durations", type=float, nargs="+", default=[30.0, 120.0])
    ap.add_argument("--quiet-peak", type=float, default=0.05, help="peak of the quiet clap (room noise RMS 0.003)")
    ap.add_argument("--videos", type=Path, default=None, help="render captures with audio into this folder instead")
    args = ap.parse_args()
    if args.videos is not None:
        video_errors(args.videos, args.seeds)
        return
    # Warm-up (imports, FFT plans) so that tracemalloc sees the correlations only.
    w, o = tracks(0, 8.0, 0.8)
    run_case(w, o, 8.0, "after")
    run_case(w, o, 8.0, "before")
    print(f"{'case':<26}{'method':<8}{'pair err ms':>12}{'offset err ms':>14}{'PSR':>9}{'peak MB':>9}{'s':>7}")
    worst: dict[str, float] = {"before": 0.0, "after": 0.0}
    for duration in args.durations:
        for clap, label in ((0.8, "clap 0.8"), (args.quiet_peak, f"clap {args.quiet_peak:g}"), (None, "no clap")):
            for seed in args.seeds:
                xs, offsets = tracks(seed, duration, clap)
                for method in ("before", "after"):
                    r = run_case(xs, offsets, duration, method)
                    if clap is not None:
                        worst[method] = max(worst[method], r["offset_ms"])
                    err = ("-", "-") if clap is None else (f"{r['pair_ms']:.4f}", f"{r['offset_ms']:.4f}")
                    print(f"{f'{duration:g} s {label} seed {seed}':<26}{method:<8}{err[0]:>12}{err[1]:>14}"
                          f"{r['psr' if clap is not None else 'max_psr']:>9.1f}{r['mb']:>9.1f}{r['s']:>7.2f}", flush=True)
                del xs
    print(f"worst offset error with a clap: before {worst['before']:.4f} ms, after {worst['after']:.4f} ms")


if __name__ == "__main__":
    main()
