"""Wavelet policy networks: redundant multi-level lifting with learnable P/U, converters, fusers.

`WaveletNet` is the BeT trunk of the official code; `DPWavelet` keeps Diffusion Policy's
condition memory and replaces DP-T's decoder stack with the same lifting network
(`wpjax.nn.wavelet_core.WaveletCore`), whose attention splitters and fusers also
cross-attend to the memory. Both return the streams the wavelet losses need in a
`WaveletAux`. Their lifting options are one set of fields (`LiftingOptions`) shared by
`WaveletConfig` and `DPWaveletConfig`.

The core's parameters are stacked by level and by layer (`wavelet_core`'s docstring has the
tree); `convert_params` maps a tree of the earlier per-level layout (`core/splitter_0`,
`core/analysis_0/P/layer_0`, ...) onto it.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from wpjax import lifting as _lifting
from wpjax.checks import check_shape
from wpjax.nn.blocks import INIT_STD, WaveletAux, check_attn_impl, dense, gelu_is_tanh, layer_norm
from wpjax.nn.tdiff import ActionStem, ConditionEncoder, dp_masks
from wpjax.nn.wavelet_core import FUSERS, KINDS, LIFTINGS, MemoryCrossFuser, WaveletCore

Kind = Literal["identity", "mlp", "conv", "attention"]
LiftingKind = Literal["learned", "haar", "db2"]
DilationSchedule = Literal["constant", "exponential"]
FuserKind = Literal["cross", "mean"]
ConvImpl = Literal["conv", "matmul"]

_SCHEDULES = ("constant", "exponential")


# --------------------------------------------------------------------------------------------
# Configs


@dataclasses.dataclass(frozen=True)
class LiftingOptions:
    """The lifting network's fields, shared by `WaveletConfig` and `DPWaveletConfig`.

    `kernel_size`, `dilation`, `dilation_schedule` ("constant" = `dilation` at every level,
    "exponential" = 2**l, or a tuple): P/U convolutions per level; `lifting_depth`: P/U layers
    per level, None = ceil((T-1)/((k-1) d)), T the window or horizon; `causal=False` makes
    P/U/P_hat/U_hat "same"-padded (Table 5); `lifting="haar"|"db2"` replaces them with fixed
    lifting steps (Table 6) while splitters and converters stay learnable; `splitter`,
    `converter`: kind of each (`Kind`); `fuser`: "cross" (even attends odd) or "mean".
    Execution only (the same function and parameters): `conv_impl`, the form of every
    dilated conv (`wpjax.lifting.causal_conv1d`); `attn_impl`, every attention's
    (`MultiHeadAttention.impl`); `unroll`, levels and P/U layers as Python loops instead of
    `lax.scan` (a larger program that compiles longer).
    """

    kernel_size: int = 3
    dilation: int = 2
    dilation_schedule: DilationSchedule | tuple[int, ...] = "constant"
    lifting_depth: int | None = None
    causal: bool = True
    lifting: LiftingKind = "learned"
    splitter: Kind = "attention"
    converter: Kind = "conv"
    fuser: FuserKind = "cross"
    # "matmul": a faster train step than "conv" for both paper configs, seeds vmapped or not
    # (BENCHMARKS.md, "Wavelet trunks against their baselines")
    conv_impl: ConvImpl = "matmul"
    # "einsum" or "reduce" (`MultiHeadAttention.impl`)
    attn_impl: str = "einsum"
    unroll: bool = False

    def __post_init__(self) -> None:
        raise TypeError("LiftingOptions is the shared base of the trunks' configs; use "
                        "WaveletConfig or DPWaveletConfig")

    @property
    def levels(self) -> int:
        """Number of lifting levels (each trunk's config defines it from its own fields)."""
        raise NotImplementedError

    def dilations(self) -> tuple[int, ...]:
        """P/U dilation of each level, fine -> coarse (`wpjax.lifting.dilation_schedule`;
        "constant" is `dilation` at every level)."""
        if self.dilation < 1:
            raise ValueError(f"dilation must be >= 1, got {self.dilation}")
        schedule = self.dilation_schedule
        if isinstance(schedule, str) and schedule not in _SCHEDULES:
            raise ValueError(
                f"dilation_schedule must be one of {_SCHEDULES} or a tuple, got {schedule!r}")
        spec = (self.dilation,) * self.levels if schedule == "constant" else schedule
        try:
            return _lifting.dilation_schedule(self.levels, spec)
        except ValueError as e:
            raise ValueError(f"dilation_schedule: {e}") from None

    def _check_lifting_options(self) -> None:
        for name, allowed in (("splitter", KINDS), ("converter", KINDS),
                              ("lifting", LIFTINGS), ("fuser", FUSERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        check_attn_impl(self.attn_impl)
        if self.conv_impl not in _lifting.CONV_IMPLS:
            raise ValueError(
                f"conv_impl must be one of {_lifting.CONV_IMPLS}, got {self.conv_impl!r}")
        if self.kernel_size < 2:
            raise ValueError(f"kernel_size must be >= 2, got {self.kernel_size}")
        if self.lifting_depth is not None and self.lifting_depth < 1:
            raise ValueError(f"lifting_depth must be >= 1 or None, got {self.lifting_depth}")
        if self.lifting != "learned" and not self.causal:
            raise ValueError("causal=False (non-causal P/U ablation) needs lifting='learned'")
        self.dilations()  # validates dilation and dilation_schedule

    def core(self, *, n_embd: int, n_head: int, length: int, attn_pdrop: float,
             resid_pdrop: float, gelu: str = "erf") -> WaveletCore:
        """The `WaveletCore` of these options for a trunk of the given sizes."""
        return WaveletCore(
            n_embd, n_head, self.dilations(), length, self.kernel_size, self.lifting_depth,
            self.causal, self.lifting, self.splitter, self.converter, self.fuser, attn_pdrop,
            resid_pdrop, self.conv_impl, gelu, self.attn_impl, self.unroll, name="core")

    @classmethod
    def _preset(cls, overrides: Mapping[str, Any], **base: Any):
        return dataclasses.replace(cls(**base), **overrides)


@dataclasses.dataclass(frozen=True)
class WaveletConfig(LiftingOptions):
    """WaveletNet (BeT variant) sizes, plus the lifting options (`LiftingOptions`).

    `out_dim`: head width (BeT: n_bins * (1 + action_dim)). `block_size`: window T, which also
    sets the P/U depth unless `lifting_depth` is given.
    """

    out_dim: int = 640
    block_size: int = 10
    n_levels: int = 4
    n_embd: int = 120
    n_head: int = 6
    embd_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    attn_pdrop: float = 0.1

    def __post_init__(self) -> None:
        for name in ("out_dim", "block_size", "n_levels", "n_embd", "n_head"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd={self.n_embd} must be divisible by n_head={self.n_head}")
        self._check_lifting_options()

    @property
    def levels(self) -> int:
        """Number of lifting levels (`n_levels`)."""
        return self.n_levels

    @classmethod
    def kitchen(cls, **overrides) -> WaveletConfig:
        """Kitchen: 4 levels, 120 embd, 6 heads, window 10, attn splitter, conv converters."""
        return cls._preset(overrides)

    paper = kitchen

    @classmethod
    def carla(cls, **overrides) -> WaveletConfig:
        """Official CARLA: 3 levels, 256 embd, 4 heads, window 10, dropout 0.6 (32 bins x 3)."""
        return cls._preset(overrides, out_dim=96, n_levels=3, n_embd=256, n_head=4,
                           embd_pdrop=0.6, resid_pdrop=0.6, attn_pdrop=0.6)

    @classmethod
    def quick(cls, **overrides) -> WaveletConfig:
        """Tiny CPU preset for tests and smoke runs."""
        return cls._preset(overrides, out_dim=8, block_size=8, n_levels=2, n_embd=16, n_head=2)


@dataclasses.dataclass(frozen=True)
class DPWaveletConfig(LiftingOptions):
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
    fuser: FuserKind = "mean"
    # GELU of every feed-forward (decoder layers, fusers): "erf" (torch's exact form, the
    # official one) or "tanh" (its approximation, fused into the matmul on a GPU;
    # SamplingOptions.gelu sets it for sampling only), as TDiffConfig.gelu
    gelu: str = "erf"

    def __post_init__(self) -> None:
        gelu_is_tanh(self.gelu)
        for name in ("action_dim", "obs_dim", "horizon", "n_obs_steps", "n_layer", "n_head"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_levels is not None and self.n_levels < 1:
            raise ValueError(f"n_levels must be >= 1 or None, got {self.n_levels}")
        if self.n_emb % self.n_head:
            raise ValueError(f"n_emb={self.n_emb} must be divisible by n_head={self.n_head}")
        self._check_lifting_options()

    @property
    def levels(self) -> int:
        """Number of lifting levels (official: floor(n_layer / 2) + 1, 5 for 8 layers)."""
        return self.n_levels if self.n_levels is not None else math.floor(self.n_layer / 2) + 1

    @classmethod
    def pusht(cls, **overrides) -> DPWaveletConfig:
        """DP-T's low-dim Push-T settings (horizon 16, 8 layers -> 5 levels, 4 heads, 256 embd)."""
        return cls._preset(overrides)

    paper = pusht

    @classmethod
    def quick(cls, **overrides) -> DPWaveletConfig:
        """Tiny CPU preset for tests and smoke runs (2 levels)."""
        return cls._preset(overrides, horizon=8, n_obs_steps=2, n_layer=2, n_head=2, n_emb=16)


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
        core = cfg.core(n_embd=cfg.n_embd, n_head=cfg.n_head, length=cfg.block_size,
                        attn_pdrop=cfg.attn_pdrop, resid_pdrop=cfg.resid_pdrop)
        h, aux = core(h, deterministic=deterministic)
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
        core = cfg.core(n_embd=cfg.n_emb, n_head=cfg.n_head, length=cfg.horizon,
                        attn_pdrop=cfg.p_drop_attn, resid_pdrop=cfg.p_drop_attn, gelu=cfg.gelu)
        h, aux = core(x, memory, mask, mem_mask, deterministic=deterministic)
        out = dense(cfg.action_dim, name="head")(layer_norm("ln_f")(h))
        return out, aux


# --------------------------------------------------------------------------------------------
# Parameters of the earlier per-level layout

_PER_LEVEL = re.compile(r"^(splitter|converter|fuser|analysis|synthesis)_(\d+)$")


def _is_old_core(tree: Any) -> bool:
    return isinstance(tree, Mapping) and bool(tree) and all(
        _PER_LEVEL.match(str(k)) for k in tree)


def _convert_core(core: Mapping, batch_dims: int) -> dict:
    groups: dict[str, dict[int, Any]] = {}
    for k, v in core.items():
        name, level = _PER_LEVEL.match(str(k)).groups()
        groups.setdefault(name, {})[int(level)] = v
    ax = batch_dims

    def stack(trees):
        return jax.tree.map(lambda *xs: jnp.stack(xs, axis=ax), *trees)

    def concat(trees):
        return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=ax), *trees)

    out = {}
    for name, by_level in groups.items():
        if sorted(by_level) != list(range(len(by_level))):
            raise ValueError(f"core/{name}_l levels must be 0..n-1, got {sorted(by_level)}")
        levels = [by_level[i] for i in range(len(by_level))]
        if name not in ("analysis", "synthesis"):
            out[name] = stack(levels)
            continue
        out[name] = {}
        for part in ("P", "U"):
            per_level = []
            for lvl in levels:
                layers = lvl[part]
                n = len(layers)
                if set(layers) != {f"layer_{i}" for i in range(n)}:
                    raise ValueError(f"core/{name}/{part} layers must be layer_0..layer_{{n-1}}, "
                                     f"got {sorted(layers)}")
                per_level.append(stack([layers[f"layer_{i}"] for i in range(n)]))
            out[name][part] = concat(per_level)
    return out


def convert_params(tree: Any, *, batch_dims: int = 0) -> Any:
    """A trunk's parameters of the earlier per-level layout -> the stacked layout of today.

    Walks `tree` (params, `{"params": ...}` variables, or any nest of dicts, lists, tuples
    and named tuples, e.g. optax states whose moments mirror the params) and replaces every
    WaveletCore subtree of the per-level layout (`splitter_l`, `converter_l`, `fuser_l`,
    `analysis_l/{P,U}/layer_i`, `synthesis_l/...`) by the stacked one (`splitter`, ...,
    `analysis/{P,U}` with the levels' layers concatenated, fine -> coarse). Everything else
    is kept as it is. `batch_dims`: leading axes every leaf carries before the parameter's
    own (1 for a tree of seeds stacked by `wpjax.train`).
    """
    if _is_old_core(tree):
        return _convert_core(tree, batch_dims)
    if isinstance(tree, Mapping):
        return {k: convert_params(v, batch_dims=batch_dims) for k, v in tree.items()}
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return type(tree)(*(convert_params(v, batch_dims=batch_dims) for v in tree))
    if isinstance(tree, list | tuple):
        return type(tree)(convert_params(v, batch_dims=batch_dims) for v in tree)
    return tree


__all__ = [
    "DPWavelet",
    "DPWaveletConfig",
    "LiftingOptions",
    "MemoryCrossFuser",
    "WaveletAux",
    "WaveletConfig",
    "WaveletCore",
    "WaveletNet",
    "convert_params",
]
