"""Smoke tests of session 9's verify-cost tools: the paired old-vs-new benchmark on the tiny 320×240 scene (the
old code really loaded from git as another package, its results compared bit for bit) and the profile's per-frame
summary on hand-made events. No wall-clock assertions."""
from __future__ import annotations

from pathlib import Path

import pytest


def test_paired_benchmark_loads_the_old_code_and_finds_its_results_identical(tmp_path):
    import ros_utils

    import semcond_core
    from benchmarks import bench_verify_paired
    from benchmarks.bench_verification import _build_map
    from semcond_core.datasets import load_dataset

    root = Path(semcond_core.__file__).resolve().parent.parent
    before = bench_verify_paired.import_before("HEAD", root)
    assert before.__name__ == bench_verify_paired.BEFORE_PACKAGE and Path(before.__file__).parent.name == before.__name__
    spec = f"7scenes:{ros_utils.scene_root()}"
    map_dir = tmp_path / "map"
    _build_map(spec, "train", map_dir, "conditioned", 256)
    frames = list(load_dataset(spec, "test").images)[:3]
    out = bench_verify_paired.run_size(256, frames, before, 1, map_dir)
    assert out["frames"] == 3 and out["identical_to_before"] and not out["differing_frames"]
    assert set(out["localize_ms_median"]) == {"now-on", "now-off", "before-on", "before-off"}
    assert all(v > 0 for v in out["localize_cpu_ms_median"].values())
    assert out["now_ratio_extract_plus_localize"] > 0 and out["before_ratio_extract_plus_localize"] > 0


def test_profile_summary_splits_caller_and_pool_time_and_times_the_groups_after_the_merged_pnp():
    from benchmarks.profile_verify_stage import frame_summary

    ms = 1_000_000
    events = [("Main", "merged_pnp", 10 * ms, 20 * ms, 9 * ms),
              ("pool_0", "group_job", 11 * ms, 35 * ms, 20 * ms),
              ("Main", "wait:group_pnp", 25 * ms, 35 * ms, 0),
              ("Main", "verify_call", 22 * ms, 40 * ms, 8 * ms),
              ("pool_1", "group_job", 200 * ms, 210 * ms, 5 * ms)]      # outside the frame: left out
    s = frame_summary(events, 0, 50 * ms, "Main")
    assert s["caller_ms"] == {"merged_pnp": 10.0, "wait:group_pnp": 10.0, "verify_call": 18.0}
    assert s["pool_ms"] == {"group_job": 24.0} and s["cpu_ms"]["group_job"] == 20.0
    assert s["group_jobs_after_merged_pnp_ms"] == [15.0]
    assert s["merged_pnp_end_to_verify_start_ms"] == pytest.approx(2.0) and s["first_verify_call_ms"] == 18.0
