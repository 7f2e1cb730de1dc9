"""Training engine: pure, jittable training over vmapped seeds, with exact resume.

`make_train(policy, config, dataset)` returns a `Trainer` of pure pieces:

- `init_state(key) -> TrainState` for one seed (`init_states` stacks it over keys);
- `train_chunk(state, n_steps) -> (state, metrics)`: `n_steps` optimiser steps in one
  `lax.scan` (vmap it over seeds; `train_chunks` is the jitted vmapped version).

Each step draws its batch on device from `fold_in(state.key, state.step)`, so the result of
step `t` depends only on the state after step `t-1`: chunking, vmapping and restarting from a
checkpoint give the same params (bitwise for chunking/resume, float tolerance across vmap).

`fit(...)` drives chunks from Python: tqdm bar, `metrics.jsonl`, orbax checkpoints (keep the
last N and the best by validation loss), exact resume and a wall-clock budget.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from wpjax import data as wdata
from wpjax.algos.base import Policy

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


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of `fit`: final (vmapped) states, whether all steps ran, and the step reached."""

    states: TrainState
    trainer: Trainer
    finished: bool
    step: int
    run_dir: str | None


def _managers(run_dir: str, config: TrainConfig):
    import orbax.checkpoint as ocp

    last = ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, "ckpt", "last")),
        options=ocp.CheckpointManagerOptions(max_to_keep=config.keep_last, create=True),
    )
    best = ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, "ckpt", "best")),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=config.keep_best, create=True,
            best_fn=lambda m: float(m["val_loss"]), best_mode="min",
        ),
    )
    return last, best


def _save(mgr, step: int, states: TrainState, meta: dict, metrics: dict | None = None) -> None:
    import orbax.checkpoint as ocp

    args = ocp.args.Composite(state=ocp.args.StandardSave(states), meta=ocp.args.JsonSave(meta))
    mgr.save(step, args=args, metrics=metrics, force=True)


def _restore(mgr, step: int, like: TrainState) -> tuple[TrainState, dict]:
    import orbax.checkpoint as ocp

    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    out = mgr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
    return out["state"], dict(out["meta"])


def _trim_metrics(path: str, max_step: int) -> None:
    if not os.path.exists(path):
        return
    keep = []
    with open(path) as fh:
        for line in fh:
            try:
                if json.loads(line).get("step", 0) <= max_step:
                    keep.append(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill
    with open(path, "w") as fh:
        fh.writelines(keep)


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
) -> FitResult:
    """Train `len(seeds)` seeds in one vmapped program; checkpoints/metrics under `run_dir`.

    Resumes from the latest checkpoint in `run_dir` when `resume`; otherwise starts afresh,
    deleting the checkpoints and metrics an earlier run left there. Stops early (checkpointing)
    when `max_seconds` of wall clock would be exceeded or at step `stop_at`; call again to go on.
    `progress` shows a tqdm bar (also off when the environment sets WPJAX_NO_TQDM=1, for logs).
    """
    t_start = time.monotonic()
    if len(seeds) == 0:
        raise ValueError("seeds must not be empty")
    train_ds, val_ds = wdata.split_episodes(dataset, config.val_fraction, seed=config.split_seed)
    trainer = make_train(policy, config, train_ds, val_ds)
    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    states = trainer.init_states(keys)
    step, best_val = 0, math.inf
    last_mgr = best_mgr = None
    metrics_path = None
    if run_dir is not None:
        run_dir = os.fspath(run_dir)
        os.makedirs(run_dir, exist_ok=True)
        metrics_path = os.path.join(run_dir, "metrics.jsonl")
        if not resume:  # a fresh run replaces what an earlier one left, checkpoints included
            shutil.rmtree(os.path.join(run_dir, "ckpt"), ignore_errors=True)
            if os.path.exists(metrics_path):
                os.remove(metrics_path)
        last_mgr, best_mgr = _managers(run_dir, config)
        latest = last_mgr.latest_step()
        if resume and latest is not None:
            states, meta = _restore(last_mgr, latest, states)
            if list(meta.get("seeds", [])) != [int(s) for s in seeds]:
                raise ValueError(f"checkpoint in {run_dir} has seeds {meta.get('seeds')}, "
                                 f"asked for {list(seeds)}")
            step = int(meta["step"])
            best_val = float(meta.get("best_val", math.inf))
            _trim_metrics(metrics_path, step)
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            json.dump({"train": dataclasses.asdict(config), "policy": policy.name,
                       "policy_config": repr(policy.config), "seeds": list(seeds)}, fh, indent=1)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.steps, initial=step, desc=policy.name, dynamic_ncols=True,
                   disable=os.environ.get("WPJAX_NO_TQDM") == "1")  # as experiments.cli

    def checkpoint(step: int, states: TrainState) -> float:
        nonlocal best_val
        val = float(jnp.mean(trainer.val_losses(states)))
        best_val = min(best_val, val)
        meta = {"step": step, "seeds": [int(s) for s in seeds], "best_val": best_val}
        if last_mgr is not None:
            _save(last_mgr, step, states, meta)
            _save(best_mgr, step, states, meta, metrics={"val_loss": val})
            last_mgr.wait_until_finished()
            best_mgr.wait_until_finished()
        return val

    chunk_time = 0.0
    finished = step >= config.steps
    try:
        end = config.steps if stop_at is None else min(int(stop_at), config.steps)
        while step < end:
            n = min(config.log_every, end - step,
                    config.ckpt_every - step % config.ckpt_every)
            if max_seconds is not None:
                elapsed = time.monotonic() - t_start
                if elapsed + chunk_time + safety_seconds > max_seconds:
                    break
            t0 = time.perf_counter()
            states, m = trainer.train_chunks(states, n)
            m = jax.device_get(m)
            chunk_time = max(chunk_time, time.perf_counter() - t0) if chunk_time else (
                time.perf_counter() - t0)
            step += n
            rec = {"step": step, "time": time.time()}
            for k, v in m.items():
                v = np.asarray(v, np.float64)
                rec[k] = float(v.mean())
                if k == "loss":
                    rec["loss_per_seed"] = v.mean(axis=1).tolist()
            if step % config.ckpt_every == 0 or step >= config.steps:
                rec["val_loss"] = checkpoint(step, states)
            if metrics_path is not None:
                with open(metrics_path, "a") as fh:
                    fh.write(json.dumps(rec) + "\n")
            if bar is not None:
                bar.update(n)
                bar.set_postfix(loss=f"{rec['loss']:.4g}")
        finished = step >= config.steps
        if not finished and last_mgr is not None and last_mgr.latest_step() != step:
            checkpoint(step, states)
    finally:
        if bar is not None:
            bar.close()
        if last_mgr is not None:
            last_mgr.wait_until_finished()
            best_mgr.wait_until_finished()
            last_mgr.close()
            best_mgr.close()
    return FitResult(states=states, trainer=trainer, finished=finished, step=step,
                     run_dir=None if run_dir is None else os.fspath(run_dir))
