"""Every command proves its outputs writable before any work: an output under a regular
file, under /proc or (for a user other than root) under a read-only folder is exit 2 and one line
naming the flag and the path, before a model, a dataset or an input file is read.

The other inputs point at files that do not exist (a model, a dataset, annotations): a command
that read them before checking its outputs would fail on them instead, with another message.
"""

import os
import stat
from pathlib import Path

import pytest

from sufleca.cli import main
from sufleca.errors import InputError
from sufleca.io import check_writable_dir, check_writable_file


def _commands(tmp: Path, bad: Path) -> dict[str, tuple[list, Path, str]]:
    """Per case: argv, the unwritable output it names, the flag."""
    none = tmp / "missing"
    align = ["--image", none / "rgb.png", "--depth", none / "d.png", "--mask", none / "m.png",
             "--intrinsics", "500,500,319.5,239.5", "--cad", none / "c.ply", "--model", none / "model.pt"]
    return {
        "predict": (["predict", "--data", none, "--out", bad / "pred.csv"], bad / "pred.csv", "--out"),
        "predict-pool-cache": (["predict", "--data", none, "--out", tmp / "ok" / "pred.csv", "--pool-cache",
                                bad / "pools"], bad / "pools", "--pool-cache"),
        "index-build": (["index", "build", none, "--out", bad / "index", "--model", none / "model.pt"],
                        bad / "index", "--out"),
        "index-train-head": (["index", "train-head", "--out", bad / "head", "--model", none / "model.pt"],
                             bad / "head", "--out"),
        "pool-build": (["pool", "build", tmp / "m.obj", "--out", bad / "pools", "--model", none / "model.pt"],
                       bad / "pools", "--out"),
        "data-make": (["data", "make", "--split", "test", "--n", "1", "--out", bad / "data", "--no-progress"],
                      bad / "data", "--out"),
        "eval-scan2cad": (["eval", "scan2cad", "--annotations", none / "a.json", "--predictions", none / "p.csv",
                           "--out", bad / "eval"], bad / "eval", "--out"),
        "eval-scenes": (["eval", "scenes", "--annotations", none / "a.json", "--predictions", none / "p.jsonl",
                         "--out", bad / "eval"], bad / "eval", "--out"),
        "align-out": (["align", *align, "--out", bad / "align"], bad / "align", "--out"),
        "align-pool-cache": (["align", *align, "--out", tmp / "ok", "--pool-cache", bad / "pools"], bad / "pools",
                             "--pool-cache"),
        "demo": (["demo", "--out", bad / "demo", "--model", none / "model.pt"], bad / "demo", "--out"),
        "train": (["train", tmp / "train.yaml", "--out", bad / "run2", "--no-progress"], bad / "run2", "--out"),
        "train-config-out-dir": (["train", tmp / "train.yaml", "--no-progress"], bad / "run", "out_dir"),
        "bench": (["bench", "synthetic", "--data", none, "--out", bad / "bench", "--no-progress"], bad / "bench",
                  "--out"),
        "bench-pool-cache": (["bench", "synthetic", "--data", none, "--out", tmp / "ok", "--pool-cache",
                              bad / "pools"], bad / "pools", "--pool-cache"),
        "bench-results": (["bench", "synthetic", "--data", none, "--out", tmp / "ok", "--results", bad / "res"],
                          bad / "res", "--results"),
        "retrieve": (["retrieve", "--image", none / "rgb.png", "--mask", none / "m.png", "--index", none,
                      "--out", bad / "retrieve"], bad / "retrieve", "--out"),
        "view": (["view", none, "--out", bad / "page"], bad / "page", "--out"),
    }


COMMANDS = list(_commands(Path("/t"), Path("/b")))


@pytest.fixture(params=["file-parent", "proc", "read-only"])
def unwritable(request, tmp_path):
    """A folder under which nothing can be written: below a regular file, in /proc, or read-only."""
    if request.param == "file-parent":
        (tmp_path / "f").write_text("a file\n")
        yield tmp_path / "f"
    elif request.param == "proc":
        yield Path("/proc/sufleca-test")
    else:
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only folders")
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(stat.S_IRUSR | stat.S_IXUSR)  # 0o500
        yield ro
        ro.chmod(stat.S_IRWXU)


@pytest.mark.parametrize("command", COMMANDS)
def test_unwritable_output_is_one_line_before_any_work(command, unwritable, tmp_path, capsys):
    if command == "view":
        pytest.importorskip("viser")
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "train.yaml").write_text(f"out_dir: {unwritable / 'run'}\n")
    argv, named, flag = _commands(tmp_path, unwritable)[command]
    before = {p for p in tmp_path.rglob("*") if p.is_file()}
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"{flag}: cannot write" in err[0] and str(named) in err[0], err[0]
    assert {p for p in tmp_path.rglob("*") if p.is_file()} == before  # no work: no file written


def test_check_writable_dir_creates_the_folder_and_leaves_it_empty(tmp_path):
    out = check_writable_dir(tmp_path / "a" / "b", "--out")
    assert out == tmp_path / "a" / "b" and out.is_dir() and not any(out.iterdir())
    assert check_writable_dir(out, "--out") == out  # an existing folder is fine


def test_check_writable_file_wants_a_file_in_a_writable_folder(tmp_path):
    assert check_writable_file(tmp_path / "new" / "pred.csv", "--out") == tmp_path / "new" / "pred.csv"
    assert (tmp_path / "new").is_dir() and not (tmp_path / "new" / "pred.csv").exists()
    with pytest.raises(InputError, match="is a folder"):
        check_writable_file(tmp_path, "--out")


def test_the_reason_names_the_file_on_the_way(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(InputError, match=r"^--out: cannot write under .*/f \(it is a file\)$"):
        check_writable_dir(tmp_path / "f", "--out")
    with pytest.raises(InputError, match=rf"\(a file is on the way: {tmp_path / 'f'}\)$"):
        check_writable_dir(tmp_path / "f" / "x" / "y", "--out")
    with pytest.raises(InputError, match=rf"^--csv: cannot write .*pred.csv \(a file is on the way: {tmp_path / 'f'}\)$"):
        check_writable_file(tmp_path / "f" / "pred.csv", "--csv")
