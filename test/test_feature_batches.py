"""The batched feature write path of map building: ``FeatureStore.put_many`` (low-level h5py datasets, one
flush per batch) writes exactly what one ``put`` per image wrote, the workers' float16 storage form matches
what ``features.h5`` gives back, and a build interrupted mid-extraction — by an exception or by SIGKILL of
the process — resumes without redoing the images that had arrived and ends with the same map."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from map_compare import assert_same_map
from semcond_core.executors import ExecutorConfig, build_executor
from semcond_core.executors.work import compute_form, storage_form
from semcond_core.mapbundle import FEATURES, FeatureStore
from semcond_core.types import Features

HERE = Path(__file__).resolve().parent
MAX_KP = 256
PAIRS = "sequential=3"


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


# ------------------------------------------------------------------------------------------ interrupted builds
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from semcond_core.datasets.synthetic import SyntheticConfig, ensure_synthetic

    return ensure_synthetic("batch-tiny", SyntheticConfig(seed=7, n_map=12, n_test=0, width=256, height=192),
                            cache=tmp_path_factory.mktemp("batch_scene"))


@pytest.fixture(scope="module")
def method_and_config():
    import torch

    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig

    torch.set_num_threads(min(2, torch.get_num_threads()))
    settings = MethodSettings(name="conditioned", max_keypoints=MAX_KP, reasoning=False)
    return settings.build(device="cpu"), MapBuildConfig(settings=settings, pairs=PAIRS, progress=False)


def _load(root: Path):
    from semcond_core.datasets.sevenscenes import load_7scenes

    return load_7scenes(root, "all", kind="synthetic")


@pytest.fixture(scope="module")
def full_map(tiny, method_and_config, tmp_path_factory):
    from semcond_core.mapping import build_map

    method, config = method_and_config
    out = tmp_path_factory.mktemp("full") / "map"
    build_map(_load(tiny), out, method, config)
    return out


class Stop(Exception):
    pass


def test_interrupted_batch_is_written_and_resumed(tiny, method_and_config, full_map, tmp_path):
    from semcond_core.mapping import build_map

    method, config = method_and_config
    ds = _load(tiny)
    written: list[int] = []

    def stop_at_six(stage: str, n: int) -> None:
        with FeatureStore(tmp_path / "map" / FEATURES) as s:  # what the store holds while the build runs
            written.append(len(s))
        if stage == "extract" and n == 6:
            raise Stop

    batched = ExecutorConfig(store_batch=4, store_interval_s=3600.0)
    with pytest.raises(Stop):
        build_map(ds, tmp_path / "map", method, config, build_executor(batched, on_progress=stop_at_six))
    assert written == [0, 0, 0, 4, 4, 4]          # one write per 4 images, none in between
    with FeatureStore(tmp_path / "map" / FEATURES) as s:
        assert len(s) == 6                        # ... and the 2 pending ones were written on the way out
    again = build_map(ds, tmp_path / "map", method, config, build_executor(batched))
    assert (again.num_extracted, again.num_cached) == (6, 6)
    assert_same_map(full_map, tmp_path / "map")


_KILLER = """
import json, os, signal, sys
from semcond_core.datasets.sevenscenes import load_7scenes
from semcond_core.executors import ExecutorConfig, build_executor
from semcond_core.mapbundle import MethodSettings
from semcond_core.mapping import MapBuildConfig, build_map
import torch
torch.set_num_threads(min(2, torch.get_num_threads()))
scene, out, kill_at = sys.argv[1], sys.argv[2], int(sys.argv[3])
settings = MethodSettings(name="conditioned", max_keypoints=%d, reasoning=False)
def hook(stage, n):
    if stage == "extract" and n == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
ex = build_executor(ExecutorConfig(store_batch=4, store_interval_s=3600.0), on_progress=hook)
r = build_map(load_7scenes(scene, "all", kind="synthetic"), out, settings.build(device="cpu"),
              MapBuildConfig(settings=settings, pairs="%s", progress=False), ex)
print("REPORT " + json.dumps({"extracted": r.num_extracted, "cached": r.num_cached}))
""" % (MAX_KP, PAIRS)


def test_sigkilled_build_resumes_from_the_last_batch(tiny, full_map, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(HERE.parent), os.environ.get("PYTHONPATH"))
                                                      if p))
    out = tmp_path / "map"
    proc = subprocess.run([sys.executable, "-c", _KILLER, str(tiny), str(out), "10"], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == -9, proc.stderr[-3000:]       # killed after 10 results: 8 of them written
    with FeatureStore(out / FEATURES) as s:                  # the file survived the kill
        assert len(s) == 8
    proc = subprocess.run([sys.executable, "-c", _KILLER, str(tiny), str(out), "0"], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("REPORT ")][-1][7:])
    assert report == {"extracted": 4, "cached": 8}
    assert_same_map(full_map, out)
