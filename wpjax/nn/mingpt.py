"""MinGPT, the Behavior Transformer's trunk: causal GPT over a window of observations."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax

from wpjax.checks import check_rank
from wpjax.nn.blocks import (
    EMPTY_AUX,
    INIT_STD,
    GPTBlock,
    WaveletAux,
    check_attn_impl,
    dense,
    layer_norm,
)


@dataclasses.dataclass(frozen=True)
class MinGPTConfig:
    """MinGPT sizes; `out_dim` is the head width (BeT: n_bins * (1 + action_dim))."""

    out_dim: int = 640
    block_size: int = 10
    n_layer: int = 6
    n_head: int = 6
    n_embd: int = 120
    embd_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    attn_pdrop: float = 0.1
    # how the blocks' attentions form scores and weighted sums (`MultiHeadAttention.impl`):
    # "einsum" (batched matmuls) or "reduce" (fused broadcast products); the same function
    # and parameters
    attn_impl: str = "einsum"

    def __post_init__(self) -> None:
        check_attn_impl(self.attn_impl)
        for name in ("out_dim", "block_size", "n_layer", "n_head", "n_embd"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd={self.n_embd} must be divisible by n_head={self.n_head}")

    @classmethod
    def kitchen(cls, **overrides) -> MinGPTConfig:
        """BeT kitchen: 6 layers, 6 heads, 120 embd, window 10 (64 bins x (1 + 9))."""
        return dataclasses.replace(cls(), **overrides)

    paper = kitchen

    @classmethod
    def carla(cls, **overrides) -> MinGPTConfig:
        """BeT CARLA: 3 layers, 4 heads, 256 embd, dropout 0.6 (32 bins x (1 + 2))."""
        base = cls(out_dim=96, n_layer=3, n_head=4, n_embd=256,
                   embd_pdrop=0.6, resid_pdrop=0.6, attn_pdrop=0.6)
        return dataclasses.replace(base, **overrides)

    @classmethod
    def quick(cls, **overrides) -> MinGPTConfig:
        """Tiny CPU preset for tests and smoke runs."""
        base = cls(out_dim=8, block_size=8, n_layer=2, n_head=2, n_embd=16)
        return dataclasses.replace(base, **overrides)


class MinGPT(nn.Module):
    """`(B, T, in_dim) -> ((B, T, out_dim), WaveletAux((), ()))`, T <= block_size; causal."""

    config: MinGPTConfig

    @nn.compact
    def __call__(self, x: jax.Array, *, deterministic: bool = True) -> tuple[jax.Array, WaveletAux]:
        cfg = self.config
        check_rank("x", x, 3, "(batch, time, in_dim)")
        if x.ndim != 3:
            raise ValueError(f"x must have shape (batch, time, in_dim), got {x.shape}")
        t = x.shape[1]
        if t > cfg.block_size:
            raise ValueError(f"x has {t} time steps, more than block_size={cfg.block_size}")
        pos = self.param(
            "pos_emb", nn.initializers.normal(INIT_STD), (cfg.block_size, cfg.n_embd)
        )
        h = dense(cfg.n_embd, name="tok_emb")(x) + pos[:t]
        h = nn.Dropout(cfg.embd_pdrop)(h, deterministic=deterministic)
        for i in range(cfg.n_layer):
            h = GPTBlock(cfg.n_embd, cfg.n_head, cfg.attn_pdrop, cfg.resid_pdrop,
                         attn_impl=cfg.attn_impl, name=f"block_{i}")(h, deterministic=deterministic)
        out = dense(cfg.out_dim, use_bias=False, name="head")(layer_norm("ln_f")(h))
        return out, EMPTY_AUX


__all__ = ["MinGPT", "MinGPTConfig"]
