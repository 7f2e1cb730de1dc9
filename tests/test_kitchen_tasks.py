"""envs.kitchen_tasks: the kitchen's task metrics on known task orders, on the host and
inside a jitted program (the two must agree), and what the env tells the evaluator."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import kitchen as K
from envs import kitchen_tasks as KT
from wpjax import evaluate, stats


def test_task_metrics_known_orders():
    ids = np.array([[0, 1, 2, 3], [0, 1, 2, 3], [5, 6, 0, -1], [-1, -1, -1, -1]])
    assert KT.task_sequences(ids) == ["btls", "btls", "mkb", ""]
    km = KT.task_metrics(ids)
    assert km["P4"] == 0.5 and km["P3"] == 0.75 and km["P1"] == 0.75 and km["P5"] == 0.0
    # distribution {1/2, 1/4, 1/4}: 1.5 bits = 1.5 ln 2 nats
    assert abs(km["entropy_bits"] - 1.5) < 1e-12 and km["n_sequences"] == 3
    assert abs(km["entropy_nats"] - 1.5 * math.log(2)) < 1e-12
    assert KT.order_counts(ids[None]) == [("btls", 2), ("", 1), ("mkb", 1)]
    assert KT.order_string([5, 6, 0, -1]) == "mkb" and K.order_string is KT.order_string
    assert K.TASKS == KT.TASKS and len(KT.TASK_LETTERS) == K.N_TASKS == 7
    with pytest.raises(ValueError, match="orders must have shape"):
        KT.seed_metrics(ids)


def _records(orders):
    o = jnp.asarray(orders)
    zeros = jnp.zeros(o.shape[:-1])
    return evaluate.Records(max_reward=zeros, final_reward=zeros, success=zeros > 0,
                            length=zeros.astype(jnp.int32), done=zeros > 0,
                            final_info={"task_order": o, "n_done": (o >= 0).sum(-1)})


def test_rollout_metrics_in_a_jitted_program_equal_the_host_metrics():
    rng = np.random.default_rng(0)
    orders = np.full((3, 40, 7), -1, np.int32)
    for s in range(3):
        for j in range(40):
            n = rng.integers(0, 7) if s < 2 else 7  # seed 2: every rollout does all seven
            orders[s, j, :n] = rng.permutation(7)[:n] if j % 3 else np.arange(n)
    host = KT.seed_metrics(orders)
    dev = jax.jit(KT.rollout_metrics)(_records(orders))
    assert set(dev) == {"T1", "T2", "T3", "T4", "T5", "entropy_bits"}
    for key, value in dev.items():
        assert value.shape == (3,)
        np.testing.assert_allclose(np.asarray(value), host[key], rtol=1e-5, atol=1e-6)
    assert host["entropy_bits"][0] > 1.0  # many distinct orders: the check is not trivial
    # every seed alike -> one leading axis more or less changes nothing
    one = KT.rollout_metrics(_records(orders[0]))
    assert one["T1"].shape == () and float(one["entropy_bits"]) == pytest.approx(
        stats.sequence_entropy(KT.task_sequences(orders[0]), base=2.0), rel=1e-5)


def test_each_env_tells_the_evaluator_what_it_needs():
    from envs.pusht import PushT

    spec = K.KitchenEnv(K.KitchenConfig(episode_length=12)).eval_spec
    assert spec.episode_length == 12 and spec.success_key is None
    assert spec.final_info_keys == ("task_order", "n_done")
    assert spec.metrics is KT.rollout_metrics
    spec = PushT(max_steps=30).eval_spec
    assert (spec.episode_length, spec.success_key, spec.final_info_keys) == (
        30, "success", ("max_coverage",))
    assert spec.metrics is evaluate.reward_metrics
