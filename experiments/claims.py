"""The paper's claims that our tables test, with the paper's numbers as references.

Each `Claim` names two methods (keys of `experiments.pusht.METHOD_NAMES` /
`experiments.kitchen.METHOD_NAMES`), a metric (a key of the per-rollout outcomes that
`pusht_outcomes` / `kitchen_outcomes` build), a kind and a margin, and is decided by
`wpjax.stats.decide` (difference A - B, 95% bootstrap CI, verdict). The numbers and the sentence
of the paper that states each claim are from wavelet_policy.tex (Tables 1, 2, 3, 5, 6).

The paper's numbers are references only: they come from the original environments (pymunk
Push-T, the Franka relay kitchen) with human demonstrations, ours from the MJX re-creations
with scripted demos at a stated budget. Every rendering says so (`REFERENCE_NOTES`).

What the paper claims, read from its text rather than from its bold face:

- Table 3: "our DP-Wavelet consistently outperforms DP-Transformer" -> DP-Wavelet > DP-T on
  the Push-T score (the caption says "success rate"; the Push-T numbers are Diffusion Policy's
  coverage score, the mean over rollouts of the episode's best reward). We test it on our
  random starts and, separately, on the original protocol's 50 starts.
- Table 1: "surpasses or closely matches the baselines BeT and VQ-BeT in all tasks ...
  performance is very similar for T1 to T3, but our method shows a noticeable improvement for
  T4 and T5" -> Wavelet-BeT >= BeT and >= VQ-BeT on T1..T3 (non-inferiority, margin
  `NON_INFERIORITY_MARGIN`) and > on T4, T5.
- Table 2: "our model's generated task sequences also achieve a higher entropy than BeT and
  VQ-BeT" -> Wavelet-BeT > BeT and > VQ-BeT on the task-order entropy (bits).
- Table 5: "a substantial drop in performance across all Kitchen tasks" with non-causal
  convolutions -> causal (Wavelet-BeT) > non-causal on T1..T5.
- Table 6: learnable lifting > fixed Haar and > fixed DB2 on T1..T5 ("fixed wavelets may not
  align as effectively").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from envs import kitchen_tasks
from wpjax import stats

NON_INFERIORITY_MARGIN = 0.05
"""Margin of the "closely matches" claims (Table 1, T1..T3), in probability: A >= B holds
when A is not worse than B by 0.05 or more. Chosen before any run, from the paper's own
spread: its seed-to-seed std on T1..T3 is 0.02-0.11, so a difference below 0.05 is within the
noise the paper itself reports; and 0.05 is at most 9% of the values compared (0.56-0.95). The
paper's own differences there are <= 0.005."""

T_METRICS = ("T1", "T2", "T3", "T4", "T5")

METRICS = {
    "score": "Push-T score: mean over rollouts of the episode's best reward "
             "clip(coverage / 0.95, 0, 1), random starts",
    "success": "Push-T success: fraction of rollouts with coverage > 0.95, random starts",
    "protocol_score": "Push-T score on the original protocol's 50 starts",
    "protocol_success": "Push-T success on the original protocol's 50 starts",
    **{f"T{n}": f"kitchen: fraction of rollouts that completed at least {n} tasks"
       for n in range(1, 6)},
    "entropy_bits": "kitchen: entropy (bits) of the completed-task orders over rollouts",
}
"""Metric key -> what it measures (per-rollout outcomes averaged, or an entropy)."""

REFERENCE_NOTES = {
    "pusht": "The paper's numbers (Table 3) are on the original pymunk Push-T with Diffusion "
             "Policy's human demos, 3 seeds; ours are on the MJX re-creation (envs/pusht.py) "
             "with scripted demos at the stated budget. They are references only, not entries "
             "of the same experiment.",
    "kitchen": "The paper's numbers (Tables 1, 2, 5, 6) are on the Franka relay kitchen with its "
               "566 human VR demos, 3 seeds, 1000 rollouts; ours are on the MJX kitchen "
               "re-creation (envs/kitchen.py: primitive geoms, scripted demos) at the stated "
               "budget. They are references only, not entries of the same experiment.",
}
"""Experiment -> the sentence every rendering of its paper numbers carries."""


def statistic_of(metric: str) -> str:
    """The `wpjax.stats` statistic of a metric: 'entropy' for entropy_bits, else 'mean'."""
    if metric not in METRICS:
        raise KeyError(f"metric {metric!r} is not one of {sorted(METRICS)}")
    return "entropy" if metric == "entropy_bits" else "mean"


@dataclasses.dataclass(frozen=True)
class PaperValue:
    """A number of the paper: mean ± std over its 3 seeds, as printed."""

    mean: float
    std: float

    def format(self, digits: int = 3) -> str:
        return stats.format_mean_std(self.mean, self.std, digits=digits)


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim "method_a `kind` method_b on `metric`" of one table of the paper.

    kind '>' (superiority, margin 0) or '>=' (non-inferiority: A is not worse than B by
    `margin` or more); verdict rules in `wpjax.stats.claim_verdict`.
    """

    claim_id: str
    experiment: str  # "pusht" | "kitchen": the experiment whose outcomes decide it
    paper_table: str  # e.g. "Table 1"
    metric: str
    method_a: str
    method_b: str
    kind: str
    margin: float
    paper_a: PaperValue
    paper_b: PaperValue
    source: str  # the paper's sentence that states it

    def __post_init__(self) -> None:
        stats.claim_threshold(self.kind, self.margin)  # raises on a bad kind / margin
        statistic_of(self.metric)
        if self.experiment not in REFERENCE_NOTES:
            raise ValueError(f"experiment must be one of {sorted(REFERENCE_NOTES)}, "
                             f"got {self.experiment!r}")

    @property
    def statistic(self) -> str:
        return statistic_of(self.metric)

    def text(self, names: Mapping[str, str] | None = None) -> str:
        """E.g. 'Wavelet-BeT (ours) >= BeT on T1 (margin 0.05)'."""
        names = names or {}
        a, b = names.get(self.method_a, self.method_a), names.get(self.method_b, self.method_b)
        op = "≥" if self.kind == ">=" else ">"
        tail = f" (margin {self.margin:g})" if self.kind == ">=" else ""
        return f"{a} {op} {b} on {self.metric}{tail}"



def _v(mean: float, std: float) -> PaperValue:
    return PaperValue(mean, std)


# The paper's numbers, mean ± std over 3 seeds: table -> method -> metric -> value.
PAPER: dict[str, dict[str, dict[str, PaperValue]]] = {
    "Table 1": {
        "bet": dict(zip(T_METRICS, (_v(0.948, 0.034), _v(0.773, 0.065), _v(0.562, 0.095),
                                    _v(0.275, 0.066), _v(0.027, 0.023)))),
        "vqbet": dict(zip(T_METRICS, (_v(0.950, 0.021), _v(0.775, 0.046), _v(0.559, 0.105),
                                      _v(0.306, 0.057), _v(0.029, 0.020)))),
        "wavelet_bet": dict(zip(T_METRICS, (_v(0.953, 0.020), _v(0.775, 0.057),
                                            _v(0.563, 0.063), _v(0.339, 0.071),
                                            _v(0.041, 0.027)))),
    },
    "Table 2": {
        "bet": {"entropy_bits": _v(2.506, 0.078)},
        "vqbet": {"entropy_bits": _v(2.508, 0.075)},
        "wavelet_bet": {"entropy_bits": _v(2.511, 0.069)},
    },
    "Table 3": {
        "dp_t": {"score": _v(0.942, 0.014), "protocol_score": _v(0.942, 0.014)},
        "dp_wavelet": {"score": _v(0.958, 0.016), "protocol_score": _v(0.958, 0.016)},
    },
    "Table 5": {
        "wavelet_noncausal": dict(zip(T_METRICS, (_v(0.494, 0.099), _v(0.259, 0.091),
                                                  _v(0.112, 0.057), _v(0.033, 0.022),
                                                  _v(0.002, 0.004)))),
    },
    "Table 6": {
        "wavelet_haar": dict(zip(T_METRICS, (_v(0.884, 0.055), _v(0.668, 0.217),
                                             _v(0.535, 0.096), _v(0.265, 0.078),
                                             _v(0.029, 0.022)))),
        "wavelet_db2": dict(zip(T_METRICS, (_v(0.831, 0.093), _v(0.666, 0.114),
                                            _v(0.473, 0.110), _v(0.225, 0.079),
                                            _v(0.029, 0.036)))),
    },
}
# Tables 5 and 6 print Wavelet-BeT ("Causal" / "Ours") with its Table 1 numbers.
PAPER["Table 5"]["wavelet_bet"] = PAPER["Table 1"]["wavelet_bet"]
PAPER["Table 6"]["wavelet_bet"] = PAPER["Table 1"]["wavelet_bet"]

PAPER_DEMO_ENTROPY_BITS = 2.96
"""Table 2's task-order entropy of the kitchen demonstrations (bits)."""

_SOURCES = {
    "Table 1": "Our approach surpasses or closely matches the baselines BeT and VQ-BeT in all "
               "tasks ... performance is very similar for T1 to T3, but our method shows a "
               "noticeable improvement for T4 and T5",
    "Table 2": "our model's generated task sequences also achieve a higher entropy than BeT "
               "and VQ-BeT",
    "Table 3": "our DP-Wavelet consistently outperforms DP-Transformer",
    "Table 5": "we replace causal convolution with conventional non-causal convolution ... and "
               "notice a substantial drop in performance across all Kitchen tasks",
    "Table 6": "using a flexible, data-driven wavelet representation enables the model to "
               "adaptively capture critical task features, whereas fixed wavelets may not "
               "align as effectively",
}


def _claim(table: str, experiment: str, metric: str, a: str, b: str, kind: str,
           margin: float = 0.0) -> Claim:
    return Claim(
        claim_id=f"{table.replace(' ', '').lower()}.{metric}.{a}-vs-{b}",
        experiment=experiment, paper_table=table, metric=metric, method_a=a, method_b=b,
        kind=kind, margin=margin, paper_a=PAPER[table][a][metric],
        paper_b=PAPER[table][b][metric], source=_SOURCES[table],
    )


def _all_claims() -> tuple[Claim, ...]:
    out = [_claim("Table 3", "pusht", m, "dp_wavelet", "dp_t", ">")
           for m in ("score", "protocol_score")]
    for b in ("bet", "vqbet"):
        out += [_claim("Table 1", "kitchen", t, "wavelet_bet", b, ">=", NON_INFERIORITY_MARGIN)
                for t in ("T1", "T2", "T3")]
        out += [_claim("Table 1", "kitchen", t, "wavelet_bet", b, ">") for t in ("T4", "T5")]
    out += [_claim("Table 2", "kitchen", "entropy_bits", "wavelet_bet", b, ">")
            for b in ("bet", "vqbet")]
    out += [_claim("Table 5", "kitchen", t, "wavelet_bet", "wavelet_noncausal", ">")
            for t in T_METRICS]
    for b in ("wavelet_haar", "wavelet_db2"):
        out += [_claim("Table 6", "kitchen", t, "wavelet_bet", b, ">") for t in T_METRICS]
    return tuple(out)


CLAIMS: tuple[Claim, ...] = _all_claims()
"""Every claim, in the paper's table order."""


def claims_for(experiment: str, methods: Iterable[str] | None = None) -> tuple[Claim, ...]:
    """The claims of `experiment` ('pusht' | 'kitchen') whose two methods are in `methods`
    (all of the experiment's claims when None): e.g. a kitchen run without the ablation
    methods gets Tables 1 and 2 only."""
    if experiment not in REFERENCE_NOTES:
        raise ValueError(f"experiment must be one of {sorted(REFERENCE_NOTES)}, "
                         f"got {experiment!r}")
    have = None if methods is None else set(methods)
    return tuple(c for c in CLAIMS if c.experiment == experiment
                 and (have is None or {c.method_a, c.method_b} <= have))


def pusht_outcomes(max_reward: Any, success: Any, *, n_random: int) -> dict[str, np.ndarray]:
    """Per-rollout Push-T outcomes for `decide`.

    max_reward, success: (n_seeds, n_random + n_protocol), the random starts first and the
    original protocol's starts after them (as `experiments.pusht.evaluate_method` rolls them
    out) -> {'score', 'success'}: (n_seeds, n_random) and {'protocol_score',
    'protocol_success'}: (n_seeds, n_protocol), float64.
    """
    r = np.asarray(max_reward, np.float64)
    s = np.asarray(success, np.float64)
    if r.ndim != 2 or r.shape != s.shape:
        raise ValueError(f"max_reward and success must have the same shape (n_seeds, "
                         f"n_rollouts), got {r.shape} and {s.shape}")
    if not 1 <= n_random <= r.shape[1]:
        raise ValueError(f"n_random must be in [1, {r.shape[1]}], got {n_random}")
    out = {"score": r[:, :n_random], "success": s[:, :n_random]}
    if n_random < r.shape[1]:
        out["protocol_score"] = r[:, n_random:]
        out["protocol_success"] = s[:, n_random:]
    return out


def kitchen_outcomes(task_order: Any) -> dict[str, np.ndarray]:
    """Per-rollout kitchen outcomes for `decide`.

    task_order: (n_seeds, n_rollouts, max_tasks) completed task ids in order, -1 padded (as
    `experiments.kitchen.evaluate_method`) -> {'T1'..'T5': (n_seeds, n_rollouts) float 0/1
    "at least N tasks", 'entropy_bits': (n_seeds, n_rollouts) int code of the rollout's task
    order (codes shared by all seeds)}.
    """
    a = np.asarray(task_order)
    if a.ndim != 3:
        raise ValueError(f"task_order must have shape (n_seeds, n_rollouts, max_tasks), got "
                         f"{a.shape}")
    ind = stats.at_least((a >= 0).sum(-1))
    seqs = np.asarray(kitchen_tasks.task_sequences(a.reshape(-1, a.shape[-1])), dtype=object)
    codes = np.unique(seqs.astype(str), return_inverse=True)[1].reshape(a.shape[:2])
    return {**{f"T{n}": v for n, v in ind.items()}, "entropy_bits": codes.astype(np.int64)}
