"""Query-by-query comparison of two ``bench_verification`` JSON files (same scenes and variants).

``python -m benchmarks.verification_compare OLD.json NEW.json [--json OUT]``: per scene and variant, the
queries whose outcome differs (published vs refused, refusal reason), the summary metrics that differ
(localized fraction, wrong poses, median error, recall, NEES) and, per sequence variant, the frames whose
published flag, gate state, reason or error differ (timings, the ``*_ms`` keys, are not compared).
``identical`` is true when nothing differs.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("localized_fraction", "wrong_count", "wrong_names", "median_translation_m", "median_rotation_deg",
                "recall_5cm_5deg", "nees_median", "within_3sigma_fraction", "nees_correct_p50_p90")
SEQUENCE_KEYS = ("correct_fraction", "wrong_count", "held", "disambiguated", "refused", "nees_median",
                 "within_3sigma_fraction", "median_translation_m")


def compare(old: dict, new: dict) -> dict:
    out: dict = {"scenes": {}}
    same = True
    for name, scene in new["scenes"].items():
        if name not in old["scenes"]:
            continue
        ref = old["scenes"][name]
        sc: dict = {"variants": {}, "sequence": {}}
        for v, nv in scene["variants"].items():
            if v not in ref["variants"]:
                continue
            ov = ref["variants"][v]
            fo, fn = ov["failed"], nv["failed"]
            queries = sorted(n for n in set(fo) | set(fn) if fo.get(n) != fn.get(n))
            eo, en = ov.get("errors"), nv.get("errors")      # published poses' errors (newer files only)
            if eo is not None and en is not None:
                queries = sorted(set(queries) | {n for n in set(eo) | set(en) if eo.get(n) != en.get(n)})
            metrics = {k: [ov.get(k), nv.get(k)] for k in SUMMARY_KEYS if ov.get(k) != nv.get(k)}
            sc["variants"][v] = {"queries_differing": {n: [fo.get(n) or (eo or {}).get(n), fn.get(n) or (en or {}).get(n)]
                                                       for n in queries},
                                 "metrics_differing": metrics,
                                 "verify_ms_median": [ov.get("verify_ms_median"), nv.get("verify_ms_median")],
                                 "latency_ratio_vs_today": [ov.get("latency_ratio_vs_today"),
                                                            nv.get("latency_ratio_vs_today")]}
            same &= not queries and not metrics
        for q, nq in scene.get("sequence", {}).items():
            if q not in ref.get("sequence", {}):
                continue
            oq = ref["sequence"][q]
            frames = {b["name"]: d for a, b in zip(oq["frames"], nq["frames"])
                      if (d := {k: [a.get(k), b[k]] for k in b if a.get(k) != b[k] and not k.endswith("_ms")})}
            summary = {k: [oq.get(k), nq.get(k)] for k in SEQUENCE_KEYS if oq.get(k) != nq.get(k)}
            sc["sequence"][q] = {"frames_differing": frames, "summary_differing": summary,
                                 "localize_ms_median": [oq.get("localize_ms_median"), nq.get("localize_ms_median")]}
            same &= not frames and not summary and len(oq["frames"]) == len(nq["frames"])
        out["scenes"][name] = sc
    out["identical"] = bool(same)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--json", help="write the comparison here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        old, new = (json.loads(Path(f).read_text()) for f in (args.old, args.new))
        result = compare(old, new)
    except (OSError, ValueError, KeyError) as err:
        log.error("cannot compare %s and %s: %s", args.old, args.new, err)
        return 2
    for name, sc in result["scenes"].items():
        for v, d in sc["variants"].items():
            log.info("%s %s: %d queries differ, metrics differing %s; verify ms %s", name, v,
                     len(d["queries_differing"]), sorted(d["metrics_differing"]) or "none", d["verify_ms_median"])
        for q, d in sc["sequence"].items():
            log.info("%s %s: %d frames differ, summary differing %s", name, q, len(d["frames_differing"]),
                     sorted(d["summary_differing"]) or "none")
    log.info("identical: %s", result["identical"])
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
