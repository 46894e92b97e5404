"""The CUDA path end to end (skipped without a CUDA device): extraction under fp16/bf16, matching on the
GPU equal to the definition, localization and the node's settings with device=cuda."""
from __future__ import annotations

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


@pytest.fixture(scope="module")
def frames(synthetic_small):
    train, test = synthetic_small
    return train, test


@pytest.mark.parametrize("precision", ["fp32", "fp16", "bf16"])
def test_conditioned_extraction_on_cuda_matches_cpu(frames, precision):
    from semcond_core.conditioned import ConditionedConfig, ConditionedExtractor

    img = frames[1].images[0].load_image()
    cpu = ConditionedExtractor(ConditionedConfig(reasoning=False, device="cpu")).extract(img)
    gpu = ConditionedExtractor(ConditionedConfig(reasoning=False, device="cuda", precision=precision)).extract(img)
    assert len(gpu) > 500 and gpu.desc_texture.dtype == np.float32
    assert np.isfinite(gpu.desc_texture).all() and np.isfinite(gpu.desc_semantic).all()
    # the same keypoints (within a pixel) for most detections, whatever the precision
    d = np.linalg.norm(cpu.keypoints[:, None] - gpu.keypoints[None], axis=2).min(1)
    assert np.mean(d < 1.0) > 0.8


def test_matching_on_cuda_equals_the_definition(frames):
    from semcond_core.conditioned import ConditionedConfig, ConditionedExtractor
    from semcond_core.matching import MatcherConfig, match_features, mnn_reference

    ext = ConditionedExtractor(ConditionedConfig(reasoning=False, device="cpu"))
    f0, f1 = (ext.extract(frames[0].images[i].load_image()) for i in (0, 1))
    ref = mnn_reference(f0.desc_texture, f1.desc_texture, f0.desc_semantic, f1.desc_semantic)
    got = match_features(f0, f1, MatcherConfig(device="cuda"))
    np.testing.assert_array_equal(got.idx0, ref.idx0)
    np.testing.assert_array_equal(got.idx1, ref.idx1)
    np.testing.assert_array_equal(got.scores, ref.scores)


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_localization_on_cuda(tmp_path_factory, synthetic_small, precision):
    from semcond_core.localization import Localizer, LocalizerConfig

    from test_mapping import small_map

    smap = small_map(tmp_path_factory, synthetic_small)
    loc = Localizer.from_map(smap.path, LocalizerConfig(device="cuda", precision=precision))
    try:
        assert loc.method.device.type == "cuda"
        ok = 0
        for im in smap.test[:4]:
            res = loc.localize(im.load_image(), im.camera)
            if res.success:
                ok += 1
                assert np.linalg.norm(res.pose.center - im.cam_from_world.center) < 0.05
        assert ok >= 3
    finally:
        loc.bundle.close()
