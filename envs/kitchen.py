"""MJX kitchen: a primitive-geom re-creation of the relay (Franka) kitchen, 7 articulated tasks.

NOT the Franka kitchen: a sphere end effector on 3 slide joints (velocity servos) operates seven
objects through contact with their handles/levers (the only collision geoms, explicit pairs,
frictionless). Task ids follow the relay-kitchen order: 0 bottom burner, 1 top burner,
2 light switch, 3 slide cabinet, 4 hinge cabinet, 5 microwave, 6 kettle. See docs/kitchen.md.

Observation (14): ee position (3), ee velocity (3), object joints (8):
[bottom knob, top knob, light slide, slide cabinet, hinge door, microwave door, kettle dx, dy]
(goal-masked as in BeT; `include_goal=True` appends the 8 goal values, the analogue of obs[30:60]).
Action (3): end-effector velocity command in [-1, 1] (scaled by `max_speed` m/s), clipped, then
limited so that the ee ends every control step inside the workspace (`WORKSPACE_LO/HI`).
Object joints are held inside their ranges after every physics step (see `KitchenEnv.step`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

# The relay-kitchen tasks (index = task id), BeT's one-letter codes and the task-order
# metrics live in envs/kitchen_tasks.py; these names stay importable from here.
from envs import kitchen_tasks
from envs.kitchen_tasks import (  # noqa: F401 - re-exported for `K.TASKS`, `K.order_string`, ...
    N_TASKS,
    TASK_LETTERS,
    TASKS,
    order_string,
    task_sequence_entropy,
)
from wpjax.evaluate import EvalSpec

N_OBJ: int = 8  # object joints
EE_RADIUS: float = 0.035
OBJ_NAMES: tuple[str, ...] = (
    "bottom_knob",
    "top_knob",
    "light",
    "slide",
    "hinge",
    "microwave",
    "kettle_x",
    "kettle_y",
)
# object joint indices of each task (kettle has two)
TASK_JOINTS: tuple[tuple[int, ...], ...] = ((0,), (1,), (2,), (3,), (4,), (5,), (6, 7))
# goal of each object joint (radians for hinges, metres for slides)
GOAL_QPOS: tuple[float, ...] = (-0.88, -0.92, -0.10, 0.30, 1.45, -0.75, 0.0, 0.25)
# original relay-kitchen distance init -> goal per task; BONUS_THRESH 0.3 is scaled by ours/orig
_ORIG_DIST = (0.88, 0.92, 0.69, 0.37, 1.45, 0.75, 0.41)
_OUR_DIST = (0.88, 0.92, 0.10, 0.30, 1.45, 0.75, 0.25)
THRESHOLDS: tuple[float, ...] = tuple(0.3 * o / r for o, r in zip(_OUR_DIST, _ORIG_DIST))

# ---- geometry (world frame: x right, y away from the robot, z up) ------------------------------
KNOB_PIVOTS = ((-0.35, -0.18, 0.22), (-0.10, -0.18, 0.22))
LEVER_HALF = (0.01, 0.012, 0.045)  # lever box half sizes; lever spans z in [0, 0.09] of the knob
LIGHT_POS = (0.20, -0.18, 0.22)
LIGHT_HALF = (0.012, 0.012, 0.03)
SLIDE_POS = (-0.40, 0.0, 0.70)  # slide cabinet door centre
SLIDE_HANDLE = (-0.12, -0.04, 0.0)  # handle centre in door frame
HINGE_PIVOT = (0.60, 0.0, 0.70)
HINGE_HANDLE = (-0.22, -0.05, 0.0)
MICRO_PIVOT = (-0.62, 0.0, 0.18)
MICRO_HANDLE = (0.20, -0.05, 0.0)
HANDLE_HALF = (0.01, 0.01, 0.06)
KETTLE_POS = (-0.20, 0.0, 0.40)
KETTLE_HALF = 0.06
WORKSPACE_LO = (-0.65, -0.35, 0.05)
WORKSPACE_HI = (0.65, 0.35, 0.95)
EE_HOME = (0.0, -0.22, 0.45)
EE_MASS = 2.0  # kg, the ee body on its 3 slide joints
EE_KV = 40.0  # N s/m, gain of the ee's velocity servos


@dataclass(frozen=True)
class KitchenConfig:
    """Physics and episode settings of the MJX kitchen (frozen)."""

    episode_length: int = 280  # control steps per episode
    timestep: float = 0.025  # physics step (s)
    n_substeps: int = 2  # physics steps per control step (control dt 0.05 s)
    max_speed: float = 1.0  # m/s at |action| = 1
    iterations: int = 4  # solver iterations
    ls_iterations: int = 4
    ee_noise: float = 0.02  # uniform reset noise of the ee position (m)
    obj_noise: float = 0.005  # uniform reset noise of the object joints (rad or m)
    include_goal: bool = False  # append the 8 goal values to the observation (BeT masks them)

    @classmethod
    def quick(cls) -> KitchenConfig:
        """Preset for the 2-core CPU (same physics)."""
        return cls()

    @classmethod
    def paper(cls) -> KitchenConfig:
        """Preset for the paper-scale runs (same physics)."""
        return cls()

    def __post_init__(self) -> None:
        for name in ("episode_length", "n_substeps", "iterations", "ls_iterations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("timestep", "max_speed"):
            if float(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.timestep >= 2 * EE_MASS / EE_KV:
            raise ValueError(f"timestep must be < {2 * EE_MASS / EE_KV} s (the ee's velocity "
                             f"servo, explicit in MuJoCo's Euler integrator, diverges beyond), "
                             f"got {self.timestep}")


def _v(x: Sequence[float]) -> str:
    return " ".join(f"{float(a):.6g}" for a in x)


def make_xml(config: KitchenConfig) -> str:
    """MJCF string of the kitchen scene."""
    lo, hi = WORKSPACE_LO, WORKSPACE_HI
    vis = 'contype="0" conaffinity="0"'
    knobs = ""
    for name, p in zip(("bottom", "top"), KNOB_PIVOTS):
        knobs += f"""
    <body name="{name}_knob" pos="{_v(p)}">
      <joint name="{name}_knob" type="hinge" axis="0 1 0" range="-1.4 0" damping="0.3"
             armature="0.002"/>
      <inertial pos="0 0 0.03" mass="0.1" diaginertia="2e-4 2e-4 2e-4"/>
      <geom type="box" size="0.03 0.008 0.03" rgba="0.3 0.3 0.3 1" {vis}/>
      <geom name="{name}_lever" type="box" pos="0 0 {LEVER_HALF[2]}" size="{_v(LEVER_HALF)}"
            rgba="0.9 0.2 0.2 1" {vis}/>
    </body>"""
    xml = f"""
<mujoco model="mjx_kitchen">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep}" iterations="{config.iterations}"
          ls_iterations="{config.ls_iterations}" gravity="0 0 0" integrator="Euler"/>
  <default>
    <geom {vis} density="0"/>
  </default>
  <worldbody>
    <light pos="0 -1 2" dir="0 0.5 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="stove" type="box" pos="-0.20 0.10 0.27" size="0.28 0.25 0.07" rgba="0.5 0.5 0.5 1"/>
    <geom name="burner_b" type="box" pos="{_v(KETTLE_POS[:2])} 0.341" size="0.07 0.07 0.001"
          rgba="0.1 0.1 0.1 1"/>
    <geom name="burner_t" type="box" pos="{KETTLE_POS[0]} {KETTLE_POS[1] + GOAL_QPOS[7]} 0.341"
          size="0.07 0.07 0.001" rgba="0.1 0.1 0.1 1"/>
    <geom name="micro_box" type="box" pos="-0.51 0.14 0.18" size="0.11 0.13 0.12"
          rgba="0.6 0.6 0.7 0.4"/>
    <geom name="cabinets" type="box" pos="0.0 0.12 0.70" size="0.62 0.11 0.16"
          rgba="0.7 0.6 0.4 0.3"/>
    <body name="ee" pos="0 0 0">
      <joint name="ee_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="ee_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="ee_z" type="slide" axis="0 0 1" damping="0"/>
      <inertial pos="0 0 0" mass="{EE_MASS}" diaginertia="0.01 0.01 0.01"/>
      <geom name="ee" type="sphere" size="{EE_RADIUS}" rgba="0.1 0.6 0.1 1"/>
    </body>{knobs}
    <body name="light" pos="{_v(LIGHT_POS)}">
      <joint name="light" type="slide" axis="1 0 0" range="-0.14 0" damping="5"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
      <geom name="light_toggle" type="box" size="{_v(LIGHT_HALF)}" rgba="0.9 0.9 0.2 1"/>
    </body>
    <body name="slide" pos="{_v(SLIDE_POS)}">
      <joint name="slide" type="slide" axis="1 0 0" range="0 0.38" damping="10"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
      <geom type="box" size="0.15 0.01 0.15" rgba="0.6 0.4 0.2 1"/>
      <geom name="slide_handle" type="box" pos="{_v(SLIDE_HANDLE)}" size="{_v(HANDLE_HALF)}"
            rgba="0.2 0.2 0.2 1"/>
    </body>
    <body name="hinge" pos="{_v(HINGE_PIVOT)}">
      <joint name="hinge" type="hinge" axis="0 0 1" range="0 1.7" damping="0.5"/>
      <inertial pos="-0.125 0 0" mass="1" diaginertia="0.005 0.005 0.005"/>
      <geom type="box" pos="-0.125 0 0" size="0.125 0.01 0.15" rgba="0.6 0.4 0.2 1"/>
      <geom name="hinge_handle" type="box" pos="{_v(HINGE_HANDLE)}" size="{_v(HANDLE_HALF)}"
            rgba="0.2 0.2 0.2 1"/>
    </body>
    <body name="microwave" pos="{_v(MICRO_PIVOT)}">
      <joint name="microwave" type="hinge" axis="0 0 1" range="-1.6 0" damping="0.5"/>
      <inertial pos="0.11 0 0" mass="1" diaginertia="0.004 0.004 0.004"/>
      <geom type="box" pos="0.11 0 0" size="0.11 0.01 0.11" rgba="0.3 0.3 0.35 1"/>
      <geom name="micro_handle" type="box" pos="{_v(MICRO_HANDLE)}" size="{_v(HANDLE_HALF)}"
            rgba="0.2 0.2 0.2 1"/>
    </body>
    <body name="kettle" pos="{_v(KETTLE_POS)}">
      <joint name="kettle_x" type="slide" axis="1 0 0" range="-0.15 0.15" damping="20"/>
      <joint name="kettle_y" type="slide" axis="0 1 0" range="-0.10 0.32" damping="20"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="kettle" type="box" size="{KETTLE_HALF} {KETTLE_HALF} {KETTLE_HALF}"
            rgba="0.2 0.3 0.8 1"/>
      <geom type="box" pos="0 0 0.07" size="0.02 0.05 0.01" rgba="0.1 0.1 0.1 1"/>
    </body>
  </worldbody>
  <contact>
"""
    for g in (
        "bottom_lever",
        "top_lever",
        "light_toggle",
        "slide_handle",
        "hinge_handle",
        "micro_handle",
        "kettle",
    ):
        xml += f'    <pair geom1="ee" geom2="{g}" condim="1" solref="0.05 1"/>\n'
    xml += f"""  </contact>
  <actuator>
    <velocity joint="ee_x" kv="{EE_KV}" ctrlrange="{-config.max_speed} {config.max_speed}"/>
    <velocity joint="ee_y" kv="{EE_KV}" ctrlrange="{-config.max_speed} {config.max_speed}"/>
    <velocity joint="ee_z" kv="{EE_KV}" ctrlrange="{-config.max_speed} {config.max_speed}"/>
  </actuator>
</mujoco>
"""
    del lo, hi
    return xml


def task_completion(obj_qpos: jax.Array) -> jax.Array:
    """(..., 8) object joints -> (..., 7) bool: distance to each task's goal below its threshold."""
    goal = jnp.asarray(GOAL_QPOS, jnp.float32)
    d = obj_qpos - goal
    dists = [jnp.linalg.norm(d[..., list(idx)], axis=-1) for idx in TASK_JOINTS]
    return jnp.stack(dists, -1) < jnp.asarray(THRESHOLDS, jnp.float32)


def update_task_record(
    done: jax.Array, order: jax.Array, count: jax.Array, now: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Record newly completed tasks once, in id order within a step.

    (7,) bool done, (7,) int32 order (-1 padded), () int32 count, (7,) bool now ->
    (done, order, count, (7,) bool new).
    """
    new = now & ~done
    # rank of each new task among the new ones (ties broken by task id)
    rank = jnp.cumsum(new.astype(jnp.int32)) - 1
    slot = jnp.where(new, count + rank, N_TASKS)  # out of range -> dropped
    order = order.at[slot].set(jnp.arange(N_TASKS, dtype=jnp.int32), mode="drop")
    return done | new, order, count + new.sum().astype(jnp.int32), new


class KitchenEnv(Env):
    """Unbatched MJX kitchen on the brax Env/State API (vmap it for parallel worlds).

    Bounds kept exactly (docs/kitchen.md, "Physics bounds"): the ee position at the end of
    every control step lies in [WORKSPACE_LO, WORKSPACE_HI], and each object joint after every
    physics step in its range (`obj_range`).
    """

    def __init__(self, config: KitchenConfig | None = None):
        self.config = config or KitchenConfig()
        self.mj_model = mujoco.MjModel.from_xml_string(make_xml(self.config))
        self.sys = mjx.put_model(self.mj_model)
        self._lo = jnp.asarray(WORKSPACE_LO, jnp.float32)
        self._hi = jnp.asarray(WORKSPACE_HI, jnp.float32)
        lo = self.mj_model.jnt_range[3:, 0].astype(np.float32)
        hi = self.mj_model.jnt_range[3:, 1].astype(np.float32)
        self._obj_lo, self._obj_hi = jnp.asarray(lo), jnp.asarray(hi)
        # The servo moves the ee velocity v a fraction `alpha` of the way to the command c per
        # physics step h (explicit: MuJoCo's Euler integrates only joint damping implicitly), so
        # n steps at a constant c move the ee by h ((n - lag) c + lag v), with
        # lag = sum_{k=1..n} (1 - alpha)^k (0.75 at the defaults).
        alpha = EE_KV * self.config.timestep / EE_MASS
        self._servo_lag = float(sum((1 - alpha) ** k for k in range(1, self.config.n_substeps + 1)))

    @property
    def obj_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (8,): the object joints' ranges (rad or m), in `OBJ_NAMES` order."""
        return np.asarray(self._obj_lo), np.asarray(self._obj_hi)

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return self.config.timestep * self.config.n_substeps

    @cached_property
    def observation_size(self) -> int:  # type: ignore[override]
        return 6 + N_OBJ + (N_OBJ if self.config.include_goal else 0)

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def eval_spec(self) -> EvalSpec:
        """What evaluation needs (`wpjax.evaluate`): `config.episode_length` steps, no
        success key, the final task order and count, the kitchen's metrics
        (`envs.kitchen_tasks.eval_spec`)."""
        return kitchen_tasks.eval_spec(self.config.episode_length)

    def init_data(self, ee_pos: jax.Array, obj_qpos: jax.Array) -> mjx.Data:
        """Physics state at rest from (3,) ee position and (8,) object joints."""
        qpos = jnp.concatenate([ee_pos, obj_qpos]).astype(jnp.float32)
        data = mjx.make_data(self.sys)
        data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel))
        return mjx.forward(self.sys, data)

    def _obs(self, data: mjx.Data) -> jax.Array:
        parts = [data.qpos[:3], data.qvel[:3], data.qpos[3:]]
        if self.config.include_goal:
            parts.append(jnp.asarray(GOAL_QPOS, jnp.float32))
        return jnp.concatenate(parts).astype(jnp.float32)

    def _info(self, data: mjx.Data, steps: jax.Array) -> dict:
        now = task_completion(data.qpos[3:])
        done, order, count, _ = update_task_record(
            jnp.zeros(N_TASKS, bool),
            jnp.full(N_TASKS, -1, jnp.int32),
            jnp.zeros((), jnp.int32),
            now,
        )
        return {"tasks_done": done, "task_order": order, "n_done": count, "steps": steps}

    def reset_to(self, ee_pos: jax.Array, obj_qpos: jax.Array) -> State:
        """State at rest from (3,) ee position and (8,) object joints (tasks at goal count now)."""
        data = self.init_data(ee_pos, obj_qpos)
        info = self._info(data, jnp.zeros((), jnp.int32))
        metrics = {"n_done": info["n_done"].astype(jnp.float32)}
        zero = jnp.zeros((), jnp.float32)
        return State(data, self._obs(data), zero, zero, metrics, info)

    def reset(self, rng: jax.Array) -> State:
        """(2,) key -> State with ee near home and objects at rest near 0."""
        if jnp.shape(rng) != (2,) and not jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
            raise ValueError(f"rng must be a (2,) PRNG key, got shape {jnp.shape(rng)}")
        k1, k2 = jax.random.split(rng)
        c = self.config
        ee = jnp.asarray(EE_HOME, jnp.float32) + jax.random.uniform(
            k1, (3,), minval=-c.ee_noise, maxval=c.ee_noise
        )
        obj = jax.random.uniform(k2, (N_OBJ,), minval=-c.obj_noise, maxval=c.obj_noise)
        obj = jnp.clip(obj, self._obj_lo, self._obj_hi)
        return self.reset_to(ee, obj)

    def step(self, state: State, action: jax.Array) -> State:
        """State, (3,) action in [-1, 1] -> next State; reward = number of newly completed tasks."""
        c = self.config
        if jnp.shape(action) != (3,):
            raise ValueError(f"action must have shape (3,) (vmap batches), got {jnp.shape(action)}")
        data = state.pipeline_state
        a = jnp.clip(jnp.nan_to_num(action.astype(jnp.float32)), -1.0, 1.0)
        data = data.replace(ctrl=self._workspace_command(data, a * c.max_speed))

        def body(d, _):
            return self._hold_in_range(mjx.step(self.sys, d)), None

        data, _ = jax.lax.scan(body, data, None, length=c.n_substeps)
        info = dict(state.info)
        now = task_completion(data.qpos[3:])
        done, order, count, new = update_task_record(
            info["tasks_done"], info["task_order"], info["n_done"], now
        )
        steps = info["steps"] + 1
        info.update(tasks_done=done, task_order=order, n_done=count, steps=steps)
        reward = new.sum().astype(jnp.float32)
        episode_over = (steps >= c.episode_length).astype(jnp.float32)
        metrics = {"n_done": count.astype(jnp.float32)}
        return state.replace(
            pipeline_state=data,
            obs=self._obs(data),
            reward=reward,
            done=episode_over,
            metrics=metrics,
            info=info,
        )

    def _workspace_command(self, data: mjx.Data, command: jax.Array) -> jax.Array:
        """(3,) velocity command -> the nearest one after which the ee ends the control step
        inside the workspace, given the servo's lag (see `__init__`). Clipping the command to
        (bound - pos) / dt alone ignored the lag: the ee overshot by lag * h * max_speed
        (18.75 mm at the defaults)."""
        h, n, lag = self.config.timestep, self.config.n_substeps, self._servo_lag
        pos, vel = data.qpos[:3], data.qvel[:3]
        lo = ((self._lo - pos) / h - lag * vel) / (n - lag)
        hi = ((self._hi - pos) / h - lag * vel) / (n - lag)
        return jnp.clip(command, lo, hi)

    def _hold_in_range(self, data: mjx.Data) -> mjx.Data:
        """Object joints beyond their range -> at the range end, with the outward velocity removed.

        MuJoCo's joint limits are soft and act only once a joint has passed its limit, so in a
        25 ms step a fast push carried joints up to 0.3 past their range; this makes the stop
        exact and leaves joints inside their range untouched.
        """
        q, v = data.qpos[3:], data.qvel[3:]
        held = jnp.clip(q, self._obj_lo, self._obj_hi)
        v = jnp.where(q < self._obj_lo, jnp.maximum(v, 0.0), v)
        v = jnp.where(q > self._obj_hi, jnp.minimum(v, 0.0), v)
        return data.replace(qpos=data.qpos.at[3:].set(held), qvel=data.qvel.at[3:].set(v))

