"""The prior-guided hypothesis source in the node, through real DDS (semcond_core.prior_hypothesis,
semcond_core.tracking): on ``synthetic:repeated`` test frame ``FRAME`` is refused as ``ambiguous`` on its own,
and the prior's choice alone did not publish it (test_prior_hypothesis); after the two frames before it, ``DT_NS``
apart, the node weighs the place the prior predicts too and publishes the frame, correct. With no prior (first
frame) or a stale one (the last fix older than ``max_prior_age_s``) the refusal stands."""
from __future__ import annotations

import pytest

pytest.importorskip("rclpy")

from ros_utils import DOMAIN_ID, NodeIO, status_values, synthetic_test_frames_and_map  # noqa: E402

from semcond_core.evaluation import pose_error  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

SCENE = "repeated"
FRAME = 8              # refused before the source, published with it (bench_verification --sequence)
DT_NS = 220_400_000    # the bench's frame interval on this loop
T0 = 1_770_000_000 * 1_000_000_000
MAX_PRIOR_AGE_S = 1.5 * DT_NS * 1e-9   # more than one frame interval, less than two


@pytest.fixture(scope="module")
def loop():
    return synthetic_test_frames_and_map(SCENE)


def test_frame_published_thanks_to_the_prior_hypothesis_refused_without_a_recent_prior(loop):
    frames, map_dir = loop
    client = RosClient("test_prior_hypothesis_client", domain_id=DOMAIN_ID)
    proc = LocalizerProcess(map_dir, params={"qos": "reliable", "num_threads": 2, "max_prior_age_s": MAX_PRIOR_AGE_S},
                            domain_id=DOMAIN_ID).start()
    try:
        io = NodeIO(client, proc)
        io.wait_ready()

        # 1. no prior: refused as ambiguous
        st = io.send_frame(frames[FRAME], T0)
        assert status_values(st)["localized"] == "false" and status_values(st).get("refusal") == "ambiguous", st.message
        # 2. after the two frames before it: published with the prior-guided hypothesis, correct
        t = T0 + 10 * DT_NS
        io.localize_in_sequence([frames[FRAME - 2], frames[FRAME - 1]], t, DT_NS)
        ns = t + 2 * DT_NS
        st = io.send_frame(frames[FRAME], ns)
        vals = status_values(st)
        assert vals["localized"] == "true" and vals.get("disambiguated") == "prior", st.message
        assert vals.get("prior_hypothesis") == "true" and st.message.startswith("disambiguated_by_prior: "), st.message
        assert client.wait_for(lambda: ns in io.poses, 10)
        from semcond_ros import conversions as conv

        err_m, err_deg = pose_error(conv.pose_from_ros(io.poses[ns].pose), frames[FRAME].cam_from_world)
        assert err_m < 0.05 and err_deg < 2.0
        # 3. a stale prior: the two frames before it, then the frame two intervals later (> max_prior_age_s)
        t = ns + 20 * DT_NS
        io.localize_in_sequence([frames[FRAME - 2], frames[FRAME - 1]], t, DT_NS)
        st = io.send_frame(frames[FRAME], t + 3 * DT_NS)
        assert status_values(st).get("refusal") == "ambiguous" and "disambiguated" not in status_values(st), st.message
        assert "prior_hypothesis" not in status_values(st)
        diag = io.wait_diag(lambda d: d.get("prior_hypothesis") == "1" and d.get("refused_ambiguous") == "2")
        assert diag is not None, io.last_diag()
    finally:
        proc.stop()
        client.close()
