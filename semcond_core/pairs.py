"""Relative-pose evaluation on image pairs (SuperGlue / LoFTR protocol and pairs-file format).

Pairs file, one pair per line (``#`` comments and blank lines allowed)::

    name0 name1 rot0 rot1 K0(9, row-major) K1(9) T_0to1(16, row-major)

``T_0to1`` maps camera-0 coordinates to camera-1 coordinates (``x1 = R x0 + t``); ``rot0/rot1``
are the number of 90° counter-clockwise rotations (``np.rot90``) applied to each image after
reading (and resizing), with K and T adjusted to match. Names are paths relative to the images folder.

Per pair: extract both images, match, then

* **precision**: fraction of matches whose SuperGlue epipolar error (sum of squared distances to
  both ground-truth epipolar lines, normalised camera coordinates) is below ``5e-4``;
* **pose**: LO-RANSAC essential matrix (pycolmap) + cheirality at a pixel threshold, error =
  max(rotation error, translation-direction error); AUC@5/10/20° over all pairs.

``auc_fixed`` uses 1 px. ``auc_best`` is the best of a 0.5/1/2/3 px sweep — oracle-tuned on the
evaluation pairs themselves, as the papers' protocol does; report it as such.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .datasets.base import data_lines, read_color_image
from .errors import DatasetError, InputError
from .evaluation import pose_auc, relative_pose_error

log = logging.getLogger(__name__)

EPIPOLAR_THRESHOLD = 5e-4          # SuperGlue's correctness threshold on epipolar_sq_error
FIXED_THRESHOLD_PX = 1.0
SWEEP_THRESHOLDS_PX = (0.5, 1.0, 2.0, 3.0)
AUC_THRESHOLDS_DEG = (5, 10, 20)
MAX_RANSAC_TRIALS = 10_000
_NUM_FIELDS = 2 + 2 + 9 + 9 + 16


@dataclass(frozen=True, eq=False)
class PairSpec:
    """One evaluation pair: image names (relative to the images folder), intrinsics, ground truth."""

    name0: str
    name1: str
    K0: np.ndarray       # (3, 3), OpenCV pixel convention, of the image as stored on disk
    K1: np.ndarray       # (3, 3)
    T_0to1: np.ndarray   # (4, 4) cam1_from_cam0
    rot0: int = 0        # 90° CCW rotations applied after reading
    rot1: int = 0

    def __post_init__(self) -> None:
        for name, shape in (("K0", (3, 3)), ("K1", (3, 3)), ("T_0to1", (4, 4))):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.size != shape[0] * shape[1]:
                raise InputError(f"PairSpec.{name} must have {shape[0]}x{shape[1]} values, got shape {a.shape}")
            object.__setattr__(self, name, a.reshape(shape))
        for name in ("rot0", "rot1"):
            object.__setattr__(self, name, int(getattr(self, name)) % 4)


# --------------------------------------------------------------------------- pairs files


def read_pairs(path: str | Path) -> list[PairSpec]:
    """Parse a SuperGlue/LoFTR pairs file with ground truth; :class:`DatasetError` names file:line."""
    path = Path(path)
    pairs = []
    for lineno, line in data_lines(path):
        fields = line.split()
        where = f"{path}:{lineno}"
        if len(fields) != _NUM_FIELDS:
            raise DatasetError(
                f"{where}: expected {_NUM_FIELDS} fields 'name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)', "
                f"got {len(fields)}" + (" (a pairs list without ground truth cannot be evaluated)"
                                        if len(fields) == 2 else ""))
        try:
            rot0, rot1 = int(fields[2]), int(fields[3])
            vals = np.array([float(v) for v in fields[4:]], dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{where}: rot0/rot1 must be integers and K0, K1, T_0to1 numbers") from None
        if not np.all(np.isfinite(vals)):
            raise DatasetError(f"{where}: non-finite value")
        K0, K1, T = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:].reshape(4, 4)
        for kn, K in (("K0", K0), ("K1", K1)):
            if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
                raise DatasetError(f"{where}: {kn} is not an intrinsics matrix: {K.ravel().tolist()}")
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
            raise DatasetError(f"{where}: T_0to1 is not a rigid 4x4 transform")
        pairs.append(PairSpec(fields[0], fields[1], K0, K1, T, rot0, rot1))
    return pairs


def write_pairs(path: str | Path, pairs: Iterable[PairSpec]) -> None:
    """Write pairs in the SuperGlue/LoFTR format (full float precision); parent folders are created."""
    path = Path(path)
    lines = []
    for p in pairs:
        for n in (p.name0, p.name1):
            if not n or any(c.isspace() for c in n):
                raise InputError(f"image name {n!r} cannot be written to a pairs file (empty or has whitespace)")
        nums = [*p.K0.ravel(), *p.K1.ravel(), *p.T_0to1.ravel()]
        lines.append(" ".join([p.name0, p.name1, str(p.rot0), str(p.rot1), *(repr(float(v)) for v in nums)]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def make_pairs_from_dataset(dataset: Any, pairs: Sequence[tuple[int, int]]) -> list[PairSpec]:
    """PairSpecs for index pairs of ``dataset.images`` (each with ``.name``, ``.camera``, ``.cam_from_world``).

    ``T_0to1 = cam1_from_world ∘ cam0_from_world⁻¹``. Cameras must be undistorted pinhole-like
    (the pairs format has no distortion). Names are the dataset's image names.
    """
    images = dataset.images
    out = []
    for i, j in pairs:
        if not (0 <= i < len(images) and 0 <= j < len(images)):
            raise InputError(f"pair ({i}, {j}) is out of range for a dataset of {len(images)} images")
        a, b = images[i], images[j]
        for im in (a, b):
            if im.cam_from_world is None:
                raise DatasetError(f"image {im.name!r} has no ground-truth pose")
            if im.camera.has_distortion:
                raise DatasetError(f"image {im.name!r} has a distorted camera ({im.camera.model}); "
                                   "the pairs format needs undistorted images")
        T = (b.cam_from_world @ a.cam_from_world.inverse()).matrix
        out.append(PairSpec(a.name, b.name, a.camera.K, b.camera.K, T))
    return out


# --------------------------------------------------------------------------- geometry


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy), pixel-centre convention: c' = (c + 0.5)·s − 0.5."""
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def rotate_intrinsics(K: np.ndarray, width: int, height: int, rot: int) -> np.ndarray:
    """K after ``np.rot90(image, rot)`` of an image of size (width, height) (before rotation)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rot %= 4
    if rot == 0:
        return np.asarray(K, dtype=np.float64).copy()
    if rot == 1:   # u' = v, v' = w-1-u
        return np.array([[fy, 0, cy], [0, fx, width - 1 - cx], [0, 0, 1.0]])
    if rot == 2:   # u' = w-1-u, v' = h-1-v
        return np.array([[fx, 0, width - 1 - cx], [0, fy, height - 1 - cy], [0, 0, 1.0]])
    return np.array([[fy, 0, height - 1 - cy], [0, fx, cx], [0, 0, 1.0]])  # u' = h-1-v, v' = u


def inplane_rotation(rot: int) -> np.ndarray:
    """4×4 transform from camera coordinates to those of the camera rotated like ``np.rot90(·, rot)``."""
    rot %= 4
    c, s = [(1, 0), (0, -1), (-1, 0), (0, 1)][rot]   # rotation about z by -90°·rot
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def epipolar_sq_error(kpts0_norm: np.ndarray, kpts1_norm: np.ndarray, T_0to1: np.ndarray) -> np.ndarray:
    """SuperGlue's epipolar error per correspondence, in normalised camera coordinates.

    With ``E = [t]× R`` from ``T_0to1``: ``(x1ᵀ E x0)² · (1/‖(E x0)₁₂‖² + 1/‖(Eᵀ x1)₁₂‖²)``, the sum of
    the squared distances of each point to the other's epipolar line. Invariant to the scale of t.
    """
    x0 = np.asarray(kpts0_norm, dtype=np.float64).reshape(-1, 2)
    x1 = np.asarray(kpts1_norm, dtype=np.float64).reshape(-1, 2)
    if len(x0) != len(x1):
        raise InputError(f"epipolar_sq_error: {len(x0)} points in image 0 but {len(x1)} in image 1")
    T = np.asarray(T_0to1, dtype=np.float64)
    t0, t1, t2 = T[:3, 3]
    E = np.array([[0, -t2, t1], [t2, 0, -t0], [-t1, t0, 0]]) @ T[:3, :3]
    x0h = np.c_[x0, np.ones(len(x0))]
    x1h = np.c_[x1, np.ones(len(x1))]
    Ex0 = x0h @ E.T
    Etx1 = x1h @ E
    num = np.sum(x1h * Ex0, axis=1) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num * (1.0 / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2) + 1.0 / (Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2))
    return np.where(np.isnan(d), np.inf, d)


def normalize_keypoints(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (OpenCV convention) → normalised camera coordinates with pinhole K."""
    k = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
    return np.stack([(k[:, 0] - K[0, 2]) / K[0, 0], (k[:, 1] - K[1, 2]) / K[1, 1]], axis=1)


def _pycolmap_camera(K: np.ndarray, width: int, height: int):
    import pycolmap
    return pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                           params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])


def estimate_relative_pose(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                           threshold_px: float, image_size0: tuple[int, int] | None = None,
                           image_size1: tuple[int, int] | None = None, seed: int = 0,
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """LO-RANSAC essential matrix (pycolmap) decomposed with the cheirality check.

    ``kpts*`` are (M, 2) matched pixels (OpenCV convention), ``threshold_px`` the RANSAC error in
    pixels. Returns ``(R, t, inlier_mask)`` with ``x1 = R x0 + t`` (‖t‖ = 1), or ``None`` when fewer
    than 5 matches are given or RANSAC finds no model. Deterministic for a given ``seed``.
    """
    import pycolmap

    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    if len(kpts0) != len(kpts1):
        raise InputError(f"estimate_relative_pose: {len(kpts0)} points in image 0 but {len(kpts1)} in image 1")
    if len(kpts0) < 5:
        return None
    def size(K, s):
        return s if s is not None else (max(1, int(round(2 * K[0, 2] + 1))), max(1, int(round(2 * K[1, 2] + 1))))
    cam0 = _pycolmap_camera(K0, *size(K0, image_size0))
    cam1 = _pycolmap_camera(K1, *size(K1, image_size1))
    # at most 10 000 LO-RANSAC trials (OpenCV's findEssentialMat, the SuperGlue/LoFTR protocol, stops at 1 000)
    opts = pycolmap.RANSACOptions(max_error=float(threshold_px), confidence=0.99999, random_seed=int(seed),
                                  max_num_trials=MAX_RANSAC_TRIALS)
    ret = pycolmap.estimate_essential_matrix(kpts0 + 0.5, kpts1 + 0.5, cam0, cam1, opts)
    if ret is None or ret.get("num_inliers", 0) < 5:
        return None
    rig = ret["cam2_from_cam1"]
    R = np.asarray(rig.rotation.matrix(), dtype=np.float64)
    t = np.asarray(rig.translation, dtype=np.float64)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None
    return R, t, np.asarray(ret["inlier_mask"], dtype=bool).reshape(-1)


# --------------------------------------------------------------------------- evaluation


def parse_resize(text: str | None) -> tuple[int, int] | int | None:
    """``"WxH"`` → (W, H); ``"N"`` → N (long edge); ``None`` → None. :class:`InputError` otherwise."""
    if text is None or str(text).strip() == "":
        return None
    s = str(text).lower().strip()
    try:
        if "x" in s:
            w, h = (int(v) for v in s.split("x"))
            if w > 0 and h > 0:
                return w, h
        else:
            n = int(s)
            if n > 0:
                return n
    except ValueError:
        pass
    raise InputError(f"--resize must be WxH (e.g. 640x480) or a long-edge size (e.g. 1024), got {text!r}")


def load_pair_image(images_dir: str | Path, name: str, K: np.ndarray, rot: int = 0,
                    resize: tuple[int, int] | int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read ``images_dir/name`` as BGR uint8, resize, rotate; returns (image, K of that image)."""
    import cv2

    path = Path(images_dir) / name
    if not path.is_file():
        raise DatasetError(f"pair image {path} not found (names in the pairs file are relative to the images folder)")
    image = read_color_image(path)
    K = np.asarray(K, dtype=np.float64)
    h, w = image.shape[:2]
    if resize is not None:
        if isinstance(resize, int):
            s = resize / max(w, h)
            new_w, new_h = max(1, int(round(w * s))), max(1, int(round(h * s)))
        else:
            new_w, new_h = resize
        if (new_w, new_h) != (w, h):
            interp = cv2.INTER_AREA if new_w * new_h < w * h else cv2.INTER_LINEAR
            image = cv2.resize(image, (new_w, new_h), interpolation=interp)
            K = scale_intrinsics(K, new_w / w, new_h / h)
            h, w = new_h, new_w
    if rot % 4:
        K = rotate_intrinsics(K, w, h, rot)
        image = np.ascontiguousarray(np.rot90(image, rot % 4))
    return image, K


@dataclass(frozen=True)
class PairResult:
    """Per-pair outcome. Pose errors (deg) per RANSAC threshold; ``inf`` when estimation failed."""

    name0: str
    name1: str
    num_matches: int
    precision: float
    num_correct: int
    inlier_ratio: float                 # at the fixed threshold
    pose_error_deg: dict[str, float]    # threshold (f"{px:g}") → max(err_R, err_t)
    err_R_deg: float                    # at the fixed threshold
    err_t_deg: float
    extract_ms: float                   # both images
    match_ms: float


@dataclass(frozen=True)
class PairsReport:
    """Relative-pose and matching summary over a pairs file.

    * ``auc_fixed``: AUC@5/10/20 (%) with a RANSAC threshold of ``threshold_fixed_px`` (1 px).
    * ``auc_best`` / ``threshold_best_px``: the sweep threshold whose mean AUC is highest, chosen
      on the evaluation pairs themselves (oracle-tuned, as in the SuperGlue/LoFTR protocol).
    * ``precision``: per-pair fraction of matches with epipolar error < 5e-4, averaged over pairs
      (a pair without matches counts 0). ``correct_mean``: correct matches per pair, averaged.
    * ``inlier_ratio``: RANSAC inliers / matches at the fixed threshold, averaged over pairs.
    * ``match_ms``: matching time per pair; ``extract_ms``: extraction time per image;
      ``total_ms``: two extractions + matching, per pair.
    """

    method: str
    num_pairs: int
    auc_fixed: dict[str, float]
    auc_best: dict[str, float]
    threshold_fixed_px: float
    threshold_best_px: float
    auc_by_threshold: dict[str, dict[str, float]]
    matches_mean: float
    precision: float
    correct_mean: float
    inlier_ratio: float
    match_ms: float
    extract_ms: float
    total_ms: float
    per_pair: tuple[PairResult, ...] = field(repr=False, default=())

    def to_json(self) -> dict:
        def fin(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None
        return {
            "method": self.method,
            "num_pairs": self.num_pairs,
            "auc_fixed": dict(self.auc_fixed),
            "threshold_fixed_px": self.threshold_fixed_px,
            "auc_best": dict(self.auc_best),
            "threshold_best_px": self.threshold_best_px,
            "auc_best_note": "best RANSAC threshold chosen on these pairs (oracle-tuned, as in the papers)",
            "auc_by_threshold": {k: dict(v) for k, v in self.auc_by_threshold.items()},
            "matches_mean": self.matches_mean,
            "precision": self.precision,
            "correct_mean": self.correct_mean,
            "inlier_ratio": self.inlier_ratio,
            "time_ms": {"match": self.match_ms, "extract_per_image": self.extract_ms, "total_per_pair": self.total_ms},
            "per_pair": [
                {"name0": r.name0, "name1": r.name1, "num_matches": r.num_matches, "precision": r.precision,
                 "num_correct": r.num_correct, "inlier_ratio": r.inlier_ratio,
                 "err_R_deg": fin(r.err_R_deg), "err_t_deg": fin(r.err_t_deg),
                 "pose_error_deg": {k: fin(v) for k, v in r.pose_error_deg.items()}}
                for r in self.per_pair],
        }

    def format_table(self) -> str:
        a, b = self.auc_fixed, self.auc_best
        keys = list(a)
        lines = [
            f"method {self.method}, {self.num_pairs} pairs",
            f"AUC@{'/'.join(keys)} deg  {self.threshold_fixed_px:g} px: " + " / ".join(f"{a[k]:.2f}" for k in keys),
            f"AUC@{'/'.join(keys)} deg  best ({self.threshold_best_px:g} px, oracle): "
            + " / ".join(f"{b[k]:.2f}" for k in keys),
            f"matches {self.matches_mean:.1f}, precision {100 * self.precision:.1f} %, "
            f"correct {self.correct_mean:.1f}, inlier ratio {100 * self.inlier_ratio:.1f} %",
            f"time: extract {self.extract_ms:.1f} ms/image, match {self.match_ms:.2f} ms/pair, "
            f"total {self.total_ms:.1f} ms/pair",
        ]
        return "\n".join(lines)


def _method_name(method: Any) -> str:
    return str(getattr(method, "name", None) or type(method).__name__)


def evaluate_pairs(pairs: Sequence[PairSpec], images_dir: str | Path, method: Any,
                   resize: tuple[int, int] | int | str | None = None,
                   fixed_threshold_px: float = FIXED_THRESHOLD_PX,
                   sweep_px: Sequence[float] = SWEEP_THRESHOLDS_PX,
                   progress: bool = False) -> PairsReport:
    """Run ``method`` (``.extract(image_bgr) -> Features``, ``.match(f0, f1) -> Matches``) on every pair.

    ``resize`` is (W, H), a long-edge int, or a ``"WxH"`` string; K is scaled accordingly. Timing
    excludes image reading. RANSAC runs once per threshold in ``sweep_px`` ∪ {fixed}, seeded, so a
    run is reproducible.
    """
    if not pairs:
        raise InputError("no pairs to evaluate")
    if isinstance(resize, str):
        resize = parse_resize(resize)
    thresholds = sorted(set(float(t) for t in sweep_px) | {float(fixed_threshold_px)})
    fixed_key = f"{float(fixed_threshold_px):g}"
    iterator: Iterable = pairs
    if progress:
        from tqdm import tqdm
        iterator = tqdm(pairs, desc="pairs", unit="pair")
    results = []
    for p in iterator:
        img0, K0 = load_pair_image(images_dir, p.name0, p.K0, p.rot0, resize)
        img1, K1 = load_pair_image(images_dir, p.name1, p.K1, p.rot1, resize)
        T = p.T_0to1
        if p.rot0 or p.rot1:
            T = inplane_rotation(p.rot1) @ T @ np.linalg.inv(inplane_rotation(p.rot0))
        t0 = time.perf_counter()
        f0 = method.extract(img0)
        f1 = method.extract(img1)
        t1 = time.perf_counter()
        m = method.match(f0, f1)
        t2 = time.perf_counter()
        idx0 = np.asarray(m.idx0, dtype=np.int64).reshape(-1)
        idx1 = np.asarray(m.idx1, dtype=np.int64).reshape(-1)
        k0 = np.asarray(f0.keypoints, dtype=np.float64)[idx0]
        k1 = np.asarray(f1.keypoints, dtype=np.float64)[idx1]
        n = len(idx0)
        epi = epipolar_sq_error(normalize_keypoints(k0, K0), normalize_keypoints(k1, K1), T)
        correct = epi < EPIPOLAR_THRESHOLD
        errs: dict[str, float] = {}
        err_R = err_t = math.inf
        inlier_ratio = 0.0
        size0, size1 = (img0.shape[1], img0.shape[0]), (img1.shape[1], img1.shape[0])
        for th in thresholds:
            est = estimate_relative_pose(k0, k1, K0, K1, th, size0, size1)
            if est is None:
                eR, et = math.inf, math.inf
            else:
                eR, et = relative_pose_error(est[0], est[1], T[:3, :3], T[:3, 3])
            key = f"{th:g}"
            errs[key] = max(eR, et)
            if key == fixed_key:
                err_R, err_t = eR, et
                inlier_ratio = float(est[2].mean()) if est is not None and n else 0.0
        results.append(PairResult(
            name0=p.name0, name1=p.name1, num_matches=n,
            precision=float(correct.mean()) if n else 0.0, num_correct=int(correct.sum()),
            inlier_ratio=inlier_ratio, pose_error_deg=errs, err_R_deg=err_R, err_t_deg=err_t,
            extract_ms=1000.0 * (t1 - t0), match_ms=1000.0 * (t2 - t1)))
        log.debug("%s %s: %d matches, precision %.3f, error %.2f deg", p.name0, p.name1, n,
                  results[-1].precision, errs[fixed_key])

    return summarize_pairs(results, _method_name(method), fixed_threshold_px, sweep_px)


def summarize_pairs(results: Sequence[PairResult], method: str, fixed_threshold_px: float = FIXED_THRESHOLD_PX,
                    sweep_px: Sequence[float] = SWEEP_THRESHOLDS_PX) -> PairsReport:
    """The :class:`PairsReport` of per-pair results (e.g. a subset of another report's ``per_pair``);
    the oracle threshold is chosen on these pairs."""
    if not results:
        raise InputError("no pair results to summarize")
    fixed_key = f"{float(fixed_threshold_px):g}"
    thresholds = sorted(set(float(t) for t in sweep_px) | {float(fixed_threshold_px)})
    auc_by = {f"{th:g}": pose_auc([r.pose_error_deg[f"{th:g}"] for r in results], AUC_THRESHOLDS_DEG)
              for th in thresholds}
    sweep_keys = [f"{float(t):g}" for t in sweep_px] or [fixed_key]
    best_key = max(sweep_keys, key=lambda k: (np.mean(list(auc_by[k].values())), -float(k)))
    extract = np.array([r.extract_ms for r in results])
    match = np.array([r.match_ms for r in results])
    return PairsReport(
        method=method, num_pairs=len(results),
        auc_fixed=auc_by[fixed_key], auc_best=auc_by[best_key],
        threshold_fixed_px=float(fixed_threshold_px), threshold_best_px=float(best_key),
        auc_by_threshold=auc_by,
        matches_mean=float(np.mean([r.num_matches for r in results])),
        precision=float(np.mean([r.precision for r in results])),
        correct_mean=float(np.mean([r.num_correct for r in results])),
        inlier_ratio=float(np.mean([r.inlier_ratio for r in results])),
        match_ms=float(match.mean()), extract_ms=float(extract.mean() / 2.0),
        total_ms=float((extract + match).mean()),
        per_pair=tuple(results))


def cli_pairs(args) -> int:
    """``semcond pairs PAIRS_FILE IMAGES_DIR --method M [--resize WxH] [--json OUT]``."""
    import sys

    from .methods import build_method, check_conditioned_options

    check_conditioned_options(args.method, args.checkpoint, args.no_reasoning, args.min_score)
    resize = parse_resize(args.resize)
    pairs = read_pairs(args.pairs_file)
    if not pairs:
        raise DatasetError(f"{args.pairs_file} contains no pairs")
    if not Path(args.images_dir).is_dir():
        raise DatasetError(f"images folder {args.images_dir} does not exist")
    method = build_method(args.method, max_keypoints=args.max_keypoints, semantic=args.semantic,
                          semantic_weights=args.semantic_weights, checkpoint=args.checkpoint,
                          reasoning=False if args.no_reasoning else None, device=args.device, precision=args.precision,
                          min_score=args.min_score)
    report = evaluate_pairs(pairs, args.images_dir, method, resize=resize, progress=True)
    sys.stdout.write(report.format_table() + "\n")
    if args.json:
        out = report.to_json()
        out.update({"method": args.method, "pairs_file": str(args.pairs_file), "images_dir": str(args.images_dir),
                    "resize": args.resize, "max_keypoints": args.max_keypoints})
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2, allow_nan=False) + "\n")
        log.info("wrote %s", path)
    return 0
