"""Experiment CLIs (one module per benchmark) and their shared plumbing (`experiments.common`).

No process-wide XLA flags are set here. `--xla_cpu_use_fusion_emitters=false`, which this
package used to set for MJX on CPU, made every training program compile 3-6x slower; env
programs now get that option alone through `wpjax.xla.env_jit` (BENCHMARKS.md, "CPU: XLA's
fusion emitters").
"""
