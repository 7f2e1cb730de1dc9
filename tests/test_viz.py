"""wpjax.viz: rollout strips and GIFs of recorded episodes, with an env's frame drawer."""

from __future__ import annotations

import numpy as np
import pytest

from envs import pusht as P
from wpjax import viz


def _draw(ax, s):
    ax.scatter([s[0]], [0.0])
    ax.set_xlim(-1, 2)


def test_strip_and_gif(tmp_path):
    states = np.linspace(0, 1, 2 * 6).reshape(2, 6, 1)  # (n_record, T, dim)
    p = viz.write_strip(states, _draw, tmp_path / "strip.png", episodes=(0, 1), n_frames=4)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    g = viz.write_gif(states, _draw, tmp_path / "ep.gif", episode=1, fps=5)
    assert g is not None and g.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    with pytest.raises(ValueError, match="episode 2 was not recorded"):
        viz.write_strip(states, _draw, tmp_path / "bad.png", episodes=(2,))
    with pytest.raises(ValueError, match="n_record, T"):
        viz.write_gif(np.zeros(3), _draw, tmp_path / "bad.gif")


def test_pusht_frames_draw_the_state(tmp_path):
    """`envs.pusht.draw` puts the agent where the state says and both T's in the frame."""
    plt = viz.pyplot()
    fig, ax = plt.subplots()
    P.draw(ax, np.array([100.0, 400.0, 300.0, 200.0, 0.5], np.float32))
    circle = [a for a in ax.patches if type(a).__name__ == "Circle"]
    assert len(circle) == 1 and tuple(circle[0].center) == (100.0, 400.0)
    assert len(ax.patches) == 1 + 2 * len(P.T_BOXES)  # goal and block, a polygon per box
    assert ax.get_ylim() == (P.WINDOW, 0.0)  # +y down, as the original's pixels
    plt.close(fig)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        P.draw(ax, np.zeros(4))
    states = np.tile(np.array([100.0, 400.0, 300.0, 200.0, 0.5], np.float32), (1, 3, 1))
    assert viz.write_strip(states, P.draw, tmp_path / "pusht.png", n_frames=2).exists()
