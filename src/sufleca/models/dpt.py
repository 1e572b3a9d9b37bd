"""DPT fusion head (Ranftl et al. 2021) producing dense descriptors (docs/method.md, Feature model).

Per tap a 1x1 projection to ``hidden`` channels and a resample; for a ViT (all taps on the patch
grid) the resample factors are x4, x2, x1, x0.5 (transposed convs, identity, strided conv), for a CNN
(taps already at strides 4..32) there is none. Fusion runs coarse to fine: start from the coarsest
tap through a residual unit, then for each finer tap upsample bilinearly, add the projected skip and
apply a residual unit (two 3x3 convs with GroupNorm and ReLU). A 3x3 conv maps to ``dim`` channels.
The output lies at the finest tap's resolution (4x the patch grid for a ViT, stride 4 for the CNN)
and is L2-normalised over channels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError
from .encoders import norm_layer


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(32, max(1, c // 8)), c)


def _norm(kind: str, c: int) -> nn.Module:
    return norm_layer(kind, c, _gn)


class ResidualUnit(nn.Module):
    """x + conv(relu(norm(conv(relu(norm(x)))))) with 3x3 convs (pre-activation); norm is
    GroupNorm (``"group"``, docs/method.md, Feature model) or BatchNorm (``"batch"``)."""

    def __init__(self, c: int, norm: str = "group"):
        super().__init__()
        self.norm1 = _norm(norm, c)
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.norm2 = _norm(norm, c)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv1(F.relu(self.norm1(x)))
        y = self.conv2(F.relu(self.norm2(y)))
        return x + y


def _resample(c: int, factor: float) -> nn.Module:
    if factor == 4:
        return nn.ConvTranspose2d(c, c, 4, stride=4)
    if factor == 2:
        return nn.ConvTranspose2d(c, c, 2, stride=2)
    if factor == 1:
        return nn.Identity()
    if factor == 0.5:
        return nn.Conv2d(c, c, 3, stride=2, padding=1)
    raise InputError(f"DPT resample factor {factor}: expected one of 4, 2, 1, 0.5")


class DPTHead(nn.Module):
    """Fuse four taps into an L2-normalised descriptor map.

    in_channels: channels of the four taps (fine to coarse); resample: per-tap factors
    ((4, 2, 1, 0.5) for ViT taps on one grid, (1, 1, 1, 1) for CNN taps); hidden: fusion channels;
    dim: descriptor channels; norm: ``"group"`` or ``"batch"`` in the residual units.
    """

    def __init__(self, in_channels: tuple[int, ...], dim: int, hidden: int = 128,
                 resample: tuple[float, ...] = (1, 1, 1, 1), norm: str = "group"):
        super().__init__()
        if len(in_channels) != 4 or len(resample) != 4:
            raise InputError(f"DPTHead: need 4 taps, got in_channels={in_channels} resample={resample}")
        self.proj = nn.ModuleList(nn.Conv2d(c, hidden, 1) for c in in_channels)
        self.resample = nn.ModuleList(_resample(hidden, f) for f in resample)
        self.fuse = nn.ModuleList(ResidualUnit(hidden, norm) for _ in in_channels)
        self.out = nn.Conv2d(hidden, dim, 3, padding=1)
        self.dim = dim

    def forward(self, taps: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        """taps: four (B, C_i, h_i, w_i), fine to coarse after resampling.

        Returns {"features": (B, dim, h_0', w_0') raw head output, "descriptors": the same
        L2-normalised over dim}, where (h_0', w_0') is the finest resampled tap's size.
        """
        if len(taps) != 4:
            raise InputError(f"DPTHead: expected 4 taps, got {len(taps)}")
        feats = [rs(pj(t)) for t, pj, rs in zip(taps, self.proj, self.resample)]
        x = self.fuse[3](feats[3])
        for i in (2, 1, 0):
            x = F.interpolate(x, size=feats[i].shape[-2:], mode="bilinear", align_corners=False)
            x = self.fuse[i](x + feats[i])
        f = self.out(x)
        return {"features": f, "descriptors": F.normalize(f, dim=1)}
