"""Training: exact ground truth, the dual-softmax loss, the pair cache, the train loop, configs."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from semcond_core.training import groundtruth as gt
from semcond_core.training.loss import (DualSoftmaxLoss, LossConfig, dual_softmax_nll, match_counts,
                                        mutual_nearest, precision_recall, product_similarity)

torch.set_num_threads(2)

K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
W, H = 320, 240


# ------------------------------------------------------------------------------ analytic plane scene


def render_plane_depth(n: np.ndarray, c: float, Kc: np.ndarray = K, size=(W, H)) -> np.ndarray:
    """Depth (z) at every integer pixel of a camera seeing the plane n·X = c (camera frame)."""
    ys, xs = np.mgrid[0:size[1], 0:size[0]].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(Kc).T
    denom = rays @ n
    with np.errstate(divide="ignore"):
        z = np.where(denom > 1e-9, c / denom, 0.0)
    return z.astype(np.float64)


def plane_in_cam1(n: np.ndarray, c: float, T: np.ndarray) -> tuple[np.ndarray, float]:
    R, t = T[:3, :3], T[:3, 3]
    n1 = R @ n
    return n1, c + n1 @ t


def rigid(rx: float, ry: float, rz: float, t) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))[0]
    T[:3, 3] = t
    return T


def analytic_warp(pts: np.ndarray, n: np.ndarray, c: float, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rays = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.linalg.inv(K).T
    X = rays * (c / (rays @ n))[:, None]
    X1 = X @ T[:3, :3].T + T[:3, 3]
    uv = X1 @ K.T
    return uv[:, :2] / uv[:, 2:], X1[:, 2]


@pytest.fixture
def tilted_plane():
    n = np.array([0.0, -0.3, 1.0])
    n /= np.linalg.norm(n)
    c = 3.0
    T = rigid(0.02, -0.08, 0.03, [0.6, 0.05, 0.1])
    depth0 = render_plane_depth(n, c)
    n1, c1 = plane_in_cam1(n, c, T)
    depth1 = render_plane_depth(n1, c1)
    return n, c, T, depth0, depth1


def test_sample_depth_bilinear_inverse_depth_is_exact_on_a_plane(tilted_plane):
    n, c, _, depth0, _ = tilted_plane
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [W - 1, H - 1], size=(200, 2))
    d, ok = gt.sample_depth(depth0, pts)
    assert ok.all()
    rays = np.concatenate([pts, np.ones((200, 1))], 1) @ np.linalg.inv(K).T
    np.testing.assert_allclose(d, c / (rays @ n), rtol=1e-10)
    # outside the pixel grid / at invalid pixels: invalid
    depth = depth0.copy()
    depth[10, 10] = 0
    d, ok = gt.sample_depth(depth, np.array([[10.4, 9.6], [-0.1, 5], [W - 1, H - 1], [20, 20]]))
    assert ok.tolist() == [False, False, True, True]
    assert d[0] == 0 and d[2] > 0
    dn, okn = gt.sample_depth(depth, np.array([[10.4, 9.6], [10.6, 9.6]]), interp="nearest")
    assert okn.tolist() == [False, True]


def test_warp_depth_matches_analytic_projection(tilted_plane):
    n, c, T, depth0, _ = tilted_plane
    rng = np.random.default_rng(1)
    pts = rng.uniform([0, 0], [W - 1, H - 1], size=(300, 2))
    w, z, ok = gt.warp_depth(pts, depth0, K, K, T)
    expected, z_exp = analytic_warp(pts, n, c, T)
    assert ok.all()
    np.testing.assert_allclose(w, expected, atol=1e-8)
    np.testing.assert_allclose(z, z_exp, rtol=1e-10)


def test_depth_matches_recover_a_known_permutation_exactly(tilted_plane):
    n, c, T, depth0, depth1 = tilted_plane
    rng = np.random.default_rng(2)
    # keypoints on a 12 px grid (+ jitter) so that no two warped points are within 3 px of each other
    g = np.stack(np.meshgrid(np.arange(6, W - 6, 12.0), np.arange(6, H - 6, 12.0)), -1).reshape(-1, 2)
    kpts0 = g + rng.uniform(-2, 2, g.shape)
    warped, _ = analytic_warp(kpts0, n, c, T)
    inside = (warped[:, 0] >= 0) & (warped[:, 0] <= W - 1) & (warped[:, 1] >= 0) & (warped[:, 1] <= H - 1)
    assert 50 < inside.sum() < len(kpts0)  # some leave the view
    ids = np.flatnonzero(inside)
    perm = rng.permutation(len(ids))
    kpts1 = warped[ids][perm] + rng.normal(0, 0.3, (len(ids), 2))  # detector noise well below 3 px
    res = gt.depth_matches(kpts0, kpts1, depth0, depth1, K, K, T)
    got = {(int(i), int(j)) for i, j in res.matches}
    expected = {(int(ids[p]), int(k)) for k, p in enumerate(perm)}
    assert got == expected
    # keypoints leaving the view are sure negatives, matched ones are not
    out = (warped[:, 0] < -0.5) | (warped[:, 0] >= W - 0.5) | (warped[:, 1] < -0.5) | (warped[:, 1] >= H - 0.5)
    assert out.sum() > 10
    assert res.unmatched0[out].all() and not res.unmatched0[inside].any()
    assert not res.unmatched1.any()
    m0 = res.matches0
    assert (m0[out] == gt.UNMATCHED).all()
    assert (m0[ids[perm]] == np.arange(len(ids))).all()
    # one-sided (forward only) gives the same answer on this clean scene
    res1 = gt.depth_matches(kpts0, kpts1, depth0, depth1, K, K, T, symmetric=False)
    assert {(int(i), int(j)) for i, j in res1.matches} == expected


def test_depth_matches_pixel_threshold_edges():
    # fronto-parallel plane at 2 m, camera moved along x: disparity = f·tx/Z = 500·0.2/2 = 50 px both ways
    depth = np.full((H, W), 2.0)
    T = np.eye(4)
    T[0, 3] = -0.2
    kpts0 = np.array([[100.0, 50.0], [120.0, 100.0], [140.0, 150.0], [160.0, 200.0]])
    shift = np.array([-50.0, 0.0])
    offsets = np.array([[2.99, 0.0], [0.0, 3.01], [1.0, 1.0], [0.0, 7.0]])  # 2.99 ok, 3.01 not, √2 ok, 7 far
    kpts1 = kpts0 + shift + offsets
    res = gt.depth_matches(kpts0, kpts1, depth, depth, K, K, T)
    assert res.matches.tolist() == [[0, 0], [2, 2]]
    m0 = res.matches0.tolist()
    assert m0 == [0, gt.IGNORE, 2, gt.UNMATCHED]  # 3.01 px: ambiguous (3..5 px) → ignored; 7 px → negative
    res = gt.depth_matches(kpts0, kpts1, depth, depth, K, K, T, px_thresh=3.02)
    assert res.matches.tolist() == [[0, 0], [1, 1], [2, 2]]


def test_depth_inconsistency_rejects_occluded_points():
    depth0 = np.full((H, W), 2.0)
    depth1 = np.full((H, W), 2.0)
    T = np.eye(4)
    T[0, 3] = -0.2
    kpts0 = np.array([[100.0, 60.0], [200.0, 60.0], [100.0, 180.0], [200.0, 180.0]])
    kpts1 = kpts0 + [-50.0, 0.0]
    # an occluder 1 m in front of the plane covers the second point's warped position in image 1;
    # the third point's depth is off by 0.15 m (within the 0.2 m tolerance), the fourth's by 0.25 m
    depth1[40:80, 130:170] = 1.0
    depth1[160:200, 30:70] = 2.15
    depth1[160:200, 130:170] = 2.25
    # keep image 1's own keypoints consistent in the symmetric check: test one-sided first
    res = gt.depth_matches(kpts0, kpts1, depth0, depth1, K, K, T, symmetric=False)
    assert res.matches.tolist() == [[0, 0], [2, 2]]
    assert res.unmatched0.tolist() == [False, True, False, True]
    res = gt.depth_matches(kpts0, kpts1, depth0, depth1, K, K, T, depth_tol=0.3, symmetric=False)
    assert res.matches.tolist() == [[0, 0], [2, 2], [3, 3]]
    # symmetric: the occluder is now what image 1 sees there; lifting it back lands off image 0's depth
    res = gt.depth_matches(kpts0, kpts1, depth0, depth1, K, K, T)
    assert [0, 0] in res.matches.tolist() and [1, 1] not in res.matches.tolist()
    assert res.unmatched1[1]


def test_depth_without_measurement_is_ignored_not_negative():
    depth0 = np.full((H, W), 2.0)
    depth0[50:70, 90:110] = 0.0  # hole under keypoint 0
    T = np.eye(4)
    T[0, 3] = -0.2
    kpts0 = np.array([[100.0, 60.0], [200.0, 60.0]])
    kpts1 = kpts0 + [-50.0, 0.0]
    res = gt.depth_matches(kpts0, kpts1, depth0, depth0.copy(), K, K, T, symmetric=False)
    assert res.matches.tolist() == [[1, 1]]
    assert res.matches0.tolist() == [gt.IGNORE, 1]


def test_homography_matches_exact_and_out_of_view():
    rng = np.random.default_rng(3)
    Hm = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, -10.0], [1e-4, -2e-4, 1.0]])
    g = np.stack(np.meshgrid(np.arange(5, W - 5, 10.0), np.arange(5, H - 5, 10.0)), -1).reshape(-1, 2)
    kpts0 = g + rng.uniform(-1, 1, g.shape)
    w, ok = gt.warp_homography(kpts0, Hm)
    assert ok.all()
    inside = (w[:, 0] >= -0.5) & (w[:, 0] < W - 0.5) & (w[:, 1] >= -0.5) & (w[:, 1] < H - 0.5)
    ids = np.flatnonzero(inside)
    perm = rng.permutation(len(ids))
    kpts1 = w[ids][perm]
    res = gt.homography_matches(kpts0, kpts1, Hm, size0=(W, H), size1=(W, H))
    assert {tuple(m) for m in res.matches.tolist()} == {(int(ids[p]), k) for k, p in enumerate(perm)}
    assert res.unmatched0[~inside].all()
    # translation-only: exact threshold edges, symmetric distance = forward distance
    T = np.array([[1.0, 0, 5], [0, 1, -3], [0, 0, 1]])
    k0 = np.array([[50.0, 50], [100, 100], [150, 150]])
    k1 = k0 + [5, -3] + np.array([[0, 2.999], [3.0, 0], [0, 0]])
    res = gt.homography_matches(k0, k1, T)
    assert res.matches.tolist() == [[0, 0], [2, 2]]  # exactly 3 px is not "within" (strict)


def test_homography_empty_inputs():
    res = gt.homography_matches(np.zeros((0, 2)), np.zeros((3, 2)) + 10, np.eye(3))
    assert res.matches.shape == (0, 2) and res.unmatched1.all() and len(res.unmatched0) == 0


def test_epipolar_matches_keep_geometric_candidates_exactly():
    # camera 1 one metre to the right: epipolar lines are image rows, disparity x0 − x1 = f / Z > 0
    T = np.eye(4)
    T[0, 3] = -1.0
    rng = np.random.default_rng(5)
    X = np.column_stack([rng.uniform(-1, 1, 12), np.linspace(-0.4, 0.4, 12), rng.uniform(4, 8, 12)])
    uv0 = X @ K.T
    uv1 = (X + T[:3, 3]) @ K.T
    k0, k1 = uv0[:, :2] / uv0[:, 2:], uv1[:, :2] / uv1[:, 2:]
    perm = rng.permutation(12)
    k1 = k1[perm]                                            # k1[q] corresponds to k0[perm[q]]
    truth = {(int(perm[q]), q) for q in range(12)}
    inv = {i: q for i, q in truth}
    cand = sorted(truth - {(0, inv[0]), (1, inv[1])})
    cand.append((0, inv[1]))                                 # wrong: another row (≥ 1 px off the line)
    # a keypoint 1 px off its row is kept at 1.5 px but not at 0.5 px
    k1[inv[2], 1] += 0.7
    # a point on the right row but with x1 > x0: behind a camera, refused although on the line
    k0 = np.vstack([k0, [50.0, k1[inv[3], 1]]])
    k1 = np.vstack([k1, [60.0, k1[inv[3], 1]]])
    cand.append((12, 12))
    res = gt.epipolar_matches(k0, k1, np.array(cand), K, K, T, px_thresh=1.5)
    assert {tuple(m) for m in res.matches.tolist()} == truth - {(0, inv[0]), (1, inv[1])}
    strict = gt.epipolar_matches(k0, k1, np.array(cand), K, K, T, px_thresh=0.5)
    assert (2, inv[2]) not in {tuple(m) for m in strict.matches.tolist()}
    # a keypoint on a row with no keypoint of the other image within 5 px is a sure negative
    k0b = np.vstack([k0, [100.0, 5.0]])
    res = gt.epipolar_matches(k0b, k1, np.array(cand), K, K, T, px_thresh=1.5)
    assert res.unmatched0[13] and not res.unmatched0[:12].any()
    assert res.matches0[13] == gt.UNMATCHED and res.matches0[1] == gt.IGNORE
    # a keypoint used by two candidates is ambiguous: both candidates go
    dup = gt.epipolar_matches(k0, k1, np.array(cand + [(5, inv[4])]), K, K, T, px_thresh=1.5)
    assert all(m[0] != 5 and m[1] != inv[4] for m in dup.matches.tolist())
    # the fundamental matrix of this pose maps a pixel to its row
    F = gt.fundamental_matrix(K, K, T)
    line = F @ np.array([10.0, 42.0, 1.0])
    assert abs(line[0]) < 1e-12 and abs(-line[2] / line[1] - 42.0) < 1e-9


def test_epipolar_matches_empty_inputs():
    res = gt.epipolar_matches(np.zeros((0, 2)), np.zeros((2, 2)), np.zeros((0, 2)), K, K, np.eye(4))
    assert res.matches.shape == (0, 2) and res.unmatched1.all()


def test_covisibility_of_a_half_shift():
    depth = np.full((H, W), 2.0)
    T = np.eye(4)
    T[0, 3] = -0.2 * (W / 2) / 50  # disparity W/2 px
    cov = gt.covisibility(depth, K, K, T, (W, H), stride=1)
    assert cov == pytest.approx(0.5, abs=1 / W)
    assert gt.covisibility(depth, K, K, np.eye(4), (W, H)) == 1.0
    # depth consistency with an occluder covering a quarter of image 1
    d1 = depth.copy()
    d1[:, : W // 4] = 1.0
    assert gt.covisibility(depth, K, K, np.eye(4), (W, H), depth1=d1, stride=1) == pytest.approx(0.75)
    assert gt.covisibility(np.zeros((H, W)), K, K, np.eye(4), (W, H)) == 0.0


def test_relative_pose():
    T0 = rigid(0.1, 0.2, -0.1, [1, 2, 3])
    T1 = rigid(-0.3, 0.1, 0.2, [0, -1, 2])
    X = np.array([0.3, -0.2, 5.0])
    x0 = T0[:3, :3] @ X + T0[:3, 3]
    x1 = T1[:3, :3] @ X + T1[:3, 3]
    T01 = gt.relative_pose(T0, T1)
    np.testing.assert_allclose(T01[:3, :3] @ x0 + T01[:3, 3], x1, atol=1e-12)


# ------------------------------------------------------------------------------------------- loss


def _unit(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


def test_dual_softmax_nll_by_hand():
    torch.manual_seed(0)
    dt0, ds0, dt1, ds1 = (_unit(torch.randn(1, n, 8)) for n in (4, 4, 5, 5))
    sim = product_similarity(dt0, ds0, dt1, ds1)
    np.testing.assert_allclose(sim[0].numpy(), ((dt0[0] @ dt1[0].T) * (ds0[0] @ ds1[0].T)).numpy(), rtol=1e-6)
    m0 = torch.tensor([[2, -1, 0, -2]])
    total, n = dual_softmax_nll(sim, m0, temperature=0.1)
    S = sim[0].double() / 0.1
    want = 0.0
    for i, j in ((0, 2), (2, 0)):
        lr = S[i, j] - torch.logsumexp(S[i], 0)
        lc = S[i, j] - torch.logsumexp(S[:, j], 0)
        want += -0.5 * float(lr + lc)
    assert n.item() == 2
    assert total.item() == pytest.approx(want, rel=1e-5)


def test_dual_softmax_padding_does_not_change_the_loss():
    torch.manual_seed(1)
    a = [_unit(torch.randn(1, 6, 8)) for _ in range(2)]
    b = [_unit(torch.randn(1, 7, 8)) for _ in range(2)]
    m0 = torch.tensor([[3, 1, -1, 0, -2, 6]])
    ref, _ = dual_softmax_nll(product_similarity(a[0], a[1], b[0], b[1]), m0)
    pad = lambda x, k: torch.cat([x, _unit(torch.randn(1, k, 8))], 1)  # noqa: E731
    a2 = [pad(x, 3) for x in a]
    b2 = [pad(x, 2) for x in b]
    mask0 = torch.tensor([[True] * 6 + [False] * 3])
    mask1 = torch.tensor([[True] * 7 + [False] * 2])
    m0p = torch.cat([m0, torch.tensor([[8, 7, -2]])], 1)  # labels on padding must be ignored too
    got, n = dual_softmax_nll(product_similarity(a2[0], a2[1], b2[0], b2[1]), m0p, mask0, mask1)
    assert n.item() == 4
    assert got.item() == pytest.approx(ref.item(), rel=1e-5)


def test_loss_is_low_for_perfect_descriptors_and_deep_supervision_averages():
    torch.manual_seed(2)
    d = _unit(torch.randn(2, 30, 64))
    perm = torch.stack([torch.randperm(30) for _ in range(2)])
    d1 = torch.stack([d[b, perm[b].argsort()] for b in range(2)])  # d1[perm[i]] = d[i]
    layers0 = [(d, d), (_unit(torch.randn(2, 30, 64)), d)]
    layers1 = [(d1, d1), (d1, d1)]
    out = DualSoftmaxLoss(LossConfig(temperature=0.05))(layers0, layers1, perm)
    assert out["layers"][0] < 0.01 < out["layers"][1]
    assert out["total"].item() == pytest.approx(out["layers"].mean().item())
    assert out["n_matches"].item() == 60


def test_mutual_nearest_and_precision_recall():
    sim = torch.tensor([[[0.9, 0.1, 0.0], [0.8, 0.2, 0.1], [0.0, 0.1, 0.7]]])
    pred = mutual_nearest(sim)
    assert pred.tolist() == [[0, -1, 2]]
    pred_masked = mutual_nearest(sim, mask1=torch.tensor([[False, True, True]]))
    assert pred_masked.tolist() == [[-1, 1, 2]]
    gt0 = torch.tensor([[0, -2, 1]])
    c = match_counts(pred, gt0)
    assert c == {"correct": 1, "predicted": 2, "gt": 2}
    assert precision_recall(c) == (0.5, 0.5)


def test_dustbin_nll_by_hand():
    from semcond_core.training.loss import dustbin_nll

    tau, b = 0.5, 0.2
    sim = torch.tensor([[[0.8, 0.1], [0.3, -0.2]]])
    m0, m1 = torch.tensor([[0, -1]]), torch.tensor([[0, -2]])   # 0↔0 a match; kp 1 of image 0 unmatched
    t = dustbin_nll(sim, m0, m1, None, None, tau, b)
    e = lambda x: math.exp(x / tau)  # noqa: E731
    row0 = e(0.8) / (e(0.8) + e(0.1) + e(b))
    col0 = e(0.8) / (e(0.8) + e(0.3) + e(b))
    bin_row1 = e(b) / (e(0.3) + e(-0.2) + e(b))
    assert float(t["pos"]) == pytest.approx(-0.5 * (math.log(row0) + math.log(col0)), rel=1e-5)
    assert float(t["neg"]) == pytest.approx(-math.log(bin_row1), rel=1e-5)
    assert float(t["n_pos"]) == 1 and float(t["n_neg"]) == 1
    # padding is out of both softmaxes and of the negatives
    pad = dustbin_nll(torch.cat([sim, torch.full((1, 2, 1), 0.9)], 2), m0, torch.tensor([[0, -2, -1]]),
                      None, torch.tensor([[True, True, False]]), tau, b)
    assert float(pad["pos"]) == pytest.approx(float(t["pos"]), rel=1e-5) and float(pad["n_neg"]) == 1
    # the layer loss combines both means; without matches1 a dustbin loss refuses to run
    crit = DualSoftmaxLoss(LossConfig(temperature=tau, dustbin=b, negative_weight=0.5))
    d = torch.eye(2)[None]
    layers0 = [(d, d)]
    out = crit(layers0, layers0, m0, matches1=m1)
    s = torch.einsum("bnd,bmd->bnm", d, d) ** 2
    ref = dustbin_nll(s, m0, m1, None, None, tau, b)
    assert float(out["total"]) == pytest.approx(float(ref["pos"] + 0.5 * ref["neg"]), rel=1e-5)
    with pytest.raises(ValueError, match="matches1"):
        crit(layers0, layers0, m0)
    with pytest.raises(ValueError, match="dustbin"):
        LossConfig(dustbin=2.0)


def test_predicted_scores_and_min_score_calibration_by_hand():
    from semcond_core.training.loss import calibrate_min_score, predicted_scores

    sim = torch.tensor([[[0.9, 0.1, 0.0], [0.8, 0.2, 0.1], [0.0, 0.1, 0.7]]])
    pred = mutual_nearest(sim)                      # [[0, -1, 2]]
    sc, ok = predicted_scores(sim, pred, torch.tensor([[0, -1, 1]]))
    assert torch.allclose(sc, torch.tensor([0.9, 0.7])) and ok.tolist() == [True, False]
    # sorted scores .95 (ok) .90 (wrong) .80 (ok) .60 (ok) .50 (wrong)
    scores = torch.tensor([0.5, 0.8, 0.95, 0.6, 0.9])
    correct = torch.tensor([False, True, True, True, False])
    assert calibrate_min_score(scores, correct, 1) == pytest.approx(0.95)
    assert calibrate_min_score(scores, correct, 2) == pytest.approx(0.80)   # keeps .95 .90 .80
    assert calibrate_min_score(scores, correct, 3) == pytest.approx(0.60)
    assert calibrate_min_score(scores, correct, 4) is None                 # never enough: no threshold
    assert calibrate_min_score(torch.tensor([0.567]), torch.tensor([True]), 1) == pytest.approx(0.56)  # grid


# ------------------------------------------------------------------------------- configs (YAML)

from semcond_core.errors import CheckpointError, InputError  # noqa: E402
from semcond_core.training.config import (HomographySource, MultiviewSource, SyntheticSource,  # noqa: E402
                                          config_from_dict, load_config)

REPO = Path(__file__).resolve().parents[1]


def _write_yaml(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_yaml_unknown_key_is_named(tmp_path):
    p = _write_yaml(tmp_path / "c.yaml", "train:\n  lerning_rate: 0.1\n")
    with pytest.raises(InputError, match=r"c\.yaml.*unknown key 'train\.lerning_rate'.*lr"):
        load_config(p)
    p = _write_yaml(tmp_path / "c.yaml", "data:\n  sources:\n    - {kind: homography, images: x, pairs: 3}\n")
    with pytest.raises(InputError, match=r"data\.sources\[0\]\.pairs'"):
        load_config(p)
    p = _write_yaml(tmp_path / "c.yaml", "data:\n  sources:\n    - {kind: video}\n")
    with pytest.raises(InputError, match=r"kind = 'video'.*synthetic, depth, homography"):
        load_config(p)


@pytest.mark.parametrize("text, match", [
    ("train: {steps: many}\n", r"train\.steps must be an integer"),
    ("train: {steps: 0}\n", r"train\.steps = 0 must be ≥ 1"),
    ("train: {precision: fp8}\n", r"train\.precision"),
    ("data: {sources: [{kind: synthetic, covisibility: [0.8, 0.4]}]}\n", r"covisibility"),
    ("data: {sources: [{kind: synthetic, seeds: 3}]}\n", r"data\.sources\[0\]\.seeds must be a list"),
    ("extractor_options: {top_k: 10}\n", r"extractor_options\.top_k.*data\.top_k"),
    ("[1, 2]\n", r"must be a mapping"),
    ("train: {steps: [1\n", r"not valid YAML"),
])
def test_yaml_bad_values(tmp_path, text, match):
    with pytest.raises(InputError, match=match):
        load_config(_write_yaml(tmp_path / "c.yaml", text))


def test_yaml_relative_paths_and_variables(tmp_path, monkeypatch):
    sub = tmp_path / "cfg"
    sub.mkdir()
    monkeypatch.setenv("SEMCOND_TEST_IMAGES", str(tmp_path / "imgs"))
    p = _write_yaml(sub / "c.yaml", "out_dir: ../runs/a\ndata:\n  cache_dir: cache\n  sources:\n"
                    "    - {kind: homography, images: '${SEMCOND_TEST_IMAGES}'}\n"
                    "    - {kind: homography, images: '${SEMCOND_UNSET_VAR_XYZ:-photos}'}\n")
    cfg = load_config(p)
    assert cfg.out_dir == str((tmp_path / "runs" / "a").resolve())
    assert cfg.data.cache_dir == str((sub / "cache").resolve())
    assert cfg.data.sources[0].images == str(tmp_path / "imgs")
    assert cfg.data.sources[1].images == str((sub / "photos").resolve())


def test_default_config_loads_and_keeps_fountain_out():
    path = REPO / "configs" / "train_default.yaml"
    cfg = load_config(path)
    assert cfg.extractor == "xfeat" and cfg.semantic == "efficientnet_lite0"
    # lr 2e-4 (2x the paper's 1e-4) because the CPU budget allows only a few hundred steps
    assert cfg.train.lr == 2e-4 and cfg.model.layers == 5 and cfg.model.dim == 256
    kinds = {type(s) for s in cfg.data.sources}
    assert {SyntheticSource, HomographySource, MultiviewSource} <= kinds
    assert "fountain" not in path.read_text().split("must never appear here")[1].lower()
    for s in cfg.data.sources:
        if isinstance(s, HomographySource):
            assert "Herz-Jesus-P25" in s.images and "fountain" not in s.images.lower()
        if isinstance(s, MultiviewSource):
            assert s.dataset.startswith("strecha:") and "Herz-Jesus-P25" in s.dataset
            assert "fountain" not in s.dataset.lower()
    assert cfg.model.init == "identity" and cfg.train.select == "calibrated_precision"
    assert not cfg.out_dir.startswith(str(REPO.parent / "shared"))
    assert not cfg.data.cache_dir.startswith(str(REPO.parent / "shared"))


# ------------------------------------------------------------------- homographies + augmentation

from semcond_core.training import pairs_data as pdata  # noqa: E402
from semcond_core.training.config import HomographyParams  # noqa: E402


def test_sample_homography_respects_limits():
    rng = np.random.default_rng(0)
    params = HomographyParams(max_rotation_deg=10, scale_range=(0.9, 1.1), max_perspective=0.1,
                              max_translation=0.05, min_overlap=0.6)
    for _ in range(20):
        Hm = pdata.sample_homography(rng, (320, 240), params)
        c = np.array([[159.5, 119.5]])
        e = 1e-3
        J = np.stack([(gt.warp_homography(c + [e, 0], Hm)[0] - gt.warp_homography(c - [e, 0], Hm)[0])[0],
                      (gt.warp_homography(c + [0, e], Hm)[0] - gt.warp_homography(c - [0, e], Hm)[0])[0]], 1) / (2 * e)
        s = math.sqrt(abs(np.linalg.det(J)))  # at the centre the Jacobian is R·s exactly
        assert 0.9 - 1e-6 < s < 1.1 + 1e-6
        assert abs(math.degrees(math.atan2(J[1, 0], J[0, 0]))) < 10 + 1e-6
        shift = gt.warp_homography(c, Hm)[0][0] - c[0]
        assert abs(shift[0]) <= 0.05 * 320 + 1e-6 and abs(shift[1]) <= 0.05 * 240 + 1e-6
        grid = np.stack(np.meshgrid(np.arange(0, 320, 8.0), np.arange(0, 240, 8.0)), -1).reshape(-1, 2)
        w, ok = gt.warp_homography(grid, Hm)
        inside = ok & (w[:, 0] >= 0) & (w[:, 0] <= 319) & (w[:, 1] >= 0) & (w[:, 1] <= 239)
        assert inside.mean() >= 0.55


def test_photometric_augment_keeps_geometry():
    rng = np.random.default_rng(1)
    img = np.zeros((60, 80, 3), np.uint8)
    img[20:40, 30:50] = 200
    out = pdata.photometric_augment(img, rng)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert out[25:35, 35:45].mean() > out[:10, :10].mean() + 50  # the bright square stays where it was


# ------------------------------------------------------------------------- pair cache + training

import shutil  # noqa: E402

from semcond_core.training.pairs_data import PairDataset, build_pair_cache, pair_table  # noqa: E402
from semcond_core.training.train import train  # noqa: E402

SYN = {"kind": "synthetic", "seeds": [7], "n_map": 12, "n_test": 0, "width": 256, "height": 192,
       "max_pairs": 6, "covisibility": [0.15, 0.95], "split": "train"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny data setup: one synthetic scene (depth pairs) + homographies of four of its frames."""
    base = tmp_path_factory.mktemp("train")
    cache = base / "cache"
    ds = pdata.load_synthetic_scene(cache, SyntheticSource(**{k: (tuple(v) if isinstance(v, list) else v)
                                                              for k, v in SYN.items()}), 7)
    photos = base / "photos"
    photos.mkdir()
    for im in ds.images[:4]:
        shutil.copy(im.image_path, photos / im.image_path.name)
    return base, cache, photos


def tiny_config(tiny, out: str, **train):
    base, cache, photos = tiny
    raw = {
        "out_dir": str(base / out),
        "data": {"cache_dir": str(cache), "top_k": 128, "num_keypoints": 96, "val_fraction": 0.25,
                 "sources": [SYN, {"kind": "homography", "images": str(photos), "pairs_per_image": 2,
                                   "long_edge": 256, "split": "auto"}]},
        "model": {"dim": 32, "layers": 2},
        "train": {"steps": 40, "batch_size": 4, "lr": 3e-3, "device": "cpu", "log_every": 10, "val_every": 20,
                  "checkpoint_every": 20, "seed": 3, **train},
    }
    return config_from_dict(raw)


def test_pair_cache_contents(tiny):
    cfg = tiny_config(tiny, "unused")
    info = build_pair_cache(cfg, progress=False, device="cpu")
    table = pair_table(info.path)
    kinds = [r["kind"] for r in table]
    assert kinds.count("homography") == 8 and kinds.count("depth") >= 3
    assert info.texture_dim == 64 and info.semantic_dim > 0 and info.top_k == 128
    assert sum(r["n_matches"] for r in table if r["kind"] == "depth") > 20
    # a second build with the same data settings reuses the file
    again = build_pair_cache(cfg, progress=False, device="cpu")
    assert again.path == info.path and again.build_seconds == 0.0

    full = PairDataset(info.path, num_keypoints=128)
    cut = PairDataset(info.path, num_keypoints=32)
    counts = {"correct": 0, "predicted": 0, "gt": 0}
    for k in range(len(full)):
        a, b = full[k], cut[k]
        n0, n1 = int(a["mask0"].sum()), int(a["mask1"].sum())
        assert a["desc_t0"].shape == (128, 64) and a["kpts0"].shape == (128, 2)
        assert (a["matches0"][n0:] == gt.IGNORE).all() and (a["matches1"][n1:] == gt.IGNORE).all()
        m0, m1 = a["matches0"], a["matches1"]
        i = torch.nonzero(m0 >= 0).flatten()
        assert (m1[m0[i]] == i).all()  # one-to-one, consistent both ways
        # cutting to the 32 best keypoints: partners beyond the cut become "unmatched"
        c0 = b["matches0"][: int(b["mask0"].sum())]
        ref = a["matches0"][: len(c0)].clone()
        ref[ref >= int(b["mask1"].sum())] = gt.UNMATCHED
        assert torch.equal(c0, ref)
        if table[k]["kind"] == "homography":
            d = {x: a[x][None] for x in a}
            sim = product_similarity(d["desc_t0"], d["desc_s0"], d["desc_t1"], d["desc_s1"])
            for key, v in match_counts(mutual_nearest(sim, d["mask0"], d["mask1"]), d["matches0"]).items():
                counts[key] += v
    # raw descriptors + GT indices line up: raw MNN is far better than chance (1/128)
    p, r = precision_recall(counts)
    assert p > 0.3 and r > 0.2
    full.close()
    cut.close()


def test_multiview_pairs_agree_with_exact_depth(tiny):
    """Cameras-only ground truth (LighterGlue candidates + epipolar check) on a scene whose exact depth is
    known: nearly every kept match must also be a match under the depth-based ground truth."""
    import h5py

    base, cache, _ = tiny
    ds = pdata.load_synthetic_scene(cache, SyntheticSource(**{k: (tuple(v) if isinstance(v, list) else v)
                                                              for k, v in SYN.items()}), 7)
    raw = {"out_dir": str(base / "mv"),
           "data": {"cache_dir": str(base / "cache_mv"), "top_k": 256, "num_keypoints": 256,
                    "sources": [{"kind": "multiview", "dataset": f"7scenes:{ds.root}", "max_gap": 1,
                                 "long_edge": 256, "split": "train"}]},
           "train": {"device": "cpu"}}
    info = build_pair_cache(config_from_dict(raw), progress=False, device="cpu")
    table = pair_table(info.path)
    assert len(table) == len(ds.images) - 1 and {r["kind"] for r in table} == {"multiview"}
    frames = {f"{Path(str(ds.root)).name}/{im.name}": im for im in ds.images}
    kept = agree = wrong = 0
    with h5py.File(info.path, "r") as h5:
        for r in table:
            g = h5["pairs"][r["key"]]
            im0, im1 = (h5["images"][g.attrs[k]] for k in ("image0", "image1"))
            f0, f1 = frames[im0.attrs["name"]], frames[im1.attrs["name"]]
            k0, k1 = im0["keypoints"][()], im1["keypoints"][()]
            T = gt.relative_pose(f0.cam_from_world.matrix, f1.cam_from_world.matrix)
            ref = gt.depth_matches(k0, k1, f0.load_depth(), f1.load_depth(), f0.camera.K, f1.camera.K, T)
            m0 = g["matches0"][()]
            i = np.flatnonzero(m0 >= 0)
            warped, _, _ = gt.warp_depth(k0[i], f0.load_depth(), f0.camera.K, f1.camera.K, T)
            err = np.linalg.norm(warped - k1[m0[i]], axis=1)
            kept += len(i)
            agree += int((err < 3.0).sum())
            labelled = ref.matches0[i] != gt.IGNORE
            wrong += int((labelled & (ref.matches0[i] != m0[i])).sum())
    # measured on this tiny 256x192 scene: 81 of 90 within 3 px of the depth warp, 6 contradict the depth
    # ground truth (errors along the epipolar line are what a cameras-only check cannot see)
    assert kept >= 50, kept
    assert agree / kept > 0.85 and wrong / kept < 0.1, (agree, wrong, kept)


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained(tiny):
    cfg = tiny_config(tiny, "run_loss")
    return cfg, train(cfg, progress=False)


def test_short_training_lowers_the_loss(trained):
    cfg, rep = trained
    assert rep.steps == 40 and rep.n_val_pairs == 2 and rep.n_train_pairs >= 9
    rows = _rows(Path(cfg.out_dir))
    tr = [r for r in rows if r["type"] == "train"]
    va = [r for r in rows if r["type"] == "val"]
    assert [r["step"] for r in tr] == [10, 20, 30, 40]
    assert tr[-1]["loss"] < 0.8 * tr[0]["loss"]
    assert va[0]["step"] == 0 and va[-1]["step"] == 40
    # (the validation loss need not fall: the identity init already starts at the raw similarity, and
    # with dim 32 < 64 input channels the projections are not isometries here — see test_reasoning.py)
    assert all(math.isfinite(r["val_loss"]) for r in va)
    assert len(tr[0]["layers"]) == 2
    out = Path(cfg.out_dir)
    for name in ("checkpoint.pt", "checkpoint_best.pt", "train_state.pt", "loss_curve.png", "report.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "report.json").read_text())["steps"] == 40
    assert math.isfinite(rep.seconds_per_step) and rep.raw_val_precision is not None
    # checkpoint_best.pt: the highest validation precision at the calibrated threshold, which it carries
    from semcond_core.checkpoint import read_checkpoint

    raw = next(r for r in rows if r["type"] == "raw")
    for r in va:
        assert "val_precision_at_min_score" in r
        if r["val_min_score"] is not None:
            assert r["val_correct_at_min_score"] >= raw["val_correct"]
    best = max(va, key=lambda r: (r["val_precision_at_min_score"], -r["step"]))
    extra = read_checkpoint(out / "checkpoint_best.pt")["extra"]
    assert extra["step"] == best["step"] and extra.get("min_score") == best["val_min_score"]
    assert rep.best["step"] == best["step"] and rep.best["min_score"] == best["val_min_score"]


def test_checkpoint_is_usable_by_the_conditioned_extractor(trained):
    from semcond_core.checkpoint import load_checkpoint
    from semcond_core.conditioned import ConditionedConfig, ConditionedExtractor

    _, rep = trained
    module, meta = load_checkpoint(rep.checkpoint)
    assert meta["extra"]["step"] == 40 and meta["identity"]["semantic"]["name"] == "efficientnet_lite0"
    ex = ConditionedExtractor(ConditionedConfig(extractor_options={"top_k": 64, "detection_threshold": 0.0},
                                                checkpoint=rep.checkpoint, device="cpu"))
    img = (np.random.default_rng(0).uniform(0, 255, (96, 128, 3))).astype(np.uint8)
    f = ex.extract(img)
    assert f.desc_texture.shape[1] == 32 and f.desc_semantic.shape[1] == 32 and len(f) > 0


def test_resume_continues_from_the_saved_step(tiny):
    from semcond_core.checkpoint import read_checkpoint
    from semcond_core.cli import main

    straight = train(tiny_config(tiny, "run_straight", steps=8, val_every=4, checkpoint_every=4), progress=False)
    # the same run through the CLI, interrupted at step 4 and resumed to 8
    cfg8 = tiny_config(tiny, "run_resumed", steps=4, val_every=4, checkpoint_every=4)
    yaml_path = Path(cfg8.out_dir).parent / "resumed.yaml"
    import yaml

    raw = cfg8.to_dict()
    yaml_path.write_text(yaml.safe_dump(raw))
    assert main(["train", str(yaml_path)]) == 0
    raw["train"]["steps"] = 8
    yaml_path.write_text(yaml.safe_dump(raw))
    assert main(["train", str(yaml_path), "--resume"]) == 0
    rep = json.loads((Path(cfg8.out_dir) / "report.json").read_text())
    assert rep["start_step"] == 4 and rep["steps"] == 8
    a = read_checkpoint(straight.checkpoint)["state_dict"]
    b = read_checkpoint(rep["checkpoint"])["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    steps = [r["step"] for r in _rows(Path(cfg8.out_dir)) if r["type"] == "train"]
    assert steps == [4, 8]  # each run logs its last step; nothing duplicated
    assert [r["step"] for r in _rows(Path(cfg8.out_dir)) if r["type"] == "val"] == [0, 4, 8]
    # changing a training setting other than the step count is refused
    raw["train"]["lr"] = 1e-2
    yaml_path.write_text(yaml.safe_dump(raw))
    assert main(["train", str(yaml_path), "--resume"]) == 2
    with pytest.raises(InputError, match="differs"):
        train(config_from_dict(raw), resume=True, progress=False)


def test_resume_without_state_is_an_error(tiny):
    with pytest.raises(CheckpointError, match="no training state"):
        train(tiny_config(tiny, "run_nothing", steps=2), resume=True, progress=False)


def test_same_code_trains_with_a_dinov2_backbone(tiny, tmp_path):
    """(xfeat, dinov2_vits14) with random ViT-S/14 weights at a small input size, bf16."""
    from semcond_core.checkpoint import input_identity, load_checkpoint
    from semcond_core.semantic import build_backbone
    from semcond_core.semantic.dinov2 import DinoVisionTransformer

    torch.manual_seed(0)
    vit = DinoVisionTransformer()
    torch.nn.init.normal_(vit.pos_embed, std=0.02)
    weights = tmp_path / "dinov2_random.pth"
    torch.save(vit.state_dict(), weights)
    base, cache, photos = tiny
    cfg = config_from_dict({
        "out_dir": str(tmp_path / "out"), "semantic": "dinov2_vits14", "semantic_weights": str(weights),
        "semantic_options": {"long_edge": 112},
        "data": {"cache_dir": str(tmp_path / "cache"), "top_k": 64, "val_fraction": 0.34,
                 "sources": [{"kind": "homography", "images": str(photos), "pairs_per_image": 1, "long_edge": 160}]},
        "model": {"dim": 32, "layers": 3},
        "train": {"steps": 4, "batch_size": 2, "device": "cpu", "precision": "bf16", "log_every": 2,
                  "val_every": 4, "checkpoint_every": 4},
    })
    rep = train(cfg, progress=False)
    assert rep.steps == 4 and math.isfinite(rep.train_loss) and rep.val_loss is not None
    module, meta = load_checkpoint(rep.checkpoint)
    assert module.config.semantic_dim == 384 and module.config.layers == 3
    assert meta["identity"]["semantic"]["name"] == "dinov2_vits14"
    bb = build_backbone("dinov2_vits14", weights=str(weights), long_edge=112)
    ident = dict(meta["identity"])
    load_checkpoint(rep.checkpoint, input_identity(ident["extractor"], bb))
    eff = build_backbone("efficientnet_lite0")
    with pytest.raises(CheckpointError, match="semantic"):
        load_checkpoint(rep.checkpoint, input_identity(ident["extractor"], eff))
