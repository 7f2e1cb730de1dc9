"""experiments.sweep's command line: help with examples and the sweepable names, flags that
only some targets take, one-line errors for bad names, and the kitchen target."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from wpjax import data as wdata


def _kitchen_demos(path):
    """Random episodes of the kitchen's shapes (obs 14, action 3 in [-1, 1])."""
    rng = np.random.default_rng(0)
    n = 80
    ds = wdata.EpisodeDataset.create(rng.normal(size=(n, 14)).astype(np.float32),
                                     rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                                     np.array([40, 80], np.int64))
    wdata.save_npz(path, ds)
    return path


def test_help_has_examples_targets_and_the_sweepable_names(capsys):
    with pytest.raises(SystemExit) as e:
        sweep.main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    for words in ("examples:", "--target kitchen", "sweepable names", "train.<field>",
                  "lr, optimizer", "width, alpha", "policy.sampling.<field>", "docs/cli.md",
                  "seed of the evaluation's env resets", "no progress bar", "--episode-length"):
        assert words in " ".join(out.split()), words
    assert "--methods" not in out  # a sweep trains one --method


@pytest.mark.parametrize("argv,words", [
    (["--grid", "lr=1e-3"], "--grid lr=0.001: sweep axis 'lr': prefix must be one of "
                            "['policy', 'train']; sweepable names: train.<field> with field "
                            "one of steps, batch_size, lr"),
    (["--grid", "train.lrr=1"], "--grid train.lrr=1: config TrainConfig has no field 'lrr'"),
    (["--separate", "policy.depth=2"], "config ToyPolicyConfig has no field 'depth'"),
    (["--grid", "lr"], "argument --grid: sweep axis must look like NAME=v1,v2"),
    (["--method", "diffusion"], "--method: --target toy trains its own MLP policy"),
    (["--target", "kitchen"], "--target kitchen needs --data"),
    (["--target", "kitchen", "--method", "diffusion", "--data", "x.npz"],
     "--method diffusion: --target kitchen takes one of bet, vqbet"),
    (["--target", "pusht", "--data", "x.npz", "--policy-preset", "nope"],
     "--policy-preset nope: wpjax.algos.diffusion has no preset 'nope'; choose from"),
    (["--methods", "bet"], "--methods is retired: a sweep trains one method: --method"),
    (["--eval-steps", "5"], "--eval-steps is retired: now --episode-length"),
    (["--steps", "0"], "argument --steps: must be >= 1, got 0"),
    (["--n-envs", "0"], "argument --n-envs: must be >= 1, got 0"),
    (["--max-seconds", "-1"], "argument --max-seconds: must be a finite number >= 0"),
])
def test_bad_flags_are_one_line_errors_before_any_work(argv, words, user_error, tmp_path):
    err = user_error(sweep.main, [*argv, "--out", str(tmp_path / "run")])
    assert err.startswith("python -m experiments.sweep: error: ") and words in err, err
    assert not (tmp_path / "run").exists()


def test_a_bad_or_misshapen_demo_file_is_one_line_naming_it(user_error, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"\x00" * 32)
    err = user_error(sweep.main, ["--target", "kitchen", "--data", str(bad), "--out",
                                  str(tmp_path / "r")])
    assert f"--data {bad}:" in err
    wrong = tmp_path / "pusht_shaped.npz"
    rng = np.random.default_rng(0)
    wdata.save_npz(wrong, wdata.EpisodeDataset.create(
        rng.normal(size=(10, 20)).astype(np.float32), rng.normal(size=(10, 2)).astype(np.float32),
        np.array([10], np.int64)))
    err = user_error(sweep.main, ["--target", "kitchen", "--data", str(wrong), "--out",
                                  str(tmp_path / "r2")])
    assert "--target kitchen needs obs (N, 14) and action (N, 3), got (10, 20)" in err


def _kitchen_args(tmp_path, *extra):
    data = _kitchen_demos(tmp_path / "kitchen.npz")
    return sweep.parser().parse_args([
        "--target", "kitchen", "--data", str(data), "--seeds", "2", "--steps", "2",
        "--chunks", "1", "--n-envs", "4", "--episode-length", "8", "--no-progress",
        "--policy-preset", "quick", *extra])


def test_kitchen_target_trains_a_bet_and_scores_it_with_the_kitchens_metrics(tmp_path):
    """The kitchen target's program (BeT on envs.kitchen) traced for one point, without
    compiling: its evaluation gives the kitchen's metrics, each one number per point."""
    args = _kitchen_args(tmp_path)
    sweep.check_args(args)
    problem = sweep.build_target(args, {}, None)
    key = jax.random.PRNGKey(0)

    def point(lr):
        s = problem.init({"train.lr": lr}, key)
        s, m = problem.chunk({"train.lr": lr}, s, 2)
        return problem.evaluate({"train.lr": lr}, s, key), m

    ev, m = jax.eval_shape(point, jax.ShapeDtypeStruct((), jnp.float32))
    assert set(ev) == {*sweep.TARGET_METRICS["kitchen"], "length"}
    assert all(v.shape == () for v in ev.values()) and m["loss"].shape == (2,)


@pytest.mark.slow
def test_kitchen_sweep_end_to_end(tmp_path):
    """Two learning rates x 2 seeds of BeT on the kitchen, really run: table, rows, plot."""
    data = _kitchen_demos(tmp_path / "kitchen.npz")
    out = sweep.main(["--target", "kitchen", "--data", str(data), "--seeds", "2", "--steps",
                      "2", "--chunks", "1", "--n-envs", "4", "--episode-length", "8",
                      "--no-progress", "--grid", "train.lr=1e-3,3e-3", "--out",
                      str(tmp_path / "run")])
    rows = out["rows"]
    assert len(rows) == 4 and {r["train.lr"] for r in rows} == {1e-3, 3e-3}
    for r in rows:
        assert 0.0 <= r["T5"] <= r["T1"] <= 1.0 and r["entropy_bits"] >= 0.0
    table = json.loads((tmp_path / "run" / "sweep.json").read_text())
    assert [c for c in table["columns"]] == [*sweep.TARGET_METRICS["kitchen"], "loss"]
    assert (tmp_path / "run" / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
