"""Compare two map bundles exactly: features.h5 contents, registered images, poses and 3D points."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _features(map_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    import h5py

    out = {}
    with h5py.File(map_dir / "features.h5", "r") as f:
        for g in f["images"].values():
            out[str(g.attrs["name"])] = {k: g[k][()] for k in ("keypoints", "scores", "desc_texture",
                                                                "desc_semantic", "global_descriptor")}
    return out


def _model(map_dir: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(map_dir / "sfm"))
    poses = {im.name: np.asarray(im.cam_from_world().matrix()) for _, im in rec.images.items() if im.has_pose}
    pts = np.array(sorted(tuple(p.xyz) for p in rec.points3D.values()))
    return {"poses": poses, "points": pts}


def assert_same_map(a: Path, b: Path) -> None:
    fa, fb = _features(a), _features(b)
    assert sorted(fa) == sorted(fb)
    for name in fa:
        for key in fa[name]:
            assert fa[name][key].dtype == fb[name][key].dtype
            assert np.array_equal(fa[name][key], fb[name][key]), f"{name}: {key} differs"
    ma, mb = _model(a), _model(b)
    assert sorted(ma["poses"]) == sorted(mb["poses"])
    for name in ma["poses"]:
        assert np.array_equal(ma["poses"][name], mb["poses"][name]), name
    assert ma["points"].shape == mb["points"].shape
    assert np.array_equal(ma["points"], mb["points"])
