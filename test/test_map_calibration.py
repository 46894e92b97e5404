"""A calibrated camera for a map built from images (issue #16): ``map build --intrinsics FILE`` and
``map align --refine --camera FILE`` (``calibration_file.py``, ``map_calibration.py``), and the check of a
CameraInfo against a map camera estimated by SfM (``camera_agreement.py``).

The scene is the generated ``synthetic:sfm-calibrated`` loop (36 mapping frames, 8 queries, 640×480) seen by a
camera that no square-pixel, centred model describes: fx = 525, fy = 535.5, principal point (333.5, 229.5), 14 px
right of and 10 px above the centre. The SfM map built without intrinsics (real conditioned features, real
pycolmap) estimates a SIMPLE_RADIAL camera; queries localized with their true calibration against it (after
``map align --refine``) are several times worse than against the map triangulated with the true poses and camera
(measured 8×); with ``--camera`` they are as good.
"""
from __future__ import annotations

import hashlib
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from semcond_core.cli import main as cli_main
from semcond_core.mapbundle import FEATURES, MapBundle, MethodSettings, read_map_yaml

TARGET = 1.5     # issue #16: errors within 1.5x of the map built with the ground-truth poses
SETTINGS = dict(name="conditioned", max_keypoints=1024, reasoning=False)


@pytest.fixture(scope="module")
def scene(synthetic_cache):
    from semcond_core.datasets.synthetic import load_synthetic

    cache = synthetic_cache / "synthetic"
    return load_synthetic("sfm-calibrated", "train", cache=cache), load_synthetic("sfm-calibrated", "test",
                                                                                  cache=cache)


@pytest.fixture(scope="module")
def maps(scene, tmp_path_factory):
    """The map triangulated with the true poses and camera, its query errors, and the SfM map of the same
    images built without intrinsics (same features)."""
    from semcond_core.camera_priors import withhold_calibration
    from semcond_core.datasets.base import write_intrinsics_file
    from semcond_core.mapping import MapBuildConfig, build_map

    train, test = scene
    root = tmp_path_factory.mktemp("calibrated_maps")
    settings = MethodSettings(**SETTINGS)
    method = settings.build(device="cpu")
    cfg = MapBuildConfig(settings=settings, pairs="sequential=4", progress=False)
    build_map(train, root / "gt", method, cfg)
    (root / "sfm").mkdir()
    shutil.copyfile(root / "gt" / FEATURES, root / "sfm" / FEATURES)
    report = build_map(withhold_calibration(train), root / "sfm", method, cfg)
    assert report.mode == "sfm" and report.cameras[0]["intrinsics"] == "estimated"
    intr = root / "intrinsics.txt"
    write_intrinsics_file(intr, train[0].camera)
    return {"gt": root / "gt", "sfm": root / "sfm", "intrinsics": intr, "gt_errors": _errors(root / "gt", test)}


def _errors(map_dir: Path, queries, camera_mismatch_ok: bool = False) -> tuple[float, float]:
    """Median centre (m) / rotation (deg) error of the queries localized with their own true camera. With
    ``camera_mismatch_ok`` (a calibrated camera against a map that kept its SfM estimate) the camera-fit check may
    refuse some as ``camera_mismatch`` — the camera does not fit the map — and the median is over the others."""
    from benchmarks.bench_sfm_accuracy import _localize_errors

    res = _localize_errors(map_dir, queries)
    if camera_mismatch_ok:
        assert all(r.startswith("camera_mismatch") for r in res["refused"]), res["refused"]
        assert res["localized"] >= res["queries"] // 2, res
        ok = np.isfinite(res["centre_errors"])
        return (float(np.median(np.asarray(res["centre_errors"])[ok])),
                float(np.median(np.asarray(res["rotation_errors_deg"])[ok])))
    assert res["localized"] == res["queries"], res
    return res["centre_error_median"], res["rotation_error_median_deg"]


def _poses(train) -> str:
    return f"7scenes:{train.root}"     # the synthetic scene is in the 7-Scenes layout; its train frames are the map's


def _tree_hash(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def camera_map(maps, scene, tmp_path_factory):
    """The SfM map after ``semcond map align --refine --camera intrinsics.txt`` (the CLI's output too)."""
    train, _ = scene
    m = tmp_path_factory.mktemp("camera_map") / "map"
    shutil.copytree(maps["sfm"], m)
    with pytest.MonkeyPatch.context() as mp:
        import io
        import sys

        out = io.StringIO()
        mp.setattr(sys, "stdout", out)
        rc = cli_main(["map", "align", str(m), "--to", _poses(train), "--frames", "train", "--refine",
                       "--camera", str(maps["intrinsics"])])
    assert rc == 0
    return m, out.getvalue()


def test_align_camera_gives_the_gt_pose_maps_accuracy(maps, camera_map, scene, tmp_path):
    """With the queries' own calibration: ``--refine`` alone is far off (the map's camera is square-pixel and
    centred), ``--refine --camera`` is within the issue's 1.5x of the GT-pose map."""
    from semcond_core.alignment import align_map

    train, test = scene
    gt_c, gt_r = maps["gt_errors"]
    refined = tmp_path / "refined"
    shutil.copytree(maps["sfm"], refined)
    align_map(refined, train, source="ground truth", refine=True)
    ref_c, ref_r = _errors(refined, test, camera_mismatch_ok=True)
    assert ref_c > 2 * TARGET * gt_c, (ref_c, gt_c)            # the scene shows the gap (measured 8x)
    cam_c, cam_r = _errors(camera_map[0], test)
    assert cam_c <= TARGET * gt_c and cam_r <= TARGET * gt_r, ((cam_c, gt_c), (cam_r, gt_r))


def test_align_camera_records_the_calibration(maps, camera_map, scene, capsys):
    """``map.yaml`` says the camera is calibrated and where from; the map loads with it; a later ``--refine``
    keeps it fixed."""
    train, _ = scene
    m, stdout = camera_map
    true = train[0].camera
    meta = read_map_yaml(m)
    (cam,) = meta["cameras"]
    assert cam["intrinsics"] == "fixed" and cam["model"] == "PINHOLE"
    assert cam["params"] == pytest.approx(list(true.params))
    rec = cam["calibration"]
    assert rec["source"] == str(maps["intrinsics"].resolve()) and rec["format"] == "intrinsics.txt"
    assert rec["set_by"] == "map align --camera" and rec["set_at"]
    assert cam["estimated_before"]["model"] == "SIMPLE_RADIAL"
    assert meta["frame"]["kind"] == "aligned" and meta["frame"]["calibrated_cameras"] == [1]
    assert meta["frame"]["retriangulated"]["points_after"] == meta["counts"]["points"] > 0
    assert "fixed: calibrated" in stdout and str(maps["intrinsics"].resolve()) in stdout
    with MapBundle.load(m) as b:
        assert b.cameras[0].model == "PINHOLE" and b.cameras[0].params == pytest.approx(true.params)
    assert cli_main(["map", "align", str(m), "--to", _poses(train), "--frames", "train", "--refine"]) == 0
    capsys.readouterr()
    again = read_map_yaml(m)
    assert again["cameras"][0]["params"] == cam["params"] and again["cameras"][0]["calibration"] == rec
    assert again["frame"]["refined_to_known_poses"]["cameras"] == {}          # nothing estimated to refine


def test_align_camera_refuses_another_image_size(maps, scene, tmp_path, capsys):
    """A calibration for 800x600 images is not this map's camera: one line, exit 2, the map untouched."""
    train, _ = scene
    m = tmp_path / "map"
    shutil.copytree(maps["sfm"], m)
    before = _tree_hash(m)
    bad = tmp_path / "intrinsics_800.txt"
    bad.write_text("656.25 669.4 416.5 289.5 800 600\n")
    assert cli_main(["map", "align", str(m), "--to", _poses(train), "--frames", "train", "--refine",
                     "--camera", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "is for 800x600 images but the map's images are 640x480" in err and len(err.strip().splitlines()) == 1
    assert _tree_hash(m) == before
    assert cli_main(["map", "align", str(m), "--to", _poses(train), "--camera", str(maps["intrinsics"])]) == 2
    err = capsys.readouterr().err
    assert "--camera needs --refine" in err and len(err.strip().splitlines()) == 1
    assert _tree_hash(m) == before


def test_build_with_intrinsics_keeps_the_camera_fixed(maps, scene, tmp_path, capsys):
    """``map build folder:IMAGES --intrinsics FILE``: SfM with the calibration held fixed, recorded in
    ``map.yaml``; ``map align --refine`` keeps it (refines only what is estimated) and the queries are within
    1.5x of the GT-pose map. A calibration of another size is refused before anything is built."""
    from semcond_core.alignment import align_map

    train, test = scene
    folder = tmp_path / "images"
    folder.mkdir()
    for im in train.images:
        shutil.copyfile(im.image_path, folder / Path(im.name).name)
    out = tmp_path / "map"
    bad = tmp_path / "intrinsics_800.txt"
    bad.write_text("656.25 669.4 416.5 289.5 800 600\n")
    args = ["map", "build", f"folder:{folder}", "--out", str(out), "--method", "conditioned", "--no-reasoning",
            "--max-keypoints", str(SETTINGS["max_keypoints"]), "--pairs", "sequential=4"]
    assert cli_main(args + ["--intrinsics", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "is for 800x600 images but" in err and len(err.strip().splitlines()) == 1
    assert cli_main(args + ["--intrinsics", str(maps["intrinsics"])]) == 0
    stdout = capsys.readouterr().out
    assert f"fixed: calibrated, {maps['intrinsics'].resolve()}" in stdout
    meta = read_map_yaml(out)
    (cam,) = meta["cameras"]
    true = train[0].camera
    assert meta["build"]["mode"] == "sfm" and meta["counts"]["images"] == len(train)
    assert cam["intrinsics"] == "fixed" and cam["params"] == pytest.approx(list(true.params))
    assert cam["calibration"]["set_by"] == "map build --intrinsics"
    named = replace(train, images=tuple(replace(im, name=Path(im.name).name) for im in train.images))
    align_map(out, named, source="ground truth", refine=True)
    meta = read_map_yaml(out)
    assert meta["cameras"][0]["params"] == cam["params"] and meta["frame"]["refined_to_known_poses"]["cameras"] == {}
    gt_c, gt_r = maps["gt_errors"]
    c, r = _errors(out, test)
    assert c <= TARGET * gt_c and r <= TARGET * gt_r, ((c, gt_c), (r, gt_r))
