"""Motion gating of published poses with the tracking prior (ROS-free; the node wires it in).

A localized pose that the camera could not have reached from the last accepted pose in the time
elapsed (``max_speed_mps``, ``max_angular_dps`` plus a small slack for localization noise) is *held
back*, not published. It is published only when ``confirm_frames`` consecutive held poses agree with
each other under the same motion model — a real relocation (the robot was carried or the previous
fix was wrong) — and then it replaces the prior. :meth:`PoseGate.reset` (the node's ``relocalize``
service) forgets the prior, so the next localized pose is accepted at once. Time is the images'
stamps, so replaying a bag gates exactly as the live camera would.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

from .types import Pose
from .verification import pose_distance

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GateConfig:
    enabled: bool = True
    max_speed_mps: float = 2.0        # hand-held camera / wheeled robot
    max_angular_dps: float = 120.0
    slack_m: float = 0.15             # allowed on top of the motion bound (localization noise)
    slack_deg: float = 5.0
    confirm_frames: int = 3           # consecutive mutually consistent poses that confirm a relocation

    def __post_init__(self) -> None:
        if self.max_speed_mps <= 0 or self.max_angular_dps <= 0:
            raise ValueError("GateConfig: max_speed_mps and max_angular_dps must be > 0")
        if self.slack_m < 0 or self.slack_deg < 0:
            raise ValueError("GateConfig: slack_m and slack_deg must be ≥ 0")
        if int(self.confirm_frames) < 1:
            raise ValueError(f"GateConfig.confirm_frames must be ≥ 1, got {self.confirm_frames}")


@dataclass(frozen=True)
class GateDecision:
    """``publish``: send the pose. ``state``: first | consistent | held | relocated | off."""

    publish: bool
    state: str
    reason: str = ""
    pending: int = 0


class PoseGate:
    """Tracking-prior gate: :meth:`update` per localized frame, :meth:`reset` on relocalize."""

    def __init__(self, config: GateConfig = GateConfig()) -> None:
        self.config = config
        self._prior: tuple[Pose, float] | None = None
        self._pending: list[tuple[Pose, float]] = []

    @property
    def prior(self) -> Pose | None:
        return None if self._prior is None else self._prior[0]

    def reset(self) -> None:
        self._prior = None
        self._pending = []

    def _consistent(self, a: tuple[Pose, float], b: tuple[Pose, float]) -> tuple[bool, str]:
        cfg = self.config
        dt = abs(b[1] - a[1])
        dist, ang = pose_distance(a[0], b[0])
        lim_m = cfg.max_speed_mps * dt + cfg.slack_m
        lim_deg = cfg.max_angular_dps * dt + cfg.slack_deg
        ok = dist <= lim_m and ang <= lim_deg
        return ok, f"moved {dist:.2f} m / {ang:.1f} deg in {dt:.2f} s (limit {lim_m:.2f} m / {lim_deg:.1f} deg)"

    def update(self, pose: Pose, stamp_s: float) -> GateDecision:
        """Decide on a localized ``pose`` of the image stamped ``stamp_s`` (seconds)."""
        cur = (pose, float(stamp_s))
        if not self.config.enabled:
            self._prior = cur
            return GateDecision(True, "off")
        if self._prior is None:
            self._prior, self._pending = cur, []
            return GateDecision(True, "first")
        ok, why = self._consistent(self._prior, cur)
        if ok:
            self._prior, self._pending = cur, []
            return GateDecision(True, "consistent")
        if self._pending and self._consistent(self._pending[-1], cur)[0]:
            self._pending.append(cur)
        else:
            self._pending = [cur]
        if len(self._pending) >= self.config.confirm_frames:
            n = len(self._pending)
            self._prior, self._pending = cur, []
            log.info("relocation confirmed by %d consistent frames", n)
            return GateDecision(True, "relocated", f"relocated: confirmed by {n} consistent frames ({why})")
        return GateDecision(False, "held", f"held: inconsistent with the tracking prior, {why}; "
                                           f"{len(self._pending)}/{self.config.confirm_frames} confirming frames",
                            len(self._pending))
