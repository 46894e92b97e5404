"""Fit a map's estimated intrinsics and 3D points to known, exact camera poses (``map align --refine``).

A similarity moves an SfM map into the frame of known poses but keeps its shape: whatever SfM got wrong
stays. On Strecha fountain-P11 (6 map images) the camera SfM estimates has its principal point at the image
centre, 5 px from the true one, and a focal length 0.9 % off, and queries localized against the aligned
map are 5.2 cm off where a map triangulated with the true poses and camera gives 0.49 cm. With the poses
known the principal point is well determined: holding every known pose fixed and bundle-adjusting the
estimated cameras (focal length, principal point, distortion) and the points recovers the principal point
within 0.5 px and the focal length within 0.1 %, and the queries fall to ≈ 1.6 cm (README, Accuracy). Images
without a known pose stay free. This trusts the poses as exact: use it with ground truth or motion capture,
not with odometry. Calibrated (``fixed``) cameras are not changed. ``PoseRefinementConfig.camera_model`` refits
the estimated cameras as another model (``map align --refine-model``): PINHOLE (fx ≠ fy) is determined by 13
Strecha images but not by 6 (README, Accuracy, "Localizing against an aligned SfM map").
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable

from .types import Camera, Pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PoseRefinementConfig:
    """What the bundle adjustment refines in the estimated cameras (poses of known images are fixed)."""

    refine_focal_length: bool = True
    refine_principal_point: bool = True
    refine_extra_params: bool = True
    camera_model: str | None = None     # refit the estimated cameras as this model (None: keep theirs)


@dataclass(frozen=True)
class PoseRefinement:
    """Images held at their known pose, the cameras before/after (id → camera) and the reprojection error."""

    num_fixed: int
    num_free: int
    cameras_before: dict[int, Camera]
    cameras_after: dict[int, Camera]
    reprojection_error: float

    def to_dict(self) -> dict:
        return {"images_fixed": self.num_fixed, "images_free": self.num_free,
                "reprojection_error": round(self.reprojection_error, 4),
                "cameras": {str(cid): {"before": list(self.cameras_before[cid].params),
                                       "after": list(cam.params)} for cid, cam in self.cameras_after.items()}}


def convert_camera(camera: Camera, model: str) -> Camera:
    """``camera`` (a pinhole or radial model: f, cx, cy[, k…]) as ``model`` with the same focal length and
    principal point; a radial coefficient is kept where ``model`` has one, the others start at 0."""
    from .types import CAMERA_MODELS

    f, cx, cy = camera.K[0, 0], camera.K[0, 2], camera.K[1, 2]
    ks = list(camera.params[3:]) if camera.model in ("SIMPLE_RADIAL", "RADIAL") else []
    names = CAMERA_MODELS[model]
    base = [f, f, cx, cy] if names[0] == "fx" else [f, cx, cy]
    extra = [0.0] * (len(names) - len(base))
    n = min(len(ks), len(extra))
    extra[:n] = ks[:n]          # k (SIMPLE_RADIAL) / k1, k2 (RADIAL, OPENCV) come first in each model
    return Camera(model, camera.width, camera.height, tuple(base + extra))


def refine_to_known_poses(rec, known: dict[str, Pose], estimated_cameras: Iterable[int],
                          config: PoseRefinementConfig = PoseRefinementConfig()) -> PoseRefinement:
    """Set the pose of every registered image of ``rec`` named in ``known`` (``cam_from_world``, already in
    the map's frame) and hold it fixed; bundle-adjust the points, the other images and the cameras in
    ``estimated_cameras`` (the rest constant; ``config.camera_model``: refitted as that model). ``rec`` is
    changed in place."""
    import pycolmap

    from .colmap_glue import camera_from_pycolmap, camera_to_pycolmap, pose_to_rigid3d, quiet_colmap

    estimated = {int(c) for c in estimated_cameras}
    before_all = {cid: camera_from_pycolmap(rec.cameras[cid]) for cid in estimated if cid in rec.cameras}
    if config.camera_model is not None:
        for cid, cam in before_all.items():
            if cam.model != config.camera_model:
                rec.cameras[cid] = camera_to_pycolmap(convert_camera(cam, config.camera_model), cid)
    ba = pycolmap.BundleAdjustmentConfig()
    fixed = free = 0
    used_cams = set()
    for iid, im in rec.images.items():
        if not im.has_pose:
            continue
        ba.add_image(iid)
        used_cams.add(int(im.camera_id))
        if im.name in known:
            rec.frames[im.frame_id].rig_from_world = pose_to_rigid3d(known[im.name])
            ba.set_constant_rig_from_world_pose(im.frame_id)
            fixed += 1
        else:
            free += 1
    for cid in used_cams - estimated:
        ba.set_constant_cam_intrinsics(cid)
    before = {cid: before_all[cid] for cid in sorted(used_cams & estimated)}
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = config.refine_focal_length
    opts.refine_principal_point = config.refine_principal_point
    opts.refine_extra_params = config.refine_extra_params
    with quiet_colmap():
        pycolmap.create_default_bundle_adjuster(opts, ba, rec).solve()
    rec.update_point_3d_errors()
    after = {cid: camera_from_pycolmap(rec.cameras[cid]) for cid in before}
    for cid in before:
        log.info("camera %d refined to the known poses: %s -> %s", cid, before[cid].params, after[cid].params)
    return PoseRefinement(fixed, free, before, after, float(rec.compute_mean_reprojection_error()))
