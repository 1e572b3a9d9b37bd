"""Extent refit of a 9D pose (our addition, for inexact CADs; ``VerifyConfig.extent``).

A CAD that is another instance of the object's category fits the observation only roughly; the
correspondence fit and its refinement then often leave the CAD's box smaller than, or beside, the
observed object. Along the fitted rotation, the observed points span per CAD axis ``k`` the robust
interval ``[lo_k, hi_k]`` (the ``percentile`` and ``100 − percentile`` percentiles of
``Y = R^T (X − t)``, the points in the posed, unscaled CAD axes); the fitted box spans
``[s_k b_min,k, s_k b_max,k]``. The refit makes the box cover both: the new interval is their union,
``s'_k`` its length over the CAD's box side ``b_max,k − b_min,k`` (at most ``max_change`` times and at
least ``1 / max_change`` times ``s_k``), and ``t`` moves so that the box centre is the union's centre.
The rotation is kept. Only growing is allowed because the observed points are a lower bound of the
object's extent (a partly seen object spans less than its box, never more, up to depth noise, which
the percentiles absorb).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import Transform9D


def box_bounds(bounds: np.ndarray) -> np.ndarray:
    """A CAD's box ``[min, max]`` (2,3) float64 (``Mesh.bounds``), checked: InputError unless its
    shape is (2,3) and every side is > 0."""
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or np.any(b[1] - b[0] <= 0):
        raise InputError(f"bounds: expected a (2,3) box [min, max] with sides > 0, got {b.tolist()}")
    return b


def cover_observed_extent(T: Transform9D, X_cam: np.ndarray, bounds: np.ndarray, *, percentile: float,
                          max_change: float) -> Transform9D:
    """The pose ``T`` (``T_cam_from_cad``) with scale and translation refitted so that the CAD's box
    covers the robust extent of the observed points ``X_cam`` (N,3) along its rotation (module doc).

    bounds: (2,3) the CAD's box ``[min, max]`` in its own frame (``Mesh.bounds``); percentile in
    [0, 50); max_change >= 1. Fewer than 2 points leave ``T`` unchanged.
    """
    X = np.asarray(X_cam, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"X_cam: expected an (N,3) array, got shape {X.shape}")
    b = box_bounds(bounds)
    if not 0 <= percentile < 50:
        raise InputError(f"percentile: must lie in [0, 50), got {percentile}")
    if not max_change >= 1:
        raise InputError(f"max_change: must be >= 1, got {max_change}")
    if len(X) < 2:
        return T
    Y = (X - T.t) @ T.R  # R^T (X - t): the points in the posed CAD axes, before the scale
    lo, hi = np.percentile(Y, [percentile, 100.0 - percentile], axis=0)
    a = np.minimum(T.s * b[0], lo)
    z = np.maximum(T.s * b[1], hi)
    s = np.clip((z - a) / (b[1] - b[0]), T.s / max_change, T.s * max_change)
    # the box centre on the union's centre: R^T (t' - t) + s' c = (a + z) / 2
    centre = (b[0] + b[1]) / 2
    return Transform9D(T.R, T.t + T.R @ ((a + z) / 2 - s * centre), s)
