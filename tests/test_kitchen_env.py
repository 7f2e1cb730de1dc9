"""MJX kitchen env: task completion by goal states and by contact, ordered record, no NaN."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import kitchen as K
from envs import physics_bounds as PB

SIGN = np.array([-1, -1, -1, 1, 1, -1, 1], np.float32)  # push direction of each task's joint
DRIVE = [0, 1, 2, 3, 4, 5, 7]


B, T = 32, 280  # one compiled rollout shape shared by all env tests


@pytest.fixture(scope="module")
def env():
    return K.KitchenEnv()


@pytest.fixture(scope="module")
def roll(env):
    """jit(vmap(rollout)): (B,3) ee, (B,8) object joints, (B,T,3) actions -> per-step outputs."""

    def run(ee, obj, actions):
        s0 = env.reset_to(ee, obj)

        def body(s, a):
            s = env.step(s, a)
            return s, (s.obs, s.info, s.reward, s.done)

        _, out = jax.lax.scan(body, s0, actions)
        return s0.info, out

    f = jax.jit(jax.vmap(run))

    def call(ee, obj, actions):
        n = len(ee)
        pad = B - n
        ee = np.concatenate([ee, np.tile(np.asarray(K.EE_HOME, np.float32), (pad, 1))])
        obj = np.concatenate([obj, np.zeros((pad, K.N_OBJ), np.float32)])
        actions = np.concatenate([actions, np.zeros((pad, T, 3), np.float32)])
        info0, (obs, info, rew, done) = jax.device_get(
            f(jnp.asarray(ee), jnp.asarray(obj), jnp.asarray(actions))
        )
        cut = lambda x: x[:n]
        return jax.tree.map(cut, (info0, obs, info, rew, done))

    return call


def _goal_obj(task: int, frac: float) -> np.ndarray:
    """Object joints with `task` moved `frac` of the way from 0 to its goal (others at 0)."""
    q = np.zeros(K.N_OBJ, np.float32)
    for j in K.TASK_JOINTS[task]:
        q[j] = frac * K.GOAL_QPOS[j]
    return q


def test_sizes_and_config():
    env = K.KitchenEnv()
    assert env.observation_size == 14 and env.action_size == 3
    assert K.KitchenEnv(K.KitchenConfig(include_goal=True)).observation_size == 22
    assert env.config.episode_length == 280
    with pytest.raises(ValueError, match="n_substeps"):
        K.KitchenConfig(n_substeps=0)
    with pytest.raises(ValueError, match="timestep"):
        K.KitchenConfig(timestep=-1.0)
    with pytest.raises(ValueError, match="timestep must be < 0.1"):
        K.KitchenConfig(timestep=0.1)  # the ee servo would diverge
    with pytest.raises(ValueError, match="action"):
        env.step(None, jnp.zeros((2, 3)))


def test_thresholds_scaled_from_original():
    # hinges keep the original radians, so the threshold stays 0.3
    for t in (0, 1, 4, 5):
        assert K.THRESHOLDS[t] == pytest.approx(0.3)
    assert K.THRESHOLDS[2] == pytest.approx(0.3 * 0.10 / 0.69)
    assert K.THRESHOLDS[3] == pytest.approx(0.3 * 0.30 / 0.37)


def test_each_task_completes_at_goal_and_not_otherwise(roll):
    objs, expect = [], []
    for t in range(K.N_TASKS):
        objs.append(_goal_obj(t, 1.0))  # at goal -> done
        expect.append(np.eye(K.N_TASKS, dtype=bool)[t])
        objs.append(_goal_obj(t, 0.1))  # 10 % of the way -> not done (slide/kettle are lenient)
        expect.append(np.zeros(K.N_TASKS, bool))
        q = _goal_obj(t, 1.0)  # just outside the threshold on the near side of the goal
        j = DRIVE[t]
        q[j] = K.GOAL_QPOS[j] - SIGN[t] * 1.05 * K.THRESHOLDS[t]
        objs.append(q)
        expect.append(np.zeros(K.N_TASKS, bool))
    objs.append(np.zeros(K.N_OBJ, np.float32))
    expect.append(np.zeros(K.N_TASKS, bool))
    n = len(objs)
    ee = np.tile(np.asarray(K.EE_HOME, np.float32), (n, 1))
    info0, obs, info, rew, done = roll(ee, np.stack(objs), np.zeros((n, T, 3), np.float32))
    expect = np.stack(expect)
    np.testing.assert_array_equal(info0["tasks_done"], expect)
    np.testing.assert_array_equal(info["tasks_done"][:, -1], expect)  # objects stay at rest
    for i, e in enumerate(expect):
        k = int(e.sum())
        assert info["n_done"][i, -1] == k
        if k:
            assert info["task_order"][i, -1, 0] == int(np.argmax(e))
            assert (info["task_order"][i, -1, 1:] == -1).all()
    # completions present at reset count from the start and earn no step reward
    assert (rew == 0).all()
    assert (done[:, -1] == 1).all() and (done[:, :-1] == 0).all()


def test_update_task_record_pure():
    done = jnp.zeros(7, bool)
    order = jnp.full(7, -1, jnp.int32)
    count = jnp.zeros((), jnp.int32)
    seq = [[5], [5, 6, 1], [1], [0, 2]]
    for on in seq:
        now = jnp.zeros(7, bool).at[jnp.asarray(on)].set(True)
        done, order, count, new = K.update_task_record(done, order, count, now)
    # within one step, ties are recorded in task-id order
    assert list(np.asarray(order)) == [5, 1, 6, 0, 2, -1, -1]
    assert int(count) == 5


def test_tasks_driven_by_contact_in_order_and_once(roll):
    """Constant pushes from beside a handle: light (-x), slide cabinet (+x), kettle (+y)."""
    r = K.EE_RADIUS
    kettle_start = [K.KETTLE_POS[0], K.KETTLE_POS[1] - K.KETTLE_HALF - r - 0.03, K.KETTLE_POS[2]]
    starts = np.array(
        [
            [K.LIGHT_POS[0] + 0.06, K.LIGHT_POS[1], K.LIGHT_POS[2]],
            [K.SLIDE_POS[0] + K.SLIDE_HANDLE[0] - 0.06, K.SLIDE_POS[1] - 0.04, K.SLIDE_POS[2]],
            kettle_start,
            [0.0, -0.22, 0.45],  # free motion, touches nothing
            kettle_start,  # slide cabinet already open at reset, then the kettle
        ],
        np.float32,
    )
    obj = np.zeros((5, K.N_OBJ), np.float32)
    obj[4] = _goal_obj(3, 1.0)
    acts = np.array(
        [[-0.3, 0, 0], [0.4, 0, 0], [0, 0.4, 0], [0.3, 0.3, 0.0], [0, 0.4, 0]], np.float32
    )
    info0, obs, info, rew, done = roll(starts, obj, np.repeat(acts[:, None], T, 1))
    want = [[2], [3], [6], [], [3, 6]]
    for i, w in enumerate(want):
        order = info["task_order"][i, -1]
        assert list(order[: len(w)]) == w and (order[len(w) :] == -1).all()
        assert info["n_done"][i, -1] == len(w)
        # each task rewarded once; the one done at reset never
        assert rew[i].sum() == len(w) - (i == 4)
    assert info["tasks_done"][0, 15, 2]  # the light switch is done within 15 steps
    assert (info["n_done"][4, :3] == 1).all()


def test_random_actions_batch_no_nan(roll):
    rng = np.random.default_rng(0)
    ee = (np.asarray(K.EE_HOME) + rng.uniform(-0.02, 0.02, (B, 3))).astype(np.float32)
    actions = rng.uniform(-1.5, 1.5, (B, T, 3)).astype(np.float32)
    info0, obs, info, rew, done = roll(ee, np.zeros((B, K.N_OBJ), np.float32), actions)
    assert obs.shape == (B, T, 14)
    assert np.isfinite(obs).all()
    assert float(PB.workspace_excess(obs[..., :3]).max()) < 1e-6
    assert (info["steps"][:, -1] == T).all()
    n_done = info["n_done"][:, -1]
    order = info["task_order"][:, -1]
    for b in range(B):
        assert (order[b, : n_done[b]] >= 0).all() and (order[b, n_done[b] :] == -1).all()
        assert len(set(order[b, : n_done[b]])) == n_done[b]


def _handle_starts() -> np.ndarray:
    """(B, 3) ee starts: 2 beside each handle / lever (at rest), the rest near home."""
    knob_tops = [np.add(p, (0.0, 0.0, 2 * K.LEVER_HALF[2])) for p in K.KNOB_PIVOTS]
    handles = [*knob_tops, K.LIGHT_POS, np.add(K.SLIDE_POS, K.SLIDE_HANDLE),
               np.add(K.HINGE_PIVOT, K.HINGE_HANDLE), np.add(K.MICRO_PIVOT, K.MICRO_HANDLE),
               K.KETTLE_POS]
    rng = np.random.default_rng(2)
    near = np.repeat(np.asarray(handles), 2, 0) + rng.uniform(-0.06, 0.06, (2 * len(handles), 3))
    home = np.asarray(K.EE_HOME) + rng.uniform(-0.02, 0.02, (B - len(near), 3))
    return np.concatenate([near, home]).astype(np.float32)


def test_extreme_actions_keep_the_ee_in_its_workspace_and_joints_in_range(env, roll):
    # Full-speed commands, a new corner every step for half the worlds and held for 10 steps
    # for the other half, from beside every handle: the soft joint limits of MuJoCo let a
    # fast push carry joints up to 0.3 past their range, and the servo's lag let the ee leave
    # its workspace by 18.75 mm; both are exact now (docs/kitchen.md, "Physics bounds").
    key = jax.random.PRNGKey(4)
    acts = np.concatenate([
        PB.make_actions("kitchen", "extreme", key=key, n_envs=B // 2, n_steps=T),
        PB.make_actions("kitchen", "extreme_hold", key=key, n_envs=B - B // 2, n_steps=T),
    ])
    info0, obs, info, rew, done = roll(_handle_starts(), np.zeros((B, K.N_OBJ), np.float32), acts)
    assert np.isfinite(obs).all()
    ee, q = obs[..., :3], obs[..., 6:]
    assert float(PB.workspace_excess(ee).max()) < 1e-6
    lo, hi = env.obj_range
    assert float(PB.range_excess(q, lo, hi).max()) < 1e-6
    # the bounds are reached: the ee touches the workspace's faces, most joints their ends
    gap = np.minimum(ee - np.asarray(K.WORKSPACE_LO), np.asarray(K.WORKSPACE_HI) - ee)
    assert gap.min() < 1e-3
    at_end = (np.abs(q - lo) < 1e-6) | (np.abs(q - hi) < 1e-6)
    assert at_end.any(axis=(0, 1)).sum() >= 5, at_end.any(axis=(0, 1))


def test_vmap_scan_reset_step(env):
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    s = jax.jit(jax.vmap(env.reset))(keys)
    assert s.obs.shape == (4, 14) and s.info["task_order"].shape == (4, 7)
    assert np.isfinite(np.asarray(s.obs)).all()
    assert (np.asarray(s.info["n_done"]) == 0).all()


def test_entropy_known_distribution():
    seqs = ["ab", "ab", "cd", "ef"]
    h = -(0.5 * math.log(0.5) + 2 * 0.25 * math.log(0.25))
    assert K.task_sequence_entropy(seqs) == pytest.approx(h, abs=1e-12)
    assert K.task_sequence_entropy(seqs, base=2) == pytest.approx(1.5, abs=1e-12)
    ids = [[5, 6, -1], [5, 6, -1], [0, 1, -1], [2, 3, -1]]
    assert K.task_sequence_entropy(ids) == pytest.approx(h, abs=1e-12)
    assert K.order_string([5, 6, 0, -1]) == "mkb"
    assert K.task_sequence_entropy(["x"] * 3) == 0.0
    with pytest.raises(ValueError, match="sequences"):
        K.task_sequence_entropy([])
    with pytest.raises(ValueError, match="base"):
        K.task_sequence_entropy(seqs, base=1)
