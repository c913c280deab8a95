"""Run folders are owned by one run: a lock file, ``FOLDER/.taichi-gem.lock``.

:func:`folder_lock` takes it for the duration of a run (``taichi-gem run``, each run of
``taichi-gem example`` and the example's own folder). The file holds one JSON line, the pid,
host, command and start time of its holder; the lock itself is the operating system's
(``flock``) on that file, which ends with the process however it ends, so

- a folder whose lock a live process holds is refused with one line naming that process
  (:class:`FolderBusy`);
- a lock file left by a process that died (``kill -9``, a crash, a power cut) is taken
  over, with a one-line note naming the dead holder;
- the holder removes the file when it is done.

Nested takes of the same folder by one process (``example bending`` locks the folder that
its run then locks again) are counted, not refused. On a platform without ``fcntl`` the
file's existence is the lock and a left-over file is refused (remove it by hand).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # no flock (Windows): the file's existence is the lock
    fcntl = None

__all__ = ["LOCK_NAME", "FolderBusy", "folder_lock", "lock_holder"]

LOCK_NAME = ".taichi-gem.lock"

_held: dict = {}  # resolved folder -> [fd, nesting depth], the locks this process holds


class FolderBusy(ValueError):
    """The run folder is locked by another run (one-line message)."""


def _note(text: str) -> None:
    print(f"taichi-gem: note: {text}", file=sys.stderr)


def lock_holder(folder) -> dict | None:
    """The record (pid, host, command, started) in a folder's lock file, or None."""
    try:
        text = (Path(folder) / LOCK_NAME).read_text()
    except OSError:
        return None
    return _parse(text)


def _parse(text: str) -> dict | None:
    try:
        rec = json.loads(text)
    except ValueError:
        return None
    return rec if isinstance(rec, dict) else None


def _who(rec: dict | None) -> str:
    if not rec:
        return "a process whose record is unreadable"
    return (f"pid {rec.get('pid', '?')} on {rec.get('host', '?')}"
            + (f", {rec['command']}" if rec.get("command") else "")
            + (f", since {rec['started']}" if rec.get("started") else ""))


def _record(command: str) -> bytes:
    rec = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
           "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    return (json.dumps(rec) + "\n").encode()


def _read_fd(fd) -> dict | None:
    os.lseek(fd, 0, os.SEEK_SET)
    data = b""
    while chunk := os.read(fd, 4096):
        data += chunk
    return _parse(data.decode(errors="replace")) if data.strip() else None


def _busy(folder: Path, rec: dict | None, hint: str) -> FolderBusy:
    return FolderBusy(f"{folder}: another taichi-gem run holds this folder ({_who(rec)}); "
                      + hint)


def _acquire_flock(folder: Path, path: Path, command: str, note) -> int:
    """Open and flock the lock file (retrying if its holder removed it meanwhile)."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            rec = _read_fd(fd)
            os.close(fd)
            raise _busy(folder, rec, "wait for it to end, or give another output folder") \
                from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # locked a file its holder had just removed: lock the new one
    old = _read_fd(fd)
    if old is not None:
        note(f"{folder}: took over the lock left by {_who(old)}, which is no longer running")
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, _record(command))
    os.fsync(fd)
    return fd


def _acquire_exclusive(folder: Path, path: Path, command: str) -> int:
    """Without flock: create the file exclusively; an existing one is refused."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise _busy(folder, lock_holder(folder), f"if that run is gone, remove {path}") \
            from None
    os.write(fd, _record(command))
    return fd


@contextmanager
def folder_lock(folder, command: str = "", note=_note):
    """Hold the lock of a run folder (created if missing) for the ``with`` block.

    Parameters
    ----------
    folder : path
        The run folder.
    command : str
        What holds it, for the message another run gets (e.g. ``"run scene.toml"``).
    note : callable
        Receives the one-line note when a dead process's lock is taken over (default:
        printed to stderr).

    Raises
    ------
    FolderBusy
        Another live process holds the folder (one line naming it).
    ValueError
        ``folder`` is a file.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder}: is a file, not a folder (the output folder of a run)")
    folder.mkdir(parents=True, exist_ok=True)
    key = str(folder.resolve())
    if key in _held:
        _held[key][1] += 1
    else:
        path = folder / LOCK_NAME
        fd = (_acquire_flock(folder, path, command, note) if fcntl is not None
              else _acquire_exclusive(folder, path, command))
        _held[key] = [fd, 1]
    try:
        yield folder
    finally:
        _release(key, folder / LOCK_NAME)


def _release(key: str, path: Path) -> None:
    entry = _held[key]
    entry[1] -= 1
    if entry[1]:
        return
    del _held[key]
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    os.close(entry[0])
