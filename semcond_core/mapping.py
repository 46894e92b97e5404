"""Build a map bundle from a dataset: extract → pairs → match → verify → COLMAP database →
triangulate (known poses) or incremental SfM (unknown poses) → point ids back into ``features.h5``.

Feature extraction is cached in ``features.h5`` in small batches as results arrive (one flush per batch;
what arrived is written when a build is interrupted) and pair matching + verification chunk by chunk in
``pairs.h5`` (:mod:`semcond_core.pairstore`), so a build that was killed resumes where it stopped: images
and pairs already cached are not redone. Both stages run on an executor (:mod:`semcond_core.executors`:
this process, or Ray workers); the database and the reconstruction are redone on every run. ``map.yaml``
is written last; see :mod:`semcond_core.mapbundle` for the format.
"""
from __future__ import annotations

import logging
import re
import shutil
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .alignment import FRAME_ALIGNED, FRAME_DATASET, FRAME_UP_TO_SCALE, frame_record, umeyama  # noqa: F401
from .errors import DatasetError, InputError, MapError
from .feature_writer import FeatureWriter
from .focal_estimation import FocalSearchConfig, two_view_focal_agreement, two_view_focal_estimates
from .known_pose_check import KnownPoseCheckConfig, check_known_poses
from .known_pose_triangulation import write_point3D_ids
from .mapbundle import (DATABASE, FEATURES, FORMAT, MAP_YAML, SFM_DIR, VERSION, FeatureStore, MapBundle,
                        MethodSettings, camera_to_pycolmap, discard_unreadable_cache, file_records, identity_diff,
                        identity_sha, pose_to_rigid3d, quiet_colmap, write_map_yaml)
from .pair_chance import ChanceTestConfig, beats_chance
from .pair_consistency import ConsistencyConfig, describe_consistency
from .pairstore import PAIRS_FILE
from .registration_check import (WARN_POINTS_PER_IMAGE, WARN_REGISTERED_BELOW, RegistrationCheck, describe_registration,
                                 sparse_map_warning)
from .retrieval import retrieve, tiny_image_descriptor, topk_neighbours
from .sfm_cameras import (camera_ids_for, camera_summary, colmap_prior_cameras, describe_camera, focal_search_cameras,
                          refined_cameras)
from .types import Camera, Features, Matches, Pose

log = logging.getLogger(__name__)

__all__ = ["MapBuildConfig", "MapBuildReport", "MapBundle", "MethodSettings", "build_map", "cli_map_build",
           "select_pairs", "parse_pairs_spec", "sampson_error_px"]

_PAIRS_RE = re.compile(r"^(all|auto|retrieval=(\d+)|sequential=(\d+))$")


@dataclass(frozen=True)
class MapBuildConfig:
    """Map-building settings.

    ``settings`` records how the method was built (stored in ``map.yaml`` so that localization can
    build the same one); the method object passed to :func:`build_map` must match it (its identity
    is what the map is checked against). ``pairs``: ``auto`` (all pairs up to
    ``all_pairs_max_images`` images, else retrieval top-``auto_retrieval_k`` ∪ ``auto_sequential_k``
    sequential neighbours), ``all``, ``retrieval=K`` or ``sequential=K``.
    """

    settings: MethodSettings = field(default_factory=MethodSettings)
    pairs: str = "auto"
    all_pairs_max_images: int = 30
    auto_retrieval_k: int = 10
    auto_sequential_k: int = 5
    epipolar_max_error: float = 4.0      # px, Sampson distance under known poses
    ransac_max_error: float = 4.0        # px, two-view geometry when poses are unknown
    min_verified_matches: int = 15       # a pair with fewer inliers is dropped
    min_inlier_ratio: float = 0.1        # ... and so is one where fewer than this fraction of matches verify
    sfm_min_inlier_ratio: float = 0.1    # the same for SfM with estimated intrinsics, where pairs must also beat chance:
    chance_test: ChanceTestConfig = field(default_factory=ChanceTestConfig)  # (pair_chance.py) MNN matches of two
                                         # images that do not overlap fit some F at 4 px 11-20 % of the time
    sfm_abs_pose_min_num_inliers: int = 15       # registering an image (estimated intrinsics; COLMAP: 30) ...
    sfm_abs_pose_min_inlier_ratio: float = 0.1   # ... and its inlier ratio (COLMAP: 0.25): wide-baseline pairs
    use_known_poses: bool = True         # False: run SfM even when the dataset has poses
    align_sfm: bool = True               # SfM map of a dataset with (some) poses: similarity-align it to them
    keep_two_view_tracks: bool = True    # triangulate points seen in two images only
    extract_colors: bool = True
    camera_model: str = "SIMPLE_RADIAL"  # model of cameras estimated from a prior (SIMPLE_RADIAL | RADIAL)
    per_image_cameras: bool = False      # prior cameras: one per image instead of one per image size
    refine_intrinsics: bool = True       # prior cameras: refine focal + distortion in bundle adjustment
    calibration: dict | None = None      # calibrated cameras: where their intrinsics came from (map.yaml record;
                                         # default: the dataset), e.g. calibration_file.Calibration.record(...)
    focal_search: FocalSearchConfig = field(default_factory=FocalSearchConfig)  # two-view check of guessed focals
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)  # SfM vs its pairs (pair_consistency.py)
    known_pose_check: KnownPoseCheckConfig = field(default_factory=KnownPoseCheckConfig)  # known poses vs the pairs'
                                         # own geometry (known_pose_check.py)
    warn_registered_below: float = WARN_REGISTERED_BELOW  # SfM: warn when fewer images register (registration_check.py)
    warn_points_per_image: int = WARN_POINTS_PER_IMAGE    # warn when the map has fewer 3D points per image
    ransac_seed: int = 0                 # two-view RANSAC seed (COLMAP's -1 draws one per call: pairs vary run to run)
    sfm_seed: int = 0                    # COLMAP mapper seed (-1: per-thread streams that carry over between builds
                                         # of one process: the synthetic loop's focal alternated 531 / 536 px)
    sfm_options: tuple[tuple[str, object], ...] = ()  # COLMAP IncrementalPipelineOptions overrides, applied last:
                                         # (("mapper.init_min_num_inliers", 50), ("min_model_size", 5), ...)
    feature_cache_size: int = 256        # images whose descriptors are kept in RAM while matching
    progress: bool = True


@dataclass(frozen=True)
class MapBuildReport:
    out_dir: Path
    mode: str                       # "triangulation" (known poses) or "sfm"
    num_images: int                 # images in the dataset
    num_registered: int             # images with a pose in the map
    num_points: int
    mean_track_length: float
    mean_reprojection_error: float  # px
    num_pairs: int
    num_verified_pairs: int
    num_verified_matches: int
    num_extracted: int              # images extracted in this run
    num_cached: int                 # images whose features came from the cache
    timings_s: dict[str, float] = field(default_factory=dict)
    cameras: tuple[dict, ...] = ()  # the map's cameras (refined when estimated), see sfm_cameras.camera_summary
    frame: str = FRAME_DATASET      # dataset | aligned | up_to_scale (alignment.py)
    num_pairs_cached: int = 0       # pairs whose matches + verification came from pairs.h5
    consistency: dict | None = None  # SfM: verified pairs the reconstruction contradicts (pair_consistency.py); known
                                     # poses: pairs verified without them that they contradict (known_pose_check.py)
    registration: dict | None = None  # SfM: how many of the images it placed (registration_check.py)
    sparse: str | None = None         # the warning when it has too few 3D points per image (registration_check.py)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["out_dir"] = str(self.out_dir)
        return d


# ------------------------------------------------------------------------------------------- pairs

def parse_pairs_spec(spec: str) -> tuple[str, int]:
    """``auto | all | retrieval=K | sequential=K`` → (kind, K)."""
    m = _PAIRS_RE.match(str(spec).strip().lower())
    if not m:
        raise InputError(f"invalid --pairs {spec!r}; use auto | all | retrieval=K | sequential=K")
    kind = m.group(1).split("=")[0]
    k = int(m.group(2) or m.group(3) or 0)
    if kind in ("retrieval", "sequential") and k < 1:
        raise InputError(f"invalid --pairs {spec!r}: K must be >= 1")
    return kind, k


def select_pairs(num_images: int, spec: str, global_descs: np.ndarray | None = None,
                 config: MapBuildConfig = MapBuildConfig()) -> list[tuple[int, int]]:
    """Sorted unique index pairs (i < j) to match, following ``spec`` (see :class:`MapBuildConfig`)."""
    kind, k = parse_pairs_spec(spec)
    n = int(num_images)
    pairs: set[tuple[int, int]] = set()

    def sequential(kk: int) -> None:
        for i in range(n):
            for j in range(i + 1, min(n, i + kk + 1)):
                pairs.add((i, j))

    def by_retrieval(kk: int) -> None:
        if global_descs is None:
            raise InputError("retrieval pairs need global descriptors")
        for i, row in enumerate(topk_neighbours(global_descs, kk)):  # blocks of queries, no N×N matrix
            for j in row:
                pairs.add((min(i, int(j)), max(i, int(j))))

    if kind == "all" or (kind == "auto" and n <= config.all_pairs_max_images):
        pairs = {(i, j) for i in range(n) for j in range(i + 1, n)}
    elif kind == "auto":
        by_retrieval(config.auto_retrieval_k)
        sequential(config.auto_sequential_k)
    elif kind == "retrieval":
        by_retrieval(k)
    else:
        sequential(k)
    return sorted(pairs)


# ------------------------------------------------------------------------------------------- geometry

def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


def sampson_error_px(kp0: np.ndarray, kp1: np.ndarray, cam0: Camera, cam1: Camera,
                     pose0: Pose, pose1: Pose) -> np.ndarray:
    """Sampson distance (px) of point pairs under the relative pose of two posed cameras.

    Computed on undistorted normalised coordinates with E = [t]× R of ``cam1_from_cam0`` and scaled
    by the mean focal length of the two cameras. NaN when the baseline is zero.
    """
    x0 = np.c_[cam0.unproject(kp0), np.ones(len(kp0))]
    x1 = np.c_[cam1.unproject(kp1), np.ones(len(kp1))]
    rel = pose1 @ pose0.inverse()
    if np.linalg.norm(rel.t) < 1e-12:
        return np.full(len(kp0), np.nan)
    E = _skew(rel.t / np.linalg.norm(rel.t)) @ rel.R
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.sum(x1 * Ex0, axis=1)
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    f = 0.25 * (cam0.K[0, 0] + cam0.K[1, 1] + cam1.K[0, 0] + cam1.K[1, 1])
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300)) * f


def _two_view_from_poses(matches: np.ndarray, cam0: Camera, cam1: Camera, pose0: Pose, pose1: Pose):
    import pycolmap

    rel = pose1 @ pose0.inverse()
    E = _skew(rel.t) @ rel.R
    F = np.linalg.inv(cam1.K).T @ E @ np.linalg.inv(cam0.K)
    return pycolmap.TwoViewGeometry(
        config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED, E=E, F=F,
        cam2_from_cam1=pycolmap.Rigid3d(pycolmap.Rotation3d(rel.R), rel.t),
        inlier_matches=np.ascontiguousarray(matches, dtype=np.uint32).reshape(-1, 2))


def verify_pair(m: Matches, kp0: np.ndarray, kp1: np.ndarray, cam0: Camera, cam1: Camera, pose0: Pose | None,
                pose1: Pose | None, known: bool, config: MapBuildConfig,
                focal_priors: tuple[bool, bool] = (True, True), camera_ids: tuple[int, int] = (1, 2),
                min_inlier_ratio: float | None = None):
    """Two-view geometry (``pycolmap.TwoViewGeometry``) of one pair's matches, or None when the pair fails
    verification: Sampson distance under the known poses, else COLMAP's two-view estimation.

    ``focal_priors``: whether each camera's focal length is trusted (a guessed one is not: COLMAP then
    uses its shared-focal solver for two images of one camera, ``camera_ids`` equal);
    ``min_inlier_ratio``: default ``config.min_inlier_ratio``."""
    import pycolmap

    if len(m) < config.min_verified_matches:
        return None
    mm = np.stack([m.idx0, m.idx1], 1).astype(np.int64)
    ratio = config.min_inlier_ratio if min_inlier_ratio is None else float(min_inlier_ratio)
    need = max(config.min_verified_matches, ratio * len(mm))
    if known:
        err = sampson_error_px(kp0[mm[:, 0]], kp1[mm[:, 1]], cam0, cam1, pose0, pose1)
        keep = mm[np.nan_to_num(err, nan=np.inf) < config.epipolar_max_error]
        return _two_view_from_poses(keep, cam0, cam1, pose0, pose1) if len(keep) >= need else None
    col = []
    for c, cid, prior in zip((cam0, cam1), camera_ids, focal_priors):
        cc = camera_to_pycolmap(c, int(cid))
        cc.has_prior_focal_length = bool(prior)
        col.append(cc)
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = float(config.ransac_max_error)
    opts.min_num_inliers = int(config.min_verified_matches)
    opts.ransac.random_seed = int(config.ransac_seed)
    p0, p1 = kp0.astype(np.float64) + 0.5, kp1.astype(np.float64) + 0.5
    tvg = pycolmap.estimate_two_view_geometry(col[0], p0, col[1], p1, mm.astype(np.uint32), opts)
    n = len(tvg.inlier_matches)
    if n < need:
        return None
    if config.chance_test.enabled and not all(focal_priors) and \
            not beats_chance(n, p0, p1, mm, config.ransac_max_error, config.chance_test):
        return None  # a guessed focal length verifies uncalibrated (F): the pair must beat shuffled matches
    return tvg


# ------------------------------------------------------------------------------------------- build

def _align_to_known_poses(rec, dataset):
    """Move an SfM reconstruction into the dataset's frame (similarity fitted on camera centres).
    Returns the fit, or None (the map stays up to scale) when fewer than 3 registered images have poses."""
    from .alignment import align_reconstruction

    try:
        fit = align_reconstruction(rec, dataset)
    except InputError as err:
        if dataset.images and any(im.cam_from_world is not None for im in dataset.images):
            log.warning("the SfM map stays in its own frame (up to scale): %s", err)
        return None
    log.info("SfM map aligned to %d known camera centres (scale %.4g, RMS %.3g)", fit.num_images,
             fit.similarity.scale, fit.rms)
    return fit


def sfm_pipeline_options(config: MapBuildConfig, estimate: bool, colors: bool = True):
    """COLMAP's options for the reconstruction of a build: intrinsics refined when they are ``estimate``d,
    registration thresholds for wide-baseline pairs, then ``config.sfm_options`` (dotted attribute names)."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = int(config.sfm_seed)
    opts.extract_colors = bool(config.extract_colors and colors)
    opts.triangulation.ignore_two_view_tracks = not config.keep_two_view_tracks
    refine = bool(estimate and config.refine_intrinsics)
    opts.ba_refine_focal_length = refine
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = refine
    opts.mapper.abs_pose_refine_focal_length = refine
    opts.mapper.abs_pose_refine_extra_params = refine
    if estimate:
        opts.mapper.abs_pose_min_num_inliers = int(config.sfm_abs_pose_min_num_inliers)
        opts.mapper.abs_pose_min_inlier_ratio = float(config.sfm_abs_pose_min_inlier_ratio)
    for name, value in config.sfm_options:
        *parents, leaf = str(name).split(".")
        target = opts
        for part in parents:
            target = getattr(target, part)
        if not hasattr(target, leaf):
            raise InputError(f"unknown COLMAP mapper option {name!r}")
        setattr(target, leaf, value)
    return opts


def _incremental_sfm(db_path: Path, image_dir: str, tmp: Path, opts):
    """COLMAP's incremental mapping of the database; the reconstruction with most images, or None."""
    import pycolmap

    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        with quiet_colmap():
            recs = pycolmap.incremental_mapping(str(db_path), image_dir, str(tmp), opts)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None


def _check_view_graph(rec, kps, verified, db_path: Path, image_dir: str, tmp: Path, opts, config):
    """:func:`~semcond_core.pair_consistency.refine_view_graph` of an SfM reconstruction: pairs it
    contradicts are removed from a copy of the database and SfM runs again on it (``database.db`` keeps
    every verified pair; ``map.yaml`` lists the dropped ones)."""
    import pycolmap

    from .pair_consistency import refine_view_graph

    work_db = db_path.with_name("database_view_graph.db")

    def drop_and_rebuild(pairs):
        if not work_db.exists():
            shutil.copyfile(db_path, work_db)
        db = pycolmap.Database.open(str(work_db))
        try:
            for i, j in pairs:
                db.delete_two_view_geometry(i + 1, j + 1)
        finally:
            db.close()
        return _incremental_sfm(work_db, image_dir, tmp, opts)

    inliers = {p: np.asarray(g.inlier_matches) for p, g in verified.items()}
    try:
        return refine_view_graph(rec, kps, inliers, list(range(1, len(kps) + 1)), drop_and_rebuild, config)
    finally:
        work_db.unlink(missing_ok=True)


def _image_root(dataset) -> Path | None:
    """Folder the image names are relative to (for COLMAP colour extraction), if there is one."""
    roots = set()
    for im in dataset.images:
        if im.image_path is None:
            return None
        p = Path(im.image_path).as_posix()
        if not p.endswith("/" + im.name):
            return None
        roots.add(p[: -len(im.name) - 1])
    return Path(roots.pop()) if len(roots) == 1 else None


def _extract_all(dataset, store: FeatureStore, method, executor, settings: MethodSettings,
                 progress: bool, arrived: dict[str, tuple] | None = None) -> tuple[int, int]:
    """Extract the images not yet in ``store`` with ``executor``, storing the results in batches as they
    arrive (``store_batch`` images or ``store_interval_s`` seconds per write, one flush each, on a writer
    thread when ``store_thread``: :mod:`semcond_core.feature_writer`; what arrived is written also when the
    build is interrupted, so it resumes); a bad image stops the build after the others are stored.
    ``arrived`` collects the new images' keypoints and global descriptors (copies, as stored), so the driver
    need not read them back."""
    from tqdm import tqdm

    todo = [im for im in dataset.images if im.name not in store]
    cached = len(dataset.images) - len(todo)
    if cached:
        log.info("features of %d/%d images found in %s (resuming)", cached, len(dataset.images), store.path)
    errors: list[str] = []
    cfg = executor.config
    writer = FeatureWriter(store, getattr(cfg, "store_batch", 1), getattr(cfg, "store_interval_s", 0.0),
                           threaded=getattr(cfg, "store_thread", False))
    with tqdm(total=len(todo), desc="extract", unit="img", disable=not progress) as bar:
        try:
            for res in executor.extract(todo, method, settings):
                if res.error is not None:
                    errors.append(res.error)
                    log.error("%s", res.error)
                else:
                    writer.put(res.name, res.features)
                    if arrived is not None:
                        f = res.features
                        arrived[res.name] = (np.array(f.keypoints), None if f.global_descriptor is None
                                             else np.array(f.global_descriptor))
                bar.update(1)
        finally:
            writer.close()
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise DatasetError(f"{errors[0]}{more}; the features of the {len(todo) - len(errors) + cached} other "
                           f"images are cached in {store.path}: fix or remove the bad file and run again")
    return len(todo), cached


class _FeatureCache:
    """LRU of full features by dataset index (a large map's descriptors need not all sit in RAM)."""

    def __init__(self, store: FeatureStore, names: Sequence[str], size: int) -> None:
        self.store, self.names, self.size = store, list(names), max(int(size), 2)
        self._d: OrderedDict[int, Features] = OrderedDict()

    def __getitem__(self, i: int) -> Features:
        f = self._d.get(i)
        if f is None:
            f = self._d[i] = self.store.get(self.names[i])
            if len(self._d) > self.size:
                self._d.popitem(last=False)
        else:
            self._d.move_to_end(i)
        return f


def _match_and_verify(pairs: list[tuple[int, int]], images: Sequence, feats: _FeatureCache, method, executor,
                      settings: MethodSettings, known: bool, identity: dict, config: MapBuildConfig,
                      out: Path, cameras: dict[int, Camera], focal_priors: dict[int, bool],
                      camera_ids: dict[int, int], min_inlier_ratio: float) -> tuple[dict[tuple[int, int], Matches], dict[tuple[int, int], object], int]:
    """Match + verify ``pairs`` in chunks with ``executor``; results are cached in ``pairs.h5`` per chunk,
    so an interrupted build does not redo finished pairs. ``cameras`` / ``focal_priors``: the (prior)
    camera of every image index and whether its focal length is trusted (sfm_cameras.py)."""
    from tqdm import tqdm

    from .executors import chunk_pairs
    from .executors.work import VerifyContext
    from .pairstore import PAIRS_FILE, PairStore, context_sha

    names = [im.name for im in images]
    ctx = context_sha({"identity": identity_sha(identity), "known": known,
                       "verify": [config.epipolar_max_error, config.ransac_max_error, config.min_verified_matches,
                                  min_inlier_ratio, config.chance_test.to_list(), config.ransac_seed],
                       "images": [(im.name, cameras[k].to_dict(), focal_priors[k], camera_ids[k], None if im.cam_from_world is None
                                   else np.round(im.cam_from_world.matrix, 12).tolist()) for k, im in enumerate(images)]})
    with PairStore(out / PAIRS_FILE, ctx) as cache:
        todo = [p for p in pairs if (names[p[0]], names[p[1]]) not in cache]
        if len(todo) < len(pairs):
            log.info("matches of %d/%d pairs found in %s (resuming)", len(pairs) - len(todo), len(pairs), cache.path)
        context = VerifyContext(known, dict(cameras), {k: im.cam_from_world for k, im in enumerate(images)}, config,
                                dict(focal_priors), dict(camera_ids), float(min_inlier_ratio))
        fresh: dict[tuple[int, int], tuple[Matches, object | None]] = {}  # this run's results: not read back
        with tqdm(total=len(todo), desc="match", unit="pair", disable=not config.progress) as bar:
            for results in executor.match(chunk_pairs(todo, executor.config.chunk_pairs), feats.__getitem__,
                                          method, settings, context, names=names):
                cache.put_many((names[r.i], names[r.j], r.matches, r.geometry) for r in results)
                fresh.update(((r.i, r.j), (r.matches, r.geometry)) for r in results)
                bar.update(len(results))
        matches: dict[tuple[int, int], Matches] = {}
        verified: dict[tuple[int, int], object] = {}
        for i, j in pairs:
            matches[(i, j)], geom = fresh.pop((i, j), None) or cache.get(names[i], names[j])
            if geom is not None:
                verified[(i, j)] = geom
    return matches, verified, len(pairs) - len(todo)


def build_map(dataset, out_dir: str | Path, method, config: MapBuildConfig = MapBuildConfig(),
              executor=None) -> MapBuildReport:
    """Build a map bundle in ``out_dir`` from ``dataset`` with ``method`` (see the module doc).

    ``executor`` (:mod:`semcond_core.executors`) runs extraction and pair matching + verification;
    default: the local one (this process, ``method``). A Ray executor rebuilds the method from
    ``config.settings`` on its workers, so the two must describe the same method."""
    import pycolmap

    from .executors import build_executor

    if executor is None:
        executor = build_executor()

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    out = Path(out_dir).expanduser()
    images = list(dataset.images)
    if len(images) < 2:
        raise DatasetError(f"a map needs at least 2 images, the dataset has {len(images)}")
    out.mkdir(parents=True, exist_ok=True)
    if (out / MAP_YAML).exists():
        log.info("rebuilding the map in %s", out)
        (out / MAP_YAML).unlink()  # the directory is not a valid map until this build finishes
    for cache_file in (FEATURES, PAIRS_FILE):  # an interrupted build's unreadable caches (mapbundle)
        discard_unreadable_cache(out / cache_file)
    identity = method.identity()

    # ---- features (cached per image)
    t = time.perf_counter()
    store = FeatureStore(out / FEATURES, "a")
    try:
        old = store.identity
        if old is not None and identity_sha(old) != identity_sha(identity):
            diff = ", ".join(identity_diff(old, identity))
            raise MapError(f"{out / FEATURES} holds features of another method (differing: {diff}); "
                           "use another --out or delete that directory")
        store.set_identity(identity)
        new: dict[str, tuple] = {}
        n_extracted, n_cached = _extract_all(dataset, store, method, executor, config.settings, config.progress, new)
        kps = [new[im.name][0] if im.name in new else store.keypoints(im.name) for im in images]
        gdescs = np.stack([new[im.name][1] if im.name in new else store.global_descriptor(im.name)
                           for im in images]).astype(np.float32)
        new.clear()
        feats = _FeatureCache(store, [im.name for im in images], config.feature_cache_size)
        timings["extract"] = time.perf_counter() - t

        # ---- pairs and matches
        t = time.perf_counter()
        pairs = select_pairs(len(images), config.pairs, gdescs, config)
        timings["pairs"] = time.perf_counter() - t
        log.info("matching %d image pairs (%s)", len(pairs), config.pairs)

        # ---- matching + geometric verification (cached per pair)
        t = time.perf_counter()
        estimate = any(im.camera_prior is not None for im in images)
        known = config.use_known_poses and dataset.has_poses and not estimate
        if estimate and config.use_known_poses and dataset.has_poses:
            log.info("intrinsics are not calibrated: running SfM (refining them) and aligning it to the poses")
        cams, cam_ids = camera_ids_for(images, config.camera_model, config.per_image_cameras)
        col_cams = colmap_prior_cameras(cams)
        verify_cameras = {k: cams[cid - 1].camera for k, cid in enumerate(cam_ids)}
        focal_priors = {k: bool(col_cams[cid - 1].has_prior_focal_length) for k, cid in enumerate(cam_ids)}
        ratio = config.sfm_min_inlier_ratio if estimate else config.min_inlier_ratio
        matches, verified, n_pairs_cached = _match_and_verify(pairs, images, feats, method, executor, config.settings,
                                                              known, identity, config, out, verify_cameras,
                                                              focal_priors, dict(enumerate(cam_ids)), ratio)
        n_inl = int(sum(len(v.inlier_matches) for v in verified.values()))
        log.info("%d/%d pairs verified (%d inlier matches)", len(verified), len(pairs), n_inl)
        two_view = two_view_focal_estimates(verified, cam_ids, focal_search_cameras(cams), config.focal_search)
        timings["match"] = time.perf_counter() - t
        pose_check = None
        if known and config.known_pose_check.enabled:
            t = time.perf_counter()
            pose_check = check_known_poses(matches, kps, verify_cameras, [im.cam_from_world for im in images], config,
                                           config.known_pose_check)
            timings["pose_check"] = time.perf_counter() - t
        if not verified:
            raise MapError(f"no image pair of the dataset has {config.min_verified_matches} geometrically "
                           f"verified matches (and {100 * config.min_inlier_ratio:g} % of its matches; "
                           f"{len(pairs)} pairs tried): the images do not overlap, or the poses/intrinsics "
                           "are wrong")

        # ---- COLMAP database
        t = time.perf_counter()
        db_path = out / DATABASE
        if db_path.exists():
            db_path.unlink()
        db = pycolmap.Database.open(str(db_path))
        try:
            with pycolmap.DatabaseTransaction(db):  # one commit for the whole import (1.5x less driver CPU)
                for cc in col_cams:
                    db.write_camera(cc, use_camera_id=True)
                for idx, im in enumerate(images):
                    db.write_image(pycolmap.Image(name=im.name, camera_id=cam_ids[idx], image_id=idx + 1),
                                   use_image_id=True)
                    db.write_keypoints(idx + 1, kps[idx].astype(np.float32).reshape(-1, 2) + 0.5)
                for (i, j), m in matches.items():
                    db.write_matches(i + 1, j + 1, np.stack([m.idx0, m.idx1], 1).astype(np.uint32).reshape(-1, 2))
                for (i, j), tvg in verified.items():
                    db.write_two_view_geometry(i + 1, j + 1, tvg)
        finally:
            db.close()
        timings["database"] = time.perf_counter() - t

        # ---- reconstruction
        t = time.perf_counter()
        fit = view_graph = None
        sfm = out / SFM_DIR
        if sfm.exists():
            shutil.rmtree(sfm)
        sfm.mkdir()
        image_root = _image_root(dataset)
        opts = sfm_pipeline_options(config, estimate, image_root is not None)
        image_dir = str(image_root) if image_root is not None else str(out)
        if known:
            rec = pycolmap.Reconstruction()
            for cc in col_cams:
                rec.add_camera_with_trivial_rig(cc)
            for idx, im in enumerate(images):
                pose = im.cam_from_world
                col_im = pycolmap.Image(name=im.name, keypoints=kps[idx].astype(np.float64) + 0.5,
                                        camera_id=cam_ids[idx], image_id=idx + 1)
                rec.add_image_with_trivial_frame(col_im, pose_to_rigid3d(pose))
            log.info("triangulating with the dataset's poses")
            with quiet_colmap():
                rec = pycolmap.triangulate_points(rec, str(db_path), image_dir, str(sfm), options=opts)
            mode = "triangulation"
        else:
            log.info("running incremental SfM (the dataset has no poses%s)",
                     "" if not dataset.has_poses else ": use_known_poses=False")
            rec = _incremental_sfm(db_path, image_dir, out / "sfm_models", opts)
            if rec is None:
                raise MapError("incremental SfM registered no images: the images do not overlap enough")
            if config.consistency.enabled:
                view_graph = _check_view_graph(rec, kps, verified, db_path, image_dir, out / "sfm_models", opts,
                                               config.consistency)
                rec = view_graph.reconstruction
            mode = "sfm"
            fit = _align_to_known_poses(rec, dataset) if config.align_sfm else None
        rec.write(str(sfm))
        timings["reconstruct"] = time.perf_counter() - t
        if rec.num_points3D() == 0:
            raise MapError("no 3D point could be triangulated from the verified matches: the images do not "
                           "overlap (or their baselines are too small)")

        # ---- point3D ids back into features.h5 (unregistered images keep no stale ids)
        write_point3D_ids(store, rec)
    finally:
        store.close()

    num_reg = sum(1 for _, im in rec.images.items() if im.has_pose)
    map_cams = refined_cameras(rec, cams)
    if mode == "triangulation":
        frame = frame_record(FRAME_DATASET)
    else:
        frame = frame_record(FRAME_ALIGNED, fit, f"{dataset.kind}:{dataset.root}") if fit is not None \
            else frame_record(FRAME_UP_TO_SCALE)
    checks = {cid: two_view_focal_agreement(c.K[0, 0], two_view[cid], config.focal_search.check_tolerance)
              for cid, c in map_cams.items() if cid in two_view and mode == "sfm"}
    for cid, chk in checks.items():
        if not chk["agrees"]:
            log.warning("camera %d: the SfM focal length %.1f px is %+.0f %% from the two-view self-calibration "
                        "(%.1f px from %d pairs): the reconstruction may be wrong", cid, map_cams[cid].K[0, 0],
                        100 * chk["sfm_vs_two_view"], chk["focal"], chk["pairs"])
    calibrated = config.calibration or {"source": f"dataset {dataset.kind}:{dataset.root}"}
    summaries = tuple(camera_summary(cid, c, cams[cid - 1], checks.get(cid), calibrated)
                      for cid, c in map_cams.items())
    consistency = None if view_graph is None else view_graph.to_dict([im.name for im in images])
    if pose_check is not None:
        consistency = {"checked": "known_poses", **pose_check.to_dict([im.name for im in images])}
        if pose_check.suspicious:
            log.warning("the known poses contradicted %d of %d pairs that verify without them (%.0f %%; warning above "
                        "%.0f %%): they disagree with the images, or the scene repeats so that most matches go to a copy "
                        "-- check the poses' clock offset, the camera mount and the calibration",
                        pose_check.num_contradicted, pose_check.num_checked,
                        100 * pose_check.contradicted_fraction, 100 * pose_check.warn_fraction)
    if view_graph is not None and view_graph.suspicious:
        log.warning("the SfM reconstruction contradicted %d of %d verified pairs (%.0f %%; after %d re-run(s) "
                    "without them %d of %d; warning above %.0f %%): the scene may be symmetric or repetitive and the "
                    "map may be wrong", view_graph.first.num_contradicted, view_graph.first.num_checked,
                    100 * view_graph.first.contradicted_fraction, view_graph.rounds, view_graph.final.num_contradicted,
                    view_graph.final.num_checked, 100 * config.consistency.warn_fraction)
    check = RegistrationCheck(num_reg, len(images), config.warn_registered_below) if mode == "sfm" else None
    registration = None if check is None else check.to_dict()
    if check is not None and check.partial:
        log.warning("SfM registered only %d of %d images (%.0f %%; warning below %.0f %%): the map covers part of the "
                    "images, and its view-graph check saw only their pairs", num_reg, len(images),
                    100 * check.fraction, 100 * check.warn_below)
    report = MapBuildReport(
        out_dir=out, mode=mode, num_images=len(images), num_registered=num_reg,
        num_points=int(rec.num_points3D()), mean_track_length=float(rec.compute_mean_track_length()),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
        num_pairs=len(pairs), num_verified_pairs=len(verified), num_verified_matches=n_inl,
        num_extracted=n_extracted, num_cached=n_cached, timings_s=timings, cameras=summaries,
        frame=frame["kind"], num_pairs_cached=n_pairs_cached, consistency=consistency,
        registration=registration,
        sparse=sparse_map_warning(int(rec.num_points3D()), num_reg, config.warn_points_per_image))
    if report.sparse:
        log.warning("%s", report.sparse)
    timings["total"] = time.perf_counter() - t_start
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "identity_sha": identity_sha(identity),
        "identity": identity,
        "settings": config.settings.to_dict(),
        "build": {"dataset_kind": dataset.kind, "dataset_root": str(dataset.root), "mode": mode,
                  "pairs": config.pairs, "executor": executor.name, "epipolar_max_error": config.epipolar_max_error,
                  "ransac_max_error": config.ransac_max_error,
                  "min_verified_matches": config.min_verified_matches,
                  "min_inlier_ratio": config.min_inlier_ratio,
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
        "cameras": list(summaries),
        "frame": frame,
        **({"consistency": consistency} if consistency is not None else {}),
        **({"registration": registration} if registration is not None else {}),
        "counts": {"images": num_reg, "dataset_images": len(images), "points": report.num_points,
                   "mean_track_length": round(report.mean_track_length, 4),
                   "mean_reprojection_error": round(report.mean_reprojection_error, 4),
                   "pairs": len(pairs), "verified_pairs": len(verified), "verified_matches": n_inl},
    }
    meta["files"] = file_records(out)  # sizes + SHA-256, verified at load
    write_map_yaml(out / MAP_YAML, meta)
    log.info("map %s: %d/%d images, %d points, track length %.2f, reprojection error %.2f px (%s, %.1f s)",
             out, num_reg, len(images), report.num_points, report.mean_track_length,
             report.mean_reprojection_error, mode, timings["total"])
    return report


# ------------------------------------------------------------------------------------------- CLI

def _abs_if_file(p: str | None) -> str | None:
    """Local paths become absolute (the map must find them from anywhere); URLs stay as they are."""
    if not p:
        return None
    q = Path(p).expanduser()
    return str(q.resolve()) if "://" not in str(p) else str(p)


def settings_from_args(args) -> MethodSettings:
    """The ``--method/--max-keypoints/--semantic/--semantic-weights/--checkpoint/--no-reasoning/--min-score`` args."""
    checkpoint, reasoning = _abs_if_file(args.checkpoint), False if args.no_reasoning else None
    if args.method == "conditioned":  # the map records what was chosen: the node follows the map
        from .conditioned import resolve_reasoning

        reasoning, checkpoint = resolve_reasoning("xfeat", args.semantic, checkpoint, reasoning)
    return MethodSettings(name=args.method, max_keypoints=int(args.max_keypoints), semantic=args.semantic,
                          semantic_weights=_abs_if_file(args.semantic_weights), checkpoint=checkpoint,
                          reasoning=reasoning, min_score=getattr(args, "min_score", "auto"))


def cli_map_build(args) -> int:
    """``semcond map build DATASET --out MAPDIR [...]``."""
    from .datasets import load_dataset

    from .executors import build_executor, executor_config_from_args
    from .methods import check_conditioned_options

    from .datasets.bag_poses import pose_source_from_args

    parse_pairs_spec(args.pairs)  # fail before loading anything
    pose_source = pose_source_from_args(args)
    check_conditioned_options(args.method, args.checkpoint, args.no_reasoning, args.min_score)
    exec_config = executor_config_from_args(args)
    calibration = None
    if getattr(args, "intrinsics", None):
        from .calibration_file import read_calibration_file

        calibration = read_calibration_file(args.intrinsics)
    dataset = load_dataset(args.dataset, args.frames, pose_source)
    if calibration is not None:
        from .calibration_file import with_calibration

        dataset = with_calibration(dataset, calibration)
    settings = settings_from_args(args)
    method = settings.build(device=args.device, precision=args.precision)
    config = MapBuildConfig(settings=settings, pairs=args.pairs,
                            camera_model=getattr(args, "camera_model", "SIMPLE_RADIAL"),
                            per_image_cameras=bool(getattr(args, "camera_per_image", False)),
                            calibration=calibration.record("map build --intrinsics") if calibration else None)
    executor = build_executor(exec_config)
    try:
        report = build_map(dataset, args.out, method, config, executor)
    finally:
        executor.close()
    import sys

    sys.stdout.write(
        f"map {report.out_dir}: {report.num_registered}/{report.num_images} images, {report.num_points} points, "
        f"mean track length {report.mean_track_length:.2f}, mean reprojection error "
        f"{report.mean_reprojection_error:.2f} px ({report.mode}; {report.num_verified_pairs}/{report.num_pairs} "
        f"pairs verified, {report.num_pairs_cached} from cache; {report.num_extracted} images extracted, "
        f"{report.num_cached} from cache)\n")
    for cam in report.cameras:
        sys.stdout.write(f"camera {describe_camera(cam)}\n")
    if report.registration is not None:
        sys.stdout.write(f"{describe_registration(report.registration)}\n")
    if report.sparse:
        sys.stdout.write(f"{report.sparse}\n")
    if report.consistency is not None:
        sys.stdout.write(f"{describe_consistency(report.consistency)}\n")
    if report.mode == "triangulation":      # known poses: do they agree with the images? (what the node adds)
        from .map_consistency import check_map

        sys.stdout.write(f"{check_map(report.out_dir)['line']}\n")
    if report.frame == FRAME_UP_TO_SCALE:
        sys.stdout.write("frame: up to scale (SfM without known poses); give it one with "
                         "`semcond map align MAP --to DATASET_WITH_POSES`\n")
    return 0
