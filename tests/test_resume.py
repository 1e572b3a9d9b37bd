"""sufleca.resume: parts that verify, settings that must match, one run at a time, stale temporaries."""

import os
import subprocess
import sys

import pytest

from sufleca.errors import InputError
from sufleca.resume import RunFolder, parse_part, part_text, remove_stale_temporaries, write_part

ROWS = [["scene0", "000100", "1", "03001627", "m1", "0.5", "-1.25e-05", "x"],
        ["scene0", "000100", "2", "04379243", "m2", "", "", "no_mask"],
        ["scene0", "000100", "3", "02871439", "m3", "1.0", "2.0", "ok"]]


def test_a_part_reads_back_and_every_damage_is_caught():
    data = part_text(ROWS, 3).encode()
    assert parse_part(data, 3, 8) == (ROWS, "")
    assert parse_part(part_text([], 0).encode(), 0, 8) == ([], "")  # a frame without detections
    cases = {
        "truncated": (data[:60], "no end line"),
        "empty": (b"", "empty file"),
        "random bytes": (bytes(range(256)) * 4, "not text"),
        "text": (b"hello\nworld\n", "no end line"),
        "a line deleted": (data.replace(data.split(b"\n")[1] + b"\n", b""), "checksum mismatch"),
        "a digit changed": (data.replace(b"0.5", b"0.6"), "checksum mismatch"),
        "end line cut": (data[:-10], "no end line"),
        "end line altered": (data[:-10] + b"0" * 9 + b"\n", "checksum mismatch"),
    }
    for name, (bad, why) in cases.items():
        rows, reason = parse_part(bad, 3, 8)
        assert rows is None and why in reason, name
    rows, reason = parse_part(data, 4, 8)  # the frame now has another detection count
    assert rows is None and reason == "made for 3 items, expected 4"
    rows, reason = parse_part(part_text([r[:7] for r in ROWS], 3).encode(), 3, 8)
    assert rows is None and reason == "a row without 8 fields"


def test_settings_are_recorded_checked_and_restart_clears(tmp_path):
    parts = tmp_path / "p.csv.parts"
    settings = {"depth": "finetuned_depth", "model": "sha256:ab", "retrieve": None}
    with RunFolder(parts, settings, what="--out p.csv") as run:
        write_part(run.path / "a.csv", ROWS, 3)
    with RunFolder(parts, settings) as run:  # same settings: the part is there and verifies
        assert run.read_part("a.csv", 3, 8) == (ROWS, "")
    other = {**settings, "depth": "true_depth"}
    with pytest.raises(InputError, match=r'^--out p.csv: its parts were made with other settings \(depth '
                                         r'"finetuned_depth" -> "true_depth"\); rerun with --restart'):
        RunFolder(parts, other, what="--out p.csv").__enter__()
    nested = {**settings, "retrieve": {"k": 8}}
    with pytest.raises(InputError, match=r"\(retrieve null -> \{\"k\": 8\}\)"):
        RunFolder(parts, nested).__enter__()
    with RunFolder(parts, other, restart=True) as run:
        assert run.part_names() == set()
    with RunFolder(parts, other) as run:  # recorded anew
        assert run.read_part("a.csv", 3, 8) == (None, "missing")


def test_parts_without_settings_are_refused(tmp_path):
    parts = tmp_path / "old.parts"
    parts.mkdir()
    (parts / "a.csv").write_text("scene0,000100,1\n")
    with pytest.raises(InputError, match=r"holds parts but no run.json .* --restart"):
        RunFolder(parts, {"x": 1}).__enter__()


def test_a_second_run_is_refused_while_the_first_holds_the_lock(tmp_path):
    parts = tmp_path / "p.parts"
    with RunFolder(parts, {"x": 1}):
        with pytest.raises(InputError, match=rf"another run is writing it \(pid {os.getpid()} on "):
            RunFolder(parts, {"x": 1}).__enter__()
        # another process is refused too (flock is per open file, so this holds across processes)
        code = ("import sys; from sufleca.resume import RunFolder\n"
                "try:\n    RunFolder(sys.argv[1], {'x': 1}).__enter__()\n"
                "except Exception as e:\n    print(e); sys.exit(3)\n")
        proc = subprocess.run([sys.executable, "-c", code, str(parts)], capture_output=True, text=True,
                              check=False)
        assert proc.returncode == 3 and "another run is writing it" in proc.stdout
    with RunFolder(parts, {"x": 1}):  # released on exit
        pass


def test_a_killed_holder_releases_the_lock(tmp_path):
    parts = tmp_path / "p.parts"
    code = "import sys, time; from sufleca.resume import RunFolder\nrun = RunFolder(sys.argv[1], {}).__enter__()\n" \
           "print('held', flush=True); time.sleep(60)\n"
    proc = subprocess.Popen([sys.executable, "-c", code, str(parts)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(InputError, match="another run"):
            RunFolder(parts, {}).__enter__()
        proc.kill()
        proc.wait(10)
        with RunFolder(parts, {}):
            pass
    finally:
        proc.kill()
        proc.wait(10)


def test_stale_temporaries_are_removed_and_live_ones_kept(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    live = str(os.getpid())
    names = {f".a.csv.{dead}.tmp": True, f".a.csv.{live}.tmp": False, f".idx.tmp-{dead}-0a1b": True,
             f".idx.old-{dead}-0a1b": True, f".idx.tmp-{live}-0a1b": False, ".pool.npz.x7k2.tmp": False,
             f"a.csv.{dead}.tmp": False, "a.csv": False}
    for n in names:
        (tmp_path / n).mkdir() if "idx" in n else (tmp_path / n).write_text("x")
    (tmp_path / f".idx.tmp-{dead}-0a1b" / "patches.f16").write_bytes(b"0" * 10)
    removed = {p.name for p in remove_stale_temporaries(tmp_path)}
    assert removed == {n for n, stale in names.items() if stale}
    assert {p.name for p in tmp_path.iterdir()} == {n for n, stale in names.items() if not stale}
    # with a prefix only that name's temporaries; with all_of_them also those of live processes
    (tmp_path / f".b.csv.{dead}.tmp").write_text("x")
    assert remove_stale_temporaries(tmp_path, prefix=".idx.") == []
    assert {p.name for p in remove_stale_temporaries(tmp_path, all_of_them=True)} == {
        f".a.csv.{live}.tmp", f".idx.tmp-{live}-0a1b", f".b.csv.{dead}.tmp"}
