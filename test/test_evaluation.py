"""Pose metrics, results files and the `semcond evaluate` command, against hand-computed values."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from semcond_core import evaluation as ev
from semcond_core.errors import DatasetError, InputError
from semcond_core.results_io import read_covariances, read_failures, read_results, write_results
from semcond_core.types import Pose


def rot(axis, deg):
    """Rodrigues rotation matrix (independent of the code under test)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


def pose_at(R, centre):
    """cam_from_world with rotation R and camera centre `centre` (world)."""
    return Pose(R, -np.asarray(R) @ np.asarray(centre, float))


GT_R = rot([0.3, -1.0, 0.2], 37.0)
GT_C = np.array([1.0, -2.0, 0.5])
GT = pose_at(GT_R, GT_C)


def perturbed(dt_m, dr_deg, axis=(0.0, 0.0, 1.0), direction=(1.0, 0.0, 0.0)):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return pose_at(rot(axis, dr_deg) @ GT_R, GT_C + dt_m * d)


# ----------------------------------------------------------------------------- pose_error


def test_pose_error_known_offsets():
    dt, dr = ev.pose_error(perturbed(0.03, 10.0, axis=(1, 2, 3), direction=(0, 1, 1)), GT)
    assert dt == pytest.approx(0.03, abs=1e-12)
    assert dr == pytest.approx(10.0, abs=1e-9)
    # translation vector t differs from the centre: a pure rotation about the camera centre moves t
    est = perturbed(0.0, 90.0, axis=(0, 1, 0))
    assert np.linalg.norm(est.t - GT.t) > 0.5
    dt, dr = ev.pose_error(est, GT)
    assert dt == pytest.approx(0.0, abs=1e-12) and dr == pytest.approx(90.0, abs=1e-9)


def test_rotation_angle_accurate_at_extremes():
    assert ev.pose_error(GT, GT) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.0, abs=1e-9))
    # arccos((tr-1)/2) loses this completely (cos(1e-6 deg) == 1 in float64 up to 1.5e-16)
    assert ev.rotation_angle_deg(rot([1, 1, 0], 1e-6)) == pytest.approx(1e-6, rel=1e-6)
    assert ev.rotation_angle_deg(rot([0, 0, 1], 180.0)) == pytest.approx(180.0, abs=1e-9)
    assert ev.rotation_angle_deg(rot([0, 1, 0], 179.9)) == pytest.approx(179.9, abs=1e-7)
    # slightly non-orthonormal input (e.g. from float32 storage) stays in range
    R = rot([1, 0, 0], 0.0) * (1 + 1e-7)
    assert 0.0 <= ev.rotation_angle_deg(R) < 1e-3


# ----------------------------------------------------------------------------- localization metrics


def make_case():
    gt = {f"q{i}": GT for i in range(5)}
    est = {
        "q0": perturbed(0.005, 0.5),     # within every threshold
        "q1": perturbed(0.029, 2.9),     # within (3cm,3), (5cm,5), (50cm,5), (5m,10); not (2cm,2) nor (25cm,2)
        "q2": perturbed(0.2, 1.5),       # within (25cm,2), (50cm,5), (5m,10) only
        "q3": None,                      # failed
        # q4 missing entirely
        "extra": GT,                     # no ground truth: ignored
    }
    return est, gt


def test_evaluate_localization_recall_and_medians_with_failures():
    est, gt = make_case()
    m = ev.evaluate_localization(est, gt)
    assert m.num_queries == 5
    assert m.localized_fraction == pytest.approx(3 / 5)
    expected = {"0.01m,1deg": 1 / 5, "0.02m,2deg": 1 / 5, "0.03m,3deg": 2 / 5, "0.05m,5deg": 2 / 5,
                "0.25m,2deg": 2 / 5, "0.5m,5deg": 3 / 5, "5m,10deg": 3 / 5}
    assert list(m.recall) == list(expected)
    for k, v in expected.items():
        assert m.recall[k] == pytest.approx(v), k
    # sorted t: 0.005, 0.029, 0.2, inf, inf → 0.2 ; sorted r: 0.5, 1.5, 2.9, inf, inf → 2.9
    assert m.median_translation_m == pytest.approx(0.2)
    assert m.median_rotation_deg == pytest.approx(2.9)
    errs = {n: (t, r) for n, t, r in m.errors}
    assert set(errs) == set(gt)
    assert errs["q3"] == (math.inf, math.inf) and errs["q4"] == (math.inf, math.inf)


def test_rotation_threshold_alone_can_reject():
    gt = {"a": GT, "b": GT}
    est = {"a": perturbed(0.001, 1.5), "b": perturbed(0.001, 0.9)}   # tiny offset, 1.5° fails (1cm,1°)
    m = ev.evaluate_localization(est, gt)
    assert m.recall["0.01m,1deg"] == pytest.approx(0.5)
    assert m.recall["0.02m,2deg"] == pytest.approx(1.0)


def test_json_writes_null_for_infinite_and_table_shows_percentages():
    gt = {f"q{i}": GT for i in range(3)}
    m = ev.evaluate_localization({"q0": perturbed(0.01, 0.2)}, gt)   # 2 of 3 failed → medians inf
    assert math.isinf(m.median_translation_m) and math.isinf(m.median_rotation_deg)
    j = m.to_json()
    text = json.dumps(j, allow_nan=False)   # must not contain Infinity
    back = json.loads(text)
    assert back["median_translation_m"] is None and back["median_rotation_deg"] is None
    assert back["num_queries"] == 3
    assert back["localized_fraction"] == pytest.approx(1 / 3)
    assert back["recall"]["0.05m,5deg"] == pytest.approx(1 / 3)
    pq = {p["name"]: p for p in back["per_query"]}
    assert pq["q1"]["translation_m"] is None and pq["q1"]["localized"] is False
    assert pq["q0"]["translation_m"] == pytest.approx(0.01) and pq["q0"]["localized"] is True
    table = m.format_table()
    assert "33.3 %" in table                    # localized and the recalls
    assert "within 5 cm, 5 deg" in table and "within 5 m, 10 deg" in table


def test_evaluate_localization_rejects_empty_ground_truth():
    with pytest.raises(InputError):
        ev.evaluate_localization({"a": GT}, {})


# ----------------------------------------------------------------------------- relative pose


def test_relative_pose_error_rotation_and_sign_invariant_direction():
    R_gt = rot([0, 1, 0], 20.0)
    t_gt = np.array([1.0, 0.0, 0.0])
    eR, et = ev.relative_pose_error(rot([0, 0, 1], 10.0) @ R_gt, 3.0 * t_gt, R_gt, t_gt)
    assert eR == pytest.approx(10.0, abs=1e-9) and et == pytest.approx(0.0, abs=1e-9)
    # flipped sign (E ambiguity) is no error; a direction 30° off and 150° off are both 30°
    assert ev.relative_pose_error(R_gt, -t_gt, R_gt, t_gt)[1] == pytest.approx(0.0, abs=1e-9)
    t30 = rot([0, 0, 1], 30.0) @ t_gt
    assert ev.relative_pose_error(R_gt, t30, R_gt, t_gt)[1] == pytest.approx(30.0, abs=1e-9)
    assert ev.relative_pose_error(R_gt, -t30, R_gt, t_gt)[1] == pytest.approx(30.0, abs=1e-9)
    assert ev.relative_pose_error(R_gt, rot([0, 1, 0], 90.0) @ t_gt, R_gt, t_gt)[1] == pytest.approx(90.0)


def test_relative_pose_error_failures_are_infinite():
    R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    assert ev.relative_pose_error(None, None, R, t) == (math.inf, math.inf)
    assert ev.relative_pose_error(R, np.zeros(3), R, t) == (math.inf, math.inf)
    assert ev.relative_pose_error(R, np.array([np.nan, 0, 1]), R, t) == (math.inf, math.inf)


def test_pose_auc_hand_computed():
    errors = [3.0, math.inf, 1.0, float("nan")]
    auc = ev.pose_auc(errors, thresholds=(2, 5, 10))
    # curve: (0,0) (1,.25) (3,.5) then flat at .5; failures count in n but never rise the curve
    # @2: .5*1*.25 + 1*.25 = .375 → /2 = 18.75 %
    # @5: .125 + 2*(.25+.5)/2 + 2*.5 = 1.875 → /5 = 37.5 %
    # @10: .125 + .75 + 7*.5 = 4.375 → /10 = 43.75 %
    assert auc == {"2": pytest.approx(18.75), "5": pytest.approx(37.5), "10": pytest.approx(43.75)}
    assert list(ev.pose_auc([0.0, 0.0])) == ["5", "10", "20"]
    assert ev.pose_auc([0.0, 0.0])["5"] == pytest.approx(100.0)
    assert ev.pose_auc([math.inf] * 3)["20"] == 0.0
    # a single error e < t: area t - e/2 over t
    assert ev.pose_auc([4.0], (10,))["10"] == pytest.approx(80.0)
    with pytest.raises(InputError):
        ev.pose_auc([])


# ----------------------------------------------------------------------------- results files


def test_results_roundtrip_and_comments(tmp_path):
    poses = {"seq-01/frame-000000.color.png": GT, "b.jpg": perturbed(0.3, 40.0, axis=(1, -1, 0))}
    path = tmp_path / "sub" / "results.txt"
    write_results(path, poses, header="made by a test")
    text = path.read_text()
    assert text.startswith("# made by a test\n")
    first = text.splitlines()[1].split()
    assert first[0] == "seq-01/frame-000000.color.png" and len(first) == 8
    q = np.array([float(v) for v in first[1:5]])
    assert np.allclose(Pose.from_qt(q, np.zeros(3)).R, GT.R, atol=1e-12)
    assert np.allclose([float(v) for v in first[5:]], GT.t)
    back = read_results(path)
    assert list(back) == list(poses)
    for n in poses:
        assert np.allclose(back[n].R, poses[n].R, atol=1e-12) and np.allclose(back[n].t, poses[n].t, atol=1e-12)


def test_read_results_hloc_line_and_errors(tmp_path):
    p = tmp_path / "r.txt"
    # 90° about z: q = (cos45, 0, 0, sin45)
    p.write_text("# hloc\n\nimg.png 0.7071067811865476 0 0 0.7071067811865476 1 2 3\n")
    pose = read_results(p)["img.png"]
    assert np.allclose(pose.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert np.allclose(pose.t, [1, 2, 3])
    for bad, why in (("img.png 1 0 0 0 1 2\n", "8 fields"), ("img.png 1 0 0 x 1 2 3\n", "non-numeric"),
                     ("img.png 0 0 0 0 1 2 3\n", "zero quaternion"), ("img.png 1 0 0 0 1 2 nan\n", "non-finite")):
        p.write_text("# c\nok.png 1 0 0 0 0 0 0\n" + bad)
        with pytest.raises(DatasetError, match=f"r.txt:3: .*{why}"):
            read_results(p)
    p.write_text("a 1 0 0 0 0 0 0\na 1 0 0 0 0 0 0\n")
    with pytest.raises(DatasetError, match="r.txt:2: .*twice"):
        read_results(p)
    # an unreadable file is one error naming it (the sidecars are read the same way)
    p.write_bytes(b"img.png \xff\xfe 0 0 0 0 0 0\n")
    for reader in (read_results, read_covariances, read_failures):
        with pytest.raises(DatasetError, match="r.txt is not a text file"):
            reader(p)
    with pytest.raises(DatasetError, match="cannot read .*nope.txt"):
        read_results(tmp_path / "nope.txt")


# ----------------------------------------------------------------------------- CLI


@pytest.fixture
def scene(tmp_path):
    """A real scene on disk in the 7-Scenes layout: frames q0..q4 at the ground-truth pose GT, frame "nogt"
    (the sixth) without a pose.txt. Returns the DATASET spec and the frame name of each case name."""
    import cv2

    from semcond_core.datasets.sevenscenes import write_pose_file

    seq = tmp_path / "scene" / "seq-01"
    seq.mkdir(parents=True)
    names = {}
    for i, key in enumerate(["q0", "q1", "q2", "q3", "q4", "nogt"]):
        cv2.imwrite(str(seq / f"frame-{i:06d}.color.png"), np.full((48, 64, 3), 40 * i, np.uint8))
        if key != "nogt":
            write_pose_file(seq / f"frame-{i:06d}.pose.txt", GT)
        names[key] = f"seq-01/frame-{i:06d}.color.png"
    return f"7scenes:{seq.parent}", names


def renamed(d: dict, names: dict[str, str]) -> dict:
    """A case's dict with its q-names replaced by the frames' names (other keys as they are)."""
    return {names.get(k, k): v for k, v in d.items()}


def test_cli_evaluate_table_and_json(tmp_path, capsys, scene):
    from semcond_core.cli import main

    spec, names = scene
    est, _ = make_case()
    res = tmp_path / "res.txt"
    write_results(res, renamed({k: v for k, v in est.items() if v is not None}, names))
    out = tmp_path / "o" / "m.json"
    rc = main(["evaluate", str(res), spec, "--json", str(out)])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "60.0 %" in stdout and "20.0 %" in stdout
    j = json.loads(out.read_text())
    assert j["num_queries"] == 5                     # the image without ground truth is not a query
    assert j["recall"]["0.25m,2deg"] == pytest.approx(0.4)
    assert j["recall"]["0.5m,5deg"] == pytest.approx(0.6)
    assert j["median_translation_m"] == pytest.approx(0.2)
    # --frames reaches the loader: every=2 keeps q0, q2, q4 (q4 not localized)
    assert main(["evaluate", str(res), spec, "--frames", "every=2", "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert j["num_queries"] == 3 and j["frames"] == "every=2"
    assert j["recall"]["0.25m,2deg"] == pytest.approx(2 / 3) and j["recall"]["0.01m,1deg"] == pytest.approx(1 / 3)


def test_cli_evaluate_errors_are_one_line(tmp_path, capsys, scene):
    from semcond_core.cli import main

    spec, _ = scene
    res = tmp_path / "res.txt"
    res.write_text("q0 1 0 0 0 0 0\n")
    assert main(["evaluate", str(res), spec]) == 2
    assert "res.txt:1" in capsys.readouterr().err
    res.write_text("other/name.png 1 0 0 0 0 0 0\n")
    assert main(["evaluate", str(res), spec]) == 2
    assert "none of the 1 names" in capsys.readouterr().err


# ----------------------------------------------------------------------------- wrong poses + covariance honesty


def honesty_case():
    gt = {f"q{i}": GT for i in range(5)}
    cov = np.diag([0.01, 0.04, 0.09, 1e-4, 1e-4, 1e-4])      # σ = 10, 20, 30 cm in x, y, z
    est = {
        "q0": perturbed(0.1, 0.0, direction=(1, 0, 0)),      # 1σ in x: NEES 1
        "q1": perturbed(0.6, 0.0, direction=(0, 1, 0)),      # wrong (0.6 m > 0.5 m), 3σ in y: NEES 9
        "q2": perturbed(0.03, 6.0, direction=(0, 0, 1)),     # wrong (6° > 5°), NEES 0.01
        "q3": perturbed(0.2, 0.0, direction=(1, 0, 0)),      # 2σ ... but its covariance claims σ 2 cm: NEES 100
        # q4 not localized: counts in wrong_fraction's denominator, never in NEES
    }
    covs = {"q0": cov, "q1": cov, "q2": cov[:3, :3], "q3": np.diag([4e-4] * 3)}
    return est, gt, covs


def test_wrong_fraction_and_nees_by_hand():
    est, gt, covs = honesty_case()
    m = ev.evaluate_localization(est, gt, covs, {"q4": "ambiguous: 2 hypotheses"})
    assert m.wrong_count == 2 and m.wrong_fraction == pytest.approx(2 / 5)
    assert set(m.wrong_names) == {"q1", "q2"}
    assert m.nees["q0"] == pytest.approx(1.0)
    assert m.nees["q1"] == pytest.approx(9.0)
    assert m.nees["q2"] == pytest.approx(0.03 ** 2 / 0.09)
    assert m.nees["q3"] == pytest.approx(0.04 / 4e-4)
    assert "q4" not in m.nees
    # sorted 0.01, 1, 9, 100 → median (1 + 9) / 2; 3 of 4 within chi²₃(0.997) = 14.2
    assert m.nees_median == pytest.approx(5.0)
    assert m.within_3sigma_fraction == pytest.approx(0.75)
    j = m.to_json()
    for key in ("wrong_fraction", "wrong_count", "nees_median", "within_3sigma_fraction"):
        assert key in j
    q = {d["name"]: d for d in j["per_query"]}
    assert q["q1"]["wrong"] and q["q2"]["wrong"] and not q["q0"]["wrong"] and not q["q4"]["wrong"]
    assert q["q4"]["reason"].startswith("ambiguous") and q["q3"]["nees"] == pytest.approx(100.0)
    table = m.format_table()
    assert "2 = 40.0 %" in table and "75.0 %" in table and "5.00" in table
    assert "wrong poses 2/5" in m.honesty_line() and "within 3σ 75 %" in m.honesty_line()


def test_nees_degenerate_and_absent_covariances():
    est, gt, _ = honesty_case()
    assert ev.position_nees(est["q0"], GT, np.zeros((3, 3))) == math.inf
    assert ev.position_nees(est["q0"], GT, np.full((3, 3), np.nan)) == math.inf
    with pytest.raises(InputError):
        ev.position_nees(est["q0"], GT, np.eye(2))
    m = ev.evaluate_localization(est, gt)
    assert m.nees_median is None and m.within_3sigma_fraction is None and m.wrong_count == 2
    assert "n/a" in m.format_table()
    assert json.loads(json.dumps(m.to_json()))["within_3sigma_fraction"] is None


def test_cli_evaluate_reads_covariance_sidecar(tmp_path, capsys, scene):
    from semcond_core.cli import main
    from semcond_core.results_io import covariance_path, failures_path, write_covariances, write_failures

    spec, names = scene
    est, _, covs = honesty_case()
    res = tmp_path / "res.txt"
    write_results(res, renamed(est, names))
    full = {n: (c if c.shape == (6, 6) else np.pad(c, ((0, 3), (0, 3))) + np.diag([0, 0, 0, 1, 1, 1]))
            for n, c in covs.items()}
    write_covariances(covariance_path(res), renamed(full, names))
    write_failures(failures_path(res), renamed({"q4": "ambiguous: tie"}, names))
    out = tmp_path / "m.json"
    assert main(["evaluate", str(res), spec, "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert j["wrong_count"] == 2 and j["within_3sigma_fraction"] == pytest.approx(0.75)
    assert {d["name"]: d for d in j["per_query"]}[names["q4"]]["reason"] == "ambiguous: tie"
    assert "within 3 sigma" in capsys.readouterr().out
    (tmp_path / "bad.cov").write_text("q0 1 2 3\n")
    assert main(["evaluate", str(res), spec, "--covariance", str(tmp_path / "bad.cov")]) == 2
    assert "bad.cov:1" in capsys.readouterr().err
    assert main(["evaluate", str(res), spec, "--covariance", str(tmp_path / "none.cov")]) == 2
