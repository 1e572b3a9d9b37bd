import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.geometry import transforms as tf
from sufleca.types import Transform9D


def _random_T(rng, iso=False):
    s = rng.uniform(0.3, 3, 3)
    if iso:
        s[:] = s[0]
    return Transform9D(tf.random_rotation(rng), rng.normal(size=3), s)


def test_quaternion_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(100):
        R = tf.random_rotation(rng)
        q = tf.quat_from_matrix(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(tf.matrix_from_quat(q), R, atol=1e-12)
    # 180-degree rotations (trace = -1) take the other branches
    for axis in np.eye(3):
        R = tf.rotation_about_axis(axis, np.pi)
        np.testing.assert_allclose(tf.matrix_from_quat(tf.quat_from_matrix(R)), R, atol=1e-12)


def test_quaternion_convention_wxyz():
    R = tf.matrix_from_quat(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # 90 deg about +z


def test_compose_inverse_apply():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(10, 3))
    for _ in range(20):
        A, B = _random_T(rng, iso=True), _random_T(rng)
        AB = tf.compose(A, B)
        np.testing.assert_allclose(AB.apply(X), A.apply(B.apply(X)), atol=1e-10)
        np.testing.assert_allclose(tf.inverse(A).apply(A.apply(X)), X, atol=1e-10)
        np.testing.assert_allclose(tf.inverse_apply(B, B.apply(X)), X, atol=1e-10)
        np.testing.assert_allclose(tf.from_matrix(B.matrix()).matrix(), B.matrix(), atol=1e-10)


def test_anisotropic_inverse_refused():
    T = Transform9D(tf.rotation_about_axis([1, 1, 0], 0.7), np.zeros(3), np.array([1, 2, 3.0]))
    with pytest.raises(InputError, match="anisotropic"):
        tf.inverse(T)
    with pytest.raises(InputError):
        tf.compose(T, Transform9D(tf.rotation_about_axis([0, 1, 1], 0.4), np.zeros(3), np.ones(3)))


def test_rotation_angle():
    R = tf.rotation_about_axis([0, 1, 0], np.radians(30))
    assert tf.rotation_angle_deg(np.eye(3), R) == pytest.approx(30)
