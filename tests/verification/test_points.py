"""Point-agreement verification (verification.points) and the one entry, verification.verify."""

import numpy as np
import pytest

from sufleca.config import PointAgreementConfig, VerifyConfig
from sufleca.render.mesh import Mesh
from sufleca.types import Camera, Observation, Transform9D
from sufleca.verification import FittedView, PointsOutcome, verify, verify_points

CAM = Camera(500.0, 500.0, 63.5, 63.5, 128, 128)


def _box_surface(n=4000, seed=0):
    """Samples (n,3) of the surface of the box [-0.2, 0.2] x [0, 0.5] x [-0.1, 0.1] (CAD frame)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-0.2, 0.0, -0.1]), np.array([0.2, 0.5, 0.1])
    P = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    P[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return P


def test_the_better_pose_wins_by_more_than_the_margin_and_failed_fits_are_recorded():
    P = _box_surface()
    T_true = Transform9D.rigid(np.eye(3), [0.0, -0.25, 2.0])
    X = T_true.apply(P[::3])
    T_off = Transform9D.rigid(np.eye(3), [0.15, -0.25, 2.0])
    fits = [FittedView(0, "ok", T_off), FittedView(1, "ransac_failed"), FittedView(2, "ok", T_true)]
    depth = np.zeros((128, 128), np.float32)
    out = verify_points(fits, X, surface_cad=P, depth=depth, camera=CAM, up_cad=np.array([0.0, 1.0, 0.0]),
                        cfg=PointAgreementConfig())
    assert isinstance(out, PointsOutcome) and out.view == 2 and out.T_cam_from_cad is T_true
    assert out.chosen.agreement == pytest.approx(1.0) and out.choice_score == out.chosen.score
    assert out.confident is None and out.json_block() is None
    diag = out.json_diagnostics()
    assert [e["view"] for e in diag["verify"]] == [0, 1, 2]
    assert diag["verify"][1] == {"view": 1, "status": "ransac_failed", "agreement": None}
    assert diag["verify_score"] == out.chosen.score and diag["turn_deg"] == 0 and diag["verify_tau"] == out.tau
    # margin 1: the first fit stands whatever the others score
    first = verify_points(fits, X, surface_cad=P, depth=depth, camera=CAM, up_cad=np.array([0.0, 1.0, 0.0]),
                          cfg=PointAgreementConfig(margin=1.0))
    assert first.view == 0
    # no fit succeeded: nothing chosen, the failures recorded
    none = verify_points(fits[1:2], X, surface_cad=P, depth=depth, camera=CAM, up_cad=np.array([0.0, 1.0, 0.0]),
                         cfg=PointAgreementConfig())
    assert none.chosen is None and none.view is None and none.json_diagnostics()["verify"][0]["status"] == "ransac_failed"


def test_verify_dispatches_on_the_mode():
    P = _box_surface()
    mesh = Mesh(P[:3] * 0 + np.eye(3), np.array([[0, 1, 2]]))
    obs = Observation(np.zeros((128, 128, 3), np.uint8), np.ones((128, 128), np.float32),
                      np.ones((128, 128), bool), CAM)
    T = Transform9D.rigid(np.eye(3), [0.0, 0.0, 2.0])
    kw = {"observation": obs, "X_obs_cam": T.apply(P), "mesh": mesh, "surface_cad": P,
          "scale_bounds": (0.05, 5.0, 2.0)}
    out = verify("points", [FittedView(0, "ok", T)], cfg=VerifyConfig(mode="points"), **kw)
    assert isinstance(out, PointsOutcome) and out.mode == "points" and out.view == 0
    # render-and-compare with no successful fit: nothing to verify
    assert verify("render", [FittedView(0, "too_few_matches")], cfg=VerifyConfig(), **kw) is None
    with pytest.raises(ValueError, match="pixels"):
        verify("pixels", [], cfg=VerifyConfig(), **kw)
