"""Benchmark and profiling tools, apart from the product experiments.

Each tool is a CLI (`python -m experiments.bench.<tool>`) that prints a Markdown table and,
with `--out`, saves it with a JSON copy of its result and the run's commit, devices and date.
No tool imports another: what several share lives in `experiments.bench.harness` (and the
profilers' kernel attribution in `experiments.bench.profiling`).
"""
