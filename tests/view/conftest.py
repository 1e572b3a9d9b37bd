"""Fixtures for the view tests: a demo output folder (built once, ~20 s) and a small dataset run."""

from __future__ import annotations

from importlib import resources

import pytest
from view_fixtures import write_run


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory):
    """What `sufleca demo --out DIR` writes (5 objects, the shipped model)."""
    if not resources.files("sufleca").joinpath("assets/default_model.pt").is_file():
        pytest.skip("the default model (src/sufleca/assets/default_model.pt) is not in this build")
    from sufleca.demo import run_demo

    out = tmp_path_factory.mktemp("view_demo") / "demo_out"
    run_demo(out, echo=lambda *_: None)
    return out


@pytest.fixture
def run_dir(tmp_path):
    write_run(tmp_path / "run", complete=True)
    return tmp_path / "run"
