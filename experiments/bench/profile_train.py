"""Where a train step's kernel time goes: a profile of bench.train's cases.

    python -m experiments.bench.profile_train                        # all four, paper configs
    python -m experiments.bench.profile_train --trunks WaveletNet DP-Wavelet --depth 4
    python -m experiments.bench.profile_train --preset quick --chunk 2      # tiny CPU check

For each case the engine's vmapped, scanned `train_chunk` (one seed, as in `bench.train`) is
compiled once, warmed up, then run under `jax.profiler.trace`. The trace's device plane
(`/device:GPU:0`; on CPU the XLA thunk events of `/host:CPU`) gives every kernel's duration
and its HLO instruction; the optimised HLO maps each instruction to the JAX name stack of
the op it came from (`jvp(WaveletNet)/level_0/predict/conv_general_dilated`, with
`transpose(...)` marking the backward pass). Kernel time is then summed:

  * by pass: forward, backward (`transpose`), optimiser/other;
  * by module path, the first `--depth` Flax module names of the stack;
  * by primitive (the last name: `conv_general_dilated`, `dot_general`, ...).

Shares are of the summed kernel time (kernels on different streams may overlap, so the sum
can exceed wall time); "step ms" is the traced chunk's wall time per step. On a GPU, XLA
records runs of kernels as command buffers (CUDA graphs), whose traces carry no per-kernel
instruction names; the profile therefore turns them off (`--xla_gpu_enable_command_buffer=`)
unless `--command-buffers` is given. Without them every kernel is a separate launch, so "step
ms" is then longer than bench.train's step (the kernel times are the same). Tables are
printed and, with `--out`, saved as profile_train.{md,json} (the raw trace stays in
`--trace-dir` when given).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

from experiments import cli
from experiments.bench.harness import (
    benchmark_main,
    compile_train_chunks,
    device_label,
    selected_train_cases,
    synthetic_dataset,
    with_conv_impl,
)
from experiments.bench.profiling import (
    NO_COMMAND_BUFFERS,
    add_trace_flags,
    breakdown,
    keep_command_buffers,
    module_path,
    op_names,
    row_markdown,
    step_row,
    traced_run,
    without_command_buffers,
)
from wpjax.train import make_train

__all__ = ["NO_COMMAND_BUFFERS", "classify", "op_names", "without_command_buffers", "main"]


def classify(op_name: str, depth: int) -> tuple[str, str, str]:
    """(pass, module path, primitive) of a JAX name stack such as
    'jit(f)/vmap()/while/body/closed_call/transpose(jvp(WaveletNet))/level_0/conv/conv_general_dilated'.

    The pass is "backward" under `transpose(...)`, "forward" inside a module, else "other"
    (optimiser, data); module path and primitive as `profiling.module_path`.
    """
    module, primitive = module_path(op_name, depth)
    backward = "transpose(" in op_name
    inside = module != "(outside modules)"
    return ("backward" if backward else ("forward" if inside else "other")), module, primitive


def profile_case(policy_cfg, train_cfg, obs_dim: int, action_dim: int, *, make_policy,
                 chunk: int, depth: int, trace_dir: str | None) -> dict:
    """Compile, warm up and trace one chunk of `chunk` steps; kernel-time breakdowns."""
    ds = synthetic_dataset(obs_dim, action_dim)
    trainer = make_train(make_policy(policy_cfg), train_cfg, ds)
    states = trainer.init_states(jnp.stack([jax.random.PRNGKey(0)]))
    # The engine's own program, bench.train's, compiled once (with `--command-buffers`, a
    # persistent compilation cache shared with a bench.train run makes it a cache hit;
    # without, the XLA flags differ and it compiles anew): the executable that runs is the
    # one whose optimised HLO names its kernels.
    run_chunk, compiled = compile_train_chunks(trainer, states, chunk)
    names = op_names(compiled.as_text())
    states, m = run_chunk(states)  # warm-up
    jax.block_until_ready(m)
    wall, events = traced_run(lambda: run_chunk(states)[1], trace_dir)

    def keys(name: str | None, op: str) -> dict[str, str]:
        if name is None:
            return {"pass": "other", "module": "(no metadata)", "primitive": op.split(".")[0]}
        p, mod, prim = classify(name, depth)
        return {"pass": p, "module": mod, "primitive": prim}

    b = breakdown(events, names, keys, scale=1e3 / chunk)
    return {"batch": train_cfg.batch_size, "chunk": chunk, **step_row(wall, b, chunk)}


def run(args: argparse.Namespace) -> dict:
    """Profile every selected case; returns {"device", "rows"}."""
    keep_command_buffers(args.command_buffers)
    rows = []
    for group, name, pcfg, tcfg, od, ad, make in selected_train_cases(args.preset, args.trunks):
        tdir = str(Path(args.trace_dir) / name) if args.trace_dir else None
        if args.conv_impl is not None:
            pcfg = with_conv_impl(pcfg, args.conv_impl)
        r = profile_case(pcfg, tcfg, od, ad, make_policy=make, chunk=args.chunk,
                         depth=args.depth, trace_dir=tdir)
        r.update(group=group, name=name,
                 conv_impl=getattr(pcfg.trunk, "conv_impl", None))
        rows.append(r)
        print(f"{group:12s} {name:11s} step {r['step_ms']:.2f} ms, kernels "
              f"{r['kernel_ms_per_step']:.2f} ms ({r['kernels_per_step']:.0f} per step)",
              flush=True)
    return {"device": device_label(), "rows": rows}


def to_markdown(result: dict, top: int = 12) -> str:
    """Per case: a summary line and the top entries by pass, module and primitive."""
    lines = [f"Device {result['device']}", ""]
    for r in result["rows"]:
        impl = f" [{r['conv_impl']} conv]" if r.get("conv_impl") else ""
        lines += row_markdown(f"{r['group']} / {r['name']}{impl} (batch {r['batch']})", r,
                              ("pass", "module", "primitive"), top)
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.profile_train",
                           description=__doc__, epilog=cli.EPILOG,
                           formatter_class=argparse.RawTextHelpFormatter)
    cli.bench_preset_flag(p)
    p.add_argument("--chunk", type=cli.positive_int, default=20,
                   help="optimiser steps in the traced chunk (bench.train's default, 20)")
    cli.trunks_flag(p)
    cli.retired_flags(p, {"--quick": "now --preset quick", "--only": "now --trunks"})
    p.add_argument("--conv-impl", choices=["conv", "matmul"], default=None, dest="conv_impl",
                   help="dilated-conv implementation of the wavelet trunks (default: the presets')")
    add_trace_flags(p, "the step as bench.train runs it")
    p.add_argument("--out", type=Path, default=None, help="folder for profile_train.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the tables."""
    benchmark_main("profile_train", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
