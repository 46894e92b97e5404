"""Microsoft 7-Scenes loader (original layout), also used for the synthetic scene.

Layout of ``ROOT/SCENE``::

    TrainSplit.txt, TestSplit.txt      "sequenceN" per line (optional; needed for --frames train|test)
    intrinsics.txt                     optional, one line "fx fy cx cy width height"
    seq-XX/frame-NNNNNN.color.png|jpg  colour
    seq-XX/frame-NNNNNN.depth.png      16-bit depth, millimetres, 65535 (and 0) = invalid
    seq-XX/frame-NNNNNN.pose.txt       4×4 camera-to-world

Without ``intrinsics.txt`` the common 7-Scenes setting fx = fy = 585, cx = 320, cy = 240 at 640×480 is
used (rescaled if the images have another size). Note that in the real 7-Scenes data depth and colour
come from two uncalibrated sensors and are not registered; the synthetic scene's are.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..types import Camera, Pose
from .base import (Dataset, PosedImage, check_rotation, data_lines, finish, image_size, parse_floats,
                   read_intrinsics_file, require_dir)
from .selection import read_split_file

log = logging.getLogger(__name__)

DEFAULT_CAMERA = Camera("PINHOLE", 640, 480, (585.0, 585.0, 320.0, 240.0))
_COLOR_SUFFIXES = (".color.png", ".color.jpg")


def read_pose_file(path: Path) -> Pose:
    """A 7-Scenes ``pose.txt`` (4×4 camera-to-world) → ``cam_from_world``."""
    lines = data_lines(path)
    if len(lines) != 4:
        raise DatasetError(f"{path}: expected a 4×4 matrix (4 lines of 4 numbers), found {len(lines)} lines")
    T = np.array([parse_floats(path, n, ln, expected=4) for n, ln in lines], dtype=np.float64)
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-4:
        raise DatasetError(f"{path}, line {lines[3][0]}: last row of a rigid transform must be '0 0 0 1', "
                           f"got {lines[3][1].strip()!r}")
    R = check_rotation(T[:3, :3], f"{path} (rows 1-3, columns 1-3)")
    world_from_cam = Pose(R, T[:3, 3])
    return world_from_cam.inverse()


def write_pose_file(path: Path, cam_from_world: Pose) -> None:
    """Write ``cam_from_world`` as a 7-Scenes camera-to-world 4×4 ``pose.txt``."""
    T = cam_from_world.inverse().matrix
    Path(path).write_text("".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in T))


def _scene_camera(root: Path, first_image: Path) -> Camera:
    intr = root / "intrinsics.txt"
    w, h = image_size(first_image)
    if intr.is_file():
        cam = read_intrinsics_file(intr)
        if (cam.width, cam.height) != (w, h):
            raise DatasetError(f"{intr} says {cam.width}x{cam.height} but {first_image} is {w}x{h}")
        return cam
    if (w, h) == (DEFAULT_CAMERA.width, DEFAULT_CAMERA.height):
        return DEFAULT_CAMERA
    log.warning("%s: images are %dx%d, not 640x480; rescaling the default 7-Scenes intrinsics "
                "(add an intrinsics.txt to set them)", root, w, h)
    return DEFAULT_CAMERA.scaled(w / DEFAULT_CAMERA.width, h / DEFAULT_CAMERA.height)


def _splits(root: Path) -> dict[str, frozenset[str]] | None:
    files = {"train": root / "TrainSplit.txt", "test": root / "TestSplit.txt"}
    splits = {k: read_split_file(p) for k, p in files.items() if p.is_file()}
    return splits or None


def load_7scenes(path: str | Path, frames: str = "all", kind: str = "7scenes") -> Dataset:
    """Load ``ROOT/SCENE`` in the original 7-Scenes layout, with the frame selection applied."""
    root = require_dir(path, kind, "expected ROOT/SCENE containing seq-XX/ folders")
    seq_dirs = sorted(p for p in root.glob("seq-*") if p.is_dir())
    if not seq_dirs:
        raise DatasetError(f"{kind} dataset {root}: no seq-XX/ folders (is this a 7-Scenes scene directory?)")
    color: dict[str, Path] = {}
    for seq in seq_dirs:
        for p in sorted(seq.iterdir()):
            if p.name.endswith(_COLOR_SUFFIXES):
                name = f"{seq.name}/{p.name}"
                color[name] = p
    if not color:
        raise DatasetError(f"{kind} dataset {root}: no frame-NNNNNN.color.png|jpg files in "
                           f"{', '.join(s.name for s in seq_dirs)}")
    camera = _scene_camera(root, next(iter(color.values())))
    splits = _splits(root)
    stubs = [PosedImage(name, camera, None, p) for name, p in color.items()]
    # select first (by name), then parse only the chosen frames' poses
    selected = finish(kind, root, stubs, frames, splits)
    images = []
    for im in selected:
        stem = im.image_path.name
        for suf in _COLOR_SUFFIXES:
            if stem.endswith(suf):
                stem = stem[: -len(suf)]
        pose_path = im.image_path.with_name(stem + ".pose.txt")
        depth_path = im.image_path.with_name(stem + ".depth.png")
        pose = read_pose_file(pose_path) if pose_path.is_file() else None
        images.append(PosedImage(im.name, camera, pose, im.image_path,
                                 depth_path if depth_path.is_file() else None, 0.001))
    missing = sum(im.cam_from_world is None for im in images)
    if missing:
        log.warning("%s: %d of %d frames have no pose.txt", root, missing, len(images))
    return Dataset(kind, root, tuple(images), splits)
