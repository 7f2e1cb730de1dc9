"""experiments.original_pusht against a direct loop over one gym-pusht env (needs gym-pusht)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import original_pusht as O

pytest.importorskip("gym_pusht", reason="the original env: pip install gym-pusht (dev extra)")


class PushTowardsBlock:
    """A deterministic policy of the Policy interface: the target is the block's keypoint mean
    plus a per-seed offset (params['offset'] (2,)); 8 steps per call, 2 observations."""

    obs_horizon = 2
    action_horizon = 8

    def act(self, params, obs, *, key):
        centre = obs[-1, :18].reshape(9, 2).mean(axis=0)
        return jnp.tile((centre + params["offset"])[None], (8, 1))


def _direct(policy, offset, start, max_steps):
    """One episode, one env, step by step: (best reward, success, length)."""
    from envs import pusht as P

    env = O.make_env("state")
    obs, _ = env.reset(options={"reset_to_state": start})
    hist, best, success, length, done = [obs, obs], 0.0, False, 0, False
    while not done:
        o = jax.vmap(P.observation)(jnp.asarray(np.stack(hist[-2:]), jnp.float32))
        actions = np.asarray(policy.act({"offset": jnp.asarray(offset)}, o, key=None))
        for a in actions:
            obs, r, term, trunc, info = env.step(a.astype(np.float32))
            hist.append(obs)
            length += 1
            best = max(best, float(r))
            success |= bool(info["is_success"])
            done = bool(term or trunc) or length >= max_steps
            if done:
                break
    env.close()
    return best, success, length


def test_batched_rollouts_equal_a_direct_loop_per_env():
    assert O.unavailable() is None
    policy = PushTowardsBlock()
    starts = O.protocol_starts(range(100_000, 100_003))
    offsets = np.array([[0.0, 0.0], [10.0, 5.0]], np.float32)
    res = O.evaluate(policy, {"offset": jnp.asarray(offsets)}, starts,
                     key=jax.random.PRNGKey(0), processes=2, max_steps=40)
    assert res["max_reward"].shape == res["success"].shape == (2, 3)
    np.testing.assert_allclose(res["score"], res["max_reward"].mean(axis=1))
    assert res["max_reward"].max() > 0  # some pushes reach the goal region
    for s in range(2):
        for i in range(3):
            best, success, length = _direct(policy, offsets[s], starts[i], 40)
            assert res["max_reward"][s, i] == pytest.approx(best, abs=1e-12)
            assert res["success"][s, i] == float(success)
            assert res["length"][s, i] == length


def test_bad_inputs_name_the_argument():
    policy = PushTowardsBlock()
    with pytest.raises(ValueError, match="starts must have shape"):
        O.evaluate(policy, {"offset": jnp.zeros((1, 2))}, np.zeros((3, 4)),
                   key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="leading seed axis"):
        O.evaluate(policy, {"offset": jnp.zeros((2, 2)), "x": jnp.zeros((3,))},
                   np.zeros((1, 5)), key=jax.random.PRNGKey(0))


def test_the_protocol_starts_are_dps_test_seeds():
    from envs import pusht as P

    starts = O.protocol_starts([100_000, 100_049])
    np.testing.assert_allclose(starts[1], P.original_seed_state(100_049))
    assert starts.dtype == np.float64
