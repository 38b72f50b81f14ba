"""The run report: ``WS/report.html``, one self-contained page per workspace.

Every image is a base64 PNG inside the page and there is no script or stylesheet from the
network, so the file can be mailed, archived or opened offline (from ``file://``). It shows what went in (images,
sync offsets), what was chosen (keyframes), how the images were tied together (matches per pair),
how well they registered (reprojection errors, camera layout), what came out (dense cloud, mesh,
textured mesh, each from two viewpoints), an interactive 3D view of the textured mesh (plotly, its
JavaScript inlined from the plotly wheel: rotate, zoom; the mesh decimated for display, the page stays
a few MB), where the time went, and warnings. A stage that has not run says "not run".

    from sfm_face.report import write_report
    write_report("work/demo")          # -> work/demo/report.html
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sfm_face import __version__
from sfm_face.errors import SfmFaceError
from sfm_face.geometry import frame
from sfm_face.workspace import Workspace, atomic_path

logger = logging.getLogger(__name__)

REPORT_NAME = "report.html"

#: Triangles of the textured mesh drawn in the 3D view (vertex clustering, ``viz.display_mesh``): about 0.6 MB of
#: the page, next to plotly.js's 4.8 MB; the demo's report is 6.8 MB with it (docs/index.md).
VIEW3D_MAX_TRIANGLES = 20000

#: The id of the 3D view's section: ``report.html#view3d`` opens the page there.
VIEW3D_ID = "view3d"

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0;background:#f4f5f7;color:#1d2330}
header{background:#23395d;color:#fff;padding:18px 28px}
header h1{margin:0 0 4px 0;font-size:22px} header p{margin:0;opacity:.85;font-size:13px}
main{max-width:1180px;margin:0 auto;padding:12px 20px 40px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.12);margin:16px 0;padding:14px 20px}
h2{font-size:17px;margin:4px 0 10px;color:#23395d}
table{border-collapse:collapse;font-size:13px;margin:6px 0}
td,th{border-bottom:1px solid #e3e6eb;padding:4px 10px;text-align:left} th{background:#eef1f5}
td.n{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;height:auto;display:block;margin:6px 0}
.notrun{color:#8a8f99;font-style:italic}
.warn{background:#fff4e0;border-left:4px solid #f0a020}
.ok{background:#e9f7ee;border-left:4px solid #2e9d57}
.kpi{display:inline-block;margin:4px 18px 4px 0}.kpi b{display:block;font-size:20px;color:#23395d}
.kpi span{font-size:12px;color:#5b6270}
pre{font-size:11px;background:#f6f7f9;padding:8px;overflow-x:auto}
"""


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_esc(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        return f"{value:.4g}"
    return str(value)


def _table(rows: list[list[Any]], header: list[str] | None = None) -> str:
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f"<th>{_esc(h)}</th>" for h in header) + "</tr>")
    for r in rows:
        cells = []
        for v in r:
            cls = ' class="n"' if isinstance(v, int | float) and not isinstance(v, bool) else ""
            cells.append(f"<td{cls}>{_esc(_fmt(v))}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "".join(out)


def _not_run(what: str, how: str) -> str:
    return f'<p class="notrun">{_esc(what)}: not run ({_esc(how)}).</p>'


class _Report:
    """Collects the sections of one workspace's page."""

    def __init__(self, workspace: Workspace, *, render_size: int) -> None:
        from sfm_face import viz

        self.ws = workspace
        self.render_size = render_size
        self.figures = workspace.read_report()
        self.stages: dict[str, Any] = self.figures.get("stages", {})
        self.art = viz.find_artifacts(workspace)
        self.warnings: list[str] = []
        self._scene: Any = None
        self._scene_loaded = False

    # -- data ------------------------------------------------------------------------------------
    @property
    def scene(self) -> Any:
        if not self._scene_loaded:
            from sfm_face import viz

            self._scene_loaded = True
            if self.art.sparse is not None:
                self._scene = viz.load_sparse(self.art.sparse)
        return self._scene

    def collect_warnings(self) -> None:
        mapping = self.stages.get("mapping", {})
        if mapping.get("unregistered"):
            self.warnings.append(f"unregistered images: {mapping['unregistered']}")
        n_img, n_reg = mapping.get("images"), mapping.get("registered_images")
        if isinstance(n_img, int) and isinstance(n_reg, int) and n_reg < n_img and not mapping.get("unregistered"):
            self.warnings.append(f"only {n_reg} of {n_img} images registered")
        if isinstance(mapping.get("models"), int) and mapping["models"] > 1:
            self.warnings.append(
                f"{mapping['models']} disconnected models (images per model {mapping.get('models_registered_images')}); "
                "the report shows sparse/0, the largest"
            )
        rig = mapping.get("rig", {})
        if isinstance(rig, dict) and rig.get("warning"):
            self.warnings.append(f"rig: {rig['warning']}")
        pipe = self.stages.get("pipeline", {})
        if isinstance(pipe, dict) and "did not move" in str(pipe.get("why", "")):
            self.warnings.append(f"mode: {pipe['why']}")
        feats = self.stages.get("features", {})
        if feats.get("images_without_features"):
            self.warnings.append(f"images without features: {', '.join(map(str, feats['images_without_features']))}")
        matching = self.stages.get("matching", {})
        if matching.get("pairs_tried") and not matching.get("pairs_verified"):
            self.warnings.append("no image pair passed geometric verification")
        if self.art.sync is not None:
            sync = Workspace.read_json(self.art.sync) or {}
            for w in sync.get("warnings", []):
                self.warnings.append(f"sync: {w}")
        for stage, fig in self.stages.items():
            if isinstance(fig, dict):
                for w in fig.get("warnings", []) if isinstance(fig.get("warnings"), list) else []:
                    self.warnings.append(f"{stage}: {w}")
        if self.art.sparse is None and self.stages.get("mapping") is not None:
            self.warnings.append("report.json has a mapping stage but sparse/0 is missing")

    # -- sections --------------------------------------------------------------------------------
    def summary(self) -> str:
        m, mt = self.stages.get("mapping", {}), self.stages.get("matching", {})
        dense, mesh = self.stages.get("dense", {}), self.stages.get("mesh", {})
        total = sum(float(v["seconds"]) for v in self.stages.values() if isinstance(v, dict) and isinstance(v.get("seconds"), int | float))
        kpis = [
            ("images registered", f"{m.get('registered_images', '-')}/{m.get('images', '-')}"),
            ("sparse points", m.get("points", "-")),
            ("reprojection error", f"{m['mean_reprojection_error_px']:.2f} px" if isinstance(m.get("mean_reprojection_error_px"), int | float) else "-"),
            ("pairs verified", f"{mt.get('pairs_verified', '-')}/{mt.get('pairs_tried', '-')}"),
            ("dense points", dense.get("points", "not run" if self.art.dense is None else "-")),
            ("mesh triangles", mesh.get("triangles", "not run" if self.art.mesh is None else "-")),
            ("textured", "yes" if self.art.textured is not None else "not run"),
            ("time", f"{total:.1f} s"),
        ]
        return "".join(f'<div class="kpi"><b>{_esc(v)}</b><span>{_esc(k)}</span></div>' for k, v in kpis)

    def warnings_html(self) -> str:
        if not self.warnings:
            return '<section class="ok"><h2>Warnings</h2><p>none</p></section>'
        items = "".join(f"<li>{_esc(w)}</li>" for w in self.warnings)
        return f'<section class="warn"><h2>Warnings ({len(self.warnings)})</h2><ul>{items}</ul></section>'

    def inputs(self) -> str:
        parts = []
        img = self.stages.get("images")
        if img:
            parts.append(_table([["images", img.get("images", "-")], ["sizes", ", ".join(map(str, img.get("sizes", [])))],
                                 ["source", img.get("source", "-")]]))
        else:
            n = len(self.ws.image_names())
            parts.append(f"<p>{n} images in {_esc(self.ws.images_dir)}</p>" if n else _not_run("images", "sfm-face sparse IMAGES -o WS"))
        if self.art.sync is not None:
            sync = Workspace.read_json(self.art.sync) or {}
            rows = [[k, v.get("offset_s"), v.get("method"), v.get("confidence"), v.get("fps"), Path(str(v.get("video", ""))).name]
                    for k, v in sync.get("phones", {}).items()]
            parts.append(f"<p>Sync ({_esc(sync.get('method', '?'))}; {_esc(sync.get('convention', 'world = offset + local'))})</p>")
            parts.append(_table(rows, ["phone", "offset (s)", "method", "confidence", "fps", "video"]))
        else:
            parts.append(_not_run("video sync", "photos as input, or `sfm-face sync` not used"))
        return "".join(parts)

    def keyframes(self) -> str:
        from sfm_face import viz

        names = self.ws.image_names()
        if not names:
            return _not_run("keyframes / images", "no WS/images")
        parts = []
        if self.art.keyframes is not None:
            kf = Workspace.read_json(self.art.keyframes) or {}
            frames = kf.get("keyframes", [])
            parts.append(f"<p>{len(frames)} instants chosen from {_esc(kf.get('candidates', '?'))} candidates "
                         f"({_esc(kf.get('rejected_blur', 0))} rejected as blurred), one frame per phone each.</p>")
        else:
            parts.append(f"<p>{len(names)} images (photos; no keyframes.json).</p>")
        fig = viz.thumbnails_figure([self.ws.images_dir / n for n in names], titles=names)
        parts.append(_img(viz.figure_to_png(fig, dpi=80), "thumbnails"))
        return "".join(parts)

    def matches(self) -> str:
        from sfm_face import viz

        if self.art.matches is None:
            return _not_run("matching", "no WS/matches.npz")
        mm = viz.load_matches(self.art.matches)
        if mm is None or len(mm.names) < 2:
            return _not_run("matching", "fewer than 2 images")
        m = self.stages.get("matching", {})
        info = (f"<p>{_esc(m.get('pairs_verified', int(mm.verified.sum() // 2)))} of {_esc(m.get('pairs_tried', '?'))} pairs verified; "
                f"median AC-RANSAC threshold {_esc(_fmt(m.get('threshold_px_median', float('nan'))))} px.</p>")
        return info + _img(viz.figure_to_png(viz.matches_figure(mm), dpi=80), "matches per pair")

    def registration(self) -> str:
        from sfm_face import viz

        scene = self.scene
        if scene is None:
            return _not_run("mapping", "no sparse model WS/sparse/0")
        m = self.stages.get("mapping", {})
        rows = [[n, int(o), float(e)] for n, o, e in zip(scene.names, scene.image_observations, scene.image_errors, strict=True)]
        all_names = self.ws.image_names()
        missing = [n for n in all_names if n not in set(scene.names)]
        txt = (f"<p>{len(scene.names)} registered images, {len(scene.points_in_world)} points, mean track length "
               f"{_esc(_fmt(m.get('mean_track_length', float('nan'))))}; mean reprojection error "
               f"{_esc(_fmt(float(scene.observation_errors.mean()) if len(scene.observation_errors) else float('nan')))} px.</p>")
        if missing:
            txt += f"<p><b>Not registered:</b> {_esc(', '.join(missing))}</p>"
        rig = m.get("rig")
        if isinstance(rig, dict) and rig.get("instants"):
            txt += (f"<p><b>Rig mode</b> (static phones, the subject turned {_esc(_fmt(rig.get('subject_motion_deg', float('nan'))))} deg): "
                    f"{rig.get('registered_instants', 0)} of {len(rig['instants'])} instants fully registered.</p>")
            txt += _table([[k, f"{v['registered_images']}/{v['images']}", float(v["reprojection_error_px"])] for k, v in rig["instants"].items()],
                          ["instant", "phones registered", "mean error (px)"])
        return (txt + _img(viz.figure_to_png(viz.reprojection_figure(scene), dpi=80), "reprojection errors")
                + "<details><summary>per image</summary>" + _table(rows, ["image", "observations", "mean error (px)"]) + "</details>")

    def layout(self) -> str:
        from sfm_face import viz

        if self.scene is None:
            return _not_run("camera layout", "no sparse model")
        return _img(viz.figure_to_png(viz.camera_layout_figure(self.scene), dpi=80), "camera layout")

    def dense(self) -> str:
        from sfm_face import viz

        if self.art.dense is None:
            return _not_run("dense", "`sfm-face dense WS` writes WS/dense/points.ply")
        cloud = viz.load_cloud(self.art.dense)
        if cloud is None or len(cloud[0]) == 0:
            return _not_run("dense", "dense/points.ply is empty")
        pts, cols = cloud
        renders = viz.cloud_renders(pts, cols, self.scene, size=self.render_size)
        fig = viz.renders_figure([r for _, r in renders], [t for t, _ in renders])
        return f"<p>{len(pts)} points ({_esc(self.art.dense.name)}).</p>" + _img(viz.figure_to_png(fig, dpi=80), "dense cloud")

    def mesh(self) -> str:
        from sfm_face import viz

        parts = []
        if self.art.mesh is None:
            parts.append(_not_run("mesh", "`sfm-face mesh WS` writes WS/mesh/poisson_d10.ply"))
        else:
            mesh = viz.load_mesh(self.art.mesh, self.ws)  # in sparse/0's frame, that of the cameras the renders are framed from
            if mesh is None:
                parts.append(_not_run("mesh", f"{self.art.mesh.name} has no triangles"))
            else:
                renders = viz.mesh_renders(mesh, self.scene, size=self.render_size, use_colours=False)
                fig = viz.renders_figure([r for _, r in renders], [t for t, _ in renders])
                parts.append(f"<p>{_esc(self.art.mesh.name)}: {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles (shaded, no colour).</p>")
                parts.append(_img(viz.figure_to_png(fig, dpi=80), "mesh"))
        if self.art.textured is None:
            parts.append(_not_run("texture", "`sfm-face texture WS` writes WS/texture/model.obj"))
        else:
            tm = viz.load_mesh(self.art.textured, self.ws)
            if tm is not None:
                renders = viz.mesh_renders(tm, self.scene, size=self.render_size, use_colours=True)
                fig = viz.renders_figure([r for _, r in renders], [t for t, _ in renders])
                parts.append(f"<p>textured mesh {_esc(self.art.textured.name)} (vertex colours of the atlas).</p>")
                parts.append(_img(viz.figure_to_png(fig, dpi=80), "textured mesh"))
            tex = self.stages.get("texture", {})
            psnr, cover = tex.get("psnr_db", {}), tex.get("coverage", {})
            if isinstance(psnr, dict) and psnr:
                cov = cover if isinstance(cover, dict) else {}
                rows = [[name, f"{db:.2f}", f"{100 * cov[name]:.1f}%" if isinstance(cov.get(name), int | float) else "-"]
                        for name, db in psnr.items() if isinstance(db, int | float)]
                parts.append("<p>The textured mesh re-rendered from its cameras against their photos, inside the subject's "
                             "masks; coverage: the share of the subject's pixels where the mesh is seen from the front (the "
                             "rest: surface no second phone filmed, seen through an opening or missing).</p>")
                parts.append(_table(rows, ["view", "PSNR (dB)", "coverage"]))
            sheet = self.art.textured.parent / "coverage.png"
            if sheet.is_file():
                parts.append("<p>Where the model lacks what each phone filmed (texture/coverage.png): red, the subject's "
                             "pixels with no surface; yellow, pixels that look through an opening at the inside of the far "
                             "side. A phone that films that part from another side closes it.</p>")
                parts.append(_img(sheet.read_bytes(), "coverage"))
        return "".join(parts)

    def view3d(self) -> str:
        """The textured mesh (vertex colours of the atlas, ``texture/model.ply``; else the mesh, grey) as an interactive
        plotly figure whose JavaScript is inlined: it rotates and zooms from ``file://`` with no network."""
        from sfm_face import viz

        path = self.art.textured or self.art.mesh
        if path is None:
            return _not_run("3D view", "`sfm-face mesh WS` and `sfm-face texture WS` make the mesh it shows")
        tm = viz.load_mesh(path)
        if tm is None:
            return _not_run("3D view", f"{path.name} has no triangles")
        import plotly.io as pio

        fig = viz.scene_figure(mesh=tm, max_triangles=VIEW3D_MAX_TRIANGLES)
        if fig is None:
            return _not_run("3D view", "plotly is not installed (a dependency of sfm-face: reinstall it)")
        data = frame.read(self.ws)
        units = data.get("units", "colmap") if data else None
        if data is not None:  # the model frame: +Y up, the face towards +Z; look at it from the front, a little above
            unit = "mm" if units == "mm" else "units"
            fig.update_layout(scene={"camera": {"up": {"x": 0, "y": 1, "z": 0}, "eye": {"x": 0.0, "y": 0.35, "z": 1.9}},
                                     "xaxis": {"title": {"text": f"x ({unit})"}}, "yaxis": {"title": {"text": f"y up ({unit})"}},
                                     "zaxis": {"title": {"text": f"z front ({unit})"}}})
        div = pio.to_html(fig, include_plotlyjs=True, full_html=False, div_id=f"{VIEW3D_ID}-plot",
                          config={"displaylogo": False, "responsive": True})
        shown = min(len(tm.triangles), VIEW3D_MAX_TRIANGLES)
        frame_txt = (f"model frame of orientation.json: +Y up, +Z front, {'millimetres' if units == 'mm' else 'unscaled (COLMAP units)'}"
                     if data is not None else "COLMAP's frame (no orientation.json: run `sfm-face mesh` again)")
        return (f"<p>{_esc(path.name)}: {len(tm.triangles)} triangles, {shown} drawn ({_esc(frame_txt)}). Drag to rotate, "
                "scroll to zoom; works offline.</p>" + div)

    def timing(self) -> str:
        from sfm_face import viz

        timed = [k for k, v in self.stages.items() if isinstance(v, dict) and isinstance(v.get("seconds"), int | float)]
        if not timed:
            return _not_run("timing", "report.json has no stage times")
        return _img(viz.figure_to_png(viz.timing_figure(self.figures), dpi=80), "time per stage")

    def evaluation(self) -> str:
        ev = self.stages.get("evaluate")
        if not ev:
            return _not_run("evaluation", "`sfm-face evaluate WS --gt GT` compares with ground truth")
        rows: list[list[Any]] = []

        def flat(prefix: str, d: dict[str, Any]) -> None:
            for k, v in d.items():
                if isinstance(v, dict):
                    flat(f"{prefix}{k}.", v)
                elif not isinstance(v, list):
                    rows.append([prefix + k, v])

        flat("", ev)
        return _table(rows, ["figure", "value"])

    def raw(self) -> str:
        return f"<details><summary>report.json</summary><pre>{_esc(json.dumps(self.figures, indent=1, default=str))}</pre></details>"

    # -- page ------------------------------------------------------------------------------------
    def section(self, title: str, fn: Callable[[], str], *, anchor: str = "") -> str:
        try:
            body = fn()
        except (SfmFaceError, OSError, ValueError, RuntimeError) as exc:
            # one unreadable artifact must not cost the whole page; the warning names it
            logger.warning("report: section %r failed: %s", title, exc)
            self.warnings.append(f"section '{title}' could not be drawn: {exc}")
            body = f'<p class="notrun">could not be drawn: {_esc(exc)}</p>'
        ident = f' id="{_esc(anchor)}"' if anchor else ""
        return f"<section{ident}><h2>{_esc(title)}</h2>{body}</section>"

    def page(self) -> str:
        self.collect_warnings()
        sections = [
            self.section("Summary", self.summary),
            self.section("Inputs and sync offsets", self.inputs),
            self.section("Keyframes / images used", self.keyframes),
            self.section("Matches per pair", self.matches),
            self.section("Registered images and reprojection error", self.registration),
            self.section("Camera layout", self.layout),
            self.section("Dense cloud", self.dense),
            self.section("Mesh and textured mesh", self.mesh),
            self.section("Time per stage", self.timing),
            self.section("Evaluation against ground truth", self.evaluation),
            self.section("All figures", self.raw),
        ]
        # the result near the top: the summary, the warnings (made after the sections ran: they add some), then the 3D view
        sections.insert(1, self.section("Textured mesh in 3D", self.view3d, anchor=VIEW3D_ID))
        sections.insert(1, self.warnings_html())
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        return (
            "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>sfm-face report: {_esc(self.ws.root.name)}</title><style>{_CSS}</style></head><body>"
            f"<header><h1>sfm-face report: {_esc(self.ws.root.name)}</h1>"
            f"<p>{_esc(self.ws.root)} &middot; {stamp} &middot; sfm-face {_esc(__version__)}</p></header>"
            f"<main>{''.join(sections)}</main></body></html>\n"
        )


def write_report(workspace: Workspace | str | os.PathLike[str], *, output: Path | None = None, render_size: int = 420) -> Path:
    """Write the self-contained HTML report of ``workspace``.

    Args:
        workspace: a :class:`Workspace` or its folder.
        output: where to write (default ``WS/report.html``).
        render_size: side in pixels of each cloud / mesh render.

    Returns:
        The path of the page written (atomically: a failed run leaves the previous one).

    Raises:
        InputError: the workspace does not exist.
    """
    ws = workspace if isinstance(workspace, Workspace) else Workspace(workspace)
    ws.require()
    t0 = time.perf_counter()
    page = _Report(ws, render_size=render_size).page()
    out = Path(output) if output is not None else ws.root / REPORT_NAME
    with atomic_path(out, suffix=".html") as tmp:
        tmp.write_text(page, encoding="utf-8")
        tmp.chmod(0o644)  # mkstemp makes it private; a report is meant to be shared
    logger.info("report: %s (%.0f kB) in %.1f s", out, len(page) / 1024, time.perf_counter() - t0)
    return out
