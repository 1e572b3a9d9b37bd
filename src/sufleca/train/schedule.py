"""The learning-rate schedule and the AdamW parameter groups of training (docs/method.md, Feature model)."""

from __future__ import annotations

import math
from typing import Any

from torch import nn


def lr_at(step: int, total_steps: int, warmup_steps: int, *, lr_start: float, lr_peak: float,
          lr_end: float) -> float:
    """Learning rate at ``step`` (0-based): linear ``lr_start -> lr_peak`` over ``warmup_steps``
    (reached at step ``warmup_steps``), then cosine to ``lr_end`` at step ``total_steps - 1``."""
    if warmup_steps > 0 and step < warmup_steps:
        return lr_start + (lr_peak - lr_start) * step / warmup_steps
    span = max(total_steps - 1 - warmup_steps, 1)
    t = min(max(step - warmup_steps, 0) / span, 1.0)
    return lr_end + (lr_peak - lr_end) * 0.5 * (1 + math.cos(math.pi * t))


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: trainable conv/linear weights with ``weight_decay``; biases and normalisation
    parameters (GroupNorm, LayerNorm, BatchNorm) with 0."""
    norm_types = (nn.GroupNorm, nn.LayerNorm, nn.BatchNorm1d, nn.BatchNorm2d, nn.InstanceNorm2d)
    no_decay_ids: set[int] = set()
    for mod in model.modules():
        if isinstance(mod, norm_types):
            no_decay_ids.update(id(p) for p in mod.parameters(recurse=False))
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if id(p) in no_decay_ids or name.endswith("bias") or p.ndim <= 1:
            no_decay.append(p)
        else:
            decay.append(p)
    return [{"params": decay, "weight_decay": weight_decay, "name": "decay"},
            {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"}]
