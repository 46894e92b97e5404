"""Give a built map a calibrated camera after the fact (``map align --refine --camera FILE``).

An SfM map's camera is an estimate in the build's model (SIMPLE_RADIAL: square pixels); a camera calibrated
on its own may not be representable in it (Strecha: fx ≠ fy, the principal point 5 px off-centre). Queries
localized with that calibration against the estimated map are 1.8–3.5× worse than against a map
triangulated with the true poses and camera, while the same map given the calibration and re-triangulated
under the known poses is as good (README, Accuracy). :func:`target_cameras` picks the map's cameras the
calibration is for (same image size; none → :class:`InputError`, before anything is written) and
:func:`set_calibration` sets them, in the reconstruction and in ``map.yaml``: ``intrinsics: fixed`` with a
``calibration`` record (file, format, when) and the estimate it replaced (``estimated_before``).
:func:`~semcond_core.alignment.align_map` then holds them fixed in the known-pose refinement and
re-triangulates the points under the known poses.
"""
from __future__ import annotations

import logging

from .errors import InputError
from .sfm_cameras import ESTIMATED, FIXED

log = logging.getLogger(__name__)

SET_BY_ALIGN = "map align --camera"


def target_cameras(meta: dict, calibration) -> tuple[int, ...]:
    """Ids of the map's cameras (``map.yaml``) with the calibration's image size; :class:`InputError` if none."""
    cams = [c for c in meta.get("cameras") or [] if isinstance(c, dict) and "id" in c]
    w, h = calibration.size
    ids = tuple(int(c["id"]) for c in cams if (int(c.get("width", -1)), int(c.get("height", -1))) == (w, h))
    if not ids:
        sizes = sorted({f"{c.get('width')}x{c.get('height')}" for c in cams})
        raise InputError(f"calibration {calibration.path} is for {w}x{h} images but the map's images are "
                         f"{', '.join(sizes) or 'of no known size'}: it is not this map's camera (map unchanged)")
    return ids


def set_calibration(rec, meta: dict, camera_ids: tuple[int, ...], calibration) -> None:
    """Set cameras ``camera_ids`` of ``rec`` (pycolmap, in place) and of ``meta['cameras']`` to the calibration,
    marked fixed (so that refinement keeps them) with where it came from."""
    from .colmap_glue import camera_to_pycolmap

    record = calibration.record(SET_BY_ALIGN)
    for c in meta["cameras"]:
        cid = int(c["id"])
        if cid not in camera_ids:
            continue
        if cid in rec.cameras:
            rec.cameras[cid] = camera_to_pycolmap(calibration.camera, cid)
        if c.get("intrinsics") == ESTIMATED:
            c["estimated_before"] = {"model": c["model"], "params": list(c["params"])}
        c.update(model=calibration.camera.model, params=list(calibration.camera.params), intrinsics=FIXED,
                 calibration=record)
        log.info("camera %d set to the calibration in %s (%s): %s %s", cid, calibration.path, calibration.format,
                 calibration.camera.model, list(calibration.camera.params))
