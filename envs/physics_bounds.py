"""How far the MJX envs' bodies pass their bounds under random and extreme actions.

Push-T: how deep the block reaches into the walls (`pusht.wall_penetration`), in our env and,
with ``--original``, in the original (gym-pusht, pymunk) from the same starts under the same
actions. Kitchen: how far the end effector leaves its workspace, how far each object joint
passes its range, and how deep the ee sphere sinks into a handle or lever (its deepest
contact). docs/pusht.md and docs/kitchen.md ("Physics bounds") report the measured figures.

    python -m envs.physics_bounds pusht --n-envs 256 --steps 300 --original
    python -m envs.physics_bounds kitchen --n-envs 256 --steps 280

Action kinds (`ACTION_KINDS`), one action per control step:
  random        uniform: a Push-T target anywhere in the 512 x 512 window, a kitchen velocity
                command in [-1, 1]^3;
  extreme       each component +-1e6 with a fair coin, drawn anew every step (the envs clip
                them: a Push-T target at a window corner, a kitchen command of +-1);
  extreme_hold  the same, each draw held for `HOLD_STEPS` steps.
Starts: the envs' own random starts (`reset`) from ``--seed``; the original Push-T gets the
same 5-d starts and the same actions clipped to its action space [0, 512].
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import kitchen as K
from envs import pusht as P

ACTION_KINDS = ("random", "extreme", "extreme_hold")
HOLD_STEPS = 10
EXTREME = 1e6
ENVS = ("pusht", "kitchen")
ACTION_SIZE = {"pusht": 2, "kitchen": 3}


def make_actions(env: str, kind: str, *, key: jax.Array, n_envs: int, n_steps: int) -> jax.Array:
    """Actions of one kind (`ACTION_KINDS`) for ``env`` ("pusht" or "kitchen"):
    -> (n_envs, n_steps, 2 or 3) float32."""
    if env not in ENVS:
        raise ValueError(f"env must be one of {ENVS}, got {env!r}")
    if kind not in ACTION_KINDS:
        raise ValueError(f"kind must be one of {ACTION_KINDS}, got {kind!r}")
    if n_envs < 1 or n_steps < 1:
        raise ValueError(f"n_envs and n_steps must be >= 1, got {n_envs} and {n_steps}")
    dim = ACTION_SIZE[env]
    if kind == "random":
        lo, hi = (0.0, P.WINDOW) if env == "pusht" else (-1.0, 1.0)
        return jax.random.uniform(key, (n_envs, n_steps, dim), minval=lo, maxval=hi)
    n_draws = n_steps if kind == "extreme" else -(-n_steps // HOLD_STEPS)
    sign = jax.random.rademacher(key, (n_envs, n_draws, dim), jnp.float32)
    if kind == "extreme_hold":
        sign = jnp.repeat(sign, HOLD_STEPS, axis=1)[:, :n_steps]
    return EXTREME * sign


# ----------------------------------------------------------------------------- Push-T
def pusht_starts(*, key: jax.Array, n_envs: int) -> np.ndarray:
    """The env's random starts (`PushT.reset` draw, before legacy placement): -> (n_envs, 5)."""
    keys = jax.random.split(key, n_envs)
    return np.asarray(jax.vmap(lambda k: P.sample_initial_state(key=k))(keys))


def pusht_wall_penetration(
    starts: np.ndarray, actions: np.ndarray, *, env: P.PushT | None = None
) -> np.ndarray:
    """Wall penetration (px) after every control step of our env from legacy ``starts``
    (n, 5) under ``actions`` (n, T, 2): -> (n, T)."""
    starts, actions = _check_rollout_args(starts, actions, 5, 2)
    run = _pusht_rollout(env or P.PushT())
    return np.asarray(run(jnp.asarray(starts), jnp.asarray(actions)))


@functools.lru_cache(maxsize=4)
def _pusht_rollout(env: P.PushT):
    """jit(vmap): (n, 5) starts, (n, T, 2) actions -> (n, T) wall penetration (one per env)."""

    def one(s5: jax.Array, acts: jax.Array) -> jax.Array:
        def f(st, a):
            st = env.step(st, a)
            return st, P.wall_penetration(P.cog_to_pose(st.pipeline_state["cog_pose"]))

        return jax.lax.scan(f, env.reset_to_state(s5, legacy=True), acts)[1]

    return jax.jit(jax.vmap(one))


def original_pusht_wall_penetration(starts: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The same as `pusht_wall_penetration` in the original (gym-pusht, pymunk; one env after
    the other, actions clipped to its action space [0, 512]): -> (n, T)."""
    starts, actions = _check_rollout_args(starts, actions, 5, 2)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            import gym_pusht  # noqa: F401
            import gymnasium
        except ImportError as e:
            raise ImportError("the original Push-T needs gym-pusht: pip install gym-pusht "
                              "(pulls pymunk, pygame, gymnasium)") from e
        env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
        poses = np.zeros((*actions.shape[:2], 3), np.float32)
        clipped = np.clip(actions.astype(np.float64), 0.0, P.WINDOW)
        for i, (s5, acts) in enumerate(zip(starts.astype(np.float64), clipped)):
            env.reset(options={"reset_to_state": s5})
            for t, a in enumerate(acts):
                env.step(a)
                poses[i, t] = [*env.block.position, env.block.angle]
        env.close()
    depth = jax.jit(jax.vmap(P.wall_penetration))(poses.reshape(-1, 3))
    return np.asarray(depth).reshape(actions.shape[:2])


def pusht_summary(depth: np.ndarray) -> dict[str, float]:
    """Statistics of a (n, T) wall penetration record (px)."""
    depth = np.asarray(depth)
    env_max = depth.max(axis=1)
    return {
        "max_px": float(depth.max()),
        "p99_env_max_px": float(np.percentile(env_max, 99)),
        "median_env_max_px": float(np.median(env_max)),
        "final_over_2px": int((depth[:, -1] > 2.0).sum()),
        "steps_over_2px": float((depth > 2.0).mean()),
    }


# ----------------------------------------------------------------------------- kitchen
def workspace_excess(ee_pos: jax.Array) -> jax.Array:
    """How far (m) the ee position is outside [WORKSPACE_LO, WORKSPACE_HI], 0 inside;
    (..., 3) -> (...)."""
    lo, hi = jnp.asarray(K.WORKSPACE_LO), jnp.asarray(K.WORKSPACE_HI)
    return jnp.maximum(jnp.max(jnp.maximum(lo - ee_pos, ee_pos - hi), axis=-1), 0.0)


def range_excess(obj_qpos: jax.Array, lo: np.ndarray, hi: np.ndarray) -> jax.Array:
    """How far each object joint is past its range [lo, hi] (rad or m), 0 inside;
    (..., 8) -> (..., 8)."""
    return jnp.maximum(jnp.maximum(lo - obj_qpos, obj_qpos - hi), 0.0)


def kitchen_excess(
    keys: jax.Array, actions: np.ndarray, *, env: K.KitchenEnv | None = None
) -> dict[str, np.ndarray]:
    """Bounds after every control step of the kitchen from ``reset(keys)`` (n keys) under
    ``actions`` (n, T, 3): {"ee" (n, T) m outside the workspace, "joints" (n, T, 8) past the
    ranges, "contact" (n, T) m of the ee's deepest contact penetration}."""
    actions = np.asarray(actions, np.float32)
    if actions.ndim != 3 or actions.shape[2] != 3 or len(keys) != len(actions):
        raise ValueError(f"actions must have shape (n keys, T, 3), got {actions.shape} "
                         f"for {len(keys)} keys")
    run = _kitchen_rollout(env or K.KitchenEnv())
    ee, joints, contact = jax.device_get(run(keys, jnp.asarray(actions)))
    return {"ee": ee, "joints": joints, "contact": contact}


@functools.lru_cache(maxsize=4)
def _kitchen_rollout(env: K.KitchenEnv):
    """jit(vmap): (n,) keys, (n, T, 3) actions -> (ee (n, T), joints (n, T, 8), contact (n, T))."""
    lo, hi = env.obj_range

    def one(key: jax.Array, acts: jax.Array):
        def f(st, a):
            st = env.step(st, a)
            q = st.pipeline_state.qpos
            sink = jnp.maximum(-jnp.min(st.pipeline_state._impl.contact.dist), 0.0)
            return st, (workspace_excess(q[:3]), range_excess(q[3:], lo, hi), sink)

        return jax.lax.scan(f, env.reset(key), acts)[1]

    return jax.jit(jax.vmap(one))


def kitchen_summary(excess: dict[str, np.ndarray]) -> dict[str, float]:
    """Statistics of a `kitchen_excess` record: mm for the ee, the joints' units per joint."""
    joints = excess["joints"]
    out = {
        "ee_max_mm": float(1000 * excess["ee"].max()),
        "contact_max_mm": float(1000 * excess["contact"].max()),
        "contact_p99_env_max_mm": float(1000 * np.percentile(excess["contact"].max(1), 99)),
        "envs_joint_over_0.01": int((joints.max(axis=(1, 2)) > 0.01).sum()),
    }
    out.update({f"{name}_max": float(v) for name, v in zip(K.OBJ_NAMES, joints.max(axis=(0, 1)))})
    return out


def _check_rollout_args(
    starts: np.ndarray, actions: np.ndarray, state_size: int, action_size: int
) -> tuple[np.ndarray, np.ndarray]:
    starts = np.asarray(starts, np.float32)
    actions = np.asarray(actions, np.float32)
    if starts.ndim != 2 or starts.shape[1] != state_size:
        raise ValueError(f"starts must have shape (n, {state_size}), got {starts.shape}")
    if actions.ndim != 3 or actions.shape[0] != len(starts) or actions.shape[2] != action_size:
        raise ValueError(f"actions must have shape ({len(starts)}, T, {action_size}) for "
                         f"{len(starts)} starts, got {actions.shape}")
    return starts, actions


# ----------------------------------------------------------------------------- CLI
def _table(rows: dict[str, dict[str, float]]) -> str:
    cols = list(next(iter(rows.values())))
    lines = ["| | " + " | ".join(cols) + " |", "| --- " * (len(cols) + 1) + "|"]
    for name, row in rows.items():
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in row.values()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m envs.physics_bounds",
        description="Measure how far the MJX envs' bodies pass their bounds (Push-T: block "
        "into the walls; kitchen: ee outside its workspace, joints past their ranges, ee into "
        "handles) under random and extreme actions; prints a Markdown table per action kind.")
    p.add_argument("env", choices=ENVS, help="which env to measure")
    p.add_argument("--n-envs", type=_positive, default=256,
                   help="parallel episodes per action kind (default 256)")
    p.add_argument("--steps", type=_positive, default=None,
                   help="control steps per episode (default: the episode length, 300 Push-T, "
                   "280 kitchen)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the starts and of the actions (default 0)")
    p.add_argument("--kinds", nargs="+", choices=ACTION_KINDS, default=list(ACTION_KINDS),
                   help="action kinds to run (default: all)")
    p.add_argument("--original", action="store_true",
                   help="Push-T only: also run the original (gym-pusht) on the same starts and "
                   "actions, one env after the other on one core (about 0.3 s per episode)")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, float]]:
    """Run the measurement, print the table, return {row name: statistics}."""
    args = build_parser().parse_args(argv)
    if args.original and args.env != "pusht":
        build_parser().error("--original: only Push-T has its original here")
    steps = args.steps or (P.MAX_STEPS if args.env == "pusht" else K.KitchenConfig().episode_length)
    k_start, k_act = jax.random.split(jax.random.PRNGKey(args.seed))
    rows: dict[str, dict[str, float]] = {}
    env_p = P.PushT() if args.env == "pusht" else None
    env_k = K.KitchenEnv() if args.env == "kitchen" else None
    starts = pusht_starts(key=k_start, n_envs=args.n_envs) if env_p else None
    for kind in args.kinds:
        k_kind = jax.random.fold_in(k_act, ACTION_KINDS.index(kind))
        acts = np.asarray(make_actions(args.env, kind, key=k_kind, n_envs=args.n_envs,
                                       n_steps=steps))
        t0 = time.perf_counter()
        if env_p is not None:
            rows[f"MJX, {kind}"] = pusht_summary(pusht_wall_penetration(starts, acts, env=env_p))
            if args.original:
                rows[f"original, {kind}"] = pusht_summary(
                    original_pusht_wall_penetration(starts, acts))
        else:
            keys = jax.random.split(k_start, args.n_envs)
            rows[f"MJX, {kind}"] = kitchen_summary(kitchen_excess(keys, acts, env=env_k))
        print(f"{kind}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    print(f"{args.env}: {args.n_envs} envs x {steps} steps, seed {args.seed}")
    print(_table(rows))
    return rows


if __name__ == "__main__":
    main()
