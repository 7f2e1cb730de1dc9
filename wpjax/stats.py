"""Evaluation statistics: mean ± std over seeds, success rates, task-sequence / mode entropy,
and decisions on claims that one method beats another.

Conventions (stated once, used everywhere):

- `mean_std` uses the sample standard deviation, `ddof=1` (divide by n - 1) by default; pass
  `ddof=0` for the population std (numpy's default). With one seed, ddof=1 gives std 0.
- `wilson_interval` is the Wilson score interval at `confidence` (default 0.95, z = 1.95996).
- `bootstrap_ci` is the percentile bootstrap (resampling episodes with replacement).
- `sequence_entropy` is the Shannon entropy of the empirical distribution of completed-task
  order strings over ALL rollouts (an empty string for a rollout that completed nothing), in
  nats by default (`base=math.e`). BeT's `compute_task_entropy` (notmahi/bet,
  utils/metrics.py) uses `np.log2`, so the kitchen demos' 2.96 is in bits: compare with the
  papers using `base=BET_ENTROPY_BASE` (= 2).
- `decide` compares two methods from their rollout outcomes (n_seeds, n_rollouts): the
  difference of grand means (or of mean per-seed entropies), a percentile bootstrap CI that
  resamples seeds per method and shared starts jointly (`bootstrap_differences`), and a
  verdict on the claim "A > B" or "A >= B within a margin" (`claim_verdict`): reproduced,
  refuted, or not decided at this budget.
- `normalized_mode_entropy` is D3IL's metric: entropy of the behaviour-mode distribution over
  SUCCESSFUL rollouts divided by log(n_modes), in [0, 1] (base-free); for context-based tasks
  the entropy is computed per context and averaged over contexts.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from statistics import NormalDist
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

BET_ENTROPY_BASE = 2.0
"""Log base of BeT's task-sequence entropy (np.log2): use it to compare with the papers' 2.96."""


def _as_np(name: str, x: Any) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be numeric array-like, got {type(x).__name__}") from e
    return a


def mean_std(values: Any, *, axis: int = 0, ddof: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(n_seeds, ...) -> (mean (...), std (...)) over `axis`; sample std (ddof=1) by default."""
    a = _as_np("values", values)
    if a.ndim == 0:
        raise ValueError("values must have a seed axis, got a scalar")
    n = a.shape[axis]
    if n == 0:
        raise ValueError("values must hold at least one seed")
    mean = a.mean(axis=axis)
    std = np.zeros_like(mean) if n - ddof <= 0 else a.std(axis=axis, ddof=ddof)
    return mean, std


def format_mean_std(mean: float, std: float | None = None, *, digits: int = 3) -> str:
    """'0.942 ± 0.012' (or just '0.942' when std is None/NaN)."""
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    if std is None or (isinstance(std, float) and math.isnan(std)):
        return f"{float(mean):.{digits}f}"
    return f"{float(mean):.{digits}f} ± {float(std):.{digits}f}"


def wilson_interval(k: int, n: int, *, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) for k successes out of n trials."""
    if n <= 0:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, n={n}], got {k}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_rate(success: Any, *, confidence: float = 0.95) -> dict[str, float]:
    """(n_episodes,) bool -> {'rate', 'lo', 'hi', 'k', 'n'} with the Wilson interval."""
    s = np.asarray(success).reshape(-1).astype(bool)
    if s.size == 0:
        raise ValueError("success must hold at least one episode")
    k, n = int(s.sum()), int(s.size)
    lo, hi = wilson_interval(k, n, confidence=confidence)
    return {"rate": k / n, "lo": lo, "hi": hi, "k": float(k), "n": float(n)}


def bootstrap_ci(
    values: Any,
    *,
    key: jax.Array,
    n_boot: int = 2000,
    confidence: float = 0.95,
    stat: Callable[[jax.Array], jax.Array] = jnp.mean,
) -> tuple[float, float, float]:
    """(n,) -> (stat, lo, hi): percentile bootstrap of `stat` (jnp reduction over axis -1)."""
    x = jnp.asarray(_as_np("values", values).reshape(-1), jnp.float32)
    if x.size == 0:
        raise ValueError("values must hold at least one element")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    idx = jax.random.randint(key, (n_boot, x.size), 0, x.size)
    boots = np.asarray(jax.vmap(stat)(x[idx]))
    alpha = (1 - confidence) / 2
    lo, hi = np.quantile(boots, [alpha, 1 - alpha])
    return float(stat(x)), float(lo), float(hi)


def p_at_least(n_done: Any, ns: Sequence[int] = (1, 2, 3, 4, 5)) -> dict[int, float]:
    """(n_episodes,) completed-task counts -> {N: fraction of episodes with >= N tasks}."""
    c = np.asarray(n_done).reshape(-1)
    if c.size == 0:
        raise ValueError("n_done must hold at least one episode")
    return {int(n): float((c >= n).mean()) for n in ns}


def task_sequences(
    ordered_tasks: Any, *, letters: str | Sequence[str] | None = None
) -> list[str]:
    """(n_episodes, max_tasks) int task ids in completion order, padded with -1 -> strings.

    Each id i >= 0 becomes `letters[i]` (e.g. the kitchen's 'btlshmk',
    `envs.kitchen_tasks.TASK_LETTERS`); ids beyond it, or all with letters=None, become
    '<i>' tokens joined by '-'. Also accepts a list of lists of task
    names/ids. Negative ids (padding) are dropped, so a rollout with no task gives ''.
    """
    if isinstance(ordered_tasks, np.ndarray | jax.Array):
        a = np.asarray(ordered_tasks)
        if a.ndim != 2:
            raise ValueError(
                f"ordered_tasks must have shape (n_episodes, max_tasks), got {tuple(a.shape)}"
            )
        rows: Iterable[Sequence[Any]] = a.tolist()
    else:
        rows = ordered_tasks
    out = []
    for row in rows:
        toks = []
        for t in row:
            if isinstance(t, str):
                toks.append(t)
                continue
            i = int(t)
            if i < 0:
                continue
            if letters is not None and i < len(letters):
                toks.append(letters[i])
            else:
                toks.append(f"<{i}>")
        single = all(len(tok) == 1 for tok in toks)
        out.append("".join(toks) if single else "-".join(toks))
    return out


def entropy_of_counts(counts: Any, *, base: float = math.e) -> float:
    """Shannon entropy of the empirical distribution given by counts (zeros ignored)."""
    c = _as_np("counts", counts).reshape(-1)
    if (c < 0).any():
        raise ValueError("counts must be non-negative")
    c = c[c > 0]
    if c.size == 0:
        raise ValueError("counts must have a positive total")
    p = c / c.sum()
    h = float(-(p * np.log(p)).sum())
    return h / math.log(base) if base != math.e else h


def sequence_entropy(sequences: Sequence[Any], *, base: float = math.e) -> float:
    """Entropy (nats by default) of the empirical distribution of sequences (any hashables)."""
    if len(sequences) == 0:
        raise ValueError("sequences must hold at least one episode")
    counts = Counter(tuple(s) if isinstance(s, list) else s for s in sequences)
    return entropy_of_counts(list(counts.values()), base=base)


def top_sequences(sequences: Sequence[str], k: int = 10) -> list[tuple[str, int]]:
    """The k most frequent sequences with counts, ties broken alphabetically."""
    counts = Counter(sequences)
    return sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:k]


def normalized_mode_entropy(
    modes: Any, success: Any, *, n_modes: int, contexts: Any = None
) -> float:
    """D3IL: entropy of modes over successful rollouts / log(n_modes), in [0, 1].

    modes, success, contexts: (n_episodes,). With `contexts`, entropy is computed per context
    (over that context's successful rollouts) and averaged over contexts; a context with no
    success contributes 0 (D3IL's convention: no behaviour, no diversity).
    """
    m = np.asarray(modes).reshape(-1)
    s = np.asarray(success).reshape(-1).astype(bool)
    if m.shape != s.shape:
        raise ValueError(f"modes and success must have the same shape, got {m.shape}, {s.shape}")
    if n_modes < 2:
        raise ValueError(f"n_modes must be >= 2, got {n_modes}")
    if m.size and ((m < 0).any() or (m >= n_modes).any()):
        raise ValueError(f"modes must be integers in [0, n_modes={n_modes})")

    def one(mask: np.ndarray) -> float:
        ms = m[mask & s]
        if ms.size == 0:
            return 0.0
        return entropy_of_counts(np.bincount(ms.astype(int), minlength=n_modes)) / math.log(
            n_modes
        )

    if contexts is None:
        return one(np.ones_like(s))
    c = np.asarray(contexts).reshape(-1)
    if c.shape != s.shape:
        raise ValueError(f"contexts must have shape {s.shape}, got {c.shape}")
    return float(np.mean([one(c == u) for u in np.unique(c)]))


# ----------------------------------------------------------------------------- decisions

CLAIM_KINDS = (">", ">=")
"""'>': A is better than B (superiority); '>=': A is not worse than B by `margin` or more."""

REPRODUCED = "reproduced"
REFUTED = "refuted"
UNDECIDED = "not decided at this budget"
VERDICTS = (REPRODUCED, REFUTED, UNDECIDED)

STATISTICS = ("mean", "entropy")
"""Per-seed statistics of a rollout array: the mean outcome, or the Shannon entropy of the
empirical distribution of category codes (e.g. completed-task orders)."""

_CHUNK = 256
"""Bootstrap replicates drawn per chunk (fixed: bounds memory; the numbers do not depend on
n_boot beyond the count drawn)."""


def _outcomes(name: str, x: Any, statistic: str) -> np.ndarray:
    """(n_seeds, n_rollouts) outcomes -> float64 (mean) or int codes 0..U-1 (entropy)."""
    a = _as_np(name, x)
    if a.ndim != 2:
        raise ValueError(
            f"{name} must have shape (n_seeds, n_rollouts), got {tuple(a.shape)}: one row per "
            "trained seed, one column per rollout (reshape or stack the evaluations)"
        )
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name} must hold at least one seed and one rollout, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains {int((~np.isfinite(a)).sum())} non-finite values")
    if statistic == "mean":
        return a
    if not (a == np.round(a)).all():
        raise ValueError(f"{name}: statistic 'entropy' needs integer category codes per rollout")
    return np.unique(a, return_inverse=True)[1].reshape(a.shape).astype(np.int64)


def _check_statistic(statistic: str) -> None:
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")


def _shared_columns(shared_starts: Any, r_a: int, r_b: int) -> np.ndarray:
    """`shared_starts` (bool or (n_rollouts,) bool mask) -> indices of the shared columns."""
    if isinstance(shared_starts, bool | np.bool_):
        if not shared_starts:
            return np.zeros(0, np.int64)
        mask = np.ones(r_a, bool)
    else:
        mask = np.asarray(shared_starts)
        if mask.dtype != bool or mask.ndim != 1:
            raise TypeError(
                "shared_starts must be a bool or a (n_rollouts,) bool mask, got "
                f"dtype {mask.dtype}, shape {mask.shape}"
            )
        if mask.shape[0] != r_a:
            raise ValueError(f"shared_starts has {mask.shape[0]} entries, a has {r_a} rollouts")
    if mask.any() and r_a != r_b:
        raise ValueError(
            f"shared starts need as many rollouts in a ({r_a}) as in b ({r_b}): column j of "
            "both must be the same start; pass shared_starts=False if they are not"
        )
    return np.flatnonzero(mask)


def _row_statistic(x: np.ndarray, statistic: str, n_codes: int, base: float) -> np.ndarray:
    """(..., R) -> (...): mean, or entropy (in `base`) of codes in [0, n_codes)."""
    if statistic == "mean":
        return x.mean(axis=-1)
    lead, r = x.shape[:-1], x.shape[-1]
    flat = x.reshape(-1, r)
    offsets = np.arange(flat.shape[0])[:, None] * n_codes
    counts = np.bincount((flat + offsets).ravel(), minlength=flat.shape[0] * n_codes)
    p = counts.reshape(flat.shape[0], n_codes) / r
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(p > 0, p * np.log(p), 0.0).sum(axis=-1)
    return (h / math.log(base)).reshape(lead)


def per_seed_statistic(
    outcomes: Any, *, statistic: str = "mean", entropy_base: float = BET_ENTROPY_BASE
) -> np.ndarray:
    """(n_seeds, n_rollouts) -> (n_seeds,): each seed's mean outcome or code entropy.

    `statistic='entropy'` reads each entry as an integer category code (e.g. the index of a
    rollout's completed-task order) and returns the entropy of each seed's empirical code
    distribution in `entropy_base` (bits by default, as BeT's task-sequence entropy).
    """
    _check_statistic(statistic)
    x = _outcomes("outcomes", outcomes, statistic)
    n_codes = int(x.max()) + 1 if statistic == "entropy" else 0
    return _row_statistic(x, statistic, n_codes, entropy_base)


def _key_streams(key: jax.Array, n: int) -> list[np.random.Generator]:
    """`n` independent numpy generators determined by a jax PRNG key (typed or raw uint32)."""
    try:
        data = np.asarray(jax.random.key_data(key), np.uint32).ravel()
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"key must be a jax PRNG key (jax.random.key(seed)), got {type(key).__name__}"
        ) from e
    return [np.random.default_rng(s) for s in np.random.SeedSequence(data.tolist()).spawn(n)]


def _gather(x: np.ndarray, seeds: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """x (S, C); seeds (B, S'); cols (B, C') shared or (B, S', C') per seed -> (B, S', C')."""
    if cols.ndim == 2:
        cols = cols[:, None, :]
    return x[seeds[:, :, None], cols]


def bootstrap_differences(
    a: Any,
    b: Any,
    *,
    key: jax.Array,
    n_boot: int = 2000,
    shared_starts: Any = True,
    statistic: str = "mean",
    entropy_base: float = BET_ENTROPY_BASE,
) -> np.ndarray:
    """Bootstrap replicates (n_boot,) of stat(A) - stat(B) from rollout outcomes.

    a: (n_seeds_a, n_rollouts_a), b: (n_seeds_b, n_rollouts_b): one row per trained seed, one
    column per rollout; Push-T: score in [0, 1] or success in {0, 1}; kitchen: the indicator
    "at least N tasks done" (`at_least`) or tasks done; `statistic='entropy'`: integer category
    codes. stat(X) is the mean over seeds of the per-seed statistic (`per_seed_statistic`); for
    the mean, with equal rollouts per seed, the grand mean over all rollouts.

    The resampling follows how the numbers were produced:

    - Seeds of A and seeds of B are independent trainings: each replicate draws n_seeds_a rows
      of `a` and, independently, n_seeds_b rows of `b`, with replacement.
    - Shared starts (`shared_starts=True`: column j of every seed of both methods started from
      the same state, as our evaluations do) are resampled jointly: one draw of column indices
      per replicate, used for both methods and all their seeds. Start-to-start variation (some
      starts are easy for every policy) then cancels in the difference instead of widening the
      interval. Rows and columns resampled independently of each other is the pigeonhole
      bootstrap of a crossed design (Owen 2007, Ann. Appl. Stat. 1(2)).
    - Unshared rollouts (`shared_starts=False`, or the False entries of a (n_rollouts,) bool
      mask) are resampled independently per method and per drawn seed, within the unshared
      columns; shared and unshared columns are separate strata of fixed size. Use False when
      starts differ between seeds (e.g. each seed's starts drawn from its own key): pairing
      seed i of A with seed i of B would be arbitrary, as the seeds are independent trainings.

    Known limits: for rare outcomes (a handful of successes in thousands of rollouts, e.g.
    kitchen T5 at a small budget) the percentile interval is too narrow. With few seeds the
    between-seed part of the variance is underestimated by (n_seeds - 1) / n_seeds (2/3 at 3
    seeds; the plug-in variance) and the seed draw has few distinct outcomes (10 multisets of
    3), so intervals at 3 seeds are approximate. The
    entropy's plug-in estimate is biased low on resampled data (duplicates); the bias is
    similar for both methods at equal rollout counts and mostly cancels in the difference.

    Randomness: the key's data seeds a numpy SeedSequence spawning five PCG64 streams (seeds of
    A, seeds of B, shared columns, unshared columns of A, unshared columns of B; numpy rather
    than jax.random: no XLA compile per array shape), each drawn in chunks of 256 replicates:
    the first k replicates do not depend on `n_boot`. Same key, same numbers.
    """
    _check_statistic(statistic)
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    xa, xb = _outcomes("a", a, statistic), _outcomes("b", b, statistic)
    (s_a, r_a), (s_b, r_b) = xa.shape, xb.shape
    shared = _shared_columns(shared_starts, r_a, r_b)
    own_a = np.setdiff1d(np.arange(r_a), shared)
    own_b = np.setdiff1d(np.arange(r_b), shared)
    n_codes_a = int(xa.max()) + 1 if statistic == "entropy" else 0
    n_codes_b = int(xb.max()) + 1 if statistic == "entropy" else 0
    streams = _key_streams(key, 5)

    def ints(g: np.random.Generator, shape: tuple[int, ...], n: int) -> np.ndarray:
        if n == 0 or 0 in shape:
            return np.zeros(shape, np.int64)
        return g.integers(0, n, size=shape)

    out = np.empty(n_boot)
    for start in range(0, n_boot, _CHUNK):
        nb = min(_CHUNK, n_boot - start)
        seeds_a = ints(streams[0], (nb, s_a), s_a)
        seeds_b = ints(streams[1], (nb, s_b), s_b)
        cols_sh = shared[ints(streams[2], (nb, shared.size), shared.size)]
        cols_a = own_a[ints(streams[3], (nb, s_a, own_a.size), own_a.size)]
        cols_b = own_b[ints(streams[4], (nb, s_b, own_b.size), own_b.size)]
        ga = np.concatenate([_gather(xa, seeds_a, cols_sh), _gather(xa, seeds_a, cols_a)], -1)
        gb = np.concatenate([_gather(xb, seeds_b, cols_sh), _gather(xb, seeds_b, cols_b)], -1)
        stat_a = _row_statistic(ga, statistic, n_codes_a, entropy_base).mean(axis=-1)
        stat_b = _row_statistic(gb, statistic, n_codes_b, entropy_base).mean(axis=-1)
        out[start:start + nb] = stat_a - stat_b
    return out


def claim_threshold(kind: str, margin: float = 0.0) -> float:
    """The value t the claim "A - B > t" is about: 0 for '>', -margin for '>=' (margin > 0)."""
    if kind not in CLAIM_KINDS:
        raise ValueError(f"kind must be one of {CLAIM_KINDS}, got {kind!r}")
    if not math.isfinite(margin):
        raise ValueError(f"margin must be finite, got {margin}")
    if kind == ">":
        if margin != 0:
            raise ValueError(
                f"margin must be 0 for a '>' claim, got {margin}: a claim with a margin is a "
                "non-inferiority claim, kind '>='"
            )
        return 0.0
    if margin <= 0:
        raise ValueError(
            f"margin must be > 0 for a '>=' (non-inferiority) claim, got {margin}; with no "
            "margin the claim is kind '>'"
        )
    return -float(margin)


def claim_verdict(lo: float, hi: float, *, kind: str, margin: float = 0.0) -> str:
    """Verdict on the claim "A - B > t" (t = `claim_threshold`) from the CI [lo, hi] of A - B.

    - reproduced: lo > t (the whole interval is above t);
    - refuted: hi < t (the whole interval is below t);
    - not decided at this budget: otherwise (the interval contains t).

    '>' (superiority, t = 0): reproduced when the whole CI is above 0, refuted when the whole
    CI is below 0. '>=' (non-inferiority with margin m, t = -m): A is not worse than B by m or
    more; reproduced when lo > -m, the usual non-inferiority test (a two-sided 95% CI is a
    one-sided 2.5% test of "A - B <= -m"); refuted when hi < -m (A is worse by more than m).
    An interval that touches t decides nothing: [0, 0] arises when both methods never (or
    always) reach an outcome, e.g. no rollout completes 5 tasks at a small budget, a floor
    effect of the budget rather than evidence against the claim.
    """
    t = claim_threshold(kind, margin)
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"the interval must be finite with lo <= hi, got [{lo}, {hi}]")
    if lo > t:
        return REPRODUCED
    if hi < t:
        return REFUTED
    return UNDECIDED


@dataclasses.dataclass(frozen=True)
class Decision:
    """The difference stat(A) - stat(B), its bootstrap CI, and the verdict on one claim."""

    kind: str
    margin: float
    threshold: float
    difference: float
    lo: float
    hi: float
    confidence: float
    verdict: str
    stat_a: float
    stat_b: float
    n_seeds_a: int
    n_rollouts_a: int
    n_seeds_b: int
    n_rollouts_b: int
    n_shared: int
    n_boot: int
    statistic: str

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields."""
        return dataclasses.asdict(self)


def decide(
    a: Any,
    b: Any,
    *,
    kind: str,
    key: jax.Array,
    margin: float = 0.0,
    n_boot: int = 2000,
    confidence: float = 0.95,
    shared_starts: Any = True,
    statistic: str = "mean",
    entropy_base: float = BET_ENTROPY_BASE,
) -> Decision:
    """Decide the claim "A `kind` B" from rollout outcomes a (S_a, R_a) and b (S_b, R_b).

    The difference is stat(a) - stat(b) on the data; the CI the percentile interval at
    `confidence` of `bootstrap_differences` (its docstring states the resampling); the
    verdict `claim_verdict`'s rules. Each claim is decided at its own level: a table of k
    claims expects about 0.05 k wrong verdicts among those whose truth is on the edge; pass
    confidence = 1 - 0.05 / k for a Bonferroni family.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    threshold = claim_threshold(kind, margin)
    _check_statistic(statistic)
    xa, xb = _outcomes("a", a, statistic), _outcomes("b", b, statistic)
    n_shared = _shared_columns(shared_starts, xa.shape[1], xb.shape[1]).size
    boots = bootstrap_differences(a, b, key=key, n_boot=n_boot, shared_starts=shared_starts,
                                  statistic=statistic, entropy_base=entropy_base)
    alpha = (1 - confidence) / 2
    lo, hi = (float(v) for v in np.quantile(boots, [alpha, 1 - alpha]))
    stat_a = float(per_seed_statistic(xa, statistic=statistic, entropy_base=entropy_base).mean())
    stat_b = float(per_seed_statistic(xb, statistic=statistic, entropy_base=entropy_base).mean())
    return Decision(
        kind=kind, margin=float(margin), threshold=threshold, difference=stat_a - stat_b,
        lo=lo, hi=hi, confidence=float(confidence),
        verdict=claim_verdict(lo, hi, kind=kind, margin=margin), stat_a=stat_a, stat_b=stat_b,
        n_seeds_a=int(xa.shape[0]), n_rollouts_a=int(xa.shape[1]), n_seeds_b=int(xb.shape[0]),
        n_rollouts_b=int(xb.shape[1]), n_shared=int(n_shared), n_boot=int(n_boot),
        statistic=statistic,
    )


def at_least(n_done: Any, ns: Sequence[int] = (1, 2, 3, 4, 5)) -> dict[int, np.ndarray]:
    """(..., n_rollouts) tasks done -> {N: (..., n_rollouts) float 0/1 "at least N done"}.

    The per-rollout outcomes whose mean is `p_at_least` (kitchen T1..T5), for `decide`.
    """
    c = _as_np("n_done", n_done)
    if c.ndim == 0 or c.size == 0:
        raise ValueError("n_done must hold at least one rollout")
    if (c < 0).any() or not (c == np.round(c)).all():
        raise ValueError("n_done must hold non-negative integer task counts")
    return {int(n): (c >= n).astype(np.float64) for n in ns}
