"""Conversions between our types and pycolmap's (the only place that knows COLMAP's +0.5 pixel centre)."""
from __future__ import annotations

import contextlib
import logging

import numpy as np

from .types import Camera, Pose

log = logging.getLogger(__name__)


@contextlib.contextmanager
def quiet_colmap(level: int = 2):
    """Silence COLMAP's glog INFO output (kept when this module's logger is at DEBUG)."""
    import pycolmap

    if log.isEnabledFor(logging.DEBUG) or not hasattr(pycolmap, "logging"):
        yield
        return
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(int(old), int(level))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _pp_idxs(cam) -> list[int]:
    idx = cam.principal_point_idxs
    return list(idx() if callable(idx) else idx)


def camera_to_pycolmap(camera: Camera, camera_id: int = 1):
    """:class:`Camera` → pycolmap.Camera (principal point shifted by +0.5 to COLMAP's convention)."""
    import pycolmap

    cam = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                          params=list(camera.params), camera_id=int(camera_id))
    params = np.array(cam.params, dtype=np.float64)
    params[_pp_idxs(cam)] += 0.5
    cam.params = params
    return cam


def camera_from_pycolmap(cam) -> Camera:
    """pycolmap.Camera → :class:`Camera` (principal point shifted by −0.5 to the OpenCV convention).

    Raises ValueError for a camera model we do not support (callers turn it into their error type)."""
    model = cam.model_name if hasattr(cam, "model_name") else cam.model.name
    params = np.array(cam.params, dtype=np.float64)
    params[_pp_idxs(cam)] -= 0.5
    return Camera(str(model), int(cam.width), int(cam.height), tuple(params))


def pose_to_rigid3d(pose: Pose):
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t)


def pose_from_rigid3d(rigid) -> Pose:
    M = np.asarray(rigid.matrix(), dtype=np.float64)
    return Pose(M[:, :3], M[:, 3])


def image_pose(image) -> Pose:
    """cam_from_world of a posed pycolmap.Image (a method in pycolmap 4, a property before)."""
    cfw = image.cam_from_world
    return pose_from_rigid3d(cfw() if callable(cfw) else cfw)
