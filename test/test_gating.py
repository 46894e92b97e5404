"""Motion gate with the tracking prior (semcond_core.gating): planted wrong frame, genuine kidnap, reset."""
from __future__ import annotations

import math

import numpy as np
import pytest

from semcond_core.gating import GateConfig, PoseGate
from semcond_core.types import Pose


def at(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> Pose:
    """cam_from_world of a camera at (x, y, 1) turned by yaw about z (independent of the gate's code)."""
    a = math.radians(yaw_deg)
    R_wc = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    return Pose(R_wc.T, -R_wc.T @ np.array([x, y, 1.0]))


CFG = GateConfig(max_speed_mps=1.0, max_angular_dps=90.0, slack_m=0.1, slack_deg=5.0, confirm_frames=3)


def test_consistent_track_is_published_and_planted_wrong_frame_is_held():
    g = PoseGate(CFG)
    assert g.update(at(0.0), 0.0).state == "first"
    assert g.update(at(0.05), 0.1).state == "consistent"          # 0.05 m in 0.1 s ≤ 0.2 m
    d = g.update(at(4.0, 3.0), 0.2)                                # a frame from the other side of the room
    assert not d.publish and d.state == "held" and d.pending == 1
    assert d.reason.startswith("held: inconsistent with the tracking prior") and "moved 4.96 m" in d.reason
    assert np.allclose(g.prior.center, [0.05, 0, 1])              # the prior is untouched
    d = g.update(at(0.15), 0.3)                                    # the track goes on: 0.1 m in 0.2 s
    assert d.publish and d.state == "consistent" and d.pending == 0


def test_rotation_alone_can_be_implausible():
    g = PoseGate(CFG)
    g.update(at(0.0), 0.0)
    assert not g.update(at(0.0, yaw_deg=40.0), 0.1).publish       # 40° in 0.1 s > 9° + 5°
    assert g.update(at(0.0, yaw_deg=12.0), 0.2).publish            # 12° in 0.2 s ≤ 18° + 5°


def test_genuine_kidnap_is_published_after_confirm_frames():
    g = PoseGate(CFG)
    g.update(at(0.0), 0.0)
    g.update(at(0.05), 0.1)
    states = [g.update(at(5.0 + 0.05 * k, 2.0), 0.2 + 0.1 * k).state for k in range(4)]
    assert states == ["held", "held", "relocated", "consistent"]
    assert np.allclose(g.prior.center, [5.15, 2.0, 1.0])


def test_inconsistent_held_frames_do_not_confirm_each_other():
    g = PoseGate(CFG)
    g.update(at(0.0), 0.0)
    for k, x in enumerate([5.0, -5.0, 5.0, -5.0]):                 # alternating wrong places
        d = g.update(at(x, 3.0), 0.1 * (k + 1))
        assert not d.publish and d.pending == 1


def test_reset_clears_the_prior_and_disabled_gate_publishes_everything():
    g = PoseGate(CFG)
    g.update(at(0.0), 0.0)
    assert not g.update(at(9.0), 0.1).publish
    g.reset()
    assert g.prior is None
    assert g.update(at(9.0), 0.2).state == "first"
    off = PoseGate(GateConfig(enabled=False))
    assert off.update(at(0.0), 0.0).publish and off.update(at(100.0), 0.01).state == "off"


@pytest.mark.parametrize("kw", [{"max_speed_mps": 0}, {"max_angular_dps": -1}, {"confirm_frames": 0},
                                {"slack_m": -0.1}])
def test_invalid_gate_config(kw):
    with pytest.raises(ValueError):
        GateConfig(**kw)
