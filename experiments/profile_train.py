"""Where a train step's device time goes: a kernel-time profile of bench_train's cases.

    python -m experiments.profile_train                        # all four, paper configs
    python -m experiments.profile_train --only WaveletNet DP-Wavelet --depth 4
    python -m experiments.profile_train --quick --chunk 2      # tiny CPU check

For each case the engine's vmapped, scanned `train_chunk` (one seed, as in `bench_train`) is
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
ms" is then longer than bench_train's step (the kernel times are the same). Tables are
printed and, with `--out`, saved as profile_train.{md,json} (the raw trace stays in
`--trace-dir` when given).
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from experiments.bench_train import selected_cases, synthetic_dataset, with_conv_impl
from experiments.common import benchmark_main
from wpjax.train import make_train

_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*?op_name="([^"]*)"')
_MODULE = re.compile(r"^(?:transpose\()?jvp\(([A-Z]\w*)\)\)?$")
# a submodule name, or `name.method` for a module method other than __call__ (Flax's scope for
# e.g. `analysis_0.analyze`)
_PLAIN = re.compile(r"^[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)?$")
_RNG = re.compile(r"threefry|_bernoulli|_uniform|_normal|_randint|random_bits")
_CONTROL = re.compile(r"^(while|conditional|call)(\.\d+)?$")


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> op_name metadata (the JAX name stack) of optimised HLO text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            out.setdefault(m.group(1), m.group(2))
    return out


def classify(op_name: str, depth: int) -> tuple[str, str, str]:
    """(pass, module path, primitive) of a JAX name stack such as
    'jit(f)/vmap()/while/body/closed_call/transpose(jvp(WaveletNet))/level_0/conv/conv_general_dilated'.

    The module path starts at the outermost Flax module (`jvp(Name)`) and keeps the plain
    names after it (submodules); random-number ops (dropout masks, noise) are primitive "rng".
    """
    parts = [p for p in op_name.split("/") if p]
    backward = "transpose(" in op_name
    modules: list[str] = []
    for i, p in enumerate(parts[:-1]):
        m = _MODULE.match(p)
        if m:
            modules = [m.group(1)]
            for q in parts[i + 1:-1]:
                if not _PLAIN.match(q) or q in ("while", "body", "cond", "closed_call"):
                    break
                modules.append(q)
            break
    primitive = "rng" if _RNG.search(op_name) else (parts[-1] if parts else "?")
    pass_ = "backward" if backward else ("forward" if modules else "other")
    return pass_, "/".join(modules[:depth]) or "(outside modules)", primitive


def kernel_events(trace_dir: str) -> list[tuple[str, float]]:
    """(hlo_op, duration in s) of every device kernel in the newest trace under trace_dir.

    Control-flow thunks (`while`, `conditional`, `call`: CPU only) are left out, since their
    durations contain their bodies' kernels."""
    from jax.profiler import ProfileData

    files = sorted(glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True))
    if not files:
        raise RuntimeError(f"no .xplane.pb trace under {trace_dir}")
    pd = ProfileData.from_file(files[-1])
    planes = list(pd.planes)
    device = [p for p in planes if p.name.startswith("/device:") and "GPU" in p.name.upper()]
    chosen = device or [p for p in planes if p.name == "/host:CPU"]
    events = []
    for plane in chosen[:1]:
        for line in plane.lines:
            for e in line.events:
                stats = dict(e.stats)
                op = stats.get("hlo_op")
                if op is not None and not _CONTROL.match(str(op)):
                    events.append((str(op), float(e.duration_ns) * 1e-9))
    return events


def profile_case(policy_cfg, train_cfg, obs_dim: int, action_dim: int, *, make_policy,
                 chunk: int, depth: int, trace_dir: str | None) -> dict:
    """Compile, warm up and trace one chunk of `chunk` steps; kernel-time breakdowns."""
    ds = synthetic_dataset(obs_dim, action_dim)
    trainer = make_train(make_policy(policy_cfg), train_cfg, ds)
    states = trainer.init_states(jnp.stack([jax.random.PRNGKey(0)]))
    # The engine's own jitted program, bench_train's (with `--command-buffers`, a persistent
    # compilation cache shared with a bench_train run makes this compile a cache hit; without,
    # the XLA flags differ and it compiles anew); its optimised HLO is re-read through
    # lower().compile(), a cache hit.
    states, m = trainer.train_chunks(states, chunk)
    jax.block_until_ready(m)
    names = op_names(trainer.lower_train_chunks(states, chunk).compile().as_text())
    tdir = trace_dir or tempfile.mkdtemp(prefix="wpjax-profile-")
    with jax.profiler.trace(tdir):
        t0 = time.perf_counter()
        states, m = trainer.train_chunks(states, chunk)
        jax.block_until_ready(m)
        wall = time.perf_counter() - t0
    events = kernel_events(tdir)
    by = {k: collections.Counter() for k in ("pass", "module", "primitive")}
    unmapped = 0.0
    for op, dur in events:
        name = names.get(op)
        if name is None:  # instructions XLA inserted (copies, ...) carry no name stack
            unmapped += dur
            p, mod, prim = "other", "(no metadata)", op.split(".")[0]
        else:
            p, mod, prim = classify(name, depth)
        by["pass"][p] += dur
        by["module"][mod] += dur
        by["primitive"][prim] += dur
    total = sum(d for _, d in events)
    return {
        "batch": train_cfg.batch_size, "chunk": chunk, "step_ms": 1e3 * wall / chunk,
        "kernel_ms_per_step": 1e3 * total / chunk, "kernels_per_step": len(events) / chunk,
        "unmapped_ms_per_step": 1e3 * unmapped / chunk,
        **{f"by_{k}": {n: 1e3 * t / chunk for n, t in c.most_common()} for k, c in by.items()},
    }


def run(args: argparse.Namespace) -> dict:
    """Profile every selected case; returns {"device", "rows"}."""
    if not args.command_buffers:
        # read when the GPU backend starts, i.e. before the process's first computation
        os.environ["XLA_FLAGS"] = without_command_buffers(os.environ.get("XLA_FLAGS", ""))
    rows = []
    for group, name, pcfg, tcfg, od, ad, make in selected_cases(args.quick, args.only):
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
    dev = jax.devices()[0]
    return {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "rows": rows}


def to_markdown(result: dict, top: int = 12) -> str:
    """Per case: a summary line and the top entries by pass, module and primitive."""
    lines = [f"Device {result['device']}", ""]
    for r in result["rows"]:
        tot = max(r["kernel_ms_per_step"], 1e-12)
        impl = f" [{r['conv_impl']} conv]" if r.get("conv_impl") else ""
        lines += [f"### {r['group']} / {r['name']}{impl} (batch {r['batch']})", "",
                  f"step {r['step_ms']:.2f} ms wall; kernels {r['kernel_ms_per_step']:.2f} ms "
                  f"summed, {r['kernels_per_step']:.0f} kernels per step; "
                  f"{r['unmapped_ms_per_step']:.3f} ms without name metadata", ""]
        for key in ("pass", "module", "primitive"):
            lines += [f"| {key} | ms/step | share |", "|---|---|---|"]
            for n, ms in list(r[f"by_{key}"].items())[:top]:
                lines.append(f"| {n} | {ms:.3f} | {100 * ms / tot:.1f}% |")
            lines.append("")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny configs instead of the paper's")
    p.add_argument("--chunk", type=int, default=20,
                   help="optimiser steps in the traced chunk (bench_train's default, 20)")
    p.add_argument("--only", nargs="+", default=None,
                   help="subset of trunks: MinGPT WaveletNet DP-T DP-Wavelet")
    p.add_argument("--conv-impl", choices=["conv", "matmul"], default=None, dest="conv_impl",
                   help="dilated-conv implementation of the wavelet trunks (default: the presets')")
    p.add_argument("--depth", type=int, default=3,
                   help="module names kept in the by-module table (default 3)")
    p.add_argument("--trace-dir", default=None,
                   help="keep the raw traces here (one folder per case; default: a temp dir)")
    p.add_argument("--command-buffers", action="store_true",
                   help="keep XLA:GPU's command buffers (CUDA graphs): the step as bench_train "
                        "runs it, but kernels inside them are not attributed")
    p.add_argument("--out", type=Path, default=None, help="folder for profile_train.{md,json}")
    return p


NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="


def without_command_buffers(xla_flags: str) -> str:
    """`xla_flags` (an XLA_FLAGS value) with XLA:GPU's command buffers turned off."""
    kept = [f for f in xla_flags.split() if not f.startswith("--xla_gpu_enable_command_buffer")]
    return " ".join([*kept, NO_COMMAND_BUFFERS])


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the tables."""
    benchmark_main("profile_train", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
