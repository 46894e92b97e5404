"""hloc-style localization results files.

One query per line: ``name qw qx qy qz tx ty tz`` with the pose ``cam_from_world`` and a (w, x, y, z)
quaternion, exactly what hloc writes and its evaluation scripts read. Blank lines and lines
starting with ``#`` are ignored. Image names must not contain whitespace.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Mapping

import numpy as np

from .datasets.base import data_lines
from .errors import DatasetError, InputError
from .types import Pose

log = logging.getLogger(__name__)


def write_results(path: str | Path, poses: Mapping[str, Pose], header: str | None = None) -> None:
    """Write ``poses`` (name → cam_from_world) as an hloc results file; parent folders are created.

    ``header`` (optional) is written as ``#`` comment lines first.
    """
    path = Path(path)
    lines = []
    if header:
        lines += [f"# {h}" for h in header.splitlines()]
    for name, pose in poses.items():
        if not name or any(c.isspace() for c in name):
            raise InputError(f"image name {name!r} cannot be written to a results file (empty or has whitespace)")
        q, t = pose.qvec, pose.t
        lines.append(" ".join([name, *(repr(float(v)) for v in q), *(repr(float(v)) for v in t)]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    log.debug("wrote %d poses to %s", len(poses), path)


def read_results(path: str | Path) -> dict[str, Pose]:
    """Read an hloc results file into name → cam_from_world.

    Raises :class:`DatasetError` naming the file and line for a malformed line or a repeated name, and
    naming the file when it cannot be read (missing, not text).
    """
    path = Path(path)
    poses: dict[str, Pose] = {}
    for lineno, raw in data_lines(path):
        line = raw.strip()
        fields = line.split()
        where = f"{path}:{lineno}"
        if len(fields) != 8:
            raise DatasetError(
                f"{where}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(fields)}: {line[:80]!r}")
        name = fields[0]
        try:
            vals = np.array([float(v) for v in fields[1:]], dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{where}: non-numeric pose value in {line[:80]!r}") from None
        if not np.all(np.isfinite(vals)):
            raise DatasetError(f"{where}: non-finite pose value in {line[:80]!r}")
        qn = np.linalg.norm(vals[:4])
        if qn < 1e-8:
            raise DatasetError(f"{where}: zero quaternion for {name!r}")
        if abs(qn - 1.0) > 1e-3:
            log.warning("%s: quaternion of %s has norm %.4f; normalising", where, name, qn)
        if name in poses:
            raise DatasetError(f"{where}: image {name!r} appears twice")
        poses[name] = Pose.from_qt(vals[:4], vals[4:])
    return poses


# ------------------------------------------------------------------ sidecars written next to a results file
# ``RESULTS.cov``: ``name c00 c01 … c55`` — the published 6×6 covariance (ROS order x y z rx ry rz of
# world_from_camera, map frame), row-major. ``RESULTS.failures``: ``name reason…`` for every frame that
# was not localized. Both are optional; hloc tools ignore them.

def covariance_path(results: str | Path) -> Path:
    return Path(str(results) + ".cov")


def failures_path(results: str | Path) -> Path:
    return Path(str(results) + ".failures")


def write_covariances(path: str | Path, covariances: Mapping[str, np.ndarray]) -> None:
    """Write name → 6×6 covariance, one row per image (see the section comment)."""
    lines = []
    for name, cov in covariances.items():
        c = np.asarray(cov, dtype=np.float64)
        if c.shape != (6, 6):
            raise InputError(f"covariance of {name!r} must be 6x6, got {c.shape}")
        lines.append(" ".join([name, *(repr(float(v)) for v in c.ravel())]))
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def read_covariances(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``.cov`` sidecar; a malformed line is a :class:`DatasetError` naming file and line."""
    out: dict[str, np.ndarray] = {}
    for lineno, raw in data_lines(Path(path)):
        fields = raw.split()
        if len(fields) != 37:
            raise DatasetError(f"{path}:{lineno}: expected 'name' + 36 covariance values, got {len(fields)} fields")
        try:
            out[fields[0]] = np.array([float(v) for v in fields[1:]], dtype=np.float64).reshape(6, 6)
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: non-numeric covariance value") from None
    return out


def write_failures(path: str | Path, reasons: Mapping[str, str]) -> None:
    lines = [f"{name} {' '.join(str(r).split()) or 'not localized'}" for name, r in reasons.items()]
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def read_failures(path: str | Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for _, raw in data_lines(Path(path)):
        name, _, reason = raw.strip().partition(" ")
        out[name] = reason
    return out
