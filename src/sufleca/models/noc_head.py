"""Binned NOC head and its symmetry-aware loss (docs/method.md, Feature model; training only).

The head maps descriptors to ``3 x m`` logits: each NOC axis is split into ``m`` uniform bins over
[0, 1] and the prediction is the expectation of the bin centres under the softmax. The loss is
``CE(bin logits, gt bin) + lam * |N_hat - N|_1`` on annotated pixels only (NaN targets ignored).

Objects symmetric about the NOC up axis (+Y, through the centre (0.5, 0.5, 0.5)) have an ambiguous
target; as in NOCS (Wang et al. 2019) the loss of each instance is the minimum over the ``k``
rotated versions of its target (``k = 36`` for a continuous symmetry, ``INF_SYMMETRY_STEPS``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError

INF_SYMMETRY_STEPS = 36  # discretisation of a continuous symmetry about the up axis
_SYM_RE = re.compile(r"^(?:__SYM_)?ROTATE_UP_(\d+|INF)$")


def symmetry_order(label: str | int | None) -> int:
    """Number of rotations about the up axis that map an object onto itself.

    ``label``: a Scan2CAD-style symmetry tag, with or without the ``__SYM_`` prefix and in any case
    (``"__SYM_NONE"``, ``"NONE"``, ``"ROTATE_UP_2"``, ``"__SYM_ROTATE_UP_4"``, ``"ROTATE_UP_INF"``),
    ``None`` (no symmetry) or a positive int. Returns 1 for no symmetry, ``k`` for ROTATE_UP_k and
    ``INF_SYMMETRY_STEPS`` for ROTATE_UP_INF.
    """
    if label is None:
        return 1
    if isinstance(label, (int, np.integer)) and not isinstance(label, bool):
        if label < 1:
            raise InputError(f"symmetry: order must be >= 1, got {label}")
        return int(label)
    if not isinstance(label, str):
        raise InputError(f"symmetry: expected a label string or int, got {label!r}")
    s = label.strip().upper()
    if s in ("", "NONE", "__SYM_NONE"):
        return 1
    m = _SYM_RE.match(s)
    if m is None:
        raise InputError(f"symmetry: unknown label {label!r} (expected NONE, ROTATE_UP_k or ROTATE_UP_INF)")
    return INF_SYMMETRY_STEPS if m.group(1) == "INF" else max(1, int(m.group(1)))


def rotate_noc_about_up(noc: torch.Tensor, k: int) -> torch.Tensor:
    """The ``k`` versions of NOC targets rotated by ``2 pi j / k`` (j = 0..k-1) about +Y through 0.5.

    noc: (..., 3) NOC coordinates (x, y, z). Returns (k, ..., 3); index 0 is ``noc`` itself.
    Rotation about Y: x' = cos a x + sin a z, z' = -sin a x + cos a z (on coordinates centred at 0.5).
    """
    ang = torch.arange(k, dtype=noc.dtype, device=noc.device) * (2 * math.pi / k)
    shape = (k,) + (1,) * (noc.ndim - 1)
    c, s = torch.cos(ang).view(shape), torch.sin(ang).view(shape)
    x, y, z = (noc[..., 0] - 0.5)[None], (noc[..., 1] - 0.5)[None], (noc[..., 2] - 0.5)[None]
    xr = c * x + s * z
    zr = -s * x + c * z
    return torch.stack([xr, y.expand_as(xr), zr], dim=-1) + 0.5


def bin_centres(n_bins: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(m,) centres of ``n_bins`` uniform bins over [0, 1]: (i + 0.5) / m."""
    return (torch.arange(n_bins, dtype=torch.float32, device=device) + 0.5) / n_bins


def noc_expectation(logits: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Expected NOC under the bin softmax.

    logits: (B, 3*m, h, w), channels ordered axis-major (x bins, then y, then z).
    Returns (B, 3, h, w) in [0, 1].
    """
    B, C, h, w = logits.shape
    if C != 3 * n_bins:
        raise InputError(f"logits: expected {3 * n_bins} channels for {n_bins} bins, got {C}")
    p = logits.view(B, 3, n_bins, h, w).softmax(dim=2)
    return (p * bin_centres(n_bins, logits.device).view(1, 1, n_bins, 1, 1)).sum(dim=2)


class NOCHead(nn.Module):
    """Two shallow conv layers: (B, in_dim, h, w) -> (B, 3*n_bins, h, w) logits."""

    def __init__(self, in_dim: int, n_bins: int, hidden: int = 128):
        super().__init__()
        self.n_bins = n_bins
        self.conv1 = nn.Conv2d(in_dim, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 3 * n_bins, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in_dim, h, w) descriptors -> (B, 3*n_bins, h, w) bin logits (axis-major)."""
        return self.conv2(F.relu(self.conv1(x)))


@dataclass(frozen=True)
class NOCLoss:
    """The terms of the NOC loss over one batch (each a 0-d tensor; ``n_pixels`` an int)."""

    total: torch.Tensor
    ce: torch.Tensor
    l1: torch.Tensor
    n_pixels: int


def noc_loss(logits: torch.Tensor, target: torch.Tensor, instance: torch.Tensor, *,
             sym_order: torch.Tensor, n_bins: int, lam: float = 0.33) -> NOCLoss:
    """Symmetry-aware binned NOC loss, averaged over annotated pixels.

    logits: (B, 3*m, H, W) bin logits at the target resolution.
    target: (B, 3, H, W) float NOC in [0, 1], NaN where unannotated.
    instance: (B, H, W) int64 instance index (>= 0 where annotated; any value where target is NaN).
    sym_order: (B, K) int64 symmetry order of each instance index (>= 1; K > max instance index).
    Per pixel: ``sum_axes CE(logits_axis, bin(N_axis)) + lam * sum_axes |N_hat_axis - N_axis|``.
    Per instance (b, i) the loss summed over its pixels is minimised over the rotations
    ``j = 0..k-1`` of its target about up (``rotate_noc_about_up``); the total is the sum over
    instances divided by the number of annotated pixels (0 with ``n_pixels == 0`` when none).
    """
    B, _C, H, W = logits.shape
    if target.shape != (B, 3, H, W):
        raise InputError(f"target: expected {(B, 3, H, W)}, got {tuple(target.shape)}")
    if instance.shape != (B, H, W):
        raise InputError(f"instance: expected {(B, H, W)}, got {tuple(instance.shape)}")
    valid = torch.isfinite(target).all(dim=1)  # (B,H,W)
    n_pix = int(valid.sum())
    if n_pix == 0:
        zero = logits.sum() * 0.0
        return NOCLoss(zero, zero, zero, 0)
    bidx, yy, xx = valid.nonzero(as_tuple=True)
    lg = logits.view(B, 3, n_bins, H, W)[bidx, :, :, yy, xx]  # (P,3,m)
    logp = lg.log_softmax(dim=-1)
    pred = (logp.exp() * bin_centres(n_bins, logits.device)).sum(-1)  # (P,3)
    tgt = target[bidx, :, yy, xx]  # (P,3)
    inst = instance[bidx, yy, xx].long()
    K = sym_order.shape[1]
    if int(inst.min()) < 0 or int(inst.max()) >= K:
        raise InputError(f"instance: indices must lie in [0, {K}) on annotated pixels")
    order = sym_order[bidx, inst].long()  # (P,)
    group = bidx * K + inst  # instance key per pixel
    n_groups = B * K
    total_ce = logits.new_zeros(())
    total_l1 = logits.new_zeros(())
    total = logits.new_zeros(())
    for k in torch.unique(order).tolist():
        sel = order == k
        tk = rotate_noc_about_up(tgt[sel], int(k))  # (k,Pk,3)
        bins = (tk * n_bins).floor().clamp(0, n_bins - 1).long()
        # gather the k targets' bins from (Pk,3,m) without materialising k copies of the logits
        ce = -logp[sel].gather(-1, bins.permute(1, 2, 0)).sum(1).T  # (k,Pk)
        l1 = (pred[sel][None] - tk).abs().sum(-1)  # (k,Pk)
        per = ce + lam * l1
        g = group[sel]
        sums = logits.new_zeros((int(k), n_groups)).index_add_(1, g, per)  # (k, groups)
        present = torch.unique(g)
        best = sums[:, present].argmin(dim=0)  # (n_present,)
        total = total + sums[best, present].sum()
        # the chosen rotation's split into CE and L1, for logging
        choice = torch.zeros(n_groups, dtype=torch.long, device=logits.device)
        choice[present] = best
        cj = choice[g]
        idx = torch.arange(cj.numel(), device=logits.device)
        total_ce = total_ce + ce[cj, idx].sum()
        total_l1 = total_l1 + l1[cj, idx].sum()
    return NOCLoss(total / n_pix, total_ce.detach() / n_pix, total_l1.detach() / n_pix, n_pix)


def symmetric_noc_error(pred: torch.Tensor, target: torch.Tensor, k: int) -> torch.Tensor:
    """Per-pixel Euclidean NOC error of one instance, with the best of its ``k`` rotations.

    pred, target: (P,3) predicted and ground-truth NOC of the instance's annotated pixels.
    The rotation minimising the mean error over the instance is chosen. Returns (P,) errors.
    """
    if pred.shape != target.shape or pred.ndim != 2 or pred.shape[1] != 3:
        raise InputError(f"pred/target: expected matching (P,3), got {tuple(pred.shape)}, {tuple(target.shape)}")
    tk = rotate_noc_about_up(target, k)  # (k,P,3)
    err = (pred[None] - tk).norm(dim=-1)  # (k,P)
    if err.shape[1] == 0:
        return err[0]
    return err[err.mean(dim=1).argmin()]
