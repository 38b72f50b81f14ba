#!/usr/bin/env python
"""Metric scale against the truth (issue 16, part 3): board, phone distance and `sfm-face measure` on Spot.

    python scripts/bench_scale.py [--rows stills,videos,spot] [--seeds 0,1,2] [--out bench_scale] [--size 960x540]
        [--no-board-focal]

Rows (each run renders its own capture with ``seed``: the phones' heights and the sensor noise change):

- ``stills``: the sample head in the barn, 4 phones 960x540 (the demo's rig), a ChArUco board
  ``charuco,5,7,40,30,DICT_5X5_100`` beside it (`synth --board`); sparse, then ``--scale board:...`` and
  ``--scale distance:phone1,phone4,D`` with D the GT distance of the two phones.
- ``videos``: the same head turning before 4 static phones, 640x360, 2 s at 15 fps, the board
  ``charuco,5,7,45,34,DICT_4X4_50`` standing with the phones; `sfm-face run --until sparse` (rig mode), then the
  board (one estimate per instant; it first fixes the rig's focal length and adjusts the rig again, rewriting sparse/0:
  ``--no-board-focal`` measures the model as mapped) and the distance of phone1 and phone4 (per instant, folders).
  A capture already in OUT is not rendered again, and a workspace already mapped starts again from its mapped model
  (``videos_SEED_mapped``), so ``--no-board-focal`` and the default compare on the same model.
- ``spot``: the Spot benchmark capture of tests/test_dense_spot.py (4 phones 960x540, no board), `sfm-face run
  --scale distance:phone1,phone4,D --until mesh` (Spot read as metres: D in mm), then `sfm-face measure`: its box
  against the GT mesh's box, and against the box of the GT surface seen by 2+ phones (the back of the cow is
  seen by none); the same mesh's box in the GT world (brought there by the camera centres' similarity: no turn of the
  model frame against the GT axes) and what `measure` says the cameras support (``coverage``).
- ``spot_ring``: the same with 15 phones on a 280-degree arc (20 degrees apart), distance phone1-phone15, GT masks
  given (`--subject auto` wants sparse points every phone sees: none on a ring): a capture that sees the cow's extent
  on every axis, for the 1% bound on the box.

``--size WxH`` sets the spot rows' image size (default 960x540, qHD; ``1920x1080`` is what the phones film, FHD video):
the capture and workspace folders of another size get ``_WxH`` after the row's name (``spot_ring_1920x1080_0``).

Truth: the true millimetres per unit of sparse/0 are the scale of the similarity from the estimated camera
centres to the GT ones (Umeyama), times the scene's mm per unit (1000); in rig mode the similarity of each
instant's four cameras to the static phones, averaged. The error is ``estimate / truth - 1``. A second truth,
the scale of the reconstructed structure (:func:`structure_truth`: the sparse points on the subject fitted onto
the GT surface by a similarity ICP), tells the board's error from the reconstruction's own: where the mapping got
a focal length wrong, the structure is scaled against the cameras' layout, and the board measures the structure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from sfm_face.evaluate.poses import poses_from_reconstruction, read_gt_poses
from sfm_face.geometry.transforms import umeyama
from sfm_face.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
SPOT = REPO.parent / "shared" / "data" / "spot_cow" / "cow.obj"
MM_PER_UNIT = 1000.0
SPOT_SIZE = (960, 540)  # the spot rows' image size (--size)


def truth_stills(ws: Workspace, gt_dir: Path) -> float:
    est = poses_from_reconstruction(ws.read_sparse_model())
    gt = read_gt_poses(gt_dir)
    names = sorted(est)
    s, _, _ = umeyama(np.array([est[n].centre for n in names]), np.array([gt[n].centre for n in names]))
    return s * MM_PER_UNIT


def truth_rig(ws: Workspace, gt_dir: Path) -> float:
    est = poses_from_reconstruction(ws.read_sparse_model())
    gt = read_gt_poses(gt_dir)  # the static phones: phoneK.png
    by_instant: dict[str, list[str]] = {}
    for name in est:
        by_instant.setdefault(name.split("/", 1)[1], []).append(name)
    scales = []
    for names in by_instant.values():
        if len(names) >= 3:
            names = sorted(names)
            s, _, _ = umeyama(np.array([est[n].centre for n in names]), np.array([gt[n.split("/")[0] + ".png"].centre for n in names]))
            scales.append(s)
    return float(np.mean(scales)) * MM_PER_UNIT


def structure_truth(ws: Workspace, init: tuple[float, np.ndarray, np.ndarray], vertices: np.ndarray, triangles: np.ndarray,
                    iterations: int = 20) -> float:
    """The scale of the reconstructed *structure*: a similarity ICP (Umeyama on closest points) of the sparse points on
    the subject onto the GT surface, from the camera-centre similarity ``init``; times the scene's mm per unit.

    The camera-centre truth measures the phones' layout; a focal length the mapping got wrong (rig mode: one focal for
    all phones) scales the structure against that layout, and the board, standing by the subject, measures the
    structure. This truth tells the two apart."""
    import open3d as o3d

    rec = ws.read_sparse_model()
    pts = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    lo, hi = vertices.min(0), vertices.max(0)
    margin = 0.05 * float(np.linalg.norm(hi - lo))
    s, R, t = init
    for _ in range(iterations):
        p = s * pts @ R.T + t
        inside = np.all((p >= lo - margin) & (p <= hi + margin), axis=1)
        q = scene.compute_closest_points(o3d.core.Tensor(p[inside].astype(np.float32)))["points"].numpy().astype(np.float64)
        d = np.linalg.norm(p[inside] - q, axis=1)
        keep = d <= max(3.0 * float(np.median(d)), 1e-12)
        s, R, t = umeyama(pts[inside][keep], q[keep])
    return s * MM_PER_UNIT


def _init_stills(ws: Workspace, gt_dir: Path) -> tuple[float, np.ndarray, np.ndarray]:
    est = poses_from_reconstruction(ws.read_sparse_model())
    gt = read_gt_poses(gt_dir)
    names = sorted(est)
    return umeyama(np.array([est[n].centre for n in names]), np.array([gt[n].centre for n in names]))


def _mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)


def gt_distance_mm(gt_dir: Path, a: str = "phone1.png", b: str = "phone4.png") -> float:
    gt = read_gt_poses(gt_dir)
    return float(np.linalg.norm(gt[a].centre - gt[b].centre)) * MM_PER_UNIT


BOARD_FOCAL = True  # --no-board-focal: the board measures the model as mapped (the shared focal length not fixed by it)


def _scale(ws: Workspace, spec: str) -> dict:
    from sfm_face import scale

    result = scale.run(ws, scale.ScaleConfig(spec=scale.parse_scale(spec), board_focal=BOARD_FOCAL), overwrite=True)
    assert result is not None
    return json.loads(ws.scale_path.read_text())


def row_stills(out: Path, seed: int) -> dict:
    from sfm_face import sparse
    from sfm_face.config import SparseConfig
    from sfm_face.demo import DemoConfig
    from sfm_face.scale import parse_board
    from sfm_face.synthetic.board import BoardConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.stills import render_stills

    spec = "charuco,5,7,40,30,DICT_5X5_100"
    cfg = DemoConfig().stills
    cfg = dataclasses.replace(cfg, seed=seed, rig=dataclasses.replace(cfg.rig, seed=seed), board=BoardConfig(spec=parse_board(spec)))
    cap = render_stills(make_sample_head(out / "head"), out / f"stills_{seed}", cfg)
    ws = Workspace(out / f"stills_{seed}_ws")
    t0 = time.perf_counter()
    sparse.run(cap / "images", ws, SparseConfig())
    t1 = time.perf_counter()
    truth = truth_stills(ws, cap / "gt")
    board = _scale(ws, f"board:{spec}")
    t2 = time.perf_counter()
    dist = _scale(ws, f"distance:phone1,phone4,{gt_distance_mm(cap / 'gt'):.3f}")
    structure = structure_truth(ws, _init_stills(ws, cap / "gt"), *_mesh(cap / "gt" / "mesh_world.ply"))
    return {"row": "stills", "seed": seed, "board_err_pct": 100 * (board["mm_per_unit"] / truth - 1),
            "board_vs_structure_pct": 100 * (board["mm_per_unit"] / structure - 1), "structure_vs_cameras_pct": 100 * (structure / truth - 1),
            "board_unc_pct": 100 * board["uncertainty_rel"], "views": len(board["details"]["seen_by"]),
            "distance_err_pct": 100 * (dist["mm_per_unit"] / truth - 1), "sparse_s": t1 - t0, "scale_s": t2 - t1}


def row_videos(out: Path, seed: int) -> dict:
    from sfm_face import pipeline
    from sfm_face.scale import parse_board
    from sfm_face.synthetic.board import BoardConfig
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.video import VideoConfig, render_videos

    spec = "charuco,5,7,45,34,DICT_4X4_50"
    cfg = VideoConfig(rig=PhoneRigConfig(num_phones=4, width=640, height=360, height_jitter=0.05, seed=seed), duration_s=2.0, fps=15.0,
                      max_offset_s=0.5, seed=seed, board=BoardConfig(spec=parse_board(spec)))
    cap = out / f"videos_{seed}"
    if not (cap / "gt" / "board.json").exists():
        render_videos(make_sample_head(out / "head"), cap, cfg)
    ws = Workspace(out / f"videos_{seed}_ws")
    mapped = out / f"videos_{seed}_mapped"  # sparse/0 as the mapping left it: the board (board_focal) rewrites sparse/0
    t0 = time.perf_counter()
    pcfg = dataclasses.replace(pipeline.PipelineConfig(), until=pipeline.Stage.SPARSE)
    if mapped.is_dir() and (ws.root / "manifests" / "mapping.json").exists():
        shutil.copytree(mapped, ws.sparse_model_dir(0), dirs_exist_ok=True)  # --reuse: from the same mapped model
    else:
        pipeline.run(sorted((cap / "videos").glob("*.mp4")), ws, pcfg)
        shutil.copytree(ws.sparse_model_dir(0), mapped, dirs_exist_ok=True)
    t1 = time.perf_counter()
    focal_mapped = float(np.mean([c.params[0] for c in ws.read_sparse_model().cameras.values()]))
    board = _scale(ws, f"board:{spec}")  # first: with board_focal it adjusts the rig again, and the truths are of that model
    t2 = time.perf_counter()
    truth = truth_rig(ws, cap / "gt")
    dist = _scale(ws, f"distance:phone1,phone4,{gt_distance_mm(cap / 'gt'):.3f}")
    from sfm_face.evaluate.rig import load_rig_ground_truth

    rig = load_rig_ground_truth(cap, ws.read_json(ws.keyframes_path) or {}, num_samples=100)
    est = poses_from_reconstruction(ws.read_sparse_model())
    names = sorted(set(est) & set(rig.cameras))
    init = umeyama(np.array([est[n].centre for n in names]), np.array([rig.cameras[n].centre for n in names]))
    structure = structure_truth(ws, init, rig.surface.vertices, rig.surface.triangles)
    focal_gt = read_gt_poses(cap / "gt")["phone1.png"].K[0, 0]
    focal = float(np.mean([c.params[0] for c in ws.read_sparse_model().cameras.values()]))
    return {"row": "videos", "seed": seed, "mode": ws.read_report().get("stages", {}).get("pipeline", {}).get("mode"),
            "board_err_pct": 100 * (board["mm_per_unit"] / truth - 1), "board_unc_pct": 100 * board["uncertainty_rel"],
            "board_vs_structure_pct": 100 * (board["mm_per_unit"] / structure - 1), "structure_vs_cameras_pct": 100 * (structure / truth - 1),
            "focal_mapped_err_pct": 100 * (focal_mapped / focal_gt - 1), "focal_err_pct": 100 * (focal / focal_gt - 1),
            "focal_applied": board["details"]["focal"]["applied"],
            "instants": len(board["details"]["groups"]), "views": len(board["details"]["seen_by"]),
            "distance_err_pct": 100 * (dist["mm_per_unit"] / truth - 1), "distance_unc_pct": 100 * dist["uncertainty_rel"],
            "run_s": t1 - t0, "scale_s": t2 - t1}


def row_spot(out: Path, seed: int, *, phones: int = 4, arc: float = 90.0, name: str = "spot", gt_masks: bool = False) -> dict:
    from sfm_face import dense, measure, pipeline, scale, sparse
    from sfm_face import surface as surface_stage
    from sfm_face.config import SparseConfig
    from sfm_face.evaluate.masks import write_gt_masks
    from sfm_face.geometry import frame
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.stills import StillsConfig, render_stills

    width, height = SPOT_SIZE
    cfg = StillsConfig(rig=PhoneRigConfig(width=width, height=height, num_phones=phones, arc_deg=arc, seed=seed), seed=seed)
    size_tag = "" if SPOT_SIZE == (960, 540) else f"_{width}x{height}"
    name = f"{name}{size_tag}"
    cap = out / f"{name}_{seed}"
    if not (cap / "gt" / "images.txt").exists():
        render_stills(SPOT, cap, cfg)
    ws = Workspace(out / f"{name}_{seed}_ws")
    spec = f"distance:phone1,phone{phones},{gt_distance_mm(cap / 'gt', b=f'phone{phones}.png'):.3f}"
    pcfg = dataclasses.replace(pipeline.PipelineConfig(), until=pipeline.Stage.MESH, scale=scale.ScaleConfig(spec=scale.parse_scale(spec)))
    t0 = time.perf_counter()
    if gt_masks:  # the stages one by one, the GT silhouettes as the masks ("GT masks given")
        sparse.run(cap / "images", ws, SparseConfig())
        write_gt_masks(ws, cap)
        scale.run(ws, scale.ScaleConfig(spec=scale.parse_scale(spec)))
        dense.run(ws, dense.DenseConfig())
        surface_stage.run(ws, surface_stage.MeshConfig())
    else:
        pipeline.run([cap / "images"], ws, pcfg)
    t1 = time.perf_counter()
    truth = truth_stills(ws, cap / "gt")
    mm = json.loads(ws.scale_path.read_text())["mm_per_unit"]
    fig = measure.run(ws, measure.MeasureConfig())
    import open3d as o3d

    gt_v = np.asarray(o3d.io.read_triangle_mesh(str(cap / "gt" / "mesh_world.ply")).vertices) * MM_PER_UNIT
    gt_box = gt_v.max(0) - gt_v.min(0)
    vis = np.load(cap / "gt" / "visibility.npz")
    seen = vis["points_in_world"][vis["visible"].sum(1) >= 2] * MM_PER_UNIT
    seen_box = seen.max(0) - seen.min(0)
    box = np.asarray(fig["box_size"])
    # the same mesh in the GT world (model frame -> sparse/0 -> GT by the camera centres' similarity): what the surface
    # adds or misses, without the model frame's turn against the GT axes (a box is not rotation-invariant)
    v, _ = _mesh(Path(fig["mesh"]))
    s_gt, R_gt, t_gt = _init_stills(ws, cap / "gt")
    v_gt = (s_gt * frame.in_colmap(ws, v) @ R_gt.T + t_gt) * MM_PER_UNIT
    box_gt_frame = v_gt.max(0) - v_gt.min(0)
    cov = fig["coverage"] or {}
    return {"row": name, "seed": seed, "size": [width, height], "phones": phones, "arc_deg": arc, "given": "GT masks" if gt_masks else "nothing (auto masks)", "scale_err_pct": 100 * (mm / truth - 1), "frame": fig["frame"],
            "box_mm": box.round(1).tolist(), "gt_box_mm": gt_box.round(1).tolist(), "seen_box_mm": seen_box.round(1).tolist(),
            "box_err_pct": (100 * (box / gt_box - 1)).round(2).tolist(), "box_vs_seen_pct": (100 * (box / seen_box - 1)).round(2).tolist(),
            "box_in_gt_frame_err_pct": (100 * (box_gt_frame / gt_box - 1)).round(2).tolist(),
            "gt_lo_hi_mm": [gt_v.min(0).round(1).tolist(), gt_v.max(0).round(1).tolist()],
            "mesh_in_gt_lo_hi_mm": [v_gt.min(0).round(1).tolist(), v_gt.max(0).round(1).tolist()],
            "unsupported_axes": cov.get("unsupported_axes"), "seen_area_share": round(cov.get("seen_area_share", float("nan")), 4),
            "unseen_extent_share": cov.get("unseen_extent_share"),
            "area_cm2": round(fig["area"], 1), "watertight": fig["watertight"], "run_s": t1 - t0}


RING_PHONES, RING_ARC_DEG = 15, 280.0  # 20 degrees apart. Seed 0: 10 phones on 270 degrees (30 apart) mapped into a broken ring
# (scale -37%); 13 on 240: z -5% (the rear's dense points stop short); 17 on 320: the model's +Z (the phones' mean direction)
# hardly defined, x +18% along the model's axes (docs/scale.md)


def row_spot_ring(out: Path, seed: int) -> dict:
    """Spot filmed from around: 15 phones on a 280-degree arc, 20 degrees apart, so every side of the cow that bounds its
    box is seen by two phones or more (its rear by the last two on each side); the gap of 80 degrees behind keeps a
    forward direction for the model frame (a closed ring has no mean direction). GT masks given: `--subject auto` finds the subject where
    every phone looks, and no point is seen by phones on opposite sides (docs/subject.md)."""
    return row_spot(out, seed, phones=RING_PHONES, arc=RING_ARC_DEG, name="spot_ring", gt_masks=True)


ROWS = {"stills": row_stills, "videos": row_videos, "spot": row_spot, "spot_ring": row_spot_ring}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", default="stills,videos,spot")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", type=Path, default=Path("bench_scale"))
    ap.add_argument("--size", default="960x540", help="the spot rows' image size WxH (960x540: qHD; 1920x1080: a phone's FHD video)")
    ap.add_argument("--no-board-focal", action="store_true", help="the board does not fix the rig's focal length (the state before)")
    args = ap.parse_args()
    global BOARD_FOCAL, SPOT_SIZE
    BOARD_FOCAL = not args.no_board_focal
    w, h = (int(v) for v in args.size.lower().split("x"))
    SPOT_SIZE = (w, h)
    logging.basicConfig(level=logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.rows.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            r = ROWS[name](args.out, seed)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)
            results.append(r)
    (args.out / "bench_scale.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
