"""OpenMP wait policy of the product's processes (the ``semcond`` CLI and the localizer node).

torch's bundled libgomp and numba's OpenMP layer each keep a pool of threads. By default an idle OpenMP thread
spins before it sleeps; on a robot's CPU shared with other nodes (and on the 2-core dev machine) two spinning
pools fight for the cores: the benchmarks measured inference 4–10× slower under a competing CPU-bound process,
and the matcher's 2-thread screen 3.5–52× slower than its serial pass
(``benchmarks/results/matching_screen_threads_omp_active.json``). ``OMP_WAIT_POLICY=PASSIVE`` makes idle threads
sleep at once; every published figure (benchmarks, demo, tests) runs under it, so the entry points use it too,
unless the user chose a policy. libgomp reads the variable when it is loaded: call :func:`prefer_passive_wait`
before torch, numba or pycolmap are imported. Subprocesses started afterwards inherit it.
"""
from __future__ import annotations

import os
import sys
from typing import Any

VARIABLE = "OMP_WAIT_POLICY"
_OPENMP_MODULES = ("torch", "numba", "pycolmap")


def prefer_passive_wait() -> dict[str, Any]:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` unless the user set a policy or an OpenMP user is already loaded.

    Returns what is in effect: ``omp_wait_policy`` (the value or the default's description), ``set_here``
    (whether this call set it) and ``effective_in_this_process`` (False when a library that loads libgomp was
    imported before, with no user policy: then only subprocesses get it)."""
    loaded = any(name in sys.modules for name in _OPENMP_MODULES)
    user = os.environ.get(VARIABLE)
    set_here = user is None and not loaded
    if set_here:      # not once libgomp is loaded: it would not apply here, and match_kernels.passive_wait reads it
        os.environ[VARIABLE] = "PASSIVE"
    return {"omp_wait_policy": os.environ.get(VARIABLE, "default (spin, then sleep)"),
            "set_here": set_here,
            "effective_in_this_process": set_here or user is not None}
