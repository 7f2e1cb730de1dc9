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
from wpjax.algos import diffusion
from wpjax.lifting import CONV_IMPLS
from wpjax.nn.blocks import ATTN_IMPLS


def test_with_conv_impl_touches_only_wavelet_trunks():
    from wpjax.algos import bet

    assert harness.with_conv_impl(bet.quick(), "matmul") == bet.quick()  # MinGPT: no convs
    cfg = harness.with_conv_impl(diffusion.quick_wavelet(), "matmul")
    assert cfg.trunk.conv_impl == "matmul"
    assert cfg == dataclasses.replace(diffusion.quick_wavelet(), trunk=cfg.trunk)


def test_bench_eval_precision_reaches_the_policy():
    assert bench_eval.parser().parse_args([]).precision is None
    args = bench_eval.parser().parse_args(["--precision", "BF16_BF16_F32"])
    policy, _ = harness.dp_policy(True, "ddim", 10, params={}, precision=args.precision)
    assert policy.config.inference_precision == "BF16_BF16_F32"
    with pytest.raises(ValueError, match="inference_precision"):
        harness.dp_policy(True, "ddim", 10, params={}, precision="fast")


def test_numerics_flags_reach_the_policy():
    assert bench_eval.parser().parse_args([]).dtype is None
    for parser, flag in ((bench_eval.parser(), "--dtype"), (profile_eval.parser(), "--dtype"),
                         (bench_pusht_original.parser(), "--dp-dtype")):
        args = parser.parse_args([flag, "bfloat16"])
        action = next(a for a in parser._actions if a.dest == "dtype")
        assert sorted(action.choices) == sorted(d for d in diffusion.INFERENCE_DTYPES if d)
        policy, _ = harness.dp_policy(True, "ddim", 10, params={}, dtype=args.dtype)
        assert policy.config.inference_dtype == "bfloat16"
    assert cli.numerics_label(None, None) == "matmuls default, float32"
    assert cli.numerics_label("BF16_BF16_F32", "bfloat16") == "matmuls BF16_BF16_F32, bfloat16"
    for parser, flag in ((bench_eval.parser(), "--gelu"), (profile_eval.parser(), "--gelu"),
                         (bench_pusht_original.parser(), "--dp-gelu")):
        args = parser.parse_args([flag, "tanh"])
        policy, _ = harness.dp_policy(True, "ddim", 10, params={}, gelu=args.gelu)
        assert policy.config.inference_gelu == "tanh"
        assert parser.parse_args([]).gelu is None
    assert cli.numerics_label(None, "bfloat16", "tanh") == "matmuls default, bfloat16, tanh GELU"
    for parser, flag in ((bench_eval.parser(), "--conv-impl"),
                         (profile_eval.parser(), "--conv-impl"),
                         (bench_pusht_original.parser(), "--dp-conv-impl")):
        args = parser.parse_args([flag, "conv"])
        action = next(a for a in parser._actions if a.dest == "conv_impl")
        assert sorted(action.choices) == sorted(CONV_IMPLS)
        policy, _ = harness.dp_policy(True, "ddim", 10, params={}, trunk="dp-wavelet",
                                         conv_impl=args.conv_impl)
        assert policy.config.inference_conv_impl == "conv"
        assert parser.parse_args([]).conv_impl is None
    assert (cli.numerics_label(None, "bfloat16", conv_impl="conv")
            == "matmuls default, bfloat16, conv-form convolutions")
    for parser, flag in ((bench_eval.parser(), "--attn-impl"),
                         (profile_eval.parser(), "--attn-impl"),
                         (bench_pusht_original.parser(), "--dp-attn-impl")):
        args = parser.parse_args([flag, "reduce"])
        action = next(a for a in parser._actions if a.dest == "attn_impl")
        assert sorted(action.choices) == sorted(ATTN_IMPLS)
        for trunk in ("dp-t", "dp-wavelet"):
            policy, _ = harness.dp_policy(True, "ddim", 10, params={}, trunk=trunk,
                                             **cli.sampling_numerics(args))
            assert policy.config.inference_attn_impl == "reduce"
        assert parser.parse_args([]).attn_impl is None
    assert (cli.numerics_label(None, "bfloat16", attn_impl="reduce")
            == "matmuls default, bfloat16, reduce-form attention")


def test_bench_eval_trunk_picks_the_policy_in_the_loop():
    from wpjax.nn import DPWaveletConfig, TDiffConfig

    assert bench_eval.parser().parse_args([]).trunk == "dp-t"
    flag = next(a for a in bench_eval.parser()._actions if a.dest == "trunk")
    assert sorted(flag.choices) == sorted(harness.DP_TRUNKS)  # the flag offers every trunk
    pol, params = harness.dp_policy(True, "ddim", 10, trunk="dp-wavelet")
    assert isinstance(pol.config.trunk, DPWaveletConfig)
    assert harness.dp_label("dp-wavelet", True, params).startswith("DP-Wavelet quick (")
    pol, params = harness.dp_policy(True, "ddpm", 100)
    assert isinstance(pol.config.trunk, TDiffConfig) and pol.config.sampler == "ddpm"
    with pytest.raises(ValueError, match="trunk"):
        harness.dp_policy(True, "ddim", 10, params={}, trunk="bet")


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
