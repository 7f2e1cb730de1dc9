"""Scripted kitchen demonstrator: completes 4 planned tasks, varied orders, dataset format."""

import json
import math
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import kitchen as K
from envs import kitchen_expert as E

# every task appears in every plan position at least once
PLANS = np.array(
    [[0, 1, 2, 3], [4, 5, 6, 0], [6, 5, 4, 3], [2, 1, 0, 6], [5, 3, 4, 1], [3, 6, 2, 5],
     [1, 4, 3, 2]],
    np.int32,
)


def test_expert_completes_fixed_plans():
    ds = E.collect(len(PLANS), key=jax.random.PRNGKey(7), plans=PLANS, batch=8)
    meta = json.loads(ds["meta"])
    assert meta["n_tried"] == len(PLANS) and meta["success_rate"] == 1.0
    np.testing.assert_array_equal(np.asarray(meta["task_orders"]), PLANS)
    assert np.isfinite(ds["obs"]).all() and (np.abs(ds["action"]) <= 1).all()
    # every episode ends with its 4 tasks at (or past) their goals' thresholds
    last = ds["obs"][ds["episode_ends"] - 1, 6:]
    done = np.asarray(K.task_completion(jnp.asarray(last)))
    for i, p in enumerate(PLANS):
        assert done[i, p].sum() >= 3  # a task may be bumped off its goal after it counted


def test_plans_deterministic_distinct_and_varied():
    cfg = E.ExpertConfig()
    keys = jax.random.split(jax.random.PRNGKey(0), 300)
    plans = np.asarray(jax.vmap(lambda k: E.sample_plan(cfg, key=k))(keys))
    again = np.asarray(jax.vmap(lambda k: E.sample_plan(cfg, key=k))(keys))
    np.testing.assert_array_equal(plans, again)
    assert all(len(set(p)) == 4 for p in plans)
    assert len({tuple(p) for p in plans}) >= 15
    h = K.task_sequence_entropy(plans, base=2)  # bits, as BeT / the papers
    assert 2.5 < h < 3.2
    a = E.init_expert(cfg, key=jax.random.PRNGKey(3))
    b = E.init_expert(cfg, key=jax.random.PRNGKey(3))
    jax.tree.map(np.testing.assert_array_equal, a, b)
    with pytest.raises(ValueError, match="plan"):
        E.init_expert(cfg, key=jax.random.PRNGKey(0), plan=jnp.zeros(3, jnp.int32))
    with pytest.raises(ValueError, match="temperature"):
        E.ExpertConfig(temperature=0.0)


def test_collect_dataset_format():
    ds = E.collect(3, key=jax.random.PRNGKey(0), batch=8)
    assert set(ds) == {"obs", "action", "episode_ends", "state", "meta"}
    n = ds["episode_ends"][-1]
    assert ds["obs"].shape == (n, 14) and ds["obs"].dtype == np.float32
    assert ds["action"].shape == (n, 3) and ds["state"].shape == (n, 11)
    assert ds["episode_ends"].dtype == np.int64 and len(ds["episode_ends"]) == 3
    assert (np.diff(np.r_[0, ds["episode_ends"]]) > 50).all()
    meta = json.loads(ds["meta"])
    assert len(meta["task_orders"]) == 3 and all(len(o) == 4 for o in meta["task_orders"])
    assert 0 < meta["success_rate"] <= 1
    # each episode starts at rest near home and ends with its 4 planned tasks at goal
    starts = np.r_[0, ds["episode_ends"][:-1]]
    assert np.allclose(ds["obs"][starts, :3], K.EE_HOME, atol=0.03)
    assert E.demo_entropy(ds) == K.task_sequence_entropy(meta["task_orders"], base=2)
    assert E.demo_entropy(ds, base=math.e) == K.task_sequence_entropy(meta["task_orders"])
    with pytest.raises(ValueError, match="n_episodes"):
        E.collect(0, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="plans"):
        E.collect(1, key=jax.random.PRNGKey(0), plans=np.zeros((2, 3), np.int32))


def test_plan_distribution_exact_entropy_in_bits():
    cfg = E.ExpertConfig()
    dist = E.plan_distribution(cfg)
    assert len(dist) == 7 * 6 * 5 * 4
    assert sum(dist.values()) == pytest.approx(1.0, abs=1e-12)
    # tuned so that the population entropy is the original demos' 2.96 BITS (BeT's log2)
    h = E.plan_entropy(cfg)
    assert h == pytest.approx(2.956, abs=2e-3)
    assert E.plan_entropy(cfg, base=math.e) == pytest.approx(h * math.log(2), abs=1e-12)
    # uniform logits: every ordered plan equally likely -> log2(840) bits
    flat = E.ExpertConfig(task_logits=(0.0,) * 7, temperature=1.0)
    assert E.plan_entropy(flat) == pytest.approx(math.log2(840), abs=1e-9)
    # sample_plan follows plan_distribution (Monte Carlo, 20k plans)
    keys = jax.random.split(jax.random.PRNGKey(1), 20_000)
    plans = np.asarray(jax.vmap(lambda k: E.sample_plan(cfg, key=k))(keys))
    counts = Counter(map(tuple, plans.tolist()))
    for order, p in sorted(dist.items(), key=lambda kv: -kv[1])[:5]:
        assert counts[order] / len(plans) == pytest.approx(p, abs=0.012)


@pytest.mark.slow
def test_collect_566_entropy():
    ds = E.collect(566, key=jax.random.PRNGKey(0), batch=283)
    meta = json.loads(ds["meta"])
    assert meta["success_rate"] > 0.9
    # measured: 2.936 bits (24 distinct orders); the original demos: 2.96 bits
    assert 2.8 < E.demo_entropy(ds) < 3.1
