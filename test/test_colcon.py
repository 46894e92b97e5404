"""``colcon build`` of the repository as an ament_python package installs the ``localizer`` executable,
the ament index entry, the launch file and the default parameters."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    colcon = str(COLCON) if COLCON.exists() else shutil.which("colcon")
    if colcon is None:
        pytest.skip("colcon is not installed (pip install colcon-common-extensions colcon-ros)")
    tmp = tmp_path_factory.mktemp("colcon")
    out = subprocess.run(
        [colcon, "--log-base", str(tmp / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(tmp / "build"), "--install-base", str(tmp / "install"),
         "--event-handlers", "console_direct-"],
        cwd=tmp, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Summary: 1 package finished" in out.stdout, out.stdout
    return tmp / "install"


def test_colcon_sees_an_ament_python_package(tmp_path):
    colcon = str(COLCON) if COLCON.exists() else shutil.which("colcon")
    if colcon is None:
        pytest.skip("colcon is not installed")
    out = subprocess.run([colcon, "--log-base", str(tmp_path / "log"), "list", "--base-paths", str(REPO)],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    # an invalid maintainer e-mail in package.xml silently makes colcon treat it as plain Python
    assert "semcond_ros" in out.stdout and "(ros.ament_python)" in out.stdout, out.stdout


def test_install_layout(install):
    pkg = install / "semcond_ros"
    exe = pkg / "lib" / "semcond_ros" / "localizer"
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (pkg / "share" / "ament_index" / "resource_index" / "packages" / "semcond_ros").is_file()
    assert (pkg / "share" / "semcond_ros" / "package.xml").is_file()
    assert (pkg / "share" / "semcond_ros" / "launch" / "localizer.launch.py").is_file()
    assert (pkg / "share" / "semcond_ros" / "config" / "localizer.yaml").is_file()
    site = list((pkg / "lib").glob("python3*/site-packages"))
    assert site and (site[0] / "semcond_ros" / "localizer_node.py").is_file()


def test_installed_executable_help(install):
    pkg = install / "semcond_ros"
    site = next((pkg / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    exe = pkg / "lib" / "semcond_ros" / "localizer"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120, env=env, cwd=install)
    assert out.returncode == 0, out.stderr
    assert "usage: localizer" in out.stdout and "map" in out.stdout
    # the installed copy is the one that runs
    probe = subprocess.run([sys.executable, "-c", "import semcond_ros.localizer_node as m; print(m.__file__)"],
                           capture_output=True, text=True, timeout=120, env=env, cwd=install)
    assert probe.returncode == 0 and str(site) in probe.stdout, probe.stdout + probe.stderr


def test_default_parameters_file_matches_the_node():
    import yaml

    from semcond_ros.localizer_node import PARAMETERS

    cfg = yaml.safe_load((REPO / "config" / "localizer.yaml").read_text())
    params = next(iter(cfg.values()))["ros__parameters"]
    assert set(params) == set(PARAMETERS)
    for name, (default, _) in PARAMETERS.items():
        assert params[name] == default and type(params[name]) is type(default), name
