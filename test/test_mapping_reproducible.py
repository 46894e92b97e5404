"""Map building is reproducible and its SfM options are the build's (issue #16, session 10).

* Two-view verification is seeded (``MapBuildConfig.ransac_seed``): COLMAP's default seed (−1) draws a new one per
  call, so the verified pairs — and every map built from them — changed from run to run (on ngp-kangaroo 38 of 40
  pairs got another inlier count on a second run). Real pycolmap on generated wide-baseline pairs with ~17 %
  inliers, where RANSAC is far from converged and an unseeded run often differs.
* ``MapBuildConfig.sfm_options`` reach COLMAP's ``IncrementalPipelineOptions``; an unknown name is an error.
* The matcher's numba kernels reference each other as module globals, not closure cells: a cell holding a
  dispatcher is pickled with a per-process uuid into numba's cache key, so every new process (each map build,
  each node start) missed the disk cache and compiled the kernels again.
* ``inlier_coverage`` (``semcond_core/pair_evidence.py``): spread inliers cover more cells than a clustered patch.
"""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.camera_priors import default_camera
from semcond_core.errors import InputError
from semcond_core.mapping import MapBuildConfig, sfm_pipeline_options, verify_pair
from semcond_core.pair_evidence import inlier_coverage
from semcond_core.types import Matches
from test_pair_chance import _wide_pair as _hard_pair  # (n_true correct among n_false unrelated, 35 deg)

W, H = 640, 480


def _inliers(config: MapBuildConfig, kp0, kp1, idx):
    cam = default_camera(W, H)
    m = Matches(idx.astype(np.int64), idx.astype(np.int64), np.ones(len(idx), np.float32))
    geom = verify_pair(m, kp0, kp1, cam, cam, None, None, False, config, focal_priors=(False, False),
                       camera_ids=(1, 1), min_inlier_ratio=0.1)
    return None if geom is None else np.asarray(geom.inlier_matches).tolist()


def test_verification_is_seeded_and_repeats_exactly():
    """12 hard pairs (80 true among 480 matches: RANSAC far from converged), each verified twice: identical
    inliers (or both rejected). With COLMAP's per-call seed (``ransac_seed=-1``) about a quarter of such pairs
    come out differently on a second run, so a build that does not seed fails this test with probability
    ~1 - 0.75^12 = 97 %."""
    config = MapBuildConfig()
    verified = 0
    for seed in range(12):
        kp0, kp1, idx = _hard_pair(80, 400, seed)
        first = _inliers(config, kp0, kp1, idx)
        assert _inliers(config, kp0, kp1, idx) == first, f"pair {seed} verified differently on a second run"
        verified += first is not None
    assert verified >= 6                                            # most of these real pairs verify


def test_sfm_options_reach_colmap():
    opts = sfm_pipeline_options(MapBuildConfig(sfm_options=(("mapper.init_min_num_inliers", 57),
                                                            ("min_model_size", 7))), estimate=True)
    assert opts.mapper.init_min_num_inliers == 57 and opts.min_model_size == 7
    base = sfm_pipeline_options(MapBuildConfig(), estimate=True)
    assert base.mapper.abs_pose_min_num_inliers == MapBuildConfig().sfm_abs_pose_min_num_inliers
    assert base.ba_refine_focal_length and not sfm_pipeline_options(MapBuildConfig(), estimate=False).ba_refine_focal_length
    with pytest.raises(InputError, match="unknown COLMAP mapper option"):
        sfm_pipeline_options(MapBuildConfig(sfm_options=(("mapper.no_such_option", 1),)), estimate=True)


def test_match_kernels_have_no_closure_cells():
    from semcond_core import match_kernels

    if not match_kernels.available():
        pytest.skip("numba is not installed")
    import types

    for name, kernel in match_kernels.kernels().items():
        cells = kernel.py_func.__closure__ or ()
        # a module pickles by name (a stable cache key); a dispatcher or function in a cell does not
        assert all(isinstance(c.cell_contents, types.ModuleType) for c in cells), \
            f"kernel {name} references closure cells {[c.cell_contents for c in cells]} (numba cache misses)"


def test_inlier_coverage():
    rng = np.random.default_rng(0)
    spread = np.c_[rng.uniform(0, W, 400), rng.uniform(0, H, 400)]
    patch = np.c_[rng.uniform(100, 170, 400), rng.uniform(100, 150, 400)]
    assert inlier_coverage(spread, W, H) > 0.9
    assert inlier_coverage(patch, W, H) <= 4 / 64
    assert inlier_coverage(np.zeros((0, 2)), W, H) == 0.0
    assert inlier_coverage(np.array([[W + 5.0, -3.0]]), W, H) == 1 / 64      # clipped into the border cell
