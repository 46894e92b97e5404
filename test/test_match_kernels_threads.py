"""The matcher's compiled kernels leave torch's thread count alone (issue found by ``test_ray_mapping``).

Launching numba's OpenMP pool used to set the launching thread's OpenMP thread count to every core, so a
process running torch at 1 thread (a Ray map-building worker) ran its next extractions on 2 threads, with
features different in the last bits. Each case runs in a fresh interpreter: the pool launches once per process."""
from __future__ import annotations

import json
import os
import subprocess
import sys

PROBE = """
import json, numpy as np, torch
torch.set_num_threads(1)
from semcond_core.mapbundle import MethodSettings
from semcond_core.matching import MatcherConfig, mnn_match
from semcond_core import match_kernels
method = MethodSettings(name="conditioned", max_keypoints=256, reasoning=False).build(device="cpu")
rng = np.random.default_rng(0)
img = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
before = method.extract(img)
def unit(n, d):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return torch.from_numpy(x / np.linalg.norm(x, axis=1, keepdims=True))
threads = []
for n0, n1 in {shapes}:
    mnn_match(unit(n0, 64), unit(n1, 64), unit(n0, 152), unit(n1, 152), MatcherConfig())
    threads.append(torch.get_num_threads())
{extra}
after = method.extract(img)
same = all(np.array_equal(np.asarray(getattr(before, k)), np.asarray(getattr(after, k)))
           for k in ("keypoints", "scores", "desc_texture", "desc_semantic"))
print(json.dumps({{"threads": threads, "same": same, "numba_pool": match_kernels.max_threads()}}))
"""


def _probe(shapes, extra: str = "") -> dict:
    code = PROBE.format(shapes=repr(shapes), extra=extra)
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_small_route_keeps_one_torch_thread_and_extraction_unchanged() -> None:
    got = _probe([(1024, 1024), (256, 4096), (512, 512)])
    assert got["threads"] == [1, 1, 1]
    assert got["same"]


def test_fast_path_and_explicit_pool_queries_keep_one_torch_thread() -> None:
    # the fast path sizes its kernels' threads with numba.get_num_threads(); a user may query numba too
    got = _probe([(2048, 2048), (4096, 1024)], extra="import numba; numba.get_num_threads(); "
                                                      "threads.append(torch.get_num_threads())")
    assert got["threads"] == [1, 1, 1]
    assert got["same"]
