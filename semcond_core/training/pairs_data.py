"""Training pairs: a cache (HDF5) of frozen-network outputs + ground truth, and a torch Dataset over it.

The base extractor and the semantic backbone are frozen, so their outputs are computed once per image
and stored; epochs then only run the reasoning module. Extraction goes through
:class:`~semcond_core.conditioned.ConditionedExtractor` with ``reasoning=False``, i.e. exactly the raw
(L2-normalised) descriptors the reasoning module sees at inference time.

Cache layout (``CACHE_DIR/pairs-<key>.h5``; ``key`` hashes everything that changes the contents)::

    attrs: format, version, key, identity (JSON), config (JSON), texture_dim, semantic_dim, top_k
    images/<id>:  keypoints (N,2) f32, scores (N,) f32, desc_t (N,Dt) f16, desc_s (N,Ds) f16; attrs width, height, name
    pairs/<id>:   matches0 (N0,) i32, matches1 (N1,) i32  (index / −1 sure unmatched / −2 ignored)
                  attrs image0, image1, group, source (index into data.sources), kind

Sources: depth + pose pairs (synthetic scenes generated into ``CACHE_DIR/scenes``, or any dataset with
depth) chosen by covisibility, random homographies of photos with photometric augmentation, and real
multi-view pairs with ground-truth cameras (LighterGlue candidates checked against the true epipolar
geometry).
A cache is written under ``*.partial`` and renamed when complete, so an interrupted build never leaves a
cache that looks finished.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from ..datasets.base import read_color_image
from ..errors import DatasetError, InputError
from . import groundtruth as gt
from .view_pairs import select_view_pairs, subsample_frames
from .config import (DepthSource, HomographyParams, HomographySource, MultiviewSource, PhotometricParams,
                     SyntheticSource, TrainConfig)

log = logging.getLogger(__name__)

FORMAT = "semcond-train-pairs"
VERSION = 2  # 2: multiview pairs carry their cameras (attrs K0, K1, T_0to1) for the validation's pose AUC
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm")


# ------------------------------------------------------------------------------------ homographies


def sample_homography(rng: np.random.Generator, size: tuple[int, int], params: HomographyParams = HomographyParams(),
                      max_tries: int = 100) -> np.ndarray:
    """Random 3×3 homography (image-0 px → image-1 px) for an image of ``size`` = (W, H).

    ``H = T(c + t) · R(θ) · S(s) · P(p) · T(−c)`` around the image centre ``c``: perspective ``p`` (the
    homogeneous coordinate changes by at most ``max_perspective`` at the image border), log-uniform scale,
    rotation, translation (fraction of the size). Resampled until at least ``min_overlap`` of image 0
    lands inside image 1 and the border stays in front (positive w); after ``max_tries`` the limits are
    halved.
    """
    W, H = size
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    ys, xs = np.mgrid[0:H:max(H // 16, 1), 0:W:max(W // 16, 1)]
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    corners = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], dtype=np.float64)
    p = params
    for attempt in range(max_tries * 4):
        if attempt and attempt % max_tries == 0:  # hard to satisfy: shrink the limits
            p = replace(p, max_rotation_deg=p.max_rotation_deg / 2, max_perspective=p.max_perspective / 2,
                        max_translation=p.max_translation / 2,
                        scale_range=(math.sqrt(p.scale_range[0]), math.sqrt(p.scale_range[1])))
        th = np.deg2rad(rng.uniform(-p.max_rotation_deg, p.max_rotation_deg))
        s = math.exp(rng.uniform(math.log(p.scale_range[0]), math.log(p.scale_range[1])))
        px, py = rng.uniform(-1, 1, 2) * p.max_perspective / np.array([W / 2.0, H / 2.0]) / 2
        t = rng.uniform(-1, 1, 2) * p.max_translation * np.array([W, H])
        Tc = np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1.0]])
        P = np.array([[1, 0, 0], [0, 1, 0], [px, py, 1.0]])
        S = np.diag([s, s, 1.0])
        R = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1.0]])
        Tb = np.array([[1, 0, c[0] + t[0]], [0, 1, c[1] + t[1]], [0, 0, 1.0]])
        Hm = Tb @ R @ S @ P @ Tc
        w = np.concatenate([corners, np.ones((4, 1))], 1) @ Hm[2]
        if np.any(w <= 0.1):
            continue
        warped, ok = gt.warp_homography(grid, Hm)
        inside = ok & (warped[:, 0] >= 0) & (warped[:, 0] <= W - 1) & (warped[:, 1] >= 0) & (warped[:, 1] <= H - 1)
        if inside.mean() >= p.min_overlap:
            return Hm / Hm[2, 2]
    raise InputError(f"could not sample a homography with min_overlap {params.min_overlap} for a {W}x{H} image")


def photometric_augment(image: np.ndarray, rng: np.random.Generator,
                        params: PhotometricParams = PhotometricParams()) -> np.ndarray:
    """Random brightness / contrast / gamma / Gaussian noise / blur of a uint8 BGR image."""
    import cv2

    x = image.astype(np.float32) / 255.0
    gain = rng.uniform(1 - params.contrast, 1 + params.contrast)
    x = (x - x.mean()) * gain + x.mean() + rng.uniform(-params.brightness, params.brightness)
    x = np.clip(x, 0.0, 1.0) ** rng.uniform(*params.gamma)
    if params.noise_std > 0:
        x = x + rng.normal(0.0, rng.uniform(0, params.noise_std) / 255.0, x.shape).astype(np.float32)
    out = np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if params.max_blur_sigma > 0 and rng.uniform() < params.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.3, params.max_blur_sigma))
    return out


def resize_long_edge(image: np.ndarray, long_edge: int) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    s = long_edge / max(h, w)
    if abs(s - 1.0) < 1e-9:
        return image
    return cv2.resize(image, (max(16, round(w * s)), max(16, round(h * s))),
                      interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)


def list_images(folder: str | Path, recursive: bool = False) -> list[Path]:
    root = Path(folder)
    if not root.is_dir():
        raise DatasetError(f"homography source: image folder {root} does not exist (set data.sources[].images)")
    found = root.rglob("*") if recursive else root.iterdir()
    files = sorted(p for p in found if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                   and not p.name.endswith(".depth.png"))
    if not files:
        raise DatasetError(f"homography source: no images ({', '.join(IMAGE_SUFFIXES)}) in {root}")
    return files


# ---------------------------------------------------------------------------------- depth sources


def _scaled_K(K: np.ndarray, s: int) -> np.ndarray:
    """Intrinsics of the decimated image ``img[::s, ::s]`` (pixel (i, j) ↔ original (s·i, s·j))."""
    K2 = K.copy()
    K2[:2] /= s
    return K2


def select_depth_pairs(frames: Sequence[Any], covis: tuple[float, float], max_pairs: int,
                       rng: np.random.Generator, decimate: int = 4) -> list[tuple[int, int, float]]:
    """Pairs (i, j, overlap) of posed frames with depth whose overlap ``min(c_ij, c_ji)`` lies in ``covis``
    (``c_ij`` = :func:`~semcond_core.training.groundtruth.covisibility`, depth-consistent), at most
    ``max_pairs`` of them chosen at random."""
    small = []
    for im in frames:
        d = im.load_depth()
        if d is None:
            raise DatasetError(f"frame {im.name} has no depth map (depth sources need depth + pose)")
        small.append(np.ascontiguousarray(d[::decimate, ::decimate]))
    Ks = [_scaled_K(im.camera.K, decimate) for im in frames]
    poses = [im.cam_from_world.matrix for im in frames]
    lo, hi = covis
    good = []
    for i in range(len(frames)):
        for j in range(i + 1, len(frames)):
            T = gt.relative_pose(poses[i], poses[j])
            size_j = (small[j].shape[1], small[j].shape[0])
            size_i = (small[i].shape[1], small[i].shape[0])
            c_ij = gt.covisibility(small[i], Ks[i], Ks[j], T, size_j, small[j], stride=2)
            if c_ij < lo:
                continue
            c_ji = gt.covisibility(small[j], Ks[j], Ks[i], np.linalg.inv(T), size_i, small[i], stride=2)
            ov = min(c_ij, c_ji)
            if lo <= ov <= hi:
                good.append((i, j, ov))
    if len(good) > max_pairs:
        keep = sorted(rng.choice(len(good), max_pairs, replace=False))
        good = [good[k] for k in keep]
    return good


def load_synthetic_scene(cache_dir: str | Path, src: SyntheticSource, seed: int):
    """Generate (once, atomically) and load the synthetic 7-Scenes-format scene of ``seed`` under
    ``CACHE_DIR/scenes``."""
    from ..datasets.sevenscenes import load_7scenes
    from ..datasets.synthetic import SyntheticConfig, ensure_synthetic

    config = SyntheticConfig(seed=int(seed), n_map=src.n_map, n_test=src.n_test, width=src.width,
                             height=src.height)
    name = f"s{seed}-m{src.n_map}-t{src.n_test}-{src.width}x{src.height}"
    root = ensure_synthetic(name, config, cache=Path(cache_dir) / "scenes")
    return load_7scenes(root, "all", kind="synthetic")


# ------------------------------------------------------------------------------------------ cache


def extractor_config(cfg: TrainConfig, device: str | None = None):
    """The ConditionedConfig (raw descriptors, no reasoning) used to fill the cache."""
    from ..conditioned import ConditionedConfig

    opts = dict(cfg.extractor_options)
    opts["top_k" if cfg.extractor == "xfeat" else "max_keypoints"] = cfg.data.top_k
    return ConditionedConfig(extractor=cfg.extractor, extractor_options=opts, semantic=cfg.semantic,
                             semantic_weights=cfg.semantic_weights, semantic_options=dict(cfg.semantic_options),
                             reasoning=False, device=device or cfg.train.device, precision="fp32")


def input_identity_of(extractor) -> dict:
    """``{"extractor": ..., "semantic": ...}`` of a ConditionedExtractor (what checkpoints store)."""
    ident = extractor.identity()
    return {"extractor": ident["extractor"], "semantic": ident["semantic"]}


def cache_key(cfg: TrainConfig, identity: dict) -> str:
    """Hash of what changes the cache contents (not the split, val_fraction or num_keypoints)."""
    data = asdict(cfg.data)
    data.pop("val_fraction", None)
    data.pop("num_keypoints", None)
    data.pop("cache_dir", None)
    for s in data["sources"]:
        s.pop("split", None)
    blob = json.dumps({"version": VERSION, "data": data, "identity": identity, "extractor": cfg.extractor,
                       "extractor_options": dict(cfg.extractor_options), "semantic": cfg.semantic,
                       "semantic_options": dict(cfg.semantic_options)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class CacheInfo:
    path: Path
    key: str
    n_pairs: int
    n_images: int
    texture_dim: int
    semantic_dim: int
    top_k: int
    identity: dict
    build_seconds: float     # 0 when an existing cache was reused
    seconds_per_pair: float  # of the build that wrote the cache


class _Writer:
    def __init__(self, h5, extractor) -> None:
        self.h5 = h5
        self.extractor = extractor
        self.images = h5.require_group("images")
        self.pairs = h5.require_group("pairs")
        self.n_images = 0
        self.n_pairs = 0
        self.dims: tuple[int, int] | None = None

    def add_image(self, image_bgr: np.ndarray, name: str):
        feats = self.extractor.extract(image_bgr)
        key = f"{self.n_images:07d}"
        g = self.images.create_group(key)
        g.create_dataset("keypoints", data=feats.keypoints.astype(np.float32))
        g.create_dataset("scores", data=feats.scores.astype(np.float32))
        g.create_dataset("desc_t", data=feats.desc_texture.astype(np.float16))
        g.create_dataset("desc_s", data=feats.desc_semantic.astype(np.float16))
        g.attrs["width"], g.attrs["height"] = feats.image_size
        g.attrs["name"] = name
        self.dims = (feats.desc_texture.shape[1], feats.desc_semantic.shape[1])
        self.n_images += 1
        return key, feats

    def add_pair(self, key0: str, key1: str, res: gt.GroundTruth, group: str, source: int, kind: str,
                 geometry: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        """``geometry`` = (K0, K1, T_0to1) of the cached (resized) images, when the pair has cameras."""
        g = self.pairs.create_group(f"{self.n_pairs:07d}")
        g.create_dataset("matches0", data=res.matches0.astype(np.int32))
        g.create_dataset("matches1", data=res.matches1.astype(np.int32))
        g.attrs.update({"image0": key0, "image1": key1, "group": group, "source": int(source), "kind": kind,
                        "n_matches": len(res)})
        if geometry is not None:
            for name, value in zip(("K0", "K1", "T_0to1"), geometry):
                g.attrs[name] = np.asarray(value, dtype=np.float64)
        self.n_pairs += 1


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="pair", disable=not enabled, dynamic_ncols=True, leave=False)


def _fill_depth(w: _Writer, cfg: TrainConfig, dataset, source: int, group: str, covis, max_pairs, rng,
                progress: bool) -> None:
    d = cfg.data
    frames = [im for im in dataset.images if im.depth_path is not None and im.cam_from_world is not None]
    if len(frames) < 2:
        raise DatasetError(f"dataset {dataset.root}: fewer than two frames with depth and pose")
    pairs = select_depth_pairs(frames, covis, max_pairs, rng)
    if not pairs:
        log.warning("%s: no frame pair with overlap in [%.2f, %.2f]", group, *covis)
        return
    keys: dict[int, tuple[str, Any]] = {}
    depths: dict[int, np.ndarray] = {}
    bar = _progress(len(pairs), f"pairs {group}", progress)
    for i, j, _ in pairs:
        for k in (i, j):
            if k not in keys:
                fr = frames[k]
                if fr.camera.has_distortion:
                    raise DatasetError(f"frame {fr.name}: depth pairs need undistorted (pinhole) images")
                keys[k] = w.add_image(fr.load_image(), f"{group}/{fr.name}")
                dep = fr.load_depth()
                size = tuple(keys[k][1].image_size)
                if dep.shape[::-1] != size:
                    raise DatasetError(f"{fr.depth_path}: depth is {dep.shape[1]}x{dep.shape[0]} but the image is "
                                       f"{size[0]}x{size[1]} (depth must be registered to the colour image)")
                depths[k] = dep
        (k0, f0), (k1, f1) = keys[i], keys[j]
        d0, d1 = depths[i], depths[j]
        T = gt.relative_pose(frames[i].cam_from_world.matrix, frames[j].cam_from_world.matrix)
        res = gt.depth_matches(f0.keypoints, f1.keypoints, d0, d1, frames[i].camera.K, frames[j].camera.K, T,
                               px_thresh=d.px_thresh, depth_tol=d.depth_tol, neg_thresh=d.neg_thresh)
        w.add_pair(k0, k1, res, group, source, "depth")
        bar.update(1)
    bar.close()


def _fill_homography(w: _Writer, cfg: TrainConfig, src: HomographySource, source: int, progress: bool) -> None:
    import cv2

    d = cfg.data
    root = Path(src.images)
    files = list_images(root, src.recursive)
    files = [files[i] for i in subsample_frames(len(files), src.max_images)]
    bar = _progress(len(files) * src.pairs_per_image, f"homographies {Path(src.images).name}", progress)
    for fi, path in enumerate(files):
        photo = read_color_image(path)
        photo = resize_long_edge(photo, src.long_edge)
        h, wd = photo.shape[:2]
        group = f"{root.name}/{path.relative_to(root).as_posix()}"
        for p in range(src.pairs_per_image):
            rng = np.random.default_rng([d.seed, source, fi, p])
            Hm = sample_homography(rng, (wd, h), src.homography)
            warped = cv2.warpPerspective(photo, Hm, (wd, h), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
            k0, f0 = w.add_image(photometric_augment(photo, rng, src.photometric), f"{group}#{p}/0")
            k1, f1 = w.add_image(photometric_augment(warped, rng, src.photometric), f"{group}#{p}/1")
            res = gt.homography_matches(f0.keypoints, f1.keypoints, Hm, px_thresh=d.px_thresh,
                                        size0=(wd, h), size1=(wd, h), neg_thresh=d.neg_thresh)
            w.add_pair(k0, k1, res, group, source, "homography")
            bar.update(1)
    bar.close()


def _fill_multiview(w: _Writer, cfg: TrainConfig, src: MultiviewSource, source: int, progress: bool,
                    device: str | None) -> None:
    from ..datasets import load_dataset
    from ..methods import LighterGlueMethod

    ds = load_dataset(src.dataset, src.frames)
    frames = [im for im in ds.images if im.cam_from_world is not None]
    frames = [frames[i] for i in subsample_frames(len(frames), src.max_frames)]
    if len(frames) < 2:
        raise DatasetError(f"multiview source {src.dataset}: fewer than two frames with ground-truth cameras")
    scene = Path(str(ds.root)).name
    glue = LighterGlueMethod(max_keypoints=cfg.data.top_k, min_conf=src.matcher_min_conf,
                             device=device or cfg.train.device)
    pairs = select_view_pairs([fr.cam_from_world.matrix for fr in frames], src.pairs, max_gap=src.max_gap,
                              neighbors=src.neighbors, max_angle_deg=src.max_angle_deg, max_pairs=src.max_pairs,
                              seed=(cfg.data.seed, source))
    if not pairs:
        log.warning("multiview %s: no frame pair selected (rule %s)", scene, src.pairs)
    keys: dict[int, tuple[str, Any, np.ndarray]] = {}
    bar = _progress(len(pairs), f"multiview {scene}", progress)
    for i, j in pairs:
        for k in (i, j):
            if k not in keys:
                fr = frames[k]
                if fr.camera.has_distortion:
                    raise DatasetError(f"frame {fr.name}: multiview pairs need undistorted (pinhole) images")
                image = fr.load_image()
                small = resize_long_edge(image, src.long_edge)
                sx, sy = small.shape[1] / image.shape[1], small.shape[0] / image.shape[0]
                key, feats = w.add_image(small, f"{scene}/{fr.name}")
                keys[k] = (key, feats, fr.camera.scaled(sx, sy).K)
        (k0, f0, K0), (k1, f1, K1) = keys[i], keys[j]
        m = glue.match(f0, f1)
        cand = np.stack([m.idx0, m.idx1], axis=1) if len(m) else np.zeros((0, 2), np.int64)
        T = gt.relative_pose(frames[i].cam_from_world.matrix, frames[j].cam_from_world.matrix)
        res = gt.epipolar_matches(f0.keypoints, f1.keypoints, cand, K0, K1, T, px_thresh=src.epipolar_px,
                                  neg_thresh=cfg.data.neg_thresh)
        w.add_pair(k0, k1, res, f"{scene}/{i}-{j}", source, "multiview", geometry=(K0, K1, T))
        bar.update(1)
    bar.close()


def build_pair_cache(cfg: TrainConfig, progress: bool = True, device: str | None = None,
                     rebuild: bool = False) -> CacheInfo:
    """Build (or reuse) the pair cache for ``cfg``; returns its :class:`CacheInfo`."""
    import h5py

    from ..conditioned import ConditionedExtractor
    from ..datasets import load_dataset

    if not cfg.data.sources:
        raise InputError("training config: data.sources is empty (add synthetic, depth or homography sources)")
    cache_dir = Path(cfg.data.cache_dir)
    extractor = ConditionedExtractor(extractor_config(cfg, device))
    identity = input_identity_of(extractor)
    key = cache_key(cfg, identity)
    path = cache_dir / f"pairs-{key}.h5"
    if path.is_file() and not rebuild:
        info = read_cache_info(path)
        if info.key == key:
            log.info("reusing pair cache %s (%d pairs)", path, info.n_pairs)
            return info
    cache_dir.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    t0 = time.perf_counter()
    with h5py.File(partial, "w") as h5:
        w = _Writer(h5, extractor)
        for si, src in enumerate(cfg.data.sources):
            if isinstance(src, SyntheticSource):
                for seed in src.seeds:
                    ds = load_synthetic_scene(cache_dir, src, seed)
                    rng = np.random.default_rng([cfg.data.seed, si, seed])
                    _fill_depth(w, cfg, ds, si, f"synthetic-{seed}", src.covisibility, src.max_pairs, rng, progress)
            elif isinstance(src, DepthSource):
                ds = load_dataset(src.dataset, src.frames)
                frames = ds.images
                if len(frames) > src.max_frames:
                    idx = np.linspace(0, len(frames) - 1, src.max_frames).round().astype(int)
                    ds = replace(ds, images=tuple(frames[i] for i in sorted(set(idx))))
                rng = np.random.default_rng([cfg.data.seed, si])
                _fill_depth(w, cfg, ds, si, f"{Path(str(ds.root)).name}", src.covisibility, src.max_pairs, rng,
                            progress)
            elif isinstance(src, HomographySource):
                _fill_homography(w, cfg, src, si, progress)
            elif isinstance(src, MultiviewSource):
                _fill_multiview(w, cfg, src, si, progress, device)
            else:  # pragma: no cover - config validation prevents this
                raise InputError(f"unknown source {src!r}")
        if w.n_pairs == 0:
            raise DatasetError("the training sources produced no pairs (check covisibility ranges and paths)")
        seconds = time.perf_counter() - t0
        h5.attrs.update({"format": FORMAT, "version": VERSION, "key": key, "identity": json.dumps(identity),
                         "config": json.dumps(cfg.to_dict(), default=str), "texture_dim": w.dims[0],
                         "semantic_dim": w.dims[1], "top_k": cfg.data.top_k, "n_pairs": w.n_pairs,
                         "n_images": w.n_images, "build_seconds": seconds,
                         "seconds_per_pair": seconds / w.n_pairs})
    os.replace(partial, path)
    log.info("pair cache %s: %d pairs, %d images in %.0f s (%.2f s/pair)", path, w.n_pairs, w.n_images,
             seconds, seconds / w.n_pairs)
    info = read_cache_info(path)
    return replace(info, build_seconds=seconds)


def read_cache_info(path: str | Path) -> CacheInfo:
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as h5:
            a = dict(h5.attrs)
    except OSError as err:
        raise DatasetError(f"{path} is not a readable training pair cache ({err}); delete it to rebuild") from err
    if a.get("format") != FORMAT or int(a.get("version", -1)) != VERSION:
        raise DatasetError(f"{path} is not a semcond training pair cache of version {VERSION}; delete it to rebuild")
    return CacheInfo(path, str(a["key"]), int(a["n_pairs"]), int(a["n_images"]), int(a["texture_dim"]),
                     int(a["semantic_dim"]), int(a["top_k"]), json.loads(a["identity"]), 0.0, float(a["seconds_per_pair"]))


# ---------------------------------------------------------------------------------------- splits


def pair_table(path: str | Path) -> list[dict]:
    """Per pair: key, group, source, kind, n_matches (in cache order)."""
    import h5py

    with h5py.File(path, "r") as h5:
        return [{"key": k, "group": str(g.attrs["group"]), "source": int(g.attrs["source"]),
                 "kind": str(g.attrs["kind"]), "n_matches": int(g.attrs["n_matches"])}
                for k, g in ((k, h5["pairs"][k]) for k in sorted(h5["pairs"]))]


def split_pairs(table: Sequence[dict], splits: Sequence[str], val_fraction: float,
                seed: int = 0) -> tuple[list[int], list[int]]:
    """Train / val pair indices. ``splits[source]`` is train, val or auto; for auto sources
    ``val_fraction`` of their groups (scenes / photos) go to val — or of their pairs when the source has a
    single group. Pairs without any GT match are dropped from training."""
    train, val = [], []
    by_source: dict[int, list[int]] = {}
    for i, row in enumerate(table):
        by_source.setdefault(row["source"], []).append(i)
    for s, idx in sorted(by_source.items()):
        mode = splits[s] if s < len(splits) else "train"
        if mode == "train" or (mode == "auto" and val_fraction <= 0):
            train += idx
        elif mode == "val":
            val += idx
        else:
            groups = sorted({table[i]["group"] for i in idx})
            rng = np.random.default_rng([seed, s])
            if len(groups) >= 2:
                n_val = min(len(groups) - 1, max(1, round(val_fraction * len(groups))))
                val_groups = {groups[k] for k in rng.permutation(len(groups))[:n_val]}
                for i in idx:
                    (val if table[i]["group"] in val_groups else train).append(i)
            else:
                n_val = min(len(idx) - 1, max(1, round(val_fraction * len(idx)))) if len(idx) >= 2 else 0
                chosen = set(rng.permutation(len(idx))[:n_val].tolist())
                for k, i in enumerate(idx):
                    (val if k in chosen else train).append(i)
    train = [i for i in train if table[i]["n_matches"] > 0]
    return sorted(train), sorted(val)


# ---------------------------------------------------------------------------------------- dataset


class PairDataset(torch.utils.data.Dataset):
    """Pairs of a cache as fixed-size, padded tensors.

    Each item: ``desc_t0/1`` (N, Dt) f32, ``desc_s0/1`` (N, Ds) f32, ``kpts0/1`` (N, 2), ``mask0/1`` (N,)
    bool (True = real keypoint), ``matches0/1`` (N,) int64 (index into the other image, −1 sure unmatched,
    −2 ignored/padding), ``size0/1`` (2,) = (W, H); with ``return_matrix`` also ``gt_matrix`` (N, N) bool.
    ``N = num_keypoints``: the best-scored keypoints are kept (the cache stores them sorted by score); a GT
    partner dropped by that cut turns its match into −1.
    """

    def __init__(self, path: str | Path, indices: Sequence[int] | None = None, num_keypoints: int | None = None,
                 return_matrix: bool = False) -> None:
        self.path = Path(path)
        info = read_cache_info(self.path)
        self.info = info
        self.table = pair_table(self.path)
        self.indices = list(range(len(self.table))) if indices is None else list(indices)
        self.num_keypoints = int(num_keypoints or info.top_k)
        self.return_matrix = return_matrix
        self._h5 = None

    def __len__(self) -> int:
        return len(self.indices)

    def _file(self):
        if self._h5 is None:
            import h5py

            self._h5 = h5py.File(self.path, "r")
        return self._h5

    def __getstate__(self) -> dict:  # DataLoader workers reopen the file
        state = dict(self.__dict__)
        state["_h5"] = None
        return state

    def _image(self, key: str) -> dict[str, torch.Tensor]:
        g = self._file()["images"][key]
        n = self.num_keypoints
        kp = g["keypoints"][:n]
        m = len(kp)
        out = {"kpts": torch.zeros(n, 2), "desc_t": torch.zeros(n, g["desc_t"].shape[1]),
               "desc_s": torch.zeros(n, g["desc_s"].shape[1]), "mask": torch.zeros(n, dtype=torch.bool)}
        out["kpts"][:m] = torch.from_numpy(kp)
        out["desc_t"][:m] = torch.from_numpy(g["desc_t"][:n].astype(np.float32))
        out["desc_s"][:m] = torch.from_numpy(g["desc_s"][:n].astype(np.float32))
        out["mask"][:m] = True
        out["size"] = torch.tensor([int(g.attrs["width"]), int(g.attrs["height"])])
        out["count"] = m
        return out

    def _assign(self, raw: np.ndarray, m: int, m_other: int) -> torch.Tensor:
        n = self.num_keypoints
        a = np.full(n, gt.IGNORE, dtype=np.int64)
        a[:m] = raw[:m]
        a[:m][a[:m] >= m_other] = gt.UNMATCHED
        return torch.from_numpy(a)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        row = self.table[self.indices[item]]
        g = self._file()["pairs"][row["key"]]
        im0, im1 = self._image(str(g.attrs["image0"])), self._image(str(g.attrs["image1"]))
        out: dict[str, torch.Tensor] = {}
        for s, im in (("0", im0), ("1", im1)):
            for k in ("kpts", "desc_t", "desc_s", "mask", "size"):
                out[k + s] = im[k]
        out["matches0"] = self._assign(g["matches0"][:], im0["count"], im1["count"])
        out["matches1"] = self._assign(g["matches1"][:], im1["count"], im0["count"])
        if self.return_matrix:
            M = torch.zeros(self.num_keypoints, self.num_keypoints, dtype=torch.bool)
            i = torch.nonzero(out["matches0"] >= 0).flatten()
            M[i, out["matches0"][i]] = True
            out["gt_matrix"] = M
        return out

    def geometry(self, item: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(K0, K1, T_0to1) of pair ``item`` when it has cameras (multiview pairs), else ``None``."""
        a = self._file()["pairs"][self.table[self.indices[item]]["key"]].attrs
        if "T_0to1" not in a:
            return None
        return np.asarray(a["K0"]), np.asarray(a["K1"]), np.asarray(a["T_0to1"])

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None


def batches(n: int, batch_size: int, seed: int, start_step: int = 0) -> Iterator[list[int]]:
    """Endless stream of batches of indices in ``range(n)``: epoch ``e`` is a permutation seeded by
    ``(seed, e)``, so the batch of a step depends only on (seed, step) — resuming reproduces the order."""
    pos = start_step * batch_size
    perms: dict[int, np.ndarray] = {}
    while True:
        out = []
        for _ in range(batch_size):
            e, k = divmod(pos, n)
            if e not in perms:
                perms.clear()
                perms[e] = np.random.default_rng([seed, e]).permutation(n)
            out.append(int(perms[e][k]))
            pos += 1
        yield out


def collate(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}
