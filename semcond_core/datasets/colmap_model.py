"""COLMAP sparse model (text or binary) as a dataset.

``DIR`` is the model folder itself or holds it as ``sparse/``, ``sparse/0``, ``sfm/`` or ``sfm/0``. Image
files are looked up as ``DIR/images/NAME``, ``DIR/NAME`` or next to the model. COLMAP's principal point
(pixel centre at +0.5) is converted to the OpenCV convention used everywhere else (``cx - 0.5``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..colmap_glue import camera_from_pycolmap, camera_to_pycolmap, pose_from_rigid3d
from ..errors import DatasetError
from ..types import CAMERA_MODELS, Camera, Pose
from .base import Dataset, PosedImage, finish, require_dir

_MODEL_SUBDIRS = ("", "sparse", "sparse/0", "sfm", "sfm/0")



def find_model_dir(root: Path) -> Path:
    for sub in _MODEL_SUBDIRS:
        d = root / sub if sub else root
        if any((d / f"cameras.{ext}").is_file() for ext in ("txt", "bin")):
            return d
    raise DatasetError(f"colmap dataset {root}: no COLMAP model (cameras.txt|bin) in "
                       f"{', '.join(s or '.' for s in _MODEL_SUBDIRS)}")


def camera_from_colmap(cam) -> Camera:
    """pycolmap.Camera → :class:`Camera` (principal point shifted by −0.5 to the OpenCV convention)."""
    try:
        return camera_from_pycolmap(cam)
    except ValueError as err:
        raise DatasetError(f"COLMAP camera {cam.camera_id}: {err} (supported: {', '.join(CAMERA_MODELS)})") from None


camera_to_colmap = camera_to_pycolmap


def load_colmap(path: str | Path, frames: str = "all") -> Dataset:
    root = require_dir(path, "colmap", "expected a COLMAP model folder (or one holding sparse/ or sfm/)")
    model_dir = find_model_dir(root)
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as err:  # pycolmap raises ValueError/RuntimeError with its own text
        raise DatasetError(f"cannot read COLMAP model {model_dir}: {err}") from None
    cameras = {cid: camera_from_colmap(c) for cid, c in rec.cameras.items()}
    search = [root / "images", root, model_dir, model_dir / "images"]
    images = []
    for _, img in sorted(rec.images.items()):
        path_ = next((d / img.name for d in search if (d / img.name).is_file()), None)
        if path_ is None:
            raise DatasetError(f"colmap dataset {root}: image file {img.name!r} not found "
                               f"(looked in {', '.join(str(d) for d in search)})")
        pose = None
        if img.has_pose:
            cfw = img.cam_from_world
            pose = pose_from_rigid3d(cfw() if callable(cfw) else cfw)
        images.append(PosedImage(img.name, cameras[img.camera_id], pose, path_))
    return finish("colmap", root, images, frames)
