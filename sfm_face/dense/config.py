"""Options of the dense stage (PMVS-style patch densification, Furukawa & Ponce 2010)."""

from __future__ import annotations

from dataclasses import dataclass

from sfm_face.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class DenseConfig:
    """Everything `sfm-face dense` does, in one place.

    Defaults are those of PMVS2 (Furukawa & Ponce 2010, and the PMVS2 option file) unless the
    comment says they were measured with ``scripts/bench_dense.py`` (see docs/dense.md).
    """

    mask_margin_px: int = 3  # masks (WS/masks: the subject's outline) are grown by this many pixels: the contour patches
    # search the silhouette inside the grown mask (every dense figure in docs/dense.md was measured with outlines grown by 3 px)
    level: int | None = None  # pyramid level of the reference samples; None: 0 up to `auto_level_pixels`, else 1 (PMVS2 uses 1)
    auto_level_pixels: float = 4.0e6  # registered pixels in all, inside the masks where an image has one (stage.resolve_level; measured:
    # Spot 4 x 960x540 = 2.1 MP, 0.2 MP in the masks, at level 0 in ~8 s; the Spot ring 15 x 960x540 = 7.8 MP, 0.8 MP in the masks, at
    # level 0 in ~30 s, docs/dense.md "Level on the Spot ring"; temple 16 x 640x480 = 4.9 MP, no masks, at level 1 in ~35-48 s)
    patch_size: int = 7  # mu: the patch is a mu x mu grid of samples (PMVS2 `wsize` 7)
    cell_size: int = 2  # beta1: cell side in pixels at `level` (PMVS2 `csize` 2)
    min_images: int = 3  # images (reference included) a patch needs (PMVS2 `minImageNum` 3)
    two_view: bool | None = None  # accept 2-image patches (`two_view_ncc`, sharp NCC peak); None: when <= 4 images are registered
    two_view_sharp_px: float = 1.0  # a 2-image patch's NCC must peak sharply: tested this many pixels (at `level`) of displacement in the other view either way
    two_view_sharp_drop: float = 0.1  # ... where its NCC must be lower by this much (patches._sharp_along_depth); 0: no test (measured on Spot, see docs/dense.md)
    two_view_sharp_rel: float = 2.0  # ... or by this times (1 - NCC) where that is less (a near-perfect match may peak broadly on smooth texture); 0: off
    two_view_ncc: float = 0.6  # NCC a 2-image patch needs besides alpha1 (>= 0.6 in all rounds, so moot at 0.6) and the sharp peak (measured on Spot: NCC > 0.88 alone 80.3%, peak test 82.4%)
    ncc_before: float = 0.4  # alpha0: NCC an image needs before optimisation (Furukawa & Ponce 2010, Sec. 4.1)
    ncc_after: float = 0.7  # alpha1: NCC an image needs after optimisation (PMVS2 `threshold` 0.7)
    ncc_relax_per_round: float = 0.05  # alpha1 drops by this each round (PMVS2 lowers its threshold by 0.05 per iteration)
    rounds: int = 3  # n: expand + filter rounds (Furukawa & Ponce 2010: 3)
    max_waves: int = 400  # expansion waves per round at most (a wave grows every patch by one cell)
    optimise_iterations: int = 2  # coordinate-search iterations (depth only while < depth_only_iterations)
    depth_only_iterations: int = 2  # coordinate-search iterations that move the depth only (measured: the normal search at a wrong depth wanders off)
    lm_iterations: int = 4  # Levenberg-Marquardt steps on depth + 2 normal angles after the coordinate search (plane test: normal 1.2 deg)
    max_optimise_views: int = 4  # optimise over at most this many views (best NCC first) besides the reference; 0: all
    depth_step_px: float = 2.0  # first depth step, in pixels of displacement in the other images; halved per iteration
    normal_step_deg: float = 16.0  # first normal-angle step in degrees; halved per iteration (measured)
    max_stretch: float = 12.0  # foreshortening-aware grids: a pair's grid is stretched up to this factor along the axis the other view compresses (photo.ref_grid); 1: square grids
    stretch_max_images: int = 2  # ... for patches whose V(p) holds at most this many images (measured on Spot: stretching 3-4-image patches too costs 0.05% accuracy)
    stretch_px: float = 0.75  # a stretched grid's step in the other view, in pixels at `level` (measured: 0.75 sharper NCC peaks than 1, 0.5 less complete)
    stretch_filter: float = 1.5  # width of the box prefilter of a stretched grid's reference samples, in grid steps (measured: 1.5 > 1 > 0)
    max_view_angle_deg: float = 85.0  # images seeing a patch beyond this angle from its normal are not in V (measured on Spot: 85 gains 2% completeness over 75)
    two_view_max_view_angle_deg: float = 88.0  # the same when 2-image patches are accepted (measured on Spot with stretched grids: 79.4% vs 76.0% at 85; on templeSparseRing 88 costs 60% more time)
    min_texture: float = 2.0  # std of the reference samples (8-bit grey levels) below which a patch is untextured (measured: 0.5 gains 1-2% completeness on Spot, but costs templeSparseRing 30% more candidates on its dark background)
    two_view_min_texture: float = 0.5  # the same (the lower of the two) when 2-image patches are accepted (measured on Spot with hole filling: 88.3% vs 86.0% completeness at 2)
    harris_features: int = 3000  # Harris corners per image for seeds (Shi & Tomasi 1994 goodFeaturesToTrack)
    dog_features: int = 3000  # difference-of-Gaussian (SIFT detector) blobs per image for seeds
    seed_block_px: int = 32  # features are thinned to the strongest `seed_per_block` per block of this side (PMVS2: 32)
    seed_per_block: int = 4  # per detector (PMVS2: 4); 0 keeps them all
    epipolar_px: float = 2.0  # a seed match lies this close to the epipolar line (Furukawa & Ponce 2010: 2 px)
    seed_neighbours: int = 4  # each image is matched with this many neighbours (smallest angle between optical axes)
    use_sparse_points: bool = True  # the sparse model's 3D points seed patches too
    depth_margin_cells: float = 2.0  # depth tests: a patch is in front of / behind another beyond this many cell footprints
    slope_margin_max_deg: float = 80.0  # depth margins grow with the patch's slope in the view up to this angle (patches._margin); 0: off
    neighbour_share: float = 0.25  # neighbourhood filter: share of n-adjacent neighbours needed (Furukawa & Ponce 2010: 0.25)
    two_view_neighbour_share: float = 0.6  # the neighbourhood filter share for 2-image patches (measured on Spot: accuracy 0.22% vs 0.25% with 0.25)
    min_component: int = 30  # connected groups of fewer patches are removed (measured)
    reference_max_angle_deg: float = 60.0  # an expansion candidate takes the view of its cell as reference unless that view sees its plane beyond this angle: then the most frontal view of the parent's V* (pmvs.expand_candidates); 90: always the cell's view
    expand_best_parent: bool = True  # an empty cell next to several new patches takes its expansion candidate from the best-scoring one (its plane is the surest start; Spot nothing given, 7 renders end to end: accuracy90 0.270% -> 0.246%, completeness 90.9% -> 91.7% on average); False: the first in the 4-neighbour order
    island_seeds: bool | None = None  # at the start of rounds >= `island_from_round`, the mask cells no patch covers get seed
    # candidates from a plane sweep over the depths of the patches around them (pmvs.sweep_candidates: islands a grazing pair of
    # views leaves empty; Spot nothing given, 9 renders: completeness 89.0-93.4% -> 91.8-93.2%, docs/dense.md "Island seeds");
    # None: with 2-image patches (and masks)
    island_from_round: int = 2  # ... from this round (1-based; the first round's expansion decides where the islands are)
    island_gap_cells: float = 2.0  # ... cells at least this many cells from every occupied cell (the border is expansion's)
    island_min_cells: int = 9  # ... in connected regions of at least this many such cells (smaller holes are hole filling's)
    island_stride: int = 2  # ... every this many cells in x and y (expansion fills in between; measured on Spot seed 6: 3 lost 1.2 points)
    island_neighbours: int = 32  # ... the nearest front-most patches in the cell's view (at least `fill_min_neighbours` of them
    island_radius_cells: float = 24.0  # ... within this many cells) give the depth range and the normal
    island_depth_pad: float = 0.05  # ... their depth range in the reference view widened by this share of their median depth
    island_step_px: float = 1.0  # ... depths (uniform in inverse depth) this many pixels of displacement apart in the partner view
    island_depths: int = 96  # ... at most this many depths per cell and partner
    island_tilts_deg: tuple[float, ...] = ()  # ... normals swept besides the neighbours' mean: the reference ray tilted away
    # from the partner in their epipolar plane by these angles (a grazing partner matches only near the right normal; measured:
    # (30, 55) Spot seeds 6 / 7 92.3 / 92.1% instead of 91.8 / 91.9%, but the sample head 640x360's accuracy90 0.367 / 0.371%
    # instead of 0.360 / 0.363% on seeds 0 / 2, so off)
    island_partner_share: float = 0.25  # ... a partner view is swept where at least this share of those patches has it in V*
    max_cell_trials: int = 3  # an empty cell receives expansion candidates this many times per round at most (PMVS2 counts trials per cell); 0: no limit
    fill: bool | None = None  # holes of the surface: candidates on a paraboloid fitted to the surrounding patches, kept where photo-consistent (holes.fill_candidates); None: with 2-image patches
    fill_from_round: int = 2  # holes are filled after the expansion of this round (1-based) and of the later ones, before their filters
    fill_final: bool = True  # fill once more after the last round's filters, then filter again
    fill_passes: int = 4  # hole-filling passes each time (later passes fit to filled patches too: a pass fills a ring of each hole)
    fill_neighbours: int = 24  # patches (nearest in the cell's view) the paraboloid is fitted to
    fill_min_neighbours: int = 12  # ... at least this many of them within `fill_radius_cells`
    fill_radius_cells: float = 8.0  # ... in cells of the view
    fill_surround: float = 0.75  # the neighbours must surround the cell: mean of the unit directions to them shorter than this (0: never, 1: always)
    fill_rms_cells: float = 0.5  # rms residual of the paraboloid fit, in cell footprints, above which the neighbourhood is not one smooth surface (measured on Spot: 1.0 0.3% less complete, p90 error 0.273% vs 0.260%; 0.35 0.5% less complete)
    fill_min_texture: float = 0.5  # `min_texture` of hole candidates (their depth does not come from the texture)
    fill_ncc: float = 0.5  # NCC a hole candidate needs in at least one other view, below alpha1: the depth comes from the neighbours, the images must only not contradict it (measured on Spot: 0.6 0.6-0.9% less complete; 0.45 no gain)
    fill_grazing_deg: float = 75.0  # a hole candidate no other view matches is kept when the only others that see it see it beyond this angle from its normal (their NCC cannot judge it; score 0) and none contradicts it (holes.accept_filled; measured on Spot with our sparse model: completeness 89.4% -> 90.7%, accuracy 0.242% -> 0.253%; 80: 90.4%, 65: 90.8-91.1%); 90: off
    fill_grazing_outline_px: float = 1.0  # ... and lies inside every view's refined silhouette (patches.silhouette_edges) within this many pixels (measured on Spot: without it accuracy 0.285%; 2 px 0.262%, 0.5 px as 1 px); < 0: no such test
    contour: bool = True  # with the final fill: patches on the contour generators of the silhouettes (holes.contour_patches; needs masks)
    contour_search_px: float = 6.0  # the silhouette is searched this far inside a mask's boundary (masks grown by a few pixels)
    contour_consistency_px: float = 0.75  # ... silhouette points off the median of their 9 neighbours' offsets by more are dropped
    contour_gap_cells: float = 1.0  # the paraboloid fitted to the nearby patches must come this close (cell footprints) to the silhouette ray
    contour_normal_deg: float = 20.0  # ... and its normal this close to the visual cone's
    expand_zone_px: int = 0  # expansion and V(p) may go this far (px) beyond the (grown) masks; seeds, hole filling and the hull
    # tests stay inside them
    protrusion: bool | None = None  # after the final filters (and the rescue), expansion goes on beyond the masks, where they
    # left out a thin part of the subject coloured like the background (pmvs.protrude); None: with 2-image patches and the
    # subject stage's own masks (subject.json masks_source auto; masks you give are taken as they are)
    protrusion_share: float = 0.13  # ... up to this share of the subject's size in each view beyond the (grown) masks, the size being
    # the square root of the mask's area (Spot and the sample head at 960x540: 217-238 px, so 28-31 px; Spot seed 0: the horns,
    # 577 of the 743 GT points outside the auto masks covered, completeness 89.3% -> 90.5%): a reach that follows the image's
    # resolution and the subject's distance (at 1920x1080 the auto masks leave out 54 px of Spot's horns, 29 px at 960x540); 0: off
    protrusion_px: int | None = None  # ... a fixed reach in pixels instead of the share (0: off; the rule before 2026-12-25: 30 px)
    protrusion_waves: int | None = None  # ... in at most this many waves; None: 2.5 per cell of the largest reach (38 at 30 px, 2 px cells)
    protrusion_two_view: bool = False  # ... 2-image patches accepted there too (else `min_images`, 3; measured: Spot seed 0 90.8% vs
    # 90.5% completeness, but the sample head at 640x360 0.420% vs 0.410% accuracy, 97.3% vs 99.2% on the subject)
    protrusion_gap_cells: float = 2.0  # ... a new patch must lie within this many cell footprints of the patches already there, and
    # be n-adjacent to the nearest (the background seen past the outline is not)
    zone_floor_margin: float = 0.02  # ... patches beyond the masks less than this share of the camera distance above the floor plane,
    # or below it, are the floor at the subject's feet (pmvs.find_support, patches.on_support; Spot seed 0: 377 patches); 0: no test
    zone_floor_tilt_deg: float = 15.0  # ... the floor's normal, and its patches' normals, lie within this angle of the cameras' up
    zone_floor_min_patches: int = 100  # ... and it holds at least this many of the patches beyond the masks
    zone_floor_hypotheses: int = 256  # ... planes tried (one through each of this many patches, seeded)
    rescue: bool | None = None  # after the final filters, patches the visibility filter removed come back where their reference
    # cell is still empty and the surface around them agrees (pmvs.rescue_removed); None: with 2-image patches
    rescue_not_sharp: bool = True  # ... and so do the 2-image expansion patches that failed only the depth-peak test (the images
    # leave their depth open, the surface around them fixes it; Spot seed 0: +0.2% completeness)
    rescue_passes: int = 4  # rescue passes (a later pass counts the patches an earlier one brought back; Spot seed 0: 1 pass 0.3% less)
    rescue_radius_cells: float = 6.0  # a removed patch comes back when at least `rescue_neighbours` kept patches lie within this
    # many cell footprints (Spot seed 0: 3 footprints and 8 neighbours +0.2% completeness, 5 and 8 +1.0%) ...
    rescue_neighbours: int = 10  # ...
    rescue_share: float = 0.85  # ... and at least this share of them are n-adjacent to it (the neighbourhood filter asks 0.25 / 0.6;
    # Spot seed 0: 0.8 and 0.9 within 0.1% of completeness and 0.003% of accuracy)
    rescue_normal_deg: float = 30.0  # ... n-adjacent neighbours' normals must also lie within this angle of its normal (Spot seed 0:
    # 30, 45 and 90 degrees within 0.03% of completeness and accuracy; a patch turned 40 degrees from a plane stays out)
    max_references: int = 0  # patches are reconstructed in at most this many images (their reference images), spread over the
    # viewing directions (pmvs.choose_references; PMVS2's target images), the others take part as views only; 0: every image
    # (PMVS2's default). Rig mode sets it (pipeline.rig_dense_config; docs/rig.md "Many views")
    max_views: int = 0  # V(p) holds the reference and at most this many other views, those that see the patch most frontally
    # (patches.best_views); 0: every view that sees it (PMVS2). Rig mode sets it (docs/rig.md "Many views")
    max_patches: int = 2_000_000  # stop expanding beyond this many patches (memory guard, ~0.2 GiB)
    batch: int = 4096  # patches optimised together (bounds memory: batch x 9 x images x mu^2 floats)

    def __post_init__(self) -> None:
        if self.patch_size < 3 or self.patch_size % 2 == 0:
            raise ConfigError(f"patch_size={self.patch_size}: must be odd and >= 3; use 5, 7 or 9")
        if self.level is not None and (self.level < 0 or self.level > 4):
            raise ConfigError(f"--level {self.level}: must be in 0..4; use 0 (full size) or 1 (half)")
        if self.min_images < 2:
            raise ConfigError(f"--min-images {self.min_images}: must be >= 2; use 3 (PMVS2) or 2 with --two-view")
        if self.mask_margin_px < 0:
            raise ConfigError(f"mask_margin_px={self.mask_margin_px}: must be >= 0; use 3")
        if self.expand_zone_px < 0:
            raise ConfigError(f"expand_zone_px={self.expand_zone_px}: must be >= 0 (0: off); use 0")
        if (not self.zone_floor_margin >= 0 or not 0 <= self.protrusion_share <= 1 or (self.protrusion_px is not None and self.protrusion_px < 0)
                or (self.protrusion_waves is not None and self.protrusion_waves < 1) or not self.protrusion_gap_cells > 0):
            raise ConfigError(f"zone_floor_margin={self.zone_floor_margin}, protrusion_share={self.protrusion_share}, protrusion_px="
                              f"{self.protrusion_px}, protrusion_waves={self.protrusion_waves}, protrusion_gap_cells={self.protrusion_gap_cells}: "
                              "need a margin >= 0, a share in [0, 1], pixels >= 0 or None, waves >= 1 or None and a gap > 0; "
                              "use 0.02, 0.13, None, None and 2")
        if not 0 < self.zone_floor_tilt_deg < 90 or self.zone_floor_min_patches < 3 or self.zone_floor_hypotheses < 1:
            raise ConfigError(f"zone_floor_tilt_deg={self.zone_floor_tilt_deg}, zone_floor_min_patches={self.zone_floor_min_patches}, "
                              f"zone_floor_hypotheses={self.zone_floor_hypotheses}: need 0 < tilt < 90, >= 3 patches, >= 1 hypothesis; "
                              "use 15, 100 and 256")
        if self.rescue_neighbours < 1 or self.rescue_passes < 1 or self.rescue_radius_cells <= 0 or not 0.0 <= self.rescue_share <= 1.0:
            raise ConfigError(f"rescue_neighbours={self.rescue_neighbours}, rescue_passes={self.rescue_passes}, rescue_radius_cells="
                              f"{self.rescue_radius_cells}, rescue_share={self.rescue_share}: need integers >= 1, a radius > 0 and a share "
                              "in [0, 1]; use 10, 4, 6 and 0.85")
        if (self.island_from_round < 1 or self.island_stride < 1 or self.island_min_cells < 1 or self.island_depths < 2 or self.island_neighbours < 1
                or not self.island_step_px > 0 or not self.island_radius_cells > 0 or not self.island_depth_pad >= 0
                or not 0.0 <= self.island_partner_share <= 1.0 or not all(0 <= t < 90 for t in self.island_tilts_deg)):
            raise ConfigError(f"island_from_round={self.island_from_round}, island_stride={self.island_stride}, island_min_cells="
                              f"{self.island_min_cells}, island_depths={self.island_depths}, island_neighbours={self.island_neighbours}, "
                              f"island_step_px={self.island_step_px}, "
                              f"island_radius_cells={self.island_radius_cells}, island_depth_pad={self.island_depth_pad}, "
                              f"island_partner_share={self.island_partner_share}, island_tilts_deg={self.island_tilts_deg}: need integers "
                              ">= 1 (depths >= 2), a step and a radius > 0, a pad >= 0, a share in [0, 1] and tilts in [0, 90); use 2, 2, 9, "
                              "96, 32, 1, 24, 0.05, 0.25 and () or (30, 55)")
        if self.rounds < 1:
            raise ConfigError(f"--rounds {self.rounds}: must be >= 1; use 3")
        if self.cell_size < 1 or self.optimise_iterations < 1:
            raise ConfigError("cell_size and optimise_iterations must be >= 1; use the defaults 2 and 5")
