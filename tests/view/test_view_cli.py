"""``sufleca view`` as a user runs it: static pages, one-line errors, no viewer needed elsewhere."""

import subprocess
import sys

import pytest

from sufleca.cli import main


def test_without_the_extra_it_says_how_to_install_in_one_line(tmp_path):
    code = ("import sys; sys.modules['viser'] = None\n"  # as if viser were not installed
            "from sufleca.cli import main\n"
            f"sys.exit(main(['view', {str(tmp_path)!r}]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        ("sufleca view: error: sufleca view needs the viewer library viser: pip install -e '.[view]' "
        "(or pip install viser)")]


def test_help_and_other_commands_do_not_import_viser():
    code = ("import sys; sys.modules['viser'] = None\n"
            "from sufleca.cli import build_parser\n"
            "p = build_parser(); p.parse_args(['view', 'x', '--port', '0'])\n"
            "print(sorted(m for m in sys.modules if m.startswith('selenium')))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0 and "unavailable" not in res.stderr, res.stderr
    assert res.stdout.strip() == "[]"


def test_out_writes_the_static_pages(demo_dir, tmp_path, capsys):
    pytest.importorskip("viser")
    assert main(["view", str(demo_dir), "--out", str(tmp_path / "page")]) == 0
    assert "wrote" in capsys.readouterr().out
    assert (tmp_path / "page" / "index.html").is_file() and (tmp_path / "page" / "scene.html").is_file()


@pytest.mark.parametrize("args, message", [(["--port", "70000"], "--port: 70000"),
                                           (["--host", "192.0.2.1"], "--host: cannot listen on")])
def test_bad_options_are_one_line_with_exit_2(demo_dir, capsys, args, message):
    pytest.importorskip("viser")
    assert main(["view", str(demo_dir), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_a_folder_it_cannot_show_is_one_line(tmp_path, capsys):
    pytest.importorskip("viser")
    assert main(["view", str(tmp_path)]) == 2
    assert "holds neither result.json" in capsys.readouterr().err
