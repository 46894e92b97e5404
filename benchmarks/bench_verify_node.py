"""Cost of verification in the node: fp32 nodes with ``verify`` on and off, 1024 and 2048 keypoints, same run.

``python -m benchmarks.bench_verify_node --json OUT`` runs :func:`benchmarks.bench_latency.run_benchmark` with only
the four nodes issue #11's latency target compares (no bf16, no LighterGlue baseline, no in-process ablation), 30
timed frames each (the 10 test frames of ``synthetic:small``, 3 passes), round-robin, ack pacing; it writes the
latency JSON (``verification_cost``: p50 with / without verification and their ratio). To compare with the code of
another commit, run it once more from a plain copy of that commit (``git archive REF | tar -x -C DIR``, then
``cd DIR && PYTHONPATH=DIR python -m benchmarks.bench_verify_node --json …``) right before or after: the on/off
ratio of each run is the figure, its own load average beside it.
"""
from __future__ import annotations

import argparse
import logging

from benchmarks.bench_latency import LatencyConfig, describe_verification_cost, run_benchmark
from benchmarks.common import passive_omp_wait, set_threads, write_json

log = logging.getLogger(__name__)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--passes", type=int, default=3, help="times the 10 test frames are sent")
    args = p.parse_args(argv)
    passive_omp_wait()               # before torch is loaded
    set_threads(2)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    payload = run_benchmark(LatencyConfig(precisions=("fp32",), baseline_precisions=(), ablation_repeats=0,
                                          inprocess_frames=0, passes=args.passes))
    write_json(args.json, payload)
    for r in payload["verification_cost"]:
        log.info("%s (load %s)", describe_verification_cost(r), payload["load_average"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
