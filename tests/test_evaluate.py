"""wpjax.evaluate on tiny deterministic brax envs (written here) and policy stubs."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from wpjax import evaluate


class CounterEnv(Env):
    """obs = [t, last action]; done when t reaches a per-env deadline in [3, 12] drawn at reset."""

    max_steps = 20

    def reset(self, rng):
        done_at = jax.random.randint(rng, (), 3, 13)
        info = {"success": jnp.array(False), "a": jnp.float32(0), "done_at": done_at, "t": 0}
        info["t"] = jnp.int32(0)
        return State(None, jnp.zeros(2), jnp.float32(0), jnp.float32(0), {}, info)

    def step(self, state, action):
        t = state.info["t"] + 1
        a = action[0]
        info = dict(state.info, t=t, a=a, success=t >= 5)
        done = (t >= state.info["done_at"]).astype(jnp.float32)
        obs = jnp.stack([t.astype(jnp.float32), a])
        return state.replace(obs=obs, reward=t.astype(jnp.float32), done=done, info=info)

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "toy"


class PointEnv(Env):
    """1-D point, target 1: x <- x + clip(a, -0.2, 0.2); reward 1 - |x-1|; success |x-1|<0.05."""

    max_steps = 30

    def reset(self, rng):
        x = jax.random.uniform(rng, (), minval=-1.0, maxval=0.5)
        info = {"success": jnp.array(False), "dist": jnp.abs(x - 1.0)}
        return State(None, jnp.array([x]), jnp.float32(0), jnp.float32(0), {}, info)

    def step(self, state, action):
        x = state.obs[0] + jnp.clip(action[0], -0.2, 0.2)
        dist = jnp.abs(x - 1.0)
        info = {"success": dist < 0.05, "dist": dist}
        return state.replace(obs=jnp.array([x]), reward=1.0 - dist, done=jnp.float32(0), info=info)

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "toy"


@dataclasses.dataclass(frozen=True)
class EncodePolicy:
    """Chunk j = 1000 * hist[0, t] + 10 * hist[-1, t] + j: reveals the history and the order."""

    obs_horizon: int = 3
    action_horizon: int = 4

    def act(self, params, obs_history, *, key):
        j = jnp.arange(self.action_horizon + 2, dtype=jnp.float32)  # longer than the horizon
        return (1000 * obs_history[0, 0] + 10 * obs_history[-1, 0] + j)[:, None]


@dataclasses.dataclass(frozen=True)
class GainPolicy:
    """a = gain * (1 - x) + noise * N(0, 1), repeated over the chunk."""

    obs_horizon: int = 2
    action_horizon: int = 3

    def act(self, params, obs_history, *, key):
        a = params["gain"] * (1.0 - obs_history[-1, 0])
        a = a + params["noise"] * jax.random.normal(key, ())
        return jnp.full((self.action_horizon, 1), a)


def test_obs_history_and_chunk_order_hand_computed():
    env, pol = CounterEnv(), EncodePolicy()
    rec = evaluate.rollout(
        env, pol, {}, n_envs=5, key=jax.random.key(0), max_steps=20, info_keys=("a", "t")
    )
    a, t = np.asarray(rec.traces["a"]), np.asarray(rec.traces["t"])
    assert a.shape == (5, 20) and t.shape == (5, 20)
    to, ha = pol.obs_horizon, pol.action_horizon
    for e in range(5):
        n = int(rec.length[e])
        for s in range(n):
            c0 = (s // ha) * ha  # step at which this chunk was predicted = t of newest obs
            first = max(c0 - to + 1, 0)  # reset obs repeated to fill the history
            assert a[e, s] == 1000 * first + 10 * c0 + (s - c0), (e, s)
            assert t[e, s] == s + 1


def test_done_envs_freeze_and_stop_counting():
    env = CounterEnv()
    key = jax.random.key(3)
    rec = evaluate.rollout(
        env, EncodePolicy(), {}, n_envs=16, key=key, info_keys=("t",), final_info_keys=("t",)
    )
    reset_key = jax.random.split(key)[0]
    done_at = np.asarray(jax.vmap(env.reset)(jax.random.split(reset_key, 16)).info["done_at"])
    np.testing.assert_array_equal(rec.length, np.minimum(done_at, 20))
    np.testing.assert_array_equal(rec.final_info["t"], rec.length)
    assert bool(rec.done.all())  # all deadlines <= 12 < 20
    t = np.asarray(rec.traces["t"])
    for e in range(16):  # after done the trace repeats the frozen value
        assert (t[e, done_at[e] :] == done_at[e]).all()
    np.testing.assert_array_equal(rec.max_reward, rec.length)  # reward = t, increasing
    np.testing.assert_array_equal(rec.final_reward, rec.length)
    np.testing.assert_array_equal(rec.success, rec.length >= 5)


def test_max_steps_truncates_and_not_multiple_of_horizon():
    rec = evaluate.rollout(CounterEnv(), EncodePolicy(), {}, n_envs=4, key=jax.random.key(1),
                           max_steps=2, info_keys=("t",))
    np.testing.assert_array_equal(rec.length, 2)
    assert not bool(rec.done.any())
    assert rec.traces["t"].shape == (4, 2)


def _point_params(n=None):
    p = {"gain": jnp.float32(0.5), "noise": jnp.float32(0.05)}
    if n is None:
        return p
    return {"gain": jnp.linspace(0.1, 0.9, n), "noise": jnp.full((n,), 0.05)}


def test_same_key_same_numbers_and_success():
    env, pol = PointEnv(), GainPolicy()
    run = evaluate.make_rollout(env, pol, n_envs=32, info_keys=("dist",))  # compiled once
    r1 = run(_point_params(), jax.random.key(7))
    r2 = run(_point_params(), jax.random.key(7))
    r3 = run(_point_params(), jax.random.key(8))
    r0 = evaluate.rollout(env, pol, _point_params(), key=jax.random.key(7), n_envs=32,
                          info_keys=("dist",))  # the one-call form: the same program
    for a, b in zip(jax.tree.leaves(r0), jax.tree.leaves(r1)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(r1), jax.tree.leaves(r2)):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(r1.max_reward, r3.max_reward)
    assert float(r1.success.mean()) > 0.5
    assert np.all(np.asarray(r1.max_reward) <= 1.0)
    s = r1.summary()
    assert s["n_episodes"] == 32 and 0 <= s["success_rate"] <= 1


def test_rollout_seeds_equals_loop_and_records_states():
    env, pol = PointEnv(), GainPolicy()
    params = _point_params(3)
    key = jax.random.key(11)
    kw = dict(n_envs=8, info_keys=("dist",), record_states=2)
    rs = evaluate.rollout_seeds(env, pol, params, key=key, **kw)
    assert rs.max_reward.shape == (3, 8)
    assert rs.states.shape == (3, 2, env.max_steps + 1, 1)
    keys = jax.random.split(key, 3)
    run = evaluate.make_rollout(env, pol, **kw)
    for i in range(3):
        p_i = jax.tree.map(lambda x, i=i: x[i], params)
        r = run(p_i, keys[i])
        np.testing.assert_allclose(rs.max_reward[i], r.max_reward, rtol=1e-6)
        np.testing.assert_array_equal(rs.length[i], r.length)
        np.testing.assert_allclose(rs.traces["dist"][i], r.traces["dist"], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(rs.states[i], r.states, rtol=1e-6, atol=1e-6)
    # recorded state 0 is the reset obs, state t+1 the obs after step t: |x - 1| = dist
    np.testing.assert_allclose(
        np.abs(rs.states[:, :, 1:, 0] - 1.0), rs.traces["dist"][:, :2], rtol=1e-5, atol=1e-6
    )


def test_init_state_and_errors():
    env, pol = PointEnv(), GainPolicy()
    init = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 4))
    init = init.replace(obs=jnp.full((4, 1), 0.9))
    rec = evaluate.rollout(env, pol, _point_params(), n_envs=4, key=jax.random.key(0),
                           init_state=init, max_steps=1)
    assert np.all(np.asarray(rec.success))  # 0.9 + 0.05ish -> within 0.05 of 1
    with pytest.raises(ValueError, match="info_keys"):
        evaluate.rollout(env, pol, _point_params(), n_envs=2, key=jax.random.key(0),
                         info_keys=("nope",))
    with pytest.raises(ValueError, match="n_envs"):
        evaluate.rollout(env, pol, _point_params(), n_envs=0, key=jax.random.key(0))
    with pytest.raises(TypeError, match="policy"):
        evaluate.rollout(env, object(), {}, n_envs=2, key=jax.random.key(0))
    with pytest.raises(ValueError, match="n_seeds"):
        bad = {"gain": jnp.ones(3), "noise": jnp.ones(2)}
        evaluate.rollout_seeds(env, pol, bad, n_envs=2, key=jax.random.key(0))
    with pytest.raises(TypeError, match="rollout_seeds"):
        evaluate.rollout(env, pol, _point_params(), n_envs=2, key=jax.random.key(0), n_seeds=2)
    with pytest.raises(TypeError, match="leading axis of params_stacked"):
        evaluate.rollout_seeds(env, pol, _point_params(3), n_envs=2, key=jax.random.key(0),
                               n_seeds=3)
    with pytest.raises(TypeError, match="unexpected keyword"):  # a misspelt option is named
        evaluate.rollout(env, pol, _point_params(), n_envs=2, key=jax.random.key(0),
                         info_key=("dist",))


class GoalEnv(PointEnv):
    """PointEnv that says what its evaluation needs: 7-step episodes, success under "near",
    the final distance, its own metric."""

    max_steps = 30  # the spec wins over the attribute

    @property
    def eval_spec(self):
        def metrics(rec):
            return {"final_dist": jnp.mean(rec.final_info["dist"], axis=-1),
                    **evaluate.reward_metrics(rec)}

        return evaluate.EvalSpec(episode_length=7, success_key="near",
                                 final_info_keys=("dist",), metrics=metrics)

    def reset(self, rng):
        s = super().reset(rng)
        return s.replace(info={**s.info, "near": s.info["dist"] < 0.5})

    def step(self, state, action):
        s = super().step(state, action)
        return s.replace(info={**s.info, "near": s.info["dist"] < 0.5})


def test_rollout_defaults_come_from_the_envs_eval_spec():
    """`rollout_seeds(env, policy, params, n_envs=..., key=...)` evaluates as the env's
    eval_spec says (episode length, success key, final info), an explicit option wins, and
    the spec's metrics read the records."""
    env, pol = GoalEnv(), GainPolicy()
    params = _point_params(2)
    rec = evaluate.rollout_seeds(env, pol, params, n_envs=3, key=jax.random.key(1))
    assert np.all(np.asarray(rec.length) == 7) and set(rec.final_info) == {"dist"}
    near = evaluate.rollout_seeds(env, pol, params, n_envs=3, key=jax.random.key(1),
                                  success_key="success", final_info_keys=(), max_steps=5)
    assert np.all(np.asarray(near.length) == 5) and near.final_info == {}
    assert np.asarray(rec.success).mean() > np.asarray(near.success).mean()  # 'near' is easier
    m = env.eval_spec.metrics(rec)
    assert set(m) == {"final_dist", "score", "success"} and m["score"].shape == (2,)
    np.testing.assert_allclose(m["success"], np.asarray(rec.success).mean(axis=1))
    # an env without a spec keeps the old defaults: its max_steps, "success", no final info
    plain = evaluate.rollout(PointEnv(), pol, _point_params(), n_envs=2, key=jax.random.key(0))
    assert int(plain.length[0]) == PointEnv.max_steps and plain.final_info == {}
    with pytest.raises(ValueError, match="episode_length must be an int >= 1"):
        evaluate.EvalSpec(episode_length=0)
