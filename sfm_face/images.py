"""Finding, checking and reading input images.

Images are read the way COLMAP reads them (EXIF orientation ignored), so that keypoints, image
sizes and the COLMAP cameras agree. That is safe because no image in ``WS/images`` carries an
EXIF orientation: a photo whose EXIF Orientation is not 1 (a phone held in portrait stores its
pixels sideways) and every HEIF photo (``.heic``/``.heif``, iPhones' default) enter the workspace
as an upright PNG copy (:func:`write_upright_png`, called by ``sparse.stage_images``), so OpenCV
(which applies the tag by default), OpenCV with ``IMREAD_IGNORE_ORIENTATION`` and pycolmap
(which ignores it) all see the same upright pixels, rotated exactly once (docs/inputs.md).
"""

from __future__ import annotations

import functools
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import numpy as np
from PIL import Image

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)

#: HEIF containers (iPhones' default photo format), decoded with pillow-heif (libheif) (lower case).
HEIF_SUFFIXES = frozenset({".heic", ".heif"})
#: File suffixes treated as images (lower case).
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm"}) | HEIF_SUFFIXES

#: EXIF Orientation (tag 0x0112) -> the Pillow transpose that shows the stored pixels upright
#: (EXIF 2.32, section 4.6.4 A; the table of ``PIL.ImageOps.exif_transpose``). 1 (or no tag) is upright.
ORIENTATION_TRANSPOSE: dict[int, Image.Transpose] = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,  # mirrored
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,  # mirrored
    5: Image.Transpose.TRANSPOSE,  # mirrored
    6: Image.Transpose.ROTATE_270,  # 90 deg clockwise: a phone held upright (portrait), the usual case
    7: Image.Transpose.TRANSVERSE,  # mirrored
    8: Image.Transpose.ROTATE_90,  # 90 deg counter-clockwise
}
_EXIF_ORIENTATION = 0x0112


@dataclass(frozen=True, kw_only=True)
class ImageInfo:
    """One input image."""

    name: str  # path relative to the input folder, POSIX separators
    path: Path  # absolute path of the file
    width: int  # pixels, upright (EXIF orientation applied): the size of the image in the workspace
    height: int  # pixels, upright
    orientation: int = 1  # EXIF Orientation of the file (1-8; 1 when absent); HEIF: 1, libheif applies its irot/imir itself

    @property
    def is_heif(self) -> bool:
        return self.path.suffix.lower() in HEIF_SUFFIXES

    @property
    def needs_copy(self) -> bool:
        """The workspace gets an upright PNG copy (a HEIF photo, or an EXIF orientation to apply), not a link."""
        return self.is_heif or self.orientation != 1

    @property
    def staged_name(self) -> str:
        """Its name in ``WS/images`` (the COLMAP image name): ``name``, or for a copy ``<stem>.png`` beside it.

        The stem is kept (``IMG_0001.HEIC`` -> ``IMG_0001.png``) so what matches images by stem (an
        intrinsics file's camera names, ground truth) still does; ``stage_images`` refuses two inputs
        that would get one name.
        """
        return str(PurePosixPath(self.name).with_suffix(".png")) if self.needs_copy else self.name


def natural_key(name: str) -> tuple[Any, ...]:
    """Sort key that orders the digits in a name as numbers (``frame_2`` before ``frame_10``, ``phone10`` after ``phone9``)."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _looks_truncated(path: Path) -> bool:
    """A JPEG whose end-of-image marker is missing was cut short (OpenCV decodes it silently)."""
    if path.suffix.lower() not in (".jpg", ".jpeg"):
        return False
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - 4096))
        tail = f.read().rstrip(b"\x00")
    return not tail.endswith(b"\xff\xd9")


def read_image(path: Path, *, grayscale: bool = False) -> np.ndarray:
    """Read an image as COLMAP does (EXIF orientation ignored).

    Returns:
        (H, W) uint8 when ``grayscale``, else (H, W, 3) uint8 in RGB order.

    Raises:
        InputError: when the file is missing, unreadable or truncated.
    """
    flags = cv2.IMREAD_IGNORE_ORIENTATION | (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read the image ({exc.strerror}); check the file exists and is readable") from None
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise InputError(f"{path}: not a readable image (corrupt or unsupported format); re-export it as JPEG/PNG or remove it")
    if _looks_truncated(path):
        raise InputError(f"{path}: the JPEG is truncated (no end marker); copy it again from the camera or remove it")
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if not grayscale:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of the stored pixels of an image file; decodes the file (checks it is readable too)."""
    image = read_image(path, grayscale=True)
    return int(image.shape[1]), int(image.shape[0])


def exif_orientation(path: Path) -> int:
    """The EXIF Orientation (1-8) of an image file; 1 when it has none, or a value outside 1-8.

    Reads the header only (JPEG's APP1, TIFF's IFD, WebP's EXIF chunk; PNG's eXIf chunk when it
    precedes the pixels, where Pillow's and OpenCV's writers put it). HEIF files are not asked:
    libheif applies their own rotation/mirror properties when decoding (the HEIF standard makes
    those, not the EXIF tag, the authority), and pillow-heif resets their EXIF tag to 1.
    """
    if path.suffix.lower() in HEIF_SUFFIXES:
        return 1
    try:
        with Image.open(path) as im:
            if im.format == "PNG" and "exif" not in im.info:
                return 1  # getexif() would decode the whole image looking for a late eXIf chunk
            value = im.getexif().get(_EXIF_ORIENTATION, 1)
    except (OSError, ValueError, SyntaxError):  # Pillow cannot parse it; OpenCV read it, so no orientation is known
        return 1
    return int(value) if isinstance(value, int) and 1 <= value <= 8 else 1


@functools.cache
def _register_heif() -> str:
    """Register pillow-heif's opener with Pillow once; returns the versions (for messages), or raises ImportError."""
    import pillow_heif

    pillow_heif.register_heif_opener()
    return f"pillow-heif {pillow_heif.__version__}, libheif {pillow_heif.libheif_version()}"


def _heif_error(path: Path, why: str) -> InputError:
    return InputError(
        f"{path}: cannot decode this HEIF photo ({why}); convert it to JPEG (iPhone: Settings > Camera > Formats > "
        "Most Compatible) or update pillow-heif (pip install -U pillow-heif)"
    )


def open_upright(path: Path) -> Image.Image:
    """Decode an image file with Pillow, upright: EXIF orientation applied (HEIF: libheif's own transforms).

    Returns:
        A loaded Pillow image whose ``info`` keeps the file's ``exif`` (Orientation set to 1) and
        ``icc_profile``, of mode L, LA, RGB, RGBA or I;16 (others are converted to RGB).

    Raises:
        InputError: the file cannot be decoded (HEIF: one line naming the fix).
    """
    heif = path.suffix.lower() in HEIF_SUFFIXES
    versions = ""
    if heif:
        try:
            versions = _register_heif()
        except ImportError as exc:
            raise _heif_error(path, f"pillow-heif is not installed: {exc}") from None
    try:
        with Image.open(path) as im:
            im.load()
            exif = im.getexif()
            icc = im.info.get("icc_profile")
            orientation = 1 if heif else exif.get(_EXIF_ORIENTATION, 1)
            method = ORIENTATION_TRANSPOSE.get(orientation) if isinstance(orientation, int) else None
            out = im.transpose(method) if method is not None else im.copy()
    except (OSError, ValueError, SyntaxError, RuntimeError, EOFError) as exc:
        if heif:
            raise _heif_error(path, f"{versions}: {' '.join(str(exc).split())}") from None  # libheif's text has line breaks
        raise InputError(f"{path}: not a readable image (corrupt or unsupported format); re-export it as JPEG/PNG or remove it") from None
    if out.mode not in ("L", "LA", "RGB", "RGBA", "I;16"):
        out = out.convert("RGBA" if "A" in out.mode or "transparency" in out.info else "RGB")
    if _EXIF_ORIENTATION in exif:
        exif[_EXIF_ORIENTATION] = 1
    out.info = {k: v for k, v in (("exif", exif.tobytes() if len(exif) else None), ("icc_profile", icc)) if v}
    return out


def write_upright_png(src: Path, dst: Path) -> dict[str, Any]:
    """Write the upright pixels of ``src`` (any readable image, HEIF included) losslessly as PNG to ``dst``.

    The EXIF block goes along (Orientation set to 1) so COLMAP still finds the camera model and
    focal length in it (pycolmap reads a PNG's eXIf chunk), and so does the ICC profile. PNG
    rather than JPEG: the copy holds exactly the pixels the decoder gave, no second round of
    compression for the features to see. zlib level 1: 3x faster than Pillow's default 6 and 12%
    larger (a 6 MP photo: 0.6 s and 6.8 MB, its JPEG 1 MB).

    Returns:
        ``{"width", "height"}`` of the written image.
    """
    upright = open_upright(src)
    upright.save(dst, format="PNG", compress_level=1, **upright.info)
    return {"width": upright.width, "height": upright.height}


def collect_images(folder: str | os.PathLike[str]) -> list[ImageInfo]:
    """Find the images in ``folder`` (recursively), check each is readable, read its EXIF orientation.

    Non-image files (``.txt`` notes, calibration files) are skipped with a log note. HEIF photos are
    decoded with pillow-heif (that is the check).

    Raises:
        InputError: the folder does not exist, is a file, holds fewer than two images, or an
            image is unreadable/truncated.
    """
    root = Path(folder).expanduser()
    if not root.exists():
        raise InputError(f"{root}: no such folder; give the folder that holds your photos")
    if not root.is_dir():
        raise InputError(f"{root}: is a file, not a folder; give the folder that holds your photos")
    images: list[ImageInfo] = []
    skipped: list[str] = []
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            skipped.append(rel.as_posix())
            continue
        if path.suffix.lower() in HEIF_SUFFIXES:
            width, height = open_upright(path).size
            orientation = 1
        else:
            width, height = image_size(path)
            orientation = exif_orientation(path)
            if orientation >= 5:  # the transposing orientations: the upright image is the other way round
                width, height = height, width
        images.append(ImageInfo(name=rel.as_posix(), path=path.absolute(), width=width, height=height, orientation=orientation))
    if skipped:
        logger.info("skipped %d non-image file(s) in %s: %s", len(skipped), root, ", ".join(skipped[:5]))
    if not images:
        raise InputError(f"{root}: no images found (looked for {', '.join(sorted(IMAGE_SUFFIXES))}); put your photos in this folder")
    if len(images) < 2:
        raise InputError(f"{images[0].path}: only one image; a reconstruction needs at least 2 overlapping photos (3 or more recommended)")
    return images
