"""Options of `sfm-face texture` (visibility, view weighting, labelling, charts, levelling, atlas)."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class BlendMode(enum.StrEnum):
    """How the colours of the cameras that see a face are combined (the atlas is made of charts in every mode)."""

    CHART = "chart"  # one view per chart: a labelling trading view quality against seams (Waechter et al. 2014), the
    # chart is that photo resampled; colours levelled across the seams, then blended at them (sharp, seams hidden)
    BLEND = "blend"  # weighted mean of all visible views, weights smoothed over vertices (smoother, no seams, blurrier)
    BEST = "best"  # the single best view per face (the labelling without its seam term: more charts), levelled


class PhotoSampling(enum.StrEnum):
    """How a photo is read between its pixel centres when a texel takes its colour (BLEND mode)."""

    LINEAR = "linear"  # bilinear (the 2x2 pixels around the point)
    CUBIC = "cubic"  # bicubic (OpenCV's, the 4x4 pixels around the point), clamped to the range of the 2x2 pixels around it:
    # a point sample of a textured surface is reconstructed more accurately between pixels, with no overshoot at an edge


@dataclass(frozen=True, kw_only=True)
class TextureConfig:
    """Everything `sfm-face texture` does (see docs/surface.md)."""

    mesh: str = ""  # mesh to texture; "" = the output of the last `sfm-face mesh` run (WS/mesh/poisson_d{D}.ply)
    texture_size: int = 2048  # side of the square atlas in texels (issue 9 default); the starting size: charts that
    # would get fewer than min_texel_scale texels per photo pixel grow it by powers of two up to max_texture_size
    # (64..16384); the 4 x 960x540 captures get 5.2-5.5 texels per pixel at 2048
    max_texture_size: int = 4096  # ceiling of that growth; 4096 holds 1,863,225 face cells of 3 texels, so the depth-10
    # Poisson meshes seen (537,893 and 639,186 faces, issue) need no simplification; 4096 loads on practically every
    # phone GPU and WebGL viewer (8192 not on all); 639,186 faces at 4096: stage peak 2.3 GiB RSS, 17 MB PNG, 47 s
    # (measured, docs/surface.md), 8192 holds 4x the texels: ~4x memory and PNG; = texture_size keeps the size fixed
    simplify_to_fit: bool = True  # a mesh with more faces than max_texture_size holds is textured as a simplified
    # copy (quadric edge collapse to the capacity, WS/mesh untouched); False: such a mesh is a ConfigError
    mode: BlendMode = BlendMode.BLEND  # view combination. BLEND (on the labelling's charts): re-rendered PSNR Spot 30.80 dB,
    # demo 29.34 against CHART's 29.13 / 28.32: a face seen by two views is off by about a pixel in the other one (the mesh's
    # error), and the weighted mean halves that error for both; CHART is sharper (docs/surface.md, "Holes and the texture PSNR")
    cos_power: float = 1.0  # weight = cos(normal, ray)^p * (focal / depth)^2: p = 1 is seed 001's cosine weight;
    # cos * (f / d)^2 is the face's projected area per unit area, i.e. its resolution in that view
    min_cos: float = 0.1  # views seeing a face at more than acos(0.1) = 84 degrees are ignored (grazing, smeared)
    mask_footprint: bool | None = None  # a view's mask or'ed with the wide parts of the mesh's footprint beyond it
    # (surface.hull.silhouette, no margin: what the mesh stage's hull step kept beyond the masks, a horn the subject stage's
    # masks missed) before a face outside the mask is taken as not seen there; None: only with the subject stage's own
    # masks (subject.json masks_source auto), masks you give are taken as they are. Spot seed 0 with auto masks: the horns
    # took no view's colour, 28.16 -> 30.9 dB (docs/surface.md "Masks that miss a horn")
    back_faces: bool = True  # a face no view sees from the front but one sees from behind (the inside of the mesh seen
    # through a hole where Poisson trimmed the near side) takes that view's colour, which is what the photo shows there;
    # False: such faces count as unseen. Spot: 17% of the faces were unseen, 8,018 of phone 1's 46,362 subject pixels
    # showed such faces from behind (docs/surface.md)
    max_views_per_face: int = 4  # each face is coloured from at most this many views, those of the highest weight (the
    # sharpest, most frontal); 0: every view that sees it. Rig mode sees a face in ~30 images (48-image video run): all of
    # them blur it and took 130 of the stage's 166 s; 4 keeps every view of a 4-phone capture
    photo_sampling: PhotoSampling = PhotoSampling.CUBIC  # how BLEND reads a photo at a texel's projection: CUBIC, bicubic
    # clamped to the 2x2 pixels around it, against LINEAR's bilinear: held-out views (textured from the other 3, then
    # re-rendered) +0.18 dB on the demo, the re-rendered views +0.2-0.6 dB (docs/surface.md, "The photos read bicubic")
    balance_exposure: bool = True  # per-image, per-channel gains from co-visible faces (least squares in log space)
    max_gain: float = 2.0  # gains are clipped to [1 / max_gain, max_gain]: a bad solve never blows an image up
    visibility_epsilon_rel: float = 1e-3  # a ray hitting within this fraction of the mesh diagonal before the face
    # still counts as seeing it (ray-cast float noise)
    fill_rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)  # colour of faces no camera sees and no colour reaches
    fill_unseen: bool = True  # faces no camera sees take the colour of the seen surface around them, spread ring by
    # ring over the mesh (bake.diffuse_face_colours) instead of fill_rgb: no grey patches beyond the phones' arc
    fill_max_rings: int = 2000  # ... at most this many rings of faces from the seen surface; farther faces keep fill_rgb
    min_cell_texels: int = 3  # side of the square cell each face no view sees gets (>= 2; such faces have no photo to
    # chart, their colour is diffused): 3 x 3 texels put 6 inside the triangle, its corners and edge midpoints; a mesh
    # with more faces than max_texture_size holds at this cell (every face could be unseen) is simplified first
    seam_cost: float = 1.0  # labelling (texture/labels.py): cost of a chart border one mean edge long, in units of the
    # data cost of a mean-area face that takes a view of zero quality instead of its best (0: the best view per face);
    # 1.0 chosen on Spot (1 / 3 / 10: PSNR 28.81 / 28.74 / 28.23 dB, 375 / 358 / 353 charts; docs/surface.md)
    label_iterations: int = 40  # sweeps of min-sum belief propagation of the labelling, then ICM to a local minimum;
    # Spot: energy 5432 with ICM alone, 3629 / 3468 / 3418 / 3390 after 20 / 40 / 60 / 132 sweeps (132: converged)
    level_colours: bool = True  # global colour levelling (Waechter et al. 2014, sec. 4.3): a per-vertex, per-view additive
    # correction, equal colours on both sides of every seam, smooth inside the charts (one sparse least-squares solve)
    level_smoothness: float = 10.0  # weight of the in-chart smoothness of that correction against the seam equality
    # (Waechter et al.'s 1 / lambda with lambda = 0.1)
    seam_band_rings: int = 6  # local blending: what levelling leaves at a seam vertex (its two sides' mean minus its
    # side) is faded into each chart over this many rings of vertices (Waechter et al.'s Poisson strip; ~10 photo
    # pixels on the demo's faces, not tuned); 0: off
    chart_padding: int = 1  # texels of gutter on every side of a packed piece (a chart or its tile): bilinear lookups at its
    # border read its own colour there (the empty texels take the colour of the nearest covered texel); Spot's fill
    # 70% with 1, 65% with 2
    chart_tile_texels: int = 128  # charts are cut into square tiles of about this many texels before packing (tile borders
    # are no seams: same photo, same levelling; interior tiles pack as full squares): atlas fill on Spot 51% with whole
    # charts, 70% with 128-texel tiles (docs/surface.md); 0: whole charts
    psnr_views: int = 4  # report.json's psnr_db: the textured mesh re-rendered from this many views (evenly spread) against
    # their photos inside their subject masks, every other pixel (0.13 s per 960x540 view); 0: not measured
    min_coverage: float = 0.8  # report.json's coverage: per view of those, the share of its subject-mask pixels whose ray
    # meets the mesh from the front; a view under this share gets a warning (surface that view films and no second
    # phone does, or a mask wider than the subject). Not tuned: a fifth of what a phone films; Spot's outer phones are at
    # 91-95%, the others and the demo's at 96-100% (docs/surface.md); 0: no warning
    min_texel_scale: float = 1.0  # atlas texels per photo pixel that a chart must get at least: below it the atlas grows
    # by doublings up to max_texture_size (then the charts are scaled down to fit); above it the charts are scaled up
    # to fill the atlas (bilinear resampling of the photo)

    def __post_init__(self) -> None:
        from sfm_face.config import check_value

        check_value(self, "fill_max_rings", lo=0, integer=True, why="rings of faces the seen colour spreads over")
        check_value(self, "seam_cost", lo=0.0, why="cost of a chart border against view quality")
        check_value(self, "label_iterations", lo=0, integer=True, why="belief-propagation rounds of the labelling")
        check_value(self, "level_smoothness", lo=0.0, why="smoothness of the levelling correction inside a chart")
        check_value(self, "seam_band_rings", lo=0, integer=True, why="rings the seam blending fades over")
        check_value(self, "chart_padding", lo=0, hi=64, integer=True, why="gutter texels around each chart")
        check_value(self, "min_texel_scale", lo=0.01, hi=16.0, why="atlas texels per photo pixel")
        check_value(self, "chart_tile_texels", lo=0, integer=True, why="tile side the charts are cut into")
        check_value(self, "psnr_views", lo=0, integer=True, why="views the texture is re-rendered from for its PSNR")
        check_value(self, "min_coverage", lo=0.0, hi=1.0, why="share of a view's subject pixels the mesh covers")
