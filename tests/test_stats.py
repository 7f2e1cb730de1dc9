"""wpjax.stats: exact values on known inputs."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from wpjax import stats


def test_mean_std_ddof():
    v = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])  # 3 seeds x 2 metrics
    m, s = stats.mean_std(v)
    np.testing.assert_allclose(m, [2.0, 20.0])
    np.testing.assert_allclose(s, [1.0, 10.0])  # ddof=1: sqrt(2/2)
    _, s0 = stats.mean_std(v, ddof=0)
    np.testing.assert_allclose(s0, [math.sqrt(2 / 3), 10 * math.sqrt(2 / 3)])
    _, s1 = stats.mean_std([0.5])
    assert s1 == 0.0
    assert stats.format_mean_std(0.9416, 0.0123) == "0.942 ± 0.012"
    assert stats.format_mean_std(0.5, None, digits=2) == "0.50"
    with pytest.raises(ValueError, match="values"):
        stats.mean_std(3.0)


def test_wilson_known_values():
    lo, hi = stats.wilson_interval(50, 100)  # textbook: 0.4038, 0.5962
    assert abs(lo - 0.40383) < 1e-4 and abs(hi - 0.59617) < 1e-4
    lo, hi = stats.wilson_interval(0, 10)
    assert abs(lo) < 1e-12 and abs(hi - 0.27754) < 1e-4
    lo, hi = stats.wilson_interval(10, 10)
    assert abs(lo - 0.72246) < 1e-4 and abs(hi - 1.0) < 1e-12
    r = stats.success_rate(np.array([1, 1, 0, 0, 1, 0, 0, 0, 1, 0], bool))
    assert r["rate"] == 0.4 and r["n"] == 10 and r["lo"] < 0.4 < r["hi"]
    with pytest.raises(ValueError, match="k must"):
        stats.wilson_interval(11, 10)


def test_bootstrap_ci_constant_and_coverage():
    mean, lo, hi = stats.bootstrap_ci(np.full(20, 0.7), key=jax.random.key(0), n_boot=200)
    assert abs(mean - 0.7) < 1e-6 and abs(lo - 0.7) < 1e-6 and abs(hi - 0.7) < 1e-6
    x = np.random.default_rng(0).normal(size=400)
    mean, lo, hi = stats.bootstrap_ci(x, key=jax.random.key(1))
    se = x.std() / 20
    assert lo < mean < hi and abs((hi - lo) - 2 * 1.96 * se) < 0.3 * se
    a = stats.bootstrap_ci(x, key=jax.random.key(1))
    assert a == (mean, lo, hi)


def test_p_at_least():
    p = stats.p_at_least([0, 1, 2, 3, 4, 4, 5, 1])
    assert p == {1: 7 / 8, 2: 5 / 8, 3: 4 / 8, 4: 3 / 8, 5: 1 / 8}


def test_task_sequences_and_entropy_exact():
    ids = np.array([[0, 1, 2, 3], [0, 1, 2, 3], [5, 6, 0, -1], [-1, -1, -1, -1]])
    seqs = stats.task_sequences(ids, letters="btlshmk")
    assert seqs == ["btls", "btls", "mkb", ""]
    assert stats.task_sequences(ids[2:3]) == ["<5>-<6>-<0>"]  # no letters: id tokens
    # distribution {1/2, 1/4, 1/4}: H = 1.5 bits = 1.5 ln 2 nats
    assert abs(stats.sequence_entropy(seqs, base=2) - 1.5) < 1e-12
    assert abs(stats.sequence_entropy(seqs) - 1.5 * math.log(2)) < 1e-12
    # uniform over 24 orders: log 24
    import itertools

    orders = ["".join(p) for p in itertools.permutations("btls")]
    assert abs(stats.sequence_entropy(orders) - math.log(24)) < 1e-12
    assert abs(stats.sequence_entropy(orders, base=stats.BET_ENTROPY_BASE) - math.log2(24)) < 1e-12
    assert stats.sequence_entropy(["a"] * 5) == 0.0
    assert stats.top_sequences(seqs, 2) == [("btls", 2), ("", 1)]
    assert stats.task_sequences([[9, 0]], letters="btlshmk") == ["<9>-b"]


def test_normalized_mode_entropy():
    # 4 modes, successful rollouts uniform over modes -> 1; failures ignored
    modes = np.array([0, 1, 2, 3, 0, 0])
    succ = np.array([1, 1, 1, 1, 0, 0], bool)
    assert abs(stats.normalized_mode_entropy(modes, succ, n_modes=4) - 1.0) < 1e-12
    # two modes used equally out of 4: log2 / log4 = 0.5
    assert abs(stats.normalized_mode_entropy([0, 1], [1, 1], n_modes=4) - 0.5) < 1e-12
    # per context: ctx A uniform over 2 modes (1.0), ctx B single mode (0) -> mean 0.5
    modes = np.array([0, 1, 1, 1])
    ctx = np.array([0, 0, 1, 1])
    v = stats.normalized_mode_entropy(modes, np.ones(4, bool), n_modes=2, contexts=ctx)
    assert abs(v - 0.5) < 1e-12
    assert stats.normalized_mode_entropy([0], [False], n_modes=2) == 0.0
    with pytest.raises(ValueError, match="modes must"):
        stats.normalized_mode_entropy([5], [True], n_modes=2)


# ----------------------------------------------------------------------------- decisions


def _freqs(values: np.ndarray, support: list[float]) -> np.ndarray:
    assert np.isin(np.round(values, 12), support).all(), np.unique(values)
    return np.array([(np.round(values, 12) == v).mean() for v in support])


def test_bootstrap_differences_known_distributions():
    """Tiny inputs whose bootstrap distribution is known exactly (binomial frequencies)."""
    key = jax.random.key(0)
    n = 4000
    tol = 4 * math.sqrt(0.25 / n)  # 4 sigma of a frequency near 1/2
    # one seed, two shared rollouts: the mean of 2 draws from {1, 0}: 0, 1/2, 1 w.p. 1/4, 1/2, 1/4
    d = stats.bootstrap_differences([[1.0, 0.0]], [[0.0, 0.0]], key=key, n_boot=n)
    np.testing.assert_allclose(_freqs(d, [0, 0.5, 1]), [0.25, 0.5, 0.25], atol=tol)
    # the same law from the seed draw: two seeds, one rollout each
    d = stats.bootstrap_differences([[1.0], [0.0]], [[0.0]], key=key, n_boot=n)
    np.testing.assert_allclose(_freqs(d, [0, 0.5, 1]), [0.25, 0.5, 0.25], atol=tol)
    # identical rows on shared starts: both methods see the same columns -> exactly 0
    d = stats.bootstrap_differences([[1.0, 0.0]], [[1.0, 0.0]], key=key, n_boot=n)
    assert (d == 0).all()
    # unshared: two independent means of 2 draws -> the convolution [1, 4, 6, 4, 1] / 16
    d = stats.bootstrap_differences([[1.0, 0.0]], [[1.0, 0.0]], key=key, n_boot=n,
                                    shared_starts=False)
    np.testing.assert_allclose(_freqs(d, [-1, -0.5, 0, 0.5, 1]),
                               np.array([1, 4, 6, 4, 1]) / 16, atol=tol)
    # percentile CI of the first law: [0, 1]; '>' not decided (lo = 0 is not > 0)
    dec = stats.decide([[1.0, 0.0]], [[0.0, 0.0]], kind=">", key=key, n_boot=n)
    assert (dec.difference, dec.lo, dec.hi) == (0.5, 0.0, 1.0)
    assert dec.verdict == stats.UNDECIDED


def _loop_reference(a, b, key, n_boot, shared_mask, statistic):
    """Replicates one by one with the documented streams (five PCG64 from the key's data,
    chunks of 256): the vectorised gather must give the same numbers."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    data = np.asarray(jax.random.key_data(key), np.uint32).ravel().tolist()
    g = [np.random.default_rng(s) for s in np.random.SeedSequence(data).spawn(5)]
    sh = np.flatnonzero(shared_mask)
    own_a = np.setdiff1d(np.arange(a.shape[1]), sh)
    own_b = np.setdiff1d(np.arange(b.shape[1]), sh)

    def stat(row):
        if statistic == "mean":
            return row.mean()
        _, counts = np.unique(row, return_counts=True)
        return stats.entropy_of_counts(counts, base=2)

    out = []
    for start in range(0, n_boot, 256):
        nb = min(256, n_boot - start)
        sa = g[0].integers(0, a.shape[0], (nb, a.shape[0]))
        sb = g[1].integers(0, b.shape[0], (nb, b.shape[0]))
        csh = sh[g[2].integers(0, sh.size, (nb, sh.size))]
        ca = own_a[g[3].integers(0, own_a.size, (nb, a.shape[0], own_a.size))]
        cb = own_b[g[4].integers(0, own_b.size, (nb, b.shape[0], own_b.size))]
        for r in range(nb):
            ma = [stat(np.r_[a[sa[r, i], csh[r]], a[sa[r, i], ca[r, i]]])
                  for i in range(a.shape[0])]
            mb = [stat(np.r_[b[sb[r, i], csh[r]], b[sb[r, i], cb[r, i]]])
                  for i in range(b.shape[0])]
            out.append(np.mean(ma) - np.mean(mb))
    return np.array(out)


@pytest.mark.parametrize("statistic", ["mean", "entropy"])
def test_bootstrap_differences_match_a_loop_over_replicates(statistic):
    rng = np.random.default_rng(3)
    a = rng.integers(0, 4, (3, 7)).astype(float)  # 3 seeds
    b = rng.integers(0, 3, (2, 7)).astype(float)  # 2 seeds
    mask = np.array([1, 1, 0, 1, 0, 0, 1], bool)  # 4 shared starts, 3 unshared per method
    key = jax.random.key(11)
    got = stats.bootstrap_differences(a, b, key=key, n_boot=300, shared_starts=mask,
                                      statistic=statistic)
    want = _loop_reference(a, b, key, 300, mask, statistic)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # same key, same numbers; the first replicates do not depend on n_boot; another key differs
    again = stats.bootstrap_differences(a, b, key=key, n_boot=600, shared_starts=mask,
                                        statistic=statistic)
    np.testing.assert_array_equal(again[:300], got)
    other = stats.bootstrap_differences(a, b, key=jax.random.key(12), n_boot=300,
                                        shared_starts=mask, statistic=statistic)
    assert not np.array_equal(other, got)


def test_decide_identical_inputs_and_shifts():
    rng = np.random.default_rng(0)
    key = jax.random.key(1)
    b = rng.uniform(size=(3, 200)) + rng.normal(0, 0.05, (3, 1))  # seeds differ
    # identical inputs: difference 0, a CI around 0 (the law is symmetric), nothing decided
    d = stats.decide(b, b, kind=">", key=key)
    assert d.difference == 0.0 and d.lo < 0 < d.hi
    assert abs(d.lo + d.hi) < 0.1 * (d.hi - d.lo)
    assert d.verdict == stats.UNDECIDED
    # identical rows on shared starts: exactly [0, 0]: not better, not worse (not decided)
    row = np.tile(rng.uniform(size=(1, 200)), (3, 1))
    d = stats.decide(row, row, kind=">", key=key)
    assert (d.lo, d.hi, d.verdict) == (0.0, 0.0, stats.UNDECIDED)
    assert stats.decide(row, row, kind=">=", margin=0.01, key=key).verdict == stats.REPRODUCED
    # +c on every rollout: centred on c; exactly [c, c] when the rows agree and starts are shared
    c = 0.03
    d = stats.decide(b + c, b, kind=">", key=key)
    assert abs(d.difference - c) < 1e-12
    assert abs((d.lo + d.hi) / 2 - c) < 0.1 * (d.hi - d.lo)
    d = stats.decide(row + c, row, kind=">", key=key)
    np.testing.assert_allclose([d.lo, d.hi], [c, c], atol=1e-12)
    assert d.verdict == stats.REPRODUCED
    d = stats.decide(row + c, row, kind=">", key=key, shared_starts=False)
    assert d.lo < c < d.hi and abs((d.lo + d.hi) / 2 - c) < 0.1 * (d.hi - d.lo)
    # reversed: refuted
    assert stats.decide(row, row + c, kind=">", key=key).verdict == stats.REFUTED


def test_paired_starts_narrow_the_interval_on_correlated_data():
    """One seed: the bootstrap sd is sd(d)/sqrt(R) paired, sqrt(var a + var b)/sqrt(R) not."""
    rng = np.random.default_rng(2)
    r = 400
    start = rng.uniform(0, 1, r)  # easy and hard starts, the same for both methods
    a = (start + 0.02 + rng.normal(0, 0.05, r))[None]
    b = (start + rng.normal(0, 0.05, r))[None]
    key = jax.random.key(5)
    paired = stats.bootstrap_differences(a, b, key=key, n_boot=3000)
    unpaired = stats.bootstrap_differences(a, b, key=key, n_boot=3000, shared_starts=False)
    sd_paired = np.std(a - b) / math.sqrt(r)
    sd_unpaired = math.sqrt((np.var(a) + np.var(b)) / r)
    assert abs(paired.std() / sd_paired - 1) < 0.1
    assert abs(unpaired.std() / sd_unpaired - 1) < 0.1
    dp = stats.decide(a, b, kind=">", key=key)
    du = stats.decide(a, b, kind=">", key=key, shared_starts=False)
    assert dp.hi - dp.lo < 0.3 * (du.hi - du.lo)
    assert dp.verdict == stats.REPRODUCED and du.verdict == stats.UNDECIDED
    assert dp.n_shared == r and du.n_shared == 0


def test_seed_variance_between_independent_trainings():
    """One rollout per seed: var = var(a)/S_a + var(b)/S_b (plug-in), seeds drawn per method."""
    rng = np.random.default_rng(4)
    a, b = rng.normal(1.0, 1.0, (12, 1)), rng.normal(0.0, 2.0, (8, 1))
    d = stats.bootstrap_differences(a, b, key=jax.random.key(6), n_boot=4000)
    want = math.sqrt(np.var(a) / 12 + np.var(b) / 8)
    assert abs(d.std() / want - 1) < 0.06


@pytest.mark.parametrize(
    "lo, hi, kind, margin, verdict",
    [
        (0.01, 0.2, ">", 0.0, stats.REPRODUCED),
        (0.0, 0.2, ">", 0.0, stats.UNDECIDED),  # lo must be strictly above 0
        (-0.1, 0.2, ">", 0.0, stats.UNDECIDED),
        (-0.3, 0.0, ">", 0.0, stats.UNDECIDED),  # touching 0 decides nothing
        (0.0, 0.0, ">", 0.0, stats.UNDECIDED),  # e.g. both methods never complete 5 tasks
        (-0.3, -0.001, ">", 0.0, stats.REFUTED),
        (-0.04, 0.02, ">=", 0.05, stats.REPRODUCED),  # not worse by 0.05 or more
        (-0.05, 0.02, ">=", 0.05, stats.UNDECIDED),
        (-0.2, -0.049, ">=", 0.05, stats.UNDECIDED),
        (-0.2, -0.05, ">=", 0.05, stats.UNDECIDED),
        (-0.2, -0.051, ">=", 0.05, stats.REFUTED),  # worse by more than the margin
        (0.1, 0.3, ">=", 0.05, stats.REPRODUCED),
    ],
)
def test_claim_verdict_rules(lo, hi, kind, margin, verdict):
    assert stats.claim_verdict(lo, hi, kind=kind, margin=margin) == verdict


def test_claim_and_input_errors_name_the_argument():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="margin must be 0"):
        stats.claim_verdict(0, 1, kind=">", margin=0.1)
    with pytest.raises(ValueError, match="margin must be > 0"):
        stats.claim_threshold(">=")
    with pytest.raises(ValueError, match="kind must be one of"):
        stats.claim_threshold(">>")
    with pytest.raises(ValueError, match="lo <= hi"):
        stats.claim_verdict(0.2, 0.1, kind=">")
    with pytest.raises(ValueError, match=r"a must have shape \(n_seeds, n_rollouts\)"):
        stats.decide(np.zeros(5), np.zeros((1, 5)), kind=">", key=key)
    with pytest.raises(ValueError, match="as many rollouts"):
        stats.decide(np.zeros((2, 5)), np.zeros((2, 4)), kind=">", key=key)
    d = stats.decide(np.ones((2, 5)), np.zeros((2, 4)), kind=">", key=key, shared_starts=False,
                     n_boot=50)
    assert d.verdict == stats.REPRODUCED and d.n_rollouts_b == 4
    with pytest.raises(ValueError, match="shared_starts has 3 entries"):
        stats.decide(np.zeros((2, 5)), np.zeros((2, 5)), kind=">", key=key,
                     shared_starts=np.ones(3, bool))
    with pytest.raises(ValueError, match="b contains 1 non-finite"):
        stats.decide(np.zeros((2, 2)), [[0.0, np.nan], [0, 0]], kind=">", key=key)
    with pytest.raises(ValueError, match="integer category codes"):
        stats.decide(np.full((1, 2), 0.5), np.zeros((1, 2)), kind=">", key=key,
                     statistic="entropy")
    with pytest.raises(ValueError, match="statistic must be one of"):
        stats.decide(np.zeros((1, 2)), np.zeros((1, 2)), kind=">", key=key, statistic="median")
    with pytest.raises(TypeError, match="key must be a jax PRNG key"):
        stats.decide(np.zeros((1, 2)), np.zeros((1, 2)), kind=">", key="seed")


def test_entropy_statistic_matches_sequence_entropy():
    rng = np.random.default_rng(7)
    letters = np.array(["btls", "mkb", "", "btl", "kh"])
    seqs = rng.choice(letters, size=(3, 60), p=[0.4, 0.3, 0.1, 0.1, 0.1])
    codes = np.unique(seqs, return_inverse=True)[1].reshape(seqs.shape)
    got = stats.per_seed_statistic(codes, statistic="entropy")
    want = [stats.sequence_entropy(list(row), base=stats.BET_ENTROPY_BASE) for row in seqs]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # relabelled codes, same entropy; entropy difference of a method with itself on shared
    # starts and identical rows is exactly 0
    np.testing.assert_allclose(stats.per_seed_statistic(codes * 7 + 3, statistic="entropy"), got)
    row = np.tile(codes[:1], (3, 1))
    d = stats.decide(row, row, kind=">", key=jax.random.key(0), statistic="entropy", n_boot=200)
    assert (d.lo, d.hi) == (0.0, 0.0)
    np.testing.assert_allclose(d.stat_a, want[0], rtol=1e-12)


def test_at_least_indicators():
    n_done = np.array([[0, 1, 2, 5], [3, 3, 4, 0]])
    ind = stats.at_least(n_done)
    assert ind[1].shape == (2, 4)
    for n, p in stats.p_at_least(n_done.ravel()).items():
        assert ind[n].mean() == p
    with pytest.raises(ValueError, match="non-negative integer"):
        stats.at_least([[0.5]])
