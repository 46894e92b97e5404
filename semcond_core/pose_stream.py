"""A stream of timestamped poses (motion capture, odometry) and the pose it gives at an image's stamp.

A pose topic runs at its own rate (mocap 100–300 Hz, odometry 20–100 Hz) and never shares stamps with the
camera. The pose at an image stamp ``t`` (plus a clock offset) is interpolated between the two samples that
bracket it: the position linearly, the rotation along the shortest arc (slerp, through
:func:`~semcond_core.motion.so3_log` / :func:`~semcond_core.motion.so3_exp`). A stamp outside the stream, or
between samples further apart than ``max_gap``, gets no pose: it is a dropout, and a pose guessed across it
would be a wrong one. The stream's poses are of a *body* (the message's child frame); ``body_from_camera``
(the camera in that body, e.g. from the bag's ``/tf_static``) turns them into camera poses.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .motion import so3_exp, so3_log
from .types import Pose

#: why a stamp got no pose
BEFORE_STREAM = "before the first pose"
AFTER_STREAM = "after the last pose"
GAP = "in a gap between poses"


@dataclass(frozen=True)
class PoseStream:
    """``world_from_body`` poses at strictly increasing stamps (ns): ``rotations`` N×3×3, ``positions`` N×3."""

    stamps_ns: np.ndarray
    rotations: np.ndarray
    positions: np.ndarray
    frame_id: str = ""          # the world frame the poses are in (header.frame_id)
    body_frame: str = ""        # the frame they are the pose of (child_frame_id), "" when the message has none

    @classmethod
    def from_samples(cls, stamps_ns, rotations, positions, frame_id: str = "", body_frame: str = "") -> "PoseStream":
        """Sort by stamp; a stamp given twice keeps its last sample (a republished pose)."""
        stamps = np.asarray(stamps_ns, np.int64).reshape(-1)
        R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
        p = np.asarray(positions, np.float64).reshape(-1, 3)
        if not (len(stamps) == len(R) == len(p)):
            raise ValueError("stamps, rotations and positions must have one entry per sample")
        if not len(stamps):
            raise InputError("the pose stream is empty")
        order = np.argsort(stamps, kind="stable")
        stamps, R, p = stamps[order], R[order], p[order]
        last = np.append(stamps[1:] != stamps[:-1], True)
        return cls(stamps[last], R[last], p[last], frame_id, body_frame)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def world_from_body(self, stamp_ns: int, max_gap_ns: int) -> tuple[Pose | None, str]:
        """The interpolated ``world_from_body`` at ``stamp_ns`` and "" — or None and why not."""
        s = self.stamps_ns
        if stamp_ns < s[0]:
            return None, BEFORE_STREAM
        if stamp_ns > s[-1]:
            return None, AFTER_STREAM
        j = int(np.searchsorted(s, stamp_ns, side="left"))
        if s[j] == stamp_ns:
            return Pose(self.rotations[j], self.positions[j]), ""
        i = j - 1
        if s[j] - s[i] > max_gap_ns:
            return None, GAP
        f = float(stamp_ns - s[i]) / float(s[j] - s[i])
        R0, R1 = self.rotations[i], self.rotations[j]
        R = so3_exp(f * so3_log(R1 @ R0.T)) @ R0
        return Pose(R, (1.0 - f) * self.positions[i] + f * self.positions[j]), ""

    def camera_poses(self, stamps_ns, body_from_camera: Pose, offset_ns: int = 0,
                     max_gap_ns: int = 100_000_000) -> tuple[list[Pose | None], Counter]:
        """``cam_from_world`` of a camera mounted at ``body_from_camera`` at each image stamp (+ ``offset_ns``,
        the pose clock minus the image clock), and a count of the stamps without one by reason."""
        out: list[Pose | None] = []
        missing: Counter = Counter()
        for t in stamps_ns:
            wfb, why = self.world_from_body(int(t) + int(offset_ns), int(max_gap_ns))
            if wfb is None:
                missing[why] += 1
                out.append(None)
            else:
                out.append((wfb @ body_from_camera).inverse())
        return out, missing


def describe_missing(missing: Counter, total: int) -> str:
    """``"3 of 40 images: 2 before the first pose, 1 in a gap between poses"``."""
    parts = ", ".join(f"{n} {why}" for why, n in sorted(missing.items(), key=lambda kv: -kv[1]))
    return f"{sum(missing.values())} of {total} images: {parts}"
