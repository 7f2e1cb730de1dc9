"""A lock file that gives one process at a time a run directory.

`RunLock(run_dir)` holds `run_dir/fit.lock`: the file names the owner (pid, host, process
start time, UTC time) and the owner keeps an exclusive `flock` on it, which the kernel drops
when the owner dies however it dies. Acquiring:

- the same process already holds it (a `fit` inside an experiment that locked the directory
  first): re-entered; the outermost release gives it back;
- another process holds the flock, or the file names a live process on this host:
  `RunDirLocked` at once, naming the pid, host and the lock file;
- the file is left by a dead process (its pid is gone, a zombie, or reused by a process that
  started later): taken over with a `RunDirWarning`.

On file systems without `flock` the pid check alone decides. Imports nothing heavy, so a
second process can hold a lock cheaply (the tests do).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import threading
import warnings
from typing import Any

from wpjax.errors import RunDirLocked

__all__ = ["RunLock", "RunDirWarning", "LOCK_NAME", "read_lock"]

LOCK_NAME = "fit.lock"

_held: dict[str, list[int]] = {}  # abspath of a lock file -> [nesting depth, fd], this process
_held_guard = threading.Lock()


class RunDirWarning(UserWarning):
    """Something about a run directory was repaired (a stale lock taken over)."""


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """(state letter, start time in clock ticks) of a pid from /proc, or None where unknown."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            text = fh.read()
    except OSError:
        return None
    rest = text[text.rfind(")") + 2:].split()  # fields after the command name
    try:
        return rest[0], int(rest[19])
    except (IndexError, ValueError):
        return None


def _alive(pid: int, start: int | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by another user
    except OSError:
        return False
    stat = _proc_stat(pid)
    if stat is None:
        return True
    state, started = stat
    if state in ("Z", "X"):
        return False
    return start is None or started == start


def read_lock(path: str | os.PathLike) -> dict[str, Any] | None:
    """Contents of a lock file (pid, host, start, utc), or None when absent or unreadable."""
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, json.JSONDecodeError):
        return None


class RunLock:
    """Context manager holding `run_dir/fit.lock` (see module docstring)."""

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.run_dir = os.path.abspath(os.fspath(run_dir))
        self.path = os.path.join(self.run_dir, LOCK_NAME)

    def _info(self) -> dict[str, Any]:
        stat = _proc_stat(os.getpid())
        return {
            "pid": os.getpid(),
            "host": platform.node(),
            "start": None if stat is None else stat[1],
            "utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        }

    def _locked_error(self, info: dict[str, Any] | None) -> RunDirLocked:
        info = info or {}
        return RunDirLocked(
            f"{self.run_dir} is in use by pid {info.get('pid', '?')} on host "
            f"{info.get('host', '?')} (since {info.get('utc', '?')} UTC): wait for that run, "
            f"use another run directory, or delete {self.path} if that process is gone"
        )

    def acquire(self) -> RunLock:
        """Take the lock (RunDirLocked at once if a live process holds it)."""
        with _held_guard:
            if self.path in _held:
                _held[self.path][0] += 1
                return self
            os.makedirs(self.run_dir, exist_ok=True)
            for _ in range(10):
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    if not _flock(fd):
                        raise self._locked_error(read_lock(self.path))
                    try:  # the file may have been removed and re-created since our open
                        same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                    except FileNotFoundError:
                        same = False
                    if not same:
                        os.close(fd)
                        continue
                    self._take(fd)
                except BaseException:
                    os.close(fd)
                    raise
                _held[self.path] = [1, fd]
                return self
            raise RunDirLocked(f"{self.run_dir}: cannot take the lock {self.path} (other "
                               "processes keep replacing it); try again")

    def _take(self, fd: int) -> None:
        """With the flock held: refuse a live owner named in the file, else write our info."""
        raw = os.read(fd, 1 << 16)
        if raw.strip():
            try:
                info = json.loads(raw)
            except json.JSONDecodeError:
                info = None
            if isinstance(info, dict):
                pid, host = int(info.get("pid", -1)), str(info.get("host", "?"))
                if host == platform.node() and pid != os.getpid() and _alive(
                    pid, info.get("start")
                ):
                    raise self._locked_error(info)
                what = f"a stale lock of pid {pid} on host {host} (that run is gone)"
            else:
                what = "an unreadable lock file"
            warnings.warn(f"{self.run_dir}: taking over {what}", RunDirWarning, stacklevel=4)
        os.lseek(fd, 0, os.SEEK_SET)
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(self._info()).encode())
        os.fsync(fd)

    def release(self) -> None:
        """Give the lock back (the file is removed when the outermost holder releases it)."""
        with _held_guard:
            entry = _held.get(self.path)
            if entry is None:
                return
            if entry[0] > 1:
                entry[0] -= 1
                return
            del _held[self.path]
            try:
                os.remove(self.path)  # before unlocking: a waiter then sees a fresh file
            except FileNotFoundError:
                pass
            os.close(entry[1])  # drops the flock

    @property
    def held(self) -> bool:
        """True while this process holds the lock."""
        return self.path in _held

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _flock(fd: int) -> bool:
    """Exclusive non-blocking flock on fd: False if another process holds one (True where the
    file system has no flock: the pid check then decides)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:
        return True
    return True
