"""Plots and animations of the library: rollout strips and GIFs of recorded episodes, and the
frequency bands of a sequence (the paper's Figure 1).

Figures use matplotlib's Agg backend (`pyplot`) and are written as files (`save_figure`), so
they work on a machine without a display. A recorded episode is the `states` pytree of
`wpjax.evaluate.Records` (`rollout(record_states=k)`); a `draw(ax, state)` function of the env
(e.g. `envs.pusht.draw`) draws one frame of it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np


def pyplot() -> Any:
    """`matplotlib.pyplot` on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike) -> Path:
    """Lay out `fig`, write it to `path` (parents created; 110 dpi) and close it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    pyplot().close(fig)
    return p


def _frames(states: Any, episode: int) -> tuple[Any, int]:
    """(recorded episode `episode` of `states` as numpy, its number of frames T)."""
    leaves = jax.tree.leaves(states)
    if not leaves or np.ndim(leaves[0]) < 2:
        raise ValueError("states must hold recorded arrays of shape (n_record, T, ...) "
                         "(rollout(record_states=k))")
    n_record, t = np.shape(leaves[0])[:2]
    if not 0 <= episode < n_record:
        raise ValueError(f"episode {episode} was not recorded: states hold episodes 0.."
                         f"{n_record - 1} (record more with rollout(record_states=k))")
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
    plt = pyplot()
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
    return save_figure(fig, path)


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
    try:
        import PIL  # noqa: F401
    except ImportError:
        return None
    from matplotlib.animation import FuncAnimation, PillowWriter

    plt = pyplot()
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
