"""The demo, as the README's first command runs it (default model, embedded assets)."""

import json
import subprocess
import sys
from importlib import resources

import pytest

from sufleca.demo import format_table
from sufleca.types import TIMING_KEYS

RESULT_FIELDS = {"status", "R", "t", "s", "T_cam_from_cad", "fit_score", "view", "n_correspondences", "n_inliers",
                 "timings_ms", "config_hash"}


def default_model_shipped() -> bool:
    return resources.files("sufleca").joinpath("assets/default_model.pt").is_file()


@pytest.mark.slow
def test_demo_runs_and_writes_its_files(tmp_path):
    if not default_model_shipped():
        pytest.skip("the default model (src/sufleca/assets/default_model.pt) is not in this build")
    res = subprocess.run([sys.executable, "-m", "sufleca", "demo", "--out", str(tmp_path / "demo")],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path, check=False)
    assert res.returncode == 0, res.stderr
    assert "objects correct at 20 cm / 20° / 20%" in res.stdout
    data = json.loads((tmp_path / "demo" / "result.json").read_text())
    assert data["n_objects"] >= 3 and len(data["objects"]) == data["n_objects"]
    for obj in data["objects"]:
        assert RESULT_FIELDS <= set(obj["result"])
        assert {"category", "translation_m", "rotation_deg", "scale_pct", "correct"} <= set(obj)
        assert set(obj["result"]["timings_ms"]) == set(TIMING_KEYS) >= {"featurize", "verify", "total"}
    assert (tmp_path / "demo" / "overlay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "demo" / "scene.glb").read_bytes()[:4] == b"glTF"


def test_format_table_marks_failures():
    row = {"object": 0, "category": "chair", "translation_m": None, "rotation_deg": None, "scale_pct": None,
           "correct": False, "result": {"status": "too_few_matches", "timings_ms": {"total": 12.0}}}
    text = format_table([row])
    assert "too_few_matches" in text and " no " in text and "-" in text.splitlines()[-1]


@pytest.mark.slow
def test_shipped_model_aligns_clean_generated_scenes(tmp_path):
    """Issue #7's end-to-end check with the shipped model: clean depth, exact CADs, true masks.

    Five generated rooms (scene seeds 0-4, fixed before the model was trained), all their objects
    pooled: every status "ok" and the median rotation error under 20 degrees.
    """
    if not default_model_shipped():
        pytest.skip("the default model (src/sufleca/assets/default_model.pt) is not in this build")
    import numpy as np

    from sufleca.demo import make_demo_frame
    from sufleca.eval.errors import pose_errors
    from sufleca.models.registry import load_featurizer
    from sufleca.pipeline import Aligner

    aligner = Aligner(model=load_featurizer(None), pool_cache=tmp_path / "pools")
    statuses, rot = [], []
    for seed in range(5):
        frame, meshes = make_demo_frame(seed, "none")
        objs = [o for o in frame.objects if np.any(frame.masks == o.instance_id)]
        res = aligner.align_many(frame.rgb, frame.depth, frame.camera,
                                 masks=[frame.masks == o.instance_id for o in objs],
                                 cads=[meshes[o.instance_id] for o in objs])
        statuses += [r.status for r in res]
        err = pose_errors([r.T_cam_from_cad if r.ok else None for r in res], [o.T_cam_from_cad for o in objs],
                          [o.symmetry for o in objs])
        rot += list(err.rotation_deg)
    assert len(statuses) >= 12
    assert statuses == ["ok"] * len(statuses), statuses
    assert float(np.median(rot)) < 20.0, np.round(rot).tolist()
