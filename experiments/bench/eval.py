"""Push-T evaluation throughput: MJX env steps/s with and without a diffusion policy in the loop.

    python -m experiments.bench.eval                              # 1024 / 4096 / 16384 envs
    python -m experiments.bench.eval --n-envs 64 256 --preset quick   # small CPU check

For each number of parallel envs: env steps/s of the bare env (vmapped `step` under
`lax.scan`), and of the full evaluation program (`wpjax.evaluate`, policy called every
`n_action_steps`) with DP-T at the paper's size (9M params, horizon 16) sampling with DDIM-10
and DDPM-100 (`--trunk dp-wavelet`: the paper's DP-Wavelet instead). Throughput does not
depend on the weights, so the policy is freshly initialised (on a few synthetic episodes for
its normaliser). Times are the best of `--repeats` runs of
`--env-steps` control steps after compilation; episodes/s = env steps/s / 300 (Push-T's
episode). `--max-contacts all` times the env with all 34 contact rows in its solve (the
default keeps the 16 deepest, `envs.pusht.MAX_CONTACTS`; docs/pusht.md).
The sampling flags set the policy's `wpjax.sampling.SamplingOptions` under their own names:
`--dtype bfloat16` runs the whole network in bf16 while sampling, `--gelu tanh` its GELU's
tanh form; DP-T and DP-Wavelet run their network on the 9 tokens the executed actions depend
on (of 16; `--no-truncate` denoises all 16, as DP); DP-T encodes the observations' part of its
condition memory once per policy call (`--no-condition-cache` re-encodes it at every
denoising step, as the trained network's call does); `--attn-impl reduce` picks the other
form of the attentions.
On a GPU the env lowers MJX's 5x5 factorisations and solves as fused arithmetic instead of
cuSOLVER / cuBLAS calls (`PushT(unrolled_linalg=None)`, `wpjax.linalg`); `--library-linalg`
keeps the library calls, `--unrolled-linalg` lowers them so on a CPU as well.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

from envs import pusht as P
from experiments import cli
from experiments.bench.harness import (
    benchmark_main,
    device_label,
    dp_label,
    dp_policy_of_flags,
    rollout_throughput,
    sampling_record,
    sampling_text,
)
from wpjax import linalg as wlinalg


def run(args: argparse.Namespace) -> dict:
    """Measure every (n_envs, sampler) pair; returns {"device", "rows"}."""
    env = P.PushT(max_contacts=args.max_contacts, unrolled_linalg=args.unrolled_linalg)
    rows = []
    params = None
    for sampler, steps in args.samplers:
        policy, params, options = dp_policy_of_flags(args, params, sampler=sampler,
                                                     denoising_steps=steps)
        for n in args.n_envs:
            if sampler == "ddpm" and steps > 10 and n > args.max_envs_ddpm:
                continue
            # the bare env does not depend on the sampler: time it once per n_envs
            first = not any(row["n_envs"] == n for row in rows)
            r = rollout_throughput(env, policy, params, n_envs=n,
                                   key=jax.random.PRNGKey(1), n_steps=args.env_steps,
                                   repeats=args.repeats, env_only=first)
            if not first:
                r["env_steps_per_s"] = next(row["env_steps_per_s"] for row in rows
                                            if row["n_envs"] == n)
            row = {**r, "n_envs": n, "sampler": f"{sampler}-{steps}",
                   "episodes_per_s_with_policy": r["env_steps_per_s_with_policy"] / P.MAX_STEPS,
                   "episodes_per_s_env_only": r["env_steps_per_s"] / P.MAX_STEPS}
            rows.append(row)
            print(f"{n:6d} envs  {row['sampler']:9s} env only {r['env_steps_per_s']:12.0f} "
                  f"steps/s   with policy {r['env_steps_per_s_with_policy']:10.0f} steps/s "
                  f"({row['episodes_per_s_with_policy']:.1f} episodes/s)", flush=True)
    return {"device": device_label(),
            "policy": dp_label(args.trunk, args.preset, params),
            "max_contacts": args.max_contacts, "sampling": sampling_record(options),
            # what is in place, not what was asked (an unknown JAX keeps the library calls)
            "linalg": "unrolled" if wlinalg.in_force() else "library", "rows": rows}


def to_markdown(result: dict) -> str:
    """Markdown table of `run`'s rows."""
    contacts = result.get("max_contacts") or "all"
    numerics = sampling_text(result["sampling"])
    lines = [f"Device {result['device']}, policy {result['policy']} ({numerics}), "
             f"contact rows {contacts}, env linalg {result.get('linalg', 'library')}", "",
             "| envs | sampler | env steps/s (env only) | env steps/s (with policy) |"
             " episodes/s (with policy) |", "|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['n_envs']} | {r['sampler']} | {r['env_steps_per_s']:.3g} | "
                     f"{r['env_steps_per_s_with_policy']:.3g} | "
                     f"{r['episodes_per_s_with_policy']:.3g} |")
    return "\n".join(lines)


def _max_contacts(text: str) -> int | None:
    return None if text == "all" else cli.positive_int(text)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.eval", description=__doc__,
                           epilog=cli.EPILOG, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n-envs", type=cli.positive_int, nargs="+", default=[1024, 4096, 16384],
                   dest="n_envs", help="parallel env counts, each timed (default 1024 4096 16384)")
    p.add_argument("--max-envs-ddpm", type=cli.positive_int, default=4096, dest="max_envs_ddpm",
                   help="skip DDPM (>10 steps) above this many envs (default 4096)")
    p.add_argument("--env-steps", type=cli.positive_int, default=100, dest="env_steps",
                   help="control steps per timed run (default 100)")
    p.add_argument("--repeats", type=cli.positive_int, default=2,
                   help="timed runs (best is kept; default 2)")
    p.add_argument("--max-contacts", type=_max_contacts, default=P.MAX_CONTACTS,
                   dest="max_contacts",
                   help=f"contact rows kept in the env's solve, or 'all' (default "
                        f"{P.MAX_CONTACTS}, the env's)")
    linalg = p.add_mutually_exclusive_group()
    linalg.add_argument("--unrolled-linalg", action="store_const", const=True,
                        dest="unrolled_linalg", default=None,
                        help="lower MJX's 5x5 Cholesky factorisations and triangular solves as "
                             "fused arithmetic (wpjax.linalg) on every backend, the CPU "
                             "included (default: on GPUs only, PushT's default)")
    linalg.add_argument("--library-linalg", action="store_const", const=False,
                        dest="unrolled_linalg",
                        help="keep JAX's LAPACK / cuSOLVER calls for them on every backend")
    cli.bench_preset_flag(p, "policy")
    cli.trunk_flag(p)
    cli.add_sampling_flags(p, samplers=["ddim-10", "ddpm-100"], retired_prefix="--")
    cli.retired_flags(p, {"--quick": "now --preset quick", "--steps": "now --env-steps"})
    p.add_argument("--out", type=Path, default=None, help="folder for bench_eval.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the table."""
    benchmark_main("bench_eval", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
