"""The node with each semantic precision, alternating replays of one bag (session 10, issue #12).

``python -m benchmarks.bench_node_semantic_precision --map MAP --bag BAG --json OUT [--rounds N]``: the localizer
node (``semcond_ros.replay.run_replay``, ack pacing, 2 warm-up frames) replays the bag with
``semantic_precision:=fp32`` and with the default (``auto``: bf16 on native-bf16 CPUs), alternating N rounds so
load drifts hit both alike; per run the node's p50 / p95 latency and localized count; per precision the
median over rounds, and the per-round ratio auto / fp32. Use the map and bag ``semcond demo`` writes.
"""
from __future__ import annotations

import argparse
import logging
import statistics
from typing import Any, Sequence

from benchmarks.common import load_average, write_json

log = logging.getLogger(__name__)

VARIANTS: dict[str, dict[str, Any]] = {"fp32": {"semantic_precision": "fp32"}, "auto": {}}


def run(map_dir: str, bag: str, rounds: int = 2) -> dict[str, Any]:
    from semcond_ros.replay import ReplayConfig, run_replay

    before = load_average()
    runs: dict[str, list[dict]] = {k: [] for k in VARIANTS}
    for r in range(rounds):
        for name, params in (VARIANTS.items() if r % 2 == 0 else reversed(list(VARIANTS.items()))):
            res = run_replay(ReplayConfig(bag=bag, map_dir=map_dir, node_params=params, progress=False)).to_json()
            row = {k: res.get(k) for k in ("node_latency_ms_p50", "node_latency_ms_p95", "latency_ms_p50",
                                           "frames_localized", "frames_sent", "median_translation_m")}
            row["load_average"] = load_average()
            runs[name].append(row)
            log.info("round %d %s: %s", r, name, row)
    summary = {k: {"node_p50_ms_median": round(statistics.median(x["node_latency_ms_p50"] for x in v), 1),
                   "node_p95_ms_median": round(statistics.median(x["node_latency_ms_p95"] for x in v), 1)}
               for k, v in runs.items()}
    ratios = [a["node_latency_ms_p50"] / b["node_latency_ms_p50"] for a, b in zip(runs["auto"], runs["fp32"])]
    return {"benchmark": "node_semantic_precision", "map": map_dir, "bag": bag, "rounds": rounds, "runs": runs,
            "summary": summary, "p50_ratio_auto_to_fp32_per_round": [round(x, 3) for x in ratios],
            "load_average_before": before, "load_average_after": load_average()}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", required=True)
    ap.add_argument("--bag", required=True)
    ap.add_argument("--json", required=True)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    payload = run(args.map, args.bag, args.rounds)
    write_json(args.json, payload)
    log.info("summary: %s, per-round p50 ratio auto/fp32: %s", payload["summary"],
             payload["p50_ratio_auto_to_fp32_per_round"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
