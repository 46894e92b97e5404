"""The cameras of a map build: which images share one, what COLMAP starts from, what the map stores.

A calibrated camera (``PosedImage.camera_prior is None``) is used as given and kept fixed; images with
equal calibrations share it. A camera estimated from a prior (:mod:`semcond_core.camera_priors`) gets the
build's model (SIMPLE_RADIAL or RADIAL) and is shared by the images of one size with the same prior, or
is one per image (``per_image``). After SfM the map stores the refined cameras.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from .camera_priors import PRIOR_MODELS, CameraPrior, default_camera
from .types import CAMERA_MODELS, Camera

ESTIMATED = "estimated"
FIXED = "fixed"


@dataclass(frozen=True)
class BuildCamera:
    """One camera of a build: its starting value and, when it is estimated, the prior it came from."""

    camera: Camera
    prior: CameraPrior | None

    @property
    def estimated(self) -> bool:
        return self.prior is not None


def camera_ids_for(images: Sequence, model: str = "SIMPLE_RADIAL",
                   per_image: bool = False) -> tuple[list[BuildCamera], list[int]]:
    """Unique build cameras and the 1-based camera id of every image."""
    if model not in PRIOR_MODELS:
        raise ValueError(f"camera model for estimated intrinsics must be one of {', '.join(PRIOR_MODELS)}, "
                         f"got {model!r}")
    uniq: dict[tuple, int] = {}
    cams: list[BuildCamera] = []
    ids = []
    for idx, im in enumerate(images):
        prior = im.camera_prior
        if prior is None:
            key: tuple = (FIXED, im.camera)
            entry = BuildCamera(im.camera, None)
        else:
            c = prior.camera
            cam = default_camera(c.width, c.height, model, float(c.K[0, 0]))
            key = (ESTIMATED, idx) if per_image else (ESTIMATED, cam, prior.source)
            entry = BuildCamera(cam, prior)
        if key not in uniq:
            uniq[key] = len(cams) + 1
            cams.append(entry)
        ids.append(uniq[key])
    return cams, ids


def colmap_prior_cameras(cams: Sequence[BuildCamera]) -> list:
    """pycolmap cameras (ids 1..n) to start SfM from. Calibrated cameras and EXIF focal lengths are
    flagged ``has_prior_focal_length``; the default guess is not, so COLMAP verifies the pairs of one such
    camera with its shared-focal relative pose solver and estimates the focal length at registration."""
    from .colmap_glue import camera_to_pycolmap

    out = []
    for cid, bc in enumerate(cams, start=1):
        cc = camera_to_pycolmap(bc.camera, cid)
        cc.has_prior_focal_length = bool(bc.prior is None or bc.prior.has_prior_focal_length)
        out.append(cc)
    return out


def refined_cameras(rec, cams: Sequence[BuildCamera]) -> dict[int, Camera]:
    """Camera id → the reconstruction's (refined) camera, for every build camera."""
    from .mapbundle import camera_from_pycolmap

    return {cid: camera_from_pycolmap(rec.cameras[cid]) if cid in rec.cameras else bc.camera
            for cid, bc in enumerate(cams, start=1)}


def camera_summary(cid: int, camera: Camera, build: BuildCamera, two_view: dict | None = None,
                   calibration: dict | None = None) -> dict:
    """The ``map.yaml`` camera entry: id, model, size, params (+ how it was obtained: for an estimated camera
    its prior and the two-view focal-length check of
    :func:`~semcond_core.focal_estimation.two_view_focal_agreement`, for a calibrated one where the
    ``calibration`` came from)."""
    d = {"id": int(cid), **camera.to_dict(), "intrinsics": ESTIMATED if build.estimated else FIXED}
    if build.prior is not None:
        d["prior"] = {"source": build.prior.source, "params": list(build.camera.params)}
    elif calibration is not None:
        d["calibration"] = dict(calibration)
    if two_view is not None:
        d["two_view_focal"] = two_view
    return d


def focal_search_cameras(cams: Sequence[BuildCamera]) -> dict[int, tuple[int, int, tuple[float, float]]]:
    """Camera id → (W, H, principal point in COLMAP's convention) of the cameras whose focal length is a
    guess (estimated, no EXIF): the ones :func:`~semcond_core.focal_estimation.two_view_focal_estimates` checks."""
    out = {}
    for cid, bc in enumerate(cams, start=1):
        if bc.prior is not None and not bc.prior.has_prior_focal_length:
            K = bc.camera.K
            out[cid] = (bc.camera.width, bc.camera.height, (float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5))
    return out


def describe_camera(summary: dict) -> str:
    """One line: ``1: SIMPLE_RADIAL 640x480 f=525.1 cx=319.6 cy=239.4 k=0.0012 (estimated from f=768 ...)``."""
    cam = Camera.from_dict(summary)
    names = CAMERA_MODELS[cam.model]
    vals = " ".join(f"{n}={v:.6g}" if n.startswith(("k", "p")) else f"{n}={v:.2f}"
                    for n, v in zip(names, cam.params))
    line = f"{summary.get('id', '?')}: {cam.model} {cam.width}x{cam.height} {vals}"
    prior = summary.get("prior")
    if summary.get("intrinsics") == ESTIMATED and prior:
        f0 = float(prior["params"][0])
        line += f" (estimated by SfM from a prior f={f0:.2f} [{prior['source']}], {cam.K[0, 0] / f0 - 1:+.1%})"
        check = summary.get("two_view_focal")
        if check:
            verdict = "agrees" if check.get("agrees") else "DISAGREES: the reconstruction may be wrong"
            line += (f"; two-view self-calibration f={float(check['focal']):.2f} from {check['pairs']} pairs, "
                     f"SfM {float(check['sfm_vs_two_view']):+.1%} ({verdict})")
    else:
        source = (summary.get("calibration") or {}).get("source")
        line += f" (fixed: calibrated, {source})" if source else " (fixed)"
    return line
