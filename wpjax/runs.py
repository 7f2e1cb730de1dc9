"""A run directory of `wpjax.train.drive` (`fit`, a sweep's programs): its files, its
config.json, and the checks on reuse.

```
run_dir/
  fit.lock        while a fit owns the directory (wpjax.runlock)
  config.json     the run's fingerprint (policy, train config, dataset digest, seeds), its
                  run id and the software that created it; written once, never rewritten
  ckpt/<step>/    committed checkpoints (wpjax.checkpoint)
  metrics.jsonl   train rows; curves.jsonl: evaluate_fn rows (wpjax.logs)
  tb/, wandb/     TensorBoard events; wandb files when wandb logging is on
```

`prepare(run_dir, fingerprint, resume=, restart=)` decides what a new `fit` may do with a
directory: start a run in an empty one; continue one only when asked (`resume`) and its
fingerprint matches (else `FingerprintMismatch`); refuse one otherwise (`RunExists`), unless
`restart`, which first removes every output of the old run (`FIT_OUTPUTS`).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from typing import Any

from wpjax import logs as wlogs
from wpjax.checkpoint import CheckpointStore
from wpjax.errors import RunDirError, RunExists
from wpjax.fingerprint import Fingerprint, require_match

__all__ = [
    "RUN_CONFIG",
    "CKPT_DIR",
    "FIT_OUTPUTS",
    "PARTS",
    "holds_run",
    "clear_outputs",
    "read_config",
    "saved_fingerprint",
    "prepare",
]

RUN_CONFIG = "config.json"
CKPT_DIR = "ckpt"
FIT_OUTPUTS = (RUN_CONFIG, wlogs.METRICS_FILE, wlogs.CURVES_FILE, CKPT_DIR, wlogs.TB_DIR,
               wlogs.WANDB_DIR)
"""What `fit` writes in a run directory (besides its lock): removed by `restart=True`."""
_RUN_FORMAT = 2  # config.json with a fingerprint; 1 (no "format" key) had none
PARTS = ("policy", "train", "dataset", "seeds")
"""The keys of config.json that form the training fingerprint (every run directory has them;
a driver job may add parts of its own, e.g. a sweep's grid, which are compared alike)."""
_NOT_PARTS = ("format", "run_id", "digest", "created_by")


def holds_run(run_dir: str) -> str | None:
    """None for a directory without `fit` outputs; "run" when it holds some; "old" for the
    layout of an older wpjax (ckpt/last, ckpt/best, config.json without a fingerprint)."""
    ckpt = os.path.join(run_dir, CKPT_DIR)
    if any(os.path.exists(os.path.join(ckpt, n)) for n in ("last", "best")):
        return "old"
    cfg = os.path.join(run_dir, RUN_CONFIG)
    if os.path.exists(cfg):
        doc = _read_json(cfg)
        return "run" if isinstance(doc, dict) and doc.get("format") == _RUN_FORMAT else "old"
    if any(os.path.exists(os.path.join(run_dir, n)) for n in FIT_OUTPUTS):
        return "run"
    return None


def _read_json(path: str) -> Any:
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, json.JSONDecodeError):
        return None


def clear_outputs(run_dir: str) -> None:
    """Remove every output of a run (`FIT_OUTPUTS`); other files of the directory stay."""
    for name in FIT_OUTPUTS:
        p = os.path.join(run_dir, name)
        if os.path.isdir(p):
            shutil.rmtree(p)
        elif os.path.exists(p):
            os.remove(p)


def saved_fingerprint(doc: dict) -> Fingerprint:
    """The fingerprint recorded in a config.json's contents: every key but format, run_id,
    digest and created_by (for a `fit` run, exactly `PARTS`)."""
    return Fingerprint.create({k: v for k, v in doc.items() if k not in _NOT_PARTS})


def read_config(run_dir: str) -> dict:
    """config.json of a run directory (RunDirError when absent, unreadable or of old format)."""
    path = os.path.join(run_dir, RUN_CONFIG)
    doc = _read_json(path)
    if doc is None:
        what = "has no" if not os.path.exists(path) else "has an unreadable"
        raise RunDirError(f"{run_dir} {what} {RUN_CONFIG}: not a run directory of "
                          "wpjax.train.fit (or a damaged one); train it again in a new run_dir")
    if doc.get("format") != _RUN_FORMAT or any(k not in doc for k in PARTS):
        raise RunDirError(f"{path} was written by an older wpjax without a fingerprint; "
                          "train again (restart=True) or use that version")
    return doc


def prepare(run_dir: str, fp: Fingerprint, *, resume: bool, restart: bool,
            software: dict) -> dict:
    """Check, replace or create the run directory's config.json (see module) -> its contents.

    Call it holding the directory's lock. `software` (`fingerprint.software_info()`) is
    recorded under "created_by" when a run starts.
    """
    kind = holds_run(run_dir)
    if kind is not None and restart:
        clear_outputs(run_dir)
        kind = None
    elif kind == "old":
        raise RunDirError(f"{run_dir} holds a run of an older wpjax (no fingerprint, "
                          "ckpt/last and ckpt/best): use a new run_dir, or restart=True to "
                          "replace it")
    elif kind is not None and not resume:
        steps = CheckpointStore(os.path.join(run_dir, CKPT_DIR)).steps()
        at = f"checkpoints up to step {steps[-1]}" if steps else "no checkpoint yet"
        raise RunExists(f"{run_dir} holds a run ({at}): resume=True continues it, "
                        "restart=True replaces it, or use a new run_dir")
    if kind is not None and os.path.exists(os.path.join(run_dir, RUN_CONFIG)):
        doc = read_config(run_dir)
        require_match(saved_fingerprint(doc), fp, run_dir=run_dir)
        return doc
    doc = {"format": _RUN_FORMAT, "run_id": uuid.uuid4().hex[:16], "digest": fp.digest,
           **fp.parts, "created_by": software}
    tmp = os.path.join(run_dir, f"{RUN_CONFIG}.tmp-{os.getpid()}")
    with open(tmp, "w") as fh:
        json.dump(doc, fh, indent=1, sort_keys=True)
    os.replace(tmp, os.path.join(run_dir, RUN_CONFIG))
    return doc
