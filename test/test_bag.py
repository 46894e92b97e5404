"""Bags: ``semcond bag write`` → read back (MCAP and sqlite3), the ``bag:`` dataset, bad bags, and the
replay evaluation through a real localizer node."""
from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

pytest.importorskip("rosbags")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID  # noqa: E402

from semcond_core.datasets import load_dataset  # noqa: E402
from semcond_core.datasets.bag import (GT_TOPIC, camera_from_info, image_to_bgr8, pose_from_ros,  # noqa: E402
                                       resolve_bag_path, stamp_name, stamp_to_ns)
from semcond_core.errors import DatasetError, InputError, MapError  # noqa: E402
from semcond_ros.bag import T0_NS, read_bag_messages, staging_prefix, summarize_bag, write_bag  # noqa: E402

IMAGE_TOPIC, INFO_TOPIC = "/camera/image_raw", "/camera/camera_info"


#: the test frames are not a continuous trajectory (~1 m / 60° apart at 4 Hz): no motion gate
NO_GATE = {"gate": False}


@pytest.fixture(scope="module")
def frames():
    return ros_utils.scene("test")


@pytest.fixture(scope="module")
def bags(frames, tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    return {
        "mcap": write_bag(frames, root / "bag_mcap.mcap", rate_hz=4.0, progress=False),
        "db3": write_bag(frames, root / "bag_db3.db3", rate_hz=4.0, progress=False),
    }


@pytest.mark.parametrize("storage", ["mcap", "db3"])
def test_write_then_read_back(bags, frames, storage):
    bag = bags[storage]
    assert (bag / f"{bag.name}.{storage}").is_file() and (bag / "metadata.yaml").is_file()
    n = len(frames)
    stamps = [T0_NS + i * 250_000_000 for i in range(n)]
    images = read_bag_messages(bag, IMAGE_TOPIC)
    infos = read_bag_messages(bag, INFO_TOPIC)
    gts = read_bag_messages(bag, GT_TOPIC)
    assert len(images) == len(infos) == len(gts) == n
    for i, frame in enumerate(frames):
        for ts, msg in (images[i], infos[i], gts[i]):
            assert ts == stamps[i] and stamp_to_ns(msg.header.stamp) == stamps[i]
        img = images[i][1]
        assert img.encoding == "bgr8" and img.header.frame_id == "camera"
        np.testing.assert_array_equal(image_to_bgr8(img), frame.load_image())
        assert camera_from_info(infos[i][1]) == frame.camera
        gt = gts[i][1]
        assert gt.header.frame_id == "map"
        np.testing.assert_allclose(pose_from_ros(gt.pose).matrix, frame.cam_from_world.matrix, atol=1e-9)
        np.testing.assert_allclose([gt.pose.position.x, gt.pose.position.y, gt.pose.position.z],
                                   frame.cam_from_world.center, atol=1e-9)


def test_bag_paths_and_no_overwrite(bags, frames):
    assert resolve_bag_path(str(bags["db3"]) + ".db3") == bags["db3"]
    assert resolve_bag_path(str(bags["mcap"]) + ".mcap") == bags["mcap"]
    assert resolve_bag_path(bags["mcap"] / "bag_mcap.mcap").is_file()  # the storage file itself also works
    with pytest.raises(InputError, match="exists already"):
        write_bag(frames, str(bags["mcap"]) + ".mcap", progress=False)
    with pytest.raises(DatasetError, match="does not exist"):
        resolve_bag_path(bags["mcap"].parent / "nothing_here")


@pytest.mark.parametrize("storage", ["mcap", "db3"])
def test_bag_dataset(bags, frames, storage):
    ds = load_dataset(f"bag:{bags[storage]}", "all")
    assert ds.kind == "bag" and len(ds) == len(frames)
    for i, (im, frame) in enumerate(zip(ds, frames)):
        assert im.name == stamp_name(T0_NS + i * 250_000_000)
        assert im.camera == frame.camera
        np.testing.assert_allclose(im.cam_from_world.matrix, frame.cam_from_world.matrix, atol=1e-9)
        np.testing.assert_array_equal(im.load_image(), frame.load_image())
    odd = load_dataset(f"bag:{bags[storage]}", "odd")
    assert odd.names == ds.names[1::2]


def test_cli_bag_write(frames, tmp_path):
    from semcond_core.cli import main

    os.environ.setdefault("SEMCOND_CACHE", str(ros_utils.CACHE))
    spec = f"7scenes:{ros_utils.scene_root()}"
    assert main(["bag", "write", spec, "--frames", "test", "--out", str(tmp_path / "cli.db3"), "--rate", "2"]) == 0
    s = summarize_bag(tmp_path / "cli.db3")
    assert s.num_images == len(frames) and s.encoding == "bgr8" and len(s.ground_truth) == len(frames)
    assert s.image_stamps[1] - s.image_stamps[0] == 500_000_000
    assert main(["bag", "write", spec, "--out", str(tmp_path / "bad"), "--rate", "0"]) == 2


# --------------------------------------------------------------------------------------- bad bags

def _custom_bag(path, encoding="bgr8", with_gt=True, with_image=True):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from semcond_ros.bag import _Msgs

    m = _Msgs()
    frame = ros_utils.scene("test")[0]
    img = frame.load_image()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ci = w.add_connection(INFO_TOPIC, "sensor_msgs/msg/CameraInfo", typestore=m.store)
        w.write(ci, T0_NS, m.serialize(m.camera_info(frame.camera, T0_NS)))
        if with_image:
            c = w.add_connection(IMAGE_TOPIC, "sensor_msgs/msg/Image", typestore=m.store)
            msg = m.image(img, T0_NS)
            msg.encoding = encoding
            w.write(c, T0_NS, m.serialize(msg))
        if with_gt:
            g = w.add_connection(GT_TOPIC, "geometry_msgs/msg/PoseStamped", typestore=m.store)
            w.write(g, T0_NS, m.serialize(m.pose_stamped(frame.cam_from_world, T0_NS)))
    return path


def test_bad_bags_give_clear_errors(tmp_path, bags):
    with pytest.raises(DatasetError, match="/ground_truth/pose"):
        summarize_bag(_custom_bag(tmp_path / "nogt", with_gt=False))
    with pytest.raises(DatasetError, match="no sensor_msgs/msg/Image"):
        summarize_bag(_custom_bag(tmp_path / "noimg", with_image=False))
    with pytest.raises(DatasetError, match="yuv422"):
        summarize_bag(_custom_bag(tmp_path / "yuv", encoding="yuv422"))
    # truncated: half of the storage file of a good bag
    import shutil

    trunc = tmp_path / "trunc"
    shutil.copytree(bags["mcap"], trunc)
    src = trunc / "bag_mcap.mcap"
    (trunc / "trunc.mcap").write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    src.unlink()
    meta = (trunc / "metadata.yaml").read_text().replace("bag_mcap.mcap", "trunc.mcap")
    (trunc / "metadata.yaml").write_text(meta)
    with pytest.raises(DatasetError, match="trunc"):
        summarize_bag(trunc)
    with pytest.raises(DatasetError):
        load_dataset(f"bag:{trunc}")


def test_a_folder_without_metadata_is_named_not_a_bag(tmp_path, bags):
    """rosbags said "Expected metadata file '<the folder>' does not exist" (the folder as a metadata file)."""
    import shutil

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError) as err:
        load_dataset(f"bag:{empty}")
    assert str(err.value).startswith(f"{empty} is not a rosbag2 bag: the folder has no metadata.yaml; pass the "
                                     "folder"), str(err.value)
    only = tmp_path / "only"                    # the storage file copied without its metadata.yaml
    only.mkdir()
    shutil.copy(bags["mcap"] / "bag_mcap.mcap", only)
    with pytest.raises(DatasetError, match="no metadata.yaml [(]it holds bag_mcap.mcap: copy the bag's whole folder"):
        summarize_bag(only)


# --------------------------------------------------------------------------------------- replay

@pytest.fixture(scope="module")
def map_dir():
    return ros_utils.map_dir()


def test_replay_ack_scores_every_frame(bags, frames, map_dir, tmp_path):
    from semcond_ros.replay import ReplayConfig, run_replay, write_outputs

    res = run_replay(ReplayConfig(bag=str(bags["mcap"]), map_dir=str(map_dir), rate="ack", domain_id=DOMAIN_ID,
                                  node_params=NO_GATE,
                                  progress=False))
    assert res.ok, res.error
    assert res.node_exit_code == 0
    assert res.frames_sent == len(frames)
    assert res.frames_answered + res.frames_dropped == res.frames_sent
    assert res.frames_dropped == 0 and res.frames_timed_out == 0  # ack pacing waits for every answer
    m = res.metrics
    assert m.num_queries == len(frames)
    assert m.localized_fraction >= (len(frames) - 1) / len(frames)
    assert m.median_translation_m < 0.05 and m.median_rotation_deg < 1.0
    assert m.recall["0.25m,2deg"] >= (len(frames) - 1) / len(frames)
    assert len(res.latencies_ms) == res.frames_answered and min(res.latencies_ms) > 0
    js, png = tmp_path / "r.json", tmp_path / "r.png"
    write_outputs(res, str(js), str(png))
    data = json.loads(js.read_text())
    for key in ("median_translation_m", "median_rotation_deg", "localized_fraction", "recall", "latency_ms_p50",
                "latency_ms_p95", "frames_sent", "poses_received", "frames_dropped"):
        assert key in data, key
    assert data["frames_sent"] == len(frames) and data["poses_received"] == res.poses_received
    assert data["latency_ms_p95"] >= data["latency_ms_p50"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "queries" in res.format_summary()
    # warm-up frames (the first image, stamps outside the bag) were answered and are in no figure
    assert res.warmup_frames == 2 and data["warmup_frames"] == 2
    assert set(res.sent_stamps) == set(f for f in res.sent_stamps if f > 1_000_000_010)
    assert data["load_average"]["cores"] >= 1 and "after" in data["load_average"]
    assert "warm-up frames not counted" in res.format_summary() and "load average" in res.format_summary()


def test_replay_fixed_rate_counts_drops_and_node_death(bags, frames, map_dir, tmp_path):
    """At 20 Hz the node (≈1 frame/s here) drops frames: each is answered or counted as dropped. Killing
    the node mid-replay ends it with a clear error and keeps what was measured."""
    from semcond_ros.replay import ReplayConfig, run_replay, write_outputs

    res = run_replay(ReplayConfig(bag=str(bags["db3"]), map_dir=str(map_dir), rate="20", timeout=60,
                                  node_params=NO_GATE,
                                  domain_id=DOMAIN_ID, progress=False))
    assert res.ok, res.error
    assert res.frames_sent == len(frames)
    assert res.frames_answered + res.frames_dropped == res.frames_sent
    assert res.frames_answered >= 1
    assert res.metrics.num_queries == len(frames)  # unanswered frames count as not localized
    assert res.metrics.localized_fraction <= res.frames_answered / len(frames)

    def kill_after_two(i, proc):
        if i == 1:
            os.kill(proc.pid, signal.SIGKILL)

    res = run_replay(ReplayConfig(bag=str(bags["mcap"]), map_dir=str(map_dir), rate="ack", timeout=60,
                                  node_params=NO_GATE,
                                  domain_id=DOMAIN_ID, progress=False, on_frame=kill_after_two))
    assert not res.ok and "died" in res.error
    assert res.node_exit_code == -signal.SIGKILL
    # the kill lands asynchronously: a third frame may go out before the death is noticed
    assert res.frames_answered == 2 and res.frames_sent in (2, 3)
    js = tmp_path / "partial.json"
    write_outputs(res, str(js), None)
    data = json.loads(js.read_text())
    assert data["complete"] is False and data["frames_sent"] == res.frames_sent and "died" in data["error"]
    assert data["num_queries"] == res.frames_sent and data["frames_answered"] == 2
    assert data["node_log"] and os.path.exists(data["node_log"])  # kept for a node that died
    os.unlink(data["node_log"])


def test_replay_bad_input_fails_before_starting_a_node(bags, tmp_path):
    from semcond_core.cli import main
    from semcond_ros.replay import ReplayConfig, run_replay

    with pytest.raises(MapError, match="does not exist"):
        run_replay(ReplayConfig(bag=str(bags["mcap"]), map_dir=str(tmp_path / "nomap"), domain_id=DOMAIN_ID))
    with pytest.raises(InputError, match="--rate"):
        run_replay(ReplayConfig(bag=str(bags["mcap"]), map_dir=str(tmp_path), rate="fast", domain_id=DOMAIN_ID))
    nogt = _custom_bag(tmp_path / "nogt", with_gt=False)
    assert main(["bag", "eval", str(nogt), "--map", str(tmp_path)]) == 2


def test_parse_rate_and_up_axis(frames):
    from semcond_ros.replay import parse_rate, up_axis

    assert parse_rate("ack") == "ack" and parse_rate("Recorded") == "recorded" and parse_rate("12.5") == 12.5
    for bad in ("0", "-3", "nan", "fast"):
        with pytest.raises(InputError):
            parse_rate(bad)
    # the synthetic room has z up (7-Scenes layout, camera y pointing down)
    assert up_axis([f.cam_from_world for f in frames]) == 2


def test_replay_over_a_real_strecha_scene(shared_data, tmp_path):
    """Real photos end to end: map from fountain-P11's even frames (known poses), bag of its odd frames,
    replayed through the node. Neighbouring Strecha frames overlap strongly, so every query must be
    localized; 5 cm / 1° is loose for this metric scene (measured: sub-centimetre)."""
    import torch

    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map
    from semcond_ros.replay import ReplayConfig, run_replay

    scene = f"strecha:{shared_data / 'strecha' / 'fountain-P11'}"
    torch.set_num_threads(2)
    settings = MethodSettings(name="conditioned", max_keypoints=1024, reasoning=False)
    build_map(load_dataset(scene, "even"), tmp_path / "map", settings.build(device="cpu"),
              MapBuildConfig(settings=settings, progress=False))
    queries = load_dataset(scene, "odd")
    bag = write_bag(queries, tmp_path / "odd.mcap", rate_hz=2.0, progress=False)
    res = run_replay(ReplayConfig(bag=str(bag), map_dir=str(tmp_path / "map"), rate="ack", domain_id=DOMAIN_ID,
                                  node_params=NO_GATE,
                                  progress=False))
    assert res.ok, res.error
    assert res.frames_sent == len(queries) and res.frames_answered == len(queries)
    assert res.metrics.localized_fraction == 1.0
    assert res.metrics.median_translation_m < 0.05 and res.metrics.median_rotation_deg < 1.0


def test_failure_line_groups_the_reasons_and_points_at_no_gate():
    from semcond_ros.replay import describe_failures

    assert describe_failures({}) is None
    line = describe_failures({
        1: "held: inconsistent with the tracking prior, moved 2.15 m / 44.8 deg in 0.10 s (limit 0.35 m / 17.0 deg)",
        2: "held: inconsistent with the tracking prior, moved 1.03 m / 16.7 deg in 0.20 s (limit 0.55 m / 29.0 deg)",
        3: "only 23 2D-3D matches (< 30)", 4: "only 7 2D-3D matches (< 30)", 5: "only 12 2D-3D matches (< 30)"})
    assert line.startswith("not localized: 5 answered frames — 3× only N 2D-3D matches (< N), 2× held"), line
    assert "--no-gate" in line and "\n" not in line
    assert "--no-gate" not in describe_failures({1: "ambiguous: two poses 3.1 m apart"})


def test_failed_write_leaves_no_bag_and_the_rerun_writes_it(frames, tmp_path):
    """An unreadable frame in the middle: before, the bag of the frames written so far stayed at --out, valid
    to every reader (bag eval scored it as if complete), and the rerun refused it ('exists already')."""
    from dataclasses import replace

    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG not really")
    broken = replace(frames, images=tuple(replace(im, image_path=junk) if k == 2 else im
                                          for k, im in enumerate(frames.images)))
    out = tmp_path / "bags" / "run.mcap"
    with pytest.raises(DatasetError, match="junk.png"):
        write_bag(broken, out, progress=False)
    assert not (tmp_path / "bags" / "run").exists() and not any((tmp_path / "bags").iterdir())
    bag = write_bag(frames, out, progress=False)
    assert bag == tmp_path / "bags" / "run" and (bag / "run.mcap").is_file()
    assert summarize_bag(bag).num_images == len(frames)
    assert sorted(p.name for p in (tmp_path / "bags").iterdir()) == ["run"]


def test_a_writer_that_cannot_open_leaves_no_staging_folder(frames, tmp_path):
    """``writer.open()`` inside the cleanup: a bag path whose staging folder and the writer's folder in it fit in
    PATH_MAX (4096 bytes) but not the storage file in that (``open`` makes the folder, then fails on the file) —
    before, the staging folder `.NAME.partial-*` stayed behind."""
    name = "b" * 200
    staging = staging_prefix(name) + "12345678"      # mkdtemp's random part: 8 characters
    low = 4095 - len(f"/{staging}/{name}")           # parent + "/STAGING/NAME" < 4096 <= that + "/NAME.mcap"
    parent = tmp_path
    while len(str(parent)) < low - 99:
        parent = parent / ("d" * min(200, low - len(str(parent)) - 2))
    parent.mkdir(parents=True)
    inner = parent / staging / name
    assert len(str(inner)) < 4095 < len(str(inner / f"{name}.mcap"))
    with pytest.raises(OSError, match="too long"):
        write_bag(frames, parent / f"{name}.mcap", progress=False)
    assert not any(parent.iterdir()), sorted(p.name[-20:] for p in parent.iterdir())


def test_the_next_write_removes_the_staging_folder_of_a_killed_write(frames, tmp_path):
    """SIGKILL runs no cleanup, so a killed write left `.NAME.partial-*` next to the bag for good (before: remove it
    by hand). Now the folder names the writer's pid and host, and the next write of that bag removes it when that
    process is gone — not a live write's folder, not another host's (a shared disk), not an older pid-less one."""
    import socket
    import subprocess
    import sys

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    out = tmp_path / "bags" / "run.mcap"
    (tmp_path / "bags").mkdir()
    host = socket.gethostname()
    left = {k: tmp_path / "bags" / (staging_prefix("run", pid, h) + "abcd1234")
            for k, pid, h in (("killed", gone.pid, host), ("live", os.getpid(), host), ("other_host", gone.pid,
                              host + "-elsewhere"))}
    left["old_name"] = tmp_path / "bags" / ".run.partial-abcd1234"
    for p in left.values():
        (p / "run").mkdir(parents=True)
        (p / "run" / "run.mcap").write_bytes(b"half a bag")
    bag = write_bag(frames, out, progress=False)
    assert summarize_bag(bag).num_images == len(frames)
    assert not left["killed"].exists()
    assert all(left[k].is_dir() for k in ("live", "other_host", "old_name"))
    assert sorted(p.name for p in (tmp_path / "bags").iterdir()) == sorted([p.name for k, p in left.items()
                                                                           if k != "killed"] + ["run"])


def test_a_stale_staging_folder_that_cannot_be_removed_is_said_so(frames, tmp_path, caplog):
    """A killed write's folder that cannot be removed (another user's, an immutable file: here `chattr +i`, which
    stops root too) was removed with ``ignore_errors`` and reported "removed" on every write while it stayed; now
    the warning says it could not be and to remove it by hand, and the write goes on. A staging name whose pid no
    process can have (hand-made) is stale, not an OverflowError out of ``bag write``."""
    import logging
    import shutil
    import subprocess
    import sys

    if shutil.which("chattr") is None:
        pytest.skip("no chattr to make a folder unremovable")
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    bags = tmp_path / "bags"
    stuck = bags / (staging_prefix("run", gone.pid) + "abcd1234")
    (stuck / "run").mkdir(parents=True)
    (stuck / "run" / "run.mcap").write_bytes(b"half a bag")
    huge = bags / (staging_prefix("run", 10 ** 20) + "abcd1234")
    huge.mkdir()
    if subprocess.run(["chattr", "+i", str(stuck / "run")], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not permitted here (needs CAP_LINUX_IMMUTABLE and a filesystem that has it)")
    try:
        with caplog.at_level(logging.WARNING):
            bag = write_bag(frames, bags / "run.mcap", progress=False)
        assert summarize_bag(bag).num_images == len(frames)
        assert (stuck / "run" / "run.mcap").exists() and not huge.exists()
        said = [r.getMessage() for r in caplog.records if str(stuck) in r.getMessage()]
        assert len(said) == 1 and said[0].startswith(f"could not remove {stuck}") and "by hand" in said[0], said
    finally:
        subprocess.run(["chattr", "-i", str(stuck / "run")], capture_output=True)


def test_a_long_bag_name_still_has_a_staging_folder(frames, tmp_path):
    """The staging folder's name is the bag's plus ~20 characters, plus the writer's pid and host since session 14:
    a bag name a directory may have (here 240 bytes) gave a folder name over 255 bytes, and `bag write` died on
    ``mkdtemp`` (File name too long) before any frame — for names of 165–233 bytes too on a host with a long
    name. The name is cut in the folder's name; the stale-folder clean-up reads the same cut name."""
    import subprocess
    import sys

    name = "r" * 240
    assert len(staging_prefix(name, 4194304, "h" * 64) + "abcd1234") <= 255
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    stale = tmp_path / (staging_prefix(name, gone.pid) + "abcd1234")
    stale.mkdir()
    bag = write_bag(frames, tmp_path / f"{name}.mcap", progress=False)
    assert bag.name == name and summarize_bag(bag).num_images == len(frames)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
