"""An interactive 3D viewer for notebooks (plotly when installed) and :func:`show`, which falls
back to a static PNG when no widget frontend runs (a terminal, CI, nbconvert to PDF) or plotly
is missing. Set ``SFM_FACE_STATIC=1`` to force the PNGs (the notebook tests do).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.viz.plots import (
    MAX_PLOT_POINTS,
    _frustum_in_world,
    _subsample,
    figure_to_png,
    image_to_png,
)
from sfm_face.viz.scene import SparseScene, TriMesh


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


def _rgb_strings(colours: NDArray[np.float64]) -> list[str]:
    c = np.asarray(colours, np.float64)
    if c.max(initial=0) <= 1.0:
        c = c * 255
    c = np.clip(c, 0, 255).round().astype(int)
    return [f"rgb({r},{g},{b})" for r, g, b in c]


def scene_figure(*, scene: SparseScene | None = None, cloud: tuple[NDArray[np.float64], NDArray[np.float64] | None] | None = None,
                 mesh: TriMesh | None = None, max_points: int = MAX_PLOT_POINTS, title: str = "") -> Any:
    """A plotly figure of the sparse points with camera frusta, the dense cloud and the mesh
    (each a trace that the legend toggles). Returns None when plotly is not installed.

    Args:
        scene: the sparse model (points coloured, frusta at 15% of the scene's extent).
        cloud: (points (N, 3), colours (N, 3) in [0, 1] or None), e.g. :func:`load_cloud`.
        mesh: a :class:`TriMesh`; its vertex colours are used when present.
    """
    if not have_plotly():
        return None
    import plotly.graph_objects as go

    traces: list[Any] = []
    if scene is not None:
        idx = _subsample(len(scene.points_in_world), max_points)
        p = scene.points_in_world[idx]
        traces.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=f"sparse ({len(scene.points_in_world)})",
                                   marker={"size": 1.5, "color": _rgb_strings(scene.colours[idx])}))
        extent = float(np.ptp(np.vstack([scene.points_in_world, scene.centres_in_world]), axis=0).max()) if len(scene.names) else 1.0
        xs: list[float | None] = []
        ys: list[float | None] = []
        zs: list[float | None] = []
        for i in range(len(scene.names)):
            fr = _frustum_in_world(scene, i, 0.15 * extent)
            for a, b in ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)):
                xs += [fr[a, 0], fr[b, 0], None]
                ys += [fr[a, 1], fr[b, 1], None]
                zs += [fr[a, 2], fr[b, 2], None]
        traces.append(go.Scatter3d(x=xs, y=ys, z=zs, mode="lines", name="cameras", line={"color": "crimson", "width": 3}))
        c = scene.centres_in_world
        traces.append(go.Scatter3d(x=c[:, 0], y=c[:, 1], z=c[:, 2], mode="markers+text", name="camera names",
                                   text=scene.names, marker={"size": 3, "color": "crimson"}, textfont={"size": 9}))
    if cloud is not None:
        pts, cols = cloud
        idx = _subsample(len(pts), max_points)
        p = pts[idx]
        marker: dict[str, Any] = {"size": 1.5}
        if cols is not None:
            marker["color"] = _rgb_strings(cols[idx])
        traces.append(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name=f"dense ({len(pts)})", marker=marker))
    if mesh is not None:
        v, f = mesh.vertices, mesh.triangles
        kw: dict[str, Any] = {"vertexcolor": _rgb_strings(mesh.colours)} if mesh.colours is not None else {"color": "lightgray"}
        traces.append(go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], name=f"mesh ({len(f)} triangles)",
                                showlegend=True, flatshading=False, lighting={"ambient": 0.5, "diffuse": 0.8}, **kw))
    fig = go.Figure(data=traces)
    fig.update_layout(title=title, scene={"aspectmode": "data"}, margin={"l": 0, "r": 0, "t": 30 if title else 0, "b": 0},
                      legend={"itemsizing": "constant"}, height=600)
    return fig


def show(obj: Any, *, fallback: Any = None) -> Any:
    """Display ``obj`` in a notebook, as a widget when possible, else as a PNG.

    Args:
        obj: a plotly figure, a matplotlib Figure, an (H, W, 3) uint8 image, or PNG bytes.
        fallback: what to show instead of a plotly figure when no frontend runs or plotly is
            missing (a matplotlib Figure, an image or PNG bytes), e.g. the renders of
            :func:`sfm_face.viz.workspace_renders`.

    Returns:
        What was displayed: the plotly figure, or an ``IPython.display.Image`` (or PNG bytes
        outside IPython).
    """
    is_plotly = obj is not None and type(obj).__module__.startswith("plotly")
    if is_plotly and interactive_frontend():
        _display(obj)
        return obj
    target = fallback if (is_plotly or obj is None) else obj
    if target is None:
        raise ValueError("show: nothing to display (no plotly and no fallback given)")
    png = _as_png(target)
    try:
        from IPython.display import Image
    except ImportError:  # pragma: no cover - IPython ships with the notebook extras
        return png
    img = Image(data=png, format="png")
    _display(img)
    return img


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
