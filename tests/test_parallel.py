"""sufleca.parallel and the commands that use it: one process, local workers and a local Ray
instance give the same pools, index and predictions."""

import csv
import signal
import subprocess
import sys
import time
import typing

import numpy as np
import pytest
import trimesh

from processes import alive, descendants, kill_tree, spawned_workers, wait_until
from sufleca.errors import InputError
from sufleca.models.registry import resolve_device
from sufleca.parallel import run_tasks, start_ray, stateless

DEVICE = stateless(resolve_device)


def test_run_tasks_in_process_and_in_workers_agree_and_catch_one_line_errors():
    items = ["cpu", "banana", "cpu:0"]
    seq = list(run_tasks(DEVICE, items))
    assert [i for i, _, _ in seq] == items  # in process: item order
    assert str(seq[0][1]) == "cpu" and seq[0][2] is None
    assert seq[1][1] is None and "banana" in seq[1][2] and "\n" not in seq[1][2]
    two = sorted(run_tasks(DEVICE, items, workers=2), key=lambda r: items.index(r[0]))
    assert [(i, str(r), e) for i, r, e in two] == [(i, str(r), e) for i, r, e in seq]
    assert list(run_tasks(DEVICE, [], workers=2)) == []
    with pytest.raises(InputError, match="--workers must be >= 1"):
        list(run_tasks(DEVICE, items, workers=0))


class _Offset:
    """A worker state: what ``init`` returned, handed to every task of that worker."""

    closed: typing.ClassVar[list] = []

    def __init__(self, offset):
        import os

        self.offset, self.pid = offset, os.getpid()

    def close(self):
        _Offset.closed.append(self.offset)


def _add_offset(state, item):
    if item < 0:
        raise InputError(f"negative item {item}")
    time.sleep(0.05 * (item % 3))  # finish out of order
    return item + state.offset, state.pid


def test_run_tasks_hands_each_worker_its_state_and_keeps_item_order_when_asked():
    items = list(range(8)) + [-1]
    here = list(run_tasks(_add_offset, items, init=_Offset, init_args=(100,)))
    assert [r for _, r, _ in here[:-1]] == [(i + 100, here[0][1][1]) for i in range(8)]
    assert here[-1][1] is None and here[-1][2] == "negative item -1"
    assert _Offset.closed == [100]  # in this process the state is closed at the end
    two = list(run_tasks(_add_offset, items, init=_Offset, init_args=(100,), workers=2, ordered=True))
    assert [i for i, _, _ in two] == items  # ordered: item order, whatever finished first
    assert [r[0] for _, r, _ in two[:-1]] == [i + 100 for i in range(8)] and two[-1][2] == "negative item -1"
    pids = {r[1] for _, r, _ in two[:-1]}
    assert len(pids) <= 2 and here[0][1][1] not in pids  # spawned workers, each with its own state


def test_ray_missing_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(InputError, match=r"Ray is not installed \(pip install 'sufleca\[cluster\]'"):
        list(run_tasks(DEVICE, ["cpu"], ray=""))


@pytest.fixture(scope="module")
def ray_local():
    try:
        ray = start_ray("", 2)
    except InputError as exc:
        pytest.skip(f"a local Ray instance cannot start here: {exc}")
    yield ray
    ray.shutdown()


def _meshes(root):
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, ext in enumerate((".ply", ".obj", ".glb")):
        b = trimesh.creation.box((0.4 + 0.15 * i, 0.5, 0.3 + 0.1 * i)).subdivide()
        colours = np.random.default_rng(i).integers(0, 256, (len(b.vertices), 3), dtype=np.uint8)
        b.visual.vertex_colors = np.c_[colours, np.full(len(colours), 255, np.uint8)]
        p = root / ("chair" if i < 2 else "table") / f"cad{i}{ext}"
        p.parent.mkdir(exist_ok=True)
        b.export(p)
        paths.append(p)
    return paths


@pytest.mark.slow
def test_ray_runs_the_same_tasks(ray_local):
    items = ["cpu", "banana", "cpu:0"]
    got = sorted(run_tasks(DEVICE, items, workers=2, ray=""), key=lambda r: items.index(r[0]))
    assert [(i, str(r), e) for i, r, e in got] == [(i, str(r), e) for i, r, e in run_tasks(DEVICE, items)]


@pytest.mark.slow
def test_pool_build_two_workers_and_ray_give_the_same_pools(ray_local, tmp_path, capsys):
    import json

    from sufleca.cli import main
    from sufleca.pool import PoolKey, load_pool

    paths = _meshes(tmp_path / "cads")
    runs = {"one": [], "two": ["--workers", "2"], "ray": ["--workers", "2", "--ray"]}
    pools = {}
    for name, extra in runs.items():
        out = tmp_path / name
        assert main(["pool", "build", *map(str, paths), "--out", str(out), "--model", "random", *extra]) == 0
        index = json.loads((out / "index.json").read_text())["pools"]
        pools[name] = {m: load_pool(out / e["pool"], expected=PoolKey.from_dict(e["key"])) for m, e in index.items()}
    capsys.readouterr()
    assert set(pools["one"]) == {str(p.resolve()) for p in paths}
    for name in ("two", "ray"):
        assert set(pools[name]) == set(pools["one"])
        for m, a in pools["one"].items():
            b = pools[name][m]
            assert a.key == b.key
            for f in ("select_desc", "n_select", "match_xyz_cad", "match_desc", "n_match", "T_cam_from_cad"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{name} {m} {f}")


@pytest.mark.slow
def test_index_build_two_workers_and_ray_give_the_same_index(ray_local, tmp_path, capsys):
    from sufleca.cli import main
    from sufleca.retrieval import RetrievalIndex

    _meshes(tmp_path / "cads")
    (tmp_path / "cads" / "table" / "broken.ply").write_bytes(b"not a mesh")
    runs = {"one": [], "two": ["--workers", "2"], "ray": ["--workers", "2", "--ray"]}
    idx = {}
    small = tmp_path / "small.yaml"
    small.write_text("templates:\n  views_per_ring: [6]\n  distance_factors: [1.0]\n")
    for name, extra in runs.items():
        out = tmp_path / f"index_{name}"
        assert main(["index", "build", str(tmp_path / "cads"), "--out", str(out), "--model", "random",
                     "--head", "none", "--config", str(small), "--skip-invalid", "--no-progress", *extra]) == 0
        idx[name] = RetrievalIndex.load(out)
    assert "skipped table/broken" in capsys.readouterr().out
    a = idx["one"]
    assert a.n_cads == 3 and [s["cad_id"] for s in a.skipped] == ["table/broken"]
    for name in ("two", "ray"):
        b = idx[name]
        assert [c.cad_id for c in b.cads] == [c.cad_id for c in a.cads]
        assert [c.mesh_hash for c in b.cads] == [c.mesh_hash for c in a.cads]
        assert b.skipped == a.skipped and b.meta["key"] == a.meta["key"]
        for f in ("pooled", "template_cad", "template_view", "patch_start", "patch_count"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{name} {f}")
        np.testing.assert_array_equal(np.asarray(a.patches), np.asarray(b.patches))


@pytest.mark.slow
def test_predict_on_ray_equals_one_worker(ray_local, tmp_path):
    from sufleca.data.dataset import FrameDataset
    from sufleca.data.make import make_dataset
    from sufleca.data.scannet25k import export_scannet25k
    from sufleca.data.synthetic import SceneConfig
    from sufleca.predict import predict

    make_dataset(tmp_path / "frames", "test", 2, seed=5, degrade="mono", scene_config=SceneConfig().replace(n_views=2),
                 progress=False)
    export_scannet25k(FrameDataset(tmp_path / "frames"), tmp_path / "s25", progress=False)
    pools = tmp_path / "pools"
    one = predict(tmp_path / "s25", tmp_path / "one.csv", model="random", pool_cache=pools, progress=False)
    on_ray = predict(tmp_path / "s25", tmp_path / "ray.csv", model="random", pool_cache=pools, workers=2, ray="",
                     progress=False)
    assert one["finished"] and on_ray["finished"] and on_ray["rows"] == one["rows"] > 0

    def rows(p):
        with open(p, newline="") as fh:
            return list(csv.reader(fh))

    assert rows(tmp_path / "ray.csv") == rows(tmp_path / "one.csv")


# SIGINT -> KeyboardInterrupt whatever the child inherits: an ignored SIGINT or a blocked signal mask
# survive exec, and in a full test run the kill test's parent once never saw its SIGINT
_SLEEPER = """
import signal, sys, time
signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
signal.signal(signal.SIGINT, signal.default_int_handler)
from sufleca.parallel import run_tasks, stateless
for _ in run_tasks(stateless(time.sleep), [60.0] * 4, workers=2):
    pass
"""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_workers_die_with_their_parent(sig):
    """A parent killed (even by SIGKILL) while its workers run tasks leaves no process behind: the
    workers watch their parent (pool build, index build, predict, data make and the crop sets run
    through run_tasks)."""
    proc = subprocess.Popen([sys.executable, "-c", _SLEEPER], start_new_session=True)
    below: set[int] = set()
    try:
        # both workers spawned (not only the resource tracker and one worker: a signal in the middle of
        # a spawn is another case), then time for them to import and start their tasks
        assert wait_until(lambda: len(spawned_workers(proc.pid)) >= 2, 60)
        time.sleep(2.0)
        below = descendants(proc.pid)
        proc.send_signal(sig)
        proc.wait(30)
        assert wait_until(lambda: not any(alive(p) for p in below), 10), [p for p in below if alive(p)]
    finally:
        proc.kill()
        kill_tree(below)


@pytest.mark.slow
def test_a_killed_data_make_leaves_no_worker(tmp_path):
    cmd = [sys.executable, "-m", "sufleca", "data", "make", "--split", "test", "--n", "8", "--workers", "2",
           "--out", str(tmp_path / "d")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    below: set[int] = set()
    try:
        assert wait_until(lambda: len(descendants(proc.pid)) >= 2, 60)
        time.sleep(2.0)
        below = descendants(proc.pid)
        proc.kill()
        proc.wait(30)
        assert wait_until(lambda: not any(alive(p) for p in below), 10), [p for p in below if alive(p)]
    finally:
        proc.kill()
        kill_tree(below)
