"""The ceiling of an inexact CAD (``eval.ceiling``): known answers."""

import numpy as np
import pytest

from sufleca.data.procedural import make_object
from sufleca.errors import InputError
from sufleca.eval.ceiling import box_fit_pose, ceiling_errors
from sufleca.eval.errors import SYM_NONE, SYM_ROTATE_UP_4, AccuracyConfig
from sufleca.geometry.transforms import random_rotation
from sufleca.types import Transform9D


def _corners(bounds):
    b = np.asarray(bounds, float)
    return np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _gt(rng):
    return Transform9D(random_rotation(rng), rng.uniform(-1, 1, 3) + [0, 0, 3], rng.uniform(0.8, 1.2, 3))


def test_exact_cad_gives_the_ground_truth_and_a_ceiling_of_100():
    rng = np.random.default_rng(0)
    meshes = [make_object(cat, 900_000 + i).mesh for i, cat in enumerate(("chair", "table", "display", "bed"))]
    T = [_gt(rng) for _ in meshes]
    for t, m in zip(T, meshes):
        fit = box_fit_pose(t, m.bounds, m.bounds)
        np.testing.assert_allclose(fit.R, t.R, atol=1e-12)
        np.testing.assert_allclose(fit.t, t.t, atol=1e-12)
        np.testing.assert_allclose(fit.s, t.s, atol=1e-12)
    err = ceiling_errors(T, [m.bounds for m in meshes], [m.bounds for m in meshes], [SYM_NONE] * 4)
    assert err.correct(AccuracyConfig()).mean() == 1.0
    np.testing.assert_allclose(err.translation_m, 0.0, atol=1e-12)
    np.testing.assert_allclose(err.scale_pct, 0.0, atol=1e-9)


def test_box_fit_puts_the_substitute_box_on_the_true_box():
    rng = np.random.default_rng(1)
    T = _gt(rng)
    gt_bounds = np.array([[-0.3, 0.0, -0.2], [0.3, 0.9, 0.25]])
    cad_bounds = np.array([[0.1, -0.2, 0.0], [0.6, 1.3, 0.8]])  # other size, origin elsewhere
    fit = box_fit_pose(T, gt_bounds, cad_bounds)
    np.testing.assert_allclose(fit.apply(_corners(cad_bounds)), T.apply(_corners(gt_bounds)), atol=1e-12)
    np.testing.assert_allclose(fit.R, T.R)


def test_known_scale_and_translation_errors():
    T = Transform9D(np.eye(3), np.array([0.0, 0.0, 3.0]), np.ones(3))
    gt_bounds = np.array([[-0.5, 0.0, -0.5], [0.5, 1.0, 0.5]])
    # twice as large, same floor-centred origin: the box fit halves the scale (50 % scale error)
    # and keeps the origin (no translation error)
    big = 2 * gt_bounds
    err = ceiling_errors([T], [gt_bounds], [big], [SYM_NONE])
    assert err.scale_pct[0] == pytest.approx(50.0)
    assert err.translation_m[0] == pytest.approx(0.0, abs=1e-12)
    assert not err.correct()[0]
    # same size, origin at the box corner instead of the floor centre: a translation error of the
    # centre offset (0.5, 0, 0.5) and a correct rotation under any symmetry
    shifted = gt_bounds + [0.5, 0.0, 0.5]
    err = ceiling_errors([T], [gt_bounds], [shifted], [SYM_ROTATE_UP_4])
    assert err.translation_m[0] == pytest.approx(np.sqrt(0.5))
    assert err.rotation_deg[0] == pytest.approx(0.0, abs=1e-9)
    assert err.scale_pct[0] == pytest.approx(0.0, abs=1e-9)
    assert not err.correct()[0]  # 70.7 cm > 20 cm
    # anisotropic mismatch whose mean ratio is 1: scan2cad's scale error is 0, the release's is not
    aniso = np.array([[-0.5 / 1.1, 0.0, -0.5], [0.5 / 1.1, 1.0 / 0.9, 0.5]])
    err = ceiling_errors([T], [gt_bounds], [aniso], [SYM_NONE])
    assert err.scale_pct[0] == pytest.approx(0.0, abs=1e-9) and err.correct()[0]
    rel = ceiling_errors([T], [gt_bounds], [aniso], [SYM_NONE], AccuracyConfig(scale_error="release"))
    assert rel.scale_pct[0] == pytest.approx(100 * (0.1 + 0.1) / 3)


def test_invalid_boxes_are_refused():
    T = Transform9D.identity()
    good = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    flat = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    with pytest.raises(InputError, match="sides must be > 0"):
        box_fit_pose(T, good, flat)
    with pytest.raises(InputError, match=r"\(2,3\)"):
        box_fit_pose(T, good[0], good)
    with pytest.raises(InputError, match="2 true boxes"):
        ceiling_errors([T], [good, good], [good], [SYM_NONE])
