"""Pairs files, epipolar error, relative pose estimation and the pairs evaluation on rendered views."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from semcond_core import pairs as pr
from semcond_core.errors import DatasetError, InputError
from semcond_core.types import Camera, Features, Matches, Pose


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


def T_of(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


W, H = 320, 240
K = np.array([[260.0, 0, 159.5], [0, 260.0, 119.5], [0, 0, 1]])


# ----------------------------------------------------------------------------- a tiny renderer


# Inside of a convex "room" (planes n·X = d with the cameras inside, n·c < d): the surface seen
# along a ray is the nearest plane hit, for every camera inside, so views are exact and occlusion-free.
PLANES = [(np.array([0.0, 0.0, 1.0]), 5.0), (np.array([-1.0, 0.0, 0.25]), 2.5),
          (np.array([1.0, 0.0, 0.35]), 2.5), (np.array([0.0, 1.0, 0.15]), 1.6),
          (np.array([0.0, -1.0, 0.2]), 2.0)]
PLANES = [(n / np.linalg.norm(n), d / np.linalg.norm(n)) for n, d in PLANES]


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (512, 512)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.mean()) * 3 + 128
    for _ in range(400):
        c = tuple(int(v) for v in rng.integers(0, 512, 2))
        cv2.circle(tex, c, int(rng.integers(3, 14)), float(rng.uniform(0, 255)), -1)
    return np.clip(tex, 0, 255).astype(np.float32)


TEXTURES = [_texture(s) for s in range(len(PLANES))]


def render(cam_from_world: Pose, K: np.ndarray, size=(W, H), ss: int = 2) -> np.ndarray:
    """BGR uint8 view of the textured room (supersampled ss×, pixel-centre-consistent)."""
    w, h = size[0] * ss, size[1] * ss
    Ks = K.copy()
    Ks[:2, :2] *= ss
    Ks[:2, 2] = (K[:2, 2] + 0.5) * ss - 0.5
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - Ks[0, 2]) / Ks[0, 0], (v - Ks[1, 2]) / Ks[1, 1], np.ones_like(u, float)], -1)
    dirs = rays @ cam_from_world.R          # = R^T d, world directions
    c = cam_from_world.center
    best = np.full((h, w), np.inf)
    which = np.zeros((h, w), int)
    for i, (n, d) in enumerate(PLANES):
        nd = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(nd > 1e-9, (d - n @ c) / nd, np.inf)
        upd = s < best
        best[upd], which[upd] = s[upd], i
    X = c + dirs * best[..., None]
    out = np.zeros((h, w), np.float32)
    for i, (n, d) in enumerate(PLANES):
        e1 = np.cross(n, [0.3, 1.0, 0.1])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        a = ((X @ e1) * 90.0).astype(np.float32)
        b = ((X @ e2) * 90.0).astype(np.float32)
        val = cv2.remap(TEXTURES[i], a % 512, b % 512, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        out[which == i] = val[which == i]
    out = cv2.resize(out, size, interpolation=cv2.INTER_AREA)
    g = np.clip(out, 0, 255).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


class SiftMNN:
    """Test-only method: OpenCV SIFT + brute-force mutual nearest neighbours (the Method duck type)."""

    name = "test-sift"

    def __init__(self, n: int = 800):
        self.sift = cv2.SIFT_create(nfeatures=n)

    def extract(self, image_bgr: np.ndarray) -> Features:
        gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        kps, desc = self.sift.detectAndCompute(gray, None)
        desc = desc.astype(np.float32) if desc is not None else np.zeros((0, 128), np.float32)
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        return Features(pts, np.array([k.response for k in kps], np.float32), desc,
                        np.zeros((len(pts), 0), np.float32), (gray.shape[1], gray.shape[0]))

    def match(self, f0: Features, f1: Features) -> Matches:
        sim = f0.desc_texture @ f1.desc_texture.T
        nn01, nn10 = sim.argmax(1), sim.argmax(0)
        i0 = np.nonzero(nn10[nn01] == np.arange(len(nn01)))[0]
        i1 = nn01[i0]
        return Matches(i0.astype(np.int64), i1.astype(np.int64), sim[i0, i1].astype(np.float32))


# cam1 poses relative to cam0 = world (cam_from_world of camera 1)
MOTIONS = [
    Pose(rot([0, 1, 0], -8.0), np.array([0.45, 0.05, 0.1])),
    Pose(rot([0.2, 1, 0], 10.0), np.array([-0.5, 0.1, -0.2])),
    Pose(rot([1, 0, 0.3], 6.0), np.array([0.1, 0.4, 0.3])),
]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("pairs_scene")
    cv2.imwrite(str(root / "v0.png"), render(Pose.identity(), K))
    specs = []
    for k, m in enumerate(MOTIONS, start=1):
        cv2.imwrite(str(root / f"v{k}.png"), render(m, K))
        specs.append(pr.PairSpec("v0.png", f"v{k}.png", K, K, m.matrix))
    return root, specs


# ----------------------------------------------------------------------------- epipolar error


def test_epipolar_sq_error_hand_computed():
    T = T_of(np.eye(3), [1.0, 0.0, 0.0])   # pure x translation: epipolar lines are y = const
    x0 = np.array([[0.0, 0.0], [0.2, -0.3]])
    x1 = np.array([[0.5, 0.1], [-0.7, -0.3]])
    # point 1: lines y=0 in both images, both points 0.1 away → 0.01 + 0.01; point 2: on the line
    d = pr.epipolar_sq_error(x0, x1, T)
    assert d == pytest.approx([0.02, 0.0], abs=1e-15)
    # scale of t does not matter; its sign does not either
    assert pr.epipolar_sq_error(x0, x1, T_of(np.eye(3), [-5.0, 0, 0])) == pytest.approx(d, abs=1e-15)
    # projections of 3D points under a general motion have zero error, perturbed ones do not
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, 3], [1, 1, 6], (20, 3))
    R, t = rot([1, 2, 3], 15.0), np.array([0.3, -0.2, 0.1])
    X1 = X @ R.T + t
    p0, p1 = X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:]
    assert np.all(pr.epipolar_sq_error(p0, p1, T_of(R, t)) < 1e-20)
    assert np.all(pr.epipolar_sq_error(p0, p1 + [0.0, 0.05], T_of(R, t)) > 1e-5)


# ----------------------------------------------------------------------------- intrinsics helpers


def test_scale_intrinsics_pixel_centre_convention():
    K0 = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])   # centred in 640x480
    K2 = pr.scale_intrinsics(K0, 0.5, 0.25)
    assert np.allclose(K2, [[250, 0, 159.5], [0, 125, 59.5], [0, 0, 1]])  # still centred in 320x120


@pytest.mark.parametrize("r", [0, 1, 2, 3])
def test_rotation_moves_pixel_like_np_rot90(r):
    w, h = 7, 5
    Kr = np.array([[3.0, 0, 2.2], [0, 4.0, 1.7], [0, 0, 1]])
    u, v = 4, 1
    X = np.array([(u - Kr[0, 2]) / Kr[0, 0], (v - Kr[1, 2]) / Kr[1, 1], 1.0]) * 2.5
    img = np.zeros((h, w))
    img[v, u] = 1
    vr, ur = np.argwhere(np.rot90(img, r))[0]
    K_rot = pr.rotate_intrinsics(Kr, w, h, r)
    Xr = pr.inplane_rotation(r)[:3, :3] @ X
    proj = K_rot @ Xr
    assert proj[:2] / proj[2] == pytest.approx([ur, vr], abs=1e-12)


# ----------------------------------------------------------------------------- pairs files


def test_write_read_pairs_roundtrip(tmp_path):
    specs = [pr.PairSpec("a/x.jpg", "b/y.jpg", K, K * [[1.1], [0.9], [1]], MOTIONS[0].matrix, 0, 3),
             pr.PairSpec("c.png", "d.png", K, K, MOTIONS[1].matrix)]
    path = tmp_path / "p" / "pairs.txt"
    pr.write_pairs(path, specs)
    assert len(path.read_text().splitlines()[0].split()) == 38
    back = pr.read_pairs(path)
    assert len(back) == 2
    for a, b in zip(specs, back):
        assert (a.name0, a.name1, a.rot0, a.rot1) == (b.name0, b.name1, b.rot0, b.rot1)
        for f in ("K0", "K1", "T_0to1"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_read_pairs_superglue_line_and_errors(tmp_path):
    # a line in the layout of SuperGlue's scannet_sample_pairs_with_gt.txt
    Kv = "1163.45 0. 653.626 0. 1164.79 481.6 0. 0. 1."
    Tv = "0.8 0.6 0. 0.1 -0.6 0.8 0. 0.2 0. 0. 1. 0.3 0. 0. 0. 1."
    p = tmp_path / "pairs.txt"
    p.write_text(f"# comment\nscene0711_00/frame-001680.jpg scene0711_00/frame-001995.jpg 0 0 {Kv} {Kv} {Tv}\n")
    (s,) = pr.read_pairs(p)
    assert s.name1 == "scene0711_00/frame-001995.jpg"
    assert s.K0[0, 2] == pytest.approx(653.626) and s.T_0to1[2, 3] == pytest.approx(0.3)
    for bad in ("a b", f"a b 0 0 {Kv} {Kv}", f"a b 0 x {Kv} {Kv} {Tv}",
                f"a b 0 0 {Kv} {Kv} {Tv.replace('0.8 0.6', '2. 0.6', 1)}",
                f"a b 0 0 0 0 0 0 0 0 0 0 0 {Kv} {Tv}"):
        p.write_text(f"#\nok ok 0 0 {Kv} {Kv} {Tv}\n{bad}\n")
        with pytest.raises(DatasetError, match=r"pairs.txt:3"):
            pr.read_pairs(p)
    p.write_bytes(b"\xff\xd8\xff\xe0 a JPEG, not a pairs file\n")
    with pytest.raises(DatasetError, match="pairs.txt is not a text file"):
        pr.read_pairs(p)


def test_make_pairs_from_dataset_relative_transform():
    cam = Camera.from_K(K, W, H)
    p0 = Pose(rot([1, 0, 0], 20.0), np.array([1.0, 2.0, 3.0]))
    p1 = Pose(rot([0, 1, 1], -30.0), np.array([-1.0, 0.5, 2.0]))
    ds = SimpleNamespace(images=[SimpleNamespace(name=f"im{i}.jpg", camera=cam, cam_from_world=p)
                                 for i, p in enumerate((p0, p1))])
    (s,) = pr.make_pairs_from_dataset(ds, [(0, 1)])
    assert (s.name0, s.name1) == ("im0.jpg", "im1.jpg")
    assert np.allclose(s.K0, K) and np.allclose(s.K1, K)
    Xw = np.random.default_rng(0).normal(size=(10, 3))
    x0, x1 = p0.transform(Xw), p1.transform(Xw)
    assert np.allclose(np.c_[x0, np.ones(10)] @ s.T_0to1.T, np.c_[x1, np.ones(10)], atol=1e-12)
    dist = SimpleNamespace(name="d", camera=Camera("SIMPLE_RADIAL", W, H, (260, 160, 120, 0.1)), cam_from_world=p0)
    with pytest.raises(DatasetError, match="distorted"):
        pr.make_pairs_from_dataset(SimpleNamespace(images=[ds.images[0], dist]), [(0, 1)])


# ----------------------------------------------------------------------------- pose estimation


def test_estimate_relative_pose_on_noisy_correspondences():
    rng = np.random.default_rng(3)
    X = rng.uniform([-2, -1.5, 3], [2, 1.5, 7], (150, 3))
    m = MOTIONS[1]
    X1 = m.transform(X)
    k0 = (X @ K.T)[:, :2] / X[:, 2:]
    k1 = (X1 @ K.T)[:, :2] / X1[:, 2:]
    k1n = k1 + rng.normal(0, 0.3, k1.shape)
    k1n[:30] = rng.uniform(0, [W, H], (30, 2))           # 20 % outliers
    R, t, mask = pr.estimate_relative_pose(k0, k1n, K, K, 1.0, (W, H), (W, H))
    from semcond_core.evaluation import relative_pose_error
    eR, et = relative_pose_error(R, t, m.R, m.t)
    assert eR < 0.5 and et < 3.0
    assert np.linalg.norm(t) == pytest.approx(1.0)
    assert mask.shape == (150,) and mask[30:].mean() > 0.9 and mask[:30].mean() < 0.2
    assert pr.estimate_relative_pose(k0[:4], k1[:4], K, K, 1.0) is None


# ----------------------------------------------------------------------------- full evaluation


def test_evaluate_pairs_correct_geometry_scores_high(scene):
    root, specs = scene
    rep = pr.evaluate_pairs(specs, root, SiftMNN())
    assert rep.num_pairs == 3 and rep.method == "test-sift"
    assert rep.matches_mean > 100
    assert rep.precision > 0.9
    assert rep.correct_mean == pytest.approx(np.mean([r.num_correct for r in rep.per_pair]))
    assert rep.auc_fixed["20"] > 85 and rep.auc_fixed["5"] > 60
    assert rep.threshold_best_px in pr.SWEEP_THRESHOLDS_PX
    best_mean = np.mean(list(rep.auc_best.values()))
    assert all(best_mean >= np.mean(list(a.values())) - 1e-12 for a in rep.auc_by_threshold.values())
    assert rep.inlier_ratio > 0.8
    assert rep.total_ms >= rep.match_ms > 0
    j = json.loads(json.dumps(rep.to_json(), allow_nan=False))
    assert set(j["auc_fixed"]) == {"5", "10", "20"} and j["num_pairs"] == 3
    assert set(j["time_ms"]) == {"match", "extract_per_image", "total_per_pair"}


def test_summarize_a_subset_equals_evaluating_it(scene):
    root, specs = scene
    full = pr.evaluate_pairs(specs, root, SiftMNN())
    part = pr.evaluate_pairs(specs[1:], root, SiftMNN())
    sub = pr.summarize_pairs(full.per_pair[1:], "test-sift")
    for key in ("auc_fixed", "auc_best", "threshold_best_px", "matches_mean", "precision", "correct_mean",
                "inlier_ratio"):
        assert getattr(sub, key) == getattr(part, key), key
    with pytest.raises(InputError):
        pr.summarize_pairs([], "x")


def test_evaluate_pairs_wrong_geometry_scores_low(scene):
    root, specs = scene
    wrong = []
    for s in specs:
        T = s.T_0to1.copy()
        T[:3, 3] = np.cross(T[:3, 3], [0.0, 0.0, 1.0]) + [0, 0, 0.3]   # translation ≥ 60° off
        wrong.append(pr.PairSpec(s.name0, s.name1, s.K0, s.K1, T))
    rep = pr.evaluate_pairs(wrong, root, SiftMNN())
    assert rep.precision < 0.3
    assert rep.auc_fixed["20"] < 5 and rep.auc_best["20"] < 5


def test_evaluate_pairs_resize_and_rotation(scene, tmp_path):
    """Same views stored at 2× and rotated by 180° on disk: --resize and rot undo both."""
    root, specs = scene
    big = pr.scale_intrinsics(K, 2, 2)
    K_stored = pr.rotate_intrinsics(big, 2 * W, 2 * H, 2)
    for name in ("v0.png", "v1.png"):
        im = cv2.imread(str(root / name))
        im = cv2.resize(im, (2 * W, 2 * H), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(tmp_path / name), np.rot90(im, 2))
    T = specs[0].T_0to1
    R2 = pr.inplane_rotation(2)
    T_stored = R2 @ T @ np.linalg.inv(R2)       # both cameras stored rotated
    spec = pr.PairSpec("v0.png", "v1.png", K_stored, K_stored, T_stored, rot0=2, rot1=2)
    rep = pr.evaluate_pairs([spec], tmp_path, SiftMNN(), resize="320x240")
    assert rep.precision > 0.85 and rep.auc_fixed["10"] > 70
    # T in the file is for the stored (rotated) cameras: giving the unrotated T instead must fail
    # (the reader turns it into R2 T R2, 16° and 25° off here)
    spec_bad = pr.PairSpec("v0.png", "v1.png", K_stored, K_stored, T, rot0=2, rot1=2)
    bad = pr.evaluate_pairs([spec_bad], tmp_path, SiftMNN(), resize="320x240")
    assert bad.precision < 0.3 and bad.auc_fixed["10"] == 0.0


def test_parse_resize():
    assert pr.parse_resize("640x480") == (640, 480)
    assert pr.parse_resize("1024") == 1024
    assert pr.parse_resize(None) is None
    for bad in ("640x", "0x10", "abc", "-5"):
        with pytest.raises(Exception, match="--resize"):
            pr.parse_resize(bad)


def test_missing_image_names_the_file(scene):
    root, specs = scene
    with pytest.raises(DatasetError, match="nope.png"):
        pr.evaluate_pairs([pr.PairSpec("nope.png", "v1.png", K, K, specs[0].T_0to1)], root, SiftMNN())


def test_cli_pairs_writes_json(scene, tmp_path, monkeypatch, capsys):
    """CLI wiring: the options reach semcond_core.methods.build_method (recorded), whose real method runs."""
    import semcond_core.methods as methods
    from semcond_core.cli import main

    root, specs = scene
    seen = {}
    real_build = methods.build_method

    def build_method(name, **kw):
        seen.update(kw, name=name)
        return real_build(name, **kw)

    monkeypatch.setattr(methods, "build_method", build_method, raising=False)
    pf = tmp_path / "pairs.txt"
    pr.write_pairs(pf, specs[:2])
    out = tmp_path / "out" / "r.json"
    rc = main(["pairs", str(pf), str(root), "--method", "sift", "--max-keypoints", "600",
               "--device", "cpu", "--json", str(out)])
    assert rc == 0
    assert seen == {"name": "sift", "max_keypoints": 600, "semantic": "efficientnet_lite0", "semantic_weights": None,
                    "checkpoint": None, "reasoning": None, "device": "cpu", "precision": "fp32", "min_score": "auto"}
    j = json.loads(out.read_text())
    assert j["method"] == "sift" and j["num_pairs"] == 2 and j["auc_fixed"]["20"] > 85
    assert "AUC@5/10/20" in capsys.readouterr().out
    bad = tmp_path / "bad.txt"
    bad.write_text("a b 0 0\n")
    assert main(["pairs", str(bad), str(root), "--method", "sift"]) == 2
    assert "bad.txt:1" in capsys.readouterr().err


def _shared_data():
    import os
    from pathlib import Path
    env = os.environ.get("SEMCOND_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def test_real_strecha_pairs_with_sift(tmp_path):
    """Held-out real pairs built from Strecha ground truth: SIFT must score well at half resolution."""
    scene = _shared_data() / "strecha" / "fountain-P11"
    if not (scene / "gt_dense_cameras").is_dir():
        pytest.skip(f"Strecha data not found at {scene} (set SEMCOND_SHARED_DATA)")
    from semcond_core.datasets import load_dataset

    ds = load_dataset(f"strecha:{scene}")
    specs = pr.make_pairs_from_dataset(ds, [(0, 1), (4, 5)])
    pf = tmp_path / "fountain_pairs.txt"
    pr.write_pairs(pf, specs)
    rep = pr.evaluate_pairs(pr.read_pairs(pf), scene / "images", SiftMNN(1000), resize="512")
    assert rep.precision > 0.75
    assert rep.auc_fixed["10"] > 80
    # the reversed convention (T_1to0 where T_0to1 is expected) must not pass
    rev = [pr.PairSpec(s.name0, s.name1, s.K0, s.K1, np.linalg.inv(s.T_0to1)) for s in specs]
    bad = pr.evaluate_pairs(rev, scene / "images", SiftMNN(1000), resize="512")
    assert bad.precision < 0.5 and bad.auc_fixed["10"] < 10
