"""Push-T MJX env: coverage geometry, physics sanity, bad actions, reset distribution, API."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import physics_bounds as PB
from envs import pusht as P


@pytest.fixture(scope="module")
def env() -> P.PushT:
    return P.PushT()


@pytest.fixture(scope="module")
def reset(env):
    """Jitted batched reset: keys (B, 2) -> State (one compile per B; eager MJX under vmap
    dispatches op by op and took a minute for 8 envs)."""
    return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="module")
def roll(env):
    """Jitted batched rollout: state5 (B, 5), actions (B, T, 2), legacy (B,) bool ->
    (state after reset, per-step dict of (B, T, ...)). One compile per (B, T)."""

    def one(s5, acts, legacy):
        st = env.reset_to_state(s5, legacy=legacy)

        def f(s, a):
            s = env.step(s, a)
            return s, {
                "pose": P.cog_to_pose(s.pipeline_state["cog_pose"]),
                "agent": s.info["agent_pos"],
                "obs": s.obs,
                "coverage": s.info["coverage"],
                "done": s.done,
            }

        return st, jax.lax.scan(f, st, acts)[1]

    f = jax.jit(jax.vmap(one))
    def call(s5, acts, legacy=None):
        legacy = jnp.ones(s5.shape[0], bool) if legacy is None else legacy
        s5, acts = jnp.asarray(s5).astype(jnp.float32), jnp.asarray(acts).astype(jnp.float32)
        return f(s5, acts, jnp.asarray(legacy).astype(bool))

    return call


B, T = 4, 30  # the shape most tests share (one compile)


def _tee_shapely(pose):
    sg = pytest.importorskip("shapely.geometry")
    x, y, a = (float(v) for v in pose)
    c, s = np.cos(a), np.sin(a)
    polys = []
    for cx, cy, hw, hh in P.T_BOXES:
        pts = [(cx - hw, cy - hh), (cx + hw, cy - hh), (cx + hw, cy + hh), (cx - hw, cy + hh)]
        polys.append(sg.Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in pts]))
    return sg.MultiPolygon(polys)


# ----------------------------------------------------------------------------- coverage
def test_coverage_goal_is_one_and_disjoint_is_zero():
    assert float(P.coverage(jnp.asarray(P.GOAL_POSE))) == pytest.approx(1.0, abs=1e-6)
    for pose in ([60.0, 60.0, 0.0], [450.0, 450.0, 1.0], [256.0, 450.0, np.pi / 4]):
        assert float(P.coverage(jnp.asarray(pose))) == 0.0
    # a full turn is the same pose
    g = jnp.asarray(P.GOAL_POSE) + jnp.array([0.0, 0.0, 2 * np.pi])
    assert float(P.coverage(g)) == pytest.approx(1.0, abs=1e-5)


def test_coverage_matches_shapely_on_random_poses():
    rng = np.random.default_rng(0)
    n = 400
    poses = np.stack(
        [256 + rng.normal(0, 40, n), 256 + rng.normal(0, 40, n), rng.uniform(-7, 7, n)], 1
    ).astype(np.float32)
    goal = _tee_shapely(P.GOAL_POSE)
    ref = np.array([goal.intersection(_tee_shapely(p)).area / goal.area for p in poses])
    got = np.asarray(jax.jit(jax.vmap(P.coverage))(poses))
    assert (ref > 0.01).sum() > n // 2
    err = np.abs(got - ref)
    assert err.max() < 1e-5
    big = ref > 0.01
    assert (err[big] / ref[big]).max() < 1e-4


def test_coverage_bad_shape_names_argument():
    with pytest.raises(ValueError, match="block_pose"):
        P.coverage(jnp.zeros(4))


def test_keypoints_follow_pose():
    kp = np.asarray(P.keypoints(jnp.array([100.0, 200.0, 0.0])))
    np.testing.assert_allclose(kp, P.KEYPOINTS_LOCAL + np.array([100.0, 200.0]), atol=1e-4)
    kp = np.asarray(P.keypoints(jnp.array([0.0, 0.0, np.pi / 2])))
    loc = P.KEYPOINTS_LOCAL
    np.testing.assert_allclose(kp, np.stack([-loc[:, 1], loc[:, 0]], 1), atol=1e-4)


def test_observation_of_the_original_state_is_the_env_obs(reset):
    # the env's obs is `observation` of its 5-d state (angle wrapped there: same keypoints)
    st = reset(jax.random.split(jax.random.PRNGKey(3), 8))
    obs = np.asarray(jax.vmap(P.observation)(st.info["state"]))
    np.testing.assert_allclose(obs, np.asarray(st.obs), atol=1e-3)
    with pytest.raises(ValueError, match="state5"):
        P.observation(jnp.zeros(4))


def test_pose_cog_roundtrip():
    pose = jnp.array([200.0, 300.0, 1.3])
    np.testing.assert_allclose(P.cog_to_pose(P.pose_to_cog(pose)), pose, atol=1e-4)
    np.testing.assert_allclose(P.pose_to_cog(jnp.array([0.0, 0.0, 0.0])), [0, 45, 0])


# ----------------------------------------------------------------------------- reset
def test_reset_distribution_ranges(env, reset):
    keys = jax.random.split(jax.random.PRNGKey(0), 512)
    s5 = np.asarray(jax.vmap(lambda k: P.sample_initial_state(key=k))(keys))
    assert np.all(s5[:, :2] == np.round(s5[:, :2]))
    assert s5[:, :2].min() >= 50 and s5[:, :2].max() <= 449
    assert s5[:, 2:4].min() >= 100 and s5[:, 2:4].max() <= 399
    assert s5[:, :4].max() > 380  # the whole range is used
    ang = s5[:, 4]
    assert abs(ang.mean() + np.pi) < 0.8 and 5.0 < ang.std() < 7.5  # N(-pi, (2 pi)^2)
    st = reset(keys[:8])
    assert st.obs.shape == (8, 20) and st.obs.shape[-1] == env.observation_size
    assert env.action_size == 2
    assert np.all(np.asarray(st.info["step"]) == 0)


def test_reset_to_state_legacy_and_plain(roll):
    s5 = jnp.tile(jnp.array([[40.0, 40.0, 300.0, 250.0, 1.0]]), (B, 1))  # agent far away
    legacy = jnp.array([False, True, False, True])
    st, _ = roll(s5, jnp.full((B, T, 2), 40.0), legacy)
    pose = np.asarray(st.info["block_pose"])
    np.testing.assert_allclose(pose[0], [300, 250, 1.0], atol=1e-3)  # plain: exactly as given
    r = np.array([[np.cos(1.0), -np.sin(1.0)], [np.sin(1.0), np.cos(1.0)]])
    want = np.array([300.0, 250.0]) + np.array([0, 45.0]) - r @ np.array([0, 45.0])
    np.testing.assert_allclose(pose[1, :2], want, atol=1e-3)  # legacy: set at angle 0, turned
    np.testing.assert_allclose(pose[1, 2], 1.0, atol=1e-5)
    np.testing.assert_allclose(st.info["state"][:, :2], np.full((B, 2), 40.0))
    with pytest.raises(ValueError, match="state5"):
        P.PushT().reset_to_state(jnp.zeros(4))


# ----------------------------------------------------------------------------- physics
def test_block_does_not_move_without_contact(roll):
    # block at the centre, agent wanders in the top-left corner, far from it
    s5 = jnp.tile(jnp.array([[60.0, 60.0, 300.0, 300.0, 0.3]]), (B, 1))
    acts = jax.random.uniform(jax.random.PRNGKey(0), (B, T, 2), minval=20, maxval=120)
    _, out = roll(s5, acts)
    pose = np.asarray(out["pose"])
    np.testing.assert_allclose(pose, np.broadcast_to(pose[:, :1], pose.shape), atol=1e-4)


def _corners(pose):
    return np.asarray(jax.vmap(P._box_corners)(pose.reshape(-1, 3))).reshape(-1, 2)


def test_block_stopped_by_walls_agent_passes_through(roll):
    # push the block sideways into the left / right wall, the agent's target beyond the wall:
    # the wall stops the block, which turns and escapes along it (as in pymunk: the same
    # starts end at (78.5, 129.4, 0.5) and (434.2, 129.2, -0.5) there); the agent goes on.
    # The first, fast contact overshoots into the wall by ~15 px, as in pymunk (-7.9 there).
    s5 = jnp.array([[300.0, 256.0, 80.0, 230.0, 0.0], [200.0, 256.0, 420.0, 230.0, 0.0]] * 2)
    goals = jnp.array([[0.0, 256.0], [512.0, 256.0]] * 2)
    acts = jnp.repeat(goals[:, None], T, 1)
    _, out = roll(s5, acts)
    pose = np.asarray(out["pose"])
    c_all, c_late = _corners(pose), _corners(pose[:, 8:])
    assert c_all.min() > P.WALL_LO - 20 and c_all.max() < P.WALL_HI + 20
    assert c_late.min() > P.WALL_LO - 0.5 and c_late.max() < P.WALL_HI + 0.5
    assert np.all(np.abs(pose[0, -1] - [78.5, 129.4, 0.5]) < [3, 3, 0.05]), pose[0, -1]
    assert np.all(np.abs(pose[1, -1] - [434.2, 129.2, -0.5]) < [8, 5, 0.1]), pose[1, -1]
    agent = np.asarray(out["agent"])[:, -1]
    assert agent[0, 0] < P.WALL_LO and agent[1, 0] > P.WALL_HI  # the agent is not stopped


def test_push_moves_block_and_turns_it_off_centre(roll):
    # a centred push from below the stem moves the block up without turning it
    s5 = jnp.array([[256.0, 420.0, 256.0, 250.0, 0.0], [268.0, 420.0, 256.0, 250.0, 0.0]] * 2)
    tx = jnp.array([256.0, 268.0, 256.0, 268.0])
    acts = jnp.stack([jnp.broadcast_to(tx[:, None], (B, T)), jnp.full((B, T), 300.0)], -1)
    _, out = roll(s5, acts, jnp.zeros(B, bool))
    pose = np.asarray(out["pose"])
    assert pose[0, -1, 1] < 250.0 - 20  # moved up (y down)
    assert abs(pose[0, -1, 2]) < 0.02 and abs(pose[0, -1, 0] - 256.0) < 1.0
    assert abs(pose[1, -1, 2]) > 0.05  # an off-centre push turns it


def test_no_nan_random_and_bad_actions(roll):
    b, t = 100, 100  # 10,000 control steps
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
    s5 = jax.vmap(lambda k: P.sample_initial_state(key=k))(jax.random.split(k1, b))
    acts = jax.random.uniform(k2, (b, t, 2), minval=-100.0, maxval=612.0)
    bad = jax.random.uniform(k3, (b, t, 2))
    acts = jnp.where(bad < 0.03, jnp.nan, acts)
    acts = jnp.where((bad > 0.03) & (bad < 0.04), jnp.inf, acts)
    acts = jnp.where((bad > 0.04) & (bad < 0.05), -1e9, acts)
    _, out = roll(s5, acts)
    for k, v in out.items():
        assert np.isfinite(np.asarray(v)).all(), k
    agent = np.asarray(out["agent"])
    assert agent.min() > -20 and agent.max() < 532  # targets clipped to the workspace
    cov = np.asarray(out["coverage"])
    assert cov.min() >= 0.0 and cov.max() <= 1.0
    # (no wall bound here: a kinematic agent that squeezes the block against a wall pushes it
    # into the wall, in the original too; the bounds are tested below, docs/pusht.md,
    # "Physics bounds")


def test_nan_action_holds_position_and_done(roll):
    s5 = jnp.tile(jnp.array([[100.0, 100.0, 300.0, 300.0, 0.0]]), (B, 1))
    acts = jnp.full((B, T, 2), jnp.nan).at[:, 0].set(jnp.array([150.0, 100.0]))
    acts = acts.at[1, 1:, 0].set(200.0)  # env 1: only y is NaN -> x still follows
    _, out = roll(s5, acts)
    agent = np.asarray(out["agent"])
    assert np.isfinite(agent).all()
    # after the NaN the agent decelerates towards where it was: bounded drift, then at rest
    assert np.linalg.norm(agent[0, -1] - agent[0, 0]) < 30
    np.testing.assert_allclose(agent[0, -1], agent[0, -2], atol=0.05)
    assert abs(agent[1, -1, 0] - 200.0) < 1.0
    assert not np.asarray(out["done"]).any()  # max_steps 300 > T


def test_bad_shapes_and_done_at_max_steps():
    env = P.PushT(max_steps=3)
    s5 = jnp.array([50.0, 50.0, 256.0, 256.0, np.pi / 4])

    @jax.jit
    def run(s5):
        st = env.reset_to_state(s5, legacy=False)
        return jax.lax.scan(lambda s, a: (env.step(s, a), s), st, jnp.full((3, 2), 50.0))

    st, hist = run(s5)
    np.testing.assert_array_equal(np.asarray(hist.done), [0, 0, 0])
    assert float(st.done) == 1.0
    assert float(st.info["coverage"]) == pytest.approx(1.0, abs=1e-5)
    assert float(st.reward) == 1.0 and float(st.info["success"]) == 1.0
    assert float(st.info["max_coverage"]) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="max_steps"):
        P.PushT(max_steps=0)
    with pytest.raises(ValueError, match="action"):
        env.step(st, jnp.zeros(3))


def test_original_seed_state_matches_numpy_legacy_draw():
    s = P.original_seed_state(100000)
    rs = np.random.RandomState(100000)
    want = [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400), rs.randint(100, 400)]
    np.testing.assert_array_equal(s[:4], want)
    assert s.shape == (5,) and np.isfinite(s).all()


def _penetrating(env: P.PushT, agent, cog_pose) -> jax.Array:
    """Number of penetrating contact rows at (agent (2,), cog_pose (3,)), pixels."""
    from mujoco import mjx

    qpos = jnp.concatenate([agent * P._S, cog_pose[:2] * P._S, cog_pose[2:3]])
    d = mjx.forward(env.model, env._data0.replace(qpos=qpos))
    return jnp.sum(d._impl.contact.dist < 0)


def test_max_contacts_keeps_the_solve_while_few_penetrate():
    # States around the walls and the agent (block COG within 60 px of a wall or corner, agent
    # near the block, moving): the solve with the 16 deepest contact rows equals the solve
    # with all 34 wherever at most 16 penetrate; with 4 rows it does not (the states exercise
    # the walls).
    full, kept, few = P.PushT(max_contacts=None), P.PushT(), P.PushT(max_contacts=4)
    assert full._data0._impl.contact.dist.shape == (P.N_CONTACT_ROWS,)
    assert kept._data0._impl.contact.dist.shape == (P.MAX_CONTACTS,)
    rng = np.random.default_rng(0)
    n = 512
    side = rng.integers(0, 2, size=(n, 2))
    cog = np.where(side, rng.uniform(445, 500, (n, 2)), rng.uniform(10, 65, (n, 2)))
    cog[: n // 4, 1] = rng.uniform(100, 400, n // 4)  # one wall only
    pose = np.concatenate([cog, rng.uniform(-np.pi, np.pi, (n, 1))], 1).astype(np.float32)
    agent = (cog + rng.normal(0, 40, (n, 2))).astype(np.float32)
    vel = rng.normal(0, 300, (n, 2)).astype(np.float32)
    solve = {k: jax.jit(jax.vmap(e._solve)) for k, e in (("full", full), ("kept", kept),
                                                            ("few", few))}
    v = {k: np.asarray(f(agent, vel, pose)) for k, f in solve.items()}
    count = np.asarray(jax.jit(jax.vmap(lambda a, p: _penetrating(full, a, p)))(agent, pose))
    ok = count <= P.MAX_CONTACTS
    assert ok.mean() > 0.95 and (count > 4).sum() > 50, np.bincount(count)
    scale = np.abs(v["full"]).max(axis=1, keepdims=True) + 1.0
    np.testing.assert_allclose(v["kept"][ok] / scale[ok], v["full"][ok] / scale[ok], atol=1e-4)
    assert np.abs(v["few"] - v["full"]).max(axis=1)[count > 4].max() > 1.0
    with pytest.raises(ValueError, match="max_contacts"):
        P.PushT(max_contacts=0)


# ----------------------------------------------------------------------------- wall bounds
def test_wall_penetration_is_the_exact_depth_beyond_the_wall_faces():
    wp = P.wall_penetration
    assert float(wp(jnp.array([256.0, 100.0, 0.0]))) == 0.0
    assert float(wp(jnp.array([256.0, 2.0, 0.0]))) == pytest.approx(5.0, abs=1e-4)  # top edge
    assert float(wp(jnp.array([2.0, 256.0, 0.0]))) == pytest.approx(65.0, abs=1e-4)  # x = -58
    # a quarter turn puts the stem at x in [pose x - 120, pose x - 30]
    assert float(wp(jnp.array([100.0, 256.0, np.pi / 2]))) == pytest.approx(27.0, abs=1e-3)
    # against shapely's bounds of the same T on random poses near the walls
    rng = np.random.default_rng(1)
    poses = np.stack([rng.uniform(-20, 530, 200), rng.uniform(-20, 530, 200),
                      rng.uniform(-7, 7, 200)], 1).astype(np.float32)
    got = np.asarray(jax.jit(jax.vmap(wp))(poses))
    want = []
    for p in poses:
        x0, y0, x1, y1 = _tee_shapely(p).bounds
        want.append(max(P.WALL_LO - x0, P.WALL_LO - y0, x1 - P.WALL_HI, y1 - P.WALL_HI, 0.0))
    assert (np.asarray(want) > 0).mean() > 0.5
    np.testing.assert_allclose(got, want, atol=2e-3)
    with pytest.raises(ValueError, match="block_pose"):
        wp(jnp.zeros(2))


def _legacy_state(agent, pose) -> np.ndarray:
    """The original's 5-d state whose legacy placement puts the T origin at pose (x, y, angle)."""
    x, y, a = pose
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    xy = np.array([x, y]) - np.array([0, 45.0]) + r @ np.array([0, 45.0])
    return np.r_[agent, xy, a]


def _quarter_turn(p) -> np.ndarray:
    """A point turned by a quarter turn about the window centre (+y down)."""
    return np.array([P.WINDOW - p[1], p[0]])


@pytest.fixture(scope="module")
def squeezes() -> tuple[np.ndarray, np.ndarray]:
    """B starts and (B, T, 2) actions: the agent drives the stem of the T into a wall (its
    target on the border behind the block) for 15 steps, then retreats to the far border; the
    same squeeze turned by quarter turns about the window centre, one per wall."""
    agent, pose, target = np.array([256.0, 230.0]), np.array([256.0, 60.0, 0.0]), [256.0, 0.0]
    starts, actions = [], []
    for _ in range(B):
        starts.append(_legacy_state(agent, pose))
        target = np.asarray(target)
        actions.append(np.r_[np.tile(target, (15, 1)), np.tile(P.WINDOW - target, (T - 15, 1))])
        agent, target = _quarter_turn(agent), _quarter_turn(target)
        pose = np.r_[_quarter_turn(pose), pose[2] + np.pi / 2]
    return np.array(starts, np.float32), np.array(actions, np.float32)


def _depth(poses) -> np.ndarray:
    return np.asarray(jax.jit(jax.vmap(jax.vmap(P.wall_penetration)))(poses))


def test_a_squeezed_block_returns_inside_the_walls(roll, squeezes):
    # The kinematic agent presses the block into the wall, as in the original; the wall contact
    # keeps pushing it back and it slides off the agent (the original leaves it stuck, below).
    _, out = roll(*squeezes)
    depth = _depth(out["pose"])
    assert (depth[:, :15].max(axis=1) > 20).all()  # every squeeze presses the block in
    assert depth.max() < 45, depth.max(axis=1)
    assert depth[:, -5:].max() < 0.5, depth[:, -5:]


@pytest.fixture(scope="module")
def extreme(roll):
    """100 random starts under extreme actions (a window corner as the target, drawn anew
    every step) for 100 steps: (starts, actions, (100, 100) wall penetration)."""
    starts = PB.pusht_starts(key=jax.random.PRNGKey(1), n_envs=100)
    actions = np.asarray(PB.make_actions("pusht", "extreme", key=jax.random.PRNGKey(0),
                                         n_envs=100, n_steps=100))
    _, out = roll(starts, actions)  # the shape of test_no_nan_random_and_bad_actions
    return starts, actions, _depth(out["pose"]), np.asarray(out["pose"])


def test_extreme_actions_bound_the_wall_penetration(extreme):
    _, _, depth, pose = extreme
    stats = PB.pusht_summary(depth)
    # docs/pusht.md, "Physics bounds": at most 59 px over 256 envs x 300 steps
    assert stats["max_px"] < 75 and stats["steps_over_2px"] < 0.1, stats
    assert stats["median_env_max_px"] > 2  # the actions do press blocks into walls
    cog = np.asarray(jax.vmap(jax.vmap(P.pose_to_cog))(pose))[..., :2]
    assert cog.min() > P.WALL_LO and cog.max() < P.WALL_HI  # no block is pushed out


def test_wall_penetration_against_the_original(extreme, squeezes):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pytest.importorskip("gym_pusht", reason="the original Push-T: pip install gym-pusht")
    starts, actions, depth, _ = extreme
    n = 32
    ours, orig = PB.pusht_summary(depth[:n]), PB.pusht_summary(
        PB.original_pusht_wall_penetration(starts[:n], actions[:n]))
    # the original lets blocks into the walls more often, and deeper
    assert ours["steps_over_2px"] < 0.7 * orig["steps_over_2px"], (ours, orig)
    assert ours["max_px"] < orig["max_px"], (ours, orig)
    # the squeeze: the original leaves the block stuck in the wall (30-34 px) in most turns
    stuck = PB.original_pusht_wall_penetration(*squeezes)[:, -1]
    assert (stuck > 20).sum() >= 2, stuck
