"""experiments.plots: every figure is written as a PNG."""

from __future__ import annotations

import json

import numpy as np

from experiments import plots


def _is_png(p):
    return p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_written(tmp_path):
    recs = [{"step": s, "loss": 1.0 / (s + 1), "loss_per_seed": [1.0 / (s + 1)] * 2}
            for s in range(0, 50, 10)]
    (tmp_path / "metrics.jsonl").write_text(
        "\n".join(json.dumps(r) for r in recs) + "\n{cut")
    ps = [
        plots.plot_training_curves({"a": tmp_path / "metrics.jsonl", "b": recs},
                                   tmp_path / "curves.png"),
        plots.plot_histogram({"m1": np.random.default_rng(0).uniform(size=50)},
                             tmp_path / "hist.png"),
        plots.plot_bars(["T1", "T2"], {"BeT": ([0.9, 0.7], [0.01, 0.02])}, tmp_path / "bars.png",
                        reference={"BeT": [0.96, 0.84]}),
        plots.plot_top_sequences({"BeT": [("btls", 5), ("mk", 2), ("", 1)]},
                                 tmp_path / "top.png"),
        plots.plot_sweep(["lr=1e-4", "lr=3e-4"], {"score": ([0.5, 0.6], [0.1, 0.05])},
                         tmp_path / "sw.png"),
    ]
    assert all(p.exists() and _is_png(p) for p in ps)


def test_sweep_plot_keeps_long_labels_readable(tmp_path):
    """Many configurations with long labels: bars named #1..#N, every full label in the key
    under the panels (wrapped, not cut), one panel per metric."""
    from PIL import Image

    labels = [f"train.lr={lr:g}, policy.sampling.denoising_steps={k}, policy.trunk.n_layer=4"
              for lr in (1e-4, 3e-4, 1e-3) for k in (10, 100)]
    series = {"score": ([0.1] * 6, [0.01] * 6), "success": ([0.0] * 6, [0.0] * 6)}
    p = plots.plot_sweep(labels, series, tmp_path / "sweep.png", title="pusht")
    w, h = Image.open(p).size
    assert _is_png(p) and w >= 6 * 110 and h > 6 * 0.32 * 110  # wide and tall enough
