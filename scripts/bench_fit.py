"""Benchmark of `sfm-face fit` against truth (issue 20, docs/fit.md): the template is the ground-truth mesh decimated
to ~1700 faces (Open3D's quadric decimation) and moved by a seeded random smooth field
(`sfm_face.synthetic.deform.smooth_field`: 2% RMS of the diagonal plus a rotation up to 8 degrees, a scale within
8%, a shift up to 3%), so each template vertex's true position is its decimated position. It is fitted to

- ``gt``: the ground-truth mesh with Gaussian noise on its vertices (``--noise``, a share of the diagonal), and
- ``ws``: a workspace's reconstructed mesh (``--workspace WS``, e.g. `sfm-face demo -o WS` for the sample head;
  ``--spot-workspace WS`` for Spot, `sfm-face synth cow.obj -o CAP` then `sfm-face run CAP/images -o WS`):
  the truth is then carried into the workspace's frame through the capture's ground truth (the rest pose, the
  similarity of the true camera centres onto the reconstructed ones, orientation.json), so the error includes the
  reconstruction's own and that alignment's; only the
  fitted-surface-to-scan distance is exact there. Both are over the vertices the scan covers (matched in the
  refinement and off the scan's open rim: the phones' side of the head; the share is printed as ``cov%``).

Landmarks: the sample head's 11 named vertices; on Spot, 12 vertices by farthest-point sampling from the top
(names lm00..lm11). The scan's landmarks are their true positions (on the noisy scan: with the noise).
Printed per subject and seed: mean and 90th-percentile distance of the fitted vertices to their true positions
(% of the ground truth's diagonal; after the morph alone too), the landmark residuals, accuracy90 of the fitted
vertices to the scan surface (%), refinement steps and the time of the morph + refinement.

    python scripts/bench_fit.py                     # sample head and Spot, seeds 0 1 2, noise 0.1%
    python scripts/bench_fit.py --subjects sample --seeds 0 --workspace /tmp/demo
    python scripts/bench_fit.py --track 6           # the deforming head tracked over 6 instants (rest to open)
    python scripts/bench_fit.py --track-videos WS --track-gt CAP/gt --seeds 0   # `fit --frames` on a rig reconstruction

``--track-videos WS``: the 4D part end to end on a reconstruction of a deforming video capture (`sfm-face synth
head.obj --videos --deform jaw,ears -o CAP`, then `sfm-face run CAP/videos/phone*.mp4 -o WS --mode rig`): the template
(the head's ground truth decimated and moved by the seed's smooth field) and its landmarks that the motion does not move
(8 of 11: not the chin, not the ears) at their true places are written as files and `sfm-face fit WS --template T.obj --landmarks L.json --no-texture --frames` runs
on them; each frame ``WS/fit/frames/frame_NNNN.obj`` is compared with the truth at its instant,
``deform_sample_head(rest vertices, t, config)`` at the instant's true time (the capture's clock: phone 1's frame
times in ``gt/subject_poses.json``, interpolated as the resampled image was), carried into the model frame by the
similarity of the true camera centres in the subject frame onto the reconstructed ones (Umeyama), refined by
:func:`still_surface_alignment` (``--track-align surface``, the default: the workspace's mesh laid onto the still parts
of the true rest surface; ``cameras``: the camera centres alone, whose similarity carries the reconstruction's focal
length error), and ``orientation.json``; the given landmarks sit in the same place. Nothing else is given (no masks, no
cameras): the alignment uses the true camera centres and the true rest surface. Per instant it also prints the cloud's
median distance on the jaw to the truth at that instant and at rest, and on the still parts (``jaw@t%``, ``jaw@0%``,
``still%``), and with ``--flow-weight W`` (the tracking's image correspondences, ``FramesConfig.flow.weight``; 0: off)
the instant's flow targets and their seconds (``flow#``, ``flow s``); ``--track-before`` tracks as before 2026-12-24 night
(``frames.TRACK_BEFORE``: one refinement an instant, no rotations, no sliding term); ``--photo KEY=VALUE ...`` sets the
tracking's photometric term (``sfm_face.fit.photo.PhotoConfig``; ``--photo weight=0``: the tracking by geometry alone),
``--track-set KEY=VALUE ...`` the tracking's (``sfm_face.fit.track.TrackConfig``: ``order=forward rest_moving=0`` for the
tracking before 2026-12-25's outward order; ``coarse.spring=3`` sets a field of a refinement), and each seed's line gives the
tracking stage's seconds. Per instant it also prints p90 over the seen template vertices of the jaw, of the ears and of the
still parts (``jaw90%``, ``ears90%``, ``still90%``), and per seed the worst and mean p90 and the instants within 1.5%. The bench writes into WS (the fit, the clouds,
the frames): give it a copy of a workspace you want to keep as it is.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

REPO = Path(__file__).resolve().parents[1]
SPOT = REPO.parent / "shared" / "data" / "spot_cow" / "cow.obj"


def ground_truth(subject: str) -> tuple[NDArray[np.float64], NDArray[np.int64], dict[str, NDArray[np.float64]] | None]:
    """(V, 3) vertices, (F, 3) triangles and the named landmark points (None for Spot) of a subject."""
    import open3d as o3d

    from sfm_face.synthetic.mesh import load_mesh
    from sfm_face.synthetic.sample import make_sample_head

    if subject == "sample":
        with tempfile.TemporaryDirectory() as tmp:
            obj = make_sample_head(tmp)
            mesh = load_mesh(obj)
            lm = json.loads((Path(tmp) / "landmarks.json").read_text())
        named = {k: mesh.vertices[v] for k, v in lm.items()}
    else:
        mesh = load_mesh(SPOT)
        named = None
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles))
    m.merge_close_vertices(1e-9)  # the UV seam's copies
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices), np.asarray(m.triangles, np.int64), named


def make_template(vertices: NDArray[np.float64], triangles: NDArray[np.int64], named: dict[str, NDArray[np.float64]] | None,
                  faces: int) -> tuple[NDArray[np.float64], NDArray[np.int64], dict[str, int]]:
    """The decimated ground truth (the template's true positions), its triangles and its landmark vertices."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    dec = m.simplify_quadric_decimation(faces)
    tv, tf = np.asarray(dec.vertices), np.asarray(dec.triangles, np.int64)
    if named is not None:
        return tv, tf, {k: int(np.argmin(np.linalg.norm(tv - p, axis=1))) for k, p in named.items()}
    idx = [int(np.argmax(tv[:, 1]))]
    d = np.linalg.norm(tv - tv[idx[0]], axis=1)
    for _ in range(11):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(tv - tv[idx[-1]], axis=1))
    return tv, tf, {f"lm{k:02d}": i for k, i in enumerate(idx)}


def align_truth(truth: NDArray[np.float64], workspace: Path, gt_dir: Path) -> NDArray[np.float64]:
    """(V, 3) the truth (in the mesh file's frame) in the workspace's model frame: the capture's rest pose
    (``gt/mesh_subject.ply`` -> ``mesh_world.ply``), the similarity of the ground-truth camera centres onto the
    reconstructed ones (Umeyama; as `sfm-face evaluate`), then ``orientation.json``'s ``model_from_colmap``."""
    import open3d as o3d

    from sfm_face.evaluate.poses import poses_from_reconstruction, read_gt_poses
    from sfm_face.geometry import frame
    from sfm_face.geometry.transforms import umeyama
    from sfm_face.workspace import Workspace

    ws = Workspace(workspace)
    est = poses_from_reconstruction(ws.read_sparse_model())
    gt = {Path(k).name: v for k, v in read_gt_poses(gt_dir).items()}
    names = sorted(n for n in est if Path(n).name in gt)
    s, R, t = umeyama(np.array([gt[Path(n).name].centre for n in names]), np.array([est[n].centre for n in names]))  # colmap_from_world
    subj = np.asarray(o3d.io.read_triangle_mesh(str(gt_dir / "mesh_subject.ply")).vertices)
    world = np.asarray(o3d.io.read_triangle_mesh(str(gt_dir / "mesh_world.ply")).vertices)
    s0, R0, t0 = umeyama(subj, world)  # world_from_subject (rigid)
    in_colmap = s * (s0 * truth @ R0.T + t0) @ R.T + t
    model_from_colmap = frame.load(ws) or frame.Similarity.identity()
    return model_from_colmap.apply(in_colmap)


def bench(subject: str, seed: int, noise: float, faces: int, workspace: Path | None, config: Any,
          gt_dir: Path | None = None) -> list[dict[str, float | str | int]]:
    from sfm_face.fit.stage import distance_to_surface, fit_mesh
    from sfm_face.fit.template import Template
    from sfm_face.synthetic.deform import smooth_field

    gv, gf, named = ground_truth(subject)
    tv, tf, lms = make_template(gv, gf, named, faces)
    diag = float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))
    template = Template(vertices=smooth_field(tv, amplitude=0.02, seed=seed), triangles=tf, landmarks=lms, source=f"{subject}-gt",
                        landmarks_source="bench")
    scans: list[tuple[str, NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], float]] = []
    rng = np.random.default_rng([seed, 7])
    scans.append(("gt", gv + rng.normal(0.0, noise * diag, gv.shape), gf, tv, diag))
    if workspace is not None:  # a reconstruction of this subject (`sfm-face demo` / `synth` + `run`)
        from sfm_face.surface.poisson import read_mesh_ply
        from sfm_face.surface.stage import latest_mesh
        from sfm_face.workspace import Workspace

        ws = Workspace(workspace)
        mesh_file = latest_mesh(ws)
        if mesh_file is None:
            raise SystemExit(f"{workspace}: no mesh; run `sfm-face demo -o {workspace}` first")
        rec = read_mesh_ply(mesh_file)
        truth = align_truth(tv, workspace, gt_dir or workspace / "capture" / "gt")
        scale = float(np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))) / float(np.linalg.norm(tv.max(axis=0) - tv.min(axis=0)))
        scans.append(("ws", rec.vertices, rec.triangles, truth, diag * scale))
    rows: list[dict[str, float | str | int]] = []
    for kind, sv, sf, truth, d in scans:
        targets = {n: truth[i] for n, i in lms.items()}
        res = fit_mesh(template, sv, sf, targets, config=config)
        # on a reconstruction only the side the phones see has a scan: measure the covered vertices there
        on = res.covered if kind == "ws" else np.ones(len(truth), bool)
        err = np.linalg.norm(res.vertices - truth, axis=1)[on] / d
        err_all = np.linalg.norm(res.vertices - truth, axis=1) / d  # every vertex: a set the fit does not choose
        err0 = np.linalg.norm(res.morphed - truth, axis=1)[on] / d
        acc = distance_to_surface(res.vertices, sv, sf)[on] / d
        lres = np.array(list(res.landmark_residuals.values())) / d
        rows.append({"subject": subject, "scan": kind, "seed": seed, "faces": len(tf), "mean_pct": 100 * err.mean(),
                     "p90_pct": 100 * np.percentile(err, 90),
                     "p90_all_pct": 100 * np.percentile(err_all, 90), "morph_p90_pct": 100 * np.percentile(err0, 90),
                     "lm_mean_pct": 100 * lres.mean(), "lm_max_pct": 100 * lres.max(), "acc90_pct": 100 * np.percentile(acc, 90),
                     "steps": res.refined.iterations, "seconds": res.seconds, "cov_pct": 100 * on.mean()})
    return rows


def bench_track(seed: int, instants: int, noise: float, faces: int) -> list[tuple[float, float, float]]:
    """The 4D part on the deforming sample head (`synth --deform jaw,ears`'s motion): per instant from rest to fully
    open, the scan is the moved ground truth with noise; the template is fitted to the first instant (landmarks) and
    tracked (`sfm_face.fit.track`). Returns (time, p90 %, mean %) of the vertex error per instant; the truth is the
    decimated mesh moved by the same pure function of (vertex, time)."""
    from sfm_face.fit.stage import fit_mesh
    from sfm_face.fit.template import Template
    from sfm_face.fit.track import track
    from sfm_face.synthetic.deform import DeformConfig, DeformPart, deform_sample_head, smooth_field

    gv, gf, named = ground_truth("sample")
    tv, tf, lms = make_template(gv, gf, named, faces)
    diag = float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))
    motion = DeformConfig(parts=(DeformPart.JAW, DeformPart.EARS))
    times = np.linspace(0.0, motion.period_s / 2, instants)
    rng = np.random.default_rng([seed, 11])
    scans = [(deform_sample_head(gv, float(t), motion) + rng.normal(0.0, noise * diag, gv.shape), gf) for t in times]
    template = Template(vertices=smooth_field(tv, amplitude=0.02, seed=seed), triangles=tf, landmarks=lms, source="sample-gt",
                        landmarks_source="bench")
    first = fit_mesh(template, scans[0][0], gf, {n: tv[i] for n, i in lms.items()})
    rows = []
    for t, x in zip(times, track(first.vertices, tf, scans), strict=True):
        e = np.linalg.norm(x - deform_sample_head(tv, float(t), motion), axis=1) / diag
        rows.append((float(t), 100 * float(np.percentile(e, 90)), 100 * float(e.mean())))
    return rows


def _instant_truth_times(keyframes: dict[str, Any], gt_dir: Path, names: list[str]) -> list[float]:
    """The capture's world time of each instant (phone 1's frame, interpolated to the resampled instant)."""
    poses = json.loads((gt_dir / "subject_poses.json").read_text())["phones"]
    by_name = {k["name"]: k for k in keyframes["keyframes"]}
    out = []
    for name in names:
        phone, info = sorted(by_name[name]["phones"].items())[0]
        t = float(poses[phone][int(info["frame_index"])]["world_time_s"])
        if info.get("resampled"):
            t += float(info["alpha"]) * (float(poses[phone][int(info["other_index"])]["world_time_s"]) - t)
        out.append(t)
    return out


def seen_vertices(truth_vertices: NDArray[np.float64], triangles: NDArray[np.int64], gt_dir: Path, deformed_gt: NDArray[np.float64],
                  cameras: list[Any], min_phones: int = 2) -> NDArray[np.bool_]:
    """(V,) the template vertices whose true position (subject frame) ``min_phones`` of ``cameras`` see at that instant:
    in the image, facing the phone and not hidden by the deformed ground truth (``deformed_gt``)."""
    from sfm_face.fit.nonrigid import vertex_normals
    from sfm_face.synthetic.mesh import load_mesh
    from sfm_face.synthetic.render import RenderConfig, RenderScene, visibility

    scene = RenderScene(load_mesh(gt_dir / "mesh_subject.ply"), RenderConfig(), backdrop=None)
    scene.set_subject_vertices(deformed_gt)
    scene.set_pose(np.eye(4))
    vis = visibility(truth_vertices, vertex_normals(truth_vertices, triangles), cameras, scene, rel_eps=0.01)
    return vis.sum(axis=1) >= min_phones


def still_surface_alignment(points: NDArray[np.float64], truth: NDArray[np.float64], triangles: NDArray[np.int64],
                            still: NDArray[np.bool_], diagonal: float, iterations: int = 40) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Similarity ``truth_from_points`` = (c, Q, q) that lays ``points`` (the workspace's mesh, carried into the truth's frame
    by the camera centres) onto the parts of the truth that do not move (``still``: (V,) of the truth's vertices).

    Trimmed point-to-point ICP with scale (Besl & McKay 1992; each step Umeyama 1991) from the identity onto the still
    vertices and their faces' centroids, the trimming distance 3% -> 0.5% of ``diagonal``; deterministic (KD-tree, no
    threads). The reconstruction fixes the subject only up to a similarity, and its cameras fix one that carries the
    model's own error: a focal length x% long shrinks the subject against its cameras (docs/rig.md), so the camera centres
    place the truth up to 2.6% of the diagonal and 6% of scale off the subject's surface (the rig workspaces of
    docs/fit.md); this is the subject's own gauge, found on the mesh (not on the fit) and over the parts that stay still.
    """
    from scipy.spatial import cKDTree

    from sfm_face.geometry.transforms import umeyama

    faces = triangles[still[triangles].all(axis=1)]
    target = np.concatenate([truth[still], truth[faces].mean(axis=1)])
    tree = cKDTree(target)
    c, Q, q = 1.0, np.eye(3), np.zeros(3)
    for k in range(iterations):
        x = c * points @ Q.T + q
        d, nn = tree.query(x)
        keep = d < diagonal * max(0.03 * 0.8**k, 0.005)
        if keep.sum() < 10:
            break
        c, Q, q = umeyama(points[keep], target[nn[keep]])
    return c, Q, q


def bench_track_videos(workspace: Path, gt_dir: Path, seed: int, faces: int, level: int | None,
                       align: str = "surface", flow_weight: float | None = None, before: bool = False,
                       photo: dict[str, Any] | None = None, track: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """`sfm-face fit WS --frames` on a rig reconstruction of the deforming head, per instant against the truth (module
    docstring). Returns one row per instant: its true time, p90 / mean vertex error over the vertices 2+ phones see at
    that instant (:func:`seen_vertices`) and p90 over all (% of the diagonal), p90 of the first fit held still (not
    tracked) over the same vertices, the seen and matched shares, the cloud's points and seconds."""
    import dataclasses

    from scipy.spatial import cKDTree

    from sfm_face.dense.ply import read_points_ply
    from sfm_face.evaluate.poses import poses_from_reconstruction
    from sfm_face.evaluate.rig import load_rig_ground_truth
    from sfm_face.fit import frames as frames_stage
    from sfm_face.fit.stage import FitConfig, distance_to_surface
    from sfm_face.fit.stage import run as fit_run
    from sfm_face.geometry import frame
    from sfm_face.geometry.transforms import umeyama
    from sfm_face.synthetic.deform import DeformConfig, DeformPart, deform_sample_head, smooth_field
    from sfm_face.synthetic.mesh import load_mesh
    from sfm_face.workspace import Workspace

    gv, gf, named = ground_truth("sample")
    tv, tf, lms = make_template(gv, gf, named, faces)
    diag = float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))
    rendered = np.asarray(load_mesh(gt_dir / "mesh_subject.ply").vertices, np.float64)  # the truth's own vertices, for visibility
    deform = json.loads((gt_dir / "deform.json").read_text())
    motion = DeformConfig(parts=tuple(DeformPart(p) for p in deform["parts"]), jaw_deg=deform["jaw_deg"], ear_deg=deform["ear_deg"],
                          period_s=deform["period_s"])
    ws = Workspace(workspace)
    keyframes = json.loads(ws.keyframes_path.read_text())
    rec = ws.read_sparse_model()
    est = poses_from_reconstruction(rec)
    truth = load_rig_ground_truth(gt_dir, keyframes, num_samples=100)
    names = sorted(n for n in est if n in truth.cameras)
    s, R, t = umeyama(np.array([truth.cameras[n].centre for n in names]), np.array([est[n].centre for n in names]))  # colmap_from_subject
    model_from_colmap = frame.load(ws) or frame.Similarity.identity()
    c, Q, q = 1.0, np.eye(3), np.zeros(3)  # subject_from_reconstruction after the camera centres: identity for "cameras"
    rest_faces = np.asarray(load_mesh(gt_dir / "mesh_subject.ply").triangles, np.int64)
    far = rendered - deform_sample_head(rendered, motion.period_s / 2, motion)  # the motion at its widest
    moving = np.linalg.norm(far, axis=1) > 1e-3 * diag
    jaw_only = dataclasses.replace(motion, parts=(DeformPart.JAW,))
    jaw_part = np.linalg.norm(rendered - deform_sample_head(rendered, motion.period_s / 2, jaw_only), axis=1) > 1e-3 * diag
    if align == "surface":
        from sfm_face.surface.poisson import read_mesh_ply
        from sfm_face.surface.stage import latest_mesh

        mesh_file = latest_mesh(ws)
        if mesh_file is None:
            raise SystemExit(f"{workspace}: no mesh to align the truth on; run `sfm-face run ... --until mesh` first")
        near_moving = cKDTree(rendered[moving]).query(rendered)[0] < 0.03 * diag  # the mesh there blurs the instants
        mesh_in_subject = ((model_from_colmap.inverse().apply(read_mesh_ply(mesh_file).vertices) - t) @ R) / s
        c, Q, q = still_surface_alignment(mesh_in_subject, rendered, rest_faces, ~near_moving, diag)

    def in_model(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return model_from_colmap.apply(s * ((x - q) @ Q / c) @ R.T + t)

    instants = list(frames_stage.rig_instants(ws, rec))
    times = _instant_truth_times(keyframes, gt_dir, instants)
    scale = s * model_from_colmap.s / c
    tmp = Path(tempfile.mkdtemp(prefix="bench_track_"))
    moved = smooth_field(tv, amplitude=0.02, seed=seed)
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in moved] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in tf]
    (tmp / "template.obj").write_text("\n".join(lines) + "\n")
    (tmp / "template.landmarks.json").write_text(json.dumps(lms))
    at_first = deform_sample_head(tv, times[0], motion)
    tv_moving = np.linalg.norm(tv - deform_sample_head(tv, motion.period_s / 2, motion), axis=1) > 1e-3 * diag  # the template's parts
    tv_jaw = np.linalg.norm(tv - deform_sample_head(tv, motion.period_s / 2, jaw_only), axis=1) > 1e-3 * diag
    parts = {"jaw": tv_jaw, "ears": tv_moving & ~tv_jaw, "still": ~tv_moving}
    first = in_model(at_first)
    # the landmarks the motion leaves where they are: the workspace's mesh is made from every instant, so where the jaw
    # and the ears move it holds none of them (given there, the chin and the ears bend the morph: 4.8% p90 on seed 0)
    still = {k: i for k, i in lms.items() if np.linalg.norm(at_first[i] - tv[i]) < 1e-9}
    (tmp / "lm.json").write_text(json.dumps({k: first[i].tolist() for k, i in still.items()}))
    fcfg = FitConfig(template=str(tmp / "template.obj"), landmarks=str(tmp / "lm.json"), texture=None)
    cfg = frames_stage.FramesConfig(track=frames_stage.TRACK_BEFORE) if before else frames_stage.FramesConfig()
    if level is not None:
        cfg = dataclasses.replace(cfg, dense=dataclasses.replace(cfg.dense, level=level))
    if flow_weight is not None:
        cfg = dataclasses.replace(cfg, flow=dataclasses.replace(cfg.flow, weight=flow_weight))
    if photo:
        cfg = dataclasses.replace(cfg, photo=dataclasses.replace(cfg.photo, **photo))
    if track:  # TrackConfig fields; "coarse.spring=3" or "refine.slide=3" set a field of its refinements
        tcfg = cfg.track
        for key, value in track.items():
            outer, _, inner = key.partition(".")
            tcfg = dataclasses.replace(tcfg, **{outer: dataclasses.replace(getattr(tcfg, outer), **{inner: value}) if inner else value})
        cfg = dataclasses.replace(cfg, track=tcfg)
    with ws.lock():
        fit_run(ws, fcfg)
        clouds, tracked = frames_stage.run(ws, cfg)
    doc = json.loads((ws.fit_frames_dir / "frames.json").read_text())
    fitted = np.array([ln.split()[1:4] for ln in ws.fitted_mesh_path.read_text().splitlines() if ln.startswith("v ")], np.float64)
    rows = []
    for name, t_true in zip(instants, times, strict=True):
        if name not in doc["frames"]:
            continue
        x = np.array([ln.split()[1:4] for ln in ws.fit_frame_path(name).read_text().splitlines() if ln.startswith("v ")], np.float64)
        at_t = deform_sample_head(tv, t_true, motion)
        e = np.linalg.norm(x - in_model(at_t), axis=1) / (diag * scale)
        cams = [truth.cameras[n] for n in truth.instants[name]]
        on = seen_vertices(at_t, tf, gt_dir, deform_sample_head(rendered, t_true, motion), cams)
        cf = clouds.figures["instants"][name]
        # the instant's cloud against the truth at that instant and at rest, over its points on the jaw and on the still parts
        pts = read_points_ply(ws.instant_cloud_path(name))
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
        in_truth = c * (((xyz - t) @ R) / s) @ Q.T + q
        moved = deform_sample_head(rendered, t_true, motion)
        d_t = distance_to_surface(in_truth, moved, rest_faces) / diag
        d_rest = distance_to_surface(in_truth, rendered, rest_faces) / diag
        _, nearest = cKDTree(moved).query(in_truth)
        on_jaw, on_still = jaw_part[nearest], ~moving[nearest]
        held = np.linalg.norm(fitted - in_model(at_t), axis=1)[on] / (diag * scale)  # the first fit, not tracked
        part_p90 = {f"p90_{k}": 100 * float(np.percentile(e[on & m], 90)) if (on & m).any() else float("nan") for k, m in parts.items()}
        rows.append({"seed": seed, "instant": name, "t": t_true, "p90_seen": 100 * np.percentile(e[on], 90), **part_p90,
                     "p90_held": 100 * np.percentile(held, 90),
                     "mean_seen": 100 * e[on].mean(), "p90_all": 100 * np.percentile(e, 90), "seen": 100 * on.mean(),
                     "matched": 100 * np.mean(doc["frames"][name]["matched_vertices"]), "points": cf["points"], "seconds": cf["seconds"],
                     "flow_targets": doc["frames"][name].get("flow", {}).get("targets", 0),
                     "flow_s": doc["frames"][name].get("flow", {}).get("seconds", 0.0),
                     "cloud_jaw_t": 100 * float(np.median(d_t[on_jaw])) if on_jaw.any() else float("nan"),
                     "cloud_jaw_rest": 100 * float(np.median(d_rest[on_jaw])) if on_jaw.any() else float("nan"),
                     "cloud_still": 100 * float(np.median(d_t[on_still])) if on_still.any() else float("nan"),
                     "tracking_s": float(tracked.figures.get("seconds_tracking") or 0.0), "gauge_scale": c, "gauge_shift_pct": 100 * float(np.linalg.norm(q)) / diag,
                     "gauge_deg": float(np.degrees(np.arccos(np.clip((np.trace(Q) - 1) / 2, -1.0, 1.0))))})
    return rows


def _photo_settings(items: list[str] | None) -> dict[str, Any] | None:
    """``KEY=VALUE`` strings -> PhotoConfig (or TrackConfig) fields (numbers as numbers, ``none`` as None, true / false as bools)."""
    if not items:
        return None
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        if value.lower() == "none":
            out[key] = None
        elif value.lower() in ("true", "false"):
            out[key] = value.lower() == "true"
        else:
            try:
                out[key] = int(value)
            except ValueError:
                try:
                    out[key] = float(value)
                except ValueError:
                    out[key] = value
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", nargs="+", default=["sample", "spot"], choices=["sample", "spot"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--noise", type=float, default=0.001, help="vertex noise on the ground-truth scan, share of the diagonal")
    ap.add_argument("--faces", type=int, default=1700, help="faces of the decimated template")
    ap.add_argument("--workspace", type=Path, default=None, help="also fit to this workspace's mesh (the sample head's demo)")
    ap.add_argument("--spot-workspace", type=Path, default=None,
                    help="also fit to this reconstruction of Spot (`sfm-face synth cow.obj -o CAP`, `sfm-face run CAP/images -o WS`)")
    ap.add_argument("--spot-gt", type=Path, default=None, help="the Spot capture's gt/ (default: SPOT_WORKSPACE/capture/gt)")
    ap.add_argument("--spring", type=float, default=None, help="the springs' weight (default: NonrigidConfig's)")
    ap.add_argument("--slide", type=float, default=None,
                    help="the weight of the tangential displacement from the morph (default: NonrigidConfig's; 0: the fit before it)")
    ap.add_argument("--track", type=int, default=0, metavar="N", help="instead: track the deforming sample head over N instants")
    ap.add_argument("--track-videos", type=Path, nargs="+", default=None, metavar="WS",
                    help="instead: `fit --frames` on these rig workspaces of deforming captures (one per seed, in --seeds order)")
    ap.add_argument("--track-gt", type=Path, nargs="+", default=None, metavar="GT", help="their captures' gt/ folders (same order)")
    ap.add_argument("--frames-level", type=int, default=None, help="the per-instant clouds' pyramid level (default: FramesConfig's)")
    ap.add_argument("--flow-weight", type=float, default=None,
                    help="the tracking's image correspondences' weight (FramesConfig.flow.weight; 0: off; default: FramesConfig's)")
    ap.add_argument("--photo", nargs="+", default=None, metavar="KEY=VALUE",
                    help="with --track-videos: the photometric term's settings (sfm_face.fit.photo.PhotoConfig fields, e.g. weight=0 "
                         "for the tracking without it; default: FramesConfig's)")
    ap.add_argument("--track-set", nargs="+", default=None, metavar="KEY=VALUE",
                    help="with --track-videos: the tracking's settings (sfm_face.fit.track.TrackConfig fields, e.g. order=forward for the "
                         "tracking from the first instant, passes=2, rest_moving=0; coarse.spring=3 for a field of a refinement; "
                         "default: FramesConfig's)")
    ap.add_argument("--track-before", action="store_true",
                    help="with --track-videos: the tracking before 2026-12-24 night (sfm_face.fit.frames.TRACK_BEFORE), for a paired comparison")
    ap.add_argument("--track-align", choices=["surface", "cameras"], default="surface",
                    help="where the truth (and the given landmarks) sit in the workspace: the camera centres' similarity refined on the "
                         "still parts of the workspace's mesh (surface), or the camera centres' alone (cameras: the figures before)")
    args = ap.parse_args(argv)
    from sfm_face.fit.nonrigid import NonrigidConfig

    if args.track_videos:
        gts = args.track_gt or [w.parent / w.name.replace("ws", "cap") / "gt" for w in args.track_videos]
        print(f"{'seed':>4} {'instant':15} {'t s':>5} {'p90%':>6} {'mean%':>6} {'p90all%':>7} {'held%':>6} {'seen%':>5} {'match%':>6} "
              f"{'points':>6} {'cloud s':>7} {'jaw@t%':>6} {'jaw@0%':>6} {'still%':>6} {'flow#':>5} {'flow s':>6} {'jaw90%':>6} {'ears90%':>7} "
              f"{'still90%':>8}")
        worst = 0.0
        for seed, ws, gt in zip(args.seeds, args.track_videos, gts, strict=False):
            rows = bench_track_videos(ws, gt, seed, args.faces, args.frames_level, args.track_align, args.flow_weight, args.track_before,
                                      _photo_settings(args.photo), _photo_settings(args.track_set))
            if rows:
                print(f"   {seed} gauge ({args.track_align}): the truth moved from the camera centres' place by scale {rows[0]['gauge_scale']:.4f}, "
                      f"{rows[0]['gauge_deg']:.2f} deg, {rows[0]['gauge_shift_pct']:.2f}% of the diagonal; tracking {rows[0]['tracking_s']:.1f} s "
                      f"for {len(rows)} instants", flush=True)
            for r in rows:
                worst = max(worst, r["p90_seen"])
                print(f"{r['seed']:>4} {r['instant']:15} {r['t']:5.2f} {r['p90_seen']:6.3f} {r['mean_seen']:6.3f} {r['p90_all']:7.3f} "
                      f"{r['p90_held']:6.3f} {r['seen']:5.1f} {r['matched']:6.1f} {r['points']:>6} {r['seconds']:7.1f} "
                      f"{r['cloud_jaw_t']:6.2f} {r['cloud_jaw_rest']:6.2f} {r['cloud_still']:6.2f} {r['flow_targets']:>5} {r['flow_s']:6.2f} "
                      f"{r['p90_jaw']:6.2f} {r['p90_ears']:7.2f} {r['p90_still']:8.2f}", flush=True)
            if rows:
                p90 = [r["p90_seen"] for r in rows]
                print(f"   {seed} worst {max(p90):.3f}%, mean {np.mean(p90):.3f}%, {sum(p <= 1.5 for p in p90)} of {len(p90)} instants <= 1.5%",
                      flush=True)
        print(f"bound: p90 <= 1.5% at every instant (over the vertices 2+ phones see at that instant); worst {worst:.3f}%")
        return 0

    if args.track:
        print(f"{'seed':>4} {'t s':>5} {'p90%':>6} {'mean%':>6}")
        for seed in args.seeds:
            for t, p90, mean in bench_track(seed, args.track, args.noise, args.faces):
                print(f"{seed:>4} {t:5.2f} {p90:6.3f} {mean:6.3f}", flush=True)
        print("bound: p90 <= 1.5% at every instant")
        return 0

    weights = {k: v for k, v in (("spring", args.spring), ("slide", args.slide)) if v is not None}
    config = NonrigidConfig(**weights)
    if "spot" in args.subjects and not SPOT.exists():
        print(f"{SPOT}: not found; run with --subjects sample", file=sys.stderr)
        return 2
    head = f"{'subject':8} {'scan':4} {'seed':>4} {'faces':>5} {'mean%':>6} {'p90%':>6} {'p90all%':>7} {'morph90%':>8} {'lm mean%':>8} {'lm max%':>7} " \
           f"{'acc90%':>6} {'cov%':>5} {'steps':>5} {'s':>5}"
    print(head)
    t0 = time.perf_counter()
    for subject in args.subjects:
        for seed in args.seeds:
            ws = args.workspace if subject == "sample" else args.spot_workspace
            for r in bench(subject, seed, args.noise, args.faces, ws, config, args.spot_gt if subject == "spot" else None):
                print(f"{r['subject']:8} {r['scan']:4} {r['seed']:>4} {r['faces']:>5} {r['mean_pct']:6.3f} {r['p90_pct']:6.3f} {r['p90_all_pct']:7.3f} "
                      f"{r['morph_p90_pct']:8.3f} {r['lm_mean_pct']:8.3f} {r['lm_max_pct']:7.3f} {r['acc90_pct']:6.3f} {r['cov_pct']:5.1f} "
                      f"{r['steps']:>5} {r['seconds']:5.2f}", flush=True)
    print(f"bounds: p90 <= 1%, acc90 <= 0.5%, time <= 10 s for ~1700 faces; total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
