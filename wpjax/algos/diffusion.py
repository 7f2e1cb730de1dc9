"""Diffusion Policy (low-dim, transformer): DDPM on normalised action sequences.

Training (as DP's `DiffusionTransformerLowdimPolicy` with obs_as_cond): windows of `horizon`
frames; condition = the first `n_obs_steps` normalised observations; the whole normalised
action window is noised at a uniform timestep and the trunk predicts the noise (epsilon
MSE), + alpha * L_approx + beta * L_detail for the DP-Wavelet trunk.

Inference: DDPM (fixed_small variance, clip_sample) or DDIM (eta configurable) over
`sampling.denoising_steps`, as diffusers' schedulers with `squaredcos_cap_v2` betas, inside
`lax.scan`; executes predicted indices n_obs_steps-1 .. n_obs_steps-1+n_action_steps-1.
`DiffusionConfig.sampling` (`wpjax.sampling.SamplingOptions`) holds everything about how
`act` samples; each option is the same function of the same parameters or says that it
changes the numerics. With a causal DP-T or DP-Wavelet trunk no token depends on a later one,
so the network runs on the first n_obs_steps-1+n_action_steps tokens only (`truncate`; exact
up to float rounding). A DP-T trunk's observation tokens enter only through its
cross-attention keys and values, so sampling computes those once per policy call
(`condition_cache`; exact up to float rounding) and each denoising step encodes only the time
token. `dtype="bfloat16"` runs the network's calls wholly in bf16 while the sampler's own
update stays float32; `gelu="tanh"` samples with GELU's tanh form; `attn_impl` picks the form
of the trunk's attentions. Training and the loss keep float32 and the trained network.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wpjax import data as wdata
from wpjax.algos.base import (
    Policy,
    build_trunk,
    check_batch,
    check_obs_history,
    wavelet_aux_losses,
)
from wpjax.nn import DPWaveletConfig, TDiffConfig
from wpjax.sampling import SamplingOptions

__all__ = [
    "DiffusionConfig",
    "SamplingOptions",
    "Schedule",
    "make_schedule",
    "squaredcos_cap_v2",
    "q_sample",
    "sample",
    "sampled_tokens",
    "truncation_is_exact",
    "caches_condition",
    "ddpm_step",
    "ddim_step",
    "make_policy",
    "pusht",
    "pusht_wavelet",
    "quick",
    "quick_wavelet",
]


# The sampling options that replace a field of the trunk config (the field of both, the
# trunk configs that have it): `make_policy` samples with the replaced trunk, and
# `DiffusionConfig` checks that its trunk has the field.
_TRUNK_OVERRIDES = (
    ("gelu", "TDiffConfig, DPWaveletConfig"),
    ("attn_impl", "TDiffConfig, DPWaveletConfig"),
)


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """DP hyperparameters; `trunk` is TDiffConfig (DP-T) or DPWaveletConfig (ours).

    `sampling` says how `act` samples (sampler, denoising steps, DDIM eta, the network's dtype,
    GELU and attention forms, truncation, condition cache: `wpjax.sampling.SamplingOptions`);
    training never reads it. Measured effects: BENCHMARKS.md, "Sampling options".
    """

    trunk: Any = dataclasses.field(default_factory=TDiffConfig.quick)
    horizon: int = 8
    n_obs_steps: int = 2
    n_action_steps: int = 4
    num_train_timesteps: int = 100
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    alpha: float = 0.1  # L_approx weight (wavelet trunk only)
    beta: float = 0.1  # L_detail weight
    sampling: SamplingOptions = SamplingOptions()

    def __post_init__(self) -> None:
        if not isinstance(self.sampling, SamplingOptions):
            raise TypeError(f"sampling must be a wpjax.sampling.SamplingOptions, got "
                            f"{type(self.sampling).__name__}")
        opts = self.sampling
        for field, trunks in _TRUNK_OVERRIDES:
            if getattr(opts, field) is not None and not hasattr(self.trunk, field):
                article = "an" if field[0] in "aeiou" else "a"
                raise ValueError(f"sampling.{field} needs a trunk config with {article} "
                                 f"`{field}` field ({trunks}), got {type(self.trunk).__name__}")
        if opts.truncate and not truncation_is_exact(self.trunk):
            got = type(self.trunk).__name__
            if isinstance(self.trunk, (TDiffConfig, DPWaveletConfig)):
                off = [f for f in ("causal_attn", "causal") if not getattr(self.trunk, f, True)]
                got += " with " + ", ".join(f"{f}=False" for f in off)
            raise ValueError(
                "sampling.truncate=True needs a causal DP-T or DP-Wavelet trunk (TDiffConfig "
                f"with causal_attn=True, DPWaveletConfig with causal_attn and causal), got {got}"
            )
        if opts.condition_cache and not isinstance(self.trunk, TDiffConfig):
            raise ValueError(
                "sampling.condition_cache=True needs a DP-T trunk (TDiffConfig), got "
                f"{type(self.trunk).__name__}"
            )
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError("n_obs_steps and n_action_steps must be >= 1")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps}"
                f" must be <= horizon = {self.horizon}"
            )
        if opts.denoising_steps > self.num_train_timesteps:
            raise ValueError(
                f"sampling.denoising_steps must be in [1, num_train_timesteps="
                f"{self.num_train_timesteps}], got {opts.denoising_steps}"
            )
        if not isinstance(self.trunk, TDiffConfig | DPWaveletConfig) and not hasattr(
            self.trunk, "make"
        ):
            raise TypeError(
                f"trunk must be TDiffConfig or DPWaveletConfig, got {type(self.trunk).__name__}"
            )

    def with_sampling(self, options: SamplingOptions | None = None,
                      **changes: Any) -> DiffusionConfig:
        """A copy sampling with `options` (default: this config's), updated by `changes`
        (SamplingOptions fields), e.g. `cfg.with_sampling(sampler="ddim", denoising_steps=10)`."""
        base = self.sampling if options is None else options
        return dataclasses.replace(self, sampling=dataclasses.replace(base, **changes))


def truncation_is_exact(trunk: Any) -> bool:
    """Whether `trunk`'s outputs at a token depend on no later token, so that sampling may drop
    the tokens after the last executed action: a DP-T with causal attention, or a DP-Wavelet
    with causal attention and causal P/U (its other parts are causal or per-token whatever
    their kind; test_nn's perturbation tests check every kind)."""
    if isinstance(trunk, TDiffConfig):
        return trunk.causal_attn
    return isinstance(trunk, DPWaveletConfig) and trunk.causal_attn and trunk.causal


def sampled_tokens(config: DiffusionConfig) -> int:
    """How many of the `horizon` tokens `act` runs the network on (`sampling.truncate`)."""
    truncate = config.sampling.truncate
    if truncate is None:
        truncate = truncation_is_exact(config.trunk)
    return config.n_obs_steps - 1 + config.n_action_steps if truncate else config.horizon


def caches_condition(config: DiffusionConfig) -> bool:
    """Whether `act` encodes the observations' condition once per call (DP-T trunks;
    `sampling.condition_cache`)."""
    cache = config.sampling.condition_cache
    return isinstance(config.trunk, TDiffConfig) if cache is None else cache


def pusht() -> DiffusionConfig:
    """DP-T low-dim Push-T: horizon 16, 2 obs steps, 8 action steps, 100 DDPM steps."""
    return DiffusionConfig(trunk=TDiffConfig.pusht(), horizon=16, n_obs_steps=2,
                           n_action_steps=8, num_train_timesteps=100,
                           sampling=SamplingOptions(sampler="ddpm", denoising_steps=100))


def pusht_wavelet() -> DiffusionConfig:
    """DP-Wavelet on Push-T: DP-T's condition memory + lifting network (8 layers -> 5 levels)."""
    return dataclasses.replace(pusht(), trunk=DPWaveletConfig())


paper = pusht


def quick() -> DiffusionConfig:
    """Tiny CPU preset (DP-T), DDIM with 10 steps."""
    return DiffusionConfig(sampling=SamplingOptions(sampler="ddim", denoising_steps=10))


def quick_wavelet() -> DiffusionConfig:
    """Tiny CPU preset (DP-Wavelet)."""
    tr = DPWaveletConfig(horizon=8, n_layer=2, n_head=2, n_emb=16)
    return DiffusionConfig(trunk=tr, sampling=SamplingOptions(sampler="ddim", denoising_steps=10))


# ----------------------------------------------------------------------------- schedule


def squaredcos_cap_v2(num_train_timesteps: int, max_beta: float = 0.999) -> np.ndarray:
    """Betas (T,) of the cosine schedule (Nichol & Dhariwal), each clipped at `max_beta`."""
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    n = num_train_timesteps
    return np.array([min(1 - f((i + 1) / n) / f(i / n), max_beta) for i in range(n)], np.float64)


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Noise schedule: betas, alphas_cumprod (T,) as float32 arrays."""

    betas: np.ndarray
    alphas_cumprod: np.ndarray

    @property
    def num_train_timesteps(self) -> int:
        """T."""
        return int(self.betas.shape[0])


def make_schedule(num_train_timesteps: int) -> Schedule:
    """squaredcos_cap_v2 schedule with T steps."""
    b = squaredcos_cap_v2(num_train_timesteps)
    return Schedule(betas=b.astype(np.float32), alphas_cumprod=np.cumprod(1 - b).astype(np.float32))


def q_sample(sched: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward process: x0 (B, ...), t (B,), noise like x0 -> x_t."""
    ac = jnp.asarray(sched.alphas_cumprod)[t].reshape((-1,) + (1,) * (x0.ndim - 1))
    return jnp.sqrt(ac) * x0 + jnp.sqrt(1 - ac) * noise


def _alpha_prev(ac: jax.Array, prev_t: jax.Array) -> jax.Array:
    return jnp.where(prev_t >= 0, ac[jnp.maximum(prev_t, 0)], 1.0)


def ddpm_step(sched: Schedule, eps: jax.Array, t: jax.Array, prev_t: jax.Array, x: jax.Array,
              *, key: jax.Array, clip: float | None = 1.0) -> jax.Array:
    """One DDPM step (epsilon, fixed_small variance) x_t -> x_prev, any shape."""
    ac = jnp.asarray(sched.alphas_cumprod)
    a_t, a_prev = ac[t], _alpha_prev(ac, prev_t)
    b_t, b_prev = 1 - a_t, 1 - a_prev
    cur_a = a_t / a_prev
    cur_b = 1 - cur_a
    x0 = (x - jnp.sqrt(b_t) * eps) / jnp.sqrt(a_t)
    if clip is not None:
        x0 = jnp.clip(x0, -clip, clip)
    mean = (jnp.sqrt(a_prev) * cur_b / b_t) * x0 + (jnp.sqrt(cur_a) * b_prev / b_t) * x
    var = jnp.maximum(b_prev / b_t * cur_b, 1e-20)
    noise = jax.random.normal(key, x.shape, x.dtype)
    return mean + jnp.where(t > 0, jnp.sqrt(var), 0.0) * noise


def ddim_step(sched: Schedule, eps: jax.Array, t: jax.Array, prev_t: jax.Array, x: jax.Array,
              *, key: jax.Array, clip: float | None = 1.0, eta: float = 0.0) -> jax.Array:
    """One DDIM step (epsilon prediction, final alpha 1) x_t -> x_prev, any shape."""
    ac = jnp.asarray(sched.alphas_cumprod)
    a_t, a_prev = ac[t], _alpha_prev(ac, prev_t)
    b_t, b_prev = 1 - a_t, 1 - a_prev
    x0 = (x - jnp.sqrt(b_t) * eps) / jnp.sqrt(a_t)
    if clip is not None:
        x0 = jnp.clip(x0, -clip, clip)
    var = (b_prev / b_t) * (1 - a_t / a_prev)
    std = eta * jnp.sqrt(var)
    direction = jnp.sqrt(jnp.maximum(1 - a_prev - std**2, 0.0)) * eps
    prev = jnp.sqrt(a_prev) * x0 + direction
    if eta > 0:
        prev = prev + std * jax.random.normal(key, x.shape, x.dtype)
    return prev


def denoising_timesteps(num_train: int, denoising_steps: int) -> np.ndarray:
    """Descending timesteps (n,) as diffusers' set_timesteps (step ratio T // n, offset 0)."""
    ratio = num_train // denoising_steps
    return (np.arange(denoising_steps) * ratio)[::-1].astype(np.int32)


def sample(
    eps_fn: Callable[[jax.Array, jax.Array], jax.Array],
    shape: tuple[int, ...],
    sched: Schedule,
    *,
    key: jax.Array,
    denoising_steps: int | None = None,
    sampler: str = "ddpm",
    clip: float | None = 1.0,
    eta: float = 0.0,
) -> jax.Array:
    """Reverse diffusion from N(0, I) of `shape` with eps_fn(x, t scalar int) -> eps `shape`,
    over `denoising_steps` steps (default: the schedule's num_train_timesteps)."""
    n_train = sched.num_train_timesteps
    n = n_train if denoising_steps is None else denoising_steps
    ts = denoising_timesteps(n_train, n)
    ratio = n_train // n
    k0, kloop = jax.random.split(key)
    x = jax.random.normal(k0, shape)

    def body(x, inp):
        t, k = inp
        eps = eps_fn(x, t)
        if sampler == "ddpm":
            x = ddpm_step(sched, eps, t, t - ratio, x, key=k, clip=clip)
        else:
            x = ddim_step(sched, eps, t, t - ratio, x, key=k, clip=clip, eta=eta)
        return x, None

    keys = jax.random.split(kloop, n)
    x, _ = jax.lax.scan(body, x, (jnp.asarray(ts), keys))
    return x


# ----------------------------------------------------------------------------- policy


def make_policy(config: DiffusionConfig) -> Policy:
    """Diffusion Policy `Policy` (obs_horizon = n_obs_steps, action_horizon = n_action_steps)."""
    if not isinstance(config, DiffusionConfig):
        raise TypeError(f"config must be a DiffusionConfig, got {type(config).__name__}")
    h, to, na = config.horizon, config.n_obs_steps, config.n_action_steps
    keep = sampled_tokens(config)
    cache = caches_condition(config)
    sched = make_schedule(config.num_train_timesteps)
    clip = config.clip_sample_range if config.clip_sample else None
    opts = config.sampling

    def trunk_for(obs_dim: int, a_dim: int, sampling: bool = False):
        cfg = config.trunk
        overrides = {field: getattr(opts, field) for field, _ in _TRUNK_OVERRIDES
                     if getattr(opts, field) is not None}
        if sampling and overrides:
            cfg = dataclasses.replace(cfg, **overrides)
        return build_trunk(cfg, action_dim=a_dim, obs_dim=obs_dim, horizon=h, n_obs_steps=to)

    def init(key: jax.Array, dataset: wdata.EpisodeDataset) -> dict:
        """Normalisers (obs, action) from data, trunk params."""
        d, a = dataset.obs_dim, dataset.action_dim
        net = trunk_for(d, a).init(key, jnp.zeros((1, h, a)), jnp.zeros((1,), jnp.int32),
                                   jnp.zeros((1, to, d)), deterministic=True)
        aux = {"obs_norm": wdata.fit_normalizer(dataset.obs),
               "action_norm": wdata.fit_normalizer(dataset.action)}
        return {"net": net, "aux": aux}

    def loss(params: dict, batch: wdata.Batch, *, key: jax.Array):
        """Batch obs (B, H, D) (first n_obs_steps used), action (B, H, A) -> (loss, metrics)."""
        check_batch(batch, to)
        if batch.action.shape[1] != h:
            raise ValueError(f"batch.action must have horizon {h} steps, got {batch.action.shape}")
        aux_p = params["aux"]
        cond = aux_p["obs_norm"].normalize(batch.obs[:, :to])
        x0 = aux_p["action_norm"].normalize(batch.action)
        b = x0.shape[0]
        k_noise, k_t, k_drop = jax.random.split(key, 3)
        noise = jax.random.normal(k_noise, x0.shape)
        t = jax.random.randint(k_t, (b,), 0, config.num_train_timesteps)
        xt = q_sample(sched, x0, t, noise)
        trunk = trunk_for(cond.shape[-1], x0.shape[-1])
        eps, aux = trunk.apply(params["net"], xt, t, cond, deterministic=False,
                               rngs={"dropout": k_drop})
        mse = jnp.mean((eps - noise) ** 2)
        la, ld = wavelet_aux_losses(aux)
        total = mse + config.alpha * la + config.beta * ld
        return total, {"eps_mse": mse, "approx": la, "detail": ld}

    def act(params: dict, obs_history: jax.Array, *, key: jax.Array) -> jax.Array:
        """UNBATCHED obs_history (n_obs_steps, obs_dim) -> actions (n_action_steps, A)."""
        aux_p = params["aux"]
        a_dim = aux_p["action_norm"].scale.shape[0]
        check_obs_history(obs_history, to, aux_p["obs_norm"].scale.shape[0])
        cond = aux_p["obs_norm"].normalize(obs_history)[None]
        trunk = trunk_for(cond.shape[-1], a_dim, sampling=True)
        net = params["net"]
        if opts.dtype != "float32":  # float32 params and inputs need no cast
            dt = jnp.dtype(opts.dtype)
            net = jax.tree.map(lambda p: p.astype(dt) if jnp.issubdtype(p.dtype, jnp.floating)
                               else p, net)
            cond = cond.astype(dt)

        cond_kv = None
        if cache:  # the observations' keys and values, once for all denoising steps
            cond_kv = trunk.apply(net, cond, method=type(trunk).condition_key_values)

        def eps_fn(x, t):
            x_in, t_in = x[:, :keep].astype(cond.dtype), jnp.full((1,), t)
            if cache:
                eps = trunk.apply(net, x_in, t_in, None, cond_kv=cond_kv)[0]
            else:
                eps = trunk.apply(net, x_in, t_in, cond, deterministic=True)[0]
            # tokens after `keep` are never executed and influence no earlier one: their
            # epsilon is left at 0 (their values are discarded)
            return jnp.pad(eps.astype(x.dtype), ((0, 0), (0, h - keep), (0, 0)))

        x = sample(eps_fn, (1, h, a_dim), sched, key=key,
                   denoising_steps=opts.denoising_steps, sampler=opts.sampler, clip=clip,
                   eta=opts.ddim_eta)
        actions = aux_p["action_norm"].unnormalize(x[0])
        return actions[to - 1: to - 1 + na]

    return Policy(
        name="diffusion", init=init, loss=loss, act=act, obs_horizon=to, action_horizon=na,
        window=h, use_ema=True, config=config, pad_before=to - 1, pad_after=na - 1,
    )
