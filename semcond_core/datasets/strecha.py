"""Strecha et al. (CVPR 2008) multi-view scenes with ground-truth ``.camera`` files.

``SCENE_DIR/gt_dense_cameras/NAME.camera`` (or ``NAME.camera`` next to the images) holds, one block per line:
rows 1–3 K, row 4 radial distortion (k1 k2 k3), rows 5–7 R (camera-to-world rotation), row 8 C (camera
centre, world), row 9 ``W H``. A world point X projects as x ~ K Rᵀ (X − C). Images are
``SCENE_DIR/images/NAME`` or ``SCENE_DIR/NAME``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..types import Camera, Pose
from .base import Dataset, PosedImage, check_rotation, data_lines, finish, parse_floats, require_dir

_ROW_SIZES = (3, 3, 3, 3, 3, 3, 3, 3, 2)


def read_camera_file(path: Path) -> tuple[Camera, Pose]:
    """Parse one Strecha ``.camera`` file → (camera, cam_from_world)."""
    lines = data_lines(path)
    if len(lines) != len(_ROW_SIZES):
        raise DatasetError(f"{path}: expected 9 lines (K, distortion, R, C, 'W H'), found {len(lines)}")
    rows = [parse_floats(path, n, ln, expected=k) for (n, ln), k in zip(lines, _ROW_SIZES)]
    K = np.array(rows[0:3])
    if abs(K[2, 2]) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{path}, lines {lines[0][0]}-{lines[2][0]}: K is not a calibration matrix")
    K = K / K[2, 2]
    k1, k2, k3 = rows[3]
    if k3 != 0:
        raise DatasetError(f"{path}, line {lines[3][0]}: third radial coefficient k3 is not supported")
    R_wc = check_rotation(np.array(rows[4:7]), f"{path}, lines {lines[4][0]}-{lines[6][0]} (R)")
    C = np.array(rows[7])
    w, h = rows[8]
    if w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise DatasetError(f"{path}, line {lines[8][0]}: image size must be two positive integers, "
                           f"got {lines[8][1].strip()!r}")
    dist = np.array([k1, k2, 0.0, 0.0]) if (k1 or k2) else None
    camera = Camera.from_K(K, int(w), int(h), dist)
    R = R_wc.T
    return camera, Pose(R, -R @ C)


def _camera_files(root: Path) -> list[Path]:
    for d in (root / "gt_dense_cameras", root / "images", root):
        files = sorted(d.glob("*.camera")) if d.is_dir() else []
        if files:
            return files
    raise DatasetError(f"strecha dataset {root}: no .camera files in gt_dense_cameras/, images/ or the folder itself")


def load_strecha(path: str | Path, frames: str = "all") -> Dataset:
    root = require_dir(path, "strecha", "expected a scene folder with gt_dense_cameras/ and images/")
    images = []
    for cam_path in _camera_files(root):
        img_name = cam_path.name[: -len(".camera")]
        candidates = [root / "images" / img_name, root / img_name, cam_path.parent / img_name]
        img_path = next((p for p in candidates if p.is_file()), None)
        if img_path is None:
            raise DatasetError(f"strecha dataset {root}: image {img_name} for {cam_path} not found "
                               f"(looked in {root / 'images'} and {root})")
        camera, pose = read_camera_file(cam_path)
        images.append(PosedImage(img_name, camera, pose, img_path))
    return finish("strecha", root, images, frames)
