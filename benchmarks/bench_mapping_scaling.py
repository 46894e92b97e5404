"""Extraction scaling of Ray map workers alone (W = 1 vs 2 … on one local Ray instance), in alternating
rounds, with the workers' CPU seconds per image — the quick measurement behind the ≥ 1.6× target that
can be repeated whenever the machine is quiet, without a whole ``bench mapping`` run.

``python -m benchmarks.bench_mapping_scaling --json OUT [--workers 2] [--rounds 6] [--per-round 24]
[--quick]`` (inside ``unshare -n`` on this machine, see the README). Nothing here asserts a time.
"""
from __future__ import annotations

import argparse
import logging
import tempfile
from typing import Any

from benchmarks.bench_mapping import MAX_KEYPOINTS, interleaved_scaling, scene
from benchmarks.common import load_average, machine_info, passive_omp_wait, write_json

log = logging.getLogger(__name__)


def measure(max_workers: int, rounds: int, per_round: int, quick: bool) -> dict[str, Any]:
    from semcond_core.executors import ExecutorConfig, build_executor
    from semcond_core.mapbundle import MethodSettings

    dataset, size = scene(quick)
    kp = 512 if quick else MAX_KEYPOINTS
    settings = MethodSettings(name="conditioned", max_keypoints=kp, reasoning=False)
    method = settings.build(device="cpu")
    with tempfile.TemporaryDirectory(prefix="ray", dir="/tmp") as ray_tmp:
        # one local instance with room for the workers of every count at once (idle actors cost no CPU)
        base = build_executor(ExecutorConfig(name="ray", workers=max_workers * (max_workers + 1) // 2, device="cpu",
                                             temp_dir=ray_tmp))
        executors: dict[int, Any] = {}
        try:
            for w in range(1, max_workers + 1):
                executors[w] = build_executor(ExecutorConfig(name="ray", workers=w, device="cpu"))
                executors[w].workers(settings)
            images = list(dataset.images)
            for ex in executors.values():  # warm-up: first-call allocations, OpenVINO compile per worker
                list(ex.extract(images[:len(ex._workers)], method, settings))
            result = interleaved_scaling(executors, images, method, settings, rounds, per_round)
        finally:
            for ex in executors.values():
                ex.close()
            base.close()
    return {"benchmark": "mapping extraction scaling (interleaved rounds)", "image_size": size, "max_keypoints": kp,
            "method": "conditioned (no reasoning), cpu, 1 thread per worker", "result": result,
            "load_after": load_average()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--per-round", type=int, default=24)
    ap.add_argument("--quick", action="store_true", help="320x240 scene")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    omp = passive_omp_wait()
    payload = measure(args.workers, args.rounds, args.per_round, args.quick)
    payload["openmp"] = omp
    payload["machine"] = machine_info()
    write_json(args.json, payload)
    r = payload["result"]
    log.info("median ratio %s, CPU s/image %s, utilisation %s, loads %s", r["median_ratio_to_1_worker"],
             r["median_worker_cpu_s_per_image"], r["median_worker_cpu_utilisation"], r["load_per_round"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
