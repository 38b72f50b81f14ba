"""The `sfm-face` command line (typer). An adapter only: it builds configs and calls stage functions.

Errors from the library (:mod:`sfm_face.errors`) become one red line and a non-zero exit code;
no traceback unless ``--verbose``.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import signal
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape

from sfm_face import __version__
from sfm_face.capture.config import MaskConfig, MaskMode
from sfm_face.config import (
    CameraMode,
    FeatureConfig,
    MapperConfig,
    MatchConfig,
    PairMode,
    SparseConfig,
    VerifyConfig,
    config_from_dict,
)
from sfm_face.errors import ConfigError, SfmFaceError
from sfm_face.progress import RichProgress
from sfm_face.workspace import StageResult, Workspace

#: `sfm-face --help` lists the commands in the order a capture goes through them, then the tools.
COMMAND_ORDER = ("run", "demo", "sync", "keyframes", "masks", "sparse", "scale", "dense", "mesh", "texture", "measure", "report",
                 "export", "batch", "evaluate", "compare", "synth", "stereo", "calibrate")


def _plain_flags(params: list[Any]) -> list[Any]:
    """Flags take no value: their help shows no ``<bool>`` type."""
    for p in params:
        if getattr(p, "is_flag", False) and p.metavar is None:
            p.metavar = ""
    return params


class _Group(typer.core.TyperGroup):
    """The command group: commands in pipeline order (COMMAND_ORDER), flags without a type in every help page."""

    def list_commands(self, ctx: Any) -> list[str]:
        names = super().list_commands(ctx)
        return sorted(names, key=lambda n: COMMAND_ORDER.index(n) if n in COMMAND_ORDER else len(COMMAND_ORDER))

    def get_params(self, ctx: Any) -> list[Any]:
        return _plain_flags(super().get_params(ctx))

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        cmd = super().get_command(ctx, cmd_name)
        if cmd is not None:
            _plain_flags(cmd.get_params(ctx))
        return cmd


app = typer.Typer(
    cls=_Group,
    name="sfm-face",
    help="A few phone videos or photos of a face (animal or person) to a textured 3D mesh, on a laptop CPU.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
console = Console(stderr=True, emoji=False)  # emoji=False: a value such as "known:100:" prints as typed
logger = logging.getLogger("sfm_face")

_state: dict[str, bool] = {"verbose": False}


def _setup_logging(verbose: bool, workspace: Workspace | None = None) -> None:
    logging.raiseExceptions = False  # a log write that fails (a full disk) is not the user's error: no traceback
    root = logging.getLogger("sfm_face")
    root.handlers.clear()
    root.setLevel(logging.DEBUG)
    handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    handler.setLevel(logging.DEBUG if verbose else logging.WARNING)
    root.addHandler(handler)
    if workspace is not None and workspace.root.is_dir():
        try:
            workspace.logs_dir.mkdir(exist_ok=True)
            fh = logging.FileHandler(workspace.logs_dir / "sfm-face.log", encoding="utf-8")
        except OSError as exc:  # a read-only workspace: commands that only read it still work
            root.debug("no log file in %s (%s)", workspace.logs_dir, exc.strerror)
            return
        fh.setLevel(logging.DEBUG)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(fh)


def _open(path: Path, *, create: bool = True, lock: bool = True) -> Workspace:
    """The setup every workspace command repeats: create (or require) the folder, hold it, log into it.

    ``lock``: hold the workspace for this process (a second run on it fails in one line, exit 6)
    and clear what an interrupted run left (hidden temporaries).
    """
    ws = Workspace(path)
    if not create:
        _guard(ws.require)
    if lock:
        _guard(ws.acquire)  # creates the folder too
    elif create:
        _guard(ws.create)
    _setup_logging(_state["verbose"], ws)
    return ws


#: errno -> the fix of an OSError that reaches the CLI (a full disk, a read-only folder).
_OS_FIXES = {
    errno.ENOSPC: "the disk is full: free space and run the same command again (finished stages are kept)",
    errno.EDQUOT: "the disk quota is exhausted: free space and run the same command again (finished stages are kept)",
    errno.EROFS: "the file system is read-only: give a writable workspace folder",
    errno.EACCES: "no permission: give a folder you can write, or fix its permissions",
    errno.EPERM: "no permission: give a folder you can write, or fix its permissions",
    errno.EFBIG: "a file grew larger than the system allows (a file-size limit, `ulimit -f`): raise it and run the same command again",
}


def _fail(exc: BaseException, code: int) -> None:
    if _state["verbose"]:
        console.print_exception()
    console.print(f"[bold red]error:[/] {_e(exc)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _e(value: Any) -> str:
    """``value`` as text that rich prints as it is (a path with ``[`` ``]`` is not markup)."""
    return escape(str(value))


def _guard(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run a stage, mapping our errors to one line + exit code."""
    try:
        return fn(*args, **kwargs)
    except SfmFaceError as exc:
        _fail(exc, exc.exit_code)
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/]: finished stages are kept; run the same command again to resume")
        raise typer.Exit(130) from None
    except MemoryError:
        _fail(MemoryError("out of memory; lower --max-image-size or the feature counts"), 5)
    except OSError as exc:
        where = exc.filename or "sfm-face"
        fix = _OS_FIXES.get(exc.errno or 0, "check the path and the disk")
        _fail(OSError(f"{where}: {exc.strerror or exc}; {fix}"), 6)
    except Exception as exc:  # a library's own wording of a refused write (pycolmap's SQLite, Open3D)
        text = str(exc)
        for words, code in (("disk is full", errno.ENOSPC), ("No space left", errno.ENOSPC), ("Read-only file system", errno.EROFS),
                            ("readonly database", errno.EROFS)):
            if words in text:
                _fail(OSError(f"{text.splitlines()[0][:300]}; {_OS_FIXES[code]}"), 6)
        raise


def _load_config_file(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file; give a JSON file (see docs/cli.md)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg}); fix the file") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object with sections features/matching/verify/mapper")
    return data


#: The `--subject` option of sparse, dense and run (docs/subject.md).
SubjectOption = Annotated[
    str,
    typer.Option(
        "--subject",
        help="What to reconstruct: auto (find the subject the phones look at: its box and masks, the background left out), "
        "all (everything), masks:DIR (your masks, <image name>.png), box:X0,Y0,Z0,X1,Y1,Z1 (a box in the sparse model's frame).",
    ),
]

#: The `--scale-points` option of run and scale (docs/scale.md).
ScalePointsOption = Annotated[
    Path | None,
    typer.Option(
        "--scale-points",
        help='known:MM: JSON with the two points, each \\[x, y, z] in sparse/0\'s frame or {"image.png": \\[u, v], ...} (pixels in 2+ images).',
    ),
]


def _scale_config(spec: str | None, points: Path | None) -> Any:
    """The scale stage's config of `--scale` and `--scale-points` (a malformed value is a ConfigError here, before any stage)."""
    from sfm_face.scale import ScaleConfig, parse_scale

    return ScaleConfig(spec=None if spec is None else parse_scale(spec), points=None if points is None else str(points.absolute()))


def _threads(value: int | None) -> int | None:
    """Check `--threads` and hand OpenCV and numba (the dense stage's kernels) the same count; None: the defaults."""
    if value is None:
        return None
    if value < 1:
        raise ConfigError(f"--threads {value}: give 1 or more threads (1: single-threaded, for timing or debugging)")
    import cv2

    cv2.setNumThreads(value)
    import numba

    numba.set_num_threads(min(value, numba.config.NUMBA_NUM_THREADS))
    return value


def _with_threads(cfg: SparseConfig, threads: int | None) -> SparseConfig:
    """``cfg`` with the thread counts of features and matching set to ``threads`` (None: unchanged); pycolmap's mapping
    stays on ``MapperConfig.num_threads`` (1: its threaded initial-pair search is not repeatable)."""
    if threads is None:
        return cfg
    return dataclasses.replace(
        cfg,
        features=dataclasses.replace(cfg.features, num_threads=threads),
        matching=dataclasses.replace(cfg.matching, num_threads=threads),
    )


def _override(cfg: Any, **values: Any) -> Any:
    changes = {k: v for k, v in values.items() if v is not None}
    return dataclasses.replace(cfg, **changes) if changes else cfg


def _print_version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Show every step's log and full tracebacks.")] = False,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.", is_eager=True, callback=_print_version)] = False,
) -> None:
    """sfm-face: phone videos or photos of a face to a textured 3D mesh."""
    _state["verbose"] = verbose


@app.command()
def sparse(
    images: Annotated[Path, typer.Argument(help="Folder of photos (searched recursively; non-image files are skipped).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Workspace folder (created; COLMAP layout, see docs/workspace.md).")],
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo every stage even if its outputs are current.")] = False,
    config_file: Annotated[Path | None, typer.Option("--config", help="JSON file with sections features/matching/verify/mapper; CLI options override it.")] = None,
    masks: Annotated[Path | None, typer.Option("--masks", help="Folder of masks <image name>.png (COLMAP layout); features only where the mask is non-zero.")] = None,
    max_image_size: Annotated[int | None, typer.Option(help="Longest image side used for detection (larger images are downscaled, keypoints scaled back); 0 = full size. Default 2000.")] = None,
    max_sift: Annotated[int | None, typer.Option(help="SIFT keypoints per image (default 8000).")] = None,
    max_orb: Annotated[int | None, typer.Option(help="ORB keypoints per image (default 3000; 0 disables ORB).")] = None,
    affine_tilt: Annotated[int | None, typer.Option(help="ASIFT: SIFT also on affine-warped views up to this tilt (3-5), for cameras far apart; slower. Default 0 (off).")] = None,
    pair_mode: Annotated[PairMode | None, typer.Option(help="Pairs to match: auto (exhaustive up to 80 images, else retrieval), exhaustive, sequential, retrieval.")] = None,
    camera_mode: Annotated[CameraMode | None, typer.Option(help="Shared intrinsics: auto (one camera per phone model and size), single, per-image.")] = None,
    camera_params: Annotated[str | None, typer.Option(help="Force intrinsics in COLMAP order of the camera model, e.g. 'f,cx,cy,k' for SIMPLE_RADIAL.")] = None,
    intrinsics: Annotated[Path | None, typer.Option(help="Calibrated intrinsics (the JSON of `sfm-face calibrate`), held fixed; an image gets the camera named like its folder or file stem (cam01 <-> int_cam01_img).")] = None,
    init_min_inliers: Annotated[int | None, typer.Option(help="Inliers the first image pair needs (default 50; COLMAP 100).")] = None,
    init_min_tri_angle: Annotated[float | None, typer.Option(help="Triangulation angle in degrees the first pair needs (default 8; COLMAP 16).")] = None,
    threads: Annotated[int | None, typer.Option(help="Threads of features, matching, OpenCV and the dense kernels; default: 2 for features and matching, all cores for OpenCV and numba. Results do not depend on it (pycolmap's mapping runs on 1 thread: `mapper.num_threads` in --config).")] = None,
    subject: SubjectOption = "auto",
) -> None:
    """Photos to a COLMAP sparse model: features, matching, AC-RANSAC verification, pycolmap mapping; then the subject's box and masks."""

    def build() -> SparseConfig:
        data = _load_config_file(config_file)
        base = config_from_dict(SparseConfig, data, where=str(config_file or "config")) if data else SparseConfig()
        return _with_threads(SparseConfig(
            features=_override(base.features, max_image_size=max_image_size, max_sift_features=max_sift, max_orb_features=max_orb, orb=(None if max_orb is None else max_orb > 0),
                                affine_max_tilt=affine_tilt),
            matching=_override(base.matching, pair_mode=pair_mode),
            verify=base.verify,
            mapper=_override(base.mapper, camera_mode=camera_mode, camera_params=camera_params, init_min_num_inliers=init_min_inliers, init_min_tri_angle=init_min_tri_angle,
                             intrinsics=str(intrinsics) if intrinsics else None),
        ), _threads(threads))

    cfg = _guard(build)
    from sfm_face import sparse as sparse_stage
    from sfm_face import subject as subject_stage

    subject_cfg = _guard(subject_stage.parse_subject, subject)
    ws = _open(output)
    with RichProgress(console) as progress:
        model = _guard(sparse_stage.run, images, ws, cfg, overwrite=overwrite, progress=progress, masks_folder=masks)
        found = _guard(subject_stage.run, ws, subject_cfg, overwrite=overwrite, progress=progress)
        _guard(_refine_cameras, ws, cfg, overwrite=overwrite, progress=progress)
    _print_sparse_summary(ws, model)
    _print_subject(found)


@app.command("run")
def run_cmd(
    ctx: typer.Context,
    inputs: Annotated[list[Path], typer.Argument(help="The phones' videos (2 or more), or one folder of photos.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Workspace folder (see docs/workspace.md).")],
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo every stage even if its outputs are current.")] = False,
    config_file: Annotated[Path | None, typer.Option("--config", help="JSON object of PipelineConfig sections (sparse, refine, dense, mesh, texture, ...; "
                                                     "docs/cli.md), as `batch --config`; the options given here override it.")] = None,
    until: Annotated[str, typer.Option(help="Last stage to run: sparse, dense, mesh or texture.")] = "texture",
    offsets: Annotated[str | None, typer.Option(help="Videos: time offsets in seconds, comma-separated, instead of measuring them.")] = None,
    cameras: Annotated[Path | None, typer.Option(help="Videos: calibration of the static phones (COLMAP model folder or cameras JSON): frame-exact sync by silhouette coherence (see `sfm-face sync --cameras`).")] = None,
    num_keyframes: Annotated[int | None, typer.Option("--num-keyframes", "-n", help="Videos: number of synchronized instants to reconstruct from.")] = None,
    octree_depth: Annotated[int | None, typer.Option(help="Poisson octree depth (default 10).")] = None,
    mode: Annotated[str, typer.Option(help="Videos: auto (rig when the phones stood still), static (the phones at one instant), rig (every instant as one pose of the phone rig around the moving subject; docs/rig.md), all.")] = "auto",
    mask_mode: Annotated[str, typer.Option(help="Videos: subject masks: auto (motion in rig mode, none in static mode), none, motion, file.")] = "auto",
    mask_folder: Annotated[Path | None, typer.Option(help="--mask-mode file: folder holding phoneK/frame_NNNN.png.png.")] = None,
    rig_instants: Annotated[int | None, typer.Option(help="Rig mode: at most this many keyframe instants, evenly spread, are reconstructed (default 10; 0: all).")] = None,
    subject: SubjectOption = "auto",
    threads: Annotated[int | None, typer.Option(help="Threads of every step (see `sfm-face sparse --threads`); results do not depend on it.")] = None,
    scale: Annotated[str | None, typer.Option("--scale", help="Millimetres (WS/scale.json, docs/scale.md): board:charuco,SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM[,DICT] "
                                               "(a printed ChArUco board 2+ phones see), distance:A,B,MM (between two phones' lenses: images, "
                                               "stems or phone folders), known:MM (with --scale-points) or none. Default: the scale given before, if any.")] = None,
    scale_points: ScalePointsOption = None,
) -> None:
    """The whole pipeline: videos (sync, keyframes) or photos -> sparse -> dense -> mesh -> textured mesh."""
    from sfm_face import pipeline
    from sfm_face.capture.config import SyncMethod


    def build() -> pipeline.PipelineConfig:
        from sfm_face.subject import parse_subject

        data = _load_config_file(config_file)
        base = config_from_dict(pipeline.PipelineConfig, data, where=str(config_file or "config")) if data else pipeline.PipelineConfig()

        def given(name: str) -> bool:  # options with a default (--until texture, ...) override the config file only when typed
            source = ctx.get_parameter_source(name)  # typer's own click: compare by name
            return not data or source is None or source.name not in ("DEFAULT", "DEFAULT_MAP")

        base = dataclasses.replace(base, subject=parse_subject(subject) if given("subject") else base.subject,
                                   sparse=_with_threads(base.sparse, _threads(threads)))
        try:
            stage = pipeline.Stage(until) if given("until") else base.until
        except ValueError:
            raise ConfigError(f"--until {until!r}: choose sparse, dense, mesh or texture") from None
        try:
            vmode = pipeline.VideoMode(mode) if given("mode") else base.video_mode
        except ValueError:
            raise ConfigError(f"--mode {mode!r}: choose auto, static, rig or all") from None
        mcfg = base.masks if not given("mask_mode") else None if mask_mode == "auto" else _mask_config(mask_mode, mask_folder)
        sync_cfg = base.sync
        if offsets is not None:
            sync_cfg = dataclasses.replace(sync_cfg, method=SyncMethod.MANUAL, offsets_s=_parse_offsets(offsets))
        if cameras is not None:
            sync_cfg = dataclasses.replace(sync_cfg, cameras=str(cameras))
        return dataclasses.replace(
            base,
            until=stage,
            sync=sync_cfg,
            keyframes=_override(base.keyframes, num_keyframes=num_keyframes),
            mesh=_override(base.mesh, octree_depth=octree_depth),
            video_mode=vmode,
            masks=mcfg,
            rig_max_instants=base.rig_max_instants if rig_instants is None else rig_instants,
            scale=_scale_config(scale, scale_points) if scale is not None or scale_points is not None or not data else base.scale,
        )

    cfg = _guard(build)
    ws = _open(output)
    with RichProgress(console) as progress:
        outputs = _guard(pipeline.run, inputs, ws, cfg, overwrite=overwrite, progress=progress)
    from sfm_face.report import write_report

    html = _guard(write_report, ws)
    for line in pipeline.summary(outputs):
        console.print(line, highlight=False)
    console.print(f"figures: {_e(ws.report_path)}; report: {_e(html)}", highlight=False)


@app.command()
def synth(
    mesh: Annotated[Path, typer.Argument(help="Textured mesh to photograph: OBJ+MTL (map_Kd), PLY with vertex colours, or glTF.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Output folder: images/ (stills), videos/ (with --videos) and gt/ (ground truth).")],
    texture: Annotated[Path | None, typer.Option(help="Image replacing the mesh's own texture (the mesh needs UVs).")] = None,
    phones: Annotated[int, typer.Option(help="Number of virtual phones on the arc.")] = 4,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 960,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 540,
    arc: Annotated[float, typer.Option(help="Total angle of the arc of phones around the subject, degrees.")] = 90.0,
    hfov: Annotated[float, typer.Option(help="Horizontal field of view of every phone, degrees.")] = 60.0,
    distance: Annotated[float | None, typer.Option(help="Phone-to-subject distance in mesh units (default: the subject fills 60% of the frame height).")] = None,
    height_jitter: Annotated[float, typer.Option(help="Random phone heights, +- this fraction of the distance.")] = 0.05,
    detail: Annotated[bool, typer.Option(help="Bake high-frequency detail into the texture so features can be found (cartoon textures have none).")] = True,
    videos: Annotated[bool, typer.Option("--videos", help="Render videos of the subject turning in front of static phones instead of stills.")] = False,
    duration: Annotated[float, typer.Option(help="Video length in seconds.")] = 3.0,
    fps: Annotated[float, typer.Option(help="Video frame rate.")] = 30.0,
    turn: Annotated[float, typer.Option(help="Total yaw of the subject over the clip, degrees.")] = 40.0,
    nod: Annotated[float, typer.Option(help="Nod amplitude, degrees.")] = 8.0,
    no_audio: Annotated[str, typer.Option(help="Comma-separated phone numbers (1-based) recorded without audio, e.g. '2,4'.")] = "",
    vfr: Annotated[bool, typer.Option("--vfr", help="Variable frame rate: jittered real timestamps.")] = False,
    flash: Annotated[bool, typer.Option("--flash", help="Switch a light on (x1.5) for 0.4 s inside every video: a visual sync event.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of noise, offsets and clap time.")] = 0,
    board: Annotated[str | None, typer.Option(help="Stand a printed ChArUco board beside the subject: charuco,SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM[,DICT] "
                                              "(the --scale board: grammar); its corners go to gt/board.json (docs/scale.md).")] = None,
    mm_per_unit: Annotated[float, typer.Option(help="Millimetres per mesh unit, for --board (1000: the mesh is in metres).")] = 1000.0,
    deform: Annotated[str, typer.Option(help="With --videos: a deforming sample head, comma-separated parts: jaw (opens), ears (turn); "
                                             "a known motion of each vertex over time, in gt/deform.json (docs/fit.md).")] = "",
) -> None:
    """Render a synthetic multi-phone capture of a textured mesh with exact ground truth."""
    _setup_logging(_state["verbose"])
    from sfm_face.synthetic.board import BoardConfig
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.mesh import DetailConfig
    from sfm_face.synthetic.stills import StillsConfig, render_stills
    from sfm_face.synthetic.video import VideoConfig, render_videos

    def build_and_render() -> Path:
        from sfm_face.scale import parse_board

        rig = PhoneRigConfig(num_phones=phones, width=width, height=height, arc_deg=arc, hfov_deg=hfov, distance=distance, height_jitter=height_jitter, seed=seed)
        det = DetailConfig(seed=seed) if detail else None
        tex = str(texture) if texture else None
        brd = None if board is None else BoardConfig(spec=parse_board(board, option="--board"), mm_per_unit=mm_per_unit)
        from sfm_face.synthetic.deform import parse_deform

        motion = parse_deform(deform)
        if motion is not None and not videos:
            raise ConfigError(f"--deform {deform!r}: a deforming subject needs --videos (stills are one instant)")
        if not videos:
            return render_stills(mesh, output, StillsConfig(rig=rig, detail=det, texture=tex, seed=seed, board=brd))
        try:
            dropped = tuple(int(v) for v in no_audio.split(",") if v.strip())
        except ValueError:
            raise ConfigError(f"--no-audio {no_audio!r}: expected phone numbers like '2,4'") from None
        cfg = VideoConfig(rig=rig, detail=det, texture=tex, duration_s=duration, fps=fps, turn_deg=turn, nod_deg=nod,
                          drop_audio_phones=dropped, variable_frame_rate=vfr, flash=flash, seed=seed, board=brd, deform=motion)
        return render_videos(mesh, output, cfg)

    with console.status("rendering"):
        out = _guard(build_and_render)
    extra = ", gt/board.json (the board)" if board is not None else ""
    console.print(f"[bold green]capture[/] {_e(out)}: {'videos/' if videos else 'images/'} and gt/ (ground truth){extra}", highlight=False)


@app.command()
def demo(
    output: Annotated[Path, typer.Option("--output", "-o", help="Workspace of the demo (the rendered sample is cached in WS/capture).")] = Path("work/demo"),
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Render and reconstruct again from scratch.")] = False,
    until: Annotated[str, typer.Option(help="Last stage to run: sparse, dense, mesh or texture.")] = "texture",
) -> None:
    """Render the embedded sample (a procedural cow's head in a barn, 4 phones), reconstruct it with nothing given and print how close it came to the truth."""
    import dataclasses as _dc

    from sfm_face import demo as demo_stage
    from sfm_face import pipeline

    try:
        stage = pipeline.Stage(until)
    except ValueError:
        _fail(ConfigError(f"--until {until!r}: choose sparse, dense, mesh or texture"), 3)
    cfg = demo_stage.DemoConfig()
    cfg = _dc.replace(cfg, pipeline=_dc.replace(cfg.pipeline, until=stage))
    ws = _open(output)
    with RichProgress(console) as progress:
        result = _guard(demo_stage.run, ws, cfg, overwrite=overwrite, progress=progress)
    if "sparse" in result.stages:
        _print_sparse_summary(ws, result.stages["sparse"])
    if "subject" in result.stages:
        _print_subject(result.stages["subject"])
    _print_evaluation(result.evaluation)
    _print_times(result.stages.values())
    console.print(f"report: {_e(ws.root / 'report.html')}", highlight=False)


@app.command()
def evaluate(
    workspace: Annotated[Path, typer.Argument(help="Workspace to evaluate.")],
    gt: Annotated[Path, typer.Option("--gt", help="Ground truth: the gt/ folder of `sfm-face synth` (cameras + surface), a COLMAP model folder, or a Middlebury *_par.txt.")],
    icp: Annotated[bool | None, typer.Option("--icp", help="Refine the camera-centre alignment by ICP on the surface.")] = None,
    geometry: Annotated[str | None, typer.Option(help="Geometry to score: auto (default: dense, else mesh, else sparse points), dense, mesh, sparse.")] = None,
    threshold: Annotated[float | None, typer.Option(help="Completeness threshold as a fraction of the GT bounding-box diagonal (default 0.006).")] = None,
) -> None:
    """Compare a reconstruction with ground truth: camera errors, accuracy and completeness."""
    from sfm_face.evaluate.run import EvaluateConfig
    from sfm_face.evaluate.run import run as evaluate_stage

    ws = Workspace(workspace)
    _setup_logging(_state["verbose"])
    cfg = _guard(lambda: _override(EvaluateConfig(), icp=icp, geometry=geometry, threshold_rel=threshold))
    figures = _guard(evaluate_stage, ws, gt, cfg)
    _print_evaluation(figures)


def _print_evaluation(figures: dict[str, Any]) -> None:
    cams = figures["cameras"]
    console.print(
        f"[bold]cameras[/] {cams['registered']}/{cams['total']} registered; after alignment rotation error "
        f"median {cams['rotation_median_deg']:.3f} deg (max {cams['rotation_max_deg']:.3f}), centre error "
        f"median {100 * cams['center_median_rel']:.2f}% of the scene radius (max {100 * cams['center_max_rel']:.2f}%); "
        f"relative rotations median {figures['relative_rotation_median_deg']:.3f} deg (max {figures['relative_rotation_max_deg']:.3f})",
        highlight=False,
    )
    if "masks" in figures:
        m = figures["masks"]
        console.print(f"[bold]subject masks[/] ({m['source']}) against the GT silhouettes: IoU median {m['iou_median']:.3f} (min {m['iou_min']:.3f})",
                      highlight=False)
    if "surface" in figures:
        s = figures["surface"]
        console.print(
            f"[bold]{figures['geometry']} geometry[/] {s['num_points']} points on the subject: accuracy (90%) {100 * s['accuracy_rel']:.3f}% of the "
            f"GT diagonal, completeness {100 * s['completeness']:.1f}% within {100 * s['threshold_rel']:.2f}% of the diagonal "
            f"(aligned by {figures.get('alignment', 'camera centres')})",
            highlight=False,
        )


def _print_sparse_summary(ws: Workspace, model: StageResult) -> None:
    m = model.figures
    mt = model.parts["matching"].figures if "matching" in model.parts else {}
    console.print(
        f"[bold green]sparse model[/] {_e(model.path)}: {m.get('registered_images', '?')}/{m.get('images', '?')} images registered, "
        f"{m.get('points', '?')} points, reprojection error {m.get('mean_reprojection_error_px', float('nan')):.2f} px; "
        f"{mt.get('pairs_verified', '?')}/{mt.get('pairs_tried', '?')} pairs verified",
        highlight=False,
    )
    if m.get("unregistered"):
        console.print(f"[yellow]warning:[/] {_e(m['unregistered'])}", highlight=False)
    console.print(f"figures: {_e(ws.report_path)}", highlight=False)


def _refine_cameras(ws: Workspace, cfg: SparseConfig, *, overwrite: bool, progress: RichProgress) -> StageResult:
    """The cameras refined from patch tracks on the subject (few views; sfm_face.dense.refine)."""
    from sfm_face.dense import DenseConfig
    from sfm_face.dense.refine import RefineConfig
    from sfm_face.dense.refine import run as refine

    return refine(ws, RefineConfig(), DenseConfig(), cfg.mapper, overwrite=overwrite, progress=progress)


def _took(result: StageResult) -> str:
    """``12.3 s``, or ``up to date, not rerun`` for a stage that was skipped."""
    if not result.ran:
        return "up to date, not rerun"
    return f"{result.seconds if result.seconds is not None else float('nan'):.1f} s"


def _print_times(results: Iterable[StageResult]) -> None:
    """One line: the seconds of the stages that ran (a stage's parts before it), and those that were up to date."""
    every = [run for r in results for run in r.runs()]
    timed = [r for r in every if r.seconds is not None and r.seconds >= 0.05]
    parts = [(r.stage, r.seconds or 0.0) for r in timed if r.ran]
    current = [r.stage for r in timed if not r.ran]
    total = sum(t for _, t in parts)
    ran = ", ".join(f"{k} {t:.1f} s" for k, t in parts) + f"; {total:.0f} s in all" if parts else "nothing to redo"
    console.print("[bold]time[/] " + ran + (f" (up to date, not rerun: {', '.join(current)})" if current else ""), highlight=False)


def _print_subject(result: StageResult) -> None:
    fig = result.figures
    if not fig:
        return
    if fig.get("method") == "all":
        why = f" ({fig['fallback']})" if fig.get("fallback") else ""
        console.print(f"[bold green]subject[/] none: everything the phones see is reconstructed{why}", highlight=False)
        return
    console.print(
        f"[bold green]subject[/] {fig.get('method')}: {fig.get('subject_points', '?')} of {fig.get('points', '?')} sparse points, "
        f"masks ({fig.get('masks_source')}) cover {100 * fig.get('coverage_mean', 0):.0f}% of the images; {_e(result.path)}",
        highlight=False,
    )


def _parse_offsets(text: str | None) -> tuple[float, ...]:
    if not text:
        return ()
    try:
        return tuple(float(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError:
        raise ConfigError(f"--offsets {text!r}: give comma-separated seconds, one per video, e.g. 0,0.42,-1.3") from None


@app.command("sync")
def sync_cmd(
    videos: Annotated[list[Path], typer.Argument(help="Phone videos, phone1..phoneN in this order (offsets are against the first).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Workspace folder (created); writes WS/sync.json.")],
    method: Annotated[str | None, typer.Option(help="auto (default: audio; the visual method where audio is missing or weak), audio, visual (a light switched on/off seen by the phones, else motion).")] = None,
    offsets: Annotated[str | None, typer.Option(help="Give the offsets by hand: comma-separated seconds, world = offset + local time, e.g. 0,0.42,-1.3.")] = None,
    max_offset: Annotated[float | None, typer.Option(help="Largest |offset| searched in seconds (default 0: any leaving --min-overlap of common time).")] = None,
    min_overlap: Annotated[float | None, typer.Option(help="Seconds of common time the clips must share (default 0.5).")] = None,
    cameras: Annotated[Path | None, typer.Option(help="Calibration of the static phones (a COLMAP sparse model folder or a cameras JSON file, docs/capture_sync.md): motion offsets are refined to the frame by silhouette coherence.")] = None,
    bootstrap: Annotated[bool | None, typer.Option("--bootstrap/--no-bootstrap", help="Without --cameras: calibrate the static phones from the videos (background SfM, else rig SfM at the motion offsets) and refine the motion offsets by silhouette coherence (opt-in, default off; docs/capture_sync.md).")] = None,
    epipolar: Annotated[bool | None, typer.Option("--epipolar/--no-epipolar", help="Without --cameras: time the static phones that audio and light switches leave to motion by the epipolar geometry of keypoint trajectories, all pairs' delays chosen together (default on; --no-epipolar: motion alone; docs/capture_sync.md).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo even if sync.json is current.")] = False,
) -> None:
    """Time offsets of hand-started phone videos from their audio (GCC-PHAT), a light switch or motion: WS/sync.json."""
    from sfm_face.capture import sync as sync_stage
    from sfm_face.capture.config import SyncConfig, SyncMethod


    def build() -> SyncConfig:
        try:
            m = None if method is None else SyncMethod(method)
        except ValueError:
            raise ConfigError(f"--method {method!r}: use auto, audio or visual") from None
        return _override(SyncConfig(), method=m, offsets_s=_parse_offsets(offsets) if offsets is not None else None,  # type: ignore[no-any-return]
                         max_offset_s=max_offset, min_overlap_s=min_overlap, cameras=str(cameras) if cameras is not None else None,
                         bootstrap=bootstrap, epipolar=epipolar)

    cfg = _guard(build)
    ws = _open(output)
    with RichProgress(console) as progress:
        path = _guard(sync_stage.run, videos, ws, cfg, overwrite=overwrite, progress=progress).path
    data = ws.read_json(path) or {}
    for name, p in data.get("phones", {}).items():
        c = p.get("confidence")
        console.print(f"{name}: offset {p['offset_s']:+.5f} s ({p['method']}, confidence {'-' if c is None else f'{c:.2f}'})  {_e(p['video'])}", highlight=False)
    for w in data.get("warnings", []):
        console.print(f"[yellow]warning:[/] {_e(w)}", highlight=False)
    console.print(f"[bold green]sync[/] {_e(path)}", highlight=False)


@app.command("keyframes")
def keyframes_cmd(
    videos: Annotated[list[Path], typer.Argument(help="Phone videos, in the same order as for `sfm-face sync`.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Workspace folder; writes WS/images/phoneK/frame_NNNN.png and WS/keyframes.json.")],
    num_keyframes: Annotated[int | None, typer.Option("--num-keyframes", "-n", help="Instants kept (K-means clusters; default 24); 0: every candidate instant.")] = None,
    every: Annotated[float | None, typer.Option("--every", help="Spacing of candidate instants in seconds (default 0: every frame of the slowest video).")] = None,
    analysis_size: Annotated[int | None, typer.Option(help="Longest side of the frames analysed (features, sharpness; default 320).")] = None,
    offsets: Annotated[str | None, typer.Option(help="Offsets by hand when WS/sync.json is missing (see `sfm-face sync --offsets`).")] = None,
    resample: Annotated[bool | None, typer.Option("--resample/--no-resample", help="Synthesize each phone's image at the exact instant from its two nearest frames (optical flow; default) instead of taking the nearest frame.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo even if the keyframes are current.")] = False,
) -> None:
    """Synchronised keyframes (one image per phone per instant) in COLMAP's rig layout; runs `sync` first if needed."""
    from sfm_face.capture import keyframes as kf_stage
    from sfm_face.capture.config import KeyframeConfig, SyncConfig

    cfg = _guard(lambda: _override(KeyframeConfig(), num_keyframes=num_keyframes, every_s=every, analysis_max_size=analysis_size, resample=resample))
    scfg = _guard(lambda: SyncConfig(offsets_s=_parse_offsets(offsets))) if offsets else None
    ws = _open(output)
    with RichProgress(console) as progress:
        done = _guard(kf_stage.run, videos, ws, cfg, sync_config=scfg, overwrite=overwrite, progress=progress)
    path, fig = done.path, done.figures
    console.print(
        f"[bold green]keyframes[/] {fig.get('keyframes', '?')} instants x {len(videos)} phones in {_e(ws.images_dir)} "
        f"(max residual {fig.get('max_residual_ms', float('nan')):.1f} ms); {_e(path)}",
        highlight=False,
    )


@app.command("masks")
def masks_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with keyframes (`sfm-face keyframes`); writes WS/masks/phoneK/frame_NNNN.png.png.")],
    mask_mode: Annotated[str, typer.Option(help="motion (static phones: the subject against the clip's median background), file (from --mask-folder) or none (remove the masks).")] = "motion",
    mask_folder: Annotated[Path | None, typer.Option(help="--mask-mode file: folder holding phoneK/frame_NNNN.png.png (COLMAP mask layout).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo even if the masks are current.")] = False,
) -> None:
    """Subject masks of the keyframes, used by features and densification (see docs/masks.md)."""
    from sfm_face.capture import masks as masks_stage

    cfg = _guard(_mask_config, mask_mode, mask_folder)
    ws = _open(workspace, create=False)
    with RichProgress(console) as progress:
        done = _guard(masks_stage.run, ws, cfg, overwrite=overwrite, progress=progress)
    path, fig = done.path, done.figures
    cover = ", ".join(f"{k} {100 * v['mean_coverage']:.0f}%" for k, v in fig.get("phones", {}).items())
    console.print(f"[bold green]masks[/] {fig.get('masks', 0)} masks in {_e(path)} (mean coverage {cover or '-'}; suspect {fig.get('suspect', 0)})", highlight=False)


def _mask_config(mode: str, folder: Path | None) -> MaskConfig:
    try:
        m = MaskMode(mode)
    except ValueError:
        raise ConfigError(f"--mask-mode {mode!r}: use none, motion or file") from None
    return MaskConfig(mode=m, folder=str(folder) if folder else None)


@app.command("stereo")
def stereo_cmd(
    left: Annotated[Path, typer.Argument(help="Left image (the cloud is in this camera's frame).")],
    right: Annotated[Path, typer.Argument(help="Right image.")],
    calib: Annotated[Path, typer.Option("--calib", help="Calibration: COLMAP model folder (images matched by name), or JSON/YAML with K1 dist1 K2 dist2 R t (docs/stereo.md).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Output folder: stereo_left.ply/.pcd (+ stereo_world.* with world poses), stereo_report.json.")],
    method: Annotated[str | None, typer.Option(help="Disparity: sgbm (semi-global; default) or ncc (area correlation + parabola + left-right check).")] = None,
    preset: Annotated[str | None, typer.Option(help="SGBM parameters: default (range from depths/features) or seed003 (a published ZED-camera set for soil at 0.5-1 m: block 3, disparities 16-192).")] = None,
    window: Annotated[int | None, typer.Option(help="Matching window side, odd px (NCC window, SGBM blockSize; default 7).")] = None,
    min_depth: Annotated[float | None, typer.Option(help="Nearest expected depth (calibration units); sets the largest disparity.")] = None,
    max_depth: Annotated[float | None, typer.Option(help="Farthest expected depth; sets the smallest disparity.")] = None,
    min_disparity: Annotated[float | None, typer.Option(help="Smallest disparity searched (px, rectified); overrides --max-depth.")] = None,
    max_disparity: Annotated[float | None, typer.Option(help="Largest disparity searched (px); overrides --min-depth.")] = None,
    ncc_min_score: Annotated[float | None, typer.Option(help="NCC: reject matches scoring below this (default 0.5).")] = None,
    roi: Annotated[Path | None, typer.Option(help="Mask image of the left view (non-zero = keep).")] = None,
    non_black: Annotated[bool, typer.Option("--non-black", help="Keep only non-black left pixels (object on a black background).")] = False,
) -> None:
    """A calibrated stereo pair to a coloured point cloud (PLY + PCD): rectify, SGBM or NCC disparity, back-project."""
    from sfm_face import stereo as stereo_stage

    _setup_logging(_state["verbose"])

    def build() -> stereo_stage.StereoConfig:
        try:
            m = None if method is None else stereo_stage.StereoMethod(method)
            p = None if preset is None else stereo_stage.SgbmPreset(preset)
        except ValueError:
            raise ConfigError(f"--method {method!r} / --preset {preset!r}: choose sgbm|ncc and default|seed003") from None
        return _override(stereo_stage.StereoConfig(), method=m, sgbm_preset=p, window=window, min_depth=min_depth,  # type: ignore[no-any-return]
                         max_depth=max_depth, min_disparity=min_disparity, max_disparity=max_disparity, ncc_min_score=ncc_min_score)

    cfg = _guard(build)
    rep = _guard(stereo_stage.run, left, right, calib, output, cfg, roi=roi, roi_non_black=non_black)
    console.print(
        f"[bold green]stereo[/] {rep['points']} points ({rep['method']}, window {rep['window']}, disparity "
        f"{rep['disparity_range_px'][0]:.0f}-{rep['disparity_range_px'][1]:.0f} px, {rep['seconds_matching']:.2f} s); "
        f"median depth {rep['depth_median']:.4g}; {_e(output)}",
        highlight=False,
    )


@app.command("calibrate")
def calibrate_cmd(
    photos: Annotated[list[Path], typer.Argument(help="Checkerboard photos; one camera per parent folder.")],
    board: Annotated[str, typer.Option(help="Inner corners COLSxROWS, e.g. 4x7.")],
    square: Annotated[float, typer.Option(help="Square side in the unit wanted (e.g. 0.06 for 60 mm in metres).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="JSON file of per-camera intrinsics (K, dist, rms_px).")],
) -> None:
    """Per-camera intrinsics from checkerboard photos (findChessboardCorners + cornerSubPix + calibrateCamera)."""
    from sfm_face import stereo as stereo_stage

    _setup_logging(_state["verbose"])
    b = _guard(stereo_stage.parse_board, board)
    cams = _guard(stereo_stage.calibrate_cameras, photos, board=b, square=square)
    _guard(stereo_stage.write_intrinsics_json, cams, output, board=b, square=square)
    for name, c in cams.items():
        console.print(
            f"[bold green]{name}[/]: f = {c.K[0, 0]:.1f}, {c.K[1, 1]:.1f} px, c = ({c.K[0, 2]:.1f}, {c.K[1, 2]:.1f}); "
            f"RMS reprojection {c.rms_px:.3f} px from {len(c.images_used)} photos ({len(c.images_rejected)} rejected)",
            highlight=False,
        )
    console.print(f"intrinsics: {_e(output)}", highlight=False)


@app.command("compare")
def compare_cmd(
    cloud: Annotated[Path, typer.Argument(help="Cloud or mesh to evaluate (.ply, .pcd).")],
    reference: Annotated[Path, typer.Argument(help="Reference cloud or mesh (.ply, .pcd).")],
    align: Annotated[str | None, typer.Option(help="none (default) | icp | cameras (similarity of camera centres, needs both camera options).")] = None,
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Folder for compare.json and profile.png.")] = None,
    threshold_rel: Annotated[float | None, typer.Option(help="Completeness threshold / reference diagonal (default 0.006).")] = None,
    grid: Annotated[int | None, typer.Option(help="Grid cells per side (default 200).")] = None,
    interpolation: Annotated[str | None, typer.Option(help="auto (default: best hold-out MAE per cloud) | nearest | linear | cubic.")] = None,
    cloud_cameras: Annotated[Path | None, typer.Option(help="Cameras of the cloud: COLMAP model folder or Middlebury *_par.txt.")] = None,
    reference_cameras: Annotated[Path | None, typer.Option(help="Cameras of the reference (same formats).")] = None,
) -> None:
    """Accuracy / completeness / Chamfer of a cloud against a reference, with a grid RMSE and a profile plot."""
    from sfm_face.evaluate import compare as cmp

    _setup_logging(_state["verbose"])

    def build() -> cmp.CompareConfig:
        try:
            a = None if align is None else cmp.AlignMode(align)
            i = None if interpolation is None else cmp.Interpolation(interpolation)
        except ValueError:
            raise ConfigError(f"--align {align!r} / --interpolation {interpolation!r}: choose none|icp|cameras and auto|nearest|linear|cubic") from None
        return _override(cmp.CompareConfig(), align=a, threshold_rel=threshold_rel, grid_size=grid, interpolation=i)  # type: ignore[no-any-return]

    cfg = _guard(build)
    rep = _guard(cmp.run, cloud, reference, cfg, output=output, cloud_cameras=cloud_cameras, reference_cameras=reference_cameras)
    s, g = rep.distances.scores, rep.grid
    console.print(
        f"[bold green]compare[/] accuracy {s.accuracy:.4g} ({100 * s.accuracy_rel:.2f}% of diagonal), completeness "
        f"{100 * s.completeness:.1f}% at {s.threshold:.4g}, Chamfer {s.chamfer:.4g}, RMSE {rep.distances.rmse:.4g}, "
        f"MAE {rep.distances.mae:.4g}; grid RMSE {g.rmse:.4g} ({g.method_cloud}/{g.method_reference}, {g.cells} cells)",
        highlight=False,
    )
    if output is not None:
        console.print(f"figures: {_e(output / 'compare.json')}, {_e(output / 'profile.png')}", highlight=False)


@app.command("scale")
def scale_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with a sparse model (sparse/0) from `sfm-face sparse` or `run`.")],
    spec: Annotated[str, typer.Argument(help="board:charuco,SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM[,DICT] (a printed ChArUco board 2+ phones see), "
                                        "distance:A,B,MM (between two phones' lenses: image names, stems or phone folders), known:MM "
                                        "(between the two points of --scale-points) or none (drop the scale); docs/scale.md.")],
    scale_points: ScalePointsOption = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo even if WS/scale.json is current.")] = False,
) -> None:
    """Millimetres per unit of the sparse model, WS/scale.json: from a printed ChArUco board, two phones or two points."""
    from sfm_face import scale as scale_stage

    cfg = _guard(_scale_config, spec, scale_points)
    ws = _open(workspace, create=False)
    with RichProgress(console) as progress:
        out = _guard(scale_stage.run, ws, cfg, overwrite=overwrite, progress=progress)
    _print_scale(out)
    if out is not None and "removed" not in out.figures:
        console.print("mesh/ and texture/ take it when they run next (`sfm-face mesh WS`, `sfm-face texture WS`; `sfm-face run` "
                      "redoes what is out of date)", highlight=False)


def _print_scale(result: StageResult | None) -> None:
    if result is None:
        return
    fig = result.figures
    if "removed" in fig:
        console.print(f"[bold green]scale[/] {'removed' if fig['removed'] else 'none was given'}: the model is unscaled", highlight=False)
        return
    views = f": {fig['views']} views, {fig['corners']} corners, reprojection {fig['reprojection_px_median']:.2f} px median" if "views" in fig else ""
    console.print(
        f"[bold green]scale[/] {fig.get('mm_per_unit', float('nan')):.6g} mm per unit (+- {100 * fig.get('uncertainty_rel', float('nan')):.2f}%) "
        f"from {_e(fig.get('source', '?'))}{views}; {_e(result.path)}, {_took(result)}",
        highlight=False,
    )


@app.command("fit")
def fit_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with a mesh (`sfm-face mesh`).")],
    template: Annotated[str, typer.Option(help="Template mesh T.obj / T.ply with its landmarks (T.landmarks.json or landmarks.json "
                                               "beside it), or 'sample': the procedural cow's head, 1680 triangles, 11 landmarks.")] = "sample",
    landmarks: Annotated[Path | None, typer.Option(help='JSON of the scan\'s landmarks: name -> [x, y, z] in the mesh\'s frame, or '
                                                        '{"image.png": \\[u, v], ...} in 2+ registered images; default: found automatically.')] = None,
    iterations: Annotated[int | None, typer.Option(help="Most refinement steps (default 40; it stops earlier when the energy settles).")] = None,
    template_landmarks: Annotated[Path | None, typer.Option(help="JSON of the template's landmarks, name -> vertex index "
                                                                 "(default: beside the template).")] = None,
    auto_landmarks: Annotated[bool, typer.Option("--auto-landmarks", help="With --landmarks: find the template's other landmarks "
                                                                           "automatically too (the file's points win).")] = False,
    texture: Annotated[bool, typer.Option("--texture/--no-texture", help="Texture the fitted mesh from the registered images.")] = True,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo even if WS/fit is current.")] = False,
    frames: Annotated[bool, typer.Option("--frames", help="Rig-mode videos: a dense cloud per synchronized instant (its phones, the rig's "
                                                          "poses) and the fit tracked through them -> WS/fit/frames/frame_NNNN.obj "
                                                          "(one topology) and WS/fit/animation.glb (docs/fit.md).")] = False,
) -> None:
    """Fit a template (one topology for every animal) to the mesh: landmarks, RBF morph, E_dis + E_spring, texture -> WS/fit (seed 001)."""
    from sfm_face import fit as fit_stage
    from sfm_face.fit import frames as frames_stage

    def build() -> Any:
        refine = fit_stage.NonrigidConfig() if iterations is None else fit_stage.NonrigidConfig(iterations=iterations)
        return fit_stage.FitConfig(template=template, template_landmarks=None if template_landmarks is None else str(template_landmarks),
                                   landmarks=None if landmarks is None else str(landmarks), auto_landmarks=auto_landmarks,
                                   refine=refine, texture=fit_stage.FitConfig().texture if texture else None)

    cfg = _guard(build)
    ws = _open(workspace, create=False)
    frames_cfg = frames_stage.FramesConfig()
    if frames:
        _guard(frames_stage.check_rig, ws, frames_cfg)  # a workspace that is not rig mode: refused before anything is written
    with RichProgress(console) as progress:
        out = _guard(fit_stage.run, ws, cfg, overwrite=overwrite, progress=progress)
        tracked = _guard(frames_stage.run, ws, frames_cfg, overwrite=overwrite, progress=progress) if frames else None
    fig = out.figures
    src = ", ".join(f"{v} {k}" for k, v in fig.get("landmark_sources", {}).items() if v)
    console.print(f"[bold green]fit[/] {_e(out.path)}: {fig.get('vertices')} vertices, {fig.get('faces')} faces, {fig.get('landmarks')} "
                  f"landmarks ({src}); {fig.get('iterations')} steps; distance to the mesh p90 {fig.get('distance_p90', float('nan')):.4g} "
                  f"{fig.get('units')} ({100 * fig.get('distance_p90_rel', float('nan')):.3f}% of its diagonal), landmark residual max "
                  f"{fig.get('landmark_residual_max', float('nan')):.4g}; {_took(out)}", highlight=False)
    console.print(f"figures: {_e(ws.fit_json_path)}", highlight=False)
    if tracked is not None:
        clouds, anim = tracked
        per = clouds.figures.get("seconds_per_instant")
        console.print(f"[bold green]frames[/] {_e(ws.fit_frames_dir)}: {anim.figures.get('frames')} instants, one topology; "
                      f"{_e(anim.path)}; clouds {_e(ws.instant_clouds_dir)} ({clouds.figures.get('clouds')}"
                      f"{f', {per:.1f} s per instant' if isinstance(per, int | float) else ''}); {_took(anim)}", highlight=False)


@app.command("measure")
def measure_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with a mesh (`sfm-face mesh`) or a textured model (`sfm-face texture`); only read.")],
    mesh: Annotated[Path | None, typer.Option(help="Mesh to measure (.ply, .obj) in the workspace's model frame (default: WS/texture/model.ply, else "
                                                   "the last `sfm-face mesh` output).")] = None,
    landmarks: Annotated[Path | None, typer.Option(help='JSON of named points in the mesh\'s frame and unit, {"muzzle": \\[x, y, z], ...} (or '
                                                        '{"points": {...}, "pairs": [["a", "b"], ...]}): prints their distances.')] = None,
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Also write the figures to this JSON file.")] = None,
) -> None:
    """The model's bounding box (mm), surface area (cm^2), volume when watertight, and distances between landmarks."""
    from sfm_face import measure

    ws = _open(workspace, create=False, lock=False)
    cfg = measure.MeasureConfig(mesh=None if mesh is None else str(mesh), landmarks=None if landmarks is None else str(landmarks))
    fig = _guard(measure.run, ws, cfg)
    u, au, vu = fig["unit"], fig["area_unit"], fig["volume_unit"]
    sc = fig["scale"]
    how = (f"{sc['mm_per_unit']:.6g} mm per unit of sparse/0 (+- {100 * (sc['uncertainty_rel'] or 0):.2f}%) from {_e(sc['source'])}"
           if sc["mm_per_unit"] is not None else "unscaled")
    frame_words = "model frame: x right, y up, z towards the phones" if fig["frame"] == "model" else "sparse/0's frame: axes not upright"
    console.print(f"[bold]mesh[/] {_e(fig['mesh'])} ({frame_words}; {how})", highlight=False)
    sx, sy, sz = fig["box_size"]
    console.print(f"[bold green]box[/] {sx:.1f} x {sy:.1f} x {sz:.1f} {u} (x, y, z)", highlight=False)
    console.print(f"[bold green]area[/] {fig['area']:.2f} {au}", highlight=False)
    if fig["volume"] is not None:
        console.print(f"[bold green]volume[/] {fig['volume']:.2f} {vu} (watertight)", highlight=False)
    else:
        console.print(f"[bold]volume[/] none: not watertight ({fig['boundary_edges']} boundary, {fig['non_manifold_edges']} non-manifold, "
                      f"{fig['misoriented_edges']} misoriented edges)", highlight=False)
    cov = fig.get("coverage")
    if cov is not None:
        cs = cov["seen_box_size"]
        console.print(f"[bold]seen[/] by {cov['min_views']}+ of the {cov['images']} images: {100 * cov['seen_area_share']:.1f}% of the area, "
                      f"box {cs[0]:.1f} x {cs[1]:.1f} x {cs[2]:.1f} {u}; axes not seen to their ends: "
                      f"{', '.join(cov['unsupported_axes']) or 'none'}", highlight=False)
    for d in fig.get("landmarks", []):
        console.print(f"{_e(d['a'])} - {_e(d['b'])}: {d['distance']:.2f} {u}", highlight=False)
    for w in fig["warnings"]:
        console.print(f"[yellow]warning:[/] {_e(w)}", highlight=False)
    if output is not None:
        _guard(Workspace.write_json, output, fig)
        console.print(f"figures: {_e(output)}", highlight=False)


@app.command("dense")
def dense_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with a sparse model (sparse/0) from `sfm-face sparse`.")],
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo the stage even if dense/points.ply is current.")] = False,
    config_file: Annotated[Path | None, typer.Option("--config", help="JSON object of DenseConfig options (see docs/dense.md); CLI options override it.")] = None,
    level: Annotated[int | None, typer.Option(help="Pyramid level of the patches: 0 full size, 1 half (PMVS2's default, faster); default: 0 up to 4 MP of registered pixels (inside the masks where there are masks), else 1.")] = None,
    min_images: Annotated[int | None, typer.Option(help="Images a patch needs, reference included (default 3, PMVS2).")] = None,
    two_view: Annotated[bool | None, typer.Option("--two-view/--no-two-view", help="Accept 2-image patches with a stricter NCC (default: when <= 4 images).")] = None,
    rounds: Annotated[int | None, typer.Option(help="Expand + filter rounds (default 3).")] = None,
    subject: SubjectOption = "auto",
) -> None:
    """Sparse model to an oriented, coloured point cloud dense/points.ply (PMVS-style patches, Furukawa & Ponce 2010), on the subject only."""
    from sfm_face import dense as dense_stage
    from sfm_face import subject as subject_stage


    def build() -> dense_stage.DenseConfig:
        data = _load_config_file(config_file)
        base = config_from_dict(dense_stage.DenseConfig, data, where=str(config_file or "config")) if data else dense_stage.DenseConfig()
        return _override(base, level=level, min_images=min_images, two_view=two_view, rounds=rounds)  # type: ignore[no-any-return]

    cfg = _guard(build)
    subject_cfg = _guard(subject_stage.parse_subject, subject)
    ws = _open(workspace, create=False)
    with RichProgress(console) as progress:
        # --overwrite redoes the dense stage only: the subject reruns when it is out of date (run on the refined
        # model, it would give other masks, and the refinement made from the first ones would be stale)
        found = _guard(subject_stage.run, ws, subject_cfg, overwrite=False, progress=progress)
        out = _guard(dense_stage.run, ws, cfg, overwrite=overwrite, progress=progress)
    _print_subject(found)
    fig = out.figures
    console.print(
        f"[bold green]dense cloud[/] {_e(out.path)}: {fig.get('points', '?')} points from {fig.get('images', '?')} images, "
        f"mean NCC {fig.get('mean_confidence', float('nan')):.2f}, {_took(out)}",
        highlight=False,
    )


@app.command("mesh")
def mesh_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with dense/points.ply (preferred) or a sparse model sparse/0.")],
    octree_depth: Annotated[int | None, typer.Option("--octree-depth", "-d", help="Poisson octree depth 1..16 (default 10; about 5 gives the outline, 7 the shape, 10-12 the detail).")] = None,
    backend: Annotated[str | None, typer.Option(help="Poisson implementation: open3d (default) or pymeshlab.")] = None,
    source: Annotated[str | None, typer.Option(help="Cloud to mesh: auto (dense when present, else sparse), dense, sparse.")] = None,
    target_faces: Annotated[int | None, typer.Option(help="Simplify to this many triangles (quadric edge collapse, boundaries kept); default 0 = no simplification.")] = None,
    density_quantile: Annotated[float | None, typer.Option(help="Trim vertices below this quantile of Poisson density (default 0.07; the surface no view sees: 0.15).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo the stage even if the mesh is current.")] = False,
) -> None:
    """Oriented cloud to a trimmed screened-Poisson mesh WS/mesh/poisson_d{D}.ply (Kazhdan & Hoppe 2013), in the model frame
    (+Y up, +Z towards the phones, the subject at the origin; mm with WS/scale.json), recorded in WS/orientation.json."""
    from sfm_face import surface


    def build() -> surface.MeshConfig:
        choices = {"backend": (backend, surface.PoissonBackend), "source": (source, surface.CloudSource)}
        vals: dict[str, Any] = {}
        for name, (value, enum_type) in choices.items():
            if value is None:
                continue
            try:
                vals[name] = enum_type(value)
            except ValueError:
                raise ConfigError(f"--{name} {value!r}: choose one of {', '.join(m.value for m in enum_type)}") from None
        return _override(surface.MeshConfig(), octree_depth=octree_depth, target_faces=target_faces, density_quantile=density_quantile,  # type: ignore[no-any-return]
                         **vals)

    cfg = _guard(build)
    ws = _open(workspace, create=False)
    with RichProgress(console) as progress:
        out = _guard(surface.run, ws, cfg, overwrite=overwrite, progress=progress)
    fig = out.figures
    console.print(
        f"[bold green]mesh[/] {_e(out.path)}: {fig.get('triangles', '?')} triangles from {fig.get('points_in_subject_box', '?')} "
        f"{fig.get('source', '?')} points, {_took(out)}",
        highlight=False,
    )


@app.command("texture")
def texture_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with a mesh (from `sfm-face mesh`) and its sparse model.")],
    mesh: Annotated[Path | None, typer.Option(help="Mesh to texture (default: the last `sfm-face mesh` output).")] = None,
    texture_size: Annotated[int | None, typer.Option(help="Atlas side in texels (default 2048).")] = None,
    mode: Annotated[str | None, typer.Option(help="blend (weighted mean of the views on the charts: smoother, the closest to every photo; default), chart (one view per chart, colours levelled and blended at the seams: sharp) or best (the best view per face, levelled).")] = None,
    seam_cost: Annotated[float | None, typer.Option(help="Cost of a seam against view quality in the choice of each face's view (default 1; 0: the best view per face, more charts).")] = None,
    balance_exposure: Annotated[bool | None, typer.Option("--balance-exposure/--no-balance-exposure", help="Per-image gains from overlapping faces (default on).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo the stage even if the texture is current.")] = False,
) -> None:
    """Mesh + registered images to WS/texture/model.obj/.mtl/.png, model.glb (binary glTF) and model.ply (vertex colours), in the model frame."""
    from sfm_face import texture


    def build() -> texture.TextureConfig:
        try:
            blend = None if mode is None else texture.BlendMode(mode)
        except ValueError:
            raise ConfigError(f"--mode {mode!r}: choose one of {', '.join(texture.BlendMode)}") from None
        return _override(texture.TextureConfig(), mesh=str(mesh) if mesh else None, texture_size=texture_size, mode=blend,  # type: ignore[no-any-return]
                         seam_cost=seam_cost, balance_exposure=balance_exposure)

    cfg = _guard(build)
    ws = _open(workspace, create=False)
    with RichProgress(console) as progress:
        out = _guard(texture.run, ws, cfg, overwrite=overwrite, progress=progress)
    fig = out.figures
    console.print(
        f"[bold green]texture[/] {_e(out.path)}: {fig.get('faces_seen', '?')}/{fig.get('faces', '?')} faces seen by "
        f"{fig.get('views', '?')} views, {fig.get('charts', '?')} charts, atlas {100 * fig.get('atlas_fill', 0):.0f}% used, "
        f"re-rendered PSNR {fig.get('psnr_mean_db', float('nan')):.1f} dB"
        + (f"; the model covers {100 * fig['coverage_min']:.0f}% or more of each view's subject" if isinstance(fig.get("coverage_min"), float) else "")
        + f", {_took(out)}",
        highlight=False,
    )


@app.command("report")
def report_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace to report on (any stages run so far; the others say 'not run').")],
    output: Annotated[Path | None, typer.Option("--output", "-o", help="HTML file to write (default WS/report.html).")] = None,
    render_size: Annotated[int, typer.Option(help="Side in pixels of each cloud / mesh render.")] = 420,
) -> None:
    """Write WS/report.html: one self-contained page (images embedded) with plots and renders of every stage."""
    from sfm_face.report import write_report

    ws = _open(workspace, create=False, lock=False)
    if render_size < 64:
        _fail(ConfigError(f"--render-size {render_size}: give at least 64 pixels"), 3)
    with console.status("writing the report"):
        out = _guard(write_report, ws, output=output, render_size=render_size)
    console.print(f"[bold green]report[/] {_e(out)} (open it in a browser; it needs no network)", highlight=False)


@app.command("export")
def export_cmd(
    workspace: Annotated[Path, typer.Argument(help="Workspace with a sparse model (sparse/0) from `sfm-face sparse`; only read, never written.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder to write (created whole; refused when not empty, unless --overwrite).")],
    fmt: Annotated[str, typer.Option("--format", "-f", help="colmap-pinhole (images/ + sparse/0 with PINHOLE cameras + masks/), gsplat (the same, masks as the "
                                     "images' alpha: gaussian-splatting `train.py -s OUT`) or nerfstudio (images/ + transforms.json: `ns-train ... --data OUT`); docs/export.md.")] = "colmap-pinhole",
    masks: Annotated[bool | None, typer.Option("--masks/--no-masks", help="Carry WS/masks over, warped like the images (default, when the workspace has masks).")] = None,
    max_image_size: Annotated[int | None, typer.Option(help="Longest side of the exported images (cameras scaled alike); default 0 = the undistorted size.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace OUT when it is not empty.")] = False,
) -> None:
    """Copy the model for gaussian-splatting or nerfstudio: undistorted PINHOLE images with flat unique names."""
    from sfm_face import export

    _setup_logging(_state["verbose"])  # not into WS/logs: the export writes nothing inside the workspace
    cfg = _guard(lambda: _override(export.ExportConfig(format=export.parse_format(fmt)), masks=masks, max_image_size=max_image_size))
    with console.status("exporting"):
        out = _guard(export.run, Workspace(workspace), cfg, output, overwrite=overwrite)
    fig = export.summary(out)
    masks_note = f", {fig.get('masks')} masks ({fig.get('masks_as')})" if fig.get("masks") else ""
    console.print(
        f"[bold green]export[/] {_e(out)} ({fig.get('format', '?')}): {fig.get('images', '?')} images "
        f"({', '.join(fig.get('cameras', []))}){masks_note}, {fig.get('points', '?')} points, reprojection median "
        f"{fig.get('reprojection_px_median') or 0:.3f} px; names in names.json (docs/export.md)",
        highlight=False,
    )


@app.command("batch")
def batch_cmd(
    captures: Annotated[Path, typer.Argument(help="Folder with one subfolder per animal (its videos, or its photos), or a CSV id,path[,options...] whose "
                                             "option columns are options of `run` (docs/batch.md).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Batch folder: OUT/<id>/ (a workspace per capture), OUT/batch.csv, OUT/index.html.")],
    scheduler: Annotated[str | None, typer.Option(help="Address of a running Dask scheduler (tcp://host:8786) whose workers share OUT and offer the "
                                                  "resource capture=1; default: a LocalCluster on this machine.")] = None,
    workers: Annotated[int | None, typer.Option(help="LocalCluster worker processes, one capture each (default: what the cores and memory allow).")] = None,
    retries: Annotated[int | None, typer.Option(help="A capture whose worker died runs again up to this many times, resuming its workspace (default 2).")] = None,
    config_file: Annotated[Path | None, typer.Option("--config", help="JSON object of PipelineConfig sections for every capture, e.g. "
                                                     "'{\"mesh\": {\"octree_depth\": 8}}'; a CSV's options override it.")] = None,
    until: Annotated[str | None, typer.Option(help="Last stage of every capture: sparse, dense, mesh or texture (a CSV's until column overrides it).")] = None,
    render_size: Annotated[int | None, typer.Option(help="Side in pixels of each render of the captures' report.html (default 420, as `run`).")] = None,
) -> None:
    """Many captures as one batch on Dask: each into OUT/<id> as `run` makes it, resumable, failures kept to their capture."""
    from sfm_face import batch

    _setup_logging(_state["verbose"])

    def build() -> tuple[list[batch.Capture], batch.BatchConfig]:
        from sfm_face.pipeline import Stage

        data = batch.read_config_file(config_file) if config_file is not None else {}
        if until is not None:
            if until not in {s.value for s in Stage}:
                raise ConfigError(f"--until {until!r}: choose sparse, dense, mesh or texture")
            data["until"] = until
        cfg = _override(batch.BatchConfig(config=data), scheduler=scheduler, workers=workers, retries=retries, report_render_size=render_size)
        return batch.read_captures(captures, skip=output), cfg

    caps, cfg = _guard(build)

    def show(row: dict[str, Any]) -> None:
        if row["status"] == "done":
            again = f", {row['stages_run']} stages run" if row.get("stages_run") else ", every stage current"
            console.print(f"[green]done[/] {_e(row['id'])} ({row.get('seconds') or 0:.1f} s{again})", highlight=False)
        else:
            console.print(f"[red]failed[/] {_e(row['id'])}: {_e(row.get('error', ''))}", highlight=False, soft_wrap=True)

    with RichProgress(console) as progress:
        result = _guard(batch.run, caps, output, cfg, progress=progress, on_result=show)
    failed = result.failed
    colour = "bold red" if failed else "bold green"
    console.print(
        f"[{colour}]batch[/] {_e(result.out)}: {len(result.done)} done, {len(failed)} failed of {len(result.rows)} in {result.seconds:.1f} s "
        f"on {result.workers} workers; table {_e(result.out / 'batch.csv')}, index {_e(result.out / 'index.html')}",
        highlight=False,
    )
    if failed:
        raise typer.Exit(1)


#: click's usage error and its base (typer >= 0.2x vendors click; reached through typer's public BadParameter either way).
_USAGE_ERROR: type[Any] = typer.BadParameter.__mro__[1]
_CLICK_ERROR: type[Any] = typer.BadParameter.__mro__[2]


def _terminated(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # SIGTERM ends a run like Ctrl-C: one line, the finished stages kept


def main() -> None:
    """Console-script entry point."""
    import cv2  # noqa: F401  (before pycolmap: docs/troubleshooting.md)
    import pycolmap  # noqa: F401  (its glog installs a SIGTERM handler that prints a native stack: ours replaces it)

    signal.signal(signal.SIGTERM, _terminated)
    try:
        code = app(standalone_mode=False)
    except typer.Abort:
        console.print("[yellow]interrupted[/]: finished stages are kept; run the same command again to resume")
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except _USAGE_ERROR as exc:  # a bad or missing option: one line, exit 3 (docs/troubleshooting.md)
        if type(exc).__name__ == "NoArgsIsHelpError" or exc.ctx is None:
            if exc.ctx is not None:
                console.print(exc.ctx.get_help(), highlight=False)
            sys.exit(0 if type(exc).__name__ == "NoArgsIsHelpError" else ConfigError.exit_code)
        console.print(f"[bold red]error:[/] {_e(exc.format_message())} (see `{exc.ctx.command_path} --help`)", highlight=False, soft_wrap=True)
        sys.exit(ConfigError.exit_code)
    except _CLICK_ERROR as exc:
        console.print(f"[bold red]error:[/] {_e(exc.format_message())}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except SfmFaceError as exc:  # pragma: no cover - raised outside _guard
        console.print(f"[bold red]error:[/] {_e(exc)}")
        sys.exit(exc.exit_code)
    sys.exit(code if isinstance(code, int) else 0)


# Re-exported so `docs/cli.md` generation and tests can list the configs the CLI builds.
CONFIGS = (FeatureConfig, MatchConfig, VerifyConfig, MapperConfig)
