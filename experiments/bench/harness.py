"""What the benchmark and profiling tools share: one timer, the cases they time, reporting.

- Timing: `timed` (one call, its work waited for) and `time_calls` (a first call, which
  compiles, then the median and min of repeated calls). Every tool's figures come from them.
- Train-step cases: `train_cases` / `selected_train_cases` (the BeT kitchen and DP Push-T
  trunks at the `--preset`'s size, paper or quick), `synthetic_dataset`, `with_conv_impl`,
  `time_train_case`, and the engine's own jitted program lowered or compiled for a given
  state (`lower_train_chunks`, `compile_train_chunks`).
- Evaluation: the diffusion policy in the loop (`DP_TRUNKS`, `dp_config`, `dp_policy`,
  `dp_policy_of_flags`, `dp_label`), the
  sampling options a table records (`sampling_record`, `sampling_text`) and
  `rollout_throughput` (MJX env steps/s with and without it).
- Reporting: `device_label`, `report_benchmark`, `benchmark_main`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from experiments.rundir import run_info, save_json
from wpjax import data as wdata
from wpjax.algos import bet, diffusion
from wpjax.algos.base import Policy
from wpjax.evaluate import make_rollout
from wpjax.sampling import SamplingOptions
from wpjax.train import TrainConfig, Trainer, TrainState, make_train
from wpjax.trees import param_count
from wpjax.xla import env_jit

T = TypeVar("T")

# ----------------------------------------------------------------------------- timing


def timed(fn: Callable[[], T], *, wait: Callable[[T], Any] = jax.block_until_ready
          ) -> tuple[T, float]:
    """(fn()'s result, seconds from the call until `wait(result)` returned): the one clock of
    the benchmarks. `wait` defaults to `jax.block_until_ready`, so a JAX result counts its
    device work; a torch caller passes its device synchronisation."""
    t0 = time.perf_counter()
    out = fn()
    wait(out)
    return out, time.perf_counter() - t0


def time_calls(fn: Callable[[], Any], repeats: int,
               check: Callable[[Any], None] | None = None) -> dict[str, float]:
    """Seconds of `fn()` (its JAX result waited for): the first call (compile + run; its output
    goes to `check`, if given) and the median and min of `repeats` calls after it."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    out, first = timed(fn)
    if check is not None:
        check(out)
    ts = [timed(fn)[1] for _ in range(repeats)]
    return {"first_s": first, "median_s": statistics.median(ts), "min_s": min(ts)}


# ----------------------------------------------------------------------------- train cases


def synthetic_dataset(obs_dim: int, action_dim: int, *, episodes: int = 20, length: int = 120,
                      seed: int = 0) -> wdata.EpisodeDataset:
    """Random episodes of the given dims: obs (E*L, obs_dim), action (E*L, action_dim).
    Throughput does not depend on the values, only on the shapes."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    return wdata.EpisodeDataset.create(
        rng.normal(size=(n, obs_dim)).astype(np.float32),
        rng.uniform(-1, 1, size=(n, action_dim)).astype(np.float32),
        np.arange(1, episodes + 1, dtype=np.int64) * length,
    )


PRESETS = ("paper", "quick")  # the benchmark tools' --preset (experiments.cli)


def _check_preset(preset: str) -> bool:
    """True for "quick" (tiny sizes), False for "paper"; else a ValueError."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    return preset == "quick"


def train_cases(preset: str) -> list[tuple[str, str, Any, TrainConfig, int, int]]:
    """(group, name, policy config, train config, obs_dim, action_dim) of each train-step case:
    MinGPT and WaveletNet (BeT kitchen), DP-T and DP-Wavelet (DP Push-T) at the paper's sizes
    (`preset="paper"`) or tiny ones ("quick")."""
    if _check_preset(preset):
        bet_cfgs = [("MinGPT", bet.quick()), ("WaveletNet", bet.quick_wavelet())]
        dp_cfgs = [("DP-T", diffusion.quick()), ("DP-Wavelet", diffusion.quick_wavelet())]
        bet_train = dataclasses.replace(TrainConfig.quick(), batch_size=8)
        dp_train = dataclasses.replace(TrainConfig.quick(), batch_size=8, ema=True)
    else:
        bet_cfgs = [("MinGPT", bet.kitchen()), ("WaveletNet", bet.kitchen_wavelet())]
        dp_cfgs = [("DP-T", diffusion.pusht()), ("DP-Wavelet", diffusion.pusht_wavelet())]
        bet_train = TrainConfig.bet_kitchen()
        dp_train = TrainConfig.dp_pusht()
    out = [("BeT kitchen", n, c, bet_train, 30, 9) for n, c in bet_cfgs]  # names: cli.TRAIN_TRUNKS
    out += [("DP Push-T", n, c, dp_train, 20, 2) for n, c in dp_cfgs]
    return out


def selected_train_cases(preset: str, trunks: Sequence[str] | None = None) -> Iterator[tuple]:
    """`train_cases(preset)` restricted to the trunk names in `trunks` (all when None), each
    with the policy factory of its group: (group, name, policy config, train config, obs_dim,
    action_dim, make_policy)."""
    for group, name, pcfg, tcfg, od, ad in train_cases(preset):
        if trunks and name not in trunks:
            continue
        make = bet.make_policy if group.startswith("BeT") else diffusion.make_policy
        yield group, name, pcfg, tcfg, od, ad, make


def with_conv_impl(policy_cfg: Any, impl: str) -> Any:
    """`policy_cfg` with its trunk's conv implementation set (trunks without convs unchanged)."""
    if not hasattr(policy_cfg.trunk, "conv_impl"):
        return policy_cfg
    return dataclasses.replace(policy_cfg,
                               trunk=dataclasses.replace(policy_cfg.trunk, conv_impl=impl))


def lower_train_chunks(trainer: Trainer, states: TrainState, n_steps: int
                       ) -> jax.stages.Lowered:
    """`trainer.train_chunks(states, n_steps)`'s own jitted program, lowered for `states` (e.g.
    `.compile().as_text()` is the optimised HLO that trains; with a persistent compilation
    cache, compiling it is a cache hit for a later run)."""
    program, arrays = trainer.jitted_train_chunks()
    return program.lower(states, arrays, n_steps)


def compile_train_chunks(
    trainer: Trainer, states: TrainState, n_steps: int
) -> tuple[Callable[[TrainState], tuple[TrainState, dict]], jax.stages.Compiled]:
    """`trainer.train_chunks` for `n_steps`, compiled once: (run(states) -> (states, metrics),
    the executable). Profilers read the executable's HLO (`.as_text()`) and time `run`, the
    same program, without compiling twice."""
    compiled = lower_train_chunks(trainer, states, n_steps).compile()
    _, arrays = trainer.jitted_train_chunks()
    return (lambda st: compiled(st, arrays)), compiled


def time_train_case(policy_cfg: Any, train_cfg: TrainConfig, obs_dim: int, action_dim: int, *,
                    make_policy: Callable[[Any], Policy], chunk: int, repeats: int,
                    seeds: int = 1, compile_only: bool = False) -> dict:
    """Compile once, then time `repeats` chunks of `chunk` steps (`seeds` vmapped seeds) on a
    `synthetic_dataset`: {params, batch, seeds, compile_s, ms_per_step, samples_per_s,
    final_loss}, from the median chunk.

    `compile_only`: compile the program without running it (fills a persistent compilation
    cache; no device memory for activations) and report only `compile_s`."""
    ds = synthetic_dataset(obs_dim, action_dim)
    policy = make_policy(policy_cfg)
    trainer = make_train(policy, train_cfg, ds)
    states = trainer.init_states(jax.random.split(jax.random.PRNGKey(0), seeds))
    row = {"params": param_count(jax.tree.map(lambda x: x[0], states.params["net"])),
           "batch": train_cfg.batch_size, "seeds": seeds}
    if compile_only:
        _, compile_s = timed(lambda: lower_train_chunks(trainer, states, chunk).compile(),
                             wait=lambda compiled: compiled)
        nan = float("nan")
        return {**row, "compile_s": compile_s, "ms_per_step": nan, "samples_per_s": nan,
                "final_loss": nan}
    last: dict[str, Any] = {}

    def run_chunk() -> dict:
        nonlocal states
        states, last["metrics"] = trainer.train_chunks(states, chunk)
        return last["metrics"]

    t = time_calls(run_chunk, repeats)
    step_s = t["median_s"] / chunk
    return {
        **row,
        "compile_s": t["first_s"],
        "ms_per_step": 1e3 * step_s,
        "samples_per_s": seeds * train_cfg.batch_size / step_s,
        "final_loss": float(np.asarray(last["metrics"]["loss"]).mean()),
    }


# ----------------------------------------------------------------------------- evaluation

# --trunk name -> (label, quick preset, paper preset) of the diffusion policy in the loop
DP_TRUNKS = {
    "dp-t": ("DP-T", diffusion.quick, diffusion.pusht),
    "dp-wavelet": ("DP-Wavelet", diffusion.quick_wavelet, diffusion.pusht_wavelet),
}


def dp_config(preset: str, options: SamplingOptions,
              trunk: str = "dp-t") -> diffusion.DiffusionConfig:
    """The config of `dp_policy`: DP-T or DP-Wavelet at the paper's Push-T size for
    `preset="paper"` (the quick one for "quick"), sampling with `options`; a ValueError when
    the trunk cannot sample so (e.g. `condition_cache=True` with DP-Wavelet)."""
    if trunk not in DP_TRUNKS:
        raise ValueError(f"trunk must be one of {sorted(DP_TRUNKS)}, got {trunk!r}")
    _, quick_cfg, paper_cfg = DP_TRUNKS[trunk]
    base = quick_cfg() if _check_preset(preset) else paper_cfg()
    return base.with_sampling(options)


def dp_policy(preset: str, options: SamplingOptions, params: dict | None = None,
              trunk: str = "dp-t") -> tuple[Policy, dict]:
    """A diffusion policy (`dp_config(preset, options, trunk)`) and its params.

    Freshly initialised on a few synthetic episodes (for its normaliser) unless `params` is
    given: throughput does not depend on the weights, and the samplers share one network, so
    pass the first call's params to the next.
    """
    policy = diffusion.make_policy(dp_config(preset, options, trunk))
    if params is None:
        ds = synthetic_dataset(20, 2, episodes=4, length=40)
        params = policy.init(jax.random.PRNGKey(0), ds)
    return policy, params


def dp_policy_of_flags(args: argparse.Namespace, params: dict | None = None,
                       **fields: Any) -> tuple[Policy, dict, SamplingOptions]:
    """`dp_policy` of a tool's flags (`--preset`, `--trunk`, the sampling flags) and `fields`
    (e.g. the sampler being timed) -> (policy, params, its SamplingOptions). A combination
    that the options or the trunk reject is a `UsageError` naming the flags."""
    options = cli.sampling_options(args, **fields)
    flags = (f"{cli.given_sampling_flags(args)} (--trunk {args.trunk}, "
             f"{options.sampler}-{options.denoising_steps})")
    with cli.user_errors(flags):
        dp_config(args.preset, options, args.trunk)
    policy, params = dp_policy(args.preset, options, params, trunk=args.trunk)
    return policy, params, options


def dp_label(trunk: str, preset: str, params: dict) -> str:
    """'DP-T paper (9.0M)'-style name of `dp_policy`'s network (parameter count from params)."""
    n = param_count(params["net"])
    size = f"{n / 1e6:.1f}M" if n >= 100_000 else f"{n / 1e3:.1f}k"
    return f"{DP_TRUNKS[trunk][0]} {preset} ({size})"


def sampling_record(options: SamplingOptions) -> dict[str, Any]:
    """`options` without the sampler and its steps (a table's rows give those), as a
    benchmark's JSON records them; `sampling_text` reads it back."""
    out = dataclasses.asdict(options)
    del out["sampler"], out["denoising_steps"]
    return out


def sampling_text(record: dict[str, Any]) -> str:
    """'float32' or 'bfloat16, tanh-gelu, ...' of a `sampling_record`: the network's dtype and
    the other options that differ from the defaults, for a table's header."""
    opts = SamplingOptions(**record)
    return ", ".join([opts.dtype, *(w for w in opts.words() if w != opts.dtype)])


def rollout_throughput(
    env: Any,
    policy: Any,
    params: Any,
    *,
    n_envs: int,
    key: jax.Array,
    n_steps: int = 100,
    repeats: int = 3,
    env_only: bool = True,
) -> dict[str, float]:
    """Env steps/s over n_envs x n_steps, without / with the policy in the loop (best of
    `repeats` after a first call that compiles).

    Without policy: reset + `lax.scan` of vmapped `env.step` on zero actions (skipped, and its
    entries NaN, with `env_only=False`). With policy: the full `wpjax.evaluate.make_rollout`
    program (policy every `action_horizon` steps); envs that finish early are frozen but still
    computed, so both count `n_envs * n_steps` steps.
    """
    if n_steps < 1 or repeats < 1:
        raise ValueError(f"n_steps and repeats must be >= 1, got {n_steps}, {repeats}")
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)
    action_size = int(env.action_size)

    @env_jit
    def bare_env(k):
        s = v_reset(jax.random.split(k, n_envs))
        a = jnp.zeros((n_envs, action_size), jnp.float32)

        def body(s, _):
            return v_step(s, a), None

        s, _ = jax.lax.scan(body, s, None, length=n_steps)
        return s.obs

    # no success key and no final info: the program times the rollout itself, whatever the
    # env's eval_spec asks for
    with_policy = make_rollout(env, policy, n_envs=n_envs, max_steps=n_steps, success_key=None,
                               final_info_keys=())
    t_env = time_calls(lambda: bare_env(key), repeats)["min_s"] if env_only else float("nan")
    t_pol = time_calls(lambda: with_policy(params, key).length, repeats)["min_s"]
    steps = float(n_envs * n_steps)
    return {
        "n_envs": float(n_envs),
        "n_steps": float(n_steps),
        "env_steps_per_s": steps / t_env,
        "env_steps_per_s_with_policy": steps / t_pol,
        "seconds_env_only": t_env,
        "seconds_with_policy": t_pol,
    }


# ----------------------------------------------------------------------------- reporting


def device_label(device: jax.Device | None = None) -> str:
    """'platform:device kind' of `device` (default: JAX's first device), e.g.
    'gpu:NVIDIA H100 80GB HBM3' or 'cpu:cpu': the device a table's figures were timed on."""
    dev = device if device is not None else jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', '')}"


def report_benchmark(
    name: str, table: str, result: Any, out: str | os.PathLike | None, *, t0: float | None = None
) -> None:
    """Print a benchmark's Markdown `table`; with `out`, also write `<name>.md` and `<name>.json`
    (the result plus `run_info`: commit, devices, versions, date, wall time)."""
    info = run_info(t0)
    print(table)
    print(f"\n{info['devices']}, commit {info['commit']}, {info['utc']} UTC")
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{name}.md").write_text(table + "\n")
        save_json(d / f"{name}.json", {"result": result, "run": info})
        print(f"saved to {d}")


def benchmark_main(
    name: str,
    parser: Callable[[], argparse.ArgumentParser],
    run: Callable[[argparse.Namespace], Any],
    to_markdown: Callable[[Any], str],
    argv: Sequence[str] | None = None,
) -> Any:
    """The `main` of a benchmark tool: parse flags, run, then `report_benchmark` the table
    (printed; with `--out`, also saved as `<name>.md` / `<name>.json`). Returns the result.
    A user error (`experiments.cli.UsageError`) is one line and exit status 2."""
    t0 = time.time()
    p = parser()
    args = p.parse_args(argv)

    def go() -> Any:
        result = run(args)
        report_benchmark(name, to_markdown(result), result, args.out, t0=t0)
        return result

    return cli.user_errors_exit(p.prog, go)
