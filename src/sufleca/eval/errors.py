"""Per-instance pose errors and the 20 cm / 20° / 20% correctness test (docs/conventions.md, Error metrics).

All functions are vectorised over N instances. Poses are ``Transform9D`` (``X_to = R diag(s) X_from
+ t``); the errors compare a prediction with the ground truth expressed in the same frames (e.g.
both ``T_cam_from_cad`` or both ``T_scan_from_cad``):

- translation ``‖t − t_gt‖`` in metres;
- rotation ``2·acos|⟨q, q_gt·q_sym⟩|`` in degrees, minimised over the rotations ``q_sym`` of the GT
  CAD's symmetry about its up axis (Scan2CAD's benchmark: ``__SYM_ROTATE_UP_k`` tries k rotations
  by ``2πi/k`` applied in the CAD frame, i.e. ``R_gt · R_up(2πi/k)``; ``_INF`` tries 36);
- scale, by name: ``"scan2cad"`` ``100·|mean_k(s_k/s_gt,k) − 1|`` % (Scan2CAD's benchmark, the
  default) or ``"release"`` ``100·mean_k |s_k/s_gt,k − 1|`` % (the SUFLECA release).

An instance is correct when all three errors are within the thresholds of :class:`AccuracyConfig`.
The comparison is inclusive (``≤``), as in Scan2CAD's and ROCA's evaluators. A missing prediction
(``None``: the aligner returned a failure status) has infinite errors and is never correct.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import ConfigBase
from ..errors import ConfigError, InputError
from ..render.mesh import UP_AXES
from ..types import Transform9D

SYM_NONE = "__SYM_NONE"
SYM_ROTATE_UP_2 = "__SYM_ROTATE_UP_2"
SYM_ROTATE_UP_4 = "__SYM_ROTATE_UP_4"
SYM_ROTATE_UP_INF = "__SYM_ROTATE_UP_INF"
#: Scan2CAD symmetry tags -> number of rotations about the up axis tried (``_INF``: see config).
SYMMETRIES = {SYM_NONE: 1, SYM_ROTATE_UP_2: 2, SYM_ROTATE_UP_4: 4, SYM_ROTATE_UP_INF: 36}
SCALE_ERRORS = ("scan2cad", "release")


@dataclasses.dataclass(frozen=True)
class AccuracyConfig(ConfigBase):
    """Thresholds of the correctness test and the conventions of the errors (docs/conventions.md, Error metrics)."""

    max_translation_m: float = 0.20  # correct when ‖t − t_gt‖ ≤ this (metres)
    max_rotation_deg: float = 20.0  # ... and the symmetric rotation error ≤ this (degrees)
    max_scale_pct: float = 20.0  # ... and the scale error ≤ this (percent)
    scale_error: str = "scan2cad"  # one of SCALE_ERRORS
    up_axis: str = "+y"  # CAD up axis of the symmetries (ShapeNet, glTF: +y)
    inf_symmetry_steps: int = 36  # rotations tried for __SYM_ROTATE_UP_INF (Scan2CAD: 36)

    def __post_init__(self) -> None:
        n = type(self).__name__
        for name in ("max_translation_m", "max_rotation_deg", "max_scale_pct"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not v >= 0:
                raise ConfigError(f"{n}.{name}={v!r}: must be a number >= 0")
        if self.scale_error not in SCALE_ERRORS:
            raise ConfigError(f"{n}.scale_error={self.scale_error!r}: must be one of {SCALE_ERRORS}")
        if self.up_axis not in UP_AXES:
            raise ConfigError(f"{n}.up_axis={self.up_axis!r}: must be one of {sorted(UP_AXES)}")
        if not isinstance(self.inf_symmetry_steps, int) or self.inf_symmetry_steps < 1:
            raise ConfigError(f"{n}.inf_symmetry_steps={self.inf_symmetry_steps!r}: must be an int >= 1")

    @property
    def up(self) -> np.ndarray:
        """(3,) unit up axis in the CAD frame."""
        return np.asarray(UP_AXES[self.up_axis], dtype=np.float64)

    def symmetry_steps(self, symmetry: str | None) -> int:
        """Number of rotations about the up axis tried for a Scan2CAD symmetry tag."""
        k = symmetry_order(symmetry)
        return self.inf_symmetry_steps if symmetry == SYM_ROTATE_UP_INF else k


def symmetry_order(symmetry: str | None) -> int:
    """Rotations about the up axis for a tag of ``SYMMETRIES`` (``None`` = ``__SYM_NONE``)."""
    if symmetry is None:
        return 1
    try:
        return SYMMETRIES[symmetry]
    except (KeyError, TypeError):
        raise InputError(f"symmetry: {symmetry!r} is not one of {sorted(SYMMETRIES)}") from None


@dataclasses.dataclass(frozen=True)
class PoseErrors:
    """Errors of N instances: translation_m, rotation_deg, scale_pct, each (N,) float64.

    ``inf`` marks a missing prediction. ``correct(config)`` applies the thresholds.
    """

    translation_m: np.ndarray
    rotation_deg: np.ndarray
    scale_pct: np.ndarray

    def __len__(self) -> int:
        return int(self.translation_m.shape[0])

    def correct(self, config: AccuracyConfig | None = None) -> np.ndarray:
        """(N,) bool: all three errors within the thresholds (inclusive)."""
        return is_correct(self, config)

    def __getitem__(self, idx: Any) -> PoseErrors:
        return PoseErrors(np.atleast_1d(self.translation_m[idx]), np.atleast_1d(self.rotation_deg[idx]),
                          np.atleast_1d(self.scale_pct[idx]))

    @classmethod
    def concatenate(cls, parts: Sequence[PoseErrors]) -> PoseErrors:
        if not parts:
            z = np.zeros(0)
            return cls(z, z.copy(), z.copy())
        return cls(np.concatenate([p.translation_m for p in parts]),
                   np.concatenate([p.rotation_deg for p in parts]),
                   np.concatenate([p.scale_pct for p in parts]))

    def row(self, i: int) -> dict[str, float | None]:
        """Errors of instance i as JSON-ready floats (``None`` for a missing prediction)."""
        def f(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None
        return {"translation_m": f(self.translation_m[i]), "rotation_deg": f(self.rotation_deg[i]),
                "scale_pct": f(self.scale_pct[i])}


def is_correct(errors: PoseErrors, config: AccuracyConfig | None = None) -> np.ndarray:
    """(N,) bool: ``t ≤ max_translation_m`` and ``r ≤ max_rotation_deg`` and ``s ≤ max_scale_pct``."""
    c = config or AccuracyConfig()
    return ((errors.translation_m <= c.max_translation_m) & (errors.rotation_deg <= c.max_rotation_deg)
            & (errors.scale_pct <= c.max_scale_pct))


def translation_error(t: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """``‖t − t_gt‖`` (N,) in metres for translations t, t_gt (N,3) (or (3,))."""
    t = np.atleast_2d(np.asarray(t, dtype=np.float64))
    t_gt = np.atleast_2d(np.asarray(t_gt, dtype=np.float64))
    _check_shape("t", t, 3)
    _check_shape("t_gt", t_gt, 3)
    return np.linalg.norm(t - t_gt, axis=1)


def scale_error(s: np.ndarray, s_gt: np.ndarray, kind: str = "scan2cad") -> np.ndarray:
    """Scale error (N,) in percent for per-axis scales s, s_gt (N,3) > 0.

    ``"scan2cad"``: ``100·|mean_k(s_k/s_gt,k) − 1|``; ``"release"``: ``100·mean_k |s_k/s_gt,k − 1|``.
    """
    s = np.atleast_2d(np.asarray(s, dtype=np.float64))
    s_gt = np.atleast_2d(np.asarray(s_gt, dtype=np.float64))
    _check_shape("s", s, 3)
    _check_shape("s_gt", s_gt, 3)
    if np.any(s_gt <= 0):
        raise InputError("s_gt: scales must be > 0")
    ratio = s / s_gt
    if kind == "scan2cad":
        return 100.0 * np.abs(ratio.mean(axis=1) - 1.0)
    if kind == "release":
        return 100.0 * np.abs(ratio - 1.0).mean(axis=1)
    raise InputError(f"scale error: {kind!r} is not one of {SCALE_ERRORS}")


def symmetry_rotations(steps: int, up: np.ndarray) -> np.ndarray:
    """(steps,4) unit quaternions (w,x,y,z) of the rotations by ``2πi/steps`` about ``up`` (3,)."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    half = np.pi * np.arange(steps) / steps  # half of 2πi/steps
    return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * up[None]], axis=1)


def rotation_error_deg(R: np.ndarray, R_gt: np.ndarray, symmetry: str | None | Sequence[str | None] = None,
                       config: AccuracyConfig | None = None) -> np.ndarray:
    """Symmetric rotation error (N,) in degrees between rotations R, R_gt (N,3,3) (or (3,3)).

    ``min_i 2·acos|⟨q, q_gt·q_sym,i⟩|`` where ``q_sym,i`` are the rotations of the GT CAD's
    ``symmetry`` (one tag for all, or one per instance) about ``config.up_axis`` in the CAD frame.
    Computed on the relative rotation ``R_gt^T R``: ``⟨q, q_gt·q_sym⟩ = ⟨q_gt^* q, q_sym⟩``.
    """
    c = config or AccuracyConfig()
    R = np.asarray(R, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    if R.ndim == 2:
        R = R[None]
    if R_gt.ndim == 2:
        R_gt = R_gt[None]
    if R.shape[1:] != (3, 3) or R_gt.shape != R.shape:
        raise InputError(f"rotation error: expected R and R_gt of shape (N,3,3), got {R.shape}, {R_gt.shape}")
    n = R.shape[0]
    syms = _per_instance(symmetry, n)
    if n == 0:
        return np.zeros(0)
    R_rel = np.einsum("nji,njk->nik", R_gt, R)  # R_gt^T R
    xyzw = Rotation.from_matrix(R_rel).as_quat()
    q_rel = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)  # (w, x, y, z)
    out = np.zeros(n)
    steps = np.array([c.symmetry_steps(s) for s in syms])
    for k in np.unique(steps):
        sel = steps == k
        out[sel] = _min_angle_to(q_rel[sel], symmetry_rotations(int(k), c.up))
    return out


def _min_angle_to(q: np.ndarray, q_sym: np.ndarray) -> np.ndarray:
    """(n,) min over the (k,4) ``q_sym`` of the angle in degrees of ``q_sym^* q`` for q (n,4).

    ``2·atan2(‖r_xyz‖, |r_w|)`` with ``r = q_sym^* q``: equal to ``2·acos|⟨q, q_sym⟩|`` but accurate
    near 0 as well.
    """
    aw, av = q_sym[None, :, 0], q_sym[None, :, 1:]  # (1,k), (1,k,3)
    bw, bv = q[:, None, 0], q[:, None, 1:]  # (n,1), (n,1,3)
    rw = aw * bw + np.sum(av * bv, axis=-1)  # (n,k)
    rv = aw[..., None] * bv - bw[..., None] * av - np.cross(av, bv)  # (n,k,3)
    ang = 2.0 * np.arctan2(np.linalg.norm(rv, axis=-1), np.abs(rw))
    return np.degrees(ang.min(axis=1))


def pose_errors(pred: Sequence[Transform9D | None] | Transform9D | None,
                gt: Sequence[Transform9D] | Transform9D,
                symmetry: str | None | Sequence[str | None] = None,
                config: AccuracyConfig | None = None) -> PoseErrors:
    """Errors of N predicted poses against N GT poses (same frames); ``None`` predictions get inf.

    ``symmetry``: the GT CAD's Scan2CAD tag, one for all or one per instance.
    """
    c = config or AccuracyConfig()
    preds = [pred] if pred is None or isinstance(pred, Transform9D) else list(pred)
    gts = [gt] if isinstance(gt, Transform9D) else list(gt)
    if len(preds) != len(gts):
        raise InputError(f"pose errors: {len(preds)} predictions but {len(gts)} GT poses")
    n = len(gts)
    syms = _per_instance(symmetry, n)
    te = np.full(n, np.inf)
    re = np.full(n, np.inf)
    se = np.full(n, np.inf)
    ok = np.array([p is not None for p in preds], dtype=bool)
    if ok.any():
        P = [p for p in preds if p is not None]
        G = [g for g, o in zip(gts, ok) if o]
        te[ok] = translation_error(np.stack([p.t for p in P]), np.stack([g.t for g in G]))
        re[ok] = rotation_error_deg(np.stack([p.R for p in P]), np.stack([g.R for g in G]),
                                    [s for s, o in zip(syms, ok) if o], c)
        se[ok] = scale_error(np.stack([p.s for p in P]), np.stack([g.s for g in G]), c.scale_error)
    return PoseErrors(te, re, se)


def _per_instance(symmetry: str | None | Sequence[str | None], n: int) -> list[str | None]:
    if symmetry is None or isinstance(symmetry, str):
        symmetry_order(symmetry)
        return [symmetry] * n
    syms = list(symmetry)
    if len(syms) != n:
        raise InputError(f"symmetry: {len(syms)} tags for {n} instances")
    for s in set(syms):
        symmetry_order(s)
    return syms


def _check_shape(name: str, a: np.ndarray, d: int) -> None:
    if a.ndim != 2 or a.shape[1] != d:
        raise InputError(f"{name}: expected shape (N,{d}), got {a.shape}")
