"""Per-frame accounting of the node's latency (benchmarks.bench_latency, benchmarks.node_profile; issue #12): the
node's time outside its stages is taken frame by frame (the difference of the medians is another number), and the
profiler's pairing of two trees averages their copies and checks the poses frame by frame."""
from __future__ import annotations

import pytest

from benchmarks import bench_latency as bl
from benchmarks import node_profile as npf

STAMPS = [10, 20, 30]
#            latency  extract  total   → per frame: 1, 2, 3 ms in no stage (median 2); medians: 150 - 70 - 58 = 22
FRAMES = {10: (100.0, 60.0, 39.0), 20: (150.0, 90.0, 58.0), 30: (200.0, 70.0, 127.0)}


def _io(offset_ms: float = 0.0, pose=(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0), inliers: str = "80"):
    io = bl._NodeIO(bl.NodeConfig(1024, "fp32", "m"), proc=None)
    for ns, (lat, ext, tot) in FRAMES.items():
        vals = {"localized": "true", "latency_ms": f"{lat:.2f}", "time_extract_ms": f"{ext:.2f}",
                "time_total_ms": f"{tot:.2f}", "num_inliers": inliers}
        io.sent[ns] = 0.0
        io.status[ns] = (vals, 1e-3 * (lat + 3.0 + offset_ms))
        io.poses[ns] = (pose, 1e-3 * (lat + 2.0 + offset_ms))
    return io


def test_unaccounted_time_is_taken_per_frame():
    row = bl._frame_row(_io(), STAMPS, {})
    assert row["node_unaccounted_ms_p50"] == pytest.approx(2.0)
    assert row["node_latency_p50_ms"] - row["stages_ms"]["extract"] - row["stages_ms"]["total"] == pytest.approx(22.0)
    assert row["outside_node_ms_p50"] == pytest.approx(2.0)          # pose received 2 ms after the node's latency
    assert bl._frame_row(_io(), STAMPS[:1], {})["stages_ms"] == {"extract": 60.0, "total": 39.0}   # a subset


def _node(tree: str, offset_ms: float, **kw) -> npf._Node:
    io = _io(offset_ms, **kw)
    n = npf._Node(tree, 1024, proc=None)
    n.status, n.poses, n.sent = io.status, io.poses, io.sent
    return n


def test_profiler_pairs_trees_over_their_copies_and_checks_poses():
    nodes = [_node("a#0", 0.0), _node("b#0", -10.0), _node("a#1", 10.0), _node("b#1", -10.0)]
    (p,) = npf._paired(nodes, STAMPS)
    assert (p["base"], p["tree"], p["copies"], p["frames"]) == ("a", "b", [2, 2], 3)
    # per frame: mean(b) = lat - 8, mean(a) = lat + 7 (end-to-end = latency + 2 + offset)
    assert p["ratio_per_frame_median"] == pytest.approx(round(142.0 / 157.0, 3))
    assert p["frames_faster"] == 3 and p["identical_poses"] == 3 and p["identical_inliers"] == 3
    other = [_node("a", 0.0), _node("b", 0.0, pose=(1.0, 2.0, 3.0001, 0.0, 0.0, 0.0, 1.0), inliers="79")]
    (q,) = npf._paired(other, STAMPS)
    assert q["identical_poses"] == 0 and q["identical_inliers"] == 0 and q["ratio_of_p50"] == pytest.approx(1.0)


def test_profiler_steps_follow_the_marks():
    n = _node("a", 0.0)
    for ns in STAMPS:
        n.status[ns][0].update({"prof_converted_ms": "0.1", "prof_extracted_ms": "50.0", "prof_counted_ms": "99.0",
                                "prof_before_receipt_to_callback_ms": "1.5", "prof_dur_texture_ms": "20.0"})
    row = npf._node_row(n, STAMPS, {}, [])
    assert list(row["marks_ms"]) == ["converted", "extracted", "counted"]
    assert row["steps_ms"] == {"callback→converted": 0.1, "converted→extracted": 49.9, "extracted→counted": 49.0}
    assert row["before_callback_ms"] == {"receipt_to_callback": 1.5}
    assert row["extract_parts_ms"] == {"texture": 20.0}
