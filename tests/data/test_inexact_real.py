"""Inexact CADs for real meshes: ``--inexact-cad`` gives each real Poly Haven mesh of the real-assets
split a procedural CAD of its category (the substitute of bench/bench_inexact.py's real-assets split)."""

from pathlib import Path

import numpy as np
import pytest

from sufleca.data.degrade import InexactCadConfig
from sufleca.data.synthetic import SPLITS, SceneConfig, assign_inexact_cads, load_real_assets, make_scene
from sufleca.errors import InputError

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "polyhaven-furniture"


def _real_scene():
    if not ASSETS.is_dir():
        pytest.skip(f"reference data not found: {ASSETS}")
    cfg = SceneConfig().replace(seed_range=SPLITS["real-assets"])
    assets = load_real_assets(ASSETS)
    for attempt in range(10):
        try:
            return make_scene(np.random.SeedSequence([0, 3, 0, attempt, 0]), cfg, assets=assets)
        except InputError:
            continue
    raise AssertionError("no real-assets scene in 10 attempts")


def test_every_real_mesh_gets_a_procedural_cad_of_its_category():
    scene = _real_scene()
    real = [o for o in scene.objects if o.mesh_id.startswith("real-")]
    assert real, "the real-assets scene has no real mesh"
    sub = assign_inexact_cads(scene, InexactCadConfig(1.0), [0, 3, 0, 0, 1])
    lo, hi = SPLITS["real-assets"]
    for before, after in zip(scene.objects, sub.objects):
        # the GT is untouched: same mesh, same pose, same id
        assert after.mesh is before.mesh and after.mesh_id == before.mesh_id
        np.testing.assert_array_equal(after.T_world_from_cad.R, before.T_world_from_cad.R)
        # the CAD is a procedural instance of the same category from the split's seed range
        category, seed = after.cad_mesh_id.split("-")[:2]
        assert category == before.category and lo <= int(seed) < hi
        assert after.cad_mesh_id != before.mesh_id and not after.cad_mesh_id.startswith("real-")
        assert after.cad_mesh is not None and after.cad_mesh.vertices.shape[0] > 0
    # seeded: the same seed gives the same substitutes, another seed others
    again = assign_inexact_cads(scene, InexactCadConfig(1.0), [0, 3, 0, 0, 1])
    assert [o.cad_mesh_id for o in again.objects] == [o.cad_mesh_id for o in sub.objects]
    other = assign_inexact_cads(scene, InexactCadConfig(1.0), [0, 3, 0, 0, 2])
    assert [o.cad_mesh_id for o in other.objects] != [o.cad_mesh_id for o in sub.objects]
    # probability 0 leaves every CAD exact
    assert all(o.cad_mesh is None for o in assign_inexact_cads(scene, InexactCadConfig(0.0), [0]).objects)
