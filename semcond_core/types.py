"""Core value types shared by every module.

Conventions:
- Pixel coordinates are OpenCV-style: the centre of the top-left pixel is (0, 0).
  COLMAP puts it at (0.5, 0.5); convert with ``+0.5`` only at the pycolmap boundary.
- ``Pose`` is always ``cam_from_world``: ``x_cam = R @ x_world + t`` (COLMAP / hloc convention).
- Quaternions are (w, x, y, z), Hamilton, as in COLMAP and hloc result files.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

# Camera models we understand, with their COLMAP parameter names.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


@dataclass(frozen=True)
class Camera:
    """Intrinsics in COLMAP's model/parameter order (principal point in OpenCV pixel convention)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"unsupported camera model {self.model!r}; supported: {', '.join(CAMERA_MODELS)}")
        if len(self.params) != len(CAMERA_MODELS[self.model]):
            raise ValueError(
                f"camera model {self.model} takes {len(CAMERA_MODELS[self.model])} params, got {len(self.params)}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, dist: np.ndarray | None = None) -> "Camera":
        """Pinhole (or OpenCV when ``dist`` = k1 k2 p1 p2 [k3=0] is non-zero) camera from a 3×3 K."""
        K = np.asarray(K, dtype=np.float64)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if dist is not None and np.any(np.abs(np.asarray(dist, dtype=np.float64)) > 0):
            d = np.zeros(4)
            dd = np.asarray(dist, dtype=np.float64).ravel()
            if dd.size > 4 and np.any(np.abs(dd[4:]) > 0):
                raise ValueError("only k1 k2 p1 p2 distortion is supported (k3.. must be 0)")
            d[: min(4, dd.size)] = dd[:4]
            return cls("OPENCV", int(width), int(height), (fx, fy, cx, cy, *d))
        return cls("PINHOLE", int(width), int(height), (fx, fy, cx, cy))

    @property
    def K(self) -> np.ndarray:
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            f, cx, cy = p[0], p[1], p[2]
            fx = fy = f
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)

    @property
    def dist(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2)."""
        p = self.params
        if self.model == "SIMPLE_RADIAL":
            return np.array([p[3], 0, 0, 0], dtype=np.float64)
        if self.model == "RADIAL":
            return np.array([p[3], p[4], 0, 0], dtype=np.float64)
        if self.model == "OPENCV":
            return np.array(p[4:8], dtype=np.float64)
        return np.zeros(4)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def scaled(self, sx: float, sy: float | None = None) -> "Camera":
        """Camera for the image resized by (sx, sy), pixel-centre convention c' = (c + 0.5)·s − 0.5."""
        sy = sx if sy is None else sy
        K = self.K
        K2 = K.copy()
        K2[0, 0] *= sx
        K2[1, 1] *= sy
        K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera.from_K(K2, round(self.width * sx), round(self.height * sy),
                             self.dist if self.has_distortion else None)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project (…, 3) camera-frame points to (…, 2) pixels: OpenCV's k1 k2 p1 p2 model, which every supported
        model is (``dist``; none for the pinhole ones). numpy, not ``cv2.projectPoints`` (its per-call cost was
        most of the time of the covariance's and the camera-fit check's many small projections)."""
        p = np.asarray(points_cam, dtype=np.float64)
        x = p[..., 0] / p[..., 2]
        y = p[..., 1] / p[..., 2]
        if self.has_distortion:
            k1, k2, p1, p2 = self.dist
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + k2 * r2)
            x, y = (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)
        K = self.K
        return np.stack([x * K[0, 0] + K[0, 2], y * K[1, 1] + K[1, 2]], axis=-1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """N×2 pixels → N×2 normalised camera coordinates (undistorted)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.has_distortion:
            import cv2
            return cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        K = self.K
        return np.stack([(px[:, 0] - K[0, 2]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1]], axis=1)

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params)}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Camera":
        return cls(str(d["model"]), int(d["width"]), int(d["height"]), tuple(d["params"]))


def rotvec_to_R(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=np.float64)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th ** 2 * (K @ K)


def _quat_to_R(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _R_to_quat(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


@dataclass(frozen=True)
class Pose:
    """Rigid transform ``cam_from_world``: x_cam = R x_world + t."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise ValueError("pose contains non-finite values")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_qt(cls, qvec, tvec) -> "Pose":
        return cls(_quat_to_R(np.asarray(qvec, dtype=np.float64)), np.asarray(tvec, dtype=np.float64))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Pose":
        T = np.asarray(T, dtype=np.float64)
        return cls(T[:3, :3], T[:3, 3])

    @property
    def qvec(self) -> np.ndarray:
        return _R_to_quat(self.R)

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates: −Rᵀ t."""
        return -self.R.T @ self.t

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t


@dataclass(frozen=True)
class Features:
    """Per-image cached features. Descriptors are L2-normalised rows (float32 or float16)."""

    keypoints: np.ndarray        # (N, 2) float32, OpenCV pixel convention
    scores: np.ndarray           # (N,) float32
    desc_texture: np.ndarray     # (N, Dt)
    desc_semantic: np.ndarray    # (N, Ds); (N, 0) for extractors without semantics
    image_size: tuple[int, int]  # (width, height)
    global_descriptor: np.ndarray | None = None  # (G,) L2-normalised, for retrieval

    def __post_init__(self) -> None:
        n = len(self.keypoints)
        for name in ("scores", "desc_texture", "desc_semantic"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Features.{name} has {len(getattr(self, name))} rows, keypoints has {n}")

    def __len__(self) -> int:
        return len(self.keypoints)


@dataclass(frozen=True)
class Matches:
    """Index pairs into two feature sets and their similarity."""

    idx0: np.ndarray    # (M,) int64
    idx1: np.ndarray    # (M,) int64
    scores: np.ndarray  # (M,) float32

    def __len__(self) -> int:
        return len(self.idx0)


@dataclass(frozen=True)
class LocalizationResult:
    """Outcome of localizing one query image. ``pose`` is None when not localized."""

    success: bool
    pose: Pose | None                 # cam_from_world
    num_inliers: int
    num_matches: int
    covariance: np.ndarray | None     # 6×6, ROS order (x, y, z, rot_x, rot_y, rot_z) of world_from_camera, in the map frame
    timings_ms: dict[str, float] = field(default_factory=dict)
    retrieved: tuple[str, ...] = ()
    reason: str = ""
    disambiguated: str = ""           # accepted by the tracking prior's pick of an ambiguous query: why (verification.py)
