"""Ground-truth video captures: static phones film a rigidly moving subject, unsynchronised.

Timing model. World time t starts at 0. Phone k starts recording at world time `offset_k`,
drawn uniformly in [0, max_offset_s) (never a whole number of frames), and its frame j has
local timestamp tau_kj (its PTS in seconds: j / fps, or j / fps plus jitter with
`variable_frame_rate`), so it shows the subject at world time t = offset_k + tau_kj. Audio
sample i of phone k is at world time offset_k + i / audio_rate. A clap (a broadband burst with
a 0.2 ms attack and ~10 ms decay) is emitted at world time `clap_time_s`, inside every
recording, and reaches all phones at that instant (no propagation delay).

Light flash (``flash=True``): a room light is switched on at world time ``flash_on_s`` and off
``flash_duration_s`` later (a phone torch pointed at the subject, a light switch), scaling the
scene's radiance by ``flash_gain``. Each frame integrates the light over its exposure window
``[t - e/2, t + e/2]`` (global shutter, ``e = exposure_frames / fps``), so the frame that
straddles a switch is partly brightened: that fraction holds the sub-frame time of the switch.

Subject motion (rotation about the subject centre = world origin):

    world_from_subject(t) = Ry(yaw(t)) @ Rx(pitch(t)) @ world_from_subject_rest
    yaw(t)   = -turn_deg / 2 * cos(pi * t / T)      (T = duration_s + max_offset_s)
    pitch(t) = nod_deg * sin(2 pi t / nod_period_s)

On-disk layout written by `render_videos(mesh_path, out_dir, config)`:

    out_dir/
      videos/phone1.mp4 ... phoneN.mp4   H.264 yuv420p (PyAV/libx264), time_base 1/90000,
                                         48 kHz mono audio (AAC, or PCM s16) unless dropped
      gt/cameras.txt, images.txt, points3D.txt   COLMAP text model of the static phones
      gt/mesh_subject.ply                the subject in its own frame (file units)
      gt/mesh_world_rest.ply             the subject at its rest pose in the world
      gt/sync.json                       offsets, clap time, fps, per-frame timestamps
      gt/subject_poses.json              world_from_subject per rendered frame of each phone
      gt/scene.json                      rest pose, cameras and config
      gt/board.json                      with a board (`VideoConfig.board`, static in the world): its corners

`sync.json`: {"fps", "duration_s", "variable_frame_rate", "time_base": "1/90000",
"audio_rate", "clap_time_s" (world), "flash_on_s", "flash_off_s" (world, null without
flash), "exposure_s", "phones": {"phoneK": {"offset_s", "has_audio",
"frame_pts" (ints in time_base), "frame_times_s" (local, = PTS seconds),
"clap_local_s" (= clap_time_s - offset_s)}}}.

`subject_poses.json`: {"convention": ..., "phones": {"phoneK": [{"frame": j,
"world_time_s": t, "world_from_subject": 4x4 row-major nested list}, ...]}}.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Literal

import av
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError
from sfm_face.geometry.camera import Camera
from sfm_face.synthetic.board import BoardConfig, write_board_json
from sfm_face.synthetic.camera import PhoneRigConfig, write_colmap_model
from sfm_face.synthetic.deform import DeformConfig, deform_sample_head
from sfm_face.synthetic.mesh import DetailConfig, write_ply
from sfm_face.synthetic.render import RenderConfig
from sfm_face.synthetic.stills import (
    _jsonable,
    phone_names,
    prepare_subject,
    rotation_x,
    rotation_y,
    write_scene_json,
)

logger = logging.getLogger(__name__)

TIME_BASE = Fraction(1, 90000)  # PTS unit of the video streams (the MPEG 90 kHz clock)


@dataclass(frozen=True, kw_only=True)
class VideoConfig:
    """Options of `render_videos`."""

    rig: PhoneRigConfig = field(default_factory=PhoneRigConfig)  # phones and their cameras
    render: RenderConfig = field(default_factory=RenderConfig)  # shading, noise, backdrop
    detail: DetailConfig | None = field(default_factory=DetailConfig)  # None: texture as is
    subject_yaw_deg: float | None = None  # rest yaw; None: 180 for cow.obj (Spot), else 0
    texture: str | None = None  # image replacing the mesh's own texture (mesh needs UVs); None: the mesh's
    board: BoardConfig | None = None  # a printed ChArUco board beside the subject, static with the phones; None: none
    duration_s: float = 3.0  # length of every recording in seconds
    fps: float = 30.0  # nominal frame rate
    max_offset_s: float = 1.0  # start offsets are uniform in [0, max_offset_s)
    variable_frame_rate: bool = False  # jitter each frame's timestamp (real VFR PTS)
    vfr_jitter: float = 0.3  # VFR jitter, uniform +- this fraction of a frame interval (< 0.5)
    turn_deg: float = 40.0  # total yaw of the subject over the world time span
    nod_deg: float = 8.0  # pitch amplitude of the nod in degrees
    nod_period_s: float = 2.0  # period of the nod in seconds
    audio: bool = True  # write an AAC audio track with room noise and a clap
    drop_audio_phones: tuple[int, ...] = ()  # 1-based phone numbers recorded without audio
    audio_rate: int = 48000  # audio sample rate in Hz (48 kHz, the phone default)
    audio_codec: Literal["aac", "pcm_s16le"] = "aac"  # AAC as phones record (its pre-echo can
    # move a threshold onset ~1 ms early); pcm_s16le is exact
    room_noise_rms: float = 0.003  # RMS of the low-pass room noise (about -50 dBFS)
    clap_peak: float = 0.8  # peak amplitude of the clap
    flash: bool = False  # switch a light on and off inside every recording (a visual sync event)
    flash_duration_s: float = 0.4  # how long the light stays on, seconds
    flash_gain: float = 1.5  # radiance factor while the light is on
    exposure_frames: float = 1.0  # exposure time as a fraction of the frame interval (1: 360-degree shutter)
    crf: int = 18  # x264 constant rate factor (18: visually lossless)
    preset: str = "veryfast"  # x264 speed preset
    seed: int = 0  # seed of offsets, clap time, jitter, noise
    deform: DeformConfig | None = None  # a deforming sample head (`--deform jaw,ears`, sfm_face.synthetic.deform): its
    # vertices at each frame's world time; None: the rigid subject (renders byte-identical to before)


def subject_pose(t: float, config: VideoConfig, rest: NDArray[np.float64]) -> NDArray[np.float64]:
    """`world_from_subject` at world time t (see module doc).

    Args:
        t: World time in seconds.
        config: Motion options.
        rest: (4, 4) rest pose world_from_subject.

    Returns:
        (4, 4) world_from_subject.
    """
    span = config.duration_s + config.max_offset_s
    yaw = -0.5 * config.turn_deg * math.cos(math.pi * t / span)
    pitch = config.nod_deg * math.sin(2.0 * math.pi * t / config.nod_period_s)
    return rotation_y(yaw) @ rotation_x(pitch) @ rest


def _validate(config: VideoConfig) -> None:
    if config.duration_s <= 0 or config.fps <= 0:
        raise ConfigError(
            f"duration_s={config.duration_s}, fps={config.fps}: both must be > 0; use e.g. 3 and 30"
        )
    if not 0 <= config.max_offset_s < config.duration_s:
        raise ConfigError(
            f"max_offset_s={config.max_offset_s}: must be in [0, duration_s={config.duration_s}) so "
            "all recordings overlap; lower it"
        )
    if not 0 <= config.vfr_jitter < 0.5:
        raise ConfigError(f"vfr_jitter={config.vfr_jitter}: must be in [0, 0.5) to keep frames ordered")
    if config.flash and not (0 < config.exposure_frames <= 1 and config.flash_gain > 0 and config.flash_duration_s > 0):
        raise ConfigError(
            f"flash: exposure_frames={config.exposure_frames}, flash_gain={config.flash_gain}, flash_duration_s="
            f"{config.flash_duration_s}: need 0 < exposure_frames <= 1 and positive gain and duration"
        )
    if config.audio_codec not in ("aac", "pcm_s16le"):
        raise ConfigError(f"audio_codec={config.audio_codec!r}: use 'aac' or 'pcm_s16le'")
    if config.rig.width % 2 or config.rig.height % 2:
        raise ConfigError(
            f"resolution {config.rig.width}x{config.rig.height}: yuv420p needs even sizes; use even values"
        )
    n = config.rig.num_phones
    bad = [k for k in config.drop_audio_phones if not 1 <= k <= n]
    if bad:
        raise ConfigError(f"drop_audio_phones={bad}: phone numbers are 1..{n}; fix the list")


def draw_offsets(n: int, config: VideoConfig, rng: np.random.Generator) -> NDArray[np.float64]:
    """Start offsets in [0, max_offset_s), kept at least 5% of a frame from whole frames.

    Args:
        n: Number of phones.
        config: Timing options.
        rng: Generator.

    Returns:
        (n,) offsets in seconds.
    """
    out = np.empty(n)
    for k in range(n):
        while True:
            o = rng.random() * config.max_offset_s
            frac = (o * config.fps) % 1.0
            if config.max_offset_s == 0 or min(frac, 1.0 - frac) > 0.05:
                break
        out[k] = o
    return out


def frame_pts(n_frames: int, config: VideoConfig, rng: np.random.Generator) -> NDArray[np.int64]:
    """Frame timestamps of one phone in units of `TIME_BASE`, starting at 0.

    Args:
        n_frames: Number of frames.
        config: Timing options.
        rng: Generator for VFR jitter.

    Returns:
        (n_frames,) strictly increasing int64 PTS.
    """
    t = np.arange(n_frames) / config.fps
    if config.variable_frame_rate and n_frames > 1:
        jit = (rng.random(n_frames) * 2.0 - 1.0) * config.vfr_jitter / config.fps
        jit[0] = 0.0
        t = t + jit
    pts = np.round(t / float(TIME_BASE)).astype(np.int64)
    return pts


def make_audio(
    n_samples: int,
    *,
    rate: int,
    clap_local_s: float,
    config: VideoConfig,
    rng: np.random.Generator,
    clap_rng_seed: int,
) -> NDArray[np.float32]:
    """Room noise plus a clap whose onset is at local time `clap_local_s`.

    Args:
        n_samples: Length in samples.
        rate: Sample rate in Hz.
        clap_local_s: Onset time of the clap in the recording's clock (seconds).
        config: Audio levels.
        rng: Generator for the room noise (per phone).
        clap_rng_seed: Seed of the clap waveform (the same acoustic event at every phone).

    Returns:
        (n_samples,) float32 in [-1, 1].
    """
    white = rng.standard_normal(n_samples)
    # One-pole low-pass (a room hum/hiss mix), normalised to the requested RMS.
    alpha = 0.05
    from scipy.signal import lfilter

    room = lfilter([alpha], [1.0, alpha - 1.0], white)
    room *= config.room_noise_rms / max(float(room.std()), 1e-12)
    t = np.arange(n_samples) / rate - clap_local_s
    on = t >= 0
    tau = t[on]
    env = (1.0 - np.exp(-tau / 0.0002)) * np.exp(-tau / 0.010)
    burst = np.random.default_rng(clap_rng_seed).standard_normal(on.sum())
    burst /= max(float(np.abs(burst[: max(1, int(0.005 * rate))]).max()), 1e-12)
    sig = room
    sig[on] += config.clap_peak * env * burst
    return np.clip(sig, -1.0, 1.0).astype(np.float32)


def x264_options(*, crf: int | str, preset: str) -> dict[str, str]:
    """libx264 options (PyAV's ``stream.options``) under which the same frames give the same file on every run.

    libx264's AVX-512 routines made the output depend on where the buffers lie in memory: the same 12 frames gave 2-3
    different files in 5 runs, and the same 5 runs with address randomisation off (``setarch -R``) one file. With
    x264's assembly up to AVX2 (or none) they gave one file in 6 of 6 runs (docs/rig.md "Limits"). So on a CPU with
    AVX-512 (as numpy detects it) x264 is held to AVX2, which every AVX-512 CPU has; elsewhere it detects the CPU as
    usual. The file still depends on the CPU's instruction sets (x264's assembly and C differ in rounding).
    """
    options = {"crf": str(crf), "preset": preset}
    if _has_avx512():
        options["x264-params"] = "asm=AVX2"
    return options


@functools.cache
def _has_avx512() -> bool:
    """Whether numpy's run-time CPU detection found AVX-512 (F) and AVX2 (False where numpy does not say)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as cpu
    except ImportError:  # numpy < 2
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as cpu  # type: ignore[no-redef]
        except ImportError:
            return False
    return bool(cpu.get("AVX512F") and cpu.get("AVX2"))


def _write_mp4(
    path: Path,
    *,
    render_frame: Callable[[int], NDArray[np.uint8]],
    pts: NDArray[np.int64],
    audio: NDArray[np.float32] | None,
    config: VideoConfig,
) -> None:
    """Render the frames (this thread) and encode them (H.264 with :func:`x264_options`, audio) on a thread of their own,
    so that rendering and encoding overlap."""
    import queue
    import threading

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.mp4")
    w, h = config.rig.width, config.rig.height
    frames: queue.Queue[NDArray[np.uint8] | None] = queue.Queue(maxsize=4)
    failed: list[BaseException] = []

    def encode() -> None:
        with av.open(str(tmp), mode="w") as container:
            vs = container.add_stream("libx264", rate=Fraction(config.fps).limit_denominator(1001))
            vs.width = w
            vs.height = h
            vs.pix_fmt = "yuv420p"
            vs.time_base = TIME_BASE
            vs.codec_context.time_base = TIME_BASE
            vs.options = x264_options(crf=config.crf, preset=config.preset)
            astream = None
            if audio is not None:
                astream = container.add_stream(config.audio_codec, rate=config.audio_rate)
                astream.layout = "mono"
                astream.time_base = Fraction(1, config.audio_rate)
            for p in pts:
                img = frames.get()
                if img is None:  # the renderer failed: it raises in the calling thread
                    return
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                frame.pts = int(p)
                frame.time_base = TIME_BASE
                for packet in vs.encode(frame):
                    container.mux(packet)
            for packet in vs.encode():
                container.mux(packet)
            if astream is not None and audio is not None:
                chunk = 1024  # the AAC frame size
                for i0 in range(0, len(audio), chunk):
                    a = audio[i0 : i0 + chunk].reshape(1, -1)
                    if config.audio_codec == "aac":
                        af = av.AudioFrame.from_ndarray(np.ascontiguousarray(a), format="fltp", layout="mono")
                    else:
                        a16 = np.ascontiguousarray(np.round(a * 32767.0).astype(np.int16))
                        af = av.AudioFrame.from_ndarray(a16, format="s16", layout="mono")
                    af.sample_rate = config.audio_rate
                    af.pts = i0
                    af.time_base = Fraction(1, config.audio_rate)
                    for packet in astream.encode(af):
                        container.mux(packet)
                for packet in astream.encode():
                    container.mux(packet)

    def run() -> None:
        try:
            encode()
        except BaseException as e:  # handed to the rendering thread, which raises it
            failed.append(e)

    def hand_over(item: NDArray[np.uint8] | None) -> bool:
        """Queue ``item`` for the encoder; False when the encoder has stopped (it failed)."""
        while encoder.is_alive():
            try:
                frames.put(item, timeout=0.5)
                return True
            except queue.Full:
                continue
        return False

    encoder = threading.Thread(target=run, name=f"encode-{path.stem}", daemon=True)
    encoder.start()
    try:
        for j in range(len(pts)):
            if not hand_over(render_frame(j)):
                break
    except BaseException:
        hand_over(None)  # tell the encoder to stop
        encoder.join()
        tmp.unlink(missing_ok=True)
        raise
    encoder.join()
    if failed:
        tmp.unlink(missing_ok=True)
        raise failed[0]
    tmp.replace(path)


def render_videos(mesh_path: Path | str, out_dir: Path | str, config: VideoConfig) -> Path:
    """Render N unsynchronised phone videos of the moving subject, with ground truth.

    See the module docstring for the timing model, the motion and the layout.

    Args:
        mesh_path: Textured mesh (OBJ+MTL, PLY with vertex colours, glTF).
        out_dir: Output folder (created; existing files are overwritten).
        config: Options.

    Returns:
        out_dir.
    """
    _validate(config)
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    setup = prepare_subject(
        mesh_path,
        rig=config.rig,
        render=config.render,
        detail=config.detail,
        subject_yaw_deg=config.subject_yaw_deg,
        texture=config.texture,
        board=config.board,
    )
    rest = setup.world_from_subject_rest
    n = len(setup.cameras)
    names = phone_names(n)
    rng = np.random.default_rng(config.seed)
    offsets = draw_offsets(n, config, rng)
    n_frames = max(1, round(config.duration_s * config.fps))
    lo = float(offsets.max())
    hi = float(offsets.min()) + config.duration_s
    margin = 0.2 * (hi - lo)
    clap_time = lo + margin + rng.random() * (hi - lo - 2 * margin)
    clap_seed = int(rng.integers(2**31))
    n_audio = round(config.duration_s * config.audio_rate)
    exposure = config.exposure_frames / config.fps
    flash_on = flash_off = None
    if config.flash:
        # Its own generator, so that switching the flash on changes nothing else of the capture.
        frng = np.random.default_rng([config.seed, 99])
        dur = min(config.flash_duration_s, 0.3 * (hi - lo))
        flash_on = lo + margin + frng.random() * max(hi - lo - 2 * margin - dur, 0.0)
        flash_off = flash_on + dur

    sync: dict[str, object] = {
        "fps": config.fps,
        "duration_s": config.duration_s,
        "variable_frame_rate": config.variable_frame_rate,
        "time_base": f"{TIME_BASE.numerator}/{TIME_BASE.denominator}",
        "audio_rate": config.audio_rate,
        "clap_time_s": clap_time,
        "flash_on_s": flash_on,
        "flash_off_s": flash_off,
        "exposure_s": exposure,
        "phones": {},
    }
    poses: dict[str, object] = {
        "convention": "world_from_subject (4x4, row-major) at world time offset_s + frame PTS",
        "phones": {},
    }
    t_render = 0.0
    for k, (cam, name) in enumerate(zip(setup.cameras, names, strict=True)):
        pts = frame_pts(n_frames, config, rng)
        local = pts * float(TIME_BASE)
        world_t = offsets[k] + local
        noise_rng = np.random.default_rng([config.seed, k])
        has_audio = config.audio and (k + 1) not in config.drop_audio_phones
        audio = None
        if has_audio:
            audio = make_audio(
                n_audio,
                rate=config.audio_rate,
                clap_local_s=clap_time - offsets[k],
                config=config,
                rng=np.random.default_rng([config.seed, k, 1]),
                clap_rng_seed=clap_seed,
            )
        pose_list = [subject_pose(float(t), config, rest) for t in world_t]
        gains = np.ones(n_frames)
        if flash_on is not None and flash_off is not None:
            lit = np.clip(np.minimum(world_t + exposure / 2, flash_off) - np.maximum(world_t - exposure / 2, flash_on), 0.0, None)
            gains += (config.flash_gain - 1.0) * lit / exposure

        def render_frame(
            j: int,
            cam: Camera = cam,
            pose_list: list[NDArray[np.float64]] = pose_list,
            noise_rng: np.random.Generator = noise_rng,
            gains: NDArray[np.float64] = gains,
            world_t: NDArray[np.float64] = world_t,
        ) -> NDArray[np.uint8]:
            if config.deform is not None:
                setup.scene.set_subject_vertices(deform_sample_head(setup.mesh.vertices, float(world_t[j]), config.deform))
            return setup.scene.render(cam, pose_list[j], rng=noise_rng, gain=float(gains[j]))

        ts = time.perf_counter()
        _write_mp4(
            out_dir / "videos" / f"{name}.mp4",
            render_frame=render_frame,
            pts=pts,
            audio=audio,
            config=config,
        )
        t_render += time.perf_counter() - ts
        sync["phones"][name] = {  # type: ignore[index]
            "offset_s": float(offsets[k]),
            "has_audio": has_audio,
            "frame_pts": pts.tolist(),
            "frame_times_s": local.tolist(),
            "clap_local_s": clap_time - float(offsets[k]),
        }
        poses["phones"][name] = [  # type: ignore[index]
            {"frame": j, "world_time_s": float(world_t[j]), "world_from_subject": pose_list[j]}
            for j in range(n_frames)
        ]
        logger.info("%s: %d frames, offset %.4f s", name, n_frames, offsets[k])

    gt = out_dir / "gt"
    write_colmap_model(setup.cameras, [f"{nm}.png" for nm in names], gt)
    write_ply(setup.mesh, gt / "mesh_subject.ply")
    write_ply(setup.mesh, gt / "mesh_world_rest.ply", target_from_subject=rest)
    (gt / "sync.json").write_text(json.dumps(_jsonable(sync), indent=1))
    (gt / "subject_poses.json").write_text(json.dumps(_jsonable(poses)))
    write_scene_json(gt / "scene.json", setup, rest, config)
    if setup.board is not None:
        write_board_json(gt / "board.json", setup.board)
    if config.deform is not None:
        setup.scene.set_subject_vertices(None)
        (gt / "deform.json").write_text(json.dumps({
            "function": "sfm_face.synthetic.deform.deform_sample_head(vertices of gt/mesh_subject.ply, world_time_s, config)",
            "world_time_s": "subject_poses.json's world_time_s of each frame", "parts": [str(p) for p in config.deform.parts],
            "jaw_deg": config.deform.jaw_deg, "ear_deg": config.deform.ear_deg, "period_s": config.deform.period_s}, indent=1))
    logger.info(
        "rendered %d videos x %d frames in %.1f s (total %.1f s)",
        n,
        n_frames,
        t_render,
        time.perf_counter() - t0,
    )
    return out_dir


def read_video_timestamps(path: Path) -> tuple[NDArray[np.float64], int]:
    """Decode a video's frame timestamps (seconds) with PyAV.

    Args:
        path: An mp4 file.

    Returns:
        (F,) sorted presentation times in seconds and the number of decoded frames.
    """
    if not path.is_file():
        raise InputError(f"{path}: video does not exist; render it first")
    with av.open(str(path)) as c:
        vs = c.streams.video[0]
        times = [float(f.pts * vs.time_base) for f in c.decode(vs)]
    return np.sort(np.asarray(times)), len(times)
