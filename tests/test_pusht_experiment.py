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


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A finished tiny table of DP-T, 2 seeds: (demo file, run directory)."""
    base = tmp_path_factory.mktemp("pusht")
    data = _demo_file(base / "demos.npz")
    out = base / "run"
    exp.main(["--preset", "tiny", "--seeds", "2", "--methods", "dp_t", "--data", str(data),
              "--out", str(out)])
    return data, out


def _copy(run, tmp_path):
    import shutil

    shutil.copytree(run, tmp_path / "copy")
    return tmp_path / "copy"


def test_tiny_run_writes_tables_plots_bundle_and_parses(tiny_run):
    _, out = tiny_run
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
    assert per_seed["run"]["commit"] and per_seed["budget"].startswith("tiny preset: 4 steps")
    for name in ("training_curves.png", "coverage_histogram.png", "rollouts_dp_t.png",
                 "learning_curves.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "rollout_dp_t.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert json.loads((out / "status.json").read_text())["finished"] is True
    assert "| DP-Transformer |" in (out / "results.md").read_text()
    curves = [json.loads(x) for x in (out / "dp_t" / "curves.jsonl").read_text().splitlines()]
    assert [c["step"] for c in curves] == [2, 4] and len(curves[0]["score"]) == 2
    bundle = out / "bundle" / "pusht-tiny"  # a tiny run's bundle stays in its run directory
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["preset"] == "tiny" and manifest["claims"] == []  # one method: no claim
    assert (bundle / "rollout.gif").is_file() and (bundle / "curves.png").is_file()
    doc = json.loads((out / "dp_t" / "eval.json").read_text())
    settings = doc["fingerprint"]["parts"]["settings"]
    assert (settings["eval_seed"], settings["n_envs"], settings["n_protocol"]) == (0, 4, 2)
    assert settings["sampling"]["sampler"] == "ddim"
    assert settings["sampling"]["denoising_steps"] == 2


def test_resume_with_only_the_evaluation_files_trains_and_evaluates_nothing(tiny_run, tmp_path):
    data, run = tiny_run
    out = _copy(run, tmp_path)
    before = json.loads((out / "results_per_seed.json").read_text())["per_seed"]["dp_t"]
    for p in (out / "dp_t").iterdir():  # as on another machine: no checkpoints
        if p.name not in ("eval.npz", "eval.json"):
            shutil_rm(p)
    exp.main(["--preset", "tiny", "--seeds", "2", "--methods", "dp_t", "--data", str(data),
              "--out", str(out), "--resume"])
    assert not (out / "dp_t" / "metrics.jsonl").exists()  # fit() never ran
    again = json.loads((out / "results_per_seed.json").read_text())["per_seed"]["dp_t"]
    assert again["score"] == before["score"]


def shutil_rm(p):
    import shutil

    shutil.rmtree(p) if p.is_dir() else p.unlink()


def test_other_data_is_refused_and_a_finished_run_is_not_replaced_silently(tiny_run, tmp_path,
                                                                           user_error):
    data, run = tiny_run
    out = _copy(run, tmp_path)
    other = tmp_path / "other.npz"
    ds = wdata.load_npz(data)
    wdata.save_npz(other, wdata.EpisodeDataset.create(ds.obs + 1.0, ds.action,
                                                       ds.episode_ends))
    args = ["--preset", "tiny", "--seeds", "2", "--methods", "dp_t", "--out", str(out)]
    err = user_error(exp.main, [*args, "--data", str(other), "--resume"])
    assert "holds a training run of other settings (dataset.sha256" in err
    assert "choose a new --out, or --restart" in err
    err = user_error(exp.main, [*args, "--data", str(data)])
    assert "holds a run: --resume continues it, --restart replaces it" in err
    err = user_error(exp.main, ["eval", "--run", str(tmp_path / "nothing")])
    assert "not a table run directory" in err


def test_curve_points_and_evaluation_equal_separate_ones_of_the_checkpoints(tiny_run):
    """The curve rows are what the curve program gives on the checkpoints of their steps;
    compiled ahead of time in a background thread (the gpu preset's way), the curve and
    evaluation programs give the run's numbers."""
    import jax

    from wpjax.train import load

    data, out = tiny_run
    early = dataclasses.replace(exp.tiny(), precompile=True)
    spec = exp.build_spec(early, methods=["dp_t"], seeds=[0, 1], dataset=None, n_envs=4,
                          eval_seed=0)
    rows = {r["step"]: r for r in map(json.loads,
                                      (out / "dp_t" / "curves.jsonl").read_text().splitlines())}
    point_of = None
    for step in (2, 4):  # the checkpoints kept at the curve steps
        loaded = load(out / "dp_t", step=step)
        if point_of is None:  # one curve program, as the run built
            like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                                loaded.params)
            point_of = spec.curve(spec.methods[0], like)
        point = point_of(step, loaded.params)
        for k in ("score", "success"):
            np.testing.assert_allclose(point[k], rows[step][k], rtol=0, atol=1e-6)
    evaluation = spec.evaluations[0]
    evaluation.prepare(spec.methods[0], like)  # compiles in the background
    got = evaluation.run(spec.methods[0], loaded.params)
    with np.load(out / "dp_t" / "eval.npz") as saved:
        for k in ("max_reward", "rollout_success", "score", "protocol_score"):
            np.testing.assert_allclose(got[k], saved[k], rtol=0, atol=1e-6)


def test_eval_command_evaluates_the_checkpoints_without_touching_the_run(tiny_run):
    _, out = tiny_run
    before = {p: p.read_bytes() for p in out.glob("*.json")}
    before.update({p: p.read_bytes() for p in (out / "dp_t").glob("eval.*")})
    exp.main(["eval", "--run", str(out), "--n-envs", "3", "--eval-seed", "5"])
    (folder,) = (out / "evals").iterdir()
    table = json.loads((folder / "results.json").read_text())
    assert "score (3 starts)" in table["columns"]
    doc = json.loads((folder / "dp_t" / "eval.json").read_text())
    assert doc["fingerprint"]["parts"]["settings"]["eval_seed"] == 5
    assert (folder / "bundle" / "pusht-tiny" / "manifest.json").is_file()
    assert {p: p.read_bytes() for p in before} == before  # the run's own files as they were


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
    assert exp._sampler_name(exp.tiny()) == "ddim-2"
    assert exp._sampler_name(preset) == "ddpm-3 bfloat16 reduce-attention"


def test_gelu_flag_reaches_both_diffusion_trunks():
    preset = _preset("--gelu", "tanh")
    for name in ("dp_t", "dp_wavelet"):
        cfg = preset.policy_config(name)
        assert exp._eval_policy(cfg, preset).config.sampling.gelu == "tanh"
        assert exp._sampler_name(preset, cfg) == "ddim-2 tanh-gelu"
        assert exp._sampler_name(exp.tiny(), cfg) == "ddim-2"


def test_protocol_starts_are_the_original_seeds():
    starts = np.asarray(exp.protocol_starts(3))
    from envs import pusht

    for i in range(3):
        np.testing.assert_allclose(starts[i], pusht.original_seed_state(100_000 + i))


def _curve_points(preset):
    return preset.train.steps // preset.curve_every + (preset.train.steps % preset.curve_every != 0)


def test_gpu_preset_trains_the_papers_methods_for_equal_steps_with_a_scaled_schedule():
    from wpjax.algos import diffusion
    from wpjax.train import TrainConfig, make_optimizer

    g = exp.gpu()
    assert g.policy_config("dp_t") == diffusion.pusht()
    assert g.policy_config("dp_wavelet") == diffusion.pusht_wavelet()
    paper = TrainConfig.dp_pusht(steps=exp.GPU_STEPS)
    optimiser = ("batch_size", "lr", "optimizer", "betas", "eps", "weight_decay", "cosine",
                 "grad_clip", "ema", "ema_power", "ema_max", "val_fraction")
    assert all(getattr(g.train, k) == getattr(paper, k) for k in optimiser)
    assert g.train.steps == exp.GPU_STEPS and g.train.warmup == 900  # 1000, at most steps/10
    _, schedule = make_optimizer(g.train)
    assert float(schedule(g.train.warmup)) == pytest.approx(g.train.lr)
    assert float(schedule(g.train.steps)) == pytest.approx(0.0, abs=1e-9)  # cosine ends there
    assert g.eval_sampling == SamplingOptions(sampler="ddpm", denoising_steps=100)
    assert (g.n_eval_envs, g.n_protocol, g.curve_sampler) == (1000, 50, ("ddim", 10))
    assert g.original_env and g.precompile and g.n_demos == 200
    short = exp.gpu(2000)  # one number changes the length, the schedule follows
    assert short.train.steps == 2000 and short.train.warmup == 200
    assert short.curve_every == 500
    spec = exp.build_spec(g, methods=["dp_t", "dp_wavelet"], seeds=[0, 1, 2], dataset=None,
                          n_envs=g.n_eval_envs, eval_seed=0)
    assert {m.train.steps for m in spec.methods} == {exp.GPU_STEPS}
    assert [e.name for e in spec.evaluations] == ["eval", "original"]
    assert spec.budget_label.startswith("gpu preset: 9000 steps, 3 seeds, 1000 + 50 rollouts")


def test_table_presets_fit_their_budgets_as_their_docstrings_say():
    for preset, minutes in ((exp.gpu(), 25), (exp.cpu(), 90)):
        keys = [m for m, _ in preset.policies]
        k = _curve_points(preset)
        total = preset.budget.total_seconds(preset.train.steps, k, keys)
        assert total <= minutes * 60, preset.name
        assert preset.budget.curve_share(preset.train.steps, k, keys) <= 0.10, preset.name
        doc = " ".join((exp.gpu if preset.name == "gpu" else exp.cpu).__doc__.split())
        assert f"{total:g} s = {total / 60:.1f} min" in doc, preset.name
        for m in keys:
            assert f"{preset.budget.methods[m].seconds(preset.train.steps, k):g} s" in doc
    c = exp.cpu()
    assert c.policies == exp.quick().policies  # the quick preset's trunks
    assert {c.train.steps} == {exp.CPU_STEPS} and c.n_eval_envs >= 500
    assert exp.budget_label(c, 3, c.n_eval_envs).endswith("; reduced budget")


def test_bundle_of_quick_runs_never_goes_into_the_repository_results():
    from experiments import protocol

    args = exp.parser().parse_args(["--preset", "quick", "--bundle", str(protocol.REPO_RESULTS)])
    with pytest.raises(protocol.ProtocolError, match="only the table presets"):
        protocol.check_bundle_dir(args.bundle, args.preset)
    assert protocol.check_bundle_dir(None, "gpu") == protocol.REPO_RESULTS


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
