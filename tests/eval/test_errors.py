import numpy as np
import pytest

from sufleca.errors import ConfigError, InputError
from sufleca.eval.errors import (
    SYM_NONE,
    SYM_ROTATE_UP_2,
    SYM_ROTATE_UP_4,
    SYM_ROTATE_UP_INF,
    AccuracyConfig,
    is_correct,
    pose_errors,
    rotation_error_deg,
    scale_error,
    translation_error,
)
from sufleca.geometry.transforms import random_rotation, rotation_about_axis, rotation_angle_deg
from sufleca.types import Transform9D

UP = np.array([0.0, 1.0, 0.0])


def _rot_up(deg):
    return rotation_about_axis(UP, np.radians(deg))


@pytest.mark.parametrize("sym,k", [(SYM_ROTATE_UP_2, 2), (SYM_ROTATE_UP_4, 4), (SYM_ROTATE_UP_INF, 36)])
def test_symmetric_rotations_score_zero(sym, k):
    rng = np.random.default_rng(0)
    R_gt = np.stack([random_rotation(rng) for _ in range(5)])
    for i in range(k):
        R_sym = _rot_up(360.0 * i / k)
        R = R_gt @ R_sym  # the same object: rotated about its own up axis
        err = rotation_error_deg(R, R_gt, sym)
        np.testing.assert_allclose(err, 0.0, atol=1e-9)
        if i > 0:  # without the symmetry these are real rotations
            assert np.all(rotation_error_deg(R, R_gt, SYM_NONE) > 5)


def test_quarter_turn_rotate_up_4_vs_none():
    rng = np.random.default_rng(1)
    R_gt = random_rotation(rng)
    R = R_gt @ _rot_up(90)
    assert rotation_error_deg(R, R_gt, SYM_ROTATE_UP_4)[0] == pytest.approx(0.0, abs=1e-9)
    assert rotation_error_deg(R, R_gt, SYM_NONE)[0] == pytest.approx(90.0, abs=1e-9)
    assert rotation_error_deg(R, R_gt, SYM_ROTATE_UP_2)[0] == pytest.approx(90.0, abs=1e-9)
    # a turn about another axis is not excused by an up-axis symmetry
    R_tilt = R_gt @ rotation_about_axis([1, 0, 0], np.radians(90))
    assert rotation_error_deg(R_tilt, R_gt, SYM_ROTATE_UP_INF)[0] == pytest.approx(90.0, abs=1e-6)


def test_near_symmetry_gives_residual_angle():
    R_gt = np.eye(3)
    assert rotation_error_deg(_rot_up(95), R_gt, SYM_ROTATE_UP_4)[0] == pytest.approx(5.0, abs=1e-9)
    assert rotation_error_deg(_rot_up(185), R_gt, SYM_ROTATE_UP_2)[0] == pytest.approx(5.0, abs=1e-9)
    # INF tries 36 steps of 10 degrees: 15 degrees off the grid is 5 degrees from the nearest step
    assert rotation_error_deg(_rot_up(15), R_gt, SYM_ROTATE_UP_INF)[0] == pytest.approx(5.0, abs=1e-9)


def test_rotation_error_matches_geodesic_angle():
    rng = np.random.default_rng(2)
    A = np.stack([random_rotation(rng) for _ in range(50)])
    B = np.stack([random_rotation(rng) for _ in range(50)])
    ref = [rotation_angle_deg(a, b) for a, b in zip(A, B)]
    np.testing.assert_allclose(rotation_error_deg(A, B), ref, atol=1e-6)


def test_configurable_up_axis():
    cfg = AccuracyConfig(up_axis="+z")
    R = rotation_about_axis([0, 0, 1], np.radians(90))
    assert rotation_error_deg(R, np.eye(3), SYM_ROTATE_UP_4, cfg)[0] == pytest.approx(0.0, abs=1e-9)
    assert rotation_error_deg(R, np.eye(3), SYM_ROTATE_UP_4)[0] == pytest.approx(90.0, abs=1e-9)


def test_per_instance_symmetries():
    R = np.stack([_rot_up(90), _rot_up(90), _rot_up(180)])
    err = rotation_error_deg(R, np.stack([np.eye(3)] * 3), [SYM_NONE, SYM_ROTATE_UP_4, SYM_ROTATE_UP_2])
    np.testing.assert_allclose(err, [90.0, 0.0, 0.0], atol=1e-9)


def test_scale_errors_known_values():
    s, s_gt = np.array([[1.1, 0.9, 1.3]]), np.array([[1.0, 1.0, 1.0]])
    # scan2cad: |mean(1.1, 0.9, 1.3) - 1| = 0.1 -> 10 %; release: mean(0.1, 0.1, 0.3) -> 16.67 %
    assert scale_error(s, s_gt, "scan2cad")[0] == pytest.approx(10.0)
    assert scale_error(s, s_gt, "release")[0] == pytest.approx(100 * 0.5 / 3)
    # errors that cancel in the mean: scan2cad 0 %, release 20 %
    assert scale_error([2.4, 1.6, 2.0], [2.0, 2.0, 2.0], "scan2cad")[0] == pytest.approx(0.0, abs=1e-12)
    assert scale_error([2.4, 1.6, 2.0], [2.0, 2.0, 2.0], "release")[0] == pytest.approx(100 * 0.4 / 3)
    with pytest.raises(InputError, match="scale error"):
        scale_error(s, s_gt, "other")


def test_translation_error():
    np.testing.assert_allclose(translation_error([[0, 0, 0], [1, 2, 2]], [[3, 4, 0], [1, 2, 2]]), [5.0, 0.0])


def test_correctness_thresholds_inclusive_and_configurable():
    T_gt = Transform9D(np.eye(3), np.zeros(3), np.ones(3))
    preds = [
        Transform9D(np.eye(3), [0.19, 0, 0], np.ones(3)),  # 19 cm: correct
        Transform9D(np.eye(3), [0.21, 0, 0], np.ones(3)),  # 21 cm: wrong
        Transform9D(_rot_up(19), np.zeros(3), np.ones(3)),  # 19 deg: correct
        Transform9D(_rot_up(21), np.zeros(3), np.ones(3)),  # 21 deg: wrong
        Transform9D(np.eye(3), np.zeros(3), np.full(3, 1.19)),  # 19 %: correct
        Transform9D(np.eye(3), np.zeros(3), np.full(3, 1.21)),  # 21 %: wrong
        None,  # failed alignment
    ]
    err = pose_errors(preds, [T_gt] * len(preds))
    assert err.correct().tolist() == [True, False, True, False, True, False, False]
    assert np.isinf(err.translation_m[-1]) and err.row(6)["rotation_deg"] is None
    loose = AccuracyConfig(max_translation_m=0.25, max_rotation_deg=25, max_scale_pct=25)
    assert is_correct(err, loose).tolist() == [True] * 6 + [False]
    exact = AccuracyConfig(max_translation_m=0.0, max_rotation_deg=0.0, max_scale_pct=0.0)
    assert pose_errors(T_gt, T_gt).correct(exact).tolist() == [True]  # inclusive at 0


def test_release_scale_in_pose_errors():
    T_gt = Transform9D(np.eye(3), np.zeros(3), np.ones(3))
    T = Transform9D(np.eye(3), np.zeros(3), [1.3, 0.7, 1.0])
    assert pose_errors(T, T_gt).scale_pct[0] == pytest.approx(0.0, abs=1e-12)
    rel = pose_errors(T, T_gt, config=AccuracyConfig(scale_error="release"))
    assert rel.scale_pct[0] == pytest.approx(20.0)
    assert not rel.correct(AccuracyConfig(scale_error="release", max_scale_pct=19.0))[0]


def test_bad_inputs():
    with pytest.raises(InputError, match="symmetry"):
        rotation_error_deg(np.eye(3), np.eye(3), "__SYM_ROTATE_UP_3")
    with pytest.raises(InputError, match="2 predictions but 1"):
        pose_errors([None, None], [Transform9D.identity()])
    with pytest.raises(ConfigError, match="scale_error"):
        AccuracyConfig(scale_error="mean")
    with pytest.raises(ConfigError, match="max_rotation_deg"):
        AccuracyConfig(max_rotation_deg=-1)
    with pytest.raises(ConfigError, match="unknown key"):
        AccuracyConfig.from_dict({"max_translation": 0.1})
