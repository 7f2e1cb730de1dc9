"""Checkpoints that verify themselves: one committed directory per step, with checksums.

Layout: `<directory>/<step>/` holds two orbax items, `state` (the arrays) and `meta` (JSON),
and `commit.json`, the size and SHA-256 of every file of the step. orbax writes the items
into `<step>.orbax-checkpoint-tmp*` and renames it to `<step>`; `commit.json` is written after
that (to a temporary name, then renamed): a step counts only once its `commit.json` exists,
so a kill at any moment leaves either a committed step or one that `clean_partial` removes,
and whatever the caller puts in `meta` (its metrics rows, its curve rows) commits with the
arrays as one unit.

`save` also puts in the meta the SHA-256 of every array leaf (with its path, dtype and
shape) and a SHA-256 of the meta itself. Reading a step checks, in order: every file against
`commit.json` (before orbax opens any, so a truncated, garbage or flipped file costs no
reader traceback); the meta against its own hash; the leaf paths, dtypes and shapes against
the tree asked for (else `CheckpointError`: the code builds other arrays than the ones saved,
not a damaged file); the decoded arrays against their hashes. Any failure but the third
raises `CorruptCheckpoint` with a one-line reason.

`restore_newest` walks the steps newest first and returns the first intact one, with one
`CheckpointWarning` line per damaged step skipped (moved aside to `<step>.corrupt` when the
caller owns the directory, so a resumed run can write that step again).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import warnings
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from wpjax.errors import CheckpointError

__all__ = [
    "CheckpointStore",
    "Restored",
    "CorruptCheckpoint",
    "CheckpointWarning",
    "tree_checksums",
]

_TMP = ".orbax-checkpoint-tmp"
_COMMIT = "commit.json"
_DELETING = ".deleting"
_CORRUPT = ".corrupt"


class CheckpointWarning(UserWarning):
    """A damaged checkpoint step was skipped (the message names it and why)."""


class CorruptCheckpoint(Exception):
    """A checkpoint step that cannot be read back as it was written (message: why, one line)."""


@dataclasses.dataclass(frozen=True)
class Restored:
    """A verified checkpoint: its step, the state (like the tree asked for) and its meta."""

    step: int
    state: Any
    meta: dict


def _leaf_bytes(x: Any) -> tuple[np.ndarray, memoryview]:
    a = np.asarray(x)
    if not a.flags.c_contiguous:  # (np.ascontiguousarray would make a scalar 1-d)
        a = a.copy(order="C")
    if a.dtype.kind == "V" or a.dtype.name.startswith("key"):
        raise TypeError(f"cannot checksum a leaf of dtype {a.dtype}")
    return a, memoryview(a.reshape(-1).view(np.uint8))


def tree_checksums(tree: Any) -> list[list[Any]]:
    """[[path, dtype, shape, sha256 hex], ...] of every array leaf of `tree` (host copies)."""
    host = jax.device_get(tree)
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(host)[0]:
        a, raw = _leaf_bytes(leaf)
        out.append([jax.tree_util.keystr(path), a.dtype.str, list(a.shape),
                    hashlib.sha256(raw).hexdigest()])
    return out


def _structure(tree: Any) -> list[list[Any]]:
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out.append([jax.tree_util.keystr(path), np.dtype(leaf.dtype).str, list(leaf.shape)])
    return out


def _file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _meta_hash(meta: dict) -> str:
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _abstract(like: Any) -> Any:
    device = jax.devices()[0]

    def one(x):
        sharding = getattr(x, "sharding", None)
        if sharding is None:
            sharding = jax.sharding.SingleDeviceSharding(device)
        return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sharding)

    return jax.tree.map(one, like)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    name = type(e).__name__
    return f"{name}: {text[:160]}{'...' if len(text) > 160 else ''}" if text else name


class CheckpointStore:
    """The checkpoint steps under one directory (see module docstring)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = os.path.abspath(os.fspath(directory))

    # ------------------------------------------------------------------ listing

    def path(self, step: int) -> str:
        """Directory of `step`."""
        return os.path.join(self.directory, str(int(step)))

    def steps(self) -> list[int]:
        """Committed steps, oldest first (uncommitted, temporary and moved-aside ones excluded)."""
        if not os.path.isdir(self.directory):
            return []
        return sorted(int(n) for n in os.listdir(self.directory)
                      if n.isdigit() and os.path.exists(os.path.join(self.directory, n, _COMMIT)))

    def clean_partial(self) -> list[str]:
        """Remove what a killed save or delete left (orbax temporaries, steps without a
        commit.json, half-deleted steps) -> the names removed."""
        removed = []
        if not os.path.isdir(self.directory):
            return removed
        for n in sorted(os.listdir(self.directory)):
            p = os.path.join(self.directory, n)
            uncommitted = n.isdigit() and not os.path.exists(os.path.join(p, _COMMIT))
            if _TMP in n or _DELETING in n or uncommitted:
                shutil.rmtree(p, ignore_errors=True)
                removed.append(n)
        return removed

    # ------------------------------------------------------------------ writing

    def save(self, step: int, state: Any, meta: dict) -> None:
        """Write `state` and `meta` (JSON-able; gets step, checksums, its own hash) as one step."""
        meta = dict(meta)
        meta["step"] = int(step)
        meta["checksums"] = tree_checksums(state)
        meta["meta_sha256"] = _meta_hash(meta)
        os.makedirs(self.directory, exist_ok=True)
        target = self.path(step)
        if os.path.exists(target):  # a step written again after a fallback: replace it
            self.delete(step)
        self._write(target, state, meta)
        self._commit(target)

    def _write(self, target: str, state: Any, meta: dict) -> None:
        import orbax.checkpoint as ocp

        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            ckptr.save(target, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))

    def _commit(self, target: str) -> None:
        files = {}
        for root, _, names in os.walk(target):
            for name in names:
                p = os.path.join(root, name)
                rel = os.path.relpath(p, target)
                if rel not in (_COMMIT, f"{_COMMIT}.tmp"):
                    files[rel] = [os.path.getsize(p), _file_sha256(p)]
        tmp = os.path.join(target, f"{_COMMIT}.tmp")
        with open(tmp, "w") as fh:
            json.dump({"format": 1, "files": files}, fh, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, os.path.join(target, _COMMIT))

    def verify_files(self, step: int) -> None:
        """CorruptCheckpoint unless every file of `step` matches its size and hash in
        commit.json (and none is missing)."""
        target = self.path(step)
        try:
            with open(os.path.join(target, _COMMIT)) as fh:
                files = json.load(fh)["files"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise CorruptCheckpoint(f"its {_COMMIT} cannot be read ({_one_line(e)})") from None
        for rel, (size, digest) in sorted(files.items()):
            p = os.path.join(target, rel)
            if not os.path.exists(p):
                raise CorruptCheckpoint(f"its file {rel} is missing")
            got = os.path.getsize(p)
            if got != size:
                raise CorruptCheckpoint(f"its file {rel} has {got} bytes, {size} were written")
            if _file_sha256(p) != digest:
                raise CorruptCheckpoint(f"its file {rel} differs from its checksum")

    def delete(self, step: int) -> None:
        """Remove a step (renamed first, so a kill mid-delete leaves no half step)."""
        src = self.path(step)
        if not os.path.exists(src):
            return
        dst = f"{src}{_DELETING}-{os.getpid()}"
        os.replace(src, dst)
        shutil.rmtree(dst, ignore_errors=True)

    def set_aside(self, step: int) -> str:
        """Rename a damaged step to `<step>.corrupt[-n]` (kept for inspection) -> new path."""
        src = self.path(step)
        dst, n = f"{src}{_CORRUPT}", 1
        while os.path.exists(dst):
            dst, n = f"{src}{_CORRUPT}-{n}", n + 1
        os.replace(src, dst)
        return dst

    def retain(self, keep_last: int, keep_best: int, values: dict[int, float]) -> list[int]:
        """Delete every step but the newest `keep_last` and the `keep_best` lowest `values`
        (steps without a value are never "best"; NaN counts as worst) -> deleted steps."""
        steps = self.steps()
        keep = set(steps[-max(int(keep_last), 1):])
        ranked = sorted((s for s in steps if s in values),
                        key=lambda s: (np.inf if np.isnan(values[s]) else values[s], -s))
        keep.update(ranked[: max(int(keep_best), 0)])
        gone = [s for s in steps if s not in keep]
        for s in gone:
            self.delete(s)
        return gone

    # ------------------------------------------------------------------ reading

    def read_meta(self, step: int) -> dict:
        """The verified meta of `step` (CorruptCheckpoint if unreadable or not its own hash)."""
        import orbax.checkpoint as ocp

        path = self.path(step)
        self.verify_files(step)
        try:
            with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
                meta = ckptr.restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = dict(meta["meta"])
        except Exception as e:  # any reader failure means this step is unusable
            raise CorruptCheckpoint(f"its meta cannot be read ({_one_line(e)})") from None
        if meta.get("meta_sha256") != _meta_hash(meta):
            raise CorruptCheckpoint("its meta does not match its own checksum")
        if meta.get("step") != int(step) or not isinstance(meta.get("checksums"), list):
            raise CorruptCheckpoint("its meta is not a wpjax checkpoint meta")
        return meta

    def restore(self, step: int, like: Any, meta: dict | None = None) -> Restored:
        """State of `step` shaped like `like` (arrays or ShapeDtypeStructs), verified.

        `meta`: the step's meta from `read_meta` (which checked its files), or None to read it.

        CorruptCheckpoint for a damaged step; CheckpointError when the saved leaves (paths,
        dtypes, shapes) are not those of `like`.
        """
        import orbax.checkpoint as ocp

        meta = self.read_meta(step) if meta is None else meta  # (read_meta checks the files)
        saved = [c[:3] for c in meta["checksums"]]
        want = _structure(like)
        if saved != want:
            first = next((f"{a} saved, {b} asked" for a, b in zip(saved, want) if a != b),
                         f"{len(saved)} leaves saved, {len(want)} asked")
            raise CheckpointError(
                f"{self.path(step)}: the checkpoint's arrays are not the ones this code builds "
                f"({first}); it was written by another version of the code "
                f"({meta.get('software', {}).get('commit')}): load it with that version, or "
                "start a new run"
            )
        try:
            with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
                out = ckptr.restore(self.path(step), args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(_abstract(like))))
            state = out["state"]
            got = tree_checksums(state)
        except Exception as e:  # any reader failure means this step is unusable
            raise CorruptCheckpoint(f"its arrays cannot be read ({_one_line(e)})") from None
        for (path, _, _, h_saved), (_, _, _, h_got) in zip(meta["checksums"], got):
            if h_saved != h_got:
                raise CorruptCheckpoint(f"the checksum of {path} differs from the one saved")
        return Restored(step=int(step), state=state, meta=meta)

    def restore_newest(
        self,
        like: Any,
        *,
        set_aside: bool,
        check_meta: Callable[[dict], None] | None = None,
        max_step: int | None = None,
    ) -> Restored | None:
        """Newest intact step (<= max_step), or None; damaged ones are skipped with a warning.

        `check_meta(meta)` runs before the arrays are read (e.g. a fingerprint check); what it
        raises propagates. With `set_aside`, damaged steps are renamed (`set_aside`).
        """
        for step in reversed(self.steps()):
            if max_step is not None and step > max_step:
                continue
            try:
                meta = self.read_meta(step)
                if check_meta is not None:
                    check_meta(meta)
                return self.restore(step, like, meta)
            except CorruptCheckpoint as e:
                where = self.path(step)
                moved = f"; moved to {self.set_aside(step)}" if set_aside else ""
                warnings.warn(f"checkpoint {where} is damaged: {e}{moved}; using an older step",
                              CheckpointWarning, stacklevel=2)
        return None
