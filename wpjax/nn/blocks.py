"""Building blocks shared by every trunk: attention, MLP, causal conv blocks.

All modules take `(B, T, C)` arrays, use the dropout rng name `"dropout"` and a
`deterministic` call argument. Every module with dropout also takes `dropout`, a
`wpjax.nn.dropout.DropoutStream`: given, its masks come from the stream (site by site, in
call order) instead of Flax's per-site rngs (the wavelet trunks draw all their masks this
way). Initialisation follows minGPT / Diffusion Policy: Linear and conv weights ~ N(0, 0.02),
biases 0, LayerNorm (1, 0). Parameters named `kernel` are the ones the official code
weight-decays (Linear and Conv1d weights).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from wpjax.checks import check_rank
from wpjax.lifting import causal_conv1d
from wpjax.nn.dropout import DropoutStream, apply_dropout

INIT_STD = 0.02
_w_init = nn.initializers.normal(stddev=INIT_STD)


class WaveletAux(NamedTuple):
    """Streams the wavelet losses need; empty tuples for trunks without a lifting scheme.

    details: converted details d_l' (one `(B, T, C)` per level, fine -> coarse).
    approx: [converted final smooth, fuser outputs coarse -> fine], each `(B, T, C)`.
    """

    details: tuple[jax.Array, ...] = ()
    approx: tuple[jax.Array, ...] = ()


EMPTY_AUX = WaveletAux((), ())


def dense(features: int, *, use_bias: bool = True, name: str | None = None) -> nn.Dense:
    """Linear layer `(..., C_in) -> (..., features)` with minGPT's N(0, 0.02) init."""
    return nn.Dense(
        features, use_bias=use_bias, kernel_init=_w_init, bias_init=nn.initializers.zeros,
        name=name,
    )


def layer_norm(name: str | None = None) -> nn.LayerNorm:
    """LayerNorm over channels with torch's epsilon (1e-5)."""
    return nn.LayerNorm(epsilon=1e-5, name=name)


GELUS = ("erf", "tanh")


def gelu_is_tanh(gelu: str) -> bool:
    """True for GELU's tanh approximation, False for the exact erf form; else a ValueError."""
    if gelu not in GELUS:
        raise ValueError(f"gelu must be one of {GELUS}, got {gelu!r}")
    return gelu == "tanh"


ATTN_IMPLS = ("einsum", "reduce")


def check_attn_impl(impl: str) -> str:
    """`impl` if it is one of `ATTN_IMPLS`, else a ValueError naming the choices."""
    if impl not in ATTN_IMPLS:
        raise ValueError(f"attn_impl must be one of {ATTN_IMPLS}, got {impl!r}")
    return impl


def causal_mask(t: int) -> jax.Array:
    """Boolean `(T, T)` mask, True where query t may attend key s, i.e. s <= t."""
    return jnp.tril(jnp.ones((t, t), dtype=bool))


def memory_mask(t: int, s: int) -> jax.Array:
    """Boolean `(T, S)` DP memory mask: action t sees memory s <= t + 1 (token 0 is time)."""
    return jnp.arange(t)[:, None] >= jnp.arange(s)[None, :] - 1


def lifting_depth(length: int, kernel_size: int, dilation: int) -> int:
    """P/U stack depth ceil((T-1) / ((k-1) d)), at least 1: the receptive field spans T."""
    if length < 1 or kernel_size < 2 or dilation < 1:
        raise ValueError(
            f"length >= 1, kernel_size >= 2, dilation >= 1 required, got "
            f"length={length}, kernel_size={kernel_size}, dilation={dilation}"
        )
    return max(1, math.ceil((length - 1) / ((kernel_size - 1) * dilation)))


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention `(B, Tq, C), (B, Tk, C) -> (B, Tq, C)` with separate q/k/v.

    `mask` is boolean, broadcastable to `(B, heads, Tq, Tk)`, True = attend. Masked logits are
    set to the dtype minimum, so their softmax weight is exactly 0 (masks stay exact).
    `key_values(x_kv)` is the keys and values alone, each `(B, Tk, heads, C / heads)`; passing
    them back as `kv` (with `x_kv=None`) attends to them without projecting again, e.g. to a
    condition memory that several calls share.
    `impl` is how the scores and the weighted sum are formed (same function, same
    parameters, same dropout masks): "einsum", two batched matmuls over (batch, heads), or
    "reduce", broadcast products summed in float32 in the `(B, T, heads, C / heads)` layout the
    projections produce, so that no transposes or tiny batched matmuls run (for the few
    tokens a policy attends over; `reduce_attention`).
    """

    n_embd: int
    n_head: int
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    impl: str = "einsum"

    def setup(self) -> None:
        if self.n_embd % self.n_head != 0:
            raise ValueError(
                f"n_embd={self.n_embd} must be divisible by n_head={self.n_head}"
            )
        check_attn_impl(self.impl)
        self.query = dense(self.n_embd)
        self.key = dense(self.n_embd)
        self.value = dense(self.n_embd)
        self.proj = dense(self.n_embd)
        # named as the compact form named them, so dropout draws the same masks
        self.Dropout_0 = nn.Dropout(self.attn_pdrop)
        self.Dropout_1 = nn.Dropout(self.resid_pdrop)

    def key_values(self, x_kv: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`(B, Tk, C)` -> keys, values, each `(B, Tk, heads, C / heads)`."""
        b, tk, _ = x_kv.shape
        h, hs = self.n_head, self.n_embd // self.n_head
        return (self.key(x_kv).reshape(b, tk, h, hs), self.value(x_kv).reshape(b, tk, h, hs))

    def __call__(
        self,
        x_q: jax.Array,
        x_kv: jax.Array | None,
        mask: jax.Array | None = None,
        *,
        deterministic: bool = True,
        kv: tuple[jax.Array, jax.Array] | None = None,
        dropout: DropoutStream | None = None,
    ) -> jax.Array:
        if (x_kv is None) == (kv is None):
            raise ValueError("pass exactly one of x_kv (to project) and kv (projected)")
        b, tq, _ = x_q.shape
        h, hs = self.n_head, self.n_embd // self.n_head
        q = self.query(x_q).reshape(b, tq, h, hs)
        k, v = self.key_values(x_kv) if kv is None else kv
        def drop_weights(a):
            return apply_dropout(self.Dropout_0, a, deterministic=deterministic, stream=dropout)

        if self.impl == "reduce":
            y = reduce_attention(q, k, v, mask, dropout=None if deterministic else drop_weights)
        else:
            logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(hs)
            if mask is not None:
                logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
            att = drop_weights(jax.nn.softmax(logits, axis=-1))
            y = jnp.einsum("bhqk,bkhd->bqhd", att, v)
        return apply_dropout(self.Dropout_1, self.proj(y.reshape(b, tq, self.n_embd)),
                             deterministic=deterministic, stream=dropout)


def reduce_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: jax.Array | None = None,
    *,
    dropout: Callable[[jax.Array], jax.Array] | None = None,
) -> jax.Array:
    """Softmax attention `(B, Tq, H, D), (B, Tk, H, D), (B, Tk, H, D) -> (B, Tq, H, D)`.

    The scores sum q * k over D and the output sums weights * v over Tk as broadcast
    products, in float32, in the layout the projections produce: XLA fuses each into one
    reduction, with no transposes to a (batch, heads) layout and no batched matmuls of a few
    rows each. `mask` (True = attend) broadcasts to `(B, H, Tq, Tk)`, as in
    `MultiHeadAttention`; masked scores get float32's minimum, so their weight is exactly 0.
    `dropout` is applied to the weights in the `(B, H, Tq, Tk)` layout (the same masks as the
    einsum form draws). Output in q's dtype.
    """
    check_rank("q", q, 4, "(batch, q_time, heads, head_dim)")
    b, tq, h, d = q.shape
    tk = k.shape[1]
    for name, a in (("k", k), ("v", v)):
        if a.shape != (b, tk, h, d):
            raise ValueError(f"{name} must have shape (batch={b}, k_time={tk}, heads={h}, "
                             f"head_dim={d}) to match q {q.shape} and k, got {a.shape}")
    f32 = jnp.float32
    # scores (B, Tq, H, Tk): Tk minor, so the softmax below reduces contiguous rows
    kt = jnp.swapaxes(k, 1, 2).astype(f32)  # (B, H, Tk, D), read in place by the fusion
    logits = jnp.sum(q.astype(f32)[:, :, :, None, :] * kt[:, None], axis=-1) / math.sqrt(d)
    if mask is not None:
        m = jnp.broadcast_to(jnp.asarray(mask, bool), (b, h, tq, tk))
        logits = jnp.where(jnp.swapaxes(m, 1, 2), logits, jnp.finfo(f32).min)
    att = jax.nn.softmax(logits, axis=-1)
    if dropout is not None:
        att = jnp.swapaxes(dropout(jnp.swapaxes(att, 1, 2)), 1, 2)
    vt = jnp.swapaxes(v, 1, 2).astype(f32)  # (B, H, Tk, D)
    y = jnp.sum(att[..., None] * vt[:, None], axis=3)  # (B, Tq, H, D)
    return y.astype(q.dtype)


class MLP(nn.Module):
    """minGPT feed-forward `(B, T, C) -> (B, T, C)`: Linear(4C) -> GELU -> Linear(C) -> dropout.

    `gelu`: torch's exact ``"erf"`` form (its nn.GELU default) or its ``"tanh"`` approximation.
    """

    n_embd: int
    resid_pdrop: float = 0.1
    hidden_mult: int = 4
    gelu: str = "erf"

    @nn.compact
    def __call__(
        self, x: jax.Array, *, deterministic: bool = True, dropout: DropoutStream | None = None
    ) -> jax.Array:
        y = dense(self.hidden_mult * self.n_embd, name="fc")(x)
        y = nn.gelu(y, approximate=gelu_is_tanh(self.gelu))
        y = dense(self.n_embd, name="out")(y)
        return apply_dropout(nn.Dropout(self.resid_pdrop), y, deterministic=deterministic,
                             stream=dropout)


class GPTBlock(nn.Module):
    """Pre-LN GPT block `(B, T, C) -> (B, T, C)`: x + causal attn(LN x), then x + MLP(LN x)."""

    n_embd: int
    n_head: int
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    causal: bool = True
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(
        self, x: jax.Array, *, deterministic: bool = True, dropout: DropoutStream | None = None
    ) -> jax.Array:
        check_rank("x", x, 3, "(batch, time, channels)")
        mask = causal_mask(x.shape[1]) if self.causal else None
        h = layer_norm("ln1")(x)
        x = x + MultiHeadAttention(
            self.n_embd, self.n_head, self.attn_pdrop, self.resid_pdrop, self.attn_impl,
            name="attn")(h, h, mask, deterministic=deterministic, dropout=dropout)
        return x + MLP(self.n_embd, self.resid_pdrop, gelu=self.gelu, name="mlp")(
            layer_norm("ln2")(x), deterministic=deterministic, dropout=dropout
        )


class CrossAttentionBlock(nn.Module):
    """Pre-LN cross-attention block `(B, T, C) x (B, S, C) -> (B, T, C)` (the BeT fuser).

    q + attn(Q = LN1(q), K = V = LN2(kv)), then q + MLP(LN3(q)). With `causal=True` (needs
    T == S) query t only sees kv s <= t; `mask` overrides it with any boolean `(T, S)` mask.
    """

    n_embd: int
    n_head: int
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    causal: bool = True
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(
        self,
        q: jax.Array,
        kv: jax.Array,
        mask: jax.Array | None = None,
        *,
        deterministic: bool = True,
        dropout: DropoutStream | None = None,
    ) -> jax.Array:
        check_rank("q", q, 3, "(batch, time, channels)")
        check_rank("kv", kv, 3, "(batch, time, channels)")
        if mask is None and self.causal:
            if q.shape[1] != kv.shape[1]:
                raise ValueError(
                    f"causal cross-attention needs q and kv of equal length, got "
                    f"q {q.shape} and kv {kv.shape}"
                )
            mask = causal_mask(q.shape[1])
        kvn = layer_norm("ln2")(kv)
        q = q + MultiHeadAttention(
            self.n_embd, self.n_head, self.attn_pdrop, self.resid_pdrop, self.attn_impl,
            name="attn")(layer_norm("ln1")(q), kvn, mask, deterministic=deterministic,
                         dropout=dropout)
        return q + MLP(self.n_embd, self.resid_pdrop, gelu=self.gelu, name="mlp")(
            layer_norm("ln3")(q), deterministic=deterministic, dropout=dropout
        )


class DecoderLayer(nn.Module):
    """torch `TransformerDecoderLayer(norm_first=True, gelu)` `(B, T, C) x (B, S, C) -> (B, T, C)`.

    x + drop(SA(LN1 x, mask)); x + drop(CA(LN2 x, memory, memory_mask)); x + FFN(LN3 x) with
    FFN = Linear(4C) -> GELU -> drop -> Linear(C) -> drop; memory is not normalised (as torch).
    Every dropout, attention weights included, uses `pdrop` (DP's p_drop_attn). `gelu` is
    torch's exact ``"erf"`` form, or ``"tanh"``: its approximation, which XLA fuses into the
    `fc` matmul on a GPU (cuBLASLt epilogue) instead of a pass over the 4C-wide activations.
    `memory_key_values(memory)` projects the memory for the cross-attention once; pass the
    result as `memory_kv` (with `memory=None`) to reuse it (the same layer, same numbers).
    `attn_impl` is both attentions' `MultiHeadAttention.impl`.
    """

    n_embd: int
    n_head: int
    pdrop: float = 0.1
    gelu: str = "erf"
    attn_impl: str = "einsum"

    def setup(self) -> None:
        p, impl = self.pdrop, self.attn_impl
        self.ln1 = layer_norm()
        self.self_attn = MultiHeadAttention(self.n_embd, self.n_head, p, p, impl)
        self.ln2 = layer_norm()
        self.cross_attn = MultiHeadAttention(self.n_embd, self.n_head, p, p, impl)
        self.ln3 = layer_norm()
        self.fc = dense(4 * self.n_embd)
        self.out = dense(self.n_embd)
        self.Dropout_0 = nn.Dropout(p)  # the compact form's names: the same dropout masks
        self.Dropout_1 = nn.Dropout(p)

    def memory_key_values(self, memory: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`(B, S, C)` memory -> the cross-attention's keys and values `(B, S, heads, C/heads)`."""
        check_rank("memory", memory, 3, "(batch, cond_tokens, channels)")
        return self.cross_attn.key_values(memory)

    def __call__(
        self,
        x: jax.Array,
        memory: jax.Array | None,
        mask: jax.Array | None = None,
        mem_mask: jax.Array | None = None,
        *,
        deterministic: bool = True,
        memory_kv: tuple[jax.Array, jax.Array] | None = None,
        dropout: DropoutStream | None = None,
    ) -> jax.Array:
        check_rank("x", x, 3, "(batch, time, channels)")
        if memory is not None:
            check_rank("memory", memory, 3, "(batch, cond_tokens, channels)")
        det, drop = deterministic, dropout
        h = self.ln1(x)
        x = x + self.self_attn(h, h, mask, deterministic=det, dropout=drop)
        x = x + self.cross_attn(self.ln2(x), memory, mem_mask, deterministic=det, kv=memory_kv,
                                dropout=drop)
        h = nn.gelu(self.fc(self.ln3(x)), approximate=gelu_is_tanh(self.gelu))
        h = apply_dropout(self.Dropout_0, h, deterministic=det, stream=drop)
        h = apply_dropout(self.Dropout_1, self.out(h), deterministic=det, stream=drop)
        return x + h


class CausalConv(nn.Module):
    """Dilated conv `(..., T, C_in) -> (..., T, features)`; left-padded if causal, else "same".

    `impl`: "conv" (`lax.conv_general_dilated`) or "matmul" (same sum as one matmul of shifted
    copies; see `wpjax.lifting.causal_conv1d`). Parameters are the same for both.
    """

    features: int
    kernel_size: int = 3
    dilation: int = 1
    causal: bool = True
    use_bias: bool = True
    impl: str = "conv"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        check_rank("x", x, 2, "(..., time, channels)")
        kernel = self.param(
            "kernel", _w_init, (self.kernel_size, x.shape[-1], self.features), jnp.float32
        )
        y = causal_conv1d(x, kernel, dilation=self.dilation, causal=self.causal, impl=self.impl)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        return y


class ConvBlock(nn.Module):
    """LN -> conv -> dropout `(B, T, C) -> (B, T, C)`, residual when `skip` (CausalConvBlock)."""

    n_embd: int
    kernel_size: int = 3
    dilation: int = 1
    causal: bool = True
    skip: bool = True
    pdrop: float = 0.1
    conv_impl: str = "conv"

    @nn.compact
    def __call__(
        self, x: jax.Array, *, deterministic: bool = True, dropout: DropoutStream | None = None
    ) -> jax.Array:
        y = CausalConv(self.n_embd, self.kernel_size, self.dilation, self.causal,
                       impl=self.conv_impl, name="conv")(layer_norm("ln")(x))
        y = apply_dropout(nn.Dropout(self.pdrop), y, deterministic=deterministic, stream=dropout)
        return x + y if self.skip else y


class MLPBlock(nn.Module):
    """Residual x + dropout(Linear(LN x)) `(B, T, C) -> (B, T, C)` (official: no nonlinearity)."""

    n_embd: int
    pdrop: float = 0.1

    @nn.compact
    def __call__(
        self, x: jax.Array, *, deterministic: bool = True, dropout: DropoutStream | None = None
    ) -> jax.Array:
        y = dense(self.n_embd, name="fc")(layer_norm("ln")(x))
        return x + apply_dropout(nn.Dropout(self.pdrop), y, deterministic=deterministic,
                                 stream=dropout)


__all__ = [
    "ATTN_IMPLS",
    "EMPTY_AUX",
    "INIT_STD",
    "MLP",
    "CausalConv",
    "ConvBlock",
    "CrossAttentionBlock",
    "DecoderLayer",
    "GPTBlock",
    "MLPBlock",
    "MultiHeadAttention",
    "WaveletAux",
    "causal_mask",
    "check_attn_impl",
    "dense",
    "layer_norm",
    "lifting_depth",
    "memory_mask",
    "reduce_attention",
]
