"""``sufleca align`` as a user runs it: files in, result.json / overlay.png / scene.glb out."""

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


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "sufleca", *map(str, args)], capture_output=True, text=True, check=False,
                          cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("align_inputs")
    mesh = make_object("chair", 5).mesh
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    eye = mesh.center + 2.4 * np.array([np.sin(2.2), 0.4, np.cos(2.2)])
    T = compose(look_at(eye, mesh.center, np.array([0.0, 1.0, 0.0])), Transform9D.identity())
    out = Renderer(640, 480).render(cam, [(mesh, T)], background=(120, 110, 100))
    Image.fromarray(out.rgb).save(d / "rgb.png")
    Image.fromarray(np.round(out.depth * 1000).astype(np.uint16)).save(d / "depth.png")
    Image.fromarray((out.instance * 7).astype(np.uint8)).save(d / "mask.png")
    np.save(d / "depth.npy", out.depth)
    (d / "K.json").write_text(json.dumps({"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}))
    save_mesh(mesh, d / "chair.ply")
    return d


def base_args(d, **over):
    args = {"--image": d / "rgb.png", "--depth": d / "depth.png", "--mask": d / "mask.png",
            "--intrinsics": d / "K.json", "--cad": d / "chair.ply", "--model": "random",
            "--pool-cache": d / "pools"}
    args.update(over)
    flat = []
    for k, v in args.items():
        if v is not None:
            flat += [k, v]
    return flat


def test_align_writes_three_files(inputs, tmp_path):
    res = run_cli("align", *base_args(inputs), "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    assert data["status"] in ("ok", "too_few_matches", "ransac_failed")
    for key in ("R", "t", "s", "T_cam_from_cad", "fit_score", "view", "n_correspondences", "n_inliers",
                "timings_ms", "config_hash"):
        assert key in data
    assert (tmp_path / "o" / "overlay.png").stat().st_size > 0
    assert (tmp_path / "o" / "scene.glb").read_bytes()[:4] == b"glTF"


def test_align_instance_id_and_npy_depth(inputs, tmp_path):
    res = run_cli("align", *base_args(inputs, **{"--depth": inputs / "depth.npy"}), "--instance", 7,
                  "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "o" / "result.json").read_text())["status"] != "insufficient_observation"


def _bad_inputs(d):
    Image.fromarray(np.zeros((100, 100), np.uint8)).save(d / "small_mask.png")
    Image.fromarray(np.zeros((480, 640), np.uint16)).save(d / "zero_depth.png")
    (d / "broken.obj").write_text("v 1 2\nf 1 2 3\n")
    return {
        "missing file": ({"--image": d / "nope.png"}, "nope.png"),
        "mask size": ({"--mask": d / "small_mask.png"}, "small_mask.png"),
        "intrinsics outside": ({"--intrinsics": "577,577,900,240"}, "outside"),
        "no valid depth in mask": ({"--depth": d / "zero_depth.png"}, "no valid pixel inside the mask"),
        "unreadable mesh": ({"--cad": d / "broken.obj"}, "broken.obj"),
    }


@pytest.mark.parametrize("case", ["missing file", "mask size", "intrinsics outside", "no valid depth in mask",
                                  "unreadable mesh"])
def test_invalid_input_exit_2_one_line(inputs, tmp_path, case):
    over, needle = _bad_inputs(inputs)[case]
    res = run_cli("align", *base_args(inputs, **over), "--out", tmp_path / "o")
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr


def test_align_with_index_retrieves_then_aligns(inputs, tmp_path):
    lib = tmp_path / "lib" / "chair"
    lib.mkdir(parents=True)
    save_mesh(make_object("chair", 5).mesh, lib / "a.ply")
    save_mesh(make_object("chair", 6).mesh, lib / "b.ply")
    built = run_cli("index", "build", tmp_path / "lib", "--out", tmp_path / "index", "--model", "random")
    assert built.returncode == 0, built.stderr
    res = run_cli("align", *base_args(inputs, **{"--cad": None}), "--index", tmp_path / "index",
                  "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    assert {h["cad_id"] for h in data["retrieval"]} == {"chair/a", "chair/b"}
    assert data["cad"] == data["retrieval"][0]["mesh_path"]
    missing = run_cli("align", *base_args(inputs, **{"--cad": None}), "--out", tmp_path / "o2")
    assert missing.returncode == 2 and "--index" in missing.stderr
