"""Finding, checking and reading input images.

Images are read the way COLMAP reads them (EXIF orientation ignored), so that keypoints, image
sizes and the COLMAP cameras agree.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)

#: File suffixes treated as images (lower case).
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm"})


@dataclass(frozen=True, kw_only=True)
class ImageInfo:
    """One input image."""

    name: str  # path relative to the input folder, POSIX separators (the COLMAP image name)
    path: Path  # absolute path of the file
    width: int  # pixels
    height: int  # pixels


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
    """(width, height) of an image file; decodes the file (checks it is readable too)."""
    image = read_image(path, grayscale=True)
    return int(image.shape[1]), int(image.shape[0])


def collect_images(folder: str | os.PathLike[str]) -> list[ImageInfo]:
    """Find the images in ``folder`` (recursively), check each is readable.

    Non-image files (``.txt`` notes, calibration files) are skipped with a log note.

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
        width, height = image_size(path)
        images.append(ImageInfo(name=rel.as_posix(), path=path.absolute(), width=width, height=height))
    if skipped:
        logger.info("skipped %d non-image file(s) in %s: %s", len(skipped), root, ", ".join(skipped[:5]))
    if not images:
        raise InputError(f"{root}: no images found (looked for {', '.join(sorted(IMAGE_SUFFIXES))}); put your photos in this folder")
    if len(images) < 2:
        raise InputError(f"{images[0].path}: only one image; a reconstruction needs at least 2 overlapping photos (3 or more recommended)")
    return images
