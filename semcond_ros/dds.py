"""DDS settings for the processes semcond starts: loopback discovery and a Fast DDS profile.

Fast DDS's default transports lose a large share of 640×480 images at 10–30 Hz with best-effort
QoS. The profile written here uses a 16 MB shared-memory transport plus UDPv4 restricted to
127.0.0.1 and switches the built-in transports off, which delivers every frame between processes
on one machine. Discovery stays on the machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``;
kilted ignores ``ROS_LOCALHOST_ONLY``).

Nothing is forced on users: a variable the user already set is left as it is.
"""
from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from pathlib import Path
from typing import Mapping, MutableMapping

log = logging.getLogger(__name__)

SHM_SEGMENT_BYTES = 16 * 1024 * 1024
#: distributions whose Fast DDS 2.x reads FASTRTPS_DEFAULT_PROFILES_FILE
FAST_DDS_2_DISTROS = ("humble", "iron", "jazzy")

PROFILE_XML = f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- semcond: shared memory ({SHM_SEGMENT_BYTES // (1024 * 1024)} MB segments) + UDPv4 on loopback only. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>semcond_shm</transport_id>
        <type>SHM</type>
        <segment_size>{SHM_SEGMENT_BYTES}</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>semcond_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="semcond_loopback_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>semcond_shm</transport_id>
          <transport_id>semcond_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def profile_path(directory: str | Path | None = None) -> Path:
    """Write (once; content-addressed) the Fast DDS profile and return its path.

    The default location is a per-user folder in the system temp dir, so nothing is written into
    the source tree or an install prefix.
    """
    digest = hashlib.sha1(PROFILE_XML.encode()).hexdigest()[:10]
    if directory is None:
        uid = os.getuid() if hasattr(os, "getuid") else "user"
        directory = Path(tempfile.gettempdir()) / f"semcond-{uid}"
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"fastdds_profile_{digest}.xml"
    if not path.exists() or path.read_text() != PROFILE_XML:
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(PROFILE_XML)
        os.replace(tmp, path)
    return path


def _uses_fastdds(env: Mapping[str, str]) -> bool:
    rmw = env.get("RMW_IMPLEMENTATION", "")
    return rmw in ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")


def dds_env(base: Mapping[str, str] | None = None, domain_id: int | None = None) -> dict[str, str]:
    """Environment for a subprocess that talks ROS: ``base`` (default ``os.environ``) plus
    loopback discovery and the Fast DDS profile, unless ``base`` sets them already.

    ``domain_id`` (when given) overrides ``ROS_DOMAIN_ID``.
    """
    env = dict(os.environ if base is None else base)
    apply_dds_env(env)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
    return env


def apply_dds_env(env: MutableMapping[str, str] | None = None) -> MutableMapping[str, str]:
    """Set the loopback defaults in ``env`` (default: this process's ``os.environ``, which must
    happen before ``rclpy.init``). Returns ``env``."""
    env = os.environ if env is None else env
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    user_profile = env.get("FASTDDS_DEFAULT_PROFILES_FILE") or env.get("FASTRTPS_DEFAULT_PROFILES_FILE")
    if _uses_fastdds(env) and not user_profile:
        path = str(profile_path())
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = path  # Fast DDS 3 (kilted)
        if env.get("ROS_DISTRO") in FAST_DDS_2_DISTROS:  # kilted warns about the old name: set it only here
            env["FASTRTPS_DEFAULT_PROFILES_FILE"] = path
    return env
