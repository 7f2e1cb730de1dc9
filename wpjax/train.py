"""Training engine: pure, jittable training over vmapped seeds, with exact resume.

`make_train(policy, config, dataset)` returns a `Trainer` of pure pieces:

- `init_state(key) -> TrainState` for one seed (`init_states` stacks it over keys);
- `train_chunk(state, n_steps) -> (state, metrics)`: `n_steps` optimiser steps in one
  `lax.scan` (vmap it over seeds; `train_chunks` is the jitted vmapped version).

Each step draws its batch on device from `fold_in(state.key, state.step)`, so the result of
step `t` depends only on the state after step `t-1`: chunking, vmapping and restarting from a
checkpoint give the same params (bitwise for chunking/resume, float tolerance across vmap).

`fit(...)` drives chunks from Python: a run directory owned through a lock, with a fingerprint
of what determines the result, self-verifying checkpoints (`wpjax.checkpoint`) that commit the
state with its metrics and curve rows as one unit, exact resume only on a matching
fingerprint, evaluation curves during training, TensorBoard / wandb logs and a wall-clock
budget. The loop itself is `drive(job, run_dir)`, the one training driver: `fit` hands it a
`Job` of its seeds, `experiments.sweep` one of its grid points (a `Program` of member-axis
init / train functions and a `Fingerprint`). `load(run_dir)` gives the trained model of a
`fit` run back (policy rebuilt from its saved config).
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import operator
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from wpjax import configs
from wpjax import data as wdata
from wpjax import logs as wlogs
from wpjax import runs as wruns
from wpjax.algos.base import Policy
from wpjax.checkpoint import CheckpointStore, CheckpointWarning, CorruptCheckpoint
from wpjax.errors import CheckpointError, FingerprintMismatch, RunDirError
from wpjax.fingerprint import (
    Fingerprint,
    policy_part,
    require_match,
    software_info,
    training_fingerprint,
)
from wpjax.runlock import RunLock
from wpjax.runs import FIT_OUTPUTS

__all__ = [
    "TrainConfig",
    "TrainState",
    "Trainer",
    "make_train",
    "make_optimizer",
    "decay_mask",
    "ema_decay",
    "fit",
    "FitResult",
    "drive",
    "Job",
    "Program",
    "DriveResult",
    "load",
    "Loaded",
    "selection_key",
    "FIT_OUTPUTS",
    "seed_state",
    "epochs_to_steps",
]


def epochs_to_steps(n_windows: int, batch_size: int, epochs: float) -> int:
    """Optimiser steps for `epochs` passes over `n_windows` training windows (ceil per epoch)."""
    if n_windows < 1 or batch_size < 1 or epochs <= 0:
        raise ValueError("n_windows, batch_size and epochs must be positive")
    return int(math.ceil(epochs * math.ceil(n_windows / batch_size)))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimiser, schedule, EMA, logging and checkpoint settings (frozen; see presets)."""

    steps: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    optimizer: str = "adamw"  # "adamw" | "adam"
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 0.0  # applied to weight matrices only (kernels), never biases/LN/emb
    warmup: int = 0
    cosine: bool = False  # cosine decay to 0 after warmup (else constant)
    decay_rate: float = 1.0  # exponential decay (IBC: 0.99 every 100 steps); 1.0 = off
    decay_steps: int = 100
    grad_clip: float | None = 1.0
    ema: bool | None = None  # None: follow policy.use_ema
    ema_power: float = 0.75
    ema_max: float = 0.9999
    log_every: int = 50
    ckpt_every: int = 100
    keep_last: int = 2
    keep_best: int = 1
    val_fraction: float = 0.0
    val_batches: int = 4
    split_seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.optimizer not in ("adamw", "adam"):
            raise ValueError(f"optimizer must be 'adamw' or 'adam', got {self.optimizer!r}")
        if self.log_every < 1 or self.ckpt_every < 1:
            raise ValueError("log_every and ckpt_every must be >= 1")

    @classmethod
    def quick(cls) -> TrainConfig:
        """Tiny CPU run."""
        return cls()

    @classmethod
    def bet_kitchen(cls, steps: int = 50_000) -> TrainConfig:
        """BeT kitchen: AdamW lr 1e-4, wd 0.1 weights only, betas (0.9, 0.95), clip 1, batch 64."""
        return cls(
            steps=steps, batch_size=64, lr=1e-4, optimizer="adamw", betas=(0.9, 0.95),
            weight_decay=0.1, grad_clip=1.0, log_every=500, ckpt_every=5000, val_fraction=0.05,
        )

    vqbet_kitchen = bet_kitchen

    @classmethod
    def dp_pusht(cls, steps: int = 100_000) -> TrainConfig:
        """DP-T Push-T: AdamW 1e-4, wd 0.1 weights, betas (0.9, 0.95), cosine, 1000 warmup."""
        return cls(
            steps=steps, batch_size=256, lr=1e-4, optimizer="adamw", betas=(0.9, 0.95),
            weight_decay=0.1, warmup=1000, cosine=True, grad_clip=None, ema=True,
            log_every=500, ckpt_every=5000, val_fraction=0.02,
        )

    @classmethod
    def ibc(cls, steps: int = 100_000) -> TrainConfig:
        """IBC: Adam lr 1e-3 (x0.99 every 100 steps), batch 512."""
        return cls(
            steps=steps, batch_size=512, lr=1e-3, optimizer="adam", betas=(0.9, 0.999),
            decay_rate=0.99, decay_steps=100,
            weight_decay=0.0, grad_clip=None, log_every=500, ckpt_every=5000,
        )


@struct.dataclass
class TrainState:
    """One seed's training state (a pytree; vmapped over seeds it gains a leading axis)."""

    step: jax.Array
    params: Any
    opt_state: Any
    ema_params: Any
    key: jax.Array


def decay_mask(net_params: Any) -> Any:
    """Weight-decay mask: True for weight matrices ('kernel' leaves), False elsewhere."""

    def is_weight(path, x):
        last = path[-1]
        name = getattr(last, "key", getattr(last, "name", str(last)))
        return str(name) == "kernel" and jnp.ndim(x) >= 2

    return jax.tree_util.tree_map_with_path(is_weight, net_params)


def _schedule(config: TrainConfig) -> optax.Schedule:
    warm = max(int(config.warmup), 0)
    if config.cosine:
        decay_steps = max(config.steps - warm, 1)
        cos = optax.cosine_decay_schedule(config.lr, decay_steps)
    elif config.decay_rate != 1.0:
        cos = optax.exponential_decay(config.lr, config.decay_steps, config.decay_rate,
                                      staircase=True)
    else:
        cos = optax.constant_schedule(config.lr)
    if warm == 0:
        return cos
    ramp = optax.linear_schedule(0.0, config.lr, warm)
    return optax.join_schedules([ramp, cos], [warm])


def make_optimizer(config: TrainConfig) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """(optax optimiser, lr schedule) from the config (wd on weights only, optional clip)."""
    sched = _schedule(config)
    b1, b2 = config.betas
    if config.optimizer == "adamw" and config.weight_decay > 0:
        opt = optax.adamw(sched, b1=b1, b2=b2, eps=config.eps, weight_decay=config.weight_decay,
                          mask=decay_mask)
    else:
        opt = optax.adam(sched, b1=b1, b2=b2, eps=config.eps)
    if config.grad_clip is not None:
        opt = optax.chain(optax.clip_by_global_norm(config.grad_clip), opt)
    return opt, sched


def ema_decay(step: jax.Array, power: float = 0.75, max_value: float = 0.9999) -> jax.Array:
    """DP's EMA decay at update number `step` (0-based): 0 for the first two, then 1-n^-power."""
    s = jnp.maximum(jnp.asarray(step, jnp.float32) - 1.0, 0.0)
    value = 1.0 - (1.0 + s) ** (-power)
    return jnp.where(s <= 0, 0.0, jnp.clip(value, 0.0, max_value))


@dataclasses.dataclass(frozen=True, eq=False)
class Trainer:
    """Pure training pieces for one policy, config and dataset (see module docstring)."""

    policy: Policy
    config: TrainConfig
    dataset: wdata.EpisodeDataset
    val_dataset: wdata.EpisodeDataset | None
    index: wdata.WindowIndex
    val_index: wdata.WindowIndex | None
    optimizer: optax.GradientTransformation
    schedule: optax.Schedule
    use_ema: bool
    _cache: dict = dataclasses.field(default_factory=dict, repr=False)

    # ---------------------------------------------------------------- pure pieces

    def init_state(self, key: jax.Array) -> TrainState:
        """Fresh state of one seed from a raw uint32 key (2,) (vmappable over keys)."""
        k_init, k_train = jax.random.split(key)
        params = self.policy.init(k_init, self.dataset)
        opt_state = self.optimizer.init(params["net"])
        ema = jax.tree.map(jnp.copy, params["net"]) if self.use_ema else None
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state,
                          ema_params=ema, key=k_train)

    def _step(self, state: TrainState, arrays: tuple[jax.Array, jax.Array, jax.Array]):
        obs, action, rows = arrays
        index = wdata.WindowIndex(rows=rows, horizon=self.index.horizon)
        k = jax.random.fold_in(state.key, state.step)
        k_batch, k_loss = jax.random.split(k)
        batch = wdata.sample_batch(index, obs, action, self.config.batch_size, key=k_batch)
        aux = state.params["aux"]

        def loss_fn(net):
            return self.policy.loss({"net": net, "aux": aux}, batch, key=k_loss)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params["net"])
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params["net"])
        net = optax.apply_updates(state.params["net"], updates)
        ema = state.ema_params
        if self.use_ema:
            d = ema_decay(state.step, self.config.ema_power, self.config.ema_max)
            ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, net)
        metrics = dict(metrics)
        metrics["loss"] = loss
        metrics["grad_norm"] = optax.global_norm(grads)
        metrics["lr"] = jnp.asarray(self.schedule(state.step), jnp.float32)
        new = TrainState(step=state.step + 1, params={"net": net, "aux": aux},
                         opt_state=opt_state, ema_params=ema, key=state.key)
        return new, metrics

    def _arrays(self) -> tuple[jax.Array, jax.Array, jax.Array]:
        return (jnp.asarray(self.dataset.obs), jnp.asarray(self.dataset.action), self.index.rows)

    def train_chunk_with(self, state: TrainState, arrays: Any, n_steps: int):
        """`n_steps` steps of one seed with explicit data arrays (obs, action, index rows)."""
        return jax.lax.scan(lambda s, _: self._step(s, arrays), state, None, length=n_steps)

    def train_chunk(self, state: TrainState, n_steps: int) -> tuple[TrainState, dict]:
        """`n_steps` optimiser steps of one seed -> (state, metrics stacked (n_steps,))."""
        return self.train_chunk_with(state, self._arrays(), n_steps)

    def eval_params(self, state: TrainState) -> Any:
        """Params used for evaluation: EMA net when the policy uses EMA."""
        if self.use_ema:
            return {"net": state.ema_params, "aux": state.params["aux"]}
        return state.params

    def val_loss_with(self, state: TrainState, arrays: Any) -> jax.Array:
        """Mean loss over `val_batches` fixed batches of the given (obs, action, rows)."""
        obs, action, rows = arrays
        index = wdata.WindowIndex(rows=rows, horizon=self.index.horizon)
        params = self.eval_params(state)

        def one(i):
            k = jax.random.fold_in(jax.random.PRNGKey(12345), i)
            kb, kl = jax.random.split(k)
            b = wdata.sample_batch(index, obs, action, self.config.batch_size, key=kb)
            return self.policy.loss(params, b, key=kl)[0]

        return jnp.mean(jax.lax.map(one, jnp.arange(self.config.val_batches)))

    # ---------------------------------------------------------------- compiled, vmapped

    def init_states(self, keys: jax.Array) -> TrainState:
        """Stacked fresh states for keys (S, 2) -> TrainState with a leading seed axis.

        Each seed is initialised eagerly and the results stacked: identical to
        `vmap(init_state)`, but compiling `vmap` of a Flax init (thousands of small random
        ops, batched) took minutes on CPU for the wavelet trunks, against seconds eagerly.
        """
        keys = jnp.asarray(keys)
        if keys.ndim != 2:
            raise ValueError(f"keys must have shape (n_seeds, 2), got {keys.shape}")
        states = [self.init_state(k) for k in keys]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *states)

    def _chunks_fn(self):
        return _jit_cache(
            self, "chunk",
            lambda: jax.jit(jax.vmap(self.train_chunk_with, in_axes=(0, None, None)),
                            static_argnums=2,
                            donate_argnums=() if jax.default_backend() == "cpu" else 0),
        )

    def train_chunks(self, states: TrainState, n_steps: int) -> tuple[TrainState, dict]:
        """jit(vmap(train_chunk)) over seeds: metrics (S, n_steps)."""
        return self._chunks_fn()(states, self._device_arrays("train"), n_steps)

    def jitted_train_chunks(self) -> tuple[Callable[..., tuple[TrainState, dict]],
                                           tuple[jax.Array, jax.Array, jax.Array]]:
        """(program, arrays): the jitted program behind `train_chunks` and the device-resident
        data it trains on, (obs, action, index rows). `train_chunks(states, n)` is
        `program(states, arrays, n)` (`n` static), so `program.lower(states, arrays, n)` lowers
        the very program that trains, for tools that read its HLO or time its compile."""
        return self._chunks_fn(), self._device_arrays("train")

    def val_losses(self, states: TrainState) -> jax.Array:
        """Validation loss per seed (S,) on the val split (train split when there is none)."""
        fn = _jit_cache(self, "val", lambda: jax.jit(jax.vmap(self.val_loss_with,
                                                             in_axes=(0, None))))
        which = "val" if self.val_dataset is not None else "train"
        return fn(states, self._device_arrays(which))

    def _device_arrays(self, which: str):
        def build():
            if which == "val":
                ds, idx = self.val_dataset, self.val_index
            else:
                ds, idx = self.dataset, self.index
            return jax.device_put((jnp.asarray(ds.obs), jnp.asarray(ds.action), idx.rows))

        return _jit_cache(self, f"arrays_{which}", build)


def _jit_cache(trainer: Trainer, name: str, build):
    if name not in trainer._cache:
        trainer._cache[name] = build()
    return trainer._cache[name]


def make_train(
    policy: Policy,
    config: TrainConfig,
    dataset: wdata.EpisodeDataset,
    val_dataset: wdata.EpisodeDataset | None = None,
) -> Trainer:
    """Trainer (pure init_state / train_chunk) for `policy` on `dataset` windows."""
    if not isinstance(policy, Policy):
        raise TypeError(f"policy must be a wpjax.algos.Policy, got {type(policy).__name__}")
    index = wdata.make_window_index(dataset.episode_ends, policy.window,
                                    policy.pad_before, policy.pad_after)
    val_index = None
    if val_dataset is not None:
        val_index = wdata.make_window_index(val_dataset.episode_ends, policy.window,
                                            policy.pad_before, policy.pad_after)
    opt, sched = make_optimizer(config)
    use_ema = policy.use_ema if config.ema is None else bool(config.ema)
    return Trainer(policy, config, dataset, val_dataset, index, val_index, opt, sched, use_ema)


def seed_state(states: TrainState, i: int) -> TrainState:
    """State of seed `i` from a vmapped state."""
    return jax.tree.map(lambda x: x[i], states)


# ----------------------------------------------------------------------------- driver

EvaluateFn = Callable[[int, Any], Mapping[str, Any]]
"""`evaluate_fn(step, eval_params) -> {name: array (n_seeds,) or (n_seeds, k)}`."""


def selection_key(val_dataset: wdata.EpisodeDataset | None) -> str:
    """Metric that picks the "best" checkpoints: "val_loss" (mean loss of the eval params on
    `val_batches` fixed batches of the validation episodes) when there is a validation split,
    else "train_loss_eval" (the same on the training episodes: a training loss)."""
    return "val_loss" if val_dataset is not None else "train_loss_eval"


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of `fit`: final (vmapped) states, whether all steps ran, the step reached.

    `best_key`: the metric that selected the "best" checkpoints (`selection_key`); `curves`:
    every `evaluate_fn` row of the run (restored ones included); `first_chunk_seconds`: the
    wall time of this call's first chunk (compile + its steps), None when no chunk ran.
    """

    states: TrainState
    trainer: Trainer
    finished: bool
    step: int
    run_dir: str | None
    fingerprint: Fingerprint | None = None
    best_key: str = "val_loss"
    curves: tuple[dict, ...] = ()
    first_chunk_seconds: float | None = None


@dataclasses.dataclass(frozen=True)
class Loaded:
    """A trained model read back by `load`.

    `params`: the params the policy evaluates with (the EMA net where the run kept one, with
    the frozen `aux`), each leaf with a leading seed axis (n_seeds, ...); vmap `policy.act`
    over it or take a seed with `jax.tree.map(lambda x: x[i], params)`.
    """

    policy: Policy
    train_config: TrainConfig
    params: Any
    seeds: tuple[int, ...]
    step: int
    fingerprint: Fingerprint
    run_dir: str
    finished: bool
    best_key: str
    selection_value: float | None
    states: TrainState


def _check_seeds(seeds: Sequence[int]) -> list[int]:
    try:
        out = [operator.index(s) for s in seeds]
    except TypeError:
        raise ValueError(f"seeds must be a sequence of ints, got {seeds!r}") from None
    if not out:
        raise ValueError("seeds must not be empty")
    if len(set(out)) != len(out):
        raise ValueError(f"seeds must be distinct, got {out}")
    return out


def _metric_row(step: int, metrics: Mapping[str, Any]) -> dict:
    rec: dict[str, Any] = {"step": step, "time": time.time()}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        rec[k] = float(v.mean())
        if k == "loss":
            rec["loss_per_seed"] = v.mean(axis=1).tolist()
    return rec


def _evaluate(evaluate_fn: EvaluateFn, step: int, params: Any, n_seeds: int) -> dict:
    t0 = time.perf_counter()
    out = evaluate_fn(step, params)
    if not isinstance(out, Mapping):
        raise TypeError(f"evaluate_fn must return a dict of arrays, got {type(out).__name__}")
    row: dict[str, Any] = {"step": step, "time": time.time()}
    for k, v in out.items():
        if not isinstance(k, str) or k in ("step", "time", "eval_seconds"):
            raise ValueError(f"evaluate_fn returned the key {k!r}: use str keys other than "
                             "'step', 'time', 'eval_seconds'")
        a = np.asarray(jax.device_get(v), np.float64)
        if a.ndim not in (1, 2) or a.shape[0] != n_seeds:
            raise ValueError(f"evaluate_fn(...)[{k!r}] must have shape (n_seeds={n_seeds},) or "
                             f"(n_seeds, k) (one row per seed), got {a.shape}")
        row[k] = a.tolist()
    row["eval_seconds"] = time.perf_counter() - t0
    return row


def _due(step: int, every: int | None, total: int) -> bool:
    return every is not None and (step % every == 0 or step >= total)


@dataclasses.dataclass(frozen=True)
class Program:
    """The member-axis pieces that `drive` trains; every leaf of the states has a leading
    member axis (n_members, ...): the seeds of `fit`, the points of a sweep.

    - `init() -> states`: fresh states of every member.
    - `train(states, n_steps) -> (states, metrics)`: `n_steps` optimiser steps of every member;
      `metrics` maps names to arrays (n_members, n_steps), "loss" among them.
    - `eval_params(states)`: what `evaluate_fn` is given (`fit`: the EMA params where kept).
    - `select(states) -> (n_members,)`: the selection values at checkpoints (lower is better,
      `Job.best_key`), or None: no selection (checkpoints are kept by age only).
    - `abstract() -> states`: ShapeDtypeStructs (with shardings) like `init()`'s, the template
      a checkpoint is restored into without computing `init()`; None: `init()` is the template.
    """

    init: Callable[[], Any]
    train: Callable[[Any, int], tuple[Any, Mapping[str, Any]]]
    eval_params: Callable[[Any], Any]
    select: Callable[[Any], Any] | None = None
    abstract: Callable[[], Any] | None = None


@dataclasses.dataclass(frozen=True)
class Job:
    """What `drive` runs: a fingerprinted `Program` and its schedule.

    `name`: the progress bar's label. `fingerprint`: what determines the result, recorded in
    config.json and every checkpoint; with a run directory its parts must hold
    `wpjax.runs.PARTS` (policy, train, dataset, seeds), and further parts (a sweep's grid) are
    compared on resume like those.
    `members`: labels of the member axis (`fit`: the seeds), for TensorBoard and wandb tags and
    the checkpoint meta. `start()`: the Program, called only once the run directory has
    accepted the fingerprint, so that a refused run builds nothing. `steps`, `log_every`,
    `ckpt_every`, `keep_last`, `keep_best`: as the `TrainConfig` fields of those names.
    `best_key`: the name of the selection value in the metric rows (None for a Program
    without `select`).
    """

    name: str
    fingerprint: Fingerprint
    members: tuple[int, ...]
    start: Callable[[], Program]
    steps: int
    log_every: int
    ckpt_every: int
    keep_last: int = 2
    keep_best: int = 1
    best_key: str | None = "val_loss"

    def __post_init__(self) -> None:
        if not self.members:
            raise ValueError("Job.members must name at least one member")
        for name in ("steps", "log_every", "ckpt_every"):
            if operator.index(getattr(self, name)) < 1:
                raise ValueError(f"Job.{name} must be >= 1, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class DriveResult:
    """Outcome of `drive`: the states (restored or trained), the Program that made them, whether
    all `Job.steps` ran, the step reached, every metric row and curve row of the run (restored
    ones included) and the wall time of this call's first chunk (None when no chunk ran)."""

    states: Any
    program: Program
    finished: bool
    step: int
    run_dir: str | None
    fingerprint: Fingerprint
    best_key: str | None
    metrics: tuple[dict, ...]
    curves: tuple[dict, ...]
    first_chunk_seconds: float | None


def _check_drive_options(run_dir: Any, restart: bool, evaluate_every: int | None,
                         evaluate_fn: EvaluateFn | None, wandb: Any) -> None:
    if (evaluate_every is None) != (evaluate_fn is None):
        raise ValueError("evaluate_every and evaluate_fn go together: pass both or neither")
    if evaluate_every is not None and (operator.index(evaluate_every) < 1):
        raise ValueError(f"evaluate_every must be >= 1, got {evaluate_every}")
    if restart and run_dir is None:
        raise ValueError("restart=True needs a run_dir")
    if run_dir is None and wandb not in (None, False):
        raise ValueError("wandb logging needs a run_dir (it is off for run_dir=None)")


def _check_metrics(metrics: Mapping[str, Any], n_members: int, n_steps: int) -> None:
    loss = metrics.get("loss") if isinstance(metrics, Mapping) else None
    if loss is None or np.shape(loss) != (n_members, n_steps):
        got = "no 'loss'" if loss is None else f"'loss' of shape {np.shape(loss)}"
        raise ValueError(f"Program.train must return metrics with 'loss' of shape (n_members="
                         f"{n_members}, n_steps={n_steps}), got {got}")


def drive(
    job: Job,
    run_dir: str | os.PathLike | None = None,
    *,
    resume: bool = True,
    restart: bool = False,
    progress: bool = True,
    max_seconds: float | None = None,
    safety_seconds: float = 30.0,
    stop_at: int | None = None,
    evaluate_every: int | None = None,
    evaluate_fn: EvaluateFn | None = None,
    tensorboard: bool = True,
    wandb: bool | Mapping[str, Any] | None = None,
    started: float | None = None,
) -> DriveResult:
    """Train `job` in chunks from Python, in a locked, fingerprinted, checkpointed run directory.

    The one training driver of wpjax: `fit` (seeds of one policy) and `experiments.sweep`
    (points x seeds of a grid, with traced hyperparameters, sharded over a device mesh) both
    train through it, so both get the same run directory (`wpjax.runs`), lock, fingerprinted
    resume, verified checkpoints, logs, budget and progress bar. `fit`'s docstring describes
    them; the arguments are `fit`'s, and `started` is the `time.monotonic()` that
    `max_seconds` counts from (default: this call). It is a function of a `Job` rather than
    `fit` growing sweep keywords because the two differ only in what trains (a `Program`)
    and what identifies it (a `Fingerprint`): the rest needs no policy, config or dataset.

    Per chunk: `min(log_every, ckpt_every boundary, evaluate_every boundary, end)` steps; one
    metric row per chunk (means over members and steps, `loss_per_seed` per member); at every
    `ckpt_every` step and the last a checkpoint with the selection value (`Program.select`).
    `evaluate_fn(step, Program.eval_params(states))` returns arrays whose leading axis is the
    members. Without `run_dir` nothing is written or locked (the rows are in the result).
    """
    t_start = time.monotonic() if started is None else float(started)
    _check_drive_options(run_dir, restart, evaluate_every, evaluate_fn, wandb)
    fp, best_key, members = job.fingerprint, job.best_key, [int(m) for m in job.members]
    path = None if run_dir is None else os.path.abspath(os.fspath(run_dir))
    if path is not None and os.path.exists(path) and not os.path.isdir(path):
        raise RunDirError(f"run_dir {path} is a file, not a directory: pass a directory")
    missing = [p for p in wruns.PARTS if p not in fp.parts]
    if path is not None and missing:
        raise ValueError(f"Job.fingerprint lacks the parts {missing} that a run directory "
                         f"records (wpjax.runs.PARTS = {list(wruns.PARTS)})")
    lock = None if path is None else RunLock(path).acquire()  # RunDirLocked at once
    store = tb = wb = bar = None
    try:
        software = software_info() if path is not None else {}
        if path is not None:  # refuse other settings before any (possibly long) init
            doc = wruns.prepare(path, fp, resume=resume, restart=restart, software=software)
        program = job.start()
        if (program.select is None) != (best_key is None):
            raise ValueError("Job.best_key names the selection value of Program.select: give "
                             "both or neither")
        states = None
        step = 0
        rows: list[dict] = []
        curves: list[dict] = []
        values: dict[int, float | None] = {}  # selection value of every kept checkpoint step
        metrics_path = curves_path = None
        first_chunk_seconds = None
        if path is not None:
            store = CheckpointStore(os.path.join(path, wruns.CKPT_DIR))
            store.clean_partial()
            if program.abstract is not None and store.steps():
                like = program.abstract()
            else:
                like = states = program.init()

            def same_run(meta: dict) -> None:
                require_match(meta.get("fingerprint", {}), fp, run_dir=path)

            restored = store.restore_newest(like, set_aside=True, check_meta=same_run)
            if restored is not None:
                meta = restored.meta
                states, step = restored.state, restored.step
                rows, curves = list(meta["metrics"]), list(meta["curves"])
                kept = set(store.steps())
                values = {int(s): v for s, v in meta["selection"].items() if int(s) in kept}
            metrics_path = os.path.join(path, wlogs.METRICS_FILE)
            curves_path = os.path.join(path, wlogs.CURVES_FILE)
            wlogs.write_jsonl(metrics_path, rows)
            if evaluate_fn is not None or curves:
                wlogs.write_jsonl(curves_path, curves)
            if tensorboard:
                try:
                    tb = wlogs.TensorBoardLog.rebuilt(os.path.join(path, wlogs.TB_DIR), members,
                                                      rows, curves)
                except ImportError:
                    warnings.warn("tensorboardX is not installed: no TensorBoard events "
                                  f"(every row is in {wlogs.METRICS_FILE})", stacklevel=2)
            wandb_kw = wlogs.wandb_settings(wandb)
            if wandb_kw is not None:
                wb = wlogs.WandbLog(wandb_kw, run_dir=path, run_id=doc["run_id"],
                                    config={k: doc[k] for k in fp.parts}, seeds=members)
        if states is None:
            states = program.init()

        def checkpoint(at: int, value: float | None) -> None:
            values[at] = value
            meta = {"format": 1, "fingerprint": dict(fp.parts), "digest": fp.digest,
                    "seeds": members, "finished": at >= job.steps,
                    "selection_key": best_key,
                    "selection": {str(s): v for s, v in sorted(values.items())},
                    "metrics": rows, "curves": curves, "software": software}
            store.save(at, states, meta)
            for s in store.retain(job.keep_last, job.keep_best,
                                  {s: (math.nan if v is None else v)
                                   for s, v in values.items()}):
                values.pop(s, None)
            if tb is not None:
                tb.flush()

        def selection_value() -> tuple[float | None, list[float] | None]:
            if program.select is None:
                return None, None
            per_seed = np.asarray(program.select(states), np.float64)
            mean = float(per_seed.mean())
            return (None if math.isnan(mean) else mean), per_seed.tolist()

        end = job.steps if stop_at is None else min(int(stop_at), job.steps)
        if progress and step < end:
            bar = wlogs.TrainProgress(job.steps, step, job.name)
        chunk_time = eval_time = 0.0
        last_saved = step if store is not None and step in values else None
        while step < end:
            n = min(job.log_every, end - step, job.ckpt_every - step % job.ckpt_every)
            if evaluate_every is not None:
                n = min(n, evaluate_every - step % evaluate_every)
            if max_seconds is not None:
                evals = evaluate_fn is not None and _due(step + n, evaluate_every, job.steps)
                need = chunk_time + (eval_time if evals else 0.0) + safety_seconds
                if time.monotonic() - t_start + need > max_seconds:
                    break
            if bar is not None:
                bar.chunk_start()
            t0 = time.perf_counter()
            states, m = program.train(states, n)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            _check_metrics(m, len(members), n)
            chunk_time = max(chunk_time, dt)
            if first_chunk_seconds is None:
                first_chunk_seconds = dt
            step += n
            rec = _metric_row(step, m)
            due_ckpt = step % job.ckpt_every == 0 or step >= job.steps
            value = None
            if due_ckpt and program.select is not None:
                value, per_seed = selection_value()
                rec[best_key] = math.nan if value is None else value
                rec[f"{best_key}_per_seed"] = per_seed
            crow = None
            if evaluate_fn is not None and _due(step, evaluate_every, job.steps):
                crow = _evaluate(evaluate_fn, step, program.eval_params(states), len(members))
                eval_time = max(eval_time, crow["eval_seconds"])
                curves.append(crow)
            rows.append(rec)
            if due_ckpt and store is not None:
                checkpoint(step, value)
                last_saved = step
            if metrics_path is not None:
                wlogs.append_jsonl(metrics_path, rec)
                if crow is not None:
                    wlogs.append_jsonl(curves_path, crow)
            for sink in (tb, wb):
                if sink is not None:
                    sink.write(rec, "train")
                    if crow is not None:
                        sink.write(crow, "eval")
            if bar is not None:
                bar.chunk_done(n, dt, rec["loss"])
        finished = step >= job.steps
        if not finished and store is not None and last_saved != step:
            checkpoint(step, selection_value()[0])
    finally:
        for closer in (bar, tb, wb):
            if closer is not None:
                closer.close()
        if lock is not None:
            lock.release()
    return DriveResult(states=states, program=program, finished=finished, step=step,
                       run_dir=path, fingerprint=fp, best_key=best_key, metrics=tuple(rows),
                       curves=tuple(curves), first_chunk_seconds=first_chunk_seconds)


def fit(
    policy: Policy,
    config: TrainConfig,
    dataset: wdata.EpisodeDataset,
    seeds: Sequence[int] = (0, 1, 2),
    run_dir: str | os.PathLike | None = None,
    resume: bool = True,
    progress: bool = True,
    max_seconds: float | None = None,
    safety_seconds: float = 30.0,
    stop_at: int | None = None,
    *,
    restart: bool = False,
    evaluate_every: int | None = None,
    evaluate_fn: EvaluateFn | None = None,
    tensorboard: bool = True,
    wandb: bool | Mapping[str, Any] | None = None,
) -> FitResult:
    """Train `len(seeds)` seeds in one vmapped program; checkpoints and logs under `run_dir`.

    Run directory (`run_dir`, owned through a lock file `fit.lock` while `fit` runs: a second
    `fit` on it raises `RunDirLocked` at once):

    - `config.json`: the run's fingerprint (`wpjax.fingerprint.training_fingerprint`: policy
      and train configs, a hash of the dataset's arrays, the seeds), written when the run
      starts and never rewritten; software versions and commit under "created_by".
    - `ckpt/<step>/`: one atomic orbax checkpoint per step (`wpjax.checkpoint`): the states,
      the SHA-256 of every array, and as its meta the fingerprint, every metrics row and
      curve row up to that step and the selection value of each checkpoint. The newest
      `keep_last` steps and the `keep_best` best by `selection_key` (FitResult.best_key) stay.
    - `metrics.jsonl`, `curves.jsonl`: the rows as they come; on resume both are rewritten
      from the restored checkpoint's meta, so they hold no row of a lost step and none twice.
    - `tb/`: TensorBoard events of the same rows (rebuilt on resume; `tensorboard=False`: off);
      `wandb/`: when wandb logging is asked (`wandb=True` or a dict of `wandb.init` keywords,
      or the WPJAX_WANDB environment variable; see `wpjax.logs.wandb_settings`).

    A run directory that holds a run is resumed only when `resume` and its fingerprint
    matches (else `FingerprintMismatch`, naming what differs); a finished one returns its
    result without training. `resume=False` refuses such a directory (`RunExists`) unless
    `restart=True`, which first removes every output of the old run (`FIT_OUTPUTS`) and
    starts afresh. Restore verifies the checksums and falls back to the newest intact step
    with a `CheckpointWarning` (damaged steps are renamed `<step>.corrupt`). All these errors
    are `wpjax.errors.UserError`s (ValueErrors) with one-line messages.

    `evaluate_fn(step, eval_params)` (with `evaluate_every`) runs every `evaluate_every`
    steps and at the last step, on the params the policy evaluates with (EMA where kept,
    leading seed axis); it returns `{name: array (n_seeds,) or (n_seeds, k)}`, recorded as
    rows of `curves.jsonl` and in the next checkpoint, so a resumed run's curve equals an
    uninterrupted one's (for a deterministic `evaluate_fn`). It must not keep references to
    the params (on accelerators the next chunk donates their buffers).

    Stops early, checkpointing, when `max_seconds` of wall clock (counted from the call, the
    evaluations included) would be exceeded, or at step `stop_at`; call again to go on.
    `progress` shows a tqdm bar whose rate and ETA exclude the compile and the evaluations
    (off when the environment sets WPJAX_NO_TQDM=1, for logs).
    """
    t_start = time.monotonic()
    seeds = _check_seeds(seeds)
    _check_drive_options(run_dir, restart, evaluate_every, evaluate_fn, wandb)
    train_ds, val_ds = wdata.split_episodes(dataset, config.val_fraction,
                                            seed=config.split_seed)
    trainers: list[Trainer] = []

    def start() -> Program:
        trainer = make_train(policy, config, train_ds, val_ds)
        trainers.append(trainer)
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
        return Program(init=lambda: trainer.init_states(keys), train=trainer.train_chunks,
                       eval_params=trainer.eval_params, select=trainer.val_losses)

    job = Job(name=policy.name, fingerprint=training_fingerprint(policy, config, dataset, seeds),
              members=tuple(seeds), start=start, steps=config.steps,
              log_every=config.log_every, ckpt_every=config.ckpt_every,
              keep_last=config.keep_last, keep_best=config.keep_best,
              best_key=selection_key(val_ds))
    out = drive(job, run_dir, resume=resume, restart=restart, progress=progress,
                max_seconds=max_seconds, safety_seconds=safety_seconds, stop_at=stop_at,
                evaluate_every=evaluate_every, evaluate_fn=evaluate_fn,
                tensorboard=tensorboard, wandb=wandb, started=t_start)
    return FitResult(states=out.states, trainer=trainers[0], finished=out.finished,
                     step=out.step, run_dir=out.run_dir, fingerprint=out.fingerprint,
                     best_key=out.best_key, curves=out.curves,
                     first_chunk_seconds=out.first_chunk_seconds)


# ----------------------------------------------------------------------------- load


def _policy_from_config(config: Any) -> Policy:
    """The policy a wpjax algorithm config builds (`make_policy` of the config's module)."""
    module = importlib.import_module(type(config).__module__)
    make = getattr(module, "make_policy", None)
    if make is None:
        raise RunDirError(f"{type(config).__name__} is not an algorithm config (its module has "
                          "no make_policy): pass policy= to load")
    return make(config)


def _abstract_states(trainer: Trainer, n_seeds: int) -> TrainState:
    one = jax.eval_shape(trainer.init_state, jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype), one)


def _shape_dataset(part: Mapping[str, Any], window: int) -> wdata.EpisodeDataset:
    """A dataset of the recorded widths, for building parameter shapes (values irrelevant)."""
    length = 4 * int(window) + 64
    obs_dim, action_dim = int(part["obs_dim"]), int(part["action_dim"])
    rng = np.random.default_rng(0)
    return wdata.EpisodeDataset.create(rng.normal(size=(2 * length, obs_dim)),
                                       rng.normal(size=(2 * length, action_dim)),
                                       [length, 2 * length])


def load(
    run_dir: str | os.PathLike,
    *,
    step: int | str = "last",
    expect_fingerprint: Fingerprint | str | None = None,
    policy: Policy | None = None,
) -> Loaded:
    """The trained model of a `fit` run directory: policy rebuilt from config.json, verified params.

    `step`: "last" (the newest intact checkpoint; damaged newer ones are skipped with a
    `CheckpointWarning`), "best" (the best intact one by the run's `selection_key`), or a step
    number (that checkpoint, or `CheckpointError`). `expect_fingerprint` (a `Fingerprint` or
    its digest) must equal the run's (else `FingerprintMismatch`). `policy` is needed only for
    runs whose policy config is not a wpjax config (it must match the run's). Reads only: the
    run directory is not locked or changed.
    """
    path = os.path.abspath(os.fspath(run_dir))
    if not os.path.isdir(path):
        raise RunDirError(f"run directory {path} does not exist")
    doc = wruns.read_config(path)
    fp = wruns.saved_fingerprint(doc)
    other = sorted(set(fp.parts) - set(wruns.PARTS))
    if other:
        raise RunDirError(f"{path} is not a run of wpjax.train.fit (its fingerprint also has "
                          f"the parts {other}, e.g. a program of experiments.sweep): load reads "
                          "fit runs only")
    if isinstance(expect_fingerprint, str):
        if expect_fingerprint != fp.digest:
            raise FingerprintMismatch(
                f"{path} holds a run of fingerprint {fp.short()}, expected "
                f"{expect_fingerprint[:12]}: load the run that was asked for", run_dir=path)
    elif expect_fingerprint is not None:
        require_match(fp, expect_fingerprint, run_dir=path,
                      fix="load the run that was asked for")
    train_config = configs.decode(doc["train"], where="train")
    if policy is None:
        cfg = doc["policy"]["config"]
        if cfg is None or (isinstance(cfg, dict) and "__repr__" in cfg):
            raise RunDirError(f"{path}: the run's policy config is not a wpjax config, so it "
                              "cannot be rebuilt: pass policy= (the one it was trained with)")
        policy = _policy_from_config(configs.decode(cfg, where="policy.config"))
    require_match({"policy": doc["policy"]},
                  {"policy": policy_part(policy)}, run_dir=path,
                  fix="pass the policy the run was trained with")
    seeds = tuple(int(s) for s in doc["seeds"])
    trainer = make_train(policy, train_config, _shape_dataset(doc["dataset"], policy.window))
    like = _abstract_states(trainer, len(seeds))
    store = CheckpointStore(os.path.join(path, wruns.CKPT_DIR))
    steps = store.steps()
    if not steps:
        raise CheckpointError(f"{path} has no checkpoint: train it (wpjax.train.fit) first")

    def same_run(meta: dict) -> None:
        require_match(meta.get("fingerprint", {}), fp, run_dir=path)

    restored = None
    if step == "last":
        restored = store.restore_newest(like, set_aside=False, check_meta=same_run)
    elif step == "best":
        restored = _restore_best(store, like, same_run)
    else:
        try:
            at = operator.index(step)
        except TypeError:
            raise ValueError(f"step must be 'last', 'best' or an int, got {step!r}") from None
        if at not in steps:
            raise CheckpointError(f"{path} has no checkpoint of step {at} (it has {steps})")
        try:
            meta = store.read_meta(at)
            same_run(meta)
            restored = store.restore(at, like, meta)
        except CorruptCheckpoint as e:
            raise CheckpointError(f"checkpoint {store.path(at)} is damaged: {e}") from None
    if restored is None:
        raise CheckpointError(f"{path}: no intact checkpoint among steps {steps}: train it "
                              "again (fit with restart=True)")
    meta = restored.meta
    value = meta.get("selection", {}).get(str(restored.step))
    return Loaded(policy=policy, train_config=train_config,
                  params=trainer.eval_params(restored.state), seeds=seeds,
                  step=restored.step, fingerprint=fp, run_dir=path,
                  finished=restored.step >= train_config.steps,
                  best_key=str(meta.get("selection_key", "val_loss")),
                  selection_value=None if value is None else float(value),
                  states=restored.state)


def _restore_best(store: CheckpointStore, like: Any, check: Callable[[dict], None]):
    """The intact step with the lowest selection value (newest wins ties; damaged skipped)."""
    newest = None
    for s in reversed(store.steps()):
        try:
            newest = store.read_meta(s)
            break
        except CorruptCheckpoint:
            continue
    if newest is None:
        return None
    ranked = sorted(((v, -int(s)) for s, v in newest["selection"].items() if v is not None))
    order = [-s for _, s in ranked] + list(reversed(store.steps()))
    seen = set()
    for s in order:
        if s in seen or s not in store.steps():
            continue
        seen.add(s)
        try:
            meta = store.read_meta(s)
            check(meta)
            return store.restore(s, like, meta)
        except CorruptCheckpoint as e:
            warnings.warn(f"checkpoint {store.path(s)} is damaged: {e}; using the next best",
                          CheckpointWarning, stacklevel=3)
    return None
