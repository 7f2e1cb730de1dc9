"""wpjax.logs: JSONL rows, TensorBoard events read back, wandb settings, the tqdm bar's rate."""

import io
import time

import numpy as np
import pytest

from wpjax import logs

ROWS = [{"step": 10, "time": 1000.0, "loss": 0.5, "lr": 1e-3, "loss_per_seed": [0.4, 0.6]},
        {"step": 20, "time": 1010.0, "loss": 0.25, "lr": 1e-3, "loss_per_seed": [0.2, 0.3],
         "val_loss": 0.3, "val_loss_per_seed": [0.25, 0.35]}]
CURVES = [{"step": 20, "time": 1011.0, "eval_seconds": 1.5, "success": [0.5, 1.0],
           "final_reward": [[1.0, 3.0], [5.0, 7.0]]}]


def test_tensorboard_events_read_back(tmp_path):
    log = logs.TensorBoardLog.rebuilt(tmp_path / "tb", [3, 8], ROWS, CURVES)
    log.close()
    tb = logs.read_tensorboard_scalars(tmp_path / "tb")
    assert tb["train/loss"] == [(10, 0.5), (20, 0.25)]
    assert tb["train/loss/seed8"] == [(10, pytest.approx(0.6)), (20, pytest.approx(0.3))]
    assert tb["train/val_loss"] == [(20, pytest.approx(0.3))]
    assert tb["eval/success"] == [(20, 0.75)]
    assert tb["eval/final_reward"] == [(20, 4.0)]  # mean over seeds and episodes
    assert tb["eval/final_reward/seed3"] == [(20, 2.0)]
    assert tb["eval/eval_seconds"] == [(20, 1.5)]
    # rebuilt again from fewer rows (a resume from step 10): the old events are gone
    logs.TensorBoardLog.rebuilt(tmp_path / "tb", [3, 8], ROWS[:1]).close()
    assert logs.read_tensorboard_scalars(tmp_path / "tb")["train/loss"] == [(10, 0.5)]


def test_jsonl_rewrite_and_a_cut_line(tmp_path):
    p = tmp_path / "m.jsonl"
    logs.write_jsonl(p, ROWS)
    with open(p, "a") as fh:
        fh.write('{"step": 30, "lo')  # killed mid-line
    assert logs.read_jsonl(p) == ROWS
    assert logs.read_jsonl(tmp_path / "absent.jsonl") == []


def test_wandb_settings(monkeypatch):
    monkeypatch.delenv("WPJAX_WANDB", raising=False)
    assert logs.wandb_settings(None) is None and logs.wandb_settings(False) is None
    assert logs.wandb_settings(True) == {"project": "wpjax"}
    assert logs.wandb_settings({"project": "p", "name": "n"}) == {"project": "p", "name": "n"}
    monkeypatch.setenv("WPJAX_WANDB", "1")
    assert logs.wandb_settings(None) == {"project": "wpjax"}
    monkeypatch.setenv("WPJAX_WANDB", "mine")
    assert logs.wandb_settings(None) == {"project": "mine"}
    assert logs.wandb_settings(False) is None
    monkeypatch.setenv("WPJAX_WANDB", "0")
    assert logs.wandb_settings(None) is None
    with pytest.raises(TypeError, match="wandb must be"):
        logs.wandb_settings("yes")


def test_wandb_asked_but_missing(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "wandb", None)  # not installed
    with pytest.raises(ValueError, match="pip install wandb"):
        logs.WandbLog({"project": "p"}, run_dir=tmp_path, run_id="x", config={}, seeds=[0])


def test_progress_rate_excludes_the_compile_and_the_evaluations(monkeypatch):
    """tqdm's ETA used to count the compile: the rate now counts train chunks only."""
    monkeypatch.delenv("WPJAX_NO_TQDM", raising=False)
    out = io.StringIO()
    p = logs.TrainProgress(100, 0, "pol", file=out)
    p.chunk_start()
    time.sleep(0.4)  # the first chunk: compile + 10 steps
    p.chunk_done(10, 0.4, loss=1.0)
    assert "first chunk (compile + 10 steps) took 0.4 s" in out.getvalue()
    assert p.first_chunk_seconds == pytest.approx(0.4) and p.bar.n == 10
    for _ in range(2):
        p.chunk_start()
        time.sleep(0.05)  # a train chunk
        p.chunk_done(10, 0.05, loss=0.5)
        time.sleep(0.4)  # evaluation and a checkpoint between chunks
    p.chunk_start()
    fmt = p.bar.format_dict
    assert fmt["n"] == 30 and fmt["initial"] == 10
    assert fmt["elapsed"] < 0.3  # 2 x 0.05 s of training, not the 0.4 s compile or pauses
    rate = (fmt["n"] - fmt["initial"]) / fmt["elapsed"]
    assert rate > 20 / 0.3
    p.close()
    assert np.isfinite(rate)
