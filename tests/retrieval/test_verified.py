"""Retrieval decided by geometry (retrieval.verified, `sufleca align --index --verify-top K`): a case
where the descriptor ranking puts a wrong CAD first and the verified fit picks the rendered one."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from sufleca.data.procedural import make_object
from sufleca.geometry.transforms import compose
from sufleca.render.mesh import save_mesh
from sufleca.render.renderer import Renderer
from sufleca.render.views import look_at
from sufleca.types import Camera, Transform9D

TRUE, OTHERS = 11, (19, 17)  # cabinets: with the default model's own descriptors (--head none) s19 ranks first


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sufleca", *map(str, args)], capture_output=True, text=True,
                          check=False, timeout=600)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("verified")
    lib = d / "lib" / "cabinet"
    lib.mkdir(parents=True)
    for seed in (TRUE, *OTHERS):
        save_mesh(make_object("cabinet", seed).mesh, lib / f"s{seed}.ply")
    mesh = make_object("cabinet", TRUE).mesh
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    eye = mesh.center + 2.4 * np.array([np.sin(2.2), 0.4, np.cos(2.2)])
    T = compose(look_at(eye, mesh.center, np.array([0.0, 1.0, 0.0])), Transform9D.identity())
    renderer = Renderer(640, 480)
    out = renderer.render(cam, [(mesh, T)], background=(120, 110, 100))
    renderer.release()
    Image.fromarray(out.rgb).save(d / "rgb.png")
    Image.fromarray(np.round(out.depth * 1000).astype(np.uint16)).save(d / "depth.png")
    Image.fromarray((out.instance * 255).astype(np.uint8)).save(d / "mask.png")
    (d / "K.json").write_text(json.dumps({"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}))
    built = run_cli("index", "build", d / "lib", "--out", d / "index", "--head", "none", "--no-progress")
    assert built.returncode == 0, built.stderr
    return d


def _align(d, out, *extra):
    res = run_cli("align", "--image", d / "rgb.png", "--depth", d / "depth.png", "--mask", d / "mask.png",
                  "--intrinsics", d / "K.json", "--pool-cache", d / "pools", "--out", out, *extra)
    assert res.returncode == 0, res.stderr
    return json.loads((out / "result.json").read_text()), res.stdout


@pytest.mark.slow
def test_verified_retrieval_picks_the_rendered_cad_over_the_descriptor_ranking(case, tmp_path):
    data, stdout = _align(case, tmp_path / "k3", "--index", case / "index", "--head", "none", "--verify-top", "3")
    cands = data["candidates"]
    assert [c["rank"] for c in cands] == [1, 2, 3]
    assert cands[0]["cad_id"] != f"cabinet/s{TRUE}"  # the constructed case: descriptors rank a wrong CAD first
    assert {c["cad_id"] for c in cands} == {f"cabinet/s{s}" for s in (TRUE, *OTHERS)}
    chosen = [c for c in cands if c["chosen"]]
    assert len(chosen) == 1 and chosen[0]["cad_id"] == f"cabinet/s{TRUE}"
    assert data["cad"] == chosen[0]["mesh_path"] and data["status"] == "ok"
    for c in cands:  # every candidate with its retrieval and verification scores and pose
        assert c["status"] == "ok" and isinstance(c["retrieval_score"], float)
        assert isinstance(c["verification_score"], float) and len(c["T_cam_from_cad"]["t"]) == 3
    assert chosen[0]["verification_score"] == max(c["verification_score"] for c in cands)
    assert "<- chosen" in stdout


@pytest.mark.slow
def test_verify_top_1_is_retrieval_then_alignment_of_the_top_cad(case, tmp_path):
    one, _ = _align(case, tmp_path / "k1", "--index", case / "index", "--head", "none", "--verify-top", "1")
    assert len(one["candidates"]) == 1 and one["candidates"][0]["rank"] == 1
    top_path = one["candidates"][0]["mesh_path"]
    assert one["cad"] == top_path
    direct, _ = _align(case, tmp_path / "direct", "--cad", top_path)
    assert one["T_cam_from_cad"] == direct["T_cam_from_cad"] and one["status"] == direct["status"]
    assert one["fit_score"] == direct["fit_score"]
    bad = run_cli("align", "--image", case / "rgb.png", "--depth", case / "depth.png", "--mask", case / "mask.png",
                  "--intrinsics", case / "K.json", "--index", case / "index", "--verify-top", "0",
                  "--out", tmp_path / "bad")
    assert bad.returncode == 2 and "--verify-top" in bad.stderr and "Traceback" not in bad.stderr


def test_candidate_times_are_each_their_own(case):
    """Each candidate's total is the shared observation plus its own stages: one candidate after
    the other (``overlap_candidates`` off), the totals less the shared part add up to the call's
    wall time, not to a running sum of the candidates before."""
    import time

    from sufleca.io import read_depth, read_image, read_mask
    from sufleca.pipeline import Aligner
    from sufleca.types import Observation

    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    obs = Observation(read_image(case / "rgb.png"), read_depth(case / "depth.png"), read_mask(case / "mask.png"), cam)
    aligner = Aligner(pool_cache=case / "pools")
    aligner.overlap_candidates = False
    meshes = [case / "lib" / "cabinet" / f"s{s}.ply" for s in (TRUE, *OTHERS)]
    aligner.align_candidates(obs, meshes)  # pools built, caches warm
    t = time.perf_counter()
    results, _ = aligner.align_candidates(obs, meshes)
    wall = (time.perf_counter() - t) * 1e3
    shared = results[0].timings_ms["featurize"]
    own = [r.timings_ms["total"] - shared for r in results]
    assert all(o > 0 for o in own)
    assert shared + sum(own) <= wall + 1.0  # a running total would count the first candidate three times
    assert shared + sum(own) > 0.5 * wall


def test_candidates_fitted_in_a_second_thread_give_the_same_results(case, monkeypatch):
    """``overlap_candidates`` (the default): each candidate's view selection and fits run in a
    second thread, in order, while this one verifies the candidates fitted before: every result
    and the choice are those of one candidate after the other."""
    import threading

    from sufleca.io import read_depth, read_image, read_mask
    from sufleca.pipeline import Aligner
    from sufleca.types import Observation

    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    obs = Observation(read_image(case / "rgb.png"), read_depth(case / "depth.png"), read_mask(case / "mask.png"), cam)
    meshes = [case / "lib" / "cabinet" / f"s{s}.ply" for s in (*OTHERS, TRUE)]
    threads = []
    real = Aligner._fit_ranked

    def fit_ranked(self, inst, *, coarse=False):
        threads.append(threading.current_thread().name)
        return real(self, inst, coarse=coarse)

    monkeypatch.setattr(Aligner, "_fit_ranked", fit_ranked)
    runs = {}
    for overlap in (True, False):
        aligner = Aligner(pool_cache=case / "pools")
        aligner.overlap_candidates = overlap
        threads.clear()
        runs[overlap] = aligner.align_candidates(obs, meshes)
        assert [t.startswith("sufleca-fit") for t in threads] == [overlap] * len(meshes)
    (ahead, chosen_ahead), (serial, chosen_serial) = runs[True], runs[False]
    assert chosen_ahead == chosen_serial == len(meshes) - 1
    assert [r.verification.to_dict() for r in ahead] == [r.verification.to_dict() for r in serial]
    for a, b in zip(ahead, serial):
        np.testing.assert_array_equal(a.T_cam_from_cad.matrix(), b.T_cam_from_cad.matrix())
        assert a.fit_score == b.fit_score and a.view == b.view
    assert not [t for t in threading.enumerate() if t.name.startswith("sufleca-fit")]


def test_coarse_to_fine_verifies_only_the_best_candidates_in_full(case):
    """``verify.refine_candidates`` = 2 of 3: every candidate's selected view is fitted and its turns
    compared; the best two by that are fitted on every view and refined, exactly as without
    coarse-to-fine; the third keeps its coarse verification. As many as candidates: the full one."""
    import time

    from sufleca.config import AlignerConfig
    from sufleca.io import read_depth, read_image, read_mask
    from sufleca.pipeline import Aligner, candidate_score
    from sufleca.types import Observation

    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    obs = Observation(read_image(case / "rgb.png"), read_depth(case / "depth.png"), read_mask(case / "mask.png"), cam)
    meshes = [case / "lib" / "cabinet" / f"s{s}.ply" for s in (*OTHERS, TRUE)]

    def run(n):
        aligner = Aligner(AlignerConfig.from_dict({"verify": {"refine_candidates": n}}), pool_cache=case / "pools")
        return aligner.align_candidates(obs, meshes)

    full, chosen_full = run(0)
    t = time.perf_counter()
    c2f, chosen = run(2)
    wall = (time.perf_counter() - t) * 1e3
    shared = c2f[0].timings_ms["featurize"]  # each candidate's time is its own, its two passes included
    assert shared + sum(r.timings_ms["total"] - shared for r in c2f) <= wall + 1.0
    assert chosen == chosen_full == len(meshes) - 1  # the rendered CAD, last in the list
    refined = [i for i, (a, b) in enumerate(zip(c2f, full)) if a.verification.to_dict() == b.verification.to_dict()]
    assert len(refined) == 2 and chosen in refined
    np.testing.assert_array_equal(c2f[chosen].T_cam_from_cad.matrix(), full[chosen].T_cam_from_cad.matrix())
    (rest,) = set(range(len(meshes))) - set(refined)  # the coarse pass only: one view's fit and its turns
    r = c2f[rest].verification
    assert r.refine_steps == 0 and {h.view for h in r.hypotheses} == {c2f[rest].view}
    assert all(candidate_score(c2f[rest]) <= candidate_score(c2f[i]) for i in refined)
    every, _ = run(len(meshes))
    assert [r.verification.to_dict() for r in every] == [r.verification.to_dict() for r in full]


def test_candidates_refine_by_their_own_min_gain(case):
    """Compared candidates end their refinement by ``verify.candidates_min_gain``, whatever
    ``verify.render.refine_min_gain`` says (that one is a single CAD's): the same verification as
    with both set alike; a single CAD through ``align_candidates`` keeps ``refine_min_gain``."""
    from sufleca.config import AlignerConfig
    from sufleca.io import read_depth, read_image, read_mask
    from sufleca.pipeline import Aligner
    from sufleca.types import Observation

    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    obs = Observation(read_image(case / "rgb.png"), read_depth(case / "depth.png"), read_mask(case / "mask.png"), cam)
    meshes = [case / "lib" / "cabinet" / f"s{s}.ply" for s in (TRUE, *OTHERS)]

    def run(single, candidates, cads=meshes):
        cfg = AlignerConfig.from_dict({"verify": {"candidates_min_gain": candidates,
                                                  "render": {"refine_min_gain": single}}})
        results, _ = Aligner(cfg, pool_cache=case / "pools").align_candidates(obs, cads)
        return [r.verification.to_dict() for r in results]

    full, stopped = run(0.0, 0.0), run(1.0, 1.0)
    assert full != stopped  # a gain of 1 ends every refinement after its first kept round
    assert run(1.0, 0.0) == full
    assert run(0.0, 1.0) == stopped
    assert run(1.0, 0.0, meshes[:1]) == stopped[:1]  # one CAD: nothing compared
