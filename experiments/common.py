"""Shared experiment plumbing: run dirs, CLI flags, tables, plots, rollout strips/GIFs, run info.

Every experiment CLI (`python -m experiments.<name>`) builds its parser from `parent_parser()`
(`--seeds --preset --methods --out --resume --n-envs`), writes into `make_run_dir(...)`
(`runs/<experiment>/<UTC timestamp>-<preset>` or `--out`), saves a `Table` as Markdown + CSV +
JSON, plots with matplotlib's Agg backend, and prints the run directory at the end
(`finish`). `run_info()` captures commit, devices and wall time for BENCHMARKS.md rows.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import io
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "runs"


# ----------------------------------------------------------------------------- CLI


def parent_parser(
    *, default_preset: str = "quick", presets: Sequence[str] = ("quick", "paper"),
    default_seeds: int = 3, default_methods: Sequence[str] = (), default_n_envs: int | None = None,
) -> argparse.ArgumentParser:
    """argparse parent with the shared flags; use as `ArgumentParser(parents=[parent_parser()])`."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("shared experiment flags")
    g.add_argument("--seeds", type=int, default=default_seeds,
                   help=f"training seeds, vmapped in one program (default {default_seeds})")
    g.add_argument("--preset", choices=list(presets), default=default_preset,
                   help=f"hyperparameter preset (default {default_preset})")
    g.add_argument("--methods", type=_csv_list, default=list(default_methods),
                   help="comma-separated methods to run (default: all of the experiment)")
    g.add_argument("--out", type=Path, default=None,
                   help="run directory (default runs/<experiment>/<timestamp>-<preset>)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out (or the latest run of this preset)")
    g.add_argument("--n-envs", type=int, default=default_n_envs, dest="n_envs",
                   help="parallel evaluation environments (default: the preset's)")
    return p


def add_demo_flags(
    p: argparse.ArgumentParser, *, demos: str, default_data: str, n_demos_help: str,
    eval_seed_help: str, steps_help: str,
) -> None:
    """Add the flags of an experiment that trains on demos (Push-T, kitchen) to `p`: the
    `run|collect` command, --data, --n-demos, --data-seed, --eval-seed, --steps and
    --max-seconds. `demos` names them in the help ("expert", "scripted")."""
    p.add_argument("command", nargs="?", choices=["run", "collect"], default="run",
                   help="run (default): collect-if-missing, train, evaluate, report; "
                        f"collect: only write the {demos} demos to --data")
    p.add_argument("--data", type=Path, default=None,
                   help=f"demo .npz to train on (collected there if missing; default "
                        f"{default_data})")
    p.add_argument("--n-demos", type=int, default=None, dest="n_demos", help=n_demos_help)
    p.add_argument("--data-seed", type=int, default=0, help=f"seed of the {demos} demos")
    p.add_argument("--eval-seed", type=int, default=0, help=eval_seed_help)
    p.add_argument("--steps", type=int, default=None, help=steps_help)
    p.add_argument("--max-seconds", type=float, default=None, dest="max_seconds",
                   help="wall-clock budget: checkpoint and stop before it (continue with "
                        "--resume --out DIR)")


def collect_command(data: Path | None, default_name: str, write: Callable[[Path], Any]) -> Path:
    """The `collect` command: `write(path)` the demos to --data (or `default_name` in the
    working directory), refusing to overwrite an existing file."""
    path = Path(data) if data else Path(default_name)
    if path.exists():
        raise SystemExit(f"{path} exists; choose another --data")
    write(path)
    print(f"wrote {path}")
    return path


def _csv_list(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def positive_int(s: str) -> int:
    """argparse type: an integer >= 1."""
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def sampler_arg(s: str) -> tuple[str, int]:
    """argparse type of a diffusion sampler flag: 'ddim-10' -> ('ddim', 10)."""
    name, _, steps = s.partition("-")
    if name not in ("ddim", "ddpm") or not steps.isdigit() or int(steps) < 1:
        raise argparse.ArgumentTypeError(f"sampler must look like ddim-10 or ddpm-100, got {s!r}")
    return name, int(steps)


def numerics_flags(p: argparse.ArgumentParser, prefix: str = "--", *,
                   attn_impls: bool = False) -> None:
    """Add `{prefix}precision`, `{prefix}dtype`, `{prefix}gelu`, `{prefix}full-horizon`,
    `{prefix}no-condition-cache`, `{prefix}conv-impl` and `{prefix}attn-impl` (dests
    `precision`, `dtype`, `gelu`, `full_horizon`, `no_condition_cache`, `conv_impl`,
    `attn_impl`): a DP network's matmul algorithm, compute dtype, GELU form, sampled tokens,
    condition encoding, convolution form and attention form at sampling time.
    `attn_impls=True`: `{prefix}attn-impl` takes one or more forms (a list, default both) for
    a benchmark that times each."""
    p.add_argument(f"{prefix}precision", default=None, dest="precision", metavar="PRESET",
                   help="matmul algorithm of the policy network at sampling time, a "
                        "jax.lax.DotAlgorithmPreset name such as BF16_BF16_F32 (default: JAX's "
                        "own, TF32 on recent NVIDIA GPUs); changes the policy's numerics")
    p.add_argument(f"{prefix}dtype", default=None, dest="dtype", metavar="DTYPE",
                   choices=["float32", "bfloat16"],  # diffusion.INFERENCE_DTYPES
                   help="compute dtype of the policy network at sampling time, e.g. bfloat16 "
                        "(DiffusionConfig.inference_dtype; default float32); changes the "
                        "policy's numerics")
    p.add_argument(f"{prefix}gelu", default=None, dest="gelu",
                   choices=["erf", "tanh"],  # wpjax.nn.blocks.GELUS
                   help="GELU form of the DP-T or DP-Wavelet network at sampling time: tanh, the "
                        "approximation XLA fuses into the matmul on a GPU "
                        "(DiffusionConfig.inference_gelu; default: the trained erf form); "
                        "changes the policy's numerics")
    p.add_argument(f"{prefix}full-horizon", action="store_true", dest="full_horizon",
                   help="denoise all horizon tokens, as DP (DiffusionConfig.inference_truncate"
                        "=False); by default a causal DP-T or DP-Wavelet runs its network on the "
                        "first n_obs_steps - 1 + n_action_steps tokens only, which the executed "
                        "actions depend on (same actions up to float rounding)")
    p.add_argument(f"{prefix}no-condition-cache", action="store_true", dest="no_condition_cache",
                   help="encode DP-T's whole condition memory at every denoising step, as "
                        "trained (DiffusionConfig.inference_cache_condition=False); by default "
                        "the observations' cross-attention keys and values are computed once "
                        "per policy call and each step encodes only the time token (same "
                        "actions up to float rounding)")
    p.add_argument(f"{prefix}conv-impl", default=None, dest="conv_impl",
                   choices=["conv", "matmul"],  # wpjax.lifting.CONV_IMPLS
                   help="form of DP-Wavelet's convolutions at sampling time: conv (one "
                        "lax.conv_general_dilated each) or matmul (one matmul of the shifted "
                        "copies; DiffusionConfig.inference_conv_impl; default: the trunk's own, "
                        "matmul); same actions up to float rounding")
    forms = ["einsum", "reduce"]  # wpjax.nn.blocks.ATTN_IMPLS
    what = ("form of the DP-T or DP-Wavelet network's attentions at sampling time: einsum "
            "(batched matmuls over batch and heads) or reduce (fused broadcast products in "
            "float32, no transposes; faster at small batches only; "
            "DiffusionConfig.inference_attn_impl); same actions up to float rounding")
    if attn_impls:
        p.add_argument(f"{prefix}attn-impl", nargs="+", default=forms, dest="attn_impl",
                       choices=forms, help=f"each {what}; each is timed (default: both)")
    else:
        p.add_argument(f"{prefix}attn-impl", default=None, dest="attn_impl", choices=forms,
                       help=f"{what}; default: the trunk's own, einsum")


NUMERICS = ("precision", "dtype", "gelu", "full_horizon", "condition_cache", "conv_impl",
            "attn_impl")


def sampling_numerics(args: argparse.Namespace) -> dict[str, Any]:
    """`numerics_flags`' values as the keywords of `experiments.bench_eval.dp_policy` and
    `numerics_label` (`NUMERICS`), which the benchmarks also record in their JSON."""
    return {"precision": args.precision, "dtype": args.dtype, "gelu": args.gelu,
            "full_horizon": args.full_horizon, "condition_cache": not args.no_condition_cache,
            "conv_impl": args.conv_impl, "attn_impl": args.attn_impl}


def numerics_label_of(result: dict[str, Any]) -> str:
    """`numerics_label` of the `NUMERICS` a benchmark's JSON recorded (older files lack some:
    their defaults apply)."""
    return numerics_label(**{k: result[k] for k in NUMERICS if k in result})


def sampling_words(gelu: str | None = None, full_horizon: bool = False,
                   condition_cache: bool = True, conv_impl: str | None = None,
                   attn_impl: str | None = None) -> list[str]:
    """Words for the sampling options that differ from the network as sampled by default
    (GELU form, sampled tokens, condition encoding, convolution and attention forms); empty
    when none does."""
    return [w for w in (gelu and f"{gelu} GELU", full_horizon and "all horizon tokens",
                        not condition_cache and "condition encoded every step",
                        conv_impl and f"{conv_impl}-form convolutions",
                        attn_impl and f"{attn_impl}-form attention") if w]


def numerics_label(precision: str | None = None, dtype: str | None = None,
                   gelu: str | None = None, full_horizon: bool = False,
                   condition_cache: bool = True, conv_impl: str | None = None,
                   attn_impl: str | None = None) -> str:
    """'matmuls default, float32'-style words for a DP network's sampling numerics."""
    return ", ".join([f"matmuls {precision or 'default'}", dtype or "float32",
                      *sampling_words(gelu, full_horizon, condition_cache, conv_impl,
                                      attn_impl)])


def trunk_flag(p: argparse.ArgumentParser, flag: str) -> None:
    """Add `flag` (dest `trunk`): which diffusion policy the throughput benchmarks put in
    the loop (`experiments.bench_eval.DP_TRUNKS`)."""
    p.add_argument(flag, choices=["dp-t", "dp-wavelet"], default="dp-t", dest="trunk",
                   help="diffusion policy in the loop: DP-T (default) or DP-Wavelet, each at "
                        "the paper's Push-T size (or the quick one)")


def check_seeds(n: int) -> int:
    """Validate --seeds (>= 1)."""
    if n < 1:
        raise SystemExit(f"--seeds must be >= 1, got {n}")
    return n


# ----------------------------------------------------------------------------- run dirs


def timestamp() -> str:
    """UTC timestamp used in run directory names, e.g. 20261213-044200."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


def make_run_dir(
    experiment: str, preset: str, *, out: str | os.PathLike | None = None, resume: bool = False,
    root: str | os.PathLike | None = None,
) -> Path:
    """Create and return the run directory.

    `out` wins when given. Otherwise `root/<experiment>/<timestamp>-<preset>` (root defaults to
    `<repo>/runs`); with `resume`, the latest existing `*-<preset>` directory is reused.
    """
    if out is not None:
        d = Path(out)
    else:
        base = Path(root) if root is not None else RUNS
        base = base / experiment
        d = None
        if resume and base.is_dir():
            prev = sorted(p for p in base.iterdir() if p.is_dir() and p.name.endswith(f"-{preset}"))
            d = prev[-1] if prev else None
        if d is None:
            d = base / f"{timestamp()}-{preset}"
            n = 1
            while d.exists():  # two runs in one second
                d = base / f"{timestamp()}-{preset}-{n}"
                n += 1
    d.mkdir(parents=True, exist_ok=True)
    return d


def finish(run_dir: str | os.PathLike, *, t0: float | None = None) -> None:
    """Print the run directory (and wall time) as the last line of an experiment."""
    wall = f" ({time.time() - t0:.1f} s)" if t0 is not None else ""
    print(f"run directory: {Path(run_dir).resolve()}{wall}")


# ----------------------------------------------------------------------------- files


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "tolist") and hasattr(x, "dtype"):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return x


def save_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write `obj` (dicts, lists, dataclasses, numpy/jax arrays) as indented JSON."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")
    return p


def load_json(path: str | os.PathLike) -> Any:
    """Read a JSON file."""
    return json.loads(Path(path).read_text())


def save_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write dict rows as CSV (columns = union of keys in first-seen order)."""
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _jsonable(v) for k, v in r.items()})
    return p


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Records of a JSON-lines file (lines cut by a kill are skipped)."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


# ----------------------------------------------------------------------------- tables


@dataclasses.dataclass(frozen=True)
class Cell:
    """A table cell: mean ± std over seeds (std None for a single number), or plain text."""

    mean: float | None = None
    std: float | None = None
    n: int | None = None
    text: str | None = None

    def format(self, digits: int) -> str:
        if self.text is not None:
            return self.text
        if self.mean is None or (isinstance(self.mean, float) and math.isnan(self.mean)):
            return "–"
        if self.std is None:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"

    def to_json(self) -> Any:
        if self.text is not None:
            return self.text
        return {"mean": self.mean, "std": self.std, "n": self.n}


def cell(values: Any, *, ddof: int = 1) -> Cell:
    """Cell from per-seed values (mean ± sample std, ddof=1), a scalar, a str, or None."""
    if isinstance(values, Cell):
        return values
    if values is None:
        return Cell()
    if isinstance(values, str):
        return Cell(text=values)
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.size == 1 and np.ndim(values) == 0:
        return Cell(mean=float(a[0]))
    std = float(a.std(ddof=ddof)) if a.size > ddof else 0.0
    return Cell(mean=float(a.mean()), std=std, n=int(a.size))


@dataclasses.dataclass
class Table:
    """A results table like the paper's: one row per method, "mean ± std" cells, reference rows.

    `add(method, {col: per-seed values})` adds a measured row; `add_reference(label, {col: v})`
    adds the paper's number, rendered in italics with a "(paper, reference)" label so it cannot
    be mistaken for a measurement. `save(dir, stem)` writes .md, .csv and .json.
    """

    title: str
    columns: list[str]
    digits: int = 3
    note: str = ""
    row_header: str = "Method"
    rows: list[tuple[str, dict[str, Cell], bool]] = dataclasses.field(default_factory=list)

    def add(self, name: str, values: Mapping[str, Any]) -> Table:
        """Measured row; values per column: per-seed array, scalar, str or Cell."""
        self._check(values)
        self.rows.append((name, {k: cell(v) for k, v in values.items()}, False))
        return self

    def add_reference(self, name: str, values: Mapping[str, Any], source: str = "paper") -> Table:
        """Reference row (the paper's numbers), labelled '<name> (<source>, reference)'."""
        self._check(values)
        label = f"{name} ({source}, reference)"
        self.rows.append((label, {k: cell(v) for k, v in values.items()}, True))
        return self

    def _check(self, values: Mapping[str, Any]) -> None:
        bad = [k for k in values if k not in self.columns]
        if bad:
            raise ValueError(f"values: unknown columns {bad}; table columns are {self.columns}")

    def to_markdown(self) -> str:
        head = f"| {self.row_header} | " + " | ".join(self.columns) + " |"
        sep = "| --- | " + " | ".join("---:" for _ in self.columns) + " |"
        lines = [f"### {self.title}", "", head, sep]
        for name, cells, ref in self.rows:
            vals = [cells[c].format(self.digits) if c in cells else "" for c in self.columns]
            if ref:
                vals = [f"*{v}*" if v else "" for v in vals]
                name = f"*{name}*"
            lines.append(f"| {name} | " + " | ".join(vals) + " |")
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"

    def to_records(self) -> list[dict[str, Any]]:
        out = []
        for name, cells, ref in self.rows:
            r: dict[str, Any] = {self.row_header.lower(): name, "reference": ref}
            for c in self.columns:
                if c in cells:
                    ce = cells[c]
                    if ce.text is not None:
                        r[c] = ce.text
                    else:
                        r[f"{c} mean"] = ce.mean
                        r[f"{c} std"] = ce.std
            out.append(r)
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "title": self.title,
            "columns": self.columns,
            "note": self.note,
            "std": "sample std over seeds (ddof=1)",
            "rows": [
                {"method": n, "reference": ref, "cells": {k: v.to_json() for k, v in c.items()}}
                for n, c, ref in self.rows
            ],
        }

    def save(self, directory: str | os.PathLike, stem: str) -> dict[str, Path]:
        """Write <stem>.md, <stem>.csv, <stem>.json in `directory`; returns the paths."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        md = d / f"{stem}.md"
        md.write_text(self.to_markdown())
        return {
            "md": md,
            "csv": save_csv(d / f"{stem}.csv", self.to_records()),
            "json": save_json(d / f"{stem}.json", self.to_json()),
        }


# ----------------------------------------------------------------------------- plots


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save_fig(fig: Any, path: str | os.PathLike) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    _plt().close(fig)
    return p


def plot_training_curves(
    runs: Mapping[str, str | os.PathLike | Sequence[Mapping[str, Any]]],
    path: str | os.PathLike,
    *,
    keys: Sequence[str] = ("loss",),
    log_y: bool = True,
) -> Path:
    """One panel per key; one line per run (metrics.jsonl path or records), per-seed lines thin.

    Records are `{"step": int, key: float, f"{key}_per_seed": [..]?}` as written by wpjax.train.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for i, (name, src) in enumerate(runs.items()):
            recs = read_jsonl(src) if isinstance(src, str | os.PathLike) else list(src)
            recs = [r for r in recs if key in r and r[key] is not None]
            if not recs:
                continue
            steps = [r["step"] for r in recs]
            color = f"C{i % 10}"
            per = [r.get(f"{key}_per_seed") for r in recs]
            if all(p is not None for p in per):
                arr = np.asarray(per, dtype=float)
                for s in range(arr.shape[1]):
                    ax.plot(steps, arr[:, s], color=color, alpha=0.3, lw=0.8)
            ax.plot(steps, [r[key] for r in recs], color=color, lw=1.8, label=name)
        ax.set_xlabel("step")
        ax.set_ylabel(key)
        if log_y and key.endswith("loss"):
            ax.set_yscale("symlog", linthresh=1e-3)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    return _save_fig(fig, path)


def plot_histogram(
    values: Mapping[str, Any],
    path: str | os.PathLike,
    *,
    bins: int | Sequence[float] = 20,
    range_: tuple[float, float] | None = (0.0, 1.0),
    xlabel: str = "score",
    title: str = "",
) -> Path:
    """Overlaid step histograms of per-episode values, one per method (e.g. max coverage)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for i, (name, v) in enumerate(values.items()):
        a = np.asarray(v, dtype=float).reshape(-1)
        ax.hist(a, bins=bins, range=range_, histtype="step", lw=1.6, color=f"C{i % 10}",
                label=f"{name} (n={a.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("episodes")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save_fig(fig, path)


def plot_bars(
    groups: Sequence[str],
    series: Mapping[str, tuple[Sequence[float], Sequence[float] | None]],
    path: str | os.PathLike,
    *,
    ylabel: str = "",
    title: str = "",
    reference: Mapping[str, Sequence[float]] | None = None,
) -> Path:
    """Grouped bar chart with error bars: series {name: (means per group, stds per group)}.

    E.g. groups = T1..T5, one series per method; `reference` series (paper numbers) are drawn
    as hollow bars labelled '(reference)'.
    """
    plt = _plt()
    allser = list(series.items()) + [
        (f"{k} (reference)", (v, None)) for k, v in (reference or {}).items()
    ]
    n = max(len(allser), 1)
    width = 0.8 / n
    x = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.2 * len(groups) + 2), 3.8))
    for i, (name, (means, stds)) in enumerate(allser):
        ref = name.endswith("(reference)")
        ax.bar(x + (i - (n - 1) / 2) * width, means, width,
               yerr=None if stds is None else stds, capsize=3, label=name,
               color="none" if ref else f"C{i % 10}", edgecolor=f"C{i % 10}",
               hatch="//" if ref else None)
    ax.set_xticks(x, list(groups))
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _save_fig(fig, path)


def plot_top_sequences(
    counts: Mapping[str, Sequence[tuple[str, int]]],
    path: str | os.PathLike,
    *,
    k: int = 10,
    title: str = "most frequent task orders",
) -> Path:
    """Horizontal bars of the k most frequent sequences (as fractions), one panel per method."""
    plt = _plt()
    names = list(counts)
    n_pan = max(len(names), 1)
    fig, axes = plt.subplots(1, n_pan, figsize=(4.2 * n_pan, 0.3 * k + 1.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        items = list(counts[name])
        total = sum(c for _, c in items) or 1
        top = sorted(items, key=lambda kv: (-kv[1], kv[0]))[:k]
        labels = [s if s else "(none)" for s, _ in top][::-1]
        ax.barh(labels, [c / total for _, c in top][::-1], color="C0")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("fraction of rollouts")
    fig.suptitle(title)
    return _save_fig(fig, path)


def plot_sweep(
    labels: Sequence[str], means: Sequence[float], stds: Sequence[float], path: str | os.PathLike,
    *, ylabel: str = "", title: str = "",
) -> Path:
    """One bar per sweep configuration (mean ± std over seeds)."""
    return plot_bars(list(labels), {ylabel or "value": (means, stds)}, path, ylabel=ylabel,
                     title=title)


# ----------------------------------------------------------------------------- strips / GIFs


def _frames(states: Any, episode: int) -> tuple[Any, int]:
    import jax

    leaves = jax.tree.leaves(states)
    if not leaves:
        raise ValueError("states must hold recorded arrays (rollout(record_states=k))")
    t = np.shape(leaves[0])[1]
    ep = jax.tree.map(lambda a: np.asarray(a)[episode], states)
    return ep, t


def write_strip(
    states: Any,
    draw: Callable[[Any, Any], None],
    path: str | os.PathLike,
    *,
    episodes: Sequence[int] = (0,),
    n_frames: int = 8,
    size: float = 2.0,
    titles: bool = True,
) -> Path:
    """PNG grid: one row per episode, `n_frames` evenly spaced frames; `draw(ax, state_t)`.

    states: pytree of (n_record, T, ...) arrays (e.g. `Records.states`); `state_t` passed to
    `draw` is the pytree at one (episode, t), numpy.
    """
    import jax

    plt = _plt()
    fig, axes = plt.subplots(len(episodes), n_frames,
                             figsize=(size * n_frames, size * len(episodes)), squeeze=False)
    for r, e in enumerate(episodes):
        ep, t_len = _frames(states, e)
        ts = np.unique(np.linspace(0, t_len - 1, n_frames).round().astype(int))
        for c in range(n_frames):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(ts):
                ax.axis("off")
                continue
            draw(ax, jax.tree.map(lambda a, t=ts[c]: a[t], ep))
            if titles:
                ax.set_title(f"ep {e} t={ts[c]}", fontsize=7)
    return _save_fig(fig, path)


def write_gif(
    states: Any,
    draw: Callable[[Any, Any], None],
    path: str | os.PathLike,
    *,
    episode: int = 0,
    fps: int = 10,
    stride: int = 1,
    size: float = 3.0,
) -> Path | None:
    """Animated GIF of one recorded episode via matplotlib's PillowWriter (None without pillow)."""
    import jax

    try:
        import PIL  # noqa: F401
    except ImportError:
        return None
    from matplotlib.animation import FuncAnimation, PillowWriter

    plt = _plt()
    ep, t_len = _frames(states, episode)
    fig, ax = plt.subplots(figsize=(size, size))

    def update(t):
        ax.clear()
        ax.set_xticks([])
        ax.set_yticks([])
        draw(ax, jax.tree.map(lambda a: a[t], ep))
        ax.set_title(f"t={t}", fontsize=8)
        return []

    anim = FuncAnimation(fig, update, frames=range(0, t_len, max(stride, 1)), blit=False)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    anim.save(p, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return p


# ----------------------------------------------------------------------------- progress


def progress(iterable: Iterable[Any] | None = None, *, desc: str = "", total: int | None = None,
             enabled: bool = True, **kw: Any) -> Any:
    """tqdm bar on stderr (disabled when `enabled` is False or WPJAX_NO_TQDM=1)."""
    from tqdm.auto import tqdm

    disable = (not enabled) or os.environ.get("WPJAX_NO_TQDM") == "1"
    return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True,
                file=sys.stderr, **kw)


# ----------------------------------------------------------------------------- run info


def git_commit(short: bool = True) -> str:
    """Current commit (with '+dirty' if tracked files changed), or 'unknown'."""
    try:
        args = ["git", "rev-parse", "--short" if short else "--verify", "HEAD"]
        c = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=10)
        if c.returncode != 0:
            return "unknown"
        commit = c.stdout.strip()
        d = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                           capture_output=True, text=True, timeout=10)
        return commit + ("+dirty" if d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def device_summary() -> str:
    """E.g. '1 x NVIDIA H100 80GB HBM3 (gpu)' or '4 x cpu (cpu)'."""
    import jax

    devs = jax.devices()
    kinds = sorted({getattr(d, "device_kind", d.platform) for d in devs})
    return f"{len(devs)} x {', '.join(kinds)} ({devs[0].platform})"


def run_info(t0: float | None = None, **extra: Any) -> dict[str, Any]:
    """Commit, devices, versions, host, UTC time and wall seconds since `t0` (for BENCHMARKS.md)."""
    import jax

    info = {
        "commit": git_commit(),
        "devices": device_summary(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
        "utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "argv": " ".join(sys.argv),
    }
    if t0 is not None:
        info["wall_s"] = round(time.time() - t0, 1)
    info.update(extra)
    return info


def benchmark_row(what: str, result: str, info: Mapping[str, Any]) -> str:
    """One Markdown row for BENCHMARKS.md: | what | result | device | commit | wall | date |."""
    wall = info.get("wall_s")
    wall_s = f"{wall:.0f} s" if isinstance(wall, int | float) else "–"
    return (f"| {what} | {result} | {info.get('devices', '?')} | {info.get('commit', '?')} | "
            f"{wall_s} | {info.get('utc', '?')} |")


BENCHMARK_HEADER = (
    "| Run | Result | Device | Commit | Wall time | Date (UTC) |\n"
    "| --- | --- | --- | --- | --- | --- |"
)


def markdown_kv(d: Mapping[str, Any]) -> str:
    """Two-column Markdown table of a dict (run info, config)."""
    buf = io.StringIO()
    buf.write("| key | value |\n| --- | --- |\n")
    for k, v in d.items():
        buf.write(f"| {k} | {v} |\n")
    return buf.getvalue()


def benchmark_main(
    name: str,
    parser: Callable[[], argparse.ArgumentParser],
    run: Callable[[argparse.Namespace], Any],
    to_markdown: Callable[[Any], str],
    argv: Sequence[str] | None = None,
) -> Any:
    """The `main` of a benchmark script: parse flags, run, then `report_benchmark` the table
    (printed; with `--out`, also saved as `<name>.md` / `<name>.json`). Returns the result."""
    t0 = time.time()
    args = parser().parse_args(argv)
    result = run(args)
    report_benchmark(name, to_markdown(result), result, args.out, t0=t0)
    return result


def time_calls(fn: Callable[[], Any], repeats: int,
               check: Callable[[Any], None] | None = None) -> dict[str, float]:
    """Seconds of `fn()` (its JAX result waited for): the first call (compile + run; its output
    goes to `check`, if given) and the median and min of `repeats` calls after it."""
    import jax  # not at the top: bench_pusht_original's env workers import this module

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    if check is not None:
        check(out)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return {"first_s": first, "median_s": statistics.median(ts), "min_s": min(ts)}


def report_benchmark(
    name: str, table: str, result: Any, out: str | os.PathLike | None, *, t0: float | None = None
) -> None:
    """Print a benchmark's Markdown `table`; with `out`, also write `<name>.md` and `<name>.json`
    (the result plus `run_info`: commit, devices, versions, date, wall time)."""
    info = run_info(t0)
    print(table)
    print(f"\n{info['devices']}, commit {info['commit']}, {info['utc']} UTC")
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{name}.md").write_text(table + "\n")
        save_json(d / f"{name}.json", {"result": result, "run": info})
        print(f"saved to {d}")
