"""Scripted demonstrator for the MJX kitchen: a pure-JAX, vmappable state machine.

Each episode draws an ordered plan of 4 of the 7 tasks (Plackett-Luce over task popularity
weights, via Gumbel top-k) and human-like variation (travel/push speed, travel height, via
points on the approach path, pauses after each task, goal overshoot, action noise), all from
the episode key. The expert reads only the observation (ee position, object joints).

`collect(n_episodes, key=...)` returns the dataset dict of ARCHITECTURE.md (obs, action,
episode_ends, state, meta) with only the episodes that completed exactly their 4 planned tasks.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import kitchen as K
from wpjax.xla import env_jit

N_PLAN: int = 4
# phases of the state machine
LIFT, VIA, ABOVE, PRE, CONTACT, PUSH, RETREAT, PAUSE, DONE = range(9)
_PRESS = 0.006  # how far the contact target sits inside the handle surface (m)
_BACKOFF = 0.06  # pre-contact distance from the handle (m)
# per task: lead of the push target along the joint (rad or m) and stop tolerance (x threshold)
_LEAD = (0.3, 0.3, 0.03, 0.06, 0.3, 0.3, 0.05)
# direction in which each task's push drives its joint
_SIGN = (-1.0, -1.0, -1.0, 1.0, 1.0, -1.0, 1.0)


@dataclass(frozen=True)
class ExpertConfig:
    """Demonstrator distribution (frozen).

    The default task-order distribution (Plackett-Luce, `task_logits / temperature`) has an
    exact entropy of 2.956 bits over the 840 ordered 4-of-7 plans, so 566 demos have an
    empirical task-sequence entropy near the original demos' 2.96 bits (BeT's log2 metric).
    """

    # Plackett-Luce log-weights of the 7 tasks (relay-kitchen order) and their temperature
    task_logits: tuple[float, ...] = (0.6, -0.4, 0.3, 0.2, -0.2, 1.0, 0.8)
    temperature: float = 0.12
    travel_speed: tuple[float, float] = (0.7, 1.0)  # m/s, per episode uniform
    push_speed: tuple[float, float] = (0.3, 0.5)  # m/s
    z_travel: tuple[float, float] = (0.51, 0.56)  # travel height (m)
    via_offset: float = 0.10  # max xy offset of the approach via point (m)
    pause: tuple[int, int] = (0, 6)  # pause after each task (control steps), inclusive
    noise: tuple[float, float] = (0.01, 0.06)  # action noise std (action units)
    overshoot: float = 0.3  # push goal offset, fraction of the task threshold (uniform +-)
    gain: float = 15.0  # 1/s, P gain from position error to velocity
    timeout: int = 45  # steps before a stuck phase is abandoned
    extra_steps: int = 3  # steps kept after the 4th task's retreat

    @classmethod
    def quick(cls) -> ExpertConfig:
        """Preset for the 2-core CPU."""
        return cls()

    @classmethod
    def paper(cls) -> ExpertConfig:
        """Preset for paper-scale data (same distribution)."""
        return cls()

    def __post_init__(self) -> None:
        if len(self.task_logits) != K.N_TASKS:
            raise ValueError(
                f"task_logits must have {K.N_TASKS} entries, got {len(self.task_logits)}"
            )
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")


class ExpertState(NamedTuple):
    """Per-episode demonstrator state (all arrays; vmappable)."""

    plan: jax.Array  # (4,) int32 task ids
    k: jax.Array  # () int32 index of the current task in the plan (4 = done)
    phase: jax.Array  # () int32
    timer: jax.Array  # () int32 steps in the current phase
    travel_speed: jax.Array  # ()
    push_speed: jax.Array  # ()
    z_travel: jax.Array  # ()
    noise: jax.Array  # ()
    via: jax.Array  # (4, 3) via-point offsets
    goal_off: jax.Array  # (4,) push goal offsets (joint units)
    pauses: jax.Array  # (4,) int32
    key: jax.Array  # (2,) uint32


def sample_plan(config: ExpertConfig, *, key: jax.Array) -> jax.Array:
    """Random ordered plan: (4,) int32 distinct task ids (Plackett-Luce via Gumbel top-k)."""
    logits = jnp.asarray(config.task_logits, jnp.float32) / config.temperature
    g = jax.random.gumbel(key, (K.N_TASKS,))
    return jnp.argsort(-(logits + g))[:N_PLAN].astype(jnp.int32)


def plan_distribution(config: ExpertConfig) -> dict[tuple[int, ...], float]:
    """Exact probability of every ordered plan of 4 distinct tasks under `sample_plan` (840)."""
    w = np.exp(np.asarray(config.task_logits, np.float64) / config.temperature)
    w = w / w.max()
    out = {}
    for perm in itertools.permutations(range(K.N_TASKS), N_PLAN):
        p, rest = 1.0, w.sum()
        for i in perm:
            p *= w[i] / rest
            rest -= w[i]
        out[perm] = p
    return out


def plan_entropy(config: ExpertConfig, *, base: float = 2.0) -> float:
    """Exact entropy of the plan distribution (bits by default; the population value)."""
    p = np.asarray(list(plan_distribution(config).values()))
    p = p[p > 0]
    return float(-(p * np.log(p)).sum() / math.log(base))


def init_expert(
    config: ExpertConfig, *, key: jax.Array, plan: jax.Array | None = None
) -> ExpertState:
    """Fresh demonstrator state; `plan` (4,) overrides the sampled task order."""
    ks = jax.random.split(key, 10)
    if plan is None:
        plan = sample_plan(config, key=ks[0])
    plan = jnp.asarray(plan, jnp.int32)
    if plan.shape != (N_PLAN,):
        raise ValueError(f"plan must have shape ({N_PLAN},), got {plan.shape}")

    def u(k, lohi, shape=()):
        return jax.random.uniform(k, shape, minval=lohi[0], maxval=lohi[1])

    thr = jnp.asarray(K.THRESHOLDS, jnp.float32)[plan]
    via_xy = jax.random.uniform(ks[4], (N_PLAN, 2), minval=-1.0, maxval=1.0) * config.via_offset
    via_z = jax.random.uniform(ks[5], (N_PLAN, 1), minval=0.0, maxval=0.05)
    return ExpertState(
        plan=plan,
        k=jnp.zeros((), jnp.int32),
        phase=jnp.asarray(LIFT, jnp.int32),
        timer=jnp.zeros((), jnp.int32),
        travel_speed=u(ks[1], config.travel_speed),
        push_speed=u(ks[2], config.push_speed),
        z_travel=u(ks[3], config.z_travel),
        noise=u(ks[6], config.noise),
        via=jnp.concatenate([via_xy, via_z], -1),
        goal_off=u(ks[7], (-config.overshoot, config.overshoot), (N_PLAN,)) * thr,
        pauses=jax.random.randint(ks[8], (N_PLAN,), config.pause[0], config.pause[1] + 1),
        key=ks[9],
    )


def _rz(theta: jax.Array, v: tuple[float, float]) -> jax.Array:
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], jnp.zeros_like(theta)])


def contact_point(task: jax.Array, obj_qpos: jax.Array, theta: jax.Array):
    """Ee centre touching a task's handle at joint value theta.

    () int task, (8,) object joints, () theta -> (3,) point, (3,) unit backoff direction.
    """
    r = K.EE_RADIUS
    f = jnp.float32

    def knob(i):
        def fn():
            p = jnp.asarray(K.KNOB_PIVOTS[i], f)
            d, h = K.LEVER_HALF[0] + r - _PRESS, 0.06
            c, s = jnp.cos(theta), jnp.sin(theta)
            pt = p + jnp.stack([d * c + h * s, 0.0 * c, -d * s + h * c])
            return pt, jnp.stack([c, 0.0 * c, -s])

        return fn

    def light():
        p = jnp.asarray(K.LIGHT_POS, f)
        pt = p + jnp.stack([theta + K.LIGHT_HALF[0] + r - _PRESS, 0.0 * theta, 0.0 * theta])
        return pt, jnp.asarray([1.0, 0.0, 0.0], f)

    def slide():
        p = jnp.asarray(K.SLIDE_POS, f)
        x = theta + K.SLIDE_HANDLE[0] - K.HANDLE_HALF[0] - r + _PRESS
        pt = p + jnp.stack([x, 0.0 * theta + K.SLIDE_HANDLE[1], 0.0 * theta])
        return pt, jnp.asarray([-1.0, 0.0, 0.0], f)

    def door(pivot, handle):
        def fn():
            local = (handle[0], handle[1] + K.HANDLE_HALF[1] + r - _PRESS)
            pt = jnp.asarray(pivot, f) + _rz(theta, local)
            return pt, _rz(theta, (0.0, 1.0))

        return fn

    def kettle():
        p = jnp.asarray(K.KETTLE_POS, f)
        y = theta - K.KETTLE_HALF - r + _PRESS
        pt = p + jnp.stack([obj_qpos[6], y, 0.0 * theta])
        return pt, jnp.asarray([0.0, -1.0, 0.0], f)

    branches = [
        knob(0),
        knob(1),
        light,
        slide,
        door(K.HINGE_PIVOT, K.HINGE_HANDLE),
        door(K.MICRO_PIVOT, K.MICRO_HANDLE),
        kettle,
    ]
    return jax.lax.switch(task, branches)


# the joint (index into the 8 object joints) that each task's push drives
_DRIVE_JOINT = (0, 1, 2, 3, 4, 5, 7)
# observation columns holding qpos (ee position, object joints): the dataset's `state`
_QPOS_COLS = np.r_[0:3, 6 : 6 + K.N_OBJ]


def expert_act(
    config: ExpertConfig, es: ExpertState, obs: jax.Array, max_speed: float = 1.0
) -> tuple[jax.Array, ExpertState]:
    """One control step: ExpertState, (14+,) observation -> (3,) action in [-1, 1], ExpertState."""
    ee = obs[:3]
    q = obs[6 : 6 + K.N_OBJ]
    kk = jnp.minimum(es.k, N_PLAN - 1)
    task = es.plan[kk]
    j = jnp.asarray(_DRIVE_JOINT, jnp.int32)[task]
    theta = q[j]
    goal = jnp.asarray(K.GOAL_QPOS, jnp.float32)[j] + es.goal_off[kk]
    lead = jnp.asarray(_LEAD, jnp.float32)[task]
    sign = jnp.asarray(_SIGN, jnp.float32)[task]
    tol = 0.15 * jnp.asarray(K.THRESHOLDS, jnp.float32)[task]

    pc, back = contact_point(task, q, theta)
    pre = pc + back * _BACKOFF
    above = jnp.stack([pre[0], pre[1], es.z_travel])
    via = above + es.via[kk]
    theta_cmd = theta + jnp.clip(goal - theta, -lead, lead)
    push_pt, _ = contact_point(task, q, theta_cmd)
    retreat = pc + back * (_BACKOFF + 0.01)
    lift = jnp.stack([ee[0], ee[1], es.z_travel])

    targets = jnp.stack([lift, via, above, pre, pc, push_pt, retreat, ee, ee])
    phase = es.phase
    target = targets[phase]
    err = target - ee
    dist = jnp.linalg.norm(err)
    reached = jnp.stack(
        [
            jnp.abs(ee[2] - es.z_travel) < 0.04,
            dist < 0.05,
            dist < 0.03,
            dist < 0.012,
            dist < 0.01,
            (goal - theta) * sign < tol,
            dist < 0.02,
            es.timer >= es.pauses[kk],
            jnp.asarray(False),
        ]
    )[phase]
    slow = (phase >= CONTACT) & (phase <= RETREAT)
    speed = jnp.where(slow, es.push_speed, es.travel_speed)
    speed = jnp.where(phase == PRE, 0.8 * es.travel_speed, speed)
    v = config.gain * err
    n = jnp.linalg.norm(v)
    v = v * jnp.minimum(1.0, speed / jnp.maximum(n, 1e-6))
    key, sub = jax.random.split(es.key)
    noise = es.noise * jax.random.normal(sub, (3,))
    act = jnp.where(phase == DONE, 0.0, v / max_speed + noise)
    act = jnp.clip(act, -1.0, 1.0)

    advance = (reached | (es.timer >= config.timeout)) & (phase != DONE)
    nxt = jnp.where(phase == PAUSE, LIFT, phase + 1)
    k_new = jnp.where(advance & (phase == PAUSE), es.k + 1, es.k)
    nxt = jnp.where(k_new >= N_PLAN, DONE, nxt)
    new_phase = jnp.where(advance, nxt, phase).astype(jnp.int32)
    timer = jnp.where(advance, 0, es.timer + 1).astype(jnp.int32)
    return act.astype(jnp.float32), es._replace(k=k_new, phase=new_phase, timer=timer, key=key)


def rollout(
    env: K.KitchenEnv,
    config: ExpertConfig,
    *,
    key: jax.Array,
    plan: jax.Array | None = None,
    n_steps: int | None = None,
):
    """One expert episode (unbatched; vmap over keys).

    -> obs (T, D), action (T, 3), info per step (leading T), plan (4,), phase (T,).
    """
    k_env, k_exp = jax.random.split(key)
    state = env.reset(k_env)
    es = init_expert(config, key=k_exp, plan=plan)
    n_steps = n_steps or env.config.episode_length

    def body(carry, _):
        s, e = carry
        a, e2 = expert_act(config, e, s.obs, env.config.max_speed)
        s2 = env.step(s, a)
        return (s2, e2), (s.obs, a, e.phase, s2.info)

    (_, es_end), (obs, act, phase, info) = jax.lax.scan(body, (state, es), None, length=n_steps)
    return obs, act, info, es.plan, phase


@functools.lru_cache(maxsize=8)
def _runner(env_config: K.KitchenConfig, config: ExpertConfig):
    """Cached jit(vmap(rollout)) over (B,2) keys and (B,4) plans, with its env."""
    env = K.KitchenEnv(env_config)
    run = env_jit(jax.vmap(lambda k, p: rollout(env, config, key=k, plan=p)))
    return env, run


def collect(
    n_episodes: int = 566,
    *,
    key: jax.Array,
    env_config: K.KitchenConfig | None = None,
    config: ExpertConfig | None = None,
    plans: np.ndarray | None = None,
    batch: int = 128,
    progress: bool = False,
) -> dict:
    """Demo dataset (ARCHITECTURE.md): obs (N,14), action (N,3), episode_ends (E,), state, meta.

    Runs episodes in vmapped batches until `n_episodes` succeeded (exactly the 4 planned tasks,
    in plan order); each episode is cut `extra_steps` after the expert finished its plan.
    `plans` (P, 4) fixes the task order of attempt i to plans[i % P] instead of sampling it.
    `progress` shows a tqdm bar of kept episodes.
    """
    if int(n_episodes) < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if int(batch) < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    config = config or ExpertConfig()
    env, run = _runner(env_config or K.KitchenConfig(), config)
    if plans is not None:
        plans = np.asarray(plans, np.int32)
        if plans.ndim != 2 or plans.shape[1] != N_PLAN or len(plans) == 0:
            raise ValueError(f"plans must have shape (P, {N_PLAN}), got {plans.shape}")
    obs_l, act_l, ends, orders = [], [], [], []
    n_tried, total = 0, 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(n_episodes), desc="kitchen expert", unit="demo", dynamic_ncols=True)
    while len(ends) < n_episodes:
        key, k_run, k_plan = jax.random.split(key, 3)
        if plans is None:
            batch_plans = jax.vmap(lambda k: sample_plan(config, key=k))(
                jax.random.split(k_plan, batch)
            )
        else:
            batch_plans = plans[(n_tried + np.arange(batch)) % len(plans)]
        out = run(jax.random.split(k_run, batch), jnp.asarray(batch_plans))
        obs, act, info, plan, phase = jax.device_get(out)
        for b in range(batch):
            n_tried += 1
            order = info["task_order"][b, -1]
            if info["n_done"][b, -1] != N_PLAN or not np.array_equal(order[:N_PLAN], plan[b]):
                continue
            done_steps = np.nonzero(phase[b] == DONE)[0]
            t_end = obs.shape[1] if len(done_steps) == 0 else done_steps[0] + config.extra_steps
            t_end = int(min(t_end, obs.shape[1]))
            if info["n_done"][b, t_end - 1] != N_PLAN:
                continue
            obs_l.append(obs[b, :t_end])
            act_l.append(act[b, :t_end])
            total += t_end
            ends.append(total)
            orders.append([int(i) for i in plan[b]])
            if len(ends) == n_episodes:
                break
        if bar is not None:
            bar.update(len(ends) - bar.n)
    if bar is not None:
        bar.close()
    meta = {
        "env": "mjx_kitchen",
        "version": 1,
        "expert": "kitchen_expert.scripted_v2",
        "n_tried": n_tried,
        "success_rate": len(ends) / n_tried,
        "task_names": list(K.TASKS),
        "task_orders": orders,
        "env_config": asdict(env.config),
        "expert_config": asdict(config),
    }
    return {
        "obs": np.concatenate(obs_l).astype(np.float32),
        "action": np.concatenate(act_l).astype(np.float32),
        "episode_ends": np.asarray(ends, np.int64),
        "state": np.concatenate([o[:, _QPOS_COLS] for o in obs_l]).astype(np.float32),
        "meta": json.dumps(meta),
    }


def demo_entropy(dataset: dict, *, base: float = 2.0) -> float:
    """Task-sequence entropy of a collected dataset's task orders, in BITS by default.

    Bits (log2) is the base of BeT's `compute_task_entropy` and so of the papers' 2.96;
    pass `base=math.e` for nats.
    """
    orders = json.loads(str(dataset["meta"]))["task_orders"]
    return K.task_sequence_entropy(orders, base=base)
