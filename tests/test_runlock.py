"""wpjax.runlock: one process at a time owns a run directory (tested with real processes)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wpjax import errors, runlock

REPO = Path(__file__).resolve().parents[1]

HOLDER = """
import sys
from wpjax.runlock import RunLock
lock = RunLock(sys.argv[1]).acquire()
print("held", flush=True)
sys.stdin.read()
lock.release()
"""


def start_holder(run_dir):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_process_is_refused_at_once_and_a_dead_ones_lock_taken_over(tmp_path):
    holder = start_holder(tmp_path)
    try:
        t0 = time.monotonic()
        with pytest.raises(errors.RunDirLocked, match=f"in use by pid {holder.pid} on host"):
            runlock.RunLock(tmp_path).acquire()
        assert time.monotonic() - t0 < 1.0
        info = runlock.read_lock(tmp_path / runlock.LOCK_NAME)
        assert info["pid"] == holder.pid
    finally:
        holder.send_signal(signal.SIGKILL)  # dies holding it: no release, the file stays
        holder.wait()
    assert (tmp_path / runlock.LOCK_NAME).exists()
    with pytest.warns(runlock.RunDirWarning, match=f"stale lock of pid {holder.pid}"):
        lock = runlock.RunLock(tmp_path).acquire()
    assert runlock.read_lock(tmp_path / runlock.LOCK_NAME)["pid"] == os.getpid()
    lock.release()
    assert not (tmp_path / runlock.LOCK_NAME).exists()


def test_a_clean_release_lets_the_next_process_in(tmp_path):
    holder = start_holder(tmp_path)
    holder.communicate("")  # the holder releases and exits
    with runlock.RunLock(tmp_path) as lock:  # no warning: nothing stale
        assert lock.held
    assert not (tmp_path / runlock.LOCK_NAME).exists()


def _proc_start(pid):
    return runlock._proc_stat(pid)[1]


def test_a_lock_file_naming_a_live_pid_is_respected(tmp_path):
    """Without a flock (another file system, an older writer), the pid check decides."""
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        info = {"pid": sleeper.pid, "host": os.uname().nodename,
                "start": _proc_start(sleeper.pid), "utc": "2026-01-01 00:00:00"}
        (tmp_path / runlock.LOCK_NAME).write_text(json.dumps(info))
        with pytest.raises(errors.RunDirLocked, match=str(sleeper.pid)):
            runlock.RunLock(tmp_path).acquire()
        # the same pid number with another start time: a reused pid, so the lock is stale
        info["start"] += 1
        (tmp_path / runlock.LOCK_NAME).write_text(json.dumps(info))
        with pytest.warns(runlock.RunDirWarning, match="stale"):
            runlock.RunLock(tmp_path).acquire().release()
    finally:
        sleeper.kill()
        sleeper.wait()
    (tmp_path / runlock.LOCK_NAME).write_text("{not json")
    with pytest.warns(runlock.RunDirWarning, match="unreadable"):
        runlock.RunLock(tmp_path).acquire().release()


def test_reentrant_in_one_process(tmp_path):
    outer = runlock.RunLock(tmp_path).acquire()
    with runlock.RunLock(tmp_path / ".") as inner:
        assert inner.held
    assert (tmp_path / runlock.LOCK_NAME).exists() and outer.held
    outer.release()
    assert not (tmp_path / runlock.LOCK_NAME).exists()
