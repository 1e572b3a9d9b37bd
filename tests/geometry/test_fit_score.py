import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sufleca.errors import InputError
from sufleca.geometry.fit_score import SIGMA2_FLOOR, PoseUncertainty, fit_score, pose_covariance
from sufleca.geometry.procrustes import refit_anisotropic
from sufleca.geometry.transforms import random_rotation
from sufleca.types import Transform9D


def _problem(rng, n, noise):
    T = Transform9D(random_rotation(rng), np.array([0.1, -0.2, 2.5]), rng.uniform(0.5, 1.5, 3))
    p = rng.uniform(-0.5, 0.5, (n, 3))
    q = T.apply(p) + rng.normal(0, noise, (n, 3))
    return p, q, T


def _numerical_jacobian(p, q, T, h=1e-6):
    """Central-difference Jacobian (3N,9) of the residuals ``q − R S p − t`` at ``T`` (left rotation
    perturbation, additive translation and scale) and the residuals (3N,)."""

    def residuals(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ T.R
        return (q - (p * (T.s + x[6:])) @ R.T - (T.t + x[3:6])).ravel()

    J = np.stack([(residuals(h * e) - residuals(-h * e)) / (2 * h) for e in np.eye(9)], axis=1)
    return J, residuals(np.zeros(9))


def test_matches_numerical_jacobian():
    """The fit score (docs/method.md, 9. Fit score) against Λ built from a finite-difference Jacobian of the residuals."""
    rng = np.random.default_rng(0)
    p, q, T = _problem(rng, 40, 0.01)
    T = refit_anisotropic(p, q)
    J, r = _numerical_jacobian(p, q, T)
    sigma2 = r @ r / (3 * len(p) - 9)
    expected = np.linalg.slogdet(J.T @ J / sigma2)[1]
    assert fit_score(p, q, T) == pytest.approx(expected, abs=1e-5)


def test_noise_scaling_is_exact():
    """For a fixed transform, scaling the residuals by k lowers the score by exactly 18 log k."""
    rng = np.random.default_rng(1)
    p, _, T = _problem(rng, 50, 0.0)
    noise = rng.normal(0, 0.01, p.shape)
    s1 = fit_score(p, T.apply(p) + noise, T)
    s3 = fit_score(p, T.apply(p) + 3 * noise, T)
    assert math.isfinite(s1) and s3 == pytest.approx(s1 - 18 * math.log(3), abs=1e-9)


def test_rises_with_inliers_falls_with_noise():
    base = None
    for n in (10, 40, 160):
        scores = []
        for noise in (0.005, 0.02, 0.08):
            p, q, _ = _problem(np.random.default_rng(100 + n), n, noise)
            scores.append(fit_score(p, q, refit_anisotropic(p, q)))
        assert scores[0] > scores[1] > scores[2]  # more noise -> lower
        if base is not None:
            assert all(a > b for a, b in zip(scores, base))  # more inliers -> higher
        base = scores


def test_exact_fit_uses_floor_and_stays_finite():
    rng = np.random.default_rng(3)
    p, _, T = _problem(rng, 20, 0.0)
    q = T.apply(p)
    s = fit_score(p, q, T)
    assert math.isfinite(s)
    # equals the score of a fit whose residual variance is exactly the floor
    noise = rng.normal(size=p.shape)
    noise *= math.sqrt(SIGMA2_FLOOR * (3 * 20 - 9) / np.sum(noise ** 2))
    assert s == pytest.approx(fit_score(p, q + noise, T), abs=1e-6)


def test_undefined_cases_give_minus_inf():
    rng = np.random.default_rng(4)
    p, q, T = _problem(rng, 3, 0.01)
    assert fit_score(p, q, T) == -math.inf  # M <= 3
    assert fit_score(p[:0], q[:0], T) == -math.inf
    line = np.outer(np.linspace(-0.5, 0.5, 30), [1.0, 0.5, 0.2])
    assert fit_score(line, T.apply(line) + 0.001, T) == -math.inf  # rotation about the line unobservable


def test_bad_input_raises():
    rng = np.random.default_rng(5)
    p, q, T = _problem(rng, 10, 0.01)
    with pytest.raises(InputError):
        fit_score(p, q[:5], T)
    with pytest.raises(InputError):
        fit_score(p[:, :2], q[:, :2], T)
    q[0, 0] = np.nan
    with pytest.raises(InputError):
        fit_score(p, q, T)


# ---------------------------------------------------------------------------------------------
# pose_covariance
# ---------------------------------------------------------------------------------------------

def _pose_error(T_fit, T_true):
    """[θ (rad, log of R_fit R_trueᵀ: left perturbation, camera axes), δt (m), δs] (9,)."""
    rot = Rotation.from_matrix(T_fit.R @ T_true.R.T).as_rotvec()
    return np.concatenate([rot, T_fit.t - T_true.t, T_fit.s - T_true.s])


def _box_problem(rng, n=200):
    """A random true 9D pose with anisotropic scale and n CAD points spread over a box.

    The box is off the CAD origin (origin at a bottom corner, as CAD models often have it), so the
    rotation and translation errors are strongly correlated: the calibration test then also checks
    the sign and frame of the rotation block.
    """
    T = Transform9D(random_rotation(rng), np.array([0.2, -0.1, 2.0]), np.array([0.8, 1.1, 1.3]))
    p = rng.uniform([0.0, -0.3, 0.0], [0.8, 0.3, 0.4], (n, 3))
    return p, T


def test_covariance_is_inverse_information():
    """Σ = σ² (JᵀJ)⁻¹ with J the finite-difference Jacobian, and log det Σ = −S_fit."""
    rng = np.random.default_rng(10)
    p, q, _ = _problem(rng, 40, 0.01)
    T = refit_anisotropic(p, q)
    J, r = _numerical_jacobian(p, q, T)
    info = J.T @ J / (r @ r / (3 * len(p) - 9))
    unc = pose_covariance(p, q, T)
    assert isinstance(unc, PoseUncertainty) and unc.covariance.shape == (9, 9)
    np.testing.assert_allclose(unc.covariance, unc.covariance.T, rtol=0, atol=0)
    np.testing.assert_allclose(unc.covariance @ info, np.eye(9), atol=1e-6)
    assert np.linalg.slogdet(unc.covariance)[1] == pytest.approx(-fit_score(p, q, T), abs=1e-6)
    std = np.sqrt(np.diag(unc.covariance))
    np.testing.assert_allclose(unc.rotation_deg, np.degrees(std[:3]))
    np.testing.assert_allclose(unc.translation_cm, 100 * std[3:6])
    np.testing.assert_allclose(unc.scale_pct, 100 * std[6:] / T.s)


def test_covariance_calibrated_against_monte_carlo():
    """Predicted std (mean Σ over draws) vs the empirical spread of the least-squares 9D fit.

    300 seeded noise draws q = R S p + t + N(0, (1 cm)² I) on one anisotropic pose, each fitted by
    ``refit_anisotropic`` (the least-squares optimum the RANSAC refit uses) with unit weights.
    Every one of the 9 stds must agree within a factor 1.5, and so must the std of every linear
    combination (eigenvalues of the whitened empirical covariance within [1/1.5², 1.5²]), which
    also checks the correlations (e.g. rotation–translation) and the sign conventions.
    """
    rng = np.random.default_rng(2024)
    p, T = _box_problem(rng)
    q0 = T.apply(p)
    errors, covs = [], []
    for _ in range(300):
        q = q0 + rng.normal(0.0, 0.01, q0.shape)
        T_fit = refit_anisotropic(p, q, np.ones(len(p)))
        errors.append(_pose_error(T_fit, T))
        unc = pose_covariance(p, q, T_fit)
        assert unc is not None
        covs.append(unc.covariance)
    E = np.array(errors)
    C_emp = np.cov(E, rowvar=False)
    C_pred = np.mean(covs, axis=0)
    ratio = np.sqrt(np.diag(C_pred) / np.diag(C_emp))
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ratio
    L = np.linalg.cholesky(C_pred)
    Li = np.linalg.inv(L)
    ev = np.linalg.eigvalsh(Li @ C_emp @ Li.T)
    assert ev[0] > 1 / 1.5 ** 2 and ev[-1] < 1.5 ** 2, ev
    # the fit is unbiased at this noise level (mean error well inside its standard error ×4)
    assert np.all(np.abs(E.mean(axis=0)) < 4 * np.sqrt(np.diag(C_pred) / len(E)))


def test_covariance_scales_with_noise_variance():
    """Doubling the noise doubles every std (independent draws, ±20%); an exact fit uses the floor."""
    rng = np.random.default_rng(11)
    p, T = _box_problem(rng)
    stds = []
    for sigma in (0.01, 0.02):
        q = T.apply(p) + rng.normal(0.0, sigma, p.shape)
        unc = pose_covariance(p, q, refit_anisotropic(p, q, np.ones(len(p))))
        stds.append(np.sqrt(np.diag(unc.covariance)))
    np.testing.assert_allclose(stds[1] / stds[0], 2.0, rtol=0.2)
    # for a fixed T, Σ is exactly proportional to σ²: the exact fit has σ² = SIGMA2_FLOOR
    noise = rng.normal(0.0, 0.01, p.shape)
    sigma2 = np.sum(noise ** 2) / (3 * len(p) - 9)
    exact = pose_covariance(p, T.apply(p), T)
    noisy = pose_covariance(p, T.apply(p) + noise, T)
    np.testing.assert_allclose(exact.covariance, noisy.covariance * (SIGMA2_FLOOR / sigma2),
                               rtol=1e-9, atol=0)


def test_covariance_undefined_cases_give_none():
    rng = np.random.default_rng(12)
    p, q, T = _problem(rng, 3, 0.01)
    assert pose_covariance(p, q, T) is None  # M <= 3: σ² undefined
    assert pose_covariance(p[:0], q[:0], T) is None
    p4, q4, T4 = _problem(rng, 4, 0.01)
    assert pose_covariance(p4, q4, T4) is not None
    line = np.outer(np.linspace(-0.5, 0.5, 30), [1.0, 0.5, 0.2])
    assert pose_covariance(line, T.apply(line) + 0.001, T) is None  # rotation about the line
    flat = rng.uniform(-0.5, 0.5, (30, 3))
    flat[:, 2] = 0.0  # every p_z = 0: s_z unobservable
    assert pose_covariance(flat, T.apply(flat) + rng.normal(0, 0.01, flat.shape), T) is None
    assert fit_score(flat, T.apply(flat), T) == -math.inf
    with pytest.raises(InputError):
        pose_covariance(p4, q4[:3], T4)


def test_pose_uncertainty_to_dict_is_json():
    rng = np.random.default_rng(13)
    p, q, _ = _problem(rng, 50, 0.01)
    T = refit_anisotropic(p, q)
    unc = pose_covariance(p, q, T)
    d = json.loads(json.dumps(unc.to_dict()))
    assert set(d) == {"rotation_deg", "translation_cm", "scale_pct", "covariance", "parameters"}
    for key in ("rotation_deg", "translation_cm", "scale_pct"):
        assert len(d[key]) == 3 and all(isinstance(v, float) and v > 0 for v in d[key])
        np.testing.assert_allclose(d[key], getattr(unc, key))
    assert np.array(d["covariance"]).shape == (9, 9)
    np.testing.assert_allclose(d["covariance"], unc.covariance)
    assert d["parameters"].startswith("rot_x,rot_y,rot_z (rad")
    with pytest.raises(AttributeError):
        unc.covariance = None  # frozen
