"""The geometric fit score ``S_fit = log det Λ`` of a 9D alignment (paper Eq. 11, METHOD §5.11)."""

from __future__ import annotations

import math

import numpy as np

from ..types import Transform9D
from .arrays import point_pairs

# Floor on the residual variance σ² (m²): an exact fit (all residuals 0) would give σ² = 0 and an
# infinite score; with the floor it gets the score of a fit with 1 µm RMS noise per coordinate.
SIGMA2_FLOOR = 1e-12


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
    """
    p, q = point_pairs(p_cad, q_cam, "p_cad", "q_cam")
    M = p.shape[0]
    if M <= 3:
        return -math.inf
    R, s, t = T.R, T.s, T.t
    u = (p * s) @ R.T  # R S p_i
    r = q - u - t
    sigma2 = max(float(np.sum(r * r)) / (3 * M - 9), SIGMA2_FLOOR)
    J = np.zeros((M, 3, 9))
    J[:, 0, 1] = -u[:, 2]
    J[:, 0, 2] = u[:, 1]
    J[:, 1, 0] = u[:, 2]
    J[:, 1, 2] = -u[:, 0]
    J[:, 2, 0] = -u[:, 1]
    J[:, 2, 1] = u[:, 0]
    J[:, :, 3:6] = -np.eye(3)
    J[:, :, 6:9] = -R[None, :, :] * p[:, None, :]
    JtJ = np.einsum("nia,nib->ab", J, J)
    sign, logdet = np.linalg.slogdet(JtJ)
    if sign <= 0 or not math.isfinite(logdet):
        return -math.inf
    # reject numerically singular information (condition beyond double precision)
    ev = np.linalg.eigvalsh(JtJ)
    if ev[0] <= 1e-13 * ev[-1]:
        return -math.inf
    return float(logdet - 9.0 * math.log(sigma2))
