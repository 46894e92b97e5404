"""Motion gating of published poses with the tracking prior (ROS-free; the node wires it in).

A localized pose that the camera could not have reached from the last accepted pose in the time
elapsed (``max_speed_mps``, ``max_angular_dps`` plus a small slack for localization noise) is *held
back*, not published. It is published only when ``confirm_frames`` consecutive held poses agree with
each other under the same motion model — a real relocation (the robot was carried or the previous
fix was wrong) — and then it replaces the prior. A pose consistent with the prior *and* with a pending
held pose is held too: when the bound has grown loose (an old prior), it may be the held pose's place. :meth:`PoseGate.reset` (the node's ``relocalize``
service) forgets the prior, so the next localized pose is accepted at once. Time is the images'
stamps, so replaying a bag gates exactly as the live camera would.

The prior also *disambiguates* (:meth:`PoseGate.choose`): when the verification finds a query ambiguous
(a view that exists in several places of the map), the place the prior points at may be published: the
only place consistent with the prior under the motion bound above, *and* within ``predict_m`` /
``predict_deg`` — plus ``½ · predict_accel · h²`` for the time ``h`` since the last published pose, the
acceleration the model leaves out — of the pose predicted at constant velocity from the last two published poses
(:mod:`semcond_core.motion`, :meth:`PoseGate.prediction`), every other place being more than twice that far from
the prediction. The
bound alone is not enough: when no retrieved map image shows the true place, every place weighed is a
period of the structure off, and one of them may still be within ``max_speed · Δt`` of the prior
(measured on the repeated-structure trajectories: one wrong pose each). So that a wrong prior cannot lock
itself in, nothing is picked while a held pose is pending (something says the prior may be wrong) or
when the last *anchor* — a pose accepted on its own evidence (not picked by the prior) that agreed with
the prior before it — is older than ``max_prior_age_s``: a chain of prior-picked poses ends that long
after the last unambiguous fix. A first pose or a confirmed relocation is no anchor: under periodic
structure a wrong place moves with the camera, so wrong poses can confirm each other.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

from typing import Sequence

from .motion import predict
from .prior_hypothesis import Prediction
from .types import Pose
from .verification import Choice, WeighedHypothesis, pose_distance

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GateConfig:
    enabled: bool = True
    max_speed_mps: float = 2.0        # hand-held camera / wheeled robot
    max_angular_dps: float = 120.0
    slack_m: float = 0.15             # allowed on top of the motion bound (localization noise)
    slack_deg: float = 5.0
    confirm_frames: int = 3           # consecutive mutually consistent poses that confirm a relocation
    disambiguate: bool = True         # an ambiguous query's one prior-consistent place may be published …
    max_prior_age_s: float = 3.0      # … while the last pose accepted on its own evidence is this recent,
    predict_m: float = 0.25           # … and it lies this close to the constant-velocity prediction
    predict_deg: float = 10.0
    predict_accel_mps2: float = 2.0   # … plus ½ a h² for the time h since the last published pose (an
    predict_accel_dps2: float = 60.0  #     unmodelled acceleration; 0 = a fixed tolerance)

    def __post_init__(self) -> None:
        if self.max_speed_mps <= 0 or self.max_angular_dps <= 0:
            raise ValueError("GateConfig: max_speed_mps and max_angular_dps must be > 0")
        if self.slack_m < 0 or self.slack_deg < 0:
            raise ValueError("GateConfig: slack_m and slack_deg must be ≥ 0")
        if not (self.max_prior_age_s >= 0 and self.predict_m > 0 and self.predict_deg > 0 and
                self.predict_accel_mps2 >= 0 and self.predict_accel_dps2 >= 0):
            raise ValueError(f"GateConfig: max_prior_age_s must be ≥ 0, predict_m and predict_deg > 0, got "
                             f"{self.max_prior_age_s}, {self.predict_m}, {self.predict_deg}")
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
        self._anchor_s: float | None = None    # stamp of the last pose accepted on its own evidence
        self._published: list[tuple[Pose, float]] = []   # the last two published poses (the velocity)

    @property
    def prior(self) -> Pose | None:
        return None if self._prior is None else self._prior[0]

    def reset(self) -> None:
        self._prior = None
        self._pending = []
        self._anchor_s = None
        self._published = []

    def prediction(self, stamp_s: float) -> Prediction | None:
        """The constant-velocity pose at ``stamp_s`` and its tolerance, while the prior may be used (module
        doc: disambiguation on, a recent anchor, no held pose pending, two published poses before ``stamp_s``);
        else None."""
        cfg = self.config
        if not (cfg.enabled and cfg.disambiguate) or self._prior is None or self._pending or \
                self._anchor_s is None or len(self._published) < 2:
            return None
        if not 0.0 <= float(stamp_s) - self._anchor_s <= cfg.max_prior_age_s:
            return None
        (p0, s0), (p1, s1) = self._published
        if not s0 < s1 <= float(stamp_s):
            return None
        h = float(stamp_s) - s1
        return Prediction(predict(p0, s0, p1, s1, float(stamp_s)), cfg.predict_m + 0.5 * cfg.predict_accel_mps2 * h * h,
                          cfg.predict_deg + 0.5 * cfg.predict_accel_dps2 * h * h)

    def choose(self, places: Sequence[WeighedHypothesis], stamp_s: float) -> Choice | None:
        """The one of an ambiguous query's ``places`` consistent with the prior (module doc), or None."""
        pred = self.prediction(stamp_s) if len(places) >= 2 else None
        if pred is None:
            return None
        verdicts = [self._consistent(self._prior, (h.pose, float(stamp_s))) for h in places]
        ok = [i for i, (good, _) in enumerate(verdicts) if good]
        if len(ok) != 1:
            return None
        i = ok[0]
        off = [pose_distance(h.pose, pred.pose) for h in places]
        if off[i][0] > pred.sigma_m or off[i][1] > pred.sigma_deg:
            return None
        if any(d <= 2 * pred.sigma_m and a <= 2 * pred.sigma_deg for j, (d, a) in enumerate(off) if j != i):
            return None
        return Choice(i, f"disambiguated_by_prior: place {i + 1} of {len(places)} ({places[i].support} supporting "
                         f"keypoints) {verdicts[i][1]} and {off[i][0]:.2f} m / {off[i][1]:.1f} deg from the "
                         f"constant-velocity prediction, the other {len(places) - 1} not")

    def _consistent(self, a: tuple[Pose, float], b: tuple[Pose, float]) -> tuple[bool, str]:
        cfg = self.config
        dt = abs(b[1] - a[1])
        dist, ang = pose_distance(a[0], b[0])
        lim_m = cfg.max_speed_mps * dt + cfg.slack_m
        lim_deg = cfg.max_angular_dps * dt + cfg.slack_deg
        ok = dist <= lim_m and ang <= lim_deg
        return ok, f"moved {dist:.2f} m / {ang:.1f} deg in {dt:.2f} s (limit {lim_m:.2f} m / {lim_deg:.1f} deg)"

    def update(self, pose: Pose, stamp_s: float, anchor: bool = True) -> GateDecision:
        """Decide on a localized ``pose`` of the image stamped ``stamp_s`` (seconds); ``anchor=False`` for a
        pose the prior picked (:meth:`choose`): it becomes the prior but does not renew its age."""
        cur = (pose, float(stamp_s))
        if not self.config.enabled:
            self._prior = cur
            return GateDecision(True, "off")
        if self._prior is None:
            self._prior, self._pending, self._published = cur, [], [cur]
            self._anchor_s = None         # an anchor is a fix its predecessor agreed with (not a first pose)
            return GateDecision(True, "first")
        ok, why = self._consistent(self._prior, cur)
        if ok and self._pending and self._consistent(self._pending[-1], cur)[0]:
            ok = False        # it fits the held pose too (a loose bound: an old prior): it may be that other place
            why = f"{why}, but also consistent with the held pose"
        if ok:
            self._prior, self._pending, self._published = cur, [], self._published[-1:] + [cur]
            if anchor:
                self._anchor_s = cur[1]
            return GateDecision(True, "consistent")
        if self._pending and self._consistent(self._pending[-1], cur)[0]:
            self._pending.append(cur)
        else:
            self._pending = [cur]
        if len(self._pending) >= self.config.confirm_frames:
            n = len(self._pending)
            self._prior, self._pending, self._published = cur, [], self._pending[-2:]
            self._anchor_s = None         # periodic structure gives consistent wrong poses too: wait for a fix
            log.info("relocation confirmed by %d consistent frames", n)
            return GateDecision(True, "relocated", f"relocated: confirmed by {n} consistent frames ({why})")
        return GateDecision(False, "held", f"held: inconsistent with the tracking prior, {why}; "
                                           f"{len(self._pending)}/{self.config.confirm_frames} confirming frames",
                            len(self._pending))
