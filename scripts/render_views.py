#!/usr/bin/env python
"""Render a workspace's textured mesh from its own registered cameras, beside the photos they took.

    python scripts/render_views.py WS --out docs/img/kermit_mesh.png [--views 0,6] [--width 360] [--palette]

Each row: the input image, then the mesh (``WS/texture/model.ply``, vertex colours; else the last
``WS/mesh/*.ply``) ray-cast from that image's camera (pinhole part of its intrinsics) on white. What
the mesh lacks shows as white: the background the subject stage left out.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from sfm_face.geometry import frame
from sfm_face.geometry.camera import Camera
from sfm_face.surface.poisson import read_mesh_ply
from sfm_face.surface.stage import latest_mesh
from sfm_face.viz.render import render_mesh
from sfm_face.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--views", default="0,-1", help="indices of the registered images (sorted by name) to render from")
    ap.add_argument("--width", type=int, default=480, help="width of each tile in pixels")
    ap.add_argument("--palette", action="store_true", help="save a 256-colour PNG (a third of the size, for docs/img)")
    args = ap.parse_args()
    ws = Workspace(args.workspace)
    textured = ws.root / "texture" / "model.ply"
    mesh = read_mesh_ply(textured if textured.exists() else latest_mesh(ws))  # type: ignore[arg-type]
    mesh = dataclasses.replace(mesh, vertices=frame.in_colmap(ws, mesh.vertices))  # mesh/ and texture/: the model frame
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    rows = []
    for k in (int(v) for v in args.views.split(",")):
        im = images[k]
        vc = Camera.from_pycolmap(im).scaled(args.width / im.camera.width)  # rendered as a pinhole (no distortion)
        h = vc.height
        render = render_mesh(mesh.vertices, mesh.triangles, mesh.colours, vc)
        photo = cv2.resize(cv2.imread(str(ws.images_dir / im.name)), (args.width, h), interpolation=cv2.INTER_AREA)
        tile = np.hstack([photo, render[:, :, ::-1]])
        cv2.putText(tile, im.name, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(tile, f"mesh, {len(mesh.triangles)} triangles", (args.width + 8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(tile)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    page = np.vstack(rows)
    if args.palette:
        from PIL import Image

        Image.fromarray(page[:, :, ::-1]).quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(args.out, optimize=True)
    else:
        cv2.imwrite(str(args.out), page, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
