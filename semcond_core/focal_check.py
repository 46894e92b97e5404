"""Does the camera fit the pose's own evidence? A focal-length check of an accepted pose.

A CameraInfo whose focal length is wrong (another lens, another zoom, a guess such as 1.2·max(W, H), one
shared focal length for photos of many cameras) still gives PnP a pose with hundreds of inliers: the pose
absorbs the error by moving along the view and turning, and its covariance — which assumes the camera is
right — claims millimetres. Measured on the synthetic room (f = 525 px): a focal length 15 % too long puts
every pose ~0.3 m off at NEES ~2·10⁴, 46 % too long (the 1.2·max guess) ~0.95 m.

The inliers say so themselves: refined with the focal length free (Gauss–Newton, Cauchy loss, from the
accepted pose; ~1–2 ms), they put it at ``f̂``. When ``f̂`` differs from the camera's ``f`` by more than ``max_deviation``
*and* by more than ``min_sigmas`` standard deviations of its estimate (so a view that does not determine
the focal length — narrow field of view, few or planar points — is never refused for it), the pose is
refused as ``camera_mismatch``: the camera does not fit the image. A pose we publish must be right.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import CAMERA_MODELS, Camera, Pose

#: parameters that scale with the focal length, per camera model (CAMERA_MODELS names)
_FOCAL_NAMES = ("f", "fx", "fy")


@dataclass(frozen=True)
class FocalCheckConfig:
    max_deviation: float | None = 0.08   # |f̂/f − 1| above this … (None = off)
    min_sigmas: float = 5.0              # … and above this many σ of the estimate: camera_mismatch
    loss_scale: float = 1.0              # px, Cauchy scale of the focal-free refinement (as pycolmap's refinement)


@dataclass(frozen=True)
class FocalFit:
    """The inliers' own focal length against the camera's (``ratio`` = f̂ / f; ``sigma``: σ of log f̂)."""

    focal: float
    fitted: float
    ratio: float
    sigma: float

    @property
    def sigmas(self) -> float:
        """|log(f̂ / f)| in standard deviations of the estimate."""
        return abs(math.log(self.ratio)) / self.sigma if self.sigma > 0 else math.inf


def mean_focal(camera: Camera) -> float:
    names = CAMERA_MODELS[camera.model]
    return float(np.mean([p for n, p in zip(names, camera.params) if n in _FOCAL_NAMES]))


def with_focal_scale(camera: Camera, scale: float) -> Camera:
    """``camera`` with every focal-length parameter times ``scale`` (principal point and distortion kept)."""
    names = CAMERA_MODELS[camera.model]
    params = tuple(p * scale if n in _FOCAL_NAMES else p for n, p in zip(names, camera.params))
    return Camera(camera.model, camera.width, camera.height, params)


def project(camera: Camera, points_cam: np.ndarray) -> np.ndarray:
    """``camera.project`` (OpenCV's k1 k2 p1 p2 model, which every supported model is) in numpy, without
    cv2.projectPoints' per-call cost (6 ms for 7 × 400 points): the check projects seven poses per step."""
    x = points_cam[..., 0] / points_cam[..., 2]
    y = points_cam[..., 1] / points_cam[..., 2]
    if camera.has_distortion:
        k1, k2, p1, p2 = camera.dist
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + k2 * r2)
        x, y = (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)
    K = camera.K
    return np.stack([x * K[0, 0] + K[0, 2], y * K[1, 1] + K[1, 2]], axis=-1)


def _principal_point(camera: Camera) -> np.ndarray:
    names = CAMERA_MODELS[camera.model]
    return np.array([camera.params[names.index("cx")], camera.params[names.index("cy")]])


def _gauss_newton_focal(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera, loss_scale: float,
                        settle: float = 0.0, iterations: int = 6,
                        eps: float = 1e-6) -> tuple[float, float] | None:
    """(log f̂/f, its σ): pose (left rotation vector, translation) and log focal length refined together by
    Gauss–Newton with Cauchy IRLS weights. The focal length is applied last in every model (``u = f·d(x) + c``),
    so its column is ``u − c``; the six pose columns are forward differences, all in one projection call.
    A first step smaller than ``settle`` (in log f) ends it: from the pose PnP found with the camera's focal
    length the first step is the fit to first order, and a fit that close needs no more digits."""
    from .localization import _rotvec_to_R

    c = _principal_point(camera)
    R, t, log_s = pose.R.copy(), pose.t.copy(), 0.0
    basis = [_rotvec_to_R(np.eye(3)[k] * eps) for k in range(3)]
    a2 = float(loss_scale) ** 2
    n = len(p2d)
    for _ in range(iterations):
        Rs = np.stack([R] + [B @ R for B in basis] + [R] * 3)
        ts = np.stack([t] * 4 + [t + np.eye(3)[k] * eps for k in range(3)])
        pc = p3d @ Rs.transpose(0, 2, 1) + ts[:, None, :]
        if np.any(pc[0, :, 2] <= 1e-9):
            return None
        uv = (project(camera, pc) - c) * math.exp(log_s) + c
        r = (uv[0] - p2d).ravel()
        J = np.empty((2 * n, 7))
        J[:, :6] = ((uv[1:] - uv[0]) / eps).reshape(6, -1).T
        J[:, 6] = (uv[0] - c).ravel()
        w = np.repeat(1.0 / (1.0 + (r.reshape(n, 2) ** 2).sum(axis=1) / a2), 2)
        H = J.T @ (w[:, None] * J)
        try:
            step = -np.linalg.solve(H, J.T @ (w * r))
        except np.linalg.LinAlgError:
            return None
        R, t, log_s = _rotvec_to_R(step[:3]) @ R, t + step[3:6], log_s + float(step[6])
        if abs(step[6]) < 1e-4 or abs(log_s) < settle:   # to 0.01 %, or clearly within the rule's bound
            break
    sigma2 = float(np.sum(w * r ** 2) / max(2 * n - 7, 1))
    var = float(np.linalg.pinv(H)[6, 6]) * sigma2
    if not (math.isfinite(log_s) and math.isfinite(var)):
        return None
    return log_s, math.sqrt(max(var, 0.0))


def fit_focal(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
              config: FocalCheckConfig = FocalCheckConfig()) -> FocalFit | None:
    """The inliers' own focal length, refined with the pose from ``pose`` (None: too few points, or it fails)."""
    p2d = np.asarray(p2d, np.float64).reshape(-1, 2)
    p3d = np.asarray(p3d, np.float64).reshape(-1, 3)
    if len(p2d) < 8:
        return None
    settle = 0.5 * math.log1p(config.max_deviation) if config.max_deviation else 0.0
    got = _gauss_newton_focal(pose, p2d, p3d, camera, config.loss_scale, settle)
    if got is None:
        return None
    f0 = mean_focal(camera)
    return FocalFit(f0, f0 * math.exp(got[0]), math.exp(got[0]), got[1])


def focal_mismatch(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
                   config: FocalCheckConfig = FocalCheckConfig()) -> str:
    """'' when the camera's focal length fits the inliers (or they do not determine it), else the
    ``camera_mismatch`` refusal reason."""
    if config.max_deviation is None:
        return ""
    return mismatch_reason(fit_focal(pose, p2d, p3d, camera, config), config)


def mismatch_reason(fit: FocalFit | None, config: FocalCheckConfig = FocalCheckConfig()) -> str:
    """The rule: refused when the fit is off by more than ``max_deviation`` *and* ``min_sigmas``."""
    if fit is None or config.max_deviation is None:
        return ""
    if abs(fit.ratio - 1.0) > config.max_deviation and fit.sigmas > config.min_sigmas:
        return (f"camera_mismatch: the inliers put the focal length at {fit.fitted:.0f} px, the camera says "
                f"{fit.focal:.0f} px ({fit.ratio - 1:+.0%}, {fit.sigmas:.0f} sigma): check the CameraInfo / "
                "intrinsics of this camera")
    return ""
