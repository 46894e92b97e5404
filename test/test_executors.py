"""Map-building executors without Ray: pair chunks, chunked top-k retrieval, the pairs.h5 cache, the
local executor's resume and bad-image handling, argument checks, the lazy Ray import, and builds interrupted
in the middle of a batch of feature writes (by an exception or SIGKILL) that resume with the same map."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from map_compare import assert_same_map
from semcond_core.errors import DatasetError, InputError
from semcond_core.executors import ExecutorConfig, build_executor, chunk_pairs, executor_config_from_args
from semcond_core.mapbundle import FEATURES, FeatureStore
from semcond_core.retrieval import retrieve, topk_neighbours

HERE = Path(__file__).resolve().parent
MAX_KP = 256
PAIRS = "sequential=3"


# ------------------------------------------------------------------------------------------ pure parts
def test_chunk_pairs_keeps_each_query_image_together():
    pairs = [(i, j) for i in range(20) for j in range(i + 1, min(20, i + 1 + (i % 5) + 1))]
    chunks = chunk_pairs(reversed(pairs), 6)
    flat = [p for c in chunks for p in c.pairs]
    assert flat == sorted(pairs)                                  # every pair once, sorted
    firsts = [sorted({i for i, _ in c.pairs}) for c in chunks]
    for a, b in zip(firsts, firsts[1:]):
        assert a[-1] < b[0]                                       # a first image never spans two chunks
    assert all(len(c.pairs) <= 6 or len(set(i for i, _ in c.pairs)) == 1 for c in chunks)
    assert chunks[0].images == sorted({k for p in chunks[0].pairs for k in p})
    assert chunk_pairs([], 4) == []


@pytest.mark.parametrize("block_bytes", [64 << 20, 8 * 37 * 3, 1])
def test_topk_neighbours_equals_brute_force(block_bytes):
    rng = np.random.default_rng(3)
    x = rng.standard_normal((37, 12)).astype(np.float32)
    x[5] = x[9]                                                   # exact tie: the lower index comes first
    got = topk_neighbours(x, 4, block_bytes=block_bytes)
    xn = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float64)
    sim = xn @ xn.T
    np.fill_diagonal(sim, -np.inf)
    for i in range(len(x)):
        want = np.lexsort((np.arange(len(x)), -np.round(sim[i], 6)))[:4]   # best first, ties: lower index
        assert list(got[i]) == list(want), i
    assert list(got[5][:1]) == [9] and list(got[9][:1]) == [5]
    rows_with_tie = [i for i in range(len(x)) if 5 in got[i] and 9 in got[i]]
    assert rows_with_tie and all(list(got[i]).index(5) < list(got[i]).index(9) for i in rows_with_tie)
    assert topk_neighbours(x[:3], 10).shape == (3, 2)             # k capped at N − 1
    assert topk_neighbours(x[:1], 3).shape == (1, 0)


def test_select_pairs_retrieval_uses_chunked_topk():
    from semcond_core.mapping import select_pairs

    x = np.random.default_rng(1).standard_normal((50, 16)).astype(np.float32)
    want = sorted({(min(i, int(j)), max(i, int(j))) for i in range(50) for j in retrieve(x[i], x, 3, exclude=[i])})
    assert select_pairs(50, "retrieval=3", x) == want


def test_executor_arguments():
    def ns(**kw):
        base = dict(executor="local", ray_address=None, workers=0, cpus_per_worker=1, gpus_per_worker=0.0,
                    device="cpu", precision="fp32")
        return argparse.Namespace(**{**base, **kw})

    assert executor_config_from_args(ns()) == ExecutorConfig(name="local", device="cpu")
    cfg = executor_config_from_args(ns(executor="ray", workers=3, ray_address="10.0.0.1:6379"))
    assert (cfg.name, cfg.workers, cfg.address) == ("ray", 3, "10.0.0.1:6379")
    with pytest.raises(InputError, match="need --executor ray"):
        executor_config_from_args(ns(workers=2))
    with pytest.raises(InputError, match=">= 0"):
        executor_config_from_args(ns(executor="ray", workers=-1))
    with pytest.raises(InputError, match="unknown executor"):
        build_executor(ExecutorConfig(name="dask"))


def test_cli_workers_without_ray_is_one_line(capsys, tmp_path):
    from semcond_core.cli import main

    # a writable --out (as a user other than root, /nonexistent/x is refused first: `cannot write in /`)
    assert main(["map", "build", "synthetic:small", "--out", str(tmp_path / "x"), "--workers", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "need --executor ray" in err[0]


def test_semcond_and_node_start_without_importing_ray():
    code = ("import sys, semcond_core.cli, semcond_core.mapping, semcond_core.executors, semcond_core.localization;"
            "semcond_core.cli.build_parser();"
            "import semcond_ros.localizer_node;"
            "assert 'ray' not in sys.modules, 'ray was imported'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_pair_store_round_trip(tmp_path):
    import pycolmap

    from semcond_core.mapping import _two_view_from_poses
    from semcond_core.pairstore import PairStore
    from semcond_core.types import Camera, Matches, Pose

    cam = Camera("PINHOLE", 64, 48, (50.0, 50.0, 31.5, 23.5))
    p0, p1 = Pose.identity(), Pose(np.eye(3), np.array([0.3, 0.0, 0.0]))
    geom = _two_view_from_poses(np.array([[0, 1], [2, 3]]), cam, cam, p0, p1)
    geom.tri_angle = 0.25
    m = Matches(np.array([0, 2, 4]), np.array([1, 3, 5]), np.array([0.9, 0.8, 0.7], np.float32))
    with PairStore(tmp_path / "pairs.h5", "ctx-a") as ps:
        ps.put_many([("a b.png", "c/d.png", m, geom), ("a b.png", "e.png", m, None)])
    with PairStore(tmp_path / "pairs.h5", "ctx-a") as ps:
        assert ("a b.png", "c/d.png") in ps and ("c/d.png", "a b.png") not in ps
        m2, g2 = ps.get("a b.png", "c/d.png")
        assert np.array_equal(m2.idx0, m.idx0) and np.array_equal(m2.scores, m.scores)
        for k in ("config", "tri_angle"):
            assert getattr(g2, k) == getattr(geom, k)
        for k in ("E", "F", "inlier_matches"):
            assert np.array_equal(getattr(g2, k), getattr(geom, k))
        assert g2.H is None
        assert np.array_equal(g2.cam2_from_cam1.matrix(), geom.cam2_from_cam1.matrix())
        assert ps.get("a b.png", "e.png")[1] is None
        assert isinstance(g2, pycolmap.TwoViewGeometry)
    m3 = Matches(np.array([7]), np.array([8]), np.array([0.5], np.float32))
    with PairStore(tmp_path / "pairs.h5", "ctx-a") as ps:        # a second chunk, read interleaved
        ps.put_many([("x", "y", m3, None), ("x", "z", Matches(np.zeros(0, np.int64), np.zeros(0, np.int64),
                                                                np.zeros(0, np.float32)), geom)])
        assert len(ps) == 4
        for _ in range(2):
            assert np.array_equal(ps.get("x", "y")[0].idx1, [8]) and ps.get("x", "y")[1] is None
            assert np.array_equal(ps.get("a b.png", "c/d.png")[0].idx1, m.idx1)
            assert len(ps.get("x", "z")[0]) == 0 and np.array_equal(ps.get("x", "z")[1].F, geom.F)
    with PairStore(tmp_path / "pairs.h5", "ctx-b") as ps:       # other features/settings: emptied
        assert ("a b.png", "c/d.png") not in ps


# ------------------------------------------------------------------------------------------ local executor
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from semcond_core.datasets.synthetic import SyntheticConfig, ensure_synthetic

    return ensure_synthetic("exec-tiny", SyntheticConfig(seed=7, n_map=12, n_test=0, width=256, height=192),
                            cache=tmp_path_factory.mktemp("exec_scene"))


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


class Stop(Exception):
    pass


def test_local_build_resumes_pairs_and_equals_uninterrupted(tiny, method_and_config, tmp_path):
    from semcond_core.mapping import build_map

    method, config = method_and_config
    ds = _load(tiny)
    full = build_map(ds, tmp_path / "full", method, config)
    assert full.num_pairs_cached == 0 and full.num_registered == 12

    def stop_after_two_chunks(stage: str, n: int) -> None:
        if stage == "match" and n == 2:
            raise Stop

    with pytest.raises(Stop):
        build_map(ds, tmp_path / "resumed", method, config,
                  build_executor(ExecutorConfig(chunk_pairs=4), on_progress=stop_after_two_chunks))
    again = build_map(ds, tmp_path / "resumed", method, config, build_executor(ExecutorConfig(chunk_pairs=4)))
    assert again.num_cached == 12 and again.num_extracted == 0
    assert 2 <= again.num_pairs_cached < again.num_pairs            # two chunks of >= 1 pair were kept
    assert_same_map(tmp_path / "full", tmp_path / "resumed")
    third = build_map(ds, tmp_path / "resumed", method, config)
    assert third.num_pairs_cached == third.num_pairs and third.num_points == full.num_points


def test_local_bad_image_is_one_error_and_the_rest_is_cached(tiny, method_and_config, tmp_path):
    import shutil

    from semcond_core.mapping import build_map

    method, config = method_and_config
    root = tmp_path / "scene"
    shutil.copytree(tiny, root)
    ds = _load(root)
    bad = ds.images[4]
    good = Path(bad.image_path).read_bytes()
    Path(bad.image_path).write_bytes(b"not an image")
    with pytest.raises(DatasetError) as info:
        build_map(ds, tmp_path / "map", method, config)
    msg = str(info.value)
    assert "\n" not in msg and str(bad.image_path) in msg and "11 other images are cached" in msg
    with FeatureStore(tmp_path / "map" / FEATURES) as store:
        assert len(store) == 11 and bad.name not in store
    Path(bad.image_path).write_bytes(good)
    report = build_map(ds, tmp_path / "map", method, config)
    assert (report.num_extracted, report.num_cached, report.num_registered) == (1, 11, 12)


# ------------------------------------------------------------------------------------------ batched feature writes
@pytest.fixture(scope="module")
def full_map(tiny, method_and_config, tmp_path_factory):
    from semcond_core.mapping import build_map

    method, config = method_and_config
    out = tmp_path_factory.mktemp("full") / "map"
    build_map(_load(tiny), out, method, config)
    return out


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

    batched = ExecutorConfig(store_batch=4, store_interval_s=3600.0, store_thread=False)  # deterministic writes
    with pytest.raises(Stop):
        build_map(ds, tmp_path / "map", method, config, build_executor(batched, on_progress=stop_at_six))
    assert written == [0, 0, 0, 4, 4, 4]          # one write per 4 images, none in between
    with FeatureStore(tmp_path / "map" / FEATURES) as s:
        assert len(s) == 6                        # ... and the 2 pending ones were written on the way out
    again = build_map(ds, tmp_path / "map", method, config, build_executor(batched))
    assert (again.num_extracted, again.num_cached) == (6, 6)
    assert_same_map(full_map, tmp_path / "map")


def test_interrupted_writer_thread_writes_what_arrived(tiny, method_and_config, full_map, tmp_path):
    from semcond_core.mapping import build_map

    method, config = method_and_config

    def stop_at_seven(stage: str, n: int) -> None:
        if stage == "extract" and n == 7:
            raise Stop

    threaded = ExecutorConfig(store_batch=3, store_interval_s=3600.0, store_thread=True)
    with pytest.raises(Stop):
        build_map(_load(tiny), tmp_path / "map", method, config, build_executor(threaded, on_progress=stop_at_seven))
    with FeatureStore(tmp_path / "map" / FEATURES) as s:
        assert len(s) == 7                        # two full batches + the one queued image, by the thread
    again = build_map(_load(tiny), tmp_path / "map", method, config, build_executor(threaded))
    assert (again.num_extracted, again.num_cached) == (5, 7)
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
ex = build_executor(ExecutorConfig(store_batch=4, store_interval_s=3600.0, store_thread=False), on_progress=hook)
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
