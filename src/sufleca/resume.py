"""A resumable run's folder of parts: the settings that made it, one lock, parts that verify.

A dataset run (``sufleca predict``) writes one part file per item (a frame) into ``OUT.parts/`` and
merges them when every item is done. A rerun redoes only what is missing, so it must know that what
is there is whole and was made the same way:

- ``run.json`` records the run's settings (a JSON object chosen by the caller: data root, depth,
  model file hash, config hash, ...). A rerun with other settings is refused in one line naming
  the first setting that differs; ``restart=True`` empties the folder first.
- A part is CSV rows followed by one end line ``#sufleca-part rows=N items=M sha256=HEX``: the
  number of rows, the number of things the caller expected rows for (a frame's detections) and
  the SHA-256 of the bytes before that line. A part that is cut short, empty, not text, altered,
  or made for another item count does not verify (``read_part`` says why) and is redone.
- ``.lock`` is held with ``fcntl.flock`` for the whole run (released by the kernel when the process
  dies, however it dies): a second run on the same folder is refused in one line naming the
  process that holds it.
- Temporary files (``.<name>.<pid>.tmp``, written then renamed into place) of a killed run are
  removed when the next run takes the lock.

Everything is written through a temporary file and ``os.replace``, so a reader never sees half a
file under its final name.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from typing_extensions import Self

from .errors import InputError
from .io import write_text_atomic

SETTINGS_FILE = "run.json"
LOCK_FILE = ".lock"
PART_SUFFIX = ".csv"
_END = "#sufleca-part"


def csv_text(rows: Sequence[Sequence[str]], header: Sequence[str] | None = None) -> str:
    """Rows as CSV text (``\\n`` line ends), with ``header`` first when given."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if header is not None:
        w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def write_csv_atomic(path: str | os.PathLike, rows: Sequence[Sequence[str]], header: Sequence[str] | None = None) -> None:
    """Write ``rows`` (with ``header``) to the CSV ``path`` through a temporary file renamed into place."""
    write_text_atomic(path, csv_text(rows, header), fsync=True)


def part_text(rows: Sequence[Sequence[str]], n_items: int) -> str:
    """A part file's text: the CSV rows, then the end line with the counts and the checksum."""
    body = csv_text(rows)
    digest = hashlib.sha256(body.encode()).hexdigest()
    return f"{body}{_END} rows={len(rows)} items={int(n_items)} sha256={digest}\n"


def write_part(path: str | os.PathLike, rows: Sequence[Sequence[str]], n_items: int) -> None:
    """Write the part file ``path`` (rows made for ``n_items`` items) atomically; any process may
    call it (a worker writes its own parts)."""
    write_text_atomic(path, part_text(rows, n_items), fsync=True)


def parse_part(data: bytes, n_items: int | None, n_columns: int) -> tuple[list[list[str]] | None, str]:
    """``(rows, "")`` when ``data`` (a part file's bytes) verifies for ``n_items`` items (``None``:
    any count) and rows of ``n_columns`` fields, else ``(None, why)``."""
    if not data:
        return None, "empty file"
    try:
        text = data.decode()
    except UnicodeDecodeError:
        return None, "not text"
    body, sep, end = text.rpartition(_END + " ")
    if not sep or not end.endswith("\n") or "\n" in end[:-1]:
        return None, "no end line (cut short?)"
    fields = dict(kv.partition("=")[::2] for kv in end.split())
    if hashlib.sha256(body.encode()).hexdigest() != fields.get("sha256"):
        return None, "checksum mismatch"
    rows = list(csv.reader(io.StringIO(body)))
    if str(len(rows)) != fields.get("rows"):
        return None, f"{len(rows)} rows, its end line says {fields.get('rows')}"
    if n_items is not None and fields.get("items") != str(int(n_items)):
        return None, f"made for {fields.get('items')} items, expected {int(n_items)}"
    if any(len(r) != n_columns for r in rows):
        return None, f"a row without {n_columns} fields"
    return rows, ""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike, *, prefix: str = ".", all_of_them: bool = False,
                             min_age_s: float = 0.0) -> list[Path]:
    """Remove the temporary files and folders a killed process left in ``folder``: names that start
    with ``prefix`` (always a dot) and read ``.<name>.<pid>.tmp``, ``.<name>.tmp-<pid>-<tag>`` or
    ``.<name>.old-<pid>-<tag>``, whose process no longer runs on this machine (with ``all_of_them``:
    whatever the process; only under a lock that rules out other writers) and that were last
    modified at least ``min_age_s`` ago (for folders that processes of other machines share, whose
    process ids mean nothing here). Returns what was removed."""
    removed: list[Path] = []
    p = Path(folder)
    if not p.is_dir() or not prefix.startswith("."):
        return removed
    for entry in p.iterdir():
        name = entry.name
        if not name.startswith(prefix):
            continue
        pid = None
        if name.endswith(".tmp") and name.count(".") >= 3:
            pid = name[:-4].rsplit(".", 1)[-1]
        else:
            for marker in (".tmp-", ".old-"):
                if marker in name:
                    pid = name.rsplit(marker, 1)[-1].split("-", 1)[0]
        if pid is None or not pid.isdigit():
            continue
        if min_age_s > 0:
            try:
                if time.time() - entry.stat().st_mtime < min_age_s:
                    continue
            except FileNotFoundError:
                continue
        if all_of_them or not _pid_alive(int(pid)):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def _first_difference(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> str | None:
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            diff = _first_difference(a, b, f"{prefix}{key}.")
            if diff:
                return diff
        elif a != b:
            return f"{prefix}{key} {json.dumps(a)} -> {json.dumps(b)}"
    return None


class RunFolder:
    """The parts folder of one resumable run (see the module docstring).

    ``with RunFolder(path, settings, restart=..., what="--out ...") as run:`` takes the lock,
    removes stale temporaries, checks (or records) the settings; leaving the block releases the
    lock. ``what`` names the folder in messages (e.g. the command's ``--out``).
    """

    def __init__(self, path: str | os.PathLike, settings: Mapping[str, Any], *, restart: bool = False,
                 what: str | None = None) -> None:
        self.path = Path(path)
        self.settings = json.loads(json.dumps(dict(settings)))  # plain JSON types, as read back
        self.restart = bool(restart)
        self.what = what or str(self.path)
        self._lock_fh: Any = None

    def __enter__(self) -> Self:
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            remove_stale_temporaries(self.path, all_of_them=True)
            if self.restart:
                self._clear()
            self._check_settings()
        except BaseException:
            self._unlock()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._unlock()

    def _lock(self) -> None:
        import fcntl

        fh = open(self.path / LOCK_FILE, "a+")  # noqa: SIM115 (held open for the run: the lock)
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise InputError(f"{self.what}: another run is writing it ({holder}); wait for it to end or stop "
                             f"it") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {os.uname().nodename}\n")
        fh.flush()
        self._lock_fh = fh

    def _unlock(self) -> None:
        if self._lock_fh is not None:
            self._lock_fh.close()  # closing releases the flock
            self._lock_fh = None

    def _clear(self) -> None:
        for entry in self.path.iterdir():
            if entry.name == LOCK_FILE:
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()

    def part_names(self) -> set[str]:
        return {p.name for p in self.path.glob(f"*{PART_SUFFIX}")}

    def _check_settings(self) -> None:
        spath = self.path / SETTINGS_FILE
        if spath.is_file():
            try:
                old = json.loads(spath.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InputError(f"{self.what}: cannot read {spath} ({type(exc).__name__}); rerun with --restart "
                                 f"to start over") from None
            diff = _first_difference(old if isinstance(old, dict) else {}, self.settings)
            if diff:
                raise InputError(f"{self.what}: its parts were made with other settings ({diff}); rerun with "
                                 f"--restart to start over, or write to another --out")
            return
        if self.part_names():
            raise InputError(f"{self.what}: {self.path} holds parts but no {SETTINGS_FILE} (an older sufleca or "
                             f"another program made them); rerun with --restart to start over")
        write_text_atomic(spath, json.dumps(self.settings, indent=2, sort_keys=True) + "\n", fsync=True)

    def read_part(self, name: str, n_items: int, n_columns: int) -> tuple[list[list[str]] | None, str]:
        """``(rows, "")`` for a part that verifies, else ``(None, why)`` (``"missing"`` when absent)."""
        p = self.path / name
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            return None, "missing"
        except OSError as exc:
            return None, f"unreadable ({exc.strerror or type(exc).__name__})"
        return parse_part(data, n_items, n_columns)
