"""Policy evaluation in many parallel brax/MJX environments: one jitted program per rollout.

`rollout` resets `n_envs` environments (vmap), keeps an observation-history buffer of
`policy.obs_horizon` steps (filled at reset by repeating the first observation, as Diffusion
Policy's `MultiStepWrapper`), calls the UNBATCHED `policy.act(params, obs_history, key=k)`
(vmapped here) every `policy.action_horizon` control steps and executes the returned chunk
step by step. Everything runs inside one `jax.jit` of a nested `lax.scan` (outer: action
chunks, inner: the steps of one chunk). An environment that reports `done` (or reaches
`max_steps`) is frozen: its state, observation history and statistics stop changing. Policy
calls and env steps run under the name scopes `policy` and `env`, so that a profile of the
program (`experiments/bench/profile_eval.py`) can tell their kernels apart.

Records hold per-episode statistics (max reward, final reward, success-ever, length) plus the
info traces / final info values the caller asks for by key. `make_rollout` builds and jits the
program once; `rollout` and `rollout_seeds` (the same program vmapped over a leading seed axis
of the parameters) build it for one call. A caller that evaluates the same settings many
times keeps `make_rollout`'s function: each call of `rollout` compiles anew.

An env says what its evaluation needs through `env.eval_spec` (an `EvalSpec`: episode length,
success key, the final-state info its metrics read, and the metrics): `max_steps`,
`success_key` and `final_info_keys` default to it, so that
`rollout_seeds(env, policy, params, n_envs=..., key=...)` evaluates any of our envs as its
task is scored, and `env.eval_spec.metrics(records)` gives that score.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from wpjax.xla import env_jit

PyTree = Any


@struct.dataclass
class Records:
    """Per-episode records (frozen pytree); leading dims (n_envs,) or (n_seeds, n_envs).

    Fields:
      max_reward:   (..., n_envs) float32, max per-step reward over the episode (Push-T score).
      final_reward: (..., n_envs) float32, reward of the last executed step.
      success:      (..., n_envs) bool, `info[success_key]` was true at any executed step.
      length:       (..., n_envs) int32, control steps executed (up to and including `done`).
      done:         (..., n_envs) bool, the env reported `done` before `max_steps` ran out.
      traces:       {key: (..., n_envs, max_steps, *shape)} per-step `info[key]` (after each
                    step; frozen values repeat once the env is done).
      final_info:   {key: (..., n_envs, *shape)} `info[key]` of the final (frozen) state, e.g.
                    kitchen's ordered completed tasks.
      states:       pytree of (..., n_record, max_steps + 1, ...) = `record_fn(state)` for the
                    first `n_record` envs, index 0 is the reset state; None when not asked.
    """

    max_reward: jax.Array
    final_reward: jax.Array
    success: jax.Array
    length: jax.Array
    done: jax.Array
    traces: dict[str, jax.Array] = struct.field(default_factory=dict)
    final_info: dict[str, jax.Array] = struct.field(default_factory=dict)
    states: Any = None

    def summary(self) -> dict[str, float]:
        """Scalar means over all episodes (all leading axes): score, success rate, length."""
        return {
            "mean_max_reward": float(jnp.mean(self.max_reward)),
            "mean_final_reward": float(jnp.mean(self.final_reward)),
            "success_rate": float(jnp.mean(self.success.astype(jnp.float32))),
            "mean_length": float(jnp.mean(self.length.astype(jnp.float32))),
            "n_episodes": int(np.prod(self.max_reward.shape)),
        }


def reward_metrics(records: Records) -> dict[str, jax.Array]:
    """{'score': mean over the last (env) axis of each episode's max reward, 'success': the
    success rate over it}, each of the records' leading shape without that axis (jittable)."""
    return {"score": jnp.mean(records.max_reward, axis=-1),
            "success": jnp.mean(records.success.astype(jnp.float32), axis=-1)}


@dataclasses.dataclass(frozen=True)
class EvalSpec:
    """What evaluating a policy on an env needs from the env (`env.eval_spec`).

    Fields:
      episode_length:  control steps of one episode (the rollouts' default `max_steps`).
      success_key:     the `state.info` key that is true while an episode has succeeded
                       (None: the env's episodes have no success; `Records.success` is then
                       all false).
      final_info_keys: `state.info` keys of the final states its metrics read.
      metrics:         Records (leading axes (..., n_envs)) -> {name: (...) array}: the env's
                       metrics over the env axis, jittable (default `reward_metrics`).
    """

    episode_length: int
    success_key: str | None = "success"
    final_info_keys: tuple[str, ...] = ()
    metrics: Callable[[Records], dict[str, jax.Array]] = reward_metrics

    def __post_init__(self) -> None:
        if not isinstance(self.episode_length, int | np.integer) or self.episode_length < 1:
            raise ValueError(f"episode_length must be an int >= 1, got {self.episode_length!r}")
        if not isinstance(self.final_info_keys, tuple):
            raise TypeError(f"final_info_keys must be a tuple of str, got "
                            f"{type(self.final_info_keys).__name__}")


class _FromEnv:
    """The default of an option that the env's `eval_spec` gives (`FROM_ENV`)."""

    def __repr__(self) -> str:
        return "FROM_ENV"


FROM_ENV: Any = _FromEnv()
"""`make_rollout`'s default for `success_key` and `final_info_keys`: the env's `eval_spec`'s
(without one: "success" and ())."""


def eval_spec(env: Any) -> EvalSpec | None:
    """`env.eval_spec` (an `EvalSpec`), or None for an env that has none."""
    spec = getattr(env, "eval_spec", None)
    if spec is not None and not isinstance(spec, EvalSpec):
        raise TypeError(f"env.eval_spec must be a wpjax.evaluate.EvalSpec, got "
                        f"{type(spec).__name__}")
    return spec


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static settings of one compiled rollout program (see `make_rollout`)."""

    n_envs: int
    max_steps: int
    info_keys: tuple[str, ...] = ()
    final_info_keys: tuple[str, ...] = ()
    success_key: str | None = "success"
    n_record: int = 0


def _check_policy(policy: Any) -> tuple[int, int]:
    for attr in ("act", "obs_horizon", "action_horizon"):
        if not hasattr(policy, attr):
            raise TypeError(
                f"policy must follow the Policy interface (act, obs_horizon, action_horizon); "
                f"it has no attribute {attr!r}"
            )
    to, ha = int(policy.obs_horizon), int(policy.action_horizon)
    if to < 1:
        raise ValueError(f"policy.obs_horizon must be >= 1, got {to}")
    if ha < 1:
        raise ValueError(f"policy.action_horizon must be >= 1, got {ha}")
    return to, ha


def _resolve_max_steps(env: Any, max_steps: int | None) -> int:
    if max_steps is None:
        spec = eval_spec(env)
        if spec is not None:
            return int(spec.episode_length)
        for attr in ("max_steps", "episode_length"):
            v = getattr(env, attr, None)
            if isinstance(v, int | np.integer) and v > 0:
                return int(v)
        raise ValueError(
            "max_steps must be given (the env has no eval_spec and no positive int attribute "
            "max_steps / episode_length)"
        )
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return int(max_steps)


def _where_tree(mask: jax.Array, new: PyTree, old: PyTree) -> PyTree:
    """Per-env select: mask (n_envs,) picks `new` leaves where true, else `old`."""

    def sel(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree.map(sel, new, old)


def _constrain(x: PyTree, mesh: Mesh | None, env_axis: str) -> PyTree:
    """Shard the leading (env) axis of every leaf over `mesh[env_axis]` (no-op without mesh)."""
    if mesh is None:
        return x
    return jax.tree.map(
        lambda a: jax.lax.with_sharding_constraint(a, NamedSharding(mesh, P(env_axis))), x
    )


def _rollout_fn(
    env: Any,
    policy: Any,
    cfg: RolloutConfig,
    record_fn: Callable[[Any], PyTree],
    mesh: Mesh | None,
    env_axis: str,
) -> Callable[..., Records]:
    """Build the pure (params, key, init_state|None) -> Records function (not jitted)."""
    to, ha = _check_policy(policy)
    n_envs, max_steps = cfg.n_envs, cfg.max_steps
    n_chunks = -(-max_steps // ha)

    v_reset = jax.vmap(env.reset)
    v_step = jax.vmap(env.step)

    def run(params: PyTree, key: jax.Array, init_state: Any = None) -> Records:
        reset_key, act_key = jax.random.split(key)
        if init_state is None:
            reset_keys = _constrain(jax.random.split(reset_key, n_envs), mesh, env_axis)
            state0 = v_reset(reset_keys)
        else:
            state0 = init_state
        state0 = _constrain(state0, mesh, env_axis)
        needed = [("info_keys", k) for k in cfg.info_keys]
        needed += [("final_info_keys", k) for k in cfg.final_info_keys]
        if cfg.success_key is not None:
            needed.append(("success_key", cfg.success_key))
        for arg, k in needed:
            if k not in state0.info:
                raise ValueError(
                    f"{arg}: {k!r} is not in the env's state.info (keys: {sorted(state0.info)})"
                )
        obs0 = jnp.asarray(state0.obs)
        if obs0.ndim != 2 or obs0.shape[0] != n_envs:
            raise ValueError(
                f"env observations must be flat vectors: expected state.obs of shape "
                f"(n_envs={n_envs}, obs_dim), got {tuple(obs0.shape)}"
            )
        hist0 = jnp.repeat(obs0[:, None, :], to, axis=1)  # (n_envs, To, obs_dim)
        act_v = jax.vmap(lambda o, k: policy.act(params, o, key=k))

        def rec(state):
            if cfg.n_record == 0:
                return None
            first = jax.tree.map(lambda a: a[: cfg.n_record], state)
            return jax.vmap(record_fn)(first)

        zeros_f = jnp.zeros((n_envs,), jnp.float32)
        carry0 = dict(
            state=state0,
            hist=hist0,
            finished=jnp.zeros((n_envs,), bool),
            done=jnp.zeros((n_envs,), bool),
            max_r=jnp.full((n_envs,), -jnp.inf, jnp.float32),
            final_r=zeros_f,
            success=jnp.zeros((n_envs,), bool),
            length=jnp.zeros((n_envs,), jnp.int32),
        )

        def env_step(carry, xs):
            t, action = xs  # t scalar int32, action (n_envs, A)
            state = carry["state"]
            active = (~carry["finished"]) & (t < max_steps)
            with jax.named_scope("env"):
                new = v_step(state, action)
            state = _where_tree(active, new, state)
            reward = jnp.asarray(new.reward, jnp.float32)
            new_obs = jnp.asarray(state.obs)
            hist = jnp.concatenate([carry["hist"][:, 1:], new_obs[:, None]], axis=1)
            hist = jnp.where(active[:, None, None], hist, carry["hist"])
            done_now = jnp.asarray(new.done) > 0
            if cfg.success_key is not None:
                succ_now = jnp.asarray(new.info[cfg.success_key]) > 0
            else:
                succ_now = jnp.zeros((n_envs,), bool)
            out = dict(
                state=state,
                hist=hist,
                finished=carry["finished"] | (active & (done_now | (t + 1 >= max_steps))),
                done=carry["done"] | (active & done_now),
                max_r=jnp.where(active, jnp.maximum(carry["max_r"], reward), carry["max_r"]),
                final_r=jnp.where(active, reward, carry["final_r"]),
                success=carry["success"] | (active & succ_now),
                length=carry["length"] + active.astype(jnp.int32),
            )
            trace = {k: state.info[k] for k in cfg.info_keys}
            return out, (trace, rec(state))

        def chunk(carry, c):
            k = jax.random.fold_in(act_key, c)
            keys = _constrain(jax.random.split(k, n_envs), mesh, env_axis)
            with jax.named_scope("policy"):
                acts = act_v(carry["hist"], keys)  # (n_envs, >=Ha, A)
            if acts.ndim != 3 or acts.shape[1] < ha:
                raise ValueError(
                    f"policy.act must return (n_action_steps >= action_horizon={ha}, action_dim), "
                    f"got per-env shape {tuple(acts.shape[1:])}"
                )
            acts = jnp.swapaxes(acts[:, :ha], 0, 1)  # (Ha, n_envs, A)
            ts = c * ha + jnp.arange(ha, dtype=jnp.int32)
            return jax.lax.scan(env_step, carry, (ts, acts))

        carry, (traces, states) = jax.lax.scan(
            chunk, carry0, jnp.arange(n_chunks, dtype=jnp.int32)
        )

        def steps_first(a):  # (n_chunks, Ha, n, ...) -> (n, max_steps, ...)
            a = a.reshape((n_chunks * ha,) + a.shape[2:])[:max_steps]
            return jnp.moveaxis(a, 0, 1)

        traces = jax.tree.map(steps_first, traces)
        if cfg.n_record:
            states = jax.tree.map(steps_first, states)
            states = jax.tree.map(
                lambda s0, s: jnp.concatenate([s0[:, None], s], axis=1), rec(state0), states
            )
        final = carry["state"]
        return Records(
            max_reward=carry["max_r"],
            final_reward=carry["final_r"],
            success=carry["success"],
            length=carry["length"],
            done=carry["done"],
            traces=traces,
            final_info={k: final.info[k] for k in cfg.final_info_keys},
            states=states,
        )

    return run


def _default_record(state: Any) -> jax.Array:
    return state.obs


def make_rollout(
    env: Any,
    policy: Any,
    *,
    n_envs: int,
    max_steps: int | None = None,
    info_keys: Sequence[str] = (),
    final_info_keys: Sequence[str] = FROM_ENV,
    success_key: str | None = FROM_ENV,
    record_states: int = 0,
    record_fn: Callable[[Any], PyTree] | None = None,
    n_seeds: int | None = None,
    mesh: Mesh | None = None,
    env_axis: str = "env",
    seed_axis: str | None = None,
) -> Callable[..., Records]:
    """Jitted `(params, key, init_state=None) -> Records`; params (n_seeds, ...) if n_seeds.

    `max_steps`, `success_key` and `final_info_keys` default to the env's `eval_spec` (its
    episode length, success key and the final-state keys its metrics read; an env without
    one: its `max_steps` / `episode_length` attribute, "success" and ()).
    `init_state`: optional batched brax State (n_envs leading) to start from instead of reset
    (e.g. a fixed set of test starts). With `n_seeds`, params and init_state-free keys carry a
    leading seed axis: `key` is split into one key per seed. With `mesh`, the env axis is sharded
    over `mesh[env_axis]` (and the seed axis over `mesh[seed_axis]` when given).
    """
    if not isinstance(n_envs, int | np.integer) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive int, got {n_envs!r}")
    if not 0 <= record_states <= n_envs:
        raise ValueError(f"record_states must be in [0, n_envs={n_envs}], got {record_states}")
    if mesh is not None:
        if env_axis not in mesh.shape:
            raise ValueError(f"env_axis {env_axis!r} is not an axis of mesh {dict(mesh.shape)}")
        if n_envs % mesh.shape[env_axis]:
            raise ValueError(
                f"n_envs={n_envs} must be a multiple of mesh[{env_axis!r}]={mesh.shape[env_axis]}"
            )
        if seed_axis is not None and seed_axis not in mesh.shape:
            raise ValueError(f"seed_axis {seed_axis!r} is not an axis of mesh {dict(mesh.shape)}")
    spec = eval_spec(env)
    if success_key is FROM_ENV:
        success_key = spec.success_key if spec is not None else "success"
    if final_info_keys is FROM_ENV:
        final_info_keys = spec.final_info_keys if spec is not None else ()
    cfg = RolloutConfig(
        n_envs=int(n_envs),
        max_steps=_resolve_max_steps(env, max_steps),
        info_keys=tuple(info_keys),
        final_info_keys=tuple(final_info_keys),
        success_key=success_key,
        n_record=int(record_states),
    )
    run = _rollout_fn(env, policy, cfg, record_fn or _default_record, mesh, env_axis)
    if n_seeds is None:
        return env_jit(run)
    if n_seeds < 1:
        raise ValueError(f"n_seeds must be >= 1, got {n_seeds}")
    spmd = seed_axis if mesh is not None else None

    def run_seeds(params_stacked: PyTree, key: jax.Array, init_state: Any = None) -> Records:
        leaves = jax.tree.leaves(params_stacked)
        bad = [tuple(x.shape) for x in leaves if x.ndim < 1 or x.shape[0] != n_seeds]
        if bad:
            raise ValueError(
                f"params_stacked leaves must have a leading seed axis of size n_seeds={n_seeds}, "
                f"got leaf shapes like {bad[0]}"
            )
        keys = jax.random.split(key, n_seeds)
        return jax.vmap(run, in_axes=(0, 0, None), spmd_axis_name=spmd)(
            params_stacked, keys, init_state
        )

    return env_jit(run_seeds)


_SEED_OPTIONS = ("n_seeds", "seed_axis")


def rollout(
    env: Any,
    policy: Any,
    params: PyTree,
    *,
    key: jax.Array,
    init_state: Any = None,
    **options: Any,
) -> Records:
    """Evaluate `policy` with `params` once -> Records with (n_envs,) fields.

    `options` are `make_rollout`'s keywords (`n_envs` is required; `max_steps`, `info_keys`,
    `final_info_keys`, `success_key`, `record_states`, `record_fn`, `mesh`, `env_axis`; the
    env's `eval_spec` gives the defaults of `max_steps`, `success_key` and
    `final_info_keys`): the same as `make_rollout(env, policy, **options)(params, key,
    init_state)`, which compiles the program for this call. A caller that evaluates the same
    settings more than once keeps `make_rollout`'s function and calls it instead. Same key,
    same numbers.
    """
    given = [k for k in _SEED_OPTIONS if k in options]
    if given:
        raise TypeError(f"rollout: {given} belong to rollout_seeds (params with a seed axis)")
    return make_rollout(env, policy, **options)(params, key, init_state)


def rollout_seeds(
    env: Any,
    policy: Any,
    params_stacked: PyTree,
    *,
    key: jax.Array,
    init_state: Any = None,
    **options: Any,
) -> Records:
    """`rollout` vmapped over the leading seed axis of params -> Records of (n_seeds, n_envs).

    `options` as `rollout`'s, plus `seed_axis` (with `mesh`: shard the seeds over it); the
    number of seeds is the leading axis of `params_stacked`. Seed i uses
    `jax.random.split(key, n_seeds)[i]`, so the result equals
    `rollout(..., params[i], key=split(key, n_seeds)[i])` for each i. A given `init_state`
    (n_envs leading) is shared by all seeds.
    """
    if "n_seeds" in options:
        raise TypeError("rollout_seeds: n_seeds is the leading axis of params_stacked; "
                        "do not pass it")
    leaves = jax.tree.leaves(params_stacked)
    if not leaves or leaves[0].ndim < 1:
        raise ValueError("params_stacked must be a pytree of arrays with a leading seed axis")
    n_seeds = int(leaves[0].shape[0])
    return make_rollout(env, policy, n_seeds=n_seeds, **options)(params_stacked, key, init_state)
