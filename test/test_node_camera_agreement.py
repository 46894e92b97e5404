"""The node and a CameraInfo that is not the camera a map estimated by SfM (issue #16): one warning that names
``semcond map align --refine --camera``, not repeated for the same CameraInfo, and none for a CameraInfo that
agrees with the map's camera. Real node process, real DDS on loopback; the map is the cached synthetic one
with its camera marked as estimated in ``map.yaml`` (as an SfM build writes it)."""
from __future__ import annotations

import shutil

import pytest

pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO, status_values  # noqa: E402

from semcond_core.mapbundle import MAP_YAML, read_map_yaml, write_map_yaml  # noqa: E402
from semcond_core.types import Camera  # noqa: E402
from semcond_ros.harness import LocalizerProcess, RosClient  # noqa: E402

T0 = 1_760_000_000 * 1_000_000_000


@pytest.fixture(scope="module")
def estimated_map(tmp_path_factory):
    m = tmp_path_factory.mktemp("estimated_camera_map") / "map"
    shutil.copytree(ros_utils.map_dir(), m)
    meta = read_map_yaml(m)
    for cam in meta["cameras"]:
        cam["intrinsics"] = "estimated"
        cam.pop("calibration", None)
    write_map_yaml(m / MAP_YAML, meta)
    return m


def test_camera_info_unlike_the_estimated_map_camera_is_warned_once(estimated_map):
    frames = ros_utils.scene("test").images
    client = RosClient("test_camera_agreement_client", domain_id=DOMAIN_ID)
    proc = LocalizerProcess(estimated_map, params={"qos": "reliable", "num_threads": 2, "gate": False},
                            domain_id=DOMAIN_ID).start()
    try:
        io = NodeIO(client, proc)
        io.wait_ready()
        io.send_frame(frames[0], T0)                      # the map's own camera: no warning
        assert "estimated by SfM" not in proc.log_text()
        K = frames[0].camera.K
        other = Camera("PINHOLE", frames[0].camera.width, frames[0].camera.height,
                       (1.03 * K[0, 0], 1.03 * K[1, 1], K[0, 2] + 4.0, K[1, 2]))
        for k in range(3):                                # the same other camera three times: one warning
            ns = T0 + (k + 1) * 100_000_000
            io.send(frames[k].load_image(), other, ns)
            assert io.wait_answer(ns), proc.log_tail()
        log = proc.log_text()
        assert log.count("estimated by SfM") == 1, log
        line = next(ln for ln in log.splitlines() if "estimated by SfM" in ln)
        assert "map align MAP --to POSES --refine --camera FILE" in line and "differ from the map's camera" in line
        assert proc.alive
    finally:
        proc.stop()
        client.close()


def test_camera_info_with_a_wrong_focal_length_is_refused_not_published():
    """A CameraInfo 20 % off in focal length (another lens, a stale calibration file) still gives PnP a pose with
    hundreds of inliers, tens of centimetres off under a millimetre covariance; the camera-fit check
    (semcond_core.focal_check) refuses it as camera_mismatch — counted, nothing published — and the right
    CameraInfo localizes again."""
    from semcond_core.focal_check import with_focal_scale

    frames = ros_utils.scene("test").images
    client = RosClient("test_camera_fit_client", domain_id=DOMAIN_ID)
    proc = LocalizerProcess(ros_utils.map_dir(), params={"qos": "reliable", "num_threads": 2, "gate": False},
                            domain_id=DOMAIN_ID).start()
    try:
        io = NodeIO(client, proc)
        io.wait_ready()
        wrong = with_focal_scale(frames[0].camera, 1.2)
        for k in range(2):
            ns = T0 + 10 ** 9 + k * 100_000_000
            io.send(frames[k].load_image(), wrong, ns)
            assert io.wait_answer(ns), proc.log_tail()
            st = status_values(io.status[ns])
            assert st["localized"] == "false" and st.get("refusal") == "camera_mismatch", io.status[ns].message
            assert "the inliers put the focal length at" in io.status[ns].message
            assert ns not in io.poses and ns not in io.poses_cov
        st = io.send_frame(frames[2], T0 + 2 * 10 ** 9)   # the camera's own CameraInfo
        assert status_values(st)["localized"] == "true", st.message
        d = io.wait_diag(lambda d: int(d.get("refused_camera_mismatch", 0)) >= 2, timeout=30)
        assert d is not None, io.last_diag()
        assert proc.alive
    finally:
        proc.stop()
        client.close()
