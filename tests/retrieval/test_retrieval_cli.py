import json

import numpy as np
import pytest
from PIL import Image

from sufleca.cli import main
from sufleca.data.procedural import make_object
from sufleca.render.mesh import load_mesh, save_mesh
from sufleca.retrieval import TemplateConfig, load_index
from sufleca.retrieval.templates import template_poses


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("meshes")
    for cat, seeds in (("bin", (0, 1)), ("display", (0, 1))):
        for s in seeds:
            (root / cat).mkdir(exist_ok=True)
            save_mesh(make_object(cat, s).mesh, root / cat / f"{cat}_{s}.ply")
    return root


def save_template_query(mesh_path, index, view, renderer_for, folder):
    """Write folder/img.png and folder/mask.png: the mesh rendered exactly as the index's template ``view``."""
    mesh = load_mesh(mesh_path)
    tc = index.template_config
    side = round(tc.render_scale * index.input_size)
    camera, poses, near, far = template_poses(mesh, tc, side)
    r = renderer_for(side).render(camera, [(mesh, poses[view])], background=tc.background, near=near, far=far,
                                  flat_color=tc.shade_grey, ambient=tc.ambient)
    Image.fromarray(r.rgb).save(folder / "img.png")
    Image.fromarray((r.instance > 0).astype(np.uint8) * 255).save(folder / "mask.png")


def test_index_build_info_and_retrieve(mesh_dir, tmp_path, capsys, renderer_for):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("templates:\n  views_per_ring: [8]\n  distance_factors: [1.0]\nindex:\n  pool_p: 2.0\n")
    out = tmp_path / "lib.idx"
    assert main(["index", "build", str(mesh_dir), "--out", str(out), "--model", "random", "--config", str(cfg),
                 "--no-progress"]) == 0
    assert "indexed 4 CADs (32 templates, 2 categories: bin, display)" in capsys.readouterr().out
    assert main(["index", "info", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_cads"] == 4 and info["categories"] == {"bin": 2, "display": 2}
    index = load_index(out)
    assert index.template_config == TemplateConfig(views_per_ring=(8,), distance_factors=(1.0,))
    assert index.index_config.pool_p == 2.0

    # query: the exact template render of display_1, view 5 (grey, template pose) -> itself, score 1
    save_template_query(mesh_dir / "display" / "display_1.ply", index, 5, renderer_for, tmp_path)
    res = tmp_path / "res"
    argv = ["retrieve", "--image", str(tmp_path / "img.png"), "--mask", str(tmp_path / "mask.png"), "--index",
            str(out), "--model", "random", "--top", "3", "--out", str(res)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].split() == ["rank", "cad_id", "category", "score", "coarse", "view"]
    assert printed.splitlines()[1].split()[:3] == ["1", "display/display_1", "display"]
    payload = json.loads((res / "retrieval.json").read_text())
    top = payload["hits"][0]
    assert top["cad_id"] == "display/display_1" and top["best_view"] == 5 and top["score"] > 0.99  # float16 patches, other patch subsets
    assert top["mesh_path"] == str((mesh_dir / "display" / "display_1.ply").resolve())
    assert len(payload["hits"]) == 3 and payload["index_key"] == index.key
    # the category gate
    assert main(argv + ["--category", "bin"]) == 0
    capsys.readouterr()
    payload = json.loads((res / "retrieval.json").read_text())
    assert [h["category"] for h in payload["hits"]] == ["bin", "bin"]
    # invalid input: exit 2 with one line
    assert main(argv + ["--category", "sofa"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sofa" in err[0] and "known categories: bin, display" in err[0]


def test_cli_refuses_stale_index_and_bad_input(mesh_dir, tmp_path, capsys, synthetic_index):
    idx = synthetic_index()  # built "with" weights aaaa
    path = idx.save(tmp_path / "stale.idx")
    img = np.zeros((32, 32, 3), np.uint8)
    Image.fromarray(img).save(tmp_path / "img.png")
    m = np.zeros((32, 32), np.uint8)
    m[8:20, 8:20] = 255
    Image.fromarray(m).save(tmp_path / "mask.png")
    base = ["retrieve", "--image", str(tmp_path / "img.png"), "--mask", str(tmp_path / "mask.png"), "--index",
            str(path), "--model", "random", "--out", str(tmp_path / "o")]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "rebuild it with `sufleca index build`" in err and len(err.strip().splitlines()) == 1
    Image.fromarray(np.zeros((32, 32), np.uint8)).save(tmp_path / "empty.png")
    assert main(base[:4] + [str(tmp_path / "empty.png")] + base[5:]) == 2
    assert "no nonzero pixel" in capsys.readouterr().err
    assert main(["index", "build", str(tmp_path / "nope"), "--out", str(tmp_path / "x.idx"), "--model", "random"]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_train_head_then_index_and_retrieve_with_it(mesh_dir, tmp_path, capsys, renderer_for):
    renderer_for(140)  # skips without an OpenGL context
    cfg = tmp_path / "head.yaml"
    cfg.write_text("cads_per_category: 1\nqueries_per_cad: 1\nval_cads_per_category: 1\nval_queries_per_cad: 1\n"
                   "scenes: 1\nval_scenes: 1\nscene_views: 1\nsteps: 4\neval_every: 2\nbatch_cads: 4\n"
                   "head: {hidden: 16, layers: 1, out_dim: 8, position_freqs: 1}\n")
    run = tmp_path / "run"
    assert main(["index", "train-head", "--out", str(run), "--model", "random", "--config", str(cfg),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "val (pooled best view, " in out and (run / "head.pt").is_file()
    hist = json.loads((run / "history.json").read_text())
    assert hist["n_train_cads"] >= 9 and hist["history"]["steps"] == [2, 4]  # 9 object CADs + a scene's
    assert hist["train_config"]["head"]["in_dim"] == 32  # taken from the model
    icfg = tmp_path / "cfg.yaml"
    icfg.write_text("templates:\n  views_per_ring: [8]\n  distance_factors: [1.0]\n")
    idx = tmp_path / "lib.idx"
    assert main(["index", "build", str(mesh_dir), "--out", str(idx), "--model", "random", "--head",
                 str(run / "head.pt"), "--config", str(icfg), "--no-progress"]) == 0
    capsys.readouterr()
    index = load_index(idx)
    assert index.dim == 8 and index.meta["featurizer"] == "HeadFeaturizer"
    # the exact template render of bin_0, view 3, retrieves bin_0 with the head picked from the index
    save_template_query(mesh_dir / "bin" / "bin_0.ply", index, 3, renderer_for, tmp_path)
    argv = ["retrieve", "--image", str(tmp_path / "img.png"), "--mask", str(tmp_path / "mask.png"), "--index",
            str(idx), "--model", "random", "--top", "2", "--out", str(tmp_path / "res"), "--head"]
    assert main([*argv, str(run / "head.pt")]) == 0
    capsys.readouterr()
    top = json.loads((tmp_path / "res" / "retrieval.json").read_text())["hits"][0]
    assert top["cad_id"] == "bin/bin_0" and top["best_view"] == 3 and top["score"] > 0.99
    assert index.meta["head_path"] == str((run / "head.pt").resolve())
    assert main([*argv, "auto"]) == 0  # auto: the head file the index records
    assert main([*argv, "none"]) == 2  # without the head the index is stale: one line
    err = capsys.readouterr().err.strip().splitlines()
    assert "rebuild it" in err[-1]
