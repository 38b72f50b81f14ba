"""Options of the subject stage (`--subject auto|all|masks:DIR|box:X0,Y0,Z0,X1,Y1,Z1`)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from sfm_face.errors import ConfigError


class SubjectMode(enum.StrEnum):
    """How the subject is told apart from its background."""

    AUTO = "auto"  # found from the cameras and the sparse points, masks by seeded GrabCut (docs/subject.md)
    ALL = "all"  # no subject: everything the cameras see is reconstructed
    MASKS = "masks"  # the user's masks (a folder, COLMAP layout) define the subject
    BOX = "box"  # the user's box (sparse model frame) holds the subject; masks by seeded GrabCut inside it


@dataclass(frozen=True, kw_only=True)
class SubjectConfig:
    """Everything the subject stage does, in one place.

    Defaults were measured on the synthetic captures of ``scripts/bench_subject.py`` (demo head and
    Spot in a barn, 4 phones) unless the comment says otherwise; see docs/subject.md.
    """

    mode: SubjectMode = SubjectMode.AUTO  # see SubjectMode
    masks_dir: str = ""  # mode masks: folder of <image name>.png masks (COLMAP layout), 255 (non-zero) on the subject
    box: tuple[float, ...] = ()  # mode box: (x0, y0, z0, x1, y1, z1) in the frame of sparse/0
    min_axes_spread_deg: float = 5.0  # the phones' optical axes must differ by at least this (largest pairwise angle)
    # to look at one subject; parallel or diverging axes (a panorama) have no fixation point
    max_axis_miss: float = 0.35  # ... and pass within this fraction of the camera distance of their fixation point
    # (median over the cameras; hand-held phones aim roughly: kermit's 11 photos 0.03, the demo 0.01)
    frustum_share: float = 0.9  # a subject point lies inside the frame of at least this share of the registered images:
    # the phones look at the subject, the background changes from phone to phone (demo, Spot: the subject's points are
    # exactly those seen by all 4, the walls' at most by 3)
    max_radius: float = 1.0  # subject points lie within this times the median camera distance of the fixation point
    gap: float = 0.1  # a jump of this fraction of the camera distance in the points' sorted distances to the fixation
    # point ends the subject (demo, Spot: the subject ends at 0.21, the barn wall starts at 2.4) ...
    gap_rel: float = 0.25  # ... or of this fraction of the distance reached, whichever is larger
    min_points: int = 12  # fewer subject points: no subject found (the stage falls back to `all`)
    box_quantile: float = 0.01  # the subject box spans these quantiles of its points per axis (robust to strays) ...
    box_margin: float = 0.1  # ... grown by this fraction of its extent on every side
    region_margin: float = 0.5  # GrabCut may put subject pixels inside the subject box grown by this fraction of its
    # extent: the parts of the subject that only one phone sees have no sparse points (Spot: IoU 0.74-0.97 at 0.1,
    # 0.95-0.97 at 0.5)
    grabcut_iterations: int = 5  # GrabCut iterations (Rother et al. 2004; OpenCV's samples use 5)
    grabcut_max_side: int = 480  # GrabCut runs first on a copy of the crop at most this long (px), then at full size in a
    # band around that outline (segment._grabcut_two_level: kermit 640x480 4.1 s -> 1.5 s per image)
    grabcut_band_px: float = 3.0  # half-width of that band, in pixels of the small copy
    grabcut_refine_iterations: int = 2  # GrabCut iterations of the full-size pass
    seed_radius_px: int = 2  # every sparse point's observation marks a disc of this radius as sure subject/background
    hull_voxels: int = 128  # visual hull: voxels along the longest side of the grown box
    carve_tolerance_px: float = 3.0  # a voxel is carved when it projects this far outside a view's mask (hull masks)
    hull_margin_px: float = 4.0  # a mask pixel is dropped when it lies further than this from the hull's projection
    min_component_share: float = 0.01  # mask components smaller than this share of the mask are dropped

    def __post_init__(self) -> None:
        def bad(name: str, value: object, need: str) -> ConfigError:
            return ConfigError(f"subject.{name}={value!r}: {need}")

        for name in ("min_axes_spread_deg", "max_axis_miss", "frustum_share", "max_radius", "gap", "gap_rel", "box_margin",
                     "region_margin", "grabcut_band_px", "carve_tolerance_px", "hull_margin_px", "min_component_share", "box_quantile"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise bad(name, v, "must be a finite number >= 0")
        if not 0 < self.frustum_share <= 1:
            raise bad("frustum_share", self.frustum_share, "must be in (0, 1]; use 0.9")
        if not self.box_quantile < 0.5:
            raise bad("box_quantile", self.box_quantile, "must be below 0.5; use 0.01")
        for name in ("grabcut_iterations", "grabcut_refine_iterations", "grabcut_max_side", "hull_voxels", "min_points"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise bad(name, v, "must be an integer >= 1")
        if self.seed_radius_px < 0:
            raise bad("seed_radius_px", self.seed_radius_px, "must be >= 0; use 2")
        if self.mode is SubjectMode.MASKS and not self.masks_dir:
            raise ConfigError("--subject masks: give the folder, e.g. --subject masks:path/to/masks")
        if self.mode is SubjectMode.BOX:
            b = self.box
            if len(b) != 6 or not all(math.isfinite(v) for v in b):
                raise ConfigError(f"--subject box:{','.join(map(str, b))}: expected 6 finite numbers X0,Y0,Z0,X1,Y1,Z1")
            if not all(b[i] < b[i + 3] for i in range(3)):
                raise ConfigError(f"--subject box:{','.join(f'{v:g}' for v in b)}: every lower corner value must be below the upper one "
                                  "(X0 < X1, Y0 < Y1, Z0 < Z1)")


def parse_subject(text: str) -> SubjectConfig:
    """The `--subject` value to a config: ``auto``, ``all``, ``masks:DIR`` or ``box:X0,Y0,Z0,X1,Y1,Z1``.

    Raises:
        ConfigError: a malformed value, naming it and the accepted forms.
    """
    forms = "auto, all, masks:DIR or box:X0,Y0,Z0,X1,Y1,Z1"
    value = text.strip()
    kind, _, rest = value.partition(":")
    kind = kind.strip().lower()
    if kind in ("auto", "all") and not rest:
        return SubjectConfig(mode=SubjectMode(kind))
    if kind == "masks":
        if not rest.strip():
            raise ConfigError(f"--subject {text!r}: masks needs a folder, e.g. masks:path/to/masks")
        return SubjectConfig(mode=SubjectMode.MASKS, masks_dir=rest.strip())
    if kind == "box":
        try:
            box = tuple(float(v) for v in rest.split(","))
        except ValueError:
            raise ConfigError(f"--subject {text!r}: box needs 6 comma-separated numbers X0,Y0,Z0,X1,Y1,Z1") from None
        return SubjectConfig(mode=SubjectMode.BOX, box=box)
    raise ConfigError(f"--subject {text!r}: choose {forms}")
