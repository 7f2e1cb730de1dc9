"""Where training metrics go: JSONL files (the source of truth), TensorBoard, wandb, a tqdm bar.

- `metrics.jsonl`: one row per logged chunk, `{"step", "time", "loss", "loss_per_seed", ...}`;
  `curves.jsonl`: one row per `evaluate_fn` call, `{"step", "time", "eval_seconds", key:
  per-seed values}`. `wpjax.train.fit` rewrites both from the newest intact checkpoint when it
  resumes, so they never hold rows of steps that were lost.
- `TensorBoardLog` writes the same rows as scalars under `run_dir/tb/` (tensorboardX), rebuilt
  on resume from the JSONL rows; `read_tensorboard_scalars` reads event files back.
- `WandbLog` logs them to Weights & Biases when asked (`wandb=` argument or the WPJAX_WANDB
  environment variable); wandb is imported only then.
- `TrainProgress`: a tqdm bar whose rate and ETA count training only: the first chunk (the
  compile) is reported once as its own time, and time between chunks (evaluation, checkpoints)
  is left out.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from wpjax.errors import UserError

__all__ = [
    "METRICS_FILE",
    "CURVES_FILE",
    "TB_DIR",
    "WANDB_DIR",
    "read_jsonl",
    "write_jsonl",
    "append_jsonl",
    "TensorBoardLog",
    "read_tensorboard_scalars",
    "WandbLog",
    "wandb_settings",
    "TrainProgress",
]

METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.jsonl"
TB_DIR = "tb"
WANDB_DIR = "wandb"


# ----------------------------------------------------------------------------- JSONL


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Rows of a JSONL file ([] when absent; a line cut by a kill is skipped)."""
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as fh:
        for line in fh:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def write_jsonl(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> None:
    """Replace `path` with `rows` atomically (a temporary file renamed over it)."""
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    os.replace(tmp, path)


def append_jsonl(path: str | os.PathLike, row: Mapping[str, Any]) -> None:
    """Append one row (flushed)."""
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")


# ----------------------------------------------------------------------------- TensorBoard


def _scalars(row: Mapping[str, Any], prefix: str, seeds: Sequence[int]) -> dict[str, float]:
    """TensorBoard tags of one JSONL row: means under `prefix/key`, seeds under `.../seed<s>`."""
    out: dict[str, float] = {}
    for k, v in row.items():
        if k in ("step", "time"):
            continue
        if isinstance(v, bool):
            continue
        if isinstance(v, int | float):
            out[f"{prefix}/{k}"] = float(v)
            continue
        if isinstance(v, list):
            try:
                a = np.asarray(v, np.float64)
            except (TypeError, ValueError):
                continue
            if a.ndim == 0 or a.shape[0] != len(seeds) or a.size == 0:
                continue
            base = k[: -len("_per_seed")] if k.endswith("_per_seed") else k
            if not k.endswith("_per_seed"):
                out[f"{prefix}/{base}"] = float(np.mean(a))
            per = a.reshape(a.shape[0], -1).mean(axis=1)
            for s, x in zip(seeds, per):
                out[f"{prefix}/{base}/seed{s}"] = float(x)
    return out


class TensorBoardLog:
    """TensorBoard event files of the metrics and curve rows (tags `train/...`, `eval/...`)."""

    def __init__(self, logdir: str | os.PathLike, seeds: Sequence[int]) -> None:
        from tensorboardX import SummaryWriter

        self.logdir = os.fspath(logdir)
        self.seeds = [int(s) for s in seeds]
        self._writer = SummaryWriter(logdir=self.logdir, flush_secs=30)

    @classmethod
    def rebuilt(
        cls, logdir: str | os.PathLike, seeds: Sequence[int],
        metrics: Sequence[Mapping[str, Any]] = (), curves: Sequence[Mapping[str, Any]] = (),
    ) -> TensorBoardLog:
        """A fresh log directory holding exactly `metrics` and `curves` (old events removed)."""
        shutil.rmtree(logdir, ignore_errors=True)
        log = cls(logdir, seeds)
        for r in metrics:
            log.write(r, "train")
        for r in curves:
            log.write(r, "eval")
        log.flush()
        return log

    def write(self, row: Mapping[str, Any], prefix: str) -> None:
        """Scalars of one row at its step (and its wall time)."""
        step, wall = int(row["step"]), row.get("time")
        for tag, value in _scalars(row, prefix, self.seeds).items():
            self._writer.add_scalar(tag, value, step, walltime=wall)

    def flush(self) -> None:
        """Write pending events to disk."""
        self._writer.flush()

    def close(self) -> None:
        """Flush and close the event file."""
        self._writer.close()


def read_tensorboard_scalars(logdir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value), ...]} from every event file under `logdir` (file order, then step)."""
    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    files = sorted(os.path.join(r, f) for r, _, fs in os.walk(logdir) for f in fs
                   if "tfevents" in f)
    for path in files:
        with open(path, "rb") as fh:
            buf = fh.read()
        pos = 0
        while pos + 12 <= len(buf):  # TFRecord: u64 length, u32 crc, data, u32 crc
            (n,) = struct.unpack("<Q", buf[pos:pos + 8])
            data = buf[pos + 12: pos + 12 + n]
            pos += 12 + n + 4
            if len(data) < n:
                break
            ev = event_pb2.Event.FromString(data)
            for v in ev.summary.value:
                if v.HasField("simple_value"):
                    out.setdefault(v.tag, []).append((int(ev.step), float(v.simple_value)))
    return out


# ----------------------------------------------------------------------------- wandb


def wandb_settings(wandb: bool | Mapping[str, Any] | None) -> dict[str, Any] | None:
    """wandb.init keywords asked for, or None (off).

    `wandb`: True (project "wpjax"), a dict of `wandb.init` keywords, False (off), or None:
    then the environment variable WPJAX_WANDB decides ("1": project "wpjax"; any other
    non-empty value but "0": that project name; unset: off).
    """
    if wandb is None:
        env = os.environ.get("WPJAX_WANDB", "").strip()
        if env in ("", "0"):
            return None
        return {"project": "wpjax" if env == "1" else env}
    if wandb is False:
        return None
    if wandb is True:
        return {"project": "wpjax"}
    if isinstance(wandb, Mapping):
        return {"project": "wpjax", **dict(wandb)}
    raise TypeError(f"wandb must be None, a bool or a dict of wandb.init keywords, got "
                    f"{type(wandb).__name__}")


class WandbLog:
    """Metric and curve rows to a wandb run (`id` = the run directory's run id, resumable)."""

    def __init__(self, settings: Mapping[str, Any], *, run_dir: str | os.PathLike, run_id: str,
                 config: Mapping[str, Any], seeds: Sequence[int]) -> None:
        try:
            import wandb  # type: ignore[import-not-found]
        except ImportError:
            raise UserError("wandb logging was asked for (wandb= or WPJAX_WANDB) but wandb is "
                            "not installed: pip install wandb, or turn it off") from None
        self.seeds = [int(s) for s in seeds]
        wdir = os.path.join(os.fspath(run_dir), WANDB_DIR)
        os.makedirs(wdir, exist_ok=True)
        kwargs = {"dir": wdir, "id": run_id, "resume": "allow", "config": dict(config),
                  **dict(settings)}
        self._run = wandb.init(**kwargs)

    def write(self, row: Mapping[str, Any], prefix: str) -> None:
        """Scalars of one row at its step."""
        self._run.log(_scalars(row, prefix, self.seeds), step=int(row["step"]))

    def close(self) -> None:
        """Finish the wandb run."""
        self._run.finish()


# ----------------------------------------------------------------------------- tqdm


class TrainProgress:
    """A tqdm bar over train steps whose rate/ETA exclude the compile and between-chunk work.

    Call `chunk_start()` right before each train chunk and `chunk_done(n, seconds, loss)`
    after it. Until the first chunk is done the bar reads "compiling"; then the first chunk's
    time (compile + its steps) is written once and a new bar starts from there. Before each
    later chunk the bar's clock is moved past whatever ran since the last update (evaluation,
    checkpoints), so its rate counts train chunks only.
    """

    def __init__(self, total: int, initial: int, desc: str, *, enabled: bool = True,
                 file: Any = None) -> None:
        self.total, self.desc, self.file = int(total), desc, file
        self.enabled = enabled
        self.first_chunk_seconds: float | None = None
        self._bar = self._make(initial, f"{desc} (compiling)", leave=False) if enabled else None
        self._compiling = True

    def _make(self, initial: int, desc: str, leave: bool = True):
        from tqdm.auto import tqdm

        disable = os.environ.get("WPJAX_NO_TQDM") == "1"
        return tqdm(total=self.total, initial=initial, desc=desc, dynamic_ncols=True,
                    leave=leave, mininterval=0.0, miniters=1, disable=disable,
                    file=self.file if self.file is not None else sys.stderr)

    def chunk_start(self) -> None:
        """Before a train chunk: leave out of the rate what ran since the last update."""
        if self._bar is not None and not self._compiling:
            self._bar.unpause()

    def chunk_done(self, n: int, seconds: float, loss: float | None = None) -> None:
        """After a train chunk of `n` steps that took `seconds`."""
        if self._bar is None:
            return
        if self._compiling:
            self._compiling = False
            self.first_chunk_seconds = float(seconds)
            step = self._bar.n + n
            self._bar.close()
            msg = (f"{self.desc}: first chunk (compile + {n} steps) took {seconds:.1f} s; "
                   "the rate below counts training only")
            from tqdm.auto import tqdm

            tqdm.write(msg, file=self.file if self.file is not None else sys.stderr)
            self._bar = self._make(step, self.desc)
            self._bar.refresh()
        else:
            self._bar.update(n)
        if loss is not None:
            self._bar.set_postfix(loss=f"{loss:.4g}")

    @property
    def bar(self):
        """The current tqdm bar (None when disabled)."""
        return self._bar

    def close(self) -> None:
        """Close the bar."""
        if self._bar is not None:
            self._bar.close()

