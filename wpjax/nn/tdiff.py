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
    MLP (n_emb -> 4 n_emb, Mish, -> n_emb) (DP's `n_cond_layers=0` encoder).
    """

    n_emb: int
    n_obs_steps: int
    p_drop_emb: float = 0.0

    @nn.compact
    def __call__(
        self, timestep: jax.Array, cond: jax.Array, *, deterministic: bool = True
    ) -> jax.Array:
        check_shape("cond", cond, (None, self.n_obs_steps, None), "(batch, n_obs_steps, obs_dim)")
        b = cond.shape[0]
        obs_tok = dense(self.n_emb, name="cond_obs_emb")(cond)
        t_tok = sinusoidal_embedding(broadcast_timestep(timestep, b), self.n_emb)[:, None]
        # in the network's compute dtype (float32, or bf16 at sampling time), never promoting
        tokens = jnp.concatenate([t_tok.astype(obs_tok.dtype), obs_tok], axis=1)
        pos = self.param(
            "cond_pos_emb", nn.initializers.normal(INIT_STD), (1 + self.n_obs_steps, self.n_emb)
        )
        x = nn.Dropout(self.p_drop_emb)(tokens + pos, deterministic=deterministic)
        x = dense(4 * self.n_emb, name="fc")(x)
        return dense(self.n_emb, name="out")(jax.nn.mish(x))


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
    # (its approximation, fused into the matmul on a GPU; DiffusionConfig.inference_gelu sets
    # it for sampling only)
    gelu: str = "erf"

    def __post_init__(self) -> None:
        gelu_is_tanh(self.gelu)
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


class TransformerForDiffusion(nn.Module):
    """`(B, H, A), (B,), (B, To, obs_dim) -> ((B, H, A), WaveletAux((), ()))`: DP-T epsilon net."""

    config: TDiffConfig

    @nn.compact
    def __call__(
        self,
        sample: jax.Array,
        timestep: jax.Array,
        cond: jax.Array,
        *,
        deterministic: bool = True,
    ) -> tuple[jax.Array, WaveletAux]:
        cfg = self.config
        check_shape("sample", sample, (None, None, cfg.action_dim), "(batch, horizon, action_dim)")
        check_shape("cond", cond, (sample.shape[0], cfg.n_obs_steps, cfg.obs_dim),
                    "(batch, n_obs_steps, obs_dim)")
        memory = ConditionEncoder(cfg.n_emb, cfg.n_obs_steps, cfg.p_drop_emb, name="cond")(
            timestep, cond, deterministic=deterministic
        )
        x = ActionStem(cfg.n_emb, cfg.horizon, cfg.p_drop_emb, name="stem")(
            sample, deterministic=deterministic
        )
        mask, mem_mask = dp_masks(x.shape[1], memory.shape[1], cfg.causal_attn)
        for i in range(cfg.n_layer):
            x = DecoderLayer(cfg.n_emb, cfg.n_head, cfg.p_drop_attn, cfg.gelu, name=f"layer_{i}")(
                x, memory, mask, mem_mask, deterministic=deterministic
            )
        out = dense(cfg.action_dim, name="head")(layer_norm("ln_f")(x))
        return out, EMPTY_AUX


__all__ = [
    "ActionStem",
    "ConditionEncoder",
    "TDiffConfig",
    "TransformerForDiffusion",
    "broadcast_timestep",
    "dp_masks",
    "sinusoidal_embedding",
]
