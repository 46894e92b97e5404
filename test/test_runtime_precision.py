"""Per-network precision of the CNN runtime (semcond_core.runtime, session 10): the semantic backbone in bf16
only on CPUs with native bf16 and within the tested tolerance of torch f32, the f32 override really f32, and
XFeat on OpenVINO f32 under ``auto`` whatever the method's precision (so bf16 mode keeps fp32's keypoints).
Real weights, real OpenVINO; skipped when openvino is not installed."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from semcond_core.errors import InputError
from semcond_core.runtime import (BF16_COSINE_MIN, NetworkPrecisions, accelerate, cpu_flags, native_bf16,
                                  network_precisions)

AMX = {"avx512f", "amx_tile", "amx_bf16"}
AVX512_BF16 = {"avx512f", "avx512_bf16"}
PLAIN = {"avx2", "avx512f", "fma"}


# ------------------------------------------------------------------------------------------ the rule

def test_native_bf16_from_cpu_flags(tmp_path):
    assert native_bf16(AMX) and native_bf16(AVX512_BF16) and not native_bf16(PLAIN) and not native_bf16(())
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f amx_bf16\n\nprocessor\t: 1\n")
    assert {"amx_bf16", "avx512f"} <= cpu_flags(info) and native_bf16(cpu_flags(info))
    assert cpu_flags(tmp_path / "absent") == frozenset()      # not Linux: no flags, so f32 as before


@pytest.mark.parametrize("runtime,precision,sem,flags,want", [
    ("auto", "fp32", "auto", AMX, NetworkPrecisions("fp32", "bf16")),          # the new default on AMX
    ("auto", "fp32", "auto", AVX512_BF16, NetworkPrecisions("fp32", "bf16")),
    ("auto", "fp32", "auto", PLAIN, NetworkPrecisions("fp32", "fp32")),        # no native bf16: f32 as before
    ("auto", "fp32", "fp32", AMX, NetworkPrecisions("fp32", "fp32")),          # the override
    ("auto", "bf16", "auto", AMX, NetworkPrecisions("fp32", "bf16")),          # bf16 mode: XFeat stays f32
    ("auto", "bf16", "auto", PLAIN, NetworkPrecisions("fp32", "bf16")),        # as before on other CPUs
    ("auto", "bf16", "fp32", AMX, NetworkPrecisions("fp32", "fp32")),
    ("openvino", "bf16", "auto", AMX, NetworkPrecisions("bf16", "bf16")),      # everything in bf16
    ("openvino", "fp32", "bf16", PLAIN, NetworkPrecisions("fp32", "bf16")),    # forced bf16
    ("auto", "fp16", "auto", PLAIN, NetworkPrecisions("fp32", "bf16")),
])
def test_network_precisions(runtime, precision, sem, flags, want):
    assert network_precisions(runtime, precision, sem, flags) == want


def test_bad_semantic_precision_is_a_clear_error():
    with pytest.raises(InputError, match="semantic_precision must be one of auto, fp32, bf16"):
        network_precisions("auto", "fp32", "int8", AMX)


# ------------------------------------------------------------------------------------------ real networks

ov = pytest.importorskip("openvino")

from semcond_core.imageio import to_tensor_rgb  # noqa: E402
from semcond_core.methods import build_method  # noqa: E402
from semcond_core.semantic.openvino_runtime import TOLERANCE  # noqa: E402


@pytest.fixture(scope="module")
def frame(synthetic_small):
    return synthetic_small[1].images[0].load_image()


@pytest.fixture()
def ov_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SEMCOND_CACHE", str(tmp_path))
    return tmp_path


def _method(precision: str = "fp32"):
    return build_method("conditioned", max_keypoints=512, reasoning=False, device="cpu", precision=precision)


def test_semantic_bf16_close_to_torch_f32_and_override_is_f32(frame, ov_cache):
    """The node's backbone (weight-free options: scale 0.8, reflection padding) on a 640×480 frame: torch f32
    vs OpenVINO under ``auto`` (bf16 here when the CPU has it) and under the ``fp32`` override."""
    torch.set_num_threads(2)
    x = to_tensor_rgb(frame, torch.device("cpu"))
    ref, auto, f32 = _method(), _method(), _method()
    assert accelerate(auto, "auto") == "openvino" and accelerate(f32, "auto", "fp32") == "openvino"
    want = ref.extractor.backbone(x)
    got_auto, got_f32 = auto.extractor.backbone(x), f32.extractor.backbone(x)
    assert f32.extractor.backbone._runtime.hint == "f32"
    assert float((got_f32 - want).abs().max()) < TOLERANCE                     # f32 really is f32
    cos = torch.nn.functional.cosine_similarity(got_auto, want, dim=1)
    assert float(cos.min()) >= BF16_COSINE_MIN and float(cos.median()) > 0.998  # measured 0.990 / 0.9992
    if native_bf16():
        assert auto.extractor.backbone._runtime.hint == "bf16"
        assert float((got_auto - want).abs().max()) > 10 * TOLERANCE           # bf16 did run (not f32)
    else:
        assert auto.extractor.backbone._runtime.hint == "f32"
        assert float((got_auto - want).abs().max()) < TOLERANCE


def test_bf16_semantic_keeps_keypoints_and_texture(frame, ov_cache):
    """Only the semantic descriptors change: keypoints, scores and texture descriptors equal the f32
    override's bit for bit, the semantic descriptors stay within the tolerance at every keypoint."""
    torch.set_num_threads(2)
    a, b = _method(), _method()
    accelerate(a, "auto", "fp32")
    accelerate(b, "auto", "bf16")
    fa, fb = a.extract(frame), b.extract(frame)
    assert len(fa.keypoints) == 512
    np.testing.assert_array_equal(fa.keypoints, fb.keypoints)
    np.testing.assert_array_equal(fa.desc_texture, fb.desc_texture)
    cos = np.sum(fa.desc_semantic * fb.desc_semantic, 1)                        # both L2-normalised
    assert cos.min() >= BF16_COSINE_MIN and np.median(cos) > 0.998
    assert not np.array_equal(fa.desc_semantic, fb.desc_semantic) or not native_bf16()


def test_bf16_mode_runs_xfeat_on_openvino_f32(frame, ov_cache):
    """precision=bf16 under ``auto``: XFeat on OpenVINO f32 (not torch autocast, not OpenVINO bf16), so its
    features equal fp32 mode's; ``runtime=openvino`` still runs it in bf16."""
    torch.set_num_threads(2)
    f32, b16, allb = _method(), _method("bf16"), _method("bf16")
    accelerate(f32, "auto")
    accelerate(b16, "auto")
    assert accelerate(allb, "openvino") == "openvino"
    assert b16.extractor.extractor._runtime.hint == "f32" and allb.extractor.extractor._runtime.hint == "bf16"
    fa, fb = f32.extract(frame), b16.extract(frame)
    np.testing.assert_array_equal(fa.keypoints, fb.keypoints)
    np.testing.assert_array_equal(fa.desc_texture, fb.desc_texture)
    np.testing.assert_allclose(fa.desc_semantic, fb.desc_semantic, atol=1e-5)   # same semantic precision too


def test_localizer_config_and_cli_pass_the_override(ov_cache, tmp_path_factory, synthetic_small, capsys):
    from semcond_core.cli import main
    from semcond_core.localization import Localizer, LocalizerConfig

    from test_mapping import small_map

    smap = small_map(tmp_path_factory, synthetic_small)
    loc = Localizer.from_map(smap.path, LocalizerConfig(device="cpu", semantic_precision="fp32"))
    try:
        assert loc.runtime == "openvino" and loc.method.extractor.backbone._runtime.hint == "f32"
    finally:
        loc.bundle.close()
    with pytest.raises(InputError, match="semantic_precision"):
        Localizer.from_map(smap.path, LocalizerConfig(device="cpu", semantic_precision="half"))
    with pytest.raises(SystemExit) as err:
        main(["localize", str(smap.path), "synthetic:small", "--results", "r.txt", "--semantic-precision", "half"])
    assert err.value.code == 2 and "invalid choice: 'half'" in capsys.readouterr().err
