"""The SfM build's registration check (issue #16, session 10): a map that places only part of its images warns,
records it in ``map.yaml`` and ``map build`` prints it; a map that places them all does not. The build is real
(conditioned method, pycolmap SfM) on ten frames of the generated ``synthetic:sfm`` loop plus two images of
noise that cannot register."""
from __future__ import annotations

import logging
import shutil

import cv2
import numpy as np
import pytest

from semcond_core.cli import main as cli_main
from semcond_core.mapbundle import read_map_yaml
from semcond_core.registration_check import (WARN_REGISTERED_BELOW, RegistrationCheck, describe_registration,
                                             sparse_map_warning)


def test_check_by_hand():
    ok, part = RegistrationCheck(23, 23), RegistrationCheck(5, 23)
    assert ok.fraction == 1.0 and not ok.partial and ok.to_dict()["agrees"]
    assert part.fraction == pytest.approx(5 / 23) and part.partial and not part.to_dict()["agrees"]
    assert not RegistrationCheck(9, 10, 0.9).partial and RegistrationCheck(8, 10, 0.9).partial   # the bound itself
    assert RegistrationCheck(0, 0).partial
    assert "THE MAP COVERS ONLY PART" in describe_registration(part.to_dict())
    assert "5/23 images placed (22 %)" in describe_registration(part.to_dict())
    assert "THE MAP" not in describe_registration(ok.to_dict())


@pytest.fixture(scope="module")
def folder(synthetic_cache, tmp_path_factory):
    from semcond_core.datasets.synthetic import load_synthetic

    loop = load_synthetic("sfm", "all", cache=synthetic_cache / "synthetic")
    root = tmp_path_factory.mktemp("partial") / "images"
    root.mkdir()
    for i, frame in enumerate(list(loop)[:10]):
        shutil.copy(frame.image_path, root / f"loop_{i:03d}{frame.image_path.suffix}")
    h, w = cv2.imread(str(frame.image_path)).shape[:2]
    rng = np.random.default_rng(0)
    for i in range(2):   # blurred noise: keypoints everywhere, nothing that matches the loop or each other
        noise = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (0, 0), 1.5)
        cv2.imwrite(str(root / f"zz_noise_{i}.png"), noise)
    return root


def test_partial_sfm_map_warns_records_and_prints(folder, tmp_path, capsys, caplog):
    out = tmp_path / "map"
    args = ["map", "build", f"folder:{folder}", "--method", "conditioned", "--no-reasoning", "--max-keypoints", "512",
            "--pairs", "sequential=3", "--out", str(out)]
    with caplog.at_level(logging.WARNING, logger="semcond_core.mapping"):
        assert cli_main(args) == 0
    meta = read_map_yaml(out)
    reg = meta["registration"]
    assert reg["images"] == 12 and reg["registered"] == meta["counts"]["images"] <= 10, reg
    assert reg["fraction"] < WARN_REGISTERED_BELOW and reg["agrees"] is False
    printed = capsys.readouterr().out
    assert f"registration: {reg['registered']}/12 images placed" in printed and "COVERS ONLY PART" in printed
    assert any("SfM registered only" in r.getMessage() for r in caplog.records)
    from semcond_core.alignment import describe_frame   # what the node's /diagnostics map_frame says
    assert f"PARTIAL: the SfM placed only {reg['registered']}/12" in describe_frame(meta)

    # the same images without the noise: every image placed, no warning, the record says so
    for p in folder.glob("zz_noise_*"):
        p.unlink()
    caplog.clear()
    out2 = tmp_path / "map2"
    with caplog.at_level(logging.WARNING, logger="semcond_core.mapping"):
        assert cli_main(args[:-1] + [str(out2)]) == 0
    reg2 = read_map_yaml(out2)["registration"]
    assert reg2 == {"registered": 10, "images": 10, "fraction": 1.0, "warn_below": WARN_REGISTERED_BELOW,
                    "agrees": True}
    printed = capsys.readouterr().out
    assert "COVERS ONLY PART" not in printed and "SPARSE MAP" not in printed
    assert "PARTIAL" not in describe_frame(read_map_yaml(out2))
    assert not any("SfM registered only" in r.getMessage() for r in caplog.records)


def test_sparse_map_warning_by_hand():
    line = sparse_map_warning(3, 6)          # the 7-Scenes stairs sample's map: 3 points, 6 images
    assert line.startswith("SPARSE MAP: 3 3D points for 6 images (0.5 an image, warning below 20)")
    assert sparse_map_warning(6450, 45) is None and sparse_map_warning(119, 6) is not None     # the bound: 20 × 6
    assert sparse_map_warning(120, 6) is None and sparse_map_warning(0, 0) is None


def test_a_sparse_map_warns_in_the_build_report_and_log(caplog, tmp_path):
    """A real build (known poses, the tests' 320×240 scene): its map has ~100–400 points an image, so it warns
    only when asked for more than it has; the report carries the line that ``map build`` prints."""
    import ros_utils

    from semcond_core.mapbundle import MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    settings = MethodSettings(name="conditioned", max_keypoints=256, reasoning=False)
    method = settings.build(device="cpu")
    train = ros_utils.scene("train")
    report = build_map(train, tmp_path / "ok", method, MapBuildConfig(settings=settings, progress=False))
    assert report.sparse is None and report.num_points >= 20 * report.num_registered
    demanding = report.num_points // report.num_registered + 1
    with caplog.at_level(logging.WARNING, logger="semcond_core.mapping"):
        sparse = build_map(train, tmp_path / "sparse", method,
                           MapBuildConfig(settings=settings, progress=False, warn_points_per_image=demanding))
    assert sparse.sparse is not None and sparse.sparse.startswith(f"SPARSE MAP: {sparse.num_points} 3D points for ")
    assert any("SPARSE MAP" in r.getMessage() for r in caplog.records)
