"""Poses from a bag topic at its own rate (issue #16: `map align --to` a motion-capture or odometry topic):
the interpolated pose stream, the camera's mount from ``/tf_static``, bags without calibration, and
``map build`` / ``map align`` with ``--pose-topic`` on real bags."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

import ros_utils  # noqa: E402

from semcond_core.alignment import Similarity  # noqa: E402
from semcond_core.cli import main as cli_main  # noqa: E402
from semcond_core.datasets import load_dataset  # noqa: E402
from semcond_core.datasets.bag_poses import BagPoseSource, chain, parse_transform  # noqa: E402
from semcond_core.errors import DatasetError, InputError  # noqa: E402
from semcond_core.motion import so3_exp  # noqa: E402
from semcond_core.pose_stream import AFTER_STREAM, BEFORE_STREAM, GAP, PoseStream  # noqa: E402
from semcond_core.types import Pose  # noqa: E402
from semcond_ros.bag import T0_NS, frame_stamps, write_bag  # noqa: E402

RATE_HZ = 4.0
HALF_SPAN_NS = 5_000_000            # odometry samples 5 ms either side of each image stamp
KNOWN = Similarity(2.5, so3_exp(np.array([0.2, -0.7, 0.3])), np.array([10.0, -3.0, 1.5]))
#: the camera in base_link: base_link → camera_link (lever arm + a small yaw), camera_link → optical frame
LINK_IN_BASE = Pose.from_qt([np.cos(0.1), 0.0, 0.0, np.sin(0.1)], [0.12, -0.03, 0.25])
OPTICAL_IN_LINK = Pose.from_qt([0.5, -0.5, 0.5, -0.5], [0.0, 0.0, 0.0])   # REP-103 body → optical axes
CAMERA_IN_BASE = LINK_IN_BASE @ OPTICAL_IN_LINK


def _close(a: Pose, b: Pose, atol: float = 1e-9) -> bool:
    return bool(np.allclose(a.R, b.R, atol=atol) and np.allclose(a.t, b.t, atol=atol))


# ------------------------------------------------------------------------------------------- the stream

def _screw_stream(stamps_ns):
    """A body moving at constant velocity and turning at a constant rate about a fixed axis: lerp + slerp
    is exact on it."""
    w, v = np.array([0.3, -0.2, 0.9]), np.array([0.5, 0.1, -0.2])
    R0, p0 = so3_exp(np.array([0.1, 0.2, 0.3])), np.array([1.0, 2.0, 3.0])

    def at(ns):
        t = (ns - T0_NS) * 1e-9
        return so3_exp(w * t) @ R0, p0 + v * t

    samples = [at(ns) for ns in stamps_ns]
    return PoseStream.from_samples(stamps_ns, [r for r, _ in samples], [p for _, p in samples], "odom", "base_link"), at


def test_stream_interpolates_exactly_on_a_constant_screw():
    stamps = T0_NS + np.arange(0, 1_000_000_000, 20_000_000)
    stream, at = _screw_stream(stamps[::-1])          # given out of order: sorted
    for ns in (T0_NS + 7_000_000, T0_NS + 333_333_333, int(stamps[-1]), int(stamps[10])):
        pose, why = stream.world_from_body(ns, 50_000_000)
        R, p = at(ns)
        assert why == "" and np.allclose(pose.R, R, atol=1e-12) and np.allclose(pose.t, p, atol=1e-12)


def test_stream_refuses_stamps_outside_it_and_in_gaps():
    stamps = T0_NS + np.array([0, 20, 40, 200, 220]) * 1_000_000
    stream, _ = _screw_stream(stamps)
    assert stream.world_from_body(T0_NS - 1, 50_000_000) == (None, BEFORE_STREAM)
    assert stream.world_from_body(T0_NS + 221_000_000, 50_000_000) == (None, AFTER_STREAM)
    assert stream.world_from_body(T0_NS + 100_000_000, 50_000_000) == (None, GAP)
    assert stream.world_from_body(T0_NS + 100_000_000, 200_000_000)[0] is not None
    poses, missing = stream.camera_poses([T0_NS + 10_000_000, T0_NS + 100_000_000, T0_NS - 5], Pose.identity(),
                                         max_gap_ns=50_000_000)
    assert poses[0] is not None and poses[1] is None and poses[2] is None
    assert missing == {GAP: 1, BEFORE_STREAM: 1}
    with pytest.raises(InputError, match="empty"):
        PoseStream.from_samples([], np.zeros((0, 3, 3)), np.zeros((0, 3)))


def test_transform_text_and_static_chain():
    p = parse_transform("0.1 0.2 0.3 0 0 0.7071068 0.7071068")     # static_transform_publisher order
    assert np.allclose(p.t, [0.1, 0.2, 0.3]) and np.allclose(p.R @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    for bad in ("1 2 3", "a b c d e f g", "0 0 0 0 0 0 0"):
        with pytest.raises(InputError, match="--body-from-camera"):
            parse_transform(bad)
    static = {("base_link", "camera_link"): LINK_IN_BASE, ("camera_link", "camera_optical"): OPTICAL_IN_LINK,
              ("map", "odom"): Pose.identity()}
    assert _close(chain(static, "base_link", "camera_optical"), CAMERA_IN_BASE)
    assert _close(chain(static, "camera_optical", "/base_link"), CAMERA_IN_BASE.inverse())
    assert chain(static, "base_link", "map") is None


# ------------------------------------------------------------------------------------------- real bags

@pytest.fixture(scope="module")
def frames():
    return ros_utils.scene("train")


def _world_from_body(cam_from_world: Pose, world: Similarity) -> Pose:
    """The body pose (in the ``world`` frame) of the camera whose pose is ``cam_from_world`` in the scene frame."""
    return world.transform_pose(cam_from_world).inverse() @ CAMERA_IN_BASE.inverse()


def _odometry_bag(path: Path, frames, world: Similarity = KNOWN, camera_info: bool | str = True, tf_static: bool = True,
                  offset_ns: int = 0, drop: tuple[int, ...] = ()) -> Path:
    """The frames' images (frame ``camera_optical``, no ground truth) and ``/odom`` (nav_msgs/Odometry, odom →
    base_link) sampled 5 ms either side of each image stamp (plus ``offset_ns``; none around the frames in
    ``drop``), the body turning and moving at a constant rate through the image stamp, so that the pose
    interpolated there is the frame's true pose in ``world``. ``camera_info="zero"``: K = P = 0 (uncalibrated)."""
    from dataclasses import replace

    from rosbags.rosbag2 import StoragePlugin, Writer

    from semcond_ros.bag import _Msgs

    m = _Msgs()
    t = m.store.types
    odom_t, tf_t, ts_t = t["nav_msgs/msg/Odometry"], t["tf2_msgs/msg/TFMessage"], t["geometry_msgs/msg/TransformStamped"]
    pwc_t, twc_t = t["geometry_msgs/msg/PoseWithCovariance"], t["geometry_msgs/msg/TwistWithCovariance"]
    twist_t, vec_t, tr_t = t["geometry_msgs/msg/Twist"], t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Transform"]
    w, v = np.array([0.0, 0.0, 0.8]), np.array([0.4, 0.0, 0.0])      # rad/s and m/s in the body frame

    def pose_msg(p: Pose):
        wxyz = p.qvec
        return m.Pose(position=m.Point(x=p.t[0], y=p.t[1], z=p.t[2]),
                      orientation=m.Quaternion(x=wxyz[1], y=wxyz[2], z=wxyz[3], w=wxyz[0]))

    def transform(parent: str, child: str, p: Pose):
        wxyz = p.qvec
        return ts_t(header=m.header(0, parent), child_frame_id=child,
                    transform=tr_t(translation=vec_t(x=p.t[0], y=p.t[1], z=p.t[2]),
                                   rotation=m.Quaternion(x=wxyz[1], y=wxyz[2], z=wxyz[3], w=wxyz[0])))

    stamps = frame_stamps(len(frames), RATE_HZ)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as wr:
        img_c = wr.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=m.store)
        info_c = wr.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", typestore=m.store)
        odom_c = wr.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=m.store)
        if tf_static:
            tf_c = wr.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=m.store)
            wr.write(tf_c, T0_NS, m.serialize(tf_t(transforms=[
                transform("base_link", "camera_link", LINK_IN_BASE),
                transform("camera_optical", "camera_link", OPTICAL_IN_LINK.inverse())])))   # stored child → parent
        for k, (im, ns) in enumerate(zip(frames.images, stamps)):
            if camera_info:
                info = m.camera_info(im.camera, ns, "camera_optical")
                if camera_info == "zero":
                    info = replace(info, k=np.zeros(9), p=np.zeros(12))
                wr.write(info_c, ns, m.serialize(info))
            wr.write(img_c, ns, m.serialize(m.image(im.load_image(), ns, "camera_optical")))
            if k in drop:
                continue
            body = _world_from_body(im.cam_from_world, world)
            for sign in (-1, 1):
                dt = sign * HALF_SPAN_NS * 1e-9
                moved = body @ Pose(so3_exp(w * dt), v * dt)        # the body's own motion over dt
                sample_ns = ns + sign * HALF_SPAN_NS + offset_ns
                wr.write(odom_c, sample_ns, m.serialize(odom_t(
                    header=m.header(sample_ns, "odom"), child_frame_id="base_link",
                    pose=pwc_t(pose=pose_msg(moved), covariance=np.zeros(36)),
                    twist=twc_t(twist=twist_t(linear=vec_t(x=0.0, y=0.0, z=0.0), angular=vec_t(x=0.0, y=0.0, z=0.0)),
                                covariance=np.zeros(36)))))
    return path


def _truth(frames, world: Similarity = KNOWN) -> list[Pose]:
    return [world.transform_pose(im.cam_from_world) for im in frames.images]


def test_poses_from_odometry_and_tf_static(frames, tmp_path):
    bag = _odometry_bag(tmp_path / "odom", frames)
    ds = load_dataset(f"bag:{bag}", poses=BagPoseSource("/odom"))
    assert len(ds) == len(frames)
    for im, true in zip(ds.images, _truth(frames)):
        assert im.cam_from_world is not None and _close(im.cam_from_world, true, 1e-7), im.name
    plain = load_dataset(f"bag:{bag}")                       # without --pose-topic: no poses (no ground truth)
    assert all(im.cam_from_world is None for im in plain.images)


def test_a_clock_offset_a_dropout_and_an_explicit_mount(frames, tmp_path, caplog):
    bag = _odometry_bag(tmp_path / "late", frames, offset_ns=300_000_000, drop=(3,))
    ds = load_dataset(f"bag:{bag}", poses=BagPoseSource("/odom", time_offset_s=0.3))
    truth = _truth(frames)
    for k, im in enumerate(ds.images):
        if k == 3:
            assert im.cam_from_world is None     # its samples are missing: 0.24 s between the neighbours' > 0.1 s
        else:
            assert _close(im.cam_from_world, truth[k], 1e-7), im.name
    assert "1 in a gap between poses" in caplog.text
    with pytest.raises(DatasetError, match="gives no image a pose"):     # the offset forgotten: 0.3 s off
        load_dataset(f"bag:{bag}", poses=BagPoseSource("/odom", max_gap_s=0.05))
    no_tf = _odometry_bag(tmp_path / "notf", frames, tf_static=False)
    with pytest.raises(DatasetError, match="tracks base_link but the images are in frame camera_optical.*"
                                           "--body-from-camera"):
        load_dataset(f"bag:{no_tf}", poses=BagPoseSource("/odom"))
    wxyz = CAMERA_IN_BASE.qvec
    text = " ".join(f"{x:.17g}" for x in (*CAMERA_IN_BASE.t, wxyz[1], wxyz[2], wxyz[3], wxyz[0]))
    ds = load_dataset(f"bag:{no_tf}", poses=BagPoseSource("/odom", body_from_camera=parse_transform(text)))
    assert all(_close(im.cam_from_world, true, 1e-7) for im, true in zip(ds.images, truth))


def test_bad_pose_topics_are_named(frames, tmp_path):
    bag = _odometry_bag(tmp_path / "odom", frames)
    with pytest.raises(DatasetError, match="no topic /vicon/cam.*/odom \\(nav_msgs/msg/Odometry\\)"):
        load_dataset(f"bag:{bag}", poses=BagPoseSource("/vicon/cam"))
    with pytest.raises(DatasetError, match="/camera/camera_info is sensor_msgs/msg/CameraInfo; --pose-topic takes"):
        load_dataset(f"bag:{bag}", poses=BagPoseSource("/camera/camera_info"))
    with pytest.raises(InputError, match="child frame is base_link"):
        load_dataset(f"bag:{bag}", poses=BagPoseSource("/odom", pose_frame="imu_link"))
    with pytest.raises(InputError, match="reads poses from a bag"):
        load_dataset("synthetic:small", poses=BagPoseSource("/odom"))
    with pytest.raises(InputError, match="--max-pose-gap"):
        BagPoseSource("/odom", max_gap_s=0.0)


def test_a_bag_without_calibration_gets_prior_cameras(frames, tmp_path, caplog):
    """No CameraInfo topic (or one with K = 0, as an uncalibrated driver publishes): the images get the prior
    camera of their size, which `map build` estimates by SfM, instead of an error."""
    from semcond_core.camera_priors import SOURCE_DEFAULT

    for name, kwargs in (("noinfo", dict(camera_info=False)), ("zero_k", dict(camera_info="zero"))):
        bag = _odometry_bag(tmp_path / name, frames, **kwargs)
        ds = load_dataset(f"bag:{bag}")
        w, h = frames.images[0].camera.width, frames.images[0].camera.height
        assert len(ds) == len(frames)
        for im in ds.images:
            assert im.camera_prior is not None and im.camera_prior.source == SOURCE_DEFAULT
            assert (im.camera.width, im.camera.height) == (w, h) and im.camera.params[0] == pytest.approx(1.2 * w)
        assert "have no intrinsics" in caplog.text


def test_map_build_and_map_align_with_a_pose_topic(frames, tmp_path, capsys):
    """`map build bag:B --pose-topic /odom` triangulates in the odometry frame; a map built from the same images'
    ground truth, `map align`ed to that topic, recovers the similarity between the two frames."""
    from semcond_core.mapbundle import MapBundle, read_map_yaml

    odom = _odometry_bag(tmp_path / "odom", frames)
    truth = dict(zip(load_dataset(f"bag:{odom}").names, _truth(frames)))
    common = ["--method", "sift", "--max-keypoints", "512", "--pairs", "sequential=3"]
    built = tmp_path / "built"
    assert cli_main(["map", "build", f"bag:{odom}", "--pose-topic", "/odom", "--out", str(built), *common]) == 0
    assert "map consistency: " in capsys.readouterr().out     # known poses: checked against the images
    with MapBundle.load(built) as b:
        assert len(b.names) == len(frames)
        assert all(_close(p, truth[n], 1e-6) for n, p in zip(b.names, b.poses))
    gt_bag = write_bag(frames, tmp_path / "gt.mcap", rate_hz=RATE_HZ, progress=False)    # same stamps and images
    aligned = tmp_path / "aligned"
    assert cli_main(["map", "build", f"bag:{gt_bag}", "--out", str(aligned), *common]) == 0
    capsys.readouterr()
    assert cli_main(["map", "align", str(aligned), "--to", f"bag:{odom}", "--pose-topic", "/odom"]) == 0
    assert f"scale {KNOWN.scale:.6g}" in capsys.readouterr().out
    sim = Similarity.from_dict(read_map_yaml(aligned)["frame"]["similarity"])
    assert sim.scale == pytest.approx(KNOWN.scale, rel=1e-6)
    assert np.allclose(sim.R, KNOWN.R, atol=1e-6) and np.allclose(sim.t, KNOWN.t, atol=1e-5)
    with MapBundle.load(aligned) as b:
        assert all(np.allclose(p.center, truth[n].center, atol=1e-5) for n, p in zip(b.names, b.poses))


def test_cli_pose_topic_errors(frames, tmp_path, capsys):
    bag = _odometry_bag(tmp_path / "odom", frames, tf_static=False)
    out = str(tmp_path / "m")
    assert cli_main(["map", "build", f"bag:{bag}", "--out", out, "--pose-frame", "base_link"]) == 2
    assert "--pose-frame needs --pose-topic" in capsys.readouterr().err
    assert cli_main(["map", "build", f"bag:{bag}", "--out", out, "--pose-topic", "/odom",
                     "--body-from-camera", "1 2 3"]) == 2
    assert "seven numbers" in capsys.readouterr().err
    assert cli_main(["map", "build", f"bag:{bag}", "--out", out, "--pose-topic", "/odom"]) == 2
    err = capsys.readouterr().err
    assert "--body-from-camera" in err and len(err.strip().splitlines()) == 1


def test_bag_eval_scores_against_an_odometry_topic(tmp_path):
    """The replay through a real node, scored against /odom interpolated at the image stamps (the bag has no
    /ground_truth/pose): the map's frame is the odometry frame here, so the errors are the localizer's own."""
    from ros_utils import DOMAIN_ID

    from semcond_ros.replay import ReplayConfig, run_replay

    test_frames = ros_utils.scene("test")
    identity = Similarity(1.0, np.eye(3), np.zeros(3))
    bag = _odometry_bag(tmp_path / "odom_test", test_frames, world=identity)
    res = run_replay(ReplayConfig(bag=str(bag), map_dir=str(ros_utils.map_dir()), rate="ack", domain_id=DOMAIN_ID,
                                  node_params={"gate": False}, progress=False, poses=BagPoseSource("/odom")))
    assert res.ok, res.error
    truth = _truth(test_frames, identity)
    stamps = frame_stamps(len(test_frames), RATE_HZ)
    assert sorted(res.ground_truth) == stamps
    assert all(_close(res.ground_truth[ns], t, 1e-7) for ns, t in zip(stamps, truth))
    m = res.metrics
    assert m.num_queries == len(test_frames) and m.localized_fraction >= (len(test_frames) - 1) / len(test_frames)
    assert m.median_translation_m < 0.05 and m.median_rotation_deg < 1.0
