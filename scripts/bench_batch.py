"""`sfm-face batch` against running the same captures one after another, and a worker's peak memory against video length.

Usage:
    .venv/bin/python scripts/bench_batch.py [--out work/bench_batch] [--workers 2] [--runs 1]
    .venv/bin/python scripts/bench_batch.py --memory [--durations 30,120] [--out work/bench_batch]

Default (the issue's batch figure): 6 small `sfm-face synth` captures in OUT/captures (4 photo
captures of the sample head, 4 phones at 480x270, seeds 1-4; an empty folder; a video capture
whose second video is truncated), run by `sfm-face batch` on a LocalCluster of ``--workers``
workers into OUT/run_K/batch, then the 4 good ones one after another in this process
(:func:`sfm_face.batch.run_inline`, every core) into OUT/run_K/inline. Prints, per run: captures
done and failed (with their messages), both wall times and their ratio. Both use the same cheap
pipeline options (--config below: no camera refinement, dense at pyramid level 1, octree depth
7, a 512 px atlas) so that the run is short; what is compared is the engine, not the stages.

``--memory``: 4-phone 960x540, 30 fps videos of the sample head of each duration (the subject
turns and nods as `sfm-face synth --videos` renders it, re-rendered ``--renders-per-s`` times a
second (default 1), the frames between carrying fresh sensor noise, so a 120 s clip is 3600 distinct frames
per phone at a fraction of the rendering time), each reconstructed by a batch of 1 worker with
the default pipeline (`sfm-face run`'s); prints the worker's peak resident memory during each
capture and at the end of every step (sync, keyframes, masks, sparse, ...); first, in this
process, the peak of each capture stage alone (audio reading, sync, one phone's keyframe analysis,
keyframes), which shows what grows with the clip (``--stages-only``: only that).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

#: The bench's pipeline options: short runs, for a comparison of the engine (the stages are each benchmarked elsewhere).
CHEAP = {"refine": {"enabled": False}, "dense": {"level": 1}, "mesh": {"octree_depth": 7}, "texture": {"texture_size": 512}}


def make_captures(root: Path, *, size: tuple[int, int] = (480, 270)) -> Path:
    """OUT/captures: 4 photo captures (seeds 1-4), an empty folder, a video capture with a truncated video; reused when present."""
    from sfm_face.demo import DemoConfig
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import render_stills
    from sfm_face.synthetic.video import VideoConfig, render_videos

    caps = root / "captures"
    done = caps / ".complete"
    if done.exists():
        return caps
    shutil.rmtree(caps, ignore_errors=True)
    mesh = make_sample_head(root / "head")
    base = DemoConfig().stills
    for seed in range(1, 5):
        cfg = dataclasses.replace(base, rig=dataclasses.replace(base.rig, width=size[0], height=size[1], seed=seed), seed=seed,
                                  num_surface_samples=2000)
        render_stills(mesh, root / "render" / f"cow{seed}", cfg)
        shutil.copytree(root / "render" / f"cow{seed}" / "images", caps / f"cow{seed}")
    (caps / "empty").mkdir(parents=True)
    render_videos(mesh, root / "render" / "truncated", VideoConfig(rig=PhoneRigConfig(num_phones=2, width=320, height=180),
                                                                    duration_s=1.0, max_offset_s=0.3, fps=15.0, seed=5))
    (caps / "truncated").mkdir()
    for name in ("phone1.mp4", "phone2.mp4"):
        data = (root / "render" / "truncated" / "videos" / name).read_bytes()
        (caps / "truncated" / name).write_bytes(data if name == "phone1.mp4" else data[: len(data) // 3])
    done.touch()
    return caps


def bench_batch(root: Path, workers: int, runs: int) -> None:
    from sfm_face import batch

    caps = make_captures(root)
    captures = batch.read_captures(caps)
    good = [c for c in captures if c.id.startswith("cow")]
    print(f"{len(captures)} captures in {caps}: {', '.join(c.id for c in captures)}; pipeline options {json.dumps(CHEAP)}")
    print(f"{'run':>3} {'done':>4} {'failed':>6} {'batch s':>8} {'inline s':>8} {'ratio':>6}  (batch: LocalCluster of {workers} workers; "
          "inline: the 4 good captures one after another in one process)")
    ratios = []
    for k in range(1, runs + 1):
        out = root / f"run_{k}"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        res = batch.run(captures, out / "batch", batch.BatchConfig(workers=workers, config=CHEAP))
        t_batch = time.perf_counter() - t0
        t0 = time.perf_counter()
        inline = batch.run_inline(good, out / "inline", batch.BatchConfig(config=CHEAP))
        t_inline = time.perf_counter() - t0
        assert not inline.failed, inline.rows
        ratios.append(t_inline / t_batch)
        print(f"{k:>3} {len(res.done):>4} {len(res.failed):>6} {t_batch:8.1f} {t_inline:8.1f} {t_inline / t_batch:6.2f}")
        for r in res.rows:
            if r["status"] != "done":
                print(f"      failed {r['id']}: {r['error']}")
        same = all(_digests(out / "batch" / c.id) == _digests(out / "inline" / c.id) for c in good)
        print(f"      outputs of the batch and the inline run bit-identical: {same}")
    print(f"ratio inline / batch: {', '.join(f'{r:.2f}' for r in ratios)}")


def _digests(ws: Path) -> dict[str, str | None]:
    from sfm_face.workspace import Workspace

    w = Workspace(ws)
    keys = ["sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin", "dense/points.ply", "texture/model.obj",
            "texture/model.png", "texture/model.ply", *sorted(p.relative_to(ws).as_posix() for p in (ws / "mesh").glob("*.ply"))]
    return {k: w.digest(ws / k) for k in keys}


def render_long_videos(out: Path, duration_s: float, *, renders_per_s: float, seed: int = 7) -> Path:
    """4-phone 960x540 30 fps videos of the sample head, ``duration_s`` long, into ``out/videos`` (reused when present).

    The subject's pose follows :func:`sfm_face.synthetic.video.subject_pose` (the turn spread over the
    clip); it is rendered ``renders_per_s`` times a second and held in between with fresh sensor
    noise per frame; the audio (room noise and a clap) is that of `render_videos`.
    """
    import av

    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import prepare_subject
    from sfm_face.synthetic.video import (
        TIME_BASE,
        VideoConfig,
        draw_offsets,
        frame_pts,
        make_audio,
        subject_pose,
        x264_options,
    )

    videos = out / "videos"
    if (videos / ".complete").exists():
        return videos
    cfg = VideoConfig(rig=PhoneRigConfig(num_phones=4, width=960, height=540, height_jitter=0.05), duration_s=duration_s, fps=30.0, seed=seed)
    setup = prepare_subject(make_sample_head(out / "head"), rig=cfg.rig, render=cfg.render, detail=cfg.detail, subject_yaw_deg=None)
    rng = np.random.default_rng(seed)
    offsets = draw_offsets(4, cfg, rng)
    n_frames = round(duration_s * cfg.fps)
    lo, hi = float(offsets.max()), float(offsets.min()) + duration_s
    clap = lo + 0.2 * (hi - lo) + rng.random() * 0.6 * (hi - lo)
    clap_seed = int(rng.integers(2**31))
    hold = max(1, round(cfg.fps / renders_per_s))
    videos.mkdir(parents=True, exist_ok=True)
    for k, cam in enumerate(setup.cameras):
        pts = frame_pts(n_frames, cfg, rng)
        world_t = offsets[k] + pts * float(TIME_BASE)
        audio = make_audio(round(duration_s * cfg.audio_rate), rate=cfg.audio_rate, clap_local_s=clap - offsets[k], config=cfg,
                           rng=np.random.default_rng([seed, k, 1]), clap_rng_seed=clap_seed)
        noise = np.random.default_rng([seed, k])
        path = videos / f"phone{k + 1}.mp4"
        with av.open(str(path), mode="w") as container:
            vs = container.add_stream("libx264", rate=Fraction(30))
            vs.width, vs.height, vs.pix_fmt = 960, 540, "yuv420p"
            vs.time_base = vs.codec_context.time_base = TIME_BASE
            vs.options = x264_options(crf=18, preset="veryfast")  # one seed, one file (docs/rig.md "Limits")
            ast = container.add_stream("aac", rate=cfg.audio_rate)
            ast.layout = "mono"
            ast.time_base = Fraction(1, cfg.audio_rate)
            clean: np.ndarray | None = None
            for j, p in enumerate(pts):
                if j % hold == 0:
                    clean = setup.scene.render(cam, subject_pose(float(world_t[j]), cfg, setup.world_from_subject_rest), rng=None)
                assert clean is not None
                img = np.clip(clean.astype(np.int16) + noise.normal(0.0, 2.0, clean.shape).astype(np.int16), 0, 255).astype(np.uint8)
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                frame.pts, frame.time_base = int(p), TIME_BASE
                for packet in vs.encode(frame):
                    container.mux(packet)
            for packet in vs.encode():
                container.mux(packet)
            for i0 in range(0, len(audio), 1024):
                af = av.AudioFrame.from_ndarray(np.ascontiguousarray(audio[i0:i0 + 1024].reshape(1, -1)), format="fltp", layout="mono")
                af.sample_rate, af.pts, af.time_base = cfg.audio_rate, i0, Fraction(1, cfg.audio_rate)
                for packet in ast.encode(af):
                    container.mux(packet)
            for packet in ast.encode():
                container.mux(packet)
        print(f"  {path}: {n_frames} frames, {n_frames // hold} renders", flush=True)
    (videos / ".complete").touch()
    return videos


def _vm(field: str) -> float:
    """VmHWM or VmRSS of this process in MB (Linux)."""
    with open("/proc/self/status", encoding="ascii") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith(field + ":"))


def capture_stage_peaks(videos: Path, work: Path) -> dict[str, float]:
    """Peak memory (MB above the process's resident memory at the start) of the capture stages on ``videos``, in this process."""
    from sfm_face.capture import keyframes, sync
    from sfm_face.capture.config import KeyframeConfig, SyncConfig
    from sfm_face.capture.decode import read_audio
    from sfm_face.workspace import Workspace

    vids = sorted(videos.glob("*.mp4"))
    shutil.rmtree(work, ignore_errors=True)
    ws = Workspace(work)
    out: dict[str, float] = {}

    def measure(name: str, fn: Any) -> None:
        Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
        base = _vm("VmRSS")
        fn()
        out[name] = _vm("VmHWM") - base

    measure("read_audio x4", lambda: [read_audio(v) for v in vids])
    measure("sync", lambda: sync.run(vids, ws, SyncConfig()))
    measure("analyse_video (1 phone)", lambda: keyframes.analyse_video(vids[0], KeyframeConfig()))
    measure("keyframes", lambda: keyframes.run(vids, ws, KeyframeConfig(), sync_config=SyncConfig()))
    return out


def bench_memory(root: Path, durations: list[float], renders_per_s: float, *, stages_only: bool = False) -> None:
    from sfm_face import batch

    print(f"{'video':>7}  capture stages in this process: peak above the resident memory before each (MB)")
    for d in durations:
        cap = root / f"memory_{d:g}s"
        peaks = capture_stage_peaks(render_long_videos(cap, d, renders_per_s=renders_per_s), cap / "stages")
        print(f"{d:6g}s  " + ", ".join(f"{k} +{v:.0f}" for k, v in peaks.items()), flush=True)
    if stages_only:
        return
    rows: list[tuple[float, dict[str, Any], float, float]] = []
    for d in durations:
        cap = root / f"memory_{d:g}s"
        t0 = time.perf_counter()
        videos = render_long_videos(cap, d, renders_per_s=renders_per_s)
        t_render = time.perf_counter() - t0
        out = cap / "batch"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        res = batch.run([batch.Capture(id=f"head_{d:g}s", inputs=tuple(str(p) for p in sorted(videos.glob("*.mp4"))))], out,
                        batch.BatchConfig(workers=1, retries=0))
        rows.append((d, res.results.get(f"head_{d:g}s", {"status": "failed", "error": res.rows[0].get("error")}), t_render,
                     time.perf_counter() - t0))
    print(f"\n{'video':>7} {'status':>7} {'peak MB':>8} {'render s':>9} {'batch s':>8}  peak RSS of the worker process at the end of each step (MB)")
    for d, r, t_render, t_batch in rows:
        print(f"{d:6g}s {r.get('status', '?'):>7} {r.get('peak_rss_mb') or float('nan'):8.0f} {t_render:9.0f} {t_batch:8.0f}  "
              + ", ".join(f"{k} {v:.0f}" for k, v in (r.get("peak_rss_mb_by_step") or {}).items() if v is not None))
        if r.get("error"):
            print(f"         {r['error']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("work/bench_batch"), help="working folder (captures are reused; work/ is not tracked)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--memory", action="store_true", help="peak memory of a worker for long 960x540 captures instead")
    ap.add_argument("--durations", default="30,120", help="--memory: video lengths in seconds")
    ap.add_argument("--renders-per-s", type=float, default=1.0, help="--memory: distinct renders per second of video")
    ap.add_argument("--stages-only", action="store_true", help="--memory: only the capture stages' peaks, no batch")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.memory:
        bench_memory(args.out.absolute(), [float(x) for x in args.durations.split(",")], args.renders_per_s, stages_only=args.stages_only)
    else:
        bench_batch(args.out.absolute(), args.workers, args.runs)


if __name__ == "__main__":  # the LocalCluster's worker processes import this file again: nothing may run at import
    main()
