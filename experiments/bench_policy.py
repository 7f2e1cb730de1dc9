"""Diffusion-policy call time against batch size: the latency of one policy call.

    python -m experiments.bench_policy                                 # DP-T, DDIM-10
    python -m experiments.bench_policy --batch 1 16 --quick --repeats 3   # small CPU check

One policy call is `vmap(policy.act)` over `--batch` observation histories (Push-T's 20-d
keypoint observations, 2 steps), jitted on JAX's default device: the whole sampler (DDIM or
DDPM steps of the network) and the returned chunk of 2-d target actions (8 at paper size). This is
the call a robot makes at batch 1, that the original env's benchmark makes at batch 16 (one
window per env process, `bench_pusht_original --dp-samplers`), and that the MJX eval loop
makes over thousands of envs (`bench_eval`). The policy is `bench_eval`'s (DP-T or
DP-Wavelet at the paper's Push-T size, freshly initialised: the time does not depend on the
weights).

Each attention form of `--attn-impl` (default: both, `einsum` then `reduce`;
`DiffusionConfig.inference_attn_impl`) is timed at every batch size with the other sampling
options as given. Inputs stay on the device and each timed call is waited for, so a row
is the policy's own time: the median (and min) of `--repeats` calls after one untimed call,
which compiles (its time is reported too). The last columns give windows/s and each form's
speed relative to the first form at the same batch.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from experiments.bench_eval import dp_label, dp_policy
from experiments.common import (
    benchmark_main,
    numerics_flags,
    numerics_label_of,
    positive_int,
    sampler_arg,
    sampling_numerics,
    time_calls,
    trunk_flag,
)

OBS_DIM = 20  # Push-T's keypoint observation (envs.pusht.PushT.observation_size)


def time_policy(policy: Any, params: Any, batch: int, repeats: int,
                key: jax.Array) -> dict[str, float]:
    """Time one jitted policy call over `batch` windows (`time_calls`' keys)."""

    @jax.jit
    def act(params: Any, obs: jax.Array, key: jax.Array) -> jax.Array:
        # (batch, n_obs_steps, 20) -> (batch, n_action_steps, 2)
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(lambda o, k: policy.act(params, o, key=k))(obs, keys)

    def check(out: jax.Array) -> None:
        if out.shape != (batch, policy.action_horizon, 2) or not bool(jnp.isfinite(out).all()):
            raise RuntimeError(f"policy call returned shape {out.shape} or non-finite actions")

    k_obs, k_act = jax.random.split(key)
    obs = jax.block_until_ready(
        jax.random.uniform(k_obs, (batch, policy.obs_horizon, OBS_DIM), maxval=512.0))
    return time_calls(lambda: act(params, obs, k_act), repeats, check)


def run(args: argparse.Namespace) -> dict:
    """Every (sampler, attention form, batch) case; returns {"device", "policy", "rows"}."""
    numerics = sampling_numerics(args)
    rows: list[dict[str, Any]] = []
    params = None
    for sampler, steps in args.samplers:
        for impl in args.attn_impl:
            kw = {**numerics, "attn_impl": impl}
            policy, params = dp_policy(args.quick, sampler, steps, params, trunk=args.trunk,
                                       **kw)
            for b in args.batch:
                t = time_policy(policy, params, b, args.repeats, jax.random.PRNGKey(b))
                base = next((r for r in rows if r["sampler"] == f"{sampler}-{steps}"
                             and r["batch"] == b), None)
                row = {"sampler": f"{sampler}-{steps}", "attn_impl": impl, "batch": b, **t,
                       "ms_per_call": 1e3 * t["median_s"], "windows_per_s": b / t["median_s"],
                       "vs_first": (base["median_s"] / t["median_s"]) if base else 1.0}
                rows.append(row)
                print(f"{row['sampler']:9s} {impl:7s} batch {b:6d}: {row['ms_per_call']:9.3f} ms "
                      f"per call (first call {t['first_s']:.1f} s), {row['windows_per_s']:10.0f} "
                      f"windows/s, {row['vs_first']:.3f}x", flush=True)
    dev = jax.devices()[0]
    numerics.pop("attn_impl")
    return {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
            "policy": dp_label(args.trunk, args.quick, params), **numerics,
            "attn_impls": list(args.attn_impl), "repeats": args.repeats, "rows": rows}


def to_markdown(result: dict) -> str:
    """Markdown table of `run`'s rows."""
    numerics = numerics_label_of(result)  # the attention form is a column, not in `result`
    first = result["attn_impls"][0]
    lines = [f"Device {result['device']}, policy {result['policy']} ({numerics}), median of "
             f"{result['repeats']} calls", "",
             f"| sampler | attention | batch | ms per call (median) | ms (min) | first call s | "
             f"windows/s | vs {first} |", "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['sampler']} | {r['attn_impl']} | {r['batch']} | "
                     f"{r['ms_per_call']:.3f} | {1e3 * r['min_s']:.3f} | {r['first_s']:.1f} | "
                     f"{r['windows_per_s']:.4g} | {r['vs_first']:.3f}x |")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=positive_int, nargs="+", default=[1, 16, 128, 1024, 8192],
                   help="windows per policy call (default 1 16 128 1024 8192)")
    p.add_argument("--samplers", type=sampler_arg, nargs="+", default=[("ddim", 10)],
                   help="e.g. ddim-10 ddpm-100 (default ddim-10)")
    p.add_argument("--repeats", type=positive_int, default=20,
                   help="timed calls per case after the untimed first one (default 20)")
    p.add_argument("--quick", action="store_true", help="tiny policy instead of the paper's")
    trunk_flag(p, "--trunk")
    numerics_flags(p, attn_impls=True)
    p.add_argument("--out", type=Path, default=None, help="folder for bench_policy.{md,json}")
    return p


def main(argv: list[str] | None = None) -> dict:
    """Run, print and (with --out) save the table; returns the result."""
    return benchmark_main("bench_policy", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
