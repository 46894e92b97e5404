"""``semcond bench matching|latency|sfm|pairs``: dispatch to the benchmark modules (imported lazily, so one
broken or missing benchmark cannot break the others). Each module exposes ``run(args) -> int``."""
from __future__ import annotations

import argparse
import importlib

from semcond_core.errors import SemcondError

BENCHMARKS: dict[str, str] = {
    "matching": "benchmarks.bench_matching:run",
    "latency": "benchmarks.bench_latency:run",
    "sfm": "benchmarks.bench_sfm:run",
    "pairs": "benchmarks.bench_pairs:run",
    "position-bias": "benchmarks.bench_position_bias:run",
    "hostile": "benchmarks.bench_hostile:run",
    "sfm-accuracy": "benchmarks.bench_sfm_accuracy:run",
    "mapping": "benchmarks.bench_mapping:run",
    "overlap": "benchmarks.bench_overlap:run",
}


def cli_bench(args: argparse.Namespace) -> int:
    if args.which not in BENCHMARKS:
        raise SemcondError(f"unknown benchmark {args.which!r}; choose one of: {', '.join(BENCHMARKS)}")
    module, func = BENCHMARKS[args.which].split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name == module:
            raise SemcondError(f"benchmark {args.which!r} is not available ({module} is missing)") from err
        raise
    return int(getattr(mod, func)(args) or 0)
