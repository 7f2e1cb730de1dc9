"""Scripted-and-planned Push-T expert: greedy push primitives chosen by MJX look-ahead.

Each primitive lasts ``PRIM_STEPS`` = 22 control steps:
  * 14 approach steps along a collision-free path (retreat along the last push normal, out to a
    circle of radius 105 px around the block's centre of gravity, along that circle, then in
    along the chosen face normal to the pre-contact point);
  * 2 settle steps at the pre-contact point (clearance 4 px);
  * 6 push steps: the target moves along the inward face normal by ``gap + d`` in 4 steps, then
    holds for 2 (the PD agent catches up).
The candidate set is 18 contact points on the T's faces (top, ends, crossbar underside, stem
sides, stem bottom) x 3 push depths (4, 20, 60 px) = 54 pushes. All are simulated with the
MJX env itself (the agent starts at rest at the pre-contact point), scored by distance of the
block to the goal (centre of gravity and angle) minus a coverage bonus, and one is drawn among
the best ones (Gumbel noise scaled by the expected improvement: varied far from the goal,
greedy near it). Each episode draws a rotation weight (rotate-first or translate-first), so
demos push from different sides in different orders. Everything is pure JAX and vmaps over
episodes; ``collect`` jits one batch of episodes at a time.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from envs import pusht as P
from wpjax.xla import env_jit

PRIM_STEPS = 22
_APPROACH_A, _APPROACH_B, _SETTLE, _PUSH_MOVE, _PUSH_HOLD = 11, 3, 2, 4, 2
_GAP = 4.0
_R_SAFE = 105.0
_RETREAT = 25.0
_DEPTHS = (4.0, 20.0, 60.0)
_ARC_N = 8

# contact points (T frame, pixels) and outward normals
_CONTACTS = np.array(
    [
        [-45, 0, 0, -1], [-15, 0, 0, -1], [0, 0, 0, -1], [15, 0, 0, -1], [45, 0, 0, -1],
        [-60, 15, -1, 0], [60, 15, 1, 0],
        [-45, 30, 0, 1], [45, 30, 0, 1],
        [-15, 48, -1, 0], [-15, 60, -1, 0], [-15, 100, -1, 0],
        [15, 48, 1, 0], [15, 60, 1, 0], [15, 100, 1, 0],
        [-10, 120, 0, 1], [0, 120, 0, 1], [10, 120, 0, 1],
    ],
    dtype=np.float32,
)
_CANDS = np.array(
    [np.r_[c, d] for c in _CONTACTS for d in _DEPTHS], dtype=np.float32
)  # (48, 5): cx, cy, nx, ny, depth


def _wrap(a: jax.Array) -> jax.Array:
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


_GOAL_COG = np.asarray(P.pose_to_cog(jnp.asarray(P.GOAL_POSE)))


def cost(block_pose: jax.Array, w_rot: jax.Array) -> jax.Array:
    """Planner cost of a block pose (x, y, angle) (T origin): (3,), () -> ()."""
    cog = P.pose_to_cog(block_pose)
    d_pos = jnp.linalg.norm(cog[:2] - _GOAL_COG[:2])
    d_ang = jnp.abs(_wrap(block_pose[2] - P.GOAL_POSE[2]))
    cov = P._coverage(block_pose)
    near = (d_ang < 0.25) & (d_pos < 20.0)
    return d_pos / 10.0 + w_rot * d_ang / 0.1 - 20.0 * cov * near - 100.0 * (cov > 0.955)


def _push_targets(p0: jax.Array, n: jax.Array, depth: jax.Array) -> jax.Array:
    """(2,), (2,), () -> (6, 2) push targets from the pre-contact point along -n."""
    frac = jnp.concatenate(
        [jnp.arange(1, _PUSH_MOVE + 1) / _PUSH_MOVE, jnp.ones(_PUSH_HOLD)]
    ).astype(jnp.float32)
    return p0 - n * (_GAP + depth) * frac[:, None]


def _candidates(block_pose: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """World pre-contact points (C, 2), normals (C, 2), depths (C,) for the current pose."""
    c = jnp.asarray(_CANDS)
    rot = P._rot(block_pose[2])
    cw = block_pose[:2] + c[:, :2] @ rot.T
    nw = c[:, 2:4] @ rot.T
    p0 = cw + nw * (P.AGENT_RADIUS + _GAP)
    return p0, nw, c[:, 4]


def _resample(points: jax.Array, n: int) -> jax.Array:
    """Polyline (K, 2) -> n points spaced evenly by arc length, the last one at the end."""
    seg = jnp.linalg.norm(points[1:] - points[:-1], axis=-1)
    # strictly increasing abscissa for interp (zero-length segments get a tiny length)
    s = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg + 1e-4)])
    q = s[-1] * jnp.arange(1, n + 1, dtype=jnp.float32) / n
    return jnp.stack([jnp.interp(q, s, points[:, 0]), jnp.interp(q, s, points[:, 1])], -1)


def _approach(
    agent: jax.Array, n_prev: jax.Array, cog: jax.Array, p0: jax.Array, n: jax.Array
) -> jax.Array:
    """Approach targets (14, 2): retreat, out to the safe circle, along it, in to p0."""
    w1 = agent + n_prev * _RETREAT
    r1 = w1 - cog
    d1 = jnp.linalg.norm(r1)
    u1 = r1 / jnp.maximum(d1, 1e-3)
    w2 = jnp.where(d1 < _R_SAFE, cog + _R_SAFE * u1, w1)
    rel = p0 - cog
    b = rel @ n
    t = -b + jnp.sqrt(jnp.maximum(b * b - (rel @ rel - _R_SAFE**2), 0.0))
    e = p0 + jnp.maximum(t, 0.0) * n
    phi0 = jnp.arctan2(w2[1] - cog[1], w2[0] - cog[0])
    phi1 = jnp.arctan2(e[1] - cog[1], e[0] - cog[0])
    dphi = _wrap(phi1 - phi0)
    phis = phi0 + dphi * jnp.arange(_ARC_N, dtype=jnp.float32) / (_ARC_N - 1)
    radius = jnp.maximum(jnp.linalg.norm(w2 - cog), _R_SAFE)
    arc = cog + radius * jnp.stack([jnp.cos(phis), jnp.sin(phis)], -1)
    part_a = jnp.concatenate([agent[None], w1[None], w2[None], arc, e[None]])
    part_b = jnp.stack([e, p0])
    ta = _resample(part_a, _APPROACH_A)
    tb = _resample(part_b, _APPROACH_B)
    return jnp.concatenate([ta, tb])


def plan_primitive(
    env: P.PushT, phys: dict, n_prev: jax.Array, w_rot: jax.Array, *, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One primitive for the current physics state: -> targets (22, 2), chosen normal (2,)."""
    pose = P.cog_to_pose(phys["cog_pose"])
    p0, nw, depth = _candidates(pose)
    pushes = jax.vmap(_push_targets)(p0, nw, depth)  # (C, 6, 2)

    def sim(start: jax.Array, targets: jax.Array) -> jax.Array:
        ph = {
            "agent_pos": start,
            "agent_vel": jnp.zeros(2, jnp.float32),
            "cog_pose": phys["cog_pose"],
            "block_vel": jnp.zeros(3, jnp.float32),
        }
        ph, _ = jax.lax.scan(lambda p, a: (env.physics(p, a), None), ph, targets)
        return P.cog_to_pose(ph["cog_pose"])

    final = jax.vmap(sim)(p0, pushes)
    j = jax.vmap(cost, in_axes=(0, None))(final, w_rot)
    inside = jnp.all((p0 > 2.0) & (p0 < P.WINDOW - 2.0), -1)
    j = jnp.where(inside, j, jnp.inf)
    j_now = cost(pose, w_rot)
    j_best = jnp.min(j)
    temp = 0.25 * jnp.clip(j_now - j_best, 0.0, 4.0)
    score = j + temp * jax.random.gumbel(key, j.shape)
    i = jnp.argmin(jnp.where(inside, score, jnp.inf))
    targets = jnp.concatenate(
        [
            _approach(phys["agent_pos"], n_prev, phys["cog_pose"][:2], p0[i], nw[i]),
            jnp.repeat(p0[i][None], _SETTLE, 0),
            pushes[i],
        ]
    )
    return jnp.clip(targets, 0.0, P.WINDOW), nw[i]


_PLAN_ENVS: dict = {}


def _plan_env(env: P.PushT) -> P.PushT:
    """The env used for look-ahead: same scene, one Newton iteration (cheaper, nearly exact)."""
    k = (env.max_steps, env.legacy)
    if k not in _PLAN_ENVS:
        with jax.ensure_compile_time_eval():  # may be first called under jit
            _PLAN_ENVS[k] = P.PushT(
                max_steps=env.max_steps, legacy=env.legacy, solver_iterations=1
            )
    return _PLAN_ENVS[k]


def rollout(
    env: P.PushT, *, key: jax.Array, state5: jax.Array | None = None, n_prims: int | None = None
) -> dict:
    """One expert episode (vmap over keys): -> dict of per-step obs (T, 20), action (T, 2),
    state (T, 5), coverage (T,) after the action, with T = n_prims * 22 (>= max_steps)."""
    k_reset, k_w, k_plan = jax.random.split(key, 3)
    if state5 is None:
        state5 = P.sample_initial_state(key=k_reset)
    n_prims = n_prims or math.ceil(env.max_steps / PRIM_STEPS)
    st = env.reset_to_state(state5)
    plan_env = _plan_env(env)
    w_rot = jnp.where(jax.random.bernoulli(k_w), 3.0, 1.0)

    def prim(carry: tuple, k: jax.Array) -> tuple:
        st, n_prev = carry
        targets, n_new = plan_primitive(plan_env, st.pipeline_state, n_prev, w_rot, key=k)

        def one(s: P.State, a: jax.Array) -> tuple:
            s2 = env.step(s, a)
            return s2, (s.obs, a, s.info["state"], s2.info["coverage"])

        st, rec = jax.lax.scan(one, st, targets)
        return (st, n_new), rec

    keys = jax.random.split(k_plan, n_prims)
    _, (obs, act, state, cov) = jax.lax.scan(prim, (st, jnp.zeros(2, jnp.float32)), keys)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    return {
        "obs": flat(obs),
        "action": flat(act),
        "state": flat(state),
        "coverage": flat(cov),
        "w_rot": w_rot,
    }


_RUNNERS: dict = {}


def _runner(env: P.PushT, with_starts: bool):
    """Jitted vmapped rollout, cached per env (one compile per batch shape)."""
    k = (id(env), with_starts)
    if k not in _RUNNERS:
        if with_starts:
            f = jax.vmap(lambda key, s5: rollout(env, key=key, state5=s5))
        else:
            f = jax.vmap(lambda key: rollout(env, key=key))
        _RUNNERS[k] = (env, env_jit(f))
    return _RUNNERS[k][1]


def collect(
    n_episodes: int,
    *,
    key: jax.Array,
    batch: int = 32,
    extra_steps: int = 5,
    max_attempts: int | None = None,
    starts: np.ndarray | None = None,
    env: P.PushT | None = None,
    progress: bool = True,
) -> dict:
    """Successful expert demos in the ARCHITECTURE.md format: obs (N, 20), action (N, 2),
    episode_ends (E,), state (N, 5), meta (JSON str, with per-attempt ``success``).

    Episodes run in vmapped batches of ``batch`` (random starts as ``PushT.reset``, or the
    given ``starts`` (S, 5), legacy states, tried in order) until ``n_episodes`` succeeded.
    Each kept episode stops ``extra_steps`` after its first success (coverage > 0.95);
    failed episodes are dropped. Deterministic in ``key``. ``progress`` shows a tqdm bar.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if env is None:  # one default env per process, so repeated calls reuse the compilation
        env = _PLAN_ENVS.setdefault("default", P.PushT())
    if starts is not None:
        starts = np.asarray(starts, np.float32)
        if starts.ndim != 2 or starts.shape[1] != 5:
            raise ValueError(f"starts must have shape (S, 5) (5-d states), got {starts.shape}")
        max_attempts = min(max_attempts or len(starts), len(starts))
    max_attempts = max_attempts or 4 * n_episodes + batch
    run = _runner(env, starts is not None)
    obs, act, state, ends, success = [], [], [], [], []
    n_tried, n_ok, total, b = 0, 0, 0, 0
    bar = tqdm(total=n_episodes, desc="expert demos", unit="demo", disable=not progress,
               dynamic_ncols=True)
    while n_ok < n_episodes and n_tried < max_attempts:
        keys = jax.random.split(jax.random.fold_in(key, b), batch)
        if starts is None:
            out = jax.device_get(run(keys))
        else:
            idx = np.arange(b * batch, (b + 1) * batch) % len(starts)
            out = jax.device_get(run(keys, jnp.asarray(starts[idx])))
        b += 1
        for i in range(batch):
            if n_tried >= max_attempts or n_ok >= n_episodes:
                break
            n_tried += 1
            succ = out["coverage"][i, : env.max_steps] > P.SUCCESS_THRESHOLD
            success.append(bool(succ.any()))
            if not succ.any():
                continue
            length = min(int(np.argmax(succ)) + 1 + extra_steps, env.max_steps)
            obs.append(out["obs"][i, :length])
            act.append(out["action"][i, :length])
            state.append(out["state"][i, :length])
            total += length
            ends.append(total)
            n_ok += 1
            bar.update(1)
        bar.set_postfix(tried=n_tried)
    bar.close()
    if n_ok == 0:
        raise RuntimeError(f"the expert solved none of {n_tried} episodes")
    meta = {
        "env": "pusht-mjx",
        "env_version": 1,
        "expert": "envs.pusht_expert (greedy MJX look-ahead push primitives)",
        "key": np.asarray(jax.random.key_data(key) if _is_typed(key) else key).tolist(),
        "batch": batch,
        "n_tried": n_tried,
        "n_success": n_ok,
        "success": success,
        "extra_steps": extra_steps,
        "max_steps": env.max_steps,
        "starts": None if starts is None else "given",
        "obs": "9 DP keypoints (x, y) of the T + agent (x, y), pixels",
        "state": "agent x, y, block x, y, angle mod 2pi (original frame)",
    }
    return {
        "obs": np.concatenate(obs).astype(np.float32),
        "action": np.concatenate(act).astype(np.float32),
        "episode_ends": np.asarray(ends, np.int64),
        "state": np.concatenate(state).astype(np.float32),
        "meta": json.dumps(meta),
    }


def _is_typed(key: jax.Array) -> bool:
    return jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
