"""Node-level gating with the tracking prior, through real DDS: a planted wrong frame is held back, a
genuine kidnap is published after ``confirm_frames`` consistent frames, ``relocalize`` clears the prior;
the same sequence replayed from a bag scores zero wrong poses. The frames are the synthetic map's own
images (a loop, ~0.5 m / ≤ 34° apart), stamped 0.5 s apart; a frame from across the room is 2–2.6 m
and ~170° away from its neighbours."""
from __future__ import annotations

import pytest

pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO  # noqa: E402

from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

T0 = 1_760_000_000 * 1_000_000_000
DT_NS = 500_000_000
GATE = {"max_speed_mps": 1.5, "max_angular_dps": 90.0, "confirm_frames": 3}
#: map-frame indices: a track 0..3, one planted frame from across the room (11), the track again (4, 5),
#: then a kidnap to the other side (13, 14, 15: held, held, confirmed) that goes on (0 closes the loop)
SEQUENCE = [0, 1, 2, 3, 11, 4, 5, 13, 14, 15, 0]
PLANTED, KIDNAP_HELD, KIDNAP_CONFIRMED = {4}, {7, 8}, 9


@pytest.fixture(scope="module")
def frames():
    return list(ros_utils.scene("train"))


@pytest.fixture(scope="module")
def map_dir():
    return ros_utils.map_dir()


def test_planted_frame_held_kidnap_confirmed_relocalize_clears(frames, map_dir):
    from std_srvs.srv import Trigger

    client = RosClient("test_gating_client", domain_id=DOMAIN_ID)
    proc = LocalizerProcess(map_dir, params={"qos": "reliable", "num_threads": 2, **GATE}, domain_id=DOMAIN_ID).start()
    try:
        io = NodeIO(client, proc)
        io.wait_ready()
        stamps = []
        for k, idx in enumerate(SEQUENCE):
            ns = T0 + k * DT_NS
            stamps.append(ns)
            io.send(frames[idx].load_image(), frames[idx].camera, ns)
            assert io.wait_answer(ns), f"no answer for frame {k}:\n{proc.log_tail()}"
        assert client.wait_for(lambda: stamps[-1] in io.poses, 10)
        published = {k for k, ns in enumerate(stamps) if ns in io.poses}
        assert published == set(range(len(SEQUENCE))) - PLANTED - KIDNAP_HELD, {
            k: io.status[ns].message for k, ns in enumerate(stamps)}
        gate = {k: {kv.key: kv.value for kv in io.status[ns].values}.get("gate") for k, ns in enumerate(stamps)}
        assert [gate[k] for k in sorted(PLANTED | KIDNAP_HELD)] == ["held"] * 3
        assert gate[KIDNAP_CONFIRMED] == "relocated" and gate[0] == "first" and gate[5] == "consistent"
        st = io.status[stamps[4]]
        assert st.message.startswith("held: inconsistent with the tracking prior")
        assert {kv.key: kv.value for kv in st.values}["localized"] == "false"
        assert "relocated: confirmed by 3" in io.status[stamps[KIDNAP_CONFIRMED]].message
        diag = io.wait_diag(lambda d: d.get("gate_held") == "3" and d.get("gate_relocated") == "1")
        assert diag is not None, io.last_diag()

        # relocalize clears the prior: a frame from across the room is then published at once
        cli = client.node.create_client(Trigger, proc.topic("relocalize"))
        assert cli.wait_for_service(timeout_sec=30)
        fut = cli.call_async(Trigger.Request())
        assert client.wait_for(fut.done, 30) and fut.result().message == "tracking prior cleared"
        ns = T0 + len(SEQUENCE) * DT_NS
        io.send(frames[7].load_image(), frames[7].camera, ns)
        assert io.wait_answer(ns) and client.wait_for(lambda: ns in io.poses, 10), io.status[ns].message
        assert {kv.key: kv.value for kv in io.status[ns].values}["gate"] == "first"
    finally:
        proc.stop()
        client.close()


def test_bag_replay_with_planted_frame_and_kidnap_has_no_wrong_pose(frames, map_dir, tmp_path):
    from semcond_ros.bag import write_bag
    from semcond_ros.replay import ReplayConfig, run_replay

    seq = [frames[i] for i in SEQUENCE[:-1]]     # names repeat (the loop closes): the bag has stamps, not names
    bag = write_bag(seq, tmp_path / "kidnap.mcap", rate_hz=1e9 / DT_NS, progress=False)
    res = run_replay(ReplayConfig(bag=str(bag), map_dir=str(map_dir), rate="ack", domain_id=DOMAIN_ID,
                                  node_params={"num_threads": 2, **GATE}, progress=False))
    assert res.ok, res.error
    m = res.metrics
    assert m.num_queries == len(seq) and m.wrong_count == 0
    localized = [i for i, (_, t, _) in enumerate(m.errors) if t != float("inf")]
    assert localized == sorted(set(range(len(seq))) - PLANTED - KIDNAP_HELD)
    held = [r for r in res.reasons.values() if r.startswith("held:")]
    assert len(held) == 3
    # the summary says why they were not localized (before: only the JSON did) and what to do about it
    failures = next(ln for ln in res.format_summary().splitlines() if ln.startswith("not localized:"))
    assert "3× held" in failures and "--no-gate" in failures, failures
    assert m.within_3sigma_fraction is not None and len(m.nees) == len(localized)
