"""Similarity alignment of an SfM map to known poses, and the map's frame record.

SfM has no scale and no absolute frame: a map built from images alone is *up to scale*. A similarity
``X' = s·R·X + t`` fitted (Umeyama 1991) from the registered camera centres to known centres of the same
images (ground truth, motion capture, odometry, surveyed positions) moves the map into that frame.
:func:`align_map` rewrites a built map bundle (``semcond map align MAP --to DATASET``); ``map.yaml`` records
the frame in its ``frame`` entry:

* ``dataset``: triangulated with the dataset's own poses (their frame and units);
* ``aligned``: SfM, then a similarity to known poses (``similarity``: scale, R, t; ``fit``: residuals);
* ``up_to_scale``: SfM in its own arbitrary frame and unit.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import InputError, MapError
from .types import Pose

log = logging.getLogger(__name__)

FRAME_DATASET = "dataset"
FRAME_ALIGNED = "aligned"
FRAME_UP_TO_SCALE = "up_to_scale"
MIN_ALIGN_IMAGES = 3


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (s, R, t) with ``dst ≈ s R src + t`` (Umeyama 1991), N×3 inputs."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = np.mean(np.sum(a ** 2, axis=1))
    s = float(np.trace(np.diag(S) @ D) / max(var, 1e-300))
    return s, R, mu_d - s * R @ mu_s


@dataclass(frozen=True)
class Similarity:
    """``X' = scale · R · X + t`` (new frame from old)."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float64).reshape(-1, 3)
        return self.scale * p @ self.R.T + self.t

    def transform_pose(self, cam_from_world: Pose) -> Pose:
        """The same camera's ``cam_from_world`` in the new frame (camera coordinates scaled by ``scale``)."""
        R = cam_from_world.R @ self.R.T
        return Pose(R, self.scale * cam_from_world.t - R @ self.t)

    def inverse(self) -> "Similarity":
        Ri = self.R.T
        return Similarity(1.0 / self.scale, Ri, -Ri @ self.t / self.scale)

    def to_pycolmap(self):
        import pycolmap

        return pycolmap.Sim3d(float(self.scale), pycolmap.Rotation3d(np.asarray(self.R, np.float64)),
                              np.asarray(self.t, np.float64))

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": [[float(v) for v in row] for row in self.R],
                "t": [float(v) for v in self.t]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Similarity":
        return cls(float(d["scale"]), np.asarray(d["R"], np.float64).reshape(3, 3),
                   np.asarray(d["t"], np.float64).reshape(3))


@dataclass(frozen=True)
class AlignmentFit:
    """A fitted similarity and how well the aligned centres agree with the known ones (target units)."""

    similarity: Similarity
    num_images: int
    rms: float
    max_error: float
    median_error: float

    def to_dict(self) -> dict:
        return {"num_images": self.num_images, "rms": self.rms, "median_error": self.median_error,
                "max_error": self.max_error}


def fit_similarity(src: np.ndarray, dst: np.ndarray, src_rotations: np.ndarray | None = None,
                   dst_rotations: np.ndarray | None = None) -> AlignmentFit:
    """Umeyama similarity from ``src`` to ``dst`` centres (N×3, N ≥ 3, not collinear) and its residuals.

    With the cameras' rotations (N×3×3 ``cam_from_world``), the camera axes take part too: after a first
    fit on the centres gives the scale ``s``, the fit is redone on the centres plus, per camera, the three
    points one trajectory radius ``r`` along its axes (``C + r/s · axis`` ↔ ``C' + r · axis'``). Centres
    alone leave the rotation about a (nearly) straight trajectory undetermined — on Strecha fountain that
    left 0.45° of rotation error in every localized pose."""
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(src) < MIN_ALIGN_IMAGES:
        raise InputError(f"a similarity needs at least {MIN_ALIGN_IMAGES} camera centres, got {len(src)}")
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    if sv[0] <= 0 or (sv[1] < 1e-9 * sv[0] and src_rotations is None):
        raise InputError("the camera centres are (nearly) collinear: a similarity is not determined by them")
    s, R, t = umeyama(src, dst)
    if src_rotations is not None and dst_rotations is not None:
        r = float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1))) or 1.0
        Rs = np.asarray(src_rotations, np.float64).reshape(-1, 3, 3)
        Rd = np.asarray(dst_rotations, np.float64).reshape(-1, 3, 3)
        aug_src = np.concatenate([src] + [src + (r / s) * Rs[:, k, :] for k in range(3)])
        aug_dst = np.concatenate([dst] + [dst + r * Rd[:, k, :] for k in range(3)])
        s, R, t = umeyama(aug_src, aug_dst)
    sim = Similarity(s, R, t)
    err = np.linalg.norm(sim.apply(src) - dst, axis=1)
    return AlignmentFit(sim, len(src), float(np.sqrt(np.mean(err ** 2))), float(err.max()), float(np.median(err)))


def matching_poses(rec, dataset) -> tuple[list[str], list[Pose], list[Pose]]:
    """Names, reconstruction poses and known poses (``cam_from_world``) of the registered images that
    ``dataset`` poses."""
    from .colmap_glue import pose_from_rigid3d

    names, src, dst = [], [], []
    for _, im in sorted(rec.images.items()):
        if not im.has_pose or im.name not in dataset:
            continue
        known = dataset.by_name(im.name).cam_from_world
        if known is None:
            continue
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        names.append(im.name)
        src.append(pose_from_rigid3d(cfw))
        dst.append(known)
    return names, src, dst


def fit_to_poses(src: list[Pose], dst: list[Pose]) -> AlignmentFit:
    """:func:`fit_similarity` on the centres and orientations of two lists of the same cameras' poses."""
    return fit_similarity(np.array([p.center for p in src]).reshape(-1, 3),
                          np.array([p.center for p in dst]).reshape(-1, 3),
                          np.array([p.R for p in src]).reshape(-1, 3, 3), np.array([p.R for p in dst]).reshape(-1, 3, 3))


def align_reconstruction(rec, dataset) -> AlignmentFit:
    """Fit the similarity from ``rec``'s registered cameras to ``dataset``'s poses and apply it in place."""
    names, src, dst = matching_poses(rec, dataset)
    if len(names) < MIN_ALIGN_IMAGES:
        raise InputError(f"only {len(names)} registered map images have a known pose in the dataset (by name); "
                         f"a similarity needs at least {MIN_ALIGN_IMAGES}")
    fit = fit_to_poses(src, dst)
    rec.transform(fit.similarity.to_pycolmap())
    return fit


def frame_record(kind: str, fit: AlignmentFit | None = None, source: str | None = None) -> dict:
    """The ``frame`` entry of ``map.yaml``."""
    d: dict[str, Any] = {"kind": kind}
    if kind == FRAME_UP_TO_SCALE:
        d["note"] = "SfM map in its own frame and unit (up to scale); run `semcond map align` to give it one"
    if fit is not None:
        d["similarity"] = fit.similarity.to_dict()
        d["fit"] = fit.to_dict()
    if source is not None:
        d["aligned_to"] = source
        d["aligned_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return d


def frame_kind(meta: Mapping[str, Any]) -> str:
    """The frame kind of a map's metadata (maps from before this entry: by build mode)."""
    frame = meta.get("frame")
    if isinstance(frame, Mapping) and frame.get("kind") in (FRAME_DATASET, FRAME_ALIGNED, FRAME_UP_TO_SCALE):
        return str(frame["kind"])
    mode = (meta.get("build") or {}).get("mode")
    return FRAME_DATASET if mode == "triangulation" else FRAME_UP_TO_SCALE


def describe_frame(meta: Mapping[str, Any]) -> str:
    """One line for logs and diagnostics: what units/frame the map's poses are in (and, for an SfM map whose
    reconstruction contradicted its verified pairs, that it may be wrong: ``pair_consistency.py``; that placed too
    few of its images, that it is partial: ``registration_check.py``)."""
    kind = frame_kind(meta)
    if kind == FRAME_UP_TO_SCALE:
        line = "up to scale (SfM map, not aligned: poses are in arbitrary units)"
    elif kind == FRAME_ALIGNED:
        src = (meta.get("frame") or {}).get("aligned_to")
        line = f"aligned to known poses{f' ({src})' if src else ''}"
    else:
        line = "the mapping dataset's poses"
    check = meta.get("consistency")
    if isinstance(check, Mapping) and check.get("agrees") is False:
        what = ("the known poses contradicted {}/{} of the pairs that verify without them"
                if check.get("checked") == "known_poses" else
                "the SfM reconstruction contradicted {}/{} of its verified pairs")
        line += "; MAY BE WRONG: " + what.format(check.get("pairs_contradicted"), check.get("pairs_checked"))
    reg = meta.get("registration")   # registration_check.py
    if isinstance(reg, Mapping) and reg.get("agrees") is False:
        line += f"; PARTIAL: the SfM placed only {reg.get('registered')}/{reg.get('images')} of its images"
    return line


def align_map(map_dir: str | Path, dataset, source: str | None = None, refine: bool = False,
              retriangulate: bool = False, refinement_config=None, calibration=None) -> AlignmentFit:
    """Rewrite the map bundle in ``map_dir`` in the frame of ``dataset``'s poses (same image names).

    ``refine``: then hold the known poses fixed and re-fit the estimated cameras and the points to them
    (:mod:`semcond_core.pose_refinement`, ``refinement_config``; for exact poses only), and
    (``retriangulate``) make the points again from the matches verified under the known poses and the refined
    cameras (:mod:`semcond_core.known_pose_triangulation`; measured no better, so not the default).
    ``calibration`` (a :class:`~semcond_core.calibration_file.Calibration`, needs ``refine``): the map's
    cameras of its image size are set to it and held fixed, and the points are re-triangulated under the known
    poses (``map align --refine --camera FILE``; :mod:`semcond_core.map_calibration`). A calibration of
    another size is refused before anything is written."""
    from .map_calibration import set_calibration, target_cameras
    from .mapbundle import MAP_YAML, SFM_DIR, _read_reconstruction, file_records, read_map_yaml, write_map_yaml

    path = Path(map_dir).expanduser()
    if not path.is_dir():
        raise MapError(f"map directory {path} does not exist (build one with `semcond map build`)")
    meta = read_map_yaml(path)
    rec = _read_reconstruction(path / SFM_DIR)
    targets = None
    if calibration is not None:
        if not refine:
            raise InputError("--camera needs --refine: the calibrated camera is fitted under the known poses, "
                             "which --refine trusts as exact")
        targets = target_cameras(meta, calibration)   # refuses a calibration of another size, nothing written
        retriangulate = True
    fit = align_reconstruction(rec, dataset)
    if targets is not None:
        set_calibration(rec, meta, targets, calibration)
    refinement = _refine_to_dataset(rec, dataset, meta, refinement_config) if refine else None
    retriangulation = None
    if refine and retriangulate:
        rec, retriangulation = _retriangulate(rec, path, dataset, meta)
    rec.write(str(path / SFM_DIR))
    previous = meta.get("frame")
    meta["frame"] = frame_record(FRAME_ALIGNED, fit, source or f"{dataset.kind}:{dataset.root}")
    if refinement is not None:
        meta["frame"]["refined_to_known_poses"] = refinement.to_dict()
    if retriangulation is not None:
        meta["frame"]["retriangulated"] = retriangulation.to_dict()
    if targets is not None:
        meta["frame"]["calibrated_cameras"] = list(targets)
    if isinstance(previous, Mapping) and previous.get("kind") == FRAME_ALIGNED:
        meta["frame"]["previous"] = dict(previous)
    meta["files"] = file_records(path)  # sizes + SHA-256 of the rewritten files
    write_map_yaml(path / MAP_YAML, meta)
    log.info("map %s aligned to %d known camera centres: scale %.6g, RMS %.4g, max %.4g (target units)",
             path, fit.num_images, fit.similarity.scale, fit.rms, fit.max_error)
    return fit


def _refine_to_dataset(rec, dataset, meta: dict, config=None):
    """:func:`~semcond_core.pose_refinement.refine_to_known_poses` with ``dataset``'s poses (``config``: a
    ``PoseRefinementConfig``, default: the map's model, principal point and distortion refined); the refined
    cameras are written into ``meta['cameras']`` (the map's record of them)."""
    from .pose_refinement import PoseRefinementConfig, refine_to_known_poses

    names, _, dst = matching_poses(rec, dataset)
    cams = meta.get("cameras") or []
    estimated = [int(c["id"]) for c in cams if c.get("intrinsics") == "estimated"]
    res = refine_to_known_poses(rec, dict(zip(names, dst)), estimated, config or PoseRefinementConfig())
    for c in cams:
        new = res.cameras_after.get(int(c["id"]))
        if new is not None:
            c["model"], c["params"] = new.model, list(new.params)
    return res


def _retriangulate(rec, path: Path, dataset, meta: dict):
    """:func:`~semcond_core.known_pose_triangulation.retriangulate_known_poses` of the map in ``path``; its
    point ids go into ``features.h5`` and its counts into ``meta``."""
    from .known_pose_triangulation import retriangulate_known_poses, write_point3D_ids
    from .mapbundle import DATABASE, FEATURES, FeatureStore
    from .mapping import _image_root

    new, res = retriangulate_known_poses(rec, path / DATABASE, path / "retriangulation_work",
                                         str(_image_root(dataset)) if _image_root(dataset) else None)
    with FeatureStore(path / FEATURES, "a") as store:
        write_point3D_ids(store, new)
    counts = meta.setdefault("counts", {})
    counts.update(points=res.points_after, mean_track_length=round(res.track_length_after, 4),
                  mean_reprojection_error=round(res.reprojection_error, 4))
    return new, res


def cli_map_align(args) -> int:
    """``semcond map align MAP --to DATASET [--frames SEL] [--refine [--refine-model MODEL | --camera FILE]]``."""
    import sys

    from .datasets import load_dataset

    from .mapbundle import read_map_yaml
    from .pose_refinement import PoseRefinementConfig

    from .datasets.bag_poses import pose_source_from_args

    pose_source = pose_source_from_args(args)        # bad --pose-* options fail before anything is read
    model = getattr(args, "refine_model", None)
    camera_file = getattr(args, "camera", None)
    if model and not getattr(args, "refine", False):
        raise InputError("--refine-model needs --refine (it says which camera model --refine fits)")
    if camera_file and not getattr(args, "refine", False):
        raise InputError("--camera needs --refine: the calibrated camera is fitted under the known poses, which "
                         "--refine trusts as exact")
    if camera_file and model:
        raise InputError("--camera and --refine-model exclude each other: a calibrated camera is kept as given")
    if not Path(args.map).expanduser().is_dir():
        raise MapError(f"map directory {args.map} does not exist (build one with `semcond map build`)")
    meta = read_map_yaml(Path(args.map).expanduser())   # a broken map fails before the dataset is loaded
    calibration = None
    if camera_file:
        from .calibration_file import read_calibration_file
        from .map_calibration import target_cameras

        calibration = read_calibration_file(camera_file)
        target_cameras(meta, calibration)                # a calibration of another size fails before loading
    dataset = load_dataset(args.to, args.frames, pose_source)
    if not any(im.cam_from_world is not None for im in dataset.images):
        raise InputError(f"dataset {args.to} has no poses to align the map to")
    fit = align_map(args.map, dataset, source=args.to, refine=bool(getattr(args, "refine", False)),
                    refinement_config=PoseRefinementConfig(camera_model=model) if model else None,
                    calibration=calibration)
    s = fit.similarity
    sys.stdout.write(f"map {args.map} aligned to {args.to}: {fit.num_images} images, scale {s.scale:.6g}, "
                     f"centre residual RMS {fit.rms:.4g} / max {fit.max_error:.4g} (units of {args.to})\n")
    if getattr(args, "refine", False):
        from .sfm_cameras import describe_camera

        for cam in read_map_yaml(Path(args.map).expanduser())["cameras"]:
            how = "re-triangulated under the known poses" if calibration is not None and "calibration" in cam \
                else "refined to the known poses"
            sys.stdout.write(f"camera {describe_camera(cam)} ({how})\n")
        from .map_consistency import check_map     # the known poses are the map's now: do they fit its images?

        sys.stdout.write(f"{check_map(Path(args.map).expanduser())['line']}\n")
    return 0
