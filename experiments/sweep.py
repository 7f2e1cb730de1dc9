"""Hyperparameter x seed sweeps in one compiled program, sharded over all visible devices.

    python -m experiments.sweep --target toy --seeds 3 \
        --grid train.lr=3e-3,1e-2 --grid policy.alpha=0,1e-3 --separate policy.width=16,32
    python -m experiments.sweep --target pusht --data demos.npz --method diffusion \
        --grid train.lr=1e-4,3e-4 --seeds 3 --preset paper
    python -m experiments.sweep --target kitchen --data kitchen_demos.npz --method bet \
        --policy-preset quick_wavelet --grid train.lr=3e-4,1e-3 --steps 300

`--grid NAME=v1,v2,...` axes are *shape-preserving* (learning rate, alpha, beta, temperature,
dropout, ...): their cartesian product x seeds becomes one leading "sweep" axis that is vmapped
inside ONE jitted program (`wpjax.sharding.sweep_map`). `--separate NAME=...` axes change shapes
(levels, width, ...) and run as separate programs, one per combination. A grid axis whose
value cannot be traced (Python control flow on it, e.g. flax Dropout's `rate == 0` test) is
detected with `jax.eval_shape` before compiling and moved to the separate axes (with a note).

Names are dotted paths into the configs: `train.<field>` -> `wpjax.train.TrainConfig`,
`policy.<field>[.<subfield>]` -> the policy config of the target (nested frozen dataclasses
are replaced recursively, e.g. `policy.sampling.denoising_steps` of a diffusion policy or
`policy.trunk.n_layer`); `--help` lists the names. A name that no config has is a one-line
error before anything runs.

Scale-out: the sweep axis is sharded over a (sweep, env) mesh of all devices
(`sharding.sweep_env_mesh`: sweep axis = gcd(n_points, n_devices), env axis the rest, so a
small sweep still uses every device by splitting the parallel envs); the padded points
(the sweep axis is padded to a multiple of the sweep-axis device count) are dropped.
`--distributed` calls `jax.distributed.initialize` first (several hosts; needs the usual
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID or an auto-detected cluster);
a sweep over several processes is refused for now: its checkpoints (`wpjax.checkpoint`)
read every array on one host.

Each point runs: `init_state` (wpjax.train.make_train) -> `--chunks` x `train_chunk(steps /
chunks)` -> `wpjax.evaluate` rollout on `--n-envs` parallel envs with the trained (EMA)
params, scored by the env's own metrics (`env.eval_spec.metrics`). Outputs in the run
directory: results.json/.csv (one row per point), sweep.md/.csv/.json (mean ± std over seeds
per configuration), sweep.png (each metric per configuration; bars numbered, the key under
them), run_info.json.
Targets (`--target`):
- `toy`: a 1-D reach env + scripted demos + a small MLP policy defined here (CPU seconds;
  exercises the real train engine and evaluator); metrics score, success.
- `pusht`: envs.pusht.PushT, demos in our .npz format or DP's zarr (`--data`), and
  `wpjax.algos.make_policy(--method, ...)` (default diffusion); metrics score (mean max
  coverage score), success.
- `kitchen`: envs.kitchen.KitchenEnv, our kitchen demos (`--data`, from `python -m
  experiments.kitchen collect`), a BeT-family `--method` (bet, the default, with the MinGPT or,
  via `--policy-preset quick_wavelet` / `kitchen_wavelet`, the wavelet trunk; or vqbet);
  metrics T1..T5 (P(at least N tasks)) and the task-order entropy in bits.

Training runs through `wpjax.train.drive`, the driver of `wpjax.train.fit`: each program is
a run directory `programs/<i>/` of fit's layout (config.json with the program's fingerprint,
a verified checkpoint after every chunk, metrics.jsonl, curves.jsonl with the evaluation,
run at the last step and recorded in its checkpoint), locked while it runs, as is the
sweep's directory. `--resume` continues a sweep (finished programs give their recorded
results; other settings are refused, naming what differs), `--restart` replaces it, and a
directory that holds a sweep is refused otherwise. `--max-seconds` is fit's budget rule:
checkpoint and stop before a chunk that would pass it.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import shutil
import textwrap
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli, plots, rundir
from experiments.tables import Table
from wpjax import sharding

PyTree = Any


# ----------------------------------------------------------------------------- grid


@dataclasses.dataclass(frozen=True)
class Axis:
    """One sweep axis: a dotted config path and its values."""

    name: str
    values: tuple[Any, ...]


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """Seeds x vmapped (shape-preserving) axes x separate (shape-changing) axes."""

    seeds: tuple[int, ...]
    grid: tuple[Axis, ...] = ()
    separate: tuple[Axis, ...] = ()

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed")
        names = [a.name for a in self.grid + self.separate]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"axes: {dup} given more than once")
        for a in self.grid + self.separate:
            if not a.values:
                raise ValueError(f"axis {a.name!r} has no values")

    def programs(self) -> list[dict[str, Any]]:
        """One static dict per combination of the separate axes ([{}] when there are none)."""
        if not self.separate:
            return [{}]
        names = [a.name for a in self.separate]
        combos = itertools.product(*(a.values for a in self.separate))
        return [dict(zip(names, vals)) for vals in combos]

    def points(self) -> tuple[dict[str, np.ndarray], np.ndarray, list[dict[str, Any]]]:
        """Vmapped points: ({name: (n_points,) float32}, seeds (n_points,), configs per point).

        Order: configurations outer, seeds inner (point = config_index * n_seeds + seed_index).
        """
        names = [a.name for a in self.grid]
        combos = list(itertools.product(*(a.values for a in self.grid))) or [()]
        hp = {n: [] for n in names}
        seeds, cfgs = [], []
        for combo in combos:
            for s in self.seeds:
                for n, v in zip(names, combo):
                    hp[n].append(v)
                seeds.append(s)
                cfgs.append(dict(zip(names, combo)))
        arrays = {n: np.asarray(v, np.float32) for n, v in hp.items()}
        return arrays, np.asarray(seeds, np.int32), cfgs


def _number(s: str) -> Any:
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    if s.lower() in ("true", "false"):
        return s.lower() == "true"
    return s


def parse_axis(text: str) -> Axis:
    """'train.lr=1e-4,3e-4' -> Axis('train.lr', (1e-4, 3e-4))."""
    if "=" not in text:
        raise ValueError(f"sweep axis must look like NAME=v1,v2 (got {text!r})")
    name, vals = text.split("=", 1)
    values = tuple(_number(v.strip()) for v in vals.split(",") if v.strip())
    if not name.strip() or not values:
        raise ValueError(f"sweep axis must look like NAME=v1,v2 (got {text!r})")
    return Axis(name.strip(), values)


def replace_path(cfg: Any, path: str, value: Any) -> Any:
    """Frozen-dataclass copy of `cfg` with the dotted field `path` set to `value`."""
    head, _, rest = path.partition(".")
    if not dataclasses.is_dataclass(cfg):
        raise TypeError(f"cannot set {path!r}: {type(cfg).__name__} is not a dataclass config")
    fields = {f.name for f in dataclasses.fields(cfg)}
    if head not in fields:
        raise ValueError(
            f"config {type(cfg).__name__} has no field {head!r} (fields: {sorted(fields)})"
        )
    if rest:
        value = replace_path(getattr(cfg, head), rest, value)
    return dataclasses.replace(cfg, **{head: value})


def apply_overrides(cfgs: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """{'train': TrainConfig, 'policy': cfg, 'eval': ...} with dotted overrides applied."""
    out = dict(cfgs)
    for name, v in overrides.items():
        group, _, path = name.partition(".")
        if group not in out:
            raise ValueError(f"sweep axis {name!r}: prefix must be one of {sorted(out)}")
        if not path:
            raise ValueError(f"sweep axis {name!r} names no field")
        out[group] = replace_path(out[group], path, v)
    return out


def _label(cfg: Mapping[str, Any]) -> str:
    parts = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in cfg.items()]
    return ", ".join(parts) or "base"


# ----------------------------------------------------------------------------- problems


@dataclasses.dataclass(frozen=True)
class Problem:
    """Pure per-point pieces of one program (everything vmappable over the sweep axis).

    init(hp, key) -> state; chunk(hp, state, n_steps) -> (state, metrics {name: (n_steps,)},
    "loss" among them; `n_steps` is a Python int); evaluate(hp, state, key) -> {name: scalar}.
    `hp` maps grid axis names to traced scalars. `train_parts`: what determines the training
    besides the grid and the seeds, as fingerprint parts ("policy", "train", "dataset": see
    `wpjax.fingerprint`); `eval_parts`: what determines the evaluation (env, n_envs, ...).
    Both enter the program's fingerprint; a run directory needs `train_parts`.
    """

    init: Callable[[dict[str, jax.Array], jax.Array], PyTree]
    chunk: Callable[[dict[str, jax.Array], PyTree, int], tuple[PyTree, PyTree]]
    evaluate: Callable[[dict[str, jax.Array], PyTree, jax.Array], dict[str, jax.Array]]
    train_parts: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    eval_parts: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def _engine_problem(
    build_policy: Callable[[Any], Any],
    dataset: Any,
    env: Any,
    base: Mapping[str, Any],
    static: Mapping[str, Any],
    *,
    n_envs: int,
    max_steps: int | None,
    mesh: Any,
) -> Problem:
    """Problem on the real engine: make_train(policy, train_cfg, dataset) + evaluate.rollout,
    scored by `env.eval_spec.metrics` (score and success for an env without a spec) and the
    mean episode length."""
    from wpjax import configs
    from wpjax import evaluate as wevaluate
    from wpjax import fingerprint as wfingerprint
    from wpjax import train as wtrain

    def setup(hp):
        cfgs = apply_overrides(base, {**static, **hp})
        policy = build_policy(cfgs["policy"])
        trainer = wtrain.make_train(policy, cfgs["train"], dataset)
        return policy, trainer

    def init(hp, key):
        return setup(hp)[1].init_state(key)

    def chunk(hp, state, n_steps):
        return setup(hp)[1].train_chunk(state, n_steps)

    def evaluate(hp, state, key):
        policy, trainer = setup(hp)
        run = wevaluate.make_rollout(env, policy, n_envs=n_envs, max_steps=max_steps, mesh=mesh,
                                     env_axis="env")
        rec = run(trainer.eval_params(state), key)
        spec = wevaluate.eval_spec(env)
        metrics = (wevaluate.reward_metrics if spec is None else spec.metrics)(rec)
        return {**metrics, "length": jnp.mean(rec.length.astype(jnp.float32))}

    fixed = apply_overrides(base, static)  # the configs before the grid's traced values
    train_parts = {"policy": wfingerprint.policy_part(build_policy(fixed["policy"])),
                   "train": configs.encode(fixed["train"], where="train"),
                   "dataset": wfingerprint.dataset_digest(dataset)}
    eval_parts = {"env": type(env).__name__, "n_envs": int(n_envs),
                  "episode_length": None if max_steps is None else int(max_steps)}
    return Problem(init, chunk, evaluate, train_parts=train_parts, eval_parts=eval_parts)


# -- toy target: a 1-D reach env, scripted demos, a small MLP policy ------------------------


class ToyReach:
    """brax-style env: x' = x + clip(a, -0.1, 0.1); target x = 1; reward 1 - |x - 1|."""

    max_steps = 40
    observation_size = 1
    action_size = 1
    backend = "toy"

    def reset(self, rng):
        from brax.envs.base import State

        x = jax.random.uniform(rng, (), minval=-1.0, maxval=0.5)
        info = {"success": jnp.array(False)}
        return State(None, jnp.array([x]), jnp.float32(0), jnp.float32(0), {}, info)

    def step(self, state, action):
        x = state.obs[0] + jnp.clip(jnp.nan_to_num(action[0]), -0.1, 0.1)
        d = jnp.abs(x - 1.0)
        return state.replace(obs=jnp.array([x]), reward=1.0 - d, done=jnp.float32(0),
                             info={"success": d < 0.02})


def toy_dataset(n_episodes: int = 40, *, key: jax.Array) -> Any:
    """Scripted demos on ToyReach: a = clip(1 - x, ±0.1) + N(0, 0.01)."""
    from wpjax import data as wdata

    env = ToyReach()
    k_reset, k_noise = jax.random.split(key)
    s = jax.vmap(env.reset)(jax.random.split(k_reset, n_episodes))
    noise = 0.01 * jax.random.normal(k_noise, (env.max_steps, n_episodes, 1))

    def body(s, n):
        a = jnp.clip(1.0 - s.obs, -0.1, 0.1) + n
        return jax.vmap(env.step)(s, a), (s.obs, a)

    _, (obs, act) = jax.lax.scan(body, s, noise)  # (T, E, 1)
    obs = np.asarray(jnp.swapaxes(obs, 0, 1)).reshape(-1, 1)
    act = np.asarray(jnp.swapaxes(act, 0, 1)).reshape(-1, 1)
    ends = np.arange(1, n_episodes + 1) * env.max_steps
    return wdata.EpisodeDataset.create(obs, act, ends, meta={"env": "ToyReach"})


@dataclasses.dataclass(frozen=True)
class ToyPolicyConfig:
    """Toy MLP BC policy: width (shape-changing), alpha = L2 weight penalty (shape-preserving)."""

    width: int = 32
    alpha: float = 0.0
    obs_horizon: int = 2
    action_horizon: int = 2


def toy_policy(cfg: ToyPolicyConfig) -> Any:
    """Policy (wpjax.algos.base.Policy) predicting `action_horizon` actions from the history."""
    import flax.linen as nn

    from wpjax.algos.base import MLP, Policy

    to, ha = cfg.obs_horizon, cfg.action_horizon
    net = MLP((cfg.width, cfg.width, ha))

    def init(key, dataset):
        return {"net": net.init(key, jnp.zeros((1, to))), "aux": {}}

    def loss(params, batch, *, key):
        x = batch.obs[:, :to, 0]
        y = batch.action[:, to - 1 : to - 1 + ha, 0]
        pred = net.apply(params["net"], x)
        mse = jnp.mean((pred - y) ** 2)
        l2 = sum(jnp.sum(w**2) for w in jax.tree.leaves(params["net"]))
        return mse + cfg.alpha * l2, {"mse": mse}

    def act(params, obs_history, *, key):
        return net.apply(params["net"], obs_history[None, :, 0])[0][:, None]

    del nn
    return Policy(name="toy", init=init, loss=loss, act=act, obs_horizon=to,
                  action_horizon=ha, window=to + ha - 1, use_ema=False, config=cfg)


TARGETS = ("toy", "pusht", "kitchen")
# --method choices and default per target (toy trains its own MLP policy: no --method)
TARGET_METHODS = {"pusht": (("diffusion", "ibc", "bet", "vqbet"), "diffusion"),
                  "kitchen": (("bet", "vqbet"), "bet")}
# the metrics each target's evaluation reports (its env's eval_spec), in table order
TARGET_METRICS = {"toy": ("score", "success"), "pusht": ("score", "success"),
                  "kitchen": ("T1", "T2", "T3", "T4", "T5", "entropy_bits")}


def _method(args: argparse.Namespace) -> str | None:
    """The --method of a target that takes one (its default when not given)."""
    if args.target not in TARGET_METHODS:
        return None
    return args.method or TARGET_METHODS[args.target][1]


def base_configs(args: argparse.Namespace) -> dict[str, Any]:
    """{'train': TrainConfig, 'policy': policy config} of --target before any sweep axis:
    toy: its MLP policy; pusht / kitchen: the --method's `--policy-preset` (default its quick
    preset for --preset quick, else the paper's: diffusion.pusht, bet.kitchen, ...)."""
    import importlib

    from wpjax import train as wtrain

    if args.target == "toy":
        return {"train": wtrain.TrainConfig(steps=args.steps, batch_size=32, lr=3e-3,
                                            grad_clip=None),
                "policy": ToyPolicyConfig()}
    method, quick = _method(args), args.preset == "quick"
    mod = importlib.import_module(f"wpjax.algos.{method}")
    paper = {"pusht": "pusht", "kitchen": "kitchen"}[args.target]
    preset = args.policy_preset or ("quick" if quick else paper)
    if not callable(getattr(mod, preset, None)):
        presets = sorted(n for n in ("quick", "quick_wavelet", "pusht", "pusht_wavelet", "paper",
                                     "kitchen", "kitchen_wavelet") if hasattr(mod, n))
        raise cli.UsageError(f"--policy-preset {preset}: wpjax.algos.{method} has no preset "
                             f"{preset!r}; choose from {', '.join(presets)}")
    if quick:
        train_cfg = wtrain.TrainConfig.quick()
    elif args.target == "pusht":
        train_cfg = wtrain.TrainConfig.dp_pusht(steps=args.steps)
    else:
        train_cfg = wtrain.TrainConfig.bet_kitchen()
    return {"train": dataclasses.replace(train_cfg, steps=args.steps),
            "policy": getattr(mod, preset)()}


def _load_demos(args: argparse.Namespace, obs_dim: int, action_dim: int) -> Any:
    """--data (our .npz; for pusht also DP's .zarr), checked against the env's dimensions."""
    from wpjax import data as wdata

    path = str(args.data)
    with cli.user_errors(f"--data {path}", f"pass {args.target} demos (docs/cli.md)"):
        zarr = args.target == "pusht" and path.rstrip("/").endswith(".zarr")
        dataset = wdata.load_zarr(path) if zarr else wdata.load_npz(path)
    if dataset.obs.shape[1] != obs_dim or dataset.action.shape[1] != action_dim:
        raise cli.UsageError(
            f"--data {path}: --target {args.target} needs obs (N, {obs_dim}) and action "
            f"(N, {action_dim}), got {dataset.obs.shape} and {dataset.action.shape}")
    return dataset


def build_target(args: argparse.Namespace, static: Mapping[str, Any], mesh: Any) -> Problem:
    """Problem for one program of the chosen --target."""
    base = base_configs(args)
    kw = dict(n_envs=args.n_envs, max_steps=args.episode_length, mesh=mesh)
    if args.target == "toy":
        return _engine_problem(toy_policy, toy_dataset(key=jax.random.PRNGKey(0)), ToyReach(),
                               base, static, **kw)
    from wpjax import algos

    method = _method(args)
    if args.target == "pusht":
        from envs import pusht

        env, dims = pusht.PushT(), (20, 2)
    else:
        from envs import kitchen

        env = kitchen.KitchenEnv(kitchen.KitchenConfig())
        dims = (env.observation_size, env.action_size)
    return _engine_problem(lambda c: algos.make_policy(method, c), _load_demos(args, *dims),
                           env, base, static, **kw)


# ----------------------------------------------------------------------------- runner


def traceable_axes(problem: Problem, hp: Mapping[str, np.ndarray]) -> tuple[list[str], list[str]]:
    """Split grid axes into (traceable, not traceable) by `jax.eval_shape` of one point."""
    ok, bad = [], []
    key = jax.random.PRNGKey(0)
    for name in hp:
        concrete = {n: float(v[0]) for n, v in hp.items() if n != name}  # Python: stays static

        def f(x, concrete=concrete, name=name):
            h = {**concrete, name: x}
            s = problem.init(h, key)
            s, _ = problem.chunk(h, s, 1)
            return problem.evaluate(h, s, key)

        try:
            jax.eval_shape(f, jax.ShapeDtypeStruct((), jnp.float32))
            ok.append(name)
        except (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError,
                jax.errors.TracerIntegerConversionError, TypeError):
            bad.append(name)
    return ok, bad


PROGRAMS_DIR = "programs"
SWEEP_OUTPUTS = (PROGRAMS_DIR, "sweep.md", "sweep.csv", "sweep.json", "results.json",
                 "results.csv", "sweep.png", "run_info.json")
"""What a sweep writes in its run directory (besides its lock): removed by `--restart`."""


def _hp_values(values: np.ndarray) -> list[float]:
    """Per-point values of a grid axis as they enter the program (float32), each written as
    the shortest decimal that names it (0.003, not 0.003000000026)."""
    return [float(str(np.float32(v))) for v in np.asarray(values, np.float32)]


def _key_data(key: jax.Array) -> list[int]:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key).astype(np.int64).ravel().tolist()


def program_fingerprint(
    problem: Problem,
    hp: Mapping[str, np.ndarray],
    seeds: np.ndarray,
    *,
    steps_per_chunk: int,
    chunks: int,
    padded_points: int,
    eval_key: jax.Array,
    extra: Mapping[str, Any] | None = None,
) -> Any:
    """`wpjax.fingerprint.Fingerprint` of one program: `problem.train_parts` (policy, train,
    dataset), the seed of every point and, under "sweep", the per-point grid values, the
    chunking, the padded point count (a multiple of the sweep-axis devices: the checkpointed
    states hold the padding), the evaluation (`problem.eval_parts` and its key) and `extra`
    (what `run_sweep` adds: the target, the separate axes, this program's static values)."""
    from wpjax.fingerprint import Fingerprint

    sweep_part = {"hp": {k: _hp_values(v) for k, v in hp.items()},
                  "steps_per_chunk": int(steps_per_chunk), "chunks": int(chunks),
                  "padded_points": int(padded_points),
                  "evaluation": {**problem.eval_parts, "key": _key_data(eval_key)},
                  **dict(extra or {})}
    return Fingerprint.create({**problem.train_parts,
                               "seeds": [int(s) for s in np.asarray(seeds)],
                               "sweep": sweep_part})


def run_program(
    problem: Problem,
    hp: Mapping[str, np.ndarray],
    seeds: np.ndarray,
    *,
    mesh: Any,
    steps_per_chunk: int,
    chunks: int,
    eval_key: jax.Array,
    progress: bool = True,
    run_dir: str | Path | None = None,
    resume: bool = False,
    max_seconds: float | None = None,
    started: float | None = None,
    extra: Mapping[str, Any] | None = None,
    name: str = "sweep",
) -> tuple[dict[str, np.ndarray] | None, dict[str, float]]:
    """All points of one program -> ({metric: (n_points,)}, timings); padded, sharded, unpadded.

    hp: {axis name: (n_points,)}, seeds: (n_points,). The points train through
    `wpjax.train.drive` as the members of one `Job` (`chunks` chunks of `steps_per_chunk`
    steps, each one `sharding.sweep_map` program over the padded, sharded sweep axis) and are
    evaluated at the last step, as its `evaluate_fn`. With `run_dir` that is a `fit`-style run
    directory (`wpjax.runs`): locked, fingerprinted (`program_fingerprint`), a verified
    checkpoint per chunk with the metric and evaluation rows; `resume` continues it only when
    the fingerprint matches (else `wpjax.errors.FingerprintMismatch`), and a finished one gives
    its recorded results without training or evaluating again. `max_seconds` (counted from
    `started`, a `time.monotonic()`; default now) stops it, checkpointed, before a chunk that
    would pass it: then (None, timings), and a call with `resume` goes on.
    """
    from wpjax import train as wtrain

    n = int(seeds.shape[0])
    axis_size = mesh.shape["sweep"] if mesh is not None else 1
    tree = {"hp": {k: jnp.asarray(v) for k, v in hp.items()},
            "key": jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))}
    tree, _ = sharding.pad_leading(tree, axis_size)
    if mesh is not None:
        tree = sharding.shard_leading(tree, mesh, "sweep")
    padded = sharding.padded_size(n, axis_size)
    steps = chunks * steps_per_chunk
    timings: dict[str, float] = {}

    def init_fn(x):
        return problem.init(x["hp"], x["key"])

    def eval_fn(x, k):
        return problem.evaluate(x[0]["hp"], x[1], k)

    chunk_fns: dict[int, Callable] = {}  # one function object per chunk length: compiled once

    def chunk_fn(n_steps: int) -> Callable:
        if n_steps not in chunk_fns:
            chunk_fns[n_steps] = lambda x: problem.chunk(x[0]["hp"], x[1], n_steps)
        return chunk_fns[n_steps]

    def init():
        t0 = time.time()
        states = sharding.sweep_map(init_fn, tree, mesh=mesh)
        jax.block_until_ready(states)
        timings["init_s"] = time.time() - t0
        return states

    def train(states, n_steps):
        t0 = time.time()
        states, metrics = sharding.sweep_map(chunk_fn(n_steps), (tree, states), mesh=mesh)
        metrics = sharding.to_host(metrics)
        timings["train_s"] = timings.get("train_s", 0.0) + time.time() - t0
        return states, metrics

    def evaluate(step, states):
        return sharding.to_host(sharding.sweep_map(eval_fn, (tree, states), eval_key, mesh=mesh))

    program = wtrain.Program(init=init, train=train, eval_params=lambda states: states,
                             abstract=lambda: sharding.sweep_shapes(init_fn, tree, mesh=mesh))
    fp = program_fingerprint(problem, hp, seeds, steps_per_chunk=steps_per_chunk,
                             chunks=chunks, padded_points=padded, eval_key=eval_key, extra=extra)
    job = wtrain.Job(name=name, fingerprint=fp, members=tuple(range(padded)),
                     start=lambda: program, steps=steps, log_every=steps_per_chunk,
                     ckpt_every=steps_per_chunk, keep_last=2, keep_best=0, best_key=None)
    res = wtrain.drive(job, run_dir, resume=resume, progress=progress, max_seconds=max_seconds,
                       started=started, evaluate_every=steps, evaluate_fn=evaluate,
                       tensorboard=False, wandb=False)
    if res.first_chunk_seconds is not None:
        timings["first_chunk_s"] = res.first_chunk_seconds
    if not res.finished:
        return None, timings
    final = res.curves[-1]  # the evaluation at the last step (recorded, when restored)
    timings["eval_s"] = final["eval_seconds"]
    out = {k: np.asarray(v)[:n] for k, v in final.items()
           if k not in ("step", "time", "eval_seconds")}
    out["loss"] = np.asarray(res.metrics[-1]["loss_per_seed"])[:n]
    out["loss_first_chunk"] = np.asarray(res.metrics[0]["loss_per_seed"])[:n]
    return out, timings


def _claim_run_dir(run_dir: Path, *, resume: bool, restart: bool) -> None:
    """With the sweep's lock held: `restart` clears `SWEEP_OUTPUTS`; a directory that holds a
    sweep is otherwise continued only with `resume`."""
    held = [name for name in SWEEP_OUTPUTS if (run_dir / name).exists()]
    if not held:
        return
    if restart:
        for name in held:
            p = run_dir / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        return
    if not resume:
        raise cli.UsageError(f"--out {run_dir} holds a sweep ({', '.join(held)}): --resume "
                         "continues it, --restart replaces it, or choose another --out")


def _run_dir_error(e: Exception, run_dir: Path, label: str) -> cli.UsageError:
    """A run-directory error of one program as the command line's one-line error."""
    from wpjax.errors import FingerprintMismatch

    if isinstance(e, FingerprintMismatch) and e.differences:
        shown = "; ".join(str(d) for d in e.differences[:3])
        more = f" (and {len(e.differences) - 3} more)" if len(e.differences) > 3 else ""
        return cli.UsageError(f"--out {run_dir}: its program {label} was run with other "
                              f"settings: {shown}{more}; choose another --out, or --restart "
                              "to replace it")
    return cli.UsageError(f"--out {run_dir}: {' '.join(str(e).split())}")


def run_sweep(args: argparse.Namespace, spec: SweepSpec, run_dir: Path | None = None, *,
              started: float | None = None) -> dict[str, Any]:
    """Run every program of `spec`; rows (one per point), timings, mesh, `complete` flag.

    With `run_dir` (locked while this runs: `wpjax.runlock`), each program trains in
    `run_dir/programs/<i>/` through `run_program` (a `wpjax.train.drive` run directory). A
    `run_dir` that holds a sweep is continued with `args.resume` (finished programs give their
    recorded results, an unfinished one resumes from its last checkpoint; other settings are
    refused, naming what differs) or replaced with `args.restart`; otherwise refused.
    `args.max_seconds` is the budget of the whole sweep, counted from `started` (a
    `time.monotonic()`; default now).
    """
    from wpjax.errors import RunDirError
    from wpjax.runlock import RunLock

    started = time.monotonic() if started is None else started
    if run_dir is not None and jax.process_count() > 1:
        raise cli.UsageError(f"--distributed over {jax.process_count()} processes: a sweep's "
                         "checkpoints read every array on one host (wpjax.checkpoint), which "
                         "arrays spread over several hosts are not; run it on one host")
    lock = None
    if run_dir is not None:
        run_dir = Path(run_dir)
        lock = RunLock(run_dir)
        try:
            lock.acquire()
        except RunDirError as e:
            raise _run_dir_error(e, run_dir, "") from None
    try:
        if run_dir is not None:
            _claim_run_dir(run_dir, resume=args.resume, restart=args.restart)
        return _run_programs(args, spec, run_dir, started)
    finally:
        if lock is not None:
            lock.release()


def _run_programs(args: argparse.Namespace, spec: SweepSpec, run_dir: Path | None,
                  started: float) -> dict[str, Any]:
    from wpjax.errors import RunDirError

    hp, seeds, cfgs = spec.points()
    mesh = sharding.sweep_env_mesh(len(seeds))
    if args.n_envs % mesh.shape["env"]:
        raise SystemExit(f"--n-envs {args.n_envs} must be a multiple of the env mesh axis "
                         f"{mesh.shape['env']} ({dict(mesh.shape)})")
    programs = spec.programs()
    moved: list[str] = []
    if hp:
        probe = build_target(args, programs[0], None)
        ok, bad = traceable_axes(probe, hp)
        if bad:
            moved = bad
            print(f"note: {bad} cannot be traced (Python control flow on the value); "
                  "running them as separate programs")
            extra = tuple(a for a in spec.grid if a.name in bad)
            spec = SweepSpec(spec.seeds, tuple(a for a in spec.grid if a.name in ok),
                             spec.separate + extra)
            hp, seeds, cfgs = spec.points()
            programs = spec.programs()
            mesh = sharding.sweep_env_mesh(len(seeds))
    rows, timings = [], []
    complete = True
    eval_key = jax.random.PRNGKey(args.eval_seed)
    steps_per_chunk = max(1, args.steps // args.chunks)
    separate = {a.name: list(a.values) for a in spec.separate}
    for p_i, static in enumerate(programs):
        label = f"{p_i} ({_label(static)})"
        pdir = None if run_dir is None else run_dir / PROGRAMS_DIR / str(p_i)
        problem = build_target(args, static, mesh)
        t0 = time.time()
        try:
            res, tm = run_program(
                problem, hp, seeds, mesh=mesh, steps_per_chunk=steps_per_chunk,
                chunks=args.chunks, eval_key=eval_key, progress=not args.no_progress,
                run_dir=pdir, resume=args.resume, max_seconds=args.max_seconds,
                started=started, name=f"sweep {_label(static)}",
                extra={"target": args.target, "separate": separate, "program": dict(static)})
        except RunDirError as e:
            raise _run_dir_error(e, run_dir, label) from None
        tm["program_s"] = time.time() - t0
        tm = {"static": static, **tm}
        timings.append(tm)
        if res is None:
            complete = False
            break
        rows += [{**static, **cfgs[i], "seed": int(seeds[i]),
                  **{k: float(v[i]) for k, v in res.items()}} for i in range(len(seeds))]
    return {"rows": rows, "timings": timings, "mesh": dict(mesh.shape), "moved_to_separate": moved,
            "spec": spec, "complete": complete}


def sweep_table(rows: Sequence[Mapping[str, Any]], spec: SweepSpec,
                metrics: Sequence[str] = ("score", "success", "loss")) -> Table:
    """Mean ± std over seeds per configuration of each of `metrics`."""
    names = [a.name for a in spec.separate + spec.grid]
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(n) for n in names), []).append(r)
    t = Table(f"Sweep ({len(spec.seeds)} seeds per configuration)", list(metrics),
              row_header="Configuration", digits=4,
              note="mean ± sample std (ddof=1) over seeds; score = mean max reward per "
                   "episode, success = success rate; T1..T5 = P(at least N tasks), "
                   "entropy_bits = task-order entropy (kitchen); loss = the last chunk's "
                   "training loss.")
    for key, rs in groups.items():
        t.add(_label(dict(zip(names, key))), {m: [r[m] for r in rs] for m in metrics})
    return t


def grid_names(args: argparse.Namespace) -> str:
    """'train.<field> (...), policy.<field> (...)': the sweepable names of --target."""
    base = base_configs(args)
    return "; ".join(f"{group}.<field> with field one of "
                     f"{', '.join(f.name for f in dataclasses.fields(cfg))}"
                     for group, cfg in sorted(base.items(), reverse=True))


def check_axes(args: argparse.Namespace) -> None:
    """Every --grid / --separate axis names a field of --target's configs and its values make
    valid configs (each value tried alone); otherwise a one-line `cli.UsageError`."""
    base = base_configs(args)
    for flag, axes in (("--grid", args.grid), ("--separate", args.separate)):
        for axis in axes:
            text = f"{flag} {axis.name}={','.join(map(str, axis.values))}"
            for value in axis.values:
                try:
                    apply_overrides(base, {axis.name: value})
                except (ValueError, TypeError) as e:
                    raise cli.UsageError(f"{text}: {e}; sweepable names: {grid_names(args)} "
                                         "(nested fields with dots, e.g. "
                                         "policy.trunk.n_layer)") from e


def _axis_arg(text: str) -> Axis:
    try:
        return parse_axis(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


EXAMPLES = """examples:
  python -m experiments.sweep --target toy --seeds 3 --grid train.lr=3e-3,1e-2 \\
      --grid policy.alpha=0,1e-3 --separate policy.width=16,32
  python -m experiments.sweep --target pusht --data runs/pusht/demos/expert-24-seed0.npz \\
      --seeds 1 --grid train.lr=1e-4,3e-4 --steps 20 --chunks 1 --n-envs 4 --episode-length 40
  python -m experiments.sweep --target pusht --data demos.npz --preset paper \\
      --separate policy.sampling.denoising_steps=10,100 --grid policy.alpha=0.05,0.1
  python -m experiments.sweep --target kitchen --data kitchen_demos.npz --method bet \\
      --policy-preset quick_wavelet --grid train.lr=3e-4,1e-3 --steps 300 --n-envs 64

sweepable names (--grid / --separate NAME=v1,v2):
{names}
"""


def parser() -> argparse.ArgumentParser:
    """CLI flags (shared ones from experiments.cli; `--methods` is not one: a sweep trains
    one --method)."""
    from wpjax.algos import diffusion
    from wpjax.train import TrainConfig

    def names(cfg: Any) -> str:
        return ", ".join(f.name for f in dataclasses.fields(cfg))

    text = (f"train.<field>: a field of wpjax.train.TrainConfig ({names(TrainConfig)}); "
            "policy.<field>: a field of the target's policy config, nested ones with dots; "
            f"toy: {names(ToyPolicyConfig)}; pusht / kitchen: the --method's config (e.g. "
            f"diffusion: {names(diffusion.DiffusionConfig)}; its sampling options as "
            "policy.sampling.<field>).")
    epilog = EXAMPLES.format(names=textwrap.fill(text, width=94, initial_indent="  ",
                                                 subsequent_indent="  "))
    ap = cli.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__,
        parents=[cli.parent_parser(default_n_envs=64, with_methods=False)],
        epilog=epilog + "\n" + cli.EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", choices=TARGETS, default="toy",
                    help="what is trained and evaluated: toy (a 1-D reach env, CPU seconds), "
                         "pusht (envs.pusht with --data demos), kitchen (envs.kitchen with "
                         "--data demos, BeT-family methods); default toy")
    ap.add_argument("--grid", action="append", default=[], type=_axis_arg, metavar="NAME=V,..",
                    help="shape-preserving axis NAME=v1,v2 (vmapped in one program); "
                         "repeatable; names below")
    ap.add_argument("--separate", action="append", default=[], type=_axis_arg,
                    metavar="NAME=V,..",
                    help="shape-changing axis NAME=v1,v2 (one program each); repeatable")
    ap.add_argument("--steps", type=cli.positive_int, default=300,
                    help="training steps per point (default 300)")
    ap.add_argument("--chunks", type=cli.positive_int, default=3,
                    help="train_chunk calls per program, each a progress step and a "
                         "checkpoint (default 3)")
    ap.add_argument("--method", default=None,
                    choices=sorted({m for ms, _ in TARGET_METHODS.values() for m in ms}),
                    help="pusht and kitchen: the wpjax.algos module to train (pusht: any, "
                         "default diffusion; kitchen: bet or vqbet, default bet)")
    ap.add_argument("--policy-preset", default=None,
                    help="pusht and kitchen: the preset function of the --method's module "
                         "(default: quick for --preset quick, else pusht / kitchen; e.g. "
                         "pusht_wavelet for DP-Wavelet, quick_wavelet / kitchen_wavelet for "
                         "Wavelet-BeT)")
    ap.add_argument("--data", type=Path, default=None,
                    help="pusht and kitchen (required): demos, our .npz (`python -m "
                         "experiments.pusht|kitchen collect`) or, for pusht, DP's .zarr")
    ap.add_argument("--eval-seed", type=cli.nonneg_int, default=1234,
                    help="seed of the evaluation's env resets and policy sampling, the same "
                         "for every point (default 1234)")
    ap.add_argument("--episode-length", type=cli.positive_int, default=None,
                    dest="episode_length",
                    help="control steps of each evaluation rollout (default: the env's episode "
                         "length)")
    ap.add_argument("--max-seconds", type=cli.nonneg_float, default=None,
                    help="wall-clock budget of the whole sweep in seconds: checkpoint and stop "
                         "before a chunk that would pass it (with 30 s to spare; 0: before the "
                         "first); continue with --resume --out DIR")
    ap.add_argument("--restart", action="store_true",
                    help="replace the sweep in --out (its programs' checkpoints and tables) "
                         "and start afresh")
    ap.add_argument("--distributed", action="store_true",
                    help="call jax.distributed.initialize first (several hosts)")
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bar over the training chunks (WPJAX_NO_TQDM=1 does the "
                         "same everywhere)")
    cli.retired_flags(ap, {"--eval-steps": "now --episode-length",
                           "--methods": "a sweep trains one method: --method"})
    return ap


def check_args(args: argparse.Namespace) -> None:
    """Flags that only some targets take, and the sweep axes; a `cli.UsageError` otherwise."""
    if args.target == "toy":
        given = [f for f, v in (("--method", args.method), ("--policy-preset",
                 args.policy_preset), ("--data", args.data)) if v is not None]
        if given:
            raise cli.UsageError(f"{', '.join(given)}: --target toy trains its own MLP "
                                 "policy on its own demos; use --target pusht or kitchen")
    else:
        methods, _ = TARGET_METHODS[args.target]
        if args.method is not None and args.method not in methods:
            raise cli.UsageError(f"--method {args.method}: --target {args.target} takes one of "
                                 f"{', '.join(methods)}")
        if args.data is None:
            raise cli.UsageError(f"--target {args.target} needs --data (demos: `python -m "
                                 f"experiments.{args.target} collect --data FILE.npz`)")
    check_axes(args)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """CLI entry point (see module docstring); a user error is one line and exit status 2."""
    ap = parser()
    args = ap.parse_args(argv)
    return cli.user_errors_exit(ap.prog, lambda: _main(args))


def _main(args: argparse.Namespace) -> dict[str, Any]:
    check_args(args)
    if args.distributed:
        sharding.init_distributed()
    t_start, started = time.time(), time.monotonic()
    spec = SweepSpec(tuple(range(args.seeds)), tuple(args.grid), tuple(args.separate))
    run_dir = rundir.make_run_dir("sweep", f"{args.target}-{args.preset}", out=args.out,
                                  resume=args.resume)
    out = run_sweep(args, spec, run_dir, started=started)
    spec = out["spec"]
    if not out["complete"]:
        print(f"stopped at the --max-seconds budget; continue with: python -m experiments.sweep "
              f"... --resume --out {run_dir}")
        rundir.finish(run_dir, t0=t_start)
        return {"run_dir": run_dir, "table": None, **out}
    metrics = TARGET_METRICS[args.target]
    table = sweep_table(out["rows"], spec, metrics=(*metrics, "loss"))
    table.save(run_dir, "sweep")
    rundir.save_json(run_dir / "results.json", {k: v for k, v in out.items() if k != "spec"})
    rundir.save_csv(run_dir / "results.csv", out["rows"])
    series = {m: ([r[1][m].mean for r in table.rows], [r[1][m].std for r in table.rows])
              for m in metrics}
    plots.plot_sweep([r[0] for r in table.rows], series, run_dir / "sweep.png",
                     title=f"{args.target}: mean ± std over {len(spec.seeds)} seeds per "
                           "configuration")
    info = rundir.run_info(t_start, mesh=out["mesh"], n_points=len(out["rows"]),
                           timings=out["timings"])
    rundir.save_json(run_dir / "run_info.json", info)
    print(table.to_markdown())
    print(f"mesh {out['mesh']} on {info['devices']}; "
          + "; ".join(f"{_label(t['static'])}: {t['program_s']:.1f} s" for t in out["timings"]))
    rundir.finish(run_dir, t0=t_start)
    return {"run_dir": run_dir, "table": table, **out}


if __name__ == "__main__":
    main()
