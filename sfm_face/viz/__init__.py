"""Plots, renders and an interactive viewer of a workspace, for the notebooks and the run report.

Library functions only (notebooks define no algorithms); matplotlib figures are built without
pyplot (Agg), renders need no OpenGL.

- :mod:`sfm_face.viz.scene`: workspace artifacts as arrays (:func:`load_sparse`, :func:`load_matches`,
  :func:`load_cloud`, :func:`load_mesh`, :func:`find_artifacts`)
- :mod:`sfm_face.viz.cloud`: a dense cloud with its confidence and num_images (:func:`load_dense_cloud`),
  filtered and cropped to the subject's box (:func:`filter_cloud`, :func:`subject_box`), meshes
  simplified for display (:func:`display_mesh`)
- :mod:`sfm_face.viz.plots`: camera layout, reprojection errors, matches matrix, thumbnails, timing,
  histograms of a cloud's fields (:func:`cloud_fields_figure`)
- :mod:`sfm_face.viz.render`: virtual pinhole cameras, z-buffer point splats, ray-cast meshes
- :mod:`sfm_face.viz.views`: two-viewpoint renders framed from the phones
- :mod:`sfm_face.viz.interactive`: plotly viewer (figures kept under 1 MB), :func:`show` with a PNG
  fallback, :func:`show_cloud` and :func:`cloud_sliders` (ipywidgets) for filtering a cloud
"""

from __future__ import annotations

from sfm_face.viz.cloud import DenseCloud, display_mesh, filter_cloud, load_dense_cloud, subject_box
from sfm_face.viz.interactive import (
    cloud_sliders,
    have_ipywidgets,
    have_plotly,
    interactive_frontend,
    scene_figure,
    show,
    show_cloud,
)
from sfm_face.viz.plots import (
    camera_layout_figure,
    cloud_fields_figure,
    figure_to_png,
    image_to_png,
    matches_figure,
    read_csv_table,
    renders_figure,
    reprojection_figure,
    table_figure,
    thumbnails_figure,
    timing_figure,
)
from sfm_face.viz.render import look_at, orbit_views, render_mesh, render_points
from sfm_face.viz.scene import (
    Artifacts,
    MatchMatrix,
    SparseScene,
    TriMesh,
    find_artifacts,
    in_sparse_frame,
    load_cloud,
    load_matches,
    load_mesh,
    load_sparse,
)
from sfm_face.viz.views import cloud_renders, mesh_renders, viewpoints

__all__ = [
    "Artifacts", "DenseCloud", "MatchMatrix", "SparseScene", "TriMesh",
    "camera_layout_figure", "cloud_fields_figure", "cloud_renders", "cloud_sliders", "display_mesh", "figure_to_png", "filter_cloud",
    "find_artifacts", "have_ipywidgets", "in_sparse_frame", "have_plotly", "image_to_png", "interactive_frontend", "load_cloud", "load_dense_cloud",
    "load_matches", "load_mesh", "load_sparse", "look_at", "matches_figure", "mesh_renders", "orbit_views", "read_csv_table",
    "render_mesh", "render_points", "renders_figure", "reprojection_figure", "scene_figure", "show", "show_cloud", "subject_box",
    "table_figure", "thumbnails_figure", "timing_figure", "viewpoints",
]
