"""Does the camera fit the pose's own evidence? A focal-length check of an accepted pose.

A CameraInfo whose focal length is wrong (another lens, another zoom, a guess such as 1.2·max(W, H), one
shared focal length for photos of many cameras) still gives PnP a pose with hundreds of inliers: the pose
absorbs the error by moving along the view and turning, and its covariance — which assumes the camera is
right — claims millimetres. Measured on the synthetic room (f = 525 px): a focal length 15 % too long puts
every pose ~0.3 m off at NEES ~2·10⁴, 46 % too long (the 1.2·max guess) ~0.95 m.

The inliers say so themselves: refined with the focal length free (Gauss–Newton, Cauchy loss, from the
accepted pose; timed on the tests' synthetic problems: ~1 ms at 400–800 inliers when the camera fits, 3–4 ms
when it is 15 % off and more steps are needed), they put it at ``f̂``. When ``f̂`` differs from the camera's ``f`` by more than ``max_deviation``
*and* by more than ``min_sigmas`` standard deviations of its estimate (so a view that does not determine
the focal length — narrow field of view, few or planar points — is never refused for it), the pose is
refused as ``camera_mismatch``: the camera does not fit the image. A pose we publish must be right.

Below that bound the error is still there (3 % too long: ~0.1 m on the tests' synthetic view, NEES ~400 with the
focal-exact covariance), and where the view does not determine the focal length no check can see it. So the
published covariance does not take the focal length as exact: :func:`focal_uncertainty` takes it to be right to
``prior_sigma`` (2 % by default) and adds what the inliers and that prior together move the pose (the ``shift``,
as ``shift shiftᵀ``) and what the focal length's remaining uncertainty adds to the pose covariance
(:meth:`CameraFit.inflate`). Both come from the check's own first linearization (two 7 × 7 solves more).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .types import CAMERA_MODELS, Camera, Pose, rotvec_to_R

#: the parameter names (CAMERA_MODELS) that scale with the focal length, in any model
_FOCAL_NAMES = ("f", "fx", "fy")


@dataclass(frozen=True)
class FocalCheckConfig:
    max_deviation: float | None = 0.08   # |f̂/f − 1| above this … (None = off)
    min_sigmas: float = 5.0              # … and above this many σ of the estimate: camera_mismatch
    loss_scale: float = 1.0              # px, Cauchy scale of the focal-free refinement (as pycolmap's refinement)
    prior_sigma: float | None = 0.02     # σ of log f to which the camera's focal length is taken to be right: the
                                         # published covariance covers the pose this and the inliers give
                                         # (focal_uncertainty; None = the covariance assumes the focal length exact)

    def __post_init__(self) -> None:
        if self.prior_sigma is not None and not self.prior_sigma > 0:
            raise ValueError(f"FocalCheckConfig.prior_sigma must be > 0 or None, got {self.prior_sigma}")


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


@dataclass(frozen=True)
class CameraFit:
    """:func:`camera_fit`'s result: the focal-length ``fit`` (None: not asked for, or the points do not give one)
    and the pose ``shift`` and ``covariance`` (6, 6×6, ROS order) of :func:`focal_uncertainty` (None: not asked)."""

    fit: FocalFit | None = None
    shift: np.ndarray | None = None
    covariance: np.ndarray | None = None

    def inflate(self, covariance: np.ndarray, factor: float = 1.0) -> np.ndarray:
        """The published covariance: ``factor ·`` (``covariance`` + the focal length's share) ``+ shift shiftᵀ``."""
        if self.shift is None or self.covariance is None:
            return covariance * factor
        return (covariance + self.covariance) * factor + np.outer(self.shift, self.shift)


def mean_focal(camera: Camera) -> float:
    names = CAMERA_MODELS[camera.model]
    return float(np.mean([p for n, p in zip(names, camera.params) if n in _FOCAL_NAMES]))


def with_focal_scale(camera: Camera, scale: float) -> Camera:
    """``camera`` with every focal-length parameter times ``scale`` (principal point and distortion kept)."""
    names = CAMERA_MODELS[camera.model]
    params = tuple(p * scale if n in _FOCAL_NAMES else p for n, p in zip(names, camera.params))
    return Camera(camera.model, camera.width, camera.height, params)


def _linearize(camera: Camera, R: np.ndarray, t: np.ndarray, log_s: float, p2d: np.ndarray, p3d: np.ndarray,
               loss_scale: float, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(J, r, w) of the reprojection residuals at (R, t, log f̂/f): the 2n × 7 Jacobian in (left rotation vector of
    R, translation, log focal length), the residuals and their Cauchy IRLS weights; None when a point is behind
    the camera. The focal length is applied last in every model (``u = f·d(x) + c``), so its column is ``u − c``;
    the six pose columns are forward differences, all in one projection call."""
    c = camera.K[:2, 2]
    basis = [rotvec_to_R(np.eye(3)[k] * eps) for k in range(3)]
    Rs = np.stack([R] + [B @ R for B in basis] + [R] * 3)
    ts = np.stack([t] * 4 + [t + np.eye(3)[k] * eps for k in range(3)])
    pc = p3d @ Rs.transpose(0, 2, 1) + ts[:, None, :]
    if np.any(pc[0, :, 2] <= 1e-9):
        return None
    uv = (camera.project(pc) - c) * math.exp(log_s) + c
    n = len(p2d)
    r = (uv[0] - p2d).ravel()
    J = np.empty((2 * n, 7))
    J[:, :6] = ((uv[1:] - uv[0]) / eps).reshape(6, -1).T
    J[:, 6] = (uv[0] - c).ravel()
    w = np.repeat(1.0 / (1.0 + (r.reshape(n, 2) ** 2).sum(axis=1) / float(loss_scale) ** 2), 2)
    return J, r, w


def _residual_sigma2(r: np.ndarray, w: np.ndarray) -> float:
    return float(np.sum(w * r ** 2) / max(len(r) - 7, 1))


def _gauss_newton_focal(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera, loss_scale: float,
                        settle: float = 0.0, iterations: int = 6,
                        first: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> tuple[float, float] | None:
    """(log f̂/f, its σ): pose (left rotation vector, translation) and log focal length refined together by
    Gauss–Newton with Cauchy IRLS weights (:func:`_linearize`; ``first``: its result at ``pose``, already computed).
    It ends when a step moves log f by less than 10⁻⁴ or the estimate is within ``settle`` (in log f) of the
    camera's: from the pose PnP found with the camera's focal length the first step is the fit to first order, and a
    fit that clearly passes the rule needs no more digits."""
    R, t, log_s = pose.R.copy(), pose.t.copy(), 0.0
    for k in range(iterations):
        lin = first if k == 0 and first is not None else _linearize(camera, R, t, log_s, p2d, p3d, loss_scale)
        if lin is None:
            return None
        J, r, w = lin
        H = J.T @ (w[:, None] * J)
        try:
            step = -np.linalg.solve(H, J.T @ (w * r))
        except np.linalg.LinAlgError:
            return None
        R, t, log_s = rotvec_to_R(step[:3]) @ R, t + step[3:6], log_s + float(step[6])
        if abs(step[6]) < 1e-4 or abs(log_s) < settle:   # to 0.01 %, or clearly within the rule's bound
            break
    var = float(np.linalg.pinv(H)[6, 6]) * _residual_sigma2(r, w)
    if not (math.isfinite(log_s) and math.isfinite(var)):
        return None
    return log_s, math.sqrt(max(var, 0.0))


def _gn_to_ros(pose: Pose) -> np.ndarray:
    """6 × 6 map of a (left rotation vector ω of R, translation δt) perturbation of cam_from_world to the ROS
    order (δc, δθ) of world_from_camera that :func:`semcond_core.localization.pose_covariance` uses:
    ``δθ = −Rᵀω``, ``δc = −Rᵀδt − Rᵀ[t]×ω``."""
    R, t = pose.R, pose.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)
    A = np.zeros((6, 6))
    A[:3, :3] = -R.T @ tx
    A[:3, 3:] = -R.T
    A[3:, :3] = -R.T
    return A


def focal_uncertainty(lin: tuple[np.ndarray, np.ndarray, np.ndarray], pose: Pose,
                      prior_sigma: float) -> tuple[np.ndarray, np.ndarray] | None:
    """What the camera's own focal-length uncertainty does to ``pose`` (its inliers' linearization ``lin`` at the
    pose, focal length free): ``(shift, covariance)``, both ROS order. The camera's focal length is taken to be
    right to ``prior_sigma`` (σ of log f); the inliers and that prior together give a focal length and with it a
    pose ``shift`` away from the published one (to first order: the first Gauss–Newton step with the prior), and
    the published covariance, which assumes the focal length exact, misses the ``covariance`` that the focal
    length's remaining uncertainty adds (the pose block of the 7-parameter covariance minus the 6-parameter one,
    at the same residual σ). A camera whose focal length the inliers find ~3 % off moves the pose by 0.1 m on
    the tests' synthetic view while its covariance claims millimetres; ``shift shiftᵀ`` covers it. None when the
    pose block is singular."""
    J, r, w = lin
    sigma2 = _residual_sigma2(r, w)
    H = J.T @ (w[:, None] * J)
    Hp = H.copy()
    Hp[6, 6] += sigma2 / prior_sigma ** 2
    try:
        step = -np.linalg.solve(Hp, J.T @ (w * r))
        cov7 = np.linalg.inv(Hp) * sigma2
        cov6 = np.linalg.inv(H[:6, :6]) * sigma2
    except np.linalg.LinAlgError:
        return None
    A = _gn_to_ros(pose)
    shift = A @ step[:6]
    extra = A @ (cov7[:6, :6] - cov6) @ A.T
    extra = 0.5 * (extra + extra.T)
    if not (np.all(np.isfinite(shift)) and np.all(np.isfinite(extra))):
        return None
    return shift, extra


def _points(p2d: np.ndarray, p3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(p2d, np.float64).reshape(-1, 2), np.asarray(p3d, np.float64).reshape(-1, 3)


def _fit(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera, config: FocalCheckConfig,
         lin: tuple[np.ndarray, np.ndarray, np.ndarray]) -> FocalFit | None:
    settle = 0.5 * math.log1p(config.max_deviation) if config.max_deviation else 0.0
    got = _gauss_newton_focal(pose, p2d, p3d, camera, config.loss_scale, settle, first=lin)
    if got is None:
        return None
    f0 = mean_focal(camera)
    return FocalFit(f0, f0 * math.exp(got[0]), math.exp(got[0]), got[1])


def fit_focal(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
              config: FocalCheckConfig = FocalCheckConfig()) -> FocalFit | None:
    """The inliers' own focal length, refined with the pose from ``pose`` (None: too few points, or it fails)."""
    p2d, p3d = _points(p2d, p3d)
    lin = _linearize(camera, pose.R, pose.t, 0.0, p2d, p3d, config.loss_scale) if len(p2d) >= 8 else None
    return None if lin is None else _fit(pose, p2d, p3d, camera, config, lin)


def camera_fit(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
               config: FocalCheckConfig = FocalCheckConfig()) -> CameraFit:
    """What the verifier needs of ``pose``'s inliers, from one linearization at the pose: the focal-length fit
    (when ``config.max_deviation`` is set: the check) and the focal length's uncertainty (when
    ``config.prior_sigma`` is set: the covariance)."""
    p2d, p3d = _points(p2d, p3d)
    if len(p2d) < 8 or (config.max_deviation is None and config.prior_sigma is None):
        return CameraFit()
    lin = _linearize(camera, pose.R, pose.t, 0.0, p2d, p3d, config.loss_scale)
    if lin is None:
        return CameraFit()
    fit = _fit(pose, p2d, p3d, camera, config, lin) if config.max_deviation is not None else None
    unc = focal_uncertainty(lin, pose, config.prior_sigma) if config.prior_sigma is not None else None
    return CameraFit(fit, *(unc if unc is not None else (None, None)))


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
