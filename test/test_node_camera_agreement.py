"""The node and a CameraInfo that is not the camera a map estimated by SfM (issue #16): one warning that names
``semcond map align --refine --camera``, not repeated for the same CameraInfo, and none for a CameraInfo that
agrees with the map's camera. Real node process, real DDS on loopback; the map is the cached synthetic one
with its camera marked as estimated in ``map.yaml`` (as an SfM build writes it)."""
from __future__ import annotations

import shutil

import pytest

pytest.importorskip("rclpy")

import ros_utils  # noqa: E402
from ros_utils import DOMAIN_ID, NodeIO  # noqa: E402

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
