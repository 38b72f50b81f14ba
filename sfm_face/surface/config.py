"""Options of `sfm-face mesh` (screened Poisson surface, trimming, simplification)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from sfm_face.config import check_value


class PoissonBackend(enum.StrEnum):
    """Which implementation of screened Poisson reconstruction (Kazhdan & Hoppe 2013) runs."""

    OPEN3D = "open3d"  # Open3D's create_from_point_cloud_poisson (PoissonRecon v12 inside); gives densities
    PYMESHLAB = "pymeshlab"  # MeshLab's generate_surface_reconstruction_screened_poisson (same code, other build)


class CloudSource(enum.StrEnum):
    """Which point cloud of the workspace is meshed."""

    AUTO = "auto"  # dense/points.ply when present, else the sparse model's points
    DENSE = "dense"  # dense/points.ply (error when missing)
    SPARSE = "sparse"  # sparse/0 points3D with normals estimated and oriented towards their cameras


class NormalOrientation(enum.StrEnum):
    """How the normals of the dense cloud are turned before Poisson (surface/cloud.py)."""

    FACING = "facing"  # flip only a normal that faces none of the cameras the point lies in front of
    MEAN = "mean"  # flip every normal that faces away from the mean direction to those cameras (the sparse points' rule)


@dataclass(frozen=True, kw_only=True)
class MeshConfig:
    """Everything `sfm-face mesh` does (see docs/surface.md)."""

    source: CloudSource = CloudSource.AUTO  # input cloud choice (issue 9: dense when present, else sparse)
    backend: PoissonBackend = PoissonBackend.OPEN3D  # Poisson implementation
    octree_depth: int = 10  # max octree depth D; seed 002: 5 outline, 7 shape, 10-12 shape and detail, 10 chosen
    point_weight: float = 4.0  # screening weight alpha (Kazhdan & Hoppe 2013 use 4; PoissonRecon's default)
    scale: float = 1.1  # octree cube / cloud bounding cube (PoissonRecon's default 1.1)
    linear_fit: bool = False  # place iso-vertices by linear interpolation (PoissonRecon --linearFit); measured no
    # change of accuracy on the 1M head (0.021%) nor on Spot (0.250%): off
    thin_voxel_cells: float = 2.0  # before Poisson, average the samples per voxel of this many finest octree cells
    # (cube x scale / 2^depth); 0 = off. 1M-point synthetic head, depth 10: off / 0.5 / 1 / 2 merge 0 / 1.3 / 9.5 /
    # 43% of the points, Poisson + trim 98 / 127* / 66 / 23 s (*loaded machine), 4.8M / 5.2M / 4.7M / 1.1M faces,
    # accuracy 90% 0.026 / 0.026 / 0.026 / 0.021% of the diagonal; Spot capture (29k dense points): accuracy
    # (`sfm-face evaluate`) 0.213 / 0.217 / - / 0.250%. 2 meets the 30 s at depth 10 (docs/surface.md)
    dense_orientation: NormalOrientation = NormalOrientation.FACING  # how the dense cloud's normals are turned: FACING flips only
    # a normal that faces none of the cameras the point lies in front of (a PMVS patch faces its images); MEAN (before 2026-12-25)
    # flips towards the mean direction to them, which turned 9.9% of the demo's normals (15.4% of Spot's) inside out: the sides only
    # an outer phone sees obliquely (docs/surface.md, "Normals that face their phones")
    normal_neighbours: int = 20  # k of the k-NN normal estimation when the cloud has none (PCA, Hoppe et al. 1992)
    subject_radius_frames: float = 1.0  # keep points within this many half frame heights (at the median camera
    # distance) of the point the optical axes converge on: a subject every phone frames whole lies inside; the
    # demo's head and all its dense points lie within 0.8, the barn backdrop outside (measured, docs/surface.md)
    crop_quantile: float = 0.01  # robust bounds of the subject cloud: per-axis quantiles [q, 1 - q]
    crop_margin_rel: float = 0.05  # the robust box grown by this fraction of its diagonal on every side
    density_quantile: float = 0.07  # trim vertices whose Poisson density is below this quantile (unsupported surface);
    # demo dense cloud: 0.02 left 10.7% spurious area, 0.1 0.6%; Spot capture (29k dense points, depth 10):
    # 0.1 / 0.12 / 0.13 / 0.15 leave 1.10 / 0.70 / 0.57 / 0.39% spurious, accuracy 90% over all the mesh
    # 0.69 / 0.50 / 0.41 / 0.29%, completeness 65.9 / 65.1 / 64.5 / 63.1% (measured, docs/surface.md). Those were with the normals
    # turned inside out on the sides (dense_orientation MEAN), whose double sheets Poisson made dense; with the normals of the dense
    # stage the sides only one phone sees are the least dense surface: demo texture PSNR 28.64 / 29.35 / 30.82 / 30.77 dB at
    # 0.15 / 0.10 / 0.07 / 0.05, 0.07 the largest that meets the 30 dB bound (docs/surface.md, "Normals that face their phones")
    unseen_density_quantile: float = 0.15  # ... and the surface no view sees (inside its silhouette, first along its ray) below
    # this one: Poisson's closing of what no phone filmed, which no picture shows (needs WS/masks; else density_quantile alone);
    # 0.15 was the quantile for all the surface before; Spot spurious area 3.01 -> 2.36%, PSNR unchanged (0.30: 2.13%)
    max_distance_rel: float = 0.01  # trim vertices further than this fraction of the cloud diagonal from any input
    # point (issue 9: no spurious surface beyond 2% of the GT diagonal over more than 1% of the area)
    max_distance_spacings: float = 6.0  # ... or further than this many median point spacings, whichever is larger
    fill_hole_edges: int = 100  # close the holes the trimming left whose boundary loop has at most this many edges, each with a
    # fan around its centroid (surface.poisson.fill_holes; the open side no phone sees is one far longer loop); 0: off.
    # Chosen on Spot (its loops of 3-63 edges closed: PSNR unchanged; its 177- and 193-edge loops too: chart 29.13 -> 28.84,
    # blend 30.80 -> 30.52 dB, a fan is too flat for them); on the demo it closes 19 loops of 3-77 edges: chart 27.89 ->
    # 28.32, blend 28.92 -> 29.34 dB; mesh accuracy 90% and completeness within 0.0003 points of before (docs/surface.md,
    # "Holes and the texture PSNR")
    hull: bool = True  # pull the trimmed surface back inside the subject's silhouettes (WS/masks; surface/hull.py): vertices outside
    # one move inwards along their normals, those no move brings inside go. Spot, GT masks: the box's x / y ends stood 6-30 mm outside
    # the true surface, outside the masks in 2-4 views (docs/surface.md, "Inside the silhouettes")
    hull_margin_px: float = 1.0  # the masks (and the dense points' footprint) grown by this many pixels: a vertex on the rim stays
    hull_max_move_rel: float = 0.03  # the longest inward move, as a share of the trimmed mesh's diagonal (farther out: removed)
    hull_steps: int = 30  # depths tried up to hull_max_move_rel (the first that is inside every silhouette is taken)
    hull_footprint: bool | None = None  # add the dense points' footprint to the masks; None: only with the subject stage's own
    # masks (they can miss a horn the dense stage found beyond them), not with masks the user gave
    keep_component_ratio: float = 0.1  # keep connected components with at least this share of the largest's triangles
    target_faces: int = 0  # quadric edge collapse to this many triangles (Garland & Heckbert 1997); 0 = keep all;
    # seed 001 animates faces at ~1700 polygons
    min_points: int = 50  # fewer input points (after cropping) is an error: Poisson needs a sampled surface
    threads: int = 1  # Poisson threads (-1: all cores). One: Open3D's threaded Poisson sums in the order threads finish, so two runs
    # differ in the last bits and now and then by a triangle (the 480x270 sample: 43243 vs 43244); one thread gives the same mesh every
    # run for ~10% more time (demo depth 10: 6.3-7.1 s against 5.3-6.2 s on 2 cores; 1M head: 30 s against 23-25 s)
    # More threads also risk a crash: Open3D's threaded Poisson segfaults now and then (Open3D issue 6828; about one call in
    # 2000 small ones here), which kills the run with no message (the stage's outputs are atomic, so a rerun resumes)

    def __post_init__(self) -> None:
        check_value(self, "octree_depth", lo=1, hi=16, integer=True, flag="--octree-depth",
                    why="seed 002: 5 outline, 7 shape, 10-12 detail; default 10")
        check_value(self, "density_quantile", lo=0, hi=0.99, flag="--density-quantile", why="0 keeps every vertex; default 0.07")
        check_value(self, "unseen_density_quantile", lo=0, hi=0.99, why="the quantile for the surface no view sees")
        check_value(self, "target_faces", lo=0, integer=True, flag="--target-faces", why="0 = no simplification")
        check_value(self, "min_points", lo=4, integer=True)
        check_value(self, "crop_quantile", lo=0, hi=0.49)
        check_value(self, "keep_component_ratio", lo=0, hi=1)
        check_value(self, "fill_hole_edges", lo=0, integer=True, why="0 = off; the longest boundary loop closed")
        check_value(self, "hull_steps", lo=1, integer=True)
        check_value(self, "hull_margin_px", lo=0)
        check_value(self, "hull_max_move_rel", lo=0, hi=1)
        for name in ("point_weight", "crop_margin_rel", "max_distance_rel", "max_distance_spacings", "thin_voxel_cells",
                     "subject_radius_frames"):
            check_value(self, name, lo=0)
        check_value(self, "scale", lo=1.0, hi=4.0)
        check_value(self, "normal_neighbours", lo=3, integer=True)
        if self.threads != -1:
            check_value(self, "threads", lo=1, integer=True, why="or -1 for all cores")
