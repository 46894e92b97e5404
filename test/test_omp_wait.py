"""The product's entry points sleep idle OpenMP threads (``OMP_WAIT_POLICY=PASSIVE``) unless the user chose.

Each case runs a fresh interpreter: libgomp reads the variable when it is loaded, so only a process that has
not imported torch yet can be tested."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from ros_utils import ros_env

PROBE_CORE = """
import json, os, sys
{before}
from semcond_core.omp_wait import prefer_passive_wait
state = prefer_passive_wait()
print(json.dumps({{"state": state, "env": os.environ.get("OMP_WAIT_POLICY")}}))
"""


def _run(code: str, env_extra: dict[str, str] | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env.update(env_extra or {})
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sets_passive_before_openmp_is_loaded() -> None:
    got = _run(PROBE_CORE.format(before=""))
    assert got["env"] == "PASSIVE"
    assert got["state"] == {"omp_wait_policy": "PASSIVE", "set_here": True, "effective_in_this_process": True}


def test_keeps_the_users_policy() -> None:
    got = _run(PROBE_CORE.format(before=""), {"OMP_WAIT_POLICY": "ACTIVE"})
    assert got["env"] == "ACTIVE"
    assert got["state"]["set_here"] is False and got["state"]["effective_in_this_process"] is True


def test_does_not_claim_an_effect_once_torch_is_loaded() -> None:
    # torch's libgomp has read the environment already: setting it now would make match_kernels.passive_wait()
    # say "passive" while the threads spin
    got = _run(PROBE_CORE.format(before="import torch"))
    assert got["env"] is None
    assert got["state"] == {"omp_wait_policy": "default (spin, then sleep)", "set_here": False,
                            "effective_in_this_process": False}


def test_cli_entry_point_sets_it() -> None:
    code = ("import os, json\nfrom semcond_core import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n"
            "    pass\nprint(json.dumps({'env': os.environ.get('OMP_WAIT_POLICY')}))")
    assert _run(code)["env"] == "PASSIVE"


def test_node_entry_point_sets_it(tmp_path) -> None:
    # a real start-up that fails on a missing map (exit 2, one line): the policy was set before the imports
    code = ("import os, json, sys\nfrom semcond_ros import localizer_node\ntry:\n"
            f"    code = localizer_node.main(['localizer', '--ros-args', '-p', 'map_path:={tmp_path / 'none'}'])\n"
            "except SystemExit as e:\n    code = e.code\n"
            "print(json.dumps({'env': os.environ.get('OMP_WAIT_POLICY'), 'code': code}))")
    env = {k: v for k, v in ros_env().items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["env"] == "PASSIVE"
    assert got["code"] not in (0, None), out.stderr
