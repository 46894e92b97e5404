"""A per-image focal length pulled towards the shared one: a regularised bundle adjustment (issue #16).

COLMAP's bundle adjustment has no prior on intrinsics, and pyceres is not in the venv, so this is a small
bundle adjustment of its own (torch, float64, L-BFGS with a strong-Wolfe line search) on a converged
reconstruction with one shared SIMPLE_RADIAL camera, as the build makes it. Every image gets its own focal
length ``f_i`` (the distortion ``k`` stays shared), started at the shared ``f_s``, and the cost is

    Σ_obs ‖π(R_i X_j + t_i; f_i, k) − x_ij‖² (px²)  +  Σ_i ((f_i / f_s − 1) / σ)²

— reprojection errors at unit weight (≈ 1 px noise) plus a Gaussian prior of relative width ``σ`` on each
focal length around the shared value (``σ = None``: no prior, every focal length free; ``σ = 0``: tied, the
shared camera re-adjusted). Poses and points are free; the gauge is left free (the map is scored after a
similarity). :func:`focal_prior_sweep` runs a list of ``σ`` and scores each result against the ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchmarks.sfm_gt_consistency import cam_from_world_of

SIGMAS: tuple[float | None, ...] = (0.0, 0.01, 0.03, None)


@dataclass(frozen=True)
class FocalPriorConfig:
    """The optimiser: L-BFGS iterations and history."""

    max_iter: int = 1000
    history: int = 100
    tolerance: float = 1e-12


def _problem(rec):
    """Arrays of a reconstruction with one SIMPLE_RADIAL camera: image ids, R, t, points, observations."""
    ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    index = {iid: n for n, iid in enumerate(ids)}
    R, t = [], []
    for iid in ids:
        im = rec.images[iid]
        cfw = cam_from_world_of(im)
        M = np.asarray(cfw.matrix(), np.float64)
        R.append(M[:, :3])
        t.append(M[:, 3])
    pids = sorted(rec.points3D)
    X = np.array([rec.points3D[p].xyz for p in pids], np.float64)
    obs_img, obs_pt, obs_xy = [], [], []
    for n, p in enumerate(pids):
        for e in rec.points3D[p].track.elements:
            if e.image_id in index:
                obs_img.append(index[e.image_id])
                obs_pt.append(n)
                obs_xy.append(rec.images[e.image_id].points2D[e.point2D_idx].xy)
    return ids, np.array(R), np.array(t), X, np.array(obs_img), np.array(obs_pt), np.array(obs_xy, np.float64)


def _rodrigues(w):
    import torch

    theta = torch.sqrt((w * w).sum(-1, keepdim=True) + 1e-30)
    k = w / theta
    K = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    return torch.eye(3, dtype=w.dtype) + s * K + (1 - c) * (K @ K)


def adjust_with_focal_prior(rec, sigma: float | None, config: FocalPriorConfig = FocalPriorConfig()) -> dict:
    """Run the bundle adjustment of the module doc on ``rec`` (not modified): per-image focal lengths,
    poses (as 3×4 cam_from_world), the mean reprojection error (px) and the final cost."""
    import torch

    cams = list(rec.cameras.values())
    if len(cams) != 1 or cams[0].model.name != "SIMPLE_RADIAL":
        raise ValueError("adjust_with_focal_prior needs one shared SIMPLE_RADIAL camera")
    f_s, cx, cy, k0 = (float(v) for v in cams[0].params)
    ids, R0, t0, X0, oi, op, oxy = _problem(rec)
    n = len(ids)
    T = dict(dtype=torch.float64)
    R0t, oi_t, op_t, oxy_t = torch.tensor(R0, **T), torch.tensor(oi), torch.tensor(op), torch.tensor(oxy, **T)
    w = torch.zeros(n, 3, **T, requires_grad=True)
    t = torch.tensor(t0, **T).requires_grad_(True)
    X = torch.tensor(X0, **T).requires_grad_(True)
    logf = torch.zeros(1 if sigma == 0 else n, **T, requires_grad=True)   # f_i = f_s · exp(logf_i)
    k = torch.tensor([k0], **T, requires_grad=True)

    def residuals():
        R = _rodrigues(w) @ R0t
        Xc = torch.einsum("nij,nj->ni", R[oi_t], X[op_t]) + t[oi_t]
        uv = Xc[:, :2] / Xc[:, 2:3]
        radial = 1 + k * (uv * uv).sum(1, keepdim=True)
        f = f_s * torch.exp(logf if sigma == 0 else logf[oi_t])
        f = f.reshape(-1, 1) if sigma != 0 else f
        return uv * radial * f + torch.tensor([cx, cy], **T) - oxy_t

    def cost():
        c = (residuals() ** 2).sum()
        if sigma:
            c = c + (((torch.exp(logf) - 1) / sigma) ** 2).sum()
        return c

    opt = torch.optim.LBFGS([w, t, X, logf, k], lr=1, max_iter=config.max_iter, history_size=config.history,
                            tolerance_grad=config.tolerance, tolerance_change=config.tolerance,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        c = cost()
        c.backward()
        return c

    start = float(cost().detach())
    opt.step(closure)
    with torch.no_grad():
        res = residuals()
        err = torch.linalg.norm(res, dim=1)
        R = (_rodrigues(w) @ R0t).numpy()
        focals = (f_s * torch.exp(logf)).numpy()
    focals = np.repeat(focals, n) if sigma == 0 else focals
    return {"image_ids": ids, "focals": focals.tolist(), "k": float(k.detach()[0]),
            "cam_from_world": [np.c_[R[i], t.detach().numpy()[i]] for i in range(n)],
            "mean_reprojection_error": float(err.mean()), "cost_start": start, "cost_end": float(cost().detach())}


def result_reconstruction(rec, result: dict):
    """A pycolmap reconstruction (no points) of :func:`adjust_with_focal_prior`'s result: one SIMPLE_RADIAL
    camera per image with its focal length, the shared principal point and ``k``, and the adjusted poses."""
    import pycolmap

    c0 = next(iter(rec.cameras.values()))
    cx, cy = float(c0.params[1]), float(c0.params[2])
    out = pycolmap.Reconstruction()
    for iid, f, P in zip(result["image_ids"], result["focals"], result["cam_from_world"]):
        out.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=c0.width, height=c0.height,
                                                        params=[f, cx, cy, result["k"]], camera_id=iid))
        out.add_image_with_trivial_frame(pycolmap.Image(name=rec.images[iid].name, camera_id=iid, image_id=iid),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(P[:, :3]), P[:, 3]))
    return out


def focal_prior_sweep(rec, gt, sigmas=SIGMAS, config: FocalPriorConfig = FocalPriorConfig()) -> list[dict]:
    """:func:`adjust_with_focal_prior` for each ``σ``, scored against the posed dataset ``gt`` as
    ``sfm-accuracy`` scores a map, with the per-image focal errors."""
    from benchmarks.bench_sfm_accuracy import sfm_accuracy

    out = []
    for sigma in sigmas:
        r = adjust_with_focal_prior(rec, sigma, config)
        acc = sfm_accuracy(result_reconstruction(rec, r), gt).to_dict()
        f_gt = np.array([np.mean(np.diag(gt.by_name(rec.images[i].name).camera.K)[:2]) for i in r["image_ids"]])
        out.append({"sigma": sigma, "accuracy": acc,
                    "focal_vs_gt_per_image": [round(float(v), 5) for v in np.asarray(r["focals"]) / f_gt - 1],
                    "mean_reprojection_error": r["mean_reprojection_error"], "cost_start": r["cost_start"],
                    "cost_end": r["cost_end"]})
    return out
