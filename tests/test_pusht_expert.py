"""Push-T expert: solves a fixed set of starts; collect() returns the documented dataset format."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from envs import pusht as P
from envs import pusht_expert as E

# fixed (legacy) starts: agent x, y, block x, y, angle
STARTS = np.array(
    [
        [100.0, 400.0, 150.0, 300.0, 2.5],
        [400.0, 100.0, 350.0, 150.0, -1.0],
        [256.0, 450.0, 250.0, 120.0, 4.0],
    ],
    dtype=np.float32,
)


@pytest.fixture(scope="module")
def data() -> dict:
    return E.collect(3, key=jax.random.PRNGKey(0), batch=3, starts=STARTS)


def test_expert_solves_fixed_starts(data):
    meta = json.loads(data["meta"])
    assert meta["n_tried"] == 3 and meta["success"] == [True, True, True]
    ends = data["episode_ends"]
    lengths = np.diff(np.r_[0, ends])
    assert ends.dtype == np.int64 and len(ends) == 3 and ends[-1] == len(data["obs"])
    assert lengths.min() > 10 and lengths.max() <= 300
    # the last recorded state of each episode is at (or just past) success
    for e in ends:
        assert float(P.coverage(data["state"][e - 1, 2:])) > 0.9


def test_collect_is_deterministic(data):
    again = E.collect(3, key=jax.random.PRNGKey(0), batch=3, starts=STARTS)
    for name in ("obs", "action", "state", "episode_ends"):
        np.testing.assert_array_equal(again[name], data[name])


def test_collect_format(data):
    n = len(data["obs"])
    assert data["obs"].shape == (n, 20) and data["obs"].dtype == np.float32
    assert data["action"].shape == (n, 2) and data["action"].dtype == np.float32
    assert data["state"].shape == (n, 5) and data["state"].dtype == np.float32
    assert set(data) == {"obs", "action", "episode_ends", "state", "meta"}
    assert np.isfinite(data["obs"]).all() and np.isfinite(data["action"]).all()
    assert data["action"].min() >= 0 and data["action"].max() <= 512
    # obs = keypoints of the state's block pose + agent position
    kp = np.asarray(jax.vmap(P.keypoints)(data["state"][:, 2:])).reshape(n, 18)
    np.testing.assert_allclose(data["obs"][:, :18], kp, atol=1e-2)
    np.testing.assert_allclose(data["obs"][:, 18:], data["state"][:, :2], atol=1e-4)
    # the first state of each episode is the (legacy-placed) start
    first = np.r_[0, data["episode_ends"][:-1]]
    np.testing.assert_allclose(data["state"][first, :2], STARTS[:, :2], atol=1e-3)
    meta = json.loads(data["meta"])
    assert meta["env"] == "pusht-mjx" and meta["extra_steps"] == 5


def test_collect_bad_arguments():
    with pytest.raises(ValueError, match="n_episodes"):
        E.collect(0, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="starts"):
        E.collect(1, key=jax.random.PRNGKey(0), starts=np.zeros((2, 4)))


@pytest.mark.slow
def test_expert_success_rate_and_determinism():
    key = jax.random.PRNGKey(7)
    a = E.collect(16, key=key, batch=16, max_attempts=16)
    b = E.collect(16, key=key, batch=16, max_attempts=16)
    np.testing.assert_array_equal(a["action"], b["action"])
    meta = json.loads(a["meta"])
    assert meta["n_success"] >= 14  # >= 90 % measured on 200+ starts (docs/pusht.md)
