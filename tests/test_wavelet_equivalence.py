"""The stacked, scanned wavelet trunks compute what the first per-level implementation did.

The reference is that implementation, frozen in `tests/wavelet_reference.py`: its parameters
(a real tree of the per-level layout) go through `convert_params`, and the trunks of today
must give the same outputs, wavelet streams and gradients (to float rounding), for every kind
of every part, under vmap over seeds too. Dropout masks come from one key per call
(`wpjax.nn.dropout`), drawn the same way whether levels are scanned or unrolled.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import wavelet_reference as ref
from jax.extend.random import threefry_2x32

from wpjax.losses import wavelet_losses
from wpjax.nn import DPWavelet, DPWaveletConfig, WaveletConfig, WaveletNet
from wpjax.nn.dropout import DropoutStream, apply_dropout, threefry2x32
from wpjax.nn.wavelet import convert_params
from wpjax.trees import param_count

KEY = jax.random.key(0)
IN_DIM, OBS_DIM, ACT_DIM = 5, 6, 3
TOL = dict(rtol=1e-5, atol=2e-6)

# each variant takes a different path through the code: levels and P/U layers unrolled
# (the quick presets: 2 levels of 2 layers) or scanned (3 of 3), levels of different depths,
# fixed lifting, and every kind of every part
VARIANTS = {
    "default": {},
    "scanned": {"n_levels": 3, "lifting_depth": 3, "splitter": "conv", "converter": "attention",
                "attn_impl": "reduce"},
    "exponential_mlp": {"dilation_schedule": "exponential", "splitter": "mlp",
                        "converter": "identity", "fuser": "cross"},
    "haar_identity_mean": {"n_levels": 3, "lifting": "haar", "splitter": "identity",
                           "fuser": "mean"},
    "db2_exponential": {"lifting": "db2", "dilation_schedule": "exponential"},
    "noncausal": {"causal": False},
}


def _trunk(kind: str, **kw):
    """(model, example args) of a tiny WaveletNet or DP-Wavelet (`n_levels` for both)."""
    rng = np.random.default_rng(0)
    if kind == "bet":
        model = WaveletNet(WaveletConfig.quick(**kw))
        return model, (jnp.asarray(rng.normal(size=(2, 8, IN_DIM)), jnp.float32),)
    model = DPWavelet(DPWaveletConfig.quick(action_dim=ACT_DIM, obs_dim=OBS_DIM, **kw))
    return model, (jnp.asarray(rng.normal(size=(2, 8, ACT_DIM)), jnp.float32), jnp.array([3, 40]),
                   jnp.asarray(rng.normal(size=(2, 2, OBS_DIM)), jnp.float32))


def _old_params(model, args, seed: int = 0):
    """A real tree of the per-level layout (the reference trunk's, from its init) with every
    leaf drawn at random: no parameter sits at a constant init where it would not matter."""
    shapes = jax.eval_shape(ref.reference_for(model).init, KEY, *args)
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda s: jnp.asarray(0.3 * rng.normal(size=s.shape), s.dtype), shapes)


def _loss_and_outputs(apply):
    def f(params, args):
        out, aux = apply(params, *args)
        la, ld = wavelet_losses(aux)
        return jnp.mean(out**2) + 0.1 * la + 0.1 * ld, (out, aux)

    return jax.jit(jax.value_and_grad(f, has_aux=True))


def _close(got, want):
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, **TOL)


# BeT and DP trunks differ in their blocks (GPT / cross-attention blocks against decoder
# layers and the memory fuser): both run causal and non-causal, learned and fixed lifting,
# both fusers; the scanned variant of each also runs vmapped below. The default suite runs
# every code path once; `-m slow` adds the BeT trunk's remaining variants.
_SLOW = pytest.mark.slow
CASES = [("bet", "default"), ("bet", "scanned"),
         pytest.param("bet", "db2_exponential", marks=_SLOW),
         pytest.param("bet", "haar_identity_mean", marks=_SLOW),
         pytest.param("bet", "noncausal", marks=_SLOW), ("dp", "default"),
         ("dp", "exponential_mlp"), ("dp", "haar_identity_mean"), ("dp", "noncausal")]


@pytest.mark.parametrize(("kind", "variant"), CASES)
def test_same_function_and_gradients_as_the_per_level_implementation(kind, variant):
    kw = dict(VARIANTS[variant])
    model, args = _trunk(kind, **kw)
    old = _old_params(model, args)
    new = convert_params(old)
    shapes = lambda t: jax.tree.map(jnp.shape, t)
    assert shapes(new) == shapes(jax.eval_shape(model.init, KEY, *args))  # tree and sizes
    (loss, outs), grads = _loss_and_outputs(model.apply)(new, args)
    (loss_r, outs_r), grads_r = _loss_and_outputs(ref.reference_for(model).apply)(old, args)
    _close(outs, outs_r)
    np.testing.assert_allclose(loss, loss_r, **TOL)
    _close(grads, convert_params(grads_r))


@pytest.mark.parametrize("kind", [pytest.param("bet", marks=_SLOW), "dp"])
def test_same_function_vmapped_over_seeds(kind):
    """Three seeds' trees stacked as `wpjax.train` stacks them: convert with batch_dims=1 and
    vmap the (scanned) trunk; every seed gets its own reference output and gradient."""
    model, args = _trunk(kind, **VARIANTS["scanned"])
    olds = [_old_params(model, args, seed) for seed in range(3)]
    new = convert_params(jax.tree.map(lambda *xs: jnp.stack(xs), *olds), batch_dims=1)
    fn = _loss_and_outputs(model.apply)
    (_, (out, _)), grads = jax.jit(jax.vmap(fn, in_axes=(0, None)))(new, args)
    ref_fn = _loss_and_outputs(ref.reference_for(model).apply)
    for s, old in enumerate(olds):
        (_, (out_r, _)), grads_r = ref_fn(old, args)
        np.testing.assert_allclose(out[s], out_r, **TOL)
        _close(jax.tree.map(lambda g, s=s: g[s], grads), convert_params(grads_r))


def test_unrolled_and_scanned_agree_with_dropout():
    """`unroll` changes the program, not the function: with dropout on, the same outputs
    (the same masks from the same key); the masks change with the key."""
    model, args = _trunk("bet", n_levels=3, lifting_depth=3, splitter="identity",
                         converter="mlp", fuser="mean")  # small, and scanned
    unrolled = WaveletNet(dataclasses.replace(model.config, unroll=True))
    params = convert_params(_old_params(model, args))

    def run(m):
        return jax.jit(lambda k: m.apply(params, *args, deterministic=False,
                                         rngs={"dropout": k}))

    a, b = run(model)(jax.random.key(1)), run(unrolled)(jax.random.key(1))
    _close(b, a)
    assert float(jnp.abs(run(model)(jax.random.key(2))[0] - a[0]).max()) > 1e-4
    assert float(jnp.abs(model.apply(params, *args)[0] - a[0]).max()) > 1e-4


def test_convert_params_walks_states_and_rejects_bad_trees():
    model, args = _trunk("dp")
    old = _old_params(model, args)
    new = convert_params(old)
    assert jax.tree.structure(convert_params(new)) == jax.tree.structure(new)  # no-op
    assert param_count(new) == param_count(old)
    moments = {"mu": old["params"], "count": jnp.zeros(())}
    state = (moments, [old["params"]])
    got = convert_params(state)
    assert jax.tree.structure(got[0]["mu"]) == jax.tree.structure(new["params"])
    assert jax.tree.structure(got[1][0]) == jax.tree.structure(new["params"])
    with pytest.raises(ValueError, match="convert_params"):
        model.apply(old, *args)  # the old layout, unconverted
    bad = dict(old["params"]["core"])
    bad["splitter_5"] = bad.pop("splitter_1")
    with pytest.raises(ValueError, match="levels must be 0..n-1"):
        convert_params({"core": bad})


def test_program_size_does_not_grow_with_levels():
    """Levels of one dilation run as one scanned block: DP-Wavelet's lowered program with 6
    levels of 4 layers has as many matmuls as with 3 levels of 3 (unrolled: over 2x as
    many)."""
    def dots(**kw) -> int:
        model, args = _trunk("dp", **kw)
        params = jax.eval_shape(model.init, KEY, *args)
        return jax.jit(model.apply).lower(params, *args).as_text().count("dot_general")

    small, big = dict(n_levels=3, lifting_depth=3), dict(n_levels=6, lifting_depth=4)
    assert dots(**big) == dots(**small)
    assert dots(**big, unroll=True) > 2 * dots(**small, unroll=True)


# ---------------------------------------------------------------------------------------------
# Dropout streams


def test_threefry_and_stream_words_are_jax_random_bits():
    k = jax.random.key(7)
    x = jax.random.bits(jax.random.key(1), (2, 100))
    want = threefry_2x32(jax.random.key_data(k), x.reshape(-1)).reshape(2, 100)
    kd = jax.random.key_data(k)
    np.testing.assert_array_equal(np.stack(threefry2x32(kd[0], kd[1], x[0], x[1])), want)
    s = DropoutStream(k)  # group 0 = counters 0, 1, ...: the words of jax.random.bits
    got = jnp.concatenate([s.words((300,)), s.words((4, 50)).reshape(-1)])
    np.testing.assert_array_equal(got, jax.random.bits(k, (500,)))
    other = DropoutStream(jax.random.key_data(k), group=jnp.int32(3)).words((500,))
    assert float(jnp.mean(other == got)) < 0.01  # another group, other words


def test_stream_dropout_rate_scaling_and_errors():
    x = jnp.ones((200, 100))
    s = DropoutStream(jax.random.key(0))
    y = s.drop(x, 0.25)
    kept = np.asarray(y != 0)
    assert abs(kept.mean() - 0.75) < 0.01  # 20,000 draws: 5 standard deviations
    np.testing.assert_allclose(np.asarray(y)[kept], 1 / 0.75, rtol=1e-6)
    assert s.drop(x, 0.0) is x and s.offset == x.size  # rate 0 draws no words
    layer = nn.Dropout(0.5)
    assert apply_dropout(layer, x, deterministic=True, stream=s) is x
    twin = DropoutStream(jax.random.key(0))
    twin.words(x.shape)  # at the offset `s` has reached
    np.testing.assert_array_equal(apply_dropout(layer, x, deterministic=False, stream=s),
                                  twin.drop(x, 0.5))
    with pytest.raises(ValueError, match=r"rate must be in \[0, 1\)"):
        s.drop(x, 1.0)
    with pytest.raises(ValueError, match="threefry key"):
        DropoutStream(jnp.zeros((4,), jnp.uint32))
