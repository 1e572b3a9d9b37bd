"""Masked patch descriptors and their generalised-mean pooling (docs/method.md, Zero-shot retrieval).

A retrieval image (a template render or a masked query crop) is featurised into a descriptor map
``(D,h,w)``; the object mask decides which of its ``h*w`` patches describe the object, and those
patch descriptors are pooled into one vector for the coarse search and kept (subsampled) for the
reranking.

Generalised mean on signed descriptors
--------------------------------------
GeM (Radenović et al. 2018) pools non-negative activations as ``(mean x^p)^(1/p)``. Unit-norm
dense descriptors have components of either sign, where ``x^p`` is undefined (or, for odd ``p``,
wrong). We use the quasi-arithmetic mean with the odd generator ``phi(x) = sign(x)|x|^p``::

    g_d = phi^-1( mean_i phi(x_id) ) = sign(m_d) |m_d|^(1/p),   m_d = mean_i sign(x_id)|x_id|^p

then L2-normalise ``g``. ``phi`` is strictly increasing on the whole real line, so ``g_d`` is a
true mean: it lies between the smallest and largest ``x_id``, equals the masked mean at ``p = 1``,
tends to the component of largest magnitude as ``p`` grows (the property GeM is used for:
emphasising the strongest responses), and flipping the sign of a component of every descriptor
flips the pooled component, so no sign is privileged. The alternatives were rejected: clamping at
zero discards half of each component's range; GeM of ``|x|`` with the sign of the mean throws away
whether large magnitudes come from one sign or cancel between both; shifting to ``x + 1`` makes the
result depend on an arbitrary offset and is no longer sign-symmetric.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..geometry.sampling import fps


def patch_coverage(mask: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """Fraction of each feature patch covered by ``mask``.

    mask: (H,W) bool, the object's pixels in the image the descriptor map covers;
    grid_hw: (h, w) of the descriptor map. Returns (h,w) float32 in [0, 1], the area average of
    the mask over each patch's footprint (adaptive average pooling: exact when H, W are multiples of
    h, w).
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask: expected (H,W), got shape {m.shape}")
    t = torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))[None, None]
    cov = F.adaptive_avg_pool2d(t, tuple(int(x) for x in grid_hw))
    return cov[0, 0].numpy()


def patch_positions(rc: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """Patch centres (n,2) float32 (x, y) in crop units, in [-0.5, 0.5], from (row, col) indices
    (n,2) into an (h, w) descriptor map covering the crop."""
    h, w = int(grid_hw[0]), int(grid_hw[1])
    rc = np.asarray(rc, dtype=np.float32).reshape(-1, 2)
    return np.stack([(rc[:, 1] + 0.5) / w - 0.5, (rc[:, 0] + 0.5) / h - 0.5], axis=1).astype(np.float32)


def masked_patch_descriptors(fmap: np.ndarray | torch.Tensor, mask: np.ndarray, min_coverage: float = 0.5,
                             max_patches: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The descriptors of the patches that lie on the object.

    fmap: (D,h,w) descriptors (unit norm over D) covering the image; mask: (H,W) bool object
    pixels of that image. A patch is kept when the mask covers at least ``min_coverage`` of it;
    when none qualifies but the mask is not empty, the most covered patch(es) are kept, so a tiny
    object still gives a descriptor. ``max_patches`` caps the count by farthest point sampling over
    the kept patches' grid positions (deterministic, spatially even; first sample the patch nearest
    the kept patches' centroid).

    Returns ``(desc (N,D) float32, rc (N,2) int64 (row, col) of each patch)``; N = 0 only when the
    mask is empty.
    """
    f = fmap.detach().cpu().numpy() if isinstance(fmap, torch.Tensor) else np.asarray(fmap)
    if f.ndim != 3:
        raise InputError(f"fmap: expected (D,h,w), got shape {f.shape}")
    if not 0 < min_coverage <= 1:
        raise InputError(f"min_coverage: must be in (0, 1], got {min_coverage}")
    D, h, w = f.shape
    cov = patch_coverage(mask, (h, w))
    keep = cov >= min_coverage - 1e-6
    if not keep.any():
        top = cov.max()
        if top <= 0:
            return np.zeros((0, D), np.float32), np.zeros((0, 2), np.int64)
        keep = cov >= top - 1e-6
    rc = np.argwhere(keep).astype(np.int64)  # row-major order
    if max_patches is not None and rc.shape[0] > max_patches:
        if max_patches < 1:
            raise InputError(f"max_patches: must be >= 1, got {max_patches}")
        pos = rc.astype(np.float64)
        start = int(np.argmin(((pos - pos.mean(0)) ** 2).sum(1)))
        sel = np.sort(fps(pos, int(max_patches), start_idx=start))
        rc = rc[sel]
    desc = f[:, rc[:, 0], rc[:, 1]].T.astype(np.float32)
    return np.ascontiguousarray(desc), rc


def gem_pool(desc: np.ndarray, p: float = 3.0) -> np.ndarray:
    """Signed generalised mean of descriptors, L2-normalised (see the module docstring).

    desc: (N,D) float, N >= 1; p >= 1 (p = 1: the mean). Returns (D,) float32 with unit norm
    (all zeros only when the mean is exactly zero, e.g. N descriptors cancelling).
    """
    x = np.asarray(desc, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise InputError(f"gem_pool: expected (N,D) descriptors with N >= 1, got shape {x.shape}")
    if not np.isfinite(p) or p < 1:
        raise InputError(f"gem_pool: p must be a finite number >= 1, got {p}")
    if p == 1:
        g = x.mean(0)
    else:
        m = (np.sign(x) * np.abs(x) ** p).mean(0)
        g = np.sign(m) * np.abs(m) ** (1.0 / p)
    n = np.linalg.norm(g)
    return (g / n if n > 0 else g).astype(np.float32)
