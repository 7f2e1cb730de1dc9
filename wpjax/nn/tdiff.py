"""TransformerForDiffusion (Diffusion Policy's DP-T, obs as condition) and its condition memory.

The condition encoder (`ConditionEncoder`) is shared with `wpjax.nn.wavelet.DPWavelet`, which
keeps this memory and swaps only the decoder stack.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from wpjax.checks import check_shape
from wpjax.nn.blocks import (
    EMPTY_AUX,
    INIT_STD,
    DecoderLayer,
    WaveletAux,
    causal_mask,
    check_attn_impl,
    dense,
    gelu_is_tanh,
    layer_norm,
    memory_mask,
)


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Step embedding `(B,) -> (B, dim)`: [sin(t w), cos(t w)], w_i = 10000^(-i/(dim/2-1))."""
    if dim < 4 or dim % 2:
        raise ValueError(f"dim must be even and >= 4, got {dim}")
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half) * -(math.log(10000.0) / (half - 1)))
    arg = jnp.asarray(t, jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def broadcast_timestep(timestep: jax.Array | int | float, batch: int) -> jax.Array:
    """Scalar or `(B,)` diffusion step -> `(B,)` float32 (as DP, a scalar is broadcast)."""
    t = jnp.asarray(timestep)
    if t.ndim == 0:
        t = jnp.broadcast_to(t, (batch,))
    if t.shape != (batch,):
        raise ValueError(f"timestep must be a scalar or have shape (batch={batch},), got {t.shape}")
    return t.astype(jnp.float32)


class ConditionEncoder(nn.Module):
    """DP's condition memory `(B,), (B, To, obs_dim) -> (B, 1 + To, n_emb)`.

    Tokens [sinusoidal(t), Linear(obs_1..To)] + learned cond pos emb -> dropout -> per-token
    MLP (n_emb -> 4 n_emb, Mish, -> n_emb) (DP's `n_cond_layers=0` encoder). Every token is
    encoded on its own, so without dropout the memory is [`time_token(t)`, `obs_tokens(obs)`]:
    sampling encodes the observations once per policy call, not once per denoising step.
    """

    n_emb: int
    n_obs_steps: int
    p_drop_emb: float = 0.0

    def setup(self) -> None:
        self.cond_obs_emb = dense(self.n_emb)
        self.cond_pos_emb = self.param(
            "cond_pos_emb", nn.initializers.normal(INIT_STD), (1 + self.n_obs_steps, self.n_emb)
        )
        self.Dropout_0 = nn.Dropout(self.p_drop_emb)  # the compact form's name: same masks
        self.fc = dense(4 * self.n_emb)
        self.out = dense(self.n_emb)

    def _mlp(self, x: jax.Array) -> jax.Array:
        return self.out(jax.nn.mish(self.fc(x)))

    def _time(self, timestep: jax.Array, batch: int, dtype: jnp.dtype) -> jax.Array:
        t = sinusoidal_embedding(broadcast_timestep(timestep, batch), self.n_emb)[:, None]
        return t.astype(dtype)  # the network's compute dtype (f32, or bf16), never promoting

    def _check(self, cond: jax.Array) -> None:
        check_shape("cond", cond, (None, self.n_obs_steps, None), "(batch, n_obs_steps, obs_dim)")

    def obs_tokens(self, cond: jax.Array) -> jax.Array:
        """`(B, To, obs_dim) -> (B, To, n_emb)`: the memory's observation tokens (no dropout)."""
        self._check(cond)
        return self._mlp(self.cond_obs_emb(cond) + self.cond_pos_emb[1:])

    def time_token(self, timestep: jax.Array, batch: int, dtype: jnp.dtype) -> jax.Array:
        """Scalar or `(B,)` step -> `(B, 1, n_emb)`: the memory's time token (no dropout)."""
        return self._mlp(self._time(timestep, batch, dtype) + self.cond_pos_emb[:1])

    def __call__(
        self, timestep: jax.Array, cond: jax.Array, *, deterministic: bool = True
    ) -> jax.Array:
        self._check(cond)
        obs_tok = self.cond_obs_emb(cond)
        tokens = jnp.concatenate([self._time(timestep, cond.shape[0], obs_tok.dtype), obs_tok],
                                 axis=1)
        x = self.Dropout_0(tokens + self.cond_pos_emb, deterministic=deterministic)
        return self._mlp(x)


class ActionStem(nn.Module):
    """DP's decoder input `(B, H, A) -> (B, H, n_emb)`: Linear(action) + pos emb -> dropout."""

    n_emb: int
    horizon: int
    p_drop_emb: float = 0.0

    @nn.compact
    def __call__(self, sample: jax.Array, *, deterministic: bool = True) -> jax.Array:
        check_shape("sample", sample, (None, None, None), "(batch, horizon, action_dim)")
        h = sample.shape[1]
        if h > self.horizon:
            raise ValueError(f"sample has {h} steps, more than horizon={self.horizon}")
        pos = self.param("pos_emb", nn.initializers.normal(INIT_STD), (self.horizon, self.n_emb))
        x = dense(self.n_emb, name="input_emb")(sample) + pos[:h]
        return nn.Dropout(self.p_drop_emb)(x, deterministic=deterministic)


def dp_masks(
    horizon: int, n_cond: int, causal_attn: bool
) -> tuple[jax.Array | None, jax.Array | None]:
    """DP's (self mask `(H, H)`, memory mask `(H, 1 + To)`); both None when not causal."""
    if not causal_attn:
        return None, None
    return causal_mask(horizon), memory_mask(horizon, n_cond)


@dataclasses.dataclass(frozen=True)
class TDiffConfig:
    """DP-T sizes (low-dim, obs as cond, time as cond token)."""

    action_dim: int = 2
    obs_dim: int = 20
    horizon: int = 16
    n_obs_steps: int = 2
    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 256
    p_drop_emb: float = 0.0
    p_drop_attn: float = 0.01
    causal_attn: bool = True
    # GELU between the decoder layers' fc and out: "erf" (torch's exact form, DP's) or "tanh"
    # (its approximation, fused into the matmul on a GPU; SamplingOptions.gelu sets
    # it for sampling only)
    gelu: str = "erf"
    # how the decoder layers' attentions form scores and weighted sums (`MultiHeadAttention`):
    # "einsum" (batched matmuls) or "reduce" (fused broadcast products); the same function
    # and parameters (DiffusionConfig.inference_attn_impl sets it for sampling only)
    attn_impl: str = "einsum"

    def __post_init__(self) -> None:
        gelu_is_tanh(self.gelu)
        check_attn_impl(self.attn_impl)
        for name in ("action_dim", "obs_dim", "horizon", "n_obs_steps", "n_layer", "n_head"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_emb % self.n_head:
            raise ValueError(f"n_emb={self.n_emb} must be divisible by n_head={self.n_head}")

    @classmethod
    def pusht(cls, **overrides) -> TDiffConfig:
        """DP low-dim Push-T: 8 layers, 4 heads, 256 embd, horizon 16, 2 obs steps (~9M params)."""
        return dataclasses.replace(cls(), **overrides)

    paper = pusht

    @classmethod
    def quick(cls, **overrides) -> TDiffConfig:
        """Tiny CPU preset for tests and smoke runs."""
        base = cls(horizon=8, n_obs_steps=2, n_layer=2, n_head=2, n_emb=16)
        return dataclasses.replace(base, **overrides)


ConditionKV = tuple[tuple[jax.Array, jax.Array], ...]
"""Per decoder layer, the cross-attention's (keys, values) of the observation tokens, each
`(B, n_obs_steps, heads, n_emb / heads)` (`TransformerForDiffusion.condition_key_values`)."""


class TransformerForDiffusion(nn.Module):
    """`(B, H, A), (B,), (B, To, obs_dim) -> ((B, H, A), WaveletAux((), ()))`: DP-T epsilon net.

    The observations enter only through the decoder layers' cross-attention keys and values,
    token by token. `condition_key_values(cond)` computes their part once; passing it as
    `cond_kv` (with `cond=None`, deterministic) gives the same output while each call encodes
    only the time token: what a sampler needs, since the observations are fixed over the
    denoising steps of one policy call (and under `vmap` over envs the step, hence the time
    token, is shared by all of them).
    """

    config: TDiffConfig

    def setup(self) -> None:
        cfg = self.config
        self.cond = ConditionEncoder(cfg.n_emb, cfg.n_obs_steps, cfg.p_drop_emb)
        self.stem = ActionStem(cfg.n_emb, cfg.horizon, cfg.p_drop_emb)
        self.layer = [DecoderLayer(cfg.n_emb, cfg.n_head, cfg.p_drop_attn, cfg.gelu, cfg.attn_impl)
                      for _ in range(cfg.n_layer)]  # named layer_0 ... layer_{n-1}
        self.ln_f = layer_norm()
        self.head = dense(cfg.action_dim)

    def _check_cond(self, cond: jax.Array, batch: int | None) -> None:
        cfg = self.config
        check_shape("cond", cond, (batch, cfg.n_obs_steps, cfg.obs_dim),
                    "(batch, n_obs_steps, obs_dim)")

    def condition_key_values(self, cond: jax.Array) -> ConditionKV:
        """`(B, To, obs_dim)` -> every layer's cross-attention keys and values of the
        observation tokens (the memory's tokens 1..To), for `__call__(..., cond_kv=...)`."""
        self._check_cond(cond, None)
        obs = self.cond.obs_tokens(cond)
        return tuple(layer.memory_key_values(obs) for layer in self.layer)

    def __call__(
        self,
        sample: jax.Array,
        timestep: jax.Array,
        cond: jax.Array | None,
        *,
        deterministic: bool = True,
        cond_kv: ConditionKV | None = None,
    ) -> tuple[jax.Array, WaveletAux]:
        cfg = self.config
        check_shape("sample", sample, (None, None, cfg.action_dim), "(batch, horizon, action_dim)")
        b = sample.shape[0]
        x = self.stem(sample, deterministic=deterministic)
        n_mem = 1 + cfg.n_obs_steps
        mask, mem_mask = dp_masks(x.shape[1], n_mem, cfg.causal_attn)
        if cond_kv is None:
            if cond is None:
                raise ValueError("pass cond (B, n_obs_steps, obs_dim) or its cond_kv")
            self._check_cond(cond, b)
            memory = self.cond(timestep, cond, deterministic=deterministic)
            kvs = [None] * cfg.n_layer
        else:
            if cond is not None or not deterministic:
                raise ValueError("cond_kv replaces cond (pass cond=None) and needs "
                                 "deterministic=True (no embedding dropout)")
            if len(cond_kv) != cfg.n_layer:
                raise ValueError(f"cond_kv has {len(cond_kv)} layers, the net {cfg.n_layer}")
            time_tok = self.cond.time_token(timestep, b, x.dtype)
            kvs = []
            for layer, (k_obs, v_obs) in zip(self.layer, cond_kv, strict=True):
                check_shape("cond_kv keys", k_obs, (b, cfg.n_obs_steps, cfg.n_head, None),
                            "(batch, n_obs_steps, heads, n_emb / heads)")
                k_t, v_t = layer.memory_key_values(time_tok)
                kvs.append((jnp.concatenate([k_t, k_obs], 1), jnp.concatenate([v_t, v_obs], 1)))
            memory = None
        for layer, kv in zip(self.layer, kvs, strict=True):
            x = layer(x, memory, mask, mem_mask, deterministic=deterministic, memory_kv=kv)
        out = self.head(self.ln_f(x))
        return out, EMPTY_AUX


__all__ = [
    "ActionStem",
    "ConditionEncoder",
    "ConditionKV",
    "TDiffConfig",
    "TransformerForDiffusion",
    "broadcast_timestep",
    "dp_masks",
    "sinusoidal_embedding",
]
