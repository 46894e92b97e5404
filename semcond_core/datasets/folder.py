"""A folder of images without poses (e.g. for SfM). Camera from ``DIR/intrinsics.txt``
(``fx fy cx cy width height``, kept fixed), else a prior per image (:mod:`semcond_core.camera_priors`:
EXIF focal length when present, otherwise 1.2·max(W, H) at the image centre) that SfM refines."""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

from ..camera_priors import SOURCE_DEFAULT, default_camera, prior_camera
from ..errors import DatasetError
from .base import Dataset, PosedImage, finish, image_size, read_intrinsics_file, require_dir

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def load_folder(path: str | Path, frames: str = "all") -> Dataset:
    root = require_dir(path, "folder", "expected a folder of images")
    files = [p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
             and not p.name.endswith((".depth.png", ".label.png"))]
    if not files:
        raise DatasetError(f"folder dataset {root}: no images ({', '.join(IMAGE_SUFFIXES)})")
    intr = root / "intrinsics.txt"
    fixed = read_intrinsics_file(intr) if intr.is_file() else None
    stubs = [PosedImage(p.name, default_camera(1, 1), None, p) for p in files]
    selected = finish("folder", root, stubs, frames)
    images = []
    sources: Counter[str] = Counter()
    for im in selected:
        w, h = image_size(im.image_path)
        if fixed is not None:
            if (fixed.width, fixed.height) != (w, h):
                raise DatasetError(f"{intr} says {fixed.width}x{fixed.height} but {im.image_path} is {w}x{h}")
            images.append(PosedImage(im.name, fixed, None, im.image_path))
        else:
            prior = prior_camera(im.image_path, w, h)
            sources[prior.source] += 1
            images.append(PosedImage(im.name, prior.camera, None, im.image_path, camera_prior=prior))
    if sources:
        log.warning("folder %s has no intrinsics.txt: its cameras start from a prior (%s) that `map build` refines "
                    "by SfM and `localize` replaces by the map's camera of the image size (if it has exactly one); "
                    "add 'fx fy cx cy width height' to %s (or pass `map build --intrinsics FILE`) to fix them instead",
                    root, ", ".join(f"{n} images: {s if s != SOURCE_DEFAULT else 'f = 1.2·max(W, H)'}"
                                    for s, n in sorted(sources.items())), intr)
    return Dataset("folder", root, tuple(images))
