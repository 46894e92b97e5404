"""Smoke tests of the latency and SfM-scale benchmarks: their core functions on tiny configurations, the
JSON they write, and the model arithmetic. No wall-clock assertions (benchmarks are not timed tests)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks import bench_sfm
from benchmarks.common import write_json


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One intra-op thread: on the 2-core CI machine, shared with other jobs, two spinning OpenMP threads
    can make these tiny runs many times slower (nothing here measures speed)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------- sfm model
def test_fit_model_recovers_exact_costs():
    e, m = 420.0, 3.5
    ns = [5, 10, 20]
    totals = [n * e + n * (n - 1) / 2 * m for n in ns]
    fe, fm = bench_sfm.fit_model(ns, totals)
    assert fe == pytest.approx(e, rel=1e-9) and fm == pytest.approx(m, rel=1e-9)
    # a single point cannot separate e from m: the best one-parameter fit still reproduces it
    fe1, fm1 = bench_sfm.fit_model([7], [1000.0])
    assert bench_sfm.model_total_ms(7, fe1, fm1) == pytest.approx(1000.0)
    assert min(fe1, fm1) == 0.0


def test_crossover_matches_the_closed_form():
    # conditioned: 900 ms/image + 2 ms/pair; LighterGlue: 100 ms/image + 300 ms/pair
    out = bench_sfm.crossover(900.0, 2.0, 100.0, 300.0, n_max=100)
    n_star = 1 + 2 * (900 - 100) / (300 - 2)
    assert out["crossover_n_continuous"] == pytest.approx(n_star, abs=1e-3)
    assert out["crossover_n"] == math.floor(n_star) + 1
    n = out["crossover_n"]
    assert bench_sfm.model_total_ms(n, 900, 2) < bench_sfm.model_total_ms(n, 100, 300)
    assert bench_sfm.model_total_ms(n - 1, 900, 2) >= bench_sfm.model_total_ms(n - 1, 100, 300)
    # a method that is costlier at both steps never crosses
    assert bench_sfm.crossover(900.0, 400.0, 100.0, 300.0)["crossover_n"] is None


def test_sfm_benchmark_tiny(tmp_path):
    import ros_utils  # small cached synthetic scene (320×240)

    frames = list(ros_utils.scene("train").images)[:3]
    import cv2

    images = [(f.name, cv2.resize(f.load_image(), (160, 120), interpolation=cv2.INTER_AREA)) for f in frames]
    cfg = bench_sfm.SfmBenchConfig(ns=(2, 3), image_size=(160, 120), max_keypoints=128,
                                   model_ns=tuple(range(2, 21)), progress=False)
    payload = bench_sfm.run_benchmark(cfg, images, "synthetic rostest")
    assert payload["measured_n"] == [2, 3]
    for row in payload["measured"]:
        n = row["n"]
        assert row["pairs"] == n * (n - 1) // 2 and row["label"] == "measured"
        for k in ("conditioned", "lighterglue"):
            r = row[k]
            assert len(r["samples"]["extract_ms"]) == n
            assert len(r["samples"]["match_ms"]) == row["pairs"]
            parts = r["extract_ms_sum"] + r["cache_write_ms"] + r["cache_read_ms"] + r["match_ms_sum"]
            assert r["total_ms"] == pytest.approx(parts, abs=0.05)
            assert 0 < r["keypoints_median"] <= 128
        # the conditioned extraction carries the semantic and reasoning stages, LighterGlue's does not
        assert {"texture", "semantic", "reasoning"} <= set(row["conditioned"]["extract_stages_ms_median"])
        assert "semantic" not in row["lighterglue"]["extract_stages_ms_median"]
    model = payload["model"]
    assert model["n"] == list(range(2, 21))
    for k in ("conditioned", "lighterglue"):
        f = payload["fit"][k]
        assert [r["n"] for r in f["residuals"]] == [2, 3]
        for r in f["residuals"]:
            assert r["residual_ms"] == pytest.approx(1e3 * (r["measured_s"] - r["model_s"]), abs=1.0)
        ys = model[f"{k}_s"]
        assert len(ys) == len(model["n"]) and all(b >= a for a, b in zip(ys, ys[1:]))
        assert ys[0] == pytest.approx(2 * f["extract_ms_per_image"] / 1e3 + f["match_ms_per_pair"] / 1e3, abs=1e-3)
    assert payload["ratio_n"] == 20 and "ratio_at_20" in payload
    tc, tl = model["conditioned_s"][-1], model["lighterglue_s"][-1]
    assert payload["ratio_at_20"] == pytest.approx(tl / tc, rel=1e-2)
    if payload["crossover_n"] is not None:
        i = model["n"].index(payload["crossover_n"])
        assert model["conditioned_s"][i] < model["lighterglue_s"][i]
    assert "reasoning_weights" in payload
    out = write_json(tmp_path / "sfm.json", payload)
    back = json.loads(out.read_text())
    assert back["benchmark"] == "sfm" and "machine" in back
    png = bench_sfm.plot(back, tmp_path / "sfm.png")
    assert png.stat().st_size > 1000


# ---------------------------------------------------------------------------------------------- latency
def _row(kp, prec, p50, loc, errs):
    return {"keypoints": kp, "precision": prec, "p50_ms": p50, "p95_ms": p50 * 1.2, "localized": loc,
            "frames": len(errs), "errors_m": errs, "median_error_m": float(np.median([e if e is not None else
                                                                                      np.inf for e in errs])),
            "median_error_deg": 0.1}


def test_precision_comparison_and_target():
    from benchmarks import bench_latency as bl

    rows = [_row(1024, "fp32", 300.0, 3, [0.010, 0.011, 0.012]), _row(1024, "bf16", 140.0, 3, [0.010, 0.012, 0.012]),
            _row(2048, "fp32", 500.0, 3, [0.010, 0.011, 0.012]), _row(2048, "bf16", 400.0, 2, [0.010, None, 0.012])]
    cmp = {c["keypoints"]: c for c in bl.compare_precisions(rows)}
    assert cmp[1024]["bf16_speedup_p50"] == pytest.approx(300.0 / 140.0, abs=1e-3)
    assert cmp[1024]["same_frames_localized"] and cmp[1024]["bf16_loses_nothing"]
    assert not cmp[2048]["same_frames_localized"] and not cmp[2048]["bf16_loses_nothing"]
    tgt = bl.target_check(rows, {"1024kp-fp32": 10.0})
    assert tgt["fp32"]["met"] is False and tgt["bf16"]["met"] is True
    assert tgt["fp32"]["p50_ms_with_reasoning_estimate"] == pytest.approx(310.0)
    assert tgt["fp32"]["2048"]["met"] is False            # 500 ms > 300 ms


def test_lighterglue_ratio_and_ratio_target():
    from benchmarks import bench_latency as bl

    rows = [_row(1024, "fp32", 140.0, 3, [0.01] * 3), _row(1024, "fp32", 700.0, 3, [0.01] * 3),
            _row(2048, "fp32", 280.0, 3, [0.01] * 3), _row(2048, "fp32", 900.0, 3, [0.01] * 3)]
    for r, m in zip(rows, ("conditioned", "lighterglue") * 2):
        r["method"] = m
    bl.add_baseline_ratios(rows)
    assert rows[0]["ratio_to_lighterglue"] == pytest.approx(0.2) and rows[0]["lighterglue_p50_ms"] == 700.0
    assert "ratio_to_lighterglue" not in rows[1]
    assert rows[2]["ratio_to_lighterglue"] == pytest.approx(280.0 / 900.0, abs=1e-3)
    tgt = bl.target_check(rows)
    assert tgt["fp32"]["ratio_met"] is True and tgt["fp32"]["met"] is True and tgt["fp32"]["2048"]["met"] is True
    rows[0]["p50_ms"] = 200.0
    bl.add_baseline_ratios(rows)
    tgt = bl.target_check(rows)
    assert tgt["fp32"]["p50_met"] is False and tgt["fp32"]["ratio_met"] is False and tgt["fp32"]["met"] is False
    assert bl.compare_precisions(rows) == []              # only conditioned rows are compared


def test_latency_node_tiny(tmp_path):
    pytest.importorskip("rclpy")
    import ros_utils

    from benchmarks import bench_latency as bl

    frames = [(f, f.load_image()) for f in list(ros_utils.scene("test").images)[:2]]
    cfg = bl.NodeConfig(keypoints=256, precision="fp32", map_dir=str(ros_utils.map_dir()))
    rows = bl.measure_nodes([cfg], frames, passes=1, warmup_frames=1, timeout_s=120.0, threads=1,
                            domain_id=ros_utils.DOMAIN_ID, progress=False, inprocess_frames=1,
                            reasoning_estimate=True)
    assert len(rows) == 1
    r = rows[0]
    assert (r["keypoints"], r["precision"]) == (256, "fp32")
    assert r["frames"] == 2 and r["answered"] == 2 and 0 <= r["localized"] <= 2
    assert r["p50_ms"] > 0 and r["p95_ms"] >= r["p50_ms"] - 1e-6
    # the node's own stage timings from ~/frame_status
    assert {"extract", "retrieval", "matching", "pnp"} <= set(r["stages_ms"])
    assert r["node_latency_p50_ms"] is not None and r["node_latency_p50_ms"] <= r["p50_ms"] + 1.0
    assert r["peak_rss_mb"] is not None and r["peak_rss_mb"] > 50
    assert len(r["errors_m"]) == 2 and len(r["errors_deg"]) == 2
    if r["localized"]:
        assert r["median_error_m"] is not None and r["median_error_m"] < 0.5
    # the in-process breakdown of the same frame, and the random-init reasoning estimate
    st = r["stages_ms_inprocess"]
    assert {"extract", "extract.texture", "extract.semantic", "matching", "pnp", "total"} <= set(st)
    assert st["total"] >= st["extract"] and r["reasoning_ms_estimate"] > 0
    assert {"extract", "total"} <= set(r["stages_ms_node_same_frames"])   # the node's stages on those frames
    assert r["node_unaccounted_ms_p50"] is not None and r["node_unaccounted_ms_p50"] >= -0.05   # latency ⊇ stages
    payload = {"results": rows, "precision_comparison": bl.compare_precisions(rows),
               "target": bl.target_check(rows)}
    back = json.loads(write_json(tmp_path / "latency.json", payload).read_text())
    assert back["results"][0]["keypoints"] == 256 and "stages_ms" in back["results"][0]


def test_verification_cost_pairs_fp32_rows_of_the_same_run():
    from benchmarks import bench_latency as bl

    rows = [dict(_row(1024, "fp32", 330.0, 3, [0.01] * 3), verify=True),
            dict(_row(1024, "fp32", 300.0, 3, [0.01] * 3), verify=False),
            dict(_row(1024, "bf16", 200.0, 3, [0.01] * 3), verify=True),
            dict(_row(2048, "fp32", 500.0, 3, [0.01] * 3), verify=True),   # no baseline: not reported
            dict(_row(1024, "fp32", 2600.0, 3, [0.01] * 3), verify=True, method="lighterglue")]  # not paired
    cost = bl.verification_cost(rows)
    assert [c["keypoints"] for c in cost] == [1024] and cost[0]["ratio"] == pytest.approx(1.1)
    assert bl.NodeConfig(1024, "fp32", "m", verify=False).label == "1024kp-fp32-noverify"
    assert cost[0]["ratio_ci90"] is None and cost[0]["met_robustly"] is None   # 3 frames: no interval


def test_verification_cost_interval_from_the_frames():
    """The ratio's bootstrap interval: seeded, around the point ratio, narrow when the runs are steady and wide
    when they are not; the one-line summary says on which side of the 1.1 bound it lies."""
    from benchmarks import bench_latency as bl

    rng = np.random.default_rng(3)
    off = list(100 + rng.normal(0, 2, 30))

    def cost(on: list[float]) -> dict:
        rows = [dict(_row(1024, "fp32", float(np.median(on)), 30, [0.01] * 30), verify=True, latency_ms=on),
                dict(_row(1024, "fp32", float(np.median(off)), 30, [0.01] * 30), verify=False, latency_ms=off)]
        return bl.verification_cost(rows)[0]

    steady = cost(list(105 + rng.normal(0, 2, 30)))
    lo, hi = steady["ratio_ci90"]
    assert lo <= steady["ratio"] <= hi and hi - lo < 0.05 and steady["met_robustly"] and steady["met"]
    assert cost(list(105 + rng.normal(0, 2, 30)))["ratio_ci90"] != steady["ratio_ci90"]   # depends on the frames
    assert bl.median_ratio_interval(steady_on := [105.0 + k % 7 for k in range(30)], off) == \
        bl.median_ratio_interval(steady_on, off)                                          # seeded
    noisy = cost(list(108 + rng.normal(0, 15, 30)))
    lo2, hi2 = noisy["ratio_ci90"]
    assert hi2 - lo2 > hi - lo and lo2 < 1.1 < hi2 and not noisy["met_robustly"]
    assert "straddles the bound" in bl.describe_verification_cost(noisy)
    slow = cost(list(125 + rng.normal(0, 2, 30)))
    assert not slow["met"] and slow["ratio_ci90"][0] > 1.1
    assert "above the bound" in bl.describe_verification_cost(slow)
    assert "below the bound" in bl.describe_verification_cost(steady)
def test_stage_ablation_tiny():
    """In-process before/after of every stage on the test map: each pair timed, every strategy present."""
    import ros_utils

    from benchmarks.stage_ablation import run_ablation
    from semcond_core.correspondence import STRATEGIES

    frames = [(f, f.load_image()) for f in list(ros_utils.scene("test").images)[:1]]
    out = run_ablation([(256, str(ros_utils.map_dir()))], frames, repeats=1, n_frames=1)["256"]
    for stage in ("semantic", "semantic_resolution", "semantic_runtime", "branches", "texture", "matching",
                  "texture_nms", "texture_total", "matching_kernels", "matching_prepared"):
        assert out[stage]["before_ms"] > 0 and out[stage]["after_ms"] > 0 and out[stage]["speedup"] > 0
    assert out["matching"]["before"] == "matching_per_image" and out["default_matching"] == "segments"
    assert set(out["matching_all_strategies_ms"]) == set(STRATEGIES)
    if "texture_openvino_f32" in out:       # OpenVINO installed: f32 vs the node's semantic precision
        assert out["semantic_precision"]["before"] == "semantic_openvino_f32" and out["semantic_precision"]["after_ms"] > 0


def test_dev_seed_noise_rule():
    """Seed ranges that overlap are noise; a precision whose best seed is below the other's worst is not."""
    from benchmarks.bench_dev_seed_noise import within_noise

    def row(r, e):
        return {"recall_5cm_5deg": {"min": r[0], "max": r[1]}, "median_error_m": {"min": e[0], "max": e[1]}}

    ref = row((0.8, 0.9), (0.031, 0.035))
    assert within_noise(ref, row((0.8, 0.9), (0.030, 0.033)))
    assert within_noise(ref, row((0.9, 0.9), (0.020, 0.025)))        # better is never outside the noise
    assert not within_noise(ref, row((0.6, 0.7), (0.030, 0.033)))    # recall below every seed of ref
    assert not within_noise(ref, row((0.8, 0.9), (0.036, 0.040)))    # median above every seed of ref


def test_reasoning_size_benchmark_tiny(tmp_path):
    """Every variant of the grid is timed, the key-subsampled ones say so, and the reference ratio is 1."""
    from benchmarks import bench_reasoning_size

    out = tmp_path / "rsize.json"
    assert bench_reasoning_size.main(["--json", str(out), "--keypoints", "64", "--threads", "1",
                                      "--precisions", "fp32", "--repeats", "1"]) == 0
    rows = json.loads(out.read_text())["runs"][0]["rows"]
    assert len(rows) == len(bench_reasoning_size.GRID)
    by = {r["variant"]: r for r in rows}
    assert by["L5xD256"]["ratio_to_reference"] == 1.0 and by["L5xD256"]["attention_keypoints"] is None
    assert by["L5xD256xK256"]["attention_keypoints"] == 256 and by["L5xD256xK256"]["params"] == by["L5xD256"]["params"]
    assert all(r["median_ms"] > 0 for r in rows)


def test_verify_cost_benchmark_tiny(tmp_path):
    """bench_verify_cost on the small 320×240 scene: both variants localize the same queries with the same
    decisions (bit-equal poses), and the JSON says so with per-variant stage medians."""
    import ros_utils

    from benchmarks import bench_verify_cost

    spec = f"7scenes:{ros_utils.scene_root()}@train@test"
    out = bench_verify_cost.run_scene("tiny", spec, tmp_path, 256, bench_verify_cost.VARIANTS, repeats=1)
    assert out["queries"] == 6 and set(out["variants"]) == {"off", "reference", "default"}
    ref, new, off = (out["variants"][k] for k in ("reference", "default", "off"))
    assert ref["config"]["threads"] == 1 and new["config"]["threads"] == 2 and off["config"]["enabled"] is False
    assert new["identical"] and not new["decisions_differing"]
    assert all(v["total_ms_median"] >= v["pnp_verify_ms_median"] >= v["verify_ms_median"] > 0 for v in (ref, new))
    # verification off: no verify stage, its own overhead is 0 and the others' is measured against it
    assert off["verify_ms_median"] == 0 and off["overhead_ms_median"] == 0 and off["identical"] is None
    assert all(v["overhead_ms_median"] is not None and v["ratio_total_vs_off"] > 0 for v in (ref, new))


def test_camera_fit_benchmark_tiny(tmp_path):
    """bench_camera_fit on the small 320×240 scene: the right focal length is localized with and without the check,
    one 30 % long is refused by it (the inliers' fit near the true focal length) and published off without it; one
    4 % long passes the check, and only the covariance with the focal length's uncertainty covers its error."""
    import argparse

    import ros_utils

    from benchmarks import bench_camera_fit

    args = argparse.Namespace(map=str(ros_utils.map_dir()), dataset=f"7scenes:{ros_utils.scene_root()}",
                              frames="test", queries=2, scales="1,1.04,1.3", json=str(tmp_path / "fit.json"))
    out = bench_camera_fit.run(args)
    right, wrong = out["by_scale"]["1"], out["by_scale"]["1.3"]
    assert right["check"]["summary"]["localized"] == right["no_check"]["summary"]["localized"] == 2
    assert wrong["check"]["summary"]["localized"] == 0 and wrong["check"]["summary"]["refusals"] == ["camera_mismatch"]
    f_true = ros_utils.scene("test").images[0].camera.K[0, 0]
    lo, hi = wrong["check"]["summary"]["fitted_focal_px_min_max"]
    assert 0.95 * f_true <= lo <= hi <= 1.05 * f_true
    published = wrong["no_check"]["per_query"]
    assert all(r["localized"] for r in published) and min(r["error_m"] for r in published) > max(
        r["error_m"] for r in right["no_check"]["per_query"])
    near = out["by_scale"]["1.04"]
    assert near["check"]["summary"]["localized"] == near["check_exact_covariance"]["summary"]["localized"] == 2
    assert near["check"]["summary"]["within_3sigma"] == 1.0 > near["check_exact_covariance"]["summary"]["within_3sigma"]


def test_accepted_pose_features_tiny(tmp_path):
    """accepted_pose_features on the small 320×240 scene: every published pose gets its error and the features the
    verifier could use (the parallax computed though never refusing), and the summary spans the correct poses."""
    import ros_utils

    from benchmarks import accepted_pose_features as apf

    spec = f"7scenes:{ros_utils.scene_root()}@train@test"
    rows = apf.scene_features("tiny", spec, tmp_path, "no-parallax", max_keypoints=256)
    published = [r for r in rows if r["localized"]]
    assert len(rows) == 6 and published
    for r in published:
        assert math.isfinite(r["error_m"]) and r["inliers"] >= 30 and 0 < r["spread"] <= 1 and r["nees"] >= 0
        assert r["parallax_median_deg"] > 0 and r["position_sigma"] > 0 and r["residual_median_px"] >= 0
    summary = apf.summarize(rows)["parallax_median_deg"]
    ok = [r["parallax_median_deg"] for r in published if not r["wrong"]]
    assert summary["correct_min"] == min(ok) and summary["correct_max"] == max(ok)
