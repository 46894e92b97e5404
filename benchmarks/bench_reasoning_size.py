"""Time per image of reasoning-module variants (issue #13, item 5: "a module the node can afford").

``python -m benchmarks.bench_reasoning_size --json OUT`` times :class:`~semcond_core.reasoning.ReasoningModule`
for every (layers, dim) of the grid on one image's worth of keypoints (XFeat 64-d texture + EfficientNet-Lite0
152-d semantic descriptors, random unit vectors: the time does not depend on the values), at 1 and 2 torch
threads, fp32 and bf16 autocast, interleaved round-robin so that a noisy neighbour slows all variants alike.
The reference is the paper's 5 layers × 256 with every keypoint as a key; ``xK<M>`` variants attend to the
best-scored M keypoints only (``ReasoningConfig.attention_keypoints``). The JSON records the load average before and after, and the
parameter count and fp16 file size of each variant. Accuracy of the variants comes from training runs
(``benchmarks/results/training_v2/``), not from here.
"""
from __future__ import annotations

import argparse
import logging
from typing import Any

import torch

from benchmarks.common import load_average, machine_info, time_interleaved, write_json

log = logging.getLogger(__name__)

# (layers, dim, attention keys: the best-scored M keypoints as keys/values, None = all N)
GRID = ((1, 256, None), (2, 256, None), (3, 256, None), (5, 256, None), (1, 128, None), (2, 128, None),
        (3, 128, None), (5, 128, None), (5, 256, 512), (5, 256, 256), (2, 256, 256))
REFERENCE = (5, 256, None)



def _name(layers: int, dim: int, keys: int | None) -> str:
    return f"L{layers}xD{dim}" + (f"xK{keys}" if keys else "")


def _variant(layers: int, dim: int, keys: int | None, texture_dim: int, semantic_dim: int):
    from semcond_core.reasoning import ReasoningConfig, ReasoningModule

    torch.manual_seed(0)
    cfg = ReasoningConfig(texture_dim=texture_dim, semantic_dim=semantic_dim, dim=dim, layers=layers,
                          attention_keypoints=keys)
    return ReasoningModule(cfg).eval().requires_grad_(False)


def run(args: argparse.Namespace) -> int:
    n, dt, dsem = int(args.keypoints), int(args.texture_dim), int(args.semantic_dim)
    gen = torch.Generator().manual_seed(0)
    desc_t = torch.nn.functional.normalize(torch.randn(1, n, dt, generator=gen), dim=-1)
    desc_s = torch.nn.functional.normalize(torch.randn(1, n, dsem, generator=gen), dim=-1)
    models = {_name(*g): _variant(*g, dt, dsem) for g in GRID}
    out: dict[str, Any] = {"benchmark": "reasoning_size", "machine": machine_info(), "keypoints": n,
                           "texture_dim": dt, "semantic_dim": dsem, "reference": _name(*REFERENCE),
                           "note": "ms per image (one forward of the single-image module); dims below the raw "
                                   f"semantic size ({dsem}) cannot start as the weight-free variant (identity init)",
                           "load_before": load_average(), "runs": []}
    for threads in args.threads:
        torch.set_num_threads(int(threads))
        for precision in args.precisions:
            def call(m, p=precision):
                with torch.inference_mode():
                    if p == "bf16":
                        with torch.autocast("cpu", dtype=torch.bfloat16):
                            return m(desc_t, desc_s)
                    return m(desc_t, desc_s)

            fns = {name: (lambda m=m: call(m)) for name, m in models.items()}
            load0 = load_average()
            times = time_interleaved(fns, repeats=int(args.repeats), warmup=2)
            ref = times[out["reference"]].median_ms
            rows = []
            for (layers, dim, keys), (name, t) in zip(GRID, times.items()):
                m = models[name]
                params = sum(p.numel() for p in m.parameters())
                rows.append({"variant": name, "layers": layers, "dim": dim, "attention_keypoints": keys,
                             "params": params,
                             "fp16_mb": round(params * 2 / 2**20, 2), "identity_init_exact": dim >= max(dt, dsem),
                             **t.to_dict(), "ratio_to_reference": t.median_ms / ref if ref else None})
                log.info("threads %d %s %s: %.1f ms (%.2fx of %s)", threads, precision, name, t.median_ms,
                         t.median_ms / ref, out["reference"])
            out["runs"].append({"threads": int(threads), "precision": precision, "load_before": load0,
                                "load_after": load_average(), "rows": rows})
            write_json(args.json, out)
    out["load_after"] = load_average()
    write_json(args.json, out)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--keypoints", type=int, default=1024)
    p.add_argument("--texture-dim", type=int, default=64)
    p.add_argument("--semantic-dim", type=int, default=152)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
