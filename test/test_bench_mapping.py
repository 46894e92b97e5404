"""The mapping benchmark's arithmetic: the cost model, its fit and the analysis of a payload (no timing)."""
from __future__ import annotations

import pytest

from benchmarks.bench_mapping import analyse
from benchmarks.mapping_model import CostModel, fit


def test_cost_model_is_amdahl_per_stage():
    m = CostModel(startup_s=0.0, s_img=0.0, p_img=0.5, s_pair=0.0, p_pair=0.02, r_db=0.0, r_tri=0.0, q=0.0,
                  pairs_per_image=5)
    assert m.speedup(10_000, 32) == pytest.approx(32.0)
    assert m.serial_fraction(10_000) == pytest.approx(0.0)
    m = CostModel(startup_s=10.0, s_img=0.002, p_img=0.5, s_pair=0.0005, p_pair=0.02, r_db=0.001, r_tri=0.01,
                  q=1e-9, pairs_per_image=5)
    n, w = 10_000, 32
    dist1 = n * (0.002 + 0.5) + 5 * n * (0.0005 + 0.02) + n * 0.001
    distw = n * (0.002 + 0.5 / w) + 5 * n * (0.0005 + 0.02 / w) + n * 0.001
    assert m.speedup(n, w, distributed_only=True) == pytest.approx(dist1 / distw)
    assert m.serial_fraction(n) == pytest.approx(n * (0.002 + 5 * 0.0005 + 0.001) / dist1)
    drv = 10.0 + n * 0.01 + 1e-9 * n * n
    assert m.total(n, w) == pytest.approx(distw + drv)
    assert m.speedup(n, w) < m.speedup(n, w, distributed_only=True)


def test_fit_takes_per_item_cpu_seconds():
    m = fit(200, 1000, driver_cpu_extract_s=2.0, driver_cpu_match_s=0.5, worker_cpu_extract_s=100.0,
            worker_cpu_match_s=30.0, database_s=0.4, reconstruct_s=4.0, topk_s_at=(1000, 2.0), startup_s=3.0)
    assert m.s_img == pytest.approx(0.01) and m.p_img == pytest.approx(0.5)
    assert m.s_pair == pytest.approx(0.0005) and m.p_pair == pytest.approx(0.03)
    assert m.r_db == pytest.approx(0.002) and m.r_tri == pytest.approx(0.02)
    assert m.q == pytest.approx(2e-6) and m.pairs_per_image == 5
    assert m.stages(200, 1)["extract"] == pytest.approx(102.0)
    assert m.stages(200, 1)["match"] == pytest.approx(30.5)


def _run(extract: float, match: float, w_cores: float, **extra) -> dict:
    # driver CPU 0.4 s (extract) / 0.2 s (match), worker CPU 90 s / 25 s in every run
    return {"num_images": 200, "num_pairs": 1000, "images_per_s": 200 / extract, "pairs_per_s": 1000 / match,
            "stages_s": {"extract": extract, "match": match, "database": 0.2, "reconstruct": 3.0},
            "cpu_s": {"extract": {"driver_cpu_s": 0.4, "worker_cpu_s": 90.0, "wall_s": 90.0 / w_cores},
                      "match": {"driver_cpu_s": 0.2, "worker_cpu_s": 25.0, "wall_s": 25.0 / w_cores}}, **extra}


def test_analyse_ratios_and_model_check():
    payload = {"runs": {"local": _run(80.0, 20.0, 1.0), "ray1": _run(100.0, 30.0, 0.9, startup_s=4.0),
                        "ray2": _run(55.0, 16.0, 1.6, startup_s=5.0)},
               "driver": {"store_put_legacy_ms": 3.0, "store_put_batched_ms": 1.0, "store_get_ms": 1.0,
                          "pair_put_ms": 0.2, "pair_get_ms": 0.2},
               "ray_overheads": {"noop_pipelined_ms_per_task": 0.5, "put_features_ms": 1.0, "get_features_ms": 0.3},
               "topk": {"n": 1000, "seconds": 1.0}}
    out = analyse(payload)
    assert out["ratios"]["ray2_vs_ray1"]["extract_images_per_s"] == pytest.approx(100 / 55, abs=1e-3)
    assert out["ratios"]["ray1_vs_local"]["match_pairs_per_s"] == pytest.approx(20 / 30, abs=1e-3)
    params = out["model"]["params"]
    assert params["s_img"] == pytest.approx(0.002) and params["p_img"] == pytest.approx(0.45)
    assert out["model"]["params_before"]["s_img"] == pytest.approx(0.005)    # + the old 3.0 ms write per image
    assert out["model"]["writer_thread_max_workers"] == pytest.approx(450.0)  # 0.45 s / 1.0 ms
    assert out["model"]["params_before"]["s_pair"] > params["s_pair"]
    check = out["model"]["check_on_measured"]
    assert check["ray1"]["extract_predicted_s"] == pytest.approx(90.4, abs=0.01)   # CPU-based: dedicated cores
    assert check["ray2"]["extract_predicted_s"] == pytest.approx(45.4, abs=0.01)
    assert check["ray2"]["worker_cores_used_extract"] == pytest.approx(1.6)
    pred = out["model"]["predictions"]["10000"]
    assert pred["1"]["speedup"] == 1.0 and 16 < pred["32"]["distributed_speedup"] <= 32
    at = out["model"]["at_w32"]["10000"]
    assert at["before_distributed_efficiency_w32"] < at["distributed_efficiency_w32"] <= 1.0
    assert at["whole_build_efficiency_w32"] < at["distributed_efficiency_w32"]
