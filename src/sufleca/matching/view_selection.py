"""Render selection (docs/method.md step 5): the pre-rendered view whose descriptors best cover the target's.

    V* = argmax_V  (1/|Q|) sum_{q in Q}  max_{p in V}  f_I(q) . f_V(p)

with Q the (FPS-subsampled) target points and f unit descriptors, i.e. the mean over target points
of their nearest-neighbour cosine similarity in each view. The similarities are float32 matrix
products (torch on the CPU) in blocks of target rows; each view is scored on its own, so identical
views get identical scores.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..errors import InputError
from .matchers import as_descriptors


def view_scores(target_desc: np.ndarray, view_descs: np.ndarray | Sequence[np.ndarray],
                block_size: int = 4096) -> np.ndarray:
    """Mean nearest-neighbour cosine similarity of the target descriptors in each view.

    Args:
        target_desc: (Nt,D) target descriptors (rows L2-normalised here; unit rows expected).
        view_descs: (V,Nv,D) array, or a sequence of V arrays (Nv_i,D), one per view.
        block_size: target rows per similarity block.

    Returns:
        (V,) float64 scores. A view without points scores -inf; with no target points every view
        scores -inf.

    Raises:
        InputError: no views, wrong shapes, mismatched descriptor dimensions, non-finite values.
    """
    t = as_descriptors("target_desc", target_desc)
    if isinstance(view_descs, np.ndarray):
        if view_descs.ndim != 3:
            raise InputError("view_descs: expected (V,Nv,D) or a list of (Nv,D), "
                             f"got shape {view_descs.shape}")
        views = [view_descs[v] for v in range(view_descs.shape[0])]
    else:
        views = list(view_descs)
    if not views:
        raise InputError("view_descs: no views to select from")
    if isinstance(block_size, bool) or not isinstance(block_size, (int, np.integer)) or block_size < 1:
        raise InputError(f"block_size: must be an integer >= 1, got {block_size!r}")
    scores = np.full(len(views), -np.inf, dtype=np.float64)
    t_t = torch.from_numpy(t)
    for v, desc in enumerate(views):
        d = as_descriptors(f"view_descs[{v}]", desc, t.shape[1])
        if t.shape[0] == 0 or d.shape[0] == 0:
            continue
        d_t = torch.from_numpy(d).T
        total = 0.0
        for r0 in range(0, t.shape[0], block_size):
            best = torch.matmul(t_t[r0:r0 + block_size], d_t).amax(dim=1)
            total += float(best.double().sum())
        scores[v] = total / t.shape[0]
    return scores


def select_view(target_desc: np.ndarray, view_descs: np.ndarray | Sequence[np.ndarray]
                ) -> tuple[int, np.ndarray]:
    """The view V* maximising the mean nearest-neighbour similarity (docs/method.md step 5).

    Args:
        target_desc: (Nt,D) target descriptors, unit rows (e.g. the 512 FPS target points).
        view_descs: (V,Nv,D) array or a sequence of (Nv_i,D) arrays, unit rows.

    Returns:
        ``(best, scores)``: ``best`` the index of the highest score (ties: the lowest index; all
        views empty or no target points: 0), ``scores`` (V,) float64 from ``view_scores``.
    """
    scores = view_scores(target_desc, view_descs)
    return int(np.argmax(scores)), scores
