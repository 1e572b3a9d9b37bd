import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sufleca.errors import InputError
from sufleca.geometry.fit_score import SIGMA2_FLOOR, fit_score
from sufleca.geometry.procrustes import refit_anisotropic
from sufleca.geometry.transforms import random_rotation
from sufleca.types import Transform9D


def _problem(rng, n, noise):
    T = Transform9D(random_rotation(rng), np.array([0.1, -0.2, 2.5]), rng.uniform(0.5, 1.5, 3))
    p = rng.uniform(-0.5, 0.5, (n, 3))
    q = T.apply(p) + rng.normal(0, noise, (n, 3))
    return p, q, T


def test_matches_numerical_jacobian():
    """Eq. 11 against Λ built from a finite-difference Jacobian of the residuals."""
    rng = np.random.default_rng(0)
    p, q, T = _problem(rng, 40, 0.01)
    T = refit_anisotropic(p, q)

    def residuals(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ T.R  # left perturbation
        return (q - (p * (T.s + x[6:])) @ R.T - (T.t + x[3:6])).ravel()

    h = 1e-6
    J = np.stack([(residuals(h * e) - residuals(-h * e)) / (2 * h) for e in np.eye(9)], axis=1)
    r = residuals(np.zeros(9))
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
