"""Kidnapped camera on the repeated-structure loops: does the node's prior ever publish a wrong pose after a jump?

``python -m benchmarks.bench_kidnap --json OUT [--work DIR]`` cuts each synthetic test loop into segments
(:data:`SEGMENTS`) and concatenates them, so the camera jumps to another part of the room between segments, and
localizes the frames in that order as the node does (:func:`benchmarks.bench_verification.run_sequence`, the
node's default gate, prior choice and prior-guided hypotheses) at the plain loop's frame interval — the jump is
faster than the gate allows, as a kidnap is. Reports, per scene, the correct fraction, wrong poses (the target:
none), held and refused frames, and the same for the gate before issue #11c (``seq-choose-only``).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from semcond_core.gating import GateConfig

from .bench_verification import SEQUENCE_VARIANTS, _build_map, run_sequence, sequence_dt
from .common import load_average, peak_rss_mb

log = logging.getLogger(__name__)

#: scene → (synthetic preset, [start, stop) segments of its test loop, in the order they are played)
SEGMENTS: dict[str, tuple[str, list[tuple[int, int]]]] = {
    "repeated": ("repeated", [(0, 8), (15, 24), (4, 12)]),
    "repeated-small": ("repeated-small", [(0, 4), (7, 12), (2, 6)]),
    "repeated-track": ("repeated-track", [(0, 40), (70, 96), (20, 50), (10, 30)]),
}


def run_scene(preset: str, segments: list[tuple[int, int]], work: Path, variants: list[str]) -> dict:
    from semcond_core.datasets import load_dataset
    from semcond_core.localization import Localizer, LocalizerConfig

    dataset = f"synthetic:{preset}"
    slug = "".join(c if c.isalnum() else "_" for c in f"{dataset}@train")[-60:]
    map_dir = work / f"{slug}-conditioned-1024"
    _build_map(dataset, "train", map_dir, "conditioned", 1024)
    loc = Localizer.from_map(map_dir, LocalizerConfig())
    loop = load_dataset(dataset, "test").images
    dt = sequence_dt([im.cam_from_world for im in loop], GateConfig(), 0.75)[0]
    order = [i for a, b in segments for i in range(a, b)]
    queries = [loop[i] for i in order]
    feats = [loc.extract(im.load_image()) for im in queries]
    out = {"segments": segments, "frames": len(order), "dt_s": dt, "variants": {}}
    for k in variants:
        gate, by_prior, source = SEQUENCE_VARIANTS[k]
        r = run_sequence(loc, queries, feats, gate, 0.75, by_prior, source, dt=dt)
        out["variants"][k] = r
        log.info("%s %s: correct %.3f wrong %d held %d refused %d disambiguated %d", preset, k, r["correct_fraction"],
                 r["wrong_count"], r["held"], r["refused"], r["disambiguated"])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", default="out/bench_verification", help="map cache directory (bench_verification's)")
    p.add_argument("--scenes", default=",".join(SEGMENTS))
    p.add_argument("--variants", default="seq-choose-only,seq-default")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    result = {"load_average_start": load_average(), "scenes": {}}
    for name in args.scenes.split(","):
        preset, segments = SEGMENTS[name]
        result["scenes"][name] = run_scene(preset, segments, work, args.variants.split(","))
    result["load_average_end"] = load_average()
    result["peak_rss_mb"] = peak_rss_mb()
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
