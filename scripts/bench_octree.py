"""Poisson octree depth sweep: seconds, peak memory, size and (with --gt) accuracy/completeness per depth.

Usage::

    .venv/bin/python scripts/bench_octree.py WS_OR_PLY [--depths 5 6 7 8 9 10 11 12] [--gt MESH_OR_GT_DIR] [--out DIR]
    .venv/bin/python scripts/bench_octree.py --synthetic 1000000 --depths 10     # the 1M-point speed check

Each depth runs in its own subprocess so that the peak resident memory of the C++ solver is
measured (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of the child, minus its value after the
cloud is loaded). A workspace input is meshed exactly as `sfm-face mesh` would (cloud choice, crop,
trimming); a PLY is meshed as is (its normals are used) and cropped to its robust bounds. With
``--gt``, the mesh is aligned to the ground truth (a workspace: similarity of camera centres,
Umeyama 1991, to ``gt/images.txt``; a PLY: assumed in the GT frame) and scored: accuracy = 90%
quantile of the distances of 200k area-uniform mesh samples to the GT mesh, completeness = share of
GT samples seen by >= 2 cameras within 0.6% of the GT diagonal, spurious = share of mesh area further
than 2% of the diagonal. Writes ``octree.csv`` and ``octree.png`` (time and accuracy vs depth).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import sfm_face  # noqa: F401 - import before pycolmap (zlib / OpenCV PNG clash)

REPO = Path(__file__).resolve().parents[1]


def _worker(cloud_npz: str, depth: int, out_ply: str, cfg_json: str) -> None:
    import resource

    from sfm_face.config import config_from_dict
    from sfm_face.surface import MeshConfig, mesh_from_cloud, write_mesh_ply

    with np.load(cloud_npz, allow_pickle=False) as d:
        pts, nrm = d["points"], d["normals"]
        lo, hi = d["lo"], d["hi"]
        col = d["colours"] if "colours" in d.files else None
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cfg = config_from_dict(MeshConfig, {**json.loads(cfg_json), "octree_depth": depth})
    t0 = time.perf_counter()
    mesh, counts = mesh_from_cloud(pts, nrm, col, cfg, box=(lo, hi))
    secs = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    write_mesh_ply(Path(out_ply), mesh)
    print(json.dumps({"seconds": secs, "peak_mib": (peak - base) / 1024.0, "vertices": len(mesh.vertices),
                      "faces": len(mesh.triangles), "poisson_faces": counts["poisson_triangles"],
                      "thinned_points": counts.get("thinned_points", 0)}))


def _prepare(source: str, synthetic: int, tmp: Path) -> tuple[Path, object | None, Path | None]:
    """Write the cloud to mesh into tmp/cloud.npz; returns it, the workspace (or None) and the gt (demo gt dir or head mesh)."""
    from sfm_face.surface import MeshConfig
    from sfm_face.surface.cloud import (
        crop,
        load_cloud,
        read_cloud_ply,
        subject_box,
    )
    from sfm_face.workspace import Workspace

    cfg = MeshConfig()
    ws = None
    if synthetic:
        from sfm_face.synthetic.mesh import load_mesh, sample_surface
        from sfm_face.synthetic.sample import make_sample_head

        head_path = make_sample_head(tmp / "head")
        head = load_mesh(head_path)
        s = sample_surface(head, synthetic, seed=0)
        rng = np.random.default_rng(0)
        pts = s.points + rng.normal(0, 2e-4, s.points.shape)  # 0.2 mm noise on a 25 cm head
        cloud_pts, cloud_nrm, col = pts, s.normals, s.albedo.astype(np.float64)
        lo, hi = pts.min(0), pts.max(0)
    else:
        path = Path(source)
        if path.is_dir():
            ws = Workspace(path)
            rec = ws.read_sparse_model() if (ws.sparse_model_dir(0) / "images.bin").exists() else None
            cloud, cams = load_cloud(ws, cfg, rec)
        else:
            cloud, cams = read_cloud_ply(path), None
        lo, hi = subject_box(cloud.points, cams, cfg)
        sub = crop(cloud, lo, hi)
        cloud_pts, cloud_nrm, col = sub.points, sub.normals, sub.colours
    arrays = {"points": cloud_pts, "normals": cloud_nrm, "lo": lo, "hi": hi}
    if col is not None:
        arrays["colours"] = col
    np.savez(tmp / "cloud.npz", **arrays)
    gt_dir = ws.root / "capture" / "gt" if ws is not None and (ws.root / "capture" / "gt").is_dir() else None  # type: ignore[attr-defined]
    if synthetic:
        gt_dir = Path(head_path)  # the sampled head mesh itself: accuracy of the 1M-point mesh
    return tmp / "cloud.npz", ws, gt_dir


def _score(mesh_ply: Path, gt: Path, ws: object | None) -> dict[str, float]:
    import open3d as o3d
    import pycolmap

    from sfm_face.evaluate.poses import poses_from_reconstruction, read_gt_poses, umeyama
    from sfm_face.evaluate.surface import apply_similarity, distances_to_mesh, load_surface_gt
    from sfm_face.surface import read_mesh_ply

    m = read_mesh_ply(mesh_ply)
    if gt.is_dir():
        g = load_surface_gt(gt)
        gv, gtri, gpts = g.vertices, g.triangles, g.points[g.visible.sum(1) >= 2]
    else:
        gm = read_mesh_ply(gt)
        gv, gtri = gm.vertices, gm.triangles
        o = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(gv), o3d.utility.Vector3iVector(gtri.astype(np.int32)))
        gpts = np.asarray(o.sample_points_uniformly(100_000).points)
    v = m.vertices
    if ws is not None and gt.is_dir():
        rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))  # type: ignore[attr-defined]
        est = poses_from_reconstruction(rec)
        gtp = {Path(k).name: p for k, p in read_gt_poses(gt).items()}
        names = sorted(n for n in est if Path(n).name in gtp)
        s, R, t = umeyama(np.array([est[n].centre for n in names]), np.array([gtp[Path(n).name].centre for n in names]))
        v = apply_similarity(v, s, R, t)
    diag = float(np.linalg.norm(gv.max(0) - gv.min(0)))
    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(m.triangles.astype(np.int32)))
    d = distances_to_mesh(np.asarray(om.sample_points_uniformly(200_000).points), gv, gtri)
    dg = distances_to_mesh(gpts, v, m.triangles)
    return {"accuracy90_rel": float(np.quantile(d, 0.9) / diag), "completeness": float(np.mean(dg < 0.006 * diag)),
            "spurious_area": float(np.mean(d > 0.02 * diag))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("source", nargs="?", default="", help="workspace folder or oriented PLY cloud")
    ap.add_argument("--depths", type=int, nargs="+", default=[5, 6, 7, 8, 9, 10, 11, 12])
    ap.add_argument("--gt", type=Path, default=None, help="GT mesh or gt/ folder of `sfm-face synth` (default: WS/capture/gt of a demo workspace)")
    ap.add_argument("--synthetic", type=int, default=0, help="mesh N points sampled on the procedural head instead (speed check)")
    ap.add_argument("--config", default="{}", help="JSON of MeshConfig overrides")
    ap.add_argument("--out", type=Path, default=REPO / "work" / "bench_octree", help="folder of octree.csv and octree_depths.png (copy the PNG to docs/img/)")
    args = ap.parse_args()
    if not args.source and not args.synthetic:
        ap.error("give a workspace or PLY, or --synthetic N")
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        cloud, ws, demo_gt = _prepare(args.source, args.synthetic, tmp)
        gt = args.gt or demo_gt
        npts = int(np.load(cloud)["points"].shape[0])
        print(f"{npts} points; depths {args.depths}; gt {gt}")
        for depth in args.depths:
            ply = tmp / f"d{depth}.ply"
            res = subprocess.run([sys.executable, __file__, "--worker", str(cloud), str(depth), str(ply), args.config],
                                 capture_output=True, text=True, check=False)
            if res.returncode != 0:
                print(f"depth {depth}: failed\n{res.stderr[-2000:]}")
                continue
            row = {"depth": depth, "points": npts, **json.loads(res.stdout.strip().splitlines()[-1])}
            if gt is not None:
                row.update(_score(ply, gt, ws))
            rows.append(row)
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    if not rows:
        return
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "octree_synthetic" if args.synthetic else "octree"
    with open(args.out / f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _plot(rows, args.out / f"{stem}_depths.png")
    hdr = f"{'depth':>5} {'seconds':>8} {'peak MiB':>9} {'vertices':>9} {'faces':>9}" + (f" {'acc90 %diag':>11} {'complete %':>10} {'spurious %':>10}" if gt else "")
    print(hdr)
    for r in rows:
        line = f"{r['depth']:>5} {r['seconds']:>8.2f} {r['peak_mib']:>9.0f} {r['vertices']:>9} {r['faces']:>9}"
        if gt:
            line += f" {100 * r['accuracy90_rel']:>11.3f} {100 * r['completeness']:>10.1f} {100 * r['spurious_area']:>10.2f}"
        print(line)
    print(f"wrote {args.out / (stem + '.csv')} and {args.out / (stem + '_depths.png')}")


def _plot(rows: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = [r["depth"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(d, [r["seconds"] for r in rows], "o-", color="C0")
    ax.set_xlabel("octree depth")
    ax.set_ylabel("Poisson + trim seconds", color="C0")
    if "accuracy90_rel" in rows[0]:
        ax2 = ax.twinx()
        ax2.plot(d, [100 * r["accuracy90_rel"] for r in rows], "s--", color="C1")
        ax2.set_ylabel("accuracy 90% (% of GT diagonal)", color="C1")
    ax.set_title("screened Poisson vs octree depth")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _worker(sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5])
    else:
        main()
