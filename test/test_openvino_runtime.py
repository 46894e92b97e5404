"""OpenVINO runtime for the CNNs (semcond_core.semantic.openvino_runtime, semcond_core.runtime): outputs
equal torch within the tested tolerance on real weights and real images, torch is the fallback, the IR is
cached. Skipped when openvino is not installed."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from semcond_core.errors import InputError

ov = pytest.importorskip("openvino")

from semcond_core.extract import build_extractor  # noqa: E402
from semcond_core.imageio import to_tensor_rgb  # noqa: E402
from semcond_core.semantic import build_backbone  # noqa: E402
from semcond_core.semantic.openvino_runtime import TOLERANCE, cache_dir, enable  # noqa: E402


@pytest.fixture(scope="module")
def image(synthetic_small):
    return to_tensor_rgb(synthetic_small[1].images[0].load_image(), torch.device("cpu"))


@pytest.fixture()
def ov_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SEMCOND_CACHE", str(tmp_path))
    return tmp_path


def test_backbone_equals_torch_and_caches_the_ir(image, ov_cache):
    torch.set_num_threads(2)
    ref = build_backbone("efficientnet_lite0", long_edge=384)
    acc = build_backbone("efficientnet_lite0", long_edge=384)
    assert enable(acc, "fp32")
    want, got = ref(image), acc(image)
    assert got.shape == want.shape and got.dtype == torch.float32
    assert float((got - want).abs().max()) < TOLERANCE
    assert len(list((ov_cache / "openvino").glob("effnet-*.xml"))) == 1 == len(list(cache_dir().glob("*.bin")))
    # a second image of the same size reuses the compiled model; the result still equals torch
    flipped = image.flip(-1).contiguous()
    assert float((acc(flipped) - ref(flipped)).abs().max()) < TOLERANCE
    assert len(acc._runtime._compiled) == 1


def test_xfeat_network_and_keypoints_equal_torch(image, ov_cache):
    torch.set_num_threads(2)
    ref = build_extractor("xfeat", top_k=1024, detection_threshold=0.0)
    acc = build_extractor("xfeat", top_k=1024, detection_threshold=0.0)
    assert enable(acc, "fp32")
    with torch.no_grad():
        outs_ref, outs_acc = ref.net(image), acc._network(image)
    for a, b in zip(outs_acc, outs_ref):
        assert float((a - b).abs().max()) <= TOLERANCE * max(1.0, float(b.abs().max()))
    ka, kb = acc(image)[0], ref(image)[0]
    assert len(ka.keypoints) == len(kb.keypoints) == 1024
    d = torch.cdist(ka.keypoints, kb.keypoints).min(1).values
    assert float((d < 1e-3).float().mean()) > 0.995        # the same detections (order may differ on ties)


def test_failing_runtime_falls_back_to_torch(image):
    ref = build_backbone("efficientnet_lite0", long_edge=384)
    acc = build_backbone("efficientnet_lite0", long_edge=384)

    def broken(x):
        raise RuntimeError("device lost")

    acc.set_runtime(broken)
    assert torch.equal(acc(image), ref(image)) and acc._runtime is None


def test_accelerate_method_and_bad_runtime(ov_cache):
    from semcond_core.methods import build_method
    from semcond_core.runtime import accelerate

    m = build_method("conditioned", max_keypoints=256, reasoning=False, device="cpu")
    assert accelerate(m, "torch") == "torch" and m.extractor.backbone._runtime is None
    assert accelerate(m, "auto") == "openvino"                 # auto, fp32: both CNNs (each pays >= 1.5x)
    assert m.extractor.backbone._runtime is not None and m.extractor.extractor._runtime is not None
    b = build_method("conditioned", max_keypoints=256, reasoning=False, device="cpu", precision="bf16")
    assert accelerate(b, "auto") == "openvino"                 # auto, bf16: XFeat on OpenVINO f32 (session 10)
    assert b.extractor.backbone._runtime is not None and b.extractor.extractor._runtime.hint == "f32"
    assert accelerate(b, "openvino") == "openvino" and b.extractor.extractor._runtime is not None
    with pytest.raises(InputError, match="runtime"):
        accelerate(m, "tensorrt")
    lg = build_method("xfeat-mnn", max_keypoints=256, device="cpu")
    assert accelerate(lg, "auto") == "openvino" and lg.global_describer.backbone._runtime is not None
    img = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    assert len(m.extract(img)) > 0


def test_absent_openvino_means_torch(monkeypatch, ov_cache):
    """Without the openvino package (import fails) every runtime request runs torch, and features come out."""
    import sys

    from semcond_core.methods import build_method
    from semcond_core.runtime import accelerate

    monkeypatch.setitem(sys.modules, "openvino", None)         # ``import openvino`` raises ImportError
    m = build_method("conditioned", max_keypoints=128, reasoning=False, device="cpu")
    assert accelerate(m, "auto") == "torch" and accelerate(m, "openvino") == "torch"
    assert m.extractor.backbone._runtime is None and m.extractor.extractor._runtime is None
    img = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    assert len(m.extract(img)) > 0


def test_bf16_runtime_close_to_torch(image, ov_cache):
    """OpenVINO bf16 inference precision (``precision="bf16"``): not bit-equal, but the same detections for
    the most part and the same descriptors where they agree; the backbone's normalised map close to f32."""
    torch.set_num_threads(2)
    ref = build_extractor("xfeat", top_k=1024, detection_threshold=0.0)
    acc = build_extractor("xfeat", top_k=1024, detection_threshold=0.0)
    assert enable(acc, "bf16")
    ka, kb = acc(image)[0], ref(image)[0]
    d, nn = torch.cdist(ka.keypoints, kb.keypoints).min(1)
    same = d < 1e-3
    assert float(same.float().mean()) > 0.8                    # measured 0.91 on this image
    cos = (ka.descriptors[same] * kb.descriptors[nn[same]]).sum(-1)
    assert float(cos.median()) > 0.99
    bref = build_backbone("efficientnet_lite0", long_edge=384)
    bacc = build_backbone("efficientnet_lite0", long_edge=384)
    assert enable(bacc, "bf16")
    a, b = bacc(image), bref(image)
    assert float(torch.nn.functional.cosine_similarity(a, b, dim=1).median()) > 0.99


def test_knob_benchmark_compiles_every_setting_with_equal_outputs(ov_cache):
    """bench_openvino_knobs on a real compiled network (XFeat's, small input): every knob compiles from the
    cached IR, gives the default's outputs bit for bit here, and is timed against it."""
    from benchmarks import bench_openvino_knobs as bk
    from semcond_core.semantic.openvino_runtime import OpenVinoModule

    xfeat = build_extractor("xfeat")
    rt = OpenVinoModule(xfeat.net, "xfeat", xfeat.identity(), "fp32", threads=1)
    rt(torch.rand(1, 3, 64, 96))
    assert rt.shapes == [(1, 3, 64, 96)] and rt.ir_path((1, 3, 64, 96)).is_file()
    row = bk.measure(rt, (1, 3, 64, 96), repeats=1)
    assert set(row["median_ms"]) == set(bk.KNOBS) and all(v > 0 for v in row["median_ms"].values())
    assert all(row["outputs_equal_default"].values())
    assert row["effective_properties"]["one_thread"]["INFERENCE_NUM_THREADS"] == "1"
    assert set(row["faster"]) <= set(bk.KNOBS) - {"default"}


def test_layout_benchmark_runs_both_networks_at_once_with_equal_outputs(ov_cache):
    """bench_openvino_knobs.measure_layout on the two real networks (small inputs): the one-thread models run
    concurrently (pinned and unpinned) give the sequential two-thread models' outputs bit for bit."""
    from benchmarks import bench_openvino_knobs as bk
    from semcond_core.semantic.openvino_runtime import OpenVinoModule, _Prefix

    xfeat, effnet = build_extractor("xfeat"), build_backbone("efficientnet_lite0")
    rts = {"xfeat": OpenVinoModule(xfeat.net, "xfeat", xfeat.identity(), "fp32", threads=2),
           "effnet": OpenVinoModule(_Prefix(effnet), "effnet", effnet.identity(), "bf16", threads=2)}
    rts["xfeat"](torch.rand(1, 3, 64, 96))
    rts["effnet"](torch.rand(1, 3, 64, 64))
    row = bk.measure_layout(rts, repeats=1)
    assert row["outputs_equal"] and row["precisions"] == {"xfeat": "f32", "effnet": "bf16"}
    assert set(row["median_ms"]) == {"sequential", "concurrent_1_thread", "concurrent_1_thread_unpinned"}
    assert row["speedup_vs_sequential"]["sequential"] == 1.0


def test_conversion_shows_no_tracer_warnings(image, ov_cache):
    """Tracing fixes the Python-computed sizes for the one input shape a model is converted for: its
    TracerWarnings were printed on every new image size (`semcond localize`, the node's log) and alarmed users."""
    import warnings

    torch.set_num_threads(2)
    backbone = build_backbone("efficientnet_lite0", long_edge=320)
    extractor = build_extractor("xfeat", top_k=256, detection_threshold=0.0)
    assert enable(backbone, "fp32") and enable(extractor, "fp32")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        backbone(image)
        extractor(image)
    assert list((ov_cache / "openvino").glob("*.xml")), "nothing was converted"
    tracer = [str(w.message) for w in caught if issubclass(w.category, torch.jit.TracerWarning)]
    assert not tracer, tracer[:3]
