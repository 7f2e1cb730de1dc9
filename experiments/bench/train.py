"""Train-step throughput (samples/s) of the wavelet trunks against their baselines, same run.

    python -m experiments.bench.train                   # all four, paper configs
    python -m experiments.bench.train --preset quick    # tiny configs (CI smoke test)

Configs (paper scale, REFERENCE.md sections 3 and 5):
  * BeT kitchen: MinGPT 6 layers / 6 heads / 120 embd vs WaveletNet 4 levels / 120 embd /
    6 heads, window 10, batch 64, obs 30, action 9, 64 k-means bins;
  * Diffusion Policy Push-T: DP-T 8 layers / 4 heads / 256 embd vs DP-Wavelet (5 levels),
    horizon 16, 2 obs steps, batch 256, obs 20, action 2.
One "step" is a full optimiser step (forward, task + wavelet losses, backward, AdamW, EMA for
DP) inside the engine's jitted, scanned `train_chunk`, after compilation; the median over
repeats of `--chunk` steps is reported. `--seeds N` vmaps N seeds in one program, as training
does (samples/s then counts all seeds); `--conv-impl conv matmul` times the wavelet trunks with
each implementation of their dilated convs (`wpjax.lifting.causal_conv1d`). The dataset is
synthetic (random episodes of the right shapes): throughput does not depend on the values.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from experiments import cli
from experiments.bench.harness import (
    benchmark_main,
    device_label,
    selected_train_cases,
    time_train_case,
    with_conv_impl,
)


def run(args: argparse.Namespace) -> dict:
    """Run every case; returns {"device": ..., "rows": [...]}."""
    rows = []
    for group, name, pcfg, tcfg, od, ad, make in selected_train_cases(args.preset, args.trunks):
        has_convs = hasattr(pcfg.trunk, "conv_impl")
        impls = (args.conv_impl or [pcfg.trunk.conv_impl]) if has_convs else [None]
        for impl in impls:
            cfg = pcfg if impl is None else with_conv_impl(pcfg, impl)
            r = time_train_case(cfg, tcfg, od, ad, make_policy=make, chunk=args.chunk,
                                repeats=args.repeats, seeds=args.seeds,
                                compile_only=args.compile_only)
            r.update(group=group, name=name, conv_impl=impl)
            rows.append(r)
            print(f"{group:12s} {_label(r):24s} {r['samples_per_s']:10.0f} samples/s "
                  f"({r['ms_per_step']:.2f} ms/step, batch {r['batch']} x {r['seeds']} seeds, "
                  f"{r['params'] / 1e6:.2f} M params, compile {r['compile_s']:.0f} s)",
                  flush=True)
    return {"device": device_label(), "rows": rows}


def _label(r: dict) -> str:
    impl = f" [{r['conv_impl']} conv]" if r.get("conv_impl") else ""
    return f"{r['name']}{impl}"


def to_markdown(result: dict) -> str:
    """Markdown table with each wavelet trunk's ratio to its baseline in the same run."""
    base = {"WaveletNet": "MinGPT", "DP-Wavelet": "DP-T"}
    by_name = {r["name"]: r for r in result["rows"]}
    lines = [f"Device {result['device']}", "",
             "| config | trunk | params (M) | batch x seeds | ms/step | samples/s | vs baseline |"
             " compile s |", "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        b = by_name.get(base.get(r["name"], ""))
        ratio = f"{r['samples_per_s'] / b['samples_per_s']:.2f}x" if b else "baseline"
        comp = f"{r['compile_s']:.0f}" if "compile_s" in r else "-"
        lines.append(f"| {r['group']} | {_label(r)} | {r['params'] / 1e6:.2f} | {r['batch']} x "
                     f"{r.get('seeds', 1)} | {r['ms_per_step']:.2f} | {r['samples_per_s']:.0f} | "
                     f"{ratio} | {comp} |")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """Command-line flags."""
    p = cli.ArgumentParser(prog="python -m experiments.bench.train", description=__doc__,
                           epilog=cli.EPILOG, formatter_class=argparse.RawTextHelpFormatter)
    cli.bench_preset_flag(p)
    p.add_argument("--chunk", type=cli.positive_int, default=20,
                   help="optimiser steps per timed chunk (default 20)")
    p.add_argument("--repeats", type=cli.positive_int, default=5,
                   help="timed chunks (median is kept; default 5)")
    cli.trunks_flag(p)
    cli.retired_flags(p, {"--quick": "now --preset quick", "--only": "now --trunks"})
    p.add_argument("--seeds", type=cli.positive_int, default=1,
                   help="seeds vmapped in one program, as in training (default 1)")
    p.add_argument("--conv-impl", nargs="+", choices=["conv", "matmul"], default=None,
                   dest="conv_impl",
                   help="dilated-conv implementation(s) of the wavelet trunks to time "
                        "(default: each config's own, matmul for both)")
    p.add_argument("--compile-only", action="store_true", dest="compile_only",
                   help="only compile each program (with JAX_COMPILATION_CACHE_DIR set, this "
                        "fills the cache for a later timed run) and report compile times")
    p.add_argument("--out", type=Path, default=None, help="folder for bench_train.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the table."""
    benchmark_main("bench_train", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
