"""The surface an object rests on, and its box set down on it (our addition, ``VerifyConfig.support``).

Furniture stands on something: the floor, or a desk for a display. With the scene's up direction
known (``Observation.up_cam``, or estimated, ``geometry.gravity``), the height of that surface
can be read from the depth map around the object, and it fixes the one coordinate a fit of another
shape is worst at: where the box's bottom is (a substitute CAD of another height, or a fit that
slid along the object, puts it anywhere within a few decimetres).

``support_height``: heights are ``X · up`` (metres, camera frame). The object's lifted points give
its lowest seen height ``h_low`` (the ``low_percentile`` percentile) and its footprint (the
horizontal median ``c`` and the ``95``-th percentile ``r`` of the horizontal distances to it).
Every ``stride``-th pixel of the depth map outside the mask within ``radius_factor · r +
radius_margin`` of ``c`` horizontally and between ``h_low − max_drop`` and ``h_low + max_rise``
is a candidate. A horizontal surface piles its candidates into a few heights: their histogram
(``bin_m`` bins, summed over three adjacent bins) is searched from the top down for the first
window holding at least ``min_points`` candidates and ``min_peak_ratio`` times the mean window
count; the support is the median height of that window's candidates. None when no window passes
(no floor seen around the object, or only walls).

``rest_on_support``: a box tilted by at most ``max_tilt_deg`` from up whose bottom lies within
``max_snap`` of the support is set down on it. ``mode`` "shift" moves it along up; "stretch"
keeps its top and moves only its bottom (per-axis scale along the CAD's up axis, within
``max_change``); "auto" stretches when the object's top is seen at the box's top (its
``100 − low_percentile`` percentile height within ``top_tolerance`` of it) and shifts otherwise.
"""

from __future__ import annotations

import numpy as np

from ..config import SUPPORT_MODES
from ..errors import InputError
from ..types import Camera, Transform9D
from .camera import lift_pixels
from .extent import box_bounds
from .gravity import tilt_deg


def _unit(name: str, v: np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
    if not (np.isfinite(n) and n > 0):
        raise InputError(f"{name}: expected a finite non-zero 3-vector, got {np.asarray(v).tolist()}")
    return a / n


def support_height(depth: np.ndarray, camera: Camera, mask: np.ndarray, X_obj_cam: np.ndarray, up_cam: np.ndarray,
                   *, stride: int = 4, low_percentile: float = 2.0, radius_factor: float = 1.5,
                   radius_margin: float = 0.3, max_drop: float = 0.5, max_rise: float = 0.05, bin_m: float = 0.02,
                   min_points: int = 40, min_peak_ratio: float = 3.0) -> float | None:
    """The height (metres along ``up_cam``, camera frame) of the surface under the object, or None
    (module doc). depth (H,W) metres, 0 = invalid; mask (H,W) bool, the object's pixels; X_obj_cam
    (N,3) its lifted points; up_cam (3,) the scene's up in the camera frame."""
    D = np.asarray(depth)
    M = np.asarray(mask, dtype=bool)
    if D.shape != (camera.height, camera.width) or M.shape != D.shape:
        raise InputError(f"support: depth {D.shape} and mask {M.shape} must both be "
                         f"({camera.height}, {camera.width})")
    X = np.asarray(X_obj_cam, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"X_obj_cam: expected an (N,3) array, got shape {X.shape}")
    up = _unit("up_cam", up_cam)
    if len(X) < 10:
        return None
    h_obj = X @ up
    h_low = float(np.percentile(h_obj, low_percentile))
    flat = X - h_obj[:, None] * up
    c = np.median(flat, axis=0)
    r = float(np.percentile(np.linalg.norm(flat - c, axis=1), 95))
    v, u = np.mgrid[0:D.shape[0]:stride, 0:D.shape[1]:stride]
    z = D[v, u].astype(np.float64)
    keep = (z > 0) & np.isfinite(z) & ~M[v, u]
    P = lift_pixels(u[keep], v[keep], z[keep], camera)
    h = P @ up
    d = np.linalg.norm(P - h[:, None] * up - c, axis=1)
    lo, hi = h_low - max_drop, h_low + max_rise
    h = h[(d <= radius_factor * r + radius_margin) & (h >= lo) & (h <= hi)]
    n_bins = max(int(np.ceil((hi - lo) / bin_m)), 3)
    counts, edges = np.histogram(h, bins=n_bins, range=(lo, hi))
    window = np.convolve(counts, np.ones(3, dtype=np.int64), mode="same")
    need = max(float(min_points), min_peak_ratio * float(window.mean()))
    for b in range(n_bins - 1, -1, -1):  # the highest surface first: an object rests on the first one below it
        if window[b] >= need and window[b] >= window[max(b - 1, 0)] and window[b] >= window[min(b + 1, n_bins - 1)]:
            a, z_ = edges[max(b - 1, 0)], edges[min(b + 2, n_bins)]
            return float(np.median(h[(h >= a) & (h <= z_)]))
    return None


def rest_on_support(T: Transform9D, bounds: np.ndarray, up_cad: np.ndarray, up_cam: np.ndarray, h_support: float,
                    *, X_obj_cam: np.ndarray, mode: str = "auto", max_snap: float = 0.3, max_tilt_deg: float = 15.0,
                    max_change: float = 1.5, low_percentile: float = 2.0, top_tolerance: float = 0.05) -> Transform9D:
    """``T`` (``T_cam_from_cad``) with its box's bottom set on the support at height ``h_support``
    (module doc); unchanged when the box is tilted by more than ``max_tilt_deg`` or its bottom is
    farther than ``max_snap`` from the support. bounds (2,3) the CAD's box; up_cad (3,) its up axis,
    one of ±x, ±y, ±z; up_cam (3,) the scene's up; X_obj_cam (N,3) the object's lifted points."""
    if mode not in SUPPORT_MODES:
        raise InputError(f"mode: {mode!r} is not one of {SUPPORT_MODES}")
    b = box_bounds(bounds)
    ua = _unit("up_cad", up_cad)
    k = int(np.argmax(np.abs(ua)))
    if abs(abs(ua[k]) - 1.0) > 1e-9:
        raise InputError(f"up_cad: must be one of the CAD axes, got {ua.tolist()}")
    up = _unit("up_cam", up_cam)
    if tilt_deg(T, ua, up) > max_tilt_deg:
        return T
    axis_cam = T.R[:, k] * np.sign(ua[k])  # the posed CAD up axis
    # bottom and top faces along the CAD's up axis, as CAD coordinates of axis k
    y_bottom, y_top = (b[0, k], b[1, k]) if ua[k] > 0 else (b[1, k], b[0, k])
    centre = (b[0] + b[1]) / 2
    def height(y: float, s_k: float) -> float:
        p = centre.copy()
        p[k] = y
        s = T.s.copy()
        s[k] = s_k
        return float((T.R @ (s * p) + T.t) @ up)
    bottom = height(y_bottom, T.s[k])
    gap = h_support - bottom  # > 0: the box sinks below the support
    if not abs(gap) <= max_snap:
        return T
    top = height(y_top, T.s[k])
    stretch = mode == "stretch"
    if mode == "auto":
        X = np.asarray(X_obj_cam, dtype=np.float64)
        seen_top = float(np.percentile(X @ up, 100.0 - low_percentile)) if len(X) else -np.inf
        stretch = abs(seen_top - top) <= top_tolerance
    if not stretch:
        return Transform9D(T.R, T.t + gap * up, T.s)
    # keep the top: the box's height becomes top - h_support along up, through the scale of axis k
    cos = float(axis_cam @ up)
    new_height = (top - h_support) / cos  # along the posed axis
    s = T.s.copy()
    s[k] = float(np.clip(new_height / (b[1, k] - b[0, k]), T.s[k] / max_change, T.s[k] * max_change))
    # the top face stays where it was: t' = t + R e_k (s_k - s'_k) y_top
    t = T.t + T.R[:, k] * (T.s[k] - s[k]) * y_top
    return Transform9D(T.R, t, s)
