"""The table protocol: what every table run of an experiment shares, from training to bundle.

An experiment (Push-T, kitchen) describes one table as a `TableSpec`: its methods
(`MethodRun`: a policy and its train config; every method of a table trains for the same
number of steps), the seeds, the dataset, a learning-curve function, its evaluations
(`Evaluation`: each saved with a fingerprint) and how its per-rollout outcomes decide the
paper's claims. `run_table(spec, ...)` then runs it as resumable chunks:

    for each method, in order:
      1. its saved evaluations, when each one's fingerprint matches (the training's
         fingerprint + the evaluation's own settings): reused, nothing trains or evaluates;
      2. else `wpjax.train.fit` (resumed from the method's checkpoints), with the learning
         curve (`TableSpec.curve`: every `evaluate_every` steps the EMA params on a few hundred
         envs per seed, one compiled program per method) recorded as `curves.jsonl`;
      3. the evaluations that are missing, each saved at once as `<method>/<name>.npz` +
         `<method>/<name>.json` (fingerprint, settings, summary, seconds);
    then the decisions of `claims.claims_for(...)` and the bundle (`bundle.write_bundle`).

A chunk stops before the time budget (`max_seconds`) would be passed: inside training (fit
checkpoints and returns), before a method's first training chunk (its compile) or before an
evaluation when the `Budget` estimates do not fit in what is left. Every chunk leaves the
small files (evaluations with their fingerprints, curves so far, `chunks.jsonl`) in the run
directory, so losing the machine loses at most the method in progress, and copying the run
directory without its `*/ckpt` folders is enough to go on elsewhere (a finished method is
never trained again).

Run directory layout (`<run>`: `--out`, or `runs/<experiment>/<UTC time>-<preset>`):

    <run>/table_run.json        experiment, preset, seeds, steps, table ids, methods: the mark
                                of a table run (several tables of one experiment share a run
                                directory, and the methods they have in common, when they agree
                                on preset, seeds and steps)
    <run>/status.json           finished, or where the last chunk stopped
    <run>/chunks.jsonl          one row per chunk: its table, wall seconds, what it did
    <run>/<method>/             wpjax.train.fit's run directory (config.json, ckpt/, metrics.jsonl,
                                curves.jsonl, tb/) + the evaluations (<name>.npz, <name>.json)
    <run>/learning_curves.png   the curves, per metric, mean over seeds with a min..max band
    <run>/bundle/<table_id>/    the bundle, unless it goes to --bundle DIR (gpu/cpu: results/)
    <run>/evals/<tag>/          the `eval` command's tables (`evaluate_run`)

Reruns: `--resume` continues the run in `--out` (without `--out`: the newest run of this
preset that holds a started table, never an empty folder); without `--resume`, a directory
that holds a run is refused unless `--restart`, which first removes every output of the old
run. `evaluate_run` (the `eval` command) evaluates the checkpoints of a run again with other
settings (`wpjax.train.load`), writing under `<run>/evals/`, never over the run's own files.

The time budget of a table preset is a `Budget` (per-method estimates from measured figures);
after a method's first logged training chunks the run prints the projected total and warns
when it exceeds the budget.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import bundle as B
from experiments import claims as C
from experiments import plots, rundir
from wpjax import data as wdata
from wpjax.algos.base import Policy
from wpjax.checkpoint import CheckpointStore
from wpjax.errors import FingerprintMismatch, UserError
from wpjax.fingerprint import training_fingerprint
from wpjax.runs import CKPT_DIR, RUN_CONFIG
from wpjax.train import TrainConfig, fit, load

EvaluateFn = Callable[[int, Any], Mapping[str, Any]]
"""A learning-curve point: `(step, eval_params) -> {metric: (n_seeds,)}` (wpjax.train.fit)."""

RUN_FILE = "table_run.json"
CHUNKS_FILE = "chunks.jsonl"
STATUS_FILE = "status.json"
CURVES_PNG = "learning_curves.png"
BUNDLE_DIR = "bundle"
EVALS_DIR = "evals"
TABLE_PRESETS = ("gpu", "cpu")
"""Presets whose bundle goes to the repository's results/ by default."""
REPO_RESULTS = rundir.REPO / "results"
FRESH_CHUNK_SECONDS = 60.0
"""What a new chunk spends before its first step (process start, imports, restore): a part
is put off to the next chunk only when it fits in one after this."""
_FORMAT = 1


class ProtocolError(UserError):
    """A table run that cannot go on as asked; the message names the flag or file and the fix."""


# ----------------------------------------------------------------------------- specs


@dataclasses.dataclass(frozen=True)
class MethodRun:
    """One method of a table: `key` (run sub-directory, claims' method id), display `name`,
    the `policy` it trains and its `train` config."""

    key: str
    name: str
    policy: Policy
    train: TrainConfig


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One evaluation of a trained method, saved as `<method>/<name>.npz` and `<name>.json`.

    settings(method) -> JSON-able dict of everything that determines it besides the trained
      params (env settings, eval seed, number of envs, sampler and sampling options): with the
      training's fingerprint it makes the evaluation's fingerprint.
    run(method, params) -> {array name: array with a leading seed axis}; params are the
      policy's eval params (EMA where kept) with a leading seed axis.
    unavailable() -> None when it can run here, else the reason it is skipped (printed and
      recorded in the table), e.g. a missing optional package.
    prepare(method, params_like): called before the method trains (params_like: the eval
      params' shapes, `abstract_params`), e.g. to compile its program in the background
      (`Precompiled`) while training runs; optional.
    """

    name: str
    settings: Callable[[MethodRun], Mapping[str, Any]]
    run: Callable[[MethodRun, Any], Mapping[str, Any]]
    what: str = ""
    unavailable: Callable[[], str | None] = lambda: None
    prepare: Callable[[MethodRun, Any], None] | None = None


@dataclasses.dataclass(frozen=True)
class MethodBudget:
    """Estimated seconds of one method of a table preset on the preset's device (measured
    figures or their stated extrapolation, cited in the preset's docstring)."""

    step_seconds: float  # one optimiser step of all vmapped seeds
    compile_seconds: float  # the train program's compile (and the eager init)
    curve_compile_seconds: float  # the learning-curve program's compile and first run
    curve_point_seconds: float  # one further curve point
    eval_seconds: Mapping[str, float] = dataclasses.field(default_factory=dict)
    # per Evaluation.name, compile included

    def seconds(self, steps: int, n_curve_points: int) -> float:
        """This method's whole estimate: compile, steps, curves, evaluations."""
        curves = 0.0 if n_curve_points == 0 else (
            self.curve_compile_seconds + (n_curve_points - 1) * self.curve_point_seconds)
        return (self.compile_seconds + steps * self.step_seconds + curves
                + sum(self.eval_seconds.values()))

    def curve_seconds(self, n_curve_points: int) -> float:
        return 0.0 if n_curve_points == 0 else (
            self.curve_compile_seconds + (n_curve_points - 1) * self.curve_point_seconds)


@dataclasses.dataclass(frozen=True)
class Budget:
    """A table preset's time budget and the estimates it was chosen from.

    limit_seconds: what the table must end within (e.g. 25 min on one H100); setup_seconds:
    data collection and imports; chunk_seconds / chunk_overhead_seconds: the chunk length the
    run is meant to be cut into and each chunk's start-up (process, imports, checkpoint
    restore); methods: {method key: MethodBudget}.
    """

    device: str
    limit_seconds: float
    setup_seconds: float
    chunk_seconds: float
    chunk_overhead_seconds: float
    methods: Mapping[str, MethodBudget]

    def total_seconds(self, steps: int, n_curve_points: int,
                      methods: Sequence[str] | None = None) -> float:
        """Estimated wall seconds of the whole table (chunk start-ups included)."""
        keys = list(self.methods) if methods is None else list(methods)
        work = self.setup_seconds + sum(self.methods[m].seconds(steps, n_curve_points)
                                        for m in keys)
        n_chunks = max(1, math.ceil(work / max(self.chunk_seconds - self.chunk_overhead_seconds,
                                               1.0)))
        return work + n_chunks * self.chunk_overhead_seconds

    def curve_share(self, steps: int, n_curve_points: int,
                    methods: Sequence[str] | None = None) -> float:
        """The learning curves' share of the estimated total."""
        keys = list(self.methods) if methods is None else list(methods)
        return sum(self.methods[m].curve_seconds(n_curve_points) for m in keys) / (
            self.total_seconds(steps, n_curve_points, keys))

    def arithmetic(self, steps: int, n_curve_points: int,
                   methods: Sequence[str] | None = None) -> str:
        """The budget's sum in words, e.g. for --help and the run's first lines."""
        keys = list(self.methods) if methods is None else list(methods)
        parts = [f"setup {self.setup_seconds:.0f} s"]
        for m in keys:
            b = self.methods[m]
            evals = " + ".join(f"{k} {v:.0f} s" for k, v in b.eval_seconds.items())
            parts.append(
                f"{m}: compile {b.compile_seconds:.0f} s + {steps} steps x "
                f"{1000 * b.step_seconds:.1f} ms + curves {b.curve_seconds(n_curve_points):.0f} s"
                + (f" + {evals}" if evals else ""))
        total = self.total_seconds(steps, n_curve_points, keys)
        return (f"{'; '.join(parts)}; with chunk start-ups: {total / 60:.1f} min of the "
                f"{self.limit_seconds / 60:.0f} min budget ({self.device})")


@dataclasses.dataclass(frozen=True)
class TableSpec:
    """One table of an experiment, as `run_table` runs it (see the module docstring).

    experiment: 'pusht' | 'kitchen' (claims, run folders); table_id: the bundle's folder
    name, e.g. 'pusht-gpu'; title; preset: the preset's name; budget_label: how the budget
    reads in every output, e.g. "gpu preset: 10000 steps, 3 seeds, 1000 + 50 rollouts per
    seed"; methods: in training order, all with the same `train.steps`; seeds; dataset;
    curve(method) -> the method's learning-curve function (built once per method, only when
    it trains), evaluated every `evaluate_every` steps and at the last; evaluations: the
    first one is the table's (its arrays feed `outcomes`); outcomes(arrays) -> {metric:
    (n_seeds, n_rollouts)} for `bundle.write_bundle`; per_seed(arrays by evaluation name) ->
    extra per-seed columns {name: (n_seeds,)}; shared_starts: every method and seed saw the
    same starts (Push-T, kitchen) or not; metrics: the bundle table's columns; notes: lines
    under the bundle table; gif(run_dir) -> a rollout GIF the run wrote, or None; report:
    the experiment's own run-directory tables and plots, `report(TableResult)`.
    """

    experiment: str
    table_id: str
    title: str
    preset: str
    budget_label: str
    methods: tuple[MethodRun, ...]
    seeds: tuple[int, ...]
    dataset: wdata.EpisodeDataset | None
    evaluations: tuple[Evaluation, ...]
    outcomes: Callable[[Mapping[str, np.ndarray]], Mapping[str, np.ndarray]]
    curve: Callable[[MethodRun, Any], EvaluateFn] | None = None
    evaluate_every: int | None = None
    per_seed: Callable[[Mapping[str, Mapping[str, np.ndarray]]], Mapping[str, Any]] | None = None
    shared_starts: bool = True
    metrics: tuple[str, ...] | None = None
    notes: tuple[str, ...] = ()
    gif: Callable[[Path], Path | None] | None = None
    report: Callable[[TableResult], None] | None = None
    budget: Budget | None = None
    bootstrap_seed: int = 0

    def __post_init__(self) -> None:
        if not self.methods:
            raise ValueError("TableSpec.methods must name at least one method")
        keys = [m.key for m in self.methods]
        if len(set(keys)) != len(keys):
            raise ValueError(f"TableSpec.methods: method keys must be distinct, got {keys}")
        steps = {m.key: m.train.steps for m in self.methods}
        if len(set(steps.values())) != 1:
            raise ValueError(f"every method of a table trains for the same number of steps, "
                             f"got {steps}")
        if not self.evaluations:
            raise ValueError("TableSpec.evaluations must hold the table's evaluation")
        names = [e.name for e in self.evaluations]
        if len(set(names)) != len(names) or any(not n.isidentifier() for n in names):
            raise ValueError(f"evaluation names must be distinct identifiers, got {names}")
        if (self.curve is None) != (self.evaluate_every is None):
            raise ValueError("TableSpec.curve and evaluate_every go together")
        if self.evaluate_every is not None and self.evaluate_every < 1:
            raise ValueError(f"evaluate_every must be >= 1, got {self.evaluate_every}")
        if not self.seeds:
            raise ValueError("TableSpec.seeds must not be empty")

    @property
    def steps(self) -> int:
        return self.methods[0].train.steps

    @property
    def n_curve_points(self) -> int:
        """Curve points per method: every `evaluate_every` steps and the last step."""
        if self.evaluate_every is None:
            return 0
        return self.steps // self.evaluate_every + (self.steps % self.evaluate_every != 0)


@dataclasses.dataclass
class TableResult:
    """What `run_table` (or `evaluate_run`) ended with.

    finished: every method evaluated (and the bundle written); run_dir; evaluations:
    {method key: {evaluation name: {array name: array}}} of the finished methods; skipped:
    {evaluation name: reason} of the evaluations that could not run here; curves: {method
    key: [curve rows]}; bundle: the bundle's folder (None until finished); out_dir: where the
    tables went (run_dir, or the eval command's folder).
    """

    spec: TableSpec
    run_dir: Path
    finished: bool
    evaluations: dict[str, dict[str, dict[str, np.ndarray]]]
    skipped: dict[str, str]
    curves: dict[str, list[dict]]
    bundle: Path | None = None
    out_dir: Path | None = None
    stopped: str | None = None


# ----------------------------------------------------------------------------- fingerprints


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(rundir._jsonable(value), allow_nan=False))


def training_digest(policy: Policy, train: TrainConfig, dataset: wdata.EpisodeDataset,
                    seeds: Sequence[int]) -> str:
    """The SHA-256 of what determines a trained method: `wpjax.fingerprint`'s training
    fingerprint (policy and train configs, the dataset's arrays, the seeds), the same digest
    `fit` records in the method's config.json."""
    return training_fingerprint(policy, train, dataset, [int(s) for s in seeds]).digest


def evaluation_fingerprint(training: str, name: str, settings: Mapping[str, Any]
                           ) -> dict[str, Any]:
    """{'parts': {...}, 'digest': sha256}: an evaluation is determined by the training's
    digest, the evaluation's name and its settings (plain JSON)."""
    parts = {"format": _FORMAT, "training": training, "evaluation": name,
             "settings": _jsonable(dict(settings))}
    return {"parts": parts, "digest": hashlib.sha256(_canonical(parts).encode()).hexdigest()}


def _leaves(value: Any, path: str = "") -> dict[str, Any]:
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for k in sorted(value):
            out.update(_leaves(value[k], f"{path}.{k}" if path else str(k)))
        return out
    return {path: value}


def differences(saved: Mapping[str, Any], asked: Mapping[str, Any]) -> list[str]:
    """'path: saved -> asked' for each leaf where two JSON trees differ."""
    a, b = _leaves(dict(saved)), _leaves(dict(asked))
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<absent>") != b.get(k, "<absent>"):
            sa, sb = (json.dumps(v) if not isinstance(v, str) else v
                      for v in (a.get(k, "<absent>"), b.get(k, "<absent>")))
            out.append(f"{k}: {sa[:40]} before, {sb[:40]} now")
    return out


# ----------------------------------------------------------------------------- evaluations on disk


def save_evaluation(method_dir: Path, name: str, arrays: Mapping[str, Any],
                    fingerprint: Mapping[str, Any], *, seconds: float,
                    summary: Mapping[str, Any] | None = None) -> Path:
    """Write `<method_dir>/<name>.npz` (the arrays) and `<name>.json` (fingerprint, summary,
    seconds), each atomically, the JSON last: a JSON file always describes its arrays."""
    method_dir.mkdir(parents=True, exist_ok=True)
    npz = method_dir / f"{name}.npz"
    tmp = method_dir / f".{name}.npz.partial"
    with open(tmp, "wb") as fh:
        np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})
    with open(tmp, "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    os.replace(tmp, npz)
    doc = {"format": _FORMAT, "fingerprint": dict(fingerprint), "npz_sha256": digest,
           "seconds": round(float(seconds), 2), "summary": _jsonable(summary or {}),
           "written": rundir.run_info()}
    tmpj = method_dir / f".{name}.json.partial"
    tmpj.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmpj, method_dir / f"{name}.json")
    return npz


def load_evaluation(method_dir: Path, name: str, fingerprint: Mapping[str, Any]
                    ) -> tuple[dict[str, np.ndarray] | None, str]:
    """(arrays, '') when `<name>.json` holds this fingerprint and `<name>.npz` is intact; else
    (None, why not: 'none saved', the settings that differ, or a damaged file)."""
    js, npz = method_dir / f"{name}.json", method_dir / f"{name}.npz"
    if not js.exists():
        return None, "none saved"
    try:
        doc = json.loads(js.read_text())
        saved = doc["fingerprint"]
    except (json.JSONDecodeError, KeyError, TypeError):
        return None, f"{js} is unreadable"
    if saved.get("digest") != fingerprint["digest"]:
        diff = differences(saved.get("parts", {}), fingerprint["parts"])
        return None, "other settings (" + "; ".join(diff[:3]) + (
            f"; and {len(diff) - 3} more" if len(diff) > 3 else "") + ")"
    if not npz.exists():
        return None, f"{npz} is missing"
    data = npz.read_bytes()
    if hashlib.sha256(data).hexdigest() != doc.get("npz_sha256"):
        return None, f"{npz} does not match its checksum"
    with np.load(npz) as z:
        return {k: z[k] for k in z.files}, ""


# ----------------------------------------------------------------------------- run directories


def _holds_table(d: Path) -> bool:
    return (d / RUN_FILE).is_file()


def open_run_dir(experiment: str, preset: str, *, out: str | os.PathLike | None,
                 resume: bool, restart: bool, root: str | os.PathLike | None = None) -> Path:
    """The run directory of a table run (created when new).

    `out` given: used as is; it must be empty, hold a table run (continued with `resume`,
    replaced with `restart`: every output of the old run is removed first), and nothing
    else. Without `out`: `resume` takes the newest `<root>/<experiment>/*-<preset>` directory
    that holds a started table run (ProtocolError when there is none), else a new one.
    """
    if resume and restart:
        raise ProtocolError("--resume and --restart exclude each other: --resume continues "
                            "the run, --restart replaces it")
    base = Path(root if root is not None else rundir.RUNS) / experiment
    if out is None:
        if restart:
            raise ProtocolError("--restart needs --out DIR (the run to replace)")
        if resume:
            prev = sorted((p for p in base.glob(f"*-{preset}") if p.is_dir()
                           and _holds_table(p)), key=lambda p: p.name) if base.is_dir() else []
            if not prev:
                raise ProtocolError(f"--resume: no started {preset} run under {base}; "
                                    "pass --out DIR of the run to continue")
            print(f"--resume: continuing the newest {preset} run, {prev[-1]}", flush=True)
            return prev[-1]
        return rundir.make_run_dir(experiment, preset, root=root)
    d = Path(out)
    if d.exists() and not d.is_dir():
        raise ProtocolError(f"--out {d} is a file; choose a directory")
    entries = [p for p in d.iterdir()] if d.is_dir() else []
    if entries and not _holds_table(d):
        raise ProtocolError(f"--out {d} holds files but no table run ({RUN_FILE}); choose a new "
                            "or empty --out")
    if entries and not (resume or restart):
        raise ProtocolError(f"--out {d} holds a run: --resume continues it, --restart "
                            "replaces it (removing its outputs), or choose a new --out")
    if entries and restart:
        for p in entries:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        print(f"--restart: removed the old run's {len(entries)} outputs in {d}", flush=True)
    d.mkdir(parents=True, exist_ok=True)
    return d


def _check_run_file(run_dir: Path, spec: TableSpec) -> None:
    """Write table_run.json, or check that the run directory holds runs of the same
    experiment, preset, seeds and steps (then `spec`'s table and methods are added to it)."""
    doc = {"format": _FORMAT, "experiment": spec.experiment, "preset": spec.preset,
           "table_id": spec.table_id, "methods": [m.key for m in spec.methods],
           "seeds": list(spec.seeds), "steps": spec.steps, "table_ids": [spec.table_id]}
    path = run_dir / RUN_FILE
    if path.exists():
        old = json.loads(path.read_text())
        same = {k: old.get(k) for k in ("experiment", "preset", "seeds", "steps")}
        want = {k: doc[k] for k in same}
        if same != want:
            diff = differences(same, want)
            raise ProtocolError(f"{run_dir} holds another table run ({'; '.join(diff)}): "
                                "choose a new --out, or --restart to replace it")
        # several tables of one experiment may share a run directory (and the methods they
        # have in common: the kitchen's Tables 1/2 and 5/6 share Wavelet-BeT's run) when
        # they agree on preset, seeds and steps
        doc["methods"] = list(dict.fromkeys(old.get("methods", []) + doc["methods"]))
        doc["table_ids"] = list(dict.fromkeys(old.get("table_ids", [old.get("table_id")])
                                              + doc["table_ids"]))
        doc["created"] = old.get("created")
    else:
        doc["created"] = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S")
    rundir.save_json(path, doc)


# ----------------------------------------------------------------------------- time


class _Chunk:
    """This chunk's clock and its row of chunks.jsonl."""

    def __init__(self, run_dir: Path, max_seconds: float | None,
                 table_id: str | None = None) -> None:
        self.t0 = time.monotonic()
        self.wall0 = time.time()
        self.max_seconds = max_seconds
        self.table_id = table_id
        self.path = run_dir / CHUNKS_FILE
        self.previous = [r for r in rundir.read_jsonl(self.path)  # this table's chunks
                         if r.get("table_id", table_id) == table_id]
        self.events: list[dict] = []

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def left(self) -> float | None:
        return None if self.max_seconds is None else self.max_seconds - self.elapsed()

    def table_seconds(self) -> float:
        """Wall seconds of all chunks of this table so far (this one included)."""
        return sum(float(r.get("seconds", 0.0)) for r in self.previous) + self.elapsed()

    def event(self, **fields: Any) -> None:
        self.events.append({k: (round(v, 2) if isinstance(v, float) else v)
                            for k, v in fields.items()})

    def close(self, stopped: str | None) -> None:
        row = {"chunk": len(self.previous) + 1, "table_id": self.table_id,
               "started": _dt.datetime.fromtimestamp(self.wall0, _dt.UTC).strftime(
                   "%Y-%m-%d %H:%M:%S"),
               "seconds": round(self.elapsed(), 1), "max_seconds": self.max_seconds,
               "stopped": stopped, "events": self.events, "devices": rundir.device_summary()}
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")


class _Projection:
    """Prints the projected table time once a method's training rate is known.

    It watches the method's metrics.jsonl (written by fit after every logged chunk): from the
    second row of this call on, the measured seconds per step replace the budget's estimate.
    """

    def __init__(self, spec: TableSpec, chunk: _Chunk, method: MethodRun, done: Sequence[str],
                 step0: int) -> None:
        self.spec, self.chunk, self.method, self.done, self.step0 = (spec, chunk, method,
                                                                     list(done), step0)
        self.path: Path | None = None
        self.fit_wall0 = time.time()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.printed = False

    def start(self, metrics_path: Path) -> None:
        self.path = metrics_path
        self.fit_wall0 = time.time()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _watch(self) -> None:
        while not self._stop.wait(1.0) and not self.printed:
            rows = [r for r in rundir.read_jsonl(self.path)
                    if float(r.get("time", 0.0)) >= self.fit_wall0 and "step" in r]
            if len(rows) >= 2:
                (s1, t1), (s2, t2) = ((int(r["step"]), float(r["time"])) for r in rows[-2:])
                if s2 > s1:
                    print(self.message((t2 - t1) / (s2 - s1), s2), flush=True)
                    self.printed = True

    def message(self, step_seconds: float, step: int) -> str:
        """The projection line for a measured `step_seconds` at `step` of this method."""
        spec, b = self.spec, self.spec.budget
        m = self.method.key
        left = (spec.steps - step) * step_seconds
        if b is not None and m in b.methods:
            mb = b.methods[m]
            n_left = 0 if spec.evaluate_every is None else sum(
                1 for s in range(step + 1, spec.steps + 1)
                if s % spec.evaluate_every == 0 or s == spec.steps)
            left += n_left * mb.curve_point_seconds + sum(mb.eval_seconds.values())
            rest = [k.key for k in spec.methods if k.key not in self.done and k.key != m]
            left += sum(b.methods[k].seconds(spec.steps, spec.n_curve_points) for k in rest
                        if k in b.methods)
        total = self.chunk.table_seconds() + left
        line = (f"[{m}] {1000 * step_seconds:.1f} ms per step of {len(spec.seeds)} seeds; "
                f"projected table time {total / 60:.1f} min")
        if b is None:
            return line
        line += f" (budget {b.limit_seconds / 60:.0f} min, {b.device})"
        if total > b.limit_seconds:
            line = ("WARNING: " + line + f": over the budget of {spec.budget_label}; a "
                    "shorter run needs fewer steps (--steps) for every method")
        return line


# ----------------------------------------------------------------------------- compiling early


def abstract_params(policy: Policy, dataset: wdata.EpisodeDataset, n_seeds: int) -> Any:
    """Shapes of a policy's eval params with a leading seed axis (jax.ShapeDtypeStruct leaves):
    what `fit` hands to `evaluate_fn` and `load` returns, without initialising anything."""
    one = jax.eval_shape(lambda k: policy.init(k, dataset), jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype), one)


def lower_and_compile(fn: Callable[..., Any], *args: Any) -> bool:
    """Compile the jitted `fn` for `args` (arrays or ShapeDtypeStructs), so that its first
    call with arguments of these shapes finds the program compiled (JAX's caches); False
    when `fn` has no ahead-of-time `lower` (it then compiles at its first call)."""
    lower = getattr(fn, "lower", None)
    if lower is None:
        return False
    lower(*args).compile()
    return True


def enable_compilation_cache(directory: str | os.PathLike) -> Path | None:
    """Keep compiled programs in JAX's persistent compilation cache at `directory` (unless
    JAX_COMPILATION_CACHE_DIR already names one), so that the chunks of a table after the
    first load the train, curve and evaluation programs instead of compiling them again;
    returns the cache directory in use (None when JAX has no such option)."""
    env = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    path = Path(env) if env else Path(directory)
    try:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    except AttributeError:
        return None
    return path


class Precompiled:
    """`build()` (e.g. `lower_and_compile` calls) running in a daemon thread: XLA compiles while
    the main thread trains (on a GPU the host is otherwise idle). `wait()` joins it and
    re-raises what it raised."""

    def __init__(self, build: Callable[[], None]) -> None:
        self._error: BaseException | None = None

        def target() -> None:
            try:
                build()
            except BaseException as e:  # noqa: BLE001 - re-raised by wait()
                self._error = e

        self._thread = threading.Thread(target=target, daemon=True)

    @classmethod
    def start(cls, build: Callable[[], None]) -> Precompiled:
        out = cls(build)
        out._thread.start()
        return out

    def wait(self) -> None:
        self._thread.join()
        if self._error is not None:
            raise self._error


# ----------------------------------------------------------------------------- training


def _train(spec: TableSpec, method: MethodRun, mdir: Path, *, max_seconds: float | None,
           progress: bool, stop_at: int | None = None) -> tuple[Any, list[dict]]:
    """fit the method (resuming its checkpoints) -> (FitResult, curve rows)."""
    curve_fn: EvaluateFn | None = None
    like = None
    needs = not _finished(mdir, method)
    if needs and (spec.curve is not None or any(e.prepare for e in spec.evaluations)):
        like = abstract_params(method.policy, spec.dataset, len(spec.seeds))
    if needs and spec.curve is not None:
        curve_fn = spec.curve(method, like)
    if needs:
        for e in spec.evaluations:
            if e.prepare is not None:
                e.prepare(method, like)

    def curve(step: int, params: Any) -> Mapping[str, Any]:
        nonlocal curve_fn
        if curve_fn is None:
            curve_fn = spec.curve(method, abstract_params(method.policy, spec.dataset,
                                                          len(spec.seeds)))
        return curve_fn(step, params)

    kw: dict[str, Any] = {}
    if spec.curve is not None:
        kw = {"evaluate_every": spec.evaluate_every, "evaluate_fn": curve}
    fr = fit(method.policy, method.train, spec.dataset, seeds=list(spec.seeds), run_dir=mdir,
             resume=True, progress=progress, max_seconds=max_seconds, stop_at=stop_at, **kw)
    return fr, list(fr.curves)


def _finished(mdir: Path, method: MethodRun) -> bool:
    """Whether the method's run directory holds a committed checkpoint of its last step (no
    training and no curve point left to run)."""
    steps = CheckpointStore(mdir / CKPT_DIR).steps()
    return bool(steps) and steps[-1] >= method.train.steps


def _summary(arrays: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Per-seed means of the (n_seeds,) arrays of an evaluation (for its JSON and the log)."""
    out = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.ndim == 1 and np.issubdtype(a.dtype, np.number):
            out[k] = a.astype(np.float64).tolist()
    return out


def _estimate(spec: TableSpec, method: str, what: str) -> float | None:
    """The budget's seconds for `what` of `method`: 'compile' (the train program's compile and
    a first chunk of steps) or an evaluation's name; None without an estimate."""
    b = spec.budget
    if b is None or method not in b.methods:
        return None
    mb = b.methods[method]
    if what == "compile":
        return mb.compile_seconds + mb.step_seconds * spec.methods[0].train.log_every
    return mb.eval_seconds.get(what)


def _stop_before(spec: TableSpec, chunk: _Chunk, method: str, what: str) -> bool:
    """True when the estimate of `what` does not fit in the chunk's time left but would fit
    in a fresh chunk (a part longer than a chunk runs where it starts); always False without
    max_seconds or an estimate."""
    left, need = chunk.left(), _estimate(spec, method, what)
    if left is None or need is None or chunk.max_seconds is None:
        return False
    return need > left and need + FRESH_CHUNK_SECONDS <= chunk.max_seconds


def run_table(
    spec: TableSpec,
    run_dir: Path,
    *,
    max_seconds: float | None = None,
    bundle_dir: Path | None = None,
    command: str | None = None,
    progress: bool = True,
    stop_at: int | None = None,
) -> TableResult:
    """Run (or continue) `spec` in `run_dir` (from `open_run_dir`); see the module docstring.

    max_seconds: this chunk's wall-clock budget; bundle_dir: where the bundle goes (default
    `<run_dir>/bundle`); command: the command line recorded in the bundle (default sys.argv);
    stop_at: end the chunk once a method's training reaches this step (as a time-budget
    stop there would). Returns a TableResult; `finished` False when the chunk stopped
    (continue with the same call on the same run_dir).
    """
    run_dir = Path(run_dir)
    if spec.dataset is None:
        raise ValueError("run_table needs TableSpec.dataset (the demos the methods train on)")
    _check_run_file(run_dir, spec)
    chunk = _Chunk(run_dir, max_seconds, spec.table_id)
    if spec.budget is not None:
        keys = [m.key for m in spec.methods if m.key in spec.budget.methods]
        print(f"budget: {spec.budget.arithmetic(spec.steps, spec.n_curve_points, keys)}",
              flush=True)
    skipped = {e.name: why for e in spec.evaluations if (why := e.unavailable()) is not None}
    for name, why in skipped.items():
        print(f"evaluation {name!r} skipped: {why}", flush=True)
    result = TableResult(spec=spec, run_dir=run_dir, finished=False, evaluations={},
                         skipped=skipped, curves={}, out_dir=run_dir)
    stopped = None
    done: list[str] = []
    try:
        for method in spec.methods:
            stopped = _run_method(spec, method, run_dir, chunk, result, done, progress, stop_at)
            if stopped is not None:
                break
            done.append(method.key)
        if stopped is None:
            result.finished = True
            finish_table(result, bundle_dir=bundle_dir, command=command)
    finally:
        chunk.close(stopped)
    if stopped is not None:
        rundir.save_status(run_dir, finished=False, stopped=stopped,
                           table_seconds=round(chunk.table_seconds(), 1))
        print(f"stopped ({stopped}); continue with --resume --out {run_dir}", flush=True)
        result.stopped = stopped
        return result
    rundir.save_status(run_dir, finished=True, table_seconds=round(chunk.table_seconds(), 1),
                       bundle=str(result.bundle))
    return result


def _run_method(spec: TableSpec, method: MethodRun, run_dir: Path, chunk: _Chunk,
                result: TableResult, done: Sequence[str], progress: bool,
                stop_at: int | None = None) -> str | None:
    """One method: reuse, or train and evaluate; returns why the chunk stopped, or None."""
    mdir = run_dir / method.key
    training = training_digest(method.policy, method.train, spec.dataset, spec.seeds)
    evals = [e for e in spec.evaluations if e.name not in result.skipped]
    fps = {e.name: evaluation_fingerprint(training, e.name, e.settings(method)) for e in evals}
    saved: dict[str, dict[str, np.ndarray]] = {}
    for e in evals:
        arrays, why = load_evaluation(mdir, e.name, fps[e.name])
        if arrays is not None:
            saved[e.name] = arrays
        elif why != "none saved":
            print(f"{method.name}: saved {e.name} evaluation not reused: {why}", flush=True)
    if len(saved) == len(evals):
        print(f"{method.name}: evaluated before, reusing {mdir}/{{{','.join(saved)}}}.npz",
              flush=True)
        result.evaluations[method.key] = saved
        result.curves[method.key] = rundir.read_jsonl(mdir / "curves.jsonl")
        return None
    if not _finished(mdir, method) and _stop_before(spec, chunk, method.key, "compile"):
        return f"before training {method.key}: its compile would not fit in the time left"
    proj = _Projection(spec, chunk, method, done, 0)
    if spec.budget is not None:
        proj.start(mdir / "metrics.jsonl")
    t0 = time.perf_counter()
    try:
        fr, rows = _train(spec, method, mdir, max_seconds=chunk.left(), progress=progress,
                          stop_at=stop_at)
    except Exception as e:
        _raise_user(e, mdir)
        raise
    finally:
        proj.stop()
    chunk.event(method=method.key, what="train", step=fr.step, seconds=time.perf_counter() - t0)
    result.curves[method.key] = rows
    if not fr.finished:
        why = "time budget" if stop_at is None or fr.step < stop_at else f"stop at {stop_at}"
        return f"{method.key} at step {fr.step} of {method.train.steps} ({why})"
    params = fr.trainer.eval_params(fr.states)
    for e in evals:
        if e.name in saved:
            continue
        if _stop_before(spec, chunk, method.key, e.name):
            return (f"before the {e.name} evaluation of {method.key}: it would not fit in the "
                    "time left")
        print(f"{method.name}: {e.what or e.name} ...", flush=True)
        t_e = time.perf_counter()
        arrays = {k: np.asarray(v) for k, v in jax.device_get(dict(e.run(method, params))).items()}
        seconds = time.perf_counter() - t_e
        save_evaluation(mdir, e.name, arrays, fps[e.name], seconds=seconds,
                        summary=_summary(arrays))
        chunk.event(method=method.key, what=e.name, seconds=seconds)
        saved[e.name] = arrays
        means = "  ".join(f"{k} {np.mean(v):.3f}" for k, v in _summary(arrays).items())
        print(f"  {means}  [{seconds:.0f} s]", flush=True)
    result.evaluations[method.key] = saved
    return None


def _raise_user(e: Exception, mdir: Path) -> None:
    """Re-raise a run-directory mismatch of fit as a one-line ProtocolError naming the flags."""
    if isinstance(e, FingerprintMismatch):
        diff = "; ".join(str(d) for d in e.differences[:3])
        raise ProtocolError(f"{mdir} holds a training run of other settings ({diff}): choose a "
                            "new --out, or --restart to replace the run") from None


# ----------------------------------------------------------------------------- tables, bundle


def curve_series(curves: Mapping[str, Sequence[Mapping[str, Any]]]
                 ) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """fit's curve rows per method -> {metric: {method: {'steps': (K,), 'values': (n_seeds, K)}}}
    (the bundle's and `plots.plot_learning_curves`' layout); metrics of (n_seeds,) values only."""
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for m, rows in curves.items():
        rows = sorted((r for r in rows if "step" in r), key=lambda r: int(r["step"]))
        if not rows:
            continue
        for k in rows[0]:
            if k in ("step", "time", "eval_seconds"):
                continue
            vals = [np.asarray(r.get(k), np.float64) for r in rows]
            if any(v.ndim != 1 for v in vals):
                continue
            out.setdefault(k, {})[m] = {"steps": np.asarray([int(r["step"]) for r in rows]),
                                        "values": np.stack(vals, axis=1)}
    return out


def _bundle_target(spec: TableSpec, run_dir: Path, bundle_dir: Path | None) -> Path:
    return Path(bundle_dir) if bundle_dir is not None else run_dir / BUNDLE_DIR


def finish_table(result: TableResult, *, bundle_dir: Path | None = None,
                 command: str | None = None, out_dir: Path | None = None) -> Path:
    """The experiment's report, the learning-curve PNG and the bundle of a finished table."""
    spec = result.spec
    out = Path(out_dir) if out_dir is not None else result.run_dir
    result.out_dir = out
    series = curve_series(result.curves)
    if series:
        plots.plot_learning_curves(series, out / CURVES_PNG, title=spec.title,
                                   names={m.key: m.name for m in spec.methods})
    if spec.report is not None:
        spec.report(result)
    table = spec.evaluations[0].name
    outcomes = {k: dict(spec.outcomes(ev[table])) for k, ev in result.evaluations.items()}
    per_seed = None
    if spec.per_seed is not None:
        per_seed = {k: dict(spec.per_seed(ev)) for k, ev in result.evaluations.items()}
        per_seed = {k: v for k, v in per_seed.items() if v}
    methods = [m.key for m in spec.methods if m.key in result.evaluations]
    claims = [c for c in C.claims_for(spec.experiment, methods)
              if all(c.metric in outcomes[m] for m in (c.method_a, c.method_b))]
    left_out = [c.claim_id for c in C.claims_for(spec.experiment, methods) if c not in claims]
    notes = list(spec.notes) + [f"{name}: not evaluated ({why})"
                                for name, why in result.skipped.items()]
    if left_out:
        notes.append(f"not decided, their metrics were not measured: {', '.join(left_out)}")
    gif = spec.gif(out) if spec.gif is not None else None
    info = rundir.run_info()
    result.bundle = B.write_bundle(
        _bundle_target(spec, out, bundle_dir), table_id=spec.table_id, title=spec.title,
        experiment=spec.experiment, claims=claims,
        outcomes=outcomes, method_names={m.key: m.name for m in spec.methods},
        key=jax.random.PRNGKey(spec.bootstrap_seed), shared_starts=spec.shared_starts,
        command=command or _command_line(), commit=info["commit"], device=info["devices"],
        date=info["utc"][:10], preset=spec.preset, budget=spec.budget_label,
        metrics=list(spec.metrics) if spec.metrics is not None else None,
        per_seed=per_seed or None, curves=series or None, gif=gif, notes=notes)
    print(f"bundle: {result.bundle}", flush=True)
    print((result.bundle / B.TABLE_FILE).read_text(), flush=True)
    return result.bundle


def _command_line() -> str:
    prog = Path(sys.argv[0]).name if sys.argv else ""
    if prog in ("__main__.py", "") or prog.endswith(".py"):
        mod = sys.modules.get("__main__")
        spec = getattr(mod, "__spec__", None)
        prog = f"python -m {spec.name}" if spec is not None else f"python {sys.argv[0]}"
    return " ".join([prog, *sys.argv[1:]])


def check_bundle_dir(bundle: Path | None, preset: str) -> Path | None:
    """--bundle for `preset`: the default (the repository's results/ for the table presets
    gpu and cpu, else the run directory's bundle/), refused into results/ for other presets."""
    if bundle is None:
        return REPO_RESULTS if preset in TABLE_PRESETS else None
    if preset not in TABLE_PRESETS and Path(bundle).resolve() == REPO_RESULTS.resolve():
        raise ProtocolError(f"--bundle {bundle}: only the table presets "
                            f"({', '.join(TABLE_PRESETS)}) write into the repository's "
                            f"results/; the {preset} preset writes its bundle into the run "
                            "directory (or another --bundle)")
    return Path(bundle)


# ----------------------------------------------------------------------------- the eval command


def method_dirs(run_dir: Path) -> list[str]:
    """Method keys of a table run directory, in training order (from table_run.json)."""
    path = Path(run_dir) / RUN_FILE
    if not path.is_file():
        raise ProtocolError(f"--run {run_dir}: not a table run directory (no {RUN_FILE})")
    doc = json.loads(path.read_text())
    return [m for m in doc.get("methods", []) if (Path(run_dir) / m / RUN_CONFIG).is_file()]


def eval_tag(settings: Mapping[str, Any]) -> str:
    """Folder name of an `eval` command's output under <run>/evals/: short settings digest."""
    return hashlib.sha256(_canonical(_jsonable(dict(settings))).encode()).hexdigest()[:10]


def evaluate_run(spec: TableSpec, run_dir: Path, *, out_dir: Path | None = None,
                 bundle_dir: Path | None = None, command: str | None = None,
                 methods: Sequence[str] | None = None) -> TableResult:
    """The `eval` command: evaluate every trained method of `run_dir` again with `spec`'s
    evaluations (their settings may differ from the run's), without training.

    Each method's params come from `wpjax.train.load(<run>/<method>)` (the last intact
    checkpoint; the run's own training must have finished). Tables, evaluation files and the
    bundle go to `out_dir` (default `<run>/evals/<tag>`, tag from the evaluation settings),
    never over the run's own files. `methods`: only these of the run's trained methods (a
    run directory that holds several tables evaluates one table at a time).
    """
    run_dir = Path(run_dir)
    keys = method_dirs(run_dir)
    if methods is not None:
        keys = [k for k in keys if k in methods]
    if not keys:
        raise ProtocolError(f"--run {run_dir}: no trained method in it")
    first = spec.methods[0]
    settings = {e.name: e.settings(first) for e in spec.evaluations}
    out = Path(out_dir) if out_dir is not None else run_dir / EVALS_DIR / eval_tag(settings)
    if out.resolve() == run_dir.resolve():
        raise ProtocolError("--out of the eval command must not be the run directory itself")
    out.mkdir(parents=True, exist_ok=True)
    rundir.save_json(out / "eval_settings.json", {"run": str(run_dir), "settings": settings})
    skipped = {e.name: why for e in spec.evaluations if (why := e.unavailable()) is not None}
    result = TableResult(spec=spec, run_dir=run_dir, finished=False, evaluations={},
                         skipped=skipped, curves={}, out_dir=out)
    by_key = {m.key: m for m in spec.methods}
    for key in keys:
        loaded = load(run_dir / key)
        if not loaded.finished:
            print(f"{key}: its training stopped at step {loaded.step} of "
                  f"{loaded.train_config.steps}; evaluating that checkpoint", flush=True)
        base = by_key.get(key)
        method = MethodRun(key=key, name=base.name if base is not None else key,
                           policy=loaded.policy, train=loaded.train_config)
        training = loaded.fingerprint.digest
        result.evaluations[key] = {}
        for e in spec.evaluations:
            if e.name in skipped:
                continue
            fp = evaluation_fingerprint(training, e.name, e.settings(method))
            arrays, _ = load_evaluation(out / key, e.name, fp)
            if arrays is None:
                print(f"{method.name}: {e.what or e.name} ...", flush=True)
                t0 = time.perf_counter()
                arrays = {k: np.asarray(v) for k, v in
                          jax.device_get(dict(e.run(method, loaded.params))).items()}
                save_evaluation(out / key, e.name, arrays, fp,
                                seconds=time.perf_counter() - t0, summary=_summary(arrays))
            result.evaluations[key][e.name] = arrays
        result.curves[key] = rundir.read_jsonl(run_dir / key / "curves.jsonl")
    result.finished = True
    finish_table(result, bundle_dir=bundle_dir if bundle_dir is not None else out / BUNDLE_DIR,
                 command=command, out_dir=out)
    return result


# ----------------------------------------------------------------------------- CLI pieces


def add_table_flags(p: argparse.ArgumentParser) -> None:
    """--restart and --bundle (dests `restart`, `bundle`) of a table run."""
    g = p.add_argument_group("table protocol")
    g.add_argument("--restart", action="store_true",
                   help="replace the run in --out: remove every output of the old run first "
                        "(a directory that holds a run is refused without --resume or this)")
    g.add_argument("--bundle", type=Path, default=None, metavar="DIR",
                   help="folder of the result bundle <DIR>/<table id>/ (default: results/ for "
                        "the gpu and cpu presets, <run dir>/bundle/ for the others, which may "
                        "not write into results/)")


def eval_parser(prog: str, add_evaluation_flags: Callable[[argparse.ArgumentParser], None],
                description: str) -> argparse.ArgumentParser:
    """Parser of `python -m experiments.<exp> eval --run DIR ...`: --run, --out, --bundle and
    the experiment's evaluation flags (`add_evaluation_flags(p)`: n-envs, eval seed, sampler)."""
    p = argparse.ArgumentParser(prog=f"{prog} eval", description=description)
    p.add_argument("--run", type=Path, required=True,
                   help="a table run directory (its methods' checkpoints are evaluated)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder of this evaluation's tables (default <run>/evals/<settings tag>)")
    p.add_argument("--bundle", type=Path, default=None, metavar="DIR",
                   help="folder of its result bundle (default <out>/bundle)")
    add_evaluation_flags(p)
    return p
