"""The static export: complete, and with no address off this machine."""

import pytest

pytest.importorskip("viser", reason="the view extra is not installed (pip install -e '.[view]')")

from sufleca.view.data import read_alignment, read_dataset_run
from sufleca.view.export import export, external_urls


def test_an_alignment_exports_a_complete_offline_page(demo_dir, tmp_path):
    written = export(read_alignment(demo_dir), tmp_path / "page")
    names = {p.name for p in written}
    assert names == {"index.html", "scene.html", "overlay.png"}
    assert all(p.stat().st_size > 0 for p in written)
    index = (tmp_path / "page" / "index.html").read_text()
    assert 'src="scene.html"' in index and 'src="overlay.png"' in index
    for label in ("0:bathtub", "depth agreement", "std rotation (°)"):
        assert label in index
    scene = (tmp_path / "page" / "scene.html").read_text()
    assert "__VISER_EMBED_DATA__" in scene and len(scene) > 100_000  # client and scene in one file
    assert external_urls(written) == []
    assert not any("<script src=" in p.read_text() for p in written if p.suffix == ".html")


def test_a_dataset_run_exports_its_tables_and_sweeps(run_dir, tmp_path):
    written = export(read_dataset_run(run_dir), tmp_path / "page")
    assert {p.name for p in written} == {"index.html", "sweep_tiny.png"}
    index = (tmp_path / "page" / "index.html").read_text()
    for text in ("scene0001_00", "frame 000100", "too_few_matches", "cat. mean", "25.0", 'src="sweep_tiny.png"'):
        assert text in index
    assert external_urls(written) == []


def test_the_url_check_finds_what_points_off_the_machine(tmp_path):
    page = tmp_path / "a.html"
    page.write_text('<svg xmlns="http://www.w3.org/2000/svg"></svg><a href="http://127.0.0.1:8080/x">'
                    '<link href="https://fonts.example.com/css">')
    assert external_urls([page]) == ["a.html: https://fonts.example.com/css"]
