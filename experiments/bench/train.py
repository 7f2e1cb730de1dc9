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
does (samples/s then counts all seeds; `--seeds 1 3` times each trunk at both and adds a table
of the seed scaling); `--conv-impl conv matmul` times the wavelet trunks with each
implementation of their dilated convs (`wpjax.lifting.causal_conv1d`), `--unroll false true`
with their levels and P/U layers scanned and unrolled. The dataset is
synthetic (random episodes of the right shapes): throughput does not depend on the values.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
from pathlib import Path

import jax
import numpy as np

from experiments import cli
from experiments.bench.harness import (
    benchmark_main,
    device_label,
    selected_train_cases,
    synthetic_dataset,
    time_train_case,
    timed,
    with_conv_impl,
)
from wpjax.train import make_train
from wpjax.trees import param_count


def _cases(args: argparse.Namespace) -> list[tuple]:
    """(group, name, conv impl, unroll, seeds, policy config, train config, obs dim,
    action dim, make_policy) of every timed program, in table order (conv impl and unroll
    None for trunks without lifting)."""
    out = []
    for group, name, pcfg, tcfg, od, ad, make in selected_train_cases(args.preset, args.trunks):
        has_convs = hasattr(pcfg.trunk, "conv_impl")
        impls = (args.conv_impl or [pcfg.trunk.conv_impl]) if has_convs else [None]
        loops = [u == "true" for u in args.unroll or ["false"]] if has_convs else [None]
        for impl, unroll, seeds in ((i, u, s) for i in impls for u in loops
                                    for s in args.seeds):
            cfg = pcfg if impl is None else with_conv_impl(pcfg, impl)
            if unroll:
                cfg = dataclasses.replace(cfg, trunk=dataclasses.replace(cfg.trunk, unroll=True))
            out.append((group, name, impl, unroll, seeds, cfg, tcfg, od, ad, make))
    return out


def _interleaved(cases: list[tuple], chunk: int, repeats: int) -> list[dict]:
    """Rows as `time_train_case`'s, every program compiled first (its first chunk is
    `compile_s`), then `repeats` rounds that run one chunk of each program in turn: a load
    that comes and goes on a shared machine then falls on every case alike."""
    runs, rows = [], []
    for *_, seeds, cfg, tcfg, od, ad, make in cases:
        trainer = make_train(make(cfg), tcfg, synthetic_dataset(od, ad))
        box = {"states": trainer.init_states(jax.random.split(jax.random.PRNGKey(0), seeds))}

        def step(trainer=trainer, box=box):
            box["states"], box["metrics"] = trainer.train_chunks(box["states"], chunk)
            return box["metrics"]

        _, first = timed(step)
        params = param_count(jax.tree.map(lambda x: x[0], box["states"].params["net"]))
        runs.append((step, box, [], {"params": params, "batch": tcfg.batch_size,
                                     "seeds": seeds, "compile_s": first}))
    for _ in range(repeats):
        for step, _, ts, _ in runs:
            ts.append(timed(step)[1])
    for _, box, ts, row in runs:
        step_s = statistics.median(ts) / chunk
        rows.append({**row, "ms_per_step": 1e3 * step_s,
                     "samples_per_s": row["seeds"] * row["batch"] / step_s,
                     "final_loss": float(np.asarray(box["metrics"]["loss"]).mean())})
    return rows


def run(args: argparse.Namespace) -> dict:
    """Run every case; returns {"device": ..., "rows": [...]}."""
    cases = _cases(args)
    if args.interleave and not args.compile_only:
        timed_rows = _interleaved(cases, args.chunk, args.repeats)
    else:
        timed_rows = [time_train_case(cfg, tcfg, od, ad, make_policy=make, chunk=args.chunk,
                                      repeats=args.repeats, seeds=seeds,
                                      compile_only=args.compile_only)
                      for *_, seeds, cfg, tcfg, od, ad, make in cases]
    rows = []
    for r, (group, name, impl, unroll, *_) in zip(timed_rows, cases, strict=True):
        r.update(group=group, name=name, conv_impl=impl)
        if unroll:
            r["unroll"] = True
        rows.append(r)
        print(f"{group:12s} {_label(r):24s} {r['samples_per_s']:10.0f} samples/s "
              f"({r['ms_per_step']:.2f} ms/step, batch {r['batch']} x {r['seeds']} seeds, "
              f"{r['params'] / 1e6:.2f} M params, compile {r['compile_s']:.0f} s)",
              flush=True)
    return {"device": device_label(), "rows": rows}


def _label(r: dict) -> str:
    impl = f" [{r['conv_impl']} conv]" if r.get("conv_impl") else ""
    return f"{r['name']}{impl}{' [unrolled]' if r.get('unroll') else ''}"


def to_markdown(result: dict) -> str:
    """Markdown table with each wavelet trunk's ratio to its baseline in the same run."""
    base = {"WaveletNet": "MinGPT", "DP-Wavelet": "DP-T"}
    # the baseline at the same seed count where the run has it, else its last row (samples/s
    # count every seed, so they compare across seed counts too)
    by_name = {r["name"]: r for r in result["rows"]}
    by_name.update({(r["name"], r.get("seeds", 1)): r for r in result["rows"]})
    lines = [f"Device {result['device']}", "",
             "| config | trunk | params (M) | batch x seeds | ms/step | samples/s | vs baseline |"
             " compile s |", "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        b_name = base.get(r["name"], "")
        b = by_name.get((b_name, r.get("seeds", 1)), by_name.get(b_name))
        ratio = (f"{r['samples_per_s'] / b['samples_per_s']:.2f}x" if b
                 else "-" if r["name"] in base else "baseline")  # "-": baseline not run
        comp = f"{r['compile_s']:.0f}" if "compile_s" in r else "-"
        lines.append(f"| {r['group']} | {_label(r)} | {r['params'] / 1e6:.2f} | {r['batch']} x "
                     f"{r.get('seeds', 1)} | {r['ms_per_step']:.2f} | {r['samples_per_s']:.0f} | "
                     f"{ratio} | {comp} |")
    return "\n".join(lines + _seed_scaling(result["rows"]))


def _seed_scaling(rows: list[dict]) -> list[str]:
    """Rows of a second table: each trunk's ms/step at N seeds over its ms/step at its fewest
    seeds in this run (only trunks timed at several seed counts)."""
    fewest: dict[tuple, dict] = {}
    for r in rows:
        k = (r["group"], _label(r))
        if k not in fewest or r.get("seeds", 1) < fewest[k].get("seeds", 1):
            fewest[k] = r
    out = []
    for r in rows:
        f = fewest[(r["group"], _label(r))]
        if f is not r and f.get("seeds", 1) != r.get("seeds", 1):
            out.append(f"| {r['group']} | {_label(r)} | {r['seeds']} / {f.get('seeds', 1)} | "
                       f"{r['ms_per_step'] / f['ms_per_step']:.2f}x |")
    if not out:
        return []
    return ["", "| config | trunk | seeds | ms/step ratio |", "|---|---|---|---|", *out]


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
    p.add_argument("--seeds", type=cli.positive_int, nargs="+", default=[1],
                   help="seeds vmapped in one program, as in training (default 1); several "
                        "counts (e.g. 1 3) time each trunk at each, and a second table gives "
                        "each trunk's ms/step over its fewest seeds")
    p.add_argument("--conv-impl", nargs="+", choices=["conv", "matmul"], default=None,
                   dest="conv_impl",
                   help="dilated-conv implementation(s) of the wavelet trunks to time "
                        "(default: each config's own, matmul for both)")
    p.add_argument("--unroll", nargs="+", choices=["false", "true"], default=None,
                   help="the wavelet trunks' `unroll` setting(s) to time: false (default) runs "
                        "levels and P/U layers under lax.scan, true as Python loops (the same "
                        "function, a larger program); `--unroll false true` times both")
    p.add_argument("--compile-only", action="store_true", dest="compile_only",
                   help="only compile each program (with JAX_COMPILATION_CACHE_DIR set, this "
                        "fills the cache for a later timed run) and report compile times")
    p.add_argument("--interleave", action="store_true",
                   help="compile every case first, then time them in --repeats rounds of one "
                        "chunk each in turn (for ratios on a loaded, shared machine; default: "
                        "each case's chunks back to back)")
    p.add_argument("--out", type=Path, default=None, help="folder for bench_train.{md,json}")
    return p


def main(argv: list[str] | None = None) -> None:
    """Run, print and (with --out) save the table."""
    benchmark_main("bench_train", parser, run, to_markdown, argv)


if __name__ == "__main__":
    main()
