"""Calibration files (``map build --intrinsics``, ``map align --camera``: ``calibration_file.py``) and the check
of a CameraInfo against a map camera estimated by SfM (``camera_agreement.py``). No map is built here."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from semcond_core.calibration_file import (FORMAT_CAMERA_INFO, FORMAT_COLMAP, FORMAT_INTRINSICS,
                                           read_calibration_file, with_calibration)
from semcond_core.camera_agreement import estimated_camera_mismatch, pixel_difference
from semcond_core.errors import DatasetError
from semcond_core.types import Camera

TRUE = Camera("PINHOLE", 1024, 683, (919.826667, 921.836562, 506.563333, 335.43395))   # Strecha fountain-P11
CAMERA_INFO_YAML = """image_width: 1024
image_height: 683
camera_name: fountain
camera_matrix:
  rows: 3
  cols: 3
  data: [919.826667, 0, 506.563333, 0, 921.836562, 335.43395, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [{k1}, 0, 0, 0, {k3}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def test_the_three_formats_give_the_same_camera(tmp_path):
    (tmp_path / "intrinsics.txt").write_text("919.826667 921.836562 506.563333 335.43395 1024 683\n")
    # COLMAP's principal point is +0.5 from OpenCV's
    (tmp_path / "cameras.txt").write_text("# Camera list\n1 PINHOLE 1024 683 919.826667 921.836562 507.063333 "
                                          "335.93395\n")
    (tmp_path / "ost.yaml").write_text(CAMERA_INFO_YAML.format(k1=0, k3=0))
    for name, fmt in (("intrinsics.txt", FORMAT_INTRINSICS), ("cameras.txt", FORMAT_COLMAP),
                      ("ost.yaml", FORMAT_CAMERA_INFO)):
        cal = read_calibration_file(tmp_path / name)
        assert cal.format == fmt and cal.camera.model == "PINHOLE" and cal.size == (1024, 683)
        assert cal.camera.params == pytest.approx(TRUE.params, abs=1e-9), name
        assert cal.record("x")["source"] == str((tmp_path / name).resolve())
    (tmp_path / "d.yaml").write_text(CAMERA_INFO_YAML.format(k1=-0.05, k3=0))
    cam = read_calibration_file(tmp_path / "d.yaml").camera
    assert cam.model == "OPENCV" and cam.params[4] == -0.05


@pytest.mark.parametrize("text, message", [
    ("919.8 921.8 506.5 335.4 1024\n", "expected 6 values"),
    ("1 PINHOLE 1024 683 919.8 921.8 507.0\n", "takes a positive size and 4 finite params"),
    ("1 PINHOLE 1024 683 919.8 921.8 507.0 335.9\n2 PINHOLE 1024 683 900 900 507.0 335.9\n", "2 different cameras"),
    (CAMERA_INFO_YAML.format(k1=0.01, k3=0.002), "k3 = 0.002 is not supported"),
    ("image_width: 1024\nimage_height: 683\n", "not a CameraInfo calibration"),
    ("0 921.8 506.5 335.4 1024 683\n", "must be positive"),
    # a COLMAP camera of a model semcond has no use for was read as intrinsics.txt: "expected numbers, got ..."
    ("1 OPENCV_FISHEYE 640 480 700 700 320 240 0.1 0 0 0\n", "camera model OPENCV_FISHEYE is not supported; use one"),
    ("# Camera list\n2 FULL_OPENCV 640 480 700 700 320 240 0 0 0 0 0 0 0 0\n", "camera model FULL_OPENCV is not"),
])
def test_malformed_calibrations_are_one_line_errors(tmp_path, text, message):
    p = tmp_path / "calib.txt"
    p.write_text(text)
    with pytest.raises(DatasetError, match=message) as err:
        read_calibration_file(p)
    assert "\n" not in str(err.value)
    with pytest.raises(DatasetError, match="does not exist"):
        read_calibration_file(tmp_path / "missing.txt")


def test_with_calibration_sets_every_camera_and_refuses_another_size(synthetic_small, tmp_path):
    train, _ = synthetic_small
    (tmp_path / "i.txt").write_text("530 531 320 240 640 480\n")
    cal = read_calibration_file(tmp_path / "i.txt")
    ds = with_calibration(train, cal)
    assert all(im.camera == cal.camera and im.camera_prior is None for im in ds.images)
    assert [im.name for im in ds.images] == [im.name for im in train.images]
    (tmp_path / "j.txt").write_text("530 531 320 240 800 600\n")
    with pytest.raises(DatasetError, match="is for 800x600 images but"):
        with_calibration(train, read_calibration_file(tmp_path / "j.txt"))


def _meta(camera: Camera, intrinsics: str) -> dict:
    return {"cameras": [{"id": 1, **camera.to_dict(), "intrinsics": intrinsics}]}


def test_camera_info_against_an_estimated_map_camera():
    """The fountain map's SfM estimate (square pixels, centred) against the true calibration: a warning that names
    `map align --camera`; nothing for a calibrated map camera or a CameraInfo within a pixel of the estimate."""
    estimate = Camera("SIMPLE_RADIAL", 1024, 683, (921.0, 511.5, 341.0, 0.0108))
    assert pixel_difference(estimate, TRUE) > 5
    line = estimated_camera_mismatch(_meta(estimate, "estimated"), estimate, TRUE)
    assert line is not None and "--refine --camera FILE" in line and "estimated by SfM" in line
    assert estimated_camera_mismatch(_meta(estimate, "fixed"), estimate, TRUE) is None
    close = Camera("SIMPLE_RADIAL", 1024, 683, (921.2, 511.6, 341.1, 0.0108))
    assert pixel_difference(estimate, close) < 1.0
    assert estimated_camera_mismatch(_meta(estimate, "estimated"), estimate, close) is None
    # a CameraInfo of the camera at half the resolution is compared at its own size
    assert estimated_camera_mismatch(_meta(estimate, "estimated"), estimate, TRUE.scaled(0.5)) is not None
    assert estimated_camera_mismatch(_meta(estimate, "estimated"), estimate, estimate.scaled(0.5)) is None
    # a map camera that map.yaml does not list (another map): not checked
    assert estimated_camera_mismatch(_meta(replace(estimate, params=(900.0, 511.5, 341.0, 0.0)), "estimated"),
                                     estimate, TRUE) is None
