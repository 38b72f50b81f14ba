#!/usr/bin/env python
"""Benchmark the texture stage on captures with ground truth: the figures of issue 16, part 1.

    python scripts/bench_texture.py demo spot [--work /tmp/bench_texture] [--runs 3] [--set KEY=VALUE ...]
    python scripts/bench_texture.py spot:1 spot:2 spot-auto:0 spot-auto:1 spot-auto:2   # other renders; nothing given
    python scripts/bench_texture.py WS [WS ...]          # workspaces that hold capture/gt, a mesh and sparse/0
    python scripts/bench_texture.py WS --pair docs/img/texture_pair.png   # photo 2 | textured model | atlas
    python scripts/bench_texture.py WS [WS ...] --mesh-set hull=false   # mesh the workspaces again with a MeshConfig setting first
    python scripts/bench_texture.py WS [WS ...] --held-out   # also each view textured from the other views only

``demo`` is the demo capture (`sfm-face demo`: the sample head, 4 phones 960x540, every stage to the mesh);
``spot`` is ../shared/data/spot_cow in the same rig with its GT silhouettes given as the user's masks (`sfm-face run
IMAGES --subject masks:DIR --until mesh`: sparse, subject, the cameras refined on it, dense, mesh; before 2026-12-25 it
was sparse, the masks put in ``WS/masks``, dense and mesh, which skipped the subject stage and the refinement: no
product path does); ``spot:SEED`` is that rig
rendered with another seed (the phones' heights, the sensor noise) and ``spot-auto:SEED`` the same render with nothing
given (`sfm-face run IMAGES --until mesh`: the subject stage's own masks). Each is built once under ``--work`` and reused. On each, :func:`sfm_face.texture.texture_mesh` textures the workspace's mesh from its
registered images (the library form of ``sfm-face texture``) and the script prints:

* PSNR (dB) of the textured mesh re-rendered from every input camera against that photo, inside the subject's
  GT silhouette where the mesh is hit (per view; mean and min); and the same over the pixels whose ray meets a face
  from its front (what a single-sided glTF viewer draws; the rest look into the mesh through a hole in it); and over
  the rim (those pixels within ``RIM_PX`` of the silhouette's border), with the rim's share of the squared error;
* the share of faces no view sees and of faces left grey (neither seen nor reached by the colour diffusion);
* atlas fill (share of texels the surface reads, ``texture.quality.atlas_fill``), number of charts;
* seam visibility: mean RGB jump (8-bit levels) across the chart borders in the atlas, before and after the
  colour levelling (``texture.quality.seam_jump``);
* the seconds of ``texture_mesh`` (per run; ``--runs`` repeats it: results are identical, times vary with load);
* with ``--held-out``: each view's PSNR (same mask) when the mesh is textured from the *other* views only: the
  re-rendered views above are the texture's own inputs, so a texture that favours each view's own pixels at its own
  pixel centres scores there without being any better from a new viewpoint; this figure is what a new one sees.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import sfm_face  # noqa: F401 - before pycolmap (zlib / PNG writer clash)
from sfm_face.evaluate.masks import gt_silhouettes
from sfm_face.geometry import frame
from sfm_face.surface import read_mesh_ply
from sfm_face.surface.stage import latest_mesh
from sfm_face.texture import TextureConfig, load_views, psnr, render_textured, texture_mesh
from sfm_face.texture.bake import raycasting_scene
from sfm_face.texture.quality import atlas_fill, seam_jump
from sfm_face.texture.render import render_view
from sfm_face.texture.stage import workspace_views
from sfm_face.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
RIM_PX = 3.0  # the rim: silhouette pixels within this many pixels of its border (distance transform)


def build(name: str, work: Path) -> Path:
    """The workspace of a named capture under ``work`` (made once: capture, sparse, [masks,] dense, mesh).

    ``demo``; ``spot`` (GT masks given as the user's, ``--subject masks:DIR``) or ``spot:SEED`` (the same rig rendered
    with another seed: the phones' heights and the sensor noise change; ``spot`` is ``spot:0``); ``spot-auto:SEED`` (that render with nothing given: `sfm-face run
    IMAGES --until mesh`, the subject stage's own masks).
    """
    from sfm_face.subject.config import SubjectConfig, SubjectMode

    base, _, seed_text = name.partition(":")
    seed = int(seed_text or 0)
    root = work / (name if not seed_text else f"{base}_{seed}")
    ws = Workspace(root)
    if (root / "mesh").is_dir() and latest_mesh(ws) is not None and (root / "capture" / "gt").is_dir():
        return root
    if name == "demo":
        from sfm_face import demo
        from sfm_face.pipeline import Stage

        cfg = demo.DemoConfig()
        demo.run(ws, dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, until=Stage.MESH)))
    elif base in ("spot", "spot-auto"):
        from sfm_face import pipeline
        from sfm_face.synthetic.camera import PhoneRigConfig
        from sfm_face.synthetic.stills import StillsConfig, render_stills

        cap = render_stills(REPO.parent / "shared" / "data" / "spot_cow" / "cow.obj", root / "capture",
                            StillsConfig(rig=PhoneRigConfig(width=960, height=540, num_phones=4, seed=seed), seed=seed))
        run_cfg = dataclasses.replace(pipeline.PipelineConfig(), until=pipeline.Stage.MESH)
        if base == "spot":  # the GT silhouettes given as the user's masks: `sfm-face run IMAGES --subject masks:DIR`
            masks = cap / "gt_masks"
            masks.mkdir(exist_ok=True)
            for image, hit in gt_silhouettes(cap / "gt").items():
                cv2.imwrite(str(masks / f"{image}.png"), hit.astype(np.uint8) * 255)
            run_cfg = dataclasses.replace(run_cfg, subject=SubjectConfig(mode=SubjectMode.MASKS, masks_dir=str(masks)))
        pipeline.run([cap / "images"], ws, run_cfg)
    else:
        raise SystemExit(f"{name}: not a workspace and not one of demo, spot, spot:SEED, spot-auto:SEED")
    return root


def held_out(root: Path, cfg: TextureConfig) -> dict[str, float]:
    """{view: PSNR (dB) of the mesh textured from every other view, rendered from this one} (mask as in :func:`figures`)."""
    import pycolmap

    ws = Workspace(root)
    mesh = read_mesh_ply(latest_mesh(ws))  # type: ignore[arg-type]
    vertices = frame.in_colmap(ws, mesh.vertices)
    views = workspace_views(ws, pycolmap.Reconstruction(str(ws.sparse_model_dir(0))), vertices, cfg)
    sil = gt_silhouettes(root / "capture" / "gt")
    out = {}
    for k, v in enumerate(views):
        model = texture_mesh(vertices, mesh.triangles, [u for j, u in enumerate(views) if j != k], cfg)
        img, hit = render_textured(model.vertices, model.triangles, model.corner_uvs, model.texture, v)
        out[v.name] = psnr(img, v.rgb, hit & sil[v.name])
    return out


def figures(root: Path, cfg: TextureConfig) -> dict[str, Any]:
    """Texture the workspace's mesh once and measure it (see module docstring)."""
    import pycolmap

    ws = Workspace(root)
    mesh = read_mesh_ply(latest_mesh(ws))  # type: ignore[arg-type]
    mesh = dataclasses.replace(mesh, vertices=frame.in_colmap(ws, mesh.vertices))  # WS/mesh is in the model frame: back to the cameras'
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    views = workspace_views(ws, rec, mesh.vertices, cfg)  # the masks as the texture stage takes them
    t0 = time.perf_counter()
    model = texture_mesh(mesh.vertices, mesh.triangles, views, cfg)
    seconds = time.perf_counter() - t0
    sil = gt_silhouettes(root / "capture" / "gt")
    scene = raycasting_scene(model.vertices, model.triangles)
    per_view, front_view, back_share, rim_view, rim_sse = {}, {}, {}, {}, {}
    for v in views:
        r = render_view(model.vertices, model.triangles, model.corner_uvs, model.texture, v, scene=scene)
        img, hit = r.image, r.hit
        per_view[v.name] = psnr(img, v.rgb, hit & sil[v.name])
        inner = cv2.distanceTransform(sil[v.name].astype(np.uint8), cv2.DIST_L2, 5)
        rim = hit & sil[v.name] & (inner <= RIM_PX)
        rim_view[v.name] = psnr(img, v.rgb, rim)
        sq = ((img - v.rgb) ** 2).sum(-1)
        rim_sse[v.name] = float(sq[rim].sum() / max(sq[hit & sil[v.name]].sum(), 1e-30))
        front = r.front & sil[v.name]
        front_view[v.name] = psnr(img, v.rgb, front)
        back_share[v.name] = 1.0 - front.sum() / max((hit & sil[v.name]).sum(), 1)
    fig = model.figures
    out = {
        "workspace": str(root),
        "faces": len(model.triangles),
        "psnr_db": per_view,
        "psnr_mean_db": float(np.mean(list(per_view.values()))),
        "psnr_min_db": float(np.min(list(per_view.values()))),
        "psnr_front_db": front_view,
        "psnr_front_mean_db": float(np.mean(list(front_view.values()))),
        "backfacing_share": back_share,
        "psnr_rim_db": rim_view,
        "rim_sse_share": rim_sse,
        "unseen_share": fig["faces_unseen_share"],
        "grey_share": (fig["faces"] - fig["faces_seen"] - fig["faces_filled"]) / fig["faces"],
        "atlas_fill": fig["atlas_fill"] if "atlas_fill" in fig else atlas_fill(model.corner_uvs, model.texture.shape[0]),
        "texture_size": model.texture.shape[0],
        "charts": fig.get("charts", len(model.triangles)),
        "seam_jump_before": fig.get("seam_jump_before", float("nan")),
        "seam_jump_after": fig["seam_jump_after"] if "seam_jump_after" in fig else seam_jump(model.texture, model.triangles, model.corner_uvs),
        "seconds": seconds,
    }
    return out


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, 3) vertices, (F, 3) triangles and (F, 3, 2) corner UVs of an OBJ of triangles (``f v/vt[/vn]``)."""
    rows: dict[str, list[list[str]]] = {"v": [], "vt": [], "f": []}
    for line in path.read_text(encoding="ascii").splitlines():
        key, _, rest = line.partition(" ")
        if key in rows:
            rows[key].append(rest.replace("/", " ").split())
    f = np.array(rows["f"], np.int64) - 1
    f = f.reshape(len(f), 3, -1)
    vt = np.array(rows["vt"], np.float64)
    return np.array(rows["v"], np.float64), f[:, :, 0], vt[f[:, :, 1]]


def pair_png(root: Path, out: Path, view: int = 1, height: int = 320) -> None:
    """The photo of registered image ``view`` (sorted by name), the stage's textured model (``WS/texture/model.obj`` +
    ``model.png``) rendered from its camera, and the atlas itself, side by side."""
    import cv2
    import pycolmap

    ws = Workspace(root)
    vertices, triangles, uvs = read_obj(ws.texture_dir / "model.obj")
    vertices = frame.in_colmap(ws, vertices)
    atlas = cv2.imread(str(ws.texture_dir / "model.png"))[:, :, ::-1].astype(np.float32) / 255.0
    v = load_views(ws.images_dir, pycolmap.Reconstruction(str(ws.sparse_model_dir(0))))[view]
    img, hit = render_textured(vertices, triangles, uvs, atlas, v)
    ys, xs = np.nonzero(hit)
    m = 20
    y0, y1, x0, x1 = max(ys.min() - m, 0), min(ys.max() + m, v.height), max(xs.min() - m, 0), min(xs.max() + m, v.width)
    tiles = [v.rgb[y0:y1, x0:x1], img[y0:y1, x0:x1], atlas]
    tiles = [cv2.resize(t, (round(t.shape[1] * height / t.shape[0]), height), interpolation=cv2.INTER_AREA) for t in tiles]
    page = (np.clip(np.hstack(tiles), 0, 1) * 255 + 0.5).astype(np.uint8)[:, :, ::-1]
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), page, [cv2.IMWRITE_PNG_COMPRESSION, 9])  # full colour: a 256-colour palette turned the pink nose brown
    print(f"wrote {out}: {v.name}, the textured model rendered from it, the {atlas.shape[0]} px atlas")


def _overrides(pairs: list[str], cls: type, flag: str) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> the fields of the config class ``cls`` they set (VALUE read as JSON, else kept as text)."""
    known = {f.name for f in fields(cls)}
    out: dict[str, Any] = {}
    for kv in pairs:
        key, val = kv.split("=", 1)
        if key not in known:
            raise SystemExit(f"{flag} {key}: not a {cls.__name__} field ({', '.join(sorted(known))})")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = val
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("captures", nargs="+", help="demo, spot, spot:SEED, spot-auto:SEED, or workspace folders")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_texture"), help="where demo and spot are built")
    ap.add_argument("--runs", type=int, default=1, help="texture each capture this many times (times vary, figures not)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="TextureConfig field (JSON value; repeatable)")
    ap.add_argument("--mesh-set", action="append", default=[], metavar="KEY=VALUE",
                    help="MeshConfig field (JSON value; repeatable): mesh each workspace again with it first (in place, "
                         "`sfm-face mesh --overwrite`; e.g. hull=false for the mesh before the silhouettes' step)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--held-out", action="store_true", help="also texture from all views but one and render that one (per view)")
    ap.add_argument("--pair", type=Path, help="only write this PNG from the first workspace's WS/texture outputs: photo 2, the "
                    "textured model rendered from its camera, the atlas (docs/img/texture_pair.png)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    from sfm_face.surface import MeshConfig

    cfg = replace(TextureConfig(), **_overrides(args.set, TextureConfig, "--set"))
    mesh_over = _overrides(args.mesh_set, MeshConfig, "--mesh-set")
    if args.pair:
        pair_png(Path(args.captures[0]), args.pair)
        return
    rows = []
    for name in args.captures:
        root = Path(name) if Path(name).is_dir() else build(name, args.work)
        if args.mesh_set:
            from sfm_face import surface as surface_stage

            surface_stage.run(Workspace(root), replace(MeshConfig(), **mesh_over), overwrite=True)
        for run in range(args.runs):
            f = figures(root, cfg)
            f["capture"], f["run"] = name, run + 1
            rows.append(f)
            views = " / ".join(f"{v:.2f}" for v in f["psnr_db"].values())
            front = " / ".join(f"{v:.2f}" for v in f["psnr_front_db"].values())
            back = " / ".join(f"{100 * v:.0f}%" for v in f["backfacing_share"].values())
            rim = " / ".join(f"{v:.1f} dB, {100 * f['rim_sse_share'][k]:.0f}%" for k, v in f["psnr_rim_db"].items())
            print(f"{name} run {run + 1}: PSNR {f['psnr_mean_db']:.2f} dB mean, {f['psnr_min_db']:.2f} min ({views}); "
                  f"front-facing hits only {f['psnr_front_mean_db']:.2f} dB ({front}; hits seeing a face from behind: {back}); "
                  f"the {RIM_PX:.0f} px rim: {rim} of the squared error; "
                  f"unseen {100 * f['unseen_share']:.1f}%, grey {100 * f['grey_share']:.2f}%; atlas {f['texture_size']} px, "
                  f"fill {100 * f['atlas_fill']:.1f}%, {f['charts']} charts; seam jump {f['seam_jump_before']:.2f} -> "
                  f"{f['seam_jump_after']:.2f} (8-bit RGB); {f['faces']} faces in {f['seconds']:.2f} s", flush=True)
            if args.held_out and run == 0:
                f["psnr_held_out_db"] = held_out(root, cfg)
                ho = " / ".join(f"{v:.2f}" for v in f["psnr_held_out_db"].values())
                print(f"{name}: each view textured from the others only: PSNR {np.mean(list(f['psnr_held_out_db'].values())):.2f} dB "
                      f"mean ({ho})", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
