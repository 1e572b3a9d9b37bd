import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sufleca.errors import InputError
from sufleca.models import encoders
from sufleca.models.encoders import (
    SmallCNNEncoder,
    ViTEncoder,
    ViTSpec,
    check_state_dict_keys,
    convert_dinov2_state_dict,
    load_vit_weights,
    read_weights_file,
    resize_position_embeddings,
    vit_from_hub,
)

pytest.importorskip("transformers")

TINY = ViTSpec("dinov2_reg", hidden_size=32, num_layers=12, num_heads=4, patch_size=14, image_size=56,
               num_register_tokens=4)


def _tiny(spec=TINY, seed=0):
    torch.manual_seed(seed)
    return ViTEncoder(spec)


def test_small_cnn_taps_and_size():
    enc = SmallCNNEncoder()
    n = sum(p.numel() for p in enc.parameters())
    assert 1_000_000 <= n <= 2_000_000
    out = enc(torch.rand(2, 3, 64, 96))
    assert [tuple(t.shape) for t in out["taps"]] == [(2, 32, 16, 24), (2, 64, 8, 12), (2, 128, 4, 6), (2, 192, 2, 3)]
    assert all(t.dtype == torch.float32 for t in out["taps"])
    with pytest.raises(InputError, match="multiple of 32"):
        enc(torch.rand(1, 3, 50, 64))


def test_small_cnn_trains():
    enc = SmallCNNEncoder((8, 8, 16, 16), (1, 1, 1, 1))
    sum(t.sum() for t in enc(torch.rand(1, 3, 32, 32))["taps"]).backward()
    assert all(p.grad is not None for p in enc.parameters())


@pytest.mark.parametrize("kind", ["dinov2_reg", "dinov2"])
def test_vit_taps_shapes_and_frozen(kind):
    spec = ViTSpec(kind, 32, 12, 4, 14, 56, num_register_tokens=4)
    enc = _tiny(spec)
    enc.train()
    assert not enc.vit.training  # frozen encoder stays in eval mode
    assert not any(p.requires_grad for p in enc.parameters())
    out = enc(torch.rand(2, 3, 56, 56))
    assert len(out["taps"]) == 4
    for t in out["taps"] + [out["last"]]:
        assert t.shape == (2, 32, 4, 4) and t.dtype == torch.float32
    assert enc.n_prefix == (5 if kind == "dinov2_reg" else 1)


def test_vit_taps_are_normed_blocks_without_prefix_tokens():
    enc = _tiny()
    x = torch.rand(1, 3, 56, 56)
    out = enc(x)
    with torch.no_grad():
        hs = enc.vit(pixel_values=enc.norm_in(x), output_hidden_states=True).hidden_states
        for tap, block in zip(out["taps"], (2, 5, 8, 11)):
            ref = enc.vit.layernorm(hs[block + 1])[0, 5:]  # (16, 32): cls + 4 registers dropped
            torch.testing.assert_close(tap[0].flatten(1).T, ref)
    # the taps differ from block to block (they are not one layer repeated)
    assert not torch.allclose(out["taps"][0], out["taps"][3])


def test_vit_input_not_multiple_of_patch():
    with pytest.raises(InputError, match="multiple of the patch size"):
        _tiny()(torch.rand(1, 3, 50, 56))


def test_vit_bad_taps():
    with pytest.raises(InputError, match="taps"):
        ViTEncoder(ViTSpec("dinov2_reg", 32, 4, 4, 14, 56, taps=(2, 5, 8, 11)))


def test_dinov3_tiny():
    tr = pytest.importorskip("transformers")
    if not hasattr(tr, "DINOv3ViTModel"):
        pytest.skip("this transformers has no DINOv3")
    spec = ViTSpec("dinov3", 32, 4, 4, 16, 64, num_register_tokens=4, taps=(0, 1, 2, 3))
    out = _tiny(spec)(torch.rand(1, 3, 64, 64))
    assert [tuple(t.shape) for t in out["taps"]] == [(1, 32, 4, 4)] * 4


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_weights_file_round_trip(tmp_path, suffix):
    a, b = _tiny(seed=0), _tiny(seed=1)
    x = torch.rand(1, 3, 56, 56)
    assert not torch.allclose(a(x)["taps"][1], b(x)["taps"][1])
    path = tmp_path / f"w{suffix}"
    sd = {k: v.contiguous() for k, v in a.vit.state_dict().items()}
    if suffix == ".pt":
        torch.save(sd, path)
    else:
        from safetensors.torch import save_file
        save_file(sd, str(path))
    load_vit_weights(b, path)
    torch.testing.assert_close(a(x)["taps"][1], b(x)["taps"][1], rtol=0, atol=0)


def test_missing_and_unexpected_keys_are_listed(tmp_path):
    enc = _tiny()
    sd = dict(enc.vit.state_dict())
    sd.pop("encoder.layer.3.mlp.fc1.weight")
    sd["encoder.layer.99.foo"] = torch.zeros(1)
    with pytest.raises(InputError) as ei:
        load_vit_weights(enc, sd)
    msg = str(ei.value)
    assert "encoder.layer.3.mlp.fc1.weight" in msg and "encoder.layer.99.foo" in msg
    assert "missing keys (1)" in msg and "unexpected keys (1)" in msg and "\n" not in msg


def test_shape_mismatch_is_listed():
    enc = _tiny()
    sd = dict(enc.vit.state_dict())
    sd["layernorm.weight"] = torch.zeros(7)
    with pytest.raises(InputError, match="shape mismatches: layernorm.weight"):
        load_vit_weights(enc, sd)


def _to_original_keys(sd):
    """The original DINOv2 layout of a transformers state dict (the test's reference, written from
    the DINOv2 repository's parameter names)."""
    out = {}
    for k, v in sd.items():
        if k.startswith("encoder.layer."):
            i, rest = k.split(".")[2], ".".join(k.split(".")[3:])
            p = f"blocks.{i}."
            if rest.startswith("attention.q_proj."):
                kind = rest.split(".")[-1]
                out[p + f"attn.qkv.{kind}"] = torch.cat(
                    [v] + [sd[f"encoder.layer.{i}.attention.{n}_proj.{kind}"] for n in ("k", "v")])
            elif rest.startswith(("attention.k_proj.", "attention.v_proj.")):
                continue
            elif rest.startswith("attention.o_proj."):
                out[p + "attn.proj." + rest.split(".")[-1]] = v
            elif rest.startswith("layer_scale"):
                out[p + f"ls{rest[11]}.gamma"] = v
            else:
                out[p + rest] = v
        else:
            m = {"embeddings.cls_token": "cls_token", "embeddings.position_embeddings": "pos_embed",
                 "embeddings.mask_token": "mask_token", "embeddings.register_tokens": "register_tokens",
                 "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
                 "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
                 "layernorm.weight": "norm.weight", "layernorm.bias": "norm.bias"}
            out[m[k]] = v.reshape(1, -1) if k == "embeddings.mask_token" else v
    return out


def test_transformers4_names_convert():
    a = _tiny(seed=0)
    ref = a.vit.state_dict()
    old = {k.replace("attention.q_proj.", "attention.attention.query.")
            .replace("attention.o_proj.", "attention.output.dense."): v for k, v in ref.items()}
    conv = convert_dinov2_state_dict(old, ref)
    assert set(conv) == set(ref)


def test_original_dinov2_keys_convert():
    a = _tiny(seed=0)
    orig = _to_original_keys(a.vit.state_dict())
    assert "blocks.0.attn.qkv.weight" in orig and "blocks.0.ls1.gamma" in orig
    ref = a.vit.state_dict()
    conv = convert_dinov2_state_dict(orig, ref)
    assert set(conv) == set(ref)
    for k in ref:
        torch.testing.assert_close(conv[k], ref[k], rtol=0, atol=0)
    b = _tiny(seed=1)
    load_vit_weights(b, orig)
    x = torch.rand(1, 3, 56, 56)
    torch.testing.assert_close(a(x)["last"], b(x)["last"], rtol=0, atol=0)


def test_check_keys_passes_on_match():
    sd = {"a": torch.zeros(2)}
    check_state_dict_keys(sd, {"a": torch.ones(2)}, "x")


def test_read_weights_file_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_weights_file(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="cannot read"):
        read_weights_file(bad)
    torch.save({"model": {"w": torch.zeros(1)}}, tmp_path / "ck.pt")
    assert set(read_weights_file(tmp_path / "ck.pt")) == {"w"}


def test_hub_offline_error_is_one_line(monkeypatch):
    def offline(*a, **k):
        raise OSError("<urlopen error [Errno -3] Temporary failure in name resolution>\nmore detail")
    monkeypatch.setattr(torch.hub, "load", offline)
    monkeypatch.setattr(encoders, "VIT_SPECS", {"tiny": ViTSpec("dinov2_reg", 32, 12, 4, 14, 56,
                                                                hub=("naver/dune", "x"))})
    with pytest.raises(InputError) as ei:
        vit_from_hub("tiny")
    msg = str(ei.value)
    assert "\n" not in msg and "offline or unreachable" in msg and "naver/dune" in msg


def test_hub_unknown_name():
    with pytest.raises(InputError, match="unknown"):
        vit_from_hub("resnet50")


def test_paper_specs():
    s = encoders.VIT_SPECS
    assert s["dune_vitb14_448"].hidden_size == 768 and s["dune_vits14_448"].hidden_size == 384
    for name in ("dune_vitb14_448", "dune_vits14_448"):
        assert s[name].image_size // s[name].patch_size == 32 and s[name].taps == (2, 5, 8, 11)
    assert np.all([sp.num_register_tokens == 4 for sp in s.values()])


# --- position embeddings of a checkpoint trained at another resolution ---------------------------

POS = "embeddings.position_embeddings"


def _bicubic_reference(pos, g_dst, antialias):
    """(1, 1+g^2, D) -> (1, 1+g_dst^2, D) written out here: cls row kept, the (D, g, g) grid resized."""
    d, g = pos.shape[2], round((pos.shape[1] - 1) ** 0.5)
    grid = pos[0, 1:].T.reshape(1, d, g, g)
    out = F.interpolate(grid, size=(g_dst, g_dst), mode="bicubic", align_corners=False, antialias=antialias)
    return torch.cat([pos[:, :1], out.reshape(1, d, g_dst * g_dst).transpose(1, 2)], dim=1)


@pytest.mark.parametrize("keys", ["transformers", "original"])
def test_larger_grid_checkpoint_loads_with_interpolated_pos_embed(tmp_path, capsys, keys):
    big = _tiny(dataclasses.replace(TINY, image_size=84), seed=0)  # trained at 6x6 patches
    small = _tiny(seed=1)  # 56 px: 4x4 patches
    src = {k: v.contiguous() for k, v in big.vit.state_dict().items()}
    assert src[POS].shape == (1, 37, 32) and small.vit.state_dict()[POS].shape == (1, 17, 32)
    path = tmp_path / "big.pt"
    torch.save(src if keys == "transformers" else _to_original_keys(src), path)
    capsys.readouterr()
    load_vit_weights(small, path)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err
    assert "position embeddings interpolated from 6x6 to 4x4 patches" in err
    got = small.vit.state_dict()
    assert torch.equal(got[POS][:, 0], src[POS][:, 0])  # class token exactly kept
    torch.testing.assert_close(got[POS], _bicubic_reference(src[POS], 4, antialias=True), rtol=0, atol=1e-6)
    for k, v in src.items():  # everything else loaded as it is
        if k != POS:
            torch.testing.assert_close(got[k], v, rtol=0, atol=0)


@pytest.mark.parametrize("kind", ["dinov2_reg", "dinov2"])
def test_interpolated_checkpoint_matches_run_time_interpolation(capsys, kind):
    """The resized model gives what transformers computes when it runs the 6x6 checkpoint on a
    4x4-patch input (it interpolates at run time: antialiased with registers, plain without)."""
    spec = ViTSpec(kind, 32, 12, 4, 14, 56, num_register_tokens=4)
    big, small = _tiny(dataclasses.replace(spec, image_size=84), seed=0), _tiny(spec, seed=1)
    load_vit_weights(small, big.vit.state_dict())
    assert "from 6x6 to 4x4" in capsys.readouterr().err
    x = torch.rand(1, 3, 56, 56)
    torch.testing.assert_close(small(x)["last"], big(x)["last"], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("antialias", [False, True])
def test_resize_position_embeddings_same_grid_is_identity(antialias):
    torch.manual_seed(0)
    pos = torch.randn(1, 1 + 7 * 7, 16)
    out = resize_position_embeddings(pos, 7, antialias=antialias)
    assert out.shape == pos.shape
    torch.testing.assert_close(out, pos, rtol=0, atol=1e-6)
    # the interpolation itself, forced, is the identity at scale 1 too
    torch.testing.assert_close(_bicubic_reference(pos, 7, antialias), pos, rtol=0, atol=1e-6)


def _ramp(g):
    """(g*g, 3) field of three linear ramps over the unit square, sampled at the patch centres."""
    u = (torch.arange(g, dtype=torch.float64) + 0.5) / g
    yy, xx = torch.meshgrid(u, u, indexing="ij")
    return torch.stack([xx, yy, 2 * xx - yy + 1], dim=-1).reshape(g * g, 3).float()


@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("g_src,g_dst", [(37, 32), (6, 12)])
def test_resize_position_embeddings_linear_ramp(antialias, g_src, g_dst):
    cls = torch.tensor([[[5.0, -3.0, 0.25]]])
    pos = torch.cat([cls, _ramp(g_src)[None]], dim=1)
    out = resize_position_embeddings(pos, g_dst, antialias=antialias)
    assert out.shape == (1, 1 + g_dst * g_dst, 3) and torch.equal(out[:, :1], cls)
    err = (out[0, 1:] - _ramp(g_dst)).abs().reshape(g_dst, g_dst, 3)
    # the sampled ramp's value changes by 1/g_src from patch to patch; bicubic keeps within 0.15 of
    # that step wherever the stencil lies inside the grid, and within half a step at the borders
    # (beyond the outer source centres the edge is replicated, not extrapolated)
    c = (torch.arange(g_dst) + 0.5) / g_dst
    inner = (c > 1.5 / g_src) & (c < 1 - 1.5 / g_src)
    assert inner.sum() >= g_dst // 2
    assert err[inner][:, inner].max() < 0.15 / g_src
    assert err.max() < 0.5 / g_src


def test_non_square_pos_embed_still_raises(capsys):
    enc = _tiny()
    for bad in (torch.zeros(1, 1 + 20, 32), torch.zeros(1, 1 + 25, 16)):  # 20 not square; D 16 != 32
        sd = dict(enc.vit.state_dict())
        sd[POS] = bad
        with pytest.raises(InputError) as ei:
            load_vit_weights(enc, sd)
        msg = str(ei.value)
        assert "\n" not in msg and f"shape mismatches: {POS} {tuple(bad.shape)} vs (1, 17, 32)" in msg
    assert "interpolated" not in capsys.readouterr().err
    with pytest.raises(InputError, match=f"{POS}: 21 tokens is not 1 class token"):
        resize_position_embeddings(torch.zeros(1, 21, 8), 4)
