"""experiments.bench.harness: the timer, the train cases and their program, the policy in the
loop and its sampling flags, the rollout throughput."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli
from experiments.bench import eval as bench_eval
from experiments.bench import harness, profile_eval
from experiments.bench import original_env as bench_pusht_original
from experiments.bench import policy as bench_policy
from wpjax import sampling
from wpjax.algos import diffusion
from wpjax.sampling import SamplingOptions


def test_with_conv_impl_touches_only_wavelet_trunks():
    from wpjax.algos import bet

    assert harness.with_conv_impl(bet.quick(), "matmul") == bet.quick()  # MinGPT: no convs
    cfg = harness.with_conv_impl(diffusion.quick_wavelet(), "matmul")
    assert cfg.trunk.conv_impl == "matmul"
    assert cfg == dataclasses.replace(diffusion.quick_wavelet(), trunk=cfg.trunk)


SAMPLING_TOOLS = (bench_eval, profile_eval, bench_pusht_original, bench_policy)


@pytest.mark.parametrize("tool", SAMPLING_TOOLS, ids=lambda m: m.__name__.split(".")[-1])
def test_sampling_flags_reach_the_policy_under_their_field_names(tool):
    """Every benchmark tool that samples a diffusion policy takes the SamplingOptions fields
    under the same flags, and they reach the policy's config; left out, the defaults stay."""
    parser = tool.parser()
    assert cli.sampling_changes(parser.parse_args([])) == {}
    args = parser.parse_args(["--dtype", "bfloat16", "--gelu", "tanh", "--no-truncate",
                              "--no-condition-cache", "--samplers", "ddim-3"])
    assert cli.sampling_changes(args) == {"dtype": "bfloat16", "gelu": "tanh",
                                          "truncate": False, "condition_cache": False}
    assert args.samplers == [("ddim", 3)]
    options = cli.sampling_options(args, sampler="ddim", denoising_steps=3)
    policy, _ = harness.dp_policy("quick", options, params={})
    assert policy.config.sampling == SamplingOptions(
        sampler="ddim", denoising_steps=3, dtype="bfloat16", gelu="tanh", truncate=False,
        condition_cache=False)
    assert harness.sampling_text(harness.sampling_record(options)) == (
        "bfloat16, tanh-gelu, all-tokens, condition-every-step")
    for flag, choices in (("--dtype", sampling.DTYPES), ("--gelu", sampling.GELUS),
                          ("--attn-impl", sampling.ATTN_IMPLS)):
        action = next(a for a in parser._actions if flag in a.option_strings)
        assert tuple(action.choices) == choices
    for gone in ("--precision", "--conv-impl", "--full-horizon", "--dp-dtype", "--quick"):
        with pytest.raises(SystemExit):
            parser.parse_args([gone, "x"] if gone != "--full-horizon" else [gone])


def test_sampling_flags_that_conflict_are_one_line_errors(user_error):
    args = bench_eval.parser().parse_args(["--ddim-eta", "0.5"])
    assert cli.sampling_options(args, sampler="ddim", denoising_steps=2).ddim_eta == 0.5
    with pytest.raises(cli.UsageError, match=r"^--ddim-eta 0.5: ddim_eta=0.5 applies to "
                                             r"sampler='ddim' only"):
        cli.sampling_options(args, sampler="ddpm", denoising_steps=2)
    # the trunk rejects the option: one line from the tool, before anything is timed
    err = user_error(bench_eval.main, ["--preset", "quick", "--trunk", "dp-wavelet",
                                       "--condition-cache", "--n-envs", "2"])
    assert ("--condition-cache (--trunk dp-wavelet, ddim-10): sampling.condition_cache=True "
            "needs a DP-T trunk") in err
    err = user_error(bench_policy.main, ["--preset", "quick", "--samplers", "ddim-1000"])
    assert "sampling.denoising_steps must be in [1, num_train_timesteps=100]" in err


def test_bench_eval_trunk_picks_the_policy_in_the_loop():
    from wpjax.nn import DPWaveletConfig, TDiffConfig

    assert bench_eval.parser().parse_args([]).trunk == "dp-t"
    flag = next(a for a in bench_eval.parser()._actions if a.dest == "trunk")
    assert sorted(flag.choices) == sorted(harness.DP_TRUNKS)  # the flag offers every trunk
    ddim = SamplingOptions(sampler="ddim", denoising_steps=10)
    pol, params = harness.dp_policy("quick", ddim, trunk="dp-wavelet")
    assert isinstance(pol.config.trunk, DPWaveletConfig)
    assert harness.dp_label("dp-wavelet", "quick", params).startswith("DP-Wavelet quick (")
    pol, params = harness.dp_policy("quick", SamplingOptions(sampler="ddpm"))
    assert isinstance(pol.config.trunk, TDiffConfig) and pol.config.sampling.sampler == "ddpm"
    with pytest.raises(ValueError, match="trunk"):
        harness.dp_policy("quick", ddim, params={}, trunk="bet")
    with pytest.raises(ValueError, match="preset must be one of"):
        harness.dp_policy("tiny", ddim, params={})


def test_time_calls_times_repeats_after_a_checked_first_call():
    calls = []

    def fn():
        calls.append(1)
        return jnp.arange(3.0) * len(calls)

    seen = []
    t = harness.time_calls(fn, 3, check=seen.append)
    assert len(calls) == 4 and len(seen) == 1 and seen[0].tolist() == [0.0, 1.0, 2.0]
    assert t["first_s"] > 0 and 0 < t["min_s"] <= t["median_s"]
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        harness.time_calls(fn, 0)
    waited = []
    out, seconds = harness.timed(lambda: 5, wait=waited.append)  # e.g. a torch synchronisation
    assert out == 5 and waited == [5] and seconds >= 0


class _Hold:
    """The Policy attributes a rollout uses: hold still (action 0) in chunks of 2."""

    obs_horizon, action_horizon = 1, 2

    def act(self, params, obs_history, *, key):
        return jnp.zeros((2, 1)) + params


def test_rollout_throughput_counts_every_env_step():
    from experiments.sweep import ToyReach

    out = harness.rollout_throughput(ToyReach(), _Hold(), jnp.float32(0), n_envs=4,
                                     key=jax.random.key(0), n_steps=6, repeats=1)
    assert out["n_envs"] == 4 and out["n_steps"] == 6
    assert out["env_steps_per_s"] == pytest.approx(24 / out["seconds_env_only"])
    assert out["env_steps_per_s_with_policy"] == pytest.approx(24 / out["seconds_with_policy"])
    skipped = harness.rollout_throughput(ToyReach(), _Hold(), jnp.float32(0), n_envs=4,
                                         key=jax.random.key(0), n_steps=6, repeats=1,
                                         env_only=False)
    assert np.isnan(skipped["env_steps_per_s"]) and skipped["env_steps_per_s_with_policy"] > 0
    with pytest.raises(ValueError, match="n_steps and repeats"):
        harness.rollout_throughput(ToyReach(), _Hold(), 0.0, n_envs=4, key=jax.random.key(0),
                                   n_steps=0)
