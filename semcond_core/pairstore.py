"""``pairs.h5``: the resumable cache of pair matching + two-view verification.

One group per stored chunk of pairs (``chunks/<n>``, written by one :meth:`PairStore.put_many` and
flushed), so that the driver's cost per pair stays far below a worker's: ``name0``/``name1`` (the
pairs' image names), ``counts`` (matches per pair) and the concatenated ``idx0``/``idx1`` (int64) and
``scores`` (float32); for the verified pairs (``geom_pair``: their positions in the chunk) the two-view
geometry: ``geom_config``, ``geom_tri_angle``, ``geom_E``/``geom_F``/``geom_H`` (NaN where unset),
``geom_pose`` (quaternion xyzw + translation of ``cam2_from_cam1``, NaN where unset), ``geom_counts``
and the concatenated ``geom_inliers`` (uint32). The attribute ``complete`` is set last; the file
attribute ``context_sha`` fingerprints what the results depend on (method identity, verification
thresholds, the images' cameras and poses): a file written under another context is emptied.
"""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .errors import MapError
from .types import Matches

log = logging.getLogger(__name__)

PAIRS_FILE = "pairs.h5"
PAIRS_FORMAT = "semcond-pairs"
PAIRS_VERSION = 2


def context_sha(parts: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _nan(shape: tuple[int, ...]) -> np.ndarray:
    return np.full(shape, np.nan)


def geometry_to_row(tvg) -> dict[str, np.ndarray]:
    """A ``pycolmap.TwoViewGeometry`` as fixed-size arrays (NaN for unset matrices / pose)."""
    row = {"config": np.int64(int(tvg.config)), "tri_angle": np.float64(tvg.tri_angle)}
    for name in ("E", "F", "H"):
        v = getattr(tvg, name)
        row[name] = _nan((3, 3)) if v is None else np.asarray(v, np.float64)
    rel = tvg.cam2_from_cam1
    row["pose"] = _nan((7,)) if rel is None else np.r_[np.asarray(rel.rotation.quat, np.float64),
                                                        np.asarray(rel.translation, np.float64)]
    row["inliers"] = np.asarray(tvg.inlier_matches, np.uint32).reshape(-1, 2)
    return row


def geometry_from_row(row: Mapping[str, np.ndarray]):
    import pycolmap

    kw: dict[str, Any] = {"config": pycolmap.TwoViewGeometryConfiguration(int(row["config"])),
                          "inlier_matches": np.ascontiguousarray(row["inliers"], np.uint32).reshape(-1, 2)}
    for name in ("E", "F", "H"):
        if np.isfinite(row[name]).all():
            kw[name] = np.asarray(row[name], np.float64)
    if np.isfinite(row["pose"]).all():
        kw["cam2_from_cam1"] = pycolmap.Rigid3d(pycolmap.Rotation3d(row["pose"][:4]), row["pose"][4:])
    tvg = pycolmap.TwoViewGeometry(**kw)
    tvg.tri_angle = float(row["tri_angle"])
    return tvg


def _offsets(counts: np.ndarray) -> np.ndarray:
    return np.r_[0, np.cumsum(counts)].astype(np.int64)


class PairStore:
    def __init__(self, path: str | Path, context: str) -> None:
        import h5py

        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "a")
        except OSError as err:
            raise MapError(f"{self.path} is not a readable HDF5 file ({err}); delete it to redo the matching") from None
        attrs = self._f.attrs
        if len(self._f.keys()) and (attrs.get("format") != PAIRS_FORMAT or attrs.get("version") != PAIRS_VERSION
                                    or attrs.get("context_sha") != context):
            log.info("%s was written for other features/settings: matching all pairs again", self.path)
            for k in list(self._f.keys()):
                del self._f[k]
        attrs["format"], attrs["version"], attrs["context_sha"] = PAIRS_FORMAT, PAIRS_VERSION, context
        self._chunks = self._f.require_group("chunks")
        self._index: dict[tuple[str, str], tuple[str, int]] = {}
        for key, g in self._chunks.items():
            if g.attrs.get("complete", False):
                for pos, (a, b) in enumerate(zip(g["name0"].asstr()[()], g["name1"].asstr()[()])):
                    self._index[(a, b)] = (key, pos)
        self._loaded: tuple[str, dict[str, np.ndarray]] | None = None

    def __contains__(self, names: tuple[str, str]) -> bool:
        return tuple(names) in self._index

    def __len__(self) -> int:
        return len(self._index)

    def put_many(self, items: Iterable[tuple[str, str, Matches, object | None]]) -> None:
        """Store (name0, name1, matches, geometry or None) records as one chunk, then flush."""
        import h5py

        items = list(items)
        if not items:
            return
        key = f"{len(self._chunks):08d}"
        while key in self._chunks:
            key = f"{int(key) + 1:08d}"
        g = self._chunks.create_group(key)
        text = h5py.string_dtype()
        g.create_dataset("name0", data=np.array([it[0] for it in items], dtype=object), dtype=text)
        g.create_dataset("name1", data=np.array([it[1] for it in items], dtype=object), dtype=text)
        g.create_dataset("counts", data=np.array([len(it[2]) for it in items], np.int64))
        g.create_dataset("idx0", data=np.concatenate([np.asarray(it[2].idx0, np.int64) for it in items]))
        g.create_dataset("idx1", data=np.concatenate([np.asarray(it[2].idx1, np.int64) for it in items]))
        g.create_dataset("scores", data=np.concatenate([np.asarray(it[2].scores, np.float32) for it in items]))
        verified = [(pos, geometry_to_row(it[3])) for pos, it in enumerate(items) if it[3] is not None]
        g.create_dataset("geom_pair", data=np.array([p for p, _ in verified], np.int64))
        for name, dtype, shape in (("config", np.int64, ()), ("tri_angle", np.float64, ()), ("E", np.float64, (3, 3)),
                                   ("F", np.float64, (3, 3)), ("H", np.float64, (3, 3)), ("pose", np.float64, (7,))):
            data = np.array([r[name] for _, r in verified], dtype).reshape((len(verified), *shape))
            g.create_dataset(f"geom_{name}", data=data)
        g.create_dataset("geom_counts", data=np.array([len(r["inliers"]) for _, r in verified], np.int64))
        g.create_dataset("geom_inliers", data=np.concatenate([r["inliers"] for _, r in verified] or
                                                             [np.zeros((0, 2), np.uint32)]).astype(np.uint32))
        g.attrs["complete"] = True
        self._f.flush()
        for pos, it in enumerate(items):
            self._index[(it[0], it[1])] = (key, pos)

    def _chunk(self, key: str) -> dict[str, np.ndarray]:
        if self._loaded is None or self._loaded[0] != key:
            g = self._chunks[key]
            self._loaded = (key, {k: g[k][()] for k in g.keys() if k not in ("name0", "name1")})
        return self._loaded[1]

    def get(self, name0: str, name1: str) -> tuple[Matches, object | None]:
        """Matches and two-view geometry (None: not verified) of one pair; reading the pairs in the order
        they were stored reads each chunk once."""
        where = self._index.get((name0, name1))
        if where is None:
            raise MapError(f"{self.path} has no matches for the pair {name0!r}, {name1!r}")
        try:
            c = self._chunk(where[0])
            pos = where[1]
            o = _offsets(c["counts"])
            m = Matches(c["idx0"][o[pos]:o[pos + 1]], c["idx1"][o[pos]:o[pos + 1]], c["scores"][o[pos]:o[pos + 1]])
            hit = np.flatnonzero(c["geom_pair"] == pos)
            if not len(hit):
                return m, None
            k = int(hit[0])
            go = _offsets(c["geom_counts"])
            row = {name: c[f"geom_{name}"][k] for name in ("config", "tri_angle", "E", "F", "H", "pose")}
            row["inliers"] = c["geom_inliers"][go[k]:go[k + 1]]
            return m, geometry_from_row(row)
        except (KeyError, OSError, ValueError) as err:
            raise MapError(f"{self.path}: pair {name0!r}, {name1!r} is unreadable ({err}); delete the file") from None

    def close(self) -> None:
        if self._f:
            self._f.close()
            self._f = None

    def __enter__(self) -> "PairStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
