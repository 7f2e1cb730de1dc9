"""Plots and animations of the library: rollout strips and GIFs of recorded episodes.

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
