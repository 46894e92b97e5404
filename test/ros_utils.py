"""Helpers for the ROS tests: one ROS domain per test run, loopback DDS, a small synthetic scene and map.

Every test process picks its own ``ROS_DOMAIN_ID`` (:data:`DOMAIN_ID`) and DDS stays on loopback with
the project's Fast DDS profile (:func:`semcond_ros.dds.apply_dds_env`). The synthetic scene and the
map are cached under the system temp dir (keyed by their settings), never in the repository.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import random
import tempfile
import time
from pathlib import Path

from semcond_ros.dds import apply_dds_env

#: this test run's ROS domain (1..200, avoiding 0, the default everyone else uses)
DOMAIN_ID = int(os.environ.get("SEMCOND_TEST_DOMAIN_ID") or random.Random(os.getpid() ^ time.time_ns()).randint(1, 200))
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
apply_dds_env()

CACHE = Path(tempfile.gettempdir()) / f"semcond-test-cache-{os.getuid()}"

#: the small scene the node tests localize in: 320×240, 16 mapping + 6 test frames
SCENE_NAME = "rostest"
SCENE_CONFIG = dict(seed=7, n_map=16, n_test=6, width=320, height=240)
MAP_SETTINGS = dict(name="conditioned", max_keypoints=1024, reasoning=False)


def ros_env(extra: dict | None = None) -> dict[str, str]:
    from semcond_ros.dds import dds_env

    env = dds_env(domain_id=DOMAIN_ID)
    env.update(extra or {})
    return env


def scene_root() -> Path:
    from semcond_core.datasets.synthetic import SyntheticConfig, ensure_synthetic

    return ensure_synthetic(SCENE_NAME, SyntheticConfig(**SCENE_CONFIG), cache=CACHE)


def scene(frames: str = "all"):
    from semcond_core.datasets.sevenscenes import load_7scenes

    return load_7scenes(str(scene_root()), frames)


def map_dir() -> Path:
    """A map of the scene's mapping frames (built once per settings and cached)."""
    return cached_map(SCENE_NAME, SCENE_CONFIG, scene)


def cached_map(scene_name: str, scene_config: dict, frames_of) -> Path:
    """A map of ``frames_of("train")`` (the mapping frames of the synthetic scene ``scene_name`` with
    ``scene_config``), built once per settings and cached."""
    import json

    import torch

    from semcond_core.errors import MapError
    from semcond_core.mapbundle import MethodSettings

    torch.set_num_threads(2)
    key = json.dumps({"scene": scene_config, "map": MAP_SETTINGS}, sort_keys=True)
    if scene_name != SCENE_NAME:
        key = json.dumps({"name": scene_name, "scene": scene_config, "map": MAP_SETTINGS}, sort_keys=True)
    out = CACHE / f"map-{hashlib.sha1(key.encode()).hexdigest()[:10]}"
    stamp = out / ".semcond-test-key"
    if (out / "map.yaml").is_file() and stamp.is_file() and stamp.read_text() == key:
        try:  # still readable by the current code, and built with the features it extracts now?
            from semcond_core.localization import Localizer, LocalizerConfig

            Localizer.from_map(out, LocalizerConfig(device="cpu")).bundle.close()
            return out
        except MapError:
            shutil.rmtree(out, ignore_errors=True)
    from semcond_core.mapping import MapBuildConfig, build_map

    settings = MethodSettings(**MAP_SETTINGS)
    method = settings.build(device="cpu")
    build_map(frames_of("train"), out, method, MapBuildConfig(settings=settings, progress=False))
    stamp.write_text(key)
    return out


def status_values(status) -> dict[str, str]:
    """A frame status' (or diagnostic status') key/value pairs as a dict."""
    return {kv.key: kv.value for kv in status.values}


def synthetic_test_frames_and_map(scene_name: str):
    """The test frames of the synthetic preset ``scene_name`` and a cached map of its mapping frames."""
    from semcond_core.datasets.synthetic import load_synthetic

    cache = CACHE / "synthetic"
    frames_of = lambda sel: load_synthetic(scene_name, sel, cache=cache)  # noqa: E731
    return frames_of("test").images, cached_map(scene_name, {"preset": scene_name}, frames_of)


class NodeIO:
    """Publishers/subscribers around one :class:`~semcond_ros.harness.LocalizerProcess`, with everything
    received kept by stamp: ``poses``, ``poses_cov``, ``status`` (frame status), ``diagnostics``."""

    def __init__(self, client, proc, compressed: str | None = None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image

        from semcond_ros.conversions import stamp_to_ns

        self.client, self.proc = client, proc
        node = client.node
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = node.create_publisher(Image, proc.topic("image"), qos)
        self.pub_info = node.create_publisher(CameraInfo, proc.topic("camera_info"), qos)
        self.pub_compressed = node.create_publisher(CompressedImage, proc.topic(compressed), qos) if compressed else None
        self.poses: dict[int, object] = {}
        self.poses_cov: dict[int, object] = {}
        self.status: dict[int, object] = {}
        self.diagnostics: list[dict] = []
        key = lambda m: stamp_to_ns(m.header.stamp)  # noqa: E731
        node.create_subscription(PoseStamped, proc.topic("pose"), lambda m: self.poses.__setitem__(key(m), m), 50)
        node.create_subscription(PoseWithCovarianceStamped, proc.topic("pose_with_covariance"),
                                 lambda m: self.poses_cov.__setitem__(key(m), m), 50)
        node.create_subscription(DiagnosticArray, f"{proc.node_name}/frame_status",
                                 lambda m: self.status.__setitem__(key(m), m.status[0]), 50)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith(self.proc.node_name + ":"):
                self.diagnostics.append({"level": st.level, "message": st.message, **status_values(st)})

    def wait_ready(self, timeout: float = 300.0) -> None:
        from semcond_ros.harness import wait_until_ready

        wait_until_ready(self.client, self.proc, self.pub_image, timeout=timeout)

    def send(self, image, camera, stamp_ns: int, frame_id: str = "camera_optical") -> None:
        from semcond_ros import conversions as conv

        if camera is not None:
            self.pub_info.publish(conv.camera_to_info_msg(camera, stamp_ns, frame_id))
        self.pub_image.publish(conv.numpy_to_image_msg(image, stamp_ns=stamp_ns, frame_id=frame_id))

    def wait_answer(self, stamp_ns: int, timeout: float = 120.0) -> bool:
        return self.client.wait_for(lambda: stamp_ns in self.status, timeout, abort=lambda: not self.proc.alive)

    def send_frame(self, frame, stamp_ns: int):
        """Publish a dataset frame (image + its camera) at ``stamp_ns`` and return its frame status."""
        self.send(frame.load_image(), frame.camera, stamp_ns)
        assert self.wait_answer(stamp_ns), f"no answer for the frame at {stamp_ns}:\n{self.proc.log_tail()}"
        return self.status[stamp_ns]

    def localize_in_sequence(self, frames, start_ns: int, dt_ns: int) -> None:
        """Send ``frames`` ``dt_ns`` apart from ``start_ns`` and require each to be localized (a tracking prior)."""
        for k, frame in enumerate(frames):
            st = self.send_frame(frame, start_ns + k * dt_ns)
            assert status_values(st)["localized"] == "true", st.message

    def last_diag(self) -> dict | None:
        return self.diagnostics[-1] if self.diagnostics else None

    def wait_diag(self, predicate, timeout: float = 30.0) -> dict | None:
        ok = self.client.wait_for(lambda: bool(self.diagnostics) and predicate(self.diagnostics[-1]), timeout,
                                  abort=lambda: not self.proc.alive)
        return self.diagnostics[-1] if ok else None
