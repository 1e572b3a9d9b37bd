"""Start-up of a one-shot ``sufleca align`` (issue #28): what a fresh process imports, and the numba warm-up.

Every check that looks at ``sys.modules`` runs a fresh interpreter: this one has imported
everything. The time itself is measured by ``bench/bench_startup.py``, never here.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sufleca.cli import COMMAND_MODULES
from sufleca.warmup import KERNEL_MODULES, kernel_report, kernels

SRC = Path(__file__).resolve().parent.parent / "src"

# Loaded by no step of `sufleca align --cad` (measured with bench/bench_startup.py and
# `python -X importtime`). What it does load it uses: torch (the feature model), numba (the
# kernels), scipy.spatial (k-d trees of the verification), scipy.ndimage (the overlay's outlines,
# the refinement), PIL, moderngl, torch_quickfps. Not trimesh (0.5-1.4 s with the scipy.optimize,
# scipy.sparse and networkx it pulls in): a .ply or .obj CAD is read by render/mesh_readers.py and
# scene.glb is written by viz.py; only other formats, textured or odd files import it.
NOT_FOR_ALIGN = ("sufleca.eval", "sufleca.retrieval", "sufleca.view", "sufleca.train", "sufleca.data",
                 "sufleca.fusion", "sufleca.predict", "sufleca.demo", "sufleca.parallel", "sufleca.warmup",
                 *(f"sufleca.cli.{c}" for c in COMMAND_MODULES if c != "align"),
                 "viser", "open3d", "matplotlib", "sklearn", "transformers", "ray", "pandas", "cv2", "torchvision",
                 "trimesh", "networkx", "scipy.spatial")
# Not even loaded to build the command's parser (`sufleca align --help`, a misspelt option).
NOT_FOR_PARSING = ("torch", "numba", "scipy", "trimesh", "PIL", "moderngl", "torch_quickfps", "sufleca.io",
                   "sufleca.pipeline", "sufleca.models", "sufleca.render", "sufleca.outputs", "sufleca.viz",
                   *NOT_FOR_ALIGN)

# A fresh process: `sufleca align ARGS`, then what it had loaded and what numba did, as JSON;
# then one more warm-up in the same process (it must find every kernel in the cache).
ALIGN_CHILD = """
import json, sys
from sufleca.cli import main
rc = main(sys.argv[2:])
modules = sorted(sys.modules)
from sufleca.warmup import kernel_report, kernels, warm_up
after_align = kernel_report(kernels())
again = warm_up()
json.dump({"rc": rc, "modules": modules, "compiled": after_align.compiled, "loaded": after_align.loaded,
           "again_compiled": again.compiled, "again_ok": again.ok}, open(sys.argv[1], "w"))
"""


def loaded_from(modules: list[str], names: tuple[str, ...]) -> list[str]:
    """The entries of ``names`` that ``modules`` holds, as a module or as a package of one."""
    return sorted({n for n in names for m in modules if m == n or m.startswith(n + ".")})


def fresh_python(code: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=timeout,
                          check=False)


def test_the_kernel_modules_are_every_module_with_a_numba_kernel():
    with_kernels = set()
    for path in (SRC / "sufleca").rglob("*.py"):
        if re.search(r"^@(numba\.)?n?jit\b", path.read_text(), re.MULTILINE):
            with_kernels.add(".".join(path.relative_to(SRC).with_suffix("").parts))
    assert with_kernels == set(KERNEL_MODULES)


def test_every_kernel_is_cached_on_disk():
    found = kernels()
    assert len(found) >= len(KERNEL_MODULES)
    assert [name for name, d in found.items() if d.stats.cache_path is None] == []


# A fresh process reads a .ply and an .obj CAD (binary and ascii, with and without colours) and
# writes a scene.glb as `sufleca align` does; prints the modules it then holds.
CAD_CHILD = """
import sys
import numpy as np
from sufleca.render.mesh import load_mesh
from sufleca.types import Transform9D
from sufleca.viz import export_scene
meshes = [load_mesh(p) for p in sys.argv[2:]]
assert export_scene(sys.argv[1], np.ones((4, 3)), [(m, Transform9D.identity()) for m in meshes])
print("\\n".join(sys.modules))
"""


def test_reading_the_cad_and_writing_the_scene_loads_no_trimesh(tmp_path):
    import trimesh

    from sufleca.data.procedural import make_object
    from sufleca.render.mesh import Mesh, save_mesh

    mesh = make_object("chair", 5).mesh
    plain = Mesh(mesh.vertices, mesh.faces)
    for m, stem in ((mesh, "colored"), (plain, "plain")):
        save_mesh(m, tmp_path / f"{stem}.ply")
        save_mesh(m, tmp_path / f"{stem}.obj")
        tm = trimesh.Trimesh(m.vertices, m.faces, vertex_colors=m.vertex_colors, process=False)
        (tmp_path / f"{stem}_ascii.ply").write_bytes(tm.export(file_type="ply", encoding="ascii"))
    cads = sorted(str(p) for p in tmp_path.iterdir())
    res = fresh_python(CAD_CHILD, str(tmp_path / "scene.glb"), *cads)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "scene.glb").read_bytes()[:4] == b"glTF"
    assert loaded_from(res.stdout.split(), ("trimesh", "networkx")) == []


def test_parsing_align_loads_no_heavy_module():
    res = fresh_python("import sys; from sufleca.cli import build_parser; build_parser('align'); "
                       "import sufleca.cli.align; print('\\n'.join(sys.modules))")
    assert res.returncode == 0, res.stderr
    modules = res.stdout.split()
    assert "sufleca.cli.align" in modules
    assert loaded_from(modules, NOT_FOR_PARSING) == []


@pytest.fixture(scope="module")
def warmed():
    """`python -m sufleca.warmup` as scripts/setup.sh runs it (kernels cached beside their sources)."""
    return subprocess.run([sys.executable, "-m", "sufleca.warmup"], capture_output=True, text=True, timeout=900,
                          check=False)


@pytest.fixture(scope="module")
def align_inputs(tmp_path_factory):
    from sufleca.data.procedural import make_object
    from sufleca.geometry.transforms import compose
    from sufleca.render.mesh import save_mesh
    from sufleca.render.renderer import Renderer
    from sufleca.render.views import look_at
    from sufleca.types import Camera, Transform9D

    d = tmp_path_factory.mktemp("startup_inputs")
    mesh = make_object("chair", 5).mesh
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    eye = mesh.center + 2.4 * np.array([np.sin(2.2), 0.4, np.cos(2.2)])
    T = compose(look_at(eye, mesh.center, np.array([0.0, 1.0, 0.0])), Transform9D.identity())
    out = Renderer(640, 480).render(cam, [(mesh, T)], background=(120, 110, 100))
    Image.fromarray(out.rgb).save(d / "rgb.png")
    Image.fromarray(np.round(out.depth * 1000).astype(np.uint16)).save(d / "depth.png")
    Image.fromarray(((out.instance > 0) * 255).astype(np.uint8)).save(d / "mask.png")
    (d / "K.json").write_text(json.dumps({"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}))
    save_mesh(mesh, d / "chair.ply")
    return d


@pytest.fixture(scope="module")
def align_run(warmed, align_inputs):
    """A fresh `sufleca align` after the warm-up, with the shipped model (ALIGN_CHILD's JSON)."""
    d = align_inputs
    args = ["align", "--image", d / "rgb.png", "--depth", d / "depth.png", "--mask", d / "mask.png",
            "--intrinsics", d / "K.json", "--cad", d / "chair.ply", "--pool-cache", d / "pools", "--out", d / "out"]
    res = fresh_python(ALIGN_CHILD, str(d / "run.json"), *map(str, args))
    assert res.returncode == 0, res.stderr
    return json.loads((d / "run.json").read_text())


@pytest.mark.slow
def test_warmup_module_runs_and_readies_every_kernel(warmed):
    assert warmed.returncode == 0, warmed.stdout + warmed.stderr
    line = warmed.stdout.strip().splitlines()[-1]
    m = re.fullmatch(r"warm-up: (\d+) numba kernels ready in [\d.]+ s \((\d+) compiled, (\d+) loaded from the "
                     r"cache, (\d+) inside those\)", line)
    assert m, line
    n, compiled, loaded, inside = map(int, m.groups())
    assert n == compiled + loaded + inside == len(kernels())


def test_warmup_refuses_an_unreadable_model_in_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "sufleca.warmup", "--model", str(tmp_path / "nope.pt")],
                         capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "nope.pt" in res.stderr


@pytest.mark.slow
def test_align_after_the_warmup_compiles_no_kernel(align_run):
    assert align_run["rc"] == 0
    assert align_run["compiled"] == []
    assert len(align_run["loaded"]) >= 5  # matching, filtering, the clique, RANSAC, Procrustes


@pytest.mark.slow
def test_a_second_warmup_compiles_nothing(align_run):
    assert align_run["again_ok"]
    assert align_run["again_compiled"] == []


@pytest.mark.slow
def test_align_loads_only_what_it_uses(align_run):
    modules = align_run["modules"]
    assert {"sufleca.pipeline", "sufleca.outputs", "torch", "numba"} <= set(modules)  # it did align
    assert loaded_from(modules, NOT_FOR_ALIGN) == []


def _fake_kernel(py_func, hits=0, misses=0, cache_path="/cache"):
    """What ``kernel_report`` reads of a numba dispatcher."""
    from collections import Counter
    from types import SimpleNamespace

    stats = SimpleNamespace(cache_path=cache_path, cache_hits=Counter({"sig": hits} if hits else {}),
                            cache_misses=Counter({"sig": misses} if misses else {}))
    return SimpleNamespace(py_func=py_func, stats=stats, targetoptions={})


def _outer(x):
    return inner(x)  # noqa: F821 - only its name is read (the kernel it calls)


def _plain(x):
    return x


def test_kernel_report_sorts_kernels_by_what_ran():
    found = {"m.outer": _fake_kernel(_outer, hits=1), "m.inner": _fake_kernel(_plain),
             "m.alone": _fake_kernel(_plain), "m.fresh": _fake_kernel(_plain, misses=1),
             "m.nocache": _fake_kernel(_plain, misses=1, cache_path=None)}
    report = kernel_report(found, seconds=1.5)
    assert report.loaded == ("m.outer",)
    assert report.inside == ("m.inner",)  # called only from a kernel loaded from the cache
    assert report.not_run == ("m.alone",)
    assert report.compiled == ("m.fresh", "m.nocache")
    assert report.uncached == ("m.nocache",)
    assert not report.ok
    assert report.summary() == ("warm-up: 4 numba kernels ready in 1.5 s (2 compiled, 1 loaded from the cache, "
                                "1 inside those); not run: m.alone; not cached (cache=True missing): m.nocache")
