"""Intrinsics priors for images without a calibration: EXIF focal length, else COLMAP's default.

A prior is only a starting point: :func:`~semcond_core.mapping.build_map` refines the focal length and
radial distortion of every prior camera in bundle adjustment (a calibrated camera, e.g. from
``intrinsics.txt``, stays fixed). Order of preference, as COLMAP's feature extractor does it:

1. EXIF ``FocalLengthIn35mmFilm``: ``f_px = f35 · max(W, H) / 36`` (36 mm is the long side of the 35 mm
   frame);
2. EXIF ``FocalLength`` (mm) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` (sensor
   pixels per unit), rescaled from ``ExifImageWidth`` to the image's actual width when it was resized;
3. no usable EXIF: ``f = 1.2 · max(W, H)`` (COLMAP's prior), marked as *not* a focal-length prior, so that
   two-view geometry is estimated uncalibrated and registration may re-estimate the focal length.

The principal point is the image centre and the distortion starts at 0.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from .types import Camera

log = logging.getLogger(__name__)

DEFAULT_FOCAL_FACTOR = 1.2       # COLMAP's prior: f = 1.2 · max(W, H)
FULL_FRAME_WIDTH_MM = 36.0
PRIOR_MODELS = ("SIMPLE_RADIAL", "RADIAL")
SOURCE_DEFAULT = "default"           # 1.2 · max(W, H)
SOURCE_EXIF_35MM = "exif_35mm"
SOURCE_EXIF_FOCAL_PLANE = "exif_focal_plane"

# EXIF tags (Exif IFD 0x8769)
_EXIF_IFD = 0x8769
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_X_RES = 0xA20E
_FOCAL_PLANE_UNIT = 0xA210
_EXIF_IMAGE_WIDTH = 0xA002
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}   # inch, cm, mm, µm


@dataclass(frozen=True)
class CameraPrior:
    """A starting camera for SfM and where its focal length came from.

    ``has_prior_focal_length``: True when the focal length was read from EXIF (COLMAP then trusts it
    as a calibrated starting point); False for the default guess."""

    camera: Camera
    source: str
    has_prior_focal_length: bool

    def to_dict(self) -> dict:
        return {"source": self.source, "has_prior_focal_length": self.has_prior_focal_length,
                **self.camera.to_dict()}


def exif_focal_px(path: str | Path, width: int, height: int) -> tuple[float, str] | None:
    """(focal length in pixels, source) from the image's EXIF, or None when it has no usable focal."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(_EXIF_IFD) if exif else {}
    except Exception as err:  # unreadable EXIF is the same as none: the prior falls back to the default
        log.debug("no EXIF in %s (%s)", path, err)
        return None
    tags = {**dict(exif or {}), **dict(sub or {})}
    long_side = float(max(width, height))
    f35 = _positive(tags.get(_FOCAL_35MM))
    if f35 is not None:
        return f35 * long_side / FULL_FRAME_WIDTH_MM, SOURCE_EXIF_35MM
    f_mm = _positive(tags.get(_FOCAL_LENGTH))
    res = _positive(tags.get(_FOCAL_PLANE_X_RES))
    unit = _UNIT_MM.get(int(tags.get(_FOCAL_PLANE_UNIT, 2) or 2))
    if f_mm is not None and res is not None and unit is not None:
        f_px = f_mm * res / unit
        exif_w = _positive(tags.get(_EXIF_IMAGE_WIDTH))
        if exif_w is not None and exif_w != width:
            f_px *= width / exif_w
        return f_px, SOURCE_EXIF_FOCAL_PLANE
    return None


def _positive(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if x > 0 and x == x and x != float("inf") else None


def default_camera(width: int, height: int, model: str = "SIMPLE_RADIAL",
                   focal: float | None = None) -> Camera:
    """A ``model`` camera with focal ``focal`` (default 1.2·max(W, H)) at the image centre, no distortion."""
    if model not in PRIOR_MODELS:
        raise ValueError(f"prior camera model must be one of {', '.join(PRIOR_MODELS)}, got {model!r}")
    f = float(focal) if focal is not None else DEFAULT_FOCAL_FACTOR * max(width, height)
    extra = (0.0,) if model == "SIMPLE_RADIAL" else (0.0, 0.0)
    return Camera(model, int(width), int(height), (f, (width - 1) / 2, (height - 1) / 2, *extra))


def prior_camera(path: str | Path | None, width: int, height: int, model: str = "SIMPLE_RADIAL") -> CameraPrior:
    """The :class:`CameraPrior` of one image (EXIF when present, else COLMAP's default)."""
    found = exif_focal_px(path, width, height) if path is not None else None
    if found is None:
        return CameraPrior(default_camera(width, height, model), SOURCE_DEFAULT, False)
    f, source = found
    return CameraPrior(default_camera(width, height, model, f), source, True)


def withhold_calibration(dataset, model: str = "SIMPLE_RADIAL", keep_poses: bool = False):
    """The same images with their intrinsics replaced by :func:`prior_camera` (and, unless
    ``keep_poses``, no poses): what a user without calibration has. For benchmarks and tests."""
    from .datasets.base import Dataset

    images = []
    for im in dataset.images:
        prior = prior_camera(im.image_path, im.camera.width, im.camera.height, model)
        images.append(replace(im, camera=prior.camera, camera_prior=prior,
                              cam_from_world=im.cam_from_world if keep_poses else None))
    return Dataset(dataset.kind, dataset.root, tuple(images), dataset.splits)
