"""Trunks in wpjax.nn: shapes, exact causality by perturbation, masks, params, grads, jit."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.losses import wavelet_losses
from wpjax.nn import (
    DPWavelet,
    DPWaveletConfig,
    MinGPT,
    MinGPTConfig,
    TDiffConfig,
    TransformerForDiffusion,
    WaveletAux,
    WaveletConfig,
    WaveletNet,
)
from wpjax.nn.blocks import (
    ATTN_IMPLS,
    MultiHeadAttention,
    causal_mask,
    lifting_depth,
    memory_mask,
    reduce_attention,
)
from wpjax.nn.tdiff import sinusoidal_embedding
from wpjax.trees import param_count

KEY = jax.random.key(0)
IN_DIM = 5
OBS_DIM, ACT_DIM = 6, 3


def _tiny_wavelet(**kw) -> WaveletConfig:
    return WaveletConfig.quick(**kw)


def _tiny_dp(**kw) -> DPWaveletConfig:
    return DPWaveletConfig.quick(action_dim=ACT_DIM, obs_dim=OBS_DIM, **kw)


def _tiny_tdiff(**kw) -> TDiffConfig:
    return TDiffConfig.quick(action_dim=ACT_DIM, obs_dim=OBS_DIM, **kw)


def _seq_trunk(model, t):
    """(apply(x) -> (out, aux), x) for a BeT-style trunk."""
    x = jax.random.normal(KEY, (1, t, IN_DIM))
    variables = model.init(KEY, x)
    return (lambda x_: model.apply(variables, x_)), x


def _diff_trunk(model, cfg):
    """(apply(sample) -> (out, aux), sample) for a diffusion trunk with fixed t and cond."""
    k1, k2 = jax.random.split(KEY)
    sample = jax.random.normal(k1, (1, cfg.horizon, cfg.action_dim))
    cond = jax.random.normal(k2, (1, cfg.n_obs_steps, cfg.obs_dim))
    variables = model.init(KEY, sample, jnp.zeros((1,)), cond)

    def f(s):
        b = s.shape[0]
        conds = jnp.broadcast_to(cond, (b,) + cond.shape[1:])
        return model.apply(variables, s, jnp.full((b,), 7), conds)

    return f, sample


def _max_past_change(apply, x) -> float:
    """Largest change of outputs (and aux streams) at steps <= t when inputs > t are perturbed.

    One batched call: batch row i perturbs steps > i (by +5 and noise), so rows compare to the
    unperturbed row on [0, i].
    """
    t = x.shape[1]
    noise = 5.0 + jax.random.normal(jax.random.key(1), (t,) + x.shape[1:])
    after = (jnp.arange(t)[None, :] > jnp.arange(t)[:, None])[:, :, None]  # (row, time, 1)
    xs = jnp.concatenate([x, x + jnp.where(after, noise, 0.0)], axis=0)
    out, aux = apply(xs)
    worst = 0.0
    for y in (out, *aux.details, *aux.approx):
        base, pert = y[:1], y[1:]
        past = ~after  # steps <= row index
        diff = jnp.where(past, jnp.abs(pert - base), 0.0)
        worst = max(worst, float(diff.max()))
    return worst


# ---------------------------------------------------------------------------------------------
# Shapes and interface


def test_mingpt_shapes_and_empty_aux():
    cfg = MinGPTConfig.quick()
    model = MinGPT(cfg)
    x = jnp.ones((2, cfg.block_size, IN_DIM))
    out, aux = model.apply(model.init(KEY, x), x)
    assert out.shape == (2, cfg.block_size, cfg.out_dim)
    assert aux == WaveletAux((), ())
    assert [float(v) for v in wavelet_losses(aux)] == [0.0, 0.0]


def test_wavelet_shapes_and_aux_streams():
    cfg = _tiny_wavelet(n_levels=3)
    model = WaveletNet(cfg)
    x = jnp.ones((2, 6, IN_DIM))  # shorter than block_size is fine
    out, aux = model.apply(model.init(KEY, x), x)
    assert out.shape == (2, 6, cfg.out_dim)
    assert len(aux.details) == 3 and len(aux.approx) == 4
    assert all(a.shape == (2, 6, cfg.n_embd) for a in aux.details + aux.approx)


def test_tdiff_shapes_and_scalar_timestep():
    cfg = _tiny_tdiff()
    model = TransformerForDiffusion(cfg)
    s = jnp.ones((2, cfg.horizon, ACT_DIM))
    c = jnp.ones((2, cfg.n_obs_steps, OBS_DIM))
    v = model.init(KEY, s, jnp.zeros((2,)), c)
    out, aux = model.apply(v, s, jnp.array([1, 2]), c)
    assert out.shape == (2, cfg.horizon, ACT_DIM) and aux == WaveletAux()
    out2, _ = model.apply(v, s, 3, c)  # scalar broadcast, as DP
    out3, _ = model.apply(v, s, jnp.array([3.0, 3.0]), c)
    np.testing.assert_allclose(out2, out3, atol=1e-6)


def test_tdiff_condition_key_values_give_the_same_output():
    """The observations' cross-attention keys and values, computed once, replace `cond`: the
    same epsilon at any step (scalar or per-sample), in float32 and bf16; misuse is an error."""
    cfg = _tiny_tdiff()
    model = TransformerForDiffusion(cfg)
    k1, k2, k3 = jax.random.split(KEY, 3)
    s = jax.random.normal(k1, (3, cfg.horizon, ACT_DIM))
    c = jax.random.normal(k2, (3, cfg.n_obs_steps, OBS_DIM))
    v = model.init(KEY, s, jnp.zeros((3,)), c)
    v = jax.tree.map(lambda p: p + 0.05 * jax.random.normal(k3, p.shape), v)  # no zero biases
    kv = model.apply(v, c, method=TransformerForDiffusion.condition_key_values)
    hs = cfg.n_emb // cfg.n_head
    assert len(kv) == cfg.n_layer
    assert all(a.shape == (3, cfg.n_obs_steps, cfg.n_head, hs) for pair in kv for a in pair)
    call = jax.jit(lambda s, t, kv: model.apply(v, s, t, None, cond_kv=kv)[0])
    for t in (jnp.array(7), jnp.array([0, 5, 99])):
        want = model.apply(v, s, t, c)[0]
        np.testing.assert_allclose(call(s, t, kv), want, rtol=1e-5, atol=1e-6)
    vb = jax.tree.map(lambda p: p.astype(jnp.bfloat16), v)
    kvb = model.apply(vb, c.astype(jnp.bfloat16),
                      method=TransformerForDiffusion.condition_key_values)
    got = model.apply(vb, s[:, :5].astype(jnp.bfloat16), 3, None, cond_kv=kvb)[0]
    want = model.apply(vb, s[:, :5].astype(jnp.bfloat16), 3, c.astype(jnp.bfloat16))[0]
    assert got.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32),
                               atol=0.05)
    with pytest.raises(ValueError, match="cond_kv replaces cond"):
        model.apply(v, s, 3, c, cond_kv=kv)
    with pytest.raises(ValueError, match="cond_kv replaces cond"):
        model.apply(v, s, 3, None, cond_kv=kv, deterministic=False, rngs={"dropout": KEY})
    with pytest.raises(ValueError, match="pass cond"):
        model.apply(v, s, 3, None)
    with pytest.raises(ValueError, match="layers"):
        model.apply(v, s, 3, None, cond_kv=kv[:1])
    with pytest.raises(ValueError, match="cond_kv keys"):
        model.apply(v, s[:2], 3, None, cond_kv=kv)  # keys of 3 samples for a batch of 2


def test_dpwavelet_shapes_levels_and_aux():
    cfg = _tiny_dp()
    assert cfg.levels == 2 and DPWaveletConfig.pusht().levels == 5  # floor(n_layer/2) + 1
    model = DPWavelet(cfg)
    s = jnp.ones((2, cfg.horizon, ACT_DIM))
    c = jnp.ones((2, cfg.n_obs_steps, OBS_DIM))
    out, aux = model.apply(model.init(KEY, s, jnp.zeros((2,)), c), s, jnp.zeros((2,)), c)
    assert out.shape == (2, cfg.horizon, ACT_DIM)
    assert len(aux.details) == 2 and len(aux.approx) == 3
    assert aux.approx[0].shape == (2, cfg.horizon, cfg.n_emb)


def test_dpwavelet_gelu_reaches_every_feed_forward():
    """`gelu="tanh"` leaves no erf in DP-Wavelet's program (its decoder-layer splitters and
    the cross fuser's MLP; test_algos covers the default mean fuser's decoder layers), keeps
    the parameters, and moves the output by the approximation's size only."""
    s = jax.random.normal(KEY, (2, 8, ACT_DIM))
    c = jax.random.normal(KEY, (2, 2, OBS_DIM))
    t = jnp.array([3, 7])
    out, hlo, params = {}, {}, {}
    for gelu in ("erf", "tanh"):
        model = DPWavelet(_tiny_dp(fuser="cross", gelu=gelu))
        params[gelu] = model.init(KEY, s, t, c)
        fn = jax.jit(lambda v, m=model: m.apply(v, s, t, c)[0])
        out[gelu], hlo[gelu] = fn(params[gelu]), fn.lower(params[gelu]).as_text()
    assert hlo["erf"].count("chlo.erf") > 0 and hlo["tanh"].count("chlo.erf") == 0
    assert jax.tree.structure(params["erf"]) == jax.tree.structure(params["tanh"])
    assert all(jax.tree.leaves(jax.tree.map(jnp.array_equal, params["erf"], params["tanh"])))
    err = float(jnp.abs(out["erf"] - out["tanh"]).max())
    assert 0 < err < 1e-2 * float(jnp.abs(out["erf"]).max())


# ---------------------------------------------------------------------------------------------
# Causality (exact: masked attention weights are exactly 0, convs are left-padded)

WAVELET_VARIANTS = {
    "default": {},
    "exponential": {"dilation_schedule": "exponential"},
    "kinds_mlp_identity": {"splitter": "mlp", "converter": "identity"},
    "kinds_conv_attention": {"splitter": "conv", "converter": "attention"},
    "identity_splitter_mean_fuser": {"splitter": "identity", "fuser": "mean"},
    "haar": {"lifting": "haar"},
    "db2": {"lifting": "db2", "dilation_schedule": "exponential"},
}


@pytest.mark.parametrize("variant", list(WAVELET_VARIANTS))
def test_wavelet_is_causal(variant):
    cfg = _tiny_wavelet(**WAVELET_VARIANTS[variant])
    apply, x = _seq_trunk(WaveletNet(cfg), cfg.block_size)
    assert _max_past_change(apply, x) <= 1e-6


def test_noncausal_wavelet_ablation_fails_causality():
    cfg = _tiny_wavelet(causal=False)
    apply, x = _seq_trunk(WaveletNet(cfg), cfg.block_size)
    assert _max_past_change(apply, x) > 1e-4


def test_mingpt_is_causal():
    cfg = MinGPTConfig.quick()
    apply, x = _seq_trunk(MinGPT(cfg), cfg.block_size)
    assert _max_past_change(apply, x) <= 1e-6


def test_tdiff_is_causal_in_actions():
    cfg = _tiny_tdiff()
    apply, s = _diff_trunk(TransformerForDiffusion(cfg), cfg)
    assert _max_past_change(apply, s) <= 1e-6


# WaveletNet's variants, plus the cross fuser: DP-Wavelet's default fuser is "mean" (WaveletNet's
# "cross"), and with memory the cross fuser is its own module (MemoryCrossFuser)
DP_WAVELET_VARIANTS = {**WAVELET_VARIANTS,
                       "cross_fuser_haar": {"fuser": "cross", "lifting": "haar"}}


@pytest.mark.parametrize("variant", list(DP_WAVELET_VARIANTS))
def test_dpwavelet_is_causal_in_actions(variant):
    """Every kind of every part of a causal DP-Wavelet (what `diffusion.truncation_is_exact`
    relies on to sample on fewer tokens)."""
    variant = DP_WAVELET_VARIANTS[variant]
    cfg = _tiny_dp(**variant)
    apply, s = _diff_trunk(DPWavelet(cfg), cfg)
    assert _max_past_change(apply, s) <= 1e-6


@pytest.mark.parametrize("variant", [{"causal": False}, {"causal_attn": False}])
def test_noncausal_dpwavelet_fails_causality(variant):
    cfg = _tiny_dp(**variant)
    apply, s = _diff_trunk(DPWavelet(cfg), cfg)
    assert _max_past_change(apply, s) > 1e-4


@pytest.mark.parametrize("make", [TransformerForDiffusion, DPWavelet])
def test_memory_mask_hides_later_observations(make):
    """Action 0 sees memory tokens 0 (time) and 1 (first obs) only: the second obs is hidden."""
    cfg = (_tiny_tdiff if make is TransformerForDiffusion else _tiny_dp)()
    model = make(cfg)
    s = jax.random.normal(KEY, (1, cfg.horizon, ACT_DIM))
    c = jax.random.normal(KEY, (1, cfg.n_obs_steps, OBS_DIM))
    v = model.init(KEY, s, jnp.zeros((1,)), c)
    out, _ = model.apply(v, s, jnp.ones((1,)), c)
    out2, _ = model.apply(v, s, jnp.ones((1,)), c.at[:, 1].add(3.0))
    np.testing.assert_allclose(out2[:, 0], out[:, 0], atol=1e-6)
    assert float(jnp.abs(out2[:, 1:] - out[:, 1:]).max()) > 1e-6


def test_masks_exact():
    np.testing.assert_array_equal(causal_mask(3), np.tril(np.ones((3, 3), bool)))
    # DP: action t sees memory s <= t + 1.
    np.testing.assert_array_equal(
        memory_mask(3, 3), np.array([[1, 1, 0], [1, 1, 1], [1, 1, 1]], bool)
    )


# ---------------------------------------------------------------------------------------------
# Numerics of the parts


@pytest.mark.parametrize("impl", ATTN_IMPLS)
def test_attention_matches_numpy(impl):
    n, h = 8, 2
    mha = MultiHeadAttention(n, h, 0.0, 0.0, impl)
    xq = jax.random.normal(KEY, (1, 4, n))
    xk = jax.random.normal(jax.random.key(3), (1, 5, n))
    mask = np.tril(np.ones((4, 5), bool), k=1)
    v = mha.init(KEY, xq, xk, mask)
    got = mha.apply(v, xq, xk, mask)
    p = jax.tree.map(np.asarray, v["params"])

    def lin(name, x):
        return x @ p[name]["kernel"] + p[name]["bias"]

    q, k, vv = lin("query", xq[0]), lin("key", xk[0]), lin("value", xk[0])
    outs = []
    for i in range(h):
        sl = slice(i * n // h, (i + 1) * n // h)
        logit = q[:, sl] @ k[:, sl].T / math.sqrt(n // h)
        logit = np.where(mask, logit, -np.inf)
        w = np.exp(logit - logit.max(-1, keepdims=True))
        outs.append((w / w.sum(-1, keepdims=True)) @ vv[:, sl])
    want = lin("proj", np.concatenate(outs, -1))
    np.testing.assert_allclose(got[0], want, atol=1e-5)


def test_reduce_attention_is_the_einsum_form_with_the_same_dropout():
    """impl="reduce" computes what "einsum" does (every mask shape the layers pass, dropout
    masks included), with no dot_general, and bad shapes or an unknown form are errors."""
    n, h, tq, tk = 16, 4, 5, 3
    rng = np.random.default_rng(0)
    xq = jnp.asarray(rng.normal(size=(3, tq, n)), jnp.float32)
    xk = jnp.asarray(rng.normal(size=(3, tk, n)), jnp.float32)
    ein, red = (MultiHeadAttention(n, h, 0.3, 0.0, impl) for impl in ATTN_IMPLS)
    v = ein.init(KEY, xq, xk)
    for mask in (None, memory_mask(tq, tk), np.ones((3, 1, tq, tk), bool) & (
            rng.random((3, 1, tq, tk)) < 0.7) | (np.arange(tk) == 0)):
        np.testing.assert_allclose(red.apply(v, xq, xk, mask), ein.apply(v, xq, xk, mask),
                                   rtol=1e-5, atol=1e-6)
        drop = {"deterministic": False, "rngs": {"dropout": jax.random.key(4)}}
        np.testing.assert_allclose(red.apply(v, xq, xk, mask, **drop),
                                   ein.apply(v, xq, xk, mask, **drop), rtol=1e-5, atol=1e-6)
    hlo = jax.jit(lambda v, a, b: red.apply(v, a, b)).lower(v, xq, xk).as_text()
    assert hlo.count("dot_general") == 4  # the four projections only
    q = jnp.zeros((2, tq, h, 4))
    with pytest.raises(ValueError, match=r"v must have shape \(batch=2, k_time=3, heads=4"):
        reduce_attention(q, jnp.zeros((2, tk, h, 4)), jnp.zeros((2, tk + 1, h, 4)))
    with pytest.raises(ValueError, match=r"k must have shape \(batch=2, k_time=3, heads=4"):
        reduce_attention(q, jnp.zeros((2, tk, h, 8)), jnp.zeros((2, tk, h, 4)))
    with pytest.raises(ValueError, match="attn_impl must be one of"):
        MultiHeadAttention(n, h, impl="flash").init(KEY, xq, xk)
    with pytest.raises(ValueError, match="attn_impl must be one of"):
        TDiffConfig(attn_impl="flash")
    with pytest.raises(ValueError, match="attn_impl must be one of"):
        MinGPTConfig(attn_impl="flash")
    with pytest.raises(ValueError, match="attn_impl must be one of"):
        _tiny_dp(attn_impl="flash")


@pytest.mark.parametrize("kind", ["wavelet", "dp", "tdiff", "mingpt"])
def test_attn_impls_give_the_same_network(kind):
    """attn_impl reaches every attention of a trunk (no attention matmul is left with
    "reduce") and changes neither its parameters nor its function."""
    rng = np.random.default_rng(1)
    if kind == "wavelet":
        nets = [WaveletNet(_tiny_wavelet(attn_impl=i)) for i in ATTN_IMPLS]
        args = (jnp.asarray(rng.normal(size=(2, 8, IN_DIM)), jnp.float32),)
    elif kind == "mingpt":
        nets = [MinGPT(MinGPTConfig.quick(attn_impl=i)) for i in ATTN_IMPLS]
        args = (jnp.asarray(rng.normal(size=(2, 8, IN_DIM)), jnp.float32),)
    else:
        make = {"dp": lambda i: DPWavelet(_tiny_dp(fuser="cross", attn_impl=i)),
                "tdiff": lambda i: TransformerForDiffusion(TDiffConfig.quick(
                    action_dim=ACT_DIM, obs_dim=OBS_DIM, attn_impl=i))}[kind]
        nets = [make(i) for i in ATTN_IMPLS]
        args = (jnp.asarray(rng.normal(size=(2, 8, ACT_DIM)), jnp.float32), jnp.array([3, 40]),
                jnp.asarray(rng.normal(size=(2, 2, OBS_DIM)), jnp.float32))
    params = nets[0].init(KEY, *args)
    assert jax.tree.structure(params) == jax.tree.structure(nets[1].init(KEY, *args))
    (a, _), (b, _) = (net.apply(params, *args) for net in nets)
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    def batched_matmuls(net) -> int:
        hlo = jax.jit(net.apply).lower(params, *args).as_text()
        return sum("dot_general" in ln and "batching_dims" in ln for ln in hlo.splitlines())

    assert batched_matmuls(nets[0]) > 0 and batched_matmuls(nets[1]) == 0


def test_sinusoidal_embedding_formula():
    t = jnp.array([0.0, 3.0, 50.0])
    emb = np.asarray(sinusoidal_embedding(t, 8))
    w = np.exp(-np.log(10000.0) * np.arange(4) / 3)
    arg = np.asarray(t)[:, None] * w
    want = np.concatenate([np.sin(arg), np.cos(arg)], -1)
    np.testing.assert_allclose(emb, want, atol=1e-5)


def test_lifting_depth_and_structure():
    """The core's tree is stacked (wavelet_core): splitters and fusers by level, converters by
    level + the final smooth, P/U by layer over all levels (fine -> coarse), each drawn on its
    own; analysis P/U and synthesis P_hat/U_hat have separate weights."""
    assert lifting_depth(10, 3, 2) == 3  # official kitchen: 3 layers for T = 10
    assert lifting_depth(16, 3, 2) == 4
    assert lifting_depth(10, 3, 16) == 1
    cfg = _tiny_wavelet()  # block_size 8, k 3, d 2 -> depth 2 at both levels
    x = jnp.ones((1, 8, IN_DIM))
    p = jax.jit(WaveletNet(cfg).init)(KEY, x)["params"]["core"]
    assert set(p) == {"splitter", "converter", "fuser", "analysis", "synthesis"}
    assert set(p["analysis"]) == set(p["synthesis"]) == {"P", "U"}
    assert p["splitter"]["gpt"]["attn"]["query"]["kernel"].shape == (2, 16, 16)
    assert p["converter"]["conv"]["conv"]["kernel"].shape == (3, 3, 16, 16)
    assert p["fuser"]["ln1"]["scale"].shape == (2, 16)
    k = p["analysis"]["P"]["conv"]["kernel"]
    assert k.shape == (4, 3, 16, 16)  # 2 levels x 2 layers
    assert not np.allclose(k[0], k[1]) and not np.allclose(k[0], k[2])
    assert not np.allclose(k[0], p["synthesis"]["P"]["conv"]["kernel"][0])
    assert not np.allclose(k[0], p["analysis"]["U"]["conv"]["kernel"][0])
    expo = jax.eval_shape(WaveletNet(_tiny_wavelet(dilation_schedule="exponential")).init, KEY, x)
    # dilations (1, 2): depths ceil(7/2) = 4 and ceil(7/4) = 2
    assert expo["params"]["core"]["synthesis"]["U"]["ln"]["bias"].shape == (6, 16)


def test_fixed_lifting_has_no_pu_params():
    cfg = _tiny_wavelet(lifting="haar")
    p = jax.eval_shape(WaveletNet(cfg).init, KEY, jnp.ones((1, 8, IN_DIM)))["params"]["core"]
    assert set(p) == {"splitter", "converter", "fuser"}  # splitters, converters learnable


def test_tdiff_pusht_param_count():
    cfg = TDiffConfig.pusht()
    model = TransformerForDiffusion(cfg)
    shapes = jax.eval_shape(
        model.init, KEY, jnp.zeros((1, 16, 2)), jnp.zeros((1,)), jnp.zeros((1, 2, 20))
    )
    n = param_count(shapes)
    c = cfg.n_emb
    attn = 4 * (c * c + c)
    layer = 2 * attn + (c * 4 * c + 4 * c) + (4 * c * c + c) + 3 * 2 * c
    want = (cfg.n_layer * layer + (c * 4 * c + 4 * c + 4 * c * c + c)  # decoders, cond MLP
            + (2 * c + c) + (20 * c + c) + 16 * c + 3 * c + 2 * c + (c * 2 + 2))
    assert n == want == 8_965_122  # DP-T low-dim Push-T: ~9M
    assert 8.9e6 < n < 9.1e6
    print(f"TransformerForDiffusion Push-T params: {n}")


# ---------------------------------------------------------------------------------------------
# Gradients, jit, dropout, errors


def test_gradients_finite_with_wavelet_losses():
    cfg = _tiny_wavelet(n_levels=1, block_size=4)  # small graph: compile is the cost here
    model = WaveletNet(cfg)
    x = jax.random.normal(KEY, (2, 4, IN_DIM))
    v = model.init(KEY, x)

    def loss(params):
        out, aux = model.apply({"params": params}, x, deterministic=False,
                               rngs={"dropout": jax.random.key(2)})
        la, ld = wavelet_losses(aux)
        return jnp.mean(out**2) + 0.1 * la + 0.1 * ld

    g = jax.jit(jax.grad(loss))(v["params"])
    leaves = jax.tree.leaves(g)
    assert all(bool(jnp.isfinite(x).all()) for x in leaves)
    assert all(float(jnp.abs(x).sum()) > 0 for x in jax.tree.leaves(g["core"]))


def test_jit_equals_eager():
    cfg = _tiny_wavelet()
    model = WaveletNet(cfg)
    x = jax.random.normal(KEY, (2, cfg.block_size, IN_DIM))
    v = model.init(KEY, x)
    eager, aux_e = model.apply(v, x)
    jitted, aux_j = jax.jit(model.apply)(v, x)
    np.testing.assert_allclose(jitted, eager, atol=1e-5)
    np.testing.assert_allclose(aux_j.approx[-1], aux_e.approx[-1], atol=1e-5)


def test_dropout_active_only_when_not_deterministic():
    cfg = _tiny_wavelet()
    model = WaveletNet(cfg)
    x = jax.random.normal(KEY, (1, cfg.block_size, IN_DIM))
    v = model.init(KEY, x)
    det, _ = model.apply(v, x)
    r1, _ = model.apply(v, x, deterministic=False, rngs={"dropout": jax.random.key(1)})
    r1b, _ = model.apply(v, x, deterministic=False, rngs={"dropout": jax.random.key(1)})
    assert float(jnp.abs(r1 - det).max()) > 1e-6
    np.testing.assert_array_equal(r1, r1b)


@pytest.mark.parametrize("kind", ["wavelet", "dp"])
def test_conv_impls_give_the_same_network(kind):
    """conv_impl changes how the dilated convs run, not the parameters or the function."""
    if kind == "wavelet":
        cfgs = [_tiny_wavelet(n_levels=2, conv_impl=i) for i in ("conv", "matmul")]
        nets = [WaveletNet(c) for c in cfgs]
        args = (jnp.asarray(np.random.default_rng(0).normal(size=(2, 8, IN_DIM)), jnp.float32),)
    else:
        cfgs = [_tiny_dp(conv_impl=i) for i in ("conv", "matmul")]
        nets = [DPWavelet(c) for c in cfgs]
        rng = np.random.default_rng(0)
        args = (jnp.asarray(rng.normal(size=(2, cfgs[0].horizon, ACT_DIM)), jnp.float32),
                jnp.array([3, 40]), jnp.asarray(rng.normal(size=(2, 2, OBS_DIM)), jnp.float32))
    params = nets[0].init(KEY, *args)
    assert jax.tree.structure(params) == jax.tree.structure(nets[1].init(KEY, *args))
    a, aux_a = nets[0].apply(params, *args)
    b, aux_b = nets[1].apply(params, *args)
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    for u, v in zip(aux_a.details, aux_b.details):
        np.testing.assert_allclose(v, u, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="conv_impl"):
        dataclasses.replace(cfgs[0], conv_impl="fft")


def test_bad_inputs_raise_named_errors():
    cfg = _tiny_wavelet()
    model = WaveletNet(cfg)
    v = model.init(KEY, jnp.ones((1, 8, IN_DIM)))
    with pytest.raises(ValueError, match="x"):
        model.apply(v, jnp.ones((1, 9, IN_DIM)))  # longer than block_size
    with pytest.raises(ValueError, match="x"):
        model.apply(v, jnp.ones((8, IN_DIM)))
    with pytest.raises(ValueError, match="splitter"):
        WaveletConfig.quick(splitter="transformer")
    with pytest.raises(ValueError, match="n_head"):
        WaveletConfig.quick(n_head=3)
    with pytest.raises(ValueError, match="dilation_schedule"):
        WaveletConfig.quick(dilation_schedule="linear")
    with pytest.raises(ValueError, match="causal"):
        WaveletConfig.quick(causal=False, lifting="haar")
    dcfg = _tiny_dp()
    dm = DPWavelet(dcfg)
    s = jnp.ones((1, dcfg.horizon, ACT_DIM))
    with pytest.raises(ValueError, match="cond"):
        dm.init(KEY, s, jnp.zeros((1,)), jnp.ones((1, 3, OBS_DIM)))
    with pytest.raises(ValueError, match="sample"):
        dm.init(KEY, jnp.ones((1, dcfg.horizon, 7)), jnp.zeros((1,)),
                jnp.ones((1, 2, OBS_DIM)))
    with pytest.raises(ValueError, match="timestep"):
        dm.init(KEY, s, jnp.zeros((3,)), jnp.ones((1, 2, OBS_DIM)))


def test_presets():
    k = WaveletConfig.kitchen()
    assert (k.n_levels, k.n_embd, k.n_head, k.block_size) == (4, 120, 6, 10)
    assert (k.splitter, k.converter, k.fuser, k.dilations()) == ("attention", "conv", "cross",
                                                                  (2, 2, 2, 2))
    assert WaveletConfig.quick(dilation_schedule="exponential").dilations() == (1, 2)
    g = MinGPTConfig.kitchen()
    assert (g.n_layer, g.n_head, g.n_embd, g.block_size) == (6, 6, 120, 10)
    t = TDiffConfig.pusht()
    assert (t.n_layer, t.n_head, t.n_emb, t.horizon, t.n_obs_steps) == (8, 4, 256, 16, 2)
    assert (t.p_drop_attn, t.p_drop_emb) == (0.01, 0.0)
    d = DPWaveletConfig.pusht()
    assert (d.n_head, d.n_emb, d.horizon) == (4, 256, 16)
    assert dataclasses.replace(d, n_layer=4).levels == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.n_head = 256  # type: ignore[misc]


def test_both_wavelet_configs_share_the_lifting_options_and_their_checks():
    from wpjax.nn.wavelet import LiftingOptions

    for cls in (WaveletConfig, DPWaveletConfig):
        assert issubclass(cls, LiftingOptions)
        cfg = cls.quick(n_levels=3, dilation=3)
        assert cfg.dilations() == (3, 3, 3)  # "constant" is `dilation` at every level
        assert cls.quick(n_levels=3, dilation_schedule="exponential").dilations() == (1, 2, 4)
        assert cls.quick(n_levels=2, dilation_schedule=(1, 5)).dilations() == (1, 5)
        for bad, match in (({"dilation_schedule": (1, 2, 3)}, "dilation_schedule"),
                           ({"dilation": 0}, "dilation must be >= 1"),
                           ({"converter": "gru"}, "converter must be one of"),
                           ({"lifting": "db4"}, "lifting must be one of"),
                           ({"lifting_depth": 0}, "lifting_depth"),
                           ({"causal": False, "lifting": "db2"}, "causal")):
            with pytest.raises(ValueError, match=match):
                cls.quick(n_levels=2, **bad)
    assert DPWaveletConfig.quick().levels == 2 and DPWaveletConfig.pusht().levels == 5
    with pytest.raises(TypeError, match="use WaveletConfig or DPWaveletConfig"):
        LiftingOptions()
