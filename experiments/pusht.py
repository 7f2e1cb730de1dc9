"""Push-T end to end: expert demos -> DP-Transformer and DP-Wavelet over vmapped seeds -> MJX eval.

    python -m experiments.pusht                      # quick preset: 2-core CPU, ~10 minutes
    python -m experiments.pusht --preset gpu --out runs/pusht-gpu --max-seconds 530 --resume
    python -m experiments.pusht --preset cpu --out runs/pusht-cpu     # the table on a CPU
    python -m experiments.pusht eval --run runs/pusht-gpu --sampler ddim-10
    python -m experiments.pusht collect --n-demos 200 --data demos.npz
    python -m experiments.pusht --zarr pusht_cchi_v7_replay.zarr   # train on DP's original demos

Re-creates the Push-T column of the paper's Table 3 on our own MJX Push-T (envs/pusht.py) with
our own scripted expert (envs/pusht_expert.py): it is not the original pymunk env and not the
original human demos, so the paper's numbers are printed only as references. Per seed we report
the mean max-coverage score (Diffusion Policy's Push-T metric: per episode the max over time of
clip(coverage / 0.95, 0, 1)) and the success rate (coverage > 0.95 at some step), on N random
starts and on the 50 starts of the original evaluation protocol (the states DP's PushTEnv draws
for its test seeds 100000..100049, set with the original's legacy reset); the gpu and cpu
presets also roll every trained policy out on the original env (gym-pusht) from those 50
starts. The run is a table of experiments.protocol (docs/evaluation.md, "Protocol"): every
method trains for the same steps with learning curves; each finished method leaves its
evaluation with a fingerprint of what determined it (`<method>/eval.npz` + `eval.json`, a few
hundred KB), reused by `--resume` only when it matches, so copying those files (without the
large checkpoints) is enough to continue a run elsewhere; the claim DP-Wavelet > DP-T is
decided (difference, 95% CI, verdict) in a result bundle (results/pusht-<preset>/ for gpu and
cpu). Tables, JSON/CSV, curves, a coverage histogram and rollout strips/GIFs land in the run
directory that is printed last.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import pusht as P
from envs import pusht_expert
from experiments import claims as C
from experiments import cli, original_pusht, plots, protocol, rundir
from experiments.tables import Cell, Table
from wpjax import data as wdata
from wpjax import viz
from wpjax.algos import diffusion
from wpjax.errors import UserError
from wpjax.nn import DPWaveletConfig, TDiffConfig
from wpjax.sampling import SamplingOptions
from wpjax.train import TrainConfig

METHOD_NAMES = {"dp_t": "DP-Transformer", "dp_wavelet": "DP-Wavelet"}
# The paper's Table 3 (Push-T column), mean ± std over 3 seeds, on the original env and data.
PAPER = {"dp_t": (0.942, 0.014), "dp_wavelet": (0.958, 0.016)}
PROTOCOL_SEED = 100_000  # DP's Push-T eval: test_start_seed 100000, 50 test episodes


@dataclasses.dataclass(frozen=True)
class PushTPreset:
    """Everything one Push-T run needs (frozen; see `quick` and `paper`)."""

    name: str
    n_demos: int
    policies: tuple[tuple[str, diffusion.DiffusionConfig], ...]
    train: TrainConfig
    n_eval_envs: int  # random starts per seed
    n_protocol: int = 50  # the original protocol's starts per seed
    # how the evaluation samples every method (its `gelu` only where the trunk has the field)
    eval_sampling: SamplingOptions = SamplingOptions(sampler="ddim", denoising_steps=10)
    precompile: bool = False  # compile the evaluation programs while training runs (GPU)
    expert_batch: int = 32
    n_record: int = 4
    # learning curves (experiments.protocol): every `curve_every` steps (and at the last) the
    # EMA params on `n_curve_envs` random starts per seed, sampled with `eval_sampling` but
    # the curve's sampler and steps; None: no curve
    curve_every: int | None = None
    n_curve_envs: int = 256
    curve_sampler: tuple[str, int] = ("ddim", 10)
    # also evaluate each trained policy on the original env (gym-pusht), the protocol's starts
    original_env: bool = False
    budget: protocol.Budget | None = None  # the table presets' time budget (gpu, cpu)

    def policy_config(self, method: str) -> diffusion.DiffusionConfig:
        """Training config of `method` ('dp_t' or 'dp_wavelet')."""
        return dict(self.policies)[method]


def quick() -> PushTPreset:
    """2-core CPU in about 10 minutes: small DP-T / DP-Wavelet (32 wide, 2 layers), horizon 8
    (2 obs, 4 actions), 24 demos, 1000 steps, 64 + 50 envs per seed, DDIM-10.

    (DP's horizon 16 makes the CPU train step of DP-Wavelet about 8x slower than DP-T's: its
    P/U stacks grow to 4 dilated convs each, see docs/networks.md.)
    """
    small = dict(horizon=8, n_obs_steps=2, n_layer=2, n_head=2, n_emb=32)
    horizons = dict(horizon=8, n_obs_steps=2, n_action_steps=4)
    dp_t = dataclasses.replace(diffusion.pusht(), trunk=TDiffConfig.quick(**small), **horizons)
    dp_w = dataclasses.replace(diffusion.pusht(), trunk=DPWaveletConfig.quick(**small),
                               **horizons)
    return PushTPreset(
        name="quick",
        n_demos=24,
        policies=(("dp_t", dp_t), ("dp_wavelet", dp_w)),
        train=dataclasses.replace(
            TrainConfig.quick(), steps=1000, batch_size=64, lr=1e-3, warmup=100, cosine=True,
            weight_decay=1e-3, ema=True, log_every=100, ckpt_every=1000, val_fraction=0.0,
        ),
        n_eval_envs=64,
        n_protocol=50,
        eval_sampling=SamplingOptions(sampler="ddim", denoising_steps=10),
        expert_batch=8,
        n_record=2,
    )


def paper(steps: int = 100_000) -> PushTPreset:
    """The paper's DP-T / DP-Wavelet and DP's Push-T optimiser; GPU; resumable in chunks."""
    return PushTPreset(
        name="paper",
        n_demos=200,
        policies=(("dp_t", diffusion.pusht()), ("dp_wavelet", diffusion.pusht_wavelet())),
        train=TrainConfig.dp_pusht(steps=steps),
        n_eval_envs=1000,
        n_protocol=50,
        eval_sampling=SamplingOptions(sampler="ddpm", denoising_steps=100),
        expert_batch=256,
        n_record=4,
    )


GPU_STEPS = 9_000
"""Training steps of every method of the gpu table: the one number to change when the
measured times change (docs/pusht.md, "The gpu table and its budget")."""

GPU_BUDGET = protocol.Budget(
    device="one H100", limit_seconds=25 * 60, setup_seconds=60.0, chunk_seconds=530.0,
    chunk_overhead_seconds=30.0,
    methods={
        "dp_t": protocol.MethodBudget(
            step_seconds=0.016, compile_seconds=45.0, curve_compile_seconds=10.0,
            curve_point_seconds=10.0, eval_seconds={"eval": 42.0, "original": 60.0}),
        "dp_wavelet": protocol.MethodBudget(
            step_seconds=0.04875, compile_seconds=210.0, curve_compile_seconds=25.0,
            curve_point_seconds=25.0, eval_seconds={"eval": 130.0, "original": 90.0}),
    },
)
"""The gpu table's estimates (seconds on one H100; how each was had: `gpu`'s docstring)."""


def gpu(steps: int = GPU_STEPS) -> PushTPreset:
    """The Push-T table on one H100 in <= 25 minutes, compile and evaluation included.

    The paper's DP-T and DP-Wavelet (`diffusion.pusht()`, `pusht_wavelet()`), Diffusion
    Policy's Push-T optimiser (`TrainConfig.dp_pusht`: AdamW 1e-4, betas (0.9, 0.95), wd 0.1
    on weights, batch 256, EMA) for `steps` steps each, its cosine schedule over those steps
    after min(1000, steps / 10) warmup steps; 200 expert demos, 3 vmapped seeds; evaluation
    with DDPM-100 on 1000 random + the protocol's 50 starts per seed (MJX) and on the 50
    protocol starts in the original env (gym-pusht; skipped when it is not installed);
    learning curves every steps / 4 steps on 256 random starts per seed with DDIM-10; the
    evaluation and curve programs compile in the background while the method trains.

    Budget (`GPU_BUDGET`), seconds on one H100; "measured" figures are from the sources
    named, the others are extrapolated from them as stated:

    - DP-T: 16 ms per step of 3 seeds (measured ~14 ms on an H200; BENCHMARKS.md, "Train
      step against the official code", has one-seed steps of 6.4 ms on an H100 and 9.0 ms
      on an H200, so no H100 slowdown is expected); compile 45 s (38 s measured, one seed,
      H200: "Wavelet trunks against their baselines"); the final DDPM-100 evaluation of 1050
      starts x 3 seeds took 112 s on an H200 and its DDIM-10 form 75 s, so about 70 s of it
      is compiling (hidden behind training here) and 42 s running; curve points 10 s
      (256 starts, DDIM-10, extrapolated); the original env 60 s (150 episodes, DDPM-100,
      16 processes: BENCHMARKS.md, "Evaluation against the original env", 7.4 episodes/s at
      batch 16, and a batch of 150 per policy call).
    - DP-Wavelet: 48.75 ms per step of 3 seeds (measured, H100, conv form); compile 210 s
      (207-211 s measured on an H100 host, "Wavelet trunks against their baselines"); the
      final evaluation 130 s (DP-T's 42 s with DP-Wavelet's policy cost per env step, 3x
      DP-T's: "Evaluation against the original env"); curve points 25 s; the original env
      90 s.
    - setup 60 s (imports, 200 demos collected on the GPU), 30 s per chunk (start-up,
      checkpoint restore), chunks of 530 s.

    Total at 9000 steps and 4 curve points per method: DP-T 45 + 144 + 40 + 102 = 331 s,
    DP-Wavelet 210 + 438.75 + 100 + 220 = 968.75 s, setup 60 s, 3 chunk start-ups 90 s:
    1449.75 s = 24.2 min of the 25; the curves take 140 s, 9.7%. Each run prints the
    budget's sum and, after its first logged chunks, the projection from the measured step
    time (a warning when it is over): `GPU_STEPS` is the one number to change.
    """
    base = TrainConfig.dp_pusht(steps=steps)
    every = max(1, steps // 4)
    train = dataclasses.replace(base, warmup=min(base.warmup, steps // 10), log_every=250,
                                ckpt_every=every)
    return PushTPreset(
        name="gpu",
        n_demos=200,
        policies=(("dp_t", diffusion.pusht()), ("dp_wavelet", diffusion.pusht_wavelet())),
        train=train,
        n_eval_envs=1000,
        n_protocol=50,
        eval_sampling=SamplingOptions(sampler="ddpm", denoising_steps=100),
        precompile=True,
        expert_batch=256,
        n_record=4,
        curve_every=every,
        n_curve_envs=256,
        curve_sampler=("ddim", 10),
        original_env=True,
        budget=GPU_BUDGET,
    )


CPU_STEPS = 8_000
"""Training steps of every method of the cpu table (docs/pusht.md, "The cpu table")."""

CPU_BUDGET = protocol.Budget(
    device="a 2-core CPU", limit_seconds=90 * 60, setup_seconds=250.0, chunk_seconds=90 * 60,
    chunk_overhead_seconds=0.0,
    methods={
        "dp_t": protocol.MethodBudget(
            step_seconds=0.00182, compile_seconds=8.0, curve_compile_seconds=54.0,
            curve_point_seconds=14.0, eval_seconds={"eval": 684.0, "original": 60.0}),
        "dp_wavelet": protocol.MethodBudget(
            step_seconds=0.0126, compile_seconds=30.0, curve_compile_seconds=54.0,
            curve_point_seconds=14.0, eval_seconds={"eval": 684.0, "original": 60.0}),
    },
)
"""The cpu table's estimates (seconds on the 2-core CPU; how each was had: `cpu`'s docstring)."""


def cpu(steps: int = CPU_STEPS) -> PushTPreset:
    """The Push-T table on a 2-core CPU in <= 90 minutes: the quick preset's trunks and
    optimiser (`quick()`, whatever its values), trained for `steps` steps each (warmup
    min(quick's, steps / 10), cosine over the steps), at least 100 expert demos, 3 seeds;
    evaluation with DDIM-10 (DDPM-100 would take 10x the policy's share of a rollout) on 500
    random + the protocol's 50 starts per seed, and the 50 protocol starts on the original
    env (gym-pusht, when installed); learning curves every steps / 4 steps on 12 random
    starts per seed. Labelled "cpu preset: ...; reduced budget" in every table.

    Budget (`CPU_BUDGET`), seconds on the 2-core CPU: training steps of the quick trunks, 3
    seeds, 1.82 ms (DP-T, compile 8 s) and 12.6 ms (DP-Wavelet, compile 30 s): measured,
    BENCHMARKS.md, "Wavelet trunks against their baselines"; on the CPU a rollout costs
    about 0.39 s per env and seed (MJX stepping dominates: extrapolated from the README's
    quick run, 611 s for both methods with 114 x 3 rollouts each and 24 demos collected), so
    the evaluation of 550 x 3 rollouts takes 644 s + 40 s compile, a curve point of 12 x 3
    takes 14 s (54 s with its compile), the original env 60 s (150 episodes in 2 processes);
    setup 250 s (collecting 100 demos). At 8000 steps and 4 curve points: DP-T 8 + 14.56 +
    96 + 744 = 862.56 s, DP-Wavelet 30 + 100.8 + 96 + 744 = 970.8 s, with the setup
    2083.36 s = 34.7 min, the curves 9.2% of it: the margin covers bigger quick trunks (the
    per-step share is small) and the 2-core machine's day-to-day speed (the README's run
    took 5 to 21 min).
    """
    q = quick()
    warmup = min(q.train.warmup, steps // 10)
    every = max(1, steps // 4)
    train = dataclasses.replace(q.train, steps=steps, warmup=warmup, log_every=min(500, every),
                                ckpt_every=every)
    return dataclasses.replace(
        q, name="cpu", n_demos=max(q.n_demos, 100), train=train, n_eval_envs=500,
        n_protocol=50, eval_sampling=SamplingOptions(sampler="ddim", denoising_steps=10),
        n_record=2, curve_every=every, n_curve_envs=12, curve_sampler=("ddim", 10),
        original_env=True,
        budget=CPU_BUDGET)


def tiny() -> PushTPreset:
    """Seconds-scale smoke test used by the test suite: 4 steps, 4 + 2 envs, DDIM-2, curve
    points at steps 2 and 4 on 3 envs."""
    small = dict(horizon=8, n_obs_steps=2, n_layer=1, n_head=1, n_emb=8)
    horizons = dict(horizon=8, n_obs_steps=2, n_action_steps=4)
    return PushTPreset(
        name="tiny",
        n_demos=2,
        policies=(
            ("dp_t", dataclasses.replace(diffusion.quick(), trunk=TDiffConfig.quick(**small),
                                         **horizons)),
            ("dp_wavelet", dataclasses.replace(
                diffusion.quick(), trunk=DPWaveletConfig.quick(**small), **horizons)),
        ),
        train=dataclasses.replace(TrainConfig.quick(), steps=4, batch_size=8, log_every=2,
                                  ckpt_every=2, ema=True),
        n_eval_envs=4,
        n_protocol=2,
        eval_sampling=SamplingOptions(sampler="ddim", denoising_steps=2),
        expert_batch=2,
        n_record=1,
        curve_every=2,
        n_curve_envs=3,
        curve_sampler=("ddim", 2),
    )


PRESETS = {"quick": quick, "paper": paper, "tiny": tiny, "gpu": gpu, "cpu": cpu}


# ----------------------------------------------------------------------------- data


def load_or_collect(
    path: Path, n_demos: int, *, seed: int, batch: int, progress: bool = True
) -> wdata.EpisodeDataset:
    """Demo dataset at `path`; collected with the scripted expert (and saved) when missing."""
    if path.exists():
        with cli.user_errors(f"--data {path}", "pass a demo .npz written by `python -m "
                             "experiments.pusht collect`, or a new --data path to collect"):
            ds = wdata.load_npz(path)
        if len(ds.episode_ends) < n_demos:
            raise SystemExit(
                f"{path} holds {len(ds.episode_ends)} demos, fewer than the {n_demos} asked for; "
                "delete it or pass --n-demos"
            )
        return ds
    print(f"collecting {n_demos} expert demos into {path} ...", flush=True)
    t0 = time.time()
    raw = pusht_expert.collect(n_demos, key=jax.random.PRNGKey(seed), batch=batch)
    ds = wdata.EpisodeDataset.create(raw["obs"], raw["action"], raw["episode_ends"],
                                     raw["state"], raw["meta"])
    path.parent.mkdir(parents=True, exist_ok=True)
    wdata.save_npz(path, ds)
    meta = json.loads(raw["meta"])
    print(f"  {meta['n_success']}/{meta['n_tried']} expert episodes succeeded; "
          f"{len(ds.episode_ends)} demos, {ds.obs.shape[0]} steps in {time.time() - t0:.0f} s")
    return ds


# ----------------------------------------------------------------------------- evaluation


def protocol_starts(n: int) -> jax.Array:
    """The original protocol's starts: (n, 5) states DP's PushTEnv draws for seeds 100000+i."""
    states = [P.original_seed_state(PROTOCOL_SEED + i) for i in range(n)]
    return jnp.asarray(np.stack(states) if states else np.zeros((0, 5), np.float32))


@functools.cache
def _batched_reset(env: P.PushT) -> Any:
    """`env`'s vmapped `reset_to_state`, compiled once per env: every method of a run starts
    from states of the same shape (eagerly, MJX dispatched op by op: 70 s for 6 starts)."""
    from wpjax.xla import env_jit

    return env_jit(jax.vmap(env.reset_to_state))


def eval_starts(n_envs: int, n_protocol: int, *, key: jax.Array) -> jax.Array:
    """(n_envs + n_protocol, 5) starts: `n_envs` random ones drawn from `key` (the original's
    distribution), then the original protocol's first `n_protocol`."""
    random_starts = jax.vmap(lambda k: P.sample_initial_state(key=k))(
        jax.random.split(key, n_envs))
    return jnp.concatenate([random_starts, protocol_starts(n_protocol)])


@dataclasses.dataclass(frozen=True, eq=False)
class RolloutProgram:
    """One rollout program of one policy, compiled once and reused: every seed's params
    (leading seed axis) from the same `starts` (n, 5); `__call__(params, key)` -> Records of
    (n_seeds, n)."""

    env: P.PushT
    fn: Callable[..., Any]
    starts: jax.Array

    def init_state(self) -> Any:
        return _batched_reset(self.env)(self.starts)

    def __call__(self, params: Any, key: jax.Array) -> Any:
        return jax.device_get(self.fn(params, key, self.init_state()))

    def precompile(self, params_like: Any, key: jax.Array) -> protocol.Precompiled:
        """Lower and compile the program (and the batched reset) in a background thread, for
        parameters shaped as `params_like` (ShapeDtypeStructs with the seed axis)."""
        def build() -> None:
            init = jax.eval_shape(self.init_state)
            protocol.lower_and_compile(_batched_reset(self.env), self.starts)
            protocol.lower_and_compile(self.fn, params_like, key, init)

        return protocol.Precompiled.start(build)


def rollout_program(env: P.PushT, policy: Any, starts: jax.Array, *, n_seeds: int,
                    n_record: int = 0) -> RolloutProgram:
    """`make_rollout` of `policy` over `n_seeds` seeds from `starts` (n, 5): Push-T's metrics
    (best reward = score, success ever, final max coverage) and the 5-d states of the first
    `n_record` envs."""
    from wpjax.evaluate import make_rollout

    fn = make_rollout(env, policy, n_envs=int(starts.shape[0]), n_seeds=n_seeds,
                      final_info_keys=("max_coverage",), success_key="success",
                      record_states=n_record, record_fn=lambda s: s.info["state"])
    return RolloutProgram(env=env, fn=fn, starts=starts)


def metrics_of(rec: Any, n_envs: int) -> dict[str, np.ndarray]:
    """Records of (n_seeds, n_envs + n_protocol) rollouts (random starts first) -> the arrays
    of one evaluation: per-rollout 'max_reward', 'rollout_success' (n_seeds, n), per-seed
    'score', 'success', 'protocol_score', 'protocol_success' (n_seeds,), 'max_coverage' of
    the random starts (n_seeds * n_envs,) and the recorded 'states'."""
    score, success = np.asarray(rec.max_reward, np.float64), np.asarray(rec.success, np.float64)
    out = {
        "max_reward": score,
        "rollout_success": success,
        "score": score[:, :n_envs].mean(axis=1),
        "success": success[:, :n_envs].mean(axis=1),
        "max_coverage": np.asarray(rec.final_info["max_coverage"])[:, :n_envs].reshape(-1),
    }
    if score.shape[1] > n_envs:
        out["protocol_score"] = score[:, n_envs:].mean(axis=1)
        out["protocol_success"] = success[:, n_envs:].mean(axis=1)
    if rec.states is not None:
        out["states"] = np.asarray(rec.states)
    return out


def evaluate_method(
    env: P.PushT, policy: Any, params: Any, preset: PushTPreset, *, n_envs: int, key: jax.Array
) -> dict[str, Any]:
    """Roll out seed-stacked `params` on `n_envs` random + the protocol starts -> `metrics_of`.

    Both sets run in one compiled program (the random starts first); every seed sees the same
    starts: the random ones from `split(key)[0]`, the policy's noise from `split(key)[1]`.
    """
    k_starts, k_policy = jax.random.split(key)
    n_seeds = int(jax.tree.leaves(params)[0].shape[0])
    prog = rollout_program(env, policy, eval_starts(n_envs, preset.n_protocol, key=k_starts),
                           n_seeds=n_seeds, n_record=preset.n_record)
    return metrics_of(prog(params, k_policy), n_envs)


# ----------------------------------------------------------------------------- run


def eval_config(cfg: diffusion.DiffusionConfig, preset: PushTPreset,
                sampler: tuple[str, int] | None = None) -> diffusion.DiffusionConfig:
    """`cfg` sampling as the evaluation does: `preset.eval_sampling`, its GELU form only where
    the trunk has a `gelu` field; `sampler` (name, denoising steps) in place of its sampler
    (the learning curves' cheaper one)."""
    opts = preset.eval_sampling
    if opts.gelu is not None and not hasattr(cfg.trunk, "gelu"):
        opts = opts.replace(gelu=None)
    if sampler is not None:
        opts = opts.replace(sampler=sampler[0], denoising_steps=sampler[1])
    return cfg.with_sampling(opts)


def _eval_policy(cfg: diffusion.DiffusionConfig, preset: PushTPreset):
    return diffusion.make_policy(eval_config(cfg, preset))


def _sampler_name(preset: PushTPreset, cfg: diffusion.DiffusionConfig | None = None) -> str:
    """The evaluation's `SamplingOptions.label()`, for `cfg`'s trunk when given: 'ddim-10',
    'ddim-10 bfloat16', 'ddim-10 tanh-gelu', ..."""
    if cfg is None:
        return preset.eval_sampling.label()
    return eval_config(cfg, preset).sampling.label()


def sampling_settings(cfg: diffusion.DiffusionConfig) -> dict[str, Any]:
    """How `cfg` samples, as JSON: every `SamplingOptions` field (the rest of the config is
    the training's, in the training fingerprint)."""
    return dataclasses.asdict(cfg.sampling)


def env_settings(env: P.PushT) -> dict[str, Any]:
    """The MJX env's settings that an evaluation depends on."""
    return {"max_steps": env.max_steps, "terminate_on_success": env.terminate_on_success,
            "legacy": env.legacy, "solver_iterations": int(env.mj_model.opt.iterations),
            "max_contacts": P.MAX_CONTACTS}


def budget_label(preset: PushTPreset, n_seeds: int, n_envs: int) -> str:
    """How a run's budget reads in its tables, e.g. 'gpu preset: 4000 steps, 3 seeds, 1000 +
    50 rollouts per seed (DDPM-100); reduced budget'."""
    sampler = preset.eval_sampling.label().upper()
    label = (f"{preset.name} preset: {preset.train.steps} steps, {n_seeds} seeds, {n_envs} + "
             f"{preset.n_protocol} rollouts per seed ({sampler})")
    if preset.original_env:
        label += f", the original env on the {preset.n_protocol} protocol starts"
    return label + ("" if preset.train.steps >= paper().train.steps else "; reduced budget")


def build_spec(
    preset: PushTPreset, *, methods: Sequence[str], seeds: Sequence[int],
    dataset: wdata.EpisodeDataset | None, n_envs: int, eval_seed: int,
    demos: str = "expert", original_processes: int | None = None,
) -> protocol.TableSpec:
    """The Push-T table of `preset` as `experiments.protocol` runs it.

    Evaluations: 'eval' (MJX: `n_envs` random starts from `eval_seed` + the protocol's
    `preset.n_protocol`, in one program, every method and seed from the same starts) and,
    with `preset.original_env`, 'original' (gym-pusht on the protocol's starts, skipped with
    a message when gym-pusht is missing). Learning curves every `preset.curve_every` steps
    on `preset.n_curve_envs` random starts (the same for every method) with the curve
    sampler. `demos`: 'expert' (our scripted demos) or 'dp' (Diffusion Policy's zarr).
    """
    env = P.PushT()
    n_seeds = len(seeds)
    key = jax.random.PRNGKey(eval_seed)
    k_starts, k_policy = jax.random.split(key)
    k_curve = jax.random.fold_in(key, 1)
    k_original = jax.random.fold_in(key, 2)
    starts = eval_starts(n_envs, preset.n_protocol, key=k_starts)
    programs: dict[str, RolloutProgram] = {}
    pending: dict[str, protocol.Precompiled] = {}

    def program(m: protocol.MethodRun) -> RolloutProgram:
        if m.key not in programs:
            pol = diffusion.make_policy(eval_config(m.policy.config, preset))
            programs[m.key] = rollout_program(env, pol, starts, n_seeds=n_seeds,
                                              n_record=preset.n_record)
        return programs[m.key]

    def prepare(m: protocol.MethodRun, like: Any) -> None:
        if preset.precompile:
            pending[m.key] = program(m).precompile(like, k_policy)

    def run_eval(m: protocol.MethodRun, params: Any) -> dict[str, np.ndarray]:
        if m.key in pending:
            pending.pop(m.key).wait()
        return metrics_of(program(m)(params, k_policy), n_envs)

    def eval_settings(m: protocol.MethodRun) -> dict[str, Any]:
        return {"env": env_settings(env), "eval_seed": eval_seed, "n_envs": n_envs,
                "n_protocol": preset.n_protocol, "protocol_seed": PROTOCOL_SEED,
                "n_record": preset.n_record,
                "sampling": sampling_settings(eval_config(m.policy.config, preset))}

    evaluations = [protocol.Evaluation(
        name="eval", settings=eval_settings, run=run_eval, prepare=prepare,
        what=(f"evaluating on {n_envs} + {preset.n_protocol} MJX envs x {n_seeds} seeds "
              f"({_sampler_name(preset)})"))]
    if preset.original_env:
        o_starts = original_pusht.protocol_starts(range(PROTOCOL_SEED,
                                                        PROTOCOL_SEED + preset.n_protocol))

        def run_original(m: protocol.MethodRun, params: Any) -> dict[str, np.ndarray]:
            pol = diffusion.make_policy(eval_config(m.policy.config, preset))
            return original_pusht.evaluate(pol, params, o_starts, key=k_original,
                                           processes=original_processes)

        def original_settings(m: protocol.MethodRun) -> dict[str, Any]:
            return {"env": "gym-pusht " + original_pusht.ENV_ID, "versions":
                    original_pusht.versions(), "max_steps": original_pusht.MAX_STEPS,
                    "n_protocol": preset.n_protocol, "protocol_seed": PROTOCOL_SEED,
                    "eval_seed": eval_seed,
                    "sampling": sampling_settings(eval_config(m.policy.config, preset))}

        evaluations.append(protocol.Evaluation(
            name="original", settings=original_settings, run=run_original,
            unavailable=original_pusht.unavailable,
            what=(f"evaluating on the original env (gym-pusht), {preset.n_protocol} protocol "
                  f"starts x {n_seeds} seeds ({_sampler_name(preset)})")))

    curve = None
    if preset.curve_every is not None:
        c_starts = jax.vmap(lambda k: P.sample_initial_state(key=k))(
            jax.random.split(jax.random.fold_in(k_curve, 0), preset.n_curve_envs))
        k_curve_policy = jax.random.fold_in(k_curve, 1)

        def curve(m: protocol.MethodRun, like: Any) -> protocol.EvaluateFn:
            pol = diffusion.make_policy(eval_config(m.policy.config, preset, preset.curve_sampler))
            prog = rollout_program(env, pol, c_starts, n_seeds=n_seeds)
            ready = prog.precompile(like, k_curve_policy) if preset.precompile else None

            def point(step: int, params: Any) -> dict[str, np.ndarray]:
                nonlocal ready
                if ready is not None:
                    ready.wait()
                    ready = None
                rec = prog(params, k_curve_policy)
                return {"score": np.asarray(rec.max_reward, np.float64).mean(axis=1),
                        "success": np.asarray(rec.success, np.float64).mean(axis=1)}

            return point

    runs = tuple(protocol.MethodRun(
        key=m, name=METHOD_NAMES[m], policy=diffusion.make_policy(preset.policy_config(m)),
        train=preset.train) for m in methods)
    n_random = n_envs

    def outcomes(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return C.pusht_outcomes(arrays["max_reward"], arrays["rollout_success"],
                                n_random=n_random)

    def per_seed(ev: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
        if "original" not in ev:
            return {}
        return {"original_score": ev["original"]["score"],
                "original_success": ev["original"]["success_rate"]}

    tag = "" if demos == "expert" else "-dp-demos"
    what = ("our MJX Push-T, scripted-expert demos" if demos == "expert"
            else "our MJX Push-T, Diffusion Policy's demos")
    curve_note = ("" if curve is None else
                  f" Learning curves: {preset.n_curve_envs} random starts per seed, "
                  f"{preset.curve_sampler[0].upper()}-{preset.curve_sampler[1]}, every "
                  f"{preset.curve_every} steps.")
    notes = (f"{what}; score = mean over rollouts of the episode's best clip(coverage / 0.95, "
             f"0, 1), success = coverage > 0.95 at some step; original_* = the original env "
             f"(gym-pusht, pymunk) on the protocol's {preset.n_protocol} starts, the same "
             f"trained policies and sampler.{curve_note}",)
    return protocol.TableSpec(
        experiment="pusht", table_id=f"pusht-{preset.name}{tag}",
        title=f"Push-T ({what}), preset {preset.name}", preset=preset.name,
        budget_label=budget_label(preset, n_seeds, n_envs), methods=runs,
        seeds=tuple(seeds), dataset=dataset, evaluations=tuple(evaluations),
        outcomes=outcomes, curve=curve, evaluate_every=preset.curve_every, per_seed=per_seed,
        shared_starts=True,
        metrics=("score", "success", "protocol_score", "protocol_success", "original_score",
                 "original_success") if preset.original_env else None,
        notes=notes, gif=_bundle_gif, report=_report, budget=preset.budget)


def _bundle_gif(out: Path) -> Path | None:
    """The run's GIF for the bundle: DP-Wavelet's first recorded rollout, else DP-T's."""
    for m in ("dp_wavelet", "dp_t"):
        if (out / f"rollout_{m}.gif").is_file():
            return out / f"rollout_{m}.gif"
    return None


def _report(result: protocol.TableResult) -> None:
    """The run directory's own tables and plots (results.md/csv/json, results_per_seed.json,
    loss curves, coverage histogram, rollout strips and GIFs)."""
    spec, out = result.spec, result.out_dir
    methods = [m for m in spec.methods if m.key in result.evaluations]
    ev = {m.key: result.evaluations[m.key]["eval"] for m in methods}
    first = next(iter(ev.values()))
    n_envs = int(np.asarray(first["max_coverage"]).size // len(spec.seeds))
    n_protocol = int(np.asarray(first["max_reward"]).shape[1]) - n_envs
    cols = [f"score ({n_envs} starts)", f"success ({n_envs} starts)"]
    if n_protocol:
        cols += [f"score ({n_protocol} protocol starts)",
                 f"success ({n_protocol} protocol starts)"]
    orig = {m.key: result.evaluations[m.key]["original"] for m in methods
            if "original" in result.evaluations[m.key]}
    if orig:
        n_o = int(next(iter(orig.values()))["max_reward"].shape[1])
        cols += [f"score (original env, {n_o} protocol starts)",
                 f"success (original env, {n_o} protocol starts)"]
    cols.append("paper Table 3")
    note = ("Our MJX Push-T and " + ("scripted-expert demos" if "dp-demos" not in spec.table_id
                                     else "Diffusion Policy's demos")
            + ", not the original env and human demos unless a column says so; score = mean "
            "over episodes of max_t clip(coverage/0.95, 0, 1); success = coverage > 0.95 at "
            "some step; mean ± sample std over seeds. Budget: " + spec.budget_label
            + ". The paper column is the paper's reported number, a reference only.")
    if result.skipped:
        note += " Not evaluated: " + "; ".join(f"{k} ({v})" for k, v in result.skipped.items())
    table = Table(title=f"Push-T (MJX re-creation), {len(spec.seeds)} seeds, preset "
                        f"{spec.preset}", columns=cols, note=note)
    for m in methods:
        r = ev[m.key]
        row = {cols[0]: r["score"], cols[1]: r["success"]}
        if n_protocol:
            row[cols[2]], row[cols[3]] = r["protocol_score"], r["protocol_success"]
        if m.key in orig:
            row[f"score (original env, {n_o} protocol starts)"] = orig[m.key]["score"]
            row[f"success (original env, {n_o} protocol starts)"] = orig[m.key]["success_rate"]
        table.add(m.name, row)
    for m in methods:
        mean, std = PAPER[m.key]
        table.add_reference(m.name, {"paper Table 3": Cell(mean=mean, std=std, n=3)})
    table.save(out, "results")
    print(table.to_markdown(), flush=True)
    plots.plot_training_curves({m.name: result.run_dir / m.key / "metrics.jsonl"
                                for m in methods}, out / "training_curves.png")
    plots.plot_histogram({m.name: ev[m.key]["max_coverage"] for m in methods},
                         out / "coverage_histogram.png", xlabel="max coverage per episode")
    for m in methods:
        if "states" not in ev[m.key]:
            continue
        first_seed = np.asarray(ev[m.key]["states"])[0]  # (n_record, T+1, 5)
        episodes = list(range(min(first_seed.shape[0], 4)))
        viz.write_strip(first_seed, P.draw, out / f"rollouts_{m.key}.png", episodes=episodes,
                        n_frames=8)
        viz.write_gif(first_seed, P.draw, out / f"rollout_{m.key}.gif", stride=3)
    keys = ("score", "success", "protocol_score", "protocol_success")
    per_seed = {m.key: {k: np.asarray(ev[m.key][k]).tolist() for k in keys if k in ev[m.key]}
                for m in methods}
    for k, o in orig.items():
        per_seed[k]["original_score"] = o["score"].tolist()
        per_seed[k]["original_success"] = o["success_rate"].tolist()
    ds = spec.dataset
    rundir.save_json(out / "results_per_seed.json", {
        "preset": spec.preset, "seeds": list(spec.seeds), "n_envs": n_envs,
        "budget": spec.budget_label, "per_seed": per_seed,
        "dataset": None if ds is None else {"episodes": len(ds.episode_ends),
                                            "steps": int(ds.obs.shape[0])},
        "run": rundir.run_info(),
    })


def preset_from_args(args: argparse.Namespace) -> PushTPreset:
    """The preset named by --preset with --steps, --n-demos and the evaluation flags applied."""
    preset: PushTPreset = PRESETS[args.preset]()
    if getattr(args, "steps", None) is not None:
        preset = with_steps(preset, args.steps)
    if getattr(args, "n_demos", None) is not None:
        preset = dataclasses.replace(preset, n_demos=args.n_demos)
    preset = dataclasses.replace(preset,
                                 eval_sampling=cli.sampling_options(args, preset.eval_sampling))
    if getattr(args, "original_env", None) is not None:
        preset = dataclasses.replace(preset, original_env=args.original_env)
    return preset


def with_steps(preset: PushTPreset, steps: int) -> PushTPreset:
    """`preset` trained for `steps` steps, its LR schedule (warmup, cosine) over them."""
    return dataclasses.replace(preset, train=dataclasses.replace(preset.train, steps=steps))


def _n_envs(args: argparse.Namespace, preset: PushTPreset) -> int:
    n = preset.n_eval_envs if args.n_envs is None else args.n_envs
    if n < 1:
        raise SystemExit(f"--n-envs must be >= 1, got {n}")
    return n


def run(args: argparse.Namespace) -> Path:
    """Train, evaluate and report as the table protocol does; returns the run directory."""
    preset = preset_from_args(args)
    methods = args.methods or [m for m, _ in preset.policies]
    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; choose from {list(METHOD_NAMES)}")
    seeds = list(range(cli.check_seeds(args.seeds)))
    n_envs = _n_envs(args, preset)
    bundle_dir = protocol.check_bundle_dir(args.bundle, preset.name)
    if args.zarr is not None:
        with cli.user_errors(f"--zarr {args.zarr}", "pass Diffusion Policy's "
                             "pusht_cchi_v7_replay.zarr folder"):
            dataset = wdata.load_zarr(args.zarr)
    else:
        data_path = args.data or (rundir.RUNS / "pusht" / "demos" /
                                  f"expert-{preset.n_demos}-seed{args.data_seed}.npz")
        dataset = load_or_collect(Path(data_path), preset.n_demos, seed=args.data_seed,
                                  batch=preset.expert_batch)
    if dataset.obs.shape[1] != 20 or dataset.action.shape[1] != 2:
        raise SystemExit(f"Push-T needs obs (N, 20) and action (N, 2); got {dataset.obs.shape}, "
                         f"{dataset.action.shape}")
    run_dir = protocol.open_run_dir("pusht", preset.name, out=args.out, resume=args.resume,
                                    restart=args.restart)
    print(f"run directory: {run_dir}", flush=True)
    if preset.budget is not None:  # a table preset, run in chunks: compile each program once
        cache = protocol.enable_compilation_cache(rundir.RUNS / "jaxcache")
        print(f"compilation cache: {cache}", flush=True)
    t0 = time.time()
    spec = build_spec(preset, methods=methods, seeds=seeds, dataset=dataset, n_envs=n_envs,
                      eval_seed=args.eval_seed, demos="dp" if args.zarr is not None else "expert")
    protocol.run_table(spec, run_dir, max_seconds=args.max_seconds, bundle_dir=bundle_dir)
    rundir.finish(run_dir, t0=t0)
    return run_dir


def original_env_flag(p: argparse.ArgumentParser) -> None:
    """--original-env / --no-original-env (dest `original_env`; None: the preset's)."""
    p.add_argument("--original-env", action=argparse.BooleanOptionalAction, default=None,
                   dest="original_env",
                   help="also evaluate every trained policy on the original env (gym-pusht, "
                        "the protocol's starts, CPU worker processes; default: on for the gpu "
                        "and cpu presets); skipped with a message when gym-pusht is not "
                        "installed")


def eval_command(argv: Sequence[str]) -> Path:
    """`python -m experiments.pusht eval --run DIR ...`: evaluate a run's checkpoints again."""
    p = protocol.eval_parser(
        "python -m experiments.pusht", _eval_command_flags,
        "Evaluate the trained methods of a Push-T table run (their last checkpoints, "
        "wpjax.train.load) with other evaluation settings, without training; the tables go "
        "to <run>/evals/<tag>/ (or --out), never over the run's own files.")
    args = p.parse_args(list(argv))

    def go() -> Path:
        path = args.run / protocol.RUN_FILE
        if not path.is_file():
            raise cli.UsageError(f"--run {args.run}: not a table run directory (no "
                                 f"{protocol.RUN_FILE}); pass the --out of a table run")
        doc = rundir.load_json(path)
        args.preset = doc["preset"]
        preset = preset_from_args(args)
        keys = protocol.method_dirs(args.run)
        spec = build_spec(preset, methods=keys or list(METHOD_NAMES), seeds=doc["seeds"],
                          dataset=None, n_envs=_n_envs(args, preset), eval_seed=args.eval_seed,
                          demos="dp" if doc["table_id"].endswith("-dp-demos") else "expert")
        spec = dataclasses.replace(spec, table_id=doc["table_id"])
        try:
            res = protocol.evaluate_run(spec, args.run, out_dir=args.out,
                                        bundle_dir=args.bundle)
        except UserError as e:
            raise cli.UsageError(str(e)) from None
        return res.out_dir

    return cli.user_errors_exit(p.prog, go)


def _eval_command_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n-envs", type=cli.positive_int, default=None, dest="n_envs",
                   help="random starts per seed (default: the run's preset's)")
    p.add_argument("--eval-seed", type=cli.nonneg_int, default=0, dest="eval_seed",
                   help="seed of the evaluation's random starts and sampling noise")
    cli.add_sampling_flags(p, sampler_default="the run's preset's")
    original_env_flag(p)


def parser() -> argparse.ArgumentParser:
    """CLI flags (shared ones from experiments.cli)."""
    p = cli.ArgumentParser(
        prog="python -m experiments.pusht", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[cli.parent_parser(default_preset="quick", presets=list(PRESETS),
                                   methods=list(METHOD_NAMES))],
        epilog="presets: quick = 2-core CPU in about 10 minutes (DDIM-10 evaluation); paper = "
               "the paper's DP-T / DP-Wavelet on a GPU (DDPM-100, DP's); gpu = the table on "
               "one H100 in <= 25 minutes (DDPM-100, the original env too); cpu = the table "
               "on a 2-core CPU in <= 90 minutes (DDIM-10); tiny = the test suite's smoke run. "
               "The sampling flags set how the evaluation samples; with --resume only the "
               "evaluation reruns when they change. `python -m experiments.pusht eval --help`: "
               "evaluate a run's checkpoints again. " + cli.EPILOG,
    )
    cli.add_demo_flags(
        p, demos="expert", default_data="runs/pusht/demos/expert-<n>-seed<k>.npz",
        n_demos_help="expert demos to collect/use (default: the preset's)",
        eval_seed_help="seed of the evaluation starts",
        steps_help="training steps (default: the preset's)",
    )
    p.add_argument("--zarr", type=Path, default=None,
                   help="train on Diffusion Policy's pusht_cchi_v7_replay.zarr instead")
    cli.add_sampling_flags(p, sampler_default="the preset's; quick and cpu ddim-10, paper and "
                                              "gpu ddpm-100, DP's")
    cli.retired_flags(p, {"--eval-sampler": "now --sampler", "--eval-dtype": "now --dtype",
                          "--eval-gelu": "now --gelu"})
    # the table protocol's flags
    original_env_flag(p)
    protocol.add_table_flags(p)
    return p


def check_args(args: argparse.Namespace) -> PushTPreset:
    """The preset the flags ask for, and every evaluated method's config built from it, so
    that a bad combination is a `cli.UsageError` before any training."""
    preset = preset_from_args(args)
    for method in args.methods or [m for m, _ in preset.policies]:
        with cli.user_errors(cli.given_sampling_flags(args)):
            eval_config(preset.policy_config(method), preset)
    if args.zarr is not None and args.data is not None:
        raise cli.UsageError("--zarr and --data both name the demos; pass one of them")
    return preset


def main(argv: list[str] | None = None) -> None:
    """Entry point of `python -m experiments.pusht`: a user error (bad flag or file) is one
    line and exit status 2. `python -m experiments.pusht eval ...` is `eval_command`."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["eval"]:
        eval_command(argv[1:])
        return
    p = parser()
    args = p.parse_args(argv)

    def go() -> None:
        preset = check_args(args)
        if args.command == "collect":
            n = args.n_demos or preset.n_demos
            cli.collect_command(args.data, f"pusht_expert_{n}.npz", lambda path: load_or_collect(
                path, n, seed=args.data_seed, batch=preset.expert_batch))
            return
        try:
            run(args)
        except UserError as e:  # a protocol or run-directory refusal: one line, the fix in it
            raise cli.UsageError(str(e)) from None

    cli.user_errors_exit(p.prog, go)


if __name__ == "__main__":
    main(sys.argv[1:])
