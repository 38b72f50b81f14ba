"""The `sfm-face` command line (typer). An adapter only: it builds configs and calls stage functions.

Errors from the library (:mod:`sfm_face.errors`) become one red line and a non-zero exit code;
no traceback unless ``--verbose``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.logging import RichHandler

from sfm_face import __version__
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
from sfm_face.errors import ConfigError, InputError, SfmFaceError
from sfm_face.progress import RichProgress
from sfm_face.workspace import Workspace

app = typer.Typer(
    name="sfm-face",
    help="A few phone videos or photos of a face (animal or person) to a textured 3D mesh, on a laptop CPU.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
console = Console(stderr=True)
logger = logging.getLogger("sfm_face")

_state: dict[str, bool] = {"verbose": False}


def _setup_logging(verbose: bool, workspace: Workspace | None = None) -> None:
    root = logging.getLogger("sfm_face")
    root.handlers.clear()
    root.setLevel(logging.DEBUG)
    handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    handler.setLevel(logging.DEBUG if verbose else logging.WARNING)
    root.addHandler(handler)
    if workspace is not None and workspace.root.is_dir():
        workspace.logs_dir.mkdir(exist_ok=True)
        fh = logging.FileHandler(workspace.logs_dir / "sfm-face.log", encoding="utf-8")
        fh.setLevel(logging.DEBUG)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(fh)


def _fail(exc: BaseException, code: int) -> None:
    if _state["verbose"]:
        console.print_exception()
    console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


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


def _override(cfg: Any, **values: Any) -> Any:
    changes = {k: v for k, v in values.items() if v is not None}
    return dataclasses.replace(cfg, **changes) if changes else cfg


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Show every step's log and full tracebacks.")] = False,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.")] = False,
) -> None:
    """sfm-face: phone videos or photos of a face to a textured 3D mesh."""
    _state["verbose"] = verbose
    if version:
        typer.echo(__version__)
        raise typer.Exit()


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
    pair_mode: Annotated[PairMode | None, typer.Option(help="Pairs to match: auto (exhaustive up to 80 images, else retrieval), exhaustive, sequential, retrieval.")] = None,
    camera_mode: Annotated[CameraMode | None, typer.Option(help="Shared intrinsics: auto (one camera per phone model and size), single, per-image.")] = None,
    camera_params: Annotated[str | None, typer.Option(help="Force intrinsics in COLMAP order of the camera model, e.g. 'f,cx,cy,k' for SIMPLE_RADIAL.")] = None,
    init_min_inliers: Annotated[int | None, typer.Option(help="Inliers the first image pair needs (default 50; COLMAP 100).")] = None,
    init_min_tri_angle: Annotated[float | None, typer.Option(help="Triangulation angle in degrees the first pair needs (default 8; COLMAP 16).")] = None,
    threads: Annotated[int | None, typer.Option(help="Matching threads (default 2).")] = None,
) -> None:
    """Photos to a COLMAP sparse model: features, matching, AC-RANSAC verification, pycolmap mapping."""
    ws = Workspace(output)
    _guard(ws.create)
    _setup_logging(_state["verbose"], ws)

    def build() -> SparseConfig:
        data = _load_config_file(config_file)
        base = config_from_dict(SparseConfig, data, where=str(config_file or "config")) if data else SparseConfig()
        return SparseConfig(
            features=_override(base.features, max_image_size=max_image_size, max_sift_features=max_sift, max_orb_features=max_orb, orb=(None if max_orb is None else max_orb > 0)),
            matching=_override(base.matching, pair_mode=pair_mode, num_threads=threads),
            verify=base.verify,
            mapper=_override(base.mapper, camera_mode=camera_mode, camera_params=camera_params, init_min_num_inliers=init_min_inliers, init_min_tri_angle=init_min_tri_angle),
        )

    cfg = _guard(build)
    from sfm_face import sparse as sparse_stage

    with RichProgress(console) as progress:
        model = _guard(sparse_stage.run, images, ws, cfg, overwrite=overwrite, progress=progress, masks_folder=masks)
    _print_sparse_summary(ws, model)


def _print_sparse_summary(ws: Workspace, model: Path) -> None:
    report = ws.read_report().get("stages", {})
    m = report.get("mapping", {})
    mt = report.get("matching", {})
    console.print(
        f"[bold green]sparse model[/] {model}: {m.get('registered_images', '?')}/{m.get('images', '?')} images registered, "
        f"{m.get('points', '?')} points, reprojection error {m.get('mean_reprojection_error_px', float('nan')):.2f} px; "
        f"{mt.get('pairs_verified', '?')}/{mt.get('pairs_tried', '?')} pairs verified",
        highlight=False,
    )
    if m.get("unregistered"):
        console.print(f"[yellow]warning:[/] {m['unregistered']}", highlight=False)
    console.print(f"figures: {ws.report_path}", highlight=False)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except (InputError, ConfigError) as exc:  # pragma: no cover - raised outside _guard
        console.print(f"[bold red]error:[/] {exc}")
        sys.exit(exc.exit_code)


# Re-exported so `docs/cli.md` generation and tests can list the configs the CLI builds.
CONFIGS = (FeatureConfig, MatchConfig, VerifyConfig, MapperConfig)
