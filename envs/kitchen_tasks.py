"""The relay kitchen's tasks and the metrics of a kitchen evaluation (BeT's).

Task ids follow the relay-kitchen order (`TASKS`, index = id) and BeT's one-letter codes
(`TASK_LETTERS`, 'btlshmk'); a rollout's outcome is its completed tasks in completion order,
(max_tasks,) ids padded with -1 (`envs.kitchen.KitchenEnv`'s `info["task_order"]`). Metrics:

- T_N (N = 1..5): the fraction of rollouts that completed at least N distinct tasks (the
  paper's Table 1, "P(at least N tasks)");
- the entropy of the empirical distribution of completed-task-order strings over all
  rollouts, a rollout with no task being the empty string (Table 2), in BITS as BeT's
  `compute_task_entropy` (log2: the papers' demos 2.96); nats are given too.

`task_metrics` / `seed_metrics` compute them on the host (numpy, with the strings);
`rollout_metrics` computes T_N and the entropy in bits inside a jitted program from
`wpjax.evaluate.Records` (what `KitchenEnv.eval_spec` hands the evaluator); tests check that
both agree.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wpjax import stats
from wpjax.evaluate import EvalSpec, Records

__all__ = [
    "AT_LEAST",
    "N_TASKS",
    "TASKS",
    "TASK_LETTERS",
    "eval_spec",
    "order_counts",
    "order_string",
    "rollout_metrics",
    "seed_metrics",
    "task_metrics",
    "task_sequence_entropy",
    "task_sequences",
]

TASKS: tuple[str, ...] = (
    "bottom burner",
    "top burner",
    "light switch",
    "slide cabinet",
    "hinge cabinet",
    "microwave",
    "kettle",
)
"""The relay-kitchen tasks in the order of BeT's `tasks_to_complete` (index = task id)."""

TASK_LETTERS: str = "btlshmk"
"""BeT's one-letter code of each task id, for task-order strings."""

N_TASKS: int = len(TASKS)
AT_LEAST: tuple[int, ...] = (1, 2, 3, 4, 5)
"""The N of the T_N columns (the paper's Table 1)."""


def order_string(order: Iterable[int]) -> str:
    """Task ids in completion order (-1 = none) -> letter string, e.g. [5, 6, -1] -> 'mk'."""
    return "".join(TASK_LETTERS[int(i)] for i in order if int(i) >= 0)


def task_sequences(orders: Any) -> list[str]:
    """(n_rollouts, max_tasks) -1-padded task ids -> one letter string per rollout."""
    return stats.task_sequences(orders, letters=TASK_LETTERS)


def task_sequence_entropy(sequences: Iterable, *, base: float = math.e) -> float:
    """Entropy of the empirical distribution of completed-task-order strings (default nats).

    `sequences`: iterable of strings, or of int id sequences (-1 padded); base e gives nats.
    The papers' kitchen numbers (demos 2.96, BeT 2.506, ...) are in BITS (BeT's
    `compute_task_entropy` uses log2): pass `base=2` to compare with them.
    """
    keys = [s if isinstance(s, str) else order_string(s) for s in sequences]
    if not keys:
        raise ValueError("sequences must hold at least one sequence, got none")
    if base <= 0 or base == 1:
        raise ValueError(f"base must be > 0 and != 1, got {base}")
    return stats.sequence_entropy(keys, base=base)


def task_metrics(orders: Any, *, ns: Sequence[int] = AT_LEAST) -> dict[str, float]:
    """(n_rollouts, max_tasks) -1-padded task ids -> {'P1'..'P5', 'entropy_bits',
    'entropy_nats', 'n_sequences'} over those rollouts.

    Both log bases are returned so that no table can mix them: BeT's 2.96 is `entropy_bits`.
    """
    seqs = task_sequences(orders)
    n_done = (np.asarray(orders) >= 0).sum(axis=-1)
    out = {f"P{n}": v for n, v in stats.p_at_least(n_done, ns).items()}
    out["entropy_bits"] = stats.sequence_entropy(seqs, base=2.0)
    out["entropy_nats"] = stats.sequence_entropy(seqs)
    out["n_sequences"] = float(len(set(seqs)))
    return out


def seed_metrics(orders: Any) -> dict[str, np.ndarray]:
    """(n_seeds, n_rollouts, max_tasks) -1-padded task ids -> {'T1'..'T5', 'entropy_bits',
    'entropy_nats', 'n_sequences'}, each (n_seeds,): `task_metrics` of every seed."""
    a = np.asarray(orders)
    if a.ndim != 3:
        raise ValueError(f"orders must have shape (n_seeds, n_rollouts, max_tasks), got "
                         f"{a.shape}")
    per = [task_metrics(a[s]) for s in range(a.shape[0])]
    out = {f"T{n}": np.array([m[f"P{n}"] for m in per]) for n in AT_LEAST}
    for key in ("entropy_bits", "entropy_nats", "n_sequences"):
        out[key] = np.array([m[key] for m in per])
    return out


def order_counts(orders: Any) -> list[tuple[str, int]]:
    """(..., max_tasks) -1-padded ids -> every (order string, count), all rollouts pooled,
    most frequent first (ties alphabetical)."""
    a = np.asarray(orders)
    seqs = task_sequences(a.reshape(-1, a.shape[-1]))
    return stats.top_sequences(seqs, k=len(set(seqs)))


def _entropy_bits(codes: jax.Array) -> jax.Array:
    """Entropy in bits of the empirical distribution of (n,) int codes (static shapes)."""
    n = codes.shape[0]
    s = jnp.sort(codes)
    first = jnp.concatenate([jnp.ones((1,), bool), s[1:] != s[:-1]])
    counts = jnp.zeros((n,), jnp.float32).at[jnp.cumsum(first) - 1].add(1.0)
    p = counts / n
    return -jnp.sum(jnp.where(p > 0, p * jnp.log2(jnp.where(p > 0, p, 1.0)), 0.0))


def rollout_metrics(records: Records) -> dict[str, jax.Array]:
    """Records of kitchen rollouts (`final_info["task_order"]` (..., n_rollouts, max_tasks))
    -> {'T1'..'T5', 'entropy_bits'}, each (...): the kitchen's metrics over the last
    (rollout) axis, inside a jitted program (equal to `seed_metrics`' up to float32)."""
    orders = jnp.asarray(records.final_info["task_order"])
    if orders.ndim < 2 or orders.shape[-1] > 10:
        raise ValueError(f"final_info['task_order'] must have shape (..., n_rollouts, "
                         f"max_tasks <= 10), got {orders.shape}")
    lead, (n, slots) = orders.shape[:-2], orders.shape[-2:]
    flat = orders.reshape((-1, n, slots))
    n_done = jnp.sum(flat >= 0, axis=-1)
    out = {f"T{k}": jnp.mean((n_done >= k).astype(jnp.float32), axis=-1) for k in AT_LEAST}
    # one integer per order: base N_TASKS + 1 digits of id + 1 (0 = no task), distinct orders
    # give distinct codes ((N_TASKS + 1) ** slots fits int32 for the 7 slots)
    weights = jnp.asarray((N_TASKS + 1) ** np.arange(slots), jnp.int32)
    codes = jnp.sum((flat + 1) * weights, axis=-1)
    out["entropy_bits"] = jax.vmap(_entropy_bits)(codes)
    return {k: v.reshape(lead) for k, v in out.items()}


def eval_spec(episode_length: int) -> EvalSpec:
    """What evaluating a policy on the kitchen needs: episodes of `episode_length` control
    steps, no success key (an episode's outcome is its task order), the final states'
    `task_order` and `n_done`, and `rollout_metrics`."""
    return EvalSpec(episode_length=episode_length, success_key=None,
                    final_info_keys=("task_order", "n_done"), metrics=rollout_metrics)
