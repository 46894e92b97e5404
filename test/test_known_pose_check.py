"""The known-pose check (semcond_core/known_pose_check.py): a map built with known poses asks its pairs, without the
poses, whether the poses fit them; poses turned on purpose are named as wrong, exact ones are not."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from semcond_core.alignment import describe_frame
from semcond_core.mapbundle import MethodSettings, read_map_yaml
from semcond_core.mapping import MapBuildConfig, build_map
from semcond_core.motion import so3_exp
from semcond_core.pair_consistency import describe_consistency
from semcond_core.types import Pose

SETTINGS = MethodSettings(name="sift", max_keypoints=1024)


@pytest.fixture(scope="module")
def frames(synthetic_small):
    return synthetic_small[0]


def _turned(ds, sigma_deg: float):
    rng = np.random.default_rng(3)
    return replace(ds, images=tuple(
        replace(im, cam_from_world=Pose(so3_exp(rng.normal(0, np.radians(sigma_deg), 3)) @ im.cam_from_world.R,
                                        im.cam_from_world.t)) for im in ds.images))


def _build(ds, out):
    report = build_map(ds, out, SETTINGS.build(device="cpu"),
                       MapBuildConfig(settings=SETTINGS, pairs="sequential=3", progress=False))
    return report, read_map_yaml(out)


def test_exact_poses_agree_and_turned_poses_are_named(frames, tmp_path):
    report, meta = _build(frames, tmp_path / "exact")
    c = meta["consistency"]
    assert report.mode == "triangulation" and c["checked"] == "known_poses" and report.consistency == c
    assert c["pairs_checked"] >= 10 and c["contradicted_fraction"] <= 0.1 and c["agrees"]
    assert "pose check: the known poses contradicted" in describe_consistency(c)
    assert "DISAGREE" not in describe_consistency(c) and "MAY BE WRONG" not in describe_frame(meta)
    assert report.timings_s["pose_check"] > 0

    report, meta = _build(_turned(frames, 1.5), tmp_path / "turned")      # still builds: the poses are taken as given
    c = meta["consistency"]
    assert c["pairs_checked"] >= 10 and c["contradicted_fraction"] > 0.5 and not c["agrees"]
    assert "THE POSES DISAGREE WITH THE IMAGES" in describe_consistency(c)
    assert "MAY BE WRONG: the known poses contradicted" in describe_frame(meta)


def test_the_check_can_be_turned_off(frames, tmp_path):
    from semcond_core.known_pose_check import KnownPoseCheckConfig

    report = build_map(frames.select("every=2"), tmp_path / "m", SETTINGS.build(device="cpu"),
                       MapBuildConfig(settings=SETTINGS, pairs="sequential=3", progress=False,
                                      known_pose_check=KnownPoseCheckConfig(enabled=False)))
    assert report.consistency is None and "consistency" not in read_map_yaml(tmp_path / "m")
