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


def test_a_pose_consistent_with_the_prior_and_a_held_pose_is_held():
    g = PoseGate(CFG)
    g.update(at(0.0), 0.0)
    assert not g.update(at(1.0), 0.1).publish                      # 1 m in 0.1 s: held
    d = g.update(at(0.9), 1.0)          # 0.9 m in 1 s from the prior (≤ 1.1 m), 0.1 m in 0.9 s from the held one
    assert not d.publish and d.state == "held" and d.pending == 2 and "also consistent with the held pose" in d.reason
    d = g.update(at(0.95), 1.05)                                   # a third: the relocation is confirmed
    assert d.publish and d.state == "relocated"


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


# ------------------------------------------------------------------ disambiguation by the prior (choose)

def _places(*xs: float, support: int = 300):
    from semcond_core.verification import WeighedHypothesis

    return tuple(WeighedHypothesis(at(x), support, f"h{x}", near=True) for x in xs)


def _tracked(cfg: GateConfig = CFG) -> PoseGate:
    """A gate that published a track along x at 0.5 m/s: x = 0 at 0 s, 0.05 at 0.1 s."""
    g = PoseGate(cfg)
    g.update(at(0.0), 0.0)
    g.update(at(0.05), 0.1)
    return g


def test_choose_picks_the_one_place_the_prior_points_at():
    g = _tracked()                                          # predicted at 0.2 s: x = 0.10
    c = g.choose(_places(1.5, 0.12, -1.2), 0.2)             # limit 0.2 m in 0.1 s: only the place at 0.12 m
    assert c is not None and c.index == 1 and c.reason.startswith("disambiguated_by_prior: place 2 of 3")
    assert "0.02 m / 0.0 deg from the constant-velocity prediction" in c.reason
    assert g.choose(_places(1.5, -1.2), 0.2) is None        # none consistent
    assert g.choose(_places(0.1, 0.2), 0.2) is None         # two consistent: never guess
    assert g.choose(_places(0.1), 0.2) is None              # one place is no ambiguity
    # the only place within the motion bound but 0.3 m from where the track is going (e.g. the true place
    # was not among them and this one is a period of the structure off): not picked
    assert g.choose(_places(-0.2, 1.5), 0.2) is None
    assert g.choose(_places(0.1, 3.0), 0.2) is not None


def test_choose_needs_a_velocity_and_a_recent_own_evidence_fix_and_no_pending_relocation():
    cfg = GateConfig(max_speed_mps=1.0, max_angular_dps=90.0, slack_m=0.1, slack_deg=5.0, max_prior_age_s=0.5)
    g = PoseGate(cfg)
    assert g.choose(_places(0.0, 3.0), 0.0) is None        # no prior (first frame, after relocalize)
    g.update(at(0.0), 0.0)
    assert g.choose(_places(0.05, 3.0), 0.1) is None       # one pose: no velocity yet
    g.update(at(0.05), 0.1)
    assert g.choose(_places(0.25, 3.0), 0.5) is not None
    # a pose picked by the prior does not renew its age: the chain ends 0.5 s after the last own fix
    g.update(at(0.25), 0.5, anchor=False)
    assert g.choose(_places(0.325, 3.0), 0.5) is not None  # still 0.4 s after the own fix at 0.1 s …
    assert g.choose(_places(0.325, 3.0), 0.65) is None     # … but not 0.55 s after it
    g.update(at(0.325), 0.65)                               # an own fix renews it
    assert g.choose(_places(0.375, 3.0), 0.75) is not None
    # a held pose says the prior may be wrong: no choice until it is resolved
    assert not g.update(at(4.0), 0.8).publish
    assert g.choose(_places(0.4, 3.0), 0.85) is None
    # a confirmed relocation is no anchor (wrong places under periodic structure confirm each other): the
    # first own fix that agrees with it is
    for k in range(2):                                      # with the held one: 3 consistent frames
        d = g.update(at(4.0 + 0.05 * k), 0.85 + 0.05 * k)
    assert d.state == "relocated" and g.choose(_places(4.15, 0.0), 1.0) is None
    assert g.update(at(4.15), 1.0).state == "consistent" and g.choose(_places(4.2, 0.0), 1.05) is not None
    g.reset()
    assert g.choose(_places(0.0, 3.0), 1.1) is None
    off = PoseGate(GateConfig(disambiguate=False))
    off.update(at(0.0), 0.0)
    off.update(at(0.05), 0.1)
    assert off.choose(_places(0.1, 3.0), 0.2) is None


@pytest.mark.parametrize("kw", [{"max_prior_age_s": -1.0}, {"predict_m": 0.0}, {"predict_deg": -1.0}])
def test_invalid_disambiguation_config(kw):
    with pytest.raises(ValueError):
        GateConfig(**kw)


def test_constant_velocity_prediction_by_hand():
    from semcond_core.motion import predict
    from semcond_core.verification import pose_distance

    # a camera on the unit circle, looking along it, turning 0.3 rad per second: predicted exactly
    def on_circle(a: float) -> Pose:
        c, yaw = np.array([math.cos(a), math.sin(a), 0.0]), a + math.pi / 2
        R_wc = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        return Pose(R_wc.T, -R_wc.T @ c)

    d = pose_distance(predict(on_circle(0.0), 0.0, on_circle(0.3), 1.0, 2.5), on_circle(0.75))
    assert d[0] < 1e-9 and d[1] < 1e-6
    d = pose_distance(predict(at(0.0), 0.0, at(0.1, yaw_deg=10.0), 1.0, 1.0), at(0.1, yaw_deg=10.0))
    assert d[0] < 1e-12 and d[1] < 1e-6
    with pytest.raises(ValueError):
        predict(at(0.0), 1.0, at(0.1), 1.0, 2.0)


def test_prediction_tolerance_grows_with_the_time_since_the_last_pose():
    """σ = predict_m + ½ a h² (h: time since the last published pose); with a = 0 it stays predict_m."""
    import dataclasses

    cfg = dataclasses.replace(CFG, max_speed_mps=2.0, max_prior_age_s=5.0, predict_m=0.1, predict_deg=5.0,
                              predict_accel_mps2=2.0, predict_accel_dps2=40.0)
    g = _tracked(cfg)
    p = g.prediction(0.6)                                   # h = 0.5 s: 0.1 + 0.25 m, 5 + 5 deg
    assert p is not None and abs(p.sigma_m - 0.35) < 1e-9 and abs(p.sigma_deg - 10.0) < 1e-9
    assert abs(float(p.pose.center[0]) - 0.3) < 1e-9        # constant velocity: x = 0.05 + 0.5 m/s · 0.5 s
    assert g.choose(_places(0.55, 3.0), 0.6) is not None    # 0.25 m from the prediction, inside σ = 0.35 …
    fixed = _tracked(dataclasses.replace(cfg, predict_accel_mps2=0.0, predict_accel_dps2=0.0))
    assert fixed.prediction(0.6).sigma_m == 0.1
    assert fixed.choose(_places(0.55, 3.0), 0.6) is None    # … outside a fixed 0.1 m
