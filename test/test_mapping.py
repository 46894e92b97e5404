"""Map building and the map bundle format (semcond_core.mapping / mapbundle / retrieval).

The synthetic map is built once per session (:func:`small_map`, also used by test_localization.py):
the first build is interrupted after a few images (a simulated kill) and the second one resumes
from the features cache, which is what the resume test checks.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from semcond_core.errors import DatasetError, InputError, MapError
from semcond_core.mapbundle import (FEATURES, MAP_YAML, FeatureStore, MapBundle, MethodSettings, identity_diff,
                                    identity_sha, read_map_yaml, write_map_yaml)
from semcond_core.mapping import MapBuildConfig, build_map, parse_pairs_spec, sampson_error_px, select_pairs
from semcond_core.retrieval import covisible_neighbours, retrieve
from semcond_core.types import Camera, Features, Pose

MAX_KEYPOINTS = 1024
KILL_AFTER = 7          # the first build "dies" after extracting this many images
PAIRS = "retrieval=5"   # ~65 pairs instead of all 190: keeps the test fast, exercises retrieval pairs


class CountingMethod:
    """A real method, with extract() calls counted; after ``kill_after`` calls it raises
    KeyboardInterrupt (what Ctrl-C / a kill does to a build in the middle of extraction)."""

    def __init__(self, inner, kill_after: int | None = None) -> None:
        self.inner = inner
        self.kill_after = kill_after
        self.calls = 0
        self.outputs: list[Features] = []

    def extract(self, image):
        if self.kill_after is not None and self.calls >= self.kill_after:
            raise KeyboardInterrupt("simulated kill")
        self.calls += 1
        f = self.inner.extract(image)
        self.outputs.append(f)
        return f

    def __getattr__(self, name):
        return getattr(self.inner, name)


@dataclass
class SmallMap:
    path: Path
    train: object
    test: object
    method: object
    settings: MethodSettings
    cached_after_kill: int
    resumed_calls: int
    report: object
    last_features: Features   # what the method returned for the last dataset image (extracted in the 2nd run)


_MAPS: dict[str, SmallMap] = {}


def small_map(tmp_path_factory, synthetic_small) -> SmallMap:
    """Build (once per session) the synthetic:small mapping-trajectory map, via kill + resume."""
    key = str(tmp_path_factory.getbasetemp())
    if key in _MAPS:
        return _MAPS[key]
    import torch

    torch.set_num_threads(min(2, torch.get_num_threads()))
    train, test = synthetic_small
    settings = MethodSettings(name="conditioned", max_keypoints=MAX_KEYPOINTS, reasoning=False)
    method = settings.build(device="cpu")
    out = tmp_path_factory.mktemp("small_map") / "map"
    config = MapBuildConfig(settings=settings, pairs=PAIRS, progress=False)
    killed = CountingMethod(method, kill_after=KILL_AFTER)
    with pytest.raises(KeyboardInterrupt):
        build_map(train, out, killed, config)
    assert not (out / MAP_YAML).exists()
    with FeatureStore(out / FEATURES) as store:
        cached = len(store)
    resumed = CountingMethod(method)
    report = build_map(train, out, resumed, config)
    sm = SmallMap(out, train, test, method, settings, cached, resumed.calls, report, resumed.outputs[-1])
    _MAPS[key] = sm
    return sm


@pytest.fixture(scope="module")
def smap(tmp_path_factory, synthetic_small) -> SmallMap:
    return small_map(tmp_path_factory, synthetic_small)


# ------------------------------------------------------------------------------------------ pure functions

def test_parse_pairs_spec():
    assert parse_pairs_spec("auto") == ("auto", 0)
    assert parse_pairs_spec("retrieval=7") == ("retrieval", 7)
    assert parse_pairs_spec("sequential=3") == ("sequential", 3)
    for bad in ("retrieval", "sequential=0", "nearest=3", "all=2"):
        with pytest.raises(InputError):
            parse_pairs_spec(bad)


def test_select_pairs():
    assert select_pairs(4, "all") == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert select_pairs(5, "sequential=2") == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
    # retrieval: two clusters of descriptors → pairs only within a cluster
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=16), rng.normal(size=16)
    g = np.stack([c + 0.01 * rng.normal(size=16) for c in (a, a, a, b, b, b)])
    assert select_pairs(6, "retrieval=2", g) == [(0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5)]
    # auto: all pairs up to 30 images, retrieval ∪ sequential above
    g40 = rng.normal(size=(40, 8))
    assert len(select_pairs(30, "auto", g40[:30])) == 30 * 29 // 2
    auto = set(select_pairs(40, "auto", g40, MapBuildConfig(auto_retrieval_k=2, auto_sequential_k=1)))
    assert auto == set(select_pairs(40, "retrieval=2", g40)) | set(select_pairs(40, "sequential=1"))


def test_sampson_error_px():
    rng = np.random.default_rng(1)
    cam = Camera("PINHOLE", 640, 480, (525.0, 525.0, 319.5, 239.5))
    X = rng.uniform([-1, -1, 3], [1, 1, 5], (50, 3))
    p0 = Pose.identity()
    p1 = Pose(np.eye(3), np.array([-0.3, 0.0, 0.0]))
    k0, k1 = cam.project(p0.transform(X)), cam.project(p1.transform(X))
    assert np.max(sampson_error_px(k0, k1, cam, cam, p0, p1)) < 1e-6
    # horizontal baseline: epipolar lines are rows, so a vertical offset of d px gives a Sampson
    # distance of d/√2 (split between the two images)
    err = sampson_error_px(k0, k1 + [0.0, 6.0], cam, cam, p0, p1)
    np.testing.assert_allclose(err, 6.0 / np.sqrt(2), rtol=1e-6)
    assert np.all(np.isnan(sampson_error_px(k0, k1, cam, cam, p0, p0)))  # no baseline


def test_identity_diff_names_nested_keys():
    a = {"method": "conditioned", "extractor": {"name": "xfeat", "max_keypoints": 1024, "weights_sha256": "aa"}}
    b = {"method": "conditioned", "extractor": {"name": "xfeat", "max_keypoints": 2048, "weights_sha256": "bb"}}
    assert set(identity_diff(a, b)) == {"extractor.max_keypoints", "extractor.weights_sha256"}
    assert set(identity_diff(a, b, ignore=("max_keypoints",))) == {"extractor.weights_sha256"}
    assert identity_diff(a, dict(a)) == {}
    assert identity_sha(a) == identity_sha(dict(reversed(list(a.items()))))  # key order does not matter
    assert identity_sha(a) != identity_sha(b)


def test_feature_store_survives_sigkill(tmp_path):
    """A process killed with SIGKILL while writing leaves a features.h5 that opens, with every image
    flushed before the kill complete (the resume guarantee does not rely on a clean shutdown)."""
    path = tmp_path / "features.h5"
    script = textwrap.dedent(f"""
        import numpy as np, sys, time
        from semcond_core.mapbundle import FeatureStore
        from semcond_core.types import Features
        store = FeatureStore({str(path)!r}, "a")
        rng = np.random.default_rng(0)
        i = 0
        while True:
            n = 500
            f = Features(rng.random((n, 2), np.float32), rng.random(n, np.float32), rng.random((n, 64), np.float32),
                         rng.random((n, 32), np.float32), (640, 480), rng.random(16, np.float32))
            store.put(f"seq/img{{i}}.png", f)
            i += 1
            if i == 5:
                print("ready", flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with FeatureStore(path, "a") as store:
        names = store.names()
        assert len(names) >= 5
        for n in names:
            f = store.get(n)
            assert f.keypoints.shape == (500, 2) and f.desc_semantic.shape == (500, 32)
            assert f.global_descriptor.shape == (16,)


@contextlib.contextmanager
def _build_killed_at_its_start(out: Path):
    """A process that opens ``out``'s features.h5 and pairs.h5 as a build does (header only, nothing put yet),
    holds them during the ``with`` block and is then SIGKILLed: the state a build killed during its first image
    (or its first chunk of pairs) leaves."""
    script = textwrap.dedent(f"""
        import time
        from semcond_core.mapbundle import FeatureStore
        from semcond_core.pairstore import PairStore
        store = FeatureStore({str(out / FEATURES)!r}, "a")
        store.set_identity({{"name": "killed"}})
        pairs = PairStore({str(out / "pairs.h5")!r}, "context")
        print("ready", flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        yield
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()


def test_rerun_after_a_kill_before_the_first_flush_builds_the_map(smap, tmp_path):
    """Before: the rerun that the 'build was interrupted' message asks for failed on the unreadable features.h5,
    telling the user to rebuild the map, which is what they were doing. Now the rerun discards both caches (they
    hold nothing to resume from) and builds the map."""
    import h5py
    from dataclasses import replace

    out = tmp_path / "map"
    out.mkdir()
    with _build_killed_at_its_start(out):
        pass
    for name in (FEATURES, "pairs.h5"):
        with pytest.raises(OSError):
            h5py.File(out / name, "r").close()
    ds = replace(smap.train, images=smap.train.images[:4])
    report = build_map(ds, out, smap.method, MapBuildConfig(settings=smap.settings, progress=False))
    assert report.num_extracted == 4 and report.num_cached == 0 and report.num_registered == 4
    assert len(MapBundle.load(out).names) == 4


def test_cache_held_by_another_process_is_refused_not_removed(tmp_path):
    from semcond_core.mapbundle import discard_unreadable_cache

    with _build_killed_at_its_start(tmp_path):
        with pytest.raises(MapError, match="open in another process"):
            discard_unreadable_cache(tmp_path / FEATURES)
        assert (tmp_path / FEATURES).is_file()


# ------------------------------------------------------------------------------------------ the built map

def test_build_resumes_from_feature_cache(smap):
    n = len(smap.train)
    assert smap.cached_after_kill == KILL_AFTER          # every image extracted before the kill was kept
    assert smap.resumed_calls == n - KILL_AFTER          # ... and not extracted again
    assert smap.report.num_cached == KILL_AFTER and smap.report.num_extracted == n - KILL_AFTER


def test_build_report(smap):
    r = smap.report
    assert r.mode == "triangulation"
    assert r.num_images == r.num_registered == len(smap.train) == 20
    assert r.num_verified_pairs >= 15 and r.num_pairs >= r.num_verified_pairs
    assert r.num_points > 1000
    assert r.mean_track_length >= 2.0
    assert 0 < r.mean_reprojection_error < 1.5


def test_map_yaml(smap):
    meta = read_map_yaml(smap.path)
    assert meta["format"] == "semcond-map" and meta["version"] == 1
    assert meta["identity"] == smap.method.identity()
    assert meta["identity_sha"] == identity_sha(smap.method.identity())
    assert MethodSettings.from_dict(meta["settings"]) == smap.settings
    assert meta["counts"]["images"] == 20 and meta["counts"]["points"] == smap.report.num_points
    assert meta["cameras"][0]["model"] == "PINHOLE" and meta["cameras"][0]["params"] == [525.0, 525.0, 319.5, 239.5]
    import hashlib

    files = meta["files"]
    assert {"database.db", "features.h5", "sfm/cameras.bin", "sfm/images.bin", "sfm/points3D.bin"} <= set(files)
    for rel, rec in files.items():
        data = (smap.path / rel).read_bytes()
        assert rec == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}, rel


def test_bundle_round_trip(smap):
    with MapBundle.load(smap.path, expected_identity=smap.method.identity()) as b:
        assert b.names == smap.train.names
        for i, im in enumerate(smap.train.images):
            # known poses are kept fixed by triangulation
            np.testing.assert_allclose(b.poses[i].matrix, im.cam_from_world.matrix, atol=1e-9)
            assert b.cameras[i] == im.camera
        # stored features are what the method produced (descriptors stored as float16)
        f = b.features(len(b) - 1)
        ref = smap.last_features
        np.testing.assert_array_equal(f.keypoints, ref.keypoints)
        np.testing.assert_allclose(f.desc_texture, ref.desc_texture, atol=1e-3)
        np.testing.assert_allclose(f.desc_semantic, ref.desc_semantic, atol=1e-3)
        np.testing.assert_allclose(b.global_descriptors[-1], ref.global_descriptor, atol=1e-6)
        assert f.image_size == (640, 480)
        # point ids in features.h5 are the reconstruction's, and the 3D points reproject onto the keypoints
        rec = b.reconstruction
        total = 0
        for i in range(len(b)):
            ids = b.point3D_ids(i)
            col = rec.images[b.image_ids[i]]
            has = np.array([p.has_point3D() for p in col.points2D])
            np.testing.assert_array_equal(ids >= 0, has)
            xyz = b.points3D(i)
            ok = ids >= 0
            assert np.all(np.isfinite(xyz[ok])) and np.all(np.isnan(xyz[~ok]))
            proj = b.cameras[i].project(b.poses[i].transform(xyz[ok]))
            err = np.linalg.norm(proj - b.features(i).keypoints[ok], axis=1)
            assert np.median(err) < 1.0 and np.max(err) < 4.5
            total += int(ok.sum())
        assert total >= 2 * b.num_points3D  # every point has a track of ≥ 2 observations


def test_covisibility_and_retrieval(smap):
    with MapBundle.load(smap.path) as b:
        n = len(b)
        for i in range(n):
            cov = dict(b.covisibility(i))
            assert i not in cov and cov, f"image {i} shares no point with any other"
            for j, c in cov.items():
                assert dict(b.covisibility(j))[i] == c     # symmetric counts
        # along a smooth trajectory the most covisible image of i is a temporal neighbour
        near = [abs(int(covisible_neighbours(b, i, 1)[0]) - i) for i in range(n)]
        near = [min(d, n - d) for d in near]  # the mapping trajectory is a loop
        assert np.median(near) <= 2
        g = b.global_descriptors
        assert g.shape[0] == n and np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-4)
        top = [int(retrieve(g[i], g, 1, exclude=[i])[0]) for i in range(n)]
        assert np.mean([min(abs(t - i), n - abs(t - i)) <= 3 for i, t in enumerate(top)]) >= 0.7


def test_sfm_without_known_poses(shared_data, tmp_path):
    """Poses not used → incremental SfM on real photos (Strecha fountain, even frames), then a
    similarity fit to the ground-truth camera centres: the SfM cameras land within a few cm / < 1°
    of the ground truth (observed ~1.5 cm RMS over a ~10 m scene; Strecha GT is accurate to mm)."""
    from semcond_core.datasets import load_dataset
    from semcond_core.evaluation import pose_error

    root = shared_data / "strecha" / "fountain-P11"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    ds = load_dataset(f"strecha:{root}", "even")
    settings = MethodSettings(name="sift", max_keypoints=MAX_KEYPOINTS)
    method = settings.build(device="cpu")
    report = build_map(ds, tmp_path / "map", method, MapBuildConfig(settings=settings, use_known_poses=False,
                                                                    progress=False))
    assert report.mode == "sfm" and report.num_registered == len(ds) == 6 and report.num_points > 300
    assert report.mean_reprojection_error < 1.0
    with MapBundle.load(tmp_path / "map", expected_identity=method.identity()) as b:
        assert set(b.names) == set(ds.names)
        for i, name in enumerate(b.names):
            dt, dr = pose_error(b.poses[i], ds.by_name(name).cam_from_world)
            assert dt < 0.05 and dr < 1.0, (name, dt, dr)
            assert (b.point3D_ids(i) >= 0).sum() == b.reconstruction.images[b.image_ids[i]].num_points3D


# ------------------------------------------------------------------------------------------ refusals

def test_identity_mismatch_refused(smap):
    ident = smap.method.identity()
    other = dict(ident, reasoning=True, checkpoint="0123456789abcdef")
    with pytest.raises(MapError) as e:
        MapBundle.load(smap.path, expected_identity=other)
    msg = str(e.value)
    assert "reasoning" in msg and "checkpoint" in msg and str(smap.path) in msg
    nested = {**ident, "semantic": {**ident["semantic"], "weights_sha256": "ffff"}}
    with pytest.raises(MapError, match=r"semantic\.weights_sha256"):
        MapBundle.load(smap.path, expected_identity=nested)


class _OtherIdentity:
    """The map's method, claiming another identity (as a method with other weights would)."""

    def __init__(self, inner):
        self.inner = inner
        self.calls = 0

    def identity(self):
        return {**self.inner.identity(), "checkpoint": "another"}

    def extract(self, image):
        self.calls += 1
        return self.inner.extract(image)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_build_refuses_cache_of_other_method(smap, tmp_path):
    out = tmp_path / "map"
    out.mkdir()
    shutil.copy(smap.path / FEATURES, out / FEATURES)
    other = _OtherIdentity(smap.method)
    with pytest.raises(MapError, match="another method"):
        build_map(smap.train, out, other, MapBuildConfig(settings=smap.settings, progress=False))
    assert other.calls == 0


def _truncate(p: Path) -> None:
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) // 2)


def _set_yaml(key, value):
    def damage(d: Path) -> None:
        import yaml

        meta = yaml.safe_load((d / MAP_YAML).read_text())
        meta[key] = value
        (d / MAP_YAML).write_text(yaml.safe_dump(meta))
    return damage


def _drop_image(d: Path) -> None:
    import h5py
    import urllib.parse

    with h5py.File(d / FEATURES, "a") as f:
        del f["images"][urllib.parse.quote("seq-01/frame-000003.color.png", safe="")]


def _edit_identity(d: Path) -> None:
    import yaml

    meta = yaml.safe_load((d / MAP_YAML).read_text())
    meta["identity"]["method"] = "sift"
    (d / MAP_YAML).write_text(yaml.safe_dump(meta))


def _forget_sizes(d: Path) -> None:
    """A map.yaml as older semcond versions wrote it: no file records at all."""
    import yaml

    meta = yaml.safe_load((d / MAP_YAML).read_text())
    del meta["files"]
    (d / MAP_YAML).write_text(yaml.safe_dump(meta))


def _sizes_only(d: Path) -> None:
    """A map.yaml as the previous format wrote it: file sizes, no content hashes."""
    import yaml

    meta = yaml.safe_load((d / MAP_YAML).read_text())
    meta["files"] = {k: v["bytes"] for k, v in meta["files"].items()}
    (d / MAP_YAML).write_text(yaml.safe_dump(meta))


def _rerecord(d: Path) -> None:
    """Record the damaged files' own sizes and hashes, so the damage reaches the parsers and the
    consistency checks behind the integrity check (a map whose records were regenerated after damage)."""
    import yaml

    from semcond_core.map_integrity import file_records

    meta = yaml.safe_load((d / MAP_YAML).read_text())
    meta["files"] = file_records(d)
    (d / MAP_YAML).write_text(yaml.safe_dump(meta))


def _garbage(p: Path, seed: int = 0) -> None:
    """Same size, random content (what a bad copy or a disk error can leave behind)."""
    p.write_bytes(np.random.default_rng(seed).integers(0, 256, os.path.getsize(p), dtype=np.uint8).tobytes())


def _latin1_comment(d: Path) -> None:
    with open(d / MAP_YAML, "ab") as f:
        f.write(b"# caf\xe9 au lait\n")


def _zero_tail(p: Path, n: int = 16) -> None:
    with open(p, "r+b") as f:
        f.seek(-n, os.SEEK_END)
        f.write(b"\0" * n)


DAMAGES = {
    "map.yaml missing": (lambda d: (d / MAP_YAML).unlink(), "map.yaml is missing"),
    "other version": (_set_yaml("version", 2), "version 2 is not supported"),
    "other format": (_set_yaml("format", "hloc"), "not a semcond map"),
    "identity edited": (_edit_identity, "identity_sha does not match"),
    "features.h5 missing": (lambda d: (d / FEATURES).unlink(), "features.h5 is missing"),
    "database missing": (lambda d: (d / "database.db").unlink(), "database.db is missing"),
    "points3D.bin missing": (lambda d: (d / "sfm" / "points3D.bin").unlink(), "points3D.bin is missing"),
    # truncation is caught by the sizes map.yaml records, before any parser reads the file ...
    "features.h5 truncated": (lambda d: _truncate(d / FEATURES), r"features.h5 has \d+ bytes .* truncated"),
    "points3D.bin truncated": (lambda d: _truncate(d / "sfm" / "points3D.bin"), r"points3D.bin has \d+ bytes"),
    "images.bin truncated": (lambda d: _truncate(d / "sfm" / "images.bin"), r"images.bin has \d+ bytes"),
    # same-size damage by the SHA-256 it records, or the file magic, still before any parser
    "points3D.bin same-size garbage": (lambda d: _garbage(d / "sfm" / "points3D.bin"),
                                       "points3D.bin does not match the SHA-256"),
    "cameras.bin params overwritten": (lambda d: _zero_tail(d / "sfm" / "cameras.bin"),
                                       "cameras.bin does not match the SHA-256"),
    "database.db random bytes": (lambda d: _garbage(d / "database.db"), "database.db is not an SQLite database"),
    "features.h5 random bytes": (lambda d: _garbage(d / FEATURES), "features.h5 is not an HDF5 file"),
    "map.yaml not UTF-8": (_latin1_comment, r"map.yaml is not UTF-8 text \(byte 0xe9 at offset \d+, line \d+\)"),
    "map.yaml binary garbage": (lambda d: _garbage(d / MAP_YAML), "map.yaml is not UTF-8 text"),
    "map.yaml is a directory": (lambda d: ((d / MAP_YAML).unlink(), (d / MAP_YAML).mkdir()), "is a directory"),
    "settings of the wrong type": (_set_yaml("settings", {"name": "conditioned", "max_keypoints": "many"}),
                                   r"settings.max_keypoints is 'many', expected int"),
    # maps from before content hashes: refused with a rebuild message
    "no file records (old map)": (_forget_sizes, "built by an older semcond: .* no content hashes.*semcond map build"),
    "sizes only (old map)": (_sizes_only, "built by an older semcond"),
    # records regenerated after the damage: the parsers and consistency checks behind still refuse it
    "features.h5 truncated, re-recorded": (lambda d: (_truncate(d / FEATURES), _rerecord(d)),
                                           "features.h5 is not a readable HDF5 file"),
    "images.bin truncated, re-recorded": (lambda d: (_truncate(d / "sfm" / "images.bin"), _rerecord(d)),
                                          "cannot read the COLMAP model .* truncated or corrupt"),
    "cameras.bin overwritten, re-recorded": (lambda d: (_zero_tail(d / "sfm" / "cameras.bin"), _rerecord(d)),
                                             "camera 1 in sfm/cameras.bin .* differs from map.yaml"),
    "image features missing": (lambda d: (_drop_image(d), _rerecord(d)), "frame-000003"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_damaged_map_refused(smap, tmp_path, damage):
    d = tmp_path / "map"
    shutil.copytree(smap.path, d)
    MapBundle.load(d).close()  # the copy itself is fine
    fn, message = DAMAGES[damage]
    fn(d)
    with pytest.raises(MapError, match=message):
        MapBundle.load(d)


def test_missing_map_dir(tmp_path):
    with pytest.raises(MapError, match="does not exist"):
        MapBundle.load(tmp_path / "nope")
    (tmp_path / "file").write_text("not a map")
    with pytest.raises(MapError, match="is a file, not a map directory"):
        MapBundle.load(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MapError, match="map.yaml is missing"):
        MapBundle.load(tmp_path / "empty")


def test_write_map_yaml_atomic(tmp_path):
    write_map_yaml(tmp_path / MAP_YAML, {"format": "semcond-map", "version": 1})
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(MapError, match="identity"):
        read_map_yaml(tmp_path)


def _noise_dataset(tmp_path: Path, camera: Camera, size_ok: bool = True):
    """Two unrelated smooth-noise images with a baseline: nothing to match between them."""
    import cv2

    from semcond_core.datasets import Dataset, PosedImage

    rng = np.random.default_rng(3)
    ims = []
    for k in range(2):
        img = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (5, 5), 0)
        if not size_ok:
            img = img[:400]
        p = tmp_path / f"noise{k}.png"
        cv2.imwrite(str(p), img)
        ims.append(PosedImage(p.name, camera, Pose(np.eye(3), np.array([-0.3 * k, 0, 0])), p))
    return Dataset("folder", tmp_path, tuple(ims))


def test_no_overlap_refused(smap, tmp_path):
    """Two mapping frames looking at opposite sides of the room (optical axes ~150° apart)."""
    from dataclasses import replace

    z = np.array([im.cam_from_world.R[2] for im in smap.train])
    i, j = np.unravel_index(np.argmin(z @ z.T), (len(z), len(z)))
    assert np.degrees(np.arccos(z[i] @ z[j])) > 120
    ds = replace(smap.train, images=(smap.train[int(i)], smap.train[int(j)]))
    with pytest.raises(MapError, match="do not overlap"):
        build_map(ds, tmp_path / "map", smap.method, MapBuildConfig(settings=smap.settings, progress=False))
    assert not (tmp_path / "map" / MAP_YAML).exists()


def test_camera_not_matching_images_refused(smap, tmp_path):
    ds = _noise_dataset(tmp_path, smap.train[0].camera, size_ok=False)
    with pytest.raises(DatasetError, match="640x400 but its camera is 640x480"):
        build_map(ds, tmp_path / "map", smap.method, MapBuildConfig(settings=smap.settings, progress=False))


def test_cli_map_build_bad_pairs(capsys, tmp_path):
    from semcond_core.cli import main

    # a writable --out (as a user other than root, /nonexistent/x is refused first: `cannot write in /`)
    assert main(["map", "build", "synthetic:small", "--out", str(tmp_path / "x"), "--pairs", "bogus=3"]) == 2
    assert "invalid --pairs" in capsys.readouterr().err


def test_cli_map_build_default_method_needs_no_flags(synthetic_small, synthetic_cache, tmp_path, monkeypatch,
                                                     capsys):
    """The documented first command, default method and no other flag, builds a map (issue #13)."""
    from semcond_core.cli import main
    from semcond_core.conditioned import default_checkpoint
    from semcond_core.mapbundle import read_map_yaml

    monkeypatch.setenv("SEMCOND_CACHE", str(synthetic_cache))  # the scene synthetic_small generated
    out = tmp_path / "m"
    assert main(["map", "build", "synthetic:small", "--frames", "every=2", "--out", str(out)]) == 0
    assert "map " in capsys.readouterr().out
    settings = read_map_yaml(out)["settings"]
    packaged = default_checkpoint("xfeat", "efficientnet_lite0")
    # the map records what the default chose, so the node and `localize` follow the map
    assert settings["name"] == "conditioned"
    assert settings["reasoning"] is (packaged is not None)
    assert settings["checkpoint"] == (str(packaged) if packaged else None)
