"""experiments.pusht end to end at a seconds scale: train, evaluate, and outputs that parse."""

import csv
import dataclasses
import json

import numpy as np
import pytest

from experiments import pusht as exp
from wpjax import data as wdata
from wpjax.sampling import SamplingOptions


def _demo_file(path):
    """A small dataset of Push-T shapes (obs 20, action 2) so the test skips the expert."""
    rng = np.random.default_rng(0)
    n = 60
    ds = wdata.EpisodeDataset.create(
        rng.uniform(0, 512, (n, 20)).astype(np.float32),
        rng.uniform(0, 512, (n, 2)).astype(np.float32),
        np.array([30, 60], np.int64),
    )
    wdata.save_npz(path, ds)
    return path


def test_tiny_run_writes_tables_plots_and_parses(tmp_path):
    data = _demo_file(tmp_path / "demos.npz")
    out = tmp_path / "run"
    exp.main(["--preset", "tiny", "--seeds", "2", "--methods", "dp_t", "--data", str(data),
              "--out", str(out)])
    table = json.loads((out / "results.json").read_text())
    rows = {r["method"]: r for r in table["rows"]}
    assert "DP-Transformer" in rows and rows["DP-Transformer (paper, reference)"]["reference"]
    cells = rows["DP-Transformer"]["cells"]
    score = cells["score (4 starts)"]
    assert score["n"] == 2 and 0.0 <= score["mean"] <= 1.0
    assert 0.0 <= cells["success (2 protocol starts)"]["mean"] <= 1.0
    with open(out / "results.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 2  # the measured row and its paper reference
    per_seed = json.loads((out / "results_per_seed.json").read_text())
    assert len(per_seed["per_seed"]["dp_t"]["score"]) == 2
    assert per_seed["run"]["commit"]
    for name in ("training_curves.png", "coverage_histogram.png", "rollouts_dp_t.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "rollout_dp_t.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert json.loads((out / "status.json").read_text())["finished"] is True
    assert "| DP-Transformer |" in (out / "results.md").read_text()

    # --resume with only eval.npz left (checkpoints gone, as on another machine): no training,
    # no evaluation, the same table.
    import shutil

    for p in (out / "dp_t").iterdir():
        if p.name != "eval.npz":
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    exp.main(["--preset", "tiny", "--seeds", "2", "--methods", "dp_t", "--data", str(data),
              "--out", str(out), "--resume"])
    assert not (out / "dp_t" / "metrics.jsonl").exists()  # fit() never ran
    again = json.loads((out / "results_per_seed.json").read_text())["per_seed"]["dp_t"]
    assert again["score"] == per_seed["per_seed"]["dp_t"]["score"]
    # other settings (here: more steps) do not reuse it
    assert exp.load_eval(out / "dp_t" / "eval.npz", n_envs=4, seeds=[0, 1], steps=5,
                         sampler="ddim-2") is None
    assert exp.load_eval(out / "dp_t" / "eval.npz", n_envs=4, seeds=[0, 1], steps=4,
                         sampler="ddim-2") is not None
    # nor does an evaluation in another dtype (--dtype): its sampler key differs
    bf16 = dataclasses.replace(
        exp.tiny(), eval_sampling=exp.tiny().eval_sampling.replace(dtype="bfloat16"))
    assert exp._sampler_name(bf16) == "ddim-2 bfloat16"
    assert exp.load_eval(out / "dp_t" / "eval.npz", n_envs=4, seeds=[0, 1], steps=4,
                         sampler=exp._sampler_name(bf16)) is None


def _preset(*argv):
    return exp.preset_from_args(exp.parser().parse_args(["--preset", "tiny", *argv]))


def test_sampling_flags_reach_the_evaluated_policy():
    """--sampler, --dtype, --gelu, ... set the evaluation's SamplingOptions under their own
    names; the preset's stay where a flag is left out."""
    assert _preset().eval_sampling == exp.tiny().eval_sampling == SamplingOptions(
        sampler="ddim", denoising_steps=2)
    preset = _preset("--dtype", "bfloat16", "--sampler", "ddpm-3", "--attn-impl", "reduce")
    assert preset.eval_sampling == SamplingOptions(sampler="ddpm", denoising_steps=3,
                                                   dtype="bfloat16", attn_impl="reduce")
    policy = exp._eval_policy(preset.policy_config("dp_t"), preset)
    assert policy.config.sampling == preset.eval_sampling
    assert exp._sampler_name(exp.tiny()) == "ddim-2"  # float32 keeps the old eval.npz key
    assert exp._sampler_name(preset) == "ddpm-3 bfloat16 reduce-attention"


def test_gelu_flag_reaches_both_diffusion_trunks():
    preset = _preset("--gelu", "tanh")
    for name in ("dp_t", "dp_wavelet"):
        cfg = preset.policy_config(name)
        assert exp._eval_policy(cfg, preset).config.sampling.gelu == "tanh"
        assert exp._sampler_name(preset, cfg) == "ddim-2 tanh-gelu"  # its own eval.npz key
        assert exp._sampler_name(exp.tiny(), cfg) == "ddim-2"


def test_protocol_starts_are_the_original_seeds():
    starts = np.asarray(exp.protocol_starts(3))
    from envs import pusht

    for i in range(3):
        np.testing.assert_allclose(starts[i], pusht.original_seed_state(100_000 + i))


@pytest.mark.parametrize("argv,words", [
    (["--n-envs", "0"], "argument --n-envs: must be >= 1, got 0"),
    (["--n-envs", "-1"], "argument --n-envs: must be >= 1, got -1"),
    (["--steps", "0"], "argument --steps: must be >= 1, got 0"),
    (["--n-demos", "0"], "argument --n-demos: must be >= 1, got 0"),
    (["--max-seconds", "-1"], "argument --max-seconds: must be a finite number >= 0"),
    (["--seeds", "0"], "argument --seeds: must be >= 1"),
    (["--eval-seed", "x"], "argument --eval-seed: must be an integer >= 0, got 'x'"),
    (["--methods", "dp_t,nope"], "argument --methods: unknown 'nope'; choose from dp_t"),
    (["--sampler", "euler-10"], "argument --sampler: a sampler looks like ddim-10"),
    (["--dtype", "float16"], "argument --dtype: invalid choice"),
    (["--eval-dtype", "bfloat16"], "--eval-dtype is retired: now --dtype (CHANGELOG.md)"),
    (["--sampler", "ddpm-100", "--ddim-eta", "0.5"],
     "--sampler ddpm-100 --ddim-eta 0.5: ddim_eta=0.5 applies to sampler='ddim' only"),
    (["--condition-cache"], "--condition-cache: sampling.condition_cache=True needs a DP-T"),
    (["--sampler", "ddim-101"], "sampling.denoising_steps must be in [1, num_train_timesteps"),
])
def test_bad_flags_are_one_line_errors_before_any_work(argv, words, user_error, tmp_path):
    err = user_error(exp.main, ["--preset", "tiny", "--out", str(tmp_path / "run"), *argv])
    assert err.startswith("python -m experiments.pusht: error: ") and words in err
    assert not (tmp_path / "run").exists()  # refused before the run directory


def test_bad_demo_files_are_one_line_errors_naming_the_file(user_error, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    run = ["--preset", "tiny", "--out", str(tmp_path / "run")]
    err = user_error(exp.main, [*run, "--data", str(garbage)])
    assert f"--data {garbage}:" in err and "collect" in err
    err = user_error(exp.main, [*run, "--zarr", str(tmp_path / "missing.zarr")])
    assert f"--zarr {tmp_path / 'missing.zarr'}:" in err
    few = _demo_file(tmp_path / "two.npz")  # 2 episodes, the tiny preset asks for 2: fine
    err = user_error(exp.main, [*run, "--n-demos", "5", "--data", str(few)])
    assert "holds 2 demos, fewer than the 5 asked for" in err
    err = user_error(exp.main, ["collect", "--preset", "tiny", "--data", str(few)])
    assert f"--data {few} exists; choose another --data" in err
