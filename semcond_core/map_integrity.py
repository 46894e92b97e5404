"""Integrity of a map bundle's files, checked before any parser (pycolmap, HDF5, YAML) reads them.

``map.yaml`` records, for every data file of the bundle (``database.db``, ``features.h5``,
``sfm/*.bin``), its size and SHA-256 (:func:`file_records`). :func:`verify_files` compares them at
load time — cheapest first (existence, size, file magic, then the hash) — so a truncated copy, a
file of the right size filled with garbage, or random bytes in place of the SQLite database is
refused in milliseconds with one line naming the file, instead of reaching a parser that may
allocate gigabytes or take minutes on garbage (pycolmap does on a garbage ``points3D.bin``).

Maps written before content hashes existed (``files`` holds bare sizes, or nothing) are refused with
a rebuild message: their files cannot be verified, and an unverifiable map on a robot is exactly
the case this module exists for. ``semcond map build`` with the same ``--out`` rebuilds one cheaply
(the extracted features are reused from ``features.h5``).

:func:`read_text_utf8` reads ``map.yaml`` as bytes and decodes it strictly, so a stray Latin-1 byte
or binary garbage is a one-line :class:`~semcond_core.errors.MapError` naming the byte offset.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Mapping

from .errors import MapError

HASH_NAME = "sha256"
_CHUNK = 1 << 20

#: leading bytes of the files whose format has a signature (checked before the hash: clearer message)
MAGIC: dict[str, bytes] = {
    "database.db": b"SQLite format 3\x00",
    "features.h5": b"\x89HDF\r\n\x1a\n",
}
_FORMAT_NAMES = {"database.db": "an SQLite database", "features.h5": "an HDF5 file"}


def bundle_files(map_dir: Path) -> list[Path]:
    """The data files a bundle's ``map.yaml`` records (those that exist)."""
    map_dir = Path(map_dir)
    files = [map_dir / "database.db", map_dir / "features.h5"] + sorted((map_dir / "sfm").glob("*.bin"))
    return [f for f in files if f.is_file()]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def file_records(map_dir: Path) -> dict[str, dict[str, Any]]:
    """``{relative path: {"bytes": size, "sha256": hex}}`` for :func:`bundle_files` (what map.yaml stores)."""
    map_dir = Path(map_dir)
    return {f.relative_to(map_dir).as_posix(): {"bytes": int(f.stat().st_size), HASH_NAME: sha256_file(f)}
            for f in bundle_files(map_dir)}


def _rebuild_hint(map_dir: Path) -> str:
    return f"rebuild it with `semcond map build DATASET --out {map_dir}` (extracted features are reused)"


def verify_files(map_dir: Path, records: Any, yaml_name: str = "map.yaml") -> None:
    """Raise :class:`MapError` (one line, naming the file) unless every recorded file exists with the
    recorded size, magic bytes and SHA-256."""
    map_dir = Path(map_dir)
    if not isinstance(records, Mapping) or not records or \
            not all(isinstance(r, Mapping) and HASH_NAME in r for r in records.values()):
        raise MapError(f"map {map_dir} was built by an older semcond: {yaml_name} records no content hashes of "
                       f"its files, so they cannot be verified; {_rebuild_hint(map_dir)}")
    for rel, rec in records.items():
        f = map_dir / str(rel)
        if not f.is_file():
            raise MapError(f"map {map_dir} is incomplete: {rel} is missing; {_rebuild_hint(map_dir)}")
        try:
            want_size, want_hash = int(rec["bytes"]), str(rec[HASH_NAME])
        except (KeyError, TypeError, ValueError):
            raise MapError(f"{map_dir / yaml_name}: the record of {rel} is malformed ({rec!r}); the file was "
                           f"edited or damaged — {_rebuild_hint(map_dir)}") from None
        got = f.stat().st_size
        if got != want_size:
            raise MapError(f"map {map_dir}: {rel} has {got} bytes but {yaml_name} recorded {want_size}: the file "
                           "is truncated or was modified — copy the map again or rebuild it")
        magic = MAGIC.get(Path(str(rel)).name)
        if magic is not None:
            with open(f, "rb") as fh:
                head = fh.read(len(magic))
            if head != magic:
                raise MapError(f"map {map_dir}: {rel} is not {_FORMAT_NAMES[Path(str(rel)).name]} (its first "
                               f"bytes are {head[:8]!r}): the file is corrupt — copy the map again or rebuild it")
        if sha256_file(f) != want_hash:
            raise MapError(f"map {map_dir}: {rel} does not match the SHA-256 {yaml_name} recorded (same size, "
                           "different content): the file is corrupt or was modified — copy the map again or "
                           "rebuild it")


def read_text_utf8(path: Path) -> str:
    """The file's text, decoded as strict UTF-8; anything else is a one-line :class:`MapError`."""
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise MapError(f"{path} is not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start}, line {line}); "
                       "the file is corrupt or was edited with another encoding — restore it or rebuild the map") \
            from None


#: map.yaml ``settings`` entries and the types they must have (checked before anything is built from them)
SETTINGS_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,), "max_keypoints": (int,), "semantic": (str,), "semantic_weights": (str, type(None)),
    "checkpoint": (str, type(None)), "reasoning": (bool, type(None)), "min_score": (int, float, str, type(None)),
}


def check_settings(settings: Any, where: Path) -> None:
    """Raise :class:`MapError` when ``settings`` is not a mapping of the known entries with their types
    (an edited or damaged map.yaml would otherwise fail deep inside the method's construction)."""
    if not isinstance(settings, Mapping):
        raise MapError(f"{where}: 'settings' is not a mapping; the file is damaged — rebuild the map")
    for key, types in SETTINGS_TYPES.items():
        if key not in settings:
            continue
        value = settings[key]
        ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
        if not ok:
            names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise MapError(f"{where}: settings.{key} is {value!r}, expected {names}; the file was edited or damaged "
                           "— rebuild the map")
