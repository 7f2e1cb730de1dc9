"""The experiments' figures: training and learning curves, histograms, grouped bars, task orders,
sweeps.

Each function draws one PNG with matplotlib's Agg backend and returns its path (the
figure helpers and rollout strips / GIFs are the library's, `wpjax.viz`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiments.rundir import read_jsonl
from wpjax.viz import pyplot, save_figure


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
    plt = pyplot()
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
    return save_figure(fig, path)


def plot_learning_curves(
    curves: Mapping[str, Mapping[str, Mapping[str, Any]]],
    path: str | os.PathLike,
    *,
    title: str = "",
    names: Mapping[str, str] | None = None,
    dpi: int = 90,
) -> Path:
    """One panel per metric, one line per method: the mean over seeds with a band min..max.

    curves: {metric: {method: {'steps': (K,), 'values': (n_seeds, K)}}} (the evaluation
    curves of `wpjax.train.fit`, as `experiments.protocol.curve_series` lays them out);
    names: display names of the methods. The PNG holds no software/date metadata, so the same
    curves give the same bytes.
    """
    plt = pyplot()
    names = names or {}
    metrics = list(curves)
    if not metrics:
        raise ValueError("curves must hold at least one metric")
    ncols = min(3, len(metrics))
    nrows = math.ceil(len(metrics) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.0 * ncols, 3.0 * nrows), squeeze=False)
    methods = list(dict.fromkeys(m for per in curves.values() for m in per))
    colours = {m: f"C{i % 10}" for i, m in enumerate(methods)}
    for ax, metric in zip(axes.ravel(), metrics):
        for m, c in curves[metric].items():
            v = np.asarray(c["values"], np.float64)
            steps = np.asarray(c["steps"])
            ax.plot(steps, v.mean(0), color=colours[m], label=names.get(m, m), marker=".")
            ax.fill_between(steps, v.min(0), v.max(0), color=colours[m], alpha=0.2,
                            linewidth=0)
        ax.set_title(metric, fontsize=9)
        ax.set_xlabel("training step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(metrics):]:
        ax.set_axis_off()
    head = f"{title}: learning curves" if title else "learning curves"
    fig.suptitle(f"{head} (line: mean over seeds, band: min..max)", fontsize=9)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return p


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
    plt = pyplot()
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
    return save_figure(fig, path)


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
    plt = pyplot()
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
    return save_figure(fig, path)


def plot_top_sequences(
    counts: Mapping[str, Sequence[tuple[str, int]]],
    path: str | os.PathLike,
    *,
    k: int = 10,
    title: str = "most frequent task orders",
) -> Path:
    """Horizontal bars of the k most frequent sequences (as fractions), one panel per method."""
    plt = pyplot()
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
    return save_figure(fig, path)


def plot_sweep(
    labels: Sequence[str],
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | os.PathLike,
    *,
    title: str = "",
) -> Path:
    """One panel per metric ({metric: (means, stds) per configuration}), one horizontal bar
    (mean ± std over seeds) per configuration. The bars are named #1, #2, ... and a key under
    the panels gives each number's full configuration label (wrapped), so that long labels
    stay readable however many configurations there are."""
    import textwrap

    plt = pyplot()
    n, metrics = len(labels), list(series)
    ids = [f"#{i + 1}" for i in range(n)]
    key = [textwrap.fill(f"{i}  {label}", width=96, subsequent_indent="      ")
           for i, label in zip(ids, labels)]
    key_lines = sum(k.count("\n") + 1 for k in key)
    width = max(6.0, 3.2 * len(metrics))
    bars_h = 0.32 * n + 1.2
    key_h = 0.19 * key_lines + 0.3
    fig = plt.figure(figsize=(width, bars_h + key_h))
    grid = fig.add_gridspec(2, max(len(metrics), 1), height_ratios=[bars_h, key_h])
    y = np.arange(n)[::-1]  # #1 on top
    for j, metric in enumerate(metrics):
        ax = fig.add_subplot(grid[0, j])
        means, stds = series[metric]
        ax.barh(y, means, xerr=stds, capsize=3, color=f"C{j % 10}")
        ax.set_yticks(y, ids if j == 0 else [""] * n)
        ax.set_xlabel(metric)
        ax.grid(axis="x", alpha=0.3)
    legend = fig.add_subplot(grid[1, :])
    legend.axis("off")
    legend.text(0.0, 1.0, "\n".join(key), va="top", ha="left", family="monospace",
                fontsize=8, transform=legend.transAxes)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
