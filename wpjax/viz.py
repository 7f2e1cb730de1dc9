"""Plots and animations of the library."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def plot_bands(
    signal: Any,
    bands: Any,
    *,
    channels: Sequence[int] | None = None,
    channel_names: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
    rows: bool = False,
    title: str | None = None,
    path: str | Path | None = None,
):
    """The paper's Figure 1: a sequence (blue) and its frequency bands (red to orange).

    `signal` is one sequence (T, C), e.g. an episode's actions; `bands` (B, T, C) are its
    per-band reconstructions from `wpjax.lifting.mra` (finest detail first, the
    approximation last), labelled ``f-1`` (finest) to ``f-B`` (coarsest) unless `labels`
    says otherwise; ``lifting.mra(a, "haar", levels=3)`` gives the figure's four bands.
    One column of panels per channel in `channels` (default: every channel, at most 8),
    titled by `channel_names`. ``rows=False`` draws the sequence and every band in one
    panel per channel, as the figure does; ``rows=True`` gives the sequence and each band a
    panel of its own (one row each, with its own y scale). Saves to `path` when given
    (format from its suffix) and returns the `matplotlib.figure.Figure`.
    """
    from matplotlib.colors import LinearSegmentedColormap
    from matplotlib.figure import Figure

    x, b = np.asarray(signal), np.asarray(bands)
    if x.ndim != 2:
        raise ValueError(f"signal must have shape (time, channels), got {x.shape}")
    if b.ndim != 3 or b.shape[1:] != x.shape or b.shape[0] < 1:
        raise ValueError(
            f"bands must have shape (bands, time, channels) = (B, {x.shape[0]}, {x.shape[1]}) "
            f"like signal {x.shape} (from wpjax.lifting.mra of it), got {b.shape}"
        )
    n_bands, _, n_channels = b.shape
    if channels is None:
        channels = list(range(min(n_channels, 8)))
    channels = [int(c) for c in channels]
    if not channels or any(not 0 <= c < n_channels for c in channels):
        raise ValueError(f"channels must be indices in [0, {n_channels}), got {channels}")
    if channel_names is not None and len(channel_names) != len(channels):
        raise ValueError(
            f"channel_names must name the {len(channels)} plotted channels, got "
            f"{len(channel_names)}"
        )
    labels = [f"f-{i + 1}" for i in range(n_bands)] if labels is None else list(labels)
    if len(labels) != n_bands:
        raise ValueError(f"labels must name the {n_bands} bands, got {len(labels)}")
    red_to_orange = LinearSegmentedColormap.from_list("red_orange", ["#d62728", "#ff9f1a"])
    colors = [red_to_orange(i / max(n_bands - 1, 1)) for i in range(n_bands)]
    n_rows = 1 + n_bands if rows else 1
    fig = Figure(figsize=(4.2 * len(channels), (1.3 * n_rows + 0.9) if rows else 3.2),
                 layout="constrained")
    axes = fig.subplots(n_rows, len(channels), squeeze=False, sharex=True)
    steps = np.arange(x.shape[0])
    for col, c in enumerate(channels):
        top = axes[0, col]
        top.plot(steps, x[:, c], color="#1f77b4", lw=1.6, label="sequence")
        for i in range(n_bands):
            ax = axes[1 + i, col] if rows else top
            ax.plot(steps, b[i, :, c], color=colors[i], lw=1.0, label=labels[i])
            if rows:
                ax.set_ylabel(labels[i], rotation=0, ha="right", va="center")
        name = channel_names[col] if channel_names is not None else f"channel {c}"
        top.set_title(name)
        axes[-1, col].set_xlabel("step")
    handles, names = [], []
    for ax in axes[:, 0]:
        for h, n in zip(*ax.get_legend_handles_labels()):
            handles.append(h)
            names.append(n)
    fig.legend(handles, names, loc="outside right center", frameon=False)
    if title is not None:
        fig.suptitle(title)
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
