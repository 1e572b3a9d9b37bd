"""sufleca.predict: resume that checks what it resumes, one run per --out, runs that stop cleanly.

(Rows, statuses, workers and Ray agreeing are tested in tests/data/test_scannet25k.py and
tests/test_parallel.py.)
"""

import csv
import re
import shutil
import signal
import subprocess
import sys
import threading

import pytest

import sufleca.predict as predict_module
from processes import alive, descendants, kill_tree, wait_until
from sufleca.errors import InputError
from sufleca.predict import predict
from sufleca.resume import RunFolder


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


@pytest.fixture(scope="module")
def reference(export, tmp_path_factory):
    """An uninterrupted run of the export with the random featuriser: (root, its CSV rows, pools)."""
    _, root = export
    d = tmp_path_factory.mktemp("ref")
    info = predict(root, d / "ref.csv", model="random", pool_cache=d / "pools", progress=False)
    assert info["finished"]
    return root, _csv(d / "ref.csv"), d / "pools"


def test_other_settings_are_refused_and_restart_starts_over(reference, tmp_path):
    root, ref_rows, pools = reference
    out = tmp_path / "p.csv"
    predict(root, out, model="random", pool_cache=pools, limit=1, progress=False)
    for kwargs, what in (({"depth": "true"}, "depth_folder"), ({"config": {"ransac": {"seed": 1}}}, "config_hash"),
                         ({"model": None}, "model")):
        args = {"model": "random", **kwargs}
        with pytest.raises(InputError, match=rf"--out {out}: its parts were made with other settings \({what} "):
            predict(root, out, pool_cache=pools, progress=False, **args)
    assert len(list((tmp_path / "p.csv.parts").glob("*.csv"))) == 1  # nothing written by the refused runs
    info = predict(root, out, model="random", pool_cache=pools, depth="true", restart=True, progress=False)
    assert info["finished"] and info["done_before"] == 0 and info["done_now"] == 4
    assert _csv(out) != ref_rows  # clean depth: other rows
    again = predict(root, out, model="random", pool_cache=pools, depth="true", progress=False)
    assert again["done_before"] == 4 and again["done_now"] == 0 and again["redone"] == 0


def test_damaged_parts_are_redone_with_a_line_each(reference, tmp_path, capsys):
    root, ref_rows, pools = reference
    out = tmp_path / "p.csv"
    predict(root, out, model="random", pool_cache=pools, progress=False)
    parts = sorted((tmp_path / "p.csv.parts").glob("*.csv"))
    assert len(parts) == 4
    data = parts[0].read_bytes()
    parts[0].write_bytes(data[:len(data) // 2])  # cut short
    parts[1].write_bytes(b"")  # empty
    lines = parts[2].read_bytes().split(b"\n")
    parts[2].write_bytes(b"\n".join(lines[1:]))  # a row deleted
    parts[3].write_bytes(bytes(range(256)))  # not text
    capsys.readouterr()
    info = predict(root, out, model="random", pool_cache=pools, progress=False)
    err = capsys.readouterr().err
    assert info["redone"] == 4 and info["done_now"] == 4 and info["finished"]
    for p, why in zip(parts, ("no end line", "empty file", "checksum mismatch", "not text")):
        assert f"predict: redoing {p.name}: {why}" in err
    assert _csv(out) == ref_rows


def _recording_plans(monkeypatch):
    """Record the thread each ``plan_frame`` call runs in (the frame's scene and name with it)."""
    seen = []
    real = predict_module.plan_frame

    def plan(data, ref, aligner, retrieval=None):
        seen.append(((ref.scene, ref.frame), threading.current_thread().name))
        return real(data, ref, aligner, retrieval)

    monkeypatch.setattr(predict_module, "plan_frame", plan)
    return seen


def test_planning_the_next_frame_ahead_gives_the_same_rows(reference, tmp_path, monkeypatch):
    root, ref_rows, pools = reference
    seen = _recording_plans(monkeypatch)
    predict(root, tmp_path / "ahead.csv", model="random", pool_cache=pools, progress=False)
    # the first frame is planned in the run's own thread, each next one in the planning thread
    assert [t.startswith("sufleca-plan") for _, t in sorted(seen)] == [False, True, True, True]
    seen.clear()
    predict(root, tmp_path / "serial.csv", model="random", pool_cache=pools, progress=False, plan_ahead=False)
    assert [t.startswith("sufleca-plan") for _, t in sorted(seen)] == [False] * 4
    assert _csv(tmp_path / "ahead.csv") == _csv(tmp_path / "serial.csv") == ref_rows
    assert not [t for t in threading.enumerate() if t.name.startswith("sufleca-plan")]  # the thread has ended


@pytest.mark.parametrize("plan_ahead", [True, False])
def test_a_frame_that_cannot_be_read_stops_the_run_alike_planned_ahead_or_not(reference, tmp_path, plan_ahead):
    root, _, pools = reference
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    scene_dirs = sorted((copy / "Images").iterdir())
    bad = sorted((scene_dirs[0] / "color").glob("*.jpg"))[1]  # the second frame of the run
    bad.write_bytes(b"not a jpeg")
    out = tmp_path / "p.csv"
    with pytest.raises(InputError, match=rf"^{re.escape(str(bad))}: cannot read image"):
        predict(copy, out, model="random", pool_cache=pools, progress=False, plan_ahead=plan_ahead)
    assert len(list((tmp_path / "p.csv.parts").glob("*.csv"))) == 1  # the first frame's part, no other
    assert not [t for t in threading.enumerate() if t.name.startswith("sufleca-plan")]


def test_a_second_run_on_the_same_out_is_refused(reference, tmp_path):
    root, _, pools = reference
    out = tmp_path / "p.csv"
    with RunFolder(tmp_path / "p.csv.parts", {}), \
            pytest.raises(InputError, match=rf"^--out {out}: another run is writing it \(pid "):  # a run holds the lock
        predict(root, out, model="random", pool_cache=pools, progress=False)
    assert not out.exists()


def test_stale_temporaries_of_a_killed_run_are_removed(reference, tmp_path):
    root, ref_rows, pools = reference
    out = tmp_path / "p.csv"
    parts = tmp_path / "p.csv.parts"
    predict(root, out, model="random", pool_cache=pools, limit=1, progress=False)
    (parts / ".scene0000_00__000000.csv.999999999.tmp").write_text("half a part")
    predict(root, out, model="random", pool_cache=pools, progress=False)
    assert not list(parts.glob(".*.tmp")) and _csv(out) == ref_rows


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_multi_worker_run_leaves_no_process_and_resumes(reference, tmp_path, sig):
    root, ref_rows, pools = reference
    out = tmp_path / "p.csv"
    cmd = [sys.executable, "-m", "sufleca", "predict", "--data", str(root), "--out", str(out), "--model", "random",
           "--pool-cache", str(pools), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    below: set[int] = set()
    try:
        # wait until both workers run and the first frame is written, then stop the parent alone
        assert wait_until(lambda: len(descendants(proc.pid)) >= 2 and any((tmp_path / "p.csv.parts").glob("*.csv")),
                          180), proc.communicate()
        below = descendants(proc.pid)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        if sig == signal.SIGTERM:
            assert proc.returncode == 143 and "sufleca predict: terminated (SIGTERM)" in err, err
        assert wait_until(lambda: not any(alive(p) for p in below), 15), \
            f"still running after the parent was stopped: {[p for p in below if alive(p)]}"
    finally:
        proc.kill()
        kill_tree(below)
    info = predict(root, out, model="random", pool_cache=pools, progress=False)
    assert info["finished"] and info["done_before"] >= 1
    assert _csv(out) == ref_rows
