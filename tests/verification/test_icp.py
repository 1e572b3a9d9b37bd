"""The compiled ICP of the refinement (verification.icp) against its reference: scipy k-d trees for
the pairing, ``geometry.procrustes.gauss_newton_plane_step`` for the steps."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_render_compare import BOUNDS, CAM, WEIGHTS, _perturbed, _scene

from sufleca.config import RenderCompareConfig, VerifyConfig
from sufleca.data.procedural import make_object
from sufleca.geometry.procrustes import gauss_newton_plane_step
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.types import Observation, Transform9D
from sufleca.verification import crop_view, refine_pose, render_target, score_pose, verify
from sufleca.verification.fits import FittedView
from sufleca.verification.icp import nearest_pairs
from sufleca.verification.refine import ObservedPoints, icp_round, surface_pairs, visible_surface

CFG = RenderCompareConfig()


def _kd_pairs(Q, X, uncovered, free, radius):
    d_om, j = cKDTree(Q).query(X, k=1)
    d_mo, i = cKDTree(X).query(Q, k=1)
    return j, (d_om <= radius) | uncovered, i, ((d_mo <= radius) & ~free) | free


@pytest.mark.parametrize("seed", range(6))
def test_nearest_pairs_are_the_k_d_tree_pairs(seed):
    """Every flag and every index the pairing reads, as k-d trees find them: clustered and spread
    points, some far outside the other set's box, a radius from tiny to larger than both sets."""
    rng = np.random.default_rng(seed)
    Q = rng.normal(size=(int(rng.integers(20, 900)), 3)) * rng.uniform(0.05, 0.5, 3)
    X = np.concatenate([Q[rng.integers(0, len(Q), 300)] + rng.normal(scale=0.01, size=(300, 3)),
                        rng.uniform(-1.5, 1.5, size=(int(rng.integers(1, 400)), 3))])
    uncovered, free = rng.random(len(X)) < 0.1, rng.random(len(Q)) < 0.1
    for radius in (1e-4, 0.005, 0.03, 0.2, 5.0):
        j, use_o, i, use_m = nearest_pairs(Q, X, uncovered, free, radius)
        j_ref, use_o_ref, i_ref, use_m_ref = _kd_pairs(Q, X, uncovered, free, radius)
        np.testing.assert_array_equal(use_o, use_o_ref)
        np.testing.assert_array_equal(use_m, use_m_ref)
        np.testing.assert_array_equal(j[use_o], j_ref[use_o])
        paired = use_m & ~free
        np.testing.assert_array_equal(i[paired], i_ref[paired])
        assert (j[~use_o] == -1).all() and (i[~paired] == -1).all()


def test_nearest_pairs_of_a_huge_spread_stay_exact():
    """Points spread far wider than the radius (more grid cells than allowed: larger cells)."""
    rng = np.random.default_rng(7)
    Q, X = rng.uniform(-50, 50, size=(500, 3)), rng.uniform(-50, 50, size=(700, 3))
    X[:100] = Q[:100] + 1e-4
    free, uncovered = np.zeros(len(Q), bool), np.zeros(len(X), bool)
    j, use_o, _, use_m = nearest_pairs(Q, X, uncovered, free, 1e-3)
    j_ref, use_o_ref, _, use_m_ref = _kd_pairs(Q, X, uncovered, free, 1e-3)
    np.testing.assert_array_equal(use_o, use_o_ref)
    np.testing.assert_array_equal(j[use_o], j_ref[use_o])
    np.testing.assert_array_equal(use_m, use_m_ref)
    assert use_o[:100].all()


@pytest.fixture(scope="module")
def refine_case():
    """A rendered chair, the lifted points, a perturbed pose and its render (the refinement's start)."""
    mesh = make_object("chair", 3).mesh
    T_true, mask, depth, X = _scene(mesh, occluder=True)
    view = crop_view(mask, depth, CAM, size=CFG.size, margin=CFG.crop_margin)
    X = X[np.linspace(0, len(X) - 1, CFG.max_observed_points).astype(int)]
    T0 = _perturbed(T_true, 3)
    s0, out0 = score_pose(mesh, T0, view, tau=0.02, weights=WEIGHTS)
    return mesh, view, X, T0, s0, out0


def _reference_round(surf, obs, T, radius, steps):
    for _ in range(steps):
        pairs = surface_pairs(surf, obs, T, radius=radius)
        if pairs is None:
            break
        T = gauss_newton_plane_step(pairs.p, pairs.q, pairs.n, T, plane_weight=pairs.plane_weight,
                                    point_weight=pairs.point_weight)
    return T


@pytest.mark.parametrize("radius", [0.02, 0.06, 1.0])
def test_icp_round_is_the_reference_loop(refine_case, radius):
    """The compiled round takes the reference's steps: surface_pairs' pairs, the plane step."""
    _, view, X, T0, _, out0 = refine_case
    surf = visible_surface(out0, view, 0.02, T0.R)
    obs = ObservedPoints.of(X, view)
    assert (~surf.covered[obs.pix[:, 1], obs.pix[:, 0]]).any() and surf.free.any()  # both silhouette kinds
    for steps in (1, 3):
        got = icp_round(surf, obs, T0, radius=radius, steps=steps)
        ref = _reference_round(surf, obs, T0, radius, steps)
        np.testing.assert_allclose(got.matrix(), ref.matrix(), rtol=0, atol=1e-10)
        assert got is not T0


def test_icp_round_without_pairs_returns_the_pose_itself(refine_case):
    """Observed points out of reach, all covered, no free-space point: no pair, no step."""
    _, view, X, T0, _, out0 = refine_case
    surf = visible_surface(out0, view, 0.02, T0.R)
    surf = dataclasses.replace(surf, covered=np.ones_like(surf.covered), free=np.zeros_like(surf.free))
    far = ObservedPoints(X + 100.0, ObservedPoints.of(X, view).pix)
    assert surface_pairs(surf, far, T0, radius=0.05) is None
    assert icp_round(surf, far, T0, radius=0.05, steps=2) is T0


def test_refinement_stops_where_the_score_stops_rising(refine_case):
    """``min_gain``: a round that gains less is kept and ends it; 0 is every round that improves."""
    mesh, view, X, T0, s0, out0 = refine_case
    kw = {"start_render": out0, "view": view, "X_obs_cam": X, "tau": 0.02, "weights": WEIGHTS, "rounds": 6,
          "icp_steps": 2, "scale_bounds": BOUNDS}
    full = refine_pose(mesh, T0, s0, **kw)
    once = refine_pose(mesh, T0, s0, min_gain=10.0, **kw)
    assert full.steps >= 2 and once.steps == 1 and once.renders == 1
    assert s0.score < once.score.score <= full.score.score
    shared = refine_pose(mesh, T0, s0, observed=ObservedPoints.of(X, view), **kw)
    np.testing.assert_array_equal(shared.T_cam_from_cad.matrix(), full.T_cam_from_cad.matrix())


def test_a_shared_render_target_changes_nothing(refine_case):
    """``verify`` with the target made once (candidate CADs) gives what it makes itself."""
    mesh, _, _, T0, _, _ = refine_case
    T1 = Transform9D(rotation_about_axis(np.array([0.0, 1.0, 0.0]), 0.3) @ T0.R, T0.t, T0.s)
    _, mask, depth, X = _scene(mesh, occluder=True)
    observation = Observation(np.zeros((CAM.height, CAM.width, 3), np.uint8), depth, mask, CAM)
    fits = [FittedView(0, "ok", T0), FittedView(1, "ok", T1)]
    kw = {"observation": observation, "X_obs_cam": X, "mesh": mesh, "surface_cad": None, "cfg": VerifyConfig(),
          "scale_bounds": BOUNDS}
    a = verify("render", fits, **kw)
    b = verify("render", fits, target=render_target(observation, X, CFG), **kw)
    assert a.to_dict() == b.to_dict()
    np.testing.assert_array_equal(a.T_cam_from_cad.matrix(), b.T_cam_from_cad.matrix())
