"""DINOv2 ViT-S/14: official parameter names, reference output, strict loading, resize rule."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from semcond_core.errors import CheckpointError, InputError
from semcond_core.semantic import build_backbone
from semcond_core.semantic import dinov2 as dv
from semcond_core.semantic.dinov2 import DinoVisionTransformer

torch.set_num_threads(2)


def fixtures_dir() -> Path:
    if "SEMCOND_SHARED_FIXTURES" in os.environ:
        return Path(os.environ["SEMCOND_SHARED_FIXTURES"])
    return Path(__file__).resolve().parents[2] / "shared" / "fixtures"


def read_keys() -> list[tuple[str, tuple[int, ...]]]:
    path = fixtures_dir() / "dinov2_vits14_state_dict_keys.txt"
    if not path.is_file():
        pytest.skip(f"DINOv2 fixtures not available: {path}")
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, shape = line.split("\t")
            rows.append((name, tuple(int(s) for s in shape.strip("()").split(",") if s.strip())))
    return rows


@pytest.fixture(scope="module")
def keys():
    return read_keys()


@pytest.fixture(scope="module")
def state(keys):
    """The fixture's deterministic weights (weights_rule of the reference JSON)."""
    sd = {}
    for i, (name, shape) in enumerate(keys):
        n = int(np.prod(shape))
        t = torch.from_numpy((0.02 * np.sin(0.01 * np.arange(n, dtype=np.float64) + i)).astype(np.float32))
        t = t.reshape(shape)
        if name.endswith(("norm1.weight", "norm2.weight")) or name == "norm.weight":
            t = t + 1.0
        sd[name] = t
    return sd


def reference_input() -> torch.Tensor:
    c = torch.arange(3, dtype=torch.float64).view(3, 1, 1)
    y = torch.arange(224, dtype=torch.float64).view(1, -1, 1)
    x = torch.arange(308, dtype=torch.float64).view(1, 1, -1)
    return (0.5 + 0.5 * torch.sin(0.05 * x + c) * torch.cos(0.07 * y - c)).float()[None]


def test_parameter_names_and_shapes_are_the_official_ones(keys):
    own = {k: tuple(v.shape) for k, v in DinoVisionTransformer().state_dict().items()}
    assert list(own.items()) == keys


def test_reproduces_reference_output(state):
    ref = json.loads((fixtures_dir() / "dinov2_vits14_reference_output.json").read_text())
    vit = DinoVisionTransformer()
    dv.load_strict(vit, state, "fixture weights")
    vit.eval()
    with torch.no_grad():
        patches, cls = vit.forward_features(reference_input())
    assert list(patches.shape) == ref["patch_features_shape"]
    assert abs(float(patches.mean()) - ref["patch_features_mean"]) < 1e-4
    assert abs(float(patches.std()) - ref["patch_features_std"]) < 1e-4
    for index, values in ref["patch_features_at"].items():
        b, channels, y, x = index.strip("[]").split(",")  # e.g. "[0,:8,7,11]"
        assert (b, channels) == ("0", ":8")
        torch.testing.assert_close(patches[0, :8, int(y), int(x)], torch.tensor(values), atol=1e-4, rtol=0)
    torch.testing.assert_close(cls[0, :8], torch.tensor(ref["class_token_first8"]), atol=1e-4, rtol=0)


def test_backbone_from_file_resize_rule_and_identity(state, tmp_path):
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(state, path)
    bb = build_backbone("dinov2_vits14", weights=str(path), long_edge=112)
    assert bb.out_dim == 384
    # long edge → 112, then each side floored to a multiple of 14
    assert bb.network_size(683, 1024) == (70, 112)
    assert bb.network_size(100, 60) == (112, 56)
    f = bb(torch.rand(2, 3, 60, 100, generator=torch.Generator().manual_seed(0)))
    assert f.shape == (2, 384, 4, 8) and bool(torch.isfinite(f).all())
    # the official default: 896 px long edge
    default = build_backbone("dinov2_vits14", weights=str(path))
    assert default.network_size(683, 1024) == (588, 896) and default.identity()["long_edge"] == 896
    # same weights ⇒ same identity, whether given as a file or a state dict
    assert bb.identity()["weights_sha256"] == dv.DinoV2ViTS14Backbone(weights=state).weights_sha256
    with pytest.raises(InputError, match="multiple of the patch size"):
        dv.DinoV2ViTS14Backbone(weights=state, multiple=20)


@pytest.mark.parametrize("corrupt, message", [
    (lambda sd: sd.pop("blocks.11.ls2.gamma"), "missing: blocks.11.ls2.gamma"),
    (lambda sd: sd.__setitem__("register_tokens", torch.zeros(1, 4, 384)), "unexpected: register_tokens"),
    (lambda sd: sd.__setitem__("pos_embed", torch.zeros(1, 257, 384)), r"wrong shape: pos_embed \(1, 257, 384\)"),
])
def test_strict_loading_refuses_other_checkpoints(state, tmp_path, corrupt, message):
    sd = dict(state)
    corrupt(sd)
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match=message) as err:
        build_backbone("dinov2_vits14", weights=str(path))
    assert str(path) in str(err.value) and "--semantic-weights" in str(err.value)


def test_missing_weights_say_how_to_get_them(tmp_path):
    with pytest.raises(CheckpointError, match="--semantic-weights PATH"):
        build_backbone("dinov2_vits14")
    with pytest.raises(CheckpointError, match="not found.*--semantic-weights"):
        build_backbone("dinov2_vits14", weights=str(tmp_path / "nope.pth"))
    for content in (b"not a checkpoint", b"garbage\n"):   # 'g' is a pickle opcode: torch's long unpickling advice
        junk = tmp_path / "junk.pth"
        junk.write_bytes(content)
        with pytest.raises(CheckpointError, match="not a readable torch checkpoint") as err:
            build_backbone("dinov2_vits14", weights=str(junk))
        assert "weights_only" not in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_url_only_fetched_when_given(state, tmp_path, monkeypatch):
    """torch.hub is used for an explicit http(s) URL, never for a local path (network replaced)."""
    calls = []

    def fake_hub(url, **kwargs):
        calls.append((url, kwargs.get("weights_only")))
        return dict(state)

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", fake_hub)
    path = tmp_path / "w.pth"
    torch.save(state, path)
    dv.load_dinov2_state_dict(path)
    assert calls == []
    url = "https://example.org/dinov2_vits14_pretrain.pth"
    assert set(dv.load_dinov2_state_dict(url)) == set(state)
    assert calls == [(url, True)]
