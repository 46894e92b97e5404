"""Executors for the parallel stages of map building (extraction, pair matching + verification).

=========== ==========================================================================
``local``   this process, the driver's method (default)
``ray``     map workers (actors) on a Ray cluster or a private local Ray instance
=========== ==========================================================================

A new executor is one module plus one registry line. ``ray`` is imported only by the Ray executor.
"""
from __future__ import annotations

import importlib
from typing import Callable

from ..errors import InputError
from .base import (ExecutorConfig, ExtractionResult, Executor, PairChunk, PairResult, ProgressHook,
                   chunk_pairs)

#: name → "module:class" (imported on use)
EXECUTORS: dict[str, str] = {
    "local": "semcond_core.executors.local:LocalExecutor",
    "ray": "semcond_core.executors.ray_executor:RayExecutor",
}

__all__ = ["EXECUTORS", "ExecutorConfig", "ExtractionResult", "Executor", "PairChunk", "PairResult",
           "ProgressHook", "build_executor", "chunk_pairs", "executor_config_from_args"]


def executor_config_from_args(args) -> ExecutorConfig:
    """The ``--executor/--ray-address/--workers/--cpus-per-worker/--gpus-per-worker`` (+ ``--device/--precision``)
    arguments."""
    name = getattr(args, "executor", "local") or "local"
    if name not in EXECUTORS:
        raise InputError(f"unknown executor {name!r}; choose one of: {', '.join(EXECUTORS)}")
    workers = int(getattr(args, "workers", 0) or 0)
    gpus = float(getattr(args, "gpus_per_worker", 0.0) or 0.0)
    cpus = int(getattr(args, "cpus_per_worker", 1) or 1)
    if workers < 0 or gpus < 0 or cpus < 1:
        raise InputError(f"--workers and --gpus-per-worker must be >= 0 and --cpus-per-worker >= 1, got "
                         f"{workers}, {gpus} and {cpus}")
    address = getattr(args, "ray_address", None)
    if name != "ray" and (address or workers or gpus or cpus != 1):
        raise InputError("--ray-address, --workers, --cpus-per-worker and --gpus-per-worker need --executor ray")
    return ExecutorConfig(name=name, address=address, workers=workers, cpus_per_worker=cpus, gpus_per_worker=gpus,
                          device=getattr(args, "device", "auto"), precision=getattr(args, "precision", "fp32"))


def build_executor(config: ExecutorConfig = ExecutorConfig(), on_progress: ProgressHook | None = None) -> Executor:
    """The executor ``config.name`` names (``local`` | ``ray``)."""
    if config.name not in EXECUTORS:
        raise InputError(f"unknown executor {config.name!r}; choose one of: {', '.join(EXECUTORS)}")
    if config.workers < 0:
        raise InputError(f"workers must be >= 0, got {config.workers}")
    module, cls = EXECUTORS[config.name].split(":")
    factory: Callable[..., Executor] = getattr(importlib.import_module(module), cls)
    return factory(config, on_progress=on_progress)
