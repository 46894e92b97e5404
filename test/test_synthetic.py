"""The synthetic 7-Scenes-format scene: determinism, geometric consistency of colour/depth/poses, cache."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from semcond_core.datasets import load_dataset
from semcond_core.datasets.synthetic import (SyntheticConfig, build_scene, config_for_name, ensure_synthetic,
                                             generate_scene, label_path, trajectories)
from semcond_core.errors import DatasetError
from semcond_core.types import Camera, Pose

TINY = SyntheticConfig(seed=3, n_map=2, n_test=1, width=96, height=72)


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_determinism(tmp_path):
    a = _files(generate_scene(tmp_path / "a", TINY))
    b = _files(generate_scene(tmp_path / "b", TINY))
    assert a == b
    assert {"intrinsics.txt", "TrainSplit.txt", "TestSplit.txt", "seq-01/frame-000001.color.png",
            "seq-01/frame-000001.depth.png", "seq-01/frame-000001.pose.txt", "seq-02/frame-000000.color.png",
            "seq-02/frame-000000.label.png"} <= set(a)
    other = _files(generate_scene(tmp_path / "c", SyntheticConfig(seed=4, n_map=2, n_test=1, width=96, height=72)))
    assert other["seq-01/frame-000000.color.png"] != a["seq-01/frame-000000.color.png"]


def test_files_match_rendering(tmp_path):
    """Colour, depth, intrinsics.txt and pose.txt as loaded back are exactly what the renderer saw."""
    cfg = SyntheticConfig(seed=8, n_map=1, n_test=1, width=320, height=240, noise_std=0.0)
    ds = load_dataset(f"7scenes:{generate_scene(tmp_path / 's', cfg)}")
    scene = build_scene(cfg)
    for im in ds:
        bgr, depth, _ = scene.render(im.camera, im.cam_from_world)
        diff = np.abs(bgr.astype(int) - im.load_image().astype(int))
        assert np.mean(diff > 1) < 1e-3
        assert np.abs(depth - im.load_depth()).max() <= 0.0005 + 1e-6
        fx, fy, cx, cy = im.camera.params
        shifted = Camera("PINHOLE", 320, 240, (fx, fy, cx + 0.5, cy))   # half a pixel off is visible
        assert np.abs(scene.render(shifted, im.cam_from_world)[0].astype(int) - bgr).mean() > 1.0


def test_layout_and_intrinsics(synthetic_small):
    train, test = synthetic_small
    assert (len(train), len(test)) == (20, 10) and train.kind == test.kind == "synthetic"
    assert train.root == test.root and train.has_poses and test.has_poses
    assert {n.split("/")[0] for n in train.names} == {"seq-01"} and {n.split("/")[0] for n in test.names} == {"seq-02"}
    assert (train.root / "intrinsics.txt").read_text().split() == ["525", "525", "319.5", "239.5", "640", "480"]
    im = test[0]
    assert im.camera.params == (525.0, 525.0, 319.5, 239.5) and (im.camera.width, im.camera.height) == (640, 480)
    img, depth = im.load_image(), im.load_depth()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8 and depth.shape == (480, 640)
    assert cv2.imread(str(im.depth_path), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    assert 0.3 < depth.min() and depth.max() < 8.0   # inside a 6×5×3 m room, never inside an object
    assert im.name.endswith(".color.png") and label_path(im) is not None


def _backproject(im, pix, depth):
    z = depth[pix[:, 1], pix[:, 0]].astype(np.float64)
    xy = im.camera.unproject(pix.astype(np.float64))
    return im.cam_from_world.inverse().transform(np.concatenate([xy, np.ones((len(xy), 1))], 1) * z[:, None])


def _pairs(train, test):
    """Consecutive mapping frames, and each test frame with its closest mapping frame."""
    pairs = [(train[i], train[i + 1]) for i in range(0, len(train) - 1, 3)]
    for t in test.images[::3]:
        j = int(np.argmin([np.linalg.norm(m.cam_from_world.center - t.cam_from_world.center)
                           + 0.5 * np.arccos(np.clip(m.cam_from_world.R[2] @ t.cam_from_world.R[2], -1, 1))
                           for m in train]))
        pairs.append((t, train[j]))
    return pairs


def test_depth_pose_reprojection(synthetic_small):
    train, test = synthetic_small
    cfg = config_for_name("small")
    scene = build_scene(cfg)
    rng = np.random.default_rng(0)
    w, h = 640, 480
    for a, b in _pairs(train, test):
        pix = np.stack([rng.integers(0, w, 1500), rng.integers(0, h, 1500)], 1)
        da, db = a.load_depth(), b.load_depth()
        X = _backproject(a, pix, da)
        # the stored depth is the ray-cast surface (up to the 1 mm quantisation)
        Xa, _ = scene.raycast(a.camera, a.cam_from_world, pix)
        assert np.abs(Xa - X).max() < 2e-3
        Xb = b.cam_from_world.transform(X)
        pb = b.camera.project(Xb)
        inside = (Xb[:, 2] > 0.1) & (pb[:, 0] > 1) & (pb[:, 0] < w - 2) & (pb[:, 1] > 1) & (pb[:, 1] < h - 2)
        assert inside.mean() > 0.2, (a.name, b.name, inside.mean())
        X, Xb, pb = X[inside], Xb[inside], pb[inside]
        # (b) ray casting frame b at the projection hits the same 3D point unless it is occluded there
        Y, zy = scene.raycast(b.camera, b.cam_from_world, pb)
        visible = zy > Xb[:, 2] - 0.01
        assert visible.mean() > 0.7, (a.name, b.name, visible.mean())
        back = a.camera.project(a.cam_from_world.transform(Y[visible]))
        px_err = np.linalg.norm(back - pix[inside][visible], axis=1)
        assert np.percentile(px_err, 99) < 0.5 and np.median(px_err) < 0.1, (a.name, b.name, px_err.max())
        # (a) frame b's depth map agrees with the reprojected depth (nearest pixel, away from depth edges)
        ib = np.rint(pb[visible]).astype(int)
        zb = db[ib[:, 1], ib[:, 0]]
        dz = np.abs(zb - Xb[visible, 2])
        assert np.median(dz) < 0.01 and np.mean(dz < 0.05) > 0.9, (a.name, b.name, np.median(dz))
        # colour constancy: the same surface point looks the same (Lambertian shading, fine texture aside)
        ca = a.load_image()[pix[inside][visible][:, 1], pix[inside][visible][:, 0]].astype(float)
        cb = b.load_image()[ib[:, 1], ib[:, 0]].astype(float)
        assert np.median(np.abs(ca - cb)) < 20, (a.name, b.name)
        # ... and the depth check sees a 5 cm error in b's pose (it can fail)
        wrong = Pose(b.cam_from_world.R, b.cam_from_world.t + [0.0, 0.0, 0.05])
        Xw = wrong.transform(X[visible])
        iw = np.clip(np.rint(b.camera.project(Xw)).astype(int), 0, [w - 1, h - 1])
        assert np.median(np.abs(db[iw[:, 1], iw[:, 0]] - Xw[:, 2])) > 0.03


def test_objects_textured_and_distinct(synthetic_small):
    train, _ = synthetic_small
    seen: dict[int, int] = {}
    fast = cv2.FastFeatureDetector_create(threshold=20)
    corners = []
    for im in train.images[::2]:
        lab = cv2.imread(str(label_path(im)), cv2.IMREAD_UNCHANGED)
        for k, n in zip(*np.unique(lab, return_counts=True)):
            if k >= 7 and n > 0.01 * lab.size:
                seen[int(k)] = seen.get(int(k), 0) + 1
        corners.append(len(fast.detect(cv2.cvtColor(im.load_image(), cv2.COLOR_BGR2GRAY))))
    assert len(seen) >= 5, seen                     # several distinct objects appear along the mapping loop
    assert np.median(corners) > 300, corners        # enough texture for keypoints
    # objects have distinct appearance: mean colour per object label differs
    means = []
    for im in train.images[::2]:
        lab = cv2.imread(str(label_path(im)), cv2.IMREAD_UNCHANGED)
        img = im.load_image()
        for k in np.unique(lab):
            if k >= 7 and (lab == k).mean() > 0.02:
                means.append((int(k), img[lab == k].mean(0)))
    per = {}
    for k, m in means:
        per.setdefault(k, []).append(m)
    cols = np.array([np.mean(v, 0) for v in per.values()])
    dist = np.linalg.norm(cols[:, None] - cols[None], axis=2)[np.triu_indices(len(cols), 1)]
    assert np.median(dist) > 30


def test_trajectories_overlap_and_render_timing(record_property):
    cfg = SyntheticConfig(seed=11, n_map=20, n_test=10)
    scene = build_scene(cfg)
    mapping, test = trajectories(cfg)
    t0 = time.perf_counter()
    scene.render(cfg.camera, mapping[0], np.random.default_rng(0), 1.0)
    dt = time.perf_counter() - t0
    record_property("render_s_per_frame_640x480", dt)   # reported, not asserted
    print(f"synthetic render: {dt:.3f} s per 640x480 frame")
    centres = np.array([p.center for p in mapping])
    tc = np.array([p.center for p in test])
    assert np.all(np.linalg.norm(np.diff(centres, axis=0), axis=1) < 0.6)   # smooth loop
    assert np.all((tc[:, 2] > 1.0) & (tc[:, 2] < 1.7))
    assert np.min(np.linalg.norm(tc[:, None] - centres[None], axis=2)) > 0.1  # test views are new viewpoints


def test_cache_and_loader(synthetic_small, synthetic_cache, monkeypatch, tmp_path):
    train, _ = synthetic_small
    monkeypatch.setenv("SEMCOND_CACHE", str(synthetic_cache))
    marker = train.root / ".done"
    before = marker.stat().st_mtime_ns
    ds = load_dataset("synthetic:small", "every=5")
    assert ds.root == train.root and len(ds) == 6 and marker.stat().st_mtime_ns == before  # reused
    with pytest.raises(DatasetError, match="synthetic scene name"):
        load_dataset("synthetic:../escape")
    # a changed config regenerates into the same place; the same config is reused
    root = ensure_synthetic("tiny", TINY, cache=tmp_path)
    first = (root / "seq-01" / "frame-000000.color.png").read_bytes()
    assert ensure_synthetic("tiny", TINY, cache=tmp_path) == root
    other = SyntheticConfig(seed=9, n_map=2, n_test=1, width=96, height=72)
    assert ensure_synthetic("tiny", other, cache=tmp_path) == root
    assert (root / "seq-01" / "frame-000000.color.png").read_bytes() != first
    assert '"seed": 9' in (root / "synthetic.json").read_text()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tiny")]   # no temp dirs left behind
    assert config_for_name("small").n_map == 20 and config_for_name("demo").n_map == 60
    # seed = crc32(name), the same in every process (scenes cached on disk and measured results depend on it)
    assert config_for_name("demo").seed == 1447223200 and config_for_name("demo2").seed == 1289051962
