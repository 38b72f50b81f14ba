"""`sfm-face run`: the whole pipeline, from phone videos or a photo folder to the textured mesh.

Stages, each resumable (skipped when current) and each with its own progress bars:

- videos: ``sync`` (WS/sync.json) -> ``keyframes`` (WS/images/phoneK/frame_NNNN.png)
- photos: the folder is linked into WS/images
- then ``sparse`` (features, matching, mapping) -> ``dense`` -> ``mesh`` -> ``texture``.

``until`` stops after a named stage. The summary of what was made and where is returned.
"""

from __future__ import annotations

import enum
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sfm_face.capture.config import KeyframeConfig, SyncConfig
from sfm_face.config import SparseConfig
from sfm_face.dense.config import DenseConfig
from sfm_face.errors import ConfigError, InputError
from sfm_face.progress import Progress
from sfm_face.surface.config import MeshConfig
from sfm_face.texture.config import TextureConfig
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)

#: Suffixes read as videos (lower case).
VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm", ".3gp"})


class VideoMode(enum.StrEnum):
    """What the sparse stage reconstructs from synchronized video keyframes."""

    # The phones at one instant (seed 002): the subject moves between instants, so images of
    # different instants do not show one rigid scene. The instant whose sharpest-to-blurriest
    # phone is sharpest is used. (Rig mode, all instants relative to the subject, is issue 5.)
    SINGLE_INSTANT = "single-instant"
    ALL = "all"  # every keyframe of every phone as one scene (only for a static subject)


class Stage(enum.StrEnum):
    """Pipeline stages in order (for ``until``)."""

    SPARSE = "sparse"
    DENSE = "dense"
    MESH = "mesh"
    TEXTURE = "texture"


_ORDER = [Stage.SPARSE, Stage.DENSE, Stage.MESH, Stage.TEXTURE]


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """The configs of every stage `sfm-face run` chains."""

    sync: SyncConfig = field(default_factory=SyncConfig)  # videos only: time offsets
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)  # videos only: synchronized instants
    sparse: SparseConfig = field(default_factory=SparseConfig)  # features, matching, mapping
    dense: DenseConfig = field(default_factory=DenseConfig)  # PMVS-style patches
    mesh: MeshConfig = field(default_factory=MeshConfig)  # screened Poisson
    texture: TextureConfig = field(default_factory=TextureConfig)  # texture atlas
    until: Stage = Stage.TEXTURE  # last stage to run
    video_mode: VideoMode = VideoMode.SINGLE_INSTANT  # videos: which keyframes the sparse stage uses


def classify_inputs(inputs: list[Path]) -> tuple[str, list[Path]]:
    """("videos", files) for video files, ("photos", [folder]) for one folder of photos.

    Raises:
        InputError: missing paths, a mix of videos and folders, or other files.
    """
    if not inputs:
        raise InputError("no input given; pass phone videos (VIDEO...) or one folder of photos")
    for p in inputs:
        if not p.exists():
            raise InputError(f"{p}: no such file or folder; pass phone videos or one folder of photos")
    if len(inputs) == 1 and inputs[0].is_dir():
        return "photos", inputs
    if all(p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES for p in inputs):
        if len(inputs) < 2:
            raise InputError(f"{inputs[0]}: one video only; film the subject with 2 or more phones (3-4 recommended)")
        return "videos", inputs
    odd = next(p for p in inputs if not (p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES))
    raise InputError(
        f"{odd}: neither a video ({', '.join(sorted(VIDEO_SUFFIXES))}) nor a single photo folder; "
        "pass either the phones' videos or one folder of photos"
    )


def best_instant_images(workspace: Workspace) -> list[str]:
    """Image names (``phoneK/frame_NNNN.png``) of the instant whose blurriest phone is sharpest."""
    data = workspace.read_json(workspace.root / "keyframes.json")
    if not data or not data.get("keyframes"):
        raise InputError(f"{workspace.root / 'keyframes.json'}: no keyframes; run `sfm-face keyframes VIDEO... -o {workspace.root}`")

    def score(kf: dict[str, Any]) -> float:
        return min(float(p.get("sharpness", 0.0)) for p in kf["phones"].values())

    best = max(data["keyframes"], key=score)
    names = [f"{phone}/{best['name']}" for phone in sorted(best["phones"])]
    logger.info("videos: reconstructing instant %.3f s (%s)", best.get("instant_s", float("nan")), best["name"])
    return names


def run_after_sparse(workspace: Workspace, config: PipelineConfig, *, overwrite: bool = False, progress: Progress | None = None) -> dict[str, Path]:
    """Dense, mesh and texture on a workspace whose sparse model exists (as far as ``until``)."""
    from sfm_face import dense
    from sfm_face.surface import stage as surface_stage
    from sfm_face.texture import stage as texture_stage

    out: dict[str, Path] = {}
    stop = _ORDER.index(config.until)
    if stop >= _ORDER.index(Stage.DENSE):
        out["dense"] = dense.run(workspace, config.dense, overwrite=overwrite, progress=progress)
    if stop >= _ORDER.index(Stage.MESH):
        out["mesh"] = surface_stage.run(workspace, config.mesh, overwrite=overwrite, progress=progress)
    if stop >= _ORDER.index(Stage.TEXTURE):
        out["texture"] = texture_stage.run(workspace, config.texture, overwrite=overwrite, progress=progress)
    return out


def run(
    inputs: list[str | os.PathLike[str]],
    workspace: Workspace,
    config: PipelineConfig,
    *,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> dict[str, Path]:
    """Videos or photos to every output; returns {stage: output path}."""
    from sfm_face import sparse
    from sfm_face.capture import keyframes, sync

    progress = progress or Progress()
    if config.until not in _ORDER:
        raise ConfigError(f"--until {config.until!r}: choose one of {', '.join(s.value for s in _ORDER)}")
    paths = [Path(p).expanduser() for p in inputs]
    kind, files = classify_inputs(paths)
    workspace.create()
    out: dict[str, Path] = {}
    if kind == "videos":
        out["sync"] = sync.run(files, workspace, config.sync, overwrite=overwrite, progress=progress)
        out["keyframes"] = keyframes.run(files, workspace, config.keyframes, sync_config=config.sync, overwrite=overwrite, progress=progress)
        images: Path = workspace.images_dir
        if config.video_mode is VideoMode.SINGLE_INSTANT:
            workspace.write_image_list(best_instant_images(workspace))
        else:
            workspace.clear_image_list()
    else:
        images = files[0]
    out["sparse"] = sparse.run(images, workspace, config.sparse, overwrite=overwrite, progress=progress)
    out.update(run_after_sparse(workspace, config, overwrite=overwrite, progress=progress))
    return out


def summary(workspace: Workspace, outputs: dict[str, Path]) -> list[str]:
    """Lines saying what was made and where, with the key figures of report.json."""
    stages: dict[str, Any] = workspace.read_report().get("stages", {})
    lines = []
    m = stages.get("mapping", {})
    if "sparse" in outputs:
        lines.append(
            f"sparse   {outputs['sparse']}: {m.get('registered_images', '?')}/{m.get('images', '?')} images, "
            f"{m.get('points', '?')} points, reprojection {m.get('mean_reprojection_error_px', float('nan')):.2f} px"
        )
    for key in ("dense", "mesh", "texture"):
        if key in outputs:
            figs = stages.get(key, {})
            secs = figs.get("seconds")
            extra = f" ({secs:.1f} s)" if isinstance(secs, int | float) else ""
            lines.append(f"{key:<8} {outputs[key]}{extra}")
    return lines
