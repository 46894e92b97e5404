"""Does a calibrated camera (a CameraInfo) agree with the map's camera *estimated* by SfM?

A map built by SfM from uncalibrated images stores the camera SfM estimated (``map.yaml``: ``intrinsics:
estimated``), in a square-pixel model. A query localized with another, independent calibration against that
map is measurably worse than with the map's own camera (Strecha, fern: 1.8–3.5× the error of a map made with
the true poses and camera, README "Localizing against an aligned SfM map"), because the map's points were fitted
to the estimated camera. :func:`estimated_camera_mismatch` measures how far the two cameras put the same rays
apart on the image (:func:`pixel_difference`) and, above :attr:`CameraAgreementConfig.max_pixel_difference`,
returns one line for the log that names the cure: ``semcond map align MAP --to POSES --refine --camera FILE``
(or a map built with ``--intrinsics FILE``). A calibrated map camera (``intrinsics: fixed``) is not checked:
a CameraInfo that differs from a calibration is the user's choice.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from .types import Camera


@dataclass(frozen=True)
class CameraAgreementConfig:
    #: largest displacement (px, over a grid on the image) between where the two cameras put the same ray
    #: before the CameraInfo counts as a different camera from the map's estimate
    max_pixel_difference: float = 1.0
    grid: int = 9          # grid points per image side


def pixel_difference(a: Camera, b: Camera, grid: int = 9) -> float:
    """Largest displacement (px) of a ``grid``×``grid`` set of pixels of ``a`` when their rays are projected
    with ``b`` (cameras of the same size)."""
    xs = np.linspace(0, a.width - 1, grid)
    ys = np.linspace(0, a.height - 1, grid)
    px = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    rays = np.concatenate([a.unproject(px), np.ones((len(px), 1))], 1)
    return float(np.max(np.linalg.norm(b.project(rays) - px, axis=1)))


def map_camera_entry(meta: Mapping[str, Any], camera: Camera) -> Mapping[str, Any] | None:
    """The ``map.yaml`` camera entry describing ``camera`` (same model, size and params), if any."""
    cams: Sequence = meta.get("cameras") or []
    for c in cams:
        try:
            cam = Camera.from_dict(c)
        except (KeyError, TypeError, ValueError):
            continue
        if (cam.model, cam.width, cam.height) == (camera.model, camera.width, camera.height) and \
                np.allclose(cam.params, camera.params, rtol=1e-6, atol=1e-6):
            return c
    return None


def estimated_camera_mismatch(meta: Mapping[str, Any], map_camera: Camera, info_camera: Camera,
                              config: CameraAgreementConfig = CameraAgreementConfig()) -> str | None:
    """One log line when ``info_camera`` (a CameraInfo) differs materially from the map's camera ``map_camera``
    (compared at the CameraInfo's size) and that camera was estimated by SfM; else None."""
    from .camera_check import camera_for_image
    from .datasets.bag import ConversionError

    entry = map_camera_entry(meta, map_camera)
    if entry is None or entry.get("intrinsics") != "estimated":
        return None
    try:
        map_camera = camera_for_image(map_camera, info_camera.width, info_camera.height)
    except ConversionError:      # another aspect ratio: the camera selection refuses it anyway
        return None
    diff = pixel_difference(map_camera, info_camera, config.grid)
    if diff <= config.max_pixel_difference:
        return None
    K, Ki = map_camera.K, info_camera.K
    return (f"the camera_info's intrinsics (fx={Ki[0, 0]:.1f} fy={Ki[1, 1]:.1f} cx={Ki[0, 2]:.1f} cy={Ki[1, 2]:.1f}) "
            f"differ from the map's camera by up to {diff:.1f} px, and the map was built with a camera estimated by "
            f"SfM (f={K[0, 0]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f}): poses are less accurate than the map allows; "
            "give the map this calibration with `semcond map align MAP --to POSES --refine --camera FILE` (or "
            "build it with `--intrinsics FILE`), or stop publishing camera_info to use the map's camera")
