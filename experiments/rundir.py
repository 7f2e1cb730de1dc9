"""Run directories and the files in them: status, JSON / CSV / JSON-lines, run info.

An experiment writes into `make_run_dir(...)` (`runs/<experiment>/<UTC timestamp>-<preset>`,
or `--out`), records whether it finished in `status.json` (`save_status`), and prints the
directory as its last line (`finish`). `run_info()` captures the commit, devices, versions
and wall time that a result is reported with.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "runs"


# ----------------------------------------------------------------------------- run dirs


def timestamp() -> str:
    """UTC timestamp used in run directory names, e.g. 20261213-044200."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


def make_run_dir(
    experiment: str, preset: str, *, out: str | os.PathLike | None = None, resume: bool = False,
    root: str | os.PathLike | None = None,
) -> Path:
    """Create and return the run directory.

    `out` wins when given. Otherwise `root/<experiment>/<timestamp>-<preset>` (root defaults to
    `<repo>/runs`); with `resume`, the latest existing `*-<preset>` directory is reused.
    """
    if out is not None:
        d = Path(out)
    else:
        base = Path(root) if root is not None else RUNS
        base = base / experiment
        d = None
        if resume and base.is_dir():
            prev = sorted(p for p in base.iterdir() if p.is_dir() and p.name.endswith(f"-{preset}"))
            d = prev[-1] if prev else None
        if d is None:
            d = base / f"{timestamp()}-{preset}"
            n = 1
            while d.exists():  # two runs in one second
                d = base / f"{timestamp()}-{preset}-{n}"
                n += 1
    d.mkdir(parents=True, exist_ok=True)
    return d


def save_status(run_dir: str | os.PathLike, *, finished: bool, **fields: Any) -> Path:
    """Write `<run_dir>/status.json`: {"finished": finished, **fields} (e.g. the method and
    step a time budget stopped at, for `--resume`)."""
    return save_json(Path(run_dir) / "status.json", {"finished": finished, **fields})


def finish(run_dir: str | os.PathLike, *, t0: float | None = None) -> None:
    """Print the run directory (and wall time) as the last line of an experiment."""
    wall = f" ({time.time() - t0:.1f} s)" if t0 is not None else ""
    print(f"run directory: {Path(run_dir).resolve()}{wall}")


# ----------------------------------------------------------------------------- files


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "tolist") and hasattr(x, "dtype"):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return x


def save_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write `obj` (dicts, lists, dataclasses, numpy/jax arrays) as indented JSON; non-finite
    floats become null."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")
    return p


def load_json(path: str | os.PathLike) -> Any:
    """Read a JSON file."""
    return json.loads(Path(path).read_text())


def save_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write dict rows as CSV (columns = union of keys in first-seen order)."""
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _jsonable(v) for k, v in r.items()})
    return p


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Records of a JSON-lines file (lines cut by a kill are skipped; [] when it is missing)."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


# ----------------------------------------------------------------------------- run info


def git_commit(short: bool = True) -> str:
    """Current commit (with '+dirty' if tracked files changed), or 'unknown'."""
    try:
        args = ["git", "rev-parse", "--short" if short else "--verify", "HEAD"]
        c = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=10)
        if c.returncode != 0:
            return "unknown"
        commit = c.stdout.strip()
        d = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                           capture_output=True, text=True, timeout=10)
        return commit + ("+dirty" if d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def device_summary() -> str:
    """E.g. '1 x NVIDIA H100 80GB HBM3 (gpu)' or '4 x cpu (cpu)'."""
    import jax

    devs = jax.devices()
    kinds = sorted({getattr(d, "device_kind", d.platform) for d in devs})
    return f"{len(devs)} x {', '.join(kinds)} ({devs[0].platform})"


def run_info(t0: float | None = None, **extra: Any) -> dict[str, Any]:
    """Commit, devices, versions, host, UTC time and wall seconds since `t0` (`time.time()`)."""
    import jax

    info = {
        "commit": git_commit(),
        "devices": device_summary(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
        "utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "argv": " ".join(sys.argv),
    }
    if t0 is not None:
        info["wall_s"] = round(time.time() - t0, 1)
    info.update(extra)
    return info
