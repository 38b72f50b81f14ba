"""`sfm-face run`: the whole pipeline, from phone videos or a photo folder to the textured mesh.

Stages, each resumable (skipped when current) and each with its own progress bars:

- videos: ``sync`` (WS/sync.json) -> ``keyframes`` (WS/images/phoneK/frame_NNNN.png)
- photos: the folder is linked into WS/images
- then ``sparse`` (features, matching, mapping) -> ``subject`` (box and masks) -> ``refine`` (cameras from
  patch tracks on the subject, few views) -> ``dense`` -> ``mesh`` -> ``texture``.

``until`` stops after a named stage. The summary of what was made and where is returned.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sfm_face.capture.config import KeyframeConfig, MaskConfig, MaskMode, SyncConfig
from sfm_face.config import MapperConfig, SparseConfig
from sfm_face.dense.config import DenseConfig
from sfm_face.dense.refine import RefineConfig
from sfm_face.errors import ConfigError, InputError
from sfm_face.progress import Progress
from sfm_face.scale.stage import ScaleConfig
from sfm_face.subject.config import SubjectConfig
from sfm_face.surface.config import MeshConfig
from sfm_face.texture.config import TextureConfig
from sfm_face.workspace import StageResult, Workspace

logger = logging.getLogger(__name__)

#: Suffixes read as videos (lower case).
VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm", ".3gp"})


class VideoMode(enum.StrEnum):
    """What the sparse stage reconstructs from synchronized video keyframes (`--mode`)."""

    # rig when the phones stood still (the motion masks find a subject against a static
    # background in nearly every keyframe), else static
    AUTO = "auto"
    # The phones at one instant (seed 002): the subject moves between instants, so images of
    # different instants do not show one rigid scene. The instant whose sharpest-to-blurriest
    # phone is sharpest is used.
    STATIC = "static"
    # Static phones, moving subject: every instant is one pose of the phone rig relative to the
    # subject, reconstructed in the subject's frame from the masked subject (docs/rig.md).
    RIG = "rig"
    ALL = "all"  # every keyframe of every phone as one rigid scene (only for a subject that did not move)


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
    masks: MaskConfig | None = None  # videos only: subject masks; None: motion masks when the phones stood still
    # (auto), none otherwise
    sparse: SparseConfig = field(default_factory=SparseConfig)  # features, matching, mapping
    subject: SubjectConfig = field(default_factory=SubjectConfig)  # the subject's box and masks, after sparse (auto by default)
    refine: RefineConfig = field(default_factory=RefineConfig)  # cameras refined from patch tracks on the subject (few views)
    dense: DenseConfig = field(default_factory=DenseConfig)  # PMVS-style patches
    mesh: MeshConfig = field(default_factory=MeshConfig)  # screened Poisson
    texture: TextureConfig = field(default_factory=TextureConfig)  # texture atlas
    scale: ScaleConfig = field(default_factory=ScaleConfig)  # millimetres (WS/scale.json), after the cameras are final;
    # no spec: the scale recorded before, if any (docs/scale.md)
    until: Stage = Stage.TEXTURE  # last stage to run
    video_mode: VideoMode = VideoMode.AUTO  # videos: which keyframes the sparse stage uses, and how
    rig_max_instants: int = 10  # rig mode: at most this many keyframe instants, evenly spread, are reconstructed
    # (8-10 hold the rig as well as more; every stage's time grows with the images: 4 videos of 3 s, 12 instants
    # 273-293 s in all, mesh 0.15% / 91%; 10 instants 236 s, 0.18% / 90%; Spot 232 -> 189 s, 0.25% / 83% both;
    # docs/rig.md "Many views"); 0 = all
    rig_dense_min_images: int = 5  # rig mode: images a dense patch needs (DenseConfig.min_images, PMVS2's 3 otherwise):
    # the patches of 3-4 images are the least accurate (Spot 640x360: 90% distance 2.7%); 0 = config.dense's
    rig_dense_ncc_after: float = 0.85  # rig mode: NCC an image needs to support a patch after optimisation, in the first
    # round (DenseConfig.ncc_after, PMVS2's 0.7 otherwise; lowered by ncc_relax_per_round each round); 0 = config.dense's
    rig_dense_max_optimise_views: int = 8  # rig mode: a patch is optimised over at most this many of its best views
    # besides the reference (DenseConfig.max_optimise_views, 4 otherwise; all views: slower and no better); -1 = config.dense's
    rig_dense_max_references: int = 12  # rig mode: patches are laid out in at most this many of the images, spread over the
    # viewing directions (DenseConfig.max_references, pmvs.choose_references; the others are views only); 0 = config.dense's.
    # 48-image videos (head / Spot): all 48 2,265 s (issue); 16: 114 s, mesh 0.16% / 92% on the head; 12: 87-88 s,
    # mesh 0.15% / 91% (head), 0.25% / 83% (Spot) (docs/rig.md "Many views")
    rig_dense_max_views: int = 12  # rig mode: V(p) holds the reference and at most this many more views, the most frontal
    # (DenseConfig.max_views, patches.best_views); 0 = config.dense's
    rig_dense_cell_size: int = 0  # rig mode: one patch per cell of this many pixels (DenseConfig.cell_size); 0 = config.dense's
    # (2). 3 halves the dense stage (head 114 -> 61 s) but the sparser cloud loses mesh completeness on Spot (83% -> 70%)
    rig_orb: bool = False  # rig mode: ORB keypoints too (FeatureConfig.orb, which turns them on up to orb_max_images
    # images: rig runs of <= 6 instants x 4 phones). Rig mode has tens of views per point and ORB's corners are less
    # precise: procedural head, 6 instants, with ORB 0.64 px, focal 4.6% long, images 0.41 deg off, mesh 0.97% / 32%;
    # SIFT only 0.32 px, 2.1%, 0.19 deg (docs/rig.md)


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
    data = workspace.read_json(workspace.keyframes_path)
    if not data or not data.get("keyframes"):
        raise InputError(f"{workspace.root / 'keyframes.json'}: no keyframes; run `sfm-face keyframes VIDEO... -o {workspace.root}`")

    def score(kf: dict[str, Any]) -> float:
        return min(float(p.get("sharpness", 0.0)) for p in kf["phones"].values())

    best = max(data["keyframes"], key=score)
    names = [f"{phone}/{best['name']}" for phone in sorted(best["phones"])]
    logger.info("videos: reconstructing instant %.3f s (%s)", best.get("instant_s", float("nan")), best["name"])
    return names


def choose_mode(workspace: Workspace, config: PipelineConfig, *, progress: Progress | None = None) -> tuple[VideoMode, MaskConfig, str]:
    """The video mode and mask options to use, with the reason in words.

    In ``auto`` and ``rig`` mode with masks left to auto, motion masks are computed first and
    read: when most are empty the subject did not move relative to the phones, so rig mode
    would add nothing and one instant is reconstructed (static mode), with a warning saying so;
    in ``auto``, when more than ``AUTO_SUSPECT_SHARE`` of them cover most of the frame the
    background moved (hand-held phones) and static mode runs without masks. Otherwise rig mode
    with those masks.
    """
    from sfm_face.capture import masks

    mode = config.video_mode
    if config.masks is not None:
        mcfg = config.masks
        if mode is VideoMode.AUTO:
            mode = VideoMode.RIG if mcfg.mode is not MaskMode.NONE else VideoMode.STATIC
            return mode, mcfg, f"masks given ({mcfg.mode})"
        return mode, mcfg, "given"
    if mode is VideoMode.STATIC or mode is VideoMode.ALL:
        return mode, MaskConfig(mode=MaskMode.NONE), "given"
    # Rig mode wants tight masks: background texture in a margin is static relative to the phones,
    # not to the subject, and pulls the rig off (Spot 640x360: 0.8-2.2 deg with the 8 px margin,
    # 0.1-0.35 deg without; docs/rig.md).
    motion = MaskConfig(mode=MaskMode.MOTION, margin_px=RIG_MASK_MARGIN_PX)
    masks.run(workspace, motion, progress=progress)
    cover = mask_coverages(workspace)
    n = max(len(cover), 1)
    empty = sum(c < STILL_COVERAGE for c in cover) / n
    large = sum(c > motion.warn_coverage for c in cover) / n
    if empty > 0.5:
        why = (
            f"the subject did not move relative to the phones ({100 * empty:.0f}% of the motion masks are empty): "
            "rig mode adds nothing here, so one instant is reconstructed (static mode)"
        )
        logger.warning("%s", why)
        return VideoMode.STATIC, MaskConfig(mode=MaskMode.NONE), why
    if mode is VideoMode.RIG:
        if large > AUTO_SUSPECT_SHARE:
            logger.warning("rig mode: %.0f%% of the motion masks cover most of the frame; did the phones move?", 100 * large)
        return mode, motion, "given"
    if large <= AUTO_SUSPECT_SHARE:
        return VideoMode.RIG, motion, f"static phones: {100 * (1 - large):.0f}% of the motion masks find a moving subject on a still background"
    return VideoMode.STATIC, MaskConfig(mode=MaskMode.NONE), f"the background moves in {100 * large:.0f}% of the motion masks (hand-held phones?)"


def mask_coverages(workspace: Workspace) -> list[float]:
    """Share of the frame each mask in ``WS/masks`` covers, read from the masks themselves (report.json is the
    record of a run, not the channel between stages)."""
    import cv2

    out = []
    for path in sorted(workspace.masks_dir.rglob("*.png")) if workspace.masks_dir.is_dir() else []:
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if m is not None and m.size:
            out.append(float(np.count_nonzero(m)) / m.size)
    return out


#: A motion mask covering less than this share of the frame is empty: nothing moved there.
STILL_COVERAGE = 0.002

def _max_image_side(workspace: Workspace) -> int:
    import cv2

    names = workspace.image_names()
    img = cv2.imread(str(workspace.images_dir / names[0]), cv2.IMREAD_UNCHANGED) if names else None
    return int(max(img.shape[:2])) if img is not None else 0


#: Rig mode: images up to this long side are densified at pyramid level 0 (see `run`).
RIG_LEVEL0_MAX_SIDE = 1280

#: Dilation of the motion masks in rig mode, full-resolution pixels.
RIG_MASK_MARGIN_PX = 0

#: ``--mode auto``: largest share of suspect motion masks for which the phones count as static.
AUTO_SUSPECT_SHARE = 0.1


def rig_instant_images(workspace: Workspace, max_instants: int) -> list[str] | None:
    """Images of at most ``max_instants`` keyframe instants spread evenly in time; None: all of them."""
    data = workspace.read_json(workspace.keyframes_path) or {}
    kfs = sorted(data.get("keyframes", []), key=lambda k: float(k.get("instant_s", 0.0)))
    if max_instants <= 0 or len(kfs) <= max_instants:
        return None
    idx = np.unique(np.round(np.linspace(0, len(kfs) - 1, max_instants)).astype(int))
    names = [f"{phone}/{kfs[i]['name']}" for i in idx for phone in sorted(kfs[i]["phones"])]
    logger.info("rig mode: %d of %d keyframe instants, evenly spread", len(idx), len(kfs))
    return names


def rig_dense_config(config: PipelineConfig, max_image_side: int) -> DenseConfig:
    """The dense options of rig mode: ``config.dense`` with the rig overrides (docs/rig.md).

    Rig mode multiplies the images (tens of views of every part of the subject), so:
    pyramid level 0 for images up to ``RIG_LEVEL0_MAX_SIDE`` when the level is automatic (that
    goes by total pixels and would halve small images: Spot 640x360, 40 images: accuracy 0.84% at
    level 1, 0.57% at 0); a patch must be photo-consistent (NCC above ``rig_dense_ncc_after``) in
    ``rig_dense_min_images`` images and is optimised over its ``rig_dense_max_optimise_views`` best
    views (Spot 640x360, 8 instants: accuracy 0.42% -> 0.32%, completeness 93.9% -> 91.3%).
    """
    dense = config.dense
    if dense.level is None and max_image_side <= RIG_LEVEL0_MAX_SIDE:
        dense = dataclasses.replace(dense, level=0)
    if config.rig_dense_min_images > 0:
        dense = dataclasses.replace(dense, min_images=config.rig_dense_min_images)
    if config.rig_dense_ncc_after > 0:
        dense = dataclasses.replace(dense, ncc_after=config.rig_dense_ncc_after)
    if config.rig_dense_max_optimise_views >= 0:
        dense = dataclasses.replace(dense, max_optimise_views=config.rig_dense_max_optimise_views)
    if config.rig_dense_cell_size > 0:
        dense = dataclasses.replace(dense, cell_size=config.rig_dense_cell_size)
    if config.rig_dense_max_references > 0:
        dense = dataclasses.replace(dense, max_references=config.rig_dense_max_references)
    if config.rig_dense_max_views > 0:
        dense = dataclasses.replace(dense, max_views=config.rig_dense_max_views)
    return dense


def run_after_sparse(workspace: Workspace, config: PipelineConfig, *, overwrite: bool = False, progress: Progress | None = None,
                     mapper: MapperConfig | None = None) -> dict[str, StageResult]:
    """Subject, dense, mesh and texture on a workspace whose sparse model exists (as far as ``until``)."""
    from sfm_face import dense, subject
    from sfm_face.surface import stage as surface_stage
    from sfm_face.texture import stage as texture_stage

    out: dict[str, StageResult] = {}
    from sfm_face.dense import refine

    stop = _ORDER.index(config.until)
    out["subject"] = subject.run(workspace, config.subject, overwrite=overwrite, progress=progress)
    out["refine"] = refine.run(workspace, config.refine, config.dense, mapper or config.sparse.mapper, overwrite=overwrite, progress=progress)
    from sfm_face import scale

    scaled = scale.run(workspace, config.scale, overwrite=overwrite, progress=progress,  # None: no scale asked, none recorded
                       mapper=mapper or config.sparse.mapper)  # a board in rig mode adjusts the rig again with these options
    if scaled is not None:
        out["scale"] = scaled
    if stop >= _ORDER.index(Stage.DENSE):
        out["dense"] = dense.run(workspace, config.dense, overwrite=overwrite, progress=progress)
    if stop >= _ORDER.index(Stage.MESH):
        out["mesh"] = surface_stage.run(workspace, config.mesh, overwrite=overwrite, progress=progress)
    if stop >= _ORDER.index(Stage.TEXTURE):
        out["texture"] = texture_stage.run(workspace, config.texture, overwrite=overwrite, progress=progress)
    return out


def check_config(config: PipelineConfig) -> None:
    """Every option the stages of ``config.until`` will check, checked before the first stage runs (the validators
    are the stages' own): a bad ``--octree-depth`` or ``--texture-size`` used to fail only after sparse and dense.

    Raises:
        ConfigError: the first bad option, named as the stage names it.
    """
    from sfm_face.capture.masks import _validate as check_masks
    from sfm_face.texture.atlas import check_min_cell, check_texture_size

    if config.until not in _ORDER:
        raise ConfigError(f"--until {config.until!r}: choose one of {', '.join(s.value for s in _ORDER)}")
    if config.masks is not None:
        check_masks(config.masks)
    stop = _ORDER.index(config.until)
    if stop >= _ORDER.index(Stage.TEXTURE):
        check_texture_size(config.texture.texture_size)
        check_texture_size(config.texture.max_texture_size, option="max_texture_size",
                           fix="use 4096 (default), or the texture size to keep it fixed")
        check_min_cell(config.texture.min_cell_texels)


def run(
    inputs: list[str | os.PathLike[str]],
    workspace: Workspace,
    config: PipelineConfig,
    *,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> dict[str, StageResult]:
    """Videos or photos to every output; returns {stage: its result (output path, figures)}; ``sparse`` is the mapping's."""
    from sfm_face import sparse
    from sfm_face.capture import keyframes, masks, sync

    progress = progress or Progress()
    check_config(config)
    paths = [Path(p).expanduser() for p in inputs]
    kind, files = classify_inputs(paths)
    workspace.create()
    out: dict[str, StageResult] = {}
    if kind == "videos":
        out["sync"] = sync.run(files, workspace, config.sync, overwrite=overwrite, progress=progress)
        out["keyframes"] = keyframes.run(files, workspace, config.keyframes, sync_config=config.sync, overwrite=overwrite, progress=progress)
        images: Path = workspace.images_dir
        mode, masks_cfg, why = choose_mode(workspace, config, progress=progress)
        out["masks"] = masks.run(workspace, masks_cfg, overwrite=overwrite, progress=progress)
        sparse_cfg = config.sparse
        if mode is VideoMode.STATIC:
            workspace.write_image_list(best_instant_images(workspace))
        elif mode is VideoMode.RIG:
            picked = rig_instant_images(workspace, config.rig_max_instants)
            if picked is None:
                workspace.clear_image_list()
            else:
                workspace.write_image_list(picked)
            sparse_cfg = dataclasses.replace(sparse_cfg, mapper=dataclasses.replace(sparse_cfg.mapper, rig=True))
            if not config.rig_orb and sparse_cfg.features.orb:
                sparse_cfg = dataclasses.replace(sparse_cfg, features=dataclasses.replace(sparse_cfg.features, orb=False))
        else:
            workspace.clear_image_list()
        workspace.update_report("pipeline", {"mode": str(mode), "why": why, "mask_mode": str(masks_cfg.mode)})
        logger.info("videos: mode %s (%s), masks %s", mode, why, masks_cfg.mode)
        out["sparse"] = sparse.run(images, workspace, sparse_cfg, overwrite=overwrite, progress=progress)
        after = config
        if mode is VideoMode.RIG:
            after = dataclasses.replace(config, dense=rig_dense_config(config, _max_image_side(workspace)))
        out.update(run_after_sparse(workspace, after, overwrite=overwrite, progress=progress, mapper=sparse_cfg.mapper))
        return out
    out["sparse"] = sparse.run(files[0], workspace, config.sparse, overwrite=overwrite, progress=progress)
    out.update(run_after_sparse(workspace, config, overwrite=overwrite, progress=progress))
    return out


def summary(results: dict[str, StageResult]) -> list[str]:
    """Lines saying what was made and where, with the key figures of the stages' results."""
    lines = []
    if "sparse" in results:
        m = results["sparse"].figures
        lines.append(
            f"sparse   {results['sparse'].path}: {m.get('registered_images', '?')}/{m.get('images', '?')} images, "
            f"{m.get('points', '?')} points, reprojection {m.get('mean_reprojection_error_px', float('nan')):.2f} px"
        )
    if "scale" in results and "mm_per_unit" in results["scale"].figures:
        s = results["scale"].figures
        lines.append(f"scale    {results['scale'].path}: {s['mm_per_unit']:.6g} mm per unit (+- {100 * s.get('uncertainty_rel', 0.0):.2f}%) "
                     f"from {s.get('source', '?')}")
    for key in ("dense", "mesh", "texture"):
        if key in results:
            r = results[key]
            extra = " (up to date, not rerun)" if not r.ran else (f" ({r.seconds:.1f} s)" if r.seconds is not None else "")
            lines.append(f"{key:<8} {r.path}{extra}")
    every = [run for r in results.values() for run in r.runs()]
    if every and not any(r.ran for r in every):
        lines.append("nothing to redo: every stage was up to date")
    return lines
