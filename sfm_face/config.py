"""Typed stage configurations and their presets.

Every config is a frozen, keyword-only dataclass; every field says what it does and where its
default comes from. Configs are hashed (:func:`config_hash`) so that a stage whose recorded hash
matches is skipped on a rerun. Config files (JSON) are read with :func:`config_from_dict`, which
rejects unknown keys.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from sfm_face.errors import ConfigError, InputError


def read_json_file(path: str | os.PathLike[str], *, what: str, option: str, form: str) -> Any:
    """The JSON a user gives with ``option`` (a landmarks or points file, ...), parsed.

    Raises:
        InputError: a missing file ("no such {what}; give {option} with {form}") or one that is not JSON.
    """
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such {what}; give {option} with {form}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not readable JSON ({exc}); give {form}") from None


def check_value(config: Any, name: str, *, lo: float | None = None, hi: float | None = None, integer: bool = False,
                flag: str = "", why: str = "") -> None:
    """Raise :class:`ConfigError` unless ``config.name`` is a finite number in [lo, hi] (an int when ``integer``).

    The message names the option (``flag``, e.g. ``--max-sift``, else ``Config.field``), the value, the range and ``why``.
    """
    value = getattr(config, name)
    label = flag or f"{type(config).__name__}.{name}"
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (not integer or float(value).is_integer())
    ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
    if not ok:
        if lo is not None and hi is not None:
            span = f"from {lo:g} to {hi:g}"
        elif lo is not None:
            span = f"{lo:g} or more"
        else:
            span = f"up to {hi:g}"
        kind = "a whole number" if integer else "a number"
        raise ConfigError(f"{label} {value!r}: give {kind} {span}" + (f" ({why})" if why else ""))


#: Parameters of each COLMAP camera model (COLMAP's src/colmap/sensor/models.h).
CAMERA_MODEL_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "OPENCV_FISHEYE": 8,
                       "FULL_OPENCV": 12, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "THIN_PRISM_FISHEYE": 12}


T = TypeVar("T")


class CameraMode(enum.StrEnum):
    """How images are grouped into shared intrinsics (COLMAP cameras)."""

    AUTO = "auto"  # one camera per (EXIF make/model, image size); same-model phones share one
    SINGLE = "single"  # all images share one camera (must all have the same size)
    PER_IMAGE = "per-image"  # every image gets its own intrinsics
    PER_FOLDER = "per-folder"  # one camera per top-level folder (phone1/, phone2/, ...): one per phone, as a rig needs


class RobustLoss(enum.StrEnum):
    """Loss of the reprojection residuals in a bundle adjustment (Ceres' loss functions)."""

    TRIVIAL = "trivial"  # least squares
    SOFT_L1 = "soft-l1"  # 2 (sqrt(1 + (r/s)^2) - 1): quadratic below the scale s, linear above
    HUBER = "huber"  # quadratic below the scale, linear above (a kink at the scale)
    CAUCHY = "cauchy"  # log(1 + (r/s)^2): large residuals barely count


class PairMode(enum.StrEnum):
    """Which image pairs are matched."""

    AUTO = "auto"  # exhaustive up to `max_exhaustive_images`, else sequential + retrieval
    EXHAUSTIVE = "exhaustive"  # every pair: n (n - 1) / 2
    SEQUENTIAL = "sequential"  # each image with the next `sequential_window` (video order)
    RETRIEVAL = "retrieval"  # sequential window plus the `retrieval_top_k` most similar images


@dataclass(frozen=True, kw_only=True)
class FeatureConfig:
    """Feature detection (stage `features`)."""

    sift: bool = True  # detect SIFT (Lowe 2004) keypoints
    orb: bool = True  # detect ORB (Rublee et al. 2011) keypoints too; fused with SIFT in matching (seed 002)
    orb_max_images: int = 24  # above this many images ORB is left out: SIFT alone registers them all, and ORB's
    # short extra tracks triple the bundle-adjustment time (templeRing, 47 views; docs/sparse.md). 0 = always ORB
    max_sift_features: int = 8000  # SIFT keypoints kept per image (strongest first); COLMAP's default is 8192
    orb_subpixel: bool = True  # refine ORB's integer FAST corners to sub-pixel (cv2.cornerSubPix); see docs/sparse.md
    max_orb_features: int = 3000  # ORB keypoints per image; 3000 adds matches on low texture without doubling cost (measured)
    sift_contrast_threshold: float = 0.02  # OpenCV default 0.04 loses faint skin/plaster texture; 0.02 measured on temple/kermit
    max_image_size: int = 2000  # longest side used for detection (larger images are downscaled, keypoints scaled back); 0 = never
    root_sift: bool = True  # RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise then sqrt; better matching at no cost
    affine_max_tilt: int = 0  # ASIFT (Morel & Yu 2009, cv2.AffineFeature): SIFT also on views of the image warped to this
    # tilt; 0 = off. For cameras far apart (pose2sim's front pair, 49 deg apart: 75 true matches at tilt 5 instead of 28; docs/rig.md)
    affine_max_features: int = 40000  # ASIFT keypoints kept per image (strongest first); each tilt adds views, ~6 s per 1 Mpx image at tilt 5
    num_threads: int = 2  # images whose features are detected at once (OpenCV releases the GIL); results do not depend on it
    affine_merge_px: float = 2.0  # ASIFT keypoints within one cell of this many px are one (the strongest kept): repeats of one corner would vote as many inliers

    def __post_init__(self) -> None:
        check_value(self, "max_sift_features", lo=1 if self.sift else 0, integer=True, flag="--max-sift",
                    why="0 leaves an image without SIFT features")
        check_value(self, "max_orb_features", lo=0, integer=True, flag="--max-orb", why="0 disables ORB")
        check_value(self, "max_image_size", lo=0, integer=True, flag="--max-image-size", why="0 = full size")
        check_value(self, "affine_max_tilt", lo=0, hi=8, integer=True, flag="--affine-tilt",
                    why="0 = off; 3-5 for cameras far apart; each step adds views and time")
        check_value(self, "num_threads", lo=1, integer=True, flag="--threads")
        check_value(self, "sift_contrast_threshold", lo=0, hi=1)
        check_value(self, "affine_max_features", lo=1, integer=True)
        check_value(self, "affine_merge_px", lo=0)
        check_value(self, "orb_max_images", lo=0, integer=True)


@dataclass(frozen=True, kw_only=True)
class MatchConfig:
    """Descriptor matching and pair selection (stage `matching`)."""

    pair_mode: PairMode = PairMode.AUTO  # pair selection strategy
    max_exhaustive_images: int = 30  # AUTO switches from exhaustive to retrieval above this many images
    sequential_window: int = 5  # neighbours in file order matched by SEQUENTIAL / RETRIEVAL
    retrieval_top_k: int = 15  # most similar images per image added by RETRIEVAL
    ratio: float = 0.85  # Lowe's ratio test (Lowe 2004: 0.8); AC-RANSAC absorbs the extra outliers, weak wide-baseline pairs gain (templeSparseRing 13 -> 16 registered)
    mutual: bool = True  # keep only matches that are nearest neighbours in both directions
    flann_trees: int = 4  # KD-trees of the SIFT FLANN index (Muja & Lowe 2009; OpenCV samples use 4-5)
    flann_checks: int = 16  # leaves visited per query; 16 is 2x faster than 32 (templeRing: 8 vs 14 ms per image pair and direction)
    lsh_tables: int = 4  # LSH hash tables of the ORB index; 4 x 16 bits is 4x faster than OpenCV's 6 x 12 for 9% fewer matches (measured)
    lsh_key_size: int = 16  # LSH key bits (see lsh_tables)
    lsh_multi_probe: int = 1  # LSH multi-probe level (OpenCV's recommended 1)
    orb_max_hamming: int = 64  # ORB matches further than this many bits are dropped (of 256)
    min_matches: int = 15  # pairs with fewer putative matches are not verified (COLMAP min_num_matches)
    num_threads: int = 2  # worker threads for matching/verification (OpenCV releases the GIL)

    def __post_init__(self) -> None:
        check_value(self, "ratio", lo=0.1, hi=1.0, why="Lowe's ratio test; 0.8-0.9 usual")
        check_value(self, "num_threads", lo=1, integer=True, flag="--threads")
        for name in ("max_exhaustive_images", "sequential_window", "retrieval_top_k", "flann_trees", "flann_checks", "lsh_tables",
                     "lsh_key_size", "min_matches"):
            check_value(self, name, lo=1, integer=True)
        check_value(self, "lsh_multi_probe", lo=0, integer=True)
        check_value(self, "orb_max_hamming", lo=0, hi=256, integer=True)


@dataclass(frozen=True, kw_only=True)
class VerifyConfig:
    """Geometric verification with our AC-RANSAC (part of stage `matching`)."""

    max_iterations: int = 1024  # AC-RANSAC iterations per model (OpenMVG's default 1024)
    max_threshold_px: float = 8.0  # upper bound of the adaptive threshold in pixels (guards against wrong models)
    min_inliers: int = 15  # verified pairs need this many inliers (COLMAP min_num_inliers 15)
    plane_parallax: bool = True  # F: DEGENSAC's plane-and-parallax step when one plane holds most inliers (acransac.
    # _plane_and_parallax); without it a barn wall's F drops the subject's matches (synthetic Spot: 70 of 1300 kept)
    polish: bool = False  # robust Sampson polish of F after the linear refit: 3x slower, same registrations (docs/sparse.md)
    strict_ratio: float = 0.7  # when F fails on all matches, retry on those with Lowe ratio below this (castle: 10 -> 11/11)
    planar_ratio: float = 0.85  # H inliers / F inliers above this marks the pair PLANAR (COLMAP uses 0.8 on ratios)
    essential_iterations: int = 16384  # AC-RANSAC iterations of the essential matrix (known intrinsics, mapper.intrinsics), up to
    # essential_max_pairs pairs; pose2sim front pair over 3 seeds: 0.8-1.1 deg at 16384, 1.0-5.1 deg at 4096; ~4 s on a pair with no model
    essential_max_pairs: int = 28  # above this many pairs (8 images) E gets max_iterations like F: the cost grows with the pairs
    seed: int = 0  # random seed of the sampling

    def __post_init__(self) -> None:
        for name in ("max_iterations", "min_inliers", "essential_iterations"):
            check_value(self, name, lo=1, integer=True)
        check_value(self, "essential_max_pairs", lo=0, integer=True)
        check_value(self, "max_threshold_px", lo=0.01)
        check_value(self, "strict_ratio", lo=0, hi=1)
        check_value(self, "planar_ratio", lo=0, hi=1)
        check_value(self, "seed", lo=0, integer=True)


@dataclass(frozen=True, kw_only=True)
class MapperConfig:
    """Incremental mapping through pycolmap (stage `mapping`).

    COLMAP's defaults (init_min_num_inliers 100, init_min_tri_angle 16, ignore_two_view_tracks)
    assume many images; for 3-16 photos they leave images unregistered. Our defaults were chosen
    by measurement with `scripts/bench_sparse.py` (see docs/sparse.md).
    """

    camera_mode: CameraMode = CameraMode.AUTO  # grouping of images into shared intrinsics
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP camera model of new cameras (COLMAP's default)
    camera_params: str = ""  # force intrinsics, COLMAP order for camera_model (e.g. "1520,320,240,0"); "" = from EXIF/prior
    focal_length_factor: float = 1.2  # prior focal = factor * max(w, h) without EXIF (COLMAP default 1.2)
    init_min_num_inliers: int = 50  # COLMAP: 100
    init_min_tri_angle: float = 8.0  # degrees; COLMAP: 16
    init_num_trials: int = 200  # initial pairs tried (COLMAP default)
    abs_pose_min_num_inliers: int = 15  # COLMAP: 30
    abs_pose_min_inlier_ratio: float = 0.15  # COLMAP: 0.25
    ignore_two_view_tracks: bool = False  # COLMAP: True; with few views two-view tracks carry much of the geometry
    two_view_tracks_max_images: int = 16  # above this many images two-view tracks are ignored after all (as COLMAP):
    # many views constrain the poses without them and they slow bundle adjustment
    min_model_size: int = 3  # smallest model kept (COLMAP: 10, too many for 4 phones)
    multiple_models: bool = True  # keep disconnected models in sparse/1, sparse/2, ...
    retry_relaxed: bool = True  # when images are left out, map again with relaxed registration thresholds and keep the better model
    relaxed_abs_pose_min_num_inliers: int = 10  # registration inliers of the retry
    relaxed_abs_pose_min_inlier_ratio: float = 0.08  # registration inlier ratio of the retry
    relaxed_init_min_num_inliers: int = 30  # initial-pair inliers of the retry
    max_init_retries: int = 2  # then: restart from the best pair of an image still missing, at most this many times
    ba_refine_focal_length: bool = True  # refine focal lengths in bundle adjustment
    ba_refine_principal_point: bool = False  # principal points are poorly constrained with few views
    ba_refine_extra_params: bool = True  # refine radial distortion (from `extra_params_min_images` images on)
    extra_params_min_images: int = 8  # with fewer images distortion is kept at 0: 4 views on an arc cannot separate it
    # from the focal length (4-phone Spot: f 4% off and 0.2 deg with it refined, 0.05% and 0.09 deg without)
    rig: bool = False  # rig mode (static phones, moving subject): images phoneK/NAME with the same NAME are one
    # instant of a rig whose sensors are the phones; one camera per phone folder, then a rig bundle adjustment
    # (sfm_face/sfm/rig.py, docs/rig.md)
    rig_refine_distortion: bool = False  # rig mode: refine radial distortion; off because each phone sees the subject in
    # the same part of its frame at every instant, so distortion trades with focal length (Spot 640x360: focal 4-7%
    # off with it, 0.2-2% without)
    rig_shared_focal: bool = True  # rig mode: phones filming at one image size share the median of their focal
    # lengths, kept fixed in the rig adjustment (Spot: baselines 0.2-0.3% off instead of 1-2%; sfm/rig.py)
    rig_loss: RobustLoss = RobustLoss.SOFT_L1  # rig mode: loss of the rig bundle adjustment; features at the mask
    # edges and on the resampled images' artefacts pull least squares off (Spot 640x360: images' rotation error 0.070
    # -> 0.043 deg median, phones 0.04-0.18 -> 0.04-0.11 deg; docs/rig.md)
    rig_loss_scale_px: float = 0.5  # rig mode: residual (pixels) above which `rig_loss` grows linearly or slower
    # (measured on Spot: 0.25-0.5 best, 2 loses half the gain; the mean reprojection error is ~0.33 px)
    rig_min_motion_deg: float = 3.0  # rig mode: below this rotation of the subject between instants, warn that rig
    # mode adds no new views
    final_loss: RobustLoss = RobustLoss.CAUCHY  # loss of the final bundle adjustments after the incremental mapping
    # (sfm.mapping.refine_robust); pycolmap's own global adjustment is least squares, and with 4 views a handful of
    # wrong matches within its 4 px filter swings the poses (demo: relative rotations 0.44 deg -> 0.08 deg; docs/sparse.md)
    final_loss_scale_px: float = 0.5  # residual (px) above which `final_loss` flattens (measured: 0.25-0.5 best, 1 loses
    # a third of the gain; AC-RANSAC's thresholds on these captures are 0.2-0.6 px)
    final_filter_px: float = 1.0  # between the two final adjustments, observations reprojecting further than this are
    # dropped (pycolmap's mapper keeps up to 4 px); 0: no final refinement
    intrinsics: str = ""  # known intrinsics: path of the JSON written by `sfm-face calibrate`; each image gets the camera
    # whose name equals its folder (or, for images not in a folder, its file stem) or one of its `_`/`-`/`.`-separated
    # parts (image cam01.png or cam01/x.png <-> int_cam01_img); "" = intrinsics from EXIF/prior (docs/rig.md)
    num_threads: int = 1  # pycolmap threads (-1: all cores). One: with more, pycolmap estimates the candidate initial pairs on a
    # thread pool whose threads draw their own RANSAC samples, so the model depended on thread timing (the 480x270 sample:
    # 3 of 4 runs 384 points, one 593, from one database.db; with 1 thread 5 of 5 runs the same model; docs/sparse.md)
    seed: int = 0  # pycolmap random seed, for repeatable runs
    single_threaded_adjustment: bool = True  # bundle adjustments solve on one thread: Ceres' multi-threaded Schur
    # elimination adds the cameras' blocks in the order the threads reach them, so two runs differ in the last bits and
    # then in the model (a 48-image rig run gave different images.bin twice; pycolmap goes multi-threaded above 50,000
    # residuals, so captures of 4 phones never did); False: faster on many cores, not repeatable (docs/sparse.md)

    def __post_init__(self) -> None:
        check_value(self, "init_min_num_inliers", lo=5, integer=True, flag="--init-min-inliers", why="inliers of the first pair")
        check_value(self, "init_min_tri_angle", lo=0, hi=90, flag="--init-min-tri-angle", why="degrees")
        for name in ("init_num_trials", "abs_pose_min_num_inliers", "relaxed_abs_pose_min_num_inliers", "relaxed_init_min_num_inliers",
                     "min_model_size", "two_view_tracks_max_images"):
            check_value(self, name, lo=1, integer=True)
        for name in ("abs_pose_min_inlier_ratio", "relaxed_abs_pose_min_inlier_ratio"):
            check_value(self, name, lo=0, hi=1)
        check_value(self, "focal_length_factor", lo=0.05, hi=20)
        for name in ("max_init_retries", "extra_params_min_images", "seed"):
            check_value(self, name, lo=0, integer=True)
        for name in ("rig_loss_scale_px", "final_loss_scale_px"):
            check_value(self, name, lo=1e-6)
        check_value(self, "final_filter_px", lo=0)
        check_value(self, "rig_min_motion_deg", lo=0)
        if self.num_threads != -1:
            check_value(self, "num_threads", lo=1, integer=True, flag="--threads", why="or -1 for all cores")
        if self.camera_model not in CAMERA_MODEL_PARAMS:
            raise ConfigError(f"camera model {self.camera_model!r}: choose one of {', '.join(CAMERA_MODEL_PARAMS)}")
        if self.camera_params:
            parts = [p.strip() for p in self.camera_params.split(",")]
            want = CAMERA_MODEL_PARAMS[self.camera_model]
            try:
                values = [float(p) for p in parts]
            except ValueError:
                values = []
            if len(values) != want or not all(math.isfinite(v) for v in values):
                raise ConfigError(f"--camera-params {self.camera_params!r}: {self.camera_model} takes {want} numbers in COLMAP's order "
                                  f"(e.g. '1520,480,270,0' for SIMPLE_RADIAL: f, cx, cy, k)")


@dataclass(frozen=True, kw_only=True)
class SparseConfig:
    """Everything `sfm-face sparse` does, in one place."""

    features: FeatureConfig = field(default_factory=FeatureConfig)  # stage `features`
    matching: MatchConfig = field(default_factory=MatchConfig)  # stage `matching`
    verify: VerifyConfig = field(default_factory=VerifyConfig)  # verification inside `matching`
    mapper: MapperConfig = field(default_factory=MapperConfig)  # stage `mapping`


def _to_jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple | list):
        return [_to_jsonable(v) for v in value]
    return value


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass (enums as their values)."""
    out = _to_jsonable(config)
    if not isinstance(out, dict):
        raise ConfigError(f"config_to_dict expects a dataclass, got {type(config).__name__}")
    return out


def config_hash(*configs: Any) -> str:
    """A short stable hash of one or more configs (and plain JSON values)."""
    payload = json.dumps([_to_jsonable(c) for c in configs], sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table of options, got {value!r}")
        return config_from_dict(tp, value, where=where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            choices = ", ".join(str(m.value) for m in tp)
            raise ConfigError(f"{where}: {value!r} is not one of {choices}") from None
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, where)
    if tp is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if tp in (int, str, bool) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    if tp is int and isinstance(value, bool):
        raise ConfigError(f"{where}: expected int, got {value!r}")
    return value


def config_from_dict(cls: type[T], data: dict[str, Any], *, where: str = "config") -> T:
    """Build config `cls` from a dict, rejecting unknown keys and wrong types.

    Raises:
        ConfigError: naming the offending key and the accepted ones.
    """
    if not dataclasses.is_dataclass(cls):
        raise ConfigError(f"{cls!r} is not a config dataclass")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"{where}: unknown option(s) {', '.join(unknown)}; accepted: {', '.join(sorted(names))}"
        )
    kwargs = {k: _coerce(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)  # type: ignore[return-value]
