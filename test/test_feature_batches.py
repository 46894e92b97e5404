"""The batched feature write path of map building: ``FeatureStore.put_many`` (low-level h5py datasets, one
flush per batch) writes exactly what one ``put`` per image wrote, and the workers' float16 storage form
matches what ``features.h5`` gives back. (Interrupted batched builds: ``test_executors.py``.)"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from semcond_core.executors.work import compute_form, storage_form
from semcond_core.mapbundle import FeatureStore
from semcond_core.types import Features


def _features(n: int, seed: int, glob: bool = True) -> Features:
    rng = np.random.default_rng(seed)
    return Features(rng.random((n, 2)) * 255, rng.random(n).astype(np.float32),
                    rng.standard_normal((n, 64)).astype(np.float32), rng.standard_normal((n, 24)).astype(np.float32),
                    (256, 192), rng.standard_normal(32).astype(np.float32) if glob else None)


def _h5_tree(path: Path) -> dict:
    """Every object of an HDF5 file: datasets with dtype, shape, layout, filters, time tracking and bytes;
    attributes with their HDF5 type and value."""
    import h5py

    out: dict = {}
    with h5py.File(path, "r") as f:
        def attrs(obj) -> dict:
            res = {}
            for k in obj.attrs:
                a = obj.attrs.get_id(k)
                res[k] = (a.get_type().get_class(), a.dtype.str, np.asarray(obj.attrs[k]).tolist())
            return res

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                dcpl = obj.id.get_create_plist()
                out[name] = ("dataset", obj.dtype.str, obj.shape, obj.chunks, obj.compression,
                             dcpl.get_layout(), dcpl.get_obj_track_times(), obj[()].tobytes(), attrs(obj))
            else:
                out[name] = ("group", attrs(obj))

        f.visititems(visit)
        out["/"] = ("file", attrs(f))
    return out


def test_put_many_writes_what_put_wrote(tmp_path):
    items = [("seq-00/a b.png", _features(300, 1)), ("seq-00/x%2F.png", _features(0, 2)),
             ("seq-01/c.png", _features(5, 3, glob=False)), ("seq-01/d.png", storage_form(_features(64, 4)))]
    with FeatureStore(tmp_path / "one.h5", "a") as s:
        s.set_identity({"method": "m"})
        for name, f in items:
            s.put(name, f)
    with FeatureStore(tmp_path / "many.h5", "a") as s:
        s.set_identity({"method": "m"})
        s.put_many(items[:3])
        s.put_many(items[3:])
        s.put_many([])
    one, many = _h5_tree(tmp_path / "one.h5"), _h5_tree(tmp_path / "many.h5")
    assert sorted(one) == sorted(many) and len(one) > 4 * 6
    for key in one:
        assert one[key] == many[key], key
    with FeatureStore(tmp_path / "many.h5") as s:
        assert sorted(s.names()) == sorted(n for n, _ in items)
        got = s.get("seq-00/a b.png")
        assert got.desc_texture.dtype == np.float32 and got.keypoints.dtype == np.float32


def test_put_many_replaces_an_image(tmp_path):
    with FeatureStore(tmp_path / "f.h5", "a") as s:
        s.put_many([("a.png", _features(10, 1)), ("b.png", _features(10, 2))])
        s.put_many([("a.png", _features(7, 3))])
        assert s.num_keypoints("a.png") == 7 and len(s) == 2


def test_storage_form_round_trips_through_the_store(tmp_path):
    f = _features(200, 5)
    stored = storage_form(f)
    assert stored.desc_texture.dtype == np.float16 and stored.keypoints.dtype == np.float32
    with FeatureStore(tmp_path / "f.h5", "a") as s:
        s.put("a.png", f)
        back = s.get("a.png")
    mine = compute_form(stored)          # what a Ray worker matches on, from the object store
    for k in ("keypoints", "scores", "desc_texture", "desc_semantic", "global_descriptor"):
        a, b = getattr(back, k), getattr(mine, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    assert tuple(back.image_size) == tuple(mine.image_size)
    assert compute_form(back) is back    # float32 features are passed through
