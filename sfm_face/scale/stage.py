"""The scale stage: ``WS/scale.json``, millimetres per unit of the sparse model, from a board, two phones or two points.

Runs after the sparse model is final (after the camera refinement): `sfm-face run --scale ...` or `sfm-face scale
WS SPEC`. ``sparse/0`` stays in COLMAP's frame and units (other tools read it); the stages after it read
``mm_per_unit`` (the upright model frame, ``WS/orientation.json``, carries it into ``mesh/`` and ``texture/``).

``scale.json`` (format 1; docs/scale.md)::

    {"format_version": 1, "mm_per_unit": 0.8125, "source": "board:charuco,5,7,30,22,DICT_5X5_100",
     "uncertainty_rel": 0.0012, "frame": "sparse/0", "method": "board", "details": {...}}

``x_mm = mm_per_unit * x_colmap`` for lengths measured in ``sparse/0`` (and dense/points.ply, in its frame).
``uncertainty_rel`` is the relative standard uncertainty: board, the spread of the per-view estimates;
distance, the spread of the per-instant distances (0 for one pair: the tape's own error is not known);
known, the triangulated points' standard error (0 for 3D points given).

Resume: current while sparse/0, the points file and the spec are unchanged. Without a spec (``ScaleConfig.spec``
None) the stage reruns the spec scale.json records, so a rerun of `sfm-face run` keeps a scale given once;
``none`` removes it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sfm_face.config import MapperConfig, check_value
from sfm_face.errors import ConfigError, InputError
from sfm_face.geometry.camera import Camera
from sfm_face.progress import Progress
from sfm_face.scale.spec import ScaleKind, ScaleSpec, parse_scale
from sfm_face.workspace import StageResult, Workspace, atomic_dir

logger = logging.getLogger(__name__)

STAGE = "scale"
FORMAT = 1  # scale.json's format_version


@dataclass(frozen=True, kw_only=True)
class ScaleConfig:
    """Where the millimetres come from, and how strict the board is."""

    spec: ScaleSpec | None = None  # the `--scale` value (sfm_face.scale.spec.parse_scale); None: the one scale.json
    # records, if any (a rerun keeps the scale)
    points: str | None = None  # known:MM: the JSON file of the two points (`--scale-points`, sfm_face.scale.sources)
    min_corners: int = 6  # a view sees the board when it finds this many ChArUco corners (4 fix a plane's
    # similarity; 2 more to spare)
    max_reprojection_px: float = 2.0  # board corners further than this from their triangulated corner are dropped (the
    # rendered boards: 0.07-0.4 px RMS per view)
    max_point_reprojection_px: float = 5.0  # known:MM: pixels picked by hand may miss by this much
    board_focal: bool = True  # board, rig mode: the board's corners fix the phones' shared focal length (scale.calibrate), the
    # rig is adjusted again with it and sparse/0 rewritten before the board is measured (videos 640x360, 6 captures: focal
    # length -0.87..+0.32% -> -0.08..+0.23% off, board 0.26-0.73% -> 0.003-0.28%; docs/scale.md); not with intrinsics
    # given (a camera with a prior focal length)
    board_focal_max_change: float = 0.05  # a board focal length further than this share from the model's is not used (a
    # misread board; the rig's own search spans +-10%)
    board_focal_max_sigma: float = 0.005  # nor one whose standard deviation (the fit's) is above this share of it (a board
    # seen nearly face-on by every phone does not fix it; the benchmark's videos: 0.03%)
    board_focal_rotation_deg: float = 0.1  # the fit may turn each phone in the rig by about this much (a prior's standard
    # deviation): the rig adjustment's rotations are 0.02-0.28 deg off (docs/rig.md); held as mapped (0), the board's focal
    # length inherits their error (videos, seed 3: -0.66% instead of +0.12%)
    board_focal_rounds: int = 5  # board fit and rig adjustment, alternated at most this many times (the layout the fit holds
    # moves with the focal length; the benchmark's videos: 2-4 rounds to board_focal_tol)
    board_focal_tol: float = 2e-4  # ... until the board's focal length is within this share of the model's

    def __post_init__(self) -> None:
        check_value(self, "min_corners", lo=4, integer=True, why="corners a view must find to see the board")
        check_value(self, "max_reprojection_px", lo=0.1, hi=100.0, why="pixels")
        check_value(self, "max_point_reprojection_px", lo=0.1, hi=1000.0, why="pixels")
        check_value(self, "board_focal_max_change", lo=0.0, hi=0.5, why="share of the focal length")
        check_value(self, "board_focal_max_sigma", lo=0.0, hi=0.5, why="share of the focal length")
        check_value(self, "board_focal_rotation_deg", lo=0.0, hi=10.0, why="degrees")
        check_value(self, "board_focal_rounds", lo=1, hi=20, integer=True, why="rounds")
        check_value(self, "board_focal_tol", lo=0.0, hi=0.1, why="share of the focal length")
        if self.spec is not None and self.spec.kind is ScaleKind.KNOWN and not self.points:
            raise ConfigError(f"--scale {self.spec.source!r} needs the two points; give them with --scale-points P.json (docs/scale.md)")
        if self.points and (self.spec is None or self.spec.kind is not ScaleKind.KNOWN):
            raise ConfigError(f"--scale-points {self.points}: only --scale known:MM reads it; give --scale known:MM or leave it out")


def read_scale(workspace: Workspace) -> dict[str, Any] | None:
    """``WS/scale.json`` (None when absent).

    Raises:
        InputError: a file without a positive finite ``mm_per_unit``.
    """
    data = workspace.read_json(workspace.scale_path)
    if data is None:
        return None
    mm = data.get("mm_per_unit")
    if not isinstance(mm, int | float) or isinstance(mm, bool) or not math.isfinite(mm) or mm <= 0:
        raise InputError(f"{workspace.scale_path}: mm_per_unit {mm!r} is not a positive number; run `sfm-face scale {workspace.root} SPEC` again")
    return data


def _groups(workspace: Workspace, names: list[str]) -> dict[str, str]:
    """Image -> its instant: the frame name in the videos' layout (the rig moves between instants), one group otherwise."""
    rig_layout = workspace.keyframes_path.exists() and all("/" in n for n in names)
    return {n: (n.split("/", 1)[1] if rig_layout else "all") for n in names}


def _is_rig(rec: Any) -> bool:
    """A rig model (rig mode): some rig has two or more sensors."""
    return any(len(list(r.sensor_ids())) > 1 for r in rec.rigs.values())


def _board_focal(workspace: Workspace, rec: Any, detections: list[Any], spec: ScaleSpec, config: ScaleConfig,
                 mapper: MapperConfig) -> dict[str, Any]:
    """Rig mode: the board's focal length per image size (:func:`sfm_face.scale.calibrate.rig_board_focal`) set in the
    model and the rig adjusted again with it, until the focal length moves less than ``board_focal_tol``; ``rec`` and
    sparse/0 rewritten when one was used. Returns the record of what was done (scale.json ``details.focal``)."""
    from sfm_face.scale.board import estimate
    from sfm_face.scale.calibrate import as_record, rig_board_focal
    from sfm_face.sfm.rig import readjust_with_focal

    assert spec.board is not None  # parse_scale makes one for every board spec
    if not config.board_focal:
        return {"applied": False, "why": "off (board_focal)"}
    if not _is_rig(rec):
        return {"applied": False, "why": "not a rig model (each camera's focal length is the mapping's)"}
    if any(c.has_prior_focal_length for c in rec.cameras.values()):
        return {"applied": False, "why": "intrinsics given (a prior focal length): kept"}
    rounds: list[dict[str, Any]] = []
    out: dict[str, Any] = {"applied": False, "adjustments": 0, "rounds": rounds}
    held: dict[str, float] = {}  # image size -> the board's focal length the model holds
    for _ in range(config.board_focal_rounds):
        cameras = {im.name: Camera.from_pycolmap(im) for im in rec.images.values() if im.has_pose}
        start = estimate(detections, cameras, _groups(workspace, sorted(cameras)), spec.board, min_corners=config.min_corners,
                         max_reprojection_px=config.max_reprojection_px)
        fit = rig_board_focal(detections, rec, spec.board, start.mm_per_unit, min_corners=config.min_corners,
                              rotation_sigma_deg=config.board_focal_rotation_deg)
        if fit is None:
            out["why"] = "fewer than two phones of the rig see the board"
            break
        rows, use = [], {}
        for est in fit.focal:
            row = as_record(est)
            if abs(row["change_rel"]) > config.board_focal_max_change:
                row["used"], row["why"] = False, f"{100 * row['change_rel']:+.2f}% from the model's: beyond board_focal_max_change"
            elif not est.sigma_px <= config.board_focal_max_sigma * est.focal_px:
                row["used"], row["why"] = False, f"standard deviation {100 * est.sigma_px / est.focal_px:.2f}%: beyond board_focal_max_sigma"
            else:
                row["used"] = True
                use.update({cid: est.focal_px for cid in est.camera_ids})
            if not row["used"]:
                logger.warning("scale: the board's focal length %s is not used: %s", est.size, row["why"])
            rows.append(row)
        rounds.append({"sizes": rows, "mm_per_unit_fit": fit.mm_per_unit, "rms_weighted": fit.rms_weighted,
                       "view_sigma_px": fit.view_sigma_px, "rotation_moved_deg": fit.rotation_moved_deg})
        if not use or all(abs(r["change_rel"]) < config.board_focal_tol for r in rows if r["used"]):
            break  # nothing to use, or the model already holds the board's focal length
        rounds[-1].update(readjust_with_focal(rec, use, mapper, log_path=workspace.logs_dir / "pycolmap_scale.log"))
        out["adjustments"] += 1
        held.update({r["size"]: r["focal_px"] for r in rows if r["used"]})
    if not held and rounds and any(r["used"] for r in rounds[-1]["sizes"]):  # an earlier run set it: within board_focal_tol
        held = {r["size"]: r["before_px"] for r in rounds[-1]["sizes"] if r["used"]}
    if held:
        out.update(applied=True, focal_px=held, model_px_before={r["size"]: r["before_px"] for r in rounds[0]["sizes"]})
    if out["adjustments"]:
        with atomic_dir(workspace.sparse_model_dir(0)) as tmp:
            rec.write(str(tmp))
        logger.info("scale: the rig adjusted again with the board's focal length %s (was %s; %d adjustments; sparse/0 rewritten)",
                    {k: round(v, 2) for k, v in out["focal_px"].items()}, {k: round(v, 2) for k, v in out["model_px_before"].items()},
                    out["adjustments"])
    return out


def _board(workspace: Workspace, rec: Any, spec: ScaleSpec, config: ScaleConfig, progress: Progress,
           mapper: MapperConfig) -> tuple[float, float, dict[str, Any]]:
    import cv2

    from sfm_face.images import read_image
    from sfm_face.scale.board import Detection, detect, estimate

    assert spec.board is not None  # parse_scale makes one for every board spec
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    detector = cv2.aruco.CharucoDetector(spec.board.board())
    detections = []
    with progress.task("scale: board corners", total=len(names)) as task:
        for name in names:
            ids, px = detect(read_image(workspace.images_dir / name, grayscale=True), spec.board, detector=detector)
            detections.append(Detection(name=name, ids=ids, pixels=px))
            task.advance()
    focal = _board_focal(workspace, rec, detections, spec, config, mapper)
    cameras = {im.name: Camera.from_pycolmap(im, where=str(workspace.sparse_model_dir(0))) for im in rec.images.values() if im.has_pose}
    est = estimate(detections, cameras, _groups(workspace, names), spec.board, min_corners=config.min_corners,
                   max_reprojection_px=config.max_reprojection_px)
    details = {"seen_by": est.seen_by, "views": est.views, "groups": est.groups, "reprojection_px_median": est.reprojection_px_median,
               "corners_found": {d.name: len(d.ids) for d in detections}, "focal": focal}
    return est.mm_per_unit, est.uncertainty_rel, details


def _distance(workspace: Workspace, rec: Any, spec: ScaleSpec) -> tuple[float, float, dict[str, Any]]:
    from sfm_face.scale.sources import phone_distance, resolve_phone

    names = sorted(set(workspace.image_names()) | {im.name for im in rec.images.values()})
    centres = {im.name: np.asarray(im.projection_center(), np.float64) for im in rec.images.values() if im.has_pose}
    a = resolve_phone(spec.a, names, spec=spec.source)
    b = resolve_phone(spec.b, names, spec=spec.source)
    units, spread, how = phone_distance(a, b, centres, spec=spec.source, a=spec.a, b=spec.b)
    return spec.mm / units, spread, {"distance_units": units, **how}


def _known(workspace: Workspace, rec: Any, spec: ScaleSpec, config: ScaleConfig) -> tuple[float, float, dict[str, Any]]:
    from sfm_face.scale.sources import point_from_pixels, read_points

    assert config.points is not None  # ScaleConfig checks it
    path = Path(config.points)
    points = read_points(path)
    cameras = {im.name: Camera.from_pycolmap(im, where=str(workspace.sparse_model_dir(0))) for im in rec.images.values() if im.has_pose}
    xyz, sigma = {}, {}
    for name, value in points.items():
        if isinstance(value, dict):
            xyz[name], sigma[name] = point_from_pixels(name, value, cameras, path=path, max_error_px=config.max_point_reprojection_px)
        else:
            xyz[name], sigma[name] = value, 0.0
    (na, pa), (nb, pb) = xyz.items()
    units = float(np.linalg.norm(pa - pb))
    if units <= 0:
        raise InputError(f"{path}: points {na!r} and {nb!r} are the same point; give two points apart")
    spread = math.sqrt(sigma[na] ** 2 + sigma[nb] ** 2) / units
    return spec.mm / units, spread, {"points": {k: v.tolist() for k, v in xyz.items()}, "distance_units": units,
                                     "points_file": str(path.absolute())}


def remove(workspace: Workspace) -> StageResult:
    """Drop ``WS/scale.json`` (``--scale none``): the model is unscaled again."""
    path = workspace.scale_path
    existed = path.exists()
    path.unlink(missing_ok=True)
    workspace.invalidate_stage(STAGE)
    figures = {"removed": existed}
    workspace.update_report(STAGE, figures)
    return StageResult(stage=STAGE, path=path, figures=figures, ran=existed)


def recorded_config(workspace: Workspace, config: ScaleConfig) -> ScaleConfig | None:
    """``config`` with the spec (and points file) scale.json records when ``config.spec`` is None; None when there is
    nothing to run (no spec and no scale.json)."""
    if config.spec is not None:
        return config
    data = read_scale(workspace)
    if data is None:
        return None
    try:
        spec = parse_scale(str(data.get("source", "")))
    except ConfigError as exc:
        raise InputError(f"{workspace.scale_path}: its source is not a --scale value ({exc}); run `sfm-face scale {workspace.root} SPEC`") from None
    points = (data.get("details") or {}).get("points_file") if spec.kind is ScaleKind.KNOWN else None
    return dataclasses.replace(config, spec=spec, points=points)


def run(workspace: Workspace, config: ScaleConfig, *, overwrite: bool = False, progress: Progress | None = None,
        mapper: MapperConfig | None = None) -> StageResult | None:
    """Write ``WS/scale.json`` from ``config.spec`` (see the module docstring); None when no scale was asked for and none
    is recorded.

    A board in rig mode also fixes the phones' focal length (``ScaleConfig.board_focal``): the rig is adjusted again
    with it (``mapper``'s rig options; None: the defaults) and ``sparse/0`` rewritten in place, before the board is
    measured on it.

    Raises:
        InputError: a board not seen by two views, phones or points not in the model, a bad points file.
        ReconstructionError: fewer than two registered images.
    """
    progress = progress or Progress()
    cfg = recorded_config(workspace, config)
    if cfg is None:
        return None
    spec = cfg.spec
    assert spec is not None  # recorded_config returns a config with a spec
    if spec.kind is ScaleKind.NONE:
        return remove(workspace)
    model_dir = workspace.sparse_model_dir(0)
    rec = workspace.read_sparse_model(min_registered=2, needed_by="the scale")
    inputs = [model_dir] + ([Path(cfg.points)] if cfg.points else [])
    if cfg.points and not Path(cfg.points).is_file():
        raise InputError(f"{cfg.points}: no such points file; give --scale-points P.json with the two points (docs/scale.md)")
    board = spec.kind is ScaleKind.BOARD
    st = workspace.stage(STAGE, cfg, FORMAT, inputs=inputs, after=["mapping"], outputs=[workspace.scale_path],
                         updates=[model_dir] if board else [], overwrite=overwrite)
    if st.current:
        return st.skipped()
    if board:
        mm, unc, details = _board(workspace, rec, spec, cfg, progress, mapper or MapperConfig(rig=True))
    elif spec.kind is ScaleKind.DISTANCE:
        mm, unc, details = _distance(workspace, rec, spec)
    else:
        mm, unc, details = _known(workspace, rec, spec, cfg)
    doc = {"format_version": FORMAT, "mm_per_unit": mm, "source": spec.source, "uncertainty_rel": unc, "frame": "sparse/0",
           "method": str(spec.kind), "details": details}
    workspace.write_json(workspace.scale_path, doc)
    logger.info("scale: %.6g mm per unit (+- %.2f%%) from %s", mm, 100 * unc, spec.source)
    figures: dict[str, Any] = {"mm_per_unit": mm, "source": spec.source, "uncertainty_rel": unc}
    if board:
        figures.update(views=len(details["seen_by"]), corners=sum(g["corners"] for g in details["groups"]),
                       instants=len(details["groups"]), reprojection_px_median=details["reprojection_px_median"],
                       focal_applied=details["focal"]["applied"], focal_adjustments=details["focal"].get("adjustments", 0))
    # sparse/0 as this run leaves it (rewritten when the board fixed the focal length) is what it is current with
    return st.done(figures, extra={"inputs": {workspace.rel(p): workspace.digest(p) for p in inputs}})
