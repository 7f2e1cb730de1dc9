"""Experiment CLIs (one module per experiment: pusht, kitchen, sweep) and their shared pieces
(`cli`, `rundir`, `tables`, `plots`); benchmark and profiling tools in `experiments.bench`.

No process-wide XLA flags are set here. `--xla_cpu_use_fusion_emitters=false`, which this
package used to set for MJX on CPU, made every training program compile 3-6x slower; env
programs now get that option alone through `wpjax.xla.env_jit` (BENCHMARKS.md, "CPU: quick
presets and the test suite").
"""
