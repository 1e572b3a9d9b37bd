"""Image encoders giving four feature taps for the DPT head (docs/method.md, Feature model).

Two families:

- ``ViTEncoder``: the paper's frozen transformer encoders built with ``transformers`` (never timm or
  torchvision): DUNE / DINOv2 ViT-S/14 and ViT-B/14 with register tokens at 448 x 448 (32 x 32
  patches), and DINOv3 ViT-L/16 as a baseline. Taps are the outputs of blocks 2, 5, 8, 11 (0-based),
  passed through the final LayerNorm as DINOv2's ``get_intermediate_layers(norm=True)`` does, class
  and register tokens dropped, reshaped to (B, C, h, w). Weights come from a local file
  (``load_vit_weights``) or a hub when one is reachable (``vit_from_hub``); a missing or unexpected
  key raises, listing them: weights are never silently random. Position embeddings of a checkpoint
  trained at another resolution (DINOv2/DUNE at 518 px: 37 x 37 patches) are resized bicubically to
  the model's grid on load, with a line on stderr saying so.
- ``SmallCNNEncoder``: a ResNet-style encoder (~1.4 M parameters) that trains from scratch on a CPU,
  taps at strides 4, 8, 16, 32.

Every encoder takes (B, 3, H, W) float images in [0, 1] and normalises them itself (ImageNet mean
and std), so callers never need to know the encoder's convention.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from ..io import load_torch_file

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class _Normalise(nn.Module):
    """(B,C,H,W) with RGB in [0,1] as channels 0-2 -> those ImageNet-normalised, any further
    channels (normals in [-1, 1]) unchanged; the constants are buffers (not saved)."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rgb = (x[:, :3] - self.mean) / self.std
        return rgb if x.shape[1] == 3 else torch.cat([rgb, x[:, 3:]], dim=1)


# ---------------------------------------------------------------------------------------------
# ViT family (transformers)


@dataclasses.dataclass(frozen=True)
class ViTSpec:
    """Architecture of one transformer encoder (``kind``: 'dinov2_reg', 'dinov2' or 'dinov3')."""

    kind: str
    hidden_size: int
    num_layers: int
    num_heads: int
    patch_size: int
    image_size: int
    num_register_tokens: int = 4
    mlp_ratio: int = 4
    taps: tuple[int, ...] = (2, 5, 8, 11)
    hub: tuple[str, str] | None = None  # (torch.hub repo, entry point) of the released weights
    hf_id: str | None = None  # a transformers hub id, when one exists


# The paper's encoders (docs/method.md, Feature model). DUNE and DINOv2-reg share the architecture.
VIT_SPECS: dict[str, ViTSpec] = {
    "dune_vitb14_448": ViTSpec("dinov2_reg", 768, 12, 12, 14, 448, hub=("naver/dune", "dune_vitbase_14_448_encoder")),
    "dune_vits14_448": ViTSpec("dinov2_reg", 384, 12, 6, 14, 448, hub=("naver/dune", "dune_vitsmall_14_448_encoder")),
    "dinov2_vitb14_reg": ViTSpec("dinov2_reg", 768, 12, 12, 14, 448, hf_id="facebook/dinov2-with-registers-base"),
    "dinov2_vits14_reg": ViTSpec("dinov2_reg", 384, 12, 6, 14, 448, hf_id="facebook/dinov2-with-registers-small"),
    "dinov3_vitl16": ViTSpec("dinov3", 1024, 24, 16, 16, 512, taps=(5, 11, 17, 23),
                             hf_id="facebook/dinov3-vitl16-pretrain-lvd1689m"),
}


def _transformers():
    try:
        import transformers
    except ImportError as exc:  # the 'vit' extra
        raise InputError("ViT encoders need transformers: pip install 'sufleca[vit]'") from exc
    return transformers


def build_hf_vit(spec: ViTSpec) -> nn.Module:
    """A randomly initialised transformers model for ``spec`` (weights must be loaded after)."""
    tr = _transformers()
    common = {"hidden_size": spec.hidden_size, "num_hidden_layers": spec.num_layers,
              "num_attention_heads": spec.num_heads, "patch_size": spec.patch_size,
              "image_size": spec.image_size}
    if spec.kind == "dinov2_reg":
        cfg = tr.Dinov2WithRegistersConfig(mlp_ratio=int(spec.mlp_ratio), num_register_tokens=spec.num_register_tokens,
                                           **common)
        return tr.Dinov2WithRegistersModel(cfg)
    if spec.kind == "dinov2":
        return tr.Dinov2Model(tr.Dinov2Config(mlp_ratio=int(spec.mlp_ratio), **common))
    if spec.kind == "dinov3":
        if not hasattr(tr, "DINOv3ViTModel"):
            raise InputError(f"transformers {tr.__version__} has no DINOv3ViTModel (needs >= 4.56)")
        cfg = tr.DINOv3ViTConfig(intermediate_size=int(spec.hidden_size * spec.mlp_ratio),
                                 num_register_tokens=spec.num_register_tokens, **common)
        return tr.DINOv3ViTModel(cfg)
    raise InputError(f"ViTSpec.kind={spec.kind!r}: expected 'dinov2_reg', 'dinov2' or 'dinov3'")


class ViTEncoder(nn.Module):
    """A frozen transformer encoder giving taps (B, C, H/p, W/p) at ``spec.taps``.

    Construction gives random weights: load real ones with ``load_vit_weights`` or ``vit_from_hub``
    (a ``FeatureModel`` checkpoint also carries them). The encoder stays in eval mode and its
    parameters never require gradients.
    """

    def __init__(self, spec: ViTSpec):
        super().__init__()
        if max(spec.taps) >= spec.num_layers or min(spec.taps) < 0:
            raise InputError(f"ViTSpec.taps={spec.taps}: blocks must lie in [0, {spec.num_layers})")
        self.spec = spec
        self.norm_in = _Normalise()
        self.vit = build_hf_vit(spec)
        self.channels = (spec.hidden_size,) * len(spec.taps)
        self.stride = spec.patch_size
        self.n_prefix = 1 + (spec.num_register_tokens if spec.kind in ("dinov2_reg", "dinov3") else 0)
        for p in self.vit.parameters():
            p.requires_grad_(False)
        self.vit.eval()

    def train(self, mode: bool = True) -> ViTEncoder:
        super().train(mode)
        self.vit.eval()  # frozen: dropout and the like stay off
        return self

    def _final_norm(self) -> nn.Module:
        return self.vit.layernorm if hasattr(self.vit, "layernorm") else self.vit.norm

    def forward(self, images: torch.Tensor) -> dict[str, Any]:
        """images: (B,3,H,W) float in [0,1], H and W multiples of the patch size.

        Returns {"taps": list of (B, C, H/p, W/p) per tap block (final LayerNorm applied, prefix
        tokens dropped), "last": (B, C, H/p, W/p) normalised last-layer patch features}.
        """
        B, _, H, W = images.shape
        p = self.spec.patch_size
        if H % p or W % p:
            raise InputError(f"images: {H}x{W} is not a multiple of the patch size {p}")
        h, w = H // p, W // p
        with torch.no_grad():
            out = self.vit(pixel_values=self.norm_in(images), output_hidden_states=True)
            hs = out.hidden_states  # (L+1) x (B, prefix + h*w, C); [0] = embeddings, [i+1] = block i
            norm = self._final_norm()

            def grid(t: torch.Tensor) -> torch.Tensor:
                t = t[:, self.n_prefix:]
                if t.shape[1] != h * w:
                    raise InputError(f"encoder returned {t.shape[1]} patch tokens, expected {h * w}")
                return t.transpose(1, 2).reshape(B, -1, h, w)

            taps = [grid(norm(hs[i + 1])) for i in self.spec.taps]
            last = grid(out.last_hidden_state)
        return {"taps": taps, "last": last}


def check_state_dict_keys(expected: Mapping[str, torch.Tensor], got: Mapping[str, torch.Tensor],
                          what: str) -> None:
    """Raise ``InputError`` listing missing, unexpected and mis-shaped keys (all of them)."""
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    shapes = sorted(k for k in set(expected) & set(got) if tuple(expected[k].shape) != tuple(got[k].shape))
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {', '.join(unexpected)}")
        if shapes:
            parts.append("shape mismatches: " + ", ".join(
                f"{k} {tuple(got[k].shape)} vs {tuple(expected[k].shape)}" for k in shapes))
        raise InputError(f"{what}: state dict does not match the model; " + "; ".join(parts))


_HF4_TO_HF5 = {"attention.attention.query.": "attention.q_proj.", "attention.attention.key.": "attention.k_proj.",
               "attention.attention.value.": "attention.v_proj.", "attention.output.dense.": "attention.o_proj."}


def _attention_names(sd: Mapping[str, torch.Tensor], new_style: bool) -> dict[str, torch.Tensor]:
    """Rename attention projections between transformers 4 (``attention.attention.query``) and 5
    (``attention.q_proj``) naming."""
    pairs = _HF4_TO_HF5.items() if new_style else [(b, a) for a, b in _HF4_TO_HF5.items()]
    out = {}
    for k, v in sd.items():
        for a, b in pairs:
            if a in k:
                k = k.replace(a, b)
                break
        out[k] = v
    return out


def convert_dinov2_state_dict(sd: Mapping[str, torch.Tensor],
                              target: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Keys of the original DINOv2/DUNE code (``blocks.0.attn.qkv.weight``, ...) -> transformers
    ``Dinov2(WithRegisters)Model`` keys; a dict already in transformers form passes through.

    Fused ``qkv`` projections are split into query/key/value; ``ls1.gamma`` becomes
    ``layer_scale1.lambda1``; ``norm`` the final ``layernorm``. With ``target`` (the model's own
    state dict) the attention names follow its transformers version and tensors whose shape differs
    from the target's only by size-1 axes (e.g. ``mask_token``) are reshaped. Unknown keys are kept
    as they are so that the strict key check reports them.
    """
    new_style = target is None or any(".attention.q_proj." in k for k in target)
    if any(k.startswith(("embeddings.", "encoder.")) for k in sd):
        out = dict(sd)
    else:
        out = {}
        top = {"cls_token": "embeddings.cls_token", "pos_embed": "embeddings.position_embeddings",
               "mask_token": "embeddings.mask_token", "register_tokens": "embeddings.register_tokens",
               "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
               "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
               "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias"}
        sub = {"norm1": "norm1", "norm2": "norm2", "attn.proj": "attention.output.dense",
               "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2"}
        for k, v in sd.items():
            if k in top:
                out[top[k]] = v
                continue
            parts = k.split(".")
            if parts[0] != "blocks" or len(parts) < 3:
                out[k] = v
                continue
            pre = f"encoder.layer.{parts[1]}."
            rest = ".".join(parts[2:])
            if rest.startswith("attn.qkv."):
                kind = rest.split(".")[-1]
                for name, t in zip(("query", "key", "value"), v.chunk(3, dim=0)):
                    out[f"{pre}attention.attention.{name}.{kind}"] = t
            elif rest in ("ls1.gamma", "ls2.gamma"):
                out[pre + f"layer_scale{rest[2]}.lambda1"] = v
            else:
                for a, b in sub.items():
                    if rest.startswith(a + "."):
                        out[pre + b + rest[len(a):]] = v
                        break
                else:
                    out[k] = v
    out = _attention_names(out, new_style)
    if target is not None:
        for k, v in out.items():
            t = target.get(k)
            if t is not None and tuple(t.shape) != tuple(v.shape) and t.numel() == v.numel() and \
                    [d for d in t.shape if d != 1] == [d for d in v.shape if d != 1]:
                out[k] = v.reshape(t.shape)
    return out


def read_weights_file(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from ``.safetensors`` or a torch file (``weights_only=True``); a checkpoint
    holding ``{"model": sd}`` or ``{"state_dict": sd}`` gives that dict."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        return dict(load_file(str(path)))
    obj = load_torch_file(path, "weights file")
    for key in ("model", "state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise InputError(f"weights file {path}: not a state dict of tensors")
    return obj


POS_EMBED_KEY = "embeddings.position_embeddings"


def square_grid(n_patches: int) -> int | None:
    """g when ``n_patches == g * g`` (g >= 1), else None."""
    g = math.isqrt(n_patches) if n_patches > 0 else 0
    return g if g > 0 and g * g == n_patches else None


def resize_position_embeddings(pos: torch.Tensor, grid_dst: int, *, antialias: bool = False) -> torch.Tensor:
    """Resize learnt ViT position embeddings to another square patch grid.

    pos: (1, 1 + g_src**2, D), the class token's embedding first, then the patches in row-major
    order (DINOv2's ``pos_embed``; register tokens carry no position embedding). Returns
    (1, 1 + grid_dst**2, D) in ``pos``'s dtype: the class-token row unchanged, the (D, g_src, g_src)
    patch grid resampled to (D, grid_dst, grid_dst) with ``F.interpolate(mode="bicubic",
    align_corners=False, antialias=antialias)`` in float32, as DINOv2 does at run time for an input
    of another size (``antialias=True`` is what DINOv2 with registers uses). A size-preserving
    resize gives ``pos``'s values back. Raises ``InputError`` when ``pos`` is not of that shape.
    """
    if pos.dim() != 3 or pos.shape[0] != 1 or pos.shape[1] < 2:
        raise InputError(f"{POS_EMBED_KEY}: shape {tuple(pos.shape)}, expected (1, 1 + g*g, D)")
    g_src = square_grid(pos.shape[1] - 1)
    if g_src is None:
        raise InputError(f"{POS_EMBED_KEY}: {pos.shape[1]} tokens is not 1 class token + a square patch grid")
    if grid_dst < 1:
        raise InputError(f"{POS_EMBED_KEY}: target grid {grid_dst} must be >= 1")
    d = pos.shape[2]
    patches = pos[:, 1:].reshape(1, g_src, g_src, d).permute(0, 3, 1, 2).float()  # (1, D, g, g)
    patches = F.interpolate(patches, size=(grid_dst, grid_dst), mode="bicubic", align_corners=False,
                            antialias=antialias)
    patches = patches.permute(0, 2, 3, 1).reshape(1, grid_dst * grid_dst, d).to(pos.dtype)
    return torch.cat([pos[:, :1], patches], dim=1)


def _fit_position_embeddings(encoder: ViTEncoder, sd: dict[str, torch.Tensor], expected: Mapping[str, torch.Tensor],
                             what: str) -> None:
    """Resize ``sd``'s position embeddings in place to the model's grid when both are 1 + a square
    grid of the same width D (saying so on stderr); anything else is left for the strict key check
    to report."""
    src, dst = sd.get(POS_EMBED_KEY), expected.get(POS_EMBED_KEY)
    if src is None or dst is None or tuple(src.shape) == tuple(dst.shape):
        return
    if src.dim() != 3 or dst.dim() != 3 or src.shape[0] != 1 or dst.shape[0] != 1 or src.shape[2] != dst.shape[2]:
        return
    g_src, g_dst = square_grid(src.shape[1] - 1), square_grid(dst.shape[1] - 1)
    if g_src is None or g_dst is None:
        return
    # the interpolation transformers applies at run time for this model class (DINOv2 with registers
    # anti-aliases, plain DINOv2 does not), so the result equals running the checkpoint as it is
    antialias = encoder.spec.kind == "dinov2_reg"
    sd[POS_EMBED_KEY] = resize_position_embeddings(src, g_dst, antialias=antialias)
    print(f"sufleca: {what}: position embeddings interpolated from {g_src}x{g_src} to {g_dst}x{g_dst} patches "
          f"(bicubic{', antialiased' if antialias else ''})", file=sys.stderr)


def load_vit_weights(encoder: ViTEncoder, source: str | Path | Mapping[str, torch.Tensor]) -> None:
    """Load pretrained weights into ``encoder.vit`` from a file or a state dict (strict).

    Accepts transformers keys or the original DINOv2/DUNE keys (converted). Position embeddings for
    another square patch grid (e.g. 37 x 37 of a 518 px DINOv2 checkpoint into a 448 px model's
    32 x 32) are resized with ``resize_position_embeddings``, reported in one line on stderr.
    Raises ``InputError`` listing every missing, unexpected or mis-shaped key.
    """
    sd = read_weights_file(source) if isinstance(source, (str, Path)) else dict(source)
    expected = encoder.vit.state_dict()
    sd = convert_dinov2_state_dict(sd, expected)
    sd = {k: v for k, v in sd.items() if not k.startswith("pooler.")}
    what = str(source) if isinstance(source, (str, Path)) else "encoder weights"
    _fit_position_embeddings(encoder, sd, expected, what)
    check_state_dict_keys(expected, sd, what)
    encoder.vit.load_state_dict(sd, strict=True)


def vit_from_hub(name: str) -> ViTEncoder:
    """A ``ViTEncoder`` with the released weights of ``name`` from torch.hub or the HF hub.

    Needs network access; offline it raises ``InputError`` in one line saying so.
    """
    if name not in VIT_SPECS:
        raise InputError(f"encoder {name!r}: unknown; known: {', '.join(sorted(VIT_SPECS))}")
    spec = VIT_SPECS[name]
    enc = ViTEncoder(spec)
    try:
        if spec.hub is not None:
            model = torch.hub.load(spec.hub[0], spec.hub[1], trust_repo=True)
            sd = model.state_dict()
        else:
            sd = type(enc.vit).from_pretrained(spec.hf_id).state_dict()
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - any hub failure (network, cache, repo) becomes one line
        src = f"torch.hub {spec.hub[0]}:{spec.hub[1]}" if spec.hub else f"Hugging Face hub {spec.hf_id}"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"encoder {name!r}: cannot fetch weights from {src} (offline or unreachable: "
                         f"{first[:160]}); pass a local weights file instead") from None
    load_vit_weights(enc, sd)
    return enc


# ---------------------------------------------------------------------------------------------
# Small CNN trained from scratch


NORMS = ("group", "batch")


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c // 4) if c >= 8 else 1, c)


def norm_layer(kind: str, c: int, group_norm: Any = _gn) -> nn.Module:
    """A normalisation over ``c`` channels: ``"group"`` (``group_norm(c)``, this module's grouping by
    default) or ``"batch"`` (BatchNorm2d)."""
    if kind == "group":
        return group_norm(c)
    if kind == "batch":
        return nn.BatchNorm2d(c)
    raise InputError(f"norm {kind!r} not in {NORMS}")


class _BasicBlock(nn.Module):
    """ResNet basic block (3x3, 3x3) with ``norm``; a strided 1x1 projection when shapes change."""

    def __init__(self, cin: int, cout: int, stride: int = 1, norm: str = "group"):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.norm1 = norm_layer(norm, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm2 = norm_layer(norm, cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), norm_layer(norm, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + (x if self.skip is None else self.skip(x)))


class SmallCNNEncoder(nn.Module):
    """ResNet-style encoder, taps at strides 4, 8, 16, 32 with ``channels`` channels.

    Stem: 3x3 stride-2 conv, 3x3 stride-2 conv (stride 4); then four stages of ``blocks`` basic
    blocks, the first block of stages 2-4 with stride 2. Default ~1.4 M parameters.
    """

    def __init__(self, channels: tuple[int, int, int, int] = (32, 64, 128, 192),
                 blocks: tuple[int, int, int, int] = (1, 2, 2, 1), norm: str = "group", in_channels: int = 3):
        super().__init__()
        if len(channels) != 4 or len(blocks) != 4:
            raise InputError(f"SmallCNNEncoder: need 4 stages, got channels={channels} blocks={blocks}")
        self.norm_in = _Normalise()
        c0 = channels[0]
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, c0 // 2, 3, stride=2, padding=1, bias=False), norm_layer(norm, c0 // 2), nn.ReLU(inplace=True),
            nn.Conv2d(c0 // 2, c0, 3, stride=2, padding=1, bias=False), norm_layer(norm, c0), nn.ReLU(inplace=True))
        stages = []
        cin = c0
        for i, (c, n) in enumerate(zip(channels, blocks)):
            layers = [_BasicBlock(cin, c, stride=1 if i == 0 else 2, norm=norm)]
            layers += [_BasicBlock(c, c, norm=norm) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            cin = c
        self.stages = nn.ModuleList(stages)
        self.channels = tuple(channels)
        self.stride = 4

    def forward(self, images: torch.Tensor) -> dict[str, Any]:
        """images: (B,C,H,W), RGB in [0,1] first (C = ``in_channels``), H and W multiples of 32.

        Returns {"taps": [(B,c1,H/4,W/4), (B,c2,H/8,W/8), (B,c3,H/16,W/16), (B,c4,H/32,W/32)],
        "last": the stride-32 tap}.
        """
        H, W = images.shape[-2:]
        if H % 32 or W % 32:
            raise InputError(f"images: {H}x{W} is not a multiple of 32")
        x = self.stem(self.norm_in(images))
        taps = []
        for stage in self.stages:
            x = stage(x)
            taps.append(x)
        return {"taps": taps, "last": taps[-1]}
