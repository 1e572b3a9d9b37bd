"""End-to-end tests of the Aligner on rendered scenes with a known answer.

The CAD is coloured by its own NOC (vertex colour = normalised CAD coordinate), so even the
training-free RandomProjectionFeaturizer gives geometry-aware descriptors: the test exercises every
stage (lift, FPS, pool, render selection, matching, filter, RANSAC, fit score) with a known pose,
independently of the trained model.
"""

import dataclasses
import json

import numpy as np
import pytest

from sufleca.config import AlignerConfig
from sufleca.data.procedural import make_object
from sufleca.errors import InputError
from sufleca.eval.errors import pose_errors
from sufleca.geometry.transforms import compose
from sufleca.models.random_features import RandomProjectionFeaturizer
from sufleca.pipeline import Aligner
from sufleca.render.mesh import Mesh
from sufleca.render.renderer import Renderer
from sufleca.render.views import look_at
from sufleca.types import Camera, Observation, ResizeNote, Transform9D


def noc_coloured(mesh: Mesh) -> Mesh:
    noc = (mesh.vertices - mesh.center) / mesh.largest_extent + 0.5
    return Mesh(mesh.vertices, mesh.faces, vertex_colors=np.clip(noc * 255, 0, 255).astype(np.uint8),
                up_axis=mesh.up_axis, name=mesh.name + "-noc")


@pytest.fixture(scope="module")
def scene():
    mesh = noc_coloured(make_object("cabinet", 3).mesh)
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    # the object scaled anisotropically in the world; a camera 2.6 m away looking slightly down
    S = Transform9D(np.eye(3), np.zeros(3), np.array([1.1, 0.9, 1.2]))
    centre = S.apply(mesh.center[None])[0]
    eye = centre + 2.6 * np.array([np.sin(0.6), 0.35, np.cos(0.6)])
    T = compose(look_at(eye, centre, np.array([0.0, 1.0, 0.0])), S)
    out = Renderer(640, 480).render(cam, [(mesh, T)], background=(90, 90, 90))
    return mesh, cam, T, out


@pytest.fixture(scope="module")
def aligner_factory(tmp_path_factory):
    feat = RandomProjectionFeaturizer()
    root = tmp_path_factory.mktemp("pools")

    def make(**overrides):
        return Aligner(AlignerConfig.from_dict(overrides), model=feat, pool_cache=root)

    return make


def _obs(scene):
    _, cam, _, out = scene
    return Observation(out.rgb, out.depth, out.instance == 1, cam)


def test_recovers_known_pose(scene, aligner_factory):
    mesh, _, T, out = scene
    assert (out.instance == 1).sum() > 5000
    res = aligner_factory().align(_obs(scene), mesh)
    assert res.status == "ok", res.message
    err = pose_errors(res.T_cam_from_cad, T, "__SYM_NONE")
    assert err.translation_m[0] < 0.05 and err.rotation_deg[0] < 5 and err.scale_pct[0] < 5
    assert np.isfinite(res.fit_score) and res.n_inliers >= 7
    timings = res.to_dict()["timings_ms"]
    assert set(timings) == {"featurize", "render_select", "match", "filter", "ransac", "verify", "total"}
    assert timings["verify"] > 0 and sum(v for k, v in timings.items() if k != "total") <= timings["total"] + 1e-6
    assert res.diagnostics["matcher"] == "mutual_knn" and "clique_size" in res.diagnostics
    art = res.artifacts  # the arrays stay in memory, out of result.json
    assert len(art.correspondences) == len(art.inliers) == res.n_correspondences and art.inliers.sum() == res.n_inliers
    assert art.X_cam.shape == (res.diagnostics["n_points"], 3) and "X_cam" not in res.to_dict()["diagnostics"]


def test_deterministic(scene, aligner_factory):
    a = aligner_factory().align(_obs(scene), scene[0])
    b = aligner_factory().align(_obs(scene), scene[0])
    np.testing.assert_array_equal(a.T_cam_from_cad.matrix(), b.T_cam_from_cad.matrix())
    assert a.fit_score == b.fit_score


@pytest.mark.parametrize("method", ["nn", "mutual_nn"])
def test_config_switches_matcher_and_filter(scene, aligner_factory, method):
    res = aligner_factory(matcher={"method": method}, filter={"enabled": False}).align(_obs(scene), scene[0])
    assert res.diagnostics["matcher"] == method
    assert res.diagnostics["filter"] is False and "clique_size" not in res.diagnostics
    assert res.config_hash != aligner_factory().config_hash


def test_insufficient_observation_is_a_status(scene, aligner_factory):
    mesh, cam, _, out = scene
    mask = np.zeros_like(out.instance, dtype=bool)
    ys, xs = np.nonzero(out.instance == 1)
    mask[ys[:100], xs[:100]] = True
    res = aligner_factory().align(Observation(out.rgb, out.depth, mask, cam), mesh)
    assert res.status == "insufficient_observation" and res.T_cam_from_cad is None
    zero = aligner_factory().align(Observation(out.rgb, np.zeros_like(out.depth), out.instance == 1, cam), mesh)
    assert zero.status == "insufficient_observation"


def test_align_many_image_mode(scene, aligner_factory):
    mesh, cam, _, out = scene
    al = aligner_factory(pool={"crop_margin": None})
    res = al.align_many(out.rgb, out.depth, cam, masks=[out.instance == 1, out.instance == 1], cads=[mesh, mesh])
    assert len(res) == 2 and all(r.status in ("ok", "too_few_matches", "ransac_failed") for r in res)


def test_prepare_then_align_prepared_is_align_many(scene, aligner_factory):
    mesh, cam, _, out = scene
    al = aligner_factory()
    masks = [out.instance == 1, np.zeros_like(out.instance, dtype=bool)]  # the second: too few points
    whole = al.align_many(out.rgb, out.depth, cam, masks=masks, cads=[mesh, mesh])
    prepared = al.prepare_many(out.rgb, out.depth, cam, masks=masks)
    split = al.align_prepared(prepared, [mesh, mesh])
    assert [r.status for r in split] == [r.status for r in whole] == ["ok", "insufficient_observation"]
    np.testing.assert_array_equal(split[0].T_cam_from_cad.matrix(), whole[0].T_cam_from_cad.matrix())
    assert split[0].fit_score == whole[0].fit_score
    with pytest.raises(InputError, match="^align_prepared: this PreparedFrame was aligned already"):
        al.align_prepared(prepared, [mesh, mesh])
    with pytest.raises(InputError, match="^align_prepared: 2 prepared instances but 1 CADs"):
        al.align_prepared(al.prepare_many(out.rgb, out.depth, cam, masks=masks), [mesh])
    with pytest.raises(InputError, match="^detection_scores: 1 scores for 2 masks"):
        al.prepare_many(out.rgb, out.depth, cam, masks=masks, detection_scores=[0.9])


def test_verify_fits_the_best_views_and_keeps_the_best_agreement(scene, aligner_factory):
    mesh, _, T, _ = scene
    points = {"turns": 1, "free_space_weight": 0.0, "refine_iters": 0}
    res = aligner_factory(verify={"mode": "points", "n_views": 3, "points": points}).align(_obs(scene), mesh)
    assert res.status == "ok", res.message
    diag = res.to_dict()["diagnostics"]
    tried = diag["verify"]
    scores = np.asarray(res.diagnostics["view_scores"])
    # the three best-scoring views, best first, each fitted
    assert [t["view"] for t in tried] == [int(v) for v in np.argsort(-scores, kind="stable")[:3]]
    ok = [t for t in tried if t["status"] == "ok"]
    kept = next(t for t in ok if t["view"] == res.view)
    # the first fitted view stands unless a later one agrees better by more than the margin
    assert diag["agreement"] == kept["agreement"] == res.verification.chosen.agreement
    assert res.verification.view == res.view and res.confident is None and res.to_dict()["verification"] is None
    assert all(t["agreement"] <= kept["agreement"] + 0.05 for t in ok)
    if kept is not ok[0]:
        assert kept["agreement"] > ok[0]["agreement"] + 0.05
    err = pose_errors(res.T_cam_from_cad, T, "__SYM_NONE")
    assert err.translation_m[0] < 0.05 and err.rotation_deg[0] < 5 and err.scale_pct[0] < 5
    # verification off is the paper's path: no verification outcome nor its diagnostics
    plain = aligner_factory(verify={"enabled": False}).align(_obs(scene), mesh)
    assert plain.verification is None and "verify" not in plain.to_dict()["diagnostics"]
    assert plain.to_dict()["verification"] is None and plain.confident is None
    assert aligner_factory().align(_obs(scene), mesh).verification.mode == "render"


def test_moved_verify_keys_fail_loudly():
    from sufleca.errors import ConfigError

    with pytest.raises(ConfigError, match=r"'turns' moved: .*verify\.points\.turns .*verify\.render\.turns"):
        AlignerConfig.from_dict({"verify": {"turns": 2}})
    with pytest.raises(ConfigError, match=r"'refine_iters' moved: .*verify\.points\.refine_iters$"):
        AlignerConfig.from_dict({"verify": {"refine_iters": 3}})
    assert AlignerConfig.from_dict({"verify": {"points": {"turns": 2}}}).verify.points.turns == 2


def test_verify_falls_back_to_the_next_view_when_a_fit_fails(scene, aligner_factory, monkeypatch):
    mesh, _, T, _ = scene
    import sufleca.pipeline as pl
    from sufleca.types import Correspondences

    real = pl.Aligner._match
    state = {"first": None}

    def failing_first(self, inst, view):  # step 6 finds no match on the first view fitted
        if state["first"] is None:
            state["first"] = view
            return Correspondences.empty()
        return real(self, inst, view)

    monkeypatch.setattr(pl.Aligner, "_match", failing_first)
    res = aligner_factory(verify={"mode": "points", "n_views": 3, "points": {"margin": 1.0}}).align(_obs(scene), mesh)
    assert res.status == "ok" and res.view != state["first"]
    verify = res.to_dict()["diagnostics"]["verify"]
    assert verify[0] == {"view": state["first"], "status": "too_few_matches", "agreement": None}
    err = pose_errors(res.T_cam_from_cad, T, "__SYM_NONE")
    assert err.rotation_deg[0] < 10
    # render-and-compare chooses among the fits that succeeded
    state["first"] = None
    res = aligner_factory().align(_obs(scene), mesh)
    assert res.status == "ok" and res.view != state["first"]
    data = res.to_dict()
    assert data["diagnostics"]["verified_views"][0] == {"view": state["first"], "status": "too_few_matches"}
    assert all(h["view"] != state["first"] for h in data["verification"]["hypotheses"])
    assert all(h.view != state["first"] for h in res.verification.hypotheses)


def test_matches_with_negative_similarity_still_align(scene, aligner_factory, monkeypatch):
    # mutual k-NN has no cosine floor: with a weak model some kept pairs have similarity < 0
    mesh, _, T, _ = scene
    import sufleca.pipeline as pl
    from sufleca.matching.matchers import Correspondences

    real = pl.match

    def some_negative(*args, **kw):
        c = real(*args, **kw)
        w = c.weights.copy()
        w[::3] = -0.2
        return Correspondences(c.q_cam, c.p_cad, w, c.target_idx, c.source_idx)

    monkeypatch.setattr(pl, "match", some_negative)
    res = aligner_factory().align(_obs(scene), mesh)
    assert res.status == "ok", res.message
    assert pose_errors(res.T_cam_from_cad, T, "__SYM_NONE").rotation_deg[0] < 5


def test_verify_turns_back_a_half_turned_fit(aligner_factory, monkeypatch):
    # a chair (front and back differ): the fit is forced to come out turned by half a turn about up;
    # with turns = 2 and the free-space term the verification turns it back
    import sufleca.pipeline as pl
    from sufleca.geometry.verify import turned_pose

    mesh = noc_coloured(make_object("chair", 1).mesh)
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    eye = mesh.center + 2.4 * np.array([np.sin(0.5), 0.45, np.cos(0.5)])
    T = look_at(eye, mesh.center, np.array([0.0, 1.0, 0.0]))
    out = Renderer(640, 480).render(cam, [(mesh, T)], background=(90, 90, 90))
    obs = Observation(out.rgb, out.depth, out.instance == 1, cam)
    real = pl.Aligner._ransac

    def turned_fit(self, corr):  # step 8's pose comes out half turned
        rr = real(self, corr)
        if rr.status == "ok":
            surface = self.pool_for(mesh).surface_cad
            T = turned_pose(rr.T, 2, lo_cad=surface.min(axis=0), hi_cad=surface.max(axis=0))
            rr = dataclasses.replace(rr, T=T, inliers=rr.inliers)
        return rr

    monkeypatch.setattr(pl.Aligner, "_ransac", turned_fit)
    plain = aligner_factory(verify={"enabled": False}).align(obs, mesh)
    assert plain.status == "ok" and pose_errors(plain.T_cam_from_cad, T, "__SYM_NONE").rotation_deg[0] > 150
    points = {"turns": 2, "free_space_weight": 1.0, "refine_iters": 5}
    res = aligner_factory(verify={"mode": "points", "n_views": 1, "points": points}).align(obs, mesh)
    assert res.status == "ok" and res.to_dict()["diagnostics"]["turn_deg"] == 180 == res.verification.chosen.turn_deg
    tried = res.to_dict()["diagnostics"]["verify"]
    assert [t["turn_deg"] for t in tried] == [0, 180] and tried[1]["score"] > tried[0]["score"] + 0.05
    assert tried[1]["free_space"] < tried[0]["free_space"]
    err = pose_errors(res.T_cam_from_cad, T, "__SYM_NONE")
    assert err.rotation_deg[0] < 10 and err.translation_m[0] < 0.05
    # render-and-compare (the default) turns it back too, refines it, and says it is confident
    res = aligner_factory().align(obs, mesh)
    ver = res.to_dict()["verification"]
    assert res.status == "ok" and ver["turn_deg"] == 180 and ver["confident"] is True and res.confident is True
    assert ver["score"] >= ver["before_refinement"]["score"] and ver["n_renders"] >= len(ver["hypotheses"])
    err = pose_errors(res.T_cam_from_cad, T, "__SYM_NONE")
    assert err.rotation_deg[0] < 3 and err.translation_m[0] < 0.02
    data = json.loads(res.to_json())
    assert data["verification"]["mode"] == "render" and data["confident"] is True and "verification" not in data["diagnostics"]


def test_upright_prior_adds_upright_hypotheses(scene, aligner_factory):
    """With the scene's up given, every fit that is tilted also comes upright, and the chosen pose's
    CAD up axis lies along the given up (the rendered cabinet stands upright)."""
    from sufleca.geometry.gravity import tilt_deg

    mesh, _, T, _ = scene
    up_true = T.R @ np.array([0.0, 1.0, 0.0])
    base = _obs(scene)
    obs = Observation(base.image, base.depth, base.mask, base.camera, up_cam=up_true)
    res = aligner_factory(verify={"render": {"tilt_weight": 1.0}}).align(obs, mesh)
    ver = res.to_dict()["verification"]
    assert res.status == "ok" and np.allclose(ver["up_cam"], up_true, atol=1e-6)
    assert all(h["tilt_deg"] is not None for h in ver["hypotheses"])
    assert any(h["upright"] for h in ver["hypotheses"]) or all(h["tilt_deg"] <= 1.0 for h in ver["hypotheses"])
    assert tilt_deg(res.T_cam_from_cad, mesh.up, up_true) < 3.0


def _upscaled(scene, k=4):
    """The scene's frame k times larger (each pixel a k x k block) with its camera."""
    _, cam, _, out = scene
    big = [np.repeat(np.repeat(a, k, axis=0), k, axis=1) for a in (out.rgb, out.depth, out.instance == 1)]
    return Observation(*big, cam.resized(cam.width * k, cam.height * k))


@pytest.mark.parametrize("budget", [640 * 480, 1000 * 750])
def test_a_frame_beyond_the_pixel_budget_aligns_at_a_reduced_resolution(scene, aligner_factory, budget):
    """4x upscaled beyond the budget: aligned at the budget's resolution (640x480 is the original
    itself, 1000x750 a non-integer factor), to the pose of the original frame, with the note."""
    mesh, _, T, _ = scene
    ref = aligner_factory().align(_obs(scene), mesh)
    res = aligner_factory(max_pixels=budget).align(_upscaled(scene), mesh)
    assert res.status == "ok", res.message
    size = [640, 480] if budget == 640 * 480 else [1000, 750]
    assert res.resized.to_dict() == {"from": [2560, 1920], "to": size, "max_pixels": budget}
    assert json.loads(res.to_json())["diagnostics"]["resized"]["to"] == size
    err = pose_errors(res.T_cam_from_cad, ref.T_cam_from_cad, "__SYM_NONE")
    assert err.translation_m[0] < 0.02 and err.rotation_deg[0] < 2 and err.scale_pct[0] < 3
    err = pose_errors(res.T_cam_from_cad, T, "__SYM_NONE")
    assert err.translation_m[0] < 0.05 and err.rotation_deg[0] < 5 and err.scale_pct[0] < 5
    if budget == 640 * 480:  # block means and nearest pixels give back the original frame exactly
        np.testing.assert_allclose(res.T_cam_from_cad.matrix(), ref.T_cam_from_cad.matrix(), atol=1e-9)


def test_a_frame_within_the_pixel_budget_is_untouched(scene, aligner_factory):
    mesh = scene[0]
    default = aligner_factory().align(_obs(scene), mesh)
    unlimited = aligner_factory(max_pixels=0).align(_obs(scene), mesh)
    np.testing.assert_array_equal(default.T_cam_from_cad.matrix(), unlimited.T_cam_from_cad.matrix())
    assert default.fit_score == unlimited.fit_score and default.resized is None
    assert "resized" not in default.to_dict()["diagnostics"]


def test_align_many_and_align_candidates_keep_the_budget(scene, aligner_factory):
    mesh, cam, _, out = scene
    al = aligner_factory(max_pixels=320 * 240)
    note = ResizeNote((640, 480), (320, 240), 320 * 240)
    many = al.align_many(out.rgb, out.depth, cam, masks=[out.instance == 1], cads=[mesh])
    candidates, _ = al.align_candidates(_obs(scene), [mesh])
    assert many[0].resized == candidates[0].resized == note


def test_extent_refit_grows_the_verified_pose_to_the_observed_extent(scene, aligner_factory):
    """Step 11: the result's pose is the verified pose with its box grown to cover the lifted
    points (``geometry.extent.cover_observed_extent`` with ``verify.extent``'s settings); disabled,
    it is the verified pose itself. With a CAD narrower than the object (x squashed by 0.7), every
    axis of the box then holds the lifted points but for the 1 % tails on either side."""
    from sufleca.geometry.extent import cover_observed_extent

    mesh = scene[0]
    narrow = Mesh(mesh.vertices * np.array([0.7, 1.0, 1.0]), mesh.faces, vertex_colors=mesh.vertex_colors,
                  up_axis=mesh.up_axis, name=mesh.name + "-narrow")
    on = aligner_factory(verify={"extent": {"percentile": 1.0}}).align(_obs(scene), narrow)
    off = aligner_factory(verify={"extent": {"enabled": False}}).align(_obs(scene), narrow)
    assert on.status == off.status == "ok"
    np.testing.assert_array_equal(off.T_cam_from_cad.matrix(), off.verification.T_cam_from_cad.matrix())
    assert on.verification.to_dict() == off.verification.to_dict()
    expect = cover_observed_extent(off.T_cam_from_cad, on.artifacts.X_cam, np.asarray(narrow.bounds),
                                   percentile=1.0, max_change=1.5)
    np.testing.assert_allclose(on.T_cam_from_cad.matrix(), expect.matrix(), atol=1e-12)
    assert np.all(on.T_cam_from_cad.s >= off.T_cam_from_cad.s - 1e-12)
    X, T = on.artifacts.X_cam, on.T_cam_from_cad
    Y = ((X - T.t) @ T.R) / T.s  # the lifted points in the CAD frame: inside its box but for the tails
    lo, hi = np.asarray(narrow.bounds)
    inside = ((Y >= lo - 1e-9) & (Y <= hi + 1e-9)).mean(axis=0)
    assert np.all(inside >= 0.98 - 1e-3), inside


def test_support_sets_the_box_down_on_the_floor_without_the_upright_prior(aligner_factory):
    """Step 12: with a floor in view, the result is the verified (and extent-refitted) pose set down
    on the surface ``geometry.support`` finds along the scene's up, estimated from the depth map;
    that estimate does not turn on the upright prior (verification unchanged); disabled, the pose is
    left as it was. The surface found is the floor the cabinet stands on."""
    import trimesh

    from sufleca.geometry.support import rest_on_support

    mesh = noc_coloured(make_object("cabinet", 3).mesh)
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    lo = np.asarray(mesh.bounds)[0]
    on_floor = Transform9D(np.eye(3), np.array([0.0, -lo[1], 0.0]), np.ones(3))  # its bottom on y = 0
    centre = on_floor.apply(mesh.center[None])[0]
    eye = centre + 2.6 * np.array([np.sin(0.6), 0.45, np.cos(0.6)])
    T_cw = look_at(eye, centre, np.array([0.0, 1.0, 0.0]))
    slab = trimesh.creation.box((12.0, 0.02, 12.0))
    floor = Mesh(slab.vertices - np.array([0.0, 0.01, 0.0]), slab.faces, name="floor")
    out = Renderer(640, 480).render(cam, [(floor, T_cw), (mesh, compose(T_cw, on_floor))], background=(90, 90, 90))
    obs = Observation(out.rgb, out.depth, out.instance == 2, cam)
    on = aligner_factory().align(obs, mesh)
    off = aligner_factory(verify={"support": {"enabled": False}}).align(obs, mesh)
    assert on.status == off.status == "ok"
    assert on.verification.to_dict() == off.verification.to_dict()
    assert "support_m" not in off.diagnostics
    up_cam = T_cw.R @ np.array([0.0, 1.0, 0.0])
    floor_height = float(T_cw.t @ up_cam)  # the world origin (on the floor) along up, camera frame
    assert abs(on.diagnostics["support_m"] - floor_height) < 0.02
    from sufleca.geometry.gravity import estimate_up

    up_est = estimate_up(out.depth, cam)
    expect = rest_on_support(off.T_cam_from_cad, np.asarray(mesh.bounds), mesh.up, up_est, on.diagnostics["support_m"],
                             X_obj_cam=on.artifacts.X_cam)
    np.testing.assert_allclose(on.T_cam_from_cad.matrix(), expect.matrix(), atol=1e-12)
    bottom = on.T_cam_from_cad.apply(np.array([[mesh.center[0], lo[1], mesh.center[2]]]))[0]
    assert abs(float(bottom @ up_est) - floor_height) < 0.03  # the box's bottom on the floor
