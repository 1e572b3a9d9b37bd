"""Training batches from cached context crops: box jitter (scale, shift) and colour jitter."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .crops import NORMAL_QUANT, CropSet


def augment_batch(crops: CropSet, idx: torch.Tensor, *, input_size: int, loss_size: int,
                  jitter_scale: float, jitter_shift: float, color_jitter: float,
                  generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A training batch from cached context crops: jittered boxes and colours.

    Returns images (B,C,S,S) float: RGB in [0,1], then (crop sets with normals) the normals in
    [-1, 1] resampled with the same box (C = 6; colour jitter touches RGB only); noc (B,3,L,L)
    float32 NaN-masked; inst (B,L,L) int64; sym (B, MAX_INSTANCES) int64 (S = input_size,
    L = loss_size). With zero jitter the box is the exact pipeline crop (the central 1/context of
    the context crop).
    """
    B = idx.numel()
    g = generator
    scale = 1 + (torch.rand(B, generator=g) * 2 - 1) * jitter_scale
    shift = (torch.rand(B, 2, generator=g) * 2 - 1) * jitter_shift
    ctx = crops.context
    theta = torch.zeros(B, 2, 3)
    theta[:, 0, 0] = scale / ctx
    theta[:, 1, 1] = scale / ctx
    theta[:, :, 2] = shift * 2 / ctx  # shift is a fraction of the base box side (2/ctx wide)
    rgb = crops.rgb[idx].float() / 255
    grid = F.affine_grid(theta, (B, 3, input_size, input_size), align_corners=False)
    images = F.grid_sample(rgb, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    tg = F.affine_grid(theta, (B, 1, loss_size, loss_size), align_corners=False)
    noc = crops.noc[idx].float()
    nan = torch.isnan(noc).any(dim=1, keepdim=True)
    packed = torch.cat([torch.nan_to_num(noc, nan=0.0), (~nan).float(), crops.inst[idx][:, None].float()], 1)
    samp = F.grid_sample(packed, tg, mode="nearest", padding_mode="zeros", align_corners=False)
    ok = samp[:, 3] > 0.5
    noc_t = samp[:, :3].masked_fill(~ok[:, None], float("nan"))
    inst_t = samp[:, 4].round().long().masked_fill(~ok, 0)
    if color_jitter > 0:
        def factor(shape: tuple[int, ...]) -> torch.Tensor:
            return 1 + (torch.rand(shape, generator=g) * 2 - 1) * color_jitter
        images = images * factor((B, 1, 1, 1))  # brightness
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        images = (images - mean) * factor((B, 1, 1, 1)) + mean  # contrast
        grey = images.mean(dim=1, keepdim=True)
        images = (images - grey) * factor((B, 1, 1, 1)) + grey  # saturation
        images = images * (1 + (torch.rand((B, 3, 1, 1), generator=g) * 2 - 1) * 0.05)  # white balance
        images = images.clamp(0, 1)
    if crops.normals is not None:
        normals = F.grid_sample(crops.normals[idx].float() / NORMAL_QUANT, grid, mode="bilinear",
                                padding_mode="zeros", align_corners=False)
        images = torch.cat([images, normals], dim=1)
    return {"images": images, "noc": noc_t, "inst": inst_t, "sym": crops.sym[idx]}
