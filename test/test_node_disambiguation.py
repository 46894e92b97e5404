"""The tracking prior disambiguates an ambiguous frame, through real DDS (semcond_core.gating.PoseGate.choose,
semcond_core.tracking): on ``synthetic:repeated-track`` (repeated-small's room and map, its test loop at video
rate, ~5 cm and ~4° a frame) frame ``AMBIGUOUS`` is refused as ``ambiguous`` on its own — the map explains it
in two places — but published, correct, when the two frames before it were localized ``DT_NS`` apart; with no
prior (first frame, after ``relocalize``) or a stale one (the last fix older than ``max_prior_age_s``) the
refusal stands."""
from __future__ import annotations

import pytest

pytest.importorskip("rclpy")

from ros_utils import DOMAIN_ID, NodeIO, status_values, synthetic_test_frames_and_map  # noqa: E402

from semcond_core.evaluation import pose_error  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

TRACK = "repeated-track"
AMBIGUOUS = 18         # a frame of the track refused on its own (bench_verification --sequence: disambiguated)
DT_NS = 57_000_000     # the bench's frame interval: the track's fastest step at 75 % of the gate's max speeds
T0 = 1_770_000_000 * 1_000_000_000
#: the prior must come from a fix at most this old: more than one frame interval, less than two
MAX_PRIOR_AGE_S = 1.5 * DT_NS * 1e-9


@pytest.fixture(scope="module")
def track():
    return synthetic_test_frames_and_map(TRACK)


def test_ambiguous_frame_published_with_a_recent_prior_refused_without(track):
    from std_srvs.srv import Trigger

    frames, map_dir = track
    client = RosClient("test_disambiguation_client", domain_id=DOMAIN_ID)
    proc = LocalizerProcess(map_dir, params={"qos": "reliable", "num_threads": 2, "max_prior_age_s": MAX_PRIOR_AGE_S},
                            domain_id=DOMAIN_ID).start()
    try:
        io = NodeIO(client, proc)
        io.wait_ready()

        # 1. no prior: the frame alone is refused as ambiguous
        st = io.send_frame(frames[AMBIGUOUS], T0)
        assert status_values(st)["localized"] == "false" and status_values(st).get("refusal") == "ambiguous", st.message
        # 2. after two localized frames of the track, the prior picks its place: published, correct, named
        t = T0 + 10 * DT_NS
        io.localize_in_sequence([frames[AMBIGUOUS - 2], frames[AMBIGUOUS - 1]], t, DT_NS)
        ns = t + 2 * DT_NS
        st = io.send_frame(frames[AMBIGUOUS], ns)
        vals = status_values(st)
        assert vals["localized"] == "true" and vals.get("disambiguated") == "prior", st.message
        assert st.message.startswith("disambiguated_by_prior: place ") and "constant-velocity prediction" in st.message
        assert client.wait_for(lambda: ns in io.poses and ns in io.poses_cov, 10)
        from semcond_ros import conversions as conv

        err_m, err_deg = pose_error(conv.pose_from_ros(io.poses[ns].pose), frames[AMBIGUOUS].cam_from_world)
        assert err_m < 0.05 and err_deg < 2.0
        # 3. relocalize clears the prior: refused again
        cli = client.node.create_client(Trigger, proc.topic("relocalize"))
        assert cli.wait_for_service(timeout_sec=30)
        fut = cli.call_async(Trigger.Request())
        assert client.wait_for(fut.done, 30) and fut.result().message == "tracking prior cleared"
        st = io.send_frame(frames[AMBIGUOUS], ns + 10 * DT_NS)
        assert status_values(st).get("refusal") == "ambiguous", st.message
        # 4. a stale prior: the two frames before it, then the frame two intervals later (> max_prior_age_s,
        # while the motion bound and the constant-velocity prediction would still single out its place)
        t = ns + 20 * DT_NS
        io.localize_in_sequence([frames[AMBIGUOUS - 2], frames[AMBIGUOUS - 1]], t, DT_NS)
        st = io.send_frame(frames[AMBIGUOUS], t + 3 * DT_NS)
        assert status_values(st).get("refusal") == "ambiguous" and "disambiguated" not in status_values(st), st.message
        diag = io.wait_diag(lambda d: d.get("disambiguated_by_prior") == "1" and d.get("refused_ambiguous") == "3")
        assert diag is not None, io.last_diag()
    finally:
        proc.stop()
        client.close()
