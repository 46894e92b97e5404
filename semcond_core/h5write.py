"""Writing many small HDF5 datasets fast: the map caches (``features.h5``, ``pairs.h5``) create a group of
a few small datasets per image / chunk, and h5py's high-level ``create_dataset`` spends most of its time
in Python argument handling (measured: ~1 ms of driver CPU per image of six datasets and three attributes).
:func:`write_datasets` / :func:`write_attrs` make the same objects (contiguous, uncompressed datasets without
time stamps, h5py's dtype mapping: a reader cannot tell them apart, ``test_feature_batches.py`` checks it)
through h5py's low-level API at a fraction of that (the HDF5 library's own object creation, ~0.35 ms per
image of six small datasets, is what is left: it is inherent to the one-group-per-image layout).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

_DCPL = None


def _dcpl():
    """The dataset creation property list h5py's ``create_dataset`` uses by default (no time stamps)."""
    global _DCPL
    if _DCPL is None:
        from h5py import h5p

        _DCPL = h5p.create(h5p.DATASET_CREATE)
        _DCPL.set_obj_track_times(False)
    return _DCPL


def write_datasets(group, datasets: Mapping[str, np.ndarray]) -> None:
    """Create one dataset per ``name → array`` in the h5py ``group`` (names must not exist yet)."""
    from h5py import h5d, h5s, h5t

    gid, dcpl = group.id, _dcpl()
    for name, arr in datasets.items():
        arr = np.ascontiguousarray(arr)
        space = h5s.create(h5s.SCALAR) if arr.ndim == 0 else h5s.create_simple(arr.shape)
        ds = h5d.create(gid, name.encode(), h5t.py_create(arr.dtype, logical=1), space, dcpl=dcpl)
        try:
            if arr.size:
                ds.write(h5s.ALL, h5s.ALL, arr)
        finally:
            ds.close()


def write_attrs(obj, attrs: Mapping[str, object]) -> None:
    """Set new attributes on the h5py ``obj`` as ``obj.attrs[name] = value`` would (``str`` → variable-length
    UTF-8, ``bool`` → HDF5's boolean enum, arrays as they are), without its per-call overhead."""
    import h5py
    from h5py import h5a, h5s, h5t

    for name, value in attrs.items():
        data = np.array(value, dtype=h5py.string_dtype()) if isinstance(value, str) else np.asarray(value)
        attr = h5a.create(obj.id, name.encode(), h5t.py_create(data.dtype, logical=True), h5s.create_simple(data.shape))
        try:
            attr.write(data, mtype=h5t.py_create(data.dtype))
        finally:
            attr.close()
