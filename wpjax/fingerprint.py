"""Fingerprints: what determines a result, as canonical JSON parts and their SHA-256 digest.

A training result is determined by the policy (its name, horizons and config), the train
config (optimiser, schedule, EMA, the validation split settings), the dataset's arrays (obs,
action, episode_ends: hashed) and the seeds. `training_fingerprint` collects them:

```python
fp = training_fingerprint(policy, train_config, dataset, seeds)
fp.parts   # {"policy": {...}, "train": {...}, "dataset": {"sha256": ..., ...}, "seeds": [...]}
fp.digest  # sha256 of the canonical JSON of parts
```

`differences(saved, asked)` lists the dotted paths where two part trees differ (numbers compare
by value, so `1` and `1.0` agree); `require_match` raises `FingerprintMismatch` with a one-line
message naming the first differences and the fix. Evaluations can fingerprint their own
settings the same way (`Fingerprint.create({"training": fp.digest, "n_envs": 1000, ...})`).

The software that wrote a result (`software_info`: wpjax version, git commit, jax version) is
recorded beside a fingerprint for information, never part of it.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
import platform
import subprocess
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wpjax import configs
from wpjax.errors import ConfigError, FingerprintMismatch

__all__ = [
    "Fingerprint",
    "Difference",
    "training_fingerprint",
    "dataset_digest",
    "policy_part",
    "differences",
    "require_match",
    "software_info",
]


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


@dataclasses.dataclass(frozen=True)
class Fingerprint:
    """JSON parts (str keys; values as `configs.encode` gives them) and their SHA-256 digest."""

    parts: Mapping[str, Any]
    digest: str

    @classmethod
    def create(cls, parts: Mapping[str, Any]) -> Fingerprint:
        """Fingerprint of JSON-able `parts` (ConfigError if they are not plain JSON values)."""
        try:
            text = _canonical(dict(parts))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"fingerprint parts must be plain JSON values: {e}") from None
        return cls(parts=json.loads(text), digest=hashlib.sha256(text.encode()).hexdigest())

    def short(self) -> str:
        """First 12 hex digits of the digest (for messages and file names)."""
        return self.digest[:12]


@dataclasses.dataclass(frozen=True)
class Difference:
    """One differing leaf: dotted `path`, the `saved` and the `asked` JSON values (None: absent)."""

    path: str
    saved: Any
    asked: Any

    def __str__(self) -> str:
        return f"{self.path}: {_show(self.saved)} in the checkpoint, {_show(self.asked)} asked"


def _show(value: Any) -> str:
    if isinstance(value, dict) and "__class__" in value:
        return str(value["__class__"]).rsplit(".", 1)[-1]
    if isinstance(value, dict) and "__float__" in value:
        return str(value["__float__"])
    if isinstance(value, str):
        return value if len(value) <= 16 else value[:12] + "…"
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


def dataset_digest(dataset: Any) -> dict[str, Any]:
    """{"sha256", "n_frames", "n_episodes", "obs_dim", "action_dim"} of a dataset's training arrays.

    Hashes obs and action as float32 and episode_ends as int64 (the values training uses),
    with their shapes; `state` and `meta` do not enter training and are not hashed.
    """
    h = hashlib.sha256()
    arrays = (("obs", np.float32), ("action", np.float32), ("episode_ends", np.int64))
    shapes = {}
    for name, dtype in arrays:
        x = np.ascontiguousarray(np.asarray(getattr(dataset, name), dtype))
        shapes[name] = x.shape
        h.update(f"{name}:{x.dtype.str}:{x.shape};".encode())
        h.update(memoryview(x).cast("B"))
    obs_shape = shapes["obs"]
    return {
        "sha256": h.hexdigest(),
        "n_frames": int(obs_shape[0]),
        "n_episodes": int(shapes["episode_ends"][0]),
        "obs_dim": int(obs_shape[1]) if len(obs_shape) > 1 else 0,
        "action_dim": int(shapes["action"][1]) if len(shapes["action"]) > 1 else 0,
    }


def policy_part(policy: Any) -> dict[str, Any]:
    """The policy's part: name, horizons, padding, EMA flag and its config (encoded).

    A config that is not a wpjax config dataclass (a custom trunk, say) is recorded by its
    repr under "__repr__": it still fingerprints the run, but `wpjax.train.load` then needs
    the policy passed in.
    """
    try:
        cfg = configs.encode(policy.config, where="policy.config")
    except ConfigError:
        cfg = {"__repr__": repr(policy.config)}
    return {
        "name": policy.name,
        "config": cfg,
        "obs_horizon": int(policy.obs_horizon),
        "action_horizon": int(policy.action_horizon),
        "window": int(policy.window),
        "pad_before": int(policy.pad_before),
        "pad_after": int(policy.pad_after),
        "use_ema": bool(policy.use_ema),
    }


def training_fingerprint(
    policy: Any, train_config: Any, dataset: Any, seeds: Sequence[int]
) -> Fingerprint:
    """Fingerprint of a training run: policy, train config, dataset digest, seeds (see module)."""
    return Fingerprint.create({
        "policy": policy_part(policy),
        "train": configs.encode(train_config, where="train"),
        "dataset": dataset_digest(dataset),
        "seeds": [int(s) for s in seeds],
    })


def _leaves(value: Any, path: str) -> dict[str, Any]:
    if isinstance(value, dict) and value and "__float__" not in value:
        out: dict[str, Any] = {}
        for k in sorted(value):
            out.update(_leaves(value[k], f"{path}.{k}" if path else str(k)))
        return out
    return {path: value}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return a == b
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


_MISSING = object()


def differences(saved: Mapping[str, Any], asked: Mapping[str, Any]) -> list[Difference]:
    """Leaves where two part trees differ, by dotted path (a changed class is one difference)."""
    out = []
    la, lb = _leaves(dict(saved), ""), _leaves(dict(asked), "")
    for path in sorted(set(la) | set(lb)):
        a, b = la.get(path, _MISSING), lb.get(path, _MISSING)
        if a is _MISSING or b is _MISSING or not _same(a, b):
            out.append(Difference(path, None if a is _MISSING else a,
                                  None if b is _MISSING else b))
    # a changed class: report the class, not every field that came with it
    classes = [d for d in out if d.path.endswith(".__class__")]
    for c in classes:
        if c not in out:  # inside a class already reported
            continue
        prefix = c.path[: -len(".__class__")]
        out = [d for d in out if d is c or not d.path.startswith(prefix + ".")]
        out[out.index(c)] = Difference(prefix, {"__class__": c.saved}, {"__class__": c.asked})
    return out


def require_match(
    saved: Fingerprint | Mapping[str, Any],
    asked: Fingerprint | Mapping[str, Any],
    *,
    run_dir: str | os.PathLike,
    fix: str = "use a new run_dir, or restart=True to replace the old run",
    max_shown: int = 3,
) -> None:
    """Raise FingerprintMismatch (one-line message) unless the fingerprints agree leaf by leaf."""
    sp = saved.parts if isinstance(saved, Fingerprint) else saved
    ap = asked.parts if isinstance(asked, Fingerprint) else asked
    diffs = differences(sp, ap)
    if not diffs:
        return
    shown = "; ".join(str(d) for d in diffs[:max_shown])
    more = f" (and {len(diffs) - max_shown} more)" if len(diffs) > max_shown else ""
    raise FingerprintMismatch(
        f"{os.fspath(run_dir)} holds a run of other settings: {shown}{more}; {fix}",
        run_dir=os.fspath(run_dir), differences=tuple(diffs),
    )


def _git(args: list[str]) -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def software_info() -> dict[str, Any]:
    """wpjax version, git commit of wpjax's checkout (None outside one; '+dirty' if edited),
    jax version, python, host and UTC time: recorded for information, never compared."""
    import jax

    import wpjax

    commit = _git(["rev-parse", "HEAD"])
    if commit is not None and _git(["status", "--porcelain", "--untracked-files=no"]):
        commit += "+dirty"
    return {
        "wpjax": wpjax.__version__,
        "commit": commit,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
        "utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
    }
