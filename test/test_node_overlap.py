"""Node parameter ``overlap`` (issue #12): extraction of frame t+1 in the worker thread while frame t is
localized in a second thread, through :class:`semcond_ros.handoff.Handoff`.

The hand-off is tested on its own (plain threads, events, no wall-clock bounds); the node runs as a real
ROS 2 process on loopback DDS with the same synthetic map as ``test_node.py``.
"""
from __future__ import annotations

import signal
import threading

import numpy as np
import pytest

from semcond_ros.handoff import Handoff


def test_handoff_blocks_while_full_and_close_wakes_everyone():
    h = Handoff()
    assert h.put("a")
    second_in = threading.Event()

    def producer():
        ok = h.put("b")
        second_in.set()
        results.append(ok)

    results: list[bool] = []
    t = threading.Thread(target=producer)
    t.start()
    assert not second_in.wait(0.3)                 # slot full: the producer waits (back-pressure)
    assert h.get() == "a"                          # taking frees the slot ...
    assert second_in.wait(30) and results == [True]
    assert h.get() == "b"                          # ... and the waiting item comes through, in order
    t.join()
    waiter_done = threading.Event()
    got: list = []

    def consumer():
        got.append(h.get())
        waiter_done.set()

    c = threading.Thread(target=consumer)
    c.start()
    assert not waiter_done.wait(0.3)               # empty: the consumer waits
    h.close()
    assert waiter_done.wait(30) and got == [None]  # close wakes it with None
    assert h.closed and h.put("c") is False and h.get() is None
    c.join()


pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO  # noqa: E402

from semcond_core.evaluation import pose_error  # noqa: E402
from semcond_ros import conversions as conv  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

T0 = 1_770_000_000 * 1_000_000_000


@pytest.fixture(scope="module")
def client():
    c = RosClient("test_overlap_client", domain_id=DOMAIN_ID)
    yield c
    c.close()


def test_overlap_node_localizes_paced_and_burst_frames(client):
    """Ack-paced frames: every one answered with a pose near the ground truth. A burst (all frames at once,
    queue of 2): the node answers several, each with its own stamp and a correct pose, and keeps running;
    SIGTERM stops both threads with exit 0."""
    frames = [(f, f.load_image()) for f in ros_utils.scene("test")]
    proc = LocalizerProcess(ros_utils.map_dir(), params={"qos": "reliable", "num_threads": 2, "gate": False,
                                                         "overlap": True, "queue_size": 2},
                            domain_id=DOMAIN_ID).start()
    io = NodeIO(client, proc)
    try:
        io.wait_ready()
        gt = {}
        errs = []
        for k, (frame, image) in enumerate(frames[:4]):
            ns = T0 + k * 50_000_000
            gt[ns] = frame.cam_from_world
            io.send(image, frame.camera, ns)
            assert io.wait_answer(ns, 120), proc.log_tail()
            assert {kv.key: kv.value for kv in io.status[ns].values}["localized"] == "true"
            assert client.wait_for(lambda: ns in io.poses, 10)
            errs.append(pose_error(conv.pose_from_ros(io.poses[ns].pose), frame.cam_from_world))
        assert np.median([e[0] for e in errs]) < 0.05, errs
        burst = []
        for k, (frame, image) in enumerate(frames):
            ns = T0 + (100 + k) * 50_000_000
            gt[ns] = frame.cam_from_world
            burst.append(ns)
            io.send(image, frame.camera, ns)
        assert io.wait_answer(burst[-1], 180), proc.log_tail()     # the latest frame is never dropped
        answered = [ns for ns in burst if ns in io.status]
        assert len(answered) >= 2
        for ns in answered:
            if ns in io.poses:
                assert conv.stamp_to_ns(io.poses[ns].header.stamp) == ns
                assert pose_error(conv.pose_from_ros(io.poses[ns].pose), gt[ns])[0] < 0.10
        assert sum(ns in io.poses for ns in answered) >= len(answered) - 1
    finally:
        code = proc.stop(sig=signal.SIGTERM, timeout=60)
    assert code == 0, proc.log_tail()
    assert "Traceback" not in proc.log_text()
