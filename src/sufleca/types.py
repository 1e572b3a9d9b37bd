"""Typed values passed between stages (docs/formats.md).

Conventions: column vectors; ``X_cam = R @ diag(s) @ X_cad + t``; metres; camera frame x right,
y down, z forward (OpenCV); pixel centres at integer coordinates.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Protocol

import numpy as np

from .errors import InputError


def _as_array(name: str, value: Any, shape: tuple[int | None, ...], dtype=np.float64) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise InputError(f"{name}: contains NaN or inf")
    return arr


def _is_rotation(rows: list[list[float]], atol: float = 1e-5) -> bool:
    """Whether the 3x3 ``rows`` (finite floats) make a rotation: every entry of R R^T within
    ``atol`` of the identity (as ``np.allclose(R @ R.T, I, atol=atol)``, whose relative term is 0
    off the diagonal and 1e-5 on it) and det R >= 0."""
    (a, b, c), (d, e, f), (g, h, i) = rows
    tol_diag = atol + 1e-5
    if abs(a * a + b * b + c * c - 1.0) > tol_diag or abs(d * d + e * e + f * f - 1.0) > tol_diag \
            or abs(g * g + h * h + i * i - 1.0) > tol_diag:
        return False
    if abs(a * d + b * e + c * f) > atol or abs(a * g + b * h + c * i) > atol or abs(d * g + e * h + f * i) > atol:
        return False
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) >= 0


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics of an image ``width`` x ``height`` (OpenCV convention).

    A pixel (u, v) with depth z lifts to ``((u - cx) z / fx, (v - cy) z / fy, z)``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    # a crop's camera (``cropped``) may have its principal point outside its own image
    principal_point_inside: bool = dataclasses.field(default=True, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(float(v)):
                raise InputError(f"intrinsics: {name}={v!r} is not a finite number")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"intrinsics: focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 1 or self.height < 1:
            raise InputError(f"intrinsics: image size must be positive integers, got {self.width}x{self.height}")
        if self.principal_point_inside and not (0 <= self.cx <= self.width - 1 and 0 <= self.cy <= self.height - 1):
            raise InputError(
                f"intrinsics: principal point ({self.cx}, {self.cy}) lies outside the "
                f"{self.width}x{self.height} image"
            )
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @classmethod
    def from_K(cls, K: Any, width: int, height: int, *, source: str | None = None) -> Camera:
        """The camera of a 3x3 ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

        A K this camera cannot represent is refused with an ``InputError`` naming the value (and
        ``source``, the file it came from, when given): skew ``|K[0,1]| > 1e-6 fx``,
        ``|K[1,0]| > 1e-6 fy``, or a last row that is not (0, 0, 1) within 1e-9 (a scaled K too);
        the ``Camera`` checks (focal lengths, principal point) name ``source`` as well.
        """
        where = f"intrinsics: {source}: K" if source is not None else "intrinsics: K"
        K = _as_array(where, K, (3, 3))
        if abs(K[0, 1]) > 1e-6 * abs(K[0, 0]):
            raise InputError(f"{where}[0][1] (skew) = {K[0, 1]:.6g}, but only zero skew is supported "
                             f"(|K[0][1]| <= 1e-6 fx = {1e-6 * abs(K[0, 0]):.3g})")
        if abs(K[1, 0]) > 1e-6 * abs(K[1, 1]):
            raise InputError(f"{where}[1][0] = {K[1, 0]:.6g}, must be 0")
        if np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-9:
            raise InputError(f"{where} last row = ({K[2, 0]:.6g}, {K[2, 1]:.6g}, {K[2, 2]:.6g}), must be (0, 0, 1)")
        try:
            return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        except InputError as exc:  # a focal length or principal point refused: name the file too
            if source is None:
                raise
            raise InputError(str(exc).replace("intrinsics: ", f"intrinsics: {source}: ", 1)) from None

    @classmethod
    def from_fov(cls, fov_y_deg: float, width: int, height: int) -> Camera:
        """Square pixels, principal point at the image centre, vertical field of view in degrees."""
        f = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for the image resized to ``width`` x ``height`` (per-axis scale).

        Pixel centres map as ``u' = (u + 0.5) * width / self.width - 0.5``.
        """
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                      width, height)

    def cropped(self, x0: float, y0: float, side: float, size: int) -> Camera:
        """The camera of the ``side`` x ``side`` window at (x0, y0) of this image resampled to
        ``size`` x ``size`` pixels (same rays; pixel centres stay at integer coordinates); its
        principal point may lie outside the crop."""
        k = size / side
        return Camera(self.fx * k, self.fy * k, (self.cx - x0 + 0.5) * k - 0.5, (self.cy - y0 + 0.5) * k - 0.5,
                      size, size, principal_point_inside=False)

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Transform9D:
    """``X_to = R @ (s * X_from) + t``: rotation (3,3), translation (3,), per-axis scale (3,) > 0.

    Name instances by their frames, e.g. ``T_cam_from_cad``. Use ``Transform9D.identity()`` and
    ``Transform9D.rigid(R, t)`` for the common cases. The inverse and composition of anisotropic
    transforms are in general not of this form: see ``geometry.transforms``.
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray

    def __post_init__(self) -> None:
        # Made thousands of times per instance (every RANSAC refit and turned hypothesis): the
        # checks run on Python floats, which costs a tenth of the same checks in numpy.
        R = _as_array("R", self.R, (3, 3))
        t = _as_array("t", self.t, (3,))
        s = _as_array("s", self.s, (3,))
        s0, s1, s2 = s.tolist()
        if not (s0 > 0 and s1 > 0 and s2 > 0):
            raise InputError(f"s: scales must be > 0, got {[s0, s1, s2]}")
        if not _is_rotation(R.tolist()):
            raise InputError("R: not a rotation matrix (R R^T != I or det < 0)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "s", s)

    @classmethod
    def identity(cls) -> Transform9D:
        return cls(np.eye(3), np.zeros(3), np.ones(3))

    @classmethod
    def rigid(cls, R: Any, t: Any) -> Transform9D:
        return cls(np.asarray(R, float), np.asarray(t, float), np.ones(3))

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Map points (N,3) -> (N,3): ``(R @ (s * X).T).T + t``."""
        X = np.asarray(X, dtype=np.float64)
        return (X * self.s) @ self.R.T + self.t

    def linear(self) -> np.ndarray:
        """The 3x3 ``R @ diag(s)``."""
        return self.R * self.s[None, :]

    def matrix(self) -> np.ndarray:
        """4x4 ``[R diag(s) | t; 0 0 0 1]``."""
        M = np.eye(4)
        M[:3, :3] = self.linear()
        M[:3, 3] = self.t
        return M

    def to_dict(self) -> dict[str, Any]:
        return {"R": self.R.tolist(), "t": self.t.tolist(), "s": self.s.tolist()}


@dataclasses.dataclass(frozen=True)
class Observation:
    """One image with one instance to align.

    image: (H,W,3) uint8 RGB; depth: (H,W) float32 metres, 0 = invalid; mask: (H,W) bool;
    camera: intrinsics of this image size. ``detection_score`` is an optional upstream confidence.
    up_cam: optional (3,) direction against gravity in the camera frame (from a camera pose or an
    IMU), used by the upright prior of render-and-compare verification; normalised on creation.
    """

    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    camera: Camera
    detection_score: float = 1.0
    up_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(f"image: expected HxWx3 uint8, got shape {img.shape} dtype {img.dtype}")
        H, W = img.shape[:2]
        if (W, H) != (self.camera.width, self.camera.height):
            raise InputError(f"intrinsics: size {self.camera.width}x{self.camera.height} does not match "
                             f"the image {W}x{H}")
        depth = np.asarray(self.depth, dtype=np.float32)
        if depth.shape != (H, W):
            raise InputError(f"depth: shape {depth.shape} does not match the image {(H, W)}")
        mask = np.asarray(self.mask)
        if mask.shape != (H, W):
            raise InputError(f"mask: shape {mask.shape} does not match the image {(H, W)}")
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        object.__setattr__(self, "image", img)
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "mask", mask.astype(bool))
        if self.up_cam is not None:
            up = np.asarray(self.up_cam, dtype=np.float64)
            if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-9:
                raise InputError(f"up_cam: expected a finite non-zero (3,) vector, got {self.up_cam!r}")
            object.__setattr__(self, "up_cam", up / np.linalg.norm(up))


@dataclasses.dataclass(frozen=True)
class Correspondences:
    """Matches between target (camera-frame) and source (CAD-frame) points.

    q_cam: (N,3) target points; p_cad: (N,3) source points; weights: (N,) similarities;
    target_idx / source_idx: (N,) indices into the arrays they were matched from.
    """

    q_cam: np.ndarray
    p_cad: np.ndarray
    weights: np.ndarray
    target_idx: np.ndarray
    source_idx: np.ndarray

    def __len__(self) -> int:
        return int(self.q_cam.shape[0])

    def subset(self, keep: np.ndarray) -> Correspondences:
        """The correspondences selected by an index or boolean array."""
        return Correspondences(self.q_cam[keep], self.p_cad[keep], self.weights[keep],
                               self.target_idx[keep], self.source_idx[keep])

    @classmethod
    def empty(cls) -> Correspondences:
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, dtype=np.int64)
        return cls(z3, z3.copy(), np.zeros(0), zi, zi.copy())


def json_safe(value: Any) -> Any:
    """``value`` with NumPy scalars/arrays as Python numbers/lists and NaN/±inf as ``None``, so that
    strict JSON (``allow_nan=False``) can hold it; dicts, lists and tuples are converted deeply."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


STATUSES = ("ok", "insufficient_observation", "scale_out_of_range", "too_few_matches", "ransac_failed")
TIMING_KEYS = ("featurize", "render_select", "match", "filter", "ransac", "verify", "total")


class VerificationOutcome(Protocol):
    """What a verification mode chose (``verification.verify``, docs/method.md step 10): the
    render-and-compare ``verification.RenderOutcome`` or the point-agreement
    ``verification.PointsOutcome``. Later stages read it by these attributes; the two methods give
    what it adds to ``result.json`` (``AlignmentResult.to_dict``)."""

    @property
    def mode(self) -> str:
        """``VerifyConfig.mode`` of the stage that made it: "render" or "points"."""
        ...

    @property
    def view(self) -> int | None:
        """The pool view whose correspondence fit the chosen pose came from (None: no fit succeeded)."""
        ...

    @property
    def T_cam_from_cad(self) -> Transform9D | None:
        """The chosen pose (turned and/or refined), None when no fit succeeded."""
        ...

    @property
    def confident(self) -> bool | None:
        """Whether the chosen pose explains the observation; None when the mode does not say."""
        ...

    @property
    def choice_score(self) -> float | None:
        """The score that ranks candidate CADs (``pipeline.candidate_score``), None when undefined."""
        ...

    def json_block(self) -> dict[str, Any] | None:
        """``result.json``'s top-level ``verification`` object (None when the mode writes none)."""
        ...

    def json_diagnostics(self) -> dict[str, Any]:
        """The entries the mode adds to ``result.json``'s ``diagnostics`` (JSON-ready)."""
        ...


@dataclasses.dataclass(frozen=True)
class AlignmentArtifacts:
    """The arrays of an alignment, kept in memory for pictures and analysis (never in ``result.json``).

    X_cam: (M,3) every lifted, cleaned point of the instance, camera frame, metres;
    correspondences: the filtered matches that entered RANSAC (``q_cam`` camera frame, ``p_cad``
    CAD frame) of the fit the pose came from; inliers: (len(correspondences),) bool, its inliers.
    """

    X_cam: np.ndarray
    correspondences: Correspondences
    inliers: np.ndarray


@dataclasses.dataclass(frozen=True)
class ResizeNote:
    """A frame beyond ``AlignerConfig.max_pixels`` was aligned at ``to`` (W', H') instead of
    ``size`` (W, H); pixel counts in the diagnostics are at ``to``."""

    size: tuple[int, int]
    to: tuple[int, int]
    max_pixels: int

    def to_dict(self) -> dict[str, Any]:
        """``{"from": [W, H], "to": [W', H'], "max_pixels": N}`` (``diagnostics.resized``)."""
        return {"from": list(self.size), "to": list(self.to), "max_pixels": int(self.max_pixels)}


@dataclasses.dataclass
class AlignmentResult:
    """The result of aligning one instance (docs/formats.md); ``to_dict`` is ``result.json``'s schema.

    ``R``, ``t``, ``s`` are ``None`` unless status is "ok". ``fit_score`` is log det of the
    Fisher information of the fit (docs/method.md step 9), ``None`` when undefined. ``diagnostics`` holds
    per-stage facts (matcher, filter, view scores, clique size, RANSAC iterations, ...), JSON-ready
    (entries of other types are left out of ``result.json``). ``uncertainty`` is the
    ``PoseUncertainty`` (9x9 covariance and per-parameter standard deviations) of the
    correspondence fit the pose came from, ``None`` when the fit failed or is degenerate.
    ``verification`` is the typed outcome of verification (step 10; None without it, or when no
    fit succeeded in render mode): ``confident``, ``result.json``'s ``verification`` block and its
    entries in ``diagnostics`` come from it. ``artifacts`` holds the arrays of an ``ok`` result
    (lifted points, correspondences, inliers; None otherwise). ``resized`` says the frame was
    aligned at a reduced resolution (None when it was not).
    """

    status: str
    T_cam_from_cad: Transform9D | None = None
    fit_score: float | None = None
    view: int | None = None
    n_correspondences: int = 0
    n_inliers: int = 0
    timings_ms: dict[str, float] = dataclasses.field(default_factory=dict)
    config_hash: str = ""
    message: str = ""
    diagnostics: dict[str, Any] = dataclasses.field(default_factory=dict)
    uncertainty: Any = None  # geometry.fit_score.PoseUncertainty of the correspondence fit, or None
    verification: VerificationOutcome | None = None
    artifacts: AlignmentArtifacts | None = dataclasses.field(default=None, repr=False, compare=False)
    resized: ResizeNote | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status {self.status!r} not in {STATUSES}")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def confident(self) -> bool | None:
        """Whether render-and-compare found the pose explains the observation (``verification``'s
        documented thresholds); False for a failed alignment; None when it was not verified that way."""
        if not self.ok:
            return False
        return None if self.verification is None else self.verification.confident

    def to_dict(self) -> dict[str, Any]:
        T = self.T_cam_from_cad
        ver = self.verification
        diagnostics = {k: v for k, v in self.diagnostics.items()
                       if v is None or isinstance(v, (bool, int, float, str, list, dict, np.generic))}
        if ver is not None:
            diagnostics.update(ver.json_diagnostics())
        if self.resized is not None:
            diagnostics["resized"] = self.resized.to_dict()
        return {
            "status": self.status,
            "R": T.R.tolist() if T is not None else None,
            "t": T.t.tolist() if T is not None else None,
            "s": T.s.tolist() if T is not None else None,
            "T_cam_from_cad": T.matrix().tolist() if T is not None else None,
            "fit_score": None if self.fit_score is None or not math.isfinite(self.fit_score)
            else float(self.fit_score),
            "view": self.view,
            "n_correspondences": int(self.n_correspondences),
            "n_inliers": int(self.n_inliers),
            "timings_ms": {k: float(self.timings_ms.get(k, 0.0)) for k in TIMING_KEYS},
            "config_hash": self.config_hash,
            "message": self.message,
            "uncertainty": None if self.uncertainty is None else json_safe(self.uncertainty.to_dict()),
            "confident": self.confident,
            "verification": None if ver is None else json_safe(ver.json_block()),
            "diagnostics": {k: json_safe(v) for k, v in diagnostics.items()},
        }

    def to_json(self, **kw: Any) -> str:
        return json.dumps(self.to_dict(), allow_nan=False, **kw)
