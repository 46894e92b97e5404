"""benchmarks.verification_compare: two bench_verification runs compared query by query."""
from __future__ import annotations

import copy
import json

from benchmarks.verification_compare import compare, main


def _run() -> dict:
    variant = {"failed": {"q3": "ambiguous: 4 pose hypotheses, best 10 vs 9"}, "errors": {"q1": [0.01, 0.2]},
               "localized_fraction": 0.5, "wrong_count": 0, "wrong_names": [], "median_translation_m": 0.01,
               "verify_ms_median": 20.0, "latency_ratio_vs_today": 1.1}
    frames = [{"name": "q1", "published": True, "gate": "published", "error_m": 0.01},
              {"name": "q3", "published": False, "gate": "refused", "error_m": None}]
    return {"scenes": {"s": {"variants": {"default": variant},
                             "sequence": {"seq-default": {"frames": frames, "correct_fraction": 0.5, "wrong_count": 0}}}}}


def test_identical_runs_compare_identical_whatever_their_timings():
    new = _run()
    new["scenes"]["s"]["variants"]["default"]["verify_ms_median"] = 8.0
    new["scenes"]["s"]["sequence"]["seq-default"]["frames"][0]["prior_source_ms"] = 48.8   # a frame's timing
    old = _run()
    old["scenes"]["s"]["sequence"]["seq-default"]["frames"][0]["prior_source_ms"] = 113.5
    assert compare(old, new)["identical"]


def test_a_changed_refusal_a_changed_pose_and_a_changed_frame_are_each_found():
    for change in ("reason", "pose", "frame"):
        new = copy.deepcopy(_run())
        v = new["scenes"]["s"]["variants"]["default"]
        if change == "reason":
            v["failed"]["q3"] = "ambiguous: 4 pose hypotheses, best 11 vs 9"
        elif change == "pose":
            v["errors"]["q1"] = [0.0100001, 0.2]
        else:
            new["scenes"]["s"]["sequence"]["seq-default"]["frames"][1]["published"] = True
        out = compare(_run(), new)
        assert not out["identical"], change
        d = out["scenes"]["s"]
        if change == "frame":
            assert list(d["sequence"]["seq-default"]["frames_differing"]) == ["q3"]
        else:
            assert list(d["variants"]["default"]["queries_differing"]) == ["q3" if change == "reason" else "q1"]


def test_cli_exit_2_on_an_unreadable_file(tmp_path, caplog):
    good = tmp_path / "a.json"
    good.write_text(json.dumps(_run()))
    assert main([str(good), str(tmp_path / "missing.json")]) == 2
    assert main([str(good), str(good), "--json", str(tmp_path / "c.json")]) == 0
    assert json.loads((tmp_path / "c.json").read_text())["identical"]
