"""An interactive 3D viewer for notebooks (plotly when installed) and :func:`show`, which falls
back to a static PNG when no widget frontend runs (a terminal, CI, nbconvert to PDF) or plotly
is missing. Set ``SFM_FACE_STATIC=1`` to force the PNGs (the notebook tests do).

Figures are kept under 1 MB of notebook output each: :func:`scene_figure` decimates what it
draws. :func:`cloud_sliders` filters a dense cloud live (ipywidgets, when installed).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.viz.cloud import MAX_FIGURE_TRIANGLES, DenseCloud, display_mesh, filter_cloud
from sfm_face.viz.plots import (
    _frustum_in_world,
    _subsample,
    figure_to_png,
    image_to_png,
)
from sfm_face.viz.scene import SparseScene, TriMesh

#: Points drawn in a plotly figure, sparse and dense together (about 0.65 MB of notebook output).
MAX_FIGURE_POINTS = 25000


def have_plotly() -> bool:
    """True when plotly can be imported."""
    try:
        import plotly.graph_objects  # noqa: F401
    except ImportError:
        return False
    return True


def interactive_frontend() -> bool:
    """True inside a Jupyter kernel (a frontend can draw widgets) unless ``SFM_FACE_STATIC`` is set."""
    if os.environ.get("SFM_FACE_STATIC", "") not in ("", "0"):
        return False
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and type(shell).__name__ == "ZMQInteractiveShell"


def have_ipywidgets() -> bool:
    """True when ipywidgets can be imported (not a dependency: :func:`cloud_sliders` needs it)."""
    try:
        import ipywidgets  # noqa: F401
    except ImportError:
        return False
    return True


def _hex_colours(colours: NDArray[np.float64]) -> list[str]:
    """``#rrggbb`` per row of (N, 3) colours in [0, 1] or [0, 255] (9 bytes each in the figure's JSON, not 17)."""
    c = np.asarray(colours, np.float64)
    if c.max(initial=0) <= 1.0:
        c = c * 255
    c = np.clip(c, 0, 255).round().astype(np.uint32)
    return [f"#{v:06x}" for v in (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]]


def _xyz(p: NDArray[np.float64]) -> dict[str, NDArray[np.float32]]:
    # float32: half the bytes of plotly's base64 arrays, and far below what a screen resolves
    p32 = np.ascontiguousarray(p, np.float32)
    return {"x": p32[:, 0], "y": p32[:, 1], "z": p32[:, 2]}


def scene_figure(*, scene: SparseScene | None = None, cloud: DenseCloud | tuple[NDArray[np.float64], NDArray[np.float64] | None] | None = None,
                 mesh: TriMesh | None = None, sparse_points: bool = True, max_points: int = MAX_FIGURE_POINTS,
                 max_triangles: int = MAX_FIGURE_TRIANGLES, title: str = "") -> Any:
    """A plotly figure of the sparse points with camera frusta, the dense cloud and the mesh
    (each a trace that the legend toggles). Returns None when plotly is not installed.

    What is drawn is decimated so that the figure stays under 1 MB of notebook output (about 26
    bytes per point and 40 per triangle): at most ``max_points`` points in all (a quarter of them
    for the sparse points when a dense cloud is drawn too), a mesh simplified to ``max_triangles``
    (:func:`sfm_face.viz.cloud.display_mesh`), both halved when a mesh and points share the figure.
    Legends give the full counts.

    Args:
        scene: the sparse model (points coloured, frusta at 15% of the scene's extent).
        sparse_points: False draws only the cameras of ``scene`` (a far backdrop of sparse points
            would shrink the dense cloud to a speck).
        cloud: a :class:`~sfm_face.viz.cloud.DenseCloud` (e.g. :func:`~sfm_face.viz.cloud.load_dense_cloud`)
            or (points (N, 3), colours (N, 3) in [0, 1] or None), e.g. :func:`load_cloud`.
        mesh: a :class:`TriMesh`; its vertex colours are used when present.
    """
    if not have_plotly():
        return None
    import plotly.graph_objects as go

    if isinstance(cloud, DenseCloud):
        cloud = (cloud.points_in_world, cloud.colours)
    sparse = scene.points_in_world if scene is not None and sparse_points else np.zeros((0, 3))
    if mesh is not None and (cloud is not None or len(sparse)):
        max_points, max_triangles = max_points // 2, max_triangles // 2
    sparse_budget = min(len(sparse), max_points // 4 if cloud is not None else max_points)
    traces: list[Any] = []
    if scene is not None:
        if len(sparse):
            idx = _subsample(len(sparse), sparse_budget)
            traces.append(go.Scatter3d(**_xyz(sparse[idx]), mode="markers", name=f"sparse ({len(sparse)})",
                                       marker={"size": 1.5, "color": _hex_colours(scene.colours[idx])}))
        framed = [scene.centres_in_world, sparse if len(sparse) or cloud is None else np.asarray(cloud[0], np.float64).reshape(-1, 3)]
        extent = float(np.ptp(np.vstack(framed), axis=0).max()) if len(scene.names) else 1.0
        xs: list[float | None] = []
        ys: list[float | None] = []
        zs: list[float | None] = []
        for i in range(len(scene.names)):
            fr = _frustum_in_world(scene, i, 0.15 * extent)
            for a, b in ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)):
                xs += [float(fr[a, 0]), float(fr[b, 0]), None]  # None: a gap between segments
                ys += [float(fr[a, 1]), float(fr[b, 1]), None]
                zs += [float(fr[a, 2]), float(fr[b, 2]), None]
        traces.append(go.Scatter3d(x=xs, y=ys, z=zs, mode="lines", name="cameras", line={"color": "crimson", "width": 3}))
        c = scene.centres_in_world
        traces.append(go.Scatter3d(**_xyz(c), mode="markers+text", name="camera names",
                                   text=scene.names, marker={"size": 3, "color": "crimson"}, textfont={"size": 9}))
    if cloud is not None:
        pts, cols = cloud
        idx = _subsample(len(pts), max_points - sparse_budget)
        marker: dict[str, Any] = {"size": 1.5}
        if cols is not None:
            marker["color"] = _hex_colours(cols[idx])
        traces.append(go.Scatter3d(**_xyz(pts[idx]), mode="markers", name=f"dense ({len(pts)})", marker=marker))
    if mesh is not None:
        small = display_mesh(mesh, max_triangles)
        v, f = small.vertices, small.triangles.astype(np.int32)
        kw: dict[str, Any] = {"vertexcolor": _hex_colours(small.colours)} if small.colours is not None else {"color": "lightgray"}
        shown = f"{len(mesh.triangles)} triangles" + (f", {len(f)} drawn" if len(f) < len(mesh.triangles) else "")
        traces.append(go.Mesh3d(**_xyz(v), i=f[:, 0], j=f[:, 1], k=f[:, 2], name=f"mesh ({shown})",
                                showlegend=True, flatshading=False, lighting={"ambient": 0.5, "diffuse": 0.8}, **kw))
    fig = go.Figure(data=traces)
    fig.update_layout(title=title, scene={"aspectmode": "data"}, margin={"l": 0, "r": 0, "t": 30 if title else 0, "b": 0},
                      legend={"itemsizing": "constant", "orientation": "h", "x": 0.0, "xanchor": "left", "y": 0.0,
                              "yanchor": "bottom"}, height=600)  # bottom left: the top right is the toolbar's
    return fig


def _displayable(obj: Any, fallback: Any = None) -> Any:
    """What :func:`show` displays for ``obj``: the plotly figure itself with a frontend, else an
    ``IPython.display.Image`` (PNG bytes outside IPython)."""
    is_plotly = obj is not None and type(obj).__module__.startswith("plotly")
    if is_plotly and interactive_frontend():
        return obj
    target = fallback if (is_plotly or obj is None) else obj
    if target is None:
        raise ValueError("show: nothing to display (no plotly and no fallback given)")
    png = _as_png(target)
    try:
        from IPython.display import Image
    except ImportError:  # pragma: no cover - IPython ships with the notebook extras
        return png
    return Image(data=png, format="png")


def show(obj: Any, *, fallback: Any = None) -> None:
    """Display ``obj`` in a notebook, as a widget when possible, else as a PNG.

    Returns None, so a cell that ends with ``viz.show(...)`` shows the figure once (a returned
    figure would be displayed a second time as the cell's value).

    Args:
        obj: a plotly figure, a matplotlib Figure, an (H, W, 3) uint8 image, or PNG bytes.
        fallback: what to show instead of a plotly figure when no frontend runs or plotly is
            missing (a matplotlib Figure, an image or PNG bytes), e.g. the renders of
            :func:`sfm_face.viz.cloud_renders`.

    Raises:
        ValueError: nothing to display (``obj`` a plotly figure or None and no ``fallback``).
    """
    _display(_displayable(obj, fallback))


def _cloud_views(cloud: DenseCloud, kept: DenseCloud, scene: SparseScene | None, title: str) -> tuple[str, list[Any]]:
    """(a line of counts, [the histograms, the 3D view of ``kept``]) as :func:`show` would display them."""
    from sfm_face.viz.plots import cloud_fields_figure, renders_figure
    from sfm_face.viz.views import cloud_renders

    status = f"{len(kept)} of {len(cloud)} points kept ({100.0 * len(kept) / max(len(cloud), 1):.1f}%)"
    views = [_displayable(cloud_fields_figure(cloud, kept=kept, scene=scene))]
    if len(kept) == 0:
        views.append("nothing to draw: lower the thresholds")
    elif have_plotly() and interactive_frontend():
        views.append(scene_figure(scene=scene, cloud=kept, sparse_points=False, title=f"{title}: {len(kept)} points"))
    else:  # PNG renders from two viewpoints (no plotly figure built for nothing)
        renders = cloud_renders(kept.points_in_world, kept.colours, scene)
        views.append(_displayable(renders_figure([r for _, r in renders], [t for t, _ in renders])))
    return status, views


def show_cloud(cloud: DenseCloud, kept: DenseCloud, *, scene: SparseScene | None = None, title: str = "dense cloud") -> None:
    """Print how many points ``kept`` keeps of ``cloud``, show the histograms of the cloud's
    fields (:func:`sfm_face.viz.cloud_fields_figure`), then ``kept`` in 3D with the cameras
    (PNG renders from two viewpoints without a frontend)."""
    status, views = _cloud_views(cloud, kept, scene, title)
    print(status)
    for view in views:
        _display(view)


def cloud_sliders(cloud: DenseCloud, *, scene: SparseScene | None = None, box: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
                  min_confidence: float = 0.0, min_num_images: int = 0, crop: bool = True, title: str = "dense cloud") -> None:
    """Display sliders for the thresholds of :func:`sfm_face.viz.filter_cloud` (and a crop box
    toggle when ``box`` is given) above :func:`show_cloud`'s figures, redrawn when a slider is
    released. Needs ipywidgets (:func:`have_ipywidgets`) and a notebook frontend.

    The figures are updated in place (``display_id``), not drawn into an ``Output`` widget: a
    plotly figure inside one stalls a headless run (nbclient, nbconvert) until its cell timeout.
    """
    import ipywidgets as widgets

    conf = cloud.confidence if cloud.confidence is not None else np.zeros(1)
    nimg = cloud.num_images if cloud.num_images is not None else np.zeros(1, np.int64)
    controls = {
        "min_confidence": widgets.FloatSlider(value=min_confidence, min=min(0.0, float(conf.min(initial=0))), max=max(1.0, float(conf.max(initial=0))),
                                              step=0.01, description="confidence >=", continuous_update=False,
                                              disabled=cloud.confidence is None),
        "min_num_images": widgets.IntSlider(value=min_num_images, min=0, max=int(nimg.max(initial=0)), description="images >=",
                                            continuous_update=False, disabled=cloud.num_images is None),
        "crop": widgets.Checkbox(value=crop and box is not None, description="subject box only", disabled=box is None),
    }
    label = widgets.Label()

    def views() -> list[Any]:
        kept = filter_cloud(cloud, min_confidence=controls["min_confidence"].value, min_num_images=controls["min_num_images"].value,
                            box=box if controls["crop"].value else None)
        label.value, shown = _cloud_views(cloud, kept, scene, title)
        return shown

    first = views()
    _display(widgets.VBox([widgets.HBox(list(controls.values())), label]))
    handles = [_display_handle(v) for v in first]

    def redraw(_: Any = None) -> None:
        for handle, view in zip(handles, views(), strict=True):
            if handle is not None:
                handle.update(view)

    for c in controls.values():
        c.observe(redraw, names="value")


def _as_png(obj: Any) -> bytes:
    from matplotlib.figure import Figure

    if isinstance(obj, bytes):
        return obj
    if isinstance(obj, Figure):
        return figure_to_png(obj)
    arr = np.asarray(obj)
    if arr.ndim == 3 and arr.shape[2] == 3:
        return image_to_png(arr.astype(np.uint8))
    raise TypeError(f"show: cannot display a {type(obj).__name__} as PNG")


def _display(obj: Any) -> None:
    try:
        from IPython.display import display
    except ImportError:  # pragma: no cover
        return
    display(obj)


def _display_handle(obj: Any) -> Any:
    """Display ``obj`` with a display id; returns its ``DisplayHandle`` (``.update(new)``), or None outside IPython."""
    try:
        from IPython.display import display
    except ImportError:  # pragma: no cover
        return None
    return display(obj, display_id=True)
