"""Fixtures shared by test folders: a small dataset in the ScanNet25k layout."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def export(tmp_path_factory):
    """(our FrameDataset, the ScanNet25k-layout root): 2 scenes x 2 frames of the test split with
    monocular-like depth, made once per test session."""
    from sufleca.data.dataset import FrameDataset
    from sufleca.data.make import make_dataset
    from sufleca.data.scannet25k import export_scannet25k
    from sufleca.data.synthetic import SceneConfig

    d = tmp_path_factory.mktemp("s25")
    make_dataset(d / "frames", "test", 4, seed=5, degrade="mono", scene_config=SceneConfig().replace(n_views=2),
                 progress=False)
    frames = FrameDataset(d / "frames")
    export_scannet25k(frames, d / "s25", progress=False)
    return frames, d / "s25"
