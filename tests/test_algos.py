import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import data
from wpjax.algos import bet, kmeans, make_policy
from wpjax.algos.base import focal_loss
from wpjax.nn import DPWavelet, DPWaveletConfig, MinGPTConfig, TDiffConfig, WaveletConfig
from wpjax.train import TrainConfig, make_train

# tiny trunks keep compile times (which dominate on CPU) low
GPT = MinGPTConfig.quick(n_layer=1, n_head=2, n_embd=16)
WAVE = WaveletConfig.quick(n_levels=2, n_head=2, n_embd=16)
TRUNKS = {"mingpt": GPT, "wavelet": WAVE}


def tiny_dataset(n_ep=6, length=16, obs_dim=4, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(length) / length
    obs, act = [], []
    for e in range(n_ep):
        sign = 1.0 if e % 2 else -1.0  # two modes
        o = np.stack([np.sin(2 * t + e), np.cos(3 * t), t, np.full_like(t, sign)], 1)
        a = np.stack([sign * t, np.sin(4 * t)], 1)[:, :act_dim]
        obs.append(o[:, :obs_dim] + 0.01 * rng.normal(size=(length, obs_dim)))
        act.append(a)
    obs, act = np.concatenate(obs), np.concatenate(act)
    return data.EpisodeDataset.create(obs, act, np.arange(1, n_ep + 1) * length)


def overfit(policy, ds, steps, lr=3e-3, batch=16):
    cfg = TrainConfig(steps=steps, batch_size=batch, lr=lr, grad_clip=1.0)
    tr = make_train(policy, cfg, ds)
    st = jax.jit(tr.init_state)(jax.random.PRNGKey(0))
    st, m = jax.jit(tr.train_chunk, static_argnums=1)(st, steps)
    return st, {k: np.asarray(v) for k, v in m.items()}, tr


def check_act(policy, params, ds, n_envs=8):
    obs = jnp.broadcast_to(jnp.asarray(ds.obs[: policy.obs_horizon]),
                           (n_envs, policy.obs_horizon, ds.obs_dim))
    keys = jax.random.split(jax.random.PRNGKey(3), n_envs)
    a = jax.jit(jax.vmap(lambda o, k: policy.act(params, o, key=k)))(obs, keys)
    assert a.shape == (n_envs, policy.action_horizon, ds.action_dim)
    assert np.isfinite(np.asarray(a)).all()
    return a


# ----------------------------------------------------------------------------- k-means


def kmeans_numpy(x, c, reseed, n_iters):
    c = c.copy()
    for it in range(n_iters):
        d = ((x[:, None] - c[None]) ** 2).sum(-1)
        a = d.argmin(1)
        for j in range(len(c)):
            m = a == j
            c[j] = x[m].mean(0) if m.any() else x[reseed(it)[j]]
    return c


def test_kmeans_matches_numpy():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(m, 0.3, size=(40, 2)) for m in (-3, 0, 3)]).astype(np.float32)
    key = jax.random.PRNGKey(5)
    k_init, k_iter = jax.random.split(key)
    c0 = x[np.asarray(kmeans.init_indices(len(x), 4, key=k_init))]
    # duplicate one initial centre -> a dead cluster that must be re-seeded
    c0[3] = c0[2]
    reseed = lambda it: np.asarray(kmeans.reseed_indices(len(x), 4, it, key=k_iter))
    ref = kmeans_numpy(x.astype(np.float64), c0.astype(np.float64), reseed, 50)
    got = kmeans.kmeans_from(jnp.asarray(x), jnp.asarray(c0), key=k_iter, n_iters=50)
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-4)
    full = np.asarray(kmeans.kmeans(jnp.asarray(x), 3, key=key))
    a = np.asarray(kmeans.assign(jnp.asarray(x), jnp.asarray(full)))
    for j in range(3):  # converged: every centre is the mean of its points
        np.testing.assert_allclose(full[j], x[a == j].mean(0), atol=1e-4)


def test_kmeans_vmaps_and_checks():
    x = jnp.asarray(np.random.default_rng(1).normal(size=(30, 3)), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    c = jax.vmap(lambda k: kmeans.kmeans(x, 5, key=k, n_iters=5))(keys)
    assert c.shape == (4, 5, 3)
    with pytest.raises(ValueError, match="k must be"):
        kmeans.kmeans(x, 31, key=keys[0])


def test_focal_loss_gamma0_is_ce():
    logits = jnp.asarray([[2.0, 0.0, -1.0]])
    ce = -jax.nn.log_softmax(logits)[0, 0]
    assert float(focal_loss(logits, jnp.array([0]), 0.0)) == pytest.approx(float(ce), rel=1e-6)
    assert float(focal_loss(logits, jnp.array([0]), 2.0)) < float(ce)


# ----------------------------------------------------------------------------- BeT


@pytest.mark.parametrize("trunk", ["mingpt", "wavelet"])
def test_bet_overfits_and_acts(trunk):
    ds = tiny_dataset()
    pol = bet.make_policy(bet.BeTConfig(trunk=TRUNKS[trunk], n_bins=8, window=4))
    st, m, _ = overfit(pol, ds, 150)
    first, last = m["loss"][:10].mean(), m["loss"][-10:].mean()
    assert last < 0.35 * first, (first, last)
    assert m["bin_acc"][-10:].mean() > 0.6
    a = check_act(pol, st.params, ds)
    assert a.shape == (8, 1, 2)
    if trunk == "wavelet":
        assert m["detail"][-1] > 0  # wavelet losses are active


def test_bet_registry_and_presets():
    assert make_policy("bet").name == "bet"
    k = bet.kitchen()
    assert (k.n_bins, k.window, k.offset_scale) == (64, 10, 1000.0)
    with pytest.raises(ValueError, match="name must be"):
        make_policy("nope")
    with pytest.raises(TypeError, match="trunk"):
        bet.BeTConfig(trunk=3)
    # every preset builds (no trunk compile here)
    for mod, names in ((bet, ["kitchen", "kitchen_wavelet", "quick", "quick_wavelet"]),):
        for n in names:
            p = mod.make_policy(getattr(mod, n)())
            assert p.window == p.obs_horizon and p.action_horizon == 1


# ----------------------------------------------------------------------------- diffusion

from wpjax.algos import diffusion  # noqa: E402
from wpjax.sampling import SamplingOptions  # noqa: E402


def test_squaredcos_schedule_closed_form():
    t_steps = 100
    s = diffusion.make_schedule(t_steps)
    f = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
    i = np.arange(t_steps - 1)
    # alphas_cumprod telescopes to f((i+1)/T) / f(0) wherever beta is not clipped
    np.testing.assert_allclose(s.alphas_cumprod[:-1], f((i + 1) / t_steps) / f(0), rtol=1e-5)
    assert s.betas[-1] == pytest.approx(0.999)
    assert np.all(s.betas <= 0.999) and np.all(np.diff(s.betas) > 0)
    np.testing.assert_array_equal(diffusion.denoising_timesteps(100, 10)[:3], [90, 80, 70])


@pytest.mark.parametrize("sampler,n_train,steps", [("ddpm", 1000, 1000), ("ddim", 1000, 1000),
                                                   ("ddim", 100, 10), ("ddpm", 100, 100)])
def test_sampler_recovers_gaussian(sampler, n_train, steps):
    sched = diffusion.make_schedule(n_train)
    mu, sd = 0.3, 0.1
    ac = jnp.asarray(sched.alphas_cumprod)

    def eps_fn(x, t):  # exact E[eps | x_t] for data ~ N(mu, sd^2)
        a = ac[t]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * mu) / (a * sd**2 + 1 - a)

    x = jax.jit(lambda k: diffusion.sample(eps_fn, (4000, 1), sched, key=k,
                                           denoising_steps=steps, sampler=sampler))(
        jax.random.PRNGKey(0))
    x = np.asarray(x)
    assert abs(x.mean() - mu) < 0.01
    if steps == 1000:  # fine discretisation: the exact target
        assert abs(x.std() - sd) < 0.005, x.std()
    else:  # coarse steps under-disperse (fixed_small variance / Euler ODE) but stay close
        assert 0.04 < x.std() < sd, x.std()


def test_diffusion_config_checks():
    with pytest.raises(ValueError, match="horizon"):
        diffusion.DiffusionConfig(horizon=4, n_obs_steps=2, n_action_steps=4)
    with pytest.raises(ValueError, match="sampler must be one of"):
        SamplingOptions(sampler="euler")
    for bad, match in ((dict(denoising_steps=0), "denoising_steps must be >= 1"),
                       (dict(ddim_eta=-1.0), "ddim_eta must be >= 0"),
                       (dict(ddim_eta=0.5), "applies to sampler='ddim' only"),
                       (dict(dtype="bf16"), "dtype must be one of"),
                       (dict(truncate="yes"), "truncate must be None, True or False")):
        with pytest.raises(ValueError, match=match):
            SamplingOptions(**bad)
    for bad in (dict(denoising_steps=True), dict(denoising_steps=10.0), dict(ddim_eta="0")):
        with pytest.raises(TypeError, match="must be an int|must be a number"):
            SamplingOptions(**bad)
    assert SamplingOptions(sampler="ddim", ddim_eta=0.5).ddim_eta == 0.5
    with pytest.raises(ValueError, match=r"must be in \[1, num_train_timesteps=100\]"):
        diffusion.DiffusionConfig(sampling=SamplingOptions(denoising_steps=101))
    with pytest.raises(TypeError, match="sampling must be a wpjax.sampling.SamplingOptions"):
        diffusion.DiffusionConfig(sampling={"sampler": "ddim"})
    with pytest.raises(TypeError, match="denoising"):
        SamplingOptions().replace(denoising=3)  # a misspelt field names itself
    p = diffusion.make_policy(diffusion.pusht())
    assert (p.obs_horizon, p.action_horizon, p.window, p.use_ema) == (2, 8, 16, True)
    assert (p.pad_before, p.pad_after) == (1, 7)


def test_sampling_options_name_the_networks_choices_and_label_what_differs():
    """SamplingOptions (JAX-free, for the CLIs) offers the network's own GELU and attention
    forms, and its label names every option that differs from the defaults."""
    from wpjax import sampling
    from wpjax.nn import blocks

    assert sampling.GELUS == blocks.GELUS and sampling.ATTN_IMPLS == blocks.ATTN_IMPLS
    assert SamplingOptions(sampler="ddim", denoising_steps=10).label() == "ddim-10"
    opts = SamplingOptions(sampler="ddim", denoising_steps=10, ddim_eta=0.5, dtype="bfloat16",
                           gelu="tanh", truncate=False, condition_cache=False,
                           attn_impl="reduce")
    assert opts.label() == ("ddim-10 eta-0.5 bfloat16 tanh-gelu all-tokens "
                            "condition-every-step reduce-attention")
    assert sampling.parse_sampler("ddpm-100") == ("ddpm", 100)
    for bad in ("ddim", "ddim-0", "euler-10", "ddim-x"):
        with pytest.raises(ValueError, match="ddim-10 or ddpm-100"):
            sampling.parse_sampler(bad)
    cfg = diffusion.quick().with_sampling(dtype="bfloat16")
    assert cfg.sampling == SamplingOptions(sampler="ddim", denoising_steps=10, dtype="bfloat16")
    assert diffusion.quick().with_sampling(SamplingOptions()).sampling == SamplingOptions()


DIFF_TRUNKS = {
    "tdiff": TDiffConfig.quick(n_layer=1, n_head=2, n_emb=16),
    "wavelet": DPWaveletConfig(n_layer=2, n_head=2, n_emb=16),
}


@pytest.mark.parametrize("trunk", ["tdiff", "wavelet"])
def test_diffusion_overfits_and_acts(trunk):
    ds = tiny_dataset()
    cfg = diffusion.DiffusionConfig(trunk=DIFF_TRUNKS[trunk], horizon=4, n_obs_steps=2,
                                    n_action_steps=2,
                                    sampling=SamplingOptions(sampler="ddim", denoising_steps=10))
    pol = diffusion.make_policy(cfg)
    st, m, tr = overfit(pol, ds, 200, batch=32)
    first, last = m["eps_mse"][:10].mean(), m["eps_mse"][-20:].mean()
    assert last < 0.5 * first and last < 0.3, (first, last)
    a = check_act(pol, tr.eval_params(st), ds)
    assert a.shape == (8, 2, 2)
    # actions land in the data range (normaliser inverted, clip_sample keeps them bounded)
    lo, hi = ds.action.min(0), ds.action.max(0)
    span = hi - lo
    assert np.all(np.asarray(a) >= lo - 0.05 * span) and np.all(np.asarray(a) <= hi + 0.05 * span)
    if trunk == "wavelet":
        assert m["detail"][-1] > 0
    # the trained network sampled in bf16 (same weights, same keys) stays on float32's actions
    bf16 = diffusion.make_policy(cfg.with_sampling(dtype="bfloat16"))
    b = check_act(bf16, tr.eval_params(st), ds)
    assert b.dtype == jnp.float32
    err = np.abs(np.asarray(b) - np.asarray(a)).max(axis=(0, 1))
    assert np.all(err < 0.03 * span) and np.any(err > 0), (err, span)  # measured 0.5-1%


def _dot_dtypes(stablehlo: str) -> tuple[int, int]:
    """(dot_general ops, those whose operands are bf16) in StableHLO text."""
    dots = [ln.split(":")[-1] for ln in stablehlo.splitlines() if "stablehlo.dot_general" in ln]
    return len(dots), sum(ln.split("->")[0].count("bf16") == 2 for ln in dots)


def _sampling_and_loss(trunk: str, **options):
    """A tiny DDIM-3 policy sampling with `options` (SamplingOptions fields): (jitted act, its
    params and obs, StableHLO of act, StableHLO of the loss)."""
    ds = tiny_dataset()
    cfg = diffusion.DiffusionConfig(trunk=DIFF_TRUNKS[trunk], horizon=4, n_obs_steps=2,
                                    n_action_steps=2, sampling=SamplingOptions(
                                        sampler="ddim", denoising_steps=3, **options))
    pol = diffusion.make_policy(cfg)
    params = pol.init(jax.random.PRNGKey(0), ds)
    o = jnp.asarray(ds.obs[:2])
    act = jax.jit(lambda p, o: pol.act(p, o, key=jax.random.PRNGKey(1)))
    batch = data.Batch(obs=jnp.asarray(ds.obs[None, :4]), action=jnp.asarray(ds.action[None, :4]))
    loss = jax.jit(lambda p, b: pol.loss(p, b, key=jax.random.PRNGKey(2))[0])
    return (act, params, o, act.lower(params, o).as_text(),
            loss.lower(params, batch).as_text())


@pytest.mark.parametrize("trunk", ["tdiff", "wavelet"])
def test_sampling_dtype_runs_every_sampling_matmul_in_bf16_only(trunk):
    """dtype='bfloat16': each matmul of `act` takes bf16 operands (no float32
    promotion anywhere in the network), `loss` keeps float32, actions come back float32."""
    act, params, o, act_hlo, loss_hlo = _sampling_and_loss(trunk, dtype="bfloat16")
    n, bf16 = _dot_dtypes(act_hlo)
    assert n > 0 and bf16 == n
    assert act(params, o).dtype == jnp.float32
    n, bf16 = _dot_dtypes(loss_hlo)
    assert n > 0 and bf16 == 0
    n, bf16 = _dot_dtypes(_sampling_and_loss(trunk)[3])
    assert n > 0 and bf16 == 0


class _TrunkWithoutGelu:
    """A custom trunk config (anything with `make`) that has no `gelu` field."""

    def make(self, **fields):
        return DPWavelet(DPWaveletConfig(n_layer=2, n_head=2, n_emb=16, **fields))


@pytest.mark.parametrize("trunk", ["tdiff", "wavelet"])
def test_sampling_gelu_swaps_the_sampling_networks_gelu_only(trunk):
    """gelu='tanh': `act`'s decoder layers (and DP-Wavelet's fusers) use GELU's tanh
    form (no erf left), the loss keeps the exact erf form, and the actions stay next to the
    exact form's; a bad form, or a trunk config without a `gelu` field, is an error."""
    with pytest.raises(ValueError, match="gelu must be None or one of"):
        SamplingOptions(gelu="fast")
    with pytest.raises(ValueError, match="gelu must be one of"):
        DPWaveletConfig(gelu="fast")
    with pytest.raises(ValueError, match="needs a trunk config with a `gelu` field"):
        diffusion.DiffusionConfig(trunk=_TrunkWithoutGelu(), horizon=4, n_action_steps=2,
                                  sampling=SamplingOptions(gelu="tanh"))
    act, params, o, act_hlo, loss_hlo = _sampling_and_loss(trunk, gelu="tanh")
    e_act, e_params, _, exact_hlo, exact_loss_hlo = _sampling_and_loss(trunk)
    erf = lambda hlo: hlo.count("chlo.erf") - hlo.count("chlo.erf_inv")  # noqa: E731 (not the sampler's normal draws)
    assert erf(exact_hlo) > 0 and erf(act_hlo) == 0
    assert erf(loss_hlo) == erf(exact_loss_hlo) > 0
    a, b = np.asarray(act(params, o)), np.asarray(e_act(e_params, o))
    assert np.all(np.isfinite(a)) and np.abs(a - b).max() < 0.05 * (np.abs(b).max() + 1)


@pytest.mark.parametrize("trunk", ["tdiff", "wavelet"])
def test_sampling_attn_impl_swaps_the_sampling_networks_attentions_only(trunk):
    """attn_impl='reduce': `act`'s attentions have no batched matmuls left, the
    loss keeps the einsum form, the parameters are the same and so are the actions (to float
    rounding); a bad value or a trunk config without an `attn_impl` field is an error."""
    with pytest.raises(ValueError, match="attn_impl must be None or one of"):
        SamplingOptions(attn_impl="flash")
    with pytest.raises(ValueError, match="needs a trunk config with an `attn_impl` field"):
        diffusion.DiffusionConfig(trunk=_TrunkWithoutGelu(), horizon=4, n_action_steps=2,
                                  sampling=SamplingOptions(attn_impl="reduce"))
    assert DIFF_TRUNKS[trunk].attn_impl == "einsum"
    act, params, o, act_hlo, loss_hlo = _sampling_and_loss(trunk, attn_impl="reduce")
    e_act, e_params, _, e_hlo, e_loss_hlo = _sampling_and_loss(trunk)
    batched = lambda hlo: sum("dot_general" in ln and "batching_dims" in ln  # noqa: E731
                              for ln in hlo.splitlines())
    assert batched(e_hlo) > 0 and batched(act_hlo) == 0
    assert batched(loss_hlo) == batched(e_loss_hlo) > 0
    chex.assert_trees_all_equal(params, e_params)
    a, b = np.asarray(act(params, o)), np.asarray(e_act(e_params, o))
    assert np.all(np.isfinite(a)) and np.abs(a - b).max() < 1e-5 * (np.abs(b).max() + 1)


@pytest.mark.parametrize("trunk", ["tdiff", "wavelet"])
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampling_truncate_samples_the_same_actions_on_fewer_tokens(sampler, trunk):
    """Causal DP-T and DP-Wavelet: `act` runs the network on n_obs_steps - 1 + n_action_steps
    tokens (by default) and returns the full-horizon sampler's actions from the same key, to
    float rounding (no token depends on a later one: test_nn's causality tests); non-causal
    trunks keep every token, and requiring it of them is an error."""
    ds = tiny_dataset()
    cfg = diffusion.DiffusionConfig(trunk=DIFF_TRUNKS[trunk], horizon=8, n_obs_steps=2,
                                    n_action_steps=3,
                                    sampling=SamplingOptions(sampler=sampler, denoising_steps=4))
    assert diffusion.sampled_tokens(cfg) == 4
    full_cfg = cfg.with_sampling(truncate=False)
    assert diffusion.sampled_tokens(full_cfg) == 8
    pol, full = diffusion.make_policy(cfg), diffusion.make_policy(full_cfg)
    params = pol.init(jax.random.PRNGKey(0), ds)
    # no zero biases or unit LayerNorms, so that every path carries signal
    params = {**params, "net": jax.tree.map(
        lambda p: p + 0.05 * jax.random.normal(jax.random.PRNGKey(2), p.shape), params["net"])}
    o = jnp.asarray(ds.obs[:2])
    act = lambda p: jax.jit(lambda o: p.act(params, o, key=jax.random.PRNGKey(1)))  # noqa: E731
    a, b = np.asarray(act(pol)(o)), np.asarray(act(full)(o))
    assert a.shape == b.shape == (3, 2) and np.abs(a - b).max() < 1e-5
    np.testing.assert_array_equal(a, np.asarray(act(pol)(o)))  # same key, same numbers
    # the network's activations in act: (1, 4, C) and 4 x 4 attention scores, none of 8 tokens
    # (DP-Wavelet's causal convolutions pad their (1, 4, C) inputs to (1, 8, C) with zeros)
    hlo = jax.jit(lambda o: pol.act(params, o, key=jax.random.PRNGKey(1))).lower(o).as_text()
    c = DIFF_TRUNKS[trunk].n_emb
    assert f"tensor<1x4x{c}xf32>" in hlo and "x4x4xf32>" in hlo and "x8x8xf32>" not in hlo
    if trunk == "tdiff":
        assert f"tensor<1x8x{c}xf32>" not in hlo
    full_hlo = jax.jit(lambda o: full.act(params, o, key=jax.random.PRNGKey(1))).lower(o)
    assert "x8x8xf32>" in full_hlo.as_text()
    for bad, off in ((dataclasses.replace(DIFF_TRUNKS[trunk], causal_attn=False), "causal_attn"),
                     (dataclasses.replace(DIFF_TRUNKS["wavelet"], causal=False), "causal")):
        assert not diffusion.truncation_is_exact(bad)
        assert diffusion.sampled_tokens(dataclasses.replace(cfg, trunk=bad)) == 8
        with pytest.raises(ValueError, match=f"needs a causal DP-T or DP-Wavelet.*{off}=False"):
            dataclasses.replace(cfg, trunk=bad, sampling=cfg.sampling.replace(truncate=True))


def _sub_jaxprs(params: dict):
    """The jaxprs among an equation's params (scan bodies, pjit calls, cond branches)."""
    from jax.extend import core as jcore

    for v in params.values():
        for x in v if isinstance(v, tuple | list) else (v,):
            if isinstance(x, jcore.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jcore.Jaxpr):
                yield x


def _batched_dots(jaxpr, batch: int) -> int:
    """dot_generals in `jaxpr` (sub-jaxprs included) whose first operand has `batch` rows."""
    n = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general" and eqn.invars[0].aval.shape[:1] == (batch,):
            n += 1
        for sub in _sub_jaxprs(eqn.params):
            n += _batched_dots(sub, batch)
    return n


def _scan_body(jaxpr):
    """The (first) scan's body in `jaxpr`, looking inside nested calls."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            return eqn.params["jaxpr"].jaxpr
        for sub in _sub_jaxprs(eqn.params):
            if (body := _scan_body(sub)) is not None:
                return body
    return None


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampling_condition_cache_encodes_the_observations_once(sampler):
    """DP-T: `act` computes the observations' cross-attention keys and values once per call
    (by default): the same actions as encoding the whole memory at every denoising step, and
    under vmap over envs the denoising loop no longer runs the condition encoder or the memory
    projections per env (only the time token's, which all envs share)."""
    ds = tiny_dataset()
    cfg = diffusion.DiffusionConfig(trunk=DIFF_TRUNKS["tdiff"], horizon=8, n_obs_steps=2,
                                    n_action_steps=3,
                                    sampling=SamplingOptions(sampler=sampler, denoising_steps=4))
    off_cfg = cfg.with_sampling(condition_cache=False)
    assert diffusion.caches_condition(cfg) and not diffusion.caches_condition(off_cfg)
    pol, off = diffusion.make_policy(cfg), diffusion.make_policy(off_cfg)
    params = pol.init(jax.random.PRNGKey(0), ds)
    envs = 7
    obs = jnp.asarray(ds.obs[: 2 * envs]).reshape(envs, 2, -1)
    keys = jax.random.split(jax.random.PRNGKey(1), envs)

    def vact(p):
        return jax.vmap(lambda o, k: p.act(params, o, key=k))

    a, b = np.asarray(jax.jit(vact(pol))(obs, keys)), np.asarray(jax.jit(vact(off))(obs, keys))
    assert a.shape == (envs, 3, 2) and np.abs(a - b).max() < 1e-5
    per_step = {name: _batched_dots(_scan_body(jax.make_jaxpr(vact(p))(obs, keys).jaxpr), envs)
                for name, p in (("cache", pol), ("off", off))}
    # per env and step, no longer: the obs embedding, the encoder MLP (fc, out) and every
    # layer's memory keys and values
    assert per_step["off"] - per_step["cache"] == 3 + 2 * DIFF_TRUNKS["tdiff"].n_layer
    with pytest.raises(ValueError, match="sampling.condition_cache=True needs a DP-T"):
        dataclasses.replace(cfg, trunk=DIFF_TRUNKS["wavelet"],
                            sampling=cfg.sampling.replace(condition_cache=True))
    wavelet = dataclasses.replace(cfg, trunk=DIFF_TRUNKS["wavelet"], horizon=4, n_action_steps=2)
    assert not diffusion.caches_condition(wavelet)


# ----------------------------------------------------------------------------- VQ-BeT

from wpjax.algos import vqbet  # noqa: E402


def test_residual_vq_and_tokenizer():
    cb = jnp.asarray([[[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 0.5]]])
    z = jnp.asarray([[1.0, 0.5], [0.1, 0.0]])
    q, codes, _ = vqbet.residual_quantize(z, cb)
    np.testing.assert_array_equal(codes, [[1, 1], [0, 0]])
    np.testing.assert_allclose(q, [[1.0, 0.5], [0.0, 0.0]])
    ds = tiny_dataset()
    cfg = vqbet.quick()
    vq = jax.jit(lambda k: vqbet.train_vq(cfg, jnp.asarray(ds.action), key=k))(
        jax.random.PRNGKey(0))
    h = np.asarray(vq["history"]["recon_l1"])
    assert h[-20:].mean() < 0.5 * h[:5].mean()
    assert vq["codebooks"].shape == (2, 8, 32)
    assert np.isfinite(np.asarray(vq["codebooks"])).all()


@pytest.mark.parametrize("trunk", ["mingpt", "wavelet"])
def test_vqbet_overfits_and_acts(trunk):
    ds = tiny_dataset()
    pol = vqbet.make_policy(vqbet.VQBeTConfig(trunk=TRUNKS[trunk], window=4, vq_steps=100))
    st, m, _ = overfit(pol, ds, 400)
    first, last = m["loss"][:10].mean(), m["loss"][-10:].mean()
    assert last < 0.35 * first, (first, last)
    a = check_act(pol, st.params, ds)
    assert a.shape == (8, 1, 2)


# ----------------------------------------------------------------------------- IBC

from wpjax.algos import ibc  # noqa: E402


def test_ibc_overfits_and_acts():
    ds = tiny_dataset()
    pol = ibc.make_policy(ibc.quick())
    st, m, _ = overfit(pol, ds, 300, lr=1e-3, batch=64)
    chance = math.log(pol.config.n_negatives + 1)
    assert m["infonce"][-20:].mean() < 0.6 * chance, (chance, m["infonce"][-20:].mean())
    a = check_act(pol, st.params, ds)
    assert a.shape == (8, 1, 2)
    # inference lands near the demonstrated action (same obs, several keys)
    err = np.abs(np.asarray(a[:, 0]) - ds.action[1]).max()
    assert err < 0.35 * (ds.action.max() - ds.action.min()), err


def test_dfo_finds_quadratic_minimum():
    cfg = ibc.quick()
    target = jnp.asarray([0.3, -0.6])
    fn = lambda s: 50.0 * jnp.sum((s - target) ** 2, -1)
    best = ibc.dfo_infer(fn, 2, cfg, -1.05, 1.05, key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(best, target, atol=0.05)


def test_all_presets_build():
    for mod, names in (
        (vqbet, ["kitchen", "kitchen_wavelet", "quick", "quick_wavelet"]),
        (diffusion, ["pusht", "pusht_wavelet", "quick", "quick_wavelet"]),
        (ibc, ["paper", "quick"]),
    ):
        for n in names:
            p = mod.make_policy(getattr(mod, n)())
            assert p.obs_horizon >= 1 and p.action_horizon >= 1 and p.window >= p.obs_horizon
    k = vqbet.kitchen()
    assert (k.vq_groups, k.vq_codes, k.vq_latent, k.vq_decay) == (2, 16, 512, 0.8)
    assert (k.primary_weight, k.secondary_weight, k.offset_weight) == (5.0, 0.5, 100.0)
    p = ibc.paper()
    assert (p.width, p.depth, p.n_negatives, p.n_inference_samples) == (128, 8, 256, 16384)
    for name in ("bet", "vqbet", "diffusion", "ibc"):
        assert make_policy(name).name == name


def test_vqbet_init_vmaps_over_seeds():
    ds = tiny_dataset()
    pol = vqbet.make_policy(vqbet.VQBeTConfig(trunk=GPT, window=4, vq_steps=20))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    params = jax.jit(jax.vmap(lambda k: pol.init(k, ds)))(keys)
    cb = np.asarray(params["aux"]["codebooks"])
    assert cb.shape == (2, 2, 8, 32) and not np.allclose(cb[0], cb[1])


def test_loss_rejects_bad_batch():
    ds = tiny_dataset()
    pol = bet.make_policy(bet.BeTConfig(trunk=GPT, n_bins=4, window=4))
    params = jax.jit(lambda k: pol.init(k, ds))(jax.random.PRNGKey(0))
    bad = data.Batch(obs=jnp.zeros((2, 2, 4)), action=jnp.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="batch.obs needs >= 4"):
        pol.loss(params, bad, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="obs_history"):
        pol.act(params, jnp.zeros((3, 4)), key=jax.random.PRNGKey(0))
