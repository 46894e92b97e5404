"""Map building on Ray (``--executor ray``) against the local path, on a tiny synthetic scene.

Ray binds to the machine's non-loopback address whatever ``--node-ip-address`` says, so every Ray
run here happens in a private network namespace with only loopback (``unshare -n``, needs root, as
in CI): the test re-executes a small driver script (``ray_map_driver.py``) or the CLI there. The
driver checks that the namespace has only ``lo`` and that the Ray node is on 127.0.0.1.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from map_compare import assert_same_map

HERE = Path(__file__).resolve().parent
MAX_KP = 256
PAIRS = "sequential=3"


def _private_net_available() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0


pytestmark = pytest.mark.skipif(not _private_net_available(),
                                reason="needs `unshare -n` (root) for a loopback-only network namespace")


def in_private_net(argv: list[str], env: dict, timeout: float = 420) -> subprocess.CompletedProcess:
    """Run ``argv`` in a new network namespace that has only loopback (up)."""
    cmd = "ip link set lo up && exec \"$@\""
    return subprocess.run(["unshare", "-n", "sh", "-c", cmd, "sh", *argv], env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from semcond_core.datasets.synthetic import SyntheticConfig, ensure_synthetic

    cache = tmp_path_factory.mktemp("ray_scene")
    return ensure_synthetic("ray-tiny", SyntheticConfig(seed=7, n_map=12, n_test=0, width=256, height=192),
                            cache=cache)


@pytest.fixture(scope="module")
def ray_env(tmp_path_factory):
    ray_tmp = tempfile.mkdtemp(prefix="ray")  # short: Ray's socket paths must stay < 108 bytes
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", SEMCOND_RAY_TMP=ray_tmp, RAY_TMPDIR=ray_tmp,
               PYTHONPATH=os.pathsep.join(p for p in (str(HERE.parent), os.environ.get("PYTHONPATH")) if p))
    yield env
    shutil.rmtree(ray_tmp, ignore_errors=True)


@pytest.fixture(scope="module")
def local_map(scene, tmp_path_factory):
    import torch

    from semcond_core.datasets.sevenscenes import load_7scenes
    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each Ray worker (cpus_per_worker=1): torch CPU results depend on the thread count
    settings = MethodSettings(name="conditioned", max_keypoints=MAX_KP, reasoning=False)
    out = tmp_path_factory.mktemp("local") / "map"
    report = build_map(load_7scenes(scene, "all", kind="synthetic"), out, settings.build(device="cpu"),
                       MapBuildConfig(settings=settings, pairs=PAIRS, progress=False))
    torch.set_num_threads(threads)
    return out, report


@pytest.fixture(scope="module")
def driver(scene, ray_env, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ray_out")
    proc = in_private_net([sys.executable, str(HERE / "ray_map_driver.py"), str(scene), str(out), str(MAX_KP), PAIRS],
                          ray_env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"driver failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return out, json.loads(lines[-1][len("RESULT "):])


def test_ray_runs_on_loopback_only(driver):
    _, res = driver
    assert res["interfaces"] == ["lo"]
    assert res["node_ips"] == ["127.0.0.1"]


def test_ray_map_equals_local_despite_killed_workers(driver, local_map):
    out, res = driver
    local_dir, local_report = local_map
    assert local_report.num_registered == 12 and local_report.num_points > 100
    assert len(res["killed"]) == 2                         # one worker killed while extracting, one while matching
    assert set(res["killed"]).isdisjoint(res["pids_after"])  # ... and both were restarted
    assert res["ray"]["num_points"] == local_report.num_points
    assert res["ray"]["num_registered"] == local_report.num_registered
    assert_same_map(local_dir, out / "ray")


def test_ray_build_resumes_images_and_pairs(driver, local_map):
    out, res = driver
    first, second, third = res["resume"]
    assert first == {"interrupted": "extract 5", "cached_images": 5}
    assert second == {"interrupted": "match 1", "cached_images": 12}
    assert third["num_cached"] == 12 and third["num_extracted"] == 0
    assert 1 <= third["num_pairs_cached"] < third["num_pairs"]
    assert_same_map(local_map[0], out / "resume")


def test_cli_ray_build_and_bad_image(scene, ray_env, tmp_path):
    bad_scene = tmp_path / "scene"
    shutil.copytree(scene, bad_scene)
    bad = sorted(bad_scene.glob("seq-*/*.color.png"))[2]
    bad.write_bytes(b"\x89PNG garbage")
    args = [sys.executable, "-m", "semcond_core.cli", "map", "build", f"7scenes:{bad_scene}", "--out",
            str(tmp_path / "map"), "--max-keypoints", "128", "--no-reasoning", "--pairs", "sequential=2",
            "--device", "cpu", "--executor", "ray", "--workers", "1"]
    proc = in_private_net(args, ray_env)
    assert proc.returncode == 2, proc.stderr[-3000:]
    err_lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("semcond: error:")]
    assert len(err_lines) == 1 and str(bad) in err_lines[0], proc.stderr[-3000:]
    assert "the features of the 11 other images are cached" in err_lines[0]
    assert "Traceback" not in proc.stderr
    bad.unlink()
    shutil.copy(sorted(scene.glob("seq-*/*.color.png"))[2], bad)
    # fixed: the rerun resumes from what the Ray build cached and finishes (on the local executor: the
    # caches do not depend on the executor)
    proc = subprocess.run(args[:-4], env=ray_env, capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1 images extracted, 11 from cache" in proc.stdout
