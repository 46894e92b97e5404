"""The map bundle on disk: write, load and validate.

A map bundle is a directory::

    map.yaml       format "semcond-map", version, method identity (+ its sha), build settings,
                   cameras, counts (images, points, mean track length, mean reprojection error)
    sfm/           COLMAP sparse model (binary): cameras, posed images (cam_from_world), 3D points
    database.db    the COLMAP database the model was triangulated / reconstructed from
    features.h5    per image: keypoints, scores, desc_texture, desc_semantic, point3D_ids, image_size,
                   global_descriptor (see :class:`FeatureStore`)

``map.yaml`` is written last, so a directory without it is an unfinished build. Loading checks the
format version, the files, the HDF5 contents against the COLMAP model and, when asked, that the map
was built with the same features as the method that will use it (:meth:`MapBundle.check_identity`).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import urllib.parse
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Mapping

import numpy as np

from .colmap_glue import (camera_to_pycolmap, image_pose, pose_from_rigid3d,  # noqa: F401 (re-exported)
                          pose_to_rigid3d, quiet_colmap)
from .colmap_glue import camera_from_pycolmap as _camera_from_pycolmap
from .errors import MapError
from .map_integrity import check_settings, file_records, read_text_utf8, verify_files  # noqa: F401 (file_records re-exported)
from .types import Camera, Features, Pose

if TYPE_CHECKING:
    from .map_consistency import ConsistencyConfig, MapConsistency

log = logging.getLogger(__name__)

FORMAT = "semcond-map"
VERSION = 1
FEATURES_FORMAT = "semcond-features"
FEATURES_VERSION = 1
MAP_YAML = "map.yaml"
SFM_DIR = "sfm"
DATABASE = "database.db"
FEATURES = "features.h5"
REQUIRED = (MAP_YAML, SFM_DIR, DATABASE, FEATURES)


# --------------------------------------------------------------------------------------- identity

def identity_sha(identity: Mapping[str, Any]) -> str:
    """Short SHA-256 of a method identity (canonical JSON: sorted keys)."""
    blob = json.dumps(identity, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def identity_diff(a: Mapping[str, Any], b: Mapping[str, Any], ignore: tuple[str, ...] = ()) -> dict[str, tuple]:
    """Dotted keys (``extractor.weights_sha256``) whose values differ → (value in a, value in b).

    A key missing on one side counts (its value shows as ``None``). Keys whose last component is in
    ``ignore`` are not compared.
    """
    fa, fb = _flatten(a), _flatten(b)
    out = {}
    for k in sorted(set(fa) | set(fb)):
        if k.rsplit(".", 1)[-1] in ignore:
            continue
        va, vb = fa.get(k), fb.get(k)
        if json.dumps(va, sort_keys=True, default=str) != json.dumps(vb, sort_keys=True, default=str):
            out[k] = (va, vb)
    return out


@dataclass(frozen=True)
class MethodSettings:
    """How the map's method was built: enough to build the same one again for localization."""

    name: str = "conditioned"
    max_keypoints: int = 2048
    semantic: str = "efficientnet_lite0"
    semantic_weights: str | None = None
    checkpoint: str | None = None
    reasoning: bool | None = None            # None: best available (conditioned.resolve_reasoning)
    min_score: float | str | None = "auto"   # conditioned matching threshold on C_f (methods.resolve_min_score)

    def to_dict(self) -> dict:
        return asdict(self)

    def missing_files(self) -> list[tuple[str, str]]:
        """``(flag, path)`` of the weight files these settings name (``--checkpoint``, ``--semantic-weights``; a
        URL aside) that do not exist here: a map moved to another machine, or its checkpoint moved."""
        named = (("--checkpoint", self.checkpoint), ("--semantic-weights", self.semantic_weights))
        return [(flag, str(p)) for flag, p in named if p and "://" not in str(p) and not Path(p).expanduser().is_file()]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MethodSettings":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)

    def build(self, device: str = "auto", precision: str = "fp32", max_keypoints: int | None = None):
        """The :class:`~semcond_core.methods.Method` these settings describe."""
        from .methods import build_method

        return build_method(self.name, max_keypoints=int(max_keypoints or self.max_keypoints),
                            semantic=self.semantic, semantic_weights=self.semantic_weights,
                            checkpoint=self.checkpoint, reasoning=self.reasoning, min_score=self.min_score,
                            device=device, precision=precision)


# --------------------------------------------------------------------------------------- pycolmap glue

def camera_from_pycolmap(cam) -> Camera:
    """pycolmap.Camera → :class:`Camera`; an unsupported model is a :class:`MapError`."""
    try:
        return _camera_from_pycolmap(cam)
    except ValueError as err:
        raise MapError(f"COLMAP camera {cam.camera_id}: {err}") from None


# --------------------------------------------------------------------------------------- features.h5

def _key(name: str) -> str:
    return urllib.parse.quote(name, safe="")


def _h5py():
    import h5py

    return h5py


def as_rows(a, dtype, n: int) -> np.ndarray:
    """``a`` as an (n, D) array of ``dtype`` (also for n = 0, where ``reshape(0, -1)`` fails)."""
    a = np.asarray(a, dtype)
    return a.reshape(n, -1) if n else a.reshape(0, a.shape[-1] if a.ndim > 1 else 0)


def discard_unreadable_cache(path: Path) -> bool:
    """Remove ``path`` (a build's HDF5 cache: ``features.h5``, ``pairs.h5``) when HDF5 cannot open it; True if it did.

    A build killed before the cache's first flush (during the first image's extraction or the first chunk of
    pairs) leaves a file with a header and nothing else: it holds nothing to resume from, and every rerun failed on
    it, told to rebuild the map, which is what it was doing (any other unreadable cache is removed too: it holds
    nothing to resume from either). A file another process holds open (a second build into the same ``--out``) is
    refused instead, never removed — while HDF5 file locking is on: ``HDF5_USE_FILE_LOCKING=FALSE`` (common on NFS)
    turns it off, and such a file is then removed like any unreadable one."""
    if not path.is_file():
        return False
    try:
        _h5py().File(path, "r").close()
    except BlockingIOError:
        raise MapError(f"{path} is open in another process (another `semcond map build` into the same --out?); "
                       "wait for it or choose another --out") from None
    except OSError as err:
        log.warning("%s is unreadable (%s), what an interrupted build leaves: removed, computing it again", path,
                    " ".join(str(err).split()))
        path.unlink()
        return True
    return False


class FeatureStore:
    """``features.h5``: one group ``images/<quoted name>`` per image.

    Datasets per group: ``keypoints`` (N, 2) float32 (OpenCV pixels), ``scores`` (N,) float32,
    ``desc_texture`` (N, Dt) float16, ``desc_semantic`` (N, Ds) float16, ``point3D_ids`` (N,) int64
    (−1 = no 3D point), ``global_descriptor`` (G,) float32 (may be absent); attributes ``name``,
    ``image_size`` (w, h) and ``complete`` (set last, so a group interrupted mid-write is ignored).
    File attributes: ``format``, ``version``, ``identity`` (JSON) and ``identity_sha``.
    Every :meth:`put` / :meth:`put_many` flushes, which is what makes an interrupted build resumable.
    """

    def __init__(self, path: str | Path, mode: str = "r") -> None:
        self.path = Path(path)
        h5py = _h5py()
        try:
            self._f = h5py.File(self.path, mode)
        except FileNotFoundError:
            raise MapError(f"{self.path} is missing") from None
        except OSError as err:
            raise MapError(f"{self.path} is not a readable HDF5 file ({err}); it is truncated or corrupt — "
                           "rebuild the map with `semcond map build`") from None
        if mode != "r" and "format" not in self._f.attrs:
            self._f.attrs["format"] = FEATURES_FORMAT
            self._f.attrs["version"] = FEATURES_VERSION
        self._check_header()
        self._images = self._f.require_group("images") if mode != "r" else self._f.get("images")
        if self._images is None:
            raise MapError(f"{self.path} has no 'images' group: not a semcond features file")

    def _check_header(self) -> None:
        fmt = self._f.attrs.get("format")
        ver = self._f.attrs.get("version")
        if fmt != FEATURES_FORMAT:
            raise MapError(f"{self.path} is not a semcond features file (format {fmt!r})")
        if int(ver) != FEATURES_VERSION:
            raise MapError(f"{self.path} has features format version {ver}, this semcond reads "
                           f"version {FEATURES_VERSION}; rebuild the map")

    # -- identity
    @property
    def identity(self) -> dict | None:
        raw = self._f.attrs.get("identity")
        return json.loads(raw) if raw is not None else None

    def set_identity(self, identity: Mapping[str, Any]) -> None:
        self._f.attrs["identity"] = json.dumps(identity, sort_keys=True, default=str)
        self._f.attrs["identity_sha"] = identity_sha(identity)

    # -- contents
    def __contains__(self, name: str) -> bool:
        g = self._images.get(_key(name))
        return g is not None and bool(g.attrs.get("complete", False))

    def names(self) -> list[str]:
        return [str(g.attrs["name"]) for g in self._images.values() if g.attrs.get("complete", False)]

    def __len__(self) -> int:
        return len(self.names())

    def _group(self, name: str):
        g = self._images.get(_key(name))
        if g is None or not g.attrs.get("complete", False):
            raise MapError(f"{self.path} has no (complete) features for image {name!r}; rebuild the map")
        return g

    def put(self, name: str, features: Features) -> None:
        """Store one image's features (replacing any) and flush to disk."""
        self.put_many([(name, features)])

    def put_many(self, items: Iterable[tuple[str, Features]]) -> None:
        """Store several images' features (replacing any), then flush once: the same groups as one
        :meth:`put` per image at a fraction of the driver's time (through :mod:`semcond_core.h5write`;
        descriptors already in float16 are not converted)."""
        from .h5write import write_attrs, write_datasets

        wrote = False
        for name, features in items:
            key = _key(name)
            if key in self._images:
                del self._images[key]
            g = self._images.create_group(key)
            n = len(features)
            data = {"keypoints": np.asarray(features.keypoints, np.float32).reshape(n, 2),
                    "scores": np.asarray(features.scores, np.float32).reshape(n),
                    "desc_texture": as_rows(features.desc_texture, np.float16, n),
                    "desc_semantic": as_rows(features.desc_semantic, np.float16, n),
                    "point3D_ids": np.full(n, -1, np.int64)}
            if features.global_descriptor is not None:
                data["global_descriptor"] = np.asarray(features.global_descriptor, np.float32).ravel()
            write_datasets(g, data)
            write_attrs(g, {"name": name, "image_size": np.asarray(features.image_size, np.int64), "complete": True})
            wrote = True
        if wrote:
            self._f.flush()

    def get(self, name: str) -> Features:
        """Features of one image, descriptors as float32."""
        g = self._group(name)
        try:
            kp = g["keypoints"][()]
            n = len(kp)
            glob = g["global_descriptor"][()] if "global_descriptor" in g else None
            return Features(
                keypoints=kp.astype(np.float32).reshape(n, 2),
                scores=g["scores"][()].astype(np.float32),
                desc_texture=g["desc_texture"][()].astype(np.float32).reshape(n, -1),
                desc_semantic=g["desc_semantic"][()].astype(np.float32).reshape(n, -1),
                image_size=tuple(int(v) for v in g.attrs["image_size"]),
                global_descriptor=None if glob is None else glob.astype(np.float32),
            )
        except (KeyError, OSError, ValueError) as err:
            raise MapError(f"{self.path}: features of image {name!r} are unreadable or incomplete ({err}); "
                           "the file is truncated or corrupt — rebuild the map") from None

    def keypoints(self, name: str) -> np.ndarray:
        """(N, 2) float32 keypoints of one image (OpenCV pixels)."""
        try:
            return self._group(name)["keypoints"][()].astype(np.float32).reshape(-1, 2)
        except (KeyError, OSError) as err:
            raise MapError(f"{self.path}: keypoints of image {name!r} unreadable ({err})") from None

    def num_keypoints(self, name: str) -> int:
        return int(self._group(name)["keypoints"].shape[0])

    def point3D_ids(self, name: str) -> np.ndarray:
        try:
            return self._group(name)["point3D_ids"][()].astype(np.int64)
        except (KeyError, OSError) as err:
            raise MapError(f"{self.path}: point3D_ids of image {name!r} unreadable ({err})") from None

    def set_point3D_ids(self, name: str, ids: np.ndarray) -> None:
        g = self._group(name)
        ids = np.asarray(ids, np.int64)
        if ids.shape != g["point3D_ids"].shape:
            raise ValueError(f"point3D_ids for {name!r}: got shape {ids.shape}, expected {g['point3D_ids'].shape}")
        g["point3D_ids"][...] = ids

    def global_descriptor(self, name: str) -> np.ndarray | None:
        g = self._group(name)
        return g["global_descriptor"][()].astype(np.float32) if "global_descriptor" in g else None

    def set_global_descriptor(self, name: str, desc: np.ndarray) -> None:
        g = self._group(name)
        if "global_descriptor" in g:
            del g["global_descriptor"]
        g.create_dataset("global_descriptor", data=np.asarray(desc, np.float32).ravel())

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        try:
            self._f.close()
        except Exception:  # pragma: no cover - closing a broken file
            pass

    def __enter__(self) -> "FeatureStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------------------- map.yaml

def write_map_yaml(path: str | Path, meta: Mapping[str, Any]) -> None:
    """Write ``map.yaml`` atomically (temp file + rename)."""
    import yaml

    path = Path(path)
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(dict(meta), sort_keys=False))
    os.replace(tmp, path)


def check_map_dir(path: Path) -> None:
    """Raise :class:`MapError` unless ``path`` is an existing directory (with the right message for a file)."""
    if path.is_file():
        hint = f"; pass its directory {path.parent}" if path.name == MAP_YAML else ""
        raise MapError(f"map {path} is a file, not a map directory (a map is the directory `semcond map "
                       f"build --out` wrote, holding {MAP_YAML}){hint}")
    if not path.is_dir():
        raise MapError(f"map directory {path} does not exist (build one with `semcond map build`)")


def read_map_yaml(map_dir: Path) -> dict:
    import yaml

    p = map_dir / MAP_YAML
    if p.is_dir():
        raise MapError(f"{p} is a directory, not a map file; the map is damaged — rebuild it")
    if not p.is_file():
        hint = (" (the build was interrupted: rerun `semcond map build` with the same --out to resume)"
                if (map_dir / FEATURES).exists() else "")
        raise MapError(f"{map_dir} is not a semcond map: {MAP_YAML} is missing{hint}")
    try:
        meta = yaml.safe_load(read_text_utf8(p))
    except yaml.YAMLError as err:
        raise MapError(f"{p} is not valid YAML: {err}") from None
    if not isinstance(meta, dict):
        raise MapError(f"{p} does not hold a mapping; not a semcond map file")
    if meta.get("format") != FORMAT:
        raise MapError(f"{p}: format is {meta.get('format')!r}, expected {FORMAT!r}; not a semcond map")
    if meta.get("version") != VERSION:
        raise MapError(f"{p}: map format version {meta.get('version')!r} is not supported by this semcond "
                       f"(reads version {VERSION}); rebuild the map with `semcond map build`")
    for key in ("identity", "identity_sha", "settings"):
        if key not in meta:
            raise MapError(f"{p} lacks the {key!r} entry; the file is damaged — rebuild the map")
    check_settings(meta["settings"], p)
    if identity_sha(meta["identity"]) != meta["identity_sha"]:
        raise MapError(f"{p}: identity_sha does not match the identity it describes; the file was edited "
                       "or damaged — rebuild the map")
    return meta


# --------------------------------------------------------------------------------------- the bundle

class MapBundle:
    """A loaded map: names, cameras, poses, per-image features and 3D points, covisibility, retrieval.

    Image ``i`` (0-based, in COLMAP image-id order) is ``names[i]``. Features are read from
    ``features.h5`` lazily and kept in a small LRU cache (``cache_size`` images), or all at once with
    ``in_memory=True``. Use :meth:`load`; the constructor is internal.
    """

    def __init__(self, path: Path, meta: dict, reconstruction, store: FeatureStore,
                 cache_size: int = 64) -> None:
        self.path = Path(path)
        self.meta = meta
        self.reconstruction = reconstruction
        self._store = store
        self._cache: OrderedDict[int, Features] = OrderedDict()
        self._cache_size = max(1, int(cache_size))
        rec = reconstruction
        images = sorted(((iid, im) for iid, im in rec.images.items() if im.has_pose), key=lambda x: x[0])
        self.names: tuple[str, ...] = tuple(im.name for _, im in images)
        self.image_ids: tuple[int, ...] = tuple(int(iid) for iid, _ in images)
        self._index = {n: i for i, n in enumerate(self.names)}
        cams = {cid: camera_from_pycolmap(c) for cid, c in rec.cameras.items()}
        self.cameras: tuple[Camera, ...] = tuple(cams[im.camera_id] for _, im in images)
        self.poses: tuple[Pose, ...] = tuple(image_pose(im) for _, im in images)
        # 3D points: sorted ids + xyz for vectorised lookup
        pids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
        self._point_ids = pids
        self._point_xyz = (np.array([rec.points3D[int(p)].xyz for p in pids], dtype=np.float64).reshape(-1, 3))
        self._covis: list[list[tuple[int, int]]] | None = None
        self._parallax: np.ndarray | None = None    # per 3D point (``_point_ids`` order), degrees
        self._consistency: dict[ConsistencyConfig, MapConsistency] = {}
        self._global: np.ndarray | None = None

    # ---- loading
    @classmethod
    def load(cls, path: str | Path, expected_identity: Mapping[str, Any] | None = None,
             in_memory: bool = False, cache_size: int = 64,
             ignore_identity_keys: tuple[str, ...] = ()) -> "MapBundle":
        """Open and validate a map directory. Raises :class:`MapError` naming what is wrong.

        With ``expected_identity`` (a method's :meth:`identity`), a map built with other features is
        refused (``ignore_identity_keys`` are not compared)."""
        path = Path(path).expanduser()
        check_map_dir(path)
        meta = read_map_yaml(path)
        for req in REQUIRED:
            if not (path / req).exists():
                raise MapError(f"map {path} is incomplete: {req} is missing; rebuild it with `semcond map build`")
        if expected_identity is not None:
            check_identity(meta["identity"], expected_identity, path, ignore_identity_keys)
        verify_files(path, meta.get("files"), MAP_YAML)  # before any parser reads the files
        rec = _read_reconstruction(path / SFM_DIR)
        store = FeatureStore(path / FEATURES, "r")
        if store.identity is not None and identity_sha(store.identity) != meta["identity_sha"]:
            store.close()
            raise MapError(f"map {path}: {FEATURES} was extracted with other features than {MAP_YAML} says "
                           f"({identity_sha(store.identity)} vs {meta['identity_sha']}); rebuild the map")
        bundle = cls(path, meta, rec, store, cache_size=cache_size)
        bundle._validate()
        if in_memory:
            bundle._cache_size = max(len(bundle.names), 1)
            for i in range(len(bundle.names)):
                bundle.features(i)
        return bundle

    def _validate(self) -> None:
        if not self.names:
            raise MapError(f"map {self.path}: the COLMAP model in {SFM_DIR}/ has no posed images")
        counts = self.meta.get("counts", {})
        if "images" in counts and int(counts["images"]) != len(self.names):
            raise MapError(f"map {self.path}: {MAP_YAML} says {counts['images']} images, the model in "
                           f"{SFM_DIR}/ has {len(self.names)}; the files do not belong together — rebuild the map")
        rec = self.reconstruction
        listed = {int(c["id"]): c for c in self.meta.get("cameras", []) if isinstance(c, dict) and "id" in c}
        for cid, cam in rec.cameras.items():
            got = camera_from_pycolmap(cam)
            want = listed.get(int(cid))
            if want is None:
                raise MapError(f"map {self.path}: camera {cid} of {SFM_DIR}/ is not listed in {MAP_YAML}; "
                               "the files do not belong together — rebuild the map")
            try:
                want_cam = Camera.from_dict(want)
            except (KeyError, TypeError, ValueError) as err:
                raise MapError(f"{self.path / MAP_YAML}: camera {cid} entry is malformed ({err})") from None
            if (got.model, got.width, got.height) != (want_cam.model, want_cam.width, want_cam.height) or \
                    not np.allclose(got.params, want_cam.params, rtol=1e-6, atol=1e-6):
                raise MapError(f"map {self.path}: camera {cid} in {SFM_DIR}/cameras.bin ({got.model} "
                               f"{got.width}x{got.height} {list(got.params)}) differs from {MAP_YAML} "
                               f"({want_cam.model} {want_cam.width}x{want_cam.height}); the model is "
                               "truncated or corrupt — rebuild the map")
        for name, iid in zip(self.names, self.image_ids):
            if name not in self._store:
                raise MapError(f"map {self.path}: {FEATURES} has no features for image {name!r} "
                               "(truncated or from another build); rebuild the map")
            n_h5 = self._store.num_keypoints(name)
            n_rec = rec.images[iid].num_points2D()
            if n_h5 != n_rec:
                raise MapError(f"map {self.path}: image {name!r} has {n_h5} keypoints in {FEATURES} but "
                               f"{n_rec} in {SFM_DIR}/; the files do not belong together — rebuild the map")

    def close(self) -> None:
        self._store.close()

    def __enter__(self) -> "MapBundle":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- metadata
    @property
    def identity(self) -> dict:
        return dict(self.meta["identity"])

    @property
    def settings(self) -> MethodSettings:
        return MethodSettings.from_dict(self.meta["settings"])

    @property
    def counts(self) -> dict:
        return dict(self.meta.get("counts", {}))

    def check_identity(self, identity: Mapping[str, Any], ignore: tuple[str, ...] = ()) -> None:
        """Raise :class:`MapError` when ``identity`` (a method's) differs from the map's (keys named
        in ``ignore``, e.g. ``("max_keypoints",)`` for a query-side setting, are not compared)."""
        check_identity(self.meta["identity"], identity, self.path, ignore)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise MapError(f"map {self.path} has no image {name!r}") from None

    # ---- per image
    def features(self, i: int) -> Features:
        """Features of map image ``i`` (float32 descriptors)."""
        f = self._cache.get(i)
        if f is not None:
            self._cache.move_to_end(i)
            return f
        f = self._store.get(self.names[i])
        self._cache[i] = f
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return f

    def point3D_ids(self, i: int) -> np.ndarray:
        """(N,) int64 3D point id per keypoint of image ``i``, −1 where none."""
        return self._store.point3D_ids(self.names[i])

    def points_xyz(self, point_ids: np.ndarray) -> np.ndarray:
        """(M, 3) world coordinates of 3D point ids (NaN for −1 or unknown ids)."""
        pos, ok = self._point_rows(point_ids)
        out = np.full((len(ok), 3), np.nan)
        out[ok] = self._point_xyz[pos[ok]]
        return out

    def _point_rows(self, point_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row in ``_point_ids``, known) per 3D point id (row 0 where unknown)."""
        ids = np.asarray(point_ids, np.int64).ravel()
        if len(self._point_ids) == 0:
            return np.zeros(len(ids), np.int64), np.zeros(len(ids), bool)
        pos = np.clip(np.searchsorted(self._point_ids, ids), 0, len(self._point_ids) - 1)
        return pos, (ids >= 0) & (self._point_ids[pos] == ids)

    def parallax_deg(self, point_ids: np.ndarray) -> np.ndarray:
        """(M,) parallax in degrees of 3D point ids — the largest angle between the rays of the map images that
        observe the point (:mod:`semcond_core.parallax`; 0 for a point seen by fewer than two of the map's posed
        images, NaN for −1 or unknown ids). Computed for the whole map on first use."""
        if self._parallax is None:
            from .parallax import track_parallax

            self._parallax = track_parallax(self.reconstruction, self.image_ids, self._point_ids, self._point_xyz)
        pos, ok = self._point_rows(point_ids)
        out = np.full(len(ok), np.nan)
        out[ok] = self._parallax[pos[ok]]
        return out

    def consistency(self, config: ConsistencyConfig | None = None) -> MapConsistency:
        """How well the map's own images agree with its points (:func:`semcond_core.map_consistency.leave_one_out`,
        ``config``: a :class:`~semcond_core.map_consistency.ConsistencyConfig`), computed on first use per config."""
        from . import map_consistency as mc

        config = config or mc.ConsistencyConfig()
        if config not in self._consistency:
            try:
                self._consistency[config] = mc.leave_one_out(self.reconstruction, self.image_ids, self._point_ids,
                                                             self._point_xyz, config)
            except Exception as err:   # a floor the map cannot give is no reason to stop localizing against it
                log.warning("map %s: its own images could not be checked against its points (%s: %s); the published "
                            "covariances have no map floor", self.path, type(err).__name__, err)
                self._consistency[config] = mc.MapConsistency.none()
        return self._consistency[config]

    def points3D(self, i: int) -> np.ndarray:
        """(N, 3) world point per keypoint of image ``i`` (NaN rows where the keypoint has none)."""
        return self.points_xyz(self.point3D_ids(i))

    @property
    def num_points3D(self) -> int:
        return int(len(self._point_ids))

    @property
    def centers(self) -> np.ndarray:
        """(M, 3) camera centres in the map frame."""
        return np.array([p.center for p in self.poses]).reshape(-1, 3)

    @property
    def viewing_directions(self) -> np.ndarray:
        """(M, 3) optical axes (camera +z) in the map frame."""
        return np.array([p.R[2] for p in self.poses]).reshape(-1, 3)

    @property
    def global_descriptors(self) -> np.ndarray:
        """(M, G) float32 global descriptors, rows in ``names`` order."""
        if self._global is None:
            rows = [self._store.global_descriptor(n) for n in self.names]
            missing = [n for n, r in zip(self.names, rows) if r is None]
            if missing:
                raise MapError(f"map {self.path}: no global descriptor for {len(missing)} images "
                               f"(e.g. {missing[0]!r}); rebuild the map")
            dims = {len(r) for r in rows}
            if len(dims) != 1:
                raise MapError(f"map {self.path}: global descriptors have mixed sizes {sorted(dims)}")
            self._global = np.stack(rows).astype(np.float32)
        return self._global

    def covisibility(self, i: int) -> list[tuple[int, int]]:
        """Images sharing 3D points with image ``i``: (j, shared points), most shared first."""
        if self._covis is None:
            self._covis = _covisibility(self.reconstruction, self.image_ids)
        return self._covis[i]

    def iter_features(self) -> Iterator[tuple[str, Features]]:
        for i, n in enumerate(self.names):
            yield n, self.features(i)


def check_identity(map_identity: Mapping[str, Any], identity: Mapping[str, Any], where: Path | str,
                   ignore: tuple[str, ...] = ()) -> None:
    """Raise :class:`MapError` naming the differing keys when a method's identity is not the map's."""
    diff = identity_diff(map_identity, identity, ignore)
    if diff:
        details = "; ".join(f"{k}: map={va!r} vs method={vb!r}" for k, (va, vb) in diff.items())
        raise MapError(f"map {where} was built with other features than the requested method "
                       f"(map identity {identity_sha(map_identity)} vs method {identity_sha(identity)}; "
                       f"differing: {details}). Localize with the map's own settings, or rebuild the map "
                       "with this method")


def _read_reconstruction(sfm_dir: Path):
    import pycolmap

    if not sfm_dir.is_dir():
        raise MapError(f"{sfm_dir} is missing; rebuild the map")
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        if not (sfm_dir / f).is_file():
            raise MapError(f"COLMAP model {sfm_dir} is incomplete: {f} is missing; rebuild the map")
    try:
        return pycolmap.Reconstruction(str(sfm_dir))
    except Exception as err:  # pycolmap raises RuntimeError/ValueError with its own text
        raise MapError(f"cannot read the COLMAP model in {sfm_dir} ({err}); it is truncated or corrupt — "
                       "rebuild the map") from None


def _covisibility(rec, image_ids: tuple[int, ...]) -> list[list[tuple[int, int]]]:
    pos = {iid: i for i, iid in enumerate(image_ids)}
    counts: list[dict[int, int]] = [dict() for _ in image_ids]
    for _, p in rec.points3D.items():
        ims = sorted({pos[el.image_id] for el in p.track.elements if el.image_id in pos})
        for a_i, a in enumerate(ims):
            for b in ims[a_i + 1:]:
                counts[a][b] = counts[a].get(b, 0) + 1
                counts[b][a] = counts[b].get(a, 0) + 1
    return [sorted(c.items(), key=lambda kv: (-kv[1], kv[0])) for c in counts]
