"""Wavelet policy networks: redundant multi-level lifting with learnable P/U, converters, fusers.

`WaveletNet` is the BeT trunk of the official code; `DPWavelet` keeps Diffusion Policy's
condition memory and replaces DP-T's decoder stack with the same lifting network, whose
attention splitters and fusers also cross-attend to the memory. Both return the streams the
wavelet losses need in a `WaveletAux`.

One level, streams all `(B, T, C)` (no downsampling: even and odd are copies):
  analysis   even = odd = splitter(x);  d = odd - P(even);  s = even + U(d)
  converters d' = conv_l(d) per level, s_L' = conv_L(s_L) for the final smooth
  synthesis  (coarse -> fine)  e = s - U_hat(d');  o = d' + P_hat(e);  s_{l-1} = fuser(e, o)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from wpjax import lifting as _lifting
from wpjax.checks import check_rank, check_shape
from wpjax.nn.blocks import (
    INIT_STD,
    MLP,
    ConvBlock,
    CrossAttentionBlock,
    DecoderLayer,
    GPTBlock,
    LiftingStack,
    MLPBlock,
    MultiHeadAttention,
    WaveletAux,
    causal_mask,
    check_attn_impl,
    dense,
    gelu_is_tanh,
    layer_norm,
    lifting_depth,
)
from wpjax.nn.tdiff import ActionStem, ConditionEncoder, dp_masks

Kind = Literal["identity", "mlp", "conv", "attention"]
LiftingKind = Literal["learned", "haar", "db2"]
DilationSchedule = Literal["constant", "exponential"]
FuserKind = Literal["cross", "mean"]
ConvImpl = Literal["conv", "matmul"]

_KINDS = ("identity", "mlp", "conv", "attention")
_LIFTINGS = ("learned", "haar", "db2")
_SCHEDULES = ("constant", "exponential")
_FUSERS = ("cross", "mean")


def level_dilations(
    n_levels: int, dilation: int, schedule: str | tuple[int, ...]
) -> tuple[int, ...]:
    """Per-level P/U dilations, fine -> coarse.

    "constant": `dilation` at every level (official code: 2); "exponential": 2**l for
    l = 0..L-1 (WaveNet; same as `wpjax.lifting.dilation_schedule`); or an explicit tuple.
    """
    if dilation < 1:
        raise ValueError(f"dilation must be >= 1, got {dilation}")
    if isinstance(schedule, tuple):
        if len(schedule) != n_levels or any(int(d) < 1 for d in schedule):
            raise ValueError(
                f"dilation_schedule must be {n_levels} positive ints, got {schedule!r}")
        return tuple(int(d) for d in schedule)
    if schedule not in _SCHEDULES:
        raise ValueError(
            f"dilation_schedule must be one of {_SCHEDULES} or a tuple, got {schedule!r}")
    if schedule == "constant":
        return (dilation,) * n_levels
    return tuple(2**lvl for lvl in range(n_levels))


def _check_lifting_options(cfg) -> None:
    """Shared validation of the lifting fields of WaveletConfig / DPWaveletConfig."""
    for name, allowed in (("splitter", _KINDS), ("converter", _KINDS), ("lifting", _LIFTINGS),
                          ("fuser", _FUSERS)):
        if getattr(cfg, name) not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {getattr(cfg, name)!r}")
    check_attn_impl(cfg.attn_impl)
    if cfg.conv_impl not in _lifting.CONV_IMPLS:
        raise ValueError(f"conv_impl must be one of {_lifting.CONV_IMPLS}, got {cfg.conv_impl!r}")
    if cfg.kernel_size < 2:
        raise ValueError(f"kernel_size must be >= 2, got {cfg.kernel_size}")
    if cfg.lifting_depth is not None and cfg.lifting_depth < 1:
        raise ValueError(f"lifting_depth must be >= 1 or None, got {cfg.lifting_depth}")
    if cfg.lifting != "learned" and not cfg.causal:
        raise ValueError("causal=False (non-causal P/U ablation) needs lifting='learned'")
    cfg.dilations()  # validates dilation and dilation_schedule


# --------------------------------------------------------------------------------------------
# Configs


@dataclasses.dataclass(frozen=True)
class WaveletConfig:
    """WaveletNet (BeT variant) sizes and ablation switches.

    `out_dim`: head width (BeT: n_bins * (1 + action_dim)). `block_size`: window T, which also
    sets the P/U depth ceil((T-1)/((k-1) d)) unless `lifting_depth` is given. `causal=False`
    makes P/U/P_hat/U_hat "same"-padded (Table 5); `lifting="haar"|"db2"` replaces them with
    fixed lifting steps (Table 6) while splitters and converters stay learnable.
    """

    out_dim: int = 640
    block_size: int = 10
    n_levels: int = 4
    n_embd: int = 120
    n_head: int = 6
    embd_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    attn_pdrop: float = 0.1
    kernel_size: int = 3
    dilation: int = 2
    dilation_schedule: DilationSchedule | tuple[int, ...] = "constant"
    lifting_depth: int | None = None
    causal: bool = True
    lifting: LiftingKind = "learned"
    splitter: Kind = "attention"
    converter: Kind = "conv"
    fuser: FuserKind = "cross"
    # "matmul": 1.32x faster train step than "conv" for the BeT kitchen config on an H200
    # (BENCHMARKS.md, GPU session 2); the same function and parameters
    conv_impl: ConvImpl = "matmul"
    # how every attention forms scores and weighted sums (`MultiHeadAttention.impl`):
    # "einsum" or "reduce"; the same function and parameters
    attn_impl: str = "einsum"

    def __post_init__(self) -> None:
        for name in ("out_dim", "block_size", "n_levels", "n_embd", "n_head"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd={self.n_embd} must be divisible by n_head={self.n_head}")
        _check_lifting_options(self)

    def dilations(self) -> tuple[int, ...]:
        """P/U dilation of each level, fine -> coarse."""
        return level_dilations(self.n_levels, self.dilation, self.dilation_schedule)

    @classmethod
    def kitchen(cls, **overrides) -> WaveletConfig:
        """Kitchen: 4 levels, 120 embd, 6 heads, window 10, attn splitter, conv converters."""
        return dataclasses.replace(cls(), **overrides)

    paper = kitchen

    @classmethod
    def carla(cls, **overrides) -> WaveletConfig:
        """Official CARLA: 3 levels, 256 embd, 4 heads, window 10, dropout 0.6 (32 bins x 3)."""
        base = cls(out_dim=96, n_levels=3, n_embd=256, n_head=4,
                   embd_pdrop=0.6, resid_pdrop=0.6, attn_pdrop=0.6)
        return dataclasses.replace(base, **overrides)

    @classmethod
    def quick(cls, **overrides) -> WaveletConfig:
        """Tiny CPU preset for tests and smoke runs."""
        base = cls(out_dim=8, block_size=8, n_levels=2, n_embd=16, n_head=2)
        return dataclasses.replace(base, **overrides)


@dataclasses.dataclass(frozen=True)
class DPWaveletConfig:
    """DP-Wavelet: DP-T's condition memory + a lifting network in place of its decoder stack.

    Levels = `n_levels` or, by default, floor(n_layer / 2) + 1 (official). Attention uses
    `n_head` heads (the official code passes n_emb there by mistake). The default fuser
    `"mean"` is the official one (mean of even/odd -> decoder layer with memory); `"cross"`
    uses the BeT fuser (even attends odd) followed by cross-attention to the memory.
    """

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
    n_levels: int | None = None
    kernel_size: int = 3
    dilation: int = 2
    dilation_schedule: DilationSchedule | tuple[int, ...] = "constant"
    lifting_depth: int | None = None
    causal: bool = True
    lifting: LiftingKind = "learned"
    splitter: Kind = "attention"
    converter: Kind = "conv"
    fuser: FuserKind = "mean"
    # "matmul": 1.30x faster train step than "conv" for the Push-T config on an H100
    # (BENCHMARKS.md, GPU session 3); the same function and parameters
    conv_impl: ConvImpl = "matmul"
    # GELU of every feed-forward (decoder layers, fusers): "erf" (torch's exact form, the
    # official one) or "tanh" (its approximation, fused into the matmul on a GPU;
    # DiffusionConfig.inference_gelu sets it for sampling only), as TDiffConfig.gelu
    gelu: str = "erf"
    # how every attention forms scores and weighted sums, as TDiffConfig.attn_impl
    # (DiffusionConfig.inference_attn_impl sets it for sampling only)
    attn_impl: str = "einsum"

    def __post_init__(self) -> None:
        gelu_is_tanh(self.gelu)
        for name in ("action_dim", "obs_dim", "horizon", "n_obs_steps", "n_layer", "n_head"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_levels is not None and self.n_levels < 1:
            raise ValueError(f"n_levels must be >= 1 or None, got {self.n_levels}")
        if self.n_emb % self.n_head:
            raise ValueError(f"n_emb={self.n_emb} must be divisible by n_head={self.n_head}")
        _check_lifting_options(self)

    @property
    def levels(self) -> int:
        """Number of lifting levels (official: floor(n_layer / 2) + 1, 5 for 8 layers)."""
        return self.n_levels if self.n_levels is not None else math.floor(self.n_layer / 2) + 1

    def dilations(self) -> tuple[int, ...]:
        """P/U dilation of each level, fine -> coarse."""
        return level_dilations(self.levels, self.dilation, self.dilation_schedule)

    @classmethod
    def pusht(cls, **overrides) -> DPWaveletConfig:
        """DP-T's low-dim Push-T settings (horizon 16, 8 layers -> 5 levels, 4 heads, 256 embd)."""
        return dataclasses.replace(cls(), **overrides)

    paper = pusht

    @classmethod
    def quick(cls, **overrides) -> DPWaveletConfig:
        """Tiny CPU preset for tests and smoke runs (2 levels)."""
        base = cls(horizon=8, n_obs_steps=2, n_layer=2, n_head=2, n_emb=16)
        return dataclasses.replace(base, **overrides)


# --------------------------------------------------------------------------------------------
# Sub-networks


class MemoryCrossFuser(nn.Module):
    """BeT fuser plus memory `(B,T,C) x (B,T,C) x (B,S,C) -> (B,T,C)`.

    e + attn(LN e, LN o, mask); + attn(LN, memory, mem_mask); + MLP(LN); all pre-LN residual.
    """

    n_embd: int
    n_head: int
    pdrop: float
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(
        self,
        even: jax.Array,
        odd: jax.Array,
        memory: jax.Array,
        mask: jax.Array | None,
        mem_mask: jax.Array | None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        p, impl = self.pdrop, self.attn_impl
        on = layer_norm("ln_kv")(odd)
        x = even + MultiHeadAttention(self.n_embd, self.n_head, p, p, impl, name="attn")(
            layer_norm("ln1")(even), on, mask, deterministic=deterministic
        )
        x = x + MultiHeadAttention(self.n_embd, self.n_head, p, p, impl, name="cross_attn")(
            layer_norm("ln2")(x), memory, mem_mask, deterministic=deterministic
        )
        y = MLP(self.n_embd, p, gelu=self.gelu, name="mlp")(
            layer_norm("ln3")(x), deterministic=deterministic)
        return x + y


class _Stream(nn.Module):
    """A splitter or converter `(B, T, C) -> (B, T, C)` of one `kind` (see `Kind`).

    identity; mlp = residual LN -> Linear; conv = residual LN -> causal conv (k, d=1);
    attention = pre-LN causal GPT block, or with `memory` a DP decoder layer.
    """

    kind: str
    n_embd: int
    n_head: int
    kernel_size: int
    attn_pdrop: float
    resid_pdrop: float
    conv_impl: str = "conv"
    gelu: str = "erf"
    attn_impl: str = "einsum"

    @nn.compact
    def __call__(self, x, memory=None, mask=None, mem_mask=None, *, deterministic: bool = True):
        if self.kind == "identity":
            return x
        if self.kind == "mlp":
            return MLPBlock(self.n_embd, self.resid_pdrop, name="mlp")(
                x, deterministic=deterministic)
        if self.kind == "conv":
            return ConvBlock(self.n_embd, self.kernel_size, 1, True, skip=True,
                             pdrop=self.resid_pdrop, conv_impl=self.conv_impl,
                             name="conv")(x, deterministic=deterministic)
        if memory is not None:
            return DecoderLayer(self.n_embd, self.n_head, self.attn_pdrop, self.gelu,
                                self.attn_impl, name="decoder")(x, memory, mask, mem_mask,
                                                                deterministic=deterministic)
        return GPTBlock(self.n_embd, self.n_head, self.attn_pdrop, self.resid_pdrop,
                        gelu=self.gelu, attn_impl=self.attn_impl, name="gpt")(
            x, deterministic=deterministic)


class _PU(nn.Module):
    """Learnable predict and update stacks of one level: `P, U: (B, T, C) -> (B, T, C)`."""

    n_embd: int
    depth: int
    kernel_size: int
    dilation: int
    causal: bool
    pdrop: float
    conv_impl: str = "conv"

    def setup(self) -> None:
        args = (self.n_embd, self.depth, self.kernel_size, self.dilation, self.causal, self.pdrop,
                self.conv_impl)
        self.P = LiftingStack(*args)
        self.U = LiftingStack(*args)

    def analyze(self, even, odd, *, deterministic: bool):
        d = odd - self.P(even, deterministic=deterministic)
        return even + self.U(d, deterministic=deterministic), d

    def synthesize(self, s, d, *, deterministic: bool):
        even = s - self.U(d, deterministic=deterministic)
        return even, d + self.P(even, deterministic=deterministic)

    def __call__(self, even, odd, *, deterministic: bool = True):
        return self.analyze(even, odd, deterministic=deterministic)


class WaveletCore(nn.Module):
    """Lifting network `(B, T, C) [, memory (B, S, C)] -> ((B, T, C), WaveletAux)`.

    Without memory it is the BeT WaveletNet body; with memory (DP-Wavelet) attention splitters
    and fusers are DP decoder layers that also cross-attend to the memory under `mem_mask`.
    `mask` is the self-attention mask for the memory case (DP's causal mask or None).
    `gelu` is the GELU form of every feed-forward in it ("erf", the official, or "tanh");
    `attn_impl` is every attention's `MultiHeadAttention.impl`.
    """

    n_embd: int
    n_head: int
    dilations: tuple[int, ...]
    length: int
    kernel_size: int = 3
    lifting_depth: int | None = None
    causal: bool = True
    lifting: str = "learned"
    splitter: str = "attention"
    converter: str = "conv"
    fuser: str = "cross"
    attn_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    conv_impl: str = "conv"
    gelu: str = "erf"
    attn_impl: str = "einsum"

    def _depth(self, dil: int) -> int:
        if self.lifting_depth is not None:
            return self.lifting_depth
        return lifting_depth(self.length, self.kernel_size, dil)

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        memory: jax.Array | None = None,
        mask: jax.Array | None = None,
        mem_mask: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> tuple[jax.Array, WaveletAux]:
        check_rank("x", x, 3, "(batch, time, channels)")
        n_levels = len(self.dilations)
        det = deterministic
        stream = dict(n_embd=self.n_embd, n_head=self.n_head, kernel_size=self.kernel_size,
                      attn_pdrop=self.attn_pdrop, resid_pdrop=self.resid_pdrop,
                      conv_impl=self.conv_impl, gelu=self.gelu, attn_impl=self.attn_impl)
        if memory is None:
            mask = causal_mask(x.shape[1])  # BeT blocks are always causal
        fixed = None if self.lifting == "learned" else _lifting.fixed_level(self.lifting)

        def pu(prefix: str, lvl: int) -> _PU:
            return _PU(self.n_embd, self._depth(self.dilations[lvl]), self.kernel_size,
                       self.dilations[lvl], self.causal, self.resid_pdrop, self.conv_impl,
                       name=f"{prefix}_{lvl}")

        # Analysis, fine -> coarse.
        smooth, details = x, []
        for lvl in range(n_levels):
            even = _Stream(self.splitter, **stream, name=f"splitter_{lvl}")(
                smooth, memory, mask, mem_mask, deterministic=det
            )
            odd = even
            if fixed is None:
                smooth, d = pu("analysis", lvl).analyze(even, odd, deterministic=det)
            else:
                smooth, d = _lifting.fixed_level_analyze(
                    fixed, even, odd, dilation=self.dilations[lvl])
            details.append(d)

        # Converters: one per detail, one for the final smooth.
        details = [
            _Stream(self.converter, **stream, name=f"converter_{lvl}")(d, deterministic=det)
            for lvl, d in enumerate(details)
        ]
        smooth = _Stream(self.converter, **stream, name=f"converter_{n_levels}")(
            smooth, deterministic=det
        )

        # Synthesis, coarse -> fine; each fuser output is the next finer level's smooth.
        approx = [smooth]
        for lvl in reversed(range(n_levels)):
            d = details[lvl]
            if fixed is None:
                even, odd = pu("synthesis", lvl).synthesize(smooth, d, deterministic=det)
            else:
                even, odd = _lifting.fixed_level_synthesize(
                    fixed, smooth, d, dilation=self.dilations[lvl])
            smooth = self._fuse(lvl, even, odd, memory, mask, mem_mask, det)
            approx.append(smooth)
        return smooth, WaveletAux(details=tuple(details), approx=tuple(approx))

    def _fuse(self, lvl, even, odd, memory, mask, mem_mask, det):
        name, gelu, impl = f"fuser_{lvl}", self.gelu, self.attn_impl
        p_attn, p_res = self.attn_pdrop, self.resid_pdrop
        if memory is None:
            if self.fuser == "cross":
                return CrossAttentionBlock(self.n_embd, self.n_head, p_attn, p_res, gelu=gelu,
                                           attn_impl=impl, name=name)(
                    even, odd, mask, deterministic=det)
            return GPTBlock(self.n_embd, self.n_head, p_attn, p_res, gelu=gelu, attn_impl=impl,
                            name=name)(0.5 * (even + odd), deterministic=det)
        if self.fuser == "cross":
            return MemoryCrossFuser(self.n_embd, self.n_head, p_attn, gelu, impl, name=name)(
                even, odd, memory, mask, mem_mask, deterministic=det)
        return DecoderLayer(self.n_embd, self.n_head, p_attn, gelu, impl, name=name)(
            0.5 * (even + odd), memory, mask, mem_mask, deterministic=det)


# --------------------------------------------------------------------------------------------
# Trunks


class WaveletNet(nn.Module):
    """BeT wavelet trunk `(B, T, in_dim) -> ((B, T, out_dim), WaveletAux)`, T <= block_size.

    Stem Linear + learned pos emb + dropout -> `WaveletCore` -> LN -> Linear(out_dim, no bias).
    """

    config: WaveletConfig

    @nn.compact
    def __call__(self, x: jax.Array, *, deterministic: bool = True) -> tuple[jax.Array, WaveletAux]:
        cfg = self.config
        check_shape("x", x, (None, None, None), "(batch, time, in_dim)")
        t = x.shape[1]
        if t > cfg.block_size:
            raise ValueError(f"x has {t} time steps, more than block_size={cfg.block_size}")
        pos = self.param("pos_emb", nn.initializers.normal(INIT_STD), (cfg.block_size, cfg.n_embd))
        h = dense(cfg.n_embd, name="tok_emb")(x) + pos[:t]
        h = nn.Dropout(cfg.embd_pdrop)(h, deterministic=deterministic)
        h, aux = WaveletCore(
            cfg.n_embd, cfg.n_head, cfg.dilations(), cfg.block_size, cfg.kernel_size,
            cfg.lifting_depth, cfg.causal, cfg.lifting, cfg.splitter, cfg.converter, cfg.fuser,
            cfg.attn_pdrop, cfg.resid_pdrop, cfg.conv_impl, attn_impl=cfg.attn_impl,
            name="core",
        )(h, deterministic=deterministic)
        out = dense(cfg.out_dim, use_bias=False, name="head")(layer_norm("ln_f")(h))
        return out, aux


class DPWavelet(nn.Module):
    """DP-Wavelet epsilon net `(B, H, A), (B,), (B, To, obs_dim) -> ((B, H, A), WaveletAux)`."""

    config: DPWaveletConfig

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
        h, aux = WaveletCore(
            cfg.n_emb, cfg.n_head, cfg.dilations(), cfg.horizon, cfg.kernel_size,
            cfg.lifting_depth, cfg.causal, cfg.lifting, cfg.splitter, cfg.converter, cfg.fuser,
            cfg.p_drop_attn, cfg.p_drop_attn, cfg.conv_impl, cfg.gelu, cfg.attn_impl,
            name="core",
        )(x, memory, mask, mem_mask, deterministic=deterministic)
        out = dense(cfg.action_dim, name="head")(layer_norm("ln_f")(h))
        return out, aux


def count_params(variables) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(jnp.size(p) for p in jax.tree.leaves(variables)))


__all__ = [
    "DPWavelet",
    "DPWaveletConfig",
    "MemoryCrossFuser",
    "WaveletAux",
    "WaveletConfig",
    "WaveletCore",
    "WaveletNet",
    "count_params",
    "level_dilations",
]
