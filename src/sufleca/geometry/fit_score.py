"""The geometric fit score ``S_fit = log det Λ`` of a 9D alignment (docs/method.md, 9. Fit score) and
the pose covariance ``Σ = Λ⁻¹`` that the same information matrix gives."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..types import Transform9D
from .arrays import point_pairs

# Floor on the residual variance σ² (m²): an exact fit (all residuals 0) would give σ² = 0 and an
# infinite score; with the floor it gets the score of a fit with 1 µm RMS noise per coordinate.
SIGMA2_FLOOR = 1e-12

# The parameter order of ``PoseUncertainty.covariance`` (also written by ``to_dict``).
POSE_PARAMETERS = ("rot_x,rot_y,rot_z (rad, left perturbation about camera axes), t_x,t_y,t_z (m), "
                   "s_x,s_y,s_z (CAD-axis scale)")


def pose_jacobian(p: np.ndarray, q: np.ndarray, T: Transform9D) -> tuple[np.ndarray, np.ndarray]:
    """Per-match Jacobians ``J_i = ∂r_i/∂x = [[u_i]_×, −I₃, −R diag(p_i)]`` (M,3,9) and residuals
    ``r_i = q_i − R diag(s) p_i − t`` (M,3) of the 9D fit at ``T`` (``fit_score``'s parameters
    ``x = [δθ, δt, δs]``, left rotation perturbation), for checked (M,3) arrays ``p`` (CAD frame)
    and ``q`` (camera frame)."""
    R, s, t = T.R, T.s, T.t
    u = (p * s) @ R.T  # R S p_i
    J = np.zeros((len(p), 3, 9))
    J[:, 0, 1], J[:, 0, 2] = -u[:, 2], u[:, 1]
    J[:, 1, 0], J[:, 1, 2] = u[:, 2], -u[:, 0]
    J[:, 2, 0], J[:, 2, 1] = -u[:, 1], u[:, 0]
    J[:, :, 3:6] = -np.eye(3)
    J[:, :, 6:9] = -R[None, :, :] * p[:, None, :]
    return J, q - u - t


class _Information(NamedTuple):
    JtJ: np.ndarray  # (9,9) Σ_i J_iᵀ J_i
    logdet: float  # log det Σ_i J_iᵀ J_i
    sigma2: float  # floored residual variance (m²)


def _information(p_cad: np.ndarray, q_cam: np.ndarray, T: Transform9D) -> _Information | None:
    """``Σ_i J_iᵀ J_i``, its log det and the floored ``σ²`` of the 9D fit; None when undefined.

    See ``fit_score`` for the Jacobian and σ². None when ``M <= 3`` or ``Σ JᵀJ`` is (numerically)
    singular: not positive definite, or smallest eigenvalue <= 1e-13 × the largest. Raises
    InputError on bad shapes or NaN/inf.
    """
    p, q = point_pairs(p_cad, q_cam, "p_cad", "q_cam")
    M = p.shape[0]
    if M <= 3:
        return None
    J, r = pose_jacobian(p, q, T)
    sigma2 = max(float(np.sum(r * r)) / (3 * M - 9), SIGMA2_FLOOR)
    JtJ = np.einsum("nia,nib->ab", J, J)
    sign, logdet = np.linalg.slogdet(JtJ)
    if sign <= 0 or not math.isfinite(logdet):
        return None
    # reject numerically singular information (condition beyond double precision)
    ev = np.linalg.eigvalsh(JtJ)
    if ev[0] <= 1e-13 * ev[-1]:
        return None
    return _Information(JtJ, float(logdet), sigma2)


def fit_score(p_cad: np.ndarray, q_cam: np.ndarray, T: Transform9D) -> float:
    """``log det Λ`` of the Fisher information of the 9D fit ``q_cam ≈ R diag(s) p_cad + t``.

    p_cad: (M,3) source points of the M̂ inlier matches, CAD frame; q_cam: (M,3) their target points,
    camera frame; T: the fitted ``T_cam_from_cad`` (convention ``q ≈ R diag(s) p + t``).

    With residuals ``r_i = q_i − R S p_i − t`` and the parameters ``x = [δθ, δt, δs]`` (left rotation
    perturbation ``R ← exp([δθ]_×) R``, additive translation, additive per-axis scale), the per-match
    Jacobian is ``J_i = ∂r_i/∂x = [ [u_i]_× , −I₃ , −R diag(p_i) ]`` (3,9) with ``u_i = R S p_i``
    (``∂(−exp([δθ]_×) u)/∂δθ = −[δθ]_× u ↦ +[u]_×``). Then
    ``Λ = σ⁻² Σ_i J_iᵀ J_i`` with ``σ² = Σ_i ‖r_i‖² / (3M̂ − 9)`` and the score is ``log det Λ``.
    Writing the Jacobian of the model ``R S p + t`` instead (the opposite sign) gives the same
    ``JᵀJ``, so the score does not depend on that convention.

    σ² is floored at ``SIGMA2_FLOOR`` (1e-12 m²) so that an exact fit stays finite. Returns
    ``-inf`` when ``M̂ <= 3`` (σ² undefined) or when ``Σ JᵀJ`` is singular (e.g. all points collinear,
    or a zero coordinate of every p making a scale unobservable). Higher is better: more inliers and
    a wider spread raise it, larger residuals lower it. Raises InputError on bad shapes or NaN/inf.
    See ``pose_covariance`` for the covariance ``Λ⁻¹`` of the same fit.
    """
    info = _information(p_cad, q_cam, T)
    if info is None:
        return -math.inf
    return float(info.logdet - 9.0 * math.log(info.sigma2))


@dataclass(frozen=True)
class PoseUncertainty:
    """Local covariance of a 9D pose ``T_cam_from_cad`` and the standard deviations it gives.

    covariance: (9,9) ``Σ = Λ⁻¹`` in the order ``[θx, θy, θz (rad), tx, ty, tz (m), sx, sy, sz]``
    (θ: left rotation perturbation ``R ← exp([δθ]_×) R`` about the camera axes; s: the additive
    per-axis CAD scale); rotation_deg: (3,) ``sqrt(Σ_θθ)`` in degrees; translation_cm: (3,)
    ``sqrt(Σ_tt)`` in cm; scale_pct: (3,) ``100 sqrt(Σ_{s_k s_k}) / s_k``, percent of each scale.
    """

    covariance: np.ndarray
    rotation_deg: np.ndarray
    translation_cm: np.ndarray
    scale_pct: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the three std vectors and the 9x9 covariance as lists of floats, plus the
        ``parameters`` string naming the covariance order and units."""
        return {
            "rotation_deg": [float(v) for v in self.rotation_deg],
            "translation_cm": [float(v) for v in self.translation_cm],
            "scale_pct": [float(v) for v in self.scale_pct],
            "covariance": [[float(v) for v in row] for row in self.covariance],
            "parameters": POSE_PARAMETERS,
        }


def pose_covariance(p_cad: np.ndarray, q_cam: np.ndarray, T: Transform9D) -> PoseUncertainty | None:
    """Covariance ``Σ = Λ⁻¹ = σ² (Σ_i J_iᵀ J_i)⁻¹`` (9,9) of the 9D fit ``q_cam ≈ R diag(s) p_cad + t``.

    p_cad: (M,3) source points of the M̂ inlier matches, CAD frame; q_cam: (M,3) their target points,
    camera frame; T: the fitted ``T_cam_from_cad`` (the least-squares optimum on these matches, e.g.
    ``procrustes.refit_anisotropic``). ``J_i = [ [u_i]_× , −I₃ , −R diag(p_i) ]`` (3,9) with
    ``u_i = R S p_i`` and ``σ² = max(Σ_i ‖r_i‖² / (3M̂ − 9), SIGMA2_FLOOR)``, exactly as in
    ``fit_score`` (``log det Σ = −S_fit``). Parameter order ``[θx, θy, θz (rad), tx, ty, tz (m),
    sx, sy, sz]``: θ is the rotation error as a left perturbation about the camera axes,
    ``R = exp([θ]_×) R_true``, i.e. ``θ = log(R R_trueᵀ)``; the t and s errors are additive. The
    rotation leaves ``t`` fixed (it turns the model about ``t``, the image of the CAD origin), so θ
    and t are correlated when the points' centroid lies away from the CAD origin.

    This is the local (Cramér–Rao / Gauss–Newton) covariance of the least-squares estimate given
    the inlier set, assuming isotropic i.i.d. Gaussian residual noise of variance σ² estimated from
    the residuals. It does not capture wrong correspondences among the inliers, a wrong RANSAC mode
    (e.g. a symmetric flip) or anisotropic / correlated noise (depth noise); treat it as a lower bound
    on the real error.

    Returns None where ``fit_score`` is ``-inf``: ``M̂ <= 3`` or singular information (collinear
    points, an unobservable scale). Raises InputError on bad shapes or NaN/inf.
    """
    info = _information(p_cad, q_cam, T)
    if info is None:
        return None
    cov = info.sigma2 * np.linalg.inv(info.JtJ)
    cov = 0.5 * (cov + cov.T)
    std = np.sqrt(np.diag(cov))
    return PoseUncertainty(covariance=cov, rotation_deg=np.degrees(std[:3]),
                           translation_cm=100.0 * std[3:6], scale_pct=100.0 * std[6:9] / T.s)
