"""Degradations that turn clean rendered inputs into realistic ones, each with its own parameters
and seed (same inputs, parameters and seed -> same output).

- :func:`degrade_depth` (:class:`MonoDepthConfig`): depth as a monocular estimator gives it: a
  global scale error, a smooth low-frequency multiplicative warp, depth-proportional noise, flying
  pixels at depth discontinuities, and holes.
- :func:`degrade_masks` (:class:`MaskConfig`): imperfect instance masks: erosion or dilation by a
  few pixels, and an occluder box that cuts away one side so that about 67% of the mask remains.
- :func:`pick_inexact_cad` (:class:`InexactCadConfig`): with some probability an instance is given
  another procedural instance of its category as its CAD; the GT pose stays that of the true
  object (the dataset records the substitute in ``mesh_file``).

``DegradeConfig.preset("none" | "mono" | "full")``: "mono" = monocular depth only, "full" = mono +
imperfect masks.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from ..config import ConfigBase
from ..errors import ConfigError, InputError


def _check_range(cls: str, name: str, lo_hi: tuple[float, float], lo: float, hi: float) -> None:
    a, b = lo_hi
    if not (lo <= a <= b <= hi):
        raise ConfigError(f"{cls}.{name}={lo_hi!r}: need {lo} <= min <= max <= {hi}")


@dataclasses.dataclass(frozen=True)
class MonoDepthConfig(ConfigBase):
    """Monocular-like depth error.

    scale_range: global multiplicative scale, drawn log-uniformly in [min, max].
    warp_amplitude: peak relative amplitude of the smooth warp ``1 + a f(u, v)``, f in [-1, 1].
    warp_cells: control grid (columns, rows) of the warp, bicubically upsampled (low frequency).
    noise_std: standard deviation of the per-pixel Gaussian noise relative to the depth.
    edge_threshold: a depth jump (metres) to a 4-neighbour larger than this marks a discontinuity.
    flying_probability: chance that a pixel within ``flying_width`` pixels of a discontinuity takes
        a depth between the near and the far side (linearly mixed, uniform weight).
    hole_rate: mean number of elliptic holes (depth 0) per image (Poisson).
    hole_radius_px: (min, max) semi-axis of a hole, pixels.
    """

    scale_range: tuple[float, float] = (0.9, 1.1)
    warp_amplitude: float = 0.05
    warp_cells: tuple[int, int] = (4, 3)
    noise_std: float = 0.01
    edge_threshold: float = 0.1
    flying_probability: float = 0.5
    flying_width: int = 1
    hole_rate: float = 2.0
    hole_radius_px: tuple[float, float] = (4.0, 20.0)

    def __post_init__(self) -> None:
        _check_range("MonoDepthConfig", "scale_range", self.scale_range, 1e-3, 1e3)
        _check_range("MonoDepthConfig", "hole_radius_px", self.hole_radius_px, 0.5, 1e4)
        for name in ("warp_amplitude", "noise_std", "flying_probability"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ConfigError(f"MonoDepthConfig.{name}={v!r}: must lie in [0, 1]")
        if self.edge_threshold <= 0 or self.hole_rate < 0 or self.flying_width < 1:
            raise ConfigError("MonoDepthConfig: need edge_threshold > 0, hole_rate >= 0, flying_width >= 1")
        if len(self.warp_cells) != 2 or min(self.warp_cells) < 1:
            raise ConfigError(f"MonoDepthConfig.warp_cells={self.warp_cells!r}: two integers >= 1")


@dataclasses.dataclass(frozen=True)
class MaskConfig(ConfigBase):
    """Imperfect instance masks.

    erode_probability / dilate_probability: chance that a mask is eroded / dilated (else neither).
    radius_px: (min, max) integer radius of the erosion or dilation (disc structuring element).
    occluder_probability: chance that an occluder box cuts away one side of the mask.
    occluder_keep: fraction of the mask the occluder leaves (about 67%).
    min_pixels: masks smaller than this are left unchanged (an erosion would erase them).
    """

    erode_probability: float = 0.35
    dilate_probability: float = 0.35
    radius_px: tuple[int, int] = (1, 4)
    occluder_probability: float = 0.3
    occluder_keep: float = 0.67
    min_pixels: int = 50

    def __post_init__(self) -> None:
        for name in ("erode_probability", "dilate_probability", "occluder_probability"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ConfigError(f"MaskConfig.{name}={v!r}: must lie in [0, 1]")
        if self.erode_probability + self.dilate_probability > 1:
            raise ConfigError("MaskConfig: erode_probability + dilate_probability must be <= 1")
        _check_range("MaskConfig", "radius_px", self.radius_px, 0, 1000)
        if not 0 < self.occluder_keep < 1:
            raise ConfigError(f"MaskConfig.occluder_keep={self.occluder_keep!r}: must lie in (0, 1)")


@dataclasses.dataclass(frozen=True)
class InexactCadConfig(ConfigBase):
    """probability: chance that an instance's CAD is replaced by another procedural instance of its
    category (different shape seed, same split seed range)."""

    probability: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.probability <= 1:
            raise ConfigError(f"InexactCadConfig.probability={self.probability!r}: must lie in [0, 1]")


@dataclasses.dataclass(frozen=True)
class DegradeConfig(ConfigBase):
    """Which degradations a split gets: ``depth`` / ``masks`` (disabled when ``enabled`` is False)."""

    depth_enabled: bool = False
    depth: MonoDepthConfig = dataclasses.field(default_factory=MonoDepthConfig)
    masks_enabled: bool = False
    masks: MaskConfig = dataclasses.field(default_factory=MaskConfig)
    inexact_cad: InexactCadConfig = dataclasses.field(default_factory=InexactCadConfig)

    PRESETS = ("none", "mono", "full")

    @classmethod
    def preset(cls, name: str, inexact_cad: float = 0.0) -> DegradeConfig:
        """"none", "mono" (monocular depth) or "full" (mono + imperfect masks)."""
        if name not in cls.PRESETS:
            raise ConfigError(f"degrade preset {name!r} not in {cls.PRESETS}")
        return cls(depth_enabled=name in ("mono", "full"), masks_enabled=name == "full",
                   inexact_cad=InexactCadConfig(probability=float(inexact_cad)))


def _rng(seed: int | np.random.SeedSequence, tag: int) -> np.random.Generator:
    if isinstance(seed, np.random.SeedSequence):
        return np.random.default_rng(np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, tag)))
    return np.random.default_rng([int(seed), tag])


def _catmull_rom_weights(n_out: int, n_ctrl: int) -> np.ndarray:
    """(n_out, n_ctrl) weights interpolating n_ctrl control values at n_out evenly spaced samples
    spanning them (Catmull-Rom, end points clamped)."""
    x = np.linspace(0, n_ctrl - 1, n_out)
    i = np.clip(np.floor(x).astype(int), 0, max(n_ctrl - 2, 0))
    t = x - i
    w = np.stack([(-t ** 3 + 2 * t ** 2 - t) / 2, (3 * t ** 3 - 5 * t ** 2 + 2) / 2,
                  (-3 * t ** 3 + 4 * t ** 2 + t) / 2, (t ** 3 - t ** 2) / 2], axis=1)
    M = np.zeros((n_out, n_ctrl))
    rows = np.arange(n_out)
    for k in range(4):  # one column per row in each pass, so += accumulates the clamped ends
        M[rows, np.clip(i - 1 + k, 0, n_ctrl - 1)] += w[:, k]
    return M


def smooth_field(shape: tuple[int, int], cells: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H,W) float64 smooth random field in [-1, 1]: a (rows+1, cols+1) uniform random grid
    interpolated with Catmull-Rom splines along both axes, rescaled to a peak magnitude of 1."""
    H, W = shape
    cols, rows = cells
    grid = rng.uniform(-1, 1, (rows + 1, cols + 1))
    # (H, rows+1) x (rows+1, W) as a sum of outer products: no BLAS threads for a tiny inner dimension
    col_part = grid @ _catmull_rom_weights(W, cols + 1).T  # (rows+1, W)
    field = np.einsum("ik,kj->ij", _catmull_rom_weights(H, rows + 1), col_part, optimize=False)
    peak = np.abs(field).max()
    return field / peak if peak > 0 else field


def depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """(H,W) bool: valid pixels with a depth jump above ``threshold`` to a valid 4-neighbour, or
    next to an invalid (0) pixel."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    edge = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        diff = np.abs(np.diff(d, axis=axis))
        both = np.logical_and(np.take(valid, range(d.shape[axis] - 1), axis),
                              np.take(valid, range(1, d.shape[axis]), axis))
        one = np.logical_xor(np.take(valid, range(d.shape[axis] - 1), axis),
                             np.take(valid, range(1, d.shape[axis]), axis))
        jump = (both & (diff > threshold)) | one
        sl_a = [slice(None)] * 2
        sl_b = [slice(None)] * 2
        sl_a[axis] = slice(0, -1)
        sl_b[axis] = slice(1, None)
        edge[tuple(sl_a)] |= jump
        edge[tuple(sl_b)] |= jump
    return edge & valid


def degrade_depth(depth: np.ndarray, cfg: MonoDepthConfig, seed: int | np.random.SeedSequence) -> np.ndarray:
    """A monocular-like version of clean metric ``depth`` (H,W) float32, 0 = invalid.

    ``d' = s (1 + a f) d (1 + noise)``; flying pixels near discontinuities take
    ``d_near + w (d_far - d_near)``, w ~ U(0, 1), from the clean 3x3 neighbourhood; holes are 0.
    Pixels invalid in the input stay 0. Returns (H,W) float32.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"depth: expected (H,W), got {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0.0)
    H, W = d.shape
    rng = _rng(seed, 0xD3)
    out = d.copy()
    # flying pixels (from the clean geometry), decided for the pixels near discontinuities only
    if cfg.flying_probability > 0:
        edge = depth_edges(d, cfg.edge_threshold)
        if cfg.flying_width > 1:
            edge = ndimage.binary_dilation(edge, iterations=cfg.flying_width - 1) & valid
        ey, ex = np.nonzero(edge)
        fly = rng.uniform(size=ey.size) < cfg.flying_probability
        ey, ex = ey[fly], ex[fly]
        if ey.size:
            # clean depths of the 3x3 neighbourhoods: the near side (valid minimum) and the far side
            dy, dx = np.mgrid[-1:2, -1:2]
            ny = np.clip(ey[:, None] + dy.ravel(), 0, H - 1)
            nx = np.clip(ex[:, None] + dx.ravel(), 0, W - 1)
            nb = d[ny, nx]
            near = np.where(nb > 0, nb, np.inf).min(1)
            far = nb.max(1)
            w = rng.uniform(size=ey.size)
            out[ey, ex] = near + w * (far - near)
    lo, hi = cfg.scale_range
    scale = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    gain = (scale * (1.0 + cfg.warp_amplitude * smooth_field((H, W), cfg.warp_cells, rng))).astype(np.float32)
    noise = rng.standard_normal((H, W), dtype=np.float32)
    noise *= np.float32(cfg.noise_std)
    noise += np.float32(1.0)
    np.maximum(noise, np.float32(0.05), out=noise)
    out = out.astype(np.float32) * gain * noise
    # holes
    n_holes = int(rng.poisson(cfg.hole_rate))
    if n_holes:
        yy, xx = np.mgrid[0:H, 0:W]
        for _ in range(n_holes):
            cx, cy = rng.uniform(0, W), rng.uniform(0, H)
            ax, ay = rng.uniform(*cfg.hole_radius_px, size=2)
            ang = rng.uniform(0, np.pi)
            c, s = math.cos(ang), math.sin(ang)
            x0, x1 = int(max(cx - max(ax, ay) - 1, 0)), int(min(cx + max(ax, ay) + 2, W))
            y0, y1 = int(max(cy - max(ax, ay) - 1, 0)), int(min(cy + max(ax, ay) + 2, H))
            dx, dy = xx[y0:y1, x0:x1] - cx, yy[y0:y1, x0:x1] - cy
            inside = ((dx * c + dy * s) / ax) ** 2 + ((-dx * s + dy * c) / ay) ** 2 <= 1
            out[y0:y1, x0:x1][inside] = 0.0
    out[~valid] = 0.0
    return out


def _disc(radius: int) -> np.ndarray:
    r = int(radius)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return xx * xx + yy * yy <= r * r + 0.5


def occlude_mask(mask: np.ndarray, keep: float, side: str) -> np.ndarray:
    """Cut ``mask`` (H,W) bool with an occluder box entering from ``side`` ("left", "right",
    "top", "bottom") across the mask's bounding box, leaving the ``keep`` fraction of its pixels
    (to within one row or column)."""
    m = np.asarray(mask, dtype=bool)
    if side not in ("left", "right", "top", "bottom"):
        raise InputError(f"occluder side {side!r} not in ('left', 'right', 'top', 'bottom')")
    total = int(m.sum())
    if total == 0:
        return m.copy()
    axis = 1 if side in ("left", "right") else 0
    counts = m.sum(axis=1 - axis)  # pixels per column (axis 1) or per row (axis 0)
    if side in ("right", "bottom"):
        counts = counts[::-1]
    cum = np.cumsum(counts)
    # occlude the first k lines from that side, k chosen so the kept fraction is closest to ``keep``
    kept = 1.0 - cum / total
    k = int(np.argmin(np.abs(kept - keep))) + 1
    out = m.copy()
    n = m.shape[axis]
    sl = slice(0, k) if side in ("left", "top") else slice(n - k, n)
    if axis == 1:
        out[:, sl] = False
    else:
        out[sl, :] = False
    return out


def degrade_masks(instance: np.ndarray, depth: np.ndarray, cfg: MaskConfig,
                  seed: int | np.random.SeedSequence) -> np.ndarray:
    """Imperfect masks from the true instance map (H,W) int (0 = none).

    Each instance (in increasing id order for the random draws) is eroded or dilated by a disc of
    a random radius, then possibly cut by an occluder box; the degraded masks are painted far to
    near (median ``depth`` of the instance), so a nearer instance wins where dilated masks
    overlap. Returns (H,W) int32.
    """
    inst = np.asarray(instance)
    if inst.ndim != 2:
        raise InputError(f"instance map: expected (H,W), got {inst.shape}")
    d = np.asarray(depth, dtype=np.float64)
    rng = _rng(seed, 0x3A5)
    ids = [int(i) for i in np.flatnonzero(np.bincount(inst.ravel())) if i != 0] if inst.size and inst.min() >= 0 \
        else [int(i) for i in np.unique(inst) if i != 0]
    degraded: dict[int, tuple[int, int, np.ndarray]] = {}
    order: list[tuple[float, int]] = []
    H, W = inst.shape
    for i in ids:
        u_op, u_occ = rng.uniform(), rng.uniform()
        radius = int(rng.integers(cfg.radius_px[0], cfg.radius_px[1] + 1))
        side = ("left", "right", "top", "bottom")[int(rng.integers(4))]
        # work in the mask's bounding box grown by the radius (same result, much cheaper)
        rr, cc = np.nonzero(inst == i)
        pad = radius + 1
        y0, y1 = max(rr.min() - pad, 0), min(rr.max() + pad + 1, H)
        x0, x1 = max(cc.min() - pad, 0), min(cc.max() + pad + 1, W)
        m = inst[y0:y1, x0:x1] == i
        if rr.size >= cfg.min_pixels:
            if u_op < cfg.erode_probability and radius > 0:
                m = ndimage.binary_erosion(m, structure=_disc(radius))
            elif u_op < cfg.erode_probability + cfg.dilate_probability and radius > 0:
                m = ndimage.binary_dilation(m, structure=_disc(radius))
            if u_occ < cfg.occluder_probability:
                m = occlude_mask(m, cfg.occluder_keep, side)
        degraded[i] = (y0, x0, m)
        z = d[rr, cc]
        z = z[z > 0]
        order.append((-(float(np.median(z)) if z.size else 0.0), i))
    out = np.zeros(inst.shape, dtype=np.int32)
    for _, i in sorted(order):  # far first
        y0, x0, m = degraded[i]
        out[y0:y0 + m.shape[0], x0:x0 + m.shape[1]][m] = i
    return out


def pick_inexact_cad(rng: np.random.Generator, true_seed: int, seed_range: tuple[int, int],
                     cfg: InexactCadConfig) -> int | None:
    """With probability ``cfg.probability`` a shape seed in ``[lo, hi)`` other than ``true_seed``
    (the substitute CAD's seed), else ``None``. Draws from ``rng`` whatever the outcome."""
    lo, hi = seed_range
    if hi - lo < 2:
        raise InputError(f"seed range {seed_range!r} too small to pick another instance")
    u = rng.uniform()
    other = int(rng.integers(lo, hi - 1))
    if other >= true_seed:
        other += 1
    return other if u < cfg.probability else None
