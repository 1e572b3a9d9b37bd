import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from sufleca.errors import InputError
from sufleca.geometry import procrustes as pr
from sufleca.geometry.transforms import random_rotation
from sufleca.types import Transform9D


def _random_T(rng, aniso=True):
    """Rotation uniform on SO(3), overall scale 0.3-3, per-axis ratios up to 2."""
    c = rng.uniform(0.3, 3.0)
    s = c * 2.0 ** rng.uniform(-0.5, 0.5, 3) if aniso else np.full(3, c)
    return Transform9D(random_rotation(rng), rng.uniform(-1, 1, 3) + [0, 0, 2.5], s)


def _close(T, R, s, t, atol):
    np.testing.assert_allclose(T.R, R, atol=atol)
    np.testing.assert_allclose(T.s, s, atol=atol)
    np.testing.assert_allclose(T.t, t, atol=atol)


def _cost(T, p, q, w):
    r = q - T.apply(p)
    return float(w @ np.sum(r * r, axis=1))


@pytest.mark.parametrize("n", [4, 5, 30])
def test_fit_anisotropic_exact_on_noise_free(n):
    rng = np.random.default_rng(n)
    for _ in range(100):
        T = _random_T(rng)
        p = rng.uniform(-0.5, 0.5, (n, 3)) / T.s
        q = T.apply(p)
        est = pr.fit_anisotropic(p, q)
        assert est is not None
        _close(est, T.R, T.s, T.t, 1e-6)
        assert np.linalg.det(est.R) == pytest.approx(1.0, abs=1e-12)


def test_refit_exact_on_noise_free_from_any_start():
    rng = np.random.default_rng(1)
    for _ in range(100):
        T = _random_T(rng)
        p = rng.uniform(-0.5, 0.5, (25, 3)) / T.s
        q = T.apply(p)
        _close(pr.refit_anisotropic(p, q), T.R, T.s, T.t, 1e-6)
        # a poor start (30 degrees off, 20 % scale error) still converges to the exact answer
        axis = rng.normal(size=3)
        R0 = Rotation.from_rotvec(np.radians(30) * axis / np.linalg.norm(axis)).as_matrix() @ T.R
        init = Transform9D(R0, T.t + 0.1, T.s * 1.2)
        _close(pr.refit_anisotropic(p, q, init=init), T.R, T.s, T.t, 1e-6)


def test_refit_planar_source_keeps_unobservable_scale():
    """A flat object (all p_z = 0): R, s_x, s_y and t are recovered, s_z keeps its initial value."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        T = _random_T(rng)
        p = np.concatenate([rng.uniform(-0.5, 0.5, (30, 2)), np.zeros((30, 1))], axis=1)
        q = T.apply(p)
        axis = rng.normal(size=3)
        R0 = Rotation.from_rotvec(np.radians(10) * axis / np.linalg.norm(axis)).as_matrix() @ T.R
        init = Transform9D(R0, T.t, T.s * [1.1, 0.9, 1.7])
        est = pr.refit_anisotropic(p, q, init=init)
        _close(est, T.R, [T.s[0], T.s[1], 1.7 * T.s[2]], T.t, 1e-6)


def test_batch_matches_single_solver():
    rng = np.random.default_rng(2)
    B, m = 64, 6
    P = rng.uniform(-0.5, 0.5, (B, m, 3))
    Q = np.empty_like(P)
    for b in range(B):
        Q[b] = _random_T(rng).apply(P[b]) + rng.normal(0, 0.01, (m, 3))
    P[3, :, 2] = 0.0  # coplanar source sample
    Q[5, 2] = np.nan
    R, s, t, valid = pr.fit_anisotropic_batch(P, Q)
    assert R.shape == (B, 3, 3) and s.shape == (B, 3) and t.shape == (B, 3) and valid.dtype == bool
    for b in range(B):
        single = pr.fit_anisotropic(P[b], Q[b])
        assert valid[b] == (single is not None)
        if single is not None:
            _close(single, R[b], s[b], t[b], 1e-12)
    assert not valid[3] and not valid[5] and valid.sum() >= B - 6
    # the index form on one flat match set gives the same rows
    flat_p, flat_q = P.reshape(-1, 3), Q.reshape(-1, 3)
    idx = np.arange(B * m).reshape(B, m)[::-1].copy()
    R2, s2, t2, valid2 = pr.fit_anisotropic_samples(flat_p, flat_q, idx)
    np.testing.assert_array_equal(valid2, valid[::-1])
    np.testing.assert_allclose(R2[valid2], R[::-1][valid2], atol=1e-12)
    np.testing.assert_allclose(s2[valid2], s[::-1][valid2], atol=1e-12)
    np.testing.assert_allclose(t2[valid2], t[::-1][valid2], atol=1e-12)
    with pytest.raises(InputError):
        pr.fit_anisotropic_samples(flat_p, flat_q, idx + B * m)


@pytest.mark.parametrize("weighted, noise, n, hard", [(False, 0.01, 60, False), (True, 0.01, 60, False),
                                                      (False, 0.05, 8, True), (True, 0.05, 8, True)])
def test_refit_reaches_least_squares_optimum(weighted, noise, n, hard):
    """The refit's cost is no higher than scipy's least_squares started from the truth.

    The hard cases (5 cm noise on 8 points, per-axis scale ratio 2) are where block-coordinate
    descent alone stalls (relative gap ~1e-6): they need the Newton stage on SO(3).
    """
    rng = np.random.default_rng(3 + weighted + 2 * hard)
    for _ in range(15 if not hard else 40):
        T = _random_T(rng)
        if hard:
            T = Transform9D(T.R, T.t, T.s[0] * 2.0 ** np.array([-0.5, 0.5, 0.0]))
        p = rng.uniform(-0.5, 0.5, (n, 3)) / T.s
        q = T.apply(p) + rng.normal(0, noise, (n, 3))
        w = rng.uniform(0.2, 1.0, n) if weighted else np.ones(n)

        def resid(x, p=p, q=q, w=w):
            R = Rotation.from_rotvec(x[:3]).as_matrix()
            return ((q - (p * x[6:]) @ R.T - x[3:6]) * np.sqrt(w)[:, None]).ravel()

        x0 = np.concatenate([Rotation.from_matrix(T.R).as_rotvec(), T.t, T.s])
        ref = least_squares(resid, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=10000)
        ref_cost = float(np.sum(ref.fun ** 2))
        est = pr.refit_anisotropic(p, q, w if weighted else None)
        ours = _cost(est, p, q, w)
        assert ours <= ref_cost * (1 + 1e-9)
        # and the linear solver alone is measurably worse: the refit does real work
        lin = pr.fit_anisotropic(p, q, w)
        assert _cost(lin, p, q, w) > ours * (1 + 1e-6)


def test_weighted_fit_anisotropic_ignores_zero_weight_outlier():
    rng = np.random.default_rng(5)
    T = _random_T(rng)
    p = rng.uniform(-0.5, 0.5, (12, 3))
    q = T.apply(p)
    q[0] += [0.5, -0.3, 0.2]
    w = np.ones(12)
    w[0] = 0.0
    _close(pr.fit_anisotropic(p, q, w), T.R, T.s, T.t, 1e-9)
    _close(pr.refit_anisotropic(p, q, w), T.R, T.s, T.t, 1e-9)
    assert np.abs(pr.fit_anisotropic(p, q).t - T.t).max() > 1e-3


def test_umeyama_exact_similarity_and_rigid():
    rng = np.random.default_rng(6)
    for _ in range(50):
        T = _random_T(rng, aniso=False)
        p = rng.normal(size=(10, 3))
        w = rng.uniform(0.1, 2.0, 10)
        est = pr.umeyama(p, T.apply(p), w)
        _close(est, T.R, T.s, T.t, 1e-9)
        rigid = Transform9D(T.R, T.t, np.ones(3))
        est = pr.umeyama(p, rigid.apply(p), with_scale=False)
        _close(est, T.R, np.ones(3), T.t, 1e-9)


def test_umeyama_weights_matter():
    rng = np.random.default_rng(7)
    T = _random_T(rng, aniso=False)
    p = rng.normal(size=(15, 3))
    q = T.apply(p)
    q[4] += [1.0, 2.0, -1.0]  # a gross outlier
    w = np.ones(15)
    w[4] = 0.0
    _close(pr.umeyama(p, q, w), T.R, T.s, T.t, 1e-9)  # zero weight: the outlier does not move it
    moved = pr.umeyama(p, q)
    assert np.abs(moved.t - T.t).max() > 1e-2  # unit weight: it does


def test_reflection_never_returned():
    rng = np.random.default_rng(8)
    p = rng.normal(size=(20, 3))
    q = p * [-1.0, 1.0, 1.0] + 3.0  # a mirror image
    for est in (pr.umeyama(p, q), pr.fit_anisotropic(p, q), pr.refit_anisotropic(p, q)):
        if est is not None:
            assert np.linalg.det(est.R) == pytest.approx(1.0, abs=1e-9)
            assert np.all(est.s > 0)


def test_polar_rotation_is_closest_rotation():
    rng = np.random.default_rng(9)
    R = np.empty((3, 3))
    scratch = [np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty((3, 3))]
    for k in range(300):
        A = rng.normal(size=(3, 3))  # det < 0 about half the time
        if k % 3 == 2:  # rank 2: a rotation still exists; rejected unless tol = 0
            U, S, Vt = np.linalg.svd(A)
            A = U @ np.diag([S[0], S[1], 0.0]) @ Vt
            assert not pr._polar_rotation(A, 1e-6, R, *scratch)
        U, _, Vt = np.linalg.svd(A)
        d = np.sign(np.linalg.det(U @ Vt))
        expected = U @ np.diag([1.0, 1.0, d]) @ Vt
        assert pr._polar_rotation(A, 0.0 if k % 3 == 2 else 1e-9, R, *scratch)
        np.testing.assert_allclose(R, expected, atol=1e-9)


def test_degenerate_inputs():
    rng = np.random.default_rng(10)
    p = rng.normal(size=(10, 3))
    q = p + 1.0
    assert pr.fit_anisotropic(p[:3], q[:3]) is None  # fewer than 4 points
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    assert pr.fit_anisotropic(line, line + 1) is None  # collinear
    plane = p.copy()
    plane[:, 2] = 0.3 * plane[:, 0] - plane[:, 1]
    assert pr.fit_anisotropic(plane, plane + 1) is None  # coplanar source
    assert pr.fit_anisotropic(p, plane) is None  # coplanar target
    for bad in (np.nan, np.inf):
        qb = q.copy()
        qb[2, 1] = bad
        assert pr.fit_anisotropic(p, qb) is None
        with pytest.raises(InputError):
            pr.refit_anisotropic(p, qb)
        with pytest.raises(InputError):
            pr.umeyama(p, qb)
    w = np.zeros(10)
    w[:3] = 1.0
    assert pr.fit_anisotropic(p, q, w) is None  # only 3 points carry weight
    with pytest.raises(InputError):
        pr.refit_anisotropic(p, q, w)
    with pytest.raises(InputError):
        pr.refit_anisotropic(p[:3], q[:3])
    with pytest.raises(InputError):
        pr.umeyama(p[:2], q[:2])
    with pytest.raises(InputError):
        pr.fit_anisotropic(p, q[:5])
    with pytest.raises(InputError):
        pr.fit_anisotropic_batch(p, q)
    with pytest.raises(InputError):
        pr.umeyama(p, q, -np.ones(10))
    _, _, _, valid = pr.fit_anisotropic_batch(np.zeros((2, 3, 3)), np.zeros((2, 3, 3)))
    assert not valid.any()  # 3 points per sample
    assert pr.fit_anisotropic_batch(np.zeros((0, 4, 3)), np.zeros((0, 4, 3)))[3].shape == (0,)


def test_gauss_newton_plane_step_converges_and_slides_along_planes():
    """Exact pairs on the faces of a box: point-to-plane steps (with a little point-to-point) reach
    the true 9D pose from 8 degrees, 5 cm and 10 % off; pure point-to-plane on one plane cannot see
    a slide along it (the step leaves that direction alone)."""
    from sufleca.geometry.procrustes import gauss_newton_plane_step
    from sufleca.geometry.transforms import rotation_about_axis

    rng = np.random.default_rng(4)
    faces = []
    for axis in range(3):  # points on three faces of a box, CAD frame, with their CAD normals
        P = rng.uniform(-0.5, 0.5, (200, 3))
        P[:, axis] = 0.5
        faces.append((P, np.eye(3)[axis]))
    p = np.concatenate([f[0] for f in faces])
    T_true = Transform9D(rotation_about_axis(np.array([0.3, 1.0, 0.2]), 0.7), np.array([0.1, 0.2, 3.0]),
                         np.array([1.2, 0.8, 1.0]))
    q = T_true.apply(p)
    n_cad = np.concatenate([np.tile(f[1], (len(f[0]), 1)) for f in faces])
    T = Transform9D(rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.deg2rad(8)) @ T_true.R,
                    T_true.t + np.array([0.05, 0.0, 0.0]), T_true.s * 1.1)
    for _ in range(8):
        n_cam = (n_cad / T.s) @ T.R.T  # normals of the posed (anisotropically scaled) faces
        n_cam /= np.linalg.norm(n_cam, axis=1, keepdims=True)
        T = gauss_newton_plane_step(p, q, n_cam, T, plane_weight=1.0, point_weight=0.05)
    np.testing.assert_allclose(T.t, T_true.t, atol=1e-6)
    np.testing.assert_allclose(T.s, T_true.s, rtol=1e-6)
    np.testing.assert_allclose(T.R, T_true.R, atol=1e-6)
    # a slide within a single plane (z = 0.5 face, moved along x): pure point-to-plane has no gradient
    P, nrm = faces[2]
    shifted = Transform9D(T_true.R, T_true.t + T_true.R @ np.array([0.05, 0.0, 0.0]), T_true.s)
    n_cam = np.tile(T_true.R @ nrm, (len(P), 1))
    out = gauss_newton_plane_step(P, T_true.apply(P), n_cam, shifted, plane_weight=1.0, point_weight=0.0)
    assert np.linalg.norm(out.t - shifted.t) < 1e-4  # the 5 cm slide stays (nothing pulls it back)
