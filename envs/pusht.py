"""Push-T re-created in MuJoCo MJX, in the pixel frame and conventions of the pymunk original.

This is an MJX re-creation of Diffusion Policy's Push-T (``diffusion_policy/env/pusht``,
also packaged as ``gym-pusht``), not the original; docs/pusht.md lists every difference.

Frame: the original's 512x512 pixel workspace, +y down, pymunk's angle convention (a point
``p`` of the block frame is at ``pos + R(angle) p`` with ``R = [[c, -s], [s, c]]``). A block
pose ``(x, y, angle)`` is the pymunk body position (origin of the T frame, the middle of the
top edge of the crossbar), as in the original's ``state[2:5]``. The block rotates about its
centre of gravity ``(0, 45)`` (T frame).

Physics per physics step (100 Hz, 10 per control step), in pymunk's order:
  1. agent PD: ``vel += dt * (100 (target - pos) - 20 vel)``; agent (kinematic) ``pos += vel dt``;
  2. block: ``pose += block_vel dt`` (velocity from the previous step's contact solve);
  3. MJX contact solve at the new positions with the block at rest (the original's damping 0
     zeroes the block's velocity every step): the resulting block velocity is kept for step 2
     of the next physics step. So the block keeps no momentum: it moves only while pushed.
Contacts are frictionless (``condim=1``), explicit pairs only: agent-block and block-walls.
The agent passes through the walls, as in the original, so it can press the block into a wall
(less deep and less often than the original; `wall_penetration`, docs/pusht.md, "Physics
bounds"); the wall pushes the block back once the agent leaves.
"""

from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from wpjax import linalg as wlinalg
from wpjax.evaluate import EvalSpec

# ----------------------------------------------------------------------------- constants
WINDOW = 512.0
SIM_HZ = 100
CONTROL_HZ = 10
N_SUBSTEPS = SIM_HZ // CONTROL_HZ
DT = 1.0 / SIM_HZ
K_P, K_V = 100.0, 20.0
AGENT_RADIUS = 15.0
WALL_LO, WALL_HI = 7.0, 504.0  # pymunk wall segments at 5 and 506 with radius 2
GOAL_POSE = (256.0, 256.0, float(np.pi / 4))
SUCCESS_THRESHOLD = 0.95
MAX_STEPS = 300
COG_LOCAL = (0.0, 45.0)  # (shape1.cog + shape2.cog) / 2 in the original
BLOCK_MASS = 1.0
BLOCK_INERTIA = 3000.0  # px^2; the original's 2 * moment_for_poly(1, crossbar) about the T origin
T_AREA = 6300.0
# The two boxes of the T in its own frame: (cx, cy, half_w, half_h).
T_BOXES = np.array([[0.0, 15.0, 60.0, 15.0], [0.0, 75.0, 15.0, 45.0]], dtype=np.float32)

# Diffusion Policy's 9 block keypoints (T frame, pixels), in DP's order: the output of DP's
# ``PymunkKeypointManager.create_from_pusht_env`` (rendered T mask incl. its outline,
# farthest-point sampling with ``np.random.default_rng(0)``, plus the same rng's U(0,1) shift),
# reproduced by running that procedure with pymunk 6.11 / pygame 2.6 (see docs/pusht.md).
KEYPOINTS_LOCAL = np.array(
    [
        [9.26978671, 90.04097352],
        [-60.98347236, -1.18672976],
        [60.91275558, -1.39336422],
        [-0.27050344, 25.54362499],
        [-14.06492758, 122.81585355],
        [39.0027385, 32.85740428],
        [-39.96641442, 32.72965545],
        [-16.82434438, 62.86317892],
        [23.54146122, -1.70028811],
    ],
    dtype=np.float32,
)

_S = 0.01  # MJX length unit per pixel (the scene is simulated in "metres" = pixels / 100)

# MJX contact parameters (see docs/pusht.md): a velocity-level, nearly hard, frictionless contact
# (damping 1/dt cancels the approach velocity in one step as pymunk's impulse solver does) with
# a pymunk-like penetration correction (pymunk's collision_bias corrects ~6 % per 10 ms step).
SOLREF = (-600.0, -100.0)
SOLIMP = (0.99, 0.99, 0.001, 0.5, 2.0)
# The scene's pairs give 34 contact rows (2 sphere-box, 8 plane-box x 4), nearly all apart at
# any time. MJX's `max_contact_points` keeps the deepest ones: a row that does not penetrate
# has a zero Jacobian, so the solve is the same while at most this many penetrate (at most 14
# in 1.8 M random-target states, see docs/pusht.md), and cheaper (1.3x per env step).
MAX_CONTACTS = 16
N_CONTACT_ROWS = 34


def _xml(max_contacts: int | None = MAX_CONTACTS) -> str:
    def plane(name: str, pos: tuple[float, float], normal: tuple[float, float]) -> str:
        return (
            f'<geom name="{name}" type="plane" pos="{pos[0] * _S} {pos[1] * _S} 0" '
            f'zaxis="{normal[0]} {normal[1]} 0" size="6 6 0.1" contype="0" conaffinity="0"/>'
        )

    mid = (WALL_LO + WALL_HI) / 2
    walls = "\n".join(
        [
            plane("wall_left", (WALL_LO, mid), (1, 0)),
            plane("wall_right", (WALL_HI, mid), (-1, 0)),
            plane("wall_top", (mid, WALL_LO), (0, 1)),
            plane("wall_bottom", (mid, WALL_HI), (0, -1)),
        ]
    )
    cx, cy = COG_LOCAL
    boxes = "\n".join(
        f'<geom name="{n}" type="box" pos="{(b[0] - cx) * _S} {(b[1] - cy) * _S} 0" '
        f'size="{b[2] * _S} {b[3] * _S} 0.3" contype="0" conaffinity="0"/>'
        for n, b in zip(("crossbar", "stem"), T_BOXES)
    )
    sr = " ".join(str(v) for v in SOLREF)
    si = " ".join(str(v) for v in SOLIMP)
    pairs = "\n".join(
        f'<pair geom1="{a}" geom2="{b}" condim="1" solref="{sr}" solimp="{si}"/>'
        for a in ("agent",)
        for b in ("crossbar", "stem")
    ) + "\n" + "\n".join(
        f'<pair geom1="{w}" geom2="{b}" condim="1" solref="{sr}" solimp="{si}"/>'
        for w in ("wall_left", "wall_right", "wall_top", "wall_bottom")
        for b in ("crossbar", "stem")
    )
    inertia = BLOCK_INERTIA * _S * _S
    custom = ("" if max_contacts is None else
              f'<custom><numeric name="max_contact_points" data="{max_contacts}"/></custom>')
    return f"""
<mujoco model="pusht">
  <option timestep="{DT}" gravity="0 0 0" integrator="Euler" solver="Newton" iterations="4"
          ls_iterations="4" cone="pyramidal">
    <flag frictionloss="disable" limit="disable" equality="disable" actuation="disable"
          spring="disable" damper="disable" gravity="disable" warmstart="disable"
          clampctrl="disable" eulerdamp="disable" filterparent="disable"/>
  </option>
  <worldbody>
    {walls}
    <body name="agent">
      <joint name="agent_x" type="slide" axis="1 0 0"/>
      <joint name="agent_y" type="slide" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="1e4" diaginertia="1 1 1"/>
      <geom name="agent" type="sphere" size="{AGENT_RADIUS * _S}" contype="0" conaffinity="0"/>
    </body>
    <body name="block">
      <joint name="block_x" type="slide" axis="1 0 0"/>
      <joint name="block_y" type="slide" axis="0 1 0"/>
      <joint name="block_rot" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{BLOCK_MASS}" diaginertia="{inertia} {inertia} {inertia}"/>
      {boxes}
    </body>
  </worldbody>
  <contact>
    {pairs}
  </contact>
  {custom}
</mujoco>
"""


def make_mj_model(max_contacts: int | None = MAX_CONTACTS) -> mujoco.MjModel:
    """The MuJoCo scene (lengths in pixels / 100); qpos = (agent xy, block COG xy, angle).

    ``max_contacts``: contact rows kept for the solve (the deepest; MJX's
    ``max_contact_points``), None for all 34.
    """
    if max_contacts is not None and not 1 <= max_contacts <= N_CONTACT_ROWS:
        raise ValueError(f"max_contacts must be in [1, {N_CONTACT_ROWS}] or None, "
                         f"got {max_contacts}")
    return mujoco.MjModel.from_xml_string(_xml(max_contacts))


# ----------------------------------------------------------------------------- geometry
def _rot(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def pose_to_cog(block_pose: jax.Array) -> jax.Array:
    """Block pose (x, y, angle) of the T origin -> (cog x, cog y, angle); (..., 3) -> (..., 3)."""
    block_pose = jnp.asarray(block_pose, jnp.float32)
    off = jnp.einsum("...ij,j->...i", _rot(block_pose[..., 2]), jnp.asarray(COG_LOCAL))
    return jnp.concatenate([block_pose[..., :2] + off, block_pose[..., 2:3]], -1)


def cog_to_pose(cog_pose: jax.Array) -> jax.Array:
    """(cog x, cog y, angle) -> block pose (x, y, angle) of the T origin; (..., 3) -> (..., 3)."""
    off = jnp.einsum("...ij,j->...i", _rot(cog_pose[..., 2]), jnp.asarray(COG_LOCAL))
    return jnp.concatenate([cog_pose[..., :2] - off, cog_pose[..., 2:3]], -1)


def _box_corners(pose: jax.Array) -> jax.Array:
    """(3,) pose -> (2 boxes, 4 corners, 2) world corners, counter-clockwise in the math sense."""
    b = jnp.asarray(T_BOXES)
    sx = jnp.array([-1.0, 1.0, 1.0, -1.0])
    sy = jnp.array([-1.0, -1.0, 1.0, 1.0])
    local = jnp.stack([b[:, None, 0] + sx * b[:, None, 2], b[:, None, 1] + sy * b[:, None, 3]], -1)
    return pose[:2] + jnp.einsum("ij,bkj->bki", _rot(pose[2]), local)


def _clip_halfplane(
    poly: jax.Array, n: jax.Array, a: jax.Array, b: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Sutherland-Hodgman step: keep the part of poly (M, 2) with n valid vertices left of a->b."""
    m = poly.shape[0]
    idx = jnp.arange(m)
    valid = idx < n
    prev = poly[jnp.where(idx == 0, jnp.maximum(n - 1, 0), idx - 1)]
    cur = poly
    e = b - a

    def side(p: jax.Array) -> jax.Array:
        return e[0] * (p[..., 1] - a[1]) - e[1] * (p[..., 0] - a[0])

    sp, sc = side(prev), side(cur)
    in_p, in_c = sp >= 0, sc >= 0
    denom = jnp.where(sp - sc == 0, 1.0, sp - sc)
    t = sp / denom
    x = prev + t[:, None] * (cur - prev)
    emit_x = valid & (in_p != in_c)
    emit_c = valid & in_c
    pts = jnp.stack([x, cur], 1).reshape(2 * m, 2)
    mask = jnp.stack([emit_x, emit_c], 1).reshape(2 * m)
    pos = jnp.where(mask, jnp.cumsum(mask) - 1, 2 * m)
    out = jnp.zeros((2 * m + 1, 2), poly.dtype).at[pos].set(pts)
    n_out = jnp.minimum(mask.sum(), m)
    return out[:m], n_out


def _convex_intersection_area(p: jax.Array, q: jax.Array) -> jax.Array:
    """Area of the intersection of two convex CCW quads p, q (4, 2) -> ()."""
    m = 12  # 4 + at most 2 per clip (ties can duplicate a vertex)
    poly = jnp.zeros((m, 2), p.dtype).at[:4].set(p)
    n = jnp.asarray(4)
    for i in range(4):
        poly, n = _clip_halfplane(poly, n, q[i], q[(i + 1) % 4])
    idx = jnp.arange(m)
    nxt = poly[jnp.where(idx + 1 >= n, 0, idx + 1)]
    cross = poly[:, 0] * nxt[:, 1] - poly[:, 1] * nxt[:, 0]
    area = 0.5 * jnp.sum(jnp.where(idx < n, cross, 0.0))
    return jnp.where(n >= 3, jnp.abs(area), 0.0)


def _check_pose(name: str, x: jax.Array, size: int) -> jax.Array:
    x = jnp.asarray(x)
    if x.ndim != 1 or x.shape[0] != size:
        raise ValueError(f"{name} must have shape ({size},) (vmap for batches), got {x.shape}")
    return x.astype(jnp.float32)


def coverage(block_pose: jax.Array) -> jax.Array:
    """area(goal T ∩ block T) / area(T); block_pose (x, y, angle), original frame: (3,) -> ()."""
    block_pose = _check_pose("block_pose", block_pose, 3)
    return _coverage(block_pose)


def _coverage(block_pose: jax.Array) -> jax.Array:
    goal = _box_corners(jnp.asarray(GOAL_POSE, jnp.float32))
    blk = _box_corners(block_pose)
    area = sum(
        _convex_intersection_area(blk[i], goal[j]) for i in range(2) for j in range(2)
    )
    return jnp.clip(area / T_AREA, 0.0, 1.0)


def keypoints(block_pose: jax.Array) -> jax.Array:
    """The 9 DP keypoints of the T in world pixels for block_pose (x, y, angle); (3,) -> (9, 2)."""
    block_pose = _check_pose("block_pose", block_pose, 3)
    return _keypoints(block_pose)


def _keypoints(block_pose: jax.Array) -> jax.Array:
    return block_pose[:2] + jnp.asarray(KEYPOINTS_LOCAL) @ _rot(block_pose[2]).T


def wall_penetration(block_pose: jax.Array) -> jax.Array:
    """How far the block reaches into the walls: the largest distance of a T corner beyond the
    walls' inner faces (x, y = 7 and 504), pixels, 0 inside; (3,) pose (x, y, angle) -> ().

    Exact: the T is two boxes, so its deepest point beyond a straight wall face is a corner.
    """
    block_pose = _check_pose("block_pose", block_pose, 3)
    corners = _box_corners(block_pose).reshape(-1, 2)
    beyond = jnp.maximum(WALL_LO - corners, corners - WALL_HI)
    return jnp.maximum(jnp.max(beyond), 0.0)


def observation(state5: jax.Array) -> jax.Array:
    """The env's observation from the original's 5-d state (agent x, y, block x, y, angle):
    (5,) -> (20,) = 9 block keypoints (x, y), then the agent (x, y), pixels."""
    state5 = _check_pose("state5", state5, 5)
    return _observation(state5[2:5], state5[:2])


def _observation(block_pose: jax.Array, agent_pos: jax.Array) -> jax.Array:
    return jnp.concatenate([_keypoints(block_pose).reshape(-1), agent_pos])


# ----------------------------------------------------------------------------- env
class PushT(Env):
    """Push-T on MJX, brax Env API; obs (20,) = 9 block keypoints (x, y) + agent (x, y), pixels.

    Actions: target agent position (2,) in pixels. NaN components are replaced by the agent's
    current position (hold), then the target is clipped to [0, 512] (the original's action
    space; +-inf therefore clip to the border).
    ``State.info``: ``agent_pos`` (2,), ``agent_vel`` (2,), ``block_pose`` (3,) (angle wrapped to
    [0, 2 pi) as the original's obs), ``state`` (5,) = the original's 5-d obs, ``coverage``,
    ``success`` (coverage > 0.95 now), ``max_coverage``, ``ever_success``, ``step``.
    ``done`` = 1 at step ``max_steps`` (or on success if ``terminate_on_success``).
    ``max_contacts``: contact rows kept in each solve (the deepest, see ``MAX_CONTACTS``), None
    for all 34.
    ``unrolled_linalg``: lower MJX's 5x5 Cholesky factorisations and triangular solves as fused
    arithmetic instead of LAPACK / cuSOLVER calls (``wpjax.linalg``). Same math, last-bit
    rounding differences. None (default): on GPUs only, where it made the bare env 1.44x and
    the eval program with DP-T 1.12x faster (an H200); a CPU keeps LAPACK, since there it makes
    the stepping faster but the compiles slower. True: on the CPU as well. False: the library
    calls everywhere. The lowering is process-wide: the PushT constructed last decides for the
    programs compiled after it. A JAX whose lowering table wpjax.linalg does not know keeps
    the library calls, with a RuntimeWarning when the lowering was asked for (True).
    """

    def __init__(
        self,
        *,
        max_steps: int = MAX_STEPS,
        terminate_on_success: bool = False,
        legacy: bool = True,
        solver_iterations: int = 4,
        max_contacts: int | None = MAX_CONTACTS,
        unrolled_linalg: bool | None = None,
    ) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if unrolled_linalg is not None and not isinstance(unrolled_linalg, bool):
            raise TypeError(f"unrolled_linalg must be None, True or False, got {unrolled_linalg!r}")
        self.max_steps = int(max_steps)
        self.terminate_on_success = bool(terminate_on_success)
        self.legacy = bool(legacy)
        mj = make_mj_model(max_contacts)
        mj.opt.iterations = int(solver_iterations)
        mj.opt.ls_iterations = int(solver_iterations)
        self.mj_model = mj
        self.model = mjx.put_model(mj)
        self._data0 = mjx.make_data(self.model)
        wlinalg.restore_lowerings()  # the last PushT decides (see the docstring)
        if unrolled_linalg is None:
            wlinalg.install_unrolled_lowerings(wlinalg.GPU_PLATFORMS)
        elif unrolled_linalg and not wlinalg.install_unrolled_lowerings():
            warnings.warn("unrolled_linalg=True: this JAX's lowering table is not the one "
                          "wpjax.linalg knows; MJX keeps its LAPACK / cuSOLVER calls",
                          RuntimeWarning, stacklevel=2)

    # brax API -------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 20

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def eval_spec(self) -> EvalSpec:
        """What evaluation needs (`wpjax.evaluate`): episodes of `max_steps`, info "success"
        (coverage > 0.95), the final max coverage, and DP's metrics: score = mean over
        episodes of the max reward (clip(coverage / 0.95, 0, 1)), success rate."""
        return EvalSpec(episode_length=self.max_steps, success_key="success",
                        final_info_keys=("max_coverage",))

    def reset(self, rng: jax.Array) -> State:
        """Random start as the original (agent 50..449, block 100..399, angle N(0,1) 2pi - pi)."""
        return self.reset_to_state(sample_initial_state(key=rng), legacy=self.legacy)

    def reset_to_state(
        self, state5: jax.Array, *, legacy: bool | jax.Array | None = None
    ) -> State:
        """Start from the original's 5-d state (agent x, y, block x, y, angle); (5,) -> State.

        ``legacy=True`` (the original's ``legacy`` order, always used by gym-pusht and by DP's
        evaluation): the block position is set at angle 0, then the angle is set, which in
        pymunk rotates about the centre of gravity; the T origin ends at
        ``(x, y) + (0, 45) - R(angle) (0, 45)``. ``legacy=False``: the pose exactly as given.
        As the original, one physics step (agent at rest) runs after placing the bodies.
        ``legacy`` may be a traced bool (vmap over it); None uses the env's default.
        """
        state5 = _check_pose("state5", state5, 5)
        legacy = jnp.asarray(self.legacy if legacy is None else legacy, bool)
        agent = state5[:2]
        pos, ang = state5[2:4], state5[4]
        cog = jnp.where(
            legacy,
            pos + jnp.asarray(COG_LOCAL, jnp.float32),
            pose_to_cog(jnp.concatenate([pos, ang[None]]))[:2],
        )
        cog_pose = jnp.concatenate([cog, ang[None]])
        zero2 = jnp.zeros(2, jnp.float32)
        # the original's "run physics to take effect" step: agent at rest, block at rest
        bvel = self._solve(agent, zero2, cog_pose)
        phys = {
            "agent_pos": agent,
            "agent_vel": zero2,
            "cog_pose": cog_pose,
            "block_vel": bvel,
        }
        return self._make_state(phys, jnp.asarray(0, jnp.int32), jnp.asarray(0.0), jnp.asarray(0.0))

    def step(self, state: State, action: jax.Array) -> State:
        """One 10 Hz control step: action = target agent position (2,) in pixels."""
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,) (target x, y), got {action.shape}")
        phys = self.physics(state.pipeline_state, action)
        return self._make_state(
            phys, state.info["step"] + 1, state.info["max_coverage"], state.info["ever_success"]
        )

    def physics(self, phys: dict, action: jax.Array) -> dict:
        """The 10 physics steps of one control step on the raw physics dict (pipeline_state)."""
        target = jnp.where(jnp.isnan(action), phys["agent_pos"], action)
        target = jnp.clip(target, 0.0, WINDOW)

        def substep(p: dict, _: Any) -> tuple[dict, None]:
            vel = p["agent_vel"] + DT * (K_P * (target - p["agent_pos"]) - K_V * p["agent_vel"])
            pos = p["agent_pos"] + vel * DT
            cog_pose = p["cog_pose"] + p["block_vel"] * DT
            bvel = self._solve(pos, vel, cog_pose)
            new = {"agent_pos": pos, "agent_vel": vel, "cog_pose": cog_pose, "block_vel": bvel}
            return new, None

        phys, _ = jax.lax.scan(substep, phys, None, length=N_SUBSTEPS)
        return phys

    # internals ------------------------------------------------------------
    def _solve(self, agent_pos: jax.Array, agent_vel: jax.Array, cog_pose: jax.Array) -> jax.Array:
        """Contact solve with the block at rest: block velocity (3,) (px/s, px/s, rad/s)."""
        qpos = jnp.concatenate([agent_pos * _S, cog_pose[:2] * _S, cog_pose[2:3]])
        qvel = jnp.concatenate([agent_vel * _S, jnp.zeros(3, jnp.float32)])
        d = self._data0.replace(qpos=qpos, qvel=qvel)
        d = mjx.forward(self.model, d)
        v = d.qvel[2:5] + d.qacc[2:5] * DT
        v = jnp.where(jnp.isfinite(v), v, 0.0)
        return v * jnp.array([1 / _S, 1 / _S, 1.0], jnp.float32)

    def _make_state(
        self, phys: dict, step: jax.Array, max_cov: jax.Array, ever: jax.Array
    ) -> State:
        pose = cog_to_pose(phys["cog_pose"])
        cov = _coverage(pose)
        success = cov > SUCCESS_THRESHOLD
        max_cov = jnp.maximum(max_cov, cov)
        ever = jnp.maximum(ever, success.astype(jnp.float32))
        wrapped = pose.at[2].set(jnp.mod(pose[2], 2 * jnp.pi))
        obs = _observation(pose, phys["agent_pos"])
        reward = jnp.clip(cov / SUCCESS_THRESHOLD, 0.0, 1.0)
        done = step >= self.max_steps
        if self.terminate_on_success:
            done = done | success
        info = {
            "agent_pos": phys["agent_pos"],
            "agent_vel": phys["agent_vel"],
            "block_pose": wrapped,
            "state": jnp.concatenate([phys["agent_pos"], wrapped]),
            "coverage": cov,
            "success": success.astype(jnp.float32),
            "max_coverage": max_cov,
            "ever_success": ever,
            "step": step,
        }
        return State(
            pipeline_state=phys,
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            metrics={"coverage": cov, "success": success.astype(jnp.float32)},
            info=info,
        )


def sample_initial_state(*, key: jax.Array) -> jax.Array:
    """The original's random start (agent x, y, block x, y, angle) before legacy placement; -> (5,).

    Agent xy uniform integers in [50, 450), block xy in [100, 400), angle N(0, 1) * 2 pi - pi
    (diffusion_policy's legacy draw, not wrapped: pymunk keeps any angle).
    """
    k1, k2, k3 = jax.random.split(key, 3)
    agent = jax.random.randint(k1, (2,), 50, 450).astype(jnp.float32)
    block = jax.random.randint(k2, (2,), 100, 400).astype(jnp.float32)
    ang = jax.random.normal(k3, (1,)) * 2 * jnp.pi - jnp.pi
    return jnp.concatenate([agent, block, ang]).astype(jnp.float32)


def original_seed_state(seed: int) -> np.ndarray:
    """The 5-d start that diffusion_policy's PushTEnv draws for ``seed`` (numpy RandomState),
    e.g. for its 50-seed test protocol; feed it to ``reset_to_state(..., legacy=True)``: -> (5,).
    """
    rs = np.random.RandomState(seed=int(seed))
    return np.array(
        [
            rs.randint(50, 450),
            rs.randint(50, 450),
            rs.randint(100, 400),
            rs.randint(100, 400),
            rs.randn() * 2 * np.pi - np.pi,
        ],
        dtype=np.float32,
    )


def draw(ax: Any, state: np.ndarray) -> None:
    """Draw one frame on a matplotlib `ax` from a 5-d state (agent x, y, block x, y, angle),
    e.g. a frame of `rollout(record_fn=lambda s: s.info["state"])`: the goal T in green, the
    block T in grey, the agent disc in blue, in the original's pixel frame (+y down)."""
    from matplotlib.patches import Circle, Polygon

    state = np.asarray(state)
    if state.shape != (5,):
        raise ValueError(f"state must have shape (5,) = (agent x, y, block x, y, angle), got "
                         f"{state.shape}")

    def t_polys(pose):
        x, y, a = pose
        c, s = np.cos(a), np.sin(a)
        rot = np.array([[c, -s], [s, c]])
        polys = []
        for cx, cy, hw, hh in T_BOXES:
            corners = np.array([[cx - hw, cy - hh], [cx + hw, cy - hh],
                                [cx + hw, cy + hh], [cx - hw, cy + hh]])
            polys.append(corners @ rot.T + np.array([x, y]))
        return polys

    for poly in t_polys(GOAL_POSE):
        ax.add_patch(Polygon(poly, closed=True, color="#8fd18f", alpha=0.6))
    for poly in t_polys(state[2:5]):
        ax.add_patch(Polygon(poly, closed=True, color="#6d7b8d"))
    ax.add_patch(Circle(state[:2], AGENT_RADIUS, color="#4169e1"))
    ax.set_xlim(0, WINDOW)
    ax.set_ylim(WINDOW, 0)  # +y down, as the original's pixels
    ax.set_aspect("equal")
