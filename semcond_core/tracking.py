"""A sequence of frames localized as the node does: the last published pose is the tracking prior.

Per frame, :meth:`Tracker.step` localizes, lets the prior pick the one consistent place of a query the
verification finds ambiguous (:meth:`semcond_core.gating.PoseGate.choose`), then gates the pose against the
prior (:meth:`semcond_core.gating.PoseGate.update`). ROS-free: the node and
``benchmarks.bench_verification --sequence`` run the same code.

Retrieval stays global (by appearance) unless ``prior_retrieval``: retrieving the map images near the prior
instead hides the other places from the verification — its hypotheses then all come from around the prior,
so a view of another wall that looks like the one the prior faces has no rival and is accepted. Measured on
the repeated-structure trajectories (README, *No confidently wrong pose*): 5 / 10 wrong poses published
with prior retrieval, none without. Instead, when the verification refuses a frame as ``ambiguous`` while the
prior is recent (:meth:`PoseGate.prediction`), ``prior_hypotheses`` adds the place the prior predicts to the
places it weighs (:mod:`semcond_core.prior_hypothesis`) — next to the retrieved ones, never instead of them.
"""
from __future__ import annotations

import threading
from contextlib import nullcontext
from dataclasses import dataclass, replace
from typing import Any

from .gating import PoseGate
from .prior_hypothesis import PriorHypothesisSource, PriorSourceConfig
from .types import Camera, Features, LocalizationResult
from .verification import Choice, ImageMatches, WeighedHypothesis


@dataclass(frozen=True)
class TrackedFrame:
    """``result`` is successful only when the pose is to be published; ``gate_state`` is the gate's state
    (first | consistent | held | relocated | off) for a localized frame, '' otherwise."""

    result: LocalizationResult
    gate_state: str = ""

    @property
    def disambiguated(self) -> bool:
        """Published because the prior picked the place of an ambiguous query."""
        return bool(self.result.success and self.result.disambiguated)


class Tracker:
    """:class:`~semcond_core.localization.Localizer` + :class:`~semcond_core.gating.PoseGate` over a frame
    sequence (stamps in seconds). ``lock`` guards the gate when another thread may reset it."""

    def __init__(self, localizer: Any, gate: PoseGate, lock: threading.Lock | None = None,
                 prior_retrieval: bool = False,
                 prior_hypotheses: PriorSourceConfig | None = PriorSourceConfig()) -> None:
        self.localizer = localizer
        self.gate = gate
        self.prior_retrieval = prior_retrieval
        self._lock = lock if lock is not None else nullcontext()
        self.source = None if prior_hypotheses is None or not prior_hypotheses.enabled else \
            PriorHypothesisSource(localizer, prior_hypotheses)

    def step(self, features: Features, camera: Camera, stamp_s: float) -> TrackedFrame:
        with self._lock:
            prior = self.gate.prior

        def choose(places: tuple[WeighedHypothesis, ...]) -> Choice | None:
            with self._lock:
                return self.gate.choose(places, stamp_s)

        def from_prior(f: Features, c: Camera) -> ImageMatches | None:
            with self._lock:
                pred = self.gate.prediction(stamp_s)
            return None if pred is None or self.source is None else self.source.matches(pred, f, c)

        result = self.localizer.localize_features(features, camera, prior if self.prior_retrieval else None,
                                                  choose=choose, prior_source=from_prior if self.source else None)
        return self.gated(result, stamp_s)

    def gated(self, result: LocalizationResult, stamp_s: float) -> TrackedFrame:
        """Gate a localization result: a held pose becomes a failure with the gate's reason."""
        if not (result.success and result.pose is not None):
            return TrackedFrame(result)
        with self._lock:
            decision = self.gate.update(result.pose, stamp_s, anchor=not result.disambiguated)
        if decision.publish:
            reason = decision.reason or result.disambiguated or result.reason
            return TrackedFrame(replace(result, reason=reason), decision.state)
        return TrackedFrame(replace(result, success=False, pose=None, covariance=None, reason=decision.reason,
                                    disambiguated=""), decision.state)
