"""Helpers for tests that kill real runs: a process's descendants, and waiting for them to end."""

from __future__ import annotations

import os
import time
from pathlib import Path


def _stat(pid: int) -> tuple[str, int] | None:
    """(state letter, parent pid) of a process, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text[text.rindex(")") + 2:].split()
    return fields[0], int(fields[1])


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children, their children, ...), from /proc."""
    parent_of = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            st = _stat(int(entry.name))
            if st is not None and st[0] != "Z":
                parent_of[int(entry.name)] = st[1]
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent_of.items() if pp in frontier} - found
        found |= frontier
    return found


def spawned_workers(pid: int) -> set[int]:
    """The descendants of ``pid`` that are multiprocessing's spawned workers (``spawn_main`` in their
    command line; not its resource tracker)."""
    out = set()
    for p in descendants(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes():
                out.add(p)
        except (FileNotFoundError, ProcessLookupError):
            pass
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped, counts as ended)."""
    st = _stat(pid)
    return st is not None and st[0] != "Z"


def wait_until(condition, timeout_s: float, every_s: float = 0.1) -> bool:
    """Poll ``condition()`` until it is true or ``timeout_s`` passed; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(every_s)
    return bool(condition())


def kill_tree(pids) -> None:
    """SIGKILL whatever of ``pids`` still runs (test clean-up)."""
    for p in pids:
        try:
            os.kill(p, 9)
        except ProcessLookupError:
            pass
