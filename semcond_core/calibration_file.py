"""A camera calibration read from a file, for ``map build --intrinsics FILE`` and ``map align --camera FILE``.

Three formats, told apart by their content:

* ``intrinsics.txt`` — one line ``fx fy cx cy width height`` (OpenCV pixel convention), what a folder or
  7-Scenes dataset holds (:func:`~semcond_core.datasets.base.read_intrinsics_file`);
* a COLMAP ``cameras.txt`` — lines ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS…`` (COLMAP's pixel convention,
  converted); one camera, or several identical ones;
* a ROS CameraInfo YAML as ``camera_calibration`` writes it (``image_width``, ``image_height``,
  ``camera_matrix.data``, ``distortion_model``, ``distortion_coefficients.data``; ``plumb_bob`` with k3 = 0
  or no distortion), or with a CameraInfo message's own field names (``width``, ``height``, ``k``, ``d``).

A calibration is for images of its size: :func:`with_calibration` refuses a dataset with images of
another size, and ``map align --camera`` a map whose cameras are all of another size.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import DatasetError
from .types import CAMERA_MODELS, Camera

log = logging.getLogger(__name__)

FORMAT_INTRINSICS = "intrinsics.txt"
FORMAT_COLMAP = "colmap cameras.txt"
FORMAT_CAMERA_INFO = "ros camera_info yaml"


@dataclass(frozen=True)
class Calibration:
    """A calibrated camera and the file it came from."""

    camera: Camera
    path: str
    format: str

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    def record(self, set_by: str) -> dict:
        """The ``calibration`` entry of a ``map.yaml`` camera: where the fixed intrinsics came from."""
        return {"source": self.path, "format": self.format, "set_by": set_by,
                "set_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def read_calibration_file(path: str | Path) -> Calibration:
    """The :class:`Calibration` in ``path`` (any of the module's formats); :class:`DatasetError` otherwise."""
    from .datasets.base import data_lines, read_intrinsics_file

    p = Path(path).expanduser()
    if not p.is_file():
        raise DatasetError(f"calibration file {p} does not exist")
    lines = data_lines(p)
    if not lines:
        raise DatasetError(f"calibration file {p} is empty")
    first = lines[0][1].split()
    if len(first) >= 4 and first[0].isdigit() and first[1].replace("_", "").isalpha():  # CAMERA_ID MODEL ...
        return Calibration(_read_colmap_cameras(p, lines), str(p.resolve()), FORMAT_COLMAP)
    if ":" in lines[0][1]:
        return Calibration(_read_camera_info_yaml(p), str(p.resolve()), FORMAT_CAMERA_INFO)
    return Calibration(read_intrinsics_file(p), str(p.resolve()), FORMAT_INTRINSICS)


def _read_colmap_cameras(path: Path, lines: list[tuple[int, str]]) -> Camera:
    import pycolmap

    from .colmap_glue import camera_from_pycolmap

    cams = []
    for line_no, line in lines:
        tok = line.split()
        if len(tok) >= 4 and tok[1].replace("_", "").isalpha() and tok[1] not in CAMERA_MODELS:
            raise DatasetError(f"{path}, line {line_no}: camera model {tok[1]} is not supported; use one of "
                               f"{', '.join(CAMERA_MODELS)} (undistort images of other models first)")
        if len(tok) < 4 or tok[1] not in CAMERA_MODELS:
            raise DatasetError(f"{path}, line {line_no}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...' with "
                               f"MODEL one of {', '.join(CAMERA_MODELS)}, got {line.strip()!r}")
        try:
            w, h, params = int(tok[2]), int(tok[3]), [float(v) for v in tok[4:]]
        except ValueError:
            raise DatasetError(f"{path}, line {line_no}: expected numbers after the model, got {line.strip()!r}") \
                from None
        if len(params) != len(CAMERA_MODELS[tok[1]]) or w <= 0 or h <= 0 or not np.all(np.isfinite(params)):
            raise DatasetError(f"{path}, line {line_no}: a {tok[1]} camera takes a positive size and "
                               f"{len(CAMERA_MODELS[tok[1]])} finite params ({' '.join(CAMERA_MODELS[tok[1]])})")
        cams.append(camera_from_pycolmap(pycolmap.Camera(model=tok[1], width=w, height=h, params=params)))
    if any(c != cams[0] for c in cams[1:]):
        raise DatasetError(f"{path} holds {len(cams)} different cameras; give the one calibration of the map's "
                           "camera (one line)")
    _check_focal(path, cams[0])
    return cams[0]


def _read_camera_info_yaml(path: Path) -> Camera:
    import yaml

    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path} is neither 'fx fy cx cy width height', a COLMAP cameras.txt line nor a "
                           f"CameraInfo YAML ({' '.join(str(err).split())[:200]})") from None
    if not isinstance(doc, Mapping):
        raise DatasetError(f"{path}: expected a CameraInfo YAML mapping (image_width, image_height, camera_matrix, "
                           "distortion_model, distortion_coefficients)")
    try:
        w = int(_first(doc, "image_width", "width"))
        h = int(_first(doc, "image_height", "height"))
        K = np.asarray(_matrix(_first(doc, "camera_matrix", "k")), np.float64)
        D = np.asarray(_matrix(doc.get("distortion_coefficients", doc.get("d", []))) or [], np.float64)
    except (KeyError, TypeError, ValueError) as err:
        raise DatasetError(f"{path}: not a CameraInfo calibration ({err})") from None
    if K.size != 9 or not np.all(np.isfinite(K)) or (D.size and not np.all(np.isfinite(D))) or w <= 0 or h <= 0:
        raise DatasetError(f"{path}: camera_matrix must be 9 finite numbers and the size positive")
    model = str(doc.get("distortion_model") or "plumb_bob")
    if np.any(D != 0) and model != "plumb_bob":
        raise DatasetError(f"{path}: distortion model {model!r} is not supported (plumb_bob with k1 k2 p1 p2, "
                           "or no distortion)")
    if D.size > 4 and np.any(D[4:] != 0):
        raise DatasetError(f"{path}: plumb_bob k3 = {D[4]:g} is not supported (only k1 k2 p1 p2)")
    cam = Camera.from_K(K.reshape(3, 3) / K.reshape(3, 3)[2, 2], w, h, D[:4] if D.size else None)
    _check_focal(path, cam)
    return cam


def _first(doc: Mapping[str, Any], *keys: str) -> Any:
    for k in keys:
        if k in doc:
            return doc[k]
    raise KeyError(f"no {' / '.join(keys)}")


def _matrix(v: Any) -> list[float]:
    """``{rows, cols, data}`` (camera_calibration) or a flat list (a CameraInfo message)."""
    data = v.get("data") if isinstance(v, Mapping) else v
    return [float(x) for x in data]


def _check_focal(path: Path, cam: Camera) -> None:
    K = cam.K
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetError(f"{path}: focal lengths must be positive (fx={K[0, 0]:g}, fy={K[1, 1]:g})")


def with_calibration(dataset, calibration: Calibration):
    """``dataset`` with every image's camera set to ``calibration`` (fixed, no prior): what
    ``map build --intrinsics FILE`` builds from. An image of another size is a :class:`DatasetError`."""
    from .datasets.base import Dataset

    w, h = calibration.size
    for im in dataset.images:
        if (im.camera.width, im.camera.height) != (w, h):
            raise DatasetError(f"calibration {calibration.path} is for {w}x{h} images but image {im.name!r} of "
                               f"{dataset.kind}:{dataset.root} is {im.camera.width}x{im.camera.height}")
    images = tuple(replace(im, camera=calibration.camera, camera_prior=None) for im in dataset.images)
    log.info("intrinsics from %s (%s) for all %d images, kept fixed", calibration.path, calibration.format,
             len(images))
    return Dataset(dataset.kind, dataset.root, images, dataset.splits)
