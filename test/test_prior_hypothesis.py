"""The prior-guided hypothesis source (semcond_core.prior_hypothesis) on the repeated-structure synthetic scene:
frames the verification refuses on their own (and the node refused before, even with the prior's choice) are
published, correct, once the place the prior predicts is weighed too; without a recent anchor nothing is added."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.gating import GateConfig, PoseGate
from semcond_core.prior_hypothesis import PRIOR_IMAGE, Prediction, PriorHypothesisSource, PriorSourceConfig
from semcond_core.tracking import Tracker
from semcond_core.types import Pose
from semcond_core.verification import pose_distance

SCENE = "repeated"
#: test frames of ``repeated`` the node refused before the source (bench_verification --sequence, seq-choose-only)
#: and publishes with it (seq-default); the stamps are the bench's Δt apart
FRAMES = (8, 9)
DT = 0.2204


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    import torch

    from semcond_core.datasets.synthetic import load_synthetic
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    torch.set_num_threads(2)
    cache = tmp_path_factory.mktemp("semcond_cache") / "synthetic"
    train, test = load_synthetic(SCENE, "train", cache=cache), load_synthetic(SCENE, "test", cache=cache)
    out = tmp_path_factory.mktemp("repeated_map") / "map"
    settings = MethodSettings(name="conditioned", max_keypoints=1024, reasoning=False)
    build_map(train, out, settings.build(device="cpu"), MapBuildConfig(settings=settings, progress=False))
    loc = Localizer.from_map(out, LocalizerConfig(device="cpu"))
    yield loc, list(test.images)
    loc.bundle.close()


def _anchored_gate(test, k: int, config: GateConfig = GateConfig()) -> PoseGate:
    """A gate whose last two published poses are the true poses of frames k-2 and k-1 (the second an anchor)."""
    gate = PoseGate(config)
    for j in (k - 2, k - 1):
        assert gate.update(test[j].cam_from_world, j * DT).publish
    return gate


def _perturbed(pose: Pose, dx: float) -> Pose:
    c = pose.center + np.array([dx, 0.0, 0.0])
    return Pose(pose.R, -pose.R @ c)


def test_map_points_carry_the_bundle_point_ids(scene):
    loc, _ = scene
    pts = loc.map_points()
    assert len(pts.ids) == len(pts) and len(np.unique(pts.ids)) == len(pts) and (pts.ids >= 0).all()
    np.testing.assert_allclose(loc.bundle.points_xyz(pts.ids), pts.xyz)


def test_matches_at_the_predicted_place_solve_to_the_true_pose(scene):
    loc, test = scene
    src = PriorHypothesisSource(loc)
    for k in FRAMES:
        im = test[k]
        feats = loc.extract(im.load_image())
        m = src.matches(Prediction(_perturbed(im.cam_from_world, 0.05), 0.25, 10.0), feats, im.camera)
        assert m is not None and m.image == PRIOR_IMAGE and len(m.q) >= 30
        assert len(np.unique(m.q)) == len(m.q) and len(np.unique(m.pids)) == len(m.pids)   # one-to-one
        ret = loc._solve_pose(feats.keypoints[m.q].astype(np.float64), loc.bundle.points_xyz(m.pids), im.camera)
        assert ret is not None
        err_m, err_deg = pose_distance(ret[0], im.cam_from_world)
        assert err_m < 0.03 and err_deg < 1.0, (k, err_m, err_deg)


def test_refused_frames_are_published_with_a_recent_anchor_only(scene):
    loc, test = scene
    for k in FRAMES:
        im = test[k]
        feats = loc.extract(im.load_image())
        assert not loc.localize_features(feats, im.camera).success           # refused on its own …
        before = Tracker(loc, _anchored_gate(test, k), prior_hypotheses=None).step(feats, im.camera, k * DT)
        assert not before.result.success and before.result.reason.startswith("ambiguous")   # … and by the choice alone
        tr = Tracker(loc, _anchored_gate(test, k)).step(feats, im.camera, k * DT)
        assert tr.result.success and tr.disambiguated and "prior-guided hypothesis" in tr.result.disambiguated
        err_m, err_deg = pose_distance(tr.result.pose, im.cam_from_world)
        assert err_m < 0.05 and err_deg < 2.0, (k, err_m, err_deg)
        assert tr.result.timings_ms.get("prior_source", 0.0) > 0
        # the pose it published is no anchor: the gate's anchor is still frame k-1's
        gate = _anchored_gate(test, k, GateConfig(max_prior_age_s=1.5 * DT))
        tracker = Tracker(loc, gate)
        assert tracker.step(feats, im.camera, k * DT).result.success
        assert gate.prediction((k - 1) * DT + 1.6 * DT) is None
        # a stale anchor (older than max_prior_age_s): no prediction, so the source adds nothing
        gate = _anchored_gate(test, k, GateConfig(max_prior_age_s=0.5 * DT))
        stale = Tracker(loc, gate).step(feats, im.camera, k * DT)
        assert not stale.result.success and stale.result.reason.startswith("ambiguous")
        assert "prior_source" not in stale.result.timings_ms


def test_no_prior_no_source():
    gate = PoseGate()
    assert gate.prediction(1.0) is None
    gate.update(Pose.identity(), 0.0)
    assert gate.prediction(0.1) is None           # one pose (a first pose is no anchor)
    with pytest.raises(ValueError):
        PriorSourceConfig(base_px=0.0)
    with pytest.raises(ValueError):
        GateConfig(predict_accel_mps2=-1.0)
