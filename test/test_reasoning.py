"""ReasoningModule (shapes, norms, masking, the texture-key alternation) and its checkpoints."""
from __future__ import annotations

import pickle
import zipfile

import pytest
import torch

from semcond_core.checkpoint import (check_identity, input_identity, load_checkpoint, read_checkpoint,
                                     save_checkpoint)
from semcond_core.errors import CheckpointError
from semcond_core.reasoning import ReasoningConfig, ReasoningModule

torch.set_num_threads(2)

TD, SD = 16, 24
IDENT = input_identity({"name": "xfeat", "descriptor_dim": 64, "top_k": 2048},
                       {"name": "efficientnet_lite0", "layers": [4], "out_dim": 320})


def _module(layers: int = 3, dim: int = 32, heads: int = 1, seed: int = 0, init: str = "default") -> ReasoningModule:
    torch.manual_seed(seed)
    return ReasoningModule(ReasoningConfig(TD, SD, dim=dim, layers=layers, heads=heads, init=init)).eval()


def _inputs(B: int = 2, N: int = 20, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, TD, generator=g), torch.randn(B, N, SD, generator=g)


@pytest.mark.parametrize("heads", [1, 4])
def test_shapes_norms_and_deep_supervision(heads):
    m = _module(layers=5, heads=heads)
    t, s = _inputs()
    out = m(t, s)
    assert len(out) == 5
    for dt, ds in out:
        assert dt.shape == (2, 20, 32) and ds.shape == (2, 20, 32)
        torch.testing.assert_close(dt.norm(dim=-1), torch.ones(2, 20))
        torch.testing.assert_close(ds.norm(dim=-1), torch.ones(2, 20))
    # the layers really are different stages, not copies of one output
    assert not torch.allclose(out[0][0], out[-1][0], atol=1e-3)


def test_empty_and_bad_shapes():
    m = _module()
    out = m(torch.zeros(3, 0, TD), torch.zeros(3, 0, SD))
    assert len(out) == 3 and all(dt.shape == (3, 0, 32) and ds.shape == (3, 0, 32) for dt, ds in out)
    with pytest.raises(ValueError, match="texture dim 16"):
        m(torch.zeros(1, 4, TD + 1), torch.zeros(1, 4, SD))
    with pytest.raises(ValueError):
        m(torch.zeros(1, 4, TD), torch.zeros(1, 5, SD))
    with pytest.raises(ValueError):
        ReasoningConfig(TD, SD, dim=30, heads=4)


def test_input_scale_invariance():
    """Inputs are L2-normalised inside: a backbone's feature scale does not change the output."""
    m = _module()
    t, s = _inputs()
    a, b = m(t, s)[-1], m(3.0 * t, 50.0 * s)[-1]
    torch.testing.assert_close(a[0], b[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a[1], b[1], atol=1e-5, rtol=1e-5)


def test_mask_equals_unpadded_and_handles_all_padding():
    m = _module()
    t, s = _inputs(B=2, N=12)
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[0, 7:] = False
    out = m(t, s, mask)
    ref = m(t[:1, :7], s[:1, :7])
    for (dt, ds), (rt, rs) in zip(out, ref):
        torch.testing.assert_close(dt[:1, :7], rt, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(ds[:1, :7], rs, atol=1e-5, rtol=1e-5)
        assert torch.all(dt[0, 7:] == 0) and torch.all(ds[0, 7:] == 0)
    # entry 1 untouched by entry 0's padding
    full = m(t[1:], s[1:])
    torch.testing.assert_close(out[-1][0][1:], full[-1][0], atol=1e-5, rtol=1e-5)
    # a batch entry with no keypoint at all: zeros, no NaN
    mask[0] = False
    out = m(t, s, mask)
    assert all(torch.isfinite(dt).all() and torch.all(dt[0] == 0) for dt, _ in out)


def _module_m(m_keys: int | None, seed: int = 0) -> ReasoningModule:
    torch.manual_seed(seed)
    return ReasoningModule(ReasoningConfig(TD, SD, dim=32, layers=3, init="default",
                                           attention_keypoints=m_keys)).eval()


def test_attention_keypoints_limits_the_keys_only():
    """With attention_keypoints = M, keypoints beyond the first M are queries only: changing them moves their
    own outputs and nobody else's; M >= N is the full module; every keypoint still gets an output."""
    t, s = _inputs(B=1, N=20)
    full, sub = _module_m(None), _module_m(8)
    torch.testing.assert_close(_module_m(20)(t, s)[-1][0], full(t, s)[-1][0])
    out = sub(t, s)
    assert out[-1][0].shape == (1, 20, 32) and not torch.allclose(out[-1][0], full(t, s)[-1][0])
    t2, s2 = t.clone(), s.clone()
    t2[0, 15], s2[0, 15] = torch.randn(TD), torch.randn(SD)          # a keypoint outside the keys
    moved = _changed_rows(sub(t2, s2)[-1][0], out[-1][0])
    assert moved.nonzero().flatten().tolist() == [15]
    t3 = t.clone()
    t3[0, 3] = torch.randn(TD)                                       # a key: everyone's output moves
    assert _changed_rows(sub(t3, s)[-1][0], out[-1][0]).all()
    mask = torch.ones(1, 20, dtype=torch.bool)
    mask[0, 12:] = False                                             # padding after the keys: as unpadded
    torch.testing.assert_close(sub(t, s, mask)[-1][0][:, :12], sub(t[:, :12], s[:, :12])[-1][0], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="attention_keypoints"):
        ReasoningConfig(TD, SD, attention_keypoints=0)


def _changed_rows(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
    return ((a - b).abs().amax(dim=-1) > tol)[0]


def test_alternation_of_texture_keys():
    """Paper formulation: texture layer 0 takes keys/values from the raw *semantic* features and layer 1
    from the raw *texture* features; the semantic branch never sees texture.

    Perturbing the raw texture of one keypoint k:
      - layer 0 texture output changes at row k only (k's query changed, keys/values are semantic);
        were layer 0 keyed on texture, every row would change;
      - layer 1 texture output changes at other rows too (texture keys/values);
        were layer 1 keyed on semantics, only row k could change;
      - no semantic output changes.
    Perturbing the raw semantic of keypoint k changes every row of layer 0's texture output.
    """
    m = _module(layers=3)
    t, s = _inputs(B=1, N=16)
    k = 5
    base = m(t, s)
    t2 = t.clone()
    t2[0, k] = torch.randn(TD)
    pert = m(t2, s)
    rows0 = _changed_rows(base[0][0], pert[0][0])
    assert rows0[k] and rows0.sum() == 1, rows0
    rows1 = _changed_rows(base[1][0], pert[1][0], tol=1e-4)
    assert rows1.sum() == 16, rows1
    for (_, bs), (_, ps) in zip(base, pert):
        torch.testing.assert_close(bs, ps, atol=0, rtol=0)

    s2 = s.clone()
    s2[0, k] = torch.randn(SD)
    pert_s = m(t, s2)
    assert _changed_rows(base[0][0], pert_s[0][0], tol=1e-4).sum() == 16
    assert _changed_rows(base[0][1], pert_s[0][1], tol=1e-4).sum() == 16
    assert [m.texture_source(i) for i in range(4)] == ["semantic", "texture", "semantic", "texture"]


def test_bf16_autocast_close():
    m = _module()
    t, s = _inputs()
    ref = m(t, s)[-1][0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = m(t, s)[-1][0].float()
    cos = (ref * low).sum(-1)
    assert cos.min() > 0.98


def test_gradients_flow_to_all_parameters():
    m = _module(layers=2).train()
    t, s = _inputs()
    out = m(t, s)
    loss = sum((dt.sum() + ds.sum()) * 0.0 + (dt * dt.roll(1, 1)).sum() + (ds * ds.roll(1, 1)).sum()
               for dt, ds in out)
    loss.backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, missing


def _cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a, b = torch.nn.functional.normalize(a, dim=-1), torch.nn.functional.normalize(b, dim=-1)
    return a @ b.transpose(-1, -2)


def test_identity_init_computes_the_raw_product_similarity():
    m = _module(layers=3, dim=32, init="identity")
    t, s = _inputs(B=2, N=20)
    layers = m(t, s)
    for dt, ds in layers:  # every layer: the isometric embedding of the raw descriptors
        assert torch.allclose(_cos(dt[0], dt[1]), _cos(t[0], t[1]), atol=1e-5)
        assert torch.allclose(_cos(ds[0], ds[1]), _cos(s[0], s[1]), atol=1e-5)
    # a raw size above dim: the semantic projection has orthonormal rows (a projection, norms kept ≤ 1)
    big = ReasoningModule(ReasoningConfig(TD, 64, dim=32, layers=1, init="identity"))
    w = big.proj_semantic.weight.detach()
    assert torch.allclose(w @ w.T, torch.eye(32), atol=1e-5)
    with pytest.raises(ValueError, match="init"):
        ReasoningConfig(TD, SD, init="zeros")


def test_identity_init_trains_every_parameter_after_one_step():
    m = _module(layers=2, init="identity").train()
    t, s = _inputs()

    def loss_of() -> torch.Tensor:
        return sum((dt * dt.roll(1, 1)).sum() + (ds * ds.roll(1, 1)).sum() for dt, ds in m(t, s))

    loss_of().backward()
    zero_last = [n for n, p in m.named_parameters() if "ffn.4" in n]
    assert zero_last and all(torch.any(p.grad != 0) for n, p in m.named_parameters() if n in zero_last)
    torch.optim.SGD(m.parameters(), lr=0.1).step()
    m.zero_grad()
    loss_of().backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, missing


# ---------------------------------------------------------------- checkpoints

def test_checkpoint_round_trip(tmp_path):
    m = _module(layers=2, dim=32)
    path = save_checkpoint(tmp_path / "r.pt", m, IDENT, extra={"step": 7})
    m2, meta = load_checkpoint(path, IDENT, "cpu")
    assert m2.config == m.config and not m2.training
    assert meta["extra"] == {"step": 7} and len(meta["sha256"]) == 16
    t, s = _inputs()
    for (a, b), (c, d) in zip(m(t, s), m2(t, s)):
        assert torch.equal(a, c) and torch.equal(b, d)
    # loading is weights_only: the payload holds only plain containers and tensors
    torch.load(path, map_location="cpu", weights_only=True)


def test_export_keeps_extra_and_halves_the_file(tmp_path):
    from semcond_core.checkpoint import export_checkpoint
    from semcond_core.cli import main

    m = _module(layers=2, dim=32)
    src = save_checkpoint(tmp_path / "full.pt", m, IDENT, extra={"step": 3, "min_score": 0.61})
    dst = export_checkpoint(src, tmp_path / "small.pt")
    m2, meta = load_checkpoint(dst, IDENT)
    assert meta["extra"] == {"step": 3, "min_score": 0.61} and m2.config == m.config
    assert all(v.dtype == torch.float16 for v in read_checkpoint(dst)["state_dict"].values())
    t, s = _inputs()
    assert (m(t, s)[-1][0] * m2(t, s)[-1][0]).sum(-1).min() > 0.999
    assert main(["export", str(src), str(tmp_path / "cli.pt")]) == 0 and (tmp_path / "cli.pt").is_file()
    assert main(["export", str(tmp_path / "missing.pt"), str(tmp_path / "x.pt")]) == 2


def test_checkpoint_half(tmp_path):
    m = _module(layers=2, dim=32)
    full = save_checkpoint(tmp_path / "f.pt", m, IDENT)
    half = save_checkpoint(tmp_path / "h.pt", m, IDENT, half=True)
    assert half.stat().st_size < 0.7 * full.stat().st_size
    m2, _ = load_checkpoint(half, IDENT)
    assert all(p.dtype == torch.float32 for p in m2.parameters())
    t, s = _inputs()
    cos = (m(t, s)[-1][0] * m2(t, s)[-1][0]).sum(-1)
    assert cos.min() > 0.999


def test_identity_mismatch_names_the_key(tmp_path):
    path = save_checkpoint(tmp_path / "r.pt", _module(layers=1), IDENT)
    other_ext = input_identity({"name": "sift", "descriptor_dim": 128}, IDENT["semantic"])
    with pytest.raises(CheckpointError, match=r"extractor\.name='xfeat'.*extractor\.name='sift'"):
        load_checkpoint(path, other_ext)
    other_bb = input_identity(IDENT["extractor"], {"name": "dinov2_vits14", "layers": [4], "out_dim": 384})
    with pytest.raises(CheckpointError, match=r"semantic\.name"):
        load_checkpoint(path, other_bb)
    other_dim = input_identity(IDENT["extractor"], {**IDENT["semantic"], "out_dim": 112})
    with pytest.raises(CheckpointError, match=r"semantic\.out_dim"):
        load_checkpoint(path, other_dim)
    # incidental settings are not compared
    same = input_identity({**IDENT["extractor"], "top_k": 512, "detection_threshold": 0.05}, IDENT["semantic"])
    load_checkpoint(path, same)
    check_identity(IDENT, read_checkpoint(path)["identity"])


def test_foreign_files_refused(tmp_path):
    cases = {}
    p = tmp_path / "text.pt"
    p.write_text("hello, not a checkpoint\n")
    cases["text"] = p
    p = tmp_path / "state_dict.pt"
    torch.save(_module(layers=1).state_dict(), p)           # a random .pt: plain state dict
    cases["state_dict"] = p
    p = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), p)
    cases["tensor"] = p
    p = tmp_path / "other_format.pt"
    torch.save({"format": "lightglue", "state_dict": {}}, p)
    cases["other_format"] = p
    good = save_checkpoint(tmp_path / "good.pt", _module(layers=1), IDENT)
    p = tmp_path / "truncated.pt"
    p.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases["truncated"] = p
    p = tmp_path / "opcode.pt"                              # text whose first byte is a pickle opcode ('g')
    p.write_text("garbage\n")
    cases["opcode"] = p
    p = tmp_path / "pickle.pt"                              # arbitrary pickled object: weights_only refuses it
    p.write_bytes(pickle.dumps(zipfile.ZipInfo("x"), protocol=2))
    cases["pickle"] = p
    for name, path in cases.items():
        with pytest.raises(CheckpointError, match=str(path.name)) as err:
            load_checkpoint(path, IDENT)
        # torch's advice to reload with weights_only=False ("can result in arbitrary code execution") was passed on
        msg = str(err.value)
        assert "weights_only" not in msg and "code execution" not in msg and "\x1b" not in msg, (name, msg)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt", IDENT)


def test_version_and_shape_mismatch_refused(tmp_path):
    path = save_checkpoint(tmp_path / "r.pt", _module(layers=1), IDENT)
    obj = torch.load(path, weights_only=True)
    obj["version"] = 2
    torch.save(obj, tmp_path / "v2.pt")
    with pytest.raises(CheckpointError, match="version 2"):
        load_checkpoint(tmp_path / "v2.pt")
    obj["version"] = 1
    nan = {**obj, "state_dict": {k: v.clone() for k, v in obj["state_dict"].items()}}
    nan["state_dict"]["proj_texture.weight"][0, 0] = float("nan")
    torch.save(nan, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(tmp_path / "nan.pt")
    obj["config"]["dim"] = 64
    torch.save(obj, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "bad.pt")
