"""Fitting a map to known poses (issue #16, ``map align --refine``): a camera refitted as another model
(``--refine-model``) and the points re-triangulated from the matches verified under the known
poses (``known_pose_triangulation.py``). Real SIFT features, real pycolmap, the generated ``synthetic:small``
scene (true camera: PINHOLE f = 525 px, principal point at the centre, no distortion)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from semcond_core.alignment import align_map, matching_poses
from semcond_core.colmap_glue import camera_from_pycolmap, camera_to_pycolmap
from semcond_core.known_pose_triangulation import retriangulate_known_poses
from semcond_core.mapbundle import MapBundle, MethodSettings, read_map_yaml
from semcond_core.mapping import MapBuildConfig, build_map
from semcond_core.pose_refinement import PoseRefinementConfig, convert_camera, refine_to_known_poses
from semcond_core.types import Camera


@pytest.fixture(scope="module")
def known_pose_map(tmp_path_factory, synthetic_small):
    """A map triangulated with the synthetic ground-truth poses and camera."""
    train, _ = synthetic_small
    ds = train.select("every=2")
    settings = MethodSettings(name="sift", max_keypoints=1024)
    out = tmp_path_factory.mktemp("known_pose_map") / "map"
    build_map(ds, out, settings.build(device="cpu"), MapBuildConfig(settings=settings, pairs="all", progress=False))
    return out, ds


def test_convert_camera_keeps_focal_principal_point_and_first_coefficient():
    cam = Camera("SIMPLE_RADIAL", 640, 480, (500.0, 321.0, 239.0, 0.01))
    assert convert_camera(cam, "SIMPLE_PINHOLE").params == (500.0, 321.0, 239.0)
    assert convert_camera(cam, "PINHOLE").params == (500.0, 500.0, 321.0, 239.0)
    assert convert_camera(cam, "OPENCV").params == (500.0, 500.0, 321.0, 239.0, 0.01, 0.0, 0.0, 0.0)
    assert convert_camera(cam, "RADIAL").params == (500.0, 321.0, 239.0, 0.01, 0.0)
    radial = Camera("RADIAL", 640, 480, (500.0, 321.0, 239.0, 0.01, -0.02))
    assert convert_camera(radial, "SIMPLE_RADIAL").params == (500.0, 321.0, 239.0, 0.01)
    assert convert_camera(Camera("SIMPLE_PINHOLE", 640, 480, (500.0, 321.0, 239.0)), "SIMPLE_RADIAL").params == \
        (500.0, 321.0, 239.0, 0.0)


def _perturbed(rec, cid: int, true: Camera) -> None:
    """The camera as an SfM estimate might be: SIMPLE_RADIAL, focal length 2 % off, a spurious k."""
    f, cx, cy = true.K[0, 0], true.K[0, 2], true.K[1, 2]
    rec.cameras[cid] = camera_to_pycolmap(Camera("SIMPLE_RADIAL", true.width, true.height,
                                                 (1.02 * f, cx, cy, 0.01)), cid)


def test_refit_as_pinhole_with_the_principal_point_kept(known_pose_map):
    """Refitted as SIMPLE_PINHOLE (principal point fixed) to the exact poses, the wrong estimate comes back to
    the true camera; refitted as it is (SIMPLE_RADIAL) the spurious coefficient shrinks."""
    import pycolmap

    out, ds = known_pose_map
    true = ds[0].camera
    for model, tol in (("SIMPLE_PINHOLE", 2e-3), (None, 5e-3)):
        rec = pycolmap.Reconstruction(str(out / "sfm"))
        names, _, dst = matching_poses(rec, ds)
        (cid,) = list(rec.cameras.keys())
        _perturbed(rec, cid, true)
        res = refine_to_known_poses(rec, dict(zip(names, dst)), [cid], PoseRefinementConfig(
            refine_principal_point=False, camera_model=model))
        after = res.cameras_after[cid]
        assert after.model == (model or "SIMPLE_RADIAL") and res.cameras_before[cid].model == "SIMPLE_RADIAL"
        assert after.K[0, 0] == pytest.approx(true.K[0, 0], rel=tol), (model, after.params)
        assert np.allclose(after.K[:2, 2], true.K[:2, 2], atol=1e-9)          # principal point kept
        if model is None:
            assert abs(after.params[3]) < 0.5 * 0.01, after.params      # the spurious k shrinks
        assert res.num_fixed == len(ds) and res.num_free == 0


def test_retriangulation_with_known_poses_remakes_the_points(known_pose_map, tmp_path):
    """``map align --refine`` with ``retriangulate``: the points are made again from the database's matches
    verified under the known poses, ``features.h5`` point ids follow them, and the map loads and validates."""
    out, ds = known_pose_map
    m = tmp_path / "map"
    shutil.copytree(out, m)
    counts = read_map_yaml(m)["counts"]
    before = counts["points"]
    align_map(m, ds, source="ground truth", refine=True, retriangulate=True)
    meta = read_map_yaml(m)
    rt = meta["frame"]["retriangulated"]
    # the build's own rule with the same poses and cameras: the same pairs verify, with the same matches
    assert (rt["pairs_verified"], rt["inlier_matches"]) == (counts["verified_pairs"], counts["verified_matches"])
    assert rt["pairs_matched"] == counts["pairs"] and rt["points_before"] == before
    assert abs(rt["points_after"] - before) <= 0.1 * before, rt       # the same pairs, the same cameras
    assert meta["counts"]["points"] == rt["points_after"]
    with MapBundle.load(m) as b:
        n_obs = 0
        for i in range(len(b)):
            ids = b.point3D_ids(i)
            xyz = b.points_xyz(ids[ids >= 0])
            assert np.isfinite(xyz).all()                               # every stored id is a point of the model
            n_obs += int((ids >= 0).sum())
        assert len(b._point_ids) == rt["points_after"]
        assert n_obs == sum(len(p.track.elements) for p in b.reconstruction.points3D.values())


def test_retriangulation_refuses_poses_that_do_not_fit(known_pose_map, tmp_path):
    """Poses that do not belong to the images: no matched pair verifies, a clear error."""
    import pycolmap

    from semcond_core.errors import MapError

    out, ds = known_pose_map
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    rng = np.random.default_rng(0)
    for _, im in rec.images.items():
        rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.eye(3)), rng.normal(size=3) * 5)
    with pytest.raises(MapError, match="verifies under the known poses"):
        retriangulate_known_poses(rec, out / "database.db", tmp_path / "w")
    assert camera_from_pycolmap(rec.cameras[1]).model == "PINHOLE"


def test_map_align_refits_an_estimated_camera_as_pinhole(known_pose_map, tmp_path):
    """``map align --refine --refine-model PINHOLE`` on a map whose camera is an estimate (SIMPLE_RADIAL, 2 %
    off): the map stores the PINHOLE camera refitted to the known poses (fx, fy within 0.3 % of 525 px), and
    loads with it."""
    import pycolmap

    from semcond_core.mapbundle import MAP_YAML, file_records, write_map_yaml

    out, ds = known_pose_map
    m = tmp_path / "map"
    shutil.copytree(out, m)
    rec = pycolmap.Reconstruction(str(m / "sfm"))
    (cid,) = list(rec.cameras.keys())
    _perturbed(rec, cid, ds[0].camera)
    rec.write(str(m / "sfm"))
    meta = read_map_yaml(m)
    est = camera_from_pycolmap(rec.cameras[cid])
    meta["cameras"][0].update(model=est.model, params=list(est.params), intrinsics="estimated")
    meta["files"] = file_records(m)
    write_map_yaml(m / MAP_YAML, meta)
    align_map(m, ds, source="ground truth", refine=True,
              refinement_config=PoseRefinementConfig(camera_model="PINHOLE"))
    cam = read_map_yaml(m)["cameras"][0]
    assert cam["model"] == "PINHOLE"
    assert cam["params"][0] == pytest.approx(525.0, rel=3e-3) and cam["params"][1] == pytest.approx(525.0, rel=3e-3)
    with MapBundle.load(m) as b:
        assert b.cameras[0].model == "PINHOLE" and b.cameras[0].params == pytest.approx(cam["params"])


def test_cli_refine_model_needs_refine(known_pose_map, capsys):
    from semcond_core.cli import main as cli_main

    out, _ = known_pose_map
    assert cli_main(["map", "align", str(out), "--to", "synthetic:small", "--refine-model", "PINHOLE"]) == 2
    err = capsys.readouterr().err
    assert "--refine-model needs --refine" in err and len(err.strip().splitlines()) == 1
