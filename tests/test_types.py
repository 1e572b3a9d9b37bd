import json

import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.types import AlignmentResult, Camera, Observation, Transform9D


def test_camera_validation():
    with pytest.raises(InputError, match="fx"):
        Camera(float("nan"), 500, 320, 240, 640, 480)
    with pytest.raises(InputError, match="outside"):
        Camera(500, 500, 700, 240, 640, 480)
    cam = Camera(500, 510, 319.5, 239.5, 640, 480)
    np.testing.assert_allclose(Camera.from_K(cam.K, 640, 480).K, cam.K)


def test_camera_resized_maps_pixel_centres():
    cam = Camera(500, 500, 319.5, 239.5, 640, 480)
    small = cam.resized(320, 240)
    assert small.fx == 250 and small.cx == pytest.approx(159.5)


def test_transform_apply_and_matrix():
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T = Transform9D(R, np.array([1.0, 2, 3]), np.array([2.0, 1, 0.5]))
    X = np.array([[1.0, 1, 1]])
    np.testing.assert_allclose(T.apply(X), [[1 - 1, 2 + 2, 3 + 0.5]])
    Xh = np.c_[X, np.ones(1)]
    np.testing.assert_allclose((T.matrix() @ Xh.T).T[:, :3], T.apply(X))


def test_transform_rejects_bad():
    with pytest.raises(InputError, match="rotation"):
        Transform9D(np.ones((3, 3)), np.zeros(3), np.ones(3))
    with pytest.raises(InputError, match="scales"):
        Transform9D(np.eye(3), np.zeros(3), np.array([1, 0, 1.0]))
    with pytest.raises(InputError, match="NaN"):
        Transform9D(np.eye(3), np.array([0, np.nan, 0]), np.ones(3))


def test_transform_rotation_check_matches_its_definition():
    """R is accepted exactly when np.allclose(R R^T, I, atol=1e-5) and det R >= 0, also within a
    hair of the tolerance (perturbed rotations, reflections, rescaled rotations)."""
    rng = np.random.default_rng(3)
    accepted = rejected = 0
    for i in range(3000):
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        kind = i % 4
        if kind == 1:
            R = R + rng.normal(0, 10 ** rng.uniform(-7, -4.5), (3, 3))
        elif kind == 2:
            R = R * np.array([1, 1, -1])
        elif kind == 3:
            R = R * (1 + rng.normal(0, 1e-5))
        expected = np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) >= 0
        try:
            Transform9D(R, np.zeros(3), np.ones(3))
            ok = True
        except InputError:
            ok = False
        assert ok == expected, (i, R)
        accepted += ok
        rejected += not ok
    assert accepted > 1000 and rejected > 1000


def test_observation_shape_checks():
    cam = Camera(50, 50, 15.5, 11.5, 32, 24)
    img = np.zeros((24, 32, 3), np.uint8)
    with pytest.raises(InputError, match="mask"):
        Observation(img, np.zeros((24, 32)), np.zeros((20, 32), bool), cam)
    with pytest.raises(InputError, match="image"):
        Observation(img[..., 0], np.zeros((24, 32)), np.zeros((24, 32), bool), cam)
    obs = Observation(img, np.full((24, 32), np.nan), np.ones((24, 32)), cam)
    assert obs.depth.dtype == np.float32 and np.all(obs.depth == 0) and obs.mask.dtype == bool


def test_result_json_fields():
    T = Transform9D.identity()
    res = AlignmentResult("ok", T, fit_score=3.5, view=2, n_correspondences=40, n_inliers=30,
                          timings_ms={"total": 12.0}, config_hash="abc")
    d = json.loads(res.to_json())
    assert set(d) >= {"status", "R", "t", "s", "T_cam_from_cad", "fit_score", "view", "n_correspondences",
                      "n_inliers", "timings_ms", "config_hash"}
    assert set(d["timings_ms"]) == {"featurize", "render_select", "match", "filter", "ransac", "verify",
                                     "total"}
    fail = AlignmentResult("too_few_matches").to_dict()
    assert fail["R"] is None and fail["fit_score"] is None
    with pytest.raises(ValueError):
        AlignmentResult("weird")


def test_result_json_is_strict_even_with_infinite_diagnostics():
    """A view that sees nothing scores -inf: result.json must still be strict JSON (null there)."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    r = AlignmentResult("too_few_matches", fit_score=float("-inf"),
                        diagnostics={"view_scores": [float("-inf"), 0.5, np.float32(0.25)],
                                     "verify": [{"agreement": float("nan"), "view": np.int64(2)}],
                                     "matrix": np.array([[1.0, np.inf]])})
    data = json.loads(r.to_json(), parse_constant=refuse)
    assert data["fit_score"] is None
    assert data["diagnostics"]["view_scores"] == [None, 0.5, 0.25]
    assert data["diagnostics"]["verify"] == [{"agreement": None, "view": 2}]
    assert "matrix" not in data["diagnostics"]  # arrays stay in memory (lifted points, inliers)
    assert data["uncertainty"] is None


def test_camera_from_K_refuses_what_it_cannot_represent():
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    cam = Camera.from_K(K, 640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (500, 510, 320, 240)
    assert Camera.from_K(K + [[0, 4e-4, 0], [4e-4, 0, 0], [0, 0, 1e-10]], 640, 480) == cam  # within tolerance
    bad = {(0, 1): (1.0, r"intrinsics: K\[0\]\[1\] \(skew\) = 1, but only zero skew"),
           (1, 0): (0.01, r"intrinsics: K\[1\]\[0\] = 0\.01, must be 0"),
           (2, 2): (2.0, r"intrinsics: K last row = \(0, 0, 2\)"),
           (2, 0): (1e-6, r"intrinsics: K last row = \(1e-06, 0, 1\)")}
    for (i, j), (value, needle) in bad.items():
        Kb = K.copy()
        Kb[i, j] = value
        with pytest.raises(InputError, match=needle):
            Camera.from_K(Kb, 640, 480)
    Kb = K.copy()
    Kb[2, 2] = 0
    with pytest.raises(InputError, match=r"intrinsics: cam\.txt: K last row = \(0, 0, 0\)"):
        Camera.from_K(Kb, 640, 480, source="cam.txt")
    with pytest.raises(InputError, match=r"intrinsics: cam\.txt: focal lengths"):
        Camera.from_K(K * [[-1], [1], [1]], 640, 480, source="cam.txt")
    with pytest.raises(InputError, match=r"intrinsics: cam\.txt: K: contains NaN"):
        Camera.from_K(K * np.nan, 640, 480, source="cam.txt")
