"""The mapping benchmark's arithmetic: the cost model, its fit and the analysis of a payload (no timing)."""
from __future__ import annotations

import pytest

from benchmarks.bench_mapping import analyse
from benchmarks.mapping_model import CostModel, fit


def test_cost_model_is_amdahl_per_stage():
    m = CostModel(startup_s=0.0, s_img=0.0, p_img=0.5, s_pair=0.0, p_pair=0.02, r_img=0.0, q=0.0, pairs_per_image=5)
    assert m.speedup(10_000, 32) == pytest.approx(32.0)
    m = CostModel(startup_s=10.0, s_img=0.002, p_img=0.5, s_pair=0.0005, p_pair=0.02, r_img=0.01, q=1e-9,
                  pairs_per_image=5)
    n, w = 10_000, 32
    dist1 = n * (0.002 + 0.5) + 5 * n * (0.0005 + 0.02)
    distw = n * (0.002 + 0.5 / w) + 5 * n * (0.0005 + 0.02 / w)
    assert m.speedup(n, w, distributed_only=True) == pytest.approx(dist1 / distw)
    drv = 10.0 + n * 0.01 + 1e-9 * n * n
    assert m.total(n, w) == pytest.approx(distw + drv)
    assert m.speedup(n, w) < m.speedup(n, w, distributed_only=True)


def test_fit_recovers_worker_costs():
    m = fit(200, 1000, extract_s_w1=100.0, match_s_w1=30.0, s_img=0.01, s_pair=0.002, driver_s=4.0,
            topk_s_at=(1000, 2.0), startup_s=3.0)
    assert m.p_img == pytest.approx(100.0 / 200 - 0.01) and m.p_pair == pytest.approx(0.03 - 0.002)
    assert m.r_img == pytest.approx(0.02) and m.q == pytest.approx(2e-6) and m.pairs_per_image == 5
    assert m.stages(200, 1)["extract"] == pytest.approx(100.0)
    assert m.stages(200, 1)["match"] == pytest.approx(30.0)


def _run(extract: float, match: float, **extra) -> dict:
    return {"num_images": 200, "num_pairs": 1000, "images_per_s": 200 / extract, "pairs_per_s": 1000 / match,
            "stages_s": {"extract": extract, "match": match, "database": 1.0, "reconstruct": 3.0}, **extra}


def test_analyse_ratios_and_model_check():
    payload = {"runs": {"local": _run(80.0, 20.0), "ray1": _run(100.0, 30.0, startup_s=4.0),
                        "ray2": _run(55.0, 16.0, startup_s=5.0)},
               "driver": {"store_put_ms": 2.0, "store_get_ms": 1.0, "pair_put_ms": 0.2, "pair_get_ms": 0.2},
               "ray_overheads": {"noop_pipelined_ms_per_task": 0.5, "put_features_ms": 1.0, "get_features_ms": 0.3},
               "topk": {"n": 1000, "seconds": 1.0}}
    out = analyse(payload)
    assert out["ratios"]["ray2_vs_ray1"]["extract_images_per_s"] == pytest.approx(100 / 55, abs=1e-3)
    assert out["ratios"]["ray1_vs_local"]["match_pairs_per_s"] == pytest.approx(20 / 30, abs=1e-3)
    check = out["model"]["check_on_measured"]
    assert check["ray1"]["extract_predicted_s"] == pytest.approx(100.0, abs=0.01)   # fitted on W = 1
    assert check["ray2"]["extract_predicted_s"] < check["ray1"]["extract_predicted_s"]
    pred = out["model"]["predictions"]["10000"]
    assert pred["1"]["speedup"] == 1.0 and 16 < pred["32"]["distributed_speedup"] <= 32
