"""Kernel-time profiles of one jitted program, attributed to the JAX name stacks of its ops.

Shared by `profile_train` (a train chunk) and `profile_eval` (an evaluation rollout). The
program runs once under `jax.profiler.trace`; the trace's device plane (`/device:GPU:0`; on
CPU the XLA thunk events of `/host:CPU`) gives every kernel's duration and its HLO
instruction, and the program's optimised HLO maps each instruction to the name stack of the
JAX op it came from (`jit(run)/while/body/policy/.../TransformerForDiffusion/layer_0/fc/
dot_general`). Callers turn a name stack into table keys (`module_path` is the common one).

On a GPU, XLA records runs of kernels as command buffers (CUDA graphs) whose trace events
carry no instruction names; `without_command_buffers` gives the XLA_FLAGS value that turns
them off (it must be set before the process's first computation).
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from typing import Any

import jax

from experiments.bench.harness import timed
from experiments.cli import positive_int

_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*?op_name="([^"]*)"')
# the outermost Flax module of a name stack: `Name`, or `jvp(Name)` / `transpose(jvp(Name))`
# under a gradient
_MODULE = re.compile(r"^(?:transpose\()?(?:jvp\()?([A-Z]\w*)\)?\)?$")
# a submodule name, or `name.method` for a module method other than __call__ (Flax's scope for
# e.g. `analysis_0.analyze`)
_PLAIN = re.compile(r"^[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)?$")
_RNG = re.compile(r"threefry|_bernoulli|_uniform|_normal|_randint|random_bits")
_CONTROL = re.compile(r"^(while|conditional|call)(\.\d+)?$")
_INDEX = re.compile(r"_\d+(?=$|\.)")
NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> op_name metadata (the JAX name stack) of optimised HLO text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            out.setdefault(m.group(1), m.group(2))
    return out


def module_path(op_name: str, depth: int, *, merge_indices: bool = False) -> tuple[str, str]:
    """(module path, primitive) of a JAX name stack.

    The module path starts at the outermost Flax module (`Name` or `jvp(Name)`) and keeps up
    to `depth` plain names from there (submodules); "(outside modules)" when there is none.
    `merge_indices` writes `layer_3` as `layer_*`, so repeated blocks share one row.
    Random-number ops (dropout masks, noise) are primitive "rng".
    """
    parts = [p for p in op_name.split("/") if p]
    modules: list[str] = []
    for i, p in enumerate(parts[:-1]):
        m = _MODULE.match(p)
        if m and p not in ("while", "body", "cond"):
            modules = [m.group(1)]
            for q in parts[i + 1:-1]:
                if not _PLAIN.match(q) or q in ("while", "body", "cond", "closed_call"):
                    break
                modules.append(_INDEX.sub("_*", q) if merge_indices else q)
            break
    primitive = "rng" if _RNG.search(op_name) else (parts[-1] if parts else "?")
    return "/".join(modules[:depth]) or "(outside modules)", primitive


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


def traced_run(fn: Callable[[], Any], trace_dir: str | None = None) -> tuple[float, list]:
    """Run `fn` (already compiled and warmed up) once under the profiler.

    Returns (wall seconds, kernel events of the run)."""
    tdir = trace_dir or tempfile.mkdtemp(prefix="wpjax-profile-")
    with jax.profiler.trace(tdir):
        _, wall = timed(fn)
    return wall, kernel_events(tdir)


def breakdown(
    events: Sequence[tuple[str, float]],
    names: dict[str, str],
    keys: Callable[[str | None, str], dict[str, str]],
    scale: float = 1.0,
) -> dict[str, Any]:
    """Sum kernel durations (times `scale`) by every table `keys(name_stack, hlo_op)` returns.

    `keys` maps an instruction's name stack (None for instructions XLA inserted, such as
    copies, which carry none) and its HLO name to {table: row}. Returns {"kernel": summed time,
    "kernels": number of kernels (not scaled), "unmapped": time without a name stack,
    "by_<table>": {row: time, most first}}.
    """
    tables: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    unmapped = 0.0
    for op, dur in events:
        name = names.get(op)
        if name is None:
            unmapped += dur
        for table, row in keys(name, op).items():
            tables[table][row] += dur
    out: dict[str, Any] = {"kernel": scale * sum(d for _, d in events),
                           "kernels": len(events), "unmapped": scale * unmapped}
    for table, c in tables.items():
        out[f"by_{table}"] = {n: scale * t for n, t in c.most_common()}
    return out


def step_row(wall: float, b: dict[str, Any], steps: int) -> dict[str, Any]:
    """Row fields of a traced run of `steps` steps: wall ms per step, kernel totals and the
    `by_<table>` dicts of `b` (a `breakdown` scaled to ms per step)."""
    return {"step_ms": 1e3 * wall / steps, "kernel_ms_per_step": b["kernel"],
            "kernels_per_step": b["kernels"] / steps, "unmapped_ms_per_step": b["unmapped"],
            **{k: v for k, v in b.items() if k.startswith("by_")}}


def row_markdown(title: str, row: dict[str, Any], tables: Sequence[str], top: int) -> list[str]:
    """Markdown lines of one `step_row`: a heading, its summary line and each table (row, ms
    per step, share of the summed kernel time)."""
    tot = max(row["kernel_ms_per_step"], 1e-12)
    lines = [f"### {title}", "",
             f"step {row['step_ms']:.3f} ms wall; kernels {row['kernel_ms_per_step']:.3f} ms "
             f"summed, {row['kernels_per_step']:.0f} kernels per step; "
             f"{row['unmapped_ms_per_step']:.3f} ms without name metadata", ""]
    for table in tables:
        lines += [f"| {table} | ms/step | share |", "|---|---|---|"]
        for n, t in list(row[f"by_{table}"].items())[:top]:
            lines.append(f"| {n} | {t:.3f} | {100 * t / tot:.1f}% |")
        lines.append("")
    return lines


def add_trace_flags(p: argparse.ArgumentParser, what: str) -> None:
    """The profilers' shared flags: --depth, --trace-dir, --command-buffers (`what`: the
    program as its benchmark runs it, for the help text)."""
    p.add_argument("--depth", type=positive_int, default=3,
                   help="module names kept in the by-module table (default 3)")
    p.add_argument("--trace-dir", default=None,
                   help="keep the raw traces here (one folder per case; default: a temp dir)")
    p.add_argument("--command-buffers", action="store_true",
                   help=f"keep XLA:GPU's command buffers (CUDA graphs): {what}, but kernels "
                        f"inside them are not attributed")


def keep_command_buffers(keep: bool) -> None:
    """Unless `keep`, turn XLA:GPU's command buffers off for this process (XLA_FLAGS is read
    when the GPU backend starts, so call this before the process's first computation)."""
    if not keep:
        os.environ["XLA_FLAGS"] = without_command_buffers(os.environ.get("XLA_FLAGS", ""))


def without_command_buffers(xla_flags: str) -> str:
    """`xla_flags` (an XLA_FLAGS value) with XLA:GPU's command buffers turned off."""
    kept = [f for f in xla_flags.split() if not f.startswith("--xla_gpu_enable_command_buffer")]
    return " ".join([*kept, NO_COMMAND_BUFFERS])
