"""Shared benchmark helpers: timing (warm-up, repeats, median / p95), peak RSS, torch threads,
machine description and the JSON writer. Benchmarks are scripts, never tests: nothing here asserts a
wall-clock bound."""
from __future__ import annotations

import json
import logging
import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Timing:
    """Wall-clock statistics of repeated calls, in milliseconds."""

    median_ms: float
    p95_ms: float
    min_ms: float
    mean_ms: float
    repeats: int

    def to_dict(self) -> dict[str, float]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def _sync() -> None:
    try:
        import torch
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            torch.cuda.synchronize()
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def time_call(fn: Callable[[], Any], repeats: int = 20, warmup: int = 3) -> Timing:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed (CUDA synchronised)."""
    for _ in range(max(0, warmup)):
        fn()
    _sync()
    ts = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        _sync()
        ts.append((time.perf_counter() - t0) * 1e3)
    return summarize(ts)


def time_interleaved(fns: dict[str, Callable[[], Any]], repeats: int = 20, warmup: int = 2) -> dict[str, Timing]:
    """Time several functions round-robin (one call of each per round), so that a noisy neighbour on a
    shared machine slows all of them alike instead of whichever happened to run at that moment."""
    for _ in range(max(0, warmup)):
        for fn in fns.values():
            fn()
    _sync()
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(max(1, repeats)):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            _sync()
            ts[k].append((time.perf_counter() - t0) * 1e3)
    return {k: summarize(v) for k, v in ts.items()}


def summarize(ms: list[float]) -> Timing:
    s = sorted(ms)
    p95 = s[min(len(s) - 1, int(round(0.95 * (len(s) - 1))))]
    return Timing(statistics.median(s), p95, s[0], statistics.fmean(s), len(s))


def _proc_status_mb(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1]) / 1024.0          # kB
    except OSError:
        pass
    return None


def peak_rss_mb() -> float:
    """Peak resident set size of this process (MiB). Linux: ``VmHWM`` (which :func:`reset_peak_rss`
    can reset; unlike ``ru_maxrss`` it does not carry a forking parent's size over an exec);
    elsewhere ``ru_maxrss`` (KiB on Linux, bytes on macOS)."""
    hwm = _proc_status_mb("VmHWM")
    if hwm is not None:
        return hwm
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024 * 1024) if sys.platform == "darwin" else r / 1024


def current_rss_mb() -> float | None:
    return _proc_status_mb("VmRSS")


def reset_peak_rss() -> bool:
    """Reset this process' peak RSS to its current RSS (Linux ``/proc/self/clear_refs``, value 5).
    Returns False where that is not possible; the peak then covers the whole process lifetime."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def measure_peak_rss(fn: Callable[[], Any]) -> dict[str, float | bool | None]:
    """Run ``fn`` once and report the process' peak RSS during it and its growth over the RSS before."""
    import gc

    gc.collect()
    was_reset = reset_peak_rss()
    before = current_rss_mb()
    fn()
    peak = peak_rss_mb()
    return {"peak_rss_mb": round(peak, 1),
            "delta_rss_mb": round(peak - before, 1) if (was_reset and before is not None) else None,
            "peak_reset": was_reset}


def set_threads(n: int = 2) -> int:
    """Pin torch's intra-op threads (the benchmarks use 2, the size of the reference machine)."""
    import torch
    torch.set_num_threads(int(n))
    return torch.get_num_threads()


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> list[str]:
    """The CPU flags that matter to the matcher's and the networks' paths (empty off Linux)."""
    from semcond_core.runtime import cpu_flags as all_flags

    flags = all_flags()
    keep = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_int8", "avx512_fp16")
    return [f for f in keep if f in flags]


def machine_info() -> dict[str, Any]:
    info: dict[str, Any] = {
        "cpu_model": cpu_model(),
        "cpu_flags": cpu_flags(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    info["env"] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "MKL_NUM_THREADS")
                   if os.environ.get(k) is not None}
    try:
        info["load_avg_1_5_15"] = [round(x, 2) for x in os.getloadavg()]   # >> cores: timings are inflated
    except OSError:
        pass
    try:
        import torch
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:  # pragma: no cover
        pass
    try:
        import numpy
        info["numpy"] = numpy.__version__
    except ImportError:  # pragma: no cover
        pass
    return info


def write_json(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` plus a ``machine`` section (unless present) as indented JSON; returns the path."""
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    data = dict(payload)
    data.setdefault("machine", machine_info())
    p.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    log.info("wrote %s", p)
    return p


def _json_default(o: Any) -> Any:
    try:
        import numpy as np
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def passive_omp_wait() -> dict[str, Any]:
    """Make OpenMP threads sleep instead of spin at barriers (``OMP_WAIT_POLICY=PASSIVE``), unless the
    user set a policy: the product's entry points do the same (:mod:`semcond_core.omp_wait`). It only takes
    effect before torch (libgomp) is loaded, and it is inherited by the subprocesses started afterwards. On a
    2-core machine shared with another CPU-bound process, the default spin-waiting of 2 intra-op threads made
    inference 4–10× slower (each thread spins while its partner is descheduled); a quiet machine hardly
    notices the difference. Returns what is in effect."""
    from semcond_core.omp_wait import prefer_passive_wait

    state = prefer_passive_wait()
    return {"omp_wait_policy": state["omp_wait_policy"], "set_by_benchmark": state["set_here"],
            "effective_in_this_process": state["effective_in_this_process"]}


def script_setup(threads: int = 2) -> None:
    """What a benchmark run as a script (``python -m benchmarks.X``) does first: INFO logging with times,
    :func:`passive_omp_wait` and :func:`set_threads`."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    passive_omp_wait()
    set_threads(threads)


def load_average() -> list[float] | None:
    """1/5/15-min load averages, rounded (None where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Write a matplotlib figure (creating parent folders) and close it."""
    import matplotlib.pyplot as plt

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p


def without_kernels(fn):
    """Run ``fn`` as if numba were not installed (the matcher's torch paths): the same-run "before" of the
    compiled matcher kernels (:mod:`semcond_core.match_kernels`)."""
    from semcond_core import match_kernels

    real = match_kernels.available
    match_kernels.available = lambda: False
    try:
        return fn()
    finally:
        match_kernels.available = real
