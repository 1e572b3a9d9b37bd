"""Surface normals from a depth map (docs/method.md, 4. Descriptors, Model inputs).

One function, ``model_input_normals``, serves every place a feature model reads geometry:
observation crops, training crops and render-pool views, so all three see the same artefacts.
Pure numpy.

Method (``normals_from_points``): along each grid axis take the one-sided difference of the lifted
camera-frame points (``+step`` or ``-step``) whose depth changes least, so a normal next to a depth
edge is taken on its own surface; reject a difference whose depth jump exceeds ``max_slope`` times
the lateral gap of the two rays at that depth (a surface within ~10 degrees of the ray: a
discontinuity); cross the two tangents and orient the normal towards the camera; then
average the unit normals over a ``(2 * smooth + 1)`` square window of valid normals (the noise of
monocular depth) and renormalise. Pixels without two valid tangents are NaN.

``model_input_normals`` evaluates this on a coarse grid laid over the image (input size / 4 cells a
side, the descriptor resolution), each cell the mean of its valid depths lifted at the cell centre
(averaging is what makes normals of noisy depth usable), and resizes the normal map bilinearly to
the model's input size.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import Camera

NORMAL_MAX_SLOPE = 6.0  # depth change / lateral ray gap beyond which a difference is an edge (~80 deg)
NORMAL_SMOOTH = 1  # half-width (grid cells) of the window the unit normals are averaged over
NORMAL_GRID_DIVISOR = 4  # model_input_normals works on a grid of input_size / 4 cells a side
NORMAL_MIN_VALID = 0.5  # a grid cell needs depth on at least this fraction of its pixels


def _box_sum(a: np.ndarray, r: int) -> np.ndarray:
    """Sum of ``a`` (H,W,C) over the (2r+1)^2 window around each cell (zero outside)."""
    H, W = a.shape[:2]
    c = np.zeros((H + 1, W + 1) + a.shape[2:], dtype=a.dtype)
    c[1:, 1:] = np.cumsum(np.cumsum(a, axis=0), axis=1)
    y0, y1 = np.clip(np.arange(H) - r, 0, H), np.clip(np.arange(H) + r + 1, 0, H)
    x0, x1 = np.clip(np.arange(W) - r, 0, W), np.clip(np.arange(W) + r + 1, 0, W)
    return c[y1][:, x1] - c[y0][:, x1] - c[y1][:, x0] + c[y0][:, x0]


def _shifted(a: np.ndarray, shift: int, axis: int, fill: float | bool) -> np.ndarray:
    """``a`` moved so that cell i holds ``a[i + shift]`` along ``axis``; ``fill`` outside."""
    out = np.full_like(a, fill)
    n = a.shape[axis]
    if abs(shift) >= n:
        return out
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    if shift > 0:
        src[axis], dst[axis] = slice(shift, None), slice(None, n - shift)
    else:
        src[axis], dst[axis] = slice(None, n + shift), slice(-shift, None)
    out[tuple(dst)] = a[tuple(src)]
    return out


def _tangent(P: np.ndarray, valid: np.ndarray, step: int, axis: int, max_slope: float) -> np.ndarray:
    """(H,W,3) tangent along ``axis`` (1 = u, 0 = v) from the one-sided difference with the smaller
    depth change, oriented along +axis; NaN where neither side is usable."""
    z = P[..., 2]
    best = np.full(P.shape, np.nan, dtype=P.dtype)
    best_jump = np.full(z.shape, np.inf, dtype=P.dtype)
    for sign in (1, -1):
        Pn = _shifted(P, sign * step, axis, 0.0)
        vn = _shifted(valid, sign * step, axis, False)
        jump = np.abs(Pn[..., 2] - z)
        # the lateral distance of the two rays at this depth: a jump steeper than max_slope times it
        # (a surface within ~10 degrees of the ray) is taken as a discontinuity
        with np.errstate(divide="ignore", invalid="ignore"):
            ray_gap = np.abs(Pn[..., 1 - axis] / Pn[..., 2] - P[..., 1 - axis] / z) * z
        ok = valid & vn & (jump <= max_slope * ray_gap) & (jump < best_jump)
        best[ok] = ((Pn - P) * sign)[ok]
        best_jump[ok] = jump[ok]
    return best


def normals_from_points(P: np.ndarray, valid: np.ndarray, step: int = 1, smooth: int = NORMAL_SMOOTH,
                        max_slope: float = NORMAL_MAX_SLOPE) -> np.ndarray:
    """Unit normals (H,W,3) float32 of a grid of camera-frame points ``P`` (H,W,3) (``valid`` (H,W)
    bool), facing the camera (``n . P < 0``); NaN where undefined."""
    P = np.asarray(P, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(P).all(axis=-1) & (P[..., 2] > 0)
    P = np.where(valid[..., None], P, 0.0).astype(np.float32)
    n = np.cross(_tangent(P, valid, step, 1, max_slope), _tangent(P, valid, step, 0, max_slope))
    norm = np.linalg.norm(n, axis=-1)
    good = np.isfinite(norm) & (norm > 0)
    n = np.where(good[..., None], n / np.where(good, norm, 1.0)[..., None], 0.0)
    n[np.sum(n * P, axis=-1) > 0] *= -1
    if smooth > 0:
        s = _box_sum(n, smooth)
        sn = np.linalg.norm(s, axis=-1)
        good &= sn > 1e-6
        n = np.where(good[..., None], s / np.where(good, sn, 1.0)[..., None], 0.0)
    out = n.astype(np.float32)
    out[~good] = np.nan
    return out


def _check_depth(depth: np.ndarray, camera: Camera) -> np.ndarray:
    z = np.asarray(depth, dtype=np.float32)
    if z.ndim != 2:
        raise InputError(f"depth: expected (H,W), got shape {z.shape}")
    if (camera.width, camera.height) != (z.shape[1], z.shape[0]):
        raise InputError(f"depth: {z.shape[1]}x{z.shape[0]} does not match the camera's "
                         f"{camera.width}x{camera.height}")
    return z


def normals_from_depth(depth: np.ndarray, camera: Camera, step: int = 1, smooth: int = NORMAL_SMOOTH,
                       max_slope: float = NORMAL_MAX_SLOPE) -> np.ndarray:
    """Camera-frame unit normals (H,W,3) float32 of a metric depth map at full resolution, facing
    the camera; NaN at holes (0, NaN, inf, negative depth), at edges with no usable side and at
    isolated pixels. depth: (H,W) metres along the optical axis; camera: its intrinsics."""
    z = _check_depth(depth, camera)
    H, W = z.shape
    u = np.arange(W, dtype=np.float32)[None, :]
    v = np.arange(H, dtype=np.float32)[:, None]
    P = np.stack([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z], axis=-1)
    return normals_from_points(P, np.isfinite(z) & (z > 0), step, smooth, max_slope)


def _resize_normals(n: np.ndarray, size: int) -> np.ndarray:
    """Bilinear resize (H,W,3) -> (size,size,3) of a normal map with NaN holes (NaN -> 0 first,
    renormalised; cells with no valid support stay NaN)."""
    import torch
    import torch.nn.functional as F

    filled = torch.from_numpy(np.nan_to_num(n, nan=0.0)).permute(2, 0, 1)[None]
    up = F.interpolate(filled, size=(size, size), mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()
    norm = np.linalg.norm(up, axis=-1, keepdims=True)
    out = np.where(norm > 0.5, up / np.maximum(norm, 1e-9), np.nan)
    return out.astype(np.float32)


def cell_points(depth: np.ndarray, camera: Camera, rows: int, cols: int,
                min_valid: float = NORMAL_MIN_VALID) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of a ``rows`` x ``cols`` grid of equal cells laid over the image: each
    cell's mean valid depth lifted at the cell's centre. Returns P (rows,cols,3) float32 and valid
    (rows,cols) bool (at least ``min_valid`` of the cell's pixels have depth)."""
    z = _check_depth(depth, camera)
    H, W = z.shape
    ok = np.isfinite(z) & (z > 0)
    zc = np.where(ok, z, 0.0).astype(np.float64)
    ys = np.floor(np.arange(rows + 1) * H / rows).astype(np.int64)
    xs = np.floor(np.arange(cols + 1) * W / cols).astype(np.int64)

    def cell_sums(a: np.ndarray) -> np.ndarray:
        c = np.zeros((H + 1, W + 1))
        c[1:, 1:] = np.cumsum(np.cumsum(a, axis=0), axis=1)
        return c[ys[1:]][:, xs[1:]] - c[ys[:-1]][:, xs[1:]] - c[ys[1:]][:, xs[:-1]] + c[ys[:-1]][:, xs[:-1]]

    n = cell_sums(ok.astype(np.float64))
    area = np.diff(ys)[:, None] * np.diff(xs)[None, :]
    valid = n >= np.maximum(min_valid * area, 1)
    zm = np.where(valid, cell_sums(zc) / np.maximum(n, 1), 0.0)
    uc = (xs[:-1] + xs[1:] - 1) / 2.0  # cell centres in pixel coordinates
    vc = (ys[:-1] + ys[1:] - 1) / 2.0
    P = np.stack([((uc[None, :] - camera.cx) / camera.fx) * zm, ((vc[:, None] - camera.cy) / camera.fy) * zm, zm],
                 axis=-1)
    return P.astype(np.float32), valid


def model_input_normals(depth: np.ndarray, camera: Camera, size: int) -> np.ndarray:
    """The normal map (size,size,3) float32 a feature model reads for an image resized to
    ``size`` x ``size`` (per-axis scale): camera-frame unit normals facing the camera, NaN where
    undefined (holes, zero depth, depth edges).

    The normals are taken on a grid of ``size // NORMAL_GRID_DIVISOR`` cells a side (the model's
    descriptor resolution; fewer when the image is smaller), each the mean depth of its pixels
    (``cell_points``: averaging is what makes the normals of noisy depth usable), then resized
    bilinearly to ``size``.
    """
    z = _check_depth(depth, camera)
    H, W = z.shape
    g = max(2, size // NORMAL_GRID_DIVISOR)
    P, valid = cell_points(z, camera, min(H, g), min(W, g))
    n = normals_from_points(P, valid)
    return _resize_normals(n, size)
