"""A folder of images without poses (e.g. for SfM). Camera from ``DIR/intrinsics.txt``
(``fx fy cx cy width height``), else a guess fx = fy = 1.2·max(W, H) at the image centre."""
from __future__ import annotations

import logging
from pathlib import Path

from ..errors import DatasetError
from ..types import Camera
from .base import Dataset, PosedImage, finish, image_size, read_intrinsics_file, require_dir

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
GUESS_FOCAL_FACTOR = 1.2


def guess_camera(width: int, height: int) -> Camera:
    f = GUESS_FOCAL_FACTOR * max(width, height)
    return Camera("PINHOLE", width, height, (f, f, (width - 1) / 2, (height - 1) / 2))


def load_folder(path: str | Path, frames: str = "all") -> Dataset:
    root = require_dir(path, "folder", "expected a folder of images")
    files = [p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
             and not p.name.endswith((".depth.png", ".label.png"))]
    if not files:
        raise DatasetError(f"folder dataset {root}: no images ({', '.join(IMAGE_SUFFIXES)})")
    intr = root / "intrinsics.txt"
    fixed = read_intrinsics_file(intr) if intr.is_file() else None
    guessed: set[tuple[int, int]] = set()
    stubs = [PosedImage(p.name, guess_camera(1, 1), None, p) for p in files]
    selected = finish("folder", root, stubs, frames)
    images = []
    for im in selected:
        w, h = image_size(im.image_path)
        if fixed is not None:
            if (fixed.width, fixed.height) != (w, h):
                raise DatasetError(f"{intr} says {fixed.width}x{fixed.height} but {im.image_path} is {w}x{h}")
            cam = fixed
        else:
            cam = guess_camera(w, h)
            guessed.add((w, h))
        images.append(PosedImage(im.name, cam, None, im.image_path))
    if guessed:
        log.warning("folder %s has no intrinsics.txt: guessing fx = fy = %.1f·max(W, H) for %s; "
                    "add 'fx fy cx cy width height' to %s for real intrinsics",
                    root, GUESS_FOCAL_FACTOR, ", ".join(f"{w}x{h}" for w, h in sorted(guessed)), intr)
    return Dataset("folder", root, tuple(images))
