"""``pairs.h5``: the resumable cache of pair matching + two-view verification.

One group per image pair (``pairs/<quoted name0>|<quoted name1>``) with ``idx0``/``idx1`` (int64),
``scores`` (float32) and, when the pair was verified, its two-view geometry (``config``, ``tri_angle``,
``E``/``F``/``H`` when set, ``cam2_from_cam1`` as quaternion xyzw + translation, ``inlier_matches``).
An attribute ``complete`` is set last; the file attribute ``context_sha`` fingerprints what the
results depend on (method identity, verification thresholds, the images' cameras and poses): a file
written under another context is emptied rather than reused. Every :meth:`put_many` flushes.
"""
from __future__ import annotations

import hashlib
import json
import logging
import urllib.parse
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .errors import MapError
from .types import Matches

log = logging.getLogger(__name__)

PAIRS_FILE = "pairs.h5"
PAIRS_FORMAT = "semcond-pairs"
PAIRS_VERSION = 1


def context_sha(parts: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _key(name0: str, name1: str) -> str:
    return urllib.parse.quote(name0, safe="") + "|" + urllib.parse.quote(name1, safe="")


def geometry_to_arrays(tvg) -> dict[str, np.ndarray]:
    """A ``pycolmap.TwoViewGeometry`` as plain arrays (see the module doc)."""
    out = {"config": np.int64(int(tvg.config)), "tri_angle": np.float64(tvg.tri_angle),
           "inlier_matches": np.asarray(tvg.inlier_matches, np.uint32).reshape(-1, 2)}
    for name in ("E", "F", "H"):
        v = getattr(tvg, name)
        if v is not None:
            out[name] = np.asarray(v, np.float64)
    rel = tvg.cam2_from_cam1
    if rel is not None:
        out["rotation_xyzw"] = np.asarray(rel.rotation.quat, np.float64)
        out["translation"] = np.asarray(rel.translation, np.float64)
    return out


def geometry_from_arrays(d: Mapping[str, np.ndarray]):
    import pycolmap

    kw: dict[str, Any] = {"config": pycolmap.TwoViewGeometryConfiguration(int(d["config"])),
                          "inlier_matches": np.ascontiguousarray(d["inlier_matches"], np.uint32).reshape(-1, 2)}
    for name in ("E", "F", "H"):
        if name in d:
            kw[name] = np.asarray(d[name], np.float64)
    if "rotation_xyzw" in d:
        kw["cam2_from_cam1"] = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(d["rotation_xyzw"], np.float64)),
                                                np.asarray(d["translation"], np.float64))
    tvg = pycolmap.TwoViewGeometry(**kw)
    tvg.tri_angle = float(d["tri_angle"])
    return tvg


class PairStore:
    def __init__(self, path: str | Path, context: str) -> None:
        import h5py

        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "a")
        except OSError as err:
            raise MapError(f"{self.path} is not a readable HDF5 file ({err}); delete it to redo the matching") from None
        if self._f.attrs.get("format") not in (None, PAIRS_FORMAT) or (
                "pairs" in self._f and self._f.attrs.get("context_sha") != context):
            log.info("%s was written for other features/settings: matching all pairs again", self.path)
            for k in list(self._f.keys()):
                del self._f[k]
        self._f.attrs["format"] = PAIRS_FORMAT
        self._f.attrs["version"] = PAIRS_VERSION
        self._f.attrs["context_sha"] = context
        self._pairs = self._f.require_group("pairs")

    def __contains__(self, names: tuple[str, str]) -> bool:
        g = self._pairs.get(_key(*names))
        return g is not None and bool(g.attrs.get("complete", False))

    def put_many(self, items: Iterable[tuple[str, str, Matches, object | None]]) -> None:
        """Store (name0, name1, matches, geometry or None) records, then flush once."""
        for name0, name1, m, geom in items:
            key = _key(name0, name1)
            if key in self._pairs:
                del self._pairs[key]
            g = self._pairs.create_group(key)
            g.create_dataset("idx0", data=np.asarray(m.idx0, np.int64))
            g.create_dataset("idx1", data=np.asarray(m.idx1, np.int64))
            g.create_dataset("scores", data=np.asarray(m.scores, np.float32))
            if geom is not None:
                gg = g.create_group("geometry")
                for k, v in geometry_to_arrays(geom).items():
                    gg.create_dataset(k, data=v)
            g.attrs["complete"] = True
        self._f.flush()

    def get(self, name0: str, name1: str) -> tuple[Matches, object | None]:
        g = self._pairs.get(_key(name0, name1))
        if g is None or not g.attrs.get("complete", False):
            raise MapError(f"{self.path} has no matches for the pair {name0!r}, {name1!r}")
        try:
            m = Matches(g["idx0"][()].astype(np.int64), g["idx1"][()].astype(np.int64),
                        g["scores"][()].astype(np.float32))
            geom = geometry_from_arrays({k: v[()] for k, v in g["geometry"].items()}) if "geometry" in g else None
        except (KeyError, OSError, ValueError) as err:
            raise MapError(f"{self.path}: pair {name0!r}, {name1!r} is unreadable ({err}); delete the file") from None
        return m, geom

    def close(self) -> None:
        if self._f:
            self._f.close()
            self._f = None

    def __enter__(self) -> "PairStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
