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
    chosen = [c for c in data["candidates"] if c["chosen"]]  # the default --verify-top (8) aligns both CADs
    assert data["cad"] == (chosen[0]["mesh_path"] if chosen else data["retrieval"][0]["mesh_path"])
    missing = run_cli("align", *base_args(inputs, **{"--cad": None}), "--out", tmp_path / "o2")
    assert missing.returncode == 2 and "--index" in missing.stderr


def _one_line_error(res, needle):
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr


def _hardening_inputs(d):
    depth_m = np.load(d / "depth.npy")
    Image.fromarray(np.clip(depth_m * 50, 0, 255).astype(np.uint8)).save(d / "depth8.png")
    Image.fromarray(np.round(depth_m).astype(np.uint16)).save(d / "depth_metres_u16.png")
    np.save(d / "depth_mm.npy", depth_m * 1000)
    (d / "not_torch.pt").write_text("this is not a torch file\n")
    (d / "a_file").write_text("x")
    from sufleca.render.mesh import load_mesh

    save_mesh(load_mesh(d / "chair.ply").scaled(1000.0), d / "chair_mm.ply")
    return {
        "8-bit depth": ({"--depth": d / "depth8.png"}, "8-bit"),
        "metres in uint16": ({"--depth": d / "depth_metres_u16.png"}, "--depth-scale 1"),
        "millimetres in npy": ({"--depth": d / "depth_mm.npy"}, "--depth-scale 1000"),
        "CAD in millimetres": ({"--cad": d / "chair_mm.ply"}, "--cad-scale 0.001"),
        "device banana": ({"--device": "banana"}, "banana"),
        "model not a torch file": ({"--model": d / "not_torch.pt"}, "not_torch.pt"),
        "out is a file": ({"--out": d / "a_file"}, "a_file"),
        "gravity not a vector": ({"--gravity": "0,1"}, "--gravity"),
    }


@pytest.mark.parametrize("case", ["8-bit depth", "metres in uint16", "millimetres in npy", "CAD in millimetres",
                                  "device banana", "model not a torch file", "out is a file",
                                  "gravity not a vector"])
def test_hardening_bad_input_exit_2_one_line(inputs, tmp_path, case):
    over, needle = _hardening_inputs(inputs)[case]
    over.setdefault("--out", tmp_path / "o")
    res = run_cli("align", *base_args(inputs, **over))
    _one_line_error(res, needle)
    if case == "out is a file":  # refused before any work: no render pool was built for it
        assert "wrote" not in res.stdout


def test_cuda_on_a_cpu_build_is_one_line(inputs, tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the CPU-build refusal cannot be seen here")
    res = run_cli("align", *base_args(inputs, **{"--device": "cuda"}), "--out", tmp_path / "o")
    _one_line_error(res, "CUDA")


def test_cad_scale_and_millimetre_depth_align(inputs, tmp_path):
    """The hints of the refusals work: --cad-scale 0.001 and --depth-scale 1000 on .npy millimetres."""
    over = {"--cad": inputs / "chair_mm.ply", "--depth": inputs / "depth_mm.npy", "--depth-scale": 1000}
    _hardening_inputs(inputs)
    res = run_cli("align", *base_args(inputs, **over), "--cad-scale", 0.001, "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    assert data["status"] not in ("insufficient_observation", "scale_out_of_range")
    assert data["cad_scale"] == 0.001
    assert data["diagnostics"]["scale_ratio"] == pytest.approx(1.0, rel=0.3)


def test_failed_status_without_points_exit_0(inputs, tmp_path):
    """A 9-pixel mask: insufficient_observation, exit 0, result.json and overlay written, no scene."""
    mask = np.zeros((480, 640), np.uint8)
    ys, xs = np.nonzero(np.asarray(Image.open(inputs / "mask.png")))
    cy, cx = int(np.median(ys)), int(np.median(xs))
    mask[cy - 1:cy + 2, cx - 1:cx + 2] = 1
    Image.fromarray(mask).save(tmp_path / "tiny.png")
    out = tmp_path / "o"
    out.mkdir()
    (out / "scene.glb").write_bytes(b"stale")
    res = run_cli("align", *base_args(inputs, **{"--mask": tmp_path / "tiny.png"}), "--out", out)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    data = json.loads((out / "result.json").read_text())
    assert data["status"] == "insufficient_observation"
    assert (out / "overlay.png").stat().st_size > 0
    assert not (out / "scene.glb").exists()  # nothing to show; the stale file is gone
    assert "nothing to show" in res.stdout


def test_no_unit_check_gives_a_scale_status(inputs, tmp_path):
    """With the check off, a CAD in millimetres is a failure status naming the units, not an error."""
    _hardening_inputs(inputs)
    res = run_cli("align", *base_args(inputs, **{"--cad": inputs / "chair_mm.ply"}), "--no-unit-check",
                  "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    assert data["status"] == "scale_out_of_range"
    assert "millimetres" in data["message"]


def test_gravity_reaches_the_verification(inputs, tmp_path):
    """--gravity (camera frame, down) gives the upright prior the scene's up: recorded in result.json."""
    res = run_cli("align", *base_args(inputs), "--gravity", "0,2,0", "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    if data["status"] == "ok":
        assert data["verification"]["up_cam"] == [0.0, -1.0, 0.0]
        assert isinstance(data["confident"], bool)
    else:
        assert data["confident"] is False


@pytest.mark.parametrize("case", ["degenerate CAD", "skewed K"])
def test_degenerate_cad_and_skewed_intrinsics_exit_2_one_line(inputs, tmp_path, case):
    """Issue #24: a CAD whose faces all have zero area, and a K with skew, are refused naming the file
    (a degenerate CAD used to go on to report '0 matches')."""
    import trimesh

    if case == "degenerate CAD":
        V = np.array([[0, 0, 0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [0, 1, 0]])
        flat = trimesh.Trimesh(V, [[0, 1, 2], [3, 3, 0], [2, 1, 0]], process=False)
        (tmp_path / "flat.ply").write_bytes(flat.export(file_type="ply"))
        over, needle = {"--cad": tmp_path / "flat.ply"}, "flat.ply"
    else:
        (tmp_path / "skew.json").write_text(json.dumps({"K": [[577.9, 4.0, 319.5], [0, 577.9, 239.5], [0, 0, 1]]}))
        over, needle = {"--intrinsics": tmp_path / "skew.json"}, "skew.json: K[0][1] (skew) = 4"
    res = run_cli("align", *base_args(inputs, **over), "--out", tmp_path / "o")
    _one_line_error(res, needle)
    if case == "degenerate CAD":
        assert "degenerate" in res.stderr


def test_a_frame_beyond_the_pixel_budget_is_a_note_line(inputs, tmp_path):
    """max_pixels below the frame's 640x480: aligned at 320x240, one note line, and the pictures and
    the camera of result.json at that resolution (the poses need no conversion)."""
    (tmp_path / "budget.yaml").write_text("max_pixels: 76800\n")
    res = run_cli("align", *base_args(inputs), "--config", tmp_path / "budget.yaml", "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    notes = [line for line in res.stdout.splitlines() if line.startswith("note:")]
    assert notes == ["note: 640x480 frame processed at 320x240 (max_pixels 76800)"]
    data = json.loads((tmp_path / "o" / "result.json").read_text())
    assert data["diagnostics"]["resized"] == {"from": [640, 480], "to": [320, 240], "max_pixels": 76800}
    assert (data["camera"]["width"], data["camera"]["height"]) == (320, 240)
    assert Image.open(tmp_path / "o" / "overlay.png").size == Image.open(tmp_path / "o" / "image.png").size == (320, 240)
