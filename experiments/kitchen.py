"""Long-horizon kitchen: scripted demos -> BeT, VQ-BeT, Wavelet-BeT over vmapped seeds -> MJX eval.

    python -m experiments.kitchen --seeds 3                 # quick preset: 2-core CPU, minutes
    python -m experiments.kitchen --preset gpu --max-seconds 530 --resume --out runs/kitchen-gpu
    python -m experiments.kitchen --preset gpu --methods wavelet_bet --ablation \\
        --max-seconds 530 --resume --out runs/kitchen-gpu   # Tables 5/6 (Wavelet-BeT reused)
    taskset -c 0 python -m experiments.kitchen --preset cpu --ablation --out runs/kitchen-cpu
    python -m experiments.kitchen eval --run runs/kitchen-gpu --n-envs 2000 --eval-seed 1
    python -m experiments.kitchen collect --n-demos 566 --data kitchen_demos.npz

Re-creates the Kitchen columns of the paper's Table 1 (P(at least N tasks), N = 1..5) and
Table 2 (task-sequence entropy) and, with --ablation, Tables 5 and 6, on our MJX kitchen
(envs/kitchen.py) with our scripted demonstrator (envs/kitchen_expert.py). This is an MJX
re-creation with primitive geoms and a sphere end effector, NOT the Franka (relay) kitchen and
not its 566 human demos, so the paper's numbers are printed only as labelled reference rows.

Each table runs through experiments.protocol (resumable chunks, learning curves, evaluations
saved with their fingerprints, decisions, bundle). Per seed, every method is rolled out in N
parallel 280-step episodes from N reset states drawn from one key (--eval-seed): every seed of
every method starts from the same states, so the decisions pair them. Reported: mean ± sample
std (ddof=1) over seeds of T_N = fraction of rollouts that completed at least N distinct tasks,
and the entropy of the empirical distribution of completed-task-order strings over all rollouts
(BeT's metric; in BITS, log2, as BeT's `compute_task_entropy`; nats are listed too). The demos'
own entropy (bits) is the "Demonstrations" row. A finished table ends with the paper's claims
decided (difference, 95% bootstrap CI, verdict) in its result bundle: `results/<table>/` for
the gpu and cpu presets, `<run dir>/bundle/` otherwise (--bundle DIR to choose). Outputs in
the run directory printed last: table1/table2(/table5/table6) .md/.csv/.json, results.json,
results.csv (per seed), <method>/rollouts.npz + .json (every rollout's task order and the
fingerprint of what determined it), <method>/curves.jsonl, learning_curves.png, bar chart of
T1..T5, most frequent task orders, training losses.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from envs import kitchen as K
from envs import kitchen_expert, kitchen_tasks
from envs.kitchen_tasks import order_counts
from experiments import claims, cli, plots, protocol, rundir
from experiments.tables import Cell, Table
from wpjax import data as wdata
from wpjax import stats
from wpjax.algos import bet, vqbet
from wpjax.evaluate import make_rollout
from wpjax.nn import MinGPTConfig, WaveletConfig
from wpjax.train import TrainConfig, epochs_to_steps
from wpjax.xla import env_jit

METHOD_NAMES = {
    "bet": "BeT",
    "vqbet": "VQ-BeT",
    "wavelet_bet": "Wavelet-BeT (ours)",
    "wavelet_noncausal": "Wavelet-BeT, non-causal conv",
    "wavelet_haar": "Wavelet-BeT, fixed Haar",
    "wavelet_db2": "Wavelet-BeT, fixed DB2",
}
MAIN_METHODS = ("bet", "vqbet", "wavelet_bet")
ABLATION_METHODS = ("wavelet_noncausal", "wavelet_haar", "wavelet_db2")
T_COLS = ("T1", "T2", "T3", "T4", "T5")
ENT_COL, NATS_COL, DISTINCT_COL = "entropy (bits)", "entropy (nats)", "distinct orders"
CURVE_METRICS = (*T_COLS, "entropy_bits")
"""What a learning-curve point records per seed (keys of `claims.METRICS`)."""

# The paper's numbers (wavelet_policy.tex), mean ± std over 3 seeds, on the original Franka
# kitchen with its 566 human demos: (mean, std) per T1..T5. (experiments.claims holds a second,
# independent transcription; tests/test_results_bundle.py checks that the two agree.)
PAPER_T = {
    "bet": ((0.948, 0.034), (0.773, 0.065), (0.562, 0.095), (0.275, 0.066), (0.027, 0.023)),
    "vqbet": ((0.950, 0.021), (0.775, 0.046), (0.559, 0.105), (0.306, 0.057), (0.029, 0.020)),
    "wavelet_bet": ((0.953, 0.020), (0.775, 0.057), (0.563, 0.063), (0.339, 0.071),
                    (0.041, 0.027)),
    # Table 5 "Conv" (non-causal P/U/P-hat/U-hat), Table 6 "Haar" and "DB2"
    "wavelet_noncausal": ((0.494, 0.099), (0.259, 0.091), (0.112, 0.057), (0.033, 0.022),
                          (0.002, 0.004)),
    "wavelet_haar": ((0.884, 0.055), (0.668, 0.217), (0.535, 0.096), (0.265, 0.078),
                     (0.029, 0.022)),
    "wavelet_db2": ((0.831, 0.093), (0.666, 0.114), (0.473, 0.110), (0.225, 0.079),
                    (0.029, 0.036)),
}
# Table 2 (Kitchen entropy, bits): methods mean ± std over 3 seeds; demos a single number
PAPER_ENTROPY = {"bet": (2.506, 0.078), "vqbet": (2.508, 0.075), "wavelet_bet": (2.511, 0.069)}
PAPER_DEMO_ENTROPY = 2.96
# labels of the paper's rows
PAPER_LABEL = {"bet": "BeT", "vqbet": "VQ-BeT", "wavelet_bet": "Ours",
               "wavelet_noncausal": "Conv", "wavelet_haar": "Haar", "wavelet_db2": "DB2"}
EXPERT_TAG = "v3"  # bump when the demonstrator's distribution changes (cache file names)

EVALUATION = "rollouts"
"""The name of the kitchen's evaluation: `<method>/rollouts.npz` + `.json` in a run."""
EVAL_PROTOCOL = "kitchen/shared-starts/1"
"""How an evaluation draws its starts and keys (`make_evaluator`); part of every evaluation
fingerprint, so evaluations made another way are never reused."""
CURVE_SEED = 1
"""Key of the learning curves' starts and policy samples: fixed, not --eval-seed, so a run
resumed with another --eval-seed keeps one curve; different from the default --eval-seed 0,
so the final numbers are not measured on the starts the curves watched. A curve point equals
`eval --n-envs <curve_envs> --eval-seed 1` of that step's checkpoint."""


@dataclasses.dataclass(frozen=True)
class KitchenTable:
    """One result table of the kitchen: its id, title and methods (all trained for the same
    number of steps); its claims are `claims.claims_for("kitchen", methods)`."""

    table_id: str
    title: str
    methods: tuple[str, ...]


TABLES = (
    KitchenTable("kitchen-t1t2", "Kitchen, Tables 1 and 2: BeT vs VQ-BeT vs Wavelet-BeT",
                 MAIN_METHODS),
    KitchenTable("kitchen-t5t6", "Kitchen, Tables 5 and 6: causal vs non-causal convolution, "
                 "learnable vs fixed lifting", ("wavelet_bet", *ABLATION_METHODS)),
)
"""The two tables. Wavelet-BeT is in both: a run directory that holds its finished run serves
both tables (same config and steps), so Tables 5/6 train only the three ablations there."""


def tables_for(methods: Sequence[str]) -> list[KitchenTable]:
    """The tables a run of `methods` makes: those of TABLES whose methods are all asked, in
    order, when they cover `methods`; else one table of exactly `methods` (id
    'kitchen-<methods>', deciding the claims among them, if any)."""
    have = list(dict.fromkeys(methods))
    full = [t for t in TABLES if set(t.methods) <= set(have)]
    if full and {m for t in full for m in t.methods} == set(have):
        return full
    names = ", ".join(METHOD_NAMES[m] for m in have)
    return [KitchenTable("kitchen-" + "-".join(m.replace("_", "") for m in have),
                         f"Kitchen: {names}", tuple(have))]


def table_id(table: KitchenTable, preset: str) -> str:
    """The bundle folder of `table` for `preset`: the table's id for gpu ('kitchen-t1t2'),
    '<id>-<preset>' otherwise ('kitchen-t1t2-cpu'), so the presets' bundles stand side by side."""
    return table.table_id if preset == "gpu" else f"{table.table_id}-{preset}"


# ----------------------------------------------------------------------------- presets


@dataclasses.dataclass(frozen=True)
class KitchenPreset:
    """Everything one kitchen run needs (frozen; see `quick`, `paper`, `gpu`, `cpu`, `tiny`).

    `policies` holds the main methods' configs; the ablations are derived from `wavelet_bet`
    (`ablation_config`). Training length: `steps` for every method when set (one count for a
    whole table: the table presets gpu and cpu, and tiny), else `epochs` per method
    (converted to optimiser steps from the dataset's training windows), else `train.steps`.
    `curve_points` learning-curve points per method (0: none), each on `curve_envs` envs per
    seed. `budget`: the table's time budget and the estimates `steps` was chosen from.
    `precompile`: compile each method's curve and evaluation programs in a background thread
    while it trains (on a GPU the host is otherwise idle; on a 2-core CPU it would slow the
    training).
    """

    name: str
    n_demos: int
    policies: tuple[tuple[str, Any], ...]
    train: TrainConfig
    n_eval_envs: int  # parallel rollouts per seed
    epochs: tuple[tuple[str, float], ...] = ()
    steps: int | None = None
    curve_points: int = 0
    curve_envs: int = 0
    budget: protocol.Budget | None = None
    precompile: bool = False  # compile a method's rollout programs while it trains (GPU)
    expert_batch: int = 128
    top_k: int = 10  # task orders in the plot

    def __post_init__(self) -> None:
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1 or None, got {self.steps}")
        if self.curve_points < 0 or (self.curve_points and self.curve_envs < 1):
            raise ValueError("curve_points must be >= 0, and curve_envs >= 1 when there are "
                             f"curves; got {self.curve_points}, {self.curve_envs}")

    def policy_config(self, method: str) -> Any:
        """Config (BeTConfig / VQBeTConfig) of `method`, ablations derived from wavelet_bet."""
        base = dict(self.policies)
        if method in base:
            return base[method]
        if method in ABLATION_METHODS:
            return ablation_config(base["wavelet_bet"], method)
        raise KeyError(f"method {method!r} not in preset {self.name!r}")

    def train_config(self, method: str, n_windows: int, steps: int | None = None) -> TrainConfig:
        """TrainConfig of `method`: `steps` if given, else the preset's `steps`, else epochs
        over `n_windows`, else the preset's `train.steps`. Logging and checkpoint intervals are
        cut to the step count (a schedule is defined over `steps`: warmup and cosine, where the
        train config has them, span the run, never a longer one cut short)."""
        steps = self.steps if steps is None else steps
        if steps is None:
            ep = dict(self.epochs)
            ep_m = ep.get(method, ep.get("wavelet_bet") if method in ABLATION_METHODS else None)
            if ep_m is not None:
                steps = epochs_to_steps(n_windows, self.train.batch_size, ep_m)
        if steps is None:
            return self.train
        steps = int(steps)
        return dataclasses.replace(self.train, steps=steps,
                                   log_every=min(self.train.log_every, steps),
                                   ckpt_every=min(self.train.ckpt_every, steps))

    def curve_every(self, train: TrainConfig) -> int | None:
        """Steps between learning-curve points for `train` (None: no curves): about
        steps / curve_points, a multiple of `train.log_every` so that every train chunk has
        the same length (one compiled train program)."""
        if not self.curve_points:
            return None
        raw = max(1, train.steps // self.curve_points)
        return max(train.log_every, raw // train.log_every * train.log_every)


def ablation_config(cfg: bet.BeTConfig, method: str) -> bet.BeTConfig:
    """Wavelet-BeT ablation: non-causal P/U convs (Table 5) or fixed Haar / DB2 lifting (Table 6).

    Splitters, converters and fusers stay learnable (as in the paper).
    """
    if not isinstance(cfg.trunk, WaveletConfig):
        raise TypeError(f"ablations need a WaveletConfig trunk, got {type(cfg.trunk).__name__}")
    change = {"wavelet_noncausal": {"causal": False}, "wavelet_haar": {"lifting": "haar"},
              "wavelet_db2": {"lifting": "db2"}}
    if method not in change:
        raise ValueError(f"method must be one of {list(change)}, got {method!r}")
    return dataclasses.replace(cfg, trunk=dataclasses.replace(cfg.trunk, **change[method]))


def _small_policies(*, vq_steps: int) -> tuple[tuple[str, Any], ...]:
    """The quick and cpu presets' trunks: MinGPT 2 layers / 2 heads / 16 embd, WaveletNet 2
    levels / 16 embd, VQ-BeT 2 x 8 codes (its tokenizer trained `vq_steps` steps); window 10,
    16 bins, offset scale 100."""
    common_bet = dict(n_bins=16, window=10, offset_scale=100.0)
    return (
        ("bet", bet.BeTConfig(trunk=MinGPTConfig.quick(), **common_bet)),
        ("vqbet", vqbet.VQBeTConfig(
            trunk=MinGPTConfig.quick(out_dim=32), window=10, vq_codes=8, vq_steps=vq_steps)),
        ("wavelet_bet", bet.BeTConfig(trunk=WaveletConfig.quick(), **common_bet)),
    )


def quick() -> KitchenPreset:
    """2-core CPU, a few minutes: tiny trunks, 100 demos, 300 steps, 64 envs per seed."""
    return KitchenPreset(
        name="quick",
        n_demos=100,
        policies=_small_policies(vq_steps=300),
        train=dataclasses.replace(
            TrainConfig.quick(), steps=300, batch_size=64, lr=1e-3, weight_decay=0.01,
            grad_clip=1.0, log_every=50, ckpt_every=300, val_fraction=0.0,
        ),
        n_eval_envs=64,
        expert_batch=50,
        top_k=8,
    )


def tiny() -> KitchenPreset:
    """Smoke test (the test suite): 1-level 8-wide trunks, window 4, 6 demos, 10 steps, 4 envs
    per seed, learning-curve points at steps 5 and 10 on 4 envs (the final evaluation's
    compiled program serves the curves, compiled in the background as on a GPU)."""
    gpt = MinGPTConfig.quick(n_layer=1, n_head=1, n_embd=8)
    wav = WaveletConfig.quick(n_levels=1, n_head=1, n_embd=8)
    common_bet = dict(n_bins=4, window=4, offset_scale=10.0, kmeans_iters=5)
    return KitchenPreset(
        name="tiny",
        n_demos=6,
        policies=(
            ("bet", bet.BeTConfig(trunk=gpt, **common_bet)),
            ("vqbet", vqbet.VQBeTConfig(
                trunk=dataclasses.replace(gpt, out_dim=8), window=4, feat_dim=8,
                head_hidden=(8,), vq_codes=4, vq_latent=8, vq_hidden=(8,), vq_steps=5,
                vq_batch=32)),
            ("wavelet_bet", bet.BeTConfig(trunk=wav, **common_bet)),
        ),
        train=dataclasses.replace(
            TrainConfig.quick(), steps=10, batch_size=16, lr=1e-3, log_every=5, ckpt_every=10,
            val_fraction=0.0,
        ),
        n_eval_envs=4,
        steps=10,
        curve_points=2,
        curve_envs=4,
        precompile=True,  # the gpu preset's path, checked by the tests
        expert_batch=6,
        top_k=5,
    )


def paper() -> KitchenPreset:
    """The paper's settings (GPU): 566 demos; BeT MinGPT 6/6/120, Wavelet-BeT 4 levels / 120,
    VQ-BeT 2 x 16 codes + GPT 6/6/120; window 10, 64 bins, offset scale 1000; AdamW 1e-4
    (BeT's optimiser for all), batch 64; BeT and VQ-BeT 50 epochs, Wavelet-BeT (and its
    ablations) 100 epochs as its official scripts, and since every method of a table trains
    for the same steps (`build_spec`), both tables train every method for 100 epochs (~190k
    steps: hours on one GPU; the gpu preset is the one that fits); 1,000 rollouts per seed."""
    return KitchenPreset(
        name="paper",
        n_demos=566,
        policies=(("bet", bet.kitchen()), ("vqbet", vqbet.kitchen()),
                  ("wavelet_bet", bet.kitchen_wavelet())),
        train=TrainConfig.bet_kitchen(),
        epochs=(("bet", 50.0), ("vqbet", 50.0), ("wavelet_bet", 100.0)),
        n_eval_envs=1000,
        expert_batch=283,
        top_k=10,
    )


GPU_STEPS = 16_000
"""Training steps of every method of the gpu preset's tables: the one number to adjust once
the tables' times are measured (or `--steps N` on every chunk of a run)."""


def _costs(step_ms: float, compile_s: float, curve_compile_s: float, curve_point_s: float,
           eval_s: float) -> protocol.MethodBudget:
    return protocol.MethodBudget(step_seconds=step_ms / 1e3, compile_seconds=compile_s,
                                 curve_compile_seconds=curve_compile_s,
                                 curve_point_seconds=curve_point_s,
                                 eval_seconds={EVALUATION: eval_s})


GPU_BUDGET = protocol.Budget(
    device="one H100",
    limit_seconds=25 * 60,
    setup_seconds=60,
    chunk_seconds=530,
    chunk_overhead_seconds=90,
    methods={
        "bet": _costs(3.0, 20, 12, 1.0, 20),
        "vqbet": _costs(4.5, 60, 12, 1.5, 20),
        "wavelet_bet": _costs(16.0, 70, 20, 3.0, 40),
        "wavelet_noncausal": _costs(16.0, 70, 20, 3.0, 40),
        "wavelet_haar": _costs(11.0, 55, 18, 2.5, 35),
        "wavelet_db2": _costs(11.0, 55, 18, 2.5, 35),
    },
)
"""The gpu preset's estimates, 3 seeds vmapped, batch 64 (`gpu` says where each comes from)."""


def gpu(steps: int = GPU_STEPS) -> KitchenPreset:
    """The tables on one GPU, each in <= 25 minutes on one H100, compile and evaluation
    included: the paper's architectures and optimiser (as `paper`: BeT MinGPT 6/6/120, VQ-BeT
    2 x 16 codes + GPT 6/6/120, Wavelet-BeT 4 levels / 120; window 10, 64 bins, offset scale
    1000; AdamW 1e-4, betas (0.9, 0.95), wd 0.1 on weights, clip 1, batch 64, 5% validation
    episodes) and its 566 demos; every method trained for the same `steps` (default
    `GPU_STEPS` = 16,000: about 9 epochs of the demos' ~116k training windows, against the
    paper's 50 (BeT, VQ-BeT) and 100 (Wavelet-BeT)). BeT's optimiser has a constant learning
    rate, so no schedule is cut short. 3 seeds vmapped (the CLI's default), 1000 rollouts per
    seed on starts shared by every seed and method, 8 learning-curve points per method
    (every 2000 steps) on 256 envs per seed.

    How the steps were chosen (`GPU_BUDGET`, `protocol.Budget.total_seconds`; ms per step of
    the vmapped 3-seed train step, batch 64):

    - BeT 3.0 ms: `--preset paper --methods bet --steps 40000`, 3 seeds, trained in 123 s
      with its ~18 s compile on one H200 (2.6 ms/step), + 15% for an H100.
    - Wavelet-BeT 16.0 ms: one seed 4.62 ms/step on an H200 (BENCHMARKS.md, "Wavelet trunks
      against their baselines"); 3 seeds not measured: taken as 3 x one seed (vmapping saved
      nothing for DP-Wavelet: 3 seeds cost 2.8 x one), + 15% for an H100. Non-causal: the
      same network with 'same' padding, same cost. Fixed Haar / DB2: no P/U convolution
      stacks to train (on the CPU their quick-scale steps cost a third of the learnable
      ones', docs/kitchen.md), estimated at 0.7 x: 11 ms.
    - VQ-BeT 4.5 ms: nothing of VQ-BeT was measured; its GPT is BeT's with two 1024-wide MLP
      heads, estimated at 1.5 x BeT's step. Its tokenizer stage (20k steps of a 128-128-512
      MLP at batch 512, per seed, inside `init`; again in every chunk that resumes VQ-BeT,
      as `fit` initialises before it restores) is counted in its 60 s compile.
    - Compiles of the train program: MinGPT 18 s, WaveletNet 57 s for one seed on an H200
      (BENCHMARKS.md): 20 s and 70 s (55 s without P/U stacks). The evaluation: BeT's 1000
      rollouts x 3 seeds took 19 s with their compile: 20 s, WaveletNet 35-40 s. A curve
      point (256 envs x 3 seeds, 280 sequential policy steps): 1-3 s, its program's compile
      and first point 12-20 s.
    - The run: 60 s (imports; the 566 demos collected once, ~30 s); chunks of 530 s
      (`--max-seconds 530`), each with 90 s of start-up (process, data, re-init, the
      recompile of the method in progress).

    Tables 1/2: setup 60 + BeT (20 + 16k x 3.0 ms + curves 19 + eval 20 = 107) + VQ-BeT (60 +
    72 + 22.5 + 20 = 174.5) + Wavelet-BeT (70 + 256 + 41 + 40 = 407) = 748.5 s of work, in 2
    chunks: 928.5 s = 15.5 min. Tables 5/6 (Wavelet-BeT reused from the same run directory):
    60 + non-causal 407 + Haar (55 + 176 + 35.5 + 35 = 301.5) + DB2 301.5 = 1070 s, in 3
    chunks: 1340 s = 22.3 min (trained alone, with Wavelet-BeT: ~30 min). The curves take 9%
    and 8% of the tables. At 20k steps Tables 5/6 would need 26 min. The run prints its
    projection from the measured step time after a method's first logged chunks, and warns
    when it exceeds the budget.
    """
    train = dataclasses.replace(TrainConfig.bet_kitchen(steps=steps), log_every=500,
                                ckpt_every=2000)
    return KitchenPreset(
        name="gpu",
        n_demos=566,
        policies=(("bet", bet.kitchen()), ("vqbet", vqbet.kitchen()),
                  ("wavelet_bet", bet.kitchen_wavelet())),
        train=train,
        n_eval_envs=1000,
        steps=steps,
        curve_points=8,
        curve_envs=256,
        budget=GPU_BUDGET,
        precompile=True,
        expert_batch=283,
        top_k=10,
    )


CPU_STEPS = 10_000
"""Training steps of every method of the cpu preset's tables (adjust after measuring, or
`--steps N`)."""

CPU_BUDGET = protocol.Budget(
    device="a 2-core CPU",
    limit_seconds=90 * 60,
    setup_seconds=120,
    chunk_seconds=90 * 60,
    chunk_overhead_seconds=30,
    methods={
        "bet": _costs(24.0, 20, 25, 15, 90),
        "vqbet": _costs(40.0, 45, 25, 15, 90),
        "wavelet_bet": _costs(172.0, 125, 35, 25, 150),
        "wavelet_noncausal": _costs(110.0, 125, 35, 25, 150),
        "wavelet_haar": _costs(35.0, 60, 25, 15, 120),
        "wavelet_db2": _costs(35.0, 60, 25, 15, 120),
    },
)
"""The cpu preset's estimates, 3 seeds vmapped, batch 64 (`cpu` says where each comes from)."""


def cpu(steps: int = CPU_STEPS) -> KitchenPreset:
    """The tables on a 2-core CPU, <= 90 minutes each: a reduced budget, labelled so in every
    table and bundle ("cpu preset: reduced budget"). The protocol of `gpu` (one step count for
    every method, 3 seeds, shared starts, learning curves, decisions, bundles) with the quick
    preset's trunks (MinGPT 2 layers / 2 heads / 16 embd, WaveletNet 2 levels / 16 embd,
    VQ-BeT 2 x 8 codes; window 10, 16 bins, offset scale 100), which learn at this scale (at
    3,000 steps on 100 demos they complete a first task in 18-29% of the rollouts, against
    3-6% at 300 steps, docs/kitchen.md), the 566 demos, AdamW 1e-3 (constant), wd 0.01, clip
    1, batch 64, `CPU_STEPS` = 10,000 steps, 500 rollouts per seed, 4 curve points (every 2500
    steps) on 64 envs per seed; one process (no chunks).

    How the steps were chosen (`CPU_BUDGET`): ms per 3-seed step at batch 64 on the 2-core
    CPU at the load of docs/kitchen.md's quick-scale runs (load 2-5), from their train times
    at 3,000 steps less their compiles: BeT 24, VQ-BeT 40, Wavelet-BeT 172 (its compile 125 s),
    non-causal 110, fixed Haar / DB2 35. Their 64-env evaluations (26-41 s with their
    compile) give a curve point 15-25 s and its program's compile 25-35 s; the final 500-env
    evaluation 90-150 s; 120 s once for the 566 demos (collected in 27 s at load 3.6) and the
    imports, 30 s for the process.

    Tables 1/2: 120 + BeT (20 + 10k x 24 ms + curves 70 + eval 90 = 420) + VQ-BeT (45, its
    1000-step tokenizer per seed included, + 400 + 70 + 90 = 605) + Wavelet-BeT (125 + 1720 +
    110 + 150 = 2105) + 30 = 3280 s = 54.7 min.
    Tables 5/6 (Wavelet-BeT reused): 120 + non-causal (125 + 1100 + 110 + 150 = 1485) + Haar
    (60 + 350 + 70 + 120 = 600) + DB2 600 + 30 = 2835 s = 47.3 min. Curves: 8% and 9%. The 90
    minutes leave room for a machine 1.6x slower than the one measured (more load from other
    jobs slows it further); the run prints its projection from the measured step time and
    warns beyond 90 minutes.
    """
    train = dataclasses.replace(
        TrainConfig.bet_kitchen(steps=steps), lr=1e-3, weight_decay=0.01, log_every=250,
        ckpt_every=2500)
    return KitchenPreset(
        name="cpu",
        n_demos=566,
        policies=_small_policies(vq_steps=1000),
        train=train,
        n_eval_envs=500,
        steps=steps,
        curve_points=4,
        curve_envs=64,
        budget=CPU_BUDGET,
        expert_batch=283,
        top_k=10,
    )


PRESETS = {"quick": quick, "paper": paper, "gpu": gpu, "cpu": cpu, "tiny": tiny}


def make_policy(method: str, cfg: Any):
    """Policy of `method` (VQ-BeT or BeT with the given trunk)."""
    return vqbet.make_policy(cfg) if method == "vqbet" else bet.make_policy(cfg)


# ----------------------------------------------------------------------------- data


def default_data_path(n_demos: int, seed: int) -> Path:
    """Cache file of the scripted demos: runs/kitchen/demos/expert-<tag>-<n>-seed<k>.npz."""
    return rundir.RUNS / "kitchen" / "demos" / f"expert-{EXPERT_TAG}-{n_demos}-seed{seed}.npz"


def demo_orders(ds: wdata.EpisodeDataset) -> list[list[int]] | None:
    """Task orders of the dataset's episodes from its meta (None when the meta has none)."""
    try:
        orders = ds.meta_dict().get("task_orders")
    except (json.JSONDecodeError, TypeError, AttributeError):
        return None
    if orders is None or len(orders) != ds.n_episodes:
        return None
    return [list(map(int, o)) for o in orders]


def first_episodes(ds: wdata.EpisodeDataset, n: int) -> wdata.EpisodeDataset:
    """The first `n` episodes of `ds` (meta task_orders cut to match)."""
    if n >= ds.n_episodes:
        return ds
    sub = ds.select_episodes(np.arange(n))
    meta = ds.meta_dict()
    if isinstance(meta.get("task_orders"), list):
        meta["task_orders"] = meta["task_orders"][:n]
    return dataclasses.replace(sub, meta=json.dumps(meta))


def load_or_collect(
    path: Path, n_demos: int, *, seed: int, batch: int, progress: bool = True
) -> wdata.EpisodeDataset:
    """Demo dataset at `path` (first `n_demos` episodes); collected and saved when missing."""
    if path.exists():
        with cli.user_errors(f"--data {path}", "pass a demo .npz written by `python -m "
                             "experiments.kitchen collect`, or a new --data path to collect"):
            ds = wdata.load_npz(path)
        if ds.n_episodes < n_demos:
            raise SystemExit(f"{path} holds {ds.n_episodes} demos, fewer than the {n_demos} "
                             "asked for; delete it or pass --n-demos")
        try:
            expert = ds.meta_dict().get("expert_config", {})
        except (json.JSONDecodeError, AttributeError):
            expert = {}
        cur = dataclasses.asdict(kitchen_expert.ExpertConfig())
        if expert and expert.get("temperature") != cur["temperature"]:
            print(f"warning: {path} was collected with a different demonstrator "
                  f"(temperature {expert.get('temperature')}, now {cur['temperature']})",
                  flush=True)
        return first_episodes(ds, n_demos)
    print(f"collecting {n_demos} scripted kitchen demos into {path} ...", flush=True)
    t0 = time.time()
    raw = kitchen_expert.collect(n_demos, key=jax.random.PRNGKey(seed), batch=batch,
                                 progress=progress)
    ds = wdata.EpisodeDataset.create(raw["obs"], raw["action"], raw["episode_ends"],
                                     raw["state"], raw["meta"])
    path.parent.mkdir(parents=True, exist_ok=True)
    wdata.save_npz(path, ds)
    meta = json.loads(raw["meta"])
    print(f"  {ds.n_episodes} demos from {meta['n_tried']} attempts "
          f"(success {meta['success_rate']:.3f}), {ds.obs.shape[0]} steps, task-order entropy "
          f"{kitchen_expert.demo_entropy(raw):.3f} bits, in {time.time() - t0:.0f} s", flush=True)
    return ds


def n_train_windows(policy: Any, train: TrainConfig, ds: wdata.EpisodeDataset) -> int:
    """Training windows `fit` will sample from (after its validation split)."""
    train_ds, _ = wdata.split_episodes(ds, train.val_fraction, seed=train.split_seed)
    return wdata.make_window_index(train_ds.episode_ends, policy.window, policy.pad_before,
                                   policy.pad_after).n_windows


# ----------------------------------------------------------------------------- metrics


def seed_metrics(orders: np.ndarray) -> dict[str, np.ndarray]:
    """(n_seeds, n_envs, max_tasks) -1-padded task ids -> the tables' columns per seed
    (T1..T5, bits, nats, distinct), each (S,): `envs.kitchen_tasks.seed_metrics`."""
    m = kitchen_tasks.seed_metrics(orders)
    return {**{c: m[c] for c in T_COLS}, ENT_COL: m["entropy_bits"],
            NATS_COL: m["entropy_nats"], DISTINCT_COL: m["n_sequences"]}


def curve_metrics(orders: np.ndarray) -> dict[str, np.ndarray]:
    """(n_seeds, n_envs, max_tasks) task orders -> a learning-curve point {T1..T5,
    entropy_bits}: (n_seeds,) each (`CURVE_METRICS`)."""
    m = seed_metrics(orders)
    return {**{c: m[c] for c in T_COLS}, "entropy_bits": m[ENT_COL]}


# ----------------------------------------------------------------------------- evaluation


@functools.cache
def _batched_reset(env: K.KitchenEnv) -> Callable[[jax.Array], Any]:
    """`env`'s vmapped reset, compiled once per env (every method of a run starts from states
    of the same shape)."""
    return env_jit(jax.vmap(env.reset))


def evaluation_starts(env: K.KitchenEnv, n_envs: int, *, key: jax.Array) -> Any:
    """`n_envs` reset states drawn from one key: a brax State whose leaves lead with
    (n_envs,). Every seed and every method of an evaluation starts from these."""
    if not isinstance(n_envs, int | np.integer) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive int, got {n_envs!r}")
    return _batched_reset(env)(jax.random.split(key, int(n_envs)))


@dataclasses.dataclass(frozen=True)
class Evaluator:
    """A policy's rollout program, compiled once, on starts shared by every seed.

    `evaluator(params)`: params with a leading seed axis (n_seeds, ...) -> task orders
    (n_seeds, n_envs, 7) int32, -1 padded. Column j of every seed started from `starts[j]`;
    seed i samples its actions with `split(policy_key, n_seeds)[i]`. Same params, same numbers.
    `records(params)`: the program's `wpjax.evaluate.Records` (with the first `n_record` envs'
    observations per step when `make_evaluator` was asked to record them).
    """

    program: Callable[..., Any]
    starts: Any
    policy_key: jax.Array
    n_envs: int
    n_seeds: int

    def records(self, params: Any) -> Any:
        """Records (n_seeds, n_envs) of one evaluation of `params`, on the host."""
        return jax.device_get(self.program(params, self.policy_key, self.starts))

    def __call__(self, params: Any) -> np.ndarray:
        rec = self.records(params)
        orders = np.asarray(rec.final_info["task_order"], np.int32)
        n_done = np.asarray(rec.final_info["n_done"])
        if not np.array_equal((orders >= 0).sum(-1), n_done):
            raise RuntimeError("env info inconsistent: task_order and n_done disagree")
        return orders


def rollout_program(env: K.KitchenEnv, policy: Any, *, n_envs: int, n_seeds: int,
                    record_states: int = 0) -> Callable[..., Any]:
    """The jitted `(params, policy_key, starts) -> Records` of `policy` on `n_envs` 280-step
    episodes for each of `n_seeds` seeds (`wpjax.evaluate.make_rollout`); `record_states`: keep
    the observations of the first that many envs at every step (index 0: the start)."""
    if not isinstance(n_seeds, int | np.integer) or n_seeds < 1:
        raise ValueError(f"n_seeds must be a positive int, got {n_seeds!r}")
    return make_rollout(env, policy, n_envs=int(n_envs), n_seeds=int(n_seeds),
                        max_steps=env.config.episode_length,
                        final_info_keys=("task_order", "n_done"), success_key=None,
                        record_states=record_states, record_fn=lambda s: s.obs)


def make_evaluator(env: K.KitchenEnv, policy: Any, *, n_envs: int, n_seeds: int,
                   key: jax.Array, record_states: int = 0,
                   program: Callable[..., Any] | None = None) -> Evaluator:
    """`Evaluator` of `policy` on `n_envs` 280-step episodes per seed: `key` splits into the
    starts' key (`evaluation_starts`) and the policy's key (one per seed). `program`: a
    `rollout_program` of the same policy, n_envs and n_seeds to reuse (compiled once)."""
    k_starts, k_policy = jax.random.split(key)
    if program is None:
        program = rollout_program(env, policy, n_envs=n_envs, n_seeds=n_seeds,
                                  record_states=record_states)
    return Evaluator(program=program, starts=evaluation_starts(env, n_envs, key=k_starts),
                     policy_key=k_policy, n_envs=int(n_envs), n_seeds=int(n_seeds))


@dataclasses.dataclass
class Evaluators:
    """`Evaluator`s of one policy that share one compiled program per n_envs:
    `evaluators(n_envs, key)` (the curves' and the final evaluation's, when their n_envs agree,
    compile once)."""

    env: K.KitchenEnv
    policy: Any
    n_seeds: int
    programs: dict[int, Callable[..., Any]] = dataclasses.field(default_factory=dict)

    def __call__(self, n_envs: int, key: jax.Array) -> Evaluator:
        if n_envs not in self.programs:
            self.programs[n_envs] = rollout_program(self.env, self.policy, n_envs=n_envs,
                                                    n_seeds=self.n_seeds)
        return make_evaluator(self.env, self.policy, n_envs=n_envs, n_seeds=self.n_seeds,
                              key=key, program=self.programs[n_envs])


def evaluate_method(env: K.KitchenEnv, policy: Any, params: Any, *, n_envs: int,
                    key: jax.Array) -> np.ndarray:
    """Roll out seed-stacked `params` on `n_envs` shared starts per seed -> task orders
    (n_seeds, n_envs, 7) (`make_evaluator`, compiled for this call)."""
    leaves = jax.tree.leaves(params)
    if not leaves or np.ndim(leaves[0]) < 1:
        raise ValueError("params must be a pytree of arrays with a leading seed axis")
    ev = make_evaluator(env, policy, n_envs=n_envs, n_seeds=int(leaves[0].shape[0]), key=key)
    return ev(params)


def make_curve_fn(evaluator: Evaluator) -> Callable[[int, Any], dict[str, np.ndarray]]:
    """`fit`'s `evaluate_fn`: (step, eval params) -> `curve_metrics` of `evaluator`'s rollouts
    (the same compiled program at every point)."""

    def curve_fn(step: int, params: Any) -> dict[str, np.ndarray]:
        del step  # the point depends on the params only
        return curve_metrics(evaluator(params))

    return curve_fn


def curve_key() -> jax.Array:
    """Key of the learning curves' evaluator (`CURVE_SEED`)."""
    return jax.random.PRNGKey(CURVE_SEED)


# ----------------------------------------------------------------------------- tables


def make_tables(
    results: dict[str, dict[str, np.ndarray]], *, demo_bits: float | None, n_demos: int,
    n_envs: int, n_seeds: int, preset: str, budget: str | None = None,
) -> dict[str, Table]:
    """Tables 1 and 2 (and 5, 6 when ablation results are present) with paper reference rows.

    `budget`: what the numbers cost (`budget_label`), stated in every table's note."""
    base_note = (
        "MJX re-creation of the relay kitchen (primitive geoms, sphere end effector, scripted "
        "demos), NOT the Franka kitchen: rows marked (paper, reference) are the paper's numbers "
        "on the original env and human demos, for reference only. Measured rows: mean ± sample "
        f"std (ddof=1) over {n_seeds} seeds, {n_envs} rollouts of 280 steps per seed, from "
        "starts shared by every seed and method."
        + ("" if budget is None else f" Budget: {budget}.")
    )
    t_note = base_note + " T_N = fraction of rollouts that completed at least N distinct tasks."
    tables: dict[str, Table] = {}
    main = [m for m in MAIN_METHODS if m in results]
    if main:
        t1 = Table(
            title=f"Table 1 (Kitchen): P(at least N tasks), preset {preset}",
            columns=list(T_COLS), note=t_note)
        for m in main:
            t1.add(METHOD_NAMES[m], {c: results[m][c] for c in T_COLS})
        for m in main:
            t1.add_reference(PAPER_LABEL[m], {c: Cell(mean=v[0], std=v[1], n=3)
                                              for c, v in zip(T_COLS, PAPER_T[m])})
        tables["table1"] = t1
        t2 = Table(
            title=f"Table 2 (Kitchen): task-sequence entropy, preset {preset}",
            columns=[ENT_COL, NATS_COL, DISTINCT_COL],
            note=base_note + " Entropy of the empirical distribution of completed-task-order "
                 "strings over all rollouts (a rollout with no task is the empty string), in "
                 "bits (log2, BeT's compute_task_entropy, the base of the paper's 2.96); nats "
                 f"for comparison. Demonstrations: our {n_demos} scripted demos (one number).")
        for m in main:
            t2.add(METHOD_NAMES[m], {k: results[m][k] for k in (ENT_COL, NATS_COL, DISTINCT_COL)})
        if demo_bits is not None:
            t2.add(f"Demonstrations (ours, {n_demos})",
                   {ENT_COL: demo_bits, NATS_COL: demo_bits * np.log(2.0)})
        for m in main:
            mean, std = PAPER_ENTROPY[m]
            t2.add_reference(PAPER_LABEL[m], {ENT_COL: Cell(mean=mean, std=std, n=3)})
        t2.add_reference("Demonstrations", {ENT_COL: PAPER_DEMO_ENTROPY})
        tables["table2"] = t2
    ours = "wavelet_bet" in results
    if "wavelet_noncausal" in results:
        t5 = Table(
            title=f"Table 5 (Kitchen): causal vs non-causal convolution, preset {preset}",
            columns=list(T_COLS), note=t_note + " Non-causal: 'same'-padded P/U/P-hat/U-hat.")
        t5.add("Conv (Wavelet-BeT, non-causal)",
               {c: results["wavelet_noncausal"][c] for c in T_COLS})
        if ours:
            t5.add("Causal (Wavelet-BeT)", {c: results["wavelet_bet"][c] for c in T_COLS})
        for m, label in (("wavelet_noncausal", "Conv"), ("wavelet_bet", "Causal")):
            t5.add_reference(label, {c: Cell(mean=v[0], std=v[1], n=3)
                                     for c, v in zip(T_COLS, PAPER_T[m])})
        tables["table5"] = t5
    if "wavelet_haar" in results or "wavelet_db2" in results:
        t6 = Table(
            title=f"Table 6 (Kitchen): fixed vs learnable wavelet, preset {preset}",
            columns=list(T_COLS),
            note=t_note + " Haar / DB2: fixed lifting steps in place of P/U/P-hat/U-hat; "
                 "splitters, converters and fusers stay learnable.")
        for m, label in (("wavelet_haar", "Haar"), ("wavelet_db2", "DB2"),
                         ("wavelet_bet", "Ours (learnable)")):
            if m in results:
                t6.add(label, {c: results[m][c] for c in T_COLS})
        for m in ("wavelet_haar", "wavelet_db2", "wavelet_bet"):
            t6.add_reference(PAPER_LABEL[m], {c: Cell(mean=v[0], std=v[1], n=3)
                                              for c, v in zip(T_COLS, PAPER_T[m])})
        tables["table6"] = t6
    return tables


# ----------------------------------------------------------------------------- the table spec


def env_settings(env: K.KitchenEnv) -> dict[str, Any]:
    """The env's settings (its `KitchenConfig` as plain JSON), as they enter every evaluation's
    fingerprint."""
    return json.loads(json.dumps(dataclasses.asdict(env.config)))


def budget_label(preset: str, *, steps: int, n_seeds: int, n_envs: int) -> str:
    """What a table's numbers cost, as every rendering of them says it, e.g. 'gpu preset:
    16000 steps per method, 3 seeds, 1000 rollouts per seed'; the cpu preset's reads 'cpu
    preset: reduced budget: ...', quick and tiny's '<name> preset: smoke budget: ...'."""
    body = f"{steps} steps per method, {n_seeds} seeds, {n_envs} rollouts per seed"
    if preset == "cpu":
        return f"cpu preset: reduced budget: {body}, a 2-core CPU"
    if preset in ("quick", "tiny"):
        return f"{preset} preset: smoke budget: {body}"
    if preset == "gpu":
        return f"gpu preset: {body} (the paper trains 50-100 epochs)"
    return f"{preset} preset: {body}"


def build_spec(
    table: KitchenTable, preset: KitchenPreset, *, seeds: Sequence[int],
    dataset: wdata.EpisodeDataset | None, n_envs: int, eval_seed: int,
    steps: int | None = None, demos: Mapping[str, Any] | None = None,
    env: K.KitchenEnv | None = None,
) -> protocol.TableSpec:
    """`table` of `preset` as `experiments.protocol` runs it.

    Its evaluation 'rollouts' (`EVALUATION`): `n_envs` 280-step episodes per seed from starts
    drawn from `eval_seed` and shared by every seed and method (`make_evaluator`), arrays
    {'task_order': (n_seeds, n_envs, 7), 'T1'..'T5', 'entropy_bits': (n_seeds,)}; its
    fingerprint adds the env's settings, n_envs, the eval seed and `EVAL_PROTOCOL` to the
    training's. Learning curves on `preset.curve_envs` envs from `CURVE_SEED`; one compiled
    rollout program per method and n_envs, shared by the curves and the final evaluation
    when their n_envs agree. Every method trains for `steps` (default: the preset's; a
    preset of epochs per method, paper, gives each the longest of its table's). `dataset`
    None: the eval command (nothing trains; pass the run's `steps`). `demos`: the demo
    statistics for the tables and notes (`demo_stats`).
    """
    env = env if env is not None else K.KitchenEnv(K.KitchenConfig())
    n_seeds = len(seeds)
    evaluators: dict[str, Evaluators] = {}

    def evaluators_of(m: protocol.MethodRun) -> Evaluators:
        if m.key not in evaluators:
            evaluators[m.key] = Evaluators(env, m.policy, n_seeds=n_seeds)
        return evaluators[m.key]

    def settings(m: protocol.MethodRun) -> dict[str, Any]:
        del m  # the training's fingerprint holds the policy (and BeT's sampling temperature)
        return {"protocol": EVAL_PROTOCOL, "env": env_settings(env), "n_envs": int(n_envs),
                "eval_seed": int(eval_seed)}

    pending: dict[str, protocol.Precompiled] = {}

    def wait(m: protocol.MethodRun) -> None:
        if m.key in pending:
            pending.pop(m.key).wait()

    def prepare(m: protocol.MethodRun, like: Any) -> None:
        if not preset.precompile:
            return
        evs = [evaluators_of(m)(n_envs, jax.random.PRNGKey(eval_seed))]
        if preset.curve_points:
            evs.append(evaluators_of(m)(preset.curve_envs, curve_key()))

        def build() -> None:
            for ev in {id(e.program): e for e in evs}.values():  # each program once
                protocol.lower_and_compile(ev.program, like, ev.policy_key, ev.starts)

        pending[m.key] = protocol.Precompiled.start(build)

    def run_eval(m: protocol.MethodRun, params: Any) -> dict[str, np.ndarray]:
        wait(m)
        orders = evaluators_of(m)(n_envs, jax.random.PRNGKey(eval_seed))(params)
        return {"task_order": orders, **curve_metrics(orders)}

    evaluation = protocol.Evaluation(
        name=EVALUATION, settings=settings, run=run_eval, prepare=prepare,
        what=f"evaluating on {n_envs} shared starts x {n_seeds} seeds")
    policies = {m: make_policy(m, preset.policy_config(m)) for m in table.methods}
    if steps is None and preset.steps is None and preset.epochs and dataset is not None:
        # a preset of epochs per method (paper): the table trains every method for the
        # longest of them, so that all train for the same number of steps
        steps = max(preset.train_config(m, n_train_windows(policies[m], preset.train,
                                                           dataset)).steps
                    for m in table.methods)
    runs = [protocol.MethodRun(key=m, name=METHOD_NAMES[m], policy=policies[m],
                               train=preset.train_config(m, 0, steps))
            for m in table.methods]
    every = preset.curve_every(runs[0].train)
    curve = None
    if every is not None:
        def curve(m: protocol.MethodRun, like: Any) -> protocol.EvaluateFn:
            del like
            point = make_curve_fn(evaluators_of(m)(preset.curve_envs, curve_key()))

            def fn(step: int, params: Any) -> dict[str, np.ndarray]:
                wait(m)  # a program compiling in the background: not compiled twice
                return point(step, params)

            return fn

    label = budget_label(preset.name, steps=runs[0].train.steps, n_seeds=n_seeds,
                         n_envs=n_envs)
    notes = [f"Every seed of every method was rolled out from the same {n_envs} starts (eval "
             f"seed {eval_seed}), so the decisions pair them."]
    if "wavelet_bet" in table.methods:
        notes.append("A run directory that holds both kitchen tables trains Wavelet-BeT once "
                     "for both (same config and steps).")
    if every is not None:
        notes.append(f"Learning curves: every {every} steps, {preset.curve_envs} envs per "
                     f"seed from their own starts (key {CURVE_SEED}).")
    if demos is not None:
        bits = demos.get("entropy_bits")
        tail = "" if bits is None else f", task-order entropy {bits:.3f} bits"
        notes.append(f"Demonstrations: our {demos['episodes']} scripted demos{tail} (the "
                     f"paper's 566 human demos: {PAPER_DEMO_ENTROPY} bits).")

    def report(result: protocol.TableResult) -> None:
        write_report(result, preset=preset.name, label=label, demos=demos, top_k=preset.top_k)

    return protocol.TableSpec(
        experiment="kitchen", table_id=table_id(table, preset.name), title=table.title,
        preset=preset.name, budget_label=label, methods=tuple(runs), seeds=tuple(seeds),
        dataset=dataset, evaluations=(evaluation,),
        outcomes=lambda arrays: claims.kitchen_outcomes(arrays["task_order"]),
        curve=curve, evaluate_every=every,
        per_seed=lambda ev: {DISTINCT_COL: seed_metrics(ev[EVALUATION]["task_order"])[
            DISTINCT_COL]},
        shared_starts=True, metrics=(*CURVE_METRICS, DISTINCT_COL), notes=tuple(notes),
        report=report, budget=preset.budget, bootstrap_seed=int(eval_seed))


def demo_stats(dataset: wdata.EpisodeDataset, path: Path | None, top_k: int) -> dict[str, Any]:
    """{'path', 'episodes', 'steps', 'entropy_bits', 'top_orders'} of the demos."""
    orders = demo_orders(dataset)
    bits = None if orders is None else K.task_sequence_entropy(orders, base=2)
    return {"path": None if path is None else str(path), "episodes": dataset.n_episodes,
            "steps": int(dataset.obs.shape[0]), "entropy_bits": bits,
            "top_orders": None if orders is None else Counter(
                K.order_string(o) for o in orders).most_common(top_k)}


# ----------------------------------------------------------------------------- reports


def write_report(result: protocol.TableResult, *, preset: str, label: str,
                 demos: Mapping[str, Any] | None, top_k: int) -> None:
    """The kitchen tables of a finished table in its folder (the run directory, or the eval
    command's): Tables 1/2 and/or 5/6 (.md, .csv, .json), results.json and results.csv (every
    method reported in that folder so far: the second table of a run adds its methods), and
    the plots of all of them."""
    out = Path(result.out_dir if result.out_dir is not None else result.run_dir)
    evs = {m: ev[EVALUATION]["task_order"] for m, ev in result.evaluations.items()}
    results = {m: seed_metrics(o) for m, o in evs.items()}
    first = next(iter(evs.values()))
    n_seeds, n_envs = int(first.shape[0]), int(first.shape[1])
    demo_bits = None if demos is None else demos.get("entropy_bits")
    n_demos = 0 if demos is None else int(demos["episodes"])
    tables = make_tables(results, demo_bits=demo_bits, n_demos=n_demos, n_envs=n_envs,
                         n_seeds=n_seeds, preset=preset, budget=label)
    for stem, table in tables.items():
        table.save(out, stem)
        print(table.to_markdown())
    seeds = list(result.spec.seeds)
    path = out / "results.json"
    doc = rundir.load_json(path) if path.is_file() else {}
    if doc.get("preset") != preset or doc.get("seeds") != seeds or doc.get("n_envs") != n_envs:
        doc = {}  # another run's report: replaced
    per_seed = {**doc.get("per_seed", {}),
                **{m: {k: v.tolist() for k, v in results[m].items()} for m in evs}}
    orders = {**doc.get("top_orders", {}), **{m: order_counts(o) for m, o in evs.items()}}
    methods = [m for m in METHOD_NAMES if m in per_seed]
    rundir.save_json(path, {
        "env": "MJX kitchen re-creation (envs/kitchen.py), not the Franka kitchen",
        "preset": preset, "budget": label, "seeds": seeds, "n_envs": n_envs,
        "methods": methods, "tables": sorted({*doc.get("tables", []), result.spec.table_id}),
        "shared_starts": True, "entropy_base": "bits (log2), as BeT's compute_task_entropy",
        "per_seed": {m: per_seed[m] for m in methods},
        "top_orders": {m: orders[m] for m in methods},
        "demos": None if demos is None else dict(demos),
        "paper_reference": {"T": PAPER_T, "entropy_bits": PAPER_ENTROPY,
                            "demo_entropy_bits": PAPER_DEMO_ENTROPY},
        "run": rundir.run_info(),
    })
    rundir.save_csv(out / "results.csv", [
        {"method": m, "seed": s, **{k: float(v[i]) for k, v in per_seed[m].items()}}
        for m in methods for i, s in enumerate(seeds)])
    metrics = {METHOD_NAMES[m]: result.run_dir / m / "metrics.jsonl" for m in methods
               if (result.run_dir / m / "metrics.jsonl").exists()}
    plot_results(out, {m: {k: np.asarray(v) for k, v in per_seed[m].items()} for m in methods},
                 {m: [tuple(c) for c in orders[m]] for m in methods},
                 None if demos is None else demos.get("top_orders"), metrics, top_k)


def plot_results(run_dir: Path, results: Mapping[str, Mapping[str, np.ndarray]],
                 counts_by: Mapping[str, Sequence[tuple[str, int]]], orders_demo: Any,
                 curves: Mapping[str, Path], top_k: int) -> None:
    """Bar charts of T1..T5 (main and ablation), most frequent task orders, training losses.

    results: {method: `seed_metrics`}; counts_by: {method: (order string, count) pairs, all
    seeds pooled}; `orders_demo`: the demos' pairs, or None; `curves`: {name: metrics.jsonl}
    of the methods' training losses."""
    def series(ms):  # {method: (means, sample stds) over seeds of T1..T5}
        out = {}
        for m in ms:
            cols = [stats.mean_std(results[m][c]) for c in T_COLS]
            out[METHOD_NAMES[m]] = ([float(a) for a, _ in cols], [float(s) for _, s in cols])
        return out

    main = [m for m in MAIN_METHODS if m in results]
    abl = [m for m in ("wavelet_bet",) + ABLATION_METHODS if m in results
           and any(a in results for a in ABLATION_METHODS)]
    for name, ms in (("t_bars", main), ("t_bars_ablation", abl)):
        if ms:
            plots.plot_bars(list(T_COLS), series(ms), run_dir / f"{name}.png",
                            ylabel="P(at least N tasks)",
                            title="MJX kitchen: mean ± std over seeds",
                            reference={f"{PAPER_LABEL[m]} paper": [v[0] for v in PAPER_T[m]]
                                       for m in ms})
    title = "most frequent task orders (b t l s h m k), all seeds pooled"
    counts = {METHOD_NAMES[m]: counts_by[m] for m in MAIN_METHODS if m in counts_by}
    if orders_demo is not None:
        counts = {"Demonstrations (ours)": [tuple(o) for o in orders_demo], **counts}
    if counts:
        plots.plot_top_sequences(counts, run_dir / "task_orders.png", k=top_k, title=title)
    counts = {METHOD_NAMES[m]: counts_by[m] for m in ABLATION_METHODS if m in counts_by}
    if counts:
        plots.plot_top_sequences(counts, run_dir / "task_orders_ablation.png", k=top_k,
                                 title=title)
    if curves:
        plots.plot_training_curves(curves, run_dir / "training_curves.png")


# ----------------------------------------------------------------------------- run


def _preset(args: argparse.Namespace) -> KitchenPreset:
    """The `--preset` with `--n-demos` (`--steps` goes to `train_config`; the parser checks
    both)."""
    preset = PRESETS[args.preset]()
    if getattr(args, "n_demos", None) is not None:
        preset = dataclasses.replace(preset, n_demos=args.n_demos)
    return preset


def _methods(args: argparse.Namespace) -> list[str]:
    methods = list(args.methods) if args.methods else list(MAIN_METHODS)
    if getattr(args, "ablation", False):
        if "wavelet_bet" not in methods:
            methods.append("wavelet_bet")  # the "Causal" / "Ours" row of Tables 5 and 6
        methods += [m for m in ABLATION_METHODS if m not in methods]
    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; choose from {list(METHOD_NAMES)}")
    return list(dict.fromkeys(methods))


def _n_envs(args: argparse.Namespace, preset: KitchenPreset) -> int:
    """--n-envs (the parser checks it), else the preset's."""
    return preset.n_eval_envs if args.n_envs is None else args.n_envs


def run(args: argparse.Namespace) -> Path:
    """Collect/load demos, then each table of the asked methods (`tables_for`) through
    `protocol.run_table` in one run directory; returns it. A chunk stopped by --max-seconds
    returns early (continue with --resume --out DIR)."""
    t0 = time.time()
    preset = _preset(args)
    methods = _methods(args)
    seeds = list(range(cli.check_seeds(args.seeds)))
    n_envs = _n_envs(args, preset)
    bundle_dir = protocol.check_bundle_dir(args.bundle, preset.name)
    run_dir = protocol.open_run_dir("kitchen", preset.name, out=args.out, resume=args.resume,
                                    restart=args.restart)
    print(f"run directory: {run_dir}", flush=True)
    if preset.budget is not None:  # a table preset, run in chunks: compile each program once
        print(f"compilation cache: {protocol.enable_compilation_cache(rundir.RUNS / 'jaxcache')}",
              flush=True)
    data_path = Path(args.data) if args.data else default_data_path(preset.n_demos,
                                                                     args.data_seed)
    dataset = load_or_collect(data_path, preset.n_demos, seed=args.data_seed,
                              batch=preset.expert_batch)
    if dataset.obs.shape[1] != 14 or dataset.action.shape[1] != 3:
        raise SystemExit(f"the MJX kitchen needs obs (N, 14) and action (N, 3); got "
                         f"{dataset.obs.shape}, {dataset.action.shape}")
    demos = demo_stats(dataset, data_path, preset.top_k)
    if demos["entropy_bits"] is not None:
        print(f"demos: {dataset.n_episodes} episodes, {dataset.obs.shape[0]} steps, task-order "
              f"entropy {demos['entropy_bits']:.3f} bits", flush=True)
    env = K.KitchenEnv(K.KitchenConfig())
    for table in tables_for(methods):
        spec = build_spec(table, preset, seeds=seeds, dataset=dataset, n_envs=n_envs,
                          eval_seed=args.eval_seed, steps=args.steps, demos=demos, env=env)
        left = None if args.max_seconds is None else args.max_seconds - (time.time() - t0)
        result = protocol.run_table(spec, run_dir, max_seconds=left, bundle_dir=bundle_dir,
                                    command=table_command(args, table.methods))
        if not result.finished:
            break
    rundir.finish(run_dir, t0=t0)
    return run_dir


def table_command(args: argparse.Namespace, methods: Sequence[str]) -> str:
    """The command that makes a table (without the chunking flags), recorded in its bundle."""
    parts = ["python -m experiments.kitchen", f"--preset {args.preset}", f"--seeds {args.seeds}",
             f"--methods {','.join(methods)}"]
    for flag, value in (("--steps", args.steps), ("--n-envs", args.n_envs),
                        ("--n-demos", args.n_demos), ("--data", args.data)):
        if value is not None:
            parts.append(f"{flag} {value}")
    if args.data is None and args.data_seed:
        parts.append(f"--data-seed {args.data_seed}")
    if args.eval_seed:
        parts.append(f"--eval-seed {args.eval_seed}")
    return " ".join(parts)


# ----------------------------------------------------------------------------- eval


def eval_command(argv: Sequence[str]) -> Path:
    """`python -m experiments.kitchen eval --run DIR ...`: evaluate a run's checkpoints again
    (`protocol.evaluate_run`), one table at a time, without training."""
    p = protocol.eval_parser(
        "python -m experiments.kitchen", _eval_flags,
        "Evaluate the trained methods of a kitchen run (their last checkpoints, "
        "wpjax.train.load) with other evaluation settings, without training; the tables and "
        "bundles go to <run>/evals/<tag>/ (or --out), never over the run's own files.")
    args = p.parse_args(list(argv))

    def go() -> Path:
        doc = protocol.read_table_run(args.run, "kitchen")
        args.preset = doc["preset"]
        preset = PRESETS[args.preset]()
        n_envs = _n_envs(args, preset)
        trained = protocol.method_dirs(args.run)
        if args.methods:
            missing = [m for m in args.methods if m not in trained]
            if missing:
                raise cli.UsageError(f"--methods: {missing} not trained in {args.run} (it has "
                                     f"{trained})")
            trained = [m for m in trained if m in args.methods]
        if not trained:
            raise cli.UsageError(f"--run {args.run}: no trained method in it")
        demos = None
        results = args.run / "results.json"
        if results.is_file():
            demos = rundir.load_json(results).get("demos")
        out = None
        for table in tables_for(trained):
            spec = build_spec(table, preset, seeds=doc["seeds"], dataset=None, n_envs=n_envs,
                              eval_seed=args.eval_seed, steps=doc["steps"], demos=demos)
            out = protocol.evaluate_run(spec, args.run, out_dir=args.out,
                                        bundle_dir=args.bundle, methods=table.methods).out_dir
        return out

    return cli.user_errors_exit(p.prog, go)


def _eval_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n-envs", type=cli.positive_int, default=None, dest="n_envs",
                   help="rollouts per seed (default: the run's preset's)")
    p.add_argument("--eval-seed", type=cli.nonneg_int, default=0, dest="eval_seed",
                   help="seed of the evaluation's shared starts and policy sampling (also the "
                        f"decisions' bootstrap key); {CURVE_SEED} with the curves' --n-envs "
                        "repeats their points")
    p.add_argument("--methods", type=cli.csv_list(list(METHOD_NAMES)), default=None,
                   help="comma-separated methods to evaluate (default: all trained in --run)")


# ----------------------------------------------------------------------------- CLI


def parser() -> argparse.ArgumentParser:
    """CLI flags (shared ones from experiments.cli)."""
    p = cli.ArgumentParser(
        prog="python -m experiments.kitchen", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[cli.parent_parser(default_preset="quick", presets=list(PRESETS),
                                   methods=list(METHOD_NAMES),
                                   default_methods=MAIN_METHODS)],
        epilog="presets: quick = 2-core CPU in minutes (tiny trunks, 100 demos, 300 steps, 64 "
               "envs); gpu = the tables on one GPU, <= 25 min each on an H100 (the paper's "
               f"architectures and optimiser, {GPU_STEPS} steps for every method, 1,000 "
               "shared starts, learning curves, decisions in results/); cpu = the same "
               "protocol on a 2-core CPU, <= 90 min per table (reduced budget); paper = the "
               "paper's epochs on a GPU (566 demos, 1,000 envs, resumable); tiny = "
               "seconds-scale smoke test used by the tests. methods: "
               + ", ".join(f"{k} ({v})" for k, v in METHOD_NAMES.items())
               + f"; default {','.join(MAIN_METHODS)}, --ablation adds "
               + ",".join(ABLATION_METHODS) + ". eval: `python -m experiments.kitchen eval "
               "--run DIR [--n-envs N --eval-seed S --methods ...]` evaluates the checkpoints "
               "of a run again without training (eval --help). " + cli.EPILOG,
    )
    cli.add_demo_flags(
        p, demos="scripted", default_data=f"runs/kitchen/demos/expert-{EXPERT_TAG}-<n>-seed<k>.npz",
        n_demos_help="scripted demos to collect/use (default: the preset's; the first n "
                     "episodes of --data)",
        eval_seed_help="seed of the evaluation's shared starts and policy sampling (also "
                       "the decisions' bootstrap key)",
        steps_help="training steps of every method (default: the preset's; paper: epochs)",
    )
    p.add_argument("--ablation", action="store_true",
                   help="also run Tables 5/6: Wavelet-BeT with non-causal convs, fixed Haar and "
                        "fixed DB2 lifting (adds wavelet_bet as their reference row; with "
                        "--methods wavelet_bet, Tables 5/6 alone)")
    protocol.add_table_flags(p)
    return p


def main(argv: list[str] | None = None) -> None:
    """Entry point of `python -m experiments.kitchen`: a user error (bad flag or file, a run
    directory that cannot go on as asked) is one line and exit status 2. `python -m
    experiments.kitchen eval ...` is `eval_command`."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["eval"]:
        eval_command(argv[1:])
        return
    p = parser()
    args = p.parse_args(argv)

    def go() -> None:
        if args.command == "collect":
            preset = _preset(args)
            cli.collect_command(
                args.data, default_data_path(preset.n_demos, args.data_seed),
                lambda path: load_or_collect(
                    path, preset.n_demos, seed=args.data_seed, batch=preset.expert_batch))
            return
        run(args)

    cli.user_errors_exit(p.prog, go)


if __name__ == "__main__":
    main(sys.argv[1:])
