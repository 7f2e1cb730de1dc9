"""Where an evaluation rollout's kernel time goes: policy sampling vs the MJX env step.

    python -m experiments.bench.profile_eval                        # DP-T DDIM-10, 16,384 envs
    python -m experiments.bench.profile_eval --n-envs 4096 --samplers ddim-10 ddpm-100
    python -m experiments.bench.profile_eval --preset quick --n-envs 8 --env-steps 8   # CPU

For each (envs, sampler) the program `bench.eval` times (`wpjax.evaluate.make_rollout`: Push-T
with DP-T, or with `--trunk dp-wavelet` DP-Wavelet, at the paper's size in the loop, policy
called every 8 control steps) is compiled,
warmed up, then run once under `jax.profiler.trace` (`experiments.bench.profiling` says how kernels
are attributed). The rollout runs its policy calls under the name scope `policy` and its env
steps under `env`; reset and bookkeeping are "other". Kernel time is summed:

  * by part: policy, env, other;
  * by module: inside the policy, the network's Flax modules (`--depth` names, repeated
    layers merged as `layer_*`; the sampler's own arithmetic and noise are "(sampler)");
    inside the env, the MJX stage (`forward/solve`, `forward/fwd_position`, ...; the env's
    own code around `mjx.forward` is "(env step)");
  * by primitive (the op: `dot_general`, `reduce_sum`, ...).

Times are ms per control step of all envs (kernel sums; kernels on different streams may
overlap). Command buffers are turned off as in `profile_train` (`--command-buffers` keeps
them), so the traced wall time is longer than `bench.eval`'s. Tables are printed and, with
`--out`, saved as profile_eval.{md,json}.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import jax

from envs import pusht as P
from experiments import cli
from experiments.bench.harness import (
    benchmark_main,
    device_label,
    dp_label,
    dp_policy_of_flags,
    sampling_record,
    sampling_text,
)
from experiments.bench.profiling import (
    add_trace_flags,
    breakdown,
    keep_command_buffers,
    module_path,
    op_names,
    row_markdown,
    step_row,
    traced_run,
)
from wpjax.evaluate import make_rollout

_STAGE = re.compile(r"^[a-z_]\w*$")
# control flow and JAX-internal call names (jax 0.11 names a scan body `eval_jaxpr`)
_WRAPPERS = {"while", "body", "cond", "closed_call", "eval_jaxpr"}


def rollout_keys(name: str | None, op: str, depth: int) -> dict[str, str]:
    """{part, module, primitive} rows of one instruction (`name`: its name stack or None)."""
    if name is None:
        return {"part": "other", "module": "(no metadata)", "primitive": op.split(".")[0]}
    parts = [p for p in name.split("/") if p]
    module, primitive = module_path(name, depth, merge_indices=True)
    if "policy" in parts[:-1]:
        part = "policy"
        if module == "(outside modules)":
            module = "(sampler)"
    elif "env" in parts[:-1]:
        part = "env"
        inner = parts[parts.index("env") + 1:-1]
        stages = [p for p in inner if _STAGE.match(p) and p not in _WRAPPERS]
        module = "env/" + ("/".join(stages[:depth]) or "(env step)")
    else:
        part, module = "other", "(reset, bookkeeping)"
    return {"part": part, "module": module, "primitive": primitive}


def profile_rollout(env, policy, params, *, n_envs: int, steps: int, depth: int,
                    trace_dir: str | None) -> dict:
    """Compile, warm up and trace one rollout of `steps` control steps; breakdowns per step."""
    fn = make_rollout(env, policy, n_envs=n_envs, max_steps=steps, success_key=None,
                      final_info_keys=())  # bench.eval's program (harness.rollout_throughput)
    key = jax.random.PRNGKey(1)
    # compiled once; the executable that runs is the one whose optimised HLO names its kernels
    # (all Records are returned, so nothing is dead code)
    prog = jax.jit(lambda p, k: fn(p, k)).lower(params, key).compile()
    names = op_names(prog.as_text())
    jax.block_until_ready(prog(params, key))  # warm-up
    wall, events = traced_run(lambda: prog(params, key), trace_dir)
    b = breakdown(events, names, lambda n, op: rollout_keys(n, op, depth), scale=1e3 / steps)
    return {"n_envs": n_envs, "steps": steps, **step_row(wall, b, steps)}


def run(args: argparse.Namespace) -> dict:
    """Profile every (n_envs, sampler) pair; returns {"device", "policy", "rows"}."""
    keep_command_buffers(args.command_buffers)
    env = P.PushT()
    rows, params = [], None
    for sampler, n_steps in args.samplers:
        policy, params, options = dp_policy_of_flags(args, params, sampler=sampler,
                                                     denoising_steps=n_steps)
        for n in args.n_envs:
            case = f"{sampler}-{n_steps}-{n}"
            tdir = str(Path(args.trace_dir) / case) if args.trace_dir else None
            r = profile_rollout(env, policy, params, n_envs=n, steps=args.env_steps,
                                depth=args.depth, trace_dir=tdir)
            r["sampler"] = f"{sampler}-{n_steps}"
            rows.append(r)
            pol = r["by_part"].get("policy", 0.0)
            print(f"{n:6d} envs {r['sampler']:9s} step {r['step_ms']:.2f} ms wall, kernels "
                  f"{r['kernel_ms_per_step']:.2f} ms ({100 * pol / r['kernel_ms_per_step']:.0f}% "
                  f"policy)", flush=True)
    return {"device": device_label(),
            "policy": dp_label(args.trunk, args.preset, params),
            "sampling": sampling_record(options),
            "command_buffers": bool(args.command_buffers), "rows": rows}


def to_markdown(result: dict, top: int = 14) -> str:
    """Per (envs, sampler): a summary line (per control step of all envs) and the part, module
    and primitive tables."""
    numerics = sampling_text(result["sampling"])
    lines = [f"Device {result['device']}, policy {result['policy']} ({numerics})", ""]
    for r in result["rows"]:
        lines += row_markdown(f"{r['n_envs']} envs, {r['sampler']}", r,
                              ("part", "module", "primitive"), top)
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.profile_eval",
                           description=__doc__, epilog=cli.EPILOG,
                           formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n-envs", type=cli.positive_int, nargs="+", default=[16384], dest="n_envs",
                   help="parallel env counts, each profiled (default 16384)")
    p.add_argument("--env-steps", type=cli.positive_int, default=16, dest="env_steps",
                   help="control steps in the traced rollout (default 16: two policy calls)")
    cli.bench_preset_flag(p, "policy")
    cli.trunk_flag(p)
    cli.add_sampling_flags(p, samplers=["ddim-10"], retired_prefix="--")
    cli.retired_flags(p, {"--quick": "now --preset quick", "--steps": "now --env-steps"})
    add_trace_flags(p, "the rollout as bench.eval runs it")
    p.add_argument("--out", type=Path, default=None, help="folder for profile_eval.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the tables."""
    benchmark_main("profile_eval", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
